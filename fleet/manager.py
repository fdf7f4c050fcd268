"""``cobot fleet --world SCENARIO --db FILE``: the fleet manager.

What crew and operators talk to (issue 6). Over Zenoh (keys in
:class:`cobot.wire.Keys`):

=================================  ==================================================
``fleet/tasks/submit``             :class:`~cobot.wire.FleetSubmit` -> ``FleetReply``
                                   (the task id; or ``errors``, one per bad field)
``fleet/tasks``                    :class:`~cobot.wire.FleetQuery` -> ``FleetList``
                                   (filters: states, robot, kind; newest ``limit``)
``fleet/tasks/<id>``               ``FleetQuery`` -> ``FleetReply`` (state, history)
``fleet/tasks/<id>/cancel``        ``FleetQuery`` -> ``FleetReply``
``fleet/robots``                   ``FleetQuery`` -> ``FleetRobots`` (the roster)
``fleet/events``                   :class:`~cobot.wire.FleetEvent` per state change
``fleet/alive``                    liveliness token, declared last
=================================  ==================================================

One queryable on ``fleet/**`` serves them all (a wildcard queryable on
``fleet/tasks/*`` would also match ``submit``).

**Nothing lost.** Every submission and state change is committed to the
:class:`fleet.ledger.Ledger` (SQLite, WAL) before it is acknowledged or
published. Execution progress (which primitive, which goal number) is
committed with it, so a manager killed with SIGKILL and restarted restores
every task and reconciles the in-flight ones with the robots' ``Status``
(after ``--reconcile-grace-s``): a robot that still flies the task (its
``Status.task_id``) carries on from the stored step; one that is present but on
something else gets the current step again; one that is gone has the task put
back in the queue.

**Dispatch** (one dispatcher thread; Zenoh callbacks only validate, store and
wake it). For each queued task by priority then age: the candidates (present,
a fresh status, not busy, not docked or charging, battery above
``--charge-below``; a task may name its robot) get ``TaskRequest(op="bid",
task=TaskSpec)`` on ``robot/<id>/task`` at once, with the route planned for
each (:func:`fleet.plan.route_for`); the lowest cost wins, ties by robot id,
and gets ``op="assign"``; a refusal passes the task to the next bidder. The
winner then flies the task's primitives (:func:`fleet.plan.steps_for`) one by
one, each followed through the robot's ``Status`` (``goal_seq``,
``goal_state``, ``task_id``, time) and ``sim/events`` (``coupled``,
``battery_empty``).

**Heavy transport.** A payload whose carrier (:func:`fleet.plan.carry_check`,
the scenario's ``[fleet] min_acceleration_m_s2``) needs two robots is auctioned
to pairs: every two free candidates (the lower id leads: the agents elect it to
fly a stack) bid on their parts of the joint work
(:func:`fleet.plan.pair_routes`), the pair with the earliest finish wins, and
both robots fly the task (:func:`fleet.plan.heavy_steps`) and show it in the
roster; either vanishing puts it back. Before a transport is auctioned the
payload is freed from where things are (:func:`fleet.plan.links_to_free`: a
robot that vanished holding it, a helper left on a vanished leader), by
``WorldRequest(op="uncouple")`` to the simulator; the assignment's history says so.

**Energy.** A present, idle robot under ``--charge-below`` gets the fleet's own
dock task (``source = battery``: the nearest free station, reserved through
``dock/<id>/reserve``, charge to ``--charge-to``, undock, release); it is not
bid on meanwhile.

**Presence.** A robot whose liveliness token goes (or whose battery empties)
has its task put back (queued, the history says why) and re-auctioned; it is
told to cancel the task if it comes back.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import sys
import threading
import time
import tomllib
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import FrameType
from typing import Any

import zenoh

from cobot import net, wire
from cobot.errors import UsageError, check_number_flag
from cobot.scenario import ScenarioError, load_scenario
from fleet import plan
from fleet.ledger import Ledger, LedgerError, RequestIdConflict
from fleet.plan import BodyState, DockState, Picture, Step
from fleet.tasks import IN_FLIGHT, NEAREST, TERMINAL, TaskError, WorldFacts, validate

HELP = "the fleet manager: task queries, auction, execution, battery care, SQLite ledger"
log = logging.getLogger("cobot.fleet")

#: Modes in which a robot takes no new work (besides undock tasks naming it).
_BUSY_MODES = frozenset(("docked", "charging", "off", "no_sensors", "docking", "undocking"))
#: How often the dispatcher looks at everything even when nothing woke it.
_POLL_S = 0.1
_MIN_TICK_S = 0.02
#: A body's velocity is measured over describes at least this far apart (sim s), and
#: unknown (zero) after a gap longer than the max (a mean over it says little of now).
MOTION_MIN_DT_S = 0.2
MOTION_MAX_DT_S = 2.0


@dataclass(frozen=True)
class FleetOptions:
    """How the manager dispatches (the command-line flags).

    Parameters
    ----------
    charge_below_soc : a robot under this state of charge is sent to charge and not bid on.
    charge_to_soc : a charging robot stays docked until this state of charge.
    bid_timeout_s : longest wait for the bids of one auction (they run in parallel), s.
    request_timeout_s : longest wait for a robot's or a dock's answer to a primitive, s.
    status_stale_s : a robot whose last status is older is not bid on (wall s).
    reconcile_grace_s : after a start, time given to robots' tokens and statuses
        before in-flight tasks are judged (wall s).
    auction_retry_s : a task nobody took is auctioned again after this long (wall s).
    describe_every_s : the world is described at most this often (wall s).
    reservation_s : dock reservations last this long (sim s; renewed at half).
    step_timeout_s : a primitive that takes longer (robot sim time) fails the task.
    queueing : bid on busy robots too (their bid counts their queue).
    track_every_s, track_moved_m : a telepresence re-aim is checked this often (robot
        sim s) and sent when its aim, predicted at the robot's arrival, moved this far (m).
    """

    charge_below_soc: float = 0.3
    charge_to_soc: float = 0.9
    bid_timeout_s: float = 1.0
    request_timeout_s: float = 2.0
    status_stale_s: float = 5.0
    reconcile_grace_s: float = 3.0
    auction_retry_s: float = 1.0
    describe_every_s: float = 1.0
    reservation_s: float = 600.0
    step_timeout_s: float = 900.0
    track_every_s: float = 0.5
    track_moved_m: float = 0.1
    queueing: bool = False

    def __post_init__(self) -> None:
        for name in ("charge_below_soc", "charge_to_soc"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise UsageError(f"--{name.replace('_', '-')[:-4]}: {v!r} is not in [0, 1]")
        if self.charge_to_soc <= self.charge_below_soc:
            raise UsageError(
                f"--charge-to {self.charge_to_soc} must be above --charge-below "
                f"{self.charge_below_soc}"
            )
        for name in (
            "bid_timeout_s",
            "request_timeout_s",
            "status_stale_s",
            "auction_retry_s",
            "describe_every_s",
            "reservation_s",
            "step_timeout_s",
            "track_every_s",
            "track_moved_m",
        ):
            check_number_flag(getattr(self, name), "--" + name.replace("_", "-"), False)
        check_number_flag(self.reconcile_grace_s, "--reconcile-grace-s", True)


# ---------------------------------------------------------------------------
# What the manager knows of the world at start (the scenario)
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class ScenarioWorld:
    """What the manager takes from the scenario file: the picture, the facts for
    validation, and the crew (whose paths give their positions at any sim time:
    the simulator moves them along the same paths and does not describe them)."""

    picture: Picture
    facts: WorldFacts
    crew: dict[str, Any] = field(default_factory=dict)  # id -> cobot.scenario.CrewSpec
    rule: plan.TransportRule = field(default_factory=plan.TransportRule)


def picture_from_scenario(path: str | Path) -> ScenarioWorld:
    """The module, robots, payloads, docks and crew of a scenario file, and its
    ``[fleet]`` table (:class:`fleet.plan.TransportRule`).

    Raises
    ------
    UsageError
        Naming the file and the field when it is not a valid scenario.
    """
    try:
        scn = load_scenario(path)
    except ScenarioError as exc:
        raise UsageError(f"--world: {exc}") from None
    try:
        with open(path, "rb") as f:
            rule = plan.TransportRule.from_table(tomllib.load(f).get("fleet"))
    except ValueError as exc:  # tomllib.TOMLDecodeError is one too
        raise UsageError(f"--world: {path}: {exc}") from None
    bodies: dict[str, BodyState] = {}
    margin = 0.0
    for r in scn.robots:
        v = r.vehicle
        bodies[r.id] = BodyState(
            r.id,
            "robot",
            r.position_m,
            r.quat_wxyz,
            v.radius_m,
            v.height_m,
            v.mass.mass_kg,
            v.ports,
            v.screen_axis,
            vehicle=v,
        )
        margin = max(margin, plan.robot_margin_m(bodies[r.id]))
    for p in scn.payloads:
        port = getattr(p, "port", None)
        bodies[p.id] = BodyState(
            p.id,
            "payload",
            p.position_m,
            radius_m=p.radius_m,
            height_m=2 * p.radius_m,
            mass_kg=p.mass_kg if getattr(p, "mass_declared", True) else None,
            ports=() if port is None else (port,),
        )
    docks = {
        d.id: DockState(d.id, d.port_position_m, d.port_axis) for d in getattr(scn, "docks", ())
    }
    crew = {c.id: c for c in getattr(scn, "crew", ())}
    module = scn.world.module
    picture = Picture(module, bodies, docks)
    facts = WorldFacts(
        module=module,
        robots=frozenset(r.id for r in scn.robots),
        payloads=frozenset(p.id for p in scn.payloads),
        docks=frozenset(docks),
        others=frozenset(crew),
        margin_m=margin or plan.robot_margin_m(BodyState("x", "robot", (0.0, 0.0, 0.0))),
    )
    return ScenarioWorld(picture, facts, crew, rule)


def body_from_info(b: wire.BodyInfo) -> BodyState:
    """A :class:`fleet.plan.BodyState` from a describe reply's body."""
    v = b.vehicle
    kind = b.kind if b.kind in ("robot", "payload", "dock") else "other"
    if v is None:
        return BodyState(b.body_id, kind, b.position_m, b.quat_wxyz)  # type: ignore[arg-type]
    mass = v.mass.mass_kg if (kind != "payload" or b.mass_declared) else None
    return BodyState(
        b.body_id,
        kind,
        b.position_m,  # type: ignore[arg-type]
        b.quat_wxyz,  # type: ignore[arg-type]
        v.radius_m,
        v.height_m,
        mass,
        v.ports,
        v.screen_axis,
        vehicle=v,
    )


