"""The dock station: the pure ledger, then ``cobot dock`` as a real process over Zenoh.

The process test plays the simulator itself (it publishes ``sim/clock``,
``dock/<id>/flow`` and ``sim/events``), so it needs no MuJoCo and runs in a
few seconds.
"""

from __future__ import annotations

import signal
import textwrap
import threading
import time

import msgpack
import pytest
import zenoh
from cobot_procs import Proc, cobot_argv, wait_until

from cobot import net, wire
from cobot.scenario import DockSpec
from dock_station.station import FLOW_STALE_S, DockLedger, Reservation

pytestmark = pytest.mark.timeout(60)
KEYS = wire.Keys()
SPEC = DockSpec("d1", (0.0, 0.0, -0.85), (0.0, 0.0, 1.0), rated_power_w=80.0, link_efficiency=0.9)


def flow(tick: int, time_s: float, supplied_w: float = 50.0, **kw: object) -> wire.DockFlow:
    """A flow of one robot ``r1`` at depth 1 taking ``supplied_w`` less 5 % loss."""
    loss = 0.05 * supplied_w
    fields = dict(
        dock_id="d1",
        tick=tick,
        time_s=time_s,
        power_on=True,
        occupants=("r1",),
        supplied_w=supplied_w,
        loss_w=loss,
        shares=(
            wire.ChargeShare(robot_id="r1", depth=1, power_w=supplied_w - loss, battery_soc=0.5),
        )
        if supplied_w > 0
        else (),
        energy_supplied_j=100.0,
        energy_stored_j=90.0,
        energy_lost_j=5.0,
    )
    fields.update(kw)
    return wire.DockFlow(**fields)


def event(kind: str, tick: int, *bodies: str, **detail: object) -> wire.Event:
    return wire.Event(kind=kind, tick=tick, time_s=tick / 100, bodies=bodies, detail=detail)


# ---------------------------------------------------------------------------
# The ledger
# ---------------------------------------------------------------------------


def test_reserve_renew_refuse_release_and_expiry_in_sim_time():
    led = DockLedger(SPEC, default_duration_s=60.0)
    assert led.status().state == "free" and led.power_on
    out = led.reserve("a", None, 10.0)
    assert out.ok and out.changed
    st = led.status()
    assert (st.state, st.reserved_by, st.reservation_expires_s) == ("reserved", "a", 70.0)
    # another owner: refused, naming the holder and the end, nothing changed
    out = led.reserve("b", 5.0, 20.0)
    assert not out.ok and out.reason == "reserved by a until 70.000 s (sim time)"
    assert led.reservation.owner == "a" and led.reservation.expires_s == 70.0
    # the owner renews from now
    assert led.reserve("a", 30.0, 50.0).ok and led.reservation.expires_s == 80.0
    out = led.release("b", 51.0)
    assert not out.ok and "reserved by a" in out.reason and "not by b" in out.reason
    assert led.reservation.owner == "a"
    assert led.release("a", 52.0).ok and led.reservation is None
    assert led.release("a", 53.0).reason == "not reserved"
    # expiry: at the expiry time it is free, and another owner gets it
    assert led.reserve("a", 10.0, 60.0).ok
    assert not led.advance(69.99) and led.status().reserved_by == "a"
    assert led.advance(70.0) and led.status().state == "free" and led.reservation is None
    assert led.reserve("b", 1.0, 70.0).ok
    assert not led.reserve("c", 0.0, 70.0).ok  # a zero duration is refused


def test_a_restarted_sim_keeps_what_a_reservation_had_left():
    led = DockLedger(SPEC)
    led.advance(100.0)
    led.reserve("a", 20.0, 100.0)  # until 120: 20 s left
    led.advance(105.0)  # 15 s left
    led.advance(1.0)  # the sim restarted at t = 1
    assert led.reservation == Reservation("a", 16.0)


