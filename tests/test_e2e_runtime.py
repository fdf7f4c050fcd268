"""End to end: the whole runtime as real processes over real Zenoh (issue section 7).

Every test starts real ``cobot`` processes (router, simulator, agents, observer)
through the launcher or the launcher's own :class:`launch.procs.Supervisor`, on a
fresh loopback port, in lockstep; every process carries a per-test tag in its
environment and the ``no_orphans`` fixture (tests/conftest.py) fails the test if
one is still running at the end.

What "the same trajectory" means here: in lockstep the simulator steps only on
complete command sets, the agents start their routes at tick 0 (``--await-task``)
and a single robot has no neighbours, so the processes run exactly the floating-
point operations of an in-process World + Autopilot fed the same goals (through
the same wire encode/decode). The comparison is therefore bit for bit
(``np.array_equal``), not within a tolerance: any difference is a real divergence
(a lost or late message, a timeout, a goal that arrived at another tick).

The scenario is the paper's (examples/paper_waypoints.toml: its start, six
waypoints with their tolerances, seed and noise), with a shorter duration (the
run ends when every waypoint is reached and held, at 38.7 s simulated).
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from conftest import cmdline, descendants, find_child, leftovers
from sensed import sensed_in_process

from cobot import net, wire
from cobot.scenario import GoalSpec, ModuleBox, RobotSpec, Scenario, WorldSpec, load_scenario
from cobot.vehicle import space_cobot
from launch.procs import Child, Supervisor
from launch.run import Director, RunOptions, RunResult, route_requests, run_scenario
from robot_agent.agent import goal_from_request
from robot_agent.autopilot import Autopilot, AutopilotParams
from robot_agent.estimator import EstimatorParams
from sim.server import build_world, load_world_file

REPO = Path(__file__).resolve().parents[1]
PY = [sys.executable, "-m", "launch.cli"]
KEYS = wire.Keys()
PAPER = REPO / "examples" / "paper_waypoints.toml"
pytestmark = pytest.mark.timeout(240)


# ---------------------------------------------------------------------------
# scenario files
# ---------------------------------------------------------------------------


def _toml_value(v: object) -> str:
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(float(v)) if isinstance(v, float) else str(v)


def write_scenario(path: Path, sc: Scenario) -> Path:
    """Write ``sc`` as a scenario TOML (default module and periods only)."""
    if sc.world.module != ModuleBox() or sc.world.control_period_s != 0.01 or sc.payloads:
        raise ValueError("write_scenario: only the default module, period and no payloads")
    lines = [
        f"name = {_toml_value(sc.name)}",
        f"duration_s = {sc.duration_s!r}",
        f"seed = {sc.seed}",
        "[world]",
        f"noise = {_toml_value(sc.world.noise)}",
    ]
    for r in sc.robots:
        lines += [
            "[[robots]]",
            f"id = {_toml_value(r.id)}",
            f"position_m = {_toml_value(r.position_m)}",
            f"attitude_deg = {_toml_value(r.attitude_deg)}",
        ]
        for g in r.goals:
            lines += [
                "[[robots.goals]]",
                f"position_m = {_toml_value(g.position_m)}",
                f"attitude_deg = {_toml_value(g.attitude_deg)}",
                f"tolerance_m = {g.tolerance_m!r}",
                f"tolerance_deg = {g.tolerance_deg!r}",
                f"hold_s = {g.hold_s!r}",
            ]
            if g.after == "time":
                lines.append(f"at_s = {g.at_s!r}")
            if g.max_speed_m_s is not None:
                lines.append(f"max_speed_m_s = {g.max_speed_m_s!r}")
    path.write_text("\n".join(lines) + "\n")
    back = load_scenario(path).robots  # the file says what was meant (vehicles by default)
    assert [(r.id, r.position_m, r.attitude_deg, r.goals) for r in back] == [
        (r.id, r.position_m, r.attitude_deg, r.goals) for r in sc.robots
    ]
    return path


def paper_copy(path: Path, n_goals: int | None = None, duration_s: float = 45.0) -> Path:
    """The paper's waypoint scenario (its seed, noise, start, first ``n_goals`` waypoints
    with their tolerances), with a shorter duration."""
    sc = load_scenario(PAPER)
    (robot,) = sc.robots
    robot = RobotSpec(robot.id, robot.position_m, robot.attitude_deg, goals=robot.goals[:n_goals])
    return write_scenario(
        path, Scenario(f"{sc.name}-copy", duration_s, sc.seed, sc.world, (robot,))
    )


def goal(p: Sequence[float], **kw: float) -> GoalSpec:
    return GoalSpec(tuple(map(float, p)), **kw)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------
# the in-process run the wire must equal
# ---------------------------------------------------------------------------


@dataclass
class Flight:
    """An in-process run: ground truth per tick (before its step) and goal times."""

    ticks: list[int]
    position_m: np.ndarray  # (T, B, 3)
    quat_wxyz: np.ndarray  # (T, B, 4)
    velocity_m_s: np.ndarray
    omega_rad_s: np.ndarray
    reached_at_s: dict[str, list[float | None]]


def fly_in_process(path: Path, n_ticks: int, controller: str = "paper") -> Flight:
    """World + one Autopilot per robot, fed the launcher's routes through the same
    wire encode/decode and the agent's own request -> goal conversion, and the
    neighbours each agent's sensors report (tests/sensed.py)."""
    scenario = load_scenario(path)
    setup = load_world_file(path)
    world = build_world(setup)
    module = setup.config.module
    noise = world.config.noise  # what the describe reply tells the agent, for its estimator
    aps, reached = {}, {}
    for robot in scenario.robots:
        ap = aps[robot.id] = Autopilot(
            robot.vehicle,
            AutopilotParams(controller=controller),  # type: ignore[arg-type]
            module,
            control_period_s=world.config.control_period_s,
            sensor_noise=EstimatorParams.from_noise(
                noise.position_std_m,
                noise.velocity_std_m_s,
                noise.attitude_std_deg,
                noise.omega_std_deg_s,
            ),
        )
        for req in route_requests(robot):
            req = wire.decode(wire.TaskRequest, wire.encode(req))  # as the agent receives it
            ap.goto(goal_from_request(req, module, ap.radius_m), queue=req.queue)
        reached[robot.id] = [None] * len(robot.goals)
    rows: list[tuple[np.ndarray, ...]] = []
    for _ in range(n_ticks):
        tb = world.truth_batch()
        rows.append((tb.position_m, tb.quat_wxyz, tb.velocity_m_s, tb.omega_rad_s))
        s = world.sensors_batch()
        near = sensed_in_process(world)
        cmds = {}
        for i, rid in enumerate(s.ids):
            out = aps[rid].update(s.time_s, s.state(i), near[i].positions_m, near[i].velocities_m_s)
            if out.goal_state == "reached" and reached[rid][out.goal_seq - 1] is None:
                reached[rid][out.goal_seq - 1] = s.time_s
            cmds[rid] = out.commands
        world.step(cmds)
    p, q, v, w = (np.array([r[i] for r in rows]) for i in range(4))
    return Flight(list(range(n_ticks)), p, q, v, w, reached)


