"""Physics steps per second of the World with per-rotor forces, against bare mj_step.

For 1, 10 and 100 robots (Space CoBots on a grid, every rotor commanded) this
times ``World.step`` (command validation and clipping, then per physics step:
``mj_step1``, rotor wrenches rotated into the world, ``mj_step2``) and, in the
same run on a copy of the same compiled model and state, a bare loop of
``mujoco.mj_step`` with no forces. It prints physics steps per second of both
and the ratio ours / bare (1.0 would mean the rotor forces cost nothing).

Run: ``.venv/bin/python benchmarks/world.py [--seconds S] [--repeats K]``
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np

from cobot.vehicle import space_cobot
from sim.config import WorldConfig
from sim.world import World


def grid_world(n_robots: int) -> World:
    """A world with ``n_robots`` CoBots 0.6 m apart on a grid inside the default module."""
    world = World(WorldConfig(seed=1))
    vehicle = space_cobot()
    xs = np.arange(-3.3, 3.31, 0.6)
    ys = np.arange(-2.4, 2.41, 0.6)
    zs = np.arange(0.0, 4.01, 0.6)
    points = [(x, y, z) for z in zs for y in ys for x in xs]
    if n_robots > len(points):
        raise ValueError(f"at most {len(points)} robots fit the grid")
    for k in range(n_robots):
        world.add_robot(f"r{k}", vehicle, points[k])
    return world


def time_ours(world: World, commands: dict[str, np.ndarray], periods: int) -> float:
    """Physics steps per second of World.step over ``periods`` control periods."""
    t0 = time.perf_counter()
    for _ in range(periods):
        world.step(commands)
    return periods * world.config.substeps / (time.perf_counter() - t0)


def time_bare(model: mujoco.MjModel, data: mujoco.MjData, steps: int) -> float:
    t0 = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(model, data)
    return steps / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="simulated seconds per timing")
    parser.add_argument("--repeats", type=int, default=5, help="timings per case (best is kept)")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    print(f"{'robots':>6} {'ours steps/s':>13} {'bare steps/s':>13} {'ratio':>6}")
    for n in (1, 10, 100):
        world = grid_world(n)
        # every rotor commanded, as a pure yaw moment of random sign: the robots spin in
        # place (symmetric about z, so no precession) and never touch, as in bare's copy
        yaw = np.linalg.solve(world.vehicle("r0").effectiveness(), [0, 0, 0, 0, 0, 1.0])
        yaw *= 0.3 / np.abs(yaw).max()
        commands = {rid: rng.choice([-1.0, 1.0]) * yaw for rid in world.robot_ids}
        periods = max(1, round(args.seconds / world.config.control_period_s))
        world.step(commands)  # warm-up
        model = world.mj_model
        bare_data = mujoco.MjData(model)
        mujoco.mj_copyData(bare_data, model, world.mj_data)
        steps = periods * world.config.substeps
        ours = bare = 0.0
        for _ in range(args.repeats):  # interleaved, best of each: fair under shared load
            ours = max(ours, time_ours(world, commands, periods))
            bare = max(bare, time_bare(model, bare_data, steps))
        assert world.mj_data.ncon == 0, "robots touched: the benchmark's premise broke"
        print(f"{n:>6} {ours:>13.0f} {bare:>13.0f} {ours / bare:>6.2f}")


if __name__ == "__main__":
    main()
