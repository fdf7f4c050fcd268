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


# ---------------------------------------------------------------------------
# docks, payload ports, batteries, crew, dock/undock/hold goals
# ---------------------------------------------------------------------------

DOCKING = textwrap.dedent(
    """
    [world]
    couple_distance_m = 0.04
    battery_capacity_wh = 30
    [[robots]]
    id = "a"
    position_m = [0, 0, 1]
    initial_soc = 0.25
    [[robots.goals]]
    kind = "dock"
    target = "d1"
    port = "bottom"
    standoff_m = 0.4
    retries = 1
    [[robots.goals]]
    kind = "hold"
    hold_s = 20
    [[robots.goals]]
    kind = "undock"
    separation_m_s = 0.1
    [[robots.goals]]
    position_m = [1, 0, 2]
    [[robots]]
    id = "b"
    position_m = [2, 0, 1]
    [[robots.goals]]
    kind = "dock"
    target = "ball"
    [[payloads]]
    id = "ball"
    mass_kg = 1
    radius_m = 0.1
    position_m = [2, 0, 2]
    mass_declared = false
    port_axis = [1, 0, 0]
    port_position_m = [0.1, 0, 0]
    [[docks]]
    id = "d1"
    port_position_m = [0, 0, -0.85]
    port_axis = [0, 0, 1]
    link_efficiency = 0.9
    [[docks]]
    id = "d2"
    port_position_m = [3.85, 0, 2]
    port_axis = [-1, 0, 0]
    power_on = false
    station = false
    [[crew]]
    id = "astro"
    path = [[0, 0, 2, 2], [10, 2, 2, 2], [20, 0, 2, 2]]
    loop = true
    """
)


def test_docking_scenario():
    import tomllib

    s = scenario_from_table(tomllib.loads(DOCKING))
    a = s.robot("a")
    assert a.initial_soc == 0.25 and s.robot("b").initial_soc == 1.0
    kinds = [g.kind for g in a.goals]
    assert kinds == ["dock", "hold", "undock", "goto"]
    dock, hold, undock, goto = a.goals
    assert (dock.target, dock.port, dock.target_port, dock.standoff_m, dock.retries) == (
        "d1",
        "bottom",
        None,
        0.4,
        1,
    )
    assert dock.position_m is None and dock.approach_speed_m_s is None
    assert hold.hold_s == 20 and undock.separation_m_s == 0.1 and undock.target is None
    assert goto.position_m == (1, 0, 2)
    d1, d2 = s.docks
    assert (d1.rated_power_w, d1.link_efficiency, d1.power_on, d1.station) == (100, 0.9, True, True)
    assert (d2.power_on, d2.station, d2.port.name, d2.port.axis) == (
        False,
        False,
        "dock",
        (-1, 0, 0),
    )
    ball = s.payload("ball")
    assert not ball.mass_declared and ball.port.name == "grip" and ball.port.axis == (1, 0, 0)
    assert s.world.sim_options() == {"couple_distance_m": 0.04, "battery_capacity_wh": 30}
    assert [s.body_kind(x) for x in ("a", "ball", "d1", "astro", "zz")] == [
        "robot",
        "payload",
        "dock",
        "crew",
        None,
    ]


def test_payload_port_defaults_to_the_top_of_the_sphere():
    s = scenario_from_table(
        {"payloads": [{"id": "p", "mass_kg": 1, "radius_m": 0.2, "position_m": [0, 0, 1]}]}
    )
    p = s.payloads[0]
    assert p.mass_declared and p.port.position_m == (0, 0, 0.2) and p.port.axis == (0, 0, 1)


def test_crew_path_is_piecewise_linear():
    import tomllib

    c = scenario_from_table(tomllib.loads(DOCKING)).crew[0]
    assert c.radius_m == 0.25
    np.testing.assert_allclose(c.position_at(5.0), (1, 2, 2))
    np.testing.assert_allclose(c.position_at(15.0), (1, 2, 2))
    np.testing.assert_allclose(c.position_at(25.0), (1, 2, 2))  # looped
    np.testing.assert_allclose(c.velocity_at(5.0), (0.2, 0, 0))
    np.testing.assert_allclose(c.velocity_at(15.0), (-0.2, 0, 0))
    once = scenario_from_table({"crew": [{"id": "c", "path": [[1, 0, 0, 1], [3, 0, 0, 3]]}]}).crew[
        0
    ]
    assert once.position_at(0.0) == (0, 0, 1) and once.position_at(9.0) == (0, 0, 3)
    assert once.velocity_at(9.0) == (0, 0, 0)


def _dock_table(**kw):
    d = {"id": "d", "port_position_m": [0, 0, -0.85], "port_axis": [0, 0, 1]} | kw
    return {"docks": [d]}


