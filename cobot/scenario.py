"""Scenario and vehicle files (TOML), parsed into frozen dataclasses.

Every error names the field it is about, with its path in the file, e.g.
``robots[2].goals[0].position_m: expected 3 numbers, got 2``.

A scenario file::

    name = "paper-waypoints"
    duration_s = 60.0          # simulated seconds at most
    seed = 1

    [world]
    module_min_m = [-4.0, -3.0, -1.0]
    module_max_m = [4.0, 3.0, 5.0]
    noise = "paper"            # or "none"
    physics_dt_s = 0.002
    control_period_s = 0.01
    # optional, passed on to the simulator (its defaults otherwise):
    # couple_distance_m, couple_angle_deg, couple_speed_m_s, couple_omega_rad_s,
    # contact_gap_s, battery_capacity_wh, avionics_w, max_charge_w, motor_efficiency,
    # charge_efficiency, rotor_rated_power_w,
    # obstacle_range_m (robots sense crew members this close, default 3 m),
    # neighbour_range_m (robots sense other robots this close, default 3 m)

    [[robots]]
    id = "cobot1"
    position_m = [0.0, 0.0, 1.0]
    attitude_deg = [0.0, 0.0, 0.0]  # XYZ Euler, optional
    vehicle = "vehicles/heavy.toml"  # optional, relative to the scenario file
    initial_soc = 1.0          # optional: battery state of charge at start, [0, 1]

    [[robots.goals]]
    position_m = [1.0, 2.0, 4.0]
    attitude_deg = [0.0, 0.0, 90.0]
    after = "previous"         # or at_s = 5.0, or "cobot2:1": also once cobot2's goal 1 is done
    max_speed_m_s = 0.5        # optional
    tolerance_m = 0.05         # optional
    tolerance_deg = 5.0        # optional
    hold_s = 1.0               # settle this long inside tolerance to count as reached

    [[robots.goals]]
    kind = "dock"              # goto (default) | dock | undock | hold
    target = "dock1"           # a dock, payload or robot id
    target_port = "dock"       # optional: the target's port (dock: "dock", payload: "grip")
    port = "bottom"            # optional: this robot's port
    standoff_m = 0.5           # optional: approach point on the port axis
    approach_speed_m_s = 0.05  # optional: speed of the last leg
    retries = 2                # optional: attempts after the first

    [[robots.goals]]
    kind = "hold"              # stay where it is for hold_s (e.g. to charge)
    hold_s = 30.0

    [[robots.goals]]
    kind = "undock"
    separation_m_s = 0.05      # optional: push apart at this speed
    target = "dock1"           # optional: separate only from this body

    [[payloads]]
    id = "box1"
    mass_kg = 6.0
    radius_m = 0.15
    position_m = [0.0, 0.0, 0.6]
    attach_to = "cobot1"       # optional: rigidly attached at start (unknown to the controller)
    port_position_m = [0.0, 0.0, 0.15]  # optional, body frame; default (0, 0, radius)
    port_axis = [0.0, 0.0, 1.0]         # optional, body frame, outward unit axis
    mass_declared = true       # false: controllers are not told its mass

    [[docks]]
    id = "dock1"
    port_position_m = [0.0, 0.0, -0.85]  # world frame; a coupled robot must fit
    port_axis = [0.0, 0.0, 1.0]          # unit, pointing into the module (away from the wall)
    rated_power_w = 100.0      # optional: most power it delivers
    link_efficiency = 0.95     # optional: share of the power that crosses each link, (0, 1]
    power_on = true            # optional
    station = true             # optional: a `cobot dock` process runs it (cobot run starts it)

    [[crew]]
    id = "astronaut1"
    radius_m = 0.25            # optional: a sphere robots keep clear of
    path = [[0.0, 2.0, 0.0, 2.0], [20.0, -2.0, 0.0, 2.0]]  # [t_s, x, y, z], times increasing
    loop = false               # optional: true starts the path again after its last point

    # Fleet tasks (a scenario with tasks gives its robots no goals: `cobot run` starts
    # the fleet manager and submits each task at its sim time; see launch/run.py)
    [fleet]                    # optional: the manager's options (`cobot fleet` flags)
    charge_below = 0.3         # send robots under this state of charge to a dock
    charge_to = 0.9            # and charge them to this
    queueing = false           # bid on busy robots too
    bid_timeout_s = 1.0        # also: request_timeout_s, reconcile_grace_s, status_stale_s
    lost_after_s = 3.0         # a robot silent this long is gone (also every process's lease)
    named_wait_s = 60.0        # a task naming a gone robot fails after this long

    [[tasks]]
    at_s = 5.0                 # sim time to submit it (default 0)
    request_id = "crew-call-1" # optional: the submit's request id (default "task-<index>")
    kind = "telepresence"      # then the fields `cobot task submit` takes (FleetTaskBody):
    target_id = "astronaut1"   # robot_id, position_m, quat_wxyz or attitude_deg, target_m,
    standoff_m = 1.2           # target_id, standoff_m, duration_s, payload_id, destination_m,
    duration_s = 20.0          # destination_quat_wxyz or destination_attitude_deg, dock_id,
                               # charge_to_soc, max_speed_m_s, priority
    tolerance_m = 0.25         # optional: how the run judges the final pose on the truth
    tolerance_deg = 15.0

    # A day that keeps itself alive (issue 11):
    [[parking]]                # optional: where idle robots wait (none: derived by the
    id = "park1"               # fleet from the module and the docks, fleet/parking.py)
    position_m = [-3.2, 0.0, 3.0]  # inside the module with every robot's envelope
    yaw_deg = 90.0             # optional: the attitude there (about z)

    [traffic]                  # optional: a seeded stream of tasks (fleet/traffic.py)
    rate_per_h = 40.0          # Poisson arrivals, tasks per hour of sim time
    seed = 11                  # the stream is a function of the file and this seed
    start_s = 10.0             # first arrival not before (default 0)
    end_s = 7200.0             # no arrival after
    mix = { goto = 4, hold = 1, telepresence = 2, transport = 1 }  # weights per kind
    margin_m = 0.3             # optional: generated points keep this much beyond the envelope
    [traffic.goto]             # optional, per kind:
    max_speed_m_s = 0.4        #   goto: max_speed_m_s, yaw (random heading: true/false)
    [traffic.hold]             #   hold: duration_s = [min, max]
    duration_s = [2.0, 6.0]    #   telepresence: duration_s, standoff_m, targets (crew ids),
    [traffic.telepresence]     #     point_share (share aimed at points), max_speed_m_s
    targets = ["astronaut1"]   #   transport: payloads (ids; default all), max_speed_m_s

A vehicle file::

    name = "cobot"
    mass_kg = 6.05
    arm_length_m = 0.16
    phi_deg = [55, -55, 55, -55, 55, -55]
    spins = [-1, 1, -1, 1, -1, 1]
    radius_m = 0.21
    height_m = 0.28
    inertia_kg_m2 = [[...], [...], [...]]  # optional; default: solid cylinder of the envelope
    [propeller]
    diameter_m = 0.1016
    thrust_coefficient = 0.11
    power_coefficient = 0.068
    max_speed_rev_s = 300.0
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from cobot import so3, wire
from cobot.path import path_state
from cobot.vehicle import PROPELLER_4IN, MassProperties, Port, Vehicle, space_cobot

ID_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
_AFTER_GOAL = re.compile(r"([A-Za-z0-9_-]{1,64}):([1-9][0-9]*)")


class ScenarioError(ValueError):
    """A scenario or vehicle file is wrong; the message names the field."""


# ---------------------------------------------------------------------------
# field readers
# ---------------------------------------------------------------------------


def _get(table: Mapping[str, Any], key: str, where: str, default: Any = ...) -> Any:
    if key in table:
        return table[key]
    if default is ...:
        raise ScenarioError(f"{where}{key}: missing")
    return default


def _num(
    x: Any, where: str, lo: float = -math.inf, hi: float = math.inf, strict_lo: bool = False
) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise ScenarioError(f"{where}: expected a number, got {x!r}")
    v = float(x)
    if not math.isfinite(v):
        raise ScenarioError(f"{where}: must be finite, got {x!r}")
    if v < lo or (strict_lo and v <= lo):
        raise ScenarioError(f"{where}: must be {'>' if strict_lo else '>='} {lo}, got {v}")
    if v > hi:
        raise ScenarioError(f"{where}: must be <= {hi}, got {v}")
    return v


def _vec(x: Any, n: int, where: str) -> tuple[float, ...]:
    if not isinstance(x, (list, tuple)) or len(x) != n:
        got = len(x) if isinstance(x, (list, tuple)) else type(x).__name__
        raise ScenarioError(f"{where}: expected {n} numbers, got {got}")
    return tuple(_num(v, f"{where}[{i}]") for i, v in enumerate(x))


def _ident(x: Any, where: str) -> str:
    if not isinstance(x, str) or not ID_RE.match(x):
        raise ScenarioError(f"{where}: must be 1-64 characters of A-Z a-z 0-9 _ -, got {x!r}")
    return x


def _check_keys(table: Mapping[str, Any], allowed: set[str], where: str) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ScenarioError(f"{where}{unknown[0]}: unknown field (allowed: {sorted(allowed)})")


# ---------------------------------------------------------------------------
# the module
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class ModuleBox:
    """The module's interior, an axis-aligned box in the world frame (metres)."""

    min_m: tuple[float, float, float] = (-4.0, -3.0, -1.0)
    max_m: tuple[float, float, float] = (4.0, 3.0, 5.0)

    def __post_init__(self) -> None:
        if any(b <= a for a, b in zip(self.min_m, self.max_m, strict=True)):
            raise ScenarioError(
                f"module: max {self.max_m} must exceed min {self.min_m} on every axis"
            )

    def contains(self, point_m: object, margin_m: float = 0.0) -> bool:
        p = np.asarray(point_m, dtype=float)
        return bool(
            np.all(p >= np.asarray(self.min_m) + margin_m)
            and np.all(p <= np.asarray(self.max_m) - margin_m)
        )

    @property
    def centre_m(self) -> tuple[float, float, float]:
        return tuple((a + b) / 2 for a, b in zip(self.min_m, self.max_m, strict=True))

    @property
    def size_m(self) -> tuple[float, float, float]:
        return tuple(b - a for a, b in zip(self.min_m, self.max_m, strict=True))


