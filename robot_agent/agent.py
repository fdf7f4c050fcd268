"""``cobot agent --id ID``: one robot's agent process.

It puts one :class:`robot_agent.autopilot.Autopilot` on the wire (keys and
messages of :mod:`cobot.wire`, protocol in docs/ARCHITECTURE.md, "The lockstep
clock"):

- at start it asks the simulator (``sim/world`` describe, retried until it
  answers) for the module box, the control period, the sensors' noise figures
  (for the autopilot's state estimator) and, without ``--vehicle``, its own
  vehicle; then it declares its subscriptions, publishers, the task
  queryable and, last, its liveliness token ``robot/<id>/alive`` (the lockstep
  sim waits for it before tick 0; with ``--await-task`` only once the first
  task is accepted, so that a scripted route starts at tick 0 exactly as an
  in-process run does);
- per ``Sensors(k)``: wait (bounded by ``--neighbour-wait-ms``) for every live
  neighbour's ``RobotState(k-1)``, run the autopilot (estimator -> reference ->
  controller -> safety filter -> allocator), publish ``RobotState(k)`` (its
  estimate) and then ``Motors(k)``. The sim's tick ``k+1`` comes only after
  every ``Motors(k)``, so the states a neighbour waits for are already out; and
  the neighbours' previous tick makes every agent's input independent of message
  timing, so a lockstep run is deterministic and equal, tick for tick, to an
  in-process run of the same autopilots;
- ``Status`` at ``--status-hz`` of wall time and at once when the goal state or
  sequence number changes; no sensors for ``--sensor-timeout-s`` -> mode
  ``no_sensors``, health ``degraded``, the gap in ``sensor_gap_s``; the goals
  are kept and no motors are published until sensors return;
- ``robot/<id>/task`` queries: ``goto``, ``hold``, ``cancel`` (``bid`` and
  ``assign`` are refused until the fleet manager lands);
- a tick not above the last one seen means the simulator restarted: the goals
  are kept (the current one is flown again, from wherever the new world put
  the robot) and goal numbering carries on.

Threads
-------
Zenoh callbacks only validate and hand over: the newest ``Sensors`` goes to a
one-slot inbox, ``RobotState`` and liveliness changes to the
:class:`Neighbours` table. The main thread is the worker that runs the control
loop. The autopilot is not thread-safe: the task handler and the worker share
one lock around it (an update takes well under a millisecond). A timer thread
publishes the periodic status. Malformed input is counted per key
(:class:`cobot.net.DropCounter`), never raised.

Neighbours that vanish (their liveliness token is gone, e.g. a SIGKILLed agent)
are still bodies in the module: their last state is kept and extrapolated at
constant velocity (free flight, motors off) until the simulator says they were
removed.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import FrameType
from typing import Any

import numpy as np
import zenoh
from numpy.typing import NDArray

from cobot import net, wire
from cobot.errors import UsageError, check_number_flag
from cobot.scenario import ModuleBox, ScenarioError, load_vehicle
from cobot.state import RigidBodyState
from cobot.vehicle import Vehicle
from robot_agent.autopilot import Autopilot, AutopilotOutput, AutopilotParams, Goal
from robot_agent.estimator import EstimatorParams

HELP = "one robot's agent process: sensors -> autopilot -> motors; status; task queries"

log = logging.getLogger("cobot.agent")

Array = NDArray[np.float64]

DEFAULT_NEIGHBOUR_WAIT_MS = 50.0
DEFAULT_STATUS_HZ = 10.0
DEFAULT_SENSOR_TIMEOUT_S = 0.5
DEFAULT_DESCRIBE_TIMEOUT_S = 60.0
#: Newest RobotState ticks kept per neighbour (the wait needs k-1; a few spare).
STATE_HISTORY = 8
#: Most goals waiting in the queue: a flood of queued gotos cannot grow memory.
MAX_QUEUED_GOALS = 1024
#: Wall seconds between two progress lines on stderr.
PROGRESS_INTERVAL_S = 10.0
#: The worker looks at the stop flag at least this often (signals only set it).
_POLL_S = 0.1


# ---------------------------------------------------------------------------
# Options
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class AgentOptions:
    """How the agent runs (the command-line flags).

    Parameters
    ----------
    robot_id : the robot this agent flies (its key chunk and body id).
    controller : ``paper`` or ``robust`` (see :class:`AutopilotParams`).
    neighbour_wait_ms : longest wait per tick for the neighbours' previous states, ms.
    status_hz : periodic status rate, Hz of wall time.
    sensor_timeout_s : no sensors for this long -> mode ``no_sensors``, health degraded, s.
    describe_timeout_s : longest wait at start for the simulator's describe reply, s.
    await_task : declare the liveliness token only once a first task is accepted.
    """

    robot_id: str
    controller: str = "paper"
    neighbour_wait_ms: float = DEFAULT_NEIGHBOUR_WAIT_MS
    status_hz: float = DEFAULT_STATUS_HZ
    sensor_timeout_s: float = DEFAULT_SENSOR_TIMEOUT_S
    describe_timeout_s: float = DEFAULT_DESCRIBE_TIMEOUT_S
    await_task: bool = False

    def __post_init__(self) -> None:
        try:
            wire.check_id(self.robot_id, "--id")
        except wire.WireError as exc:
            raise UsageError(str(exc)) from None
        if self.controller not in ("paper", "robust"):
            raise UsageError(f"--controller: expected paper or robust, got {self.controller!r}")

        def check(name: str, flag: str, allow_zero: bool) -> None:
            check_number_flag(getattr(self, name), flag, allow_zero)

        check("neighbour_wait_ms", "--neighbour-wait-ms", True)
        check("status_hz", "--status-hz", False)
        check("sensor_timeout_s", "--sensor-timeout-s", False)
        check("describe_timeout_s", "--describe-timeout-s", False)


# ---------------------------------------------------------------------------
# Pure pieces
# ---------------------------------------------------------------------------


def state_from_sensors(msg: wire.Sensors) -> RigidBodyState:
    """The estimate a :class:`cobot.wire.Sensors` message carries (built exactly as
    :meth:`sim.sensors.StateBatch.state` builds it, so in-process runs match)."""
    return RigidBodyState(
        np.array(msg.position_m, dtype=float),
        np.array(msg.velocity_m_s, dtype=float),
        np.array(msg.quat_wxyz, dtype=float),
        np.array(msg.omega_rad_s, dtype=float),
    )


def goal_from_request(req: wire.TaskRequest, module: ModuleBox, radius_m: float) -> Goal:
    """The :class:`Goal` of a ``goto`` request, checked against the module box.

    Parameters
    ----------
    req : a ``goto`` :class:`cobot.wire.TaskRequest` (position and attitude given).
    module : the module's interior box.
    radius_m : the robot's envelope radius: the goal's centre must be this far
        inside every wall (as scenario files require), m.

    Raises
    ------
    ValueError
        Naming the field: ``position_m`` outside the box, a bad tolerance, ...
    """
    if req.op != "goto" or req.position_m is None or req.quat_wxyz is None:
        raise ValueError(f"op {req.op}: a goal needs op goto with position_m and quat_wxyz")
    if not module.contains(req.position_m, radius_m):
        p = ", ".join(f"{x:g}" for x in req.position_m)
        raise ValueError(
            f"position_m: ({p}) is outside the module box {module.min_m}..{module.max_m} "
            f"with the robot's {radius_m:.3f} m envelope"
        )
    kw: dict[str, Any] = {}
    for name in ("tolerance_m", "tolerance_rad", "hold_s", "not_before_s"):
        v = getattr(req, name)
        if v is not None:
            kw[name] = v
    return Goal(
        position_m=req.position_m,  # type: ignore[arg-type]
        quat_wxyz=req.quat_wxyz,  # type: ignore[arg-type]
        max_speed_m_s=req.max_speed_m_s,
        task_id=req.task_id,
        **kw,
    )


@dataclass(frozen=True)
class Gathered:
    """The neighbours one tick uses (rows sorted by robot id).

    ``positions_m``/``velocities_m_s`` are (K, 3), or None when K = 0; ``late``
    are live neighbours whose state of the previous tick did not come in time.
    """

    ids: tuple[str, ...]
    positions_m: Array | None
    velocities_m_s: Array | None
    late: tuple[str, ...]


class Neighbours:
    """Thread-safe table of the other robots' :class:`RobotState` and liveliness.

    A neighbour is another robot whose state has been heard and whose agent's
    liveliness token has been seen (a state from an id that never had an agent
    is kept but not used). Live ones (token present) are waited for; gone ones
    (token withdrawn) stay as obstacles at their last state, moved on at
    constant velocity, until :meth:`forget`.
    A tick uses only states of earlier ticks, so what arrives early (a fast
    neighbour's state of the same tick) cannot change the result.
    """

    def __init__(self, own_id: str, history: int = STATE_HISTORY) -> None:
        self._own = own_id
        self._history = history
        self._cond = threading.Condition()
        self._alive: set[str] = set()
        self._seen: set[str] = set()  # ever alive
        # robot -> tick -> state, in arrival order (a restarted sim's ticks start again)
        self._states: dict[str, dict[int, wire.RobotState]] = {}

    def set_alive(self, robot_id: str, present: bool) -> None:
        with self._cond:
            if present:
                self._alive.add(robot_id)
                self._seen.add(robot_id)
            else:
                self._alive.discard(robot_id)
            self._cond.notify_all()

    def offer(self, state: wire.RobotState) -> None:
        """A neighbour's state arrived (one's own is ignored)."""
        rid = state.robot_id
        if rid == self._own:
            return
        with self._cond:
            hist = self._states.setdefault(rid, {})
            hist.pop(state.tick, None)  # re-inserted as the latest arrival
            hist[state.tick] = state
            if len(hist) > self._history:
                del hist[next(iter(hist))]  # the oldest arrival
            self._cond.notify_all()

    def forget(self, robot_id: str) -> None:
        """The body is gone from the world (``removed`` event)."""
        with self._cond:
            self._states.pop(robot_id, None)
            self._seen.discard(robot_id)

    def restart(self, tick: int) -> None:
        """The simulator restarted at ``tick``: drop the old run's states (later ticks)."""
        with self._cond:
            for rid in list(self._states):
                hist = {k: s for k, s in self._states[rid].items() if k <= tick}
                if hist:
                    self._states[rid] = hist
                else:
                    del self._states[rid]

    def known(self) -> tuple[str, ...]:
        """Robots whose states are used (heard, and their agent seen)."""
        with self._cond:
            return tuple(sorted(self._states.keys() & self._seen))

    def alive(self) -> frozenset[str]:
        with self._cond:
            return frozenset(self._alive)

    def _behind(self, want: int) -> list[str]:
        """Live neighbours whose ``RobotState(want)`` is still to come: those whose
        latest state is of tick ``want - 1`` (and, at a run's first tick, live ones
        not heard yet). Any further behind are stalled: waiting for them would
        only cost the full wait every tick."""
        out = []
        for r in self._alive:
            hist = self._states.get(r)
            if hist is None:
                if want == 0:
                    out.append(r)
            elif next(reversed(hist)) == want - 1:
                out.append(r)
        return out

    def gather(self, tick: int, time_s: float, deadline_s: float) -> Gathered:
        """The neighbours for ``tick`` (sim time ``time_s``), waiting until ``deadline_s``
        (monotonic) for live ones one tick behind to send ``RobotState(tick - 1)``.

        Each neighbour contributes its state of ``tick - 1``, else its latest one
        of an earlier tick moved on at its velocity (free flight: the simulator
        flies a robot without commands with its motors off).
        """
        want = tick - 1
        with self._cond:
            waiting: list[str] = []
            if want >= 0:
                while True:
                    waiting = self._behind(want)
                    remaining = deadline_s - time.monotonic()
                    if not waiting or remaining <= 0:
                        break
                    self._cond.wait(remaining)
            rows = []
            for r in sorted(self._states.keys() & self._seen):
                hist = self._states[r]
                s = hist.get(want)
                if s is None:
                    earlier = [k for k in hist if k < tick]
                    if not earlier:
                        continue
                    s = hist[max(earlier)]
                p = np.array(s.position_m, dtype=float)
                v = np.array(s.velocity_m_s, dtype=float)
                if s.tick != want and time_s > s.time_s:
                    # Stale (stalled, or no agent any more): free flight, motors off.
                    p += v * (time_s - s.time_s)
                rows.append((r, p, v))
            late = tuple(sorted(waiting))
        if not rows:
            return Gathered((), None, None, late)
        return Gathered(
            tuple(r for r, _, _ in rows),
            np.array([p for _, p, _ in rows]),
            np.array([v for _, _, v in rows]),
            late,
        )


