"""fleet.plan: facing, mating and standoff geometry, the routes robots bid on, the steps."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cobot import so3, wire
from cobot.scenario import ModuleBox
from cobot.vehicle import Port, space_cobot
from fleet.plan import (
    BodyState,
    DockState,
    Picture,
    Step,
    carry_goal,
    facing_quat,
    mate_pose,
    nearest_dock,
    port_in_world,
    robot_margin_m,
    route_for,
    standoff_point,
    steps_for,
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
    assert spec.leg_load_kg == (0.0, 0.0, 4.0) and spec.leg_max_speed_m_s[1] == 0.05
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
