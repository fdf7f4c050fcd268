"""Rotor fault detection from the robot's own data (robot_agent.rotor_fault).

The model test is analytic (data made by the detector's own model with a known
fault: the fit must recover it exactly); the closed-loop tests fly the real
autopilot in the real MuJoCo world with the paper's sensor noise and break a
rotor between the autopilot and the world, as the simulator's fault injection
does: the detector gets no hint.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from cobot import so3
from cobot.scenario import ModuleBox
from cobot.vehicle import space_cobot
from robot_agent.autopilot import Autopilot, AutopilotParams, Goal
from robot_agent.estimator import EstimatorParams
from robot_agent.rotor_fault import (
    RotorFaultDetector,
    RotorFaultParams,
    diagnose,
    judge,
)
from sim.config import NOISE_PRESETS, WorldConfig
from sim.world import World

DT = 0.01


def _model_data(rotor: int, alpha: float, beta: float, k: int = 80, seed: int = 3):
    """Velocities and rates integrated by the detector's model from random commands."""
    v = space_cobot("r")
    a = v.effectiveness()
    m, j = v.mass.mass_kg, np.asarray(v.mass.inertia_kg_m2)
    rng = np.random.default_rng(seed)
    u = rng.uniform(0.1, 0.6, (k, a.shape[1]))  # a manoeuvre: the commands have a mean
    real = u.copy()
    real[:, rotor] = u[:, rotor] + alpha * u[:, rotor] + beta
    vel = np.zeros((k, 3))
    om = np.zeros((k, 3))
    rot = np.zeros((k, 3, 3))
    vel[0] = (0.1, -0.2, 0.05)
    om[0] = (0.02, 0.01, -0.03)
    q = so3.rot_to_quat(so3.euler_xyz_to_rot((10.0, -20.0, 30.0)))
    for i in range(k):
        rot[i] = so3.quat_to_rot(q)
        if i + 1 == k:
            break
        w = a @ real[i]
        vel[i + 1] = vel[i] + rot[i] @ w[:3] / m * DT
        om[i + 1] = om[i] + np.linalg.solve(j, w[3:] - np.cross(om[i], j @ om[i])) * DT
        angle = float(np.linalg.norm(om[i])) * DT
        q = so3.rot_to_quat(rot[i] @ so3.axis_angle_to_rot(om[i], angle))
    return vel, om, rot, u, a, m, j


@pytest.mark.parametrize("rotor, alpha, beta", [(0, -1.0, 0.0), (3, -1.0, 0.3), (5, -0.5, 0.0)])
def test_the_fit_recovers_a_fault_made_by_its_own_model(rotor, alpha, beta):
    vel, om, rot, u, a, m, j = _model_data(rotor, alpha, beta)
    # sensors 10x better than the paper's: the statistics scale by 100 and the
    # verdict is clear-cut
    params = RotorFaultParams(velocity_std_m_s=0.002, omega_std_rad_s=math.radians(0.1))
    hyps, null_ratio, corr = diagnose(DT, vel, om, rot, u, a, m, j, params)
    assert corr == {}
    best = max(hyps, key=lambda h: h.likelihood_ratio)
    assert best.rotor == rotor
    assert best.alpha == pytest.approx(alpha, abs=1e-8)
    assert best.beta == pytest.approx(beta, abs=1e-8)
    assert best.fit_ratio < 1e-9 * null_ratio  # no noise: the right hypothesis explains all
    # and the whole residual of "no fault" is what the fault explains
    assert best.likelihood_ratio == pytest.approx(null_ratio * (6 * 80 - 6), rel=1e-9)
    assert best.likelihood_ratio > params.threshold
    assert judge(hyps, params) == rotor


def test_no_fault_means_no_residual():
    vel, om, rot, u, a, m, j = _model_data(2, 0.0, 0.0)
    params = RotorFaultParams()
    hyps, null_ratio, _ = diagnose(DT, vel, om, rot, u, a, m, j, params)
    assert null_ratio < 1e-20
    assert judge(hyps, params) is None


