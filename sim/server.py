"""``cobot sim``: the simulator server, the shared MuJoCo world over Zenoh.

It wraps one :class:`sim.world.World` unchanged and puts it on the wire
(keys and messages of :mod:`cobot.wire`, protocol in docs/ARCHITECTURE.md,
"The lockstep clock"):

- every tick ``k`` it publishes ``Sensors(k)`` per robot, a ``TruthFrame`` every
  ``--truth-every`` ticks and ``Clock(k)``; ``Event``s when something changes
  (``spawned``, ``removed``, ``robot_timeout`` once per outage);
- it subscribes to every robot's ``Motors`` and to the robots' liveliness tokens;
- it answers ``sim/world`` queries: spawn a robot or a payload, remove a body,
  describe the world (the ``describe`` reply's ``reason`` holds the server's
  counters as JSON, see :meth:`SimServer.stats`).

Clock modes
-----------
Lockstep (default): tick ``k`` is published, then the server waits until it holds
``Motors(k)`` from every *live* robot (its token ``robot/<id>/alive`` was present
when ``Sensors(k)`` went out and still is), or until ``--step-timeout-ms`` has
passed; a missing robot flies that tick with its motors off. Only complete
command sets (or timeouts) decide when to step, and the physics sees only the
commands, so the same scenario, seed and agents give identical trajectories.

Real time (``--realtime``): one tick per control period of wall time; each
robot's last command is held until it is older than ``--command-timeout-ms``,
then its motors are off. A server that falls behind says so and carries on
(no physics is skipped to catch up).

Threads
-------
MuJoCo is not thread-safe, so Zenoh callbacks only validate and enqueue (into a
:class:`CommandGate`); the main thread steps the world, applies ``sim/world``
requests between ticks and answers them by holding the query object (a
callback never waits for the main thread: that would stall the session's
receive path and, with it, the motors the main thread waits for). Malformed
input is counted per key (:class:`cobot.net.DropCounter`), never raised.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from numpy.typing import NDArray

from cobot import net, so3, wire
from cobot.errors import UsageError, check_number_flag
from cobot.scenario import (
    PayloadSpec,
    RobotSpec,
    Scenario,
    ScenarioError,
    read_toml,
    scenario_from_table,
)
from cobot.service import Service, Shell, serve
from cobot.vehicle import MassProperties, Vehicle
from sim.config import SensorNoise, WorldConfig
from sim.faults import RotorFault
from sim.world import (
    DOCK_PORT,
    PAYLOAD_PORT,
    Link,
    NeighbourBatch,
    SensedObstacle,
    World,
    WorldEvent,
)

HELP = "the simulator server: the shared MuJoCo world over Zenoh"

log = logging.getLogger("cobot.sim")

DEFAULT_STEP_TIMEOUT_MS = 250.0
DEFAULT_START_TIMEOUT_S = 30.0
DEFAULT_COMMAND_TIMEOUT_MS = 100.0
#: Wall seconds between two progress lines on stderr.
PROGRESS_INTERVAL_S = 10.0
#: Most ``sim/world`` requests queued at once; more are refused at once.
MAX_PENDING_QUERIES = 256
#: Sim seconds between two ``DockFlow`` of a dock through which nothing flows.
DOCK_FLOW_EVERY_S = 1.0

Array = NDArray[np.float64]


# ---------------------------------------------------------------------------
# Options and the world file
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class SimOptions:
    """How the server runs (the command-line flags).

    Parameters
    ----------
    realtime : step on the wall clock instead of in lockstep with the agents.
    duration_s : stop (exit 0) after this much simulated time; None runs until a signal.
    step_timeout_ms : lockstep: longest wait for a live robot's motors of a tick.
    start_timeout_s : lockstep: longest wait before tick 0 for every robot's agent.
    truth_every : publish the ground truth every this many ticks.
    command_timeout_ms : real time: a command older than this means motors off.
    """

    realtime: bool = False
    duration_s: float | None = None
    step_timeout_ms: float = DEFAULT_STEP_TIMEOUT_MS
    start_timeout_s: float = DEFAULT_START_TIMEOUT_S
    truth_every: int = 1
    command_timeout_ms: float = DEFAULT_COMMAND_TIMEOUT_MS

    def __post_init__(self) -> None:
        def positive(name: str, flag: str, allow_zero: bool = False) -> None:
            check_number_flag(getattr(self, name), flag, allow_zero)

        if self.duration_s is not None:
            positive("duration_s", "--duration")
        positive("step_timeout_ms", "--step-timeout-ms")
        positive("start_timeout_s", "--start-timeout-s", allow_zero=True)
        positive("command_timeout_ms", "--command-timeout-ms")
        t = self.truth_every
        if isinstance(t, bool) or not isinstance(t, int) or t < 1:
            raise UsageError(f"--truth-every: expected an integer >= 1, got {t!r}")


@dataclass(frozen=True)
class WorldSetup:
    """What the server builds its world from: the configuration and the bodies at start.

    Robots are added in file order, then payloads, docks and crew (the order fixes
    MuJoCo's body order, so an in-process run that builds the same setup is
    bit-identical).
    """

    name: str
    config: WorldConfig
    robots: tuple[RobotSpec, ...] = ()
    payloads: tuple[PayloadSpec, ...] = ()
    docks: tuple[Any, ...] = ()  # cobot.scenario.DockSpec
    crew: tuple[Any, ...] = ()  # cobot.scenario.CrewSpec
    faults: tuple[Any, ...] = ()  # cobot.scenario.FaultSpec


def world_config_of(scenario: Scenario, seed: int | None = None) -> WorldConfig:
    """The :class:`WorldConfig` of a scenario's world section (seed: the scenario's or
    ``seed``), with its optional simulator parameters (coupling rule, batteries)."""
    w = scenario.world
    table: dict[str, Any] = {
        "module_min_m": list(w.module.min_m),
        "module_max_m": list(w.module.max_m),
        "physics_dt_s": w.physics_dt_s,
        "control_period_s": w.control_period_s,
        "seed": scenario.seed if seed is None else seed,
        "noise": w.noise,
        "kind": getattr(w, "kind", "module"),
    }
    options = getattr(w, "sim_options", None)
    if options is not None:
        table.update(options())
    return WorldConfig.from_dict(table)


def load_world_file(path: str | Path, seed: int | None = None) -> WorldSetup:
    """Read ``--world FILE``: a scenario TOML, or a plain world file of one ``[world]`` table.

    A plain world file takes every key of :meth:`WorldConfig.from_dict` (its
    ``seed`` too); a scenario's world section is mapped by :func:`world_config_of`.
    ``seed`` (``--seed``) overrides the file's seed.

    Raises
    ------
    UsageError
        Naming the file and the field that is wrong.
    """
    p = Path(path)
    try:
        table = read_toml(p, "world file")
        if set(table) == {"world"}:
            world_table = dict(table["world"]) if isinstance(table["world"], Mapping) else None
            if world_table is None:
                raise ValueError("world: expected a table")
            if seed is not None:
                world_table["seed"] = seed
            return WorldSetup(p.stem, WorldConfig.from_dict(world_table))
        scenario = scenario_from_table(table, p.parent, str(p))  # the file is read once
        return WorldSetup(
            scenario.name,
            world_config_of(scenario, seed),
            scenario.robots,
            scenario.payloads,
            tuple(getattr(scenario, "docks", ())),
            tuple(getattr(scenario, "crew", ())),
            tuple(getattr(scenario, "faults", ())),
        )
    except (ScenarioError, ValueError) as exc:
        raise UsageError(f"--world {p}: {exc}") from None


def make_world(config: WorldConfig) -> World:
    """An empty world of the configuration's kind: the 3-D module, or the planar
    air-bearing table (:class:`sim.planar.PlanarWorld`, the same interface)."""
    if config.kind == "planar":
        from sim.planar import PlanarWorld  # pymunk only where it is used

        return PlanarWorld(config)
    return World(config)


def build_world(setup: WorldSetup) -> World:
    """A :class:`World` with the setup's robots (their initial state of charge),
    payloads (port, declared mass; ``attach_to`` welded), docks and crew.

    Raises
    ------
    ValueError
        Naming the body that cannot be placed (outside the module, overlapping).
    """
    world = make_world(setup.config)
    for r in setup.robots:
        soc = getattr(r, "initial_soc", 1.0)
        world.add_robot(r.id, r.vehicle, r.position_m, r.quat_wxyz, battery_soc=soc)
    for p in setup.payloads:
        world.add_payload(
            p.id,
            p.mass_kg,
            p.radius_m,
            p.position_m,
            port_position_m=getattr(p, "port_position_m", None),
            port_axis=getattr(p, "port_axis", (0.0, 0.0, 1.0)),
            mass_declared=getattr(p, "mass_declared", True),
        )
        if p.attach_to is not None:
            world.attach(p.attach_to, p.id)
    for d in setup.docks:
        world.add_dock(
            d.id, d.port_position_m, d.port_axis, d.rated_power_w, d.link_efficiency, d.power_on
        )
    for c in setup.crew:
        world.add_crew(c.id, c.radius_m, c.path, c.loop)
    for f in setup.faults:
        world.add_rotor_fault(RotorFault(f.time_s, f.robot, f.rotor, f.mode, f.value))
    return world


# ---------------------------------------------------------------------------
# The gate between Zenoh's threads and the main loop
# ---------------------------------------------------------------------------


@dataclass
class TickResult:
    """What the lockstep wait for one tick ended with.

    ``commands``: robot id -> (N,) commands received for the tick; ``missed``:
    robots waited for that sent nothing in time (token still present);
    ``gone``: robots waited for whose token went away during the wait; ``armed``:
    robot id -> the ports its motors message armed (for the robots in ``commands``).
    """

    commands: dict[str, Array]
    missed: tuple[str, ...] = ()
    gone: tuple[str, ...] = ()
    armed: dict[str, tuple[str, ...]] = field(default_factory=dict)


@dataclass
class _Held:
    commands: Array
    received_s: float
    armed: tuple[str, ...] = ()


@dataclass
class DockInputs:
    """What the dock stations said since the last look: the newest ``power_on`` per
    dock, the docks whose station token is present now, and every dock whose station
    has ever been seen."""

    power_on: dict[str, bool]
    alive: frozenset[str]
    seen: frozenset[str]


@dataclass
class _GateState:
    rotor_counts: dict[str, int] = field(default_factory=dict)
    ports: dict[str, frozenset[str]] = field(default_factory=dict)
    alive: set[str] = field(default_factory=set)
    tick: int = -1
    waited: frozenset[str] = frozenset()
    received: dict[str, Array] = field(default_factory=dict)
    received_armed: dict[str, tuple[str, ...]] = field(default_factory=dict)
    held: dict[str, _Held] = field(default_factory=dict)
    queries: deque[Any] = field(default_factory=deque)
    dock_power: dict[str, bool] = field(default_factory=dict)
    dock_alive: set[str] = field(default_factory=set)
    dock_seen: set[str] = field(default_factory=set)
    stopped: bool = False


#: Longest single condition wait. A signal handler runs on the main thread and may
#: set ``stopped`` between the check and the wait (its notify is then lost), so
#: every wait re-checks at least this often.
_STOP_POLL_S = 0.1


class CommandGate:
    """Thread-safe meeting point of the Zenoh callbacks and the main loop.

    Callbacks call :meth:`offer_motors`, :meth:`token`, :meth:`push_query`; the
    main loop opens a tick, waits on a :class:`threading.Condition` (no busy
    loop) and collects. Holds no Zenoh objects, so it is tested on its own.

    Parameters
    ----------
    realtime : hold the latest command per robot instead of collecting one tick's.
    clock : monotonic seconds (receive times of real-time commands).
    """

    def __init__(self, realtime: bool = False, clock: Callable[[], float] = time.monotonic):
        self._realtime = realtime
        self._clock = clock
        # Re-entrant: a signal handler on the main thread may wake() while it holds the lock.
        self._cond = threading.Condition(threading.RLock())
        self._s = _GateState()

    # ----------------------------------------------------------- callbacks

    def offer_motors(
        self, robot_id: str, tick: int, commands: Array, armed_ports: tuple[str, ...] = ()
    ) -> tuple[str, str] | None:
        """Take one robot's commands and armed ports; return None, or why they were refused.

        The refusal is ``(category, reason)``: category ``"malformed"`` (unknown
        robot, wrong number of commands, a port the robot does not have) or
        ``"stale"`` (not the current tick, or a second message for it; lockstep only).
        """
        with self._cond:
            s = self._s
            n = s.rotor_counts.get(robot_id)
            if n is None:
                return "malformed", f"unknown robot {robot_id!r} (robots: {sorted(s.rotor_counts)})"
            if commands.shape != (n,):
                return "malformed", (
                    f"robot {robot_id!r} has {n} rotors, got {commands.shape[0]} commands"
                )
            ports = s.ports.get(robot_id)
            if ports is not None:
                bad = sorted(set(armed_ports) - ports)
                if bad:
                    return "malformed", (
                        f"robot {robot_id!r} has no port {bad[0]!r} (ports: {sorted(ports)})"
                    )
            if self._realtime:
                s.held[robot_id] = _Held(commands, self._clock(), tuple(armed_ports))
                return None
            if tick != s.tick:
                return "stale", f"motors for tick {tick} at tick {s.tick}"
            if robot_id in s.received:
                return "stale", f"second motors message for tick {tick}"
            s.received[robot_id] = commands
            s.received_armed[robot_id] = tuple(armed_ports)
            if robot_id in s.waited:
                self._cond.notify_all()
            return None

    def dock_status(self, dock_id: str, power_on: bool) -> None:
        """A dock station reported its power state."""
        with self._cond:
            self._s.dock_power[dock_id] = power_on

    def dock_token(self, dock_id: str, present: bool) -> None:
        """A dock station's liveliness token appeared (``present``) or went away."""
        with self._cond:
            if present:
                self._s.dock_alive.add(dock_id)
                self._s.dock_seen.add(dock_id)
            else:
                self._s.dock_alive.discard(dock_id)

    def dock_inputs(self) -> DockInputs:
        """The dock stations' news since the last call (power states are taken once)."""
        with self._cond:
            s = self._s
            out = DockInputs(dict(s.dock_power), frozenset(s.dock_alive), frozenset(s.dock_seen))
            s.dock_power.clear()
            return out

    def token(self, robot_id: str, present: bool) -> None:
        """A liveliness token appeared (``present``) or went away."""
        with self._cond:
            if present:
                self._s.alive.add(robot_id)
            else:
                self._s.alive.discard(robot_id)
            self._cond.notify_all()

    def push_query(self, item: object) -> bool:
        """Queue a world request for the main loop; False if the queue is full."""
        with self._cond:
            if len(self._s.queries) >= MAX_PENDING_QUERIES:
                return False
            self._s.queries.append(item)
            self._cond.notify_all()
            return True

    def wake(self, stop: bool = False) -> None:
        """Wake the main loop; with ``stop``, every later wait returns at once."""
        with self._cond:
            self._s.stopped = self._s.stopped or stop
            self._cond.notify_all()

    # ----------------------------------------------------------- main loop

    @property
    def stopped(self) -> bool:
        with self._cond:
            return self._s.stopped

    def set_robots(
        self, rotor_counts: Mapping[str, int], ports: Mapping[str, Iterable[str]] | None = None
    ) -> None:
        """The robots in the world, their rotor counts and port names (after every
        spawn or remove; without ``ports`` any port name is taken)."""
        with self._cond:
            s = self._s
            s.rotor_counts = dict(rotor_counts)
            s.ports = {} if ports is None else {r: frozenset(p) for r, p in ports.items()}
            for gone in set(s.held) - set(rotor_counts):
                del s.held[gone]
            for gone in set(s.received) - set(rotor_counts):
                del s.received[gone]
                s.received_armed.pop(gone, None)
            s.waited = frozenset(r for r in s.waited if r in rotor_counts)
            self._cond.notify_all()

    def alive(self) -> frozenset[str]:
        """Robots (in the world or not) whose agent's token is present."""
        with self._cond:
            return frozenset(self._s.alive)

    def open_tick(self, tick: int) -> frozenset[str]:
        """Start collecting tick ``tick``; return the robots it will wait for.

        Those are the robots in the world whose token is present now, before
        ``Sensors(tick)`` go out: an agent that appears later is waited for from
        the next tick on (it may have missed this tick's sensors).
        """
        with self._cond:
            s = self._s
            s.tick = tick
            s.received = {}
            s.received_armed = {}
            s.waited = frozenset(r for r in s.rotor_counts if r in s.alive)
            return s.waited

    def pop_queries(self) -> list[Any]:
        with self._cond:
            out = list(self._s.queries)
            self._s.queries.clear()
            return out

    def wait_queries_or_start(self, required: Iterable[str], deadline_s: float) -> bool:
        """Wait until every robot in ``required`` has a token, a query is queued,
        the deadline passes or a stop; True when all are present."""
        req = set(required)
        with self._cond:
            while True:
                s = self._s
                if req <= s.alive:
                    return True
                if s.queries or s.stopped:
                    return False
                remaining = deadline_s - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(min(remaining, _STOP_POLL_S))

    def wait_tick(self, deadline_s: float) -> TickResult | None:
        """Wait for the open tick's commands.

        Returns None early when a query is queued (handle it, then call again)
        and a :class:`TickResult` when every live waited-for robot has sent its
        commands, at the deadline, or on a stop.
        """
        with self._cond:
            while True:
                s = self._s
                pending = [r for r in s.waited if r not in s.received and r in s.alive]
                timed_out = time.monotonic() >= deadline_s
                if not pending or timed_out or s.stopped:
                    gone = [r for r in s.waited if r not in s.received and r not in s.alive]
                    return TickResult(
                        dict(s.received),
                        tuple(sorted(pending)),
                        tuple(sorted(gone)),
                        dict(s.received_armed),
                    )
                if s.queries:
                    return None
                self._cond.wait(min(deadline_s - time.monotonic(), _STOP_POLL_S))

    def wait_until(self, deadline_s: float) -> bool:
        """Sleep until the deadline or a stop, returning early (False) for a query;
        True at the deadline."""
        with self._cond:
            while True:
                if self._s.stopped:
                    return True
                if self._s.queries:
                    return False
                remaining = deadline_s - time.monotonic()
                if remaining <= 0:
                    return True
                self._cond.wait(min(remaining, _STOP_POLL_S))

    def held_commands(self, max_age_s: float) -> tuple[dict[str, Array], tuple[str, ...]]:
        """Real time: each robot's last command if younger than ``max_age_s``.

        Returns the fresh commands and the robots whose last command is too old.
        """
        now = self._clock()
        with self._cond:
            fresh: dict[str, Array] = {}
            old: list[str] = []
            for r, h in self._s.held.items():
                if now - h.received_s <= max_age_s:
                    fresh[r] = h.commands
                else:
                    old.append(r)
            return fresh, tuple(sorted(old))

    def held_armed(self) -> dict[str, tuple[str, ...]]:
        """Real time: the ports each robot's last motors message armed (however old)."""
        with self._cond:
            return {r: h.armed for r, h in self._s.held.items()}


