"""Control allocation: a body wrench ``[F; M]`` -> bounded rotor commands.

The rotors map commands to wrench through the effectiveness (actuation)
matrix, ``[F; M] = A u`` (see :mod:`cobot.vehicle`), with ``|u_i| <= l_i``
(``l_i = 1`` for the normalised commands of :mod:`cobot.conventions`). The set
of wrenches the rotors can make is the zonotope ``Z = A [-l, l]^N``.
"Effort" is ``sum (u_i / l_i)^2``, the squared norm of the normalised
commands (``sum u_i^2`` when the limits are equal).

Every strategy first tries the minimum-norm solution ``u = A^+ w`` (one cached
matrix-vector product, about 2 us). It is returned unchanged whenever it is
within bounds: for a square ``A`` it is the exact inverse, for redundant rotors
the least-effort allocation. Otherwise, with ``w`` outside ``Z`` or (redundant
rotors only) inside ``Z`` but beyond the reach of ``A^+``:

``"preserve_direction"`` (default)
    The largest ``s <= 1`` with ``s w`` in ``Z``, then the least-effort ``u``
    for ``s w``. The wrench keeps its direction and is scaled down. ``s`` is
    exact and closed form from the cached facets ``|n_k . w| <= h_k`` of
    ``Z``: ``s = min(1, min_k h_k / |n_k . w|)`` (for a square ``A`` simply
    ``1 / max|A^-1 w|``); this is the linear programme
    ``max s, A u = s w, |u| <= 1`` solved without iterating.
``"torque_priority"``
    The torque alone first: the largest ``t <= 1`` with ``[0; t M]`` in ``Z``;
    then the largest ``f <= 1`` with ``[f F; t M]`` in ``Z`` (both closed form
    from the facets). Torque and force each keep their direction; the torque
    is exact whenever ``[0; M]`` is attainable, whatever the force asks.
``"least_squares"``
    The bounded optimum: ``min ||A u - w||`` over the box (bounded-variable
    least squares, Stark & Parker 1995), then the least effort among the
    minimisers. The achieved wrench is the Euclidean projection of ``w`` onto
    ``Z`` (unique); the norm mixes N and N m as given. This is what
    ``scipy.optimize.lsq_linear(A, w, bounds=(-1, 1))`` computes (without the
    least-effort step); ``benchmarks/allocation.py`` compares the two.
``"clip"``
    Naive per-rotor clipping of ``A^+ w``, kept only as the baseline the
    validation compares against. It changes the wrench's direction.

Commands on the boundary of ``Z``: the facets the target lies on force every
generator not in them to its bound (the sign that supports the facet); the
generators in the facet are solved for on it. The stack's facets are
degenerate (six to eight generators span a five-dimensional facet), so there
the least-effort solution on the face is computed, as in the interior, by a
semismooth Newton method on the dual of ``min ||u|| s.t. A u = b, |u| <= 1``
(``u = clip(A^T lam)``), with an exact line search.

Whatever the strategy, every call reports the achieved wrench ``A u``, the
unallocated remainder ``w - A u`` and which rotors saturated
(:class:`AllocationResult`), and ``|u_i| <= l_i`` holds exactly.

Caching: :class:`Allocator` keeps the pseudo-inverse, the facets of ``Z`` and
the reduced matrices for the current geometry (the matrix, i.e. rotor layout
and centre of mass), the working-rotor set and the limits; they are recomputed
only when one of these changes (``factorisations`` counts how often). The
active-set solver also keeps ``pinv(A[:, F])`` for each free set ``F`` it
meets (at most ``SUBSET_CACHE``), so a subproblem is one matrix-vector
product once warm.

Rank: a nominal matrix of rank < 6 is a design error and raises ``ValueError``
(``require_full_rank=True``, the default). Failed rotors are a run-time event
and never raise: their columns are dropped (command 0), and if the rank falls
below 6 (a hexarotor losing one rotor is 6 x 5, rank 5) every strategy works
in the wrench subspace the rotors still span: the part of ``w`` outside it is
reported in the remainder, and ``"preserve_direction"`` keeps the direction of
the attainable part (the projection of ``w`` on that subspace).
Above ``MAX_FACETS`` candidate facets (more than 24 rotors) the scale factors
come from a HiGHS linear programme instead (correct, not fast), and least
effort is enforced only for attainable targets.
"""

from __future__ import annotations

import itertools
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from math import comb, isfinite
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import lapack

from cobot import so3
from cobot.attainable import RANK_TOL
from cobot.attainable import facets as zonotope_facets

Array = NDArray[np.float64]
Strategy = Literal["preserve_direction", "torque_priority", "least_squares", "clip"]
STRATEGIES: tuple[str, ...] = ("preserve_direction", "torque_priority", "least_squares", "clip")

#: Above this many candidate facets (C(N, rank - 1): 42,504 for 24 rotors) the
#: facets are not enumerated and the scale factors come from a linear programme.
MAX_FACETS = 50_000
#: Relative tolerance for "on a facet" (binding) and for the saturation report.
BIND_TOL = 1e-10
SATURATION_TOL = 1e-9
#: Cached minimum-norm operators, one per free set met by the solvers.
SUBSET_CACHE = 8192
_GRAD_TOL = 1e-12
_EYE = [np.eye(m) for m in range(7)]
_EQ_TOL = 1e-13


