"""The agent's world link: every blocking query to the simulator (and to another
robot's task key), on a thread of its own.

World queries block for a reply: never in a Zenoh callback (it would hold the
receive path the reply comes in on), never in the control loop. The task desk
and the control loop hand the link typed work items
(:class:`robot_agent.agent_core.WorkItem`); it keeps the :class:`WorldCache`
fresh (the full describe) and leaves what it learnt for a job
(:class:`PrepResult`, :class:`UncoupleResult`) for the control loop to take.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from cobot import net, wire
from cobot.scenario import ModuleBox
from cobot.vehicle import Vehicle
from robot_agent.agent_core import (
    DESCRIBE_RETRY_S,
    POLL_S,
    ArmRemote,
    PrepareDock,
    PrepResult,
    Refresh,
    Uncouple,
    UncoupleResult,
    WorkItem,
    WorldCache,
)
from robot_agent.docking import PortPose, port_pose
from robot_agent.estimator import EstimatorParams

log = logging.getLogger("cobot.agent")

_NONE: tuple[list[PrepResult], list[UncoupleResult]] = ([], [])  # never appended to
#: Below this speed (m/s) a drifting dock target (a payload, a hulk) counts as at rest.
MOVING_M_S = 0.005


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


class WorldLink:
    """The world thread: blocking world queries, one at a time, from typed work items.

    Parameters
    ----------
    session, keys : the agent's Zenoh session and the fleet's key expressions.
    robot_id : this robot (the requester, and the body an uncouple is for).
    running : False once the agent closes or stops (looked at every 0.1 s).
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: wire.Keys,
        robot_id: str,
        running: Callable[[], bool],
    ) -> None:
        self._session = session
        self._keys = keys
        self._robot_id = robot_id
        self._running = running
        self._work: queue.Queue[WorkItem] = queue.Queue()
        self._lock = threading.Lock()  # the cache and the results
        self._cache = WorldCache()
        self._prep: list[PrepResult] = []
        self._uncoupled: list[UncoupleResult] = []
        self._thread = threading.Thread(target=self._loop, name=f"world-{robot_id}", daemon=True)
        self._handlers: dict[type, Callable[..., None]] = {
            Refresh: self._on_refresh,
            PrepareDock: self._prepare_dock,
            Uncouple: self._uncouple,
            ArmRemote: self._arm_remote,
        }
        self._last_try = -math.inf
        self._done_at = -math.inf  # when the last full describe started

    # ----------------------------------------------------------- the agent's side

    def post(self, *items: WorkItem) -> None:
        """Queue work for the thread (returns at once)."""
        for item in items:
            self._work.put(item)

    def cache(self) -> WorldCache:
        """The world as the last full describe said (replaced whole, never changed)."""
        with self._lock:
            return self._cache

    def take_results(self) -> tuple[list[PrepResult], list[UncoupleResult]]:
        """What the thread learnt for the jobs since the last call (called every tick:
        nothing to take costs no lock; one appended meanwhile is taken next tick)."""
        if not self._prep and not self._uncoupled:
            return _NONE
        with self._lock:
            prep, unc = self._prep, self._uncoupled
            self._prep, self._uncoupled = [], []
            return prep, unc

    def vehicles(self, own_id: str, own: Vehicle) -> dict[str, Vehicle | None]:
        """Member vehicles as described: robots; payloads only if their mass is declared."""
        bodies = list(self.cache().bodies.values())
        out: dict[str, Vehicle | None] = {}
        for b in bodies:
            if b.kind == "robot" or (b.kind == "payload" and b.mass_declared):
                out[b.body_id] = b.vehicle
        out[own_id] = own
        return out

    def start(self) -> None:
        self._thread.start()

    def join(self, timeout_s: float) -> None:
        if self._thread.is_alive():
            self._thread.join(timeout_s)

    # ----------------------------------------------------------- the thread

    def _loop(self) -> None:
        """Work items until the agent stops; a full describe every 0.5 s while the
        world has not been described yet."""
        while self._running():
            try:
                item: WorkItem = self._work.get(timeout=POLL_S)
            except queue.Empty:
                if self.cache().loaded or time.monotonic() - self._last_try < DESCRIBE_RETRY_S:
                    continue
                item = Refresh()
            try:
                self._handlers[type(item)](item)
            except Exception as exc:  # never take the thread down
                log.warning("world request %s failed: %r", type(item).__name__, exc)

    def _on_refresh(self, item: Refresh) -> None:
        if item.queued_s < self._done_at:
            return  # a later describe has it already
        self._last_try = self._done_at = time.monotonic()
        self.refresh()

    def refresh(self) -> None:
        """A full describe into the cache (blocks up to 2 s; kept as is on failure)."""
        req = wire.WorldRequest(op="describe", requester=self._robot_id)
        try:
            reply = net.request(self._session, self._keys.world(), req, wire.WorldReply, 2.0)
        except (net.NoReplyError, net.RemoteError, wire.WireError) as exc:
            log.debug("describe failed: %r", exc)
            return
        if not reply.ok:
            return
        bodies = {b.body_id: b for b in reply.bodies}
        cache = WorldCache(bodies, reply.links, True, reply.tick, reply.time_s)
        with self._lock:
            self._cache = cache

    def _prepare_dock(self, item: PrepareDock) -> None:
        """The target port's pose now (describe), and a robot target arms its port."""
        target_id, target_port = item.target_id, item.target_port
        target: PortPose | None = None
        fault: str | None = None
        velocity: tuple[float, float, float] | None = None
        time_s: float | None = None
        try:
            req = wire.WorldRequest(op="describe", body_id=target_id, requester=self._robot_id)
            reply = net.request(self._session, self._keys.world(), req, wire.WorldReply, 2.0)
            body = next((b for b in reply.bodies if b.body_id == target_id), None)
            if not reply.ok or body is None or body.vehicle is None:
                raise ValueError(reply.reason or f"{target_id!r} is not described")
            target = port_pose(body.position_m, body.quat_wxyz, body.vehicle.port(target_port))
            drifts = body.kind == "payload"  # nothing holds a payload: it drifts
            if item.target_kind == "robot":  # (again before each last leg: idempotent)
                drifts = not self._arm_target(body, target_port)  # a hulk drifts too
            u = body.velocity_m_s
            # (a live robot holds its station: its velocity is noise, not a drift)
            if drifts and u is not None and math.hypot(*u) > MOVING_M_S:
                velocity, time_s = u, reply.time_s  # a drifting target: match it
        except (net.NoReplyError, net.RemoteError, wire.WireError, KeyError, ValueError) as exc:
            target = None
            fault = f"dock {target_id}/{target_port}: {exc}"
        with self._lock:
            self._prep.append(PrepResult(item.ident, target, fault, velocity, time_s))

    def _arm_target(self, body: wire.BodyInfo, port: str) -> bool:
        """A robot target arms its port for us (and leaves us out of its safety
        filter): True; a hulk (no agent answers) has its latch armed by the world,
        for its recovery: False. Raises ValueError if neither is so."""
        target_id = body.body_id
        arm = wire.TaskRequest(op="arm", port=port, armed=True, target_id=self._robot_id)
        try:
            r = net.request(self._session, self._keys.task(target_id), arm, wire.TaskReply, 1.0)
        except net.NoReplyError:
            if port in body.armed_ports:
                return False  # a hulk whose recovery armed its port already
            req = wire.WorldRequest(
                op="arm", body_id=target_id, ports=(port,), requester=self._robot_id
            )
            w = net.request(self._session, self._keys.world(), req, wire.WorldReply, 2.0)
            if not w.ok:
                raise ValueError(
                    f"{target_id} has no agent and the world did not arm it: {w.reason}"
                ) from None
            return False
        if not r.ok:
            raise ValueError(f"{target_id} refused to arm {port}: {r.reason}")
        return True

    def _uncouple(self, item: Uncouple) -> None:
        req = wire.WorldRequest(
            op="uncouple",
            body_id=self._robot_id,
            other_id=item.other_id,
            separation_m_s=item.separation_m_s,
            requester=self._robot_id,
        )
        fault: str | None = None
        try:
            reply = net.request(self._session, self._keys.world(), req, wire.WorldReply, 2.0)
            if not reply.ok:
                fault = f"undock: {reply.reason}"
        except (net.NoReplyError, net.RemoteError, wire.WireError) as exc:
            fault = f"undock: {exc}"
        with self._lock:
            self._uncoupled.append(UncoupleResult(item.ident, fault))

    def _arm_remote(self, item: ArmRemote) -> None:
        req = wire.TaskRequest(op="arm", port=item.port, armed=item.armed, target_id=self._robot_id)
        try:
            net.request(self._session, self._keys.task(item.target_id), req, wire.TaskReply, 2.0)
        except (net.NoReplyError, net.RemoteError, wire.WireError) as exc:
            log.info("arm %s of %s (%s) not sent: %r", item.port, item.target_id, item.armed, exc)
