"""The robot agent, ``cobot agent``: real processes over real Zenoh on loopback.

A module-wide ``cobot router`` runs on a free port. Each wire test starts
``cobot agent`` as a subprocess and either plays the simulator from the test
(:class:`FakeSim`: a describe queryable, ``Sensors(k)`` out, ``Motors(k)`` in,
with an in-process :class:`sim.world.World` for the physics) or runs the real
``cobot sim``. Commands over the wire are checked bit for bit against an
in-process :class:`robot_agent.autopilot.Autopilot` fed the same sensors; the
two-robot swap is checked tick for tick against an in-process run of two
autopilots that see each other's previous-tick estimates. Every subprocess is
stopped (SIGTERM, exit 0 expected) and reaped.
"""

from __future__ import annotations

import dataclasses
import math
import signal
import textwrap
import threading
import time
from collections.abc import Callable
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from cobot_procs import Proc as _Proc
from cobot_procs import cobot_argv, wait_until
from sensed import sensed_in_process

from cobot import net, so3, wire
from cobot.scenario import ModuleBox
from cobot.vehicle import space_cobot
from launch.cli import main as cli_main
from robot_agent.agent import MAX_QUEUED_GOALS, Agent, AgentOptions, Neighbours, goal_from_request
from robot_agent.autopilot import Autopilot, AutopilotParams, Goal, envelope_radius_m
from robot_agent.estimator import EstimatorParams
from robot_agent.inboxes import Gathered, sensed_neighbours
from sim.config import WorldConfig
from sim.server import build_world, load_world_file
from sim.world import World

pytestmark = pytest.mark.timeout(60)
KEYS = wire.Keys()
PERIOD_S = 0.01
#: What ``cobot sim`` uses: a burst of (huge) garbage must not make Zenoh drop sensors.
BLOCK = zenoh.CongestionControl.BLOCK


# ---------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------


class Proc(_Proc):
    """A ``cobot`` subprocess: ``argv`` is the subcommand and its flags."""

    def __init__(self, argv: list[str], ready: str | None = None) -> None:
        super().__init__(cobot_argv(*argv), ready)


def token_present(session: zenoh.Session, key: str) -> bool:
    return any(r.ok for r in session.liveliness().get(key, timeout=2.0))


class AgentProc(Proc):
    """``cobot agent --id ID``, ready (its ready line printed)."""

    def __init__(self, router: str, robot_id: str, *flags: str) -> None:
        super().__init__(
            ["agent", "--id", robot_id, "--connect", router, *flags],
            ready=f"cobot agent {robot_id}: ready",
        )
        self.robot_id = robot_id

    def stop_ok(self) -> dict:
        """SIGTERM: exits 0; returns its counters."""
        code = self.stop()
        assert code == 0, self.stderr
        return self.stats()


class FakeSim:
    """Plays the simulator for agents: answers ``sim/world`` describe, publishes
    ``Sensors(k)`` from a :class:`World` (as ``cobot sim`` builds them) and collects
    ``Motors(k)``."""

    def __init__(self, session: zenoh.Session, world: World) -> None:
        self.session, self.world = session, world
        self.soc: dict[str, float] = {}  # battery states the describe and Sensors give
        self.cond = threading.Condition()
        self.motors: dict[tuple[str, int], tuple[float, ...]] = {}
        self.drops = net.DropCounter()
        self.sub = session.declare_subscriber(
            KEYS.motors_all(), net.guarded(self._on_motors, wire.Motors, self.drops)
        )
        self.queryable = session.declare_queryable(KEYS.world(), self._on_query)

    def _on_motors(self, key: str, m: wire.Motors) -> None:
        with self.cond:
            self.motors[(m.robot_id, m.tick)] = m.commands
            self.cond.notify_all()

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            w = self.world
            bodies = tuple(
                wire.BodyInfo(
                    body_id=r,
                    kind=w.kind(r),
                    position_m=tuple(w.truth(r).position_m),
                    quat_wxyz=tuple(w.truth(r).quat_wxyz),
                    vehicle=w.body_vehicle(r),
                    battery_soc=self.soc.get(r),
                )
                for r in w.body_ids
            )
            reply = wire.WorldReply(
                ok=True,
                bodies=bodies,
                module_min_m=w.config.module.min_m,
                module_max_m=w.config.module.max_m,
                control_period_s=w.config.control_period_s,
                sensor_noise_std=noise_std(w),
            )
            query.reply(KEYS.world(), wire.encode(reply))
        finally:
            query.drop()

    def publish(self, robot_id: str, battery_soc: float | None = None) -> wire.Sensors:
        """``Sensors`` of the world's current tick, as ``cobot sim`` sends them."""
        b = self.world.sensors_batch([robot_id])
        msg = wire.Sensors(
            robot_id=robot_id,
            tick=b.tick,
            time_s=b.time_s,
            position_m=tuple(b.position_m[0].tolist()),
            velocity_m_s=tuple(b.velocity_m_s[0].tolist()),
            quat_wxyz=tuple(b.quat_wxyz[0].tolist()),
            omega_rad_s=tuple(b.omega_rad_s[0].tolist()),
            battery_soc=battery_soc,
        )
        self.session.put(KEYS.sensors(robot_id), wire.encode(msg), congestion_control=BLOCK)
        return msg

    def wait_motors(self, robot_id: str, tick: int, timeout_s: float = 10.0) -> np.ndarray:
        with self.cond:
            ok = self.cond.wait_for(lambda: (robot_id, tick) in self.motors, timeout_s)
            assert ok, f"no motors from {robot_id} for tick {tick}"
            return np.array(self.motors[(robot_id, tick)])

    def restart(self, world: World) -> None:
        """A new simulator: a new world from tick 0 (the old run's motors forgotten)."""
        with self.cond:
            self.world = world
            self.motors.clear()

    def close(self) -> None:
        self.sub.undeclare()
        self.queryable.undeclare()
        assert self.drops.total == 0, self.drops.counts()