def test_state_from_reservation_occupants_and_flow():
    led = DockLedger(SPEC)
    led.reserve("r1", None, 0.0)
    assert led.state() == "reserved"
    # coupled: occupied (before any flow), the whole component from the event's members
    assert led.apply_event(event("coupled", 100, "r1", "d1", members=["d1", "r1"]))
    assert led.state() == "occupied" and led.occupants == ("r1",)
    # a second robot stacks onto r1
    assert led.apply_event(event("coupled", 110, "r2", "r1", members=["d1", "r1", "r2"]))
    assert led.occupants == ("r1", "r2")
    # power flows: charging, the figures copied from the flow
    led.advance(1.2)
    assert led.apply_flow(flow(120, 1.2))
    st = led.status()
    assert st.state == "charging" and st.power_w == 50.0 and st.loss_w == 2.5
    assert [(s.robot_id, s.power_w) for s in st.shares] == [("r1", 47.5)]
    assert (st.energy_supplied_j, st.energy_stored_j, st.energy_lost_j) == (100.0, 90.0, 5.0)
    assert st.occupants == ("r1",)  # the flow is the simulator's word
    # the same flow again changes nothing that is published at once
    assert not led.apply_flow(flow(121, 1.21))
    # power off: not charging any more, although the last flow said so
    assert led.set_power(False).changed and led.state() == "occupied"
    assert led.status().power_w == 0.0 and led.status().shares == ()
    assert not led.set_power(False).changed
    led.set_power(True)
    # a flow too old no longer counts as charging; the energy totals stay
    assert led.advance(1.21 + FLOW_STALE_S + 0.01)
    st = led.status()
    assert st.state == "occupied" and st.power_w == 0.0 and st.energy_supplied_j == 100.0
    # r2 leaves r1 (links known from events): r1 stays
    led.apply_event(event("coupled", 130, "r2", "r1", members=["d1", "r1", "r2"]))
    assert led.apply_event(event("uncoupled", 140, "r2", "r1"))
    assert led.occupants == ("r1",)
    # r1 leaves the dock while power flows: not charging from the event on, although
    # the last flow (still fresh) said so
    led.apply_flow(flow(145, led.time_s))
    assert led.state() == "charging"
    assert led.apply_event(event("uncoupled", 150, "r1", "d1"))
    assert led.occupants == () and led.state() == "reserved" and led.charging() == ()
    # an older flow does not bring back occupants a newer event removed
    led.apply_flow(flow(149, 4.0))
    assert led.occupants == ()
    # a removed body leaves the occupants
    led.apply_event(event("coupled", 160, "r3", "d1", members=["d1", "r3"]))
    assert led.apply_event(event("removed", 170, "r3"))
    assert led.occupants == ()
    with pytest.raises(ValueError, match="dock_id"):
        led.apply_flow(flow(1, 1.0, dock_id="d2"))


def test_status_carries_the_port_and_power_parameters():
    st = DockLedger(SPEC).status()
    assert st.port_position_m == (0.0, 0.0, -0.85) and st.port_axis == (0.0, 0.0, 1.0)
    assert st.rated_power_w == 80.0 and st.link_efficiency == 0.9 and st.power_on
    wire.decode(wire.DockStatus, wire.encode(st))  # valid on the wire


# ---------------------------------------------------------------------------
# The process
# ---------------------------------------------------------------------------

SCENARIO = textwrap.dedent(
    """
    name = "dock-test"
    [[robots]]
    id = "r1"
    position_m = [0, 0, 1]
    [[docks]]
    id = "d1"
    port_position_m = [0.0, 0.0, -0.85]
    port_axis = [0.0, 0.0, 1.0]
    rated_power_w = 80
    link_efficiency = 0.9
    """
)


class Statuses:
    """Collects the station's statuses."""

    def __init__(self, session: zenoh.Session) -> None:
        self.cond = threading.Condition()
        self.seen: list[wire.DockStatus] = []
        self.drops = net.DropCounter()
        self.sub = session.declare_subscriber(
            KEYS.dock_status("d1"), net.guarded(self._on, wire.DockStatus, self.drops)
        )

    def _on(self, key: str, st: wire.DockStatus) -> None:
        with self.cond:
            self.seen.append(st)
            self.cond.notify_all()

    def wait_for(self, pred, timeout_s: float = 10.0) -> wire.DockStatus:
        """The first status from now on that satisfies ``pred``."""
        with self.cond:
            start = len(self.seen)
            deadline = time.monotonic() + timeout_s
            while True:
                for st in self.seen[start:]:
                    if pred(st):
                        return st
                start = len(self.seen)
                left = deadline - time.monotonic()
                if left <= 0:
                    pytest.fail(f"no such status; last {self.seen[-1:] or None}")
                self.cond.wait(left)


def ask(s: zenoh.Session, topic: str, **kw: object) -> wire.DockReply:
    key = getattr(KEYS, f"dock_{topic}")("d1")
    return net.request(s, key, wire.DockRequest(**kw), wire.DockReply, 5.0)


