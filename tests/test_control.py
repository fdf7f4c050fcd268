"""Controllers: analytic checks, linearised rates, nonlinear eigen-axis convergence,
180-degree guard, and the robust variant against constant disturbances and an unknown load."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from cobot.metrics import overshoot, settling_time
from cobot.so3 import axis_angle_to_rot, euler_xyz_to_rot, hat, quat_to_rot, rot_to_quat
from cobot.state import Reference, RigidBodyState
from cobot.vehicle import MassProperties, combine_mass, space_cobot
from robot_agent.allocation import Allocator
from robot_agent.control import (
    SINGULARITY_GUARD,
    AttitudeGains,
    ControllerParams,
    IntegralState,
    PositionGains,
    RobustParams,
    angular_velocity_error,
    attitude_control,
    attitude_error,
    controller,
    integral_update,
    nominal_equivalent_wrench,
    position_control,
    robust_control,
    robust_step,
)

COBOT = space_cobot()
J = COBOT.mass.inertia  # Jxx = Jyy = 0.106, Jzz = 0.133 kg m^2
M = COBOT.mass.mass_kg
#: A full (non-diagonal) inertia, as for a stack or a payload off-axis.
J_FULL = np.array([[0.30, 0.04, -0.02], [0.04, 0.25, 0.03], [-0.02, 0.03, 0.20]])
RNG = np.random.default_rng(7)


def random_rotation(rng: np.random.Generator, max_angle: float = np.pi) -> np.ndarray:
    return axis_angle_to_rot(rng.normal(size=3), rng.uniform(0, max_angle))


def state_of(x, v, r, w) -> RigidBodyState:
    return RigidBodyState(np.asarray(x, float), np.asarray(v, float), rot_to_quat(r), w)


# ---------------------------------------------------------------------------
# Gains
# ---------------------------------------------------------------------------


@pytest.mark.parametrize(("wn", "zeta"), [(0.5, 1.0), (1.0, 0.7), (2.5, 0.3)])
def test_position_gains_from_natural_frequency(wn: float, zeta: float) -> None:
    g = PositionGains.from_natural_frequency(wn, zeta, M)
    assert g.kx_1_s2 == pytest.approx(wn**2) and g.kv_1_s == pytest.approx(2 * zeta * wn)
    poles = np.roots([1, g.kv_1_s, g.kx_1_s2])
    np.testing.assert_allclose(np.abs(poles), wn)  # |s| = omega_n
    np.testing.assert_allclose(-poles.real / np.abs(poles), zeta)  # cos(angle) = zeta


@pytest.mark.parametrize(("wn", "zeta"), [(2.0, 1.0), (4.0, 0.6)])
def test_attitude_gains_proportional_to_inertia(wn: float, zeta: float) -> None:
    g = AttitudeGains.from_natural_frequency(wn, zeta, J)
    np.testing.assert_allclose(g.k_R_nm, 2 * wn**2 * J)
    np.testing.assert_allclose(g.k_omega_nm_s, 2 * zeta * wn * J)
    s = AttitudeGains.from_natural_frequency(wn, zeta, J, scalar=True)
    np.testing.assert_allclose(s.k_R_nm, 2 * wn**2 * np.trace(J) / 3 * np.eye(3))


def test_params_from_mass_properties() -> None:
    p = ControllerParams.from_mass_properties(COBOT.mass, 1.0, 1.0, 3.0, 0.8)
    assert p.position.mass_kg == M
    np.testing.assert_allclose(p.attitude.inertia_kg_m2, J)


# ---------------------------------------------------------------------------
# Errors and the 180-degree guard
# ---------------------------------------------------------------------------


def test_attitude_error_hand_computed() -> None:
    # R_d = I, R = Rz(90 deg): R_d^T R - R^T R_d = [[0,-2,0],[2,0,0],[0,0,0]],
    # vee = (0, 0, 2), tr = 1, so e_R = 2 / (2 sqrt 2) e_z.
    rz = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    np.testing.assert_allclose(attitude_error(rz, np.eye(3)), [0, 0, 1 / np.sqrt(2)], atol=1e-15)
    # R_d = Rx(30), R = Rx(30) Ry(60): R_d^T R = Ry(60), e_R = sin(30 deg) e_y
    rd = euler_xyz_to_rot([30, 0, 0])
    r = rd @ euler_xyz_to_rot([0, 60, 0])
    np.testing.assert_allclose(attitude_error(r, rd), [0, 0.5, 0], atol=1e-15)


def test_attitude_error_is_sin_half_angle_times_axis() -> None:
    for _ in range(50):
        n = RNG.normal(size=3)
        n /= np.linalg.norm(n)
        theta = RNG.uniform(0, np.pi)
        rd = random_rotation(RNG)
        e = attitude_error(rd @ axis_angle_to_rot(n, theta), rd)
        np.testing.assert_allclose(e, np.sin(theta / 2) * n, atol=1e-12)


@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (0.3, -0.5, 0.8)])
def test_singularity_guard(axis: tuple[float, ...]) -> None:
    n = np.asarray(axis, float) / np.linalg.norm(axis)
    e_pi = attitude_error(axis_angle_to_rot(n, np.pi), np.eye(3))
    assert np.all(np.isfinite(e_pi)) and np.linalg.norm(e_pi) == pytest.approx(1.0)
    assert abs(e_pi @ n) == pytest.approx(1.0)  # along the axis, one sign or the other
    # continuous up to 180 deg on both sides of the switch
    for gap in (1e-1, 3e-2, 1e-3, 1e-6, 1e-9):
        e = attitude_error(axis_angle_to_rot(n, np.pi - gap), np.eye(3))
        np.testing.assert_allclose(e, np.sin((np.pi - gap) / 2) * n, atol=1e-12)
    # the guard switches just where documented
    c = 1 + np.trace(axis_angle_to_rot(n, np.pi - 0.06))
    assert c > SINGULARITY_GUARD


def test_leaves_the_180_degree_attitude() -> None:
    """From exactly upside down, at rest, the torque is full size and the vehicle converges."""
    params = ControllerParams.from_mass_properties(COBOT.mass, 1.0, 1.0, 2.0, 1.0)
    r0 = axis_angle_to_rot([1.0, 0.0, 0.0], np.pi)
    ref = Reference(np.zeros(3))
    tq = attitude_control(state_of(np.zeros(3), np.zeros(3), r0, np.zeros(3)), ref, params.attitude)
    assert np.linalg.norm(tq) == pytest.approx(np.linalg.norm(params.attitude.k_R_nm[:, 0]))
    sol = simulate_attitude(params.attitude, r0, np.eye(3), 8.0, "lee2012")
    r_end = sol.y[:9, -1].reshape(3, 3)
    assert np.degrees(np.arccos((np.trace(r_end) - 1) / 2)) < 0.5


def test_angular_velocity_error_transport() -> None:
    rd = random_rotation(RNG)
    r = random_rotation(RNG)
    wd = np.array([0.1, -0.2, 0.3])
    np.testing.assert_allclose(angular_velocity_error(r, rd, r.T @ rd @ wd, wd), 0, atol=1e-15)


# ---------------------------------------------------------------------------
# Zero error: feed-forward only
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("form", ["paper", "lee2012"])
def test_zero_error_gives_feedforward_only(form: str) -> None:
    params = ControllerParams.from_mass_properties(COBOT.mass, 1.0, 1.0, 3.0, 1.0)
    rd = random_rotation(RNG)
    wd, wdot = np.array([0.2, -0.1, 0.4]), np.array([0.05, 0.0, -0.02])
    ad = np.array([0.1, 0.2, -0.3])
    ref = Reference(np.array([1.0, 2, 3]), np.array([0.1, 0, 0]), ad, rd, wd, wdot)
    s = state_of(ref.position_m, ref.velocity_m_s, rd, wd)
    w = controller(s, ref, params, form)
    np.testing.assert_allclose(w[:3], M * rd.T @ ad, atol=1e-12)
    np.testing.assert_allclose(w[3:], np.cross(wd, J @ wd) + J @ wdot, atol=1e-12)


def test_position_control_feedback_linearisation() -> None:
    """R F / m equals the commanded acceleration whatever the attitude."""
    g = PositionGains.from_natural_frequency(1.2, 0.8, M)
    r = random_rotation(RNG)
    s = state_of([1.0, -2, 0.5], [0.3, 0.1, -0.2], r, np.zeros(3))
    ref = Reference(np.array([0.0, 0, 1]), np.array([0.1, 0, 0]), np.array([0.0, 0.05, 0]))
    p = ref.acceleration_m_s2 - g.kx_1_s2 * (s.position_m - ref.position_m)
    p -= g.kv_1_s * (s.velocity_m_s - ref.velocity_m_s)
    np.testing.assert_allclose(r @ position_control(s, ref, g) / M, p, atol=1e-12)


# ---------------------------------------------------------------------------
# Linearised closed-loop rates: equal on every axis
# ---------------------------------------------------------------------------


def attitude_jacobian(gains: AttitudeGains, rd: np.ndarray, form: str = "paper") -> np.ndarray:
    """Linearised closed loop in (theta, omega), R = R_d exp(hat(theta)), by central differences."""
    jinv = np.linalg.inv(gains.inertia_kg_m2)
    ref = Reference(np.zeros(3), rotation=rd)

    def wdot(theta: np.ndarray, omega: np.ndarray) -> np.ndarray:
        r = rd @ expm(hat(theta))
        tq = attitude_control(state_of(np.zeros(3), np.zeros(3), r, omega), ref, gains, form)
        return jinv @ (tq - np.cross(omega, gains.inertia_kg_m2 @ omega))

    h = 1e-6
    a = np.zeros((6, 6))
    a[:3, 3:] = np.eye(3)  # d theta / dt = omega at theta = 0
    for i in range(3):
        d = np.eye(3)[i] * h
        a[3:, i] = (wdot(d, np.zeros(3)) - wdot(-d, np.zeros(3))) / (2 * h)
        a[3:, 3 + i] = (wdot(np.zeros(3), d) - wdot(np.zeros(3), -d)) / (2 * h)
    return a


@pytest.mark.parametrize("inertia", [J, J_FULL], ids=["cobot", "full"])
@pytest.mark.parametrize(("wn", "zeta"), [(3.0, 1.0), (2.0, 0.5)])
def test_linearised_attitude_rates_equal_per_axis(inertia, wn: float, zeta: float) -> None:
    gains = AttitudeGains.from_natural_frequency(wn, zeta, inertia)
    ev = np.linalg.eigvals(attitude_jacobian(gains, random_rotation(RNG)))
    expected = np.roots([1, 2 * zeta * wn, wn**2])
    if zeta < 1:  # each closed-loop pole three times: one per axis
        for p in expected:
            assert np.sum(np.abs(ev - p) < 1e-4) == 3
    np.testing.assert_allclose(np.abs(ev), wn, rtol=1e-4)
    np.testing.assert_allclose(np.sort(-ev.real), np.full(6, zeta * wn), rtol=2e-3)


def test_scalar_gains_give_unequal_rates() -> None:
    """The paper's scalar gains: rates differ by sqrt(mean J / J_ii), hence our J-scaled default."""
    gains = AttitudeGains.from_natural_frequency(3.0, 0.5, J, scalar=True)
    ev = np.linalg.eigvals(attitude_jacobian(gains, np.eye(3)))
    wn = np.sort(np.unique(np.round(np.abs(ev), 6)))
    want = 3.0 * np.sqrt(np.trace(J) / 3 / np.array([J[2, 2], J[0, 0]]))
    np.testing.assert_allclose(wn, want, rtol=1e-6)
    assert want[1] / want[0] == pytest.approx(np.sqrt(J[2, 2] / J[0, 0]))  # 12 % apart


