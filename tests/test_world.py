"""The MuJoCo world: dynamics against the vehicle model, contacts, welds, noise, errors."""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
import pytest

from cobot import so3
from cobot.state import RigidBodyState
from cobot.vehicle import MassProperties, space_cobot
from sim import forces
from sim.config import NOISE_PRESETS, CabinDrag, SensorNoise, WorldConfig
from sim.sensors import NoiseDraws, add_noise, noise_generator, robot_key
from sim.world import World

COBOT = space_cobot()
# An awkward vehicle: centre of mass off the origin and a full, asymmetric inertia.
SKEWED = dataclasses.replace(
    COBOT,
    name="skewed",
    mass=MassProperties(
        5.0,
        (0.02, -0.015, 0.03),
        ((0.08, 0.004, -0.002), (0.004, 0.11, 0.003), (-0.002, 0.003, 0.14)),
    ),
)
ONE_STEP = WorldConfig(physics_dt_s=0.001, control_period_s=0.001)


def random_quat(rng: np.random.Generator) -> np.ndarray:
    return so3.quat_normalize(rng.normal(size=4))


def pure_force_command(vehicle, direction) -> tuple[np.ndarray, np.ndarray]:
    """The largest command giving a force along ``direction`` (body) and no moment."""
    a = vehicle.effectiveness()
    u = np.linalg.solve(a, np.r_[direction, 0.0, 0.0, 0.0])
    u /= np.abs(u).max()
    return u, a @ u


# --------------------------------------------------------------------------- model


@pytest.mark.parametrize("vehicle", [COBOT, SKEWED], ids=["cobot", "skewed"])
def test_inertia_is_exactly_the_vehicles(vehicle):
    w = World()
    w.add_robot("a", vehicle, [0, 0, 1])
    m = w.mj_model
    bid = m.body("a").id
    r = so3.quat_to_rot(m.body_iquat[bid])
    inertia = r @ np.diag(m.body_inertia[bid]) @ r.T
    assert m.body_mass[bid] == pytest.approx(vehicle.mass.mass_kg, rel=1e-12)
    # the model's body frame is at the centre of mass; the envelope sits at -com in it
    np.testing.assert_allclose(m.body_ipos[bid], 0.0, atol=1e-15)
    np.testing.assert_allclose(m.geom("a").pos, -vehicle.mass.com, atol=1e-15)
    np.testing.assert_allclose(inertia, vehicle.mass.inertia, atol=1e-12)
    np.testing.assert_allclose(m.opt.gravity, 0.0)


@pytest.mark.parametrize("vehicle", [COBOT, SKEWED], ids=["cobot", "skewed"])
def test_rotor_forces_sum_to_A_u(vehicle):
    rng = np.random.default_rng(1)
    u = rng.uniform(-1, 1, vehicle.n_rotors)
    points, f, tau = forces.rotor_forces(vehicle, u)
    c = vehicle.mass.com
    wrench = np.r_[f.sum(0), (np.cross(points - c, f) + tau).sum(0)]
    np.testing.assert_allclose(wrench, vehicle.effectiveness() @ u, atol=1e-12)


