"""Rigid-body state and motion references shared by every process."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from cobot.so3 import quat_to_rot
from cobot.validators import vector as _vec

Array = NDArray[np.float64]
_EYE3 = np.eye(3)


@dataclass(frozen=True)
class RigidBodyState:
    """Pose and twist of a body: world position and velocity, body-to-world
    quaternion ``(w, x, y, z)``, body-frame angular velocity."""

    position_m: Array
    velocity_m_s: Array
    quat_wxyz: Array
    omega_rad_s: Array

    def __post_init__(self) -> None:
        object.__setattr__(self, "position_m", _vec(self.position_m, 3, "position_m"))
        object.__setattr__(self, "velocity_m_s", _vec(self.velocity_m_s, 3, "velocity_m_s"))
        q = _vec(self.quat_wxyz, 4, "quat_wxyz")
        if np.linalg.norm(q) < 1e-9:
            raise ValueError("quat_wxyz must be non-zero")
        object.__setattr__(self, "quat_wxyz", q / np.linalg.norm(q))
        object.__setattr__(self, "omega_rad_s", _vec(self.omega_rad_s, 3, "omega_rad_s"))

    @property
    def rotation(self) -> Array:
        """Body-to-world rotation matrix (3, 3)."""
        return quat_to_rot(self.quat_wxyz)

    @staticmethod
    def at_rest(
        position_m: object = (0.0, 0.0, 0.0), quat_wxyz: object = (1.0, 0.0, 0.0, 0.0)
    ) -> RigidBodyState:
        return RigidBodyState(
            np.asarray(position_m, float), np.zeros(3), np.asarray(quat_wxyz, float), np.zeros(3)
        )


@dataclass(frozen=True)
class Reference:
    """Desired motion at one instant (world frame; ``omega`` in the desired body frame)."""

    position_m: Array
    velocity_m_s: Array = field(default_factory=lambda: np.zeros(3))
    acceleration_m_s2: Array = field(default_factory=lambda: np.zeros(3))
    rotation: Array = field(default_factory=lambda: np.eye(3))
    omega_rad_s: Array = field(default_factory=lambda: np.zeros(3))
    omega_dot_rad_s2: Array = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        for name in (
            "position_m",
            "velocity_m_s",
            "acceleration_m_s2",
            "omega_rad_s",
            "omega_dot_rad_s2",
        ):
            object.__setattr__(self, name, _vec(getattr(self, name), 3, name))
        r = np.asarray(self.rotation, dtype=float)
        if r.shape != (3, 3) or not math.isfinite(float(np.sum(r * r))):
            raise ValueError("rotation must be a finite 3x3 matrix")
        if float(np.abs(r.T @ r - _EYE3).max()) > 1e-6 or np.linalg.det(r) < 0:
            raise ValueError("rotation must be a proper rotation matrix")
        object.__setattr__(self, "rotation", r)


def _trusted_state(p: Array, v: Array, q: Array, w: Array) -> RigidBodyState:
    """A :class:`RigidBodyState` of (3,), (3,), unit (4,), (3,) float arrays the caller
    computed from checked values (no validation: the 100 Hz path builds several a tick).
    ``q`` must already be of unit norm."""
    s = object.__new__(RigidBodyState)
    object.__setattr__(s, "position_m", p)
    object.__setattr__(s, "velocity_m_s", v)
    object.__setattr__(s, "quat_wxyz", q)
    object.__setattr__(s, "omega_rad_s", w)
    return s


def _trusted_reference(p: Array, v: Array, a: Array, r: Array, w: Array, wd: Array) -> Reference:
    """A :class:`Reference` of finite float arrays the caller computed (no validation)."""
    s = object.__new__(Reference)
    d = s.__dict__
    d["position_m"], d["velocity_m_s"], d["acceleration_m_s2"] = p, v, a
    d["rotation"], d["omega_rad_s"], d["omega_dot_rad_s2"] = r, w, wd
    return s