def test_linearised_position_rates_equal_per_axis() -> None:
    g = PositionGains.from_natural_frequency(1.5, 0.7, M)
    r = random_rotation(RNG)
    ref = Reference(np.zeros(3))
    # closed loop x'' = R F / m in (x, v): columns by differentiation (linear, exact)
    a = np.zeros((6, 6))
    a[:3, 3:] = np.eye(3)
    for i in range(6):
        x = np.zeros(6)
        x[i] = 1.0
        a[3:, i] = r @ position_control(state_of(x[:3], x[3:], r, np.zeros(3)), ref, g) / M
    ev = np.linalg.eigvals(a)
    np.testing.assert_allclose(np.abs(ev), 1.5, rtol=1e-9)
    np.testing.assert_allclose(-ev.real, 0.7 * 1.5, rtol=1e-9)


# ---------------------------------------------------------------------------
# Nonlinear convergence: the paper's attitude test
# ---------------------------------------------------------------------------


def simulate_attitude(gains, r0, rd, t_end, form, disturbance=(0.0, 0.0, 0.0), t_eval=None):
    """Rigid-body rotation under the continuous controller (solve_ivp, tight tolerances)."""
    j = gains.inertia_kg_m2
    jinv = np.linalg.inv(j)
    ref = Reference(np.zeros(3), rotation=rd)

    def rhs(_t: float, y: np.ndarray) -> np.ndarray:
        r = y[:9].reshape(3, 3)
        w = y[9:]
        s = state_of(np.zeros(3), np.zeros(3), r, w)
        tq = attitude_control(s, ref, gains, form) + np.asarray(disturbance)
        return np.concatenate([(r @ hat(w)).ravel(), jinv @ (tq - np.cross(w, j @ w))])

    y0 = np.concatenate([r0.ravel(), np.zeros(3)])
    return solve_ivp(rhs, (0, t_end), y0, rtol=1e-10, atol=1e-12, t_eval=t_eval)


