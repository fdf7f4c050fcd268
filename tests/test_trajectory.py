"""Reference trajectories: bounds, analytic minimum times, continuity on re-plan,
attitude profiles checked against finite differences of R_d(t)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cobot.attainable import analyse
from cobot.so3 import axis_angle_to_rot, quat_to_rot, rot_to_quat, vee
from cobot.state import Reference, RigidBodyState
from cobot.vehicle import combine, space_cobot
from robot_agent.trajectory import (
    TrajectoryLimits,
    limits_from_vehicle,
    log_rotation,
    plan,
    plan_hold,
    plan_rotation,
    plan_vector,
    reference_from_state,
    replan,
)

A_MAX = 0.2
V_MAX = 0.3
REL = 1e-9  # bounds hold to rounding


def bang_coast_bang_time(dist: float, acc: float, vmax: float) -> float:
    """Rest-to-rest minimum time over ``dist`` under |a| <= acc, |v| <= vmax."""
    if dist >= vmax * vmax / acc:
        return dist / vmax + vmax / acc
    return 2.0 * math.sqrt(dist / acc)


def sample(profile, n: int = 1500) -> tuple[np.ndarray, ...]:
    ts = np.linspace(0.0, profile.duration_s * 1.05, n)
    x, v, a = zip(*(profile.at(t) for t in ts), strict=True)
    return ts, np.array(x), np.array(v), np.array(a)


def rand_unit(rng: np.random.Generator) -> np.ndarray:
    d = rng.normal(size=3)
    return d / np.linalg.norm(d)


# --------------------------------------------------------------------------- limits


def test_limits_from_vehicle_use_attainable_force_and_torque():
    veh = space_cobot()
    att = analyse(veh.effectiveness())
    lim = limits_from_vehicle(veh, margin=0.5, max_speed_m_s=0.4)
    j_max = np.linalg.eigvalsh(veh.mass.inertia).max()
    assert lim.max_acceleration_m_s2 == pytest.approx(0.5 * att.F_max / 6.05, rel=1e-12)
    assert lim.max_angular_acceleration_rad_s2 == pytest.approx(0.5 * att.M_max / j_max, rel=1e-12)
    assert lim.max_speed_m_s == 0.4 and math.isinf(lim.max_angular_speed_rad_s)
    # A stack of two: twice the rotors and twice the mass, so the same order of a_max.
    stack = combine([(veh, (0, 0, 0), (1, 0, 0, 0)), (veh, (0, 0, 0.28), (1, 0, 0, 0))])
    ls = limits_from_vehicle(stack)
    att2 = analyse(stack.effectiveness())
    assert ls.max_acceleration_m_s2 == pytest.approx(0.5 * att2.F_max / stack.mass.mass_kg)


@pytest.mark.parametrize("margin", [0.0, -0.1, 1.5, float("nan")])
def test_limits_from_vehicle_rejects_bad_margin(margin):
    with pytest.raises(ValueError, match="margin"):
        limits_from_vehicle(space_cobot(), margin=margin)


def test_limits_reject_bad_values_and_goal_speed_cap_wins_when_lower():
    with pytest.raises(ValueError, match="max_acceleration_m_s2"):
        TrajectoryLimits(max_acceleration_m_s2=0.0, max_angular_acceleration_rad_s2=1.0)
    with pytest.raises(ValueError, match="max_speed_m_s"):
        TrajectoryLimits(
            max_acceleration_m_s2=1.0, max_speed_m_s=-1, max_angular_acceleration_rad_s2=1.0
        )
    lim = TrajectoryLimits(
        max_acceleration_m_s2=1.0, max_speed_m_s=0.5, max_angular_acceleration_rad_s2=1.0
    )
    assert lim.with_max_speed(0.2).max_speed_m_s == 0.2
    assert lim.with_max_speed(2.0).max_speed_m_s == 0.5
    assert lim.with_max_speed(None) is lim


# --------------------------------------------------------------------------- translation


@pytest.mark.parametrize(
    "dist,acc,vmax",
    [(3.742, 0.2, 0.3), (0.2, 0.2, 0.3), (0.45, 0.2, 0.3), (5.0, 0.43, math.inf), (1e-3, 1, 1)],
)
def test_rest_to_rest_is_the_analytic_bang_coast_bang_on_a_straight_line(dist, acc, vmax):
    rng = np.random.default_rng(int(dist * 1000))
    start = rng.uniform(-2, 2, size=3)
    e = rand_unit(rng)
    goal = start + dist * e
    prof = plan_vector(start, np.zeros(3), goal, acc, vmax)
    assert prof.duration_s == pytest.approx(bang_coast_bang_time(dist, acc, vmax), rel=1e-12)
    _, x, v, a = sample(prof)
    # Straight: every point on the segment, velocity and acceleration along it.
    off = (x - start) - np.outer((x - start) @ e, e)
    assert np.abs(off).max() < 1e-12
    assert np.abs(np.cross(v, e)).max() < 1e-12 and np.abs(np.cross(a, e)).max() < 1e-12
    assert np.linalg.norm(a, axis=1).max() <= acc * (1 + REL)
    assert np.linalg.norm(v, axis=1).max() <= min(vmax, math.sqrt(acc * dist)) * (1 + REL)
    np.testing.assert_allclose(prof.at(prof.duration_s)[0], goal, atol=1e-12)
    assert np.all(prof.at(prof.duration_s)[1] == 0)


@pytest.mark.parametrize("v_along", [-0.25, -0.1, 0.0, 0.1, 0.29])
def test_start_moving_along_the_line_gives_the_1d_minimum_time(v_along):
    # 1-D time-optimal from (0, v0) to (D, 0), no speed limit: peak vp = sqrt(aD + v0^2/2),
    # T = (2 vp - v0) / a (valid while D >= v0 |v0| / 2a, true here).
    dist, acc = 1.5, 0.2
    e = np.array([0.6, 0.0, 0.8])
    prof = plan_vector(np.zeros(3), v_along * e, dist * e, acc)
    vp = math.sqrt(acc * dist + 0.5 * v_along**2)
    assert prof.duration_s == pytest.approx((2 * vp - v_along) / acc, rel=1e-12)


def kinematically_consistent(prof, acc: float) -> None:
    """x, v, a agree with each other (central differences) and never jump."""
    ts, x, v, a = sample(prof, 3000)
    dt = ts[1] - ts[0]
    # Position and velocity are continuous: steps bounded by speed and acceleration.
    assert np.linalg.norm(np.diff(v, axis=0), axis=1).max() <= acc * dt * (1 + 1e-9)
    vmid = 0.5 * (v[1:] + v[:-1])
    np.testing.assert_allclose(np.diff(x, axis=0) / dt, vmid, atol=acc * dt)


@pytest.mark.parametrize("seed", range(8))
def test_random_moving_starts_respect_bounds_and_arrive_at_rest(seed):
    rng = np.random.default_rng(seed)
    start = rng.uniform(-2, 2, size=3)
    goal = rng.uniform(-2, 2, size=3)
    v0 = rand_unit(rng) * rng.uniform(0.0, V_MAX)  # within the speed limit
    prof = plan_vector(start, v0, goal, A_MAX, V_MAX)
    _, x, v, a = sample(prof)
    assert np.linalg.norm(a, axis=1).max() <= A_MAX * (1 + REL)
    assert np.linalg.norm(v, axis=1).max() <= V_MAX * (1 + REL)
    np.testing.assert_allclose(prof.at(0.0)[0], start, atol=1e-15)
    np.testing.assert_allclose(prof.at(0.0)[1], v0, atol=1e-15)
    np.testing.assert_allclose(x[-1], goal, atol=1e-12)
    assert np.all(v[-1] == 0) and np.all(a[-1] == 0)
    kinematically_consistent(prof, A_MAX)
    # Near minimum time: never faster than the along-line 1-D optimum from this speed,
    # and never slower than braking, coming back and doing the whole move from rest.
    dist = float(np.linalg.norm(goal - start))
    lower = min(bang_coast_bang_time(dist, A_MAX, V_MAX), dist / V_MAX)
    upper = np.linalg.norm(v0) / A_MAX + bang_coast_bang_time(
        dist + np.linalg.norm(v0) ** 2 / (2 * A_MAX), A_MAX, V_MAX
    )
    assert lower * (1 - 1e-9) <= prof.duration_s <= upper


def test_over_speed_start_only_slows_down_to_the_limit():
    v0 = np.array([0.0, 0.8, 0.0])  # far above V_MAX, sideways to the goal
    prof = plan_vector(np.zeros(3), v0, np.array([2.0, 0.0, 0.0]), A_MAX, V_MAX)
    ts, _, v, a = sample(prof)
    speed = np.linalg.norm(v, axis=1)
    assert np.linalg.norm(a, axis=1).max() <= A_MAX * (1 + REL)
    assert speed.max() <= np.linalg.norm(v0) * (1 + REL)
    # Once within the limit it stays within it.
    first = int(np.argmax(speed <= V_MAX * (1 + REL)))
    assert speed[first:].max() <= V_MAX * (1 + REL)


def test_replan_mid_flight_is_continuous_and_reaches_the_new_goal():
    lim = TrajectoryLimits(
        max_acceleration_m_s2=A_MAX,
        max_speed_m_s=V_MAX,
        max_angular_acceleration_rad_s2=1.0,
        max_angular_speed_rad_s=0.5,
    )
    q_a = rot_to_quat(axis_angle_to_rot([0, 0, 1], 2.0))
    first = plan(Reference(np.array([0.0, 0.0, 1.0])), [3.0, 0.0, 1.0], q_a, lim, 10.0)
    t_switch = 14.0  # moving fast, turning
    before = first.at(t_switch)
    assert np.linalg.norm(before.velocity_m_s) > 0.2 and np.linalg.norm(before.omega_rad_s) > 0.2
    q_b = rot_to_quat(axis_angle_to_rot([1, 0, 0], -1.0))
    second = replan(first, t_switch, [0.5, 2.0, 2.0], q_b)
    after = second.at(t_switch)
    np.testing.assert_allclose(after.position_m, before.position_m, atol=1e-12)
    np.testing.assert_allclose(after.velocity_m_s, before.velocity_m_s, atol=1e-12)
    np.testing.assert_allclose(after.rotation, before.rotation, atol=1e-12)
    np.testing.assert_allclose(after.omega_rad_s, before.omega_rad_s, atol=1e-12)
    kinematically_consistent(second.translation, A_MAX)
    ts = np.linspace(t_switch, second.end_time_s + 1.0, 800)
    refs = [second.at(t) for t in ts]
    assert max(np.linalg.norm(r.acceleration_m_s2) for r in refs) <= A_MAX * (1 + REL)
    assert max(np.linalg.norm(r.velocity_m_s) for r in refs) <= V_MAX * (1 + REL)
    assert max(np.linalg.norm(r.omega_rad_s) for r in refs) <= 0.5 * (1 + REL)
    end = refs[-1]
    np.testing.assert_allclose(end.position_m, [0.5, 2.0, 2.0], atol=1e-12)
    np.testing.assert_allclose(end.rotation, quat_to_rot(q_b), atol=1e-12)
    assert second.done(ts[-1]) and not second.done(t_switch + 1.0)


def test_hold_brakes_straight_to_rest_in_minimum_time():
    lim = TrajectoryLimits(max_acceleration_m_s2=A_MAX, max_angular_acceleration_rad_s2=1.0)
    v = np.array([0.1, -0.2, 0.05])
    w = np.array([0.0, 0.0, 0.4])
    start = Reference(np.array([1.0, 1.0, 1.0]), v, rotation=np.eye(3), omega_rad_s=w)
    hold = plan_hold(start, lim, 5.0)
    assert hold.translation.duration_s == pytest.approx(np.linalg.norm(v) / A_MAX, rel=1e-12)
    assert hold.attitude.duration_s == pytest.approx(0.4 / 1.0, rel=1e-12)
    stop = start.position_m + v * np.linalg.norm(v) / (2 * A_MAX)
    np.testing.assert_allclose(hold.at(100.0).position_m, stop, atol=1e-12)
    np.testing.assert_allclose(
        hold.at(100.0).rotation, axis_angle_to_rot([0, 0, 1], 0.4**2 / 2), atol=1e-12
    )
    mid = hold.at(5.0 + 0.5 * hold.translation.duration_s)
    np.testing.assert_allclose(mid.acceleration_m_s2, -A_MAX * v / np.linalg.norm(v), atol=1e-12)
    # A reference at rest holds where it is.
    still = plan_hold(Reference(np.array([1.0, 2.0, 3.0])), lim)
    assert still.duration_s == 0.0
    np.testing.assert_allclose(still.at(1.0).position_m, [1.0, 2.0, 3.0])


def test_reference_from_state_and_bad_goals_are_named():
    st = RigidBodyState.at_rest((1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0))
    ref = reference_from_state(st)
    np.testing.assert_allclose(ref.rotation, st.rotation)
    lim = TrajectoryLimits(max_acceleration_m_s2=A_MAX, max_angular_acceleration_rad_s2=1.0)
    with pytest.raises(ValueError, match="goal_position_m"):
        plan(ref, [0.0, float("nan"), 0.0], None, lim)
    with pytest.raises(ValueError, match="goal_position_m"):
        plan(ref, [0.0, 1.0], None, lim)
    with pytest.raises(ValueError, match="goal_quat_wxyz"):
        plan(ref, [0.0, 1.0, 0.0], [0, 0, 0, 0], lim)
    with pytest.raises(ValueError, match="start"):
        plan(st, [0.0, 1.0, 0.0], None, lim)  # a state, not a Reference
    with pytest.raises(ValueError, match="time"):
        plan(ref, [0.0, 1.0, 0.0], None, lim).at(float("nan"))


# --------------------------------------------------------------------------- attitude


def check_rates_against_finite_differences(prof) -> None:
    """omega_d = vee(R^T R_dot) and omega_dot_d = d/dt omega_d, by central differences."""
    h = 1e-5
    for t in np.linspace(0.02, prof.duration_s - 0.02, 120):
        r_m, w_m, _ = prof.at(t - h)
        r, w, wd = prof.at(t)
        r_p, w_p, _ = prof.at(t + h)
        np.testing.assert_allclose(vee(r.T @ (r_p - r_m) / (2 * h)), w, atol=1e-8)
        np.testing.assert_allclose((w_p - w_m) / (2 * h), wd, atol=1e-6)
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)


@pytest.mark.parametrize("angle", [0.3, 1.0, 2.5, math.pi - 1e-4])
def test_rest_to_rest_rotation_turns_about_the_fixed_axis_in_minimum_time(angle):
    rng = np.random.default_rng(int(angle * 100))
    r0 = axis_angle_to_rot(rand_unit(rng), 1.2)
    axis = rand_unit(rng)
    rg = r0 @ axis_angle_to_rot(axis, angle)
    alpha, wmax = 1.35, 0.6
    prof = plan_rotation(r0, np.zeros(3), rg, alpha, wmax)
    assert prof.duration_s == pytest.approx(bang_coast_bang_time(angle, alpha, wmax), rel=1e-9)
    for t in np.linspace(0.0, prof.duration_s, 200)[1:]:
        r, w, wd = prof.at(t)
        phi = log_rotation(r0.T @ r)
        np.testing.assert_allclose(np.cross(phi, axis), 0.0, atol=1e-9)  # fixed axis
        np.testing.assert_allclose(np.cross(w, axis), 0.0, atol=1e-12)
        assert np.linalg.norm(wd) <= alpha * (1 + REL) and np.linalg.norm(w) <= wmax * (1 + REL)
    check_rates_against_finite_differences(prof)
    np.testing.assert_allclose(prof.at(prof.duration_s)[0], rg, atol=1e-12)


@pytest.mark.parametrize("seed", range(4))
def test_rotation_replan_from_a_spin_is_continuous_and_consistent(seed):
    rng = np.random.default_rng(100 + seed)
    r0 = axis_angle_to_rot(rand_unit(rng), rng.uniform(0, 3))
    rg = axis_angle_to_rot(rand_unit(rng), rng.uniform(0, 3))
    w0 = rand_unit(rng) * 0.4
    prof = plan_rotation(r0, w0, rg, 1.35, 0.6)
    r, w, _ = prof.at(0.0)
    np.testing.assert_allclose(r, r0, atol=1e-15)
    np.testing.assert_allclose(w, w0, atol=1e-15)
    check_rates_against_finite_differences(prof)
    ts = np.linspace(0, prof.duration_s, 400)
    # ||J_r|| <= 1 keeps the speed bound exact.
    assert max(np.linalg.norm(prof.at(t)[1]) for t in ts) <= 0.6 * (1 + REL)
    # The angular acceleration exceeds the bound only by the J_r_dot term, O(|omega|^2).
    assert max(np.linalg.norm(prof.at(t)[2]) for t in ts) <= 1.35 + 0.6**2
    np.testing.assert_allclose(prof.at(prof.duration_s)[0], rg, atol=1e-12)


def test_log_rotation_inverts_rodrigues_up_to_pi():
    rng = np.random.default_rng(7)
    for angle in [0.0, 1e-9, 1e-4, 0.5, 2.9, 3.05, math.pi - 1e-7]:
        axis = rand_unit(rng)
        phi = log_rotation(axis_angle_to_rot(axis, angle))
        np.testing.assert_allclose(phi, angle * axis, atol=2e-8)
