"""A stack's leader bids with the stack: its mass, its combined force, each battery's share.

Pure parts against analytic results (robot_agent.bidding.StackBidding, bid_stack),
then a real leader agent over real Zenoh with the simulator played by the test (a
welded MuJoCo World of two robots and a 12 kg payload; the coupling in every
Sensors as the sim sends it).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from cobot_procs import wait_until
from test_agent import KEYS, AgentProc, StatusLog, task, token_present
from test_agent_bidding import spec
from test_docking import world_coupling
from test_stack import Allocations, H, StackSim, coupling, payload_vehicle, stop_stack

from cobot import wire
from cobot.attainable import analyse
from cobot.vehicle import space_cobot
from robot_agent.bidding import (
    BidParams,
    Capability,
    EnergyModel,
    Leg,
    StackBidding,
    bid,
    bid_stack,
    move_time_s,
)
from robot_agent.stack import build_stack
from sim.config import WorldConfig
from sim.world import World

pytestmark = pytest.mark.timeout(90)

V = space_cobot()
SOLO = Capability.of(V)
ENERGY = EnergyModel()
PAYLOAD_KG = 12.0
PAYLOAD_R = 0.15
START = (0.0, 0.0, 1.0)


def pair():
    c = coupling(("a", "b"), ("robot", "robot"), [(0, 0, 0), (0, 0, H)])
    return build_stack(c, "a", {"a": V, "b": V})


def pair_with_payload():
    """b on a's top port, a 12 kg sphere on a's bottom port (its grip on the port)."""
    c = coupling(
        ("a", "b", "p"),
        ("robot", "robot", "payload"),
        [(0, 0, 0), (0, 0, H), (0.0, 0.0, -H / 2 - PAYLOAD_R)],
    )
    return build_stack(c, "a", {"a": V, "b": V, "p": payload_vehicle(PAYLOAD_KG, PAYLOAD_R)})


def test_two_bare_robots_bid_the_solo_time_with_each_battery_paying_a_2_to_the_minus_1_5_share():
    """Twice the force for twice the mass: the same acceleration, so the same
    rest-to-rest time. Each robot drives half the force on its own six rotors:
    |u_i| halves, so its rotor power is 2^-1.5 of the solo robot's for the same
    stack force, and the two shares add up to the whole matrix's figure."""
    m = pair()
    sb = StackBidding.of("stack-a", "a", m.assembly, {"a": ENERGY, "b": ENERGY})
    lead = sb.leader
    assert sb.robots == ("a", "b") and sb.n_members == 2
    assert lead.mass_kg == pytest.approx(2 * SOLO.mass_kg, abs=1e-12)
    assert lead.force_max_n / SOLO.force_max_n == pytest.approx(2.0, abs=1e-7)
    assert lead.acceleration_m_s2() == pytest.approx(SOLO.acceleration_m_s2(), rel=1e-7)
    assert lead.power_coeff_w == pytest.approx(SOLO.power_coeff_w / 2**1.5, rel=1e-9)
    assert sb.capabilities["b"].power_coeff_w == pytest.approx(lead.power_coeff_w, rel=1e-9)
    whole = Capability.from_effectiveness(m.assembly.effectiveness(), lead.mass_kg, ENERGY)
    assert whole.power_coeff_w == pytest.approx(2 * lead.power_coeff_w, rel=1e-9)
    s = spec()
    solo = bid(SOLO, ENERGY, s, START, 0.9)
    both = bid_stack(sb, s, START, {"a": 0.9, "b": 0.9})
    assert both.ok and both.cost_s == pytest.approx(solo.cost_s, rel=1e-7)
    assert both.detail["stack_robots"] == 2 and both.detail["members_checked"] == 1
    assert both.reason.startswith("stack stack-a (2 robots, 2 members, 12.1 kg)")
    # The leader's energy: avionics all the time, its share of the rotors while thrusting.
    a = lead.acceleration_m_s2()
    t, thrust = move_time_s(2.0, a, 0.5)
    t_dock, thrust_dock = move_time_s(math.dist((2.0, 0.0, 1.0), (0.0, 0.0, -0.2)), a, 0.5)
    force = lead.mass_kg * a
    e = ENERGY.avionics_w * (t + t_dock + 1.0) + lead.power_coeff_w * force**1.5 * (
        thrust + thrust_dock
    )
    assert both.energy_j == pytest.approx(1.25 * e, rel=1e-9)
    assert both.soc_after == pytest.approx(0.9 - 1.25 * e / ENERGY.capacity_j, abs=1e-12)


