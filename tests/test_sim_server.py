"""The simulator server, ``cobot sim``: real processes over real Zenoh on loopback.

A module-wide ``cobot router`` runs on a free port; each test starts ``cobot sim``
as a subprocess and drives it with small test-side agents (a liveliness token and
``Sensors(k) -> Motors(k)``). Physics over the wire is checked bit for bit
against an in-process :class:`sim.world.World` given the same commands. Every
subprocess is stopped and reaped, and checked to be gone.
"""

from __future__ import annotations

import dataclasses
import json
import math
import signal
import sys
import textwrap
import threading
import time
from collections.abc import Callable
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from cobot_procs import Proc, wait_until

from cobot import net, so3, wire
from cobot.errors import UsageError
from cobot.vehicle import space_cobot
from launch.cli import main as cli_main
from sim.config import WorldConfig
from sim.server import (
    CommandGate,
    SimOptions,
    build_world,
    load_world_file,
)
from sim.world import World

pytestmark = pytest.mark.timeout(60)
KEYS = wire.Keys()
N_ROTORS = 6


def command(robot_index: int, tick: int) -> tuple[float, ...]:
    """A smooth, tick-dependent command, the same in the sim run and the replay."""
    return tuple(0.3 * math.sin(0.2 * tick + robot_index + 0.7 * j) for j in range(N_ROTORS))


def sim_argv(world: Path, router: str, *flags: str) -> list[str]:
    return [sys.executable, "-m", "launch.cli", "sim", "--world", str(world), "--connect", router]


class Sim(Proc):
    """``cobot sim``, started and present: its token ``sim/world`` is seen on ``session``
    (declared after its queryable, so queries reach it from then on)."""

    def __init__(self, session: zenoh.Session, world: Path, router: str, *flags: str) -> None:
        super().__init__([*sim_argv(world, router), *flags], ready="cobot sim: ready")

        def present() -> bool:
            return any(r.ok for r in session.liveliness().get(KEYS.world(), timeout=2.0))

        if not wait_until(present):
            self.stop(signal.SIGKILL)
            pytest.fail("the sim's liveliness token never appeared")

    def final_stats(self) -> dict:
        """The counters of the ``stopped`` line (call after :meth:`stop`)."""
        while self.next_line(0.0):
            pass
        stopped = [ln for ln in self.seen if ln.startswith("cobot sim: stopped")]
        assert stopped, self.seen
        return json.loads(stopped[-1].split(", ", 1)[1])


class Listener:
    """Collects clock ticks, truth frames, events and (optionally) sensors."""

    def __init__(self, session: zenoh.Session, sensors: bool = False) -> None:
        self.clock: list[wire.Clock] = []
        self.truth: dict[int, wire.TruthFrame] = {}
        self.events: list[wire.Event] = []
        self.sensors: dict[tuple[str, int], wire.Sensors] = {}
        self.drops = net.DropCounter()
        g = net.guarded
        self.subs = [
            session.declare_subscriber(
                KEYS.clock(), g(lambda k, m: self.clock.append(m), wire.Clock, self.drops)
            ),
            session.declare_subscriber(
                KEYS.truth_frame(),
                g(lambda k, m: self.truth.__setitem__(m.tick, m), wire.TruthFrame, self.drops),
            ),
            session.declare_subscriber(
                KEYS.events(), g(lambda k, m: self.events.append(m), wire.Event, self.drops)
            ),
        ]
        if sensors:
            self.subs.append(
                session.declare_subscriber(
                    KEYS.sensors_all(),
                    g(
                        lambda k, m: self.sensors.__setitem__((m.robot_id, m.tick), m),
                        wire.Sensors,
                        self.drops,
                    ),
                )
            )

    def of_kind(self, kind: str) -> list[wire.Event]:
        return [e for e in list(self.events) if e.kind == kind]

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        assert self.drops.total == 0


class FakeAgent:
    """Plays a robot agent: a liveliness token, and Motors(k) for every Sensors(k).

    ``skip`` ticks get no answer, nor does anything after ``max_answers``;
    ``before(k)`` runs before answering tick ``k``; ``still``: motors off (zeros);
    ``armed``: the ports its motors arm; ``sensors``: every Sensors heard, by tick.
    """

    def __init__(
        self,
        session: zenoh.Session,
        robot_id: str,
        index: int,
        skip: Callable[[int], bool] = lambda k: False,
        before: Callable[[int], None] | None = None,
        token: bool = True,
        max_answers: int | None = None,
        still: bool = False,
        armed: tuple[str, ...] = (),
    ) -> None:
        self.session, self.robot_id, self.index = session, robot_id, index
        self.skip, self.before, self.max_answers = skip, before, max_answers
        self.still, self.armed = still, armed
        self.sensors: dict[int, wire.Sensors] = {}
        self.answered: list[int] = []
        self.errors: list[BaseException] = []
        self.sub = session.declare_subscriber(KEYS.sensors(robot_id), self._on_sensors)
        # Subscriber first, token second: once the sim sees the token, we hear its sensors.
        self.token = session.liveliness().declare_token(KEYS.alive(robot_id)) if token else None

    def _on_sensors(self, sample: zenoh.Sample) -> None:
        try:
            msg = wire.decode(wire.Sensors, sample.payload.to_bytes())
            self.sensors[msg.tick] = msg
            if self.skip(msg.tick) or len(self.answered) == self.max_answers:
                return
            if self.before is not None:
                self.before(msg.tick)
            u = (0.0,) * N_ROTORS if self.still else command(self.index, msg.tick)
            m = wire.Motors(
                robot_id=self.robot_id, tick=msg.tick, commands=u, armed_ports=self.armed
            )
            self.session.put(KEYS.motors(self.robot_id), wire.encode(m))
            self.answered.append(msg.tick)
        except BaseException as exc:  # surfaced by close()
            self.errors.append(exc)

    def close(self) -> None:
        self.sub.undeclare()
        if self.token is not None:
            self.token.undeclare()
        assert not self.errors, self.errors


