"""Every example is importable and runs to success headless, as a user would run it.

These are the full scenarios (lockstep, so the outcome does not depend on the
machine's load): the ten-robot swap must end with every robot at its goal and
no two robots ever closer than the safety distance, checked on ground truth.
"""

from __future__ import annotations

import importlib
from pathlib import Path

import numpy as np
import pytest
from rrd_read import column, read_rrd

from cobot.scenario import load_scenario
from robot_agent.autopilot import AutopilotParams, envelope_radius_m

_DIR = Path(__file__).parents[1].joinpath("examples")
#: Example scripts that are not scenarios (they talk to a running fleet).
SCRIPTS = ("dispatch",)
EXAMPLES = sorted(
    p.stem for p in _DIR.glob("*.py") if not p.stem.startswith("_") and p.stem not in SCRIPTS
)


def test_every_example_has_a_scenario_and_run():
    assert {"paper_waypoints", "swap10", "showcase"} <= set(EXAMPLES)
    assert {"transport", "telepresence", "busy_day"} <= set(EXAMPLES)
    for name in EXAMPLES:
        mod = importlib.import_module(f"examples.{name}")
        assert callable(mod.run)
        load_scenario(Path(mod.__file__).with_suffix(".toml"))
    for name in SCRIPTS:  # importable, with a main(argv); run in tests/test_fleet_e2e.py
        mod = importlib.import_module(f"examples.{name}")
        assert callable(mod.main) and not _DIR.joinpath(f"{name}.toml").exists()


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


def _check_fleet(scenario, result) -> None:
    """Every task done; goto, transport and telepresence poses within tolerance on
    the ground truth (the launcher judged them); the figures are there."""
    f = result.fleet
    assert f is not None and f.total == len(scenario.tasks) and f.done == f.total, result.table()
    for t in f.tasks:
        assert t.state == "done" and t.judged is not False, t
        if t.kind in ("goto", "transport", "telepresence"):
            entry = scenario.tasks[t.index] if t.index is not None else None
            tol_m, tol_deg = entry.tolerances() if entry is not None else (0.05, 5.0)
            assert t.judged and t.position_error_m <= tol_m, t
            if t.attitude_error_deg is not None:
                assert t.attitude_error_deg <= tol_deg, t
        assert t.wait_s is not None and t.wait_s >= 0 and t.latency_s >= 0
    assert f.time_to_finish_s is not None and f.time_to_finish_s <= result.sim_time_s + 1e-6
    assert f.energy_used_j > 0 and f.battery_drawn_j > 0
    assert f.energy_used_j == f.battery_drawn_j + f.dock_consumed_j


def _check_transport(scenario, result) -> None:
    (t,) = result.fleet.tasks
    assert t.position_error_m < 0.05  # the box's centre at its destination (truth)
    assert _kinds(result) == ["coupled", "uncoupled"]
    assert all("box1" in e["bodies"] for e in result.couplings)


def _check_telepresence(scenario, result) -> None:
    (t,) = result.fleet.tasks
    # At the end 1.2 m from the astronaut, facing them: they stopped about 9 s before
    # the call ended, and the last re-aim is at most track_moved_m (0.1 m) from where
    # they stopped (about 5 deg at 1.2 m), plus the estimate's error.
    assert t.position_error_m < 0.15 and t.attitude_error_deg < 10.0, t
    # While it tracked them (5 cm/s), each re-aim is aimed where they will be when the
    # robot gets there, so they drift at most track_moved_m + 5 cm/s x track_every_s
    # = 12.5 cm off its aim before the next: 6 deg at 1.2 m (+ attitude control and
    # noise: 10), and the standoff error is the part of that along the line of sight
    # (about half here, as the robot trails round them; 0.043-0.061 m in 5 runs) plus
    # control. Without the prediction the robot also lags by 5 cm/s x the ~1.4 s of
    # each re-aim's flight: 0.078-0.091 m in 5 runs. The bound, 0.1 m, leaves room for
    # run-to-run spread (the fleet re-aims on status arrivals); what the prediction
    # aims at is checked exactly with stand-ins in tests/test_fleet_manager.py.
    assert t.track_worst_m < 0.1 and t.track_worst_deg < 10.0, t


