"""``cobot observe`` over real Zenoh: a router and the observer in subprocesses; this
process plays the simulator (the ``sim/world`` describe queryable, truth, clock,
events) and the agents (motors, status), then reads the saved .rrd back.

Every subprocess is stopped and reaped; every session is closed by a ``with``.
"""

from __future__ import annotations

import json
import math
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import cobot_procs
import numpy as np
import pytest
import rrd_cli
import zenoh
from rrd_read import column as _column
from rrd_read import read_rrd as _read

from cobot import net, wire
from cobot.so3 import axis_angle_to_rot, rot_to_quat
from cobot.vehicle import MassProperties, Vehicle, space_cobot
from launch.cli import main as cli_main
from observer.observer import Decimator, Observer, ObserverParams, TickClock
from observer.recorder import FleetRecorder, RerunSink, to_rerun_quat

REPO = Path(__file__).resolve().parents[1]
# one worker runs this module: its module-scoped fixture is built once (pytest-xdist)
pytestmark = [pytest.mark.timeout(90), pytest.mark.xdist_group("test_observer")]

BOX_MIN, BOX_MAX = (-4.0, -3.0, -1.0), (4.0, 3.0, 5.0)
DT_S = 0.01  # one tick of the played simulator
N_TICKS = 100
RATE_HZ = 50.0  # the observer keeps every other tick
EVERY = round(1 / (RATE_HZ * DT_S))
STATUS_EVERY = 5  # agents' status at 20 Hz: slower than the rate, all kept
SPAWN_TICK, REMOVE_TICK = 60, 80
GARBAGE_TICK = 30
# Rerun stores positions, quaternions and vectors as float32 (relative rounding
# 2^-24; 2^-23 allows for values derived in float64 first); plots are float64.
F32_RTOL = 2.0**-23

PAYLOAD = Vehicle("box", MassProperties.solid_sphere(2.0, 0.15), radius_m=0.15, height_m=0.3)
ROBOTS = ("r0", "r1")
ALL_IDS = ("r0", "r1", "box1", "r2")


# ---------------------------------------------------------------------------
# Known values of the played run
# ---------------------------------------------------------------------------


def position(j: int, k: int) -> np.ndarray:
    return np.array([j - 1.0, 0.01 * k, 1.0 + 0.001 * k])


def quat(j: int, k: int) -> np.ndarray:
    return rot_to_quat(axis_angle_to_rot([0.0, 0.3 * j, 1.0], 0.01 * k + 0.2 * j))


def commands(j: int, k: int) -> np.ndarray:
    return (-1.0) ** j * (np.arange(1, 7) / 6.0) * (k / N_TICKS)


def pos_err(j: int, k: int) -> float:
    return 0.5 - 0.004 * k + 0.1 * j


def att_err(j: int, k: int) -> float:
    return 0.001 * k + 0.01 * j


def goal(k: int) -> tuple[float, float, float]:
    return (1.0, 2.0, 3.0) if k < 50 else (-1.0, 0.5, 2.0)


def in_world(body: str, k: int) -> bool:
    return body != "r2" or SPAWN_TICK <= k < REMOVE_TICK


def t_ns(k: int) -> int:
    return round(k * DT_S * 1e9)


# ---------------------------------------------------------------------------
# Processes
# ---------------------------------------------------------------------------


def _env() -> dict[str, str]:
    return {**cobot_procs.child_env(), "PYTHONUNBUFFERED": "1"}


class Proc:
    """``python -m launch.cli ARGS`` with its stdout lines in a queue."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "launch.cli", *args],
            cwd=REPO,
            env=_env(),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.stderr: list[str] = []
        threading.Thread(target=self._pump, args=(self.proc.stdout, True), daemon=True).start()
        threading.Thread(target=self._pump, args=(self.proc.stderr, False), daemon=True).start()

    def _pump(self, stream, to_queue: bool) -> None:
        for line in stream:
            (self.lines.put if to_queue else self.stderr.append)(line.rstrip("\n"))

    def wait_line(self, word: str, timeout_s: float = 30.0) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.1)
            except queue.Empty:
                if self.proc.poll() is not None:
                    break
                continue
            if word in line:
                return line
        self.kill()
        pytest.fail(f"no line with {word!r}; stderr: {' | '.join(self.stderr[-20:])}")

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 30.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        return self.wait(timeout_s)

    def wait(self, timeout_s: float = 30.0) -> int:
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            raise

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()


# `router`: the module-scoped fixture of tests/conftest.py


@pytest.fixture
def observer_proc() -> Iterator[Callable[..., Proc]]:
    started: list[Proc] = []

    def start(endpoint: str, *args: str) -> Proc:
        p = Proc("observe", "--connect", endpoint, *args)
        started.append(p)
        return p

    yield start
    for p in started:  # no orphans, whatever the test did
        p.kill()


class FakeSim:
    """The simulator's ``describe`` queryable with a world the test changes."""

    def __init__(self, session: zenoh.Session, keys: wire.Keys) -> None:
        self.lock = threading.Lock()
        self.bodies: dict[str, wire.BodyInfo] = {}
        self.describes = 0
        self.counter = net.DropCounter()
        self.queryable = session.declare_queryable(
            keys.world_view(),  # the sim's describe-only key, which observers ask
            net.guarded_queryable(self._answer, wire.WorldRequest, self.counter),
        )

    def add(self, body_id: str, kind: str, vehicle: Vehicle, j: int) -> None:
        with self.lock:
            self.bodies[body_id] = wire.BodyInfo(
                body_id=body_id,
                kind=kind,
                position_m=position(j, 0),
                quat_wxyz=quat(j, 0),
                vehicle=vehicle,
            )

    def remove(self, body_id: str) -> None:
        with self.lock:
            del self.bodies[body_id]

    def _answer(self, key: str, req: wire.WorldRequest) -> wire.WorldReply:
        assert req.op == "describe"
        with self.lock:
            self.describes += 1
            return wire.WorldReply(
                ok=True,
                bodies=tuple(self.bodies.values()),
                module_min_m=BOX_MIN,
                module_max_m=BOX_MAX,
                control_period_s=DT_S,
            )