class SensorInbox:
    """One slot for the newest :class:`cobot.wire.Sensors` (older unread ones are
    replaced and counted: only the newest matters)."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._cond = threading.Condition()
        self._msg: wire.Sensors | None = None
        self._last_arrival_s: float | None = None
        self.replaced = 0

    def put(self, msg: wire.Sensors) -> None:
        with self._cond:
            if self._msg is not None:
                self.replaced += 1
            self._msg = msg
            self._last_arrival_s = self._clock()
            self._cond.notify_all()

    def take(self, timeout_s: float) -> wire.Sensors | None:
        """The newest unread message, waiting up to ``timeout_s``; None if none came."""
        with self._cond:
            if self._msg is None:
                self._cond.wait(timeout_s)
            msg, self._msg = self._msg, None
            return msg

    def wake(self) -> None:
        with self._cond:
            self._cond.notify_all()

    @property
    def last_arrival_s(self) -> float | None:
        with self._cond:
            return self._last_arrival_s


# ---------------------------------------------------------------------------
# Learning the world
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class WorldInfo:
    """What the agent learns from the simulator's describe reply."""

    module: ModuleBox
    control_period_s: float
    vehicle: Vehicle | None  # the robot's own, None if the world does not hold it
    sensor_noise: EstimatorParams | None = None  # None: the sim did not say