class StatusLog:
    """Every Status of one robot."""

    def __init__(self, session: zenoh.Session, robot_id: str) -> None:
        self.items: list[wire.Status] = []
        self.drops = net.DropCounter()
        self.sub = session.declare_subscriber(
            KEYS.status(robot_id),
            net.guarded(lambda k, m: self.items.append(m), wire.Status, self.drops),
        )

    def wait_for(self, pred: Callable[[wire.Status], bool], timeout_s: float = 10.0) -> wire.Status:
        def find() -> wire.Status | None:
            return next((s for s in reversed(list(self.items)) if pred(s)), None)

        st = wait_until(find, timeout_s)
        assert st, f"no such status; last: {self.items[-1:]}"
        return st  # type: ignore[return-value]

    def close(self) -> None:
        self.sub.undeclare()
        assert self.drops.total == 0


def task(s: zenoh.Session, robot_id: str, **kw: object) -> wire.TaskReply:
    """A task request; retried while no queryable answers (an agent's declaration may
    still be on its way through the router when its ready line is read)."""
    deadline = time.monotonic() + 10.0
    while True:
        try:
            return net.request(s, KEYS.task(robot_id), wire.TaskRequest(**kw), wire.TaskReply, 5.0)
        except net.NoReplyError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)


def goto(s: zenoh.Session, robot_id: str, goal: Goal, queue: bool = False) -> wire.TaskReply:
    return task(
        s,
        robot_id,
        op="goto",
        task_id=goal.task_id,
        position_m=goal.position_m,
        quat_wxyz=goal.quat_wxyz,
        max_speed_m_s=goal.max_speed_m_s,
        tolerance_m=goal.tolerance_m,
        tolerance_rad=goal.tolerance_rad,
        hold_s=goal.hold_s,
        not_before_s=goal.not_before_s,
        queue=queue,
    )


def raw_task(s: zenoh.Session, robot_id: str, payload: bytes) -> str:
    """Send raw bytes as a task query; return the refusal's reason."""
    replies = list(s.get(KEYS.task(robot_id), payload=payload, timeout=5.0))
    assert len(replies) == 1 and replies[0].ok is None, replies
    return wire.decode(wire.ErrorReply, replies[0].err.payload.to_bytes()).reason


def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def one_robot_world(noise: str = "none", seed: int = 1) -> World:
    w = World(WorldConfig(noise=noise, seed=seed))
    w.add_robot("r1", space_cobot("r1"), [0.0, 0.0, 1.0])
    return w


def noise_std(world: World) -> tuple[float, float, float, float]:
    n = world.config.noise
    return (n.position_std_m, n.velocity_std_m_s, n.attitude_std_deg, n.omega_std_deg_s)


def autopilot_for(world: World, robot_id: str) -> Autopilot:
    """The autopilot the agent builds from the describe reply (the in-process
    validation builds the same from the world's noise)."""
    return Autopilot(
        world.vehicle(robot_id),
        AutopilotParams(controller="paper"),
        world.config.module,
        control_period_s=world.config.control_period_s,
        sensor_noise=EstimatorParams(**dataclasses.asdict(world.config.noise)),
    )


