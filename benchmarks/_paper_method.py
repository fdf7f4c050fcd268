"""The paper's own optimiser (Sec. IV-C), faithfully, on a subset: the benchmark's baseline.

Run by ``benchmarks/design.py`` in a separate virtualenv with SciPy 1.15.3,
whose COBYLA is Powell's Fortran code (as in the paper; SciPy >= 1.16 has a
pure-Python COBYLA about 30x slower, which would inflate any speed ratio).
Needs only numpy and scipy; the actuation matrix comes from this repository's
``cobot.vehicle.hexarotor_matrix`` (pure numpy), so both sides use one model.

The method: for each problem (the shadow minima of p and of q, then NBI at
each lambda), for each of the 14 spin orbits modulo rotation, for each start
drawn uniformly from the cube ``|phi_i| <= phi_max``, run SciPy's COBYLA with
default options (rhobeg 1, tol 1e-4, maxiter 1000, catol 2e-4) on the
epigraph form: variables ``(t, phi)``, minimise ``t`` subject to the 12
epigraph constraints and the 12 box constraints ``phi_max -+ phi_i >= 0``
(COBYLA has no bounds in the paper's SciPy). ``t`` starts at the value that
makes the start feasible. The best run over orbits and starts gives the point.

Prints one JSON object on stdout.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import scipy
from scipy.optimize import minimize

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from cobot.vehicle import hexarotor_matrix  # noqa: E402


def rotation_orbits(n: int = 6) -> list[tuple[int, ...]]:
    """Representatives (smallest member) of the sign patterns modulo rotation."""
    reps = set()
    for w in itertools.product((-1, 1), repeat=n):
        reps.add(min(tuple(int(x) for x in np.roll(w, k)) for k in range(n)))
    return sorted(reps)


def pq(phi: np.ndarray, w: np.ndarray, d: float, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    try:
        inv = np.linalg.inv(hexarotor_matrix(phi, w, d, ratio))
    except np.linalg.LinAlgError:
        return np.full(6, 1e12), np.full(6, 1e12)
    return np.sum(inv[:, :3] ** 2, axis=1), np.sum(inv[:, 3:] ** 2, axis=1)


def cobyla_implementation() -> str:
    try:
        import scipy.optimize._cobyla  # noqa: F401  (the Fortran extension, SciPy <= 1.15)

        return "Fortran (Powell's original, scipy.optimize._cobyla)"
    except ImportError:
        return "pure Python (PRIMA port, SciPy >= 1.16)"


def epigraph(
    kind: str, lam: float | None, shadow: tuple[float, float, float, float]
) -> tuple[Callable, Callable]:
    """``(t_of(p, q), cons(t, p, q))`` of one problem in the paper's epigraph form."""
    p_star, q0, p0, q_star = shadow
    if kind == "shadow_p":
        return (lambda p, q: p.max()), (lambda t, p, q: t - p)
    if kind == "shadow_q":
        return (lambda p, q: q.max()), (lambda t, p, q: t - q)
    a_p, a_q = q0 - q_star, p0 - p_star
    p_t = (1 - lam) * p_star + lam * p0
    q_t = lam * q_star + (1 - lam) * q0

    def t_of(p: np.ndarray, q: np.ndarray) -> float:
        return max(((p - p_t) / a_p).max(), ((q - q_t) / a_q).max())

    def cons(t: float, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        return np.r_[a_p * t + p_t - p, a_q * t + q_t - q]

    return t_of, cons


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--lambdas", default="0,0.25,0.5,0.75,1")
    ap.add_argument("--starts", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--d", type=float, default=0.16)
    ap.add_argument("--ratio", type=float, default=0.01)
    ap.add_argument("--phi-max", type=float, default=60.0)
    ap.add_argument("--shadow", default="0.250,15.01,0.4167,9.728", help="p*,q0,p0,q*")
    a = ap.parse_args()
    lams = [float(x) for x in a.lambdas.split(",")] if a.lambdas else []
    shadow = tuple(float(x) for x in a.shadow.split(","))
    lim = np.radians(a.phi_max)
    orbits = rotation_orbits()
    rng = np.random.default_rng(a.seed)

    problems: list[tuple[str, float | None]] = [("shadow_p", None), ("shadow_q", None)]
    problems += [("nbi", lam) for lam in lams]
    runs, hit_max, run_seconds, run_cpu = 0, 0, 0.0, 0.0
    results = []
    for kind, lam in problems:
        t_of, epi = epigraph(kind, lam, shadow)
        best = None
        for w_tuple in orbits:
            w = np.array(w_tuple)

            def cons(z: np.ndarray, w: np.ndarray = w, epi: Callable = epi) -> np.ndarray:
                p, q = pq(z[1:], w, a.d, a.ratio)
                return np.r_[epi(z[0], p, q), lim - z[1:], lim + z[1:]]

            for _ in range(a.starts):
                phi0 = rng.uniform(-lim, lim, 6)
                t0 = t_of(*pq(phi0, w, a.d, a.ratio))
                start, start_cpu = time.perf_counter(), time.process_time()
                res = minimize(
                    lambda z: z[0],
                    np.r_[t0, phi0],
                    method="COBYLA",
                    constraints=[{"type": "ineq", "fun": cons}],
                )
                run_seconds += time.perf_counter() - start
                run_cpu += time.process_time() - start_cpu
                runs += 1
                hit_max += int(res.nfev >= 1000)
                phi = res.x[1:]
                if np.any(np.abs(phi) > lim + 2e-4):  # infeasible end point: discard
                    continue
                p, q = pq(phi, w, a.d, a.ratio)
                t = t_of(p, q)
                if best is None or t < best["t"]:
                    best = {
                        "kind": kind,
                        "lambda": lam,
                        "t": float(t),
                        "phi": np.degrees(phi).tolist(),
                        "w": [int(x) for x in w_tuple],
                        "p": float(p.max()),
                        "q": float(q.max()),
                        "F_max": float(1 / np.sqrt(p.max())),
                        "M_max": float(1 / np.sqrt(q.max())),
                    }
        results.append(best)
    json.dump(
        {
            "scipy": scipy.__version__,
            "numpy": np.__version__,
            "cobyla": cobyla_implementation(),
            "orbits": len(orbits),
            "starts": a.starts,
            "problems": len(problems),
            "runs": runs,
            "run_seconds": run_seconds,
            "seconds_per_run": run_seconds / max(runs, 1),
            "cpu_seconds_per_run": run_cpu / max(runs, 1),
            "fraction_at_maxiter": hit_max / max(runs, 1),
            "results": results,
        },
        sys.stdout,
    )
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