@pytest.mark.parametrize("vehicle", [COBOT, SKEWED], ids=["cobot", "skewed"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_one_step_acceleration_matches_vehicle_model(vehicle, seed):
    """Semi-implicit Euler: v1 = v0 + dt a(t0), so one step shows the model's acceleration:
    the centre of mass at R A_F u / m and J w_dot = A_M u - w x J w about it."""
    rng = np.random.default_rng(seed)
    w = World(ONE_STEP)
    q = random_quat(rng)
    omega = rng.uniform(-2, 2, 3)
    w.add_robot("a", vehicle, [0.3, -0.2, 2.0], q, rng.uniform(-0.5, 0.5, 3), omega)
    u = rng.uniform(-1, 1, vehicle.n_rotors)
    s0 = w.truth("a")
    np.testing.assert_allclose(s0.omega_rad_s, omega, atol=1e-15)
    w.step({"a": u})
    s1 = w.truth("a")
    dt = ONE_STEP.physics_dt_s
    force, moment = np.split(vehicle.effectiveness() @ u, 2)
    j, m, c = vehicle.mass.inertia, vehicle.mass.mass_kg, vehicle.mass.com
    omega_dot = np.linalg.solve(j, moment - np.cross(omega, j @ omega))

    def v_com(s: RigidBodyState) -> np.ndarray:
        return s.velocity_m_s + s.rotation @ np.cross(s.omega_rad_s, c)

    np.testing.assert_allclose((s1.omega_rad_s - s0.omega_rad_s) / dt, omega_dot, atol=1e-9)
    np.testing.assert_allclose((v_com(s1) - v_com(s0)) / dt, s0.rotation @ force / m, atol=1e-9)
    # the per-rotor world view sums to the same force
    _, f_world = w.rotor_forces_world("a")
    np.testing.assert_allclose(f_world.sum(0), s1.rotation @ force, atol=1e-12)


def test_commands_are_clipped_by_the_world():
    rng = np.random.default_rng(3)
    raw = rng.uniform(-4, 4, 6)
    worlds = [World(), World()]
    for w in worlds:
        w.add_robot("a", COBOT, [0, 0, 1])
    worlds[0].step({"a": raw}, n_periods=5)
    worlds[1].step({"a": np.clip(raw, -1, 1)}, n_periods=5)
    np.testing.assert_array_equal(worlds[0].rotor_commands("a"), np.clip(raw, -1, 1))
    a, b = worlds[0].truth("a"), worlds[1].truth("a")
    np.testing.assert_array_equal(a.position_m, b.position_m)
    np.testing.assert_array_equal(a.omega_rad_s, b.omega_rad_s)


def test_missing_robot_means_motors_off():
    w = World()
    w.add_robot("a", COBOT, [0, 0, 1])
    w.add_robot("b", COBOT, [1, 0, 1])
    w.step({"a": np.full(6, 0.5)})
    w.step({"b": np.full(6, 0.5)})
    np.testing.assert_array_equal(w.rotor_commands("a"), np.zeros(6))
    np.testing.assert_array_equal(w.rotor_commands("b"), np.full(6, 0.5))
    w.step()
    assert not np.any(w.rotor_commands("b"))
    assert w.tick == 3 and w.time_s == pytest.approx(0.03)


# ----------------------------------------------------------------------- free drift


def test_free_drift_conserves_momentum():
    """Linear momentum exactly; angular momentum up to the integrator's O(dt) error."""
    drift = []
    for dt in (0.002, 0.001):
        w = World(WorldConfig(physics_dt_s=dt, control_period_s=0.01))
        w.add_robot(
            "a", SKEWED, [0, 0, 2], velocity_m_s=[0.1, 0.05, -0.02], omega_rad_s=[1, 0.5, 2]
        )
        s0 = w.truth("a")
        w.step(n_periods=300)
        s1 = w.truth("a")
        c = SKEWED.mass.com  # momentum is m v_com, v_com = v_origin + R (w x c)
        v_com0 = s0.velocity_m_s + s0.rotation @ np.cross(s0.omega_rad_s, c)
        v_com1 = s1.velocity_m_s + s1.rotation @ np.cross(s1.omega_rad_s, c)
        np.testing.assert_allclose(v_com1, v_com0, atol=1e-12)
        j = SKEWED.mass.inertia
        l0, l1 = s0.rotation @ j @ s0.omega_rad_s, s1.rotation @ j @ s1.omega_rad_s
        drift.append(np.linalg.norm(l1 - l0) / np.linalg.norm(l0))
    assert drift[0] < 2e-3
    assert drift[0] / drift[1] == pytest.approx(2.0, rel=0.05)  # first order in dt


# ------------------------------------------------------------------- determinism


def _run(seed: int) -> tuple[list, list]:
    cfg = WorldConfig(
        seed=seed,
        noise="paper",
        motor_time_constant_s=0.03,
        cabin_drag=CabinDrag.estimate(COBOT.radius_m, COBOT.height_m),
    )
    w = World(cfg)
    w.add_robot("a", COBOT, [0, 0, 1])
    w.add_payload("p", 2.0, 0.1, [0, 0, 0.6])
    w.attach("a", "p")
    rng = np.random.default_rng(7)
    truth, sens = [], []
    for k in range(40):
        if k == 10:
            w.add_robot("b", COBOT, [1.5, 1, 2], random_quat(rng))
        cmds = {rid: rng.uniform(-1, 1, 6) for rid in w.robot_ids}
        w.step(cmds)
        for rid in w.robot_ids:
            truth.append(np.r_[w.truth(rid).position_m, w.truth(rid).quat_wxyz])
            sens.append(np.r_[w.sensors(rid).state.position_m, w.sensors(rid).state.quat_wxyz])
    return truth, sens


def test_same_seed_same_commands_bit_identical():
    t1, s1 = _run(5)
    t2, s2 = _run(5)
    t3, s3 = _run(6)
    np.testing.assert_array_equal(np.array(t1), np.array(t2))
    np.testing.assert_array_equal(np.array(s1), np.array(s2))
    np.testing.assert_array_equal(np.array(t1), np.array(t3))  # noise never touches truth
    assert not np.array_equal(np.array(s1), np.array(s3))


# ------------------------------------------------------------------------- sensors


def test_noise_statistics_match_the_paper_preset():
    """Per-axis sample std within 4 % for N = 10000 (the estimate's std is 0.7 %)."""
    noise = NOISE_PRESETS["paper"]
    q0 = so3.quat_normalize([0.9, 0.1, -0.3, 0.2])
    state = RigidBodyState([1, 2, 3], [0.1, 0, 0], q0, [0, 0.2, 0])
    n = 10000
    samples = [add_noise(state, noise, noise_generator(11, "a", k)) for k in range(n)]
    dp = np.array([s.position_m for s in samples]) - state.position_m
    dv = np.array([s.velocity_m_s for s in samples]) - state.velocity_m_s
    dw = np.array([s.omega_rad_s for s in samples]) - state.omega_rad_s
    r0t = state.rotation.T
    da = np.array([so3.vee(_log(r0t @ s.rotation)) for s in samples])
    for d, std in (
        (dp, noise.position_std_m),
        (dv, noise.velocity_std_m_s),
        (np.degrees(da), noise.attitude_std_deg),
        (np.degrees(dw), noise.omega_std_deg_s),
    ):
        np.testing.assert_allclose(d.std(axis=0), std, rtol=0.04)
        np.testing.assert_allclose(d.mean(axis=0), 0.0, atol=4 * std / math.sqrt(n))
    # independent across axes and ticks
    assert abs(np.corrcoef(dp[:, 0], dp[:, 1])[0, 1]) < 4 / math.sqrt(n)
    assert abs(np.corrcoef(dp[1:, 0], dp[:-1, 0])[0, 1]) < 4 / math.sqrt(n)


def _log(r: np.ndarray) -> np.ndarray:
    """Matrix logarithm of a rotation (small angles, well below pi)."""
    angle = so3.rotation_angle(r)
    return (r - r.T) * (0.5 if angle < 1e-12 else angle / (2 * math.sin(angle)))


def test_sensors_are_truth_plus_seeded_noise():
    w = World(WorldConfig(noise="paper", seed=2))
    w.add_robot("a", COBOT, [0, 0, 1])
    w.add_robot("b", COBOT, [1, 0, 1])
    w.step()
    r1, r2 = w.sensors("a"), w.sensors("a")
    np.testing.assert_array_equal(r1.state.position_m, r2.state.position_m)  # same tick
    expected = add_noise(w.truth("a"), NOISE_PRESETS["paper"], noise_generator(2, "a", 1))
    np.testing.assert_array_equal(r1.state.quat_wxyz, expected.quat_wxyz)
    assert r1.tick == 1 and r1.time_s == pytest.approx(0.01)
    assert not np.array_equal(r1.state.position_m, w.truth("a").position_m)
    assert not np.array_equal(
        r1.state.position_m - w.truth("a").position_m,
        w.sensors("b").state.position_m - w.truth("b").position_m,
    )
    quiet = World()
    quiet.add_robot("a", COBOT, [0, 0, 1])
    s, t = quiet.sensors("a").state, quiet.truth("a")
    np.testing.assert_array_equal(s.position_m, t.position_m)
    np.testing.assert_array_equal(s.quat_wxyz, t.quat_wxyz)


def test_batched_reads_match_single_reads():
    w = World(WorldConfig(noise="paper", seed=4))
    w.add_robot("a", SKEWED, [0, 0, 1], random_quat(np.random.default_rng(0)), [0.1, 0, 0])
    w.add_payload("p", 1.0, 0.1, [1, 1, 1])
    w.add_robot("b", COBOT, [-1, 0, 2], omega_rad_s=[0, 0, 1])
    w.step({"a": np.full(6, 0.2)}, n_periods=3)
    truth, sens = w.truth_batch(), w.sensors_batch()
    assert truth.ids == ("a", "p", "b") and sens.ids == ("a", "b") and sens.tick == 3
    for i, body in enumerate(truth.ids):
        np.testing.assert_array_equal(truth.state(i).position_m, w.truth(body).position_m)
        np.testing.assert_array_equal(truth.state(i).velocity_m_s, w.truth(body).velocity_m_s)
    for i, rid in enumerate(sens.ids):
        np.testing.assert_array_equal(sens.state(i).quat_wxyz, w.sensors(rid).state.quat_wxyz)
        np.testing.assert_array_equal(sens.state(i).omega_rad_s, w.sensors(rid).state.omega_rad_s)
    z = NoiseDraws().draw(4, [robot_key("a"), robot_key("b")], 3)
    np.testing.assert_array_equal(z[1], noise_generator(4, "b", 3).standard_normal(12))
    assert w.sensors_batch(["b"]).ids == ("b",)
    with pytest.raises(ValueError, match="'p' is a payload"):
        w.sensors_batch(["a", "p"])


# ------------------------------------------------------------------------- contacts


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("sign", [-1.0, 1.0])
def test_walls_stop_a_robot(axis, sign):
    cfg = WorldConfig()
    lo, hi = np.array(cfg.module.min_m), np.array(cfg.module.max_m)
    start = (lo + hi) / 2
    start[axis] += sign * ((hi - lo)[axis] / 2 - 1.0)  # 1 m from the wall
    v = np.zeros(3)
    v[axis] = sign * 1.0
    w = World(cfg)
    w.add_robot("a", COBOT, start, velocity_m_s=v)
    half = [COBOT.radius_m, COBOT.radius_m, COBOT.height_m / 2][axis]
    wall = hi[axis] if sign > 0 else lo[axis]
    deepest = 0.0
    for _ in range(300):  # 3 s: it reaches the wall after ~0.8 s
        w.step()
        s = w.truth("a")
        deepest = max(deepest, sign * (s.position_m[axis] - (wall - sign * half)))
    assert deepest < 0.01  # soft contact: a few millimetres at 1 m/s
    assert sign * s.velocity_m_s[axis] <= 1e-6  # stopped or bouncing back, not through


# -------------------------------------------------------------------------- attach


def test_attached_payload_moves_with_the_robot():
    """Force along the line of the two centres: the pair accelerates at F / (m_r + m_p)."""
    w = World()
    w.add_robot("a", COBOT, [0, 0, 1])
    w.add_payload("p", 6.0, 0.15, [0, 0, 0.5])
    assert w.bodies()[1].kind == "payload"
    u, wrench = pure_force_command(COBOT, [0, 0, 1])
    w.step({"a": u})  # not attached yet: the payload stays
    np.testing.assert_array_equal(w.truth("p").velocity_m_s, 0.0)
    w.attach("a", "p")
    assert w.attached_to("a") == ("p",) and w.bodies()[0].attached_to == ("p",)
    rel0 = w.truth("p").position_m - w.truth("a").position_m
    w.step({"a": u}, n_periods=5)  # the weld's transient (time constant 2 dt) dies out
    va, vp = w.truth("a").velocity_m_s, w.truth("p").velocity_m_s
    w.step({"a": u}, n_periods=50)
    expected = wrench[2] / (COBOT.mass.mass_kg + 6.0)
    for body, v0 in (("a", va), ("p", vp)):
        acc = (w.truth(body).velocity_m_s - v0) / 0.5
        np.testing.assert_allclose(acc, [0, 0, expected], rtol=1e-4, atol=1e-9)
    rel1 = w.truth("p").position_m - w.truth("a").position_m
    np.testing.assert_allclose(rel1, rel0, atol=1e-5)
    # detached: the payload coasts, the robot alone accelerates at F / m_r
    w.detach("a", "p")
    assert w.attached_to("a") == ()
    va, vp = w.truth("a").velocity_m_s, w.truth("p").velocity_m_s
    w.step({"a": u}, n_periods=10)
    np.testing.assert_allclose(w.truth("p").velocity_m_s, vp, atol=1e-12)
    acc = (w.truth("a").velocity_m_s - va) / 0.1
    np.testing.assert_allclose(acc, [0, 0, wrench[2] / COBOT.mass.mass_kg], rtol=1e-6, atol=1e-12)


def test_attach_in_motion_conserves_momentum():
    """Welding a moving robot to a resting payload is a perfectly inelastic collision."""
    w = World()
    w.add_robot("a", COBOT, [0, 0, 1], velocity_m_s=[0.3, -0.1, 0.2], omega_rad_s=[0, 0, 0.5])
    w.add_payload("p", 3.0, 0.12, [0, 0, 0.55])
    masses = {"a": COBOT.mass.mass_kg, "p": 3.0}

    def momentum() -> np.ndarray:
        return sum(masses[b] * w.truth(b).velocity_m_s for b in masses)

    def rel_pose() -> np.ndarray:
        sa, sp = w.truth("a"), w.truth("p")
        return sa.rotation.T @ (sp.position_m - sa.position_m)

    p0 = momentum()
    r0 = rel_pose()
    w.attach("a", "p")
    w.step(n_periods=50)
    np.testing.assert_allclose(momentum(), p0, atol=1e-10)
    # one rigid body from then on: same angular velocity, fixed relative position
    # (to the weld's micrometre compliance under the centripetal load)
    np.testing.assert_allclose(w.truth("p").omega_rad_s, w.truth("a").omega_rad_s, atol=1e-6)
    np.testing.assert_allclose(rel_pose(), r0, atol=1e-5)


# ---------------------------------------------------------------- run-time changes


def test_spawn_and_remove_at_run_time_keep_the_others_state():
    w = World()
    w.add_robot("a", COBOT, [0, 0, 1], velocity_m_s=[0.1, 0, 0], omega_rad_s=[0.2, 0.1, 0.3])
    w.step({"a": np.full(6, 0.3)}, n_periods=20)
    before = w.truth("a")
    tick = w.tick
    w.add_robot("b", COBOT, [-2, 1, 3])
    w.add_payload("box", 1.0, 0.1, [2, -1, 3])
    after = w.truth("a")
    for f in ("position_m", "velocity_m_s", "quat_wxyz", "omega_rad_s"):
        np.testing.assert_array_equal(getattr(after, f), getattr(before, f))
    np.testing.assert_array_equal(w.rotor_commands("a"), np.full(6, 0.3))
    assert w.tick == tick
    w.step({"a": np.full(6, 0.3), "b": np.full(6, -0.3)}, n_periods=5)
    before = {b: w.truth(b) for b in ("a", "box")}
    w.remove("b")
    assert w.body_ids == ("a", "box") and w.robot_ids == ("a",)
    for b, s in before.items():
        np.testing.assert_array_equal(w.truth(b).position_m, s.position_m)
        np.testing.assert_array_equal(w.truth(b).velocity_m_s, s.velocity_m_s)
    w.step({"a": np.full(6, 0.3)})


def test_removing_an_attached_body_drops_its_weld():
    w = World()
    w.add_robot("a", COBOT, [0, 0, 1])
    w.add_payload("p", 1.0, 0.1, [0, 0, 0.6])
    w.attach("a", "p")
    w.remove("p")
    assert w.attached_to("a") == () and w.mj_model.neq == 0
    w.add_payload("p", 1.0, 0.1, [0, 0, 0.6])  # the id is free again
    w.attach("p", "a")
    assert w.attached_to("p") == ("a",)


# ---------------------------------------------------------------- optional effects


def test_motor_lag_is_first_order():
    tau = 0.02
    w = World(dataclasses.replace(ONE_STEP, motor_time_constant_s=tau))
    w.add_robot("a", COBOT, [0, 0, 1])
    u = np.linspace(-1, 1, 6)
    for k in range(1, 31):
        w.step({"a": u})
        np.testing.assert_allclose(
            w.rotor_commands("a"), u * (1 - math.exp(-k * 0.001 / tau)), rtol=1e-12, atol=1e-15
        )


@pytest.mark.parametrize(
    ("drag", "exact"),
    [
        (CabinDrag(linear_n_s_m=0.6), lambda t: 0.5 * math.exp(-0.6 * t / 6.05)),
        (CabinDrag(quadratic_n_s2_m2=0.5), lambda t: 0.5 / (1 + 0.5 * 0.5 * t / 6.05)),
    ],
    ids=["linear", "quadratic"],
)
def test_cabin_drag_slows_a_coasting_robot(drag, exact):
    w = World(WorldConfig(cabin_drag=drag))
    w.add_robot("a", COBOT, [-2, 0, 2], velocity_m_s=[0.5, 0, 0])
    w.step(n_periods=200)
    # semi-implicit Euler: relative error of order dt * (decay rate) * t
    assert w.truth("a").velocity_m_s[0] == pytest.approx(exact(2.0), rel=1e-3)


def test_angular_drag_slows_a_spinning_robot():
    k = 0.05
    w = World(WorldConfig(cabin_drag=CabinDrag(angular_linear_nm_s_rad=k)))
    w.add_robot("a", COBOT, [0, 0, 2], omega_rad_s=[0, 0, 3.0])
    w.step(n_periods=200)
    jzz = COBOT.mass.inertia[2, 2]
    assert w.truth("a").omega_rad_s[2] == pytest.approx(3.0 * math.exp(-k * 2.0 / jzz), rel=1e-3)


def test_drag_estimate_for_the_cobot():
    d = CabinDrag.estimate(0.21, 0.28)
    assert d.quadratic_n_s2_m2 == pytest.approx(1.225 * 0.21 * 0.28, rel=1e-12)


# ------------------------------------------------------------------------- config


def test_config_from_dict():
    cfg = WorldConfig.from_dict(
        {
            "module_min_m": [-2, -2, 0],
            "module_max_m": [2, 2, 3],
            "physics_dt_s": 0.001,
            "control_period_s": 0.02,
            "seed": 9,
            "noise": "paper",
            "motor_time_constant_s": 0.05,
            "cabin_drag": {"quadratic_n_s2_m2": 0.07},
        }
    )
    assert cfg.substeps == 20 and cfg.seed == 9
    assert cfg.noise == SensorNoise(0.02, 0.02, 5.0, 1.0)
    assert cfg.cabin_drag == CabinDrag(quadratic_n_s2_m2=0.07)
    assert cfg.module.max_m == (2.0, 2.0, 3.0)
    assert WorldConfig.from_dict({}) == WorldConfig()
    w = World(cfg)
    assert w.mj_model.opt.timestep == 0.001
    np.testing.assert_allclose(w.mj_model.geom("wall:+z").pos[2], 3.1)


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"gravity": 1}, "world.gravity: unknown key"),
        ({"physics_dt_s": 0.002, "control_period_s": 0.005}, "control_period_s"),
        ({"noise": "loud"}, "world.noise: unknown preset 'loud'"),
        ({"noise": {"position_std_m": -1}}, "world.noise.position_std_m"),
        ({"seed": -1}, "seed"),
        ({"seed": 1.5}, "world.seed"),
        ({"module_min_m": [0, 0]}, "world.module_min_m"),
        ({"module_min_m": [0, 0, 0], "module_max_m": [1, -1, 1]}, "module"),
        ({"cabin_drag": {"drag": 1}}, "world.cabin_drag.drag"),
        ({"motor_time_constant_s": 0}, "world.motor_time_constant_s"),
    ],
)
def test_config_errors_name_the_field(table, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace("[", r"\[")):
        WorldConfig.from_dict(table)


