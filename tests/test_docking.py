"""The docking manoeuvre's pure parts: port geometry and the phase machine, plus one
manoeuvre flown in-process (World + Autopilot + Docking) to the coupling rule."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cobot import so3
from cobot.scenario import ModuleBox
from cobot.vehicle import Port, space_cobot
from robot_agent.autopilot import Autopilot, AutopilotParams
from robot_agent.docking import (
    Docking,
    DockingParams,
    PortPose,
    choose_own_port,
    default_target_port,
    mating_pose,
    mating_rotation,
    port_pose,
    rotation_to_mate,
)
from sim.config import WorldConfig
from sim.world import World

TOP = Port("top", (0.0, 0.0, 0.14), (0.0, 0.0, 1.0))
BOTTOM = Port("bottom", (0.0, 0.0, -0.14), (0.0, 0.0, -1.0))


def quat_deg(rpy: tuple[float, float, float]) -> np.ndarray:
    return so3.rot_to_quat(so3.euler_xyz_to_rot(rpy))


ATTITUDES = [(0, 0, 0), (90, 0, 0), (0, -90, 0), (180, 0, 0), (30, 40, 50), (-120, 75, 10)]


@pytest.mark.parametrize("target_rpy", ATTITUDES)
@pytest.mark.parametrize("own_rpy", [(0, 0, 0), (10, -170, 35), (180, 0, 0)])
@pytest.mark.parametrize("own_port", [TOP, BOTTOM])
def test_standoff_and_contact_poses_put_the_own_port_opposite_the_target_port(
    target_rpy, own_rpy, own_port
):
    """Whatever the target's attitude and the robot's: at the pose, the own port's point
    is the target port's point plus the gap along its axis, and the axes are opposed,
    exactly (1e-9); the attitude is the closest one to the current attitude."""
    grip = Port("grip", (0.0, 0.0, 0.15), (0.0, 0.0, 1.0))
    target = port_pose((0.3, -0.2, 1.1), quat_deg(target_rpy), grip)
    q0 = quat_deg(own_rpy)
    r = mating_rotation(target.axis, own_port.axis, q0)
    for gap in (0.0, 0.5, 0.137):
        p, q = mating_pose(target, own_port, r, gap)
        got = port_pose(p, q, own_port)
        np.testing.assert_allclose(got.point, target.point + gap * target.normal, atol=1e-9)
        np.testing.assert_allclose(got.normal, -target.normal, atol=1e-9)
    # closest attitude: turned by exactly the angle between the two axes
    turn = so3.rotation_angle(so3.quat_to_rot(q0).T @ r)
    assert abs(turn - rotation_to_mate(target, own_port, q0)) < 1e-9
    assert abs(np.linalg.det(r) - 1) < 1e-12 and np.allclose(r.T @ r, np.eye(3), atol=1e-12)


def test_mating_keeps_the_turn_about_the_port_axis():
    """A robot already facing the port with some yaw keeps that yaw (no rotation at all)."""
    target = PortPose((0.0, 0.0, 2.0), (0.0, 0.0, -1.0))  # a port on the ceiling, facing down
    q0 = quat_deg((0, 0, 70))
    r = mating_rotation(target.axis, TOP.axis, q0)
    np.testing.assert_allclose(r, so3.quat_to_rot(q0), atol=1e-12)
    # its other port faces away: a half turn about a body axis perpendicular to z
    r2 = mating_rotation(target.axis, BOTTOM.axis, q0)
    assert abs(so3.rotation_angle(so3.quat_to_rot(q0).T @ r2) - math.pi) < 1e-9
    np.testing.assert_allclose(r2 @ BOTTOM.axis, [0, 0, 1], atol=1e-12)


def test_default_ports():
    v = space_cobot("r1")
    target = PortPose((0.0, 0.0, 2.0), (0.0, 0.0, -1.0))
    level = quat_deg((0, 0, 0))
    assert choose_own_port(v, target, level, "robot") == "top"  # no turn needed
    assert choose_own_port(v, target, level, "dock") == "bottom"  # docks: bottom
    assert choose_own_port(v, target, level, "dock", busy=("bottom",)) == "top"
    assert choose_own_port(v, target, quat_deg((180, 0, 0)), "payload") == "bottom"
    with pytest.raises(ValueError, match="no free port"):
        choose_own_port(v, target, level, "robot", busy=("top", "bottom"))
    other = space_cobot("r2")
    # a robot target: its free port nearest to us (we are above it)
    assert default_target_port("robot", other, (0, 0, 1), level, (0, 0, 2)) == "top"
    assert default_target_port("robot", other, (0, 0, 1), level, (0, 0, 0)) == "bottom"
    assert default_target_port("robot", other, (0, 0, 1), level, (0, 0, 2), ("top",)) == "bottom"
    assert default_target_port("dock", None, (0, 0, 1), level, (0, 0, 0)) == "dock"
    assert default_target_port("payload", None, (0, 0, 1), level, (0, 0, 0)) == "grip"
    with pytest.raises(ValueError, match="target_port"):
        default_target_port("robot", None, (0, 0, 1), level, (0, 0, 0))


def test_bad_params_are_named():
    with pytest.raises(ValueError, match="standoff_m"):
        DockingParams(standoff_m=0.0)
    with pytest.raises(ValueError, match="retries"):
        DockingParams(retries=-1)
    with pytest.raises(ValueError, match="approach_speed_m_s"):
        DockingParams(approach_speed_m_s=math.nan)
    with pytest.raises(ValueError, match="target_axis"):
        mating_rotation((0, 0, 0), (0, 0, 1), (1, 0, 0, 0))


# ---------------------------------------------------------------------------
# The phase machine, driven by hand
# ---------------------------------------------------------------------------


def machine(retries: int = 2) -> Docking:
    target = PortPose((0.0, 0.0, 2.0), (0.0, 0.0, -1.0))
    return Docking(
        "p1", "grip", target, TOP, (1, 0, 0, 0), 0.0, DockingParams(retries=retries), "t1"
    )


def at_standoff(d: Docking) -> tuple[np.ndarray, np.ndarray]:
    return d.standoff_position_m, so3.rot_to_quat(d.rotation)


def align(d: Docking, t: float) -> float:
    """Sit exactly at the standoff until the machine starts the final leg."""
    p, q = at_standoff(d)
    while d.phase in ("align", "retry"):
        t += 0.01
        step = d.step(t, p, q, "active")
    assert step.phase == "final" and step.new_goal and step.goal is d.contact_goal
    return t


def test_phases_to_docked():
    d = machine()
    assert d.first_goal is d.standoff_goal and d.standoff_goal.task_id == "t1"
    np.testing.assert_allclose(d.standoff_goal.position_m, (0, 0, 2 - 0.5 - 0.14), atol=1e-12)
    np.testing.assert_allclose(d.contact_goal.position_m, (0, 0, 2 - 0.14), atol=1e-12)
    assert d.contact_goal.max_speed_m_s == 0.05
    s = d.step(0.01, (0, 0, 0), (1, 0, 0, 0), "active")
    assert (s.phase, s.new_goal, s.armed, s.ignore_target, s.walls) == (
        "approach",
        False,
        False,
        False,
        True,
    )
    s = d.step(5.0, (0, 0, 1.3), (1, 0, 0, 0), "reached")
    assert s.phase == "align" and not s.new_goal and s.state == "active"
    p, q = at_standoff(d)
    # 2 cm off: not aligned (needs 1 cm / 1 deg)
    s = d.step(5.01, p + [0.02, 0, 0], q, "reached")
    assert s.phase == "align"
    # a degree and a half off: not aligned
    q_off = so3.rot_to_quat(d.rotation @ so3.axis_angle_to_rot([1, 0, 0], math.radians(1.5)))
    assert d.step(5.02, p, q_off, "reached").phase == "align"
    t = align(d, 5.02)
    assert d.phase == "final"
    s = d.step(t + 0.01, p, q, "active")
    assert s.armed and s.ignore_target and not s.walls and not s.new_goal
    s = d.step(t + 5.0, d.contact_position_m, q, "active", coupled=True)
    assert (s.phase, s.state, s.fault) == ("docked", "reached", None)
    assert d.done


def test_contact_backs_off_and_retries_then_fails_naming_why():
    d = machine(retries=1)
    d.step(1.0, (0, 0, 0), (1, 0, 0, 0), "reached")
    t = align(d, 1.0)
    s = d.step(t + 2.0, (0, 0, 1.8), (1, 0, 0, 0), "active", contact="relative speed 0.3 m/s")
    assert s.phase == "backoff" and s.new_goal and not s.armed and s.ignore_target
    assert s.goal.position_m == d.standoff_goal.position_m and s.goal.max_speed_m_s == 0.05
    assert "attempt 1: contact without coupling (relative speed 0.3 m/s)" in s.fault
    s = d.step(t + 3.0, (0, 0, 1.5), (1, 0, 0, 0), "active")
    assert s.phase == "backoff"
    s = d.step(t + 12.0, *at_standoff(d), "reached")
    assert s.phase == "retry" and s.attempt == 2
    t = align(d, t + 12.0)
    # no coupling: the final leg's time (1.5 x 0.5 m / 0.05 m/s) then the confirm wait
    s = d.step(t + 15.1, d.contact_position_m, (1, 0, 0, 0), "active")
    assert s.phase == "confirm" and s.armed
    s = d.step(t + 18.2, d.contact_position_m, (1, 0, 0, 0), "reached")
    assert s.phase == "failed" and s.state == "failed" and not s.armed and s.ignore_target
    assert s.fault == (
        "dock p1/grip: failed after 2 attempts, last: no coupling within 3 s at the contact pose"
    )
    assert s.goal.position_m == d.standoff_goal.position_m  # retreats
    assert d.done


def test_an_approach_that_never_arrives_fails():
    d = machine()
    d.step(1.0, (0, 0, 0), (1, 0, 0, 0), "active")
    s = d.step(200.0, (0, 0, 0), (1, 0, 0, 0), "active")
    assert s.phase == "failed" and "standoff pose was not reached in 120 s" in s.fault
    assert s.walls and not s.ignore_target  # it never got close


def test_coupling_seen_in_any_phase_is_docked():
    d = machine()
    s = d.step(1.0, (0, 0, 0), (1, 0, 0, 0), "active", coupled=True)
    assert s.phase == "docked" and s.state == "reached"


# ---------------------------------------------------------------------------
# Flown in-process: a robot grasps a payload by its port
# ---------------------------------------------------------------------------


def coupling_rule(world: World, rid: str, port: Port, target: PortPose, pid: str) -> bool:
    """The plan's coupling rule (distance 3 cm, axes within 6 deg, relative speed of the
    port points 0.15 m/s; the payload is at rest) on the truth."""
    s = world.truth(rid)
    own = port_pose(s.position_m, s.quat_wxyz, port)
    dist = float(np.linalg.norm(own.point - target.point))
    angle = math.degrees(math.acos(float(np.clip(-(own.normal @ target.normal), -1, 1))))
    r = s.rotation
    v_port = s.velocity_m_s + r @ np.cross(s.omega_rad_s, port.position_m)
    v_pay = world.truth(pid).velocity_m_s
    return dist <= 0.03 and angle <= 6.0 and float(np.linalg.norm(v_port - v_pay)) <= 0.15


def test_a_robot_flies_the_manoeuvre_to_the_coupling_rule():
    """From 1.2 m away and turned 60 deg, the robot reaches the standoff, aligns and
    closes in at 5 cm/s until the plan's coupling rule holds on the ground truth; the
    payload (not an obstacle to the filter) is never touched before that."""
    world = World(WorldConfig())
    v = space_cobot("r1")
    world.add_robot("r1", v, [-0.8, 0.3, 1.0], quat_deg((0, 0, 60)))
    world.add_payload("p1", 2.0, 0.15, [0.6, 0.0, 1.0])
    grip = Port("grip", (0.0, 0.0, 0.15), (0.0, 0.0, 1.0))
    # the payload lies on its side: its grip faces -x
    q_pay = quat_deg((0, -90, 0))
    target = port_pose((0.6, 0.0, 1.0), q_pay, grip)
    np.testing.assert_allclose(target.normal, [-1, 0, 0], atol=1e-12)
    ap = Autopilot(v, AutopilotParams(), ModuleBox())
    s0 = world.sensors("r1")
    port_name = choose_own_port(v, target, s0.state.quat_wxyz, "payload")
    port = v.port(port_name)
    d = Docking("p1", "grip", target, port, s0.state.quat_wxyz, 0.0, DockingParams(), "t1")
    ap.goto(d.first_goal)
    phases, coupled = [], False
    for _ in range(int(60 / world.config.control_period_s)):
        s = world.sensors("r1")
        out = ap.update(s.time_s, s.state, walls=True)
        coupled = coupling_rule(world, "r1", port, target, "p1")
        step = d.step(
            s.time_s,
            out.estimate.position_m,
            out.estimate.quat_wxyz,
            out.goal_state,
            coupled=coupled,
        )
        if step.new_goal:
            ap.retarget(step.goal)
        if not phases or phases[-1] != step.phase:
            phases.append(step.phase)
        if step.phase == "docked":
            break
        assert np.linalg.norm(world.truth("p1").velocity_m_s) < 1e-9, "touched too early"
        world.step({"r1": out.commands})
    assert phases == ["approach", "align", "final", "docked"], phases
    assert coupled and ap.goal_seq == 1  # one goal number for the whole task
