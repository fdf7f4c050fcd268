"""The agent's task desk: ``robot/<id>/task`` requests and the dock/undock jobs.

:class:`TaskDesk` answers ``goto``, ``hold``, ``cancel``, ``bid``, ``assign``,
``dock``, ``undock`` and ``arm`` (validated at once) and keeps what they leave
behind: the dock or undock :class:`robot_agent.agent_core.Job`, the ports armed
by arm tasks, the goal numbering carried over (``seq_offset``), the docking
leg's safety-filter settings. It acts on the flight it is handed (the autopilot
behind the shared lock) and returns :class:`Decision` values: the reply, the
world-link work the request needs, whether it was accepted; it never posts work
or talks to Zenoh itself. The control loop calls its per-tick pieces
(:meth:`dock_step`, :meth:`armed_now`, ...) under the same lock.
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from cobot import so3, wire
from cobot.motion import leg_time_limit_s
from cobot.scenario import ModuleBox
from cobot.vehicle import Port, Vehicle
from robot_agent.agent_core import (
    DEFAULT_SEPARATION_M_S,
    MAX_QUEUED_GOALS,
    ArmRemote,
    Array,
    Flight,
    Job,
    PrepareDock,
    PrepResult,
    StackView,
    Uncouple,
    UncoupleResult,
    WorkItem,
    WorldCache,
    own_ports_in,
)
from robot_agent.autopilot import Autopilot, AutopilotOutput, AutopilotParams, Goal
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
from robot_agent.stack import StackModel, relative_pose

log = logging.getLogger("cobot.agent")


@dataclass(frozen=True)
class Decision:
    """A task request's outcome: the reply, the world-link work it needs (to be
    posted once the reply is built), and whether a task was accepted (the agent
    then declares its token if it waited for a first task; a bid is no task)."""

    reply: wire.TaskReply
    work: tuple[WorkItem, ...] = ()
    accepted: bool = False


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


def refusal(view: StackView | None, op: str) -> str | None:
    """Why a goal (goto, hold, dock) is refused while stacked; None if it is not."""
    if view is None or op not in ("goto", "hold", "dock"):
        return None
    if view.anchored:
        return "docked: undock first"
    if view.role == "member":
        return f"stacked: send goals to leader {view.leader}"
    return None


def bid_refusal(
    flight: Flight, job: Job | None, kind: str, gap_s: float, timeout_s: float
) -> str | None:
    """Why this robot does not bid for a task of ``kind`` now; None if it does."""
    snap, v = flight.snap, flight.view
    if snap.estimate is None or gap_s > timeout_s:
        return "no sensors"
    if v is not None and v.role == "member":
        return f"stacked in {v.coupling.stack_id}: leader {v.leader} bids"
    if (snap.mode in ("docked", "charging") or (v is not None and v.anchored)) and (
        kind not in ("dock", "undock")
    ):
        return f"{snap.mode or 'docked'}: undock first"
    if job is not None and job.state == "active":
        return f"a {job.kind} task is under way"
    return None


#: Allowance on top of twice the standoff leg's planned time: the settle within the
#: approach tolerance under sensor noise (s).
APPROACH_SLACK_S = 20.0


def approach_limit_s(ap: Autopilot, from_m: np.ndarray, standoff_m: np.ndarray) -> float:
    """The docking approach's time limit from the planned standoff leg
    (:func:`cobot.motion.leg_time_limit_s` of the autopilot's reference bounds)
    instead of a fixed 120 s (s)."""
    p = ap.params
    return leg_time_limit_s(
        float(np.linalg.norm(np.asarray(standoff_m) - np.asarray(from_m))),
        p.trajectory_margin * ap.max_acceleration_m_s2,
        p.max_speed_m_s,
        slack_s=APPROACH_SLACK_S,
    )


def _dock_params(req: wire.TaskRequest) -> DockingParams:
    """The request's docking parameters (the defaults for those not given)."""
    given = (
        ("standoff_m", req.standoff_m),
        ("approach_speed_m_s", req.approach_speed_m_s),
        ("retries", req.retries),
    )
    return DockingParams(**{k: v for k, v in given if v is not None})


class TaskDesk:
    """Task requests and the port jobs they start (see the module docstring).

    Parameters
    ----------
    robot_id, vehicle, module, params : the robot, its vehicle, the module box and
        the autopilot's parameters (the bids' speeds).
    sensor_timeout_s : no sensors for longer: no bids, s.
    flight : the autopilot, snapshot and stack view, behind the shared lock.
    world : the world as last described.
    vehicles : the member vehicles as described (a stack leader's bids).
    sensor_gap_s : wall seconds since the last sensors.
    """

    def __init__(
        self,
        robot_id: str,
        vehicle: Vehicle,
        module: ModuleBox,
        params: AutopilotParams,
        sensor_timeout_s: float,
        flight: Flight,
        world: Callable[[], WorldCache],
        vehicles: Callable[[], dict[str, Vehicle | None]],
        sensor_gap_s: Callable[[], float],
    ) -> None:
        self.robot_id = robot_id
        self.vehicle = vehicle
        self.module = module
        self.params = params
        self.sensor_timeout_s = sensor_timeout_s
        self.flight = flight
        self._world = world
        self._vehicles = vehicles
        self._gap = sensor_gap_s
        # Under flight.lock:
        self.job: Job | None = None
        self._job_ids = itertools.count(1)
        self.armed: set[str] = set()  # ports armed by arm tasks
        self.arm_for: dict[str, str | None] = {}  # armed port -> the robot docking onto it
        self.seq_offset = 0  # goal numbers carried over (restarts, undocks, take-overs)
        self.commanded = False
        self.walls = True  # the docking leg's safety-filter settings, for the next tick
        self.ignore: frozenset[str] = frozenset()
        self._bidding: tuple[Capability, EnergyModel] | None = None  # built at the first bid
        # A stack leader's: built at its first bid per stack model (membership, live set)
        self._stack_bidding: tuple[StackModel, StackBidding] | None = None
        self.bid_capability_builds = 0

    # ----------------------------------------------------------- requests

    def _reply(
        self,
        req: wire.TaskRequest,
        ok: bool,
        reason: str = "",
        detail: dict[str, object] | None = None,
    ) -> wire.TaskReply:
        return wire.TaskReply(
            ok=ok,
            reason=reason[: wire.MAX_STR_LEN],
            robot_id=self.robot_id,
            task_id=req.task_id,
            detail=detail or {},
        )

    def _refuse(self, req: wire.TaskRequest, reason: str) -> Decision:
        return Decision(self._reply(req, False, reason))

    def on_task(self, req: wire.TaskRequest) -> Decision:
        """Answer one task request (in the query's thread; takes the lock)."""
        if req.op in ("bid", "assign"):
            return Decision(self._on_bid(req))  # not accepted: a bid is no task
        if req.op in ("dock", "undock", "arm"):
            if req.op != "arm" and req.queue and self._busy():
                # Nothing waits behind a goal for it: the director sends it once done.
                return self._refuse(
                    req, f"{req.op}: cannot be queued; send it once the goal before is done"
                )
            if req.op == "arm":
                r = self._on_arm(req)
                return Decision(r, accepted=r.ok)
            if req.op == "undock":
                return self._on_undock(req)
            return self._on_dock(req)
        return self._on_goal(req)

    def _on_goal(self, req: wire.TaskRequest) -> Decision:
        """``goto``, ``hold``, ``cancel``."""
        goal = None
        if req.op == "goto":
            try:
                goal = goal_from_request(req, self.module, self._goal_radius_m())
            except ValueError as exc:
                return self._refuse(req, str(exc))
        f = self.flight
        with f.lock:
            refused = refusal(f.view, req.op)
            if refused is not None:
                return self._refuse(req, refused)
            ap, job = f.autopilot, self.job
            if goal is not None and req.queue and job is not None and job.state == "active":
                # The autopilot's queue would start it at the first leg's end.
                return self._refuse(req, f"queue: a {job.kind} task is running; send it once done")
            if goal is not None and req.queue and len(ap.queued) >= MAX_QUEUED_GOALS:
                return self._refuse(req, f"queue: {len(ap.queued)} goals are queued already")
            detail: dict[str, object] = {}
            work: tuple[WorkItem, ...] = ()
            if goal is not None:
                detail["goal_seq"] = ap.goto(goal, queue=req.queue) + self.seq_offset
            elif req.op == "hold":
                ap.hold()
            else:  # cancel
                detail["cancelled"] = ap.cancel(req.task_id)
            if req.op != "cancel" or detail["cancelled"]:
                work = self.end_job()  # a new goal (or hold) ends a dock task
            self.commanded = True
            # When it was taken, in simulation time (the last control step's).
            detail.update(self._when())
        return Decision(self._reply(req, True, detail=detail), work, accepted=True)

    def _on_bid(self, req: wire.TaskRequest) -> wire.TaskReply:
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
                return self._reply(req, False, f"{req.op}: {exc}")
        cap, energy = self._bidding
        p = self.params
        params = BidParams(max_speed_m_s=p.max_speed_m_s, trajectory_margin=p.trajectory_margin)
        gap = self._gap()
        f = self.flight
        with f.lock:
            snap, v, ap = f.snap, f.view, f.autopilot
            why = bid_refusal(f, self.job, spec.kind, gap, self.sensor_timeout_s)
            if why is not None:
                return self._reply(req, False, f"{req.op}: {why}")
            start = snap.estimate.position_m  # type: ignore[union-attr]
            goals = [] if ap.goal is None or ap.goal_state == "reached" else [ap.goal]
            goals += list(ap.queued)
            detail = self._when()
        # What it still has to fly comes first (zero when idle or holding).
        legs = [
            Leg(g.position_m, g.max_speed_m_s, 0.0, max(0.0, g.hold_s - params.settle_s))
            for g in goals
        ]
        if v is not None and v.role == "leader":
            try:
                sb = self._stack_capability(v)
            except ValueError as exc:
                return self._reply(req, False, f"{req.op}: {exc}")
            socs = self._member_socs(sb)
            socs[self.robot_id] = snap.battery_soc
            b = bid_stack(sb, spec, start, socs, legs, params)
        else:
            queue = QueueState.of(cap, energy, start, legs, params)
            b = bid(cap, energy, spec, start, snap.battery_soc, queue, params)
        out = bid_reply(self.robot_id, req.task_id, b)
        out = wire.replace(out, detail={**out.detail, **detail})
        if not b.ok:
            return wire.replace(out, reason=f"{req.op}: {out.reason}"[: wire.MAX_STR_LEN])
        if req.op == "assign":
            log.info("task %s assigned (%s, eta %.1f s)", req.task_id, spec.kind, b.eta_s)
        return out

    def _stack_capability(self, v: StackView) -> StackBidding:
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
        bodies = self._world().bodies
        return {
            r: (bodies[r].battery_soc if r in bodies else None)
            for r in sb.robots
            if r != self.robot_id
        }

    def _busy(self) -> bool:
        """A goal or a dock/undock task is under way (or waiting in the queue)."""
        with self.flight.lock:
            ap, job = self.flight.autopilot, self.job
            return (
                ap.goal is not None
                or bool(ap.queued)
                or (job is not None and job.state == "active")
            )

    def _goal_radius_m(self) -> float:
        """How far a goal's body origin must stay inside the walls: the robot's own
        envelope, a stack's whole extent about the leader's origin."""
        v = self.flight.view
        return self.flight.autopilot.radius_m if v is None else v.model.origin_radius_m

    def _when(self) -> dict[str, object]:
        """The last control step's simulation time (and tick): when a task was taken."""
        snap = self.flight.snap
        detail: dict[str, object] = {"time_s": snap.time_s}
        if snap.tick is not None:
            detail["tick"] = snap.tick
        return detail

    def _on_arm(self, req: wire.TaskRequest) -> wire.TaskReply:
        port = str(req.port)
        try:
            self.vehicle.port(port)
        except KeyError as exc:
            return self._reply(req, False, f"port: {exc.args[0]}")
        with self.flight.lock:
            if req.armed:
                self.armed.add(port)
                self.arm_for[port] = req.target_id
            else:
                self.armed.discard(port)
                self.arm_for.pop(port, None)
            detail = {"armed_ports": sorted(self.armed), **self._when()}
        return self._reply(req, True, detail=detail)

    def _on_undock(self, req: wire.TaskRequest) -> Decision:
        with self.flight.lock:
            c = self.flight.coupling
            if c is None:
                return self._refuse(req, "undock: not coupled")
            other = req.target_id
            if other is not None and not any(
                {ln.body_a, ln.body_b} == {self.robot_id, other} for ln in c.links
            ):
                return self._refuse(req, f"undock: not coupled to {other!r}")
            work = self.end_job()
            self.seq_offset += 1  # the undock counts as a goal
            sep = DEFAULT_SEPARATION_M_S if req.separation_m_s is None else req.separation_m_s
            self.job = Job(
                "undock",
                next(self._job_ids),
                req.task_id,
                self.flight.autopilot.goal_seq + self.seq_offset,
                other_id=other,
                separation_m_s=float(sep),
            )
            # Disarm first (the next Motors), so that nothing couples again at once.
            self.armed.clear()
            self.arm_for.clear()
            self.commanded = True
            detail = {"goal_seq": self.job.seq, **self._when()}
        return Decision(self._reply(req, True, detail=detail), work, accepted=True)

    def _on_dock(self, req: wire.TaskRequest) -> Decision:
        tid = str(req.target_id)
        world = self._world()
        body = world.bodies.get(tid)
        own_body = world.bodies.get(self.robot_id)
        busy_t = world.busy_ports(tid)
        if tid == self.robot_id:
            return self._refuse(req, "target_id: a robot cannot dock to itself")
        if not world.loaded:
            return self._refuse(req, "dock: the world is not described yet, try again")
        if body is None:
            return self._refuse(req, f"target_id: unknown body {tid!r}")
        tv = body.vehicle
        if tv is None or not tv.ports:
            return self._refuse(req, f"target_id: the ports of {tid!r} are not described")
        try:
            params = _dock_params(req)
        except ValueError as exc:
            return self._refuse(req, str(exc))
        f = self.flight
        with f.lock:
            refused = refusal(f.view, "dock")
            if refused is not None:
                return self._refuse(req, refused)
            c = f.coupling
            if c is not None and tid in c.members:
                return self._refuse(req, f"target_id: already coupled to {tid!r}")
            est = f.snap.estimate
            if est is not None:
                own_p, own_q = est.position_m, est.quat_wxyz
            elif own_body is not None:
                own_p, own_q = np.array(own_body.position_m), np.array(own_body.quat_wxyz)
            else:
                return self._refuse(req, "dock: the robot's own pose is not known yet, try again")
            try:
                tport, target, oport = self._dock_ports(req, body, own_p, own_q, busy_t, c)
                port = self._docking_port(req, oport, c, world)
            except ValueError as exc:
                return self._refuse(req, str(exc))
            docking = Docking(
                tid,
                tport,
                target,
                port,
                own_q,
                f.snap.time_s,
                params,
                req.task_id,
            )
            limit = approach_limit_s(f.autopilot, own_p, docking.standoff_position_m)
            docking.params = replace(docking.params, approach_timeout_s=limit)
            work = self.end_job()
            seq = f.autopilot.goto(docking.first_goal) + self.seq_offset
            job = Job(
                "dock",
                next(self._job_ids),
                req.task_id,
                seq,
                docking=docking,
                target_id=tid,
                target_port=tport,
                target_kind=body.kind,
                own_port=oport,
                port_of=req.port_of if req.port_of != self.robot_id else None,
                params=params,
            )
            self.job = job
            self.commanded = True
            detail = {"goal_seq": seq, "port": oport, "target_port": tport, **self._when()}
        prep = PrepareDock(job.ident, tid, tport, body.kind)
        return Decision(self._reply(req, True, detail=detail), (*work, prep), accepted=True)

    def _dock_ports(
        self,
        req: wire.TaskRequest,
        body: wire.BodyInfo,
        own_p: Array,
        own_q: Array,
        busy_t: tuple[str, ...],
        c: wire.Coupling | None,
    ) -> tuple[str, PortPose, str]:
        """The target port (asked for, or the default facing us), its pose, and our
        port (asked for, or the one to turn least). Raises ValueError naming the field."""
        tid, tv = body.body_id, body.vehicle
        assert tv is not None
        tport = req.target_port or default_target_port(
            body.kind, tv, body.position_m, body.quat_wxyz, own_p, busy_t
        )
        if tport in busy_t:
            raise ValueError(f"target_port: {tid}/{tport} is coupled already")
        try:
            target = port_pose(body.position_m, body.quat_wxyz, tv.port(tport))
        except KeyError as exc:
            raise ValueError(f"target_port: {exc.args[0]}") from None
        if req.port_of not in (None, self.robot_id):
            if req.port is None:
                raise ValueError("port: name the port of the member (port_of) that docks")
            return tport, target, req.port
        busy_own = own_ports_in(c, self.robot_id)
        oport = req.port or choose_own_port(self.vehicle, target, own_q, body.kind, busy_own)
        if oport in busy_own:
            raise ValueError(f"port: {oport!r} is coupled already")
        try:
            self.vehicle.port(oport)
        except KeyError as exc:
            raise ValueError(f"port: {exc.args[0]}") from None
        return tport, target, oport

    def _docking_port(
        self, req: wire.TaskRequest, oport: str, c: wire.Coupling | None, world: Any
    ) -> Port:
        """The port that docks, in this robot's body frame: its own, or (``port_of``)
        that of a member of its stack (a hulk it tows onto a dock), through the
        members' welded relative pose. Raises ValueError naming the field."""
        member = req.port_of
        if member in (None, self.robot_id):
            return self.vehicle.port(oport)
        if c is None or member not in c.members:
            raise ValueError(f"port_of: {member!r} is not in this robot's stack")
        mb = world.bodies.get(member)
        if mb is None or mb.vehicle is None:
            raise ValueError(f"port_of: the ports of {member!r} are not described")
        if oport in world.busy_ports(member):
            raise ValueError(f"port: {member}/{oport} is coupled already")
        try:
            mp = mb.vehicle.port(oport)
        except KeyError as exc:
            raise ValueError(f"port: {exc.args[0]}") from None
        t, r = relative_pose(c, self.robot_id, member)
        pos = t + r @ np.asarray(mp.position_m, dtype=float)
        axis = r @ np.asarray(mp.axis, dtype=float)
        return Port(mp.name, tuple(map(float, pos)), tuple(map(float, axis)))  # type: ignore[arg-type]

    # ----------------------------------------------------------- jobs (under the lock)

    def end_job(self) -> tuple[WorkItem, ...]:
        """Drop the job; a robot target that armed its port for us is told we are
        not coming (the work returned)."""
        job, self.job = self.job, None
        if job is not None and job.kind == "dock" and job.target_kind == "robot":
            if job.state != "reached" and job.ready and job.target_id and job.target_port:
                return (ArmRemote(job.target_id, job.target_port, False),)
        return ()

    def take_results(
        self, ap: Autopilot, prep: list[PrepResult], uncoupled: list[UncoupleResult]
    ) -> None:
        """What the world link learnt for the jobs."""
        for r in prep:
            job = self.job
            if job is None or job.ident != r.ident or job.docking is None:
                continue
            if job.ready:  # a fresher pose before a last leg
                if r.target is not None and job.docking.update_target(
                    r.target, r.velocity_m_s, r.time_s
                ):
                    log.info("dock %s/%s: target pose refreshed", job.target_id, job.target_port)
                continue
            if r.target is None:
                job.state, job.fault = "failed", r.fault
                ap.hold()
                log.warning("%s", r.fault)
                continue
            d = job.docking
            job.docking = Docking(
                d.target_id,
                d.target_port,
                r.target,
                d.own_port,
                so3.rot_to_quat(d.rotation),
                self.flight.snap.time_s,
                d.params,  # with the approach limit planned at the start
                job.task_id,
                target_velocity_m_s=r.velocity_m_s,
                target_time_s=r.time_s,
            )
            job.ready = True
            ap.retarget(job.docking.first_goal)
        for u in uncoupled:
            job = self.job
            if job is not None and job.ident == u.ident and u.fault is not None:
                job.state, job.fault = "failed", u.fault
                log.warning("%s", u.fault)

    def dock_step(
        self, ap: Autopilot, msg: wire.Sensors, out: AutopilotOutput, events: list[wire.Event]
    ) -> tuple[WorkItem, ...]:
        """One tick of a dock task's phase machine (after the update). Returns the
        world-link work it needs (a fresh target pose, a remote disarm)."""
        job = self.job
        if job is None or job.kind != "dock" or job.docking is None or not job.ready:
            if job is None or job.kind != "dock":
                self.walls, self.ignore = True, frozenset()
            return ()
        d = job.docking
        if d.phase == "docked":
            self.walls, self.ignore = True, frozenset()
            return ()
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
            ap.retarget(st.goal)
        near = st.ignore_target and not (st.phase == "failed" and out.goal_state == "reached")
        # Near the target (last leg, back-off): it is no obstacle, nor are the walls.
        self.walls = st.walls or not near
        self.ignore = frozenset({tid}) if near and tid else frozenset()
        job.state, job.fault = st.state, st.fault
        if st.phase == was:
            return ()
        work: tuple[WorkItem, ...] = ()
        if st.phase in ("align", "retry") and tid and job.target_port:
            # At the standoff: where the target port is now (it may have drifted or
            # turned since the task began), before the last leg.
            work = (PrepareDock(job.ident, tid, job.target_port, job.target_kind),)
        log.info(
            "dock %s/%s: %s -> %s (attempt %d)", tid, job.target_port, was, st.phase, st.attempt
        )
        if st.phase == "failed":
            log.warning("%s", st.fault)
            if job.target_kind == "robot" and tid and job.target_port:
                work = (*work, ArmRemote(tid, job.target_port, False))
        return work

    def ignored(self) -> set[str]:
        """Robots left out of the safety filter this tick: the docking target near its
        port, and robots docking onto a port armed for them."""
        return set(self.ignore) | {r for r in self.arm_for.values() if r}

    def armed_now(self) -> tuple[str, ...]:
        """Ports armed this tick: by arm tasks, by the docking leg, and those coupled
        (none while an undock is under way)."""
        job = self.job
        if job is not None and job.kind == "undock" and job.state == "active":
            return ()
        ports = set(self.armed) | set(own_ports_in(self.flight.coupling, self.robot_id))
        if job is not None and job.kind == "dock" and job.docking is not None:
            if job.docking.phase in ("final", "confirm", "docked") and job.own_port:
                if job.port_of is None:  # a member's port (a hulk's) is armed by the world
                    ports.add(job.own_port)
        return tuple(sorted(ports))[:8]

    def reported(self, goal_state: str, seq: int) -> tuple[str, int]:
        """The goal state and number a status reports (a job's over the goals')."""
        job = self.job
        if job is not None:
            return job.state, job.seq
        return goal_state, seq

    def after_publish(self) -> tuple[WorkItem, ...]:
        """After this tick's motors are out: an undock's uncouple request may go (its
        disarmed ports are on the wire now). Takes the lock."""
        with self.flight.lock:
            job = self.job
            if job is not None and job.kind == "undock" and not job.sent:
                job.sent = True
                return (Uncouple(job.ident, job.other_id, job.separation_m_s),)
        return ()

    # ----------------------------------------------------------- the stack's news

    def coupled_with(self, c: wire.Coupling) -> None:
        """The sensors' coupling: a dock job is done once its target is a member."""
        job = self.job
        if job is not None and job.kind == "dock" and job.state == "active":
            if job.target_id in c.members:
                job.state, job.fault = "reached", None

    def uncoupled(self) -> None:
        """The stack is gone: disarm; an undock is done, a dock job is done with."""
        self.armed.clear()
        self.arm_for.clear()
        self.walls, self.ignore = True, frozenset()
        job = self.job
        if job is not None and job.kind == "undock" and job.state == "active":
            job.state = "reached"
        elif job is not None and job.kind == "dock":
            self.job = None  # done with: its port is not kept armed

    def stack_formed(self) -> None:
        """A new composition: a finished dock leg's filter settings end."""
        job = self.job
        if job is not None and job.kind == "dock" and job.state != "active":
            self.walls, self.ignore = True, frozenset()

    def took_over(self, seq_offset: int | None) -> None:
        """This robot leads the stack now: a finished job's report gives way to the
        goals it flies; goal numbers carry on from the old leader's."""
        if self.job is not None and self.job.state != "active":
            self.job = None
        if seq_offset is not None:
            self.seq_offset = seq_offset

    def restarted(self, seq_offset: int) -> None:
        """A new simulator: a dock task starts over only if asked again."""
        self.job = None
        self.armed.clear()
        self.arm_for.clear()
        self.walls, self.ignore = True, frozenset()
        self.seq_offset = seq_offset
