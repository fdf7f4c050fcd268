"""fleet.plan: facing, mating and standoff geometry, the routes robots bid on, the steps."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from cobot import so3, wire
from cobot.attainable import analyse
from cobot.motion import move_time_s
from cobot.scenario import ModuleBox
from cobot.vehicle import Port, Vehicle, combine, space_cobot
from fleet.plan import (
    BodyState,
    DockState,
    Motion,
    Picture,
    Step,
    TransportRule,
    carrier_acceleration_m_s2,
    carrier_members,
    carry_check,
    carry_goal,
    equivalent_load_kg,
    facing_quat,
    heavy_steps,
    links_to_free,
    mate_pose,
    nearest_dock,
    pair_routes,
    payload_vehicle,
    port_in_world,
    predicted_aim,
    reference_acceleration_m_s2,
    robot_margin_m,
    route_for,
    standoff_point,
    steps_for,
    too_heavy,
)

MODULE = ModuleBox((-4.0, -3.0, -1.0), (4.0, 3.0, 5.0))
V = space_cobot("r1")
R1 = BodyState(
    "r1",
    "robot",
    (0.0, 0.0, 1.0),
    radius_m=V.radius_m,
    height_m=V.height_m,
    mass_kg=V.mass.mass_kg,
    ports=V.ports,
    screen_axis=V.screen_axis,
)
BOX = BodyState(
    "box1",
    "payload",
    (2.0, 1.0, 1.0),
    radius_m=0.15,
    mass_kg=4.0,
    ports=(Port("grip", (0.0, 0.0, 0.15), (0.0, 0.0, 1.0)),),
)
DOCKS = {
    "d1": DockState("d1", (3.0, 0.0, -1.0), (0.0, 0.0, 1.0), alive=True),
    "d2": DockState("d2", (-3.0, 0.0, -1.0), (0.0, 0.0, 1.0), alive=True, state="occupied"),
    "d3": DockState("d3", (0.5, 0.0, -1.0), (0.0, 0.0, 1.0), alive=False),
}
PIC = Picture(MODULE, {"r1": R1, "box1": BOX}, DOCKS)


@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0.3)])
@pytest.mark.parametrize("direction", [(1, 0, 0), (-1, 2, 0.5), (0, 0, -1), (0.3, -0.2, 4.0)])
def test_facing_puts_the_axis_on_the_direction(axis, direction):
    q = facing_quat(axis, direction)
    r = so3.quat_to_rot(q)
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    assert np.allclose(r @ a, d, atol=1e-12)
    assert np.allclose(r.T @ r, np.eye(3), atol=1e-12) and np.linalg.det(r) == pytest.approx(1.0)


def test_facing_keeps_the_body_upright_for_a_level_direction():
    r = so3.quat_to_rot(facing_quat((1, 0, 0), (0.0, 1.0, 0.0)))
    assert np.allclose(r[:, 2], (0, 0, 1), atol=1e-12)  # body z stays world z: a yaw of 90 deg
    assert np.allclose(r @ (1, 0, 0), (0, 1, 0), atol=1e-12)


def test_mate_pose_puts_the_port_on_the_target_axis_with_axes_opposed():
    bottom = V.port("bottom")
    point, axis = np.array([3.0, 0.0, -1.0]), np.array([0.0, 0.0, 1.0])
    for standoff in (0.0, 0.5):
        pos, q = mate_pose(point, axis, bottom, standoff)
        robot = BodyState("r", "robot", pos, q)
        p, a = port_in_world(robot, bottom)
        assert np.allclose(p, point + standoff * axis, atol=1e-12)
        assert np.allclose(a, -axis, atol=1e-12)
    # docked on a floor dock: the robot's centre is half its height above the port
    assert mate_pose(point, axis, bottom)[0] == pytest.approx((3.0, 0.0, -1.0 + V.height_m / 2))
    # a wall dock (axis -x): the robot lies on its side, port still opposed
    pos, q = mate_pose((4.0, 0.0, 1.0), (-1.0, 0.0, 0.0), bottom, 0.5)
    p, a = port_in_world(BodyState("r", "robot", pos, q), bottom)
    assert np.allclose(p, (3.5, 0.0, 1.0)) and np.allclose(a, (1.0, 0.0, 0.0))


def test_standoff_point_on_the_robot_side_else_inside_the_module():
    m = robot_margin_m(R1)
    p = standoff_point((1.0, 0.0, 1.0), 1.5, (-3.0, 0.0, 1.0), MODULE, m)
    assert p == pytest.approx((-0.5, 0.0, 1.0))
    # a target near a wall, robot behind the wall side: another side that fits
    p = standoff_point((3.6, 0.0, 1.0), 1.0, (5.0, 0.0, 1.0), MODULE, m)
    assert MODULE.contains(p, m) and math.dist(p, (3.6, 0.0, 1.0)) == pytest.approx(1.0)


def test_carry_goal_brings_the_payload_to_its_destination():
    q_r = tuple(so3.rot_to_quat(so3.euler_xyz_to_rot((10.0, -20.0, 30.0))))
    robot = BodyState("r1", "robot", (2.0, 1.0, 1.5), q_r)
    pay = BodyState("box1", "payload", (2.0, 1.0, 1.0))
    q_d = tuple(so3.rot_to_quat(so3.euler_xyz_to_rot((0.0, 0.0, 90.0))))
    pos, q = carry_goal(robot, pay, (-1.0, 2.0, 3.0), q_d)
    # the weld: the payload in the robot's frame is the same before and after
    r0, r1 = so3.quat_to_rot(q_r), so3.quat_to_rot(q)
    before = r0.T @ (np.array(pay.position_m) - robot.position_m)
    after = r1.T @ (np.array((-1.0, 2.0, 3.0)) - np.array(pos))
    assert np.allclose(before, after, atol=1e-12)
    assert np.allclose(r1 @ r0.T, so3.quat_to_rot(q_d), atol=1e-12)  # payload turned to q_d


def test_nearest_dock_is_usable_only():
    assert nearest_dock(PIC, "r1", (0.0, 0.0, 0.0)).dock_id == "d1"  # d3 dead, d2 occupied
    reserved = Picture(
        MODULE, {}, {**DOCKS, "d1": DockState("d1", (3, 0, -1), (0, 0, 1), True, "reserved", "r2")}
    )
    assert nearest_dock(reserved, "r1", (0, 0, 0)) is None
    assert nearest_dock(reserved, "r2", (0, 0, 0)).dock_id == "d1"


def test_route_for_transport_and_dock():
    body = wire.FleetTaskBody(kind="transport", payload_id="box1", destination_m=(-2.0, 0.0, 2.0))
    spec = route_for(body, "t-1", PIC, "r1")
    assert spec.task_id == "t-1" and spec.kind == "transport" and len(spec.route_m) == 3
    approach, contact, dest = (np.array(p) for p in spec.route_m)
    assert approach[2] - contact[2] == pytest.approx(0.5)  # straight down onto the grip
    assert contact == pytest.approx((2.0, 1.0, 1.0 + 0.15 + V.height_m / 2))
    # the carry leg's load: what makes the robot's own bid formula the carrier's
    # (robot + 4 kg on its bottom port, about their centre of mass): see test_equivalent_load
    assert spec.leg_load_kg[:2] == (0.0, 0.0) and spec.leg_max_speed_m_s[1] == 0.05
    assert spec.leg_load_kg[2] == pytest.approx(equivalent_load_kg(V, (V,), payload_vehicle(BOX)))
    assert spec.leg_load_kg[2] > 4.0  # the payload's offset costs force too
    # the payload ends at the destination: the robot sits above it by the same offset
    assert dest == pytest.approx((-2.0, 0.0, 2.0 + 0.15 + V.height_m / 2))
    assert spec.docks_m is not None and len(spec.docks_m) == 2  # the live stations
    d = route_for(wire.FleetTaskBody(kind="dock"), "t-2", PIC, "r1")
    assert d.route_m[1] == pytest.approx((3.0, 0.0, -1.0 + V.height_m / 2))
    tp = route_for(
        wire.FleetTaskBody(kind="telepresence", target_m=(0.0, 2.0, 1.0), duration_s=30.0),
        "t-3",
        PIC,
        "r1",
    )
    assert tp.duration_s == 30.0 and math.dist(tp.route_m[0], (0.0, 2.0, 1.0)) == pytest.approx(1.0)


def test_steps_for_every_kind():
    ops = {
        "goto": ["goto"],
        "hold": ["hold"],
        "telepresence": ["track", "hold"],
        "transport": ["dock", "carry", "undock"],
        "undock": ["undock", "release"],
    }
    bodies = {
        "goto": wire.FleetTaskBody(kind="goto", position_m=(0, 0, 1)),
        "hold": wire.FleetTaskBody(kind="hold", duration_s=3.0),
        "telepresence": wire.FleetTaskBody(kind="telepresence", target_id="crew1", duration_s=5),
        "transport": wire.FleetTaskBody(kind="transport", payload_id="b", destination_m=(0, 0, 1)),
        "undock": wire.FleetTaskBody(kind="undock", robot_id="r1"),
    }
    for k, b in bodies.items():
        assert [s.op for s in steps_for(b)] == ops[k]
    charge = steps_for(wire.FleetTaskBody(kind="dock", charge_to_soc=0.9), "d1")
    assert [(s.op, s.target_id) for s in charge] == [
        ("reserve", "d1"),
        ("dock", "d1"),
        ("charge", "d1"),
        ("undock", "d1"),
        ("release", "d1"),
    ]
    assert charge[2].soc == 0.9
    s = Step("goto", (1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0), max_speed_m_s=0.2)
    assert Step.from_json(s.to_json()) == s


# ---------------------------------------------------------------------------
# Heavy payloads
# ---------------------------------------------------------------------------


def crate(mass_kg: float, at=(1.0, -1.5, 1.0)) -> BodyState:
    grip = Port("grip", (0.0, 0.0, 0.15), (0.0, 0.0, 1.0))
    return BodyState("crate", "payload", at, radius_m=0.15, mass_kg=mass_kg, ports=(grip,))


def robot(rid: str, at) -> BodyState:
    v = space_cobot(rid)
    return BodyState(rid, "robot", at, mass_kg=v.mass.mass_kg, ports=v.ports, vehicle=v)


def test_the_carrier_is_the_robots_and_payload_welded_at_their_ports():
    members = carrier_members((V, V), payload_vehicle(crate(12.0)))
    poses = [(p, q) for _, p, q in members]
    h = V.height_m
    assert np.allclose(poses[1][0], (0.0, 0.0, h)) and np.allclose(poses[1][1], (1, 0, 0, 0))
    assert np.allclose(poses[2][0], (0.0, 0.0, -h / 2 - 0.15))  # the sphere under the bottom port
    # attainable acceleration about the combined centre of mass, by hand
    asm = combine([(v, p, q) for v, p, q in members])
    by_hand = analyse(asm.effectiveness()).F_max / (2 * 6.05 + 12.0)
    assert carrier_acceleration_m_s2((V, V), payload_vehicle(crate(12.0))) == pytest.approx(
        by_hand, rel=1e-12
    )
    # the figures the default rule rests on (plan.DEFAULT_MIN_ACCELERATION_M_S2's comment)
    alone = analyse(V.effectiveness()).F_max / 6.05
    assert carrier_acceleration_m_s2((V,), None) == pytest.approx(alone, rel=1e-12)
    assert alone == pytest.approx(0.427, abs=5e-4)
    figures = {
        1: carrier_acceleration_m_s2((V,), payload_vehicle(crate(3.0))),
        2: carrier_acceleration_m_s2((V,), payload_vehicle(crate(12.0))),
        3: carrier_acceleration_m_s2((V, V), payload_vehicle(crate(12.0))),
    }
    assert figures == pytest.approx({1: 0.240, 2: 0.088, 3: 0.185}, abs=5e-4)


def test_carry_check_one_two_or_too_heavy_by_the_rule():
    rule = TransportRule()
    assert rule.min_acceleration_m_s2 == 0.15
    assert carry_check([V], crate(3.0), rule).robots == 1
    c = carry_check([V], crate(12.0), rule)
    assert (c.robots, round(c.one_m_s2, 3), round(c.two_m_s2, 3)) == (2, 0.088, 0.185)
    assert c.why == (
        "crate 12 kg: one robot reaches 0.088 m/s^2 < 0.15 ([fleet] min_acceleration_m_s2); "
        "two stacked 0.185"
    )
    heavy = carry_check([V], crate(40.0), rule)
    assert heavy.robots == 0 and heavy.why.endswith("two stacked 0.064: too heavy")
    # the threshold is the scenario's
    assert carry_check([V], crate(12.0), TransportRule(0.05)).robots == 1
    assert carry_check([V], crate(3.0), TransportRule(0.3)).robots == 2
    # a payload of undeclared mass: the fleet cannot know, one robot (its controller identifies it)
    unknown = replace(crate(12.0), mass_kg=None)
    assert carry_check([V], unknown, rule).robots == 1
    pic = Picture(MODULE, {"r1": R1, "c": replace(crate(40.0), body_id="c"), "b": crate(12.0)})
    assert list(too_heavy(pic, rule)) == ["c"]


def test_transport_rule_from_the_fleet_table():
    assert TransportRule.from_table(None) == TransportRule()
    assert TransportRule.from_table({"min_acceleration_m_s2": 0.2}).min_acceleration_m_s2 == 0.2
    # the manager's options share the table: the scenario loader checks those
    assert TransportRule.from_table({"charge_below": 0.3}) == TransportRule()
    for table, msg in [
        ({"min_acceleration_m_s2": -1}, "fleet.min_acceleration_m_s2: -1 is not a number > 0"),
        ({"min_acceleration_m_s2": "fast"}, "fleet.min_acceleration_m_s2: 'fast' is not"),
        ({"min_acceleration_m_s2": True}, "fleet.min_acceleration_m_s2: True is not"),
        (3, "fleet: expected a table, got int"),
    ]:
        with pytest.raises(ValueError) as info:
            TransportRule.from_table(table)
        assert str(info.value).startswith(msg), info.value


@pytest.mark.parametrize("mass", [0.0, 3.0, 12.0])
def test_equivalent_load_makes_a_robots_own_bid_the_carriers(mass):
    """bidding.py with the combined body (two robots + the payload) and bidding.py with
    one robot and the equivalent load give the same leg time; the energy is the
    robot's share (its rotors push its share of the force)."""
    from robot_agent.bidding import Capability, EnergyModel, Leg, estimate_route

    pv = payload_vehicle(crate(mass)) if mass else None
    asm = combine(carrier_members((V, V), pv))
    body = Vehicle("carrier", asm.mass, asm.rotors)
    combined = Capability.of(body)
    own = Capability.of(V)
    load = equivalent_load_kg(V, (V, V), pv)
    assert load >= 0.0 and (mass > 0 or load == pytest.approx(0.0, abs=1e-9))
    e = EnergyModel()
    for d in (0.3, 2.0, 5.0):  # a triangle and trapezoids
        legs = [Leg((d, 0.0, 0.0))]
        whole = estimate_route(combined, e, (0, 0, 0), legs)
        mine = estimate_route(own, e, (0, 0, 0), [Leg((d, 0.0, 0.0), load_kg=load)])
        assert mine.time_s == pytest.approx(whole.time_s, rel=1e-9)
    # the share: (m + load) a over the carrier's M a is F_own / F_max
    share = (6.05 + load) / asm.mass.mass_kg
    assert share == pytest.approx(own.force_max_n / combined.force_max_n, rel=1e-9)


