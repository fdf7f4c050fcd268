"""Cost of the robust controller's load identification, per control period.

One control period of each controller on the same states and references (a
noisy 1.5 m bang-coast-bang move, then holding), in the same run:

* baseline: the paper's controller, ``robot_agent.control.controller``;
* PID: ``robust_control`` + ``integral_update`` with ``identify=False``
  (integral action and anti-windup only);
* robust: the same with the load identification on (the autopilot's default).

Samples where the reference accelerates (the least squares runs) and where it
holds (only the filters run) are timed separately. It prints CPU microseconds
per period (best of ``--repeats`` interleaved passes), the identification's
added cost and the ratios to the paper's controller.

    .venv/bin/python benchmarks/robust_control.py [--samples 2000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable

import numpy as np

from cobot.so3 import axis_angle_to_rot, rot_to_quat
from cobot.state import Reference, RigidBodyState
from cobot.vehicle import space_cobot
from robot_agent.control import (
    ControllerParams,
    IntegralState,
    RobustParams,
    controller,
    integral_update,
    robust_control,
)

DT_S = 0.01


def _samples(n: int, moving: bool, seed: int) -> list[tuple[RigidBodyState, Reference]]:
    """States near a reference: accelerating along a diagonal, or holding."""
    rng = np.random.default_rng(seed)
    d = np.array([1.0, 2.0, -1.0]) / np.sqrt(6.0)
    out = []
    for k in range(n):
        t = (k % 150) * DT_S
        a = 0.2 if moving else 0.0
        ref = Reference(0.5 * a * t**2 * d, a * t * d, a * d)
        x, v, w = rng.normal(0.0, 0.02, (3, 3))
        q = rot_to_quat(axis_angle_to_rot(rng.normal(size=3), rng.uniform(0, 0.05)))
        out.append((RigidBodyState(ref.position_m + x, ref.velocity_m_s + v, q, w), ref))
    return out


def _time_paper(p: ControllerParams, data: list) -> float:
    t = time.process_time()
    for s, ref in data:
        controller(s, ref, p)
    return (time.process_time() - t) / len(data) * 1e6


def _time_robust(rp: RobustParams, data: list) -> float:
    z = IntegralState.zero()
    t = time.process_time()
    for s, ref in data:
        w = robust_control(s, ref, z, rp)
        z = integral_update(z, s, ref, rp, DT_S, w, 0.9 * w)  # a shortfall: anti-windup runs
    return (time.process_time() - t) / len(data) * 1e6


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    if args.samples < 1 or args.repeats < 1:
        print("--samples and --repeats must be >= 1", file=sys.stderr)
        return 2
    mass = space_cobot().mass
    paper = ControllerParams.from_mass_properties(mass, 0.8, 1.0, 2.0, 1.0)
    pid = RobustParams.from_mass_properties(mass, 0.8, 1.0, 2.0, 1.0, identify=False)
    robust = RobustParams.from_mass_properties(mass, 0.8, 1.0, 2.0, 1.0)
    runs: dict[str, Callable[[list], float]] = {
        "paper": lambda d: _time_paper(paper, d),
        "PID": lambda d: _time_robust(pid, d),
        "robust": lambda d: _time_robust(robust, d),
    }
    print(
        f"{'phase':<14}{'paper us':>10}{'PID us':>10}{'robust us':>11}"
        f"{'added us':>10}{'robust/paper':>14}{'robust/PID':>12}"
    )
    for phase, moving in (("accelerating", True), ("holding", False)):
        data = _samples(args.samples, moving, seed=1)
        best = {k: float("inf") for k in runs}
        for _ in range(args.repeats):
            for k, f in runs.items():
                best[k] = min(best[k], f(data))
        print(
            f"{phase:<14}{best['paper']:>10.1f}{best['PID']:>10.1f}{best['robust']:>11.1f}"
            f"{best['robust'] - best['PID']:>10.1f}{best['robust'] / best['paper']:>14.2f}"
            f"{best['robust'] / best['PID']:>12.2f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