# A fake agent in its own process, so that it can die by SIGKILL at a given tick.
AGENT_SCRIPT = textwrap.dedent(
    """
    import math, os, signal, sys, time
    from cobot import net, wire
    endpoint, robot_id, index, die_at = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
    keys = wire.Keys()

    def command(i, k):
        return tuple(0.3 * math.sin(0.2 * k + i + 0.7 * j) for j in range(6))

    with net.open_session(net.NetConfig(connect=(endpoint,))) as s:
        def on_sensors(sample):
            msg = wire.decode(wire.Sensors, sample.payload.to_bytes())
            if msg.tick >= die_at:
                os.kill(os.getpid(), signal.SIGKILL)
            m = wire.Motors(robot_id=robot_id, tick=msg.tick, commands=command(index, msg.tick))
            s.put(keys.motors(robot_id), wire.encode(m))
        sub = s.declare_subscriber(keys.sensors(robot_id), on_sensors)
        token = s.liveliness().declare_token(keys.alive(robot_id))
        print("ready", flush=True)
        time.sleep(60)
    """
)


def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def frames_equal(frame: wire.TruthFrame, world: World) -> None:
    tb = world.truth_batch()
    assert frame.tick == tb.tick and frame.body_ids == tb.ids
    np.testing.assert_array_equal(np.array(frame.position_m), tb.position_m)
    np.testing.assert_array_equal(np.array(frame.quat_wxyz), tb.quat_wxyz)
    np.testing.assert_array_equal(np.array(frame.velocity_m_s), tb.velocity_m_s)
    np.testing.assert_array_equal(np.array(frame.omega_rad_s), tb.omega_rad_s)


def sensors_equal(msg: wire.Sensors, world: World) -> None:
    b = world.sensors_batch([msg.robot_id])
    assert (msg.tick, msg.time_s) == (b.tick, b.time_s)
    np.testing.assert_array_equal(msg.position_m, b.position_m[0])
    np.testing.assert_array_equal(msg.velocity_m_s, b.velocity_m_s[0])
    np.testing.assert_array_equal(msg.quat_wxyz, b.quat_wxyz[0])
    np.testing.assert_array_equal(msg.omega_rad_s, b.omega_rad_s[0])


def query(s: zenoh.Session, request: wire.WorldRequest) -> wire.WorldReply:
    return net.request(s, KEYS.world(), request, wire.WorldReply, timeout_s=5.0)


def raw_query(s: zenoh.Session, payload: bytes | None) -> str:
    """Send raw bytes as a world query; return the refusal's reason."""
    replies = list(s.get(KEYS.world(), payload=payload, timeout=5.0))
    assert len(replies) == 1 and replies[0].ok is None, replies
    return wire.decode(wire.ErrorReply, replies[0].err.payload.to_bytes()).reason


def stats_of(reply: wire.WorldReply) -> dict:
    assert reply.ok
    return json.loads(reply.reason)


# ---------------------------------------------------------------------------
# The pure parts: options, world files, the command gate
# ---------------------------------------------------------------------------

TWO_ROBOTS = """
    name = "two"
    seed = 3
    [world]
    noise = "paper"
    [[robots]]
    id = "r1"
    position_m = [-1.0, 0.0, 1.0]
    [[robots]]
    id = "r2"
    position_m = [1.0, 0.0, 1.0]
    attitude_deg = [10.0, 20.0, 30.0]
    [[payloads]]
    id = "box"
    mass_kg = 1.5
    radius_m = 0.1
    position_m = [1.0, 0.0, 1.4]
    attach_to = "r2"
"""


def two_robot_world(seed: int) -> World:
    """TWO_ROBOTS built by hand: the mapping from the file is checked, not reused."""
    w = World(WorldConfig(seed=seed, noise="paper"))
    w.add_robot("r1", space_cobot("r1"), [-1.0, 0.0, 1.0])
    q = so3.rot_to_quat(so3.euler_xyz_to_rot((10.0, 20.0, 30.0)))
    w.add_robot("r2", space_cobot("r2"), [1.0, 0.0, 1.0], q)
    w.add_payload("box", 1.5, 0.1, [1.0, 0.0, 1.4])
    w.attach("r2", "box")
    return w


def test_scenario_file_builds_the_world(tmp_path):
    setup = load_world_file(write(tmp_path, "two.toml", TWO_ROBOTS))
    assert setup.config == WorldConfig(seed=3, noise="paper")
    assert load_world_file(tmp_path / "two.toml", seed=11).config.seed == 11
    built, by_hand = build_world(setup), two_robot_world(3)
    assert built.body_ids == by_hand.body_ids == ("r1", "r2", "box")
    assert built.attached_to("box") == ("r2",)
    for w in (built, by_hand):
        w.step({"r1": command(0, 0), "r2": command(1, 0)}, n_periods=3)
    np.testing.assert_array_equal(built.truth_batch().position_m, by_hand.truth_batch().position_m)


