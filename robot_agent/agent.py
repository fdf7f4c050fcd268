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
- per ``Sensors(k)``: run the autopilot (estimator -> reference -> controller ->
  safety filter -> allocator) on it and publish ``Motors(k)``. ``Sensors(k)``
  carries the other robots near this one (``neighbours``, ground truth at tick
  k, nearest first, bounded) and the crew members near it (``obstacles``): the
  safety filter keeps clear of both, and no agent needs another's messages, so
  the traffic grows with N, not N squared, and every agent's input is the
  simulator's alone: a lockstep run is deterministic and equal, tick for tick,
  to an in-process run of the same autopilots fed the same sensors;
- ``RobotState`` (its estimate) with every periodic status, for observers;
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
one-slot inbox, liveliness changes to the :class:`Neighbours` table. The main
thread is the worker that runs the control loop. The autopilot is not
thread-safe: the task handler and the worker share one lock around it
(:class:`robot_agent.agent_core.Flight`; an update takes well under a
millisecond). A timer thread publishes the periodic status; the world
link's thread makes the blocking world queries. Malformed input is counted per
key (:class:`cobot.net.DropCounter`), never raised.

Rooms
-----
:class:`Agent` wires: the inboxes (:mod:`robot_agent.inboxes`), the task desk
(:mod:`robot_agent.task_desk`), the stack follower
(:mod:`robot_agent.stack_follower`), the world link
(:mod:`robot_agent.world_link`) and the status (:mod:`robot_agent.agent_status`);
none of them imports this module (what they share is in
:mod:`robot_agent.agent_core`).

Neighbours whose agent vanished (their liveliness token is gone, e.g. a
SIGKILLed agent) are still bodies in the module: the simulator keeps sensing
them (it flies them with motors off) until they are removed.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np
import zenoh

from cobot import net, wire
from cobot.errors import UsageError, check_number_flag
from cobot.scenario import ModuleBox, ScenarioError, load_vehicle
from cobot.service import Service, Shell, counters, serve
from cobot.state import RigidBodyState, _trusted_state
from cobot.vehicle import Vehicle
from robot_agent.agent_core import (
    MAX_QUEUED_GOALS,
    POLL_S,
    Flight,
    Mode,
    Refresh,
    Snapshot,
    StackView,
)
from robot_agent.agent_status import JobReport, StatusInputs, status_of
from robot_agent.allocation import PlaneConstraint
from robot_agent.autopilot import (
    Autopilot,
    AutopilotOutput,
    AutopilotParams,
    Obstacles,
    envelope_radius_m,
)
from robot_agent.blocked import Around, Diagnosis
from robot_agent.estimator import EstimatorParams
from robot_agent.inboxes import (
    EventInbox,
    Gathered,
    Neighbours,
    SensorInbox,
    StackInbox,
    sensed_neighbours,
    without,
)
from robot_agent.rotor_watch import RotorWatch
from robot_agent.stack import split_commands
from robot_agent.stack_follower import StackFollower, member_share, stack_allocation, with_stack
from robot_agent.task_desk import TaskDesk, goal_from_request
from robot_agent.world_link import WorldInfo, WorldLink, describe_world

__all__ = [
    "MAX_QUEUED_GOALS",
    "Agent",
    "AgentOptions",
    "Gathered",
    "Neighbours",
    "SensorInbox",
    "StackInbox",
    "WorldInfo",
    "describe_world",
    "goal_from_request",
    "obstacles_from_sensors",
    "state_from_sensors",
]

HELP = "one robot's agent process: sensors -> autopilot -> motors; status; task queries"

log = logging.getLogger("cobot.agent")

