"""Shadow minima and the Normal Boundary Intersection scan (paper Sec. IV-B).

Objectives ``p = max_i ||b_i||^2`` and ``q = max_i ||c_i||^2`` (both to be
minimised; ``F^max = 1/sqrt(p)``, ``M^max = 1/sqrt(q)``).

Shadow minima. ``p*`` and ``q*`` are unique values but their minimisers are
not: at d = 0.16, K2/K1 = 0.01 two designs reach ``p* = 1/4`` (phi = +-54.74
deg with the alternating spins, q = 12.77, and with spins ``---+++``,
q = 15.01, the paper's ``q0``), and several reach ``q*`` with different
``p`` (the paper's ``p0 = 0.4167`` is one of them). ``shadow="best"`` takes
the lexicographic extremes, ``q0 = min {q : p = p*}`` and
``p0 = min {p : q = q*}``: the true ends of the Pareto front.
``shadow="paper"`` uses the paper's printed values, which its table was
made with.

NBI(lambda): with ``a_p = q0 - q*`` and ``a_q = p0 - p*`` (the normal
``n = (a_p, a_q)`` of the line from ``(p*, q0)`` to ``(p0, q*)``), minimise
``t`` subject to ``p_i <= (1 - lambda) p* + lambda p0 + a_p t`` and
``q_i <= lambda q* + (1 - lambda) q0 + a_q t``. The point reported is
``(max_i p_i, max_i q_i)`` at the minimiser (the paper prints ``min_i``, a
typo: the constraints bind the largest ``p_i`` and ``q_i``).

Ties. Where one of the two constraint blocks is slack at the optimum (the
ends of the line, and wherever the line's normal misses the front, like the
paper's lambda < 0.4 with its ``q0 = 15.01``), ``t`` does not determine the
point. We break the tie lexicographically among the distinct local optima
found (every spin pattern, every start): of those whose ``t`` is within
:data:`TIE` of the best, the one with the smallest slack block wins, then
the first spin pattern. At the paper's parameters these minimisers are
isolated points (the tests check it), so this is the exact lexicographic
optimum; were they a continuum it would be the best point found on it. It
makes the result deterministic, the reported point Pareto optimal and it
reproduces the paper's table rows.

Precision. At ``p*`` the objective ``p`` grows only quadratically along the
symmetric tilt family ``+-alpha`` while ``q`` changes linearly, so the angles
there are known to about ``sqrt`` of the solver tolerance: the shadow
minimisers get a final polish at ``FTOL_FINE`` (``q0`` to about 1e-7,
relative), and the tie rule compares basins, not points along that valley.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import queue
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from cobot.design.optimise import FTOL, FTOL_FINE, LocalResult, Minimax, screen, solve_local
from cobot.design.orbits import canonical, rotation_orbits, spin_classes
from cobot.design.problem import DesignProblem, SpinLayout

Array = NDArray[np.float64]

#: Designs whose t differ by less than this are tied (t is in the paper's units).
TIE = 1e-8
#: Relative tolerance below which two shadow values are the same minimum.
SHADOW_TIE = 1e-8
#: Two local optima closer than this (radians, max norm) are the same.
SAME_PHI_RAD = 1e-5
#: Screened (unconverged) points closer than this are taken to share a basin.
SAME_BASIN_RAD = 2e-2


@dataclass(frozen=True)
class Design:
    """One layout and its objectives (angles in degrees)."""

    phi_deg: tuple[float, ...]
    w: tuple[int, ...]
    p: float  # max_i ||b_i||^2
    q: float  # max_i ||c_i||^2

    @property
    def F_max(self) -> float:  # noqa: N802 - the paper's symbol
        return 1.0 / math.sqrt(self.p)

    @property
    def M_max(self) -> float:  # noqa: N802 - the paper's symbol
        return 1.0 / math.sqrt(self.q)

    def as_dict(self) -> dict[str, object]:
        return {
            "phi": list(self.phi_deg),
            "w": list(self.w),
            "F_max": self.F_max,
            "M_max": self.M_max,
            "p": self.p,
            "q": self.q,
        }


@dataclass(frozen=True)
class Shadow:
    """The ends of the NBI line: ``(p*, q0)`` and ``(p0, q*)``."""

    mode: str  # "best" (lexicographic extremes) or "paper"
    p_star: float
    q0: float
    p0: float
    q_star: float
    p_design: Design | None = None  # a design attaining (p*, q0), when computed
    q_design: Design | None = None  # a design attaining (p0, q*), when computed

    @property
    def degenerate(self) -> bool:
        """True when one design attains both minima (the front is a single point)."""
        return not (
            self.q0 - self.q_star > SHADOW_TIE * abs(self.q0)
            and self.p0 - self.p_star > SHADOW_TIE * abs(self.p0)
        )

    def as_dict(self) -> dict[str, object]:
        return {
            "mode": self.mode,
            "degenerate": self.degenerate,
            "p_star": self.p_star,
            "q0": self.q0,
            "p0": self.p0,
            "q_star": self.q_star,
            "F_max_at_p_star": 1 / math.sqrt(self.p_star),
            "M_max_at_q_star": 1 / math.sqrt(self.q_star),
            "p_design": None if self.p_design is None else self.p_design.as_dict(),
            "q_design": None if self.q_design is None else self.q_design.as_dict(),
        }


#: The paper's printed shadow minima (Sec. IV-C).
PAPER_SHADOW = Shadow("paper", 0.250, 15.01, 0.4167, 9.728)

#: The paper's Table "configs": lambda, phi (deg), w, F^max, M^max.
PAPER_TABLE: tuple[tuple[float, tuple[float, ...], tuple[int, ...], float, float], ...] = (
    (0.0, (54.74, -54.73, 54.74, -54.74, 54.73, -54.74), (-1, 1, -1, 1, -1, 1), 2.000, 0.2798),
    (0.25, (54.73, -54.74, 54.74, -54.73, 54.74, -54.74), (-1, 1, -1, 1, -1, 1), 2.000, 0.2798),
    (0.5, (53.73, -53.73, 53.73, -53.73, 53.73, -53.73), (-1, 1, -1, 1, -1, 1), 1.999, 0.2844),
    (0.75, (49.56, -49.56, 49.56, -49.56, 49.56, -49.56), (-1, 1, -1, 1, -1, 1), 1.969, 0.3009),
    (1.0, (38.84, -38.85, 38.84, -38.84, 38.85, -38.84), (-1, 1, -1, 1, -1, 1), 1.745, 0.3206),
)


@dataclass(frozen=True)
class NBILine:
    """The NBI sub-problem for one lambda, in the paper's units of ``t``."""

    lam: float
    p_target: float  # (1 - lambda) p* + lambda p0
    q_target: float  # lambda q* + (1 - lambda) q0
    a_p: float  # q0 - q*
    a_q: float  # p0 - p*

    @staticmethod
    def of(shadow: Shadow, lam: float) -> NBILine:
        a_p = shadow.q0 - shadow.q_star
        a_q = shadow.p0 - shadow.p_star
        if not (a_p > 0 and a_q > 0):
            raise ValueError(
                f"degenerate NBI line: shadow minima ({shadow.p_star}, {shadow.q0}) and "
                f"({shadow.p0}, {shadow.q_star}) do not span a front"
            )
        return NBILine(
            lam,
            (1 - lam) * shadow.p_star + lam * shadow.p0,
            lam * shadow.q_star + (1 - lam) * shadow.q0,
            a_p,
            a_q,
        )

    def spec(self) -> Minimax:
        return Minimax.of_blocks(1 / self.a_p, self.p_target, 1 / self.a_q, self.q_target)

    def slacks(self, p: float, q: float) -> tuple[float, float]:
        """``(s_p, s_q)``: the smallest ``t`` each block allows; ``t = max`` of the two."""
        return (p - self.p_target) / self.a_p, (q - self.q_target) / self.a_q