# ---------------------------------------------------------------------------
# Small dense kernels (reduced coordinates: A is r x k, commands in [-1, 1]).
# Scalar reductions go through tolist(): ndarray.max() costs 1.5-3 us here.
# ---------------------------------------------------------------------------


def _in_box(z: Array) -> bool:
    zl = z.tolist()
    return not zl or (max(zl) <= 1.0 and min(zl) >= -1.0)


def _abs_max(z: Array) -> float:
    zl = z.tolist()
    return max(max(zl), -min(zl)) if zl else 0.0


SubSolver = Callable[[Array], tuple[Array, Array]]


def _plain_sub(a: Array) -> SubSolver:
    """Uncached minimum-norm operators ``pinv(a[:, F])`` for :func:`_bvls`."""

    def sub(free: Array) -> tuple[Array, Array]:
        idx = np.flatnonzero(free)
        return idx, np.linalg.pinv(a[:, idx], rcond=RANK_TOL)

    return sub


def _bvls(
    a: Array, b: Array, x_start: Array, max_iter: int, sub: SubSolver
) -> tuple[Array, int, bool]:
    """Bounded-variable least squares ``min ||a x - b||, -1 <= x <= 1``.

    Stark & Parker's active-set method with minimum-norm subproblems (so it
    also works with more columns than rows, and on degenerate faces).
    ``x_start`` is the unconstrained solution; its clipped components start
    on their bounds. ``sub(free)`` returns the free indices and
    ``pinv(a[:, free])`` (the allocator caches these per free set).

    Returns
    -------
    x (k,), number of subproblem solves, converged.
    """
    k = a.shape[1]
    free = np.abs(x_start) < 1.0
    x = np.minimum(np.maximum(x_start, -1.0), 1.0)
    gtol = _GRAD_TOL * _abs_max(a.ravel()) * (_abs_max(b) + float(np.abs(a).sum()))
    solves = 0
    tried = np.zeros(k, dtype=bool)  # freed but pushed straight back out: skip for now
    just_freed = -1
    while solves < max_iter:
        # Inner loop: least squares on the free set, stepping back to stay feasible.
        while solves < max_iter:
            idx, pf = sub(free)
            z = pf.dot(b - a.dot(x * ~free))
            solves += 1
            if _in_box(z):
                x[idx] = z
                tried[:] = False
                break
            if just_freed >= 0:
                # The freed variable must move inwards; if the solve sends it out
                # on the same side (round-off), put it back and try another.
                jj = int(np.searchsorted(idx, just_freed))
                if float(z[jj]) * float(x[just_freed]) > 1.0:
                    free[just_freed] = False
                    tried[just_freed] = True
                    just_freed = -1
                    break
                just_freed = -1
            # Step from x towards z until the first free variable meets its bound
            # (plain Python: a dozen scalars cost less than numpy calls).
            zl, xl, il = z.tolist(), x[idx].tolist(), idx.tolist()
            alpha = 1.0
            for zi, xi in zip(zl, xl, strict=True):
                if zi > 1.0:
                    alpha = min(alpha, (1.0 - xi) / (zi - xi))
                elif zi < -1.0:
                    alpha = min(alpha, (-1.0 - xi) / (zi - xi))
            alpha = max(alpha, 0.0)
            for zi, xi, i in zip(zl, xl, il, strict=True):
                xn = xi + alpha * (zi - xi)
                if xn >= 1.0 - 1e-14 or (zi > 1.0 and (1.0 - xi) <= (alpha + 1e-14) * (zi - xi)):
                    x[i], free[i] = 1.0, False
                elif xn <= -1.0 + 1e-14 or (
                    zi < -1.0 and (-1.0 - xi) >= (alpha + 1e-14) * (zi - xi)
                ):
                    x[i], free[i] = -1.0, False
                else:
                    x[i] = xn
        # Outer loop: free the bound variable whose gradient points inwards most.
        pull = x * a.T.dot(a.dot(x) - b)  # > 0 when leaving its bound lowers the residual
        pull[free] = 0.0
        pull[tried] = 0.0
        j = int(pull.argmax())
        if float(pull[j]) <= gtol:
            return x, solves, True
        free[j] = True
        just_freed = j
    return x, solves, False


def _exact_step(t: Array, ad: Array, bd: float) -> float | None:
    """Exact line search of the piecewise-quadratic dual along a descent direction.

    ``psi'(s) = ad . clip(t + s ad) - bd`` is piecewise linear and
    non-decreasing in ``s``; walk its breakpoints in order (plain Python: at
    most 2k of them) and return its first zero for ``s >= 0``, or None when it
    stays negative (the dual is unbounded below: the target is not interior).
    """
    d0 = -bd
    slope = 0.0
    events: list[tuple[float, float]] = []
    for ti, ai in zip(t.tolist(), ad.tolist(), strict=True):
        d0 += ai * (1.0 if ti > 1.0 else -1.0 if ti < -1.0 else ti)
        if ai == 0.0:
            continue
        lo, hi = (-1.0 - ti) / ai, (1.0 - ti) / ai  # where t + s ad crosses -1 and +1
        s_in, s_out = (lo, hi) if ai > 0.0 else (hi, lo)
        if s_out <= 0.0:
            continue  # saturated for every s > 0
        a2 = ai * ai
        if s_in <= 0.0:
            slope += a2
        else:
            events.append((s_in, a2))
        events.append((s_out, -a2))
    if d0 >= 0.0:
        return 0.0
    events.sort()
    s_prev, v = 0.0, d0
    for s_e, ds in events:
        v_e = v + slope * (s_e - s_prev)
        if v_e >= 0.0:
            return s_prev - v / slope
        s_prev, v, slope = s_e, v_e, slope + ds
    return s_prev - v / slope if slope > 0.0 else None


