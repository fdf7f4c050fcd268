"""Position and attitude controllers of the Space CoBot (pure functions).

The vehicle's dynamics without gravity (paper Sec. V)::

    x' = v,   m v' = R F,   R' = R S(omega),   J omega' = M - omega x J omega

Position: feedback linearisation of the translational part, ``F = m R^T p``,
turns it into ``x'' = p``, and a PD with the desired acceleration as
feed-forward, ``p = a_d - k_x e_x - k_v e_v`` (errors ``e_x = x - x_d``,
``e_v = v - v_d`` in the world frame), makes every axis the same second-order
system ``e'' + k_v e' + k_x e = 0``. With ``k_x = omega_n^2`` and
``k_v = 2 zeta omega_n`` each axis has natural frequency ``omega_n`` and
damping ratio ``zeta``, whatever the mass: "convergence rates are equal across
all axes" (paper Sec. VI).

Attitude: Lee 2012's exponentially convergent SO(3) controller as the paper
writes it (eq. "mctrl")::

    e_R     = vee(R_d^T R - R^T R_d) / (2 sqrt(1 + tr(R_d^T R)))
    e_omega = omega - R^T R_d omega_d
    M       = -K_R e_R - K_omega e_omega + w' x J w' + J R^T R_d omega_d'
              with w' = R^T R_d omega_d (the desired rate in the body frame)

(the paper prints the gyroscopic term as ``S^-1(w') J w'``; ``S^-1`` of a
vector is read as ``S(w')``, the cross product, which is the term that cancels
``omega x J omega`` at zero error). ``form="lee2012"`` uses Lee's original
feed-forward ``omega x J omega - J (S(omega) w' - R^T R_d omega_d')`` instead,
which cancels the gyroscopic coupling exactly along any trajectory; both are
identical when holding an attitude (``omega_d = 0``), as in the paper's tests.

``e_R`` is ``sin(theta / 2) n`` for an attitude error of ``theta`` about the
unit axis ``n``: about ``theta / 2`` for small angles. Linearised, with the
exact feed-forward, ``J theta'' = -K_R theta / 2 - K_omega theta'``. Matrix
gains proportional to the inertia, ``K_R = 2 omega_n^2 J`` and
``K_omega = 2 zeta omega_n J``, make that ``theta'' + 2 zeta omega_n theta' +
omega_n^2 theta = 0`` on every axis even though ``J_zz != J_xx`` (and for a
non-diagonal ``J``, e.g. a stack or a payload): the closed loop is
``J^-1``-scaled Lee, so Lee's stability proof carries over unchanged. The
paper's scalar gains (the same number on every axis) are available with
``scalar=True``; the rates then differ by ``J_ii / mean(J_ii)``.

The 180-degree guard: as ``theta -> 180`` deg both the numerator and
``sqrt(1 + tr)`` of ``e_R`` go to zero (0/0) although ``e_R`` itself tends to
a unit vector along the rotation axis. When ``1 + tr(R_d^T R) <
SINGULARITY_GUARD`` (theta above about 178.2 deg) ``e_R`` is computed as the
vector part of the unit quaternion of ``R_d^T R`` (scalar part >= 0), which
is the same quantity ``sin(theta/2) n`` without the cancellation, continuous
up to 180 deg. At exactly 180 deg the axis sign is ambiguous; the quaternion
conversion (Shepperd's method) picks the one whose largest component is
positive, so the torque is full size and deterministic and the vehicle turns
one way rather than stalling at the cusp of the error function.

Robust variant (beyond the paper, its future work (3)): integral action on
``e_x`` (world frame) and ``e_R`` (body frame) with back-calculation
anti-windup driven by the allocator's report of the wrench it could not
deliver. See :class:`RobustParams` for why integral action rather than online
mass and inertia estimation.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cobot.so3 import rot_to_quat, vee
from cobot.state import Reference, RigidBodyState
from cobot.vehicle import MassProperties

Array = NDArray[np.float64]
Form = Literal["paper", "lee2012"]

#: Below this value of ``1 + tr(R_d^T R)`` (attitude error above ~178.2 deg)
#: ``e_R`` comes from the quaternion instead of the paper's quotient.
SINGULARITY_GUARD = 1e-3


# ---------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------


def _positive(name: str, value: float) -> float:
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return v


def _spd(name: str, m: ArrayLike) -> Array:
    a = np.array(m, dtype=float)
    if a.shape != (3, 3) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be a finite 3x3 matrix, got shape {a.shape}")
    if not np.allclose(a, a.T, rtol=1e-9, atol=1e-12 * max(1.0, float(np.abs(a).max()))):
        raise ValueError(f"{name} must be symmetric")
    ev = np.linalg.eigvalsh(a)
    if ev.min() <= 0:
        raise ValueError(f"{name} must be positive definite (eigenvalues {ev.tolist()})")
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class PositionGains:
    """Feedback-linearised PD gains of the translational loop.

    ``p = a_d - kx e_x - kv e_v`` (m/s^2), ``F = m R^T p`` (N).
    """

    mass_kg: float
    kx_1_s2: float  # acceleration per metre of position error
    kv_1_s: float  # acceleration per m/s of velocity error

    def __post_init__(self) -> None:
        for name in ("mass_kg", "kx_1_s2", "kv_1_s"):
            object.__setattr__(self, name, _positive(f"PositionGains.{name}", getattr(self, name)))

    @classmethod
    def from_natural_frequency(
        cls, omega_n_rad_s: float, damping_ratio: float, mass_kg: float
    ) -> PositionGains:
        """``kx = omega_n^2``, ``kv = 2 zeta omega_n``: every axis is
        ``s^2 + 2 zeta omega_n s + omega_n^2``."""
        w = _positive("omega_n_rad_s", omega_n_rad_s)
        z = _positive("damping_ratio", damping_ratio)
        return cls(mass_kg, w * w, 2.0 * z * w)


@dataclass(frozen=True, eq=False)
class AttitudeGains:
    """Gains of the SO(3) controller (body frame) and the inertia it uses.

    ``M = -k_R_nm e_R - k_omega_nm_s e_omega + feed-forward``; ``e_R`` is
    dimensionless (``sin(theta/2) n``), ``e_omega`` in rad/s.
    """

    inertia_kg_m2: Array  # (3, 3) about the centre of mass, body frame
    k_R_nm: Array  # (3, 3) torque per unit e_R
    k_omega_nm_s: Array  # (3, 3) torque per rad/s of e_omega

    def __post_init__(self) -> None:
        for name in ("inertia_kg_m2", "k_R_nm", "k_omega_nm_s"):
            object.__setattr__(self, name, _spd(f"AttitudeGains.{name}", getattr(self, name)))

    @classmethod
    def from_natural_frequency(
        cls,
        omega_n_rad_s: float,
        damping_ratio: float,
        inertia_kg_m2: ArrayLike,
        *,
        scalar: bool = False,
    ) -> AttitudeGains:
        """``K_R = 2 omega_n^2 J``, ``K_omega = 2 zeta omega_n J`` (the factor 2
        because ``e_R ~ theta / 2``).

        With ``scalar=True`` the paper's scalar gains: ``J`` replaced by
        ``mean(diag J) I``, the same number on every axis; the axis ``i`` then
        has natural frequency ``omega_n sqrt(mean / J_ii)``.
        """
        w = _positive("omega_n_rad_s", omega_n_rad_s)
        z = _positive("damping_ratio", damping_ratio)
        j = _spd("inertia_kg_m2", inertia_kg_m2)
        shape = np.trace(j) / 3.0 * np.eye(3) if scalar else j
        return cls(j, 2.0 * w * w * shape, 2.0 * z * w * shape)


@dataclass(frozen=True)
class ControllerParams:
    """Both loops of the paper's controller."""

    position: PositionGains
    attitude: AttitudeGains

    @classmethod
    def from_mass_properties(
        cls,
        mass: MassProperties,
        position_omega_n_rad_s: float,
        position_damping_ratio: float,
        attitude_omega_n_rad_s: float,
        attitude_damping_ratio: float,
        *,
        scalar_attitude_gains: bool = False,
    ) -> ControllerParams:
        """Gains from the natural frequencies and damping ratios of the two loops
        and the body's mass and inertia (a vehicle's, or a stack's from
        :func:`cobot.vehicle.combine`)."""
        return cls(
            PositionGains.from_natural_frequency(
                position_omega_n_rad_s, position_damping_ratio, mass.mass_kg
            ),
            AttitudeGains.from_natural_frequency(
                attitude_omega_n_rad_s,
                attitude_damping_ratio,
                mass.inertia,
                scalar=scalar_attitude_gains,
            ),
        )