# ---------------------------------------------------------------------------
# The server
# ---------------------------------------------------------------------------


@dataclass
class _Query:
    query: zenoh.Query
    request: wire.WorldRequest


def _rows(a: Array) -> tuple[tuple[float, ...], ...]:
    return tuple(map(tuple, a.tolist()))


class SimServer:
    """The world on the wire: declares everything on ``session`` and runs the clock.

    Parameters
    ----------
    world : the world to serve (the server owns it from now on: one thread only).
    session : an open Zenoh session (the caller closes it after :meth:`close`).
    keys : the fleet's key expressions.
    options : clock mode, timeouts, duration.
    stop : set it (then :meth:`wake`) to end :meth:`run` between two ticks.
    """

    def __init__(
        self,
        world: World,
        session: zenoh.Session,
        keys: wire.Keys,
        options: SimOptions,
        stop: threading.Event | None = None,
    ) -> None:
        self.world = world
        self.session = session
        self.keys = keys
        self.options = options
        self.stop = stop or threading.Event()
        self.drops = net.DropCounter(log)
        self.stale = net.DropCounter(logging.getLogger("cobot.sim.stale"))
        self.gate = CommandGate(options.realtime)
        self.mode = "realtime" if options.realtime else "lockstep"
        self.timed_out_ticks: dict[str, int] = {}
        self.events_published = 0
        self.step_timeouts = 0
        self._outage: set[str] = set()
        self._had_agent: set[str] = set()
        self._no_agent_at_start: set[str] = set()
        self._deferred: list[_Query] = []
        self._last_progress = time.monotonic()
        self._ticks_since_progress = 0
        self._links_seen: tuple[Link, ...] | None = None
        self._coupling_of: dict[str, wire.Coupling] = {}
        self._flow_tick: dict[str, int] = {}  # tick of each dock's last DockFlow
        # what each dock's last DockFlow said: (supplying, occupants, power on)
        self._flow_said: dict[str, tuple[bool, tuple[str, ...], bool]] = {}

        # Lockstep must not lose a message (a lost Sensors is a timeout); real time
        # must not be slowed by a slow observer of the ground truth.
        block = zenoh.CongestionControl.BLOCK
        truth_cc = zenoh.CongestionControl.DROP if options.realtime else block
        self._pub_clock = session.declare_publisher(keys.clock(), congestion_control=block)
        self._pub_events = session.declare_publisher(keys.events(), congestion_control=block)
        self._pub_truth = session.declare_publisher(keys.truth_frame(), congestion_control=truth_cc)
        self._pub_sensors: dict[str, zenoh.Publisher] = {}
        self._pub_flow: dict[str, zenoh.Publisher] = {}
        self._sync_robots()
        self._subs = [
            session.declare_subscriber(
                keys.motors_all(),
                net.guarded_keyed(
                    self._on_motors, wire.Motors, self.drops, keys, "motors", "robot_id"
                ),
            ),
            session.liveliness().declare_subscriber(keys.alive_all(), self._on_token, history=True),
            session.declare_subscriber(
                keys.dock_status_all(),
                net.guarded_keyed(
                    self._on_dock_status,
                    wire.DockStatus,
                    self.drops,
                    keys,
                    "dock_status",
                    "dock_id",
                ),
            ),
            session.liveliness().declare_subscriber(
                keys.dock_alive_all(), self._on_dock_token, history=True
            ),
        ]
        self._queryable = session.declare_queryable(keys.world(), self._on_query)
        # Presence, declared last: declarations reach the router in order, so whoever
        # sees this token can query sim/world at once (and sees a restart as DELETE, PUT).
        self._token = session.liveliness().declare_token(keys.world())

    def close(self) -> None:
        """Undeclare everything (Zenoh hangs at exit otherwise); answer queued queries."""
        for q in self._deferred + self.gate.pop_queries():
            self._reply_refused(q, "the simulator is stopping")
        self._deferred = []
        for d in [
            self._token,
            *self._subs,
            self._queryable,
            *self._pub_sensors.values(),
            *self._pub_flow.values(),
        ]:
            net.undeclare(d)
        for p in (self._pub_clock, self._pub_events, self._pub_truth):
            net.undeclare(p)
        self._subs, self._pub_sensors, self._pub_flow = [], {}, {}

    def wake(self) -> None:
        """Make a waiting :meth:`run` look at :attr:`stop` (safe from a signal handler)."""
        self.gate.wake(stop=self.stop.is_set())

    # ----------------------------------------------------------- callbacks

    def _on_motors(self, key: str, msg: wire.Motors) -> None:
        robot_id = msg.robot_id  # the key's: net.guarded_keyed
        refused = self.gate.offer_motors(
            robot_id, msg.tick, np.asarray(msg.commands), msg.armed_ports
        )
        if refused is not None:
            category, reason = refused
            (self.drops if category == "malformed" else self.stale).drop(key, reason)

    def _on_token(self, sample: zenoh.Sample) -> None:
        robot_id = net.token_id(sample, self.keys, "alive", self.drops)
        if robot_id is not None:
            self.gate.token(robot_id, sample.kind == zenoh.SampleKind.PUT)

    def _on_dock_status(self, key: str, msg: wire.DockStatus) -> None:
        dock_id = msg.dock_id  # the key's: net.guarded_keyed
        self.gate.dock_status(dock_id, msg.power_on)

    def _on_dock_token(self, sample: zenoh.Sample) -> None:
        dock_id = net.token_id(sample, self.keys, "dock_alive", self.drops)
        if dock_id is not None:
            self.gate.dock_token(dock_id, sample.kind == zenoh.SampleKind.PUT)

    def _on_query(self, query: zenoh.Query) -> None:
        key = "?"
        try:
            key = str(query.key_expr)
            request = net.decode_query(query, wire.WorldRequest)  # msgpack or JSON
        except Exception as exc:  # malformed: refused here, so the querier learns why
            reason = str(exc) if isinstance(exc, wire.WireError) else f"bad query: {exc!r}"
            self.drops.drop(key, reason)
            _reply_err(query, reason, self.keys.world())
            return
        # Answered later by the main loop, which holds the query object until then.
        if not self.gate.push_query(_Query(query, request)):
            self.drops.drop(key, "too many queued requests")
            _reply_err(query, "the simulator is busy: too many queued requests", self.keys.world())

    # ----------------------------------------------------------- world requests

    def _handle_queries(self, boundary: bool) -> None:
        """Answer queued requests: describes at once, changes only at a tick boundary."""
        for q in self.gate.pop_queries():
            if q.request.op == "describe" or boundary:
                self._answer(q)
            else:
                self._deferred.append(q)
        if boundary and self._deferred:
            deferred, self._deferred = self._deferred, []
            for q in deferred:
                self._answer(q)

    def _answer(self, q: _Query) -> None:
        try:
            reply = self._apply(q.request)
        except Exception as exc:  # a bug here must not take the world down
            log.exception("world request %s failed", q.request.op)
            reply = self._reply(False, f"internal error: {exc!r}")
        try:
            net.reply(q.query, self.keys.world(), reply)
        except Exception as exc:  # the querier may have gone
            log.debug("could not reply to %s: %r", q.request.op, exc)
        finally:
            _drop_query(q.query)

    def _reply_refused(self, q: _Query, reason: str) -> None:
        try:
            net.reply(q.query, self.keys.world(), self._reply(False, reason))
        except Exception:
            pass
        finally:
            _drop_query(q.query)

    def _reply(self, ok: bool, reason: str = "", **kw: Any) -> wire.WorldReply:
        module = self.world.config.module
        return wire.WorldReply(
            ok=ok,
            reason=reason[: wire.MAX_STR_LEN],
            tick=self.world.tick,
            time_s=self.world.time_s,
            module_min_m=module.min_m,
            module_max_m=module.max_m,
            control_period_s=self.world.config.control_period_s,
            sensor_noise_std=_noise_std(self.world.config.noise),
            **kw,
        )

    def _links(self) -> tuple[wire.CouplingLink, ...]:
        return tuple(_wire_link(x) for x in self.world.links())

    def _apply(self, req: wire.WorldRequest) -> wire.WorldReply:
        w = self.world
        if req.op == "describe":
            if req.body_id is not None and req.body_id not in w.body_ids:
                return self._reply(False, f"describe: unknown body {req.body_id!r}")
            ids = w.body_ids if req.body_id is None else (req.body_id,)
            return self._reply(
                True,
                self.stats_json(),
                body_id=req.body_id,
                bodies=self._infos(ids),
                links=self._links(),
            )
        body_id = req.body_id
        assert body_id is not None  # WorldRequest.validate: spawn_*, remove, uncouple need one
        if req.op == "uncouple":
            try:
                events = w.uncouple(body_id, req.other_id, req.separation_m_s, req.requester)
            except ValueError as exc:  # the world is unchanged
                return self._reply(False, f"uncouple: {exc}", body_id=body_id)
            self._publish_world_events(events)
            return self._reply(True, body_id=body_id, links=self._links())
        try:
            if req.op == "spawn_robot":
                assert req.vehicle is not None
                pose = (req.position_m, req.quat_wxyz, req.velocity_m_s, req.omega_rad_s)
                w.add_robot(body_id, req.vehicle, *pose)
            elif req.op == "spawn_payload":
                assert req.vehicle is not None
                # A payload is a sphere of the vehicle's mass and envelope radius; its
                # port the vehicle's "grip" if it has one, else on top.
                grips = [x for x in req.vehicle.ports if x.name == PAYLOAD_PORT]
                port = grips[0] if grips else None
                w.add_payload(
                    body_id,
                    req.vehicle.mass.mass_kg,
                    req.vehicle.radius_m,
                    req.position_m,
                    req.quat_wxyz,
                    req.velocity_m_s,
                    req.omega_rad_s,
                    port_position_m=None if port is None else port.position_m,
                    port_axis=(0.0, 0.0, 1.0) if port is None else port.axis,
                    mass_declared=req.mass_declared,
                )
            elif req.op == "spawn_dock":
                assert req.vehicle is not None
                pos, axis = _dock_port_of(req.vehicle, req.position_m, req.quat_wxyz)
                w.add_dock(
                    body_id,
                    pos,
                    axis,
                    half_width_m=req.vehicle.radius_m,
                    depth_m=req.vehicle.height_m,
                )
            else:  # remove
                w.remove(body_id)
        except ValueError as exc:  # the world is unchanged; its message names what is wrong
            return self._reply(False, f"{req.op}: {exc}", body_id=body_id)
        finally:
            # Even after a failure: the bookkeeping must follow whatever the world holds.
            self._sync_robots()
        if req.op == "remove":
            self._publish_event("removed", (body_id,))
            return self._reply(True, body_id=body_id)
        self._publish_event("spawned", (body_id,), {"kind": w.kind(body_id)})
        return self._reply(True, body_id=body_id, bodies=self._infos((body_id,)))

    def _infos(self, ids: tuple[str, ...]) -> tuple[wire.BodyInfo, ...]:
        """``BodyInfo`` of the bodies (crew members with their sphere; they move on
        their scenario path). A payload whose mass is not declared gets a geometry-only vehicle
        (its port and envelope, a placeholder mass of 1 kg): agents need its port,
        and ``mass_declared = false`` tells them the mass is not its own."""
        w = self.world
        if not ids:
            return ()
        kinds = {b.body_id: b for b in w.bodies()}
        batch = w.truth_batch(ids)
        p, q = batch.position_m.tolist(), batch.quat_wxyz.tolist()
        out = []
        for i, b in enumerate(ids):
            info = kinds[b]
            vehicle = w.body_vehicle(b)
            if info.kind == "payload" and not info.mass_declared and vehicle is not None:
                vehicle = _geometry_only(vehicle)
            st = w.stack(b)
            out.append(
                wire.BodyInfo(
                    body_id=b,
                    kind=info.kind,
                    position_m=tuple(p[i]),
                    quat_wxyz=tuple(q[i]),
                    vehicle=vehicle,
                    stack_id=None if st is None else st.stack_id,
                    battery_soc=w.battery_soc(b) if info.kind == "robot" else None,
                    mass_declared=info.mass_declared,
                    armed_ports=w.armed_ports(b),
                )
            )
        return tuple(out)

    def _sync_robots(self) -> None:
        """Match sensors and flow publishers, the gate and the bookkeeping to the world."""
        robots = self.world.robot_ids
        for r in robots:
            if r not in self._pub_sensors:
                self._pub_sensors[r] = self.session.declare_publisher(
                    self.keys.sensors(r), congestion_control=zenoh.CongestionControl.BLOCK
                )
        for r in set(self._pub_sensors) - set(robots):
            net.undeclare(self._pub_sensors.pop(r))
            self._outage.discard(r)
            self._had_agent.discard(r)
            self._no_agent_at_start.discard(r)
        docks = self.world.dock_ids
        for d in docks:
            if d not in self._pub_flow:
                self._pub_flow[d] = self.session.declare_publisher(
                    self.keys.dock_flow(d), congestion_control=zenoh.CongestionControl.BLOCK
                )
        for d in set(self._pub_flow) - set(docks):
            net.undeclare(self._pub_flow.pop(d))
            self._flow_tick.pop(d, None)
            self._flow_said.pop(d, None)
        self.gate.set_robots(
            {r: self.world.vehicle(r).n_rotors for r in robots},
            {r: [p.name for p in self.world.ports(r)] for r in robots},
        )

    def _apply_armed(self, armed: Mapping[str, tuple[str, ...]]) -> None:
        """The ports each robot's motors armed, from this tick on."""
        for r, ports in armed.items():
            try:
                self.world.set_armed(r, ports)
            except ValueError as exc:  # removed meanwhile; the gate checked the names
                self.drops.drop(self.keys.motors(r), str(exc))

    def _apply_dock_inputs(self) -> None:
        """Dock power from the stations' status; a dock's port is armed unless its
        station has been seen and its token is gone now."""
        inputs = self.gate.dock_inputs()
        for d in self.world.dock_ids:
            if d in inputs.power_on:
                self.world.set_dock_power(d, inputs.power_on[d])
            self.world.set_dock_armed(d, d not in inputs.seen or d in inputs.alive)

    # ----------------------------------------------------------- publishing

    def _publish_event(
        self, kind: str, bodies: tuple[str, ...], detail: dict[str, object] | None = None
    ) -> None:
        ev = wire.Event(
            kind=kind,
            tick=self.world.tick,
            time_s=self.world.time_s,
            bodies=bodies,
            detail=detail or {},
        )
        self._pub_events.put(wire.encode(ev))
        self.events_published += 1
        log.info("event %s %s %s", kind, ",".join(bodies), detail or "")

    def _publish_world_events(self, events: Iterable[WorldEvent]) -> None:
        for e in events:
            msg = wire.Event(
                kind=e.kind, tick=e.tick, time_s=e.time_s, bodies=e.bodies, detail=e.detail
            )
            self._pub_events.put(wire.encode(msg))
            self.events_published += 1
            log.info("event %s %s %s", e.kind, ",".join(e.bodies), e.detail)

    def _couplings(self) -> dict[str, wire.Coupling]:
        """Robot id -> its stack's ``Coupling`` (rebuilt only when the links change)."""
        links = self.world.links()
        if links != self._links_seen:
            self._links_seen = links
            out: dict[str, wire.Coupling] = {}
            for st in self.world.stacks():
                msg = wire.Coupling(
                    stack_id=st.stack_id,
                    members=st.members,
                    member_kinds=st.kinds,
                    member_position_m=_rows(st.position_m),
                    member_quat_wxyz=_rows(st.quat_wxyz),
                    links=tuple(_wire_link(x) for x in st.links),
                )
                for m, kind in zip(st.members, st.kinds, strict=True):
                    if kind == "robot":
                        out[m] = msg
            self._coupling_of = out
        return self._coupling_of

    def _publish_tick(self) -> None:
        """Sensors of every robot, the truth (every ``truth_every`` ticks), dock flows,
        the clock."""
        w = self.world
        tick, t = w.tick, w.time_s
        if w.robot_ids:
            b = w.sensors_batch()
            p, v = b.position_m.tolist(), b.velocity_m_s.tolist()
            q, om = b.quat_wxyz.tolist(), b.omega_rad_s.tolist()
            soc, charge = (x.tolist() for x in w.battery_batch(b.ids))
            coupling = self._couplings()
            sensed = w.obstacles_batch(b.ids)
            near = neighbour_rows(w.neighbours_batch())  # rows as b.ids: both all robots
            # Hot path: the world's values are valid by construction, so each Sensors
            # is encoded straight from its fields (the agents validate on decode).
            for i, r in enumerate(b.ids):
                data = wire.encode_trusted(
                    wire.Sensors,
                    {
                        "robot_id": r,
                        "tick": tick,
                        "time_s": t,
                        "position_m": p[i],
                        "velocity_m_s": v[i],
                        "quat_wxyz": q[i],
                        "omega_rad_s": om[i],
                        "battery_soc": soc[i],
                        "charge_power_w": charge[i] if charge[i] > 0.0 else None,
                        "coupling": coupling.get(r),
                        "obstacles": _wire_obstacles(sensed.get(r)),
                        "neighbours": near[i],
                    },
                )
                self._pub_sensors[r].put(data)
        if tick % self.options.truth_every == 0:
            self._publish_truth()
        if w.dock_ids:
            self._publish_flows()
        self._pub_clock.put(
            wire.encode(
                wire.Clock(tick=tick, time_s=t, mode=self.mode, dt_s=w.config.control_period_s)
            )
        )

    def _publish_flows(self) -> None:
        """``DockFlow`` of every dock that supplied power in the last period, of every
        dock whose supply stopped, occupants or switch changed (the tick it happens: a
        station must not report charging after the robot left), and of every dock at
        least once per second of sim time."""
        w = self.world
        every = max(1, round(DOCK_FLOW_EVERY_S / w.config.control_period_s))
        for d in w.dock_ids:
            st = w.dock(d)
            last = self._flow_tick.get(d)
            said = (st.supplied_w > 0.0, tuple(st.occupants), bool(st.power_on))
            if (
                st.supplied_w <= 0.0
                and last is not None
                and w.tick - last < every
                and self._flow_said.get(d) == said
            ):
                continue
            msg = wire.DockFlow(
                dock_id=d,
                tick=w.tick,
                time_s=w.time_s,
                power_on=st.power_on,
                occupants=st.occupants,
                supplied_w=st.supplied_w,
                loss_w=st.loss_w,
                shares=tuple(
                    wire.ChargeShare(
                        robot_id=x.robot_id,
                        depth=x.depth,
                        power_w=x.power_w,
                        battery_soc=x.battery_soc,
                    )
                    for x in st.shares
                ),
                energy_supplied_j=st.energy_supplied_j,
                energy_stored_j=st.energy_stored_j,
                energy_lost_j=st.energy_lost_j,
                consumed_w=st.consumed_w,
                energy_consumed_j=st.energy_consumed_j,
            )
            self._pub_flow[d].put(wire.encode(msg))
            self._flow_tick[d] = w.tick
            self._flow_said[d] = said

    def _publish_truth(self) -> None:
        tb = self.world.truth_batch()
        frame = wire.TruthFrame(
            tick=tb.tick,
            time_s=tb.time_s,
            body_ids=tb.ids,
            position_m=_rows(tb.position_m),
            quat_wxyz=_rows(tb.quat_wxyz),
            velocity_m_s=_rows(tb.velocity_m_s),
            omega_rad_s=_rows(tb.omega_rad_s),
        )
        self._pub_truth.put(wire.encode(frame))

    # ----------------------------------------------------------- bookkeeping

    def stats(self) -> dict[str, object]:
        """The server's counters: malformed messages dropped (total and per key),
        stale motors, ticks each robot flew with motors off while expected (it had
        or was meant to have an agent), lockstep waits that ran to the step
        timeout, events published."""
        return {
            "tick": self.world.tick,
            "dropped": self.drops.total,
            "dropped_by_key": self.drops.counts(),
            "stale_motors": self.stale.total,
            "timed_out_ticks": dict(self.timed_out_ticks),
            "step_timeouts": self.step_timeouts,
            "events": self.events_published,
        }

    def stats_json(self) -> str:
        """:meth:`stats` as JSON of at most :data:`cobot.wire.MAX_STR_LEN` characters
        (the per-key counts are cut to fit, largest first)."""
        s = self.stats()
        text = json.dumps(s, sort_keys=True)
        by_key = sorted(self.drops.counts().items(), key=lambda kv: -kv[1])
        while len(text) > wire.MAX_STR_LEN and by_key:
            by_key.pop()
            s["dropped_by_key"] = dict(by_key)
            text = json.dumps(s, sort_keys=True)
        if len(text) > wire.MAX_STR_LEN:
            s["timed_out_ticks"] = {}
            text = json.dumps(s, sort_keys=True)
        return text

    def _account(self, flown: Iterable[str], off: Mapping[str, str]) -> None:
        """After a tick: end outages of robots that flew, report new ones (once each).

        ``off``: robot -> reason, for robots that were expected and flew with motors off.
        """
        for r in flown:
            self._outage.discard(r)
        for r, reason in off.items():
            self.timed_out_ticks[r] = self.timed_out_ticks.get(r, 0) + 1
            if r not in self._outage:
                self._outage.add(r)
                detail: dict[str, object] = {"reason": reason}
                if self.options.realtime:
                    detail["command_timeout_ms"] = self.options.command_timeout_ms
                else:
                    detail["step_timeout_ms"] = self.options.step_timeout_ms
                self._publish_event("robot_timeout", (r,), detail)

    def _progress(self) -> None:
        self._ticks_since_progress += 1
        now = time.monotonic()
        if now - self._last_progress >= PROGRESS_INTERVAL_S:
            rate = self._ticks_since_progress / (now - self._last_progress)
            log.info(
                "tick %d (t = %.2f s), %.0f ticks/s, %s",
                self.world.tick,
                self.world.time_s,
                rate,
                self.stats_json(),
            )
            self._last_progress, self._ticks_since_progress = now, 0

    # ----------------------------------------------------------- the clock

    def _end_tick(self) -> int | None:
        d = self.options.duration_s
        if d is None:
            return None
        return max(1, math.ceil(d / self.world.config.control_period_s - 1e-9))

    def run(self) -> int:
        """Serve until the duration is reached (0), a stop (0) or the physics fails (1)."""
        for r in self.world.robot_ids:
            self._publish_event("spawned", (r,), {"kind": "robot"})
        for b in self.world.body_ids:
            if b not in self.world.robot_ids:
                self._publish_event("spawned", (b,), {"kind": self.world.kind(b)})
        if not self.options.realtime:
            self._wait_for_agents()
        end = self._end_tick()
        try:
            if self.options.realtime:
                self._run_realtime(end)
            else:
                self._run_lockstep(end)
        except RuntimeError as exc:  # the world's divergence report
            log.error("%s", exc)
            return 1
        if not self.stop.is_set():
            self._handle_queries(boundary=True)
            self._publish_tick()  # the final state, for observers
        return 0

    def _wait_for_agents(self) -> None:
        deadline = time.monotonic() + self.options.start_timeout_s
        while not self.stop.is_set():
            required = self.world.robot_ids
            if self.gate.wait_queries_or_start(required, deadline):
                return
            if self.gate.stopped or self.stop.is_set():
                return
            if time.monotonic() >= deadline:
                missing = sorted(set(self.world.robot_ids) - self.gate.alive())
                log.warning(
                    "start: no agent after %.1f s for %s; they fly with motors off",
                    self.options.start_timeout_s,
                    ", ".join(missing),
                )
                self._no_agent_at_start = set(missing)
                return
            self._handle_queries(boundary=True)

    def _run_lockstep(self, end: int | None) -> None:
        timeout_s = self.options.step_timeout_ms / 1000.0
        while not self.stop.is_set() and (end is None or self.world.tick < end):
            self._handle_queries(boundary=True)
            waited = self.gate.open_tick(self.world.tick)
            self._had_agent |= waited
            self._publish_tick()
            deadline = time.monotonic() + timeout_s
            while (result := self.gate.wait_tick(deadline)) is None:
                self._handle_queries(boundary=False)
            if self.stop.is_set():
                return
            if result.missed:  # the wait ran to its deadline
                self.step_timeouts += 1
            off = {r: "no_motors" for r in result.missed}
            off.update({r: "agent_gone" for r in result.gone})
            for r in self.world.robot_ids:
                if r not in result.commands and r not in off:
                    if r in self._no_agent_at_start:
                        off[r] = "no_agent"
                    elif r in self._had_agent and r not in waited:
                        off[r] = "agent_gone"
            self._account(result.commands, off)
            self._apply_armed(result.armed)
            self._apply_dock_inputs()  # just before the step: the next flow shows its effect
            self._publish_world_events(self.world.step(result.commands))
            self._progress()

    def _run_realtime(self, end: int | None) -> None:
        period = self.world.config.control_period_s
        max_age = self.options.command_timeout_ms / 1000.0
        next_t = time.monotonic()
        last_behind_log = -math.inf
        had_command: set[str] = set()
        while not self.stop.is_set() and (end is None or self.world.tick < end):
            self._handle_queries(boundary=True)
            self._publish_tick()
            next_t += period
            while not self.gate.wait_until(next_t):
                self._handle_queries(boundary=False)
            if self.stop.is_set():
                return
            commands, old = self.gate.held_commands(max_age)
            had_command |= commands.keys()
            had_command &= set(self.world.robot_ids)
            off = {r: "command_timeout" for r in old if r in had_command}
            self._account(commands, off)
            self._apply_armed(self.gate.held_armed())
            self._apply_dock_inputs()
            self._publish_world_events(self.world.step(commands))
            self._progress()
            now = time.monotonic()
            if now - next_t > period:  # behind: say so, start afresh from now
                if now - last_behind_log >= 1.0:
                    log.warning(
                        "real time: %.1f ms behind at tick %d",
                        1e3 * (now - next_t),
                        self.world.tick,
                    )
                    last_behind_log = now
                next_t = now


