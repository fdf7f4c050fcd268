"""The director of a scripted (non-fleet) scenario: hands each robot its route as
``robot/<id>/task`` queries and judges every goal on the ground truth and the
simulator's events (see :mod:`launch.run` for the rules)."""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cobot import so3, wire
from cobot.net import (
    DropCounter,
    NoReplyError,
    RemoteError,
    request,
    undeclare,
)
from cobot.scenario import GoalSpec, RobotSpec, Scenario
from launch.fleet_run import (
    closest_pair_m,
    keep_newest_dock_status,
    subscribe_run,
)
from launch.results import (
    BATTERY_EVENTS,
    COUPLING_EVENTS,
    DEFAULT_COUPLE_DISTANCE_M,
    GoalResult,
    RobotResult,
)

log = logging.getLogger("cobot.run")


def _attitude_error_deg(q_wxyz: Sequence[float], goal_q: Sequence[float]) -> float:
    r = so3.quat_to_rot(np.asarray(goal_q)).T @ so3.quat_to_rot(np.asarray(q_wxyz))
    return math.degrees(so3.rotation_angle(r))


def _event_dict(ev: wire.Event) -> dict[str, object]:
    return {
        "kind": ev.kind,
        "time_s": ev.time_s,
        "tick": ev.tick,
        "bodies": list(ev.bodies),
        "detail": dict(ev.detail),
    }


@dataclass(frozen=True)
class _Seen:
    """A ``coupled`` / ``uncoupled`` event as the judging needs it."""

    n: int  # arrival order
    kind: str
    tick: int
    time_s: float
    bodies: tuple[str, ...]
    ports: tuple[str, ...] | None  # aligned with bodies, when the event names them

    @staticmethod
    def of(n: int, ev: wire.Event) -> _Seen:
        ports = ev.detail.get("ports")
        ok = isinstance(ports, (list, tuple)) and len(ports) == len(ev.bodies)
        return _Seen(
            n, ev.kind, ev.tick, ev.time_s, ev.bodies, tuple(map(str, ports)) if ok else None
        )


@dataclass
class _Route:
    """Where the director is with one robot's route.

    Goals go out in order from ``next_i``; a goal waits (is sent only once the one
    before is done) after a ``hold`` (the director times those itself), after a
    goal that is still waiting, or when the agent refused to queue it. A goal
    refused when it is not queued has failed, and the rest of the route with it.
    """

    robot: RobotSpec
    next_i: int = 0
    # goal next_i is sent only when goal next_i - 1 is done
    waiting: bool = False
    # the agent said "reached" for these goals (the tick it said so)
    reported: dict[int, int] = field(default_factory=dict)
    seq_index: dict[int, int] = field(default_factory=dict)  # agent goal_seq -> goal
    hold_start_s: dict[int, float] = field(default_factory=dict)  # a first-goal hold
    # events (_Seen.n) used by a dock/undock goal, so the same one cannot count twice
    used_events: set[int] = field(default_factory=set)


