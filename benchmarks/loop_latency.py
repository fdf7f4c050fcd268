"""Sensors -> agent -> motors round trip over Zenoh, against a bare Zenoh ping-pong.

One run, real processes on loopback, every one a client of one ``cobot router``:

* ``agent``: a real ``cobot agent`` (its full work per tick: decode the
  Sensors, publish its RobotState, gather neighbours, autopilot update, encode
  and publish Motors), fed by this process, which plays the lockstep simulator:
  it answers the agent's ``describe``, then per tick publishes ``Sensors(k)``
  of a one-robot :class:`sim.world.World` (paper noise), waits for
  ``Motors(k)`` and steps the world with them;
* ``bare``: the baseline, an echo process that answers each ping from inside
  its Zenoh callback with a fixed reply: no decoding, no Python thread switch.
  Ping and reply have the byte sizes of the Sensors and Motors messages, and
  the publishers the simulator's and the agent's settings;
* ``wire``: an echo process with the agent's structure but no control: it
  decodes the Sensors (:func:`cobot.net.guarded`), hands it to a worker thread
  through the agent's :class:`robot_agent.agent.SensorInbox`, and the worker
  encodes and publishes ``Motors(k)`` of zeros. It splits the agent's extra
  time into "wire and thread hand-off" and "control";
* ``timed``: the :class:`robot_agent.agent.Agent` class that ``cobot agent``
  runs, in an echo process of this script, with timers wrapped around its
  control step, its autopilot update, its neighbour gather and its two puts
  (RobotState, Motors): where the step's time goes, measured inside a process
  under the same load (its round trip should match the real agent's).

The time of one sample runs from just before ``put`` of the encoded ping to
the first line of the reply's Zenoh callback in this process. The four are
measured in interleaved rounds (the order rotates), after a warm-up. It then
times, in this process without Zenoh, the agent's pieces on the same kind of
data (decode Sensors, RobotState, autopilot update, encode Motors);
``--profile`` adds a cProfile of the autopilot update.

The issue's target: the agent loop's p99 below 2x the bare ping-pong's p99.

    .venv/bin/python benchmarks/loop_latency.py [--samples 3000] [--rounds 60]
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import signal
import struct
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import zenoh

from cobot import net, security, wire
from cobot.vehicle import space_cobot
from launch.procs import Child, Supervisor
from robot_agent.agent import Agent, AgentOptions, SensorInbox, state_from_sensors
from robot_agent.autopilot import Autopilot, AutopilotParams
from sim.config import WorldConfig
from sim.world import World

PY = [sys.executable, "-m", "launch.cli"]
ROBOT = "r0"
BLOCK = zenoh.CongestionControl.BLOCK
#: The agent's motors publisher (robot_agent.agent): BLOCK and express.
REPLY_PUB = {"congestion_control": BLOCK, "express": True}
#: The simulator's sensors publisher (sim.server): BLOCK, not express.
PING_PUB = {"congestion_control": BLOCK}
SEQ = struct.Struct("<Q")
#: A bare p99 above this multiple of its p50 means the tails measure other load.
NOISY_TAIL = 3.0


# ---------------------------------------------------------------------------
# Child processes (also used by fleet_throughput.py)
# ---------------------------------------------------------------------------


def child_env() -> dict[str, str]:
    """Children use the loopback defaults, whatever ``ZENOH_CONFIG`` says here."""
    return {net.CONFIG_ENV: ""}


def wait_for_line(child: Child, text: str, timeout_s: float) -> None:
    """Wait until ``text`` appears in the child's log (see :meth:`Child.wait_for_line`)."""
    child.wait_for_line(text, timeout_s)


def _client(endpoint: str) -> net.NetConfig:
    """A client of ``endpoint``, or of the config file it names (``--secure``)."""
    if endpoint.endswith(".json5"):
        return net.NetConfig(config_file=endpoint)
    return net.NetConfig(mode="client", connect=(endpoint,))


