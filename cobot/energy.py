"""The robots' route-energy model as every process counts it (pure): the battery
and power draw (:class:`EnergyModel`), what a vehicle can do (:class:`Capability`),
and the time and energy of a route of straight rest-to-rest legs
(:func:`estimate_route`).

The agents' bids (``robot_agent.bidding``) decide with it whether a battery covers
a task and the trip to a dock; the fleet (``fleet.charging``) with it when a robot
must go to charge and which dock it can still reach. It lives here so that both
use one copy (the fleet never imports ``robot_agent``).

- **Time.** Each leg is a rest-to-rest move along the straight line, flown as the
  autopilot's reference flies it: bang-coast-bang under
  ``a = margin F_max / (m + load)`` and the speed cap (:func:`cobot.motion.move_time_s`),
  plus ``settle_s`` per waypoint and the leg's hold.
- **Energy** (the simulator's battery model): avionics ``P_avionics`` all the time,
  plus rotor power while accelerating or braking,
  ``P = sum_i P_rated |u_i|^1.5 / eta`` with ``u = A^+ [F; 0]`` for the force
  ``F = (m + load) a`` along the worst of the body axes (conservative); coasting
  and holding need no thrust in free fall without drag.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cobot import wire
from cobot.attainable import analyse
from cobot.motion import REFERENCE_MAX_SPEED_M_S, REFERENCE_TRAJECTORY_MARGIN, move_time_s
from cobot.vehicle import PROPELLER_4IN, Vehicle

Array = NDArray[np.float64]

#: Leg speed cap meaning "the robot's own" (a route's ``leg_max_speed_m_s``).
NO_CAP = 0.0


class RouteTiming(Protocol):
    """How a route is timed: the reference's force share, its cruise speed (m/s) and
    the settle time per waypoint (s). ``robot_agent.bidding.BidParams`` is one."""

    @property
    def trajectory_margin(self) -> float: ...
    @property
    def max_speed_m_s(self) -> float: ...
    @property
    def settle_s(self) -> float: ...


@dataclass(frozen=True)
class Timing:
    """The default :class:`RouteTiming`: the autopilot's reference and its 0.5 s settle."""

    trajectory_margin: float = REFERENCE_TRAJECTORY_MARGIN
    max_speed_m_s: float = REFERENCE_MAX_SPEED_M_S
    settle_s: float = 0.5


@dataclass(frozen=True)
class EnergyModel:
    """The battery and power draw a bid assumes (defaults: the simulator's).

    Parameters
    ----------
    capacity_wh : usable battery energy (a 4S 4 Ah Li-ion pack, 14.8 V: ~60 Wh), Wh.
    avionics_w : flight computer, sensors and screen, always on, W.
    rotor_rated_power_w : one rotor's electric-side shaft power at full command
        (4-inch propeller: ``C_P rho n^3 D^5`` = 24.4 W), W.
    motor_efficiency : motor and ESC efficiency (electric = mechanical / eta).
    """

    capacity_wh: float = 60.0
    avionics_w: float = 12.0
    rotor_rated_power_w: float = PROPELLER_4IN.rated_power_w
    motor_efficiency: float = 0.8

    def __post_init__(self) -> None:
        for name in ("capacity_wh", "avionics_w", "rotor_rated_power_w", "motor_efficiency"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0) or (name != "avionics_w" and v == 0):
                raise ValueError(f"EnergyModel.{name}: {v!r} must be a positive number")
        if self.motor_efficiency > 1:
            raise ValueError(f"EnergyModel.motor_efficiency: {self.motor_efficiency} > 1")

    @property
    def capacity_j(self) -> float:
        return self.capacity_wh * 3600.0

    @staticmethod
    def from_vehicle(vehicle: Vehicle) -> EnergyModel:
        """The defaults, overridden by the vehicle's ``extra`` keys ``battery_capacity_wh``,
        ``avionics_w``, ``rotor_rated_power_w``, ``motor_efficiency`` when present."""
        e = vehicle.extra
        base = EnergyModel()
        return EnergyModel(
            capacity_wh=float(e.get("battery_capacity_wh", base.capacity_wh)),
            avionics_w=float(e.get("avionics_w", base.avionics_w)),
            rotor_rated_power_w=float(e.get("rotor_rated_power_w", base.rotor_rated_power_w)),
            motor_efficiency=float(e.get("motor_efficiency", base.motor_efficiency)),
        )


