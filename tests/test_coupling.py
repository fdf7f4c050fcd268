"""Ports and coupling: the pure helpers, then the World's couplings, contacts and uncoupling."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cobot import so3
from cobot.vehicle import space_cobot
from sim import coupling
from sim.config import WorldConfig
from sim.world import World

COBOT = space_cobot()
H = COBOT.height_m / 2.0  # port offset from the centre (0.14 m)
M = COBOT.mass.mass_kg
FLOOR_PORT_Z = -0.9  # a dock on the floor (z = -1) with a 0.1 m deep box


def tilt(deg: float, axis=(1.0, 0.0, 0.0)) -> np.ndarray:
    return so3.rot_to_quat(so3.axis_angle_to_rot(axis, math.radians(deg)))


def run(w: World, ticks: int, commands=None) -> list:
    events = []
    for _ in range(ticks):
        events += w.step(commands)
    return events


def kinds(events) -> list[str]:
    return [e.kind for e in events]


# ----------------------------------------------------------------- pure helpers


@pytest.mark.parametrize("layout", ["random", "grid", "crowded"])
def test_near_pairs_equals_brute_force(layout):
    rng = np.random.default_rng(3)
    if layout == "random":
        p = rng.uniform(-1, 1, size=(300, 3))
    elif layout == "grid":  # many equal coordinates: the sweep direction must not care
        g = np.arange(6) * 0.05
        p = np.array([(x, y, z) for x in g for y in g for z in g])
    else:
        p = rng.uniform(0, 0.05, size=(60, 3))
    r = 0.06
    d = np.linalg.norm(p[:, None] - p[None], axis=2)
    want = sorted((i, j) for i in range(len(p)) for j in range(i + 1, len(p)) if d[i, j] <= r)
    assert [tuple(x) for x in coupling.near_pairs(p, r).tolist()] == want
    assert coupling.near_pairs(p[:1], r).shape == (0, 2)


def random_bodies(rng: np.random.Generator, n: int):
    m = rng.uniform(1, 8, n)
    c = rng.normal(size=(n, 3))
    r = so3.quat_to_rot(rng.normal(size=(n, 4)))
    a = rng.normal(size=(n, 3, 3))
    j = np.einsum("bij,bkj->bik", a, a) + 0.1 * np.eye(3)
    return m, c, r, j, rng.normal(size=(n, 3)), rng.normal(size=(n, 3))


def momenta(m, c, r, j, v, w_body):
    p = (m[:, None] * v).sum(axis=0)
    ell = (np.cross(c, m[:, None] * v) + np.einsum("bij,bjk,bk->bi", r, j, w_body)).sum(axis=0)
    return p, ell


def test_inelastic_join_keeps_both_momenta_and_moves_rigidly():
    rng = np.random.default_rng(1)
    m, c, r, j, v, w = random_bodies(rng, 4)
    v2, w2 = coupling.inelastic_join(m, c, r, j, v, w)
    p0, l0 = momenta(m, c, r, j, v, w)
    p1, l1 = momenta(m, c, r, j, v2, w2)
    np.testing.assert_allclose(p1, p0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(l1, l0, rtol=0, atol=1e-11)
    omega = np.einsum("bij,bj->bi", r, w2)  # world: one angular velocity for all
    np.testing.assert_allclose(omega, np.broadcast_to(omega[0], omega.shape), atol=1e-12)
    # rigid: v_i - v_k = omega x (c_i - c_k)
    np.testing.assert_allclose(v2[1:] - v2[0], np.cross(omega[0], c[1:] - c[0]), atol=1e-12)
    # energy can only be lost in an inelastic join
    e0 = 0.5 * (m * (v**2).sum(1)).sum() + 0.5 * np.einsum("bi,bij,bj->", w, j, w)
    e1 = 0.5 * (m * (v2**2).sum(1)).sum() + 0.5 * np.einsum("bi,bij,bj->", w2, j, w2)
    assert e1 <= e0
    v3, w3 = coupling.inelastic_join(m, c, r, j, v, w, fixed=True)
    assert not v3.any() and not w3.any()


def test_separation_impulses_open_every_link_at_the_speed_and_keep_momentum():
    rng = np.random.default_rng(2)
    # a chain of three parts released at both links at once
    bodies = [random_bodies(rng, 2) for _ in range(3)]
    parts = [coupling.part_of(m, c, r, j) for m, c, r, j, _, _ in bodies]
    rel = [
        coupling.Release(0, 1, rng.normal(size=3), so3.quat_to_rot(rng.normal(size=4))[:, 0]),
        coupling.Release(1, 2, rng.normal(size=3), so3.quat_to_rot(rng.normal(size=4))[:, 2]),
    ]
    imp = coupling.separation_impulses(parts, rel, 0.07)
    dv = [coupling.impulse_response(p, i, rel, imp) for i, p in enumerate(parts)]

    def point_velocity(i: int, x: np.ndarray) -> np.ndarray:
        return dv[i][0] + np.cross(dv[i][1], x - parts[i].com_m)

    for x in rel:
        opening = (
            point_velocity(x.part_b, x.point_m) - point_velocity(x.part_a, x.point_m)
        ) @ x.axis
        assert opening == pytest.approx(0.07, abs=1e-12)
    dp = sum(p.mass_kg * d[0] for p, d in zip(parts, dv, strict=True))
    dl = sum(
        np.cross(p.com_m, p.mass_kg * d[0]) + p.inertia @ d[1]
        for p, d in zip(parts, dv, strict=True)
    )
    np.testing.assert_allclose(dp, 0.0, atol=1e-13)
    np.testing.assert_allclose(dl, 0.0, atol=1e-12)
    # a fixed side does not move; the free one takes the whole opening speed
    fixed = [parts[0], coupling.Part(1.0, np.zeros(3), np.eye(3), fixed=True)]
    one = [coupling.Release(1, 0, rel[0].point_m, rel[0].axis)]
    j1 = coupling.separation_impulses(fixed, one, 0.05)
    d0 = coupling.impulse_response(fixed[0], 0, one, j1)
    d1 = coupling.impulse_response(fixed[1], 1, one, j1)
    assert not d1[0].any() and not d1[1].any()
    v_point = d0[0] + np.cross(d0[1], one[0].point_m - fixed[0].com_m)
    assert v_point @ one[0].axis == pytest.approx(0.05, abs=1e-12)


def test_graph_helpers():
    assert coupling.components("abcde", [("b", "a"), ("d", "c"), ("c", "e")]) == [
        ("a", "b"),
        ("c", "d", "e"),
    ]
    assert coupling.stack_id(("r2", "dock1", "r1")) == "stack-dock1"
    assert coupling.depths("d", {"d": ["a"], "a": ["d", "b"], "b": ["a"]}) == {
        "d": 0,
        "a": 1,
        "b": 2,
    }
    for axis in ([0, 0, 1], [0, 0, -1], [1, 0, 0], [0.6, 0, 0.8]):
        q = coupling.axis_quat(axis)
        np.testing.assert_allclose(so3.quat_to_rot(q)[:, 2], axis, atol=1e-12)


# ----------------------------------------------------------------- coupling


def two_robots(
    lateral_m: float = 0.0,
    tilt_deg: float = 0.0,
    speed_m_s: float = 0.05,
    gap_m: float = 0.08,
    armed: bool = True,
) -> World:
    """Robot a at rest; robot b above it, tilted about x, its bottom port ``gap_m``
    above a's top port and ``lateral_m`` aside along y, drifting down at ``speed_m_s``."""
    w = World()
    w.add_robot("a", COBOT, [0, 0, 1])
    q = tilt(tilt_deg)
    port = np.array([0.0, lateral_m, 1 + H + gap_m])
    w.add_robot("b", COBOT, port - so3.quat_to_rot(q) @ [0, 0, -H], q, [0, 0, -speed_m_s])
    if armed:
        w.set_armed("a", ["top"])
        w.set_armed("b", ["bottom"])
    return w


