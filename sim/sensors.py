"""Sensor model: Gaussian noise on a rigid-body state, from a counter-based generator.

The noise of robot ``r`` at tick ``k`` is drawn from a Philox generator keyed by
``(seed, hash(r))`` with counter ``(0, k, 0, 0)``. So a reading depends only on
the seed, the robot's id, the tick and the true state: not on which other
robots exist, on the order robots are read in, or on how often a robot is read
(reading twice in one tick gives the same reading). That is what makes a run
reproducible bit for bit from its seed, whatever the process layout around it.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from cobot import so3
from cobot.state import RigidBodyState
from sim.config import SensorNoise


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


def add_noise(
    truth: RigidBodyState, noise: SensorNoise, rng: np.random.Generator
) -> RigidBodyState:
    """A noisy measurement of ``truth`` (see :class:`sim.config.SensorNoise`).

    Draws 12 standard normals, always in the same order (position, velocity,
    attitude, angular velocity) even where a std is zero, so changing one std
    leaves the other quantities' noise unchanged.

    Returns
    -------
    RigidBodyState: position (m) and velocity (m/s) with per-world-axis noise;
    quaternion ``q_true * q(delta)`` with ``delta`` the body-frame rotation
    vector (rad); body-frame angular velocity (rad/s) with per-axis noise.
    """
    z = rng.standard_normal(12)
    p = truth.position_m + noise.position_std_m * z[0:3]
    v = truth.velocity_m_s + noise.velocity_std_m_s * z[3:6]
    delta = np.radians(noise.attitude_std_deg) * z[6:9]
    angle = float(np.linalg.norm(delta))
    if angle > 0.0:
        dq = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * delta / angle])
        q = so3.quat_mul(truth.quat_wxyz, dq)
    else:
        q = truth.quat_wxyz
    w = truth.omega_rad_s + np.radians(noise.omega_std_deg_s) * z[9:12]
    return RigidBodyState(p, v, q, w)


@dataclass(frozen=True)
class SensorReading:
    """What a robot's sensors report at one tick: the noisy state and the clock."""

    robot_id: str
    tick: int
    time_s: float
    state: RigidBodyState
