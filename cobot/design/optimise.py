"""Local minimax solver for the epigraph problems, and a batched screening descent.

Every problem of Sec. IV is a minimax over the twelve smooth functions
``f = (p_1..p_6, q_1..q_6)`` of ``phi`` in the box ``|phi_i| <= phi_max``:

* shadow minimum of p (eq. minp): minimise ``max_i p_i``;
* shadow minimum of q (eq. minq): minimise ``max_i q_i``;
* NBI(lambda) (eq. nbi): minimise ``max(max_i (p_i - P)/a_p, max_i (q_i - Q)/a_q)``.

:class:`Minimax` states one such problem; :func:`solve_local` solves it in
the paper's epigraph form, ``min s  s.t.  scale_k (f_k - offset_k) <= s``,
with SciPy's SLSQP and the analytic Jacobians of
:meth:`~cobot.design.problem.SpinLayout.objectives_and_jacobians`;
:func:`screen` moves many starts at once by a cheap descent so that only the
promising ones are handed to SLSQP.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize

from cobot.design.problem import SpinLayout

Array = NDArray[np.float64]

#: Iteration cap of one SLSQP run; converged runs need 10-60.
MAX_ITERATIONS = 150
#: SLSQP's tolerance on the epigraph variable (scaled units of the problem).
FTOL = 1e-10
#: Tighter tolerance for the final polish of the shadow minimisers: p is flat to
#: second order there, so the angles are only known to ~sqrt(ftol).
FTOL_FINE = 1e-14


@dataclass(frozen=True, eq=False)
class Minimax:
    """``min over phi of max_{k: scale_k > 0} scale_k (f_k - offset_k)``.

    ``f = (p_1..p_6, q_1..q_6)``; both arrays have 12 entries and a zero
    scale leaves ``f_k`` out.
    """

    scale: Array
    offset: Array

    @staticmethod
    def of_blocks(
        p_scale: float = 0.0, p_offset: float = 0.0, q_scale: float = 0.0, q_offset: float = 0.0
    ) -> Minimax:
        """The usual case: one scale and offset for each of the p and q blocks."""
        six = np.ones(6)
        return Minimax(np.r_[p_scale * six, q_scale * six], np.r_[p_offset * six, q_offset * six])

    def __post_init__(self) -> None:
        for name in ("scale", "offset"):
            arr = np.asarray(getattr(self, name), dtype=float)
            if arr.shape != (12,) or not np.all(np.isfinite(arr)):
                raise ValueError(f"Minimax.{name} must be 12 finite numbers, got {arr!r}")
            object.__setattr__(self, name, arr)
        if np.any(self.scale < 0) or not np.any(self.scale > 0):
            raise ValueError("Minimax.scale must be >= 0 with at least one entry > 0")

    def value(self, f: Array) -> Array:
        """Objective ``max_k scale_k (f_k - offset_k)`` of (..., 12) values."""
        obj = self.scale > 0
        return np.max(self.scale[obj] * (f[..., obj] - self.offset[obj]), axis=-1)


@dataclass(frozen=True)
class LocalResult:
    """The end point of one local run."""

    phi_rad: Array  # (6,)
    value: float  # objective at phi_rad
    p: Array  # (6,) p_i at phi_rad
    q: Array  # (6,) q_i at phi_rad
    iterations: int
    status: int  # SLSQP exit mode (0: converged)


def solve_local(
    layout: SpinLayout, spec: Minimax, phi0_rad: Array, ftol: float = FTOL
) -> LocalResult:
    """One SLSQP run of the epigraph form of ``spec`` from ``phi0_rad`` (shape (6,)).

    Variables ``z = (phi, s)``; minimise ``s`` subject to
    ``s - scale_k (f_k(phi) - offset_k) >= 0`` and the box on ``phi``. Never
    raises on a bad start: the better of the start and the (clipped) end
    point is returned, evaluated exactly.
    """
    lim = layout.problem.phi_max_rad
    obj = np.flatnonzero(spec.scale > 0)
    scale, offset = spec.scale[obj], spec.offset[obj]
    out_c = np.zeros(len(obj))
    out_j = np.zeros((len(obj), 7))
    out_j[:, 6] = 1.0
    f = np.zeros(12)
    jf = np.zeros((12, 6))
    last = [b""]

    def evaluate(phi: Array) -> None:
        key = phi.tobytes()
        if last[0] != key:  # SLSQP asks for values and Jacobian at the same point
            p, q, dp, dq = layout.objectives_and_jacobians(phi)
            f[:6], f[6:] = p, q
            jf[:6], jf[6:] = dp, dq
            last[0] = key

    def fun(z: Array) -> Array:
        evaluate(z[:6])
        np.subtract(f[obj], offset, out=out_c)
        np.multiply(out_c, -scale, out=out_c)
        np.add(out_c, z[6], out=out_c)
        return out_c

    def jac(z: Array) -> Array:
        evaluate(z[:6])
        out_j[:, :6] = -scale[:, None] * jf[obj]
        return out_j

    phi0 = np.clip(np.asarray(phi0_rad, dtype=float), -lim, lim)
    evaluate(phi0)
    f0 = f.copy()
    grad = np.zeros(7)
    grad[6] = 1.0
    res = minimize(
        lambda z: z[6],
        np.r_[phi0, float(spec.value(f0))],
        jac=lambda z: grad,
        method="SLSQP",
        bounds=[(-lim, lim)] * 6 + [(None, None)],
        constraints=[{"type": "ineq", "fun": fun, "jac": jac}],
        options={"maxiter": MAX_ITERATIONS, "ftol": ftol},
    )
    phi = np.clip(res.x[:6], -lim, lim)
    evaluate(phi)
    f1 = f.copy()
    if spec.value(f1) > spec.value(f0):  # a failed run can end worse than it began
        phi, f1 = phi0, f0
    return LocalResult(
        phi, float(spec.value(f1)), f1[:6].copy(), f1[6:].copy(), int(res.nit), int(res.status)
    )


#: Sharpness of the smoothed maximum used by :func:`screen` (relative to the spread).
SCREEN_SHARPNESS = 30.0


def screen(
    layout: SpinLayout,
    spec: Minimax | Sequence[Minimax],
    starts_rad: Array,
    iterations: int = 40,
) -> tuple[Array, Array]:
    """Cheap batched descent from many starts at once, to pick which to polish.

    All starts move together (one stacked evaluation of ``A^-1`` and its
    Jacobian per iteration) by projected gradient steps on a smoothed
    maximum, ``m + log(sum_k exp(beta (g_k - m))) / beta`` with
    ``beta = SCREEN_SHARPNESS / (max_k g_k - mean_k g_k)``, so the smoothing
    scales with each start's own spread. Each start keeps its own step
    length: x1.5 after a step that lowers its smoothed value, x0.4 and no
    move otherwise. Constraint rows of ``spec`` are ignored.

    Parameters
    ----------
    layout : the spin pattern's layout.
    spec : one minimax problem, or S of them (same objective rows, e.g. the
        NBI problems of S lambdas) to screen in one batch; only their
        objective rows are used.
    starts_rad : (N, 6) start angles in radians, or (S, N, 6) for S problems.
    iterations : descent steps.

    Returns
    -------
    phi (..., N, 6) end points and their exact objective values (..., N).
    """
    specs = [spec] if isinstance(spec, Minimax) else list(spec)
    lim = layout.problem.phi_max_rad
    obj = np.flatnonzero(specs[0].scale > 0)
    if any(not np.array_equal(np.flatnonzero(s.scale > 0), obj) for s in specs):
        raise ValueError("screen: every problem must have the same objective rows")
    starts = np.asarray(starts_rad, dtype=float)
    shape = starts.shape
    x = np.clip(starts.reshape(len(specs), -1, 6), -lim, lim)
    n_per = x.shape[1]
    scale = np.repeat(np.array([s.scale[obj] for s in specs]), n_per, axis=0)
    offset = np.repeat(np.array([s.offset[obj] for s in specs]), n_per, axis=0)
    x = x.reshape(-1, 6)

    def evaluate(phi: Array) -> tuple[Array, Array]:
        p, q, dp, dq = layout.objectives_and_jacobians(phi)
        g = scale * (np.concatenate([p, q], axis=-1)[:, obj] - offset)
        jg = scale[:, :, None] * np.concatenate([dp, dq], axis=-2)[:, obj]
        return g, jg

    def smoothed(g: Array, beta: Array) -> tuple[Array, Array]:
        m = g.max(axis=-1, keepdims=True)
        e = np.exp(beta * (g - m))
        s = e.sum(axis=-1, keepdims=True)
        return m[:, 0] + np.log(s[:, 0]) / beta[:, 0], e / s

    g, jg = evaluate(x)
    step = np.full(len(x), 0.05)
    for _ in range(iterations):
        spread = g.max(axis=-1) - g.mean(axis=-1)
        beta = (SCREEN_SHARPNESS / np.maximum(spread, 1e-12))[:, None]
        value, weight = smoothed(g, beta)
        grad = np.einsum("nk,nkj->nj", weight, jg)
        norm = np.linalg.norm(grad, axis=-1)
        move = step / np.maximum(norm, 1e-300)
        x_new = np.clip(x - move[:, None] * grad, -lim, lim)
        g_new, jg_new = evaluate(x_new)
        value_new, _ = smoothed(g_new, beta)
        ok = value_new < value
        x = np.where(ok[:, None], x_new, x)
        g = np.where(ok[:, None], g_new, g)
        jg = np.where(ok[:, None, None], jg_new, jg)
        step = np.where(ok, step * 1.5, step * 0.4)
    return x.reshape(shape), g.max(axis=-1).reshape(shape[:-1])
