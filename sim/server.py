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
passed; a missing robot flies that tick with its motors off and is not waited
for again until it answers (any motors message, even a late one: one timeout per
outage, not one per tick, so a hung agent does not freeze the others; its motors
for the open tick still count when they arrive before the step). Only complete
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
import json
import logging
import math
import sys
import threading
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from numpy.typing import NDArray

from cobot import net, wire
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
from sim.api import WorldAPI
from sim.config import SensorNoise, WorldConfig
from sim.faults import RotorFault
from sim.gate import MAX_PENDING_QUERIES, CommandGate, DockInputs, TickResult
from sim.publish import DOCK_FLOW_EVERY_S, Publishers
from sim.queries import WorldQueries
from sim.world import World

HELP = "the simulator server: the shared MuJoCo world over Zenoh"

log = logging.getLogger("cobot.sim")

DEFAULT_STEP_TIMEOUT_MS = 250.0
DEFAULT_START_TIMEOUT_S = 30.0
DEFAULT_COMMAND_TIMEOUT_MS = 100.0
#: Wall seconds between two progress lines on stderr.
PROGRESS_INTERVAL_S = 10.0
__all__ = [
    "DOCK_FLOW_EVERY_S",
    "MAX_PENDING_QUERIES",
    "CommandGate",
    "DockInputs",
    "SimOptions",
    "SimServer",
    "TickResult",
    "WorldSetup",
    "build_world",
    "load_world_file",
    "world_config_of",
]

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
# The server
# ---------------------------------------------------------------------------


@dataclass
class _Query:
    query: zenoh.Query
    request: wire.WorldRequest


