"""The world's bodies: their records, and the checks and builders of every ``add_*``.

Pure: each builder validates its arguments (a ``ValueError`` naming the field)
and returns the records the world then puts into MuJoCo. Nothing here touches
the physics.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cobot import so3
from cobot.path import path_state
from cobot.scenario import ID_RE
from cobot.state import RigidBodyState
from cobot.validators import fraction, nonneg, positive, unit
from cobot.validators import vector as vec
from cobot.vec3 import V3
from cobot.vehicle import MassProperties, Port, Vehicle
from sim import battery, coupling, mjcf
from sim.api import DOCK_PORT, PAYLOAD_PORT, BodyInfo, SensedObstacle
from sim.config import ModuleBox, WorldConfig

Array = NDArray[np.float64]

#: A body may start at most this far inside another body or a wall (m).
SPAWN_PENETRATION_TOL_M = 1e-6
#: A dock's box: half its side across the port axis, and its depth behind the port (m).
DOCK_HALF_WIDTH_M = 0.15
DOCK_DEPTH_M = 0.1
#: The mass a dock's description carries (it never moves; only for its Vehicle).
DOCK_NOMINAL_MASS_KG = 20.0
#: Vehicle ``extra`` keys that override the world's battery parameters for one robot.
BATTERY_EXTRA_KEYS = {
    "battery_capacity_wh": "capacity_wh",
    "avionics_w": "avionics_w",
    "motor_efficiency": "motor_efficiency",
    "max_charge_w": "max_charge_w",
    "charge_efficiency": "charge_efficiency",
    "rotor_rated_power_w": "rotor_rated_power_w",
}


@dataclass
class Body:
    """One body of the world (any kind) and its MuJoCo addresses."""

    body_id: str
    kind: str
    mass: MassProperties
    shape: str
    radius_m: float
    height_m: float
    vehicle: Vehicle | None = None
    com_m: Array = dataclasses.field(default_factory=lambda: np.zeros(3))  # in the body frame
    ports: tuple[Port, ...] = ()
    mass_declared: bool = True
    battery: battery.BatteryParams | None = None
    initial_soc: float = 1.0
    # MuJoCo addresses, refreshed after every recompile
    bid: int = -1
    qadr: int = -1
    dadr: int = -1


@dataclass
class DockFrame:
    """A dock's fixed frame: the port (origin), z along its outward axis; armed or not."""

    position_m: Array
    quat_wxyz: Array
    axis: Array
    armed: bool = True


@dataclass(frozen=True)
class DockSpec:
    """A checked ``add_dock``: its body, frame and electrical figures, its box."""

    body: Body
    frame: DockFrame
    rated_power_w: float
    link_efficiency: float
    power_on: bool
    half_width_m: float
    depth_m: float


@dataclass
class Crew:
    """A crew member's path (:func:`cobot.path.path_state`) and its mocap index."""

    times_s: tuple[float, ...]
    points_m: tuple[V3, ...]
    loop: bool
    mocap: int = -1
    max_speed_m_s: float = 0.0

    def at(self, t_s: float) -> tuple[V3, V3]:
        """Position (3,) m and velocity (3,) m/s at sim time ``t_s``."""
        return path_state(self.times_s, self.points_m, self.loop, t_s)


def sense_crew(
    ids: Sequence[str],
    p_robots: Array,
    crew_ids: Sequence[str],
    crew: Sequence[Crew],
    radius_m: Sequence[float],
    t_s: float,
    cfg: WorldConfig,
) -> dict[str, tuple[SensedObstacle, ...]]:
    """The crew members each robot senses at ``t_s``: those whose sphere comes within
    ``cfg.obstacle_range_m`` of the robot's centre ``p_robots`` (R, 3), nearest first
    (ties in ``crew_ids`` order), at most ``cfg.max_obstacles``; only robots that
    sense any. Ground truth of the crew (path point and velocity)."""
    at = [c.at(t_s) for c in crew]
    p_c = np.array([a[0] for a in at])
    radius = np.array(radius_m)
    rel = p_c[None, :, :] - p_robots[:, None, :]
    gap = np.sqrt((rel * rel).sum(axis=2)) - radius[None, :]  # (R, C)
    out: dict[str, tuple[SensedObstacle, ...]] = {}
    for i in np.flatnonzero(gap.min(axis=1) <= cfg.obstacle_range_m):
        near = np.flatnonzero(gap[i] <= cfg.obstacle_range_m)
        order = near[np.argsort(gap[i, near], kind="stable")][: cfg.max_obstacles]
        out[ids[i]] = tuple(
            SensedObstacle(
                crew_ids[j],
                np.array(at[j][0]),
                np.array(at[j][1]),
                float(radius[j]),
                float(gap[i, j]),
            )
            for j in order
        )
    return out


def body_info(b: Body, attached_to: tuple[str, ...]) -> BodyInfo:
    """The description of a body (``attached_to``: the bodies welded to it)."""
    return BodyInfo(
        b.body_id,
        b.kind,
        b.mass.mass_kg,
        b.shape,
        b.radius_m,
        b.height_m,
        0 if b.vehicle is None else b.vehicle.n_rotors,
        attached_to,
        tuple(p.name for p in b.ports),
        b.mass_declared,
    )


