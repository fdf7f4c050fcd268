"""Safety filter: exact QP, barrier validity, head-on pairs, walls, the ten-robot
swap (planar and 3-D) simulated as double integrators at 100 Hz."""

from __future__ import annotations

import math
import timeit

import numpy as np
import pytest
from scipy.optimize import minimize

from cobot.attainable import analyse
from cobot.state import Reference
from cobot.vehicle import space_cobot
from robot_agent.safety import (
    SafetyParams,
    closest_feasible,
    least_violation,
    params_from_vehicle,
    safe_acceleration,
)
from robot_agent.trajectory import limits_from_vehicle, plan

VEHICLE = space_cobot()
LIMITS = limits_from_vehicle(VEHICLE)  # the references use half the attainable force
SAFETY_DISTANCE_M = 0.5  # robots of radius 0.21 m: 8 cm between envelopes
PARAMS = params_from_vehicle(VEHICLE, SAFETY_DISTANCE_M, clearance_m=0.09)
BOX = np.array([[-4.0, -3.0, -1.0], [4.0, 3.0, 5.0]])  # the default module
CENTRE = np.array([0.0, 0.0, 2.0])
DT = 0.01  # 100 Hz
OMEGA_N, ZETA = 1.5, 1.0
KX, KV = OMEGA_N**2, 2.0 * ZETA * OMEGA_N


def simulate(starts, goals, params=PARAMS, box=BOX, t_max_s=60.0, tol_m=0.05):
    """Robots as double integrators: trajectory -> PD -> safety filter -> bounded acceleration.

    Each robot knows its own state and only the others' states of the previous tick
    (what it last heard over the wire). Returns the ground-truth record.
    """
    p = np.array(starts, dtype=float)
    goals = np.array(goals, dtype=float)
    n = len(p)
    v = np.zeros_like(p)
    plans = [plan(Reference(p[i]), goals[i], None, LIMITS).translation for i in range(n)]
    heard_p, heard_v = p.copy(), v.copy()
    others = [np.array([j for j in range(n) if j != i], dtype=int) for i in range(n)]
    out = {"min_distance": math.inf, "min_wall_gap": math.inf, "relaxed": 0, "ties": 0}
    out["max_accel"] = 0.0
    steps = int(round(t_max_s / DT))
    for k in range(steps):
        t = k * DT
        u = np.empty_like(p)
        for i in range(n):
            x_d, v_d, a_d = plans[i].at(t)
            nominal = a_d + KX * (x_d - p[i]) + KV * (v_d - v[i])
            o = others[i]
            res = safe_acceleration(p[i], v[i], nominal, heard_p[o], heard_v[o], box, params)
            u[i] = res.acceleration_m_s2
            out["relaxed"] += res.relaxed
            out["ties"] += res.tie_break
        out["max_accel"] = max(out["max_accel"], float(np.linalg.norm(u, axis=1).max()))
        heard_p, heard_v = p.copy(), v.copy()
        p = p + v * DT + 0.5 * u * DT * DT  # exact for a constant acceleration over the tick
        v = v + u * DT
        if n > 1:
            d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=2)
            out["min_distance"] = min(out["min_distance"], float(d[np.triu_indices(n, 1)].min()))
        if box is not None:
            gap = np.minimum(p - box[0], box[1] - p).min()
            out["min_wall_gap"] = min(out["min_wall_gap"], float(gap))
        err = np.linalg.norm(p - goals, axis=1)
        if err.max() < tol_m and np.linalg.norm(v, axis=1).max() < 0.05:
            out.update(done_s=t + DT, position=p, error=err)
            return out
    out.update(done_s=None, position=p, error=np.linalg.norm(p - goals, axis=1))
    return out


def rand_unit(rng: np.random.Generator) -> np.ndarray:
    d = rng.normal(size=3)
    return d / np.linalg.norm(d)


# --------------------------------------------------------------------------- the QP


