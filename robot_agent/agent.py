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
  controller -> safety filter -> allocator; the crew members the sensors report
  are obstacles the robot alone keeps clear of), publish ``RobotState(k)`` (its
  estimate) and then ``Motors(k)``. The sim's tick ``k+1`` comes only after
  every ``Motors(k)``, so the states a neighbour waits for are already out; and
  the neighbours' previous tick makes every agent's input independent of message
  timing, so a lockstep run is deterministic and equal, tick for tick, to an
  in-process run of the same autopilots;
- ``Status`` at ``--status-hz`` of wall time and at once when the goal state or
  sequence number changes; no sensors for ``--sensor-timeout-s`` -> mode
  ``no_sensors``, health ``degraded``, the gap in ``sensor_gap_s``; the goals
  are kept and no motors are published until sensors return;
- ``robot/<id>/task`` queries: ``goto``, ``hold``, ``cancel``, ``dock``,
  ``undock``, ``arm``; ``bid`` (the fleet task's estimated completion time,
  :mod:`robot_agent.bidding`, or why not) and ``assign`` (the bid again; the
  manager then sends the primitives);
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
import itertools
import json
import logging
import math
import queue
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from types import FrameType
from typing import Any

import numpy as np
import zenoh
from numpy.typing import NDArray

from cobot import net, so3, wire
from cobot.errors import UsageError, check_number_flag
from cobot.scenario import ModuleBox, ScenarioError, load_vehicle
from cobot.state import RigidBodyState, _trusted_state
from cobot.vehicle import Vehicle
from robot_agent.autopilot import (
    Autopilot,
    AutopilotOutput,
    AutopilotParams,
    Goal,
    Obstacles,
    envelope_radius_m,
)
from robot_agent.bidding import (
    BidParams,
    Capability,
    EnergyModel,
    Leg,
    QueueState,
    StackBidding,
    bid,
    bid_reply,
    bid_stack,
)
from robot_agent.docking import (
    Docking,
    DockingParams,
    PortPose,
    choose_own_port,
    default_target_port,
    port_pose,
)
from robot_agent.estimator import EstimatorParams
from robot_agent.stack import (
    StackModel,
    build_stack,
    elect_leader,
    is_anchored,
    join_commands,
    reexpress_pose,
    split_commands,
)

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
#: StackAllocation messages kept (by stack and tick) for members that are behind.
ALLOCATION_HISTORY = 32
#: Goals a leader hands on in its StackAllocation (the wire's limit).
MAX_STACK_GOALS = 64
#: Default separation speed of an undock, m/s.
DEFAULT_SEPARATION_M_S = 0.05
#: Seconds between two tries of the world thread's first full describe.
_DESCRIBE_RETRY_S = 0.5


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
    :meth:`sim.sensors.StateBatch.state` builds it, so in-process runs match).

    The message's fields are already checked (finite, the quaternion of unit norm
    within the wire's tolerance): only the quaternion is normalised, as
    :class:`RigidBodyState` does, without checking everything again."""
    q = np.array(msg.quat_wxyz, dtype=float)
    return _trusted_state(
        np.array(msg.position_m, dtype=float),
        np.array(msg.velocity_m_s, dtype=float),
        q / np.linalg.norm(q),
        np.array(msg.omega_rad_s, dtype=float),
    )


def obstacles_from_sensors(msg: wire.Sensors) -> Obstacles | None:
    """The crew members a :class:`cobot.wire.Sensors` message says are near (None: none),
    for :meth:`Autopilot.update`; built the same way in-process from the world's
    :meth:`sim.world.World.obstacles_batch`."""
    if not msg.obstacles:
        return None
    return Obstacles(
        np.array([o.position_m for o in msg.obstacles], dtype=float),
        np.array([o.velocity_m_s for o in msg.obstacles], dtype=float),
        np.array([o.radius_m for o in msg.obstacles], dtype=float),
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

    def seen(self) -> frozenset[str]:
        """Robots whose token has been seen at some time (and not removed since)."""
        with self._cond:
            return frozenset(self._seen)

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


class StackInbox:
    """Thread-safe store of other leaders' :class:`cobot.wire.StackAllocation`, by stack
    and tick (the newest :data:`ALLOCATION_HISTORY`), for a stack member's wait.

    An allocation may arrive before the member's own ``Sensors`` of that tick, or
    before the member knows it is in that stack: all are kept for a while.
    """

    def __init__(self, own_id: str, history: int = ALLOCATION_HISTORY) -> None:
        self._own = own_id
        self._history = history
        self._cond = threading.Condition()
        self._by_tick: dict[tuple[str, int], wire.StackAllocation] = {}
        self._latest: dict[str, wire.StackAllocation] = {}

    def offer(self, msg: wire.StackAllocation) -> None:
        if msg.leader == self._own:
            return  # our own, back on the wildcard
        with self._cond:
            key = (msg.stack_id, msg.tick)
            self._by_tick.pop(key, None)
            self._by_tick[key] = msg
            if len(self._by_tick) > self._history:
                del self._by_tick[next(iter(self._by_tick))]
            self._latest[msg.stack_id] = msg
            if len(self._latest) > self._history:
                del self._latest[next(iter(self._latest))]
            self._cond.notify_all()

    def wake(self) -> None:
        """Make a waiting :meth:`wait` look again (e.g. a liveliness token changed)."""
        with self._cond:
            self._cond.notify_all()

    def latest(self, stack_id: str) -> wire.StackAllocation | None:
        """The newest allocation heard for ``stack_id`` (the goals a successor takes over)."""
        with self._cond:
            return self._latest.get(stack_id)

    def restart(self) -> None:
        """A new simulator: its ticks start again."""
        with self._cond:
            self._by_tick.clear()

    def wait(
        self, stack_id: str, tick: int, deadline_s: float, give_up: Callable[[], bool]
    ) -> wire.StackAllocation | None:
        """The allocation of ``stack_id`` for ``tick``, waiting until ``deadline_s``
        (monotonic) or until ``give_up()`` (checked on every wake-up); None if none came."""
        with self._cond:
            while True:
                msg = self._by_tick.get((stack_id, tick))
                if msg is not None:
                    return msg
                remaining = deadline_s - time.monotonic()
                if remaining <= 0 or give_up():
                    return None
                self._cond.wait(min(remaining, _POLL_S))


class EventInbox:
    """The simulator's events that concern this robot, for the control loop (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._items: deque[wire.Event] = deque(maxlen=256)

    def put(self, ev: wire.Event) -> None:
        with self._lock:
            self._items.append(ev)

    def take(self) -> list[wire.Event]:
        with self._lock:
            out = list(self._items)
            self._items.clear()
            return out


