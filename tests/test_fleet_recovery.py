"""The fleet's hulk recovery, its pure parts (issue 17): free ports, blocked dock
approaches, the recover task's validation, route and primitives, docks and parking
spots kept clear of a hulk. The whole recovery with real processes is
tests/test_fleet_hulk.py."""

from __future__ import annotations

from dataclasses import replace

import pytest

from cobot import wire
from cobot.vehicle import space_cobot
from fleet import plan
from fleet.auction import choose_dock
from fleet.parking import ParkingSpot, approach_volumes, choose_spot
from fleet.recovery import Hulk, blocked_docks, free_ports, nearest_free_port
from fleet.tasks import TaskError, WorldFacts, validate

V = space_cobot("r")


def robot(rid: str, at: plan.Vec3) -> plan.BodyState:
    return plan.BodyState(
        rid, "robot", at, radius_m=V.radius_m, height_m=V.height_m, mass_kg=V.mass.mass_kg,
        ports=V.ports, vehicle=V,
    )  # fmt: skip


def picture(hulk_at: plan.Vec3, links: tuple[wire.CouplingLink, ...] = ()) -> plan.Picture:
    docks = {
        "d1": plan.DockState("d1", (1.0, -2.0, -0.7), (0.0, 0.0, 1.0), alive=True),
        "d2": plan.DockState("d2", (-3.0, 2.0, -0.7), (0.0, 0.0, 1.0), alive=True),
    }
    bodies = {"r1": robot("r1", hulk_at), "r2": robot("r2", (0.0, 1.0, 1.5))}
    return plan.Picture(bodies=bodies, docks=docks, links=links, links_known=True)


def hulk(pic: plan.Picture) -> dict[str, Hulk]:
    b = pic.bodies["r1"]
    return {"r1": Hulk("r1", "gone", b.position_m, 6.05, free_ports(pic, "r1"))}


def test_free_ports_and_the_one_nearest_a_point():
    link = wire.CouplingLink(body_a="r1", port_a="top", body_b="r2", port_b="bottom")
    pic = picture((0.0, 0.0, 0.3))
    assert free_ports(pic, "r1") == ("bottom", "top")
    assert nearest_free_port(pic, "r1", (0.0, 0.0, 2.0)) == "top"  # from above
    assert nearest_free_port(pic, "r1", (1.0, -2.0, -0.7)) == "bottom"  # the floor's dock
    pic = picture((0.0, 0.0, 0.3), (link,))
    assert free_ports(pic, "r1") == ("bottom",)
    assert nearest_free_port(pic, "r1", (0.0, 0.0, 2.0)) == "bottom"
    assert free_ports(pic, "nobody") == () and nearest_free_port(pic, "nobody", (0, 0, 0)) is None


def test_a_hulk_in_a_docks_approach_blocks_it_for_every_other_robot():
    """A hulk right above d1's port blocks d1 (nearest_dock and choose_dock give d2),
    and no parking spot next to the hulk is chosen."""
    a = approach_volumes(picture((0.0, 0.0, 0.0)).docks.values())[0]
    over = tuple(float(x) for x in a.standoff_m)
    pic = picture(over)  # type: ignore[arg-type]
    blocked = blocked_docks(pic, hulk(pic))
    assert blocked == frozenset({"d1"})
    far = picture((0.0, 2.5, 3.0))
    assert blocked_docks(far, hulk(far)) == frozenset()
    pic = replace(pic, hulks=frozenset({"r1"}), blocked_docks=blocked)
    near = plan.nearest_dock(pic, "r2", (1.0, -1.5, 0.0))
    assert near is not None and near.dock_id == "d2"  # d1 is nearer, but blocked
    body = wire.FleetTaskBody(kind="dock", dock_id="d1")
    assert choose_dock(body, "r2", pic) is None
    spots = (ParkingSpot("s1", (over[0] + 0.3, over[1], over[2])), ParkingSpot("s2", (3, 2, 3)))
    got = choose_spot("r2", (0.0, 0.0, 0.0), spots, {}, {"r1": over}, (), 0.3)
    assert got is not None and got.spot.spot_id == "s2"


def test_a_recover_task_is_validated_and_planned():
    facts = WorldFacts(robots=frozenset({"r1", "r2"}), docks=frozenset({"d1"}))
    ok = wire.FleetTaskBody(kind="recover", target_id="r1", dock_id="nearest")
    assert validate(ok, facts) is ok
    with pytest.raises(TaskError) as e:
        validate(wire.FleetTaskBody(kind="recover", target_id="crate", dock_id="d9"), facts)
    assert any(x.startswith("target_id:") for x in e.value.errors)
    assert any(x.startswith("dock_id:") for x in e.value.errors)
    with pytest.raises(TaskError, match="cannot recover itself"):
        validate(wire.FleetTaskBody(kind="recover", target_id="r1", robot_id="r1"), facts)
    steps = plan.steps_for(ok)
    assert [(s.op, s.target_id) for s in steps] == [
        ("hulk_arm", "r1"),
        ("hulk_reserve", "nearest"),
        ("dock", "r1"),
        ("tow", "r1"),
        ("undock", "r1"),
        ("release", None),
    ]
    assert all(plan.Step.from_json(s.to_json()) == s for s in steps)


def test_a_recovery_bid_counts_the_way_to_the_hulk_and_the_tow_with_its_mass():
    """The route: to the hulk's standoff and contact (slow), then to the dock nearest
    the hulk, the last legs with the hulk's mass as load."""
    pic = picture((-1.0, -1.0, 0.3))
    body = wire.FleetTaskBody(kind="recover", target_id="r1", dock_id="nearest")
    spec = plan.route_for(body, "t1", pic, "r2")
    assert spec.kind == "recover" and spec.route_m is not None and len(spec.route_m) == 4
    assert spec.leg_load_kg == (
        0.0,
        0.0,
        pytest.approx(V.mass.mass_kg),
        pytest.approx(V.mass.mass_kg),
    )
    assert (
        spec.leg_max_speed_m_s is not None
        and spec.leg_max_speed_m_s[1] == plan.DOCK_APPROACH_SPEED_M_S
    )
    # the tow ends over d1 (nearest the hulk), the hulk's height above its port
    x, y, z = spec.route_m[3]
    assert (x, y) == pytest.approx((1.0, -2.0), abs=1e-6) and z > -0.7 + V.height_m
