"""The state estimator (robot_agent.estimator) against the filter's own theory.

Expected errors come from the linear error dynamics of the filter, not from
fits: with the steady-state gain ``K`` (the DARE) and no process noise in the
truth (the simulated body follows exactly the model the filter uses), the
posterior error is the AR(1) process ``e+ = (I - K) F e - K n``, whose
covariance is a discrete Lyapunov equation and whose autocovariance
``A^k P`` sets how well a finite run pins its RMS.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.linalg import solve_discrete_lyapunov

from cobot import so3
from cobot.scenario import ModuleBox
from cobot.state import RigidBodyState
from cobot.vehicle import MassProperties, space_cobot
from robot_agent.autopilot import Autopilot, AutopilotParams, goal_from_euler
from robot_agent.estimator import (
    EstimatorParams,
    EstimatorState,
    StateEstimator,
    estimator_update,
    steady_state,
)
from sim.config import NOISE_PRESETS, WorldConfig
from sim.world import World

DT = 0.01
PAPER = EstimatorParams.from_noise(0.02, 0.02, 5.0, 1.0)
COBOT = space_cobot("r1")
MASS = COBOT.mass


def _f(dt: float) -> np.ndarray:
    return np.array([[1.0, dt], [0.0, 1.0]])


def expected_rms(gain: np.ndarray, r: tuple[float, float], n_samples: int) -> tuple:
    """Per-axis stationary RMS of both components and the relative std of a
    3-axis, ``n_samples`` RMS estimate of each (Gaussian AR(1) errors)."""
    a = (np.eye(2) - gain) @ _f(DT)
    p = solve_discrete_lyapunov(a, gain @ np.diag(r) @ gain.T)
    # var(mean e^2) = (2 / N) sum_k gamma_k^2 over all lags; the RMS has half the relative std
    c, s = p.copy(), np.diag(p) ** 2
    for _ in range(20000):
        c = a @ c
        s = s + 2.0 * np.diag(c) ** 2
        if np.abs(np.diag(c)).max() < 1e-6 * np.diag(p).min():
            break
    rel_ms = np.sqrt(2.0 * s / np.diag(p) ** 2 / (3 * n_samples))
    return np.sqrt(np.diag(p)), 0.5 * rel_ms


def forced_world_run(seconds: float, seed: int, burn_in_s: float = 5.0):
    """A robot in the world with the paper's noise, pushed by a smooth open-loop
    wrench; returns raw and estimated squared errors and the estimator."""
    world = World(WorldConfig(noise="paper", seed=seed))
    world.add_robot("r1", COBOT, [0, 0, 2], omega_rad_s=[0.2, -0.3, 0.5])
    a = COBOT.effectiveness()
    a_pinv = np.linalg.pinv(a)
    est = StateEstimator(MASS, PAPER)
    wrench = None
    sq = np.zeros((2, 4))
    n = 0
    far = 0.0
    for _ in range(int(round(seconds / DT))):
        reading = world.sensors("r1")
        s = est.update(reading.time_s, reading.state, wrench)
        truth = world.truth("r1")
        t = reading.time_s
        # a world-frame force (so the motion stays bounded) and a body torque
        f_w = 0.3 * np.array([math.cos(0.5 * t), math.cos(0.37 * t), math.cos(0.61 * t)])
        m_b = 0.01 * np.array([math.cos(0.9 * t), math.cos(0.7 * t), math.cos(1.3 * t)])
        u = a_pinv @ np.concatenate([truth.rotation.T @ f_w, m_b])
        wrench = a @ u  # exactly what the world applies
        world.step({"r1": u})
        far = max(far, float(np.abs(truth.position_m - [0, 0, 2]).max()))
        if t >= burn_in_s:
            for i, m in enumerate((reading.state, s)):
                sq[i] += [
                    np.sum((m.position_m - truth.position_m) ** 2),
                    np.sum((m.velocity_m_s - truth.velocity_m_s) ** 2),
                    so3.rotation_angle(truth.rotation.T @ m.rotation) ** 2,
                    np.sum((m.omega_rad_s - truth.omega_rad_s) ** 2),
                ]
            n += 1
    return np.sqrt(sq[0] / n), np.sqrt(sq[1] / n), n, est, far


# ---------------------------------------------------------------------------
# Theory: the recursion converges to the DARE's fixed point
# ---------------------------------------------------------------------------


def test_covariance_recursion_converges_to_the_dare_solution():
    ss = steady_state(PAPER, DT)
    m = RigidBodyState.at_rest()
    x = EstimatorState.from_measurement(m, PAPER)
    for _ in range(6000):  # the slowest mode (attitude) decays at 0.2 rad/s
        x = estimator_update(x, m, None, MASS, PAPER, DT)
    for got, want in ((x.translation_cov, ss.translation_cov), (x.attitude_cov, ss.attitude_cov)):
        np.testing.assert_allclose(
            [got[0], got[1], got[2]], [want[0, 0], want[0, 1], want[1, 1]], rtol=1e-6
        )
    # the figures the module docstring quotes
    assert ss.position_std_m == pytest.approx(2.0e-3, rel=0.02)
    assert ss.velocity_std_m_s == pytest.approx(4.4e-3, rel=0.02)
    assert math.degrees(ss.attitude_std_rad) == pytest.approx(0.22, rel=0.03)
    assert math.degrees(ss.omega_std_rad_s) == pytest.approx(0.66, rel=0.02)


# ---------------------------------------------------------------------------
# Noise reduction in the simulated world
# ---------------------------------------------------------------------------


def test_rms_errors_match_the_filter_theory_and_beat_the_raw_sensors():
    seconds, burn_in = 30.0, 5.0
    raw, est_rms, n, est, far = forced_world_run(seconds, seed=1, burn_in_s=burn_in)
    assert far < 1.0  # well inside the module: no wall contact
    assert est.estimate.restarts == 0  # no false alarms of the innovation test
    noise = NOISE_PRESETS["paper"]
    sigma = np.array(
        [
            noise.position_std_m,
            noise.velocity_std_m_s,
            math.radians(noise.attitude_std_deg),
            math.radians(noise.omega_std_deg_s),
        ]
    )
    # raw: sqrt(3) sigma, with the chi-square spread of 3 n independent samples
    np.testing.assert_allclose(raw, math.sqrt(3) * sigma, rtol=5 * math.sqrt(0.5 / (3 * n)))
    ss = steady_state(PAPER, DT)
    (ep, ev), (sp, sv) = expected_rms(ss.translation_gain, PAPER.translation_variances, n)
    (eq, ew), (sq, sw) = expected_rms(ss.attitude_gain, PAPER.attitude_variances, n)
    expected = math.sqrt(3) * np.array([ep, ev, eq, ew])
    rel = np.array([sp, sv, sq, sw])
    # the estimate's RMS is the theory's within 4 standard deviations of the estimate
    assert np.all(np.abs(est_rms / expected - 1.0) < 4.0 * rel + 0.02), (est_rms, expected, rel)
    # the requirement: position below half the raw, attitude below a third
    assert est_rms[0] < 0.5 * raw[0]
    assert est_rms[2] < raw[2] / 3.0
    assert est_rms[1] < raw[1] and est_rms[3] < raw[3]


# ---------------------------------------------------------------------------
# No lag with the input; the analytic lag without it
# ---------------------------------------------------------------------------


def _steady_bias(gain: np.ndarray, unmodelled: float) -> np.ndarray:
    """Stationary error ``truth - estimate`` under a constant unmodelled acceleration,
    noise-free: ``e = (I - K)(F e + g a)``."""
    g = np.array([0.5 * DT * DT, DT])
    a = (np.eye(2) - gain) @ _f(DT)
    return np.linalg.solve(np.eye(2) - a, (np.eye(2) - gain) @ g * unmodelled)


ACC = np.array([0.12, -0.08, 0.05])  # m/s^2, below the vehicle's 0.43 m/s^2
ALPHA = 0.8  # rad/s^2 about body z (a principal axis)


def _translation_run(wrench_of: object, steps: int) -> tuple[RigidBodyState, EstimatorState]:
    """Noise-free readings of a constant acceleration ACC from rest."""
    x = EstimatorState.from_measurement(RigidBodyState.at_rest(), PAPER)
    truth = RigidBodyState.at_rest()
    for k in range(1, steps + 1):
        t = k * DT
        truth = RigidBodyState(0.5 * ACC * t * t, ACC * t, [1, 0, 0, 0], np.zeros(3))
        x = estimator_update(x, truth, wrench_of, MASS, PAPER, DT)
    return truth, x


def _attitude_run(wrench_of: object, steps: int) -> tuple[RigidBodyState, RigidBodyState]:
    """Noise-free readings of a spin-up about body z at ALPHA from rest."""
    x = EstimatorState.from_measurement(RigidBodyState.at_rest(), PAPER)
    truth = RigidBodyState.at_rest()
    for k in range(1, steps + 1):
        t = k * DT
        angle = 0.5 * ALPHA * t * t
        q = [math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)]
        truth = RigidBodyState(np.zeros(3), np.zeros(3), q, [0.0, 0.0, ALPHA * t])
        x = estimator_update(x, truth, wrench_of, MASS, PAPER, DT)
    return truth, x.state


@pytest.mark.parametrize("given", [True, False])
def test_constant_acceleration_has_no_lag_with_the_input(given: bool):
    force = MASS.mass_kg * ACC  # body = world frame here
    truth, x = _translation_run(np.r_[force, 0, 0, 0] if given else None, 2000)
    est = x.state
    if given:
        # the model is exact: no error beyond rounding, after 20 s and 24 m
        np.testing.assert_allclose(est.position_m, truth.position_m, atol=1e-9)
        np.testing.assert_allclose(est.velocity_m_s, truth.velocity_m_s, atol=1e-10)
    else:
        # coasting model: the analytic steady lag of an unmodelled acceleration
        ss = steady_state(PAPER, DT)
        for i in range(3):
            bias = _steady_bias(ss.translation_gain, ACC[i])
            err = [
                truth.position_m[i] - est.position_m[i],
                truth.velocity_m_s[i] - est.velocity_m_s[i],
            ]
            np.testing.assert_allclose(err, bias, rtol=1e-4)
        # about one velocity-sensor std per sigma of unmodelled acceleration
        lag = truth.velocity_m_s[0] - est.velocity_m_s[0]
        sigma = PAPER.acceleration_noise_m_s2
        assert lag == pytest.approx(PAPER.velocity_std_m_s * ACC[0] / sigma, rel=0.1)
        # the innovation statistic grows by sum (a_i / sigma)^2: far below the restart
        assert x.nis[0] == pytest.approx(np.sum((ACC / sigma) ** 2), rel=1e-3)
        assert x.restarts == 0


def test_unknown_payload_lags_as_the_theory_says():
    # truth carries a payload of the robot's mass: half the commanded acceleration
    x = EstimatorState.from_measurement(RigidBodyState.at_rest(), PAPER)
    a_true = 0.5 * ACC
    for k in range(1, 2001):
        t = k * DT
        truth = RigidBodyState(0.5 * a_true * t * t, a_true * t, [1, 0, 0, 0], np.zeros(3))
        x = estimator_update(x, truth, np.r_[MASS.mass_kg * ACC, 0, 0, 0], MASS, PAPER, DT)
    ss = steady_state(PAPER, DT)
    bias = _steady_bias(ss.translation_gain, a_true[0] - ACC[0])
    err = [
        truth.position_m[0] - x.state.position_m[0],
        truth.velocity_m_s[0] - x.state.velocity_m_s[0],
    ]
    np.testing.assert_allclose(err, bias, rtol=1e-4)
    assert abs(err[1]) < PAPER.velocity_std_m_s  # within one sensor std
    assert x.restarts == 0


@pytest.mark.parametrize("given", [True, False])
def test_constant_angular_acceleration_has_no_lag_with_the_input(given: bool):
    torque = MASS.inertia @ [0.0, 0.0, ALPHA]
    truth, est = _attitude_run(np.r_[0, 0, 0, torque] if given else None, 1500)
    err_angle = so3.rotation_angle(truth.rotation.T @ est.rotation)
    err_w = truth.omega_rad_s - est.omega_rad_s
    if given:
        assert err_angle < 1e-9  # after 15 s and 90 rad of spin
        np.testing.assert_allclose(err_w, 0.0, atol=1e-10)
    else:
        ss = steady_state(PAPER, DT)
        bias = _steady_bias(ss.attitude_gain, ALPHA)
        # the attitude error is about body z, lagging
        assert err_angle == pytest.approx(abs(bias[0]), rel=1e-3)
        assert err_w[2] == pytest.approx(bias[1], rel=1e-3)


def test_centre_of_mass_offset_is_accounted_for():
    # a stack whose reference point sits 0.15 m from its centre of mass, spinning
    # steadily about body z: the origin circles the (still) centre of mass
    c = np.array([0.15, 0.0, 0.0])
    mass_off = MassProperties(MASS.mass_kg, tuple(c), MASS.inertia_kg_m2)
    w = 1.0

    def truth(t: float) -> RigidBodyState:
        r = so3.axis_angle_to_rot([0, 0, 1], w * t)
        return RigidBodyState(-r @ c, -r @ np.cross([0, 0, w], c), so3.rot_to_quat(r), [0, 0, w])

    def run(mass: MassProperties) -> float:
        x = EstimatorState.from_measurement(truth(0.0), PAPER)
        errs = []
        for k in range(1, 800):  # the velocity error settles at 5 rad/s
            s = truth(k * DT)
            x = estimator_update(x, s, np.zeros(6), mass, PAPER, DT)
            errs.append(np.linalg.norm(x.state.velocity_m_s - s.velocity_m_s))
        return max(errs[-300:])

    ignored = run(MASS)  # the centripetal 0.15 m/s^2 left unmodelled
    # the same body described with lists (as a decoded message gives it): not hashable
    as_lists = MassProperties(MASS.mass_kg, list(c), [list(r) for r in MASS.inertia_kg_m2])
    assert run(as_lists) == run(mass_off)
    assert ignored > 0.5 * PAPER.velocity_std_m_s * 0.15 / PAPER.acceleration_noise_m_s2
    assert run(mass_off) < 1e-3 * ignored


# ---------------------------------------------------------------------------
# Pass-through, quaternions, determinism
# ---------------------------------------------------------------------------


def _noise_free_readings(steps: int) -> list[RigidBodyState]:
    world = World(WorldConfig(noise="none"))
    world.add_robot("r1", COBOT, [0, 0, 2], omega_rad_s=[0.3, 0.1, -0.4])
    a = COBOT.effectiveness()
    out = []
    for k in range(steps):
        out.append(world.sensors("r1").state)
        world.step({"r1": np.linalg.pinv(a) @ [0.2 * math.sin(k * DT), 0.1, 0, 0, 0.01, 0]})
    return out


def test_params_take_a_worlds_sensor_noise():
    noise = NOISE_PRESETS["paper"]
    assert EstimatorParams(**dataclasses.asdict(noise)) == PAPER
    assert EstimatorParams(**dataclasses.asdict(NOISE_PRESETS["none"])).passthrough


def test_zero_noise_is_an_exact_pass_through():
    params = EstimatorParams.from_noise(0.0, 0.0, 0.0, 0.0)
    assert params.passthrough
    readings = _noise_free_readings(200)
    est = StateEstimator(MASS, params)
    for k, m in enumerate(readings):
        s = est.update(k * DT, m, np.ones(6))
        assert s is m  # the measurement itself: bit for bit


def test_a_zero_std_block_follows_its_measurement():
    params = EstimatorParams.from_noise(0.0, 0.02, 5.0, 1.0)  # positions exact
    assert params.translation_passthrough and not params.attitude_passthrough
    readings = _noise_free_readings(100)
    rng = np.random.default_rng(3)
    from sim.sensors import add_noise

    est = StateEstimator(MASS, params)
    for k, m in enumerate(readings):
        noisy = add_noise(m, NOISE_PRESETS["paper"], rng)
        s = est.update(k * DT, noisy, None)
        assert np.array_equal(s.position_m, noisy.position_m)
        assert np.array_equal(s.velocity_m_s, noisy.velocity_m_s)
    assert not np.array_equal(s.quat_wxyz, noisy.quat_wxyz)  # attitude still filtered


def _tumble(flip_signs: bool, seed: int = 5) -> list[RigidBodyState]:
    world = World(WorldConfig(noise="paper", seed=seed))
    world.add_robot("r1", COBOT, [0, 0, 2], omega_rad_s=[2.0, -1.0, 3.0])  # ~0.6 turn/s
    est = StateEstimator(MASS, PAPER)
    rng = np.random.default_rng(seed)
    out, err = [], []
    for _ in range(600):
        r = world.sensors("r1").state
        if flip_signs and rng.random() < 0.5:
            r = RigidBodyState(r.position_m, r.velocity_m_s, -r.quat_wxyz, r.omega_rad_s)
        out.append(est.update(world.time_s, r, np.zeros(6)))
        err.append(so3.rotation_angle(world.truth("r1").rotation.T @ out[-1].rotation))
        world.step({"r1": np.zeros(COBOT.n_rotors)})
    # tracked while turning at 3.7 rad/s: the steady 0.39 deg RMS within a factor 2
    assert math.sqrt(np.mean(np.square(err[300:]))) < 2 * math.radians(0.39)
    return out


def test_quaternion_stays_unit_and_continuous_through_a_tumble():
    states = _tumble(flip_signs=False)
    q = np.array([s.quat_wxyz for s in states])
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    assert np.all(np.sum(q[1:] * q[:-1], axis=1) > 0.9)  # no sign jumps
    assert np.min(q[:, 0]) < -0.5  # it went past 180 deg without being canonicalised
    # a measurement's sign carries no information: flipping it changes nothing
    flipped = np.array([s.quat_wxyz for s in _tumble(flip_signs=True)])
    np.testing.assert_allclose(flipped, q, atol=1e-12)


def test_deterministic_bit_for_bit():
    def run() -> list[RigidBodyState]:
        return _tumble(flip_signs=False, seed=9)

    a, b = run(), run()
    for s, t in zip(a, b, strict=True):
        for f in ("position_m", "velocity_m_s", "quat_wxyz", "omega_rad_s"):
            assert np.array_equal(getattr(s, f), getattr(t, f))


# ---------------------------------------------------------------------------
# Surprises: the innovation test restarts a block
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("restart_nis", [40.0, math.inf])
def test_an_impact_is_followed_at_once_only_with_the_innovation_test(restart_nis: float):
    params = dataclasses.replace(PAPER, restart_nis=restart_nis)
    v0, v1 = np.array([0.1, 0.0, 0.0]), np.array([-0.2, 0.1, 0.0])  # bounced off a wall
    x = EstimatorState.from_measurement(
        RigidBodyState(np.zeros(3), v0, [1, 0, 0, 0], np.zeros(3)), params
    )
    p = np.zeros(3)
    errs = []
    for k in range(1, 1000):
        v = v0 if k < 800 else v1
        p = p + v * DT
        truth = RigidBodyState(p, v, [1, 0, 0, 0], np.zeros(3))
        x = estimator_update(x, truth, None, MASS, params, DT)
        errs.append(truth.velocity_m_s - x.state.velocity_m_s)
    after = np.array(errs[799:])  # from the first update after the impact (k = 800)
    if math.isfinite(restart_nis):
        assert x.restarts == 1
        np.testing.assert_allclose(after, 0.0, atol=1e-12)
    else:
        # the filter's own transient: e+ = (I - K) e-, e- = (dt dv, dv), then e+ <- A e+
        k = steady_state(PAPER, DT).translation_gain
        a = (np.eye(2) - k) @ _f(DT)
        dv = v1 - v0
        e = (np.eye(2) - k) @ [DT, 1.0]
        want = []
        for _ in range(len(after)):
            want.append(e[1] * dv)
            e = a @ e
        assert x.restarts == 0
        np.testing.assert_allclose(after, want, rtol=1e-3, atol=1e-9)
        assert np.linalg.norm(after[10]) > 0.5 * np.linalg.norm(dv)  # still lagging 0.1 s on


# ---------------------------------------------------------------------------
# The stateful wrapper and the closed loop
# ---------------------------------------------------------------------------


def test_wrapper_is_the_pure_function():
    from sim.sensors import add_noise

    rng = np.random.default_rng(0)
    readings = [add_noise(m, NOISE_PRESETS["paper"], rng) for m in _noise_free_readings(50)]
    wrench = np.array([0.1, 0.2, -0.1, 0.01, 0.0, -0.02])
    est = StateEstimator(MASS, PAPER)
    x = EstimatorState.from_measurement(readings[0], PAPER)
    assert est.update(0.0, readings[0], wrench) is readings[0]
    for k, m in enumerate(readings[1:], start=1):
        s = est.update(k * DT, m, wrench)
        x = estimator_update(x, m, wrench, MASS, PAPER, k * DT - (k - 1) * DT)
        np.testing.assert_array_equal(s.position_m, x.state.position_m)
        np.testing.assert_array_equal(s.quat_wxyz, x.state.quat_wxyz)
    assert est.estimate.updates == len(readings)
    est.reset(readings[0], t_s=10.0)
    assert est.state is readings[0]
    with pytest.raises(ValueError, match="t_s must increase"):
        est.update(10.0, readings[1])
    est.reset()
    assert est.state is None and est.update(3.0, readings[2]) is readings[2]


def test_closed_loop_with_the_autopilot_reaches_the_goal_on_the_estimate():
    world = World(WorldConfig(noise="paper", seed=3))
    world.add_robot("r1", COBOT, [0, 0, 1])
    ap = Autopilot(COBOT, AutopilotParams(), ModuleBox())
    goal = goal_from_euler([1.0, 0.5, 1.5], [0, 0, 60])
    ap.goto(goal)
    est = StateEstimator(MASS, PAPER)
    wrench = None
    pos_err, att_err = [], []
    for _ in range(1200):
        r = world.sensors("r1")
        s = est.update(r.time_s, r.state, wrench)
        out = ap.update(r.time_s, s)
        wrench = out.allocation.achieved
        truth = world.truth("r1")
        pos_err.append(np.linalg.norm(s.position_m - truth.position_m))
        att_err.append(so3.rotation_angle(truth.rotation.T @ s.rotation))
        world.step({"r1": out.commands})
    truth = world.truth("r1")
    assert out.goal_state == "reached"  # judged on the estimate, 5 cm / 5 deg
    assert np.linalg.norm(truth.position_m - goal.position_m) < 0.01
    assert so3.rotation_angle(goal.rotation.T @ truth.rotation) < math.radians(1.5)
    # the estimate in the loop is as good as open loop (a few mm, well under a degree)
    assert math.sqrt(np.mean(np.square(pos_err[200:]))) < 0.5 * 0.02 * math.sqrt(3)
    assert math.sqrt(np.mean(np.square(att_err[200:]))) < math.radians(5.0) * math.sqrt(3) / 3
    assert est.estimate.restarts == 0


# ---------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------


def _mutated(field: str, value: float) -> RigidBodyState:
    m = RigidBodyState.at_rest([0.0, 0.0, 1.0])
    getattr(m, field)[0] = value  # RigidBodyState checks at construction only
    return m


X0 = EstimatorState.from_measurement(RigidBodyState.at_rest(), PAPER)
GOOD = RigidBodyState.at_rest()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"measurement": _mutated("position_m", math.nan)}, "measurement.position_m"),
        ({"measurement": _mutated("velocity_m_s", math.inf)}, "measurement.velocity_m_s"),
        ({"measurement": _mutated("quat_wxyz", math.nan)}, "measurement.quat_wxyz"),
        ({"measurement": _mutated("omega_rad_s", -math.inf)}, "measurement.omega_rad_s"),
        ({"measurement": (0, 0, 0)}, "measurement must be a RigidBodyState"),
        ({"applied_wrench_body": np.zeros(5)}, r"applied_wrench_body must have shape \(6,\)"),
        ({"applied_wrench_body": np.zeros((6, 1))}, "applied_wrench_body"),
        ({"applied_wrench_body": [0, 0, math.nan, 0, 0, 0]}, "applied_wrench_body must be finite"),
        ({"applied_wrench_body": "force"}, "applied_wrench_body"),
        ({"dt_s": -0.01}, "dt_s"),
        ({"dt_s": math.nan}, "dt_s"),
        ({"dt_s": "0.01"}, "dt_s"),
        ({"x": GOOD}, "x must be an EstimatorState"),
        ({"mass": 6.05}, "mass must be a MassProperties"),
        ({"params": {"position_std_m": 0.02}}, "params must be an EstimatorParams"),
    ],
)
def test_bad_inputs_raise_naming_them(kwargs: dict, match: str):
    args = {
        "x": X0,
        "measurement": GOOD,
        "applied_wrench_body": np.zeros(6),
        "mass": MASS,
        "params": PAPER,
        "dt_s": DT,
    } | kwargs
    with pytest.raises(ValueError, match=match):
        estimator_update(**args)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("position_std_m", -0.01),
        ("attitude_std_deg", math.nan),
        ("omega_std_deg_s", math.inf),
        ("acceleration_noise_m_s2", 0.0),
        ("angular_acceleration_noise_rad_s2", -1.0),
        ("restart_nis", 0.0),
        ("velocity_std_m_s", "0.02"),
    ],
)
def test_bad_params_raise_naming_the_field(field: str, value: object):
    kw = dataclasses.asdict(PAPER) | {field: value}
    with pytest.raises(ValueError, match=f"EstimatorParams.{field}"):
        EstimatorParams(**kw)


def test_wrapper_rejects_bad_time_and_steady_state_needs_noise():
    est = StateEstimator(MASS, PAPER)
    with pytest.raises(ValueError, match="t_s must be finite"):
        est.update(math.nan, GOOD)
    est.update(1.0, GOOD)
    with pytest.raises(ValueError, match="t_s must increase"):
        est.update(0.5, GOOD)
    with pytest.raises(ValueError, match="mass must be a MassProperties"):
        est.set_mass("heavy")
    with pytest.raises(ValueError, match="every measurement std must be > 0"):
        steady_state(EstimatorParams.from_noise(0.0, 0.02, 5.0, 1.0), DT)
    with pytest.raises(ValueError, match="dt_s"):
        steady_state(PAPER, 0.0)
