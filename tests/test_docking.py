"""The docking manoeuvre's pure parts (port geometry, the phase machine) and the
manoeuvre flown in-process against the simulator's World (its coupling rule)."""

from __future__ import annotations

import math
import signal

import numpy as np
import pytest
import zenoh
from cobot_procs import wait_until
from test_agent import KEYS, AgentProc, StatusLog, TruthLog, goto, sim_proc, task, write

from cobot import net, so3, wire
from cobot.scenario import ModuleBox
from cobot.vehicle import Port, space_cobot
from robot_agent.autopilot import Autopilot, AutopilotParams, Goal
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
# Flown in-process against the simulator's World (its coupling rule, welds, events)
# ---------------------------------------------------------------------------


def world_coupling(world: World, rid: str) -> wire.Coupling | None:
    """``Sensors.coupling`` as the simulator builds it from :meth:`World.stack`."""
    st = world.stack(rid)
    if st is None:
        return None
    return wire.Coupling(
        stack_id=st.stack_id,
        members=st.members,
        member_kinds=st.kinds,
        member_position_m=tuple(map(tuple, np.asarray(st.position_m).tolist())),
        member_quat_wxyz=tuple(map(tuple, np.asarray(st.quat_wxyz).tolist())),
        links=tuple(
            wire.CouplingLink(body_a=x.body_a, port_a=x.port_a, body_b=x.body_b, port_b=x.port_b)
            for x in st.links
        ),
    )


def fly_docking(
    world: World, rid: str, ap: Autopilot, d: Docking, seconds: float, arm: bool = True
):
    """The agent's loop around the machine: update, step the machine on the world's
    events, arm the port for the final leg (unless not ``arm``), fly its goals."""
    phases: list[str] = []
    events: list = []
    step = None
    for _ in range(int(seconds / world.config.control_period_s)):
        s = world.sensors(rid)
        walls = True if step is None else step.walls
        out = ap.update(s.time_s, s.state, walls=walls)
        coupled = any(e.kind == "coupled" and d.target_id in e.bodies for e in events)
        contact = next((str(e.detail.get("reason")) for e in events if e.kind == "contact"), None)
        step = d.step(
            s.time_s,
            out.estimate.position_m,
            out.estimate.quat_wxyz,
            out.goal_state,
            coupled=coupled,
            contact=contact,
        )
        if step.new_goal:
            ap.retarget(step.goal)
        if not phases or phases[-1] != step.phase:
            phases.append(step.phase)
        if d.done:
            break
        world.set_armed(rid, (d.own_port.name,) if step.armed and arm else ())
        events = list(world.step({rid: out.commands}))
    return phases, step


def test_a_robot_grasps_a_payload_on_its_side_and_the_world_couples_them():
    """From 1.4 m away and turned 60 deg, the robot reaches the standoff off a payload
    lying on its side, aligns and closes in at 5 cm/s; the simulator's coupling rule
    joins them (its ``coupled`` event) and the payload was not touched before that."""
    world = World(WorldConfig())
    v = space_cobot("r1")
    world.add_robot("r1", v, [-0.8, 0.3, 1.0], quat_deg((0, 0, 60)))
    world.add_payload("p1", 2.0, 0.15, [0.6, 0.0, 1.0], quat_deg((0, -90, 0)))
    p, n = world.port_pose("p1", "grip")
    target = PortPose(tuple(p), tuple(n))
    np.testing.assert_allclose(target.normal, [-1, 0, 0], atol=1e-12)
    ap = Autopilot(v, AutopilotParams(), ModuleBox())
    q0 = world.sensors("r1").state.quat_wxyz
    port = v.port(choose_own_port(v, target, q0, "payload"))
    d = Docking("p1", "grip", target, port, q0, 0.0, DockingParams(), "t1")
    ap.goto(d.first_goal)
    phases, step = fly_docking(world, "r1", ap, d, 60.0)
    assert phases == ["approach", "align", "final", "docked"], phases
    assert step.state == "reached" and ap.goal_seq == 1  # one goal number for the task
    st = world.stack("r1")
    assert st is not None and st.members == ("p1", "r1") and not st.anchored


