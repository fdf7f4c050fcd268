"""``cobot fleet --world SCENARIO --db FILE``: the fleet manager.

What crew and operators talk to (issue 6). Over Zenoh (keys in
:class:`cobot.wire.Keys`):

=================================  ==================================================
``fleet/tasks/submit``             :class:`~cobot.wire.FleetSubmit` -> ``FleetReply``
                                   (the task id; or ``errors``, one per bad field)
``fleet/tasks``                    :class:`~cobot.wire.FleetQuery` -> ``FleetList``
                                   (filters: states, robot, kind; newest ``limit``)
``fleet/tasks/<id>``               ``FleetQuery`` -> ``FleetReply`` (state, history)
``fleet/tasks/<id>/cancel``        ``FleetQuery`` -> ``FleetReply``
``fleet/robots``                   ``FleetQuery`` -> ``FleetRobots`` (the roster)
``fleet/events``                   :class:`~cobot.wire.FleetEvent` per state change
``fleet/alive``                    liveliness token, declared last
=================================  ==================================================

One queryable on ``fleet/**`` serves them all (a wildcard queryable on
``fleet/tasks/*`` would also match ``submit``).

**Nothing lost.** Every submission and state change is committed to the
:class:`fleet.ledger.Ledger` (SQLite, WAL) before it is acknowledged or
published. Execution progress (which primitive, which goal number) is
committed with it, so a manager killed with SIGKILL and restarted restores
every task and reconciles the in-flight ones with the robots' ``Status``
(after ``--reconcile-grace-s``): a robot that still flies the task (its
``Status.task_id``) carries on from the stored step; one that is present but on
something else gets the current step again; one that is gone has the task put
back in the queue.

**Dispatch** (one dispatcher thread; Zenoh callbacks only validate, store and
wake it). For each queued task by priority then age: the candidates (present,
a fresh status, not busy, not docked or charging, battery above
``--charge-below``; a task may name its robot) get ``TaskRequest(op="bid",
task=TaskSpec)`` on ``robot/<id>/task`` at once, with the route planned for
each (:func:`fleet.plan.route_for`); the lowest cost wins, ties by robot id,
and gets ``op="assign"``; a refusal passes the task to the next bidder. The
winner then flies the task's primitives (:func:`fleet.plan.steps_for`) one by
one, each followed through the robot's ``Status`` (``goal_seq``,
``goal_state``, ``task_id``, time) and ``sim/events`` (``coupled``,
``battery_empty``).

**Heavy transport.** A payload whose carrier (:func:`fleet.plan.carry_check`,
the scenario's ``[fleet] min_acceleration_m_s2``) needs two robots is auctioned
to pairs: every two free candidates (the lower id leads: the agents elect it to
fly a stack) bid on their parts of the joint work
(:func:`fleet.plan.pair_routes`), the pair with the earliest finish wins, and
both robots fly the task (:func:`fleet.plan.heavy_steps`) and show it in the
roster; either vanishing puts it back. Before a transport is auctioned the
payload is freed from where things are (:func:`fleet.plan.links_to_free`: a
robot that vanished holding it, a helper left on a vanished leader), by
``WorldRequest(op="uncouple")`` to the simulator; the assignment's history says so.

**Energy.** A present, idle robot under ``--charge-below`` gets the fleet's own
dock task (``source = battery``: the nearest free station, reserved through
``dock/<id>/reserve``, charge to ``--charge-to``, undock, release); it is not
bid on meanwhile.

**Presence** (:mod:`fleet.presence`). A robot whose liveliness token goes, or
whose status falls ``--lost-after-s`` behind the other robots' (a hung agent),
or whose battery empties, has its task put back (queued, the history says why)
and re-auctioned; it is told to cancel the task when it comes back, then
rejoins. A queued task naming a robot that is gone fails after
``--named-wait-s``, naming it.

**Hulks** (:mod:`fleet.recovery`). A robot gone with its token, or with an empty
battery away from a dock, is a hulk: the fleet's own ``recover`` task sends a live
robot to dock to it (its drift matched), tow it onto a free dock and let go.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

from cobot import net, wire
from cobot.errors import UsageError
from cobot.service import Service, Shell, counters, serve
from fleet.answers import Answers, refuse
from fleet.auction import Auctioneer, Award, Note, summary
from fleet.availability import idle, roster_entry, rotor_fault, unavailable
from fleet.charging import ChargeParams
from fleet.execution import Execution, Executor, Phase, PutBack, StepFailed, robots_of, step_robot
from fleet.keepalive import Caretaker, KeepAlive, baseline, nearest_first
from fleet.ledger import Ledger, LedgerError
from fleet.link import FleetLink, Robots, ZenohLink, declare_inbox, reason_of
from fleet.options import FleetOptions, RobotInfo, Roster
from fleet.plan import Picture
from fleet.presence import Presence
from fleet.recovery import Recovery
from fleet.tasks import IN_FLIGHT, TERMINAL
from fleet.world_view import (
    MOTION_MAX_DT_S,
    MOTION_MIN_DT_S,
    ScenarioWorld,
    WorldView,
    body_from_info,
    picture_from_scenario,
)

HELP = "the fleet manager: task queries, auction, execution, battery care, SQLite ledger"
log = logging.getLogger("cobot.fleet")

#: Battery levels at which a robot's task in flight (any but a charge) goes back to the
#: queue so that it charges first (:func:`fleet.charging.energy_state`: the rest of the
#: task and the way to a dock no longer fit its battery).
PREEMPT = frozenset(("alarm", "stranded"))

#: How often the dispatcher looks at everything even when nothing woke it.
_POLL_S = 0.1
_MIN_TICK_S = 0.02

__all__ = [
    "MOTION_MAX_DT_S",
    "MOTION_MIN_DT_S",
    "Execution",
    "FleetLink",
    "FleetManager",
    "FleetOptions",
    "Phase",
    "PutBack",
    "RobotInfo",
    "Roster",
    "ScenarioWorld",
    "StepFailed",
    "body_from_info",
    "picture_from_scenario",
]


class FleetManager:
    """The fleet manager on ``session``: declares its queryable, subscriptions and
    token, and runs the dispatcher in :meth:`run` until ``stop`` is set.

    A thin wiring of its rooms: the :class:`~fleet.answers.Answers` to queries, the
    :class:`~fleet.world_view.WorldView`, the :class:`~fleet.auction.Auctioneer` and
    the :class:`~fleet.execution.Executor`,
    all talking through one :class:`~fleet.link.FleetLink`. It keeps the task
    states (the ledger), the roster, the cleanups and what is available.

    Parameters
    ----------
    session : an open Zenoh session (the caller closes it after :meth:`close`); None
        with a ``link``: nothing is declared (a test drives the manager in-process,
        feeding it with :meth:`robot_token`, :meth:`on_status`, :meth:`on_event`...).
    keys : the fleet's key expressions.
    ledger : the task ledger (restored; the manager reconciles its open tasks).
    world : the world as the scenario describes it (updated from the simulator's
        describe replies and the dock stations' status; crew positions from their
        paths at the robots' sim time).
    options : see :class:`FleetOptions`.
    clock : wall clock (Unix s) for timestamps.
    link : what it talks to robots, docks and the simulator through (default: a
        :class:`~fleet.link.ZenohLink` on ``session``).
    monotonic : the clock of the dispatcher's timing (grace, back-offs, retries; s).
    """

    def __init__(
        self,
        session: zenoh.Session | None,
        keys: wire.Keys,
        ledger: Ledger,
        world: ScenarioWorld,
        options: FleetOptions | None = None,
        stop: threading.Event | None = None,
        clock: Callable[[], float] = time.time,
        link: FleetLink | None = None,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        if session is None and link is None:
            raise ValueError("FleetManager: give a session or a link")
        self.session = session
        self.keys = keys
        self.ledger = ledger
        self.options = options or FleetOptions()
        self.stop = stop or threading.Event()
        self.clock = clock
        self.monotonic = monotonic
        self.drops = net.DropCounter(log)
        self.roster = Roster(tuple(sorted(world.facts.robots)))
        self._zenoh_link = ZenohLink(session, keys) if link is None and session else None
        self.link: FleetLink = link or self._zenoh_link  # type: ignore[assignment]
        self._mu = threading.RLock()  # task state changes, the executions
        self._wake = threading.Event()
        self.counters: dict[str, int] = dict.fromkeys(
            (
                "submitted", "duplicates", "rejected", "events", "auctions", "bids",
                "assigned", "requeued", "done", "failed", "cancelled", "charge_tasks",
                "resumed", "pairs", "uncoupled", "dock_already", "redirected", "detours",
            ),
            0,
        )  # fmt: skip
        o = self.options
        self.world = WorldView(world, self.link, self.roster, o.describe_every_s, monotonic)
        self.robots_link = Robots(self.link, o.request_timeout_s, o.reservation_s)
        self.auctioneer = Auctioneer(
            self.robots_link, self.world, o.bid_timeout_s, self.counters, clock
        )
        self.executor = Executor(
            self.robots_link, self.world, o, self._save, self.counters, monotonic
        )
        self._exec: dict[str, Execution] = {}
        # battery care, parking, the responsive wait, step limits (issue 11)
        # (no docks in the scenario: no plan, no parking; the floor still charges)
        params = ChargeParams(charge_to_soc=o.charge_to_soc)
        docks = bool(world.picture.docks)
        if o.policy == "baseline":
            keep = KeepAlive(world.scenario, params, baseline(o.charge_below_soc), park=False)
            self.auctioneer.rank = nearest_first(self.world)
        else:
            keep = KeepAlive(world.scenario, params, park=docks)
            self.executor.limits = keep if docks else None
            if docks:  # a bidder must afford the task and a dock after it
                self.auctioneer.afford = keep.afford
        self.caretaker = Caretaker(
            keep, self, monotonic, self.counters, o.charge_below_soc, o.charge_to_soc
        )
        # hulks (issue 17): the fleet's own recover tasks and their primitives
        self.recovery = Recovery(self, monotonic, self.counters)
        keep.on_stranded = self.recovery.note
        self.executor.SEND.update(self.recovery.handlers(self.executor))
        # (task, robot to tell to cancel it, dock to release, its owner): done by the dispatcher
        self._cleanup: list[tuple[str, str | None, str | None, str | None]] = []
        self.presence = Presence(self.roster, o.lost_after_s, o.named_wait_s, monotonic)
        self._notes: dict[str, str] = {}  # task -> why it is still queued
        self.answers = Answers(
            keys, ledger, self.world, self.counters, clock, self._notes, self._submitted,
            self.cancel, self.robots,
        )  # fmt: skip
        self._next_auction: dict[str, float] = {}
        self._battery_care_due = 0.0
        self._started_wall = monotonic()
        for t in ledger.list(IN_FLIGHT)[0]:
            ex = Execution.from_json(ledger.progress(t.task_id))
            ex.resumed = True
            self._exec[t.task_id] = ex
        # the token, the queryable, the subscriptions (in the order to undeclare)
        self._declared: list[Any] = []
        if session is not None:
            self._declared = declare_inbox(session, keys, self, self.drops)

    # ------------------------------------------------------------------ lifecycle

    def run(self) -> int:
        """The dispatcher loop until :attr:`stop` is set. Returns 0."""
        last = 0.0
        while not self.stop.is_set():
            self._wake.wait(_POLL_S)
            self._wake.clear()
            gap = time.monotonic() - last
            if gap < _MIN_TICK_S:
                time.sleep(_MIN_TICK_S - gap)
            last = time.monotonic()
            try:
                self.tick()
            except Exception as exc:  # a bug must not stop dispatching; it is counted
                self.drops.drop("dispatcher", f"tick failed: {exc!r}", exc)
        return 0

    def wake(self) -> None:
        self._wake.set()

    def close(self) -> None:
        for d in self._declared:
            net.undeclare(d)
        if self._zenoh_link is not None:
            self._zenoh_link.close()
        self._declared = []

    def stats(self) -> dict[str, object]:
        return {
            **self.counters,
            "tasks": len(self.ledger),
            "open": len(self.ledger.open_tasks()),
            "dropped": self.drops.total,
            "dropped_by_key": self.drops.counts(),
        }

    def picture(self) -> Picture:
        return self.world.picture()

    # ------------------------------------------------------------------ what the wire says

    def robot_token(self, robot_id: str, alive: bool) -> None:
        """A robot's liveliness token came or went."""
        self.presence.token(robot_id, alive)
        if self.roster.set_present(robot_id, alive):
            self._next_auction.clear()  # a robot came or went: auction the queue again
            self.wake()

    def dock_token(self, dock_id: str, alive: bool) -> None:
        """A dock station's liveliness token came or went."""
        with self._mu:
            self.world.dock_token(dock_id, alive)
        self.wake()

    def on_status(self, key: str, st: wire.Status) -> None:
        rid = st.robot_id  # the key's: net.guarded_keyed
        self.roster.set_status(rid, st, self.clock())
        self.world.robot_status(rid, st)
        self.wake()

    def on_dock_status(self, key: str, st: wire.DockStatus) -> None:
        did = st.dock_id  # the key's: net.guarded_keyed
        self.world.dock_status(did, st)
        self.wake()

    def on_event(self, key: str, ev: wire.Event) -> None:
        self.world.event(ev)
        self.wake()

    def on_clock(self, key: str, c: wire.Clock) -> None:
        self.world.clock(c.time_s)

    # ------------------------------------------------------------------ queries

    def on_query(self, key: str, msg: wire.Message) -> wire.Message:
        return self.answers.on_query(key, msg)

    def submit(self, req: wire.FleetSubmit) -> wire.FleetReply:
        """Validate, store (committed), publish, then acknowledge a submission."""
        return self.answers.submit(req)

    def _submitted(self, ev: wire.FleetEvent | None) -> None:
        self._publish(ev)
        self.wake()

    def cancel(self, task_id: str, reason: str) -> wire.FleetReply:
        """Cancel a task (committed before the reply); the robot is told by the dispatcher."""
        with self._mu:
            t = self.ledger.get(task_id)
            if t is None:
                return refuse(f"unknown task {task_id!r}")
            if t.state in TERMINAL:
                return wire.FleetReply(
                    ok=False, reason=f"task {task_id} is {t.state} already", task_id=task_id, task=t
                )
            t0 = t
            t = self._change(task_id, "cancelled", reason=reason)
            ex = self._exec.pop(task_id, None)
            for i, robot in enumerate(robots_of(t0, ex)):
                dock = None if ex is None or i else ex.dock_id
                self._cleanup.append((task_id, robot, dock, robot))
        self.wake()
        return wire.FleetReply(ok=True, task_id=task_id, task=t)

    def robots(self) -> wire.FleetRobots:
        entries = [
            roster_entry(
                self.roster.get(rid), self._task_of(rid), self._unavailable(rid, None), self.clock()
            )
            for rid in self.roster.ids()
        ]
        return wire.FleetRobots(robots=tuple(entries), time_s=self.clock())

    # ------------------------------------------------------------------ state changes

    def _publish(self, ev: wire.FleetEvent | None) -> None:
        if ev is None:
            return
        try:
            self.link.publish(ev)
            self.counters["events"] += 1
        except Exception as exc:
            log.warning("fleet event not published: %r", exc)

    def _change(
        self,
        task_id: str,
        state: str,
        *,
        reason: str = "",
        progress: Execution | dict[str, Any] | None = None,
        **kw: Any,
    ) -> wire.FleetTask:
        """Commit a state change, then publish it (caller holds ``_mu``). ``progress``:
        the execution, or what a queued task keeps (its earlier robots)."""
        t, ev = self.ledger.transition(
            task_id,
            state,
            self.clock(),
            reason=reason,
            sim_time_s=self.world.sim_time_s,
            progress=progress.to_json() if isinstance(progress, Execution) else progress,
            step=progress.label() if isinstance(progress, Execution) else None,
            **kw,
        )
        if state in TERMINAL or state == "queued":
            self._next_auction.clear()  # a robot may be free now: auction the queue at once
        if state in ("done", "failed", "cancelled"):
            self.counters[state] += 1
        elif state == "queued":
            self.counters["requeued"] += 1
        self._notes.pop(task_id, None)
        if state != "queued":
            self.presence.forget(task_id)
        self._publish(ev)
        log.info(
            "task %s %s%s%s",
            task_id,
            state,
            f" ({t.robot_id})" if t.robot_id else "",
            f": {reason}" if reason else "",
        )
        return t

    def execution_of(self, task_id: str) -> Execution | None:
        with self._mu:
            return self._exec.get(task_id)

    def submit_own(self, body: wire.FleetTaskBody, source: str) -> wire.FleetTask:
        """Store and publish one of the fleet's own tasks (a charge)."""
        with self._mu:
            t, _, ev = self.ledger.submit(
                body, self.clock(), None, source=source, sim_time_s=self.world.sim_time_s
            )
            self._publish(ev)
        self.wake()
        return t

    def robot_gone(self, robot_id: str) -> bool:
        """Gone (token, stale status) or stranded (empty away from a dock): no charge
        task, no parking move (a hulk is for recovery, not for battery care)."""
        return self.presence.why_gone(robot_id) is not None or self._stranded(robot_id)

    def is_orphan(self, robot_id: str) -> bool:
        """Back after vanishing, still to be told to drop its old tasks."""
        return self.presence.is_orphan(robot_id)

    def robot_idle(self, robot_id: str) -> bool:
        busy = self._task_of(robot_id) is not None or self.presence.is_orphan(robot_id)
        return idle(self.roster.get(robot_id), busy, robot_id in self.world.battery_empty)

    def task_of(self, robot_id: str) -> str | None:
        return self._task_of(robot_id)

    def _task_of(self, robot_id: str) -> str | None:
        """The in-flight task of a robot (the leader's or the helper's of a pair)."""
        with self._mu:
            items = list(self._exec.items())
        for tid, ex in items:
            if ex.helper == robot_id:
                return tid
            t = self.ledger.get(tid)
            if t is not None and t.robot_id == robot_id:
                return tid
        return None

    def _still(self, task_id: str) -> bool:
        t = self.ledger.get(task_id)
        return t is not None and t.state in IN_FLIGHT and task_id in self._exec

    def _save(self, task_id: str, ex: Execution, activated: bool = False) -> None:
        """Commit the progress; the first accepted primitive makes the task active."""
        with self._mu:
            if not self._still(task_id):
                return
            t = self.ledger.get(task_id)
            if activated and t is not None and t.state == "assigned":
                self._change(task_id, "active", reason=f"{ex.label()} accepted", progress=ex)
            else:
                self.ledger.set_progress(task_id, ex.to_json(), ex.label())

    def _finish(self, task_id: str, state: str, reason: str) -> None:
        """End a task in flight as failed (or cancelled); the robot is told to drop it."""
        with self._mu:
            t = self.ledger.get(task_id)
            ex = self._exec.pop(task_id, None)
            if t is None or t.state not in IN_FLIGHT:
                return
            self._change(task_id, state, reason=reason)
            for i, rid in enumerate(robots_of(t, ex)):
                dock = None if ex is None or i else ex.dock_id
                self._cleanup.append((task_id, rid, dock, rid))

    def redirect_charge(self, task_id: str, avoid_dock: str, reason: str) -> None:
        """A charge whose dock approach is blocked by something that does not move goes
        back to the queue with that dock avoided (:func:`fleet.auction.choose_dock`):
        its robot drops the dock goal, the reservation is released, and it is
        auctioned again at once (to the nearest other usable dock)."""
        t = self.ledger.get(task_id)
        if t is None or t.kind != "dock":
            return
        self.counters["redirected"] = self.counters.get("redirected", 0) + 1
        self._put_back(
            task_id, f"{avoid_dock} blocked ({reason}): another dock", keep={"avoid": [avoid_dock]}
        )
        self.wake()

    def detour(self, task_id: str, via_m: tuple[float, float, float], reason: str) -> None:
        """Re-plan the current leg of a task in flight round a blocker: a goto to
        ``via_m`` first, then the leg again (:meth:`fleet.execution.Executor.detour`)."""
        with self._mu:
            ex = self._exec.get(task_id)
            if ex is None or not self._still(task_id):
                return
            self.executor.detour(task_id, ex, via_m, reason)
        self.counters["detours"] = self.counters.get("detours", 0) + 1
        self.wake()

    def _put_back(
        self,
        task_id: str,
        reason: str,
        gone: Iterable[str] = (),
        keep: dict[str, Any] | None = None,
    ) -> None:
        """Back to the queue (re-auctioned). Robots that are ``gone`` are told to drop
        the task when they come back, the others now; its dock reservation is
        released. A transport keeps its robots (``previous_robots``) for the next
        attempt's look at what they left coupled; ``keep``: more to keep in its
        progress for the next auction (a charge's ``avoid``: docks found blocked)."""
        gone = set(gone)
        with self._mu:
            t = self.ledger.get(task_id)
            ex = self._exec.pop(task_id, None)
            if t is None or t.state not in IN_FLIGHT:
                return
            robots = robots_of(t, ex)
            kept = dict(keep or {})
            if t.kind == "transport":
                kept["previous_robots"] = robots
            self._change(task_id, "queued", reason=reason, progress=kept or None)
            self._next_auction.pop(task_id, None)
            for i, rid in enumerate(robots):
                if rid in gone:
                    self.presence.orphan(rid, task_id)
                dock = None if ex is None or i else ex.dock_id
                self._cleanup.append((task_id, None if rid in gone else rid, dock, rid))

    # ------------------------------------------------------------------ the dispatcher

    def tick(self) -> None:
        """One round: cleanups, the world, presence, executions, charging, auctions."""
        self._run_cleanups()
        self.world.refresh()
        grace = self.monotonic() - self._started_wall >= self.options.reconcile_grace_s
        for tid in list(self._exec):
            self._follow(tid, grace)
        if grace:
            self.recovery.tick()
            self._battery_care()
            # a task put back just now: its robots hear "drop it" before it is re-auctioned
            # (they may win it again, under the same task id)
            self._run_cleanups()
            self._auctions()

    def _run_cleanups(self) -> None:
        with self._mu:
            todo, self._cleanup = self._cleanup, []
            # back: it must not fly what it had
            todo += [(t, rid, None, None) for rid, t in self.presence.returned()]
        for task_id, robot, dock, owner in todo:
            if robot is not None and self.presence.why_gone(robot) is None:
                rep = self.robots_link.ask(robot, wire.TaskRequest(op="cancel", task_id=task_id))
                log.info(
                    "robot %s told to drop %s: %s",
                    robot,
                    task_id,
                    reason_of(rep) if not (isinstance(rep, wire.TaskReply) and rep.ok) else "ok",
                )
            if dock is not None and owner is not None:
                self.robots_link.dock(dock, "release", owner)

    # -- availability

    def _unavailable(self, robot_id: str, task: wire.FleetTask | None) -> str | None:
        """Why ``robot_id`` cannot be bid on for ``task`` (None: it can)."""
        hung = self.presence.why_gone(robot_id)
        if hung is not None and self.roster.get(robot_id).present:
            return hung
        return unavailable(
            self.roster.get(robot_id),
            task,
            now_s=self.clock(),
            options=self.options,
            busy_with=self._task_of(robot_id),
            orphan=self.presence.is_orphan(robot_id),
            battery_empty=robot_id in self.world.battery_empty,
            freed_at_s=self.auctioneer.freed_at.get(robot_id, -math.inf),
            picture=self.picture(),
            charge_task=lambda: self.open_charge_task(robot_id),
            energy=self.caretaker.keep.no_work(robot_id),
        )

    def stranded(self, robot_id: str) -> bool:
        """Its battery is empty and it is not on a dock (a hulk: :mod:`fleet.recovery`)."""
        return self._stranded(robot_id)

    def _stranded(self, robot_id: str) -> bool:
        """Its battery is empty and it is not on a dock: it cannot fly anywhere."""
        st = self.roster.get(robot_id).status
        docked = st is not None and st.mode in ("docked", "charging")
        return robot_id in self.world.battery_empty and not docked

    def _named_overdue(self, task_id: str, robot_id: str) -> str | None:
        return self.presence.named_overdue(task_id, robot_id, self._stranded(robot_id))

    def _rotor_fault(self, robot_id: str) -> str | None:
        st = self.roster.get(robot_id).status
        return None if st is None else rotor_fault(st)

    def open_charge_task(self, robot_id: str) -> str | None:
        for t in self.ledger.list(("queued", "assigned", "active"), kind="dock")[0]:
            if t.body.robot_id == robot_id:
                return t.task_id
        return None

    # -- charging

    def _battery_care(self) -> None:
        """The keep-alive (:class:`fleet.keepalive.Caretaker`): the operator's floor,
        battery care from the charging plan, parking, blocked reactions."""
        if self.monotonic() < self._battery_care_due:
            return
        self._battery_care_due = self.monotonic() + 1.0
        self.caretaker.tick()

    # -- auctions

    def _auctions(self) -> None:
        queued = self.ledger.list(("queued",))[0]
        order = sorted(queued, key=lambda t: (-t.body.priority, t.task_id))
        now = self.monotonic()
        for t in order:
            if self.stop.is_set():
                return
            if now < self._next_auction.get(t.task_id, 0.0):
                continue
            self._next_auction[t.task_id] = now + self.options.auction_retry_s
            self._auction(t)

    def _note(self, task_id: str, note: str) -> None:
        if self._notes.get(task_id) != note:
            log.info("task %s waits: %s", task_id, note)
        self._notes[task_id] = note[: wire.MAX_STR_LEN]

    def _auction(self, task: wire.FleetTask) -> None:
        """Auction one queued task (:class:`~fleet.auction.Auctioneer`) and commit
        its award."""
        self.counters["auctions"] += 1
        named = task.body.robot_id
        freed: list[str] = []
        if task.kind == "transport":
            got = self._free_payload(task)
            if got is None:
                return
            freed = got
            ids = self.roster.ids()  # a pair may be needed: the named robot and another
        elif task.kind == "recover":
            ids = self.recovery.candidates(task, self.roster.ids())
        else:
            ids = (named,) if named is not None else self.roster.ids()
        if named is not None and (overdue := self._named_overdue(task.task_id, named)):
            with self._mu:
                cur = self.ledger.get(task.task_id)
                if cur is not None and cur.state == "queued":
                    self._change(task.task_id, "failed", reason=overdue)
            return
        why: dict[str, str] = {}
        candidates = []
        for rid in ids:
            w = self._unavailable(rid, task)
            if w is None:
                candidates.append(rid)
            else:
                why[rid] = w
        if not candidates:
            self._note(task.task_id, "no robot available: " + summary(why))
            return
        avoid = ()
        if task.kind == "dock":
            avoid = tuple(str(d) for d in self.ledger.progress(task.task_id).get("avoid", ()))
        decision = self.auctioneer.auction(task, candidates, why, freed, avoid)
        if isinstance(decision, Note):
            self._note(task.task_id, decision.text)
        else:
            self._award(task.task_id, decision)

    def _free_payload(self, task: wire.FleetTask) -> list[str] | None:
        """What freeing a transport's payload did (None: the task waits, noted)."""
        tid = task.task_id
        prog = self.ledger.progress(tid)
        present = {r for r in self.roster.ids() if self.presence.why_gone(r) is None}
        busy = {r: t for r in present if (t := self._task_of(r)) is not None and t != tid}
        got = self.auctioneer.free_payload(task, prog, present, busy)
        if isinstance(got, Note):
            self._note(tid, got.text)
            return None
        if got.changed:
            with self._mu:
                cur = self.ledger.get(tid)
                if cur is not None and cur.state == "queued":
                    self.ledger.set_progress(tid, {**prog, "freed": got.done})
        return got.done

    def _award(self, task_id: str, award: Award) -> None:
        """Commit an award the robots accepted (unless the task was cancelled
        meanwhile: then they drop it), and start following it."""
        ex = Execution(award.steps, helper=award.helper)
        with self._mu:
            cur = self.ledger.get(task_id)
            if cur is None or cur.state != "queued":
                # cancelled while we asked: the robots drop it
                self._cleanup += [(task_id, r, None, None) for r in award.robots]
                return
            self._change(
                task_id, "assigned", robot_id=award.robots[0], reason=award.reason, progress=ex
            )
            self._exec[task_id] = ex
        self.counters["assigned"] += 1
        if award.helper is not None:
            self.counters["pairs"] += 1
        self._follow(task_id, True)

    # -- following a task

    def _follow(self, task_id: str, grace: bool) -> None:
        """Follow one task in flight: its robots' presence and battery, then its
        steps (:class:`~fleet.execution.Executor`), committing the outcome."""
        with self._mu:
            ex = self._exec.get(task_id)
            task = self.ledger.get(task_id)
        if ex is None or task is None:
            return
        if task.state not in IN_FLIGHT:
            self._exec.pop(task_id, None)
            return
        robots = robots_of(task, ex)
        gone = self.presence.gone(robots)
        if ex.resumed:
            if not grace:
                return
            if gone:
                why = f"after a restart: robot {', '.join(gone)} is not present"
                self._put_back(task_id, why, gone=gone)
                return
            ex.resumed = False
            self.counters["resumed"] += 1
            self.executor.resume(task, ex, self.roster.get(step_robot(task, ex)).status)
        if gone:
            reason = "; ".join(f"robot {r} vanished ({w})" for r, w in gone.items())
            note = self.world.payload_note(task.kind, task.body.payload_id, gone)
            self._put_back(task_id, reason + note, gone=gone)
            return
        crippled = {r: w for r in robots if (w := self._rotor_fault(r)) is not None}
        if crippled and task.kind != "dock":
            reason = "; ".join(f"robot {r}: {w}" for r, w in crippled.items())
            note = self.world.payload_note(task.kind, task.body.payload_id, list(crippled))
            self._put_back(task_id, reason + note)
            return
        empty = [r for r in robots if r in self.world.battery_empty]
        if empty and task.kind != "dock":
            reason = f"robot {', '.join(empty)} battery empty"
            note = self.world.payload_note(task.kind, task.body.payload_id, empty)
            self._put_back(task_id, reason + note)
            return
        if task.kind != "dock":
            low = {r: lv for r in robots if (lv := self.caretaker.keep.level(r)) in PREEMPT}
            if low and self.options.policy == "fleet":
                # it would not reach a dock after the rest of this task: charge first
                reason = "; ".join(
                    f"robot {r} must charge first (battery {v})" for r, v in low.items()
                )
                note = self.world.payload_note(task.kind, task.body.payload_id, list(low))
                self.counters["preempted"] = self.counters.get("preempted", 0) + 1
                self._put_back(task_id, reason + note)
                return
        if self.monotonic() < ex.next_try_wall_s:
            return
        self._run_steps(task, ex)

    def _run_steps(self, task: wire.FleetTask, ex: Execution) -> None:
        task_id = task.task_id
        try:
            for _ in range(len(ex.steps) + 1):  # several quick steps may pass in one round
                before = (ex.index, ex.phase)
                self.executor.step(task, ex, self.roster.get(step_robot(task, ex)).status)
                if ex.step is None:
                    with self._mu:
                        if self._still(task_id):
                            self._change(task_id, "done", reason="all steps done", progress=ex)
                            self._exec.pop(task_id, None)
                    return
                if (ex.index, ex.phase) == before:
                    return
                task = self.ledger.get(task_id) or task
        except StepFailed as exc:
            self._finish(task_id, "failed", str(exc))
        except PutBack as exc:
            self._put_back(task_id, str(exc))


# ---------------------------------------------------------------------------
# The command
# ---------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = FleetOptions()
    parser.add_argument(
        "--world",
        required=True,
        metavar="SCENARIO",
        help="scenario file: the module, robots, payloads and docks",
    )
    parser.add_argument(
        "--db",
        required=True,
        metavar="FILE",
        help="the task ledger (SQLite, created if missing; restored if present)",
    )
    parser.add_argument(
        "--charge-below",
        type=float,
        default=d.charge_below_soc,
        metavar="SOC",
        help=f"send robots under this state of charge to a dock (default {d.charge_below_soc:g})",
    )
    parser.add_argument(
        "--charge-to",
        type=float,
        default=d.charge_to_soc,
        metavar="SOC",
        help=f"charge them to this state of charge (default {d.charge_to_soc:g})",
    )
    parser.add_argument(
        "--bid-timeout-s",
        type=float,
        default=d.bid_timeout_s,
        metavar="S",
        help=f"longest wait for bids (default {d.bid_timeout_s:g})",
    )
    parser.add_argument(
        "--request-timeout-s",
        type=float,
        default=d.request_timeout_s,
        metavar="S",
        help=f"longest wait for a robot's or dock's answer (default {d.request_timeout_s:g})",
    )
    parser.add_argument(
        "--reconcile-grace-s",
        type=float,
        default=d.reconcile_grace_s,
        metavar="S",
        help="after a start, time given to robots to show up before in-flight "
        f"tasks are judged (default {d.reconcile_grace_s:g})",
    )
    parser.add_argument(
        "--status-stale-s",
        type=float,
        default=d.status_stale_s,
        metavar="S",
        help=f"robots with an older status are not bid on (default {d.status_stale_s:g})",
    )
    parser.add_argument(
        "--lost-after-s",
        type=float,
        default=d.lost_after_s,
        metavar="S",
        help="a robot whose status is this much older than the newest robot's is gone "
        f"(hung): its tasks are put back (default {d.lost_after_s:g}; set the Zenoh "
        "lease to match)",
    )
    parser.add_argument(
        "--named-wait-s",
        type=float,
        default=d.named_wait_s,
        metavar="S",
        help="a task naming a robot that is gone fails after this long "
        f"(default {d.named_wait_s:g})",
    )
    parser.add_argument(
        "--policy",
        choices=("fleet", "baseline"),
        default=d.policy,
        help="allocation and charging: the fleet's own, or the simple baseline (nearest "
        f"idle robot, charge below --charge-below; default {d.policy})",
    )
    parser.add_argument(
        "--queueing",
        action="store_true",
        help="bid on busy robots too (their bids count their queue)",
    )
    net.add_net_arguments(parser)


def options_from_args(args: argparse.Namespace) -> FleetOptions:
    return FleetOptions(
        charge_below_soc=args.charge_below,
        charge_to_soc=args.charge_to,
        bid_timeout_s=args.bid_timeout_s,
        request_timeout_s=args.request_timeout_s,
        reconcile_grace_s=args.reconcile_grace_s,
        status_stale_s=args.status_stale_s,
        lost_after_s=args.lost_after_s,
        named_wait_s=args.named_wait_s,
        queueing=bool(args.queueing),
        policy=args.policy,
    )


def _say(text: str) -> None:
    sys.stdout.write(f"cobot fleet: {text}\n")
    sys.stdout.flush()


def run(args: argparse.Namespace) -> int:
    options = options_from_args(args)
    world = picture_from_scenario(args.world)
    netcfg = net.net_config_from_args(args)
    keys = net.keys_from_args(args)
    try:
        ledger = Ledger(args.db)
    except LedgerError as exc:
        raise UsageError(f"--db: {exc}") from None

    def build(shell: Shell) -> Service:
        assert shell.session is not None
        manager = FleetManager(shell.session, keys, ledger, world, options, shell.stop)
        shell.stack.callback(manager.close)
        open_ = ledger.open_tasks()
        flying = sum(t.state in IN_FLIGHT for t in open_)
        return Service(
            ready=f"{len(ledger)} tasks in {args.db} ({len(open_) - flying} queued, "
            f"{flying} in flight), {len(world.facts.robots)} robots, "
            f"{len(world.picture.docks)} docks, {len(world.crew)} crew "
            f"in the scenario, key root {keys.root}, {netcfg.describe()}",
            run=manager.run,
            stopped=counters(manager.stats),
        )

    try:
        return serve("cobot fleet", build, netcfg)
    finally:
        ledger.close()