def test_a_declared_payload_slows_the_stack_to_f_max_over_the_total_mass():
    """a + b + 12 kg: a = 0.5 F_max / (2 m + 12) with the F_max of the combined matrix
    about the combined centre of mass (below the rotors' planes: less than twice one
    robot's); the bid's route time is move_time_s at that a plus the settle, to 1e-9."""
    m = pair_with_payload()
    sb = StackBidding.of("stack-a", "a", m.assembly, {})
    lead = sb.leader
    assert sb.n_members == 3 and sb.robots == ("a", "b")
    total = 2 * SOLO.mass_kg + PAYLOAD_KG
    assert lead.mass_kg == pytest.approx(total, abs=1e-12)
    f_max = analyse(m.assembly.effectiveness()).F_max
    assert lead.force_max_n == pytest.approx(f_max, rel=1e-12)
    assert 1.5 * SOLO.force_max_n < f_max < 2 * SOLO.force_max_n  # 4.46 N vs 2.58 alone
    a = 0.5 * f_max / total
    assert lead.acceleration_m_s2() == pytest.approx(a, rel=1e-12)
    for d in (0.1, 2.0, 4.0):  # a triangle and two trapezoids
        s = spec(route=((START[0] + d, 0.0, 1.0),))
        b = bid_stack(sb, s, START, {"a": 0.9, "b": 0.9})
        want = move_time_s(d, a, 0.5)[0] + BidParams().settle_s
        assert b.ok and abs(b.detail["route_s"] - want) < 1e-9, (d, b.detail["route_s"], want)
        assert b.cost_s > bid(SOLO, ENERGY, s, START, 0.9).cost_s + 0.1
    # The payload sits under a: a's rotors work harder than b's along the worst axis.
    assert lead.power_coeff_w > 2 * sb.capabilities["b"].power_coeff_w
    # A queue of goals is flown by the stack first, at the stack's acceleration.
    b = bid_stack(sb, spec(), START, {"a": 0.9}, [Leg((1.0, 0.0, 1.0))])
    q = move_time_s(1.0, a, 0.5)[0] + 0.5
    assert b.detail["queue_s"] == pytest.approx(q, rel=1e-12)
    assert b.detail["route_s"] == pytest.approx(move_time_s(1.0, a, 0.5)[0] + 0.5, rel=1e-12)


def test_a_member_that_cannot_cover_its_share_declines_the_stack_s_bid():
    sb = StackBidding.of("stack-a", "a", pair().assembly, {})
    hour = spec(duration_s=3600.0, kind="telepresence")  # 12 W x 1 h x 1.25: 25 % each
    ok = bid_stack(sb, hour, START, {"a": 0.9, "b": 0.5})
    assert ok.ok and ok.detail["member_soc_after_min"] == pytest.approx(0.5 - 0.25, abs=0.01)
    low = bid_stack(sb, hour, START, {"a": 0.9, "b": 0.3})
    assert not low.ok and low.cost_s == ok.cost_s
    assert low.reason.startswith("stack stack-a (2 robots, 2 members, 12.1 kg): member b's ")
    assert "battery: soc 0.300 cannot cover" in low.reason
    assert low.soc_after == pytest.approx(ok.soc_after, abs=1e-12)  # the leader's own
    # b's charge not known: not checked, and said so; the leader's own low: declined.
    unknown = bid_stack(sb, hour, START, {"a": 0.9})
    assert unknown.ok and unknown.detail["members_unknown"] == 1
    assert unknown.detail["members_checked"] == 0
    lead_low = bid_stack(sb, hour, START, {"a": 0.3, "b": 0.9})
    assert not lead_low.ok and "(2 robots, 2 members, 12.1 kg): battery: soc 0.300" in (
        lead_low.reason
    )


def test_capability_from_an_effectiveness_matrix_checks_its_input():
    a = V.effectiveness()
    same = Capability.from_effectiveness(a, V.mass.mass_kg, ENERGY)
    assert same == SOLO
    with pytest.raises(ValueError, match="rank 5 < 6"):
        Capability.from_effectiveness(a[:, :5], 6.05, ENERGY)
    with pytest.raises(ValueError, match="6 x N"):
        Capability.from_effectiveness(a[:5], 6.05, ENERGY)
    with pytest.raises(ValueError, match="mass_kg"):
        Capability.from_effectiveness(a, 0.0, ENERGY)
    with pytest.raises(ValueError, match="own_columns"):
        Capability.from_effectiveness(a, 6.05, ENERGY, [0, 6])
    m = pair()
    with pytest.raises(ValueError, match="leader 'c' has no rotors"):
        StackBidding.of("stack-a", "c", m.assembly, {})