def _wire_link(x: Link) -> wire.CouplingLink:
    return wire.CouplingLink(body_a=x.body_a, port_a=x.port_a, body_b=x.body_b, port_b=x.port_b)


def _wire_obstacles(sensed: Sequence[SensedObstacle] | None) -> tuple[wire.Obstacle, ...] | None:
    """The sensed crew members as the wire's obstacles (None: nobody in range)."""
    if not sensed:
        return None
    return tuple(
        wire.Obstacle(
            body_id=o.body_id,
            position_m=tuple(o.position_m.tolist()),
            velocity_m_s=tuple(o.velocity_m_s.tolist()),
            radius_m=o.radius_m,
        )
        for o in sensed
    )


def neighbour_rows(batch: NeighbourBatch) -> list[list[dict[str, object]] | None]:
    """Each robot's sensed neighbours as the wire's ``Sensors.neighbours`` maps (rows
    of ``batch``; None: nobody in range). One map per robot and tick, shared by
    every robot that senses it. Hot path."""
    p, v, r = batch.position_m.tolist(), batch.velocity_m_s.tolist(), batch.radius_m.tolist()
    rows = [
        {"robot_id": rid, "position_m": p[j], "velocity_m_s": v[j], "radius_m": r[j]}
        for j, rid in enumerate(batch.ids)
    ]
    return [[rows[j] for j in near] if near else None for near in batch.near]