def assert_same_flight(truth: Sequence[wire.TruthFrame], flight: Flight) -> None:
    """The frames over the wire are ticks 0..K without a gap and equal, bit for bit."""
    ticks = [f.tick for f in truth]
    assert ticks == list(range(len(ticks))), "truth frames lost or out of order"
    for name in ("position_m", "quat_wxyz", "velocity_m_s", "omega_rad_s"):
        wire_a = np.array([getattr(f, name) for f in truth])
        ref = getattr(flight, name)[: len(truth)]
        if not np.array_equal(wire_a, ref):
            bad = np.nonzero(np.any(wire_a != ref, axis=(1, 2)))[0]
            k = int(bad[0])
            pytest.fail(
                f"{name} differs from the in-process run from tick {k} on "
                f"({len(bad)} ticks; max |diff| {np.max(np.abs(wire_a - ref)):.3g}; "
                f"wire {wire_a[k].tolist()} vs {ref[k].tolist()})"
            )


# ---------------------------------------------------------------------------
# processes and logs
# ---------------------------------------------------------------------------


def stopped_stats(log: Path, prefix: str) -> dict:
    """The JSON counters of a process's final line (``cobot sim: stopped ...`` or
    ``cobot agent ID: stopped, {...}``)."""
    lines = [ln for ln in log.read_text().splitlines() if ln.startswith(prefix)]
    assert lines, f"{log.name} has no {prefix!r} line:\n{log.read_text()[-2000:]}"
    return json.loads(lines[-1][lines[-1].index("{") :])


def assert_clean_logs(log_dir: Path) -> None:
    for log in sorted(log_dir.glob("*.log")):
        text = log.read_text(errors="replace")
        assert "Traceback" not in text, f"{log.name}:\n{text[-3000:]}"


def wait_for(pred: Callable[[], object], timeout_s: float, what: str) -> object:
    deadline = time.monotonic() + timeout_s
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.02)