@dataclass(frozen=True)
class Capability:
    """What one vehicle (or one robot's part of a stack) can do, computed once from
    its model.

    ``mass_kg``: the mass moved (a stack's total), kg; ``force_max_n``: force
    available in every direction at zero torque (N); ``power_coeff_w``: rotor
    electric power for 1 N along the worst body axis is ``power_coeff_w * 1**1.5``;
    for ``F`` newtons ``power_coeff_w * F**1.5`` (W), of the rotors one battery
    drives (a stack: that robot's own, :meth:`from_effectiveness`).
    """

    mass_kg: float
    force_max_n: float
    power_coeff_w: float

    @staticmethod
    def of(vehicle: Vehicle, energy: EnergyModel | None = None) -> Capability:
        """From the vehicle's actuation matrix (raises ValueError if not holonomic)."""
        energy = energy or EnergyModel.from_vehicle(vehicle)
        try:
            return Capability.from_effectiveness(
                vehicle.effectiveness(), float(vehicle.mass.mass_kg), energy
            )
        except ValueError as exc:
            raise ValueError(f"vehicle {vehicle.name!r}: {exc}") from None

    @staticmethod
    def from_effectiveness(
        effectiveness: ArrayLike,
        mass_kg: float,
        energy: EnergyModel,
        own_columns: ArrayLike | None = None,
    ) -> Capability:
        """From any rank-6 actuation matrix: a robot's, or a stack's about its centre of mass.

        Parameters
        ----------
        effectiveness : (6, N) actuation matrix ``A`` (N per unit command).
        mass_kg : the mass it moves (a stack: every robot and declared payload), kg.
        energy : the battery whose rotors are counted (their rated power, efficiency).
        own_columns : indices of the rotors that battery drives (default: all N). A
            stack's commands are ``u = A^+ w`` over every live rotor (the allocator's
            least-effort solution inside the attainable set, which a bid's
            ``0.5 F_max`` always is), each robot driving its own columns
            (:func:`robot_agent.stack.split_commands`): a robot's battery pays only
            ``sum_{i in own} P_rated |u_i|^1.5 / eta``.

        Raises
        ------
        ValueError if ``A`` is not 6 x N of rank 6, the mass is not positive, or a
        column index is out of range.
        """
        a = np.asarray(effectiveness, dtype=float)
        if a.ndim != 2 or a.shape[0] != 6:
            raise ValueError(f"effectiveness must be 6 x N, got shape {a.shape}")
        if not (math.isfinite(mass_kg) and mass_kg > 0):
            raise ValueError(f"mass_kg: {mass_kg!r} must be a positive number")
        att = analyse(a)
        if not att.holonomic:
            raise ValueError(att.message)
        n = a.shape[1]
        cols = np.arange(n) if own_columns is None else np.asarray(own_columns, dtype=int)
        if cols.ndim != 1 or np.any(cols < 0) or np.any(cols >= n):
            raise ValueError(f"own_columns: {own_columns!r} are not column indices of 0..{n - 1}")
        return Capability(
            mass_kg=float(mass_kg),
            force_max_n=float(att.F_max),
            power_coeff_w=_power_coeff_w(np.linalg.pinv(a)[cols], energy),
        )

    def acceleration_m_s2(self, load_kg: float = 0.0, margin: float = 0.5) -> float:
        """The reference's acceleration carrying ``load_kg``: ``margin F_max / (m + load)``."""
        return margin * self.force_max_n / (self.mass_kg + load_kg)

    def rotor_power_w(self, force_n: float) -> float:
        """Rotor electric power to push ``force_n`` (worst axis), W."""
        return self.power_coeff_w * abs(force_n) ** 1.5


