"""The agent's :class:`cobot.wire.Status`: a pure function of a snapshot.

The agent reads what a status needs under its lock into a :class:`StatusInputs`
(built by keyword) and :func:`status_of` turns it into the message, so the rules
(which mode wins, which goal and goal number a dock or undock job reports, the
faults) are tested without a process or a session.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from cobot import wire
from robot_agent.agent_core import Job, JobKind, JobState, Mode, Snapshot
from robot_agent.autopilot import Goal
from robot_agent.blocked import Diagnosis
from robot_agent.rotor_watch import RotorLoss


@dataclass(frozen=True, kw_only=True)
class JobReport:
    """What a dock or undock job reports instead of the autopilot's goal."""

    kind: JobKind
    state: JobState
    fault: str | None
    seq: int
    task_id: str | None
    goal: Goal | None  # the docking leg flown now (None: undock, or docked)

    @staticmethod
    def of(job: Job | None) -> JobReport | None:
        """The report of ``job`` (None: no job)."""
        if job is None:
            return None
        goal = None
        d = job.docking
        if d is not None and d.phase != "docked":
            goal = d.contact_goal if d.phase in ("final", "confirm") else d.standoff_goal
        return JobReport(
            kind=job.kind,
            state=job.state,
            fault=job.fault,
            seq=job.seq,
            task_id=job.task_id,
            goal=goal,
        )


@dataclass(frozen=True, kw_only=True)
class StatusInputs:
    """Everything a status is made of, read at one instant.

    Parameters
    ----------
    robot_id : the robot.
    snap : the last control step's snapshot.
    seq_offset : goal numbers carried over (restarts, undocks, take-overs).
    seq_now : the autopilot's goal number plus ``seq_offset``.
    busy : the autopilot has a goal or queued goals.
    commanded : a task has been accepted since start.
    job : the dock/undock job's report, or None.
    sensor_gap_s : wall seconds since the last sensors, s.
    sensor_timeout_s : a gap above this is ``no_sensors``, s.
    mode : overrides the computed mode (e.g. ``off`` at close); None: computed.
    rotors : what failed rotors cost it (None: none failed).
    """

    robot_id: str
    snap: Snapshot
    seq_offset: int
    seq_now: int
    busy: bool
    commanded: bool
    job: JobReport | None
    sensor_gap_s: float
    sensor_timeout_s: float
    mode: Mode | None = None
    rotors: RotorLoss | None = None


def mode_of(s: StatusInputs) -> tuple[Mode, list[str]]:
    """The mode (the stack's first, then a job's, then the goals'; ``no_sensors``
    over all) and the faults that come with it."""
    faults: list[str] = []
    if s.mode is not None:
        return s.mode, faults
    mode: Mode = "goto" if s.busy else ("hold" if s.commanded else "idle")
    if s.snap.mode is not None:
        mode = s.snap.mode  # docked, charging, stacked
    elif s.job is not None and s.job.state == "active":
        mode = "docking" if s.job.kind == "dock" else "undocking"
    if s.sensor_gap_s > s.sensor_timeout_s:
        mode = "no_sensors"
        faults.append(f"no sensors for {s.sensor_gap_s:.1f} s")
    return mode, faults


def status_of(s: StatusInputs) -> wire.Status:
    """The :class:`cobot.wire.Status` of ``s`` (pure)."""
    mode, faults = mode_of(s)
    snap = s.snap
    if snap.late:
        faults.append(f"late neighbour states: {', '.join(snap.late)}")
    out = snap.out
    goal = None if out is None else out.goal
    goal_state = "none" if out is None else out.goal_state
    goal_seq = 0 if out is None else out.goal_seq + s.seq_offset
    if snap.stack_role != "none" and out is None:
        goal_seq = s.seq_now
    task_id = None if goal is None else goal.task_id
    if s.job is not None:
        goal_state, goal_seq, task_id, goal = s.job.state, s.job.seq, s.job.task_id, s.job.goal
        if s.job.fault is not None:
            faults.append(s.job.fault)
    lost = s.rotors
    if lost is not None:
        faults += lost.faults()
    return wire.Status(
        robot_id=s.robot_id,
        time_s=snap.time_s,
        mode=mode,
        tick=snap.tick,
        task_id=task_id,
        goal_position_m=None if goal is None else goal.position_m,
        goal_quat_wxyz=None if goal is None else goal.quat_wxyz,
        position_error_m=None if out is None else out.position_error_m,
        attitude_error_rad=None if out is None else min(out.attitude_error_rad, math.pi),
        saturation=None if out is None else out.saturation,
        battery_soc=snap.battery_soc,
        health="degraded" if faults else "ok",
        faults=tuple(f[: wire.MAX_STR_LEN] for f in faults),
        stack_role=snap.stack_role,
        stack_id=snap.stack_id,
        sensor_gap_s=s.sensor_gap_s,
        goal_state=goal_state,
        goal_seq=goal_seq,
        failed_rotors=() if lost is None else lost.failed,
        actuation_rank=None if lost is None else lost.rank,
        lost_wrench=() if lost is None else lost.lost_wrench,
        rescue=lost is not None and lost.rank < 6,
        blocked=blocked_of(snap.blocked),
    )


def blocked_of(d: Diagnosis | None) -> wire.Blocked | None:
    """The wire's ``Status.blocked`` of a diagnosis: a wall's name goes into the
    constraint (the body id is empty for a wall), ``stalled`` (nothing binds) is
    ``unknown`` with no body and distance 0 (never NaN)."""
    if d is None:
        return None
    dist = d.distance_m if math.isfinite(d.distance_m) and d.distance_m >= 0 else 0.0
    kind = d.kind if d.kind in ("robot", "obstacle", "wall") else "unknown"
    body = d.body_id if kind in ("robot", "obstacle") and d.body_id else ""
    return wire.Blocked(
        kind=kind,  # type: ignore[arg-type]
        body_id=body,
        distance_m=dist,
        constraint=d.constraint[:128],
        since_s=max(0.0, d.since_s),
    )