def describe_world(
    session: zenoh.Session,
    keys: wire.Keys,
    robot_id: str,
    timeout_s: float,
    need_vehicle: bool,
    stop: threading.Event | None = None,
) -> WorldInfo | None:
    """Ask ``sim/world`` to describe ``robot_id`` until the simulator answers.

    Retries (every 0.2 s) while nobody answers, and, when ``need_vehicle``, while
    the world does not hold the robot yet. Returns None if ``stop`` is set first.

    Raises
    ------
    net.NoReplyError
        No usable answer within ``timeout_s`` (the text says what was missing).
    """
    deadline = time.monotonic() + timeout_s
    req = wire.WorldRequest(op="describe", body_id=robot_id)
    last = "no simulator answered"
    while stop is None or not stop.is_set():
        try:
            reply = net.request(session, keys.world(), req, wire.WorldReply, timeout_s=1.0)
        except (net.NoReplyError, net.RemoteError, wire.WireError) as exc:
            last = f"no usable describe reply ({exc})"
        else:
            body = next((b for b in reply.bodies if b.body_id == robot_id), None)
            vehicle = None if body is None else body.vehicle
            if vehicle is not None or not need_vehicle:
                module = (
                    ModuleBox()
                    if reply.module_min_m is None or reply.module_max_m is None
                    else ModuleBox(reply.module_min_m, reply.module_max_m)  # type: ignore[arg-type]
                )
                noise = (
                    None
                    if reply.sensor_noise_std is None
                    else EstimatorParams.from_noise(*reply.sensor_noise_std)
                )
                return WorldInfo(module, reply.control_period_s or 0.01, vehicle, noise)
            last = f"the world holds no robot {robot_id!r} ({reply.reason[:200]})"
        if time.monotonic() >= deadline:
            raise net.NoReplyError(f"describe on {keys.world()} for {timeout_s:g} s: {last}")
        time.sleep(0.2)
    return None