def open_client(endpoint: str, timeout_s: float = 30.0) -> zenoh.Session:
    """A client session, retried until the router listens."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return net.open_session(net.NetConfig(mode="client", connect=(endpoint,)))
        except Exception:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


class Watcher:
    """A background client that follows the clock and runs ``at(tick, fn)`` actions.

    Started before the launcher (which blocks the test's main thread); its session
    is opened as soon as the router listens.
    """

    def __init__(self, endpoint: str) -> None:
        self.endpoint = endpoint
        self.tick = -1
        self.error: BaseException | None = None
        self.session: zenoh.Session | None = None
        self._actions: list[tuple[int, Callable[[zenoh.Session, int], None]]] = []
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def at(self, tick: int, fn: Callable[[zenoh.Session, int], None]) -> None:
        self._actions.append((tick, fn))

    def _on_clock(self, key: str, c: wire.Clock) -> None:
        with self._cond:
            self.tick = c.tick
            self._cond.notify_all()

    def _run(self) -> None:
        try:
            with open_client(self.endpoint) as s:
                self.session = s
                sub = s.declare_subscriber(
                    KEYS.clock(), net.guarded(self._on_clock, wire.Clock, net.DropCounter())
                )
                for tick, fn in sorted(self._actions, key=lambda a: a[0]):
                    with self._cond:
                        while self.tick < tick and not self._stop.is_set():
                            self._cond.wait(0.1)
                    if self._stop.is_set():
                        break
                    fn(s, self.tick)
                self._stop.wait()
                sub.undeclare()
        except BaseException as exc:  # re-raised by __exit__
            self.error = exc

    def __enter__(self) -> Watcher:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        self._thread.join(30)
        if self.error is not None:
            raise self.error


#: The sim's lockstep wait in these tests. The default (250 ms) is the one place
#: where wall time enters a lockstep run: on a loaded machine an agent can be
#: that late, its robot then flies a tick with motors off, and the run is no
#: longer the in-process one. Two seconds keeps the tests about the protocol.
STEP_TIMEOUT_MS = 2000.0


def launch(tmp_path: Path, scenario: Path, **kw: object) -> tuple[RunResult, Path]:
    log_dir = tmp_path / "logs"
    kw.setdefault("step_timeout_ms", STEP_TIMEOUT_MS)
    opts = RunOptions(log_dir=log_dir, **kw)  # type: ignore[arg-type]
    return run_scenario(scenario, opts), log_dir


# ---------------------------------------------------------------------------
# 1. the paper's waypoints over Zenoh = the in-process run
# ---------------------------------------------------------------------------


def test_paper_waypoints_over_zenoh_equal_the_in_process_run(tmp_path, no_orphans):
    path = paper_copy(tmp_path / "paper.toml")
    result, log_dir = launch(tmp_path, path, keep_truth=True)
    (robot,) = result.robots
    assert result.ok, result.table()
    assert robot.reached == len(robot.goals) == 6
    assert leftovers(no_orphans) == []  # after success: nothing left

    flight = fly_in_process(path, len(result.truth))
    assert_same_flight(result.truth, flight)
    # The same goal switches: the director's judgement on truth at the agent's
    # "reached" tick is the in-process autopilot's, tick for tick.
    assert [g.reached_at_s for g in robot.goals] == flight.reached_at_s[robot.robot_id]
    for g in robot.goals:
        assert g.position_error_m <= 0.10 and g.attitude_error_deg <= 10.0
    sim = stopped_stats(log_dir / "sim.log", "cobot sim: stopped")
    assert sim["timed_out_ticks"] == {} and sim["dropped"] == 0
    assert_clean_logs(log_dir)


# ---------------------------------------------------------------------------
# 2. garbage on every key: counted, no crash, behaviour unchanged
# ---------------------------------------------------------------------------


def variants(valid: wire.Message, other: wire.Message) -> list[bytes]:
    """Malformed versions of ``valid``: each must be refused by the decoder."""
    raw = wire.encode(valid)
    d = msgpack.unpackb(raw)
    name = next(k for k in d if k not in ("type", "schema"))
    wrong: object = 5 if isinstance(d[name], str) else "five"
    num = next((k for k, v in d.items() if type(v) is float), name)
    arr = next((k for k, v in d.items() if isinstance(v, list)), num)  # Clock has no array
    v = d[arr]
    if not isinstance(v, list):
        nan_value: object = math.nan
    elif v and isinstance(v[0], list):
        nan_value = [[math.nan] * len(r) for r in v]
    else:
        nan_value = [math.nan] * max(1, len(v))
    out = [
        b"",
        b"\xc1\xff not msgpack",  # 0xc1 is never valid msgpack
        raw[: len(raw) // 2],  # truncated
        msgpack.packb([1, 2, 3]),  # not a map
        wire.encode(other),  # a valid message of another type
        msgpack.packb({**d, name: wrong}),  # wrong type
        msgpack.packb({**d, arr: nan_value}),  # NaN
        msgpack.packb({**d, arr: [0.5] * 5000}),  # longer than any array may be
        msgpack.packb({**d, arr: [0.5] * 200_000}),  # 1.8 MB: over every size limit
        msgpack.packb({**d, "schema": 99}),
        msgpack.packb({**d, "surprise": 1}),  # unknown field
    ]
    for payload in out:  # garbage indeed: not one of them decodes
        with pytest.raises(wire.WireError):
            wire.decode(type(valid), payload)
    return out


def garbage_plan(rid: str) -> tuple[dict[str, list[bytes]], dict[str, list[bytes]]]:
    """(puts, queries): key -> malformed payloads, for every key a process subscribes
    to or answers. The bases are harmless even if one slipped through (a goto and
    a spawn outside the module)."""
    clock = wire.Clock(tick=1, time_s=0.01, mode="lockstep", dt_s=0.01)
    sensors = wire.Sensors(
        robot_id=rid,
        tick=1,
        time_s=0.01,
        position_m=(0.0, 0.0, 1.0),
        velocity_m_s=(0.0, 0.0, 0.0),
        quat_wxyz=(1.0, 0.0, 0.0, 0.0),
        omega_rad_s=(0.0, 0.0, 0.0),
    )
    truth = wire.TruthFrame(
        tick=1,
        time_s=0.01,
        body_ids=(rid,),
        position_m=((0.0, 0.0, 1.0),),
        quat_wxyz=((1.0, 0.0, 0.0, 0.0),),
        velocity_m_s=((0.0, 0.0, 0.0),),
        omega_rad_s=((0.0, 0.0, 0.0),),
    )
    status = wire.Status(
        robot_id=rid,
        time_s=0.01,
        mode="goto",
        tick=1,
        goal_position_m=(0.0, 0.0, 1.0),
        goal_state="reached",
        goal_seq=1,
    )
    event = wire.Event(kind="robot_timeout", tick=1, time_s=0.01, bodies=(rid,))
    motors = wire.Motors(robot_id=rid, tick=1, commands=(0.0,) * 6)
    far = (100.0, 0.0, 0.0)
    world = wire.WorldRequest(
        op="spawn_robot", body_id="ghost", vehicle=space_cobot("ghost"), position_m=far
    )
    task = wire.TaskRequest(op="goto", task_id="junk", position_m=far, quat_wxyz=(1.0, 0, 0, 0))
    puts = {
        KEYS.sensors(rid): variants(sensors, clock)
        + [wire.encode(wire.replace(sensors, robot_id="ghost"))],
        KEYS.motors(rid): variants(motors, clock)
        + [
            wire.encode(wire.Motors(robot_id="ghost", tick=1, commands=(0.0,) * 6)),
            wire.encode(wire.Motors(robot_id=rid, tick=1, commands=(0.0,) * 5)),
        ],
        KEYS.motors("ghost"): [wire.encode(wire.Motors(robot_id="ghost", tick=1, commands=(0.0,)))],
        KEYS.clock(): variants(clock, motors),
        KEYS.truth_frame(): variants(truth, clock),
        KEYS.status(rid): variants(status, clock),
        KEYS.events(): variants(event, clock),
    }
    queries = {KEYS.world(): variants(world, clock), KEYS.task(rid): variants(task, clock)}
    return puts, queries


def test_garbage_on_every_key_is_counted_and_changes_nothing(tmp_path, no_orphans):
    """Rounds of malformed messages on every subscribed key and query while the
    paper's first two waypoints are flown (with the observer, the only clock
    subscriber): every one is counted by every process that receives it, every
    query is refused with a reason, and the flight is still the in-process one,
    bit for bit."""
    path = paper_copy(tmp_path / "paper2.toml", n_goals=2, duration_s=15.0)
    rid = "cobot1"
    puts, queries = garbage_plan(rid)
    port = net.free_tcp_port()
    rounds: list[int] = []
    refusals: list[str] = []
    bad_token = "x" * 100  # not an id: the token's key is malformed
    tokens: list[object] = []

    def one_round(s: zenoh.Session, tick: int) -> None:
        for key, payloads in puts.items():
            pub = s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            for p in payloads:
                pub.put(p)
            pub.undeclare()
        for key, payloads in queries.items():
            for p in payloads:
                replies = list(s.get(key, payload=p, timeout=10.0))
                assert len(replies) == 1 and replies[0].ok is None, (key, p[:40], replies)
                err = wire.decode(wire.ErrorReply, replies[0].err.payload.to_bytes())
                refusals.append(err.reason)
        rounds.append(tick)

    def tokens_on(s: zenoh.Session, tick: int) -> None:
        tokens.append(s.liveliness().declare_token(f"{KEYS.root}/robot/{bad_token}/alive"))
        tokens.append(s.liveliness().declare_token(KEYS.alive("ghost")))  # not in the world

    with Watcher(net.tcp_endpoint(port)) as w:
        w.at(20, tokens_on)
        for tick in (50, 200, 350, 500):
            w.at(tick, one_round)
        result, log_dir = launch(
            tmp_path, path, port=port, keep_truth=True, rerun=f"save:{tmp_path / 'g.rrd'}"
        )
        for t in tokens:
            t.undeclare()  # type: ignore[attr-defined]
    n = len(rounds)
    assert n == 4, f"only {n} garbage rounds went out before the run ended"
    assert result.ok, result.table()
    assert leftovers(no_orphans) == []

    # Behaviour unchanged: the same flight as without any garbage.
    flight = fly_in_process(path, len(result.truth))
    assert_same_flight(result.truth, flight)
    assert [g.reached_at_s for g in result.robots[0].goals] == flight.reached_at_s[rid]
    assert not [e for e in result.events if e["kind"] == "robot_timeout"]

    # Counted, per key, by every receiver; queries refused with a reason.
    def expect(*keys: str) -> dict[str, int]:
        out = {k: n * len(puts.get(k, queries.get(k, []))) for k in keys}
        return out

    sim = stopped_stats(log_dir / "sim.log", "cobot sim: stopped")
    bad_alive = f"{KEYS.root}/robot/{bad_token}/alive"
    # The bad token is counted once, when it appears (the router is stopped last,
    # so no process sees it vanish while shutting down).
    assert sim["dropped_by_key"].pop(bad_alive) == 1
    assert sim["dropped_by_key"] == expect(KEYS.motors(rid), KEYS.motors("ghost"), KEYS.world())
    assert sim["timed_out_ticks"] == {} and sim["stale_motors"] == 0
    agent = stopped_stats(log_dir / f"agent-{rid}.log", f"cobot agent {rid}: stopped")
    assert agent["dropped_by_key"].pop(bad_alive) == 1
    assert agent["dropped_by_key"] == expect(KEYS.sensors(rid), KEYS.events(), KEYS.task(rid))
    assert agent["update_errors"] == 0 and agent["restarts"] == 0
    assert result.dropped == expect(KEYS.truth_frame(), KEYS.status(rid), KEYS.events())
    assert len(refusals) == n * sum(len(v) for v in queries.values())
    assert all(r for r in refusals)
    # The observer (started without a readiness wait) got at least the last rounds.
    obs = (log_dir / "observer.log").read_text()
    line = next(ln for ln in obs.splitlines() if ln.startswith("cobot observe: stopped"))
    dropped = int(line.split("; ")[1].split(" dropped")[0])
    per_round = sum(
        len(puts[k])
        for k in (
            KEYS.clock(),
            KEYS.truth_frame(),
            KEYS.motors(rid),
            KEYS.motors("ghost"),
            KEYS.status(rid),
            KEYS.events(),
        )
    )
    assert per_round <= dropped <= n * per_round, line
    assert_clean_logs(log_dir)


# ---------------------------------------------------------------------------
# 3. an agent killed with SIGKILL
# ---------------------------------------------------------------------------


def test_sigkilled_agent_motors_off_event_published_others_finish(tmp_path, no_orphans):
    """cobotB's agent is SIGKILLed at tick 80, mid-acceleration. The lockstep sim
    carries on, flies B with its motors off from then on (one robot_timeout event,
    a timed-out count for every later tick; B's truth shows free flight: its speed
    only decays under cabin drag) and cobotA finishes its route."""
    sc = Scenario(
        "kill",
        20.0,
        3,
        WorldSpec(),
        (
            RobotSpec(
                "cobotA",
                (-2.0, 0.0, 2.0),
                goals=(goal((-2.0, 0.0, 2.5)), goal((-1.6, 0.0, 2.5))),
            ),
            RobotSpec("cobotB", (2.0, 1.0, 2.0), goals=(goal((2.0, -1.0, 2.0)),)),
        ),
    )
    path = write_scenario(tmp_path / "kill.toml", sc)
    port = net.free_tcp_port()
    endpoint = net.tcp_endpoint(port)
    killed: list[int] = []

    def kill_b(s: zenoh.Session, tick: int) -> None:
        pid = find_child(os.getpid(), "agent", "cobotB", endpoint)
        assert pid is not None, [cmdline(p) for p in descendants(os.getpid())]
        os.kill(pid, signal.SIGKILL)
        killed.append(tick)

    with Watcher(endpoint) as w:
        w.at(80, kill_b)
        result, log_dir = launch(tmp_path, path, port=port, keep_truth=True)
    assert killed, "the agent was never killed"
    a, b = result.robots
    assert not result.ok and "agent-cobotB exited with -9" in result.reason, result.reason
    assert a.reached == 2 and a.alive_at_end, result.table()
    assert b.reached == 0 and not b.alive_at_end
    assert leftovers(no_orphans) == []  # after a failure: nothing left

    timeouts = [e for e in result.events if e["kind"] == "robot_timeout"]
    assert len(timeouts) == 1, result.events  # once per outage
    (ev,) = timeouts
    assert ev["bodies"] == ["cobotB"] and ev["detail"]["reason"] in ("agent_gone", "no_motors")
    k0 = ev["tick"]
    assert k0 >= killed[0]
    # Lockstep carried on: A went on to reach its goals well after the kill.
    assert max(g.reached_at_s for g in a.goals) > ev["time_s"] + 1.0
    sim = stopped_stats(log_dir / "sim.log", "cobot sim: stopped")
    assert sim["timed_out_ticks"] == {"cobotB": sim["tick"] - k0}  # every tick from k0 on

    # B's truth: controlled before the outage, free flight (drag only) after it.
    frames = result.truth
    ib = frames[0].body_ids.index("cobotB")
    v = np.array([f.velocity_m_s[ib] for f in frames])
    w_ = np.array([f.omega_rad_s[ib] for f in frames])
    speed, spin = np.linalg.norm(v, axis=1), np.linalg.norm(w_, axis=1)
    assert speed[k0] > 0.01  # it was moving when its motors went off
    assert np.all(np.diff(speed[k0:]) <= 1e-12) and np.all(np.diff(spin[k0:]) <= 1e-12)
    cosines = v[k0:] @ v[k0] / (speed[k0:] * speed[k0])
    assert np.all(cosines > 1 - 1e-9)  # straight on: no force but drag
    assert np.any(np.diff(speed[: k0 - 1]) > 1e-6)  # ... while before it accelerated
    assert_clean_logs(log_dir)


def test_a_stopped_agent_costs_one_timeout_the_world_steps_on_and_it_rejoins(tmp_path, no_orphans):
    """cobotB's agent is SIGSTOPped mid-flight for a few seconds, then continued.

    The lockstep sim waits for it once (one robot_timeout), then steps on at its
    rate without it (B drifts with its motors off): the ticks during the stop are
    compared with the ticks in an equally long window just before it (a ratio of
    tick counts in one run, not a wall-time figure; the old sim, which waited the
    full step timeout every tick, managed a handful). After SIGCONT its next
    motors are used again and B flies on to its goal (a slow 2.5 m leg: about
    25 s of sim time, longer than the windows at any rate this machine gets)."""
    slow = {"max_speed_m_s": 0.1, "tolerance_m": 0.05}
    sc = Scenario(
        "stall",
        60.0,
        3,
        WorldSpec(),
        (
            RobotSpec("cobotA", (-2.0, -1.0, 2.0), goals=(goal((-2.0, -1.0, 2.3)),)),
            RobotSpec("cobotB", (2.0, 1.5, 2.0), goals=(goal((-0.5, 1.5, 2.0), **slow),)),
        ),
    )
    path = write_scenario(tmp_path / "stall.toml", sc)
    port = net.free_tcp_port()
    endpoint = net.tcp_endpoint(port)
    window_s = 3.0
    seen: dict[str, int] = {}

    def stall_b(s: zenoh.Session, tick: int) -> None:
        pid = find_child(os.getpid(), "agent", "cobotB", endpoint)
        assert pid is not None, [cmdline(p) for p in descendants(os.getpid())]
        seen["start"] = w.tick
        time.sleep(window_s)
        seen["stop"] = w.tick
        os.kill(pid, signal.SIGSTOP)
        try:
            time.sleep(window_s)
            seen["cont"] = w.tick
        finally:
            os.kill(pid, signal.SIGCONT)

    with Watcher(endpoint) as w:
        w.at(50, stall_b)
        result, log_dir = launch(tmp_path, path, port=port, step_timeout_ms=1000.0)
    assert "cont" in seen, (seen, result.reason)
    before, during = seen["stop"] - seen["start"], seen["cont"] - seen["stop"]
    assert before > 20, seen  # the window saw the world stepping at all
    assert during > 0.3 * before, seen  # it stepped on without the stopped robot
    b_timeouts = [
        e for e in result.events if e["kind"] == "robot_timeout" and e["bodies"] == ["cobotB"]
    ]
    assert len(b_timeouts) == 1, b_timeouts  # one per outage, not one per tick
    (ev,) = b_timeouts
    assert ev["detail"]["reason"] == "no_motors" and seen["stop"] <= ev["tick"] <= seen["cont"]
    # It flies again: the sim used its motors after the outage, and it reached its goal.
    a, b = result.robots
    assert result.ok and a.alive_at_end and b.alive_at_end, result.table()
    assert b.goals[0].reached_at_s > seen["cont"] * sc.world.control_period_s, result.table()
    sim = stopped_stats(log_dir / "sim.log", "cobot sim: stopped")
    assert 1 <= sim["timed_out_ticks"]["cobotB"] < sim["tick"] - ev["tick"], sim
    assert_clean_logs(log_dir)


# ---------------------------------------------------------------------------
# 4. a restarted simulator
# ---------------------------------------------------------------------------


def wait_ready(child: Child, text: str = "ready", timeout_s: float = 30.0) -> None:
    def ready() -> bool:
        if child.returncode() is not None:
            pytest.fail(f"{child.name} exited with {child.returncode()}:\n{child.log_tail()}")
        return text in child.log_tail(50)

    wait_for(ready, timeout_s, f"{child.name} to say {text!r}")


def test_restarted_simulator_agents_reconnect_and_reach_their_goals(
    tmp_path, supervisor: Supervisor, free_endpoint: str
):
    """Router, sim and two agents as the launcher starts them; once both robots hold
    their first goal the sim is SIGKILLed and started again on the same world file.
    The agents (the same processes) take tick 0 as a restart, keep their goals and
    fly the second goal from the start poses; the director sees both reached."""
    sc = Scenario(
        "restart",
        30.0,
        4,
        WorldSpec(),
        (
            RobotSpec("cobotA", (-1.0, 0.0, 1.0), goals=(goal((-1, 0, 1.5)), goal((-1, 0.5, 1.5)))),
            RobotSpec("cobotB", (1.0, 0.0, 1.0), goals=(goal((1, 0, 1.5)), goal((1, 0.5, 1.5)))),
        ),
    )
    path = write_scenario(tmp_path / "restart.toml", sc)
    ep = free_endpoint
    router = supervisor.start("router", [*PY, "router", "--listen", ep], stop_last=True)
    wait_ready(router)
    sim_argv = [*PY, "sim", "--world", str(path), "--connect", ep, "--duration", "30"]
    sim_argv += ["--step-timeout-ms", f"{STEP_TIMEOUT_MS}"]
    sim = supervisor.start("sim", sim_argv)
    agents = {
        r.id: supervisor.start(
            f"agent-{r.id}", [*PY, "agent", "--id", r.id, "--connect", ep, "--await-task"]
        )
        for r in sc.robots
    }
    pids = {rid: c.pid for rid, c in agents.items()}
    with open_client(ep) as session:
        director = Director(load_scenario(path), session, KEYS, keep_truth=True)
        try:
            director.send_routes(timeout_s=60.0)

            def first_goals() -> bool:
                with director.lock:
                    return all(r.goals[0].reached for r in director.results.values())

            wait_for(first_goals, 120.0, "both robots to reach their first goal")
            assert not director.all_reached()
            os.kill(sim.pid, signal.SIGKILL)
            assert sim.process.wait(10) == -signal.SIGKILL
            with director.lock:
                n_before = len(director.trajectory)
            sim2 = supervisor.start("sim2", sim_argv)
            wait_for(director.all_reached, 120.0, "both robots to reach their second goal")
            director.finish()
        finally:
            director.close()
    assert sim2.returncode() is None
    for rid, c in agents.items():
        assert c.returncode() is None and c.pid == pids[rid]  # the same agents, still up
    frames = director.trajectory
    # The new world started afresh at the scenario's start poses.
    first_new = frames[n_before]
    assert first_new.tick == 0 and frames[n_before - 1].tick > 0
    for r in sc.robots:
        i = first_new.body_ids.index(r.id)
        assert first_new.position_m[i] == pytest.approx(r.position_m, abs=1e-12)
        res = director.results[r.id]
        assert all(g.reached for g in res.goals)
        assert res.final_position_error_m < 0.05
    # Stop them here to read their counters: the restart seen once, no crash.
    supervisor.stop_all()
    log_dir = tmp_path / "logs"
    for rid in agents:
        stats = stopped_stats(log_dir / f"agent-{rid}.log", f"cobot agent {rid}: stopped")
        assert stats["restarts"] == 1 and stats["update_errors"] == 0
        assert "the simulator restarted; 1 goals kept" in (log_dir / f"agent-{rid}.log").read_text()
    sim2_stats = stopped_stats(log_dir / "sim2.log", "cobot sim: stopped")
    assert sim2_stats["timed_out_ticks"] == {}  # both agents flew every tick of the new run
    assert_clean_logs(log_dir)


# ---------------------------------------------------------------------------
# 5. the launcher leaves no process behind
# ---------------------------------------------------------------------------


@contextmanager
def cobot_run(
    tmp_path: Path, scenario: Path, *args: str, **popen: object
) -> Iterator[subprocess.Popen[bytes]]:
    """``cobot run SCENARIO`` as the user runs it (its output in tmp_path/run.out)."""
    out = open(tmp_path / "run.out", "wb")  # noqa: SIM115 - closed below
    proc = subprocess.Popen(
        [*PY, "run", str(scenario), "--log-dir", str(tmp_path / "logs"), *args],
        stdout=out,
        stderr=subprocess.STDOUT,
        **popen,  # type: ignore[arg-type]
    )
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(30)
        out.close()


def test_launcher_failure_exits_1_and_leaves_nothing(tmp_path, no_orphans):
    """A goal 3 m away cannot be reached in 1 s of simulated time: exit 1."""
    sc = Scenario(
        "too-far",
        1.0,
        5,
        WorldSpec(),
        (RobotSpec("c1", (0.0, 0.0, 1.0), goals=(goal((3, 0, 1)),)),),
    )
    path = write_scenario(tmp_path / "far.toml", sc)
    with cobot_run(tmp_path, path, "--json", str(tmp_path / "r.json")) as proc:
        assert proc.wait(120) == 1, (tmp_path / "run.out").read_text()
    data = json.loads((tmp_path / "r.json").read_text())
    assert data["ok"] is False and "goals missed: c1#0" in data["reason"]
    assert data["robots"][0]["goals_reached"] == 0
    assert leftovers(no_orphans) == []
    assert_clean_logs(tmp_path / "logs")


def long_run(tmp_path: Path) -> Path:
    sc = Scenario(
        "long",
        300.0,
        6,
        WorldSpec(),
        (RobotSpec("c1", (0.0, 0.0, 1.0), goals=(goal((2, 0, 1)), goal((-2, 0, 1)))),),
    )
    return write_scenario(tmp_path / "long.toml", sc)


def wait_mid_run(proc: subprocess.Popen[bytes], tmp_path: Path) -> list[int]:
    """Until the agent has its route (the run is under way); the launcher's children."""
    agent_log = tmp_path / "logs" / "agent-c1.log"

    def running() -> bool:
        assert proc.poll() is None, (tmp_path / "run.out").read_text()
        return agent_log.exists() and "accepted" in agent_log.read_text()

    wait_for(running, 60.0, "the run to start")
    kids = descendants(proc.pid)
    names = [" ".join(cmdline(p)[3:5]) for p in kids]
    assert len(kids) == 3, names  # router, sim, agent
    return kids