@pytest.mark.parametrize(
    ("lateral_m", "tilt_deg", "speed_m_s"),
    [
        (0.0, 0.0, 0.05),
        (0.01, 0.0, 0.05),
        (0.02, 0.0, 0.02),
        (0.0, 3.0, 0.05),
        (0.015, 5.0, 0.1),
        (-0.02, -4.0, 0.14),
    ],
)
def test_coupling_from_varied_approaches(lateral_m, tilt_deg, speed_m_s):
    w = two_robots(lateral_m, tilt_deg, speed_m_s)
    p0, l0 = w.momentum()
    events = []
    while not events and w.tick < 1000:
        events = list(w.step())
    assert kinds(events) == ["coupled"], events
    ev = events[0]
    assert ev.bodies == ("a", "b") and ev.detail["ports"] == ["top", "bottom"]
    assert ev.detail["stack_id"] == "stack-a" and ev.detail["members"] == ["a", "b"]
    assert ev.detail["distance_m"] <= 0.03 and ev.detail["angle_deg"] <= 6.0
    assert ev.detail["relative_speed_m_s"] == pytest.approx(speed_m_s, rel=1e-6)
    # the join is exact algebra on the free drift's momenta: conserved to rounding
    p1, l1 = w.momentum()
    np.testing.assert_allclose(p1, p0, rtol=0, atol=1e-14)
    np.testing.assert_allclose(l1, l0, rtol=0, atol=1e-13)
    # one rigid body from now on: equal angular velocities, the link's pose held
    wa, wb = w.truth("a").omega_rad_s, w.truth("b").omega_rad_s
    np.testing.assert_allclose(wa, wb, atol=1e-14)
    st = w.stack("b")
    assert st is not None and st.members == ("a", "b") and not st.anchored
    assert st.links[0].port_a == "top" and st.links[0].port_b == "bottom"
    assert w.attached_to("a") == ("b",)
    events = run(w, 100)
    assert "contact" not in kinds(events)
    sa, sb = w.truth("a"), w.truth("b")
    np.testing.assert_allclose(
        sa.rotation.T @ (sb.position_m - sa.position_m), st.position_m[1], atol=1e-5
    )


