"""Control allocator: analytic cases, optimality against SciPy, failures, caching."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linprog, lsq_linear, minimize

import robot_agent.allocation as allocation
from cobot.attainable import max_force_along, max_torque_along
from cobot.vehicle import combine, space_cobot
from robot_agent.allocation import STRATEGIES, Allocator, allocate

COBOT = space_cobot()
A6 = COBOT.effectiveness()
STACK = combine([(COBOT, (0, 0, 0), (1, 0, 0, 0)), (COBOT, (0, 0, 0.28), (1, 0, 0, 0))])
A12 = STACK.effectiveness()
#: A generic redundant layout (no coplanar generators), unlike the symmetric stack.
A9 = np.random.default_rng(42).normal(size=(6, 9))


def lp_scale(a: np.ndarray, target: np.ndarray, base: np.ndarray | None = None) -> float:
    """max s in [0, 1] with base + s target = a u, |u| <= 1 (HiGHS)."""
    n = a.shape[1]
    c = np.zeros(n + 1)
    c[-1] = -1.0
    b = np.zeros(6) if base is None else base
    res = linprog(
        c,
        A_eq=np.hstack([a, -target[:, None]]),
        b_eq=b,
        bounds=[(-1, 1)] * n + [(0, 1)],
        method="highs",
    )
    assert res.status == 0
    return float(res.x[-1])


def least_effort_reference(a: np.ndarray, target: np.ndarray, x0: np.ndarray) -> float:
    """min ||u|| with a u = target, |u| <= 1, by SLSQP (a generic reference), best of several
    starts: the given feasible point, the clipped minimum-norm solution and zero. Only results
    that meet the constraints count (SLSQP's own flag varies between SciPy versions)."""
    best = None
    for start in (x0, np.clip(np.linalg.pinv(a) @ target, -1, 1), np.zeros(a.shape[1])):
        res = minimize(
            lambda u: u @ u,
            start,
            jac=lambda u: 2 * u,
            constraints=[{"type": "eq", "fun": lambda u: a @ u - target, "jac": lambda u: a}],
            bounds=[(-1, 1)] * a.shape[1],
            method="SLSQP",
            options={"ftol": 1e-14, "maxiter": 500},
        )
        ok = np.abs(a @ res.x - target).max() < 1e-7 and np.abs(res.x).max() <= 1 + 1e-9
        if ok and (best is None or res.x @ res.x < best @ best):
            best = res.x
    assert best is not None, f"SLSQP met a u = {target} within |u| <= 1 from no start"
    return float(np.linalg.norm(best))


def random_wrenches(a: np.ndarray, scale: float, n: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [a @ rng.uniform(-1, 1, a.shape[1]) * scale for _ in range(n)]


# ---------------------------------------------------------------------------
# Attainable wrenches: exact inverse / pseudo-inverse
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_square_attainable_is_exact_inverse(strategy: str) -> None:
    u_true = np.array([0.9, -0.3, 0.5, -1.0, 0.0, 0.7])
    w = A6 @ u_true
    res = Allocator(A6).allocate(w, strategy)
    np.testing.assert_allclose(res.commands, u_true, atol=1e-12)
    np.testing.assert_allclose(res.achieved, w, atol=1e-12)
    assert np.abs(res.remainder).max() < 1e-12 and res.exact and res.scale == pytest.approx(1)
    assert res.saturated.tolist() == [False, False, False, True, False, False]


def test_redundant_attainable_is_minimum_norm() -> None:
    w = A12 @ np.full(12, 0.2)
    res = Allocator(A12).allocate(w)
    np.testing.assert_allclose(res.commands, np.linalg.pinv(A12) @ w, atol=1e-12)
    assert res.iterations == 0 and res.exact


@pytest.mark.parametrize("a", [A12, A9], ids=["stack", "generic9"])
@pytest.mark.parametrize("strategy", ["preserve_direction", "torque_priority", "least_squares"])
def test_attainable_beyond_pinv_is_exact_and_least_effort(a: np.ndarray, strategy: str) -> None:
    """Redundant rotors reach wrenches whose minimum-norm solution is out of bounds."""
    alloc = Allocator(a)
    pinv = np.linalg.pinv(a)
    rng = np.random.default_rng(1)
    checked = 0
    while checked < 6:
        u = rng.uniform(-1, 1, a.shape[1])
        w = a @ u
        if np.abs(pinv @ w).max() <= 1:
            continue
        res = alloc.allocate(w, strategy)
        assert res.exact, res
        assert np.abs(res.commands).max() <= 1.0
        ref = least_effort_reference(a, w, u)
        assert np.linalg.norm(res.commands) <= ref + 1e-7
        checked += 1


# ---------------------------------------------------------------------------
# Saturated wrenches
# ---------------------------------------------------------------------------


def test_preserve_direction_known_scale_square() -> None:
    u = np.array([1.0, -0.5, 0.25, 0.0, -0.75, 0.5])
    res = Allocator(A6).allocate(A6 @ u * 4.0)
    assert res.scale == pytest.approx(0.25, abs=1e-12)
    np.testing.assert_allclose(res.commands, u, atol=1e-12)
    np.testing.assert_allclose(res.achieved, A6 @ u, atol=1e-12)
    assert res.saturated.tolist() == [True, False, False, False, False, False]


@pytest.mark.parametrize("a", [A6, A12, A9], ids=["cobot", "stack", "generic9"])
@pytest.mark.parametrize("axis", [0, 1, 2])
def test_preserve_direction_scale_equals_max_force(a: np.ndarray, axis: int) -> None:
    """Twice the largest pure force along an axis comes out scaled by exactly 1/2."""
    e = np.eye(3)[axis]
    fmax = max_force_along(a, e)  # cobot.attainable, an independent facet computation
    res = Allocator(a).allocate(np.concatenate([2 * fmax * e, np.zeros(3)]))
    assert res.scale == pytest.approx(0.5, abs=1e-9)
    np.testing.assert_allclose(res.achieved, np.concatenate([fmax * e, np.zeros(3)]), atol=1e-9)
    assert res.saturated.any()


@pytest.mark.parametrize("a", [A6, A12, A9], ids=["cobot", "stack", "generic9"])
def test_preserve_direction_matches_lp(a: np.ndarray) -> None:
    alloc = Allocator(a)
    for w in random_wrenches(a, 3.0, 25, seed=3):
        res = alloc.allocate(w)
        s = lp_scale(a, w)
        assert res.scale == pytest.approx(s, abs=1e-8)
        np.testing.assert_allclose(res.achieved, s * w, atol=1e-9 * (1 + np.abs(w).max()))
        assert np.abs(res.commands).max() <= 1.0


def test_preserve_direction_vertex() -> None:
    """Three times a vertex of the zonotope: scale 1/3, every rotor at its bound."""
    y = np.array([0.3, -1.0, 0.2, 0.5, 0.1, -0.7])
    sigma = np.sign(A12.T @ y)  # the vertex maximising y . w
    res = Allocator(A12).allocate(3 * A12 @ sigma)
    assert res.scale == pytest.approx(1 / 3, abs=1e-12)
    np.testing.assert_allclose(res.commands, sigma, atol=1e-12)
    assert res.saturated.all()


@pytest.mark.parametrize("a", [A6, A12, A9], ids=["cobot", "stack", "generic9"])
def test_torque_priority_keeps_attainable_torque(a: np.ndarray) -> None:
    alloc = Allocator(a)
    rng = np.random.default_rng(5)
    for _ in range(10):
        d = rng.normal(size=3)
        m = 0.8 * max_torque_along(a, d) * d / np.linalg.norm(d)  # [0; M] attainable
        f = rng.normal(size=3) * 50.0  # far beyond reach
        w = np.concatenate([f, m])
        res = alloc.allocate(w, "torque_priority")
        np.testing.assert_allclose(res.achieved[3:], m, atol=1e-9)
        # The force keeps its direction, as large as the torque leaves room for.
        lam = lp_scale(a, np.concatenate([f, np.zeros(3)]), np.concatenate([np.zeros(3), m]))
        np.testing.assert_allclose(res.achieved[:3], lam * f, atol=1e-8)
        assert res.torque_scale == pytest.approx(1.0, abs=1e-9)
        # preserve_direction would have cut the torque down with the force
        assert alloc.allocate(w).torque_scale < 0.5


def test_torque_priority_scales_unattainable_torque() -> None:
    d = np.array([0.0, 0.0, 1.0])
    mmax = max_torque_along(A6, d)
    res = Allocator(A6).allocate(np.array([1.0, 0, 0, 0, 0, 3 * mmax]), "torque_priority")
    np.testing.assert_allclose(res.achieved, [0, 0, 0, 0, 0, mmax], atol=1e-9)
    assert res.torque_scale == pytest.approx(1 / 3) and res.force_scale == pytest.approx(0)


@pytest.mark.parametrize(
    "a",
    [A6, A12, A9, np.delete(A12, 4, axis=1), A6[:, :5]],
    ids=["cobot", "stack", "generic9", "stack-minus-one", "6x5"],
)
def test_least_squares_matches_lsq_linear(a: np.ndarray) -> None:
    alloc = Allocator(a, require_full_rank=False)
    for scale in (1.5, 4.0, 20.0):
        for w in random_wrenches(a, scale, 15, seed=int(scale * 10)):
            w = w + np.random.default_rng(0).normal(size=6) * 0.05  # off-range part for 6x5
            res = alloc.allocate(w, "least_squares")
            ref = lsq_linear(a, w, bounds=(-1, 1), method="bvls", tol=1e-14)
            np.testing.assert_allclose(res.achieved, a @ ref.x, atol=1e-9)
            assert np.abs(res.commands).max() <= 1.0 and res.converged
            # least effort among the minimisers
            assert np.linalg.norm(res.commands) <= np.linalg.norm(ref.x) + 1e-9


def test_least_squares_least_effort_on_degenerate_stack_face() -> None:
    """The stack's facets hold 6-8 generators: the minimiser is not unique there."""
    alloc = Allocator(A12)
    for w in random_wrenches(A12, 4.0, 20, seed=11):
        res = alloc.allocate(w, "least_squares")
        sat = np.abs(res.commands) >= 1 - 1e-9
        free = ~sat
        if free.sum() <= 5:
            continue
        target = A12[:, free] @ res.commands[free]
        # fix the saturated rotors; the rest must be the least-effort solution
        ref = least_effort_reference(A12[:, free], target, res.commands[free])
        assert np.linalg.norm(res.commands[free]) <= ref + 1e-7


def test_clip_is_naive_clipping() -> None:
    w = A6 @ np.array([2.0, -0.5, 0.1, 0, 0, 0])
    res = Allocator(A6).allocate(w, "clip")
    np.testing.assert_allclose(res.commands, np.clip(np.linalg.inv(A6) @ w, -1, 1), atol=1e-12)
    # and it bends the wrench's direction, unlike preserve_direction
    cos = res.achieved @ w / np.linalg.norm(res.achieved) / np.linalg.norm(w)
    assert cos < 1 - 1e-3


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_commands_always_within_limits(strategy: str) -> None:
    alloc = Allocator(A12, limits=np.linspace(0.3, 1.0, 12))
    lim = np.linspace(0.3, 1.0, 12)
    for w in random_wrenches(A12, 5.0, 20, seed=2):
        res = alloc.allocate(w, strategy)
        assert np.all(np.abs(res.commands) <= lim)
        np.testing.assert_allclose(res.achieved, A12 @ res.commands)
        np.testing.assert_allclose(res.remainder, w - res.achieved)
        np.testing.assert_array_equal(res.saturated, np.abs(res.commands) >= lim * (1 - 1e-9))


def test_per_rotor_limits_match_lsq_linear() -> None:
    lim = np.array([1.0, 0.5, 1.0, 0.5, 1.0, 0.5])
    alloc = Allocator(A6, limits=lim)
    for w in random_wrenches(A6, 2.0, 10, seed=4):
        res = alloc.allocate(w, "least_squares")
        ref = lsq_linear(A6, w, bounds=(-lim, lim), method="bvls", tol=1e-14)
        np.testing.assert_allclose(res.achieved, A6 @ ref.x, atol=1e-9)


# ---------------------------------------------------------------------------
# Rotor failures and rank
# ---------------------------------------------------------------------------


def test_failed_rotor_6x5_best_achievable() -> None:
    alloc = Allocator(A6, failed=[2])
    assert alloc.rank == 5 and alloc.failed == (2,)
    a5 = np.delete(A6, 2, axis=1)
    w = np.array([0.2, -0.1, 0.4, 0.01, 0.0, -0.02])
    for strategy in STRATEGIES:
        res = alloc.allocate(w, strategy)
        assert res.commands[2] == 0.0 and not res.saturated[2]
        assert np.abs(res.commands).max() <= 1.0
        np.testing.assert_allclose(res.remainder, w - A6 @ res.commands, atol=1e-15)
    # least squares: the best achievable wrench, as lsq_linear finds it
    res = alloc.allocate(w, "least_squares")
    ref = lsq_linear(a5, w, bounds=(-1, 1), method="bvls", tol=1e-14)
    np.testing.assert_allclose(res.achieved, a5 @ ref.x, atol=1e-9)
    assert np.linalg.norm(res.remainder) > 1e-3  # one direction is lost
    # within reach, every strategy gives the projection: the remainder is
    # orthogonal to everything the five rotors can still do
    for strategy in STRATEGIES:
        small = alloc.allocate(0.1 * w, strategy)
        assert np.abs(a5.T @ small.remainder).max() < 1e-12
        assert not small.exact and np.linalg.norm(small.remainder) > 1e-4


def test_failed_rotor_6x5_preserve_direction_keeps_reachable_direction() -> None:
    alloc = Allocator(A6, failed=[0])
    a5 = A6[:, 1:]
    q = np.linalg.svd(a5)[0][:, :5]
    w = np.array([3.0, 1.0, -2.0, 0.1, 0.2, 0.0])
    proj = q @ (q.T @ w)  # the part of w the five rotors can point at
    res = alloc.allocate(w)
    s = float(res.achieved @ proj / (proj @ proj))
    np.testing.assert_allclose(res.achieved, s * proj, atol=1e-9)
    assert s == pytest.approx(lp_scale(a5, proj), abs=1e-8)
    assert 0 < s < 1


def test_failed_rotor_in_stack_6x11() -> None:
    alloc = Allocator(A12, failed=[7])
    a11 = np.delete(A12, 7, axis=1)
    assert alloc.rank == 6
    for w in random_wrenches(a11, 2.5, 10, seed=9):
        res = alloc.allocate(w)
        assert res.commands[7] == 0.0
        assert res.scale == pytest.approx(lp_scale(a11, w), abs=1e-8)
        np.testing.assert_allclose(res.achieved, res.scale * w, atol=1e-9)


def test_all_rotors_failed_allocates_nothing() -> None:
    alloc = Allocator(A6, failed=range(6))
    w = np.ones(6)
    res = alloc.allocate(w)
    assert alloc.rank == 0 and not res.commands.any()
    np.testing.assert_array_equal(res.remainder, w)


def test_rank_deficient_nominal_matrix_raises_unless_allowed() -> None:
    planar = A6.copy()
    planar[2] = 0.0  # no rotor can push along body z
    with pytest.raises(ValueError, match="rank 5 < 6"):
        Allocator(planar)
    alloc = Allocator(planar, require_full_rank=False)
    res = alloc.allocate(np.array([0.1, 0, 1.0, 0, 0, 0]), "least_squares")
    assert res.remainder[2] == pytest.approx(1.0)


# ---------------------------------------------------------------------------
# Caching
# ---------------------------------------------------------------------------


def test_cache_invalidation() -> None:
    alloc = Allocator(A6)
    assert alloc.factorisations == 1
    w = A6 @ np.full(6, 0.5)
    assert not alloc.set_effectiveness(A6.copy())  # same geometry: kept
    assert not alloc.set_failed(())
    assert not alloc.set_limits(1.0)
    alloc.allocate(w)
    assert alloc.factorisations == 1
    # the centre of mass moves (a payload): new matrix, new factorisation
    a_shift = COBOT.effectiveness(com_m=(0.02, 0.0, -0.01))
    assert alloc.set_effectiveness(a_shift) and alloc.factorisations == 2
    np.testing.assert_allclose(alloc.allocate(w).commands, np.linalg.solve(a_shift, w))
    assert alloc.set_failed([3]) and alloc.factorisations == 3
    assert alloc.allocate(w).commands[3] == 0.0
    assert alloc.set_failed([]) and alloc.factorisations == 4
    np.testing.assert_allclose(alloc.allocate(w).commands, np.linalg.solve(a_shift, w))
    assert alloc.set_limits(0.9) and alloc.factorisations == 5


def test_results_survive_reconfiguration() -> None:
    alloc = Allocator(A6)
    res = alloc.allocate(A6 @ np.full(6, 0.3))
    alloc.set_failed([0])
    np.testing.assert_allclose(res.achieved, A6 @ np.full(6, 0.3), atol=1e-12)


def test_one_shot_allocate_caches(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(allocation, "_CACHE", type(allocation._CACHE)())
    w = A12 @ np.full(12, 0.9) * 2
    r1 = allocate(w, A12)
    r2 = allocate(w, A12)
    assert len(allocation._CACHE) == 1
    np.testing.assert_array_equal(r1.commands, r2.commands)
    np.testing.assert_allclose(r1.commands, Allocator(A12).allocate(w).commands)


def test_lp_fallback_above_facet_limit(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(allocation, "MAX_FACETS", 10)
    alloc = Allocator(A9)
    assert alloc.facets is None
    monkeypatch.undo()
    ref = Allocator(A9)
    assert ref.facets is not None
    for w in random_wrenches(A9, 3.0, 8, seed=8):
        for strategy in ("preserve_direction", "torque_priority"):
            np.testing.assert_allclose(
                alloc.allocate(w, strategy).achieved, ref.allocate(w, strategy).achieved, atol=1e-7
            )
        assert alloc.attainable(w) == ref.attainable(w)


# ---------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("wrench", "match"),
    [
        ([1, 2, 3], "6 numbers"),
        ([np.nan, 0, 0, 0, 0, 0], "finite"),
        ([np.inf, 0, 0, 0, 0, 0], "finite"),
        (np.zeros((6, 1)), "6 numbers"),
    ],
)
def test_bad_wrench(wrench: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Allocator(A6).allocate(wrench)


def test_nan_wrench_as_float_array_is_caught_on_the_fast_path() -> None:
    w = np.array([0.0, 0.0, np.nan, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="finite"):
        Allocator(A12).allocate(w)


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="strategy"):
        Allocator(A6).allocate(np.zeros(6), "fastest")
    with pytest.raises(ValueError, match="6 x N"):
        Allocator(np.zeros((5, 6)))
    bad = A6.copy()
    bad[1, 2] = np.nan
    with pytest.raises(ValueError, match=r"non-finite entry at \(1, 2\)"):
        Allocator(bad)
    with pytest.raises(ValueError, match="limits"):
        Allocator(A6, limits=0.0)
    with pytest.raises(ValueError, match="out of range"):
        Allocator(A6, failed=[6])
