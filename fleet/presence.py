"""Which robots the fleet counts as gone, which must drop old tasks when they come
back, and how long a task that names a gone robot waits: the one place of the
fleet's presence logic (issue 17).

A robot is **gone** when its liveliness token went (a killed agent: seen within
milliseconds; a hung one: after the Zenoh lease, which the launcher sets to
:attr:`~fleet.options.FleetOptions.lost_after_s`), or when its last ``Status`` is
older than ``lost_after_s`` (wall s) *than the newest status of any robot*: agents
publish their status on a wall-clock timer, so a silent one is hung, while a
manager that was itself stopped (or a network that stalled) sees every status
equally old and blames nobody. A lone robot is caught by its lease only.

When *every* robot's token goes at once, the manager's own link is the likelier
cause (its session dropped and reconnects): nobody is gone until that has lasted
``lost_after_s``.

A robot that was gone with tasks is an **orphan** until it is back (token there,
status fresh): then it is told to drop each of them (the dispatcher's cleanup)
before it rejoins the auctions.

A queued task that **names** a gone robot (or one whose battery is empty away
from a dock) waits at most ``named_wait_s`` (the manager's monotonic clock) for
it, then fails naming it.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable

from fleet.options import RobotInfo, Roster


def absence(info: RobotInfo, newest_status_wall_s: float | None, lost_after_s: float) -> str | None:
    """Why the robot of ``info`` counts as gone (None: it is there).

    Parameters
    ----------
    info : the robot's roster entry (token, last status and its receive time, wall s).
    newest_status_wall_s : the receive time of the newest status of any robot (wall s;
        None: no status seen yet).
    lost_after_s : how much older than the newest its status may be, s.
    """
    if not info.present:
        return "liveliness token gone"
    if info.status_wall_s is None or newest_status_wall_s is None:
        return None  # not heard yet: the reconcile grace and availability judge it
    lag = newest_status_wall_s - info.status_wall_s
    if lag > lost_after_s:
        return f"status {lag:.1f} s behind the others (hung)"
    return None


class Presence:
    """The fleet's presence book: gone robots, orphans, named waits (thread-safe).

    Parameters
    ----------
    roster : the manager's roster (tokens and statuses).
    lost_after_s : see :func:`absence`.
    named_wait_s : how long a queued task naming a gone robot waits before it fails, s.
    monotonic : the clock of ``named_wait_s`` (s).
    """

    def __init__(
        self,
        roster: Roster,
        lost_after_s: float,
        named_wait_s: float,
        monotonic: Callable[[], float],
    ) -> None:
        self.roster = roster
        self.lost_after_s = lost_after_s
        self.named_wait_s = named_wait_s
        self.monotonic = monotonic
        self._lock = threading.Lock()
        self._orphans: dict[str, set[str]] = {}  # robot that was gone -> tasks it had
        self._named_since: dict[str, float] = {}  # queued task -> since when its robot is gone
        self._token_lost_at: dict[str, float] = {}  # robot -> when its token last went

    # -- gone or there

    def token(self, robot_id: str, alive: bool) -> None:
        """A robot's liveliness token came or went (the roster records it too)."""
        with self._lock:
            if alive:
                self._token_lost_at.pop(robot_id, None)
            else:
                self._token_lost_at[robot_id] = self.monotonic()

    def _link_outage(self) -> bool:
        """Every robot's token went, the last less than ``lost_after_s`` ago."""
        ids = self.roster.ids()
        with self._lock:
            lost = [self._token_lost_at.get(r) for r in ids]
        if not ids or any(t is None for t in lost):
            return False
        return self.monotonic() - max(t for t in lost if t is not None) < self.lost_after_s

    def why_gone(self, robot_id: str) -> str | None:
        """Why ``robot_id`` counts as gone now (None: it is there)."""
        if not self.roster.get(robot_id).present and self._link_outage():
            return None
        return absence(
            self.roster.get(robot_id), self.roster.newest_status_wall_s(), self.lost_after_s
        )

    def gone(self, robot_ids: Iterable[str]) -> dict[str, str]:
        """The robots of ``robot_ids`` that are gone, with why."""
        out = {}
        for rid in robot_ids:
            why = self.why_gone(rid)
            if why is not None:
                out[rid] = why
        return out

    # -- orphans

    def orphan(self, robot_id: str, task_id: str) -> None:
        """``robot_id`` went with ``task_id``: tell it to drop the task when it is back."""
        with self._lock:
            self._orphans.setdefault(robot_id, set()).add(task_id)

    def is_orphan(self, robot_id: str) -> bool:
        with self._lock:
            return robot_id in self._orphans

    def returned(self) -> list[tuple[str, str]]:
        """(robot, task) pairs to tell "drop it" now: orphans that are back (each once)."""
        with self._lock:
            orphans = list(self._orphans)
        back = [r for r in orphans if self.why_gone(r) is None]
        with self._lock:
            return [(r, t) for r in sorted(back) for t in sorted(self._orphans.pop(r, ()))]

    # -- a task that names a robot

    def named_overdue(self, task_id: str, robot_id: str, battery_empty: bool = False) -> str | None:
        """For a queued task naming ``robot_id``: why it fails now (its robot gone, or
        its battery empty away from a dock, for longer than ``named_wait_s``), else
        None (the wait starts or goes on, or the robot is there and the wait is
        forgotten). A robot with an empty battery is a hulk until it is towed."""
        why = self.why_gone(robot_id) or ("battery empty" if battery_empty else None)
        now = self.monotonic()
        with self._lock:
            if why is None:
                self._named_since.pop(task_id, None)
                return None
            since = self._named_since.setdefault(task_id, now)
            if now - since < self.named_wait_s:
                return None
            self._named_since.pop(task_id, None)
        return f"robot {robot_id} gone ({why}) for {now - since:.0f} s"

    def forget(self, task_id: str) -> None:
        """``task_id`` left the queue: its named wait ends."""
        with self._lock:
            self._named_since.pop(task_id, None)