def _least_norm_box(a: Array, b: Array, max_iter: int = 60) -> tuple[Array | None, int]:
    """Least effort ``min ||u||  s.t.  a u = b, |u| <= 1`` for ``b`` inside the zonotope.

    ``a`` (m x k) must have full row rank. The optimum is ``u = clip(a^T lam)``
    (KKT); ``lam`` minimises the convex piecewise-quadratic dual
    ``sum_j huber(a_j . lam) - b . lam``, found by semismooth Newton with an exact
    line search, started at the minimum-norm solution. Returns (None, n) if it
    does not converge (``b`` on the boundary, where no finite ``lam`` exists, or
    ``a`` rank-deficient).
    """
    m = a.shape[0]
    tol = _EQ_TOL * (1.0 + _abs_max(b)) * max(1.0, _abs_max(a.ravel()))
    gram = a.dot(a.T)
    c, lam, info = lapack.dposv(gram, b)
    if info != 0:
        return None, 0
    dl = c.diagonal().tolist()
    if min(dl) ** 2 <= 1e-9 * max(dl) ** 2:
        return None, 0
    reg = _EYE[m] * (1e-12 * float(gram.trace()) / m)  # when fewer than m are unsaturated
    at = a.T
    t = at.dot(lam)
    for it in range(max_iter):
        u = np.minimum(np.maximum(t, -1.0), 1.0)
        g = a.dot(u) - b
        if _abs_max(g) <= tol:
            return u, it
        inside = np.abs(t) <= 1.0
        a_s = a * inside
        c, d, info = lapack.dposv(a_s.dot(a_s.T) + reg, -g)
        if info != 0:
            return None, it
        ad = at.dot(d)
        t_full = t + ad
        # Each t_j moves linearly: if none changes region, the full step is exact.
        if np.array_equal(np.abs(t_full) <= 1.0, inside) and np.array_equal(t_full > 1.0, t > 1.0):
            lam, t = lam + d, t_full
            continue
        step = _exact_step(t, ad, float(b.dot(d)))
        if not step:
            return None, it
        lam = lam + step * d
        t = at.dot(lam)
    return None, max_iter


def _range_basis(a: Array) -> Array:
    """Orthonormal basis (m, rho) of the column space of ``a``."""
    u, s, _ = np.linalg.svd(a, full_matrices=False)
    top = float(s[0]) if s.size else 1.0
    return u[:, : int(np.sum(s > RANK_TOL * max(1.0, top)))]


def _face_least_norm(
    a: Array,
    free: Array,
    rhs: Array,
    x_feasible: Array | None,
    normal: Array | None,
    sub: SubSolver,
    max_iter: int,
) -> tuple[Array, int]:
    """Least effort ``min ||z||  s.t.  a[:, free] z = rhs, |z| <= 1`` on a face.

    ``rhs`` lies in the span of the free columns. The minimum-norm solution is
    the answer whenever it is within bounds; otherwise the problem is reduced
    to the face's own span (for a facet with normal ``n``: drop the row where
    ``|n_i|`` is largest, which is one-to-one on the facet's hyperplane) and
    solved by :func:`_least_norm_box`. ``x_feasible`` is a fallback.
    """
    idx, pf = sub(free)
    z = pf.dot(rhs)
    if _in_box(z):
        return z, 1
    af = a[:, idx]
    if normal is not None:
        keep = np.arange(a.shape[0]) != int(np.abs(normal).argmax())
        u, k = _least_norm_box(af[keep], rhs[keep])
        if u is not None:
            return u, 1 + k
    q = _range_basis(af)
    u, k = _least_norm_box(q.T @ af, q.T @ rhs)
    if u is not None:
        return u, 2 + k
    if x_feasible is not None:
        return x_feasible, 2 + k
    x, n_it, _ = _bvls(af, rhs, z, max_iter, _plain_sub(af))
    return x, 2 + k + n_it


def _reduced_facets(a: Array) -> tuple[Array, Array]:
    """Facet normals (K, r) and supports (K,) of ``a [-1,1]^k`` for ``a`` r x k, rank r.

    The same construction as :func:`cobot.attainable.facets` (which is used as
    is for r = 6), in the ``r``-dimensional span of the columns: a facet is
    spanned by ``r - 1`` independent columns.
    """
    r, k = a.shape
    if r == 1:
        return np.ones((1, 1)), np.array([float(np.abs(a).sum())])
    subsets = np.array(list(itertools.combinations(range(k), r - 1)))
    cols = np.transpose(a[:, subsets], (1, 2, 0))  # (K, r-1, r)
    _, s, vt = np.linalg.svd(cols)
    normals = vt[:, -1, :]
    ok = s[:, -1] > RANK_TOL * np.maximum(1.0, s[:, 0])
    normals = normals[ok]
    first = np.argmax(np.abs(normals) > 1e-9, axis=1)
    normals *= np.sign(normals[np.arange(len(normals)), first])[:, None]
    _, keep = np.unique(np.round(normals, 9), axis=0, return_index=True)
    normals = normals[np.sort(keep)]
    return normals, np.abs(normals @ a).sum(axis=1)


# ---------------------------------------------------------------------------
# Results
# ---------------------------------------------------------------------------