def start_secure_router(sup: Supervisor, tmp: Path, roots: list[str]) -> dict[str, str]:
    """A second ``cobot router`` with user/password authentication and the ACL of
    :mod:`cobot.security` for robot ``r0`` under ``roots``; returns user -> config."""
    endpoint = net.tcp_endpoint(net.free_tcp_port())
    roles = security.roles([ROBOT], [])
    files: dict[str, str] = {}
    pw = {r.user: secrets.token_urlsafe(24) for r in roles}
    (tmp / "credentials.txt").write_text(security.dictionary(pw))
    acl = security.access_control(roles, roots)
    cfg = security.router_config(
        [endpoint], secrets.token_urlsafe(24), str(tmp / "credentials.txt"), acl
    )
    for user, c in [("router", cfg)] + [
        (r.user, security.client_config(r.user, pw[r.user], [endpoint])) for r in roles
    ]:
        files[user] = str(tmp / f"{user}.json5")
        Path(files[user]).write_text(security.dumps(c))
    router = sup.start(
        "router-secure", [*PY, "router", "--zenoh-config", files["router"]], env=child_env()
    )
    wait_for_line(router, "ready", 30.0)
    return files


def start_router(sup: Supervisor) -> str:
    """A ``cobot router`` on a free loopback port; returns its endpoint once ready."""
    endpoint = net.tcp_endpoint(net.free_tcp_port())
    router = sup.start("router", [*PY, "router", "--listen", endpoint], env=child_env())
    wait_for_line(router, "ready", 30.0)
    return endpoint


def percentiles_us(samples_s: list[float]) -> dict[str, float]:
    """p50, p90, p99, max and mean of durations in seconds, in microseconds."""
    if not samples_s:  # every reply lost
        return dict.fromkeys(("p50", "p90", "p99", "max", "mean"), float("nan"))
    a = np.asarray(samples_s) * 1e6
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return {"p50": p50, "p90": p90, "p99": p99, "max": a.max(), "mean": a.mean()}


# ---------------------------------------------------------------------------
# The echo processes
# ---------------------------------------------------------------------------


def echo(kind: str, endpoint: str, root: str, reply_size: int, out: str) -> None:
    """Run an echo process (``bare``, ``wire`` or ``timed``) until SIGTERM.

    ``timed`` is a :class:`robot_agent.agent.Agent`, the class ``cobot agent``
    runs, whose control step and autopilot update are wrapped in timers; their
    durations go to ``out`` (JSON) at exit.
    """
    keys = wire.Keys(root)
    stop = threading.Event()
    with net.open_session(_client(endpoint)) as session:
        if kind == "timed":
            _timed_agent(session, keys, stop, Path(out))
            return
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        pub = session.declare_publisher(keys.motors(ROBOT), **REPLY_PUB)
        if kind == "bare":
            tail = bytes(reply_size - SEQ.size)

            def on_ping(sample: zenoh.Sample) -> None:
                pub.put(sample.payload.to_bytes()[: SEQ.size] + tail)

            sub = session.declare_subscriber(keys.sensors(ROBOT), on_ping)
            print("echo bare: ready", flush=True)
            stop.wait()
        else:
            inbox = SensorInbox()
            drops = net.DropCounter()
            sub = session.declare_subscriber(
                keys.sensors(ROBOT), net.guarded(lambda k, m: inbox.put(m), wire.Sensors, drops)
            )
            zeros = (0.0,) * 6
            print("echo wire: ready", flush=True)
            while not stop.is_set():
                msg = inbox.take(0.1)
                if msg is not None:
                    motors = wire.Motors(robot_id=msg.robot_id, tick=msg.tick, commands=zeros)
                    pub.put(wire.encode(motors))
        sub.undeclare()
        pub.undeclare()


class _TimedPut:
    """A publisher whose ``put`` calls are timed (zenoh's publishers take no attributes)."""

    def __init__(self, pub: zenoh.Publisher, sink: list[float]) -> None:
        self._pub, self._sink = pub, sink

    def put(self, data: bytes) -> None:
        t0 = time.perf_counter()
        self._pub.put(data)
        self._sink.append(time.perf_counter() - t0)

    def undeclare(self) -> None:
        self._pub.undeclare()