def wire_neighbours(batch: NeighbourBatch) -> list[tuple[wire.Neighbour, ...] | None]:
    """:func:`neighbour_rows` as :class:`cobot.wire.Neighbour` structs (what an agent
    decodes; for in-process runs)."""
    return [
        None if rows is None else tuple(wire.Neighbour(**row) for row in rows)  # type: ignore[arg-type]
        for rows in neighbour_rows(batch)
    ]


def _geometry_only(v: Vehicle) -> Vehicle:
    """A payload's vehicle without its mass: ports and envelope, a placeholder 1 kg."""
    return dataclasses.replace(
        v, name="undeclared", mass=MassProperties.solid_sphere(1.0, v.radius_m)
    )


def _dock_port_of(
    vehicle: Vehicle, position_m: Sequence[float], quat_wxyz: Sequence[float]
) -> tuple[Array, Array]:
    """A spawned dock's port in the world: the vehicle's port ``dock`` at the pose (none:
    the pose's origin and body +z)."""
    r = so3.quat_to_rot(quat_wxyz)
    ports = [x for x in vehicle.ports if x.name == DOCK_PORT]
    if ports:
        local, axis = np.asarray(ports[0].position_m, float), np.asarray(ports[0].axis, float)
    else:
        local, axis = np.zeros(3), np.array([0.0, 0.0, 1.0])
    a = r @ axis
    return np.asarray(position_m, float) + r @ local, a / np.linalg.norm(a)