# ---------------------------------------------------------------------------
# vehicles
# ---------------------------------------------------------------------------

_VEHICLE_KEYS = {
    "name",
    "mass_kg",
    "arm_length_m",
    "phi_deg",
    "spins",
    "radius_m",
    "height_m",
    "inertia_kg_m2",
    "propeller",
    "screen_axis",
    "camera_axis",
}
_PROP_KEYS = {
    "name",
    "diameter_m",
    "thrust_coefficient",
    "power_coefficient",
    "max_speed_rev_s",
    "air_density_kg_m3",
}


def vehicle_from_table(t: Mapping[str, Any], where: str = "") -> Vehicle:
    """A :class:`Vehicle` from a vehicle table (see the module docstring)."""
    _check_keys(t, _VEHICLE_KEYS, where)
    base = space_cobot()
    prop = PROPELLER_4IN
    if "propeller" in t:
        pt = t["propeller"]
        if not isinstance(pt, Mapping):
            raise ScenarioError(f"{where}propeller: expected a table")
        _check_keys(pt, _PROP_KEYS, f"{where}propeller.")
        kw = {
            k: _num(pt[k], f"{where}propeller.{k}", 0.0, strict_lo=True)
            for k in _PROP_KEYS - {"name"}
            if k in pt
        }
        prop = replace(prop, name=str(pt.get("name", "custom")), **kw)
    phi = t.get("phi_deg", [55, -55, 55, -55, 55, -55])
    spins = t.get("spins", [-1, 1, -1, 1, -1, 1])
    if not isinstance(phi, list) or len(phi) != 6:
        raise ScenarioError(f"{where}phi_deg: expected 6 angles, got {phi!r}")
    phi = [_num(p, f"{where}phi_deg[{i}]", -90, 90) for i, p in enumerate(phi)]
    if not isinstance(spins, list) or len(spins) != 6 or any(s not in (-1, 1) for s in spins):
        raise ScenarioError(f"{where}spins: expected 6 signs, each -1 or 1, got {spins!r}")
    mass = _num(t.get("mass_kg", base.mass.mass_kg), f"{where}mass_kg", 0.0, strict_lo=True)
    radius = _num(t.get("radius_m", base.radius_m), f"{where}radius_m", 0.0, strict_lo=True)
    height = _num(t.get("height_m", base.height_m), f"{where}height_m", 0.0, strict_lo=True)
    arm = _num(t.get("arm_length_m", 0.16), f"{where}arm_length_m", 0.0, strict_lo=True)
    v = space_cobot(str(t.get("name", "cobot")), mass, arm, prop, phi, spins, radius, height)
    if "inertia_kg_m2" in t:
        j = t["inertia_kg_m2"]
        if not isinstance(j, list) or len(j) != 3:
            raise ScenarioError(f"{where}inertia_kg_m2: expected a 3x3 matrix")
        rows = tuple(_vec(r, 3, f"{where}inertia_kg_m2[{i}]") for i, r in enumerate(j))
        try:
            v = replace(v, mass=MassProperties(mass, (0.0, 0.0, 0.0), rows))
        except ValueError as exc:
            raise ScenarioError(f"{where}inertia_kg_m2: {exc}") from None
    for key in ("screen_axis", "camera_axis"):
        if key in t:
            a = np.array(_vec(t[key], 3, f"{where}{key}"))
            if np.linalg.norm(a) == 0:
                raise ScenarioError(f"{where}{key}: must be non-zero")
            v = replace(v, **{key: tuple(map(float, a / np.linalg.norm(a)))})
    return v


def read_toml(path: str | Path, what: str) -> dict[str, Any]:
    """The table of a TOML file; a :class:`ScenarioError` naming ``what`` and the
    file if it is missing, unreadable or not TOML."""
    p = Path(path)
    try:
        return tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ScenarioError(f"{what} {p}: not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{what} {p}: cannot read it ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{what} {p}: not valid TOML ({exc})") from None


def load_vehicle(path: str | Path) -> Vehicle:
    """Read a vehicle TOML file."""
    p = Path(path)
    return vehicle_from_table(read_toml(p, "vehicle file"), f"{p.name}: ")


# ---------------------------------------------------------------------------
# scenario
# ---------------------------------------------------------------------------

#: What a route's goal asks of a robot.
GOAL_KINDS = ("goto", "dock", "undock", "hold")
#: Tolerance on the norm of a unit axis given in a file.
AXIS_NORM_TOL = 1e-3
#: The port every dock has (its name in the simulator's describe).
DOCK_PORT = "dock"
#: The port every payload has.
PAYLOAD_PORT = "grip"


@dataclass(frozen=True)
class GoalSpec:
    """One goal of a robot's route.

    ``kind`` ``goto`` flies to ``position_m`` / ``attitude_deg``; ``dock`` couples
    ``port`` (None: the agent chooses) to ``target``'s ``target_port`` (None: the
    target's default), approaching from ``standoff_m`` at ``approach_speed_m_s``
    and trying ``retries`` more times; ``undock`` separates from ``target`` (None:
    from everything) at ``separation_m_s``; ``hold`` stays put for ``hold_s``.
    None for the optional numbers means the agent's default. ``after`` / ``at_s``
    say when a goal may start (after the previous one, or at a sim time);
    ``after = "<robot>:<n>"`` also waits until that robot's ``n``-th goal
    (1-based) is done (``wait_for``), e.g. to stack only once the other robot docked.
    """

    position_m: tuple[float, float, float] | None = None  # goto only
    attitude_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    after: str = "previous"  # "previous" or "time"
    at_s: float = 0.0
    wait_for: tuple[str, int] | None = None  # (robot id, 1-based goal number) done first
    max_speed_m_s: float | None = None
    tolerance_m: float = 0.05
    tolerance_deg: float = 5.0
    hold_s: float = 0.5
    kind: str = "goto"
    target: str | None = None  # dock: required; undock: optional
    target_port: str | None = None
    port: str | None = None
    standoff_m: float | None = None
    approach_speed_m_s: float | None = None
    retries: int | None = None
    separation_m_s: float | None = None

    @property
    def quat_wxyz(self) -> tuple[float, float, float, float]:
        return tuple(map(float, so3.rot_to_quat(so3.euler_xyz_to_rot(self.attitude_deg))))


@dataclass(frozen=True)
class RobotSpec:
    id: str
    position_m: tuple[float, float, float]
    attitude_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    vehicle: Vehicle = field(default_factory=space_cobot)
    vehicle_path: str | None = None
    goals: tuple[GoalSpec, ...] = ()
    initial_soc: float = 1.0  # battery state of charge at start, [0, 1]
    #: planar table: the body axis that points up (``"+z"``, ``"-x"``, ...); then
    #: ``attitude_deg`` gives only the yaw about the vertical (its third angle)
    mounting: str | None = None

    @property
    def quat_wxyz(self) -> tuple[float, float, float, float]:
        rot = so3.euler_xyz_to_rot(self.attitude_deg)
        if self.mounting is not None:
            rot = so3.euler_xyz_to_rot((0.0, 0.0, self.attitude_deg[2])) @ mounting_rotation(
                self.mounting
            )
        return tuple(map(float, so3.rot_to_quat(rot)))

    @property
    def envelope_m(self) -> float:
        """Radius of the sphere around the robot's envelope cylinder (m)."""
        return envelope_radius_m(self.vehicle)


