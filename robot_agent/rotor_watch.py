"""The agent's rotor-fault watch: feeds :class:`~robot_agent.rotor_fault.RotorFaultDetector`
after the tick's motors are out (off the control path's latency), and says what a
confirmed failure costs the robot (the rank of what still works, the wrench
directions it can no longer push) for its ``Status``.

Only a solo robot is watched: in a stack the leader allocates over every member's
rotors, and a coupling jolt is no evidence about a rotor (the window is reset).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cobot import attainable, so3
from cobot.state import RigidBodyState
from cobot.vehicle import Vehicle
from robot_agent.estimator import EstimatorParams
from robot_agent.rotor_fault import RotorFaultDetector, RotorFaultParams


@dataclass(frozen=True)
class RotorLoss:
    """What failed rotors cost: ``failed`` (0-based indices), when each was declared
    (sim s) and how (``mode``: stuck_zero, stuck, scaled), the rank of the working
    columns and the unit wrench directions ``[F; M]`` (body frame) they cannot push."""

    failed: tuple[int, ...]
    detected_s: tuple[float, ...]
    modes: tuple[str, ...]
    rank: int
    lost_wrench: tuple[tuple[float, ...], ...]

    def faults(self) -> list[str]:
        """Status fault lines, rotors named 1-based as the paper numbers them."""
        return [
            f"rotor {i + 1} failed ({m}) at {t:.2f} s: rank {self.rank}, asks for rescue"
            for i, t, m in zip(self.failed, self.detected_s, self.modes, strict=True)
        ]


class RotorWatch:
    """One robot's detector and what it found.

    Parameters
    ----------
    vehicle : the robot's own vehicle (its 6 x N matrix, mass, inertia).
    control_period_s : the control period, s.
    sensor_noise : the sensors' noise figures (None: noise-free, the detector's floor).
    """

    def __init__(
        self,
        vehicle: Vehicle,
        control_period_s: float,
        sensor_noise: EstimatorParams | None,
    ) -> None:
        params = RotorFaultParams()
        if sensor_noise is not None:
            params = RotorFaultParams(
                velocity_std_m_s=max(sensor_noise.velocity_std_m_s, 1e-3),
                omega_std_rad_s=max(math.radians(sensor_noise.omega_std_deg_s), 1e-3),
            )
        self._a = vehicle.effectiveness()
        self.detector = RotorFaultDetector(
            self._a, vehicle.mass.mass_kg, vehicle.mass.inertia_kg_m2, control_period_s, params
        )
        self.loss: RotorLoss | None = None
        self._applied: dict[int, float] = {}  # the failed rotors' outputs the autopilot has

    def reset(self) -> None:
        """Forget the window (a coupling, an uncoupling, a restart); failures stay."""
        self.detector.reset()

    def feed(
        self,
        t_s: float,
        state: RigidBodyState,
        estimate: RigidBodyState,
        commands: tuple[float, ...],
    ) -> tuple[RotorLoss | None, tuple[tuple[int, ...], dict[int, float]] | None]:
        """One tick after the motors went out: the measured twist, the estimated
        attitude, the commands sent. Returns the new loss when a rotor was just
        declared failed (else None), and what to give the autopilot's
        ``set_rotor_faults`` when that or a stuck rotor's refitted output changed
        by more than 0.02 (else None)."""
        before = self.detector.failed
        self.detector.update(
            t_s,
            state.velocity_m_s,
            state.omega_rad_s,
            so3.quat_to_rot(estimate.quat_wxyz),
            np.asarray(commands, float),
        )
        failed = self.detector.failed
        outputs = self.detector.outputs
        moved = any(abs(c - self._applied.get(i, 0.0)) > 0.02 for i, c in outputs.items())
        apply = (failed, outputs) if failed != before or moved else None
        if apply is not None:
            self._applied = dict(outputs)
        if failed == before:
            return None, apply
        working = [i for i in range(self._a.shape[1]) if i not in failed]
        cols = self._a[:, working]
        lost = attainable.lost_directions(cols)
        found = [self.detector.detection(i) for i in failed]
        self.loss = RotorLoss(
            failed=failed,
            detected_s=tuple(d[0] for d in found if d is not None),
            modes=tuple(d[1].mode for d in found if d is not None),
            rank=attainable.rank(cols),
            lost_wrench=tuple(tuple(float(x) for x in row) for row in lost),
        )
        return self.loss, apply