# ---------------------------------------------------------------------------
# Errors
# ---------------------------------------------------------------------------


def position_error(state: RigidBodyState, ref: Reference) -> tuple[Array, Array]:
    """``e_x = x - x_d`` (m) and ``e_v = v - v_d`` (m/s), world frame, (3,) each."""
    return state.position_m - ref.position_m, state.velocity_m_s - ref.velocity_m_s


def attitude_error(rotation: ArrayLike, rotation_d: ArrayLike) -> Array:
    """Lee 2012's ``e_R = vee(R_d^T R - R^T R_d) / (2 sqrt(1 + tr(R_d^T R)))``.

    Parameters
    ----------
    rotation, rotation_d : (3, 3) body-to-world rotations, actual and desired.

    Returns
    -------
    (3,) body frame, ``sin(theta/2) n``: norm in [0, 1]. Within ~1.8 deg of
    the 180-degree singularity the quaternion form of the same quantity is
    used (see the module docstring).
    """
    re = np.asarray(rotation_d, dtype=float).T @ np.asarray(rotation, dtype=float)
    c = 1.0 + float(np.trace(re))
    if c > SINGULARITY_GUARD:
        return vee(re - re.T) / (2.0 * math.sqrt(c))
    return rot_to_quat(re)[1:]


def angular_velocity_error(
    rotation: ArrayLike, rotation_d: ArrayLike, omega_rad_s: ArrayLike, omega_d_rad_s: ArrayLike
) -> Array:
    """``e_omega = omega - R^T R_d omega_d`` (rad/s, body frame, (3,))."""
    transport = np.asarray(rotation, dtype=float).T @ np.asarray(rotation_d, dtype=float)
    return np.asarray(omega_rad_s, dtype=float) - transport @ np.asarray(omega_d_rad_s, float)