class Director:
    """Hands out the scripted routes and judges them on the ground truth.

    ``goto``: the agent reports it reached and the truth at that tick is inside
    the tolerances. ``dock``: the agent reports it reached and the simulator's
    ``coupled`` event for the robot and the target has been seen, with the two
    ports (the event's) within the coupling distance on the truth of that tick.
    ``undock``: the simulator's ``uncoupled`` event for the robot (and the
    target, if given). ``hold``: ``hold_s`` of sim time after the goal before it
    was done (the director times it; nothing is sent unless it is the first goal).
    Dock, undock and hold goals count only after the goal before them.
    """

    def __init__(
        self, scenario: Scenario, session: object, keys: wire.Keys, keep_truth: bool = False
    ) -> None:
        self.scenario = scenario
        self.session = session
        self.keys = keys
        self.counter = DropCounter(log)  # a Logger: a str here raised inside the callback
        self.lock = threading.Lock()
        self.results = {
            r.id: RobotResult(
                r.id,
                [
                    GoalResult(
                        i,
                        None if g.position_m is None else list(g.position_m),
                        list(g.attitude_deg),
                        kind=g.kind,
                        target=g.target,
                    )
                    for i, g in enumerate(r.goals)
                ],
            )
            for r in scenario.robots
        }
        self.routes = {r.id: _Route(r) for r in scenario.robots}
        self.robot_ids = [r.id for r in scenario.robots]
        self.truth: deque[wire.TruthFrame] = deque(maxlen=4096)
        # Every frame, in arrival order (one publisher, reliable: tick order).
        self.trajectory: list[wire.TruthFrame] | None = [] if keep_truth else None
        self.latest_truth: wire.TruthFrame | None = None
        self.status: dict[str, wire.Status] = {}
        self.events: list[dict[str, object]] = []
        self.couplings: list[dict[str, object]] = []
        self.battery_events: list[dict[str, object]] = []
        self._seen: list[_Seen] = []
        self.tick = -1
        self.time_s = 0.0
        self.min_sep = math.inf
        w = scenario.world
        self.couple_distance_m = (
            w.couple_distance_m if w.couple_distance_m is not None else DEFAULT_COUPLE_DISTANCE_M
        )
        self._pending: list[tuple[str, GoalResult, int]] = []  # statuses ahead of truth
        # Everything the callbacks touch exists before the subscriptions do.
        self.docks: dict[str, wire.DockStatus] = {}
        self._radius = {r.id: r.vehicle.radius_m for r in scenario.robots}
        self._subs = subscribe_run(session, keys, self, self.counter)
        #: ``abort(robot_id)`` is checked while a request waits for that robot's agent:
        #: a reason to give up (the sim or the agent exited), or None.
        self.abort: Callable[[str], str | None] | None = None

    def close(self) -> None:
        for s in self._subs:
            undeclare(s)

    # -- callbacks ---------------------------------------------------------
    def _on_dock(self, key: str, st: wire.DockStatus) -> None:
        with self.lock:
            keep_newest_dock_status(self.docks, st)

    def _on_truth(self, key: str, frame: wire.TruthFrame) -> None:
        with self.lock:
            self.truth.append(frame)
            if self.trajectory is not None:
                self.trajectory.append(frame)
            self.latest_truth = frame
            self.tick, self.time_s = frame.tick, frame.time_s
            if self._pending:
                due = [p for p in self._pending if p[2] <= frame.tick]
                self._pending = [p for p in self._pending if p[2] > frame.tick]
                for robot_id, g, tick in due:
                    self._judge(robot_id, g, self._truth_at(tick))
            for rid in self.routes:
                self._advance(rid)
            self.min_sep = min(self.min_sep, closest_pair_m(frame, self._radius))

    def _goal_of(self, st: wire.Status) -> int | None:
        """The route index a status is about: by its task id, else its goal number."""
        route = self.routes[st.robot_id]
        if st.task_id is not None:
            prefix = f"{st.robot_id}-goal"
            if st.task_id.startswith(prefix) and st.task_id[len(prefix) :].isdigit():
                i = int(st.task_id[len(prefix) :])
                return i if i < len(route.robot.goals) else None
        return route.seq_index.get(st.goal_seq)

    def _on_status(self, key: str, st: wire.Status) -> None:
        with self.lock:
            self.status[st.robot_id] = st
            res = self.results.get(st.robot_id)
            if res is None:
                return
            if st.battery_soc is not None:
                low = res.min_battery_soc
                res.min_battery_soc = st.battery_soc if low is None else min(low, st.battery_soc)
            if st.goal_state == "none":
                return
            i = self._goal_of(st)
            if i is None:
                return
            g = res.goals[i]
            if g.reached:
                return
            route = self.routes[st.robot_id]
            if st.goal_state == "active":
                # e.g. a dock task's approach was reached, now its final leg flies
                route.reported.pop(i, None)
                return
            if st.goal_state == "failed":
                if g.failed is None:
                    g.failed = "; ".join(st.faults) or "the agent gave it up"
                return
            tick = st.tick if st.tick is not None else max(self.tick, 0)
            route.reported.setdefault(i, tick)
            if g.kind != "goto":
                self._advance(st.robot_id)
                return
            if st.tick is not None and (
                self.latest_truth is None or self.latest_truth.tick < st.tick
            ):
                # The status overtook the truth frame of its tick: judge it on arrival.
                self._pending.append((st.robot_id, g, st.tick))
                return
            self._judge(st.robot_id, g, self._truth_at(st.tick))

    def _judge(self, robot_id: str, g: GoalResult, frame: wire.TruthFrame | None) -> None:
        """A goto the agent says it reached, checked on the ground truth of that tick."""
        if g.reached or frame is None or robot_id not in frame.body_ids:
            return
        if g.kind == "dock":
            self._advance(robot_id)
            return
        i = frame.body_ids.index(robot_id)
        spec = self.scenario.robot(robot_id).goals[g.index]
        pe = float(np.linalg.norm(np.asarray(frame.position_m[i]) - spec.position_m))
        ae = _attitude_error_deg(frame.quat_wxyz[i], spec.quat_wxyz)
        g.position_error_m, g.attitude_error_deg = pe, ae
        if pe <= spec.tolerance_m and ae <= spec.tolerance_deg:
            g.reached, g.reached_at_s = True, frame.time_s
            self._advance(robot_id)

    def _on_event(self, key: str, ev: wire.Event) -> None:
        with self.lock:
            d = _event_dict(ev)
            self.events.append(d)
            if ev.kind in COUPLING_EVENTS:
                self.couplings.append(d)
                self._seen.append(_Seen.of(len(self._seen), ev))
                for b in ev.bodies:
                    if b in self.routes:
                        self._advance(b)
            elif ev.kind in BATTERY_EVENTS:
                self.battery_events.append(d)

    def _truth_at(self, tick: int | None) -> wire.TruthFrame | None:
        if tick is None:
            return self.latest_truth
        for f in reversed(self.truth):
            if f.tick <= tick:
                return f
        return None

    # -- judging dock, undock and hold goals (under the lock) ---------------
    def _since_s(self, rid: str, i: int) -> float | None:
        """Sim time from which goal ``i`` can count: when goal ``i - 1`` was reached
        (0 for the first goal); None while it is not."""
        if i == 0:
            return 0.0
        prev = self.results[rid].goals[i - 1]
        return prev.reached_at_s if prev.reached else None

    def _advance(self, rid: str) -> None:
        """Judge whatever the robot's dock, undock and hold goals now allow, in order."""
        res, route = self.results[rid], self.routes[rid]
        for i, g in enumerate(res.goals):
            if g.reached or g.kind == "goto" or g.failed:
                continue
            since = self._since_s(rid, i)
            if since is None:
                continue
            spec = route.robot.goals[i]
            if g.kind == "hold":
                start = max(since, route.hold_start_s.get(i, since))
                if spec.after == "time":
                    start = max(start, spec.at_s)
                if self.time_s >= start + spec.hold_s - 1e-9 and self.tick >= 0:
                    g.reached, g.reached_at_s = True, self.time_s
            elif g.kind == "undock":
                ev = self._find_event(rid, "uncoupled", spec.target, since)
                if ev is not None:
                    route.used_events.add(ev.n)
                    g.reached, g.reached_at_s = True, ev.time_s
            elif g.kind == "dock" and i in route.reported:
                self._judge_dock(rid, g, spec, route, since)

    def _find_event(self, rid: str, kind: str, target: str | None, since_s: float) -> _Seen | None:
        """The first unused ``kind`` event of ``rid`` (and ``target``) from ``since_s`` on."""
        used = self.routes[rid].used_events
        for ev in self._seen:
            if (
                ev.kind == kind
                and ev.n not in used
                and ev.time_s >= since_s - 1e-9
                and rid in ev.bodies
                and (target is None or target in ev.bodies)
            ):
                return ev
        return None

    def _judge_dock(
        self, rid: str, g: GoalResult, spec: GoalSpec, route: _Route, since_s: float
    ) -> None:
        ev = self._find_event(rid, "coupled", spec.target, since_s)
        if ev is None:
            return
        tick = max(ev.tick, route.reported[g.index])
        if self.latest_truth is None or self.latest_truth.tick < tick:
            return  # judged when the truth of that tick arrives
        frame = self._truth_at(tick)
        if frame is None:
            return
        distance = self._port_distance(frame, ev)
        g.position_error_m = distance
        if distance is not None and distance > self.couple_distance_m + 1e-6:
            return
        route.used_events.add(ev.n)
        g.reached, g.reached_at_s = True, frame.time_s

    def _port_distance(self, frame: wire.TruthFrame, ev: _Seen) -> float | None:
        """Distance between the two ports a ``coupled`` event names, on ``frame``
        (None if the event names no ports or a body is not in the frame)."""
        if ev.ports is None or len(ev.ports) != 2:
            return None
        a, b = (self._port_point(frame, x, p) for x, p in zip(ev.bodies, ev.ports, strict=True))
        if a is None or b is None:
            return None
        return float(np.linalg.norm(a - b))

    def _port_point(self, frame: wire.TruthFrame, body: str, port: str) -> np.ndarray | None:
        kind = self.scenario.body_kind(body)
        if kind == "dock":
            return np.asarray(self.scenario.dock(body).port_position_m)
        if body not in frame.body_ids:
            return None
        if kind == "robot":
            try:
                local = self.scenario.robot(body).vehicle.port(port).position_m
            except KeyError:
                return None
        elif kind == "payload":
            local = self.scenario.payload(body).port.position_m
        else:
            return None
        i = frame.body_ids.index(body)
        r = so3.quat_to_rot(np.asarray(frame.quat_wxyz[i]))
        return np.asarray(frame.position_m[i]) + r @ np.asarray(local)

    # -- script --------------------------------------------------------------
    def send_routes(self, timeout_s: float = 10.0) -> None:
        """Give every robot its route: each goal in order, queued after the first,
        up to the first that must wait for the one before (see :meth:`pump`)."""
        for r in self.scenario.robots:
            route = self.routes[r.id]
            if r.goals and r.goals[0].wait_for is not None:
                # Waits for another robot's goal; a hold meanwhile, so its token comes.
                req = wire.TaskRequest(op="hold", task_id=f"{r.id}-hold")
                reply = self._send(r.id, req, timeout_s)
                if not reply.ok:
                    raise RuntimeError(f"robot {r.id} refused hold: {reply.reason}")
                route.next_i, route.waiting = 0, True
                continue
            if not r.goals or r.goals[0].kind == "hold":
                # The agent's token (and the lockstep sim's tick 0) waits for a first task.
                req = wire.TaskRequest(op="hold", task_id=f"{r.id}-hold")
                reply = self._send(r.id, req, timeout_s)
                if not reply.ok:
                    raise RuntimeError(f"robot {r.id} refused hold: {reply.reason}")
                if r.goals:
                    route.hold_start_s[0] = _reply_time(reply)
                    route.next_i, route.waiting = 1, True
                continue
            self._send_from(r.id, timeout_s, first=True)

    def pump(self, timeout_s: float = 10.0, skip: Iterable[str] = ()) -> None:
        """Send the goals that waited for the one before them, now that it is done
        (not to the robots in ``skip``, e.g. those whose agent exited). A goal that
        cannot be sent has failed."""
        skipped = set(skip)
        for rid, route in self.routes.items():
            if rid in skipped:
                continue
            goals = route.robot.goals
            with self.lock:
                if route.next_i >= len(goals) or not route.waiting:
                    continue
                if route.next_i > 0:
                    prev = self.results[rid].goals[route.next_i - 1]
                    # a goto the agent reports reached is done (the truth check may lag);
                    # a dock only once judged: the agent may report a phase of it reached
                    done = prev.reached or (
                        prev.kind == "goto" and route.next_i - 1 in route.reported
                    )
                    if prev.failed or not done:
                        continue
                if not self._waited_for(goals[route.next_i]):
                    continue
                route.waiting = False
            try:
                self._send_from(rid, timeout_s)
            except (RuntimeError, NoReplyError, RemoteError, wire.WireError) as exc:
                with self.lock:
                    self.results[rid].goals[route.next_i].failed = f"not sent: {exc}"
                route.next_i = len(goals)

    def _send_from(self, rid: str, timeout_s: float, first: bool = False) -> None:
        """Send goals from ``next_i`` until one must wait. The goal right after a done one
        replaces (nothing is left in the agent's queue); later ones queue."""
        route = self.routes[rid]
        goals = route.robot.goals
        start = route.next_i
        while route.next_i < len(goals):
            i = route.next_i
            g = goals[i]
            if i > start and not self._waited_for(g):  # another robot's goal first
                route.waiting = True
                return
            if g.kind == "hold":  # timed here; what comes after waits for it
                route.next_i, route.waiting = i + 1, True
                return
            queue = i > start
            req = goal_request(route.robot, i, queue=queue)
            reply = self._send(rid, req, timeout_s)
            if reply.ok:
                self._accepted(rid, i, reply)
                route.next_i = i + 1
                continue
            if queue:
                # The agent cannot queue it (a dock it cannot queue, a goto while it is
                # docked, ...): send it once the goal before is done.
                log.info("%s: %s %d not queued (%s); sent later", rid, g.kind, i, reply.reason)
                route.waiting = True
                return
            if first and g.kind == "goto":
                raise RuntimeError(f"robot {rid} refused {req.op} {i}: {reply.reason}")
            with self.lock:
                self.results[rid].goals[i].failed = f"refused: {reply.reason}"
            route.next_i = len(goals)  # the rest of the route cannot follow
            if first and i == start:
                # Nothing accepted: a hold, so the agent's token (and tick 0) still comes.
                self._send(rid, wire.TaskRequest(op="hold", task_id=f"{rid}-hold"), timeout_s)
            return

    def _waited_for(self, spec: GoalSpec) -> bool:
        """Whether the other robot's goal that ``spec`` waits for (if any) is done."""
        if spec.wait_for is None:
            return True
        other, n = spec.wait_for
        return self.results[other].goals[n - 1].reached

    def _send(self, rid: str, req: wire.TaskRequest, timeout_s: float) -> wire.TaskReply:
        abort = self.abort
        reply = _retry_request(
            self.session,
            self.keys.task(rid),
            req,
            wire.TaskReply,
            timeout_s,
            None if abort is None else (lambda: abort(rid)),
        )
        assert isinstance(reply, wire.TaskReply)
        return reply

    def _accepted(self, rid: str, i: int, reply: wire.TaskReply) -> None:
        seq = reply.detail.get("goal_seq")
        if isinstance(seq, int) and not isinstance(seq, bool):
            with self.lock:
                self.routes[rid].seq_index[seq] = i

    def all_reached(self, robot_ids: Iterable[str] | None = None) -> bool:
        """Every goal of ``robot_ids`` (default: every robot) reached."""
        with self.lock:
            ids = self.results.keys() if robot_ids is None else robot_ids
            return all(g.reached for r in ids for g in self.results[r].goals)

    def all_done(self, robot_ids: Iterable[str] | None = None) -> bool:
        """Every route of ``robot_ids`` is over: all reached, or a goal failed."""
        with self.lock:
            ids = self.results.keys() if robot_ids is None else robot_ids
            return all(
                all(g.reached for g in self.results[r].goals)
                or any(g.failed for g in self.results[r].goals)
                for r in ids
            )

    def finish(self) -> None:
        """Final errors against each robot's last goal (a goto), from the latest truth;
        the batteries from the agents' last statuses."""
        with self.lock:
            frame = self.latest_truth
            for r in self.scenario.robots:
                res = self.results[r.id]
                st = self.status.get(r.id)
                res.status_mode = None if st is None else st.mode
                if st is not None and st.battery_soc is not None:
                    res.final_battery_soc = st.battery_soc
                if frame is None or r.id not in frame.body_ids or not r.goals:
                    continue
                last = r.goals[-1]
                if last.kind != "goto" or last.position_m is None:
                    continue
                i = frame.body_ids.index(r.id)
                res.final_position_error_m = float(
                    np.linalg.norm(np.asarray(frame.position_m[i]) - last.position_m)
                )
                res.final_attitude_error_deg = _attitude_error_deg(
                    frame.quat_wxyz[i], last.quat_wxyz
                )


