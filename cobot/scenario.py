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

    [[robots]]
    id = "cobot1"
    position_m = [0.0, 0.0, 1.0]
    attitude_deg = [0.0, 0.0, 0.0]  # XYZ Euler, optional
    vehicle = "vehicles/heavy.toml"  # optional, relative to the scenario file

    [[robots.goals]]
    position_m = [1.0, 2.0, 4.0]
    attitude_deg = [0.0, 0.0, 90.0]
    after = "previous"         # or at_s = 5.0
    max_speed_m_s = 0.5        # optional
    tolerance_m = 0.05         # optional
    tolerance_deg = 5.0        # optional
    hold_s = 1.0               # settle this long inside tolerance to count as reached

    [[payloads]]
    id = "box1"
    mass_kg = 6.0
    radius_m = 0.15
    position_m = [0.0, 0.0, 0.6]
    attach_to = "cobot1"       # optional: rigidly attached at start (unknown to the controller)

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
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from cobot import so3
from cobot.vehicle import PROPELLER_4IN, MassProperties, Vehicle, space_cobot

ID_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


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


@dataclass(frozen=True)
class GoalSpec:
    position_m: tuple[float, float, float]
    attitude_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    after: str = "previous"  # "previous" or "time"
    at_s: float = 0.0
    max_speed_m_s: float | None = None
    tolerance_m: float = 0.05
    tolerance_deg: float = 5.0
    hold_s: float = 0.5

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

    @property
    def quat_wxyz(self) -> tuple[float, float, float, float]:
        return tuple(map(float, so3.rot_to_quat(so3.euler_xyz_to_rot(self.attitude_deg))))


@dataclass(frozen=True)
class PayloadSpec:
    id: str
    mass_kg: float
    radius_m: float
    position_m: tuple[float, float, float]
    attach_to: str | None = None


@dataclass(frozen=True)
class WorldSpec:
    module: ModuleBox = field(default_factory=ModuleBox)
    noise: str = "none"
    physics_dt_s: float = 0.002
    control_period_s: float = 0.01


@dataclass(frozen=True)
class Scenario:
    name: str
    duration_s: float
    seed: int
    world: WorldSpec
    robots: tuple[RobotSpec, ...]
    payloads: tuple[PayloadSpec, ...] = ()
    source: str | None = None

    def robot(self, robot_id: str) -> RobotSpec:
        for r in self.robots:
            if r.id == robot_id:
                return r
        raise KeyError(robot_id)


NOISE_PRESETS = ("none", "paper")


def _goal(t: Any, where: str, module: ModuleBox, margin: float) -> GoalSpec:
    if not isinstance(t, Mapping):
        raise ScenarioError(f"{where}: expected a table")
    _check_keys(
        t,
        {
            "position_m",
            "attitude_deg",
            "after",
            "at_s",
            "max_speed_m_s",
            "tolerance_m",
            "tolerance_deg",
            "hold_s",
        },
        f"{where}.",
    )
    pos = _vec(_get(t, "position_m", f"{where}."), 3, f"{where}.position_m")
    if not module.contains(pos, margin):
        raise ScenarioError(
            f"{where}.position_m: {pos} is outside the module (with the robot's "
            f"{margin:.2f} m envelope) {module.min_m}..{module.max_m}"
        )
    if "at_s" in t and "after" in t and t["after"] != "time":
        raise ScenarioError(f'{where}.at_s: give either at_s or after = "previous", not both')
    after = "time" if "at_s" in t else str(t.get("after", "previous"))
    if after not in ("previous", "time"):
        raise ScenarioError(f'{where}.after: must be "previous" (or give at_s), got {after!r}')
    ms = t.get("max_speed_m_s")
    return GoalSpec(
        position_m=pos,
        attitude_deg=_vec(t.get("attitude_deg", [0, 0, 0]), 3, f"{where}.attitude_deg"),
        after=after,
        at_s=_num(t.get("at_s", 0.0), f"{where}.at_s", 0.0),
        max_speed_m_s=None
        if ms is None
        else _num(ms, f"{where}.max_speed_m_s", 0.0, strict_lo=True),
        tolerance_m=_num(t.get("tolerance_m", 0.05), f"{where}.tolerance_m", 0.0, strict_lo=True),
        tolerance_deg=_num(
            t.get("tolerance_deg", 5.0), f"{where}.tolerance_deg", 0.0, strict_lo=True
        ),
        hold_s=_num(t.get("hold_s", 0.5), f"{where}.hold_s", 0.0),
    )


