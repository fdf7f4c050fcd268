"""Rotor fault detection and isolation from the robot's own data (pure core).

A rotor ``i`` that misbehaves adds to the body wrench ``A u`` a term
``a_i delta_i`` with ``delta_i = alpha u_i + beta`` (the rotor's column
``a_i`` of the actuation matrix times its deviation from the command):

- stuck at zero: ``alpha = -1, beta = 0``;
- stuck at a command ``c``: ``alpha = -1, beta = c``;
- thrust scaled by ``s``: ``alpha = s - 1, beta = 0``.

The detector needs no hint from the simulator. Over a sliding window of
``window_s`` it compares what the sensors measured with what the commands
predict, through the rigid-body model the controller uses (no gravity)::

    v_k     = v_0 + (dt / m) sum_{j<k} R_j (A_F u_j + a_F,i delta_ij)
    omega_k = omega_0 + dt J^-1 sum_{j<k} (A_M u_j - omega_j x J omega_j + a_M,i delta_ij)

with ``v`` the measured world velocity, ``omega`` the measured body rate and
``R`` the estimator's attitude. Under "no fault" the residual is the
sensors' white noise around two unknown offsets ``(v_0, omega_0)``; under
"rotor i" two more unknowns ``(alpha, beta)`` enter linearly. Each
hypothesis is a weighted linear least-squares fit (weights ``1 / std^2`` of
the velocity and gyro noise) and the generalised likelihood-ratio statistic
``L_i = RSS_0 - RSS_i`` is chi-square with 2 degrees of freedom when no
rotor is faulty. A rotor is declared failed when, for ``confirm_s``:

- ``L_i`` of the best rotor exceeds ``threshold`` (default 60: a false alarm
  probability of ``6 exp(-30)``, about 1e-12, per evaluation under the model);
- it explains the data (``RSS_i / dof <= max_fit_ratio``): a bump, a docking
  jolt or any disturbance that is not shaped like one rotor's command history
  leaves a large residual whatever rotor is blamed, and is no fault;
- it is isolated: ``L_i - L_j >= isolation_margin`` for every other rotor
  (the blamed rotor explains the data better than any other by a margin of
  the same chi-square scale; opposite rotors of the hexarotor push almost the
  same force, so a ratio of the two would not separate them);
- it matters: the fitted deviation ``|delta_i|`` reaches ``min_deviation``
  (in command units) somewhere in the window, i.e. a real loss of thrust.

A rotor whose command stays near zero (a microgravity hold needs almost no
thrust) cannot be told from a healthy one, and a stuck-at-zero fault there is
harmless: detection comes with the first manoeuvre that commands it. With the
paper's noise (2 cm/s, 1 deg/s) and a 1 s window a stuck rotor under a
manoeuvre at half the force budget is found in 0.3-0.6 s (tests).

Motor lag is modelled when the world has one (``motor_time_constant_s``):
the detector feeds the commands through the same first-order lag.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

_FLOOR_STD = 1e-3  # a noise-free world still has rounding: keep weights finite


@dataclass(frozen=True)
class RotorFaultParams:
    """Detector settings (units in the names).

    velocity_std_m_s, omega_std_rad_s : the sensors' white-noise stds per axis
        (the estimator's noise figures); floored at 1e-3.
    window_s : length of the sliding window fitted at each evaluation.
    evaluate_every : evaluate every this many samples (ticks).
    threshold : likelihood-ratio threshold (chi-square, 2 degrees of freedom).
    isolation_margin : the best rotor's ratio must exceed every other's by this much.
    max_fit_ratio : the blamed rotor's fit must leave at most this residual per
        degree of freedom (1 is pure noise).
    min_deviation : smallest peak ``|delta_i|`` (command units) that counts as a fault.
    confirm_s : the same rotor must be diagnosed for this long before it is declared.
    motor_time_constant_s : the motors' first-order lag (None: none).
    """

    velocity_std_m_s: float = 0.02
    omega_std_rad_s: float = math.radians(1.0)
    window_s: float = 0.8
    evaluate_every: int = 10
    threshold: float = 60.0
    isolation_margin: float = 30.0
    max_fit_ratio: float = 1.5
    min_deviation: float = 0.1
    confirm_s: float = 0.3
    motor_time_constant_s: float | None = None

    def __post_init__(self) -> None:
        for name in (
            "velocity_std_m_s",
            "omega_std_rad_s",
            "window_s",
            "threshold",
            "isolation_margin",
            "max_fit_ratio",
            "min_deviation",
            "confirm_s",
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"RotorFaultParams.{name} must be a finite number, got {v!r}")
            if v < 0 or (v == 0 and name in ("window_s", "threshold", "isolation_margin")):
                raise ValueError(f"RotorFaultParams.{name} must be > 0, got {v!r}")
        if not isinstance(self.evaluate_every, int) or self.evaluate_every < 1:
            raise ValueError(
                f"RotorFaultParams.evaluate_every must be an integer >= 1, got "
                f"{self.evaluate_every!r}"
            )
        tau = self.motor_time_constant_s
        if tau is not None and (not math.isfinite(tau) or tau <= 0):
            raise ValueError(f"RotorFaultParams.motor_time_constant_s must be > 0, got {tau!r}")


@dataclass(frozen=True)
class RotorHypothesis:
    """The fit of "rotor ``rotor`` deviates by ``alpha u + beta``" over one window."""

    rotor: int
    likelihood_ratio: float
    fit_ratio: float
    alpha: float
    beta: float
    peak_deviation: float

    @property
    def mode(self) -> str:
        """``stuck_zero``, ``stuck`` (at ``beta``) or ``scaled`` (by ``1 + alpha``)."""
        if abs(self.alpha + 1.0) < 0.25:
            return "stuck_zero" if abs(self.beta) < 0.05 else "stuck"
        return "scaled"


@dataclass(frozen=True)
class Diagnosis:
    """One evaluation: every rotor's hypothesis, the best one and the verdict.

    suspect : the rotor that passes every test at this evaluation (None: none).
    failed : rotors declared failed so far (confirmed; they stay failed).
    """

    t_s: float
    hypotheses: tuple[RotorHypothesis, ...]
    suspect: int | None
    failed: tuple[int, ...]
    null_fit_ratio: float


def _healthy_residuals(
    velocity_m_s: Array,
    omega_rad_s: Array,
    applied: Array,
    col_f: Array,
    col_m: Array,
    gyro: Array,
) -> Array:
    """The measured velocities and rates (K, 6) less the healthy model's increments
    cumulated over the samples before each (``col_f`` (K, 3, N), ``col_m`` (3, N)
    per unit command, ``gyro`` (K, 3) the gyroscopic rate change), with the offsets
    ``v_0, omega_0`` fitted (mean removed); not weighted."""
    k = velocity_m_s.shape[0]
    step = np.empty((k, 6))
    step[:, :3] = np.einsum("kin,kn->ki", col_f, applied)
    step[:, 3:] = applied @ col_m.T - gyro
    pred = np.zeros((k, 6))
    np.cumsum(step[:-1], axis=0, out=pred[1:])
    resid = np.hstack([velocity_m_s, omega_rad_s]) - pred
    resid -= resid.mean(axis=0)  # the offsets v_0, omega_0 fitted
    return resid


def _fault_bases(applied: Array, col_f: Array, col_m: Array, weights: Array) -> tuple[Array, Array]:
    """Per rotor, the bases (K, 6, N) of ``alpha`` (its command history) and of
    ``beta`` (a unit command), mean removed and weighted like the residuals."""
    k, n = applied.shape
    g = np.zeros((k, 6, n))
    e = np.zeros((k, 6, n))
    np.cumsum(col_f[:-1] * applied[:-1, None, :], axis=0, out=g[1:, :3])
    np.cumsum(col_f[:-1], axis=0, out=e[1:, :3])
    g[1:, 3:] = np.cumsum(applied[:-1], axis=0)[:, None, :] * col_m
    e[1:, 3:] = np.arange(1, k)[:, None, None] * col_m
    g -= g.mean(axis=0)
    e -= e.mean(axis=0)
    g *= weights[:, None]
    e *= weights[:, None]
    return g, e


def _fit_every_rotor(g: Array, e: Array, resid: Array) -> tuple[Array, Array, Array]:
    """``alpha``, ``beta`` (N,) of every rotor's least-squares fit of ``resid`` (K, 6)
    on its bases, and each fit's gain ``RSS_0 - RSS_i`` (N,): the 2 x 2 normal
    equations of every rotor at once, solved in closed form."""
    gg = np.einsum("kcn,kcn->n", g, g)
    ee = np.einsum("kcn,kcn->n", e, e)
    ge = np.einsum("kcn,kcn->n", g, e)
    gr = np.einsum("kcn,kc->n", g, resid)
    er = np.einsum("kcn,kc->n", e, resid)
    det = gg * ee - ge * ge
    scale = np.maximum(gg * ee, 1e-300)
    ok = det > 1e-9 * scale  # else the two bases are collinear (a constant command)
    with np.errstate(divide="ignore", invalid="ignore"):
        alpha = np.where(ok, (ee * gr - ge * er) / np.where(ok, det, 1.0), 0.0)
        beta_1 = er / np.maximum(ee, 1e-300)  # beta alone when alpha cannot be told apart
        beta = np.where(ok, (gg * er - ge * gr) / np.where(ok, det, 1.0), beta_1)
    return alpha, beta, alpha * gr + beta * er


def diagnose(
    dt_s: float,
    velocity_m_s: Array,
    omega_rad_s: Array,
    rotation: Array,
    applied: Array,
    effectiveness: Array,
    mass_kg: float,
    inertia_kg_m2: Array,
    params: RotorFaultParams,
    exclude: tuple[int, ...] = (),
) -> tuple[tuple[RotorHypothesis, ...], float, dict[int, float]]:
    """Fit every single-rotor fault hypothesis over one window (pure).

    Parameters
    ----------
    dt_s : sample period (s).
    velocity_m_s : (K, 3) measured world velocities at the samples.
    omega_rad_s : (K, 3) measured body angular velocities.
    rotation : (K, 3, 3) body-to-world attitudes (the estimator's).
    applied : (K, N) rotor commands in force over the period after each sample
        (lagged when the motors lag).
    effectiveness : (6, N) actuation matrix ``A`` (body wrench ``[F; M]`` per unit command).
    mass_kg, inertia_kg_m2 : mass and (3, 3) inertia about the centre of mass.
    params : noise figures and thresholds.
    exclude : rotors already known failed (not hypotheses; their columns still act
        with their commands, which the caller sets to what they really do).

    Returns
    -------
    The hypotheses (one per rotor not excluded), ``RSS_0 / dof`` of "no fault",
    and for each excluded rotor the correction to its assumed output (command
    units, a constant over the window: what a stuck rotor really pushes).
    """
    k = velocity_m_s.shape[0]
    a = np.asarray(effectiveness, float)
    n = a.shape[1]
    inv_j = np.linalg.inv(inertia_kg_m2)
    w_v = 1.0 / max(params.velocity_std_m_s, _FLOOR_STD)
    w_w = 1.0 / max(params.omega_std_rad_s, _FLOOR_STD)
    weights = np.array([w_v] * 3 + [w_w] * 3)
    # each rotor's force column in the world at every sample, per unit command
    col_f = np.einsum("kij,jn->kin", rotation, a[:3]) * (dt_s / mass_kg)  # (K, 3, N)
    col_m = (inv_j @ a[3:]) * dt_s  # (3, N): body rate change per unit command
    gyro = _cross_rows(omega_rad_s, omega_rad_s @ inertia_kg_m2.T) @ inv_j.T * dt_s
    resid = _healthy_residuals(velocity_m_s, omega_rad_s, applied, col_f, col_m, gyro)
    resid *= weights
    dof0 = max(6 * k - 6, 1)
    g, e = _fault_bases(applied, col_f, col_m, weights)
    corrections: dict[int, float] = {}
    if exclude:  # the known-failed rotors' outputs, refitted jointly first
        b_ex = e[:, :, list(exclude)].reshape(6 * k, len(exclude))
        c_ex, *_ = np.linalg.lstsq(b_ex, resid.reshape(-1), rcond=1e-9)
        corrections = {i: float(c) for i, c in zip(exclude, c_ex, strict=True)}
        resid = resid - (b_ex @ c_ex).reshape(k, 6)
    rss0 = float(np.sum(resid * resid))
    alpha, beta, gain = _fit_every_rotor(g, e, resid)
    peak = np.max(np.abs(alpha[None, :] * applied + beta[None, :]), axis=0) if k else np.zeros(n)
    out = tuple(
        RotorHypothesis(
            rotor=i,
            likelihood_ratio=float(gain[i]),
            fit_ratio=(rss0 - float(gain[i])) / max(dof0 - 2, 1),
            alpha=float(alpha[i]),
            beta=float(beta[i]),
            peak_deviation=float(peak[i]),
        )
        for i in range(n)
        if i not in exclude
    )
    return out, rss0 / dof0, corrections


def _cross_rows(a: Array, b: Array) -> Array:
    """Row-wise cross products of two (K, 3) arrays: ``np.cross``'s formula (the same
    floats) without its axis handling, which costs more than the products at K = 40."""
    out = np.empty_like(a)
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    np.subtract(a1 * b2, a2 * b1, out=out[:, 0])
    np.subtract(a2 * b0, a0 * b2, out=out[:, 1])
    np.subtract(a0 * b1, a1 * b0, out=out[:, 2])
    return out


def judge(hypotheses: tuple[RotorHypothesis, ...], params: RotorFaultParams) -> int | None:
    """The rotor that passes every test of the module docstring, or None (pure)."""
    if not hypotheses:
        return None
    ranked = sorted(hypotheses, key=lambda h: -h.likelihood_ratio)
    best = ranked[0]
    if best.likelihood_ratio < params.threshold:
        return None
    if best.fit_ratio > params.max_fit_ratio:
        return None
    if best.peak_deviation < params.min_deviation:
        return None
    if len(ranked) > 1 and best.likelihood_ratio - ranked[1].likelihood_ratio < (
        params.isolation_margin
    ):
        return None
    return best.rotor


class _Ring:
    """The last ``size`` samples in preallocated arrays (oldest first on read)."""

    def __init__(self, size: int, n_rotors: int) -> None:
        self.size = size
        self.v = np.zeros((size, 3))
        self.w = np.zeros((size, 3))
        self.r = np.zeros((size, 3, 3))
        self.u = np.zeros((size, n_rotors))
        self.count = 0  # samples held, up to size
        self.head = 0  # where the next sample goes

    def clear(self) -> None:
        self.count = 0
        self.head = 0

    def push(self, v: Array, w: Array, r: Array, u: Array) -> None:
        h = self.head
        self.v[h], self.w[h], self.r[h], self.u[h] = v, w, r, u
        self.head = (h + 1) % self.size
        self.count = min(self.count + 1, self.size)

    def ordered(self, a: Array) -> Array:
        """A copy of the samples held, oldest first."""
        if self.count < self.size:
            return a[: self.count].copy()
        h = self.head  # np.roll's result, without its general-axis overhead (hot path)
        return np.concatenate((a[h:], a[:h]))


class RotorFaultDetector:
    """Feeds :func:`diagnose` a sliding window and confirms its verdicts.

    Parameters
    ----------
    effectiveness : (6, N) actuation matrix of the body flown.
    mass_kg, inertia_kg_m2 : its mass and (3, 3) inertia about the centre of mass.
    dt_s : control period (s).
    params : detector settings.
    """

    def __init__(
        self,
        effectiveness: ArrayLike,
        mass_kg: float,
        inertia_kg_m2: ArrayLike,
        dt_s: float,
        params: RotorFaultParams | None = None,
    ) -> None:
        a = np.asarray(effectiveness, float)
        if a.ndim != 2 or a.shape[0] != 6 or not np.all(np.isfinite(a)):
            raise ValueError(f"effectiveness must be a finite 6 x N matrix, got shape {a.shape}")
        if not (math.isfinite(mass_kg) and mass_kg > 0):
            raise ValueError(f"mass_kg must be > 0, got {mass_kg!r}")
        j = np.asarray(inertia_kg_m2, float)
        if j.shape != (3, 3) or not np.all(np.isfinite(j)):
            raise ValueError("inertia_kg_m2 must be a finite 3 x 3 matrix")
        if not (math.isfinite(dt_s) and dt_s > 0):
            raise ValueError(f"dt_s must be > 0, got {dt_s!r}")
        self._a = a
        self._m = float(mass_kg)
        self._j = j
        self._dt = float(dt_s)
        self._p = params or RotorFaultParams()
        self._n_window = max(int(round(self._p.window_s / self._dt)), 10)
        self._win = _Ring(self._n_window, a.shape[1])
        self._lagged: Array | None = None
        self._count = 0
        self._suspect: int | None = None
        self._suspect_since: float | None = None
        self._failed: dict[int, tuple[float, RotorHypothesis]] = {}
        self._output: dict[int, float] = {}
        self.last: Diagnosis | None = None

    @property
    def params(self) -> RotorFaultParams:
        return self._p

    @property
    def failed(self) -> tuple[int, ...]:
        """Rotors declared failed, in index order."""
        return tuple(sorted(self._failed))

    @property
    def outputs(self) -> dict[int, float]:
        """What each failed rotor is estimated to push (command units): 0 for a
        dead rotor, ``c`` for one stuck at ``c``. The agent commands a failed rotor
        0 and subtracts ``a_i c`` from the wrench it asks of the others."""
        return dict(self._output)

    def detection(self, rotor: int) -> tuple[float, RotorHypothesis] | None:
        """When ``rotor`` was declared failed and the fit that confirmed it."""
        return self._failed.get(rotor)

    def reset(self) -> None:
        """Forget the window (after a coupling, a restart or a jolt); failures stay."""
        self._win.clear()
        self._lagged = None
        self._suspect = None
        self._suspect_since = None

    def update(
        self,
        t_s: float,
        velocity_m_s: ArrayLike,
        omega_rad_s: ArrayLike,
        rotation: ArrayLike,
        commands: ArrayLike,
    ) -> Diagnosis | None:
        """Add one sample: the measured twist at ``t_s``, the attitude, and the
        rotor commands sent for the period that starts now. Returns the
        diagnosis when it evaluated (every ``evaluate_every`` samples), else None."""
        u = np.asarray(commands, float).reshape(-1)
        if u.shape != (self._a.shape[1],):
            raise ValueError(f"commands must be {self._a.shape[1]} numbers, got {u.shape}")
        u = np.minimum(np.maximum(u, -1.0), 1.0)  # the world clips |u| <= 1 (np.clip: slower)
        tau = self._p.motor_time_constant_s
        if tau is not None:
            g = 1.0 - math.exp(-self._dt / tau)
            prev = u if self._lagged is None else self._lagged
            self._lagged = prev + g * (u - prev)
            u = self._lagged
        w = self._win
        w.push(
            np.asarray(velocity_m_s, float).reshape(3),
            np.asarray(omega_rad_s, float).reshape(3),
            np.asarray(rotation, float).reshape(3, 3),
            u,
        )
        self._count += 1
        if w.count < self._n_window or self._count % self._p.evaluate_every:
            return None
        applied = w.ordered(w.u)
        for i, c in self._output.items():
            applied[:, i] = c  # a failed rotor pushes what it pushes, whatever it is told
        hyps, null_ratio, corrections = diagnose(
            self._dt,
            w.ordered(w.v),
            w.ordered(w.w),
            w.ordered(w.r),
            applied,
            self._a,
            self._m,
            self._j,
            self._p,
            exclude=tuple(self._failed),
        )
        for i, c in corrections.items():
            self._output[i] = float(np.clip(self._output[i] + c, -1.0, 1.0))
        suspect = judge(hyps, self._p)
        if suspect != self._suspect:
            self._suspect, self._suspect_since = suspect, float(t_s)
        if (
            suspect is not None
            and self._suspect_since is not None
            and t_s - self._suspect_since >= self._p.confirm_s - 1e-9
        ):
            hyp = next(h for h in hyps if h.rotor == suspect)
            self._failed[suspect] = (float(t_s), hyp)
            self._output[suspect] = 0.0  # refitted from the next windows on
            self.reset()  # the window saw the fault: start afresh without it
        self.last = Diagnosis(float(t_s), hyps, suspect, self.failed, null_ratio)
        return self.last