def _robot_goals(*goals, **extra):
    return {
        "robots": [{"id": "a", "position_m": [0, 0, 1], "goals": list(goals)}],
        **extra,
    }


@pytest.mark.parametrize(
    "table,field",
    [
        (_dock_table(port_axis=[0, 0, 0]), "docks[0].port_axis"),
        (_dock_table(port_axis=[0, 0, 2]), "docks[0].port_axis"),
        (_dock_table(port_axis=[0, 0, -1]), "docks[0].port_position_m"),  # points at the wall
        (_dock_table(port_position_m=[0, 0, -1.5]), "docks[0].port_position_m"),  # outside
        (_dock_table(port_position_m=[3.9, 0, 2]), "docks[0].port_position_m"),  # no room in y? x
        (_dock_table(link_efficiency=0), "docks[0].link_efficiency"),
        (_dock_table(link_efficiency=1.1), "docks[0].link_efficiency"),
        (_dock_table(rated_power_w=-1), "docks[0].rated_power_w"),
        (_dock_table(power_on="yes"), "docks[0].power_on"),
        (_dock_table(colour="red"), "docks[0].colour"),
        ({"docks": [{"id": "d", "port_axis": [0, 0, 1]}]}, "docks[0].port_position_m"),
        (
            {
                "robots": [{"id": "d", "position_m": [0, 0, 1]}],
                **_dock_table(),
            },
            "docks[0].id",
        ),
        (
            {"robots": [{"id": "a", "position_m": [0, 0, 1], "initial_soc": 1.5}]},
            "robots[0].initial_soc",
        ),
        (
            {
                "payloads": [
                    {
                        "id": "p",
                        "mass_kg": 1,
                        "radius_m": 0.1,
                        "position_m": [0, 0, 1],
                        "port_axis": [0, 1, 1],
                    }
                ]
            },
            "payloads[0].port_axis",
        ),
        (
            {
                "payloads": [
                    {
                        "id": "p",
                        "mass_kg": 1,
                        "radius_m": 0.1,
                        "position_m": [0, 0, 1],
                        "mass_declared": 0,
                    }
                ]
            },
            "payloads[0].mass_declared",
        ),
        (_robot_goals({"kind": "fly"}), "robots[0].goals[0].kind"),
        (_robot_goals({"kind": "dock"}), "robots[0].goals[0].target"),
        (_robot_goals({"kind": "dock", "target": "nobody"}), "robots[0].goals[0].target"),
        (_robot_goals({"kind": "dock", "target": "a"}), "robots[0].goals[0].target"),
        (_robot_goals({"kind": "undock", "target": "nobody"}), "robots[0].goals[0].target"),
        (
            _robot_goals({"kind": "dock", "target": "d", "target_port": "top"}, **_dock_table()),
            "robots[0].goals[0].target_port",
        ),
        (
            _robot_goals({"kind": "dock", "target": "d", "port": "side"}, **_dock_table()),
            "robots[0].goals[0].port",
        ),
        (
            _robot_goals({"kind": "dock", "target": "d", "retries": 1.5}, **_dock_table()),
            "robots[0].goals[0].retries",
        ),
        (
            _robot_goals({"kind": "dock", "target": "d", "standoff_m": 0}, **_dock_table()),
            "robots[0].goals[0].standoff_m",
        ),
        (
            _robot_goals({"kind": "dock", "target": "d", "position_m": [0, 0, 1]}, **_dock_table()),
            "robots[0].goals[0].position_m",
        ),
        (
            _robot_goals({"kind": "undock", "separation_m_s": 2}),
            "robots[0].goals[0].separation_m_s",
        ),
        (_robot_goals({"kind": "hold"}), "robots[0].goals[0].hold_s"),
        (_robot_goals({"kind": "goto"}), "robots[0].goals[0].position_m"),
        ({"crew": [{"id": "c", "path": []}]}, "crew[0].path"),
        ({"crew": [{"id": "c", "path": [[0, 0, 0, 1], [0, 0, 0, 2]]}]}, "crew[0].path[1]"),
        ({"crew": [{"id": "c", "path": [[0, 0, 0, 9]]}]}, "crew[0].path[0]"),
        ({"crew": [{"id": "c", "path": [[0, 0, 0]]}]}, "crew[0].path[0]"),
        ({"crew": [{"id": "c", "path": [[0, 0, 0, 1]], "loop": 1}]}, "crew[0].loop"),
        ({"world": {"couple_angle_deg": 0}}, "world.couple_angle_deg"),
        ({"world": {"motor_efficiency": 1.5}}, "world.motor_efficiency"),
        ({"world": {"charge_efficiency": 0}}, "world.charge_efficiency"),
        ({"world": {"contact_gap_s": -1}}, "world.contact_gap_s"),
        ({"docks": {"id": "d"}}, "docks"),
    ],
)
def test_docking_errors_name_the_field(table, field):
    with pytest.raises(ScenarioError) as exc:
        scenario_from_table(table)
    assert str(exc.value).startswith(field + ":"), str(exc.value)