# ---------------------------------------------------------------------------
# Pure parts
# ---------------------------------------------------------------------------


def goto_request(**kw: object) -> wire.TaskRequest:
    base: dict[str, object] = {
        "op": "goto",
        "position_m": (0.0, 0.0, 1.0),
        "quat_wxyz": (1, 0, 0, 0),
    }
    return wire.TaskRequest(**{**base, **kw})


def test_goal_from_request_takes_the_fields_and_the_goal_defaults():
    box = ModuleBox()
    g = goal_from_request(goto_request(task_id="t", max_speed_m_s=0.2, hold_s=0.0), box, 0.25)
    assert g == Goal((0.0, 0.0, 1.0), (1.0, 0.0, 0.0, 0.0), 0.2, hold_s=0.0, task_id="t")
    g = goal_from_request(goto_request(tolerance_m=0.2, not_before_s=3.0), box, 0.25)
    assert (g.tolerance_m, g.not_before_s, g.tolerance_rad) == (
        0.2,
        3.0,
        Goal((0, 0, 0)).tolerance_rad,
    )


@pytest.mark.parametrize(
    "position, ok",
    [
        ((3.74, 0.0, 1.0), True),  # 0.26 m from the +x wall (x max 4)
        ((3.76, 0.0, 1.0), False),  # 0.24 m: the 0.25 m envelope would touch it
        ((0.0, -2.76, 1.0), False),
        ((0.0, 0.0, -0.74), True),
        ((0.0, 0.0, 4.9), False),
        ((9.0, 0.0, 1.0), False),
    ],
)
def test_goals_outside_the_module_with_the_envelope_are_refused(position, ok):
    req = goto_request(position_m=position)
    if ok:
        assert goal_from_request(req, ModuleBox(), 0.25).position_m == position
    else:
        with pytest.raises(ValueError, match=r"^position_m: .* outside the module box .* 0\.250 m"):
            goal_from_request(req, ModuleBox(), 0.25)


@pytest.mark.parametrize(
    "kw, flag",
    [
        ({"robot_id": "bad id"}, "--id"),
        ({"controller": "fuzzy"}, "--controller"),
        ({"neighbour_wait_ms": -1.0}, "--neighbour-wait-ms"),
        ({"status_hz": 0.0}, "--status-hz"),
        ({"sensor_timeout_s": math.nan}, "--sensor-timeout-s"),
        ({"describe_timeout_s": math.inf}, "--describe-timeout-s"),
    ],
)
def test_bad_options_name_the_flag(kw, flag):
    from cobot.errors import UsageError

    with pytest.raises(UsageError, match=flag):
        AgentOptions(**{"robot_id": "r1", **kw})


def test_cli_errors_exit_2_before_any_network(tmp_path, capsys):
    assert cli_main(["agent", "--id", "no/slash"]) == 2
    assert "--id" in capsys.readouterr().err
    assert cli_main(["agent", "--id", "r1", "--vehicle", str(tmp_path / "none.toml")]) == 2
    assert "--vehicle" in capsys.readouterr().err
    bad = write(tmp_path, "v.toml", "mass_kg = -1.0\n")
    assert cli_main(["agent", "--id", "r1", "--vehicle", str(bad)]) == 2
    assert "mass_kg" in capsys.readouterr().err
    assert cli_main(["agent", "--id", "r1", "--status-hz", "0"]) == 2
    assert "--status-hz" in capsys.readouterr().err


def sensors_with(neighbours: tuple[wire.Neighbour, ...] | None) -> wire.Sensors:
    return wire.Sensors(
        robot_id="me",
        tick=3,
        time_s=3 * PERIOD_S,
        position_m=(0.0, 0.0, 1.0),
        velocity_m_s=(0.0, 0.0, 0.0),
        quat_wxyz=(1.0, 0.0, 0.0, 0.0),
        omega_rad_s=(0.0, 0.0, 0.0),
        neighbours=neighbours,
    )


