"""``cobot run SCENARIO``: start a whole fleet, run its script, judge it, stop it.

The launcher starts a router, the simulator server, one ``cobot dock`` station
per scenario dock with ``station = true``, one agent process per robot (and the
Rerun observer), all on a fresh loopback port, then acts as the scenario's
*director*: it hands each robot its scripted route through ``robot/<id>/task``
queries (the first goal replaces, the rest are queued, so the agent itself
switches goals on its own criterion and a lockstep run is deterministic),
watches the ground truth and the simulator's events, and judges every goal on
them:

- ``goto``: the agent says it reached it *and* the ground truth at that tick is
  within the goal's tolerances;
- ``dock``: the agent says it reached it *and* the simulator's ``coupled`` event
  for the robot and its target has been seen, with the two ports within the
  coupling distance on the ground truth;
- ``undock``: the simulator's ``uncoupled`` event for the robot (and target);
- ``hold``: ``hold_s`` of simulated time after the goal before it (timed by the
  director; nothing is sent).

A dock or undock goal the agent will not queue is sent once the goal before it
is done, and so is whatever follows a hold. It stops when every goal is
reached and held, when a goal failed, when the scenario's duration of
simulated time is over, when the router, the simulator, a dock station or the
observer exits, or on Ctrl-C; in every case every child is stopped (see
:mod:`launch.procs`). An agent that exits does not stop the run: the simulator
flies its robot with motors off (after its bounded wait, with a
``robot_timeout`` event) and the others carry on to their goals; the run then
counts as failed.

Agents run with ``--await-task``: the lockstep simulator's tick 0 waits for the
routes (and the routes wait for the dock stations' liveliness tokens), so a
run is deterministic and equals an in-process run of the same World and
Autopilots (``RunOptions.keep_truth`` keeps every truth frame to compare).
Goals sent only once the one before is done start at whichever tick they
arrive.

Exit status: 0 when every goal was reached, 1 when one was missed or a child
failed, 2 for a bad scenario or argument, 130 on Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from cobot import so3, wire
from cobot.errors import UsageError
from cobot.net import (
    DropCounter,
    NetConfig,
    NoReplyError,
    RemoteError,
    free_tcp_port,
    open_session,
    request,
    tcp_endpoint,
    undeclare,
)
from cobot.scenario import GoalSpec, RobotSpec, Scenario, ScenarioError, load_scenario
from launch.fleet_run import (
    FleetSummary,
    FleetWatch,
    closest_pair_m,
    keep_newest_dock_status,
    subscribe_run,
)
from launch.procs import Child, Supervisor

HELP = "run a fleet scenario: router, simulator, agents, observer; print a summary"
log = logging.getLogger("cobot.run")

PY = [sys.executable, "-m", "launch.cli"]


# ---------------------------------------------------------------------------
# results
# ---------------------------------------------------------------------------

#: Events a run reports apart: couplings and batteries.
COUPLING_EVENTS = ("coupled", "uncoupled")
BATTERY_EVENTS = ("battery_empty", "battery_full", "charging_started", "charging_stopped")
#: Port distance at which the simulator couples, unless the scenario's [world] says.
DEFAULT_COUPLE_DISTANCE_M = 0.03


@dataclass
class GoalResult:
    """How one goal of a route went. ``position_error_m`` is the ground truth's error
    when it was judged: for a goto the distance to the goal, for a dock the distance
    between the two coupled ports."""

    index: int
    position_m: list[float] | None
    attitude_deg: list[float]
    reached: bool = False
    reached_at_s: float | None = None
    position_error_m: float | None = None  # ground truth when the agent said reached
    attitude_error_deg: float | None = None
    kind: str = "goto"
    target: str | None = None
    failed: str | None = None  # why the goal cannot be reached any more


@dataclass
class RobotResult:
    robot_id: str
    goals: list[GoalResult]
    final_position_error_m: float | None = None  # truth vs the last goal (a goto) at the end
    final_attitude_error_deg: float | None = None
    status_mode: str | None = None
    alive_at_end: bool = True
    final_battery_soc: float | None = None  # the agent's last Status.battery_soc
    min_battery_soc: float | None = None

    @property
    def reached(self) -> int:
        return sum(g.reached for g in self.goals)


@dataclass
class RunResult:
    scenario: str
    ok: bool
    reason: str
    sim_time_s: float
    wall_time_s: float
    ticks: int
    robots: list[RobotResult]
    min_separation_m: float | None  # closest approach of two robot centres (truth)
    events: list[dict[str, object]] = field(default_factory=list)
    log_dir: str | None = None
    dropped: dict[str, int] = field(default_factory=dict)  # director: malformed, per key
    truth: list[wire.TruthFrame] | None = None  # every frame, with RunOptions.keep_truth
    couplings: list[dict[str, object]] = field(default_factory=list)  # coupled / uncoupled
    battery_events: list[dict[str, object]] = field(default_factory=list)
    # each dock station's last status: state, power, per-robot shares, energy totals
    docks: dict[str, dict[str, object]] = field(default_factory=dict)
    fleet: FleetSummary | None = None  # a scenario with fleet tasks: how they went

    def to_json(self) -> dict[str, object]:
        d = asdict(replace(self, truth=None))
        d.pop("truth")
        for r, rr in zip(d["robots"], self.robots, strict=True):
            r["goals_reached"] = rr.reached
            r["goals_total"] = len(rr.goals)
        return d

    def table(self) -> str:
        lines = [
            f"scenario {self.scenario}: {'OK' if self.ok else 'FAILED'} ({self.reason})",
            f"simulated {self.sim_time_s:.2f} s in {self.wall_time_s:.1f} s wall, "
            f"{self.ticks} ticks"
            + (
                ""
                if self.min_separation_m is None
                else f", closest robots {self.min_separation_m:.3f} m"
            ),
        ]
        if self.fleet is not None and not any(r.goals for r in self.robots):
            lines += self._fleet_robot_lines(self.fleet)
        else:
            lines += self._robot_lines()
        if self.couplings or self.battery_events:
            n = {k: 0 for k in (*COUPLING_EVENTS, *BATTERY_EVENTS)}
            for e in (*self.couplings, *self.battery_events):
                n[str(e["kind"])] += 1
            lines.append("events: " + ", ".join(f"{k} {v}" for k, v in n.items() if v))
        for d, st in self.docks.items():
            lines.append(
                f"dock {d}: {st['state']}, energy supplied {st['energy_supplied_j']:.0f} J = "
                f"stored {st['energy_stored_j']:.0f} + lost in links {st['energy_lost_j']:.0f}"
                f" + used by the docked robots {st['energy_consumed_j']:.0f}"
                f" (unexplained {st['balance_j']:.2g} J)"
            )
        if self.fleet is not None:
            lines += self.fleet.lines()
        return "\n".join(lines)

    def _robot_lines(self) -> list[str]:
        """Per robot, its scenario goals: reached, final errors, battery at the end."""
        lines = [
            f"{'robot':<12}{'goals':>8}{'final pos err m':>17}{'final att err deg':>19}"
            f"{'last reached s':>16}{'battery':>9}"
        ]
        for r in self.robots:
            last = max(
                (g.reached_at_s for g in r.goals if g.reached_at_s is not None), default=None
            )
            soc = "-" if r.final_battery_soc is None else f"{100 * r.final_battery_soc:.1f}%"
            lines.append(
                f"{r.robot_id:<12}{f'{r.reached}/{len(r.goals)}':>8}"
                f"{_fmt(r.final_position_error_m, 4):>17}{_fmt(r.final_attitude_error_deg, 2):>19}"
                f"{_fmt(last, 2):>16}{soc:>9}"
            )
            for g in r.goals:
                if g.failed:
                    lines.append(f"  goal {g.index} ({g.kind}) failed: {g.failed}")
        return lines

    def _fleet_robot_lines(self, fleet: FleetSummary) -> list[str]:
        """Per robot, the fleet's work (no scenario goals): tasks it finished, tasks it
        was assigned to (a pair's helper too), battery at the start and the end."""
        lines = [f"{'robot':<12}{'tasks done':>11}{'assigned':>10}{'battery start -> end':>23}"]
        for r in self.robots:
            done = sum(t.state == "done" and t.robot_id == r.robot_id for t in fleet.tasks)
            assigned = sum(r.robot_id in t.robots for t in fleet.tasks)
            soc = fleet.socs.get(r.robot_id)
            bat = "-" if soc is None else f"{100 * soc[0]:.1f}% -> {100 * soc[1]:.1f}%"
            lines.append(f"{r.robot_id:<12}{done:>11}{assigned:>10}{bat:>23}")
        return lines


def _fmt(x: float | None, digits: int) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


# ---------------------------------------------------------------------------
# the director
# ---------------------------------------------------------------------------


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


# ---------------------------------------------------------------------------
# the launcher
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class RunOptions:
    realtime: bool = False
    duration_s: float | None = None  # simulated; default the scenario's
    rerun: str | None = None  # "save:FILE" | "spawn" | "serve"
    controller: str = "paper"
    log_dir: Path | None = None
    wall_timeout_s: float | None = None  # default: generous, from the duration
    start_timeout_s: float = 60.0
    port: int | None = None  # the router's loopback TCP port; default a free one
    keep_truth: bool = False  # keep every truth frame in RunResult.truth
    # The sim's lockstep wait for a live agent's motors, and an agent's wait for its
    # neighbours' states. Wall time enters a lockstep run only through these two, so
    # they are generous by default (a machine under load must not change the result);
    # a dead agent is noticed at once through its liveliness token anyway.
    step_timeout_ms: float | None = 2000.0
    neighbour_wait_ms: float = 500.0
    # A fleet scenario: run on after its tasks ended (until the duration or Ctrl-C),
    # so that tasks can be dispatched from outside (examples/dispatch.py).
    keep_alive: bool = False


def scenario_path(path: str | Path) -> Path:
    """``examples/swap10``, ``examples/swap10.py`` and ``examples/swap10.toml`` all name
    the scenario file ``examples/swap10.toml``."""
    p = Path(path)
    if p.suffix in ("", ".py") and p.with_suffix(".toml").exists():
        return p.with_suffix(".toml")
    return p


def example(module_file: str) -> tuple[Callable[..., RunResult], Callable[[], None]]:
    """``run(**options)`` and ``main()`` of an example beside its TOML scenario.

    ``run`` takes :class:`RunOptions` fields as keywords and returns the
    :class:`RunResult`; ``main`` runs it, prints the summary and exits with its status.
    """

    def run(**options: object) -> RunResult:
        return run_scenario(module_file, RunOptions(**options))  # type: ignore[arg-type]

    def main() -> None:
        result = run()
        print(result.table())
        raise SystemExit(0 if result.ok else 1)

    return run, main


def run_scenario(path: str | Path, options: RunOptions | None = None) -> RunResult:
    """Run a scenario file end to end and return its judged result.

    Raises
    ------
    ScenarioError for a bad scenario file (nothing is started then).
    """
    opts = options or RunOptions()
    path = scenario_path(path)
    scenario = load_scenario(path)
    if scenario.uses_fleet:
        check_tasks(scenario, path)
    duration = opts.duration_s if opts.duration_s is not None else scenario.duration_s
    if opts.keep_alive and opts.duration_s is None and scenario.uses_fleet:
        duration = math.inf  # until Ctrl-C: the fleet serves whoever dispatches to it
    stamp = time.strftime("%Y%m%d-%H%M%S")
    log_dir = opts.log_dir or Path("out") / "runs" / f"{scenario.name}-{stamp}"
    port = opts.port if opts.port is not None else free_tcp_port()
    ep = tcp_endpoint(port)
    net = ["--connect", ep]
    t0 = time.monotonic()
    keys = wire.Keys()
    wall_timeout = opts.wall_timeout_s or (
        60.0 + (4.0 if not opts.realtime else 1.5) * duration + 2.0 * len(scenario.robots)
    )
    with Supervisor(log_dir) as sup:
        router = sup.start("router", [*PY, "router", "--listen", ep], stop_last=True)
        router.wait_for_line("ready", 20.0)
        sim_cmd = [
            *PY,
            "sim",
            "--world",
            str(path),
            *net,
            "--start-timeout-s",
            f"{opts.start_timeout_s}",
        ]
        if math.isfinite(duration):
            sim_cmd += ["--duration", f"{duration}"]
        if opts.realtime:
            sim_cmd.append("--realtime")
        if scenario.uses_fleet:
            # Fleet runs judge poses at task ends: a truth frame every 50 ms is enough
            # (every tick's would cost the sim and this process for nothing); the
            # observer draws at 50 Hz.
            every = max(1, round((0.02 if opts.rerun else 0.05) / scenario.world.control_period_s))
            sim_cmd += ["--truth-every", f"{every}"]
        if opts.step_timeout_ms is not None and not opts.realtime:
            sim_cmd += ["--step-timeout-ms", f"{opts.step_timeout_ms}"]
        sup.start("sim", sim_cmd)
        # Dock stations after the sim (which holds the dock bodies), before the agents.
        stations = [d.id for d in scenario.docks if d.station]
        for d in stations:
            sup.start(f"dock-{d}", [*PY, "dock", "--id", d, "--world", str(path), *net])
        fleet_argv: list[str] = []
        if scenario.uses_fleet:
            # A run is a fresh day: a ledger left in a reused log folder goes first.
            for f in Path(log_dir).glob("fleet.db*"):
                f.unlink()
            # After the docks, before the agents: it takes tasks from tick 0 on.
            fleet_argv = [
                *PY,
                "fleet",
                "--world",
                str(path),
                "--db",
                str(Path(log_dir) / "fleet.db"),
                *net,
                *(scenario.fleet.argv() if scenario.fleet is not None else []),
            ]
            first = list(fleet_argv)
            if scenario.fleet is None or scenario.fleet.reconcile_grace_s is None:
                # A fresh ledger has nothing in flight to reconcile: auction from the
                # start (a restarted manager keeps the grace, for the robots to show up).
                first += ["--reconcile-grace-s", "0"]
            # its imports alone take 10-20 s on a loaded machine
            sup.start("fleet", first).wait_for_line("cobot fleet: ready", 90.0)
        agents: dict[str, Child] = {}
        for r in scenario.robots:
            cmd = [*PY, "agent", "--id", r.id, *net, "--controller", opts.controller]
            if not scenario.uses_fleet:
                # tick 0 waits for the routes: deterministic start. Under the fleet the
                # agents' tokens come at once (tasks arrive from the manager, at any tick).
                cmd.append("--await-task")
            if not opts.realtime:
                cmd += ["--neighbour-wait-ms", f"{opts.neighbour_wait_ms}"]
            if r.vehicle_path:
                cmd += ["--vehicle", r.vehicle_path]
            agents[r.id] = sup.start(f"agent-{r.id}", cmd)
        if opts.rerun:
            cmd = [*PY, "observe", *net]
            if opts.rerun.startswith("save:"):
                cmd += ["--save", opts.rerun[5:]]
            elif opts.rerun in ("spawn", "serve"):
                cmd.append(f"--{opts.rerun}")
            else:
                raise UsageError(f"--rerun: expected save:FILE, spawn or serve, got {opts.rerun!r}")
            sup.start("observer", cmd)
        client = NetConfig(mode="client", connect=(ep,))
        if scenario.uses_fleet:
            return _run_fleet(
                scenario,
                opts,
                sup,
                agents,
                fleet_argv,
                client,
                keys,
                ep,
                duration,
                t0 + wall_timeout,
                log_dir,
            )
        reason = "all goals reached"
        ok = True
        lost: list[str] = []  # robots whose agent exited: the rest fly on without them
        with open_session(client) as session:
            director = Director(scenario, session, keys, keep_truth=opts.keep_truth)

            def crashed_child(robot_id: str | None = None) -> str | None:
                """A child whose exit ends a wait: any but the other robots' agents."""
                mine = agents.get(robot_id) if robot_id is not None else None
                dead = [c for c in sup.crashed() if c not in agents.values() or c is mine]
                return f"{dead[0].name} exited with {dead[0].returncode()}" if dead else None

            director.abort = crashed_child
            try:
                try:
                    # The sim arms a dock's port while its station's token is there:
                    # have them all before tick 0 (which waits for the routes).
                    _wait_for_tokens(
                        session,
                        [keys.dock_alive(d) for d in stations],
                        opts.start_timeout_s,
                        crashed_child,
                    )
                    director.send_routes(timeout_s=opts.start_timeout_s)
                    started = True
                except (RuntimeError, NoReplyError, RemoteError, wire.WireError) as exc:
                    ok, reason, started = False, f"could not hand out the routes: {exc}", False
                while started:
                    for rid, child in agents.items():
                        if rid not in lost and child.returncode() is not None:
                            lost.append(rid)
                            log.warning("%s exited with %s", child.name, child.returncode())
                    flying = [r for r in agents if r not in lost]
                    if director.all_reached(flying):
                        if lost:
                            reason = "the robots still flying reached their goals"
                        break
                    if director.all_done(flying):
                        reason = "a goal failed"
                        break
                    director.pump(timeout_s=opts.start_timeout_s, skip=lost)
                    sim = next(c for c in sup.children if c.name == "sim")
                    ended = _children_ended(sup, sim, agents.values())
                    if ended is not None:
                        ok, reason = ended[0] and ok, ended[1]
                        break
                    if director.time_s >= duration:
                        reason = "duration over"
                        break
                    if time.monotonic() - t0 > wall_timeout:
                        ok, reason = False, f"wall-clock timeout after {wall_timeout:.0f} s"
                        break
                    time.sleep(0.02)
                director.finish()
            finally:
                director.close()
        robots = list(director.results.values())
        for rid in lost:
            director.results[rid].alive_at_end = False
            c = agents[rid]
            ok, reason = False, f"{reason}; {c.name} exited with {c.returncode()}"
        if not all(g.reached for r in robots for g in r.goals):
            missed = [
                f"{r.robot_id}#{g.index}" + (f" ({g.failed})" if g.failed else "")
                for r in robots
                for g in r.goals
                if not g.reached
            ]
            ok, reason = False, f"{reason}; goals missed: {', '.join(missed)}"
        result = RunResult(
            scenario.name,
            ok,
            reason,
            director.time_s,
            time.monotonic() - t0,
            director.tick + 1,
            robots,
            None if math.isinf(director.min_sep) else director.min_sep,
            director.events,
            str(log_dir),
            director.counter.counts(),
            director.trajectory,
            director.couplings,
            director.battery_events,
            {d: _dock_summary(st) for d, st in sorted(director.docks.items())},
        )
    return result


def check_tasks(scenario: Scenario, path: str | Path) -> None:
    """Validate a scenario's fleet tasks as the fleet manager will (against the
    scenario's module, robots, payloads, docks and crew) before anything starts.

    Raises
    ------
    ScenarioError
        ``tasks[i]: field: why; ...`` for the first invalid task.
    """
    from fleet.manager import picture_from_scenario
    from fleet.tasks import TaskError, validate
    from launch.traffic_feed import all_entries

    facts = picture_from_scenario(path).facts
    for t in all_entries(scenario):
        try:
            validate(t.body, facts)
        except TaskError as exc:
            own = t.index < len(scenario.tasks)
            where = f"tasks[{t.index}]" if own else f"traffic task {t.request_id}"
            raise ScenarioError(f"{where}: " + "; ".join(exc.errors)) from None


#: A fleet manager that exits during a run is started again (same ledger) this often.
MAX_MANAGER_RESTARTS = 3


def _run_fleet(
    scenario: Scenario,
    opts: RunOptions,
    sup: Supervisor,
    agents: dict[str, Child],
    fleet_argv: list[str],
    client: NetConfig,
    keys: wire.Keys,
    endpoint: str,
    duration: float,
    wall_deadline: float,
    log_dir: Path,
) -> RunResult:
    """The loop of a fleet scenario: submit the tasks on time, follow them to the end.

    It ends when every task in the ledger has ended and every scenario task was
    submitted (unless ``keep_alive``), when the duration is over, at the wall
    deadline, when a child other than an agent or the manager exits, or on Ctrl-C
    with ``keep_alive``. An agent that exits does not end it (the fleet puts its task
    back and another robot takes it); a manager that exits is started again on the
    same ledger (at most :data:`MAX_MANAGER_RESTARTS` times). ``ok`` means every task
    ended done, and the done goto, transport and telepresence tasks are within their
    tolerances on the ground truth.
    """
    t0 = time.monotonic()
    ok, reason = True, "all tasks ended"
    lost: list[str] = []
    fleet_child = next(c for c in sup.children if c.name == "fleet")
    retired: list[Child] = []
    with open_session(client) as session:
        watch = FleetWatch(scenario, session, keys)
        if opts.keep_alive:
            sys.stderr.write(
                f"cobot run: fleet running: --connect {endpoint} --key-root {keys.root} "
                f"(logs and ledger in {log_dir}; Ctrl-C to stop)\n"
            )
            sys.stderr.flush()
        try:
            try:
                while True:
                    for rid, child in agents.items():
                        if rid not in lost and child.returncode() is not None:
                            lost.append(rid)
                            log.warning("%s exited with %s", child.name, child.returncode())
                    if fleet_child.returncode() is not None:
                        code = fleet_child.returncode()
                        if watch.manager_restarts >= MAX_MANAGER_RESTARTS:
                            ok, reason = False, f"fleet manager exited with {code} (again)"
                            break
                        watch.manager_restarts += 1
                        log.warning("fleet manager exited with %s: started again", code)
                        retired.append(fleet_child)
                        fleet_child = sup.start(f"fleet-{watch.manager_restarts}", fleet_argv)
                    sim = next(c for c in sup.children if c.name == "sim")
                    ended = _children_ended(sup, sim, [*agents.values(), fleet_child, *retired])
                    if ended is not None:
                        ok, reason = ended[0] and ok, ended[1]
                        break
                    watch.submit_due()
                    watch.refresh()
                    if not opts.keep_alive and watch.all_ended():
                        break
                    if watch.time_s >= duration:
                        reason = "duration over"
                        break
                    if time.monotonic() > wall_deadline:
                        ok, reason = False, "wall-clock timeout"
                        break
                    time.sleep(0.02)
            except KeyboardInterrupt:
                if not opts.keep_alive:
                    raise
                reason = "stopped (Ctrl-C)"
            watch.refresh(force=True)
            summary = watch.summary(watch.final_socs())
        finally:
            watch.close()
    done, why = watch.ok(summary)
    if not done:
        ok = False
    reason = f"{reason}; {why}"
    if lost:
        reason += "; agents exited: " + ", ".join(f"{r} ({agents[r].returncode()})" for r in lost)
    robots = []
    for r in scenario.robots:
        st = watch.status.get(r.id)
        rr = RobotResult(r.id, [], status_mode=None if st is None else st.mode)
        rr.alive_at_end = r.id not in lost
        end = summary.socs.get(r.id)
        rr.final_battery_soc = end[1] if end else (None if st is None else st.battery_soc)
        robots.append(rr)
    ev = watch.events
    return RunResult(
        scenario.name,
        ok,
        reason,
        watch.time_s,
        time.monotonic() - t0,
        watch.tick + 1,
        robots,
        None if math.isinf(watch.min_sep) else watch.min_sep,
        ev,
        str(log_dir),
        watch.counter.counts(),
        None,
        [e for e in ev if e["kind"] in COUPLING_EVENTS],
        [e for e in ev if e["kind"] in BATTERY_EVENTS],
        {d: _dock_summary(st) for d, st in sorted(watch.docks.items())},
        summary,
    )


def _children_ended(
    sup: Supervisor, sim: Child, handled: Iterable[Child | None]
) -> tuple[bool, str] | None:
    """Whether the run must end because a child exited: a crashed child other than the
    sim and those the caller handles itself (agents, the fleet manager) fails it; the
    sim's own end is the duration's end (ok) or a failure. None: carry on."""
    skip = [c for c in handled if c is not None]
    crashed = [c for c in sup.crashed() if c is not sim and all(c is not h for h in skip)]
    if crashed:
        return False, f"{crashed[0].name} exited with {crashed[0].returncode()}"
    rc = sim.returncode()
    if rc is not None:
        return (True, "duration over") if rc == 0 else (False, f"sim exited with {rc}")
    return None


def _dock_summary(st: wire.DockStatus) -> dict[str, object]:
    """A dock's last status as plain data; ``balance_j`` is supplied - stored - lost -
    consumed (what the energy balance leaves unexplained)."""
    return {
        "state": st.state,
        "power_on": st.power_on,
        "time_s": st.time_s,
        "power_w": st.power_w,
        "loss_w": st.loss_w,
        "shares": [asdict(s) for s in st.shares],
        "energy_supplied_j": st.energy_supplied_j,
        "energy_stored_j": st.energy_stored_j,
        "energy_lost_j": st.energy_lost_j,
        "energy_consumed_j": st.energy_consumed_j,
        # what the three terms leave unexplained (0 up to rounding)
        "balance_j": st.energy_supplied_j
        - st.energy_stored_j
        - st.energy_lost_j
        - st.energy_consumed_j,
    }


# ---------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario TOML file (see examples/)")
    p.add_argument("--realtime", action="store_true", help="step with the wall clock")
    p.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="simulated seconds at most (default: the scenario's)",
    )
    p.add_argument("--rerun", metavar="save:FILE|spawn|serve", help="also start the observer")
    p.add_argument("--json", metavar="FILE", help="write the summary as JSON")
    p.add_argument("--controller", choices=("paper", "robust"), default="paper")
    p.add_argument("--log-dir", metavar="DIR", help="where the children's logs go")
    p.add_argument(
        "--step-timeout-ms",
        type=float,
        default=2000.0,
        metavar="MS",
        help="lockstep: how long the sim waits for a live agent's motors (default 2000)",
    )
    p.add_argument(
        "--keep-alive",
        action="store_true",
        help="fleet scenarios: keep running after the tasks ended (until the duration or "
        "Ctrl-C) for tasks dispatched from outside, e.g. examples/dispatch.py",
    )
    p.add_argument(
        "--port",
        type=int,
        metavar="PORT",
        help="the router's loopback TCP port (default: a free one); clients connect to "
        "tcp/127.0.0.1:PORT",
    )


def run(args: argparse.Namespace) -> int:
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise UsageError(f"--duration: must be > 0, got {args.duration}")
    if not (math.isfinite(args.step_timeout_ms) and args.step_timeout_ms > 0):
        raise UsageError(f"--step-timeout-ms: must be > 0, got {args.step_timeout_ms}")
    try:
        result = run_scenario(
            args.scenario,
            RunOptions(
                realtime=args.realtime,
                duration_s=args.duration,
                rerun=args.rerun,
                controller=args.controller,
                log_dir=Path(args.log_dir) if args.log_dir else None,
                step_timeout_ms=args.step_timeout_ms,
                keep_alive=args.keep_alive,
                port=args.port,
            ),
        )
    except ScenarioError as exc:
        raise UsageError(str(exc)) from None
    print(result.table())
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result.to_json(), indent=2))
    return 0 if result.ok else 1
