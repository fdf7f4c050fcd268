"""Stacks: the pure parts (leader, combined vehicle, shares, goals carried over) and a
two-robot stack flown in-process (World with a weld + Autopilots), through a leader
change, a member loss and the uncoupling."""

from __future__ import annotations

import math
import signal

import numpy as np
import pytest
import zenoh
from cobot_procs import wait_until
from test_agent import BLOCK, KEYS, AgentProc, FakeSim, StatusLog, goto, task, token_present
from test_docking import world_coupling

from cobot import net, so3, wire
from cobot.attainable import analyse
from cobot.scenario import ModuleBox
from cobot.vehicle import MassProperties, Port, Vehicle, space_cobot
from robot_agent.autopilot import Autopilot, AutopilotParams, Goal, envelope_radius_m
from robot_agent.stack import (
    build_stack,
    elect_leader,
    is_anchored,
    join_commands,
    reexpress_pose,
    relative_pose,
    split_commands,
)
from sim.config import WorldConfig
from sim.world import World

H = 0.28  # the Space CoBot's height: port to port


def quat_deg(rpy: tuple[float, float, float]) -> tuple[float, ...]:
    return tuple(so3.rot_to_quat(so3.euler_xyz_to_rot(rpy)).tolist())


def coupling(
    members: tuple[str, ...],
    kinds: tuple[str, ...],
    positions: list[tuple[float, float, float]],
    quats: list[tuple[float, ...]] | None = None,
) -> wire.Coupling:
    return wire.Coupling(
        stack_id=f"stack-{members[0]}",
        members=members,
        member_kinds=kinds,
        member_position_m=tuple(positions),
        member_quat_wxyz=tuple(quats or [(1.0, 0.0, 0.0, 0.0)] * len(members)),
    )


def payload_vehicle(mass_kg: float, radius_m: float) -> Vehicle:
    return Vehicle(
        "payload",
        MassProperties.solid_sphere(mass_kg, radius_m),
        ports=(Port("grip", (0.0, 0.0, radius_m), (0.0, 0.0, 1.0)),),
        radius_m=radius_m,
        height_m=2 * radius_m,
    )


# ---------------------------------------------------------------------------
# Pure parts
# ---------------------------------------------------------------------------


def test_leader_is_the_lowest_live_robot_id():
    c = coupling(("a", "b", "c", "p"), ("robot", "robot", "robot", "payload"), [(0, 0, 0)] * 4)
    assert elect_leader(c, {"a", "b", "c"}) == "a"
    assert elect_leader(c, {"b", "c", "p"}) == "b"  # a's token gone; a payload never leads
    assert elect_leader(c, {"c"}) == "c"
    assert elect_leader(c, set()) is None
    assert not is_anchored(c)
    d = coupling(("d1", "r1"), ("dock", "robot"), [(0, 0, 0), (0, 0, 0.5)])
    assert is_anchored(d) and elect_leader(d, {"r1"}) == "r1"


def test_two_space_cobots_stacked_have_twice_the_force_and_the_same_acceleration():
    """Top to bottom, the stack's 6 x 12 matrix attains exactly twice one robot's force
    in every direction (cobot.attainable); twice the mass, so the same acceleration."""
    v = space_cobot()
    c = coupling(("a", "b"), ("robot", "robot"), [(0, 0, 0), (0, 0, H)])
    m = build_stack(c, "a", {"a": v, "b": v})
    assert m.assembly.effectiveness().shape == (6, 12)
    assert m.assembly.rotor_owner == ("a",) * 6 + ("b",) * 6
    one, two = analyse(v.effectiveness()), analyse(m.assembly.effectiveness())
    assert abs(two.F_max / one.F_max - 2.0) < 1e-7
    assert abs(m.assembly.mass.mass_kg - 2 * 6.05) < 1e-12
    np.testing.assert_allclose(m.com_m, (0, 0, H / 2), atol=1e-12)
    # about the middle: each robot's envelope centre is h/2 away
    assert abs(m.radius_m - (H / 2 + envelope_radius_m(v))) < 1e-12
    assert abs(m.origin_radius_m - (H + envelope_radius_m(v))) < 1e-12
    # the same stack seen from b: b's rotors first, centre of mass below b
    mb = build_stack(c, "b", {"a": v, "b": v})
    assert mb.assembly.rotor_owner == ("b",) * 6 + ("a",) * 6
    np.testing.assert_allclose(mb.com_m, (0, 0, -H / 2), atol=1e-12)