def start_state(
    body: Body, state: tuple[ArrayLike, ArrayLike, ArrayLike, ArrayLike], module: ModuleBox
) -> RigidBodyState:
    """A new free body's checked start state from ``(position, velocity, quat, omega)``:
    a ValueError naming the body for a bad pose or an envelope outside ``module``."""
    what = f"{body.kind} {body.body_id!r}"
    try:
        s = RigidBodyState(*state)
    except ValueError as exc:
        raise ValueError(f"{what}: {exc}") from None
    ext = mjcf.envelope_half_extents(body.shape, body.radius_m, body.height_m, s.rotation)
    lo, hi = np.asarray(module.min_m), np.asarray(module.max_m)
    if np.any(s.position_m - ext < lo) or np.any(s.position_m + ext > hi):
        raise ValueError(
            f"{what}: its envelope at {s.position_m.tolist()} (half-extents "
            f"{np.round(ext, 3).tolist()} m) reaches outside the module "
            f"{list(module.min_m)}..{list(module.max_m)}"
        )
    return s


def robot_body(
    robot_id: str, vehicle: Vehicle, base: battery.BatteryParams, battery_soc: float
) -> Body:
    """The record of ``add_robot`` (its battery: ``base`` with the vehicle's overrides)."""
    if not isinstance(vehicle, Vehicle):
        raise ValueError(f"robot {robot_id!r}: vehicle must be a cobot.vehicle.Vehicle")
    soc = fraction(battery_soc, f"robot {robot_id!r}: battery_soc")
    try:
        params = battery_of(base, vehicle)
        ports = tuple(checked_port(p) for p in vehicle.ports)
    except ValueError as exc:
        raise ValueError(f"robot {robot_id!r}: {exc}") from None
    return Body(
        robot_id,
        "robot",
        vehicle.mass,
        "cylinder",
        vehicle.radius_m,
        vehicle.height_m,
        vehicle,
        vehicle.mass.com,
        ports,
        battery=params,
        initial_soc=soc,
    )


def payload_body(
    body_id: str,
    mass_kg: float,
    radius_m: float,
    port_position_m: ArrayLike | None,
    port_axis: ArrayLike,
    mass_declared: bool,
) -> Body:
    """The record of ``add_payload``: a uniform solid sphere with the port ``grip``."""
    try:
        r = positive(radius_m, "radius_m")
        mass = MassProperties.solid_sphere(float(mass_kg), r)
        pos = (0.0, 0.0, r) if port_position_m is None else port_position_m
        port = checked_port(Port(PAYLOAD_PORT, pos, port_axis))  # type: ignore[arg-type]
        if not isinstance(mass_declared, bool):
            raise ValueError(f"mass_declared must be true or false, got {mass_declared!r}")
    except (TypeError, ValueError) as exc:
        raise ValueError(f"payload {body_id!r}: {exc}") from None
    return Body(
        body_id, "payload", mass, "sphere", r, 2.0 * r, ports=(port,), mass_declared=mass_declared
    )


def dock_spec(
    dock_id: str,
    port_position_m: ArrayLike,
    port_axis: ArrayLike,
    rated_power_w: float,
    link_efficiency: float,
    power_on: bool,
    half_width_m: float,
    depth_m: float,
) -> DockSpec:
    """The checked ``add_dock`` (its box inside the module: :func:`check_dock_box`)."""
    what = f"dock {dock_id!r}"
    try:
        pos = vec(port_position_m, 3, "port_position_m")
        axis = unit(port_axis, "port_axis")
        rated = nonneg(rated_power_w, "rated_power_w")
        eff = positive(link_efficiency, "link_efficiency")
        if eff > 1:
            raise ValueError(f"link_efficiency must be in (0, 1], got {link_efficiency!r}")
        hw = positive(half_width_m, "half_width_m")
        depth = positive(depth_m, "depth_m")
        if not isinstance(power_on, bool):
            raise ValueError(f"power_on must be true or false, got {power_on!r}")
    except ValueError as exc:
        raise ValueError(f"{what}: {exc}") from None
    quat = coupling.axis_quat(axis)
    mass = MassProperties(
        DOCK_NOMINAL_MASS_KG,
        (0.0, 0.0, -depth / 2.0),
        box_inertia(DOCK_NOMINAL_MASS_KG, hw, depth),
    )
    body = Body(
        dock_id, "dock", mass, "box", hw, depth, ports=(Port(DOCK_PORT, (0, 0, 0), (0, 0, 1)),)
    )
    return DockSpec(body, DockFrame(pos, quat, axis), rated, eff, power_on, hw, depth)