def test_pair_routes_helper_onto_the_leader_then_the_stack_onto_the_grip():
    r1, r2 = robot("r1", (0.0, 0.0, 1.0)), robot("r2", (2.0, 0.0, 1.0))
    pay = crate(12.0)
    pic = Picture(MODULE, {"r1": r1, "r2": r2, "crate": pay}, DOCKS)
    body = wire.FleetTaskBody(kind="transport", payload_id="crate", destination_m=(-1.0, 1.0, 2.0))
    lead, help_ = pair_routes(body, "t-9", pic, "r1", "r2")
    h = V.height_m
    assert lead.detail == {"role": "leader", "partner": "r2", "robots": 2}
    assert help_.detail == {"role": "helper", "partner": "r1", "robots": 2}
    assert len(lead.route_m) == 3 and len(help_.route_m) == 5
    top = np.array([0.0, 0.0, 1.0 + h / 2])  # r1's top port
    assert np.allclose(help_.route_m[0], top + (0, 0, 0.5 + h / 2))  # standoff above it
    assert np.allclose(help_.route_m[1], top + (0, 0, h / 2))  # its bottom port on it
    grip = np.array([1.0, -1.5, 1.15])
    assert np.allclose(lead.route_m[0], grip + (0, 0, 0.5 + h / 2))
    assert np.allclose(lead.route_m[1], grip + (0, 0, h / 2))
    assert np.allclose(lead.route_m[2], np.array([-1.0, 1.0, 2.0]) + (0, 0, 0.15 + h / 2))
    # the helper rides on top of the leader: the same legs, one robot height higher
    assert np.allclose(np.array(help_.route_m[2:]) - lead.route_m, (0.0, 0.0, h))
    assert help_.leg_max_speed_m_s == (0.0, 0.05, 0.0, 0.05, 0.0)
    # stack legs: no load before the grasp; the carry leg: the equivalent load
    pv = payload_vehicle(pay)
    carry = equivalent_load_kg(V, (V, V), pv)
    assert lead.leg_load_kg == pytest.approx((0.0, 0.0, carry))
    assert help_.leg_load_kg == pytest.approx((0.0, 0.0, 0.0, 0.0, carry))
    assert 6.0 < carry < 8.0  # about half the crate: each robot pushes half the carrier
    # the pair's joint work: the helper's bid covers it all and is the later one
    from robot_agent.bidding import Capability, EnergyModel, bid

    cap = Capability.of(V)
    bl = bid(cap, EnergyModel(), lead, r1.position_m, 0.9)
    bh = bid(cap, EnergyModel(), help_, r2.position_m, 0.9)
    assert bl.ok and bh.ok and bh.eta_s > bl.eta_s
    with pytest.raises(ValueError, match="payload_id"):
        pair_routes(wire.replace(body, payload_id="ghost"), "t-9", pic, "r1", "r2")