def _power_coeff_w(pinv_rows: Array, energy: EnergyModel) -> float:
    """Rotor power (W) for 1 N along the worst body axis (zero torque), of the rotors
    whose rows of ``A^+`` are given ((k, 6): ``u = A^+ [F; 0]``, least effort)."""
    axes = np.vstack([np.eye(3), -np.eye(3)])
    worst = float(np.max(np.sum(np.abs(pinv_rows[:, :3] @ axes.T) ** 1.5, axis=0)))
    return worst * energy.rotor_rated_power_w / energy.motor_efficiency


@dataclass(frozen=True)
class Leg:
    """One leg of a route: to ``end_m``, capped at ``max_speed_m_s`` (None: the
    robot's own), carrying ``load_kg``, then ``hold_s`` at its end."""

    end_m: tuple[float, float, float]
    max_speed_m_s: float | None = None
    load_kg: float = 0.0
    hold_s: float = 0.0


@dataclass(frozen=True)
class RouteEstimate:
    """Time (s) and energy (J) of a route, where it ends, and each leg's time."""

    time_s: float
    energy_j: float
    end_m: tuple[float, float, float]
    leg_times_s: tuple[float, ...] = ()


def estimate_route(
    cap: Capability,
    energy: EnergyModel,
    start_m: ArrayLike,
    legs: Sequence[Leg],
    dwell_s: float = 0.0,
    params: RouteTiming | None = None,
    speed_cap_m_s: float | None = None,
) -> RouteEstimate:
    """Time and energy to fly ``legs`` from ``start_m`` at rest, then stay ``dwell_s``.

    Parameters
    ----------
    cap, energy : the vehicle's capability and energy model.
    start_m : (3,) where the route starts, m.
    legs : the route.
    dwell_s : time spent at the end (telepresence, hold), s.
    params : how the legs are timed (default :class:`Timing`).
    speed_cap_m_s : the task's own speed cap on every leg, m/s.
    """
    p = params or Timing()
    pos = np.asarray(start_m, dtype=float).reshape(3)
    t_total = 0.0
    e_total = 0.0
    times = []
    for leg in legs:
        end = np.asarray(leg.end_m, dtype=float)
        a = cap.acceleration_m_s2(leg.load_kg, p.trajectory_margin)
        v = p.max_speed_m_s
        for c in (leg.max_speed_m_s, speed_cap_m_s):
            if c is not None:
                v = min(v, c)
        move, thrust = move_time_s(float(np.linalg.norm(end - pos)), a, v)
        t = move + p.settle_s + leg.hold_s
        force = (cap.mass_kg + leg.load_kg) * a
        e_total += energy.avionics_w * t + cap.rotor_power_w(force) * thrust
        t_total += t
        times.append(t)
        pos = end
    t_total += dwell_s
    e_total += energy.avionics_w * dwell_s
    return RouteEstimate(t_total, e_total, tuple(map(float, pos)), tuple(times))  # type: ignore[arg-type]


def legs_of(task: wire.TaskSpec) -> list[Leg]:
    """The legs of a :class:`cobot.wire.TaskSpec`'s route (empty without one)."""
    route = task.route_m or ()
    n = len(route)
    speed = task.leg_max_speed_m_s or (NO_CAP,) * n
    load = task.leg_load_kg or (0.0,) * n
    hold = task.leg_hold_s or (0.0,) * n
    return [
        Leg(
            tuple(route[i]),  # type: ignore[arg-type]
            None if speed[i] <= NO_CAP else speed[i],
            load[i],
            hold[i],
        )
        for i in range(n)
    ]
