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

Robust variant (beyond the paper, its future work (3): "unmodeled dynamics,
such as heavy loads"): :func:`robust_control` is the paper's controller with
integral action on ``e_x`` (world frame) and ``e_R`` (body frame), and with the
mass, centre of mass and inertia of an unknown rigidly attached load
identified online; see "Robust variant" below.

Robust variant
--------------
What an unknown load does in microgravity. It causes no steady-state offset
at rest (nothing to hold up), but (a) ``F = m R^T p`` with the nominal ``m``
gives too little force while the reference accelerates, so the robot lags and
then overshoots; (b) the centre of mass moves by ``c`` from the point the
allocator's wrench refers to (the nominal centre of mass), so the body turns
under ``M - c x F``: a torque proportional to the force, which flips sign
between accelerating and braking, so integral action (which removes constant
disturbances) always lags it; (c) the inertia about the new centre grows
(fourfold about x and y for the validation's 6 kg sphere 0.3 m below a 6 kg
robot). Integral action stays, for the constant disturbances it is right for
(airflow, a cable, a thrust offset); the load is identified:

    F = m_hat R^T (a_d - kx e_x - kv e_v - ki z_x)
    M = -K_R(J_hat) e_R - K_omega(J_hat) e_omega + ff(J_hat) - K_I(J_hat) z_R + c_hat x F

with the gains ``K(J_hat)`` of :class:`RobustParams` shaped by ``J_hat``, so
each loop keeps its designed ``omega_n`` and ``zeta`` with the load.

Identification (least squares on filtered dynamics). Over one control period
the wrench ``[F; M]`` (the allocator's *achieved* one, so saturation does
not bias anything) gives ``m dv = R F dt`` and ``J domega = (M - c x F -
omega x J omega) dt``. Both sides go through the same first-order filter
(time constant ``identification_time_s``), which keeps the equality (linear
filters commute with a constant parameter) and averages the differentiated
velocities: ``a_f = b f_f`` with ``b = 1 / m`` and ``r_f = c x F_f`` with the
rotational residual ``r = M - J_hat domega/dt - omega x J_hat omega`` (the
velocity is the reference point's, whose acceleration differs from the centre
of mass's by ``alpha x c + omega x (omega x c)``: neglected, small while the
attitude is held). The
noisy side (``a_f``, ``r_f``) is regressed on the known one (``f_f``,
``F_f``), so sensor noise does not bias the estimate (errors in the regressor
would shrink ``m_hat``). Weighted least squares with exponential memory
``memory_s``, started from the nominal body with the weight of
``prior_time_s`` of excitation at ``force_floor_n``::

    b_hat = (int g f_f . a_f + w_0 / m) / (int g |f_f|^2 + w_0),   m_hat = 1 / b_hat
    (int g (|F_f|^2 I - F_f F_f^T) + w_0 I) c_hat = int g F_f x r_f

The weight ``g = |a_d|^2 / (a_0^2 + |a_d|^2)`` counts only what happens while
the reference accelerates: at rest the force is feedback on noise (the classic
bias of closed-loop identification) or holds a disturbance that is not the
load, and neither may move the estimates; they change only on excitation and
are kept in between. ``m_hat`` is projected onto ``mass_scale_bounds`` times
the nominal mass, ``c_hat`` onto a ball; the component of ``c`` along the
forces seen so far is not observable and has no effect (``c x F = 0``), so it
stays at the prior 0.

Inertia: the load as a point mass ``m_l = m_hat - m`` at ``r_l`` with
``m_hat c_hat = m_l r_l``; about the new centre of mass the parallel-axis
theorem gives ``J_hat = J + m m_hat / m_l (|c_hat|^2 I - c_hat c_hat^T)``
(``m_hat / m_l`` capped at ``max_load_ratio``). The load's own inertia is
unknown and left out (for the validation's sphere ``J_hat`` is 87 % of the
true 0.43 kg m^2 about x, against 25 % for the nominal ``J``).

Why not Slotine-Li's gradient law. Written with the composite error ``sigma
= e_v + lambda_1 e_x + lambda_0 z`` (``lambda_1 = 2 zeta omega_n``,
``lambda_0 = omega_n^2``, pole ``k = rho omega_n``: the same PID),
``m sigma' = (m_hat - m) a_r - m_hat k sigma`` with ``a_r = a_d - lambda_1 e_v
- lambda_0 e_x``; ``V = m |sigma|^2 / 2 + (m_hat - m)^2 / (2 gamma)`` and
``m_hat' = -gamma sigma . a_r`` give ``V' = -m_hat k |sigma|^2 <= 0``
(projection keeps it), so ``sigma``, hence ``e_x``, tends to zero. But the
parameter converges through the closed loop: linearised, ``(sigma, m_hat)`` has
the characteristic polynomial ``s^2 + (m_hat k / m) s + gamma |a_d|^2 / m``,
whose roots never have a real part below ``-m_hat k / (2 m)``: with ``k = 0.4``
1/s and a load that doubles the mass, a time constant of at least 10 s,
whatever ``gamma``, more than a whole 4-s move (larger gains only make it
oscillate: a prototype overshot the centre-of-mass offset by 2.5x). Under
noise ``sigma . a_r`` also holds ``-lambda_1 |n_v|^2``, a drift. Least squares
converges within the first acceleration whatever the loop's bandwidth.

Stability with the estimates frozen at any value within their bounds: per
axis ``(m / m_hat) s^3 + kv s^2 + kx s + ki`` is Hurwitz iff ``m / m_hat <
(2 zeta + rho)(1 + 2 zeta rho) / rho`` (Routh; 10 with the defaults), and
likewise ``J / J_hat`` per principal axis; ``(c_hat - c) x F`` is a bounded
disturbance. The estimates move only while the reference accelerates and then
stay, so the loop is a stable linear loop between moves.

Anti-windup (``anti_windup="auto"``): back-calculation ``z' = e - K_I^-1
(achieved - commanded) / T_t`` (``T_t = 1 / omega_n``) while the reference is
at rest, conditional integration (integrators held while the allocator falls
short) while it moves. On a setpoint step, back-calculation pre-charges the
integrator against the PID's overshoot (3 m step: 1.9 % against 11 %
holding); while tracking, a shortfall is lag the robot has to make up, and a
back-calculated integrator fights the catch-up (payload case, 6 kg: waypoint
3 in 5.3 s against 4.8 s). The share of a shortfall
that the scaled-down feed-forward (``m_hat a_d``, ``c_hat x F``) explains is
never charged to the integrator.

