"""The planar air-bearing testbed (sim/planar.py) and planar mode (PlaneConstraint).

As for the 3-D world: the projected rotor wrench against its closed form, the
bearing's load, conservation at a coupling, determinism, and a lockstep run over
the wire equal to the in-process one.
"""

from __future__ import annotations

import dataclasses
import math
import textwrap

import numpy as np
import pytest
from sensed import sensed_in_process
from test_agent import AgentProc, StatusLog, TruthLog, assert_frame_is, goto, sim_proc

from cobot import so3
from cobot.attainable import max_force_along_lp, planar_attainability, plane_basis
from cobot.scenario import MOUNTINGS, ModuleBox, ScenarioError, mounting_rotation
from cobot.scenario import scenario_from_table as scenario_of
from cobot.vehicle import combine, space_cobot
from robot_agent.allocation import PlaneConstraint
from robot_agent.autopilot import Autopilot, AutopilotParams, Goal
from robot_agent.estimator import EstimatorParams
from sim.config import WorldConfig
from sim.planar import PlanarWorld
from sim.server import build_world, load_world_file

TABLE = ModuleBox((-2.0, -1.5, 0.0), (2.0, 1.5, 1.0))
G = 9.81


def table(**kw: object) -> PlanarWorld:
    return PlanarWorld(WorldConfig(kind="planar", module=TABLE, **kw))  # type: ignore[arg-type]


def mounted(m: str, yaw_deg: float = 0.0) -> tuple[float, ...]:
    r = so3.euler_xyz_to_rot((0.0, 0.0, yaw_deg)) @ mounting_rotation(m)
    return tuple(so3.rot_to_quat(r).tolist())


def height(m: str) -> float:
    v = space_cobot()
    return (v.height_m / 2 if m in ("+z", "-z") else v.radius_m) + 0.002  # a 2 mm air film


# ---------------------------------------------------------------------------
# The projected wrench against the closed form
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("m", MOUNTINGS)
def test_in_plane_force_moves_the_body_and_the_table_carries_the_rest(m):
    """A constant body wrench ``A u``: with zero yaw torque the body does not turn, so
    ``x(t) = F_xy t^2 / 2m`` exactly; the bearing's normal force is ``m g - F_up`` and
    its tilt moment ``|M_h|`` (world frame, closed form)."""
    w = table()
    v = space_cobot("r")
    q = mounted(m, 30.0)
    w.add_robot("r", v, (0.0, 0.0, height(m)), q)
    r = so3.quat_to_rot(np.array(q))
    up = r[2]  # the body-frame vertical
    # a force with in-plane and vertical parts, a roll/pitch moment, no yaw torque
    f_body = r.T @ np.array([0.8, -0.5, 0.6])
    m_body = np.cross(up, plane_basis(up)[0]) * 0.2
    u = np.linalg.solve(v.effectiveness(), np.concatenate([f_body, m_body]))
    t = 0.5
    w.step({"r": u}, round(t / w.config.control_period_s))
    s = w.truth("r")
    mass = v.mass.mass_kg
    np.testing.assert_allclose(s.velocity_m_s, [0.8 * t / mass, -0.5 * t / mass, 0.0], atol=1e-12)
    # pymunk moves with the velocity before each step's force: x_n = a dt^2 n (n - 1) / 2
    # after n physics steps (the closed form a t^2 / 2 within dt / t)
    dt = w.config.physics_dt_s
    n = round(t / dt)
    want = np.array([0.8, -0.5]) / mass * dt * dt * n * (n - 1) / 2
    np.testing.assert_allclose(s.position_m[:2], want, rtol=1e-9)
    assert s.position_m[2] == height(m)
    np.testing.assert_allclose(s.quat_wxyz, q, atol=1e-12)
    load = w.bearing_load("r")
    assert load.normal_n == pytest.approx(mass * G - 0.6, abs=1e-12)
    assert load.tilt_moment_nm == pytest.approx(0.2, abs=1e-12)
    assert load.ok


