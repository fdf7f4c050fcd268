"""The agent's rooms in-process, without a session: the status as a pure function of
its inputs, the task desk's decisions (replies, jobs, the world-link work they
ask for), the stack follower's pure helpers."""

from __future__ import annotations

import numpy as np
import pytest

from cobot import wire
from cobot.scenario import ModuleBox
from cobot.state import RigidBodyState
from cobot.vehicle import space_cobot
from robot_agent.agent_core import (
    ArmRemote,
    Flight,
    Job,
    PrepareDock,
    PrepResult,
    Snapshot,
    Uncouple,
    WorldCache,
)
from robot_agent.agent_status import JobReport, StatusInputs, status_of
from robot_agent.autopilot import Autopilot, AutopilotParams
from robot_agent.docking import port_pose
from robot_agent.stack_follower import with_stack
from robot_agent.task_desk import Decision, TaskDesk

RID = "r1"
PERIOD_S = 0.01


def inputs(**kw: object) -> StatusInputs:
    base: dict[str, object] = dict(
        robot_id=RID,
        snap=Snapshot(),
        seq_offset=0,
        seq_now=0,
        busy=False,
        commanded=False,
        job=None,
        sensor_gap_s=0.0,
        sensor_timeout_s=0.5,
    )
    base.update(kw)
    return StatusInputs(**base)  # type: ignore[arg-type]


# ----------------------------------------------------------------- status


def test_status_modes_in_their_order_of_precedence() -> None:
    assert status_of(inputs()).mode == "idle"
    assert status_of(inputs(commanded=True)).mode == "hold"
    assert status_of(inputs(commanded=True, busy=True)).mode == "goto"
    job = JobReport(kind="undock", state="active", fault=None, seq=3, task_id="u", goal=None)
    assert status_of(inputs(busy=True, job=job)).mode == "undocking"
    # The stack's mode wins over the job's and the goals'.
    s = status_of(inputs(busy=True, job=job, snap=Snapshot(mode="charging")))
    assert s.mode == "charging" and s.health == "ok" and s.faults == ()
    # No sensors wins over all, and is a fault.
    s = status_of(inputs(busy=True, snap=Snapshot(mode="docked"), sensor_gap_s=0.75))
    assert s.mode == "no_sensors" and s.health == "degraded"
    assert s.faults == ("no sensors for 0.8 s",) and s.sensor_gap_s == 0.75
    # An explicit mode (the last status, at close) is taken as it is.
    s = status_of(inputs(sensor_gap_s=9.0, mode="off"))
    assert s.mode == "off" and s.faults == () and s.health == "ok"


def test_status_reports_a_job_over_the_goals_and_counts_late_neighbours() -> None:
    snap = Snapshot(tick=12, time_s=0.12, battery_soc=0.8, late=("r2", "r3"))
    job = JobReport(
        kind="dock", state="failed", fault="dock d1/top: refused", seq=4, task_id="t9", goal=None
    )
    s = status_of(inputs(snap=snap, job=job, seq_offset=2, seq_now=7))
    assert (s.goal_state, s.goal_seq, s.task_id) == ("failed", 4, "t9")
    assert s.faults == ("late neighbour states: r2, r3", "dock d1/top: refused")
    assert (s.tick, s.time_s, s.battery_soc, s.health) == (12, 0.12, 0.8, "degraded")
    assert s.position_error_m is None and s.goal_position_m is None
    # A stack member (no autopilot output of its own) reports the goal numbering.
    member = Snapshot(stack_role="member", stack_id="s1", mode="stacked")
    s = status_of(inputs(snap=member, seq_offset=2, seq_now=7))
    assert (s.goal_seq, s.goal_state, s.stack_role, s.stack_id) == (7, "none", "member", "s1")
    assert status_of(inputs(seq_now=7)).goal_seq == 0  # solo, no output yet


def test_job_report_shows_the_docking_leg_flown() -> None:
    assert JobReport.of(None) is None
    rep = JobReport.of(Job("undock", 1, "u1", 5))
    assert (
        rep is not None
        and rep.goal is None
        and (rep.kind, rep.state, rep.seq)
        == (
            "undock",
            "active",
            5,
        )
    )


# ----------------------------------------------------------------- the task desk


def make_desk(world: WorldCache | None = None) -> tuple[TaskDesk, Flight]:
    vehicle = space_cobot(RID)
    params = AutopilotParams()
    module = ModuleBox()
    flight = Flight(Autopilot(vehicle, params, module, control_period_s=PERIOD_S))
    cache = world or WorldCache()
    desk = TaskDesk(
        RID,
        vehicle,
        module,
        params,
        0.5,
        flight,
        lambda: cache,
        lambda: {RID: vehicle},
        lambda: 0.0,
    )
    return desk, flight


def goto(x: float, **kw: object) -> wire.TaskRequest:
    return wire.TaskRequest(
        op="goto", task_id="g", position_m=(x, 0.0, 1.0), quat_wxyz=(1.0, 0.0, 0.0, 0.0), **kw
    )