@dataclass(frozen=True)
class PayloadSpec:
    """A solid sphere with one port (``grip``), in its body frame (origin at its centre)."""

    id: str
    mass_kg: float
    radius_m: float
    position_m: tuple[float, float, float]
    attach_to: str | None = None
    port_position_m: tuple[float, float, float] | None = None  # None: (0, 0, radius_m)
    port_axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    mass_declared: bool = True  # False: describe gives controllers no mass for it

    @property
    def port(self) -> Port:
        """The payload's port (body frame)."""
        pos = (0.0, 0.0, self.radius_m) if self.port_position_m is None else self.port_position_m
        return Port(PAYLOAD_PORT, pos, self.port_axis)


@dataclass(frozen=True)
class DockSpec:
    """A charging dock fixed in the module: its port's world pose and its power.

    ``port_axis`` is a unit vector pointing into the module (away from the wall the
    dock sits on); a robot coupled to the port has its centre on that axis.
    Each link of a charging chain passes ``link_efficiency`` of what enters it.
    ``station``: a ``cobot dock`` process runs it (``cobot run`` starts one).
    """

    id: str
    port_position_m: tuple[float, float, float]
    port_axis: tuple[float, float, float]
    rated_power_w: float = 100.0
    link_efficiency: float = 0.95
    power_on: bool = True
    station: bool = True

    @property
    def port(self) -> Port:
        """The dock's port (world frame: the dock's frame is the world's)."""
        return Port(DOCK_PORT, self.port_position_m, self.port_axis)


@dataclass(frozen=True)
class CrewSpec:
    """A crew member: a sphere of ``radius_m`` moving along a piecewise-linear path.

    ``path`` holds ``(t_s, x, y, z)`` points in the world frame with increasing
    times; before the first time the crew member is at the first point, after the
    last at the last one, or, with ``loop``, the path starts again from its first
    point (period ``path[-1][0] - path[0][0]``).
    """

    id: str
    path: tuple[tuple[float, float, float, float], ...]
    radius_m: float = 0.25
    loop: bool = False

    def position_at(self, t_s: float) -> tuple[float, float, float]:
        """Position (m, world frame) at sim time ``t_s`` (s): :func:`cobot.path.path_state`."""
        return path_state(*self._path(), t_s)[0]

    def velocity_at(self, t_s: float) -> tuple[float, float, float]:
        """Velocity (m/s, world frame) at ``t_s``: the slope of the segment it is on
        (:func:`cobot.path.path_state`)."""
        return path_state(*self._path(), t_s)[1]

    def _path(self) -> tuple[tuple[float, ...], tuple[tuple[float, float, float], ...], bool]:
        times = tuple(float(p[0]) for p in self.path)
        points = tuple((float(p[1]), float(p[2]), float(p[3])) for p in self.path)
        return times, points, self.loop


#: ``[world] kind``: the 3-D module (MuJoCo) or the planar air-bearing table (pymunk).
WORLD_KINDS = ("module", "planar")
#: ``[[robots]] mounting`` on the planar table: which body axis points up.
MOUNTINGS = ("+z", "-z", "+x", "-x", "+y", "-y")


@dataclass(frozen=True)
class WorldSpec:
    """The ``[world]`` table. The optional simulator parameters (None: the
    simulator's default) are carried unchanged; see :meth:`sim_options`."""

    module: ModuleBox = field(default_factory=ModuleBox)
    noise: str = "none"
    physics_dt_s: float = 0.002
    control_period_s: float = 0.01
    couple_distance_m: float | None = None
    couple_angle_deg: float | None = None
    couple_speed_m_s: float | None = None
    couple_omega_rad_s: float | None = None
    contact_gap_s: float | None = None
    battery_capacity_wh: float | None = None
    avionics_w: float | None = None
    max_charge_w: float | None = None
    motor_efficiency: float | None = None
    charge_efficiency: float | None = None
    rotor_rated_power_w: float | None = None
    obstacle_range_m: float | None = None
    neighbour_range_m: float | None = None
    gravity_m_s2: float | None = None
    bearing_pad_radius_m: float | None = None
    kind: str = "module"  # or "planar": the air-bearing table (sim.planar)

    @property
    def planar(self) -> bool:
        """Whether this is the planar air-bearing table (agents fly in planar mode)."""
        return self.kind == "planar"

    def sim_options(self) -> dict[str, float]:
        """The optional simulator parameters the file gives: ``{name: value}``."""
        return {k: getattr(self, k) for k in WORLD_SIM_OPTIONS if getattr(self, k) is not None}


#: Optional ``[world]`` numbers passed to the simulator: name -> (lower bound, strict, upper).
_WORLD_SIM_BOUNDS: dict[str, tuple[float, bool, float]] = {
    "couple_distance_m": (0.0, True, math.inf),
    "couple_angle_deg": (0.0, True, 90.0),
    "couple_speed_m_s": (0.0, True, math.inf),
    "couple_omega_rad_s": (0.0, True, math.inf),
    "contact_gap_s": (0.0, False, math.inf),
    "battery_capacity_wh": (0.0, True, math.inf),
    "avionics_w": (0.0, False, math.inf),
    "max_charge_w": (0.0, False, math.inf),
    "motor_efficiency": (0.0, True, 1.0),
    "charge_efficiency": (0.0, True, 1.0),
    "rotor_rated_power_w": (0.0, True, math.inf),
    "obstacle_range_m": (0.0, False, math.inf),
    "neighbour_range_m": (0.0, False, math.inf),
    "gravity_m_s2": (0.0, True, math.inf),
    "bearing_pad_radius_m": (0.0, True, math.inf),
}
WORLD_SIM_OPTIONS = tuple(_WORLD_SIM_BOUNDS)
#: ``[world]`` battery keys that are also a vehicle's ``extra`` keys (per-robot battery).
_VEHICLE_BATTERY_KEYS = frozenset(
    (
        "battery_capacity_wh",
        "avionics_w",
        "max_charge_w",
        "motor_efficiency",
        "charge_efficiency",
        "rotor_rated_power_w",
    )
)


#: Keys of a ``[[tasks]]`` entry besides the task body's own fields.
TASK_EXTRA_KEYS = (
    "at_s",
    "request_id",
    "tolerance_m",
    "tolerance_deg",
    "attitude_deg",
    "destination_attitude_deg",
)
#: How the launcher judges a task's final pose on the ground truth, by kind:
#: (position tolerance m, attitude tolerance deg). Goto: the agent's own goal
#: tolerances; transport: the payload at its destination; telepresence: the
#: standoff distance and the screen axis on the target while it is tracked.
DEFAULT_TASK_TOLERANCES: dict[str, tuple[float, float]] = {
    "goto": (0.05, 5.0),
    "transport": (0.10, 10.0),
    "telepresence": (0.25, 15.0),
}


@dataclass(frozen=True)
class TaskEntry:
    """One ``[[tasks]]`` entry: a fleet task submitted at sim time ``at_s``.

    ``body`` is what ``fleet/tasks/submit`` takes (types checked here; the
    fleet manager's validation checks it against the world when it is submitted);
    ``request_id`` makes the submit idempotent; ``tolerance_m`` / ``tolerance_deg``
    say how the run judges the final pose (None: :data:`DEFAULT_TASK_TOLERANCES`).
    """

    index: int
    body: wire.FleetTaskBody
    at_s: float = 0.0
    request_id: str | None = None
    tolerance_m: float | None = None
    tolerance_deg: float | None = None

    @property
    def kind(self) -> str:
        return self.body.kind

    @property
    def submit_request_id(self) -> str:
        return self.request_id or f"task-{self.index}"

    def tolerances(self) -> tuple[float, float]:
        """(m, deg) the final pose is judged with."""
        m, d = DEFAULT_TASK_TOLERANCES.get(self.kind, (0.05, 5.0))
        return (
            m if self.tolerance_m is None else self.tolerance_m,
            d if self.tolerance_deg is None else self.tolerance_deg,
        )


