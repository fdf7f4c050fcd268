"""Physics steps per second of the World with per-rotor forces, against bare mj_step.

For 1, 10 and 100 robots (Space CoBots on a grid, every rotor commanded) this
times ``World.step`` (command validation and clipping, the rotor wrenches into
the robots' actuators, the physics of the control period, batteries, the
coupling check, contact episodes) and, in the same process, a bare loop of
``mujoco.mj_step`` on a model of the same bodies in the same state *without* the
world's rotor actuators (MuJoCo alone, no forces). It prints physics steps per
second of both (CPU time of this process, best of the repeats: the machine is
shared, and wall time would count the waits for a core) and the ratio ours /
bare (1.0 would mean the world costs nothing beyond MuJoCo's own step).

With ``--baseline REV`` it also times ``World.step`` of that git revision
(``git archive`` of ``cobot`` and ``sim`` into a temporary directory) and of
this tree in alternating worker processes, and prints the median ratio
new / baseline (above 1: this tree is faster).

Run: ``.venv/bin/python benchmarks/world.py [--seconds S] [--repeats K] [--baseline REV]``
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from _baseline import alternate

SIZES = (1, 10, 100)


def grid_world(n_robots: int) -> Any:  # a World of whichever tree is imported
    """A world with ``n_robots`` CoBots 0.6 m apart on a grid inside the default module."""
    from cobot.vehicle import space_cobot
    from sim.config import WorldConfig
    from sim.world import World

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


def bare_model(world: Any) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """The world's bodies in MuJoCo alone (no rotor actuators), in the world's state."""
    from sim import mjcf

    spec = mjcf.module_spec(world.config)
    for rid in world.robot_ids:
        v, s = world.vehicle(rid), world.truth(rid)
        mjcf.add_free_body(
            spec, rid, v.mass, "cylinder", v.radius_m, v.height_m, s.position_m, s.quat_wxyz
        )
    model = spec.compile()
    data = mujoco.MjData(model)
    data.qpos[:] = world.mj_data.qpos
    data.qvel[:] = world.mj_data.qvel
    mujoco.mj_forward(model, data)
    return model, data


def time_ours(world: Any, commands: dict[str, np.ndarray], periods: int) -> float:
    """Physics steps per second of World.step over ``periods`` control periods."""
    t0 = time.process_time()
    for _ in range(periods):
        world.step(commands)
    return periods * world.config.substeps / (time.process_time() - t0)


def time_bare(model: mujoco.MjModel, data: mujoco.MjData, steps: int) -> float:
    t0 = time.process_time()
    for _ in range(steps):
        mujoco.mj_step(model, data)
    return steps / (time.process_time() - t0)


def measure(n: int, seconds: float, repeats: int) -> tuple[float, float]:
    """Best steps/s of ours and of bare for ``n`` robots (interleaved repeats)."""
    rng = np.random.default_rng(0)
    world = grid_world(n)
    # every rotor commanded, as a pure yaw moment of random sign: the robots spin in
    # place (symmetric about z, so no precession) and never touch
    yaw = np.linalg.solve(world.vehicle("r0").effectiveness(), [0, 0, 0, 0, 0, 1.0])
    yaw *= 0.3 / np.abs(yaw).max()
    commands = {rid: rng.choice([-1.0, 1.0]) * yaw for rid in world.robot_ids}
    periods = max(1, round(seconds / world.config.control_period_s))
    world.step(commands)  # warm-up
    model, data = bare_model(world)
    steps = periods * world.config.substeps
    ours = bare = 0.0
    for _ in range(repeats):  # interleaved, best of each: fair under shared load
        ours = max(ours, time_ours(world, commands, periods))
        bare = max(bare, time_bare(model, data, steps))
    assert world.mj_data.ncon == 0, "robots touched: the benchmark's premise broke"
    return ours, bare


def worker(seconds: float, repeats: int) -> None:
    out = {str(n): measure(n, seconds, repeats) for n in SIZES}
    import sim

    out["_from"] = str(Path(sim.__file__).parent)  # type: ignore[assignment]
    print(json.dumps(out))


def against_baseline(rev: str, rounds: int, seconds: float, repeats: int) -> None:
    args = ("--seconds", str(seconds), "--repeats", str(repeats))
    runs = alternate(__file__, rev, ("cobot", "sim"), rounds, args, "world-baseline-")
    print(f"World.step against {rev}, median of {rounds} alternating rounds")
    print(f"{'robots':>6} {'baseline steps/s':>17} {'new steps/s':>12} {'new/baseline':>13}")
    for n in SIZES:
        b = statistics.median(x[str(n)][0] for x in runs["baseline"])
        new = statistics.median(x[str(n)][0] for x in runs["new"])
        print(f"{n:>6} {b:>17.0f} {new:>12.0f} {new / b:>12.2f}x")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="simulated seconds per timing")
    parser.add_argument("--repeats", type=int, default=5, help="timings per case (best is kept)")
    parser.add_argument("--baseline", metavar="REV", help="also compare with this git revision")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds (--baseline)")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args.seconds, args.repeats)
        return
    print(f"{os.cpu_count()} cores, 1-min load {os.getloadavg()[0]:.1f}")
    print(f"{'robots':>6} {'ours steps/s':>13} {'bare steps/s':>13} {'ratio':>6}")
    for n in SIZES:
        ours, bare = measure(n, args.seconds, args.repeats)
        print(f"{n:>6} {ours:>13.0f} {bare:>13.0f} {ours / bare:>6.2f}")
    if args.baseline:
        against_baseline(args.baseline, args.rounds, args.seconds, args.repeats)


if __name__ == "__main__":
    main()
