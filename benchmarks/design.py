"""Benchmark: our Pareto front against the paper's own method, in the same run.

Baseline: the paper's method (SciPy COBYLA from uniform random starts over the
14 rotation orbits, ``benchmarks/_paper_method.py``), run with SciPy 1.15.3
whose COBYLA is the Fortran code the paper used. It lives in its own
virtualenv, ``.venv-baseline`` (created once, then reused; gitignored). It
runs on a subset (the shadow problems and the paper's five table lambdas,
``--baseline-starts`` starts per orbit and problem) and we extrapolate its
measured seconds per COBYLA run to the paper's full budget:
1000 starts x 14 orbits x (101 lambdas + 2 shadow problems) runs, one core.

Ours: ``cobot.design.nbi.pareto_front`` for the whole default front (101
lambdas, lexicographic shadow), on all cores and on one.

Quality: hypervolumes in (F^max, M^max) space from the reference point
(0, 0) of: our full front; the paper's published table rows; the baseline's
subset front; and our front at the same lambdas with the paper's shadow
values (apples to apples with the baseline's subset). Also whether our
``--shadow paper`` front matches every row of the paper's table to its
printed digits.

    .venv/bin/python benchmarks/design.py [--baseline-starts 4] [--skip-single]
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cobot.design.nbi import (  # noqa: E402
    PAPER_SHADOW,
    PAPER_TABLE,
    FrontSettings,
    available_cores,
    hypervolume,
    pareto_front,
)

BASELINE_ENV = ROOT / ".venv-baseline"
BASELINE_SCIPY = "1.15.3"
PAPER_STARTS, PAPER_ORBITS, PAPER_LAMBDAS = 1000, 14, 101


def ensure_baseline_env() -> Path:
    """The baseline's python, creating ``.venv-baseline`` with SciPy 1.15.3 if needed."""
    py = BASELINE_ENV / "bin" / "python"
    check = [str(py), "-c", "import scipy; print(scipy.__version__)"]
    if py.exists():
        got = subprocess.run(check, capture_output=True, text=True)
        if got.returncode == 0 and got.stdout.strip() == BASELINE_SCIPY:
            return py
    base = shutil.which("python3") or sys.executable
    print(f"creating {BASELINE_ENV} with scipy=={BASELINE_SCIPY} (once)", flush=True)
    subprocess.run([base, "-m", "venv", str(BASELINE_ENV)], check=True)
    subprocess.run(
        [str(py), "-m", "pip", "install", "--quiet", f"scipy=={BASELINE_SCIPY}", "numpy"],
        check=True,
    )
    subprocess.run(check, check=True, capture_output=True)
    return py


