"""Stacks (pure): who leads, the combined vehicle, each member's share, goals carried over.

A stack is a connected set of coupled bodies (robots, payloads, a dock) that
the simulator welds into one rigid body and describes in every member robot's
``Sensors.coupling`` (:class:`cobot.wire.Coupling`): the members sorted by id,
their kinds and the pose of each member's body frame in the body frame of
``members[0]``. From that alone, every robot of the stack computes the same
things, so no coordinator is needed:

- the leader (:func:`elect_leader`): the lowest robot id among the members whose
  agent is alive (liveliness token present);
- whether the stack is anchored (a dock is a member: the stack is held fixed);
- the combined vehicle (:func:`build_stack`) in the body frame of any member
  (the leader flies it; every member keeps it in its own frame so that it can
  take over in the same tick): combined mass, centre of mass and inertia of
  every member whose mass is known (robots' vehicles, declared payloads), all
  live robots' rotors about the combined centre of mass;
- each robot's share of the allocated commands (:func:`split_commands`) and the
  whole command vector back from the shares (:func:`join_commands`);
- a goal planned for one member's frame re-expressed for another's
  (:func:`reexpress_pose`): goals are poses of a member's body frame in the world,
  and the welds keep the members' relative poses fixed.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cobot import so3
from cobot.vehicle import Assembly, Vehicle, combine
from cobot.wire import Coupling, StackAllocation

Array = NDArray[np.float64]


def robots_of(coupling: Coupling) -> tuple[str, ...]:
    """The stack's robots, sorted by id."""
    return coupling.robots()


def is_anchored(coupling: Coupling) -> bool:
    """True when a dock is among the members (the stack is held fixed)."""
    return any(coupling.kind_of(m) == "dock" for m in coupling.members)


def elect_leader(coupling: Coupling, alive: Collection[str]) -> str | None:
    """The lowest robot id among the members that are in ``alive``; None if none is."""
    return next((r for r in robots_of(coupling) if r in alive), None)


def member_pose(coupling: Coupling, member_id: str) -> tuple[Array, Array]:
    """(position (3,), rotation (3, 3)) of a member's body frame in ``members[0]``'s frame."""
    try:
        i = coupling.members.index(member_id)
    except ValueError:
        raise ValueError(f"{member_id!r} is not a member of {coupling.stack_id}") from None
    p = np.asarray(coupling.member_position_m[i], dtype=float)
    r = so3.quat_to_rot(np.asarray(coupling.member_quat_wxyz[i], dtype=float))
    return p, r


def relative_pose(coupling: Coupling, frame_id: str, member_id: str) -> tuple[Array, Array]:
    """(position (3,), rotation (3, 3)) of ``member_id``'s body frame in ``frame_id``'s.

    ``T_frame^-1 T_member`` from the poses in ``members[0]``'s frame.
    """
    pf, rf = member_pose(coupling, frame_id)
    pm, rm = member_pose(coupling, member_id)
    return rf.T @ (pm - pf), rf.T @ rm


def reexpress_pose(
    coupling: Coupling,
    old_frame: str,
    new_frame: str,
    position_m: ArrayLike,
    quat_wxyz: ArrayLike,
) -> tuple[Array, Array]:
    """A world pose of ``old_frame``'s body frame -> the pose ``new_frame`` then has.

    Parameters
    ----------
    coupling : the stack (both frames are members).
    old_frame, new_frame : member ids.
    position_m, quat_wxyz : (3,), (4,) world pose of ``old_frame``.

    Returns
    -------
    position (3,), quaternion (4,) of ``new_frame`` in the world:
    ``p_new = p_old + R_old t``, ``R_new = R_old R_rel`` with ``(t, R_rel)`` the
    pose of ``new_frame`` in ``old_frame``'s frame.
    """
    t, r_rel = relative_pose(coupling, old_frame, new_frame)
    r_old = so3.quat_to_rot(np.asarray(quat_wxyz, dtype=float))
    p = np.asarray(position_m, dtype=float) + r_old @ t
    return p, so3.rot_to_quat(r_old @ r_rel)


def envelope_of(vehicle: Vehicle, kind: str) -> float:
    """Radius (m) of the sphere about the body origin that holds a member: a payload's
    sphere, a robot's envelope cylinder."""
    if kind == "payload":
        return float(vehicle.radius_m)
    return math.hypot(vehicle.radius_m, vehicle.height_m / 2.0)


@dataclass(frozen=True)
class StackModel:
    """A stack as one vehicle, in the body frame of ``frame_id``.

    Attributes
    ----------
    stack_id, frame_id : the stack and the member whose frame this is.
    assembly : the combined vehicle (columns: ``frame_id``'s rotors first if it is
        a live robot, then the other live robots' in id order).
    robots : the stack's robots (sorted); ``live``: those whose rotors are used;
        ``dropped``: robots left out (agent gone): their mass counts, not their rotors.
    unknown : members whose mass is not known (undeclared payloads, a robot whose
        vehicle was not described yet): left out of the model.
    anchored : a dock is a member.
    radius_m : radius of the sphere about the combined centre of mass that holds
        every known member (for the safety filter), m.
    origin_radius_m : the same about ``frame_id``'s origin, m.
    """

    stack_id: str
    frame_id: str
    assembly: Assembly
    robots: tuple[str, ...]
    live: tuple[str, ...]
    dropped: tuple[str, ...]
    unknown: tuple[str, ...]
    anchored: bool
    radius_m: float
    origin_radius_m: float

    @property
    def com_m(self) -> Array:
        """The combined centre of mass in ``frame_id``'s body frame, m."""
        return self.assembly.mass.com

    def columns_of(self, robot_id: str) -> Array:
        """Indices of ``robot_id``'s rotors among the assembly's columns."""
        return np.flatnonzero(np.array(self.assembly.rotor_owner) == robot_id)


