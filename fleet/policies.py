"""Allocation and charging policies as pure functions over a fleet snapshot, so that
the fleet's own and a baseline can be run side by side (benchmarks/long_day.py).

A :class:`Policy` has two decisions:

- ``assign(snapshot, offers) -> robot id | None``: who takes a task, given each
  free candidate's :class:`Offer` (the route the fleet planned for it,
  :func:`fleet.plan.route_for`, as legs and a dwell);
- ``charge(snapshot) -> tuple[ChargeOrder, ...]``: who goes to charge, where, with
  what priority.

:data:`FLEET` is this fleet: the earliest estimated finish among the robots
whose battery covers the task *and* still reaches a dock afterwards with a
blocked approach and the queue (:func:`fleet.charging.dock_need` with the task
as committed work), and the charging plan of :func:`fleet.charging.plan_charging`
(robots at level ``charge`` or worse, at the dock and in the queue it plans).
:data:`BASELINE` is the simple one: the nearest idle robot above a fixed
threshold, and a robot under that threshold to the nearest free dock.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np

from cobot.energy import Leg, estimate_route
from fleet.charging import ChargeParams, FleetSnapshot, charge_priority, dock_need, plan_charging

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class Offer:
    """A task as planned for one robot: its legs, the dwell at the end (s), and the
    task's first point (m; where "nearest" is measured to)."""

    robot_id: str
    legs: tuple[Leg, ...]
    dwell_s: float
    first_m: Vec3


@dataclass(frozen=True)
class ChargeOrder:
    """Send ``robot_id`` to ``dock_id`` (queue behind its holder if busy) at ``priority``."""

    robot_id: str
    dock_id: str
    priority: int = 0


@dataclass(frozen=True)
class Policy:
    """A named pair of decisions (see the module docstring)."""

    name: str
    assign: Callable[[FleetSnapshot, Mapping[str, Offer]], str | None]
    charge: Callable[[FleetSnapshot], tuple[ChargeOrder, ...]]


def unaffordable(
    snap: FleetSnapshot, offer: Offer, params: ChargeParams | None = None
) -> tuple[str | None, float]:
    """Why ``offer``'s robot cannot afford the task and still reach a dock after it
    with a blocked approach (:func:`fleet.charging.dock_need`, the task as committed
    work; None: it can), and its estimated finish (s from now).

    Raises
    ------
    KeyError
        The robot is not in the snapshot.
    """
    p = params or ChargeParams()
    r = snap.robot(offer.robot_id)
    est = estimate_route(r.capability, r.energy, r.start_m, offer.legs, offer.dwell_s)
    eta = r.committed_s + est.time_s
    after = replace(r, committed_j=r.committed_j + est.energy_j, committed_s=eta, end_m=est.end_m)
    live = [d for d in snap.docks if d.alive]
    if not live:
        return None, eta
    need = min((dock_need(after, d, 0.0, p) for d in live), key=lambda n: n.threshold_soc)
    if r.soc < need.threshold_soc:
        why = (
            f"cannot afford it: soc {r.soc:.3f} < {need.threshold_soc:.3f} for the task "
            f"({est.energy_j:.0f} J) and {need.dock_id} after it"
        )
        return why, eta
    return None, eta


def fleet_assign(
    snap: FleetSnapshot, offers: Mapping[str, Offer], params: ChargeParams | None = None
) -> str | None:
    """The earliest finish among the robots that can afford the task and a dock after."""
    best: tuple[float, str] | None = None
    for rid, o in sorted(offers.items()):
        why, eta = unaffordable(snap, o, params)
        if why is not None:
            continue
        if best is None or (eta, rid) < best:
            best = (eta, rid)
    return None if best is None else best[1]


def fleet_charge(
    snap: FleetSnapshot, params: ChargeParams | None = None
) -> tuple[ChargeOrder, ...]:
    """Orders for the robots :func:`fleet.charging.plan_charging` says must go now."""
    plan = plan_charging(snap, params)
    out = []
    for s in plan.slots:
        if s.level in ("charge", "alarm", "stranded"):
            out.append(ChargeOrder(s.robot_id, s.dock_id, charge_priority(s.level)))
    return tuple(out)


def nearest_idle_assign(
    snap: FleetSnapshot, offers: Mapping[str, Offer], charge_below: float = 0.3
) -> str | None:
    """The idle candidate nearest the task's first point, above ``charge_below``."""
    best: tuple[float, str] | None = None
    for rid, o in sorted(offers.items()):
        r = snap.robot(rid)
        if r.mode != "idle" or r.soc < charge_below:
            continue
        d = float(np.linalg.norm(np.subtract(o.first_m, r.position_m)))
        if best is None or (d, rid) < best:
            best = (d, rid)
    return None if best is None else best[1]


def threshold_charge(snap: FleetSnapshot, charge_below: float = 0.3) -> tuple[ChargeOrder, ...]:
    """An idle robot under ``charge_below`` to the nearest dock nobody holds (none free:
    no order, it asks again later)."""
    taken = {d.dock_id for d in snap.docks if d.holder is not None}
    out = []
    for r in sorted(snap.robots, key=lambda r: r.robot_id):
        if r.mode != "idle" or r.soc >= charge_below:
            continue
        free = [d for d in snap.docks if d.alive and d.dock_id not in taken]
        if not free:
            continue
        d = min(free, key=lambda d: (math.dist(d.approach_m, r.position_m), d.dock_id))
        taken.add(d.dock_id)
        out.append(ChargeOrder(r.robot_id, d.dock_id))
    return tuple(out)


FLEET = Policy("fleet", fleet_assign, fleet_charge)
BASELINE = Policy("baseline", nearest_idle_assign, threshold_charge)
POLICIES: Sequence[Policy] = (FLEET, BASELINE)