@dataclass
class WorldCache:
    """The world as the last full ``describe`` said (bodies by id, the coupling links)."""

    bodies: dict[str, wire.BodyInfo] = field(default_factory=dict)
    links: tuple[wire.CouplingLink, ...] = ()
    loaded: bool = False

    def busy_ports(self, body_id: str) -> tuple[str, ...]:
        """Ports of ``body_id`` that are in a coupling link."""
        out = [ln.port_a for ln in self.links if ln.body_a == body_id]
        return tuple(out + [ln.port_b for ln in self.links if ln.body_b == body_id])


@dataclass
class _Job:
    """A dock or undock task in progress (or its outcome, until the next task)."""

    kind: str  # dock | undock
    ident: int
    task_id: str | None
    seq: int  # the goal number it was given (Status.goal_seq)
    state: str = "active"  # active | reached | failed
    fault: str | None = None
    # dock
    docking: Docking | None = None
    ready: bool = False  # the fresh target pose (and, for a robot, its arming) came in
    target_id: str | None = None
    target_port: str | None = None
    target_kind: str = "robot"
    own_port: str | None = None
    params: DockingParams | None = None
    # undock
    other_id: str | None = None
    separation_m_s: float = DEFAULT_SEPARATION_M_S
    sent: bool = False  # the uncouple request is out


@dataclass
class _StackView:
    """The stack this robot is in, as the control loop sees it."""

    comp: tuple[Any, ...]  # composition: stack id, members, kinds, links
    coupling: wire.Coupling  # as first seen with this composition (the welds fix the poses)
    model: StackModel
    live: frozenset[str]
    known: frozenset[str]
    leader: str
    role: str  # leader | member
    anchored: bool
    effectiveness: Array = field(default_factory=lambda: np.zeros((6, 0)))  # model's, 6 x N


def _composition(c: wire.Coupling) -> tuple[Any, ...]:
    links = frozenset((ln.body_a, ln.port_a, ln.body_b, ln.port_b) for ln in c.links)
    return (c.stack_id, c.members, c.member_kinds, links)


def _without(nb: Gathered, ignore: set[str]) -> tuple[Array | None, Array | None]:
    """The gathered neighbours' positions and velocities less the ``ignore`` ones."""
    if nb.positions_m is None or not ignore or not ignore.intersection(nb.ids):
        return nb.positions_m, nb.velocities_m_s
    keep = [i for i, r in enumerate(nb.ids) if r not in ignore]
    if not keep:
        return None, None
    assert nb.velocities_m_s is not None
    return nb.positions_m[keep], nb.velocities_m_s[keep]