class SimServer:
    """The world on the wire: declares everything on ``session`` and runs the clock.

    Parameters
    ----------
    world : the world to serve (a :class:`sim.api.WorldAPI`; the server owns it from now
        on: one thread only).
    session : an open Zenoh session (the caller closes it after :meth:`close`).
    keys : the fleet's key expressions.
    options : clock mode, timeouts, duration.
    stop : set it (then :meth:`wake`) to end :meth:`run` between two ticks.
    """

    def __init__(
        self,
        world: WorldAPI,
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
        self.step_timeouts = 0
        self._outage: set[str] = set()
        # lockstep: robots that missed a deadline and have not answered since, not
        # waited for (one timeout per outage, not one per tick)
        self._stalled: set[str] = set()
        self._had_agent: set[str] = set()
        self._no_agent_at_start: set[str] = set()
        self._deferred: list[_Query] = []
        self._last_progress = time.monotonic()
        self._ticks_since_progress = 0
        self.pub = Publishers(session, keys, options.realtime, options.truth_every)
        self.queries = WorldQueries(
            world,
            _noise_std(world.config.noise),
            self.pub,
            self._sync_robots,
            self.stats_json,
            has_agent=lambda r: r in self.gate.alive(),
        )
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
        # The same describe for read-only roles: access control allows an observer this
        # key only, so it cannot spawn, remove or uncouple (see cobot.security).
        self._view = session.declare_queryable(
            keys.world_view(), lambda q: self._on_query(q, describe_only=True)
        )
        # Presence, declared last: declarations reach the router in order, so whoever
        # sees this token can query sim/world at once (and sees a restart as DELETE, PUT).
        self._token = session.liveliness().declare_token(keys.world())

    def close(self) -> None:
        """Undeclare everything (Zenoh hangs at exit otherwise); answer queued queries."""
        for q in self._deferred + self.gate.pop_queries():
            self._reply_refused(q, "the simulator is stopping")
        self._deferred = []
        for d in [self._token, *self._subs, self._queryable, self._view]:
            net.undeclare(d)
        self.pub.close()
        self._subs = []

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

    def _on_query(self, query: zenoh.Query, describe_only: bool = False) -> None:
        key = "?"
        try:
            key = str(query.key_expr)
            request = net.decode_query(query, wire.WorldRequest)  # msgpack or JSON
            if describe_only and request.op != "describe":
                raise wire.WireError(f"op: {key} answers describe only, not {request.op!r}")
        except Exception as exc:  # malformed: refused here, so the querier learns why
            reason = str(exc) if isinstance(exc, wire.WireError) else f"bad query: {exc!r}"
            self.drops.drop(key, reason)
            _reply_err(query, reason, key)
            return
        # Answered later by the main loop, which holds the query object until then.
        if not self.gate.push_query(_Query(query, request)):
            self.drops.drop(key, "too many queued requests")
            _reply_err(query, "the simulator is busy: too many queued requests", key)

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
            reply = self.queries.apply(q.request)
        except Exception as exc:  # a bug here must not take the world down
            log.exception("world request %s failed", q.request.op)
            reply = self.queries.reply(False, f"internal error: {exc!r}")
        try:
            net.reply(q.query, q.query.key_expr, reply)
        except Exception as exc:  # the querier may have gone
            log.debug("could not reply to %s: %r", q.request.op, exc)
        finally:
            _drop_query(q.query)

    def _reply_refused(self, q: _Query, reason: str) -> None:
        try:
            net.reply(q.query, q.query.key_expr, self.queries.reply(False, reason))
        except Exception:
            pass
        finally:
            _drop_query(q.query)

    def _sync_robots(self) -> None:
        """Match sensors and flow publishers, the gate and the bookkeeping to the world."""
        robots = self.world.robot_ids
        for r in self.pub.sync(robots, self.world.dock_ids):
            self._outage.discard(r)
            self._stalled.discard(r)
            self._had_agent.discard(r)
            self._no_agent_at_start.discard(r)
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
            "events": self.pub.events_published,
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
                self.pub.event(self.world, "robot_timeout", (r,), detail)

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
            self.pub.event(self.world, "spawned", (r,), {"kind": "robot"})
        for b in self.world.body_ids:
            if b not in self.world.robot_ids:
                self.pub.event(self.world, "spawned", (b,), {"kind": self.world.kind(b)})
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
            self.pub.tick(self.world)  # the final state, for observers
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
            self._stalled -= self.gate.take_heard()  # it answers again: wait for it
            waited = self.gate.open_tick(self.world.tick, self._stalled)
            self._had_agent |= waited
            self.pub.tick(self.world)
            deadline = time.monotonic() + timeout_s
            while (result := self.gate.wait_tick(deadline)) is None:
                self._handle_queries(boundary=False)
            if self.stop.is_set():
                return
            if result.missed:  # the wait ran to its deadline
                self.step_timeouts += 1
            self._stalled |= set(result.missed)
            self._stalled -= result.commands.keys()
            off = {r: "no_motors" for r in result.missed}
            off.update({r: "agent_gone" for r in result.gone})
            for r in self.world.robot_ids:
                if r not in result.commands and r not in off:
                    if r in self._stalled:
                        off[r] = "no_motors"
                    elif r in self._no_agent_at_start:
                        off[r] = "no_agent"
                    elif r in self._had_agent and r not in waited:
                        off[r] = "agent_gone"
            self._account(result.commands, off)
            self._apply_armed(result.armed)
            self._apply_dock_inputs()  # just before the step: the next flow shows its effect
            self.pub.world_events(self.world.step(result.commands))
            self._progress()

    def _run_realtime(self, end: int | None) -> None:
        period = self.world.config.control_period_s
        max_age = self.options.command_timeout_ms / 1000.0
        next_t = time.monotonic()
        last_behind_log = -math.inf
        had_command: set[str] = set()
        while not self.stop.is_set() and (end is None or self.world.tick < end):
            self._handle_queries(boundary=True)
            self.pub.tick(self.world)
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
            # a hulk's ports stay as its recovery armed them until its agent is back
            alive, hulks = self.gate.alive(), self.queries.hulk_armed
            hulks -= alive
            held = self.gate.held_armed()
            self._apply_armed({r: a for r, a in held.items() if r not in hulks})
            self._apply_dock_inputs()
            self.pub.world_events(self.world.step(commands))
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
            stopped=lambda: (
                f" at tick {world.tick} (t = {world.time_s:.3f} s), {server.stats_json()}"
            ),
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