#: ``[fleet]`` keys -> the ``cobot fleet`` flag each sets, and whether it is a switch.
FLEET_OPTIONS: dict[str, tuple[str, bool]] = {
    "charge_below": ("--charge-below", False),
    "charge_to": ("--charge-to", False),
    "queueing": ("--queueing", True),
    "bid_timeout_s": ("--bid-timeout-s", False),
    "request_timeout_s": ("--request-timeout-s", False),
    "reconcile_grace_s": ("--reconcile-grace-s", False),
    "status_stale_s": ("--status-stale-s", False),
    "lost_after_s": ("--lost-after-s", False),
    "named_wait_s": ("--named-wait-s", False),
    "policy": ("--policy", False),
}
#: ``[fleet] policy``: the fleet's own allocation and charging, or the simple baseline
#: (nearest idle robot, charge below a fixed threshold; benchmarks/long_day.py).
FLEET_POLICIES = ("fleet", "baseline")


#: ``[fleet]`` keys the fleet manager reads from the scenario file itself (not flags).
FLEET_FILE_KEYS = ("min_acceleration_m_s2",)


@dataclass(frozen=True)
class FleetSpec:
    """The ``[fleet]`` table: options for the fleet manager (None: its default).

    ``min_acceleration_m_s2`` (a payload needs two robots when one cannot reach
    it) is read by the manager from the file; the others become its flags.
    ``lost_after_s`` also sets the Zenoh lease of every process the launcher starts.
    """

    charge_below: float | None = None
    charge_to: float | None = None
    queueing: bool = False
    bid_timeout_s: float | None = None
    request_timeout_s: float | None = None
    reconcile_grace_s: float | None = None
    status_stale_s: float | None = None
    lost_after_s: float | None = None
    named_wait_s: float | None = None
    min_acceleration_m_s2: float | None = None
    policy: str | None = None

    def argv(self) -> list[str]:
        """The ``cobot fleet`` flags of the options given."""
        out: list[str] = []
        for key, (flag, switch) in FLEET_OPTIONS.items():
            v = getattr(self, key)
            if switch:
                out += [flag] if v else []
            elif v is not None:
                out += [flag, f"{v}"]
        return out


#: Task kinds a ``[traffic]`` stream may draw, and the keys each kind's table takes.
TRAFFIC_KIND_KEYS: dict[str, frozenset[str]] = {
    "goto": frozenset({"max_speed_m_s", "yaw"}),
    "hold": frozenset({"duration_s"}),
    "telepresence": frozenset(
        {"duration_s", "standoff_m", "targets", "point_share", "max_speed_m_s"}
    ),
    "transport": frozenset({"payloads", "max_speed_m_s"}),
}
#: Defaults of a traffic kind's parameters.
TRAFFIC_HOLD_S = (2.0, 6.0)
TRAFFIC_TELEPRESENCE_S = (5.0, 12.0)
TRAFFIC_STANDOFF_M = 1.0


@dataclass(frozen=True)
class ParkingSpec:
    """A ``[[parking]]`` spot: where an idle robot waits (world frame, m; yaw about z, deg)."""

    id: str
    position_m: tuple[float, float, float]
    yaw_deg: float = 0.0


@dataclass(frozen=True)
class TrafficKind:
    """One kind of a ``[traffic]`` stream: its weight in the mix and its parameters.

    ``duration_s``: (min, max) of a hold's or a telepresence's duration, drawn
    uniformly (s); ``standoff_m``: telepresence distance; ``targets``: crew ids a
    telepresence may face (empty: points only); ``point_share``: share of
    telepresence tasks aimed at a point; ``payloads``: boxes a transport may move
    (empty: every payload); ``yaw``: gotos with a random heading about z.
    """

    kind: str
    weight: float
    duration_s: tuple[float, float] = (0.0, 0.0)
    standoff_m: float = TRAFFIC_STANDOFF_M
    targets: tuple[str, ...] = ()
    point_share: float = 0.5
    payloads: tuple[str, ...] = ()
    max_speed_m_s: float | None = None
    yaw: bool = False


@dataclass(frozen=True)
class TrafficSpec:
    """The ``[traffic]`` table: Poisson arrivals at ``rate_per_h`` between ``start_s``
    and ``end_s`` (sim s), kinds drawn by weight, all from ``seed``; generated
    points stay ``margin_m`` beyond a robot's envelope inside the walls."""

    rate_per_h: float
    end_s: float
    kinds: tuple[TrafficKind, ...]
    seed: int = 0
    start_s: float = 0.0
    margin_m: float = 0.3

    def kind(self, name: str) -> TrafficKind | None:
        return next((k for k in self.kinds if k.kind == name), None)


#: What a broken rotor does (``[[faults]] mode``; :mod:`sim.faults` applies them).
FAULT_MODES = ("stuck_zero", "stuck", "scaled")


@dataclass(frozen=True)
class FaultSpec:
    """``[[faults]]``: from ``time_s`` of sim time, rotor ``rotor`` of robot ``robot``
    is ``stuck_zero``, ``stuck`` at the command ``value``, or ``scaled`` by ``value``."""

    time_s: float
    robot: str
    rotor: int
    mode: str = "stuck_zero"
    value: float = 0.0


@dataclass(frozen=True)
class Scenario:
    name: str
    duration_s: float
    seed: int
    world: WorldSpec
    robots: tuple[RobotSpec, ...]
    payloads: tuple[PayloadSpec, ...] = ()
    source: str | None = None
    docks: tuple[DockSpec, ...] = ()
    crew: tuple[CrewSpec, ...] = ()
    tasks: tuple[TaskEntry, ...] = ()
    fleet: FleetSpec | None = None  # the [fleet] table, if given
    parking: tuple[ParkingSpec, ...] = ()  # declared spots (none: the fleet derives them)
    traffic: TrafficSpec | None = None  # the [traffic] stream, if given
    faults: tuple[FaultSpec, ...] = ()  # rotor faults the simulator injects

    @property
    def uses_fleet(self) -> bool:
        """Whether ``cobot run`` starts the fleet manager: tasks, a [fleet] table or a
        [traffic] stream."""
        return bool(self.tasks) or self.fleet is not None or self.traffic is not None

    def robot(self, robot_id: str) -> RobotSpec:
        for r in self.robots:
            if r.id == robot_id:
                return r
        raise KeyError(robot_id)

    def dock(self, dock_id: str) -> DockSpec:
        for d in self.docks:
            if d.id == dock_id:
                return d
        raise KeyError(dock_id)

    def payload(self, payload_id: str) -> PayloadSpec:
        for p in self.payloads:
            if p.id == payload_id:
                return p
        raise KeyError(payload_id)

    def body_kind(self, body_id: str) -> str | None:
        """``robot``, ``payload``, ``dock``, ``crew`` or None for an unknown id."""
        for kind, bodies in (
            ("robot", self.robots),
            ("payload", self.payloads),
            ("dock", self.docks),
            ("crew", self.crew),
        ):
            if any(b.id == body_id for b in bodies):
                return kind
        return None


NOISE_PRESETS = ("none", "paper")


def envelope_radius_m(vehicle: Vehicle) -> float:
    """Radius of the sphere around a vehicle's envelope cylinder (m): the margin
    its centre keeps from every wall."""
    return 0.5 * math.hypot(2 * vehicle.radius_m, vehicle.height_m)


def _flag(x: Any, where: str) -> bool:
    if not isinstance(x, bool):
        raise ScenarioError(f"{where}: expected true or false, got {x!r}")
    return x


def _unit(x: Any, where: str) -> tuple[float, float, float]:
    v = _vec(x, 3, where)
    n = math.sqrt(sum(c * c for c in v))
    if abs(n - 1.0) > AXIS_NORM_TOL:
        raise ScenarioError(f"{where}: must be a unit vector, got {v} (norm {n:.4g})")
    return (v[0] / n, v[1] / n, v[2] / n)


def _opt_ident(t: Mapping[str, Any], key: str, where: str) -> str | None:
    return None if key not in t else _ident(t[key], f"{where}.{key}")


_GOAL_COMMON = {"kind", "after", "at_s"}
_GOAL_KEYS: dict[str, set[str]] = {
    "goto": _GOAL_COMMON
    | {
        "position_m",
        "attitude_deg",
        "max_speed_m_s",
        "tolerance_m",
        "tolerance_deg",
        "hold_s",
    },
    "dock": _GOAL_COMMON
    | {"target", "target_port", "port", "standoff_m", "approach_speed_m_s", "retries"},
    "undock": _GOAL_COMMON | {"target", "separation_m_s"},
    "hold": _GOAL_COMMON | {"hold_s"},
}