def wait_until(pred: Callable[[], object], timeout_s: float = 20.0) -> object:
    """:func:`cobot_procs.wait_until` with this module's 20 s default."""
    return cobot_procs.wait_until(pred, timeout_s)


def read_stats(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


class Publishers:
    """Reliable, blocking publishers (nothing dropped on the sending side), each
    waited for until the observer's subscription matches it."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self.pubs: dict[str, zenoh.Publisher] = {}

    def __call__(self, key: str) -> zenoh.Publisher:
        p = self.pubs.get(key)
        if p is None:
            p = self.session.declare_publisher(
                key,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
            assert wait_until(lambda: p.matching_status.matching), f"nobody subscribes {key}"
            self.pubs[key] = p
        return p

    def put(self, key: str, msg: wire.Message | bytes) -> None:
        self(key).put(msg if isinstance(msg, bytes) else wire.encode(msg))


# ---------------------------------------------------------------------------
# The played run and its recording
# ---------------------------------------------------------------------------


def play(
    pub: Publishers, keys: wire.Keys, sim: FakeSim, knows: Callable[[str], bool]
) -> tuple[list[tuple[int, str]], dict]:
    """Publish the run; returns the expected events (time ns, text) and expected counts.

    ``knows(body)``: whether the observer has described ``body`` yet. The played
    simulator runs far ahead of the observer, and a describe answers with the
    world as it is now, so r2 is removed only once the observer has seen it.
    """
    events: list[tuple[int, str]] = []
    extra_motors = 0
    for k in range(N_TICKS):
        t = k * DT_S
        if k == REMOVE_TICK:
            assert wait_until(lambda: knows("r2")), "the observer never described r2"
        if k == SPAWN_TICK:
            sim.add("r2", "robot", space_cobot(), 3)
            pub.put(keys.events(), wire.Event(kind="spawned", tick=k, time_s=t, bodies=("r2",)))
            events.append((t_ns(k), "spawned r2"))
        if k == REMOVE_TICK:
            sim.remove("r2")
            pub.put(keys.events(), wire.Event(kind="removed", tick=k, time_s=t, bodies=("r2",)))
            events.append((t_ns(k), "removed r2"))
        if k == 10:
            ev = wire.Event(
                kind="contact", tick=k, time_s=t, bodies=("r0", "box1"), detail={"impulse_ns": 0.5}
            )
            pub.put(keys.events(), ev)
            events.append((t_ns(k), "contact r0, box1 (impulse_ns=0.5)"))
        ids = [b for b in ALL_IDS if in_world(b, k)]
        js = [ALL_IDS.index(b) for b in ids]
        frame = wire.TruthFrame(
            tick=k,
            time_s=t,
            body_ids=ids,
            position_m=[position(j, k) for j in js],
            quat_wxyz=[quat(j, k) for j in js],
            velocity_m_s=np.zeros((len(ids), 3)),
            omega_rad_s=np.zeros((len(ids), 3)),
        )
        pub.put(keys.truth_frame(), frame)
        pub.put(keys.clock(), wire.Clock(tick=k, time_s=t, mode="lockstep", dt_s=DT_S))
        for j, r in enumerate(ALL_IDS):
            if r == "box1" or not in_world(r, k):
                continue
            pub.put(keys.motors(r), wire.Motors(robot_id=r, tick=k, commands=commands(j, k)))
        if k % STATUS_EVERY == 0:
            for j, r in enumerate(ROBOTS):
                state = "reached" if (r == "r0" and k >= 90) else "active"
                pub.put(
                    keys.status(r),
                    wire.Status(
                        robot_id=r,
                        time_s=t,
                        tick=k,
                        mode="goto",
                        goal_position_m=goal(k),
                        position_error_m=pos_err(j, k),
                        attitude_error_rad=att_err(j, k),
                        goal_state=state,
                    ),
                )
                if k == 0 or (r == "r0" and k == 90):
                    events.append((t_ns(k), f"{r}: goal {state}"))
        if k == 95:
            pub.put(
                keys.events(), wire.Event(kind="robot_timeout", tick=k, time_s=t, bodies=("r1",))
            )
            events.append((t_ns(k), "robot_timeout r1"))
        if k == GARBAGE_TICK:
            # Garbage on every subscribed key, and valid messages that make no sense.
            for key in (keys.truth_frame(), keys.motors("r0"), keys.status("r1"), keys.events()):
                pub.put(key, b"\x93\x01\x02garbage\xff")
            pub.put(keys.clock(), wire.encode(wire.Motors(robot_id="r0", tick=k, commands=[0.0])))
            pub.put(keys.motors("r0"), wire.Motors(robot_id="r0", tick=k, commands=[0.1] * 4))
            pub.put(keys.motors("ghost"), wire.Motors(robot_id="ghost", tick=k, commands=[0.1]))
            extra_motors += 2
    expected_received = {
        "truth": N_TICKS,
        "clock": N_TICKS,
        "motors": 2 * N_TICKS + (REMOVE_TICK - SPAWN_TICK) + extra_motors,
        "status": 2 * N_TICKS // STATUS_EVERY,
        "event": 4,
        "dock": 0,
        "fleet": 0,
    }
    return sorted(events, key=lambda e: e[0]), expected_received


@pytest.fixture(scope="module")
def run(router, tmp_path_factory):
    """The observer records the played run; SIGTERM; the .rrd read back."""
    tmp = tmp_path_factory.mktemp("observe")
    rrd, stats_path = tmp / "fleet.rrd", tmp / "stats.json"
    keys = wire.Keys("obs_run")
    proc = None
    with net.open_session(net.NetConfig(mode="client", connect=(router,))) as session:
        sim = FakeSim(session, keys)
        sim.add("r0", "robot", space_cobot(), 0)
        sim.add("r1", "robot", space_cobot(), 1)
        sim.add("box1", "payload", PAYLOAD, 2)
        proc = Proc(
            "observe",
            "--connect",
            router,
            "--key-root",
            keys.root,
            "--save",
            str(rrd),
            "--rate",
            str(RATE_HZ),
            "--stats",
            str(stats_path),
        )
        try:
            proc.wait_line("ready")
            pub = Publishers(session)

            def knows(body: str) -> bool:
                return body in read_stats(stats_path).get("bodies", ())

            events, expected = play(pub, keys, sim, knows)
            # Everything sent has reached the observer (the counters say so) before SIGTERM.
            got = wait_until(
                lambda: (
                    {k: v["received"] for k, v in read_stats(stats_path).get("counts", {}).items()}
                    == expected
                    and sum(read_stats(stats_path).get("dropped", {}).values()) == 6
                )
            )
            assert got, (read_stats(stats_path), expected)
            rc = proc.stop()
            stdout = proc.wait_line("stopped", 5.0)
        finally:
            proc.kill()
        describes = sim.describes
    temporal, static = _read(rrd)
    return dict(
        rrd=rrd,
        rc=rc,
        stdout=stdout,
        stderr=proc.stderr,
        stats=read_stats(stats_path),
        events=events,
        temporal=temporal,
        static=static,
        describes=describes,
    )


def test_exits_cleanly_on_sigterm(run):
    assert run["rc"] == 0, run["stderr"]
    assert "logged/received truth 50/100" in run["stdout"], run["stdout"]
    assert run["stats"]["queue_overflow"] == 0


def test_recording_verifies_and_is_compact(run):
    # The observer's batches stream as many small chunks; the saved file is compacted
    # at close to within 10x of the lower bound `rerun rrd stats` reports.
    done = rrd_cli.verify(run["rrd"])
    assert done.returncode == 0, done.stdout + done.stderr
    effective, bound = rrd_cli.chunk_figures(run["rrd"])
    assert 1 <= bound <= effective <= 10 * bound
    assert not list(run["rrd"].parent.glob(".*.compacting"))  # no temporary file left


def test_entities_exist(run):
    temporal, static = run["temporal"], run["static"]
    expected = {"/events", "/world/trails", "/world/payloads/box1", "/world/robots/r2"}
    for r in ROBOTS:
        expected |= {
            f"/world/robots/{r}",
            f"/world/robots/{r}/envelope",
            f"/world/robots/{r}/rotors",
            f"/plots/{r}/rotor_u",
            f"/plots/{r}/position_error_m",
            f"/plots/{r}/attitude_error_rad",
            f"/world/goals/{r}",
        }
    assert expected <= set(temporal), expected - set(temporal)
    assert {"/world", "/world/module"} <= set(static)
    (half,) = [
        v for b in static["/world/module"] for v in b.column("Boxes3D:half_sizes").to_pylist()
    ]
    np.testing.assert_allclose(half, [(np.array(BOX_MAX) - BOX_MIN) / 2])


@pytest.mark.parametrize("body", ALL_IDS)
def test_poses_are_decimated_to_the_rate_with_the_values_sent(run, body):
    kind = "payloads" if body == "box1" else "robots"
    j = ALL_IDS.index(body)
    batches = run["temporal"][f"/world/{kind}/{body}"]
    t, trans = _column(batches, "Transform3D:translation")
    _, q = _column(batches, "Transform3D:quaternion")
    ticks = [k for k in range(0, N_TICKS, EVERY) if in_world(body, k)]
    np.testing.assert_array_equal(t, [t_ns(k) for k in ticks])
    np.testing.assert_allclose(
        np.array(trans)[:, 0], [position(j, k) for k in ticks], rtol=F32_RTOL, atol=1e-7
    )
    expected_q = to_rerun_quat(np.array([quat(j, k) for k in ticks]))
    np.testing.assert_allclose(np.array(q)[:, 0], expected_q, rtol=F32_RTOL, atol=1e-7)


@pytest.mark.parametrize("robot", ["r0", "r1", "r2"])
def test_rotor_commands_plot_and_arrows(run, robot):
    j = ALL_IDS.index(robot)
    ticks = [k for k in range(0, N_TICKS, EVERY) if in_world(robot, k)]
    t, u = _column(run["temporal"][f"/plots/{robot}/rotor_u"], "Scalars:scalars")
    np.testing.assert_array_equal(t, [t_ns(k) for k in ticks])
    np.testing.assert_array_equal(np.array(u), [commands(j, k) for k in ticks])  # float64
    v = space_cobot()
    basis = np.array([r.axis for r in v.rotors]) * np.array([r.k1_n for r in v.rotors])[:, None]
    ta, vec = _column(run["temporal"][f"/world/robots/{robot}/rotors"], "Arrows3D:vectors")
    np.testing.assert_array_equal(ta, t)
    expected = np.array([commands(j, k) for k in ticks])[:, :, None] * basis[None] * 0.15
    np.testing.assert_allclose(np.array(vec), expected, rtol=F32_RTOL, atol=1e-8)


@pytest.mark.parametrize("robot", ROBOTS)
def test_status_errors_and_goals(run, robot):
    j = ROBOTS.index(robot)
    ticks = list(range(0, N_TICKS, STATUS_EVERY))
    for series, fn in (("position_error_m", pos_err), ("attitude_error_rad", att_err)):
        t, rows = _column(run["temporal"][f"/plots/{robot}/{series}"], "Scalars:scalars")
        np.testing.assert_array_equal(t, [t_ns(k) for k in ticks])
        np.testing.assert_array_equal(np.array(rows)[:, 0], [fn(j, k) for k in ticks])
    # A goal is logged when it changes, not with every status.
    tg, g = _column(run["temporal"][f"/world/goals/{robot}"], "Transform3D:translation")
    np.testing.assert_array_equal(tg, [t_ns(0), t_ns(50)])
    np.testing.assert_allclose(np.array(g)[:, 0], [goal(0), goal(50)], rtol=F32_RTOL)


def test_events_as_text(run):
    t, text = _column(run["temporal"]["/events"], "TextLog:text")
    _, level = _column(run["temporal"]["/events"], "TextLog:level")
    got = sorted(zip(t.tolist(), [x[0] for x in text], strict=True))
    assert got == sorted(run["events"])
    levels = dict(zip([x[0] for x in text], [x[0] for x in level], strict=True))
    assert levels["robot_timeout r1"] == "WARN" and levels["spawned r2"] == "INFO"


def test_spawn_and_remove_follow_the_world(run):
    temporal = run["temporal"]
    # r2's geometry appears at its spawn and everything of it is cleared at its removal.
    t_env, _ = _column(temporal["/world/robots/r2/envelope"], "Cylinders3D:radii")
    assert t_env.tolist() == [t_ns(SPAWN_TICK)]
    t_clear, _ = _column(temporal["/world/robots/r2"], "Clear:is_recursive")
    assert t_clear.tolist() == [t_ns(REMOVE_TICK)]
    assert run["describes"] >= 2  # at start and for r2
    assert run["stats"]["bodies"] == ["box1", "r0", "r1"]


def test_garbage_is_counted_and_does_not_stop_the_recording(run):
    dropped = run["stats"]["dropped"]
    root = "obs_run"
    assert dropped[f"{root}/sim/truth"] == 1
    assert dropped[f"{root}/sim/events"] == 1
    assert dropped[f"{root}/robot/r1/status"] == 1
    assert dropped[f"{root}/sim/clock"] == 1  # a valid message of the wrong type
    assert dropped[f"{root}/robot/r0/motors"] == 2  # garbage, then 4 commands for 6 rotors
    c = run["stats"]["counts"]
    assert c["motors"]["unknown"] == 1  # the ghost robot
    # Data after the garbage were recorded (the pose tests check every sample).
    assert c["truth"]["logged"] == N_TICKS // EVERY


# ---------------------------------------------------------------------------
# Start-up, --duration, flags
# ---------------------------------------------------------------------------


def test_no_simulator_is_a_clear_error(router, observer_proc, tmp_path):
    p = observer_proc(router, "--key-root", "nosim", "--save", str(tmp_path / "x.rrd"))
    p.wait_line("waiting")
    p2 = observer_proc(
        router, "--key-root", "nosim", "--save", str(tmp_path / "y.rrd"), "--describe-timeout", "1"
    )
    assert p2.wait(30) == 1
    assert any("no describe reply on nosim/sim/world/describe within 1 s" in e for e in p2.stderr)
    # SIGTERM while waiting for the simulator: a clean exit, nothing recorded.
    assert p.stop() == 0
    p.wait_line("nothing recorded", 5.0)


def test_duration_stops_by_itself(router, observer_proc, tmp_path):
    rrd = tmp_path / "d.rrd"
    keys = wire.Keys("obs_duration")
    t0_s, duration_s = 1.0, 0.5
    with net.open_session(net.NetConfig(mode="client", connect=(router,))) as session:
        sim = FakeSim(session, keys)
        sim.add("r0", "robot", space_cobot(), 0)
        p = observer_proc(
            router,
            "--key-root",
            keys.root,
            "--save",
            str(rrd),
            "--rate",
            "100",
            "--duration",
            "0.5",
        )
        p.wait_line("ready")
        pub = Publishers(session)
        for k in range(100, 100 + N_TICKS):
            pub.put(
                keys.truth_frame(),
                wire.TruthFrame(
                    tick=k,
                    time_s=k * DT_S,
                    body_ids=["r0"],
                    position_m=[position(0, k)],
                    quat_wxyz=[quat(0, k)],
                    velocity_m_s=[[0.0] * 3],
                    omega_rad_s=[[0.0] * 3],
                ),
            )
        assert p.wait(30) == 0, p.stderr
    # No fleet manager on this key root: nothing of the fleet, and no complaint.
    assert not any("Traceback" in e or "ERROR" in e for e in p.stderr), p.stderr
    temporal, _ = _read(rrd)
    assert not any(e.startswith("/world/telepresence") for e in temporal)
    t, _ = _column(temporal["/world/robots/r0"], "Transform3D:translation")
    n = round(duration_s / DT_S) + 1  # both ends included
    np.testing.assert_array_equal(t, [t_ns(k) for k in range(100, 100 + n)])
    assert t[0] == round(t0_s * 1e9)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--rate", "0"], "--rate: expected a positive number of Hz"),
        (["--rate", "nan"], "--rate: expected a positive number of Hz"),
        (["--duration", "-1"], "--duration: expected a positive number of seconds"),
        (["--describe-timeout", "0"], "--describe-timeout: expected a positive"),
        (["--serve", "70000"], "--serve: port must be in 1..65535"),
        (["--connect", "nonsense"], "--connect: 'nonsense' is not an endpoint"),
    ],
)
def test_bad_flags_name_the_flag(args, message, tmp_path, capsys):
    assert cli_main(["observe", "--save", str(tmp_path / "x.rrd"), *args]) == 2
    assert message in capsys.readouterr().err


def test_save_into_a_missing_folder(tmp_path, capsys):
    assert cli_main(["observe", "--save", str(tmp_path / "no" / "x.rrd")]) == 2
    assert "--save: no folder" in capsys.readouterr().err


# ---------------------------------------------------------------------------
# The pure parts
# ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "rate_hz, dt_s, n, kept",
    [
        (50.0, 0.01, 100, list(range(0, 100, 2))),
        (100.0, 0.01, 50, list(range(50))),
        (30.0, 0.01, 30, [0, 4, 7, 10, 14, 17, 20, 24, 27]),  # first of each 1/30 s
        (1000.0, 0.01, 10, list(range(10))),  # faster than the data: all kept
        (10.0, 0.002, 200, list(range(0, 200, 50))),
    ],
)
def test_decimator_keeps_the_first_sample_of_each_period(rate_hz, dt_s, n, kept):
    d = Decimator(rate_hz)
    assert [k for k in range(n) if d.keep("a", k * dt_s)] == kept
    # Keys are independent, and a restarted run (time back to 0) starts afresh.
    assert d.keep("b", 0.0)
    assert d.keep("a", 0.0)


def test_tick_clock_exact_then_extrapolated():
    c = TickClock(memory=3)
    assert c.time_of(5) is None
    c.observe(10, 0.5)
    assert c.time_of(10) == 0.5
    assert c.time_of(11) is None  # no period known yet
    c.set_default_dt(0.01)
    assert c.time_of(12) == pytest.approx(0.52, abs=1e-12)
    c.observe(20, 0.7, dt_s=0.02)  # the clock's dt wins
    assert c.time_of(21) == pytest.approx(0.72, abs=1e-12)
    assert c.time_of(10) == 0.5
    for k in range(21, 24):
        c.observe(k, 0.7 + (k - 20) * 0.02)
    assert c.time_of(10) == pytest.approx(0.5, abs=1e-12)  # forgotten, extrapolated back
    c.observe(0, 0.0)  # the simulator restarted
    assert c.time_of(3) == pytest.approx(0.06, abs=1e-12)
    assert c.time_of(21) == pytest.approx(0.42, abs=1e-12)  # the old run's 21 is gone


def test_observer_core_in_process(tmp_path):
    """No Zenoh: the core on its own, with odd input."""
    path = tmp_path / "core.rrd"
    with FleetRecorder(BOX_MIN, BOX_MAX, RerunSink.save(path)) as rec:
        obs = Observer(rec, ObserverParams(rate_hz=100.0))
        body = wire.BodyInfo(
            body_id="r0",
            kind="robot",
            position_m=(0, 0, 0),
            quat_wxyz=(1, 0, 0, 0),
            vehicle=space_cobot(),
        )
        obs.apply_world(wire.WorldReply(ok=True, bodies=(body,), control_period_s=DT_S))
        # Motors before any time is known cannot be placed on the timeline.
        obs.handle(
            "motors", "c/robot/r0/motors", wire.Motors(robot_id="r0", tick=3, commands=[0.0] * 6)
        )
        assert obs.counts["motors"].unknown == 1
        with pytest.raises(ValueError, match="arrived on"):
            obs.handle(
                "motors",
                "c/robot/r1/motors",
                wire.Motors(robot_id="r0", tick=3, commands=[0.0] * 6),
            )
        frame = wire.TruthFrame(
            tick=3,
            time_s=0.03,
            body_ids=("r0", "stranger"),
            position_m=((1.0, 2.0, 3.0), (0.0, 0.0, 0.0)),
            quat_wxyz=((1.0, 0, 0, 0), (1.0, 0, 0, 0)),
            velocity_m_s=((0.0,) * 3,) * 2,
            omega_rad_s=((0.0,) * 3,) * 2,
        )
        obs.handle("truth", "c/sim/truth", frame)  # the stranger is skipped, r0 logged
        obs.handle(
            "motors", "c/robot/r0/motors", wire.Motors(robot_id="r0", tick=4, commands=[0.5] * 6)
        )
        assert obs.counts["truth"].logged == 1 and obs.counts["truth"].unknown == 1
        assert obs.counts["motors"].logged == 1
    temporal, _ = _read(path)
    t, _ = _column(temporal["/plots/r0/rotor_u"], "Scalars:scalars")
    assert t.tolist() == [40_000_000]  # tick 4 = 0.03 s + one control period
    t, trans = _column(temporal["/world/robots/r0"], "Transform3D:translation")
    assert t.tolist() == [30_000_000] and trans[0][0] == [1.0, 2.0, 3.0]


@pytest.mark.parametrize(
    "kwargs", [dict(rate_hz=0.0), dict(duration_s=-1.0), dict(queue_max=0), dict(rate_hz=math.inf)]
)
def test_bad_params(kwargs):
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        ObserverParams(**kwargs)


def _frame(k: int, ids: tuple[str, ...]) -> wire.TruthFrame:
    js = [ALL_IDS.index(b) for b in ids]
    return wire.TruthFrame(
        tick=k,
        time_s=k * DT_S,
        body_ids=ids,
        position_m=[position(j, k) for j in js],
        quat_wxyz=[quat(j, k) for j in js],
        velocity_m_s=np.zeros((len(ids), 3)),
        omega_rad_s=np.zeros((len(ids), 3)),
    )


def _info(body: str) -> wire.BodyInfo:
    j = ALL_IDS.index(body)
    v = PAYLOAD if body == "box1" else space_cobot()
    kind = "payload" if body == "box1" else "robot"
    return wire.BodyInfo(
        body_id=body, kind=kind, position_m=position(j, 0), quat_wxyz=quat(j, 0), vehicle=v
    )


def test_a_removal_that_overtakes_the_truth_waits_for_it(tmp_path):
    # The `removed` event at tick 50 arrives before the truth frames of ticks 40..49.
    path = tmp_path / "reorder.rrd"
    with FleetRecorder(BOX_MIN, BOX_MAX, RerunSink.save(path)) as rec:
        obs = Observer(rec, ObserverParams(rate_hz=100.0, reorder_window_s=0.1))
        obs.apply_world(wire.WorldReply(ok=True, bodies=(_info("r0"), _info("box1"))))
        for k in range(40):
            obs.handle("truth", "", _frame(k, ("r0", "box1")))
        obs.handle("event", "", wire.Event(kind="removed", tick=50, time_s=0.5, bodies=("box1",)))
        for k in range(40, 70):
            obs.handle("truth", "", _frame(k, ("r0", "box1") if k < 50 else ("r0",)))
        assert obs.stats()["bodies"] == ["r0"]  # applied once truth passed 0.5 + 0.1 s
        obs.finish()
    temporal, _ = _read(path)
    t, _ = _column(temporal["/world/payloads/box1"], "Transform3D:translation")
    assert t.tolist() == [t_ns(k) for k in range(50)]  # no pose lost
    t_clear, _ = _column(temporal["/world/payloads/box1"], "Clear:is_recursive")
    assert t_clear.tolist() == [t_ns(50)]


def test_a_body_described_early_is_drawn_from_its_first_message(tmp_path):
    # The observer lags: a describe made for another reason already lists r2,
    # which the truth names only from tick 60 on.
    path = tmp_path / "lag.rrd"
    world = (_info("r0"), _info("r2"))
    asked: list[int] = []

    def describe() -> wire.WorldReply:
        asked.append(1)
        return wire.WorldReply(ok=True, bodies=world, control_period_s=DT_S)

    with FleetRecorder(BOX_MIN, BOX_MAX, RerunSink.save(path)) as rec:
        obs = Observer(rec, ObserverParams(rate_hz=100.0), describe)
        obs.apply_world(wire.WorldReply(ok=True, bodies=(_info("r0"),)))
        for k in range(100):
            obs.handle("truth", "", _frame(k, ("r0", "r2") if k >= 60 else ("r0",)))
            if k == 10:  # an unknown robot's motors make the observer describe
                obs.handle("motors", "", wire.Motors(robot_id="ghost", tick=k, commands=[0.0]))
        assert len(asked) == 1  # r2 came from that describe, no second one
    temporal, _ = _read(path)
    t_env, _ = _column(temporal["/world/robots/r2/envelope"], "Cylinders3D:radii")
    assert t_env.tolist() == [t_ns(60)]
    t, _ = _column(temporal["/world/robots/r2"], "Transform3D:translation")
    assert t.tolist() == [t_ns(k) for k in range(60, 100)]


def test_dock_status_becomes_plots_and_state_events(tmp_path):
    from cobot.vehicle import Port

    path = tmp_path / "dock.rrd"
    dock = Vehicle(
        "d1",
        MassProperties.solid_sphere(1.0, 0.1),
        ports=(Port("dock", (0.0, 0.0, 0.1), (0.0, 0.0, 1.0)),),
        radius_m=0.1,
        height_m=0.2,
    )
    info = wire.BodyInfo(
        body_id="d1", kind="dock", position_m=(0.0, 0.0, -0.8), quat_wxyz=(1, 0, 0, 0), vehicle=dock
    )

    def status(k: int, state: str, reserved_by: str | None, power_w: float) -> wire.DockStatus:
        return wire.DockStatus(
            dock_id="d1",
            time_s=k * 0.1,
            state=state,
            power_on=True,
            rated_power_w=100.0,
            link_efficiency=0.95,
            port_position_m=(0.0, 0.0, -0.7),
            port_axis=(0.0, 0.0, 1.0),
            reserved_by=reserved_by,
            power_w=power_w,
            loss_w=0.05 * power_w,
            energy_supplied_j=10.0 * k,
            energy_stored_j=9.0 * k,
            energy_lost_j=0.5 * k,
        )

    seq = [("free", None, 0.0)] * 3 + [("reserved", "r1", 0.0)] * 3 + [("charging", "r1", 80.0)] * 4
    with FleetRecorder(BOX_MIN, BOX_MAX, RerunSink.save(path)) as rec:
        obs = Observer(rec, ObserverParams(rate_hz=100.0))
        obs.apply_world(wire.WorldReply(ok=True, bodies=(info,)))
        for k, (state, who, p) in enumerate(seq):
            obs.handle("dock", "", status(k, state, who, p))
        ghost = wire.replace(status(20, "free", None, 0.0), dock_id="ghost")
        obs.handle("dock", "", ghost)
        assert obs.counts["dock"].unknown == 1
        assert obs.counts["dock"].logged == len(seq)
    temporal, _ = _read(path)
    t, text = _column(temporal["/events"], "TextLog:text")
    texts = [x[0] for x in text]
    assert texts == [
        "dock d1: free, power on",
        "dock d1: reserved, power on, reserved by r1",
        "dock d1: charging, power on, reserved by r1",
    ]
    t_p, _ = _column(temporal["/plots/d1/power_w"], "Scalars:scalars")
    assert len(t_p) == len(seq)


# ---------------------------------------------------------------------------
# Telepresence: the fleet's tasks as lines from the robot to its target
# ---------------------------------------------------------------------------


def crew_position(k: int) -> np.ndarray:
    return np.array([2.0 - 0.02 * k, 1.0, 1.5 + 0.005 * k])


POINT = (3.0, -2.0, 2.0)


def _task(task_id: str, robot: str, state: str = "active", **body: object) -> wire.FleetTask:
    return wire.FleetTask(
        task_id=task_id,
        kind=str(body.pop("kind", "telepresence")),
        state=state,
        robot_id=robot,
        body=wire.FleetTaskBody(kind="telepresence", **body),  # type: ignore[arg-type]
        created_s=0.0,
        updated_s=0.0,
    )


def _fleet_event(
    seq: int, task_id: str, state: str, k: int, robot: str | None, kind: str = "telepresence"
) -> wire.FleetEvent:
    return wire.FleetEvent(
        seq=seq,
        task_id=task_id,
        kind=kind,
        state=state,
        robot_id=robot,
        time_s=1.7e9 + k,  # wall clock: never used as sim time
        sim_time_s=k * DT_S,
    )


def _crew_frame(k: int) -> wire.TruthFrame:
    """r0, r1 and a crew member c1 (in the truth, never in a describe)."""
    pos = [position(0, k), position(1, k), crew_position(k)]
    return wire.TruthFrame(
        tick=k,
        time_s=k * DT_S,
        body_ids=("r0", "r1", "c1"),
        position_m=pos,
        quat_wxyz=[quat(0, k), quat(1, k), (1.0, 0.0, 0.0, 0.0)],
        velocity_m_s=np.zeros((3, 3)),
        omega_rad_s=np.zeros((3, 3)),
    )


def _lines(temporal: dict, task_id: str) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """(times ns, (n, 2, 3) end points, clear times ns) of a task's line."""
    batches = temporal.get(f"/world/telepresence/{task_id}", [])
    t, strips = _column(batches, "LineStrips3D:strips")
    t_clear, _ = _column(batches, "Clear:is_recursive")
    ends = np.array([row[0] for row in strips]).reshape(-1, 2, 3)
    return t, ends, t_clear.tolist()


def _check_line(temporal: dict, task_id: str, robot_j: int, ticks: list[int], target, end_k):
    t, ends, clears = _lines(temporal, task_id)
    np.testing.assert_array_equal(t, [t_ns(k) for k in ticks])
    np.testing.assert_allclose(
        ends[:, 0], [position(robot_j, k) for k in ticks], rtol=F32_RTOL, atol=1e-7
    )
    np.testing.assert_allclose(ends[:, 1], [target(k) for k in ticks], rtol=F32_RTOL, atol=1e-7)
    assert clears == ([] if end_k is None else [t_ns(end_k)])


def test_telepresence_lines_follow_the_tasks_in_process(tmp_path):
    """Events that overtake the truth, and truth that overtakes events (within the
    reorder window, or beyond it for a start: drawn back on the frames kept), start
    and end each line at the event's own time."""
    path = tmp_path / "tp.rrd"
    asked: list[str] = []
    tasks = {
        "tp1": _task("tp1", "r0", target_id="c1", standoff_m=1.0),
        "tp2": _task("tp2", "r1", target_m=POINT),
    }

    def fleet_task(task_id: str) -> wire.FleetTask:
        asked.append(task_id)
        if task_id not in tasks:
            raise net.NoReplyError(f"no reply on fleet/tasks/{task_id}")
        return tasks[task_id]

    with FleetRecorder(BOX_MIN, BOX_MAX, RerunSink.save(path)) as rec:
        obs = Observer(
            rec, ObserverParams(rate_hz=50.0, reorder_window_s=0.1), fleet_task=fleet_task
        )
        obs.apply_world(wire.WorldReply(ok=True, bodies=(_info("r0"), _info("r1"))))
        # Listed at start: tp0 on r1, to a point, already active.
        obs.start_tasks([_task("tp0", "r1", target_m=(0.0, 0.0, 0.5))], 0.0)
        late = {
            # the truth overtook it by 0.25 s, past the reorder window: drawn back
            45: _fleet_event(1, "tp1", "active", 20, "r0"),
            65: _fleet_event(4, "tp1", "done", 60, "r0"),
            55: _fleet_event(3, "tp0", "done", 50, "r1"),
        }
        early = {
            30: _fleet_event(2, "tp2", "active", 30, "r1"),  # it overtook the truth
            80: _fleet_event(5, "tp2", "cancelled", 80, "r1"),
            40: _fleet_event(6, "g1", "active", 40, "r0", kind="goto"),
            45: _fleet_event(7, "tp9", "active", 45, "r0"),  # the fleet does not answer
        }
        for k in range(100):
            if k in early:
                obs.handle("fleet", "", early[k])
            obs.handle("truth", "", _crew_frame(k))
            if k in late:
                obs.handle("fleet", "", late[k])
        assert obs.stats()["telepresence"] == []
        assert obs.counts["fleet"].logged == 7 and obs.counts["fleet"].unknown == 1
        obs.finish()
    assert asked == ["tp2", "tp9", "tp1"]  # once each, as they came; not goto tasks
    temporal, _ = _read(path)
    kept = range(0, 100, 2)  # 50 Hz of 100 Hz truth
    _check_line(temporal, "tp0", 1, [k for k in kept if k < 50], lambda k: (0.0, 0.0, 0.5), 50)
    _check_line(temporal, "tp1", 0, [k for k in kept if 20 <= k < 60], crew_position, 60)
    _check_line(temporal, "tp2", 1, [k for k in kept if 30 <= k < 80], lambda k: POINT, 80)
    assert "/world/telepresence/tp9" not in temporal and "/world/telepresence/g1" not in temporal
    _, text = _column(temporal["/events"], "TextLog:text")
    texts = [x[0] for x in text]
    assert "task tp1 (telepresence) active on r0" in texts
    assert "task g1 (goto) active on r0" in texts


def test_a_telepresence_target_that_leaves_hides_the_line(tmp_path):
    path = tmp_path / "gone.rrd"
    with FleetRecorder(BOX_MIN, BOX_MAX, RerunSink.save(path)) as rec:
        obs = Observer(rec, ObserverParams(rate_hz=100.0, reorder_window_s=0.0))
        obs.apply_world(wire.WorldReply(ok=True, bodies=(_info("r0"), _info("r1"))))
        obs.start_tasks([_task("tp", "r0", target_id="c1")], 0.0)
        for k in range(30):
            f = _crew_frame(k)
            if 10 <= k < 20:  # the crew member is out of the module
                f = wire.replace(
                    f,
                    body_ids=f.body_ids[:2],
                    position_m=f.position_m[:2],
                    quat_wxyz=f.quat_wxyz[:2],
                    velocity_m_s=f.velocity_m_s[:2],
                    omega_rad_s=f.omega_rad_s[:2],
                )
            obs.handle("truth", "", f)
        obs.finish()
    t, ends, clears = _lines(_read(path)[0], "tp")
    assert t.tolist() == [t_ns(k) for k in range(30) if not 10 <= k < 20]
    assert clears == [t_ns(10)]
    np.testing.assert_allclose(ends[-1, 1], crew_position(29), rtol=F32_RTOL)


class FakeFleet:
    """The fleet manager's task queries (``fleet/tasks``, ``fleet/tasks/<id>``)."""

    def __init__(self, session: zenoh.Session, keys: wire.Keys, tasks: list[wire.FleetTask]):
        self.keys = keys
        self.tasks = {t.task_id: t for t in tasks}
        self.asked: list[str] = []
        self.counter = net.DropCounter()
        self.queryable = session.declare_queryable(
            keys.fleet_all(), net.guarded_queryable(self._answer, wire.FleetQuery, self.counter)
        )

    def _answer(self, key: str, q: wire.FleetQuery) -> wire.Message:
        m = self.keys.parse(key)
        self.asked.append(f"{m.topic} {m.id or ''}".strip())
        if m.topic == "fleet_list":
            return wire.FleetList(
                tasks=tuple(
                    t
                    for t in self.tasks.values()
                    if t.state in q.states and (q.kind is None or t.kind == q.kind)
                )
            )
        task = self.tasks.get(m.id or "")
        if task is None:
            return wire.FleetReply(ok=False, reason=f"unknown task {m.id!r}")
        return wire.FleetReply(ok=True, task_id=task.task_id, task=task)


def test_telepresence_over_zenoh(router, observer_proc, tmp_path):
    """A fleet with a telepresence task already active (listed at start) and one that
    starts and ends during the run: each line joins the robot's and the target's
    truth positions at every recorded frame while its task is active."""
    rrd, stats_path = tmp_path / "tp.rrd", tmp_path / "stats.json"
    keys = wire.Keys("obs_tp")
    with net.open_session(net.NetConfig(mode="client", connect=(router,))) as session:
        sim = FakeSim(session, keys)
        sim.add("r0", "robot", space_cobot(), 0)
        sim.add("r1", "robot", space_cobot(), 1)
        fleet = FakeFleet(
            session,
            keys,
            [
                _task("tp0", "r1", target_m=POINT),
                _task("tp1", "r0", state="assigned", target_id="c1"),
            ],
        )
        p = observer_proc(
            router, "--key-root", keys.root, "--save", str(rrd), "--stats", str(stats_path)
        )
        p.wait_line("ready")
        pub = Publishers(session)
        events = {
            20: _fleet_event(1, "tp1", "active", 20, "r0"),
            50: _fleet_event(2, "tp0", "done", 50, "r1"),
            60: _fleet_event(3, "tp1", "done", 60, "r0"),
        }
        for k in range(N_TICKS):
            pub.put(keys.truth_frame(), _crew_frame(k))
            pub.put(keys.clock(), wire.Clock(tick=k, time_s=k * DT_S, mode="lockstep", dt_s=DT_S))
            if k in events:  # after the truth of its tick, as a fleet manager sends it
                pub.put(keys.fleet_events(), events[k])

        def received() -> dict:
            c = read_stats(stats_path).get("counts", {})
            return {k: c.get(k, {}).get("received") for k in ("truth", "fleet")}

        assert wait_until(lambda: received() == {"truth": N_TICKS, "fleet": 3}), received()
        assert p.stop() == 0, p.stderr
        asked = list(fleet.asked)
    assert asked == ["fleet_list", "fleet_task tp1"]
    temporal, _ = _read(rrd)
    kept = range(0, N_TICKS, 2)  # --rate 50 of 100 Hz truth
    _check_line(temporal, "tp0", 1, [k for k in kept if k < 50], lambda k: POINT, 50)
    _check_line(temporal, "tp1", 0, [k for k in kept if 20 <= k < 60], crew_position, 60)
    # The robots' cameras came with their bodies.
    for r in ("r0", "r1"):
        _, res = _column(temporal[f"/world/robots/{r}/camera"], "Pinhole:resolution")
        assert res == [[[640.0, 480.0]]]