def slsqp_projection(u0, n, c, r, starts=()):
    """The same QP by scipy's SLSQP, best of a few starting points."""
    best = None
    for x0 in (np.zeros(3), -r * n.mean(axis=0), *starts):
        res = minimize(
            lambda x: float(((x - u0) ** 2).sum()),
            x0,
            jac=lambda x: 2 * (x - u0),
            constraints=[
                {"type": "ineq", "fun": lambda x: c - n @ x, "jac": lambda x: -n},
                {"type": "ineq", "fun": lambda x: r * r - x @ x, "jac": lambda x: -2 * x},
            ],
            method="SLSQP",
            options={"ftol": 1e-14, "maxiter": 500},
        )
        # At this ftol SLSQP often ends with "positive directional derivative" at the
        # optimum: judge its point, not its flag.
        ok = np.all(n @ res.x <= c + 1e-8) and res.x @ res.x <= r * r + 1e-8
        if ok and (best is None or res.fun < best.fun):
            best = res
    return best


def nonnegative_fit(g, columns):
    """``min |g - G lam|`` over ``lam >= 0`` by enumerating every support of ``lam``.

    Exact for the few columns of a KKT check (at most a handful of active constraints):
    the optimum's support is one of the subsets, and on its support ``lam`` is the plain
    least-squares solution. Returns ``(residual, lam)``; no optimiser, no starting point.
    """
    g = np.asarray(g, dtype=float)
    cols = np.asarray(columns, dtype=float).reshape(len(g), -1)
    k = cols.shape[1]
    best = (float(np.linalg.norm(g)), np.zeros(k))
    for mask in range(1, 2**k):
        idx = [i for i in range(k) if mask >> i & 1]
        lam, *_ = np.linalg.lstsq(cols[:, idx], g, rcond=None)
        if np.all(lam >= 0.0):
            res = float(np.linalg.norm(g - cols[:, idx] @ lam))
            if res < best[0]:
                best = (res, np.zeros(k))
                best[1][idx] = lam
    return best


KKT_ACTIVE = 1e-9  # a constraint this close to its bound counts as active
KKT_RESIDUAL = 1e-8


def projection_kkt_residual(u, u0, n, c, r):
    """How far ``u`` is from the KKT conditions of ``min |x - u0|^2 s.t. n x <= c, |x| <= r``.

    The problem is convex, so a feasible point whose residual is 0 is the global optimum:
    ``u0 - u = sum lam_k n_k + mu u`` with ``lam, mu >= 0`` over the active constraints.
    """
    active = [n[k] for k in range(len(c)) if n[k] @ u >= c[k] - KKT_ACTIVE]
    if u @ u >= r * r - 2 * r * KKT_ACTIVE:
        active.append(u)
    if not active:
        return float(np.linalg.norm(u0 - u))
    return nonnegative_fit(u0 - u, np.array(active).T)[0]


def least_violation_kkt_residual(s, u, n, c, r):
    """How far ``(u, s)`` is from the KKT conditions of ``min t s.t. n x - c <= t, |x| <= r``:
    ``sum lam_k n_k + mu u = 0`` and ``sum lam_k = 1`` with ``lam, mu >= 0`` over the
    constraints active at ``t = s`` (convex: residual 0 means ``s`` is the minimum)."""
    cols = [np.r_[n[k], 1.0] for k in range(len(c)) if n[k] @ u - c[k] >= s - KKT_ACTIVE]
    if u @ u >= r * r - 2 * r * KKT_ACTIVE:
        cols.append(np.r_[u, 0.0])
    if not cols:
        return 1.0
    return nonnegative_fit(np.r_[0.0, 0.0, 0.0, 1.0], np.array(cols).T)[0]


@pytest.mark.parametrize("seed", range(6))
def test_closest_feasible_is_the_exact_optimum(seed):
    rng = np.random.default_rng(seed)
    for case in range(40):
        m = int(rng.integers(1, 7))
        n = rng.normal(size=(m, 3))
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        c = rng.normal(size=m) * 0.5
        u0 = rng.normal(size=3) * 2.0
        u, ok = closest_feasible(u0, n, c, 1.0)
        s, u_star = least_violation(n, c, 1.0)
        assert ok == (s <= 1e-9)
        assert np.all(n @ u_star - c <= s + 1e-12) and u_star @ u_star <= 1 + 1e-12
        # The references are the optimality conditions themselves (convex problems: KKT
        # is sufficient), checked exactly, so they hold whatever optimiser SciPy ships.
        if ok:
            assert np.all(n @ u <= c + 1e-8) and u @ u <= 1 + 1e-8
            kkt = projection_kkt_residual(u, u0, n, c, 1.0)
            assert kkt <= KKT_RESIDUAL, f"case {case}: u={u} is not the optimum (KKT {kkt:.2e})"
        else:
            kkt = least_violation_kkt_residual(s, u_star, n, c, 1.0)
            assert kkt <= KKT_RESIDUAL, f"case {case}: s={s} is not the minimum (KKT {kkt:.2e})"