def test_a_robot_docks_to_a_dock_from_a_turned_start():
    """A dock on the floor (port axis up): the robot turns its bottom port down, aligns
    on the axis and docks; the stack is anchored."""
    world = World(WorldConfig())
    v = space_cobot("r1")
    world.add_dock("d1", (1.0, 0.5, -0.85), (0.0, 0.0, 1.0))
    world.add_robot("r1", v, [0.0, 0.0, 0.5], quat_deg((20, 0, -40)))
    p, n = world.port_pose("d1", "dock")
    target = PortPose(tuple(p), tuple(n))
    ap = Autopilot(v, AutopilotParams(), ModuleBox())
    q0 = world.sensors("r1").state.quat_wxyz
    port = v.port(choose_own_port(v, target, q0, "dock"))
    assert port.name == "bottom"
    d = Docking("d1", "dock", target, port, q0, 0.0, DockingParams(), "t1")
    ap.goto(d.first_goal)
    phases, step = fly_docking(world, "r1", ap, d, 60.0)
    assert phases[-1] == "docked", phases
    assert world.stack("r1").anchored


def test_an_unarmed_port_never_couples_the_machine_retries_then_fails_naming_it():
    """The own port is never armed: at the contact pose nothing couples, so after the
    confirm wait the machine backs off, retries once, then gives up naming why (the
    touching geoms of the contact pose make no contact event: they only meet)."""
    world = World(WorldConfig())
    v = space_cobot("r1")
    world.add_payload("p1", 2.0, 0.15, [0.6, 0.0, 1.0], quat_deg((0, -90, 0)))
    world.add_robot("r1", v, [-0.3, 0.0, 1.0])
    p, n = world.port_pose("p1", "grip")
    target = PortPose(tuple(p), tuple(n))
    ap = Autopilot(v, AutopilotParams(), ModuleBox())
    q0 = world.sensors("r1").state.quat_wxyz
    params = DockingParams(retries=1)
    d = Docking("p1", "grip", target, v.port("top"), q0, 0.0, params, "t1")
    ap.goto(d.first_goal)
    phases, step = fly_docking(world, "r1", ap, d, 120.0, arm=False)
    assert step.state == "failed", phases
    assert step.fault == (
        "dock p1/grip: failed after 2 attempts, last: no coupling within 3 s at the contact pose"
    )
    assert "backoff" in phases and "retry" in phases
    assert world.stack("r1") is None


# ---------------------------------------------------------------------------
# End to end: cobot sim + cobot agent processes over Zenoh, lockstep
# ---------------------------------------------------------------------------

GRASP = """
    name = "grasp"
    seed = 3
    [world]
    noise = "paper"
    [[robots]]
    id = "r1"
    position_m = [-1.0, 0.3, 1.0]
    attitude_deg = [0.0, 0.0, 40.0]
    [[payloads]]
    id = "p1"
    mass_kg = 3.0
    radius_m = 0.15
    position_m = [0.3, 0.0, 1.0]
    port_position_m = [-0.15, 0.0, 0.0]
    port_axis = [-1.0, 0.0, 0.0]
"""


class EventLog:
    """Every simulator event."""

    def __init__(self, session: zenoh.Session) -> None:
        self.items: list[wire.Event] = []
        self.drops = net.DropCounter()
        self.sub = session.declare_subscriber(
            KEYS.events(), net.guarded(lambda k, m: self.items.append(m), wire.Event, self.drops)
        )

    def of(self, kind: str) -> list[wire.Event]:
        return [e for e in list(self.items) if e.kind == kind]

    def close(self) -> None:
        self.sub.undeclare()
        assert self.drops.total == 0