def check_dock_box(spec: DockSpec, module: ModuleBox) -> None:
    """Raise a ValueError naming the dock if its box reaches outside ``module``."""
    hw, depth, pos = spec.half_width_m, spec.depth_m, spec.frame.position_m
    rot = so3.quat_to_rot(spec.frame.quat_wxyz)
    corners = np.array([[x, y, z] for x in (-hw, hw) for y in (-hw, hw) for z in (0, -depth)])
    world_corners = pos + corners @ rot.T
    lo, hi = np.asarray(module.min_m), np.asarray(module.max_m)
    tol = SPAWN_PENETRATION_TOL_M
    if np.any(world_corners < lo - tol) or np.any(world_corners > hi + tol):
        raise ValueError(
            f"dock {spec.body.body_id!r}: its box behind the port at {pos.tolist()} reaches "
            f"outside the module {list(module.min_m)}..{list(module.max_m)}"
        )


def crew_body(
    body_id: str, radius_m: float, path: Sequence[Sequence[object]], loop: bool
) -> tuple[Body, Crew]:
    """The checked ``add_crew``: its body (a nominal mass: it is moved, never pushed)
    and its path (inside the module: :func:`check_crew_path`)."""
    what = f"crew {body_id!r}"
    try:
        r = positive(radius_m, "radius_m")
        times, points = parse_path(path)
        if not isinstance(loop, bool):
            raise ValueError(f"loop must be true or false, got {loop!r}")
        if loop and (len(times) < 2 or times[-1] <= times[0]):
            raise ValueError("loop needs at least two points at different times")
    except ValueError as exc:
        raise ValueError(f"{what}: {exc}") from None
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1) / np.diff(times)
    crew = Crew(
        tuple(times.tolist()),
        tuple(tuple(p) for p in points.tolist()),  # type: ignore[misc]
        loop,
        max_speed_m_s=float(steps.max(initial=0.0)),
    )
    mass = MassProperties.solid_sphere(1.0, r)
    return Body(body_id, "crew", mass, "sphere", r, 2.0 * r), crew


def check_crew_path(body: Body, crew: Crew, module: ModuleBox) -> None:
    """Raise a ValueError naming the crew member if a point's sphere is outside ``module``."""
    r, points = body.radius_m, np.array(crew.points_m)
    lo, hi = np.asarray(module.min_m), np.asarray(module.max_m)
    bad = np.flatnonzero(np.any((points - r < lo) | (points + r > hi), axis=1))
    if len(bad):
        raise ValueError(
            f"crew {body.body_id!r}: path[{int(bad[0])}] at {points[bad[0]].tolist()} puts its "
            f"sphere (radius {r} m) outside the module"
        )


def checked_port(p: Port) -> Port:
    """A port with a finite position and a unit axis (normalised), else a ValueError."""
    if not isinstance(p, Port) or not isinstance(p.name, str) or not ID_RE.match(p.name):
        raise ValueError(f"port {getattr(p, 'name', p)!r}: name must be an id")
    pos = vec(p.position_m, 3, f"port {p.name!r} position_m")
    axis = unit(p.axis, f"port {p.name!r} axis")
    return Port(p.name, tuple(map(float, pos)), tuple(map(float, axis)))  # type: ignore[arg-type]


def battery_of(base: battery.BatteryParams, vehicle: Vehicle) -> battery.BatteryParams:
    """The world's battery parameters with the vehicle's ``extra`` overrides."""
    over = {f: vehicle.extra[k] for k, f in BATTERY_EXTRA_KEYS.items() if k in vehicle.extra}
    return dataclasses.replace(base, **over) if over else base


def box_inertia(
    mass_kg: float, half_width_m: float, depth_m: float
) -> tuple[tuple[float, ...], ...]:
    """Inertia of a uniform box ``2w x 2w x depth`` about its centre (kg m^2)."""
    a, c = 2.0 * half_width_m, depth_m
    ixx = mass_kg * (a * a + c * c) / 12.0
    izz = mass_kg * (2.0 * a * a) / 12.0
    return ((ixx, 0.0, 0.0), (0.0, ixx, 0.0), (0.0, 0.0, izz))


def parse_path(path: object) -> tuple[Array, Array]:
    """Times (K,) and points (K, 3) of a crew path (see :meth:`World.add_crew`)."""
    if isinstance(path, (str, bytes)) or not isinstance(path, Sequence) or not path:
        raise ValueError(f"path must be a non-empty list of points, got {path!r}")
    times, points = [], []
    for i, item in enumerate(path):
        if isinstance(item, Sequence) and len(item) == 2:
            t, p = item[0], vec(item[1], 3, f"path[{i}] position")
        elif isinstance(item, Sequence) and len(item) == 4:
            t, p = item[0], vec(item[1:], 3, f"path[{i}] position")
        else:
            raise ValueError(
                f"path[{i}]: expected (t_s, x, y, z) or (t_s, (x, y, z)), got {item!r}"
            )
        tv = nonneg(t, f"path[{i}] t_s")
        if times and tv <= times[-1]:
            raise ValueError(f"path[{i}] t_s: times must increase, got {tv} after {times[-1]}")
        times.append(tv)
        points.append(p)
    return np.array(times), np.array(points)