@pytest.mark.parametrize("to", ["launcher", "group"])
def test_launcher_ctrl_c_exits_130_and_leaves_nothing(tmp_path, no_orphans, to):
    """SIGINT to the launcher alone, or to its whole process group as a terminal's
    Ctrl-C does (then every child gets it too): exit 130, no child left."""
    with cobot_run(tmp_path, long_run(tmp_path), start_new_session=True) as proc:
        kids = wait_mid_run(proc, tmp_path)
        if to == "launcher":
            proc.send_signal(signal.SIGINT)
        else:
            os.killpg(proc.pid, signal.SIGINT)
        assert proc.wait(60) == 130, (tmp_path / "run.out").read_text()
    assert leftovers(no_orphans) == []
    assert not [p for p in kids if os.path.exists(f"/proc/{p}")]
    assert_clean_logs(tmp_path / "logs")


def test_launcher_killed_takes_its_children_with_it(tmp_path, no_orphans):
    """Even a SIGKILLed launcher (no cleanup code runs) leaves nothing: every child
    has PR_SET_PDEATHSIG = SIGTERM and stops on its own (bounded wait)."""
    with cobot_run(tmp_path, long_run(tmp_path)) as proc:
        wait_mid_run(proc, tmp_path)
        proc.kill()
        assert proc.wait(30) == -signal.SIGKILL
    left = leftovers(no_orphans, grace_s=30.0)
    logs = {f.name: f.read_text()[-500:] for f in sorted((tmp_path / "logs").glob("*.log"))}
    assert left == [], logs  # did the leftover get its SIGTERM ("stopped" in its log)?


