"""Step-response and tracking metrics on sampled error signals (pure).

All functions take a time vector ``t`` (T,) in seconds and an error signal
``e`` (T, 3) (position error in metres, or attitude error vector), sampled on
the same grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


def settling_time(
    t: ArrayLike, e: ArrayLike, band: float = 0.02, reference: float | None = None
) -> float:
    """First time after which ``|e|`` stays within ``band * reference``.

    Parameters
    ----------
    t : (T,) times, s.
    e : (T,) or (T, k) error; the norm over the last axis is used for (T, k).
    band : fraction of ``reference`` (2 % by default).
    reference : the size of the step; default ``|e(0)|``.

    Returns
    -------
    Settling time in seconds from ``t[0]``, or ``inf`` if it never settles.
    """
    t = np.asarray(t, dtype=float)
    e = np.asarray(e, dtype=float)
    mag = np.linalg.norm(e, axis=-1) if e.ndim == 2 else np.abs(e)
    ref = float(mag[0]) if reference is None else float(reference)
    if ref == 0.0:
        return 0.0
    outside = np.nonzero(mag > band * ref)[0]
    if outside.size == 0:
        return 0.0
    last = outside[-1]
    if last == len(t) - 1:
        return float("inf")
    return float(t[last + 1] - t[0])


def overshoot(e: ArrayLike) -> float:
    """Largest overshoot past the target as a fraction of the initial error.

    Per axis with a non-negligible initial error: ``max(-e_i sign(e_i(0))) / |e_i(0)|``;
    the largest over the axes (0 if it never crosses).
    """
    e = np.asarray(e, dtype=float)
    e = e[:, None] if e.ndim == 1 else e
    e0 = e[0]
    out = 0.0
    for i in range(e.shape[1]):
        if abs(e0[i]) > 1e-9 * max(1.0, np.abs(e0).max()):
            out = max(out, float(np.max(-e[:, i] * np.sign(e0[i])) / abs(e0[i])))
    return max(out, 0.0)


def rms(e: ArrayLike) -> float:
    """Root mean square of ``|e|`` over the samples."""
    e = np.asarray(e, dtype=float)
    mag = np.linalg.norm(e, axis=-1) if e.ndim == 2 else np.abs(e)
    return float(np.sqrt(np.mean(mag**2)))


@dataclass(frozen=True)
class AxisConvergence:
    """How alike the per-axis normalised error curves ``e_i(t) / e_i(0)`` are."""

    settling_s: tuple[float, ...]  # 2 % settling time per axis (of its own step)
    spread: float  # (max - min) / mean of the per-axis settling times
    max_curve_gap: float  # max over t and axis pairs of |e_i/e_i0 - e_j/e_j0|

    def as_dict(self) -> dict[str, object]:
        return {
            "settling_s": list(self.settling_s),
            "spread": self.spread,
            "max_curve_gap": self.max_curve_gap,
        }


def axis_convergence(t: ArrayLike, e: ArrayLike, band: float = 0.02) -> AxisConvergence:
    """Per-axis normalised convergence of a (T, 3) error from a step."""
    t = np.asarray(t, dtype=float)
    e = np.asarray(e, dtype=float)
    e0 = e[0]
    axes = [i for i in range(e.shape[1]) if abs(e0[i]) > 1e-6 * max(1e-12, np.abs(e0).max())]
    norm = np.stack([e[:, i] / e0[i] for i in axes], axis=1)
    ts = tuple(settling_time(t, norm[:, k], band, 1.0) for k in range(norm.shape[1]))
    finite = [x for x in ts if np.isfinite(x)]
    spread = (
        float("inf")
        if len(finite) < len(ts)
        else (float((max(ts) - min(ts)) / np.mean(ts)) if np.mean(ts) > 0 else 0.0)
    )
    gap = float(np.max(norm.max(axis=1) - norm.min(axis=1))) if norm.shape[1] > 1 else 0.0
    return AxisConvergence(ts, spread, gap)