def test_momentum_through_the_weld_is_conserved_to_the_solver_bound():
    """After the join the weld holds the pair (turning: the off-axis join set it spinning
    about x). Linear momentum stays to rounding: the weld's impulses on the two bodies
    are equal and opposite (MuJoCo's constraint Jacobian has +I and -I in the two
    bodies' translation columns). Angular momentum changes only by the moment of that
    impulse pair, ``e x J`` per step, ``e`` the weld's position residual (b's anchor
    against its target on a: nanometres, the weld's compliance under the centripetal
    load) and ``J = m_b dv_b`` the impulse (the weld is the only force on b). The
    spin about x is about a principal axis of each robot and of the pair, so the
    integrator adds nothing. We bound the change by the sum of ``|e| |J|`` per tick."""
    w = two_robots(lateral_m=0.02, speed_m_s=0.14)
    w.add_robot("c", COBOT, [2, 0, 1], omega_rad_s=[0, 0, 0.4])  # unrelated, spinning
    while not w.links():
        w.step()
    omega = w.truth("a").omega_rad_s
    assert abs(omega[0]) > 0.01 and np.allclose(omega[1:], 0.0, atol=1e-12)
    link = w.links()[0]
    p0, l0 = w.momentum()
    bound = 0.0
    vb = w.truth("b").velocity_m_s
    for _ in range(200):
        w.step()
        sa, sb = w.truth("a"), w.truth("b")
        e = np.linalg.norm(sb.position_m - (sa.position_m + sa.rotation @ link.position_m))
        bound += e * M * np.linalg.norm(sb.velocity_m_s - vb)
        vb = sb.velocity_m_s
    p1, l1 = w.momentum()
    np.testing.assert_allclose(p1, p0, rtol=0, atol=1e-13)
    # x2: the residual varies within a tick and is sampled once per tick
    assert np.linalg.norm(l1 - l0) <= 2 * bound
    assert bound < 1e-9  # nanometres times millinewton-seconds