def _drop_query(query: zenoh.Query) -> None:
    try:
        query.drop()
    except Exception:
        pass


def _reply_err(query: zenoh.Query, reason: str, key: str) -> None:
    try:
        net.reply_error(query, reason, key)
    finally:
        _drop_query(query)


# ---------------------------------------------------------------------------
# The command
# ---------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--world",
        required=True,
        metavar="FILE",
        help="scenario TOML (its world, robots and payloads) or a world file of one [world] table",
    )
    parser.add_argument(
        "--realtime",
        action="store_true",
        help="step on the wall clock (default: lockstep with the agents, faster than real time)",
    )
    parser.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="stop after this much simulated time (default: run until SIGINT/SIGTERM)",
    )
    parser.add_argument("--seed", type=int, metavar="N", help="noise seed (default: the file's)")
    parser.add_argument(
        "--step-timeout-ms",
        type=float,
        default=DEFAULT_STEP_TIMEOUT_MS,
        metavar="MS",
        help="lockstep: longest wait for a live robot's motors of a tick, then its motors "
        f"are off for that tick (default {DEFAULT_STEP_TIMEOUT_MS:g})",
    )
    parser.add_argument(
        "--start-timeout-s",
        type=float,
        default=DEFAULT_START_TIMEOUT_S,
        metavar="S",
        help="lockstep: longest wait before tick 0 for every robot's agent "
        f"(default {DEFAULT_START_TIMEOUT_S:g})",
    )
    parser.add_argument(
        "--truth-every",
        type=int,
        default=1,
        metavar="N",
        help="publish the ground truth every N ticks (default 1)",
    )
    parser.add_argument(
        "--command-timeout-ms",
        type=float,
        default=DEFAULT_COMMAND_TIMEOUT_MS,
        metavar="MS",
        help="real time: motors off when a robot's last command is older "
        f"(default {DEFAULT_COMMAND_TIMEOUT_MS:g})",
    )
    net.add_net_arguments(parser)


