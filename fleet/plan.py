"""How the fleet turns a task into what robots bid on and fly (pure).

* :func:`route_for` plans, for one candidate robot, the route of a task as a
  :class:`cobot.wire.TaskSpec` (waypoints with per-leg speed cap, carried load
  and hold; the dwell at the end; the dock approach points for the trip to a
  charger afterwards): what the robot's bid (:mod:`robot_agent.bidding`)
  estimates.
* :func:`steps_for` decomposes a task into the primitives the manager sends as
  ``robot/<id>/task`` requests, one after the other:

  ================  ===================================================================
  ``goto``          ``goto`` the pose
  ``hold``          ``hold``, then wait ``duration_s`` of the robot's sim time
  ``telepresence``  ``track``: ``goto`` the standoff point facing the target with the
                    screen axis; once reached, keep facing it (re-sent when a body
                    target moves) for ``duration_s``; then ``hold``
  ``transport``     ``dock`` to the payload's grip port, ``carry`` (``goto`` the pose
                    that puts the payload at its destination), ``undock`` from it
  ``dock``          ``reserve`` the station, ``dock``; with ``charge_to_soc``:
                    ``charge`` (wait for the state of charge), ``undock``, ``release``
  ``undock``        ``undock``, ``release`` whatever dock the robot held
  ================  ===================================================================

Geometry: a robot mates its port with a target port when its port sits on the
target's port point with the axes opposed; its approach point is the same pose
``standoff`` further out along the target's port axis. Facing: the rotation that
takes the body's screen axis onto the direction to the target, with the body z
axis as close to the world's z as the direction allows.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import ArrayLike

from cobot import so3, wire
from cobot.scenario import ModuleBox
from cobot.vehicle import Port, space_cobot

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
IDENTITY: Quat = (1.0, 0.0, 0.0, 0.0)

#: The agents' docking defaults (robot_agent): approach standoff and last-leg speed.
DOCK_STANDOFF_M = 0.5
DOCK_APPROACH_SPEED_M_S = 0.05
#: Time a bid counts for aligning at the approach point and confirming the coupling.
DOCK_ALIGN_S = 2.0
DOCK_CONFIRM_S = 1.0
UNDOCK_S = 2.0
_DEFAULT = space_cobot("robot")


@dataclass(frozen=True)
class BodyState:
    """A body as the fleet last saw it (world frame): kind ``robot``, ``payload``,
    ``dock`` or ``other``; envelope, declared mass (None: not declared), ports in
    its body frame, and for robots the screen axis (body frame)."""

    body_id: str
    kind: str
    position_m: Vec3
    quat_wxyz: Quat = IDENTITY
    radius_m: float = _DEFAULT.radius_m
    height_m: float = _DEFAULT.height_m
    mass_kg: float | None = None
    ports: tuple[Port, ...] = ()
    screen_axis: Vec3 = (1.0, 0.0, 0.0)

    def port(self, name: str) -> Port | None:
        return next((p for p in self.ports if p.name == name), None)


@dataclass(frozen=True)
class DockState:
    """A dock: its port (world frame, axis pointing into the module), whether its
    station is alive, and what it last said (state, reservation holder)."""

    dock_id: str
    port_position_m: Vec3
    port_axis: Vec3
    alive: bool = False
    state: str = "free"
    reserved_by: str | None = None


@dataclass(frozen=True)
class Picture:
    """What the fleet knows of the world now."""

    module: ModuleBox = field(default_factory=ModuleBox)
    bodies: Mapping[str, BodyState] = field(default_factory=dict)
    docks: Mapping[str, DockState] = field(default_factory=dict)

    def robot(self, robot_id: str) -> BodyState:
        """The robot (a default-sized one at the module's centre if never seen)."""
        b = self.bodies.get(robot_id)
        return b if b is not None else BodyState(robot_id, "robot", self.module.centre_m)


# ---------------------------------------------------------------------------
# Geometry
# ---------------------------------------------------------------------------


def _unit(v: ArrayLike) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    n = float(np.linalg.norm(a))
    if n < 1e-12:
        raise ValueError("zero-length direction")
    return a / n


def _frame(a: np.ndarray, up: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Orthonormal columns (a, u, a x u), u the part of ``up`` perpendicular to ``a``."""
    u = up - a * float(a @ up)
    if np.linalg.norm(u) < 1e-6:
        u = fallback - a * float(a @ fallback)
    u = u / np.linalg.norm(u)
    return np.column_stack([a, u, np.cross(a, u)])


def facing_quat(
    body_axis: ArrayLike, direction_m: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)
) -> Quat:
    """The attitude (body-to-world quaternion) that points ``body_axis`` (body frame)
    along ``direction_m`` (world frame), keeping body z as near world ``up`` as it can.
    """
    a_b = _unit(body_axis)
    d_w = _unit(direction_m)
    body = _frame(a_b, np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
    world = _frame(d_w, _unit(up), np.array([1.0, 0.0, 0.0]))
    r = world @ body.T
    return tuple(map(float, so3.rot_to_quat(r)))  # type: ignore[return-value]


def port_in_world(body: BodyState, port: Port) -> tuple[np.ndarray, np.ndarray]:
    """``(point, axis)`` of a body's port in the world frame."""
    r = so3.quat_to_rot(body.quat_wxyz)
    return (
        np.asarray(body.position_m) + r @ np.asarray(port.position_m),
        r @ np.asarray(port.axis),
    )


def mate_pose(
    target_point_m: ArrayLike, target_axis: ArrayLike, own_port: Port, standoff_m: float = 0.0
) -> tuple[Vec3, Quat]:
    """The robot pose (centre, attitude) that puts ``own_port`` on the target port's
    axis ``standoff_m`` out from its point, with the two axes opposed."""
    axis = _unit(target_axis)
    q = facing_quat(own_port.axis, -axis)
    r = so3.quat_to_rot(q)
    centre = (
        np.asarray(target_point_m, float) + axis * standoff_m - r @ np.asarray(own_port.position_m)
    )
    return tuple(map(float, centre)), q  # type: ignore[return-value]


def standoff_point(
    target_m: ArrayLike,
    standoff_m: float,
    from_m: ArrayLike,
    module: ModuleBox,
    margin_m: float,
) -> Vec3:
    """Where to stand ``standoff_m`` from ``target_m``: on the side the robot comes
    from (``from_m``) if that is inside the module with ``margin_m``, else towards
    the module's centre, else along the first axis that fits; clamped into the
    module as a last resort."""
    t = np.asarray(target_m, dtype=float)
    tries: list[np.ndarray] = []
    for d in (np.asarray(from_m, float) - t, np.asarray(module.centre_m) - t):
        if np.linalg.norm(d) > 1e-9:
            tries.append(d / np.linalg.norm(d))
    tries += [s * e for e in np.eye(3) for s in (1.0, -1.0)]
    for d in tries:
        p = t + standoff_m * d
        if module.contains(p, margin_m):
            return tuple(map(float, p))  # type: ignore[return-value]
    lo = np.asarray(module.min_m) + margin_m
    hi = np.asarray(module.max_m) - margin_m
    return tuple(map(float, np.clip(t + standoff_m * tries[0], lo, hi)))  # type: ignore[return-value]


def robot_margin_m(robot: BodyState) -> float:
    """How far inside the walls the robot's centre stays: half its envelope's diagonal."""
    return 0.5 * math.hypot(2.0 * robot.radius_m, robot.height_m)


def own_dock_port(robot: BodyState) -> Port:
    """The robot's port used to dock (its "bottom", else its first, else a nominal one)."""
    return (
        robot.port("bottom")
        or (robot.ports[0] if robot.ports else None)
        or Port("bottom", (0.0, 0.0, -robot.height_m / 2), (0.0, 0.0, -1.0))
    )


def target_port(body: BodyState, name: str) -> tuple[np.ndarray, np.ndarray]:
    """World point and axis of ``body``'s port ``name`` (a payload without it: the
    top of its sphere, axis +z)."""
    p = body.port(name)
    if p is None:
        p = Port(name, (0.0, 0.0, body.radius_m), (0.0, 0.0, 1.0))
    return port_in_world(body, p)


def carry_goal(
    robot_now: BodyState,
    payload_now: BodyState,
    destination_m: ArrayLike,
    destination_quat_wxyz: ArrayLike | None,
) -> tuple[Vec3, Quat]:
    """The robot's goal that brings the payload it holds to its destination.

    The robot and the payload are welded: the robot's pose relative to the
    payload stays what it is now, so ``T_robot_goal = T_dest T_payload^-1 T_robot``.
    Without a destination attitude the payload keeps its current one.
    """
    rp = so3.quat_to_rot(payload_now.quat_wxyz)
    rr = so3.quat_to_rot(robot_now.quat_wxyz)
    rel_p = rp.T @ (np.asarray(robot_now.position_m) - np.asarray(payload_now.position_m))
    rel_r = rp.T @ rr
    rd = rp if destination_quat_wxyz is None else so3.quat_to_rot(destination_quat_wxyz)
    pos = np.asarray(destination_m, float) + rd @ rel_p
    return tuple(map(float, pos)), tuple(map(float, so3.rot_to_quat(rd @ rel_r)))  # type: ignore[return-value]


# ---------------------------------------------------------------------------
# Docks
# ---------------------------------------------------------------------------


def dock_usable(dock: DockState, robot_id: str) -> bool:
    """A dock a robot may go to: its station alive, free or reserved by this robot."""
    if not dock.alive:
        return False
    if dock.reserved_by is not None:
        return dock.reserved_by == robot_id
    return dock.state == "free"


def nearest_dock(picture: Picture, robot_id: str, from_m: ArrayLike) -> DockState | None:
    """The nearest usable dock from ``from_m`` (ties by id), or None."""
    p = np.asarray(from_m, dtype=float)
    usable = [d for d in picture.docks.values() if dock_usable(d, robot_id)]
    if not usable:
        return None
    return min(
        usable, key=lambda d: (float(np.linalg.norm(np.asarray(d.port_position_m) - p)), d.dock_id)
    )


def dock_approach_points(picture: Picture, robot: BodyState) -> tuple[Vec3, ...]:
    """The approach point of every dock with a live station (for a bid's trip home)."""
    port = own_dock_port(robot)
    return tuple(
        mate_pose(d.port_position_m, d.port_axis, port, DOCK_STANDOFF_M)[0]
        for d in sorted(picture.docks.values(), key=lambda d: d.dock_id)
        if d.alive
    )


# ---------------------------------------------------------------------------
# Steps
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Step:
    """One primitive of a task. ``op``: goto, hold, track, reserve, dock, charge,
    carry, undock, release (see the module docstring)."""

    op: str
    position_m: Vec3 | None = None
    quat_wxyz: Quat | None = None
    target_id: str | None = None
    target_port: str | None = None
    target_m: Vec3 | None = None
    standoff_m: float | None = None
    duration_s: float | None = None
    soc: float | None = None
    max_speed_m_s: float | None = None

    def to_json(self) -> dict[str, object]:
        return {
            k: (list(v) if isinstance(v, tuple) else v)
            for k, v in self.__dict__.items()
            if v is not None
        }

    @staticmethod
    def from_json(d: Mapping[str, object]) -> Step:
        kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()}  # type: ignore[arg-type]
        return Step(**kw)  # type: ignore[arg-type]


def steps_for(body: wire.FleetTaskBody, dock_id: str | None = None) -> list[Step]:
    """The primitives of a validated task (``dock_id``: the station chosen for a
    dock task, when it said "nearest")."""
    v = body.max_speed_m_s
    k = body.kind
    if k == "goto":
        return [Step("goto", body.position_m, body.quat_wxyz, max_speed_m_s=v)]  # type: ignore[arg-type]
    if k == "hold":
        return [Step("hold", duration_s=body.duration_s or 0.0)]
    if k == "telepresence":
        return [
            Step(
                "track",
                target_id=body.target_id,
                target_m=body.target_m,  # type: ignore[arg-type]
                standoff_m=body.standoff_m or 1.0,
                duration_s=body.duration_s or 0.0,
                max_speed_m_s=v,
            ),
            Step("hold"),
        ]
    if k == "transport":
        return [
            Step("dock", target_id=body.payload_id, target_port="grip"),
            Step(
                "carry",
                body.destination_m,  # type: ignore[arg-type]
                body.destination_quat_wxyz,  # type: ignore[arg-type]
                target_id=body.payload_id,
                max_speed_m_s=v,
            ),
            Step("undock", target_id=body.payload_id),
        ]
    if k == "dock":
        d = dock_id or body.dock_id
        steps = [Step("reserve", target_id=d), Step("dock", target_id=d, target_port="dock")]
        if body.charge_to_soc is not None:
            steps += [
                Step("charge", target_id=d, soc=body.charge_to_soc),
                Step("undock", target_id=d),
                Step("release", target_id=d),
            ]
        return steps
    if k == "undock":
        return [Step("undock"), Step("release")]
    raise ValueError(f"kind: {k!r} has no steps")


# ---------------------------------------------------------------------------
# What a robot bids on
# ---------------------------------------------------------------------------


@dataclass
class _Route:
    points: list[Vec3] = field(default_factory=list)
    speed: list[float] = field(default_factory=list)
    load: list[float] = field(default_factory=list)
    hold: list[float] = field(default_factory=list)

    def add(
        self, p: Sequence[float], speed: float = 0.0, load: float = 0.0, hold: float = 0.0
    ) -> None:
        self.points.append(tuple(map(float, p)))  # type: ignore[arg-type]
        self.speed.append(speed)
        self.load.append(load)
        self.hold.append(hold)


def telepresence_pose(
    picture: Picture, robot: BodyState, target_m: ArrayLike, standoff_m: float
) -> tuple[Vec3, Quat]:
    """Standoff point and attitude facing the target with the robot's screen axis."""
    p = standoff_point(
        target_m, standoff_m, robot.position_m, picture.module, robot_margin_m(robot)
    )
    d = np.asarray(target_m, float) - np.asarray(p)
    q = robot.quat_wxyz if np.linalg.norm(d) < 1e-9 else facing_quat(robot.screen_axis, d)
    return p, q


def target_point(picture: Picture, body: wire.FleetTaskBody) -> Vec3 | None:
    """Where a telepresence target is now (None: a body the fleet has not seen)."""
    if body.target_m is not None:
        return body.target_m  # type: ignore[return-value]
    b = picture.bodies.get(body.target_id or "")
    return None if b is None else b.position_m


def route_for(
    body: wire.FleetTaskBody,
    task_id: str,
    picture: Picture,
    robot_id: str,
    dock_id: str | None = None,
) -> wire.TaskSpec:
    """The :class:`cobot.wire.TaskSpec` robot ``robot_id`` bids on for this task."""
    robot = picture.robot(robot_id)
    r = _Route()
    dwell = 0.0
    k = body.kind
    port = own_dock_port(robot)
    payload_id = None
    if k == "goto":
        r.add(body.position_m)  # type: ignore[arg-type]
    elif k == "hold":
        dwell = body.duration_s or 0.0
    elif k == "telepresence":
        t = target_point(picture, body)
        if t is not None:
            r.add(telepresence_pose(picture, robot, t, body.standoff_m or 1.0)[0])
        dwell = body.duration_s or 0.0
    elif k == "transport":
        payload_id = body.payload_id
        pay = picture.bodies.get(body.payload_id or "")
        if pay is not None:
            point, axis = target_port(pay, "grip")
            r.add(mate_pose(point, axis, port, DOCK_STANDOFF_M)[0], hold=DOCK_ALIGN_S)
            contact, q = mate_pose(point, axis, port, 0.0)
            r.add(contact, speed=DOCK_APPROACH_SPEED_M_S, hold=DOCK_CONFIRM_S)
            held = replace(robot, position_m=contact, quat_wxyz=q)
            goal, _ = carry_goal(held, pay, body.destination_m, body.destination_quat_wxyz)  # type: ignore[arg-type]
            r.add(goal, load=pay.mass_kg or 0.0, hold=UNDOCK_S)
        else:
            r.add(body.destination_m, hold=UNDOCK_S)  # type: ignore[arg-type]
    elif k == "dock":
        d = picture.docks.get(dock_id or body.dock_id or "")
        if d is None:
            d = nearest_dock(picture, robot_id, robot.position_m)
        if d is not None:
            r.add(
                mate_pose(d.port_position_m, d.port_axis, port, DOCK_STANDOFF_M)[0],
                hold=DOCK_ALIGN_S,
            )
            r.add(
                mate_pose(d.port_position_m, d.port_axis, port, 0.0)[0],
                speed=DOCK_APPROACH_SPEED_M_S,
                hold=DOCK_CONFIRM_S,
            )
    elif k == "undock":
        dwell = UNDOCK_S
    n = len(r.points)
    return wire.TaskSpec(
        task_id=task_id,
        kind=k,
        position_m=body.position_m,
        quat_wxyz=body.quat_wxyz,
        payload_id=payload_id,
        destination_m=body.destination_m,
        destination_quat_wxyz=body.destination_quat_wxyz,
        duration_s=dwell,
        max_speed_m_s=body.max_speed_m_s,
        priority=body.priority,
        route_m=tuple(r.points) if n else None,
        leg_max_speed_m_s=tuple(r.speed) if n else None,
        leg_load_kg=tuple(r.load) if n else None,
        leg_hold_s=tuple(r.hold) if n else None,
        docks_m=dock_approach_points(picture, robot) or None,
        target_id=body.target_id,
    )
