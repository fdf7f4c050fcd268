"""3-vectors and 3x3 matrices as plain float tuples, for the per-tick paths.

At this size a numpy call costs about 1 us, more than the arithmetic: the
autopilot's hot path (``robot_agent`` controller, reference trajectory, safety
filter) works in these instead. Row-major: ``M3`` is a tuple of three rows.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

V3 = tuple[float, float, float]
M3 = tuple[V3, V3, V3]


def rows3(m: NDArray[np.float64]) -> M3:
    """A (3, 3) array as a tuple of rows."""
    a, b, c = m.tolist()
    return (tuple(a), tuple(b), tuple(c))  # type: ignore[return-value]


def mv3(m: M3, x: V3) -> V3:
    """``m x``."""
    x0, x1, x2 = x
    return tuple(r0 * x0 + r1 * x1 + r2 * x2 for r0, r1, r2 in m)  # type: ignore[return-value]


def mtv3(m: M3, x: V3) -> V3:
    """``m^T x``."""
    (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = m
    x0, x1, x2 = x
    return (a0 * x0 + b0 * x1 + c0 * x2, a1 * x0 + b1 * x1 + c1 * x2, a2 * x0 + b2 * x1 + c2 * x2)


def mm3(a: M3, b: M3) -> M3:
    """``a b``."""
    (b00, b01, b02), (b10, b11, b12), (b20, b21, b22) = b
    return tuple(  # type: ignore[return-value]
        (
            r0 * b00 + r1 * b10 + r2 * b20,
            r0 * b01 + r1 * b11 + r2 * b21,
            r0 * b02 + r1 * b12 + r2 * b22,
        )
        for r0, r1, r2 in a
    )


def mtm3(a: M3, b: M3) -> M3:
    """``a^T b``."""
    cols = tuple(zip(*a, strict=True))
    return tuple(  # type: ignore[return-value]
        (
            c[0] * b[0][0] + c[1] * b[1][0] + c[2] * b[2][0],
            c[0] * b[0][1] + c[1] * b[1][1] + c[2] * b[2][1],
            c[0] * b[0][2] + c[1] * b[1][2] + c[2] * b[2][2],
        )
        for c in cols
    )


def dot3(a: Sequence[float], b: Sequence[float]) -> float:
    """``a . b``."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def cross3(a: Sequence[float], b: Sequence[float]) -> V3:
    """``a x b``."""
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def hat3(v: V3) -> M3:
    """The skew matrix of ``v``: ``hat3(v) x = v x x``."""
    x, y, z = v
    return ((0.0, -z, y), (z, 0.0, -x), (-y, x, 0.0))