def test_too_fast_gives_one_contact_and_no_coupling():
    w = World()
    w.add_dock("d1", [0, 0, FLOOR_PORT_Z], [0, 0, 1])
    w.add_robot("r1", COBOT, [0, 0, FLOOR_PORT_Z + H + 0.07], velocity_m_s=[0, 0, -0.3])
    w.set_armed("r1", ["bottom"])
    events = run(w, 300)
    assert kinds(events) == ["contact"]
    assert events[0].bodies == ("d1", "r1")
    assert events[0].detail["reason"] == "too_fast"
    assert events[0].detail["relative_speed_m_s"] > 0.15
    assert w.links() == () and w.stack("r1") is None


def test_misaligned_gives_one_contact_and_no_coupling():
    w = World()
    w.add_dock("d1", [0, 0, FLOOR_PORT_Z], [0, 0, 1])
    z = FLOOR_PORT_Z + H + 0.07
    w.add_robot("r1", COBOT, [0, 0, z], tilt(7.0), velocity_m_s=[0, 0, -0.05])
    w.set_armed("r1", ["bottom"])
    events = run(w, 200)
    assert kinds(events) == ["contact"]
    assert events[0].detail["reason"] == "misaligned"
    assert events[0].detail["angle_deg"] == pytest.approx(7.0, abs=0.05)
    # the hit turns it almost straight against the port, yet it must back off first
    assert w.links() == ()


def test_unarmed_gives_one_contact_and_no_coupling():
    w = World()
    w.add_dock("d1", [0, 0, FLOOR_PORT_Z], [0, 0, 1])
    w.add_robot("r1", COBOT, [0, 0, FLOOR_PORT_Z + H + 0.07], velocity_m_s=[0, 0, -0.05])
    events = run(w, 200)
    assert kinds(events) == ["contact"] and events[0].detail["reason"] == "unarmed"
    assert events[0].detail["ports"] == ["dock", "bottom"]
    assert events[0].detail["distance_m"] < 0.005
    # arming while touching does not latch: the robot must back off and come again
    w.set_armed("r1", ["bottom"])
    assert "coupled" not in kinds(run(w, 50))
    # a disarmed dock (its station gone) does not latch either
    w2 = World()
    w2.add_dock("d1", [0, 0, FLOOR_PORT_Z], [0, 0, 1])
    w2.set_dock_armed("d1", False)
    w2.add_robot("r1", COBOT, [0, 0, FLOOR_PORT_Z + H + 0.07], velocity_m_s=[0, 0, -0.05])
    w2.set_armed("r1", ["bottom"])
    assert w2.armed_ports("d1") == ()
    events = run(w2, 200)
    assert kinds(events) == ["contact"] and events[0].detail["reason"] == "unarmed"


def test_a_chain_dock_robot_robot_robot():
    w = World()
    w.add_dock("dock1", [0, 0, FLOOR_PORT_Z], [0, 0, 1])
    z = FLOOR_PORT_Z + H + 0.05
    for k, name in enumerate(("r1", "r2", "r3")):
        # each one starts later: r1 couples first, then r2 onto r1, then r3 onto r2
        w.add_robot(name, COBOT, [0, 0, z + k * (2 * H + 0.2)], velocity_m_s=[0, 0, -0.05])
        w.set_armed(name, ["top", "bottom"])
    events = [e for e in run(w, 1500) if e.kind in ("coupled", "contact")]
    assert [(e.kind, e.bodies) for e in events] == [
        ("coupled", ("dock1", "r1")),
        ("coupled", ("r1", "r2")),
        ("coupled", ("r2", "r3")),
    ]
    assert all(e.detail["stack_id"] == "stack-dock1" for e in events)
    st = w.stack("r3")
    assert st is not None and st.anchored and st.stack_id == "stack-dock1"
    assert st.members == ("dock1", "r1", "r2", "r3")
    assert st.kinds == ("dock", "robot", "robot", "robot")
    assert [(x.body_a, x.port_a, x.body_b, x.port_b) for x in w.links()] == [
        ("dock1", "dock", "r1", "bottom"),
        ("r1", "top", "r2", "bottom"),
        ("r2", "top", "r3", "bottom"),
    ]
    # the poses relative to the dock's frame (at its port, z up): on the axis, each
    # robot latched at the capture range (3 cm, less one tick's 0.5 mm of approach)
    np.testing.assert_allclose(st.position_m[:, :2], 0.0, atol=1e-12)
    z_rel = st.position_m[:, 2]
    assert z_rel[0] == 0.0 and z_rel[1] == pytest.approx(H + 0.03, abs=0.001)
    np.testing.assert_allclose(np.diff(z_rel)[1:], 2 * H + 0.03, atol=0.001)
    # anchored: everyone stopped at its coupling and stays put
    for r in ("r1", "r2", "r3"):
        np.testing.assert_allclose(w.truth(r).velocity_m_s, 0.0, atol=1e-6)
        assert w.truth(r).position_m[2] - FLOOR_PORT_Z == pytest.approx(
            z_rel[st.members.index(r)], abs=1e-5
        )
    assert w.dock("dock1").occupants == ("r1", "r2", "r3")


