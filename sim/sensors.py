"""Sensor model: Gaussian noise on rigid-body states, from a counter-based generator.

The noise of robot ``r`` at tick ``k`` is drawn from a Philox generator keyed by
``(seed, hash(r))`` with counter ``(0, k, 0, 0)``. So a reading depends only on
the seed, the robot's id, the tick and the true state: not on which other
robots exist, on the order robots are read in, or on how often a robot is read
(reading twice in one tick gives the same reading). That is what makes a run
reproducible bit for bit from its seed, whatever the process layout around it.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cobot import so3
from cobot.state import RigidBodyState
from sim.config import SensorNoise

Array = NDArray[np.float64]

#: Standard normals per robot and tick: position, velocity, attitude, angular velocity.
DRAWS_PER_READING = 12


def robot_key(robot_id: str) -> int:
    """A stable 64-bit hash of a robot id (Python's ``hash`` is salted per process)."""
    return int.from_bytes(hashlib.blake2b(robot_id.encode(), digest_size=8).digest(), "little")


def noise_generator(seed: int, robot_id: str, tick: int) -> np.random.Generator:
    """The generator of one robot's sensor noise at one tick.

    Draws advance the first counter word; ticks sit in the second, so streams
    of different ticks never overlap (fewer than 2^64 draws per tick).
    """
    if tick < 0:
        raise ValueError(f"tick must be >= 0, got {tick}")
    key = np.array([seed, robot_key(robot_id)], dtype=np.uint64)
    counter = np.array([0, tick, 0, 0], dtype=np.uint64)
    return np.random.Generator(np.random.Philox(key=key, counter=counter))


class NoiseDraws:
    """The same draws as :func:`noise_generator`, for many robots at once, faster.

    Re-keys one Philox bit generator per robot by setting its state (about 3 us)
    instead of building a new generator (about 9 us).
    """

    def __init__(self) -> None:
        self._bits = np.random.Philox()
        self._gen = np.random.Generator(self._bits)
        self._empty = np.zeros(4, dtype=np.uint64)

    def draw(self, seed: int, keys: Sequence[int], tick: int) -> Array:
        """(R, 12) standard normals for the robots with these :func:`robot_key` values."""
        if tick < 0:
            raise ValueError(f"tick must be >= 0, got {tick}")
        out = np.empty((len(keys), DRAWS_PER_READING))
        for i, key in enumerate(keys):
            self._bits.state = {
                "bit_generator": "Philox",
                "state": {
                    "counter": np.array([0, tick, 0, 0], dtype=np.uint64),
                    "key": np.array([seed, key], dtype=np.uint64),
                },
                "buffer": self._empty,
                "buffer_pos": 4,
                "has_uint32": 0,
                "uinteger": 0,
            }
            out[i] = self._gen.standard_normal(DRAWS_PER_READING)
        return out


def apply_noise(
    position_m: Array,
    velocity_m_s: Array,
    quat_wxyz: Array,
    omega_rad_s: Array,
    z: Array,
    noise: SensorNoise,
) -> tuple[Array, Array, Array, Array]:
    """Noisy measurements of R states from (R, 12) standard normals ``z``.

    Parameters
    ----------
    position_m, velocity_m_s, omega_rad_s : (R, 3) true values (world, world, body frame).
    quat_wxyz : (R, 4) true body-to-world attitudes.
    z : (R, 12) standard normals in the order position, velocity, attitude, omega.

    Returns
    -------
    position (R, 3) m and velocity (R, 3) m/s with per-world-axis noise; attitude
    (R, 4) ``q_true * q(delta)`` with ``delta`` the body-frame rotation vector of
    per-axis std ``attitude_std_deg``; body-frame angular velocity (R, 3) rad/s.
    """
    p = position_m + noise.position_std_m * z[:, 0:3]
    v = velocity_m_s + noise.velocity_std_m_s * z[:, 3:6]
    delta = np.radians(noise.attitude_std_deg) * z[:, 6:9]
    angle = np.linalg.norm(delta, axis=1, keepdims=True)
    safe = np.where(angle > 0.0, angle, 1.0)
    dq = np.concatenate([np.cos(angle / 2), np.sin(angle / 2) * delta / safe], axis=1)
    q = so3.quat_mul(quat_wxyz, dq)
    w = omega_rad_s + np.radians(noise.omega_std_deg_s) * z[:, 9:12]
    return p, v, q, w


def add_noise(
    truth: RigidBodyState, noise: SensorNoise, rng: np.random.Generator
) -> RigidBodyState:
    """A noisy measurement of one state (see :func:`apply_noise`).

    Always draws the 12 normals in the same order, even where a std is zero, so
    changing one std leaves the other quantities' noise unchanged.
    """
    z = rng.standard_normal(DRAWS_PER_READING)[None, :]
    p, v, q, w = apply_noise(
        truth.position_m[None],
        truth.velocity_m_s[None],
        truth.quat_wxyz[None],
        truth.omega_rad_s[None],
        z,
        noise,
    )
    return RigidBodyState(p[0], v[0], q[0], w[0])


@dataclass(frozen=True)
class SensorReading:
    """What a robot's sensors report at one tick: the noisy state and the clock."""

    robot_id: str
    tick: int
    time_s: float
    state: RigidBodyState


@dataclass(frozen=True)
class StateBatch:
    """States of several bodies at one tick, as arrays (row ``i`` is ``ids[i]``).

    What a server publishes from: no per-body objects on the hot path.
    Conventions as :class:`cobot.state.RigidBodyState`.
    """

    ids: tuple[str, ...]
    tick: int
    time_s: float
    position_m: Array  # (B, 3)
    velocity_m_s: Array  # (B, 3)
    quat_wxyz: Array  # (B, 4)
    omega_rad_s: Array  # (B, 3)

    def __len__(self) -> int:
        return len(self.ids)

    def state(self, i: int) -> RigidBodyState:
        """Row ``i`` as a :class:`RigidBodyState`."""
        return RigidBodyState(
            self.position_m[i], self.velocity_m_s[i], self.quat_wxyz[i], self.omega_rad_s[i]
        )
