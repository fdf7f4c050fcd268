"""Control allocation speed: ``robot_agent.allocation.Allocator`` against SciPy.

For the Space CoBot (6 rotors) and a stack of two (12 rotors, via
``cobot.vehicle.combine``), on the same random wrenches in the same run:

* ours: ``Allocator.allocate(w, "least_squares")`` (bounded least squares,
  then least effort), per call; "+report" also reads ``achieved``,
  ``remainder`` and ``saturated`` (computed on first access);
* baseline: ``scipy.optimize.lsq_linear(A, w, bounds=(-1, 1))`` (default
  ``trf``), and its exact active-set method ``method="bvls"``.

Cases: "attainable" (``w = A u``, ``|u| <= 0.5``), "beyond pinv" (12 rotors:
attainable, but the minimum-norm solution is out of bounds, so the null space
is needed) and "saturated" (``w = 4 A u``, outside the attainable set).

It prints CPU microseconds per call (best of ``--repeats`` passes, the passes
of ours and the baselines interleaved), the ratios, and the largest difference of
achieved wrench ``A u`` from lsq_linear's on the same problems. The accuracy
check (<= 1e-9) is against ``bvls``, which is exact; default ``trf`` stops at
its own tolerance (its achieved wrench is off by up to ~1e-8 on saturated
problems), and that difference is printed too. A second table times the
direction-preserving strategy against the linear programme it solves
(``scipy.optimize.linprog``, HiGHS).

Exit status 1 if an accuracy check fails.

    .venv/bin/python benchmarks/allocation.py [--problems 200] [--repeats 5]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable

import numpy as np
from scipy.optimize import linprog, lsq_linear

from cobot.vehicle import combine, space_cobot
from robot_agent.allocation import Allocator


def problems(a: np.ndarray, case: str, n: int, rng: np.random.Generator) -> list[np.ndarray]:
    pinv = np.linalg.pinv(a)
    alloc = Allocator(a)
    out: list[np.ndarray] = []
    while len(out) < n:
        u = rng.uniform(-1.0, 1.0, a.shape[1])
        if case == "attainable":
            w = a @ (0.5 * u)
        elif case == "beyond pinv":
            w = a @ u
            if np.abs(pinv @ w).max() <= 1.0:
                continue
        else:
            w = a @ (4.0 * u)
            if alloc.attainable(w):
                continue
        out.append(w)
    return out


def per_call_us(fn: Callable[[np.ndarray], object], ws: list[np.ndarray]) -> float:
    # CPU time of this process: on a shared machine, wall time also counts the
    # other processes' slices (both sides are measured the same way).
    t = time.process_time()
    for w in ws:
        fn(w)
    return (time.process_time() - t) / len(ws) * 1e6


def lp_scale(a: np.ndarray, w: np.ndarray) -> float:
    n = a.shape[1]
    c = np.zeros(n + 1)
    c[-1] = -1.0
    res = linprog(
        c,
        A_eq=np.hstack([a, -w[:, None]]),
        b_eq=np.zeros(6),
        bounds=[(-1, 1)] * n + [(0, 1)],
        method="highs",
    )
    return float(res.x[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problems", type=int, default=200, help="wrenches per case")
    ap.add_argument("--repeats", type=int, default=5, help="timed passes (best is kept)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    cobot = space_cobot()
    stack = combine([(cobot, (0, 0, 0), (1, 0, 0, 0)), (cobot, (0, 0, 0.28), (1, 0, 0, 0))])
    layouts = {6: cobot.effectiveness(), 12: stack.effectiveness()}
    n_base = max(20, args.problems // 4)  # the baselines are slow: time a subset
    ok = True

    print("bounded least squares: ours = Allocator.allocate(w, 'least_squares')")
    hdr = (
        f"{'rotors':>6} {'case':<12} {'ours us':>8} {'+report':>8} {'trf us':>8} {'bvls us':>8}"
        f" {'trf/ours':>9} {'bvls/ours':>9} {'dA vs bvls':>11} {'dA vs trf':>10}"
    )
    print(hdr)
    for n_rotors, a in layouts.items():
        t0 = time.perf_counter()
        alloc = Allocator(a)
        build_ms = (time.perf_counter() - t0) * 1e3
        for case in ("attainable", "beyond pinv", "saturated"):
            if case == "beyond pinv" and n_rotors == 6:
                continue  # square: the inverse is the only solution
            ws = problems(a, case, args.problems, rng)
            cold = Allocator(a)
            cold_us = per_call_us(lambda w, c=cold: c.allocate(w, "least_squares"), ws)

            def ours(w: np.ndarray, al: Allocator = alloc) -> object:
                return al.allocate(w, "least_squares")

            def ours_report(w: np.ndarray, al: Allocator = alloc) -> object:
                r = al.allocate(w, "least_squares")
                return r.achieved, r.remainder, r.saturated

            def trf(w: np.ndarray, m: np.ndarray = a) -> object:
                return lsq_linear(m, w, bounds=(-1, 1))

            def bvls(w: np.ndarray, m: np.ndarray = a) -> object:
                return lsq_linear(m, w, bounds=(-1, 1), method="bvls")

            times: dict[str, list[float]] = {k: [] for k in ("ours", "rep", "trf", "bvls")}
            for _ in range(args.repeats):
                times["ours"].append(per_call_us(ours, ws))
                times["rep"].append(per_call_us(ours_report, ws))
                times["trf"].append(per_call_us(trf, ws[:n_base]))
                times["bvls"].append(per_call_us(bvls, ws[:n_base]))
            best = {k: min(v) for k, v in times.items()}
            d_bvls = d_trf = 0.0
            for w in ws:
                got = alloc.allocate(w, "least_squares").achieved
                d_bvls = max(d_bvls, float(np.abs(got - a @ bvls(w).x).max()))
                d_trf = max(d_trf, float(np.abs(got - a @ trf(w).x).max()))
            ok &= d_bvls <= 1e-9
            print(
                f"{n_rotors:>6} {case:<12} {best['ours']:>8.1f} {best['rep']:>8.1f}"
                f" {best['trf']:>8.1f} {best['bvls']:>8.1f}"
                f" {best['trf'] / best['ours']:>8.1f}x {best['bvls'] / best['ours']:>8.1f}x"
                f" {d_bvls:>11.1e} {d_trf:>10.1e}"
                f"   (cold cache {cold_us:.1f} us)"
            )
        print(f"{'':>6} factorisation (pinv, SVD, facets) for {n_rotors} rotors: {build_ms:.1f} ms")

    print("\ndirection-preserving scaling: ours = allocate(w) vs linprog(HiGHS) max s, A u = s w")
    print(f"{'rotors':>6} {'ours us':>8} {'HiGHS us':>9} {'ratio':>7} {'max |ds|':>9}")
    for n_rotors, a in layouts.items():
        alloc = Allocator(a)
        ws = problems(a, "saturated", args.problems, rng)
        t_ours = min(per_call_us(alloc.allocate, ws) for _ in range(args.repeats))
        t_lp = min(per_call_us(lambda w, m=a: lp_scale(m, w), ws[:n_base]) for _ in range(2))
        ds = max(abs(alloc.allocate(w).scale - lp_scale(a, w)) for w in ws)
        ok &= ds <= 1e-8
        print(f"{n_rotors:>6} {t_ours:>8.1f} {t_lp:>9.1f} {t_lp / t_ours:>6.1f}x {ds:>9.1e}")

    print("\naccuracy checks:", "pass" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