def build_stack(
    coupling: Coupling,
    frame_id: str,
    vehicles: Mapping[str, Vehicle | None],
    live: Collection[str] | None = None,
) -> StackModel:
    """The stack of ``coupling`` as one vehicle in ``frame_id``'s body frame.

    Parameters
    ----------
    coupling : composition and relative poses (from ``Sensors.coupling``).
    frame_id : the member whose body frame the model uses (a robot of the stack).
    vehicles : member id -> its vehicle (robots; payloads only when their mass is
        declared; None or missing: unknown, left out). A dock's vehicle is not needed.
    live : robots whose rotors are used (default: every robot); the others are
        carried as mass only (``dropped``).

    Raises
    ------
    ValueError naming the member if ``frame_id`` is not a member with a known vehicle.
    """
    if frame_id not in coupling.members:
        raise ValueError(f"{frame_id!r} is not a member of {coupling.stack_id}")
    robots = robots_of(coupling)
    live_set = set(robots if live is None else live) & set(robots)
    order = [frame_id] + [m for m in coupling.members if m != frame_id]
    parts: list[tuple[Vehicle, Array, Array]] = []
    radii: list[tuple[Array, float]] = []
    unknown: list[str] = []
    for m in order:
        kind = coupling.kind_of(m)
        v = vehicles.get(m)
        if kind == "dock" or v is None:
            if kind != "dock":
                unknown.append(m)
            continue
        t, r = relative_pose(coupling, frame_id, m)
        body = replace(v, name=m)  # Assembly.rotor_owner names the member
        if kind != "robot" or m not in live_set:
            body = replace(body, rotors=())
        parts.append((body, t, so3.rot_to_quat(r)))
        radii.append((t, envelope_of(v, kind)))
    if not parts or parts[0][0].name != frame_id:
        raise ValueError(f"build_stack: the vehicle of {frame_id!r} is not known")
    assembly = combine(parts)
    com = assembly.mass.com
    radius = max(float(np.linalg.norm(t - com)) + r for t, r in radii)
    origin_radius = max(float(np.linalg.norm(t)) + r for t, r in radii)
    return StackModel(
        stack_id=coupling.stack_id,
        frame_id=frame_id,
        assembly=assembly,
        robots=robots,
        live=tuple(r for r in robots if r in live_set and vehicles.get(r) is not None),
        dropped=tuple(r for r in robots if r not in live_set),
        unknown=tuple(sorted(unknown)),
        anchored=is_anchored(coupling),
        radius_m=radius,
        origin_radius_m=origin_radius,
    )


def split_commands(model: StackModel, commands: ArrayLike) -> dict[str, tuple[float, ...]]:
    """Each live robot's share of the assembly's commands (its own rotors, in its order).

    Parameters
    ----------
    model : the stack model the commands were allocated for.
    commands : (N,) one command per assembly column.
    """
    u = np.asarray(commands, dtype=float).reshape(-1)
    owners = model.assembly.rotor_owner
    if u.shape != (len(owners),):
        raise ValueError(f"commands: expected {len(owners)} values, got {u.shape}")
    out: dict[str, list[float]] = {}
    for owner, x in zip(owners, u.tolist(), strict=True):
        out.setdefault(owner, []).append(x)
    return {r: tuple(out[r]) for r in model.live if r in out}


def join_commands(model: StackModel, shares: Mapping[str, Sequence[float]]) -> Array:
    """The assembly's command vector from the robots' shares (missing robots: 0).

    Raises
    ------
    ValueError if a share has the wrong length for its robot.
    """
    owners = model.assembly.rotor_owner
    u = np.zeros(len(owners))
    for r in set(owners):
        cols = model.columns_of(r)
        s = shares.get(r)
        if s is None:
            continue
        if len(s) != len(cols):
            raise ValueError(f"{r}: {len(s)} commands for {len(cols)} rotors")
        u[cols] = np.asarray(s, dtype=float)
    return u


__all__ = [
    "StackModel",
    "build_stack",
    "elect_leader",
    "envelope_of",
    "is_anchored",
    "join_commands",
    "member_pose",
    "reexpress_pose",
    "relative_pose",
    "robots_of",
    "split_commands",
]


def leaders_allocation(msg: StackAllocation, stack_id: str, leader: str | None) -> bool:
    """Whether ``msg`` is the allocation a member of ``stack_id`` may fly: only the
    one from the stack's elected ``leader`` (:func:`elect_leader`) counts.

    Any agent may put on ``stack/*/allocation`` (the stack ids are made at run time,
    so the router's access control cannot say who leads one); the member checks
    the claimed leader against its own election instead. The ``leader`` field is
    the sender's claim: this stops a confused or stale agent, and a rogue one only
    together with the router's per-agent keys (it cannot put on others' motors).
    """
    return leader is not None and msg.stack_id == stack_id and msg.leader == leader