The state estimator models the nominal body; :func:`nominal_equivalent_wrench`
is the wrench under which that body moves as the identified model predicts,
which the autopilot feeds it instead of the achieved wrench.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cobot import validators
from cobot.so3 import rot_to_quat, vee
from cobot.state import Reference, RigidBodyState
from cobot.vec3 import M3, V3, cross3, mtm3, mtv3, mv3, rows3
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
    return validators.positive(value, name)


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


@dataclass(frozen=True, eq=False)
class PaperGainsFloats:
    """The paper controller's gains as plain floats, made once per body (the
    per-tick path in :func:`paper_wrench_floats` avoids ~1 us per numpy call)."""

    mass_kg: float
    kx_1_s2: float
    kv_1_s: float
    inertia: M3
    k_R: M3
    k_omega: M3

    @staticmethod
    def of(params: ControllerParams) -> PaperGainsFloats:
        g, a = params.position, params.attitude
        return PaperGainsFloats(
            float(g.mass_kg),
            float(g.kx_1_s2),
            float(g.kv_1_s),
            rows3(a.inertia_kg_m2),
            rows3(a.k_R_nm),
            rows3(a.k_omega_nm_s),
        )


def paper_wrench_floats(
    position_m: V3,
    velocity_m_s: V3,
    rotation: M3,
    omega_rad_s: V3,
    ref: tuple[V3, V3, V3, M3, V3, V3],
    g: PaperGainsFloats,
) -> list[float]:
    """:func:`controller` (the paper's feed-forward) in plain floats: the same
    formula, the products summed in index order (numpy's BLAS may round the
    last bit differently).

    Parameters
    ----------
    position_m, velocity_m_s : world frame, m and m/s.
    rotation : rows of the body-to-world rotation.
    omega_rad_s : body-frame angular velocity, rad/s.
    ref : the reference as :meth:`robot_agent.trajectory.Trajectory.at_floats`
        gives it (position, velocity, acceleration, rotation rows, omega, omega_dot).
    g : the gains.

    Returns
    -------
    ``[Fx, Fy, Fz, Mx, My, Mz]`` body frame, N and N m.
    """
    xd, vd, ad, rd, wref, wdref = ref
    kx, kv = g.kx_1_s2, g.kv_1_s
    p = tuple(
        ad[i] - kx * (position_m[i] - xd[i]) - kv * (velocity_m_s[i] - vd[i]) for i in range(3)
    )
    f = mtv3(rotation, p)  # type: ignore[arg-type]
    m = g.mass_kg
    transport = mtm3(rotation, rd)
    w_d = mv3(transport, wref)
    wdot_d = mv3(transport, wdref)
    j = g.inertia
    jw, jwd = mv3(j, w_d), mv3(j, wdot_d)
    cw = cross3(w_d, jw)
    ff = (cw[0] + jwd[0], cw[1] + jwd[1], cw[2] + jwd[2])
    re = mtm3(rd, rotation)
    c = 1.0 + (re[0][0] + re[1][1] + re[2][2])
    if c > SINGULARITY_GUARD:
        s = 2.0 * math.sqrt(c)
        e_r = (
            (re[2][1] - re[1][2]) / s,
            (re[0][2] - re[2][0]) / s,
            (re[1][0] - re[0][1]) / s,
        )
    else:
        e_r = tuple(rot_to_quat(np.array(re))[1:].tolist())
    e_w = (omega_rad_s[0] - w_d[0], omega_rad_s[1] - w_d[1], omega_rad_s[2] - w_d[2])
    a, b = mv3(g.k_R, e_r), mv3(g.k_omega, e_w)  # type: ignore[arg-type]
    return [
        m * f[0],
        m * f[1],
        m * f[2],
        -a[0] - b[0] + ff[0],
        -a[1] - b[1] + ff[1],
        -a[2] - b[2] + ff[2],
    ]


