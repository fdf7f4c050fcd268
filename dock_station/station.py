"""``cobot dock --id ID --world SCENARIO``: one charging dock's station process.

The dock body itself lives in the simulator (spawned from the scenario's
``[[docks]]``); the station is the dock's electronics on the wire:

- queryables ``dock/<id>/reserve`` (op ``reserve``: ``owner``, ``duration_s`` of
  sim time, default ``--reservation-s``; renewed by the same owner; refused to
  another one while it holds), ``dock/<id>/release`` (op ``release``, by the
  owner only) and ``dock/<id>/power`` (op ``power``: ``power_on``); each also
  answers op ``status``. A request that cannot be granted gets a
  :class:`cobot.wire.DockReply` with ``ok = false`` and the reason, and changes
  nothing; a malformed one gets ``reply_err`` naming the field
  (:func:`cobot.net.guarded_queryable`);
- :class:`cobot.wire.DockStatus` on ``dock/<id>/status`` at ``--status-hz``
  (2) of wall time and at once on every change of state, power switch,
  reservation, occupants or set of charging robots (the simulator learns the
  dock's power from it);
- the liveliness token ``dock/<id>/alive`` (the simulator arms the dock's port
  while it is present), declared last;
- it follows ``sim/clock`` (sim time: reservations expire in sim time),
  ``dock/<id>/flow`` (:class:`cobot.wire.DockFlow` from the simulator: occupants,
  power shares and energy totals, copied into the status) and ``sim/events``
  (``coupled`` / ``uncoupled`` / ``removed``: occupants between two flows).

The bookkeeping is the pure :class:`DockLedger`; :class:`DockStation` only
puts it on the wire. Zenoh callbacks update the ledger under a lock and wake
the main thread, which publishes; SIGINT and SIGTERM end it cleanly (exit 0).
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from cobot import net, security, wire
from cobot.errors import UsageError, check_number_flag
from cobot.scenario import DockSpec, ScenarioError, load_scenario
from cobot.service import Service, Shell, counters, serve

HELP = "a charging dock's station: reservations, power switch, status over Zenoh"

log = logging.getLogger("cobot.dock")

#: Sim seconds a reservation holds unless the request says otherwise.
DEFAULT_RESERVATION_S = 600.0
DEFAULT_STATUS_HZ = 2.0
#: A flow older than this (sim seconds) no longer says that power flows: the
#: simulator sends one at least every 1 s of sim time, and every tick while
#: anything flows.
FLOW_STALE_S = 2.0
#: Most coupling links remembered from events (a flood of made-up ids cannot grow memory).
MAX_LINKS = 4096
#: The main loop looks at the stop flag at least this often (signals only set it).
_POLL_S = 0.1


# ---------------------------------------------------------------------------
# The ledger (pure)
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Reservation:
    """``owner`` holds the dock until ``expires_s`` (sim time, s)."""

    owner: str
    expires_s: float


@dataclass(frozen=True)
class Outcome:
    """What a ledger operation did: ``ok`` or the ``reason`` it was refused;
    ``changed``: whether the published status changes."""

    ok: bool
    reason: str = ""
    changed: bool = False


@dataclass
class DockLedger:
    """One dock's reservation, power switch, occupants and power flow.

    Pure: every operation takes the sim time it happens at (``now_s``, s) or a
    message, and says whether the status changed. Times come from ``sim/clock``;
    a clock that goes back is a restarted simulator, and a reservation keeps the
    sim time it had left.

    Parameters
    ----------
    spec : the dock (port pose, rated power, link efficiency, initial power switch).
    default_duration_s : sim seconds a reservation holds when the request gives none.
    """

    spec: DockSpec
    default_duration_s: float = DEFAULT_RESERVATION_S
    power_on: bool = field(init=False)
    time_s: float = field(default=0.0, init=False)
    reservation: Reservation | None = field(default=None, init=False)
    flow: wire.DockFlow | None = field(default=None, init=False)
    occupants: tuple[str, ...] = field(default=(), init=False)
    _links: set[frozenset[str]] = field(default_factory=set, init=False, repr=False)
    _occupants_tick: int = field(default=-1, init=False, repr=False)

    def __post_init__(self) -> None:
        if not self.default_duration_s > 0:
            raise ValueError(f"default_duration_s: must be > 0, got {self.default_duration_s}")
        self.power_on = self.spec.power_on

    @property
    def dock_id(self) -> str:
        return self.spec.id

    # ----------------------------------------------------------- time

    def advance(self, now_s: float) -> bool:
        """The sim clock reads ``now_s``; drop an expired reservation.

        Returns
        -------
        bool
            Whether the status changed (a reservation expired, or a stale flow
            stopped counting as charging).
        """
        before = self.summary()
        if now_s < self.time_s and self.reservation is not None:  # restarted simulator
            left = self.reservation.expires_s - self.time_s
            self.reservation = Reservation(self.reservation.owner, now_s + left)
        if now_s < self.time_s and self.flow is not None:
            self.flow = None  # the totals of a world that is gone
        self.time_s = now_s
        if self.reservation is not None and now_s >= self.reservation.expires_s:
            self.reservation = None
        return self.summary() != before

    def active_reservation(self) -> Reservation | None:
        r = self.reservation
        return r if r is not None and self.time_s < r.expires_s else None

    # ----------------------------------------------------------- requests

    def reserve(self, owner: str, duration_s: float | None, now_s: float) -> Outcome:
        """Reserve the dock for ``owner`` for ``duration_s`` sim seconds from ``now_s``
        (the default duration if None); the same owner renews. Another owner's
        live reservation refuses it, naming the holder and when it ends."""
        changed = self.advance(now_s)
        d = self.default_duration_s if duration_s is None else float(duration_s)
        if not d > 0:
            return Outcome(False, f"duration_s: must be > 0, got {d}", changed)
        held = self.active_reservation()
        if held is not None and held.owner != owner:
            return Outcome(
                False,
                f"reserved by {held.owner} until {held.expires_s:.3f} s (sim time)",
                changed,
            )
        self.reservation = Reservation(owner, now_s + d)
        return Outcome(True, changed=True)

    def release(self, owner: str, now_s: float) -> Outcome:
        """End ``owner``'s reservation; refused when nobody or someone else holds it."""
        changed = self.advance(now_s)
        held = self.active_reservation()
        if held is None:
            return Outcome(False, "not reserved", changed)
        if held.owner != owner:
            return Outcome(
                False,
                f"reserved by {held.owner} until {held.expires_s:.3f} s (sim time), not by {owner}",
                changed,
            )
        self.reservation = None
        return Outcome(True, changed=True)

    def set_power(self, on: bool) -> Outcome:
        """Switch the dock's power supply on or off."""
        changed = self.power_on != bool(on)
        self.power_on = bool(on)
        return Outcome(True, changed=changed)

    # ----------------------------------------------------------- from the sim

    def apply_flow(self, flow: wire.DockFlow) -> bool:
        """A :class:`cobot.wire.DockFlow` from the simulator: occupants, shares and
        energies as it says. Returns whether the status summary changed."""
        if flow.dock_id != self.dock_id:
            raise ValueError(f"dock_id: flow of {flow.dock_id!r} for dock {self.dock_id!r}")
        before = self.summary()
        self.flow = flow
        if flow.tick >= self._occupants_tick:
            self.occupants = tuple(sorted(flow.occupants))
            self._occupants_tick = flow.tick
        return self.summary() != before

    def apply_event(self, ev: wire.Event) -> bool:
        """A simulator event: ``coupled``, ``uncoupled`` and ``removed`` update the
        occupants until the next flow. Returns whether the status summary changed."""
        before = self.summary()
        me = self.dock_id
        if ev.kind == "coupled" and len(ev.bodies) == 2:
            if len(self._links) < MAX_LINKS:
                self._links.add(frozenset(ev.bodies))
            members = ev.detail.get("members")
            if isinstance(members, (list, tuple)) and me in members:
                self._set_occupants((str(m) for m in members if m != me), ev.tick)
            elif me in ev.bodies:
                self._set_occupants(self._component(), ev.tick)
        elif ev.kind == "uncoupled" and len(ev.bodies) == 2:
            self._links.discard(frozenset(ev.bodies))
            if me in ev.bodies:  # the dock has one port: it is alone now
                self._set_occupants((), ev.tick)
            elif set(ev.bodies) <= set(self.occupants):
                self._set_occupants(self._component(), ev.tick)
        elif ev.kind == "removed":
            gone = set(ev.bodies)
            self._links = {lk for lk in self._links if not lk & gone}
            if gone & set(self.occupants):
                self._set_occupants((o for o in self.occupants if o not in gone), ev.tick)
        return self.summary() != before

    def _set_occupants(self, ids: Iterable[str], tick: int) -> None:
        self.occupants = tuple(sorted(set(ids)))
        self._occupants_tick = max(self._occupants_tick, tick)

    def _component(self) -> tuple[str, ...]:
        """Bodies linked to the dock through the links seen in events."""
        seen, todo = {self.dock_id}, [self.dock_id]
        while todo:
            b = todo.pop()
            for lk in self._links:
                if b in lk:
                    for o in lk - seen:
                        seen.add(o)
                        todo.append(o)
        seen.discard(self.dock_id)
        return tuple(sorted(seen))

    # ----------------------------------------------------------- status

    def fresh_flow(self) -> wire.DockFlow | None:
        """The last flow if it is recent (within :data:`FLOW_STALE_S` of sim time)."""
        f = self.flow
        return f if f is not None and self.time_s - f.time_s <= FLOW_STALE_S else None

    def charging(self) -> tuple[str, ...]:
        """Robots the dock's power reaches now (sorted)."""
        f = self.fresh_flow()
        if f is None or not self.power_on or not self.occupants:
            return ()  # nothing coupled (an event newer than the flow may say so)
        return tuple(sorted(s.robot_id for s in f.shares if s.power_w > 0))

    def state(self) -> str:
        """``charging`` if power flows, else ``occupied`` if anything is coupled in its
        chain, else ``reserved`` if reserved, else ``free``."""
        f = self.fresh_flow()
        flowing = f is not None and (f.supplied_w > 0 or bool(self.charging()))
        if self.occupants and self.power_on and flowing:
            return "charging"
        if self.occupants:
            return "occupied"
        if self.active_reservation() is not None:
            return "reserved"
        return "free"

    def summary(self) -> tuple[object, ...]:
        """What a change of publishes the status at once (not the power figures,
        which change every tick while charging)."""
        r = self.active_reservation()
        return (self.state(), self.power_on, r, self.occupants, self.charging())

    def status(self) -> wire.DockStatus:
        """The dock's :class:`cobot.wire.DockStatus` now."""
        r = self.active_reservation()
        f = self.fresh_flow()
        last = self.flow
        powered = f is not None and self.power_on
        return wire.DockStatus(
            dock_id=self.dock_id,
            time_s=self.time_s,
            state=self.state(),
            power_on=self.power_on,
            rated_power_w=self.spec.rated_power_w,
            link_efficiency=self.spec.link_efficiency,
            port_position_m=self.spec.port_position_m,
            port_axis=self.spec.port_axis,
            reserved_by=None if r is None else r.owner,
            reservation_expires_s=None if r is None else r.expires_s,
            occupants=self.occupants,
            power_w=f.supplied_w if powered else 0.0,
            loss_w=f.loss_w if powered else 0.0,
            shares=f.shares if powered else (),
            energy_supplied_j=0.0 if last is None else last.energy_supplied_j,
            energy_stored_j=0.0 if last is None else last.energy_stored_j,
            energy_lost_j=0.0 if last is None else last.energy_lost_j,
            energy_consumed_j=0.0 if last is None else last.energy_consumed_j,
        )