def seen_at(flight: Flight, p: tuple[float, float, float], tick: int = 3) -> None:
    est = RigidBodyState(np.array(p), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))
    flight.snap = Snapshot(tick=tick, time_s=tick * PERIOD_S, estimate=est)


def test_goals_are_numbered_and_checked_against_the_module() -> None:
    desk, flight = make_desk()
    d = desk.on_task(goto(1.0))
    assert isinstance(d, Decision) and d.accepted and d.work == ()
    assert d.reply.ok and d.reply.detail["goal_seq"] == 1 and d.reply.detail["time_s"] == 0.0
    desk.seq_offset = 10  # e.g. after a restart: numbering carries on
    d = desk.on_task(goto(2.0, queue=True))
    assert d.reply.detail["goal_seq"] == 12  # (both wait for the first update)
    assert [g.position_m[0] for g in flight.autopilot.queued] == [1.0, 2.0]
    d = desk.on_task(goto(9.0))
    assert not d.accepted and not d.reply.ok and d.reply.reason.startswith("position_m:")
    d = desk.on_task(wire.TaskRequest(op="cancel", task_id="nope"))
    assert d.accepted and d.reply.detail["cancelled"] is False
    assert desk.commanded


def test_bids_are_no_tasks_and_need_sensors() -> None:
    desk, _ = make_desk()
    spec = wire.TaskSpec(task_id="b1", kind="inspect", position_m=(1.0, 0.0, 1.0))
    d = desk.on_task(wire.TaskRequest(op="bid", task_id="b1", task=spec))
    assert not d.accepted and d.reply.reason == "bid: no sensors"


def test_arm_and_undock_change_the_armed_ports_and_ask_for_an_uncouple() -> None:
    desk, flight = make_desk()
    d = desk.on_task(wire.TaskRequest(op="arm", port="nose", armed=True))
    assert not d.reply.ok and d.reply.reason.startswith("port:")
    d = desk.on_task(wire.TaskRequest(op="arm", port="top", armed=True, target_id="r2"))
    assert d.accepted and list(d.reply.detail["armed_ports"]) == ["top"]
    assert desk.armed_now() == ("top",) and desk.ignored() == {"r2"}
    d = desk.on_task(wire.TaskRequest(op="undock", task_id="u"))
    assert not d.reply.ok and d.reply.reason == "undock: not coupled"
    flight.coupling = wire.Coupling(
        stack_id="s1",
        members=(RID, "r2"),
        member_kinds=("robot", "robot"),
        member_position_m=((0.0, 0.0, 0.0), (0.0, 0.0, 0.28)),
        member_quat_wxyz=((1.0, 0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)),
        links=(wire.CouplingLink(body_a=RID, port_a="top", body_b="r2", port_b="bottom"),),
    )
    d = desk.on_task(wire.TaskRequest(op="undock", task_id="u", target_id="r3"))
    assert d.reply.reason == "undock: not coupled to 'r3'"
    d = desk.on_task(wire.TaskRequest(op="undock", task_id="u", target_id="r2"))
    assert d.accepted and d.reply.detail["goal_seq"] == 1 and desk.seq_offset == 1
    assert desk.armed_now() == ()  # disarmed while the undock is under way
    assert desk.reported("reached", 0) == ("active", 1)
    assert desk.after_publish() == (Uncouple(desk.job.ident, "r2", 0.05),)  # type: ignore[union-attr]
    assert desk.after_publish() == ()  # once
    desk.uncoupled()
    assert desk.job is not None and desk.job.state == "reached"


def world_with(target_id: str, p: tuple[float, float, float]) -> WorldCache:
    body = wire.BodyInfo(
        body_id=target_id,
        kind="robot",
        position_m=p,
        quat_wxyz=(1.0, 0.0, 0.0, 0.0),
        vehicle=space_cobot(target_id),
    )
    return WorldCache({target_id: body}, (), True)


def test_dock_asks_the_world_link_for_the_target_and_a_new_goal_disarms_it() -> None:
    desk, flight = make_desk()
    d = desk.on_task(wire.TaskRequest(op="dock", task_id="d", target_id="r2"))
    assert d.reply.reason == "dock: the world is not described yet, try again"
    desk, flight = make_desk(world_with("r2", (0.0, 0.0, 2.5)))
    d = desk.on_task(wire.TaskRequest(op="dock", task_id="d", target_id=RID))
    assert d.reply.reason == "target_id: a robot cannot dock to itself"
    d = desk.on_task(wire.TaskRequest(op="dock", task_id="d", target_id="r2"))
    assert d.reply.reason == "dock: the robot's own pose is not known yet, try again"
    seen_at(flight, (0.0, 0.0, 1.0))
    d = desk.on_task(wire.TaskRequest(op="dock", task_id="d", target_id="r2"))
    assert d.accepted, d.reply.reason
    # Below the target: its bottom port, our top one.
    assert (d.reply.detail["target_port"], d.reply.detail["port"]) == ("bottom", "top")
    job = desk.job
    assert job is not None and job.kind == "dock" and not job.ready
    assert d.work == (PrepareDock(job.ident, "r2", "bottom", "robot"),)
    # Not queued behind a goal.
    d2 = desk.on_task(wire.TaskRequest(op="dock", task_id="d", target_id="r2", queue=True))
    assert not d2.reply.ok and "cannot be queued" in d2.reply.reason
    # The world link's answer makes it ready; a new goal then tells r2 we are not coming.
    pose = port_pose((0.0, 0.0, 2.5), (1.0, 0.0, 0.0, 0.0), space_cobot("r2").port("bottom"))
    desk.take_results(flight.autopilot, [PrepResult(job.ident, pose, None)], [])
    assert job.ready and job.state == "active"
    d = desk.on_task(goto(1.0))
    assert d.accepted and d.work == (ArmRemote("r2", "bottom", False),) and desk.job is None