def test_heavy_steps_leader_is_the_lower_id():
    body = wire.FleetTaskBody(kind="transport", payload_id="crate", destination_m=(0, 0, 1))
    steps = heavy_steps(body, "r1", "r2")
    assert [(s.op, s.robot_id, s.target_id, s.target_port, s.port) for s in steps] == [
        ("hold", "r1", None, None, None),
        ("dock", "r2", "r1", "top", "bottom"),
        ("dock", "r1", "crate", "grip", "bottom"),
        ("carry", "r1", "crate", None, None),
        ("undock", "r1", "crate", None, None),
        ("undock", "r2", "r1", None, None),
    ]
    assert steps[0].duration_s == 0.0 and steps[3].position_m == (0, 0, 1)
    assert all(Step.from_json(s.to_json()) == s for s in steps)
    with pytest.raises(ValueError, match="must be the lower id"):
        heavy_steps(body, "r2", "r1")


def link(a: str, pa: str, b: str, pb: str) -> wire.CouplingLink:
    return wire.CouplingLink(body_a=a, port_a=pa, body_b=b, port_b=pb)


def test_links_to_free_from_where_things_are():
    bodies = {
        "r1": robot("r1", (0, 0, 1)),
        "r2": robot("r2", (0, 0, 1.3)),
        "r3": robot("r3", (2, 0, 1)),
        "r4": robot("r4", (2, 0, 1.3)),
        "crate": crate(12.0),
    }
    held = link("r1", "bottom", "crate", "grip")
    stacked = link("r2", "bottom", "r1", "top")
    other = link("r4", "bottom", "r3", "top")  # someone else's stack
    pic = Picture(MODULE, bodies, {}, (stacked, held, other), True)
    assert pic.component("crate") == {"crate", "r1", "r2"} and pic.linked("r1", "crate")
    assert pic.coupled_to("r1") == ("crate", "r2")
    # the leader vanished holding the crate, the helper on it: everything in its stack
    # goes (the payload's links first); the other stack is none of our business
    assert links_to_free("crate", pic, dead={"r1"}) == ([held, stacked], None)
    # a light payload held by a robot that vanished
    solo = Picture(MODULE, bodies, {}, (held,), True)
    assert links_to_free("crate", solo, dead={"r1"}) == ([held], None)
    # a helper left on a leader that vanished before the grasp (not the payload's stack)
    before = Picture(MODULE, bodies, {}, (stacked, other), True)
    assert links_to_free("crate", before, dead={"r1"}, previous=("r1", "r2")) == ([stacked], None)
    assert links_to_free("crate", before, dead={"r1"}) == ([], None)  # not ours
    assert links_to_free("crate", before, dead=(), previous=("r1", "r2")) == ([], None)
    # a live robot holding it for another task: wait
    assert links_to_free("crate", solo, dead=(), busy={"r1": "t-7"}) == (
        [],
        "crate is held by r1 (t-7)",
    )
    # on a dock: left there
    docked = Picture(
        MODULE, bodies, {"d1": DOCKS["d1"]}, (link("crate", "grip", "d1", "dock"),), True
    )
    assert links_to_free("crate", docked, dead=()) == (
        [],
        "crate is coupled to dock d1: left there",
    )