def test_dead_members_count_as_mass_unknown_payloads_not_at_all():
    v = space_cobot()
    c = coupling(
        ("a", "b", "p", "q"),
        ("robot", "robot", "payload", "payload"),
        [(0, 0, 0), (0, 0, H), (0.0, 0.0, -0.29), (0.5, 0, 0)],
    )
    m = build_stack(c, "a", {"a": v, "b": v, "p": payload_vehicle(4.0, 0.15)}, live={"a"})
    assert m.live == ("a",) and m.dropped == ("b",) and m.unknown == ("q",)
    assert m.assembly.effectiveness().shape == (6, 6)
    assert abs(m.assembly.mass.mass_kg - (2 * 6.05 + 4.0)) < 1e-12
    with pytest.raises(ValueError, match="not a member"):
        build_stack(c, "zz", {"a": v})
    with pytest.raises(ValueError, match="vehicle of 'a'"):
        build_stack(c, "a", {"b": v})


def test_shares_split_and_join_back():
    v = space_cobot()
    c = coupling(("a", "b"), ("robot", "robot"), [(0, 0, 0), (0, 0, H)])
    m = build_stack(c, "b", {"a": v, "b": v})
    u = np.linspace(-0.5, 0.6, 12)
    shares = split_commands(m, u)
    assert shares == {"b": tuple(u[:6]), "a": tuple(u[6:])}
    np.testing.assert_array_equal(join_commands(m, shares), u)
    np.testing.assert_array_equal(join_commands(m, {"a": shares["a"]})[:6], 0.0)
    with pytest.raises(ValueError, match="expected 12"):
        split_commands(m, u[:5])
    with pytest.raises(ValueError, match="a: 2 commands for 6 rotors"):
        join_commands(m, {"a": (0.0, 0.0)})


@pytest.mark.parametrize("rpy", [(0, 0, 0), (30, -60, 120), (180, 0, 45)])
def test_a_goal_for_the_old_leader_is_re_expressed_for_the_new_one(rpy):
    """Poses in members[0]'s frame (here a is turned and offset from b): the old leader's
    goal pose composed with the fixed relative pose is the new leader's, exactly."""
    qa = quat_deg((10, 20, 30))
    qb = quat_deg((-90, 0, 15))
    c = coupling(("a", "b"), ("robot", "robot"), [(0, 0, 0), (0.1, -0.2, 0.3)], [qa, qb])
    t, r = relative_pose(c, "a", "b")
    ra = so3.quat_to_rot(qa)
    np.testing.assert_allclose(t, ra.T @ np.array([0.1, -0.2, 0.3]), atol=1e-12)
    goal_q = quat_deg(rpy)
    p, q = reexpress_pose(c, "a", "b", (1.0, 2.0, 3.0), goal_q)
    rg = so3.quat_to_rot(goal_q)
    np.testing.assert_allclose(p, np.array([1.0, 2.0, 3.0]) + rg @ t, atol=1e-12)
    np.testing.assert_allclose(so3.quat_to_rot(q), rg @ r, atol=1e-12)
    # and back
    p2, q2 = reexpress_pose(c, "b", "a", p, q)
    np.testing.assert_allclose(p2, (1.0, 2.0, 3.0), atol=1e-12)
    np.testing.assert_allclose(so3.quat_to_rot(q2), rg, atol=1e-12)


# ---------------------------------------------------------------------------
# In-process flight: two robots welded top to bottom
# ---------------------------------------------------------------------------


def stacked_world() -> tuple[World, wire.Coupling]:
    """a's top port against b's bottom port, both armed: the world's coupling rule joins
    them at the first step (a stack of the simulator's own, with its link)."""
    w = World(WorldConfig())
    w.add_robot("a", space_cobot("a"), [0.0, 0.0, 1.0])
    w.add_robot("b", space_cobot("b"), [0.0, 0.0, 1.0 + H + 1e-4])
    w.set_armed("a", ("top",))
    w.set_armed("b", ("bottom",))
    events = w.step()
    assert [e.kind for e in events] == ["coupled"], events
    c = world_coupling(w, "a")
    assert c is not None and c.members == ("a", "b")
    np.testing.assert_allclose(c.member_position_m[1], (0, 0, H + 1e-4), atol=1e-9)
    return w, c


