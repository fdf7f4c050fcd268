"""Physics steps per second of the planar world (sim/planar.py) against bare pymunk.

For 1, 10 and 100 Space CoBots on the air-bearing table (upright, on a grid, every
rotor commanded) this times ``PlanarWorld.step`` (command checks, per physics step:
one batch read of the bodies' angles, the rotor forces projected onto the table in
numpy, one batch write of forces and torques, ``space.step``; after each control
period the state written back, the bearings' loads, batteries, the coupling check and
the contact episodes) and, in the same run, a bare pymunk space holding the same
bodies (the same circles, masses and moments, the same walls) stepped with a constant
force per body set through the same batch API each step. It prints physics steps per
second of both and the ratio ours / bare (1.0: the world's projection and bookkeeping
cost nothing). Timings alternate between the two, best of ``--repeats``.

Run: ``.venv/bin/python benchmarks/planar.py [--seconds S] [--repeats K]``
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import pymunk
import pymunk.batch as pb

from cobot.scenario import ModuleBox
from cobot.vehicle import space_cobot
from sim.config import WorldConfig
from sim.planar import PlanarWorld

TABLE = ModuleBox((-4.0, -3.0, -0.5), (4.0, 3.0, 1.0))


def grid_table(n_robots: int) -> PlanarWorld:
    """A table with ``n_robots`` upright CoBots 0.6 m apart on a grid."""
    world = PlanarWorld(WorldConfig(kind="planar", module=TABLE, seed=1))
    v = space_cobot()
    points = [(x, y) for y in np.arange(-2.7, 2.71, 0.6) for x in np.arange(-3.6, 3.61, 0.6)]
    if n_robots > len(points):
        raise ValueError(f"at most {len(points)} robots fit the table")
    for k in range(n_robots):
        world.add_robot(f"r{k}", v, (*points[k], v.height_m / 2 + 0.002))
    return world


def bare_space(world: PlanarWorld) -> tuple[pymunk.Space, pb.Buffer]:
    """The same bodies in a plain pymunk space, and a force buffer for them."""
    v = space_cobot()
    space = pymunk.Space()
    space.iterations = 20
    lo, hi = TABLE.min_m, TABLE.max_m
    corners = [(lo[0], lo[1]), (hi[0], lo[1]), (hi[0], hi[1]), (lo[0], hi[1])]
    for a, b in zip(corners, corners[1:] + corners[:1], strict=True):
        space.add(pymunk.Segment(space.static_body, a, b, 0.1))
    for r in world.robot_ids:
        s = world.truth(r)
        body = pymunk.Body(v.mass.mass_kg, float(np.asarray(v.mass.inertia)[2][2]))
        body.position = (float(s.position_m[0]), float(s.position_m[1]))
        shape = pymunk.Circle(body, v.radius_m)
        shape.friction = shape.elasticity = 0.0
        space.add(body, shape)
    buf = pb.Buffer()
    pb.get_space_bodies(space, pb.BodyFields.BODY_ID, buf)
    n = len(memoryview(buf.int_buf()).cast("P"))
    forces = np.tile([0.2, 0.1, 0.01], (n, 1))  # force x, y and torque per record
    out = pb.Buffer()
    out.set_float_buf(forces.reshape(-1))  # the buffer keeps the array exported (alive)
    return space, out


def time_ours(world: PlanarWorld, commands: dict[str, np.ndarray], periods: int) -> float:
    t0 = time.process_time()
    for _ in range(periods):
        world.step(commands)
    return periods * world.config.substeps / (time.process_time() - t0)


def time_bare(space: pymunk.Space, forces: pb.Buffer, steps: int, dt: float) -> float:
    fields = pb.BodyFields.FORCE | pb.BodyFields.TORQUE
    t0 = time.process_time()
    for _ in range(steps):
        pb.set_space_bodies(space, fields, forces)
        space.step(dt)
    return steps / (time.process_time() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=1.0, help="simulated seconds per timing")
    parser.add_argument("--repeats", type=int, default=5, help="timings per case (best is kept)")
    args = parser.parse_args()
    a = space_cobot().effectiveness()
    # a small in-plane force and yaw torque: the robots drift slowly over the timing
    u = np.linalg.solve(a, [0.2, 0.1, 0.0, 0.0, 0.0, 0.01])
    print(f"{'robots':>6} {'ours steps/s':>13} {'bare steps/s':>13} {'ours/bare':>10}")
    for n in (1, 10, 100):
        world = grid_table(n)
        cfg = world.config
        periods = max(1, round(args.seconds / cfg.control_period_s))
        commands = {r: u for r in world.robot_ids}
        world.step(commands)  # builds the space
        space, forces = bare_space(world)
        ours, bare = 0.0, 0.0
        for _ in range(args.repeats):
            ours = max(ours, time_ours(world, commands, periods))
            bare = max(bare, time_bare(space, forces, periods * cfg.substeps, cfg.physics_dt_s))
        print(f"{n:>6} {ours:>13,.0f} {bare:>13,.0f} {ours / bare:>10.2f}")


if __name__ == "__main__":
    main()