def _reply_time(reply: wire.TaskReply) -> float:
    t = reply.detail.get("time_s")
    return float(t) if isinstance(t, (int, float)) and not isinstance(t, bool) else 0.0


def goal_request(robot: RobotSpec, i: int, queue: bool) -> wire.TaskRequest:
    """The task request of goal ``i`` of a robot's route (not for ``hold`` goals,
    which the director times itself)."""
    g = robot.goals[i]
    common: dict[str, Any] = dict(
        task_id=f"{robot.id}-goal{i}",
        not_before_s=g.at_s if g.after == "time" else None,
        queue=queue,
    )
    if g.kind == "dock":
        return wire.TaskRequest(
            op="dock",
            target_id=g.target,
            target_port=g.target_port,
            port=g.port,
            standoff_m=g.standoff_m,
            approach_speed_m_s=g.approach_speed_m_s,
            retries=g.retries,
            **common,
        )
    if g.kind == "undock":
        return wire.TaskRequest(
            op="undock",
            target_id=g.target,
            separation_m_s=g.separation_m_s,
            **common,
        )
    if g.kind != "goto":
        raise ValueError(f"goal {i} of {robot.id}: a {g.kind} goal has no task request")
    return wire.TaskRequest(
        op="goto",
        position_m=g.position_m,
        quat_wxyz=g.quat_wxyz,
        max_speed_m_s=g.max_speed_m_s,
        tolerance_m=g.tolerance_m,
        tolerance_rad=math.radians(g.tolerance_deg),
        hold_s=g.hold_s,
        **common,
    )


