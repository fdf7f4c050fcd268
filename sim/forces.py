"""Forces the world applies: rotor thrust and reaction torque, motor lag, cabin drag.

Pure numpy, vectorised over bodies. The per-rotor model is the paper's
(Sec. III): rotor ``i`` pushes with ``K1 u_i`` along its axis ``u_i`` at its
position ``r_i`` and twists the body with the reaction torque ``-w_i K2 u_i u_i``.
Summed about the centre of mass these are exactly the columns of
:meth:`cobot.vehicle.Vehicle.effectiveness`, so the world applies ``A u``
per robot as one wrench instead of N point forces; :func:`rotor_forces`
gives the per-rotor view, and the tests check that the two agree.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from cobot.vehicle import Vehicle
from sim.config import CabinDrag

Array = NDArray[np.float64]


def pad_effectiveness(vehicles: Sequence[Vehicle | None]) -> Array:
    """Stack actuation matrices about each centre of mass, zero-padded to the most rotors.

    ``None`` (a payload) gives a zero block.

    Returns
    -------
    (B, 6, N_max) array; column ``j`` of body ``k`` is zero for ``j >= N_k``.
    """
    n_max = max((0 if v is None else v.n_rotors for v in vehicles), default=0)
    out = np.zeros((len(vehicles), 6, n_max))
    for k, v in enumerate(vehicles):
        if v is not None and v.n_rotors:
            out[k, :, : v.n_rotors] = v.effectiveness()
    return out


def body_wrenches(effectiveness: Array, u: Array) -> Array:
    """Body-frame wrenches ``A_k u_k`` of R robots.

    Parameters
    ----------
    effectiveness : (R, 6, N) actuation matrices (N, N m per unit command).
    u : (R, N) rotor commands, already clipped.

    Returns
    -------
    (R, 6) array ``[F; M]`` in each body frame (N, N m).
    """
    return np.matmul(effectiveness, u[:, :, None])[:, :, 0]  # einsum's dispatch costs more


def clip_commands(u: Array) -> Array:
    """Rotor commands bounded to ``|u| <= 1`` (the world enforces it, not the caller)."""
    return np.minimum(np.maximum(u, -1.0), 1.0)  # np.clip's dispatch costs more


def lag_gain(dt_s: float, time_constant_s: float | None) -> float:
    """Per-step gain of a first-order lag, exact for a command held over the step.

    ``u_rotor += gain (u_command - u_rotor)`` with ``gain = 1 - exp(-dt / tau)``;
    1 (no lag) when ``time_constant_s`` is None.
    """
    if time_constant_s is None:
        return 1.0
    return 1.0 - math.exp(-dt_s / time_constant_s)


def drag_wrenches(cvel: Array, drag: CabinDrag) -> Array:
    """World-frame drag wrenches on bodies moving through still air.

    Parameters
    ----------
    cvel : (B, 6) MuJoCo centre-of-mass velocities ``[omega; v]`` in world axes.
    drag : the drag law's coefficients.

    Returns
    -------
    (B, 6) array ``[F; M]`` in world axes at each centre of mass.
    """
    w = cvel[:, :3]
    v = cvel[:, 3:]
    speed = np.linalg.norm(v, axis=1, keepdims=True)
    rate = np.linalg.norm(w, axis=1, keepdims=True)
    f = -(drag.linear_n_s_m + drag.quadratic_n_s2_m2 * speed) * v
    m = -(drag.angular_linear_nm_s_rad + drag.angular_quadratic_nm_s2_rad2 * rate) * w
    return np.concatenate([f, m], axis=1)


def rotor_forces(vehicle: Vehicle, u: Array) -> tuple[Array, Array, Array]:
    """Each rotor's force, its point of application and its reaction torque (body frame).

    Parameters
    ----------
    vehicle : the robot.
    u : (N,) rotor commands (clipped).

    Returns
    -------
    points (N, 3) rotor positions (m, body frame), forces (N, 3) thrust ``K1 u_i u_i``
    (N), reaction torques (N, 3) ``-w_i K2 u_i u_i`` (N m).
    """
    if vehicle.n_rotors == 0:
        z = np.zeros((0, 3))
        return z, z, z
    points = np.array([r.position_m for r in vehicle.rotors])
    axes = np.array([r.axis for r in vehicle.rotors])
    k1 = np.array([r.k1_n for r in vehicle.rotors])
    k2w = np.array([r.k2_nm * r.spin for r in vehicle.rotors])
    u = np.asarray(u, dtype=float)
    return points, (k1 * u)[:, None] * axes, -(k2w * u)[:, None] * axes
