"""fleet.charging against hand-computed figures (pure)."""

from __future__ import annotations

import math

import pytest

from cobot.energy import Capability, EnergyModel, Leg, estimate_route
from cobot.vehicle import space_cobot
from fleet import charging as ch

CAP = Capability.of(space_cobot("r"))
EN = EnergyModel(capacity_wh=2.0)  # the busy day's 2 Wh: 7200 J
C = EN.capacity_j
P = ch.ChargeParams(detour_m=0.0)  # blocked approach: 30 s of avionics, 360 J
A1 = (-3.0, -2.0, 0.0)
A2 = (3.0, 2.0, 0.0)
SETTLE_J = EN.avionics_w * 0.5  # a zero-length leg still settles 0.5 s


def robot(rid: str, soc: float, at: tuple = A1, **kw: object) -> ch.RobotEnergy:
    return ch.RobotEnergy(rid, at, soc, CAP, EN, **kw)  # type: ignore[arg-type]


def dock(did: str = "dock1", at: tuple = A1, holder: str | None = None) -> ch.DockEnergy:
    return ch.DockEnergy(did, at, 150.0, True, holder)


def test_dock_power_and_charge_time() -> None:
    assert ch.dock_charge_w(200.0, 0.95, 150.0) == pytest.approx(150.0)
    assert ch.dock_charge_w(100.0, 0.95, 150.0, 0.9) == pytest.approx((95.0 - 12.0) * 0.9)
    assert ch.dock_charge_w(10.0, 0.95, 150.0) == 0.0
    assert ch.charge_time_s(0.3, 0.9, C, 150.0) == pytest.approx(0.6 * 7200 / 150)
    assert ch.charge_time_s(0.9, 0.3, C, 150.0) == 0.0
    assert ch.charge_time_s(0.3, 0.9, C, 0.0) == math.inf


def test_need_at_the_approach_is_the_blocked_approach_and_the_margin() -> None:
    r = robot("r1", 0.5)
    n = ch.dock_need(r, dock(), 0.0, P)
    assert n.route_j == pytest.approx(SETTLE_J)
    assert n.blocked_j == pytest.approx(360.0)
    assert n.need_j == pytest.approx(1.25 * (SETTLE_J + 360.0))
    assert n.threshold_soc == pytest.approx(n.need_j / C + 0.05)
    # the detour is the bids' rest-to-rest move of detour_m
    far = ch.dock_need(r, dock(), 0.0, ch.ChargeParams(detour_m=2.0))
    move = estimate_route(CAP, EN, (0, 0, 0), [Leg((2.0, 0.0, 0.0))]).energy_j
    assert far.blocked_j == pytest.approx(360.0 + move)
    # committed work counts first and the trip starts where it ends
    busy = robot("r1", 0.5, (0.0, 0.0, 0.0), committed_j=500.0, end_m=A2, committed_s=40.0)
    trip = estimate_route(CAP, EN, A2, [Leg(A1)]).energy_j
    nb = ch.dock_need(busy, dock(), 0.0, P)
    assert nb.route_j == pytest.approx(trip)
    assert nb.need_j == pytest.approx(1.25 * (500.0 + trip + 360.0))


def test_a_busy_dock_raises_the_threshold_by_the_wait() -> None:
    """A holder charging 0.3 -> 0.9 at 150 W: 28.8 s + 20 s overhead of hovering."""
    holder = robot("h", 0.3, mode="charging", dock_id="dock1", charge_to_soc=0.9)
    r = robot("r1", 0.5)
    free = ch.FleetSnapshot(0.0, (r,), (dock(),))
    busy = ch.FleetSnapshot(0.0, (r, holder), (dock(holder="h"),))
    (nf,) = ch.charge_threshold(r, free, P)
    (nb,) = ch.charge_threshold(r, busy, P)
    wait = 0.6 * C / 150.0 + 20.0
    assert nb.wait_s == pytest.approx(wait)
    assert nb.threshold_soc - nf.threshold_soc == pytest.approx(1.25 * 12.0 * wait / C)
    # arriving later (committed work) waits less
    late = robot("r1", 0.5, committed_s=30.0)
    (nl,) = ch.charge_threshold(late, ch.FleetSnapshot(0.0, (late, holder), busy.docks), P)
    assert nl.wait_s == pytest.approx(wait - 30.0)