def test_plain_world_file_takes_every_world_key(tmp_path):
    f = write(
        tmp_path,
        "w.toml",
        """
        [world]
        module_min_m = [-2.0, -2.0, 0.0]
        module_max_m = [2.0, 2.0, 3.0]
        seed = 5
        motor_time_constant_s = 0.02
        cabin_drag = {quadratic_n_s2_m2 = 0.07}
        """,
    )
    setup = load_world_file(f)
    assert setup.robots == () and setup.config.seed == 5
    assert setup.config.motor_time_constant_s == 0.02
    assert setup.config.module.max_m == (2.0, 2.0, 3.0)
    assert load_world_file(f, seed=9).config.seed == 9


@pytest.mark.parametrize(
    "text, match",
    [
        ("[world\n", "not valid TOML"),
        ("[world]\nwobble = 1\n", r"world\.wobble: unknown key"),
        ("[world]\nphysics_dt_s = -1.0\n", r"physics_dt_s"),
        ("[[robots]]\nid = 'a'\n", r"robots\[0\]\.position_m: missing"),
        ("[[robots]]\nid = 'a'\nposition_m = [9.0, 0.0, 1.0]\n", "outside the module"),
    ],
)
def test_bad_world_files_name_the_problem(tmp_path, text, match):
    with pytest.raises(UsageError, match=match):
        load_world_file(write(tmp_path, "bad.toml", text))


def test_cli_errors_exit_2_before_any_network(tmp_path, capsys):
    assert cli_main(["sim", "--world", str(tmp_path / "missing.toml")]) == 2
    assert "--world" in capsys.readouterr().err
    f = write(tmp_path, "w.toml", "[world]\n")
    assert cli_main(["sim", "--world", str(f), "--truth-every", "0"]) == 2
    assert "--truth-every" in capsys.readouterr().err
    overlap = TWO_ROBOTS.replace("position_m = [1.0, 0.0, 1.0]", "position_m = [-0.9, 0.0, 1.0]")
    assert cli_main(["sim", "--world", str(write(tmp_path, "o.toml", overlap))]) == 2
    assert "overlaps" in capsys.readouterr().err


@pytest.mark.parametrize(
    "kw, flag",
    [
        ({"step_timeout_ms": 0.0}, "--step-timeout-ms"),
        ({"duration_s": math.nan}, "--duration"),
        ({"start_timeout_s": -1.0}, "--start-timeout-s"),
        ({"command_timeout_ms": math.inf}, "--command-timeout-ms"),
        ({"truth_every": 1.5}, "--truth-every"),
    ],
)
def test_options_name_the_bad_flag(kw, flag):
    with pytest.raises(UsageError, match=flag):
        SimOptions(**kw)


def test_gate_accepts_only_the_current_tick_and_the_right_rotor_count():
    g = CommandGate()
    g.set_robots({"a": 6, "b": 12})
    g.token("a", True)
    assert g.open_tick(4) == frozenset({"a"})  # b has no agent: not waited for
    six = np.zeros(6)
    assert g.offer_motors("ghost", 4, six)[0] == "malformed"
    assert "has 12 rotors, got 6" in g.offer_motors("b", 4, six)[1]
    assert g.offer_motors("a", 3, six) == ("stale", "motors for tick 3 at tick 4")
    assert g.offer_motors("a", 4, six) is None
    assert g.offer_motors("a", 4, np.ones(6))[0] == "stale"  # the first one counts
    result = g.wait_tick(time.monotonic() + 5.0)  # complete: returns at once
    assert result.missed == () and result.gone == ()
    np.testing.assert_array_equal(result.commands["a"], six)


def test_gate_wait_ends_at_the_deadline_or_when_a_token_goes():
    g = CommandGate()
    g.set_robots({"a": 6, "b": 6})
    g.token("a", True)
    g.token("b", True)
    g.open_tick(0)
    g.offer_motors("a", 0, np.zeros(6))
    r = g.wait_tick(time.monotonic() + 0.02)
    assert r.missed == ("b",) and set(r.commands) == {"a"}
    g.open_tick(1)
    threading.Timer(0.05, g.token, ("b", False)).start()
    g.offer_motors("a", 1, np.zeros(6))
    r = g.wait_tick(time.monotonic() + 30.0)  # b's token going ends the wait
    assert r.gone == ("b",) and r.missed == ()
    # A token that appears during a tick counts from the next tick on.
    g.open_tick(2)
    g.token("b", True)
    g.offer_motors("a", 2, np.zeros(6))
    assert g.wait_tick(time.monotonic() + 30.0).missed == ()
    assert g.open_tick(3) == frozenset({"a", "b"})
    g.offer_motors("a", 3, np.zeros(6))
    # A queued query interrupts the wait; a stop ends it.
    g.push_query("q")
    assert g.wait_tick(time.monotonic() + 30.0) is None
    assert g.pop_queries() == ["q"]
    g.wake(stop=True)
    assert g.wait_tick(time.monotonic() + 30.0).missed == ("b",)


def test_gate_realtime_holds_the_last_command_until_it_is_too_old():
    now = [100.0]
    g = CommandGate(realtime=True, clock=lambda: now[0])
    g.set_robots({"a": 6, "b": 6})
    g.offer_motors("a", 7, np.full(6, 0.1))
    g.offer_motors("b", 0, np.full(6, 0.2))  # any tick: real time keeps the latest
    now[0] += 0.05
    g.offer_motors("b", 1, np.full(6, 0.3))
    now[0] += 0.06
    fresh, old = g.held_commands(0.1)
    assert old == ("a",) and list(fresh) == ["b"]
    np.testing.assert_array_equal(fresh["b"], np.full(6, 0.3))
    g.set_robots({"a": 6})  # b removed: its command goes too
    assert g.held_commands(1.0)[0].keys() == {"a"}