# ---------------------------------------------------------------------------
# The agent
# ---------------------------------------------------------------------------


@dataclass
class _Snapshot:
    """What the last control step decided (read by the status thread)."""

    tick: int | None = None
    time_s: float = 0.0
    out: AutopilotOutput | None = None
    battery_soc: float | None = None
    late: tuple[str, ...] = ()


def _undeclare(entity: Any) -> None:
    try:
        entity.undeclare()
    except Exception as exc:  # already gone with a closed session
        log.debug("undeclare failed: %r", exc)


class Agent:
    """One robot on the wire: declares everything on ``session`` and runs the loop.

    Parameters
    ----------
    session : an open Zenoh session (the caller closes it after :meth:`close`).
    keys : the fleet's key expressions.
    options : see :class:`AgentOptions`.
    vehicle : the robot's vehicle.
    module : the module box (walls for the safety filter, goal checks).
    control_period_s : the simulator's control period, s.
    stop : set it to end :meth:`run` (checked at least every 0.1 s).
    sensor_noise : the sensors' noise figures (from the describe reply): noisy
        sensors are filtered by the autopilot's state estimator; None: as measured.
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: wire.Keys,
        options: AgentOptions,
        vehicle: Vehicle,
        module: ModuleBox,
        control_period_s: float,
        stop: threading.Event | None = None,
        *,
        sensor_noise: EstimatorParams | None = None,
    ) -> None:
        self.session = session
        self.keys = keys
        self.options = options
        self.robot_id = options.robot_id
        self.vehicle = vehicle
        self.module = module
        self.control_period_s = float(control_period_s)
        self.sensor_noise = sensor_noise
        self.stop = stop or threading.Event()
        self.params = AutopilotParams(controller=options.controller)  # type: ignore[arg-type]
        self._lock = threading.Lock()  # the autopilot, the snapshot, the goal numbering
        self.autopilot = self._new_autopilot()
        self._seq_offset = 0  # goal numbers carried over a simulator restart
        self._commanded = False
        self._snap = _Snapshot()
        self._last_reported: tuple[str, int] = ("none", 0)
        self._last_tick: int | None = None
        self._started_s = time.monotonic()
        self.drops = net.DropCounter(log)
        self.inbox = SensorInbox()
        self.neighbours = Neighbours(self.robot_id)
        self.ticks = 0
        self.restarts = 0
        self.late_ticks = 0
        self.update_errors = 0
        self._token: Any = None
        self._token_wanted = not options.await_task
        self._closed = threading.Event()
        self._last_progress = time.monotonic()
        self._ticks_since_progress = 0

        block = zenoh.CongestionControl.BLOCK
        # Lockstep must lose nothing; express: out at once, not batched.
        self._pub_state = session.declare_publisher(
            keys.state(self.robot_id), congestion_control=block, express=True
        )
        self._pub_motors = session.declare_publisher(
            keys.motors(self.robot_id), congestion_control=block, express=True
        )
        self._pub_status = session.declare_publisher(
            keys.status(self.robot_id), congestion_control=block
        )
        g = net.guarded
        own_state = keys.state(self.robot_id)
        on_state = g(self._on_state, wire.RobotState, self.drops)

        self._own_state = b""

        def on_state_of_others(sample: zenoh.Sample) -> None:
            # Our own RobotState comes back on the wildcard: skip it before decoding
            # (decoding it would hold the GIL while we publish our motors). Anything
            # else on our key is decoded, and counted if malformed.
            if str(sample.key_expr) != own_state or sample.payload.to_bytes() != self._own_state:
                on_state(sample)

        self._subs = [
            session.liveliness().declare_subscriber(keys.alive_all(), self._on_token, history=True),
            session.declare_subscriber(keys.state_all(), on_state_of_others),
            session.declare_subscriber(keys.events(), g(self._on_event, wire.Event, self.drops)),
            session.declare_subscriber(
                keys.sensors(self.robot_id), g(self._on_sensors, wire.Sensors, self.drops)
            ),
        ]
        self._queryable = session.declare_queryable(
            keys.task(self.robot_id),
            net.guarded_queryable(
                self._on_task, wire.TaskRequest, self.drops, reply_key=keys.task(self.robot_id)
            ),
        )
        self._status_thread = threading.Thread(
            target=self._status_loop, name=f"status-{self.robot_id}", daemon=True
        )
        if self._token_wanted:
            self._declare_token()

    def _new_autopilot(self) -> Autopilot:
        return Autopilot(
            self.vehicle,
            self.params,
            self.module,
            control_period_s=self.control_period_s,
            sensor_noise=self.sensor_noise,
        )

    def _declare_token(self) -> None:
        # Last: whoever sees the token finds the sensors subscriber and queryable in place.
        self._token = self.session.liveliness().declare_token(self.keys.alive(self.robot_id))

    # ----------------------------------------------------------- lifecycle

    @property
    def token_declared(self) -> bool:
        return self._token is not None

    def run(self) -> int:
        """The control loop, until :attr:`stop` is set. Returns 0."""
        self._status_thread.start()
        while not self.stop.is_set():
            if self._token_wanted and self._token is None:
                self._declare_token()
            msg = self.inbox.take(_POLL_S)
            if msg is not None and not self.stop.is_set():
                self._step(msg)
        return 0

    def wake(self) -> None:
        """Make a waiting :meth:`run` look at :attr:`stop` now."""
        self.inbox.wake()

    def close(self) -> None:
        """Publish a last status (mode ``off``) and undeclare everything."""
        self._closed.set()
        if self._status_thread.is_alive():
            self._status_thread.join(2.0)
        try:
            self._pub_status.put(wire.encode(self.status(mode="off")))
        except Exception as exc:
            log.debug("last status failed: %r", exc)
        for d in [self._token, self._queryable, *self._subs]:
            if d is not None:
                _undeclare(d)
        for p in (self._pub_state, self._pub_motors, self._pub_status):
            _undeclare(p)
        self._token, self._subs = None, []

    def stats(self) -> dict[str, object]:
        """Counters: ticks flown, sensors replaced unread, ticks with late neighbours,
        simulator restarts seen, failed updates, malformed messages dropped."""
        return {
            "ticks": self.ticks,
            "last_tick": self._last_tick,
            "sensors_replaced": self.inbox.replaced,
            "late_neighbour_ticks": self.late_ticks,
            "restarts": self.restarts,
            "update_errors": self.update_errors,
            "dropped": self.drops.total,
            "dropped_by_key": self.drops.counts(),
        }

    # ----------------------------------------------------------- callbacks

    def _on_sensors(self, key: str, msg: wire.Sensors) -> None:
        if msg.robot_id != self.robot_id:
            self.drops.drop(key, f"robot_id {msg.robot_id!r} on the key of {self.robot_id!r}")
            return
        self.inbox.put(msg)

    def _on_state(self, key: str, msg: wire.RobotState) -> None:
        robot_id = self.keys.id_of(key, "state")  # WireError: counted by guarded
        if msg.robot_id != robot_id:
            self.drops.drop(key, f"robot_id {msg.robot_id!r} on the key of {robot_id!r}")
            return
        self.neighbours.offer(msg)

    def _on_event(self, key: str, ev: wire.Event) -> None:
        if ev.kind == "removed":
            for b in ev.bodies:
                self.neighbours.forget(b)

    def _on_token(self, sample: zenoh.Sample) -> None:
        robot_id = net.token_id(sample, self.keys, "alive", self.drops)
        if robot_id is not None and robot_id != self.robot_id:
            self.neighbours.set_alive(robot_id, sample.kind == zenoh.SampleKind.PUT)

    def _on_task(self, key: str, req: wire.TaskRequest) -> wire.TaskReply:
        def reply(
            ok: bool, reason: str = "", detail: dict[str, object] | None = None
        ) -> wire.TaskReply:
            return wire.TaskReply(
                ok=ok,
                reason=reason[: wire.MAX_STR_LEN],
                robot_id=self.robot_id,
                task_id=req.task_id,
                detail=detail or {},
            )

        if req.op in ("bid", "assign"):
            return reply(False, f"{req.op}: not supported yet")
        goal = None
        if req.op == "goto":
            try:
                goal = goal_from_request(req, self.module, self.autopilot.radius_m)
            except ValueError as exc:
                return reply(False, str(exc))
        with self._lock:
            ap = self.autopilot
            if goal is not None and req.queue and len(ap.queued) >= MAX_QUEUED_GOALS:
                return reply(False, f"queue: {len(ap.queued)} goals are queued already")
            detail: dict[str, object] = {}
            if goal is not None:
                detail["goal_seq"] = ap.goto(goal, queue=req.queue) + self._seq_offset
            elif req.op == "hold":
                ap.hold()
            else:  # cancel
                detail["cancelled"] = ap.cancel(req.task_id)
            self._commanded = True
            # When it was taken, in simulation time (the last control step's).
            detail["time_s"] = self._snap.time_s
            if self._snap.tick is not None:
                detail["tick"] = self._snap.tick
        if not self._token_wanted:
            self._token_wanted = True  # --await-task: the worker declares it now
            self.inbox.wake()
        log.info("task %s %s accepted", req.op, req.task_id or "")
        return reply(True, detail=detail)

    # ----------------------------------------------------------- the control step

    def _step(self, msg: wire.Sensors) -> None:
        wait_s = self.options.neighbour_wait_ms / 1000.0
        deadline = time.monotonic() + wait_s
        if self._last_tick is not None and msg.tick <= self._last_tick:
            self._restarted(msg.tick)
        self._last_tick = msg.tick
        state = state_from_sensors(msg)
        nb = self.neighbours.gather(msg.tick, msg.time_s, deadline)
        if nb.late:
            self.late_ticks += 1
        try:
            with self._lock:
                out = self.autopilot.update(msg.time_s, state, nb.positions_m, nb.velocities_m_s)
                self._snap = _Snapshot(msg.tick, msg.time_s, out, msg.battery_soc, nb.late)
                seq = out.goal_seq + self._seq_offset
        except Exception as exc:  # no motors this tick (the sim then flies it with motors off)
            self.update_errors += 1
            self.drops.drop(self.keys.sensors(self.robot_id), f"update failed: {exc!r}", exc)
            return
        # The estimate (filtered when the sensors are noisy), before the motors: the
        # sim's next tick, and so every neighbour's wait for it, comes after those.
        est = out.estimate
        rs = wire.RobotState(
            robot_id=self.robot_id,
            tick=msg.tick,
            time_s=msg.time_s,
            position_m=tuple(est.position_m.tolist()),
            velocity_m_s=tuple(est.velocity_m_s.tolist()),
            radius_m=self.autopilot.radius_m,
        )
        data = wire.encode(rs)
        self._own_state = data
        self._pub_state.put(data)
        motors = wire.Motors(
            robot_id=self.robot_id, tick=msg.tick, commands=tuple(out.commands.tolist())
        )
        self._pub_motors.put(wire.encode(motors))
        self.ticks += 1
        if (out.goal_state, seq) != self._last_reported:
            self._last_reported = (out.goal_state, seq)
            self._publish_status()  # the launcher reacts to "reached"
        self._progress()

    def _restarted(self, tick: int) -> None:
        """A new simulator: fly the current goal again, then the queued ones."""
        with self._lock:
            ap = self.autopilot
            goals = ([ap.goal] if ap.goal is not None else []) + list(ap.queued)
            first = ap.goal_seq + (0 if ap.goal is not None else 1) + self._seq_offset
            self.autopilot = self._new_autopilot()
            for i, g in enumerate(goals):
                self.autopilot.goto(g, queue=i > 0)
            self._seq_offset = first - 1
            self._last_reported = ("none", 0)
        self.neighbours.restart(tick)
        self.restarts += 1
        log.warning(
            "tick %d after tick %s: the simulator restarted; %d goals kept",
            tick,
            self._last_tick,
            len(goals),
        )

    def _progress(self) -> None:
        self._ticks_since_progress += 1
        now = time.monotonic()
        if now - self._last_progress >= PROGRESS_INTERVAL_S:
            rate = self._ticks_since_progress / (now - self._last_progress)
            log.info("tick %s, %.0f ticks/s, %s", self._last_tick, rate, json.dumps(self.stats()))
            self._last_progress, self._ticks_since_progress = now, 0

    # ----------------------------------------------------------- status

    def sensor_gap_s(self) -> float:
        """Wall seconds since the last sensors (since start if none came yet)."""
        last = self.inbox.last_arrival_s
        return time.monotonic() - (self._started_s if last is None else last)

    def status(self, mode: str | None = None) -> wire.Status:
        """The current :class:`cobot.wire.Status` (``mode`` overrides the computed one)."""
        gap = self.sensor_gap_s()
        with self._lock:
            snap = self._snap
            ap = self.autopilot
            offset = self._seq_offset
            busy = ap.goal is not None or bool(ap.queued)
            commanded = self._commanded
        faults: list[str] = []
        if mode is None:
            mode = "goto" if busy else ("hold" if commanded else "idle")
            if gap > self.options.sensor_timeout_s:
                mode = "no_sensors"
                faults.append(f"no sensors for {gap:.1f} s")
        if snap.late:
            faults.append(f"late neighbour states: {', '.join(snap.late)}")
        out = snap.out
        goal = None if out is None else out.goal
        return wire.Status(
            robot_id=self.robot_id,
            time_s=snap.time_s,
            mode=mode,
            tick=snap.tick,
            task_id=None if goal is None else goal.task_id,
            goal_position_m=None if goal is None else goal.position_m,
            goal_quat_wxyz=None if goal is None else goal.quat_wxyz,
            position_error_m=None if out is None else out.position_error_m,
            attitude_error_rad=None if out is None else min(out.attitude_error_rad, math.pi),
            saturation=None if out is None else out.saturation,
            battery_soc=snap.battery_soc,
            health="degraded" if faults else "ok",
            faults=tuple(faults),
            sensor_gap_s=gap,
            goal_state="none" if out is None else out.goal_state,
            goal_seq=0 if out is None else out.goal_seq + offset,
        )

    def _publish_status(self) -> None:
        try:
            self._pub_status.put(wire.encode(self.status()))
        except Exception as exc:  # never take the loop down for telemetry
            log.warning("status not published: %r", exc)

    def _status_loop(self) -> None:
        period = 1.0 / self.options.status_hz
        while not self._closed.wait(period) and not self.stop.is_set():
            self._publish_status()


# ---------------------------------------------------------------------------
# The command
# ---------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--id", required=True, metavar="ID", help="the robot's id")
    parser.add_argument(
        "--vehicle",
        metavar="FILE",
        help="vehicle TOML file (default: the vehicle the simulator reports for this robot)",
    )
    parser.add_argument(
        "--controller",
        choices=("paper", "robust"),
        default="paper",
        help="position/attitude controller (default paper)",
    )
    parser.add_argument(
        "--neighbour-wait-ms",
        type=float,
        default=DEFAULT_NEIGHBOUR_WAIT_MS,
        metavar="MS",
        help="longest wait per tick for the neighbours' previous states "
        f"(default {DEFAULT_NEIGHBOUR_WAIT_MS:g})",
    )
    parser.add_argument(
        "--status-hz",
        type=float,
        default=DEFAULT_STATUS_HZ,
        metavar="HZ",
        help=f"status rate on the wall clock (default {DEFAULT_STATUS_HZ:g})",
    )
    parser.add_argument(
        "--sensor-timeout-s",
        type=float,
        default=DEFAULT_SENSOR_TIMEOUT_S,
        metavar="S",
        help="no sensors for this long: mode no_sensors, health degraded "
        f"(default {DEFAULT_SENSOR_TIMEOUT_S:g})",
    )
    parser.add_argument(
        "--describe-timeout-s",
        type=float,
        default=DEFAULT_DESCRIBE_TIMEOUT_S,
        metavar="S",
        help="longest wait at start for the simulator to describe the world "
        f"(default {DEFAULT_DESCRIBE_TIMEOUT_S:g})",
    )
    parser.add_argument(
        "--await-task",
        action="store_true",
        help="declare the liveliness token (which the lockstep sim waits for before "
        "tick 0) only once a first task is accepted, so a scripted route starts at tick 0",
    )
    net.add_net_arguments(parser)


def options_from_args(args: argparse.Namespace) -> AgentOptions:
    return AgentOptions(
        robot_id=args.id,
        controller=args.controller,
        neighbour_wait_ms=args.neighbour_wait_ms,
        status_hz=args.status_hz,
        sensor_timeout_s=args.sensor_timeout_s,
        describe_timeout_s=args.describe_timeout_s,
        await_task=bool(args.await_task),
    )


def _say(robot_id: str, text: str) -> None:
    sys.stdout.write(f"cobot agent {robot_id}: {text}\n")
    sys.stdout.flush()


def run(args: argparse.Namespace) -> int:
    options = options_from_args(args)
    vehicle: Vehicle | None = None
    if args.vehicle:
        try:
            vehicle = load_vehicle(args.vehicle)
        except ScenarioError as exc:
            raise UsageError(f"--vehicle: {exc}") from None
    netcfg = net.net_config_from_args(args)
    keys = net.keys_from_args(args)
    if not logging.getLogger().handlers:
        logging.basicConfig(
            stream=sys.stderr, level=logging.INFO, format="%(name)s: %(levelname)s: %(message)s"
        )
    rid = options.robot_id
    stop = threading.Event()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        stop.set()  # only a flag: the loops look at it at least every 0.1 s

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    agent: Agent | None = None
    try:
        with net.open_session(netcfg) as session:
            try:
                info = describe_world(
                    session, keys, rid, options.describe_timeout_s, vehicle is None, stop
                )
            except net.NoReplyError as exc:
                log.error("%s", exc)
                return 1
            if info is None:  # stopped while waiting
                return 0
            agent = Agent(
                session,
                keys,
                options,
                vehicle or info.vehicle,  # type: ignore[arg-type]
                info.module,
                info.control_period_s,
                stop,
                sensor_noise=info.sensor_noise,
            )
            try:
                token = "token declared" if agent.token_declared else "token after the first task"
                _say(
                    rid,
                    f"ready, vehicle {agent.vehicle.name!r} ({agent.vehicle.n_rotors} rotors), "
                    f"controller {options.controller}, control period "
                    f"{info.control_period_s:g} s, {token}, key root {keys.root}, "
                    f"{netcfg.describe()}",
                )
                agent.run()
            finally:
                agent.close()
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    if agent is not None:
        _say(rid, f"stopped, {json.dumps(agent.stats(), sort_keys=True)}")
    return 0
