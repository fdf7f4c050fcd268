"""Reading the fleet's tasks over the wire: the queries every client makes.

:class:`TaskQueries` asks the fleet manager on the fleet's keys
(:class:`cobot.wire.Keys`) for one task or a filtered list. It is shared by the
fleet's own client (:class:`fleet.client.FleetClient`, which adds submitting,
cancelling and watching) and the observer, which imports nothing of ``fleet``.
"""

from __future__ import annotations

from collections.abc import Iterable

import zenoh

from cobot import net, wire


class FleetError(RuntimeError):
    """The fleet refused a request; ``str()`` is its reason."""


class TaskNotFound(FleetError, LookupError):
    """No task with that id."""


class TaskQueries:
    """Asks the fleet manager on ``session`` under ``keys`` about its tasks.

    Parameters
    ----------
    session : an open Zenoh session.
    keys : the fleet's key expressions (its ``--key-root``).
    timeout_s : how long one query waits for the manager, s.
    """

    def __init__(self, session: zenoh.Session, keys: wire.Keys, timeout_s: float = 3.0) -> None:
        self.session = session
        self.keys = keys
        self.timeout_s = timeout_s

    def _reply(self, key: str, msg: wire.Message) -> wire.FleetReply:
        return net.request(self.session, key, msg, wire.FleetReply, self.timeout_s)

    def get(self, task_id: str) -> wire.FleetTask:
        """The task with its state and history.

        Raises
        ------
        TaskNotFound
            The fleet knows no such task.
        cobot.net.NoReplyError
            No manager answered.
        """
        rep = self._reply(self.keys.fleet_task(task_id), wire.FleetQuery())
        if not rep.ok or rep.task is None:
            raise TaskNotFound(rep.reason or f"unknown task {task_id!r}")
        return rep.task

    def list(
        self,
        state: str | Iterable[str] | None = None,
        robot: str | None = None,
        kind: str | None = None,
        limit: int = 1000,
    ) -> list[wire.FleetTask]:
        """Tasks (oldest first, without history) matching every filter given
        (``state``: one or several; None: any)."""
        states = () if state is None else ((state,) if isinstance(state, str) else tuple(state))
        q = wire.FleetQuery(states=states, robot_id=robot, kind=kind, limit=limit)
        rep = net.request(self.session, self.keys.fleet_list(), q, wire.FleetList, self.timeout_s)
        return list(rep.tasks)
