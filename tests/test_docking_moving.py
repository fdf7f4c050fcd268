"""Docking to a moving target (issue 17): the approach law matches the target's
velocity before the last leg. Pure (the plan in the target's moving frame) and
flown in-process against the simulator's World (real MuJoCo, its coupling rule)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_docking import fly_docking, quat_deg

from cobot.scenario import ModuleBox
from cobot.state import Reference
from cobot.vehicle import space_cobot
from robot_agent.autopilot import Autopilot, AutopilotParams, Goal
from robot_agent.docking import Docking, DockingParams, PortPose, choose_own_port
from robot_agent.trajectory import TrajectoryLimits, plan_moving
from sim.config import WorldConfig
from sim.world import World

DRIFT = (0.04, 0.015, 0.0)  # m/s: a hulk's or a let-go payload's drift


def test_the_plan_to_a_moving_goal_arrives_on_it_with_its_velocity():
    """From rest, a goal 1 m off drifting at 4 cm/s: the reference stays within the
    acceleration limit, is continuous at the start, and from the plan's end on it is
    the goal's point at every instant with exactly the goal's velocity."""
    limits = TrajectoryLimits(
        max_acceleration_m_s2=0.2,
        max_speed_m_s=0.5,
        max_angular_acceleration_rad_s2=1.0,
        max_angular_speed_rad_s=1.0,
    )
    start = Reference(np.zeros(3))
    goal0, epoch = np.array([1.0, -0.3, 0.2]), 2.0
    traj = plan_moving(start, goal0, None, DRIFT, epoch, limits, 0.0)
    r0 = traj.at(0.0)
    np.testing.assert_allclose(r0.position_m, 0.0, atol=1e-12)
    np.testing.assert_allclose(r0.velocity_m_s, 0.0, atol=1e-12)
    ts = np.linspace(0.0, traj.end_time_s, 400)
    acc = max(float(np.linalg.norm(traj.at(t).acceleration_m_s2)) for t in ts)
    assert acc <= 0.2 + 1e-9
    u = np.asarray(DRIFT)
    for t in (traj.end_time_s, traj.end_time_s + 7.3):
        ref = traj.at(t)
        np.testing.assert_allclose(ref.position_m, goal0 + u * (t - epoch), atol=1e-9)
        np.testing.assert_allclose(ref.velocity_m_s, u, atol=1e-12)
        np.testing.assert_allclose(ref.acceleration_m_s2, 0.0, atol=1e-12)


def test_the_autopilot_reaches_a_moving_goal_and_flies_along_with_it():
    """A moving Goal in the real World: reached (inside 5 cm for its hold) and the
    robot's true velocity then matches the goal's within 1 cm/s."""
    world = World(WorldConfig())
    v = space_cobot("r1")
    world.add_robot("r1", v, [-1.0, 0.0, 1.0])
    ap = Autopilot(v, AutopilotParams(), ModuleBox())
    g = Goal((0.0, 0.5, 1.2), velocity_m_s=DRIFT, epoch_s=0.0)
    ap.goto(g)
    state = "active"
    t = 0.0
    for _ in range(int(30.0 / world.config.control_period_s)):
        s = world.sensors("r1")
        t = s.time_s
        out = ap.update(t, s.state)
        state = out.goal_state
        if state == "reached":
            break
        world.step({"r1": out.commands})
    assert state == "reached"
    truth = world.truth_batch(("r1",))
    err = np.linalg.norm(truth.position_m[0] - np.asarray(g.position_at(t)))
    assert err < 0.05
    np.testing.assert_allclose(truth.velocity_m_s[0], DRIFT, atol=0.01)


def drifting_payload_world() -> tuple[World, PortPose]:
    world = World(WorldConfig())
    world.add_robot("r1", space_cobot("r1"), [-1.6, 0.4, 1.0], quat_deg((0, 0, 30)))
    world.add_payload("p1", 2.0, 0.15, [-0.2, -0.6, 1.0], quat_deg((0, -90, 0)), DRIFT)
    p, n = world.port_pose("p1", "grip")
    return world, PortPose(tuple(p), tuple(n))


def dock_to_drift(matched: bool) -> tuple[list[str], object, World]:
    world, target = drifting_payload_world()
    v = space_cobot("r1")
    ap = Autopilot(v, AutopilotParams(), ModuleBox())
    q0 = world.sensors("r1").state.quat_wxyz
    port = v.port(choose_own_port(v, target, q0, "payload"))
    params = DockingParams(retries=0)
    vel = DRIFT if matched else None
    d = Docking("p1", "grip", target, port, q0, 0.0, params, "t1", target_velocity_m_s=vel)
    ap.goto(d.first_goal)
    phases, step = fly_docking(world, "r1", ap, d, 60.0)
    return phases, step, world


@pytest.mark.parametrize("matched", [True, False])
def test_a_dock_to_a_drifting_payload_couples_only_with_its_velocity_matched(matched):
    """A 2 kg payload drifting at 4.3 cm/s. Told its velocity, the robot reaches the
    (moving) standoff, aligns on it within 1 cm, closes in at 5 cm/s relative and the
    World couples them, the payload untouched before. Without it (the old law: a fixed
    standoff where the target was) the single attempt is missed."""
    phases, step, world = dock_to_drift(matched)
    if matched:
        assert phases == ["approach", "align", "final", "docked"], phases
        st = world.stack("r1")
        assert st is not None and st.members == ("p1", "r1")
        # the joined pair moves on at about the payload's drift (momentum of 2 kg + 6 kg)
        speed = float(np.linalg.norm(world.truth_batch(("p1",)).velocity_m_s[0]))
        assert speed < 0.2
    else:
        assert phases[-1] == "failed", phases
        assert world.stack("r1") is None
        assert step is not None and step.fault is not None
        assert "p1/grip" in step.fault


def test_docking_rejects_a_bad_target_velocity():
    _world, target = drifting_payload_world()
    v = space_cobot("r1")
    with pytest.raises(ValueError, match="target_velocity_m_s"):
        Docking(
            "p1",
            "grip",
            target,
            v.ports[0],
            (1, 0, 0, 0),
            0.0,
            target_velocity_m_s=(math.nan, 0, 0),
        )


def test_the_world_arms_a_hulks_free_ports_and_describes_every_bodys_twist():
    """``sim/world`` op ``arm``: a robot without an agent has its free ports armed (all,
    or those named), a robot whose agent is there is refused (it arms its own), an
    unknown port is named; ``describe`` carries each body's true velocity."""
    from cobot import wire
    from sim.queries import WorldQueries

    world, _target = drifting_payload_world()
    world.add_robot("r2", space_cobot("r2"), [1.5, 1.5, 1.0])
    q = WorldQueries(world, (0.0, 0.0, 0.0, 0.0), None, lambda: None, lambda: "{}",
                     has_agent=lambda r: r == "r2")  # fmt: skip
    rep = q.apply(wire.WorldRequest(op="arm", body_id="r1", requester="fleet"))
    assert rep.ok and world.armed_ports("r1") == ("bottom", "top")
    assert q.hulk_armed == {"r1"}
    rep = q.apply(wire.WorldRequest(op="arm", body_id="r1", ports=("top",), armed=False))
    assert rep.ok and world.armed_ports("r1") == ("bottom",)
    rep = q.apply(wire.WorldRequest(op="arm", body_id="r2"))
    assert not rep.ok and "has an agent" in rep.reason and world.armed_ports("r2") == ()
    rep = q.apply(wire.WorldRequest(op="arm", body_id="r1", ports=("side",)))
    assert not rep.ok and "'side'" in rep.reason
    rep = q.apply(wire.WorldRequest(op="arm", body_id="p1"))
    assert not rep.ok and "not a robot" in rep.reason
    d = q.apply(wire.WorldRequest(op="describe"))
    vel = {b.body_id: b.velocity_m_s for b in d.bodies}
    np.testing.assert_allclose(vel["p1"], DRIFT, atol=1e-9)
    np.testing.assert_allclose(vel["r1"], 0.0, atol=1e-9)
