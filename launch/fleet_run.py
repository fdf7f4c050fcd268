"""``cobot run`` for a scenario with fleet tasks: submit them on time, follow them,
judge them on the ground truth, and sum up the day.

:mod:`launch.run` starts the processes (the fleet manager among them, agents
without ``--await-task``) and drives the loop; :class:`FleetWatch` is what it
drives: it submits every ``[[tasks]]`` entry through
:class:`fleet.client.FleetClient` once the simulated time reaches its ``at_s``
(with its request id, so a retry or a restarted manager never makes two
tasks), lists the tasks every half second, and judges each task that ends
``done`` on the simulator's ground truth:

- ``goto``: the robot at the task's position (and attitude, when given) at the
  sim time the fleet marked it done;
- ``transport``: the payload at its destination (and attitude) then;
- ``telepresence``: when it was done, the standoff error ``| |t - p| - standoff |``
  and the angle between the robot's screen axis and the direction to the
  target (a point, or the body's truth: a crew member moves); the worst of both
  over the last ``duration_s`` before (the time it tracked the target) is
  reported too (``track_worst_*``): it includes the re-aiming right after the
  approach, when the target moved while the robot flew to it.

The :class:`FleetSummary` holds every task's state, robot, submit / assigned /
done sim times, wait (submit to first assigned, sim s), dispatch latency
(submit to first assigned, wall s) and reason, plus the totals; **energy used**
is defined as

    E_used = sum_i C_i (soc0_i - soc1_i) + sum_d E_stored,d + sum_d E_consumed,d

over robots ``i`` (capacity ``C_i``, state of charge at start and at the end of
the run from the simulator's describe) and docks ``d`` (what their links put
into batteries, and what the docked robots drew from the dock directly): all
the electric energy the robots' avionics and rotors used during the run. The
first two terms are the energy drawn from the batteries (reported apart).
"""

from __future__ import annotations

import bisect
import logging
import math
import statistics
import threading
import time
from collections.abc import Collection
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from cobot import so3, wire
from cobot.net import DropCounter, NoReplyError, RemoteError, guarded, request, undeclare
from cobot.scenario import Scenario, TaskEntry
from fleet.client import FleetClient, TaskRejected
from fleet.tasks import TERMINAL
from launch import day_metrics, traffic_feed
from sim.battery import BatteryParams

log = logging.getLogger("cobot.run")

#: Sim seconds between two truth frames kept for judging (the latest is always kept).
TRUTH_KEEP_EVERY_S = 0.05
#: Sim seconds of truth frames kept behind the newest (older ones are dropped in
#: batches of :data:`TRUTH_DROP_S`). A task is judged when a listing shows it ended,
#: within a second or two of wall time (more while a manager restarts), on the frames
#: of its last ``duration_s`` at most (tens of s): 300 s covers that with room, and
#: bounds the launcher's memory (20 frames per sim s of some 10 KiB each: the soak's
#: launcher grew 62 -> 315 MiB in 600 s of sim when every frame was kept).
TRUTH_WINDOW_S = 300.0
TRUTH_DROP_S = 30.0
#: Wall seconds between two task listings.
LIST_EVERY_S = 0.5
#: A task assigned within this many sim seconds of its submit found a robot free.
FREE_WAIT_S = 1.0


class RunWatcher(Protocol):
    """What :func:`subscribe_run` feeds: a run's judge (the director, the fleet watch)."""

    def _on_truth(self, key: str, frame: wire.TruthFrame) -> None: ...
    def _on_status(self, key: str, st: wire.Status) -> None: ...
    def _on_event(self, key: str, ev: wire.Event) -> None: ...
    def _on_dock(self, key: str, st: wire.DockStatus) -> None: ...


def closest_pair_m(frame: wire.TruthFrame, ids: Collection[str]) -> float:
    """The smallest distance between the centres of two of ``ids`` in ``frame`` (m);
    inf with fewer than two of them."""
    pos = [frame.position_m[i] for i, b in enumerate(frame.body_ids) if b in ids]
    if len(pos) < 2:
        return math.inf
    p = np.asarray(pos)
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
    d[np.diag_indices(len(p))] = np.inf
    return float(d.min())


def keep_newest_dock_status(docks: dict[str, wire.DockStatus], st: wire.DockStatus) -> None:
    """Hold ``st`` as its dock's status unless one of a later sim time is held already
    (statuses of one station may overtake each other on the way)."""
    last = docks.get(st.dock_id)
    if last is None or st.time_s >= last.time_s:
        docks[st.dock_id] = st