# ------------------------------------------------------------------------- errors


@pytest.fixture
def world() -> World:
    w = World()
    w.add_robot("r1", COBOT, [0, 0, 1])
    w.add_payload("ball", 1.0, 0.1, [1, 1, 1])
    return w


@pytest.mark.parametrize(
    ("commands", "message"),
    [
        ({"r1": [0.1] * 5}, "robot 'r1': expected 6 rotor commands"),
        ({"r1": [0.1] * 5 + [float("nan")]}, "robot 'r1': non-finite"),
        ({"r1": [0.1] * 5 + [float("inf")]}, "robot 'r1': non-finite"),
        ({"r1": ["a"] * 6}, "robot 'r1': not numbers"),
        ({"ghost": [0.0] * 6}, "unknown robot 'ghost'"),
        ({"ball": [0.0] * 6}, "'ball' is a payload, not a robot"),
    ],
)
def test_bad_commands_name_the_robot_and_step_nothing(world, commands, message):
    before = world.truth("r1")
    with pytest.raises(ValueError, match=message):
        world.step(commands)
    assert world.tick == 0
    np.testing.assert_array_equal(world.truth("r1").position_m, before.position_m)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"robot_id": "r2", "position_m": [3.9, 0, 1]}, "robot 'r2'.*outside the module"),
        ({"robot_id": "r2", "position_m": [0, 0, 4.9]}, "robot 'r2'.*outside the module"),
        ({"robot_id": "r2", "position_m": [0, 0, 1.2]}, "robot 'r2'.*overlaps body 'r1'"),
        ({"robot_id": "r1", "position_m": [2, 0, 1]}, "robot 'r1'.*already exists"),
        ({"robot_id": "a b", "position_m": [2, 0, 1]}, "robot 'a b'.*id must be"),
        ({"robot_id": "r2", "position_m": [2, 0]}, "robot 'r2'.*position_m"),
        ({"robot_id": "r2", "position_m": [2, 0, 1], "quat_wxyz": [0, 0, 0, 0]}, "robot 'r2'"),
    ],
)
def test_bad_robot_placement_names_the_robot(world, kwargs, message):
    n_bodies = world.mj_model.nbody
    with pytest.raises(ValueError, match=message):
        world.add_robot(vehicle=COBOT, **kwargs)
    assert world.mj_model.nbody == n_bodies and world.body_ids == ("r1", "ball")
    world.step({"r1": np.zeros(6)})


