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

import math
from collections.abc import Iterable, Mapping, Sequence

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from cobot import so3
from cobot.scenario import ID_RE
from cobot.state import RigidBodyState
from cobot.validators import fraction, nonneg
from cobot.vehicle import Port, Vehicle
from sim import battery, coupling, faults, forces, mjcf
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
    Crew,
    DockFrame,
    body_info,
    check_crew_path,
    check_dock_box,
    crew_body,
    dock_spec,
    payload_body,
    robot_body,
    sense_crew,
    start_state,
)
from sim.config import WorldConfig
from sim.contacts import ContactEpisodes
from sim.energy import DockAccount, EnergyAccounts
from sim.graph import link_of, split_stack, stack_map
from sim.physics import Physics
from sim.ports import PortOwner, PortTable
from sim.sensors import NoiseDraws, SensorReading, StateBatch, apply_noise, robot_key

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

    A composition: MuJoCo holds the physics; the port table (:mod:`sim.ports`),
    the contact episodes (:mod:`sim.contacts`) and the energy accounts
    (:mod:`sim.energy`) are handed what they need and return decisions, which
    this class applies.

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
    """

    def __init__(self, config: WorldConfig | None = None) -> None:
        self._config = WorldConfig() if config is None else config
        if not isinstance(self._config, WorldConfig):
            raise ValueError(f"config must be a WorldConfig, got {type(config).__name__}")
        self._rule = self._config.coupling_rule
        self._gap_ticks = round(self._config.contact_gap_s / self._config.control_period_s)
        self._ph = Physics(self._config)
        self._bodies: dict[str, Body] = {}
        self._docks: dict[str, DockFrame] = {}
        self._crew: dict[str, Crew] = {}
        self._robots: list[str] = []
        self._links: dict[frozenset[str], Link] = {}
        self._armed: dict[str, frozenset[str]] = {}
        self._contacts = ContactEpisodes(self._gap_ticks)
        self._energy = EnergyAccounts(self._config.control_period_s)
        self._stacks: dict[str, Stack] | None = None
        self._tick = 0
        self._draws = NoiseDraws()
        self._noise_keys: dict[str, int] = {}
        self._rotor_faults: tuple[faults.RotorFault, ...] = ()
        self._relayout()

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

    @property
    def dock_ids(self) -> tuple[str, ...]:
        return tuple(self._docks)

    def kind(self, body_id: str) -> str:
        """``robot``, ``payload``, ``dock`` or ``crew``."""
        return self._body(body_id).kind

    def bodies(self) -> tuple[BodyInfo, ...]:
        """Every body in the world, in the order they were added."""
        return tuple(body_info(b, self.attached_to(b.body_id)) for b in self._bodies.values())

    def vehicle(self, robot_id: str) -> Vehicle:
        """The vehicle model a robot was added with."""
        v = self._robot(robot_id).vehicle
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
        b = self._body(body_id)
        if b.kind == "robot":
            return b.vehicle
        return Vehicle(b.kind, b.mass, (), b.ports, b.radius_m, b.height_m)

    def ports(self, body_id: str) -> tuple[Port, ...]:
        """A body's ports in its body frame."""
        return self._body(body_id).ports

    def port_pose(self, body_id: str, port: str) -> tuple[Array, Array]:
        """A port's world position (3,) m and outward unit axis (3,) now."""
        k = self._port_index(body_id, port)
        idx = np.array([k], dtype=np.intp)
        pos, axis, _, _ = self._ports.world_states(idx, self._ph.qpos7, self._ph.qvel6)
        return pos[0], axis[0]

    def attached_to(self, body_id: str) -> tuple[str, ...]:
        """Ids of the bodies welded to ``body_id`` (sorted), by attach or coupling."""
        self._body(body_id)
        return tuple(sorted(next(iter(k - {body_id})) for k in self._ph.welds if body_id in k))

    @property
    def mj_model(self) -> mujoco.MjModel:
        """The compiled model, for read-only inspection (rendering, benchmarks).

        A new object after every structural change (add, remove, attach, detach,
        coupling, uncoupling).
        """
        return self._ph.model

    @property
    def mj_data(self) -> mujoco.MjData:
        """The simulation data, for read-only inspection; replaced like :attr:`mj_model`."""
        return self._ph.data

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
        body = robot_body(robot_id, vehicle, self._config.battery, battery_soc)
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
        self._check_new_id(dock_id, f"dock {dock_id!r}")
        check_dock_box(spec, self._config.module)
        f, hw, depth = spec.frame, spec.half_width_m, spec.depth_m
        box = (hw, hw, depth / 2)
        mjcf.add_static_box(
            self._ph.spec, dock_id, f.position_m, f.quat_wxyz, box, (0, 0, -depth / 2)
        )
        self._bodies[dock_id] = spec.body
        self._docks[dock_id] = f
        self._energy.docks[dock_id] = DockAccount(
            spec.rated_power_w, spec.link_efficiency, spec.power_on
        )
        self._recompile()
        self._reject_overlap(spec.body, f"dock {dock_id!r}", f.position_m)

    def add_crew(
        self, body_id: str, radius_m: float, path: Sequence[Sequence[object]], loop: bool = False
    ) -> None:
        """Add a crew member: a kinematic sphere moving along a piecewise-linear path.

        The contract: :meth:`sim.api.WorldAPI.add_crew`.
        """
        what = f"crew {body_id!r}"
        body, crew = crew_body(body_id, radius_m, path, loop)
        self._check_new_id(body_id, what)
        check_crew_path(body, crew, self._config.module)
        start, _ = crew.at(self.time_s)
        mjcf.add_mocap_sphere(self._ph.spec, body_id, body.radius_m, start)
        self._bodies[body_id] = body
        self._crew[body_id] = crew
        self._recompile()
        self._reject_overlap(body, what, np.array(start))

    def remove(self, body_id: str) -> None:
        """Take a body out of the world, with its welds and links."""
        self._body(body_id)
        for key in [k for k in self._ph.welds if body_id in k]:
            self._delete_weld(key)
        self._contacts.forget(body_id)
        self._ph.delete_body(body_id)
        del self._bodies[body_id]
        self._docks.pop(body_id, None)
        self._energy.docks.pop(body_id, None)
        self._crew.pop(body_id, None)
        self._armed.pop(body_id, None)
        self._recompile()

    # ---------------------------------------------------------- attach/detach

    def attach(self, a: str, b: str) -> None:
        """Weld body ``b`` to body ``a`` at their current relative pose.

        The contract: :meth:`sim.api.WorldAPI.attach`.
        """
        ba, bb = self._body(a), self._body(b)
        if a == b:
            raise ValueError(f"cannot attach body {a!r} to itself")
        for x in (ba, bb):
            if x.kind == "crew":
                raise ValueError(f"cannot attach crew {x.body_id!r}: it follows its path")
        if ba.kind == "dock" and bb.kind == "dock":
            raise ValueError(f"cannot attach dock {a!r} to dock {b!r}: both are fixed")
        key = frozenset((a, b))
        if key in self._ph.welds:
            raise ValueError(f"bodies {a!r} and {b!r} are already attached")
        self._add_weld(a, b)
        self._recompile()

    def detach(self, a: str, b: str) -> None:
        """Undo :meth:`attach` (or a coupling, without a push); both keep their velocities."""
        self._body(a)
        self._body(b)
        key = frozenset((a, b))
        if key not in self._ph.welds:
            raise ValueError(f"bodies {a!r} and {b!r} are not attached")
        self._delete_weld(key)
        self._recompile()

    # ------------------------------------------------------------ ports, armed

    def set_armed(self, robot_id: str, ports: Iterable[str]) -> None:
        """Arm exactly these ports of a robot (the others are disarmed).

        The contract: :meth:`sim.api.WorldAPI.set_armed`.
        """
        b = self._robot(robot_id)
        if isinstance(ports, str):
            raise ValueError(f"robot {robot_id!r}: ports must be a collection of names")
        wanted = frozenset(ports)
        names = {p.name for p in b.ports}
        for p in sorted(wanted, key=str):
            if p not in names:
                raise ValueError(f"robot {robot_id!r} has no port {p!r} (ports: {sorted(names)})")
        if self._armed.get(robot_id, frozenset()) != wanted:
            self._armed[robot_id] = wanted
            self._refresh_armed()

    def armed_ports(self, body_id: str) -> tuple[str, ...]:
        """The armed ports of a body (sorted): a robot's as set, a payload's always,
        a dock's while it is armed."""
        b = self._body(body_id)
        if b.kind == "robot":
            return tuple(sorted(self._armed.get(body_id, ())))
        if b.kind == "dock":
            return (DOCK_PORT,) if self._docks[body_id].armed else ()
        return tuple(p.name for p in b.ports)

    def set_dock_armed(self, dock_id: str, armed: bool) -> None:
        """Arm or disarm a dock's port (the server: while its station is alive)."""
        d = self._dock(dock_id)
        if d.armed != bool(armed):
            d.armed = bool(armed)
            self._refresh_armed()

    def set_dock_power(self, dock_id: str, power_on: bool) -> None:
        """Switch a dock's power (from the next control period on)."""
        self._dock(dock_id)
        self._energy.docks[dock_id].power_on = bool(power_on)

    def dock(self, dock_id: str) -> DockState:
        """A dock's configuration, the last period's flow and its energy accounts."""
        d = self._dock(dock_id)
        st = self._stack_map().get(dock_id)
        occupants = () if st is None else tuple(m for m in st.members if m != dock_id)
        return self._energy.docks[dock_id].state(dock_id, d.position_m, d.axis, d.armed, occupants)

    # ------------------------------------------------------- the coupling graph

    def links(self) -> tuple[Link, ...]:
        """Every coupled port pair, sorted by (body_a, body_b)."""
        return tuple(sorted(self._links.values(), key=lambda k: (k.body_a, k.body_b)))

    def stack(self, body_id: str) -> Stack | None:
        """The stack a body is in, or None when it is coupled to nothing."""
        self._body(body_id)
        return self._stack_map().get(body_id)

    def stacks(self) -> tuple[Stack, ...]:
        """Every stack, sorted by id."""
        seen: dict[str, Stack] = {}
        for s in self._stack_map().values():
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
        self._body(body_id)
        try:
            sep = nonneg(separation_m_s, "separation_m_s")
        except ValueError as exc:
            raise ValueError(f"uncouple {body_id!r}: {exc}") from None
        if other_id is not None:
            self._body(other_id)
            key = frozenset((body_id, other_id))
            if key not in self._links:
                raise ValueError(f"body {body_id!r} is not coupled to {other_id!r}")
            keys = [key]
        else:
            keys = sorted(
                (k for k in self._links if body_id in k), key=lambda k: sorted(k - {body_id})
            )
            if not keys:
                raise ValueError(f"body {body_id!r} is not coupled to anything")
        old = self._stack_map()[body_id]
        released = [self._links[k] for k in keys]
        velocities = self._separation_velocities(old, keys, released, sep)
        for k in keys:
            self._delete_weld(k)
        self._recompile()
        for m, (v, w) in velocities.items():
            k = self._ph.row[m]
            self._ph.qvel6[k, :3] = v
            self._ph.qvel6[k, 3:] = w
        events = []
        for k, x in zip(keys, released, strict=True):
            self._contacts.released(k, self._tick)
            other = x.body_b if x.body_a == body_id else x.body_a
            ports = [x.port_a, x.port_b] if x.body_a == body_id else [x.port_b, x.port_a]
            detail: dict[str, object] = {
                "ports": ports,
                "stack_id": old.stack_id,
                "separation_m_s": sep,
                "requester": requester,
            }
            events.append(self._event("uncoupled", (body_id, other), detail))
        return tuple(events)

    def _separation_velocities(
        self,
        old: Stack,
        keys: Sequence[frozenset[str]],
        released: Sequence[Link],
        sep: float,
    ) -> dict[str, tuple[Array, Array]]:
        """Each free member's velocity and body angular velocity once the ``released``
        links of stack ``old`` open at ``sep`` m/s (:func:`sim.coupling.separation_impulses`)."""
        kept = [(x.body_a, x.body_b) for k, x in self._links.items() if k not in set(keys)]
        groups, part_of_body = split_stack(old.members, kept)
        parts = [self._part(g) for g in groups]
        releases = []
        for x in released:
            pa, axis = self.port_pose(x.body_a, x.port_a)
            pb, _ = self.port_pose(x.body_b, x.port_b)
            ia, ib = part_of_body[x.body_a], part_of_body[x.body_b]
            releases.append(coupling.Release(ia, ib, (pa + pb) / 2, axis))
        impulses = coupling.separation_impulses(parts, releases, sep)
        velocities: dict[str, tuple[Array, Array]] = {}
        for i, (g, part) in enumerate(zip(groups, parts, strict=True)):
            dv, dw = coupling.impulse_response(part, i, releases, impulses)
            for m in g:
                if self._bodies[m].kind not in FREE_KINDS:
                    continue
                k = self._ph.row[m]
                c = self._ph.qpos7[k, :3]
                r = so3.quat_to_rot(self._ph.qpos7[k, 3:])
                v = self._ph.qvel6[k, :3] + dv + np.cross(dw, c - part.com_m)
                velocities[m] = (v, self._ph.qvel6[k, 3:] + r.T @ dw)
        return velocities

    # --------------------------------------------------------------- batteries

    def battery_soc(self, robot_id: str) -> float:
        """A robot's state of charge in [0, 1]."""
        return float(self._energy.soc[self._ph.row[self._robot(robot_id).body_id]])

    def charge_power_w(self, robot_id: str) -> float:
        """Power into a robot's battery from a dock over the last period (W; 0: not charging)."""
        return float(self._energy.charge_w[self._ph.row[self._robot(robot_id).body_id]])

    def power_draw_w(self, robot_id: str) -> float:
        """A robot's own consumption (avionics and rotors) over the last period (W)."""
        return float(self._energy.consumption_w[self._ph.row[self._robot(robot_id).body_id]])

    def battery_batch(self, robot_ids: Sequence[str] | None = None) -> tuple[Array, Array]:
        """States of charge (R,) and charge powers (R,) W of several robots
        (default: all, in the order they were added)."""
        ids = tuple(self._robots) if robot_ids is None else tuple(robot_ids)
        rows = np.array([self._ph.row[self._robot(r).body_id] for r in ids], dtype=np.intp)
        return self._energy.soc[rows].copy(), self._energy.charge_w[rows].copy()

    def battery_params(self, robot_id: str) -> battery.BatteryParams:
        """The battery parameters a robot flies with."""
        p = self._robot(robot_id).battery
        assert p is not None  # every robot has one
        return p

    def set_battery_soc(self, robot_id: str, soc: float) -> None:
        """Set a robot's state of charge (tests, scenarios that start mid-mission)."""
        k = self._ph.row[self._robot(robot_id).body_id]
        self._energy.set_soc(k, fraction(soc, f"robot {robot_id!r}: battery_soc"))

    # ------------------------------------------------------------------- step

    def step(
        self, commands: Mapping[str, ArrayLike] | None = None, n_periods: int = 1
    ) -> tuple[WorldEvent, ...]:
        """Advance ``n_periods`` control periods holding the rotor commands.

        The contract: :meth:`sim.api.WorldAPI.step`.
        """
        if isinstance(n_periods, bool) or not isinstance(n_periods, int) or n_periods < 1:
            raise ValueError(f"n_periods must be an integer >= 1, got {n_periods!r}")
        u_cmd = self._ph.command_array({} if commands is None else commands, self._robot)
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
        n = self._robot(fault.robot_id).vehicle.n_rotors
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
        return {rid: k for rid, (k, _n) in self._ph.command_slots.items()}

    def _period(self, u_cmd: Array, events: list[WorldEvent]) -> None:
        """One control period: physics, then the bookkeeping after it."""
        if self._energy.any_empty:  # empty batteries: motors off
            u_cmd = np.where((self._energy.soc <= 0.0)[:, None], 0.0, u_cmd)
        crew = tuple(self._crew.values())
        shaft, diverged = self._ph.period(u_cmd, crew, self.time_s, self._collect_contacts)
        self._tick += 1
        if diverged:
            raise RuntimeError(
                f"physics diverged before tick {self._tick} (t = {self.time_s:.3f} s): "
                "MuJoCo reset the state"
            )
        self._account_energy(shaft, events)
        self._check_couplings(events)
        self._finish_contacts(events)

    # -------------------------------------------------- after-period bookkeeping

    def _account_energy(self, shaft: Array, events: list[WorldEvent]) -> None:
        """Batteries and docks over the period (``shaft``: (B, N) mean ``|u|^1.5``)."""
        stacks = self._stack_map() if self._docks else {}
        dock_stacks = {d: stacks[d] for d in self._docks if d in stacks}
        for kind, body, detail in self._energy.update(
            shaft, bool(self._robots), dock_stacks, self._kind_of
        ):
            events.append(self._event(kind, (body,), detail))

    def _check_couplings(self, events: list[WorldEvent]) -> None:
        """Couple every port pair that meets the rule now (nearest pairs first)."""
        if self._contacts.blocked:
            self._contacts.expire(self._ports_near)
        if self._ports.cand.size < 2:
            return
        rot = self._ph.rotations()
        for p in self._ports.proposals(self._ph.qpos7, self._ph.qvel6, rot, self._rule):
            ports = self._ports  # rebuilt by every coupling; the rows stay
            if ports.busy[p.i] or ports.busy[p.j]:
                continue
            key = frozenset((p.port_1[0], p.port_2[0]))
            if self._coupled(*key):
                continue
            if key in self._contacts.blocked:
                continue  # uncoupled or a failed contact: apart first
            if self._contacts.failed_at_impact(key):
                continue  # hit this period and failed the rule at impact
            events.append(self._couple(p.port_1, p.port_2, p.distance_m, p.angle_deg, p.speed_m_s))

    def _couple(
        self,
        port_1: tuple[str, str],
        port_2: tuple[str, str],
        distance_m: float,
        angle_deg: float,
        speed_m_s: float,
    ) -> WorldEvent:
        """Join two bodies at these ports: inelastic join, weld, link, event."""
        (a, pa), (b, pb) = sorted((port_1, port_2))
        sa, sb = self._stack_map().get(a), self._stack_map().get(b)
        members = sorted({*(sa.members if sa else (a,)), *(sb.members if sb else (b,))})
        anchored = any(self._bodies[x].kind == "dock" for x in members)
        free = [x for x in members if self._bodies[x].kind in FREE_KINDS]
        rows = np.array([self._ph.row[x] for x in free], dtype=np.intp)
        q7, v6 = self._ph.qpos7[rows], self._ph.qvel6[rows]
        rot = so3.quat_to_rot(q7[:, 3:])
        masses = np.array([self._bodies[x].mass.mass_kg for x in free])
        inertia = np.array([self._bodies[x].mass.inertia for x in free])
        v, w = coupling.inelastic_join(
            masses, q7[:, :3], rot, inertia, v6[:, :3], v6[:, 3:], fixed=anchored
        )
        link = link_of((a, pa), (b, pb), self.truth(a), self.truth(b))
        self._add_weld(a, b)
        self._links[frozenset((a, b))] = link
        self._recompile()
        for x, vi, wi in zip(free, v, w, strict=True):
            k = self._ph.row[x]
            self._ph.qvel6[k, :3] = vi
            self._ph.qvel6[k, 3:] = wi
        st = self._stack_map()[a]
        detail: dict[str, object] = {
            "ports": [pa, pb],
            "stack_id": st.stack_id,
            "members": list(st.members),
            "relative_speed_m_s": speed_m_s,
            "distance_m": distance_m,
            "angle_deg": angle_deg,
            "anchored": st.anchored,
        }
        return self._event("coupled", (a, b), detail)

    def _ports_near(self, a: str, b: str) -> bool:
        """Whether some port of ``a`` is within the capture range of one of ``b``."""
        return self._ports.within(a, b, self._rule.distance_m, self._ph.qpos7, self._ph.qvel6)

    def _coupled(self, a: str, b: str) -> bool:
        return frozenset((a, b)) in self._ph.welds or self._same_stack(a, b)

    def _collect_contacts(self, m: mujoco.MjModel, d: mujoco.MjData) -> None:
        """Note the body pairs touching in this physics step (walls aside)."""
        n = d.ncon
        b1 = m.geom_bodyid[d.contact.geom1[:n]]
        b2 = m.geom_bodyid[d.contact.geom2[:n]]
        keep = (b1 > 0) & (b2 > 0) & (b1 != b2)
        if not keep.any():
            return
        names = self._ph.bid_name
        pairs = set(zip(b1[keep].tolist(), b2[keep].tolist(), strict=True))
        self._contacts.touching(
            ((names[x], names[y]) for x, y in pairs), self._tick + 1, self._contact_detail
        )

    def _finish_contacts(self, events: list[WorldEvent]) -> None:
        """Publish new contact episodes that did not end in a coupling."""
        for a, b, detail in self._contacts.finish(self._tick, self._coupled, self._contact_detail):
            events.append(self._event("contact", (a, b), detail))

    def _contact_detail(self, a: str, b: str) -> dict[str, object]:
        """Why bodies a and b touching do not couple, judged on their nearest port pair."""
        blocked = frozenset((a, b)) in self._contacts.blocked
        return self._ports.contact_detail(a, b, self._ph.qpos7, self._ph.qvel6, self._rule, blocked)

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
        """True states of several bodies (default: all, in the order they were added).

        The contract: :meth:`sim.api.WorldAPI.truth_batch`.
        """
        ids = tuple(self._bodies) if body_ids is None else tuple(body_ids)
        row = self._ph.row
        if not self._docks and not self._crew:
            rows = np.array([row[self._body(b).body_id] for b in ids], dtype=np.intp)
            return StateBatch(ids, self._tick, self.time_s, *self._ph.states(rows))
        n = len(ids)
        p, v, w = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
        q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
        free = [i for i, b in enumerate(ids) if self._body(b).kind in FREE_KINDS]
        if free:
            rows = np.array([row[ids[i]] for i in free], dtype=np.intp)
            p[free], v[free], q[free], w[free] = self._ph.states(rows)
        for i, b in enumerate(ids):
            if b in self._docks:
                p[i], q[i] = self._docks[b].position_m, self._docks[b].quat_wxyz
            elif b in self._crew:
                p[i], v[i] = self._crew[b].at(self.time_s)
        return StateBatch(ids, self._tick, self.time_s, p, v, q, w)

    def sensors_batch(self, robot_ids: Sequence[str] | None = None) -> StateBatch:
        """Sensor readings of several robots (default: all, in the order they were added)."""
        ids = tuple(self._robots) if robot_ids is None else tuple(robot_ids)
        rows = np.array([self._ph.row[self._robot(r).body_id] for r in ids], dtype=np.intp)
        p, v, q, w = self._ph.states(rows)
        noise = self._config.noise
        if not noise.is_zero and len(ids):
            keys = [self._noise_keys[r] for r in ids]
            z = self._draws.draw(self._config.seed, keys, self._tick)
            p, v, q, w = apply_noise(p, v, q, w, z, noise)
        return StateBatch(ids, self._tick, self.time_s, p, v, q, w)

    def neighbours_batch(self) -> NeighbourBatch:
        """The other robots every robot senses now: one (R, R) distance matrix.

        The contract: :meth:`sim.api.WorldAPI.neighbours_batch`.
        """
        ids = tuple(self._robots)
        cfg = self._config
        rows = np.array([self._ph.row[self._robot(r).body_id] for r in ids], dtype=np.intp)
        p, v = self._ph.states(rows)[:2]
        radius = np.array([math.hypot(b.radius_m, b.height_m / 2.0) for b in map(self._robot, ids)])
        n = len(ids)
        if n < 2 or cfg.max_neighbours == 0:
            return NeighbourBatch(ids, p, v, radius, ((),) * n)
        rel = p[None, :, :] - p[:, None, :]
        gap = np.sqrt(np.einsum("ijk,ijk->ij", rel, rel)) - radius[None, :]  # (R, R)
        np.fill_diagonal(gap, np.inf)
        order = np.argsort(gap, axis=1, kind="stable")[:, : cfg.max_neighbours]
        inside = np.take_along_axis(gap, order, axis=1) <= cfg.neighbour_range_m
        near = tuple(tuple(o[m].tolist()) for o, m in zip(order, inside, strict=True))
        return NeighbourBatch(ids, p, v, radius, near)

    def obstacles_batch(
        self, robot_ids: Sequence[str] | None = None
    ) -> dict[str, tuple[SensedObstacle, ...]]:
        """The crew members each robot senses now (a proximity sensor's stand-in).

        The contract: :meth:`sim.api.WorldAPI.obstacles_batch`.
        """
        ids = tuple(self._robots) if robot_ids is None else tuple(robot_ids)
        cfg = self._config
        if not self._crew or not ids or cfg.max_obstacles == 0:
            return {}
        rows = np.array([self._ph.row[self._robot(r).body_id] for r in ids], dtype=np.intp)
        p_r = self._ph.states(rows)[0]
        crew = sorted(self._crew)  # by id: ties between equal distances break by id
        radius = [self._bodies[c].radius_m for c in crew]
        return sense_crew(ids, p_r, crew, [self._crew[c] for c in crew], radius, self.time_s, cfg)

    def rotor_commands(self, robot_id: str) -> Array:
        """The rotors' commands over the last physics step, after clipping and lag, (N,)."""
        k = self._ph.row[self._robot(robot_id).body_id]
        return self._ph.u_rotor[k, : self.vehicle(robot_id).n_rotors].copy()

    def rotor_forces_world(self, robot_id: str) -> tuple[Array, Array]:
        """Each rotor's thrust now, in the world: points (N, 3) in m and forces (N, 3) in N."""
        vehicle = self.vehicle(robot_id)
        s = self.truth(robot_id)
        points, f, _ = forces.rotor_forces(vehicle, self.rotor_commands(robot_id))
        r = s.rotation
        return s.position_m + points @ r.T, f @ r.T

    def momentum(self, body_ids: Sequence[str] | None = None) -> tuple[Array, Array]:
        """Linear momentum (3,) kg m/s and angular momentum about the world origin (3,)
        kg m^2/s of free bodies (default: all robots and payloads)."""
        ids = self._ph.order if body_ids is None else list(body_ids)
        rows = np.array([self._ph.row[self._free(b).body_id] for b in ids], dtype=np.intp)
        m = np.array([self._bodies[b].mass.mass_kg for b in ids])
        j = np.array([self._bodies[b].mass.inertia for b in ids]).reshape(len(ids), 3, 3)
        return self._ph.momentum(rows, m, j)

    # ------------------------------------------------------------ internals

    def _body(self, body_id: str) -> Body:
        try:
            return self._bodies[body_id]
        except (KeyError, TypeError):
            raise ValueError(f"unknown body {body_id!r} (bodies: {sorted(self._bodies)})") from None

    def _robot(self, robot_id: str) -> Body:
        b = self._bodies.get(robot_id) if isinstance(robot_id, str) else None
        if b is None:
            raise ValueError(f"unknown robot {robot_id!r} (robots: {self._robots})")
        if b.kind != "robot":
            raise ValueError(f"{robot_id!r} is a {b.kind}, not a robot")
        return b

    def _free(self, body_id: str) -> Body:
        b = self._body(body_id)
        if b.kind not in FREE_KINDS:
            raise ValueError(f"{body_id!r} is a {b.kind}, not a robot or payload")
        return b

    def _dock(self, dock_id: str) -> DockFrame:
        d = self._docks.get(dock_id) if isinstance(dock_id, str) else None
        if d is None:
            raise ValueError(f"unknown dock {dock_id!r} (docks: {sorted(self._docks)})")
        return d

    def _port_index(self, body_id: str, port: str) -> int:
        b = self._body(body_id)
        k = self._ports.index.get((body_id, port)) if isinstance(port, str) else None
        if k is None:
            names = [p.name for p in b.ports]
            raise ValueError(f"body {body_id!r} has no port {port!r} (ports: {names})")
        return k

    def _check_new_id(self, body_id: str, what: str) -> None:
        if not isinstance(body_id, str) or not ID_RE.match(body_id):
            raise ValueError(f"{what}: id must be 1-64 characters of A-Z a-z 0-9 _ -")
        if body_id in self._bodies:
            raise ValueError(f"{what}: a body with this id already exists")

    def _add(
        self,
        body: Body,
        position_m: ArrayLike,
        quat_wxyz: ArrayLike,
        velocity_m_s: ArrayLike,
        omega_rad_s: ArrayLike,
    ) -> None:
        what = f"{body.kind} {body.body_id!r}"
        self._check_new_id(body.body_id, what)
        pose = (position_m, velocity_m_s, quat_wxyz, omega_rad_s)
        state = start_state(body, pose, self._config.module)
        r, c = state.rotation, body.com_m
        com_position = state.position_m + r @ c
        com_velocity = state.velocity_m_s + r @ np.cross(state.omega_rad_s, c)
        self._ph.add_free_body(body, com_position, state.quat_wxyz)
        self._bodies[body.body_id] = body
        self._recompile()
        self._ph.place(body, com_position, state.quat_wxyz, com_velocity, state.omega_rad_s)
        self._reject_overlap(body, what, state.position_m)

    def _reject_overlap(self, body: Body, what: str, where: Array) -> None:
        """Undo the add of ``body`` and raise if it starts inside something."""
        other = self._ph.penetrated_by(body)
        if other is None:
            return
        self._ph.delete_body(body.body_id)
        del self._bodies[body.body_id]
        self._docks.pop(body.body_id, None)
        self._energy.docks.pop(body.body_id, None)
        self._crew.pop(body.body_id, None)
        self._recompile()
        raise ValueError(f"{what}: its envelope at {np.asarray(where).tolist()} overlaps {other}")

    def _frame_pose(self, body_id: str) -> Array:
        """The MuJoCo frame's pose as (7,) ``[p; q_wxyz]``: a free body's centre of mass
        and attitude, a dock's port frame."""
        b = self._body(body_id)
        if b.kind == "dock":
            d = self._docks[body_id]
            return np.concatenate([d.position_m, d.quat_wxyz])
        return self._ph.data.qpos[b.qadr : b.qadr + 7].copy()

    def _add_weld(self, a: str, b: str) -> None:
        self._ph.add_weld(a, b, self._frame_pose(a), self._frame_pose(b))

    def _delete_weld(self, key: frozenset[str]) -> None:
        self._ph.delete_weld(key)
        self._links.pop(key, None)

    def _recompile(self) -> None:
        old_row = self._ph.recompile(self._bodies, self._crew, self._docks, self.time_s)
        self._relayout(keep_from=old_row)

    def _relayout(self, keep_from: Mapping[str, int] | None = None) -> None:
        """After a (re)compile: the rooms' rows and tables (``keep_from``: the rows
        before, whose battery states carry over)."""
        if keep_from is None:
            self._ph.layout(self._bodies, self._crew, self._docks)
        order = [self._bodies[b] for b in self._ph.order]
        self._robots = [b.body_id for b in self._bodies.values() if b.kind == "robot"]
        self._kind_of = {b.body_id: b.kind for b in self._bodies.values()}
        self._noise_keys = {b.body_id: robot_key(b.body_id) for b in order if b.kind == "robot"}
        self._energy.layout(
            self._ph.order,
            [b.battery or battery.BatteryParams() for b in order],
            [b.kind == "robot" for b in order],
            [b.initial_soc if b.kind == "robot" else 1.0 for b in order],
            keep_from,
        )
        self._stacks = None
        owners = [
            PortOwner(
                b.body_id,
                b.kind,
                b.ports,
                b.com_m,
                self._docks[b.body_id].position_m if b.kind == "dock" else None,
                self._docks[b.body_id].quat_wxyz if b.kind == "dock" else None,
            )
            for b in self._bodies.values()
        ]
        self._ports = PortTable(owners, self._ph.row, self._links.values())
        self._refresh_armed()

    def _refresh_armed(self) -> None:
        self._ports.refresh_armed(self._armed, {k: d.armed for k, d in self._docks.items()})

    def _stack_map(self) -> dict[str, Stack]:
        """Body id -> its stack, for coupled bodies (cached until the links change)."""
        if self._stacks is None:
            self._stacks = stack_map(self._kind_of, self._links.values())
        return self._stacks

    def _same_stack(self, a: str, b: str) -> bool:
        st = self._stack_map().get(a)
        return st is not None and b in st.members

    def _part(self, members: Sequence[str]) -> coupling.Part:
        """The rigid part made of these bodies (fixed if a dock is among them)."""
        fixed = any(self._bodies[x].kind == "dock" for x in members)
        free = [x for x in members if self._bodies[x].kind in FREE_KINDS]
        if not free:
            d = self._docks[members[0]]
            return coupling.Part(1.0, d.position_m.copy(), np.eye(3), True)
        rows = np.array([self._ph.row[x] for x in free], dtype=np.intp)
        q7 = self._ph.qpos7[rows]
        return coupling.part_of(
            np.array([self._bodies[x].mass.mass_kg for x in free]),
            q7[:, :3],
            so3.quat_to_rot(q7[:, 3:]).reshape(len(free), 3, 3),
            np.array([self._bodies[x].mass.inertia for x in free]),
            fixed,
        )

    def _event(self, kind: str, bodies: tuple[str, ...], detail: dict[str, object]) -> WorldEvent:
        return WorldEvent(kind, self._tick, self.time_s, bodies, detail)