def test_dock_leaves_room_for_the_largest_robot():
    # the paper's robot: envelope 0.252 m, height 0.28 m: its centre 0.14 m above the port
    # must be 0.252 m from the wall, so the port at least 0.112 m
    ok = scenario_from_table(_dock_table(port_position_m=[0, 0, -0.85]))
    assert ok.docks[0].port_position_m == (0, 0, -0.85)
    with pytest.raises(ScenarioError, match=r"^docks\[0\].port_position_m: the default robot"):
        scenario_from_table(_dock_table(port_position_m=[0, 0, -0.9]))
    with pytest.raises(ScenarioError, match=r"^docks\[0\].port_position_m: robot 'big'"):
        scenario_from_table(
            {
                "robots": [
                    {"id": "big", "position_m": [0, 0, 1], "vehicle": {"radius_m": 0.5}},
                ],
                **_dock_table(port_position_m=[0, 0, -0.85]),
            }
        )


def test_after_another_robots_goal(tmp_path):
    base = """
[[robots]]
id = "a"
position_m = [0.0, 0.0, 1.0]
[[robots.goals]]
position_m = [0.0, 0.0, 2.0]
[[robots]]
id = "b"
position_m = [2.0, 0.0, 1.0]
[[robots.goals]]
position_m = [2.0, 0.0, 2.0]
after = "{after}"
"""
    p = tmp_path / "s.toml"
    p.write_text(base.replace("{after}", "a:1"))
    s = load_scenario(p)
    assert s.robot("b").goals[0].wait_for == ("a", 1)
    assert s.robot("b").goals[0].after == "previous"
    for bad, msg in (
        ("a:2", "robot 'a' has 1 goals, not 2"),
        ("c:1", "unknown robot 'c'"),
        ("b:1", "is this robot"),
        ("a:0", "must be"),
        ("later", "must be"),
    ):
        p.write_text(base.replace("{after}", bad))
        with pytest.raises(ScenarioError, match=r"robots\[1\]\.goals\[0\]\.after: .*" + msg):
            load_scenario(p)


def test_one_crew_path_for_the_scenario_and_the_simulator():
    """cobot.path.path_state's boundaries, and CrewSpec and the World give its values."""
    from cobot.path import path_state
    from sim.world import World

    times, points = (1.0, 3.0, 5.0), ((0.0, 0.0, 1.0), (2.0, 0.0, 1.0), (2.0, 4.0, 1.0))
    at = [path_state(times, points, False, t) for t in (0.5, 1.0, 2.0, 3.0, 5.0, 9.0)]
    assert at[0] == ((0.0, 0.0, 1.0), (0.0, 0.0, 0.0))  # before the first time: at rest
    assert at[1] == ((0.0, 0.0, 1.0), (1.0, 0.0, 0.0))  # at it: moving off already
    assert at[2] == ((1.0, 0.0, 1.0), (1.0, 0.0, 0.0))
    assert at[3] == ((2.0, 0.0, 1.0), (0.0, 2.0, 0.0))  # a waypoint: the next segment's slope
    assert at[4] == at[5] == ((2.0, 4.0, 1.0), (0.0, 0.0, 0.0))  # the end: at rest
    ring = (0.0, 1.0, 2.0), ((0.0, 0.0, 1.0), (1.0, 0.0, 1.0), (0.0, 0.0, 1.0))
    assert path_state(*ring, True, 2.0) == ((0.0, 0.0, 1.0), (1.0, 0.0, 0.0))  # next lap
    assert path_state(*ring, True, 3.5) == ((0.5, 0.0, 1.0), (-1.0, 0.0, 0.0))
    assert path_state(*ring, False, 2.0) == ((0.0, 0.0, 1.0), (0.0, 0.0, 0.0))
    assert path_state((1.0,), ((1.0, 2.0, 3.0),), True, 5.0) == ((1.0, 2.0, 3.0), (0.0, 0.0, 0.0))
    spec = scenario_from_table(
        {"crew": [{"id": "c", "path": [[0, 0, 0, 1], [1, 1, 0, 1], [2, 0, 0, 1]], "loop": True}]}
    ).crew[0]
    world = World()
    world.add_crew("c", spec.radius_m, spec.path, spec.loop)
    for _ in range(100):  # 70 ticks of 10 ms apart: three laps and a half
        truth = world.truth("c")
        assert tuple(truth.position_m) == spec.position_at(world.time_s)
        assert tuple(truth.velocity_m_s) == spec.velocity_at(world.time_s)
        world.step(n_periods=7)