def _goal(t: Any, where: str, module: ModuleBox, margin: float) -> GoalSpec:
    if not isinstance(t, Mapping):
        raise ScenarioError(f"{where}: expected a table")
    kind = t.get("kind", "goto")
    if kind not in GOAL_KINDS:
        raise ScenarioError(f"{where}.kind: must be one of {GOAL_KINDS}, got {kind!r}")
    allowed = _GOAL_KEYS[kind]
    for key in t:
        if key not in allowed and any(key in keys for keys in _GOAL_KEYS.values()):
            raise ScenarioError(f"{where}.{key}: not a field of a {kind} goal")
    _check_keys(t, allowed, f"{where}.")
    if "at_s" in t and "after" in t and t["after"] != "time":
        raise ScenarioError(f'{where}.at_s: give either at_s or after = "previous", not both')
    after = "time" if "at_s" in t else str(t.get("after", "previous"))
    wait_for: tuple[str, int] | None = None
    m = _AFTER_GOAL.fullmatch(after)
    if m is not None:
        after, wait_for = "previous", (m.group(1), int(m.group(2)))
    if after not in ("previous", "time"):
        raise ScenarioError(
            f'{where}.after: must be "previous", "<robot id>:<goal number>" (or give at_s), '
            f"got {after!r}"
        )
    at_s = _num(t.get("at_s", 0.0), f"{where}.at_s", 0.0)

    def opt_pos(key: str, lo: float = 0.0, hi: float = math.inf) -> float | None:
        return None if key not in t else _num(t[key], f"{where}.{key}", lo, hi, strict_lo=True)

    if kind == "dock":
        retries = t.get("retries")
        if retries is not None and (
            isinstance(retries, bool) or not isinstance(retries, int) or not 0 <= retries <= 20
        ):
            raise ScenarioError(f"{where}.retries: expected an integer 0..20, got {retries!r}")
        return GoalSpec(
            after=after,
            wait_for=wait_for,
            at_s=at_s,
            kind=kind,
            target=_ident(_get(t, "target", f"{where}."), f"{where}.target"),
            target_port=_opt_ident(t, "target_port", where),
            port=_opt_ident(t, "port", where),
            standoff_m=opt_pos("standoff_m"),
            approach_speed_m_s=opt_pos("approach_speed_m_s"),
            retries=retries,
        )
    if kind == "undock":
        sep = t.get("separation_m_s")
        return GoalSpec(
            after=after,
            wait_for=wait_for,
            at_s=at_s,
            kind=kind,
            target=_opt_ident(t, "target", where),
            separation_m_s=None if sep is None else _num(sep, f"{where}.separation_m_s", 0.0, 1.0),
        )
    if kind == "hold":
        return GoalSpec(
            after=after,
            wait_for=wait_for,
            at_s=at_s,
            kind=kind,
            hold_s=_num(_get(t, "hold_s", f"{where}."), f"{where}.hold_s", 0.0),
        )
    pos = _vec(_get(t, "position_m", f"{where}."), 3, f"{where}.position_m")
    if not module.contains(pos, margin):
        raise ScenarioError(
            f"{where}.position_m: {pos} is outside the module (with the robot's "
            f"{margin:.2f} m envelope) {module.min_m}..{module.max_m}"
        )
    ms = t.get("max_speed_m_s")
    return GoalSpec(
        position_m=pos,
        attitude_deg=_vec(t.get("attitude_deg", [0, 0, 0]), 3, f"{where}.attitude_deg"),
        after=after,
        wait_for=wait_for,
        at_s=at_s,
        max_speed_m_s=None
        if ms is None
        else _num(ms, f"{where}.max_speed_m_s", 0.0, strict_lo=True),
        tolerance_m=_num(t.get("tolerance_m", 0.05), f"{where}.tolerance_m", 0.0, strict_lo=True),
        tolerance_deg=_num(
            t.get("tolerance_deg", 5.0), f"{where}.tolerance_deg", 0.0, strict_lo=True
        ),
        hold_s=_num(t.get("hold_s", 0.5), f"{where}.hold_s", 0.0),
    )


def _array_of_tables(t: Mapping[str, Any], key: str) -> list[Any]:
    raw = t.get(key, [])
    if not isinstance(raw, list):
        raise ScenarioError(f"{key}: expected an array of tables")
    for i, x in enumerate(raw):
        if not isinstance(x, Mapping):
            raise ScenarioError(f"{key}[{i}]: expected a table")
    return raw


def _world(w: Any) -> WorldSpec:
    if not isinstance(w, Mapping):
        raise ScenarioError("world: expected a table")
    _check_keys(
        w,
        {"module_min_m", "module_max_m", "noise", "physics_dt_s", "control_period_s", "kind"}
        | set(WORLD_SIM_OPTIONS),
        "world.",
    )
    module = ModuleBox(
        _vec(w.get("module_min_m", [-4, -3, -1]), 3, "world.module_min_m"),
        _vec(w.get("module_max_m", [4, 3, 5]), 3, "world.module_max_m"),
    )
    noise = w.get("noise", "none")
    if noise not in NOISE_PRESETS:
        raise ScenarioError(f"world.noise: must be one of {NOISE_PRESETS}, got {noise!r}")
    dt = _num(w.get("physics_dt_s", 0.002), "world.physics_dt_s", 0.0, 0.05, strict_lo=True)
    cp = _num(w.get("control_period_s", 0.01), "world.control_period_s", dt, 1.0)
    if abs(cp / dt - round(cp / dt)) > 1e-9:
        raise ScenarioError(
            f"world.control_period_s: {cp} must be a whole multiple of physics_dt_s {dt}"
        )
    options = {
        k: _num(w[k], f"world.{k}", lo, hi, strict_lo=strict)
        for k, (lo, strict, hi) in _WORLD_SIM_BOUNDS.items()
        if k in w
    }
    kind = w.get("kind", "module")
    if kind not in WORLD_KINDS:
        raise ScenarioError(f"world.kind: must be one of {WORLD_KINDS}, got {kind!r}")
    return WorldSpec(module, noise, dt, cp, **options, kind=kind)


def mounting_rotation(mounting: str) -> Any:
    """The attitude (3, 3) that points body axis ``mounting`` (one of
    :data:`MOUNTINGS`) up (world +z), at zero yaw. Body z is the port axis, so
    ``"+x"`` lays a Space CoBot on its side with its ports facing -x and +x."""
    if mounting not in MOUNTINGS:
        raise ScenarioError(f"mounting: must be one of {MOUNTINGS}, got {mounting!r}")
    roll, pitch = {
        "+z": (0.0, 0.0),
        "-z": (180.0, 0.0),
        "+x": (0.0, -90.0),
        "-x": (0.0, 90.0),
        "+y": (90.0, 0.0),
        "-y": (-90.0, 0.0),
    }[mounting]
    return so3.euler_xyz_to_rot((roll, pitch, 0.0))


def _robot(r: Mapping[str, Any], where: str, module: ModuleBox, base_dir: Path | None) -> RobotSpec:
    _check_keys(
        r,
        {"id", "position_m", "attitude_deg", "vehicle", "goals", "initial_soc", "mounting"},
        f"{where}.",
    )
    rid = _ident(_get(r, "id", f"{where}."), f"{where}.id")
    vehicle = space_cobot(rid)
    vpath = None
    if "vehicle" in r:
        vp = r["vehicle"]
        if isinstance(vp, Mapping):
            vehicle = vehicle_from_table(vp, f"{where}.vehicle.")
        elif isinstance(vp, str):
            path = Path(vp) if base_dir is None else (base_dir / vp)
            vehicle = load_vehicle(path)
            vpath = str(path)
        else:
            raise ScenarioError(f"{where}.vehicle: expected a file path or a table")
        vehicle = replace(vehicle, name=rid)
    margin = envelope_radius_m(vehicle)
    pos = _vec(_get(r, "position_m", f"{where}."), 3, f"{where}.position_m")
    if not module.contains(pos, margin):
        raise ScenarioError(
            f"{where}.position_m: robot {rid!r} at {pos} is outside the module "
            f"(with its {margin:.2f} m envelope) {module.min_m}..{module.max_m}"
        )
    goals_raw = r.get("goals", [])
    if not isinstance(goals_raw, list):
        raise ScenarioError(f"{where}.goals: expected an array of tables")
    goals = tuple(_goal(g, f"{where}.goals[{j}]", module, margin) for j, g in enumerate(goals_raw))
    return RobotSpec(
        rid,
        pos,
        _vec(r.get("attitude_deg", [0, 0, 0]), 3, f"{where}.attitude_deg"),
        vehicle,
        vpath,
        goals,
        _num(r.get("initial_soc", 1.0), f"{where}.initial_soc", 0.0, 1.0),
        _mounting(r, where),
    )


