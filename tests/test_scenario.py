"""Scenario and vehicle files: parsing and errors that name the field."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest

from cobot.scenario import ScenarioError, load_scenario, scenario_from_table, vehicle_from_table
from cobot.vehicle import space_cobot

GOOD = textwrap.dedent(
    """
    name = "t"
    duration_s = 10
    seed = 3
    [world]
    noise = "paper"
    [[robots]]
    id = "a"
    position_m = [0, 0, 1]
    [[robots.goals]]
    position_m = [1, 2, 4]
    attitude_deg = [0, 0, 90]
    [[robots.goals]]
    position_m = [0, 0, 1]
    at_s = 5
    [[payloads]]
    id = "ball"
    mass_kg = 6
    radius_m = 0.15
    position_m = [0, 0, 0.5]
    attach_to = "a"
    """
)


def test_good_scenario(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text(GOOD)
    s = load_scenario(p)
    assert s.name == "t" and s.seed == 3 and s.world.noise == "paper"
    r = s.robot("a")
    assert r.position_m == (0, 0, 1)
    assert r.goals[0].after == "previous" and r.goals[1].after == "time" and r.goals[1].at_s == 5
    np.testing.assert_allclose(r.goals[0].quat_wxyz, [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    assert s.payloads[0].attach_to == "a"
    assert r.vehicle.effectiveness().shape == (6, 6)


@pytest.mark.parametrize(
    "table,field",
    [
        ({"robots": [{"id": "a", "position_m": [0, 0]}]}, "robots[0].position_m"),
        ({"robots": [{"id": "a", "position_m": [0, 0, 9]}]}, "robots[0].position_m"),
        ({"robots": [{"id": "a/b", "position_m": [0, 0, 0]}]}, "robots[0].id"),
        (
            {
                "robots": [
                    {"id": "a", "position_m": [0, 0, 0]},
                    {"id": "a", "position_m": [1, 0, 0]},
                ]
            },
            "robots[1].id",
        ),
        (
            {
                "robots": [
                    {"id": "a", "position_m": [0, 0, 0], "goals": [{"position_m": [0, 0, 90]}]}
                ]
            },
            "robots[0].goals[0].position_m",
        ),
        (
            {
                "robots": [
                    {
                        "id": "a",
                        "position_m": [0, 0, 0],
                        "goals": [{"position_m": [0, 0, 0], "hold_s": -1}],
                    }
                ]
            },
            "robots[0].goals[0].hold_s",
        ),
        ({"world": {"noise": "loud"}}, "world.noise"),
        ({"world": {"physics_dt_s": 0.003, "control_period_s": 0.01}}, "world.control_period_s"),
        ({"duration_s": -1}, "duration_s"),
        ({"bogus": 1}, "bogus"),
        (
            {
                "payloads": [
                    {
                        "id": "p",
                        "mass_kg": 1,
                        "radius_m": 0.1,
                        "position_m": [0, 0, 0],
                        "attach_to": "nobody",
                    }
                ]
            },
            "payloads[0].attach_to",
        ),
        ({"robots": [{"id": "a", "position_m": [0, 0, float("nan")]}]}, "robots[0].position_m[2]"),
    ],
)
def test_errors_name_the_field(table, field):
    with pytest.raises(ScenarioError) as exc:
        scenario_from_table(table)
    assert str(exc.value).startswith(field)


def test_vehicle_table_defaults_equal_space_cobot():
    v = vehicle_from_table({})
    ref = space_cobot()
    np.testing.assert_allclose(v.effectiveness(), ref.effectiveness())
    assert v.mass == ref.mass


def test_vehicle_table_errors():
    with pytest.raises(ScenarioError, match="^phi_deg"):
        vehicle_from_table({"phi_deg": [1, 2]})
    with pytest.raises(ScenarioError, match="^spins"):
        vehicle_from_table({"spins": [1, 1, 1, 1, 1, 0]})
    with pytest.raises(ScenarioError, match="^propeller.diameter_m"):
        vehicle_from_table({"propeller": {"diameter_m": -1}})
    with pytest.raises(ScenarioError, match="^inertia_kg_m2"):
        vehicle_from_table({"inertia_kg_m2": [[1, 0, 0], [0, 1, 0], [0, 0, -1]]})
