"""The agent's stack follower: the stack this robot is in, as its sensors say.

:class:`StackFollower` follows the composition in each ``Sensors.coupling``: a
new or changed stack is flown as one body from where it is (hold); a lost
member's rotors are dropped (goals kept); a lost leader is replaced by the next
robot id, which takes over the goals of the last allocation. It changes the
autopilot it is handed (its vehicle, its goals) and returns what changed
(:class:`FollowOutcome`) for the task desk to act on; the pure helpers here
build a leader's :class:`cobot.wire.StackAllocation` and a member's share of one.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from cobot import wire
from cobot.vehicle import Vehicle
from robot_agent.agent_core import MAX_STACK_GOALS, Array, Flight, Snapshot, StackView
from robot_agent.autopilot import Autopilot, Goal
from robot_agent.stack import (
    build_stack,
    elect_leader,
    is_anchored,
    join_commands,
    reexpress_pose,
)

log = logging.getLogger("cobot.agent")


def composition(c: wire.Coupling) -> tuple[Any, ...]:
    """What makes two couplings the same stack: id, members, kinds, links."""
    links = frozenset((ln.body_a, ln.port_a, ln.body_b, ln.port_b) for ln in c.links)
    return (c.stack_id, c.members, c.member_kinds, links)


@dataclass(frozen=True)
class FollowOutcome:
    """What one :meth:`StackFollower.follow` found.

    ``uncoupled``: the stack is gone (flying solo again); ``new_stack``: a new or
    changed composition is flown from here; ``took_over``: this robot now leads in
    place of a lost leader; ``seq_offset``: the goal numbering that carries on
    from the old leader's (None: unchanged).
    """

    view: StackView | None
    uncoupled: bool = False
    new_stack: bool = False
    took_over: bool = False
    seq_offset: int | None = None


#: The outcome of every tick flown solo.
_SOLO = FollowOutcome(None)


class StackFollower:
    """Follows the stack in the sensors (call under the flight's lock).

    Parameters
    ----------
    robot_id : this robot.
    vehicle : its own vehicle (flown again when uncoupled).
    vehicles : the member vehicles as the world describes them (robots, and
        payloads whose mass is declared).
    latest_allocation : ``(stack_id, leader)`` -> the newest allocation heard for
        that stack from that leader (a successor takes over the old leader's goals
        only: another agent's allocation for the stack does not count).
    """

    def __init__(
        self,
        robot_id: str,
        vehicle: Vehicle,
        vehicles: Callable[[], dict[str, Vehicle | None]],
        latest_allocation: Callable[[str, str], wire.StackAllocation | None],
    ) -> None:
        self.robot_id = robot_id
        self.vehicle = vehicle
        self._vehicles = vehicles
        self._latest = latest_allocation
        self.stack_changes = 0
        self.takeovers = 0
        self._same = _SOLO  # the outcome "no change" of the current view

    def follow(
        self,
        flight: Flight,
        c: wire.Coupling | None,
        alive: frozenset[str],
        seen: frozenset[str],
    ) -> FollowOutcome:
        """Follow ``c`` (this tick's coupling) with ``flight``'s autopilot; sets
        ``flight.view`` and ``flight.coupling``. ``alive``: robots whose token is
        present (this one included); ``seen``: ever seen (and not removed)."""
        flight.coupling = c
        ap = flight.autopilot
        v = flight.view
        if c is None:
            if v is None:
                return _SOLO
            # Uncoupled: back to our own body, brake to rest from where we are.
            self.stack_changes += 1
            ap.set_vehicle(self.vehicle)
            if ap.goal is not None or not ap.queued:
                ap.hold()  # (a goal accepted since the last tick is kept, as below)
            flight.view = None
            log.info("uncoupled: flying solo")
            return FollowOutcome(None, uncoupled=True)
        # A robot never seen (its token not heard yet) is given the benefit of the doubt.
        live = frozenset(r for r in c.robots() if r in alive or r not in seen)
        vehicles = self._vehicles()
        known = frozenset(m for m in c.members if vehicles.get(m) is not None)
        comp = composition(c)
        leader = elect_leader(c, live) or self.robot_id
        role = "leader" if leader == self.robot_id else "member"
        if v is None or v.comp != comp:
            model = build_stack(c, self.robot_id, vehicles, live)
            self.stack_changes += 1
            ap.set_vehicle(model.assembly, model.radius_m)
            if ap.goal is not None or not ap.queued:
                ap.hold()  # a new body: brake to rest from where it is
            # else: goals accepted since the last tick (e.g. the fleet's carry goto right
            # after the coupled event) were given for this body: kept, planned from here
            log.info("stack %s: %s, %s (leader %s)", c.stack_id, ", ".join(c.members), role, leader)
            flight.view = StackView(
                comp, c, model, live, known, leader, role, is_anchored(c), ap.effectiveness
            )
            return FollowOutcome(flight.view, new_stack=True)
        if v.live == live and v.known == known:
            if self._same.view is not v:
                self._same = FollowOutcome(v)  # once per view, not every tick
            return self._same
        model = build_stack(v.coupling, self.robot_id, vehicles, live)
        ap.set_vehicle(model.assembly, model.radius_m)  # goals kept, re-planned
        took_over, offset = False, None
        if v.role == "member" and role == "leader":
            took_over, offset = True, self._take_over(ap, v.coupling, v.leader)
        elif model.dropped != v.model.dropped:
            log.warning("stack %s: dropped %s", c.stack_id, ", ".join(model.dropped))
        flight.view = StackView(
            comp, v.coupling, model, live, known, leader, role, v.anchored, ap.effectiveness
        )
        return FollowOutcome(flight.view, took_over=took_over, seq_offset=offset)

    def _take_over(self, ap: Autopilot, coupling: wire.Coupling, old: str) -> int | None:
        """Lead the stack: carry on with the old leader's last allocation's goals in our
        own frame. Returns the goal-number offset that carries on the old leader's
        (None: no allocation of it heard)."""
        self.takeovers += 1
        last = self._latest(coupling.stack_id, old)
        ap.hold()
        goals = [] if last is None else self._goals_of(coupling, last)
        for i, goal in enumerate(goals):
            ap.goto(goal, queue=i > 0)
        log.warning(
            "leader %s gone: taking over stack %s with %d goals", old, coupling.stack_id, len(goals)
        )
        if last is None:
            return None
        # Goal numbers carry on from the old leader's.
        return last.goal_seq - ap.goal_seq - (1 if goals else 0)

    def _goals_of(self, coupling: wire.Coupling, last: wire.StackAllocation) -> list[Goal]:
        """The allocation's goals re-expressed in this robot's frame (a goal whose frame
        is not a member is skipped)."""
        goals: list[Goal] = []
        for g in last.goals:
            try:
                p, q = reexpress_pose(
                    coupling, g.frame_id, self.robot_id, g.position_m, g.quat_wxyz
                )
                goals.append(
                    Goal(
                        tuple(p.tolist()),  # type: ignore[arg-type]
                        tuple(q.tolist()),  # type: ignore[arg-type]
                        max_speed_m_s=g.max_speed_m_s,
                        tolerance_m=g.tolerance_m,
                        tolerance_rad=g.tolerance_rad,
                        hold_s=g.hold_s,
                        task_id=g.task_id,
                    )
                )
            except ValueError as exc:  # a frame that is not a member: skip that goal
                log.warning("stack goal of %s not taken over: %s", g.frame_id, exc)
        return goals


def with_stack(snap: Snapshot, view: StackView | None) -> Snapshot:
    """``snap`` with the stack role, id and mode of ``view`` (the same object if they
    did not change): the status reads the job and the snapshot together, so an
    undock reported reached never comes with the stack it left."""
    role = "none" if view is None else view.role
    sid = None if view is None else view.coupling.stack_id
    if (snap.stack_role, snap.stack_id) == (role, sid):
        return snap
    mode = None if view is None or not view.anchored else snap.mode
    if view is not None and view.role == "member":
        mode = "stacked"
    return replace(snap, stack_role=role, stack_id=sid, mode=mode)


def stack_allocation(
    leader_id: str,
    ap: Autopilot,
    tick: int,
    view: StackView,
    shares: dict[str, tuple[float, ...]],
    seq: int,
) -> wire.StackAllocation:
    """The leader's StackAllocation: every live robot's share, the goals (ours first)."""
    goals = ([ap.goal] if ap.goal is not None else []) + list(ap.queued)
    return wire.StackAllocation(
        stack_id=view.coupling.stack_id,
        tick=tick,
        leader=leader_id,
        members=tuple(wire.MemberCommands(robot_id=r, commands=u) for r, u in shares.items() if u),
        dropped=view.model.dropped,
        goals=tuple(
            wire.StackGoal(
                frame_id=leader_id,
                position_m=g.position_m,
                quat_wxyz=g.quat_wxyz,
                tolerance_m=g.tolerance_m,
                tolerance_rad=g.tolerance_rad,
                hold_s=g.hold_s,
                max_speed_m_s=g.max_speed_m_s,
                task_id=g.task_id,
            )
            for g in goals[:MAX_STACK_GOALS]
        ),
        goal_seq=seq,
    )


def member_share(
    robot_id: str, n_rotors: int, view: StackView, alloc: wire.StackAllocation
) -> tuple[Array | None, tuple[float, ...]]:
    """A member's reading of its leader's allocation: the whole stack's wrench
    (6,) in N and N m (None: a share of the wrong size, not this stack's model),
    and its own rotor commands (zeros if the allocation has none that fit)."""
    shares = {m.robot_id: m.commands for m in alloc.members}
    wrench: Array | None
    try:
        u = join_commands(view.model, shares)
        wrench = view.effectiveness @ np.clip(u, -1.0, 1.0)
    except ValueError:
        wrench = None
    own = alloc.commands_for(robot_id)
    commands = own if own is not None and len(own) == n_rotors else (0.0,) * n_rotors
    return wrench, commands
