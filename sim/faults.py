"""Rotor faults the simulator injects (pure): what a broken rotor really does.

A fault acts from ``time_s`` of simulated time on one rotor of one robot and
replaces that rotor's command (after the world's clip to ``|u| <= 1``):

- ``stuck_zero``: the rotor stops, ``u = 0``;
- ``stuck``: it keeps turning at a fixed command ``u = value`` whatever it is told;
- ``scaled``: it gives a fraction of its thrust, ``u = value * u_commanded``
  (``0 <= value < 1``: a chipped blade, a weak motor).

The robot's agent is told nothing: it finds out from its own data
(:mod:`robot_agent.rotor_fault`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cobot.scenario import FAULT_MODES  # one list: the scenario checks it too

Array = NDArray[np.float64]


@dataclass(frozen=True)
class RotorFault:
    """One rotor's fault from ``time_s`` on (see the module docstring)."""

    time_s: float
    robot_id: str
    rotor: int
    mode: str = "stuck_zero"
    value: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.time_s) and self.time_s >= 0):
            raise ValueError(f"fault time_s must be finite and >= 0, got {self.time_s!r}")
        if isinstance(self.rotor, bool) or not isinstance(self.rotor, int) or self.rotor < 0:
            raise ValueError(f"fault rotor must be an index >= 0, got {self.rotor!r}")
        if self.mode not in FAULT_MODES:
            raise ValueError(
                f"fault mode must be one of {', '.join(FAULT_MODES)}, got {self.mode!r}"
            )
        v = self.value
        if not math.isfinite(v):
            raise ValueError(f"fault value must be finite, got {v!r}")
        if self.mode == "stuck" and abs(v) > 1.0:
            raise ValueError(f"a stuck rotor's command must be within [-1, 1], got {v!r}")
        if self.mode == "scaled" and not 0.0 <= v < 1.0:
            raise ValueError(f"a scaled rotor's factor must be within [0, 1), got {v!r}")

    def output(self, commanded: Array) -> Array:
        """What the rotor does for the commands ``commanded`` (any shape)."""
        if self.mode == "stuck_zero":
            return np.zeros_like(commanded)
        if self.mode == "stuck":
            return np.full_like(commanded, self.value)
        return commanded * self.value


def apply_faults(u: Array, rows: dict[str, int], faults: Sequence[RotorFault], t_s: float) -> Array:
    """The commands ``u`` (B, N) with every fault active at ``t_s`` applied.

    ``rows`` maps a robot id to its row of ``u``; faults of robots not in it
    (removed) are ignored. Returns ``u`` itself when no fault is active yet.
    """
    active = [f for f in faults if f.time_s <= t_s + 1e-12 and f.robot_id in rows]
    if not active:
        return u
    out = u.copy()
    for f in active:
        k = rows[f.robot_id]
        out[k, f.rotor] = f.output(out[k, f.rotor])
    return out