# ---------------------------------------------------------------------------
# The roster
# ---------------------------------------------------------------------------


@dataclass
class RobotInfo:
    """What the fleet knows of one robot (updated by Zenoh callbacks)."""

    robot_id: str
    present: bool = False
    status: wire.Status | None = None
    status_wall_s: float | None = None


class Roster:
    """Thread-safe robots table: presence from liveliness, the last :class:`Status`."""

    def __init__(self, known: tuple[str, ...] = ()) -> None:
        self._lock = threading.Lock()
        self._robots: dict[str, RobotInfo] = {r: RobotInfo(r) for r in known}

    def set_present(self, robot_id: str, present: bool) -> bool:
        """Record presence; True if it changed."""
        with self._lock:
            info = self._robots.setdefault(robot_id, RobotInfo(robot_id))
            changed = info.present != present
            info.present = present
            return changed

    def set_status(self, robot_id: str, status: wire.Status, wall_s: float) -> None:
        with self._lock:
            info = self._robots.setdefault(robot_id, RobotInfo(robot_id))
            info.status, info.status_wall_s = status, wall_s

    def get(self, robot_id: str) -> RobotInfo:
        with self._lock:
            info = self._robots.get(robot_id)
            return replace(info) if info is not None else RobotInfo(robot_id)

    def ids(self) -> tuple[str, ...]:
        with self._lock:
            return tuple(sorted(self._robots))


# ---------------------------------------------------------------------------
# Execution of one task
# ---------------------------------------------------------------------------


@dataclass
class Execution:
    """Where a task's execution is: the primitives, the current one and its phase.

    Persisted (as JSON, in the ledger) at every change, so that a restarted
    manager resumes it. ``phase``: ``send`` (the primitive is to be sent),
    ``wait`` (for goal ``goal_seq`` to be reached), ``approach``/``track``
    (telepresence), ``time`` (a hold's duration), ``soc`` (charging).
    """

    steps: list[Step]
    index: int = 0
    phase: str = "send"
    goal_seq: int | None = None
    t0_s: float | None = None  # sim time the current phase started (robot's clock)
    dock_id: str | None = None  # the station this task reserved
    reserved_at_s: float | None = None
    last_target_m: tuple[float, float, float] | None = None
    started: bool = False  # a primitive was accepted (the task is active)
    helper: str | None = None  # a two-robot transport's second robot (the task's is the leader)
    seqs: dict[str, int] = field(default_factory=dict)  # robot -> newest goal number of ours
    # not persisted
    next_try_wall_s: float = 0.0
    last_track_s: float | None = None  # sim time of the last re-aim check (robot's clock)
    resumed: bool = False

    @property
    def step(self) -> Step | None:
        return self.steps[self.index] if self.index < len(self.steps) else None

    def label(self) -> str:
        s = self.step
        if s is None:
            return ""
        who = f" ({s.robot_id})" if self.helper is not None and s.robot_id else ""
        return f"{s.op} {self.index + 1}/{len(self.steps)}{who}"

    def to_json(self) -> dict[str, Any]:
        return {
            "steps": [s.to_json() for s in self.steps],
            "index": self.index,
            "phase": self.phase,
            "goal_seq": self.goal_seq,
            "t0_s": self.t0_s,
            "dock_id": self.dock_id,
            "reserved_at_s": self.reserved_at_s,
            "last_target_m": None if self.last_target_m is None else list(self.last_target_m),
            "started": self.started,
            "helper": self.helper,
            "seqs": dict(self.seqs),
        }

    @staticmethod
    def from_json(d: dict[str, Any]) -> Execution:
        t = d.get("last_target_m")
        return Execution(
            steps=[Step.from_json(s) for s in d.get("steps", [])],
            index=int(d.get("index", 0)),
            phase=str(d.get("phase", "send")),
            goal_seq=d.get("goal_seq"),
            t0_s=d.get("t0_s"),
            dock_id=d.get("dock_id"),
            reserved_at_s=d.get("reserved_at_s"),
            last_target_m=None if t is None else tuple(t),  # type: ignore[arg-type]
            started=bool(d.get("started", False)),
            helper=d.get("helper"),
            seqs={str(k): int(v) for k, v in dict(d.get("seqs") or {}).items()},
        )


class StepFailed(Exception):
    """The current primitive failed: the task fails with this reason."""


class PutBack(Exception):
    """The task cannot go on with this robot: back to the queue with this reason."""


# ---------------------------------------------------------------------------
# The manager
# ---------------------------------------------------------------------------


def _error_reason(err: Any) -> str:
    raw = err.payload.to_bytes()
    try:
        return wire.decode(wire.ErrorReply, raw).reason
    except wire.WireError:
        return raw.decode("utf-8", "replace")[:200] or "error reply"


