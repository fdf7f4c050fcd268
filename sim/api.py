"""The world's interface: what the simulator server (and every test) uses of a world.

:class:`sim.world.World` (MuJoCo, 3-D) implements it; a second implementation
(a planar world, say) implements the same :class:`WorldAPI` and the same value
types, and :func:`sim.server.build_world` picks one. Nothing here imports a
physics engine.

Conventions (:mod:`cobot.conventions`): positions are a body frame's origin in
the world (m), velocities that origin's world velocity (m/s), quaternions
``(w, x, y, z)`` body to world, angular velocities in the body frame (rad/s).
Every method that names a body raises ``ValueError`` naming it when it is
unknown (or of the wrong kind), and leaves the world unchanged.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cobot.vehicle import Port, Vehicle
from sim.battery import BatteryParams
from sim.config import WorldConfig
from sim.sensors import StateBatch

if TYPE_CHECKING:
    from cobot.state import RigidBodyState
    from sim.faults import RotorFault
    from sim.sensors import SensorReading

Array = NDArray[np.float64]

#: Kinds of body that move freely (have a free joint).
FREE_KINDS = ("robot", "payload")
#: The port of every payload and of every dock.
PAYLOAD_PORT = "grip"
DOCK_PORT = "dock"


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
class NeighbourBatch:
    """The other robots each robot senses (:meth:`WorldAPI.neighbours_batch`): ground truth.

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
class SensedObstacle:
    """A crew member a robot senses (:meth:`World.obstacles_batch`): ground truth."""

    body_id: str
    position_m: Array  # (3,) centre, world frame
    velocity_m_s: Array  # (3,) world frame
    radius_m: float  # the sphere's radius
    distance_m: float  # from the robot's centre to the sphere's surface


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


@runtime_checkable
class WorldAPI(Protocol):
    """The world as the simulator server drives it (one thread only).

    ``isinstance(w, WorldAPI)`` checks the names (both worlds, :class:`sim.world.World`
    and :class:`sim.planar.PlanarWorld`, are checked so in the tests).

    Deterministic: the same configuration and the same sequence of calls give
    bit-identical states, sensor readings and events.
    """

    # the clock and the contents
    @property
    def config(self) -> WorldConfig: ...
    @property
    def tick(self) -> int:
        """Control periods stepped so far."""
        ...

    @property
    def time_s(self) -> float:
        """``tick * control_period_s``."""
        ...

    @property
    def robot_ids(self) -> tuple[str, ...]: ...
    @property
    def body_ids(self) -> tuple[str, ...]: ...
    @property
    def dock_ids(self) -> tuple[str, ...]: ...
    def kind(self, body_id: str) -> str: ...
    def bodies(self) -> tuple[BodyInfo, ...]: ...
    def vehicle(self, robot_id: str) -> Vehicle: ...
    def body_vehicle(self, body_id: str) -> Vehicle | None:
        """A body's description as a :class:`Vehicle`: a robot's own; for a payload
        and a dock a rotor-less one with their mass properties, port and envelope
        (a dock's mass is nominal: it never moves); for crew their sphere (a nominal
        mass: they move on their path whatever pushes them)."""
        ...

    def ports(self, body_id: str) -> tuple[Port, ...]: ...

    # bodies joining and leaving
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
        ...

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
        ...

    def add_dock(
        self,
        dock_id: str,
        port_position_m: ArrayLike,
        port_axis: ArrayLike,
        rated_power_w: float = 100.0,
        link_efficiency: float = 0.95,
        power_on: bool = True,
        half_width_m: float = ...,
        depth_m: float = ...,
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
        ...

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
        ...

    def remove(self, body_id: str) -> None: ...
    def attach(self, a: str, b: str) -> None:
        """Weld body ``b`` to body ``a`` at their current relative pose.

        A weld without a port link (a payload fixed to a robot from the start, say):
        it is no coupling and forms no stack. The bodies keep their velocities
        (the weld's solver then brings them to a common motion, conserving momentum
        to its compliance).

        Raises ValueError naming the bodies if either is unknown or crew, they are
        the same body, both are docks or they are already attached.
        """
        ...

    # ports, docks, stacks
    def set_armed(self, robot_id: str, ports: Iterable[str]) -> None:
        """Arm exactly these ports of a robot (the others are disarmed).

        Raises ValueError naming the robot and port for a port its vehicle lacks.
        """
        ...

    def armed_ports(self, body_id: str) -> tuple[str, ...]: ...
    def set_dock_armed(self, dock_id: str, armed: bool) -> None: ...
    def set_dock_power(self, dock_id: str, power_on: bool) -> None: ...
    def dock(self, dock_id: str) -> DockState: ...
    def links(self) -> tuple[Link, ...]: ...
    def stack(self, body_id: str) -> Stack | None: ...
    def stacks(self) -> tuple[Stack, ...]: ...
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
        ...

    # batteries
    def battery_soc(self, robot_id: str) -> float: ...
    def battery_batch(self, robot_ids: Sequence[str] | None = None) -> tuple[Array, Array]:
        """States of charge (R,) and charge powers (R,) W."""
        ...

    def battery_params(self, robot_id: str) -> BatteryParams: ...

    # stepping and reading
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
        ...

    def add_rotor_fault(self, fault: RotorFault) -> None:
        """Break one rotor from ``fault.time_s`` on (:mod:`sim.faults`): from then on
        every period's commands pass :func:`sim.faults.apply_faults` after the clip.

        Raises
        ------
        ValueError naming the robot (unknown) or the rotor (out of range).
        """
        ...

    @property
    def rotor_faults(self) -> tuple[RotorFault, ...]:
        """The faults injected so far (active or to come)."""
        ...

    def truth(self, body_id: str) -> RigidBodyState: ...
    def sensors(self, robot_id: str) -> SensorReading: ...
    def truth_batch(self, body_ids: Sequence[str] | None = None) -> StateBatch:
        """True states of several bodies (default: all, in the order they were added).

        A dock is at rest at its port's pose; a crew member at its path's point
        now, moving with its segment's velocity, attitude the identity.
        """
        ...

    def sensors_batch(self, robot_ids: Sequence[str] | None = None) -> StateBatch: ...
    def neighbours_batch(self) -> NeighbourBatch:
        """The other robots every robot senses now (a depth camera's stand-in).

        A robot is sensed when the sphere around its origin that holds its envelope
        comes within ``neighbour_range_m`` of the sensing robot's centre (distance
        to the sphere's surface), nearest first (ties by the order robots were
        added), at most ``max_neighbours`` (both :class:`sim.config.WorldConfig`).
        Ground truth, no noise, so a lockstep run stays deterministic.
        """
        ...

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
        ...
