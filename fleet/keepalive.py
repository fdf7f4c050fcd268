"""Keeping the fleet alive all day (issue 11): battery care, parking, the responsive
wait and step time limits, as one room the manager composes.

The manager hands :class:`KeepAlive` a :class:`RobotView` per robot (where it is,
its last status, what it flies) each round; KeepAlive decides with the pure parts
and says what to do:

- **battery care** (:meth:`KeepAlive.care`, every ``period_s``): a
  :class:`fleet.charging.FleetSnapshot` of the fleet (positions, charge, the energy
  and time of the steps still to fly, docks with their power and holder), the
  policy's charge orders (:func:`fleet.policies.fleet_charge`: the charging plan)
  as :class:`ChargeOrder` s for robots without a charge task; every robot's level
  (:func:`fleet.charging.energy_state`) kept for availability; robots at
  ``stranded`` are handed to :attr:`KeepAlive.on_stranded` (the hulk recovery of
  issue 17 hooks in there; the default logs).
- **parking** (:meth:`KeepAlive.parking`): an idle robot with nothing waiting for
  it goes to the nearest free spot (:func:`fleet.parking.choose_spot`; claims kept
  per robot), and an idle robot inside a dock's approach it does not hold is moved
  aside at once (:func:`fleet.parking.move_aside`, the responsive wait); a robot
  that takes work loses its claim (the new goal replaces the parking move).
- **blocked legs** (:meth:`KeepAlive.react`): a robot's ``Status.blocked`` (when the
  wire carries it) -> :func:`fleet.parking.react_to_block`.
- **time limits** (:meth:`KeepAlive.leg_limit_s`): a step's limit from its planned
  rest-to-rest time (:func:`cobot.motion.leg_time_limit_s`), not a fixed timeout.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Protocol

from cobot import wire
from cobot.energy import Capability, EnergyModel, Leg, estimate_route, legs_of
from cobot.motion import REFERENCE_MAX_SPEED_M_S, leg_time_limit_s
from fleet import plan
from fleet.availability import PARK_PREFIX
from fleet.charging import (
    LEVELS,
    ChargeParams,
    DockEnergy,
    EnergyState,
    FleetSnapshot,
    RobotEnergy,
    charge_priority,
    dock_charge_w,
    energy_state,
)
from fleet.execution import Execution
from fleet.ledger import Ledger
from fleet.link import Robots, reason_of
from fleet.options import Roster
from fleet.parking import (
    ApproachVolume,
    ParkingSpot,
    Reaction,
    approach_volumes,
    choose_spot,
    detour_point,
    docks_of,
    move_aside,
    react_to_block,
    spots_for,
)
from fleet.policies import (
    FLEET,
    ChargeOrder,
    Offer,
    Policy,
    nearest_idle_assign,
    threshold_charge,
    unaffordable,
)
from fleet.tasks import NEAREST
from fleet.world_view import WorldView

log = logging.getLogger("cobot.fleet")

Vec3 = tuple[float, float, float]

#: Levels at which a robot takes no client work (it must charge first).
NO_WORK_LEVELS = frozenset(("charge", "alarm", "stranded"))
#: A parked robot this close to its spot stays (m).
AT_SPOT_M = 0.15
#: Free space kept between the envelopes when a leg is re-planned round a blocker (m).
DETOUR_GAP_M = 0.3
#: A robot on a dock without any task for this long gets a charge task there (wall s).
DOCKED_IDLE_GRACE_S = 10.0


@dataclass(frozen=True)
class RobotView:
    """One robot as the manager sees it this round.

    ``task_kind``: kind of its in-flight fleet task (None: none); ``steps_left``: that
    task's steps from the current one on; ``dock_id``: the dock it charges at or goes
    to (its in-flight or queued charge task's); ``charge_open``: it has an open charge
    task (queued or in flight); ``idle``: present, fresh, free of tasks, not docked,
    not stacked, not empty (the manager's judgement).
    """

    robot_id: str
    position_m: Vec3
    status: wire.Status | None
    present: bool = True
    task_kind: str | None = None
    steps_left: tuple[plan.Step, ...] = ()
    dock_id: str | None = None
    charge_open: bool = False
    idle: bool = False


@dataclass(frozen=True)
class GotoOrder:
    """Send ``robot_id`` to ``spot`` (parking, or out of ``dock_id``'s approach)."""

    robot_id: str
    spot: ParkingSpot
    why: str
    dock_id: str | None = None


def dock_energies(scenario: object, avionics_w: float) -> dict[str, DockEnergy]:
    """The scenario's docks as the charging plan sees them: the approach point (the
    docking robot's centre at the standoff) and the power stored into a battery
    (:func:`fleet.charging.dock_charge_w` with the world's battery figures)."""
    docks = getattr(scenario, "docks", ())
    w = scenario.world  # type: ignore[attr-defined]
    vols = {v.dock_id: v for v in approach_volumes(docks_of(docks))}
    return {
        d.id: DockEnergy(
            d.id,
            vols[d.id].standoff_m,
            dock_charge_w(
                d.rated_power_w,
                d.link_efficiency,
                w.max_charge_w or 60.0,
                w.charge_efficiency or 1.0,
                avionics_w,
            ),
        )
        for d in docks
    }


def remaining_route(steps: Sequence[plan.Step]) -> tuple[list[Leg], float]:
    """The legs (goto, carry) and the dwell (holds, tracks: s) of the steps still to fly."""
    legs, dwell = [], 0.0
    for s in steps:
        if s.op in ("goto", "carry") and s.position_m is not None:
            legs.append(Leg(tuple(s.position_m), s.max_speed_m_s))  # type: ignore[arg-type]
        elif s.op in ("hold", "track"):
            dwell += float(s.duration_s or 0.0)
    return legs, dwell


@dataclass
class KeepAlive:
    """The fleet's keep-alive decisions (module docstring).

    Parameters
    ----------
    scenario : the loaded :class:`cobot.scenario.Scenario` (module, robots, docks,
        parking, crew, battery figures).
    params : how the fleet budgets a robot's way to a dock.
    policy : whose charge decisions (default :data:`fleet.policies.FLEET`).
    period_s : battery care runs at most this often (wall s).
    on_stranded : called once per robot that reaches ``stranded`` (its state); the
        hulk recovery (issue 17) hooks in here.
    """

    scenario: object
    params: ChargeParams = field(default_factory=ChargeParams)
    policy: Policy = FLEET
    period_s: float = 1.0
    on_stranded: Callable[[EnergyState], None] | None = None
    park: bool = True  # parking and the responsive wait (False: the baseline's none)
    levels: dict[str, EnergyState] = field(default_factory=dict)
    claims: dict[str, str] = field(default_factory=dict)  # robot -> spot id
    stranded: set[str] = field(default_factory=set)
    last_snapshot: FleetSnapshot | None = None  # battery care's, for the auction's check
    #: hulks' centres (robot id -> m, world): no parking spot next to one (fleet.recovery)
    obstacles_m: dict[str, tuple[float, float, float]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        scn = self.scenario
        robots = getattr(scn, "robots", ())
        self.models: dict[str, tuple[Capability, EnergyModel]] = {}
        for r in robots:
            e = EnergyModel.from_vehicle(r.vehicle)
            self.models[r.id] = (Capability.of(r.vehicle, e), e)
        avionics = next((e.avionics_w for _, e in self.models.values()), 12.0)
        self.docks = dock_energies(scn, avionics) if getattr(scn, "docks", ()) else {}
        ds = docks_of(getattr(scn, "docks", ()))
        self.approaches: tuple[ApproachVolume, ...] = approach_volumes(ds)
        self.envelope_m = max((r.envelope_m for r in robots), default=0.3)
        self.spots: tuple[ParkingSpot, ...] = ()
        if scn is not None and ds:  # spots only matter with approaches to keep clear
            self.spots = spots_for(
                scn.world.module,  # type: ignore[attr-defined]
                ds,
                getattr(scn, "parking", ()),
                self.envelope_m,
                crew=getattr(scn, "crew", ()),
            )
        self._spot = {s.spot_id: s for s in self.spots}

    # -- battery care ------------------------------------------------------------

    def snapshot(
        self, time_s: float, views: Iterable[RobotView], docks: Mapping[str, plan.DockState]
    ) -> FleetSnapshot:
        """The fleet as the charging plan sees it (robots with a battery reading)."""
        robots = []
        for v in views:
            st = v.status
            if not v.present or st is None or st.battery_soc is None:
                continue
            if v.robot_id not in self.models:
                continue
            cap, e = self.models[v.robot_id]
            mode, committed_s, committed_j, end = "idle", 0.0, 0.0, None
            if st.mode in ("docked", "charging"):
                mode = "charging"
            elif v.charge_open:
                mode = "to_dock"
            elif v.task_kind is not None:
                mode = "busy"
                legs, dwell = remaining_route(v.steps_left)
                if legs or dwell:
                    est = estimate_route(cap, e, v.position_m, legs, dwell)
                    committed_s, committed_j, end = est.time_s, est.energy_j, est.end_m
            robots.append(
                RobotEnergy(
                    v.robot_id,
                    v.position_m,
                    float(st.battery_soc),
                    cap,
                    e,
                    mode,
                    committed_s,
                    committed_j,
                    end,
                    v.dock_id,
                    self.params.charge_to_soc,
                )
            )
        out = []
        for did, d in self.docks.items():
            ds = docks.get(did)
            alive = ds is not None and ds.alive
            holder = None if ds is None else ds.reserved_by
            out.append(DockEnergy(did, d.approach_m, d.charge_w, alive, holder))
        return FleetSnapshot(time_s, tuple(robots), tuple(out))

    def care(self, snap: FleetSnapshot, views: Iterable[RobotView]) -> tuple[ChargeOrder, ...]:
        """Levels of every robot (kept), the stranded handed on, and the policy's charge
        orders for robots without an open charge task."""
        by_id = {v.robot_id: v for v in views}
        self.last_snapshot = snap
        self.levels = {r.robot_id: energy_state(r, snap, self.params) for r in snap.robots}
        for rid, s in self.levels.items():
            if s.level == "stranded" and rid not in self.stranded:
                self.stranded.add(rid)
                (self.on_stranded or _log_stranded)(s)
            elif s.level != "stranded":
                self.stranded.discard(rid)
        orders = []
        socs = {r.robot_id: r.soc for r in snap.robots}
        for o in self.policy.charge(snap):
            v = by_id.get(o.robot_id)
            if v is None or v.charge_open:
                continue
            if socs.get(o.robot_id, 0.0) >= self.params.charge_to_soc - 0.01:
                continue  # a charge would not raise it: the budget is more than charge_to
            orders.append(o)
        return tuple(orders)

    def afford(self, task: wire.FleetTask, spec: wire.TaskSpec, robot_id: str) -> str | None:
        """Why ``robot_id`` cannot afford ``task`` (its route ``spec``) and still reach
        a dock after it (:func:`fleet.policies.unaffordable` on the last battery
        care's snapshot); None: it can, or it is a charge, or nothing is known yet."""
        snap = self.last_snapshot
        if task.kind == "dock" or snap is None or self.policy is not FLEET:
            return None
        try:
            r = snap.robot(robot_id)
        except KeyError:
            return None
        legs = tuple(legs_of(spec))
        offer = Offer(robot_id, legs, float(spec.duration_s or 0.0), r.position_m)
        return unaffordable(snap, offer, self.params)[0]

    def level(self, robot_id: str) -> str | None:
        """The robot's last energy level (:data:`fleet.charging.LEVELS`; None: unknown)."""
        s = self.levels.get(robot_id)
        return None if s is None else s.level

    def no_work(self, robot_id: str) -> str | None:
        """Why the robot must not take client work for its battery (None: it may; the
        baseline has only its fixed threshold)."""
        s = self.levels.get(robot_id)
        if self.policy is not FLEET:
            return None
        if s is None or s.level not in NO_WORK_LEVELS:
            return None
        return f"battery: {s.level} ({s.reason})"

    # -- parking and the responsive wait ---------------------------------------------

    def parking(
        self, views: Sequence[RobotView], holders: Mapping[str, str | None], work_waiting: bool
    ) -> tuple[GotoOrder, ...]:
        """Where idle robots go: out of approaches they do not hold (always), and to a
        parking spot when nothing waits for them (``work_waiting``: a client task is
        queued). A robot that is not idle loses its claim."""
        if not self.park:
            return ()
        for v in views:
            if not v.idle and v.robot_id in self.claims and v.task_kind is not None:
                self.claims.pop(v.robot_id)  # it took work: the new goal replaced the move
        idle = [v for v in views if v.idle]
        movable = [v.robot_id for v in idle if not self._parked_or_going(v, None)]
        robots = {v.robot_id: (v.position_m, self.envelope_m) for v in views if v.present}
        claimed = {s: r for r, s in self.claims.items()}
        orders = []
        moved = set()
        for m in move_aside(robots, movable, self.approaches, holders, self.spots, claimed):
            if m.spot is None:
                continue
            moved.add(m.robot_id)
            self.claims[m.robot_id] = m.spot.spot_id
            claimed = {s: r for r, s in self.claims.items()}
            orders.append(GotoOrder(m.robot_id, m.spot, f"in {m.dock_id}'s approach", m.dock_id))
        if work_waiting:
            return tuple(orders)
        others = {v.robot_id: v.position_m for v in views if v.present} | self.obstacles_m
        for v in idle:
            if v.robot_id in moved or self._parked_or_going(v, self.claims.get(v.robot_id)):
                continue
            pick = choose_spot(
                v.robot_id, v.position_m, self.spots, claimed, others, self.approaches,
                self.envelope_m,
            )  # fmt: skip
            if pick is None:
                continue
            self.claims[v.robot_id] = pick.spot.spot_id
            claimed = {s: r for r, s in self.claims.items()}
            if pick.distance_m > AT_SPOT_M:
                orders.append(GotoOrder(v.robot_id, pick.spot, "idle: parking"))
        return tuple(orders)

    def _parked_or_going(self, v: RobotView, sid: str | None) -> bool:
        """It flies a parking move, or sits at its claimed spot."""
        st = v.status
        if st is not None and (st.task_id or "").startswith(PARK_PREFIX):
            if st.goal_state == "active":
                return True
        return (
            sid is not None and math.dist(self._spot[sid].position_m, v.position_m) <= AT_SPOT_M * 2
        )

    def release(self, robot_id: str) -> None:
        """The robot's parking claim ends (it took work, vanished or docked)."""
        self.claims.pop(robot_id, None)

    # -- blocked legs and time limits ------------------------------------------------

    def react(
        self,
        robot_id: str,
        blocked: object,
        idle: Iterable[str],
        other_docks: Sequence[str] = (),
        blocked_for_s: float = 0.0,
    ) -> Reaction:
        """The fleet's answer to a robot's ``Status.blocked`` (its ``kind``, ``body_id``),
        blocked for ``blocked_for_s`` (s)."""
        kind = str(getattr(blocked, "kind", "stalled"))
        body = getattr(blocked, "body_id", None) or None
        return react_to_block(kind, body, blocked_for_s, idle, other_docks)

    def spot_for(self, v: RobotView, views: Sequence[RobotView]) -> ParkingSpot | None:
        """A free spot for blocker ``v`` at least two envelopes from where it is (it
        must move; claimed for it), or None."""
        claimed = {s: r for r, s in self.claims.items() if r != v.robot_id}
        others = {o.robot_id: o.position_m for o in views if o.present} | self.obstacles_m
        away = 2.0 * self.envelope_m
        spots = [s for s in self.spots if math.dist(s.position_m, v.position_m) >= away]
        pick = choose_spot(
            v.robot_id, v.position_m, spots, claimed, others, self.approaches, self.envelope_m
        )
        if pick is None:
            return None
        self.claims[v.robot_id] = pick.spot.spot_id
        return pick.spot

    def leg_limit_s(
        self,
        robot_id: str,
        from_m: Sequence[float],
        to_m: Sequence[float],
        max_speed_m_s: float | None = None,
        load_kg: float = 0.0,
        extra_s: float = 0.0,
    ) -> float | None:
        """The time limit of a leg from ``from_m`` to ``to_m`` (s; None: the robot's
        model is unknown), plus ``extra_s`` for what follows the leg (a docking's last
        leg and confirmation, a dwell)."""
        m = self.models.get(robot_id)
        if m is None:
            return None
        a = m[0].acceleration_m_s2(load_kg)
        v = min(REFERENCE_MAX_SPEED_M_S, max_speed_m_s or REFERENCE_MAX_SPEED_M_S)
        return leg_time_limit_s(math.dist(from_m, to_m), a, v) + extra_s


def baseline(charge_below_soc: float) -> Policy:
    """The simple baseline's charging (:func:`fleet.policies.threshold_charge` at
    ``charge_below_soc``) with the nearest idle robot's allocation."""
    return Policy(
        "baseline",
        lambda snap, offers: nearest_idle_assign(snap, offers, charge_below_soc),
        lambda snap: threshold_charge(snap, charge_below_soc),
    )


def nearest_first(world: WorldView) -> Callable[[object, wire.TaskSpec, str, float], float]:
    """The baseline's auction order: the robot nearest the task's first point first
    (its bid only says it accepts)."""

    def rank(_task: object, spec: wire.TaskSpec, robot_id: str, _cost: float) -> float:
        legs = legs_of(spec)
        if not legs:
            return 0.0
        return math.dist(world.picture().robot(robot_id).position_m, legs[0].end_m)

    return rank


def _log_stranded(s: EnergyState) -> None:
    log.warning("robot %s stranded: %s (a hulk for the recovery)", s.robot_id, s.reason)


class CareHost(Protocol):
    """What the :class:`Caretaker` needs of the manager."""

    roster: Roster
    world: WorldView
    robots_link: Robots
    ledger: Ledger
    stop: threading.Event

    def task_of(self, robot_id: str) -> str | None: ...

    def execution_of(self, task_id: str) -> Execution | None: ...

    def submit_own(self, body: wire.FleetTaskBody, source: str) -> wire.FleetTask: ...

    def open_charge_task(self, robot_id: str) -> str | None: ...

    def robot_idle(self, robot_id: str) -> bool: ...

    def robot_gone(self, robot_id: str) -> bool: ...

    def is_orphan(self, robot_id: str) -> bool: ...

    def redirect_charge(self, task_id: str, avoid_dock: str, reason: str) -> None: ...

    def detour(self, task_id: str, via_m: tuple[float, float, float], reason: str) -> None: ...


class Caretaker:
    """Runs :class:`KeepAlive` on the manager's state each round: builds the robots'
    views, submits the charge orders as the fleet's own dock tasks (``source =
    battery``; the plan's dock, its priority, ``charge_to``) and sends the parking
    moves (a goto with task id ``park-<robot>``, outside the ledger: the next task's
    goal replaces it)."""

    def __init__(
        self,
        keep: KeepAlive,
        host: CareHost,
        monotonic: Callable[[], float],
        counters: dict[str, int],
        charge_below_soc: float = 0.3,
        charge_to_soc: float = 0.9,
    ) -> None:
        self.keep = keep
        self.charge_below_soc = charge_below_soc
        self.charge_to_soc = charge_to_soc
        self._backoff: dict[str, float] = {}  # robot -> no floor charge before (monotonic)
        self._docked_since: dict[str, float] = {}  # robot -> seen docked and idle since
        self.host = host
        self.monotonic = monotonic
        self.counters = counters
        counters.setdefault("parking_moves", 0)
        counters.setdefault("moved_aside", 0)
        counters.setdefault("blocked_reactions", 0)
        counters.setdefault("docked_idle", 0)
        self._due = 0.0
        self._reacted: dict[str, float] = {}  # robot -> since_s of the diagnosis answered

    def views(self) -> list[RobotView]:
        h = self.host
        pic = h.world.picture()
        open_charge = {
            t.body.robot_id: t
            for t in h.ledger.list(("queued", "assigned", "active"), kind="dock")[0]
            if t.body.robot_id is not None
        }
        out = []
        for rid in h.roster.ids():
            info = h.roster.get(rid)
            st = info.status
            tid = h.task_of(rid)
            ex = None if tid is None else h.execution_of(tid)
            t = None if tid is None else h.ledger.get(tid)
            ct = open_charge.get(rid)
            dock = None
            if ct is not None:
                cex = h.execution_of(ct.task_id)
                dock = (cex.dock_id if cex is not None else None) or ct.body.dock_id
                dock = None if dock == NEAREST else dock
            idle = h.robot_idle(rid)
            out.append(
                RobotView(
                    rid,
                    tuple(map(float, pic.robot(rid).position_m)),  # type: ignore[arg-type]
                    st,
                    info.present and not h.robot_gone(rid),
                    None if t is None else t.kind,
                    () if ex is None else tuple(ex.steps[ex.index :]),
                    dock,
                    ct is not None,
                    bool(idle),
                )
            )
        return out

    def floor(self) -> None:
        """The operator's floor: a present robot under ``--charge-below`` with no fleet
        task and no charge task goes to the nearest free dock (every 30 s at most)."""
        h = self.host
        for rid in h.roster.ids():
            info = h.roster.get(rid)
            st = info.status
            if not info.present or st is None or st.battery_soc is None or h.robot_gone(rid):
                continue  # a stranded robot is a hulk for recovery, not for charge tasks
            if st.battery_soc >= self.charge_below_soc or st.mode in ("docked", "charging"):
                continue
            if h.task_of(rid) is not None or h.open_charge_task(rid) is not None:
                continue
            if self.monotonic() < self._backoff.get(rid, 0.0):
                continue
            self._backoff[rid] = self.monotonic() + 30.0
            level = self.keep.level(rid)
            body = wire.FleetTaskBody(
                kind="dock",
                dock_id=NEAREST,
                robot_id=rid,
                charge_to_soc=self.charge_to_soc,
                priority=charge_priority(level) if level is not None else 0,
            )
            t = h.submit_own(body, "battery")
            self.counters["charge_tasks"] += 1
            log.info("robot %s at soc %.2f: charge task %s", rid, st.battery_soc, t.task_id)

    def docked_idle(self) -> None:
        """A present robot on a dock with no task and no charge task (its agent was
        restarted there, or its charge ended without undocking) holds a dock nobody
        else can use: after :data:`DOCKED_IDLE_GRACE_S` it gets a charge task at that
        dock (:func:`fleet.auction.choose_dock` keeps it in place), which tops it up
        to ``charge_to`` and undocks it."""
        h = self.host
        now = self.monotonic()
        pic = h.world.picture()
        on_dock = {r for d in pic.docks.values() for r in d.occupants}
        for rid in h.roster.ids():
            info = h.roster.get(rid)
            st = info.status
            docked = st is not None and st.mode in ("docked", "charging")
            if (
                not info.present
                or not (docked and rid in on_dock)
                or h.robot_gone(rid)
                or h.task_of(rid) is not None
                or h.open_charge_task(rid) is not None
                or h.is_orphan(rid)
            ):
                self._docked_since.pop(rid, None)
                continue
            since = self._docked_since.setdefault(rid, now)
            if now - since < DOCKED_IDLE_GRACE_S:
                continue
            self._docked_since.pop(rid, None)
            body = wire.FleetTaskBody(
                kind="dock", dock_id=NEAREST, robot_id=rid, charge_to_soc=self.charge_to_soc
            )
            t = h.submit_own(body, "battery")
            self.counters["charge_tasks"] += 1
            self.counters["docked_idle"] += 1
            log.info("robot %s idle on a dock: charge in place and undock: task %s", rid, t.task_id)

    def tick(self) -> None:
        """The floor, battery care and parking, at most every ``period_s``."""
        now = self.monotonic()
        if now < self._due:
            return
        self._due = now + self.keep.period_s
        h = self.host
        pic = h.world.picture()
        alive = any(d.alive for d in pic.docks.values())
        if alive:
            self.floor()  # else no station to charge at: low robots take no work
            if self.keep.park:
                self.docked_idle()
        views = self.views()
        if alive and self.keep.docks:
            # a dock whose approach a hulk blocks takes no charge until it is towed
            docks = {
                k: replace(d, alive=False) if k in pic.blocked_docks else d
                for k, d in pic.docks.items()
            }
            snap = self.keep.snapshot(h.world.sim_time_s or 0.0, views, docks)
            for o in self.keep.care(snap, views):
                if h.stop.is_set():
                    return
                self._charge(o)
        queued = h.ledger.list(("queued",))[0]
        waiting = any(t.source == "client" for t in queued)
        holders = {d: s.reserved_by for d, s in pic.docks.items()}
        for g in self.keep.parking(views, holders, waiting):
            self._goto(g, pic)
        self._blocked(views, holders)

    def _blocked(self, views: Sequence[RobotView], holders: Mapping[str, str | None]) -> None:
        """A robot flying fleet work whose ``Status.blocked`` says what holds it up
        (:func:`fleet.parking.react_to_block`): an idle blocker is moved to a spot; a
        robot or crew member that does not move (busy, gone, standing) is waited for,
        then a dock leg is sent to another dock (the charge goes back to the queue,
        that dock avoided) and a goto or carry is re-planned round the blocker (a way
        point beside it, :func:`fleet.parking.detour_point`); a wall or nothing named
        is left to the agent and the leg's time limit. Once per diagnosis (its
        ``since_s``) unless the answer was to wait."""
        if not self.keep.park:
            return
        idle = {v.robot_id: v for v in views if v.idle}
        pic = self.host.world.picture()
        for v in views:
            b = None if v.status is None else getattr(v.status, "blocked", None)
            if b is None or v.task_kind is None:
                continue
            since = float(getattr(b, "since_s", 0.0) or 0.0)
            if self._reacted.get(v.robot_id) == since:
                continue
            step = v.steps_left[0] if v.steps_left else None
            dock_leg = step is not None and step.op == "dock" and step.target_id in pic.docks
            others = self._other_docks(v, pic, step.target_id if dock_leg else None)
            now = v.status.time_s if v.status is not None else since
            r = self.keep.react(
                v.robot_id, b, idle, others if dock_leg else (), max(0.0, now - since)
            )
            if r.action == "wait":
                continue  # asked again with the next status: the blocker may move yet
            if r.action in ("other_dock", "replan") and str(getattr(b, "kind", "")) not in (
                "robot",
                "obstacle",
            ):
                # a wall or nothing named (the docking's own align, final leg, confirm):
                # the agent's attempts and the leg's time limit decide, not the fleet
                self._reacted[v.robot_id] = since
                log.info("robot %s blocked (%s): left to the leg's limit", v.robot_id, r.reason)
                continue
            self._reacted[v.robot_id] = since
            self.counters["blocked_reactions"] += 1
            log.info("robot %s blocked (%s): %s", v.robot_id, r.reason, r.action)
            tid = self.host.task_of(v.robot_id)
            if r.action == "move_blocker" and r.blocker in idle:
                spot = self.keep.spot_for(idle[r.blocker], views)
                if spot is not None:
                    self._goto(
                        GotoOrder(r.blocker, spot, f"blocking {v.robot_id}", "blocked"), None
                    )
            elif r.action == "other_dock" and tid is not None and dock_leg:
                self.host.redirect_charge(tid, str(step.target_id), r.reason)  # type: ignore[union-attr]
            elif r.action == "replan" and tid is not None and step is not None:
                self._detour(v, tid, step, b, pic)

    def _other_docks(self, v: RobotView, pic: plan.Picture, current: str | None) -> list[str]:
        """The usable docks but ``current`` for robot ``v``, nearest first."""
        usable = [
            d
            for d in pic.docks.values()
            if d.dock_id != current and plan.dock_usable(d, v.robot_id)
        ]
        usable.sort(key=lambda d: (math.dist(d.port_position_m, v.position_m), d.dock_id))
        return [d.dock_id for d in usable]

    def _detour(
        self, v: RobotView, task_id: str, step: plan.Step, b: object, pic: plan.Picture
    ) -> None:
        """Re-plan a blocked goto or carry round its blocker (a way point beside it);
        with no blocker's position or no way round, nothing (the leg's time limit
        sends it again or ends it)."""
        body = pic.bodies.get(str(getattr(b, "body_id", "") or ""))
        if step.op not in ("goto", "carry") or step.position_m is None or body is None:
            log.info("robot %s: no way round %s: left to the leg's limit", v.robot_id, body)
            return
        # the blocker's envelope, ours and the safety filter's buffer between them
        clearance = self.keep.envelope_m + plan.robot_margin_m(body) + DETOUR_GAP_M
        mod = self.keep.scenario.world.module  # type: ignore[attr-defined]
        via = detour_point(
            v.position_m, step.position_m, body.position_m, clearance, mod, self.keep.envelope_m
        )
        if via is None:
            log.info("robot %s: no way round %s", v.robot_id, body.body_id)
            return
        self.host.detour(task_id, via, f"blocked by {body.body_id}: round it via {via}")

    def _charge(self, o: ChargeOrder) -> None:
        st = self.keep.levels.get(o.robot_id)
        body = wire.FleetTaskBody(
            kind="dock",
            dock_id=o.dock_id,
            robot_id=o.robot_id,
            charge_to_soc=self.keep.params.charge_to_soc,
            priority=o.priority,
        )
        t = self.host.submit_own(body, "battery")
        self.counters["charge_tasks"] += 1
        log.info(
            "robot %s to charge at %s (priority %d): %s: task %s",
            o.robot_id,
            o.dock_id,
            o.priority,
            "" if st is None else f"{st.level}, {st.reason}",
            t.task_id,
        )

    def _goto(self, g: GotoOrder, pic: plan.Picture | None) -> None:
        pic = pic or self.host.world.picture()
        req = wire.TaskRequest(
            op="goto",
            task_id=PARK_PREFIX + g.robot_id,
            position_m=g.spot.position_m,
            quat_wxyz=pic.robot(g.robot_id).quat_wxyz,
        )
        rep = self.host.robots_link.ask(g.robot_id, req)
        ok = isinstance(rep, wire.TaskReply) and rep.ok
        if not ok:
            self.keep.release(g.robot_id)  # asked again next round
        self.counters["moved_aside" if g.dock_id else "parking_moves"] += ok
        log.info(
            "robot %s to spot %s (%s): %s",
            g.robot_id,
            g.spot.spot_id,
            g.why,
            "ok" if ok else reason_of(rep),
        )


__all__ = [
    "LEVELS",
    "NO_WORK_LEVELS",
    "PARK_PREFIX",
    "CareHost",
    "Caretaker",
    "ChargeOrder",
    "GotoOrder",
    "KeepAlive",
    "RobotView",
    "baseline",
    "dock_energies",
    "nearest_first",
    "remaining_route",
]
