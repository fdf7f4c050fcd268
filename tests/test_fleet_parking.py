"""Dock approaches, parking spots and the [[parking]] / [traffic] tables (pure, analytic)."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from cobot.scenario import ModuleBox, ParkingSpec, ScenarioError, load_scenario, read_toml
from cobot.scenario import scenario_from_table as from_table
from fleet import parking
from fleet.plan import DockState

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
H = 0.28  # Space CoBot height, m
ENV = 0.5 * math.hypot(2 * 0.21, H)  # its envelope radius, 0.2524 m
DOCK = DockState("dock1", (0.0, 0.0, -0.7), (0.0, 0.0, 1.0), alive=True)


def test_approach_volume_is_the_docking_corridor() -> None:
    a = parking.approach_volume(DOCK)
    # docked centre: the bottom port (h/2 below the centre) on the port point
    assert a.inner_m == pytest.approx((0.0, 0.0, -0.7 + H / 2), abs=1e-12)
    assert a.standoff_m == pytest.approx((0.0, 0.0, -0.7 + H / 2 + 0.5), abs=1e-12)
    assert a.outer_m == pytest.approx((0.0, 0.0, -0.7 + H / 2 + 0.5 + 0.3), abs=1e-12)
    assert a.radius_m == pytest.approx(ENV + 0.1, abs=1e-12)
    reach = a.radius_m + ENV  # a robot centre closer than this to the axis intrudes
    assert a.intrudes((reach - 1e-6, 0.0, -0.3), ENV)
    assert not a.intrudes((reach + 1e-6, 0.0, -0.3), ENV)
    top = a.outer_m[2]
    assert a.intrudes((0.0, 0.0, top + reach - 1e-6), ENV)  # the end cap
    assert not a.intrudes((0.0, 0.0, top + reach + 1e-6), ENV)
    assert a.clearance_m((1.0, 0.0, -0.3), ENV) == pytest.approx(1.0 - reach, abs=1e-12)


def test_the_issue_robot_holding_at_the_port_intrudes() -> None:
    """cobot2 idle 0.17 m from dock1's port (issue 11): inside, and the intrusion
    names it unless it holds the reservation."""
    vols = parking.approach_volumes([DOCK])
    at = (0.0, 0.0, -0.7 + 0.17)
    robots = {"cobot2": (at, ENV), "cobot1": ((2.0, 0.0, 1.0), ENV)}
    got = parking.intrusions(robots, vols, {"dock1": "cobot4"})
    assert [(i.robot_id, i.dock_id, i.holder) for i in got] == [("cobot2", "dock1", "cobot4")]
    assert got[0].depth_m == pytest.approx(vols[0].radius_m + ENV, abs=1e-9)  # on the axis
    assert parking.intrusions(robots, vols, {"dock1": "cobot2"}) == ()
    assert parking.approaches_hit(at, vols, ENV) == ("dock1",)


def test_segment_distance() -> None:
    assert parking.segment_distance_m((1, 1, 0), (0, 0, 0), (2, 0, 0)) == pytest.approx(1.0)
    assert parking.segment_distance_m((3, 0, 0), (0, 0, 0), (2, 0, 0)) == pytest.approx(1.0)
    assert parking.segment_distance_m((0, 4, 0), (1, 1, 1), (1, 1, 1)) == pytest.approx(
        math.sqrt(1 + 9 + 1)
    )


def _busy_docks() -> list[DockState]:
    return [
        DockState("dock1", (-3.0, -2.0, -0.7), (0.0, 0.0, 1.0), alive=True),
        DockState("dock2", (3.0, 2.0, -0.7), (0.0, 0.0, 1.0), alive=True),
    ]


def test_derived_spots_clear_of_walls_approaches_and_each_other() -> None:
    module = ModuleBox()
    vols = parking.approach_volumes(_busy_docks())
    spots = parking.derived_spots(module, vols, ENV, 0.1)
    pitch = 2 * ENV + 0.1
    assert len(spots) >= 10  # room for far more than the busy day's five robots
    lo = np.asarray(module.min_m) + ENV + 0.1
    hi = np.asarray(module.max_m) - ENV - 0.1
    for s in spots:
        p = np.asarray(s.position_m)
        assert np.all(p >= lo - 1e-9) and np.all(p <= hi + 1e-9)
        assert min(np.min(p - lo), np.min(hi - p)) < pitch  # near a wall
        for a in vols:
            assert a.clearance_m(p, ENV + 0.1) >= 0.0
    for a, b in itertools.combinations(spots, 2):
        assert math.dist(a.position_m, b.position_m) >= pitch - 1e-9
    walls = [
        min(np.min(np.asarray(s.position_m) - lo), np.min(hi - np.asarray(s.position_m)))
        for s in spots
    ]
    assert all(b >= a - 1e-9 for a, b in itertools.pairwise(walls))  # nearest a wall first
    assert [s.spot_id for s in spots[:2]] == ["auto1", "auto2"]
    assert parking.derived_spots(ModuleBox((0, 0, 0), (0.5, 0.5, 0.5)), vols, ENV) == ()


def test_choose_spot_nearest_free() -> None:
    spots = (
        parking.ParkingSpot("a", (0.0, 0.0, 0.0)),
        parking.ParkingSpot("b", (2.0, 0.0, 0.0)),
        parking.ParkingSpot("c", (5.0, 0.0, 0.0)),
    )
    vols: tuple[parking.ApproachVolume, ...] = ()
    pick = parking.choose_spot("r1", (0.4, 0, 0), spots, {}, {}, vols, ENV)
    assert pick is not None and pick.spot.spot_id == "a"
    assert pick.distance_m == pytest.approx(0.4)
    # a claimed by another robot, then b occupied by another robot's centre
    pick = parking.choose_spot("r1", (0.4, 0, 0), spots, {"a": "r2"}, {}, vols, ENV)
    assert pick is not None and pick.spot.spot_id == "b"
    pick = parking.choose_spot(
        "r1", (0.4, 0, 0), spots, {"a": "r2"}, {"r3": (2.1, 0.0, 0.0)}, vols, ENV
    )
    assert pick is not None and pick.spot.spot_id == "c"
    # its own claim is fine; a spot inside an approach never
    pick = parking.choose_spot("r2", (0.4, 0, 0), spots, {"a": "r2"}, {}, vols, ENV)
    assert pick is not None and pick.spot.spot_id == "a"
    dock = DockState("d", (0.0, 0.0, -0.5), (0.0, 0.0, 1.0))
    pick = parking.choose_spot(
        "r1", (0.4, 0, 0), spots, {}, {}, parking.approach_volumes([dock]), ENV
    )
    assert pick is not None and pick.spot.spot_id == "b"
    assert parking.choose_spot("r1", (0, 0, 0), spots[:1], {"a": "x"}, {}, vols, ENV) is None


def test_declared_spot_in_an_approach_is_named() -> None:
    vols = parking.approach_volumes(_busy_docks())
    ok = ParkingSpec("p1", (0.0, 0.0, 3.0))
    bad = ParkingSpec("p2", (3.0, 2.0, -0.2))
    assert parking.declared_spots([ok], vols, ENV)[0].spot_id == "p1"
    with pytest.raises(ValueError, match=r"parking\[1\]\.position_m: .* dock 'dock2'"):
        parking.declared_spots([ok, bad], vols, ENV)
    got = parking.spots_for(ModuleBox(), _busy_docks(), (), ENV)
    assert got and all(s.derived for s in got)


def _table() -> dict:
    t = read_toml(EXAMPLES / "busy_day.toml", "scenario")
    t.pop("tasks")
    return t


@pytest.mark.parametrize(
    ("patch", "match"),
    [
        ({"parking": [{"position_m": [0, 0]}]}, r"parking\[0\]\.position_m: expected 3"),
        ({"parking": [{"position_m": [0, 0, 9]}]}, r"parking\[0\]\.position_m: .* outside"),
        (
            {"parking": [{"position_m": [0, 0, 3]}, {"position_m": [0.3, 0, 3]}]},
            r"parking\[1\]\.position_m: 0\.30 m from parking\[0\]",
        ),
        ({"parking": [{"position_m": [0, 0, 3], "colour": 1}]}, r"parking\[0\]\.colour: unknown"),
        ({"traffic": {"end_s": 10, "mix": {"goto": 1}}}, r"traffic\.rate_per_h: missing"),
        ({"traffic": {"rate_per_h": 5, "mix": {"goto": 1}}}, r"traffic\.end_s: missing"),
        (
            {"traffic": {"rate_per_h": 5, "end_s": 5, "start_s": 9, "mix": {"goto": 1}}},
            r"traffic\.end_s: must be > 9",
        ),
        ({"traffic": {"rate_per_h": 5, "end_s": 9, "mix": {"dock": 1}}}, r"traffic\.mix\.dock"),
        ({"traffic": {"rate_per_h": 5, "end_s": 9, "mix": {"goto": 0}}}, r"traffic\.mix: the"),
        (
            {"traffic": {"rate_per_h": 5, "end_s": 9, "mix": {"goto": 1}, "hold": {}}},
            r"traffic\.hold: parameters for a kind the mix does not draw",
        ),
        (
            {
                "traffic": {
                    "rate_per_h": 5,
                    "end_s": 9,
                    "mix": {"telepresence": 1},
                    "telepresence": {"targets": ["nobody"]},
                }
            },
            r"traffic\.telepresence\.targets\[0\]: unknown crew 'nobody'",
        ),
        (
            {
                "traffic": {
                    "rate_per_h": 5,
                    "end_s": 9,
                    "mix": {"hold": 1},
                    "hold": {"duration_s": [5, 2]},
                }
            },
            r"traffic\.hold\.duration_s: expected \[min, max\]",
        ),
        (
            {"traffic": {"rate_per_h": 5, "end_s": 9, "mix": {"goto": 1}, "seed": -1}},
            r"traffic\.seed",
        ),
        (
            {"traffic": {"rate_per_h": 5, "end_s": 9, "mix": {"goto": 1}, "goto": {"speed": 1}}},
            r"traffic\.goto\.speed: unknown field",
        ),
    ],
)
def test_parking_and_traffic_errors_name_the_key(patch: dict, match: str) -> None:
    t = _table()
    t.update(patch)
    with pytest.raises(ScenarioError, match=match):
        from_table(t)


def test_traffic_defaults_and_fleet() -> None:
    t = _table()
    t.pop("fleet")
    t["traffic"] = {
        "rate_per_h": 30,
        "end_s": 100,
        "mix": {"goto": 2, "telepresence": 1, "transport": 1, "hold": 0},
    }
    t["parking"] = [{"id": "west", "position_m": [-3.2, 0.0, 3.0], "yaw_deg": 90}]
    s = from_table(t)
    assert s.uses_fleet and s.traffic is not None
    assert [k.kind for k in s.traffic.kinds] == ["goto", "telepresence", "transport"]
    tele = s.traffic.kind("telepresence")
    assert tele is not None and tele.targets == ("astronaut1", "astronaut2")
    assert tele.duration_s == (5.0, 12.0) and tele.point_share == 0.5
    tr = s.traffic.kind("transport")
    assert tr is not None and tr.payloads == ("box1", "box2", "box3")
    assert s.parking == (ParkingSpec("west", (-3.2, 0.0, 3.0), 90.0),)


def test_long_day_example_loads() -> None:
    s = load_scenario(EXAMPLES / "long_day.toml")
    assert s.traffic is not None and s.traffic.end_s - s.traffic.start_s >= 7200.0
    assert s.duration_s > s.traffic.end_s


def test_derived_spots_keep_off_the_crew_paths() -> None:
    s = load_scenario(EXAMPLES / "busy_day.toml")
    docks = parking.docks_of(s.docks)
    plain = parking.spots_for(s.world.module, docks, (), ENV)
    spots = parking.spots_for(s.world.module, docks, (), ENV, crew=s.crew)
    assert 0 < len(spots) < len(plain)
    for c in parking.crew_volumes(s.crew, 0.1):
        for sp in spots:
            assert c.clearance_m(sp.position_m, ENV + 0.1) >= 0.0
    # astronaut1 walks x = -3.4, y in [-1, 1], z = 3.5: some plain spots were on it
    near = [
        sp
        for sp in plain
        if parking.segment_distance_m(sp.position_m, (-3.4, -1, 3.5), (-3.4, 1, 3.5)) < 0.6
    ]
    assert near and not set(near) & set(spots)


def test_move_aside_sends_idle_intruders_to_distinct_spots() -> None:
    vols = parking.approach_volumes([DOCK])
    spots = (
        parking.ParkingSpot("s1", (2.0, 0.0, 0.0)),
        parking.ParkingSpot("s2", (-2.0, 0.0, 0.0)),
    )
    robots = {
        "idle1": ((0.0, 0.0, -0.5), ENV),  # on the axis
        "idle2": ((0.3, 0.0, -0.2), ENV),  # off it, still in
        "busy": ((0.0, 0.3, -0.3), ENV),  # flying work: its own filter deals with it
        "holder": ((0.0, 0.0, 0.0), ENV),
        "far": ((3.0, 2.0, 2.0), ENV),
    }
    got = parking.move_aside(
        robots, {"idle1", "idle2", "far"}, vols, {"dock1": "holder"}, spots, {}
    )
    assert [(m.robot_id, m.spot.spot_id if m.spot else None) for m in got] == [
        ("idle1", "s1"),
        ("idle2", "s2"),
    ]
    full = parking.move_aside(robots, {"idle1"}, vols, {"dock1": "holder"}, spots[:1], {"s1": "x"})
    assert full == (parking.MoveAside("idle1", "dock1", None),)


def test_react_to_block() -> None:
    r = parking.react_to_block
    assert r("robot", "cobot2", 1.0, {"cobot2"}).action == "move_blocker"
    assert r("robot", "cobot2", 1.0, {"cobot2"}).blocker == "cobot2"
    assert r("robot", "cobot3", 5.0, {"cobot2"}).action == "wait"
    assert r("obstacle", "astronaut1", 25.0, (), ("dock2",)) == parking.Reaction(
        "other_dock", None, "dock2", "obstacle astronaut1: try dock2"
    )
    assert r("robot", "cobot3", 25.0, ()).action == "replan"
    assert r("wall", "-z", 0.5, ()).action == "replan"
    assert r("stalled", None, 0.5, (), ("dock2",)).action == "other_dock"


def test_a_detour_passes_a_blocker_at_the_clearance_on_the_side_the_leg_already_passes_it():
    from cobot.scenario import ModuleBox
    from fleet.parking import detour_point

    box = ModuleBox((-4.0, -3.0, -1.0), (4.0, 3.0, 3.0))
    # dead ahead on a leg along x: beside it, square to the leg, horizontal first
    via = detour_point((-2.0, 0.0, 1.0), (2.0, 0.0, 1.0), (0.0, 0.0, 1.0), 0.8, box, 0.3)
    assert via is not None and math.isclose(math.dist(via, (0.0, 0.0, 1.0)), 0.8)
    assert math.isclose(via[0], 0.0, abs_tol=1e-12) and math.isclose(via[2], 1.0)
    # the blocker a little to +y of the leg: the way point goes to -y
    via = detour_point((-2.0, 0.0, 1.0), (2.0, 0.0, 1.0), (0.0, 0.2, 1.0), 0.8, box, 0.3)
    assert via is not None and via[1] < 0.0 and math.isclose(math.dist(via, (0.0, 0.2, 1.0)), 0.8)
    # against a wall (y = -3): the wall side cannot keep the clearance, the other one does
    via = detour_point((-2.0, -2.5, 1.0), (2.0, -2.5, 1.0), (0.0, -2.4, 1.0), 0.8, box, 0.3)
    assert via is not None and math.isclose(via[1], -2.4 + 0.8) and math.isclose(via[2], 1.0)
    assert math.dist(via, (0.0, -2.4, 1.0)) >= 0.8 - 1e-9 and box.contains(via, 0.3)
    # the goal inside the blocker's clearance: no way round reaches it
    assert detour_point((-2.0, 0.0, 1.0), (0.5, 0.0, 1.0), (0.0, 0.0, 1.0), 0.8, box) is None
