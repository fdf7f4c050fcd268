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

import dataclasses
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from cobot import so3
from cobot.scenario import ID_RE
from cobot.state import RigidBodyState
from cobot.validators import fraction as _fraction
from cobot.validators import nonneg as _nonneg
from cobot.validators import positive as _positive
from cobot.validators import unit as _unit
from cobot.validators import vector as _vec
from cobot.vehicle import MassProperties, Port, Vehicle
from sim import battery, coupling, faults, forces, mjcf
from sim.config import WorldConfig
from sim.sensors import NoiseDraws, SensorReading, StateBatch, apply_noise, robot_key

Array = NDArray[np.float64]

#: A body may start at most this far inside another body or a wall (m).
SPAWN_PENETRATION_TOL_M = 1e-6
#: Kinds of body that move freely (have a free joint).
FREE_KINDS = ("robot", "payload")
#: The port of every payload and of every dock.
PAYLOAD_PORT = "grip"
DOCK_PORT = "dock"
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
#: A state of charge this close to 1 counts as full.
_FULL_TOL = 1e-12
#: Extra reach of the coupling check's broad phase (m): it uses attitudes up to one
#: physics step old (a port 0.2 m out turning at 5 rad/s moves 2 mm in 2 ms).
_BROAD_MARGIN_M = 0.01


@dataclass(frozen=True)
class BodyInfo:
    """Description of one body in the world (what ``sim/world`` queries answer)."""

    body_id: str
    kind: str  # "robot", "payload", "dock" or "crew"
    mass_kg: float
    shape: str  # "cylinder", "sphere" or "box"
    radius_m: float  # a box's half width across its port axis
    height_m: float  # the cylinder's height; the diameter for a sphere; a box's depth
    n_rotors: int
    attached_to: tuple[str, ...]
    ports: tuple[str, ...] = ()
    mass_declared: bool = True


@dataclass(frozen=True)
class SensedObstacle:
    """A crew member a robot senses (:meth:`World.obstacles_batch`): ground truth."""

    body_id: str
    position_m: Array  # (3,) centre, world frame
    velocity_m_s: Array  # (3,) world frame
    radius_m: float  # the sphere's radius
    distance_m: float  # from the robot's centre to the sphere's surface


@dataclass(frozen=True)
class NeighbourBatch:
    """The other robots each robot senses (:meth:`World.neighbours_batch`): ground truth.

    Rows are robots (``ids``); ``position_m``/``velocity_m_s`` (R, 3) their body
    frames' origins and velocities, world frame; ``radius_m`` (R,) the spheres
    around those origins that hold their envelopes; ``near[i]``: the rows robot
    ``i`` senses, nearest first.
    """

    ids: tuple[str, ...]
    position_m: Array
    velocity_m_s: Array
    radius_m: Array
    near: tuple[tuple[int, ...], ...]


@dataclass(frozen=True)
class WorldEvent:
    """Something that happened at ``tick`` (the tick after the step that caused it)."""

    kind: str
    tick: int
    time_s: float
    bodies: tuple[str, ...]
    detail: dict[str, object]


@dataclass(frozen=True)
class Link:
    """A coupled port pair, ``body_a < body_b`` by id, and ``body_b``'s body frame in
    ``body_a``'s at the moment of coupling (held by the weld)."""

    body_a: str
    port_a: str
    body_b: str
    port_b: str
    position_m: tuple[float, float, float]
    quat_wxyz: tuple[float, float, float, float]


@dataclass(frozen=True)
class Stack:
    """A connected component of the coupling graph.

    ``members`` sorted by id with their ``kinds``; ``position_m`` (N, 3) and
    ``quat_wxyz`` (N, 4): each member's body frame in the body frame of
    ``members[0]``, composed from the links' poses at coupling (constant while
    the stack lasts). ``anchored``: a dock is a member.
    """

    stack_id: str
    members: tuple[str, ...]
    kinds: tuple[str, ...]
    position_m: Array
    quat_wxyz: Array
    links: tuple[Link, ...]
    anchored: bool


@dataclass(frozen=True)
class ChargeShare:
    """One robot in a dock's chain: links from the dock, power into its battery (W),
    power covering its own consumption (W), its state of charge."""

    robot_id: str
    depth: int
    power_w: float
    powering_w: float
    battery_soc: float


@dataclass(frozen=True)
class DockState:
    """A dock's port, power and what flowed out of it in the last control period.

    Powers in W over the last period; energies in J since the dock was added.
    ``supplied = stored + lost + consumed`` (batteries, links and charging
    losses, robots' own consumption paid by the dock), to float rounding.
    """

    dock_id: str
    port_position_m: tuple[float, float, float]
    port_axis: tuple[float, float, float]
    rated_power_w: float
    link_efficiency: float
    power_on: bool
    armed: bool
    occupants: tuple[str, ...]
    supplied_w: float
    loss_w: float
    consumed_w: float
    shares: tuple[ChargeShare, ...]
    energy_supplied_j: float
    energy_stored_j: float
    energy_lost_j: float
    energy_consumed_j: float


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
    ports: tuple[Port, ...] = ()
    mass_declared: bool = True
    battery: battery.BatteryParams | None = None
    initial_soc: float = 1.0
    # MuJoCo addresses, refreshed after every recompile
    bid: int = -1
    qadr: int = -1
    dadr: int = -1


@dataclass
class _Dock:
    position_m: Array  # the port: the dock frame's origin (world)
    quat_wxyz: Array  # the dock frame: z along the port's outward axis
    axis: Array
    rated_power_w: float
    link_efficiency: float
    power_on: bool = True
    armed: bool = True
    supplied_j: float = 0.0
    stored_j: float = 0.0
    lost_j: float = 0.0
    consumed_j: float = 0.0
    # the last control period's flow, W
    supplied_w: float = 0.0
    loss_w: float = 0.0
    consumed_w: float = 0.0
    shares: tuple[ChargeShare, ...] = ()


@dataclass
class _Crew:
    times_s: Array  # (K,)
    points_m: Array  # (K, 3)
    loop: bool
    mocap: int = -1

    def at(self, t_s: float) -> tuple[Array, Array]:
        """Position (3,) and velocity (3,) at sim time ``t_s`` (piecewise linear)."""
        t, p = self.times_s, self.points_m
        t0, tn = float(t[0]), float(t[-1])
        if self.loop and tn > t0 and t_s >= tn:
            t_s = t0 + math.fmod(t_s - t0, tn - t0)
        if t_s <= t0 or len(t) == 1:
            return p[0].copy(), np.zeros(3)
        if t_s >= tn:
            return p[-1].copy(), np.zeros(3)
        k = int(np.searchsorted(t, t_s, side="right")) - 1
        f = (t_s - t[k]) / (t[k + 1] - t[k])
        vel = (p[k + 1] - p[k]) / (t[k + 1] - t[k])
        return p[k] + f * (p[k + 1] - p[k]), vel