def test_levels() -> None:
    snap = ch.FleetSnapshot(0.0, (), (dock(),))
    least = 1.25 * (SETTLE_J + 360.0) / C + 0.05  # = the threshold with no queue
    look = P.draw_w * P.horizon_s / C

    def level(soc: float) -> str:
        return ch.energy_state(robot("r", soc), snap, P).level

    assert level(least - 0.05 - 1e-6) == "stranded"
    assert level(least + 0.03 - 1e-6) == "alarm"
    # the threshold keeps the alarm band above the need: charge before the alarm
    assert level(least + 0.03 + 1e-6) == "charge"
    assert level(least + 0.06 - 1e-6) == "charge"
    assert level(least + 0.06 + 1e-6) == "soon"
    assert level(least + 0.06 + look - 1e-6) == "soon"
    assert level(least + 0.06 + look + 1e-6) == "ok"
    assert ch.energy_state(robot("r", 0.5), snap, P).threshold_soc == pytest.approx(least + 0.06)
    st = ch.energy_state(robot("r", 0.1, mode="charging", dock_id="dock1"), snap, P)
    assert st.level == "ok" and st.reason == "charging"
    assert ch.charge_priority("alarm") > ch.charge_priority("charge") > ch.charge_priority("ok")


def test_plan_queues_one_dock_in_order_of_urgency() -> None:
    """Two low robots, one dock: the alarm first (though its id is higher), the other
    after its charge and the overhead; a third, well charged, gets no slot."""
    least = 1.25 * (SETTLE_J + 360.0) / C + 0.05
    a = robot("a", least + 0.05)  # charge, not alarm
    z = robot("z", least + 0.01)  # alarm
    full = robot("m", 0.95)
    plan = ch.plan_charging(ch.FleetSnapshot(10.0, (a, z, full), (dock(),)), P)
    assert [s.robot_id for s in plan.slots] == ["z", "a"]
    sz, sa = plan.slots
    assert sz.level == "alarm" and sz.reachable and sz.position == 0
    assert sz.arrive_s == pytest.approx(10.5) and sz.start_s == pytest.approx(10.5)
    assert sz.arrive_soc == pytest.approx(z.soc - 1.25 * (SETTLE_J + 360.0) / C)
    assert sz.end_s == pytest.approx(10.5 + (0.9 - sz.arrive_soc) * C / 150.0)
    assert sa.position == 1 and sa.start_s == pytest.approx(sz.end_s + 20.0)
    assert plan.queues == (ch.DockQueue("dock1", ("z", "a"), sa.end_s + 20.0),)
    assert plan.slot("m") is None and plan.state("m").level == "ok"  # type: ignore[union-attr]


def test_plan_spreads_over_docks_and_keeps_the_holder_first() -> None:
    holder = robot("h", 0.3, mode="charging", dock_id="dock1", charge_to_soc=0.9)
    r = robot("r", 0.35, at=A1)  # at dock1's approach, but dock1 is busy
    snap = ch.FleetSnapshot(0.0, (holder, r), (dock(holder="h"), dock("dock2", A2)))
    plan = ch.plan_charging(snap, P)
    (s,) = plan.slots
    # dock2 is ~7.2 m away: its trip costs less than the 48.8 s wait at dock1
    trip = estimate_route(CAP, EN, A1, [Leg(A2)])
    assert s.dock_id == "dock2" and s.arrive_s == pytest.approx(trip.time_s)
    assert s.reachable
    assert dict((q.dock_id, q.robots) for q in plan.queues) == {"dock1": ("h",), "dock2": ("r",)}


def test_a_robot_that_cannot_reach_any_dock_is_stranded_and_unreachable() -> None:
    r = robot("r", 0.01, at=(0.0, 0.0, 0.0))
    plan = ch.plan_charging(ch.FleetSnapshot(0.0, (r,), (dock(), dock("dock2", A2))), P)
    assert plan.state("r").level == "stranded"  # type: ignore[union-attr]
    (s,) = plan.slots
    assert not s.reachable and s.arrive_soc < 0.05


def test_params_are_checked() -> None:
    with pytest.raises(ValueError, match="blocked_s"):
        ch.ChargeParams(blocked_s=-1.0)
    with pytest.raises(ValueError, match="charge_band_soc"):
        ch.ChargeParams(charge_band_soc=0.01)
    with pytest.raises(ValueError, match="energy_margin"):
        ch.ChargeParams(energy_margin=0.5)