def test_sensed_neighbours_are_the_sensors_rows_in_their_order():
    near = tuple(
        wire.Neighbour(
            robot_id=r, position_m=(x, 0.0, 1.0), velocity_m_s=(-x, 0.0, 0.0), radius_m=0.3
        )
        for r, x in (("b", 0.5), ("a", 0.9))
    )
    g = sensed_neighbours(wire.decode(wire.Sensors, wire.encode(sensors_with(near))))
    assert g.ids == ("b", "a") and g.late == ()
    np.testing.assert_array_equal(g.positions_m, [[0.5, 0.0, 1.0], [0.9, 0.0, 1.0]])
    np.testing.assert_array_equal(g.velocities_m_s, [[-0.5, 0.0, 0.0], [-0.9, 0.0, 0.0]])
    assert sensed_neighbours(sensors_with(None)) == Gathered((), None, None)
    with pytest.raises(wire.WireError, match="neighbours: 'me' is the robot itself"):
        sensors_with((wire.replace(near[0], robot_id="me"),))


def test_neighbours_table_keeps_liveliness_and_who_was_seen():
    nb = Neighbours("me")
    nb.set_alive("a", True)
    nb.set_alive("b", True)
    nb.set_alive("b", False)  # its agent died: not alive, still seen
    assert nb.alive() == {"a"} and nb.seen() == {"a", "b"}
    nb.forget("b")  # removed from the world
    assert nb.seen() == {"a"}


# ---------------------------------------------------------------------------
# Over the wire, with the simulator played by the test
# ---------------------------------------------------------------------------


def _fields(msg: wire.Message) -> dict:
    return msgpack.unpackb(wire.encode(msg))


def garbage_for(world: World) -> list[tuple[str, bytes]]:
    """Malformed messages for every key the agent subscribes to (one drop each)."""
    good = wire.Sensors(
        robot_id="r1",
        tick=10**6,  # a valid tick from the future would be a restart: all below are refused
        time_s=0.0,
        position_m=(0.0, 0.0, 1.0),
        velocity_m_s=(0.0, 0.0, 0.0),
        quat_wxyz=(1.0, 0.0, 0.0, 0.0),
        omega_rad_s=(0.0, 0.0, 0.0),
    )
    f = _fields(good)
    pack = msgpack.packb
    near = {"robot_id": "r2", "position_m": [0.0] * 3, "velocity_m_s": [0.0] * 3, "radius_m": 0.3}
    sensors = [
        b"",
        b"\xc1",  # a byte msgpack never uses
        b"definitely not msgpack",
        wire.encode(good)[:-7],  # truncated
        pack({**f, "tick": "ten"}),  # wrong type
        pack({**f, "position_m": [0.0, math.nan, 1.0]}),
        pack({**f, "velocity_m_s": [math.inf, 0.0, 0.0]}),
        pack({**f, "quat_wxyz": [2.0, 0.0, 0.0, 0.0]}),
        pack({**f, "position_m": [0.5] * 200_000}),  # huge: refused before unpacking
        pack({**f, "omega_rad_s": [0.0, 0.0]}),
        pack({**f, "schema": 99}),
        pack({**f, "wobble": 1}),
        pack({**f, "robot_id": "r2"}),  # valid, but another robot's on r1's key
        pack({**f, "neighbours": [{**near, "position_m": [0.0, 0.0]}]}),
        pack({**f, "neighbours": [{**near, "radius_m": -0.3}]}),
        pack({**f, "neighbours": [{**near, "robot_id": "r1"}]}),  # itself
        pack({**f, "neighbours": [near] * (wire.MAX_NEIGHBOURS + 1)}),
        pack([1, 2, 3]),
        wire.encode(wire.Motors(robot_id="r1", tick=1, commands=(0.0,) * 6)),  # wrong type
    ]
    ev = {"type": "event", "schema": 1, "kind": "removed", "tick": 0, "time_s": 0.0}
    events = [b"\xff\xff", pack({**ev, "kind": "exploded"}), pack({**ev, "bodies": "r1"})]
    return [(KEYS.sensors("r1"), p) for p in sensors] + [(KEYS.events(), p) for p in events]


