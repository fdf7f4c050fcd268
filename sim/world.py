"""The 3-D world: a station module in MuJoCo with robots and payloads as free bodies.

One :class:`World` holds the physics of the module and everything in it. It is
used in-process (tests, validation runs, benchmarks) and, unchanged, wrapped by
the simulator server that puts it on the wire.

- Module: six wall boxes around the interior box of :class:`sim.config.WorldConfig`,
  zero gravity, MuJoCo's semi-implicit Euler step of ``physics_dt_s``.
- Robots: free rigid bodies with exactly the vehicle's mass, centre of mass and
  inertia (set explicitly, not from geoms); collision geometry is the
  vehicle's envelope cylinder (``radius_m``, ``height_m``, axis along body z).
- Rotors: every physics step each robot gets the sum of its rotors' thrusts and
  reaction torques about its centre of mass, ``A u`` (see :mod:`sim.forces`),
  as its free joint's generalised force: the force rotated into the world with
  the attitude of that step (``mj_step1``, write ``qfrc_applied``,
  ``mj_step2``), the moment in body axes, as a free joint takes it. Commands
  are clipped to ``|u| <= 1`` here.
  Options (off by default): first-order motor lag, cabin-air drag.
- Payloads: free spheres; :meth:`World.attach` welds two bodies at their current
  relative pose (a MuJoCo weld equality, contacts between the pair excluded),
  :meth:`World.detach` undoes it. The weld's forces are internal to the pair,
  so momentum is conserved, and each body keeps its own free joint: its own
  truth pose stays readable.
- Bodies join and leave at run time through :class:`mujoco.MjSpec` edits and
  ``spec.recompile(model, data)``, which keeps everyone else's state.
- Sensors: the true state plus seeded Gaussian noise (:mod:`sim.sensors`);
  ground truth is read separately with :meth:`World.truth`.

State conventions (:mod:`cobot.conventions`): positions are the body frame's
origin in the world, velocity that origin's world velocity, quaternion
``(w, x, y, z)`` body to world, angular velocity in the body frame. Inside
MuJoCo each body's frame sits at its centre of mass (see
:func:`sim.mjcf.add_free_body`); for the Space CoBot (centre of mass at the
origin) the two coincide and the state is the free joint's ``qpos`` / ``qvel``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from cobot import so3
from cobot.scenario import ID_RE
from cobot.state import RigidBodyState
from cobot.vehicle import MassProperties, Vehicle
from sim import forces, mjcf
from sim.config import WorldConfig
from sim.sensors import NoiseDraws, SensorReading, StateBatch, apply_noise, robot_key

Array = NDArray[np.float64]

#: A body may start at most this far inside another body or a wall (m).
SPAWN_PENETRATION_TOL_M = 1e-6


@dataclass(frozen=True)
class BodyInfo:
    """Description of one body in the world (what ``sim/world`` queries answer)."""

    body_id: str
    kind: str  # "robot" or "payload"
    mass_kg: float
    shape: str  # "cylinder" or "sphere"
    radius_m: float
    height_m: float  # the cylinder's height; the diameter for a sphere
    n_rotors: int
    attached_to: tuple[str, ...]


@dataclass
class _Body:
    body_id: str
    kind: str
    mass: MassProperties
    shape: str
    radius_m: float
    height_m: float
    vehicle: Vehicle | None = None
    com_m: Array = dataclasses.field(default_factory=lambda: np.zeros(3))  # in the body frame
    # MuJoCo addresses, refreshed after every recompile
    bid: int = -1
    qadr: int = -1
    dadr: int = -1


class World:
    """The simulated module, its robots and payloads.

    Parameters
    ----------
    config : the world's configuration (default: the default module, no noise,
        no motor lag, no drag, seed 0).

    Notes
    -----
    Deterministic: the same configuration and the same sequence of calls give
    bit-identical states and sensor readings.
    """

    def __init__(self, config: WorldConfig | None = None) -> None:
        self._config = WorldConfig() if config is None else config
        if not isinstance(self._config, WorldConfig):
            raise ValueError(f"config must be a WorldConfig, got {type(config).__name__}")
        self._spec = mjcf.module_spec(self._config)
        self._model = self._spec.compile()
        self._data = mujoco.MjData(self._model)
        self._bodies: dict[str, _Body] = {}
        self._robots: list[str] = []
        self._welds: dict[frozenset[str], str] = {}
        self._tick = 0
        self._lag_gain = forces.lag_gain(
            self._config.physics_dt_s, self._config.motor_time_constant_s
        )
        self._u_rotor = np.zeros((0, 0))  # rotor state after clip and lag, (B, N_max)
        self._draws = NoiseDraws()
        self._noise_keys: dict[str, int] = {}
        self._reindex()

    # ------------------------------------------------------------------ clock

    @property
    def config(self) -> WorldConfig:
        return self._config

    @property
    def tick(self) -> int:
        """Control periods stepped so far."""
        return self._tick

    @property
    def time_s(self) -> float:
        """Simulated time: ``tick * control_period_s``."""
        return self._tick * self._config.control_period_s

    # --------------------------------------------------------------- contents

    @property
    def robot_ids(self) -> tuple[str, ...]:
        return tuple(self._robots)

    @property
    def body_ids(self) -> tuple[str, ...]:
        return tuple(self._bodies)

    def bodies(self) -> tuple[BodyInfo, ...]:
        """Every body in the world, in the order they were added."""
        return tuple(
            BodyInfo(
                b.body_id,
                b.kind,
                b.mass.mass_kg,
                b.shape,
                b.radius_m,
                b.height_m,
                0 if b.vehicle is None else b.vehicle.n_rotors,
                self.attached_to(b.body_id),
            )
            for b in self._bodies.values()
        )

    def vehicle(self, robot_id: str) -> Vehicle:
        """The vehicle model a robot was added with."""
        v = self._robot(robot_id).vehicle
        if v is None:  # robots always have one; keeps the type checker honest
            raise ValueError(f"robot {robot_id!r} has no vehicle")
        return v

    def attached_to(self, body_id: str) -> tuple[str, ...]:
        """Ids of the bodies welded to ``body_id`` (sorted)."""
        self._body(body_id)
        return tuple(sorted(next(iter(k - {body_id})) for k in self._welds if body_id in k))

    @property
    def mj_model(self) -> mujoco.MjModel:
        """The compiled model, for read-only inspection (rendering, benchmarks).

        A new object after every structural change (add, remove, attach, detach).
        """
        return self._model

    @property
    def mj_data(self) -> mujoco.MjData:
        """The simulation data, for read-only inspection; replaced like :attr:`mj_model`."""
        return self._data

    # ------------------------------------------------------------- add/remove

    def add_robot(
        self,
        robot_id: str,
        vehicle: Vehicle,
        position_m: ArrayLike,
        quat_wxyz: ArrayLike = (1.0, 0.0, 0.0, 0.0),
        velocity_m_s: ArrayLike = (0.0, 0.0, 0.0),
        omega_rad_s: ArrayLike = (0.0, 0.0, 0.0),
    ) -> None:
        """Add a robot at run time; the others' state is kept.

        Parameters
        ----------
        robot_id : 1-64 characters of ``A-Z a-z 0-9 _ -``, unique among bodies.
        vehicle : its mass properties, rotors and envelope.
        position_m : (3,) world position of the body frame's origin (m).
        quat_wxyz : (4,) body-to-world attitude.
        velocity_m_s : (3,) world velocity of the origin (m/s).
        omega_rad_s : (3,) body-frame angular velocity (rad/s).

        Raises
        ------
        ValueError naming the robot: bad id, bad pose, envelope outside the
        module or inside another body.
        """
        if not isinstance(vehicle, Vehicle):
            raise ValueError(f"robot {robot_id!r}: vehicle must be a cobot.vehicle.Vehicle")
        body = _Body(
            robot_id,
            "robot",
            vehicle.mass,
            "cylinder",
            vehicle.radius_m,
            vehicle.height_m,
            vehicle,
            vehicle.mass.com,
        )
        self._add(body, position_m, quat_wxyz, velocity_m_s, omega_rad_s)

    def add_payload(
        self,
        body_id: str,
        mass_kg: float,
        radius_m: float,
        position_m: ArrayLike,
        quat_wxyz: ArrayLike = (1.0, 0.0, 0.0, 0.0),
        velocity_m_s: ArrayLike = (0.0, 0.0, 0.0),
        omega_rad_s: ArrayLike = (0.0, 0.0, 0.0),
    ) -> None:
        """Add a payload: a uniform solid sphere (inertia ``2/5 m r^2``).

        Same pose arguments and errors as :meth:`add_robot`.
        """
        try:
            mass = MassProperties.solid_sphere(float(mass_kg), _positive(radius_m, "radius_m"))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"payload {body_id!r}: {exc}") from None
        body = _Body(body_id, "payload", mass, "sphere", float(radius_m), 2.0 * float(radius_m))
        self._add(body, position_m, quat_wxyz, velocity_m_s, omega_rad_s)

    def remove(self, body_id: str) -> None:
        """Take a body (robot or payload) out of the world, with its welds."""
        self._body(body_id)
        for key in [k for k in self._welds if body_id in k]:
            self._delete_weld(key)
        self._spec.delete(self._spec.body(body_id))
        del self._bodies[body_id]
        self._recompile()

    # ---------------------------------------------------------- attach/detach

    def attach(self, a: str, b: str) -> None:
        """Weld body ``b`` to body ``a`` at their current relative pose.

        Raises ValueError naming the bodies if either is unknown, they are the
        same body or they are already attached.
        """
        self._body(a)
        self._body(b)
        if a == b:
            raise ValueError(f"cannot attach body {a!r} to itself")
        key = frozenset((a, b))
        if key in self._welds:
            raise ValueError(f"bodies {a!r} and {b!r} are already attached")
        qa, qb = self._mj_pose(a), self._mj_pose(b)
        name = f"weld:{a}:{b}"
        data = mjcf.weld_data(qa[:3], qa[3:], qb[:3], qb[3:])
        mjcf.add_weld(self._spec, name, a, b, data, self._config.physics_dt_s)
        self._welds[key] = name
        self._recompile()

    def detach(self, a: str, b: str) -> None:
        """Undo :meth:`attach`; both bodies keep their velocities."""
        self._body(a)
        self._body(b)
        key = frozenset((a, b))
        if key not in self._welds:
            raise ValueError(f"bodies {a!r} and {b!r} are not attached")
        self._delete_weld(key)
        self._recompile()

    # ------------------------------------------------------------------- step

    def step(self, commands: Mapping[str, ArrayLike] | None = None, n_periods: int = 1) -> None:
        """Advance ``n_periods`` control periods holding the rotor commands.

        Parameters
        ----------
        commands : robot id -> (N,) rotor commands ``u`` (dimensionless). Clipped
            to ``|u| <= 1``; a robot left out has its motors off (``u = 0``).
        n_periods : control periods to advance (each ``control_period_s``).

        Raises
        ------
        ValueError naming the robot for an unknown id, a payload's id, a wrong
        number of commands or non-finite commands; nothing is stepped then.
        RuntimeError if the physics diverged (MuJoCo's bad-acceleration warning).
        """
        if isinstance(n_periods, bool) or not isinstance(n_periods, int) or n_periods < 1:
            raise ValueError(f"n_periods must be an integer >= 1, got {n_periods!r}")
        u_cmd = self._command_array({} if commands is None else commands)
        m, d = self._model, self._data
        rot, gen, xfrc, cvel = self._xmat, self._qfrc, self._xfrc, self._cvel
        a_com = self._a_com
        drag = self._config.cabin_drag
        lagged = self._lag_gain < 1.0
        if not lagged:
            self._u_rotor = u_cmd
            wrench = forces.body_wrenches(a_com, u_cmd)
            gen[:, 3:] = wrench[:, 3:]  # body-frame moment: constant over the period
        warnings_before = d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number
        for _ in range(n_periods * self._config.substeps):
            mujoco.mj_step1(m, d)  # poses and velocities of this step
            if lagged:
                self._u_rotor = self._u_rotor + self._lag_gain * (u_cmd - self._u_rotor)
                wrench = forces.body_wrenches(a_com, self._u_rotor)
                gen[:, 3:] = wrench[:, 3:]
            np.einsum("bij,bj->bi", rot, wrench[:, :3], out=gen[:, :3])
            if drag is not None:
                xfrc[:] = forces.drag_wrenches(cvel, drag)
            mujoco.mj_step2(m, d)
        self._tick += n_periods
        if d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > warnings_before:
            raise RuntimeError(
                f"physics diverged before tick {self._tick} (t = {self.time_s:.3f} s): "
                "MuJoCo reset the state"
            )

    # ---------------------------------------------------------------- reading

    def truth(self, body_id: str) -> RigidBodyState:
        """The true state of any body (see the module docstring for conventions)."""
        return self.truth_batch([body_id]).state(0)

    def sensors(self, robot_id: str) -> SensorReading:
        """A robot's sensor reading now: the true state plus the configured noise.

        The noise depends only on (seed, robot id, tick): reading twice in one
        tick gives the same reading, and so does :meth:`sensors_batch`.
        """
        batch = self.sensors_batch([robot_id])
        return SensorReading(robot_id, batch.tick, batch.time_s, batch.state(0))

    def truth_batch(self, body_ids: Sequence[str] | None = None) -> StateBatch:
        """True states of several bodies (default: all, in the order they were added)."""
        ids = tuple(self._bodies) if body_ids is None else tuple(body_ids)
        rows = np.array([self._row[self._body(b).body_id] for b in ids], dtype=np.intp)
        return StateBatch(ids, self._tick, self.time_s, *self._states(rows))

    def sensors_batch(self, robot_ids: Sequence[str] | None = None) -> StateBatch:
        """Sensor readings of several robots (default: all, in the order they were added)."""
        ids = tuple(self._robots) if robot_ids is None else tuple(robot_ids)
        rows = np.array([self._row[self._robot(r).body_id] for r in ids], dtype=np.intp)
        p, v, q, w = self._states(rows)
        noise = self._config.noise
        if not noise.is_zero and len(ids):
            keys = [self._noise_keys[r] for r in ids]
            z = self._draws.draw(self._config.seed, keys, self._tick)
            p, v, q, w = apply_noise(p, v, q, w, z, noise)
        return StateBatch(ids, self._tick, self.time_s, p, v, q, w)

    def _states(self, rows: NDArray[np.intp]) -> tuple[Array, Array, Array, Array]:
        """Positions, velocities, attitudes, angular velocities of body rows (copies)."""
        q7, v6 = self._qpos7[rows], self._qvel6[rows]
        p, q, v, w = q7[:, :3], q7[:, 3:], v6[:, :3], v6[:, 3:]
        c = self._com[rows]
        off = c.any(axis=1)
        if off.any():
            # the model's frame is at the centre of mass c: p_o = p_c - R c, v_o = v_c - R (w x c)
            r = so3.quat_to_rot(q[off])
            p[off] -= np.einsum("bij,bj->bi", r, c[off])
            v[off] -= np.einsum("bij,bj->bi", r, np.cross(w[off], c[off]))
        return p, v, q, w

    def rotor_commands(self, robot_id: str) -> Array:
        """The rotors' commands over the last physics step, after clipping and lag, (N,)."""
        k = self._row[self._robot(robot_id).body_id]
        return self._u_rotor[k, : self.vehicle(robot_id).n_rotors].copy()

    def rotor_forces_world(self, robot_id: str) -> tuple[Array, Array]:
        """Each rotor's thrust now, in the world: points (N, 3) in m and forces (N, 3) in N."""
        vehicle = self.vehicle(robot_id)
        s = self.truth(robot_id)
        points, f, _ = forces.rotor_forces(vehicle, self.rotor_commands(robot_id))
        r = s.rotation
        return s.position_m + points @ r.T, f @ r.T

    # ------------------------------------------------------------ internals

    def _body(self, body_id: str) -> _Body:
        try:
            return self._bodies[body_id]
        except (KeyError, TypeError):
            raise ValueError(f"unknown body {body_id!r} (bodies: {sorted(self._bodies)})") from None

    def _robot(self, robot_id: str) -> _Body:
        b = self._bodies.get(robot_id) if isinstance(robot_id, str) else None
        if b is None:
            raise ValueError(f"unknown robot {robot_id!r} (robots: {self._robots})")
        if b.kind != "robot":
            raise ValueError(f"{robot_id!r} is a {b.kind}, not a robot")
        return b

    def _add(
        self,
        body: _Body,
        position_m: ArrayLike,
        quat_wxyz: ArrayLike,
        velocity_m_s: ArrayLike,
        omega_rad_s: ArrayLike,
    ) -> None:
        what = f"{body.kind} {body.body_id!r}"
        if not isinstance(body.body_id, str) or not ID_RE.match(body.body_id):
            raise ValueError(f"{what}: id must be 1-64 characters of A-Z a-z 0-9 _ -")
        if body.body_id in self._bodies:
            raise ValueError(f"{what}: a body with this id already exists")
        try:
            state = RigidBodyState(position_m, velocity_m_s, quat_wxyz, omega_rad_s)
        except ValueError as exc:
            raise ValueError(f"{what}: {exc}") from None
        ext = mjcf.envelope_half_extents(body.shape, body.radius_m, body.height_m, state.rotation)
        lo, hi = np.asarray(self._config.module.min_m), np.asarray(self._config.module.max_m)
        if np.any(state.position_m - ext < lo) or np.any(state.position_m + ext > hi):
            raise ValueError(
                f"{what}: its envelope at {state.position_m.tolist()} (half-extents "
                f"{np.round(ext, 3).tolist()} m) reaches outside the module "
                f"{list(self._config.module.min_m)}..{list(self._config.module.max_m)}"
            )
        r, c = state.rotation, body.com_m
        com_position = state.position_m + r @ c
        com_velocity = state.velocity_m_s + r @ np.cross(state.omega_rad_s, c)
        mjcf.add_free_body(
            self._spec,
            body.body_id,
            body.mass,
            body.shape,
            body.radius_m,
            body.height_m,
            com_position,
            state.quat_wxyz,
        )
        self._bodies[body.body_id] = body
        self._recompile()
        d = self._data
        d.qpos[body.qadr : body.qadr + 3] = com_position
        d.qpos[body.qadr + 3 : body.qadr + 7] = state.quat_wxyz
        d.qvel[body.dadr : body.dadr + 3] = com_velocity
        d.qvel[body.dadr + 3 : body.dadr + 6] = state.omega_rad_s
        other = self._penetrated_by(body)
        if other is not None:
            self._spec.delete(self._spec.body(body.body_id))
            del self._bodies[body.body_id]
            self._recompile()
            where = state.position_m.tolist()
            raise ValueError(f"{what}: its envelope at {where} overlaps {other}")

    def _penetrated_by(self, body: _Body) -> str | None:
        """What the new body starts inside of, if anything (a description), else None."""
        m, d = self._model, self._data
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

    def _mj_pose(self, body_id: str) -> Array:
        """The model frame's pose (centre of mass, attitude) as (7,) ``[p; q_wxyz]``."""
        b = self._body(body_id)
        return self._data.qpos[b.qadr : b.qadr + 7].copy()

    def _delete_weld(self, key: frozenset[str]) -> None:
        name = self._welds.pop(key)
        self._spec.delete(self._spec.equality(name))
        self._spec.delete(self._spec.exclude(name))

    def _recompile(self) -> None:
        old_rotor = {bid: self._u_rotor[k] for k, bid in enumerate(self._order)}
        self._model, self._data = self._spec.recompile(self._model, self._data)
        self._reindex()
        for k, bid in enumerate(self._order):
            if bid in old_rotor:
                # The widest rotor count may have shrunk (the last robot left).
                w = min(old_rotor[bid].shape[0], self._u_rotor.shape[1])
                self._u_rotor[k, :w] = old_rotor[bid][:w]

    def _reindex(self) -> None:
        """Refresh MuJoCo addresses and the per-body arrays after a (re)compile.

        Every body is a free body under the world, so body ``k + 1`` owns dofs
        ``6k .. 6k + 5``: the hot path works on contiguous slices, no gathers.
        """
        m, d = self._model, self._data
        for b in self._bodies.values():
            b.bid = int(m.body(b.body_id).id)
            jnt = int(m.body_jntadr[b.bid])
            b.qadr = int(m.jnt_qposadr[jnt])
            b.dadr = int(m.jnt_dofadr[jnt])
        order = sorted(self._bodies.values(), key=lambda b: b.bid)
        n = len(order)
        if [(b.bid, b.qadr, b.dadr) for b in order] != [(k + 1, 7 * k, 6 * k) for k in range(n)]:
            raise RuntimeError("internal: free bodies are not laid out contiguously in the model")
        self._order = [b.body_id for b in order]
        self._row = {bid: k for k, bid in enumerate(self._order)}
        self._robots = [b.body_id for b in self._bodies.values() if b.kind == "robot"]
        self._n_rotors = np.array(
            [0 if b.vehicle is None else b.vehicle.n_rotors for b in order], dtype=np.intp
        )
        self._command_slots = {
            b.body_id: (k, int(self._n_rotors[k])) for k, b in enumerate(order) if b.kind == "robot"
        }
        self._a_com = forces.pad_effectiveness([b.vehicle for b in order])
        self._u_rotor = np.zeros((n, self._a_com.shape[2]))
        self._com = np.array([b.com_m for b in order], dtype=float).reshape(n, 3)
        self._noise_keys = {b.body_id: robot_key(b.body_id) for b in order if b.kind == "robot"}
        self._qpos7 = d.qpos.reshape(n, 7)
        self._qvel6 = d.qvel.reshape(n, 6)
        self._xmat = d.xmat[1 : n + 1].reshape(n, 3, 3)
        self._qfrc = d.qfrc_applied.reshape(n, 6)
        self._xfrc = d.xfrc_applied[1 : n + 1]
        self._cvel = d.cvel[1 : n + 1]
        d.qfrc_applied[:] = 0.0
        d.xfrc_applied[:] = 0.0

    def _command_array(self, commands: Mapping[str, ArrayLike]) -> Array:
        """Validated, clipped commands as a (B, N_max) array in body order (zeros if left out)."""
        if not isinstance(commands, Mapping):
            kind = type(commands).__name__
            raise ValueError(f"commands must map robot ids to arrays, got {kind}")
        u = np.zeros_like(self._u_rotor)
        slots = self._command_slots
        for rid, cmd in commands.items():
            slot = slots.get(rid) if isinstance(rid, str) else None
            if slot is None:
                self._robot(rid)  # raises, naming it: an unknown id or a payload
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
            rid = self._order[k]
            raise ValueError(f"commands for robot {rid!r}: non-finite values {u[k].tolist()}")
        return forces.clip_commands(u)


def _positive(x: object, name: str) -> float:
    try:
        v = float(x)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {x!r}") from None
    if not (np.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be finite and > 0, got {x!r}")
    return v