class FleetManager:
    """The fleet manager on ``session``: declares its queryable, subscriptions and
    token, and runs the dispatcher in :meth:`run` until ``stop`` is set.

    Parameters
    ----------
    session : an open Zenoh session (the caller closes it after :meth:`close`).
    keys : the fleet's key expressions.
    ledger : the task ledger (restored; the manager reconciles its open tasks).
    world : the world as the scenario describes it (updated from the simulator's
        describe replies and the dock stations' status; crew positions from their
        paths at the robots' sim time).
    options : see :class:`FleetOptions`.
    clock : wall clock (Unix s) for timestamps.
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: wire.Keys,
        ledger: Ledger,
        world: ScenarioWorld,
        options: FleetOptions | None = None,
        stop: threading.Event | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.session = session
        self.keys = keys
        self.ledger = ledger
        self.options = options or FleetOptions()
        self.stop = stop or threading.Event()
        self.clock = clock
        self.drops = net.DropCounter(log)
        self.roster = Roster(tuple(sorted(world.facts.robots)))
        self._mu = threading.RLock()  # task state changes, the picture, the executions
        self._wake = threading.Event()
        self._picture = world.picture
        self._facts = world.facts
        self._crew = dict(world.crew)
        self._motion: dict[str, plan.Motion] = {}  # body -> its motion over the describes
        self._rule = world.rule
        self._sim_time_s: float | None = None
        self._exec: dict[str, Execution] = {}
        # (task, robot to tell to cancel it, dock to release, its owner): done by the dispatcher
        self._cleanup: list[tuple[str, str | None, str | None, str | None]] = []
        self._orphans: dict[str, set[str]] = {}  # robot that vanished -> tasks it had
        self._dock_tokens: dict[str, bool] = {}
        self._notes: dict[str, str] = {}  # task -> why it is still queued
        self._next_auction: dict[str, float] = {}
        self._coupled: set[frozenset[str]] = set()
        self._uncoupled: set[frozenset[str]] = set()  # pairs seen to uncouple
        self._battery_care_due = 0.0
        self._battery_empty: set[str] = set()
        self._charge_backoff: dict[str, float] = {}
        self._describe_due = 0.0  # next periodic describe (monotonic s)
        self._describe_next = 0.0  # no describe before this, even when dirty
        self._describe_dirty = True
        self._no_sim_until = 0.0
        self._sim_seen = False  # a simulator spoke (events, clock): describes must answer
        self._freed_at: dict[str, float] = {}  # robot -> when the fleet uncoupled it (wall)
        self._started_wall = time.monotonic()
        self.counters: dict[str, int] = {
            "submitted": 0,
            "duplicates": 0,
            "rejected": 0,
            "events": 0,
            "auctions": 0,
            "bids": 0,
            "assigned": 0,
            "requeued": 0,
            "done": 0,
            "failed": 0,
            "cancelled": 0,
            "charge_tasks": 0,
            "resumed": 0,
            "pairs": 0,
            "uncoupled": 0,
            "dock_already": 0,
        }
        for t in ledger.list(IN_FLIGHT)[0]:
            ex = Execution.from_json(ledger.progress(t.task_id))
            ex.resumed = True
            self._exec[t.task_id] = ex

        g = net.guarded
        self._pub_events = session.declare_publisher(
            keys.fleet_events(), congestion_control=zenoh.CongestionControl.BLOCK
        )
        self._subs = [
            session.liveliness().declare_subscriber(keys.alive_all(), self._on_token, history=True),
            session.liveliness().declare_subscriber(
                keys.dock_alive_all(), self._on_dock_token, history=True
            ),
            session.declare_subscriber(
                keys.status_all(),
                net.guarded_keyed(
                    self._on_status, wire.Status, self.drops, keys, "status", "robot_id"
                ),
            ),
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
            session.declare_subscriber(keys.events(), g(self._on_event, wire.Event, self.drops)),
            session.declare_subscriber(keys.clock(), g(self._on_clock, wire.Clock, self.drops)),
        ]
        self._queryable = session.declare_queryable(
            keys.fleet_all(), net.guarded_queryable(self._on_query, wire.decode_any, self.drops)
        )
        # Last: whoever sees the token finds the queryable in place.
        self._token = session.liveliness().declare_token(keys.fleet_alive())

    # ------------------------------------------------------------------ lifecycle

    def run(self) -> int:
        """The dispatcher loop until :attr:`stop` is set. Returns 0."""
        last = 0.0
        while not self.stop.is_set():
            self._wake.wait(_POLL_S)
            self._wake.clear()
            gap = time.monotonic() - last
            if gap < _MIN_TICK_S:
                time.sleep(_MIN_TICK_S - gap)
            last = time.monotonic()
            try:
                self.tick()
            except Exception as exc:  # a bug must not stop dispatching; it is counted
                self.drops.drop("dispatcher", f"tick failed: {exc!r}", exc)
        return 0

    def wake(self) -> None:
        self._wake.set()

    def close(self) -> None:
        for d in [self._token, self._queryable, *self._subs, self._pub_events]:
            net.undeclare(d)
        self._subs = []

    def stats(self) -> dict[str, object]:
        return {
            **self.counters,
            "tasks": len(self.ledger),
            "open": len(self.ledger.open_tasks()),
            "dropped": self.drops.total,
            "dropped_by_key": self.drops.counts(),
        }

    # ------------------------------------------------------------------ callbacks

    def _on_token(self, sample: zenoh.Sample) -> None:
        rid = net.token_id(sample, self.keys, "alive", self.drops)
        if rid is not None and self.roster.set_present(rid, sample.kind == zenoh.SampleKind.PUT):
            self._next_auction.clear()  # a robot came or went: auction the queue again
            self.wake()

    def _on_dock_token(self, sample: zenoh.Sample) -> None:
        did = net.token_id(sample, self.keys, "dock_alive", self.drops)
        if did is None:
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._mu:
            self._dock_tokens[did] = alive
            d = self._picture.docks.get(did)
            if d is None:
                d = DockState(did, (0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
                if alive:
                    self._describe_dirty = True  # learn its port from its status
            self._set_dock(replace(d, alive=alive))
        self.wake()

    def _set_dock(self, d: DockState) -> None:
        docks = dict(self._picture.docks)
        docks[d.dock_id] = d
        self._picture = replace(self._picture, docks=docks)
        if d.dock_id not in self._facts.docks:
            self._facts = replace(self._facts, docks=self._facts.docks | {d.dock_id})

    def _on_status(self, key: str, st: wire.Status) -> None:
        rid = st.robot_id  # the key's: net.guarded_keyed
        self.roster.set_status(rid, st, self.clock())
        if st.battery_soc is not None and st.battery_soc > 0.0 and rid in self._battery_empty:
            with self._mu:
                self._battery_empty.discard(rid)  # charged again
        self.wake()

    def _on_dock_status(self, key: str, st: wire.DockStatus) -> None:
        did = st.dock_id  # the key's: net.guarded_keyed
        with self._mu:
            self._set_dock(
                DockState(
                    did,
                    st.port_position_m,  # type: ignore[arg-type]
                    st.port_axis,  # type: ignore[arg-type]
                    alive=self._dock_tokens.get(did, True),
                    state=st.state,
                    reserved_by=st.reserved_by,
                )
            )
        self.wake()

    def _sim_spoke(self) -> None:
        # a simulator is there (it may have started after the manager's first describe)
        self._sim_seen = True
        self._no_sim_until = 0.0

    def _on_event(self, key: str, ev: wire.Event) -> None:
        self._sim_spoke()
        with self._mu:
            pair = frozenset(ev.bodies[:2])
            if ev.kind == "coupled" and len(pair) == 2:
                self._coupled.add(pair)
                self._uncoupled.discard(pair)
            elif ev.kind == "uncoupled" and len(pair) == 2:
                self._coupled.discard(pair)
                self._uncoupled.add(pair)
            elif ev.kind == "battery_empty":
                self._battery_empty.update(ev.bodies)
            elif ev.kind in ("charging_started", "battery_full"):
                self._battery_empty.difference_update(ev.bodies)
            if ev.kind in ("spawned", "removed", "coupled", "uncoupled"):
                self._describe_dirty = True
        self.wake()

    def _on_clock(self, key: str, c: wire.Clock) -> None:
        self._sim_time_s = c.time_s
        if not self._sim_seen:
            self._sim_spoke()

    # ------------------------------------------------------------------ queries

    def _on_query(self, key: str, msg: wire.Message) -> wire.Message:
        m = self.keys.parse(key)
        if m.topic == "fleet_submit":
            if not isinstance(msg, wire.FleetSubmit):
                return self._refuse(f"{key} takes a fleet_submit message, got {msg.TYPE}")
            return self.submit(msg)
        if not isinstance(msg, wire.FleetQuery):
            return self._refuse(f"{key} takes a fleet_query message, got {msg.TYPE}")
        if m.topic == "fleet_list":
            return self.list_tasks(msg)
        if m.topic == "fleet_task":
            return self.get_task(m.id or "")
        if m.topic == "fleet_cancel":
            return self.cancel(m.id or "", msg.reason or "cancelled by request")
        if m.topic == "fleet_robots":
            return self.robots()
        return self._refuse(f"{key}: nothing to query here")

    @staticmethod
    def _refuse(reason: str, errors: tuple[str, ...] = ()) -> wire.FleetReply:
        return wire.FleetReply(ok=False, reason=reason[: wire.MAX_STR_LEN], errors=errors)

    def submit(self, req: wire.FleetSubmit) -> wire.FleetReply:
        """Validate, store (committed), publish, then acknowledge a submission."""
        with self._mu:
            facts = self._facts
            if req.task.kind == "transport":  # which payloads nobody can carry (cached)
                facts = replace(facts, too_heavy=plan.too_heavy(self._picture, self._rule))
        try:
            body = validate(req.task, facts)
        except TaskError as exc:
            self.counters["rejected"] += 1
            return self._refuse("invalid task", tuple(e[: wire.MAX_STR_LEN] for e in exc.errors))
        try:
            task, created, ev = self.ledger.submit(
                body, self.clock(), req.request_id, sim_time_s=self._sim_time_s
            )
        except RequestIdConflict as exc:
            self.counters["rejected"] += 1
            return self._refuse(str(exc), (str(exc),))
        if created:
            self.counters["submitted"] += 1
            self._publish(ev)
            self.wake()
        else:
            self.counters["duplicates"] += 1
        return wire.FleetReply(ok=True, task_id=task.task_id, created=created, task=task)

    def _with_note(self, t: wire.FleetTask) -> wire.FleetTask:
        note = self._notes.get(t.task_id)
        return t if note is None or t.state != "queued" else replace(t, reason=note)

    def get_task(self, task_id: str) -> wire.FleetReply:
        t = self.ledger.get(task_id)
        if t is None:
            return self._refuse(f"unknown task {task_id!r}")
        return wire.FleetReply(ok=True, task_id=task_id, task=self._with_note(t))

    def list_tasks(self, q: wire.FleetQuery) -> wire.FleetList:
        tasks, total = self.ledger.list(q.states, q.robot_id, q.kind, q.limit)
        return wire.FleetList(
            tasks=tuple(replace(self._with_note(t), history=()) for t in tasks), total=total
        )

    def cancel(self, task_id: str, reason: str) -> wire.FleetReply:
        """Cancel a task (committed before the reply); the robot is told by the dispatcher."""
        with self._mu:
            t = self.ledger.get(task_id)
            if t is None:
                return self._refuse(f"unknown task {task_id!r}")
            if t.state in TERMINAL:
                return wire.FleetReply(
                    ok=False, reason=f"task {task_id} is {t.state} already", task_id=task_id, task=t
                )
            t0 = t
            t = self._change(task_id, "cancelled", reason=reason)
            ex = self._exec.pop(task_id, None)
            for i, robot in enumerate(_robots_of(t0, ex)):
                dock = None if ex is None or i else ex.dock_id
                self._cleanup.append((task_id, robot, dock, robot))
        self.wake()
        return wire.FleetReply(ok=True, task_id=task_id, task=t)

    def robots(self) -> wire.FleetRobots:
        entries = []
        for rid in self.roster.ids():
            info = self.roster.get(rid)
            st = info.status
            task = self._task_of(rid)
            why = self._unavailable(rid, None)
            entries.append(
                wire.RobotEntry(
                    robot_id=rid,
                    present=info.present,
                    mode=None if st is None else st.mode,
                    battery_soc=None if st is None else st.battery_soc,
                    goal_state=None if st is None else st.goal_state,
                    task_id=task,
                    charging=st is not None and st.mode == "charging",
                    status_age_s=None
                    if info.status_wall_s is None
                    else max(0.0, self.clock() - info.status_wall_s),
                    available=why is None,
                    why=why or "",
                )
            )
        return wire.FleetRobots(robots=tuple(entries), time_s=self.clock())

    # ------------------------------------------------------------------ state changes

    def _publish(self, ev: wire.FleetEvent | None) -> None:
        if ev is None:
            return
        try:
            self._pub_events.put(wire.encode(ev))
            self.counters["events"] += 1
        except Exception as exc:
            log.warning("fleet event not published: %r", exc)

    def _change(
        self,
        task_id: str,
        state: str,
        *,
        reason: str = "",
        progress: Execution | dict[str, Any] | None = None,
        **kw: Any,
    ) -> wire.FleetTask:
        """Commit a state change, then publish it (caller holds ``_mu``). ``progress``:
        the execution, or what a queued task keeps (its earlier robots)."""
        t, ev = self.ledger.transition(
            task_id,
            state,
            self.clock(),
            reason=reason,
            sim_time_s=self._sim_time_s,
            progress=progress.to_json() if isinstance(progress, Execution) else progress,
            step=progress.label() if isinstance(progress, Execution) else None,
            **kw,
        )
        if state in TERMINAL or state == "queued":
            self._next_auction.clear()  # a robot may be free now: auction the queue at once
        if state in ("done", "failed", "cancelled"):
            self.counters[state] += 1
        elif state == "queued":
            self.counters["requeued"] += 1
        self._notes.pop(task_id, None)
        self._publish(ev)
        log.info(
            "task %s %s%s%s",
            task_id,
            state,
            f" ({t.robot_id})" if t.robot_id else "",
            f": {reason}" if reason else "",
        )
        return t

    def _task_of(self, robot_id: str) -> str | None:
        """The in-flight task of a robot (the leader's or the helper's of a pair)."""
        with self._mu:
            items = list(self._exec.items())
        for tid, ex in items:
            if ex.helper == robot_id:
                return tid
            t = self.ledger.get(tid)
            if t is not None and t.robot_id == robot_id:
                return tid
        return None

    # ------------------------------------------------------------------ the dispatcher

    def tick(self) -> None:
        """One round: cleanups, the world, presence, executions, charging, auctions."""
        self._run_cleanups()
        self._refresh_world()
        grace = time.monotonic() - self._started_wall >= self.options.reconcile_grace_s
        for tid in list(self._exec):
            self._follow(tid, grace)
        if grace:
            self._battery_care()
            # a task put back just now: its robots hear "drop it" before it is re-auctioned
            # (they may win it again, under the same task id)
            self._run_cleanups()
            self._auctions()

    def _run_cleanups(self) -> None:
        with self._mu:
            todo, self._cleanup = self._cleanup, []
            for rid in list(self._orphans):
                if self.roster.get(rid).present:  # back: it must not fly what it had
                    todo += [(t, rid, None, None) for t in sorted(self._orphans.pop(rid))]
        for task_id, robot, dock, owner in todo:
            if robot is not None and self.roster.get(robot).present:
                rep = self._ask(robot, wire.TaskRequest(op="cancel", task_id=task_id))
                log.info(
                    "robot %s told to drop %s: %s",
                    robot,
                    task_id,
                    _reason(rep) if not (isinstance(rep, wire.TaskReply) and rep.ok) else "ok",
                )
            if dock is not None and owner is not None:
                self._dock_request(dock, "release", owner)

    # -- the world

    def _refresh_world(self, force: bool = False) -> bool:
        """Describe the world (every ``describe_every_s``, at most 5 a second when
        events mark it dirty, at once when ``force``d).

        Returns whether the picture is fresh from the simulator now.
        """
        now = time.monotonic()
        if force and now < self._no_sim_until:
            return False
        if not force and (
            now < self._describe_next or (now < self._describe_due and not self._describe_dirty)
        ):
            return False
        # at most 5 describes a second even when events keep coming
        self._describe_next = now + 0.2
        self._describe_due = now + self.options.describe_every_s
        self._describe_dirty = False
        try:
            reply = net.request(
                self.session,
                self.keys.world(),
                wire.WorldRequest(op="describe"),
                wire.WorldReply,
                timeout_s=1.0 if force else 0.5,
            )
        except (net.NoReplyError, net.RemoteError, wire.WireError):
            self._describe_due = now + 2.0
            if not self._sim_known():
                # no simulator yet: the scenario's picture stands, and no forced
                # describes meanwhile (each would wait for its timeout)
                self._no_sim_until = now + 2.0
            return False
        bodies = {b.body_id: body_from_info(b) for b in reply.bodies}
        with self._mu:
            if reply.time_s is not None:
                self._track_motion(reply.time_s, bodies)
            merged = dict(self._picture.bodies)
            merged.update(bodies)
            self._picture = replace(
                self._picture, bodies=merged, links=tuple(reply.links), links_known=True
            )
            f = self._facts
            kinds = {
                k: frozenset(i for i, b in bodies.items() if b.kind == k)
                for k in ("robot", "payload", "dock", "other")
            }
            self._facts = replace(
                f,
                robots=f.robots | kinds["robot"],
                payloads=f.payloads | kinds["payload"],
                docks=f.docks | kinds["dock"],
                others=f.others | kinds["other"],
            )
            for rid in kinds["robot"]:
                if rid not in self.roster.ids():
                    self.roster.set_present(rid, False)
        return True

    def _track_motion(self, time_s: float, bodies: dict[str, BodyState]) -> None:
        """Each described body's velocity from its successive poses (sim time)."""
        for bid, b in bodies.items():
            m = self._motion.get(bid)
            self._motion[bid] = (
                plan.Motion(time_s, b.position_m)
                if m is None
                else m.update(time_s, b.position_m, MOTION_MIN_DT_S, MOTION_MAX_DT_S)
            )

    def _sim_known(self) -> bool:
        """Whether a simulator is there: it described the world or spoke on the wire."""
        return self._sim_seen or self.picture().links_known

    def _world_now(self, what: str) -> Picture:
        """The picture described afresh for a decision that needs it (a carry goal from
        where the robot coupled, whether it is docked already).

        Raises
        ------
        _Retry
            When a simulator has described the world before but did not answer now: a
            stale pose or coupling graph would send the robot to the wrong place (a
            loaded machine can delay one describe).
        """
        if not self._refresh_world(force=True) and self._sim_known():
            raise _Retry(f"{what}: the simulator did not describe the world in time")
        return self.picture()

    def picture(self) -> Picture:
        with self._mu:
            return self._picture

    # -- availability

    def _unavailable(self, robot_id: str, task: wire.FleetTask | None) -> str | None:
        """Why ``robot_id`` cannot be bid on for ``task`` (None: it can)."""
        info = self.roster.get(robot_id)
        if not info.present:
            return "not present"
        st = info.status
        if st is None or info.status_wall_s is None:
            return "no status yet"
        age = self.clock() - info.status_wall_s
        if age > self.options.status_stale_s:
            return f"status {age:.1f} s old"
        kind = None if task is None else task.kind
        own = task is not None and task.body.robot_id == robot_id
        busy = self._task_of(robot_id)
        if busy is not None and not self.options.queueing:
            return f"busy with {busy}"
        if robot_id in self._orphans:
            return "back after vanishing: dropping its old tasks first"
        if st.health == "fault":
            return "health fault"
        if robot_id in self._battery_empty and kind != "dock":
            return "battery empty"
        if st.mode in _BUSY_MODES and not (own and kind in ("undock", "dock")):
            return f"mode {st.mode}"
        # a status from before the fleet uncoupled the robot is stale as to its stack
        freed = self._freed_at.get(robot_id, -math.inf) >= info.status_wall_s
        if st.stack_role == "member" and not freed:
            return f"stacked in {st.stack_id} (member)"
        if kind == "transport":
            # its ports must be free to grasp (or to stack): the coupling graph when
            # a simulator described it (fresh after the payload was freed), else Status
            pic = self.picture()
            held = pic.coupled_to(robot_id) if pic.links_known else ()
            if held or (not pic.links_known and st.stack_role != "none" and not freed):
                return f"coupled to {', '.join(held) or st.stack_id}"
        soc = st.battery_soc
        if kind != "dock" and soc is not None and soc < self.options.charge_below_soc:
            return f"battery low ({soc:.2f} < {self.options.charge_below_soc:.2f})"
        if kind != "dock" and self._open_charge_task(robot_id) is not None:
            return "waiting to charge"
        return None

    def _open_charge_task(self, robot_id: str) -> str | None:
        for t in self.ledger.list(("queued", "assigned", "active"), kind="dock")[0]:
            if t.body.robot_id == robot_id:
                return t.task_id
        return None

    # -- charging

    def _battery_care(self) -> None:
        if time.monotonic() < self._battery_care_due:
            return
        self._battery_care_due = time.monotonic() + 1.0
        pic = self.picture()
        if not any(d.alive for d in pic.docks.values()):
            return  # no station to charge at: low robots just take no work
        for rid in self.roster.ids():
            info = self.roster.get(rid)
            st = info.status
            if not info.present or st is None or st.battery_soc is None:
                continue
            if st.battery_soc >= self.options.charge_below_soc or st.mode in ("docked", "charging"):
                continue
            if self._task_of(rid) is not None or self._open_charge_task(rid) is not None:
                continue
            if time.monotonic() < self._charge_backoff.get(rid, 0.0):
                continue
            self._charge_backoff[rid] = time.monotonic() + 30.0
            body = wire.FleetTaskBody(
                kind="dock",
                dock_id=NEAREST,
                robot_id=rid,
                charge_to_soc=self.options.charge_to_soc,
            )
            with self._mu:
                t, _, ev = self.ledger.submit(
                    body, self.clock(), None, source="battery", sim_time_s=self._sim_time_s
                )
                self._publish(ev)
            self.counters["charge_tasks"] += 1
            log.info("robot %s at soc %.2f: charge task %s", rid, st.battery_soc, t.task_id)

    # -- auctions

    def _auctions(self) -> None:
        queued = self.ledger.list(("queued",))[0]
        order = sorted(queued, key=lambda t: (-t.body.priority, t.task_id))
        now = time.monotonic()
        for t in order:
            if self.stop.is_set():
                return
            if now < self._next_auction.get(t.task_id, 0.0):
                continue
            self._next_auction[t.task_id] = now + self.options.auction_retry_s
            self._auction(t)

    def _note(self, task_id: str, note: str) -> None:
        if self._notes.get(task_id) != note:
            log.info("task %s waits: %s", task_id, note)
        self._notes[task_id] = note[: wire.MAX_STR_LEN]

    def _auction(self, task: wire.FleetTask) -> None:
        self.counters["auctions"] += 1
        named = task.body.robot_id
        freed: list[str] = []
        if task.kind == "transport":
            got = self._free_payload(task)
            if got is None:
                return
            freed = got
            ids = self.roster.ids()  # a pair may be needed: the named robot and another
        else:
            ids = (named,) if named is not None else self.roster.ids()
        why: dict[str, str] = {}
        candidates = []
        for rid in ids:
            w = self._unavailable(rid, task)
            if w is None:
                candidates.append(rid)
            else:
                why[rid] = w
        if not candidates:
            self._note(task.task_id, "no robot available: " + _summary(why))
            return
        pic = self.picture()
        prefix = ""
        if freed:
            prefix = "re-planned from where things are: " + "; ".join(freed) + "; "
        if task.kind == "transport":
            pay = pic.bodies.get(task.body.payload_id or "")
            solo = []
            check = None
            for rid in candidates:
                c = (
                    plan.carry_check([plan.vehicle_of(pic.robot(rid))], pay, self._rule)
                    if pay is not None
                    else None
                )
                if c is None or c.robots == 1:
                    solo.append(rid)
                else:
                    check = c
            if named is not None:
                solo = [r for r in solo if r == named]
            if not solo and check is not None and pay is not None:
                self._auction_pair(task, candidates, why, pic, pay, check, prefix)
                return
            if not solo:
                self._note(task.task_id, "no robot available: " + _summary(why))
                return
            for rid in candidates:
                if rid not in solo and rid not in why:
                    why[rid] = "not named" if named is not None else "cannot carry it alone"
            candidates = solo
        docks: dict[str, str | None] = {}
        if task.kind == "dock":
            for rid in list(candidates):
                d = self._choose_dock(task.body, rid, pic)
                if d is None:
                    candidates.remove(rid)
                    why[rid] = "no free dock with a live station"
                docks[rid] = d
            if not candidates:
                self._note(task.task_id, _summary(why))
                return
        specs = {
            r: plan.route_for(task.body, task.task_id, pic, r, docks.get(r)) for r in candidates
        }
        replies = self._ask_all(
            {r: wire.TaskRequest(op="bid", task_id=task.task_id, task=s) for r, s in specs.items()},
            self.options.bid_timeout_s,
        )
        bids = []
        notes: dict[str, str] = {}  # what a bid said of itself (a stack's: its stack)
        for rid in candidates:
            rep = replies.get(rid)
            if isinstance(rep, wire.TaskReply) and rep.ok and rep.cost is not None:
                bids.append((rep.cost, rid))
                if rep.reason:
                    notes[rid] = rep.reason
            else:
                why[rid] = "declined: " + _reason(rep)
        self.counters["bids"] += len(bids)
        bids.sort()
        for cost, rid in bids:
            rep = self._ask(
                rid, wire.TaskRequest(op="assign", task_id=task.task_id, task=specs[rid])
            )
            if not (isinstance(rep, wire.TaskReply) and rep.ok):
                why[rid] = "assign refused: " + _reason(rep)
                continue
            others = ", ".join(f"{r} {c:.1f} s" for c, r in bids if r != rid)
            ex = Execution(plan.steps_for(task.body, docks.get(rid)))
            why.pop(rid, None)
            with self._mu:
                cur = self.ledger.get(task.task_id)
                if cur is None or cur.state != "queued":
                    # cancelled while we asked: the robot drops it
                    self._cleanup.append((task.task_id, rid, None, None))
                    return
                self._change(
                    task.task_id,
                    "assigned",
                    robot_id=rid,
                    reason=prefix
                    + f"bid {cost:.1f} s"
                    + (f" [{notes[rid]}]" if rid in notes else "")
                    + (f" (also {others})" if others else "")
                    + (f"; {_summary(why)}" if why else ""),
                    progress=ex,
                )
                self._exec[task.task_id] = ex
            self.counters["assigned"] += 1
            self._follow(task.task_id, True)
            return
        self._note(task.task_id, "no bid: " + _summary(why))

    def _free_payload(self, task: wire.FleetTask) -> list[str] | None:
        """Free a transport's payload from where things are before it is auctioned
        (:func:`fleet.plan.links_to_free`): ``WorldRequest(op="uncouple")`` per link.

        Returns what was done (kept in the task's progress, so that the assignment's
        history says it even after a restart), or None when the task must wait
        (noted).
        """
        tid = task.task_id
        pid = task.body.payload_id or ""
        prog = self.ledger.progress(tid)
        done = [str(x) for x in prog.get("freed", [])]
        fresh = self._refresh_world(force=True)
        pic = self.picture()
        if not fresh and self._sim_known():
            self._note(tid, "waiting for the simulator to describe the couplings")
            return None
        if not pic.links_known:
            return done  # no simulator described the couplings: nothing to free
        present = {r for r in self.roster.ids() if self.roster.get(r).present}
        dead = {
            b
            for b, st in pic.bodies.items()
            if st.kind == "robot" and (b not in present or b in self._battery_empty)
        }
        busy = {r: t for r in present if (t := self._task_of(r)) is not None and t != tid}
        links, wait = plan.links_to_free(pid, pic, dead, prog.get("previous_robots", ()), busy)
        if wait is not None:
            self._note(tid, wait)
            return None
        for ln in links:
            a, b = ln.body_a, ln.body_b
            if pid in (a, b):
                body, other = pid, (b if a == pid else a)
            else:
                body, other = (a, b) if a in dead else (b, a)
            req = wire.WorldRequest(
                op="uncouple",
                body_id=body,
                other_id=other,
                separation_m_s=plan.FREE_SEPARATION_M_S,
                requester="fleet",
            )
            try:
                rep = net.request(
                    self.session, self.keys.world(), req, wire.WorldReply, timeout_s=1.0
                )
            except (net.NoReplyError, net.RemoteError, wire.WireError) as exc:
                self._note(tid, f"{body} is coupled to {other}: uncouple: {exc}")
                return None
            if not rep.ok and "not coupled" not in rep.reason:
                self._note(tid, f"{body} is coupled to {other}: {rep.reason}")
                return None
            gone = [x for x in (body, other) if x in dead]
            what = f"{' and '.join(gone)} gone" if gone else f"{other} not flying it"
            done.append(f"uncoupled {body} from {other} ({what})")
            for x in (body, other):
                self._freed_at[x] = self.clock()
            self.counters["uncoupled"] += 1
            log.info("task %s: uncoupled %s from %s (%s)", tid, body, other, what)
        if links:
            with self._mu:
                cur = self.ledger.get(tid)
                if cur is not None and cur.state == "queued":
                    self.ledger.set_progress(tid, {**prog, "freed": done})
            self._refresh_world(force=True)
        return done

    def _auction_pair(
        self,
        task: wire.FleetTask,
        candidates: list[str],
        why: dict[str, str],
        pic: Picture,
        pay: BodyState,
        check: plan.CarryCheck,
        prefix: str,
    ) -> None:
        """Auction a transport to two robots (the lower id leads): every pair of
        candidates whose carrier reaches the rule bids (both robots, on their parts:
        :func:`fleet.plan.pair_routes`); the earliest finish (the later of the two
        bids) wins, ties by ids; both are assigned."""
        named = task.body.robot_id
        need = f"needs two: {check.why}"
        pv = plan.payload_vehicle(pay)
        lo = self._rule.min_acceleration_m_s2
        pairs: list[tuple[str, str]] = []
        specs: dict[tuple[str, str], tuple[wire.TaskSpec, wire.TaskSpec]] = {}
        ids = sorted(candidates)
        for i, a in enumerate(ids):
            for b in ids[i + 1 :]:
                if named is not None and named not in (a, b):
                    continue
                va, vb = plan.vehicle_of(pic.robot(a)), plan.vehicle_of(pic.robot(b))
                try:
                    acc = plan.carrier_acceleration_m_s2((va, vb), pv)
                    spec = plan.pair_routes(task.body, task.task_id, pic, a, b)
                except ValueError as exc:
                    why[f"{a}+{b}"] = str(exc)
                    continue
                if acc < lo:
                    why[f"{a}+{b}"] = f"stacked reach {acc:.3f} m/s^2 < {lo:g}"
                    continue
                pairs.append((a, b))
                specs[(a, b)] = spec
        if not pairs:
            self._note(task.task_id, f"{need}; no pair available: " + _summary(why))
            return
        reqs = []
        for a, b in pairs:
            sa, sb = specs[(a, b)]
            reqs += [
                (a, wire.TaskRequest(op="bid", task_id=task.task_id, task=sa)),
                (b, wire.TaskRequest(op="bid", task_id=task.task_id, task=sb)),
            ]
        replies = self._ask_many(reqs, self.options.bid_timeout_s)
        bids = []
        for k, (a, b) in enumerate(pairs):
            ra, rb = replies[2 * k], replies[2 * k + 1]
            ok = [isinstance(r, wire.TaskReply) and r.ok and r.cost is not None for r in (ra, rb)]
            if all(ok):
                ca, cb = ra.cost, rb.cost  # type: ignore[union-attr]
                bids.append((max(ca, cb), a, b, ca, cb))  # type: ignore[type-var]
            else:
                who = [(r, x) for r, x, good in ((a, ra, ok[0]), (b, rb, ok[1])) if not good]
                why[f"{a}+{b}"] = "; ".join(f"{r} declined: {_reason(x)}" for r, x in who)
        self.counters["bids"] += 2 * len(bids)
        bids.sort()
        refused: set[str] = set()
        for cost, a, b, ca, cb in bids:
            if a in refused or b in refused:
                continue
            sa, sb = specs[(a, b)]
            rep_a = self._ask(a, wire.TaskRequest(op="assign", task_id=task.task_id, task=sa))
            if not (isinstance(rep_a, wire.TaskReply) and rep_a.ok):
                why[a] = "assign refused: " + _reason(rep_a)
                refused.add(a)
                continue
            rep_b = self._ask(b, wire.TaskRequest(op="assign", task_id=task.task_id, task=sb))
            if not (isinstance(rep_b, wire.TaskReply) and rep_b.ok):
                why[b] = "assign refused: " + _reason(rep_b)
                refused.add(b)
                self._ask(a, wire.TaskRequest(op="cancel", task_id=task.task_id))  # a drops it
                continue
            others = ", ".join(f"{x}+{y} {c:.1f} s" for c, x, y, _, _ in bids if (x, y) != (a, b))
            for r in (a, b):
                why.pop(r, None)
            why.pop(f"{a}+{b}", None)
            ex = Execution(plan.heavy_steps(task.body, a, b), helper=b)
            reason = (
                prefix
                + f"pair {a} (leads) + {b}: bid {cost:.1f} s ({a} {ca:.1f} s, {b} {cb:.1f} s)"
                + (f" (also {others})" if others else "")
                + f"; {need}"
                + (f"; {_summary(why)}" if why else "")
            )
            with self._mu:
                cur = self.ledger.get(task.task_id)
                if cur is None or cur.state != "queued":
                    self._cleanup += [(task.task_id, a, None, None), (task.task_id, b, None, None)]
                    return
                self._change(task.task_id, "assigned", robot_id=a, reason=reason, progress=ex)
                self._exec[task.task_id] = ex
            self.counters["assigned"] += 1
            self.counters["pairs"] += 1
            self._follow(task.task_id, True)
            return
        self._note(task.task_id, f"{need}; no pair bid: " + _summary(why))

    def _choose_dock(self, body: wire.FleetTaskBody, robot_id: str, pic: Picture) -> str | None:
        if body.dock_id not in (None, NEAREST):
            d = pic.docks.get(body.dock_id or "")
            return body.dock_id if d is not None and plan.dock_usable(d, robot_id) else None
        d = plan.nearest_dock(pic, robot_id, pic.robot(robot_id).position_m)
        return None if d is None else d.dock_id

    # -- talking to robots and docks

    def _ask(self, robot_id: str, req: wire.TaskRequest) -> wire.TaskReply | Exception:
        return self._ask_all({robot_id: req}, self.options.request_timeout_s)[robot_id]

    def _ask_all(
        self, reqs: dict[str, wire.TaskRequest], timeout_s: float
    ) -> dict[str, wire.TaskReply | Exception]:
        """Send every request at once, then collect the first reply of each."""
        items = list(reqs.items())
        return dict(zip(reqs, self._ask_many(items, timeout_s), strict=True))

    def _ask_many(
        self, reqs: list[tuple[str, wire.TaskRequest]], timeout_s: float
    ) -> list[wire.TaskReply | Exception]:
        """Send every ``(robot, request)`` at once (a robot may get several), then
        collect the first reply of each, in order."""
        out: list[wire.TaskReply | Exception | None] = [None] * len(reqs)
        pending = []
        for i, (rid, req) in enumerate(reqs):
            try:
                pending.append(
                    (
                        i,
                        rid,
                        self.session.get(
                            self.keys.task(rid), payload=wire.encode(req), timeout=timeout_s
                        ),
                    )
                )
            except Exception as exc:
                out[i] = exc
        for i, rid, replies in pending:
            res: wire.TaskReply | Exception = net.NoReplyError(f"robot {rid}: no reply")
            for reply in replies:
                if reply.ok is not None:
                    try:
                        res = wire.decode(wire.TaskReply, reply.ok.payload.to_bytes())
                    except wire.WireError as exc:
                        res = exc
                    break
                reason = _error_reason(reply.err)
                if reason != "Timeout":
                    res = net.RemoteError(reason)
                    break
            out[i] = res
        return out  # type: ignore[return-value]

    def _dock_request(self, dock_id: str, op: str, owner: str) -> wire.DockReply | Exception:
        key = (
            self.keys.dock_reserve(dock_id) if op == "reserve" else self.keys.dock_release(dock_id)
        )
        req = wire.DockRequest(
            op=op, owner=owner, duration_s=self.options.reservation_s if op == "reserve" else None
        )
        try:
            return net.request(
                self.session, key, req, wire.DockReply, self.options.request_timeout_s
            )
        except (net.NoReplyError, net.RemoteError, wire.WireError) as exc:
            return exc

    # -- following a task

    def _follow(self, task_id: str, grace: bool) -> None:
        with self._mu:
            ex = self._exec.get(task_id)
            task = self.ledger.get(task_id)
        if ex is None or task is None:
            return
        if task.state not in IN_FLIGHT:
            self._exec.pop(task_id, None)
            return
        robots = _robots_of(task, ex)
        if ex.resumed:
            if not grace:
                return
            gone = [r for r in robots if not self.roster.get(r).present]
            if gone:
                self._put_back(
                    task_id,
                    f"after a restart: robot {', '.join(gone)} is not present",
                    gone=gone,
                )
                return
            ex.resumed = False
            self.counters["resumed"] += 1
            rid = _step_robot(task, ex)
            st = self.roster.get(rid).status
            step = ex.step
            if (
                st is not None
                and st.task_id == task_id
                and ex.phase == "send"
                and step is not None
                and step.op in ("goto", "carry", "track", "dock", "undock")
                and st.goal_seq > ex.seqs.get(rid, 0)
            ):
                # killed between sending the step and storing that: the robot flies a
                # newer goal of ours than any we stored, so it is this step's
                ex.phase = "approach" if step.op == "track" else "wait"
                ex.goal_seq = ex.seqs[rid] = st.goal_seq
                ex.t0_s = st.time_s
                self._save(task_id, ex)
                log.info(
                    "task %s resumed on %s at %s: its goal %d was sent, not stored",
                    task_id,
                    rid,
                    ex.label(),
                    st.goal_seq,
                )
            elif st is None or st.task_id != task_id:
                if ex.phase in ("wait", "approach", "track"):
                    ex.phase = "send"  # it is not flying ours (any more): send the step again
                log.info(
                    "task %s resumed on %s at %s (%s)",
                    task_id,
                    rid,
                    ex.label(),
                    "re-sent" if ex.phase == "send" else ex.phase,
                )
            else:
                log.info(
                    "task %s resumed on %s at %s, phase %s", task_id, rid, ex.label(), ex.phase
                )
        gone = [r for r in robots if not self.roster.get(r).present]
        if gone:
            reason = f"robot {', '.join(gone)} vanished (liveliness token gone)"
            self._put_back(task_id, reason + self._payload_note(task, gone), gone=gone)
            return
        empty = [r for r in robots if r in self._battery_empty]
        if empty and task.kind != "dock":
            reason = f"robot {', '.join(empty)} battery empty"
            self._put_back(task_id, reason + self._payload_note(task, empty))
            return
        if time.monotonic() < ex.next_try_wall_s:
            return
        try:
            for _ in range(len(ex.steps) + 1):  # several quick steps may pass in one round
                before = (ex.index, ex.phase)
                self._step(task, ex, self.roster.get(_step_robot(task, ex)).status)
                if ex.step is None:
                    with self._mu:
                        if self._still(task_id):
                            self._change(task_id, "done", reason="all steps done", progress=ex)
                            self._exec.pop(task_id, None)
                    return
                if (ex.index, ex.phase) == before:
                    return
                task = self.ledger.get(task_id) or task
        except StepFailed as exc:
            self._finish(task_id, "failed", str(exc))
        except PutBack as exc:
            self._put_back(task_id, str(exc))

    def _payload_note(self, task: wire.FleetTask, robots: list[str]) -> str:
        """For a transport whose payload is coupled to a robot it loses: say so."""
        pid = task.body.payload_id
        if task.kind != "transport" or pid is None:
            return ""
        pic = self.picture()
        with self._mu:
            coupled = self._coupled
            held = [
                r
                for r in robots
                if frozenset((r, pid)) in coupled or r in pic.component(pid) - {pid}
            ]
        if not held:
            return ""
        return (
            f"; {pid} is coupled to {', '.join(held)}: the next attempt frees it first"
            " and docks to it where it is"
        )

    def _still(self, task_id: str) -> bool:
        t = self.ledger.get(task_id)
        return t is not None and t.state in IN_FLIGHT and task_id in self._exec

    def _save(self, task_id: str, ex: Execution, activated: bool = False) -> None:
        """Commit the progress; the first accepted primitive makes the task active."""
        with self._mu:
            if not self._still(task_id):
                return
            t = self.ledger.get(task_id)
            if activated and t is not None and t.state == "assigned":
                self._change(task_id, "active", reason=f"{ex.label()} accepted", progress=ex)
            else:
                self.ledger.set_progress(task_id, ex.to_json(), ex.label())

    def _finish(self, task_id: str, state: str, reason: str) -> None:
        """End a task in flight as failed (or cancelled); the robot is told to drop it."""
        with self._mu:
            t = self.ledger.get(task_id)
            ex = self._exec.pop(task_id, None)
            if t is None or t.state not in IN_FLIGHT:
                return
            self._change(task_id, state, reason=reason)
            for i, rid in enumerate(_robots_of(t, ex)):
                dock = None if ex is None or i else ex.dock_id
                self._cleanup.append((task_id, rid, dock, rid))

    def _put_back(self, task_id: str, reason: str, gone: Iterable[str] = ()) -> None:
        """Back to the queue (re-auctioned). Robots that are ``gone`` are told to drop
        the task when they come back, the others now; its dock reservation is
        released. A transport keeps its robots (``previous_robots``) for the next
        attempt's look at what they left coupled."""
        gone = set(gone)
        with self._mu:
            t = self.ledger.get(task_id)
            ex = self._exec.pop(task_id, None)
            if t is None or t.state not in IN_FLIGHT:
                return
            robots = _robots_of(t, ex)
            keep = {"previous_robots": robots} if t.kind == "transport" else None
            self._change(task_id, "queued", reason=reason, progress=keep)
            self._next_auction.pop(task_id, None)
            for i, rid in enumerate(robots):
                if rid in gone:
                    self._orphans.setdefault(rid, set()).add(task_id)
                dock = None if ex is None or i else ex.dock_id
                self._cleanup.append((task_id, None if rid in gone else rid, dock, rid))

    # -- one primitive

    def _goal_reply(self, rid: str, req: wire.TaskRequest, what: str) -> wire.TaskReply:
        rep = self._ask(rid, req)
        if isinstance(rep, wire.TaskReply):
            if rep.ok:
                return rep
            raise StepFailed(f"{what}: robot {rid} refused: {rep.reason}")
        if isinstance(rep, net.RemoteError):
            raise StepFailed(f"{what}: robot {rid} refused: {rep}")
        raise _Retry(f"{what}: {rep}")

    def _step(self, task: wire.FleetTask, ex: Execution, st: wire.Status | None) -> None:
        try:
            self._step_inner(task, ex, st)
        except _Retry as exc:
            ex.next_try_wall_s = time.monotonic() + 0.5
            log.debug("task %s: %s; trying again", task.task_id, exc)

    def _robot_now(self, rid: str, fresh: bool) -> BodyState:
        if fresh:
            # e.g. the pose it coupled at, this very tick
            return self._world_now(f"robot {rid}'s pose").robot(rid)
        return self.picture().robot(rid)

    def _step_inner(self, task: wire.FleetTask, ex: Execution, st: wire.Status | None) -> None:
        step = ex.step
        assert step is not None
        rid = _step_robot(task, ex)
        tid = task.task_id
        o = self.options
        sim_now = None if st is None else st.time_s
        if ex.phase != "send" and ex.t0_s is not None and sim_now is not None:
            if step.op != "charge" and sim_now - ex.t0_s > o.step_timeout_s:
                raise StepFailed(f"{ex.label()} took more than {o.step_timeout_s:g} s")

        def save() -> None:
            first = not ex.started
            ex.started = True
            self._save(tid, ex, activated=first)

        def sent(rep: wire.TaskReply, phase: str) -> None:
            seq = rep.detail.get("goal_seq")
            ex.goal_seq = int(seq) if isinstance(seq, int) else None
            if ex.goal_seq is not None:
                ex.seqs[rid] = ex.goal_seq
            t = rep.detail.get("time_s")
            ex.t0_s = float(t) if isinstance(t, (int, float)) else sim_now
            ex.phase = phase
            save()

        def next_step() -> None:
            ex.index += 1
            ex.phase, ex.goal_seq = "send", None
            ex.t0_s = sim_now
            save()

        if ex.phase == "send":
            op = step.op
            if op in ("goto", "carry", "track"):
                robot = self._robot_now(rid, fresh=op != "goto")
                if op == "goto":
                    pos, quat = step.position_m, step.quat_wxyz or robot.quat_wxyz
                elif op == "carry":
                    pay = self.picture().bodies.get(step.target_id or "")
                    if pay is None:
                        raise StepFailed(f"carry: payload {step.target_id!r} not in the world")
                    pos, quat = plan.carry_goal(robot, pay, step.position_m, step.quat_wxyz)  # type: ignore[arg-type]
                else:
                    target = self._aim(step, robot, sim_now)
                    if target is None:
                        raise StepFailed(
                            f"telepresence: target {step.target_id!r} not in the world"
                        )
                    ex.last_target_m = target
                    pos, quat = plan.telepresence_pose(
                        self.picture(), robot, target, step.standoff_m or 1.0
                    )
                rep = self._goal_reply(
                    rid,
                    wire.TaskRequest(
                        op="goto",
                        task_id=tid,
                        position_m=pos,
                        quat_wxyz=quat,
                        max_speed_m_s=step.max_speed_m_s,
                    ),
                    ex.label(),
                )
                sent(rep, "approach" if op == "track" else "wait")
            elif op == "hold":
                rep = self._goal_reply(rid, wire.TaskRequest(op="hold", task_id=tid), ex.label())
                if not step.duration_s:
                    sent(rep, "time")
                    next_step()
                else:
                    sent(rep, "time")
            elif op == "reserve":
                d = step.target_id
                if d in (None, NEAREST):
                    d = self._choose_dock(task.body, rid, self.picture())
                    if d is None:
                        raise _Retry("no free dock")
                rep = self._dock_request(d, "reserve", rid)
                if not (isinstance(rep, wire.DockReply) and rep.ok):
                    raise _Retry(f"reserve {d}: {_reason(rep)}")
                ex.dock_id, ex.reserved_at_s = d, sim_now
                ex.steps = [
                    replace(s, target_id=d)
                    if s.op in ("dock", "charge", "undock", "release")
                    and s.target_id in (None, NEAREST)
                    else s
                    for s in ex.steps
                ]
                next_step()
            elif op == "dock":
                target = step.target_id or ""
                if self._already_docked(rid, target, st):
                    # e.g. re-sent after a restart: the robot docked while we were away
                    self.counters["dock_already"] += 1
                    log.info(
                        "task %s: %s: %s is coupled to %s already", tid, ex.label(), rid, target
                    )
                    next_step()
                    return
                with self._mu:
                    self._coupled.discard(frozenset((rid, target)))
                req = wire.TaskRequest(
                    op="dock",
                    task_id=tid,
                    target_id=step.target_id,
                    target_port=step.target_port,
                    port=step.port,
                )
                try:
                    rep = self._goal_reply(rid, req, ex.label())
                except StepFailed as exc:
                    if "already coupled" in str(exc):  # the robot says it is: it docked
                        self.counters["dock_already"] += 1
                        log.info("task %s: %s", tid, exc)
                        next_step()
                        return
                    raise
                sent(rep, "wait")
            elif op == "charge":
                ex.phase = "soc"
                self._save(tid, ex)
            elif op == "undock":
                with self._mu:
                    self._uncoupled = {p for p in self._uncoupled if rid not in p}
                rep = self._ask(
                    rid, wire.TaskRequest(op="undock", task_id=tid, target_id=step.target_id)
                )
                if not isinstance(rep, wire.TaskReply):
                    raise _Retry(f"undock: {rep}")
                if not rep.ok:
                    if "not coupled" not in rep.reason:
                        raise StepFailed(f"{ex.label()}: robot {rid} refused: {rep.reason}")
                    next_step()  # nothing to undock from: done
                elif isinstance(rep.detail.get("goal_seq"), int):
                    sent(rep, "wait")  # the agent counts an undock as a goal
                else:
                    next_step()
            elif op == "release":
                d = step.target_id or ex.dock_id or self._dock_held_by(rid)
                if d is not None:
                    self._dock_request(d, "release", rid)
                ex.dock_id = None
                next_step()
            else:
                raise StepFailed(f"unknown step {op!r}")
            return

        if st is None:
            return
        if ex.phase in ("wait", "approach", "track") and ex.goal_seq is not None:
            if st.goal_seq > ex.goal_seq:
                raise PutBack(
                    f"robot {rid} took another goal (goal {st.goal_seq}, ours {ex.goal_seq})"
                )
            if st.goal_seq == ex.goal_seq and st.goal_state == "failed":
                faults = "; ".join(st.faults) or "no reason given"
                raise StepFailed(f"{ex.label()} failed on {rid}: {faults}")
        if ex.phase == "wait":
            # A dock the robot numbered counts when it says reached: it has taken the new
            # body on by then (a goal sent on the bare coupled event could meet the old one)
            coupled = (
                step.op == "dock"
                and ex.goal_seq is None
                and frozenset((rid, step.target_id or "")) in self._coupled
            )
            if step.op == "undock":
                coupled = any(
                    rid in p and (step.target_id is None or step.target_id in p)
                    for p in self._uncoupled
                )
            reached = (
                ex.goal_seq is not None
                and st.goal_seq == ex.goal_seq
                and st.goal_state == "reached"
            ) or (ex.goal_seq is None and st.task_id == tid and st.goal_state == "reached")
            if reached or coupled:
                next_step()
        elif ex.phase == "approach":
            if st.goal_seq == ex.goal_seq and st.goal_state == "reached":
                ex.phase, ex.t0_s = "track", st.time_s
                self._save(tid, ex)
        elif ex.phase == "track":
            if ex.t0_s is not None and st.time_s - ex.t0_s >= (step.duration_s or 0.0):
                next_step()
                return
            self._retrack(task, ex, step, rid, st.time_s)
        elif ex.phase == "time":
            if ex.t0_s is None or st.time_s - ex.t0_s >= (step.duration_s or 0.0) - 1e-9:
                next_step()
        elif ex.phase == "soc":
            if st.battery_soc is not None and st.battery_soc >= (step.soc or 1.0):
                next_step()
            elif (
                ex.dock_id
                and ex.reserved_at_s is not None
                and st.time_s - ex.reserved_at_s > o.reservation_s / 2
            ):
                rep = self._dock_request(ex.dock_id, "reserve", rid)
                if isinstance(rep, wire.DockReply) and rep.ok:
                    ex.reserved_at_s = st.time_s
                    self._save(tid, ex)

    def _target_at(
        self, step: Step, sim_time_s: float | None
    ) -> Callable[[float], tuple[float, float, float]] | None:
        """Where a telepresence target will be ``lead_s`` after ``sim_time_s`` (the
        robot's clock): a point stays; a crew member on its path; a body at constant
        velocity from its last describe (:class:`fleet.plan.Motion`, clipped to the
        module; where last described when never seen twice). None: not in the world."""
        if step.target_m is not None:
            point = step.target_m
            return lambda _lead_s: point
        t = sim_time_s if sim_time_s is not None else (self._sim_time_s or 0.0)
        crew = self._crew.get(step.target_id or "")
        if crew is not None:
            return lambda lead_s: tuple(map(float, crew.position_at(t + lead_s)))  # type: ignore[return-value]
        pic = self.picture()
        b = pic.bodies.get(step.target_id or "")
        if b is None:
            return None
        with self._mu:
            m = self._motion.get(b.body_id)
        if m is None:
            return lambda _lead_s: b.position_m
        now = max(t, m.time_s)  # a describe fresher than the robot's last status
        return lambda lead_s: m.at(now + lead_s, pic.module)

    def _aim(
        self, step: Step, robot: BodyState, sim_time_s: float | None
    ) -> tuple[float, float, float] | None:
        """The point a telepresence goto faces: a fixed point as it is; a moving
        target where it will be when the robot reaches its standoff
        (:func:`fleet.plan.predicted_aim`). None: the target is not in the world."""
        at = self._target_at(step, sim_time_s)
        if at is None or step.target_m is not None:
            return None if at is None else step.target_m
        aim, lead = plan.predicted_aim(
            self.picture(), robot, at, step.standoff_m or 1.0, step.max_speed_m_s
        )
        log.debug("telepresence %s: aim %s, %.2f s ahead", step.target_id, aim, lead)
        return aim

    def _retrack(
        self, task: wire.FleetTask, ex: Execution, step: Step, rid: str, sim_now: float
    ) -> None:
        """A body target that moved: face it again from the standoff, aimed where it
        will be when the robot gets there (the threshold compares these aims).

        Checked every ``track_every_s`` of simulated time (the robot's clock), so how
        closely the robot follows does not depend on how fast the simulation runs.
        """
        if step.target_id is None or (
            ex.last_track_s is not None and sim_now - ex.last_track_s < self.options.track_every_s
        ):
            return
        ex.last_track_s = sim_now
        robot = self._robot_now(rid, fresh=True)
        target = self._aim(step, robot, sim_now)
        if target is None or ex.last_target_m is None:
            return
        if math.dist(target, ex.last_target_m) < self.options.track_moved_m:
            return
        pos, quat = plan.telepresence_pose(self.picture(), robot, target, step.standoff_m or 1.0)
        rep = self._goal_reply(
            rid,
            wire.TaskRequest(
                op="goto",
                task_id=task.task_id,
                position_m=pos,
                quat_wxyz=quat,
                max_speed_m_s=step.max_speed_m_s,
                hold_s=0.0,
            ),
            ex.label(),
        )
        seq = rep.detail.get("goal_seq")
        ex.goal_seq = int(seq) if isinstance(seq, int) else ex.goal_seq
        if ex.goal_seq is not None:
            ex.seqs[rid] = ex.goal_seq
        ex.last_target_m = target
        self._save(task.task_id, ex)

    def _already_docked(self, rid: str, target: str, st: wire.Status | None) -> bool:
        """Whether ``rid`` is coupled to ``target`` now: the simulator's coupling graph
        (described afresh), else (no simulator answering) its anchored mode for a
        dock or the coupled events seen."""
        pic = self._world_now(f"whether {rid} is docked to {target}")
        if pic.links_known:
            return pic.linked(rid, target)
        if target in pic.docks:
            return st is not None and st.mode in ("docked", "charging")
        with self._mu:
            return frozenset((rid, target)) in self._coupled

    def _dock_held_by(self, robot_id: str) -> str | None:
        for d in self.picture().docks.values():
            if d.reserved_by == robot_id:
                return d.dock_id
        return None


