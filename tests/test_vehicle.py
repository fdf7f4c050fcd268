"""Vehicle model and attainable wrenches: analytic and property tests."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from cobot import so3
from cobot.attainable import (
    NotHolonomicError,
    analyse,
    condition_number,
    facets,
    max_force_along,
    max_force_along_lp,
    max_torque_along,
    rank,
)
from cobot.vehicle import (
    PROPELLER_4IN,
    MassProperties,
    Propeller,
    Rotor,
    actuation_columns,
    combine,
    combine_mass,
    hexarotor_matrix,
    space_cobot,
)

MAGIC = np.degrees(np.arctan(np.sqrt(2.0)))  # 54.7356 deg
ALT = np.array([-1, 1, -1, 1, -1, 1])


def rng_dirs(n: int, seed: int = 0) -> np.ndarray:
    d = np.random.default_rng(seed).normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_column_by_hand():
    # One rotor at (d, 0, 0) tilted phi about the radial axis (theta = 0):
    # u = (0, -sin phi, cos phi); r x u = (0, -d cos phi, -d sin phi).
    d, k, phi, w = 0.16, 0.01, np.radians(30.0), -1
    a = hexarotor_matrix(np.array([phi, 0, 0, 0, 0, 0]), [w, 1, 1, 1, 1, 1], d, k)[:, 0]
    s, c = np.sin(phi), np.cos(phi)
    expected = [0.0, -s, c, 0.0 - w * k * 0.0, -(d * c - w * k * s), -d * s - w * k * c]
    np.testing.assert_allclose(a, expected, atol=1e-15)


def test_paper_column_formula_all_rotors():
    # The paper's closed form of a_i (Sec. III) for every rotor of a random design.
    rng = np.random.default_rng(1)
    phi = rng.uniform(-1, 1, 6)
    w = rng.choice([-1, 1], 6)
    d, k = 0.16, 0.01
    a = hexarotor_matrix(phi, w, d, k)
    th = np.arange(6) * np.pi / 3
    g = d * np.cos(phi) - w * k * np.sin(phi)
    exp = np.stack(
        [
            np.sin(th) * np.sin(phi),
            -np.cos(th) * np.sin(phi),
            np.cos(phi),
            g * np.sin(th),
            -g * np.cos(th),
            -d * np.sin(phi) - w * k * np.cos(phi),
        ]
    )
    np.testing.assert_allclose(a, exp, atol=1e-15)


def test_vehicle_matrix_is_k1_times_dimensionless():
    v = space_cobot()
    a = v.effectiveness()
    a0 = hexarotor_matrix(np.radians([55, -55] * 3), ALT, 0.16, PROPELLER_4IN.ratio_m)
    np.testing.assert_allclose(a, PROPELLER_4IN.k1_n * a0, rtol=1e-12, atol=1e-14)


def test_propeller_ratio_is_papers():
    assert PROPELLER_4IN.ratio_m == pytest.approx(0.01, rel=2e-3)
    with pytest.raises(ValueError, match="diameter_m"):
        Propeller("bad", -0.1, 0.1, 0.05, 100)


def test_magic_angle_gives_force_two():
    res = analyse(hexarotor_matrix(np.radians([MAGIC, -MAGIC] * 3), ALT))
    assert res.rank == 6 and res.holonomic
    assert res.F_max == pytest.approx(2.0, abs=1e-9)


def test_paper_selected_design_values():
    res = analyse(hexarotor_matrix(np.radians([55, -55] * 3), ALT))
    assert round(res.F_max, 3) == 2.000
    assert res.M_max == pytest.approx(0.2786, abs=5e-5)


@pytest.mark.parametrize(
    "phi,fmax,mmax",
    [
        (54.74, 2.000, 0.2798),
        (53.73, 1.999, 0.2844),
        (49.56, 1.969, 0.3009),
        (38.84, 1.745, 0.3206),
    ],
)
def test_paper_table_rows_evaluate(phi, fmax, mmax):
    res = analyse(hexarotor_matrix(np.radians([phi, -phi] * 3), ALT))
    assert round(res.F_max, 3) == fmax
    assert round(res.M_max, 4) == mmax


def test_closed_form_equals_facets_and_lp_on_square():
    rng = np.random.default_rng(2)
    for _ in range(5):
        a = hexarotor_matrix(rng.uniform(-1, 1, 6), rng.choice([-1, 1], 6))
        inv = np.linalg.inv(a)
        b, c = inv[:, :3], inv[:, 3:]
        res = analyse(a)
        assert res.F_max == pytest.approx(np.min(1 / np.linalg.norm(b, axis=1)), rel=1e-12)
        assert res.M_max == pytest.approx(np.min(1 / np.linalg.norm(c, axis=1)), rel=1e-12)
        for e in rng_dirs(4, int(rng.integers(1 << 30))):
            closed = np.min(1 / np.abs(b @ e))
            assert max_force_along(a, e) == pytest.approx(closed, rel=1e-9)
            assert max_force_along_lp(a, e) == pytest.approx(closed, rel=1e-7)
            assert max_torque_along(a, e) == pytest.approx(np.min(1 / np.abs(c @ e)), rel=1e-9)
            assert max_force_along_lp(a, e, torque=True) == pytest.approx(
                np.min(1 / np.abs(c @ e)), rel=1e-7
            )


def test_worst_direction_attains_fmax():
    a = hexarotor_matrix(np.radians([55, -55] * 3), ALT)
    res = analyse(a)
    assert max_force_along_lp(a, res.worst_force_direction) == pytest.approx(res.F_max, rel=1e-7)
    assert max_force_along_lp(a, res.worst_torque_direction, torque=True) == pytest.approx(
        res.M_max, rel=1e-7
    )
    # No sampled direction does worse than the reported minimum.
    assert min(max_force_along(a, e) for e in rng_dirs(200)) >= res.F_max - 1e-12


def test_rank_deficient_reported_not_raised():
    a = hexarotor_matrix(np.zeros(6), ALT)  # all axes parallel: no lateral force
    res = analyse(a)
    assert not res.holonomic and res.rank < 6
    assert res.message == f"rank {res.rank} < 6: not holonomic"
    with pytest.raises(NotHolonomicError, match="not holonomic"):
        facets(a)
    assert condition_number(a) == float("inf")


def test_failed_rotor_is_rank_five():
    v = space_cobot().with_rotors_removed([3])
    a = v.effectiveness()
    assert a.shape == (6, 5) and rank(a) == 5
    assert analyse(a).message == "rank 5 < 6: not holonomic"
    # It still has force along some directions (LP works on any A).
    assert max_force_along_lp(a, [0, 0, 1]) >= 0.0


def test_bad_matrix_shape_is_named():
    with pytest.raises(ValueError, match="6 x N"):
        analyse(np.zeros((5, 6)))
    with pytest.raises(ValueError, match="non-finite"):
        analyse(np.full((6, 6), np.nan))


def test_sign_rotation_invariance():
    # Rotating the pattern (phi_i, w_i) -> (phi_{i+1}, w_{i+1}) is a rotation of
    # the vehicle by 60 degrees: F^max and M^max do not change.
    rng = np.random.default_rng(3)
    phi = rng.uniform(-1, 1, 6)
    w = rng.choice([-1, 1], 6)
    base = analyse(hexarotor_matrix(phi, w))
    for k in range(1, 6):
        r = analyse(hexarotor_matrix(np.roll(phi, k), np.roll(w, k)))
        assert r.F_max == pytest.approx(base.F_max, rel=1e-10)
        assert r.M_max == pytest.approx(base.M_max, rel=1e-10)


def test_global_flip_with_mirrored_tilts_is_invariant_but_flip_alone_is_not():
    # (phi, w) -> (-phi, -w) is the mirror image of the vehicle: same F and M.
    rng = np.random.default_rng(4)
    phi = rng.uniform(-1, 1, 6)
    w = rng.choice([-1, 1], 6)
    base = analyse(hexarotor_matrix(phi, w))
    mirror = analyse(hexarotor_matrix(-phi, -w))
    assert mirror.F_max == pytest.approx(base.F_max, rel=1e-10)
    assert mirror.M_max == pytest.approx(base.M_max, rel=1e-10)
    # Flipping w alone changes the torque capability in general.
    flip = analyse(hexarotor_matrix(phi, -w))
    assert abs(flip.M_max - base.M_max) > 1e-4


def test_stack_of_two_has_twice_the_force():
    v = space_cobot()
    h = v.height_m
    stack = combine([(v, [0, 0, 0], [1, 0, 0, 0]), (v, [0, 0, h], [1, 0, 0, 0])])
    a = stack.effectiveness()
    assert a.shape == (6, 12)
    assert stack.rotor_owner == ("cobot",) * 12
    single = analyse(v.effectiveness())
    res = analyse(a)
    assert res.F_max >= 2 * single.F_max - 1e-9
    e = np.array(res.worst_force_direction)
    assert max_force_along_lp(a, e) == pytest.approx(res.F_max, rel=1e-7)
    for e in rng_dirs(10, 5):
        assert max_force_along(a, e) == pytest.approx(max_force_along_lp(a, e), rel=1e-7)
        assert max_torque_along(a, e) == pytest.approx(
            max_force_along_lp(a, e, torque=True), rel=1e-7
        )


def test_stack_turned_upside_down_port_to_port():
    # Second robot flipped (rotated pi about x), top port to top port.
    v = space_cobot()
    q = [0.0, 1.0, 0.0, 0.0]
    stack = combine([(v, [0, 0, 0], [1, 0, 0, 0]), (v, [0, 0, v.height_m], q)])
    res = analyse(stack.effectiveness())
    assert res.F_max >= 2 * analyse(v.effectiveness()).F_max - 1e-9


def test_combine_mass_parallel_axis():
    # Two point-like spheres on the x axis: J_yy = J_zz = 2 * 2 m (d/2)^2 + own.
    m, r, d = 2.0, 0.01, 1.0
    s = MassProperties.solid_sphere(m, r)
    comb = combine_mass([(s, [0, 0, 0], [1, 0, 0, 0]), (s, [d, 0, 0], [1, 0, 0, 0])])
    own = 0.4 * m * r * r
    assert comb.mass_kg == 4.0
    np.testing.assert_allclose(comb.com, [0.5, 0, 0])
    np.testing.assert_allclose(
        np.diag(comb.inertia), [2 * own, 2 * own + 2 * m * 0.25, 2 * own + 2 * m * 0.25]
    )


def test_combine_rotated_inertia():
    cyl = MassProperties.solid_cylinder(3.0, 0.2, 1.0)
    rot = so3.rot_to_quat(so3.axis_angle_to_rot([1, 0, 0], np.pi / 2))
    comb = combine_mass([(cyl, [0, 0, 0], rot)])
    np.testing.assert_allclose(np.diag(comb.inertia), np.diag(cyl.inertia)[[0, 2, 1]], atol=1e-12)


def test_cobot_inertia_physical():
    v = space_cobot()
    j = v.mass.inertia
    assert v.mass.mass_kg == 6.05
    assert j[0, 0] == pytest.approx(0.1062, abs=1e-4)
    assert j[2, 2] == pytest.approx(0.1334, abs=1e-4)
    with pytest.raises(ValueError, match="triangle"):
        MassProperties(1.0, (0, 0, 0), ((1, 0, 0), (0, 1, 0), (0, 0, 3)))


def test_rotor_validation_names_field():
    with pytest.raises(ValueError, match="spin"):
        Rotor((0, 0, 0), (0, 0, 1), 2, 1.0, 0.01)
    with pytest.raises(ValueError, match="axis"):
        Rotor((0, 0, 0), (0, 0, 2), 1, 1.0, 0.01)


def test_any_layout_generic():
    # Eight rotors on a cube's corners pointing along random axes: rank 6,
    # columns follow the paper's formula one by one.
    rng = np.random.default_rng(7)
    pos = np.array(list(itertools.product([-0.1, 0.1], repeat=3)))
    ax = rng.normal(size=(8, 3))
    ax /= np.linalg.norm(ax, axis=1, keepdims=True)
    w = rng.choice([-1, 1], 8)
    a = actuation_columns(pos, ax, w, 2.0, 0.03)
    for i in range(8):
        np.testing.assert_allclose(a[:3, i], 2.0 * ax[i])
        np.testing.assert_allclose(a[3:, i], 2.0 * np.cross(pos[i], ax[i]) - w[i] * 0.03 * ax[i])
    assert rank(a) == 6
    res = analyse(a)
    for e in rng_dirs(5, 8):
        assert max_force_along(a, e) >= res.F_max - 1e-12
