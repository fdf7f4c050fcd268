"""``cobot design``: evaluate a rotor layout, or compute the paper's Pareto front.

``cobot design evaluate --phi=55,-55,55,-55,55,-55 --w=-1,1,-1,1,-1,1 [--json]``
``cobot design pareto [--lambdas 101] [--shadow best|paper] [--json F] [--plot F]``

Forces are in units of ``K1`` (one rotor's full thrust) and torques in
``K1`` metres, as in the paper (its actuation matrix is divided by ``K1``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import TextIO

from cobot.design.nbi import (
    PAPER_TABLE,
    Front,
    FrontSettings,
    hypervolume,
    pareto_front,
    spin_patterns,
)
from cobot.design.orbits import rotation_orbits, spin_classes
from cobot.design.problem import DesignProblem, evaluate_layout
from cobot.errors import UsageError

HELP = "rotor-layout design (paper Sec. IV): evaluate a layout or compute the Pareto front"

MAX_ROTORS = 24  # evaluate: C(N, 5) facet candidates grow fast beyond this


def add_arguments(parser: argparse.ArgumentParser) -> None:
    # Sub-parsers are of the caller's class, so they keep its one-line errors.
    sub = parser.add_subparsers(dest="design_command", metavar="{evaluate,pareto}")
    sub.required = True
    ev = sub.add_parser(
        "evaluate",
        help="F^max, M^max, rank, condition number and worst directions of a layout",
        description="Evaluate a radial layout (rotor i at azimuth 360 (i-1)/N deg).",
    )
    ev.add_argument(
        "--phi",
        default="55,-55,55,-55,55,-55",
        help="tilt angles in degrees, comma-separated (default: the paper's selected design)",
    )
    ev.add_argument(
        "--w",
        default=None,
        help="spin signs, comma-separated -1/1 (default: -1,1,-1,1,... for the given angles)",
    )
    _common(ev)
    ev.add_argument("--json", action="store_true", help="print one JSON object")
    ev.set_defaults(_design_run=_run_evaluate)

    pa = sub.add_parser(
        "pareto",
        help="shadow minima and the NBI Pareto front over tilt angles and spin signs",
        description=(
            "The paper's NBI scan: for each lambda, the best layout over the 8 spin "
            "classes (the 14 rotation orbits merged by symmetry) and the tilt box."
        ),
    )
    _common(pa)
    pa.add_argument("--lambdas", type=int, default=101, help="number of lambdas in [0, 1]")
    pa.add_argument(
        "--starts",
        type=int,
        default=FrontSettings.starts,
        help="random starts per spin class and lambda, screened in one batch (plus warm starts)",
    )
    pa.add_argument(
        "--shadow-starts",
        type=int,
        default=FrontSettings.shadow_starts,
        help="random starts per spin class for each shadow minimum",
    )
    pa.add_argument("--seed", type=int, default=0, help="random seed (results are deterministic)")
    pa.add_argument(
        "--shadow",
        choices=("best", "paper"),
        default="best",
        help="best: lexicographic shadow extremes (the true ends of the front); "
        "paper: the paper's (0.250, 15.01) and (0.4167, 9.728)",
    )
    pa.add_argument(
        "--symmetry",
        choices=("full", "rotation"),
        default="full",
        help="full: 8 spin classes (rotation, reversal, mirror); rotation: the paper's 14 orbits",
    )
    pa.add_argument("--workers", type=int, default=0, help="processes (0: one per core)")
    pa.add_argument("--json", metavar="FILE", default=None, help="write the front as JSON")
    pa.add_argument("--plot", metavar="FILE", default=None, help="write the paper's figure (PNG)")
    pa.add_argument("--quiet", action="store_true", help="no progress bar")
    pa.set_defaults(_design_run=_run_pareto)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--d", type=float, default=0.16, help="arm length d in metres")
    p.add_argument("--ratio", type=float, default=0.01, help="K2/K1 of the propeller, metres")
    p.add_argument("--phi-max", type=float, default=60.0, help="largest |phi_i| in degrees")


def run(args: argparse.Namespace) -> int:
    return int(args._design_run(args))


# ---------------------------------------------------------------------------
# Argument checks: one line naming the argument
# ---------------------------------------------------------------------------


def _check_geometry(args: argparse.Namespace) -> None:
    if not (math.isfinite(args.d) and args.d > 0):
        raise UsageError(f"--d: must be > 0, got {args.d:g}")
    if not (math.isfinite(args.ratio) and args.ratio >= 0):
        raise UsageError(f"--ratio: must be >= 0, got {args.ratio:g}")
    if not (math.isfinite(args.phi_max) and 0 < args.phi_max <= 90):
        raise UsageError(f"--phi-max: must be in (0, 90] degrees, got {args.phi_max:g}")


def _parse_floats(text: str, name: str) -> list[float]:
    parts = [s.strip() for s in text.split(",")]
    try:
        values = [float(s) for s in parts]
    except ValueError:
        raise UsageError(
            f"{name}: expected comma-separated numbers, got {text!r}"
            " (write --phi=-55,... when the first value is negative)"
        ) from None
    for v in values:
        if not math.isfinite(v):
            raise UsageError(f"{name}: every value must be finite, got {v}")
    return values


def _parse_signs(text: str) -> list[int]:
    out = []
    for v in _parse_floats(text, "--w"):
        if v not in (-1.0, 1.0):
            raise UsageError(f"--w: every sign must be -1 or 1, got {v:g}")
        out.append(int(v))
    return out


def _layout_args(args: argparse.Namespace) -> tuple[list[float], list[int]]:
    phi = _parse_floats(args.phi, "--phi")
    if args.w is None:
        w = [-1 if i % 2 == 0 else 1 for i in range(len(phi))]
    else:
        w = _parse_signs(args.w)
        if len(phi) != len(w):
            raise UsageError(
                f"--phi: expected {len(w)} angles for {len(w)} rotors (from --w), got {len(phi)}"
            )
    if not 1 <= len(w) <= MAX_ROTORS:
        raise UsageError(f"--phi: between 1 and {MAX_ROTORS} rotors supported, got {len(w)}")
    for v in phi:
        if abs(v) > args.phi_max:
            raise UsageError(f"--phi: {v:g} exceeds --phi-max {args.phi_max:g}")
    return phi, w


# ---------------------------------------------------------------------------
# evaluate
# ---------------------------------------------------------------------------


def _fmt_vec(v: tuple[float, ...] | None) -> str:
    return "-" if v is None else "(" + ", ".join(f"{x:+.4f}" for x in v) + ")"


def _run_evaluate(args: argparse.Namespace, out: TextIO | None = None) -> int:
    out = out or sys.stdout
    _check_geometry(args)
    phi, w = _layout_args(args)
    report = evaluate_layout(phi, w, args.d, args.ratio)
    a = report.attainability
    if args.json:
        out.write(json.dumps(report.as_dict()) + "\n")
        return 0
    n = len(w)
    out.write(
        f"layout: {n} rotors at azimuths 360 (i-1)/{n} deg, d = {args.d:g} m, "
        f"K2/K1 = {args.ratio:g} m\n"
        f"  phi (deg): {' '.join(f'{x:g}' for x in phi)}\n"
        f"  w:         {' '.join(str(x) for x in w)}\n"
    )
    if not a.holonomic:
        out.write(f"{a.message}\n")
        out.write(f"rank {a.rank}: F^max = 0, M^max = 0\n")
        return 0
    fdir, mdir = _fmt_vec(a.worst_force_direction), _fmt_vec(a.worst_torque_direction)
    out.write(
        f"rank {a.rank} (holonomic), condition number {a.condition_number:.4g}\n"
        f"F^max = {a.F_max:.4f} K1      worst force direction  {fdir}\n"
        f"M^max = {a.M_max:.4f} K1 m    worst torque direction {mdir}\n"
        f"p = 1/F^max^2 = {report.p:.6g}, q = 1/M^max^2 = {report.q:.6g}\n"
    )
    return 0


# ---------------------------------------------------------------------------
# pareto
# ---------------------------------------------------------------------------


class _Progress:
    """A progress bar on stderr: redrawn in place on a terminal, a line per 10% otherwise."""

    def __init__(self, stream: TextIO, label: str) -> None:
        self.stream = stream
        self.label = label
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self.last_decile = -1
        self.last_draw = 0.0

    def __call__(self, done: int, total: int) -> None:
        frac = done / max(total, 1)
        elapsed = time.perf_counter() - self.t0
        if self.tty:
            now = time.perf_counter()
            if done < total and now - self.last_draw < 0.1:
                return
            self.last_draw = now
            bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
            self.stream.write(f"\r{self.label} [{bar}] {100 * frac:5.1f}% {elapsed:6.1f} s")
            if done >= total:
                self.stream.write("\n")
        else:
            decile = int(10 * frac)
            if decile > self.last_decile:
                self.last_decile = decile
                self.stream.write(f"{self.label}: {100 * frac:3.0f}% ({elapsed:.1f} s)\n")
        self.stream.flush()


def _pareto_settings(args: argparse.Namespace) -> FrontSettings:
    _check_geometry(args)
    if args.lambdas < 2:
        raise UsageError(f"--lambdas: must be >= 2, got {args.lambdas}")
    if args.starts < 1:
        raise UsageError(f"--starts: must be >= 1, got {args.starts}")
    if args.shadow_starts < 1:
        raise UsageError(f"--shadow-starts: must be >= 1, got {args.shadow_starts}")
    if args.seed < 0:
        raise UsageError(f"--seed: must be >= 0, got {args.seed}")
    if args.workers < 0:
        raise UsageError(f"--workers: must be >= 0, got {args.workers}")
    for name in ("json", "plot"):
        path = getattr(args, name)
        if path is not None and Path(path).is_dir():
            raise UsageError(f"--{name}: {path} is a directory, expected a file name")
    return FrontSettings(
        problem=DesignProblem(args.d, args.ratio, args.phi_max),
        n_lambdas=args.lambdas,
        starts=args.starts,
        shadow_starts=args.shadow_starts,
        seed=args.seed,
        shadow=args.shadow,
        symmetry=args.symmetry,
        workers=args.workers,
    )


def _run_pareto(
    args: argparse.Namespace, out: TextIO | None = None, err: TextIO | None = None
) -> int:
    out, err = out or sys.stdout, err or sys.stderr
    settings = _pareto_settings(args)
    progress = None if args.quiet else _Progress(err, "cobot design pareto")
    front = pareto_front(settings, progress)
    out.write(format_front(front))
    if args.json is not None:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(front.as_dict(), indent=1) + "\n")
        out.write(f"wrote {path}\n")
    if args.plot is not None:
        from cobot.design.plot import plot_front

        out.write(f"wrote {plot_front(front, args.plot)}\n")
    return 0


def _row(lam: str, phi: tuple[float, ...], w: tuple[int, ...], f: float, m: float) -> str:
    return (
        f"{lam:>6} "
        + " ".join(f"{x:7.2f}" for x in phi)
        + "  "
        + " ".join(f"{x:2d}" for x in w)
        + f"  {f:6.3f} {m:7.4f}\n"
    )


def format_front(front: Front) -> str:
    """The text report of ``cobot design pareto``."""
    s = front.settings
    pr = s.problem
    lines = [
        f"layout optimisation (paper Sec. IV): d = {pr.d_m:g} m, K2/K1 = {pr.ratio_m:g} m, "
        f"|phi_i| <= {pr.phi_max_deg:g} deg\n"
    ]
    n_orbits, n_classes = len(rotation_orbits(6)), len(spin_classes(6))
    if s.symmetry == "full":
        lines.append(
            f"spin signs: {n_classes} classes searched; the paper's {n_orbits} rotation orbits "
            "merge under reversal (turn by pi about an arm) and mirror ((phi, w) -> (-phi, -w)); "
            "flipping w alone is not a symmetry\n"
        )
    else:
        lines.append(f"spin signs: the paper's {len(spin_patterns('rotation'))} rotation orbits\n")
    sh, cs = front.shadow, front.computed_shadow
    label = "lexicographic extremes" if sh.mode == "best" else "the paper's values"
    lines.append(f"shadow minima ({sh.mode}: {label}):\n")
    lines.append(
        f"  (p*, q0) = ({sh.p_star:.4f}, {sh.q0:.4f})   F^max {1 / math.sqrt(sh.p_star):.3f}  "
        f"M^max {1 / math.sqrt(sh.q0):.4f}\n"
        f"  (p0, q*) = ({sh.p0:.4f}, {sh.q_star:.4f})   F^max {1 / math.sqrt(sh.p0):.3f}  "
        f"M^max {1 / math.sqrt(sh.q_star):.4f}\n"
    )
    if sh.degenerate:
        lines.append(
            "  the shadow minima coincide: one design minimises both p and q (one point)\n"
        )
    if sh.mode == "paper":
        lines.append(
            f"  (computed lexicographic extremes: ({cs.p_star:.4f}, {cs.q0:.4f}) and "
            f"({cs.p0:.4f}, {cs.q_star:.4f}))\n"
        )
    for tag, d in (("p*", cs.p_design), ("q*", cs.q_design)):
        if d is not None:
            lines.append(
                f"  design at {tag}: phi {' '.join(f'{x:.2f}' for x in d.phi_deg)}  "
                f"w {' '.join(str(x) for x in d.w)}\n"
            )
    header = (
        f"{'lambda':>6} "
        + " ".join(f"{'phi_' + str(i + 1):>7}" for i in range(6))
        + "  "
        + " ".join(f"w{i + 1}" for i in range(6))
        + f"  {'F^max':>6} {'M^max':>7}\n"
    )
    lines.append(header)
    for pt in front.points:
        d = pt.design
        lines.append(_row(f"{pt.lam:.2f}", d.phi_deg, d.w, d.F_max, d.M_max))
    hv = hypervolume([p.design.F_max for p in front.points], [p.design.M_max for p in front.points])
    hv_paper = hypervolume([r[3] for r in PAPER_TABLE], [r[4] for r in PAPER_TABLE])
    workers = s.workers or "all"
    lines.append(
        f"front: {len(front.points)} points; hypervolume in (F^max, M^max) from (0, 0): "
        f"{hv:.5f} (paper's table rows: {hv_paper:.5f})\n"
        f"{front.local_runs} local SLSQP runs in {front.elapsed_s:.1f} s (workers: {workers})\n"
    )
    return "".join(lines)
