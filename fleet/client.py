"""A small Python client of the fleet manager, for scripts: only Zenoh queries and
subscriptions (the same a user's own code would make).

Example::

    from cobot import net, wire
    from fleet.client import FleetClient

    with net.open_session(net.NetConfig()) as session:
        fleet = FleetClient(session, wire.Keys())
        tid = fleet.submit({"kind": "goto", "position_m": [1.0, 0.0, 1.0]})
        task = fleet.wait(tid, timeout_s=120)
        print(task.state, [h.state for h in task.history])

``submit`` makes a request id when none is given and retries an unanswered
submit with it, so a lost reply never makes two tasks.
"""

from __future__ import annotations

import queue
import time
import uuid
from collections.abc import Iterable, Mapping
from typing import Any

import zenoh

from cobot import net, wire
from cobot.task_queries import FleetError, TaskNotFound, TaskQueries

__all__ = [
    "TERMINAL",
    "EventStream",
    "FleetClient",
    "FleetError",
    "TaskNotFound",
    "TaskRejected",
    "body_of",
]

TERMINAL = ("done", "failed", "cancelled")


class TaskRejected(FleetError, ValueError):
    """An invalid task: ``errors`` has one ``"field: why"`` entry per invalid field."""

    def __init__(self, reason: str, errors: Iterable[str] = ()) -> None:
        self.errors = tuple(errors)
        super().__init__(reason + ("".join(f"\n  - {e}" for e in self.errors)))


def body_of(task: wire.FleetTaskBody | Mapping[str, Any]) -> wire.FleetTaskBody:
    """A task body from a mapping (e.g. parsed JSON); WireError names a bad field."""
    if isinstance(task, wire.FleetTaskBody):
        return task
    if not isinstance(task, Mapping):
        raise wire.WireError(f"task: expected a map of fields, got {type(task).__name__}")
    unknown = set(task) - set(wire.FleetTaskBody.__struct_fields__)
    if unknown:
        raise wire.WireError(f"task: unknown field {sorted(unknown)[0]!r}")
    return wire.FleetTaskBody(**task)


class FleetClient(TaskQueries):
    """Talks to the fleet manager on ``session`` under ``keys``: the task queries of
    :class:`cobot.task_queries.TaskQueries` (``get``, ``list``), and submitting,
    cancelling, the roster and watching.

    Parameters
    ----------
    session : an open Zenoh session.
    keys : the fleet's key expressions (its ``--key-root``).
    timeout_s : how long one query waits for the manager, s.
    """

    def wait_ready(self, timeout_s: float = 10.0) -> bool:
        """Wait until the manager's liveliness token ``fleet/alive`` is seen (it is
        declared after the queryable, so queries are answered from then on).
        Returns False if it did not show up within ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        key = self.keys.fleet_alive()
        while True:
            left = deadline - time.monotonic()
            for reply in self.session.liveliness().get(key, timeout=max(0.1, min(1.0, left))):
                if reply.ok is not None:
                    return True
            if left <= 0:
                return False
            time.sleep(min(0.05, max(left, 0.0)))

    def submit(
        self,
        task: wire.FleetTaskBody | Mapping[str, Any],
        request_id: str | None = None,
        retries: int = 2,
    ) -> str:
        """Submit a task; returns its id (the same one for a repeated request id).

        Raises
        ------
        TaskRejected
            The task is invalid (``errors`` names each field) or the request id was
            used for a different task.
        cobot.wire.WireError
            A field of the wrong type (caught before sending).
        cobot.net.NoReplyError
            No manager answered, after ``retries`` retries with the same request id.
        """
        req = wire.FleetSubmit(request_id=request_id or uuid.uuid4().hex, task=body_of(task))
        for attempt in range(retries + 1):
            try:
                rep = self._reply(self.keys.fleet_submit(), req)
                break
            except net.NoReplyError:
                if attempt == retries:
                    raise
        if not rep.ok or rep.task_id is None:
            raise TaskRejected(rep.reason or "refused", rep.errors)
        return rep.task_id

    def cancel(self, task_id: str, reason: str = "") -> wire.FleetTask:
        """Cancel a task; :class:`FleetError` if it already ended (or is unknown)."""
        rep = self._reply(self.keys.fleet_cancel(task_id), wire.FleetQuery(reason=reason))
        if not rep.ok or rep.task is None:
            if rep.task is None and "unknown task" in rep.reason:
                raise TaskNotFound(rep.reason)
            raise FleetError(rep.reason)
        return rep.task

    def robots(self) -> list[wire.RobotEntry]:
        """The fleet's roster."""
        rep = net.request(
            self.session,
            self.keys.fleet_robots(),
            wire.FleetQuery(),
            wire.FleetRobots,
            self.timeout_s,
        )
        return list(rep.robots)

    def watch(self, task_id: str | None = None, timeout_s: float | None = None) -> EventStream:
        """State changes as they happen (a subscription to ``fleet/events``), of one
        task or all: an iterator that ends after ``timeout_s`` without a change
        (None: never). The subscription is declared by this call, so changes made
        after it returns are seen; ``close()`` it (or use ``with``) to undeclare."""
        return EventStream(self.session, self.keys, task_id, timeout_s)

    def wait(
        self, task_id: str, states: Iterable[str] = TERMINAL, timeout_s: float = 60.0
    ) -> wire.FleetTask:
        """Wait until the task is in one of ``states``; return it.

        Listens to the events and also asks every second (an event missed before
        the subscription took hold is caught that way).

        Raises
        ------
        TimeoutError
            Not in ``states`` within ``timeout_s``.
        """
        want = frozenset(states)
        deadline = time.monotonic() + timeout_s
        with self.watch(task_id, timeout_s=None) as events:
            while True:
                task = self.get(task_id)
                if task.state in want:
                    return task
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(
                        f"task {task_id} is {task.state} after {timeout_s:g} s "
                        f"(waited for {', '.join(sorted(want))})"
                    )
                events.poll(min(1.0, left))  # a change: ask again at once; else every second


class EventStream:
    """An iterator of :class:`cobot.wire.FleetEvent` from a ``fleet/events`` subscription."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: wire.Keys,
        task_id: str | None = None,
        timeout_s: float | None = None,
    ) -> None:
        self._inbox: queue.Queue[wire.FleetEvent] = queue.Queue()
        self._task_id = task_id
        self._timeout_s = timeout_s
        self.drops = net.DropCounter()
        self._sub: Any = session.declare_subscriber(
            keys.fleet_events(), net.guarded(self._on_event, wire.FleetEvent, self.drops)
        )

    def _on_event(self, _key: str, ev: wire.FleetEvent) -> None:
        if self._task_id is None or ev.task_id == self._task_id:
            self._inbox.put(ev)

    def __iter__(self) -> EventStream:
        return self

    def __next__(self) -> wire.FleetEvent:
        if self._sub is None:
            raise StopIteration
        try:
            return self._inbox.get(timeout=self._timeout_s)
        except queue.Empty:
            self.close()
            raise StopIteration from None

    def poll(self, timeout_s: float) -> wire.FleetEvent | None:
        """The next change within ``timeout_s``, or None."""
        try:
            return self._inbox.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def close(self) -> None:
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except Exception:  # the session may be closed already
                pass
            self._sub = None

    def __enter__(self) -> EventStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
