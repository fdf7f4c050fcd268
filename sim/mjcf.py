"""Building the MuJoCo model of the module with :class:`mujoco.MjSpec`.

The model is edited at run time (bodies join and leave, welds come and go)
through the spec and ``spec.recompile(model, data)``, which keeps the state of
everything that stays. Names in the model: a body is named by its id (ids
are ``[A-Za-z0-9_-]``), walls ``wall:<face>``, welds and contact exclusions
``weld:<a>:<b>``. Robots and payloads are free bodies; docks are static bodies
(no joint: fixed in the module), crew members mocap bodies (moved by the world
along their path, pushed by nothing); all are children of the world body.
"""

from __future__ import annotations

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from cobot import so3
from cobot.vehicle import MassProperties
from sim.config import WorldConfig

Array = NDArray[np.float64]

WALL_RGBA = (0.75, 0.78, 0.8, 0.15)
ROBOT_RGBA = (0.2, 0.45, 0.9, 1.0)
PAYLOAD_RGBA = (0.9, 0.55, 0.1, 1.0)
DOCK_RGBA = (0.2, 0.7, 0.3, 1.0)
CREW_RGBA = (0.85, 0.3, 0.3, 0.6)


def module_spec(config: WorldConfig) -> mujoco.MjSpec:
    """The empty module: six wall boxes around the interior, zero gravity, Euler steps.

    The walls are boxes ``wall_thickness_m`` thick just outside the interior box,
    overlapping at the edges so no corner is open. The semi-implicit Euler
    integrator is the one that allows ``mj_step1`` / ``mj_step2``, between which
    the world writes forces computed from the current pose.
    """
    spec = mujoco.MjSpec()
    spec.modelname = "space_cobot_module"
    spec.option.gravity = [0.0, 0.0, 0.0]
    spec.option.timestep = config.physics_dt_s
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_EULER
    lo = np.asarray(config.module.min_m, dtype=float)
    hi = np.asarray(config.module.max_m, dtype=float)
    t = config.wall_thickness_m
    centre = (lo + hi) / 2.0
    half_outer = (hi - lo) / 2.0 + t
    for axis, name in enumerate("xyz"):
        for side, bound in (("-", lo[axis] - t / 2.0), ("+", hi[axis] + t / 2.0)):
            pos = centre.copy()
            pos[axis] = bound
            size = half_outer.copy()
            size[axis] = t / 2.0
            spec.worldbody.add_geom(
                name=f"wall:{side}{name}",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=size.tolist(),
                pos=pos.tolist(),
                rgba=list(WALL_RGBA),
            )
    return spec


def add_free_body(
    spec: mujoco.MjSpec,
    name: str,
    mass: MassProperties,
    shape: str,
    radius_m: float,
    height_m: float,
    position_m: ArrayLike,
    quat_wxyz: ArrayLike,
) -> mujoco.MjsBody:
    """A free rigid body with the given inertia and one collision geom.

    The model's body frame sits at the centre of mass, axes parallel to the
    vehicle's body frame; ``position_m`` is where the centre of mass is. So the
    free joint's generalised forces are exactly the wrench about the centre of
    mass (force in world axes, moment in body axes), and momentum is carried by
    the joint's own velocity. The inertia is set explicitly (mass and full
    tensor about the centre of mass); the geom adds no mass. ``shape`` is
    "cylinder" (axis along body z, centred at the vehicle's origin, i.e. at
    ``-com`` in the model's frame) or "sphere" (likewise).
    """
    body = spec.worldbody.add_body(
        name=name, pos=list(map(float, position_m)), quat=list(map(float, quat_wxyz))
    )
    body.add_freejoint(name=name)
    j = mass.inertia
    body.explicitinertial = True
    body.mass = mass.mass_kg
    body.ipos = [0.0, 0.0, 0.0]
    body.fullinertia = [j[0, 0], j[1, 1], j[2, 2], j[0, 1], j[0, 2], j[1, 2]]
    if shape == "cylinder":
        geom_type, rgba = mujoco.mjtGeom.mjGEOM_CYLINDER, ROBOT_RGBA
        size = [radius_m, height_m / 2.0, 0.0]
    elif shape == "sphere":
        geom_type, rgba = mujoco.mjtGeom.mjGEOM_SPHERE, PAYLOAD_RGBA
        size = [radius_m, 0.0, 0.0]
    else:
        raise ValueError(f"shape must be 'cylinder' or 'sphere', got {shape!r}")
    body.add_geom(
        name=name,
        type=geom_type,
        size=size,
        pos=(-mass.com).tolist(),
        rgba=list(rgba),
        mass=0.0,
        density=0.0,
    )
    return body