def test_the_kkt_references_reject_points_that_are_not_optimal():
    """The references above can fail: a feasible non-optimal point, a too-large s."""
    n = np.array([[1.0, 0.0, 0.0]])
    u0 = np.array([2.0, 2.0, 0.0])
    best = np.array([0.5, math.sqrt(0.75), 0.0])
    assert projection_kkt_residual(best, u0, n, [0.5], 1.0) < 1e-12
    assert projection_kkt_residual(np.array([0.5, 0.0, 0.0]), u0, n, [0.5], 1.0) > 0.5
    assert projection_kkt_residual(np.array([0.0, 1.0, 0.0]), u0, n, [0.5], 1.0) > 0.1
    # Two opposite planes x <= -0.8, -x <= -0.8: the least violation is 0.8 at x = 0.
    n2 = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    c2 = np.array([-0.8, -0.8])
    assert least_violation_kkt_residual(0.8, np.zeros(3), n2, c2, 1.0) < 1e-12
    assert least_violation_kkt_residual(1.0, np.array([0.2, 0, 0]), n2, c2, 1.0) > 0.1


def test_projection_onto_one_plane_and_ball_by_hand():
    n = np.array([[1.0, 0.0, 0.0]])
    # Plane only: u0 = (2, 0.3, 0) -> (0.5, 0.3, 0) within the ball of radius 1.
    u, ok = closest_feasible([2.0, 0.3, 0.0], n, [0.5], 1.0)
    assert ok
    np.testing.assert_allclose(u, [0.5, 0.3, 0.0], atol=1e-15)
    # Plane and sphere: u0 = (2, 2, 0) -> on the circle x = 0.5, |u| = 1, towards +y.
    u, ok = closest_feasible([2.0, 2.0, 0.0], n, [0.5], 1.0)
    np.testing.assert_allclose(u, [0.5, math.sqrt(0.75), 0.0], atol=1e-15)
    # Infeasible within the ball.
    _, ok = closest_feasible([0.0, 0.0, 0.0], n, [-1.5], 1.0)
    assert not ok


# --------------------------------------------------------------------------- the filter


def test_nothing_near_returns_the_nominal_exactly():
    nom = np.array([0.05, -0.1, 0.02])
    for q, qv, box in [
        (np.zeros((0, 3)), np.zeros((0, 3)), None),
        (np.zeros((0, 3)), np.zeros((0, 3)), BOX),
        (np.array([[2.5, 0.0, 2.0], [-2.0, 1.0, 2.0]]), np.zeros((2, 3)), BOX),
    ]:
        res = safe_acceleration(CENTRE, [0.1, 0.0, 0.0], nom, q, qv, box, PARAMS)
        assert np.array_equal(res.acceleration_m_s2, nom)
        assert not res.active and not res.relaxed and not res.tie_break
    # A nominal beyond the bound is saturated, direction kept.
    big = np.array([3.0, 4.0, 0.0])
    res = safe_acceleration(CENTRE, np.zeros(3), big, [], [], None, PARAMS)
    np.testing.assert_allclose(res.acceleration_m_s2, big / 5.0 * PARAMS.max_acceleration_m_s2)
    assert res.min_distance_m == math.inf and res.min_wall_gap_m == math.inf


def test_params_from_vehicle():
    att = analyse(VEHICLE.effectiveness())
    assert PARAMS.max_acceleration_m_s2 == pytest.approx(0.75 * att.F_max / 6.05)
    assert PARAMS.wall_margin_m == pytest.approx(0.21 + 0.09)
    # The filter can brake harder than any reference asks.
    assert PARAMS.max_acceleration_m_s2 > LIMITS.max_acceleration_m_s2


