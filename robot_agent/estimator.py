"""The robot's state estimator: noisy pose and twist -> filtered state (pure core).

The simulator's sensors (:mod:`sim.sensors`) report every control period a
world position and velocity with independent Gaussian noise per world axis,
an attitude ``R_m = R exp(hat(delta))`` with a body-frame rotation vector
``delta`` of independent per-axis noise, and a body-frame angular velocity
with per-axis noise. The noise is white: independent between ticks, no bias.
This module fuses those readings with the motion the applied wrench predicts.

Model (the controller's, :mod:`robot_agent.control`)::

    p' = v,   v' = R F / m,   R' = R S(omega),   J omega' = M - omega x J omega

Prediction over one period ``dt`` with the body wrench ``[F; M]`` that was
held since the previous update (the allocator's achieved wrench):

- attitude: ``alpha = J^-1 (M - omega x J omega)``, ``omega^- = omega + alpha dt``,
  ``q^- = q exp((omega + omega^-) dt / 2)`` (exact for a rotation about a
  fixed axis with constant ``alpha``);
- translation: ``a = R_mid F / m`` with ``R_mid`` the attitude half-way
  through the period, ``p^- = p + v dt + a dt^2 / 2``, ``v^- = v + a dt``
  (exact for a constant world acceleration). When the state's reference
  point is not the centre of mass ``c`` (a stack), the origin's acceleration
  ``a - R_mid (alpha x c + omega x (omega x c))`` is used.

Correction, two Kalman filters that share one structure. Each block is a
per-axis double integrator ``x = (position, rate)`` that measures both
components, ``H = I``, with measurement noise ``R = diag(s_0^2, s_1^2)`` and
process noise from an unmodelled acceleration ``sigma`` held over the step
(the discrete white-noise acceleration model)::

    F = [[1, dt], [0, 1]],   Q = sigma^2 g g^T,   g = (dt^2 / 2, dt)

- translation: the three world axes, ``(p_i, v_i)``, ``s = (position_std_m,
  velocity_std_m_s)``, ``sigma = acceleration_noise_m_s2``;
- attitude: a multiplicative (error-state) filter. The error is the body-frame
  rotation vector ``theta`` in ``R = R_hat exp(hat(theta))``, the same form
  as the sensor's noise, so the attitude innovation is
  ``r_theta = log(q^-* q_m)`` (the short way round) and ``H = I``; per body
  axis ``(theta_i, omega_i)``, ``s = (attitude_std, omega_std)``, ``sigma =
  angular_acceleration_noise_rad_s2``. The correction is applied on SO(3),
  ``q^+ = q^- exp(K_00 r_theta + K_01 r_omega)``, renormalised; the sign of
  ``q`` is carried on from the previous estimate (never canonicalised), so it
  is continuous.

The gains are not hand-tuned: each block's covariance is propagated by the
Kalman recursion (``P^- = F P F^T + Q``, ``K = P^- (P^- + R)^-1``,
``P^+ = (I - K) P^-``) from the first measurement's covariance ``R``. So the
filter averages optimally from its first update and converges to the
steady-state gain of the discrete algebraic Riccati equation, which
:func:`steady_state` computes once with ``scipy.linalg.solve_discrete_are``.
The three axes of a block share one 2x2 covariance: the noise is the same on
every axis, so the covariance blocks are multiples of the identity, which the
rotation of the attitude error frame (``exp(-hat(omega) dt)``) leaves unchanged.
Neglected: the gyroscopic coupling of the error, ``dt |omega| (J_zz/J_xx - 1)``,
about 0.3 % per step for the Space CoBot at 1 rad/s.

With the paper's noise (2 cm, 2 cm/s, 5 deg, 1 deg/s) at 100 Hz and the
default process noise the filter's steady-state stds per axis are 2.0 mm
(10x below the sensor), 4.4 mm/s (4.6x), 0.22 deg (22x) and 0.66 deg/s (1.5x)
(:func:`steady_state`). They budget for the unmodelled acceleration; when
the model is exact (known wrench, no payload) the errors are those of the
linear error dynamics ``e+ = (I - K) F e - K n``: 2.0 mm, 3.1 mm/s, 0.22 deg
and 0.52 deg/s per axis, which is what the simulated world gives. The
velocity and gyro readings, integrated, pin the position and attitude, whose
own readings only remove the slow drift (time constants about 1 s and 5 s).

Process noise defaults (why): the unmodelled motion worth following is an
unknown payload. A payload as heavy as the robot (doubling its mass and
inertia) while the reference accelerates at its limit (``0.5 F_max / m =
0.21 m/s^2``, ``0.5 M_max / J_max = 1.35 rad/s^2`` for the Space CoBot) leaves
about 0.1 m/s^2 and 0.7 rad/s^2 unexplained: hence 0.1 m/s^2 and 1 rad/s^2.
A constant unmodelled acceleration of one ``sigma`` costs a steady lag of
about one sensor std in the rate (2 cm/s, 0.75 deg/s) and 3 mm / 0.014 deg in
position / attitude, and nothing once the robot holds still (no command, no
error). Larger values follow faster and filter less.

Surprises: a block whose normalised innovation squared (chi-square with 6
degrees of freedom while the model holds) exceeds ``restart_nis`` is restarted
from the measurement and its covariance, so a collision or a docking jolt
costs one noisy update instead of a lag (a 0.3 m/s bump otherwise leaves more
than half of it in the velocity estimate 0.1 s later). Default 40: a false
alarm has probability 4.6e-7 per block and update, about once in 3 hours of
flight at 100 Hz, and costs only a few noisier updates. An unknown payload
does not trigger it: a constant unmodelled acceleration of ``a_i`` per axis
adds exactly ``sum (a_i / sigma)^2`` to the statistic (3 for one sigma on
every axis) to a mean of at most 6.

Pass-through: a quantity whose std is zero is trusted exactly; a block with a
zero std follows its measurements unfiltered, and when every std is zero the
estimate *is* the measurement (the same object), so noise-free runs are
unchanged bit for bit.

Use in the agent::

    est = StateEstimator(vehicle.mass, EstimatorParams.from_noise(0.02, 0.02, 5.0, 1.0))
    wrench = None
    for each tick:
        state = est.update(t_s, measured_state, wrench)   # wrench held since the last tick
        out = autopilot.update(t_s, state)
        wrench = out.allocation.achieved
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import solve_discrete_are

from cobot import so3
from cobot.state import RigidBodyState, _trusted_state
from cobot.vehicle import MassProperties

Array = NDArray[np.float64]
Cov2 = tuple[float, float, float]  # a symmetric 2x2 covariance as (P00, P01, P11)
V3 = list[float]  # 3-vectors as floats: ~10x faster than (3,) arrays at this size


# ---------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class EstimatorParams:
    """Noise figures the filter is derived from.

    The first four fields carry the names of :class:`sim.config.SensorNoise`,
    so ``EstimatorParams(**dataclasses.asdict(noise))`` takes a world's noise.

    Parameters
    ----------
    position_std_m, velocity_std_m_s : sensor noise std per world axis (m, m/s).
    attitude_std_deg : std per body axis of the attitude noise rotation vector (deg).
    omega_std_deg_s : angular-velocity noise std per body axis (deg/s).
    acceleration_noise_m_s2 : std of the unmodelled acceleration (per axis,
        held over each step, independent between steps), > 0.
    angular_acceleration_noise_rad_s2 : the same for the angular acceleration, > 0.
    restart_nis : a block restarts from the measurement when its normalised
        innovation squared (6 dof) exceeds this; ``math.inf`` never restarts.
    """

    position_std_m: float
    velocity_std_m_s: float
    attitude_std_deg: float
    omega_std_deg_s: float
    acceleration_noise_m_s2: float = 0.1
    angular_acceleration_noise_rad_s2: float = 1.0
    restart_nis: float = 40.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ValueError(f"EstimatorParams.{f.name}: expected a number, got {v!r}")
            v = float(v)
            if f.name == "restart_nis":
                if not v > 0:
                    raise ValueError(f"EstimatorParams.restart_nis: must be > 0, got {v!r}")
            elif not math.isfinite(v) or v < 0:
                raise ValueError(f"EstimatorParams.{f.name}: must be finite and >= 0, got {v!r}")
            elif f.name.endswith("noise_m_s2") or f.name.endswith("noise_rad_s2"):
                if v == 0:
                    # zero process noise drives the gain to zero: the filter would
                    # ignore its sensors for ever after any model error
                    raise ValueError(f"EstimatorParams.{f.name}: must be > 0, got {v!r}")
            object.__setattr__(self, f.name, v)

    @classmethod
    def from_noise(
        cls,
        position_std_m: float,
        velocity_std_m_s: float,
        attitude_std_deg: float,
        omega_std_deg_s: float,
        *,
        acceleration_noise_m_s2: float = 0.1,
        angular_acceleration_noise_rad_s2: float = 1.0,
        restart_nis: float = 40.0,
    ) -> EstimatorParams:
        """Parameters for sensors with these noise stds (the process noise defaulted)."""
        return cls(
            position_std_m,
            velocity_std_m_s,
            attitude_std_deg,
            omega_std_deg_s,
            acceleration_noise_m_s2,
            angular_acceleration_noise_rad_s2,
            restart_nis,
        )

    @property
    def translation_passthrough(self) -> bool:
        """Position and velocity follow the measurement (a std is zero)."""
        return self.position_std_m == 0.0 or self.velocity_std_m_s == 0.0

    @property
    def attitude_passthrough(self) -> bool:
        """Attitude and angular velocity follow the measurement (a std is zero)."""
        return self.attitude_std_deg == 0.0 or self.omega_std_deg_s == 0.0

    @property
    def passthrough(self) -> bool:
        """Every quantity follows the measurement: the estimate is the measurement."""
        return self.translation_passthrough and self.attitude_passthrough

    @property
    def translation_variances(self) -> tuple[float, float]:
        """Measurement variances ``(m^2, m^2/s^2)`` of the translation block."""
        return self.position_std_m**2, self.velocity_std_m_s**2

    @property
    def attitude_variances(self) -> tuple[float, float]:
        """Measurement variances ``(rad^2, rad^2/s^2)`` of the attitude block."""
        return math.radians(self.attitude_std_deg) ** 2, math.radians(self.omega_std_deg_s) ** 2


# ---------------------------------------------------------------------------
# Steady state (the DARE) and the covariance recursion
# ---------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SteadyState:
    """The filter's fixed point at one period: posterior stds per axis and gains.

    ``translation_gain`` and ``attitude_gain`` are the (2, 2) posterior gains
    ``K`` mapping the innovation ``(r_0, r_1)`` of one axis to its correction.
    """

    dt_s: float
    position_std_m: float
    velocity_std_m_s: float
    attitude_std_rad: float
    omega_std_rad_s: float
    translation_gain: Array
    attitude_gain: Array
    translation_cov: Array  # (2, 2) posterior covariance of one axis
    attitude_cov: Array


def _block_model(dt: float, sigma: float) -> tuple[Array, Array]:
    f = np.array([[1.0, dt], [0.0, 1.0]])
    g = np.array([[0.5 * dt * dt], [dt]])
    return f, sigma * sigma * (g @ g.T)


def _dare_block(dt: float, sigma: float, r: tuple[float, float]) -> tuple[Array, Array]:
    """Posterior covariance and gain of the stationary filter of one axis."""
    f, q = _block_model(dt, sigma)
    rm = np.diag(r)
    # The filter's Riccati equation is the control one for the dual (F^T, H^T).
    p_prior = solve_discrete_are(f.T, np.eye(2), q, rm)
    k = p_prior @ np.linalg.inv(p_prior + rm)
    p_post = (np.eye(2) - k) @ p_prior
    return 0.5 * (p_post + p_post.T), k


def steady_state(params: EstimatorParams, dt_s: float) -> SteadyState:
    """The stationary filter for updates every ``dt_s`` seconds (the DARE, solved once).

    Parameters
    ----------
    params : EstimatorParams with every measurement std > 0.
    dt_s : update period, s.

    Returns
    -------
    SteadyState : posterior stds (m, m/s, rad, rad/s per axis) and (2, 2) gains.

    Raises
    ------
    ValueError if a std is zero (a pass-through block has no filter) or ``dt_s``
    is not a positive number.
    """
    dt = _dt(dt_s)
    if params.translation_passthrough or params.attitude_passthrough:
        raise ValueError("steady_state: every measurement std must be > 0 (no pass-through)")
    pt, kt = _dare_block(dt, params.acceleration_noise_m_s2, params.translation_variances)
    pa, ka = _dare_block(dt, params.angular_acceleration_noise_rad_s2, params.attitude_variances)
    return SteadyState(
        dt,
        math.sqrt(pt[0, 0]),
        math.sqrt(pt[1, 1]),
        math.sqrt(pa[0, 0]),
        math.sqrt(pa[1, 1]),
        kt,
        ka,
        pt,
        pa,
    )


def _kalman_block(
    p: Cov2, dt: float, sigma: float, r0: float, r1: float
) -> tuple[Cov2, Cov2, tuple[float, float, float, float]]:
    """One predict/correct of a shared per-axis 2x2 covariance.

    Returns the prior ``P^-``, the posterior ``P^+`` and the gain ``K`` as
    ``(K00, K01, K10, K11)``. Uses ``I - K = R S^-1``, so ``P^+ = R S^-1 P^-``
    (symmetric by construction) and ``K = P^+ R^-1``.
    """
    a, b, c = p
    q = sigma * sigma
    dt2 = dt * dt
    a_ = a + 2.0 * dt * b + dt2 * c + 0.25 * q * dt2 * dt2
    b_ = b + dt * c + 0.5 * q * dt2 * dt
    c_ = c + q * dt2
    s0, s1 = a_ + r0, c_ + r1
    det = s0 * s1 - b_ * b_
    pa = r0 * (s1 * a_ - b_ * b_) / det
    pb = r0 * r1 * b_ / det
    pc = r1 * (s0 * c_ - b_ * b_) / det
    return (a_, b_, c_), (pa, pb, pc), (pa / r0, pb / r1, pb / r0, pc / r1)


def _fuse(
    cov: Cov2, dt: float, sigma: float, r0: float, r1: float, e0: V3, e1: V3, restart_nis: float
) -> tuple[Cov2, V3, V3, float] | tuple[None, None, None, float]:
    """Correct one block from its innovations ``e0``, ``e1`` (3 axes each).

    Returns the posterior covariance, the corrections of both components and the
    normalised innovation squared; ``None`` corrections when the innovation test
    failed (the caller restarts the block from the measurement).
    """
    prior, post, (k00, k01, k10, k11) = _kalman_block(cov, dt, sigma, r0, r1)
    a, b, c = prior
    s0, s1 = a + r0, c + r1
    e00 = e0[0] * e0[0] + e0[1] * e0[1] + e0[2] * e0[2]
    e01 = e0[0] * e1[0] + e0[1] * e1[1] + e0[2] * e1[2]
    e11 = e1[0] * e1[0] + e1[1] * e1[1] + e1[2] * e1[2]
    nis = (s1 * e00 - 2.0 * b * e01 + s0 * e11) / (s0 * s1 - b * b)
    if not nis <= restart_nis:
        return None, None, None, nis
    d0 = [k00 * e0[i] + k01 * e1[i] for i in range(3)]
    d1 = [k10 * e0[i] + k11 * e1[i] for i in range(3)]
    return post, d0, d1, nis


def _mv(m: tuple[tuple[float, ...], ...], v: V3) -> V3:
    return [r[0] * v[0] + r[1] * v[1] + r[2] * v[2] for r in m]


def _cross(a: V3, b: V3) -> V3:
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


# ---------------------------------------------------------------------------
# Quaternion helpers (scalar fast paths; cobot.so3 has no exp/log map)
# ---------------------------------------------------------------------------


def _qmul(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float, float]:
    """Hamilton product of two float 4-tuples (the single-quaternion case of
    :func:`cobot.so3.quat_mul`, which is vectorised and ~30x slower on one)."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return (
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    )


