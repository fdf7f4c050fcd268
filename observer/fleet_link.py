"""The observer's one use of the fleet: asking it about tasks over the wire.

Only the two queries the observer needs (a task by id, the tasks in a state), on
the fleet's keys (:class:`cobot.wire.Keys`), so that ``observer`` imports nothing
of ``fleet``.
"""

from __future__ import annotations

import zenoh

from cobot import net, wire


class FleetError(RuntimeError):
    """The fleet refused a query; ``str()`` is its reason."""


class FleetClient:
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

    def get(self, task_id: str) -> wire.FleetTask:
        """The task with its state and history.

        Raises
        ------
        FleetError
            The fleet knows no such task.
        cobot.net.NoReplyError
            No manager answered.
        """
        rep = net.request(
            self.session,
            self.keys.fleet_task(task_id),
            wire.FleetQuery(),
            wire.FleetReply,
            self.timeout_s,
        )
        if not rep.ok or rep.task is None:
            raise FleetError(rep.reason or f"unknown task {task_id!r}")
        return rep.task

    def list(self, state: str | None = None, kind: str | None = None) -> list[wire.FleetTask]:
        """Tasks (oldest first, without history) in ``state`` and of ``kind`` (None: any)."""
        q = wire.FleetQuery(states=() if state is None else (state,), kind=kind, limit=1000)
        rep = net.request(self.session, self.keys.fleet_list(), q, wire.FleetList, self.timeout_s)
        return list(rep.tasks)