class AllocationResult:
    """What one allocation did.

    ``commands`` (N,) are the rotor commands (0 for failed rotors), within
    ``|u_i| <= l_i``. The derived reports are exact functions of the commands,
    computed on first access and then kept: ``achieved = A @ commands`` (6,),
    ``remainder = wrench - achieved`` (6,), ``saturated`` (N,) bool (a working
    rotor within ``SATURATION_TOL`` of its limit).

    Attributes
    ----------
    commands : (N,) rotor commands.
    wrench : (6,) the requested wrench ``[F; M]`` (N, N m).
    strategy : the strategy used.
    iterations : subproblem solves (0 on the direct path).
    converged : False if the active-set solver hit its iteration cap (the
        commands are then feasible but not proven optimal).
    """

    __slots__ = ("commands", "wrench", "strategy", "iterations", "converged", "_ctx", "_achieved")

    def __init__(
        self,
        commands: Array,
        wrench: Array,
        strategy: str,
        ctx: tuple[Array, Array, Array | None],
        iterations: int = 0,
        converged: bool = True,
    ) -> None:
        self.commands = commands
        self.wrench = wrench
        self.strategy = strategy
        self.iterations = iterations
        self.converged = converged
        self._ctx = ctx  # (A, limits, working mask or None) at the time of the call
        self._achieved: Array | None = None

    @property
    def achieved(self) -> Array:
        """Achieved wrench ``A @ commands`` (6,)."""
        if self._achieved is None:
            self._achieved = self._ctx[0].dot(self.commands)
        return self._achieved

    @property
    def remainder(self) -> Array:
        """Unallocated part ``wrench - achieved`` (6,)."""
        return self.wrench - self.achieved

    @property
    def saturated(self) -> Array:
        """(N,) bool: working rotors at their limit (within ``SATURATION_TOL``)."""
        _, limits, working = self._ctx
        sat = np.abs(self.commands) >= limits * (1.0 - SATURATION_TOL)
        if working is not None:
            sat &= working
        return sat

    @property
    def exact(self) -> bool:
        """True when the whole wrench was allocated (remainder at round-off level)."""
        tol = 1e-9 * (1.0 + float(np.abs(self.wrench).max()))
        return bool(np.abs(self.remainder).max() <= tol)

    @property
    def force_scale(self) -> float:
        """Achieved force along the requested force, as a fraction of it (1 if F = 0)."""
        return _along(self.achieved[:3], self.wrench[:3])

    @property
    def torque_scale(self) -> float:
        """Achieved torque along the requested torque, as a fraction of it (1 if M = 0)."""
        return _along(self.achieved[3:], self.wrench[3:])

    @property
    def scale(self) -> float:
        """Achieved wrench along the requested wrench (``s`` of ``"preserve_direction"``)."""
        return _along(self.achieved, self.wrench)

    def __repr__(self) -> str:
        return (
            f"AllocationResult(strategy={self.strategy!r}, exact={self.exact}, "
            f"scale={self.scale:.6g}, saturated={np.flatnonzero(self.saturated).tolist()})"
        )


def _along(got: Array, want: Array) -> float:
    ww = float(want.dot(want))
    return 1.0 if ww == 0.0 else float(got.dot(want)) / ww


# ---------------------------------------------------------------------------
# The allocator
# ---------------------------------------------------------------------------


