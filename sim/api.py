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
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cobot.vehicle import Port, Vehicle
from sim.battery import BatteryParams
from sim.config import WorldConfig
from sim.sensors import StateBatch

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


class WorldAPI(Protocol):
    """The world as the simulator server drives it (one thread only).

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
    def body_vehicle(self, body_id: str) -> Vehicle | None: ...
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
    ) -> None: ...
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
    ) -> None: ...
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
    ) -> None: ...
    def add_crew(
        self, body_id: str, radius_m: float, path: Sequence[Sequence[object]], loop: bool = False
    ) -> None: ...
    def remove(self, body_id: str) -> None: ...
    def attach(self, a: str, b: str) -> None: ...

    # ports, docks, stacks
    def set_armed(self, robot_id: str, ports: Iterable[str]) -> None: ...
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
    ) -> tuple[WorldEvent, ...]: ...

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
        """Advance control periods holding the rotor commands (robot id -> (N,) ``u``)."""
        ...

    def truth_batch(self, body_ids: Sequence[str] | None = None) -> StateBatch: ...
    def sensors_batch(self, robot_ids: Sequence[str] | None = None) -> StateBatch: ...
    def obstacles_batch(
        self, robot_ids: Sequence[str] | None = None
    ) -> dict[str, tuple[SensedObstacle, ...]]: ...