def cpu_seconds() -> float:
    """CPU time of this process and its reaped children (the pool's workers)."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def timed_front(settings: FrontSettings):
    """The front and the CPU seconds it took (all processes)."""
    cpu0 = cpu_seconds()
    front = pareto_front(settings)
    return front, cpu_seconds() - cpu0


def table_rows_matched(points: list) -> int:
    """How many of the paper's table rows our points reproduce to the printed digits.

    phi is compared to 0.01 deg (one unit of the last printed digit: the
    paper's own rows scatter by that much around the exact angle, e.g.
    54.73/54.74 for arctan(sqrt 2) = 54.7356), F^max to 3 and M^max to 4
    decimals; designs are in canonical form (w = -1, 1, ...), as the paper's.
    """
    n = 0
    for lam, phi, w, f, m in PAPER_TABLE:
        pt = min(points, key=lambda p: abs(p.lam - lam))
        d = pt.design
        ok = (
            abs(pt.lam - lam) < 1e-9
            and tuple(d.w) == tuple(w)
            and np.max(np.abs(np.array(d.phi_deg) - np.array(phi))) <= 0.0101
            and round(d.F_max, 3) == f
            and round(d.M_max, 4) == m
        )
        n += int(ok)
    return n


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline-starts", type=int, default=4, help="per orbit and problem")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-single", action="store_true", help="skip our one-core run")
    a = ap.parse_args()

    py = ensure_baseline_env()
    lams = ",".join(str(r[0]) for r in PAPER_TABLE)
    shadow = f"{PAPER_SHADOW.p_star},{PAPER_SHADOW.q0},{PAPER_SHADOW.p0},{PAPER_SHADOW.q_star}"
    cmd = [str(py), str(ROOT / "benchmarks" / "_paper_method.py"), "--lambdas", lams]
    cmd += ["--starts", str(a.baseline_starts), "--seed", str(a.seed), "--shadow", shadow]
    print(f"baseline: {' '.join(cmd[1:])}", flush=True)
    t0 = time.perf_counter()
    base = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
    base_wall = time.perf_counter() - t0

    front, front_cpu = timed_front(FrontSettings(seed=a.seed))
    single = None if a.skip_single else timed_front(FrontSettings(seed=a.seed, workers=1))[0]
    paper_front = pareto_front(FrontSettings(seed=a.seed, shadow="paper", n_lambdas=5))

    paper_runs = PAPER_STARTS * PAPER_ORBITS * (PAPER_LAMBDAS + 2)
    paper_seconds = base["seconds_per_run"] * paper_runs
    paper_cpu = base["cpu_seconds_per_run"] * paper_runs
    base_nbi = [r for r in base["results"] if r and r["kind"] == "nbi"]
    hv = {
        "ours, full front (101 lambdas, shadow best)": hypervolume(
            [p.design.F_max for p in front.points], [p.design.M_max for p in front.points]
        ),
        "paper's published table rows (5)": hypervolume(
            [r[3] for r in PAPER_TABLE], [r[4] for r in PAPER_TABLE]
        ),
        "paper's method, this run (5 table lambdas, paper shadow)": hypervolume(
            [r["F_max"] for r in base_nbi], [r["M_max"] for r in base_nbi]
        ),
        "ours, same 5 lambdas, paper shadow": hypervolume(
            [p.design.F_max for p in paper_front.points],
            [p.design.M_max for p in paper_front.points],
        ),
    }

    print()
    print(f"baseline: SciPy {base['scipy']}, COBYLA {base['cobyla']}, numpy {base['numpy']}")
    print(
        f"  subset: {base['problems']} problems x {base['orbits']} orbits x {base['starts']} "
        f"starts = {base['runs']} COBYLA runs, {base['run_seconds']:.1f} s "
        f"({base_wall:.1f} s wall with start-up)"
    )
    print(
        f"  {base['seconds_per_run'] * 1e3:.1f} ms per COBYLA run "
        f"({base['cpu_seconds_per_run'] * 1e3:.1f} ms CPU), "
        f"{100 * base['fraction_at_maxiter']:.0f} % stopped at 1000 evaluations"
    )
    print(
        f"  paper's full method: {PAPER_STARTS} starts x {PAPER_ORBITS} orbits x "
        f"({PAPER_LAMBDAS} lambdas + 2 shadow) = {paper_runs:,} runs -> "
        f"{paper_seconds:,.0f} s = {paper_seconds / 3600:.1f} h on one core (extrapolated)"
    )
    cores = available_cores()
    print(
        f"ours: full front ({len(front.points)} lambdas) in {front.elapsed_s:.1f} s on "
        f"{min(cores, len(front.spin_patterns))} processes ({front.local_runs} SLSQP runs)"
    )
    ratio = paper_seconds / front.elapsed_s
    print(f"  speed ratio (paper's method on one core / ours): {ratio:,.0f}x (target >= 1000x)")
    print(
        f"  CPU time, all processes: {front_cpu:.1f} s; CPU ratio (paper's / ours): "
        f"{paper_cpu / front_cpu:,.0f}x (insensitive to other load on the machine)"
    )
    if single is not None:
        print(
            f"  one process: {single.elapsed_s:.1f} s, ratio "
            f"{paper_seconds / single.elapsed_s:,.0f}x; same front: "
            f"{[p.design for p in single.points] == [p.design for p in front.points]}"
        )
    print("hypervolume in (F^max, M^max) space, reference point (0, 0):")
    for k, v in hv.items():
        print(f"  {v:.6f}  {k}")
    print(
        f"paper's table rows matched by ours (--shadow paper): "
        f"{table_rows_matched(list(paper_front.points))}/{len(PAPER_TABLE)}"
    )
    print("baseline's subset points (paper shadow) vs ours:")
    for r, p in zip(base_nbi, paper_front.points, strict=True):
        print(
            f"  lambda {r['lambda']:.2f}: COBYLA F {r['F_max']:.4f} M {r['M_max']:.5f} "
            f"t {r['t']:+.6f} | ours F {p.design.F_max:.4f} M {p.design.M_max:.5f} "
            f"t {p.t:+.6f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
