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


def _kinds(result) -> list[str]:
    return [str(e["kind"]) for e in result.couplings]


def _check_dock_charge(scenario, result) -> None:
    (r,) = result.robots
    assert _kinds(result) == ["coupled", "uncoupled"]
    assert any(e["kind"] == "charging_started" for e in result.battery_events)
    # It charged: the state of charge at the end is above the start, although it flew.
    assert r.final_battery_soc > scenario.robot(r.robot_id).initial_soc
    dock = result.docks["dock1"]
    assert dock["energy_stored_j"] > 0 and dock["energy_lost_j"] > 0


def _check_stack_charge(scenario, result) -> None:
    assert _kinds(result) == ["coupled"] * 3
    for r in result.robots:
        assert r.final_battery_soc > scenario.robot(r.robot_id).initial_soc, r.robot_id
    dock = result.docks["dock1"]
    assert dock["state"] == "charging"
    shares = {s["robot_id"]: s for s in dock["shares"]}
    assert {k: s["depth"] for k, s in shares.items()} == {"cobot1": 1, "cobot2": 2, "cobot3": 3}
    # Power crosses one more link at each depth: what leaves the dock is at least what
    # reaches the batteries plus the link losses, all positive.
    assert dock["energy_stored_j"] > 0 and dock["energy_lost_j"] > 0
    assert dock["energy_consumed_j"] > 0  # the docked robots' avionics run on the dock
    # energy in = stored + link losses + what the robots used, to rounding
    assert abs(dock["balance_j"]) <= 1e-9 * dock["energy_supplied_j"]
    eta = scenario.docks[0].link_efficiency
    assert dock["loss_w"] >= (1 - eta) * dock["power_w"] - 1e-9


def _check_stack_carry(scenario, result) -> None:
    # B on A's top, the stack onto the box; then the box released, B off A.
    coupled = [frozenset(e["bodies"]) for e in result.couplings if e["kind"] == "coupled"]
    uncoupled = [frozenset(e["bodies"]) for e in result.couplings if e["kind"] == "uncoupled"]
    assert coupled == [frozenset({"cobotA", "cobotB"}), frozenset({"cobotA", "box1"})]
    assert uncoupled == [frozenset({"cobotA", "box1"}), frozenset({"cobotA", "cobotB"})]


CHECKS = {
    "dock_charge": _check_dock_charge,
    "stack_charge": _check_stack_charge,
    "stack_carry": _check_stack_carry,
}


@pytest.mark.parametrize("name", EXAMPLES)
def test_example_runs_to_success(name, tmp_path, no_orphans):
    mod = importlib.import_module(f"examples.{name}")
    rec = tmp_path / f"{name}.rrd"
    result = mod.run(rerun=f"save:{rec}", log_dir=tmp_path / "logs")
    assert result.ok, result.table()
    scenario = load_scenario(Path(mod.__file__).with_suffix(".toml"))
    for r in result.robots:
        assert r.reached == len(r.goals) and r.alive_at_end
        for g in r.goals:
            tol = scenario.robot(r.robot_id).goals[g.index]
            if g.kind == "goto":
                assert g.position_error_m <= tol.tolerance_m
                assert g.attitude_error_deg <= tol.tolerance_deg
            elif g.kind == "dock":  # the two ports, on the truth, when it was judged
                assert g.position_error_m <= 0.03
    assert rec.stat().st_size > 10_000  # the observer recorded the run
    CHECKS.get(name, lambda _s, _r: None)(scenario, result)
    if len(scenario.robots) > 1 and not result.couplings:
        radius = max(envelope_radius_m(r.vehicle) for r in scenario.robots)
        safety = 2 * radius + AutopilotParams().clearance_m
        assert result.min_separation_m is not None and result.min_separation_m >= safety