def test_paper_attitude_manoeuvre_is_an_eigen_axis_rotation() -> None:
    """(0,0,0) -> (70,-50,30) XYZ Euler (paper Sec. VI). With J-scaled gains and the exact
    feed-forward, the error angle obeys theta'' = -kR sin(theta/2) - kw theta' whatever the
    axis: the convergence is the same on every axis, even far from the linear regime."""
    wn, zeta = 2.0, 1.0
    gains = AttitudeGains.from_natural_frequency(wn, zeta, J)
    rd = euler_xyz_to_rot([70, -50, 30])
    t = np.linspace(0, 6, 61)
    sol = simulate_attitude(gains, np.eye(3), rd, 6.0, "lee2012", t_eval=t)
    theta = [
        np.arccos(np.clip((np.trace(rd.T @ y[:9].reshape(3, 3)) - 1) / 2, -1, 1)) for y in sol.y.T
    ]
    th0 = np.arccos((np.trace(rd) - 1) / 2)
    kr, kw = 2 * wn**2, 2 * zeta * wn
    scalar = solve_ivp(
        lambda _t, y: [y[1], -kr * np.sin(y[0] / 2) - kw * y[1]],
        (0, 6),
        [th0, 0.0],
        t_eval=t,
        rtol=1e-11,
        atol=1e-13,
    )
    np.testing.assert_allclose(theta, scalar.y[0], atol=1e-6)
    # the paper's form differs only by a gyroscopic term second order in omega
    sol_p = simulate_attitude(gains, np.eye(3), rd, 6.0, "paper", t_eval=t)
    theta_p = [
        np.arccos(np.clip((np.trace(rd.T @ y[:9].reshape(3, 3)) - 1) / 2, -1, 1)) for y in sol_p.y.T
    ]
    np.testing.assert_allclose(theta_p, scalar.y[0], atol=0.02 * th0)