# ---------------------------------------------------------------------------
# Robust variant: PID, anti-windup, identification of an unknown load
# ---------------------------------------------------------------------------

AntiWindup = Literal["auto", "back_calculation", "conditional"]
_I3 = np.eye(3)
_I3.setflags(write=False)


@dataclass(frozen=True, eq=False)
class RobustParams:
    """PID gains placed around the paper's PD poles, the anti-windup, the identification.

    Placement: each axis gets ``(s + rho omega_n)(s^2 + 2 zeta omega_n s +
    omega_n^2)``, i.e. the PD poles of :class:`ControllerParams` plus an
    integrator pole at ``-rho omega_n``; so ``kv = (2 zeta + rho) omega_n``,
    ``kx = (1 + 2 zeta rho) omega_n^2``, ``ki = rho omega_n^3``. Attitude: the
    same, times ``2 J`` because ``e_R ~ theta / 2``; ``attitude_gain_factors``
    keeps the three factors, ``(K_R, K_omega, K_I) = factors * shape`` with
    ``shape = J_hat`` (or ``mean(diag J_hat) I`` with ``scalar_attitude_gains``),
    so the gains follow the identified inertia. ``base`` holds the gains for
    the nominal body.

    ``anti_windup``: ``"auto"`` (back-calculation with ``T_t = 1 / omega_n``
    while the reference is at rest, conditional integration while it moves),
    ``"back_calculation"`` or ``"conditional"`` always (module docstring). A
    shortfall counts when it exceeds ``freeze_tolerance`` of the largest
    requested component.

    Identification (module docstring; ``identify=False`` gives the plain PID):
    filter time constant ``identification_time_s``, least-squares memory
    ``memory_s`` (s of excitation), excitation floor ``a_0``
    (``excitation_floor_m_s2``), prior weight ``prior_time_s * force_floor_n^2``
    (N^2 s), ``m_hat`` within ``mass_scale_bounds`` times the nominal mass,
    ``|c_hat| <= max_com_offset_m``, ``m_hat / m_load <= max_load_ratio`` in
    the inertia model.
    """

    base: ControllerParams  # PD part (already shifted for the integrator pole)
    ki_position_1_s3: float  # acceleration per (m s) of integrated position error
    k_I_attitude_nm_s: Array  # (3, 3) torque per (s) of integrated e_R, nominal body
    tracking_time_position_s: float
    tracking_time_attitude_s: float
    attitude_gain_factors: tuple[float, float, float]  # K_R, K_omega, K_I: 1/s^2, 1/s, 1/s^3
    scalar_attitude_gains: bool = False
    anti_windup: AntiWindup = "auto"
    identify: bool = True
    identification_time_s: float = 0.2
    memory_s: float = 2.0
    excitation_floor_m_s2: float = 0.05
    force_floor_n: float = 0.3
    prior_time_s: float = 0.2
    mass_scale_bounds: tuple[float, float] = (0.5, 10.0)
    max_com_offset_m: float = 0.5
    max_load_ratio: float = 4.0
    freeze_tolerance: float = 1e-3

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "ki_position_1_s3", _positive("ki_position_1_s3", self.ki_position_1_s3)
        )
        object.__setattr__(
            self, "k_I_attitude_nm_s", _spd("k_I_attitude_nm_s", self.k_I_attitude_nm_s)
        )
        for name in (
            "tracking_time_position_s",
            "tracking_time_attitude_s",
            "identification_time_s",
            "memory_s",
            "excitation_floor_m_s2",
            "force_floor_n",
            "prior_time_s",
            "max_com_offset_m",
            "freeze_tolerance",
        ):
            object.__setattr__(self, name, _positive(name, getattr(self, name)))
        if self.anti_windup not in ("auto", "back_calculation", "conditional"):
            raise ValueError(
                "anti_windup must be 'auto', 'back_calculation' or 'conditional', "
                f"got {self.anti_windup!r}"
            )
        try:
            factors = tuple(float(f) for f in self.attitude_gain_factors)
            lo, hi = (float(b) for b in self.mass_scale_bounds)
        except (TypeError, ValueError):
            raise ValueError(
                "attitude_gain_factors must be 3 numbers and mass_scale_bounds 2, got "
                f"{self.attitude_gain_factors!r} and {self.mass_scale_bounds!r}"
            ) from None
        if len(factors) != 3 or not all(math.isfinite(f) and f > 0 for f in factors):
            raise ValueError(f"attitude_gain_factors must be 3 numbers > 0, got {factors!r}")
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= 1.0 <= hi):
            raise ValueError(f"mass_scale_bounds must satisfy 0 < low <= 1 <= high, got {lo, hi}")
        if not (math.isfinite(self.max_load_ratio) and self.max_load_ratio >= 1):
            raise ValueError(f"max_load_ratio must be >= 1, got {self.max_load_ratio!r}")
        object.__setattr__(self, "attitude_gain_factors", factors)
        object.__setattr__(self, "mass_scale_bounds", (lo, hi))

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
        anti_windup: AntiWindup = "auto",
        identify: bool = True,
        excitation_acceleration_m_s2: float = 0.2,
    ) -> RobustParams:
        """Gains with the same ``omega_n`` and ``zeta`` as the plain controller
        plus an integrator pole at ``-integral_pole_ratio * omega_n``.

        The default ratio 0.5 puts the integrator an octave below the PD pair:
        the step response keeps its shape and a constant disturbance is removed
        with time constant ``2 / omega_n``.

        ``excitation_acceleration_m_s2`` is the largest acceleration the
        references ask for (the trajectory limit); the identification's
        floors are a quarter of it (``a_0``) and a quarter of the nominal mass
        times it (``force_floor_n``).
        """
        rho = _positive("integral_pole_ratio", integral_pole_ratio)
        wp = _positive("position_omega_n_rad_s", position_omega_n_rad_s)
        zp = _positive("position_damping_ratio", position_damping_ratio)
        wa = _positive("attitude_omega_n_rad_s", attitude_omega_n_rad_s)
        za = _positive("attitude_damping_ratio", attitude_damping_ratio)
        acc = _positive("excitation_acceleration_m_s2", excitation_acceleration_m_s2)
        m = mass.mass_kg
        pos = PositionGains(m, (1 + 2 * zp * rho) * wp**2, (2 * zp + rho) * wp)
        j = _spd("inertia_kg_m2", mass.inertia)
        shape = np.trace(j) / 3.0 * np.eye(3) if scalar_attitude_gains else j
        factors = (2.0 * (1 + 2 * za * rho) * wa**2, (2 * za + rho) * wa, 2.0 * rho * wa**3)
        return cls(
            ControllerParams(pos, AttitudeGains(j, factors[0] * shape, factors[1] * shape)),
            rho * wp**3,
            factors[2] * shape,
            1.0 / wp,
            1.0 / wa,
            factors,
            scalar_attitude_gains=scalar_attitude_gains,
            anti_windup=anti_windup,
            identify=identify,
            excitation_floor_m_s2=0.25 * acc,
            force_floor_n=0.25 * m * acc,
        )