def stack_autopilot(model) -> Autopilot:
    return Autopilot(model.assembly, AutopilotParams(), ModuleBox(), radius_m=model.radius_m)


def fly_stack(world, ap, model, leader, seconds, dead=()):
    """The leader flies the stack; each live robot commands only its share."""
    outs = []
    for _ in range(int(round(seconds / world.config.control_period_s))):
        s = world.sensors(leader)
        out = ap.update(s.time_s, s.state)
        shares = split_commands(model, out.commands)
        cmds = {r: np.array(u) for r, u in shares.items()}
        for r in dead:
            cmds[r] = np.zeros(6)
        world.step(cmds)
        outs.append(out)
    return outs


def test_a_stack_flies_to_a_goal_as_one_vehicle():
    world, c = stacked_world()
    vs = {"a": space_cobot("a"), "b": space_cobot("b")}
    m = build_stack(c, "a", vs)
    ap = stack_autopilot(m)
    goal = Goal((1.0, 0.5, 1.2), quat_deg((0, 0, 45)), hold_s=0.3)
    ap.goto(goal)
    outs = fly_stack(world, ap, m, "a", 14.0)
    assert outs[-1].goal_state == "reached"
    ta = world.truth("a")
    assert np.linalg.norm(ta.position_m - goal.position_m) < 2e-3
    assert so3.rotation_angle(goal.rotation.T @ ta.rotation) < math.radians(0.2)
    # b sits where the weld holds it, h above a along a's body z
    np.testing.assert_allclose(
        world.truth("b").position_m, ta.position_m + ta.rotation @ [0, 0, H + 1e-4], atol=1e-3
    )
    # the reference kept within the stack's limits (twice the force, twice the mass)
    solo = Autopilot(vs["a"], AutopilotParams(), ModuleBox())
    assert abs(ap.limits.max_acceleration_m_s2 - solo.limits.max_acceleration_m_s2) < 1e-9
    acc = max(np.linalg.norm(o.reference.acceleration_m_s2) for o in outs)
    assert acc <= ap.limits.max_acceleration_m_s2 + 1e-12
    assert max(o.saturation for o in outs) < 1.0


def test_the_next_robot_takes_over_with_the_goals_re_expressed():
    """Half-way the leader is gone: b builds the stack in its own frame, re-expresses a's
    goal for its own body frame and the stack still reaches a's goal."""
    world, c = stacked_world()
    vs = {"a": space_cobot("a"), "b": space_cobot("b")}
    ma = build_stack(c, "a", vs)
    ap = stack_autopilot(ma)
    goal = Goal((0.8, -0.4, 1.3), quat_deg((0, 0, -30)), hold_s=0.3)
    ap.goto(goal)
    fly_stack(world, ap, ma, "a", 3.0)
    # b takes over: a's rotors dropped (its agent is gone), b's frame
    mb = build_stack(c, "b", vs, live={"b"})
    assert mb.dropped == ("a",)
    bp = Autopilot(mb.assembly, AutopilotParams(), ModuleBox(), radius_m=mb.radius_m)
    p, q = reexpress_pose(c, "a", "b", goal.position_m, goal.quat_wxyz)
    bp.goto(Goal(tuple(p.tolist()), tuple(q.tolist()), hold_s=0.3))
    outs = fly_stack(world, bp, mb, "b", 22.0, dead=("a",))
    assert outs[-1].goal_state == "reached"
    ta = world.truth("a")
    assert np.linalg.norm(ta.position_m - goal.position_m) < 5e-3
    assert so3.rotation_angle(goal.rotation.T @ ta.rotation) < math.radians(0.5)