def add_static_box(
    spec: mujoco.MjSpec,
    name: str,
    position_m: ArrayLike,
    quat_wxyz: ArrayLike,
    half_size_m: ArrayLike,
    box_offset_m: ArrayLike,
) -> mujoco.MjsBody:
    """A body fixed in the module (no joint) with one box geom.

    The body's frame is at ``position_m`` / ``quat_wxyz``; the box of half-sizes
    ``half_size_m`` is centred at ``box_offset_m`` in that frame. It collides with
    free and mocap bodies, not with the walls (both are fixed: MuJoCo skips the
    pair). Its mass plays no part (it never moves).
    """
    body = spec.worldbody.add_body(
        name=name, pos=list(map(float, position_m)), quat=list(map(float, quat_wxyz))
    )
    body.add_geom(
        name=name,
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=list(map(float, half_size_m)),
        pos=list(map(float, box_offset_m)),
        rgba=list(DOCK_RGBA),
        mass=0.0,
        density=0.0,
    )
    return body


def add_mocap_sphere(
    spec: mujoco.MjSpec, name: str, radius_m: float, position_m: ArrayLike
) -> mujoco.MjsBody:
    """A kinematic sphere: a mocap body the world moves along a path.

    Free bodies bounce off it; nothing moves it (infinite mass, as far as the
    contacts are concerned).
    """
    body = spec.worldbody.add_body(name=name, pos=list(map(float, position_m)), mocap=True)
    body.add_geom(
        name=name,
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        size=[float(radius_m), 0.0, 0.0],
        rgba=list(CREW_RGBA),
        mass=0.0,
        density=0.0,
    )
    return body


def envelope_half_extents(
    shape: str, radius_m: float, height_m: float, rotation: ArrayLike
) -> Array:
    """Half-extents (3,) along the world axes of a body's envelope at an attitude.

    A cylinder of radius ``r`` and height ``h`` whose axis is the unit vector
    ``a`` reaches ``h/2 |a_k| + r sqrt(1 - a_k^2)`` along world axis ``k``.
    """
    if shape == "sphere":
        return np.full(3, float(radius_m))
    a = np.asarray(rotation, dtype=float)[:, 2]
    return height_m / 2.0 * np.abs(a) + radius_m * np.sqrt(np.clip(1.0 - a * a, 0.0, 1.0))


def weld_data(
    position_a_m: ArrayLike, quat_a: ArrayLike, position_b_m: ArrayLike, quat_b: ArrayLike
) -> Array:
    """``eq_data`` of a weld holding body b at its current pose relative to body a.

    Poses are the bodies' MuJoCo frames (a free body's is at its centre of mass;
    a dock's is its port).

    Layout (MuJoCo): anchor (3, in b's frame; zero: b's origin), b's origin in
    a's frame (3), b's orientation relative to a (4), torque scale (1), and
    MuJoCo's own trailing entries.
    """
    ra = so3.quat_to_rot(quat_a)
    rel_pos = ra.T @ (np.asarray(position_b_m, float) - np.asarray(position_a_m, float))
    qa = np.asarray(quat_a, dtype=float)
    conj = qa * np.array([1.0, -1.0, -1.0, -1.0])
    rel_quat = so3.quat_mul(conj, np.asarray(quat_b, dtype=float))
    data = np.zeros(mujoco.mjNEQDATA)
    data[3:6] = rel_pos
    data[6:10] = rel_quat / np.linalg.norm(rel_quat)
    data[10] = 1.0
    return data


def add_weld(
    spec: mujoco.MjSpec, name: str, body_a: str, body_b: str, data: Array, dt_s: float
) -> None:
    """An active weld between two bodies plus a contact exclusion between them.

    The weld's time constant is the stiffest MuJoCo keeps stable, ``2 dt``,
    critically damped, with a high impedance: the pair moves as one rigid
    body up to a sub-millimetre compliance under the robot's forces.
    """
    eq = spec.add_equality(
        name=name,
        type=mujoco.mjtEq.mjEQ_WELD,
        objtype=mujoco.mjtObj.mjOBJ_BODY,
        name1=body_a,
        name2=body_b,
    )
    eq.data = data
    eq.active = True
    eq.solref = [2.0 * dt_s, 1.0]
    eq.solimp = [0.99, 0.999, 0.001, 0.5, 2.0]
    spec.add_exclude(name=name, bodyname1=body_a, bodyname2=body_b)