# ---------------------------------------------------------------------------
# Robust variant
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("rho", [0.3, 0.5, 1.0])
def test_robust_gains_keep_pd_poles_and_add_integrator(rho: float) -> None:
    wn, zeta = 1.0, 0.8
    rp = RobustParams.from_mass_properties(COBOT.mass, wn, zeta, 3.0, zeta, integral_pole_ratio=rho)
    g = rp.base.position
    poles = np.sort_complex(np.roots([1, g.kv_1_s, g.kx_1_s2, rp.ki_position_1_s3]))
    want = np.sort_complex(np.concatenate([np.roots([1, 2 * zeta * wn, wn**2]), [-rho * wn]]))
    np.testing.assert_allclose(poles, want, atol=1e-9)
    # attitude: (s + rho wa)(s^2 + 2 zeta wa s + wa^2) after dividing by 2J
    wa = 3.0
    kr = np.linalg.solve(2 * J, rp.base.attitude.k_R_nm)
    kw = np.linalg.solve(J, rp.base.attitude.k_omega_nm_s)
    ki = np.linalg.solve(2 * J, rp.k_I_attitude_nm_s)
    for m, v in (
        (kr, (1 + 2 * zeta * rho) * wa**2),
        (kw, (2 * zeta + rho) * wa),
        (ki, rho * wa**3),
    ):
        np.testing.assert_allclose(m, v * np.eye(3), atol=1e-12)


def simulate_position(
    gains_or_robust,
    d_world,
    r,
    t_end,
    dt=0.01,
    alloc=None,
    anti_windup=True,
    x0=(0.0, 0.0, 0.0),
    xd=(0.0, 0.0, 0.0),
):
    """Double integrator m x'' = R F + d, zero-order hold (exact discretisation)."""
    robust = isinstance(gains_or_robust, RobustParams)
    x, v = np.array(x0, float), np.zeros(3)
    z = IntegralState.zero()
    ref = Reference(np.asarray(xd, float))
    xs, zs = [], []
    for _ in range(int(round(t_end / dt))):
        s = state_of(x, v, r, np.zeros(3))
        if robust:
            w = robust_control(s, ref, z, gains_or_robust)
        else:
            w = np.concatenate([position_control(s, ref, gains_or_robust), np.zeros(3)])
        achieved = w if alloc is None else alloc.allocate(w).achieved
        if robust:
            z = integral_update(
                z, s, ref, gains_or_robust, dt, *((w, achieved) if anti_windup else (None, None))
            )
        a = (r @ achieved[:3] + d_world) / M
        x, v = x + v * dt + 0.5 * a * dt**2, v + a * dt
        xs.append(x.copy())
        zs.append(z.position_m_s.copy())
    return np.array(xs), np.array(zs)


def test_robust_removes_constant_force_disturbance() -> None:
    wn, zeta = 1.0, 1.0
    plain = PositionGains.from_natural_frequency(wn, zeta, M)
    robust = RobustParams.from_mass_properties(COBOT.mass, wn, zeta, 3.0, 1.0)
    d = np.array([0.05, -0.02, 0.03])  # N: e.g. cabin airflow on the robot
    r = euler_xyz_to_rot([20, -35, 60])
    xs_plain, _ = simulate_position(plain, d, r, 40.0)
    xs_rob, _ = simulate_position(robust, d, r, 40.0)
    # plain PD: the steady-state error m kx e = d, analytically
    np.testing.assert_allclose(xs_plain[-1], d / (M * plain.kx_1_s2), rtol=1e-6)
    assert np.linalg.norm(xs_rob[-1]) < 1e-6 * np.linalg.norm(xs_plain[-1]) + 1e-9


def test_robust_removes_constant_torque_disturbance() -> None:
    wa, zeta = 2.0, 1.0
    plain = AttitudeGains.from_natural_frequency(wa, zeta, J)
    rp = RobustParams.from_mass_properties(COBOT.mass, 1.0, 1.0, wa, zeta)
    tau = np.array([0.004, -0.002, 0.003])  # N m, constant in the body frame
    # plain: at rest K_R e_R = tau
    sol = simulate_attitude(plain, np.eye(3), np.eye(3), 15.0, "paper", disturbance=tau)
    e_end = attitude_error(sol.y[:9, -1].reshape(3, 3), np.eye(3))
    np.testing.assert_allclose(e_end, np.linalg.solve(plain.k_R_nm, tau), rtol=1e-5)
    # robust, discrete: RK4 of the rigid body between control updates
    dt, n_sub = 0.01, 2
    q, w, z = np.array([1.0, 0, 0, 0]), np.zeros(3), IntegralState.zero()
    ref = Reference(np.zeros(3))
    jinv = np.linalg.inv(J)

    def f(y: np.ndarray, tq: np.ndarray) -> np.ndarray:
        qq, ww = y[:4], y[4:]
        qdot = 0.5 * np.array([-qq[1:] @ ww, *(qq[0] * ww + np.cross(qq[1:], ww))])
        return np.concatenate([qdot, jinv @ (tq - np.cross(ww, J @ ww))])

    for _ in range(int(25.0 / dt)):
        s = RigidBodyState(np.zeros(3), np.zeros(3), q, w)
        wrench = robust_control(s, ref, z, rp)
        z = integral_update(z, s, ref, rp, dt)
        tq = wrench[3:] + tau
        y, h = np.concatenate([q, w]), dt / n_sub
        for _ in range(n_sub):
            k1 = f(y, tq)
            k2 = f(y + h / 2 * k1, tq)
            k3 = f(y + h / 2 * k2, tq)
            k4 = f(y + h * k3, tq)
            y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        q, w = y[:4] / np.linalg.norm(y[:4]), y[4:]
    e_rob = attitude_error(quat_to_rot(q), np.eye(3))
    assert np.linalg.norm(e_rob) < 1e-4 * np.linalg.norm(e_end)