# ---------------------------------------------------------------------------
# Lockstep over the wire
# ---------------------------------------------------------------------------


def motors_garbage(tick: int) -> list[tuple[str, bytes]]:
    """Malformed motors for robot r1 at ``tick``: (key, payload); each must be counted."""
    good = wire.encode(wire.Motors(robot_id="r1", tick=tick, commands=(0.1,) * 6))

    def packed(**fields: object) -> bytes:
        return msgpack.packb({"type": "motors", "schema": 1, **fields})

    r1 = KEYS.motors("r1")
    return [
        (r1, b"\xc1\xff garbage"),
        (r1, good[:-5]),  # truncated
        (r1, packed(robot_id="r1", tick="five", commands=[0.1] * 6)),  # wrong type
        (r1, packed(robot_id="r1", tick=tick, commands=[math.nan] * 6)),
        (r1, packed(robot_id="r1", tick=tick, commands=[0.1] * 100_000)),  # huge
        (r1, packed(robot_id="r1", tick=tick, commands=[0.1] * 5)),  # 5 of 6 rotors
        (r1, wire.encode(wire.Motors(robot_id="r2", tick=tick, commands=(0.1,) * 6))),
        (
            KEYS.motors("ghost"),
            wire.encode(wire.Motors(robot_id="ghost", tick=tick, commands=(0.1,))),
        ),
    ]


def world_garbage() -> list[bytes | None]:
    spawn = wire.encode(wire.WorldRequest(op="spawn_robot", body_id="x", vehicle=space_cobot("x")))
    d = msgpack.unpackb(spawn)
    nan = dict(d, position_m=[math.nan, 0.0, 0.0])
    huge = dict(d, position_m=[0.0] * 200_000)
    return [
        None,  # no payload
        b"\x00\x01garbage",
        spawn[:-7],  # truncated
        wire.encode(wire.Motors(robot_id="r1", tick=0, commands=(0.0,))),  # another type
        msgpack.packb(nan),
        msgpack.packb(huge),
        msgpack.packb({"type": "world_request", "schema": 1, "op": "explode"}),
    ]


def test_lockstep_over_the_wire_equals_the_in_process_world(tmp_path, router, session):
    """Two agents, paper noise, a welded payload: every Sensors and TruthFrame over
    the wire equals the in-process world's, bit for bit, despite garbage on the
    motors and world keys."""
    f = write(tmp_path, "two.toml", TWO_ROBOTS)
    listener = Listener(session, sensors=True)
    sim = Sim(session, f, router, "--seed", "11", "--duration", "0.3", "--step-timeout-ms", "2000")
    try:
        # Before tick 0 the sim waits for its agents, and answers queries meanwhile.
        reasons = [raw_query(session, g) for g in world_garbage()]
        assert "no payload" in reasons[0] and "nan" in reasons[4].lower()
        assert "explode" in reasons[6]
        described = query(session, wire.WorldRequest(op="describe"))
        assert described.tick == 0 and [b.body_id for b in described.bodies] == ["r1", "r2", "box"]
        assert stats_of(described)["dropped"] == len(world_garbage())

        def inject(tick: int) -> None:
            if tick == 5:
                for key, payload in motors_garbage(tick):
                    session.put(key, payload)
                # Stale: the previous tick and a future one.
                for k in (4, 99):
                    m = wire.Motors(robot_id="r1", tick=k, commands=(1.0,) * 6)
                    session.put(KEYS.motors("r1"), wire.encode(m))

        # A liveliness token whose chunk is no robot id: counted, nobody waits for it.
        bad_token = session.liveliness().declare_token("cobot/robot/bad.id/alive")
        agents = [FakeAgent(session, "r1", 0, before=inject), FakeAgent(session, "r2", 1)]
        assert sim.wait() == 0
    finally:
        sim.stop(signal.SIGKILL)
    stats = sim.final_stats()
    bad_token.undeclare()
    for a in agents:
        a.close()
    listener.close()

    assert stats["dropped_by_key"] == {
        KEYS.motors("r1"): 7,
        KEYS.motors("ghost"): 1,
        KEYS.world(): len(world_garbage()),
        "cobot/robot/bad.id/alive": 1,
    }
    assert stats["stale_motors"] >= 2  # ticks 4 and 99 (the final tick's answers may add)
    assert stats["timed_out_ticks"] == {} and stats["step_timeouts"] == 0
    assert not listener.of_kind("robot_timeout")
    assert [c.tick for c in listener.clock] == list(range(31))
    assert all(c.mode == "lockstep" and c.dt_s == 0.01 for c in listener.clock)

    world = two_robot_world(seed=11)
    for k in range(30):
        frames_equal(listener.truth[k], world)
        for r in ("r1", "r2"):
            sensors_equal(listener.sensors[(r, k)], world)
        world.step({"r1": command(0, k), "r2": command(1, k)})
    frames_equal(listener.truth[30], world)


THREE_ROBOTS = """
    seed = 2
    [[robots]]
    id = "a"
    position_m = [-2.0, 0.0, 1.0]
    [[robots]]
    id = "b"
    position_m = [0.0, 0.0, 1.0]
    [[robots]]
    id = "c"
    position_m = [2.0, 0.0, 1.0]
"""


