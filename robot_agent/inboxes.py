"""The agent's inboxes: what Zenoh callbacks hand over to the control loop.

Callbacks only validate and hand over: the newest ``Sensors`` (which carries
the neighbours, :func:`sensed_neighbours`) goes to the one-slot
:class:`SensorInbox`, liveliness changes to the :class:`Neighbours` table,
other leaders' ``StackAllocation`` to the
:class:`StackInbox`, the simulator's events about this robot to the
:class:`EventInbox`. All are thread-safe.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from cobot import wire
from robot_agent.agent_core import ALLOCATION_HISTORY, POLL_S, Array
from robot_agent.stack import leaders_allocation


@dataclass(frozen=True)
class Gathered:
    """The neighbours one tick uses (rows nearest first, as the sensors gave them).

    ``positions_m``/``velocities_m_s`` are (K, 3), or None when K = 0; ``late``
    is kept for the status (neighbours now come with the sensors: never late).
    """

    ids: tuple[str, ...]
    positions_m: Array | None
    velocities_m_s: Array | None
    late: tuple[str, ...] = ()


def sensed_neighbours(msg: wire.Sensors) -> Gathered:
    """The other robots ``Sensors(k)`` reports (:attr:`cobot.wire.Sensors.neighbours`:
    ground truth at tick k, nearest first): what the safety filter keeps clear of.
    Hot path: one list of rows per field."""
    near = msg.neighbours
    if not near:
        return Gathered((), None, None)
    return Gathered(
        tuple(n.robot_id for n in near),
        np.array([n.position_m for n in near], dtype=float),
        np.array([n.velocity_m_s for n in near], dtype=float),
    )


class Neighbours:
    """Thread-safe table of the other robots' liveliness (their agents' tokens).

    Where the other robots are comes with the sensors (:func:`sensed_neighbours`);
    who is alive, and who was ever seen, is what a stack member needs to tell a
    gone leader from a slow one.
    """

    def __init__(self, own_id: str) -> None:
        self._own = own_id
        self._lock = threading.Lock()
        self._alive: set[str] = set()
        self._seen: set[str] = set()  # ever alive

    def set_alive(self, robot_id: str, present: bool) -> None:
        with self._lock:
            if present:
                self._alive.add(robot_id)
                self._seen.add(robot_id)
            else:
                self._alive.discard(robot_id)

    def forget(self, robot_id: str) -> None:
        """The body is gone from the world (``removed`` event)."""
        with self._lock:
            self._seen.discard(robot_id)

    def alive(self) -> frozenset[str]:
        with self._lock:
            return frozenset(self._alive)

    def seen(self) -> frozenset[str]:
        """Robots whose token has been seen at some time (and not removed since)."""
        with self._lock:
            return frozenset(self._seen)


class SensorInbox:
    """One slot for the newest :class:`cobot.wire.Sensors` (older unread ones are
    replaced and counted: only the newest matters)."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._cond = threading.Condition()
        self._msg: wire.Sensors | None = None
        self._last_arrival_s: float | None = None
        self.replaced = 0

    def put(self, msg: wire.Sensors) -> None:
        with self._cond:
            if self._msg is not None:
                self.replaced += 1
            self._msg = msg
            self._last_arrival_s = self._clock()
            self._cond.notify_all()

    def take(self, timeout_s: float) -> wire.Sensors | None:
        """The newest unread message, waiting up to ``timeout_s``; None if none came."""
        with self._cond:
            if self._msg is None:
                self._cond.wait(timeout_s)
            msg, self._msg = self._msg, None
            return msg

    def wake(self) -> None:
        with self._cond:
            self._cond.notify_all()

    @property
    def last_arrival_s(self) -> float | None:
        with self._cond:
            return self._last_arrival_s


class StackInbox:
    """Thread-safe store of other leaders' :class:`cobot.wire.StackAllocation`, by stack,
    tick and claimed leader (the newest :data:`ALLOCATION_HISTORY`), for a stack
    member's wait: only the elected leader's allocation is handed out.

    An allocation may arrive before the member's own ``Sensors`` of that tick, or
    before the member knows it is in that stack: all are kept for a while.
    """

    def __init__(self, own_id: str, history: int = ALLOCATION_HISTORY) -> None:
        self._own = own_id
        self._history = history
        self._cond = threading.Condition()
        self._by_tick: dict[tuple[str, int, str], wire.StackAllocation] = {}
        self._latest: dict[tuple[str, str], wire.StackAllocation] = {}

    def offer(self, msg: wire.StackAllocation) -> None:
        if msg.leader == self._own:
            return  # our own, back on the wildcard
        with self._cond:
            # Keyed by the claimed leader too: another agent's allocation for the same
            # stack and tick cannot push the leader's out (see leaders_allocation).
            key = (msg.stack_id, msg.tick, msg.leader)
            self._by_tick.pop(key, None)
            self._by_tick[key] = msg
            if len(self._by_tick) > self._history:
                del self._by_tick[next(iter(self._by_tick))]
            self._latest.pop((msg.stack_id, msg.leader), None)
            self._latest[(msg.stack_id, msg.leader)] = msg
            if len(self._latest) > self._history:
                del self._latest[next(iter(self._latest))]
            self._cond.notify_all()

    def wake(self) -> None:
        """Make a waiting :meth:`wait` look again (e.g. a liveliness token changed)."""
        with self._cond:
            self._cond.notify_all()

    def latest(self, stack_id: str, leader: str) -> wire.StackAllocation | None:
        """The newest allocation heard for ``stack_id`` from ``leader`` (the goals its
        successor takes over: only the old leader's count)."""
        with self._cond:
            return self._latest.get((stack_id, leader))  # keyed by the leader it claims

    def restart(self) -> None:
        """A new simulator: its ticks start again."""
        with self._cond:
            self._by_tick.clear()

    def wait(
        self,
        stack_id: str,
        tick: int,
        deadline_s: float,
        give_up: Callable[[], bool],
        leader: str | None = None,
    ) -> wire.StackAllocation | None:
        """The allocation of ``stack_id`` for ``tick`` from ``leader`` (only the elected
        leader's counts), waiting until ``deadline_s`` (monotonic) or until ``give_up()``
        (checked on every wake-up); None if none came."""
        with self._cond:
            while True:
                msg = self._by_tick.get((stack_id, tick, leader or ""))
                if msg is not None and leaders_allocation(msg, stack_id, leader):
                    return msg
                remaining = deadline_s - time.monotonic()
                if remaining <= 0 or give_up():
                    return None
                self._cond.wait(min(remaining, POLL_S))


class EventInbox:
    """The simulator's events that concern this robot, for the control loop (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._items: deque[wire.Event] = deque(maxlen=256)

    def put(self, ev: wire.Event) -> None:
        with self._lock:
            self._items.append(ev)

    def take(self) -> list[wire.Event]:
        with self._lock:
            out = list(self._items)
            self._items.clear()
            return out


def without(nb: Gathered, ignore: set[str]) -> tuple[Array | None, Array | None]:
    """The gathered neighbours' positions and velocities less the ``ignore`` ones."""
    if nb.positions_m is None or not ignore or not ignore.intersection(nb.ids):
        return nb.positions_m, nb.velocities_m_s
    keep = [i for i, r in enumerate(nb.ids) if r not in ignore]
    if not keep:
        return None, None
    assert nb.velocities_m_s is not None
    return nb.positions_m[keep], nb.velocities_m_s[keep]