def options_from_args(args: argparse.Namespace) -> SimOptions:
    return SimOptions(
        realtime=bool(args.realtime),
        duration_s=args.duration,
        step_timeout_ms=args.step_timeout_ms,
        start_timeout_s=args.start_timeout_s,
        truth_every=args.truth_every,
        command_timeout_ms=args.command_timeout_ms,
    )


def _say(text: str) -> None:
    sys.stdout.write(f"cobot sim: {text}\n")
    sys.stdout.flush()


def run(args: argparse.Namespace) -> int:
    options = options_from_args(args)
    if args.seed is not None and not 0 <= args.seed < 2**64:
        raise UsageError(f"--seed: must be in 0..2^64-1, got {args.seed}")
    setup = load_world_file(args.world, args.seed)
    netcfg = net.net_config_from_args(args)
    keys = net.keys_from_args(args)
    try:
        world = build_world(setup)
    except ValueError as exc:
        raise UsageError(f"--world {args.world}: {exc}") from None

    def build(shell: Shell) -> Service:
        assert shell.session is not None
        server = SimServer(world, shell.session, keys, options, shell.stop)
        shell.stack.callback(server.close)
        shell.on_signal(server.wake)
        return Service(
            ready=f"world {setup.name!r}, {len(world.robot_ids)} robots, "
            f"{len(world.body_ids)} bodies, {server.mode}, key root {keys.root}, "
            f"{netcfg.describe()}",
            run=server.run,
            stopped=lambda: f" at tick {world.tick} (t = {world.time_s:.3f} s), "
            f"{server.stats_json()}",
        )

    return serve("cobot sim", build, netcfg)


def _noise_std(noise: SensorNoise) -> tuple[float, float, float, float]:
    """The sensor noise figures robots need for their estimators (describe replies)."""
    return (
        noise.position_std_m,
        noise.velocity_std_m_s,
        noise.attitude_std_deg,
        noise.omega_std_deg_s,
    )