def _own_ports_in(c: wire.Coupling | None, robot_id: str) -> tuple[str, ...]:
    """This robot's ports in the coupling's links."""
    if c is None:
        return ()
    out = [ln.port_a for ln in c.links if ln.body_a == robot_id]
    return tuple(out + [ln.port_b for ln in c.links if ln.body_b == robot_id])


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
    stack_role: str = "none"
    stack_id: str | None = None
    mode: str | None = None  # docked | charging | stacked: the stack decides, not the goals
    estimate: RigidBodyState | None = None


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
        # Docking and stacks (under self._lock unless said otherwise).
        self.own_radius_m = envelope_radius_m(vehicle)
        self._armed: set[str] = set()  # ports armed by arm tasks
        self._arm_for: dict[str, str | None] = {}  # armed port -> the robot docking onto it
        self._job: _Job | None = None
        self._job_ids = itertools.count(1)
        self._view: _StackView | None = None
        self._coupling: wire.Coupling | None = None  # of the last sensors
        self._walls = True  # the docking leg's safety-filter settings, for the next tick
        self._ignore: frozenset[str] = frozenset()
        self._prep_results: list[tuple[int, PortPose | None, str | None]] = []
        self._uncouple_results: list[tuple[int, str | None]] = []
        self.world = WorldCache()  # under self._world_lock
        self._world_lock = threading.Lock()
        self._work: queue.Queue[tuple[Any, ...]] = queue.Queue()
        self.events = EventInbox()
        self.allocations = StackInbox(self.robot_id)
        self._pub_alloc: dict[str, Any] = {}
        self.allocation_timeouts = 0
        self.takeovers = 0
        self.stack_changes = 0
        self._bidding: tuple[Capability, EnergyModel] | None = None  # built at the first bid
        # A stack leader's: built at its first bid per stack model (membership, live set)
        self._stack_bidding: tuple[StackModel, StackBidding] | None = None
        self.bid_capability_builds = 0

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
        on_state = net.guarded_keyed(
            self._on_state, wire.RobotState, self.drops, keys, "state", "robot_id"
        )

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
                keys.sensors(self.robot_id),
                net.guarded_keyed(
                    self._on_sensors, wire.Sensors, self.drops, keys, "sensors", "robot_id"
                ),
            ),
            session.declare_subscriber(
                keys.stack_allocation_all(),
                net.guarded_keyed(
                    self._on_allocation,
                    wire.StackAllocation,
                    self.drops,
                    keys,
                    "stack_allocation",
                    "stack_id",
                ),
            ),
        ]
        # The world once before tasks can come (a dock task needs its target), here
        # in the constructing thread; the world thread keeps it fresh from then on.
        self._refresh_world()
        self._queryable = session.declare_queryable(
            keys.task(self.robot_id),
            net.guarded_queryable(
                self._on_task, wire.TaskRequest, self.drops, reply_key=keys.task(self.robot_id)
            ),
        )
        self._status_thread = threading.Thread(
            target=self._status_loop, name=f"status-{self.robot_id}", daemon=True
        )
        # World queries (describe, uncouple, arming another robot's port) block for a
        # reply: never in a Zenoh callback (it would hold the receive path the reply
        # comes in on), never in the control loop.
        self._world_thread = threading.Thread(
            target=self._world_loop, name=f"world-{self.robot_id}", daemon=True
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
        self._world_thread.start()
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
        if self._world_thread.is_alive():
            self._world_thread.join(5.0)
        try:
            self._pub_status.put(wire.encode(self.status(mode="off")))
        except Exception as exc:
            log.debug("last status failed: %r", exc)
        for d in [self._token, self._queryable, *self._subs]:
            if d is not None:
                net.undeclare(d)
        for p in (self._pub_state, self._pub_motors, self._pub_status, *self._pub_alloc.values()):
            net.undeclare(p)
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
            "stack_changes": self.stack_changes,
            "takeovers": self.takeovers,
            "allocation_timeouts": self.allocation_timeouts,
            "bid_capability_builds": self.bid_capability_builds,
            "dropped": self.drops.total,
            "dropped_by_key": self.drops.counts(),
        }

    # ----------------------------------------------------------- callbacks

    def _on_sensors(self, key: str, msg: wire.Sensors) -> None:
        self.inbox.put(msg)  # for this robot: net.guarded_keyed checked the id

    def _on_state(self, key: str, msg: wire.RobotState) -> None:
        self.neighbours.offer(msg)  # on its own robot's key: net.guarded_keyed

    def _on_event(self, key: str, ev: wire.Event) -> None:
        if ev.kind == "removed":
            for b in ev.bodies:
                self.neighbours.forget(b)
        if ev.kind in ("spawned", "removed", "coupled", "uncoupled"):
            self._work.put(("refresh", time.monotonic()))  # the cache follows the world
        if self.robot_id in ev.bodies and ev.kind in ("coupled", "contact"):
            self.events.put(ev)

    def _on_token(self, sample: zenoh.Sample) -> None:
        robot_id = net.token_id(sample, self.keys, "alive", self.drops)
        if robot_id is not None and robot_id != self.robot_id:
            self.neighbours.set_alive(robot_id, sample.kind == zenoh.SampleKind.PUT)
            self.allocations.wake()  # a member waiting for its leader looks again

    def _on_allocation(self, key: str, msg: wire.StackAllocation) -> None:
        self.allocations.offer(msg)  # on its own stack's key: net.guarded_keyed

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
            return self._on_bid(req, reply)
        if req.op in ("dock", "undock", "arm"):
            if req.op != "arm" and req.queue and self._busy():
                # Nothing waits behind a goal for it: the director sends it once done.
                return reply(
                    False, f"{req.op}: cannot be queued; send it once the goal before is done"
                )
            out = self._on_port_task(req, reply)
            if out.ok:
                self._accepted(req)
            return out
        goal = None
        if req.op == "goto":
            try:
                goal = goal_from_request(req, self.module, self._goal_radius_m())
            except ValueError as exc:
                return reply(False, str(exc))
        with self._lock:
            refused = self._refusal(req.op)
            if refused is not None:
                return reply(False, refused)
            ap = self.autopilot
            job = self._job
            if goal is not None and req.queue and job is not None and job.state == "active":
                # The autopilot's queue would start it at the first leg's end.
                return reply(False, f"queue: a {job.kind} task is running; send it once done")
            if goal is not None and req.queue and len(ap.queued) >= MAX_QUEUED_GOALS:
                return reply(False, f"queue: {len(ap.queued)} goals are queued already")
            detail: dict[str, object] = {}
            if goal is not None:
                detail["goal_seq"] = ap.goto(goal, queue=req.queue) + self._seq_offset
            elif req.op == "hold":
                ap.hold()
            else:  # cancel
                detail["cancelled"] = ap.cancel(req.task_id)
            if req.op != "cancel" or detail["cancelled"]:
                self._end_job()  # a new goal (or hold) ends a dock task
            self._commanded = True
            # When it was taken, in simulation time (the last control step's).
            detail["time_s"] = self._snap.time_s
            if self._snap.tick is not None:
                detail["tick"] = self._snap.tick
        self._accepted(req)
        return reply(True, detail=detail)

    def _on_bid(
        self, req: wire.TaskRequest, reply: Callable[..., wire.TaskReply]
    ) -> wire.TaskReply:
        """``bid``: the fleet task's estimated completion time from here
        (:func:`robot_agent.bidding.bid`: the planned route after what this robot still
        has to fly, its battery with a reserve), or why it cannot take it. A stack's
        leader bids for the stack (:func:`robot_agent.bidding.bid_stack`: its mass,
        combined force, each live robot's battery as far as known). ``assign``: the
        same bid again, refused if it no longer holds; nothing moves (the fleet
        manager sends the primitives)."""
        spec = req.task
        assert spec is not None  # the wire requires it for bid and assign
        if self._bidding is None:
            try:  # once: the vehicle's attainable force and battery model
                energy = EnergyModel.from_vehicle(self.vehicle)
                self._bidding = (Capability.of(self.vehicle, energy), energy)
                self.bid_capability_builds += 1
            except ValueError as exc:
                return reply(False, f"{req.op}: {exc}")
        cap, energy = self._bidding
        p = self.params
        params = BidParams(max_speed_m_s=p.max_speed_m_s, trajectory_margin=p.trajectory_margin)
        gap = self.sensor_gap_s()
        with self._lock:
            snap, v, job, ap = self._snap, self._view, self._job, self.autopilot
            why = None
            if snap.estimate is None or gap > self.options.sensor_timeout_s:
                why = "no sensors"
            elif v is not None and v.role == "member":
                why = f"stacked in {v.coupling.stack_id}: leader {v.leader} bids"
            elif (snap.mode in ("docked", "charging") or (v is not None and v.anchored)) and (
                spec.kind not in ("dock", "undock")
            ):
                why = f"{snap.mode or 'docked'}: undock first"
            elif job is not None and job.state == "active":
                why = f"a {job.kind} task is under way"
            if why is not None:
                return reply(False, f"{req.op}: {why}")
            start = snap.estimate.position_m  # type: ignore[union-attr]
            goals = [] if ap.goal is None or ap.goal_state == "reached" else [ap.goal]
            goals += list(ap.queued)
            detail = self._snap_tuple()
        # What it still has to fly comes first (zero when idle or holding).
        legs = [
            Leg(g.position_m, g.max_speed_m_s, 0.0, max(0.0, g.hold_s - params.settle_s))
            for g in goals
        ]
        if v is not None and v.role == "leader":
            try:
                sb = self._stack_capability(v)
            except ValueError as exc:
                return reply(False, f"{req.op}: {exc}")
            socs = self._member_socs(sb)
            socs[self.robot_id] = snap.battery_soc
            b = bid_stack(sb, spec, start, socs, legs, params)
        else:
            queue = QueueState.of(cap, energy, start, legs, params)
            b = bid(cap, energy, spec, start, snap.battery_soc, queue, params)
        out = bid_reply(self.robot_id, req.task_id, b)
        out = replace(out, detail={**out.detail, **detail})
        if not b.ok:
            return replace(out, reason=f"{req.op}: {out.reason}"[: wire.MAX_STR_LEN])
        if req.op == "assign":
            log.info("task %s assigned (%s, eta %.1f s)", req.task_id, spec.kind, b.eta_s)
        return out

    def _stack_capability(self, v: _StackView) -> StackBidding:
        """The stack's capabilities for its leader's bids, built once per stack model
        (a new one comes with every change of members, live robots or known vehicles)."""
        cached = self._stack_bidding
        if cached is not None and cached[0] is v.model:
            return cached[1]
        vehicles = self._vehicles()
        energies = {}
        for r in v.model.live:
            veh = vehicles.get(r)
            energies[r] = EnergyModel() if veh is None else EnergyModel.from_vehicle(veh)
        sb = StackBidding.of(
            v.coupling.stack_id,
            self.robot_id,
            v.model.assembly,
            energies,
            len(v.coupling.members),
        )
        self._stack_bidding = (v.model, sb)
        self.bid_capability_builds += 1
        log.info("bidding as %s: F_max %.2f N", sb.describe(), sb.leader.force_max_n)
        return sb

    def _member_socs(self, sb: StackBidding) -> dict[str, float | None]:
        """The other live robots' states of charge as the last full describe said: it
        comes after every coupled/uncoupled event, so it is at most as old as the
        stack's composition; off a dock batteries only drain, so it is an upper bound
        (a decline on it holds, an acceptance may be optimistic by what the members
        used since)."""
        with self._world_lock:
            bodies = self.world.bodies
            return {
                r: (bodies[r].battery_soc if r in bodies else None)
                for r in sb.robots
                if r != self.robot_id
            }

    def _accepted(self, req: wire.TaskRequest) -> None:
        if not self._token_wanted:
            self._token_wanted = True  # --await-task: the worker declares it now
            self.inbox.wake()
        log.info("task %s %s accepted", req.op, req.task_id or "")

    def _busy(self) -> bool:
        """A goal or a dock/undock task is under way (or waiting in the queue)."""
        with self._lock:
            ap, job = self.autopilot, self._job
            return (
                ap.goal is not None
                or bool(ap.queued)
                or (job is not None and job.state == "active")
            )

    def _goal_radius_m(self) -> float:
        """How far a goal's body origin must stay inside the walls: the robot's own
        envelope, a stack's whole extent about the leader's origin."""
        v = self._view
        return self.autopilot.radius_m if v is None else v.model.origin_radius_m

    def _refusal(self, op: str) -> str | None:
        """Why a goal (goto, hold, dock) is refused while stacked; None if it is not."""
        v = self._view
        if v is None or op not in ("goto", "hold", "dock"):
            return None
        if v.anchored:
            return "docked: undock first"
        if v.role == "member":
            return f"stacked: send goals to leader {v.leader}"
        return None

    def _end_job(self) -> None:
        job = self._job
        if job is not None and job.kind == "dock" and job.target_kind == "robot":
            if job.state != "reached" and job.ready and job.target_id and job.target_port:
                # it armed its port for us: tell it we are not coming
                self._work.put(("arm_remote", job.target_id, job.target_port, False))
        self._job = None

    def _snap_tuple(self) -> dict[str, object]:
        detail: dict[str, object] = {"time_s": self._snap.time_s}
        if self._snap.tick is not None:
            detail["tick"] = self._snap.tick
        return detail

    def _on_port_task(
        self, req: wire.TaskRequest, reply: Callable[..., wire.TaskReply]
    ) -> wire.TaskReply:
        """``arm``, ``undock`` and ``dock`` (validated here, at once; whatever needs
        the simulator's answer is done by the world thread)."""
        if req.op == "arm":
            port = str(req.port)
            try:
                self.vehicle.port(port)
            except KeyError as exc:
                return reply(False, f"port: {exc.args[0]}")
            with self._lock:
                if req.armed:
                    self._armed.add(port)
                    self._arm_for[port] = req.target_id
                else:
                    self._armed.discard(port)
                    self._arm_for.pop(port, None)
                detail = {"armed_ports": sorted(self._armed), **self._snap_tuple()}
            return reply(True, detail=detail)
        if req.op == "undock":
            with self._lock:
                c = self._coupling
                if c is None:
                    return reply(False, "undock: not coupled")
                other = req.target_id
                if other is not None and not any(
                    {ln.body_a, ln.body_b} == {self.robot_id, other} for ln in c.links
                ):
                    return reply(False, f"undock: not coupled to {other!r}")
                self._end_job()
                self._seq_offset += 1  # the undock counts as a goal
                sep = DEFAULT_SEPARATION_M_S if req.separation_m_s is None else req.separation_m_s
                self._job = _Job(
                    "undock",
                    next(self._job_ids),
                    req.task_id,
                    self.autopilot.goal_seq + self._seq_offset,
                    other_id=other,
                    separation_m_s=float(sep),
                )
                # Disarm first (the next Motors), so that nothing couples again at once.
                self._armed.clear()
                self._arm_for.clear()
                self._commanded = True
                detail = {"goal_seq": self._job.seq, **self._snap_tuple()}
            return reply(True, detail=detail)
        return self._on_dock(req, reply)

    def _on_dock(
        self, req: wire.TaskRequest, reply: Callable[..., wire.TaskReply]
    ) -> wire.TaskReply:
        tid = str(req.target_id)
        with self._world_lock:
            loaded = self.world.loaded
            body = self.world.bodies.get(tid)
            own_body = self.world.bodies.get(self.robot_id)
            busy_t = self.world.busy_ports(tid)
        if tid == self.robot_id:
            return reply(False, "target_id: a robot cannot dock to itself")
        if not loaded:
            return reply(False, "dock: the world is not described yet, try again")
        if body is None:
            return reply(False, f"target_id: unknown body {tid!r}")
        tv = body.vehicle
        if tv is None or not tv.ports:
            return reply(False, f"target_id: the ports of {tid!r} are not described")
        try:
            params = DockingParams(
                **{
                    k: v
                    for k, v in (
                        ("standoff_m", req.standoff_m),
                        ("approach_speed_m_s", req.approach_speed_m_s),
                        ("retries", req.retries),
                    )
                    if v is not None
                }
            )
        except ValueError as exc:
            return reply(False, str(exc))
        with self._lock:
            refused = self._refusal("dock")
            if refused is not None:
                return reply(False, refused)
            c = self._coupling
            if c is not None and tid in c.members:
                return reply(False, f"target_id: already coupled to {tid!r}")
            est = self._snap.estimate
            if est is not None:
                own_p, own_q = est.position_m, est.quat_wxyz
            elif own_body is not None:
                own_p, own_q = np.array(own_body.position_m), np.array(own_body.quat_wxyz)
            else:
                return reply(False, "dock: the robot's own pose is not known yet, try again")
            try:
                tport = req.target_port or default_target_port(
                    body.kind, tv, body.position_m, body.quat_wxyz, own_p, busy_t
                )
                if tport in busy_t:
                    raise ValueError(f"target_port: {tid}/{tport} is coupled already")
                try:
                    target = port_pose(body.position_m, body.quat_wxyz, tv.port(tport))
                except KeyError as exc:
                    raise ValueError(f"target_port: {exc.args[0]}") from None
                busy_own = _own_ports_in(c, self.robot_id)
                oport = req.port or choose_own_port(
                    self.vehicle, target, own_q, body.kind, busy_own
                )
                if oport in busy_own:
                    raise ValueError(f"port: {oport!r} is coupled already")
                try:
                    own_port = self.vehicle.port(oport)
                except KeyError as exc:
                    raise ValueError(f"port: {exc.args[0]}") from None
            except ValueError as exc:
                return reply(False, str(exc))
            docking = Docking(
                tid, tport, target, own_port, own_q, self._snap.time_s, params, req.task_id
            )
            self._end_job()
            seq = self.autopilot.goto(docking.first_goal) + self._seq_offset
            job = _Job(
                "dock",
                next(self._job_ids),
                req.task_id,
                seq,
                docking=docking,
                target_id=tid,
                target_port=tport,
                target_kind=body.kind,
                own_port=oport,
                params=params,
            )
            self._job = job
            self._commanded = True
            detail = {"goal_seq": seq, "port": oport, "target_port": tport, **self._snap_tuple()}
        self._work.put(("prep", job.ident, tid, tport, body.kind))
        return reply(True, detail=detail)

    # ----------------------------------------------------------- the control step

    def _step(self, msg: wire.Sensors) -> None:
        wait_s = self.options.neighbour_wait_ms / 1000.0
        deadline = time.monotonic() + wait_s
        if self._last_tick is not None and msg.tick <= self._last_tick:
            self._restarted(msg.tick)
        self._last_tick = msg.tick
        state = state_from_sensors(msg)
        events = self.events.take()
        try:
            with self._lock:
                self._take_world_results()
                view = self._follow_stack(msg)
            if view is not None and view.anchored:
                self._step_anchored(msg, state, view)
                return
            if view is not None and view.role == "member":
                alloc = self._wait_allocation(msg.tick, view, deadline)
                if alloc is None:
                    with self._lock:  # the leader may be gone: elect again (take over)
                        view = self._follow_stack(msg)
                if view is not None and view.role == "member":
                    self._step_member(msg, state, view, alloc)
                    return
        except Exception as exc:  # no motors this tick (the sim then flies it with motors off)
            self.update_errors += 1
            self.drops.drop(self.keys.sensors(self.robot_id), f"stack step failed: {exc!r}", exc)
            return
        self._step_flying(msg, state, view, events, deadline)

    def _step_flying(
        self,
        msg: wire.Sensors,
        state: RigidBodyState,
        view: _StackView | None,
        events: list[wire.Event],
        deadline: float,
    ) -> None:
        """A solo robot, or a stack's leader: the autopilot flies (the stack)."""
        nb = self.neighbours.gather(msg.tick, msg.time_s, deadline)
        if nb.late:
            self.late_ticks += 1
        shares: dict[str, tuple[float, ...]] | None = None
        try:
            with self._lock:
                ignore = set(self._ignore) | {r for r in self._arm_for.values() if r}
                if view is not None:
                    ignore |= set(view.coupling.members)  # one body with us
                q, qv = _without(nb, ignore)
                # Crew stay in the filter even on a docking leg that drops walls and target.
                out = self.autopilot.update(
                    msg.time_s,
                    state,
                    q,
                    qv,
                    walls=self._walls,
                    obstacles=obstacles_from_sensors(msg),
                )
                self._dock_step(msg, out, events)
                seq = out.goal_seq + self._seq_offset
                if view is not None:
                    shares = split_commands(view.model, out.commands)
                    alloc = self._allocation(msg.tick, view, shares, seq)
                self._snap = _Snapshot(
                    msg.tick,
                    msg.time_s,
                    out,
                    msg.battery_soc,
                    nb.late,
                    "none" if view is None else "leader",
                    None if view is None else view.coupling.stack_id,
                    estimate=out.estimate,
                )
                reported = self._reported(out.goal_state, seq)
                armed = self._armed_now()
        except Exception as exc:  # no motors this tick (the sim then flies it with motors off)
            self.update_errors += 1
            self.drops.drop(self.keys.sensors(self.robot_id), f"update failed: {exc!r}", exc)
            return
        if view is not None:
            # Before our own motors: the members wait for it to send theirs.
            self._publish_allocation(view.coupling.stack_id, alloc)
            commands = shares.get(self.robot_id, ()) if shares is not None else ()
            if len(commands) != self.vehicle.n_rotors:
                commands = (0.0,) * self.vehicle.n_rotors
        else:
            commands = tuple(out.commands.tolist())
        self._publish(msg, out.estimate, commands, armed, view)
        if reported != self._last_reported:
            self._last_reported = reported
            self._publish_status()  # the launcher reacts to "reached"
        self._after_publish()
        self._progress()

    def _step_member(
        self,
        msg: wire.Sensors,
        state: RigidBodyState,
        view: _StackView,
        alloc: wire.StackAllocation | None,
    ) -> None:
        """A stack member: its share of the leader's allocation on its own motors; the
        estimator follows the whole stack's wrench (so it could take over at once)."""
        n = self.vehicle.n_rotors
        with self._lock:
            ap = self.autopilot
            est = ap.observe(msg.time_s, state)
            commands: tuple[float, ...] = (0.0,) * n
            if alloc is None:
                self.allocation_timeouts += 1
                ap.applied(None)
            else:
                shares = {m.robot_id: m.commands for m in alloc.members}
                try:
                    u = join_commands(view.model, shares)
                    ap.applied(view.effectiveness @ np.clip(u, -1.0, 1.0))
                except ValueError:  # a share of the wrong size: not this stack's model
                    ap.applied(None)
                own = alloc.commands_for(self.robot_id)
                if own is not None and len(own) == n:
                    commands = own
            self._snap = _Snapshot(
                msg.tick,
                msg.time_s,
                None,
                msg.battery_soc,
                (),
                "member",
                view.coupling.stack_id,
                "stacked",
                est,
            )
            reported = self._reported("none", ap.goal_seq + self._seq_offset)
            armed = self._armed_now()
        self._publish(msg, est, commands, armed, view)
        if reported != self._last_reported:
            self._last_reported = reported
            self._publish_status()
        self._after_publish()
        self._progress()

    def _step_anchored(self, msg: wire.Sensors, state: RigidBodyState, view: _StackView) -> None:
        """Docked (a dock is in the stack): motors off; only undock is accepted."""
        n = self.vehicle.n_rotors
        with self._lock:
            ap = self.autopilot
            est = ap.observe(msg.time_s, state)
            ap.applied(np.zeros(6))  # the stack is held fixed
            charging = msg.charge_power_w is not None and msg.charge_power_w > 0
            self._snap = _Snapshot(
                msg.tick,
                msg.time_s,
                None,
                msg.battery_soc,
                (),
                view.role,
                view.coupling.stack_id,
                "charging" if charging else "docked",
                est,
            )
            reported = self._reported("none", ap.goal_seq + self._seq_offset)
            armed = self._armed_now()
        self._publish(msg, est, (0.0,) * n, armed, view)
        if reported != self._last_reported:
            self._last_reported = reported
            self._publish_status()
        self._after_publish()
        self._progress()

    def _publish(
        self,
        msg: wire.Sensors,
        est: RigidBodyState,
        commands: tuple[float, ...],
        armed: tuple[str, ...],
        view: _StackView | None,
    ) -> None:
        # The estimate (filtered when the sensors are noisy), before the motors: the
        # sim's next tick, and so every neighbour's wait for it, comes after those.
        rs = wire.RobotState(
            robot_id=self.robot_id,
            tick=msg.tick,
            time_s=msg.time_s,
            position_m=tuple(est.position_m.tolist()),
            velocity_m_s=tuple(est.velocity_m_s.tolist()),
            radius_m=self.own_radius_m,
            stack_id=None if view is None else view.coupling.stack_id,
        )
        data = wire.encode(rs)
        self._own_state = data
        self._pub_state.put(data)
        motors = wire.Motors(
            robot_id=self.robot_id, tick=msg.tick, commands=commands, armed_ports=armed
        )
        self._pub_motors.put(wire.encode(motors))
        self.ticks += 1

    def _allocation(
        self,
        tick: int,
        view: _StackView,
        shares: dict[str, tuple[float, ...]],
        seq: int,
    ) -> wire.StackAllocation:
        """The leader's StackAllocation: every live robot's share, the goals (ours first)."""
        ap = self.autopilot
        goals = ([ap.goal] if ap.goal is not None else []) + list(ap.queued)
        return wire.StackAllocation(
            stack_id=view.coupling.stack_id,
            tick=tick,
            leader=self.robot_id,
            members=tuple(
                wire.MemberCommands(robot_id=r, commands=u) for r, u in shares.items() if u
            ),
            dropped=view.model.dropped,
            goals=tuple(
                wire.StackGoal(
                    frame_id=self.robot_id,
                    position_m=g.position_m,
                    quat_wxyz=g.quat_wxyz,
                    tolerance_m=g.tolerance_m,
                    tolerance_rad=g.tolerance_rad,
                    hold_s=g.hold_s,
                    max_speed_m_s=g.max_speed_m_s,
                    task_id=g.task_id,
                )
                for g in goals[:MAX_STACK_GOALS]
            ),
            goal_seq=seq,
        )

    def _publish_allocation(self, stack_id: str, alloc: wire.StackAllocation) -> None:
        pub = self._pub_alloc.get(stack_id)
        if pub is None:
            pub = self.session.declare_publisher(
                self.keys.stack_allocation(stack_id),
                congestion_control=zenoh.CongestionControl.BLOCK,
                express=True,
            )
            self._pub_alloc[stack_id] = pub
        pub.put(wire.encode(alloc))

    def _wait_allocation(
        self, tick: int, view: _StackView, deadline: float
    ) -> wire.StackAllocation | None:
        """A member waits (bounded) for the leader's allocation of this tick; it stops
        waiting at once when the leader's token goes (a robot it has seen before)."""
        leader = view.leader
        seen_before = leader in self.neighbours.seen()

        def gone() -> bool:
            return seen_before and leader not in self.neighbours.alive()

        return self.allocations.wait(view.coupling.stack_id, tick, deadline, gone)

    def _armed_now(self) -> tuple[str, ...]:
        """Ports armed this tick: by arm tasks, by the docking leg, and those coupled
        (none while an undock is under way)."""
        job = self._job
        if job is not None and job.kind == "undock" and job.state == "active":
            return ()
        ports = set(self._armed) | set(_own_ports_in(self._coupling, self.robot_id))
        if job is not None and job.kind == "dock" and job.docking is not None:
            if job.docking.phase in ("final", "confirm", "docked") and job.own_port:
                ports.add(job.own_port)
        return tuple(sorted(ports))[:8]

    def _reported(self, goal_state: str, seq: int) -> tuple[str, int]:
        job = self._job
        if job is not None:
            return job.state, job.seq
        return goal_state, seq

    def _after_publish(self) -> None:
        """After this tick's motors are out: an undock's uncouple request may go (its
        disarmed ports are on the wire now)."""
        with self._lock:
            job = self._job
            if job is not None and job.kind == "undock" and not job.sent:
                job.sent = True
                self._work.put(("uncouple", job.ident, job.other_id, job.separation_m_s))

    # ----------------------------------------------------------- docking and stacks

    def _dock_step(self, msg: wire.Sensors, out: AutopilotOutput, events: list[wire.Event]) -> None:
        """One tick of a dock task's phase machine (under the lock, after the update)."""
        job = self._job
        if job is None or job.kind != "dock" or job.docking is None or not job.ready:
            if job is None or job.kind != "dock":
                self._walls, self._ignore = True, frozenset()
            return
        d = job.docking
        if d.phase == "docked":
            self._walls, self._ignore = True, frozenset()
            return
        tid = job.target_id
        c = msg.coupling
        coupled = (c is not None and tid in c.members) or any(
            ev.kind == "coupled" and tid in ev.bodies for ev in events
        )
        contact = next(
            (
                str(ev.detail.get("reason", "contact"))
                for ev in events
                if ev.kind == "contact" and tid in ev.bodies
            ),
            None,
        )
        was = d.phase
        st = d.step(
            msg.time_s,
            out.estimate.position_m,
            out.estimate.quat_wxyz,
            out.goal_state,
            coupled=coupled,
            contact=contact,
        )
        if st.new_goal:
            self.autopilot.retarget(st.goal)
        near = st.ignore_target and not (st.phase == "failed" and out.goal_state == "reached")
        # Near the target (last leg, back-off): it is no obstacle, nor are the walls.
        self._walls = st.walls or not near
        self._ignore = frozenset({tid}) if near and tid else frozenset()
        job.state, job.fault = st.state, st.fault
        if st.phase != was and st.phase in ("align", "retry"):
            # At the standoff: where the target port is now (it may have drifted or
            # turned since the task began), before the last leg.
            self._work.put(("prep", job.ident, tid, job.target_port, job.target_kind, False))
        if st.phase != was:
            log.info(
                "dock %s/%s: %s -> %s (attempt %d)", tid, job.target_port, was, st.phase, st.attempt
            )
            if st.phase == "failed":
                log.warning("%s", st.fault)
                if job.target_kind == "robot" and tid and job.target_port:
                    self._work.put(("arm_remote", tid, job.target_port, False))

    def _take_world_results(self) -> None:
        """What the world thread learnt for the jobs (under the lock)."""
        for ident, target, fault in self._prep_results:
            job = self._job
            if job is None or job.ident != ident or job.docking is None:
                continue
            if job.ready:  # a fresher pose before a last leg
                if target is not None and job.docking.update_target(target):
                    log.info("dock %s/%s: target pose refreshed", job.target_id, job.target_port)
                continue
            if target is None:
                job.state, job.fault = "failed", fault
                self.autopilot.hold()
                log.warning("%s", fault)
                continue
            d = job.docking
            job.docking = Docking(
                d.target_id,
                d.target_port,
                target,
                d.own_port,
                so3.rot_to_quat(d.rotation),
                self._snap.time_s,
                job.params,
                job.task_id,
            )
            job.ready = True
            self.autopilot.retarget(job.docking.first_goal)
        self._prep_results.clear()
        for ident, fault in self._uncouple_results:
            job = self._job
            if job is not None and job.ident == ident and fault is not None:
                job.state, job.fault = "failed", fault
                log.warning("%s", fault)
        self._uncouple_results.clear()

    def _vehicles(self) -> dict[str, Vehicle | None]:
        """Member vehicles as described: robots; payloads only if their mass is declared."""
        with self._world_lock:
            bodies = list(self.world.bodies.values())
        out: dict[str, Vehicle | None] = {}
        for b in bodies:
            if b.kind == "robot" or (b.kind == "payload" and b.mass_declared):
                out[b.body_id] = b.vehicle
        out[self.robot_id] = self.vehicle
        return out

    def _follow_stack(self, msg: wire.Sensors) -> _StackView | None:
        """:meth:`_update_stack`, and the snapshot's stack role and id with it (under the
        same lock): the status thread reads the job and the snapshot together, so an
        undock reported reached never comes with the stack it left."""
        view = self._update_stack(msg)
        role = "none" if view is None else view.role
        sid = None if view is None else view.coupling.stack_id
        snap = self._snap
        if (snap.stack_role, snap.stack_id) != (role, sid):
            mode = None if view is None or not view.anchored else snap.mode
            if view is not None and view.role == "member":
                mode = "stacked"
            self._snap = replace(snap, stack_role=role, stack_id=sid, mode=mode)
        return view

    def _update_stack(self, msg: wire.Sensors) -> _StackView | None:
        """Follow the composition in ``msg.coupling`` (under the lock): a new or changed
        stack is flown as one body from where it is (hold); a lost member's rotors are
        dropped (goals kept); a lost leader is replaced by the next robot id, which
        carries on with the goals of the last allocation. Returns the current view."""
        c = msg.coupling
        self._coupling = c
        job = self._job
        ap = self.autopilot
        if c is None:
            if self._view is not None:
                # Uncoupled: back to our own body, brake to rest from where we are.
                self.stack_changes += 1
                ap.set_vehicle(self.vehicle)
                if ap.goal is not None or not ap.queued:
                    ap.hold()  # (a goal accepted since the last tick is kept, as below)
                self._armed.clear()
                self._arm_for.clear()
                self._walls, self._ignore = True, frozenset()
                self._view = None
                log.info("uncoupled: flying solo")
                if job is not None and job.kind == "undock" and job.state == "active":
                    job.state = "reached"
                elif job is not None and job.kind == "dock":
                    self._job = None  # done with: its port is not kept armed
            return None
        if job is not None and job.kind == "dock" and job.state == "active":
            if job.target_id in c.members:
                job.state, job.fault = "reached", None
        alive = self.neighbours.alive() | {self.robot_id}
        seen = self.neighbours.seen()
        # A robot never seen (its token not heard yet) is given the benefit of the doubt.
        live = frozenset(r for r in c.robots() if r in alive or r not in seen)
        vehicles = self._vehicles()
        known = frozenset(m for m in c.members if vehicles.get(m) is not None)
        comp = _composition(c)
        v = self._view
        leader = elect_leader(c, live) or self.robot_id
        role = "leader" if leader == self.robot_id else "member"
        if v is None or v.comp != comp:
            model = build_stack(c, self.robot_id, vehicles, live)
            self.stack_changes += 1
            ap.set_vehicle(model.assembly, model.radius_m)
            if ap.goal is not None or not ap.queued:
                ap.hold()  # a new body: brake to rest from where it is
            # else: goals accepted since the last tick (e.g. the fleet's carry goto right
            # after the coupled event) were given for this body: kept, planned from here
            if job is not None and job.kind == "dock" and job.state != "active":
                self._walls, self._ignore = True, frozenset()
            log.info("stack %s: %s, %s (leader %s)", c.stack_id, ", ".join(c.members), role, leader)
            self._view = _StackView(
                comp, c, model, live, known, leader, role, is_anchored(c), ap.effectiveness
            )
        elif v.live != live or v.known != known:
            model = build_stack(v.coupling, self.robot_id, vehicles, live)
            ap.set_vehicle(model.assembly, model.radius_m)  # goals kept, re-planned
            if v.role == "member" and role == "leader":
                self._take_over(v.coupling, v.leader)
            elif model.dropped != v.model.dropped:
                log.warning("stack %s: dropped %s", c.stack_id, ", ".join(model.dropped))
            self._view = _StackView(
                comp, v.coupling, model, live, known, leader, role, v.anchored, ap.effectiveness
            )
        return self._view

    def _take_over(self, coupling: wire.Coupling, old: str) -> None:
        """Lead the stack: carry on with the last allocation's goals in our own frame."""
        self.takeovers += 1
        ap = self.autopilot
        last = self.allocations.latest(coupling.stack_id)
        ap.hold()
        if self._job is not None and self._job.state != "active":
            self._job = None  # its report gives way to the goals we now fly
        goals: list[Goal] = []
        for g in () if last is None else last.goals:
            try:
                p, q = reexpress_pose(
                    coupling, g.frame_id, self.robot_id, g.position_m, g.quat_wxyz
                )
                goals.append(
                    Goal(
                        tuple(p.tolist()),  # type: ignore[arg-type]
                        tuple(q.tolist()),  # type: ignore[arg-type]
                        max_speed_m_s=g.max_speed_m_s,
                        tolerance_m=g.tolerance_m,
                        tolerance_rad=g.tolerance_rad,
                        hold_s=g.hold_s,
                        task_id=g.task_id,
                    )
                )
            except ValueError as exc:  # a frame that is not a member: skip that goal
                log.warning("stack goal of %s not taken over: %s", g.frame_id, exc)
        for i, goal in enumerate(goals):
            ap.goto(goal, queue=i > 0)
        if last is not None:
            # Goal numbers carry on from the old leader's.
            self._seq_offset = last.goal_seq - ap.goal_seq - (1 if goals else 0)
        log.warning(
            "leader %s gone: taking over stack %s with %d goals", old, coupling.stack_id, len(goals)
        )

    # ----------------------------------------------------------- the world thread

    def _world_loop(self) -> None:
        """Blocking world queries, one at a time: the full describe (at start and after
        spawned/removed/coupled/uncoupled events), a dock task's fresh target pose and
        the target robot's arming, an undock's uncouple, a remote disarm."""
        last_try = -math.inf
        done_at = -math.inf  # when the last full describe started
        while not self._closed.is_set() and not self.stop.is_set():
            try:
                item = self._work.get(timeout=_POLL_S)
            except queue.Empty:
                with self._world_lock:
                    loaded = self.world.loaded
                if loaded or time.monotonic() - last_try < _DESCRIBE_RETRY_S:
                    continue
                item = ("refresh",)
            try:
                if item[0] == "refresh":
                    queued = item[1] if len(item) > 1 else math.inf
                    if queued < done_at:
                        continue  # a later describe has it already
                    last_try = done_at = time.monotonic()
                    self._refresh_world()
                elif item[0] == "prep":
                    self._prepare_dock(*item[1:])
                elif item[0] == "uncouple":
                    self._uncouple(*item[1:])
                elif item[0] == "arm_remote":
                    self._arm_remote(*item[1:])
            except Exception as exc:  # never take the thread down
                log.warning("world request %s failed: %r", item[0], exc)

    def _refresh_world(self) -> None:
        req = wire.WorldRequest(op="describe", requester=self.robot_id)
        try:
            reply = net.request(self.session, self.keys.world(), req, wire.WorldReply, 2.0)
        except (net.NoReplyError, net.RemoteError, wire.WireError) as exc:
            log.debug("describe failed: %r", exc)
            return
        if not reply.ok:
            return
        with self._world_lock:
            self.world = WorldCache({b.body_id: b for b in reply.bodies}, reply.links, True)

    def _prepare_dock(
        self, ident: int, target_id: str, target_port: str, kind: str, arm: bool = True
    ) -> None:
        """The target port's pose now (describe), and a robot target arms its port
        (``arm``: the first time; later only the pose, before each last leg)."""
        target: PortPose | None = None
        fault: str | None = None
        try:
            req = wire.WorldRequest(op="describe", body_id=target_id, requester=self.robot_id)
            reply = net.request(self.session, self.keys.world(), req, wire.WorldReply, 2.0)
            body = next((b for b in reply.bodies if b.body_id == target_id), None)
            if not reply.ok or body is None or body.vehicle is None:
                raise ValueError(reply.reason or f"{target_id!r} is not described")
            target = port_pose(body.position_m, body.quat_wxyz, body.vehicle.port(target_port))
            if kind == "robot":
                arm = wire.TaskRequest(
                    op="arm", port=target_port, armed=True, target_id=self.robot_id
                )
                r = net.request(self.session, self.keys.task(target_id), arm, wire.TaskReply, 2.0)
                if not r.ok:
                    raise ValueError(f"{target_id} refused to arm {target_port}: {r.reason}")
        except (net.NoReplyError, net.RemoteError, wire.WireError, KeyError, ValueError) as exc:
            target = None
            fault = f"dock {target_id}/{target_port}: {exc}"
        with self._lock:
            self._prep_results.append((ident, target, fault))

    def _uncouple(self, ident: int, other_id: str | None, separation_m_s: float) -> None:
        req = wire.WorldRequest(
            op="uncouple",
            body_id=self.robot_id,
            other_id=other_id,
            separation_m_s=separation_m_s,
            requester=self.robot_id,
        )
        fault: str | None = None
        try:
            reply = net.request(self.session, self.keys.world(), req, wire.WorldReply, 2.0)
            if not reply.ok:
                fault = f"undock: {reply.reason}"
        except (net.NoReplyError, net.RemoteError, wire.WireError) as exc:
            fault = f"undock: {exc}"
        with self._lock:
            self._uncouple_results.append((ident, fault))

    def _arm_remote(self, target_id: str, port: str, armed: bool) -> None:
        req = wire.TaskRequest(op="arm", port=port, armed=armed, target_id=self.robot_id)
        try:
            net.request(self.session, self.keys.task(target_id), req, wire.TaskReply, 2.0)
        except (net.NoReplyError, net.RemoteError, wire.WireError) as exc:
            log.info("arm %s of %s (%s) not sent: %r", port, target_id, armed, exc)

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
            # The new world's couplings come with its sensors; a dock task starts over
            # only if asked again.
            self._view, self._coupling, self._job = None, None, None
            self._armed.clear()
            self._arm_for.clear()
            self._walls, self._ignore = True, frozenset()
        self.allocations.restart()
        self._work.put(("refresh", time.monotonic()))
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
            job = self._job
            job_view = None if job is None else (job.kind, job.state, job.fault, job.seq)
            job_task = None if job is None else job.task_id
            job_goal = None
            if job is not None and job.docking is not None and job.docking.phase != "docked":
                job_goal = job.docking.standoff_goal
                if job.docking.phase in ("final", "confirm"):
                    job_goal = job.docking.contact_goal
            seq_now = ap.goal_seq + offset
        faults: list[str] = []
        if mode is None:
            mode = "goto" if busy else ("hold" if commanded else "idle")
            if snap.mode is not None:
                mode = snap.mode  # docked, charging, stacked
            elif job_view is not None and job_view[1] == "active":
                mode = "docking" if job_view[0] == "dock" else "undocking"
            if gap > self.options.sensor_timeout_s:
                mode = "no_sensors"
                faults.append(f"no sensors for {gap:.1f} s")
        if snap.late:
            faults.append(f"late neighbour states: {', '.join(snap.late)}")
        out = snap.out
        goal = None if out is None else out.goal
        goal_state = "none" if out is None else out.goal_state
        goal_seq = 0 if out is None else out.goal_seq + offset
        if snap.stack_role != "none" and out is None:
            goal_seq = seq_now
        task_id = None if goal is None else goal.task_id
        if job_view is not None:
            _, goal_state, fault, goal_seq = job_view
            task_id = job_task
            goal = job_goal
            if fault is not None:
                faults.append(fault)
        return wire.Status(
            robot_id=self.robot_id,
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
            sensor_gap_s=gap,
            goal_state=goal_state,
            goal_seq=goal_seq,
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