def test_the_scenarios_fleet_table_sets_the_rule_and_too_heavy_payloads_are_refused(tmp_path):
    from cobot.errors import UsageError
    from fleet.manager import picture_from_scenario
    from fleet.tasks import TaskError, validate

    scn = tmp_path / "s.toml"
    base = """
name = "heavy"
[[robots]]
id = "r1"
position_m = [0.0, 0.0, 1.0]
[[payloads]]
id = "crate"
mass_kg = 12.0
radius_m = 0.15
position_m = [1.0, 1.0, 1.0]
"""
    scn.write_text(base)
    w = picture_from_scenario(scn)
    assert w.rule == TransportRule() and w.picture.bodies["r1"].vehicle is not None
    scn.write_text(base + "[fleet]\nmin_acceleration_m_s2 = 0.2\ncharge_below = 0.3\n")
    w = picture_from_scenario(scn)
    assert w.rule.min_acceleration_m_s2 == 0.2
    # 0.2 m/s^2: not even two Space CoBots (0.185) carry 12 kg
    facts = replace(w.facts, too_heavy=too_heavy(w.picture, w.rule))
    body = wire.FleetTaskBody(kind="transport", payload_id="crate", destination_m=(0, 0, 1))
    with pytest.raises(TaskError) as info:
        validate(body, facts)
    assert info.value.errors == (
        "payload_id: crate 12 kg: one robot reaches 0.088 m/s^2 < 0.2 "
        "([fleet] min_acceleration_m_s2), two stacked 0.185: too heavy",
    )
    scn.write_text(base + "[fleet]\nmin_acceleration_m_s2 = -0.2\n")
    with pytest.raises(UsageError, match="fleet.min_acceleration_m_s2"):
        picture_from_scenario(scn)