@pytest.mark.parametrize("seed", range(5))
def test_each_constraint_alone_is_feasible_on_the_barrier_boundary(seed):
    # h = 0: closing at exactly the speed from which both can still stop with a_b each.
    rng = np.random.default_rng(seed)
    params = params_from_vehicle(VEHICLE, SAFETY_DISTANCE_M, 0.09, tie_break_deg=0.0)
    a_b = params.braking_m_s2
    d_s = params.safety_distance_m + params.buffer_m
    for _ in range(50):
        n = rand_unit(rng)
        gap = rng.uniform(1e-3, 1.5)
        closing = math.sqrt(2 * 2 * a_b * gap)
        side = np.cross(n, rand_unit(rng))
        side *= rng.uniform(0, 0.3) / np.linalg.norm(side)
        q = CENTRE - n * (d_s + gap)
        v_rel = -closing * n + side
        share = rng.uniform(0, 1)  # how the relative velocity is split between the two
        v_me, v_it = share * v_rel, (share - 1) * v_rel
        nominal = -params.max_acceleration_m_s2 * n  # pushing straight at it
        res = safe_acceleration(CENTRE, v_me, nominal, [q], [v_it], None, params)
        assert not res.relaxed
        assert res.active_neighbours == (0,)
        # At least the robot's half of the braking: n . u >= a_b - tangential / 2.
        tang = (v_rel @ v_rel - closing**2) / (d_s + gap)
        assert res.acceleration_m_s2 @ n >= a_b - tang / 2 - 1e-9
        assert np.linalg.norm(res.acceleration_m_s2) <= params.max_acceleration_m_s2 + 1e-12


@pytest.mark.parametrize(
    "speed,offset", [(0.1, 0.0), (0.3, 0.0), (0.6, 0.0), (0.6, 0.05), (0.3, 0.3)]
)
def test_head_on_pair_never_closer_than_the_safety_distance(speed, offset):
    # Pure filter, no tie-breaker: two robots flung at each other, nominals pushing on.
    params = params_from_vehicle(VEHICLE, SAFETY_DISTANCE_M, 0.09, tie_break_deg=0.0)
    p = np.array([CENTRE + [-1.5, -offset / 2, 0], CENTRE + [1.5, offset / 2, 0]])
    v = np.array([[speed, 0, 0], [-speed, 0, 0]])
    heard_p, heard_v = p.copy(), v.copy()
    closest = math.inf
    for _ in range(700):
        u = np.empty_like(p)
        for i, j in ((0, 1), (1, 0)):
            nominal = 2.0 * (p[j] - p[i])  # straight at the other one
            res = safe_acceleration(
                p[i], v[i], nominal, heard_p[j : j + 1], heard_v[j : j + 1], BOX, params
            )
            u[i] = res.acceleration_m_s2
        heard_p, heard_v = p.copy(), v.copy()
        p, v = p + v * DT + 0.5 * u * DT * DT, v + u * DT
        closest = min(closest, float(np.linalg.norm(p[0] - p[1])))
    assert closest >= SAFETY_DISTANCE_M
    assert closest <= SAFETY_DISTANCE_M + 0.05  # and it does not stop needlessly far