# ----------------------------------------------------------------- uncoupling


def coupled_pair(lateral_m: float = 0.0) -> World:
    w = two_robots(lateral_m, speed_m_s=0.05)
    while not w.links():
        w.step()
    return w


@pytest.mark.parametrize("lateral_m", [0.0, 0.02])
def test_uncouple_pushes_apart_at_the_speed_and_keeps_momentum(lateral_m):
    w = coupled_pair(lateral_m)
    run(w, 20)
    p0, l0 = w.momentum()
    (pa, axis), (pb, _) = w.port_pose("a", "top"), w.port_pose("b", "bottom")
    x = (pa + pb) / 2  # the link point, where the push acts

    def opening() -> float:
        v = []
        for body in ("a", "b"):
            s = w.truth(body)  # the CoBot's frame is at its centre of mass
            v.append(s.velocity_m_s + np.cross(s.rotation @ s.omega_rad_s, x - s.position_m))
        return float((v[1] - v[0]) @ axis)

    before = opening()  # the weld's residual: micrometres per second
    assert abs(before) < 1e-6
    events = w.uncouple("b", separation_m_s=0.08, requester="b")
    assert kinds(events) == ["uncoupled"]
    ev = events[0]
    assert ev.bodies == ("b", "a") and ev.detail == {
        "ports": ["bottom", "top"],
        "stack_id": "stack-a",
        "separation_m_s": 0.08,
        "requester": "b",
    }
    assert w.links() == () and w.stack("a") is None and w.attached_to("a") == ()
    p1, l1 = w.momentum()
    np.testing.assert_allclose(p1, p0, rtol=0, atol=1e-14)
    np.testing.assert_allclose(l1, l0, rtol=0, atol=1e-14)
    # at the link point the two sides open along a's top axis at the requested speed
    assert opening() - before == pytest.approx(0.08, abs=1e-12)
    if lateral_m == 0.0:  # on the axis: no spin, centres apart at the speed
        va, vb = w.truth("a").velocity_m_s, w.truth("b").velocity_m_s
        np.testing.assert_allclose(vb - va, [0, 0, 0.08], atol=1e-12)
    # they drift apart and do not latch again although both ports stay armed
    events = run(w, 200)
    assert kinds(events) == []
    assert w.truth("b").position_m[2] - w.truth("a").position_m[2] > 2 * H + 0.15


def test_uncouple_the_middle_of_a_chain_from_everything():
    w = World()
    for k, name in enumerate(("a", "b", "c")):
        v = [0, 0, -0.05 * k]
        w.add_robot(name, COBOT, [0, 0, 1 + k * (2 * H + 0.06)], velocity_m_s=v)
        w.set_armed(name, ["top", "bottom"])
    run(w, 300)
    assert len(w.links()) == 2 and w.stack("a").members == ("a", "b", "c")
    p0, l0 = w.momentum()
    events = w.uncouple("b", separation_m_s=0.1)
    assert [e.bodies for e in events] == [("b", "a"), ("b", "c")]
    assert w.links() == () and w.stacks() == ()
    p1, l1 = w.momentum()
    np.testing.assert_allclose(p1, p0, atol=1e-14)
    np.testing.assert_allclose(l1, l0, atol=1e-13)
    v = {x: w.truth(x).velocity_m_s[2] for x in "abc"}
    assert v["b"] - v["a"] == pytest.approx(0.1, abs=1e-12)
    assert v["c"] - v["b"] == pytest.approx(0.1, abs=1e-12)