def test_anti_windup_uses_the_allocators_report() -> None:
    """A 3 m step saturates the rotors for seconds: with back-calculation from the
    allocation result the integrator stays bounded and the overshoot small."""
    rp = RobustParams.from_mass_properties(COBOT.mass, 1.0, 1.0, 3.0, 1.0)
    alloc = Allocator(COBOT.effectiveness())
    xd = np.array([0.0, 0.0, 3.0])
    xs_aw, zs_aw = simulate_position(rp, np.zeros(3), np.eye(3), 30.0, alloc=alloc, xd=xd)
    xs_wu, zs_wu = simulate_position(
        rp, np.zeros(3), np.eye(3), 30.0, alloc=alloc, xd=xd, anti_windup=False
    )
    os_aw, os_wu = overshoot(xs_aw - xd), overshoot(xs_wu - xd)
    t = np.arange(1, len(xs_aw) + 1) * 0.01
    # measured: 1.9 % / 4.7 s with back-calculation, 51 % / 11.1 s without
    assert os_aw < 0.05 and os_wu > 0.3
    assert settling_time(t, xs_aw - xd, 0.02, 3.0) < 0.6 * settling_time(t, xs_wu - xd, 0.02, 3.0)
    assert np.linalg.norm(xs_aw[-1] - xd) < 1e-3
    # while saturated, back-calculation holds the integrator near the value consistent
    # with the delivered force (here of opposite sign to the wound-up one)
    assert zs_wu[:, 2].min() < -5.0 and zs_aw[:, 2].min() > -0.5


def test_robust_step_composes_allocation() -> None:
    rp = RobustParams.from_mass_properties(COBOT.mass, 1.0, 1.0, 3.0, 1.0)
    alloc = Allocator(COBOT.effectiveness())
    s = RigidBodyState.at_rest((0.0, 0.0, 1.0))
    ref = Reference(np.array([1.0, 2.0, 4.0]))
    z = IntegralState.zero()
    wrench, res, z1 = robust_step(s, ref, z, rp, 0.01, alloc.allocate)
    np.testing.assert_allclose(wrench, robust_control(s, ref, z, rp))
    assert res.scale < 1  # a 3.7 m error saturates the rotors
    ref_z = integral_update(z, s, ref, rp, 0.01, wrench, res.achieved)
    np.testing.assert_allclose(z1.position_m_s, ref_z.position_m_s)


def test_plain_and_robust_agree_without_disturbance_at_start() -> None:
    """Zero integral state and zero error: both controllers give the feed-forward."""
    p = ControllerParams.from_mass_properties(COBOT.mass, 1.0, 1.0, 3.0, 1.0)
    rp = RobustParams.from_mass_properties(COBOT.mass, 1.0, 1.0, 3.0, 1.0)
    ref = Reference(np.zeros(3), acceleration_m_s2=np.array([0.1, 0, 0]))
    s = RigidBodyState.at_rest()
    np.testing.assert_allclose(
        robust_control(s, ref, IntegralState.zero(), rp), controller(s, ref, p)
    )


# ---------------------------------------------------------------------------
# Robust variant: an unknown load (identification)
# ---------------------------------------------------------------------------


def bang_coast_bang(t: float, dist: float = 1.5, a: float = 0.2, v: float = 0.3):
    """1-D minimum-time profile: accelerate at a to v, coast, brake (s, m/s, m/s^2)."""
    ta = v / a
    da = 0.5 * a * ta**2
    tc = (dist - 2 * da) / v
    end = 2 * ta + tc
    if t < ta:
        return 0.5 * a * t**2, a * t, a
    if t < ta + tc:
        return da + v * (t - ta), v, 0.0
    if t < end:
        return dist - 0.5 * a * (end - t) ** 2, a * (end - t), -a
    return dist, 0.0, 0.0


BCB_END_S = 2 * 1.5 + 3.5  # the profile above: 1.5 s up to speed, 3.5 s coasting


def point_load_inertia(mass_ratio: float, com: np.ndarray) -> np.ndarray:
    """Inertia about the new centre of mass of the robot plus a point load that makes
    its mass ``mass_ratio * M`` and moves its centre of mass by ``com``."""
    m_load = (mass_ratio - 1.0) * M
    r_load = mass_ratio * M * com / m_load
    d = r_load - com
    return (
        J
        + M * (com @ com * np.eye(3) - np.outer(com, com))
        + m_load * (d @ d * np.eye(3) - np.outer(d, d))
    )