def test_symmetric_head_on_deadlocks_without_the_tie_breaker_and_passes_with_it():
    starts = [CENTRE + [-1.5, 0, 0], CENTRE + [1.5, 0, 0]]
    goals = starts[::-1]
    plain = params_from_vehicle(VEHICLE, SAFETY_DISTANCE_M, 0.09, tie_break_deg=0.0)
    stuck = simulate(starts, goals, plain, t_max_s=25.0)
    assert stuck["done_s"] is None
    assert stuck["error"].min() > 1.0  # stopped face to face, half-way
    assert SAFETY_DISTANCE_M <= stuck["min_distance"] <= SAFETY_DISTANCE_M + 0.02
    passed = simulate(starts, goals, PARAMS, t_max_s=25.0)
    assert passed["done_s"] is not None and passed["ties"] > 0
    assert passed["error"].max() < 0.05
    assert passed["min_distance"] >= SAFETY_DISTANCE_M


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("speed", [0.2, 0.5])
def test_a_robot_sent_through_a_wall_stops_at_the_margin(axis, speed):
    margin = PARAMS.wall_margin_m
    p = CENTRE.copy()
    v = np.zeros(3)
    v[axis] = speed
    target = CENTRE.copy()
    target[axis] = BOX[1, axis] + 1.0  # beyond the wall
    worst = math.inf
    for _ in range(2500):
        nominal = KX * (target - p) - KV * v
        res = safe_acceleration(p, v, nominal, [], [], BOX, PARAMS)
        assert not res.tie_break  # walls never trigger the sideways turn
        u = res.acceleration_m_s2
        p, v = p + v * DT + 0.5 * u * DT * DT, v + u * DT
        worst = min(worst, float(BOX[1, axis] - p[axis]))
    assert worst >= margin  # never inside the wall margin
    assert BOX[1, axis] - p[axis] == pytest.approx(margin + PARAMS.buffer_m, abs=0.01)
    assert np.linalg.norm(v) < 1e-3  # and it rests there, not sliding along the wall
    np.testing.assert_allclose(np.delete(p, axis), np.delete(CENTRE, axis), atol=1e-9)


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="position_m"):
        safe_acceleration([0, 0], np.zeros(3), np.zeros(3), [], [], None, PARAMS)
    with pytest.raises(ValueError, match="nominal_m_s2"):
        safe_acceleration(np.zeros(3), np.zeros(3), [0, np.nan, 0], [], [], None, PARAMS)
    with pytest.raises(ValueError, match="neighbour_positions_m"):
        safe_acceleration(np.zeros(3), np.zeros(3), np.zeros(3), [[1, 2]], [[1, 2]], None, PARAMS)
    with pytest.raises(ValueError, match="differ"):
        safe_acceleration(np.zeros(3), np.zeros(3), np.zeros(3), [[1, 2, 3]], [], None, PARAMS)
    with pytest.raises(ValueError, match="box_m"):
        safe_acceleration(np.zeros(3), np.zeros(3), np.zeros(3), [], [], [[0, 0, 0]], PARAMS)
    with pytest.raises(ValueError, match="no room"):
        tiny = [[0, 0, 0], [0.5, 4, 4]]
        safe_acceleration(np.zeros(3), np.zeros(3), np.zeros(3), [], [], tiny, PARAMS)
    with pytest.raises(ValueError, match="neighbour_age_s"):
        safe_acceleration(
            np.zeros(3), np.zeros(3), np.zeros(3), [[1, 2, 3]], [[0, 0, 0]], None, PARAMS, [-1.0]
        )
    for bad in (
        {"safety_distance_m": 0.0},
        {"max_acceleration_m_s2": float("nan")},
        {"braking_fraction": 1.5},
        {"tie_break_deg": 200.0},
        {"up": (0.0, 0.0, 2.0)},
    ):
        kw = {"safety_distance_m": 0.5, "wall_margin_m": 0.3, "max_acceleration_m_s2": 0.3}
        kw.update(bad)
        with pytest.raises(ValueError, match=next(iter(bad))):
            SafetyParams(**kw)


def test_neighbour_age_carries_positions_forward():
    # Heard 1 s ago 0.9 m away, closing at 0.3 m/s: it is 0.6 m away now, and the
    # filter brakes for that, not for the stale distance.
    q = [CENTRE + [0.9, 0.0, 0.0]]
    qv = [[-0.3, 0.0, 0.0]]
    fresh = safe_acceleration(CENTRE, np.zeros(3), np.zeros(3), q, qv, None, PARAMS)
    aged = safe_acceleration(CENTRE, np.zeros(3), np.zeros(3), q, qv, None, PARAMS, 1.0)
    assert fresh.min_distance_m == pytest.approx(0.9)
    assert aged.min_distance_m == pytest.approx(0.6)
    assert aged.acceleration_m_s2[0] < fresh.acceleration_m_s2[0] <= 0.0
    assert not aged.relaxed


# --------------------------------------------------------------------------- ten-robot swaps


def ring_of_ten(radius_m: float = 1.5) -> np.ndarray:
    ang = 2 * np.pi * np.arange(10) / 10
    return CENTRE + radius_m * np.stack([np.cos(ang), np.sin(ang), np.zeros(10)], axis=1)


def sphere_of_ten(radius_m: float = 1.5) -> np.ndarray:
    # Fibonacci sphere: ten well-spread points, none antipodal to another.
    i = np.arange(10) + 0.5
    polar = np.arccos(1 - 2 * i / 10)
    azim = np.pi * (1 + 5**0.5) * i
    return CENTRE + radius_m * np.stack(
        [np.cos(azim) * np.sin(polar), np.sin(azim) * np.sin(polar), np.cos(polar)], axis=1
    )


