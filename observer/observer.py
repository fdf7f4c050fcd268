"""``cobot observe``: watch the fleet in Rerun, live or saved to a recording.

The observer is a Zenoh client that only listens. On start it asks the
simulator to ``describe`` the world on ``<root>/sim/world`` (retrying, within
a bound, until the simulator answers), draws the module and every body, then
logs on the ``sim_time`` timeline (seconds of simulation time):

=============================  ===============================================
``<root>/sim/truth``           body poses and trails (:class:`~cobot.wire.TruthFrame`)
``<root>/robot/*/motors``      thrust arrows and the ``rotor_u`` plot
``<root>/robot/*/status``      goals, ``position_error_m``, ``attitude_error_rad``,
                               ``saturation``, ``battery_soc`` plots; goal and
                               health changes as events
``<root>/sim/events``          the ``events`` text log; ``spawned`` describes
                               the world again, ``removed`` clears the body
``<root>/sim/clock``           tick -> time (motor commands carry only a tick)
``<root>/fleet/events``        task changes as events; while a telepresence
                               task is active, a line from its robot to its
                               target (``world/telepresence/<task id>``)
=============================  ===============================================

A :class:`~cobot.wire.FleetEvent` names the task, its kind, state and robot
but not the target: on a telepresence task's ``active`` the observer asks the
fleet for the task (``fleet/tasks/<id>``) once, and at start lists the active
ones. The line joins the robot's and the target's truth positions (a point
target stays put; a body, e.g. a crew member, is looked up in the same truth
frame) and is cleared at the event that ends the task (or leaves ``active``).
Lines are drawn ``reorder_window_s`` of truth time behind the newest frame, so
an event that the truth overtook by less than that still starts or ends the line
at its own time; a start that comes later still (the event, or the fleet's answer
about the target, late by up to :data:`LINE_BACKFILL_S` of truth time) is drawn
back from its own time on the frames kept since. Without a fleet manager nothing
of this is logged.

Poses, motor commands and status plots are decimated by simulation time to
``--rate`` Hz (the first sample of every ``1/rate`` period is kept); goal
changes, goal-state and health transitions and events are never dropped.

Messages on different keys can overtake each other (an event may arrive before
the truth frames published ahead of it), and the observer may lag the
simulator (a describe answers with the world as it is *now*), so the truth
frames are the timeline: a removal takes effect once truth has passed it by
``reorder_window_s``, and a described body is drawn from the first message
that names it (see :class:`Observer`).

Threads: Zenoh's callbacks decode and validate (:func:`cobot.net.guarded`) and
only enqueue; one worker thread feeds the :class:`~observer.recorder.FleetRecorder`
(which batches into one ``send_columns`` per entity per batch). A full queue
drops the newest message and counts it, so a slow sink never stalls Zenoh.
Anything malformed is counted per key and logged once a second, never raised.

The process prints ``cobot observe: ready ...`` once the world is described,
runs until SIGINT/SIGTERM or ``--duration`` seconds of simulation time after
the first sample it sees, then flushes and closes the recording (an ``.rrd``
file is complete) and exits 0. Without a simulator answering ``describe``
within ``--describe-timeout`` it exits 1, saying so.
``--stats FILE`` writes its counters as JSON every half second and at exit.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import queue
import shutil
import sys
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cobot import wire
from cobot.errors import UsageError
from cobot.net import (
    DropCounter,
    NetConfig,
    NoReplyError,
    RemoteError,
    add_net_arguments,
    guarded,
    keys_from_args,
    net_config_from_args,
    open_session,
    request,
)
from cobot.service import Service, Shell, serve
from cobot.task_queries import FleetError, TaskQueries
from observer.recorder import FleetRecorder, RecorderParams, RerunSink

log = logging.getLogger("cobot.observe")

HELP = "watch the fleet in Rerun, live (--spawn, --serve, --connect-viewer) or saved (--save)"

_NS_PER_S = 1_000_000_000
#: event kinds logged as warnings (the rest are INFO)
_WARN_EVENTS = frozenset(("battery_empty", "robot_timeout", "rotor_failed"))
_HEALTH_LEVEL = {"ok": "INFO", "degraded": "WARN", "fault": "ERROR"}
#: Status scalars plotted, wire field -> series label
_STATUS_SERIES = (
    ("position_error_m", "|e_p| (m)"),
    ("attitude_error_rad", "|e_R| (rad)"),
    ("saturation", "max |u_i|"),
    ("battery_soc", "state of charge"),
)


# ---------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------


#: How far back (s of truth time) a telepresence line that starts late is drawn from
#: the frames kept: the fleet's event or its answer about the target may come after
#: the truth frames that follow it.
LINE_BACKFILL_S = 5.0


@dataclass(frozen=True)
class ObserverParams:
    """How the observer samples and waits.

    ``rate_hz``: poses, rotor commands and status plots are kept at most this
    often per body, by simulation time. ``duration_s``: stop after this much
    simulation time from the first sample (``None``: until a signal).
    ``describe_timeout_s``: how long start-up waits for the simulator's
    describe reply; ``describe_retry_s``: the pause between attempts and the
    timeout of each. ``redescribe_interval_s``: at most one re-describe per
    this much wall time when truth names bodies the observer does not know.
    ``queue_max``: messages waiting for the worker before new ones are dropped.
    ``reorder_window_s``: how far (simulation time) messages on different keys
    may overtake each other; removals and the end wait this long on the truth.
    """

    rate_hz: float = 50.0
    duration_s: float | None = None
    reorder_window_s: float = 0.1
    describe_timeout_s: float = 30.0
    describe_retry_s: float = 0.5
    redescribe_interval_s: float = 1.0
    queue_max: int = 200_000

    def __post_init__(self) -> None:
        for name in ("rate_hz", "describe_timeout_s", "describe_retry_s", "redescribe_interval_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"ObserverParams.{name} must be finite and > 0, got {v!r}")
        w = self.reorder_window_s
        if not (isinstance(w, int | float) and math.isfinite(w) and w >= 0):
            raise ValueError(f"ObserverParams.reorder_window_s must be finite and >= 0, got {w!r}")
        d = self.duration_s
        if d is not None and not (isinstance(d, int | float) and math.isfinite(d) and d > 0):
            raise ValueError(f"ObserverParams.duration_s must be finite and > 0 or None, got {d!r}")
        if not (isinstance(self.queue_max, int) and self.queue_max >= 1):
            raise ValueError(
                f"ObserverParams.queue_max must be an integer >= 1, got {self.queue_max}"
            )


# ---------------------------------------------------------------------------
# Pure helpers: tick -> time, decimation
# ---------------------------------------------------------------------------


class TickClock:
    """Simulation time of a tick, for messages that carry only a tick (Motors).

    Remembers the exact ``(tick, time)`` of the last ``memory`` truth frames and
    clock messages; other ticks are extrapolated from the newest one with the
    tick period (the clock's ``dt_s``, else the world's control period, else
    estimated from two observations). A restarted simulator (tick going back)
    forgets the old run.
    """

    def __init__(self, memory: int = 4096) -> None:
        self._memory = memory
        self._times: OrderedDict[int, float] = OrderedDict()
        self._latest: tuple[int, float] | None = None
        self._dt_s: float | None = None  # given by the clock
        self._default_dt_s: float | None = None  # the world's control period
        self._est_dt_s: float | None = None

    def observe(self, tick: int, time_s: float, dt_s: float | None = None) -> None:
        """Record that ``tick`` happened at ``time_s`` (seconds); ``dt_s`` per tick if known."""
        if dt_s is not None:
            self._dt_s = float(dt_s)
        latest = self._latest
        if latest is not None:
            if tick < latest[0]:  # a new run: its times are not the old run's
                self._times.clear()
                self._est_dt_s = None
            elif tick > latest[0]:
                self._est_dt_s = (time_s - latest[1]) / (tick - latest[0])
        if latest is None or tick >= latest[0] or not self._times:
            self._latest = (tick, time_s)
        self._times[tick] = time_s
        self._times.move_to_end(tick)
        while len(self._times) > self._memory:
            self._times.popitem(last=False)

    def set_default_dt(self, dt_s: float | None) -> None:
        """The period of one tick when nothing better is known (``WorldReply.control_period_s``)."""
        self._default_dt_s = None if dt_s is None else float(dt_s)

    @property
    def dt_s(self) -> float | None:
        return self._dt_s or self._default_dt_s or self._est_dt_s

    def time_of(self, tick: int) -> float | None:
        """Simulation time of ``tick`` (s), or ``None`` before anything is known."""
        t = self._times.get(tick)
        if t is not None:
            return t
        if self._latest is None:
            return None
        dt = self.dt_s
        if dt is None:
            return None
        k0, t0 = self._latest
        t = t0 + (tick - k0) * dt
        return t if t >= 0.0 else None


class Decimator:
    """Keeps the first sample of every ``1/rate_hz`` period of simulation time, per key.

    Periods are counted in integer nanoseconds, so 100 Hz samples at
    ``k * 0.01`` s decimated to 50 Hz keep exactly the even ``k``. Time going
    back (a restarted simulator) starts the key afresh.
    """

    def __init__(self, rate_hz: float) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be finite and > 0, got {rate_hz!r}")
        self._period_ns = max(1, round(_NS_PER_S / rate_hz))
        self._last: dict[object, int] = {}

    def keep(self, key: object, t_s: float) -> bool:
        """Whether the sample of ``key`` at ``t_s`` seconds opens a new period."""
        k = round(t_s * _NS_PER_S) // self._period_ns
        last = self._last.get(key)
        if last is not None and last - 1 <= k <= last:
            return False  # same period (or a sample one period late: out of order)
        self._last[key] = k
        return True


# ---------------------------------------------------------------------------
# The observer core: decoded messages in, recorder calls out (one thread)
# ---------------------------------------------------------------------------


@dataclass
class Counts:
    """Per message kind: received, logged, skipped by decimation, unusable."""

    received: int = 0
    logged: int = 0
    decimated: int = 0
    unknown: int = 0  # names a body the observer does not know, or has no time yet


@dataclass
class _Telepresence:
    """An active telepresence task as the observer draws it."""

    task_id: str
    robot_id: str
    target_m: tuple[float, ...] | None
    target_id: str | None
    start_s: float
    end_s: float | None = None
    shown: bool = False  # a line is drawn now (not cleared since)
    label: str = ""

    def __post_init__(self) -> None:
        self.label = f"{self.task_id}: {self.robot_id} -> {self.target_id or 'point'}"


@dataclass
class _Frame:
    """A kept truth frame waiting ``reorder_window_s`` for the telepresence lines."""

    t_s: float
    ids: tuple[str, ...]
    position_m: np.ndarray  # (K, 3)
    rows: dict[str, int] | None = None  # body id -> row, built when needed


def _box_of(reply: wire.WorldReply) -> tuple[np.ndarray, np.ndarray]:
    if reply.module_min_m is not None and reply.module_max_m is not None:
        lo, hi = np.asarray(reply.module_min_m), np.asarray(reply.module_max_m)
        if np.all(hi > lo):
            return lo, hi
    # No box in the reply: enclose the bodies, so the view has a sensible extent.
    pos = np.array([b.position_m for b in reply.bodies]).reshape(-1, 3)
    if len(pos) == 0:
        return np.full(3, -1.0), np.full(3, 1.0)
    log.warning("the world reply has no module box; drawing one around the bodies")
    return pos.min(axis=0) - 1.0, pos.max(axis=0) + 1.0


class Observer:
    """Turns decoded wire messages into :class:`FleetRecorder` calls.

    Not thread-safe by design: the worker thread is its only caller.

    Messages on different keys may arrive out of order (an event can overtake
    the truth frames published before it), so the truth frames are the
    timeline: a body's removal takes effect, and ``duration_s`` ends the
    observation, only once truth has moved ``reorder_window_s`` past them; a
    body met in truth, motors or status before its ``spawned`` event is
    described at once (then at most once per ``redescribe_interval_s``).

    Parameters
    ----------
    recorder : where the data go (already showing the module).
    params : :class:`ObserverParams`.
    describe : returns a fresh ``describe`` reply (raises on failure); used when
        bodies appear. ``None``: never re-describe.
    clock : monotonic seconds, for rate-limiting re-describes.
    fleet_task : returns a fleet task by id (``TaskQueries.get``; raises on
        failure), for a telepresence task's target. ``None``: no lines.
    """

    KINDS = ("truth", "clock", "motors", "status", "event", "dock", "fleet")

    def __init__(
        self,
        recorder: FleetRecorder,
        params: ObserverParams,
        describe: Callable[[], wire.WorldReply] | None = None,
        clock: Callable[[], float] = time.monotonic,
        fleet_task: Callable[[str], wire.FleetTask] | None = None,
    ) -> None:
        self.recorder = recorder
        self.params = params
        self._describe = describe
        self._fleet_task = fleet_task
        self._tele: list[_Telepresence] = []  # lines drawn or still to clear, by start
        self._tele_bodies: dict[str, wire.FleetTaskBody] = {}  # task id -> what it asked for
        self._frames: deque[_Frame] = deque()  # kept truth, not yet drawn into lines
        self._drawn: deque[_Frame] = deque()  # the last LINE_BACKFILL_S of drawn frames
        self._clock = clock
        self._ticks = TickClock()
        self._decimate = Decimator(params.rate_hz)
        self.counts: dict[str, Counts] = {k: Counts() for k in self.KINDS}
        self._kinds: dict[str, str] = {}  # body id -> kind
        self._n_rotors: dict[str, int] = {}
        self._removals: dict[str, float] = {}  # body id -> time it is gone from
        self._frame_ids: tuple[str, ...] | None = None
        self._frame_sel: tuple[np.ndarray, tuple[str, ...], bool] | None = None
        self._described: dict[str, wire.BodyInfo] = {}  # the last describe's bodies
        self._tried: dict[str, float] = {}  # body id -> wall time it was last described for
        self._goal: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {}
        self._goal_state: dict[str, str] = {}
        self._health: dict[str, str] = {}
        self._stack: dict[str, tuple[str, str | None]] = {}
        self._dock_state: dict[str, tuple[str, bool, str | None]] = {}
        self.t_first_s: float | None = None
        self.t_last_s: float | None = None  # newest truth or clock time
        #: set once truth is past ``duration_s`` (and the reorder window)
        self.done = False
        self.describes = 0

    # -- the world ---------------------------------------------------------

    def apply_world(
        self, reply: wire.WorldReply, t_s: float | None = None, add: Sequence[str] | None = None
    ) -> None:
        """Take in a describe reply.

        Parameters
        ----------
        reply : the simulator's ``describe`` answer (the world as it is now).
        t_s : the simulation time the answer is used at (default the reply's
            time, else the newest time seen): bodies added now appear from it.
        add : the bodies to draw now (default all). Others are remembered and
            drawn when a message first names them, at that message's time: the
            observer may lag the simulator, so "in the reply" is not "born now".

        Known bodies missing from the reply are removed from the reply's time
        (when the removal's own event has not said when).
        """
        self.describes += 1
        if t_s is None:
            t_s = reply.time_s if reply.time_s is not None else (self.t_last_s or 0.0)
        if reply.control_period_s is not None:
            self._ticks.set_default_dt(reply.control_period_s)
        if reply.tick is not None and reply.time_s is not None:
            self._ticks.observe(reply.tick, reply.time_s)
        self._described = {b.body_id: b for b in reply.bodies}
        gone_s = reply.time_s if reply.time_s is not None else t_s
        for body_id in self._kinds:
            if body_id not in self._described:
                self._removals.setdefault(body_id, gone_s)
        for body_id in self._described if add is None else add:
            self._add(body_id, t_s)

    def _add(self, body_id: str, t_s: float) -> bool:
        """Draw a described body from ``t_s``; False if it is not described."""
        b = self._described.get(body_id)
        if b is None:
            return False
        if body_id in self._removals:  # gone and back again under the same id
            self._remove(body_id)
        if body_id in self._kinds:
            return True
        v = b.vehicle
        if v is None:  # nothing to draw but a marker-sized cylinder
            self.recorder.add_body(body_id, b.kind, radius_m=0.1, height_m=0.1, t_s=t_s)
        else:
            self.recorder.add_body(body_id, b.kind, v, t_s=t_s)
        self._kinds[body_id] = b.kind
        self._n_rotors[body_id] = v.n_rotors if v is not None else 0
        self._frame_ids = None
        return True

    def _remove(self, body_id: str) -> None:
        t_s = self._removals.pop(body_id)
        self._described.pop(body_id, None)
        if body_id in self._kinds:
            self.recorder.remove_body(t_s, body_id)
            del self._kinds[body_id]
            self._n_rotors.pop(body_id, None)
            for d in (self._goal, self._goal_state, self._health):
                d.pop(body_id, None)
            self._frame_ids = None

    def _apply_removals(self, until_s: float) -> None:
        for body_id, t_s in list(self._removals.items()):
            if t_s <= until_s:
                self._remove(body_id)

    def finish(self) -> None:
        """Apply what waits for the timeline (removals, telepresence lines); call
        before closing the recorder."""
        self._apply_removals(math.inf)
        self._draw_lines(math.inf)

    def _redescribe(self, t_s: float, add: Sequence[str]) -> None:
        if self._describe is None:
            return
        try:
            reply = self._describe()
        except (NoReplyError, RemoteError, wire.WireError) as exc:
            log.warning("re-describing the world failed: %s", exc)
            return
        if reply.ok:
            self.apply_world(reply, t_s, add)
        else:
            log.warning("the simulator refused describe: %s", reply.reason)

    def _ensure(self, ids: Sequence[str], t_s: float) -> None:
        """Draw the bodies of ``ids`` met at ``t_s`` that are not drawn yet: from the
        last describe if it has them, else describe again (at once for a body not
        asked about yet, then once per interval at most)."""
        missing = [b for b in ids if b not in self._kinds and not self._add(b, t_s)]
        if not missing:
            return
        now = self._clock()
        interval = self.params.redescribe_interval_s
        if any(now - self._tried.get(b, -math.inf) >= interval for b in missing):
            if len(self._tried) > 4 * wire.MAX_BODIES:  # bounded memory
                self._tried.clear()
            for b in missing:
                self._tried[b] = now
            self._redescribe(t_s, missing)

    # -- time --------------------------------------------------------------

    def _timeline(self, t_s: float) -> None:
        """Truth or clock reached ``t_s``: apply what was waiting for it."""
        if self.t_first_s is None:
            self.t_first_s = t_s
        if self.t_last_s is not None and t_s < self.t_last_s - 1.0:
            self.t_last_s = t_s  # the simulator restarted
        self.t_last_s = t_s if self.t_last_s is None else max(self.t_last_s, t_s)
        window = self.params.reorder_window_s
        if self._removals:
            self._apply_removals(t_s - window)
        d = self.params.duration_s
        if d is not None and t_s > self.t_first_s + d + window:
            self.done = True

    def _in_window(self, t_s: float) -> bool:
        """Whether a sample at ``t_s`` is inside the observed duration."""
        if self.t_first_s is None:
            self.t_first_s = t_s
        d = self.params.duration_s
        return d is None or t_s <= self.t_first_s + d + 1e-9

    # -- messages ------------------------------------------------------------

    def handle(self, kind: str, key: str, msg: wire.Message) -> None:
        """Dispatch one decoded message of ``kind`` (one of :attr:`KINDS`)."""
        self.counts[kind].received += 1
        getattr(self, f"on_{kind}")(key, msg)

    def on_clock(self, key: str, msg: wire.Clock) -> None:
        self._ticks.observe(msg.tick, msg.time_s, msg.dt_s)
        self._timeline(msg.time_s)

    def _select(self, ids: tuple[str, ...]) -> tuple[np.ndarray, tuple[str, ...], bool]:
        # Frames usually list the same bodies every tick: compute the subset once.
        if ids != self._frame_ids or self._frame_sel is None:
            rows = [i for i, b in enumerate(ids) if b in self._kinds]
            self._frame_sel = (
                np.array(rows, np.intp),
                tuple(ids[i] for i in rows),
                len(rows) == len(ids),
            )
            self._frame_ids = ids
        return self._frame_sel

    def on_truth(self, key: str, msg: wire.TruthFrame) -> None:
        c = self.counts["truth"]
        t = msg.time_s
        self._ticks.observe(msg.tick, t)
        self._timeline(t)
        if not self._in_window(t):
            return
        rows, ids, complete = self._select(msg.body_ids)
        if not complete:
            c.unknown += 1
            self._ensure(msg.body_ids, t)
            rows, ids, _ = self._select(msg.body_ids)
        if not self._decimate.keep("truth", t):
            c.decimated += 1
            return
        if len(ids) == 0:
            return
        all_pos = np.asarray(msg.position_m, dtype=float)
        pos = all_pos[rows]
        quat = np.asarray(msg.quat_wxyz, dtype=float)[rows]
        self.recorder.log_truth(t, ids, pos, quat)
        c.logged += 1
        # Every body of the frame (crew too: the describe leaves them out).
        self._frames.append(_Frame(t, msg.body_ids, all_pos))
        self._draw_lines(t - self.params.reorder_window_s)

    def _robot(self, key: str, msg_robot: str, what: str) -> bool:
        if key and not key.endswith(f"/{msg_robot}/{what}"):
            raise ValueError(f"message for robot {msg_robot!r} arrived on {key!r}")
        return msg_robot in self._kinds

    def on_motors(self, key: str, msg: wire.Motors) -> None:
        c = self.counts["motors"]
        rid = msg.robot_id
        known = self._robot(key, rid, "motors")
        t = self._ticks.time_of(msg.tick)
        if t is None:
            c.unknown += 1
            return
        if not known:
            self._ensure((rid,), t)
            if rid not in self._kinds:
                c.unknown += 1
                return
        n = self._n_rotors.get(rid, 0)
        if len(msg.commands) != n:
            raise ValueError(f"{len(msg.commands)} rotor commands for robot {rid!r} of {n} rotors")
        if not self._in_window(t):
            return
        if not self._decimate.keep(("motors", rid), t):
            c.decimated += 1
            return
        self.recorder.log_commands(t, rid, msg.commands)
        c.logged += 1

    def on_status(self, key: str, msg: wire.Status) -> None:
        c = self.counts["status"]
        rid, t = msg.robot_id, msg.time_s
        if not self._robot(key, rid, "status"):
            self._ensure((rid,), t)
            if rid not in self._kinds:
                c.unknown += 1
                return
        if not self._in_window(t):
            return
        rec = self.recorder
        # Changes are never decimated: a goal or a failure must not be lost.
        if msg.goal_position_m is not None:
            goal = (msg.goal_position_m, msg.goal_quat_wxyz or (1.0, 0.0, 0.0, 0.0))
            if self._goal.get(rid) != goal:
                self._goal[rid] = goal
                rec.log_goal(t, rid, goal[0], goal[1])
        if msg.goal_state != self._goal_state.get(rid, "none"):
            self._goal_state[rid] = msg.goal_state
            why = f" ({'; '.join(msg.faults)})" if msg.faults and msg.goal_state == "failed" else ""
            level = "WARN" if msg.goal_state == "failed" else "INFO"
            rec.log_event(t, f"{rid}: goal {msg.goal_state}{why}", level)
        stack = (msg.stack_role, msg.stack_id)
        if stack != self._stack.get(rid, ("none", None)):
            self._stack[rid] = stack
            what = "solo" if msg.stack_role == "none" else f"{msg.stack_role} of {msg.stack_id}"
            rec.log_event(t, f"{rid}: {what}")
        if msg.health != self._health.get(rid, "ok"):
            self._health[rid] = msg.health
            faults = f": {'; '.join(msg.faults)}" if msg.faults else ""
            rec.log_event(t, f"{rid}: health {msg.health}{faults}", _HEALTH_LEVEL[msg.health])
        if not self._decimate.keep(("status", rid), t):
            c.decimated += 1
            return
        for field, label in _STATUS_SERIES:
            v = getattr(msg, field)
            if v is not None:
                rec.log_series(t, rid, field, v, names=[label])
        c.logged += 1

    def on_dock(self, key: str, msg: wire.DockStatus) -> None:
        """A dock station's status: its state changes as events, power and energy as plots."""
        c = self.counts["dock"]
        did, t = msg.dock_id, msg.time_s
        if did not in self._kinds:
            self._ensure((did,), t)
            if did not in self._kinds:
                c.unknown += 1
                return
        if not self._in_window(t):
            return
        state = (msg.state, msg.power_on, msg.reserved_by)
        if state != self._dock_state.get(did):
            self._dock_state[did] = state
            who = f", reserved by {msg.reserved_by}" if msg.reserved_by else ""
            power = "on" if msg.power_on else "off"
            self.recorder.log_event(t, f"dock {did}: {msg.state}, power {power}{who}")
        if not self._decimate.keep(("dock", did), t):
            c.decimated += 1
            return
        rec = self.recorder
        rec.log_series(t, did, "power_w", (msg.power_w, msg.loss_w), names=["out (W)", "lost (W)"])
        rec.log_series(
            t,
            did,
            "energy_j",
            (msg.energy_supplied_j, msg.energy_stored_j, msg.energy_lost_j),
            names=["supplied (J)", "stored (J)", "lost (J)"],
        )
        c.logged += 1

    def on_event(self, key: str, msg: wire.Event) -> None:
        c = self.counts["event"]
        t = msg.time_s
        if not self._in_window(t):
            return
        detail = ", ".join(f"{k}={v}" for k, v in msg.detail.items())
        text = msg.kind + (f" {', '.join(msg.bodies)}" if msg.bodies else "")
        text += f" ({detail})" if detail else ""
        level = "WARN" if msg.kind in _WARN_EVENTS else "INFO"
        self.recorder.log_event(t, text, level)
        c.logged += 1
        if msg.kind == "removed":
            for b in msg.bodies:
                if b in self._kinds:
                    self._removals[b] = t  # the event knows best when
                else:
                    self._described.pop(b, None)  # never drawn: nothing to clear
        elif msg.kind == "spawned":
            self._redescribe(t, msg.bodies)  # for the new body's vehicle

    # -- the fleet: telepresence lines ----------------------------------------

    def on_fleet(self, key: str, msg: wire.FleetEvent) -> None:
        """A fleet task changed state: an event line; a telepresence task's line
        starts at ``active`` and ends when it leaves ``active``."""
        c = self.counts["fleet"]
        t = msg.sim_time_s if msg.sim_time_s is not None else self.t_last_s
        if t is None:
            c.unknown += 1  # no time to put it at yet
            return
        if not self._in_window(t):
            return
        who = f" on {msg.robot_id}" if msg.robot_id else ""
        why = f": {msg.reason}" if msg.reason else ""
        level = "WARN" if msg.state == "failed" else "INFO"
        self.recorder.log_event(t, f"task {msg.task_id} ({msg.kind}) {msg.state}{who}{why}", level)
        c.logged += 1
        if msg.kind != "telepresence":
            return
        if msg.state == "active":
            if msg.robot_id is None:
                c.unknown += 1
                return
            body = self._tele_bodies.get(msg.task_id)
            if body is None:
                body = self._ask_task(msg.task_id)
                if body is None:
                    c.unknown += 1
                    return
            self._start_line(msg.task_id, msg.robot_id, body, t)
        else:
            self._end_line(msg.task_id, t)

    def start_tasks(self, tasks: Sequence[wire.FleetTask], t_s: float) -> None:
        """Tasks already active when the observer starts (a ``fleet/tasks`` list):
        their lines start at ``t_s``."""
        for task in tasks:
            if task.kind == "telepresence" and task.state == "active" and task.robot_id:
                self._start_line(task.task_id, task.robot_id, task.body, t_s)

    def _ask_task(self, task_id: str) -> wire.FleetTaskBody | None:
        if self._fleet_task is None:
            return None
        try:
            task = self._fleet_task(task_id)
        except (NoReplyError, RemoteError, wire.WireError, FleetError) as exc:
            log.warning("telepresence task %s: no target known: %s", task_id, exc)
            return None
        return task.body

    def _start_line(
        self, task_id: str, robot_id: str, body: wire.FleetTaskBody, t_s: float
    ) -> None:
        if body.target_m is None and body.target_id is None:
            return  # the fleet validates this; nothing to draw to
        if len(self._tele_bodies) > 4 * wire.MAX_FLEET_LIST:  # bounded memory
            self._tele_bodies.clear()
        self._tele_bodies[task_id] = body
        for tp in self._tele:
            if tp.task_id == task_id and tp.end_s is None:
                if tp.robot_id == robot_id:
                    return  # already drawn (the start-up list and the event both said so)
                tp.end_s = max(t_s, tp.start_s)  # another robot took it over
        target_m = None if body.target_m is None else tuple(map(float, body.target_m))
        tp = _Telepresence(task_id, robot_id, target_m, body.target_id, t_s)
        self._tele.append(tp)
        for f in self._drawn:  # a late start: the frames already past its time
            if f.t_s >= t_s:
                self._draw_line(tp, f)

    def _end_line(self, task_id: str, t_s: float) -> None:
        for tp in self._tele:
            if tp.task_id == task_id and tp.end_s is None:
                tp.end_s = max(t_s, tp.start_s)

    def _draw_lines(self, until_s: float) -> None:
        """Draw the lines of the kept frames up to ``until_s``, in time order, clearing
        each ended line once the frames pass its end."""
        frames, drawn = self._frames, self._drawn
        while frames and frames[0].t_s <= until_s:
            f = frames.popleft()
            if self._tele:
                self._clear_ended(f.t_s)
                for tp in self._tele:
                    if tp.start_s <= f.t_s:
                        self._draw_line(tp, f)
            drawn.append(f)
        while drawn and drawn[0].t_s < until_s - LINE_BACKFILL_S:
            drawn.popleft()
        if self._tele:
            self._clear_ended(until_s)

    def _clear_ended(self, t_s: float) -> None:
        ended = [tp for tp in self._tele if tp.end_s is not None and tp.end_s <= t_s]
        for tp in ended:
            if tp.shown:
                self.recorder.clear_telepresence(tp.end_s, tp.task_id)  # type: ignore[arg-type]
            self._tele.remove(tp)

    def _draw_line(self, tp: _Telepresence, f: _Frame) -> None:
        if f.rows is None:
            f.rows = {b: i for i, b in enumerate(f.ids)}
        rows = f.rows
        i = rows.get(tp.robot_id)
        if tp.target_m is not None:
            target = tp.target_m
        else:
            j = rows.get(tp.target_id or "")
            target = None if j is None else f.position_m[j]
        if i is None or target is None:
            if tp.shown:  # the robot or its target is not in the world now
                self.recorder.clear_telepresence(f.t_s, tp.task_id)
                tp.shown = False
            return
        self.recorder.log_telepresence(
            f.t_s, tp.task_id, tp.robot_id, f.position_m[i], target, tp.label
        )
        tp.shown = True

    def stats(self) -> dict[str, Any]:
        """Counters per kind, the simulation time span seen and the bodies known."""
        return {
            "counts": {k: vars(c).copy() for k, c in self.counts.items()},
            "sim_time_first_s": self.t_first_s,
            "sim_time_last_s": self.t_last_s,
            "bodies": sorted(self._kinds),
            "telepresence": sorted(tp.task_id for tp in self._tele if tp.end_s is None),
            "describes": self.describes,
            "done": self.done,
        }


# ---------------------------------------------------------------------------
# The process: Zenoh in, a worker thread, the recorder out
# ---------------------------------------------------------------------------


_STOP = object()


class _Pipe:
    """Zenoh callbacks -> bounded queue -> the worker thread -> :class:`Observer`."""

    def __init__(self, queue_max: int, counter: DropCounter) -> None:
        self.queue: queue.Queue[Any] = queue.Queue(maxsize=queue_max)
        self.counter = counter
        self.high_water = 0
        self.worker_cpu_s = 0.0
        self.overflow = 0

    def handler(self, kind: str) -> Callable[[str, wire.Message], None]:
        q = self.queue

        def enqueue(key: str, msg: wire.Message) -> None:
            try:
                q.put_nowait((kind, key, msg))
            except queue.Full:
                self.overflow += 1
                self.counter.drop(key, "observer queue full: the recorder is behind")

        return enqueue

    def work(self, observer: Observer, done: threading.Event) -> None:
        q, counter = self.queue, self.counter
        while True:
            item = q.get()
            if item is _STOP:
                break
            self.high_water = max(self.high_water, q.qsize() + 1)
            kind, key, msg = item
            try:
                observer.handle(kind, key, msg)
            except Exception as exc:  # a bad message must not end the recording
                counter.drop(key, f"not recorded: {exc}")
            if observer.done:
                done.set()
        self.worker_cpu_s = time.thread_time()


def _sinks(args: argparse.Namespace) -> list[RerunSink]:
    sinks: list[RerunSink] = []
    if args.save:
        parent = Path(args.save).resolve().parent
        if not parent.is_dir():
            raise UsageError(f"--save: no folder {str(parent)!r} for {args.save!r}")
        sinks.append(RerunSink.save(args.save))
    if args.serve is not None:
        if not 0 < args.serve < 65536:
            raise UsageError(f"--serve: port must be in 1..65535, got {args.serve}")
        sinks.append(RerunSink.serve(args.serve))
    if args.connect_viewer:
        sinks.append(RerunSink.connect(args.connect_viewer))
    if args.spawn or not sinks:
        if not 0 < args.spawn_port < 65536:
            raise UsageError(f"--spawn-port: must be in 1..65535, got {args.spawn_port}")
        if shutil.which("rerun") is None:
            raise UsageError(
                "--spawn (the default without --save/--serve/--connect-viewer) needs the "
                "`rerun` viewer on PATH (it comes with rerun-sdk); or use --save FILE.rrd"
            )
        sinks.append(RerunSink.spawn(args.spawn_port))
    return sinks


def _recorder_params(args: argparse.Namespace) -> RecorderParams | None:
    z = getattr(args, "table_z", None)
    if z is None:
        return None
    if not math.isfinite(z):
        raise UsageError(f"--table-z: expected a finite height in m, got {z}")
    return RecorderParams(table_z_m=z)


def params_from_args(args: argparse.Namespace) -> ObserverParams:
    """The :class:`ObserverParams` of the parsed flags (bad values raise UsageError)."""
    for flag, v, unit in (
        ("--rate", args.rate, "Hz"),
        ("--duration", args.duration, "seconds"),
        ("--describe-timeout", args.describe_timeout, "seconds"),
    ):
        if v is None and flag == "--duration":
            continue
        if v is None or not (math.isfinite(v) and v > 0):
            raise UsageError(f"{flag}: expected a positive number of {unit}, got {v}")
    return ObserverParams(
        rate_hz=args.rate,
        duration_s=args.duration,
        describe_timeout_s=args.describe_timeout,
        describe_retry_s=min(0.5, args.describe_timeout),
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("where the recording goes (several may be given)")
    g.add_argument("--save", metavar="FILE", help="write a Rerun recording (.rrd) to FILE")
    g.add_argument(
        "--spawn",
        action="store_true",
        help="start a Rerun viewer and stream to it (the default when no other sink is given)",
    )
    g.add_argument(
        "--spawn-port", type=int, default=9876, metavar="PORT", help="the spawned viewer's port"
    )
    g.add_argument(
        "--serve",
        type=int,
        nargs="?",
        const=9876,
        metavar="PORT",
        help="host a gRPC server (default port 9876) that viewers connect to",
    )
    g.add_argument(
        "--connect-viewer",
        metavar="URL",
        help="stream to a running viewer or server, e.g. rerun+http://127.0.0.1:9876/proxy",
    )
    o = parser.add_argument_group("what is recorded")
    o.add_argument(
        "--rate",
        type=float,
        default=ObserverParams.rate_hz,
        metavar="HZ",
        help="poses, rotor commands and status plots per body per second of simulation time "
        f"(default {ObserverParams.rate_hz:g})",
    )
    o.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="stop after this many seconds of simulation time (default: until SIGINT/SIGTERM)",
    )
    o.add_argument(
        "--describe-timeout",
        type=float,
        default=ObserverParams.describe_timeout_s,
        metavar="S",
        help="how long to wait at start for the simulator to describe the world "
        f"(default {ObserverParams.describe_timeout_s:g} s)",
    )
    o.add_argument(
        "--table-z",
        type=float,
        metavar="M",
        help="the planar testbed: draw the air-bearing table's surface at this height",
    )
    o.add_argument(
        "--stats",
        metavar="FILE",
        help="write the counters as JSON to FILE (every 0.5 s and at exit)",
    )
    add_net_arguments(parser)


def _describe_until(
    session: Any, keys: wire.Keys, params: ObserverParams, stop: threading.Event
) -> wire.WorldReply | None:
    """Ask for ``describe`` until the simulator answers ``ok``, ``stop`` is set or time is up."""
    deadline = time.monotonic() + params.describe_timeout_s
    last = "nobody answered"
    while not stop.is_set():
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError(
                f"no describe reply on {keys.world_view()} within {params.describe_timeout_s:g} s "
                f"({last}); is `cobot sim` running on the same network and key root?"
            )
        t0 = time.monotonic()
        try:
            reply = request(
                session,
                keys.world_view(),
                wire.WorldRequest(op="describe"),
                wire.WorldReply,
                timeout_s=min(params.describe_retry_s, left),
            )
            if reply.ok:
                return reply
            last = f"refused: {reply.reason}"
        except (NoReplyError, RemoteError, wire.WireError) as exc:
            last = str(exc)
        # No queryable yet answers at once: pause before the next attempt.
        stop.wait(max(0.0, params.describe_retry_s - (time.monotonic() - t0)))
    return None


def _active_telepresence(fleet: TaskQueries) -> list[wire.FleetTask]:
    """The fleet's active telepresence tasks; none when no fleet manager answers."""
    try:
        return fleet.list(state="active", kind="telepresence")
    except (NoReplyError, RemoteError, wire.WireError) as exc:
        log.debug("no fleet tasks listed: %s", exc)
        return []


def _write_stats(path: str | None, stats: dict[str, Any]) -> None:
    if not path:
        return
    tmp = f"{path}.tmp"
    try:
        with open(tmp, "w") as f:
            json.dump(stats, f, indent=1, sort_keys=True)
        os.replace(tmp, path)  # readers never see half a file
    except OSError as exc:  # the counters are a courtesy: never end the recording for them
        log.warning("cannot write --stats %s: %s", path, exc)


def observe(
    net: NetConfig,
    keys: wire.Keys,
    sinks: Sequence[RerunSink],
    params: ObserverParams,
    stop: threading.Event,
    *,
    recorder_params: RecorderParams | None = None,
    on_ready: Callable[[str], None] = lambda _: None,
    on_waiting: Callable[[str], None] = lambda _: None,
    stats_path: str | None = None,
) -> dict[str, Any]:
    """Run the observer until ``stop`` is set or ``params.duration_s`` has passed.

    ``on_waiting(key)`` is called once subscribed, before asking the simulator
    to describe the world on ``key``; ``on_ready(description)`` once recording.
    Returns the final counters (as written to ``stats_path``). Raises
    ``TimeoutError`` when the simulator does not describe the world in time.
    """
    counter = DropCounter(log)
    pipe = _Pipe(params.queue_max, counter)
    with open_session(net) as session:
        # Subscribe before describing, so nothing between the two is missed.
        subs = [
            session.declare_subscriber(key, guarded(pipe.handler(kind), cls, counter))
            for kind, key, cls in (
                ("truth", keys.truth_frame(), wire.TruthFrame),
                ("clock", keys.clock(), wire.Clock),
                ("motors", keys.motors_all(), wire.Motors),
                ("status", keys.status_all(), wire.Status),
                ("event", keys.events(), wire.Event),
                ("dock", keys.dock_status_all(), wire.DockStatus),
                ("fleet", keys.fleet_events(), wire.FleetEvent),
            )
        ]
        try:
            on_waiting(keys.world_view())
            reply = _describe_until(session, keys, params, stop)
            if reply is None:  # stopped before the simulator answered
                return {"counts": {}, "dropped": counter.counts(), "recorded": False}
            lo, hi = _box_of(reply)
            try:
                recorder = FleetRecorder(lo, hi, sinks, params=recorder_params)
            except (RuntimeError, OSError) as exc:  # e.g. a --serve port in use
                raise UsageError(f"cannot open the Rerun recording: {exc}") from None

            def describe() -> wire.WorldReply:
                return request(
                    session,
                    keys.world_view(),
                    wire.WorldRequest(op="describe"),
                    wire.WorldReply,
                    1.0,
                )

            fleet = TaskQueries(session, keys, timeout_s=params.describe_retry_s)
            observer = Observer(recorder, params, describe, fleet_task=fleet.get)
            observer.apply_world(reply)
            observer.start_tasks(_active_telepresence(fleet), reply.time_s or 0.0)
            worker = threading.Thread(
                target=pipe.work, args=(observer, stop), name="observer-worker", daemon=True
            )
            worker.start()
            where = ", ".join(
                s.path if s.kind == "save" else (recorder.serve_uri or s.url or s.kind)
                for s in sinks
            )
            cpu_at_ready_s = time.process_time()
            on_ready(f"{len(reply.bodies)} bodies, recording to {where}")

            def stats() -> dict[str, Any]:
                out = observer.stats()
                out.update(
                    dropped=counter.counts(),
                    queue_high_water=pipe.high_water,
                    queue_overflow=pipe.overflow,
                    recorder_sends=recorder.sends,
                    recorded=True,
                )
                return out

            while not stop.wait(0.5):
                _write_stats(stats_path, stats())
        finally:
            for s in subs:
                s.undeclare()
        # No more input: let the worker drain what is queued, then close the file.
        if worker.is_alive():
            pipe.queue.put(_STOP)
            worker.join()
        observer.finish()
        recorder.close()
        final = stats()
        final["worker_cpu_s"] = pipe.worker_cpu_s
        # CPU of every thread (Zenoh's, the worker, Rerun's encoder) since ready.
        final["process_cpu_s"] = time.process_time() - cpu_at_ready_s
        _write_stats(stats_path, final)
        return final


def run(args: argparse.Namespace) -> int:
    params = params_from_args(args)
    sinks = _sinks(args)
    net = net_config_from_args(args)
    keys = keys_from_args(args)
    final: dict[str, Any] = {}

    def build(shell: Shell) -> Service:
        def waiting(key: str) -> None:
            shell.say(f"waiting for the simulator to describe the world on {key}")

        def observe_until_stopped() -> int:
            try:
                final.update(
                    observe(
                        net,
                        keys,
                        sinks,
                        params,
                        shell.stop,
                        recorder_params=_recorder_params(args),
                        on_ready=lambda description: shell.say(f"ready, {description}"),
                        on_waiting=waiting,
                        stats_path=args.stats,
                    )
                )
            except TimeoutError as exc:
                sys.stderr.write(f"cobot observe: error: {exc}\n")
                return 1
            return 0

        return Service(ready=None, run=observe_until_stopped, stopped=lambda: _stopped(final))

    return serve(
        "cobot observe",
        build,
        log_level=logging.WARNING,
        log_format="cobot observe: %(levelname)s %(message)s",
    )


def _stopped(final: dict[str, Any]) -> str:
    """The text after ``cobot observe: stopped``: what was logged of what was received."""
    if not final.get("recorded"):
        return " before the simulator answered; nothing recorded"
    c = final["counts"]
    summary = ", ".join(f"{k} {v['logged']}/{v['received']}" for k, v in c.items())
    dropped = sum(final["dropped"].values())
    return (
        f", logged/received {summary}; {dropped} dropped; "
        f"sim time {final['sim_time_first_s']}..{final['sim_time_last_s']} s"
    )