def fly_with_load(
    kind: str,
    mass_ratio: float = 2.0,
    com=(0.0, 0.0, 0.0),
    direction=(1.0, 2.0, -1.0),
    r0: np.ndarray | None = None,
    t_end: float = 12.0,
    dt: float = 0.01,
    n_sub: int = 5,
):
    """A rigid body carrying an unknown point load (mass ``mass_ratio * M`` in all,
    centre of mass moved by ``com`` from the point the wrench refers to) tracks a
    bang-coast-bang reference along ``direction`` holding the attitude ``r0``.
    The controller sees the exact state of the body's reference point.
    Returns (reference-tracking error (n, 3), attitude error deg (n,), last state)."""
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    c = np.asarray(com, float)
    m = mass_ratio * M
    jc = point_load_inertia(mass_ratio, c) if c.any() else J * mass_ratio
    jinv = np.linalg.inv(jc)
    r0 = np.eye(3) if r0 is None else r0
    rp = RobustParams.from_mass_properties(
        COBOT.mass, 0.8, 1.0, 2.0, 1.0, excitation_acceleration_m_s2=0.2
    )
    pp = ControllerParams.from_mass_properties(COBOT.mass, 0.8, 1.0, 2.0, 1.0)
    xc, vc, r, w = r0 @ c, np.zeros(3), r0.copy(), np.zeros(3)
    z = IntegralState.zero()
    err, att = [], []
    for k in range(int(round(t_end / dt))):
        s_, v_, a_ = bang_coast_bang(k * dt)
        ref = Reference(s_ * d, v_ * d, a_ * d, r0)
        s = state_of(xc - r @ c, vc - r @ np.cross(w, c), r, w)
        if kind == "paper":
            wrench = controller(s, ref, pp)
        else:
            wrench = robust_control(s, ref, z, rp)
            z = integral_update(z, s, ref, rp, dt, wrench, wrench)
        f, tq = wrench[:3], wrench[3:] - np.cross(c, wrench[:3])  # moment about the true CoM
        h = dt / n_sub
        for _ in range(n_sub):  # semi-implicit Euler: dv = h R F / m exactly per substep
            vc = vc + h * (r @ f) / m
            xc = xc + h * vc
            w = w + h * jinv @ (tq - np.cross(w, jc @ w))
            if np.linalg.norm(w) > 0:
                r = r @ axis_angle_to_rot(w, np.linalg.norm(w) * h)
        err.append(xc - r @ c - ref.position_m)
        att.append(np.degrees(np.arccos(np.clip((np.trace(r0.T @ r) - 1) / 2, -1, 1))))
    return np.array(err), np.array(att), z, rp


def test_adaptive_identifies_the_mass_and_settles_faster_than_the_paper() -> None:
    """Twice the nominal mass, unknown to the controller, on a 1.5 m bang-coast-bang move."""
    r0 = euler_xyz_to_rot([20, -35, 60])
    err_p, _, _, _ = fly_with_load("paper", 2.0, r0=r0)
    err_a, _, z, rp = fly_with_load("adaptive", 2.0, r0=r0)
    t = np.arange(1, len(err_p) + 1) * 0.01
    # The paper's controller gets half the acceleration it asks for: along the move
    # e'' + (kv/2) e' + (kx/2) e = -a_d / 2 (its lag, up to 0.11 m here), then settles slowly.
    g = PositionGains.from_natural_frequency(0.8, 1.0, M)
    lin = solve_ivp(
        lambda tt, y: [
            y[1],
            -bang_coast_bang(tt)[2] / 2 - g.kv_1_s / 2 * y[1] - g.kx_1_s2 / 2 * y[0],
        ],
        (0.0, t[-1]),
        [0.0, 0.0],
        t_eval=t,
        max_step=0.01,
        rtol=1e-9,
        atol=1e-12,
    )
    d = np.array([1.0, 2.0, -1.0]) / np.sqrt(6.0)
    # sampled at 100 Hz with a zero-order hold: within a few per cent of the continuous loop
    np.testing.assert_allclose(err_p @ d, lin.y[0], atol=0.03 * np.abs(lin.y[0]).max())
    np.testing.assert_allclose(err_p - np.outer(err_p @ d, d), 0.0, atol=1e-9)
    # The estimate: noise-free, the filtered regression a_f = f_f / m is exact, so m_hat
    # is the least-squares value with only the prior's pull towards the nominal mass.
    idn = z.identification
    w_0 = rp.prior_time_s * rp.force_floor_n**2
    b = (idn.mass_den / (2 * M) + w_0 / M) / (idn.mass_den + w_0)
    assert z.mass_kg(rp) == pytest.approx(1.0 / b, rel=1e-9)
    assert z.mass_kg(rp) == pytest.approx(2 * M, rel=0.01)
    # With the mass learnt in the first acceleration the lag stays within centimetres...
    assert np.linalg.norm(err_a, axis=1).max() < 0.1 * np.linalg.norm(err_p, axis=1).max()
    # ...and the move settles (3 cm) before the reference even ends; the paper's long after.
    ts_a = settling_time(t, err_a, 0.02, 1.5)
    ts_p = settling_time(t, err_p, 0.02, 1.5)
    assert ts_a < BCB_END_S < ts_p - 3.0
    assert np.linalg.norm(err_a[-1]) < 1e-3