def test_commands_over_the_wire_equal_the_in_process_autopilot_despite_garbage(router, session):
    """Paper noise, a goto: the agent's Motors(k) are bit-identical to an in-process
    Autopilot fed the same sensors, while malformed messages arrive on every key it
    subscribes to (each counted once) and malformed tasks are refused by name."""
    world = one_robot_world(noise="paper", seed=5)
    ap = autopilot_for(world, "r1")
    fake = FakeSim(session, world)
    status = StatusLog(session, "r1")
    agent = AgentProc(router, "r1")
    try:
        assert wait_until(lambda: token_present(session, KEYS.alive("r1")))
        q = tuple(so3.rot_to_quat(so3.euler_xyz_to_rot((0.0, 0.0, 40.0))).tolist())
        goal = Goal(
            (0.4, -0.2, 1.3), q, tolerance_m=0.15, tolerance_rad=0.6, hold_s=0.2, task_id="g1"
        )
        reply = goto(session, "r1", goal)
        assert reply.ok and reply.detail["goal_seq"] == 1 and "tick" not in reply.detail
        ap.goto(goal)
        garbage = garbage_for(world)
        sent: dict[str, int] = {}
        for k in range(450):
            if k % 50 == 10:
                for key, payload in garbage:
                    session.put(key, payload, congestion_control=BLOCK)
                    sent[key] = sent.get(key, 0) + 1
            if k == 100:
                task_errors(session)
            fake.publish("r1", battery_soc=0.75)
            cmds = fake.wait_motors("r1", k)
            s = world.sensors_batch(["r1"])
            out = ap.update(s.time_s, s.state(0))
            np.testing.assert_array_equal(cmds, out.commands, err_msg=f"tick {k}")
            world.step({"r1": cmds})
        assert out.goal_state == "reached"
        st = status.wait_for(lambda s: s.goal_state == "reached" and s.goal_seq == 1)
        assert st.battery_soc == 0.75 and st.mode == "goto" and st.task_id == "g1"
        assert np.linalg.norm(world.truth("r1").position_m - goal.position_m) < 0.05
    finally:
        stats = agent.stop_ok()
        status.close()
        fake.close()
    by_key = stats["dropped_by_key"]
    for key, n in sent.items():
        assert by_key.get(key) == n, (key, by_key)
    assert by_key.get(KEYS.task("r1")) == N_TASK_ERRORS
    assert stats["ticks"] == 450 and stats["restarts"] == 0 and stats["update_errors"] == 0


N_TASK_ERRORS = 4  # refused by the wire (reply_err); goals refused by the agent are replies


def task_errors(session: zenoh.Session) -> None:
    """Malformed or impossible tasks: each refusal names what was wrong."""
    base = {"type": "task_request", "schema": 1, "op": "goto", "position_m": [0.0, 0.0, 1.0]}
    pack = msgpack.packb
    assert "msgpack" in raw_task(session, "r1", b"\xc1garbage")
    assert "quat_wxyz" in raw_task(session, "r1", pack(base))
    assert "tolerance_m" in raw_task(
        session, "r1", pack({**base, "quat_wxyz": [1, 0, 0, 0], "tolerance_m": -0.1})
    )
    assert "op" in raw_task(session, "r1", pack({**base, "op": "dance"}))
    outside = task(
        session, "r1", op="goto", task_id="far", position_m=(3.9, 0.0, 1.0), quat_wxyz=(1, 0, 0, 0)
    )
    assert not outside.ok and outside.reason.startswith("position_m: (3.9, 0, 1) is outside")
    # a bid counts what the robot still flies (goal g1, not reached yet)
    spec = wire.TaskSpec(task_id="tp", kind="telepresence", position_m=(0.0, 0.0, 1.0))
    for op in ("bid", "assign"):
        r = task(session, "r1", op=op, task_id="tp", task=spec)
        assert r.ok and r.cost == r.eta_s and r.detail["queue_s"] > 0.5, r


