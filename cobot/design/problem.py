"""The paper's design problem (Sec. IV): objectives ``p_i``, ``q_i`` and their gradients.

For the radial layout the dimensionless actuation matrix (divided by ``K1``)
depends on the tilt angles ``phi``, the spin signs ``w``, the arm length ``d``
and ``K2/K1`` only (:func:`cobot.vehicle.hexarotor_matrix`). With
``A^-1 = [b_i^T c_i^T]`` the paper's objectives are ``p_i = ||b_i||^2`` and
``q_i = ||c_i||^2``; ``F^max = 1 / sqrt(max_i p_i)`` and
``M^max = 1 / sqrt(max_i q_i)``.

Speed comes from two facts:

* Column ``j`` of ``A`` is linear in the thrust axis ``u_j``, and ``u_j`` is
  ``cos(phi_j) u_j(0) + sin(phi_j) u_j(pi/2)``. So for fixed ``w``,
  ``A(phi) = C cos(phi) + S sin(phi)`` (column-wise) with two constant
  matrices taken once from :func:`~cobot.vehicle.hexarotor_matrix`, and
  ``dA/dphi_j`` is column ``j`` of ``-C sin(phi) + S cos(phi)``.
* ``d(A^-1)/dphi_j = -(A^-1 a_j') (e_j^T A^-1)``: with ``G = A^-1 A'``
  (column ``j`` is ``A^-1 a_j'``) row ``i`` of ``A^-1`` moves by
  ``-G_ij`` times row ``j``, hence ``dp_i/dphi_j = -2 G_ij (b_i . b_j)`` and
  ``dq_i/dphi_j = -2 G_ij (c_i . c_j)``: the whole Jacobian is two Hadamard
  products of 6 x 6 matrices, batched over any leading axes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cobot.attainable import Attainability, analyse
from cobot.vehicle import hexarotor_matrix

Array = NDArray[np.float64]

#: Value given to ``p_i`` and ``q_i`` where ``A`` is singular (no holonomy).
SINGULAR_VALUE = 1e12


@dataclass(frozen=True)
class DesignProblem:
    """Parameters of the layout optimisation (paper: d = 0.16 m, K2/K1 = 0.01 m, 60 deg)."""

    d_m: float = 0.16  # distance of each rotor from the centre of mass
    ratio_m: float = 0.01  # K2 / K1 of the propeller
    phi_max_deg: float = 60.0  # |phi_i| <= phi_max
    n_rotors: int = 6

    def __post_init__(self) -> None:
        if not (math.isfinite(self.d_m) and self.d_m > 0):
            raise ValueError(f"d_m must be finite and > 0, got {self.d_m!r}")
        if not (math.isfinite(self.ratio_m) and self.ratio_m >= 0):
            raise ValueError(f"ratio_m must be finite and >= 0, got {self.ratio_m!r}")
        if not (math.isfinite(self.phi_max_deg) and 0 < self.phi_max_deg <= 90):
            raise ValueError(f"phi_max_deg must be in (0, 90], got {self.phi_max_deg!r}")
        if self.n_rotors != 6:
            raise ValueError(
                f"the optimiser needs a square actuation matrix: n_rotors must be 6, "
                f"got {self.n_rotors}"
            )

    @property
    def phi_max_rad(self) -> float:
        return math.radians(self.phi_max_deg)


def _signs(w: ArrayLike, n: int) -> NDArray[np.int64]:
    arr = np.asarray(w)
    if arr.shape != (n,):
        raise ValueError(f"w must have {n} signs, got shape {arr.shape}")
    if not np.all(np.isin(arr, (-1, 1))):
        raise ValueError(f"w must contain only -1 and 1, got {arr.tolist()}")
    return arr.astype(np.int64)


@dataclass(frozen=True, eq=False)
class SpinLayout:
    """The layout for one spin pattern ``w``: ``A(phi) = C cos(phi) + S sin(phi)``."""

    problem: DesignProblem
    w: tuple[int, ...]
    cos_part: Array  # (6, 6)
    sin_part: Array  # (6, 6)

    @classmethod
    def of(cls, problem: DesignProblem, w: ArrayLike) -> SpinLayout:
        signs = _signs(w, problem.n_rotors)
        n = problem.n_rotors
        c = hexarotor_matrix(np.zeros(n), signs, problem.d_m, problem.ratio_m)
        s = hexarotor_matrix(np.full(n, np.pi / 2), signs, problem.d_m, problem.ratio_m)
        return cls(problem, tuple(int(x) for x in signs), c, s)

    def matrix(self, phi_rad: ArrayLike) -> Array:
        """(..., 6, 6) actuation matrix for tilt angles (..., 6) in radians."""
        phi = np.asarray(phi_rad, dtype=float)[..., None, :]
        return self.cos_part * np.cos(phi) + self.sin_part * np.sin(phi)

    def objectives(self, phi_rad: ArrayLike) -> tuple[Array, Array]:
        """``p_i = ||b_i||^2`` and ``q_i = ||c_i||^2``, each (..., 6).

        Where ``A`` is singular both are :data:`SINGULAR_VALUE`.
        """
        inv, bad = _inverse(self.matrix(phi_rad))
        p = np.sum(inv[..., :3] ** 2, axis=-1)
        q = np.sum(inv[..., 3:] ** 2, axis=-1)
        if bad is not None:
            p[bad] = SINGULAR_VALUE
            q[bad] = SINGULAR_VALUE
        return p, q

    def objectives_and_jacobians(self, phi_rad: ArrayLike) -> tuple[Array, Array, Array, Array]:
        """``p``, ``q`` (..., 6) and ``dp/dphi``, ``dq/dphi`` (..., 6, 6), row i = d(p_i).

        Gradients are per radian. Where ``A`` is singular the values are
        :data:`SINGULAR_VALUE` and the gradients zero. (This is the inner loop
        of every solver here: kept to a dozen numpy calls.)
        """
        phi = np.asarray(phi_rad, dtype=float)[..., None, :]
        cph, sph = np.cos(phi), np.sin(phi)
        inv, bad = _inverse(self.cos_part * cph + self.sin_part * sph)
        g = inv @ (self.sin_part * cph - self.cos_part * sph)
        b, c = inv[..., :3], inv[..., 3:]
        gram_b = b @ np.swapaxes(b, -1, -2)
        gram_c = c @ np.swapaxes(c, -1, -2)
        p = np.diagonal(gram_b, axis1=-2, axis2=-1).copy()
        q = np.diagonal(gram_c, axis1=-2, axis2=-1).copy()
        g *= -2.0
        dp = g * gram_b
        dq = g * gram_c
        if bad is not None:
            p[bad] = SINGULAR_VALUE
            q[bad] = SINGULAR_VALUE
            dp[bad] = 0.0
            dq[bad] = 0.0
        return p, q, dp, dq


def _inverse(a: Array) -> tuple[Array, NDArray[np.bool_] | None]:
    """Batched inverse, and a mask of the singular matrices (None when there are none)."""
    try:
        return np.linalg.inv(a), None
    except np.linalg.LinAlgError:
        pass
    # Rare: invert the regular ones only (rank-deficient layouts, e.g. all phi = 0).
    flat = a.reshape(-1, 6, 6)
    out = np.zeros_like(flat)
    bad = np.zeros(len(flat), dtype=bool)
    for k, m in enumerate(flat):
        try:
            out[k] = np.linalg.inv(m)
        except np.linalg.LinAlgError:
            bad[k] = True
    return out.reshape(a.shape), bad.reshape(a.shape[:-2])


def design_pq(phi_deg: ArrayLike, w: ArrayLike, problem: DesignProblem) -> tuple[float, float]:
    """``(max_i p_i, max_i q_i)`` of one design; angles in degrees."""
    p, q = SpinLayout.of(problem, w).objectives(np.radians(np.asarray(phi_deg, dtype=float)))
    return float(p.max()), float(q.max())


@dataclass(frozen=True)
class LayoutReport:
    """What :func:`evaluate_layout` finds for one radial layout (units of K1 and K1 m)."""

    phi_deg: tuple[float, ...]
    w: tuple[int, ...]
    d_m: float
    ratio_m: float
    attainability: Attainability

    @property
    def p(self) -> float | None:
        """``max_i ||b_i||^2 = 1 / F_max^2`` (None if not holonomic)."""
        f = self.attainability.F_max
        return 1.0 / f**2 if f > 0 else None

    @property
    def q(self) -> float | None:
        """``max_i ||c_i||^2 = 1 / M_max^2`` (None if not holonomic)."""
        m = self.attainability.M_max
        return 1.0 / m**2 if m > 0 else None

    def as_dict(self) -> dict[str, object]:
        a = self.attainability.as_dict()
        cond = a["condition_number"]
        return {
            "phi": list(self.phi_deg),
            "w": list(self.w),
            "d": self.d_m,
            "ratio": self.ratio_m,
            **a,
            # JSON has no infinity: a singular layout has no condition number.
            "condition_number": cond if math.isfinite(float(cond)) else None,  # type: ignore[arg-type]
            "p": self.p,
            "q": self.q,
        }


def evaluate_layout(
    phi_deg: ArrayLike, w: ArrayLike, d_m: float = 0.16, ratio_m: float = 0.01
) -> LayoutReport:
    """F^max, M^max, rank, condition number and worst directions of a radial layout.

    Any number N of rotors (azimuths ``2 pi i / N``); the attainable set is
    exact for N != 6 too (:func:`cobot.attainable.analyse`). A rank-deficient
    layout is reported (``holonomic`` False), not raised.
    """
    phi = np.asarray(phi_deg, dtype=float)
    signs = _signs(w, phi.shape[0]) if phi.ndim == 1 else None
    if signs is None:
        raise ValueError(f"phi must be a 1-D list of angles, got shape {phi.shape}")
    a = hexarotor_matrix(np.radians(phi), signs, d_m, ratio_m)
    return LayoutReport(
        tuple(float(x) for x in phi),
        tuple(int(x) for x in signs),
        float(d_m),
        float(ratio_m),
        analyse(a),
    )
