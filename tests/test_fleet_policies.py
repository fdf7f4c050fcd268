"""fleet.policies (pure) and the long-day model of benchmarks/long_day.py."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

from cobot.energy import Capability, EnergyModel, Leg
from cobot.scenario import load_scenario
from cobot.vehicle import space_cobot
from fleet import policies
from fleet.charging import DockEnergy, FleetSnapshot, RobotEnergy

ROOT = Path(__file__).resolve().parents[1]
CAP = Capability.of(space_cobot("r"))
EN = EnergyModel(capacity_wh=2.0)


def _snap(*robots: RobotEnergy, holder: str | None = None) -> FleetSnapshot:
    docks = (
        DockEnergy("dock1", (-3.0, -2.0, 0.0), 150.0, True, holder),
        DockEnergy("dock2", (3.0, 2.0, 0.0), 150.0, True),
    )
    return FleetSnapshot(0.0, robots, docks)


def _r(rid: str, at: tuple, soc: float, mode: str = "idle") -> RobotEnergy:
    return RobotEnergy(rid, at, soc, CAP, EN, mode)


def test_fleet_assign_takes_the_earliest_finish_it_can_afford() -> None:
    near = _r("a", (0.0, 0.0, 1.0), 0.9)
    far = _r("b", (3.0, 0.0, 1.0), 0.9)
    goal = (0.5, 0.0, 1.0)
    offers = {r: policies.Offer(r, (Leg(goal),), 0.0, goal) for r in ("a", "b")}
    assert policies.fleet_assign(_snap(near, far), offers) == "a"
    # a near robot too low to do it and still reach a dock: the far one
    low = _r("a", (0.0, 0.0, 1.0), 0.08)
    assert policies.fleet_assign(_snap(low, far), offers) == "b"
    assert policies.fleet_assign(_snap(low), {"a": offers["a"]}) is None
    # the baseline takes the nearest idle robot above its fixed threshold
    assert policies.nearest_idle_assign(_snap(near, far), offers) == "a"
    assert policies.nearest_idle_assign(_snap(_r("a", (0, 0, 1), 0.29), far), offers) == "b"


def test_charge_orders() -> None:
    low = _r("a", (-2.5, -2.0, 0.0), 0.2)
    ok = _r("b", (0.0, 0.0, 1.0), 0.9)
    # baseline: under 0.3 to the nearest dock nobody holds
    assert policies.threshold_charge(_snap(low, ok)) == (policies.ChargeOrder("a", "dock1"),)
    assert policies.threshold_charge(_snap(low, ok, holder="x")) == (
        policies.ChargeOrder("a", "dock2"),
    )
    # the fleet: its plan's slot, with the level's priority
    (order,) = policies.fleet_charge(_snap(low, ok))
    assert order.robot_id == "a" and order.dock_id == "dock1" and order.priority >= 500
    assert policies.fleet_charge(_snap(ok)) == ()


def _model():  # type: ignore[no-untyped-def]
    spec = importlib.util.spec_from_file_location("long_day_bench", ROOT / "benchmarks/long_day.py")
    mod = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
    sys.modules["long_day_bench"] = mod
    spec.loader.exec_module(mod)  # type: ignore[union-attr]
    return mod


@pytest.mark.timeout(120)
def test_the_day_model_reproduces_the_issue_and_the_fleet_avoids_it() -> None:
    """20 minutes of the long day in the benchmark's model: the baseline (robots hold
    where they undock, fixed 120 s standoff timeout, charge below 0.3) empties a
    battery, as issue 11's run did; the fleet's policies do every task with none."""
    bench = _model()
    path = ROOT / "examples" / "long_day.toml"
    s = load_scenario(path)
    fleet = bench.DayModel(s, path, policies.FLEET, 1 / 3).run(1 / 3 * 3600 + 600)
    base = bench.DayModel(s, path, policies.BASELINE, 1 / 3).run(1 / 3 * 3600 + 600)
    assert fleet.emptied == () and fleet.charge_failed == () and not fleet.not_done
    assert fleet.lowest_soc is not None and fleet.lowest_soc > 0.05
    assert base.emptied and base.client_done < fleet.client_done


def test_the_real_days_scenario_copies_name_the_policy_and_cut_the_stream(tmp_path) -> None:
    """benchmarks/long_day.py --mode processes runs copies of the scenario: [fleet]
    policy set, arrivals cut to the hours asked, the run that long after them."""
    bench = _model()
    path = ROOT / "examples" / "long_day.toml"
    s = load_scenario(path)
    for pol in ("fleet", "baseline"):
        c = load_scenario(bench.scenario_copy(path, pol, 0.05, 120.0, tmp_path))
        assert c.fleet.policy == pol and c.fleet.argv()[-2:] == ["--policy", pol]
        assert c.traffic.end_s == pytest.approx(s.traffic.start_s + 180.0)
        assert c.duration_s == pytest.approx(c.traffic.end_s + 120.0)
        assert c.robots == s.robots and c.docks == s.docks and c.fleet.charge_below == 0.3
    with pytest.raises(Exception, match="fleet.policy"):
        (tmp_path / "bad.toml").write_text(
            path.read_text().replace("[fleet]", '[fleet]\npolicy = "x"')
        )
        load_scenario(tmp_path / "bad.toml")