def _check_matrix(a: ArrayLike) -> Array:
    m = np.array(a, dtype=float)  # a private copy: callers may mutate theirs
    if m.ndim != 2 or m.shape[0] != 6:
        raise ValueError(f"effectiveness matrix must be 6 x N, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        bad = tuple(int(i) for i in np.argwhere(~np.isfinite(m))[0])
        raise ValueError(f"effectiveness matrix has a non-finite entry at {bad}")
    return m


def _check_limits(limits: ArrayLike, n: int) -> Array:
    lim = np.broadcast_to(np.asarray(limits, dtype=float), (n,)).copy()
    if not np.all(np.isfinite(lim)) or np.any(lim <= 0):
        raise ValueError(
            f"limits must be finite and > 0 (mark a dead rotor failed), got {limits!r}"
        )
    return lim


def _check_failed(failed: ArrayLike, n: int) -> tuple[int, ...]:
    idx = sorted({int(i) for i in np.asarray(failed, dtype=int).reshape(-1)})
    for i in idx:
        if not 0 <= i < n:
            raise ValueError(f"failed rotor index {i} out of range 0..{n - 1}")
    return tuple(idx)


def _as_wrench(wrench: ArrayLike) -> Array:
    w = np.asarray(wrench, dtype=float)
    if w.shape != (6,):
        raise ValueError(f"wrench must be 6 numbers [Fx Fy Fz Mx My Mz], got shape {w.shape}")
    if not np.all(np.isfinite(w)):
        raise ValueError(f"wrench must be finite, got {w.tolist()}")
    return w


class Allocator:
    """Cached wrench-to-command allocator for one effectiveness matrix.

    Parameters
    ----------
    effectiveness : (6, N) actuation matrix ``A`` about the centre of mass
        (:meth:`cobot.vehicle.Vehicle.effectiveness`, or an assembly's).
    limits : scalar or (N,) command bounds ``l_i > 0`` (``|u_i| <= l_i``).
    failed : indices of failed rotors (their columns are dropped, command 0).
    require_full_rank : raise ``ValueError`` if the nominal ``A`` (all rotors
        working) has rank < 6. Failures never raise.
    max_iter : cap on subproblem solves per call.

    Notes
    -----
    Not thread-safe: one allocator per control loop.
    """

    def __init__(
        self,
        effectiveness: ArrayLike,
        limits: ArrayLike = 1.0,
        failed: ArrayLike = (),
        *,
        require_full_rank: bool = True,
        max_iter: int = 200,
    ) -> None:
        a = _check_matrix(effectiveness)
        self._require_full_rank = require_full_rank
        self._max_iter = int(max_iter)
        self._a = a
        self._check_rank(a)
        self._limits = _check_limits(limits, a.shape[1])
        self._failed = _check_failed(failed, a.shape[1])
        self.factorisations = 0
        self._refactor()

    # -- configuration -----------------------------------------------------

    @classmethod
    def for_vehicle(
        cls, vehicle: object, limits: ArrayLike = 1.0, failed: ArrayLike = (), **kw: object
    ) -> Allocator:
        """Allocator for anything with ``effectiveness()`` (a Vehicle or an Assembly)."""
        return cls(vehicle.effectiveness(), limits, failed, **kw)  # type: ignore[attr-defined]

    @property
    def effectiveness(self) -> Array:
        """The nominal (6, N) matrix (a copy)."""
        return self._a.copy()

    @property
    def n_rotors(self) -> int:
        return int(self._a.shape[1])

    @property
    def limits(self) -> Array:
        return self._limits.copy()

    @property
    def failed(self) -> tuple[int, ...]:
        return self._failed

    @property
    def rank(self) -> int:
        """Rank of the working rotors' matrix (6 unless failures took it lower)."""
        return self._r

    @property
    def facets(self) -> tuple[Array, Array] | None:
        """(normals (K, r), supports (K,)) of the zonotope in the reduced coordinates
        ``Q^T w`` (``Q`` = identity at rank 6), or None above ``MAX_FACETS``."""
        return None if self._nf is None else (self._nf.copy(), self._hf.copy())

    def _check_rank(self, a: Array) -> None:
        if not self._require_full_rank:
            return
        s = np.linalg.svd(a, compute_uv=False) if a.shape[1] else np.zeros(0)
        r = int(np.sum(s > RANK_TOL * max(1.0, float(s[0]) if s.size else 1.0)))
        if r < 6:
            u, _, _ = np.linalg.svd(a)
            lost = np.round(u[:, r], 3).tolist()
            raise ValueError(
                f"effectiveness matrix has rank {r} < 6: the rotors cannot make the wrench "
                f"direction {lost} (pass require_full_rank=False to allocate in least squares)"
            )

    def set_effectiveness(self, effectiveness: ArrayLike) -> bool:
        """New geometry or centre of mass; refactorises only if the matrix changed.

        Returns True if it refactorised. The rotor count may change only
        together with :meth:`set_failed`'s indices still in range.
        """
        a = _check_matrix(effectiveness)
        if a.shape == self._a.shape and np.array_equal(a, self._a):
            return False
        self._check_rank(a)
        if a.shape[1] != self._a.shape[1]:
            self._limits = _check_limits(self._limits[0] if self._limits.size else 1.0, a.shape[1])
            self._failed = _check_failed(self._failed, a.shape[1])
        self._a = a
        self._refactor()
        return True

    def set_failed(self, failed: ArrayLike) -> bool:
        """Mark rotors failed (replaces the previous set). Returns True if it refactorised."""
        f = _check_failed(failed, self.n_rotors)
        if f == self._failed:
            return False
        self._failed = f
        self._refactor()
        return True

    def set_limits(self, limits: ArrayLike) -> bool:
        """New command bounds. Returns True if it refactorised."""
        lim = _check_limits(limits, self.n_rotors)
        if np.array_equal(lim, self._limits):
            return False
        self._limits = lim
        self._refactor()
        return True

    def _refactor(self) -> None:
        n = self.n_rotors
        working = np.ones(n, dtype=bool)
        working[list(self._failed)] = False
        self._working_mask = None if working.all() else working
        self._work = np.flatnonzero(working)
        lw = self._limits[self._work]
        aw = self._a[:, self._work] * lw  # scaled: commands in [-1, 1]
        self._lw = lw
        self._unit = bool(np.all(lw == 1.0)) and self._working_mask is None
        self._ctx = (self._a, self._limits, self._working_mask)
        k = aw.shape[1]
        if k:
            u, s, vt = np.linalg.svd(aw, full_matrices=False)
            r = int(np.sum(s > RANK_TOL * max(1.0, float(s[0]))))
        else:
            u, s, vt, r = np.zeros((6, 0)), np.zeros(0), np.zeros((0, 0)), 0
        self._r = r
        # Minimum-norm least-squares operator (pseudo-inverse, rank-truncated).
        self._p = (vt[:r].T / s[:r]) @ u[:, :r].T if r else np.zeros((k, 6))
        self._q = None if r == 6 else u[:, :r]  # basis of the reachable wrench subspace
        self._ar = aw if self._q is None else self._q.T @ aw
        self._square = r == k
        self._nf: Array | None = None  # facet normals (K, r) in reduced coordinates
        self._hf: Array | None = None  # their supports (K,)
        if r == 0:
            pass
        elif self._square:
            # A parallelotope: facets are the rows of the inverse with support 1.
            self._nf = np.linalg.inv(self._ar)
            self._hf = np.ones(r)
        elif comb(k, r - 1) <= MAX_FACETS:
            self._nf, self._hf = zonotope_facets(aw) if r == 6 else _reduced_facets(self._ar)
        self._inv_h = None if self._hf is None else 1.0 / self._hf
        # "Generator j lies in the face with unit normal n": |n . a_j| <= this.
        self._gen_tol = 1e-9 * np.linalg.norm(self._ar, axis=0)
        self._subs: dict[bytes, tuple[Array, Array]] = {}
        self.factorisations += 1

    def _sub(self, free: Array) -> tuple[Array, Array]:
        """Free indices and ``pinv(A_r[:, free])``, cached per free set (at most
        ``SUBSET_CACHE`` sets; each is a k x 6 matrix, 0.6 kB for 12 rotors)."""
        key = free.tobytes()
        hit = self._subs.get(key)
        if hit is None:
            idx = np.flatnonzero(free)
            hit = (idx, np.linalg.pinv(self._ar[:, idx], rcond=RANK_TOL))
            if len(self._subs) >= SUBSET_CACHE:
                self._subs.clear()
            self._subs[key] = hit
        return hit

    # -- allocation --------------------------------------------------------

    def allocate(
        self, wrench: ArrayLike, strategy: Strategy = "preserve_direction"
    ) -> AllocationResult:
        """Rotor commands for ``wrench`` = ``[Fx, Fy, Fz, Mx, My, Mz]`` (body frame, N and N m).

        Parameters
        ----------
        wrench : (6,) requested wrench.
        strategy : ``"preserve_direction"``, ``"torque_priority"``,
            ``"least_squares"`` or ``"clip"`` (what to do when the
            minimum-norm solution exceeds the bounds; see the module doc).

        Returns
        -------
        AllocationResult with ``commands`` (N,), ``achieved``, ``remainder``,
        ``saturated``.

        Raises
        ------
        ValueError
            Wrench not 6 finite numbers, or unknown strategy.
        """
        if type(wrench) is np.ndarray and wrench.shape == (6,) and wrench.dtype == np.float64:
            w = wrench
        else:
            w = _as_wrench(wrench)
        us = self._p.dot(w)
        ul = us.tolist()
        # A non-finite wrench makes the sum non-finite and takes the checked path.
        if ul and max(ul) <= 1.0 and min(ul) >= -1.0 and isfinite(sum(ul)):
            if self._unit and strategy in STRATEGIES:
                return AllocationResult(us, w, strategy, self._ctx)
        return self._allocate_slow(w, us, strategy)

    def _result(
        self, us: Array, w: Array, strategy: str, iterations: int, converged: bool
    ) -> AllocationResult:
        if self._unit:
            u = us
        else:
            u = np.zeros(self.n_rotors)
            u[self._work] = us * self._lw
        return AllocationResult(u, w, strategy, self._ctx, iterations, converged)

    def _allocate_slow(self, w: Array, us: Array, strategy: str) -> AllocationResult:
        w = _as_wrench(w)
        if strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
        if self._r == 0:
            return self._result(np.zeros(self._ar.shape[1]), w, strategy, 0, True)
        if _in_box(us):
            return self._result(us, w, strategy, 0, True)
        if strategy == "clip":
            return self._result(np.clip(us, -1.0, 1.0), w, strategy, 0, True)
        wr = w if self._q is None else self._q.T.dot(w)
        converged = True
        if strategy == "least_squares":
            x, n_it, converged = self._least_squares(wr, us)
        elif self._square:
            x, n_it = self._scaled_square(w, us, strategy), 0
        else:
            x, n_it = self._scaled(w, wr, strategy)
        x = np.minimum(np.maximum(x, -1.0), 1.0)
        return self._result(x, w, strategy, n_it, converged)

    def attainable(self, wrench: ArrayLike) -> bool:
        """Whether ``wrench`` can be produced exactly within the bounds."""
        w = _as_wrench(wrench)
        if self._r == 0:
            return not np.any(w)
        wr = w
        if self._q is not None:
            wr = self._q.T @ w
            if np.linalg.norm(w - self._q @ wr) > 1e-9 * (1.0 + np.linalg.norm(w)):
                return False
        if self._nf is not None:
            return float((np.abs(self._nf.dot(wr)) * self._inv_h).max()) <= 1.0 + BIND_TOL
        return self._ray_lp(np.zeros(self._r), wr) >= 1.0 - 1e-9

    # -- strategies --------------------------------------------------------

    def _least_squares(self, wr: Array, us: Array) -> tuple[Array, int, bool]:
        a = self._ar
        if not self._square and self._nf is not None:
            tw = self._nf.dot(wr)
            if float((np.abs(tw) * self._inv_h).max()) <= 1.0 + BIND_TOL:
                # Attainable: no residual to minimise, only the effort.
                x, n_it = self._commands_for(wr, tw)
                return x, n_it, True
        x, n_it, converged = _bvls(a, wr, us, self._max_iter, self._sub)
        if self._square:
            return x, n_it, converged  # full column rank: the minimiser is unique
        y = wr - a.dot(x)
        ny = float(np.linalg.norm(y))
        if ny <= 1e-12 * (1.0 + _abs_max(wr)):
            u, k = _least_norm_box(a, wr)
            return (x if u is None else u), n_it + k, converged
        # On the boundary: generators not orthogonal to the residual are forced
        # to sign(a_j . y); the others may still trade effort along the face.
        forced = np.abs(a.T.dot(y)) > self._gen_tol * ny
        free = ~forced
        if int(np.count_nonzero(free)) > 1:
            rhs = a.dot(x * free)
            z, k = _face_least_norm(a, free, rhs, x[free], y, self._sub, self._max_iter)
            x[free] = z
            n_it += k
        return x, n_it, converged

    def _scaled_square(self, w: Array, us: Array, strategy: str) -> Array:
        """Direction-keeping strategies for a square matrix: ``u = inv(A) b`` in closed form."""
        if strategy == "preserve_direction":
            return us * (1.0 / _abs_max(us))
        um = self._p.dot(np.concatenate((np.zeros(3), w[3:])))  # torque alone
        uf = us - um  # force alone
        t = min(1.0, 1.0 / max(_abs_max(um), 1e-300))
        return um * t + uf * self._room(um * t, uf, np.ones(um.size))

    @staticmethod
    def _room(o: Array, g: Array, h: Array) -> float:
        """Largest ``f`` in [0, 1] with ``|o + f g| <= h`` given ``|o| <= h``."""
        room = np.where(g > 0.0, h - o, h + o)
        ag = np.abs(g)
        lim = np.divide(np.maximum(room, 0.0), ag, out=np.full(ag.size, np.inf), where=ag > 0.0)
        return min(1.0, float(lim.min()))

    def _scaled(self, w: Array, wr: Array, strategy: str) -> tuple[Array, int]:
        """Direction-keeping strategies for redundant rotors (facets, else an LP)."""
        nf, h, inv_h = self._nf, self._hf, self._inv_h
        if nf is None:
            return self._scaled_lp(w, wr, strategy)
        tw = nf.dot(wr)
        m = float((np.abs(tw) * inv_h).max())
        if m <= 1.0 + BIND_TOL:
            return self._commands_for(wr, tw)  # attainable, beyond the reach of A^+
        if strategy == "preserve_direction":
            s = 1.0 / m
            return self._commands_for(wr * s, tw * s)
        dm, df = self._torque_force(w)
        gm = nf.dot(dm)
        t = min(1.0, 1.0 / max(float((np.abs(gm) * inv_h).max()), 1e-300))
        gf = tw - gm  # wr = dm + df
        f = self._room(gm * t, gf, h)
        return self._commands_for(dm * t + df * f, gm * t + gf * f)

    def _torque_force(self, w: Array) -> tuple[Array, Array]:
        dm = np.concatenate((np.zeros(3), w[3:]))
        df = np.concatenate((w[:3], np.zeros(3)))
        if self._q is not None:
            dm, df = self._q.T @ dm, self._q.T @ df
        return dm, df

    def _commands_for(self, b: Array, tb: Array) -> tuple[Array, int]:
        """Least-effort commands for an attainable target ``b`` (reduced coordinates).

        ``tb = normals @ b``: the facets it lies on say which generators are
        forced to a bound, and the rest are solved for on that face.
        """
        a = self._ar
        binding = np.abs(tb) >= self._hf * (1.0 - BIND_TOL)
        nb = int(np.count_nonzero(binding))
        if nb == 0:
            u, k = _least_norm_box(a, b)
            if u is not None:
                return u, k
            x, n_it, _ = _bvls(a, b, self._p.dot(self._full(b)), self._max_iter, self._sub)
            return x, n_it + k
        if nb == 1:
            kb = int(binding.argmax())
            normal = self._nf[kb]
            na = normal.dot(a)
            forced = np.abs(na) > self._gen_tol
            x = np.sign(na) * forced * (1.0 if tb[kb] > 0 else -1.0)
        else:
            normal = None
            normals = self._nf[binding]
            na = normals.dot(a)  # (nb, k)
            big = np.abs(na) > self._gen_tol[None, :]
            forced = big.any(axis=0)
            x = np.sign((np.sign(tb[binding])[:, None] * np.sign(na) * big).sum(axis=0))
        free = ~forced
        n_it = 0
        if free.any():
            rhs = b - a.dot(x)
            x[free], n_it = _face_least_norm(a, free, rhs, None, normal, self._sub, self._max_iter)
        return x, n_it

    def _full(self, b: Array) -> Array:
        return b if self._q is None else self._q.dot(b)

    def _scaled_lp(self, w: Array, wr: Array, strategy: str) -> tuple[Array, int]:
        """Above ``MAX_FACETS``: scale factors by LP, commands by BVLS on the target.

        Least effort is enforced only for attainable targets here.
        """
        zero = np.zeros(self._r)
        s = self._ray_lp(zero, wr)
        if s >= 1.0 - 1e-12:
            b = wr
        elif strategy == "preserve_direction":
            b = wr * s
        else:
            dm, df = self._torque_force(w)
            b = dm * self._ray_lp(zero, dm)
            b = b + df * self._ray_lp(b, df)
        x, n_it, _ = _bvls(self._ar, b, self._p.dot(self._full(b)), self._max_iter, self._sub)
        if s >= 1.0 - 1e-12:
            u, k = _least_norm_box(self._ar, b)
            return (x if u is None else u), n_it + k
        return x, n_it

    def _ray_lp(self, base: Array, d: Array) -> float:
        """Largest ``s`` in [0, 1] with ``base + s d`` attainable, by a HiGHS LP."""
        a = self._ar
        k = a.shape[1]
        c = np.zeros(k + 1)
        c[-1] = -1.0
        # imported here: scipy.optimize costs every process ~0.4 s of CPU at start-up
        from scipy.optimize import linprog

        res = linprog(
            c,
            A_eq=np.hstack([a, -d[:, None]]),
            b_eq=base,
            bounds=[(-1.0, 1.0)] * k + [(0.0, 1.0)],
            method="highs",
        )
        if res.status != 0:
            raise RuntimeError(f"allocation linear programme failed: {res.message}")
        return float(res.x[-1])


# ---------------------------------------------------------------------------
# One-shot function with a small cache of allocators
# ---------------------------------------------------------------------------

_CACHE: OrderedDict[tuple[object, ...], Allocator] = OrderedDict()
_CACHE_SIZE = 16


def allocate(
    wrench: ArrayLike,
    effectiveness: ArrayLike,
    limits: ArrayLike = 1.0,
    strategy: Strategy = "preserve_direction",
    failed: ArrayLike = (),
    *,
    require_full_rank: bool = True,
) -> AllocationResult:
    """One-shot :meth:`Allocator.allocate`; keeps the last 16 allocators by matrix.

    Parameters
    ----------
    wrench : (6,) requested ``[F; M]``, body frame, N and N m.
    effectiveness : (6, N) actuation matrix.
    limits : scalar or (N,) bounds ``|u_i| <= l_i``.
    strategy : see the module docstring.
    failed : indices of failed rotors.
    require_full_rank : raise if ``effectiveness`` has rank < 6.
    """
    a = _check_matrix(effectiveness)
    lim = np.broadcast_to(np.asarray(limits, dtype=float), (a.shape[1],))
    key = (
        a.shape,
        a.tobytes(),
        lim.tobytes(),
        _check_failed(failed, a.shape[1]),
        require_full_rank,
    )
    alloc = _CACHE.get(key)
    if alloc is None:
        alloc = Allocator(a, lim, failed, require_full_rank=require_full_rank)
        _CACHE[key] = alloc
        if len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
    else:
        _CACHE.move_to_end(key)
    return alloc.allocate(wrench, strategy)


# ---------------------------------------------------------------------------
# Planar mode: a body on an air-bearing table
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class PlaneConstraint:
    """Planar mode: the body floats on a frictionless table (world z is up).

    The table carries the force along the vertical and the roll and pitch moments;
    only the in-plane force and the yaw torque move the body. Planar mode asks the
    allocator for exactly those: :meth:`project` removes the out-of-plane components
    of a body-frame wrench, so with the direction-preserving allocation (which only
    scales a wrench) the rotors put no load on the bearing at all (``|F_up|`` and
    ``|M_h|`` zero to rounding, well inside lift-off and tipping).

    ``vertical_wall_m``: the safety filter's box is opened this far above and below
    (the floor and ceiling are no walls on a table). ``snap_deg``: a body-frame
    vertical this close to a body axis is taken as that axis (the mountings are
    the principal axes: noisy attitude readings do not tilt the body on the table).
    """

    vertical_wall_m: float = 1.0e6
    snap_deg: float = 30.0

    def body_vertical(self, rot: Array) -> Array:
        """The world vertical in the body frame (3,): ``R^T e_z``, snapped to the nearest
        body axis within ``snap_deg``."""
        up = np.asarray(rot, dtype=float)[2]
        k = int(np.argmax(np.abs(up)))
        if abs(up[k]) >= np.cos(np.radians(self.snap_deg)):
            out = np.zeros(3)
            out[k] = np.sign(up[k])
            return out
        return up / np.linalg.norm(up)

    def table_rotation(self, rot: Array) -> Array:
        """The attitude on the table (3, 3) nearest ``rot``: its body vertical
        (:meth:`body_vertical`) up, turned about the vertical as ``rot`` is."""
        r0 = so3.rot_between(self.body_vertical(rot), (0.0, 0.0, 1.0))  # any: up -> e_z
        return self.goal_attitude(np.asarray(rot, dtype=float), r0)

    def project(self, wrench: ArrayLike, rot_rows: Sequence[Sequence[float]]) -> Array:
        """The in-plane part of a body-frame wrench.

        Parameters
        ----------
        wrench : (6,) ``[F; M]`` in the body frame, N and N m.
        rot_rows : the body-to-world rotation's rows (3 x 3); its last row is the
            world vertical in the body frame.

        Returns
        -------
        (6,) ``[F - (F.u) u; (M.u) u]`` with ``u`` the body-frame vertical.
        """
        w = np.asarray(wrench, dtype=float)
        u0, u1, u2 = rot_rows[2]
        f0, f1, f2, m0, m1, m2 = w.tolist()
        fu = f0 * u0 + f1 * u1 + f2 * u2
        mu = m0 * u0 + m1 * u1 + m2 * u2
        return np.array((f0 - fu * u0, f1 - fu * u1, f2 - fu * u2, mu * u0, mu * u1, mu * u2))

    def goal_attitude(self, goal_rot: Array, current_rot: Array) -> Array:
        """The attitude (3, 3) on the table nearest ``goal_rot`` (Frobenius): the current
        one turned about the vertical, ``Rz(psi) R``, ``psi`` in closed form."""
        m = current_rot @ goal_rot.T
        psi = np.arctan2(m[0, 1] - m[1, 0], m[0, 0] + m[1, 1])
        c, s = np.cos(psi), np.sin(psi)
        rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return rz @ current_rot

    def filter_box(self, box: Array) -> Array:
        """The module box (2, 3) for the safety filter: its floor and ceiling opened."""
        out = np.array(box, dtype=float)
        out[0, 2], out[1, 2] = -self.vertical_wall_m, self.vertical_wall_m
        return out