def test_a_known_stuck_rotor_output_is_refitted():
    vel, om, rot, u, a, m, j = _model_data(4, -1.0, 0.35)
    applied = u.copy()
    applied[:, 4] = 0.0  # assumed output 0; really 0.35
    hyps, _, corr = diagnose(DT, vel, om, rot, applied, a, m, j, RotorFaultParams(), exclude=(4,))
    assert [h.rotor for h in hyps] == [0, 1, 2, 3, 5]
    assert corr[4] == pytest.approx(0.35, abs=1e-8)


def test_bad_parameters_are_named():
    with pytest.raises(ValueError, match="window_s"):
        RotorFaultParams(window_s=0.0)
    with pytest.raises(ValueError, match="evaluate_every"):
        RotorFaultParams(evaluate_every=0)
    with pytest.raises(ValueError, match="effectiveness"):
        RotorFaultDetector(np.zeros((5, 6)), 6.0, np.eye(3), DT)
    det = RotorFaultDetector(np.eye(6), 6.0, np.eye(3), DT)
    with pytest.raises(ValueError, match="commands must be 6"):
        det.update(0.0, np.zeros(3), np.zeros(3), np.eye(3), np.zeros(5))


def _fly(
    fault: tuple[int, str, float] | None,
    seed: int,
    duration_s: float,
    t_fault_s: float = 2.0,
    drop: bool = True,
):
    """The autopilot in MuJoCo with paper noise, flying a path with turns; a fault
    ``(rotor, mode, value)`` applied between the commands and the world from
    ``t_fault_s``; the detector fed like the agent feeds it. Returns the detector
    and the worst statistic seen before the fault."""
    v = space_cobot("r")
    module = ModuleBox()
    world = World(WorldConfig(module=module, noise=NOISE_PRESETS["paper"], seed=seed))
    world.add_robot("r", v, np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0, 0.0]))
    ap = Autopilot(
        v,
        AutopilotParams(),
        module,
        control_period_s=world.config.control_period_s,
        sensor_noise=EstimatorParams(**dataclasses.asdict(world.config.noise)),
    )
    q1 = so3.rot_to_quat(so3.euler_xyz_to_rot((0.0, 0.0, 60.0)))
    ap.goto(Goal(np.array([1.5, 1.0, 2.0]), q1))
    ap.goto(Goal(np.array([-1.0, 0.5, 1.0]), np.array([1.0, 0.0, 0.0, 0.0])), queue=True)
    noise = world.config.noise
    det = RotorFaultDetector(
        v.effectiveness(),
        v.mass.mass_kg,
        v.mass.inertia_kg_m2,
        world.config.control_period_s,
        RotorFaultParams(
            velocity_std_m_s=noise.velocity_std_m_s,
            omega_std_rad_s=math.radians(noise.omega_std_deg_s),
        ),
    )
    worst_null = 0.0
    for _ in range(int(round(duration_s / world.config.control_period_s))):
        s = world.sensors("r")
        out = ap.update(s.time_s, s.state)
        u = np.array(out.commands, dtype=float)
        d = det.update(
            s.time_s, s.state.velocity_m_s, s.state.omega_rad_s, out.estimate.rotation, u
        )
        if d is not None and (fault is None or s.time_s < t_fault_s) and d.hypotheses:
            worst_null = max(worst_null, max(h.likelihood_ratio for h in d.hypotheses))
        if drop and det.failed:
            ap.set_rotor_faults(det.failed, det.outputs)
        applied = u.copy()
        if fault is not None and s.time_s >= t_fault_s:
            i, mode, value = fault
            applied[i] = {"zero": 0.0, "stuck": value, "scale": value * u[i]}[mode]
        world.step({"r": applied})
    return det, worst_null


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_no_false_alarm_under_the_papers_noise(seed):
    det, worst = _fly(None, seed, duration_s=12.0)
    assert det.failed == ()
    # the statistic is chi-square(2) under the model: far below the threshold
    assert worst < det.params.threshold / 2


@pytest.mark.parametrize(
    "fault, seed",
    [((2, "zero", 0.0), 0), ((4, "stuck", 0.4), 1), ((5, "scale", 0.5), 2), ((2, "stuck", 0.3), 0)],
)
def test_a_failed_rotor_is_found_within_a_second(fault, seed):
    det, _ = _fly(fault, seed, duration_s=5.0)
    assert det.failed == (fault[0],)
    t_detect, _ = det.detection(fault[0])
    assert 2.0 < t_detect <= 3.0  # window 0.8 s + confirmation 0.3 s at most after onset