class _Retry(Exception):
    """Nothing decided yet (no answer, no free dock): try the step again shortly."""


def _robots_of(task: wire.FleetTask, ex: Execution | None) -> list[str]:
    """The robots flying a task: its robot (a pair's leader), then the helper."""
    out = [] if task.robot_id is None else [task.robot_id]
    if ex is not None and ex.helper is not None and ex.helper not in out:
        out.append(ex.helper)
    return out


def _step_robot(task: wire.FleetTask, ex: Execution) -> str:
    """The robot that flies the current step."""
    s = ex.step
    return (s.robot_id if s is not None else None) or task.robot_id or ""


def _reason(rep: object) -> str:
    if isinstance(rep, (wire.TaskReply, wire.DockReply)):
        return rep.reason or "no reason given"
    if rep is None:
        return "no reply"
    return str(rep) or type(rep).__name__


def _summary(why: dict[str, str]) -> str:
    return "; ".join(f"{r}: {w}" for r, w in sorted(why.items()))


# ---------------------------------------------------------------------------
# The command
# ---------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = FleetOptions()
    parser.add_argument(
        "--world",
        required=True,
        metavar="SCENARIO",
        help="scenario file: the module, robots, payloads and docks",
    )
    parser.add_argument(
        "--db",
        required=True,
        metavar="FILE",
        help="the task ledger (SQLite, created if missing; restored if present)",
    )
    parser.add_argument(
        "--charge-below",
        type=float,
        default=d.charge_below_soc,
        metavar="SOC",
        help=f"send robots under this state of charge to a dock (default {d.charge_below_soc:g})",
    )
    parser.add_argument(
        "--charge-to",
        type=float,
        default=d.charge_to_soc,
        metavar="SOC",
        help=f"charge them to this state of charge (default {d.charge_to_soc:g})",
    )
    parser.add_argument(
        "--bid-timeout-s",
        type=float,
        default=d.bid_timeout_s,
        metavar="S",
        help=f"longest wait for bids (default {d.bid_timeout_s:g})",
    )
    parser.add_argument(
        "--request-timeout-s",
        type=float,
        default=d.request_timeout_s,
        metavar="S",
        help=f"longest wait for a robot's or dock's answer (default {d.request_timeout_s:g})",
    )
    parser.add_argument(
        "--reconcile-grace-s",
        type=float,
        default=d.reconcile_grace_s,
        metavar="S",
        help="after a start, time given to robots to show up before in-flight "
        f"tasks are judged (default {d.reconcile_grace_s:g})",
    )
    parser.add_argument(
        "--status-stale-s",
        type=float,
        default=d.status_stale_s,
        metavar="S",
        help=f"robots with an older status are not bid on (default {d.status_stale_s:g})",
    )
    parser.add_argument(
        "--queueing",
        action="store_true",
        help="bid on busy robots too (their bids count their queue)",
    )
    net.add_net_arguments(parser)


