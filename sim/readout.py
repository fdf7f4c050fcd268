"""The world's readings: true states, sensor readings, sensed crew, rotor forces, momentum.

Functions over the world's tables (:class:`sim.tables.WorldTables`) that change
nothing; :class:`sim.world.World` answers its reading methods with them. The
conventions: the module docstring of :mod:`sim.world`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from sim import forces
from sim.api import FREE_KINDS, NeighbourBatch, SensedObstacle
from sim.bodies import sense_crew
from sim.sensors import StateBatch, apply_noise
from sim.tables import WorldTables

Array = NDArray[np.float64]


def truth_batch(t: WorldTables, body_ids: Sequence[str] | None = None) -> StateBatch:
    """True states of several bodies (default: all, in the order they were added).

    The contract: :meth:`sim.api.WorldAPI.truth_batch`.
    """
    ids = tuple(t.bodies) if body_ids is None else tuple(body_ids)
    row = t.ph.row
    if not t.docks and not t.crew:
        rows = np.array([row[t.body(b).body_id] for b in ids], dtype=np.intp)
        return StateBatch(ids, t.tick, t.time_s, *t.ph.states(rows))
    n = len(ids)
    p, v, w = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    free = [i for i, b in enumerate(ids) if t.body(b).kind in FREE_KINDS]
    if free:
        rows = np.array([row[ids[i]] for i in free], dtype=np.intp)
        p[free], v[free], q[free], w[free] = t.ph.states(rows)
    for i, b in enumerate(ids):
        if b in t.docks:
            p[i], q[i] = t.docks[b].position_m, t.docks[b].quat_wxyz
        elif b in t.crew:
            p[i], v[i] = t.crew[b].at(t.time_s)
    return StateBatch(ids, t.tick, t.time_s, p, v, q, w)


def sensors_batch(t: WorldTables, robot_ids: Sequence[str] | None = None) -> StateBatch:
    """Sensor readings of several robots (default: all, in the order they were added):
    the true state plus the configured noise, which depends only on (seed, robot id, tick)."""
    ids, rows = t.rows(robot_ids)
    p, v, q, w = t.ph.states(rows)
    noise = t.config.noise
    if not noise.is_zero and len(ids):
        keys = [t.noise_keys[r] for r in ids]
        z = t.draws.draw(t.config.seed, keys, t.tick)
        p, v, q, w = apply_noise(p, v, q, w, z, noise)
    return StateBatch(ids, t.tick, t.time_s, p, v, q, w)


def neighbours_batch(t: WorldTables) -> NeighbourBatch:
    """The other robots every robot senses now: one (R, R) distance matrix.

    The contract: :meth:`sim.api.WorldAPI.neighbours_batch`.
    """
    ids, rows = t.rows(None)
    cfg = t.config
    p, v = t.ph.states(rows)[:2]
    radius = np.array([math.hypot(b.radius_m, b.height_m / 2.0) for b in map(t.robot, ids)])
    n = len(ids)
    if n < 2 or cfg.max_neighbours == 0:
        return NeighbourBatch(ids, p, v, radius, ((),) * n)
    rel = p[None, :, :] - p[:, None, :]
    gap = np.sqrt(np.einsum("ijk,ijk->ij", rel, rel)) - radius[None, :]  # (R, R)
    np.fill_diagonal(gap, np.inf)
    order = np.argsort(gap, axis=1, kind="stable")[:, : cfg.max_neighbours]
    inside = np.take_along_axis(gap, order, axis=1) <= cfg.neighbour_range_m
    near = tuple(tuple(o[m].tolist()) for o, m in zip(order, inside, strict=True))
    return NeighbourBatch(ids, p, v, radius, near)


def obstacles_batch(
    t: WorldTables, robot_ids: Sequence[str] | None = None
) -> dict[str, tuple[SensedObstacle, ...]]:
    """The crew members each robot senses now (a proximity sensor's stand-in).

    The contract: :meth:`sim.api.WorldAPI.obstacles_batch`.
    """
    ids = tuple(t.robots) if robot_ids is None else tuple(robot_ids)
    cfg = t.config
    if not t.crew or not ids or cfg.max_obstacles == 0:
        return {}
    ids, rows = t.rows(ids)
    p_r = t.ph.states(rows)[0]
    crew = sorted(t.crew)  # by id: ties between equal distances break by id
    radius = [t.bodies[c].radius_m for c in crew]
    return sense_crew(ids, p_r, crew, [t.crew[c] for c in crew], radius, t.time_s, cfg)


def rotor_commands(t: WorldTables, robot_id: str) -> Array:
    """The rotors' commands over the last physics step, after clipping and lag, (N,)."""
    b = t.robot(robot_id)
    assert b.vehicle is not None  # every robot has one
    return t.ph.u_rotor[t.ph.row[b.body_id], : b.vehicle.n_rotors].copy()


def rotor_forces_world(t: WorldTables, robot_id: str) -> tuple[Array, Array]:
    """Each rotor's thrust now, in the world: points (N, 3) in m and forces (N, 3) in N."""
    vehicle = t.robot(robot_id).vehicle
    assert vehicle is not None
    s = truth_batch(t, [robot_id]).state(0)
    points, f, _ = forces.rotor_forces(vehicle, rotor_commands(t, robot_id))
    r = s.rotation
    return s.position_m + points @ r.T, f @ r.T


def momentum(t: WorldTables, body_ids: Sequence[str] | None = None) -> tuple[Array, Array]:
    """Linear momentum (3,) kg m/s and angular momentum about the world origin (3,)
    kg m^2/s of free bodies (default: all robots and payloads)."""
    ids = t.ph.order if body_ids is None else list(body_ids)
    rows = np.array([t.ph.row[t.free(b).body_id] for b in ids], dtype=np.intp)
    m = np.array([t.bodies[b].mass.mass_kg for b in ids])
    j = np.array([t.bodies[b].mass.inertia for b in ids]).reshape(len(ids), 3, 3)
    return t.ph.momentum(rows, m, j)


def attached_to(t: WorldTables, body_id: str) -> tuple[str, ...]:
    """Ids of the bodies welded to ``body_id`` (sorted), by attach or coupling."""
    t.body(body_id)
    return tuple(sorted(next(iter(k - {body_id})) for k in t.ph.welds if body_id in k))