def test_uncouple_from_a_dock_moves_only_the_robot():
    w = World()
    w.add_dock("d1", [0, 0, FLOOR_PORT_Z], [0, 0, 1])
    w.add_robot("r1", COBOT, [0, 0, FLOOR_PORT_Z + H + 0.05], velocity_m_s=[0, 0, -0.05])
    w.set_armed("r1", ["bottom"])
    run(w, 100)
    assert w.stack("r1").anchored
    w.uncouple("r1", "d1", separation_m_s=0.05)
    np.testing.assert_allclose(w.truth("r1").velocity_m_s, [0, 0, 0.05], atol=1e-12)
    np.testing.assert_allclose(w.truth("r1").omega_rad_s, 0.0, atol=1e-12)


def test_uncouple_errors_change_nothing():
    w = coupled_pair()
    w.add_payload("p", 1.0, 0.1, [2, 2, 2])
    before = w.truth_batch()
    links = w.links()
    for args, message in [
        (("ghost",), "unknown body 'ghost'"),
        (("a", "ghost"), "unknown body 'ghost'"),
        (("p",), "body 'p' is not coupled to anything"),
        (("a", "p"), "body 'a' is not coupled to 'p'"),
        (("a", "a"), "body 'a' is not coupled to 'a'"),
    ]:
        with pytest.raises(ValueError, match=message):
            w.uncouple(*args)
    with pytest.raises(ValueError, match="separation_m_s"):
        w.uncouple("a", separation_m_s=-1.0)
    with pytest.raises(ValueError, match="robot 'a' has no port 'side'"):
        w.set_armed("a", ["side"])
    assert w.links() == links
    after = w.truth_batch()
    np.testing.assert_array_equal(after.position_m, before.position_m)
    np.testing.assert_array_equal(after.velocity_m_s, before.velocity_m_s)


def test_payload_grip_is_always_armed_and_couples():
    """A robot lowers its armed bottom port onto a payload's grip (its top)."""
    w = World()
    w.add_payload("box", 4.0, 0.15, [0, 0, 1], mass_declared=False)
    w.add_robot("r1", COBOT, [0, 0, 1 + 0.15 + H + 0.05], velocity_m_s=[0, 0, -0.04])
    assert w.armed_ports("box") == ("grip",)
    w.set_armed("r1", ["bottom"])
    p0, _ = w.momentum()
    events = run(w, 200)
    assert kinds(events) == ["coupled"] and events[0].detail["ports"] == ["grip", "bottom"]
    np.testing.assert_allclose(w.momentum()[0], p0, atol=1e-14)
    info = {b.body_id: b for b in w.bodies()}
    assert not info["box"].mass_declared and info["box"].ports == ("grip",)
    vb = w.body_vehicle("box")
    assert vb is not None and vb.n_rotors == 0 and vb.port("grip").position_m == (0, 0, 0.15)


def test_coupling_is_deterministic():
    def once():
        w = two_robots(0.013, 2.0, 0.07)
        w.add_dock("d1", [0, 0, FLOOR_PORT_Z], [0, 0, 1])
        w.add_robot("c", COBOT, [0, 0, FLOOR_PORT_Z + H + 0.04], velocity_m_s=[0, 0, -0.2])
        w.set_armed("c", ["bottom"])
        ev = run(w, 300)
        return ev, w.truth_batch().position_m

    (e1, p1), (e2, p2) = once(), once()
    assert e1 == e2 and len(e1) >= 2
    np.testing.assert_array_equal(p1, p2)


def test_coupling_thresholds_come_from_the_config():
    w = World(WorldConfig(couple_speed_m_s=0.04))
    w.add_robot("a", COBOT, [0, 0, 1])
    w.add_robot("b", COBOT, [0, 0, 1 + 2 * H + 0.05], velocity_m_s=[0, 0, -0.05])
    w.set_armed("a", ["top"])
    w.set_armed("b", ["bottom"])
    events = run(w, 200)
    assert kinds(events) == ["contact"] and events[0].detail["reason"] == "too_fast"