def test_tilted_robot_envelope_must_fit():
    w = World()
    lying = so3.rot_to_quat(so3.axis_angle_to_rot([1, 0, 0], math.pi / 2))
    w.add_robot("up", COBOT, [0, 0, 4.85])  # upright: half-height 0.14 fits under z = 5
    with pytest.raises(ValueError, match="robot 'side'.*outside"):
        w.add_robot("side", COBOT, [1, 0, 4.85], lying)  # on its side: needs 0.21


def test_other_errors_name_the_body(world):
    with pytest.raises(ValueError, match="unknown body 'nope'"):
        world.truth("nope")
    with pytest.raises(ValueError, match="'ball' is a payload"):
        world.sensors("ball")
    with pytest.raises(ValueError, match="unknown body 'nope'"):
        world.attach("r1", "nope")
    with pytest.raises(ValueError, match="'r1' to itself"):
        world.attach("r1", "r1")
    with pytest.raises(ValueError, match="'r1' and 'ball' are not attached"):
        world.detach("r1", "ball")
    world.attach("r1", "ball")
    with pytest.raises(ValueError, match="'ball' and 'r1' are already attached"):
        world.attach("ball", "r1")
    with pytest.raises(ValueError, match="payload 'p2'.*mass_kg"):
        world.add_payload("p2", -1.0, 0.1, [2, 2, 2])
    with pytest.raises(ValueError, match="payload 'p2'.*outside the module"):
        world.add_payload("p2", 1.0, 0.1, [0, 0, -0.95])
    with pytest.raises(ValueError, match="payload 'p2'.*overlaps body 'r1'"):
        world.add_payload("p2", 1.0, 0.1, [0.25, 0, 1])
    with pytest.raises(ValueError, match="unknown body 'nope'"):
        world.remove("nope")
    with pytest.raises(ValueError, match="n_periods"):
        world.step(n_periods=0)


