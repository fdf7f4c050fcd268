"""The fleet manager's answers on ``fleet/**``: submit, get, list (and which is which).

:class:`Answers` validates and stores a submission (committed before the
acknowledgement), reads tasks back with the note of why a queued one waits, and
routes a query by its key; cancelling and the roster are the manager's (they
change or read its dispatch state) and are handed in.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import replace

from cobot import wire
from fleet.ledger import Ledger, RequestIdConflict
from fleet.tasks import TaskError, validate
from fleet.world_view import WorldView


def refuse(reason: str, errors: tuple[str, ...] = ()) -> wire.FleetReply:
    """A refusal with ``reason`` (cut to the wire's length) and per-field ``errors``."""
    return wire.FleetReply(ok=False, reason=reason[: wire.MAX_STR_LEN], errors=errors)


class Answers:
    """The manager's task queries.

    Parameters
    ----------
    keys : the fleet's key expressions.
    ledger : the task ledger.
    world : the world view (the facts a task is validated against, the sim time).
    counters : the manager's counters (``submitted``, ``duplicates``, ``rejected``).
    clock : wall clock (Unix s) for timestamps.
    notes : task id -> why it is still queued (the manager's, read here).
    published : called with a new task's event once it is committed (publish, wake).
    cancel : the manager's cancel (task id, reason) -> reply.
    robots : the manager's roster reply.
    """

    def __init__(
        self,
        keys: wire.Keys,
        ledger: Ledger,
        world: WorldView,
        counters: dict[str, int],
        clock: Callable[[], float],
        notes: Mapping[str, str],
        published: Callable[[wire.FleetEvent | None], None],
        cancel: Callable[[str, str], wire.FleetReply],
        robots: Callable[[], wire.FleetRobots],
    ) -> None:
        self.keys = keys
        self.ledger = ledger
        self.world = world
        self.counters = counters
        self.clock = clock
        self._notes = notes
        self._published = published
        self._cancel = cancel
        self._robots = robots

    def on_query(self, key: str, msg: wire.Message) -> wire.Message:
        """The reply to a query on ``key`` (one of the fleet's keys)."""
        m = self.keys.parse(key)
        if m.topic == "fleet_submit":
            if not isinstance(msg, wire.FleetSubmit):
                return refuse(f"{key} takes a fleet_submit message, got {msg.TYPE}")
            return self.submit(msg)
        if not isinstance(msg, wire.FleetQuery):
            return refuse(f"{key} takes a fleet_query message, got {msg.TYPE}")
        if m.topic == "fleet_list":
            return self.list_tasks(msg)
        if m.topic == "fleet_task":
            return self.get_task(m.id or "")
        if m.topic == "fleet_cancel":
            return self._cancel(m.id or "", msg.reason or "cancelled by request")
        if m.topic == "fleet_robots":
            return self._robots()
        return refuse(f"{key}: nothing to query here")

    def submit(self, req: wire.FleetSubmit) -> wire.FleetReply:
        """Validate, store (committed), publish, then acknowledge a submission."""
        facts = self.world.facts()
        if req.task.kind == "transport":  # which payloads nobody can carry (cached)
            facts = replace(facts, too_heavy=self.world.too_heavy())
        try:
            body = validate(req.task, facts)
        except TaskError as exc:
            self.counters["rejected"] += 1
            return refuse("invalid task", tuple(e[: wire.MAX_STR_LEN] for e in exc.errors))
        try:
            task, created, ev = self.ledger.submit(
                body, self.clock(), req.request_id, sim_time_s=self.world.sim_time_s
            )
        except RequestIdConflict as exc:
            self.counters["rejected"] += 1
            return refuse(str(exc), (str(exc),))
        if created:
            self.counters["submitted"] += 1
            self._published(ev)
        else:
            self.counters["duplicates"] += 1
        return wire.FleetReply(ok=True, task_id=task.task_id, created=created, task=task)

    def _with_note(self, t: wire.FleetTask) -> wire.FleetTask:
        note = self._notes.get(t.task_id)
        return t if note is None or t.state != "queued" else wire.replace(t, reason=note)

    def get_task(self, task_id: str) -> wire.FleetReply:
        t = self.ledger.get(task_id)
        if t is None:
            return refuse(f"unknown task {task_id!r}")
        return wire.FleetReply(ok=True, task_id=task_id, task=self._with_note(t))

    def list_tasks(self, q: wire.FleetQuery) -> wire.FleetList:
        tasks, total = self.ledger.list(q.states, q.robot_id, q.kind, q.limit)
        return wire.FleetList(
            tasks=tuple(wire.replace(self._with_note(t), history=()) for t in tasks), total=total
        )