@dataclass(frozen=True, eq=False)
class IdentificationState:
    """What the load identification carries from one update to the next.

    Small vectors are tuples of floats (scalar arithmetic is several times
    cheaper than numpy at this size). ``previous`` (15): the previous
    update's velocity (m/s, world), angular velocity (rad/s, body) and the
    wrench applied since, as world force ``R F`` (N) and body wrench ``[F; M]``
    (N, N m). ``filtered`` (12): the filtered velocity increments ``dv / dt``
    (m/s^2, world), world force (N), rotational residual (N m, body) and body
    force (N). The least-squares sums of the module docstring: ``mass_num =
    int g f_f . a_f`` (N m/s), ``mass_den = int g |f_f|^2`` (N^2 s), ``com_info``
    (the symmetric 3x3 ``xx, xy, xz, yy, yz, zz``, N^2 s) and ``com_vec`` (3,
    N^2 m s). ``inertia_kg_m2``: the inertia model of the current estimates
    (3, 3), and ``gains``: the attitude gains and ``K_I`` shaped by it.
    """

    previous: tuple[float, ...]
    filtered: tuple[float, ...]
    mass_num: float
    mass_den: float
    com_info: tuple[float, ...]
    com_vec: tuple[float, ...]
    inertia_kg_m2: Array
    gains: tuple[AttitudeGains, Array]