def test_lockstep_steps_without_a_silent_or_vanished_agent(tmp_path, router, session):
    """b stays silent for ticks 5-7 (token kept): after one bounded wait (tick 5) it
    is not waited for until it answers, flying with motors off, one robot_timeout.
    Its answer to tick 8 counts if it comes before the step (a's answer ends the
    wait now), else it is late and b is waited for again from tick 9. c's agent
    dies by SIGKILL at tick 10: its token goes, and nobody waits for it again."""
    f = write(tmp_path, "three.toml", THREE_ROBOTS)
    listener = Listener(session)
    sim = Sim(session, f, router, "--duration", "0.4", "--step-timeout-ms", "150")
    c_agent = Proc([sys.executable, "-c", AGENT_SCRIPT, router, "c", "2", "10"], "ready")
    try:
        agents = [
            FakeAgent(session, "a", 0),
            FakeAgent(session, "b", 1, skip=lambda k: 5 <= k <= 7),
        ]
        assert sim.wait() == 0
        assert c_agent.wait() == -signal.SIGKILL
    finally:
        sim.stop(signal.SIGKILL)
        c_agent.stop(signal.SIGKILL)
    stats = sim.final_stats()
    for a in agents:
        a.close()
    listener.close()

    timeouts = {e.bodies: e for e in listener.of_kind("robot_timeout")}
    assert set(timeouts) == {("b",), ("c",)}  # once per outage
    assert (timeouts[("b",)].tick, timeouts[("b",)].detail["reason"]) == (5, "no_motors")
    assert (timeouts[("c",)].tick, timeouts[("c",)].detail["reason"]) == (10, "agent_gone")
    b_off = stats["timed_out_ticks"]["b"]
    assert b_off in (3, 4)  # ticks 5-7, and 8 if its answer came after a's
    assert stats["timed_out_ticks"] == {"b": b_off, "c": 30}  # c: ticks 10-39
    assert stats["step_timeouts"] == 1  # only b's first: c's token went before its deadline

    world = World(WorldConfig(seed=2))
    for r, x in (("a", -2.0), ("b", 0.0), ("c", 2.0)):
        world.add_robot(r, space_cobot(r), [x, 0.0, 1.0])
    for k in range(40):
        frames_equal(listener.truth[k], world)
        cmds = {"a": command(0, k)}
        if not 5 <= k < 5 + b_off:
            cmds["b"] = command(1, k)
        if k < 10:
            cmds["c"] = command(2, k)
        world.step(cmds)
    frames_equal(listener.truth[40], world)


CREW_NEAR = """
    seed = 4
    [world]
    noise = "paper"
    obstacle_range_m = 1.5
    [[robots]]
    id = "r1"
    position_m = [0.0, 0.0, 1.0]
    [[crew]]
    id = "walker"
    # 2 m/s towards r1: its surface comes within 1.5 m at x = 1.75 m, t = 0.225 s
    path = [[0.0, 2.2, 0.0, 1.0], [0.3, 1.6, 0.0, 1.0]]
    [[crew]]
    id = "far"
    path = [[0.0, -3.0, 2.0, 4.0]]
"""


def test_sensors_carry_the_crew_within_range_and_not_beyond(tmp_path, router, session):
    """The crew member walking up is in r1's Sensors from the tick its sphere is
    within obstacle_range_m, with its true position, velocity and radius (the robot's
    own reading is noisy); the one across the module never is."""
    f = write(tmp_path, "crew.toml", CREW_NEAR)
    sim = Sim(session, f, router, "--duration", "0.3", "--step-timeout-ms", "2000")
    try:
        agent = FakeAgent(session, "r1", 0, still=True)
        assert sim.wait() == 0
    finally:
        sim.stop(signal.SIGKILL)
    agent.close()
    got = agent.sensors
    assert sorted(got) == list(range(31))
    world = build_world(load_world_file(f))
    for k in range(31):
        msg = got[k]
        walker = world.truth("walker")
        gap = float(np.linalg.norm(walker.position_m - world.truth("r1").position_m)) - 0.25
        if gap > 1.5:
            assert msg.obstacles is None, k
        else:
            assert msg.obstacles is not None, k
            (ob,) = msg.obstacles  # not "far"
            assert ob.body_id == "walker" and ob.radius_m == 0.25
            assert ob.position_m == tuple(walker.position_m.tolist())
            assert ob.velocity_m_s == tuple(walker.velocity_m_s.tolist())
            v = [-2.0, 0.0, 0.0] if k < 30 else [0.0, 0.0, 0.0]  # stopped at its end
            np.testing.assert_allclose(ob.velocity_m_s, v, atol=1e-9)
        world.step({"r1": (0.0,) * N_ROTORS})
    # Sensed from tick 23 (t = 0.23 s, the walker's surface 1.49 m away) to the end.
    assert [k for k in range(31) if got[k].obstacles] == list(range(23, 31))


# ---------------------------------------------------------------------------
# World queries, robots joining, signals
# ---------------------------------------------------------------------------