def test_member_loss_re_allocates_without_its_rotors():
    """b's agent dies in flight: the leader re-plans from its current reference with the
    limits of a's 6 rotors alone about the stack's centre of mass (less than half: a's
    force acts h/2 off the centre of mass, and its torque must be cancelled too) and
    the stack still reaches the goal; the reference does not jump at the change."""
    world, c = stacked_world()
    vs = {"a": space_cobot("a"), "b": space_cobot("b")}
    m = build_stack(c, "a", vs)
    ap = stack_autopilot(m)
    goal = Goal((1.0, 0.0, 1.0), hold_s=0.3)
    ap.goto(goal)
    before = fly_stack(world, ap, m, "a", 2.0)
    a_full = ap.limits.max_acceleration_m_s2
    m2 = build_stack(c, "a", vs, live={"a"})
    ap.set_vehicle(m2.assembly, m2.radius_m)
    a_half = 0.5 * analyse(m2.assembly.effectiveness()).F_max / m2.assembly.mass.mass_kg
    assert abs(ap.limits.max_acceleration_m_s2 - a_half) < 1e-12 and a_half < a_full / 2
    after = fly_stack(world, ap, m2, "a", 25.0, dead=("b",))
    r0, r1 = before[-1].reference, after[0].reference
    v_max = ap.limits.max_speed_m_s
    assert np.linalg.norm(r1.position_m - r0.position_m) <= v_max * 0.01 + 1e-12  # one tick
    assert np.linalg.norm(r1.velocity_m_s - r0.velocity_m_s) < a_full * 0.01 + 1e-9
    assert max(np.linalg.norm(o.reference.acceleration_m_s2) for o in after) <= a_half + 1e-12
    assert after[-1].goal_state == "reached" and after[-1].goal_seq == 1
    assert np.linalg.norm(world.truth("a").position_m - goal.position_m) < 5e-3


def test_uncoupling_returns_both_to_solo_without_a_jolt():
    """The stack cruises, the simulator uncouples it with a 5 cm/s push: each robot
    flies its own vehicle again and holds from its current estimate. The commanded
    acceleration (R F / m) stays within the solo robot's trajectory limit
    a_max = 0.5 F_max / m: at the hand-over the reference starts at the estimate (no
    error) and brakes at a_max, and with the exact model the feedback adds only the
    discretisation error."""
    world, c = stacked_world()
    vs = {"a": space_cobot("a"), "b": space_cobot("b")}
    m = build_stack(c, "a", vs)
    ap = stack_autopilot(m)
    ap.goto(Goal((2.0, 1.0, 1.0)))
    fly_stack(world, ap, m, "a", 4.0)
    speed = float(np.linalg.norm(world.truth("a").velocity_m_s))
    assert speed > 0.3  # cruising
    events = world.uncouple("a", separation_m_s=0.05, requester="a")
    assert [e.kind for e in events] == ["uncoupled"]
    # the push: a and b's port points part at 5 cm/s along a's z, half each
    va, vb = world.truth("a").velocity_m_s, world.truth("b").velocity_m_s
    np.testing.assert_allclose((vb - va) @ world.truth("a").rotation[:, 2], 0.05, atol=1e-9)
    aps = {"a": ap, "b": Autopilot(vs["b"], AutopilotParams(), ModuleBox())}
    ap.set_vehicle(vs["a"])
    for p in aps.values():
        p.hold()
    a_max = aps["a"].limits.max_acceleration_m_s2
    worst = 0.0
    for _ in range(800):
        cmds = {}
        for r, p in aps.items():
            s = world.sensors(r)
            out = p.update(s.time_s, s.state)
            acc = s.state.rotation @ out.wrench[:3] / p.mass.mass_kg
            worst = max(worst, float(np.linalg.norm(acc)))
            cmds[r] = out.commands
        world.step(cmds)
    assert worst <= a_max * (1 + 1e-6), (worst, a_max)
    for r in "ab":
        assert np.linalg.norm(world.truth(r).velocity_m_s) < 1e-3
    # they stopped about v^2 / (2 a_max) further on, still apart
    d = np.linalg.norm(world.truth("a").position_m - world.truth("b").position_m)
    assert d > H - 0.01


# ---------------------------------------------------------------------------
# Real agent processes over Zenoh; the simulator played by the test (a welded World,
# the coupling in every Sensors as the sim sends it)
# ---------------------------------------------------------------------------


