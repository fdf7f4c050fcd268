"""A real ``cobot agent`` answers the fleet's ``bid`` and ``assign`` over real Zenoh.

The simulator is played by the test (tests/test_agent.py's :class:`FakeSim`: a
describe queryable, ``Sensors(k)`` with a chosen battery state of charge, an
in-process World for the physics). The agent's bids are compared with
:func:`robot_agent.bidding.bid` computed here from the same position, battery
and queue.
"""

from __future__ import annotations

import math

import pytest
from cobot_procs import wait_until
from test_agent import AgentProc, FakeSim, StatusLog, goto, one_robot_world, task, token_present

from cobot import wire
from cobot.vehicle import space_cobot
from robot_agent.autopilot import Goal
from robot_agent.bidding import (
    Capability,
    EnergyModel,
    Leg,
    QueueState,
    bid,
    estimate_route,
)

pytestmark = pytest.mark.timeout(60)
KEYS = wire.Keys()
CAP = Capability.of(space_cobot("r1"))
ENERGY = EnergyModel()
START = (0.0, 0.0, 1.0)


def spec(kind: str = "goto", route=((2.0, 0.0, 1.0),), duration_s: float = 0.0) -> wire.TaskSpec:
    """What the fleet sends: the route it planned for this robot."""
    n = len(route)
    return wire.TaskSpec(
        task_id="t-000001",
        kind=kind,
        position_m=route[-1] if kind == "goto" else None,
        duration_s=duration_s,
        route_m=route or None,
        leg_max_speed_m_s=(0.0,) * n if n else None,
        leg_load_kg=(0.0,) * n if n else None,
        leg_hold_s=(0.0,) * n if n else None,
        docks_m=((0.0, 0.0, -0.2),),
    )


def test_a_real_agent_bids_declines_on_battery_and_refuses_an_assign_that_no_longer_holds(
    router, session
):
    world = one_robot_world()
    fake = FakeSim(session, world)
    status = StatusLog(session, "r1")
    agent = AgentProc(router, "r1", "--sensor-timeout-s", "0.3")
    soc = {"now": 0.9}

    def fly(n: int) -> None:
        for _ in range(n):
            tick = fake.publish("r1", battery_soc=soc["now"]).tick
            fake.world.step({"r1": fake.wait_motors("r1", tick)})

    def ask(op: str, s: wire.TaskSpec) -> wire.TaskReply:
        return task(session, "r1", op=op, task_id=s.task_id, task=s)

    try:
        assert wait_until(lambda: token_present(session, KEYS.alive("r1")))
        fly(20)
        # Idle at its start: a reachable goto costs the bang-coast-bang time + settle.
        s = spec()
        r = ask("bid", s)
        want = bid(CAP, ENERGY, s, START, 0.9)
        assert r.ok and r.robot_id == "r1" and r.task_id == s.task_id, r
        assert math.isfinite(r.cost) and r.cost == pytest.approx(want.cost_s, rel=1e-6)
        # 2 m at a = 0.5 F_max / m = 0.21 m/s^2, capped at 0.5 m/s: D/v + v/a + 0.5 s settle
        assert 6.5 < r.cost < 7.2 and r.eta_s == r.cost
        assert r.detail["queue_s"] == 0.0 and r.detail["tick"] == 19
        assert r.detail["soc_after"] == pytest.approx(want.soc_after, abs=1e-9)
        # Busy with a goal: the bid starts where that one ends, after its remaining time.
        assert goto(session, "r1", Goal((1.0, 0.0, 1.0), task_id="g1")).ok
        fly(1)
        assert status.wait_for(lambda st: st.tick == 20).goal_position_m == (1.0, 0.0, 1.0)
        r = ask("bid", s)
        q = estimate_route(CAP, ENERGY, world.truth("r1").position_m, [Leg((1.0, 0.0, 1.0))])
        want = bid(CAP, ENERGY, s, START, 0.9, QueueState(q.time_s, q.energy_j, q.end_m))
        assert r.ok and r.detail["queue_s"] == pytest.approx(q.time_s, rel=1e-3)
        assert r.cost == pytest.approx(want.cost_s, rel=1e-3) and r.cost > 9.0
        assert task(session, "r1", op="hold").ok
        fly(5)
        # An hour of telepresence at 16 %: 12 W x 3600 s x 1.25 is 25 % of 60 Wh.
        long_ = spec("telepresence", duration_s=3600.0)
        soc["now"] = 0.16
        fly(2)
        r = ask("bid", long_)
        assert not r.ok and r.reason.startswith("bid: battery: soc 0.160 cannot cover"), r
        assert r.detail["soc_after"] < 0.15
        assert ask("bid", spec()).ok  # a short goto still fits in the reserve
        # It bid at 90 %, then the battery fell: the assign is refused, nothing moves.
        soc["now"] = 0.9
        fly(2)
        assert ask("bid", long_).ok
        soc["now"] = 0.16
        fly(2)
        r = ask("assign", long_)
        assert not r.ok and r.reason.startswith("assign: battery: soc 0.160"), r
        soc["now"] = 0.9
        fly(2)
        before = status.wait_for(lambda st: st.tick is not None and st.tick >= 29)
        r = ask("assign", long_)
        assert r.ok and r.cost == pytest.approx(bid(CAP, ENERGY, long_, START, 0.9).cost_s, 1e-3)
        fly(50)
        after = status.wait_for(lambda st: st.tick is not None and st.tick >= 79)
        # the assign sent it nowhere: the same goal number, holding, no goal
        assert (after.goal_seq, after.goal_state, after.mode) == (before.goal_seq, "none", "hold")
        # No sensors: no bid.
        st = status.wait_for(lambda st: st.mode == "no_sensors", timeout_s=5.0)
        assert st.mode == "no_sensors"
        r = ask("bid", s)
        assert not r.ok and r.reason == "bid: no sensors"
    finally:
        agent.stop_ok()
        status.close()
        fake.close()