def subscribe_run(
    session: Any, keys: wire.Keys, watcher: RunWatcher, counter: DropCounter
) -> list[Any]:
    """The subscriptions a run is judged from: ground truth, robot status, sim events
    and dock status, each decoded and guarded (malformed messages counted)."""
    return [
        session.declare_subscriber(
            keys.truth_frame(), guarded(watcher._on_truth, wire.TruthFrame, counter)
        ),
        session.declare_subscriber(
            keys.status_all(), guarded(watcher._on_status, wire.Status, counter)
        ),
        session.declare_subscriber(keys.events(), guarded(watcher._on_event, wire.Event, counter)),
        session.declare_subscriber(
            keys.dock_status_all(), guarded(watcher._on_dock, wire.DockStatus, counter)
        ),
    ]


@dataclass
class TaskResult:
    """How one task went. Sim times (s) from the task's history; ``wait_s`` is
    submit to first assigned (sim), ``latency_s`` the same on the wall clock."""

    task_id: str | None
    kind: str
    state: str  # a fleet state, or "rejected" / "not submitted"
    index: int | None = None  # the scenario's [[tasks]] entry (None: the fleet's own)
    source: str = "client"
    request_id: str | None = None
    robot_id: str | None = None
    robots: list[str] = field(default_factory=list)  # every robot it was assigned to
    attempts: int = 0
    submit_s: float | None = None
    assigned_s: float | None = None
    done_s: float | None = None  # when it ended (done, failed or cancelled)
    wait_s: float | None = None
    latency_s: float | None = None
    reason: str = ""
    position_error_m: float | None = None  # judged on the truth (see the module docstring)
    attitude_error_deg: float | None = None
    judged: bool | None = None  # None: nothing to judge (or not done)
    track_worst_m: float | None = None  # telepresence: worst standoff error while tracking
    track_worst_deg: float | None = None  # and worst screen-axis angle to the target


@dataclass
class FleetSummary:
    """The fleet part of a run's result."""

    tasks: list[TaskResult]
    done: int = 0
    total: int = 0  # the scenario's and any submitted from outside
    fleet_tasks_done: int = 0  # the fleet's own (charging)
    fleet_tasks: int = 0
    time_to_finish_s: float | None = None  # sim time the last task ended
    longest_wait_s: float | None = None  # sim s, submit to first assigned
    longest_wait_task: str | None = None
    latency_p50_s: float | None = None  # wall s, submit to first assigned
    latency_max_s: float | None = None
    latency_sim_p50_s: float | None = None
    latency_sim_max_s: float | None = None
    # the same for the tasks that found a robot free (assigned within FREE_WAIT_S sim)
    free_n: int = 0
    free_latency_p50_s: float | None = None
    free_latency_max_s: float | None = None
    battery_drawn_j: float | None = None
    dock_consumed_j: float = 0.0
    energy_used_j: float | None = None
    charged_j: float = 0.0  # stored into batteries by the docks
    manager_restarts: int = 0
    socs: dict[str, tuple[float, float]] = field(default_factory=dict)  # robot: (start, end)
    day: day_metrics.DayMetrics | None = None  # a [traffic] day's figures and criteria

    def lines(self) -> list[str]:
        """The summary table's fleet lines."""
        out = [
            f"fleet: tasks done {self.done}/{self.total}"
            + (
                f" (and {self.fleet_tasks_done}/{self.fleet_tasks} charging tasks of its own)"
                if self.fleet_tasks
                else ""
            )
            + f", time to finish {_f(self.time_to_finish_s, 1)} s, longest wait "
            f"{_f(self.longest_wait_s, 1)} s"
            + (f" ({self.longest_wait_task})" if self.longest_wait_task else ""),
            f"fleet: dispatch latency (submit -> assigned) p50 {_f(self.latency_p50_s, 3)} s "
            f"max {_f(self.latency_max_s, 3)} s wall, p50 {_f(self.latency_sim_p50_s, 2)} s "
            f"max {_f(self.latency_sim_max_s, 2)} s sim; with a robot free ({self.free_n} "
            f"tasks) p50 {_f(self.free_latency_p50_s, 3)} s max {_f(self.free_latency_max_s, 3)}"
            " s wall",
            f"fleet: energy used {_f(self.energy_used_j, 0)} J = drawn from batteries "
            f"{_f(self.battery_drawn_j, 0)} J (of which recharged {self.charged_j:.0f} J) "
            f"+ drawn from docks while docked {self.dock_consumed_j:.0f} J"
            + (f"; manager restarted {self.manager_restarts}x" if self.manager_restarts else ""),
            *(self.day.lines() if self.day is not None else []),
            f"{'task':<10}{'kind':<13}{'state':<10}{'robot':<9}{'submit s':>9}{'assigned':>9}"
            f"{'ended s':>9}{'wait s':>8} {'pose err':>10}  reason",
        ]
        for t in self.tasks:
            err = "-"
            if t.position_error_m is not None:
                err = f"{t.position_error_m:.3f}m"
                if t.attitude_error_deg is not None:
                    err += f"/{t.attitude_error_deg:.0f}d"
            label = t.task_id or f"[{t.index}]"
            note = t.reason[:60]
            if t.judged is False:
                note += " (pose out of tolerance)"
            if t.track_worst_m is not None and t.track_worst_deg is not None:
                note += f" (tracking: worst {t.track_worst_m:.2f}m/{t.track_worst_deg:.0f}d)"
            out.append(
                f"{label:<10}{t.kind:<13}{t.state:<10}{(t.robot_id or '-'):<9}"
                f"{_f(t.submit_s, 1):>9}{_f(t.assigned_s, 1):>9}{_f(t.done_s, 1):>9}"
                f"{_f(t.wait_s, 1):>8} {err:>10}  {note}"
            )
        return out