@dataclass(frozen=True, eq=False)
class IntegralState:
    """The robust controller's state (explicit and immutable).

    ``position_m_s = int e_x dt`` (m s, world frame), ``attitude_s = int e_R dt``
    (s, body frame), ``mass_scale = m_hat / m`` (the mass estimate as a multiple
    of the nominal mass), ``com_m = c_hat`` (the estimated shift of the centre
    of mass from the nominal one, which the wrench refers to; m, body frame),
    ``identification`` (None before the first update).
    """

    position_m_s: Array
    attitude_s: Array
    mass_scale: float = 1.0
    com_m: Array = field(default_factory=lambda: np.zeros(3))
    identification: IdentificationState | None = None

    def __post_init__(self) -> None:
        for name in ("position_m_s", "attitude_s", "com_m"):
            v = np.asarray(getattr(self, name), dtype=float).reshape(-1)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise ValueError(f"IntegralState.{name} must be 3 finite numbers")
            object.__setattr__(self, name, v)
        s = float(self.mass_scale)
        if not (math.isfinite(s) and s > 0):
            raise ValueError(f"IntegralState.mass_scale must be finite and > 0, got {s!r}")
        object.__setattr__(self, "mass_scale", s)

    @staticmethod
    def zero() -> IntegralState:
        """No integral, the nominal mass, no centre-of-mass shift."""
        return IntegralState(np.zeros(3), np.zeros(3))

    def mass_kg(self, params: RobustParams) -> float:
        """The mass the controller uses, ``m_hat`` (kg)."""
        return params.base.position.mass_kg * self.mass_scale

    def inertia_kg_m2(self, params: RobustParams) -> Array:
        """The inertia the controller uses, ``J_hat`` (kg m^2, (3, 3), body frame)."""
        if self.identification is not None:
            return self.identification.inertia_kg_m2
        return _inertia(params, self.mass_scale, self.com_m)


def _state(
    zx: Array, zr: Array, scale: float, com: Array, idn: IdentificationState | None
) -> IntegralState:
    # Values computed here are finite by construction: skip the validation (~10 us).
    s = object.__new__(IntegralState)
    for name, v in (
        ("position_m_s", zx),
        ("attitude_s", zr),
        ("mass_scale", scale),
        ("com_m", com),
        ("identification", idn),
    ):
        object.__setattr__(s, name, v)
    return s


def _inertia(params: RobustParams, scale: float, com: Array) -> Array:
    """Nominal inertia plus the load's as a point mass (module docstring)."""
    j = params.base.attitude.inertia_kg_m2
    cc = float(com @ com)
    if cc == 0.0:
        return j
    ratio = min(params.max_load_ratio, scale / max(scale - 1.0, 1e-12))
    k = params.base.position.mass_kg * ratio
    return j + k * (cc * _I3 - com[:, None] * com[None, :])


def _solve3(a: Array, b: Array) -> Array:
    """``a^-1 b`` for a non-singular 3x3 ``a`` by the adjugate (~4x cheaper than LAPACK)."""
    c0, c1, c2 = a[:, 0], a[:, 1], a[:, 2]
    r0, r1, r2 = _cross(c1, c2), _cross(c2, c0), _cross(c0, c1)
    return np.array([r0 @ b, r1 @ b, r2 @ b]) / float(c0 @ r0)


def _attitude_gains(params: RobustParams, j_hat: Array) -> tuple[AttitudeGains, Array]:
    """The attitude gains and ``K_I`` shaped by ``j_hat``."""
    if j_hat is params.base.attitude.inertia_kg_m2:
        return params.base.attitude, params.k_I_attitude_nm_s
    shape = np.trace(j_hat) / 3.0 * _I3 if params.scalar_attitude_gains else j_hat
    f_r, f_w, f_i = params.attitude_gain_factors
    g = object.__new__(AttitudeGains)  # SPD by construction: skip the eigenvalue checks
    object.__setattr__(g, "inertia_kg_m2", j_hat)
    object.__setattr__(g, "k_R_nm", f_r * shape)
    object.__setattr__(g, "k_omega_nm_s", f_w * shape)
    return g, f_i * shape