# ---------------------------------------------------------------------------
# The paper's controller
# ---------------------------------------------------------------------------


def _acceleration_command(state: RigidBodyState, ref: Reference, g: PositionGains) -> Array:
    e_x, e_v = position_error(state, ref)
    return ref.acceleration_m_s2 - g.kx_1_s2 * e_x - g.kv_1_s * e_v


def _cross(a: Array, b: Array) -> Array:
    # np.cross costs ~8 us on 3-vectors (axis handling); this is ~1 us.
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def position_control(state: RigidBodyState, ref: Reference, gains: PositionGains) -> Array:
    """Body-frame force ``F = m R^T (a_d - k_x e_x - k_v e_v)`` (N), shape (3,)."""
    return _force(state.rotation, _acceleration_command(state, ref, gains), gains)


def _force(r: Array, p: Array, gains: PositionGains) -> Array:
    return gains.mass_kg * (r.T @ p)


def _torque(
    r: Array, state: RigidBodyState, ref: Reference, gains: AttitudeGains, form: Form
) -> Array:
    """``-K_R e_R - K_omega e_omega + feed-forward`` for the body rotation ``r``."""
    rd = ref.rotation
    j = gains.inertia_kg_m2
    omega = state.omega_rad_s
    transport = r.T @ rd
    w_d = transport @ ref.omega_rad_s  # desired rate in the body frame
    wdot_d = transport @ ref.omega_dot_rad_s2
    if form == "paper":
        ff = _cross(w_d, j @ w_d) + j @ wdot_d
    elif form == "lee2012":
        ff = _cross(omega, j @ omega) - j @ (_cross(omega, w_d) - wdot_d)
    else:
        raise ValueError(f"form must be 'paper' or 'lee2012', got {form!r}")
    e_r = attitude_error(r, rd)
    return -gains.k_R_nm @ e_r - gains.k_omega_nm_s @ (omega - w_d) + ff


def attitude_control(
    state: RigidBodyState, ref: Reference, gains: AttitudeGains, form: Form = "paper"
) -> Array:
    """Body-frame torque of Lee 2012's SO(3) controller (N m), shape (3,).

    ``M = -K_R e_R - K_omega e_omega + feed-forward``; ``form`` selects the
    paper's feed-forward (default) or Lee's original (module docstring).
    """
    return _torque(state.rotation, state, ref, gains, form)