# ---------------------------------------------------------------------------
# A real leader over Zenoh
# ---------------------------------------------------------------------------


class PayloadStackSim(StackSim):
    """:class:`StackSim` with a 12 kg payload welded to a's bottom port: the describe
    names it (declared mass) and each robot's battery; Sensors carry the whole stack's
    coupling and each robot's state of charge."""

    def __init__(self, session, world: World, soc: dict[str, float]) -> None:
        super().__init__(session, world)
        self.soc = soc

    def coupling(self) -> wire.Coupling:
        return world_coupling(self.world, "a")


def payload_stack_world() -> World:
    """a's top on b's bottom, a's bottom on a 12 kg sphere's grip: one step couples all."""
    w = World(WorldConfig())
    w.add_robot("a", space_cobot("a"), [0.0, 0.0, 1.0])
    w.add_robot("b", space_cobot("b"), [0.0, 0.0, 1.0 + H + 1e-4])
    w.add_payload("p", PAYLOAD_KG, PAYLOAD_R, [0.0, 0.0, 1.0 - H / 2 - PAYLOAD_R - 1e-4])
    w.set_armed("a", ("top", "bottom"))
    w.set_armed("b", ("bottom",))
    w.step()
    st = w.stack("a")
    assert st is not None and st.members == ("a", "b", "p"), st
    return w


def test_a_real_stack_leader_bids_the_stack_s_time_and_checks_its_member(router, session):
    """a leads a, b and the 12 kg payload: its bid is bid_stack of the stack it flies
    (slower than a solo robot's by the payload), built once for several bids; b
    declines naming its leader; an hour's telepresence is declined on b's battery."""
    soc = {"a": 0.9, "b": 0.3}
    world = payload_stack_world()
    sim = PayloadStackSim(session, world, soc)
    status = {r: StatusLog(session, r) for r in "ab"}
    allocs = Allocations(session, "stack-a")
    agents = {r: AgentProc(router, r, "--neighbour-wait-ms", "20000") for r in "ab"}
    try:
        assert wait_until(lambda: all(token_present(session, KEYS.alive(r)) for r in "ab"), 20)
        sim.fly(20, ("a", "b"))
        c = world_coupling(world, "a")
        vehicles = {r: world.body_vehicle(r) for r in ("a", "b", "p")}
        model = build_stack(c, "a", vehicles)
        sb = StackBidding.of("stack-a", "a", model.assembly, {}, 3)
        s = spec()
        replies = [task(session, "a", op="bid", task_id=s.task_id, task=s) for _ in range(3)]
        start = world.truth("a").position_m
        want = bid_stack(sb, s, start, soc)
        solo = bid(SOLO, ENERGY, s, start, 0.9)
        for r in replies:
            assert r.ok and r.cost == pytest.approx(want.cost_s, rel=1e-6), (r, want)
        r = replies[0]
        assert r.reason.startswith("stack stack-a (2 robots, 3 members, 24.1 kg)"), r
        assert r.detail["stack_id"] == "stack-a" and r.detail["stack_members"] == 3
        assert r.detail["stack_mass_kg"] == pytest.approx(24.1, abs=1e-9)
        assert r.detail["members_checked"] == 1
        assert r.detail["member_soc_after_min"] == pytest.approx(
            want.detail["member_soc_after_min"]
        )
        assert r.cost > solo.cost_s + 1.0, (r.cost, solo.cost_s)  # the 12 kg: 9.8 vs 6.8 s
        m = task(session, "b", op="bid", task_id=s.task_id, task=s)
        assert not m.ok and m.reason == "bid: stacked in stack-a: leader a bids"
        hour = spec(duration_s=3600.0, kind="telepresence")
        d = task(session, "a", op="bid", task_id=hour.task_id, task=hour)
        assert not d.ok and "member b's battery: soc 0.300 cannot cover" in d.reason, d
        assert bid(SOLO, ENERGY, hour, start, 0.9).ok  # a alone would have taken it
    finally:
        stats = stop_stack(sim, status, allocs, agents)
    assert stats["a"]["bid_capability_builds"] == 2  # solo once, the stack once
    assert np.isfinite(world.truth("a").position_m).all()