@pytest.mark.parametrize("layout", [ring_of_ten, sphere_of_ten], ids=["planar", "3d"])
def test_ten_robot_antipodal_swap(layout):
    starts = layout()
    goals = 2 * CENTRE - starts  # every path goes through the centre
    out = simulate(starts, goals, t_max_s=45.0)
    assert out["done_s"] is not None, f"not all at their goals: errors {out['error'].round(2)}"
    assert out["error"].max() < 0.05
    assert out["min_distance"] >= SAFETY_DISTANCE_M
    assert out["min_wall_gap"] >= PARAMS.wall_margin_m
    assert out["max_accel"] <= PARAMS.max_acceleration_m_s2 * (1 + 1e-12)
    print(
        f"\n{layout.__name__}: all within 5 cm at {out['done_s']:.2f} s, min distance "
        f"{out['min_distance']:.4f} m, relaxed calls {out['relaxed']}, tie-break calls "
        f"{out['ties']}"
    )


# --------------------------------------------------------------------------- cost


def test_cost_per_call_with_nine_neighbours(capsys):
    """Measured, not asserted: the filter against scipy's SLSQP on the same QP."""
    rng = np.random.default_rng(0)
    far = rng.uniform(-3, 3, size=(9, 3))
    far[:, 2] = 2.0
    far = far[np.linalg.norm(far - CENTRE, axis=1) > 1.5][:9]
    while len(far) < 9:
        far = np.vstack([far, CENTRE + [3.0, 0.0, 0.0] + len(far) * np.array([0, 0.2, 0])])
    ang = 2 * np.pi * np.arange(9) / 9
    crowd = CENTRE + 0.62 * np.stack([np.cos(ang), np.sin(ang), 0.3 * np.sin(2 * ang)], 1)
    crowd_v = -(crowd - CENTRE) * 0.1
    v = np.array([0.05, 0.0, 0.0])
    nom = np.array([0.2, 0.05, 0.0])
    rows = []
    for name, q, qv in (("far", far, np.zeros((9, 3))), ("crowded", crowd, crowd_v)):
        call = lambda q=q, qv=qv: safe_acceleration(CENTRE, v, nom, q, qv, BOX, PARAMS)  # noqa: E731
        res = call()
        t = min(timeit.repeat(call, number=200, repeat=5)) / 200
        rows.append((name, t, res))
    # Baseline: one QP with three binding planes and the ball, exact vs scipy SLSQP
    # (two starts, as in the exactness test).
    qp_n = np.array([[1.0, 0, 0], [0, 1.0, 0], [-0.6, -0.8, 0]])
    qp_c = np.array([0.02, 0.01, 0.0])
    t_exact = min(
        timeit.repeat(lambda: closest_feasible(nom, qp_n, qp_c, 0.32), number=200, repeat=5)
    )
    t_slsqp = min(timeit.repeat(lambda: slsqp_projection(nom, qp_n, qp_c, 0.32), number=5))
    with capsys.disabled():
        for name, t, r in rows:
            print(
                f"\nsafe_acceleration, 9 neighbours + 6 walls, {name}: {t * 1e6:.0f} us/call "
                f"({r.n_constraints} constraints could bind, {len(r.active_neighbours)} bind, "
                f"relaxed={r.relaxed}, tie_break={r.tie_break})"
            )
        print(
            f"QP with 3 planes + ball: closest_feasible {t_exact / 200 * 1e6:.1f} us, "
            f"scipy SLSQP {t_slsqp / 5 * 1e6:.0f} us, ratio {t_slsqp / 5 / (t_exact / 200):.0f}x"
        )
    u, ok = closest_feasible(nom, qp_n, qp_c, 0.32)
    assert ok and projection_kkt_residual(u, nom, qp_n, qp_c, 0.32) <= KKT_RESIDUAL


# --------------------------------------------------------------------------- obstacles (crew)