class StackSim(FakeSim):
    """:class:`FakeSim` whose robots ``a`` and ``b`` are welded top to bottom: their
    ``Sensors`` carry the coupling (poses relative to ``a`` from the truth)."""

    def __init__(self, session: zenoh.Session, world: World) -> None:
        super().__init__(session, world)
        self.kinds = ("robot", "robot")
        # The world coupled them in its first step: the run's ticks count from there.
        self.first_tick = world.tick

    def coupling(self) -> wire.Coupling:
        ta, tb = self.world.truth("a"), self.world.truth("b")
        ra = ta.rotation
        return wire.Coupling(
            stack_id="stack-a",
            members=("a", "b"),
            member_kinds=self.kinds,
            member_position_m=((0.0, 0.0, 0.0), tuple(ra.T @ (tb.position_m - ta.position_m))),
            member_quat_wxyz=(
                (1.0, 0.0, 0.0, 0.0),
                tuple(so3.rot_to_quat(ra.T @ tb.rotation).tolist()),
            ),
            links=(wire.CouplingLink(body_a="a", port_a="top", body_b="b", port_b="bottom"),),
        )

    def publish_all(self) -> int:
        c = self.coupling()
        b = self.world.sensors_batch()
        for i, r in enumerate(b.ids):
            msg = wire.Sensors(
                robot_id=r,
                tick=b.tick - self.first_tick,
                time_s=b.time_s,
                position_m=tuple(b.position_m[i].tolist()),
                velocity_m_s=tuple(b.velocity_m_s[i].tolist()),
                quat_wxyz=tuple(b.quat_wxyz[i].tolist()),
                omega_rad_s=tuple(b.omega_rad_s[i].tolist()),
                coupling=c,
                battery_soc=self.soc.get(r),
            )
            self.session.put(KEYS.sensors(r), wire.encode(msg), congestion_control=BLOCK)
        return b.tick - self.first_tick

    def fly(self, ticks: int, live: tuple[str, ...]) -> None:
        """Lockstep: sensors out, every live robot's motors in, step (the dead fly
        with their motors off)."""
        for _ in range(ticks):
            k = self.publish_all()
            cmds = {r: self.wait_motors(r, k, 30.0) for r in live}
            self.world.step(cmds)

    def fly_until(self, log: StatusLog, max_ticks: int, live: tuple[str, ...]) -> wire.Status:
        """Fly in steps of 50 ticks until ``log`` has a status saying its goal is reached."""
        for _ in range(max_ticks // 50):
            self.fly(50, live)
            st = next((s for s in log.items if s.goal_state == "reached"), None)
            if st is not None:
                return st
        raise AssertionError(f"not reached in {max_ticks} ticks; last: {log.items[-1:]}")


class Allocations:
    """Every StackAllocation of one stack."""

    def __init__(self, session: zenoh.Session, stack_id: str) -> None:
        self.items: list[wire.StackAllocation] = []
        self.drops = net.DropCounter()

        def keep(key: str, m: wire.StackAllocation) -> None:
            if m.stack_id == stack_id:
                self.items.append(m)

        # on the leader's key (robot/<leader>/allocation), which the message must name
        self.sub = session.declare_subscriber(
            KEYS.allocation_all(),
            net.guarded_keyed(keep, wire.StackAllocation, self.drops, KEYS, "allocation", "leader"),
        )

    def close(self) -> None:
        self.sub.undeclare()
        assert self.drops.total == 0


STACK_GOAL = Goal((0.6, 0.4, 1.2), quat_deg((0, 0, 30)), hold_s=0.3, task_id="g1")


def start_stack(router: str, session: zenoh.Session):
    world, _ = stacked_world()
    sim = StackSim(session, world)
    status = {r: StatusLog(session, r) for r in "ab"}
    allocs = Allocations(session, "stack-a")
    agents = {r: AgentProc(router, r, "--neighbour-wait-ms", "20000") for r in "ab"}
    assert wait_until(lambda: all(token_present(session, KEYS.alive(r)) for r in "ab"), 20)
    sim.fly(5, ("a", "b"))  # both see the stack
    return world, sim, status, allocs, agents


def stop_stack(sim, status, allocs, agents) -> dict[str, dict]:
    stats = {}
    for r, a in agents.items():
        if a.proc.poll() is None:
            stats[r] = a.stop_ok()
        else:
            a.stop()
    for s in status.values():
        s.close()
    allocs.close()
    sim.close()
    return stats


def test_a_stack_of_two_agents_flies_as_one_and_members_refuse_goals(router, session):
    """a (lowest id) leads: it allocates over all 12 rotors and publishes each share on
    stack/stack-a/allocation before its own motors; b commands only its own share;
    a goal to b is refused naming the leader; the stack reaches a's goal."""
    world, sim, status, allocs, agents = start_stack(router, session)
    try:
        r = task(session, "b", op="goto", position_m=(0.0, 0.0, 1.0), quat_wxyz=(1, 0, 0, 0))
        assert not r.ok and r.reason == "stacked: send goals to leader a"
        assert not task(session, "b", op="hold").ok
        assert goto(session, "a", STACK_GOAL).ok
        sim.fly_until(status["a"], 1500, ("a", "b"))
        sim.fly(100, ("a", "b"))
        st = status["a"].wait_for(lambda s: s.goal_state == "reached" and s.goal_seq == 1)
        assert (st.stack_role, st.stack_id, st.task_id) == ("leader", "stack-a", "g1")
        sb = status["b"].wait_for(lambda s: s.tick is not None and s.tick > 300)
        assert (sb.stack_role, sb.stack_id, sb.mode) == ("member", "stack-a", "stacked")
    finally:
        stats = stop_stack(sim, status, allocs, agents)
    ta = world.truth("a")
    assert np.linalg.norm(ta.position_m - STACK_GOAL.position_m) < STACK_GOAL.tolerance_m
    assert so3.rotation_angle(STACK_GOAL.rotation.T @ ta.rotation) < STACK_GOAL.tolerance_rad
    last = allocs.items[-1]
    assert last.leader == "a" and last.dropped == () and last.goal_seq == 1
    assert [m.robot_id for m in last.members] == ["a", "b"]
    assert [len(m.commands) for m in last.members] == [6, 6]
    # b sent exactly its share of every tick (the sim's record of b's motors)
    for al in allocs.items[-50:]:
        np.testing.assert_array_equal(sim.motors[("b", al.tick)], al.commands_for("b"))
        np.testing.assert_array_equal(sim.motors[("a", al.tick)], al.commands_for("a"))
    assert stats["b"]["allocation_timeouts"] == 0 and stats["a"]["takeovers"] == 0


def test_the_member_takes_over_when_the_leader_is_killed(router, session):
    """a is SIGKILLed on the way: b leads from the next tick, with a's goal re-expressed
    for its own frame (and its goal number), allocates over its own rotors only
    (dropped: a) and the stack reaches a's goal."""
    world, sim, status, allocs, agents = start_stack(router, session)
    try:
        assert goto(session, "a", STACK_GOAL).ok
        sim.fly(300, ("a", "b"))
        agents["a"].stop(signal.SIGKILL)
        assert wait_until(lambda: not token_present(session, KEYS.alive("a")), 20)
        sim.fly_until(status["b"], 3000, ("b",))
        st = status["b"].wait_for(lambda s: s.goal_state == "reached", 20)
        assert (st.stack_role, st.goal_seq, st.task_id) == ("leader", 1, "g1")
    finally:
        stats = stop_stack(sim, status, allocs, agents)
    ta = world.truth("a")
    assert np.linalg.norm(ta.position_m - STACK_GOAL.position_m) < STACK_GOAL.tolerance_m
    assert so3.rotation_angle(STACK_GOAL.rotation.T @ ta.rotation) < STACK_GOAL.tolerance_rad
    by_b = [al for al in allocs.items if al.leader == "b"]
    assert by_b and by_b[-1].dropped == ("a",) and [m.robot_id for m in by_b[-1].members] == ["b"]
    assert stats["b"]["takeovers"] == 1
    # b took over in the first tick a's allocation did not come
    first_b = by_b[0].tick
    assert max(al.tick for al in allocs.items if al.leader == "a") == first_b - 1


def test_the_leader_drops_a_killed_member(router, session):
    """b is SIGKILLed on the way: a re-allocates without b's rotors (StackAllocation
    .dropped names b; b flies motors-off as mass) and the stack still reaches the goal."""
    world, sim, status, allocs, agents = start_stack(router, session)
    try:
        assert goto(session, "a", STACK_GOAL).ok
        sim.fly(300, ("a", "b"))
        agents["b"].stop(signal.SIGKILL)
        assert wait_until(lambda: not token_present(session, KEYS.alive("b")), 20)
        sim.fly_until(status["a"], 3000, ("a",))
        st = status["a"].wait_for(lambda s: s.goal_state == "reached", 20)
        assert (st.stack_role, st.goal_seq) == ("leader", 1)
    finally:
        stop_stack(sim, status, allocs, agents)
    ta = world.truth("a")
    assert np.linalg.norm(ta.position_m - STACK_GOAL.position_m) < STACK_GOAL.tolerance_m
    last = allocs.items[-1]
    assert last.leader == "a" and last.dropped == ("b",)
    assert [m.robot_id for m in last.members] == ["a"]