def _qexp(x: float, y: float, z: float) -> tuple[float, float, float, float]:
    """Unit quaternion of the rotation vector ``(x, y, z)`` (rad)."""
    angle = math.sqrt(x * x + y * y + z * z)
    if angle < 1e-8:  # series: sin(a/2)/a = 1/2 - a^2/48
        s = 0.5 - angle * angle / 48.0
        return (1.0 - angle * angle / 8.0, s * x, s * y, s * z)
    s = math.sin(0.5 * angle) / angle
    return (math.cos(0.5 * angle), s * x, s * y, s * z)


def _qlog(q: tuple[float, ...]) -> tuple[float, float, float]:
    """Rotation vector (rad, angle in [0, pi]) of a unit quaternion, either sign."""
    w, x, y, z = q
    if w < 0.0:  # the short way round: q and -q are the same rotation
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(x * x + y * y + z * z)
    if n < 1e-8:
        s = 2.0 / w if w > 0.0 else 2.0
        return (s * x, s * y, s * z)
    s = 2.0 * math.atan2(n, w) / n
    return (s * x, s * y, s * z)


def _qnormalize(q: tuple[float, ...]) -> tuple[float, float, float, float]:
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return (w / n, x / n, y / n, z / n)


# ---------------------------------------------------------------------------
# The estimator
# ---------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class EstimatorState:
    """The estimate after an update, with the filter's memory.

    Attributes
    ----------
    state : the estimated :class:`RigidBodyState`.
    translation_cov : per-axis posterior covariance of ``(p, v)``,
        ``(m^2, m^2/s, m^2/s^2)`` as ``(P00, P01, P11)``; shared by the world axes.
    attitude_cov : the same for ``(theta, omega)`` per body axis, rad and rad/s.
    nis : the last update's normalised innovation squared of the translation and
        attitude blocks (each chi-square with 6 dof when the model holds).
    restarts : how many times a block was restarted by the innovation test.
    updates : measurements fused so far (the initial one included).
    """

    state: RigidBodyState
    translation_cov: Cov2
    attitude_cov: Cov2
    nis: tuple[float, float] = (0.0, 0.0)
    restarts: int = 0
    updates: int = 1

    @staticmethod
    def from_measurement(measurement: RigidBodyState, params: EstimatorParams) -> EstimatorState:
        """The estimate from a first measurement alone (its covariance is the sensors')."""
        if not isinstance(measurement, RigidBodyState):
            raise ValueError(
                f"measurement must be a RigidBodyState, got {type(measurement).__name__}"
            )
        _state_lists(measurement, "measurement")
        rt, ra = params.translation_variances, params.attitude_variances
        return EstimatorState(measurement, (rt[0], 0.0, rt[1]), (ra[0], 0.0, ra[1]))


