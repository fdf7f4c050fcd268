"""MuJoCo's side of the world: the spec, model and data, the free bodies' rows, welds,
and the physics of one control period.

:class:`Physics` knows bodies only as :class:`sim.bodies.Body` records and rows:
the ``k``-th free body in MuJoCo's body order owns ``qpos[7k : 7k + 7]`` and
``qvel[6k : 6k + 6]`` (views :attr:`Physics.qpos7`, :attr:`Physics.qvel6`,
refreshed after every recompile). Rotor forces enter as the free joint's
generalised force (:mod:`sim.forces`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from cobot import so3
from sim import forces, mjcf
from sim.api import FREE_KINDS
from sim.bodies import SPAWN_PENETRATION_TOL_M, Body, Crew
from sim.config import WorldConfig

Array = NDArray[np.float64]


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
        self.u_rotor = np.zeros((0, 0))  # rotor state after clip and lag, (B, N_max)
        self.layout({}, {})

    # ------------------------------------------------------------------ layout

    def layout(self, bodies: Mapping[str, Body], crew: Mapping[str, Crew]) -> None:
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
        self.qfrc = d.qfrc_applied.reshape(n, 6)
        self.cvel = d.cvel[self.body_sel]
        d.qfrc_applied[:] = 0.0
        d.xfrc_applied[:] = 0.0
        self.bid_name = [""] * m.nbody
        for b in bodies.values():
            self.bid_name[b.bid] = b.body_id
        for cid, c in crew.items():
            c.mocap = int(m.body_mocapid[bodies[cid].bid])

    def recompile(
        self, bodies: Mapping[str, Body], crew: Mapping[str, Crew], t_s: float
    ) -> dict[str, int]:
        """Recompile the spec keeping every body's state; returns the rows before."""
        old_row, old_u = dict(self.row), self.u_rotor
        self.model, self.data = self.spec.recompile(self.model, self.data)
        self.layout(bodies, crew)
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

        Per physics step: crew to their path's point, ``mj_step1`` (poses, velocities
        and contacts of this step; ``on_contact`` is called when there are any, judged
        on the velocities before the contact acts), the rotor wrenches (force rotated
        into the world with this step's attitude, moment in body axes), drag,
        ``mj_step2``.

        Returns
        -------
        ``(shaft, diverged)``: (B, N) mean ``|u|^1.5`` of each rotor over the period,
        and whether MuJoCo warned of a bad acceleration (it reset the state).
        """
        m, d = self.model, self.data
        n = len(self.order)
        gen, xfrc = self.qfrc, self.data.xfrc_applied
        sel, view = self.body_sel, self.body_view
        rot = self.xmat
        a_com = self.a_com
        drag = self.config.cabin_drag
        lagged = self.lag_gain < 1.0
        substeps = self.config.substeps
        shaft = None
        if not lagged:
            self.u_rotor = u_cmd
            wrench = forces.body_wrenches(a_com, u_cmd)
            gen[:, 3:] = wrench[:, 3:]  # body-frame moment: constant over the period
        else:
            shaft = np.zeros_like(u_cmd)
        dt = self.config.physics_dt_s
        warnings_before = d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number
        for s in range(substeps):
            for c in crew:
                d.mocap_pos[c.mocap] = c.at(t0_s + s * dt)[0]
            mujoco.mj_step1(m, d)
            if d.ncon:
                on_contact(m, d)
            if not view:
                rot = d.xmat[sel].reshape(n, 3, 3)
            if lagged:
                self.u_rotor = self.u_rotor + self.lag_gain * (u_cmd - self.u_rotor)
                wrench = forces.body_wrenches(a_com, self.u_rotor)
                gen[:, 3:] = wrench[:, 3:]
                a = np.abs(self.u_rotor)
                shaft += a * np.sqrt(a)
            np.einsum("bij,bj->bi", rot, wrench[:, :3], out=gen[:, :3])
            if drag is not None:
                cvel = self.cvel if view else d.cvel[sel]
                xfrc[sel] = forces.drag_wrenches(cvel, drag)
            mujoco.mj_step2(m, d)
        diverged = d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > warnings_before
        if shaft is None:
            a = np.abs(u_cmd)
            shaft = a * np.sqrt(a)  # |u|^1.5, cheaper than a power
        else:
            shaft /= substeps
        return shaft, diverged