def test_a_pairs_execution_survives_the_ledger_with_its_helper():
    from fleet.manager import Execution

    body = wire.FleetTaskBody(kind="transport", payload_id="crate", destination_m=(0, 0, 1))
    ex = Execution(heavy_steps(body, "r1", "r2"), index=2, phase="wait", goal_seq=4, helper="r2")
    back = Execution.from_json(ex.to_json())
    assert (back.steps, back.index, back.phase, back.goal_seq, back.helper) == (
        ex.steps,
        2,
        "wait",
        4,
        "r2",
    )
    assert back.label() == "dock 3/6 (r1)"
    assert Execution.from_json(Execution(steps_for(body)).to_json()).helper is None


@pytest.mark.parametrize("d", [0.0, 0.05, 0.3, 0.5, 2.0])
def test_rest_to_rest_time_is_the_bids_formula(d):
    """The fleet times the lead with the agents' bang-coast-bang time (one copy, in
    cobot.motion) at the acceleration the agents' bids use."""
    from fleet import plan
    from robot_agent import bidding
    from robot_agent.bidding import Capability

    a = Capability.of(V).acceleration_m_s2(0.0, 0.5)
    assert reference_acceleration_m_s2(R1) == pytest.approx(a, rel=1e-9)
    assert plan.move_time_s is bidding.move_time_s
    assert plan.move_time_s(d, a, 0.5)[0] == pytest.approx(
        bidding.move_time_s(d, a, 0.5)[0], abs=1e-12
    )