def test_e2e_a_robot_grasps_a_payload_carries_it_and_lets_go(router, session, tmp_path):
    """Lockstep, paper noise: the agent docks r1 to the payload's grip (the sim's
    coupled event names both and the ports), flies the pair to a goal as one body
    (the declared 3 kg in its model), then undocks (uncoupled event) and holds."""
    f = write(tmp_path, "grasp.toml", GRASP)
    truth = TruthLog(session)
    events = EventLog(session)
    status = StatusLog(session, "r1")
    sim = sim_proc(f, router, 90.0)
    agent = AgentProc(router, "r1", "--await-task", "--neighbour-wait-ms", "5000")
    try:
        r = task(session, "r1", op="dock", task_id="grab", target_id="p1")
        assert r.ok, r.reason
        assert r.detail["port"] == "top" and r.detail["target_port"] == "grip"
        assert r.detail["goal_seq"] == 1
        st = status.wait_for(lambda s: s.goal_state == "reached" and s.task_id == "grab", 60)
        assert st.stack_role == "leader" and st.stack_id == "stack-p1"
        coupled = events.of("coupled")
        assert len(coupled) == 1 and set(coupled[0].bodies) == {"r1", "p1"}
        assert coupled[0].detail["relative_speed_m_s"] <= 0.15
        # a goal for the pair (r1's frame): a turn and a move with the payload
        q = tuple(so3.rot_to_quat(so3.euler_xyz_to_rot((0.0, 0.0, -30.0))).tolist())
        goal = Goal((0.5, -0.5, 1.4), q, tolerance_m=0.05, hold_s=0.3, task_id="carry")
        r = goto(session, "r1", goal)
        assert r.ok and r.detail["goal_seq"] == 2
        st = status.wait_for(lambda s: s.goal_state == "reached" and s.task_id == "carry", 60)
        k = st.tick
        assert wait_until(lambda: k in truth.frames, 10)
        fr = truth.frames[k]
        i = fr.body_ids.index("r1")
        assert np.linalg.norm(np.array(fr.position_m[i]) - goal.position_m) < goal.tolerance_m
        r = task(session, "r1", op="undock", task_id="drop")
        assert r.ok and r.detail["goal_seq"] == 3
        st = status.wait_for(lambda s: s.goal_state == "reached" and s.task_id == "drop", 30)
        assert st.stack_role == "none" and st.mode == "hold"
        un = events.of("uncoupled")
        assert len(un) == 1 and set(un[0].bodies) == {"r1", "p1"}
        r = task(session, "r1", op="undock")
        assert not r.ok and r.reason == "undock: not coupled"
    finally:
        stats = agent.stop_ok()
        sim.stop()
        for x in (status, events, truth):
            x.close()
    assert stats["dropped"] == 0 and stats["update_errors"] == 0, stats


ROBOT_ON_ROBOT = """
    name = "stack"
    seed = 5
    [world]
    noise = "none"
    [[robots]]
    id = "a"
    position_m = [0.0, 0.0, 0.6]
    [[robots]]
    id = "b"
    position_m = [0.8, 0.3, 1.6]
    attitude_deg = [0.0, 0.0, 30.0]
"""


