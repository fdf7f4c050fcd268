"""Hulks and their recovery (issue 17): the fleet's own ``recover`` tasks.

A **hulk** is a robot of the world that cannot fly itself: its agent is gone
(:mod:`fleet.presence`: its token went: killed, or hung past the Zenoh lease,
which the launcher sets to ``lost_after_s``; a status that only falls behind
while the token stays is not enough) or its battery is empty away from a dock
(the keep-alive's ``stranded``). The simulator keeps it as a body with its motors off:
it drifts at the velocity it had. Robots never seen (no status yet) are not
hulks, nor is a robot whose stack holds a dock (it is safe on a dock); without a
simulator's describe (no bodies known) there are none.

While a hulk exists the :class:`Recovery` describes the world at least every
``refresh_every_s`` (where it is, its mass, its free ports), puts the hulks and
the docks whose approach one reaches into in the picture
(:meth:`fleet.world_view.WorldView.set_hulks`: :func:`fleet.plan.nearest_dock`
sends nobody to a blocked dock) and hands their positions to the keep-alive's
parking (no spot next to a hulk). The agents' safety filters keep clear of it
already: a neighbour whose token went stays an obstacle at its last state, moved
on at constant velocity.

For each hulk without an open one, once it has been a hulk for
:data:`CONFIRM_S` and while a dock station is alive, it submits a ``recover``
task (``source = recovery``, priority :data:`RECOVER_PRIORITY`: client work and
charges first), auctioned to the live robots with free ports. Its primitives
(:func:`fleet.plan.steps_for`), the handlers of the ones of its own in
:meth:`Recovery.handlers` (the executor's ``SEND`` table):

``hulk_arm``
    the world arms the hulk's free ports (``WorldRequest(op="arm")``: its passive
    latches; a hulk whose agent still answers arms its own on request);
``hulk_reserve``
    the dock nearest the hulk that the robot may use, reserved for the robot;
``dock``
    the robot docks to the hulk's nearest free port (its agent matches the
    drifting hulk's velocity first: :mod:`robot_agent.docking`); the stack it
    leads includes the hulk's mass and inertia, none of its rotors;
``tow``
    the robot flies the stack onto the dock by the hulk's other free port (a
    ``dock`` with ``port_of`` = the hulk);
``undock``
    the robot lets go of the hulk, which stays on the dock and charges there;
``release``
    the robot's reservation ends (the dock is occupied by the hulk).

An agent started again for the hulk's robot comes up coupled to the dock
(anchored: motors off, mode ``charging``); once its battery reaches the fleet's
``charge_to_soc`` the recovery gives it an ``undock`` task of its own (``source
= recovery``), and it rejoins the fleet. A failed recovery is tried again after
:data:`RETRY_AFTER_S`; a queued one whose hulk is back (its agent answers, or it
is on a dock) is cancelled.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import Any, Protocol

from cobot import net, wire
from fleet import plan
from fleet.execution import Executor, Phase, Retry, StepFailed, _Turn
from fleet.link import reason_of
from fleet.parking import approach_volumes
from fleet.tasks import NEAREST

log = logging.getLogger("cobot.fleet")

#: The task source of the fleet's recoveries (a charge's is ``battery``).
SOURCE = "recovery"
#: Auctioned after client tasks of the same priority submitted before it (the task a
#: lost robot had, put back, goes first) and after charges (500, alarms 1000).
RECOVER_PRIORITY = 0
#: A robot must stay a hulk this long (wall s) before its recovery is submitted: a
#: hung agent that answers again within it is no hulk to tow.
CONFIRM_S = 5.0
#: After a recovery ended failed or cancelled, wall s before the next one of that hulk.
RETRY_AFTER_S = 20.0
OPEN = ("queued", "assigned", "active")


@dataclass(frozen=True)
class Hulk:
    """A robot that cannot fly itself: why, where (last described), its mass and its
    free ports (for the recovering robot and for the dock)."""

    robot_id: str
    why: str
    position_m: plan.Vec3
    mass_kg: float
    free_ports: tuple[str, ...]


def free_ports(picture: plan.Picture, body_id: str) -> tuple[str, ...]:
    """Ports of ``body_id`` in no link of the coupling graph (sorted)."""
    b = picture.bodies.get(body_id)
    if b is None:
        return ()
    busy = {ln.port_a for ln in picture.links if ln.body_a == body_id}
    busy |= {ln.port_b for ln in picture.links if ln.body_b == body_id}
    return tuple(sorted(p.name for p in b.ports if p.name not in busy))


def nearest_free_port(picture: plan.Picture, body_id: str, from_m: plan.Vec3) -> str | None:
    """The free port of ``body_id`` nearest to ``from_m`` (ties by name), or None."""
    b = picture.bodies.get(body_id)
    if b is None:
        return None
    best: tuple[float, str] | None = None
    for name in free_ports(picture, body_id):
        port = b.port(name)
        if port is None:
            continue
        p, _ = plan.port_in_world(b, port)
        key = (float(math.dist(tuple(p), from_m)), name)
        best = key if best is None or key < best else best
    return None if best is None else best[1]


def blocked_docks(picture: plan.Picture, hulks: Mapping[str, Hulk]) -> frozenset[str]:
    """The docks whose approach a hulk's envelope reaches into."""
    out = set()
    for a in approach_volumes(picture.docks.values()):
        for h in hulks.values():
            env = plan.robot_margin_m(picture.robot(h.robot_id))
            if a.intrudes(h.position_m, env):
                out.add(a.dock_id)
    return frozenset(out)