def _mounting(r: Mapping[str, Any], where: str) -> str | None:
    m = r.get("mounting")
    if m is None:
        return None
    if m not in MOUNTINGS:
        raise ScenarioError(f"{where}.mounting: must be one of {MOUNTINGS}, got {m!r}")
    att = r.get("attitude_deg", [0, 0, 0])
    if isinstance(att, list) and len(att) == 3 and (att[0] != 0 or att[1] != 0):
        raise ScenarioError(
            f"{where}.attitude_deg: with a mounting only the yaw (third angle) may be set, "
            f"got {att!r}"
        )
    return str(m)


def _payload(p: Mapping[str, Any], where: str, module: ModuleBox, robots: set[str]) -> PayloadSpec:
    _check_keys(
        p,
        {
            "id",
            "mass_kg",
            "radius_m",
            "position_m",
            "attach_to",
            "port_position_m",
            "port_axis",
            "mass_declared",
        },
        f"{where}.",
    )
    pid = _ident(_get(p, "id", f"{where}."), f"{where}.id")
    attach = p.get("attach_to")
    if attach is not None and attach not in robots:
        raise ScenarioError(f"{where}.attach_to: unknown robot {attach!r}")
    radius = _num(_get(p, "radius_m", f"{where}."), f"{where}.radius_m", 0.0, strict_lo=True)
    pos = _vec(_get(p, "position_m", f"{where}."), 3, f"{where}.position_m")
    if not module.contains(pos, radius):
        raise ScenarioError(f"{where}.position_m: payload {pid!r} is outside the module")
    port_pos = None
    if "port_position_m" in p:
        port_pos = _vec(p["port_position_m"], 3, f"{where}.port_position_m")
        if math.sqrt(sum(c * c for c in port_pos)) > 2.0 * radius:
            raise ScenarioError(
                f"{where}.port_position_m: {port_pos} is farther than twice the radius "
                f"({2 * radius:.3g} m) from the payload's centre"
            )
    return PayloadSpec(
        pid,
        _num(_get(p, "mass_kg", f"{where}."), f"{where}.mass_kg", 0.0, strict_lo=True),
        radius,
        pos,
        attach,
        port_pos,
        _unit(p["port_axis"], f"{where}.port_axis") if "port_axis" in p else (0.0, 0.0, 1.0),
        _flag(p.get("mass_declared", True), f"{where}.mass_declared"),
    )


def _dock(
    d: Mapping[str, Any], where: str, module: ModuleBox, envelopes: list[tuple[str, float, float]]
) -> DockSpec:
    """``envelopes``: (robot's name, envelope radius, height) of every robot that may couple."""
    _check_keys(
        d,
        {
            "id",
            "port_position_m",
            "port_axis",
            "rated_power_w",
            "link_efficiency",
            "power_on",
            "station",
        },
        f"{where}.",
    )
    did = _ident(_get(d, "id", f"{where}."), f"{where}.id")
    port = _vec(_get(d, "port_position_m", f"{where}."), 3, f"{where}.port_position_m")
    axis = _unit(_get(d, "port_axis", f"{where}."), f"{where}.port_axis")
    if not module.contains(port):
        raise ScenarioError(
            f"{where}.port_position_m: dock {did!r} port {port} is outside the module "
            f"{module.min_m}..{module.max_m}"
        )
    for rid, margin, height in envelopes:
        centre = tuple(p + a * height / 2 for p, a in zip(port, axis, strict=True))
        if not module.contains(centre, margin):
            c = ", ".join(f"{x:.3f}" for x in centre)
            raise ScenarioError(
                f"{where}.port_position_m: {rid} coupled to dock {did!r} would have its "
                f"centre at ({c}), closer than its {margin:.2f} m envelope to a wall of the "
                f"module {module.min_m}..{module.max_m} (move the port away from the wall or "
                "check that port_axis points into the module)"
            )
    return DockSpec(
        did,
        port,
        axis,
        _num(d.get("rated_power_w", 100.0), f"{where}.rated_power_w", 0.0),
        _num(d.get("link_efficiency", 0.95), f"{where}.link_efficiency", 0.0, 1.0, strict_lo=True),
        _flag(d.get("power_on", True), f"{where}.power_on"),
        _flag(d.get("station", True), f"{where}.station"),
    )


def _crew(c: Mapping[str, Any], where: str, module: ModuleBox) -> CrewSpec:
    _check_keys(c, {"id", "radius_m", "path", "loop"}, f"{where}.")
    cid = _ident(_get(c, "id", f"{where}."), f"{where}.id")
    radius = _num(c.get("radius_m", 0.25), f"{where}.radius_m", 0.0, strict_lo=True)
    raw = _get(c, "path", f"{where}.")
    if not isinstance(raw, list) or not raw:
        raise ScenarioError(f"{where}.path: expected a non-empty array of [t_s, x, y, z]")
    path: list[tuple[float, float, float, float]] = []
    for k, pt in enumerate(raw):
        w = f"{where}.path[{k}]"
        t, x, y, z = _vec(pt, 4, w)
        if t < 0:
            raise ScenarioError(f"{w}: time must be >= 0, got {t}")
        if path and t <= path[-1][0]:
            raise ScenarioError(f"{w}: times must increase, got {t} after {path[-1][0]}")
        if not module.contains((x, y, z), radius):
            raise ScenarioError(
                f"{w}: ({x}, {y}, {z}) is outside the module (with the {radius:.2f} m radius) "
                f"{module.min_m}..{module.max_m}"
            )
        path.append((t, x, y, z))
    return CrewSpec(cid, tuple(path), radius, _flag(c.get("loop", False), f"{where}.loop"))


def _fault(f: Mapping[str, Any], where: str, robots: Mapping[str, RobotSpec]) -> FaultSpec:
    _check_keys(f, {"time_s", "robot", "rotor", "mode", "value"}, f"{where}.")
    t = _num(_get(f, "time_s", f"{where}."), f"{where}.time_s", 0.0)
    rid = _ident(_get(f, "robot", f"{where}."), f"{where}.robot")
    if rid not in robots:
        raise ScenarioError(f"{where}.robot: no robot {rid!r} (robots: {sorted(robots)})")
    n = robots[rid].vehicle.n_rotors
    rotor = _get(f, "rotor", f"{where}.")
    if isinstance(rotor, bool) or not isinstance(rotor, int) or not 0 <= rotor < n:
        raise ScenarioError(f"{where}.rotor: expected an index 0..{n - 1}, got {rotor!r}")
    mode = f.get("mode", "stuck_zero")
    if mode not in FAULT_MODES:
        raise ScenarioError(f"{where}.mode: expected one of {', '.join(FAULT_MODES)}, got {mode!r}")
    if mode == "stuck":
        value = _num(_get(f, "value", f"{where}."), f"{where}.value", -1.0, 1.0)
    elif mode == "scaled":
        value = _num(_get(f, "value", f"{where}."), f"{where}.value", 0.0, 1.0)
        if value >= 1.0:
            raise ScenarioError(f"{where}.value: a scaled rotor's factor must be < 1, got {value}")
    else:
        if "value" in f:
            raise ScenarioError(f"{where}.value: a stuck_zero rotor takes no value")
        value = 0.0
    return FaultSpec(t, rid, rotor, mode, value)


def _fleet(f: Any) -> FleetSpec:
    if not isinstance(f, Mapping):
        raise ScenarioError("fleet: expected a table")
    _check_keys(f, set(FLEET_OPTIONS) | set(FLEET_FILE_KEYS), "fleet.")
    kw: dict[str, Any] = {
        k: _num(f[k], f"fleet.{k}", 0.0, strict_lo=True) for k in FLEET_FILE_KEYS if k in f
    }
    for key, (_, switch) in FLEET_OPTIONS.items():
        if key not in f:
            continue
        if switch:
            kw[key] = _flag(f[key], f"fleet.{key}")
        elif key == "policy":
            if f[key] not in FLEET_POLICIES:
                raise ScenarioError(
                    f"fleet.policy: {f[key]!r} is not one of {', '.join(FLEET_POLICIES)}"
                )
            kw[key] = f[key]
        elif key in ("charge_below", "charge_to"):
            kw[key] = _num(f[key], f"fleet.{key}", 0.0, 1.0)
        else:
            kw[key] = _num(f[key], f"fleet.{key}", 0.0, strict_lo=key != "reconcile_grace_s")
    spec = FleetSpec(**kw)
    below = 0.3 if spec.charge_below is None else spec.charge_below
    to = 0.9 if spec.charge_to is None else spec.charge_to
    if to <= below:
        raise ScenarioError(f"fleet.charge_to: {to} must be above charge_below {below}")
    return spec