def test_gap_restart_cancel_hold_and_goal_numbering(router, session):
    """No sensors: the gap is reported and the goal kept; a restarted simulator
    (tick 0 again): the goal is flown again under the same number; cancel and hold
    stop the robot where it is; goal numbers count every goal accepted."""
    world = one_robot_world()
    fake = FakeSim(session, world)
    status = StatusLog(session, "r1")
    agent = AgentProc(router, "r1", "--sensor-timeout-s", "0.3", "--status-hz", "20")

    def fly(n: int) -> None:
        for _ in range(n):
            tick = fake.publish("r1").tick
            fake.world.step({"r1": fake.wait_motors("r1", tick)})

    try:
        assert wait_until(lambda: token_present(session, KEYS.alive("r1")))
        st = status.wait_for(lambda s: s.mode in ("idle", "no_sensors"))
        assert st.goal_state == "none" and st.goal_seq == 0
        assert goto(session, "r1", Goal((2.0, 0.0, 1.0), task_id="t1")).detail["goal_seq"] == 1
        fly(150)
        # the sensors stop: the gap is reported, the goal kept, no motors sent (at the
        # last tick flown: a loaded machine may have stalled this process for a moment
        # mid-flight, and that gap's report is not the one meant here)
        st = status.wait_for(
            lambda s: s.mode == "no_sensors" and s.sensor_gap_s > 0.5 and s.tick == 149
        )
        assert st.health == "degraded" and "no sensors" in st.faults[0]
        assert (st.tick, st.goal_seq, st.goal_state, st.task_id) == (149, 1, "active", "t1")
        assert st.goal_position_m == (2.0, 0.0, 1.0)
        assert ("r1", 150) not in fake.motors
        fly(20)
        st = status.wait_for(lambda s: s.tick == 169 and s.mode == "goto")
        assert st.health == "ok" and st.faults == ()
        x_before = world.truth("r1").position_m[0]
        assert 0.2 < x_before < 0.4  # 1.7 s at 0.21 m/s^2
        # a new simulator: tick 0 again, the robot back at its start
        world = one_robot_world()
        fake.restart(world)
        fly(100)
        st = status.wait_for(lambda s: s.tick == 99)
        assert (st.goal_seq, st.goal_state, st.task_id, st.mode) == (1, "active", "t1", "goto")
        assert world.truth("r1").position_m[0] > 0.05  # flying to the same goal again
        # cancel: brake to rest on the way and hold there
        r = task(session, "r1", op="cancel", task_id="t1")
        assert r.ok and r.detail["cancelled"] is True and r.detail["tick"] == 99
        fly(700)
        truth = world.truth("r1")
        # it was at about 0.1 m/s; braking at 0.21 m/s^2 it stops within 0.05 m, then
        # settles at the paper gains' pace (omega_n 0.8 rad/s)
        assert 0.1 < truth.position_m[0] < 0.4 and np.linalg.norm(truth.velocity_m_s) < 0.02
        st = status.wait_for(lambda s: s.tick == 799)
        assert (st.mode, st.goal_state, st.goal_seq) == ("hold", "none", 1)
        # numbering goes on: 2 replaces, 3 and 4 queue; cancelling 3 leaves 2 and 4
        assert goto(session, "r1", Goal((0.5, 0.0, 1.0), task_id="g2")).detail["goal_seq"] == 2
        g3 = Goal((0.5, 0.5, 1.0), task_id="g3")
        assert goto(session, "r1", g3, queue=True).detail["goal_seq"] == 3
        g4 = Goal((0.0, 0.5, 1.0), task_id="g4")
        assert goto(session, "r1", g4, queue=True).detail["goal_seq"] == 4
        assert task(session, "r1", op="cancel", task_id="g3").detail["cancelled"] is True
        assert task(session, "r1", op="cancel", task_id="nope").detail["cancelled"] is False
        fly(1)
        st = status.wait_for(lambda s: s.tick == 800)
        assert (st.mode, st.goal_seq, st.task_id, st.goal_state) == ("goto", 2, "g2", "active")
        assert task(session, "r1", op="hold").ok
        fly(1)
        st = status.wait_for(lambda s: s.tick == 801 and s.mode == "hold")
        assert st.goal_state == "none" and st.goal_position_m is None
    finally:
        stats = agent.stop_ok()
        status.close()
        fake.close()
    assert stats["restarts"] == 1 and stats["dropped"] == 0 and stats["ticks"] == 972, stats
    st = status.items[-1]
    assert st.mode == "off"  # its last word


def test_without_its_robot_in_the_world_it_gives_up_or_stops_cleanly(router, session):
    """The simulator does not know the robot (and no --vehicle): the agent retries
    describe until --describe-timeout-s, then exits 1 saying why; SIGTERM while
    it waits exits 0."""
    fake = FakeSim(session, World(WorldConfig()))
    seen = threading.Event()
    probe = session.declare_subscriber(KEYS.alive_all(), lambda s: None)  # keeps the router busy
    try:
        a = Proc(["agent", "--id", "r1", "--connect", router, "--describe-timeout-s", "1"])
        assert a.proc.wait(timeout=30) == 1
        a.stop()
        assert "holds no robot 'r1'" in a.stderr, a.stderr
        b = Proc(["agent", "--id", "r2", "--connect", router])
        orig = fake._on_query

        def on_query(q: zenoh.Query) -> None:
            seen.set()
            orig(q)

        fake.queryable.undeclare()
        fake.queryable = session.declare_queryable(KEYS.world(), on_query)
        assert seen.wait(30), "the agent never asked the simulator"
        assert b.stop() == 0  # SIGTERM while waiting for its robot
        assert not any("ready" in ln for ln in b.seen)
    finally:
        probe.undeclare()
        fake.close()


