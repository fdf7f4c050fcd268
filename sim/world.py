"""The 3-D world: a station module in MuJoCo with robots, payloads, docks and crew.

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
- Payloads: free spheres with one port, ``grip`` (always armed: a passive latch).
- Docks: boxes fixed in the module, each with one port ``dock`` whose world pose
  is the dock's frame (origin at the port, z along its outward axis; the box
  sits behind it). Armed unless the server says its station has gone.
- Crew: kinematic spheres (MuJoCo mocap bodies) moved along a piecewise-linear
  path; robots bounce off them. :meth:`World.obstacles_batch` is each robot's
  proximity sensor for them (ground truth within ``obstacle_range_m``).
- Ports and coupling (:mod:`sim.coupling`): after every control period, two
  armed free ports of bodies not yet in one stack couple when the coupling rule
  holds (only port pairs within ``couple_distance_m`` are examined: a sweep over
  the armed ports). Coupling is a perfectly inelastic join (the joint rigid
  motion that keeps linear and angular momentum; with a dock in the stack, the
  stack stops) and a weld at the current relative pose (a MuJoCo weld equality,
  contacts between the pair excluded). :meth:`World.uncouple` removes links
  with an equal and opposite push along the link axis. The links form a forest;
  a tree of two or more bodies is a stack ``stack-<smallest id>``, anchored when
  a dock is in it.
- Contacts: MuJoCo contacts between two bodies (not walls) open a contact
  episode; one ``contact`` event per episode (it ends after ``contact_gap_s``
  apart) unless the pair couples; its reason is the first failed test of the
  nearest port pair. A pair in a failed episode does not couple until it ends
  (so a hard hit that comes to rest against a port does not latch).
- Batteries (:mod:`sim.battery`): per robot, integrated every control period
  from avionics and rotor power; at empty its motors are off. Docks charge
  the robots of their stack along the chain, with per-dock energy accounts.
- Events (:class:`WorldEvent`): :meth:`World.step` and :meth:`World.uncouple`
  return what happened (coupled, uncoupled, contact, battery_empty,
  battery_full, charging_started, charging_stopped), in a deterministic order.
- Bodies join and leave at run time through :class:`mujoco.MjSpec` edits and
  ``spec.recompile(model, data)``, which keeps everyone else's state.
- Sensors: the true state plus seeded Gaussian noise (:mod:`sim.sensors`);
  ground truth is read separately with :meth:`World.truth`.

State conventions (:mod:`cobot.conventions`): positions are the body frame's
origin in the world, velocity that origin's world velocity, quaternion
``(w, x, y, z)`` body to world, angular velocity in the body frame. Inside
MuJoCo each free body's frame sits at its centre of mass (see
:func:`sim.mjcf.add_free_body`); for the Space CoBot (centre of mass at the
origin) the two coincide and the state is the free joint's ``qpos`` / ``qvel``.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from cobot.state import RigidBodyState
from cobot.validators import fraction
from cobot.vehicle import Port, Vehicle
from sim import battery, faults, mjcf, readout
from sim.api import (
    DOCK_PORT,
    FREE_KINDS,
    PAYLOAD_PORT,
    BodyInfo,
    ChargeShare,
    DockState,
    Link,
    NeighbourBatch,
    SensedObstacle,
    Stack,
    WorldAPI,
    WorldEvent,
)
from sim.bodies import (
    BATTERY_EXTRA_KEYS,
    DOCK_DEPTH_M,
    DOCK_HALF_WIDTH_M,
    DOCK_NOMINAL_MASS_KG,
    SPAWN_PENETRATION_TOL_M,
    Body,
    body_info,
    check_crew_path,
    check_dock_box,
    crew_body,
    dock_spec,
    payload_body,
    robot_body,
    start_state,
)
from sim.config import WorldConfig
from sim.energy import DockAccount
from sim.links import Couplings
from sim.sensors import SensorReading, StateBatch
from sim.tables import WorldTables

__all__ = [
    "BATTERY_EXTRA_KEYS",
    "DOCK_DEPTH_M",
    "DOCK_HALF_WIDTH_M",
    "DOCK_NOMINAL_MASS_KG",
    "DOCK_PORT",
    "FREE_KINDS",
    "PAYLOAD_PORT",
    "SPAWN_PENETRATION_TOL_M",
    "BodyInfo",
    "ChargeShare",
    "DockState",
    "Link",
    "NeighbourBatch",
    "SensedObstacle",
    "Stack",
    "World",
    "WorldAPI",
    "WorldEvent",
]

Array = NDArray[np.float64]


class World:
    """The simulated module, its robots, payloads, docks and crew (:class:`sim.api.WorldAPI`).

    A thin composition: the world's state lives in its tables
    (:class:`sim.tables.WorldTables`: MuJoCo's physics, the body records, the port
    table, the contact episodes, the energy accounts); the coupling room
    (:class:`sim.links.Couplings`) and the readings (:mod:`sim.readout`) work on
    them; this class adds and removes bodies, steps the periods and answers.

    Parameters
    ----------
    config : the world's configuration (default: the default module, no noise,
        no motor lag, no drag, seed 0, the default coupling rule and batteries).

    Notes
    -----
    Deterministic: the same configuration and the same sequence of calls give
    bit-identical states, sensor readings and events.

    A robot's battery is ``config.battery`` with any field overridden by its
    vehicle's ``extra`` (keys :data:`BATTERY_EXTRA_KEYS`).

    A subclass with other dynamics (:class:`sim.planar.PlanarWorld`) overrides
    :meth:`_period` (one control period's physics, then :meth:`_after_period`),
    may check adds in :meth:`_add`, and works on :attr:`tables` and
    :attr:`couplings` (their contracts: :mod:`sim.tables`).
    """

    def __init__(self, config: WorldConfig | None = None) -> None:
        cfg = WorldConfig() if config is None else config
        if not isinstance(cfg, WorldConfig):
            raise ValueError(f"config must be a WorldConfig, got {type(config).__name__}")
        self.tables = WorldTables(cfg)
        self.couplings = Couplings(self.tables, self.truth)
        self._rotor_faults: tuple[faults.RotorFault, ...] = ()

    # ------------------------------------------------------------------ clock

    @property
    def config(self) -> WorldConfig:
        return self.tables.config

    @property
    def tick(self) -> int:
        """Control periods stepped so far."""
        return self.tables.tick

    @property
    def time_s(self) -> float:
        """Simulated time: ``tick * control_period_s``."""
        return self.tables.time_s

    # --------------------------------------------------------------- contents

    @property
    def robot_ids(self) -> tuple[str, ...]:
        return tuple(self.tables.robots)

    @property
    def body_ids(self) -> tuple[str, ...]:
        return tuple(self.tables.bodies)

    @property
    def dock_ids(self) -> tuple[str, ...]:
        return tuple(self.tables.docks)

    def kind(self, body_id: str) -> str:
        """``robot``, ``payload``, ``dock`` or ``crew``."""
        return self.tables.body(body_id).kind

    def bodies(self) -> tuple[BodyInfo, ...]:
        """Every body in the world, in the order they were added."""
        t = self.tables
        return tuple(body_info(b, readout.attached_to(t, b.body_id)) for b in t.bodies.values())

    def vehicle(self, robot_id: str) -> Vehicle:
        """The vehicle model a robot was added with."""
        v = self.tables.robot(robot_id).vehicle
        if v is None:  # robots always have one; keeps the type checker honest
            raise ValueError(f"robot {robot_id!r} has no vehicle")
        return v

    def body_vehicle(self, body_id: str) -> Vehicle | None:
        """A body's description as a :class:`Vehicle`: a robot's own; for a payload and a
        dock a rotor-less one with their mass properties, port and envelope (a dock's mass
        is nominal: it never moves); for crew their sphere (a nominal mass: they move on
        their path whatever pushes them).

        The contract: :meth:`sim.api.WorldAPI.body_vehicle`.
        """
        b = self.tables.body(body_id)
        if b.kind == "robot":
            return b.vehicle
        return Vehicle(b.kind, b.mass, (), b.ports, b.radius_m, b.height_m)

    def ports(self, body_id: str) -> tuple[Port, ...]:
        """A body's ports in its body frame."""
        return self.tables.body(body_id).ports

    def port_pose(self, body_id: str, port: str) -> tuple[Array, Array]:
        """A port's world position (3,) m and outward unit axis (3,) now."""
        return self.tables.port_pose(body_id, port)

    def attached_to(self, body_id: str) -> tuple[str, ...]:
        """Ids of the bodies welded to ``body_id`` (sorted), by attach or coupling."""
        return readout.attached_to(self.tables, body_id)

    @property
    def mj_model(self) -> mujoco.MjModel:
        """The compiled model, for read-only inspection (rendering, benchmarks).

        A new object after every structural change (add, remove, attach, detach,
        coupling, uncoupling).
        """
        return self.tables.ph.model

    @property
    def mj_data(self) -> mujoco.MjData:
        """The simulation data, for read-only inspection; replaced like :attr:`mj_model`."""
        return self.tables.ph.data

    # ------------------------------------------------------------- add/remove

    def add_robot(
        self,
        robot_id: str,
        vehicle: Vehicle,
        position_m: ArrayLike,
        quat_wxyz: ArrayLike = (1.0, 0.0, 0.0, 0.0),
        velocity_m_s: ArrayLike = (0.0, 0.0, 0.0),
        omega_rad_s: ArrayLike = (0.0, 0.0, 0.0),
        battery_soc: float = 1.0,
    ) -> None:
        """Add a robot at run time; the others' state is kept.

        The contract: :meth:`sim.api.WorldAPI.add_robot`.
        """
        body = robot_body(robot_id, vehicle, self.config.battery, battery_soc)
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
        port_position_m: ArrayLike | None = None,
        port_axis: ArrayLike = (0.0, 0.0, 1.0),
        mass_declared: bool = True,
    ) -> None:
        """Add a payload: a uniform solid sphere (inertia ``2/5 m r^2``) with one port.

        The contract: :meth:`sim.api.WorldAPI.add_payload`.
        """
        body = payload_body(body_id, mass_kg, radius_m, port_position_m, port_axis, mass_declared)
        self._add(body, position_m, quat_wxyz, velocity_m_s, omega_rad_s)

    def add_dock(
        self,
        dock_id: str,
        port_position_m: ArrayLike,
        port_axis: ArrayLike,
        rated_power_w: float = 100.0,
        link_efficiency: float = 0.95,
        power_on: bool = True,
        half_width_m: float = DOCK_HALF_WIDTH_M,
        depth_m: float = DOCK_DEPTH_M,
    ) -> None:
        """Add a charging dock fixed in the module (:meth:`sim.api.WorldAPI.add_dock`)."""
        t = self.tables
        spec = dock_spec(
            dock_id,
            port_position_m,
            port_axis,
            rated_power_w,
            link_efficiency,
            power_on,
            half_width_m,
            depth_m,
        )
        t.check_new_id(dock_id, f"dock {dock_id!r}")
        check_dock_box(spec, self.config.module)
        f, hw, depth = spec.frame, spec.half_width_m, spec.depth_m
        box = (hw, hw, depth / 2)
        mjcf.add_static_box(t.ph.spec, dock_id, f.position_m, f.quat_wxyz, box, (0, 0, -depth / 2))
        t.bodies[dock_id] = spec.body
        t.docks[dock_id] = f
        t.energy.docks[dock_id] = DockAccount(
            spec.rated_power_w, spec.link_efficiency, spec.power_on
        )
        t.recompile()
        self._reject_overlap(spec.body, f"dock {dock_id!r}", f.position_m)

    def add_crew(
        self, body_id: str, radius_m: float, path: Sequence[Sequence[object]], loop: bool = False
    ) -> None:
        """Add a crew member: a kinematic sphere moving along a piecewise-linear path.

        The contract: :meth:`sim.api.WorldAPI.add_crew`.
        """
        t = self.tables
        what = f"crew {body_id!r}"
        body, crew = crew_body(body_id, radius_m, path, loop)
        t.check_new_id(body_id, what)
        check_crew_path(body, crew, self.config.module)
        start, _ = crew.at(self.time_s)
        mjcf.add_mocap_sphere(t.ph.spec, body_id, body.radius_m, start)
        t.bodies[body_id] = body
        t.crew[body_id] = crew
        t.recompile()
        self._reject_overlap(body, what, np.array(start))

    def remove(self, body_id: str) -> None:
        """Take a body out of the world, with its welds and links."""
        t = self.tables
        t.body(body_id)
        for key in [k for k in t.ph.welds if body_id in k]:
            t.delete_weld(key)
        t.contacts.forget(body_id)
        t.ph.delete_body(body_id)
        t.forget(body_id)
        t.armed.pop(body_id, None)
        t.recompile()

    def _add(
        self,
        body: Body,
        position_m: ArrayLike,
        quat_wxyz: ArrayLike,
        velocity_m_s: ArrayLike,
        omega_rad_s: ArrayLike,
    ) -> None:
        """Add a free body (a subclass may check more first, then call this)."""
        t = self.tables
        what = f"{body.kind} {body.body_id!r}"
        t.check_new_id(body.body_id, what)
        pose = (position_m, velocity_m_s, quat_wxyz, omega_rad_s)
        state = start_state(body, pose, self.config.module)
        r, c = state.rotation, body.com_m
        com_position = state.position_m + r @ c
        com_velocity = state.velocity_m_s + r @ np.cross(state.omega_rad_s, c)
        t.ph.add_free_body(body, com_position, state.quat_wxyz)
        t.bodies[body.body_id] = body
        t.recompile()
        t.ph.place(body, com_position, state.quat_wxyz, com_velocity, state.omega_rad_s)
        self._reject_overlap(body, what, state.position_m)

    def _reject_overlap(self, body: Body, what: str, where: Array) -> None:
        """Undo the add of ``body`` and raise if it starts inside something."""
        t = self.tables
        other = t.ph.penetrated_by(body)
        if other is None:
            return
        t.ph.delete_body(body.body_id)
        t.forget(body.body_id)
        t.recompile()
        raise ValueError(f"{what}: its envelope at {np.asarray(where).tolist()} overlaps {other}")

    # ---------------------------------------------- welds, ports, the coupling graph

    def attach(self, a: str, b: str) -> None:
        """Weld body ``b`` to body ``a`` at their current relative pose.

        The contract: :meth:`sim.api.WorldAPI.attach`.
        """
        self.couplings.attach(a, b)

    def detach(self, a: str, b: str) -> None:
        """Undo :meth:`attach` (or a coupling, without a push); both keep their velocities."""
        self.couplings.detach(a, b)

    def set_armed(self, robot_id: str, ports: Iterable[str]) -> None:
        """Arm exactly these ports of a robot (the others are disarmed).

        The contract: :meth:`sim.api.WorldAPI.set_armed`.
        """
        self.couplings.set_armed(robot_id, ports)

    def armed_ports(self, body_id: str) -> tuple[str, ...]:
        """The armed ports of a body (sorted): a robot's as set, a payload's always,
        a dock's while it is armed."""
        t = self.tables
        b = t.body(body_id)
        if b.kind == "robot":
            return tuple(sorted(t.armed.get(body_id, ())))
        if b.kind == "dock":
            return (DOCK_PORT,) if t.docks[body_id].armed else ()
        return tuple(p.name for p in b.ports)

    def links(self) -> tuple[Link, ...]:
        """Every coupled port pair, sorted by (body_a, body_b)."""
        return tuple(sorted(self.tables.links.values(), key=lambda k: (k.body_a, k.body_b)))

    def stack(self, body_id: str) -> Stack | None:
        """The stack a body is in, or None when it is coupled to nothing."""
        self.tables.body(body_id)
        return self.tables.stack_map().get(body_id)

    def stacks(self) -> tuple[Stack, ...]:
        """Every stack, sorted by id."""
        seen: dict[str, Stack] = {}
        for s in self.tables.stack_map().values():
            seen[s.stack_id] = s
        return tuple(seen[k] for k in sorted(seen))

    def uncouple(
        self,
        body_id: str,
        other_id: str | None = None,
        separation_m_s: float = 0.0,
        requester: str | None = None,
    ) -> tuple[WorldEvent, ...]:
        """Release ``body_id`` from ``other_id`` (from every body coupled to it when None).

        The contract: :meth:`sim.api.WorldAPI.uncouple`.
        """
        return self.couplings.uncouple(body_id, other_id, separation_m_s, requester)

    # ------------------------------------------------------ docks, batteries

    def set_dock_armed(self, dock_id: str, armed: bool) -> None:
        """Arm or disarm a dock's port (the server: while its station is alive)."""
        d = self.tables.dock(dock_id)
        if d.armed != bool(armed):
            d.armed = bool(armed)
            self.tables.refresh_armed()

    def set_dock_power(self, dock_id: str, power_on: bool) -> None:
        """Switch a dock's power (from the next control period on)."""
        self.tables.dock(dock_id)
        self.tables.energy.docks[dock_id].power_on = bool(power_on)

    def dock(self, dock_id: str) -> DockState:
        """A dock's configuration, the last period's flow and its energy accounts."""
        t = self.tables
        d = t.dock(dock_id)
        st = t.stack_map().get(dock_id)
        occupants = () if st is None else tuple(m for m in st.members if m != dock_id)
        return t.energy.docks[dock_id].state(dock_id, d.position_m, d.axis, d.armed, occupants)

    def battery_soc(self, robot_id: str) -> float:
        """A robot's state of charge in [0, 1]."""
        return float(self.tables.energy.soc[self._row(robot_id)])

    def charge_power_w(self, robot_id: str) -> float:
        """Power into a robot's battery from a dock over the last period (W; 0: not charging)."""
        return float(self.tables.energy.charge_w[self._row(robot_id)])

    def power_draw_w(self, robot_id: str) -> float:
        """A robot's own consumption (avionics and rotors) over the last period (W)."""
        return float(self.tables.energy.consumption_w[self._row(robot_id)])

    def battery_batch(self, robot_ids: Sequence[str] | None = None) -> tuple[Array, Array]:
        """States of charge (R,) and charge powers (R,) W of several robots
        (default: all, in the order they were added)."""
        _, rows = self.tables.rows(robot_ids)
        energy = self.tables.energy
        return energy.soc[rows].copy(), energy.charge_w[rows].copy()

    def battery_params(self, robot_id: str) -> battery.BatteryParams:
        """The battery parameters a robot flies with."""
        p = self.tables.robot(robot_id).battery
        assert p is not None  # every robot has one
        return p

    def set_battery_soc(self, robot_id: str, soc: float) -> None:
        """Set a robot's state of charge (tests, scenarios that start mid-mission)."""
        k = self._row(robot_id)
        self.tables.energy.set_soc(k, fraction(soc, f"robot {robot_id!r}: battery_soc"))

    def _row(self, robot_id: str) -> int:
        return self.tables.ph.row[self.tables.robot(robot_id).body_id]

    # ------------------------------------------------------------------- step

    def step(
        self, commands: Mapping[str, ArrayLike] | None = None, n_periods: int = 1
    ) -> tuple[WorldEvent, ...]:
        """Advance ``n_periods`` control periods holding the rotor commands.

        The contract: :meth:`sim.api.WorldAPI.step`.
        """
        if isinstance(n_periods, bool) or not isinstance(n_periods, int) or n_periods < 1:
            raise ValueError(f"n_periods must be an integer >= 1, got {n_periods!r}")
        t = self.tables
        u_cmd = t.ph.command_array({} if commands is None else commands, t.robot)
        events: list[WorldEvent] = []
        for _ in range(n_periods):
            u = u_cmd
            if self._rotor_faults:  # a broken rotor does what it does, whatever it is told
                u = faults.apply_faults(u_cmd, self._fault_rows(), self._rotor_faults, self.time_s)
            self._period(u, events)
        return tuple(events)

    def add_rotor_fault(self, fault: faults.RotorFault) -> None:
        """Break one rotor from ``fault.time_s`` on (:mod:`sim.faults`).

        Raises
        ------
        ValueError naming the robot (unknown) or the rotor (out of range).
        """
        n = self.vehicle(fault.robot_id).n_rotors
        if fault.rotor >= n:
            raise ValueError(
                f"fault on robot {fault.robot_id!r}: rotor {fault.rotor} out of range 0..{n - 1}"
            )
        self._rotor_faults = (*self._rotor_faults, fault)

    @property
    def rotor_faults(self) -> tuple[faults.RotorFault, ...]:
        """The faults injected so far (active or to come)."""
        return self._rotor_faults

    def _fault_rows(self) -> dict[str, int]:
        return {rid: k for rid, (k, _n) in self.tables.ph.command_slots.items()}

    def _motors(self, u_cmd: Array) -> Array:
        """The commands with the motors of robots with an empty battery off."""
        energy = self.tables.energy
        if energy.any_empty:
            return np.where((energy.soc <= 0.0)[:, None], 0.0, u_cmd)
        return u_cmd

    def _period(self, u_cmd: Array, events: list[WorldEvent]) -> None:
        """One control period: physics, then the bookkeeping after it."""
        t = self.tables
        u_cmd = self._motors(u_cmd)
        crew = tuple(t.crew.values())
        shaft, diverged = t.ph.period(u_cmd, crew, self.time_s, self.couplings.collect_contacts)
        t.tick += 1
        if diverged:
            raise RuntimeError(
                f"physics diverged before tick {t.tick} (t = {self.time_s:.3f} s): "
                "MuJoCo reset the state"
            )
        self._after_period(shaft, events)

    def _after_period(self, shaft: Array, events: list[WorldEvent]) -> None:
        """The bookkeeping after a period's physics (``shaft``: (B, N) mean ``|u|^1.5``):
        batteries and docks, couplings, contact episodes."""
        t = self.tables
        stacks = t.stack_map() if t.docks else {}
        dock_stacks = {d: stacks[d] for d in t.docks if d in stacks}
        for kind, body, detail in t.energy.update(shaft, bool(t.robots), dock_stacks, t.kind_of):
            events.append(t.event(kind, (body,), detail))
        self.couplings.check_couplings(events)
        self.couplings.finish_contacts(events)

    # ---------------------------------------------------------------- reading

    def truth(self, body_id: str) -> RigidBodyState:
        """The true state of any body (see the module docstring for conventions)."""
        return readout.truth_batch(self.tables, [body_id]).state(0)

    def sensors(self, robot_id: str) -> SensorReading:
        """A robot's sensor reading now: the true state plus the configured noise.

        The noise depends only on (seed, robot id, tick): reading twice in one
        tick gives the same reading, and so does :meth:`sensors_batch`.
        """
        batch = readout.sensors_batch(self.tables, [robot_id])
        return SensorReading(robot_id, batch.tick, batch.time_s, batch.state(0))

    def truth_batch(self, body_ids: Sequence[str] | None = None) -> StateBatch:
        """True states of several bodies (default: all, in the order they were added).

        The contract: :meth:`sim.api.WorldAPI.truth_batch`.
        """
        return readout.truth_batch(self.tables, body_ids)

    def sensors_batch(self, robot_ids: Sequence[str] | None = None) -> StateBatch:
        """Sensor readings of several robots (default: all, in the order they were added)."""
        return readout.sensors_batch(self.tables, robot_ids)

    def neighbours_batch(self) -> NeighbourBatch:
        """The other robots every robot senses now: one (R, R) distance matrix.

        The contract: :meth:`sim.api.WorldAPI.neighbours_batch`.
        """
        return readout.neighbours_batch(self.tables)

    def obstacles_batch(
        self, robot_ids: Sequence[str] | None = None
    ) -> dict[str, tuple[SensedObstacle, ...]]:
        """The crew members each robot senses now (a proximity sensor's stand-in).

        The contract: :meth:`sim.api.WorldAPI.obstacles_batch`.
        """
        return readout.obstacles_batch(self.tables, robot_ids)

    def rotor_commands(self, robot_id: str) -> Array:
        """The rotors' commands over the last physics step, after clipping and lag, (N,)."""
        return readout.rotor_commands(self.tables, robot_id)

    def rotor_forces_world(self, robot_id: str) -> tuple[Array, Array]:
        """Each rotor's thrust now, in the world: points (N, 3) in m and forces (N, 3) in N."""
        return readout.rotor_forces_world(self.tables, robot_id)

    def momentum(self, body_ids: Sequence[str] | None = None) -> tuple[Array, Array]:
        """Linear momentum (3,) kg m/s and angular momentum about the world origin (3,)
        kg m^2/s of free bodies (default: all robots and payloads)."""
        return readout.momentum(self.tables, body_ids)
