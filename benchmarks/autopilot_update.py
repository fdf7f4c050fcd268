"""``Autopilot.update`` per tick: this tree's code against a baseline commit, same run.

The baseline is the code before the per-tick path was made cheaper (default
``fd50fda``, main when the work started): its ``cobot`` and ``robot_agent``
are taken with ``git archive`` into a temporary directory, and each variant
runs in its own process with its packages first on ``PYTHONPATH``. Both replay
the same recorded ticks (``tests/data/autopilot_ticks.npz``, see
``tests/autopilot_ticks.py``) open loop through a fresh autopilot:

* ``hold``: no goal, paper sensor noise (the estimator), the module's walls, no
  neighbour: what ``cobot agent`` does in ``benchmarks/loop_latency.py`` (ticks
  from 2.5 s on); ``settle`` is its first 2 s, when the hold is re-planned on the
  filtered estimate every tick;
* ``turn``: a trajectory with a 90 degree turn, a neighbour crossing (the
  safety filter binds);
* ``saturate``: the robust controller on a saturating step;
* ``stack``: a two-robot assembly (centre of mass off the origin), a neighbour.

The processes alternate for ``--rounds`` rounds; each reports the mean time per
tick of its best of ``--repeats`` replays; the table gives the median over the
rounds and the ratio baseline / new. The machine is shared: the load average
is printed.

    .venv/bin/python benchmarks/autopilot_update.py [--rounds 5] [--repeats 3] [--baseline fd50fda]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

from _baseline import alternate

ROOT = Path(__file__).resolve().parent.parent
NAMES = ("settle", "hold", "turn", "saturate", "stack")
#: The hold's ticks: the first 2 s re-plan the hold on the filtered estimate each
#: tick (AutopilotParams.initial_hold_settle_s), later ones only fly it.
SETTLE, STEADY = slice(0, 200), slice(250, None)


def worker(repeats: int) -> None:
    """Time the replays with whatever ``robot_agent`` is first on the path; print JSON."""
    sys.path.insert(0, str(ROOT / "tests"))
    import dataclasses

    import autopilot_ticks as T  # noqa: N812

    from cobot.scenario import ModuleBox

    data = T.load()
    module = ModuleBox()
    scenarios = {s.name: s for s in T.SCENARIOS}
    # The hold: the turn's sensor readings, no goal and no neighbour.
    hold = dataclasses.replace(scenarios["turn"], name="hold")
    out: dict[str, float] = {}
    for name in NAMES[1:]:
        s = hold if name == "hold" else scenarios[name]
        inputs = T.inputs_of(data, "turn" if name == "hold" else name)
        if name == "hold":
            inputs = dict(inputs, nq=inputs["nq"] * float("nan"))
        best = float("inf")
        best_settle = float("inf")
        for _ in range(repeats):
            ap = T.make_autopilot(s, module)
            if name == "hold":
                ap.hold()
            ticks = []
            for k in range(len(inputs["t"])):
                x = inputs["x"][k]
                st = T.RigidBodyState(x[0:3], x[3:6], x[6:10], x[10:13])
                nq = inputs["nq"][k]
                q = qv = None
                if nq[0] == nq[0]:  # not NaN: a neighbour
                    q, qv = nq[None, :], inputs["nv"][k][None, :]
                ticks.append((float(inputs["t"][k]), st, q, qv))
            pc = time.perf_counter
            per = []
            for t, st, q, qv in ticks:
                t0 = pc()
                ap.update(t, st, q, qv)
                per.append(pc() - t0)
            if name == "hold":
                best_settle = min(best_settle, statistics.fmean(per[SETTLE]))
                per = per[STEADY]
            best = min(best, statistics.fmean(per))
        out[name] = best * 1e6
        if name == "hold":
            out["settle"] = best_settle * 1e6
    import robot_agent

    out["_from"] = str(Path(robot_agent.__file__).parent)  # type: ignore[assignment]
    print(json.dumps(out))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5, help="alternating rounds per variant")
    ap.add_argument("--repeats", type=int, default=3, help="replays per round (best taken)")
    ap.add_argument("--baseline", default="fd50fda", help="git revision of the baseline")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        worker(a.repeats)
        return
    if a.rounds < 1 or a.repeats < 1:
        ap.error("--rounds and --repeats must be >= 1")
    args = ("--repeats", str(a.repeats))
    runs = alternate(
        __file__, a.baseline, ("cobot", "robot_agent"), a.rounds, args, "autopilot-baseline-"
    )
    load = os.getloadavg()[0]
    print(
        f"Autopilot.update per tick, median over {a.rounds} alternating rounds "
        f"(best of {a.repeats} replays each); {os.cpu_count()} cores, 1-min load {load:.1f}"
    )
    print(f"{'scenario':10} {'baseline us':>12} {'new us':>8} {'baseline/new':>13}")
    for name in NAMES:
        b = statistics.median(x[name] for x in runs["baseline"])
        n = statistics.median(x[name] for x in runs["new"])
        print(f"{name:10} {b:12.1f} {n:8.1f} {b / n:12.2f}x")


if __name__ == "__main__":
    main()