DEFAULT_NEIGHBOUR_WAIT_MS = 50.0
DEFAULT_STATUS_HZ = 10.0
DEFAULT_SENSOR_TIMEOUT_S = 0.5
DEFAULT_DESCRIBE_TIMEOUT_S = 60.0
#: Wall seconds between two progress lines on stderr.
PROGRESS_INTERVAL_S = 10.0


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
    neighbour_wait_ms : longest wait per tick of a stack member for its leader's
        allocation, ms (the name is older: neighbours now come with the sensors).
    status_hz : periodic status rate, Hz of wall time.
    sensor_timeout_s : no sensors for this long -> mode ``no_sensors``, health degraded, s.
    describe_timeout_s : longest wait at start for the simulator's describe reply, s.
    await_task : declare the liveliness token only once a first task is accepted.
    planar : fly in planar mode (an air-bearing table: :class:`PlaneConstraint`).
    """

    robot_id: str
    controller: str = "paper"
    neighbour_wait_ms: float = DEFAULT_NEIGHBOUR_WAIT_MS
    status_hz: float = DEFAULT_STATUS_HZ
    sensor_timeout_s: float = DEFAULT_SENSOR_TIMEOUT_S
    describe_timeout_s: float = DEFAULT_DESCRIBE_TIMEOUT_S
    await_task: bool = False
    planar: bool = False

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


def _watch(
    f: Flight,
    ap: Autopilot,
    out: AutopilotOutput,
    msg: wire.Sensors,
    nb: Gathered,
    ignore: set[str],
) -> Diagnosis | None:
    """One tick of the blocked diagnosis of the goal flown (issue 11): the distance to
    it and, when some bind, the safety filter's rows named (the neighbours it was
    given, the crew it senses, the walls). Hot path: a distance when nothing binds."""
    goal = out.goal if out.goal_state == "active" else None
    res = ap.last_safety
    if (
        goal is None
        or res is None
        or not (res.active_neighbours or res.active_obstacles or res.active_walls)
    ):
        return f.watch.step(
            msg.time_s, out.estimate.position_m, None if goal is None else goal.position_m,
            out.goal_seq, None,
        )  # fmt: skip
    ids = [r for r in nb.ids if r not in ignore]
    q = (
        ()
        if nb.positions_m is None
        else nb.positions_m[[i for i, r in enumerate(nb.ids) if r not in ignore]]
    )
    obs = msg.obstacles or ()
    reach = ap.radius_m + ap.params.obstacle_clearance_m
    box = None if ap.module is None else np.array([ap.module.min_m, ap.module.max_m])
    return f.watch.step(
        msg.time_s,
        out.estimate.position_m,
        goal.position_m,
        out.goal_seq,
        res,
        Around(
            ids,
            q,
            ap.safety.safety_distance_m,
            [o.body_id for o in obs],
            [o.position_m for o in obs],
            [o.radius_m + reach for o in obs],
            box,
            ap.safety.wall_margin_m,
        ),
    )


# ---------------------------------------------------------------------------
# The agent
# ---------------------------------------------------------------------------


class Agent:
    """One robot on the wire: declares everything on ``session`` and runs the loop.

    A thin wiring of its rooms: the inboxes (:mod:`robot_agent.inboxes`), the task
    desk (:class:`robot_agent.task_desk.TaskDesk`), the stack follower
    (:class:`robot_agent.stack_follower.StackFollower`) and the world link
    (:class:`robot_agent.world_link.WorldLink`), around the shared
    :class:`robot_agent.agent_core.Flight`; the status is
    :func:`robot_agent.agent_status.status_of` of a snapshot.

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
        self.params = AutopilotParams(
            controller=options.controller,  # type: ignore[arg-type]
            plane=PlaneConstraint() if options.planar else None,
        )
        self.flight = Flight(self._new_autopilot())
        self.rotors = RotorWatch(vehicle, self.control_period_s, sensor_noise)
        self._last_reported: tuple[str, int] = ("none", 0)
        self._last_tick: int | None = None
        self._started_s = time.monotonic()
        self.drops = net.DropCounter(log)
        self.ticks = 0
        self.restarts = 0
        self.late_ticks = 0  # kept for the stats: neighbours come with the sensors now
        self.received = 0  # samples on the data subscriptions (not liveliness)
        self._received_lock = threading.Lock()
        self.update_errors = 0
        self.allocation_timeouts = 0
        self._token: Any = None
        self._token_wanted = not options.await_task
        self._closed = threading.Event()
        self._last_progress = time.monotonic()
        self._ticks_since_progress = 0
        self.own_radius_m = envelope_radius_m(vehicle)
        # The rooms.
        self.inbox = SensorInbox()
        self.neighbours = Neighbours(self.robot_id)
        self.events = EventInbox()
        # robots whose battery the sim reported empty (their rotors push nothing: a
        # stack counts them as mass only, and they do not lead it); replaced whole
        self.empty: frozenset[str] = frozenset()
        self.allocations = StackInbox(self.robot_id)
        self.world = WorldLink(
            session,
            keys,
            self.robot_id,
            lambda: not self._closed.is_set() and not self.stop.is_set(),
        )
        vehicles = partial(self.world.vehicles, self.robot_id, vehicle)
        self.desk = TaskDesk(
            self.robot_id,
            vehicle,
            module,
            self.params,
            options.sensor_timeout_s,
            self.flight,
            self.world.cache,
            vehicles,
            self.sensor_gap_s,
        )
        self.follower = StackFollower(self.robot_id, vehicle, vehicles, self.allocations.latest)
        self._pub_alloc: dict[str, Any] = {}
        self._declare()
        self._status_thread = threading.Thread(
            target=self._status_loop, name=f"status-{self.robot_id}", daemon=True
        )
        if self._token_wanted:
            self._declare_token()

    def _declare(self) -> None:
        """Publishers, subscribers, the world once, then the task queryable."""
        session, keys = self.session, self.keys
        block = zenoh.CongestionControl.BLOCK
        # Lockstep must lose nothing; express: out at once, not batched.
        # RobotState is for observers only (no agent subscribes): with the status.
        self._pub_state = session.declare_publisher(keys.state(self.robot_id))
        self._pub_motors = session.declare_publisher(
            keys.motors(self.robot_id), congestion_control=block, express=True
        )
        self._pub_status = session.declare_publisher(
            keys.status(self.robot_id), congestion_control=block
        )
        g, c = net.guarded, self._counted
        # No subscription to the other robots' RobotState: Sensors carries the
        # neighbours (N x N messages per tick otherwise).
        self._subs = [
            session.liveliness().declare_subscriber(keys.alive_all(), self._on_token, history=True),
            session.declare_subscriber(keys.events(), c(g(self._on_event, wire.Event, self.drops))),
            session.declare_subscriber(
                keys.sensors(self.robot_id),
                c(
                    net.guarded_keyed(
                        self._on_sensors, wire.Sensors, self.drops, keys, "sensors", "robot_id"
                    )
                ),
            ),
            session.declare_subscriber(
                keys.stack_allocation_all(),
                c(
                    net.guarded_keyed(
                        self._on_allocation,
                        wire.StackAllocation,
                        self.drops,
                        keys,
                        "stack_allocation",
                        "stack_id",
                    )
                ),
            ),
        ]
        # The world once before tasks can come (a dock task needs its target), here
        # in the constructing thread; the world thread keeps it fresh from then on.
        self.world.refresh()
        self._queryable = session.declare_queryable(
            keys.task(self.robot_id),
            net.guarded_queryable(
                self._on_task, wire.TaskRequest, self.drops, reply_key=keys.task(self.robot_id)
            ),
        )

    def _counted(self, cb: Callable[[zenoh.Sample], None]) -> Callable[[zenoh.Sample], None]:
        """``cb``, counting the samples it is given (:meth:`stats` ``received``: what
        the traffic per tick costs this agent)."""

        def counting(sample: zenoh.Sample) -> None:
            with self._received_lock:
                self.received += 1
            cb(sample)

        return counting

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

    @property
    def autopilot(self) -> Autopilot:
        """The autopilot flying now (replaced when the simulator restarts)."""
        return self.flight.autopilot

    # ----------------------------------------------------------- lifecycle

    @property
    def token_declared(self) -> bool:
        return self._token is not None

    def run(self) -> int:
        """The control loop, until :attr:`stop` is set. Returns 0."""
        self._status_thread.start()
        self.world.start()
        while not self.stop.is_set():
            if self._token_wanted and self._token is None:
                self._declare_token()
            msg = self.inbox.take(POLL_S)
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
        self.world.join(5.0)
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
            "received": self.received,
            "restarts": self.restarts,
            "update_errors": self.update_errors,
            "stack_changes": self.follower.stack_changes,
            "takeovers": self.follower.takeovers,
            "allocation_timeouts": self.allocation_timeouts,
            "bid_capability_builds": self.desk.bid_capability_builds,
            "dropped": self.drops.total,
            "dropped_by_key": self.drops.counts(),
        }

    # ----------------------------------------------------------- callbacks

    def _on_sensors(self, key: str, msg: wire.Sensors) -> None:
        self.inbox.put(msg)  # for this robot: net.guarded_keyed checked the id

    def _on_event(self, key: str, ev: wire.Event) -> None:
        if ev.kind == "battery_empty":
            self.empty = self.empty | set(ev.bodies)
        elif ev.kind in ("charging_started", "battery_full", "removed"):
            self.empty = self.empty - set(ev.bodies)
        if ev.kind == "removed":
            for b in ev.bodies:
                self.neighbours.forget(b)
        if ev.kind in ("spawned", "removed", "coupled", "uncoupled"):
            self.world.post(Refresh(time.monotonic()))  # the cache follows the world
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
        decision = self.desk.on_task(req)
        self.world.post(*decision.work)
        if decision.accepted:
            if not self._token_wanted:
                self._token_wanted = True  # --await-task: the worker declares it now
                self.inbox.wake()
            log.info("task %s %s accepted", req.op, req.task_id or "")
        return decision.reply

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
            with self.flight.lock:
                prep, uncoupled = self.world.take_results()
                if prep or uncoupled:
                    self.desk.take_results(self.flight.autopilot, prep, uncoupled)
                view = self._follow_stack(msg)
            if view is not None and view.anchored:
                self._step_anchored(msg, state, view)
                return
            if view is not None and view.role == "member":
                alloc = self._wait_allocation(msg.tick, view, deadline)
                if alloc is None:
                    with self.flight.lock:  # the leader may be gone: elect again (take over)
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
        view: StackView | None,
        events: list[wire.Event],
        deadline: float,
    ) -> None:
        """A solo robot, or a stack's leader: the autopilot flies (the stack).
        Hot path: one tick of the control loop, kept in one piece."""
        nb = sensed_neighbours(msg)
        shares: dict[str, tuple[float, ...]] | None = None
        f, desk = self.flight, self.desk
        try:
            with f.lock:
                ap = f.autopilot
                ignore = desk.ignored()
                if view is not None:
                    ignore |= set(view.coupling.members)  # one body with us
                q, qv = without(nb, ignore)
                # Crew stay in the filter even on a docking leg that drops walls and target.
                out = ap.update(
                    msg.time_s,
                    state,
                    q,
                    qv,
                    walls=desk.walls,
                    obstacles=obstacles_from_sensors(msg),
                )
                work = desk.dock_step(ap, msg, out, events)
                blocked = _watch(f, ap, out, msg, nb, ignore)
                seq = out.goal_seq + desk.seq_offset
                if view is not None:
                    shares = split_commands(view.model, out.commands)
                    alloc = stack_allocation(self.robot_id, ap, msg.tick, view, shares, seq)
                f.snap = Snapshot(
                    tick=msg.tick,
                    time_s=msg.time_s,
                    out=out,
                    battery_soc=msg.battery_soc,
                    late=nb.late,
                    stack_role="none" if view is None else "leader",
                    stack_id=None if view is None else view.coupling.stack_id,
                    estimate=out.estimate,
                    blocked=blocked,
                )
                reported = desk.reported(out.goal_state, seq)
                armed = desk.armed_now()
        except Exception as exc:  # no motors this tick (the sim then flies it with motors off)
            self.update_errors += 1
            self.drops.drop(self.keys.sensors(self.robot_id), f"update failed: {exc!r}", exc)
            return
        if work:
            self.world.post(*work)
        if view is not None:
            # Before our own motors: the members wait for it to send theirs.
            self._publish_allocation(view.coupling.stack_id, alloc)
            commands = shares.get(self.robot_id, ()) if shares is not None else ()
            if len(commands) != self.vehicle.n_rotors:
                commands = (0.0,) * self.vehicle.n_rotors
        else:
            commands = tuple(out.commands.tolist())
        self._publish(msg, out.estimate, commands, armed, view)
        if view is None:
            self._watch_rotors(msg.time_s, state, out.estimate, commands)
        else:
            self.rotors.reset()  # one body with others: no evidence about our rotors
        self._after_publish(reported)

    def _watch_rotors(
        self,
        t_s: float,
        state: RigidBodyState,
        estimate: RigidBodyState,
        commands: tuple[float, ...],
    ) -> None:
        """After the motors are out: feed the rotor-fault detector; a rotor declared
        failed leaves the allocation (a stuck one's push is compensated as the
        detector refits it) and the status says so at once."""
        try:
            loss, apply = self.rotors.feed(t_s, state, estimate, commands)
        except Exception as exc:  # the detector must never take the loop down
            self.drops.drop(self.keys.sensors(self.robot_id), f"rotor watch: {exc!r}", exc)
            return
        if apply is not None:
            with self.flight.lock:
                self.flight.autopilot.set_rotor_faults(*apply)
        if loss is not None:
            for line in loss.faults():
                log.warning("%s", line)
            self._publish_status()

    def _step_member(
        self,
        msg: wire.Sensors,
        state: RigidBodyState,
        view: StackView,
        alloc: wire.StackAllocation | None,
    ) -> None:
        """A stack member: its share of the leader's allocation on its own motors; the
        estimator follows the whole stack's wrench (so it could take over at once)."""
        n = self.vehicle.n_rotors
        with self.flight.lock:
            ap = self.flight.autopilot
            est = ap.observe(msg.time_s, state)
            commands: tuple[float, ...] = (0.0,) * n
            if alloc is None:
                self.allocation_timeouts += 1
                ap.applied(None)
            else:
                wrench, commands = member_share(self.robot_id, n, view, alloc)
                ap.applied(wrench)
            self.flight.snap = Snapshot(
                tick=msg.tick,
                time_s=msg.time_s,
                battery_soc=msg.battery_soc,
                stack_role="member",
                stack_id=view.coupling.stack_id,
                mode="stacked",
                estimate=est,
            )
            reported = self.desk.reported("none", ap.goal_seq + self.desk.seq_offset)
            armed = self.desk.armed_now()
        self._publish(msg, est, commands, armed, view)
        self._after_publish(reported)

    def _step_anchored(self, msg: wire.Sensors, state: RigidBodyState, view: StackView) -> None:
        """Docked (a dock is in the stack): motors off; only undock is accepted."""
        n = self.vehicle.n_rotors
        with self.flight.lock:
            ap = self.flight.autopilot
            est = ap.observe(msg.time_s, state)
            ap.applied(np.zeros(6))  # the stack is held fixed
            charging = msg.charge_power_w is not None and msg.charge_power_w > 0
            self.flight.snap = Snapshot(
                tick=msg.tick,
                time_s=msg.time_s,
                battery_soc=msg.battery_soc,
                stack_role=view.role,
                stack_id=view.coupling.stack_id,
                mode="charging" if charging else "docked",
                estimate=est,
            )
            reported = self.desk.reported("none", ap.goal_seq + self.desk.seq_offset)
            armed = self.desk.armed_now()
        self._publish(msg, est, (0.0,) * n, armed, view)
        self._after_publish(reported)

    def _publish(
        self,
        msg: wire.Sensors,
        est: RigidBodyState,
        commands: tuple[float, ...],
        armed: tuple[str, ...],
        view: StackView | None,
    ) -> None:
        if 0 < len(commands) <= wire.MAX_ROTORS and all(map(math.isfinite, commands)):
            # Hot path: the ids are checked ones (ours, the desk's ports) and the commands
            # finite floats, so the bytes are written straight from the fields (a Motors
            # built and validated costs more than the rest of the publish).
            data = wire.encode_trusted(
                wire.Motors,
                {"robot_id": self.robot_id, "tick": msg.tick, "commands": commands,
                 "armed_ports": armed or None},
            )  # fmt: skip
        else:  # raises the wire's error, naming the field
            data = wire.encode(
                wire.Motors(robot_id=self.robot_id, tick=msg.tick, commands=commands,
                            armed_ports=armed)
            )  # fmt: skip
        self._pub_motors.put(data)
        self.ticks += 1

    def _after_publish(self, reported: tuple[str, int]) -> None:
        """After this tick's motors are out: a status at once if the goal state or
        number changed (the launcher reacts to "reached"); an undock's uncouple request
        may go (its disarmed ports are on the wire now); a progress line now and then."""
        if reported != self._last_reported:
            self._last_reported = reported
            self._publish_status()
        work = self.desk.after_publish()
        if work:
            self.world.post(*work)
        self._progress()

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
        self, tick: int, view: StackView, deadline: float
    ) -> wire.StackAllocation | None:
        """A member waits (bounded) for the leader's allocation of this tick; it stops
        waiting at once when the leader's token goes (a robot it has seen before)."""
        leader = view.leader
        seen_before = leader in self.neighbours.seen()

        def gone() -> bool:
            return seen_before and leader not in self.neighbours.alive()

        return self.allocations.wait(view.coupling.stack_id, tick, deadline, gone, leader)

    def _follow_stack(self, msg: wire.Sensors) -> StackView | None:
        """Follow the stack in ``msg.coupling`` (under the lock), tell the desk what
        changed, and keep the snapshot's stack role and id with it (under the same
        lock: the status reads the job and the snapshot together)."""
        c, desk, f = msg.coupling, self.desk, self.flight
        if c is not None:
            desk.coupled_with(c)
        if c is None:  # solo: no liveliness needed (hot path: no locks taken)
            out = self.follower.follow(f, None, frozenset(), frozenset())
        else:
            alive = (self.neighbours.alive() | {self.robot_id}) - self.empty
            out = self.follower.follow(f, c, alive, self.neighbours.seen() | self.empty)
        if out.uncoupled:
            desk.uncoupled()
        elif out.new_stack:
            desk.stack_formed()
        elif out.took_over:
            desk.took_over(out.seq_offset)
        f.snap = with_stack(f.snap, out.view)
        return out.view

    def _restarted(self, tick: int) -> None:
        """A new simulator: fly the current goal again, then the queued ones."""
        with self.flight.lock:
            ap = self.flight.autopilot
            goals = ([ap.goal] if ap.goal is not None else []) + list(ap.queued)
            first = ap.goal_seq + (0 if ap.goal is not None else 1) + self.desk.seq_offset
            new = self.flight.autopilot = self._new_autopilot()
            self.rotors = RotorWatch(self.vehicle, self.control_period_s, self.sensor_noise)
            for i, g in enumerate(goals):
                new.goto(g, queue=i > 0)
            self._last_reported = ("none", 0)
            # The new world's couplings come with its sensors; a dock task starts over
            # only if asked again.
            self.flight.view, self.flight.coupling = None, None
            self.desk.restarted(first - 1)
        self.allocations.restart()
        self.world.post(Refresh(time.monotonic()))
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

    def status(self, mode: Mode | None = None) -> wire.Status:
        """The current :class:`cobot.wire.Status` (``mode`` overrides the computed one)."""
        gap = self.sensor_gap_s()
        f, desk = self.flight, self.desk
        with f.lock:
            ap = f.autopilot
            inputs = StatusInputs(
                robot_id=self.robot_id,
                snap=f.snap,
                seq_offset=desk.seq_offset,
                seq_now=ap.goal_seq + desk.seq_offset,
                busy=ap.goal is not None or bool(ap.queued),
                commanded=desk.commanded,
                job=JobReport.of(desk.job),
                sensor_gap_s=gap,
                sensor_timeout_s=self.options.sensor_timeout_s,
                mode=mode,
                rotors=self.rotors.loss,
            )
        return status_of(inputs)

    def _publish_status(self) -> None:
        try:
            self._pub_status.put(wire.encode(self.status()))
        except Exception as exc:  # never take the loop down for telemetry
            log.warning("status not published: %r", exc)

    def _publish_state(self) -> None:
        """The latest estimate as ``RobotState``, for observers (at the status rate)."""
        with self.flight.lock:
            snap = self.flight.snap
        est = snap.estimate if snap is not None else None
        if est is None or snap.tick is None:
            return
        try:
            rs = wire.RobotState(
                robot_id=self.robot_id,
                tick=snap.tick,
                time_s=snap.time_s,
                position_m=tuple(est.position_m.tolist()),
                velocity_m_s=tuple(est.velocity_m_s.tolist()),
                radius_m=self.own_radius_m,
                stack_id=snap.stack_id,
            )
            self._pub_state.put(wire.encode(rs))
        except Exception as exc:  # telemetry, as the status
            log.warning("state not published: %r", exc)

    def _status_loop(self) -> None:
        period = 1.0 / self.options.status_hz
        while not self._closed.wait(period) and not self.stop.is_set():
            self._publish_status()
            self._publish_state()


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
        help="longest wait per tick of a stack member for its leader's allocation "
        f"(default {DEFAULT_NEIGHBOUR_WAIT_MS:g}; neighbours come with the sensors)",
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
    parser.add_argument(
        "--planar",
        action="store_true",
        help="planar mode: the robot floats on an air-bearing table (in-plane force and "
        'yaw torque only; the simulator\'s [world] kind = "planar")',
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
        planar=bool(args.planar),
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
    rid = options.robot_id

    def build(shell: Shell) -> Service | int:
        assert shell.session is not None
        try:
            info = describe_world(
                shell.session, keys, rid, options.describe_timeout_s, vehicle is None, shell.stop
            )
        except net.NoReplyError as exc:
            log.error("%s", exc)
            return 1
        if info is None:  # stopped while waiting
            return 0
        agent = Agent(
            shell.session,
            keys,
            options,
            vehicle or info.vehicle,  # type: ignore[arg-type]
            info.module,
            info.control_period_s,
            shell.stop,  # only a flag: the loops look at it at least every 0.1 s
            sensor_noise=info.sensor_noise,
        )
        shell.stack.callback(agent.close)
        token = "token declared" if agent.token_declared else "token after the first task"
        return Service(
            ready=f"vehicle {agent.vehicle.name!r} ({agent.vehicle.n_rotors} rotors), "
            f"controller {options.controller}, control period "
            f"{info.control_period_s:g} s, {token}, key root {keys.root}, "
            f"{netcfg.describe()}",
            run=agent.run,
            stopped=counters(agent.stats),
        )

    return serve(f"cobot agent {rid}", build, netcfg)