def _ignore_sigint() -> None:
    # What a shell does to a job it starts in the background (`cobot run ... &`).
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def test_launcher_sigterm_prints_the_summary_writes_the_json_and_stops_every_child(
    tmp_path, no_orphans
):
    """SIGTERM (SIGINT ignored, as in a background job) mid-run ends it like Ctrl-C:
    exit 143, the summary and the JSON of the run so far, every child stopped cleanly."""
    out_json = tmp_path / "r.json"
    with cobot_run(
        tmp_path, long_run(tmp_path), "--json", str(out_json), preexec_fn=_ignore_sigint
    ) as proc:
        kids = wait_mid_run(proc, tmp_path)
        proc.send_signal(signal.SIGINT)  # ignored
        time.sleep(0.5)
        assert proc.poll() is None, (tmp_path / "run.out").read_text()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 143, (tmp_path / "run.out").read_text()
    text = (tmp_path / "run.out").read_text()
    assert "scenario long: FAILED (stopped (SIGTERM)" in text, text
    data = json.loads(out_json.read_text())
    assert data["ok"] is False and data["reason"].startswith("stopped (SIGTERM)")
    assert data["stop_signal"] == signal.SIGTERM
    assert 0.0 < data["sim_time_s"] < 300.0 and data["ticks"] > 1
    assert [r["robot_id"] for r in data["robots"]] == ["c1"]
    assert leftovers(no_orphans) == []
    assert not [p for p in kids if os.path.exists(f"/proc/{p}")]
    logs = tmp_path / "logs"
    for name, line in (("router", "cobot router: stopped"), ("sim", "cobot sim: stopped")):
        assert line in (logs / f"{name}.log").read_text(), name
    stopped_stats(logs / "agent-c1.log", "cobot agent c1: stopped")
    assert_clean_logs(logs)