def test_model_is_mujoco_not_a_mock():
    w = World()
    assert isinstance(w.mj_model, mujoco.MjModel) and w.mj_model.ngeom == 6


def test_remove_last_robot_with_payload_left():
    from cobot.vehicle import space_cobot as _cobot
    from sim.config import WorldConfig as _Cfg
    from sim.world import World as _World

    w = _World(_Cfg())
    w.add_robot("r1", _cobot("r1"), [0, 0, 1])
    w.add_payload("p1", 1.0, 0.1, [1, 0, 1])
    w.step({"r1": [0.5] * 6})
    w.remove("r1")
    assert w.robot_ids == () and w.body_ids == ("p1",)
    w.step()
    assert w.truth("p1").position_m[0] == 1.0


# ---------------------------------------------------------------- docks and crew


def test_config_takes_coupling_and_battery_keys():
    c = WorldConfig.from_dict(
        {
            "couple_distance_m": 0.05,
            "couple_angle_deg": 10,
            "couple_speed_m_s": 0.2,
            "couple_omega_rad_s": 0.5,
            "contact_gap_s": 0.3,
            "battery_capacity_wh": 30.0,
            "avionics_w": 8.0,
            "max_charge_w": 45.0,
            "motor_efficiency": 0.7,
            "charge_efficiency": 0.9,
            "rotor_rated_power_w": 20.0,
        }
    )
    r = c.coupling_rule
    assert (r.distance_m, r.angle_deg, r.speed_m_s, r.omega_rad_s) == (0.05, 10, 0.2, 0.5)
    assert c.contact_gap_s == 0.3
    b = c.battery
    assert (b.capacity_wh, b.avionics_w, b.max_charge_w) == (30.0, 8.0, 45.0)
    assert (b.motor_efficiency, b.charge_efficiency, b.rotor_rated_power_w) == (0.7, 0.9, 20.0)
    for table, message in [
        ({"couple_angle_deg": 120}, "couple_angle_deg"),
        ({"couple_distance_m": 0}, "couple_distance_m"),
        ({"motor_efficiency": 1.2}, "motor_efficiency"),
        ({"avionics_w": "x"}, "world.avionics_w"),
    ]:
        with pytest.raises(ValueError, match=message):
            WorldConfig.from_dict(table)