def _f(x: float | None, digits: int) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = float(a @ b) / max(float(np.linalg.norm(a) * np.linalg.norm(b)), 1e-12)
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def _attitude_error_deg(q: Any, goal_q: Any) -> float:
    r = so3.quat_to_rot(np.asarray(goal_q)).T @ so3.quat_to_rot(np.asarray(q))
    return math.degrees(so3.rotation_angle(r))


class FleetWatch:
    """Submits a scenario's tasks on time, follows every task, judges the done ones.

    Parameters
    ----------
    scenario : the scenario (its ``tasks``, robots' screen axes and batteries).
    session : a Zenoh session on the run's router.
    keys : the key expressions.
    """

    def __init__(self, scenario: Scenario, session: Any, keys: wire.Keys) -> None:
        self.scenario = scenario
        self.session = session
        self.keys = keys
        self.client = FleetClient(session, keys, timeout_s=1.0)
        self.counter = DropCounter(log)
        self.lock = threading.Lock()
        # the scripted [[tasks]] and the [traffic] stream's, by index
        self.entries: tuple[TaskEntry, ...] = traffic_feed.all_entries(scenario)
        self.pending: list[TaskEntry] = sorted(self.entries, key=lambda t: (t.at_s, t.index))
        self.submitted: dict[int, str] = {}  # scenario index -> task id
        self.rejected: dict[int, str] = {}  # scenario index -> why
        self.tasks: dict[str, wire.FleetTask] = {}  # latest listing (no history)
        self.final: dict[str, wire.FleetTask] = {}  # ended ones, with their history
        self.results: dict[str, TaskResult] = {}
        self.time_s = 0.0
        self.tick = -1
        self._times: list[float] = []
        self._frames: list[wire.TruthFrame] = []
        self.latest: wire.TruthFrame | None = None
        self.status: dict[str, wire.Status] = {}
        self.samples: list[day_metrics.RobotSample] = []  # a [traffic] day's, per sim s
        self._sampled: dict[str, float] = {}
        self.docks: dict[str, wire.DockStatus] = {}
        self.events: list[dict[str, object]] = []
        self.min_sep = math.inf
        self._last_list = -math.inf
        self.manager_restarts = 0
        self._robots = {r.id for r in scenario.robots}
        self._subs = subscribe_run(session, keys, self, self.counter)

    def close(self) -> None:
        for s in self._subs:
            undeclare(s)

    # -- callbacks ---------------------------------------------------------
    def _on_truth(self, key: str, frame: wire.TruthFrame) -> None:
        with self.lock:
            self.latest = frame
            self.tick, self.time_s = frame.tick, frame.time_s
            if not self._times or frame.time_s >= self._times[-1] + TRUTH_KEEP_EVERY_S - 1e-9:
                self._times.append(frame.time_s)
                self._frames.append(frame)
                if frame.time_s - self._times[0] > TRUTH_WINDOW_S + TRUTH_DROP_S:
                    cut = bisect.bisect_left(self._times, frame.time_s - TRUTH_WINDOW_S)
                    del self._times[:cut], self._frames[:cut]
            elif frame.time_s < self._times[-1]:  # a restarted simulator: a new history
                self._times, self._frames = [frame.time_s], [frame]
            self.min_sep = min(self.min_sep, closest_pair_m(frame, self._robots))

    def _on_status(self, key: str, st: wire.Status) -> None:
        with self.lock:
            self.status[st.robot_id] = st
            if self.scenario.traffic is not None and day_metrics.keep_sample(
                self._sampled, st.robot_id, st.time_s
            ):
                self._sampled[st.robot_id] = st.time_s
                self.samples.append(
                    day_metrics.RobotSample(
                        st.robot_id, st.time_s, st.battery_soc, st.mode, st.task_id is not None
                    )
                )

    def _on_event(self, key: str, ev: wire.Event) -> None:
        with self.lock:
            self.events.append(
                {
                    "kind": ev.kind,
                    "time_s": ev.time_s,
                    "tick": ev.tick,
                    "bodies": list(ev.bodies),
                    "detail": dict(ev.detail),
                }
            )

    def _on_dock(self, key: str, st: wire.DockStatus) -> None:
        with self.lock:
            keep_newest_dock_status(self.docks, st)

    # -- submitting and following -------------------------------------------
    def submit_due(self) -> None:
        """Submit every task whose ``at_s`` has come (sim time from the truth).
        A manager that does not answer is asked again on the next call, with the
        same request id."""
        with self.lock:
            now, started = self.time_s, self.tick >= 0
        while started and self.pending and self.pending[0].at_s <= now + 1e-9:
            entry = self.pending[0]
            try:
                t0 = time.monotonic()
                tid = self.client.submit(entry.body, request_id=entry.submit_request_id, retries=0)
                if time.monotonic() - t0 > 0.5:
                    log.warning("tasks[%d]: submit took %.2f s", entry.index, time.monotonic() - t0)
            except TaskRejected as exc:
                self.rejected[entry.index] = "; ".join(exc.errors) or str(exc)
                log.warning("tasks[%d] rejected: %s", entry.index, self.rejected[entry.index])
            except (NoReplyError, RemoteError, wire.WireError) as exc:
                log.info("tasks[%d] not submitted yet (%s): trying again", entry.index, exc)
                return
            else:
                self.submitted[entry.index] = tid
                log.info("tasks[%d] submitted at %.2f s: %s", entry.index, now, tid)
            self.pending.pop(0)

    def refresh(self, force: bool = False) -> None:
        """List the tasks (every :data:`LIST_EVERY_S` of wall time); fetch and judge
        those that ended since."""
        if not force and time.monotonic() - self._last_list < LIST_EVERY_S:
            return
        self._last_list = time.monotonic()
        try:
            listed = self.client.list(limit=wire.MAX_FLEET_LIST)
        except (NoReplyError, RemoteError, wire.WireError):
            return  # the manager may be restarting
        for t in listed:
            self.tasks[t.task_id] = t
            if t.state in TERMINAL and t.task_id not in self.final:
                try:
                    full = self.client.get(t.task_id)
                except Exception:
                    continue
                self.final[t.task_id] = full
                self.results[t.task_id] = self._result(full)

    def all_submitted(self) -> bool:
        return not self.pending

    def all_ended(self) -> bool:
        """Every scenario task submitted (or rejected) and every task in the ledger ended."""
        return (
            not self.pending
            and all(tid in self.tasks for tid in self.submitted.values())
            and all(t.state in TERMINAL for t in self.tasks.values())
            and all(tid in self.final for tid in self.tasks)
        )

    def open_count(self) -> int:
        return sum(t.state not in TERMINAL for t in self.tasks.values())

    # -- judging --------------------------------------------------------------
    def _frame_at(self, t_s: float) -> wire.TruthFrame | None:
        with self.lock:
            i = bisect.bisect_right(self._times, t_s + 1e-9) - 1
            return self._frames[i] if i >= 0 else None

    def _frames_between(self, t0_s: float, t1_s: float) -> list[wire.TruthFrame]:
        with self.lock:
            a = bisect.bisect_left(self._times, t0_s - 1e-9)
            b = bisect.bisect_right(self._times, t1_s + 1e-9)
            return self._frames[a:b]

    def _entry_of(self, task: wire.FleetTask) -> TaskEntry | None:
        for k, tid in self.submitted.items():
            if tid == task.task_id:
                return self.entries[k]
        return None

    def _result(self, task: wire.FleetTask) -> TaskResult:
        entry = self._entry_of(task)
        h = task.history
        sub = h[0] if h and h[0].state == "queued" else None
        first = next((e for e in h if e.state == "assigned"), None)
        end = h[-1] if h and h[-1].state in TERMINAL else None
        res = TaskResult(
            task.task_id,
            task.kind,
            task.state,
            None if entry is None else entry.index,
            task.source,
            task.request_id,
            task.robot_id,
            [e.robot_id for e in h if e.state == "assigned" and e.robot_id],
            task.attempts,
            None if sub is None else sub.sim_time_s,
            None if first is None else first.sim_time_s,
            None if end is None else end.sim_time_s,
            reason=task.reason,
        )
        if res.robot_id is None and res.robots:
            res.robot_id = res.robots[-1]
        if sub is not None and first is not None:
            res.latency_s = first.time_s - sub.time_s
            if sub.sim_time_s is not None and first.sim_time_s is not None:
                res.wait_s = first.sim_time_s - sub.sim_time_s
        if task.state == "done" and res.done_s is not None and res.robot_id is not None:
            self._judge(task, res, entry)
        return res

    def _judge(self, task: wire.FleetTask, res: TaskResult, entry: TaskEntry | None) -> None:
        b = task.body
        tol_m, tol_deg = (
            entry.tolerances()
            if entry is not None
            else TaskEntry(0, b).tolerances()  # a task from outside: the defaults
        )
        done_s = float(res.done_s)  # type: ignore[arg-type]
        rid = str(res.robot_id)
        if b.kind in ("goto", "transport"):
            frame = self._frame_at(done_s)
            body = rid if b.kind == "goto" else str(b.payload_id)
            goal = b.position_m if b.kind == "goto" else b.destination_m
            quat = b.quat_wxyz if b.kind == "goto" else b.destination_quat_wxyz
            if frame is None or body not in frame.body_ids or goal is None:
                res.judged = False
                return
            i = frame.body_ids.index(body)
            res.position_error_m = float(np.linalg.norm(np.subtract(frame.position_m[i], goal)))
            ok = res.position_error_m <= tol_m
            if quat is not None:
                res.attitude_error_deg = _attitude_error_deg(frame.quat_wxyz[i], quat)
                ok = ok and res.attitude_error_deg <= tol_deg
            res.judged = ok
        elif b.kind == "telepresence":
            frames = self._frames_between(done_s - (b.duration_s or 0.0), done_s)
            screen = np.asarray(self._screen_axis(rid))
            standoff = b.standoff_m or 1.0

            def errors(fr: wire.TruthFrame) -> tuple[float, float] | None:
                if rid not in fr.body_ids:
                    return None
                i = fr.body_ids.index(rid)
                if b.target_m is not None:
                    target = np.asarray(b.target_m)
                elif b.target_id in fr.body_ids:
                    target = np.asarray(fr.position_m[fr.body_ids.index(b.target_id)])
                else:
                    return None
                p = np.asarray(fr.position_m[i])
                axis = so3.quat_to_rot(np.asarray(fr.quat_wxyz[i])) @ screen
                return abs(float(np.linalg.norm(target - p)) - standoff), _angle_deg(
                    axis, target - p
                )

            seen = [e for e in map(errors, frames) if e is not None]
            if seen:
                res.track_worst_m = max(e[0] for e in seen)
                res.track_worst_deg = max(e[1] for e in seen)
            last = self._frame_at(done_s)
            end = None if last is None else errors(last)
            if end is None:
                res.judged = False
                return
            res.position_error_m, res.attitude_error_deg = end
            res.judged = end[0] <= tol_m and end[1] <= tol_deg

    def _screen_axis(self, robot_id: str) -> tuple[float, float, float]:
        try:
            return self.scenario.robot(robot_id).vehicle.screen_axis
        except KeyError:
            return (1.0, 0.0, 0.0)

    # -- the end ----------------------------------------------------------------
    def final_socs(self) -> dict[str, float]:
        """Every robot's state of charge now, from the simulator's describe (the last
        statuses if it does not answer)."""
        try:
            rep = request(
                self.session, self.keys.world(), wire.WorldRequest(op="describe"), wire.WorldReply
            )
            out = {
                b.body_id: b.battery_soc
                for b in rep.bodies
                if b.kind == "robot" and b.battery_soc is not None
            }
            if out:
                return out  # type: ignore[return-value]
        except (NoReplyError, RemoteError, wire.WireError):
            pass
        with self.lock:
            return {r: s.battery_soc for r, s in self.status.items() if s.battery_soc is not None}

    def summary(self, final_socs: dict[str, float] | None = None) -> FleetSummary:
        """The tasks and the totals (see the module docstring for the energy)."""
        results: list[TaskResult] = []
        for entry in self.entries:
            tid = self.submitted.get(entry.index)
            if tid is None:
                state = "rejected" if entry.index in self.rejected else "not submitted"
                results.append(
                    TaskResult(
                        None,
                        entry.kind,
                        state,
                        entry.index,
                        request_id=entry.submit_request_id,
                        reason=self.rejected.get(entry.index, ""),
                    )
                )
        for tid in sorted(set(self.tasks) | set(self.submitted.values())):
            if tid in self.results:
                results.append(self.results[tid])
                continue
            try:
                full = self.client.get(tid)
            except Exception:
                if tid not in self.tasks:
                    results.append(TaskResult(tid, "?", "unknown", reason="the fleet did not say"))
                    continue
                full = self.tasks[tid]
            r = self._result(full)
            results.append(r)
        results.sort(key=lambda r: (r.task_id is None, r.task_id or "", r.index or 0))
        mine = [r for r in results if r.source == "client"]
        own = [r for r in results if r.source != "client"]
        s = FleetSummary(results, manager_restarts=self.manager_restarts)
        s.total = len(mine)
        s.done = sum(r.state == "done" and r.judged is not False for r in mine)
        s.fleet_tasks = len(own)
        s.fleet_tasks_done = sum(r.state == "done" for r in own)
        ends = [r.done_s for r in results if r.done_s is not None]
        s.time_to_finish_s = max(ends) if ends else None
        waits = [(r.wait_s, r.task_id) for r in mine if r.wait_s is not None]
        if waits:
            s.longest_wait_s, s.longest_wait_task = max(waits)
        lat = [r.latency_s for r in mine if r.latency_s is not None]
        if lat:
            s.latency_p50_s, s.latency_max_s = statistics.median(lat), max(lat)
        sim_lat = [r.wait_s for r in mine if r.wait_s is not None]
        if sim_lat:
            s.latency_sim_p50_s, s.latency_sim_max_s = statistics.median(sim_lat), max(sim_lat)
        free = [
            r.latency_s
            for r in mine
            if r.latency_s is not None and r.wait_s is not None and r.wait_s <= FREE_WAIT_S
        ]
        if free:
            s.free_n = len(free)
            s.free_latency_p50_s, s.free_latency_max_s = statistics.median(free), max(free)
        # energy
        with self.lock:
            docks = dict(self.docks)
        s.charged_j = sum(d.energy_stored_j for d in docks.values())
        s.dock_consumed_j = sum(d.energy_consumed_j for d in docks.values())
        if final_socs:
            drawn = 0.0
            for r in self.scenario.robots:
                if r.id not in final_socs:
                    continue
                cap_wh = r.vehicle.extra.get("battery_capacity_wh", BatteryParams().capacity_wh)
                drawn += cap_wh * 3600.0 * (r.initial_soc - final_socs[r.id])
                s.socs[r.id] = (r.initial_soc, final_socs[r.id])
            s.battery_drawn_j = drawn + s.charged_j
            s.energy_used_j = s.battery_drawn_j + s.dock_consumed_j
        if self.scenario.traffic is not None:
            cap = {
                r.id: 3600.0
                * r.vehicle.extra.get("battery_capacity_wh", BatteryParams().capacity_wh)
                for r in self.scenario.robots
            }
            with self.lock:
                samples = list(self.samples)
            s.day = day_metrics.day_metrics(results, samples, cap)
        return s

    def ok(self, summary: FleetSummary) -> tuple[bool, str]:
        """Every task done (and judged within tolerance): ok, else why not."""
        bad = [
            f"{r.task_id or f'tasks[{r.index}]'} {r.state}"
            + (" (pose out of tolerance)" if r.judged is False else "")
            for r in summary.tasks
            if r.state != "done" or r.judged is False
        ]
        if not summary.tasks:
            return True, "no tasks"
        if summary.day is not None:  # a [traffic] day: its own criteria
            return day_metrics.verdict(summary.day)
        if bad:
            return False, "tasks not done: " + ", ".join(bad[:8]) + ("..." if len(bad) > 8 else "")
        return True, f"all {len(summary.tasks)} tasks done"