@pytest.mark.parametrize("m", ["+z", "+x", "-y"])
def test_yaw_torque_turns_the_body_about_the_vertical(m):
    """Pure yaw torque ``M``: ``omega = M t / I_up`` with ``I_up = u^T J u``, and the
    attitude stays a turn about the vertical of the start attitude."""
    w = table()
    v = space_cobot("r")
    q = mounted(m)
    w.add_robot("r", v, (0.0, 0.0, height(m)), q)
    up = so3.quat_to_rot(np.array(q))[2]
    u = np.linalg.solve(v.effectiveness(), np.concatenate([np.zeros(3), 0.05 * up]))
    w.step({"r": u}, 100)
    s = w.truth("r")
    i_up = float(up @ np.asarray(v.mass.inertia) @ up)
    omega = 0.05 * 1.0 / i_up
    np.testing.assert_allclose(s.omega_rad_s, omega * up, atol=1e-12)
    np.testing.assert_allclose(s.position_m[:2], 0.0, atol=1e-12)
    dt = w.config.physics_dt_s
    n = round(1.0 / dt)
    theta = 0.05 / i_up * dt * dt * n * (n - 1) / 2  # as x_n in the test above
    want = so3.euler_xyz_to_rot((0.0, 0.0, math.degrees(theta))) @ so3.quat_to_rot(np.array(q))
    np.testing.assert_allclose(so3.quat_to_rot(s.quat_wxyz), want, atol=1e-9)


def test_motor_lag_on_the_table_follows_the_discrete_first_order_response():
    """With ``motor_time_constant_s`` the rotors follow ``u_k = u (1 - (1 - g)^k)`` per
    physics step (``g`` the world's lag gain), so an in-plane force gives
    ``v_n = F/m dt sum_k (1 - (1 - g)^k)`` exactly."""
    w = table(motor_time_constant_s=0.05)
    v = space_cobot("r")
    w.add_robot("r", v, (0.0, 0.0, height("+z")))
    u = np.linalg.solve(v.effectiveness(), [0.5, 0.0, 0.0, 0.0, 0.0, 0.0])
    w.step({"r": u}, 30)
    dt, n = w.config.physics_dt_s, 30 * w.config.substeps
    g = w.tables.ph.lag_gain  # sim.physics.Physics: the World tables' MuJoCo side
    k = np.arange(1, n + 1)
    want = 0.5 / v.mass.mass_kg * dt * float((1.0 - (1.0 - g) ** k).sum())
    assert w.truth("r").velocity_m_s[0] == pytest.approx(want, rel=1e-12)
    assert 0.0 < want < 0.5 / v.mass.mass_kg * 30 * w.config.control_period_s


def test_lift_off_and_tipping_are_reported_once_per_episode():
    """A low gravity (a testbed's weight relief, say) makes the limits reachable by the
    rotors: N = m g - F_up, tipping when |M_h| > N r_pad, lift-off when N <= 0."""
    v = space_cobot("r")
    a, mass = v.effectiveness(), v.mass.mass_kg

    def u_of(*wrench: float) -> np.ndarray:
        u = np.linalg.solve(a, wrench)
        assert np.abs(u).max() <= 1
        return u

    w = table(gravity_m_s2=0.3, bearing_pad_radius_m=0.05)
    w.add_robot("r", v, (0.0, 0.0, height("+z")))
    assert w.step({"r": u_of(0, 0, 1.0, 0.02, 0, 0)}) == ()
    load = w.bearing_load("r")
    assert load.normal_n == pytest.approx(mass * 0.3 - 1.0, abs=1e-12)
    assert load.limit_nm == pytest.approx(0.05 * (mass * 0.3 - 1.0), abs=1e-12)
    assert load.tilt_moment_nm == pytest.approx(0.02, abs=1e-12) and load.ok
    tip = u_of(0, 0, 1.0, 0.1, 0, 0)
    ev = w.step({"r": tip}, 3)
    assert [(e.kind, e.detail["tipping"], e.detail["lift_off"]) for e in ev] == [
        ("bearing_limit", True, False)
    ]
    assert w.step({"r": np.zeros(6)}) == ()  # back within: the episode ends
    assert [e.kind for e in w.step({"r": tip})] == ["bearing_limit"]
    w2 = table(gravity_m_s2=0.1)
    w2.add_robot("r", v, (0.0, 0.0, height("+z")))
    (e,) = w2.step({"r": u_of(0, 0, 1.0, 0, 0, 0)}, 2)
    assert e.detail["lift_off"] is True and w2.bearing_load("r").lift_off
    assert w2.truth("r").position_m[2] == height("+z")  # the physics stays planar