def test_e2e_a_robot_stacks_onto_another_they_fly_as_one_and_the_member_takes_over(
    router, session, tmp_path
):
    """b docks its bottom port onto a's top port (a arms it when b asks); the stack
    (leader a, the lower id) flies to a goal; a's agent is SIGKILLed on the way: b
    takes over and the stack reaches a's goal on the ground truth."""
    f = write(tmp_path, "stack.toml", ROBOT_ON_ROBOT)
    truth = TruthLog(session)
    events = EventLog(session)
    status = {r: StatusLog(session, r) for r in "ab"}
    sim = sim_proc(f, router, 120.0)
    agents = {r: AgentProc(router, r, "--await-task", "--neighbour-wait-ms", "5000") for r in "ab"}
    try:
        assert task(session, "a", op="hold", task_id="wait").ok
        r = task(session, "b", op="dock", task_id="stack", target_id="a", port="bottom")
        assert r.ok and r.detail["target_port"] == "top", r
        status["b"].wait_for(lambda s: s.goal_state == "reached" and s.task_id == "stack", 60)
        coupled = events.of("coupled")
        assert len(coupled) == 1 and set(coupled[0].bodies) == {"a", "b"}
        st = status["a"].wait_for(lambda s: s.stack_role == "leader", 10)
        assert st.stack_id == "stack-a"
        r = goto(session, "b", Goal((0.0, 0.0, 1.0)))
        assert not r.ok and r.reason == "stacked: send goals to leader a"
        goal = Goal((-0.8, 0.6, 1.0), tolerance_m=0.05, hold_s=0.3, task_id="go")
        assert goto(session, "a", goal).ok
        assert wait_until(lambda: status["a"].items[-1].goal_state == "active", 10)
        k0 = max(truth.frames)
        assert wait_until(lambda: max(truth.frames) > k0 + 200, 30)  # on the way
        agents["a"].stop(signal.SIGKILL)
        st = status["b"].wait_for(lambda s: s.goal_state == "reached" and s.task_id == "go", 60)
        assert st.stack_role == "leader"
        k = st.tick
        assert wait_until(lambda: k in truth.frames, 10)
        fr = truth.frames[k]
        i = fr.body_ids.index("a")
        assert np.linalg.norm(np.array(fr.position_m[i]) - goal.position_m) < goal.tolerance_m
    finally:
        stats = agents["b"].stop_ok()
        agents["a"].stop()
        sim.stop()
        for x in (*status.values(), events, truth):
            x.close()
    assert stats["takeovers"] == 1 and stats["update_errors"] == 0, stats


DOCKED = """
    name = "docked"
    seed = 2
    [world]
    noise = "none"
    [[docks]]
    id = "d1"
    port_position_m = [0.0, 0.0, -0.7]
    port_axis = [0.0, 0.0, 1.0]
    [[robots]]
    id = "r1"
    position_m = [0.1, 0.0, -0.3]
    initial_soc = 0.5
"""


def test_e2e_a_docked_robot_charges_with_its_motors_off_and_takes_only_undock(
    router, session, tmp_path
):
    """Docked to a powered dock (a short standoff): motors off, mode charging, goals
    refused until it undocks; undock separates it (uncoupled event) and it holds."""
    f = write(tmp_path, "docked.toml", DOCKED)
    events = EventLog(session)
    status = StatusLog(session, "r1")
    motors: list[wire.Motors] = []
    drops = net.DropCounter()
    sub = session.declare_subscriber(
        KEYS.motors("r1"), net.guarded(lambda k, m: motors.append(m), wire.Motors, drops)
    )
    sim = sim_proc(f, router, 60.0)
    agent = AgentProc(router, "r1", "--await-task", "--neighbour-wait-ms", "5000")
    try:
        r = task(session, "r1", op="dock", task_id="park", target_id="d1", standoff_m=0.15)
        assert r.ok and r.detail["port"] == "bottom" and r.detail["target_port"] == "dock", r
        st = status.wait_for(lambda s: s.mode == "charging", 40)
        assert (st.goal_state, st.task_id, st.stack_id) == ("reached", "park", "stack-d1")
        n = len(motors)
        assert wait_until(lambda: len(motors) > n + 20, 10)
        assert all(c == 0.0 for m in motors[-20:] for c in m.commands)
        assert motors[-1].armed_ports == ("bottom",)
        r = goto(session, "r1", Goal((0.0, 0.0, 1.0)))
        assert not r.ok and r.reason == "docked: undock first"
        assert not task(session, "r1", op="dock", target_id="d1").ok
        r = task(session, "r1", op="undock", task_id="leave")
        assert r.ok, r.reason
        st = status.wait_for(lambda s: s.goal_state == "reached" and s.task_id == "leave", 20)
        assert st.mode == "hold" and st.stack_role == "none"
        assert [set(e.bodies) for e in events.of("uncoupled")] == [{"r1", "d1"}]
        assert goto(session, "r1", Goal((0.0, 0.0, 0.5))).ok
    finally:
        agent.stop_ok()
        sim.stop()
        sub.undeclare()
        status.close()
        events.close()
    assert drops.total == 0