# ---------------------------------------------------------------------------
# With the real simulator
# ---------------------------------------------------------------------------


class TruthLog:
    """Every TruthFrame, by tick."""

    def __init__(self, session: zenoh.Session) -> None:
        self.frames: dict[int, wire.TruthFrame] = {}
        self.drops = net.DropCounter()
        self.sub = session.declare_subscriber(
            KEYS.truth_frame(),
            net.guarded(
                lambda k, m: self.frames.__setitem__(m.tick, m), wire.TruthFrame, self.drops
            ),
        )

    def close(self) -> None:
        self.sub.undeclare()
        assert self.drops.total == 0


def assert_frame_is(frame: wire.TruthFrame, world: World) -> None:
    tb = world.truth_batch()
    assert frame.tick == tb.tick and frame.body_ids == tb.ids
    np.testing.assert_array_equal(np.array(frame.position_m), tb.position_m)
    np.testing.assert_array_equal(np.array(frame.quat_wxyz), tb.quat_wxyz)
    np.testing.assert_array_equal(np.array(frame.velocity_m_s), tb.velocity_m_s)
    np.testing.assert_array_equal(np.array(frame.omega_rad_s), tb.omega_rad_s)


def sim_proc(world_file: Path, router: str, duration_s: float) -> Proc:
    # A long step timeout: on a loaded machine a slow tick must not become motors-off.
    return Proc(
        [
            "sim",
            "--world",
            str(world_file),
            "--connect",
            router,
            "--duration",
            f"{duration_s}",
            "--step-timeout-ms",
            "10000",
            "--start-timeout-s",  # and a slow agent start must not start tick 0 without it
            "300",
        ],
        ready="cobot sim: ready",
    )


TWO_ROBOTS = """
    name = "two"
    seed = 4
    [world]
    noise = "paper"
    [[robots]]
    id = "a"
    position_m = [-0.6, 0.0, 1.0]
    [[robots]]
    id = "b"
    position_m = [0.6, 0.0, 1.0]
"""


def test_two_agents_swap_head_on_keeping_the_safety_distance(router, session, tmp_path):
    """Two agents cross through each other's start: each senses the other (its
    Sensors' neighbours) and its safety filter keeps them apart; ground truth never
    closer than the safety distance, both reach their goals, and the run equals an
    in-process run of two autopilots (paper noise, so with their state estimators)
    fed the same sensed neighbours."""
    f = write(tmp_path, "two.toml", TWO_ROBOTS)
    truth = TruthLog(session)
    status = {r: StatusLog(session, r) for r in ("a", "b")}
    yaw = {
        r: so3.rot_to_quat(so3.euler_xyz_to_rot((0.0, 0.0, d))) for r, d in (("a", 30), ("b", -45))
    }
    goals = {
        "a": Goal((0.6, 0.0, 1.0), tuple(yaw["a"].tolist()), hold_s=0.2, task_id="ta"),
        "b": Goal((-0.6, 0.0, 1.0), tuple(yaw["b"].tolist()), hold_s=0.2, task_id="tb"),
    }
    sim = sim_proc(f, router, 9.0)
    agents = [AgentProc(router, r, "--await-task", "--neighbour-wait-ms", "5000") for r in "ab"]
    stats = []
    try:
        for r, g in goals.items():
            reply = goto(session, r, g)
            assert reply.ok and "tick" not in reply.detail  # taken before tick 0
        assert sim.proc.wait(timeout=50) == 0
        for r in "ab":
            status[r].wait_for(lambda s: s.goal_state == "reached" and s.goal_seq == 1)
    finally:
        stats = [a.stop_ok() for a in agents]
        sim.stop()
        for s in status.values():
            s.close()
        truth.close()
    assert all(s["late_neighbour_ticks"] == 0 and s["dropped"] == 0 for s in stats), stats
    world = build_world(load_world_file(f))
    aps = {r: autopilot_for(world, r) for r in "ab"}
    for r, g in goals.items():
        aps[r].goto(g)
    safety_m = aps["a"].safety.safety_distance_m
    reached_at: dict[str, int] = {}
    closest = math.inf
    for k in range(900):
        frame = truth.frames[k]
        assert_frame_is(frame, world)
        p = np.array(frame.position_m)
        closest = min(closest, float(np.linalg.norm(p[0] - p[1])))
        s = world.sensors_batch()
        near = sensed_in_process(world)
        cmds = {}
        for i, r in enumerate(s.ids):
            out = aps[r].update(s.time_s, s.state(i), near[i].positions_m, near[i].velocities_m_s)
            cmds[r] = out.commands
            if out.goal_state == "reached":
                reached_at.setdefault(r, k)
        world.step(cmds)
    assert_frame_is(truth.frames[900], world)
    assert safety_m <= closest < 0.7, (closest, safety_m)  # they did come close
    for r, g in goals.items():
        assert np.linalg.norm(world.truth(r).position_m - g.position_m) < g.tolerance_m
        # the agent said "reached" at the same tick (published at once, stamped with it)
        first = min(st.tick for st in status[r].items if st.goal_state == "reached")
        assert first == reached_at[r]