def test_motion_measures_the_velocity_over_describes_and_extrapolates_inside_the_module():
    m = Motion(10.0, (0.0, 0.0, 1.0))
    m = m.update(10.1, (0.01, 0.0, 1.0), 0.2, 2.0)  # too close: no velocity yet
    assert m.velocity_m_s == (0.0, 0.0, 0.0) and m.position_m == (0.01, 0.0, 1.0)
    m = m.update(10.5, (0.05, 0.0, 1.0), 0.2, 2.0)  # 5 cm in 0.5 s since the first
    assert np.allclose(m.velocity_m_s, (0.1, 0.0, 0.0))
    assert np.allclose(m.at(12.5, MODULE), (0.25, 0.0, 1.0))
    assert np.allclose(m.at(200.0, MODULE), (4.0, 0.0, 1.0))  # clipped to the wall
    assert m.update(13.0, (0.3, 0.0, 1.0), 0.2, 2.0).velocity_m_s == (0.0, 0.0, 0.0)  # a gap


def test_predicted_aim_leads_a_moving_target_by_the_robots_time_to_its_standoff():
    """The aim is the target at ``now + lead``, lead the rest-to-rest time to the
    standoff of that aim: a fixed point of the iteration, to well under a cm."""
    pic = Picture(MODULE)
    v = np.array([0.0, 0.05, 0.0])
    x0 = np.array([-1.5, 0.0, 1.5])
    robot = replace(R1, position_m=(0.5, -0.5, 1.5))
    aim, lead = predicted_aim(pic, robot, lambda s: x0 + s * v, 1.2)
    assert np.allclose(aim, x0 + lead * v)
    p = standoff_point(aim, 1.2, robot.position_m, MODULE, robot_margin_m(robot))
    a = reference_acceleration_m_s2(robot)
    want = move_time_s(float(np.linalg.norm(np.subtract(p, robot.position_m))), a, 0.5)[0]
    assert lead == pytest.approx(want, abs=0.02) and lead > 3.0
    assert predicted_aim(pic, robot, lambda s: x0, 1.2)[0] == tuple(x0)  # a still one: as it is
