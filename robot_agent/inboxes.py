"""The agent's inboxes: what Zenoh callbacks hand over to the control loop.

Callbacks only validate and hand over: the newest ``Sensors`` goes to the
one-slot :class:`SensorInbox`, ``RobotState`` and liveliness changes to the
:class:`Neighbours` table, other leaders' ``StackAllocation`` to the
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
from robot_agent.agent_core import (
    ALLOCATION_HISTORY,
    POLL_S,
    STATE_HISTORY,
    Array,
    WorldCache,
)
from robot_agent.autopilot import envelope_radius_m
from robot_agent.stack import leaders_allocation


@dataclass(frozen=True)
class Gathered:
    """The neighbours one tick uses (rows sorted by robot id).

    ``positions_m``/``velocities_m_s`` are (K, 3), or None when K = 0; ``late``
    are live neighbours whose state of the previous tick did not come in time.
    """

    ids: tuple[str, ...]
    positions_m: Array | None
    velocities_m_s: Array | None
    late: tuple[str, ...]


class Neighbours:
    """Thread-safe table of the other robots' :class:`RobotState` and liveliness.

    A neighbour is another robot whose state has been heard and whose agent's
    liveliness token has been seen (a state from an id that never had an agent
    is kept but not used). Live ones (token present) are waited for; gone ones
    (token withdrawn) stay as obstacles at their last state, moved on at
    constant velocity (re-seeded from the world's describes: :meth:`reseed`),
    until :meth:`forget`.
    A tick uses only states of earlier ticks, so what arrives early (a fast
    neighbour's state of the same tick) cannot change the result.
    """

    def __init__(self, own_id: str, history: int = STATE_HISTORY) -> None:
        self._own = own_id
        self._history = history
        self._cond = threading.Condition()
        self._alive: set[str] = set()
        self._seen: set[str] = set()  # ever alive
        # robot -> tick -> state, in arrival order (a restarted sim's ticks start again)
        self._states: dict[str, dict[int, wire.RobotState]] = {}

    def set_alive(self, robot_id: str, present: bool) -> None:
        with self._cond:
            if present:
                self._alive.add(robot_id)
                self._seen.add(robot_id)
            else:
                self._alive.discard(robot_id)
            self._cond.notify_all()

    def offer(self, state: wire.RobotState) -> None:
        """A neighbour's state arrived (one's own is ignored)."""
        rid = state.robot_id
        if rid == self._own:
            return
        with self._cond:
            hist = self._states.setdefault(rid, {})
            hist.pop(state.tick, None)  # re-inserted as the latest arrival
            hist[state.tick] = state
            if len(hist) > self._history:
                del hist[next(iter(hist))]  # the oldest arrival
            self._cond.notify_all()

    def reseed(self, state: wire.RobotState) -> bool:
        """Where a *gone* neighbour (a hulk) really is, from the world's describe: its
        moved-on last state is replaced (it may have hit a wall, or been towed). Taken
        only for a robot seen and gone, newer than its latest state. Returns whether."""
        rid = state.robot_id
        with self._cond:
            hist = self._states.get(rid)
            if rid not in self._seen or rid in self._alive or not hist:
                return False
            if state.tick <= next(reversed(hist)):
                return False
        self.offer(state)
        return True

    def reseed_from(self, cache: WorldCache) -> int:
        """:meth:`reseed` every gone neighbour the describe in ``cache`` holds (a hulk
        drifts, bounces off a wall or is towed; its last state only moves on).
        Returns how many were taken."""
        if cache.tick is None or cache.time_s is None:
            return 0
        with self._cond:
            gone = self._seen - self._alive
        n = 0
        for rid in sorted(gone):
            b = cache.bodies.get(rid)
            if b is None or b.velocity_m_s is None or b.vehicle is None:
                continue
            st = wire.RobotState(
                robot_id=rid,
                tick=cache.tick,
                time_s=cache.time_s,
                position_m=b.position_m,
                velocity_m_s=b.velocity_m_s,
                radius_m=envelope_radius_m(b.vehicle),
            )
            n += self.reseed(st)
        return n

    def forget(self, robot_id: str) -> None:
        """The body is gone from the world (``removed`` event)."""
        with self._cond:
            self._states.pop(robot_id, None)
            self._seen.discard(robot_id)

    def restart(self, tick: int) -> None:
        """The simulator restarted at ``tick``: drop the old run's states (later ticks)."""
        with self._cond:
            for rid in list(self._states):
                hist = {k: s for k, s in self._states[rid].items() if k <= tick}
                if hist:
                    self._states[rid] = hist
                else:
                    del self._states[rid]

    def known(self) -> tuple[str, ...]:
        """Robots whose states are used (heard, and their agent seen)."""
        with self._cond:
            return tuple(sorted(self._states.keys() & self._seen))

    def alive(self) -> frozenset[str]:
        with self._cond:
            return frozenset(self._alive)

    def seen(self) -> frozenset[str]:
        """Robots whose token has been seen at some time (and not removed since)."""
        with self._cond:
            return frozenset(self._seen)

    def _behind(self, want: int) -> list[str]:
        """Live neighbours whose ``RobotState(want)`` is still to come: those whose
        latest state is of tick ``want - 1`` (and, at a run's first tick, live ones
        not heard yet). Any further behind are stalled: waiting for them would
        only cost the full wait every tick."""
        out = []
        for r in self._alive:
            hist = self._states.get(r)
            if hist is None:
                if want == 0:
                    out.append(r)
            elif next(reversed(hist)) == want - 1:
                out.append(r)
        return out

    def gather(self, tick: int, time_s: float, deadline_s: float) -> Gathered:
        """The neighbours for ``tick`` (sim time ``time_s``), waiting until ``deadline_s``
        (monotonic) for live ones one tick behind to send ``RobotState(tick - 1)``.

        Each neighbour contributes its state of ``tick - 1``, else its latest one
        of an earlier tick moved on at its velocity (free flight: the simulator
        flies a robot without commands with its motors off).
        """
        want = tick - 1
        with self._cond:
            waiting: list[str] = []
            if want >= 0:
                while True:
                    waiting = self._behind(want)
                    remaining = deadline_s - time.monotonic()
                    if not waiting or remaining <= 0:
                        break
                    self._cond.wait(remaining)
            rows = []
            for r in sorted(self._states.keys() & self._seen):
                hist = self._states[r]
                s = hist.get(want)
                if s is None:
                    earlier = [k for k in hist if k < tick]
                    if not earlier:
                        continue
                    s = hist[max(earlier)]
                p = np.array(s.position_m, dtype=float)
                v = np.array(s.velocity_m_s, dtype=float)
                if s.tick != want and time_s > s.time_s:
                    # Stale (stalled, or no agent any more): free flight, motors off.
                    p += v * (time_s - s.time_s)
                rows.append((r, p, v))
            late = tuple(sorted(waiting))
        if not rows:
            return Gathered((), None, None, late)
        return Gathered(
            tuple(r for r, _, _ in rows),
            np.array([p for _, p, _ in rows]),
            np.array([v for _, _, v in rows]),
            late,
        )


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