def test_world_queries_and_a_robot_joining(tmp_path, router, session):
    f = write(
        tmp_path,
        "empty.toml",
        """
        [world]
        module_min_m = [-3.0, -3.0, 0.0]
        module_max_m = [3.0, 3.0, 3.0]
        motor_time_constant_s = 0.02
        """,
    )
    listener = Listener(session)
    sim = Sim(session, f, router, "--step-timeout-ms", "100", "--truth-every", "5")
    agent = None
    try:
        d = query(session, wire.WorldRequest(op="describe"))
        assert d.ok and d.bodies == () and d.control_period_s == 0.01
        assert (d.module_min_m, d.module_max_m) == ((-3.0, -3.0, 0.0), (3.0, 3.0, 3.0))

        cobot = space_cobot("r1")
        spawn = wire.WorldRequest(
            op="spawn_robot", body_id="r1", vehicle=cobot, position_m=(0.0, 0.0, 1.0)
        )
        r = query(session, spawn)
        assert r.ok and r.body_id == "r1" and r.bodies[0].vehicle == cobot
        assert r.bodies[0].position_m == (0.0, 0.0, 1.0) and r.bodies[0].kind == "robot"
        assert wait_until(lambda: listener.of_kind("spawned"))
        assert listener.of_kind("spawned")[0].bodies == ("r1",)

        def refused(req: wire.WorldRequest) -> str:
            reply = query(session, req)
            assert not reply.ok
            return reply.reason

        assert "already exists" in refused(spawn)
        assert "outside the module" in refused(
            wire.replace(spawn, body_id="r2", position_m=(9.0, 0.0, 1.0))
        )
        assert "overlaps body 'r1'" in refused(
            wire.replace(spawn, body_id="r3", position_m=(0.1, 0.0, 1.0))
        )
        parcel = dataclasses.replace(space_cobot("p1", mass_kg=2.0, radius_m=0.1), rotors=())
        p = query(
            session,
            wire.WorldRequest(
                op="spawn_payload", body_id="p1", vehicle=parcel, position_m=(2, 2, 2)
            ),
        )
        assert p.ok and p.bodies[0].kind == "payload" and p.bodies[0].mass_declared
        pv = p.bodies[0].vehicle  # rotor-less: its mass, its grip on top, its sphere
        assert pv is not None and pv.n_rotors == 0 and pv.mass.mass_kg == 2.0
        assert [(x.name, x.position_m) for x in pv.ports] == [("grip", (0.0, 0.0, 0.1))]
        # a dock: without a "dock" port its port is the pose's origin, along its +z; its
        # box (the vehicle's radius across, its height deep) lies behind the port
        dock = wire.WorldRequest(
            op="spawn_dock", body_id="d1", vehicle=parcel, position_m=(1.0, 1.0, 0.28)
        )
        assert "d1" in refused(wire.replace(dock, position_m=(1.0, 1.0, 0.2)))
        r = query(session, dock)
        assert r.ok and r.bodies[0].kind == "dock"
        assert r.bodies[0].position_m == (1.0, 1.0, 0.28)
        dv = r.bodies[0].vehicle
        assert dv is not None and [(x.name, x.position_m, x.axis) for x in dv.ports] == [
            ("dock", (0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
        ]
        assert r.bodies[0].armed_ports == ("dock",)
        assert "unknown body 'ghost'" in refused(wire.WorldRequest(op="remove", body_id="ghost"))
        assert "unknown body 'ghost'" in refused(wire.WorldRequest(op="describe", body_id="ghost"))
        d = query(session, wire.WorldRequest(op="describe"))
        assert [(b.body_id, b.kind) for b in d.bodies] == [
            ("r1", "robot"),
            ("p1", "payload"),
            ("d1", "dock"),
        ]
        assert [e.detail["kind"] for e in listener.of_kind("spawned")] == [
            "robot",
            "payload",
            "dock",
        ]
        assert d.bodies[0].vehicle == cobot

        # Its agent joins: r1 is waited for from then on. It answers three ticks,
        # then stays silent with its token kept: the sim waits, then times it out.
        agent = FakeAgent(session, "r1", 0, max_answers=3)
        assert wait_until(lambda: listener.of_kind("robot_timeout"))
        ev = listener.of_kind("robot_timeout")[0]
        assert ev.bodies == ("r1",) and ev.detail["reason"] == "no_motors"
        assert len(agent.answered) == 3 and ev.tick not in agent.answered
        assert stats_of(query(session, wire.WorldRequest(op="describe")))["step_timeouts"] >= 1

        # Removing the payload first: sim.world's remove of the last robot while a
        # payload remains fails in WorldTables.recompile (reported, not ours to fix).
        for body, left in (("d1", ["r1", "p1"]), ("p1", ["r1"]), ("r1", [])):
            r = query(session, wire.WorldRequest(op="remove", body_id=body))
            assert r.ok and r.body_id == body
            assert wait_until(
                lambda b=body: [e.bodies for e in listener.of_kind("removed")][-1:] == [(b,)]
            )
            d = query(session, wire.WorldRequest(op="describe"))
            assert [b.body_id for b in d.bodies] == left
        assert all(t % 5 == 0 for t in list(listener.truth))  # --truth-every 5
        assert sim.stop(signal.SIGTERM) == 0
    finally:
        sim.stop(signal.SIGKILL)
        if agent is not None:
            agent.close()
    listener.close()
    assert "Traceback" not in sim.stderr
    assert sim.final_stats()["dropped"] == 0


def test_realtime_holds_the_last_command_then_cuts_the_motors(tmp_path, router, session):
    f = write(
        tmp_path,
        "one.toml",
        """
        [[robots]]
        id = "r1"
        position_m = [0.0, 0.0, 1.0]
        """,
    )
    a = space_cobot().effectiveness()
    u = np.linalg.solve(a, [1.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # a pure force along body x
    u = tuple((u / np.abs(u).max()).tolist())
    listener = Listener(session)
    sim = Sim(session, f, router, "--realtime", "--command-timeout-ms", "100")
    sent: list[int] = []

    def once(sample: zenoh.Sample) -> None:
        if not sent:  # one command, then silence
            msg = wire.decode(wire.Sensors, sample.payload.to_bytes())
            session.put(
                KEYS.motors("r1"),
                wire.encode(wire.Motors(robot_id="r1", tick=msg.tick, commands=u)),
            )
            sent.append(msg.tick)

    sub = session.declare_subscriber(KEYS.sensors("r1"), once)
    try:
        assert wait_until(lambda: listener.of_kind("robot_timeout"))
        off_tick = listener.of_kind("robot_timeout")[0].tick
        assert wait_until(lambda: max(listener.truth, default=0) >= off_tick + 10)
        assert sim.stop(signal.SIGINT) == 0
    finally:
        sub.undeclare()
        sim.stop(signal.SIGKILL)
    listener.close()
    ev = listener.of_kind("robot_timeout")
    assert len(ev) == 1 and ev[0].detail["reason"] == "command_timeout"
    assert {c.mode for c in listener.clock} == {"realtime"}
    ticks = sorted(listener.truth)
    vx = {k: listener.truth[k].velocity_m_s[0][0] for k in ticks}
    # Held: the one command pushed for several ticks (100 ms is ~10 periods of 10 ms) ...
    pushed = [k for k in ticks[1:] if k - 1 in vx and vx[k] > vx[k - 1]]
    assert len(pushed) >= 3
    # ... then motors off: the robot coasts at a constant velocity.
    coast = [vx[k] for k in ticks if k >= off_tick + 1]
    assert len(coast) >= 5 and np.ptp(coast) <= 1e-12 and coast[0] > 0
    assert sim.final_stats()["dropped"] == 0


def test_a_signal_during_the_start_wait_exits_0(tmp_path, router, session):
    f = write(tmp_path, "one.toml", "[[robots]]\nid = 'r1'\nposition_m = [0.0, 0.0, 1.0]\n")
    sim = Sim(session, f, router, "--start-timeout-s", "60")  # r1's agent never comes
    try:
        assert sim.stop(signal.SIGTERM) == 0
    finally:
        sim.stop(signal.SIGKILL)
    assert sim.final_stats()["tick"] == 0
    assert "Traceback" not in sim.stderr


# ---------------------------------------------------------------------------
# Docks, coupling, batteries over the wire
# ---------------------------------------------------------------------------

DOCKING = """
    name = "docking"
    seed = 1
    [world]
    battery_capacity_wh = 30.0
    [[robots]]
    id = "r1"
    position_m = [0.0, 0.0, -0.69]  # its bottom port 2 cm above the dock's
    initial_soc = 0.5
    [[robots]]
    id = "r2"
    position_m = [2.0, 0.0, 1.0]
    [[payloads]]
    id = "p1"
    mass_kg = 3.0
    radius_m = 0.15
    position_m = [-2.0, 0.0, 1.0]
    mass_declared = false
    [[docks]]
    id = "d1"
    port_position_m = [0.0, 0.0, -0.85]
    port_axis = [0.0, 0.0, 1.0]
    rated_power_w = 100.0
"""


class FlowListener:
    def __init__(self, session: zenoh.Session) -> None:
        self.flows: list[wire.DockFlow] = []
        self.drops = net.DropCounter()
        self.sub = session.declare_subscriber(
            KEYS.dock_flow("d1"),
            net.guarded(lambda k, m: self.flows.append(m), wire.DockFlow, self.drops),
        )

    def close(self) -> None:
        self.sub.undeclare()
        assert self.drops.total == 0


def test_docking_charging_and_uncoupling_over_the_wire(tmp_path, router, session):
    """The scenario's dock and robots: r1, armed, couples to the dock at the first tick
    and charges; its sensors, describe, the events and the dock's flow say so; the
    station's status switches the power, its token the port; uncouple errors change
    nothing, an uncouple pushes r1 off."""
    f = write(tmp_path, "docking.toml", DOCKING)
    listener = Listener(session)
    flows = FlowListener(session)
    sim = Sim(session, f, router, "--step-timeout-ms", "2000")
    r1 = FakeAgent(session, "r1", 0, still=True, armed=("bottom",))
    r2 = FakeAgent(session, "r2", 1, still=True)
    station = None
    try:
        assert wait_until(lambda: listener.of_kind("charging_started"))
        coupled = listener.of_kind("coupled")
        assert [(e.bodies, e.detail["ports"], e.detail["stack_id"]) for e in coupled] == [
            (("d1", "r1"), ("dock", "bottom"), "stack-d1")
        ]
        assert coupled[0].tick == 1
        assert wait_until(lambda: len(r1.sensors) > 5 and len(flows.flows) > 3)
        s1 = r1.sensors[max(r1.sensors)]
        assert s1.coupling is not None and s1.coupling.stack_id == "stack-d1"
        assert s1.coupling.members == ("d1", "r1")
        assert s1.coupling.member_kinds == ("dock", "robot")
        assert s1.coupling.links == (
            wire.CouplingLink(body_a="d1", port_a="dock", body_b="r1", port_b="bottom"),
        )
        assert s1.coupling.member_position_m[1] == pytest.approx((0, 0, 0.16), abs=1e-9)
        assert s1.charge_power_w == 60.0 and 0.5 < s1.battery_soc < 0.51
        s2 = r2.sensors[max(r2.sensors)]
        assert s2.coupling is None and s2.charge_power_w is None and s2.battery_soc < 1.0

        d = query(session, wire.WorldRequest(op="describe"))
        by = {b.body_id: b for b in d.bodies}
        assert d.links == s1.coupling.links
        assert (by["r1"].stack_id, by["d1"].stack_id, by["r2"].stack_id) == (
            "stack-d1",
            "stack-d1",
            None,
        )
        assert by["r1"].armed_ports == ("bottom",) and by["r2"].armed_ports == ()
        assert by["d1"].kind == "dock" and by["d1"].armed_ports == ("dock",)
        assert by["d1"].position_m == (0.0, 0.0, -0.85)
        assert 0.5 < by["r1"].battery_soc < 0.6 and by["p1"].battery_soc is None
        # the undeclared payload: its grip for docking agents, not its mass
        pv = by["p1"].vehicle
        assert not by["p1"].mass_declared and pv is not None and pv.mass.mass_kg == 1.0
        assert pv.port("grip").position_m == (0.0, 0.0, 0.15)

        # the dock's flow, every tick while it supplies: 72 W reach r1 over one link
        f1 = flows.flows[-1]
        assert f1.power_on and f1.occupants == ("r1",)
        assert f1.supplied_w == pytest.approx(72.0 / 0.95, rel=1e-12)
        assert f1.loss_w == pytest.approx(72.0 / 0.95 - 72.0, rel=1e-9)
        assert [(x.robot_id, x.depth, x.power_w) for x in f1.shares] == [("r1", 1, 60.0)]
        ticks = [x.tick for x in flows.flows if x.supplied_w > 0]
        assert ticks == list(range(ticks[0], ticks[0] + len(ticks)))
        # energy: what left the dock is stored, lost, or ran r1's avionics (12 W)
        used = f1.energy_supplied_j - f1.energy_stored_j - f1.energy_lost_j
        assert used == pytest.approx(12.0 * (f1.time_s - 0.01), rel=1e-9)

        # the station: power off stops the charging; its token going disarms the port
        station = session.liveliness().declare_token(KEYS.dock_alive("d1"))
        off = wire.DockStatus(
            dock_id="d1",
            time_s=0.0,
            state="occupied",
            power_on=False,
            rated_power_w=100.0,
            link_efficiency=0.95,
            port_position_m=(0.0, 0.0, -0.85),
            port_axis=(0.0, 0.0, 1.0),
        )
        session.put(KEYS.dock_status("d1"), wire.encode(off))
        assert wait_until(lambda: listener.of_kind("charging_stopped"))
        assert wait_until(lambda: not flows.flows[-1].power_on)
        assert flows.flows[-1].supplied_w == 0.0
        # the flow that says it stopped comes the tick it stops, not up to 1 s later
        stop_tick = listener.of_kind("charging_stopped")[0].tick
        first_off = next(x for x in flows.flows if not x.power_on)
        assert first_off.tick - stop_tick in (0, 1), (first_off.tick, stop_tick)
        assert [x.supplied_w > 0 for x in flows.flows if x.tick < first_off.tick][-1]
        station.undeclare()
        station = None
        assert wait_until(
            lambda: (
                query(session, wire.WorldRequest(op="describe", body_id="d1")).bodies[0].armed_ports
                == ()
            )
        )
        # nothing flows now: a flow at least every second of sim time all the same
        n = len(flows.flows)
        assert wait_until(lambda: len(flows.flows) >= n + 2)
        gaps = np.diff([x.tick for x in flows.flows[n - 1 :]])
        assert np.all(gaps <= 100)

        # uncouple: bad requests are refused and change nothing
        for req, reason in [
            (wire.WorldRequest(op="uncouple", body_id="ghost"), "unknown body 'ghost'"),
            (wire.WorldRequest(op="uncouple", body_id="r2"), "'r2' is not coupled to anything"),
            (
                wire.WorldRequest(op="uncouple", body_id="r1", other_id="p1"),
                "'r1' is not coupled to 'p1'",
            ),
        ]:
            reply = query(session, req)
            assert not reply.ok and reason in reply.reason and reply.reason.startswith("uncouple")
        assert query(session, wire.WorldRequest(op="describe")).links == s1.coupling.links
        assert not listener.of_kind("uncoupled")
        # and a good one pushes r1 away from the dock at the requested speed
        req = wire.WorldRequest(op="uncouple", body_id="r1", separation_m_s=0.05, requester="r1")
        reply = query(session, req)
        assert reply.ok and reply.links == ()
        assert wait_until(lambda: listener.of_kind("uncoupled"))
        ev = listener.of_kind("uncoupled")[0]
        assert ev.bodies == ("r1", "d1") and ev.detail["requester"] == "r1"
        # the dock's flow says it is alone from that tick on
        assert wait_until(lambda: any(x.tick >= ev.tick for x in flows.flows))
        gone = next(x for x in flows.flows if x.tick >= ev.tick)
        assert gone.occupants == () and gone.tick - ev.tick in (0, 1), (gone.tick, ev.tick)
        assert ev.detail["ports"] == ("bottom", "dock") and ev.detail["separation_m_s"] == 0.05
        assert wait_until(lambda: r1.sensors[max(r1.sensors)].tick > ev.tick + 2)
        after = r1.sensors[max(r1.sensors)]
        assert after.coupling is None
        assert after.velocity_m_s == pytest.approx((0.0, 0.0, 0.05), abs=1e-9)
        assert sim.stop(signal.SIGTERM) == 0
    finally:
        sim.stop(signal.SIGKILL)
        if station is not None:
            station.undeclare()
        r1.close()
        r2.close()
    listener.close()
    flows.close()
    assert "Traceback" not in sim.stderr
    assert sim.final_stats()["dropped"] == 0


def test_gate_refuses_ports_a_robot_does_not_have():
    g = CommandGate()
    g.set_robots({"r1": 6}, {"r1": ["top", "bottom"]})
    g.open_tick(0)
    refused = g.offer_motors("r1", 0, np.zeros(6), ("side",))
    assert refused == ("malformed", "robot 'r1' has no port 'side' (ports: ['bottom', 'top'])")
    assert g.offer_motors("r1", 0, np.zeros(6), ("top",)) is None
    g.token("r1", True)
    result = g.wait_tick(time.monotonic() + 1.0)
    assert result is not None and result.armed == {"r1": ("top",)}
