"""Typed ndarray layer for rotations (see :mod:`cobot.conventions`).

All functions are pure and take/return plain ``numpy`` arrays. Quaternions
are scalar-first ``(w, x, y, z)``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

Vec3 = NDArray[np.float64]
Mat3 = NDArray[np.float64]
Quat = NDArray[np.float64]


def hat(v: ArrayLike) -> Mat3:
    """Skew-symmetric matrix ``S(v)`` with ``S(v) @ a == cross(v, a)``.

    Parameters
    ----------
    v : (..., 3) array
    Returns
    -------
    (..., 3, 3) array
    """
    v = np.asarray(v, dtype=float)
    z = np.zeros(v.shape[:-1])
    return np.stack(
        [
            np.stack([z, -v[..., 2], v[..., 1]], -1),
            np.stack([v[..., 2], z, -v[..., 0]], -1),
            np.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


def vee(m: ArrayLike) -> Vec3:
    """Inverse of :func:`hat`: the vector of a skew-symmetric (..., 3, 3) matrix."""
    m = np.asarray(m, dtype=float)
    return np.stack([m[..., 2, 1], m[..., 0, 2], m[..., 1, 0]], -1)


def quat_normalize(q: ArrayLike) -> Quat:
    """Unit quaternion with non-negative scalar part (a canonical sign)."""
    q = np.asarray(q, dtype=float)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n == 0) or not np.all(np.isfinite(q)):
        raise ValueError("quaternion must be finite and non-zero")
    q = q / n
    return np.where(q[..., :1] < 0, -q, q)


def quat_to_rot(q: ArrayLike) -> Mat3:
    """Rotation matrix of a unit quaternion ``(w, x, y, z)``, shape (..., 3, 3)."""
    q = np.asarray(q, dtype=float)
    if q.shape == (4,):  # the common single-quaternion case, ~10x faster than stacking
        n = np.sqrt(q @ q)
        w, x, y, z = (q / n).tolist()
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def quat_to_rot_floats(
    q: tuple[float, float, float, float] | list[float],
) -> tuple[tuple[float, float, float], ...]:
    """:func:`quat_to_rot` of one quaternion in plain floats: the rows (3 tuples).

    The same formula (normalised first); ~10x cheaper than the numpy version for
    the per-tick path. ``q`` must be finite and non-zero (not checked)."""
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def rot_to_quat(r: ArrayLike) -> Quat:
    """Unit quaternion ``(w, x, y, z)`` (w >= 0) of a (3, 3) rotation matrix."""
    r = np.asarray(r, dtype=float)
    tr = np.trace(r)
    # Shepperd's method: branch on the largest diagonal term for accuracy.
    if tr > 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    return quat_normalize(np.array(q))


def quat_mul(a: ArrayLike, b: ArrayLike) -> Quat:
    """Hamilton product ``a * b`` of (..., 4) quaternions."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    w1, x1, y1, z1 = np.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        -1,
    )


def axis_angle_to_rot(axis: ArrayLike, angle_rad: float) -> Mat3:
    """Rodrigues' formula for a rotation of ``angle_rad`` about ``axis`` (3,)."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    k = hat(a)
    return np.eye(3) + np.sin(angle_rad) * k + (1 - np.cos(angle_rad)) * (k @ k)


def euler_xyz_to_rot(roll_pitch_yaw_deg: ArrayLike) -> Mat3:
    """Intrinsic XYZ Euler angles in degrees -> (3, 3) rotation matrix."""
    r, p, y = np.radians(np.asarray(roll_pitch_yaw_deg, dtype=float))
    return (
        axis_angle_to_rot([1, 0, 0], r)
        @ axis_angle_to_rot([0, 1, 0], p)
        @ axis_angle_to_rot([0, 0, 1], y)
    )


def rot_to_euler_xyz(r: ArrayLike) -> Vec3:
    """(3, 3) rotation matrix -> intrinsic XYZ Euler angles in degrees."""
    r = np.asarray(r, dtype=float)
    pitch = np.arcsin(np.clip(r[0, 2], -1.0, 1.0))
    roll = np.arctan2(-r[1, 2], r[2, 2])
    yaw = np.arctan2(-r[0, 1], r[0, 0])
    return np.degrees([roll, pitch, yaw])


def rotation_angle(r: ArrayLike) -> float:
    """Angle in radians of a rotation matrix (geodesic distance from identity)."""
    c = (np.trace(np.asarray(r, dtype=float)) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def rot_between(a: ArrayLike, b: ArrayLike) -> Mat3:
    """Smallest rotation taking unit vector ``a`` to unit vector ``b``."""
    a = np.asarray(a, dtype=float) / np.linalg.norm(a)
    b = np.asarray(b, dtype=float) / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if c < -1.0 + 1e-12:
        # Antiparallel: any axis orthogonal to a.
        perp = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(perp) < 1e-6:
            perp = np.cross(a, [0.0, 1.0, 0.0])
        return axis_angle_to_rot(perp, np.pi)
    k = hat(v)
    return np.eye(3) + k + k @ k / (1.0 + c)
