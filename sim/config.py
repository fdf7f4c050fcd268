"""Configuration of the simulated world: module, clock, sensor noise, optional effects.

Everything here is a frozen dataclass with units in the field names. A world
configuration can be read from a plain mapping (a TOML or JSON table) with
:meth:`WorldConfig.from_dict`; its keys are the field names below, and the
module box is given, as in scenario files, by ``module_min_m`` / ``module_max_m``::

    {"module_min_m": [-4, -3, -1], "module_max_m": [4, 3, 5],
     "physics_dt_s": 0.002, "control_period_s": 0.01, "seed": 1,
     "noise": "paper",                       # or "none", or a table of stds
     "motor_time_constant_s": 0.05,          # optional first-order motor lag
     "cabin_drag": {"linear_n_s_m": 0.0, "quadratic_n_s2_m2": 0.07,
                    "angular_linear_nm_s_rad": 0.0,
                    "angular_quadratic_nm_s2_rad2": 0.0},
     # the coupling rule (sim.coupling) and contact episodes
     "couple_distance_m": 0.03, "couple_angle_deg": 6.0,
     "couple_speed_m_s": 0.15, "couple_omega_rad_s": 0.3, "contact_gap_s": 0.1,
     # every robot's battery (sim.battery.BatteryParams)
     "battery_capacity_wh": 60.0, "avionics_w": 12.0, "max_charge_w": 60.0,
     "motor_efficiency": 0.8, "charge_efficiency": 1.0, "rotor_rated_power_w": 24.4,
     # the crew members a robot senses (sim.world.World.obstacles_batch)
     "obstacle_range_m": 3.0, "max_obstacles": 8,
     # the other robots a robot senses (sim.world.World.neighbours_batch)
     "neighbour_range_m": 3.0, "max_neighbours": 8,
     # the planar air-bearing table (sim.planar) instead of the 3-D module
     "kind": "planar", "gravity_m_s2": 9.81, "bearing_pad_radius_m": 0.1}
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

from cobot.scenario import WORLD_KINDS, ModuleBox
from cobot.wire import MAX_NEIGHBOURS, MAX_OBSTACLES
from sim.battery import BatteryParams
from sim.coupling import CouplingRule

#: Seeds are Philox keys (see :mod:`sim.sensors`): unsigned 64-bit integers.
MAX_SEED = 2**64 - 1


def _finite(x: Any, where: str, lo: float = 0.0, strict: bool = False) -> float:
    """A finite number >= lo (or > lo if strict), else a ValueError naming ``where``."""
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise ValueError(f"{where}: expected a number, got {x!r}")
    v = float(x)
    if not math.isfinite(v) or v < lo or (strict and v <= lo):
        raise ValueError(f"{where}: must be finite and {'>' if strict else '>='} {lo}, got {x!r}")
    return v


@dataclass(frozen=True)
class SensorNoise:
    """Standard deviations of the zero-mean Gaussian sensor noise, per axis.

    Position and velocity noise are added per world axis; angular-velocity
    noise per body axis. Attitude noise is a rotation vector ``delta`` with
    independent per-axis components of std ``attitude_std_deg`` in the body
    frame, applied as ``R_measured = R_true exp(hat(delta))`` (so the total
    error angle ``|delta|`` is Maxwell-distributed with mean about 1.6 std).
    """

    position_std_m: float = 0.0
    velocity_std_m_s: float = 0.0
    attitude_std_deg: float = 0.0
    omega_std_deg_s: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            _finite(getattr(self, f.name), f"noise.{f.name}")

    @property
    def is_zero(self) -> bool:
        return all(getattr(self, f.name) == 0.0 for f in fields(self))


#: Named noise presets. "paper": Roque & Ventura Sec. VI (2 cm, 2 cm/s, 5 deg, 1 deg/s).
NOISE_PRESETS: dict[str, SensorNoise] = {
    "none": SensorNoise(),
    "paper": SensorNoise(
        position_std_m=0.02, velocity_std_m_s=0.02, attitude_std_deg=5.0, omega_std_deg_s=1.0
    ),
}


@dataclass(frozen=True)
class CabinDrag:
    """Aerodynamic drag of still cabin air, applied to every free body at its centre of mass.

    ``F = -(linear + quadratic |v|) v`` and ``M = -(angular_linear +
    angular_quadratic |omega|) omega``, with ``v`` the centre-of-mass velocity
    relative to the (still) module air and ``omega`` the angular velocity.
    Off unless a :class:`WorldConfig` sets ``cabin_drag``.
    """

    linear_n_s_m: float = 0.0
    quadratic_n_s2_m2: float = 0.0
    angular_linear_nm_s_rad: float = 0.0
    angular_quadratic_nm_s2_rad2: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            _finite(getattr(self, f.name), f"cabin_drag.{f.name}")

    @staticmethod
    def estimate(
        radius_m: float,
        height_m: float,
        drag_coefficient: float = 1.0,
        air_density_kg_m3: float = 1.225,
    ) -> CabinDrag:
        """Quadratic drag of a cylinder envelope moving broadside in still air.

        ``quadratic = rho Cd (2 r h) / 2`` (frontal area ``2 r h``) and, for
        tumbling about a transverse axis, ``angular_quadratic = rho Cd r h^4 / 32``
        (the same drag law integrated along the height). For the Space CoBot
        (r = 0.21 m, h = 0.28 m, Cd = 1) this gives 0.072 N s^2/m^2 and 4.9e-5 N m s^2.
        """
        r = _finite(radius_m, "radius_m", strict=True)
        h = _finite(height_m, "height_m", strict=True)
        k = _finite(air_density_kg_m3, "air_density_kg_m3", strict=True) * _finite(
            drag_coefficient, "drag_coefficient"
        )
        return CabinDrag(
            quadratic_n_s2_m2=0.5 * k * 2.0 * r * h, angular_quadratic_nm_s2_rad2=k * r * h**4 / 32
        )


@dataclass(frozen=True)
class WorldConfig:
    """The world: module box, physics step, control period, seed and options.

    Parameters
    ----------
    module : the module's interior (default x[-4, 4] y[-3, 3] z[-1, 5] m).
    physics_dt_s : MuJoCo time step.
    control_period_s : one :meth:`sim.world.World.step`; a whole multiple of the time step.
    seed : key of the sensor-noise generator (0 .. 2^64 - 1).
    noise : sensor noise, or a preset name: "none" (default) or "paper".
    motor_time_constant_s : first-order motor lag (None: rotors follow commands at once).
    cabin_drag : still-air drag on every free body (None: no drag).
    wall_thickness_m : thickness of the module's wall boxes.
    couple_distance_m, couple_angle_deg, couple_speed_m_s, couple_omega_rad_s :
        the coupling rule's thresholds (:mod:`sim.coupling`): port points at most
        3 cm apart, axes opposed within 6 deg, port points' relative speed at most
        0.15 m/s, relative angular speed at most 0.3 rad/s. A latch of a few
        centimetres' capture range, engaged at a walking-pace approach.
    contact_gap_s : two bodies apart for longer than this end a contact episode
        (one ``contact`` event per episode; a pair in a failed episode does not
        couple until it ends).
    battery : every robot's battery (a vehicle's ``extra`` may override a field,
        see :class:`sim.world.World`).
    obstacle_range_m : a robot senses the crew members whose sphere comes within
        this distance of its centre (:meth:`sim.world.World.obstacles_batch`), m.
    max_obstacles : at most this many of them, the nearest (the wire's bound is
        :data:`cobot.wire.MAX_OBSTACLES`).
    neighbour_range_m : a robot senses the other robots whose envelope sphere comes
        within this distance of its centre (:meth:`sim.world.World.neighbours_batch`), m.
    max_neighbours : at most this many of them, the nearest (the wire's bound is
        :data:`cobot.wire.MAX_NEIGHBOURS`).
    kind : ``"module"`` (the 3-D MuJoCo world, :class:`sim.world.World`) or
        ``"planar"`` (the air-bearing table on pymunk, :class:`sim.planar.PlanarWorld`).
    gravity_m_s2 : planar only: the gravity the table's bearings carry (their load).
    bearing_pad_radius_m : planar only: an air bearing's pad radius; the rotors'
        roll/pitch moment may move the centre of pressure at most this far (tipping).
    """

    module: ModuleBox = field(default_factory=ModuleBox)
    physics_dt_s: float = 0.002
    control_period_s: float = 0.01
    seed: int = 0
    noise: SensorNoise | str = field(default_factory=SensorNoise)
    motor_time_constant_s: float | None = None
    cabin_drag: CabinDrag | None = None
    wall_thickness_m: float = 0.2
    couple_distance_m: float = 0.03
    couple_angle_deg: float = 6.0
    couple_speed_m_s: float = 0.15
    couple_omega_rad_s: float = 0.3
    contact_gap_s: float = 0.1
    battery: BatteryParams = field(default_factory=BatteryParams)
    obstacle_range_m: float = 3.0
    max_obstacles: int = 8
    neighbour_range_m: float = 3.0
    max_neighbours: int = 8
    kind: str = "module"
    gravity_m_s2: float = 9.81
    bearing_pad_radius_m: float = 0.1

    def __post_init__(self) -> None:
        if self.kind not in WORLD_KINDS:
            raise ValueError(f"kind: must be one of {WORLD_KINDS}, got {self.kind!r}")
        _finite(self.gravity_m_s2, "gravity_m_s2", strict=True)
        _finite(self.bearing_pad_radius_m, "bearing_pad_radius_m", strict=True)
        dt = _finite(self.physics_dt_s, "physics_dt_s", strict=True)
        if dt > 0.05:
            raise ValueError(f"physics_dt_s: must be <= 0.05 s, got {dt}")
        cp = _finite(self.control_period_s, "control_period_s", strict=True)
        n = round(cp / dt)
        if n < 1 or abs(cp / dt - n) > 1e-9:
            raise ValueError(
                f"control_period_s: {cp} must be a whole multiple of physics_dt_s {dt}"
            )
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ValueError(f"seed: expected an integer, got {self.seed!r}")
        if not 0 <= self.seed <= MAX_SEED:
            raise ValueError(f"seed: must be in 0..2^64-1, got {self.seed}")
        if self.motor_time_constant_s is not None:
            _finite(self.motor_time_constant_s, "motor_time_constant_s", strict=True)
        _finite(self.wall_thickness_m, "wall_thickness_m", strict=True)
        if isinstance(self.noise, str):
            object.__setattr__(self, "noise", _noise(self.noise, "noise"))
        if not isinstance(self.noise, SensorNoise):
            raise ValueError(f"noise: expected a SensorNoise or a preset name, got {self.noise!r}")
        if self.cabin_drag is not None and not isinstance(self.cabin_drag, CabinDrag):
            raise ValueError(f"cabin_drag: expected a CabinDrag or None, got {self.cabin_drag!r}")
        for name in ("couple_distance_m", "couple_speed_m_s", "couple_omega_rad_s"):
            _finite(getattr(self, name), name, strict=True)
        if not 0 < _finite(self.couple_angle_deg, "couple_angle_deg", strict=True) <= 90:
            raise ValueError(f"couple_angle_deg: must be in (0, 90], got {self.couple_angle_deg}")
        _finite(self.contact_gap_s, "contact_gap_s")
        if not isinstance(self.battery, BatteryParams):
            raise ValueError(f"battery: expected a BatteryParams, got {self.battery!r}")
        _finite(self.obstacle_range_m, "obstacle_range_m")
        n = self.max_obstacles
        if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n <= MAX_OBSTACLES:
            raise ValueError(f"max_obstacles: expected an integer in 0..{MAX_OBSTACLES}, got {n!r}")
        _finite(self.neighbour_range_m, "neighbour_range_m")
        n = self.max_neighbours
        if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n <= MAX_NEIGHBOURS:
            raise ValueError(
                f"max_neighbours: expected an integer in 0..{MAX_NEIGHBOURS}, got {n!r}"
            )

    @property
    def coupling_rule(self) -> CouplingRule:
        """The coupling rule's thresholds."""
        return CouplingRule(
            self.couple_distance_m,
            self.couple_angle_deg,
            self.couple_speed_m_s,
            self.couple_omega_rad_s,
        )

    @property
    def substeps(self) -> int:
        """Physics steps per control period."""
        return round(self.control_period_s / self.physics_dt_s)

    @staticmethod
    def from_dict(table: Mapping[str, Any]) -> WorldConfig:
        """A configuration from a mapping (see the module docstring); errors name the key."""
        if not isinstance(table, Mapping):
            raise ValueError(f"world: expected a table, got {type(table).__name__}")
        allowed = {
            "module_min_m",
            "module_max_m",
            "physics_dt_s",
            "control_period_s",
            "seed",
            "noise",
            "motor_time_constant_s",
            "cabin_drag",
            "wall_thickness_m",
            *_COUPLING_KEYS,
            *_BATTERY_KEYS,
            "obstacle_range_m",
            "max_obstacles",
            "neighbour_range_m",
            "max_neighbours",
            *_PLANAR_KEYS,
        }
        unknown = sorted(set(table) - allowed)
        if unknown:
            raise ValueError(f"world.{unknown[0]}: unknown key (allowed: {sorted(allowed)})")
        kw: dict[str, Any] = {}
        default = ModuleBox()
        lo = _vec3(table.get("module_min_m", default.min_m), "world.module_min_m")
        hi = _vec3(table.get("module_max_m", default.max_m), "world.module_max_m")
        kw["module"] = ModuleBox(lo, hi)
        for key in ("physics_dt_s", "control_period_s", "wall_thickness_m"):
            if key in table:
                kw[key] = _finite(table[key], f"world.{key}", strict=True)
        if "seed" in table:
            s = table["seed"]
            if isinstance(s, bool) or not isinstance(s, int):
                raise ValueError(f"world.seed: expected an integer, got {s!r}")
            kw["seed"] = s
        if "noise" in table:
            kw["noise"] = _noise(table["noise"])
        if table.get("motor_time_constant_s") is not None:
            kw["motor_time_constant_s"] = _finite(
                table["motor_time_constant_s"], "world.motor_time_constant_s", strict=True
            )
        if table.get("cabin_drag") is not None:
            kw["cabin_drag"] = _table_of(CabinDrag, table["cabin_drag"], "world.cabin_drag")
        for key in (*_COUPLING_KEYS, "obstacle_range_m", "neighbour_range_m"):
            if key in table:
                kw[key] = _finite(table[key], f"world.{key}")
        for key in ("max_obstacles", "max_neighbours"):
            if key in table:
                kw[key] = table[key]
        if "kind" in table:
            kw["kind"] = table["kind"]
        for key in ("gravity_m_s2", "bearing_pad_radius_m"):
            if key in table:
                kw[key] = _finite(table[key], f"world.{key}", strict=True)
        battery = {
            field_name: _finite(table[key], f"world.{key}")
            for key, field_name in _BATTERY_KEYS.items()
            if key in table
        }
        if battery:
            try:
                kw["battery"] = BatteryParams(**battery)
            except ValueError as exc:
                raise ValueError(f"world: {exc}") from None
        try:
            return WorldConfig(**kw)
        except ValueError as exc:
            raise ValueError(f"world.{exc}") from None


