"""The lockstep gate: the meeting point of Zenoh's callback threads and the main loop.

Callbacks validate and hand over (motors, liveliness tokens, dock stations'
news, world queries); the main loop opens a tick, waits on one
:class:`threading.Condition` (no busy loop) and collects what arrived. Holds no
Zenoh objects, so it is tested on its own (``tests/test_sim_server.py``).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

#: Most ``sim/world`` requests queued at once; more are refused at once.
MAX_PENDING_QUERIES = 256


@dataclass
class TickResult:
    """What the lockstep wait for one tick ended with.

    ``commands``: robot id -> (N,) commands received for the tick; ``missed``:
    robots waited for that sent nothing in time (token still present);
    ``gone``: robots waited for whose token went away during the wait; ``armed``:
    robot id -> the ports its motors message armed (for the robots in ``commands``).
    """

    commands: dict[str, Array]
    missed: tuple[str, ...] = ()
    gone: tuple[str, ...] = ()
    armed: dict[str, tuple[str, ...]] = field(default_factory=dict)


@dataclass
class _Held:
    commands: Array
    received_s: float
    armed: tuple[str, ...] = ()


@dataclass
class DockInputs:
    """What the dock stations said since the last look: the newest ``power_on`` per
    dock, the docks whose station token is present now, and every dock whose station
    has ever been seen."""

    power_on: dict[str, bool]
    alive: frozenset[str]
    seen: frozenset[str]


@dataclass
class _GateState:
    rotor_counts: dict[str, int] = field(default_factory=dict)
    ports: dict[str, frozenset[str]] = field(default_factory=dict)
    alive: set[str] = field(default_factory=set)
    tick: int = -1
    waited: frozenset[str] = frozenset()
    received: dict[str, Array] = field(default_factory=dict)
    received_armed: dict[str, tuple[str, ...]] = field(default_factory=dict)
    heard: set[str] = field(default_factory=set)
    held: dict[str, _Held] = field(default_factory=dict)
    queries: deque[Any] = field(default_factory=deque)
    dock_power: dict[str, bool] = field(default_factory=dict)
    dock_alive: set[str] = field(default_factory=set)
    dock_seen: set[str] = field(default_factory=set)
    stopped: bool = False


#: Longest single condition wait. A signal handler runs on the main thread and may
#: set ``stopped`` between the check and the wait (its notify is then lost), so
#: every wait re-checks at least this often.
_STOP_POLL_S = 0.1


class CommandGate:
    """Thread-safe meeting point of the Zenoh callbacks and the main loop.

    Callbacks call :meth:`offer_motors`, :meth:`token`, :meth:`push_query`; the
    main loop opens a tick, waits on a :class:`threading.Condition` (no busy
    loop) and collects. Holds no Zenoh objects, so it is tested on its own.

    Parameters
    ----------
    realtime : hold the latest command per robot instead of collecting one tick's.
    clock : monotonic seconds (receive times of real-time commands).
    """

    def __init__(self, realtime: bool = False, clock: Callable[[], float] = time.monotonic):
        self._realtime = realtime
        self._clock = clock
        # Re-entrant: a signal handler on the main thread may wake() while it holds the lock.
        self._cond = threading.Condition(threading.RLock())
        self._s = _GateState()

    # ----------------------------------------------------------- callbacks

    def offer_motors(
        self, robot_id: str, tick: int, commands: Array, armed_ports: tuple[str, ...] = ()
    ) -> tuple[str, str] | None:
        """Take one robot's commands and armed ports; return None, or why they were refused.

        The refusal is ``(category, reason)``: category ``"malformed"`` (unknown
        robot, wrong number of commands, a port the robot does not have) or
        ``"stale"`` (not the current tick, or a second message for it; lockstep only).
        """
        with self._cond:
            s = self._s
            n = s.rotor_counts.get(robot_id)
            if n is None:
                return "malformed", f"unknown robot {robot_id!r} (robots: {sorted(s.rotor_counts)})"
            if commands.shape != (n,):
                return "malformed", (
                    f"robot {robot_id!r} has {n} rotors, got {commands.shape[0]} commands"
                )
            ports = s.ports.get(robot_id)
            if ports is not None:
                bad = sorted(set(armed_ports) - ports)
                if bad:
                    return "malformed", (
                        f"robot {robot_id!r} has no port {bad[0]!r} (ports: {sorted(ports)})"
                    )
            if self._realtime:
                s.held[robot_id] = _Held(commands, self._clock(), tuple(armed_ports))
                return None
            s.heard.add(robot_id)  # late or not: its agent answers again
            if tick != s.tick:
                return "stale", f"motors for tick {tick} at tick {s.tick}"
            if robot_id in s.received:
                return "stale", f"second motors message for tick {tick}"
            s.received[robot_id] = commands
            s.received_armed[robot_id] = tuple(armed_ports)
            if robot_id in s.waited:
                self._cond.notify_all()
            return None

    def dock_status(self, dock_id: str, power_on: bool) -> None:
        """A dock station reported its power state."""
        with self._cond:
            self._s.dock_power[dock_id] = power_on

    def dock_token(self, dock_id: str, present: bool) -> None:
        """A dock station's liveliness token appeared (``present``) or went away."""
        with self._cond:
            if present:
                self._s.dock_alive.add(dock_id)
                self._s.dock_seen.add(dock_id)
            else:
                self._s.dock_alive.discard(dock_id)

    def dock_inputs(self) -> DockInputs:
        """The dock stations' news since the last call (power states are taken once)."""
        with self._cond:
            s = self._s
            out = DockInputs(dict(s.dock_power), frozenset(s.dock_alive), frozenset(s.dock_seen))
            s.dock_power.clear()
            return out

    def token(self, robot_id: str, present: bool) -> None:
        """A liveliness token appeared (``present``) or went away."""
        with self._cond:
            if present:
                self._s.alive.add(robot_id)
            else:
                self._s.alive.discard(robot_id)
            self._cond.notify_all()

    def push_query(self, item: object) -> bool:
        """Queue a world request for the main loop; False if the queue is full."""
        with self._cond:
            if len(self._s.queries) >= MAX_PENDING_QUERIES:
                return False
            self._s.queries.append(item)
            self._cond.notify_all()
            return True

    def wake(self, stop: bool = False) -> None:
        """Wake the main loop; with ``stop``, every later wait returns at once."""
        with self._cond:
            self._s.stopped = self._s.stopped or stop
            self._cond.notify_all()

    # ----------------------------------------------------------- main loop

    @property
    def stopped(self) -> bool:
        with self._cond:
            return self._s.stopped

    def set_robots(
        self, rotor_counts: Mapping[str, int], ports: Mapping[str, Iterable[str]] | None = None
    ) -> None:
        """The robots in the world, their rotor counts and port names (after every
        spawn or remove; without ``ports`` any port name is taken)."""
        with self._cond:
            s = self._s
            s.rotor_counts = dict(rotor_counts)
            s.ports = {} if ports is None else {r: frozenset(p) for r, p in ports.items()}
            for gone in set(s.held) - set(rotor_counts):
                del s.held[gone]
            for gone in set(s.received) - set(rotor_counts):
                del s.received[gone]
                s.received_armed.pop(gone, None)
            s.waited = frozenset(r for r in s.waited if r in rotor_counts)
            self._cond.notify_all()

    def alive(self) -> frozenset[str]:
        """Robots (in the world or not) whose agent's token is present."""
        with self._cond:
            return frozenset(self._s.alive)

    def open_tick(self, tick: int, skip: Iterable[str] = ()) -> frozenset[str]:
        """Start collecting tick ``tick``; return the robots it will wait for.

        Those are the robots in the world whose token is present now, before
        ``Sensors(tick)`` go out (an agent that appears later is waited for from
        the next tick on: it may have missed this tick's sensors), less ``skip``
        (robots in an outage: not waited for until they answer; their motors for
        this tick still count if they arrive before the step).
        """
        with self._cond:
            s = self._s
            s.tick = tick
            s.received = {}
            s.received_armed = {}
            skipped = frozenset(skip)
            s.waited = frozenset(r for r in s.rotor_counts if r in s.alive and r not in skipped)
            return s.waited

    def take_heard(self) -> frozenset[str]:
        """Lockstep: the robots that sent any motors message (for any tick) since the
        last call."""
        with self._cond:
            out = frozenset(self._s.heard)
            self._s.heard.clear()
            return out

    def pop_queries(self) -> list[Any]:
        with self._cond:
            out = list(self._s.queries)
            self._s.queries.clear()
            return out

    def wait_queries_or_start(self, required: Iterable[str], deadline_s: float) -> bool:
        """Wait until every robot in ``required`` has a token, a query is queued,
        the deadline passes or a stop; True when all are present."""
        req = set(required)
        with self._cond:
            while True:
                s = self._s
                if req <= s.alive:
                    return True
                if s.queries or s.stopped:
                    return False
                remaining = deadline_s - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(min(remaining, _STOP_POLL_S))

    def wait_tick(self, deadline_s: float) -> TickResult | None:
        """Wait for the open tick's commands.

        Returns None early when a query is queued (handle it, then call again)
        and a :class:`TickResult` when every live waited-for robot has sent its
        commands, at the deadline, or on a stop.
        """
        with self._cond:
            while True:
                s = self._s
                pending = [r for r in s.waited if r not in s.received and r in s.alive]
                timed_out = time.monotonic() >= deadline_s
                if not pending or timed_out or s.stopped:
                    gone = [r for r in s.waited if r not in s.received and r not in s.alive]
                    return TickResult(
                        dict(s.received),
                        tuple(sorted(pending)),
                        tuple(sorted(gone)),
                        dict(s.received_armed),
                    )
                if s.queries:
                    return None
                self._cond.wait(min(deadline_s - time.monotonic(), _STOP_POLL_S))

    def wait_until(self, deadline_s: float) -> bool:
        """Sleep until the deadline or a stop, returning early (False) for a query;
        True at the deadline."""
        with self._cond:
            while True:
                if self._s.stopped:
                    return True
                if self._s.queries:
                    return False
                remaining = deadline_s - time.monotonic()
                if remaining <= 0:
                    return True
                self._cond.wait(min(remaining, _STOP_POLL_S))

    def held_commands(self, max_age_s: float) -> tuple[dict[str, Array], tuple[str, ...]]:
        """Real time: each robot's last command if younger than ``max_age_s``.

        Returns the fresh commands and the robots whose last command is too old.
        """
        now = self._clock()
        with self._cond:
            fresh: dict[str, Array] = {}
            old: list[str] = []
            for r, h in self._s.held.items():
                if now - h.received_s <= max_age_s:
                    fresh[r] = h.commands
                else:
                    old.append(r)
            return fresh, tuple(sorted(old))

    def held_armed(self) -> dict[str, tuple[str, ...]]:
        """Real time: the ports each robot's last motors message armed (however old)."""
        with self._cond:
            return {r: h.armed for r, h in self._s.held.items()}