MatT = tuple[tuple[float, ...], ...]


def _mass_terms(mass: MassProperties) -> tuple[float, MatT, MatT, V3 | None]:
    """Mass, inertia, its inverse and the centre of mass (None at the origin), as floats."""
    try:
        return _mass_terms_cached(mass)
    except TypeError:  # unhashable fields (e.g. lists from a decoded message)
        return _mass_terms_cached.__wrapped__(mass)


@functools.lru_cache(maxsize=32)
def _mass_terms_cached(mass: MassProperties) -> tuple[float, MatT, MatT, V3 | None]:
    j = mass.inertia
    j_inv = np.linalg.inv(j)
    c = mass.com.tolist()
    rows = lambda m: tuple(tuple(r) for r in m.tolist())  # noqa: E731
    return mass.mass_kg, rows(j), rows(j_inv), (c if any(c) else None)


def _dt(dt_s: object, allow_zero: bool = False) -> float:
    if isinstance(dt_s, bool) or not isinstance(dt_s, (int, float, np.floating)):
        raise ValueError(f"dt_s must be a number, got {dt_s!r}")
    dt = float(dt_s)
    if not (math.isfinite(dt) and (dt > 0.0 or (allow_zero and dt == 0.0))):
        raise ValueError(f"dt_s must be finite and {'>=' if allow_zero else '>'} 0, got {dt_s!r}")
    return dt


