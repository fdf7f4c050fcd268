"""Attainable wrenches of an actuation matrix under ``|u_i| <= 1``.

Square, full-rank ``A`` (paper Sec. IV-A): with ``A^-1 = [b_i^T c_i^T]``,
``F^max = min_i 1/||b_i||`` and ``M^max = min_i 1/||c_i||``, and along a unit
direction ``e`` (zero torque) ``F^max_e = min_i 1/|b_i^T e|``.

Any ``A`` of rank 6 (stacks: 6 x 6k; a failed rotor removed from a stack):
the attainable set ``Z = A [-1, 1]^N`` is a zonotope. Each facet is spanned
by five independent columns; its normal ``n`` is orthogonal to them and its
support is ``h = sum_j |n . a_j|``, so ``Z = {w : |n_k . w| <= h_k}``. Its
zero-torque slice is ``{F : |n_kF . F| <= h_k}`` and the largest force
available in every direction is exactly ``min_k h_k / ||n_kF||`` (the
distance from the origin to the nearest facet plane; redundant planes are
farther and never bind). For a square matrix the facets are the rows of
``A^-1`` with ``h = 1``, which is the paper's closed form. The force along a
given direction is also available as a linear programme
(:func:`max_force_along_lp`), which the tests check against both.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cobot import validators

Array = NDArray[np.float64]

RANK_TOL = 1e-9


class NotHolonomicError(ValueError):
    """The layout cannot produce every wrench: rank(A) < 6."""


def _matrix(a: ArrayLike) -> Array:
    a = np.asarray(a, dtype=float)
    if a.ndim != 2 or a.shape[0] != 6:
        raise ValueError(f"actuation matrix must be 6 x N, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("actuation matrix has non-finite entries")
    return a


def rank(a: ArrayLike) -> int:
    a = _matrix(a)
    if a.shape[1] == 0:
        return 0
    s = np.linalg.svd(a, compute_uv=False)
    return int(np.sum(s > RANK_TOL * max(1.0, s[0])))


def lost_directions(a: ArrayLike) -> Array:
    """The wrench directions ``A`` cannot push at all: an orthonormal basis (6 - r, 6)
    of the left null space (``d^T A = 0``), each row ``[F; M]`` with its largest
    component positive. Empty (0, 6) for rank 6. A Space CoBot without one rotor
    loses one such direction (its 6 x 5 matrix has rank 5).
    """
    a = _matrix(a)
    if a.shape[1] == 0:
        return np.eye(6)
    u, s, _ = np.linalg.svd(a)
    r = int(np.sum(s > RANK_TOL * max(1.0, s[0])))
    d = u[:, r:].T.copy()
    for row in d:  # a sign convention, so a report does not flip between calls
        if row[np.argmax(np.abs(row))] < 0:
            row *= -1.0
    return d


def condition_number(a: ArrayLike) -> float:
    """Ratio of the largest to the smallest of the six singular values (inf if rank < 6)."""
    a = _matrix(a)
    if a.shape[1] < 6:
        return float("inf")
    s = np.linalg.svd(a, compute_uv=False)
    return float(s[0] / s[5]) if s[5] > RANK_TOL * s[0] else float("inf")


def require_holonomic(a: ArrayLike) -> Array:
    """Return ``a`` as an array, or raise :class:`NotHolonomicError` naming its rank."""
    a = _matrix(a)
    r = rank(a)
    if r < 6:
        raise NotHolonomicError(f"rank {r} < 6: not holonomic")
    return a


def facets(a: ArrayLike) -> tuple[Array, Array]:
    """Facet normals (K, 6, unit) and supports (K,) of the zonotope ``A [-1,1]^N``.

    Each facet appears once (``n`` and ``-n`` give the same pair of facets).
    """
    a = require_holonomic(a)
    n = a.shape[1]
    if n == 6:
        inv = np.linalg.inv(a)
        norms = np.linalg.norm(inv, axis=1)
        return inv / norms[:, None], 1.0 / norms
    subsets = np.array(list(itertools.combinations(range(n), 5)))
    cols = np.transpose(a[:, subsets], (1, 2, 0))  # (K, 5, 6)
    # The normal of five 6-vectors: the last right-singular vector.
    _, s, vt = np.linalg.svd(cols)
    normals = vt[:, -1, :]
    ok = s[:, -1] > RANK_TOL * np.maximum(1.0, s[:, 0])  # the five span a hyperplane
    normals = normals[ok]
    # Canonical sign, then drop duplicate hyperplanes (parallel generators).
    first = np.argmax(np.abs(normals) > 1e-9, axis=1)
    normals *= np.sign(normals[np.arange(len(normals)), first])[:, None]
    _, keep = np.unique(np.round(normals, 9), axis=0, return_index=True)
    normals = normals[np.sort(keep)]
    support = np.abs(normals @ a).sum(axis=1)
    return normals, support


@dataclass(frozen=True)
class Attainability:
    """What a layout can do under ``|u_i| <= 1`` (units of ``A``)."""

    rank: int
    holonomic: bool
    condition_number: float
    F_max: float  # largest force available in every direction, zero torque
    M_max: float  # largest torque available in every direction, zero force
    worst_force_direction: tuple[float, float, float] | None
    worst_torque_direction: tuple[float, float, float] | None
    message: str

    def as_dict(self) -> dict[str, object]:
        return {
            "rank": self.rank,
            "holonomic": self.holonomic,
            "condition_number": self.condition_number,
            "F_max": self.F_max,
            "M_max": self.M_max,
            "worst_force_direction": self.worst_force_direction,
            "worst_torque_direction": self.worst_torque_direction,
            "message": self.message,
        }


def _worst(normals: Array, support: Array, block: slice) -> tuple[float, Array]:
    part = normals[:, block]
    norm = np.linalg.norm(part, axis=1)
    with np.errstate(divide="ignore"):
        dist = np.where(norm > 1e-12, support / np.maximum(norm, 1e-300), np.inf)
    k = int(np.argmin(dist))
    return float(dist[k]), part[k] / norm[k]


def analyse(a: ArrayLike) -> Attainability:
    """Rank, condition number, ``F^max``, ``M^max`` and their worst directions.

    A layout with rank < 6 is reported (``holonomic=False``, zero ``F_max`` and
    ``M_max``, ``message="rank r < 6: not holonomic"``), not raised.
    """
    a = _matrix(a)
    r = rank(a)
    if r < 6:
        return Attainability(
            r, False, float("inf"), 0.0, 0.0, None, None, f"rank {r} < 6: not holonomic"
        )
    normals, support = facets(a)
    fmax, fdir = _worst(normals, support, slice(0, 3))
    mmax, mdir = _worst(normals, support, slice(3, 6))
    return Attainability(
        r,
        True,
        condition_number(a),
        fmax,
        mmax,
        tuple(map(float, fdir)),
        tuple(map(float, mdir)),
        "holonomic",
    )


def max_force_along(a: ArrayLike, direction: ArrayLike) -> float:
    """Largest force along unit ``direction`` with zero torque (exact, facet form)."""
    return _max_along(a, direction, slice(0, 3))


def max_torque_along(a: ArrayLike, direction: ArrayLike) -> float:
    """Largest torque along unit ``direction`` with zero force (exact, facet form)."""
    return _max_along(a, direction, slice(3, 6))


def _max_along(a: ArrayLike, direction: ArrayLike, block: slice) -> float:
    e = validators.direction(direction, "direction")
    normals, support = facets(a)
    proj = np.abs(normals[:, block] @ e)
    with np.errstate(divide="ignore"):
        return float(np.min(np.where(proj > 1e-12, support / np.maximum(proj, 1e-300), np.inf)))


def max_force_along_lp(a: ArrayLike, direction: ArrayLike, torque: bool = False) -> float:
    """The same quantity as :func:`max_force_along` by linear programming.

    ``max s  s.t.  A u = s [e; 0],  -1 <= u <= 1`` (or ``[0; e]`` with
    ``torque=True``). Works for rank-deficient ``A`` too (then the answer may
    be 0 along directions it cannot produce).
    """
    a = _matrix(a)
    e = validators.direction(direction, "direction")
    n = a.shape[1]
    target = np.concatenate([np.zeros(3), e]) if torque else np.concatenate([e, np.zeros(3)])
    # variables: (u_1..u_N, s); minimise -s
    c = np.zeros(n + 1)
    c[-1] = -1.0
    a_eq = np.hstack([a, -target[:, None]])
    bounds = [(-1.0, 1.0)] * n + [(0.0, None)]
    # imported here: scipy.optimize costs every process ~0.4 s of CPU at start-up
    from scipy.optimize import linprog

    res = linprog(c, A_eq=a_eq, b_eq=np.zeros(6), bounds=bounds, method="highs")
    if res.status != 0:
        raise RuntimeError(f"linear programme failed: {res.message}")
    return float(res.x[-1])


@dataclass(frozen=True)
class PlanarAttainability:
    """What a layout can do on a frictionless table (``|u_i| <= 1``, units of ``A``).

    The plane is spanned by two body-frame directions ``x_p``, ``y_p`` with the
    body-frame vertical ``up = x_p x y_p``; the projected matrix is
    ``P A`` with ``P = [x_p 0; y_p 0; 0 up]`` (3 x 6): in-plane force and yaw torque.

    ``force_max_n``, ``yaw_torque_max_nm``: the largest in-plane force in every
    in-plane direction (zero yaw torque) and the largest yaw torque (zero
    in-plane force) of the projected matrix, whatever the out-of-plane
    components (the table carries them). ``force_max_held_n``,
    ``yaw_torque_max_held_nm``: the same with the out-of-plane components held at
    zero (what planar mode allocates: no load on the bearing from the rotors).
    """

    up: tuple[float, float, float]
    force_max_n: float
    yaw_torque_max_nm: float
    force_max_held_n: float
    yaw_torque_max_held_nm: float


def plane_basis(up: ArrayLike) -> Array:
    """(3, 3) rows ``x_p, y_p, up``: an orthonormal body-frame basis with ``up`` last."""
    u = validators.direction(up, "up")
    seed = np.eye(3)[int(np.argmin(np.abs(u)))]
    x = np.cross(seed, u)
    x /= np.linalg.norm(x)
    return np.array([x, np.cross(u, x), u])


def planar_attainability(a: ArrayLike, up: ArrayLike) -> PlanarAttainability:
    """In-plane force and yaw torque attainable on a table with body axis ``up`` vertical.

    Exact: the projected matrix's zonotope in (F_x, F_y, M_up) has facets spanned by
    column pairs (normal = their cross product); the held figures use the 6-D facets
    (:func:`facets`) restricted to the plane's directions.

    Raises
    ------
    ValueError
        For a bad matrix or ``up``; ``NotHolonomicError`` when ``A`` has rank < 6
        (the held figures need the full zonotope).
    """
    a = require_holonomic(a)
    b = plane_basis(up)
    p = np.zeros((3, 6))
    p[0, :3], p[1, :3], p[2, 3:] = b[0], b[1], b[2]
    pa = p @ a
    cols = pa.T
    pairs = np.array(list(itertools.combinations(range(cols.shape[0]), 2)))
    normals = np.cross(cols[pairs[:, 0]], cols[pairs[:, 1]])
    norm = np.linalg.norm(normals, axis=1)
    normals = normals[norm > 1e-9 * max(1.0, float(norm.max(initial=0.0)))]
    normals /= np.linalg.norm(normals, axis=1)[:, None]
    support = np.abs(normals @ pa).sum(axis=1)
    f_proj, _ = _worst(normals, support, slice(0, 2))
    m_proj, _ = _worst(normals, support, slice(2, 3))
    n6, s6 = facets(a)
    in_plane = n6[:, :3] @ b[:2].T  # (K, 2): each facet normal's in-plane force part
    f_held, _ = _worst(in_plane, s6, slice(0, 2))
    m_held = _max_along(a, b[2], slice(3, 6))
    return PlanarAttainability(
        tuple(map(float, b[2])),
        f_proj,
        m_proj,
        f_held,
        m_held,  # type: ignore[arg-type]
    )


def planar_report(a: ArrayLike, mountings: dict[str, ArrayLike]) -> str:
    """A table of :func:`planar_attainability` for named body-frame verticals."""
    lines = [
        f"{'up':>5} {'F_plane N':>10} {'M_yaw N m':>10} {'F_held N':>9} {'M_held N m':>11}",
    ]
    for name, up in mountings.items():
        p = planar_attainability(a, up)
        lines.append(
            f"{name:>5} {p.force_max_n:>10.3f} {p.yaw_torque_max_nm:>10.3f} "
            f"{p.force_max_held_n:>9.3f} {p.yaw_torque_max_held_nm:>11.3f}"
        )
    return "\n".join(lines)


if __name__ == "__main__":  # the Space CoBot on the table in each mounting
    from cobot.vehicle import space_cobot

    axes = {"+z": (0, 0, 1), "-z": (0, 0, -1), "+x": (1, 0, 0), "-x": (-1, 0, 0)}
    axes |= {"+y": (0, 1, 0), "-y": (0, -1, 0)}
    print(planar_report(space_cobot().effectiveness(), axes))
