"""The launcher's director with dock, undock and hold goals, over real Zenoh.

The test plays the agent (a ``robot/r1/task`` queryable that queues gotos but,
like an agent without queued docking, refuses to queue dock and undock tasks)
and the simulator (truth frames, ``Status`` and ``coupled`` / ``uncoupled``
events), so the director's dispatch and judging are checked without MuJoCo.
The end-to-end test then runs ``cobot run`` with a dock station.
"""

from __future__ import annotations

import json
import textwrap
import threading
from collections.abc import Callable, Iterator

import numpy as np
import pytest
import zenoh
from cobot_procs import wait_until

from cobot import net, wire
from cobot.net import NetConfig, open_session
from cobot.scenario import load_scenario
from launch.run import Director, RunOptions, goal_request, route_requests, run_scenario

pytestmark = pytest.mark.timeout(120)
KEYS = wire.Keys()
H = 0.14  # the paper's robot: its bottom port is 0.14 m below its centre
DOCK = (0.0, 0.0, -0.85)

SCENARIO = textwrap.dedent(
    """
    name = "dock-route"
    duration_s = 60
    [[robots]]
    id = "r1"
    position_m = [0, 0, 1]
    [[robots.goals]]
    position_m = [0, 0, 0.5]
    [[robots.goals]]
    kind = "dock"
    target = "d1"
    port = "bottom"
    standoff_m = 0.4
    [[robots.goals]]
    kind = "hold"
    hold_s = 2.0
    [[robots.goals]]
    kind = "undock"
    separation_m_s = 0.05
    [[robots.goals]]
    position_m = [0, 0, 1]
    [[docks]]
    id = "d1"
    port_position_m = [0.0, 0.0, -0.85]
    port_axis = [0.0, 0.0, 1.0]
    """
)


class FakeAgent:
    """Answers ``robot/r1/task``: gotos (queued or not) with a goal number, but no
    goto while ``docked``; docks and undocks only when not queued (``queue_docks``:
    queued too)."""

    def __init__(self, session: zenoh.Session, queue_docks: bool = False) -> None:
        self.requests: list[wire.TaskRequest] = []
        self.queue_docks = queue_docks
        self.seq = 0
        self.docked = False
        self.lock = threading.Lock()
        self.drops = net.DropCounter()
        self.q = session.declare_queryable(
            KEYS.task("r1"),
            net.guarded_queryable(self._on, wire.TaskRequest, self.drops, KEYS.task("r1")),
        )

    def _on(self, key: str, req: wire.TaskRequest) -> wire.TaskReply:
        with self.lock:
            self.requests.append(req)
            if req.op in ("dock", "undock") and req.queue and not self.queue_docks:
                return wire.TaskReply(ok=False, reason=f"{req.op}: cannot be queued")
            if req.op == "goto" and self.docked:
                return wire.TaskReply(ok=False, reason="docked: undock first")
            if req.op == "dock":
                self.docked = True  # as good as, for what it accepts next
            detail: dict[str, object] = {"time_s": 0.0}
            if req.op in ("goto", "dock", "undock"):
                self.seq += 1
                detail["goal_seq"] = self.seq
            return wire.TaskReply(ok=True, robot_id="r1", task_id=req.task_id, detail=detail)

    def ops(self) -> list[tuple[str, bool]]:
        with self.lock:
            return [(r.op, r.queue) for r in self.requests]


class FakeSim:
    """Publishes what the simulator and the agent would: truth, status, events."""

    def __init__(self, session: zenoh.Session) -> None:
        self.truth = session.declare_publisher(KEYS.truth_frame())
        self.status = session.declare_publisher(KEYS.status("r1"))
        self.events = session.declare_publisher(KEYS.events())

    def frame(self, tick: int, position_m: tuple[float, float, float]) -> None:
        z = (0.0, 0.0, 0.0)
        f = wire.TruthFrame(
            tick=tick,
            time_s=tick * 0.01,
            body_ids=("r1",),
            position_m=(position_m,),
            quat_wxyz=((1.0, 0.0, 0.0, 0.0),),
            velocity_m_s=(z,),
            omega_rad_s=(z,),
        )
        self.truth.put(wire.encode(f))

    def report(self, tick: int, task_id: str, state: str = "reached", **kw: object) -> None:
        st = wire.Status(
            robot_id="r1",
            time_s=tick * 0.01,
            mode="goto",
            tick=tick,
            task_id=task_id,
            goal_state=state,
            **kw,
        )
        self.status.put(wire.encode(st))

    def event(self, kind: str, tick: int, **detail: object) -> None:
        ev = wire.Event(
            kind=kind, tick=tick, time_s=tick * 0.01, bodies=("r1", "d1"), detail=detail
        )
        self.events.put(wire.encode(ev))


