"""The paper's validation cases (Sec. VI), in-process: the figures the issue expects.

Tolerances come from the physics of each case: noise-free runs must settle to
numerical precision; equal gains give identical per-axis normalised curves
(exactly for translation, within a few percent for attitude where the inertia
is not isotropic and the gyroscopic term is uncompensated at omega_d = 0).
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from launch.validate import build_cases, run_case, run_validation, simulate

# one worker runs this module: its module-scoped fixture is built once (pytest-xdist)
pytestmark = pytest.mark.xdist_group("test_validate")

CASES = build_cases()


@pytest.fixture(scope="module")
def position_paper():
    return run_case(CASES["position"], "paper", 0)[0]


def test_position_converges_with_equal_axis_rates(position_paper):
    m = position_paper
    assert m["converged"]
    assert m["final_position_error_m"] < 1e-6
    conv = m["axis_convergence"]
    # the three normalised curves e_i(t)/e_i(0) are the same curve
    assert conv["max_curve_gap"] < 1e-9
    assert conv["spread"] < 1e-9
    assert m["overshoot"] < 0.01  # critically damped PD


def test_attitude_converges_with_equal_axis_rates():
    m, _ = run_case(CASES["attitude"], "paper", 0)
    assert m["converged"]
    assert m["final_attitude_error_deg"] < 0.01
    conv = m["axis_convergence"]
    assert conv["spread"] < 0.05  # "within a few percent"
    assert conv["max_curve_gap"] < 0.05


def test_robust_controller_also_converges_on_steps():
    for name in ("position", "attitude"):
        m, _ = run_case(CASES[name], "robust", 0)
        assert m["converged"], name
        assert m["overshoot"] < 0.25, name


def test_saturation_direction_preserving_keeps_the_line():
    m, traces = run_case(CASES["saturation"], "paper", 0)
    assert m["converged"]
    assert m["peak_abs_u"] == pytest.approx(1.0, abs=1e-9)  # it does saturate
    # Direction-preserving allocation: the path stays on the straight line
    # (mm; only the attitude loop's tiny coupling), clipping leaves it by dm.
    assert m["max_path_deviation_m"] < 0.01
    assert m["clip"]["max_path_deviation_m"] > 0.1
    assert m["clip"]["max_path_deviation_m"] > 20 * m["max_path_deviation_m"]


def test_simulation_is_deterministic_for_a_seed():
    case = CASES["waypoints"]
    short = type(case)(**{**case.__dict__, "duration_s": 3.0})
    a = simulate(short, "paper", seed=5).arrays()
    b = simulate(short, "paper", seed=5).arrays()
    c = simulate(short, "paper", seed=6).arrays()
    assert np.array_equal(a["position"], b["position"])
    assert not np.array_equal(a["position"], c["position"])


def test_cli_json_and_bad_arguments(tmp_path):
    out = tmp_path / "v.json"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "launch.cli",
            "validate",
            "--case",
            "attitude",
            "--controller",
            "paper",
            "--json",
            str(out),
            "--plots",
            str(tmp_path / "plots"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    data = json.loads(out.read_text())
    assert data["attitude"]["paper"]["converged"] is True
    assert all(w["reached"] is True for w in data["attitude"]["paper"]["waypoints"])
    assert (tmp_path / "plots" / "attitude_errors.png").stat().st_size > 10_000
    bad = subprocess.run(
        [sys.executable, "-m", "launch.cli", "validate", "--target", "1,2"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "--target" in bad.stderr and "Traceback" not in bad.stderr
    outside = subprocess.run(
        [
            sys.executable,
            "-m",
            "launch.cli",
            "validate",
            "--case",
            "position",
            "--target",
            "0,0,40",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert outside.returncode == 2 and "outside the module" in outside.stderr


def test_run_validation_api_subset():
    res = run_validation(["attitude"], ["paper"])
    assert set(res) == {"attitude"} and res["attitude"]["paper"]["converged"]


def test_waypoints_under_paper_noise_all_reached():
    m, _ = run_case(CASES["waypoints"], "paper", 0)
    assert m["converged"]
    assert m["waypoints_reached"] == 6
    for w in m["waypoints"]:
        # judged on the truth at the tick the autopilot (on its filtered estimate)
        # said "reached": within the stated 5 cm / 5 deg
        assert w["reached"] and w["position_error_m"] <= 0.05 and w["attitude_error_deg"] <= 5


def test_payload_robust_has_no_steady_error_and_settles_faster():
    paper, _ = run_case(CASES["payload"], "paper", 0)
    robust, _ = run_case(CASES["payload"], "robust", 0)
    for m in (paper, robust):
        assert m["converged"] and m["waypoints_reached"] == 3
        # no steady-state error: what is left at the end is the estimate's noise
        assert m["final_position_error_m"] < 0.01 and m["final_attitude_error_deg"] < 1.0
    tp = [w["time_to_reach_s"] for w in paper["waypoints"]]
    tr = [w["time_to_reach_s"] for w in robust["waypoints"]]
    # 1 m moves: the reference takes 4.33 s plus the 0.5 s hold, a floor nobody beats;
    # the robust controller identifies the load and meets it where the paper's lags
    floor = 4.83
    assert tr[1] <= tp[1] + 1e-9 and tr[1] < floor + 0.05
    assert tr[2] < 0.6 * tp[2] and tr[2] < floor + 0.5


def test_heavy_payload_stack_of_two_is_faster_and_both_arrive():
    """12 kg declared payload on the payload path: one robot vs a stack of two.

    The reference may use half the attainable force: with the payload below, one
    robot's pure force (zero torque about the combined centre of mass) is what the
    model says, and two robots have the 12 columns of both. The stack must reach
    the last waypoint sooner, by at least the square root of the ratio of their
    reference accelerations (the time of a rest-to-rest leg scales as a^-1/2),
    less the half-second holds which both spend alike.
    """
    from cobot.attainable import analyse
    from launch.validate import carried_body

    case = CASES["heavy"]
    m, _ = run_case(case, "paper", 0)
    assert m["converged"] and m["stack"]["converged"]
    t_single = m["waypoints"][-1]["reached_at_s"]
    t_stack = m["stack"]["waypoints"][-1]["reached_at_s"]

    single, _ = carried_body(case, "cobot")
    stack, _ = carried_body(dataclasses.replace(case, stack_size=2), "cobot")
    a1 = analyse(single.effectiveness()).F_max / single.mass.mass_kg
    a2 = analyse(stack.effectiveness()).F_max / stack.mass.mass_kg
    assert a2 > a1
    holds = sum(g.hold_s for g in case.goals)
    assert t_stack - holds < (t_single - holds) / (a2 / a1) ** 0.5 * 1.05
    assert t_stack < t_single