def _closing_bound(gap: float, closing: float, decel: float, share: float, gain: float) -> float:
    """The bound ``c`` of ``n_away . u >= -c`` for a head-on row, by hand from the
    module docstring: ``h = -closing + sqrt(2 A g)``, ``least = -gain h + A closing /
    sqrt(2 A g)``, ``c = share (0 - least)`` (no tangential drift head-on)."""
    root = math.sqrt(2.0 * decel * gap)
    h = -closing + root
    least = -gain * h + decel * closing / root
    return share * -least


def _crew_only(velocity, crew_position, crew_velocity, params: SafetyParams):
    """The filter at CENTRE with a zero nominal, one crew member and nothing else."""
    return safe_acceleration(
        CENTRE,
        velocity,
        np.zeros(3),
        [],
        [],
        None,
        params,
        obstacle_positions_m=[crew_position],
        obstacle_velocities_m_s=[crew_velocity],
        obstacle_distances_m=[SAFETY_DISTANCE_M],
    )


def test_crew_row_takes_the_whole_constraint_a_robot_row_half():
    # A robot at rest, something 0.9 m ahead on +x closing at 0.3 m/s; nominal zero.
    params = params_from_vehicle(VEHICLE, SAFETY_DISTANCE_M, 0.09, tie_break_deg=0.0)
    a_b, gain = params.braking_m_s2, params.gain_1_s
    other, closing = CENTRE + [0.9, 0.0, 0.0], 0.3
    gap = 0.9 - (SAFETY_DISTANCE_M + params.buffer_m)
    crew = _crew_only(np.zeros(3), other, [-closing, 0.0, 0.0], params)
    robot = safe_acceleration(
        CENTRE, np.zeros(3), np.zeros(3), [other], [[-closing, 0.0, 0.0]], None, params
    )
    # The crew member: A = a_b, share 1 (as a wall); the robot: A = 2 a_b, share 1/2.
    c_crew = _closing_bound(gap, closing, a_b, 1.0, gain)
    c_robot = _closing_bound(gap, closing, 2.0 * a_b, 0.5, gain)
    # Both bind; the crew row asks for more (-0.196 against -0.014 m/s^2), within the bound.
    assert -params.max_acceleration_m_s2 < c_crew < c_robot < 0.0
    np.testing.assert_allclose(crew.acceleration_m_s2, [c_crew, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(robot.acceleration_m_s2, [c_robot, 0.0, 0.0], atol=1e-12)
    assert crew.active_obstacles == (0,) and crew.active_neighbours == () and crew.active
    assert robot.active_neighbours == (0,) and robot.active_obstacles == ()
    assert crew.min_obstacle_gap_m == pytest.approx(0.9 - SAFETY_DISTANCE_M)
    assert crew.min_distance_m == math.inf  # no neighbour
    # Moving with the crew member (the same velocity), nothing closes: no push.
    along = _crew_only([-closing, 0.0, 0.0], other, [-closing, 0.0, 0.0], params)
    assert not along.active and np.array_equal(along.acceleration_m_s2, np.zeros(3))


def _crew_walks_through(speed, params, as_robot=False, d=SAFETY_DISTANCE_M):
    """A robot holding CENTRE by its PD loop, a crew member walking at ``speed`` from
    2.5 m on +x straight through CENTRE (it does not brake), until it is 2.5 m past.
    Returns the closest centre distance, the robot's end offset from CENTRE, and
    whether the filter ever pushed it away along -x and ever relaxed."""
    crew_v = np.array([-speed, 0.0, 0.0])
    p, v, crew_p = CENTRE.copy(), np.zeros(3), CENTRE + [2.5, 0.0, 0.0]
    closest, pushed, relaxed = math.inf, False, False
    for _ in range(int(round(5.0 / speed / DT))):
        nominal = KX * (CENTRE - p) - KV * v
        if as_robot:  # as if it were a robot that brakes too
            res = safe_acceleration(p, v, nominal, [crew_p], [crew_v], None, params)
        else:
            res = safe_acceleration(
                p,
                v,
                nominal,
                [],
                [],
                None,
                params,
                obstacle_positions_m=[crew_p],
                obstacle_velocities_m_s=[crew_v],
                obstacle_distances_m=[d],
            )
            pushed |= bool(res.active_obstacles) and res.acceleration_m_s2[0] < 0.0
        relaxed |= res.relaxed
        assert np.linalg.norm(res.acceleration_m_s2) <= params.max_acceleration_m_s2 + 1e-12
        u = res.acceleration_m_s2
        p, v = p + v * DT + 0.5 * u * DT * DT, v + u * DT
        crew_p = crew_p + crew_v * DT
        closest = min(closest, float(np.linalg.norm(p - crew_p)))
    return closest, p - CENTRE, pushed, relaxed


@pytest.mark.parametrize("speed", [0.1, 0.3, 0.45])
def test_a_robot_holding_position_keeps_clear_of_crew_walking_through_it(speed):
    # Pure filter (no tie-breaker): the robot is pushed straight back ahead of the
    # crew member, the hardest case. The gap never closes: the 1 cm buffer absorbs
    # the 10 ms hold, and it runs at the crew's pace about d + buffer ahead.
    plain = params_from_vehicle(VEHICLE, SAFETY_DISTANCE_M, 0.09, tie_break_deg=0.0)
    closest, end, pushed, relaxed = _crew_walks_through(speed, plain)
    assert pushed and not relaxed
    assert SAFETY_DISTANCE_M <= closest <= SAFETY_DISTANCE_M + plain.buffer_m + 1e-3
    assert end[0] < -3.0  # pushed along to 0.5 m past the crew's end point
    if speed >= 0.45:
        # The same body as a robot row (A = 2 a_b, half the work): caught, 2.5 cm in.
        as_robot, *_ = _crew_walks_through(speed, plain, as_robot=True)
        assert as_robot < SAFETY_DISTANCE_M - 0.02
    # With the tie-breaker the robot steps aside and lets them pass, then goes back.
    d = 0.25 + 0.25 + 0.1  # robot + crew radius + clearance
    closest, end, _, relaxed = _crew_walks_through(speed, PARAMS, d=d)
    assert d <= closest and not relaxed
    assert np.linalg.norm(end) < 0.05


def test_obstacles_leave_the_rest_bit_identical():
    # Empty obstacle arrays (or None) change nothing, neighbours and walls alike.
    rng = np.random.default_rng(3)
    for _ in range(30):
        q = CENTRE + rng.uniform(-1.0, 1.0, (3, 3))
        qv = rng.uniform(-0.3, 0.3, (3, 3))
        v = rng.uniform(-0.3, 0.3, 3)
        nom = rng.uniform(-0.4, 0.4, 3)
        base = safe_acceleration(CENTRE, v, nom, q, qv, BOX, PARAMS)
        empty = safe_acceleration(
            CENTRE,
            v,
            nom,
            q,
            qv,
            BOX,
            PARAMS,
            obstacle_positions_m=np.zeros((0, 3)),
            obstacle_velocities_m_s=np.zeros((0, 3)),
            obstacle_distances_m=np.zeros(0),
        )
        assert np.array_equal(base.acceleration_m_s2, empty.acceleration_m_s2)
        for name in ("active_neighbours", "active_walls", "relaxation_m_s2", "tie_break"):
            assert getattr(base, name) == getattr(empty, name)
        assert empty.active_obstacles == () and empty.min_obstacle_gap_m == math.inf


def test_bad_obstacle_input_is_named():
    z = np.zeros(3)

    def call(**kw):
        return safe_acceleration(CENTRE, z, z, [], [], None, PARAMS, **kw)

    good = {
        "obstacle_positions_m": [[1.0, 0.0, 2.0]],
        "obstacle_velocities_m_s": [[0.0, 0.0, 0.0]],
        "obstacle_distances_m": [0.6],
    }
    call(**good)
    with pytest.raises(ValueError, match="obstacle_positions_m"):
        call(**{**good, "obstacle_positions_m": [[1.0, 0.0]]})
    with pytest.raises(ValueError, match="obstacle_velocities_m_s"):
        call(**{**good, "obstacle_velocities_m_s": [[0.0, np.inf, 0.0]]})
    with pytest.raises(ValueError, match="differ"):
        call(**{**good, "obstacle_velocities_m_s": [[0.0, 0.0, 0.0]] * 2})
    for bad in ([0.6, 0.6], [0.0], [-0.1], [np.nan], 0.6):
        with pytest.raises(ValueError, match="obstacle_distances_m"):
            call(**{**good, "obstacle_distances_m": bad})
    with pytest.raises(ValueError, match="all three or none"):
        call(obstacle_positions_m=[[1.0, 0.0, 2.0]])