def _timed_agent(session: zenoh.Session, keys: wire.Keys, stop: threading.Event, out: Path) -> None:
    world = one_robot_world()
    agent = Agent(
        session,
        keys,
        AgentOptions(robot_id=ROBOT),
        world.vehicle(ROBOT),
        world.config.module,
        world.config.control_period_s,
        stop,
    )
    times: dict[str, list[float]] = {"step": [], "update": [], "gather": [], "put": []}

    def timed(name: str, fn: Callable[..., object]) -> Callable[..., object]:
        def wrapper(*args: object, **kwargs: object) -> object:
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                times[name].append(time.perf_counter() - t0)

        return wrapper

    # The instance attributes shadow the methods: the loop calls the timed ones.
    agent._step = timed("step", agent._step)  # type: ignore[method-assign]
    agent.autopilot.update = timed("update", agent.autopilot.update)  # type: ignore[method-assign]
    agent.neighbours.gather = timed("gather", agent.neighbours.gather)  # type: ignore[method-assign]
    agent._pub_state = _TimedPut(agent._pub_state, times["put"])  # type: ignore[assignment]
    agent._pub_motors = _TimedPut(agent._pub_motors, times["put"])  # type: ignore[assignment]

    def on_term(*_: object) -> None:
        stop.set()
        agent.wake()

    signal.signal(signal.SIGTERM, on_term)
    print("echo timed: ready", flush=True)
    try:
        agent.run()
    finally:
        agent.close()
    out.write_text(json.dumps(times))


# ---------------------------------------------------------------------------
# The played simulator
# ---------------------------------------------------------------------------


def one_robot_world() -> World:
    world = World(WorldConfig(noise="paper", seed=3))
    world.add_robot(ROBOT, space_cobot(), (0.0, 0.0, 1.0))
    return world


def sensors_of(world: World) -> wire.Sensors:
    """The Sensors message of the world's one robot, built as ``sim.server`` builds it."""
    b = world.sensors_batch()
    return wire.Sensors(
        robot_id=ROBOT,
        tick=world.tick,
        time_s=world.time_s,
        position_m=tuple(b.position_m[0].tolist()),
        velocity_m_s=tuple(b.velocity_m_s[0].tolist()),
        quat_wxyz=tuple(b.quat_wxyz[0].tolist()),
        omega_rad_s=tuple(b.omega_rad_s[0].tolist()),
    )


class Pinger:
    """One variant: publishes pings on ``robot/r0/sensors`` of its key root and
    times the matching reply on ``robot/r0/motors``.

    ``reply_id(payload)`` says which ping a reply answers (a late reply to a
    timed-out ping must not count for the next one).
    """

    def __init__(
        self,
        name: str,
        session: zenoh.Session,
        keys: wire.Keys,
        ping_of: Callable[[int, bytes], bytes],
        reply_id: Callable[[bytes], tuple[int, np.ndarray | None]],
    ) -> None:
        self.name = name
        self.world = one_robot_world()
        self._ping_of = ping_of
        self._reply_id = reply_id
        self._cond = threading.Condition()
        self._want = -1
        self._arrived_s: float | None = None
        self._commands: np.ndarray | None = None
        self.samples_s: list[float] = []
        self.lost = 0
        self.ping_bytes = 0
        self.reply_bytes = 0
        self._pub = session.declare_publisher(keys.sensors(ROBOT), **PING_PUB)
        self._sub = session.declare_subscriber(keys.motors(ROBOT), self._on_reply)

    def _on_reply(self, sample: zenoh.Sample) -> None:
        t = time.perf_counter()  # first: what follows is this process's cost, not the loop's
        data = sample.payload.to_bytes()
        try:
            seq, commands = self._reply_id(data)
        except wire.WireError:
            return
        with self._cond:
            if seq == self._want and self._arrived_s is None:
                self._arrived_s, self._commands = t, commands
                self.reply_bytes = len(data)
                self._cond.notify_all()

    def sample(self, timeout_s: float) -> float | None:
        """One lockstep tick: ping, wait for the reply, step the world. Round trip in s."""
        w = self.world
        data = self._ping_of(w.tick, wire.encode(sensors_of(w)))
        self.ping_bytes = len(data)
        with self._cond:
            self._want, self._arrived_s, self._commands = w.tick, None, None
        t0 = time.perf_counter()
        self._pub.put(data)
        with self._cond:
            self._cond.wait_for(lambda: self._arrived_s is not None, timeout_s)
            arrived, commands = self._arrived_s, self._commands
        w.step({ROBOT: commands} if commands is not None else {})
        return None if arrived is None else arrived - t0

    def first_reply(self, timeout_s: float) -> None:
        """Ping until one reply comes (the echo's subscription reaches the router late)."""
        deadline = time.monotonic() + timeout_s
        while self.sample(0.2) is None:
            if time.monotonic() > deadline:
                raise RuntimeError(f"{self.name}: no reply within {timeout_s:g} s")

    def close(self) -> None:
        self._sub.undeclare()
        self._pub.undeclare()


