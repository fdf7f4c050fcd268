"""Everything the fleet manager says on the wire, behind one small interface.

:class:`FleetLink` is what the auction, the execution and the world view are
given to talk to robots (``robot/<id>/task``), dock stations
(``dock/<id>/reserve|release``) and the simulator (``sim/world``), and to
publish the fleet's task events. :class:`ZenohLink` is the real one; a test
drives the manager in-process with a stand-in of its own.
"""

from __future__ import annotations

import logging
from typing import Any, Protocol

import zenoh

from cobot import net, wire

log = logging.getLogger("cobot.fleet")

#: What a robot's or a dock's request gives: the reply, or why there was none.
TaskAnswer = wire.TaskReply | Exception
DockAnswer = wire.DockReply | Exception


class FleetLink(Protocol):
    """The manager's wire: robots, docks, the simulator, the events stream."""

    def ask_many(
        self, reqs: list[tuple[str, wire.TaskRequest]], timeout_s: float
    ) -> list[TaskAnswer]:
        """Send every ``(robot, request)`` at once; the first reply of each, in order."""
        ...

    def dock(self, dock_id: str, req: wire.DockRequest, timeout_s: float) -> DockAnswer:
        """A dock station's reserve or release (``req.op``)."""
        ...

    def world(self, req: wire.WorldRequest, timeout_s: float) -> wire.WorldReply:
        """The simulator's answer (describe, uncouple).

        Raises
        ------
        cobot.net.NoReplyError, cobot.net.RemoteError, cobot.wire.WireError
            No simulator answered, it refused, or its reply was malformed.
        """
        ...

    def publish(self, ev: wire.FleetEvent) -> None:
        """Publish a task event on ``fleet/events`` (may raise: the caller logs it)."""
        ...


def _error_reason(err: Any) -> str:
    raw = err.payload.to_bytes()
    try:
        return wire.decode(wire.ErrorReply, raw).reason
    except wire.WireError:
        return raw.decode("utf-8", "replace")[:200] or "error reply"


class ZenohLink:
    """:class:`FleetLink` on a Zenoh session under ``keys``; declares the events
    publisher (undeclared by :meth:`close`)."""

    def __init__(self, session: zenoh.Session, keys: wire.Keys) -> None:
        self.session = session
        self.keys = keys
        self._pub_events = session.declare_publisher(
            keys.fleet_events(), congestion_control=zenoh.CongestionControl.BLOCK
        )

    def ask_many(
        self, reqs: list[tuple[str, wire.TaskRequest]], timeout_s: float
    ) -> list[TaskAnswer]:
        out: list[TaskAnswer | None] = [None] * len(reqs)
        pending = []
        for i, (rid, req) in enumerate(reqs):
            try:
                got = self.session.get(
                    self.keys.task(rid), payload=wire.encode(req), timeout=timeout_s
                )
                pending.append((i, rid, got))
            except Exception as exc:
                out[i] = exc
        for i, rid, replies in pending:
            res: TaskAnswer = net.NoReplyError(f"robot {rid}: no reply")
            for reply in replies:
                if reply.ok is not None:
                    try:
                        res = wire.decode(wire.TaskReply, reply.ok.payload.to_bytes())
                    except wire.WireError as exc:
                        res = exc
                    break
                reason = _error_reason(reply.err)
                if reason != "Timeout":
                    res = net.RemoteError(reason)
                    break
            out[i] = res
        return out  # type: ignore[return-value]

    def dock(self, dock_id: str, req: wire.DockRequest, timeout_s: float) -> DockAnswer:
        key = (
            self.keys.dock_reserve(dock_id)
            if req.op == "reserve"
            else self.keys.dock_release(dock_id)
        )
        try:
            return net.request(self.session, key, req, wire.DockReply, timeout_s)
        except (net.NoReplyError, net.RemoteError, wire.WireError) as exc:
            return exc

    def world(self, req: wire.WorldRequest, timeout_s: float) -> wire.WorldReply:
        # describe and uncouple each on its own key (the fleet's role has no sim/world,
        # which also spawns and removes)
        if req.op == "uncouple" and req.body_id is not None:
            key = self.keys.world_uncouple(req.body_id)
        elif req.op == "arm" and req.body_id is not None:
            key = self.keys.world_arm(req.body_id)
        elif req.op == "describe":
            key = self.keys.world_view()
        else:
            key = self.keys.world()
        return net.request(self.session, key, req, wire.WorldReply, timeout_s)

    def publish(self, ev: wire.FleetEvent) -> None:
        self._pub_events.put(wire.encode(ev))

    def close(self) -> None:
        net.undeclare(self._pub_events)