def scenario_from_table(
    t: Mapping[str, Any], base_dir: Path | None = None, source: str | None = None
) -> Scenario:
    """A :class:`Scenario` from a parsed TOML table."""
    _check_keys(
        t,
        {"name", "duration_s", "seed", "world", "robots", "payloads", "docks", "tasks", "fleet"},
        "",
    )
    w = t.get("world", {})
    if not isinstance(w, Mapping):
        raise ScenarioError("world: expected a table")
    _check_keys(
        w, {"module_min_m", "module_max_m", "noise", "physics_dt_s", "control_period_s"}, "world."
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
    world = WorldSpec(module, noise, dt, cp)

    raw_robots = t.get("robots", [])
    if not isinstance(raw_robots, list):
        raise ScenarioError("robots: expected an array of tables")
    robots: list[RobotSpec] = []
    seen: set[str] = set()
    for i, r in enumerate(raw_robots):
        where = f"robots[{i}]"
        if not isinstance(r, Mapping):
            raise ScenarioError(f"{where}: expected a table")
        _check_keys(r, {"id", "position_m", "attitude_deg", "vehicle", "goals"}, f"{where}.")
        rid = _ident(_get(r, "id", f"{where}."), f"{where}.id")
        if rid in seen:
            raise ScenarioError(f"{where}.id: duplicate id {rid!r}")
        seen.add(rid)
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
        margin = 0.5 * math.hypot(2 * vehicle.radius_m, vehicle.height_m)
        pos = _vec(_get(r, "position_m", f"{where}."), 3, f"{where}.position_m")
        if not module.contains(pos, margin):
            raise ScenarioError(
                f"{where}.position_m: robot {rid!r} at {pos} is outside the module "
                f"(with its {margin:.2f} m envelope) {module.min_m}..{module.max_m}"
            )
        goals_raw = r.get("goals", [])
        if not isinstance(goals_raw, list):
            raise ScenarioError(f"{where}.goals: expected an array of tables")
        goals = tuple(
            _goal(g, f"{where}.goals[{j}]", module, margin) for j, g in enumerate(goals_raw)
        )
        robots.append(
            RobotSpec(
                rid,
                pos,
                _vec(r.get("attitude_deg", [0, 0, 0]), 3, f"{where}.attitude_deg"),
                vehicle,
                vpath,
                goals,
            )
        )

    payloads: list[PayloadSpec] = []
    for i, p in enumerate(t.get("payloads", [])):
        where = f"payloads[{i}]"
        if not isinstance(p, Mapping):
            raise ScenarioError(f"{where}: expected a table")
        _check_keys(p, {"id", "mass_kg", "radius_m", "position_m", "attach_to"}, f"{where}.")
        pid = _ident(_get(p, "id", f"{where}."), f"{where}.id")
        if pid in seen:
            raise ScenarioError(f"{where}.id: duplicate id {pid!r}")
        seen.add(pid)
        attach = p.get("attach_to")
        if attach is not None and attach not in {r.id for r in robots}:
            raise ScenarioError(f"{where}.attach_to: unknown robot {attach!r}")
        radius = _num(_get(p, "radius_m", f"{where}."), f"{where}.radius_m", 0.0, strict_lo=True)
        pos = _vec(_get(p, "position_m", f"{where}."), 3, f"{where}.position_m")
        if not module.contains(pos, radius):
            raise ScenarioError(f"{where}.position_m: payload {pid!r} is outside the module")
        payloads.append(
            PayloadSpec(
                pid,
                _num(_get(p, "mass_kg", f"{where}."), f"{where}.mass_kg", 0.0, strict_lo=True),
                radius,
                pos,
                attach,
            )
        )

    return Scenario(
        name=str(t.get("name", "scenario")),
        duration_s=_num(t.get("duration_s", 60.0), "duration_s", 0.0, strict_lo=True),
        seed=int(_num(t.get("seed", 0), "seed", 0)),
        world=world,
        robots=tuple(robots),
        payloads=tuple(payloads),
        source=source,
    )


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file."""
    p = Path(path)
    return scenario_from_table(read_toml(p, "scenario file"), p.parent, str(p))