def _gains_of(integral: IntegralState, params: RobustParams) -> tuple[AttitudeGains, Array]:
    if integral.identification is not None:
        return integral.identification.gains
    return _attitude_gains(params, integral.inertia_kg_m2(params))


def _robust_wrench(
    r: Array,
    state: RigidBodyState,
    ref: Reference,
    integral: IntegralState,
    params: RobustParams,
    form: Form,
) -> Array:
    p = _acceleration_command(state, ref, params.base.position)
    p = p - params.ki_position_1_s3 * integral.position_m_s
    force = (params.base.position.mass_kg * integral.mass_scale) * (r.T @ p)
    gains, k_i = _gains_of(integral, params)
    torque = _torque(r, state, ref, gains, form) - k_i @ integral.attitude_s
    torque = torque + _cross(integral.com_m, force)
    return np.concatenate((force, torque))


def robust_control(
    state: RigidBodyState,
    ref: Reference,
    integral: IntegralState,
    params: RobustParams,
    form: Form = "paper",
) -> Array:
    """The robust controller's output: the body wrench ``[F; M]`` (N, N m), shape (6,).

    ``F = m_hat R^T (a_d - kx e_x - kv e_v - ki z_x)``,
    ``M = -K_R e_R - K_omega e_omega + ff - K_I z_R + c_hat x F`` with the
    attitude gains and the feed-forward ``ff`` of :func:`attitude_control`
    for the inertia ``J_hat`` (module docstring). With
    :meth:`IntegralState.zero` this is the plain PID for the nominal body.
    """
    return _robust_wrench(state.rotation, state, ref, integral, params, form)