def test_a_dock_is_a_fixed_box_behind_its_port():
    w = World()
    w.add_dock("d1", [0, 0, -0.9], [0, 0, 1], rated_power_w=80.0, link_efficiency=0.9)
    w.add_dock("wall", [3.9, 0, 2], [-1, 0, 0])  # on the +x wall, facing -x
    assert w.dock_ids == ("d1", "wall") and w.robot_ids == ()
    s = w.truth("wall")
    np.testing.assert_allclose(s.position_m, [3.9, 0, 2])
    np.testing.assert_allclose(s.rotation[:, 2], [-1, 0, 0], atol=1e-15)
    np.testing.assert_array_equal(s.velocity_m_s, 0.0)
    info = {b.body_id: b for b in w.bodies()}["d1"]
    assert (info.kind, info.shape, info.ports, info.n_rotors) == ("dock", "box", ("dock",), 0)
    v = w.body_vehicle("d1")
    assert v is not None and v.port("dock").position_m == (0.0, 0.0, 0.0)
    assert v.port("dock").axis == (0.0, 0.0, 1.0)
    pos, axis = w.port_pose("wall", "dock")
    np.testing.assert_allclose(pos, [3.9, 0, 2])
    np.testing.assert_allclose(axis, [-1, 0, 0], atol=1e-15)
    st = w.dock("d1")
    assert (st.rated_power_w, st.link_efficiency, st.power_on, st.armed) == (80.0, 0.9, True, True)
    assert st.occupants == () and st.supplied_w == 0.0
    # a robot flying into it stops there: it is as solid as a wall
    w.add_robot("r1", COBOT, [0, 0, -0.5], velocity_m_s=[0, 0, -0.3])
    w.step(n_periods=200)
    assert w.truth("r1").position_m[2] > -0.9 + COBOT.height_m / 2 - 0.01
    np.testing.assert_allclose(w.truth("d1").position_m, [0, 0, -0.9])
    w.remove("d1")
    assert w.dock_ids == ("wall",) and "d1" not in w.body_ids
    w.step()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"port_position_m": [0, 0, -0.95], "port_axis": [0, 0, 1]}, "dock 'd2'.*outside"),
        ({"port_position_m": [0, 0, 0], "port_axis": [0, 0, 2]}, "dock 'd2'.*port_axis.*unit"),
        ({"port_position_m": [0, 0], "port_axis": [0, 0, 1]}, "dock 'd2'.*port_position_m"),
        (
            {"port_position_m": [0, 0, 1.1], "port_axis": [0, 0, -1]},
            "dock 'd2'.*overlaps body 'r1'",
        ),
        (
            {"port_position_m": [0, 2, 0], "port_axis": [0, 0, 1], "link_efficiency": 1.5},
            "dock 'd2'.*link_efficiency",
        ),
        ({"dock_id": "r1", "port_position_m": [0, 2, 0], "port_axis": [0, 0, 1]}, "exists"),
    ],
)
def test_bad_docks_name_the_problem(world, kwargs, message):
    kwargs = {"dock_id": "d2", **kwargs}
    with pytest.raises(ValueError, match=message):
        world.add_dock(**kwargs)
    assert world.body_ids == ("r1", "ball") and world.mj_model.nbody == 3