def controller(
    state: RigidBodyState, ref: Reference, params: ControllerParams, form: Form = "paper"
) -> Array:
    """The paper's controller: the body wrench ``[F; M]`` (N, N m), shape (6,)."""
    r = state.rotation
    p = _acceleration_command(state, ref, params.position)
    return np.concatenate(
        (_force(r, p, params.position), _torque(r, state, ref, params.attitude, form))
    )


# ---------------------------------------------------------------------------
# Robust variant: integral action with anti-windup
# ---------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class RobustParams:
    """PID gains placed around the paper's PD poles, and the anti-windup.

    Why integral action and not online estimation of mass and inertia: what
    leaves a steady-state error in microgravity is a *constant* disturbance
    (cabin airflow, a tether or cable, a crew member leaning on the robot, a
    rotor's thrust offset, an attached load's centre of mass while thrusting),
    which integral action removes whatever its cause, with no model. An
    estimator of ``m`` and ``J`` needs persistent excitation that
    station-keeping (zero wrench) does not provide, and it does not remove a
    constant disturbance; a wrong ``m`` or ``J`` alone only slows the loops
    (the paper's observation with a 6 kg payload) and never biases the final
    position. Known changes (docking into a stack) are better handled by
    rebuilding the gains from the combined :class:`~cobot.vehicle.MassProperties`.

    Placement: each axis gets ``(s + rho omega_n)(s^2 + 2 zeta omega_n s +
    omega_n^2)``, i.e. the PD poles of :class:`ControllerParams` plus an
    integrator pole at ``-rho omega_n``; so ``kv = (2 zeta + rho) omega_n``,
    ``kx = (1 + 2 zeta rho) omega_n^2``, ``ki = rho omega_n^3`` (attitude: the
    same, times ``2 J`` because ``e_R ~ theta / 2``).

    Anti-windup by back-calculation: ``z' = e - K_I^-1 (achieved - commanded)
    / T_t`` with ``T_t = 1 / omega_n`` (the loop's own time scale), so while
    the allocator cannot deliver the wrench the integrator tracks the value
    consistent with what was delivered instead of winding up.
    """

    base: ControllerParams  # PD part (already shifted for the integrator pole)
    ki_position_1_s3: float  # acceleration per (m s) of integrated position error
    k_I_attitude_nm_s: Array  # (3, 3) torque per (s) of integrated e_R
    tracking_time_position_s: float
    tracking_time_attitude_s: float

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "ki_position_1_s3", _positive("ki_position_1_s3", self.ki_position_1_s3)
        )
        object.__setattr__(
            self, "k_I_attitude_nm_s", _spd("k_I_attitude_nm_s", self.k_I_attitude_nm_s)
        )
        for name in ("tracking_time_position_s", "tracking_time_attitude_s"):
            object.__setattr__(self, name, _positive(name, getattr(self, name)))

    @classmethod
    def from_mass_properties(
        cls,
        mass: MassProperties,
        position_omega_n_rad_s: float,
        position_damping_ratio: float,
        attitude_omega_n_rad_s: float,
        attitude_damping_ratio: float,
        *,
        integral_pole_ratio: float = 0.5,
        scalar_attitude_gains: bool = False,
    ) -> RobustParams:
        """Gains with the same ``omega_n`` and ``zeta`` as the plain controller
        plus an integrator pole at ``-integral_pole_ratio * omega_n``.

        The default 0.5 puts the integrator an octave below the PD pair: the
        step response keeps its shape and a constant disturbance is removed
        with time constant ``2 / omega_n``.
        """
        rho = _positive("integral_pole_ratio", integral_pole_ratio)
        wp = _positive("position_omega_n_rad_s", position_omega_n_rad_s)
        zp = _positive("position_damping_ratio", position_damping_ratio)
        wa = _positive("attitude_omega_n_rad_s", attitude_omega_n_rad_s)
        za = _positive("attitude_damping_ratio", attitude_damping_ratio)
        pos = PositionGains(mass.mass_kg, (1 + 2 * zp * rho) * wp**2, (2 * zp + rho) * wp)
        j = _spd("inertia_kg_m2", mass.inertia)
        shape = np.trace(j) / 3.0 * np.eye(3) if scalar_attitude_gains else j
        att = AttitudeGains(
            j, 2.0 * (1 + 2 * za * rho) * wa**2 * shape, (2 * za + rho) * wa * shape
        )
        return cls(
            ControllerParams(pos, att),
            rho * wp**3,
            2.0 * rho * wa**3 * shape,
            1.0 / wp,
            1.0 / wa,
        )


