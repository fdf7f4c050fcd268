"""Batteries and charging through a chain of coupled bodies: pure functions.

The numbers (defaults of :class:`BatteryParams`) and where they come from:

- ``capacity_wh = 60``: a 4S 4 Ah lithium-ion pack (14.8 V nominal, 59 Wh),
  the same order as Astrobee's two 10.8 V 3.4 Ah packs (2 x 36.7 Wh); the paper
  gives no battery figure for the Space CoBot.
- ``avionics_w = 12``: flight computer (an embedded ARM board, 5-7 W), IMU and
  cameras (2-3 W), the screen (2-3 W): an assumption of the same order as a
  small quadrotor's companion computer and sensors.
- Rotor power: thrust grows with ``n^2`` and shaft power with ``n^3``; the
  command is ``u = n^2 / n_max^2``, so the shaft power of a rotor is
  ``P_rated |u|^1.5`` with ``P_rated = C_P rho n_max^3 D^5``, the propeller's
  shaft power at full speed (:attr:`cobot.vehicle.Propeller.rated_power_w`,
  24.4 W for the 4-inch propeller at 300 rev/s). The electric power is that over
  ``motor_efficiency = 0.8`` (motor and ESC together: typical of small brushless
  drives near their best load). Six rotors at full command: 183 W.
- ``max_charge_w = 60``: the pack's charge acceptance, 1 C (60 W for 60 Wh).
  ``charge_efficiency = 1``: the losses of charging are in the links.

Charging through a chain (:func:`share_chain`): a dock delivers at most
``rated_power_w``; power crossing each link keeps ``link_efficiency`` of itself,
so a body ``d`` links from the dock receives ``eta^d`` of what left the dock for
it. Robots draw in order of depth (ties by id), each ``min(need, what arrives)``
where ``need`` is its own consumption (a docked robot is powered by the dock
first) plus what its battery accepts; what is left flows on. Payloads conduct
(count as links) but store nothing.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import NDArray

from cobot.vehicle import PROPELLER_4IN

Array = NDArray[np.float64]

#: Joules in one watt-hour.
J_PER_WH = 3600.0


@dataclass(frozen=True)
class BatteryParams:
    """One robot's battery and power draw (see the module docstring for the numbers).

    Parameters
    ----------
    capacity_wh : usable energy of a full pack (Wh).
    avionics_w : constant electric load of everything but the rotors (W).
    motor_efficiency : rotor shaft power / electric power, in (0, 1].
    max_charge_w : most power the battery accepts while charging (W).
    charge_efficiency : energy stored / energy delivered to the battery, in (0, 1].
    rotor_rated_power_w : shaft power of one rotor at full command ``|u| = 1`` (W).
    """

    capacity_wh: float = 60.0
    avionics_w: float = 12.0
    motor_efficiency: float = 0.8
    max_charge_w: float = 60.0
    charge_efficiency: float = 1.0
    rotor_rated_power_w: float = PROPELLER_4IN.rated_power_w

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"battery.{f.name}: expected a finite number, got {v!r}")
            if v < 0 or (v == 0 and f.name in ("capacity_wh", "motor_efficiency")):
                raise ValueError(f"battery.{f.name}: must be > 0, got {v!r}")
        for name in ("motor_efficiency", "charge_efficiency"):
            v = getattr(self, name)
            if not 0 < v <= 1:
                raise ValueError(f"battery.{name}: must be in (0, 1], got {v!r}")

    @property
    def capacity_j(self) -> float:
        return self.capacity_wh * J_PER_WH


def rotor_power_w(u: Array, rated_power_w: Array | float, motor_efficiency: Array | float) -> Array:
    """Electric power of the rotors of R robots.

    Parameters
    ----------
    u : (R, N) rotor commands (clipped; zero-padded columns draw nothing).
    rated_power_w : shaft power at ``|u| = 1`` (W), scalar, (R,) or (R, N).
    motor_efficiency : shaft / electric power, scalar or (R,).

    Returns
    -------
    (R,) ``sum_i P_rated |u_i|^1.5 / eta`` in W.
    """
    u = np.asarray(u, dtype=float)
    p = np.asarray(rated_power_w, dtype=float)
    shaft = np.abs(u) ** 1.5
    shaft = (shaft * p).sum(axis=1) if p.ndim == 2 else shaft.sum(axis=1) * p
    return shaft / np.asarray(motor_efficiency, dtype=float)


def charge_limit_w(soc: float, params: BatteryParams, dt_s: float) -> float:
    """Most power (W) the battery can take over ``dt_s``: its charge acceptance, but
    no more than what fills it (so a full battery takes nothing)."""
    room_j = max(0.0, 1.0 - soc) * params.capacity_j
    if room_j <= 0.0:
        return 0.0
    return min(params.max_charge_w, room_j / (dt_s * params.charge_efficiency))


@dataclass(frozen=True)
class ChainNode:
    """A body in a dock's charging chain.

    ``depth``: links from the dock (1: coupled to it). ``consumption_w``: what the
    robot uses now (avionics and rotors); ``charge_limit_w``: what its battery
    accepts now (:func:`charge_limit_w`). Payloads are not nodes: they only add
    to the depth of what lies behind them.
    """

    body_id: str
    depth: int
    consumption_w: float
    charge_limit_w: float


@dataclass(frozen=True)
class NodeFlow:
    """What one robot takes from a dock: ``taken_w`` arrives at it; of that,
    ``powering_w`` covers its consumption and ``charging_w`` goes to its battery."""

    body_id: str
    depth: int
    taken_w: float
    powering_w: float
    charging_w: float


@dataclass(frozen=True)
class ChainFlow:
    """A dock's output for one tick: ``supplied_w`` leaves the dock, ``lost_w`` is
    lost in the links (``supplied = sum(taken) + lost``), per robot :class:`NodeFlow`
    in drawing order."""

    supplied_w: float
    lost_w: float
    nodes: tuple[NodeFlow, ...]


def share_chain(
    rated_power_w: float, link_efficiency: float, nodes: Sequence[ChainNode]
) -> ChainFlow:
    """Share a dock's power along its chain (see the module docstring).

    Robots draw in order of (depth, id). A robot ``d`` links away that takes
    ``x`` costs the dock ``x / eta^d``; the dock supplies at most
    ``rated_power_w`` in all.

    Returns
    -------
    The flow; ``lost_w = supplied_w - sum(taken_w)`` (to float rounding).
    """
    if not (rated_power_w >= 0 and 0 < link_efficiency <= 1):
        raise ValueError(
            f"rated_power_w must be >= 0 and link_efficiency in (0, 1], got "
            f"{rated_power_w!r}, {link_efficiency!r}"
        )
    budget = float(rated_power_w)  # what may still leave the dock, W
    out: list[NodeFlow] = []
    for n in sorted(nodes, key=lambda n: (n.depth, n.body_id)):
        if n.depth < 1:
            raise ValueError(f"{n.body_id}: depth must be >= 1, got {n.depth}")
        reach = link_efficiency**n.depth
        need = n.consumption_w + n.charge_limit_w
        taken = min(need, budget * reach) if budget > 0.0 else 0.0
        if taken > 0.0:
            budget = max(0.0, budget - taken / reach)
        powering = min(taken, n.consumption_w)
        out.append(NodeFlow(n.body_id, n.depth, taken, powering, taken - powering))
    supplied = float(rated_power_w) - budget
    # >= 0 in exact arithmetic (each robot costs the dock at least what it takes);
    # the max only guards the last bit of rounding at link_efficiency = 1.
    lost = max(0.0, supplied - sum(f.taken_w for f in out))
    return ChainFlow(supplied, lost, tuple(out))