def test_crew_follows_its_path_and_pushes_robots():
    w = World()
    path = [(0.0, -2.0, 0.0, 1.0), (4.0, 2.0, 0.0, 1.0)]  # 1 m/s along +x
    w.add_crew("astro", 0.25, path)
    w.add_robot("r1", COBOT, [0.5, 0.0, 1.0])
    w.step(n_periods=100)
    s = w.truth("astro")
    np.testing.assert_allclose(s.position_m, [-1.0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(s.velocity_m_s, [1.0, 0, 0], atol=1e-12)
    events = []
    for _ in range(200):
        events += w.step()
    # it walked into the robot and pushed it on (a kinematic body: it is not slowed)
    assert [(e.kind, e.bodies, e.detail["reason"]) for e in events] == [
        ("contact", ("astro", "r1"), "no_port")
    ]
    assert w.truth("r1").velocity_m_s[0] > 0.5
    np.testing.assert_allclose(w.truth("astro").position_m, [1.0, 0, 1], atol=1e-12)
    assert w.truth_batch().ids == ("astro", "r1")
    assert {b.body_id: b.kind for b in w.bodies()} == {"astro": "crew", "r1": "robot"}
    v = w.body_vehicle("astro")
    assert v is not None and v.n_rotors == 0 and v.radius_m == 0.25 and not v.ports


def test_robots_sense_the_crew_within_range_nearest_first():
    w = World(WorldConfig(obstacle_range_m=1.0, max_obstacles=2))
    w.add_robot("r1", COBOT, [0.0, 0.0, 1.0])
    w.add_robot("r2", COBOT, [3.0, 0.0, 1.0])
    # Surface distances from r1's centre: 0.75 (b), 0.75 (a), 0.95 (c), 1.05 (d).
    w.add_crew("b", 0.25, [(0.0, 1.0, 0.0, 1.0)])
    w.add_crew("a", 0.25, [(0.0, 0.0, 1.0, 1.0)])
    w.add_crew("c", 0.2, [(0.0, 0.0, 0.0, 2.15), (10.0, 1.0, 0.0, 2.15)])
    w.add_crew("d", 0.25, [(0.0, -1.3, 0.0, 1.0)])
    seen = w.obstacles_batch()
    assert list(seen) == ["r1"]  # r2 has nobody within 1 m (b at 1.75)
    # nearest first, ties by id, at most max_obstacles
    assert [(o.body_id, o.distance_m) for o in seen["r1"]] == [("a", 0.75), ("b", 0.75)]
    w2 = World(WorldConfig(obstacle_range_m=1.0))
    w2.add_robot("r1", COBOT, [0.0, 0.0, 1.0])
    w2.add_crew("c", 0.2, [(0.0, 0.0, 0.0, 2.15), (10.0, 1.0, 0.0, 2.15)])
    w2.add_crew("d", 0.25, [(0.0, -1.3, 0.0, 1.0)])
    w2.step(n_periods=100)  # c walked 0.1 m along +x: still 0.955 m away; d beyond
    (c,) = w2.obstacles_batch()["r1"]
    truth = w2.truth("c")
    assert c.body_id == "c" and c.radius_m == 0.2
    np.testing.assert_array_equal(c.position_m, truth.position_m)
    np.testing.assert_array_equal(c.velocity_m_s, truth.velocity_m_s)
    np.testing.assert_allclose(c.velocity_m_s, [0.1, 0.0, 0.0], atol=1e-12)
    assert c.distance_m == pytest.approx(math.hypot(0.1, 1.15) - 0.2, abs=1e-6)
    assert World().obstacles_batch() == {}  # no crew: nothing sensed
    with pytest.raises(ValueError, match="max_obstacles"):
        WorldConfig(max_obstacles=17)
    with pytest.raises(ValueError, match="world.obstacle_range_m"):
        WorldConfig.from_dict({"obstacle_range_m": -1.0})
    assert WorldConfig.from_dict({"obstacle_range_m": 2.0}).obstacle_range_m == 2.0


def test_crew_path_loops_and_errors_name_the_field():
    w = World()
    w.add_crew("c", 0.2, [(0.0, (0, 0, 1)), (1.0, (1, 0, 1)), (2.0, (0, 0, 1))], loop=True)
    w.step(n_periods=250)  # 2.5 s: half-way along the first leg again
    np.testing.assert_allclose(w.truth("c").position_m, [0.5, 0, 1], atol=1e-12)
    for kwargs, message in [
        ({"path": []}, "path must be"),
        ({"path": [(0, 0, 0)]}, r"path\[0\]: expected"),
        ({"path": [(1, 0, 0, 0), (0, 1, 0, 0)]}, r"path\[1\] t_s: times must increase"),
        ({"path": [(0, 3.9, 0, 0)]}, r"path\[0\].*outside the module"),
        ({"path": [(0, 0, 0, 0)], "loop": True}, "loop needs"),
        ({"path": [(0, 2, 2, 2)], "radius_m": 0}, "radius_m"),
    ]:
        kwargs = {"radius_m": 0.2, **kwargs}
        with pytest.raises(ValueError, match=f"crew 'x': {message}"):
            w.add_crew("x", **kwargs)
    w.add_robot("r1", COBOT, [2, 2, 2])
    with pytest.raises(ValueError, match="crew 'x'.*overlaps body 'r1'"):
        w.add_crew("x", 0.2, [(0, 2, 2, 2.3)])
    assert w.body_ids == ("c", "r1")
    with pytest.raises(ValueError, match="cannot attach crew 'c'"):
        w.attach("r1", "c")