@dataclass(frozen=True)
class IntegralState:
    """The robust controller's state: ``int e_x dt`` (m s, world frame) and
    ``int e_R dt`` (s, body frame)."""

    position_m_s: Array
    attitude_s: Array

    def __post_init__(self) -> None:
        for name in ("position_m_s", "attitude_s"):
            v = np.asarray(getattr(self, name), dtype=float).reshape(-1)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise ValueError(f"IntegralState.{name} must be 3 finite numbers")
            object.__setattr__(self, name, v)

    @staticmethod
    def zero() -> IntegralState:
        return IntegralState(np.zeros(3), np.zeros(3))


def robust_control(
    state: RigidBodyState,
    ref: Reference,
    integral: IntegralState,
    params: RobustParams,
    form: Form = "paper",
) -> Array:
    """The robust controller's output: the body wrench ``[F; M]`` (6,).

    ``F = m R^T (a_d - kx e_x - kv e_v - ki z_x)``,
    ``M = attitude_control(...) - K_I z_R``.
    """
    base = params.base
    r = state.rotation
    p = _acceleration_command(state, ref, base.position)
    p = p - params.ki_position_1_s3 * integral.position_m_s
    torque = _torque(r, state, ref, base.attitude, form)
    torque = torque - params.k_I_attitude_nm_s @ integral.attitude_s
    return np.concatenate((_force(r, p, base.position), torque))


def _wrench(name: str, w: ArrayLike) -> Array:
    a = np.asarray(w, dtype=float).reshape(-1)
    if a.shape != (6,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be 6 finite numbers [F; M], got {w!r}")
    return a


def integral_update(
    integral: IntegralState,
    state: RigidBodyState,
    ref: Reference,
    params: RobustParams,
    dt_s: float,
    commanded_wrench: ArrayLike | None = None,
    achieved_wrench: ArrayLike | None = None,
) -> IntegralState:
    """The robust controller's state update over one step (forward Euler).

    Parameters
    ----------
    integral : the state used to compute ``commanded_wrench``.
    dt_s : step, s (> 0).
    commanded_wrench, achieved_wrench : (6,) what :func:`robust_control`
        asked for and what the allocator delivered
        (:attr:`~robot_agent.allocation.AllocationResult.achieved`). Their
        difference drives the back-calculation anti-windup; omit both for a
        plain integrator.
    """
    dt = _positive("dt_s", dt_s)
    e_x, _ = position_error(state, ref)
    r = state.rotation
    e_r = attitude_error(r, ref.rotation)
    zx = integral.position_m_s + dt * e_x
    zr = integral.attitude_s + dt * e_r
    if (commanded_wrench is None) != (achieved_wrench is None):
        raise ValueError("give both commanded_wrench and achieved_wrench, or neither")
    if commanded_wrench is not None:
        short = _wrench("achieved_wrench", achieved_wrench) - _wrench(
            "commanded_wrench", commanded_wrench
        )
        # The integrator value that would have produced what was achieved.
        dp_world = r @ short[:3] / params.base.position.mass_kg
        zx = zx - dt * dp_world / (params.ki_position_1_s3 * params.tracking_time_position_s)
        zr = zr - dt * np.linalg.solve(params.k_I_attitude_nm_s, short[3:]) / (
            params.tracking_time_attitude_s
        )
    return IntegralState(zx, zr)


class _HasAchieved(Protocol):
    @property
    def achieved(self) -> Array: ...


def robust_step(
    state: RigidBodyState,
    ref: Reference,
    integral: IntegralState,
    params: RobustParams,
    dt_s: float,
    allocate: Callable[[Array], _HasAchieved],
    form: Form = "paper",
) -> tuple[Array, _HasAchieved, IntegralState]:
    """One control step: wrench, allocation, integrator update with anti-windup.

    ``allocate`` is e.g. ``allocator.allocate``; returns (commanded wrench,
    its allocation result, next integral state).
    """
    wrench = robust_control(state, ref, integral, params, form)
    result = allocate(wrench)
    nxt = integral_update(integral, state, ref, params, dt_s, wrench, result.achieved)
    return wrench, result, nxt
