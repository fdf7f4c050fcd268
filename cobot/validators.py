"""Checks of numbers and vectors handed to constructors, with errors naming the value.

One place for what each module used to write for itself (``_positive``,
``_nonneg``, ``_fraction``, ``_vec``, ``_unit``): every check returns the value
in canonical form (a float, a float64 array) or raises :class:`ValueError`
``"<name> must be ..., got <value>"``. Messages on the wire are checked by
:mod:`cobot.wire` instead; scenario files by :mod:`cobot.scenario` (with the
file position in the error).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def number(x: object, name: str) -> float:
    """``x`` as a float if it is a real number (not a bool), else ValueError."""
    if isinstance(x, (bool, np.bool_)):
        raise ValueError(f"{name} must be a number, got {x!r}")
    try:
        return float(x)  # type: ignore[arg-type]
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"{name} must be a number, got {x!r}") from None


def positive(x: object, name: str, allow_inf: bool = False) -> float:
    """A finite number > 0 (``allow_inf``: or ``math.inf``, meaning "no limit")."""
    v = number(x, name)
    if not v > 0 or (math.isinf(v) and not allow_inf):
        raise ValueError(f"{name} must be {'' if allow_inf else 'finite and '}> 0, got {x!r}")
    return v


def nonneg(x: object, name: str) -> float:
    """A finite number >= 0."""
    v = number(x, name)
    if not (math.isfinite(v) and v >= 0):
        raise ValueError(f"{name} must be finite and >= 0, got {x!r}")
    return v


def fraction(x: object, name: str) -> float:
    """A number in [0, 1]."""
    v = nonneg(x, name)
    if v > 1:
        raise ValueError(f"{name} must be in [0, 1], got {x!r}")
    return v


def vector(x: object, n: int, name: str) -> Array:
    """``n`` finite numbers as a float64 array of shape ``(n,)`` (input flattened).

    Hot path (the 100 Hz state constructors): one dot product decides finiteness
    unless it overflows, which only finite but huge entries make.
    """
    try:
        a = np.asarray(x, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {n} finite numbers, got {x!r}") from None
    if a.shape != (n,) or (not math.isfinite(float(a.dot(a))) and not bool(np.isfinite(a).all())):
        raise ValueError(f"{name} must be {n} finite numbers, got {x!r}")
    return a


def vec3(x: object, name: str) -> Array:
    """Three finite numbers (see :func:`vector`)."""
    return vector(x, 3, name)


def unit(x: object, name: str, tol: float = 1e-3) -> Array:
    """A 3-vector of norm 1 within ``tol``, returned normalised."""
    a = vector(x, 3, name)
    norm = float(np.linalg.norm(a))
    if abs(norm - 1.0) > tol:
        raise ValueError(f"{name} must be a unit vector, got {x!r} (norm {norm:.6g})")
    return a / norm


def direction(x: object, name: str) -> Array:
    """A finite non-zero 3-vector, returned normalised (any length is accepted)."""
    try:
        a = np.asarray(x, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        a = np.zeros(0)
    norm = float(np.linalg.norm(a)) if a.shape == (3,) else 0.0
    if a.shape != (3,) or not math.isfinite(norm) or norm < 1e-9:
        raise ValueError(f"{name} must be a finite non-zero 3-vector, got {x!r}")
    return a / norm