_PLANAR_KEYS = ("kind", "gravity_m_s2", "bearing_pad_radius_m")
_COUPLING_KEYS = (
    "couple_distance_m",
    "couple_angle_deg",
    "couple_speed_m_s",
    "couple_omega_rad_s",
    "contact_gap_s",
)
#: ``[world]`` keys of the battery -> :class:`BatteryParams` fields.
_BATTERY_KEYS = {
    "battery_capacity_wh": "capacity_wh",
    "avionics_w": "avionics_w",
    "max_charge_w": "max_charge_w",
    "motor_efficiency": "motor_efficiency",
    "charge_efficiency": "charge_efficiency",
    "rotor_rated_power_w": "rotor_rated_power_w",
}


def _vec3(x: Any, where: str) -> tuple[float, float, float]:
    if not isinstance(x, (list, tuple)) or len(x) != 3:
        raise ValueError(f"{where}: expected 3 numbers, got {x!r}")
    a, b, c = (_finite(v, f"{where}[{i}]", lo=-math.inf) for i, v in enumerate(x))
    return (a, b, c)


def _table_of(cls: type, t: Any, where: str) -> Any:
    if not isinstance(t, Mapping):
        raise ValueError(f"{where}: expected a table, got {t!r}")
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(t) - names)
    if unknown:
        raise ValueError(f"{where}.{unknown[0]}: unknown key (allowed: {sorted(names)})")
    return cls(**{k: _finite(v, f"{where}.{k}") for k, v in t.items()})


def _noise(x: Any, where: str = "world.noise") -> SensorNoise:
    if isinstance(x, SensorNoise):
        return x
    if isinstance(x, str):
        if x not in NOISE_PRESETS:
            raise ValueError(f"{where}: unknown preset {x!r} (one of {sorted(NOISE_PRESETS)})")
        return NOISE_PRESETS[x]
    return _table_of(SensorNoise, x, where)
