"""The planar air-bearing testbed: the same world interface on a frictionless table (pymunk).

How free-flyers are tested on the ground (Astrobee and its predecessors on granite
tables): each robot floats on an air bearing, so it moves freely in the table's plane
(x, y, yaw) and the table carries everything else. :class:`PlanarWorld` is a
:class:`sim.world.World` (same methods, same events, the same server and agents) whose
dynamics are pymunk's 2-D rigid bodies:

- The table: the module box's x-y extent, its edges as walls (pymunk segments); its
  surface is the module's floor. Bodies keep the height and the mounting they were
  added with: a body's attitude is ``Rz(yaw) q0`` for its start attitude ``q0``, so a
  Space CoBot added with body x up (``mounting = "+x"`` in a scenario) lies on its
  side with its ports facing sideways.
- Bodies: a robot or payload is a pymunk body with its mass and its inertia about the
  vertical, ``I = e_z^T R0 J R0^T e_z``; its collision shape is its envelope's
  footprint (a robot's cylinder: a circle when its axis is vertical, a rectangle
  ``height x 2 radius`` when it lies on its side; a payload's sphere: a circle).
  Docks are boxes fixed to the table (their port axis in the plane).
- Rotor forces projected: every physics step each robot's rotor wrench ``A u`` (body
  frame, :mod:`sim.forces`) is turned into the world; the in-plane force (at the
  centre of mass) and the yaw torque move the body. The out-of-plane force and the
  roll/pitch moments are carried by the table: :meth:`PlanarWorld.bearing_load`
  reports them as the bearing's load, with its limits (lift-off: the rotors lift
  more than the weight; tipping: the roll/pitch moment moves the centre of pressure
  beyond the pad, ``|M_h| > N r_pad``). A robot that passes a limit gets one
  ``bearing_limit`` event per episode (the physics stays planar).
- Coupling: the same ports, capture rule, events, stacks, batteries and docks as the
  3-D world (all of :class:`sim.world.World`'s bookkeeping is reused). Bodies welded
  together (coupled or attached) are one pymunk body (a merged body: exact, no joint
  compliance) with the planar momentum of its members: at a coupling the 3-D world's
  inelastic join, then the merge keeps the in-plane linear momentum and the angular
  momentum about the vertical to rounding. A stack with a dock is fixed to the table.
- Contacts: pymunk contacts between two bodies (walls aside) open contact episodes
  exactly as MuJoCo's do in the 3-D world (judged on the state before the period).

The MuJoCo model of the base class stays as the body table: its state arrays hold each
body's 3-D pose and twist (written from pymunk after every control period, read by
the sensors, the truth and the coupling checks) and its geometry answers the spawn
overlap test. It is never stepped.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import pymunk
import pymunk.batch as pb
from numpy.typing import ArrayLike, NDArray

from cobot import so3
from sim import coupling, forces
from sim.api import FREE_KINDS, WorldEvent
from sim.bodies import Body
from sim.config import WorldConfig
from sim.world import World

Array = NDArray[np.float64]

#: A direction this close to vertical (or to horizontal) counts as such (|cos|).
_AXIS_TOL = 1e-6
#: Collision type of the bodies' shapes (the walls keep the default 0: no contact events).
_BODY_SHAPES = 1
_STATE_FIELDS = (
    pb.BodyFields.ANGLE
    | pb.BodyFields.POSITION
    | pb.BodyFields.VELOCITY
    | pb.BodyFields.ANGULAR_VELOCITY
)
_FORCE_FIELDS = pb.BodyFields.FORCE | pb.BodyFields.TORQUE
#: Up to this many group bodies the forces are set one call each (cheaper than numpy).
_FEW_BODIES = 8


@dataclass(frozen=True)
class BearingLoad:
    """What the table carries under one body over the last control period.

    ``normal_n``: the bearing's normal force, weight minus the rotors' upward force
    (N); ``tilt_moment_nm``: the rotors' roll/pitch moment about the centre of mass
    (its horizontal part, N m), which the bearing's pressure balances;
    ``limit_nm``: the most it can, ``normal_n * bearing_pad_radius_m``;
    ``lift_off``: ``normal_n <= 0``; ``tipping``: ``tilt_moment_nm > limit_nm``.
    """

    body_id: str
    normal_n: float
    tilt_moment_nm: float
    limit_nm: float
    lift_off: bool
    tipping: bool

    @property
    def ok(self) -> bool:
        return not (self.lift_off or self.tipping)


def yaw_of(theta_rad: ArrayLike) -> Array:
    """``qz(theta) = (cos theta/2, 0, 0, sin theta/2)`` rows for angles (G,) -> (G, 4)."""
    t = np.asarray(theta_rad, dtype=float) / 2.0
    out = np.zeros((len(t), 4))
    out[:, 0], out[:, 3] = np.cos(t), np.sin(t)
    return out


class PlanarWorld(World):
    """The air-bearing table: :class:`sim.world.World`'s interface on pymunk.

    Parameters
    ----------
    config : the world's configuration; ``kind`` is ignored here (this is the
        planar world), its ``gravity_m_s2`` and ``bearing_pad_radius_m`` set the
        bearings' load and limits. ``cabin_drag`` is not modelled on the table.

    Notes
    -----
    Deterministic like the 3-D world: the same configuration and calls give the
    same states and events (the space is rebuilt in the same order after every
    structural change).
    """

    def __init__(self, config: WorldConfig | None = None) -> None:
        super().__init__(config)
        if self.config.cabin_drag is not None:
            raise ValueError("planar world: cabin_drag is not modelled on the table")
        self._space = pymunk.Space()
        self._built = -1  # the tables' structure the space was built from
        self._buf = pb.Buffer()
        self._g_load: tuple[Array, ...] | None = None  # the last period's bearing loads
        self._g_slot: dict[str, int] = {}
        self._shape_owner: dict[pymunk.Shape, str] = {}
        self._g_rows = np.zeros(0, dtype=np.intp)

    # ------------------------------------------------------------- adding

    def add_dock(self, dock_id: str, port_position_m: ArrayLike, port_axis: ArrayLike,
                 *args: object, **kw: object) -> None:  # fmt: skip
        """As :meth:`sim.world.World.add_dock`; the port axis must lie in the table's plane."""
        axis = np.asarray(port_axis, dtype=float).reshape(-1)
        if axis.shape == (3,) and abs(axis[2]) > _AXIS_TOL * max(1.0, float(np.linalg.norm(axis))):
            raise ValueError(
                f"dock {dock_id!r}: planar world: port_axis {axis.tolist()} must lie in the "
                "table's plane (z = 0)"
            )
        super().add_dock(dock_id, port_position_m, port_axis, *args, **kw)  # type: ignore[arg-type]

    def add_crew(self, body_id: str, *args: object, **kw: object) -> None:  # type: ignore[override]
        raise ValueError(f"crew {body_id!r}: planar world: there is no crew on the table")

    def _add(
        self,
        body: Body,
        position_m: ArrayLike,
        quat_wxyz: ArrayLike,
        velocity_m_s: ArrayLike,
        omega_rad_s: ArrayLike,
    ) -> None:
        what = f"{body.kind} {body.body_id!r}: planar world"
        q = np.asarray(quat_wxyz, dtype=float).reshape(-1)
        if q.shape == (4,) and np.isfinite(q).all() and np.linalg.norm(q) > 0:
            r = so3.quat_to_rot(q / np.linalg.norm(q))
            if body.shape == "cylinder" and _AXIS_TOL < abs(r[2, 2]) < 1.0 - _AXIS_TOL:
                raise ValueError(
                    f"{what}: its envelope's axis (body z) must be vertical or lie in the "
                    f"table's plane, got world {np.round(r[:, 2], 4).tolist()}"
                )
            w = np.asarray(omega_rad_s, dtype=float).reshape(-1)
            if w.shape == (3,) and np.linalg.norm(np.cross(r @ w, (0.0, 0.0, 1.0))) > 1e-9:
                raise ValueError(f"{what}: it may only turn about the vertical, omega {w.tolist()}")
        v = np.asarray(velocity_m_s, dtype=float).reshape(-1)
        if v.shape == (3,) and abs(v[2]) > 1e-12:
            raise ValueError(
                f"{what}: its velocity must lie in the table's plane, got {v.tolist()}"
            )
        super()._add(body, position_m, quat_wxyz, velocity_m_s, omega_rad_s)

    # ------------------------------------------------------------- bearings

    def bearing_load(self, body_id: str) -> BearingLoad:
        """The table's load under a robot or payload over the last control period
        (its weight alone before the first step, or in a group fixed to a dock)."""
        b = self.tables.free(body_id)
        k = self._g_slot.get(body_id) if self._g_load is not None else None
        if k is None:
            n = b.mass.mass_kg * self.config.gravity_m_s2
            return BearingLoad(body_id, n, 0.0, n * self.config.bearing_pad_radius_m, False, False)
        normal, tilt, limit, lift, tip = self._g_load
        return BearingLoad(
            body_id, float(normal[k]), float(tilt[k]), float(limit[k]), bool(lift[k]), bool(tip[k])
        )

    # ------------------------------------------------------------- the space

    def _build_space(self) -> None:
        """Rebuild the pymunk space from the state arrays: one body per welded group.

        A group's body starts at angle 0 (its frame parallel to the world's) at its
        members' centre of mass, with their in-plane linear momentum and their angular
        momentum about the vertical; each member keeps its offset, height and start
        attitude relative to it. A group with a dock is fixed to the table.
        """
        cfg = self.config
        space = pymunk.Space()
        space.iterations = 20
        self._shape_owner = {}
        lo, hi = cfg.module.min_m, cfg.module.max_m
        t = cfg.wall_thickness_m / 2.0
        corners = [(lo[0] - t, lo[1] - t), (hi[0] + t, lo[1] - t), (hi[0] + t, hi[1] + t),
                   (lo[0] - t, hi[1] + t)]  # fmt: skip
        for a, b in zip(corners, corners[1:] + corners[:1], strict=True):
            wall = pymunk.Segment(space.static_body, a, b, t)
            wall.friction, wall.elasticity = 0.0, 0.0
            space.add(wall)
        edges = [tuple(sorted(k)) for k in self.tables.ph.welds]
        grouped = coupling.components(self.tables.bodies, edges)  # type: ignore[arg-type]
        in_group = {m for g in grouped for m in g}
        groups = grouped + [(b,) for b in self.tables.bodies if b not in in_group]
        rows, gidx, local, bodies = [], [], [], []
        for g in groups:
            if any(self.tables.bodies[m].kind == "dock" for m in g):
                for m in g:
                    self._add_shapes(space, space.static_body, m, np.zeros(2))
                    if self.tables.bodies[m].kind in FREE_KINDS:
                        self.tables.ph.qvel6[self.tables.ph.row[m]] = 0.0
                continue
            free = [m for m in g if self.tables.bodies[m].kind in FREE_KINDS]
            body, centre = self._group_body(free)
            space.add(body)
            for m in free:
                self._add_shapes(space, body, m, centre)
                rows.append(self.tables.ph.row[m])
                gidx.append(len(bodies))
                local.append(self.tables.ph.qpos7[self.tables.ph.row[m], :2] - centre)
            bodies.append(body)
        space.on_collision(_BODY_SHAPES, _BODY_SHAPES, pre_solve=self._on_touch)
        self._space = space
        self._g_bodies = bodies
        self._buf.clear()
        pb.get_space_bodies(space, pb.BodyFields.BODY_ID, self._buf)
        native = list(memoryview(self._buf.int_buf()).cast("P"))
        where = {b.id: i for i, b in enumerate(bodies)}
        # native record -> group (-1: the table's static body, which pymunk lists too)
        self._native = np.array([where.get(x, -1) for x in native], dtype=np.intp)
        self._to_group = np.argsort(self._native)[int((self._native < 0).sum()) :]
        self._g_rows = np.array(rows, dtype=np.intp)
        self._g_index = np.array(gidx, dtype=np.intp)
        self._g_local = np.array(local, dtype=float).reshape(-1, 2)
        self._g_z = self.tables.ph.qpos7[self._g_rows, 2].copy()
        self._g_q0 = self.tables.ph.qpos7[self._g_rows, 3:].copy()
        self._g_rot0 = so3.quat_to_rot(self._g_q0).reshape(-1, 3, 3)
        self._g_up = self._g_rot0[:, 2, :].copy()  # R0^T e_z: the body-frame vertical
        self._g_ids = [self.tables.ph.order[k] for k in rows]
        self._g_mass = np.array([self.tables.bodies[m].mass.mass_kg for m in self._g_ids])
        old = self._g_slot
        was = getattr(self, "_g_over", np.zeros(0, dtype=bool))
        self._g_slot = {m: i for i, m in enumerate(self._g_ids)}
        # bodies past a limit stay in their episode across a rebuild
        self._g_over = np.array([m in old and bool(was[old[m]]) for m in self._g_ids], dtype=bool)
        self._g_load = None
        self._force_rec = np.zeros((len(bodies) + 1, 3))  # the last row: zeros
        # the records pymunk reads forces from, in its native order (filled in place)
        self._force_out = np.zeros((len(native), 3))
        self._wbuf = pb.Buffer()
        self._wbuf.set_float_buf(self._force_out.reshape(-1))
        self._built = self.tables.structure  # rebuilt after every recompile

    def _group_body(self, free: list[str]) -> tuple[pymunk.Body, Array]:
        """A merged pymunk body for these free bodies, and its centre (2,) in the world."""
        k = np.array([self.tables.ph.row[m] for m in free], dtype=np.intp)
        mass = np.array([self.tables.bodies[m].mass.mass_kg for m in free])
        c, v = self.tables.ph.qpos7[k, :3], self.tables.ph.qvel6[k, :3]
        rot = so3.quat_to_rot(self.tables.ph.qpos7[k, 3:]).reshape(-1, 3, 3)
        inertia = np.array([self.tables.bodies[m].mass.inertia for m in free]).reshape(-1, 3, 3)
        j_world = np.einsum("bij,bjk,blk->bil", rot, inertia, rot)
        total = float(mass.sum())
        centre = (mass[:, None] * c[:, :2]).sum(axis=0) / total
        arm = c[:, :2] - centre
        moment = float((j_world[:, 2, 2] + mass * (arm * arm).sum(axis=1)).sum())
        spin = np.einsum(
            "bij,bj->bi", j_world, np.einsum("bij,bj->bi", rot, self.tables.ph.qvel6[k, 3:])
        )
        lz = float((mass * (arm[:, 0] * v[:, 1] - arm[:, 1] * v[:, 0]) + spin[:, 2]).sum())
        body = pymunk.Body(total, moment)
        body.position = (float(centre[0]), float(centre[1]))
        body.velocity = tuple((mass[:, None] * v[:, :2]).sum(axis=0) / total)
        body.angular_velocity = lz / moment
        return body, centre

    def _add_shapes(self, space: pymunk.Space, body: pymunk.Body, m: str, centre: Array) -> None:
        """The footprint of body ``m`` on ``body`` (``centre``: its origin in the world)."""
        b = self.tables.bodies[m]
        if b.kind == "dock":
            d = self.tables.docks[m]
            axis = d.axis[:2] / np.linalg.norm(d.axis[:2])
            across = np.array([-axis[1], axis[0]]) * b.radius_m
            back = -axis * b.height_m
            p = d.position_m[:2]
            pts = [p + across, p - across, p - across + back, p + across + back]
            shape: pymunk.Shape = pymunk.Poly(body, [tuple(x - centre) for x in pts])
        else:
            k = self.tables.ph.row[m]
            rot = so3.quat_to_rot(self.tables.ph.qpos7[k, 3:])
            origin = (self.tables.ph.qpos7[k, :3] - rot @ b.com_m)[:2] - centre
            axis = rot[:2, 2]
            if b.shape == "sphere" or np.linalg.norm(axis) < _AXIS_TOL:
                shape = pymunk.Circle(body, b.radius_m, tuple(origin))
            else:  # a cylinder on its side: its footprint is a rectangle
                along = axis / np.linalg.norm(axis) * (b.height_m / 2.0)
                across = np.array([-along[1], along[0]]) / np.linalg.norm(along) * b.radius_m
                pts = [origin + along + across, origin - along + across,
                       origin - along - across, origin + along - across]  # fmt: skip
                shape = pymunk.Poly(body, [tuple(x) for x in pts])
        shape.friction, shape.elasticity = 0.0, 0.0
        shape.collision_type = _BODY_SHAPES
        self._shape_owner[shape] = m
        space.add(shape)

    def _on_touch(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: object) -> None:
        """A contact between two bodies' shapes in this physics step (before it acts)."""
        a, b = (self._shape_owner.get(s) for s in arbiter.shapes)
        if a is None or b is None or a == b:
            return
        # a new episode is judged on the state at the start of the period
        self.tables.contacts.touching(
            ((a, b),), self.tables.tick + 1, self.couplings.contact_detail
        )

    # ------------------------------------------------------------- stepping

    def _period(self, u_cmd: Array, events: list[WorldEvent]) -> None:
        """One control period on the table: pymunk steps, then the world's bookkeeping.

        Hot path: once per period (every step with motor lag) each group body's rotor
        load in its own frame; per physics step that load turned by the body's angle
        (:meth:`_apply_forces`), the step.
        """
        ph = self.tables.ph
        if self._built != self.tables.structure:
            self._build_space()
        u_cmd = self._motors(u_cmd)
        cfg = self.config
        lagged = ph.lag_gain < 1.0
        shaft = np.zeros_like(u_cmd) if lagged else None
        if not lagged:
            ph.u_rotor = u_cmd
        wf = wm = None
        loaded = False
        for _ in range(cfg.substeps):
            if lagged:
                assert shaft is not None
                ph.u_rotor = ph.u_rotor + ph.lag_gain * (u_cmd - ph.u_rotor)
                a = np.abs(ph.u_rotor)
                shaft += a * np.sqrt(a)
            if wf is None or lagged:
                wf, wm = self._rotor_world(ph.u_rotor)
                loaded = bool(len(self._g_bodies)) and bool(wf.any() or wm.any())
                if loaded:
                    self._group_loads(wf, wm)
            if loaded:
                self._apply_forces()
            self._space.step(cfg.physics_dt_s)
        self.tables.tick += 1
        self._sync()
        if wf is None:
            wf, wm = self._rotor_world(ph.u_rotor)
        assert wm is not None
        self._bearings(wf, wm, events)
        if shaft is None:
            a = np.abs(u_cmd)
            shaft = a * np.sqrt(a)
        else:
            shaft /= cfg.substeps
        self._after_period(shaft, events)

    def _rotor_world(self, u: Array) -> tuple[Array, Array]:
        """Each free member's rotor force and moment in the world at its start yaw, (K, 3)
        each: the table turns them by the group's yaw since (z parts do not change)."""
        w = forces.body_wrenches(self.tables.ph.a_com, u)[self._g_rows]
        return (np.einsum("kij,kj->ki", self._g_rot0, w[:, :3]),
                np.einsum("kij,kj->ki", self._g_rot0, w[:, 3:]))  # fmt: skip

    def _group_loads(self, wf: Array, wm: Array) -> None:
        """Each group body's rotor force and torque in its own frame, in pymunk's record
        order (the static body's rows zero): constant over a period, since a group's
        frame was the world's at build and its members turn with it."""
        n = len(self._g_bodies)
        lx, ly = self._g_local[:, 0], self._g_local[:, 1]
        local = self._force_rec[:n]
        local[:, 0] = np.bincount(self._g_index, wf[:, 0], n)
        local[:, 1] = np.bincount(self._g_index, wf[:, 1], n)
        local[:, 2] = np.bincount(self._g_index, lx * wf[:, 1] - ly * wf[:, 0] + wm[:, 2], n)
        self._local_native = self._force_rec[self._native]  # -1: the zero row
        self._few = [
            (self._g_bodies[g], (float(f[0]), float(f[1])), float(f[2]))
            for g, f in zip(self._native.tolist(), self._local_native.tolist(), strict=True)
            if g >= 0 and (f[0] or f[1] or f[2])
        ] if n <= _FEW_BODIES else None  # fmt: skip

    def _apply_forces(self) -> None:
        """Set every group body's force (at its centre of mass) and torque for this
        physics step, its own-frame load turned by its angle now (hot path: a few
        bodies one call each, more through one batch read and one batch write)."""
        if self._few is not None:
            for body, f, t in self._few:
                body.apply_force_at_local_point(f)
                body.torque = t
            return
        buf = self._buf
        buf.clear()
        pb.get_space_bodies(self._space, pb.BodyFields.ANGLE, buf)
        theta = np.frombuffer(buf.float_buf(), dtype=np.float64)
        c, s = np.cos(theta), np.sin(theta)
        local, out = self._local_native, self._force_out
        out[:, 0] = c * local[:, 0] - s * local[:, 1]
        out[:, 1] = s * local[:, 0] + c * local[:, 1]
        out[:, 2] = local[:, 2]
        pb.set_space_bodies(self._space, _FORCE_FIELDS, self._wbuf)

    def _sync(self) -> None:
        """Write the group bodies' state into the members' 3-D state rows."""
        if not len(self._g_rows):
            return
        buf = self._buf
        buf.clear()
        pb.get_space_bodies(self._space, _STATE_FIELDS, buf)
        rec = np.frombuffer(buf.float_buf(), dtype=np.float64).reshape(-1, 6)
        rec = rec[self._to_group][self._g_index]  # per member: th, x, y, vx, vy, w
        th, w = rec[:, 0], rec[:, 5]
        c, s = np.cos(th), np.sin(th)
        lx, ly = self._g_local[:, 0], self._g_local[:, 1]
        ax, ay = c * lx - s * ly, s * lx + c * ly
        k = self._g_rows
        q7, v6 = self.tables.ph.qpos7, self.tables.ph.qvel6
        q7[k, 0], q7[k, 1], q7[k, 2] = rec[:, 1] + ax, rec[:, 2] + ay, self._g_z
        q7[k, 3:] = so3.quat_mul(yaw_of(th), self._g_q0)
        v6[k, 0], v6[k, 1], v6[k, 2] = rec[:, 3] - w * ay, rec[:, 4] + w * ax, 0.0
        v6[k, 3:] = w[:, None] * self._g_up
        # the mirror's frames for the coupling check's broad phase
        mujoco.mj_kinematics(self.tables.ph.model, self.tables.ph.data)

    def _bearings(self, wf: Array, wm: Array, events: list[WorldEvent]) -> None:
        """Each member's bearing load from its rotors and weight (kept as arrays, read
        by :meth:`bearing_load`); one ``bearing_limit`` event when a body passes a limit."""
        g, pad = self.config.gravity_m_s2, self.config.bearing_pad_radius_m
        normal = self._g_mass * g - wf[:, 2]
        tilt = np.hypot(wm[:, 0], wm[:, 1])  # unchanged by the yaw since the start
        limit = np.maximum(normal, 0.0) * pad
        lift, tip = normal <= 0.0, tilt > limit + 1e-12
        over = lift | tip
        for i in np.flatnonzero(over & ~self._g_over):
            detail: dict[str, object] = {
                "normal_n": float(normal[i]),
                "tilt_moment_nm": float(tilt[i]),
                "limit_nm": float(limit[i]),
                "lift_off": bool(lift[i]),
                "tipping": bool(tip[i]),
            }
            events.append(self.tables.event("bearing_limit", (self._g_ids[i],), detail))
        self._g_over = over
        self._g_load = (normal, tilt, limit, lift, tip)


def table_height_m(config: WorldConfig) -> float:
    """The table's surface: the module's floor (m)."""
    return float(config.module.min_m[2])


def resting_height_m(radius_m: float, height_m: float, up_is_axis: bool) -> float:
    """Height of a cylinder's centre above the table: half its height standing on its
    end (``up_is_axis``), its radius lying on its side (m)."""
    return height_m / 2.0 if up_is_axis else radius_m