def options_from_args(args: argparse.Namespace) -> FleetOptions:
    return FleetOptions(
        charge_below_soc=args.charge_below,
        charge_to_soc=args.charge_to,
        bid_timeout_s=args.bid_timeout_s,
        request_timeout_s=args.request_timeout_s,
        reconcile_grace_s=args.reconcile_grace_s,
        status_stale_s=args.status_stale_s,
        queueing=bool(args.queueing),
    )


def _say(text: str) -> None:
    sys.stdout.write(f"cobot fleet: {text}\n")
    sys.stdout.flush()


def run(args: argparse.Namespace) -> int:
    options = options_from_args(args)
    world = picture_from_scenario(args.world)
    netcfg = net.net_config_from_args(args)
    keys = net.keys_from_args(args)
    if not logging.getLogger().handlers:
        logging.basicConfig(
            stream=sys.stderr, level=logging.INFO, format="%(name)s: %(levelname)s: %(message)s"
        )
    try:
        ledger = Ledger(args.db)
    except LedgerError as exc:
        raise UsageError(f"--db: {exc}") from None
    stop = threading.Event()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    manager: FleetManager | None = None
    try:
        with net.open_session(netcfg) as session:
            manager = FleetManager(session, keys, ledger, world, options, stop)
            try:
                open_ = ledger.open_tasks()
                flying = sum(t.state in IN_FLIGHT for t in open_)
                _say(
                    f"ready, {len(ledger)} tasks in {args.db} ({len(open_) - flying} queued, "
                    f"{flying} in flight), {len(world.facts.robots)} robots, "
                    f"{len(world.picture.docks)} docks, {len(world.crew)} crew "
                    f"in the scenario, key root {keys.root}, {netcfg.describe()}"
                )
                manager.run()
            finally:
                manager.close()
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        ledger.close()
    _say(f"stopped, {json.dumps(manager.stats(), sort_keys=True)}")
    return 0