@dataclass(frozen=True)
class FrontPoint:
    """NBI(lambda) and the design attaining it."""

    lam: float
    t: float
    design: Design
    spin_class: int  # index into Front.spin_patterns

    def as_dict(self) -> dict[str, object]:
        return {"lambda": self.lam, "t": self.t, **self.design.as_dict()}


@dataclass(frozen=True)
class FrontSettings:
    """How to compute the front (see ``cobot design pareto --help``)."""

    problem: DesignProblem = field(default_factory=DesignProblem)
    n_lambdas: int = 101
    starts: int = 32  # random starts per spin class and lambda, screened (plus warm starts)
    polish: int = 2  # best distinct screened starts refined by SLSQP, per class and lambda
    shadow_starts: int = 256  # random starts per spin class for each shadow minimum
    shadow_polish: int = 8  # screened starts refined for each shadow minimum
    keep: int = 3  # distinct local optima carried from one lambda to the next
    seed: int = 0
    shadow: str = "best"  # "best" or "paper"
    symmetry: str = "full"  # "full": 8 classes; "rotation": the paper's 14 orbits
    workers: int = 0  # processes; 0: one per available core

    def __post_init__(self) -> None:
        if self.n_lambdas < 2:
            raise ValueError(f"n_lambdas must be >= 2, got {self.n_lambdas}")
        if self.starts < 1:
            raise ValueError(f"starts must be >= 1, got {self.starts}")
        if self.shadow_starts < 1:
            raise ValueError(f"shadow_starts must be >= 1, got {self.shadow_starts}")
        if self.polish < 1 or self.shadow_polish < 1:
            raise ValueError("polish and shadow_polish must be >= 1")
        if self.keep < 1:
            raise ValueError(f"keep must be >= 1, got {self.keep}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        if self.shadow not in ("best", "paper"):
            raise ValueError(f"shadow must be 'best' or 'paper', got {self.shadow!r}")
        if self.symmetry not in ("full", "rotation"):
            raise ValueError(f"symmetry must be 'full' or 'rotation', got {self.symmetry!r}")
        if self.workers < 0:
            raise ValueError(f"workers must be >= 0, got {self.workers}")

    @property
    def lambdas(self) -> Array:
        return np.linspace(0.0, 1.0, self.n_lambdas)


def spin_patterns(symmetry: str = "full") -> tuple[tuple[int, ...], ...]:
    """Sign patterns to search: 8 class representatives, or the paper's 14 orbits."""
    if symmetry == "full":
        return tuple(c.representative for c in spin_classes(6))
    if symmetry == "rotation":
        return tuple(o[0] for o in rotation_orbits(6))
    raise ValueError(f"symmetry must be 'full' or 'rotation', got {symmetry!r}")


@dataclass(frozen=True)
class Front:
    """The computed Pareto front approximation."""

    settings: FrontSettings
    shadow: Shadow  # the one used for the NBI line
    computed_shadow: Shadow  # lexicographic extremes found by the search
    points: tuple[FrontPoint, ...]
    spin_patterns: tuple[tuple[int, ...], ...]
    local_runs: int
    elapsed_s: float

    def as_dict(self) -> dict[str, object]:
        s = self.settings
        return {
            "shadow": self.shadow.as_dict(),
            "computed_shadow": self.computed_shadow.as_dict(),
            "front": [pt.as_dict() for pt in self.points],
            "settings": {
                "d": s.problem.d_m,
                "ratio": s.problem.ratio_m,
                "phi_max": s.problem.phi_max_deg,
                "lambdas": s.n_lambdas,
                "starts": s.starts,
                "polish": s.polish,
                "shadow_starts": s.shadow_starts,
                "shadow_polish": s.shadow_polish,
                "keep": s.keep,
                "seed": s.seed,
                "symmetry": s.symmetry,
                "spin_patterns": [list(w) for w in self.spin_patterns],
            },
            "local_runs": self.local_runs,
            "elapsed_s": self.elapsed_s,
        }


# ---------------------------------------------------------------------------
# The search (worker functions are pure functions of their task)
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class _Candidate:
    t: float  # objective of the problem it solves
    second: float  # tie-break: the slack block (NBI) or the other objective (shadow)
    pattern: int  # index of its spin pattern
    result: LocalResult


def _rng(seed: int, pattern: int, stage: int) -> np.random.Generator:
    return np.random.default_rng([seed, pattern, stage])


def _distinct_rows(x: Array, k: int, tol: float) -> list[int]:
    """Indices of the first ``k`` rows of ``x`` (N, 6) farther than ``tol`` from earlier picks."""
    out: list[int] = []
    for i, row in enumerate(x):
        if all(np.max(np.abs(row - x[j])) > tol for j in out):
            out.append(i)
            if len(out) == k:
                break
    return out


def _distinct(cands: Sequence[_Candidate], k: int) -> list[_Candidate]:
    """The first ``k`` candidates (in order) with pairwise different designs."""
    out: list[_Candidate] = []
    for c in cands:
        if all(
            o.pattern != c.pattern
            or np.max(np.abs(c.result.phi_rad - o.result.phi_rad)) > SAME_PHI_RAD
            for o in out
        ):
            out.append(c)
            if len(out) == k:
                break
    return out


def _lexicographic(cands: Sequence[_Candidate], shadow: bool = False) -> _Candidate:
    """The tie rule: best ``t``, then, among those within the tie tolerance, best ``second``."""
    tie = SHADOW_TIE * abs(min(c.t for c in cands)) if shadow else TIE
    return _rank(cands, tie)[0]


def _rank(cands: Sequence[_Candidate], tie: float) -> list[_Candidate]:
    """Best first: smallest ``t``; within ``tie`` of the best, smallest ``second``.

    Among the tied candidates only one per basin (the most accurate: the
    smallest ``t``) competes on ``second``, so the tie-break chooses between
    genuinely different designs and never slides along a flat valley (at
    ``p*`` the objective ``p`` is flat to second order along the tilt family
    while ``q`` is not). Sorting is stable, so equal keys keep their input
    order (which is deterministic: spin patterns in order, warm starts first).
    """
    if not cands:
        return []
    ordered = sorted(cands, key=lambda c: c.t)
    t_best = ordered[0].t
    tied = [c for c in ordered if c.t <= t_best + tie]
    heads: list[_Candidate] = []
    tails: list[_Candidate] = []
    for c in tied:  # ascending t: the first of each basin is its most accurate point
        same = any(
            h.pattern == c.pattern
            and np.max(np.abs(h.result.phi_rad - c.result.phi_rad)) <= SAME_BASIN_RAD
            for h in heads
        )
        (tails if same else heads).append(c)
    return sorted(heads, key=lambda c: c.second) + tails + ordered[len(tied) :]


def _best_distinct(phi: Array, value: Array, k: int) -> Array:
    """The ``k`` best distinct rows of screened end points ``phi`` (N, 6)."""
    order = np.argsort(value, kind="stable")
    return phi[order][_distinct_rows(phi[order], k, SAME_BASIN_RAD)]


def _shadow_candidate(which: str, pattern: int, r: LocalResult) -> _Candidate:
    p, q = float(r.p.max()), float(r.q.max())
    return _Candidate(p, q, pattern, r) if which == "p" else _Candidate(q, p, pattern, r)


def _nbi_candidate(line: NBILine, pattern: int, r: LocalResult) -> _Candidate:
    s_p, s_q = line.slacks(float(r.p.max()), float(r.q.max()))
    return _Candidate(max(s_p, s_q), min(s_p, s_q), pattern, r)


def _shadow_spec(which: str) -> Minimax:
    return Minimax.of_blocks(p_scale=1.0) if which == "p" else Minimax.of_blocks(q_scale=1.0)


@dataclass(frozen=True)
class _ShadowTask:
    problem: DesignProblem
    pattern: int
    w: tuple[int, ...]
    starts: int
    polish: int
    keep: int
    seed: int


@dataclass(frozen=True)
class _ShadowResult:
    p: tuple[_Candidate, ...]  # distinct minimisers of max p, best first
    q: tuple[_Candidate, ...]
    runs: int


def _shadow_task(task: _ShadowTask) -> _ShadowResult:
    """Both shadow minima for one spin pattern.

    Each side polishes its best screened starts, and also starts from the
    other side's best designs (so ``q* <= q0`` and ``p* <= p0`` hold by
    construction); the survivors get a final polish at :data:`FTOL_FINE`.
    """
    layout = SpinLayout.of(task.problem, task.w)
    lim = task.problem.phi_max_rad
    starts = _rng(task.seed, task.pattern, 0).uniform(-lim, lim, size=(2, task.starts, 6))
    specs = {"p": _shadow_spec("p"), "q": _shadow_spec("q")}
    runs = 0

    def solve(which: str, x: Sequence[Array], ftol: float = FTOL) -> list[_Candidate]:
        nonlocal runs
        runs += len(x)
        return [
            _shadow_candidate(which, task.pattern, solve_local(layout, specs[which], x0, ftol))
            for x0 in x
        ]

    def top(cands: Sequence[_Candidate]) -> list[_Candidate]:
        best = min(c.t for c in cands)
        return _distinct(_rank(cands, SHADOW_TIE * abs(best)), task.keep)

    first = {
        which: solve(which, _best_distinct(*screen(layout, specs[which], x), task.polish))
        for which, x in zip("pq", starts, strict=True)
    }
    out = {}
    for which, other in (("p", "q"), ("q", "p")):
        crossed = solve(which, [c.result.phi_rad for c in top(first[other])])
        chosen = top([*first[which], *crossed])
        out[which] = tuple(top(solve(which, [c.result.phi_rad for c in chosen], FTOL_FINE)))
        _tick()
    return _ShadowResult(out["p"], out["q"], runs)


@dataclass(frozen=True)
class _FrontTask:
    problem: DesignProblem
    pattern: int
    w: tuple[int, ...]
    shadow: Shadow
    lambdas: tuple[float, ...]
    starts: int
    polish: int
    keep: int
    seed: int
    p_seeds: tuple[Array, ...]  # warm starts at lambda = 0
    q_seeds: tuple[Array, ...]  # warm starts at lambda = 1


@dataclass(frozen=True)
class _FrontResult:
    candidates: tuple[tuple[_Candidate, ...], ...]  # per lambda: distinct, best first
    runs: int


def _front_task(task: _FrontTask) -> _FrontResult:
    """Continuation over lambda for one spin pattern: a forward and a backward sweep.

    Forward, each lambda starts from the ``keep`` best distinct designs of the
    previous one plus the ``polish`` best of ``starts`` screened random
    points; backward, from the best design of the next lambda, so that a
    branch found late is carried back.
    """
    layout = SpinLayout.of(task.problem, task.w)
    lim = task.problem.phi_max_rad
    lines = [NBILine.of(task.shadow, lam) for lam in task.lambdas]
    random_starts = _rng(task.seed, task.pattern, 1).uniform(
        -lim, lim, size=(len(lines), task.starts, 6)
    )
    runs = 0

    def solve(line: NBILine, starts: Sequence[Array]) -> list[_Candidate]:
        nonlocal runs
        runs += len(starts)
        spec = line.spec()
        return [_nbi_candidate(line, task.pattern, solve_local(layout, spec, x)) for x in starts]

    # One batched screening for every lambda (independent of the sweep).
    screened, values = screen(layout, [line.spec() for line in lines], random_starts)
    per_lambda: list[list[_Candidate]] = []
    carried = list(task.p_seeds)
    for k, line in enumerate(lines):
        fresh = _best_distinct(screened[k], values[k], task.polish)
        ranked = _distinct(_rank(solve(line, [*carried, *fresh]), TIE), task.keep)
        per_lambda.append(ranked)
        carried = [c.result.phi_rad for c in ranked]
        _tick()
    carried = list(task.q_seeds)
    for k in range(len(lines) - 1, -1, -1):
        ranked = _distinct(_rank([*per_lambda[k], *solve(lines[k], carried)], TIE), task.keep)
        per_lambda[k] = ranked
        carried = [ranked[0].result.phi_rad]
        _tick()
    return _FrontResult(tuple(tuple(c) for c in per_lambda), runs)


def _design(w: tuple[int, ...], r: LocalResult) -> Design:
    phi, rep = canonical(np.degrees(r.phi_rad), w)
    return Design(tuple(float(x) for x in phi), rep, float(r.p.max()), float(r.q.max()))


ProgressFn = Callable[[int, int], None]


def pareto_front(settings: FrontSettings, progress: ProgressFn | None = None) -> Front:
    """Shadow minima and NBI(lambda) for every lambda of ``settings``.

    Deterministic for a given ``settings.seed`` whatever the number of
    workers: each spin pattern has its own random streams, workers return
    candidates, and the merge (with the lexicographic tie rule) runs in the
    calling process in a fixed order.

    Parameters
    ----------
    settings : problem and search parameters.
    progress : called as ``progress(done, total)`` in the calling process.
    """
    t0 = time.perf_counter()
    patterns = spin_patterns(settings.symmetry)
    n_pat = len(patterns)
    lams = tuple(float(x) for x in settings.lambdas)
    total = 2 * n_pat + 2 * n_pat * len(lams)
    done = 0

    def advance(n: int) -> None:
        nonlocal done
        done += n
        if progress is not None:
            progress(done, total)

    workers = max(1, min(settings.workers or available_cores(), n_pat))
    with _Runner(workers, advance) as run:
        shadow_tasks = [
            _ShadowTask(
                settings.problem,
                i,
                w,
                settings.shadow_starts,
                settings.shadow_polish,
                settings.keep,
                settings.seed,
            )
            for i, w in enumerate(patterns)
        ]
        shadows: list[_ShadowResult] = run(_shadow_task, shadow_tasks)
        p_end = _lexicographic([c for s in shadows for c in s.p], shadow=True)
        q_end = _lexicographic([c for s in shadows for c in s.q], shadow=True)
        computed = Shadow(
            "best",
            p_end.t,
            p_end.second,
            q_end.second,
            q_end.t,
            _design(patterns[p_end.pattern], p_end.result),
            _design(patterns[q_end.pattern], q_end.result),
        )
        used = computed if settings.shadow == "best" else PAPER_SHADOW
        if used.degenerate:
            # One design minimises both p and q (e.g. a small phi_max): the front is a point.
            advance(n_pat * len(lams) * 2)
            points = tuple(FrontPoint(lam, 0.0, computed.p_design, p_end.pattern) for lam in lams)
            runs = sum(s.runs for s in shadows)
            return Front(settings, used, computed, points, patterns, runs, time.perf_counter() - t0)
        front_tasks = [
            _FrontTask(
                settings.problem,
                i,
                w,
                used,
                lams,
                settings.starts,
                settings.polish,
                settings.keep,
                settings.seed,
                tuple(c.result.phi_rad for c in shadows[i].p),
                tuple(c.result.phi_rad for c in shadows[i].q),
            )
            for i, w in enumerate(patterns)
        ]
        fronts: list[_FrontResult] = run(_front_task, front_tasks)
    points = []
    for k, lam in enumerate(lams):
        chosen = _lexicographic([c for fr in fronts for c in fr.candidates[k]])
        design = _design(patterns[chosen.pattern], chosen.result)
        points.append(FrontPoint(lam, chosen.t, design, chosen.pattern))
    runs = sum(s.runs for s in shadows) + sum(f.runs for f in fronts)
    return Front(settings, used, computed, tuple(points), patterns, runs, time.perf_counter() - t0)


def available_cores() -> int:
    """Cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


#: Where a task reports progress: the pool's queue in a worker, the driver in-process.
_tick_fn: Callable[[int], None] | None = None


def _init_worker(queue: mp.Queue) -> None:  # type: ignore[type-arg]
    global _tick_fn
    _tick_fn = queue.put


def _tick(n: int = 1) -> None:
    if _tick_fn is not None:
        _tick_fn(n)


class _Runner:
    """Map tasks in-process (one worker) or on a spawn pool, forwarding progress ticks."""

    def __init__(self, workers: int, advance: Callable[[int], None]) -> None:
        self.workers = workers
        self.advance = advance
        self.pool = None
        self.queue = None

    def __enter__(self) -> _Runner:
        if self.workers > 1:
            # spawn, not fork: the caller may hold threads (e.g. a Zenoh session).
            ctx = mp.get_context("spawn")
            self.queue = ctx.Queue()
            self.pool = ctx.Pool(self.workers, initializer=_init_worker, initargs=(self.queue,))
        return self

    def __exit__(self, *exc: object) -> None:
        if self.pool is not None:
            self.pool.terminate()
            self.pool.join()
        if self.queue is not None:
            self.queue.close()
            self.queue.join_thread()

    def __call__(self, fn: Callable, tasks: list) -> list:  # type: ignore[type-arg]
        if self.pool is None or self.queue is None:
            global _tick_fn
            saved, _tick_fn = _tick_fn, self.advance
            try:
                return [fn(task) for task in tasks]
            finally:
                _tick_fn = saved
        pending = self.pool.map_async(fn, tasks, chunksize=1)
        while not pending.ready():
            try:
                self.advance(self.queue.get(timeout=0.05))
            except queue.Empty:
                pass
        while True:  # ticks sent just before the last task ended
            try:
                self.advance(self.queue.get_nowait())
            except queue.Empty:
                break
        return pending.get()


def hypervolume(
    f_max: Sequence[float], m_max: Sequence[float], ref: tuple[float, float] = (0.0, 0.0)
) -> float:
    """Area of the ``(F^max, M^max)`` region dominated by the points (both maximised).

    Parameters
    ----------
    f_max, m_max : (K,) coordinates of the points.
    ref : the reference (worst) corner; the paper's units, default ``(0, 0)``.
    """
    pts = sorted(zip(map(float, f_max), map(float, m_max), strict=True), key=lambda x: -x[0])
    area, m_top = 0.0, ref[1]
    for f, m in pts:
        if f > ref[0] and m > m_top:
            area += (f - ref[0]) * (m - m_top)
            m_top = m
    return area