def test_adaptive_identifies_the_centre_of_mass_shift_and_inertia() -> None:
    """The validation's payload as a point load: mass x2, centre of mass 0.15 m below."""
    c = np.array([0.0, 0.0, -0.15])
    err_p, att_p, _, _ = fly_with_load("paper", 2.0, com=c, direction=(0, 1, 0))
    err_a, att_a, z, rp = fly_with_load("adaptive", 2.0, com=c, direction=(0, 1, 0))
    # Forcing along y identifies c_x and c_z (c x F); c_y has no effect and stays near 0.
    # Not exact: (J - J_hat) domega/dt enters the rotational residual while J_hat converges,
    # and the tracked point is not the centre of mass.
    np.testing.assert_allclose(z.com_m, c, atol=0.05 * 0.15 + 0.01)
    assert z.com_m[2] == pytest.approx(-0.15, rel=0.05)
    assert z.mass_kg(rp) == pytest.approx(2 * M, rel=0.03)
    # With a point load the parallel-axis model is the true inertia (fourfold about x).
    j_true = point_load_inertia(2.0, c)
    np.testing.assert_allclose(z.inertia_kg_m2(rp), j_true, atol=0.03 * j_true.max())
    # 0.3 N m of uncompensated c x F tips the paper's controller by tens of degrees.
    assert att_p.max() > 20.0 and att_a.max() < 3.0
    t = np.arange(1, len(err_p) + 1) * 0.01
    assert settling_time(t, err_a, 0.02, 1.5) < settling_time(t, err_p, 0.02, 1.5) - 3.0


def test_identification_needs_excitation() -> None:
    """With the reference at rest nothing moves the estimates, whatever the forces."""
    rp = RobustParams.from_mass_properties(COBOT.mass, 0.8, 1.0, 2.0, 1.0)
    rng = np.random.default_rng(3)
    z = IntegralState(np.zeros(3), np.zeros(3), 1.7, np.array([0.01, 0.0, -0.1]))
    ref = Reference(np.zeros(3))
    for _ in range(200):
        s = state_of(
            rng.normal(0, 0.02, 3), rng.normal(0, 0.02, 3), np.eye(3), rng.normal(0, 0.02, 3)
        )
        w = robust_control(s, ref, z, rp)
        z = integral_update(z, s, ref, rp, 0.01, w, w + rng.normal(0, 0.5, 6))
    assert z.mass_scale == 1.7
    np.testing.assert_array_equal(z.com_m, [0.01, 0.0, -0.1])


def test_inertia_model_is_the_parallel_axis_theorem() -> None:
    """J_hat for (m_hat, c_hat) equals the robot plus a point load that explains them."""
    rp = RobustParams.from_mass_properties(COBOT.mass, 0.8, 1.0, 2.0, 1.0)
    load = MassProperties(5.0, (0, 0, 0), tuple(map(tuple, 1e-9 * np.eye(3))))
    at = np.array([0.1, -0.2, -0.3])
    q0 = (1.0, 0.0, 0.0, 0.0)
    both = combine_mass([(COBOT.mass, np.zeros(3), q0), (load, at, q0)])
    z = IntegralState(np.zeros(3), np.zeros(3), both.mass_kg / M, both.com)
    np.testing.assert_allclose(z.inertia_kg_m2(rp), both.inertia, atol=1e-8)
    np.testing.assert_array_equal(IntegralState.zero().inertia_kg_m2(rp), J)


def test_robust_gains_follow_the_identified_inertia() -> None:
    """Linearised attitude loop of the identified body: the designed poles on every axis."""
    rp = RobustParams.from_mass_properties(COBOT.mass, 1.0, 1.0, 2.0, 1.0)
    z = IntegralState(np.zeros(3), np.zeros(3), 2.0, np.array([0.0, 0.05, -0.15]))
    j_hat = z.inertia_kg_m2(rp)
    ref = Reference(np.zeros(3))
    s = state_of(np.zeros(3), np.zeros(3), axis_angle_to_rot([1, 0, 0], 1e-4), np.zeros(3))
    tq = robust_control(s, ref, z, rp)[3:]
    # zero force: c_hat x F = 0; the torque is -K_R(J_hat) e_R with e_R = sin(theta/2) x
    np.testing.assert_allclose(tq, -16.0 * j_hat @ [np.sin(0.5e-4), 0, 0], rtol=1e-9)


def test_nominal_equivalent_wrench() -> None:
    """Fed to a nominal-body model it reproduces the identified model's accelerations."""
    rp = RobustParams.from_mass_properties(COBOT.mass, 0.8, 1.0, 2.0, 1.0)
    c = np.array([0.0, 0.02, -0.15])
    z = IntegralState(np.zeros(3), np.zeros(3), 2.0, c)
    w = np.array([0.3, -1.2, 0.5, 0.05, -0.02, 0.01])
    eq = nominal_equivalent_wrench(w, z, rp)
    np.testing.assert_allclose(eq[:3] / M, w[:3] / (2 * M))  # a = F / m_hat
    j_hat = z.inertia_kg_m2(rp)
    alpha = np.linalg.solve(j_hat, w[3:] - np.cross(c, w[:3]))  # about the estimated CoM
    np.testing.assert_allclose(np.linalg.solve(J, eq[3:]), alpha, rtol=1e-12)
    np.testing.assert_allclose(nominal_equivalent_wrench(w, IntegralState.zero(), rp), w)


