"""The auction of one queued task: solo bids, or pairs for a payload that needs
two robots; freeing a transport's payload from where things are; choosing docks.

The :class:`Auctioneer` is given what it talks to (:class:`~fleet.link.Robots`),
the :class:`~fleet.world_view.WorldView` and the options. It returns decisions:
an :class:`Award` once the winner (or both robots of a pair) accepted the
assignment, which the manager commits, or a :class:`Note` saying why the task
still waits.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from cobot import net, wire
from fleet import plan
from fleet.link import Robots, reason_of
from fleet.plan import BodyState, Picture, Step
from fleet.tasks import NEAREST
from fleet.world_view import WorldView

log = logging.getLogger("cobot.fleet")


@dataclass(frozen=True)
class Award:
    """The task goes to ``robots`` (the first is its robot, a pair's leader), who
    accepted it; they fly ``steps`` (``helper``: a pair's second robot)."""

    robots: tuple[str, ...]
    steps: list[Step]
    reason: str
    helper: str | None = None


@dataclass(frozen=True)
class Note:
    """The task waits; why."""

    text: str


@dataclass(frozen=True)
class Freed:
    """What freeing a payload did (``done``, kept in the task's progress), and
    whether that progress changed (``links``: something was uncoupled now)."""

    done: list[str]
    changed: bool


def summary(why: Mapping[str, str]) -> str:
    return "; ".join(f"{r}: {w}" for r, w in sorted(why.items()))


def choose_dock(
    body: wire.FleetTaskBody, robot_id: str, pic: Picture, avoid: Collection[str] = ()
) -> str | None:
    """The station a dock task of ``robot_id`` goes to: the named one if usable, else
    the nearest free one with a live station (None: none). A charge for a robot that
    sits in a usable dock's chain already (its agent restarted there) is done in
    place, whatever dock it named. ``avoid``: docks whose approach was found blocked
    by something that does not move; the nearest other usable dock is taken instead
    (an avoided one only when no other is usable). Never one whose approach a hulk
    blocks (:mod:`fleet.recovery`)."""
    if body.charge_to_soc is not None:
        here = [d for d in pic.docks.values() if robot_id in d.occupants]
        if here and plan.dock_usable(here[0], robot_id):
            return here[0].dock_id
    if body.dock_id not in (None, NEAREST) and body.dock_id not in avoid:
        d = pic.docks.get(body.dock_id or "")
        ok = d is not None and plan.dock_usable(d, robot_id) and d.dock_id not in pic.blocked_docks
        return body.dock_id if ok else None
    at = np.asarray(pic.robot(robot_id).position_m)
    usable = sorted(
        (
            d
            for d in pic.docks.values()
            if plan.dock_usable(d, robot_id) and d.dock_id not in pic.blocked_docks
        ),
        key=lambda d: (
            d.dock_id in avoid,
            float(np.linalg.norm(np.asarray(d.port_position_m) - at)),
            d.dock_id,
        ),
    )
    return usable[0].dock_id if usable else None


def _by_cost(_task: wire.FleetTask, _spec: wire.TaskSpec, robot_id: str, cost: float) -> Any:
    return (cost, robot_id)


class Auctioneer:
    """Auctions tasks to robots (see the module's docstring).

    Parameters
    ----------
    robots : the requests to robots (bids, assignments, cancels).
    world : the world view (the picture, the simulator's uncouple, dead robots).
    bid_timeout_s : longest wait for the bids of one auction (wall s).
    counters : the manager's counters (``bids`` and ``uncoupled`` are counted here).
    clock : wall clock (s) of :attr:`freed_at`.
    """

    def __init__(
        self,
        robots: Robots,
        world: WorldView,
        bid_timeout_s: float,
        counters: dict[str, int],
        clock: Callable[[], float],
    ) -> None:
        self.robots = robots
        self.world = world
        self.bid_timeout_s = bid_timeout_s
        self.counters = counters
        self.clock = clock
        self.freed_at: dict[str, float] = {}  # robot -> when the fleet uncoupled it (wall)
        #: the order accepting bids are tried in (default: the lowest cost, ties by id)
        self.rank: Callable[[wire.FleetTask, wire.TaskSpec, str, float], Any] = _by_cost
        #: why a bidder cannot afford the task and a dock after it (None: it can;
        #: :meth:`fleet.keepalive.KeepAlive.afford`); None: no such check
        self.afford: Callable[[wire.FleetTask, wire.TaskSpec, str], str | None] | None = None

    # -- freeing a payload

    def free_payload(
        self,
        task: wire.FleetTask,
        progress: dict[str, Any],
        present: set[str],
        busy: dict[str, str],
    ) -> Freed | Note:
        """Free a transport's payload from where things are before it is auctioned
        (:func:`fleet.plan.links_to_free`): ``WorldRequest(op="uncouple")`` per link.

        ``progress`` is the task's stored progress, ``present`` the robots present,
        ``busy`` the other tasks' robots. Returns what was done (to keep in the task's
        progress, so that the assignment's history says it even after a restart), or
        a :class:`Note` when the task must wait.
        """
        tid = task.task_id
        pid = task.body.payload_id or ""
        done = [str(x) for x in progress.get("freed", [])]
        fresh = self.world.refresh(force=True)
        pic = self.world.picture()
        if not fresh and self.world.sim_known():
            return Note("waiting for the simulator to describe the couplings")
        if not pic.links_known:
            return Freed(done, False)  # no simulator described the couplings: nothing to free
        empty = self.world.battery_empty
        dead = {
            b
            for b, st in pic.bodies.items()
            if st.kind == "robot" and (b not in present or b in empty)
        }
        links, wait = plan.links_to_free(pid, pic, dead, progress.get("previous_robots", ()), busy)
        if wait is not None:
            return Note(wait)
        for ln in links:
            a, b = ln.body_a, ln.body_b
            if pid in (a, b):
                body, other = pid, (b if a == pid else a)
            else:
                body, other = (a, b) if a in dead else (b, a)
            failed = self._uncouple(body, other)
            if failed is not None:
                return Note(f"{body} is coupled to {other}: {failed}")
            gone = [x for x in (body, other) if x in dead]
            what = f"{' and '.join(gone)} gone" if gone else f"{other} not flying it"
            done.append(f"uncoupled {body} from {other} ({what})")
            for x in (body, other):
                self.freed_at[x] = self.clock()
            self.counters["uncoupled"] += 1
            log.info("task %s: uncoupled %s from %s (%s)", tid, body, other, what)
        if links:
            self.world.refresh(force=True)
        return Freed(done, bool(links))

    def _uncouple(self, body: str, other: str) -> str | None:
        """Ask the simulator to uncouple; None when done (or not coupled), else why not."""
        req = wire.WorldRequest(
            op="uncouple",
            body_id=body,
            other_id=other,
            separation_m_s=plan.FREE_SEPARATION_M_S,
            requester="fleet",
        )
        try:
            rep = self.world.link.world(req, 1.0)
        except (net.NoReplyError, net.RemoteError, wire.WireError) as exc:
            return f"uncouple: {exc}"
        if not rep.ok and "not coupled" not in rep.reason:
            return rep.reason
        return None

    # -- the auction

    def auction(
        self,
        task: wire.FleetTask,
        candidates: list[str],
        why: dict[str, str],
        freed: list[str],
        avoid: Collection[str] = (),
    ) -> Award | Note:
        """Auction ``task`` among ``candidates`` (available robots; ``why`` says why
        the others are not, and gets what the auction learns). ``freed``: what was
        uncoupled for it (said in the assignment's reason); ``avoid``: a charge's
        docks found blocked (:func:`choose_dock`)."""
        named = task.body.robot_id
        pic = self.world.picture()
        prefix = ""
        if freed:
            prefix = "re-planned from where things are: " + "; ".join(freed) + "; "
        if task.kind == "transport":
            pay = pic.bodies.get(task.body.payload_id or "")
            solo: list[str] = []
            check = None
            for rid in candidates:
                c = (
                    plan.carry_check([plan.vehicle_of(pic.robot(rid))], pay, self.world.rule)
                    if pay is not None
                    else None
                )
                if c is None or c.robots == 1:
                    solo.append(rid)
                else:
                    check = c
            if named is not None:
                solo = [r for r in solo if r == named]
            if not solo and check is not None and pay is not None:
                return self.auction_pair(task, candidates, why, pic, pay, check, prefix)
            if not solo:
                return Note("no robot available: " + summary(why))
            for rid in candidates:
                if rid not in solo and rid not in why:
                    why[rid] = "not named" if named is not None else "cannot carry it alone"
            candidates = solo
        docks: dict[str, str | None] = {}
        if task.kind == "dock":
            for rid in list(candidates):
                d = choose_dock(task.body, rid, pic, avoid)
                if d is None:
                    candidates.remove(rid)
                    why[rid] = "no free dock with a live station"
                docks[rid] = d
            if not candidates:
                return Note(summary(why))
        return self._solo(task, candidates, why, pic, docks, prefix)

    def _solo(
        self,
        task: wire.FleetTask,
        candidates: list[str],
        why: dict[str, str],
        pic: Picture,
        docks: dict[str, str | None],
        prefix: str,
    ) -> Award | Note:
        """Every candidate bids on its route at once; the lowest cost that accepts wins."""
        specs = {
            r: plan.route_for(task.body, task.task_id, pic, r, docks.get(r)) for r in candidates
        }
        replies = self.robots.ask_all(
            {r: wire.TaskRequest(op="bid", task_id=task.task_id, task=s) for r, s in specs.items()},
            self.bid_timeout_s,
        )
        bids = []
        notes: dict[str, str] = {}  # what a bid said of itself (a stack's: its stack)
        for rid in candidates:
            rep = replies.get(rid)
            if isinstance(rep, wire.TaskReply) and rep.ok and rep.cost is not None:
                poor = None if self.afford is None else self.afford(task, specs[rid], rid)
                if poor is not None:
                    why[rid] = poor
                    continue
                bids.append((rep.cost, rid))
                if rep.reason:
                    notes[rid] = rep.reason
            else:
                why[rid] = "declined: " + reason_of(rep)
        self.counters["bids"] += len(bids)
        bids.sort(key=lambda b: self.rank(task, specs[b[1]], b[1], b[0]))
        for cost, rid in bids:
            rep = self.robots.ask(
                rid, wire.TaskRequest(op="assign", task_id=task.task_id, task=specs[rid])
            )
            if not (isinstance(rep, wire.TaskReply) and rep.ok):
                why[rid] = "assign refused: " + reason_of(rep)
                continue
            others = ", ".join(f"{r} {c:.1f} s" for c, r in bids if r != rid)
            why.pop(rid, None)
            reason = (
                prefix
                + f"bid {cost:.1f} s"
                + (f" [{notes[rid]}]" if rid in notes else "")
                + (f" (also {others})" if others else "")
                + (f"; {summary(why)}" if why else "")
            )
            return Award((rid,), plan.steps_for(task.body, docks.get(rid)), reason)
        return Note("no bid: " + summary(why))

    def auction_pair(
        self,
        task: wire.FleetTask,
        candidates: list[str],
        why: dict[str, str],
        pic: Picture,
        pay: BodyState,
        check: plan.CarryCheck,
        prefix: str,
    ) -> Award | Note:
        """Auction a transport to two robots (the lower id leads): every pair of
        candidates whose carrier reaches the rule bids (both robots, on their parts:
        :func:`fleet.plan.pair_routes`); the earliest finish (the later of the two
        bids) wins, ties by ids; both are assigned."""
        need = f"needs two: {check.why}"
        specs = self._pair_specs(task, candidates, why, pic, pay)
        if not specs:
            return Note(f"{need}; no pair available: " + summary(why))
        bids = self._pair_bids(task, specs, why)
        refused: set[str] = set()
        for cost, a, b, ca, cb in bids:
            if a in refused or b in refused:
                continue
            sa, sb = specs[(a, b)]
            rep_a = self.robots.ask(a, wire.TaskRequest(op="assign", task_id=task.task_id, task=sa))
            if not (isinstance(rep_a, wire.TaskReply) and rep_a.ok):
                why[a] = "assign refused: " + reason_of(rep_a)
                refused.add(a)
                continue
            rep_b = self.robots.ask(b, wire.TaskRequest(op="assign", task_id=task.task_id, task=sb))
            if not (isinstance(rep_b, wire.TaskReply) and rep_b.ok):
                why[b] = "assign refused: " + reason_of(rep_b)
                refused.add(b)
                # a drops it
                self.robots.ask(a, wire.TaskRequest(op="cancel", task_id=task.task_id))
                continue
            others = ", ".join(f"{x}+{y} {c:.1f} s" for c, x, y, _, _ in bids if (x, y) != (a, b))
            for r in (a, b):
                why.pop(r, None)
            why.pop(f"{a}+{b}", None)
            reason = (
                prefix
                + f"pair {a} (leads) + {b}: bid {cost:.1f} s ({a} {ca:.1f} s, {b} {cb:.1f} s)"
                + (f" (also {others})" if others else "")
                + f"; {need}"
                + (f"; {summary(why)}" if why else "")
            )
            return Award((a, b), plan.heavy_steps(task.body, a, b), reason, helper=b)
        return Note(f"{need}; no pair bid: " + summary(why))

    def _pair_specs(
        self,
        task: wire.FleetTask,
        candidates: list[str],
        why: dict[str, str],
        pic: Picture,
        pay: BodyState,
    ) -> dict[tuple[str, str], tuple[wire.TaskSpec, wire.TaskSpec]]:
        """Each pair of candidates (in id order) whose stacked carrier reaches the
        rule, with its two robots' parts; ``why`` gets the others."""
        named = task.body.robot_id
        pv = plan.payload_vehicle(pay)
        lo = self.world.rule.min_acceleration_m_s2
        specs: dict[tuple[str, str], tuple[wire.TaskSpec, wire.TaskSpec]] = {}
        ids = sorted(candidates)
        for i, a in enumerate(ids):
            for b in ids[i + 1 :]:
                if named is not None and named not in (a, b):
                    continue
                va, vb = plan.vehicle_of(pic.robot(a)), plan.vehicle_of(pic.robot(b))
                try:
                    acc = plan.carrier_acceleration_m_s2((va, vb), pv)
                    spec = plan.pair_routes(task.body, task.task_id, pic, a, b)
                except ValueError as exc:
                    why[f"{a}+{b}"] = str(exc)
                    continue
                if acc < lo:
                    why[f"{a}+{b}"] = f"stacked reach {acc:.3f} m/s^2 < {lo:g}"
                    continue
                specs[(a, b)] = spec
        return specs

    def _pair_bids(
        self,
        task: wire.FleetTask,
        specs: dict[tuple[str, str], tuple[wire.TaskSpec, wire.TaskSpec]],
        why: dict[str, str],
    ) -> list[tuple[float, str, str, float, float]]:
        """Both robots of every pair bid at once: ``(finish, a, b, cost a, cost b)``,
        earliest finish first."""
        pairs = list(specs)
        reqs = []
        for a, b in pairs:
            sa, sb = specs[(a, b)]
            reqs += [
                (a, wire.TaskRequest(op="bid", task_id=task.task_id, task=sa)),
                (b, wire.TaskRequest(op="bid", task_id=task.task_id, task=sb)),
            ]
        replies = self.robots.ask_many(reqs, self.bid_timeout_s)
        bids = []
        for k, (a, b) in enumerate(pairs):
            ra, rb = replies[2 * k], replies[2 * k + 1]
            ok = [isinstance(r, wire.TaskReply) and r.ok and r.cost is not None for r in (ra, rb)]
            if all(ok):
                ca, cb = ra.cost, rb.cost  # type: ignore[union-attr]
                bids.append((max(ca, cb), a, b, ca, cb))  # type: ignore[type-var]
            else:
                who = [(r, x) for r, x, good in ((a, ra, ok[0]), (b, rb, ok[1])) if not good]
                why[f"{a}+{b}"] = "; ".join(f"{r} declined: {reason_of(x)}" for r, x in who)
        self.counters["bids"] += 2 * len(bids)
        bids.sort()
        return bids  # type: ignore[return-value]