def _euler_quat(x: Any, where: str) -> tuple[float, float, float, float]:
    deg = _vec(x, 3, where)
    return tuple(map(float, so3.rot_to_quat(so3.euler_xyz_to_rot(deg))))  # type: ignore[return-value]


_BODY_FIELDS = frozenset(wire.FleetTaskBody.__struct_fields__)


def _task(t: Mapping[str, Any], i: int, kinds: Mapping[str, str]) -> TaskEntry:
    """A ``[[tasks]]`` entry; ``kinds``: body id -> its kind (robot, payload, dock, crew)."""
    where = f"tasks[{i}]"
    _check_keys(t, set(_BODY_FIELDS) | set(TASK_EXTRA_KEYS), f"{where}.")
    body = {k: v for k, v in t.items() if k in _BODY_FIELDS}
    if "kind" not in body:
        raise ScenarioError(f"{where}.kind: missing (one of {', '.join(wire.FLEET_TASK_KINDS)})")
    if body["kind"] not in wire.FLEET_TASK_KINDS:
        raise ScenarioError(
            f"{where}.kind: must be one of {', '.join(wire.FLEET_TASK_KINDS)}, got {t['kind']!r}"
        )
    for deg, quat in (
        ("attitude_deg", "quat_wxyz"),
        ("destination_attitude_deg", "destination_quat_wxyz"),
    ):
        if deg in t:
            if quat in t:
                raise ScenarioError(f"{where}.{deg}: give {deg} or {quat}, not both")
            body[quat] = _euler_quat(t[deg], f"{where}.{deg}")
    try:
        fb = wire.FleetTaskBody(**body)
    except wire.WireError as exc:
        raise ScenarioError(f"{where}.{exc}") from None
    except TypeError as exc:
        raise ScenarioError(f"{where}: {exc}") from None
    for key, want in (("robot_id", "robot"), ("payload_id", "payload")):
        v = getattr(fb, key)
        if v is not None and kinds.get(v) != want:
            raise ScenarioError(f"{where}.{key}: unknown {want} {v!r}")
    if fb.dock_id is not None and fb.dock_id != "nearest" and kinds.get(fb.dock_id) != "dock":
        raise ScenarioError(f'{where}.dock_id: unknown dock {fb.dock_id!r} (or "nearest")')
    if fb.target_id is not None and fb.target_id not in kinds:
        raise ScenarioError(f"{where}.target_id: unknown body {fb.target_id!r}")
    rid = t.get("request_id")
    if rid is not None:
        try:
            wire.check_id(rid, f"{where}.request_id")
        except wire.WireError as exc:
            raise ScenarioError(str(exc)) from None
    tol = {
        k: _num(t[k], f"{where}.{k}", 0.0, strict_lo=True)
        for k in ("tolerance_m", "tolerance_deg")
        if k in t
    }
    return TaskEntry(i, fb, _num(t.get("at_s", 0.0), f"{where}.at_s", 0.0), rid, **tol)


def _parking(raw: list[Any], module: ModuleBox, envelope_m: float) -> tuple[ParkingSpec, ...]:
    """The ``[[parking]]`` spots: inside the module with ``envelope_m`` (the largest
    robot's), ids unique, two spots at least two envelopes apart."""
    out: list[ParkingSpec] = []
    for i, t in enumerate(raw):
        where = f"parking[{i}]"
        _check_keys(t, {"id", "position_m", "yaw_deg"}, f"{where}.")
        pid = _ident(t.get("id", f"park{i + 1}"), f"{where}.id")
        if any(o.id == pid for o in out):
            raise ScenarioError(f"{where}.id: duplicate parking id {pid!r}")
        pos = _vec(_get(t, "position_m", f"{where}."), 3, f"{where}.position_m")
        if not module.contains(pos, envelope_m):
            raise ScenarioError(
                f"{where}.position_m: {pos} is outside the module (with the robots' "
                f"{envelope_m:.2f} m envelope) {module.min_m}..{module.max_m}"
            )
        for j, o in enumerate(out):
            gap = math.dist(pos, o.position_m)
            if gap < 2.0 * envelope_m:
                raise ScenarioError(
                    f"{where}.position_m: {gap:.2f} m from parking[{j}], closer than two "
                    f"robot envelopes ({2.0 * envelope_m:.2f} m)"
                )
        yaw = _num(t.get("yaw_deg", 0.0), f"{where}.yaw_deg", -360.0, 360.0)
        out.append(ParkingSpec(pid, pos, yaw))
    return tuple(out)


def _range(x: Any, where: str) -> tuple[float, float]:
    lo, hi = _vec(x, 2, where)
    if lo < 0 or hi < lo:
        raise ScenarioError(f"{where}: expected [min, max] with 0 <= min <= max, got {[lo, hi]}")
    return lo, hi


def _ids(x: Any, where: str, known: set[str], what: str) -> tuple[str, ...]:
    if not isinstance(x, list):
        raise ScenarioError(f"{where}: expected an array of {what} ids")
    for k, v in enumerate(x):
        if v not in known:
            raise ScenarioError(f"{where}[{k}]: unknown {what} {v!r} (known: {sorted(known)})")
    return tuple(x)


def _traffic_kind(
    name: str, weight: float, t: Any, crew: set[str], payloads: set[str]
) -> TrafficKind:
    where = f"traffic.{name}"
    if not isinstance(t, Mapping):
        raise ScenarioError(f"{where}: expected a table")
    _check_keys(t, set(TRAFFIC_KIND_KEYS[name]), f"{where}.")
    kw: dict[str, Any] = {}
    if "max_speed_m_s" in t:
        kw["max_speed_m_s"] = _num(t["max_speed_m_s"], f"{where}.max_speed_m_s", 0.0, True)
    if name == "goto":
        kw["yaw"] = _flag(t.get("yaw", False), f"{where}.yaw")
    if name in ("hold", "telepresence"):
        default = TRAFFIC_HOLD_S if name == "hold" else TRAFFIC_TELEPRESENCE_S
        kw["duration_s"] = _range(t.get("duration_s", list(default)), f"{where}.duration_s")
    if name == "telepresence":
        kw["standoff_m"] = _num(
            t.get("standoff_m", TRAFFIC_STANDOFF_M), f"{where}.standoff_m", 0.0, strict_lo=True
        )
        kw["targets"] = _ids(t.get("targets", sorted(crew)), f"{where}.targets", crew, "crew")
        share = t.get("point_share", 0.5 if kw["targets"] else 1.0)
        kw["point_share"] = _num(share, f"{where}.point_share", 0.0, 1.0)
        if not kw["targets"] and kw["point_share"] < 1.0:
            raise ScenarioError(f"{where}.point_share: no crew targets, so it must be 1")
    if name == "transport":
        kw["payloads"] = _ids(
            t.get("payloads", sorted(payloads)), f"{where}.payloads", payloads, "payload"
        )
        if not kw["payloads"]:
            raise ScenarioError(f"{where}.payloads: a transport needs a payload to move")
    return TrafficKind(name, weight, **kw)


def _traffic(t: Any, crew: set[str], payloads: set[str]) -> TrafficSpec:
    """The ``[traffic]`` table (see the module docstring), every error naming its key."""
    if not isinstance(t, Mapping):
        raise ScenarioError("traffic: expected a table")
    base = {"rate_per_h", "seed", "start_s", "end_s", "mix", "margin_m"}
    _check_keys(t, base | set(TRAFFIC_KIND_KEYS), "traffic.")
    rate = _num(_get(t, "rate_per_h", "traffic."), "traffic.rate_per_h", 0.0, strict_lo=True)
    start = _num(t.get("start_s", 0.0), "traffic.start_s", 0.0)
    end = _num(_get(t, "end_s", "traffic."), "traffic.end_s", start, strict_lo=True)
    seed = t.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ScenarioError(f"traffic.seed: expected an integer >= 0, got {seed!r}")
    mix = _get(t, "mix", "traffic.")
    if not isinstance(mix, Mapping) or not mix:
        raise ScenarioError("traffic.mix: expected a table of kind = weight")
    for k in mix:
        if k not in TRAFFIC_KIND_KEYS:
            raise ScenarioError(
                f"traffic.mix.{k}: not a kind a stream can draw "
                f"(one of {sorted(TRAFFIC_KIND_KEYS)})"
            )
    weights = {k: _num(w, f"traffic.mix.{k}", 0.0) for k, w in mix.items()}
    if sum(weights.values()) <= 0:
        raise ScenarioError("traffic.mix: the weights must not all be 0")
    for k in TRAFFIC_KIND_KEYS:
        if k in t and weights.get(k, 0.0) <= 0:
            raise ScenarioError(f"traffic.{k}: parameters for a kind the mix does not draw")
    kinds = tuple(
        _traffic_kind(k, w, t.get(k, {}), crew, payloads)
        for k, w in sorted(weights.items())
        if w > 0
    )
    margin = _num(t.get("margin_m", 0.3), "traffic.margin_m", 0.0)
    return TrafficSpec(rate, end, kinds, seed, start, margin)