def _bare_ping(tick: int, sensors: bytes) -> bytes:
    return SEQ.pack(tick) + sensors[SEQ.size :]


def _bare_id(data: bytes) -> tuple[int, np.ndarray | None]:
    return SEQ.unpack_from(data)[0], None


def _motors_id(data: bytes) -> tuple[int, np.ndarray | None]:
    m = wire.decode(wire.Motors, data)
    return m.tick, np.asarray(m.commands)


def _motors_tick(data: bytes) -> tuple[int, np.ndarray | None]:
    return wire.decode(wire.Motors, data).tick, None


def _same(tick: int, sensors: bytes) -> bytes:
    return sensors


# ---------------------------------------------------------------------------
# Where the time goes: the agent's pieces, in this process
# ---------------------------------------------------------------------------


def pieces_us(n: int) -> dict[str, dict[str, float]]:
    """Per-call times of the agent's work per tick, on a held robot with paper noise."""
    world = one_robot_world()
    ap = Autopilot(
        world.vehicle(ROBOT),
        AutopilotParams(controller="paper"),
        world.config.module,
        control_period_s=world.config.control_period_s,
    )
    times: dict[str, list[float]] = {
        k: [] for k in ("decode Sensors", "RobotState", "autopilot update", "encode Motors")
    }
    radius = ap.radius_m
    pc = time.perf_counter
    for _ in range(n):
        data = wire.encode(sensors_of(world))
        t0 = pc()
        msg = wire.decode(wire.Sensors, data)
        t1 = pc()
        state = state_from_sensors(msg)
        rs = wire.RobotState(
            robot_id=ROBOT,
            tick=msg.tick,
            time_s=msg.time_s,
            position_m=msg.position_m,
            velocity_m_s=msg.velocity_m_s,
            radius_m=radius,
        )
        wire.encode(rs)
        t2 = pc()
        out = ap.update(msg.time_s, state, None, None)
        t3 = pc()
        motors = wire.Motors(robot_id=ROBOT, tick=msg.tick, commands=tuple(out.commands.tolist()))
        wire.encode(motors)
        t4 = pc()
        for k, dt in zip(times, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
            times[k].append(dt)
        world.step({ROBOT: out.commands})
    return {k: percentiles_us(v[n // 10 :]) for k, v in times.items()}


def profile_update(n: int) -> None:
    """cProfile of the autopilot update alone (held robot, paper noise): the top
    functions by cumulative time (profiling inflates every call, compare shares)."""
    import cProfile
    import pstats

    world = one_robot_world()
    ap = Autopilot(
        world.vehicle(ROBOT),
        AutopilotParams(controller="paper"),
        world.config.module,
        control_period_s=world.config.control_period_s,
    )
    batches = []
    for _ in range(n):
        b = world.sensors_batch()
        batches.append((b.time_s, b.state(0)))
        world.step({ROBOT: ap.update(b.time_s, b.state(0)).commands})
    ap2 = Autopilot(
        world.vehicle(ROBOT),
        AutopilotParams(controller="paper"),
        world.config.module,
        control_period_s=world.config.control_period_s,
    )
    prof = cProfile.Profile()
    prof.enable()
    for t, st in batches:
        ap2.update(t, st)
    prof.disable()
    print("\nprofile of Autopilot.update (cumulative, top 20):")
    pstats.Stats(prof, stream=sys.stdout).sort_stats("cumulative").print_stats(20)


# ---------------------------------------------------------------------------
# The run
# ---------------------------------------------------------------------------


VARIANTS = ("bare", "wire", "timed", "agent")
#: with --secure: the bare ping-pong and the agent again, through a router with
#: user/password authentication and the access-control rules of cobot.security
SECURE_VARIANTS = ("bare_secure", "agent_secure")
LABELS = {
    "bare_secure": "bare ping-pong, auth + ACL",
    "agent_secure": "cobot agent process, auth + ACL",
    "bare": "bare ping-pong (baseline)",
    "wire": "wire echo (decode, hand-off, encode)",
    "timed": "Agent class, timed inside",
    "agent": "cobot agent process (full tick)",
}


def _describe_reply(world: World) -> wire.WorldReply:
    module = world.config.module
    return wire.WorldReply(
        ok=True,
        bodies=(
            wire.BodyInfo(
                body_id=ROBOT,
                kind="robot",
                position_m=(0.0, 0.0, 1.0),
                quat_wxyz=(1.0, 0.0, 0.0, 0.0),
                vehicle=world.vehicle(ROBOT),
            ),
        ),
        module_min_m=module.min_m,
        module_max_m=module.max_m,
        control_period_s=world.config.control_period_s,
    )


def _stopped_line(child: Child) -> str:
    lines = [ln for ln in child.log_tail(5).splitlines() if ": stopped, " in ln]
    return lines[-1].split(": stopped, ", 1)[1] if lines else child.log_tail(5)


def _agent_side(
    session: zenoh.Session, keys: wire.Keys, describe: wire.WorldReply
) -> tuple[list[object], threading.Event]:
    """This process plays the sim for an agent under ``keys``: it answers its
    ``describe`` and waits for its token. Returns (entities to undeclare, token seen)."""
    drops = net.DropCounter()
    queryable = session.declare_queryable(
        keys.world_view(), net.guarded_queryable(lambda k, r: describe, wire.WorldRequest, drops)
    )
    token_seen = threading.Event()

    def on_token(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            token_seen.set()

    token_sub = session.liveliness().declare_subscriber(keys.alive(ROBOT), on_token, history=True)
    return [queryable, token_sub], token_seen


def _interleaved(pingers: dict[str, Pinger], a: argparse.Namespace) -> None:
    """The timed samples: ``a.rounds`` rounds, every variant in each, the order rotating."""
    per_round = max(1, a.samples // a.rounds)
    order = list(pingers)
    for r in range(a.rounds):
        shift = r % len(order)
        for name in order[shift:] + order[:shift]:
            p = pingers[name]
            for _ in range(per_round):
                rtt = p.sample(a.timeout_s)
                if rtt is None:
                    p.lost += 1
                else:
                    p.samples_s.append(rtt)


def measure(a: argparse.Namespace) -> tuple[dict[str, Pinger], dict[str, object]]:
    """Start everything, time every variant, stop everything."""
    variants = VARIANTS + (SECURE_VARIANTS if a.secure else ())
    roots = {v: f"bench_loop_{v}" for v in variants}
    keys = {v: wire.Keys(r) for v, r in roots.items()}
    reply_size = len(wire.encode(wire.Motors(robot_id=ROBOT, tick=0, commands=(0.0,) * 6)))
    describe = _describe_reply(one_robot_world())
    info: dict[str, object] = {}
    t_start = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp, Supervisor(Path(tmp)) as sup, ExitStack() as stack:
        timed_out = Path(tmp) / "timed.json"
        endpoint = start_router(sup)
        session = stack.enter_context(net.open_session(_client(endpoint)))
        # variant -> (its session, how its processes reach the router)
        where = {v: (session, endpoint) for v in VARIANTS}
        if a.secure:
            files = start_secure_router(sup, Path(tmp), [roots[v] for v in SECURE_VARIANTS])
            # this process plays the sim (its role), the echo and agent are agent r0
            secure = stack.enter_context(net.open_session(_client(files["sim"])))
            where.update({v: (secure, files[f"agent-{ROBOT}"]) for v in SECURE_VARIANTS})
        undeclare: list[object] = []
        agents: dict[str, Child] = {}
        seen: dict[str, threading.Event] = {}
        for v in ("agent", "agent_secure")[: 2 if a.secure else 1]:
            ents, seen[v] = _agent_side(where[v][0], keys[v], describe)
            undeclare += ents
            reach = where[v][1]
            flag = "--zenoh-config" if reach.endswith(".json5") else "--connect"
            agents[v] = sup.start(
                v,
                [*PY, "agent", "--id", ROBOT, flag, reach, "--key-root", roots[v]],
                env=child_env(),
            )
        echo_of = {v: v.split("_")[0] for v in variants if not v.startswith("agent")}
        echoes = {
            v: sup.start(
                f"echo-{v}",
                [
                    sys.executable,
                    __file__,
                    "--echo",
                    kind,
                    where[v][1],
                    roots[v],
                    str(reply_size),
                    str(timed_out),
                ],
                env=child_env(),
            )  # fmt: skip
            for v, kind in echo_of.items()
        }
        shape = {"bare": (_bare_ping, _bare_id), "wire": (_same, _motors_tick)}
        shape.update({"timed": (_same, _motors_id), "agent": (_same, _motors_id)})
        pingers = {v: Pinger(v, where[v][0], keys[v], *shape[v.split("_")[0]]) for v in variants}
        try:
            for v, child in agents.items():
                wait_for_line(child, f"cobot agent {ROBOT}: ready", 300.0)  # at load 30: > 90 s
                if not seen[v].wait(30.0):
                    raise RuntimeError(f"{v}: the agent's liveliness token never appeared")
            for v, child in echoes.items():
                wait_for_line(child, f"echo {echo_of[v]}: ready", 90.0)
            for p in pingers.values():
                p.first_reply(20.0)
                for _ in range(a.warmup):
                    p.sample(a.timeout_s)
            info["startup_s"] = time.monotonic() - t_start
            t_timed = time.monotonic()
            _interleaved(pingers, a)
            info["timed_s"] = time.monotonic() - t_timed
            info["load"] = os.getloadavg()[0]
        finally:
            for p in pingers.values():
                p.close()
            for e in undeclare:
                net.undeclare(e)
        info["agent_exit"] = sup.stop(agents["agent"], 10.0)
        info["agent_stopped"] = _stopped_line(agents["agent"])
        info["timed_exit"] = sup.stop(echoes["timed"], 10.0)
        # The timed agent's first ticks are the warm-up: drop as many as were untimed.
        skip = 1 + a.warmup
        inside = json.loads(timed_out.read_text())
        # Two puts per tick: RobotState, then Motors; one gather.
        puts = np.asarray(inside["put"])
        inside["put"] = puts[: puts.size // 2 * 2].reshape(-1, 2).sum(axis=1).tolist()
        info["inside"] = {k: percentiles_us(v[skip:]) for k, v in inside.items()}
    return pingers, info


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=3000, help="timed round trips per variant")
    ap.add_argument("--rounds", type=int, default=60, help="interleaved rounds")
    ap.add_argument("--warmup", type=int, default=200, help="untimed round trips per variant")
    ap.add_argument("--timeout-s", type=float, default=1.0, help="a reply later than this is lost")
    ap.add_argument("--pieces", type=int, default=3000, help="in-process timings of each piece")
    ap.add_argument("--profile", action="store_true", help="also profile the autopilot update")
    ap.add_argument(
        "--secure",
        action="store_true",
        help="also the bare and agent loops through a router with authentication and ACL",
    )
    ap.add_argument("--echo", nargs=5, metavar=("KIND", "ENDPOINT", "ROOT", "REPLY_BYTES", "OUT"))
    a = ap.parse_args()
    if a.echo:
        kind, endpoint, root, size, out = a.echo
        echo(kind, endpoint, root, int(size), out)
        return
    for name in ("samples", "rounds", "warmup", "pieces"):
        if getattr(a, name) < 1:
            ap.error(f"--{name}: expected an integer >= 1, got {getattr(a, name)}")
    if not a.timeout_s > 0:
        ap.error(f"--timeout-s: expected > 0, got {a.timeout_s}")

    pingers, info = measure(a)
    stats = {n: percentiles_us(p.samples_s) for n, p in pingers.items()}
    bare, wire_, agent = stats["bare"], stats["wire"], stats["agent"]
    pa = pingers["agent"]
    print(
        f"Sensors -> Motors round trip over Zenoh through a router on loopback: "
        f"{len(pa.samples_s)} samples per variant in {a.rounds} interleaved rounds; "
        f"ping {pa.ping_bytes} B, reply {pa.reply_bytes} B; {os.cpu_count()} cores; "
        f"start-up {info['startup_s']:.1f} s, timed part {info['timed_s']:.1f} s, "
        f"1-min load average after it {info['load']:.1f}"
    )
    print(f"{'variant':38} {'p50 us':>7} {'p90 us':>7} {'p99 us':>7} {'max us':>8} {'lost':>5}")
    for n in pingers:
        s = stats[n]
        print(
            f"{LABELS[n]:38} {s['p50']:7.0f} {s['p90']:7.0f} {s['p99']:7.0f} {s['max']:8.0f} "
            f"{pingers[n].lost:5d}"
        )
    for q in ("p50", "p99"):
        print(
            f"agent / bare at {q}: {agent[q] / bare[q]:.2f}x (the agent adds "
            f"{agent[q] - bare[q]:.0f} us = {(agent[q] - bare[q]) / bare[q]:.2f}x the bare one)"
        )
    if a.secure:
        for base in ("bare", "agent"):
            sec, raw = stats[f"{base}_secure"], stats[base]
            print(
                f"{base} with authentication + ACL / without: "
                + ", ".join(
                    f"{q} {sec[q] / raw[q]:.2f}x ({sec[q] - raw[q]:+.0f} us)"
                    for q in ("p50", "p99")
                )
            )
    met = agent["p99"] < 2.0 * bare["p99"]
    print(f"target, agent p99 < 2 x bare p99: {'met' if met else 'NOT met'}")
    if bare["p99"] > NOISY_TAIL * bare["p50"]:
        # On a quiet machine the bare p99 is about twice its p50; far more means the
        # tails are other processes' scheduling, and the verdict says little.
        print(
            f"  caution: the bare p99 is {bare['p99'] / bare['p50']:.1f}x its p50: the tails "
            f"are dominated by other load on the shared cores; rerun when the machine is quiet"
        )

    inside = info["inside"]
    step, update = inside["step"], inside["update"]  # type: ignore[index]
    put, gather = inside["put"], inside["gather"]  # type: ignore[index]
    rest = step["p50"] - update["p50"] - put["p50"] - gather["p50"]
    timed = stats["timed"]
    print("\nwhere the time goes, p50 (p99) in us:")
    rows = [
        ("transport: bare round trip via the router", bare["p50"], bare["p99"]),
        ("+ decode, thread hand-off, encode (wire - bare)", wire_["p50"] - bare["p50"], None),
        ("+ the agent's control step, measured inside", step["p50"], step["p99"]),
        ("    of which autopilot update", update["p50"], update["p99"]),
        ("    of which two puts (RobotState, Motors)", put["p50"], put["p99"]),
        ("    of which neighbour gather", gather["p50"], gather["p99"]),
        ("    the rest (messages built, encoded, lock)", rest, None),
        ("= sum (the wire echo's round trip + the step)", wire_["p50"] + step["p50"], None),
        ("  measured: the Agent class timed inside", timed["p50"], timed["p99"]),
        ("  measured: the cobot agent process", agent["p50"], agent["p99"]),
    ]
    for label, p50, p99 in rows:
        tail = f" ({p99:6.0f})" if p99 is not None else ""
        print(f"  {label:50} {p50:6.0f}{tail}")
    pieces = pieces_us(a.pieces)
    print("  the agent's pieces in this process, no Zenoh, p50 (p99) in us:")
    for k, s in pieces.items():
        print(f"    {k:46} {s['p50']:6.1f} ({s['p99']:6.1f})")
    print(f"agent exit {info['agent_exit']}, its counters: {info['agent_stopped']}")
    if a.profile:
        profile_update(a.pieces)


if __name__ == "__main__":
    main()
