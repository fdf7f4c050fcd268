"""A robot's bid (robot_agent.bidding): times against closed forms and the autopilot's
own planner, energy against the power model, declines on the battery."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cobot import wire
from cobot.attainable import analyse
from cobot.state import Reference
from cobot.vehicle import PROPELLER_4IN, space_cobot
from robot_agent.bidding import (
    BidParams,
    Capability,
    EnergyModel,
    Leg,
    QueueState,
    bid,
    bid_reply,
    estimate_route,
    legs_of,
    move_time_s,
)
from robot_agent.trajectory import limits_from_vehicle, plan

VEHICLE = space_cobot("r1")
CAP = Capability.of(VEHICLE)
ENERGY = EnergyModel()
A = 0.5 * analyse(VEHICLE.effectiveness()).F_max / VEHICLE.mass.mass_kg  # the reference's a_max


def test_capability_is_the_attainable_force():
    assert CAP.force_max_n == pytest.approx(analyse(VEHICLE.effectiveness()).F_max, rel=1e-12)
    assert CAP.acceleration_m_s2() == pytest.approx(A, rel=1e-12)
    # 12 kg on board: the same force over 18.05 kg
    assert CAP.acceleration_m_s2(12.0) == pytest.approx(A * 6.05 / 18.05, rel=1e-12)


@pytest.mark.parametrize("d", [0.0, 0.3, 1.0, 1.17, 3.0, 7.5])
def test_move_time_closed_form(d):
    v = 0.5
    t, thrust = move_time_s(d, A, v)
    if d <= v * v / A:
        assert t == pytest.approx(2 * math.sqrt(d / A), rel=1e-12) and thrust == t
    else:
        assert t == pytest.approx(d / v + v / A, rel=1e-12)
        assert thrust == pytest.approx(2 * v / A, rel=1e-12)


@pytest.mark.parametrize("goal", [(0.4, 0.0, 0.0), (1.0, 2.0, 0.5), (-3.0, 1.0, 2.0)])
def test_move_time_equals_the_autopilot_reference(goal):
    """From rest the autopilot's reference is the bang-coast-bang the bid assumes."""
    limits = limits_from_vehicle(VEHICLE, 0.5, 0.5, 1.0)
    start = Reference(np.zeros(3), np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3))
    traj = plan(start, goal, (1.0, 0.0, 0.0, 0.0), limits)
    t, _ = move_time_s(float(np.linalg.norm(goal)), limits.max_acceleration_m_s2, 0.5)
    assert t == pytest.approx(traj.translation.duration_s, rel=1e-9)


def test_route_time_and_energy_by_hand():
    legs = [
        Leg((3.0, 0.0, 1.0)),  # 3 m: trapezoid at 0.5 m/s
        Leg((3.0, 0.0, 0.5), max_speed_m_s=0.05, hold_s=2.0),  # 0.5 m slow approach
        Leg((3.0, 2.0, 0.5), load_kg=4.0),  # 2 m carrying 4 kg
    ]
    est = estimate_route(CAP, ENERGY, (0.0, 0.0, 1.0), legs, dwell_s=10.0)
    a_loaded = A * 6.05 / 10.05
    t1 = 3.0 / 0.5 + 0.5 / A
    t2 = 0.5 / 0.05 + 0.05 / A  # 0.05^2/A = 0.012 m < 0.5 m: trapezoid
    t3 = 2.0 / 0.5 + 0.5 / a_loaded if 2.0 > 0.25 / a_loaded else 2 * math.sqrt(2.0 / a_loaded)
    settle = 0.5
    expect_t = t1 + t2 + t3 + 3 * settle + 2.0 + 10.0
    assert est.time_s == pytest.approx(expect_t, rel=1e-12)
    assert est.end_m == (3.0, 2.0, 0.5)
    # energy: 12 W all the time + rotor power while thrusting
    p1 = CAP.rotor_power_w(6.05 * A)
    p3 = CAP.rotor_power_w(10.05 * a_loaded)
    thrust3 = 2 * 0.5 / a_loaded if 2.0 > 0.25 / a_loaded else t3
    expect_e = 12.0 * expect_t + p1 * (2 * 0.5 / A) + p1 * (2 * 0.05 / A) + p3 * thrust3
    assert est.energy_j == pytest.approx(expect_e, rel=1e-12)


def test_rotor_power_model():
    """u = A^+ [F; 0], P = sum P_rated |u|^1.5 / 0.8 on the worst body axis."""
    pinv = np.linalg.pinv(VEHICLE.effectiveness())
    f = 1.3
    worst = max(
        np.sum(np.abs(pinv @ np.r_[s * f * np.eye(3)[i], 0, 0, 0]) ** 1.5)
        for i in range(3)
        for s in (1, -1)
    )
    assert CAP.rotor_power_w(f) == pytest.approx(
        worst * PROPELLER_4IN.rated_power_w / 0.8, rel=1e-12
    )
    assert 10.0 < CAP.rotor_power_w(6.05 * A) < 6 * PROPELLER_4IN.rated_power_w / 0.8