def _check_goal_refs(
    robots: list[RobotSpec], payloads: list[PayloadSpec], docks: list[DockSpec]
) -> None:
    """Every dock/undock goal names a body that exists and ports it has; every
    ``after = "<robot>:<n>"`` names another robot's existing goal."""
    ports: dict[str, tuple[str, tuple[str, ...]]] = {}
    for r in robots:
        ports[r.id] = ("robot", tuple(p.name for p in r.vehicle.ports))
    for p in payloads:
        ports[p.id] = ("payload", (PAYLOAD_PORT,))
    for d in docks:
        ports[d.id] = ("dock", (DOCK_PORT,))
    routes = {r.id: len(r.goals) for r in robots}
    for i, r in enumerate(robots):
        own = ports[r.id][1]
        for j, g in enumerate(r.goals):
            where = f"robots[{i}].goals[{j}]"
            if g.wait_for is not None:
                other, n = g.wait_for
                if other == r.id:
                    raise ScenarioError(f"{where}.after: {other!r} is this robot (use previous)")
                if other not in routes:
                    raise ScenarioError(f"{where}.after: unknown robot {other!r}")
                if n > routes[other]:
                    raise ScenarioError(
                        f"{where}.after: robot {other!r} has {routes[other]} goals, not {n}"
                    )
            if g.kind not in ("dock", "undock"):
                continue
            if g.target is not None:
                if g.target == r.id:
                    raise ScenarioError(f"{where}.target: robot {r.id!r} cannot {g.kind} itself")
                if g.target not in ports:
                    raise ScenarioError(
                        f"{where}.target: unknown body {g.target!r} (docks, payloads and "
                        f"robots: {sorted(ports)})"
                    )
            if g.kind != "dock":
                continue
            kind, theirs = ports[g.target]
            if g.target_port is not None and g.target_port not in theirs:
                raise ScenarioError(
                    f"{where}.target_port: {kind} {g.target!r} has no port {g.target_port!r} "
                    f"(has {list(theirs)})"
                )
            if g.port is not None and g.port not in own:
                raise ScenarioError(
                    f"{where}.port: robot {r.id!r} has no port {g.port!r} (has {list(own)})"
                )


_TOP_KEYS = {
    "name",
    "duration_s",
    "seed",
    "world",
    "robots",
    "payloads",
    "docks",
    "crew",
    "tasks",
    "fleet",
    "parking",
    "traffic",
    "faults",
}


def scenario_from_table(
    t: Mapping[str, Any], base_dir: Path | None = None, source: str | None = None
) -> Scenario:
    """A :class:`Scenario` from a parsed TOML table."""
    _check_keys(t, _TOP_KEYS, "")
    world = _world(t.get("world", {}))
    module = world.module
    robots, payloads, docks, crew, envelopes = _bodies(t, module, base_dir)
    _check_goal_refs(robots, payloads, docks)

    kinds = {r.id: "robot" for r in robots}
    kinds.update({p.id: "payload" for p in payloads})
    kinds.update({d.id: "dock" for d in docks})
    kinds.update({c.id: "crew" for c in crew})
    tasks = tuple(_task(x, i, kinds) for i, x in enumerate(_array_of_tables(t, "tasks")))
    fleet = _fleet(t["fleet"]) if "fleet" in t else None
    parking = _parking(_array_of_tables(t, "parking"), module, max(e[1] for e in envelopes))
    traffic = (
        _traffic(t["traffic"], {c.id for c in crew}, {p.id for p in payloads})
        if "traffic" in t
        else None
    )
    by_id = {r.id: r for r in robots}
    faults = tuple(
        _fault(f, f"faults[{i}]", by_id) for i, f in enumerate(_array_of_tables(t, "faults"))
    )
    if tasks or fleet is not None or traffic is not None:
        _check_no_scripted_goals(robots)
    _check_request_ids(tasks)
    return Scenario(
        name=str(t.get("name", "scenario")),
        duration_s=_num(t.get("duration_s", 60.0), "duration_s", 0.0, strict_lo=True),
        seed=int(_num(t.get("seed", 0), "seed", 0)),
        world=world,
        robots=tuple(_with_world_battery(robots, world)),
        payloads=tuple(payloads),
        source=source,
        docks=tuple(docks),
        crew=tuple(crew),
        tasks=tasks,
        fleet=fleet,
        parking=parking,
        traffic=traffic,
        faults=faults,
    )


def _bodies(
    t: Mapping[str, Any], module: ModuleBox, base_dir: Path | None
) -> tuple[
    list[RobotSpec],
    list[PayloadSpec],
    list[DockSpec],
    list[CrewSpec],
    list[tuple[str, float, float]],
]:
    """The robots, payloads, docks and crew of a scenario table (ids unique across
    all), and each robot's envelope ``(name, radius_m, height_m)`` (the paper's
    robot's when there is none) that a dock must leave room for."""
    seen: set[str] = set()

    def unique(body_id: str, where: str) -> None:
        if body_id in seen:
            raise ScenarioError(f"{where}.id: duplicate id {body_id!r}")
        seen.add(body_id)

    robots: list[RobotSpec] = []
    for i, r in enumerate(_array_of_tables(t, "robots")):
        spec = _robot(r, f"robots[{i}]", module, base_dir)
        unique(spec.id, f"robots[{i}]")
        robots.append(spec)

    payloads: list[PayloadSpec] = []
    for i, p in enumerate(_array_of_tables(t, "payloads")):
        spec = _payload(p, f"payloads[{i}]", module, {r.id for r in robots})
        unique(spec.id, f"payloads[{i}]")
        payloads.append(spec)

    # A dock must leave room for any robot of the scenario (the paper's robot if none).
    vehicles = [r.vehicle for r in robots] or [space_cobot()]
    names = [f"robot {r.id!r}" for r in robots] or ["the default robot"]
    envelopes = [
        (n, envelope_radius_m(v), v.height_m) for n, v in zip(names, vehicles, strict=True)
    ]
    docks: list[DockSpec] = []
    for i, d in enumerate(_array_of_tables(t, "docks")):
        spec = _dock(d, f"docks[{i}]", module, envelopes)
        unique(spec.id, f"docks[{i}]")
        docks.append(spec)

    crew: list[CrewSpec] = []
    for i, c in enumerate(_array_of_tables(t, "crew")):
        spec = _crew(c, f"crew[{i}]", module)
        unique(spec.id, f"crew[{i}]")
        crew.append(spec)
    return robots, payloads, docks, crew, envelopes


def _check_no_scripted_goals(robots: Sequence[RobotSpec]) -> None:
    """A scenario the fleet manager dispatches has no robot's scripted goals."""
    for i, r in enumerate(robots):
        if r.goals:
            raise ScenarioError(
                f"robots[{i}].goals: a scenario with [[tasks]], [fleet] or [traffic] has "
                "no scripted goals (the fleet manager dispatches the tasks)"
            )


def _check_request_ids(tasks: Sequence[TaskEntry]) -> None:
    """No two tasks submit with one request id."""
    seen_rid: dict[str, int] = {}
    for k in tasks:
        prev = seen_rid.setdefault(k.submit_request_id, k.index)
        if prev != k.index:
            raise ScenarioError(
                f"tasks[{k.index}].request_id: {k.submit_request_id!r} is tasks[{prev}]'s too"
            )


def _with_world_battery(robots: list[RobotSpec], world: WorldSpec) -> list[RobotSpec]:
    """The robots with the world's battery figures in their vehicles' ``extra`` (a
    vehicle's own win): the simulator reads them there and describes them, so an
    agent's bids use the same."""
    battery = {k: v for k, v in world.sim_options().items() if k in _VEHICLE_BATTERY_KEYS}
    if not battery:
        return robots
    return [
        replace(r, vehicle=replace(r.vehicle, extra={**battery, **r.vehicle.extra})) for r in robots
    ]


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file."""
    p = Path(path)
    return scenario_from_table(read_toml(p, "scenario file"), p.parent, str(p))