def _wrench(name: str, w: ArrayLike) -> Array:
    a = np.asarray(w, dtype=float).reshape(-1)
    if a.shape != (6,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be 6 finite numbers [F; M], got {w!r}")
    return a


def _along(got: Array, want: Array) -> float:
    """Share of ``want`` that ``got`` delivers along it, in [0, 1] (1 for nothing asked)."""
    ww = float(want @ want)
    return 1.0 if ww == 0.0 else min(1.0, max(0.0, float(got @ want) / ww))


def _mv(j: list[float], x: tuple[float, ...] | list[float]) -> tuple[float, float, float]:
    return (
        j[0] * x[0] + j[1] * x[1] + j[2] * x[2],
        j[3] * x[0] + j[4] * x[1] + j[5] * x[2],
        j[6] * x[0] + j[7] * x[1] + j[8] * x[2],
    )


def _identification_sample(
    idn: IdentificationState, v: list[float], w: list[float], dt: float
) -> tuple[float, ...]:
    """The step's raw sample (12,): acceleration (3,) m/s^2 and the force applied
    before (3,) N, then the torque left after ``J dw/dt + w x J w`` (3,) N m and the
    world force before (3,) N, by differencing the previous values (``idn.previous``)
    over ``dt`` s."""
    p = idn.previous
    jf = idn.inertia_kg_m2.ravel().tolist()
    w0 = p[3:6]
    jdw = _mv(jf, [(w[0] - w0[0]) / dt, (w[1] - w0[1]) / dt, (w[2] - w0[2]) / dt])
    jw0 = _mv(jf, w0)
    gyro = (
        w0[1] * jw0[2] - w0[2] * jw0[1],
        w0[2] * jw0[0] - w0[0] * jw0[2],
        w0[0] * jw0[1] - w0[1] * jw0[0],
    )
    return (
        (v[0] - p[0]) / dt,
        (v[1] - p[1]) / dt,
        (v[2] - p[2]) / dt,
        *p[6:9],
        p[12] - jdw[0] - gyro[0],
        p[13] - jdw[1] - gyro[1],
        p[14] - jdw[2] - gyro[2],
        *p[9:12],
    )


def _com_estimate(
    info: tuple[float, ...], vec: tuple[float, ...], w_0: float, max_offset_m: float
) -> Array:
    """The centre of mass (3,) m solving ``(info + w_0 I) c = vec`` (``info``: the
    upper triangle, row by row), clipped to ``max_offset_m`` from the origin."""
    # symmetric positive definite: by the adjugate
    a11, a12, a13 = info[0] + w_0, info[1], info[2]
    a22, a23, a33 = info[3] + w_0, info[4], info[5] + w_0
    c11, c12, c13 = a22 * a33 - a23 * a23, a13 * a23 - a12 * a33, a12 * a23 - a13 * a22
    c22, c23, c33 = a11 * a33 - a13 * a13, a12 * a13 - a11 * a23, a11 * a22 - a12 * a12
    det = a11 * c11 + a12 * c12 + a13 * c13
    cx = (c11 * vec[0] + c12 * vec[1] + c13 * vec[2]) / det
    cy = (c12 * vec[0] + c22 * vec[1] + c23 * vec[2]) / det
    cz = (c13 * vec[0] + c23 * vec[1] + c33 * vec[2]) / det
    n = math.sqrt(cx * cx + cy * cy + cz * cz)
    if n > max_offset_m:
        k = max_offset_m / n
        cx, cy, cz = cx * k, cy * k, cz * k
    return np.array([cx, cy, cz])


def _identify(
    zx: Array,
    zr: Array,
    integral: IntegralState,
    state: RigidBodyState,
    r: Array,
    ref: Reference,
    applied: Array,
    params: RobustParams,
    dt: float,
) -> IntegralState:
    """One identification step (module docstring): the next state with new estimates."""
    idn = integral.identification
    v = state.velocity_m_s.tolist()
    w = state.omega_rad_s.tolist()
    now = (*v, *w, *(r @ applied[:3]).tolist(), *applied.tolist())
    if idn is None:  # the first update: nothing to difference yet
        j_hat = _inertia(params, integral.mass_scale, integral.com_m)
        idn = IdentificationState(
            now,
            (0.0,) * 12,
            0.0,
            0.0,
            (0.0,) * 6,
            (0.0,) * 3,
            j_hat,
            _attitude_gains(params, j_hat),
        )
        return _state(zx, zr, integral.mass_scale, integral.com_m, idn)
    sample = _identification_sample(idn, v, w, dt)
    al = dt / (params.identification_time_s + dt)  # backward Euler: stable for any dt
    filt = tuple(f + al * (x - f) for f, x in zip(idn.filtered, sample, strict=True))
    ad = ref.acceleration_m_s2
    ad2 = float(ad @ ad)
    if ad2 == 0.0:  # no excitation: sums and estimates kept
        idn = IdentificationState(
            now,
            filt,
            idn.mass_num,
            idn.mass_den,
            idn.com_info,
            idn.com_vec,
            idn.inertia_kg_m2,
            idn.gains,
        )
        return _state(zx, zr, integral.mass_scale, integral.com_m, idn)
    ax, ay, az, fx, fy, fz, rx, ry, rz, bx, by, bz = filt
    g = dt * ad2 / (params.excitation_floor_m_s2**2 + ad2)
    keep = 1.0 - g / params.memory_s
    num = keep * idn.mass_num + g * (fx * ax + fy * ay + fz * az)
    den = keep * idn.mass_den + g * (fx * fx + fy * fy + fz * fz)
    bb = bx * bx + by * by + bz * bz
    hi_ = idn.com_info
    info = (
        keep * hi_[0] + g * (bb - bx * bx),
        keep * hi_[1] - g * bx * by,
        keep * hi_[2] - g * bx * bz,
        keep * hi_[3] + g * (bb - by * by),
        keep * hi_[4] - g * by * bz,
        keep * hi_[5] + g * (bb - bz * bz),
    )
    cv = idn.com_vec
    vec = (  # keep * vec + g F_f x r_f
        keep * cv[0] + g * (by * rz - bz * ry),
        keep * cv[1] + g * (bz * rx - bx * rz),
        keep * cv[2] + g * (bx * ry - by * rx),
    )
    w_0 = params.prior_time_s * params.force_floor_n**2
    m_nom = params.base.position.mass_kg
    b = (num + w_0 / m_nom) / (den + w_0)  # 1 / m_hat
    lo, hi = params.mass_scale_bounds
    scale = hi if b * m_nom * hi <= 1.0 else max(lo, 1.0 / (b * m_nom))
    com = _com_estimate(info, vec, w_0, params.max_com_offset_m)
    j_hat = _inertia(params, scale, com)
    idn = IdentificationState(now, filt, num, den, info, vec, j_hat, _attitude_gains(params, j_hat))
    return _state(zx, zr, scale, com, idn)


def integral_update(
    integral: IntegralState,
    state: RigidBodyState,
    ref: Reference,
    params: RobustParams,
    dt_s: float,
    commanded_wrench: ArrayLike | None = None,
    achieved_wrench: ArrayLike | None = None,
) -> IntegralState:
    """The robust controller's state update over one control period (forward Euler).

    Parameters
    ----------
    integral : the state :func:`robust_control` used at this update.
    state, ref : the state estimate and the reference it used.
    params : RobustParams
    dt_s : the control period, s (> 0).
    commanded_wrench, achieved_wrench : (6,) what :func:`robust_control`
        asked for and what the allocator delivered
        (:attr:`~robot_agent.allocation.AllocationResult.achieved`), N and
        N m. A shortfall drives the anti-windup; the identification uses
        what was achieved. Omit both when every request is delivered (the
        update then recomputes the commanded wrench).

    Returns
    -------
    IntegralState : integrals, estimates and identification filters for the
    next update.
    """
    dt = _positive("dt_s", dt_s)
    if (commanded_wrench is None) != (achieved_wrench is None):
        raise ValueError("give both commanded_wrench and achieved_wrench, or neither")
    e_x, _ = position_error(state, ref)
    r = state.rotation
    zx0, zr0 = integral.position_m_s, integral.attitude_s
    zx, zr = zx0 + dt * e_x, zr0 + dt * attitude_error(r, ref.rotation)
    applied: Array | None = None
    if commanded_wrench is None:
        if params.identify:
            applied = _robust_wrench(r, state, ref, integral, params, "paper")
    else:
        cmd = _wrench("commanded_wrench", commanded_wrench)
        applied = _wrench("achieved_wrench", achieved_wrench)
        gap = applied - cmd
        mode = params.anti_windup
        if mode == "auto":
            moving = (
                ref.velocity_m_s.any()
                or ref.acceleration_m_s2.any()
                or ref.omega_rad_s.any()
                or ref.omega_dot_rad_s2.any()
            )
            mode = "conditional" if moving else "back_calculation"
        if mode == "back_calculation":
            m_hat = integral.mass_kg(params)
            # The share of the shortfall the scaled-down feed-forward explains is not
            # the integrator's to make up (charged to it, it winds the other way).
            ff_f = m_hat * (r.T @ ref.acceleration_m_s2)
            ff_m = _cross(integral.com_m, cmd[:3])
            gap[:3] -= (_along(applied[:3], cmd[:3]) - 1.0) * ff_f
            gap[3:] -= (_along(applied[3:], cmd[3:]) - 1.0) * ff_m
            # The integrator value that would have produced what was achieved.
            _, k_i = _gains_of(integral, params)
            zx = zx - dt * (r @ gap[:3]) / (
                m_hat * params.ki_position_1_s3 * params.tracking_time_position_s
            )
            zr = zr - dt * _solve3(k_i, gap[3:]) / params.tracking_time_attitude_s
        elif float(np.abs(gap).max()) > params.freeze_tolerance * float(np.abs(cmd).max()):
            zx, zr = zx0, zr0
    if applied is None or not params.identify:
        return _state(zx, zr, integral.mass_scale, integral.com_m, integral.identification)
    return _identify(zx, zr, integral, state, r, ref, applied, params, dt)


def nominal_equivalent_wrench(
    achieved_wrench: ArrayLike, integral: IntegralState, params: RobustParams
) -> Array:
    """The wrench under which the nominal body moves as the identified model predicts.

    Parameters
    ----------
    achieved_wrench : (6,) body wrench ``[F; M]`` the rotors deliver (N, N m).
    integral, params : the robust controller's state and parameters.

    Returns
    -------
    (6,) ``[F / s; J J_hat^-1 (M - c_hat x F)]`` with ``s = m_hat / m``: fed
    to a state estimator that models the nominal body (mass ``m``, inertia
    ``J``) instead of the achieved wrench, it predicts the accelerations of
    the identified model (gyroscopic terms aside).
    """
    w = _wrench("achieved_wrench", achieved_wrench)
    f = w[:3]
    tau = w[3:] - _cross(integral.com_m, f)
    j_hat = integral.inertia_kg_m2(params)
    j = params.base.attitude.inertia_kg_m2
    if j_hat is not j:
        tau = j @ _solve3(j_hat, tau)
    return np.concatenate((f / integral.mass_scale, tau))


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
    """One control step: wrench, allocation, state update with anti-windup.

    ``allocate`` is e.g. ``allocator.allocate``; returns (commanded wrench,
    its allocation result, next state).
    """
    wrench = robust_control(state, ref, integral, params, form)
    result = allocate(wrench)
    nxt = integral_update(integral, state, ref, params, dt_s, wrench, result.achieved)
    return wrench, result, nxt