def test_a_dock_without_its_target_pose_fails_and_holds() -> None:
    desk, flight = make_desk(world_with("r2", (0.0, 0.0, 2.5)))
    seen_at(flight, (0.0, 0.0, 1.0))
    desk.on_task(wire.TaskRequest(op="dock", task_id="d", target_id="r2"))
    job = desk.job
    assert job is not None
    desk.take_results(flight.autopilot, [PrepResult(job.ident + 1, None, "stale")], [])
    assert job.state == "active"  # another job's answer
    desk.take_results(flight.autopilot, [PrepResult(job.ident, None, "dock r2/bottom: gone")], [])
    assert (job.state, job.fault) == ("failed", "dock r2/bottom: gone")
    assert desk.end_job() == ()  # never armed: nothing to tell r2


def test_with_stack_keeps_the_snapshot_unless_the_stack_changed() -> None:
    snap = Snapshot(tick=1, mode="charging")
    assert with_stack(snap, None) is snap
    snap2 = Snapshot(tick=1, stack_role="leader", stack_id="s1", mode="docked")
    out = with_stack(snap2, None)
    assert (out.stack_role, out.stack_id, out.mode, out.tick) == ("none", None, None, 1)


# ----------------------------------------------------------------- the stack follower


def pair(stack_id: str = "s1") -> wire.Coupling:
    """r1 below r2, r1's top port on r2's bottom one."""
    return wire.Coupling(
        stack_id=stack_id,
        members=("r1", "r2"),
        member_kinds=("robot", "robot"),
        member_position_m=((0.0, 0.0, 0.0), (0.0, 0.0, 0.28)),
        member_quat_wxyz=((1.0, 0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)),
        links=(wire.CouplingLink(body_a="r1", port_a="top", body_b="r2", port_b="bottom"),),
    )


def test_the_follower_flies_a_stack_elects_and_takes_over_with_the_goal_numbers() -> None:
    from robot_agent.stack_follower import StackFollower

    own = space_cobot("r2")
    vehicles = {"r1": space_cobot("r1"), "r2": own}
    flight = Flight(Autopilot(own, AutopilotParams(), ModuleBox(), control_period_s=PERIOD_S))
    last = wire.StackAllocation(
        stack_id="s1",
        tick=7,
        leader="r1",
        members=(
            wire.MemberCommands(robot_id="r1", commands=(0.0,) * 6),
            wire.MemberCommands(robot_id="r2", commands=(0.0,) * 6),
        ),
        goals=(
            wire.StackGoal(
                frame_id="r1",
                position_m=(1.0, 0.0, 1.0),
                quat_wxyz=(1.0, 0.0, 0.0, 0.0),
                tolerance_m=0.05,
                tolerance_rad=0.1,
                hold_s=0.5,
            ),
        ),
        goal_seq=5,
    )
    # keyed by stack and the leader it claims: a successor asks for the old leader's
    follower = StackFollower(
        "r2", own, lambda: vehicles, lambda sid, leader: {("s1", "r1"): last}.get((sid, leader))
    )
    both = frozenset({"r1", "r2"})
    out = follower.follow(flight, pair(), both, both)
    assert out.new_stack and out.view is flight.view and out.view is not None
    assert (out.view.role, out.view.leader, out.view.anchored) == ("member", "r1", False)
    assert flight.view.model.assembly.mass.mass_kg == pytest.approx(2 * own.mass.mass_kg)
    again = follower.follow(flight, pair(), both, both)
    assert not (again.new_stack or again.took_over or again.uncoupled) and again.view is out.view
    # r1's token goes: r2 leads, flying r1's goal re-expressed in its own frame.
    gone = follower.follow(flight, pair(), frozenset({"r2"}), both)
    assert gone.took_over and gone.view is not None and gone.view.role == "leader"
    ap = flight.autopilot
    goal = ap.goal if ap.goal is not None else ap.queued[0]
    assert goal.position_m == pytest.approx((1.0, 0.0, 1.0 + 0.28))  # r2 sits 0.28 m above r1
    assert gone.seq_offset == 5 - ap.goal_seq - 1  # the next goal number is the old leader's
    assert (follower.takeovers, follower.stack_changes) == (1, 1)
    solo = follower.follow(flight, None, frozenset({"r2"}), both)
    assert solo.uncoupled and solo.view is None and flight.view is None
    assert flight.coupling is None and follower.stack_changes == 2