# ---------------------------------------------------------------------------
# The process
# ---------------------------------------------------------------------------


class DockStation:
    """One dock's ledger on the wire (see the module docstring).

    Parameters
    ----------
    session : an open Zenoh session (the caller closes it after :meth:`close`).
    keys : the fleet's key expressions.
    spec : the dock.
    default_duration_s : sim seconds a reservation holds by default.
    status_hz : periodic status rate, wall clock.
    stop : set it to end :meth:`run` (checked at least every 0.1 s).
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: wire.Keys,
        spec: DockSpec,
        default_duration_s: float = DEFAULT_RESERVATION_S,
        status_hz: float = DEFAULT_STATUS_HZ,
        stop: threading.Event | None = None,
    ) -> None:
        self.session = session
        self.keys = keys
        self.dock_id = spec.id
        self.ledger = DockLedger(spec, default_duration_s)
        self.status_period_s = 1.0 / status_hz
        self.stop = stop or threading.Event()
        self.drops = net.DropCounter(log)
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._dirty = True  # publish at once after start
        self.counts = {
            "queries": 0,
            "refused": 0,
            "statuses": 0,
            "flows": 0,
            "events": 0,
            "clocks": 0,
        }
        d = spec.id
        self._pub = session.declare_publisher(
            keys.dock_status(d), congestion_control=zenoh.CongestionControl.BLOCK
        )
        g = net.guarded
        self._subs = [
            session.declare_subscriber(keys.clock(), g(self._on_clock, wire.Clock, self.drops)),
            session.declare_subscriber(
                keys.dock_flow(d),
                net.guarded_keyed(
                    self._on_flow, wire.DockFlow, self.drops, keys, "dock_flow", "dock_id"
                ),
            ),
            session.declare_subscriber(keys.events(), g(self._on_event, wire.Event, self.drops)),
        ]
        self._queryables = [
            session.declare_queryable(
                key,
                net.guarded_queryable(self._handler(op, key), wire.DockRequest, self.drops, key),
            )
            for op, key in (
                ("reserve", keys.dock_reserve(d)),
                ("release", keys.dock_release(d)),
                ("power", keys.dock_power(d)),
            )
        ]
        # Last: whoever sees the token finds the queryables in place.
        self._token: Any = session.liveliness().declare_token(keys.dock_alive(d))

    # ----------------------------------------------------------- callbacks

    def _changed(self, changed: bool) -> None:
        """Under the lock: publish at once if the status changed."""
        if changed:
            self._dirty = True
            self._wake.notify()

    def _on_clock(self, key: str, msg: wire.Clock) -> None:
        with self._lock:
            self.counts["clocks"] += 1
            self._changed(self.ledger.advance(msg.time_s))

    def _on_flow(self, key: str, msg: wire.DockFlow) -> None:
        # for this dock: net.guarded_keyed checked the id
        with self._lock:
            self.counts["flows"] += 1
            self._changed(self.ledger.apply_flow(msg))

    def _on_event(self, key: str, msg: wire.Event) -> None:
        if msg.kind not in ("coupled", "uncoupled", "removed"):
            return
        with self._lock:
            self.counts["events"] += 1
            self._changed(self.ledger.apply_event(msg))

    def _handler(self, op: str, own_key: str) -> Callable[[str, wire.DockRequest], wire.DockReply]:
        def handle(key: str, req: wire.DockRequest) -> wire.DockReply:
            return self.answer(op, own_key, req)

        return handle

    def answer(self, op: str, own_key: str, req: wire.DockRequest) -> wire.DockReply:
        """The reply to ``req`` on the queryable of ``op`` (key ``own_key``)."""
        with self._lock:
            self.counts["queries"] += 1
            led = self.ledger
            now = led.time_s
            if req.op == "status":
                out = Outcome(True)
            elif req.op != op:
                right = getattr(self.keys, f"dock_{req.op}")(self.dock_id)
                out = Outcome(False, f"op {req.op}: not answered on {own_key} (ask {right})")
            elif req.op == "reserve":
                out = led.reserve(req.owner or "", req.duration_s, now)  # owner: checked by wire
            elif req.op == "release":
                out = led.release(req.owner or "", now)
            else:
                out = led.set_power(bool(req.power_on))
            if not out.ok:
                self.counts["refused"] += 1
            self._changed(out.changed)
            status = led.status()
        if out.ok:
            log.info("%s %s by %s: ok", self.dock_id, req.op, req.owner or "-")
        else:
            log.info("%s %s by %s refused: %s", self.dock_id, req.op, req.owner or "-", out.reason)
        return wire.DockReply(ok=out.ok, reason=out.reason[: wire.MAX_STR_LEN], status=status)

    # ----------------------------------------------------------- lifecycle

    def publish_status(self) -> wire.DockStatus:
        """Publish the current status now; returns it."""
        with self._lock:
            st = self.ledger.status()
            self._dirty = False
        self._pub.put(wire.encode(st))
        self.counts["statuses"] += 1
        return st

    def run(self) -> int:
        """Publish the status periodically and on changes until :attr:`stop` is set."""
        next_periodic = 0.0
        while not self.stop.is_set():
            now = time.monotonic()
            if now >= next_periodic or self._dirty:
                try:
                    self.publish_status()
                except Exception as exc:  # never take the station down for telemetry
                    log.warning("status not published: %r", exc)
                if now >= next_periodic:
                    next_periodic = now + self.status_period_s
            with self._lock:
                if not self._dirty:
                    self._wake.wait(min(_POLL_S, max(0.0, next_periodic - time.monotonic())))
        return 0

    def wake(self) -> None:
        """Make a waiting :meth:`run` look at :attr:`stop` now."""
        with self._lock:
            self._wake.notify()

    def close(self) -> None:
        """Undeclare the token first (the sim disarms the port), then the rest."""
        for d in [self._token, *self._queryables, *self._subs, self._pub]:
            net.undeclare(d)
        self._queryables, self._subs = [], []

    def stats(self) -> dict[str, object]:
        """Counters: queries answered and refused, statuses published, flows, events and
        clocks received, malformed messages dropped per key."""
        return {
            **self.counts,
            "dropped": self.drops.total,
            "dropped_by_key": self.drops.counts(),
        }


# ---------------------------------------------------------------------------
# The command
# ---------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--id", required=True, metavar="ID", help="the dock's id in the scenario")
    parser.add_argument(
        "--world",
        required=True,
        metavar="SCENARIO",
        help="the scenario file whose [[docks]] entry describes the dock",
    )
    parser.add_argument(
        "--reservation-s",
        type=float,
        default=DEFAULT_RESERVATION_S,
        metavar="S",
        help="sim seconds a reservation holds when the request gives no duration "
        f"(default {DEFAULT_RESERVATION_S:g})",
    )
    parser.add_argument(
        "--status-hz",
        type=float,
        default=DEFAULT_STATUS_HZ,
        metavar="HZ",
        help=f"status rate on the wall clock (default {DEFAULT_STATUS_HZ:g})",
    )
    net.add_net_arguments(parser)


def dock_spec_from_args(args: argparse.Namespace) -> DockSpec:
    """The dock ``--id`` of ``--world``.

    Raises
    ------
    UsageError
        Naming the flag: an unreadable or invalid scenario, or no such dock.
    """
    try:
        scenario = load_scenario(args.world)
    except ScenarioError as exc:
        raise UsageError(f"--world {args.world}: {exc}") from None
    try:
        wire.check_id(args.id, "--id")
        return scenario.dock(args.id)
    except wire.WireError as exc:
        raise UsageError(str(exc)) from None
    except KeyError:
        have = [d.id for d in scenario.docks]
        raise UsageError(f"--id: no dock {args.id!r} in {args.world} (docks: {have})") from None


def _say(dock_id: str, text: str) -> None:
    sys.stdout.write(f"cobot dock {dock_id}: {text}\n")
    sys.stdout.flush()


def run(args: argparse.Namespace) -> int:
    check_number_flag(args.reservation_s, "--reservation-s")
    check_number_flag(args.status_hz, "--status-hz")
    spec = dock_spec_from_args(args)
    netcfg = net.net_config_from_args(args)
    keys = net.keys_from_args(args)
    security.check_user(netcfg.user(), "dock", spec.id)  # a clear stop, not silent denials

    def build(shell: Shell) -> Service:
        assert shell.session is not None
        # shell.stop is only a flag: the loop looks at it at least every 0.1 s
        station = DockStation(
            shell.session, keys, spec, args.reservation_s, args.status_hz, shell.stop
        )
        shell.stack.callback(station.close)
        return Service(
            ready=f"port {list(spec.port_position_m)} axis {list(spec.port_axis)}, "
            f"rated {spec.rated_power_w:g} W, link efficiency {spec.link_efficiency:g}, "
            f"power {'on' if spec.power_on else 'off'}, key root {keys.root}, "
            f"{netcfg.describe()}",
            run=station.run,
            stopped=counters(station.stats),
        )

    return serve(f"cobot dock {spec.id}", build, netcfg)