def _spec(**kw) -> wire.TaskSpec:
    return wire.TaskSpec(task_id="t1", kind=kw.pop("kind", "goto"), **kw)


def test_bid_cost_is_the_completion_time_and_includes_the_queue():
    task = _spec(route_m=((2.0, 0.0, 1.0),), docks_m=((0.0, 0.0, 1.0),), duration_s=5.0)
    b = bid(CAP, ENERGY, task, (0.0, 0.0, 1.0), 0.9)
    t_move = move_time_s(2.0, A, 0.5)[0]
    assert b.ok and b.cost_s == b.eta_s == pytest.approx(t_move + 0.5 + 5.0, rel=1e-12)
    # queued work first: the route starts where the queue ends
    q = QueueState(time_s=20.0, energy_j=500.0, end_m=(2.0, 0.0, 1.0))
    bq = bid(CAP, ENERGY, task, (0.0, 0.0, 1.0), 0.9, q)
    assert bq.eta_s == pytest.approx(20.0 + 0.5 + 5.0, rel=1e-12)
    # the speed cap of the task
    slow = bid(CAP, ENERGY, _spec(route_m=((2.0, 0.0, 1.0),), max_speed_m_s=0.1), (0, 0, 1), 0.9)
    assert slow.eta_s == pytest.approx(move_time_s(2.0, A, 0.1)[0] + 0.5, rel=1e-12)


def test_bid_declines_when_the_battery_cannot_cover_task_dock_trip_and_reserve():
    # an hour of telepresence: 12 W x 3600 s = 43.2 kJ of the 216 kJ pack (20 %)
    task = _spec(
        kind="telepresence", route_m=((2.0, 0.0, 1.0),), duration_s=3600.0, docks_m=((4, 0, 1),)
    )
    need = bid(CAP, ENERGY, task, (0.0, 0.0, 1.0), 1.0).energy_j
    assert need > 1.25 * 12.0 * 3600.0
    frac = need / ENERGY.capacity_j
    ok = bid(CAP, ENERGY, task, (0.0, 0.0, 1.0), 0.15 + frac + 0.01)
    low = bid(CAP, ENERGY, task, (0.0, 0.0, 1.0), 0.15 + frac - 0.01)
    assert ok.ok and ok.soc_after == pytest.approx(0.16, abs=1e-9)
    assert not low.ok and "battery: soc" in low.reason and "reserve" in low.reason
    # the dock trip counts: a dock far away makes the same task too much
    near = bid(CAP, ENERGY, _spec(route_m=((1, 0, 1),), docks_m=((1, 0, 1.5),)), (0, 0, 1), 0.5)
    far = bid(CAP, ENERGY, _spec(route_m=((1, 0, 1),), docks_m=((-3, -2, 4),)), (0, 0, 1), 0.5)
    assert far.energy_j > near.energy_j and far.detail["dock_trip_s"] > near.detail["dock_trip_s"]


def test_a_dock_task_is_declined_only_when_the_dock_is_out_of_reach():
    task = _spec(kind="dock", route_m=((3.0, 0.0, 1.0),), docks_m=((3.0, 0.0, 1.0),))
    e = bid(CAP, ENERGY, task, (0.0, 0.0, 1.0), 1.0).energy_j
    assert bid(CAP, ENERGY, task, (0, 0, 1), 0.05).ok  # below the reserve: still goes
    assert not bid(CAP, ENERGY, task, (0, 0, 1), 0.5 * e / ENERGY.capacity_j).ok


def test_unknown_battery_bids_on_time_and_reply_carries_the_bid():
    task = _spec(route_m=((1.0, 0.0, 1.0),))
    b = bid(CAP, ENERGY, task, (0.0, 0.0, 1.0), None)
    r = bid_reply("r1", "t1", b)
    assert r.ok and r.cost == r.eta_s == b.eta_s and r.robot_id == "r1"
    assert wire.decode(wire.TaskReply, wire.encode(r)) == r
    assert legs_of(task) == [Leg((1.0, 0.0, 1.0))]


def test_energy_model_from_vehicle_extra_and_bad_values():
    from dataclasses import replace

    v = replace(VEHICLE, extra={"battery_capacity_wh": 30.0, "avionics_w": 8.0})
    e = EnergyModel.from_vehicle(v)
    assert e.capacity_wh == 30.0 and e.avionics_w == 8.0 and e.motor_efficiency == 0.8
    with pytest.raises(ValueError, match="capacity_wh"):
        EnergyModel(capacity_wh=0.0)
    with pytest.raises(ValueError, match="trajectory_margin"):
        BidParams(trajectory_margin=2.0)