def route_requests(robot: RobotSpec) -> list[wire.TaskRequest]:
    """A robot's scripted route as task requests, in the order they are sent when
    the agent queues everything (holds are timed by the director: none is sent).

    The first goal replaces, the rest queue, so the agent switches goals on its
    own criterion. A robot without goals, or whose route starts with a hold, gets
    one ``hold``: the agents run with ``--await-task`` (their token, which the
    lockstep sim waits for before tick 0, comes with the first task), so every
    route starts at tick 0 as in-process.
    """
    if not robot.goals or robot.goals[0].kind == "hold":
        return [wire.TaskRequest(op="hold", task_id=f"{robot.id}-hold")]
    return [
        goal_request(robot, i, queue=i > 0) for i, g in enumerate(robot.goals) if g.kind != "hold"
    ]


def _wait_for_tokens(
    session: Any,
    keys: Sequence[str],
    timeout_s: float,
    abort: Callable[[], str | None] | None = None,
) -> None:
    """Wait until every liveliness token of ``keys`` is present.

    Raises
    ------
    NoReplyError
        Naming the tokens still missing after ``timeout_s``.
    RuntimeError
        ``abort()`` gave a reason to stop waiting.
    """
    deadline = time.monotonic() + timeout_s
    missing = list(keys)
    while missing:
        missing = [
            k for k in missing if not any(r.ok for r in session.liveliness().get(k, timeout=1.0))
        ]
        if not missing:
            return
        why = abort() if abort is not None else None
        if why:
            raise RuntimeError(why)
        if time.monotonic() > deadline:
            raise NoReplyError(f"no {', '.join(missing)} within {timeout_s:g} s")
        time.sleep(0.1)


def _retry_request(
    session: object,
    key: str,
    msg: wire.Message,
    kind: type,
    timeout_s: float,
    abort: Callable[[], str | None] | None = None,
) -> wire.Message:
    """``request`` until a queryable answers (agents may still be starting).

    Raises
    ------
    NoReplyError
        Nobody answered within ``timeout_s``.
    RuntimeError
        ``abort()`` gave a reason to stop waiting.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return request(session, key, msg, kind, timeout_s=1.0)
        except NoReplyError:
            why = abort() if abort is not None else None
            if why:
                raise RuntimeError(why) from None
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)
