"""A robot's bid for a fleet task (pure): when it could finish, and whether its
battery can cover it.

The fleet manager asks every candidate robot ``TaskRequest(op="bid",
task=TaskSpec)`` with the route it planned for that robot (``route_m``, per leg
a speed cap, a carried load and a hold at its end; ``duration_s`` at the last
waypoint; ``docks_m``: where the robot could charge afterwards). The agent
answers :func:`bid_reply` of :func:`bid`:

- **Time.** Each leg is a rest-to-rest move along the straight line, flown as
  the autopilot's reference flies it (robot_agent.trajectory): bang-coast-bang
  under ``a = margin F_max / (m + load)`` (``F_max``: the force the vehicle has
  in every direction, :func:`cobot.attainable.analyse`; ``margin`` 0.5 as the
  autopilot's reference) and the speed cap ``v`` (the autopilot's 0.5 m/s or the
  leg's lower one)::

      D <= v^2 / a:  T = 2 sqrt(D / a)               (triangle)
      D >  v^2 / a:  T = D / v + v / a               (trapezoid)

  plus ``settle_s`` per waypoint (the autopilot's reach criterion holds the goal
  0.5 s) and the leg's hold. The time the robot has already committed to
  (:class:`QueueState`) comes first, and the route starts where that ends.
  Attitude changes run alongside the translation and are not counted.
- **Energy** (the simulator's battery model, docs/ARCHITECTURE.md): avionics
  ``P_avionics`` (12 W) all the time, plus rotor power while accelerating or
  braking: ``P = sum_i P_rated |u_i|^1.5 / eta`` with ``u = A^+ [F; 0]`` for the
  force ``F = (m + load) a`` along the worst of the body axes (conservative);
  coasting and holding need no thrust in free fall without drag.
- **Decline** when ``soc - margin_E (E_queue + E_task + E_dock) / E_capacity <
  reserve_soc``, where ``E_dock`` is the trip from the end of the task to the
  nearest of ``docks_m``. A ``dock`` task is the trip to the dock itself: it is
  declined only when the battery cannot reach it at all.

- **A stack** (:class:`StackBidding`, :func:`bid_stack`): its leader bids for
  the whole stack, with the combined vehicle it flies (robot_agent.stack: mass
  of every robot and declared payload, every live robot's rotors about the
  combined centre of mass). ``F_max`` is the combined matrix's
  (:func:`cobot.attainable.analyse`, any rank-6 ``6 x N``): two bare Space
  CoBots top to bottom have twice one's force for twice its mass, so the same
  time; a declared payload only adds mass. Power: the stack allocates
  ``u = A^+ w`` over all live rotors and each robot drives its own columns, so
  each battery pays only its rotors' ``sum P_rated |u_i|^1.5 / eta`` (two bare
  robots: ``2^-1.5`` of the solo figure each), plus its own avionics. The
  leader's battery is checked with its share; every other live robot whose
  state of charge is given is checked with its own, and any that cannot cover
  its share declines the bid (naming it). The agent gives the members' states
  of charge from its last full ``describe`` (after every coupling event), an
  upper bound off a dock; a member of unknown charge is not checked (counted
  in ``members_unknown``).

The cost is the estimated completion time from now (``eta_s``): lower wins.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cobot import wire
from cobot.attainable import analyse
from cobot.energy import (
    Capability,
    EnergyModel,
    Leg,
    _power_coeff_w,
    estimate_route,
    legs_of,
)
from cobot.motion import REFERENCE_MAX_SPEED_M_S, REFERENCE_TRAJECTORY_MARGIN
from cobot.motion import move_time_s as move_time_s
from cobot.vehicle import Assembly

Array = NDArray[np.float64]


@dataclass(frozen=True)
class BidParams:
    """How a bid is estimated.

    Parameters
    ----------
    trajectory_margin : share of ``F_max`` the reference uses (the autopilot's 0.5).
    max_speed_m_s : the reference's cruise speed cap (the autopilot's 0.5 m/s).
    settle_s : time inside tolerance before a goal counts as reached (0.5 s).
    reserve_soc : state of charge that must be left after the task and the trip
        to the nearest dock.
    energy_margin : factor on the estimated energy (model error, feedback effort).
    """

    trajectory_margin: float = REFERENCE_TRAJECTORY_MARGIN
    max_speed_m_s: float = REFERENCE_MAX_SPEED_M_S
    settle_s: float = 0.5
    reserve_soc: float = 0.15
    energy_margin: float = 1.25

    def __post_init__(self) -> None:
        if not 0 < self.trajectory_margin <= 1:
            raise ValueError(f"trajectory_margin: {self.trajectory_margin} is not in (0, 1]")
        if not self.max_speed_m_s > 0:
            raise ValueError(f"max_speed_m_s: {self.max_speed_m_s} is not > 0")
        if not (self.settle_s >= 0 and 0 <= self.reserve_soc < 1 and self.energy_margin >= 1):
            raise ValueError("settle_s >= 0, reserve_soc in [0, 1), energy_margin >= 1 required")


@dataclass(frozen=True)
class QueueState:
    """What the robot has committed to already: ``time_s`` until free, ``energy_j``
    it will use, ``end_m`` where it will be (None: where it is now)."""

    time_s: float = 0.0
    energy_j: float = 0.0
    end_m: tuple[float, float, float] | None = None

    @staticmethod
    def of(
        cap: Capability,
        energy: EnergyModel,
        position_m: ArrayLike,
        legs: Sequence[Leg],
        params: BidParams,
    ) -> QueueState:
        """What flying ``legs`` from ``position_m`` (m) commits the robot to (nothing
        when there are none)."""
        if not legs:
            return QueueState()
        r = estimate_route(cap, energy, position_m, legs, 0.0, params)
        return QueueState(r.time_s, r.energy_j, r.end_m)


@dataclass(frozen=True)
class Bid:
    """A bid: ``ok`` with ``cost_s`` (= ``eta_s``, completion time from now), or a
    decline with its ``reason``; the energy (J, with the margin) and the state
    of charge expected after the task and the trip to the nearest dock."""

    ok: bool
    cost_s: float
    eta_s: float
    energy_j: float
    soc_after: float | None
    reason: str = ""
    detail: dict[str, object] = field(default_factory=dict)


def bid(
    cap: Capability,
    energy: EnergyModel,
    task: wire.TaskSpec,
    position_m: ArrayLike,
    battery_soc: float | None,
    queue: QueueState | None = None,
    params: BidParams | None = None,
) -> Bid:
    """This robot's bid for ``task`` from ``position_m`` with ``battery_soc``.

    A robot that does not know its state of charge (None) bids on time alone.
    """
    p = params or BidParams()
    q = queue or QueueState()
    start = np.asarray(position_m if q.end_m is None else q.end_m, dtype=float)
    route = estimate_route(
        cap, energy, start, legs_of(task), task.duration_s or 0.0, p, task.max_speed_m_s
    )
    eta = q.time_s + route.time_s
    # The trip to the nearest dock afterwards (a dock task ends at one).
    e_dock, t_dock = 0.0, 0.0
    docks = () if task.kind == "dock" else (task.docks_m or ())
    if docks:
        trips = [
            estimate_route(cap, energy, route.end_m, [Leg(tuple(d))], 0.0, p)  # type: ignore[arg-type]
            for d in docks
        ]
        nearest = min(trips, key=lambda r: r.energy_j)
        e_dock, t_dock = nearest.energy_j, nearest.time_s
    need = p.energy_margin * (q.energy_j + route.energy_j + e_dock)
    detail: dict[str, object] = {
        "route_s": route.time_s,
        "queue_s": q.time_s,
        "dock_trip_s": t_dock,
        "energy_j": need,
    }
    if battery_soc is None:
        return Bid(True, eta, eta, need, None, "battery unknown: bid on time only", detail)
    after = battery_soc - need / energy.capacity_j
    floor = 0.0 if task.kind == "dock" else p.reserve_soc
    if after < floor:
        what = "reach the dock" if task.kind == "dock" else "the task, the trip to a dock"
        reason = (
            f"battery: soc {battery_soc:.3f} cannot cover {what} ({need:.0f} J with margin) "
            f"and keep {floor:.2f} in reserve (would be left with {after:.3f})"
        )
        return Bid(False, eta, eta, need, after, reason, detail)
    return Bid(True, eta, eta, need, after, "", detail)


@dataclass(frozen=True)
class StackBidding:
    """What a stack's leader bids with: one :class:`Capability` per live robot (built
    once per membership by :meth:`of`).

    Every robot's capability has the stack's total mass and the ``F_max`` of the
    combined matrix (so the same time for all); its ``power_coeff_w`` is what that
    robot's own battery pays, its rotors' share of ``u = A^+ [F; 0]``.

    Attributes
    ----------
    stack_id, leader_id : the stack and the robot that bids (flies it).
    capabilities : live robot id -> its capability in the stack (leader included).
    energies : live robot id -> its battery model.
    n_members : bodies in the stack (robots, payloads, counted or not).
    """

    stack_id: str
    leader_id: str
    capabilities: Mapping[str, Capability]
    energies: Mapping[str, EnergyModel]
    n_members: int

    @property
    def leader(self) -> Capability:
        return self.capabilities[self.leader_id]

    @property
    def robots(self) -> tuple[str, ...]:
        """The live robots, the leader first, then by id."""
        others = sorted(r for r in self.capabilities if r != self.leader_id)
        return (self.leader_id, *others)

    @staticmethod
    def of(
        stack_id: str,
        leader_id: str,
        assembly: Assembly,
        energies: Mapping[str, EnergyModel],
        n_members: int | None = None,
    ) -> StackBidding:
        """From the combined vehicle the leader flies (:class:`cobot.vehicle.Assembly`:
        mass of every robot and declared payload, every live robot's rotors about the
        combined centre of mass, ``rotor_owner`` naming each column's robot).

        Parameters
        ----------
        stack_id, leader_id : the stack and its leader (must own rotor columns).
        assembly : the stack as one vehicle (:attr:`robot_agent.stack.StackModel.assembly`).
        energies : each live robot's battery model (missing: the defaults).
        n_members : bodies in the stack (default: the assembly's members).

        Raises
        ------
        ValueError if the combined matrix is not of rank 6 or the leader has no rotors.
        """
        owners = np.array(assembly.rotor_owner)
        if leader_id not in assembly.rotor_owner:
            raise ValueError(f"stack {stack_id}: the leader {leader_id!r} has no rotors in it")
        a = assembly.effectiveness()
        att = analyse(a)  # once: the facets of a 6 x 6k matrix are the costly part
        if not att.holonomic:
            raise ValueError(f"stack {stack_id}: {att.message}")
        pinv = np.linalg.pinv(a)
        mass = float(assembly.mass.mass_kg)
        caps: dict[str, Capability] = {}
        used: dict[str, EnergyModel] = {}
        for r in dict.fromkeys(assembly.rotor_owner):  # first-seen order
            e = energies.get(r) or EnergyModel()
            rows = pinv[np.flatnonzero(owners == r)]
            caps[r] = Capability(mass, float(att.F_max), _power_coeff_w(rows, e))
            used[r] = e
        n = len(assembly.members) if n_members is None else n_members
        return StackBidding(stack_id, leader_id, caps, used, n)

    def describe(self) -> str:
        """``stack S (N robots, M members, X kg)`` for a reply's reason."""
        lead = self.leader
        return (
            f"stack {self.stack_id} ({len(self.capabilities)} robots, {self.n_members} members,"
            f" {lead.mass_kg:.1f} kg)"
        )


def bid_stack(
    sb: StackBidding,
    task: wire.TaskSpec,
    position_m: ArrayLike,
    battery_soc: Mapping[str, float | None],
    queue_legs: Sequence[Leg] = (),
    params: BidParams | None = None,
) -> Bid:
    """A stack's bid, by its leader: the time of the whole stack, every battery checked.

    Parameters
    ----------
    sb : the stack's capabilities (:meth:`StackBidding.of`).
    task : the fleet's task with the route planned for the leader.
    position_m : (3,) the leader's position, m.
    battery_soc : robot id -> its state of charge (missing or None: not known, its
        battery is not checked; the leader's unknown: the bid is on time alone).
    queue_legs : what the stack still flies before the task (its goals).
    params : estimation parameters.

    Returns
    -------
    The leader's :func:`bid` with the leader's capability (the stack's mass and
    ``F_max``, its own rotors' power), declined when any robot's battery cannot
    cover its own share of the queue, the task and the trip to a dock with the
    reserve (reason names the robot). ``detail`` adds ``stack_id``,
    ``stack_robots``, ``stack_members``, ``stack_mass_kg``, ``stack_force_max_n``,
    ``members_checked``, ``members_unknown`` and ``member_soc_after_min``.
    """
    p = params or BidParams()
    out: Bid | None = None
    checked, unknown = 0, 0
    worst: float | None = None
    decline: Bid | None = None
    for r in sb.robots:
        cap, energy = sb.capabilities[r], sb.energies[r]
        soc = battery_soc.get(r)
        queue = QueueState.of(cap, energy, position_m, queue_legs, p)
        b = bid(cap, energy, task, position_m, soc, queue, p)
        if r == sb.leader_id:
            out = b
            if not b.ok:
                decline = b
            continue
        if soc is None:
            unknown += 1
            continue
        checked += 1
        assert b.soc_after is not None
        worst = b.soc_after if worst is None else min(worst, b.soc_after)
        if not b.ok and decline is None:
            decline = replace(b, reason=f"member {r}'s {b.reason}")
    assert out is not None
    lead = sb.leader
    detail = {
        **out.detail,
        "stack_id": sb.stack_id,
        "stack_robots": len(sb.capabilities),
        "stack_members": sb.n_members,
        "stack_mass_kg": lead.mass_kg,
        "stack_force_max_n": lead.force_max_n,
        "members_checked": checked,
        "members_unknown": unknown,
    }
    if worst is not None:
        detail["member_soc_after_min"] = worst
    base = decline or out
    reason = sb.describe() + (f": {base.reason}" if base.reason else "")
    return replace(out, ok=decline is None, reason=reason, detail=detail)


def bid_reply(robot_id: str, task_id: str | None, b: Bid) -> wire.TaskReply:
    """The :class:`cobot.wire.TaskReply` of a bid (``cost`` = ``eta_s``; a decline
    is ``ok = false`` with the reason)."""
    detail = {k: v for k, v in b.detail.items() if isinstance(v, (int, float, str, bool))}
    if b.soc_after is not None:
        detail["soc_after"] = b.soc_after
    return wire.TaskReply(
        ok=b.ok,
        reason=b.reason[: wire.MAX_STR_LEN],
        robot_id=robot_id,
        task_id=task_id,
        cost=b.cost_s,
        eta_s=b.eta_s,
        detail=detail,
    )