@pytest.fixture
def other(router: str) -> Iterator[zenoh.Session]:
    """A second session: the test's fake agent and simulator."""
    with open_session(NetConfig(connect=(router,))) as s:
        yield s


def _until(pred: Callable[[], object], what: str, timeout_s: float = 10.0) -> None:
    assert wait_until(pred, timeout_s), f"timed out waiting for {what}"


def test_requests_of_each_goal_kind(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(SCENARIO)
    r = load_scenario(f).robot("r1")
    dock = goal_request(r, 1, queue=True)
    assert (dock.op, dock.target_id, dock.port, dock.standoff_m, dock.queue) == (
        "dock",
        "d1",
        "bottom",
        0.4,
        True,
    )
    assert dock.task_id == "r1-goal1" and dock.retries is None
    undock = goal_request(r, 3, queue=False)
    assert (undock.op, undock.separation_m_s, undock.target_id) == ("undock", 0.05, None)
    with pytest.raises(ValueError, match="hold"):
        goal_request(r, 2, queue=True)
    # everything queued after the first; the hold is the director's: no request
    assert [(q.op, q.queue) for q in route_requests(r)] == [
        ("goto", False),
        ("dock", True),
        ("undock", True),
        ("goto", True),
    ]


def test_dock_hold_undock_route_judged_on_events_and_truth(session, other, tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(SCENARIO)
    agent, sim = FakeAgent(other), FakeSim(other)
    director = Director(load_scenario(f), session, KEYS)
    res = director.results["r1"]
    try:
        director.send_routes(timeout_s=10.0)
        # the goto went out; the queued dock was refused, so it waits for goal 0
        assert agent.ops() == [("goto", False), ("dock", True)]
        sim.frame(10, (0.0, 0.0, 1.0))
        sim.frame(100, (0.0, 0.0, 0.5))
        sim.report(100, "r1-goal0")
        _until(lambda: res.goals[0].reached, "goal 0")
        director.pump()
        assert agent.ops()[-1] == ("dock", False)
        # the agent reports the dock reached, but no coupling yet: not reached
        docked_at = (0.0, 0.0, DOCK[2] + H + 0.01)  # ports 1 cm apart (coupled at 3 cm)
        sim.frame(300, docked_at)
        sim.report(300, "r1-goal1")
        _until(lambda: 1 in director.routes["r1"].reported, "the dock's report")
        assert not res.goals[1].reached
        # the coupling comes: reached, on the truth of the later of the two ticks
        sim.event("coupled", 299, ports=["bottom", "dock"], stack_id="stack-d1")
        _until(lambda: res.goals[1].reached, "the dock goal")
        assert res.goals[1].position_error_m == pytest.approx(0.01, abs=1e-9)
        assert res.goals[1].reached_at_s == pytest.approx(3.0)
        director.pump()  # nothing to send: the hold is timed here
        assert agent.ops()[-1] == ("dock", False)
        # the hold: 2 s of sim time after the dock
        sim.frame(450, docked_at)
        _until(lambda: director.tick == 450, "tick 450")
        assert not res.goals[2].reached
        sim.frame(500, docked_at)
        _until(lambda: res.goals[2].reached, "the hold")
        assert res.goals[2].reached_at_s == pytest.approx(5.0)
        director.pump()
        # the goto after the undock is refused while the robot is still docked ...
        assert agent.ops()[-2:] == [("undock", False), ("goto", True)]
        sim.event("uncoupled", 510, ports=["bottom", "dock"], separation_m_s=0.05)
        agent.docked = False
        _until(lambda: res.goals[3].reached, "the undock")
        assert res.goals[3].reached_at_s == pytest.approx(5.1)
        # ... so it goes once the undock is done
        director.pump()
        assert agent.ops()[-1] == ("goto", False)
        sim.frame(800, (0.0, 0.0, 1.0))
        sim.report(800, "r1-goal4", battery_soc=0.8)
        _until(director.all_reached, "every goal")
        director.finish()
        assert res.final_position_error_m == pytest.approx(0.0) and res.final_battery_soc == 0.8
        assert [e["kind"] for e in director.couplings] == ["coupled", "uncoupled"]
    finally:
        director.close()
    assert director.counter.total == 0 and agent.drops.total == 0


def test_a_dock_with_ports_apart_or_a_failed_goal_is_not_reached(session, other, tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(SCENARIO)
    agent, sim = FakeAgent(other, queue_docks=True), FakeSim(other)
    director = Director(load_scenario(f), session, KEYS)
    res = director.results["r1"]
    try:
        director.send_routes(timeout_s=10.0)
        # the agent queues docks: everything up to the hold goes out at once
        assert agent.ops() == [("goto", False), ("dock", True)]
        sim.frame(100, (0.0, 0.0, 0.5))
        sim.report(100, "r1-goal0")
        _until(lambda: res.goals[0].reached, "goal 0")
        # 10 cm between the ports on the truth: the coupling cannot be right
        sim.frame(300, (0.0, 0.0, DOCK[2] + H + 0.10))
        sim.event("coupled", 300, ports=["bottom", "dock"])
        sim.report(300, "r1-goal1")
        _until(lambda: res.goals[1].position_error_m is not None, "the dock judged")
        assert res.goals[1].position_error_m == pytest.approx(0.10, abs=1e-9)
        assert not res.goals[1].reached
        # the agent gives the dock up: the route is over, failed
        sim.report(400, "r1-goal1", state="failed", faults=("dock: no coupling after 3 attempts",))
        _until(lambda: res.goals[1].failed is not None, "the failure")
        assert res.goals[1].failed == "dock: no coupling after 3 attempts"
        assert director.all_done() and not director.all_reached()
    finally:
        director.close()


def test_cobot_run_starts_the_dock_station(tmp_path, no_orphans):
    """A route without docking in a scenario with a dock: the station runs alongside
    and stops with the run."""
    f = tmp_path / "station.toml"
    f.write_text(
        textwrap.dedent(
            """
            name = "station"
            duration_s = 20
            [[robots]]
            id = "r1"
            position_m = [0, 0, 1]
            [[robots.goals]]
            position_m = [0, 0, 1.2]
            hold_s = 0.2
            [[robots.goals]]
            kind = "hold"
            hold_s = 0.5
            [[docks]]
            id = "d1"
            port_position_m = [0.0, 0.0, -0.85]
            port_axis = [0.0, 0.0, 1.0]
            [[docks]]
            id = "d2"
            port_position_m = [3.0, 0.0, -0.85]
            port_axis = [0.0, 0.0, 1.0]
            station = false
            """
        )
    )
    logs = tmp_path / "logs"
    result = run_scenario(f, RunOptions(log_dir=logs))
    assert result.ok, (result.reason, result.table())
    g0, g1 = result.robots[0].goals
    assert g1.kind == "hold" and g1.reached_at_s == pytest.approx(g0.reached_at_s + 0.5, abs=0.02)
    assert result.robots[0].min_battery_soc is None or 0 <= result.robots[0].min_battery_soc <= 1
    text = (logs / "dock-d1.log").read_text()
    assert "cobot dock d1: ready" in text
    stopped = [ln for ln in text.splitlines() if "cobot dock d1: stopped, " in ln]
    assert stopped, text
    stats = json.loads(stopped[-1].split("stopped, ", 1)[1])
    assert stats["clocks"] > 0 and stats["dropped"] == 0
    assert not (logs / "dock-d2.log").exists()  # station = false: none started
    json.dumps(result.to_json())  # the summary serialises
    assert np.isfinite(result.sim_time_s)


def test_a_sim_that_cannot_start_fails_the_run_at_once(tmp_path, no_orphans):
    """Two robots overlap: the sim refuses the world and exits; the launcher stops
    waiting for the agents' task queryables and names it (not a start timeout)."""
    f = tmp_path / "overlap.toml"
    f.write_text(
        textwrap.dedent(
            """
            name = "overlap"
            [[robots]]
            id = "a"
            position_m = [0, 0, 1]
            [[robots]]
            id = "b"
            position_m = [0, 0, 1.05]
            """
        )
    )
    result = run_scenario(f, RunOptions(log_dir=tmp_path / "logs", start_timeout_s=60.0))
    assert not result.ok and "could not hand out the routes: sim exited with" in result.reason
    assert result.ticks == 0


def test_a_goal_for_an_agent_that_exited_fails_without_waiting(session, other, tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(SCENARIO)
    agent, sim = FakeAgent(other), FakeSim(other)
    director = Director(load_scenario(f), session, KEYS)
    res = director.results["r1"]
    try:
        director.send_routes(timeout_s=10.0)
        sim.frame(100, (0.0, 0.0, 0.5))
        sim.report(100, "r1-goal0")
        _until(lambda: res.goals[0].reached, "goal 0")
        agent.q.undeclare()  # the agent is gone: the dock that waited cannot go out
        director.abort = lambda rid: f"agent-{rid} exited with -9"
        director.pump(timeout_s=60.0)  # gives up at the first unanswered try, not after 60 s
        assert res.goals[1].failed == "not sent: agent-r1 exited with -9"
        assert director.all_done() and not director.all_reached()
        director.pump(timeout_s=60.0, skip=["r1"])  # nothing left to send
    finally:
        director.close()
