"""MuJoCo's side of the world: the spec, model and data, the free bodies' rows, welds,
and the physics of one control period.

:class:`Physics` knows bodies only as :class:`sim.bodies.Body` records and rows:
the ``k``-th free body in MuJoCo's body order owns ``qpos[7k : 7k + 7]`` and
``qvel[6k : 6k + 6]`` (views :attr:`Physics.qpos7`, :attr:`Physics.qvel6`,
refreshed after every recompile).

Rotor forces: each robot's wrench ``A u`` enters as its free joint's generalised
force, the moment in body axes (exact: a free joint's rotational dofs are in the
body frame), the force rotated into the world and held over the control period
at the attitude the robot has at the period's middle step (the period's start
turned by ``omega (k - 1) dt / 2``, to first order). Against rotating it at
every physics step (what this world did before), a robot spinning up to 6 rad/s
while flying 0.7 m in 5 s ends 7 um apart (2 mm without the mid-period turn);
see benchmarks/README.md. With a held force a period is ``mj_step1``,
``mj_step2`` and one ``mj_step(..., nstep=k - 1)`` call (bit-identical to
``k - 1`` split steps) when no bodies may touch in it (their bounding spheres
farther apart than they can close in one period); otherwise every step is
split to note the contacts on the velocities before they act. Motor lag and
cabin drag change the wrench within the period: then every step is split and
the force rotated at each.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from cobot import so3
from sim import coupling, forces, mjcf
from sim.api import FREE_KINDS
from sim.bodies import SPAWN_PENETRATION_TOL_M, Body, Crew, DockFrame
from sim.config import WorldConfig

Array = NDArray[np.float64]

#: Acceleration bound of any body outside contacts for the touch test (m/s^2): rotors
#: give a Space CoBot about 1.3 m/s^2, a stack turning at 3 rad/s its members 4.5 m/s^2
#: 0.5 m out. Only the contact episodes' bookkeeping relies on it (a touch it missed
#: is still simulated, and noted at the next period's first step).
TOUCH_ACCEL_M_S2 = 10.0
#: Periods the touch test looks ahead at once.
TOUCH_LOOKAHEAD = 5
#: Extra distance the touch test keeps (m).
TOUCH_MARGIN_M = 0.01
#: Below this many bodies the touch test compares every pair (cheaper than a sweep).
_DENSE_TOUCH = 24
# the cross product w x f as the outer products w_j f_k (B, 9) times Levi-Civita's
# symbol (cheaper than np.cross for a few rows)
_EPS = np.zeros((3, 3, 3))
_EPS[0, 1, 2] = _EPS[1, 2, 0] = _EPS[2, 0, 1] = 1.0
_EPS[0, 2, 1] = _EPS[2, 1, 0] = _EPS[1, 0, 2] = -1.0
_EPS9T = np.ascontiguousarray(_EPS.reshape(3, 9).T)


class Physics:
    """The MuJoCo model of the module and its bodies.

    Parameters
    ----------
    config : the world's configuration (module, steps, lag, drag).
    """

    def __init__(self, config: WorldConfig) -> None:
        self.config = config
        self.spec = mjcf.module_spec(config)
        self.model = self.spec.compile()
        self.data = mujoco.MjData(self.model)
        self.welds: dict[frozenset[str], str] = {}  # body pair -> weld name
        self.lag_gain = forces.lag_gain(config.physics_dt_s, config.motor_time_constant_s)
        self._substeps, self._dt = config.substeps, config.physics_dt_s
        # the mid-period step's start: the held force turns by omega times this
        self._tau = 0.5 * (self._substeps - 1) * self._dt
        self._stepwise_only = self.lag_gain < 1.0 or config.cabin_drag is not None
        self.u_rotor = np.zeros((0, 0))  # rotor state after clip and lag, (B, N_max)
        self.layout({}, {}, {})

    # ------------------------------------------------------------------ layout

    def layout(
        self, bodies: Mapping[str, Body], crew: Mapping[str, Crew], docks: Mapping[str, DockFrame]
    ) -> None:
        """Refresh MuJoCo addresses and the per-row arrays after a (re)compile.

        Free bodies own the joints: the ``k``-th in body order owns qpos
        ``7k .. 7k + 6`` and dofs ``6k .. 6k + 5``, so the hot path works on
        contiguous slices. Their body ids are contiguous too unless a dock or crew
        member was added between them (then body arrays are gathered per step).
        """
        m, d = self.model, self.data
        for b in bodies.values():
            b.bid = int(m.body(b.body_id).id)
            if b.kind in FREE_KINDS:
                jnt = int(m.body_jntadr[b.bid])
                b.qadr = int(m.jnt_qposadr[jnt])
                b.dadr = int(m.jnt_dofadr[jnt])
        order = sorted((b for b in bodies.values() if b.kind in FREE_KINDS), key=lambda b: b.bid)
        n = len(order)
        if [(b.qadr, b.dadr) for b in order] != [(7 * k, 6 * k) for k in range(n)]:
            raise RuntimeError("internal: free bodies are not laid out contiguously in the model")
        self.order = [b.body_id for b in order]
        self.row = {bid: k for k, bid in enumerate(self.order)}
        bids = np.array([b.bid for b in order], dtype=np.intp)
        self.body_view = n == 0 or bool(np.all(bids == np.arange(bids[0], bids[0] + n)))
        b0 = int(bids[0]) if n else 1
        self.body_sel: slice | NDArray[np.intp] = slice(b0, b0 + n) if self.body_view else bids
        n_rotors = [0 if b.vehicle is None else b.vehicle.n_rotors for b in order]
        self.command_slots = {
            b.body_id: (k, n_rotors[k]) for k, b in enumerate(order) if b.kind == "robot"
        }
        self.a_com = forces.pad_effectiveness([b.vehicle for b in order])
        self.u_rotor = np.zeros((n, self.a_com.shape[2]))
        self.com = np.array([b.com_m for b in order], dtype=float).reshape(n, 3)
        self.qpos7 = d.qpos.reshape(n, 7)
        self.qvel6 = d.qvel.reshape(n, 6)
        self.xmat = d.xmat[self.body_sel].reshape(n, 3, 3)
        self.cvel = d.cvel[self.body_sel]
        d.qfrc_applied[:] = 0.0
        d.xfrc_applied[:] = 0.0
        self.bid_name = [""] * m.nbody
        for b in bodies.values():
            self.bid_name[b.bid] = b.body_id
        for cid, c in crew.items():
            c.mocap = int(m.body_mocapid[bodies[cid].bid])
        self.qfrc = d.qfrc_applied.reshape(n, 6)
        self._badqacc = d.warning[mujoco.mjtWarning.mjWARN_BADQACC]  # a live view
        self._touch_layout(order, bodies, crew, docks)

    def _touch_layout(
        self,
        order: Sequence[Body],
        bodies: Mapping[str, Body],
        crew: Mapping[str, Crew],
        docks: Mapping[str, DockFrame],
    ) -> None:
        """Bounding spheres of every body that can touch another: free rows first
        (about the centre of mass), then crew, then docks; the pairs that cannot."""
        radius = [
            math.hypot(b.radius_m, b.height_m / 2 if b.shape == "cylinder" else 0.0)
            + float(np.linalg.norm(b.com_m))
            for b in order
        ]
        self._crew_order = list(crew.values())
        radius += [bodies[c].radius_m for c in crew]
        self._crew_speed = np.array([c.max_speed_m_s for c in crew.values()])
        dock_centre = []
        for dock_id, f in docks.items():
            b = bodies[dock_id]
            radius.append(math.sqrt(2 * b.radius_m**2 + (b.height_m / 2) ** 2))
            dock_centre.append(f.position_m - so3.quat_to_rot(f.quat_wxyz)[:, 2] * b.height_m / 2)
        n_free, n = len(order), len(radius)
        self._touch_r = np.array(radius)
        self._dock_centre = np.array(dock_centre).reshape(-1, 3)
        index = {b.body_id: k for k, b in enumerate(order)}
        index.update({c: n_free + i for i, c in enumerate(crew)})
        index.update({d: n_free + len(crew) + i for i, d in enumerate(docks)})
        never = np.eye(n, dtype=bool)
        never[n_free:, n_free:] = True  # crew and docks never touch each other
        for pair in self.welds:  # welded: MuJoCo excludes their contacts
            i, j = (index[x] for x in pair)
            never[i, j] = never[j, i] = True
        self._touch_never = never
        self._touch_free = 0  # periods known free of touches

    def may_touch(self, period_s: float) -> bool:
        """Whether two bodies might touch within the next ``period_s``: some pair's
        bounding spheres are within what they can close in that time (speeds now,
        crew at their path's fastest, :data:`TOUCH_ACCEL_M_S2`, :data:`TOUCH_MARGIN_M`).

        Looks :data:`TOUCH_LOOKAHEAD` periods ahead at once: when nobody can touch
        in that time, the next calls answer False without looking (until a
        recompile, which every coupling, uncoupling, add and remove makes).
        """
        if self._touch_free > 0:
            self._touch_free -= 1
            return False
        n = len(self._touch_r)
        if n < 2:
            return False
        n_free = len(self.order)
        centre = np.empty((n, 3))
        centre[:n_free] = self.qpos7[:, :3]
        speed = np.zeros(n)
        speed[:n_free] = np.sqrt((self.qvel6[:, :3] ** 2).sum(axis=1))
        n_crew = len(self._crew_order)
        for i, c in enumerate(self._crew_order):
            centre[n_free + i] = self.data.mocap_pos[c.mocap]
        speed[n_free : n_free + n_crew] = self._crew_speed
        centre[n_free + n_crew :] = self._dock_centre
        if not self._within(centre, speed, TOUCH_LOOKAHEAD * period_s):
            self._touch_free = TOUCH_LOOKAHEAD - 1
            return False
        return self._within(centre, speed, period_s)

    def _within(self, centre: Array, speed: Array, horizon_s: float) -> bool:
        """Whether some pair that may touch is within what it can close in ``horizon_s``."""
        grown = self._touch_r + speed * horizon_s  # each sphere grown by its travel
        extra = TOUCH_ACCEL_M_S2 * horizon_s * horizon_s + TOUCH_MARGIN_M
        if len(centre) < _DENSE_TOUCH:
            rel = centre[:, None, :] - centre[None, :, :]
            gap = np.sqrt((rel * rel).sum(axis=2)) - (grown[:, None] + grown[None, :])
            return bool(((gap <= extra) & ~self._touch_never).any())
        pairs = coupling.near_pairs(centre, 2.0 * float(grown.max()) + extra)
        if not len(pairs):  # the common case: one sweep, nobody near
            return False
        i, j = pairs[:, 0], pairs[:, 1]
        gap = np.sqrt(((centre[i] - centre[j]) ** 2).sum(axis=1)) - grown[i] - grown[j]
        return bool(((gap <= extra) & ~self._touch_never[i, j]).any())

    def recompile(
        self,
        bodies: Mapping[str, Body],
        crew: Mapping[str, Crew],
        docks: Mapping[str, DockFrame],
        t_s: float,
    ) -> dict[str, int]:
        """Recompile the spec keeping every body's state; returns the rows before."""
        old_row, old_u = dict(self.row), self.u_rotor
        self.model, self.data = self.spec.recompile(self.model, self.data)
        self.layout(bodies, crew, docks)
        for bid, k in self.row.items():
            ko = old_row.get(bid)
            if ko is None:
                continue
            # The widest rotor count may have shrunk (the last robot left).
            w = min(old_u.shape[1], self.u_rotor.shape[1])
            self.u_rotor[k, :w] = old_u[ko, :w]
        for c in crew.values():
            self.data.mocap_pos[c.mocap] = c.at(t_s)[0]
        return old_row

    # ------------------------------------------------------------ bodies, welds

    def add_free_body(self, body: Body, com_position_m: Array, quat_wxyz: Array) -> None:
        """A free body in the spec, its frame at the centre of mass (recompile next)."""
        mjcf.add_free_body(
            self.spec,
            body.body_id,
            body.mass,
            body.shape,
            body.radius_m,
            body.height_m,
            com_position_m,
            quat_wxyz,
        )

    def place(
        self,
        body: Body,
        com_position_m: Array,
        quat_wxyz: Array,
        com_velocity_m_s: Array,
        omega_rad_s: Array,
    ) -> None:
        """Set a free body's state (after the recompile that added it)."""
        d = self.data
        d.qpos[body.qadr : body.qadr + 3] = com_position_m
        d.qpos[body.qadr + 3 : body.qadr + 7] = quat_wxyz
        d.qvel[body.dadr : body.dadr + 3] = com_velocity_m_s
        d.qvel[body.dadr + 3 : body.dadr + 6] = omega_rad_s

    def delete_body(self, body_id: str) -> None:
        self.spec.delete(self.spec.body(body_id))

    def penetrated_by(self, body: Body) -> str | None:
        """What a new body starts inside of, if anything (a description), else None."""
        m, d = self.model, self.data
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        geoms = set(np.flatnonzero(m.geom_bodyid == body.bid).tolist())
        for i in range(d.ncon):
            g1, g2 = int(d.contact.geom1[i]), int(d.contact.geom2[i])
            if d.contact.dist[i] < -SPAWN_PENETRATION_TOL_M and (g1 in geoms or g2 in geoms):
                g = g2 if g1 in geoms else g1
                owner = int(m.geom_bodyid[g])
                if owner == 0:
                    return f"the module wall {m.geom(g).name!r}"
                return f"body {m.body(owner).name!r}"
        return None

    def add_weld(self, a: str, b: str, pose_a: Array, pose_b: Array) -> None:
        """Weld two bodies at their current relative pose (frames as (7,) ``[p; q]``)."""
        name = f"weld:{a}:{b}"
        data = mjcf.weld_data(pose_a[:3], pose_a[3:], pose_b[:3], pose_b[3:])
        mjcf.add_weld(self.spec, name, a, b, data, self.config.physics_dt_s)
        self.welds[frozenset((a, b))] = name

    def delete_weld(self, key: frozenset[str]) -> None:
        name = self.welds.pop(key)
        self.spec.delete(self.spec.equality(name))
        self.spec.delete(self.spec.exclude(name))

    # ----------------------------------------------------------------- reading

    def rotations(self) -> Array:
        """(B, 3, 3) attitudes of the free bodies at the last physics step."""
        if self.body_view:
            return self.xmat
        return self.data.xmat[self.body_sel].reshape(-1, 3, 3)

    def states(self, rows: NDArray[np.intp]) -> tuple[Array, Array, Array, Array]:
        """Positions, velocities, attitudes, angular velocities of body rows (copies),
        of the body frames' origins (:mod:`sim.world`'s conventions)."""
        q7, v6 = self.qpos7[rows], self.qvel6[rows]
        p, q, v, w = q7[:, :3], q7[:, 3:], v6[:, :3], v6[:, 3:]
        c = self.com[rows]
        off = c.any(axis=1)
        if off.any():
            # the model's frame is at the centre of mass c: p_o = p_c - R c, v_o = v_c - R (w x c)
            r = so3.quat_to_rot(q[off])
            p[off] -= np.einsum("bij,bj->bi", r, c[off])
            v[off] -= np.einsum("bij,bj->bi", r, np.cross(w[off], c[off]))
        return p, v, q, w

    def momentum(
        self, rows: NDArray[np.intp], masses_kg: Array, inertias: Array
    ) -> tuple[Array, Array]:
        """Linear momentum (3,) and angular momentum about the world origin (3,) of rows
        (``inertias``: (R, 3, 3) about each centre of mass, body axes)."""
        q7, v6 = self.qpos7[rows], self.qvel6[rows]
        r = so3.quat_to_rot(q7[:, 3:]).reshape(len(rows), 3, 3)
        lin = masses_kg[:, None] * v6[:, :3]
        spin = np.einsum("bij,bjk,bk->bi", r, inertias, v6[:, 3:])
        return lin.sum(axis=0), (np.cross(q7[:, :3], lin) + spin).sum(axis=0)

    # ---------------------------------------------------------------- stepping

    def command_array(
        self, commands: Mapping[str, ArrayLike], unknown: Callable[[object], None]
    ) -> Array:
        """Validated, clipped commands as a (B, N_max) array in row order (zeros if left out).

        ``unknown(robot_id)`` raises the error for an id that is no robot's.
        """
        if not isinstance(commands, Mapping):
            kind = type(commands).__name__
            raise ValueError(f"commands must map robot ids to arrays, got {kind}")
        u = np.zeros_like(self.u_rotor)
        slots = self.command_slots
        for rid, cmd in commands.items():
            slot = slots.get(rid) if isinstance(rid, str) else None
            if slot is None:
                unknown(rid)  # raises, naming it: an unknown id or a payload
                raise AssertionError  # pragma: no cover - unknown raised
            k, n = slot
            try:
                a = np.asarray(cmd, dtype=float)
            except (TypeError, ValueError):
                raise ValueError(f"commands for robot {rid!r}: not numbers: {cmd!r}") from None
            if a.shape != (n,):
                raise ValueError(
                    f"commands for robot {rid!r}: expected {n} rotor commands, got shape {a.shape}"
                )
            u[k, :n] = a
        if not np.isfinite(u).all():  # one check for all robots; then find whom to name
            k = int(np.flatnonzero(~np.isfinite(u).all(axis=1))[0])
            rid = self.order[k]
            raise ValueError(f"commands for robot {rid!r}: non-finite values {u[k].tolist()}")
        return forces.clip_commands(u)

    def period(
        self,
        u_cmd: Array,
        crew: Sequence[Crew],
        t0_s: float,
        on_contact: Callable[[mujoco.MjModel, mujoco.MjData], None],
    ) -> tuple[Array, bool]:
        """The physics of one control period holding ``u_cmd`` (B, N_max). Hot path.

        Per split physics step: crew to their path's point, ``mj_step1`` (poses,
        velocities and contacts of this step; ``on_contact`` is called when there
        are any, judged on the velocities before the contact acts), the wrenches,
        drag, ``mj_step2``. Without lag and drag the force is held at the
        mid-period attitude, and when no bodies may touch, the steps after the
        first are one ``mj_step(..., nstep=k - 1)`` call.

        Returns
        -------
        ``(shaft, diverged)``: (B, N) mean ``|u|^1.5`` of each rotor over the period,
        and whether MuJoCo warned of a bad acceleration (it reset the state).
        """
        warnings_before = self._badqacc.number
        if self._stepwise_only:
            shaft = self._stepwise(u_cmd, crew, t0_s, on_contact)
            return shaft, self._badqacc.number > warnings_before
        m, d = self.model, self.data
        substeps, dt = self._substeps, self._dt
        self.u_rotor = u_cmd
        wrench = forces.body_wrenches(self.a_com, u_cmd)
        gen = self.qfrc
        gen[:, 3:] = wrench[:, 3:]  # body-frame moment: constant over the period
        f = wrench[:, :3]
        w = self.qvel6[:, 3:]
        # the force turned by omega tau, tau the mid-period step's start (first order)
        f_mid = np.matmul((w[:, :, None] * f[:, None, :]).reshape(-1, 9), _EPS9T)
        f_mid *= self._tau
        f_mid += f
        fast = not self.may_touch(self.config.control_period_s)
        for s in range(1 if fast else substeps):
            for c in crew:
                # nothing can touch on the fast path: the crew's path only matters
                # where the period ends
                t = t0_s + ((substeps - 1) if fast else s) * dt
                d.mocap_pos[c.mocap] = c.at(t)[0]
            mujoco.mj_step1(m, d)
            if d.ncon:
                on_contact(m, d)
            if s == 0:  # the attitude at the period's start
                np.matmul(self.rotations(), f_mid[:, :, None], out=gen[:, :3, None])
            mujoco.mj_step2(m, d)
        if fast and substeps > 1:
            mujoco.mj_step(m, d, nstep=substeps - 1)
        a = np.abs(u_cmd)
        return a * np.sqrt(a), self._badqacc.number > warnings_before  # |u|^1.5

    def _stepwise(
        self,
        u_cmd: Array,
        crew: Sequence[Crew],
        t0_s: float,
        on_contact: Callable[[mujoco.MjModel, mujoco.MjData], None],
    ) -> Array:
        """The period one physics step at a time with the wrench of every step (motor
        lag, cabin drag), the force rotated with each step's attitude. Hot path.
        Returns the mean ``|u|^1.5`` of the rotors over the period."""
        m, d = self.model, self.data
        gen, xfrc, sel, view = self.qfrc, d.xfrc_applied, self.body_sel, self.body_view
        drag = self.config.cabin_drag
        lagged = self.lag_gain < 1.0
        substeps, dt = self.config.substeps, self.config.physics_dt_s
        if lagged:
            shaft = np.zeros_like(u_cmd)
        else:
            self.u_rotor = u_cmd
            wrench = forces.body_wrenches(self.a_com, u_cmd)
            gen[:, 3:] = wrench[:, 3:]
            a = np.abs(u_cmd)
            shaft = a * np.sqrt(a)
        for s in range(substeps):
            for c in crew:
                d.mocap_pos[c.mocap] = c.at(t0_s + s * dt)[0]
            mujoco.mj_step1(m, d)
            if d.ncon:
                on_contact(m, d)
            if lagged:
                self.u_rotor = self.u_rotor + self.lag_gain * (u_cmd - self.u_rotor)
                wrench = forces.body_wrenches(self.a_com, self.u_rotor)
                gen[:, 3:] = wrench[:, 3:]
                a = np.abs(self.u_rotor)
                shaft += a * np.sqrt(a)
            np.matmul(self.rotations(), wrench[:, :3, None], out=gen[:, :3, None])
            if drag is not None:
                cvel = self.cvel if view else d.cvel[sel]
                xfrc[sel] = forces.drag_wrenches(cvel, drag)
            mujoco.mj_step2(m, d)
        return shaft / substeps if lagged else shaft