class RecoveryHost(Protocol):
    """What the recovery needs of the manager."""

    roster: Any
    presence: Any
    world: Any  # fleet.world_view.WorldView
    ledger: Any
    caretaker: Any
    options: Any  # fleet.options.FleetOptions

    def task_of(self, robot_id: str) -> str | None: ...

    def submit_own(self, body: wire.FleetTaskBody, source: str) -> wire.FleetTask: ...

    def cancel(self, task_id: str, reason: str) -> wire.FleetReply: ...

    def stranded(self, robot_id: str) -> bool: ...


class Recovery:
    """The fleet's hulks and their ``recover`` tasks (see the module docstring).

    Parameters
    ----------
    host : the manager.
    monotonic : the clock of the refreshes and retries (s).
    counters : the manager's counters (``recover_tasks`` is counted here).
    refresh_every_s : the world is described at least this often while a hulk exists.
    """

    def __init__(
        self,
        host: RecoveryHost,
        monotonic: Callable[[], float],
        counters: dict[str, int],
        refresh_every_s: float = 0.5,
    ) -> None:
        self.host = host
        self.monotonic = monotonic
        self.counters = counters
        counters.setdefault("recover_tasks", 0)
        self.refresh_every_s = refresh_every_s
        self._refresh_due = 0.0
        self._retry_at: dict[str, float] = {}  # hulk -> no new recovery before (monotonic)
        self._known: dict[str, Hulk] = {}
        self._undocked: set[str] = set()  # recovered robots given their undock task
        self._since: dict[str, float] = {}  # hulk -> since when (monotonic)

    # -- which robots are hulks

    def hulks(self) -> dict[str, Hulk]:
        """The hulks now, by robot id."""
        h = self.host
        pic = h.world.picture()
        out: dict[str, Hulk] = {}
        if not pic.links_known:
            return out  # no simulator described the world: no body known to tow
        for rid in h.roster.ids():
            if h.roster.get(rid).status is None:
                continue  # never had an agent: not a robot that died
            # gone *and* its token gone: killed, or hung past the lease (which the
            # launcher sets to the bound); a stale status alone may be a slow publisher
            why = h.presence.why_gone(rid) if not h.roster.get(rid).present else None
            if why is None and h.stranded(rid):
                why = "battery empty away from a dock"
            b = pic.bodies.get(rid)
            if why is None or b is None or b.kind != "robot":
                continue
            if any(c in pic.docks for c in pic.component(rid)):
                continue  # on a dock: safe (recovered, or it died there)
            mass = b.mass_kg if b.mass_kg is not None else plan.vehicle_of(b).mass.mass_kg
            out[rid] = Hulk(rid, why, b.position_m, mass, free_ports(pic, rid))
        return out

    def note(self, state: object) -> None:
        """The keep-alive's ``on_stranded`` hook: a robot's battery cannot take it to a
        dock (the next :meth:`tick` starts its recovery once it is a hulk)."""
        rid = getattr(state, "robot_id", state)
        log.warning("robot %s stranded: %s: a hulk to recover", rid, getattr(state, "reason", ""))
        self._refresh_due = 0.0

    # -- each round

    def tick(self) -> None:
        """Refresh the world while a hulk exists, keep the picture's hulks and the
        parking's obstacles, and give each hulk a recovery task."""
        h = self.host
        hulks = self.hulks()
        now = self.monotonic()
        if hulks and now >= self._refresh_due:
            self._refresh_due = now + self.refresh_every_s
            h.world.refresh(force=True)
            hulks = self.hulks()
        for rid in hulks.keys() - self._known.keys():
            hk = hulks[rid]
            log.warning(
                "robot %s is a hulk (%s) at (%.2f, %.2f, %.2f), %.1f kg, free ports %s",
                rid, hk.why, *hk.position_m, hk.mass_kg, ", ".join(hk.free_ports) or "none",
            )  # fmt: skip
        self._known = hulks
        pic = h.world.picture()
        h.world.set_hulks(frozenset(hulks), blocked_docks(pic, hulks))
        h.caretaker.keep.obstacles_m = {r: k.position_m for r, k in hulks.items()}
        self._tasks(hulks, now)
        self._rejoin()

    def _rejoin(self) -> None:
        """A recovered robot whose agent is back, docked and charged to the fleet's
        ``charge_to_soc``, with nothing else to do: its undock task (once)."""
        h = self.host
        done = {t.body.target_id for t in h.ledger.list(("done",), kind="recover")[0]}
        for rid in sorted(r for r in done - self._undocked if r is not None):
            info = h.roster.get(rid)
            st = info.status
            if not info.present or st is None or st.mode not in ("docked", "charging"):
                continue
            if st.battery_soc is None or st.battery_soc < h.options.charge_to_soc:
                continue
            if h.task_of(rid) is not None or h.presence.is_orphan(rid):
                continue
            self._undocked.add(rid)
            t = h.submit_own(wire.FleetTaskBody(kind="undock", robot_id=rid), SOURCE)
            log.info(
                "robot %s recovered and charged (%.2f): undock task %s",
                rid,
                st.battery_soc,
                t.task_id,
            )

    def _tasks(self, hulks: Mapping[str, Hulk], now: float) -> None:
        h = self.host
        open_by: dict[str, wire.FleetTask] = {}
        for t in h.ledger.list(OPEN, kind="recover")[0]:
            if t.body.target_id is not None:
                open_by[t.body.target_id] = t
        for rid, t in open_by.items():
            if rid not in hulks and t.state == "queued":
                h.cancel(t.task_id, f"robot {rid} is no hulk any more (back, or on a dock)")
                self._retry_at[rid] = now
        self._since = {r: self._since.get(r, now) for r in hulks}
        docks = any(d.alive for d in h.world.picture().docks.values())
        for rid in sorted(hulks):
            if rid in open_by or now < self._retry_at.get(rid, -math.inf):
                continue
            if not docks or now - self._since[rid] < CONFIRM_S:
                continue  # nowhere to tow it (yet), or not a hulk for long enough
            self._retry_at[rid] = now + RETRY_AFTER_S
            body = wire.FleetTaskBody(
                kind="recover", target_id=rid, dock_id=NEAREST, priority=RECOVER_PRIORITY
            )
            t = h.submit_own(body, SOURCE)
            self.counters["recover_tasks"] += 1
            log.info("robot %s (%s): recovery task %s", rid, hulks[rid].why, t.task_id)

    def candidates(self, task: wire.FleetTask, ids: tuple[str, ...]) -> tuple[str, ...]:
        """Who may bid on a recovery: every robot but the hulk; when the hulk's agent
        still answers (an empty battery), only lower ids (the agents elect the lowest
        live id of a stack to fly it, and the hulk's rotors push nothing)."""
        hulk = task.body.target_id
        present = hulk is not None and self.host.presence.why_gone(hulk) is None
        return tuple(r for r in ids if r != hulk and not (present and r > (hulk or "")))

    # -- the executor's handlers of the recovery's own primitives

    def handlers(self, ex: Executor) -> dict[str, Callable[[_Turn], None]]:
        """``hulk_arm``, ``hulk_reserve``, ``tow`` for the executor's ``SEND`` table."""

        def hulk_arm(t: _Turn) -> None:
            hulk = t.step.target_id or ""
            req = wire.WorldRequest(op="arm", body_id=hulk, requester="fleet")
            try:
                rep = ex.world.link.world(req, 2.0)
            except (net.NoReplyError, net.RemoteError, wire.WireError) as exc:
                raise Retry(f"arm {hulk}: {exc}") from None
            if not rep.ok and "has an agent" not in rep.reason:
                raise StepFailed(f"{t.ex.label()}: {rep.reason}")
            # (an agent that answers arms its own ports when asked: the dock step asks it)
            log.info("task %s: %s: %s", t.tid, t.ex.label(), rep.reason or "ports armed")
            t.next_step()

        def hulk_reserve(t: _Turn) -> None:
            hulk = t.task.body.target_id or ""
            pic = ex.world.picture()
            d = t.step.target_id
            if d in (None, NEAREST):
                where = pic.robot(hulk).position_m
                # the docks other hulks block (this one may be towed to one it blocks)
                others = pic.blocked_docks - self._blocked_by(pic, hulk)
                near = plan.nearest_dock(replace(pic, blocked_docks=others), t.rid, where)
                d = None if near is None else near.dock_id
            if d is None:
                raise Retry("no free dock")
            rep = ex.robots.dock(d, "reserve", t.rid)
            if not (isinstance(rep, wire.DockReply) and rep.ok):
                raise Retry(f"reserve {d}: {reason_of(rep)}")
            t.ex.dock_id, t.ex.reserved_at_s = d, t.sim_now
            t.next_step()

        def tow(t: _Turn) -> None:
            hulk = t.step.target_id or ""
            dock = t.ex.dock_id
            if dock is None:
                raise StepFailed(f"{t.ex.label()}: no dock reserved")
            pic = ex.world.now(f"the hulk {hulk}'s free ports")
            if pic.linked(hulk, dock):
                t.next_step()  # docked already (e.g. re-sent after a restart)
                return
            d = pic.docks.get(dock)
            to = pic.robot(hulk).position_m if d is None else d.port_position_m
            port = nearest_free_port(pic, hulk, to)
            if port is None:
                raise StepFailed(f"{t.ex.label()}: {hulk} has no free port for {dock}")
            if self.host.presence.why_gone(hulk) is None:  # its agent answers: it arms
                arm = wire.TaskRequest(op="arm", port=port, armed=True, target_id=t.rid)
                ex.robots.ask(hulk, arm)
            req = wire.TaskRequest(
                op="dock",
                task_id=t.tid,
                target_id=dock,
                target_port="dock",
                port=port,
                port_of=hulk,
            )
            rep = ex.goal_reply(t.rid, req, t.ex.label())
            t.sent(rep, Phase.WAIT)

        return {"hulk_arm": hulk_arm, "hulk_reserve": hulk_reserve, "tow": tow}

    def _blocked_by(self, pic: plan.Picture, hulk: str) -> frozenset[str]:
        """The docks the hulk ``hulk`` itself blocks (it may be towed there)."""
        k = self._known.get(hulk)
        return frozenset() if k is None else blocked_docks(pic, {hulk: k})