def _check_busy_day(scenario, result) -> None:
    f = result.fleet
    assert f.total == 20 and f.done == 20
    # the summary's robot table (no scenario goals): what each robot did for the fleet
    table = result.table().splitlines()
    head = next(i for i, ln in enumerate(table) if ln.split()[:3] == ["robot", "tasks", "done"])
    rows = [ln.split() for ln in table[head + 1 : head + 1 + len(scenario.robots)]]
    assert [r[0] for r in rows] == [r.id for r in scenario.robots]
    assert sum(int(r[1]) for r in rows) == f.done + f.fleet_tasks_done
    # cobot1 and cobot2 start under [fleet] charge_below: the manager sent them to charge
    own = [t for t in f.tasks if t.source == "battery"]
    assert {t.robot_id for t in own} >= {"cobot1", "cobot2"} and all(t.state == "done" for t in own)
    started = {e["bodies"][0] for e in result.battery_events if e["kind"] == "charging_started"}
    assert {"cobot1", "cobot2"} <= started
    for rid in ("cobot1", "cobot2"):
        soc0, soc1 = f.socs[rid]
        assert soc1 > scenario.fleet.charge_below > soc0, (rid, soc0, soc1)
    # every scenario task went to a robot that was not charging then, once
    assert all(len(t.robots) == 1 for t in f.tasks), [t.robots for t in f.tasks]
    assert f.charged_j > 0 and not [
        e for e in result.battery_events if e["kind"] == "battery_empty"
    ]
    print("\n".join(f.lines()[:3]))  # the day's figures, in the test log


def _check_planar_recording(scenario, rec: Path) -> None:
    temporal, static = read_rrd(rec)
    assert "/world/table" in static
    for r in scenario.robots:
        _, rows = column(temporal[f"/world/robots/{r.id}"], "Transform3D:translation")
        z = np.array([np.ravel(x)[2] for x in rows])
        assert np.abs(z - r.position_m[2]).max() < 1e-6  # floating at its bearing's height


def _check_planar_carry(scenario, result) -> None:
    assert scenario.world.planar
    assert _kinds(result) == ["coupled"] * 3  # b-puck, a-b, a-dock
    assert {e["kind"] for e in result.battery_events} >= {"charging_started"}
    dock = result.docks["dock1"]
    assert dock["state"] == "charging" and dock["energy_stored_j"] > 0
    assert abs(dock["balance_j"]) <= 1e-9 * dock["energy_supplied_j"]


def _check_planar_fleet(scenario, result) -> None:
    assert scenario.world.planar
    assert [t.kind for t in result.fleet.tasks] == ["transport", "goto"]
    assert result.fleet.tasks[0].position_error_m < 0.10  # the puck at its destination
    assert _kinds(result) == ["coupled", "uncoupled"]


CHECKS = {
    "planar_fleet": _check_planar_fleet,
    "planar_carry": _check_planar_carry,
    "dock_charge": _check_dock_charge,
    "stack_charge": _check_stack_charge,
    "stack_carry": _check_stack_carry,
    "transport": _check_transport,
    "telepresence": _check_telepresence,
    "busy_day": _check_busy_day,
}


#: Examples too long for the suite (two hours of sim time; fifty robots): `pytest -m slow`.
SLOW = ("long_day", "crowd50")


@pytest.mark.parametrize(
    "name", [pytest.param(n, marks=pytest.mark.slow) if n in SLOW else n for n in EXAMPLES]
)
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
    if scenario.world.planar:  # the table drawn, the bodies at its height
        _check_planar_recording(scenario, rec)
    if scenario.uses_fleet:
        _check_fleet(scenario, result)
    CHECKS.get(name, lambda _s, _r: None)(scenario, result)
    if len(scenario.robots) > 1 and not result.couplings:
        radius = max(envelope_radius_m(r.vehicle) for r in scenario.robots)
        safety = 2 * radius + AutopilotParams().clearance_m
        assert result.min_separation_m is not None and result.min_separation_m >= safety


def test_long_day_smoke(tmp_path, no_orphans):
    """The long day's first 46 s headless: its stream's first task (a transport at
    41 s) is submitted by the launcher like a scripted one, the day's figures are
    there, and no battery empties while cobot1 and cobot2 (under charge_below at the
    start) charge. The whole day is the slow example run and benchmarks/long_day.py."""
    from examples.long_day import run

    result = run(duration_s=46.0, log_dir=tmp_path / "logs")
    f = result.fleet
    assert f is not None and f.day is not None, result.table()
    first = [t for t in f.tasks if t.request_id == "traffic-11-0"]
    assert len(first) == 1 and first[0].kind == "transport" and first[0].state != "rejected"
    # the manager stamps its own sim time on receipt: at or a little after 41.1 s
    assert first[0].submit_s is not None and 41.0 <= first[0].submit_s <= 46.0
    assert f.day.emptied == () and f.day.lowest_soc is not None and f.day.lowest_soc > 0.1
    assert not [e for e in result.battery_events if e["kind"] == "battery_empty"]
    assert any(ln.startswith("day: ") for ln in f.lines())