def reason_of(rep: object) -> str:
    """Why a request did not succeed, from its reply or its exception."""
    if isinstance(rep, (wire.TaskReply, wire.DockReply)):
        return rep.reason or "no reason given"
    if rep is None:
        return "no reply"
    return str(rep) or type(rep).__name__


class Robots:
    """The requests the manager's rooms make of robots and docks over a
    :class:`FleetLink`, with the manager's timeouts (wall s)."""

    def __init__(self, link: FleetLink, request_timeout_s: float, reservation_s: float) -> None:
        self.link = link
        self.request_timeout_s = request_timeout_s
        self.reservation_s = reservation_s

    def ask(self, robot_id: str, req: wire.TaskRequest) -> TaskAnswer:
        return self.link.ask_many([(robot_id, req)], self.request_timeout_s)[0]

    def ask_all(self, reqs: dict[str, wire.TaskRequest], timeout_s: float) -> dict[str, TaskAnswer]:
        """Send every request at once, then collect the first reply of each."""
        return dict(zip(reqs, self.link.ask_many(list(reqs.items()), timeout_s), strict=True))

    def ask_many(
        self, reqs: list[tuple[str, wire.TaskRequest]], timeout_s: float
    ) -> list[TaskAnswer]:
        return self.link.ask_many(reqs, timeout_s)

    def dock(self, dock_id: str, op: str, owner: str) -> DockAnswer:
        """Reserve (for ``reservation_s``) or release ``dock_id`` for ``owner``."""
        req = wire.DockRequest(
            op=op, owner=owner, duration_s=self.reservation_s if op == "reserve" else None
        )
        return self.link.dock(dock_id, req, self.request_timeout_s)


class FleetInbox(Protocol):
    """What the manager hears on the wire (called on Zenoh's threads)."""

    def robot_token(self, robot_id: str, alive: bool) -> None: ...

    def dock_token(self, dock_id: str, alive: bool) -> None: ...

    def on_status(self, key: str, st: wire.Status) -> None: ...

    def on_dock_status(self, key: str, st: wire.DockStatus) -> None: ...

    def on_event(self, key: str, ev: wire.Event) -> None: ...

    def on_clock(self, key: str, c: wire.Clock) -> None: ...

    def on_query(self, key: str, msg: wire.Message) -> wire.Message: ...


def declare_inbox(
    session: zenoh.Session, keys: wire.Keys, inbox: FleetInbox, drops: net.DropCounter
) -> list[Any]:
    """Declare the manager's subscriptions, its queryable on ``fleet/**`` and, last,
    its token (whoever sees the token finds the queryable in place).

    Returns the declarations in the order to undeclare them (the token first).
    """
    g = net.guarded

    def on_token(sample: zenoh.Sample) -> None:
        rid = net.token_id(sample, keys, "alive", drops)
        if rid is not None:
            inbox.robot_token(rid, sample.kind == zenoh.SampleKind.PUT)

    def on_dock_token(sample: zenoh.Sample) -> None:
        did = net.token_id(sample, keys, "dock_alive", drops)
        if did is not None:
            inbox.dock_token(did, sample.kind == zenoh.SampleKind.PUT)

    live = session.liveliness()
    subs = [
        live.declare_subscriber(keys.alive_all(), on_token, history=True),
        live.declare_subscriber(keys.dock_alive_all(), on_dock_token, history=True),
        session.declare_subscriber(
            keys.status_all(),
            net.guarded_keyed(inbox.on_status, wire.Status, drops, keys, "status", "robot_id"),
        ),
        session.declare_subscriber(
            keys.dock_status_all(),
            net.guarded_keyed(
                inbox.on_dock_status, wire.DockStatus, drops, keys, "dock_status", "dock_id"
            ),
        ),
        session.declare_subscriber(keys.events(), g(inbox.on_event, wire.Event, drops)),
        session.declare_subscriber(keys.clock(), g(inbox.on_clock, wire.Clock, drops)),
    ]
    queryable = session.declare_queryable(
        keys.fleet_all(), net.guarded_queryable(inbox.on_query, wire.decode_any, drops)
    )
    token = live.declare_token(keys.fleet_alive())
    return [token, queryable, *subs]
