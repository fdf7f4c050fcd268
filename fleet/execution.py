"""Execution of a task: its primitives one by one, each followed through the
robot's ``Status`` and the simulator's events.

One handler per primitive sends it (:attr:`Executor.SEND`), one per phase follows
it (:attr:`Executor.FOLLOW`). The :class:`Executor` is given what it talks to
(:class:`~fleet.link.Robots`), the :class:`~fleet.world_view.WorldView`, the
options and a ``save`` that commits progress; it decides by mutating the task's
:class:`Execution` and by raising :class:`StepFailed` (the task fails),
:class:`PutBack` (back to the queue) or :class:`Retry` (try again shortly).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from enum import StrEnum
from typing import Any, Protocol

from cobot import net, wire
from fleet import plan
from fleet.auction import choose_dock
from fleet.link import Robots, reason_of
from fleet.options import FleetOptions
from fleet.plan import Step
from fleet.tasks import NEAREST
from fleet.world_view import StaleWorld, WorldView

log = logging.getLogger("cobot.fleet")


class Phase(StrEnum):
    """Where the current primitive is (stored as its value)."""

    SEND = "send"  # the primitive is to be sent
    WAIT = "wait"  # for goal ``goal_seq`` to be reached
    APPROACH = "approach"  # telepresence: to the standoff
    TRACK = "track"  # telepresence: facing the target for its duration
    TIME = "time"  # a hold's duration
    SOC = "soc"  # charging to a state of charge


#: Phases that follow a goal the robot numbered.
GOAL_PHASES = (Phase.WAIT, Phase.APPROACH, Phase.TRACK)


@dataclass
class Execution:
    """Where a task's execution is: the primitives, the current one and its phase.

    Persisted (as JSON, in the ledger) at every change, so that a restarted
    manager resumes it. ``phase``: see :class:`Phase`.
    """

    steps: list[Step]
    index: int = 0
    phase: Phase = Phase.SEND
    goal_seq: int | None = None
    t0_s: float | None = None  # sim time the current phase started (robot's clock)
    dock_id: str | None = None  # the station this task reserved
    reserved_at_s: float | None = None
    last_target_m: tuple[float, float, float] | None = None
    started: bool = False  # a primitive was accepted (the task is active)
    helper: str | None = None  # a two-robot transport's second robot (the task's is the leader)
    seqs: dict[str, int] = field(default_factory=dict)  # robot -> newest goal number of ours
    limit_s: float | None = None  # the current goal's time limit (its planned time), sim s
    overruns: int = 0  # goals of this task that went over their limit and were sent again
    # not persisted
    next_try_wall_s: float = 0.0
    last_track_s: float | None = None  # sim time of the last re-aim check (robot's clock)
    resumed: bool = False

    def __post_init__(self) -> None:
        self.phase = Phase(self.phase)  # a bare string (e.g. a test's) names one too

    @property
    def step(self) -> Step | None:
        return self.steps[self.index] if self.index < len(self.steps) else None

    def label(self) -> str:
        s = self.step
        if s is None:
            return ""
        who = f" ({s.robot_id})" if self.helper is not None and s.robot_id else ""
        return f"{s.op} {self.index + 1}/{len(self.steps)}{who}"

    def to_json(self) -> dict[str, Any]:
        return {
            "steps": [s.to_json() for s in self.steps],
            "index": self.index,
            "phase": self.phase.value,
            "goal_seq": self.goal_seq,
            "t0_s": self.t0_s,
            "dock_id": self.dock_id,
            "reserved_at_s": self.reserved_at_s,
            "last_target_m": None if self.last_target_m is None else list(self.last_target_m),
            "started": self.started,
            "helper": self.helper,
            "seqs": dict(self.seqs),
            "limit_s": self.limit_s,
            "overruns": self.overruns,
        }

    @staticmethod
    def from_json(d: dict[str, Any]) -> Execution:
        t = d.get("last_target_m")
        return Execution(
            steps=[Step.from_json(s) for s in d.get("steps", [])],
            index=int(d.get("index", 0)),
            phase=Phase(str(d.get("phase", "send"))),
            goal_seq=d.get("goal_seq"),
            t0_s=d.get("t0_s"),
            dock_id=d.get("dock_id"),
            reserved_at_s=d.get("reserved_at_s"),
            last_target_m=None if t is None else tuple(t),  # type: ignore[arg-type]
            started=bool(d.get("started", False)),
            helper=d.get("helper"),
            seqs={str(k): int(v) for k, v in dict(d.get("seqs") or {}).items()},
            limit_s=d.get("limit_s"),
            overruns=int(d.get("overruns", 0)),
        )


class StepFailed(Exception):
    """The current primitive failed: the task fails with this reason."""


class PutBack(Exception):
    """The task cannot go on with this robot: back to the queue with this reason."""


class Retry(Exception):
    """Nothing decided yet (no answer, no free dock): try the step again shortly."""


class LegLimits(Protocol):
    """Time limits of legs from their planned time (:class:`fleet.keepalive.KeepAlive`)."""

    def leg_limit_s(
        self,
        robot_id: str,
        from_m: Sequence[float],
        to_m: Sequence[float],
        max_speed_m_s: float | None = None,
        load_kg: float = 0.0,
        extra_s: float = 0.0,
    ) -> float | None: ...


#: A goal over its time limit is sent again this many times, then the task fails (a
#: charge goes back to the queue: re-planned, maybe at the other dock).
MAX_OVERRUNS = 2
#: What one docking attempt takes besides the leg to the standoff (s): align (the
#: agent's ``align_timeout_s`` 20 s at most), the last leg (0.5 m at 0.05 m/s: 10 s),
#: confirm (3 s), the back-off after a failed contact (10 s) and slack.
DOCK_ATTEMPT_S = 45.0
#: Attempts an agent makes before it fails a dock goal itself (``1 + retries``, the
#: agents' default 2): the fleet does not cut its retries short by sending it again.
DOCK_ATTEMPTS = 3
#: What a telepresence takes besides its approach leg and its duration: the
#: settle at the standoff and the re-aims at a moving target (s).
TRACK_EXTRA_S = 30.0
#: What a dock or undock primitive takes besides its leg (s).
DOCKING_EXTRA_S = DOCK_ATTEMPT_S * DOCK_ATTEMPTS


def robots_of(task: wire.FleetTask, ex: Execution | None) -> list[str]:
    """The robots flying a task: its robot (a pair's leader), then the helper."""
    out = [] if task.robot_id is None else [task.robot_id]
    if ex is not None and ex.helper is not None and ex.helper not in out:
        out.append(ex.helper)
    return out


def step_robot(task: wire.FleetTask, ex: Execution) -> str:
    """The robot that flies the current step."""
    s = ex.step
    return (s.robot_id if s is not None else None) or task.robot_id or ""


#: Saves a task's progress: ``save(task_id, ex, activated)`` (the first accepted
#: primitive makes the task active).
Save = Callable[[str, Execution, bool], None]


@dataclass
class _Turn:
    """One call of :meth:`Executor.step`: the task, its execution, the robot's status."""

    task: wire.FleetTask
    ex: Execution
    st: wire.Status | None
    step: Step
    rid: str
    sim_now: float | None
    save: Save

    @property
    def tid(self) -> str:
        return self.task.task_id

    def saved(self) -> None:
        first = not self.ex.started
        self.ex.started = True
        self.save(self.tid, self.ex, first)

    def sent(self, rep: wire.TaskReply, phase: Phase) -> None:
        """The robot accepted the primitive: follow it in ``phase``."""
        ex = self.ex
        seq = rep.detail.get("goal_seq")
        ex.goal_seq = int(seq) if isinstance(seq, int) else None
        if ex.goal_seq is not None:
            ex.seqs[self.rid] = ex.goal_seq
        t = rep.detail.get("time_s")
        ex.t0_s = float(t) if isinstance(t, (int, float)) else self.sim_now
        ex.phase = phase
        self.saved()

    def next_step(self) -> None:
        ex = self.ex
        ex.index += 1
        ex.phase, ex.goal_seq = Phase.SEND, None
        ex.t0_s = self.sim_now
        self.saved()


class Executor:
    """Sends and follows tasks' primitives (see the module's docstring).

    Parameters
    ----------
    robots : the requests to robots and docks.
    world : the world view (poses, couplings, targets, docks).
    options : the step timeout, the reservation's length, the re-aim thresholds.
    save : commits a task's progress.
    counters : the manager's counters (``dock_already`` is counted here).
    monotonic : the clock of the retry back-off (s).
    """

    def __init__(
        self,
        robots: Robots,
        world: WorldView,
        options: FleetOptions,
        save: Save,
        counters: dict[str, int],
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        self.robots = robots
        self.world = world
        self.options = options
        self.save = save
        self.counters = counters
        self.monotonic = monotonic
        #: step limits from the planned leg time (None: ``step_timeout_s`` for all)
        self.limits: LegLimits | None = None
        self.SEND: dict[str, Callable[[_Turn], None]] = {
            "goto": self._send_goal,
            "carry": self._send_goal,
            "track": self._send_goal,
            "hold": self._send_hold,
            "reserve": self._send_reserve,
            "dock": self._send_dock,
            "charge": self._send_charge,
            "undock": self._send_undock,
            "release": self._send_release,
        }
        self.FOLLOW: dict[Phase, Callable[[_Turn, wire.Status], None]] = {
            Phase.WAIT: self._follow_wait,
            Phase.APPROACH: self._follow_approach,
            Phase.TRACK: self._follow_track,
            Phase.TIME: self._follow_time,
            Phase.SOC: self._follow_soc,
        }

    # -- after a restart

    def resume(self, task: wire.FleetTask, ex: Execution, st: wire.Status | None) -> None:
        """Reconcile a restored execution with its robot's status (the robots are
        present): carry on, take the goal it flies as this step's, or send again."""
        task_id = task.task_id
        rid = step_robot(task, ex)
        step = ex.step
        if (
            st is not None
            and st.task_id == task_id
            and ex.phase == Phase.SEND
            and step is not None
            and step.op in ("goto", "carry", "track", "dock", "undock")
            and st.goal_seq > ex.seqs.get(rid, 0)
        ):
            # killed between sending the step and storing that: the robot flies a
            # newer goal of ours than any we stored, so it is this step's
            ex.phase = Phase.APPROACH if step.op == "track" else Phase.WAIT
            ex.goal_seq = ex.seqs[rid] = st.goal_seq
            ex.t0_s = st.time_s
            self.save(task_id, ex, False)
            log.info(
                "task %s resumed on %s at %s: its goal %d was sent, not stored",
                task_id,
                rid,
                ex.label(),
                st.goal_seq,
            )
        elif st is None or st.task_id != task_id:
            if ex.phase in GOAL_PHASES:
                ex.phase = Phase.SEND  # it is not flying ours (any more): send the step again
            log.info(
                "task %s resumed on %s at %s (%s)",
                task_id,
                rid,
                ex.label(),
                "re-sent" if ex.phase == Phase.SEND else ex.phase.value,
            )
        else:
            log.info(
                "task %s resumed on %s at %s, phase %s", task_id, rid, ex.label(), ex.phase.value
            )

    def detour(
        self, task_id: str, ex: Execution, via_m: tuple[float, float, float], reason: str
    ) -> None:
        """Re-plan the current leg (goto or carry) round a blocker: the same primitive
        to ``via_m`` (same payload, speed cap and robot) goes in before it and is sent
        now; the leg follows it (sent again)."""
        step = ex.step
        if step is None or step.op not in ("goto", "carry"):
            return
        via = replace(step, position_m=via_m, quat_wxyz=None)
        ex.steps.insert(ex.index, via)
        ex.phase, ex.goal_seq, ex.limit_s = Phase.SEND, None, None
        self.save(task_id, ex, False)
        log.info("task %s: %s: %s", task_id, ex.label(), reason)

    # -- one primitive

    def step(self, task: wire.FleetTask, ex: Execution, st: wire.Status | None) -> None:
        """Send or follow the current primitive once (a retry waits 0.5 s).

        Raises
        ------
        StepFailed, PutBack
            The task fails, or goes back to the queue.
        """
        try:
            self._step(task, ex, st)
        except (Retry, StaleWorld) as exc:
            ex.next_try_wall_s = self.monotonic() + 0.5
            log.debug("task %s: %s; trying again", task.task_id, exc)

    def _step(self, task: wire.FleetTask, ex: Execution, st: wire.Status | None) -> None:
        step = ex.step
        assert step is not None
        sim_now = None if st is None else st.time_s
        turn = _Turn(task, ex, st, step, step_robot(task, ex), sim_now, self.save)
        if ex.phase != Phase.SEND and ex.t0_s is not None and sim_now is not None:
            if step.op != "charge" and self._over_limit(turn, sim_now - ex.t0_s):
                return
        if ex.phase == Phase.SEND:
            send = self.SEND.get(step.op)
            if send is None:
                raise StepFailed(f"unknown step {step.op!r}")
            send(turn)
            if ex.phase in GOAL_PHASES and ex.step is step:
                ex.limit_s = self._limit_s(turn)
            return
        if st is None:
            return
        if ex.phase in GOAL_PHASES and ex.goal_seq is not None:
            if st.goal_seq > ex.goal_seq:
                raise PutBack(
                    f"robot {turn.rid} took another goal (goal {st.goal_seq}, ours {ex.goal_seq})"
                )
            if st.goal_seq == ex.goal_seq and st.goal_state == "failed":
                faults = "; ".join(st.faults) or "no reason given"
                why = f"{ex.label()} failed on {turn.rid}: {faults}"
                if task.kind == "dock" and task.source != "client":
                    self._again(turn, why)  # a charge is tried again, never failed
                    return
                raise StepFailed(why)
        follow = self.FOLLOW.get(ex.phase)
        if follow is not None:
            follow(turn, st)

    def _over_limit(self, t: _Turn, elapsed_s: float) -> bool:
        """A goal past its planned time limit is sent again (True: it was), up to
        :data:`MAX_OVERRUNS` times; then a charge goes back to the queue and any other
        task fails. ``step_timeout_s`` bounds every primitive."""
        ex, o = t.ex, self.options
        limit = o.step_timeout_s if ex.limit_s is None else min(ex.limit_s, o.step_timeout_s)
        if elapsed_s <= limit:
            return False
        why = f"{ex.label()} took more than {limit:.0f} s"
        if ex.limit_s is not None and ex.overruns < MAX_OVERRUNS and ex.phase in GOAL_PHASES:
            self._again(t, why)
            return True
        if t.task.kind == "dock" and t.task.source != "client":
            raise PutBack(why)
        raise StepFailed(why)

    def _again(self, t: _Turn, why: str) -> None:
        """Send the current goal again (up to :data:`MAX_OVERRUNS` times), then put the
        task back in the queue (re-planned, maybe at the other dock)."""
        ex = t.ex
        if ex.overruns >= MAX_OVERRUNS:
            raise PutBack(why)
        ex.overruns += 1
        ex.phase, ex.limit_s = Phase.SEND, None
        self.save(t.tid, ex, False)
        log.warning("task %s: %s: sent again (%d of %d)", t.tid, why, ex.overruns, MAX_OVERRUNS)

    def _limit_s(self, t: _Turn) -> float | None:
        """The sent goal's time limit from its planned leg (None: unknown)."""
        if self.limits is None:
            return None
        step, pic = t.step, self.world.picture()
        here = pic.robot(t.rid).position_m
        if step.op in ("goto", "carry") and step.position_m is not None:
            pay = pic.bodies.get(step.target_id or "") if step.op == "carry" else None
            load = (pay.mass_kg or 0.0) if pay is not None else 0.0
            return self.limits.leg_limit_s(t.rid, here, step.position_m, step.max_speed_m_s, load)
        if step.op == "track" and t.ex.last_target_m is not None:
            # the approach to the standoff the track was aimed at, then its duration
            robot = pic.robot(t.rid)
            to, _ = plan.telepresence_pose(pic, robot, t.ex.last_target_m, step.standoff_m or 1.0)
            extra = float(step.duration_s or 0.0) + TRACK_EXTRA_S
            return self.limits.leg_limit_s(t.rid, here, to, step.max_speed_m_s, extra_s=extra)
        if step.op in ("dock", "undock", "tow"):
            # a tow (fleet.recovery) docks the stack with its hulk: the hulk's mass is load
            target = (t.ex.dock_id if step.op == "tow" else step.target_id) or ""
            d = pic.docks.get(target)
            b = pic.bodies.get(target)
            to = d.port_position_m if d is not None else (b.position_m if b else here)
            to = to if step.op != "undock" else here
            hulk = pic.bodies.get(step.target_id or "") if step.op == "tow" else None
            load = (hulk.mass_kg or 0.0) if hulk is not None else 0.0
            return self.limits.leg_limit_s(t.rid, here, to, load_kg=load, extra_s=DOCKING_EXTRA_S)
        return None

    def goal_reply(self, rid: str, req: wire.TaskRequest, what: str) -> wire.TaskReply:
        """Ask ``rid`` for a goal; its accepting reply. Raises StepFailed (refused) or
        Retry (no answer)."""
        rep = self.robots.ask(rid, req)
        if isinstance(rep, wire.TaskReply):
            if rep.ok:
                return rep
            raise StepFailed(f"{what}: robot {rid} refused: {rep.reason}")
        if isinstance(rep, net.RemoteError):
            raise StepFailed(f"{what}: robot {rid} refused: {rep}")
        raise Retry(f"{what}: {rep}")

    # -- sending, one handler per primitive

    def _send_goal(self, t: _Turn) -> None:
        """goto, carry (from where the robot coupled), track (telepresence)."""
        step, op = t.step, t.step.op
        robot = self.world.robot_now(t.rid, fresh=op != "goto")
        if op == "goto":
            pos, quat = step.position_m, step.quat_wxyz or robot.quat_wxyz
        elif op == "carry":
            pay = self.world.picture().bodies.get(step.target_id or "")
            if pay is None:
                raise StepFailed(f"carry: payload {step.target_id!r} not in the world")
            pos, quat = plan.carry_goal(robot, pay, step.position_m, step.quat_wxyz)  # type: ignore[arg-type]
        else:
            target = self.world.aim(step, robot, t.sim_now)
            if target is None:
                raise StepFailed(f"telepresence: target {step.target_id!r} not in the world")
            t.ex.last_target_m = target
            pos, quat = plan.telepresence_pose(
                self.world.picture(), robot, target, step.standoff_m or 1.0
            )
        rep = self._goto(t, pos, quat)
        t.sent(rep, Phase.APPROACH if op == "track" else Phase.WAIT)

    def _goto(
        self, t: _Turn, pos: plan.Vec3, quat: tuple[float, ...] | None, hold_s: float | None = None
    ) -> wire.TaskReply:
        """Send the step's robot a goto (with the step's speed cap) for this task."""
        req = wire.TaskRequest(
            op="goto",
            task_id=t.tid,
            position_m=pos,
            quat_wxyz=quat,
            max_speed_m_s=t.step.max_speed_m_s,
            hold_s=hold_s,
        )
        return self.goal_reply(t.rid, req, t.ex.label())

    def _send_hold(self, t: _Turn) -> None:
        rep = self.goal_reply(t.rid, wire.TaskRequest(op="hold", task_id=t.tid), t.ex.label())
        t.sent(rep, Phase.TIME)
        if not t.step.duration_s:
            t.next_step()

    def _send_reserve(self, t: _Turn) -> None:
        d = t.step.target_id
        if d in (None, NEAREST):
            d = choose_dock(t.task.body, t.rid, self.world.picture())
            if d is None:
                raise Retry("no free dock")
        rep = self.robots.dock(d, "reserve", t.rid)
        if not (isinstance(rep, wire.DockReply) and rep.ok):
            raise Retry(f"reserve {d}: {reason_of(rep)}")
        ex = t.ex
        ex.dock_id, ex.reserved_at_s = d, t.sim_now
        ex.steps = [
            replace(s, target_id=d)
            if s.op in ("dock", "charge", "undock", "release") and s.target_id in (None, NEAREST)
            else s
            for s in ex.steps
        ]
        t.next_step()

    def _send_dock(self, t: _Turn) -> None:
        step, rid, ex = t.step, t.rid, t.ex
        target = step.target_id or ""
        if self.world.already_docked(step.port_of or rid, target, t.st):
            # e.g. re-sent after a restart: the robot docked while we were away
            self.counters["dock_already"] += 1
            log.info("task %s: %s: %s is coupled to %s already", t.tid, ex.label(), rid, target)
            t.next_step()
            return
        self.world.forget_coupled(rid, target)
        req = wire.TaskRequest(
            op="dock",
            task_id=t.tid,
            target_id=step.target_id,
            target_port=step.target_port,
            port=step.port,
            port_of=step.port_of,
        )
        try:
            rep = self.goal_reply(rid, req, ex.label())
        except StepFailed as exc:
            if "already coupled" in str(exc):  # the robot says it is: it docked
                self.counters["dock_already"] += 1
                log.info("task %s: %s", t.tid, exc)
                t.next_step()
                return
            raise
        t.sent(rep, Phase.WAIT)

    def _send_charge(self, t: _Turn) -> None:
        t.ex.phase = Phase.SOC
        self.save(t.tid, t.ex, False)

    def _send_undock(self, t: _Turn) -> None:
        rid = t.rid
        self.world.forget_uncoupled(rid)
        rep = self.robots.ask(
            rid, wire.TaskRequest(op="undock", task_id=t.tid, target_id=t.step.target_id)
        )
        if not isinstance(rep, wire.TaskReply):
            raise Retry(f"undock: {rep}")
        if not rep.ok:
            if "not coupled" not in rep.reason:
                raise StepFailed(f"{t.ex.label()}: robot {rid} refused: {rep.reason}")
            t.next_step()  # nothing to undock from: done
        elif isinstance(rep.detail.get("goal_seq"), int):
            t.sent(rep, Phase.WAIT)  # the agent counts an undock as a goal
        else:
            t.next_step()

    def _send_release(self, t: _Turn) -> None:
        d = t.step.target_id or t.ex.dock_id or self.world.dock_held_by(t.rid)
        if d is not None:
            self.robots.dock(d, "release", t.rid)
        t.ex.dock_id = None
        t.next_step()

    # -- following, one handler per phase

    def _follow_wait(self, t: _Turn, st: wire.Status) -> None:
        step, ex, rid = t.step, t.ex, t.rid
        # A dock the robot numbered counts when it says reached: it has taken the new
        # body on by then (a goal sent on the bare coupled event could meet the old one)
        coupled = (
            step.op == "dock"
            and ex.goal_seq is None
            and self.world.coupled_seen(rid, step.target_id or "")
        )
        if step.op == "undock":
            coupled = self.world.uncoupled_seen(rid, step.target_id)
        reached = (
            ex.goal_seq is not None and st.goal_seq == ex.goal_seq and st.goal_state == "reached"
        ) or (ex.goal_seq is None and st.task_id == t.tid and st.goal_state == "reached")
        if reached or coupled:
            t.next_step()

    def _follow_approach(self, t: _Turn, st: wire.Status) -> None:
        if st.goal_seq == t.ex.goal_seq and st.goal_state == "reached":
            t.ex.phase, t.ex.t0_s = Phase.TRACK, st.time_s
            self.save(t.tid, t.ex, False)

    def _follow_track(self, t: _Turn, st: wire.Status) -> None:
        ex = t.ex
        if ex.t0_s is not None and st.time_s - ex.t0_s >= (t.step.duration_s or 0.0):
            t.next_step()
            return
        self._retrack(t, st.time_s)

    def _follow_time(self, t: _Turn, st: wire.Status) -> None:
        ex = t.ex
        if ex.t0_s is None or st.time_s - ex.t0_s >= (t.step.duration_s or 0.0) - 1e-9:
            t.next_step()

    def _follow_soc(self, t: _Turn, st: wire.Status) -> None:
        ex = t.ex
        if st.battery_soc is not None and st.battery_soc >= (t.step.soc or 1.0):
            t.next_step()
        elif (
            ex.dock_id
            and ex.reserved_at_s is not None
            and st.time_s - ex.reserved_at_s > self.options.reservation_s / 2
        ):
            rep = self.robots.dock(ex.dock_id, "reserve", t.rid)
            if isinstance(rep, wire.DockReply) and rep.ok:
                ex.reserved_at_s = st.time_s
                self.save(t.tid, ex, False)

    def _retrack(self, t: _Turn, sim_now: float) -> None:
        """A body target that moved: face it again from the standoff, aimed where it
        will be when the robot gets there (the threshold compares these aims).

        Checked every ``track_every_s`` of simulated time (the robot's clock), so how
        closely the robot follows does not depend on how fast the simulation runs.
        """
        step, ex, rid = t.step, t.ex, t.rid
        if step.target_id is None or (
            ex.last_track_s is not None and sim_now - ex.last_track_s < self.options.track_every_s
        ):
            return
        ex.last_track_s = sim_now
        robot = self.world.robot_now(rid, fresh=True)
        target = self.world.aim(step, robot, sim_now)
        if target is None or ex.last_target_m is None:
            return
        if math.dist(target, ex.last_target_m) < self.options.track_moved_m:
            return
        pos, quat = plan.telepresence_pose(
            self.world.picture(), robot, target, step.standoff_m or 1.0
        )
        rep = self._goto(t, pos, quat, hold_s=0.0)
        seq = rep.detail.get("goal_seq")
        ex.goal_seq = int(seq) if isinstance(seq, int) else ex.goal_seq
        if ex.goal_seq is not None:
            ex.seqs[rid] = ex.goal_seq
        ex.last_target_m = target
        self.save(t.tid, ex, False)