def test_the_station_over_zenoh(router, session, tmp_path, no_orphans):
    world = tmp_path / "dock.toml"
    world.write_text(SCENARIO)
    statuses = Statuses(session)
    proc = Proc(
        cobot_argv("dock", "--id", "d1", "--world", str(world), "--connect", router),
        ready="cobot dock d1: ready",
    )
    try:
        assert wait_until(
            lambda: any(r.ok for r in session.liveliness().get(KEYS.dock_alive("d1"), timeout=2))
        )
        first = statuses.wait_for(lambda st: True)
        assert first.state == "free" and first.rated_power_w == 80.0
        assert first.port_position_m == (0.0, 0.0, -0.85)
        clock = session.declare_publisher(KEYS.clock())
        pub_flow = session.declare_publisher(KEYS.dock_flow("d1"))
        pub_ev = session.declare_publisher(KEYS.events())

        def tick(k: int) -> None:
            clock.put(wire.encode(wire.Clock(tick=k, time_s=k / 100, mode="lockstep", dt_s=0.01)))

        tick(1000)  # t = 10 s
        wait_until(lambda: ask(session, "reserve", op="status").status.time_s == 10.0)

        # reserve, refuse, renew, release
        r = ask(session, "reserve", op="reserve", owner="a", duration_s=5.0)
        assert r.ok and r.status.reserved_by == "a" and r.status.reservation_expires_s == 15.0
        assert r.status.state == "reserved"
        statuses.wait_for(lambda st: st.reserved_by == "a")  # published on the change
        r = ask(session, "reserve", op="reserve", owner="b")
        assert not r.ok and r.reason == "reserved by a until 15.000 s (sim time)"
        assert r.status.reserved_by == "a"
        r = ask(session, "reserve", op="reserve", owner="a", duration_s=10.0)
        assert r.ok and r.status.reservation_expires_s == 20.0
        r = ask(session, "release", op="release", owner="b")
        assert not r.ok and "not by b" in r.reason and r.status.reserved_by == "a"
        assert ask(session, "release", op="release", owner="a").ok
        assert ask(session, "release", op="release", owner="a").reason == "not reserved"
        # expiry in sim time
        assert ask(session, "reserve", op="reserve", owner="b", duration_s=1.0).ok
        tick(1100)
        st = statuses.wait_for(lambda st: st.time_s == 11.0)
        assert st.state == "free" and st.reserved_by is None
        # power, and op status on every key
        r = ask(session, "power", op="power", power_on=False)
        assert r.ok and not r.status.power_on
        statuses.wait_for(lambda st: not st.power_on)
        assert ask(session, "power", op="power", power_on=True).status.power_on
        for topic in ("reserve", "release", "power"):
            assert ask(session, topic, op="status").ok
        # the wrong op for a key: refused, nothing changed
        r = ask(session, "reserve", op="release", owner="a")
        assert not r.ok and "dock/d1/release" in r.reason
        # malformed queries: reply_err naming the field
        reason = refusal(session, KEYS.dock_reserve("d1"), {"op": "reserve"})
        assert "owner" in reason, reason
        reason = refusal(session, KEYS.dock_power("d1"), {"op": "explode"})
        assert "dock_request.op" in reason, reason
        assert ask(session, "reserve", op="status").status.reserved_by is None

        # the simulator: a robot couples, power flows, then stops
        pub_ev.put(wire.encode(event("coupled", 1150, "r1", "d1", members=["d1", "r1"])))
        st = statuses.wait_for(lambda st: st.occupants == ("r1",))
        assert st.state == "occupied"
        tick(1200)
        pub_flow.put(wire.encode(flow(1200, 12.0)))
        pub_flow.put(wire.encode(flow(1201, 12.0, dock_id="d2")))  # not ours: dropped
        st = statuses.wait_for(lambda st: st.state == "charging")
        assert st.power_w == 50.0 and st.loss_w == 2.5 and st.energy_stored_j == 90.0
        assert [(s.robot_id, s.depth, s.power_w, s.battery_soc) for s in st.shares] == [
            ("r1", 1, 47.5, 0.5)
        ]
        pub_flow.put(wire.encode(flow(1300, 13.0, supplied_w=0.0)))
        st = statuses.wait_for(lambda st: st.state != "charging")
        assert st.state == "occupied" and st.power_w == 0.0 and st.energy_supplied_j == 100.0
        pub_ev.put(wire.encode(event("uncoupled", 1350, "r1", "d1")))
        statuses.wait_for(lambda st: st.state == "free" and st.occupants == ())
        # garbage on the subscriptions is counted, not fatal
        pub_flow.put(b"\x00garbage")
        assert ask(session, "reserve", op="status").ok
    finally:
        code = proc.stop(signal.SIGTERM)
    assert code == 0, proc.stderr
    stats = proc.stats()
    assert stats["refused"] == 4 and stats["queries"] >= 15
    assert stats["dropped_by_key"][KEYS.dock_flow("d1")] == 2
    assert stats["dropped_by_key"][KEYS.dock_reserve("d1")] == 1
    assert not any(r.ok for r in session.liveliness().get(KEYS.dock_alive("d1"), timeout=1))
    statuses.sub.undeclare()


def refusal(s: zenoh.Session, key: str, fields: dict) -> str:
    """The reason of the ``reply_err`` to a dock request of ``fields`` sent as they
    are (the wire would refuse to build it)."""
    data = msgpack.packb({"type": "dock_request", "schema": 1, **fields})
    for reply in s.get(key, payload=data, timeout=5.0):
        assert reply.ok is None, "a malformed request was answered"
        return wire.decode(wire.ErrorReply, reply.err.payload.to_bytes()).reason
    pytest.fail(f"no reply on {key}")


def test_cli_errors_exit_2(tmp_path):
    world = tmp_path / "dock.toml"
    world.write_text(SCENARIO)
    for argv, words in (
        (["--id", "nope", "--world", str(world)], "--id: no dock 'nope'"),
        (["--id", "d1", "--world", str(tmp_path / "missing.toml")], "--world"),
        (["--id", "d1", "--world", str(world), "--status-hz", "0"], "--status-hz"),
    ):
        p = Proc(cobot_argv("dock", *argv))
        assert p.wait(20) == 2
        p.stop()
        assert words in p.stderr, p.stderr