def test_planar_world_refuses_what_the_table_cannot_hold():
    w = table()
    v = space_cobot("r")
    tilted = tuple(so3.rot_to_quat(so3.euler_xyz_to_rot((30.0, 0.0, 0.0))).tolist())
    with pytest.raises(ValueError, match="vertical or lie in the table's plane"):
        w.add_robot("r", v, (0.0, 0.0, 0.5), tilted)
    with pytest.raises(ValueError, match="velocity must lie in the table.s plane"):
        w.add_robot("r", v, (0.0, 0.0, 0.5), velocity_m_s=(0.0, 0.0, 0.1))
    with pytest.raises(ValueError, match="port_axis .* must lie in the table's plane"):
        w.add_dock("d", (1.0, 0.0, 0.2), (0.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="no crew on the table"):
        w.add_crew("c", 0.2, [(0.0, 0.0, 0.0, 0.5)])
    assert w.body_ids == ()


# ---------------------------------------------------------------------------
# Coupling on the table: conservation, one body, determinism
# ---------------------------------------------------------------------------


def planar_momentum(w: PlanarWorld, ids: tuple[str, ...]) -> tuple[np.ndarray, float]:
    """In-plane linear momentum (2,) and angular momentum about the vertical through
    the origin (from each body's centre of mass and its spin about the vertical)."""
    lin, lz = np.zeros(2), 0.0
    for b in ids:
        s = w.truth(b)
        vb = w.body_vehicle(b)
        assert vb is not None
        m, j = vb.mass.mass_kg, np.asarray(vb.mass.inertia)
        r = s.rotation
        c = s.position_m + r @ vb.mass.com
        v = s.velocity_m_s + r @ np.cross(s.omega_rad_s, vb.mass.com)
        lin += m * v[:2]
        lz += m * (c[0] * v[1] - c[1] * v[0]) + float((r @ j @ s.omega_rad_s)[2])
    return lin, lz


def approach(seed_speed: float = 0.1) -> PlanarWorld:
    """Two robots on their sides, b's bottom port 1 cm from a's top port, closing at
    ``seed_speed`` with a little spin and a sideways drift (within the capture rule)."""
    w = table()
    v = space_cobot()
    z = height("+x")
    # +x mounting: body z (the port axis) points along world -x; top port faces -x
    w.add_robot("a", space_cobot("a"), (0.3, 0.0, z), mounted("+x"), (0.0, 0.02, 0.0))
    gap = v.height_m + 0.01
    w.add_robot(
        "b",
        space_cobot("b"),
        (0.3 - gap, 0.004, z),
        mounted("+x"),
        (seed_speed, 0.0, 0.0),
        (0.1, 0.0, 0.0),  # body x is up: a yaw rate
    )
    w.set_armed("a", ["top"])
    w.set_armed("b", ["bottom"])
    return w


def test_coupling_keeps_planar_momentum_and_the_stack_moves_as_one_body():
    w = approach()
    before = planar_momentum(w, ("a", "b"))
    events: list = []
    for _ in range(20):
        events += [e for e in w.step() if e.kind == "coupled"]
        if events:
            break
    assert [e.bodies for e in events] == [("a", "b")]
    after = planar_momentum(w, ("a", "b"))
    np.testing.assert_allclose(after[0], before[0], rtol=0, atol=1e-13)
    assert after[1] == pytest.approx(before[1], abs=1e-13)
    # one rigid body from now on: the relative pose is held exactly (no joint compliance)
    ta, tb = w.truth("a"), w.truth("b")
    rel = ta.rotation.T @ (tb.position_m - ta.position_m)
    w.step(n_periods=50)
    ta2, tb2 = w.truth("a"), w.truth("b")
    np.testing.assert_allclose(ta2.rotation.T @ (tb2.position_m - ta2.position_m), rel, atol=1e-12)
    assert not np.allclose(ta2.position_m, ta.position_m)  # and it drifts on
    np.testing.assert_allclose(planar_momentum(w, ("a", "b"))[0], before[0], atol=1e-12)
    assert w.stack("a").members == ("a", "b")  # type: ignore[union-attr]
    # uncoupling: equal and opposite impulses along the link's axis, momentum kept
    held = planar_momentum(w, ("a", "b"))
    (ev,) = w.uncouple("a", "b", separation_m_s=0.05)
    assert ev.kind == "uncoupled" and w.stack("a") is None
    _, axis = w.port_pose("a", "top")
    va, vb = (
        w.tables.ports.world_states(
            np.array([w.tables.port_index(b, p)]), w.tables.ph.qpos7, w.tables.ph.qvel6
        )[2][0]
        for b, p in (("a", "top"), ("b", "bottom"))
    )
    # the two sides part at 0.05 m/s at the link point (the ports' midpoint); each
    # port is off it by half their gap, at the sides' yaw rates
    gap = float(np.linalg.norm(w.port_pose("a", "top")[0] - w.port_pose("b", "bottom")[0]))
    spin = sum(float(np.linalg.norm(w.truth(b).omega_rad_s)) for b in "ab")
    assert abs(float((vb - va) @ axis) - 0.05) <= spin * gap / 2 + 1e-12
    w.step()
    got = planar_momentum(w, ("a", "b"))
    np.testing.assert_allclose(got[0], held[0], rtol=0, atol=1e-13)
    assert got[1] == pytest.approx(held[1], abs=1e-13)


def test_a_hard_hit_is_a_contact_not_a_coupling():
    w = approach(seed_speed=0.4)  # beyond couple_speed_m_s = 0.15
    kinds = [e for _ in range(20) for e in w.step()]
    contacts = [e for e in kinds if e.kind == "contact"]
    assert [e.detail["reason"] for e in contacts] == ["too_fast"]
    assert not [e for e in kinds if e.kind == "coupled"]


def test_a_dock_on_the_table_anchors_and_charges_the_stack():
    w = table()
    z = height("+x")
    # dock on the table's -x edge, its port facing +x; the robot's top port faces -x
    w.add_dock("d", (-1.5, 0.0, z), (1.0, 0.0, 0.0), rated_power_w=100.0)
    w.add_robot("r", space_cobot("r"), (-1.5 + 0.14 + 0.01, 0.0, z), mounted("+x"), (-0.05, 0, 0))
    w.set_armed("r", ["top"])
    w.set_battery_soc("r", 0.5)
    events = [e.kind for _ in range(30) for e in w.step()]
    assert "coupled" in events and "charging_started" in events
    assert w.stack("r").anchored  # type: ignore[union-attr]
    np.testing.assert_allclose(w.truth("r").velocity_m_s, 0.0, atol=1e-15)
    soc = w.battery_soc("r")
    w.step(n_periods=100)
    assert w.battery_soc("r") > soc
    d = w.dock("d")
    assert d.energy_supplied_j == pytest.approx(
        d.energy_stored_j + d.energy_lost_j + d.energy_consumed_j, rel=1e-12
    )


def test_the_same_calls_give_the_same_states_and_events():
    def run() -> tuple[np.ndarray, list]:
        w = approach()
        w.add_payload("p", 1.0, 0.1, (1.0, 0.8, 0.1), velocity_m_s=(0.3, 0.2, 0.0))
        u = np.linalg.solve(space_cobot().effectiveness(), [0.5, 0.2, 0.0, 0.0, 0.0, 0.0])
        ev = []
        for k in range(150):
            ev += w.step({"a": u * math.sin(k / 10), "b": -u})
        tb = w.truth_batch()
        return np.hstack([tb.position_m, tb.quat_wxyz, tb.velocity_m_s, tb.omega_rad_s]), ev

    (x1, e1), (x2, e2) = run(), run()
    np.testing.assert_array_equal(x1, x2)
    assert e1 == e2 and any(e.kind in ("contact", "coupled") for e in e1)


# ---------------------------------------------------------------------------
# Planar mode: the pure parts
# ---------------------------------------------------------------------------


def test_plane_constraint_keeps_the_in_plane_wrench_and_the_nearest_table_attitude():
    pc = PlaneConstraint()
    r = so3.quat_to_rot(np.array(mounted("+x", 40.0)))
    w = np.array([1.0, 2.0, 3.0, 0.4, 0.5, 0.6])
    p = pc.project(w, r.tolist())
    up = r[2]
    assert abs(p[:3] @ up) < 1e-15 and np.linalg.norm(np.cross(p[3:], up)) < 1e-15
    np.testing.assert_allclose(p[:3] + (w[:3] @ up) * up, w[:3], atol=1e-15)
    assert p[3:] @ up == pytest.approx(w[3:] @ up)
    # a goal on the table comes back unchanged; a tilted one goes to the nearest yaw
    goal = so3.quat_to_rot(np.array(mounted("+x", -70.0)))
    np.testing.assert_allclose(pc.goal_attitude(goal, r), goal, atol=1e-12)
    tilt = so3.euler_xyz_to_rot((10.0, 0.0, 0.0)) @ goal
    got = pc.goal_attitude(tilt, r)
    np.testing.assert_allclose(got[2], r[2], atol=1e-12)  # still on the table
    yaws = np.radians(np.arange(-180.0, 180.0, 0.5))
    best = max(
        yaws,
        key=lambda y: np.trace(tilt.T @ so3.euler_xyz_to_rot((0, 0, math.degrees(y))) @ r),
    )
    assert np.trace(tilt.T @ got) >= np.trace(
        tilt.T @ so3.euler_xyz_to_rot((0, 0, math.degrees(best))) @ r
    )


@pytest.mark.parametrize("up", [(0, 0, 1), (1, 0, 0), (0, 1, 0)])
def test_planar_attainability_agrees_with_a_linear_programme(up):
    a = space_cobot().effectiveness()
    got = planar_attainability(a, up)
    b = plane_basis(up)
    lp = min(
        max_force_along_lp(a, math.cos(t) * b[0] + math.sin(t) * b[1])
        for t in np.linspace(0.0, 2 * math.pi, 361)
    )
    # the LP samples directions every degree: it can only be above the exact minimum
    assert got.force_max_held_n <= lp + 1e-9 and lp <= got.force_max_held_n * 1.001
    assert got.force_max_n >= got.force_max_held_n - 1e-12
    assert got.yaw_torque_max_nm >= got.yaw_torque_max_held_nm - 1e-12


def test_an_autopilot_in_planar_mode_flies_on_the_table_without_loading_the_bearing():
    w = table()
    v = space_cobot("r")
    z = height("+x")
    w.add_robot("r", v, (-1.0, 0.0, z), mounted("+x"))
    ap = Autopilot(v, AutopilotParams(plane=PlaneConstraint()), TABLE, control_period_s=0.01)
    # a goal off the table (z) and tilted: flown to its projection
    tilted = so3.euler_xyz_to_rot((0.0, 20.0, 90.0)) @ mounting_rotation("+x")
    ap.goto(Goal((0.8, 0.5, 0.6), tuple(so3.rot_to_quat(tilted).tolist()), hold_s=0.2))
    worst = 0.0
    for _ in range(1500):
        s = w.sensors("r")
        out = ap.update(s.time_s, s.state)
        w.step({"r": out.commands})
        load = w.bearing_load("r")
        worst = max(worst, abs(load.normal_n - v.mass.mass_kg * G), load.tilt_moment_nm)
        if out.goal_state == "reached":
            break
    assert out.goal_state == "reached"
    t = w.truth("r")
    assert np.linalg.norm(t.position_m[:2] - (0.8, 0.5)) < 0.05
    assert t.rotation[2] @ so3.quat_to_rot(np.array(mounted("+x")))[2] > 1 - 1e-12
    assert worst < 1e-9  # the rotors put no load on the bearing


def test_a_stack_of_two_on_the_table_flies_as_one_vehicle():
    """Two robots on their sides welded port to port fly as one body (the assembly's
    12 rotors, planar mode): they reach a goal turned by 60 deg, their relative pose
    is held exactly, and the rotors' vertical forces cancel over the stack."""
    w = table()
    z = height("+x")
    w.add_robot("a", space_cobot("a"), (0.2, -0.3, z), mounted("+x"))
    w.add_robot("b", space_cobot("b"), (0.2 - space_cobot().height_m, -0.3, z), mounted("+x"))
    w.attach("a", "b")
    ident = (1.0, 0.0, 0.0, 0.0)
    rel = so3.quat_to_rot(np.array(mounted("+x"))).T @ (
        w.truth("b").position_m - w.truth("a").position_m
    )
    asm = combine([(space_cobot("a"), (0.0, 0.0, 0.0), ident), (space_cobot("b"), rel, ident)])
    ap = Autopilot(asm, AutopilotParams(plane=PlaneConstraint()), TABLE, radius_m=0.6)
    goal = Goal((0.6, 0.4, 0.0), mounted("+x", 60.0), hold_s=0.2)
    ap.goto(goal)
    lift = 0.0
    for _ in range(3000):
        s = w.sensors("a")
        out = ap.update(s.time_s, s.state)
        w.step({"a": out.commands[:6], "b": out.commands[6:]})
        loads = [w.bearing_load(r) for r in "ab"]
        assert all(x.ok for x in loads)
        mg = 2 * space_cobot().mass.mass_kg * G
        lift = max(lift, abs(mg - sum(x.normal_n for x in loads)))
        if out.goal_state == "reached":
            break
    assert out.goal_state == "reached"
    ta, tb = w.truth("a"), w.truth("b")
    assert np.linalg.norm(ta.position_m[:2] - (0.6, 0.4)) < 0.05
    np.testing.assert_allclose(ta.rotation, so3.quat_to_rot(np.array(goal.quat_wxyz)), atol=0.09)
    np.testing.assert_allclose(ta.rotation.T @ (tb.position_m - ta.position_m), rel, atol=1e-12)
    assert lift < 1e-9  # the stack's vertical forces cancel: the table carries no lift


# ---------------------------------------------------------------------------
# Scenarios, and a lockstep run over the wire equal to the in-process one
# ---------------------------------------------------------------------------


def test_scenario_mounting_and_kind():
    t = {
        "world": {"kind": "planar", "module_min_m": [-2, -1.5, 0], "module_max_m": [2, 1.5, 1]},
        "robots": [
            {"id": "a", "position_m": [0, 0, 0.3], "mounting": "+x", "attitude_deg": [0, 0, 90]}
        ],
    }
    sc = scenario_of(t)
    assert sc.world.planar
    r = so3.quat_to_rot(np.array(sc.robots[0].quat_wxyz))
    np.testing.assert_allclose(r[:, 0], [0, 0, 1], atol=1e-12)  # body x up
    np.testing.assert_allclose(r[:, 2], [0, -1, 0], atol=1e-12)  # ports along -y, +y
    t["robots"][0]["attitude_deg"] = [5, 0, 90]
    with pytest.raises(ScenarioError, match="only the yaw"):
        scenario_of(t)
    t["robots"][0]["mounting"] = "x"
    with pytest.raises(ScenarioError, match="mounting: must be one of"):
        scenario_of(t)
    t["world"]["kind"] = "flat"
    with pytest.raises(ScenarioError, match="world.kind"):
        scenario_of(t)


PLANAR_TWO = """
    name = "planar-two"
    seed = 3
    [world]
    kind = "planar"
    noise = "paper"
    module_min_m = [-2.0, -1.5, -0.5]
    module_max_m = [2.0, 1.5, 1.0]
    [[robots]]
    id = "a"
    position_m = [-0.8, 0.0, 0.212]
    mounting = "+x"
    [[robots]]
    id = "b"
    position_m = [0.8, 0.1, 0.142]
"""


def test_lockstep_agents_on_the_table_equal_the_in_process_run(router, session, tmp_path):
    """Two agents in planar mode (one on its side, one upright) swap places on the table
    over the wire: every truth frame equals an in-process run of two planar-mode
    autopilots fed the same sensors (their neighbours included)."""
    f = tmp_path / "two.toml"
    f.write_text(textwrap.dedent(PLANAR_TWO))
    goals = {
        "a": Goal((0.8, 0.0, 0.212), mounted("+x", 60.0), hold_s=0.2, task_id="ta"),
        "b": Goal((-0.8, 0.1, 0.142), mounted("+z", -45.0), hold_s=0.2, task_id="tb"),
    }
    truth = TruthLog(session)
    status = {r: StatusLog(session, r) for r in "ab"}
    sim = sim_proc(f, router, 8.0)
    flags = ("--await-task", "--neighbour-wait-ms", "5000", "--planar")
    agents = [AgentProc(router, r, *flags) for r in "ab"]
    try:
        for r, g in goals.items():
            assert goto(session, r, g).ok
        assert sim.proc.wait(timeout=60) == 0
    finally:
        stats = [a.stop_ok() for a in agents]
        sim.stop()
        for s in status.values():
            s.close()
        truth.close()
    assert all(s["late_neighbour_ticks"] == 0 for s in stats), stats
    world = build_world(load_world_file(f))
    assert isinstance(world, PlanarWorld)
    aps = {r: planar_autopilot(world, r) for r in "ab"}
    for r, g in goals.items():
        aps[r].goto(g)
    for k in range(800):
        assert_frame_is(truth.frames[k], world)
        s = world.sensors_batch()
        near = sensed_in_process(world)
        cmds = {}
        for i, r in enumerate(s.ids):
            out = aps[r].update(s.time_s, s.state(i), near[i].positions_m, near[i].velocities_m_s)
            cmds[r] = out.commands
        world.step(cmds)
    for r, g in goals.items():
        assert np.linalg.norm(world.truth(r).position_m - g.position_m) < 0.1, r
        assert world.bearing_load(r).ok


def planar_autopilot(world: PlanarWorld, robot_id: str) -> Autopilot:
    """What the agent builds with ``--planar`` from the describe reply."""
    return Autopilot(
        world.vehicle(robot_id),
        AutopilotParams(controller="paper", plane=PlaneConstraint()),
        world.config.module,
        control_period_s=world.config.control_period_s,
        sensor_noise=EstimatorParams(**dataclasses.asdict(world.config.noise)),
    )


def test_both_worlds_have_the_interface_the_server_uses():
    from sim.interface import SimWorld
    from sim.server import make_world
    from sim.world import World

    planar = make_world(WorldConfig(kind="planar", module=TABLE))
    module = make_world(WorldConfig())
    assert isinstance(planar, PlanarWorld) and type(module) is World
    assert isinstance(planar, SimWorld) and isinstance(module, SimWorld)