_FIELDS = (("position_m", 3), ("velocity_m_s", 3), ("quat_wxyz", 4), ("omega_rad_s", 3))


def _state_lists(s: RigidBodyState, what: str) -> tuple[V3, V3, list[float], V3]:
    """The four fields of a state as float lists, checked (shape, finite, non-zero q).

    RigidBodyState validates on construction, but its arrays stay writable.
    """
    out = []
    for name, n in _FIELDS:
        a = getattr(s, name)
        if not isinstance(a, np.ndarray) or a.shape != (n,):
            shape = getattr(a, "shape", None)
            raise ValueError(f"{what}.{name} must be a ({n},) array, got shape {shape}")
        out.append(a.tolist())
    p, v, q, w = out
    if not math.isfinite(sum(p) + sum(v) + sum(q) + sum(w)):  # one test, then the culprit
        for (name, _), vals in zip(_FIELDS, out, strict=True):
            if not all(map(math.isfinite, vals)):
                raise ValueError(f"{what}.{name} must be finite, got {vals}")
    if not any(q):
        raise ValueError(f"{what}.quat_wxyz must be non-zero")
    return p, v, q, w


def _wrench(w: ArrayLike | None) -> Array | None:
    if w is None:
        return None
    try:
        a = np.asarray(w, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"applied_wrench_body must be 6 numbers, got {w!r}") from None
    if a.shape != (6,):
        raise ValueError(f"applied_wrench_body must have shape (6,), got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"applied_wrench_body must be finite, got {a.tolist()}")
    return a


def estimator_update(
    x: EstimatorState,
    measurement: RigidBodyState,
    applied_wrench_body: ArrayLike | None,
    mass: MassProperties,
    params: EstimatorParams,
    dt_s: float,
) -> EstimatorState:
    """Predict over ``dt_s`` with the applied wrench, then correct with a measurement.

    Parameters
    ----------
    x : the estimate at the previous update.
    measurement : the sensors' reading now (world position m and velocity m/s,
        body-to-world quaternion ``(w, x, y, z)`` of either sign, body-frame
        angular velocity rad/s).
    applied_wrench_body : (6,) ``[F; M]`` in N and N m, body frame, about the
        centre of mass, held since the previous update (the allocator's
        achieved wrench); None for none known (coasting: zero force and torque).
    mass : the body's mass properties (a stack's when docked).
    params : EstimatorParams
    dt_s : time since the previous update, s (>= 0; 0 fuses a second, independent
        measurement of the same instant).

    Returns
    -------
    EstimatorState : the new estimate. With every std zero its ``state`` is
    ``measurement`` itself.

    Raises
    ------
    ValueError naming the bad input: a non-finite or mis-shaped measurement
    field or wrench, a negative or non-finite ``dt_s``, wrong argument types.
    """
    if not isinstance(x, EstimatorState):
        raise ValueError(f"x must be an EstimatorState, got {type(x).__name__}")
    if not isinstance(measurement, RigidBodyState):
        raise ValueError(f"measurement must be a RigidBodyState, got {type(measurement).__name__}")
    if not isinstance(mass, MassProperties):
        raise ValueError(f"mass must be a MassProperties, got {type(mass).__name__}")
    if not isinstance(params, EstimatorParams):
        raise ValueError(f"params must be an EstimatorParams, got {type(params).__name__}")
    dt = _dt(dt_s, allow_zero=True)
    pm, vm, qm, wm = _state_lists(measurement, "measurement")
    wrench = _wrench(applied_wrench_body)
    if params.passthrough:
        return EstimatorState(
            measurement, x.translation_cov, x.attitude_cov, (0.0, 0.0), x.restarts, x.updates + 1
        )

    m_kg, j, j_inv, com = _mass_terms(mass)
    s = x.state
    ms = measurement
    restarts = x.restarts

    # -- attitude: Euler's equation, then the multiplicative correction -------
    w0 = s.omega_rad_s.tolist()
    tau = [0.0, 0.0, 0.0] if wrench is None else wrench[3:].tolist()
    gyro = _cross(w0, _mv(j, w0))
    alpha = _mv(j_inv, [tau[0] - gyro[0], tau[1] - gyro[1], tau[2] - gyro[2]])
    w_pred = [w0[i] + alpha[i] * dt for i in range(3)]
    w_mid = [0.5 * (w0[i] + w_pred[i]) for i in range(3)]
    h = 0.5 * dt
    dq_half = _qexp(w_mid[0] * h, w_mid[1] * h, w_mid[2] * h)
    q_mid = _qmul(tuple(s.quat_wxyz.tolist()), dq_half)
    q_pred = _qmul(q_mid, dq_half)

    nis_a = 0.0
    if params.attitude_passthrough:
        q_new, w_new, att_cov = ms.quat_wxyz, ms.omega_rad_s, x.attitude_cov
    else:
        ra0, ra1 = params.attitude_variances
        conj = (q_pred[0], -q_pred[1], -q_pred[2], -q_pred[3])
        e_th = list(_qlog(_qmul(conj, tuple(qm))))
        e_w = [wm[i] - w_pred[i] for i in range(3)]
        cov, d_th, d_w, nis_a = _fuse(
            x.attitude_cov,
            dt,
            params.angular_acceleration_noise_rad_s2,
            ra0,
            ra1,
            e_th,
            e_w,
            params.restart_nis,
        )
        if cov is None or d_th is None or d_w is None:
            # restart from the reading, with the sign of the last estimate (continuity)
            flip = sum(q_pred[i] * qm[i] for i in range(4)) < 0.0
            q_new = [-c for c in qm] if flip else qm
            w_new, att_cov = wm, (ra0, 0.0, ra1)
            restarts += 1
        else:
            q_new = _qnormalize(_qmul(q_pred, _qexp(*d_th)))
            w_new = [w_pred[i] + d_w[i] for i in range(3)]
            att_cov = cov

    # -- translation: the known acceleration as input, then the correction ----
    acc_b = None if wrench is None else (wrench[:3] / m_kg).tolist()
    if com is not None:  # the origin is not the centre of mass: its acceleration differs
        l1, l2 = _cross(alpha, com), _cross(w_mid, _cross(w_mid, com))
        acc_b = [(0.0 if acc_b is None else acc_b[i]) - l1[i] - l2[i] for i in range(3)]
    if acc_b is None:
        acc_w = [0.0, 0.0, 0.0]
    else:  # the body force turns with the body: take the attitude half-way through
        acc_w = _mv(so3.quat_to_rot_floats(q_mid), acc_b)
    p0, v0 = s.position_m.tolist(), s.velocity_m_s.tolist()
    h2 = 0.5 * dt * dt
    p_pred = [p0[i] + v0[i] * dt + h2 * acc_w[i] for i in range(3)]
    v_pred = [v0[i] + dt * acc_w[i] for i in range(3)]

    nis_t = 0.0
    if params.translation_passthrough:
        p_new, v_new, tr_cov = ms.position_m, ms.velocity_m_s, x.translation_cov
    else:
        rt0, rt1 = params.translation_variances
        e_p = [pm[i] - p_pred[i] for i in range(3)]
        e_v = [vm[i] - v_pred[i] for i in range(3)]
        cov, d_p, d_v, nis_t = _fuse(
            x.translation_cov,
            dt,
            params.acceleration_noise_m_s2,
            rt0,
            rt1,
            e_p,
            e_v,
            params.restart_nis,
        )
        if cov is None or d_p is None or d_v is None:
            p_new, v_new, tr_cov = ms.position_m, ms.velocity_m_s, (rt0, 0.0, rt1)
            restarts += 1
        else:
            p_new = [p_pred[i] + d_p[i] for i in range(3)]
            v_new = [v_pred[i] + d_v[i] for i in range(3)]
            tr_cov = cov

    # Finite by construction from checked inputs: built without re-validation, the
    # quaternion normalised as RigidBodyState would.
    qw, qx, qy, qz = q_new.tolist() if isinstance(q_new, np.ndarray) else q_new
    qn = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    return EstimatorState(
        _trusted_state(
            np.array(p_new),
            np.array(v_new),
            np.array((qw / qn, qx / qn, qy / qn, qz / qn)),
            np.array(w_new),
        ),
        tr_cov,
        att_cov,
        (nis_t, nis_a),
        restarts,
        x.updates + 1,
    )


class StateEstimator:
    """The estimator with its memory: the thin stateful shell around :func:`estimator_update`.

    Parameters
    ----------
    mass : the body's mass properties (change with :meth:`set_mass` after docking).
    params : EstimatorParams
    """

    def __init__(self, mass: MassProperties, params: EstimatorParams) -> None:
        if not isinstance(params, EstimatorParams):
            raise ValueError(f"params must be an EstimatorParams, got {type(params).__name__}")
        self.params = params
        self.set_mass(mass)
        self._x: EstimatorState | None = None
        self._t_s: float | None = None

    def set_mass(self, mass: MassProperties) -> None:
        """Use these mass properties from the next update on (e.g. a stack's)."""
        if not isinstance(mass, MassProperties):
            raise ValueError(f"mass must be a MassProperties, got {type(mass).__name__}")
        self.mass = mass

    @property
    def estimate(self) -> EstimatorState | None:
        """The filter's last :class:`EstimatorState` (None before the first update)."""
        return self._x

    @property
    def state(self) -> RigidBodyState | None:
        """The last estimated state (None before the first update)."""
        return None if self._x is None else self._x.state

    def reset(self, state: RigidBodyState | None = None, t_s: float | None = None) -> None:
        """Forget the past: start again from ``state`` (with the sensors' covariance)
        at time ``t_s``, or, with no state, from the next measurement."""
        if state is None:
            self._x, self._t_s = None, None
            return
        self._x = EstimatorState.from_measurement(state, self.params)
        self._t_s = None if t_s is None else _time(t_s)

    def update(
        self, t_s: float, measurement: RigidBodyState, applied_wrench: ArrayLike | None = None
    ) -> RigidBodyState:
        """Fuse the measurement taken at ``t_s``; returns the estimated state.

        ``applied_wrench`` is the (6,) body wrench held since the previous update
        (the last achieved wrench), or None. The first update (or the first after
        :meth:`reset` without a time) takes the measurement as the estimate.

        Raises
        ------
        ValueError if ``t_s`` is not finite or not after the previous update's time,
        or as :func:`estimator_update` does.
        """
        t = _time(t_s)
        if self._x is None:
            self._x = EstimatorState.from_measurement(measurement, self.params)
            self._t_s = t
            return self._x.state
        if self._t_s is None:  # reset to a state of unknown time: taken as of now
            self._t_s = t
            self._x = estimator_update(self._x, measurement, None, self.mass, self.params, 0.0)
            return self._x.state
        if t <= self._t_s:
            raise ValueError(f"t_s must increase: got {t_s!r} after {self._t_s!r}")
        self._x = estimator_update(
            self._x, measurement, applied_wrench, self.mass, self.params, t - self._t_s
        )
        self._t_s = t
        return self._x.state


def _time(t_s: object) -> float:
    if isinstance(t_s, bool) or not isinstance(t_s, (int, float, np.floating)):
        raise ValueError(f"t_s must be a number, got {t_s!r}")
    t = float(t_s)
    if not math.isfinite(t):
        raise ValueError(f"t_s must be finite, got {t_s!r}")
    return t


__all__ = [
    "EstimatorParams",
    "EstimatorState",
    "StateEstimator",
    "SteadyState",
    "estimator_update",
    "steady_state",
]