BLOCKED = """
    name = "blocked"
    seed = 2
    [world]
    noise = "none"
    [[robots]]
    id = "a"
    position_m = [-0.9, 0.0, 1.0]
    [[robots]]
    id = "b"
    position_m = [0.0, 0.0, 1.0]
"""


def test_a_killed_neighbour_stays_an_obstacle(router, session, tmp_path):
    """b's agent is SIGKILLed while b holds in a's path: the sim flies b with its
    motors off and says so; a still senses b (the sim's neighbours: b's body is
    still there), goes round it at the safety distance and reaches its goal."""
    f = write(tmp_path, "blocked.toml", BLOCKED)
    truth = TruthLog(session)
    status = StatusLog(session, "a")
    events: list[wire.Event] = []
    drops = net.DropCounter()
    ev_sub = session.declare_subscriber(
        KEYS.events(), net.guarded(lambda k, m: events.append(m), wire.Event, drops)
    )
    goal = Goal((0.9, 0.0, 1.0), hold_s=0.2, task_id="ta")
    sim = sim_proc(f, router, 16.0)
    a = AgentProc(router, "a", "--await-task")
    b = AgentProc(router, "b", "--await-task")
    try:
        assert task(session, "b", op="hold").ok
        assert goto(session, "a", goal).ok
        assert wait_until(lambda: len(truth.frames) > 100, 30)
        b.stop(signal.SIGKILL)
        st = status.wait_for(lambda s: s.goal_state == "reached", 40)
        assert st.task_id == "ta"
        assert sim.stop() == 0
    finally:
        stats = a.stop_ok()
        sim.stop()
        ev_sub.undeclare()
        status.close()
        truth.close()
    gone = [e for e in events if e.kind == "robot_timeout" and e.bodies == ("b",)]
    assert gone and gone[0].detail["reason"] == "agent_gone"
    frames = [truth.frames[k] for k in sorted(truth.frames)]
    p = np.array([fr.position_m for fr in frames])  # (T, 2, 3): a, b
    d = np.linalg.norm(p[:, 0] - p[:, 1], axis=1)
    safety_m = envelope_radius_m(space_cobot()) * 2 + AutopilotParams().clearance_m
    assert d.min() >= safety_m - 1e-3, d.min()
    assert np.linalg.norm(p[-1, 0] - goal.position_m) < goal.tolerance_m
    assert np.linalg.norm(p[-1, 1] - p[0, 1]) < 0.05  # b floated where it was
    assert stats["dropped"] == 0


def test_the_goal_queue_is_bounded(session):
    """An in-process Agent on a live session: queued gotos beyond MAX_QUEUED_GOALS
    are refused (memory stays bounded), a replacing goto still goes through."""
    opts = AgentOptions(robot_id="q1", await_task=True)
    agent = Agent(session, KEYS, opts, space_cobot("q1"), ModuleBox(), PERIOD_S)
    try:
        g = {"op": "goto", "position_m": (0.0, 0.0, 1.0), "quat_wxyz": (1, 0, 0, 0)}
        for i in range(MAX_QUEUED_GOALS):  # no update yet: all wait in the queue
            r = task(session, "q1", task_id=f"g{i}", queue=True, **g)
            assert r.ok and r.detail["goal_seq"] == i + 1
        assert agent.token_declared is False  # --await-task: the worker declares it
        r = task(session, "q1", task_id="more", queue=True, **g)
        assert not r.ok and r.reason == f"queue: {MAX_QUEUED_GOALS} goals are queued already"
        r = task(session, "q1", task_id="fresh", **g)
        assert r.ok and r.detail["goal_seq"] == 1 and len(agent.autopilot.queued) == 1
    finally:
        agent.close()