def test_a_stuck_rotors_push_is_estimated_after_it_is_dropped():
    det, _ = _fly((4, "stuck", 0.4), 1, duration_s=6.0)
    assert det.failed == (4,)
    assert det.outputs[4] == pytest.approx(0.4, abs=0.03)


# --------------------------------------------------------------- injection


def test_the_world_breaks_a_rotor_from_its_time_on():
    from sim.faults import RotorFault

    world = World(WorldConfig(module=ModuleBox()))
    world.add_robot("r", space_cobot("r"), np.array([0.0, 0.0, 1.0]), np.array([1.0, 0, 0, 0]))
    world.add_rotor_fault(RotorFault(0.05, "r", 2, "stuck", 0.4))
    world.add_rotor_fault(RotorFault(0.05, "r", 4, "scaled", 0.5))
    u = np.full(6, 0.2)
    seen = []
    for _ in range(10):
        world.step({"r": u})
        seen.append(world.rotor_commands("r").copy())
    # ticks before 0.05 s fly the commands; from the tick that starts at 0.05 s the rotors
    # do what they do
    np.testing.assert_allclose(seen[4], u)
    np.testing.assert_allclose(seen[5], [0.2, 0.2, 0.4, 0.2, 0.1, 0.2])
    np.testing.assert_allclose(seen[-1], [0.2, 0.2, 0.4, 0.2, 0.1, 0.2])
    with pytest.raises(ValueError, match="rotor 6 out of range 0..5"):
        world.add_rotor_fault(RotorFault(0.0, "r", 6))
    with pytest.raises(ValueError, match="unknown"):
        world.add_rotor_fault(RotorFault(0.0, "nobody", 0))
    with pytest.raises(ValueError, match="within \\[0, 1\\)"):
        RotorFault(0.0, "r", 0, "scaled", 1.5)


@pytest.mark.parametrize(
    "fault, message",
    [
        ("time_s = 1.0\nrobot = 'x'\nrotor = 0", "faults\\[0\\].robot: no robot 'x'"),
        ("time_s = 1.0\nrobot = 'a'\nrotor = 6", "faults\\[0\\].rotor: expected an index 0..5"),
        ("time_s = 1.0\nrobot = 'a'\nrotor = 1\nmode = 'melted'", "faults\\[0\\].mode"),
        ("time_s = 1.0\nrobot = 'a'\nrotor = 1\nmode = 'stuck'", "faults\\[0\\].value: missing"),
        ("time_s = 1.0\nrobot = 'a'\nrotor = 1\nmode = 'scaled'\nvalue = 1.0", "must be < 1"),
        ("time_s = -1.0\nrobot = 'a'\nrotor = 1", "faults\\[0\\].time_s: must be >= 0"),
        ("time_s = 1.0\nrobot = 'a'\nrotor = 1\nvalue = 0.3", "stuck_zero rotor takes no value"),
    ],
)
def test_a_bad_fault_is_named(fault, message):
    import tomllib

    from cobot.scenario import ScenarioError, scenario_from_table

    text = f"[[robots]]\nid = 'a'\nposition_m = [0.0, 0.0, 1.0]\n\n[[faults]]\n{fault}\n"
    with pytest.raises(ScenarioError, match=message):
        scenario_from_table(tomllib.loads(text))


def test_a_scenario_fault_reaches_the_world():
    import tomllib

    from cobot.scenario import scenario_from_table
    from sim.server import WorldSetup, build_world, world_config_of

    text = (
        "[[robots]]\nid = 'a'\nposition_m = [0.0, 0.0, 1.0]\n\n"
        "[[faults]]\ntime_s = 0.0\nrobot = 'a'\nrotor = 3\nmode = 'stuck'\nvalue = -0.25\n"
    )
    sc = scenario_from_table(tomllib.loads(text))
    world = build_world(
        WorldSetup(sc.name, world_config_of(sc, None), sc.robots, faults=sc.faults)
    )
    world.step({"a": np.zeros(6)})
    np.testing.assert_allclose(world.rotor_commands("a"), [0, 0, 0, -0.25, 0, 0])