def test_auto_anti_windup_holds_the_integrators_while_tracking() -> None:
    """A shortfall while the reference moves holds the integrators (conditional);
    at rest it is back-calculated (test_anti_windup_uses_the_allocators_report)."""
    rp = RobustParams.from_mass_properties(COBOT.mass, 1.0, 1.0, 3.0, 1.0)
    s = RigidBodyState.at_rest((0.0, 0.0, 1.0), rot_to_quat(euler_xyz_to_rot([5, 0, 0])))
    z = IntegralState(np.array([0.1, 0.0, 0.0]), np.array([0.0, 0.01, 0.0]))
    moving = Reference(np.array([0.0, 1.0, 1.0]), np.array([0.0, 0.3, 0.0]))
    w = robust_control(s, moving, z, rp)
    held = integral_update(z, s, moving, rp, 0.01, w, 0.5 * w)
    np.testing.assert_array_equal(held.position_m_s, z.position_m_s)
    np.testing.assert_array_equal(held.attitude_s, z.attitude_s)
    delivered = integral_update(z, s, moving, rp, 0.01, w, w)
    np.testing.assert_allclose(delivered.position_m_s, z.position_m_s + 0.01 * np.array([0, -1, 0]))
    # at rest: back-calculation moves the integrator against the shortfall
    still = Reference(np.array([0.0, 1.0, 1.0]))
    w = robust_control(s, still, z, rp)
    bc = integral_update(z, s, still, rp, 0.01, w, 0.5 * w)
    assert not np.allclose(bc.position_m_s, z.position_m_s + 0.01 * np.array([0, -1, 0]))


# ---------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------


def test_bad_parameters() -> None:
    with pytest.raises(ValueError, match="omega_n_rad_s"):
        PositionGains.from_natural_frequency(-1.0, 1.0, M)
    with pytest.raises(ValueError, match="damping_ratio"):
        AttitudeGains.from_natural_frequency(1.0, float("nan"), J)
    with pytest.raises(ValueError, match="mass_kg"):
        PositionGains(0.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="positive definite"):
        AttitudeGains.from_natural_frequency(1.0, 1.0, np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="symmetric"):
        AttitudeGains(J, J + np.triu(np.ones((3, 3)), 1), J)
    with pytest.raises(ValueError, match="integral_pole_ratio"):
        RobustParams.from_mass_properties(COBOT.mass, 1, 1, 1, 1, integral_pole_ratio=0)
    p = ControllerParams.from_mass_properties(COBOT.mass, 1.0, 1.0, 3.0, 1.0)
    with pytest.raises(ValueError, match="form"):
        controller(RigidBodyState.at_rest(), Reference(np.zeros(3)), p, "pid")


def test_bad_integral_update_arguments() -> None:
    rp = RobustParams.from_mass_properties(COBOT.mass, 1.0, 1.0, 3.0, 1.0)
    s, ref, z = RigidBodyState.at_rest(), Reference(np.zeros(3)), IntegralState.zero()
    with pytest.raises(ValueError, match="dt_s"):
        integral_update(z, s, ref, rp, 0.0)
    with pytest.raises(ValueError, match="both"):
        integral_update(z, s, ref, rp, 0.01, np.zeros(6))
    with pytest.raises(ValueError, match="achieved_wrench"):
        integral_update(z, s, ref, rp, 0.01, np.zeros(6), [np.nan] * 6)
    with pytest.raises(ValueError, match="IntegralState"):
        IntegralState(np.zeros(2), np.zeros(3))
    with pytest.raises(ValueError, match="mass_scale"):
        IntegralState(np.zeros(3), np.zeros(3), -1.0)
    with pytest.raises(ValueError, match="com_m"):
        IntegralState(np.zeros(3), np.zeros(3), 1.0, [np.nan, 0, 0])
    with pytest.raises(ValueError, match="anti_windup"):
        RobustParams.from_mass_properties(COBOT.mass, 1, 1, 1, 1, anti_windup="clamp")
    with pytest.raises(ValueError, match="excitation_acceleration_m_s2"):
        RobustParams.from_mass_properties(COBOT.mass, 1, 1, 1, 1, excitation_acceleration_m_s2=0)
    with pytest.raises(ValueError, match="mass_scale_bounds"):
        dataclasses.replace(rp, mass_scale_bounds=(2.0, 3.0))
    with pytest.raises(ValueError, match="memory_s"):
        dataclasses.replace(rp, memory_s=float("inf") * 0)
    with pytest.raises(ValueError, match="achieved_wrench"):
        nominal_equivalent_wrench([1.0, 2.0], z, rp)


def test_mass_properties_of_a_stack() -> None:
    """Gains follow a combined body (a stack's non-diagonal inertia is accepted)."""
    mp = MassProperties(12.1, (0, 0, 0.14), tuple(map(tuple, J_FULL)))
    p = ControllerParams.from_mass_properties(mp, 1.0, 1.0, 2.0, 1.0)
    np.testing.assert_allclose(p.attitude.k_R_nm, 8.0 * J_FULL)