class World:
    """The simulated module, its robots, payloads, docks and crew.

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
        self._spec = mjcf.module_spec(self._config)
        self._model = self._spec.compile()
        self._data = mujoco.MjData(self._model)
        self._bodies: dict[str, _Body] = {}
        self._docks: dict[str, _Dock] = {}
        self._crew: dict[str, _Crew] = {}
        self._robots: list[str] = []
        self._welds: dict[frozenset[str], str] = {}
        self._links: dict[frozenset[str], Link] = {}
        self._armed: dict[str, frozenset[str]] = {}
        # body pairs just uncoupled or in a failed contact: they do not couple before
        # their ports have been farther apart than the capture range
        self._blocked: set[frozenset[str]] = set()
        self._contact_last: dict[frozenset[str], int] = {}  # pair -> last tick touching
        self._touch: set[frozenset[str]] = set()  # pairs touching in this period
        self._touch_new: dict[frozenset[str], dict[str, object]] = {}  # new episodes
        self._stacks: dict[str, Stack] | None = None
        self._tick = 0
        self._lag_gain = forces.lag_gain(
            self._config.physics_dt_s, self._config.motor_time_constant_s
        )
        self._u_rotor = np.zeros((0, 0))  # rotor state after clip and lag, (B, N_max)
        self._row_state: dict[str, Array] = {}
        self._draws = NoiseDraws()
        self._noise_keys: dict[str, int] = {}
        self._rotor_faults: tuple[faults.RotorFault, ...] = ()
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

    @property
    def dock_ids(self) -> tuple[str, ...]:
        return tuple(self._docks)

    def kind(self, body_id: str) -> str:
        """``robot``, ``payload``, ``dock`` or ``crew``."""
        return self._body(body_id).kind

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
                tuple(p.name for p in b.ports),
                b.mass_declared,
            )
            for b in self._bodies.values()
        )

    def vehicle(self, robot_id: str) -> Vehicle:
        """The vehicle model a robot was added with."""
        v = self._robot(robot_id).vehicle
        if v is None:  # robots always have one; keeps the type checker honest
            raise ValueError(f"robot {robot_id!r} has no vehicle")
        return v

    def body_vehicle(self, body_id: str) -> Vehicle | None:
        """A body's description as a :class:`Vehicle`: a robot's own; for a payload
        and a dock a rotor-less one with their mass properties, port and envelope
        (a dock's mass is nominal: it never moves); for crew their sphere (a nominal
        mass: they move on their path whatever pushes them)."""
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
        pos, axis, _, _ = self._ports_world(np.array([k], dtype=np.intp))
        return pos[0], axis[0]

    def attached_to(self, body_id: str) -> tuple[str, ...]:
        """Ids of the bodies welded to ``body_id`` (sorted), by attach or coupling."""
        self._body(body_id)
        return tuple(sorted(next(iter(k - {body_id})) for k in self._welds if body_id in k))

    @property
    def mj_model(self) -> mujoco.MjModel:
        """The compiled model, for read-only inspection (rendering, benchmarks).

        A new object after every structural change (add, remove, attach, detach,
        coupling, uncoupling).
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
        battery_soc: float = 1.0,
    ) -> None:
        """Add a robot at run time; the others' state is kept.

        Parameters
        ----------
        robot_id : 1-64 characters of ``A-Z a-z 0-9 _ -``, unique among bodies.
        vehicle : its mass properties, rotors, ports and envelope.
        position_m : (3,) world position of the body frame's origin (m).
        quat_wxyz : (4,) body-to-world attitude.
        velocity_m_s : (3,) world velocity of the origin (m/s).
        omega_rad_s : (3,) body-frame angular velocity (rad/s).
        battery_soc : initial state of charge in [0, 1] (0: its motors are off from the
            start; ``battery_empty`` is reported only when a battery runs down).

        Raises
        ------
        ValueError naming the robot: bad id, bad pose, bad battery settings,
        envelope outside the module or inside another body.
        """
        if not isinstance(vehicle, Vehicle):
            raise ValueError(f"robot {robot_id!r}: vehicle must be a cobot.vehicle.Vehicle")
        soc = _fraction(battery_soc, f"robot {robot_id!r}: battery_soc")
        try:
            params = _battery_of(self._config.battery, vehicle)
            ports = tuple(_checked_port(p) for p in vehicle.ports)
        except ValueError as exc:
            raise ValueError(f"robot {robot_id!r}: {exc}") from None
        body = _Body(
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

        Same pose arguments and errors as :meth:`add_robot`. The port ``grip`` sits at
        ``port_position_m`` (body frame; default ``(0, 0, radius_m)``) with outward
        unit axis ``port_axis``; it is always armed. ``mass_declared``: whether
        controllers may be told its mass (the server's describe).
        """
        try:
            r = _positive(radius_m, "radius_m")
            mass = MassProperties.solid_sphere(float(mass_kg), r)
            pos = (0.0, 0.0, r) if port_position_m is None else port_position_m
            port = _checked_port(Port(PAYLOAD_PORT, pos, port_axis))  # type: ignore[arg-type]
            if not isinstance(mass_declared, bool):
                raise ValueError(f"mass_declared must be true or false, got {mass_declared!r}")
        except (TypeError, ValueError) as exc:
            raise ValueError(f"payload {body_id!r}: {exc}") from None
        body = _Body(
            body_id,
            "payload",
            mass,
            "sphere",
            r,
            2.0 * r,
            ports=(port,),
            mass_declared=mass_declared,
        )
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
        """Add a charging dock fixed in the module.

        Parameters
        ----------
        dock_id : unique body id.
        port_position_m : (3,) world position of its port ``dock`` (m).
        port_axis : (3,) unit axis of the port, pointing into the module (away from
            the wall the dock sits on).
        rated_power_w : most power it delivers (W).
        link_efficiency : share of the power that crosses each link, in (0, 1].
        power_on : whether it delivers power.
        half_width_m, depth_m : its box: ``2 half_width_m`` square across the axis,
            ``depth_m`` deep behind the port.

        Raises
        ------
        ValueError naming the dock: bad id or numbers, a box outside the module or
        overlapping a body.
        """
        what = f"dock {dock_id!r}"
        try:
            pos = _vec(port_position_m, 3, "port_position_m")
            axis = _unit(port_axis, "port_axis")
            rated = _nonneg(rated_power_w, "rated_power_w")
            eff = _positive(link_efficiency, "link_efficiency")
            if eff > 1:
                raise ValueError(f"link_efficiency must be in (0, 1], got {link_efficiency!r}")
            hw = _positive(half_width_m, "half_width_m")
            depth = _positive(depth_m, "depth_m")
            if not isinstance(power_on, bool):
                raise ValueError(f"power_on must be true or false, got {power_on!r}")
        except ValueError as exc:
            raise ValueError(f"{what}: {exc}") from None
        self._check_new_id(dock_id, what)
        quat = coupling.axis_quat(axis)
        rot = so3.quat_to_rot(quat)
        corners = np.array([[x, y, z] for x in (-hw, hw) for y in (-hw, hw) for z in (0, -depth)])
        world_corners = pos + corners @ rot.T
        lo, hi = np.asarray(self._config.module.min_m), np.asarray(self._config.module.max_m)
        tol = SPAWN_PENETRATION_TOL_M
        if np.any(world_corners < lo - tol) or np.any(world_corners > hi + tol):
            raise ValueError(
                f"{what}: its box behind the port at {pos.tolist()} reaches outside the module "
                f"{list(self._config.module.min_m)}..{list(self._config.module.max_m)}"
            )
        mass = MassProperties(
            DOCK_NOMINAL_MASS_KG,
            (0.0, 0.0, -depth / 2.0),
            _box_inertia(DOCK_NOMINAL_MASS_KG, hw, depth),
        )
        body = _Body(
            dock_id, "dock", mass, "box", hw, depth, ports=(Port(DOCK_PORT, (0, 0, 0), (0, 0, 1)),)
        )
        mjcf.add_static_box(self._spec, dock_id, pos, quat, (hw, hw, depth / 2), (0, 0, -depth / 2))
        self._bodies[dock_id] = body
        self._docks[dock_id] = _Dock(pos, quat, axis, rated, eff, power_on)
        self._recompile()
        self._reject_overlap(body, what, pos)

    def add_crew(
        self, body_id: str, radius_m: float, path: Sequence[Sequence[object]], loop: bool = False
    ) -> None:
        """Add a crew member: a kinematic sphere moving along a piecewise-linear path.

        Parameters
        ----------
        body_id : unique body id.
        radius_m : the sphere's radius (m).
        path : points ``(t_s, x, y, z)`` or ``(t_s, (x, y, z))`` (s, m, world frame)
            with increasing times; before the first time it is at the first point,
            after the last at the last one.
        loop : after the last point, start the path again from the first (period
            ``t_last - t_first``; the last point should equal the first).

        Raises
        ------
        ValueError naming the body: bad id, radius or path, a point whose sphere
        is outside the module, or overlapping a body now.
        """
        what = f"crew {body_id!r}"
        try:
            r = _positive(radius_m, "radius_m")
            times, points = _path(path)
            if not isinstance(loop, bool):
                raise ValueError(f"loop must be true or false, got {loop!r}")
            if loop and (len(times) < 2 or times[-1] <= times[0]):
                raise ValueError("loop needs at least two points at different times")
        except ValueError as exc:
            raise ValueError(f"{what}: {exc}") from None
        self._check_new_id(body_id, what)
        lo, hi = np.asarray(self._config.module.min_m), np.asarray(self._config.module.max_m)
        bad = np.flatnonzero(np.any((points - r < lo) | (points + r > hi), axis=1))
        if len(bad):
            raise ValueError(
                f"{what}: path[{int(bad[0])}] at {points[bad[0]].tolist()} puts its sphere "
                f"(radius {r} m) outside the module"
            )
        crew = _Crew(times, points, loop)
        start, _ = crew.at(self.time_s)
        mjcf.add_mocap_sphere(self._spec, body_id, r, start)
        mass = MassProperties.solid_sphere(1.0, r)  # nominal: it is moved, never pushed
        self._bodies[body_id] = _Body(body_id, "crew", mass, "sphere", r, 2.0 * r)
        self._crew[body_id] = crew
        self._recompile()
        self._reject_overlap(self._bodies[body_id], what, start)

    def remove(self, body_id: str) -> None:
        """Take a body out of the world, with its welds and links."""
        self._body(body_id)
        for key in [k for k in self._welds if body_id in k]:
            self._delete_weld(key)
        self._blocked = {k for k in self._blocked if body_id not in k}
        self._contact_last = {k: t for k, t in self._contact_last.items() if body_id not in k}
        self._spec.delete(self._spec.body(body_id))
        del self._bodies[body_id]
        self._docks.pop(body_id, None)
        self._crew.pop(body_id, None)
        self._armed.pop(body_id, None)
        self._recompile()

    # ---------------------------------------------------------- attach/detach

    def attach(self, a: str, b: str) -> None:
        """Weld body ``b`` to body ``a`` at their current relative pose.

        A weld without a port link (a payload fixed to a robot from the start, say):
        it is no coupling and forms no stack. The bodies keep their velocities
        (the weld's solver then brings them to a common motion, conserving momentum
        to its compliance).

        Raises ValueError naming the bodies if either is unknown or crew, they are
        the same body, both are docks or they are already attached.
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
        if key in self._welds:
            raise ValueError(f"bodies {a!r} and {b!r} are already attached")
        self._add_weld(a, b)
        self._recompile()

    def detach(self, a: str, b: str) -> None:
        """Undo :meth:`attach` (or a coupling, without a push); both keep their velocities."""
        self._body(a)
        self._body(b)
        key = frozenset((a, b))
        if key not in self._welds:
            raise ValueError(f"bodies {a!r} and {b!r} are not attached")
        self._delete_weld(key)
        self._recompile()

    # ------------------------------------------------------------ ports, armed

    def set_armed(self, robot_id: str, ports: Iterable[str]) -> None:
        """Arm exactly these ports of a robot (the others are disarmed).

        Raises ValueError naming the robot and port for a port its vehicle lacks.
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
        self._dock(dock_id).power_on = bool(power_on)

    def dock(self, dock_id: str) -> DockState:
        """A dock's configuration, the last period's flow and its energy accounts."""
        d = self._dock(dock_id)
        st = self._stack_map().get(dock_id)
        occupants = () if st is None else tuple(m for m in st.members if m != dock_id)
        return DockState(
            dock_id,
            tuple(map(float, d.position_m)),  # type: ignore[arg-type]
            tuple(map(float, d.axis)),  # type: ignore[arg-type]
            d.rated_power_w,
            d.link_efficiency,
            d.power_on,
            d.armed,
            occupants,
            d.supplied_w,
            d.loss_w,
            d.consumed_w,
            d.shares,
            d.supplied_j,
            d.stored_j,
            d.lost_j,
            d.consumed_j,
        )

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

        At each released link, equal and opposite impulses along the link's axis
        (``body_a``'s port axis) through the link point make the two sides' port
        points separate at ``separation_m_s`` along it (all released links at once:
        :func:`sim.coupling.separation_impulses`); linear and angular momentum are
        conserved unless a side is anchored to a dock (then only the other side
        moves). The pair is not coupled again before its ports have been more
        than ``couple_distance_m`` apart.

        Returns
        -------
        One ``uncoupled`` event per released link (sorted by the other body's id).

        Raises
        ------
        ValueError naming the problem, the world unchanged: unknown body, a body
        coupled to nothing, ``other_id`` not coupled to ``body_id``, a bad speed.
        """
        self._body(body_id)
        try:
            sep = _nonneg(separation_m_s, "separation_m_s")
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
        kept = [(x.body_a, x.body_b) for k, x in self._links.items() if k not in set(keys)]
        # the parts the stack falls into
        groups = coupling.components(old.members, [e for e in kept if e[0] in old.members])
        part_of_body = {m: i for i, g in enumerate(groups) for m in g}
        for m in old.members:
            if m not in part_of_body:
                part_of_body[m] = len(groups)
                groups.append((m,))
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
                b = self._bodies[m]
                if b.kind not in FREE_KINDS:
                    continue
                k = self._row[m]
                c = self._qpos7[k, :3]
                r = so3.quat_to_rot(self._qpos7[k, 3:])
                v = self._qvel6[k, :3] + dv + np.cross(dw, c - part.com_m)
                velocities[m] = (v, self._qvel6[k, 3:] + r.T @ dw)
        for k in keys:
            self._delete_weld(k)
        self._recompile()
        for m, (v, w) in velocities.items():
            k = self._row[m]
            self._qvel6[k, :3] = v
            self._qvel6[k, 3:] = w
        events = []
        for k, x in zip(keys, released, strict=True):
            self._blocked.add(k)
            self._contact_last[k] = self._tick  # a lingering touch is the same episode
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

    # --------------------------------------------------------------- batteries

    def battery_soc(self, robot_id: str) -> float:
        """A robot's state of charge in [0, 1]."""
        return float(self._row_state["soc"][self._row[self._robot(robot_id).body_id]])

    def charge_power_w(self, robot_id: str) -> float:
        """Power into a robot's battery from a dock over the last period (W; 0: not charging)."""
        return float(self._row_state["charge_w"][self._row[self._robot(robot_id).body_id]])

    def power_draw_w(self, robot_id: str) -> float:
        """A robot's own consumption (avionics and rotors) over the last period (W)."""
        return float(self._row_state["consumption_w"][self._row[self._robot(robot_id).body_id]])

    def battery_batch(self, robot_ids: Sequence[str] | None = None) -> tuple[Array, Array]:
        """States of charge (R,) and charge powers (R,) W of several robots
        (default: all, in the order they were added)."""
        ids = tuple(self._robots) if robot_ids is None else tuple(robot_ids)
        rows = np.array([self._row[self._robot(r).body_id] for r in ids], dtype=np.intp)
        return self._row_state["soc"][rows].copy(), self._row_state["charge_w"][rows].copy()

    def battery_params(self, robot_id: str) -> battery.BatteryParams:
        """The battery parameters a robot flies with."""
        p = self._robot(robot_id).battery
        assert p is not None  # every robot has one
        return p

    def set_battery_soc(self, robot_id: str, soc: float) -> None:
        """Set a robot's state of charge (tests, scenarios that start mid-mission)."""
        k = self._row[self._robot(robot_id).body_id]
        self._row_state["soc"][k] = _fraction(soc, f"robot {robot_id!r}: battery_soc")
        self._any_empty = bool(self._row_state["soc"].min(initial=1.0) <= 0.0)

    # ------------------------------------------------------------------- step

    def step(
        self, commands: Mapping[str, ArrayLike] | None = None, n_periods: int = 1
    ) -> tuple[WorldEvent, ...]:
        """Advance ``n_periods`` control periods holding the rotor commands.

        After each period: batteries, then couplings, then contact episodes.

        Parameters
        ----------
        commands : robot id -> (N,) rotor commands ``u`` (dimensionless). Clipped
            to ``|u| <= 1``; a robot left out has its motors off (``u = 0``), and so
            has a robot whose battery is empty.
        n_periods : control periods to advance (each ``control_period_s``).

        Returns
        -------
        The events of these periods, in order.

        Raises
        ------
        ValueError naming the robot for an unknown id, a payload's id, a wrong
        number of commands or non-finite commands; nothing is stepped then.
        RuntimeError if the physics diverged (MuJoCo's bad-acceleration warning).
        """
        if isinstance(n_periods, bool) or not isinstance(n_periods, int) or n_periods < 1:
            raise ValueError(f"n_periods must be an integer >= 1, got {n_periods!r}")
        u_cmd = self._command_array({} if commands is None else commands)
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
        return {rid: k for rid, (k, _n) in self._command_slots.items()}

    def _period(self, u_cmd: Array, events: list[WorldEvent]) -> None:
        """One control period: physics, then the bookkeeping after it."""
        if self._any_empty:  # empty batteries: motors off
            u_cmd = np.where((self._row_state["soc"] <= 0.0)[:, None], 0.0, u_cmd)
        m, d = self._model, self._data
        n = len(self._order)
        gen, xfrc = self._qfrc, self._xfrc
        sel, view = self._body_sel, self._body_view
        rot = self._xmat
        a_com = self._a_com
        drag = self._config.cabin_drag
        lagged = self._lag_gain < 1.0
        substeps = self._config.substeps
        shaft = None
        if not lagged:
            self._u_rotor = u_cmd
            wrench = forces.body_wrenches(a_com, u_cmd)
            gen[:, 3:] = wrench[:, 3:]  # body-frame moment: constant over the period
        else:
            shaft = np.zeros_like(u_cmd)
        crew = tuple(self._crew.values())
        dt, t0 = self._config.physics_dt_s, self.time_s
        warnings_before = d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number
        for s in range(substeps):
            for c in crew:
                d.mocap_pos[c.mocap] = c.at(t0 + s * dt)[0]
            mujoco.mj_step1(m, d)  # poses and velocities of this step, and its contacts
            if d.ncon:  # judged on the velocities before the contact acts on them
                self._collect_contacts(m, d)
            if not view:
                rot = d.xmat[sel].reshape(n, 3, 3)
            if lagged:
                self._u_rotor = self._u_rotor + self._lag_gain * (u_cmd - self._u_rotor)
                wrench = forces.body_wrenches(a_com, self._u_rotor)
                gen[:, 3:] = wrench[:, 3:]
                a = np.abs(self._u_rotor)
                shaft += a * np.sqrt(a)
            np.einsum("bij,bj->bi", rot, wrench[:, :3], out=gen[:, :3])
            if drag is not None:
                cvel = self._cvel if view else d.cvel[sel]
                xfrc[sel] = forces.drag_wrenches(cvel, drag)
            mujoco.mj_step2(m, d)
        self._tick += 1
        if d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > warnings_before:
            raise RuntimeError(
                f"physics diverged before tick {self._tick} (t = {self.time_s:.3f} s): "
                "MuJoCo reset the state"
            )
        if shaft is None:
            a = np.abs(u_cmd)
            shaft = a * np.sqrt(a)  # |u|^1.5, cheaper than a power
        else:
            shaft /= substeps
        self._update_batteries(shaft, events)
        self._check_couplings(events)
        self._finish_contacts(events)

    # -------------------------------------------------- after-period bookkeeping

    def _update_batteries(self, shaft: Array, events: list[WorldEvent]) -> None:
        """Integrate every robot's battery over the period and charge from docks.

        ``shaft``: (B, N) mean ``|u|^1.5`` of each rotor over the period. Payload
        rows have no avionics and no rated power: they stay at 1.
        """
        if not self._robots:
            return
        rs = self._row_state
        dt = self._config.control_period_s
        consumption = self._avionics_w + self._rotor_w * shaft.sum(axis=1)
        old = rs["soc"]
        if self._docks and (self._stack_map().keys() & self._docks.keys() or rs["charging"].any()):
            powering = np.zeros_like(consumption)
            charging = np.zeros_like(consumption)
            self._charge(consumption, powering, charging, dt)
            gain_j = (charging * self._charge_eff - (consumption - powering)) * dt
            new = np.clip(old + gain_j / self._capacity_j, 0.0, 1.0)
            full = (charging > 0.0) & (new >= 1.0 - _FULL_TOL)
            new[full] = 1.0
            charging_now = charging > 0.0
            was = rs["charging"]
            for k in np.flatnonzero(charging_now & ~was):
                detail = {"power_w": float(charging[k]), "battery_soc": float(new[k])}
                events.append(self._event("charging_started", (self._order[k],), detail))
            for k in np.flatnonzero(full & (old < 1.0)):
                events.append(self._event("battery_full", (self._order[k],), {"battery_soc": 1.0}))
            for k in np.flatnonzero(~charging_now & was):
                detail = {"power_w": 0.0, "battery_soc": float(new[k])}
                events.append(self._event("charging_stopped", (self._order[k],), detail))
            rs["charging"] = charging_now
            rs["charge_w"] = charging
            for d in self._docks.values():  # report the state of charge after the period
                d.shares = tuple(
                    dataclasses.replace(x, battery_soc=float(new[self._row[x.robot_id]]))
                    for x in d.shares
                )
        else:  # nothing to charge from: the common case, kept cheap
            new = old - consumption * self._dt_over_capacity
        self._any_empty = bool(new.min() <= 0.0)
        if self._any_empty:
            np.maximum(new, 0.0, out=new)
            for k in np.flatnonzero((new <= 0.0) & (old > 0.0)):
                events.append(self._event("battery_empty", (self._order[k],), {"battery_soc": 0.0}))
        rs["soc"] = new
        rs["consumption_w"] = consumption

    def _charge(self, consumption: Array, powering: Array, charging: Array, dt: float) -> None:
        """Share every powered dock's output along its stack (docks in id order).

        Fills ``powering`` (the part of each robot's consumption the docks cover)
        and ``charging`` (power into its battery) in place; books each dock's energy.
        """
        stacks = self._stack_map()
        soc = self._row_state["soc"]
        for dock_id in sorted(self._docks):
            d = self._docks[dock_id]
            st = stacks.get(dock_id)
            d.supplied_w = d.loss_w = d.consumed_w = 0.0
            d.shares = ()
            if st is None:
                continue
            adj: dict[str, list[str]] = {m: [] for m in st.members}
            for x in st.links:
                adj[x.body_a].append(x.body_b)
                adj[x.body_b].append(x.body_a)
            depth = coupling.depths(dock_id, adj)
            nodes = []
            for r in st.members:
                if self._bodies[r].kind != "robot":
                    continue
                k = self._row[r]
                params = self._bodies[r].battery
                assert params is not None
                limit = battery.charge_limit_w(float(soc[k]), params, dt) - float(charging[k])
                nodes.append(
                    battery.ChainNode(
                        r, depth[r], float(consumption[k] - powering[k]), max(0.0, limit)
                    )
                )
            if not d.power_on or not nodes:
                d.shares = tuple(
                    ChargeShare(n.body_id, n.depth, 0.0, 0.0, float(soc[self._row[n.body_id]]))
                    for n in sorted(nodes, key=lambda n: (n.depth, n.body_id))
                )
                continue
            flow = battery.share_chain(d.rated_power_w, d.link_efficiency, nodes)
            shares = []
            charge_loss = stored = consumed = 0.0
            for f in flow.nodes:
                k = self._row[f.body_id]
                powering[k] += f.powering_w
                charging[k] += f.charging_w
                ceff = float(self._charge_eff[k])
                stored += f.charging_w * ceff
                charge_loss += f.charging_w * (1.0 - ceff)
                consumed += f.powering_w
                shares.append(
                    ChargeShare(f.body_id, f.depth, f.charging_w, f.powering_w, float(soc[k]))
                )
            d.supplied_w = flow.supplied_w
            d.loss_w = flow.lost_w + charge_loss
            d.consumed_w = consumed
            d.shares = tuple(shares)
            d.supplied_j += flow.supplied_w * dt
            d.stored_j += stored * dt
            d.lost_j += d.loss_w * dt
            d.consumed_j += consumed * dt

    def _check_couplings(self, events: list[WorldEvent]) -> None:
        """Couple every port pair that meets the rule now (nearest pairs first)."""
        if self._blocked:
            self._expire_blocks()
        cand = self._pt_cand
        if cand.size < 2:
            return
        # Broad phase on the attitudes of the last physics step (MuJoCo's xmat: at
        # most one step old, well under the margin), then exact states of the few.
        rows = self._pt_row[cand]
        free = rows >= 0
        rough = self._pt_wpos[cand]
        rot = self._xmat if self._body_view else self._data.xmat[self._body_sel]
        rot = rot.reshape(-1, 3, 3)[rows[free]]
        local = self._pt_local[cand[free]]
        rough[free] = self._qpos7[rows[free], :3] + np.einsum("pij,pj->pi", rot, local)
        near = coupling.near_pairs(rough, self._rule.distance_m + _BROAD_MARGIN_M)
        if not len(near):
            return
        cand = cand[np.unique(near)]
        pos, axis, vel, om = self._ports_world(cand)
        pairs = coupling.near_pairs(pos, self._rule.distance_m)
        if not len(pairs):
            return
        bi, bj = self._pt_owner[cand[pairs[:, 0]]], self._pt_owner[cand[pairs[:, 1]]]
        static = self._pt_row[cand[pairs[:, 0]]] < 0
        static &= self._pt_row[cand[pairs[:, 1]]] < 0
        pairs = pairs[(bi != bj) & ~static]
        if not len(pairs):
            return
        metrics = coupling.pair_metrics(pos, axis, vel, om, pairs)
        ok = np.flatnonzero(coupling.rule_holds(self._rule, metrics))
        order = sorted(
            ok.tolist(),
            key=lambda k: (
                float(metrics.distance_m[k]),
                self._pt_key[cand[pairs[k, 0]]],
                self._pt_key[cand[pairs[k, 1]]],
            ),
        )
        for k in order:
            i, j = int(cand[pairs[k, 0]]), int(cand[pairs[k, 1]])
            if self._pt_busy[i] or self._pt_busy[j]:
                continue
            (a, pa), (b, pb) = self._pt_key[i], self._pt_key[j]
            key = frozenset((a, b))
            if key in self._welds or self._same_stack(a, b):
                continue
            if key in self._blocked:
                continue  # uncoupled or a failed contact: apart first
            impact = self._touch_new.get(key)
            if impact is not None and impact["reason"] != "":
                continue  # hit this period and failed the rule at impact
            events.append(
                self._couple(
                    (a, pa),
                    (b, pb),
                    float(metrics.distance_m[k]),
                    float(metrics.angle_deg[k]),
                    float(metrics.speed_m_s[k]),
                )
            )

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
        rows = np.array([self._row[x] for x in free], dtype=np.intp)
        q7, v6 = self._qpos7[rows], self._qvel6[rows]
        rot = so3.quat_to_rot(q7[:, 3:])
        masses = np.array([self._bodies[x].mass.mass_kg for x in free])
        inertia = np.array([self._bodies[x].mass.inertia for x in free])
        v, w = coupling.inelastic_join(
            masses, q7[:, :3], rot, inertia, v6[:, :3], v6[:, 3:], fixed=anchored
        )
        ta, tb = self.truth(a), self.truth(b)
        rel_pos = ta.rotation.T @ (tb.position_m - ta.position_m)
        rel_q = so3.quat_mul(ta.quat_wxyz * np.array([1.0, -1.0, -1.0, -1.0]), tb.quat_wxyz)
        rel_q = rel_q / np.linalg.norm(rel_q)
        link = Link(a, pa, b, pb, tuple(map(float, rel_pos)), tuple(map(float, rel_q)))  # type: ignore[arg-type]
        self._add_weld(a, b)
        self._links[frozenset((a, b))] = link
        self._recompile()
        for x, vi, wi in zip(free, v, w, strict=True):
            k = self._row[x]
            self._qvel6[k, :3] = vi
            self._qvel6[k, 3:] = wi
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

    def _expire_blocks(self) -> None:
        """Unblock body pairs not touching whose ports are all beyond the capture range."""
        for key in sorted(self._blocked, key=sorted):
            if key in self._touch:
                continue
            a, b = sorted(key)
            ia = [self._pt_index[(a, p.name)] for p in self._bodies[a].ports]
            ib = [self._pt_index[(b, p.name)] for p in self._bodies[b].ports]
            if ia and ib:
                pos, _, _, _ = self._ports_world(np.array(ia + ib, dtype=np.intp))
                gap = np.linalg.norm(pos[: len(ia), None] - pos[None, len(ia) :], axis=2)
                if gap.min() <= self._rule.distance_m:
                    continue
            self._blocked.discard(key)

    def _collect_contacts(self, m: mujoco.MjModel, d: mujoco.MjData) -> None:
        """Note the body pairs touching in this physics step (walls aside)."""
        n = d.ncon
        b1 = m.geom_bodyid[d.contact.geom1[:n]]
        b2 = m.geom_bodyid[d.contact.geom2[:n]]
        keep = (b1 > 0) & (b2 > 0) & (b1 != b2)
        if not keep.any():
            return
        names = self._bid_name
        end = self._tick + 1  # the tick this period ends at
        for x, y in set(zip(b1[keep].tolist(), b2[keep].tolist(), strict=True)):
            key = frozenset((names[x], names[y]))
            if key in self._touch:
                continue
            self._touch.add(key)
            last = self._contact_last.get(key)
            if last is None or end - last > self._gap_ticks:
                # a new episode: judge the ports at the moment of impact
                self._touch_new.setdefault(key, self._contact_detail(*sorted(key)))

    def _finish_contacts(self, events: list[WorldEvent]) -> None:
        """Publish new contact episodes that did not end in a coupling."""
        for key in sorted(self._touch_new, key=sorted):
            a, b = sorted(key)
            if key in self._welds or self._same_stack(a, b):
                continue
            detail = self._touch_new[key]
            if detail["reason"] == "":  # fine at impact, yet not coupled: say why now
                detail = self._contact_detail(a, b)
                if detail["reason"] == "":
                    detail["reason"] = "not_coupled"
            events.append(self._event("contact", (a, b), detail))
            self._blocked.add(key)
        for key in self._touch:
            self._contact_last[key] = self._tick
        self._touch.clear()
        self._touch_new.clear()
        if self._contact_last:
            old = self._tick - self._gap_ticks
            self._contact_last = {k: t for k, t in self._contact_last.items() if t >= old}

    def _contact_detail(self, a: str, b: str) -> dict[str, object]:
        """Why bodies a and b touching do not couple, judged on their nearest port pair."""
        ia = [self._pt_index[(a, p.name)] for p in self._bodies[a].ports]
        ib = [self._pt_index[(b, p.name)] for p in self._bodies[b].ports]
        if not ia or not ib:
            return {"reason": "no_port"}
        idx = np.array(ia + ib, dtype=np.intp)
        pos, axis, vel, om = self._ports_world(idx)
        pairs = np.array([(i, len(ia) + j) for i in range(len(ia)) for j in range(len(ib))])
        m = coupling.pair_metrics(pos, axis, vel, om, pairs)
        k = int(np.argmin(m.distance_m))
        pi, pj = int(idx[pairs[k, 0]]), int(idx[pairs[k, 1]])
        if self._pt_busy[pi] or self._pt_busy[pj]:
            reason = "port_busy"
        elif not (self._pt_armed[pi] and self._pt_armed[pj]):
            reason = "unarmed"
        else:
            reason = coupling.rule_failure(self._rule, m, k)
            if reason == "" and frozenset((a, b)) in self._blocked:
                reason = "blocked"  # fine now, but not apart since a failed contact
        return {
            "reason": reason,
            "ports": [self._pt_key[pi][1], self._pt_key[pj][1]],
            "distance_m": float(m.distance_m[k]),
            "angle_deg": float(m.angle_deg[k]),
            "relative_speed_m_s": float(m.speed_m_s[k]),
            "relative_omega_rad_s": float(m.omega_rad_s[k]),
        }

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

        A dock is at rest at its port's pose; a crew member at its path's point
        now, moving with its segment's velocity, attitude the identity.
        """
        ids = tuple(self._bodies) if body_ids is None else tuple(body_ids)
        row = self._row
        if not self._docks and not self._crew:
            rows = np.array([row[self._body(b).body_id] for b in ids], dtype=np.intp)
            return StateBatch(ids, self._tick, self.time_s, *self._states(rows))
        n = len(ids)
        p, v, w = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
        q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
        free = [i for i, b in enumerate(ids) if self._body(b).kind in FREE_KINDS]
        if free:
            rows = np.array([row[ids[i]] for i in free], dtype=np.intp)
            p[free], v[free], q[free], w[free] = self._states(rows)
        for i, b in enumerate(ids):
            if b in self._docks:
                p[i], q[i] = self._docks[b].position_m, self._docks[b].quat_wxyz
            elif b in self._crew:
                p[i], v[i] = self._crew[b].at(self.time_s)
        return StateBatch(ids, self._tick, self.time_s, p, v, q, w)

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

    def obstacles_batch(
        self, robot_ids: Sequence[str] | None = None
    ) -> dict[str, tuple[SensedObstacle, ...]]:
        """The crew members each robot senses now (a proximity sensor's stand-in).

        A crew member is sensed when its sphere comes within ``obstacle_range_m``
        of the robot's centre (the body frame's origin): distance from the centre
        to the sphere's surface, nearest first (ties by id), at most
        ``max_obstacles`` (both :class:`sim.config.WorldConfig`). Ground truth, no
        noise: the crew's centre, its path's velocity and its radius at this tick,
        so a lockstep run stays deterministic (the robot's own reading is noisy;
        the relative position inherits that noise through the robot's estimate).

        Returns
        -------
        robot id -> its obstacles (only robots that sense any).
        """
        ids = tuple(self._robots) if robot_ids is None else tuple(robot_ids)
        cfg = self._config
        if not self._crew or not ids or cfg.max_obstacles == 0:
            return {}
        rows = np.array([self._row[self._robot(r).body_id] for r in ids], dtype=np.intp)
        p_r = self._states(rows)[0]
        crew = sorted(self._crew)  # by id: ties between equal distances break by id
        at = [self._crew[c].at(self.time_s) for c in crew]
        p_c = np.array([a[0] for a in at])
        radius = np.array([self._bodies[c].radius_m for c in crew])
        rel = p_c[None, :, :] - p_r[:, None, :]
        gap = np.sqrt((rel * rel).sum(axis=2)) - radius[None, :]  # (R, C)
        out: dict[str, tuple[SensedObstacle, ...]] = {}
        for i in np.flatnonzero(gap.min(axis=1) <= cfg.obstacle_range_m):
            near = np.flatnonzero(gap[i] <= cfg.obstacle_range_m)
            order = near[np.argsort(gap[i, near], kind="stable")][: cfg.max_obstacles]
            out[ids[i]] = tuple(
                SensedObstacle(
                    crew[j], at[j][0].copy(), at[j][1].copy(), float(radius[j]), float(gap[i, j])
                )
                for j in order
            )
        return out

    def neighbours_batch(self) -> NeighbourBatch:
        """The other robots every robot senses now (a depth camera's stand-in).

        A robot is sensed when the sphere around its origin that holds its envelope
        comes within ``neighbour_range_m`` of the sensing robot's centre (distance
        to the sphere's surface), nearest first (ties by the order robots were
        added), at most ``max_neighbours`` (both :class:`sim.config.WorldConfig`).
        Ground truth, no noise, so a lockstep run stays deterministic; one (R, R)
        distance matrix, so the cost per robot grows only with R's row of it.
        """
        ids = tuple(self._robots)
        cfg = self._config
        rows = np.array([self._row[self._robot(r).body_id] for r in ids], dtype=np.intp)
        p, v = self._states(rows)[:2]
        radius = np.array([math.hypot(b.radius_m, b.height_m / 2.0) for b in map(self._robot, ids)])
        n = len(ids)
        if n < 2 or cfg.max_neighbours == 0:
            return NeighbourBatch(ids, p, v, radius, ((),) * n)
        rel = p[None, :, :] - p[:, None, :]
        gap = np.sqrt(np.einsum("ijk,ijk->ij", rel, rel)) - radius[None, :]  # (R, R)
        np.fill_diagonal(gap, np.inf)
        k = cfg.max_neighbours
        order = np.argsort(gap, axis=1, kind="stable")[:, :k]
        inside = np.take_along_axis(gap, order, axis=1) <= cfg.neighbour_range_m
        near = tuple(tuple(o[m].tolist()) for o, m in zip(order, inside, strict=True))
        return NeighbourBatch(ids, p, v, radius, near)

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

    def momentum(self, body_ids: Sequence[str] | None = None) -> tuple[Array, Array]:
        """Linear momentum (3,) kg m/s and angular momentum about the world origin (3,)
        kg m^2/s of free bodies (default: all robots and payloads)."""
        ids = self._order if body_ids is None else list(body_ids)
        rows = np.array([self._row[self._free(b).body_id] for b in ids], dtype=np.intp)
        q7, v6 = self._qpos7[rows], self._qvel6[rows]
        m = np.array([self._bodies[b].mass.mass_kg for b in ids])
        j = np.array([self._bodies[b].mass.inertia for b in ids]).reshape(len(ids), 3, 3)
        r = so3.quat_to_rot(q7[:, 3:]).reshape(len(ids), 3, 3)
        lin = m[:, None] * v6[:, :3]
        spin = np.einsum("bij,bjk,bk->bi", r, j, v6[:, 3:])
        return lin.sum(axis=0), (np.cross(q7[:, :3], lin) + spin).sum(axis=0)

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

    def _free(self, body_id: str) -> _Body:
        b = self._body(body_id)
        if b.kind not in FREE_KINDS:
            raise ValueError(f"{body_id!r} is a {b.kind}, not a robot or payload")
        return b

    def _dock(self, dock_id: str) -> _Dock:
        d = self._docks.get(dock_id) if isinstance(dock_id, str) else None
        if d is None:
            raise ValueError(f"unknown dock {dock_id!r} (docks: {sorted(self._docks)})")
        return d

    def _port_index(self, body_id: str, port: str) -> int:
        b = self._body(body_id)
        k = self._pt_index.get((body_id, port)) if isinstance(port, str) else None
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
        body: _Body,
        position_m: ArrayLike,
        quat_wxyz: ArrayLike,
        velocity_m_s: ArrayLike,
        omega_rad_s: ArrayLike,
    ) -> None:
        what = f"{body.kind} {body.body_id!r}"
        self._check_new_id(body.body_id, what)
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
        self._reject_overlap(body, what, state.position_m)

    def _reject_overlap(self, body: _Body, what: str, where: Array) -> None:
        """Undo the add of ``body`` and raise if it starts inside something."""
        other = self._penetrated_by(body)
        if other is None:
            return
        self._spec.delete(self._spec.body(body.body_id))
        del self._bodies[body.body_id]
        self._docks.pop(body.body_id, None)
        self._crew.pop(body.body_id, None)
        self._recompile()
        raise ValueError(f"{what}: its envelope at {np.asarray(where).tolist()} overlaps {other}")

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

    def _frame_pose(self, body_id: str) -> Array:
        """The MuJoCo frame's pose as (7,) ``[p; q_wxyz]``: a free body's centre of mass
        and attitude, a dock's port frame."""
        b = self._body(body_id)
        if b.kind == "dock":
            d = self._docks[body_id]
            return np.concatenate([d.position_m, d.quat_wxyz])
        return self._data.qpos[b.qadr : b.qadr + 7].copy()

    def _add_weld(self, a: str, b: str) -> None:
        qa, qb = self._frame_pose(a), self._frame_pose(b)
        name = f"weld:{a}:{b}"
        data = mjcf.weld_data(qa[:3], qa[3:], qb[:3], qb[3:])
        mjcf.add_weld(self._spec, name, a, b, data, self._config.physics_dt_s)
        self._welds[frozenset((a, b))] = name

    def _delete_weld(self, key: frozenset[str]) -> None:
        name = self._welds.pop(key)
        self._links.pop(key, None)
        self._spec.delete(self._spec.equality(name))
        self._spec.delete(self._spec.exclude(name))

    def _recompile(self) -> None:
        old_row, old_u, old_state = dict(self._row), self._u_rotor, self._row_state
        self._model, self._data = self._spec.recompile(self._model, self._data)
        self._reindex()
        for bid, k in self._row.items():
            ko = old_row.get(bid)
            if ko is None:
                continue
            # The widest rotor count may have shrunk (the last robot left).
            w = min(old_u.shape[1], self._u_rotor.shape[1])
            self._u_rotor[k, :w] = old_u[ko, :w]
            for name, arr in self._row_state.items():
                arr[k] = old_state[name][ko]
        for c in self._crew.values():
            self._data.mocap_pos[c.mocap] = c.at(self.time_s)[0]
        self._any_empty = bool(self._row_state["soc"].min(initial=1.0) <= 0.0)

    def _reindex(self) -> None:
        """Refresh MuJoCo addresses and the per-body arrays after a (re)compile.

        Free bodies own the joints: the ``k``-th in body order owns qpos
        ``7k .. 7k + 6`` and dofs ``6k .. 6k + 5``, so the hot path works on
        contiguous slices. Their body ids are contiguous too unless a dock or crew
        member was added between them (then body arrays are gathered per step).
        """
        m, d = self._model, self._data
        for b in self._bodies.values():
            b.bid = int(m.body(b.body_id).id)
            if b.kind in FREE_KINDS:
                jnt = int(m.body_jntadr[b.bid])
                b.qadr = int(m.jnt_qposadr[jnt])
                b.dadr = int(m.jnt_dofadr[jnt])
        free = (b for b in self._bodies.values() if b.kind in FREE_KINDS)
        order = sorted(free, key=lambda b: b.bid)
        n = len(order)
        if [(b.qadr, b.dadr) for b in order] != [(7 * k, 6 * k) for k in range(n)]:
            raise RuntimeError("internal: free bodies are not laid out contiguously in the model")
        self._order = [b.body_id for b in order]
        self._row = {bid: k for k, bid in enumerate(self._order)}
        self._robots = [b.body_id for b in self._bodies.values() if b.kind == "robot"]
        bids = np.array([b.bid for b in order], dtype=np.intp)
        self._body_view = n == 0 or bool(np.all(bids == np.arange(bids[0], bids[0] + n)))
        b0 = int(bids[0]) if n else 1
        self._body_sel: slice | NDArray[np.intp] = slice(b0, b0 + n) if self._body_view else bids
        self._n_rotors = np.array(
            [0 if b.vehicle is None else b.vehicle.n_rotors for b in order], dtype=np.intp
        )
        self._command_slots = {
            b.body_id: (k, int(self._n_rotors[k])) for k, b in enumerate(order) if b.kind == "robot"
        }
        self._a_com = forces.pad_effectiveness([b.vehicle for b in order])
        n_max = self._a_com.shape[2]
        self._u_rotor = np.zeros((n, n_max))
        self._com = np.array([b.com_m for b in order], dtype=float).reshape(n, 3)
        self._noise_keys = {b.body_id: robot_key(b.body_id) for b in order if b.kind == "robot"}
        self._qpos7 = d.qpos.reshape(n, 7)
        self._qvel6 = d.qvel.reshape(n, 6)
        self._xmat = d.xmat[self._body_sel].reshape(n, 3, 3)
        self._qfrc = d.qfrc_applied.reshape(n, 6)
        self._xfrc = d.xfrc_applied
        self._cvel = d.cvel[self._body_sel]
        d.qfrc_applied[:] = 0.0
        d.xfrc_applied[:] = 0.0
        # batteries: parameters per row, and a fresh state (_recompile restores the old)
        params = [b.battery or battery.BatteryParams() for b in order]
        self._is_robot = np.array([b.kind == "robot" for b in order], dtype=bool)
        self._capacity_j = np.array([p.capacity_j for p in params])
        self._avionics_w = np.array([p.avionics_w for p in params]) * self._is_robot
        self._charge_eff = np.array([p.charge_efficiency for p in params])
        # electric power of one rotor at |u| = 1 (padded rotor columns have u = 0)
        self._rotor_w = np.array([p.rotor_rated_power_w / p.motor_efficiency for p in params])
        self._rotor_w *= self._is_robot
        soc = np.array([b.initial_soc if b.kind == "robot" else 1.0 for b in order])
        self._dt_over_capacity = self._config.control_period_s / self._capacity_j
        self._any_empty = bool(soc.min(initial=1.0) <= 0.0)
        self._row_state = {
            "soc": soc,
            "charging": np.zeros(n, dtype=bool),
            "charge_w": np.zeros(n),
            "consumption_w": np.zeros(n),
        }
        self._bid_name = [""] * m.nbody
        for b in self._bodies.values():
            self._bid_name[b.bid] = b.body_id
        for cid, c in self._crew.items():
            c.mocap = int(m.body_mocapid[self._bodies[cid].bid])
        self._stacks = None
        self._build_ports()

    def _build_ports(self) -> None:
        """The table of every port: owner, MuJoCo row (-1: a dock's), local geometry."""
        keys: list[tuple[str, str]] = []
        owner, row, local, axis, wpos, waxis = [], [], [], [], [], []
        for i, b in enumerate(self._bodies.values()):
            for p in b.ports:
                keys.append((b.body_id, p.name))
                owner.append(i)
                pp, pa = np.asarray(p.position_m, float), np.asarray(p.axis, float)
                if b.kind in FREE_KINDS:
                    row.append(self._row[b.body_id])
                    local.append(pp - b.com_m)
                    axis.append(pa)
                    wpos.append(np.zeros(3))
                    waxis.append(np.zeros(3))
                else:  # a dock: fixed in the world
                    d = self._docks[b.body_id]
                    r = so3.quat_to_rot(d.quat_wxyz)
                    row.append(-1)
                    local.append(np.zeros(3))
                    axis.append(np.zeros(3))
                    wpos.append(d.position_m + r @ pp)
                    waxis.append(r @ pa)
        n = len(keys)
        self._pt_key = keys
        self._pt_index = {k: i for i, k in enumerate(keys)}
        self._pt_owner = np.array(owner, dtype=np.intp)
        self._pt_row = np.array(row, dtype=np.intp)
        self._pt_local = np.array(local, dtype=float).reshape(n, 3)
        self._pt_axis = np.array(axis, dtype=float).reshape(n, 3)
        self._pt_wpos = np.array(wpos, dtype=float).reshape(n, 3)
        self._pt_waxis = np.array(waxis, dtype=float).reshape(n, 3)
        self._pt_busy = np.zeros(n, dtype=bool)
        for x in self._links.values():
            self._pt_busy[self._pt_index[(x.body_a, x.port_a)]] = True
            self._pt_busy[self._pt_index[(x.body_b, x.port_b)]] = True
        self._refresh_armed()

    def _refresh_armed(self) -> None:
        armed = np.zeros(len(self._pt_key), dtype=bool)
        for i, (bid, port) in enumerate(self._pt_key):
            kind = self._bodies[bid].kind
            if kind == "robot":
                armed[i] = port in self._armed.get(bid, ())
            elif kind == "dock":
                armed[i] = self._docks[bid].armed
            else:
                armed[i] = True
        self._pt_armed = armed
        self._pt_cand = np.flatnonzero(armed & ~self._pt_busy)  # may couple

    def _ports_world(self, idx: NDArray[np.intp]) -> tuple[Array, Array, Array, Array]:
        """World position, axis, point velocity and body angular velocity of ports (each (P, 3))."""
        rows = self._pt_row[idx]
        pos, axis = self._pt_wpos[idx].copy(), self._pt_waxis[idx].copy()
        vel, om = np.zeros_like(pos), np.zeros_like(pos)
        free = rows >= 0
        if free.any():
            r = rows[free]
            q7, v6 = self._qpos7[r], self._qvel6[r]
            rot = so3.quat_to_rot(q7[:, 3:]).reshape(len(r), 3, 3)
            pos[free], axis[free], vel[free], om[free] = coupling.port_states(
                q7[:, :3],
                rot,
                v6[:, :3],
                v6[:, 3:],
                self._pt_local[idx][free],
                self._pt_axis[idx][free],
            )
        return pos, axis, vel, om

    def _stack_map(self) -> dict[str, Stack]:
        """Body id -> its stack, for coupled bodies (cached until the links change)."""
        if self._stacks is not None:
            return self._stacks
        edges = [(x.body_a, x.body_b) for x in self._links.values()]
        out: dict[str, Stack] = {}
        for members in coupling.components(self._bodies, edges):
            ms = set(members)
            links = tuple(
                sorted((x for x in self._links.values() if x.body_a in ms), key=_link_order)
            )
            pos, quat = coupling.member_poses(
                members, [(x.body_a, x.body_b, x.position_m, x.quat_wxyz) for x in links]
            )
            kinds = tuple(self._bodies[x].kind for x in members)
            st = Stack(
                coupling.stack_id(members), members, kinds, pos, quat, links, "dock" in kinds
            )
            for x in members:
                out[x] = st
        self._stacks = out
        return out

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
        rows = np.array([self._row[x] for x in free], dtype=np.intp)
        q7 = self._qpos7[rows]
        return coupling.part_of(
            np.array([self._bodies[x].mass.mass_kg for x in free]),
            q7[:, :3],
            so3.quat_to_rot(q7[:, 3:]).reshape(len(free), 3, 3),
            np.array([self._bodies[x].mass.inertia for x in free]),
            fixed,
        )

    def _event(self, kind: str, bodies: tuple[str, ...], detail: dict[str, object]) -> WorldEvent:
        return WorldEvent(kind, self._tick, self.time_s, bodies, detail)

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
                raise AssertionError  # pragma: no cover - _robot raised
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


# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------


def _link_order(x: Link) -> tuple[str, str]:
    return (x.body_a, x.body_b)


def _checked_port(p: Port) -> Port:
    """A port with a finite position and a unit axis (normalised), else a ValueError."""
    if not isinstance(p, Port) or not isinstance(p.name, str) or not ID_RE.match(p.name):
        raise ValueError(f"port {getattr(p, 'name', p)!r}: name must be an id")
    pos = _vec(p.position_m, 3, f"port {p.name!r} position_m")
    axis = _unit(p.axis, f"port {p.name!r} axis")
    return Port(p.name, tuple(map(float, pos)), tuple(map(float, axis)))  # type: ignore[arg-type]


def _battery_of(base: battery.BatteryParams, vehicle: Vehicle) -> battery.BatteryParams:
    """The world's battery parameters with the vehicle's ``extra`` overrides."""
    over = {f: vehicle.extra[k] for k, f in BATTERY_EXTRA_KEYS.items() if k in vehicle.extra}
    return dataclasses.replace(base, **over) if over else base


def _box_inertia(
    mass_kg: float, half_width_m: float, depth_m: float
) -> tuple[tuple[float, ...], ...]:
    """Inertia of a uniform box ``2w x 2w x depth`` about its centre (kg m^2)."""
    a, c = 2.0 * half_width_m, depth_m
    ixx = mass_kg * (a * a + c * c) / 12.0
    izz = mass_kg * (2.0 * a * a) / 12.0
    return ((ixx, 0.0, 0.0), (0.0, ixx, 0.0), (0.0, 0.0, izz))


def _path(path: object) -> tuple[Array, Array]:
    """Times (K,) and points (K, 3) of a crew path (see :meth:`World.add_crew`)."""
    if isinstance(path, (str, bytes)) or not isinstance(path, Sequence) or not path:
        raise ValueError(f"path must be a non-empty list of points, got {path!r}")
    times, points = [], []
    for i, item in enumerate(path):
        if isinstance(item, Sequence) and len(item) == 2:
            t, p = item[0], _vec(item[1], 3, f"path[{i}] position")
        elif isinstance(item, Sequence) and len(item) == 4:
            t, p = item[0], _vec(item[1:], 3, f"path[{i}] position")
        else:
            raise ValueError(
                f"path[{i}]: expected (t_s, x, y, z) or (t_s, (x, y, z)), got {item!r}"
            )
        tv = _nonneg(t, f"path[{i}] t_s")
        if times and tv <= times[-1]:
            raise ValueError(f"path[{i}] t_s: times must increase, got {tv} after {times[-1]}")
        times.append(tv)
        points.append(p)
    return np.array(times), np.array(points)
