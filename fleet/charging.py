"""Charging that never strands a robot (pure): how much energy a robot needs to reach
a dock from where it is, when it must go, which dock and when (issue 11).

**What reaching a dock costs.** From where the robot's current work ends
(``end_m``, after ``committed_j`` of it), the trip to the dock's approach point
is the bids' own route estimate (:func:`cobot.energy.estimate_route`), plus

- a *blocked approach*: ``blocked_s`` of hovering (the blocked diagnosis, the
  blocker moved aside, a new approach) at the avionics power, and a detour of
  ``detour_m`` flown rest to rest (backing off and in again, or the way to the
  other dock's side);
- a *wait in the dock's queue*: hovering (free fall, no drag: avionics only) for
  as long as the robots ahead take to charge, ``sum_k C_k (to_k - soc_k) / P_d``
  (``P_d``: what the dock stores into a battery, :func:`dock_charge_w``) plus a
  docking overhead each (reserve, align, final leg, confirm, undock, release).

With the bids' energy margin ``m``: ``need = m (E_committed + E_route + E_blocked
+ E_wait)``, and the robot's need at that dock is ``need / C + reserve_soc``
(:func:`charge_threshold`). Its **charge threshold** is the least need over the
docks plus ``charge_band_soc``: it goes to charge while it can still get in with
a blocked approach and the queue, before it is an alarm.

**Alarm.** A robot whose state of charge is within ``alarm_band_soc`` of what it
needs to reach the nearest dock *without* a queue (route and blocked approach
only) is an alarm (:func:`energy_state`): its charge goes before client work
and before the other robots' charges (:func:`plan_charging` serves alarms first,
:func:`charge_priority` is the dock task's priority). One that cannot reach any
dock even so is ``stranded``: a hulk for the recovery of the faults issue.

**Plan ahead.** :func:`plan_charging` takes a :class:`FleetSnapshot` (robots'
positions, charge, committed work; docks' approach points, power and who holds
them) and returns the per-dock queues and a :class:`ChargeSlot` per robot that
is below its threshold or will be within ``horizon_s`` (at its average draw):
alarms first, then by slack (state of charge at the end of its work minus its
threshold), each at the dock where its charge *starts* earliest among those it
can reach with the wait that slot implies.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from cobot.energy import Capability, EnergyModel, Leg, estimate_route

Vec3 = tuple[float, float, float]

#: Levels of :class:`EnergyState`, from the least to the most urgent.
LEVELS = ("ok", "soon", "charge", "alarm", "stranded")
#: Fleet task priority (wire range -1000..1000) of a charge by level.
PRIORITY = {"ok": 0, "soon": 0, "charge": 500, "alarm": 1000, "stranded": 1000}


@dataclass(frozen=True)
class ChargeParams:
    """How the fleet budgets a robot's way to a dock.

    Parameters
    ----------
    blocked_s : hovering a blocked approach costs (diagnosis, blocker moved, again), s.
    detour_m : extra distance a blocked approach flies (rest to rest), m.
    dock_overhead_s : a robot's time at a dock besides charging (reserve, align,
        final leg, confirm, undock, release), s.
    energy_margin : factor on the estimated energy (the bids' 1.25).
    reserve_soc : state of charge left on arrival after all of it.
    alarm_band_soc : alarm within this of the least a robot needs to reach a dock.
    charge_band_soc : go to charge within this of the need at the best dock (above
        the alarm band, so a robot goes before it is an alarm).
    horizon_s : plan the charge of robots that will cross their threshold this soon, s.
    draw_w : a working robot's average draw used to look ahead (avionics plus some
        thrust), W.
    charge_to_soc : what a charge fills the battery to.
    """

    blocked_s: float = 30.0
    detour_m: float = 2.0
    dock_overhead_s: float = 20.0
    energy_margin: float = 1.25
    reserve_soc: float = 0.05
    alarm_band_soc: float = 0.03
    charge_band_soc: float = 0.06
    horizon_s: float = 120.0
    draw_w: float = 15.0
    charge_to_soc: float = 0.9

    def __post_init__(self) -> None:
        for name in ("blocked_s", "detour_m", "dock_overhead_s", "horizon_s", "draw_w"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"ChargeParams.{name}: {v!r} must be a number >= 0")
        if not self.energy_margin >= 1:
            raise ValueError(f"ChargeParams.energy_margin: {self.energy_margin!r} must be >= 1")
        if self.charge_band_soc < self.alarm_band_soc:
            raise ValueError(
                f"ChargeParams.charge_band_soc: {self.charge_band_soc} is under the alarm band "
                f"{self.alarm_band_soc}"
            )
        for name in ("reserve_soc", "alarm_band_soc", "charge_band_soc", "charge_to_soc"):
            v = getattr(self, name)
            if not 0 <= v <= 1:
                raise ValueError(f"ChargeParams.{name}: {v!r} must be in [0, 1]")


@dataclass(frozen=True)
class RobotEnergy:
    """A robot in a :class:`FleetSnapshot`.

    ``mode``: ``idle``, ``busy`` (flying a task: ``committed_s`` / ``committed_j``
    still to go, ending at ``end_m``), ``charging`` (docked at ``dock_id``, to
    ``charge_to_soc``) or ``to_dock`` (on its way to / queued at ``dock_id``).
    """

    robot_id: str
    position_m: Vec3
    soc: float
    capability: Capability
    energy: EnergyModel
    mode: str = "idle"
    committed_s: float = 0.0
    committed_j: float = 0.0
    end_m: Vec3 | None = None
    dock_id: str | None = None
    charge_to_soc: float | None = None

    @property
    def start_m(self) -> Vec3:
        """Where it is free to go to a dock from (its current work's end)."""
        return self.position_m if self.end_m is None else self.end_m

    @property
    def soc_free(self) -> float:
        """State of charge once its current work is done."""
        return self.soc - self.committed_j / self.energy.capacity_j


@dataclass(frozen=True)
class DockEnergy:
    """A dock in a :class:`FleetSnapshot`: its approach point (the docking robot's
    centre at the standoff, m), the power it stores into a battery (W), whether
    its station is alive, and the robot holding its reservation."""

    dock_id: str
    approach_m: Vec3
    charge_w: float
    alive: bool = True
    holder: str | None = None


@dataclass(frozen=True)
class FleetSnapshot:
    """What the charging plan looks at: sim time (s), robots and docks."""

    time_s: float
    robots: tuple[RobotEnergy, ...]
    docks: tuple[DockEnergy, ...]

    def robot(self, robot_id: str) -> RobotEnergy:
        for r in self.robots:
            if r.robot_id == robot_id:
                return r
        raise KeyError(robot_id)


@dataclass(frozen=True)
class DockNeed:
    """What reaching ``dock_id`` costs a robot: the parts (J, without the margin), the
    wait (s), the total with the margin (J) and as a threshold state of charge."""

    dock_id: str
    route_j: float
    route_s: float
    blocked_j: float
    wait_s: float
    wait_j: float
    committed_j: float
    need_j: float
    threshold_soc: float


@dataclass(frozen=True)
class EnergyState:
    """A robot's charge level (one of :data:`LEVELS`) and why: its state of charge,
    the threshold at its best dock (queue included) and the least it needs to reach
    any dock (no queue)."""

    robot_id: str
    level: str
    soc: float
    threshold_soc: float
    least_soc: float
    dock_id: str | None
    reason: str


@dataclass(frozen=True)
class ChargeSlot:
    """A planned charge: ``robot_id`` at ``dock_id``, arriving at ``arrive_s``, charging
    from ``start_s`` to ``end_s`` (sim s), ``position`` in that dock's queue (0: next),
    the state of charge expected on arrival and whether it reaches the dock with the
    reserve (False: the best it has; an alarm)."""

    robot_id: str
    dock_id: str
    level: str
    arrive_s: float
    start_s: float
    end_s: float
    position: int
    arrive_soc: float
    reachable: bool


@dataclass(frozen=True)
class DockQueue:
    """A dock's queue: the robots in order (the holder first), when it is free again (s)."""

    dock_id: str
    robots: tuple[str, ...]
    free_at_s: float


@dataclass(frozen=True)
class ChargePlan:
    """The fleet's charging plan at ``time_s``: every robot's state, the planned slots
    (in the order they were planned: the most urgent first) and the per-dock queues."""

    time_s: float
    states: tuple[EnergyState, ...]
    slots: tuple[ChargeSlot, ...]
    queues: tuple[DockQueue, ...] = field(default=())

    def slot(self, robot_id: str) -> ChargeSlot | None:
        return next((s for s in self.slots if s.robot_id == robot_id), None)

    def state(self, robot_id: str) -> EnergyState | None:
        return next((s for s in self.states if s.robot_id == robot_id), None)


def dock_charge_w(
    rated_power_w: float,
    link_efficiency: float,
    max_charge_w: float,
    charge_efficiency: float = 1.0,
    avionics_w: float = 12.0,
) -> float:
    """Power a dock stores into a robot coupled to it directly (W): the simulator's
    chain (sim/battery.py) powers the robot first, then charges it with what is left,
    up to what the pack accepts: ``min(P_rated eta_link - P_avionics, P_max) eta_charge``."""
    return max(0.0, min(rated_power_w * link_efficiency - avionics_w, max_charge_w)) * (
        charge_efficiency
    )


def charge_time_s(soc_from: float, soc_to: float, capacity_j: float, charge_w: float) -> float:
    """Time to charge from ``soc_from`` to ``soc_to`` at ``charge_w`` (s; inf at 0 W)."""
    need = max(0.0, soc_to - soc_from) * capacity_j
    if need == 0.0:
        return 0.0
    return math.inf if charge_w <= 0 else need / charge_w


def blocked_energy_j(robot: RobotEnergy, params: ChargeParams) -> float:
    """Energy a blocked approach costs (J): ``blocked_s`` of avionics and the detour."""
    detour = estimate_route(
        robot.capability, robot.energy, (0.0, 0.0, 0.0), [Leg((params.detour_m, 0.0, 0.0))]
    )
    return robot.energy.avionics_w * params.blocked_s + (detour.energy_j if params.detour_m else 0)


def dock_need(
    robot: RobotEnergy, dock: DockEnergy, wait_s: float, params: ChargeParams
) -> DockNeed:
    """What reaching ``dock`` after ``wait_s`` (s) of queue costs ``robot`` (module docstring)."""
    trip = estimate_route(robot.capability, robot.energy, robot.start_m, [Leg(dock.approach_m)])
    blocked = blocked_energy_j(robot, params)
    wait_j = robot.energy.avionics_w * wait_s
    need = params.energy_margin * (robot.committed_j + trip.energy_j + blocked + wait_j)
    return DockNeed(
        dock.dock_id,
        trip.energy_j,
        trip.time_s,
        blocked,
        wait_s,
        wait_j,
        robot.committed_j,
        need,
        need / robot.energy.capacity_j + params.reserve_soc,
    )


def _holder_free_at_s(snap: FleetSnapshot, dock: DockEnergy, params: ChargeParams) -> float:
    """When the robot holding ``dock`` will have left it (s; now if nobody holds it)."""
    if dock.holder is None:
        return snap.time_s
    try:
        h = snap.robot(dock.holder)
    except KeyError:
        return snap.time_s + params.dock_overhead_s
    to = h.charge_to_soc if h.charge_to_soc is not None else params.charge_to_soc
    return (
        snap.time_s
        + charge_time_s(h.soc, to, h.energy.capacity_j, dock.charge_w)
        + params.dock_overhead_s
    )


def charge_threshold(
    robot: RobotEnergy,
    snap: FleetSnapshot,
    params: ChargeParams,
    free_at_s: Mapping[str, float] | None = None,
) -> tuple[DockNeed, ...]:
    """The robot's need at every live dock, least threshold first (ties by dock id),
    with the wait each dock's queue implies (``free_at_s``: dock id -> when it is
    free; default: when its holder leaves)."""
    needs = []
    for d in snap.docks:
        if not d.alive or d.holder == robot.robot_id:
            wait = 0.0
        else:
            free = (free_at_s or {}).get(d.dock_id, _holder_free_at_s(snap, d, params))
            arrive = snap.time_s + robot.committed_s
            wait = max(0.0, free - arrive)
        if d.alive:
            needs.append(dock_need(robot, d, wait, params))
    return tuple(sorted(needs, key=lambda n: (n.threshold_soc, n.dock_id)))


def energy_state(robot: RobotEnergy, snap: FleetSnapshot, params: ChargeParams) -> EnergyState:
    """The robot's level (:data:`LEVELS`): ``stranded`` (cannot reach any dock),
    ``alarm`` (within ``alarm_band_soc`` of the least it needs, no queue), ``charge``
    (at or below its threshold, queue included), ``soon`` (will be within
    ``horizon_s`` at ``draw_w``), ``ok``; ``charging`` robots are ``ok``."""
    needs = charge_threshold(robot, snap, params)
    if robot.mode == "charging" or not needs:
        why = "charging" if robot.mode == "charging" else "no live dock"
        return EnergyState(robot.robot_id, "ok", robot.soc, math.nan, math.nan, robot.dock_id, why)
    best = needs[0]
    quiet = [dock_need(robot, d, 0.0, params) for d in snap.docks if d.alive]
    least = min(quiet, key=lambda n: (n.threshold_soc, n.dock_id))
    soc = robot.soc
    look = params.draw_w * params.horizon_s / robot.energy.capacity_j
    # go while more than the alarm band is left above the need (free docks: least == best)
    threshold = best.threshold_soc + params.charge_band_soc
    if soc <= least.threshold_soc - params.reserve_soc:
        level = "stranded"
        why = f"soc {soc:.3f} cannot reach any dock (least {least.need_j:.0f} J, {least.dock_id})"
    elif soc <= least.threshold_soc + params.alarm_band_soc:
        level = "alarm"
        why = f"soc {soc:.3f} near the least it needs to reach a dock ({least.threshold_soc:.3f})"
    elif soc <= threshold:
        level = "charge"
        why = f"soc {soc:.3f} at its threshold {threshold:.3f} ({best.dock_id})"
    elif soc - look <= threshold:
        level = "soon"
        why = f"soc {soc:.3f} reaches its threshold {threshold:.3f} within the horizon"
    else:
        level, why = "ok", ""
    return EnergyState(
        robot.robot_id, level, soc, threshold, least.threshold_soc, best.dock_id, why
    )


def charge_priority(level: str) -> int:
    """The dock task's priority for a robot at ``level`` (alarms before client work)."""
    return PRIORITY[level]


def plan_charging(snap: FleetSnapshot, params: ChargeParams | None = None) -> ChargePlan:
    """The charging plan of a fleet snapshot (module docstring).

    Robots already charging or on their way (``mode`` ``charging``/``to_dock`` with a
    ``dock_id``) hold their place at the head of that dock's queue; every robot at
    level ``soon`` or worse gets a slot, alarms and stranded robots first, then by
    slack, ties by id.
    """
    p = params or ChargeParams()
    free_at = {d.dock_id: snap.time_s for d in snap.docks if d.alive}
    queues: dict[str, list[str]] = {d: [] for d in free_at}
    for d in snap.docks:
        if d.alive and d.holder is not None:
            free_at[d.dock_id] = _holder_free_at_s(snap, d, p)
            queues[d.dock_id].append(d.holder)
    states = tuple(energy_state(r, snap, p) for r in snap.robots)
    by_id = {r.robot_id: r for r in snap.robots}
    placed = {rid for q in queues.values() for rid in q}
    for r in snap.robots:  # on the way to a dock it does not hold yet: keep its place
        if r.mode == "to_dock" and r.dock_id in queues and r.robot_id not in placed:
            queues[r.dock_id].append(r.robot_id)
            placed.add(r.robot_id)
            to = r.charge_to_soc if r.charge_to_soc is not None else p.charge_to_soc
            start = max(free_at[r.dock_id], snap.time_s + r.committed_s)
            free_at[r.dock_id] = start + charge_time_s(
                r.soc_free, to, r.energy.capacity_j, _dock(snap, r.dock_id).charge_w
            )
            free_at[r.dock_id] += p.dock_overhead_s
    rank = {lvl: i for i, lvl in enumerate(LEVELS)}
    todo = [
        s
        for s in states
        if s.robot_id not in placed and rank[s.level] >= rank["soon"] and s.dock_id is not None
    ]
    todo.sort(
        key=lambda s: (
            -min(rank[s.level], rank["alarm"]),
            by_id[s.robot_id].soc_free - s.threshold_soc,
            s.robot_id,
        )
    )
    slots = []
    for s in todo:
        slot = _best_slot(by_id[s.robot_id], s.level, snap, free_at, p, queues)
        if slot is None:
            continue
        slots.append(slot)
        queues[slot.dock_id].append(slot.robot_id)
        free_at[slot.dock_id] = slot.end_s + p.dock_overhead_s
    return ChargePlan(
        snap.time_s,
        states,
        tuple(slots),
        tuple(DockQueue(d, tuple(q), free_at[d]) for d, q in sorted(queues.items())),
    )


def _dock(snap: FleetSnapshot, dock_id: str) -> DockEnergy:
    return next(d for d in snap.docks if d.dock_id == dock_id)


def _best_slot(
    robot: RobotEnergy,
    level: str,
    snap: FleetSnapshot,
    free_at: Mapping[str, float],
    p: ChargeParams,
    queues: Mapping[str, Sequence[str]],
) -> ChargeSlot | None:
    """The earliest-starting slot the robot can reach (else, the one that leaves it
    the most charge on arrival: marked unreachable)."""
    options = []
    for d in snap.docks:
        if not d.alive:
            continue
        trip = estimate_route(robot.capability, robot.energy, robot.start_m, [Leg(d.approach_m)])
        arrive = snap.time_s + robot.committed_s + trip.time_s
        start = max(arrive, free_at[d.dock_id])
        need = dock_need(robot, d, start - arrive, p)
        arrive_soc = robot.soc - need.need_j / robot.energy.capacity_j
        ok = arrive_soc >= p.reserve_soc
        to = robot.charge_to_soc if robot.charge_to_soc is not None else p.charge_to_soc
        end = start + charge_time_s(max(arrive_soc, 0.0), to, robot.energy.capacity_j, d.charge_w)
        options.append(
            (
                not ok,
                start if ok else -arrive_soc,
                d.dock_id,
                ChargeSlot(
                    robot.robot_id,
                    d.dock_id,
                    level,
                    arrive,
                    start,
                    end,
                    len(queues[d.dock_id]),
                    arrive_soc,
                    ok,
                ),
            )
        )
    if not options:
        return None
    return min(options, key=lambda o: o[:3])[3]
