"""The layout optimiser (Sec. IV): symmetry, gradients, shadow minima, the paper's table, CLI."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cobot.attainable import analyse
from cobot.design.cli import _Progress
from cobot.design.nbi import (
    PAPER_SHADOW,
    PAPER_TABLE,
    FrontSettings,
    NBILine,
    hypervolume,
    pareto_front,
    spin_patterns,
)
from cobot.design.optimise import Minimax, screen, solve_local
from cobot.design.orbits import (
    Symmetry,
    apply,
    canonical,
    class_of,
    rotation_orbits,
    spin_classes,
    symmetries,
)
from cobot.design.problem import (
    SINGULAR_VALUE,
    DesignProblem,
    SpinLayout,
    design_pq,
    evaluate_layout,
)
from cobot.vehicle import hexarotor_matrix
from launch.cli import main

# one worker runs this module: its module-scoped fixture is built once (pytest-xdist)
pytestmark = pytest.mark.xdist_group("test_design")

MAGIC_DEG = math.degrees(math.atan(math.sqrt(2.0)))  # 54.7356: orthogonal thrust axes
ALT = (-1, 1, -1, 1, -1, 1)
D, RATIO = 0.16, 0.01


def random_designs(n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    return [(rng.uniform(-1.0, 1.0, 6), rng.choice([-1, 1], 6)) for _ in range(n)]


def block(r1: np.ndarray, r2: np.ndarray) -> np.ndarray:
    out = np.zeros((6, 6))
    out[:3, :3], out[3:, 3:] = r1, r2
    return out


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ---------------------------------------------------------------------------
# Orbits and symmetry
# ---------------------------------------------------------------------------


def test_fourteen_rotation_orbits_and_eight_classes():
    orbits = rotation_orbits(6)
    assert len(orbits) == 14
    assert sum(len(o) for o in orbits) == 64 == len({w for o in orbits for w in o})
    classes = spin_classes(6)
    assert len(classes) == 8
    assert sum(len(c.members) for c in classes) == 64
    # Every rotation orbit lies in exactly one class.
    merged = sorted(r for c in classes for r in c.rotation_orbits)
    assert merged == sorted(o[0] for o in orbits)
    alt = class_of(ALT)
    assert alt.representative == ALT and alt.rotation_orbits == (ALT,)
    assert class_of((1, 1, 1, -1, -1, -1)).representative == (-1, -1, -1, 1, 1, 1)


def test_classes_are_closed_under_the_symmetry_group():
    for c in spin_classes(6):
        for w in c.members:
            for g in symmetries(6):
                _, w2 = apply(np.zeros(6), w, g)
                assert tuple(int(x) for x in w2) in c.members


@pytest.mark.parametrize("phi,w", random_designs(3, seed=1))
def test_generators_act_on_the_matrix_as_rigid_motions(phi, w):
    a = hexarotor_matrix(phi, w, D, RATIO)
    # Rotation by one position: the vehicle turned by -60 deg about z.
    p2, w2 = apply(phi, w, Symmetry(1, False, False))
    r = rot_z(-math.pi / 3)
    np.testing.assert_allclose(
        hexarotor_matrix(p2, w2, D, RATIO), block(r, r) @ a[:, (np.arange(6) + 1) % 6], atol=1e-13
    )
    # Reversal: turned by pi about x; every thrust axis reversed (column negated).
    p2, w2 = apply(phi, w, Symmetry(0, True, False))
    rx = np.diag([1.0, -1.0, -1.0])
    np.testing.assert_allclose(
        hexarotor_matrix(p2, w2, D, RATIO), -block(rx, rx) @ a[:, (-np.arange(6)) % 6], atol=1e-13
    )
    # Negation: the mirror image in the rotor plane (torque is a pseudovector).
    p2, w2 = apply(phi, w, Symmetry(0, False, True))
    mz = np.diag([1.0, 1.0, -1.0])
    np.testing.assert_allclose(hexarotor_matrix(p2, w2, D, RATIO), -block(mz, -mz) @ a, atol=1e-13)


@pytest.mark.parametrize("phi,w", random_designs(4, seed=2))
def test_every_symmetry_preserves_the_objectives(phi, w):
    p, q = SpinLayout.of(DesignProblem(), w).objectives(phi)
    base = analyse(hexarotor_matrix(phi, w, D, RATIO))
    for g in symmetries(6):
        p2_phi, w2 = apply(phi, w, g)
        p2, q2 = SpinLayout.of(DesignProblem(), w2).objectives(p2_phi)
        np.testing.assert_allclose(np.sort(p2), np.sort(p), rtol=1e-10)
        np.testing.assert_allclose(np.sort(q2), np.sort(q), rtol=1e-10)
        img = analyse(hexarotor_matrix(p2_phi, w2, D, RATIO))
        assert img.F_max == pytest.approx(base.F_max, rel=1e-10)
        assert img.M_max == pytest.approx(base.M_max, rel=1e-10)


def test_flipping_spins_alone_is_not_a_symmetry():
    phi = np.radians([MAGIC_DEG, -MAGIC_DEG] * 3)
    _, q = SpinLayout.of(DesignProblem(), ALT).objectives(phi)
    _, q_flipped = SpinLayout.of(DesignProblem(), tuple(-x for x in ALT)).objectives(phi)
    assert q.max() == pytest.approx(12.7735, abs=1e-4)
    assert q_flipped.max() == pytest.approx(17.1609, abs=1e-4)


def test_canonical_form_is_a_symmetric_image_with_the_class_representative():
    phi = np.array([-54.7, 54.7, -54.7, 54.7, -54.7, 54.7])
    got, w = canonical(phi, (1, -1, 1, -1, 1, -1))
    assert w == ALT
    assert got[0] > 0
    assert design_pq(got, w, DesignProblem()) == pytest.approx(
        design_pq(phi, (1, -1, 1, -1, 1, -1), DesignProblem()), rel=1e-12
    )


# ---------------------------------------------------------------------------
# Objectives and gradients
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("phi,w", random_designs(4, seed=3))
def test_layout_matrix_equals_the_vehicle_model(phi, w):
    layout = SpinLayout.of(DesignProblem(D, RATIO), w)
    np.testing.assert_allclose(layout.matrix(phi), hexarotor_matrix(phi, w, D, RATIO), atol=1e-14)
    inv = np.linalg.inv(hexarotor_matrix(phi, w, D, RATIO))
    p, q = layout.objectives(phi)
    np.testing.assert_allclose(p, np.sum(inv[:, :3] ** 2, axis=1), rtol=1e-12)
    np.testing.assert_allclose(q, np.sum(inv[:, 3:] ** 2, axis=1), rtol=1e-12)
    a = analyse(hexarotor_matrix(phi, w, D, RATIO))
    assert 1 / math.sqrt(p.max()) == pytest.approx(a.F_max, rel=1e-9)
    assert 1 / math.sqrt(q.max()) == pytest.approx(a.M_max, rel=1e-9)


@pytest.mark.parametrize("phi,w", random_designs(5, seed=4))
def test_analytic_jacobians_match_central_differences(phi, w):
    layout = SpinLayout.of(DesignProblem(), w)
    _, _, dp, dq = layout.objectives_and_jacobians(phi)
    h = 1e-6
    fd_p, fd_q = np.zeros((6, 6)), np.zeros((6, 6))
    for j in range(6):
        e = np.zeros(6)
        e[j] = h
        pp, qp = layout.objectives(phi + e)
        pm, qm = layout.objectives(phi - e)
        fd_p[:, j], fd_q[:, j] = (pp - pm) / (2 * h), (qp - qm) / (2 * h)
    # Central differences are exact to O(h^2) ~ 1e-12 relative; rounding ~1e-16/h.
    np.testing.assert_allclose(dp, fd_p, atol=1e-6 * np.abs(fd_p).max())
    np.testing.assert_allclose(dq, fd_q, atol=1e-6 * np.abs(fd_q).max())


def test_batched_objectives_and_singular_layouts():
    layout = SpinLayout.of(DesignProblem(), ALT)
    phis = np.stack([np.zeros(6), np.radians([MAGIC_DEG, -MAGIC_DEG] * 3)])
    p, q, dp, dq = layout.objectives_and_jacobians(phis)
    assert p.shape == (2, 6) and dp.shape == (2, 6, 6)
    assert np.all(p[0] == SINGULAR_VALUE) and np.all(dp[0] == 0)  # all-vertical: rank 4
    np.testing.assert_allclose(p[1], 0.25, rtol=1e-12)
    r = solve_local(layout, Minimax.of_blocks(p_scale=1.0), np.zeros(6))
    assert math.isfinite(r.value)


def test_minimax_spec_rejects_bad_input():
    with pytest.raises(ValueError, match="scale"):
        Minimax.of_blocks()
    with pytest.raises(ValueError, match="12 finite"):
        Minimax(np.ones(11), np.zeros(11))
    with pytest.raises(ValueError, match="d_m"):
        DesignProblem(d_m=-1.0)
    with pytest.raises(ValueError, match="phi_max"):
        DesignProblem(phi_max_deg=120.0)


# ---------------------------------------------------------------------------
# Local solver and screening
# ---------------------------------------------------------------------------


def test_shadow_p_local_minimum_is_the_orthogonal_axes_design():
    layout = SpinLayout.of(DesignProblem(), ALT)
    start = np.radians([50.0, -58.0, 52.0, -50.0, 57.0, -53.0])
    r = solve_local(layout, Minimax.of_blocks(p_scale=1.0), start)
    # Six unit thrusts along three orthogonal pairs: F^max = 2 exactly.
    assert r.value == pytest.approx(0.25, abs=1e-9)
    assert 1 / math.sqrt(r.p.max()) == pytest.approx(2.0, abs=1e-8)
    np.testing.assert_allclose(np.abs(np.degrees(r.phi_rad)), MAGIC_DEG, atol=1e-2)


def test_screening_never_increases_the_objective_and_batches_problems():
    layout = SpinLayout.of(DesignProblem(), ALT)
    lim = DesignProblem().phi_max_rad
    starts = np.random.default_rng(5).uniform(-lim, lim, (2, 16, 6))
    lines = [NBILine.of(PAPER_SHADOW, lam) for lam in (0.25, 0.75)]
    specs = [line.spec() for line in lines]
    phi, value = screen(layout, specs, starts)
    assert phi.shape == (2, 16, 6) and value.shape == (2, 16)
    assert np.all(np.abs(phi) <= lim + 1e-15)
    for k, spec in enumerate(specs):
        p, q = layout.objectives(starts[k])
        before = spec.value(np.concatenate([p, q], axis=-1))
        assert np.all(value[k] <= before + 1e-12)
        p, q = layout.objectives(phi[k])
        np.testing.assert_allclose(spec.value(np.concatenate([p, q], axis=-1)), value[k])


def test_shadow_minimisers_are_isolated_points():
    """Every run reaching p* (q*) in the alternating class ends at one of few points."""
    layout = SpinLayout.of(DesignProblem(), ALT)
    lim = DesignProblem().phi_max_rad
    starts = np.random.default_rng(6).uniform(-lim, lim, (2, 48, 6))
    for which, x, best in (("p", starts[0], 0.25), ("q", starts[1], 9.7276264)):
        spec = Minimax.of_blocks(p_scale=1.0) if which == "p" else Minimax.of_blocks(q_scale=1.0)
        ends = set()
        for x0 in x:
            r = solve_local(layout, spec, x0)
            if r.value <= best * (1 + 1e-7):
                phi, _ = canonical(np.degrees(r.phi_rad), ALT)
                ends.add(tuple(np.round(phi, 1)))
        assert 1 <= len(ends) <= 2, ends
    # The two q-minimisers of this class differ in p: the tie rule has work to do.
    p_a, q_a = design_pq([38.8407, -38.8407] * 3, ALT, DesignProblem())
    p_b, q_b = design_pq([-31.688, 31.688] * 3, ALT, DesignProblem())
    assert q_a == pytest.approx(q_b, rel=1e-7)
    assert p_a == pytest.approx(0.32828, abs=1e-5) and p_b == pytest.approx(0.44104, abs=1e-5)


def test_two_sign_orbits_reach_p_star_with_different_q():
    phi = [MAGIC_DEG, -MAGIC_DEG] * 3
    p_alt, q_alt = design_pq(phi, ALT, DesignProblem())
    p_half, q_half = design_pq(phi, (-1, -1, -1, 1, 1, 1), DesignProblem())
    assert p_alt == pytest.approx(0.25, abs=1e-12) and p_half == pytest.approx(0.25, abs=1e-12)
    assert round(q_half, 2) == 15.01  # the paper's q0
    assert q_alt == pytest.approx(12.7735, abs=1e-4)  # the better end


# ---------------------------------------------------------------------------
# The front
# ---------------------------------------------------------------------------

SMALL = {"starts": 8, "shadow_starts": 64, "workers": 1}


@pytest.fixture(scope="module")
def paper_front():
    return pareto_front(FrontSettings(n_lambdas=5, shadow="paper", **SMALL))


@pytest.fixture(scope="module")
def best_front():
    return pareto_front(FrontSettings(n_lambdas=11, **SMALL))


def test_lexicographic_shadow_minima(best_front):
    sh = best_front.shadow
    assert sh.mode == "best"
    assert sh.p_star == pytest.approx(0.25, abs=1e-9)
    assert 1 / math.sqrt(sh.p_star) == pytest.approx(2.0, abs=1e-8)
    assert sh.q0 < PAPER_SHADOW.q0
    assert sh.q0 == pytest.approx(12.77345, abs=1e-4)
    assert sh.q_star == pytest.approx(9.7276, abs=1e-4)  # the paper: 9.728
    assert sh.p0 == pytest.approx(0.32828, abs=1e-5) and sh.p0 < PAPER_SHADOW.p0
    assert sh.p_design.w == ALT and sh.q_design.w == ALT
    np.testing.assert_allclose(np.abs(sh.p_design.phi_deg), MAGIC_DEG, atol=1e-2)
    np.testing.assert_allclose(np.abs(sh.q_design.phi_deg), 38.84, atol=1e-2)
    # The front's ends are the shadow points (q0 is known to ~1e-6: p is flat there).
    assert best_front.points[0].design.q == pytest.approx(sh.q0, rel=1e-5)
    assert best_front.points[-1].design.p == pytest.approx(sh.p0, rel=1e-5)


@pytest.mark.parametrize("row", PAPER_TABLE, ids=[f"lambda={r[0]}" for r in PAPER_TABLE])
def test_paper_shadow_reproduces_the_table(paper_front, row):
    lam, phi, w, f_max, m_max = row
    pt = next(p for p in paper_front.points if abs(p.lam - lam) < 1e-12)
    d = pt.design
    assert d.w == w
    # The paper's rows scatter by one unit of their last digit about the exact
    # angle (54.73/54.74 for 54.7356), so phi is compared to 0.01 deg.
    np.testing.assert_allclose(d.phi_deg, phi, atol=0.0101)
    assert round(d.F_max, 3) == f_max
    assert round(d.M_max, 4) == m_max


def test_tie_rule_does_not_slide_along_the_flat_valley(paper_front):
    # For lambda < 0.4 (paper shadow) p binds at p*; the point must be the exact
    # minimiser (+-54.7356 deg), not a nearby point that trades p ~ 1e-8 for q.
    for pt in paper_front.points[:2]:
        np.testing.assert_allclose(np.abs(pt.design.phi_deg), MAGIC_DEG, atol=2e-3)
        assert pt.design.q == pytest.approx(12.7734525, abs=2e-4)


def test_selected_design_of_the_paper():
    r = evaluate_layout([55, -55, 55, -55, 55, -55], ALT, D, RATIO)
    assert round(r.attainability.F_max, 3) == 2.000
    assert round(r.attainability.M_max, 4) == 0.2786
    assert r.attainability.rank == 6


def test_default_front_dominates_or_equals_the_paper(best_front):
    f = np.array([p.design.F_max for p in best_front.points])
    m = np.array([p.design.M_max for p in best_front.points])
    assert np.all(np.diff(m) > 0) and np.all(np.diff(f) < 0)  # lambda runs along the front
    for _, _, _, f_row, m_row in PAPER_TABLE:
        # Our front at the paper row's M^max, between neighbouring points (a chord
        # lies inside this concave front, so this is conservative).
        f_here = np.interp(m_row, m, f)
        assert f_here >= f_row - 5e-4, (f_row, m_row, f_here)  # half a printed digit
    assert hypervolume(f, m) > hypervolume([r[3] for r in PAPER_TABLE], [r[4] for r in PAPER_TABLE])


def test_every_point_reports_a_design_that_attains_it(best_front):
    for pt in best_front.points:
        d = pt.design
        a = analyse(hexarotor_matrix(np.radians(d.phi_deg), d.w, D, RATIO))
        assert a.F_max == pytest.approx(d.F_max, rel=1e-9)
        assert a.M_max == pytest.approx(d.M_max, rel=1e-9)
        assert np.all(np.abs(d.phi_deg) <= 60.0 + 1e-9)
        line = NBILine.of(best_front.shadow, pt.lam)
        assert max(line.slacks(d.p, d.q)) == pytest.approx(pt.t, abs=1e-12)


def test_front_is_deterministic_for_a_seed_whatever_the_workers(best_front):
    again = pareto_front(FrontSettings(n_lambdas=11, **{**SMALL, "workers": 2}))
    assert [p.design for p in again.points] == [p.design for p in best_front.points]
    assert again.shadow == best_front.shadow


def test_fourteen_orbit_search_finds_the_same_ends():
    fr = pareto_front(
        FrontSettings(n_lambdas=2, starts=2, shadow_starts=32, symmetry="rotation", workers=1)
    )
    assert len(fr.spin_patterns) == 14 == len(spin_patterns("rotation"))
    assert fr.shadow.p_star == pytest.approx(0.25, abs=1e-9)
    assert fr.shadow.q_star == pytest.approx(9.7276, abs=1e-4)


def test_small_tilt_box_has_a_one_point_front():
    # With |phi| <= 20 deg one design minimises both p and q: no NBI line, one point.
    fr = pareto_front(
        FrontSettings(
            problem=DesignProblem(phi_max_deg=20.0),
            n_lambdas=3,
            starts=2,
            shadow_starts=32,
            workers=1,
        )
    )
    assert fr.shadow.degenerate
    assert len({pt.design for pt in fr.points}) == 1
    np.testing.assert_allclose(np.abs(fr.points[0].design.phi_deg), 20.0, atol=1e-6)


def test_hypervolume_is_the_area_of_the_staircase():
    assert hypervolume([2.0], [0.3]) == pytest.approx(0.6)
    # (2, 0.28) and (1.75, 0.32): 2 * 0.28 + 1.75 * 0.04
    assert hypervolume([2.0, 1.75], [0.28, 0.32]) == pytest.approx(0.63)
    assert hypervolume([2.0, 1.9], [0.3, 0.29]) == pytest.approx(0.6)  # dominated point adds 0


def test_settings_reject_bad_values():
    with pytest.raises(ValueError, match="n_lambdas"):
        FrontSettings(n_lambdas=1)
    with pytest.raises(ValueError, match="shadow"):
        FrontSettings(shadow="worst")


# ---------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------


def test_cli_evaluate_json(capsys):
    rc = main(["design", "evaluate", "--phi=55,-55,55,-55,55,-55", "--w=-1,1,-1,1,-1,1", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert {"F_max", "M_max", "rank", "condition_number", "worst_force_direction"} <= set(out)
    assert out["rank"] == 6
    assert round(out["F_max"], 3) == 2.000 and round(out["M_max"], 4) == 0.2786
    assert out["p"] == pytest.approx(1 / out["F_max"] ** 2)


def test_cli_evaluate_text_and_other_rotor_counts(capsys):
    assert main(["design", "evaluate"]) == 0
    text = capsys.readouterr().out
    assert "F^max = 1.9999" in text and "M^max = 0.2786" in text and "worst force" in text
    assert main(["design", "evaluate", "--phi=40,-40,40,-40,40,-40,40,-40", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["rank"] == 6 and out["F_max"] > 0 and len(out["w"]) == 8


@pytest.mark.parametrize(
    "phi,rank",
    [("0,0,0,0,0,0", 4), ("30,-30,30,-30", 4)],
    ids=["vertical", "four rotors"],
)
def test_cli_evaluate_rank_deficient_layout_is_reported_not_an_error(capsys, phi, rank):
    assert main(["design", "evaluate", f"--phi={phi}"]) == 0
    assert f"rank {rank} < 6: not holonomic" in capsys.readouterr().out
    assert main(["design", "evaluate", f"--phi={phi}", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["rank"] == rank and out["F_max"] == 0.0 and out["holonomic"] is False


def test_cli_pareto_writes_json_and_plot(tmp_path, capsys):
    js, png = tmp_path / "out" / "front.json", tmp_path / "front.png"
    argv = ["design", "pareto", "--lambdas", "3", "--starts", "4", "--shadow-starts", "32"]
    argv += ["--workers", "1", "--json", str(js), "--plot", str(png)]
    assert main(argv) == 0
    captured = capsys.readouterr()
    assert "shadow minima" in captured.out and "8 classes" in captured.out
    assert "100%" in captured.err  # the progress bar
    data = json.loads(js.read_text())
    assert set(data["shadow"]) >= {"p_star", "q0", "p0", "q_star"}
    assert len(data["front"]) == 3
    for pt in data["front"]:
        assert {"lambda", "phi", "w", "F_max", "M_max", "p", "q"} <= set(pt)
        assert len(pt["phi"]) == 6 and set(pt["w"]) <= {-1, 1}
        assert pt["F_max"] == pytest.approx(1 / math.sqrt(pt["p"]))
    assert data["front"][0]["F_max"] == pytest.approx(2.0, abs=1e-8)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


BAD = [
    (["evaluate", "--phi=55,-55,55,-55,55", "--w=-1,1,-1,1,-1,1"], "--phi: expected 6 angles"),
    (["evaluate", "--w=-1,1,-1,2,-1,1"], "--w: every sign must be -1 or 1, got 2"),
    (["evaluate", "--phi=70,-55,55,-55,55,-55"], "--phi: 70 exceeds --phi-max 60"),
    (["evaluate", "--phi=55,x,55,-55,55,-55"], "--phi: expected comma-separated numbers"),
    (["evaluate", "--d", "-0.1"], "--d: must be > 0"),
    (["evaluate", "--ratio", "-1"], "--ratio: must be >= 0"),
    (["evaluate", "--phi-max", "120"], "--phi-max: must be in (0, 90]"),
    (["pareto", "--d", "0"], "--d: must be > 0"),
    (["pareto", "--d", "nan"], "--d: must be > 0"),
    (["pareto", "--lambdas", "1"], "--lambdas: must be >= 2"),
    (["pareto", "--starts", "0"], "--starts: must be >= 1"),
    (["pareto", "--seed", "-3"], "--seed: must be >= 0"),
    (["pareto", "--phi-max", "0"], "--phi-max: must be in (0, 90]"),
]


@pytest.mark.parametrize("argv,message", BAD, ids=[m.split(":")[0] + " " + a[0] for a, m in BAD])
def test_cli_bad_arguments_exit_2_with_one_line_naming_the_argument(capsys, argv, message):
    assert main(["design", *argv]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], captured.err
    assert "Traceback" not in captured.err and captured.out == ""


def test_cli_argparse_errors_exit_2(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["design", "pareto", "--shadow", "worst"])
    assert exc.value.code == 2
    assert "--shadow" in capsys.readouterr().err


COBOT = Path(sys.executable).parent / "cobot"


@pytest.mark.skipif(not COBOT.exists(), reason="console script not installed")
def test_console_script_evaluate_and_bad_argument():
    ok = subprocess.run(
        [str(COBOT), "design", "evaluate", "--phi=55,-55,55,-55,55,-55", "--json"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert ok.returncode == 0, ok.stderr
    assert {"F_max", "M_max", "rank"} <= set(json.loads(ok.stdout))
    bad = subprocess.run(
        [str(COBOT), "design", "evaluate", "--phi=55,-55,55", "--w=-1,1,-1,1,-1,1"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2
    assert bad.stderr.count("\n") == 1 and "--phi: expected 6 angles for 6 rotors" in bad.stderr


def test_progress_bar_plain_stream_prints_deciles(tmp_path):
    path = tmp_path / "err.txt"
    with path.open("w") as stream:
        bar = _Progress(stream, "x")
        for k in range(0, 101):
            bar(k, 100)
    lines = path.read_text().splitlines()
    assert lines[0].startswith("x:   0%") and lines[-1].startswith("x: 100%")
    assert len(lines) == 11
