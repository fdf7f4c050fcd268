"""Every example is importable and runs to success headless, as a user would run it.

These are the full scenarios (lockstep, so the outcome does not depend on the
machine's load): the ten-robot swap must end with every robot at its goal and
no two robots ever closer than the safety distance, checked on ground truth.
"""

from __future__ import annotations

import importlib
from pathlib import Path

import pytest

from cobot.scenario import load_scenario
from robot_agent.autopilot import AutopilotParams, envelope_radius_m

EXAMPLES = sorted(
    p.stem
    for p in Path(__file__).parents[1].joinpath("examples").glob("*.py")
    if not p.stem.startswith("_")
)


def test_every_example_has_a_scenario_and_run():
    assert {"paper_waypoints", "swap10", "showcase"} <= set(EXAMPLES)
    for name in EXAMPLES:
        mod = importlib.import_module(f"examples.{name}")
        assert callable(mod.run)
        load_scenario(Path(mod.__file__).with_suffix(".toml"))


@pytest.mark.parametrize("name", EXAMPLES)
def test_example_runs_to_success(name, tmp_path, no_orphans):
    mod = importlib.import_module(f"examples.{name}")
    rec = tmp_path / f"{name}.rrd"
    result = mod.run(rerun=f"save:{rec}", log_dir=tmp_path / "logs")
    assert result.ok, result.table()
    for r in result.robots:
        assert r.reached == len(r.goals) and r.alive_at_end
        for g in r.goals:
            spec = load_scenario(Path(mod.__file__).with_suffix(".toml")).robot(r.robot_id)
            tol = spec.goals[g.index]
            assert g.position_error_m <= tol.tolerance_m
            assert g.attitude_error_deg <= tol.tolerance_deg
    assert rec.stat().st_size > 10_000  # the observer recorded the run
    scenario = load_scenario(Path(mod.__file__).with_suffix(".toml"))
    if len(scenario.robots) > 1:
        radius = max(envelope_radius_m(r.vehicle) for r in scenario.robots)
        safety = 2 * radius + AutopilotParams().clearance_m
        assert result.min_separation_m is not None and result.min_separation_m >= safety