SMALL_DAY = """
name = "small-day"
duration_s = 300.0

[[docks]]
id = "dock1"
port_position_m = [-3.0, -2.0, -0.70]
port_axis = [0.0, 0.0, 1.0]
rated_power_w = 200.0

[[robots]]
id = "cobot1"
position_m = [1.0, -0.5, 1.5]

[[tasks]]
at_s = 0.5
kind = "goto"
position_m = [-1.0, 1.0, 2.0]
"""


def test_every_process_of_a_fleet_run_stops_cleanly_on_sigterm(tmp_path, no_orphans):
    """A fleet run with its observer: router, sim, agent, dock station, fleet manager and
    observer, SIGTERMed with the launcher (SIGINT ignored) mid-run: each child prints its
    ``stopped`` line (SIGTERM from the launcher is its clean stop); the launcher prints
    its fleet summary and writes the JSON."""
    scenario = tmp_path / "small_day.toml"
    scenario.write_text(SMALL_DAY)
    out_json = tmp_path / "r.json"
    rrd = tmp_path / "day.rrd"
    args = ("--json", str(out_json), "--rerun", f"save:{rrd}")
    with cobot_run(tmp_path, scenario, *args, preexec_fn=_ignore_sigint) as proc:
        agent_log = tmp_path / "logs" / "agent-cobot1.log"
        observer_log = tmp_path / "logs" / "observer.log"

        def working() -> bool:
            assert proc.poll() is None, (tmp_path / "run.out").read_text()
            # the observer starts last: a SIGTERM before its ready line finds it still
            # importing Rerun, before its shell holds the signal (nothing to stop cleanly)
            return (
                agent_log.exists()
                and "accepted" in agent_log.read_text()
                and observer_log.exists()
                and "cobot observe: ready" in observer_log.read_text()
            )

        wait_for(working, 120.0, "the robot to accept the fleet's task and the observer")
        kids = descendants(proc.pid)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 143, (tmp_path / "run.out").read_text()
    text = (tmp_path / "run.out").read_text()
    assert "scenario small-day: FAILED (stopped (SIGTERM)" in text, text
    data = json.loads(out_json.read_text())
    assert data["reason"].startswith("stopped (SIGTERM)")
    assert [t["kind"] for t in data["fleet"]["tasks"]] == ["goto"]
    assert leftovers(no_orphans) == []
    assert not [p for p in kids if os.path.exists(f"/proc/{p}")]
    logs = tmp_path / "logs"
    expected = {
        "router": "cobot router: stopped",
        "sim": "cobot sim: stopped",
        "fleet": "cobot fleet: stopped",
        "observer": "cobot observe: stopped",
        "dock-dock1": "cobot dock dock1: stopped",
        "agent-cobot1": "cobot agent cobot1: stopped",
    }
    assert sorted(f.stem for f in logs.glob("*.log")) == sorted(expected)
    for name, line in expected.items():
        assert line in (logs / f"{name}.log").read_text(), f"{name}.log has no {line!r}"
    assert_clean_logs(logs)
    assert rrd.stat().st_size > 0
