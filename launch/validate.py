"""``cobot validate``: the paper's Sec. VI simulations, reproduced and extended, in-process.

Each case flies one Space CoBot in the MuJoCo world (:mod:`sim.world`) with
the same :class:`robot_agent.autopilot.Autopilot` the agent process runs:

* ``position``: hold at (0, 0, 1), reference set to (1, 2, 4) (a step, as in
  the paper);
* ``attitude``: from XYZ Euler (0, 0, 0) to (70, -50, 30) degrees (a step);
* ``waypoints``: six waypoints varying position and attitude, with the
  paper's sensor noise (2 cm, 2 cm/s, 5 deg, 1 deg/s), tracked by feasible
  trajectories;
* ``payload``: a 6 kg sphere rigidly attached below the robot, off its centre
  of mass and unknown to the controller, on the paper's 3-waypoint path (1 m up
  along Z, then 1 m along Y), with noise;
* ``saturation``: a step far beyond the attainable force, flown once with
  direction-preserving allocation and once with naive clipping; the metric is
  the largest distance from the straight line between start and goal;
* ``heavy``: a 12 kg payload (declared: its mass is known) on the payload
  case's path, carried once by one robot and once by a stack of two (the second
  robot coupled on the first one's top port, the payload on its bottom port),
  each flown as one body: combined mass, centre of mass and inertia, allocation
  over all rotors (6 or 12). The figure is the time to reach the last waypoint.

Every case reports settling time (2 %), overshoot, final and RMS position and
attitude errors, per-axis normalised convergence, peak ``|u|``, waypoints
reached and a boolean ``converged``. ``--controller`` chooses the paper's
controller, the robust one, or ``both`` side by side.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from cobot import so3
from cobot.attainable import analyse
from cobot.errors import UsageError
from cobot.metrics import axis_convergence, overshoot, rms, settling_time
from cobot.scenario import ModuleBox
from cobot.vehicle import Assembly, MassProperties, Vehicle, combine, space_cobot
from robot_agent.autopilot import (
    Autopilot,
    AutopilotParams,
    Goal,
    envelope_radius_m,
    goal_from_euler,
)
from robot_agent.control import angular_velocity_error, attitude_error
from robot_agent.estimator import EstimatorParams
from sim.config import WorldConfig
from sim.world import World

HELP = "run the paper's validation cases in-process and report their metrics"
CASES = ("position", "attitude", "waypoints", "payload", "saturation", "heavy")
Array = NDArray[np.float64]


# ---------------------------------------------------------------------------
# cases
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Case:
    """One validation run: where it starts, the goals, the conditions."""

    name: str
    start_m: tuple[float, float, float]
    start_attitude_deg: tuple[float, float, float]
    goals: tuple[Goal, ...]
    duration_s: float
    noise: str = "none"
    reference: str = "step"  # "step" (the paper's tests) or "trajectory"
    allocation: str = "preserve_direction"
    payload_mass_kg: float = 0.0
    payload_offset_m: tuple[float, float, float] = (0.0, 0.0, -0.30)
    payload_radius_m: float = 0.15
    safety: bool = False  # the fleet's safety filter; the paper's runs have none
    payload_declared: bool = False  # the controller knows the payload (flies the assembly)
    stack_size: int = 1  # robots coupled top-to-bottom, flown as one body by the first
    settle_tolerance_m: float = 0.02  # "converged" thresholds on the truth at the end
    settle_tolerance_deg: float = 1.0


def build_cases(
    target_m: Sequence[float] = (1.0, 2.0, 4.0),
    attitude_deg: Sequence[float] = (70.0, -50.0, 30.0),
    payload_mass_kg: float = 6.0,
    heavy_mass_kg: float = 12.0,
) -> dict[str, Case]:
    """The cases, with the user's target, attitude and payload masses."""
    start = (0.0, 0.0, 1.0)
    zero = (0.0, 0.0, 0.0)
    tgt = tuple(float(x) for x in target_m)
    att = tuple(float(x) for x in attitude_deg)
    # Under noise the agent judges "reached" on its estimate; the tolerances
    # cover the estimate's error (see docs).
    noisy = {"tolerance_m": 0.05, "tolerance_rad": math.radians(5.0), "hold_s": 0.5}
    waypoints = (
        ((0.0, 0.0, 2.0), (0.0, 0.0, 0.0)),
        ((1.0, 0.0, 2.0), (0.0, 0.0, 90.0)),
        ((1.0, 1.5, 2.0), (0.0, 30.0, 90.0)),
        ((-1.0, 1.5, 3.0), (20.0, 0.0, 180.0)),
        ((-1.0, -1.0, 3.0), (0.0, 0.0, -90.0)),
        ((0.0, 0.0, 1.0), (0.0, 0.0, 0.0)),
    )
    return {
        "position": Case("position", start, zero, (goal_from_euler(tgt, zero),), 40.0),
        "attitude": Case(
            "attitude", start, zero, (goal_from_euler(start, att),), 15.0, settle_tolerance_deg=0.5
        ),
        "waypoints": Case(
            "waypoints",
            start,
            zero,
            tuple(goal_from_euler(p, a, **noisy) for p, a in waypoints),
            120.0,
            noise="paper",
            reference="trajectory",
            settle_tolerance_m=0.05,
            settle_tolerance_deg=5.0,
        ),
        "payload": Case(
            "payload",
            start,
            zero,
            (
                goal_from_euler(start, zero, **noisy),
                goal_from_euler((0.0, 0.0, 2.0), zero, **noisy),
                goal_from_euler((0.0, 1.0, 2.0), zero, **noisy),
            ),
            60.0,
            noise="paper",
            reference="trajectory",
            payload_mass_kg=float(payload_mass_kg),
            settle_tolerance_m=0.05,
            settle_tolerance_deg=5.0,
        ),
        "saturation": Case(
            "saturation", (-3.0, -2.0, 0.0), zero, (goal_from_euler((3.0, 2.0, 4.0), zero),), 40.0
        ),
        "heavy": Case(
            "heavy",
            start,
            zero,
            (
                goal_from_euler(start, zero, **noisy),
                goal_from_euler((0.0, 0.0, 2.0), zero, **noisy),
                goal_from_euler((0.0, 1.0, 2.0), zero, **noisy),
            ),
            80.0,
            noise="paper",
            reference="trajectory",
            payload_mass_kg=float(heavy_mass_kg),
            payload_declared=True,
            settle_tolerance_m=0.05,
            settle_tolerance_deg=5.0,
        ),
    }


#: Where the n-th robot of a stack sits in the first one's body frame (top port
#: of robot k on the bottom port of robot k + 1: one envelope height apart).
def _stack_offset_m(vehicle: Vehicle, k: int) -> tuple[float, float, float]:
    return (0.0, 0.0, k * vehicle.height_m)


def carried_body(case: Case, rid: str) -> tuple[Vehicle | Assembly, float | None]:
    """What the controller flies in ``case``: the robot alone, or the assembly of its
    stack and declared payload (in the first robot's body frame), with the radius
    of the sphere around that frame's origin holding every member."""
    vehicle = space_cobot(rid)
    if case.stack_size == 1 and not (case.payload_declared and case.payload_mass_kg > 0):
        return vehicle, None
    ident = (1.0, 0.0, 0.0, 0.0)
    members: list[tuple[Vehicle, object, object]] = [
        (space_cobot(f"{rid}-{k}" if k else rid), _stack_offset_m(vehicle, k), ident)
        for k in range(case.stack_size)
    ]
    if case.payload_declared and case.payload_mass_kg > 0:
        sphere = MassProperties.solid_sphere(case.payload_mass_kg, case.payload_radius_m)
        members.append((Vehicle("payload", sphere), case.payload_offset_m, ident))
    asm = combine(members)  # type: ignore[arg-type]
    reach = [
        float(np.linalg.norm(_stack_offset_m(vehicle, k))) + envelope_radius_m(vehicle)
        for k in range(case.stack_size)
    ]
    if case.payload_mass_kg > 0:
        reach.append(float(np.linalg.norm(case.payload_offset_m)) + case.payload_radius_m)
    return asm, max(reach)


# ---------------------------------------------------------------------------
# running one case
# ---------------------------------------------------------------------------


@dataclass
class Trace:
    """Per-tick samples of one run (ground truth unless said otherwise)."""

    t: list[float] = field(default_factory=list)
    position: list[Array] = field(default_factory=list)
    quat: list[Array] = field(default_factory=list)
    velocity: list[Array] = field(default_factory=list)
    e_x: list[Array] = field(default_factory=list)  # truth - current goal
    e_v: list[Array] = field(default_factory=list)
    e_R: list[Array] = field(default_factory=list)  # Lee's error vs the current goal
    e_omega: list[Array] = field(default_factory=list)
    u: list[Array] = field(default_factory=list)
    goal_seq: list[int] = field(default_factory=list)
    goal_state: list[str] = field(default_factory=list)

    def arrays(self) -> dict[str, Array]:
        return {k: np.asarray(v) for k, v in self.__dict__.items()}


def simulate(
    case: Case,
    controller: str = "paper",
    seed: int = 0,
    allocation: str | None = None,
    recorder: object | None = None,
    rid: str = "cobot",
) -> Trace:
    """Fly ``case`` and return its trace (and log to ``recorder`` if given)."""
    vehicle = space_cobot(rid)
    module = ModuleBox()
    world = World(WorldConfig(module=module, noise=case.noise, seed=seed))
    q0 = so3.rot_to_quat(so3.euler_xyz_to_rot(case.start_attitude_deg))
    world.add_robot(rid, vehicle, case.start_m, q0)
    r0 = so3.quat_to_rot(q0)
    helpers = [f"{rid}-{k}" for k in range(1, case.stack_size)]
    for k, hid in enumerate(helpers, start=1):
        p = np.asarray(case.start_m) + r0 @ np.asarray(_stack_offset_m(vehicle, k))
        world.add_robot(hid, space_cobot(hid), p, q0)
        world.attach(rid if k == 1 else helpers[k - 2], hid)
    if case.payload_mass_kg > 0:
        world.add_payload(
            "payload",
            case.payload_mass_kg,
            case.payload_radius_m,
            np.asarray(case.start_m) + r0 @ np.asarray(case.payload_offset_m),
            q0,
        )
        world.attach(rid, "payload")
    params = AutopilotParams(
        controller=controller,
        reference=case.reference,
        allocation=allocation or case.allocation,
        safety=case.safety,
    )
    noise = world.config.noise
    body, radius = carried_body(case, rid)
    ap = Autopilot(
        body,
        params,
        module,
        radius_m=radius,
        control_period_s=world.config.control_period_s,
        sensor_noise=EstimatorParams(**dataclasses.asdict(noise)),
    )
    owners = body.rotor_owner if isinstance(body, Assembly) else (rid,) * vehicle.n_rotors
    for i, g in enumerate(case.goals):
        ap.goto(g, queue=i > 0)
    if recorder is not None:
        recorder.add_body(rid, "robot", vehicle)
        if case.payload_mass_kg > 0:
            recorder.add_body(
                "payload",
                "payload",
                radius_m=case.payload_radius_m,
                height_m=2 * case.payload_radius_m,
            )
    tr = Trace()
    n = int(round(case.duration_s / world.config.control_period_s))
    for _ in range(n):
        s = world.sensors(rid)
        out = ap.update(s.time_s, s.state)
        truth = world.truth(rid)
        goal = out.goal or case.goals[-1]
        rd = goal.rotation
        r = truth.rotation
        tr.t.append(s.time_s)
        tr.position.append(truth.position_m)
        tr.quat.append(truth.quat_wxyz)
        tr.velocity.append(truth.velocity_m_s)
        tr.e_x.append(truth.position_m - np.asarray(goal.position_m))
        tr.e_v.append(truth.velocity_m_s.copy())
        tr.e_R.append(attitude_error(r, rd))
        tr.e_omega.append(angular_velocity_error(r, rd, truth.omega_rad_s, np.zeros(3)))
        tr.u.append(out.commands)
        tr.goal_seq.append(out.goal_seq)
        tr.goal_state.append(out.goal_state)
        if recorder is not None:
            ids = [rid] + (["payload"] if case.payload_mass_kg > 0 else [])
            recorder.log_truth(
                s.time_s,
                ids,
                [world.truth(b).position_m for b in ids],
                [world.truth(b).quat_wxyz for b in ids],
            )
            recorder.log_commands(s.time_s, rid, out.commands)
            recorder.log_errors(s.time_s, rid, tr.e_x[-1], tr.e_R[-1])
            if len(tr.goal_seq) == 1 or tr.goal_seq[-1] != tr.goal_seq[-2]:
                recorder.log_goal(s.time_s, rid, goal.position_m, goal.quat_wxyz)
        world.step(
            {r: out.commands[[j for j, o in enumerate(owners) if o == r]] for r in [rid, *helpers]}
        )
    return tr


# ---------------------------------------------------------------------------
# metrics
# ---------------------------------------------------------------------------


def _angle_deg(e_r: Array) -> Array:
    # |e_R| = sin(theta / 2)
    return np.degrees(2.0 * np.arcsin(np.clip(np.linalg.norm(e_r, axis=-1), 0.0, 1.0)))


def case_metrics(case: Case, tr: Trace) -> dict[str, object]:
    """The per-case figures (all from ground truth)."""
    a = tr.arrays()
    t, e_x, e_r = a["t"], a["e_x"], a["e_R"]
    pos_err = np.linalg.norm(e_x, axis=1)
    att_err = _angle_deg(e_r)
    out: dict[str, object] = {
        "final_position_error_m": float(pos_err[-1]),
        "final_attitude_error_deg": float(att_err[-1]),
        "rms_position_error_m": rms(e_x),
        "rms_attitude_error_deg": float(np.sqrt(np.mean(att_err**2))),
        "peak_abs_u": float(np.max(np.abs(a["u"]))),
    }
    if case.name in ("position", "saturation"):
        out["settling_time_s"] = settling_time(t, e_x)
        out["overshoot"] = overshoot(e_x)
        out["axis_convergence"] = axis_convergence(t, e_x).as_dict()
    elif case.name == "attitude":
        out["settling_time_s"] = settling_time(t, e_r)
        out["overshoot"] = overshoot(e_r)
        out["axis_convergence"] = axis_convergence(t, e_r).as_dict()
    if case.name == "saturation":
        p = a["position"]
        start, goal = np.asarray(case.start_m), np.asarray(case.goals[-1].position_m)
        d = (goal - start) / np.linalg.norm(goal - start)
        rel = p - start
        out["max_path_deviation_m"] = float(
            np.max(np.linalg.norm(rel - np.outer(rel @ d, d), axis=1))
        )
    # waypoints: reached = the autopilot said so and the truth agreed at that tick
    seq, state = a["goal_seq"], a["goal_state"]
    wps = []
    for i, g in enumerate(case.goals):
        idx = np.nonzero((seq == i + 1) & (state == "reached"))[0]
        wp: dict[str, object] = {
            "index": i,
            "position_m": list(g.position_m),
            "reached": False,
            "reached_at_s": None,
        }
        if idx.size:
            k = int(idx[0])
            pe = float(np.linalg.norm(a["position"][k] - np.asarray(g.position_m)))
            ae = math.degrees(so3.rotation_angle(g.rotation.T @ so3.quat_to_rot(a["quat"][k])))
            wp.update(
                reached=bool(pe <= g.tolerance_m and ae <= math.degrees(g.tolerance_rad)),
                reached_at_s=float(t[k]),
                position_error_m=pe,
                attitude_error_deg=ae,
            )
            start_k = int(np.nonzero(seq == i + 1)[0][0])
            wp["time_to_reach_s"] = float(t[k] - t[start_k])
        wps.append(wp)
    out["waypoints"] = wps
    out["waypoints_reached"] = sum(bool(w["reached"]) for w in wps)
    out["converged"] = bool(
        out["waypoints_reached"] == len(case.goals)
        and pos_err[-1] <= case.settle_tolerance_m
        and att_err[-1] <= case.settle_tolerance_deg
    )
    return out


def run_case(
    case: Case, controller: str, seed: int, recorder: object | None = None
) -> tuple[dict[str, object], dict[str, Trace]]:
    """Metrics and traces of one case (the saturation case flies twice)."""
    if case.name == "heavy":
        traces = {
            "single": simulate(case, controller, seed, recorder=recorder),
            "stack": simulate(dataclasses.replace(case, stack_size=2), controller, seed),
        }
        m = {k: case_metrics(case, v) for k, v in traces.items()}
        for k, c in (("single", case), ("stack", dataclasses.replace(case, stack_size=2))):
            body, _ = carried_body(c, "cobot")
            att = analyse(body.effectiveness())
            m[k]["attainable_force_n"] = float(att.F_max)
            m[k]["attainable_torque_nm"] = float(att.M_max)
            m[k]["carried_mass_kg"] = float(body.mass.mass_kg)
        res = dict(m["single"])
        res["stack"] = m["stack"]
        res["converged"] = bool(m["single"]["converged"] and m["stack"]["converged"])
        return res, traces
    if case.name == "saturation":
        traces = {
            "preserve_direction": simulate(case, controller, seed, "preserve_direction", recorder),
            "clip": simulate(case, controller, seed, "clip"),
        }
        m = {k: case_metrics(case, v) for k, v in traces.items()}
        res = dict(m["preserve_direction"])
        res["clip"] = m["clip"]
        res["converged"] = bool(m["preserve_direction"]["converged"])
        return res, traces
    tr = simulate(case, controller, seed, recorder=recorder)
    return case_metrics(case, tr), {"main": tr}


# ---------------------------------------------------------------------------
# plots
# ---------------------------------------------------------------------------


def write_plots(case: Case, traces: dict[str, dict[str, Trace]], out_dir: Path) -> list[Path]:
    """The paper's figures for one case, one PNG per case (every controller run)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    labels = "xyz"
    if case.name in ("position", "attitude", "waypoints", "payload"):
        top, bottom = (("e_x", "e_v"), ("e_R", "e_omega"))[case.name == "attitude"]
        units = {"e_x": "m", "e_v": "m/s", "e_R": "", "e_omega": "rad/s"}
        fig, axes = plt.subplots(2, len(traces), figsize=(6 * len(traces), 6), squeeze=False)
        for j, (ctrl, trs) in enumerate(traces.items()):
            a = trs["main"].arrays()
            for i, name in enumerate((top, bottom)):
                ax = axes[i][j]
                for k in range(3):
                    ax.plot(a["t"], a[name][:, k], label=f"{name}_{labels[k]}")
                ax.set_ylabel(f"{name} {units[name]}")
                ax.grid(True, alpha=0.3)
                ax.legend(loc="upper right", fontsize=8)
            axes[0][j].set_title(f"{case.name}: {ctrl} controller")
            axes[1][j].set_xlabel("time (s)")
        p = out_dir / f"{case.name}_errors.png"
        fig.tight_layout()
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    if case.name in ("waypoints", "payload", "saturation", "heavy"):
        fig = plt.figure(figsize=(7, 6))
        ax = fig.add_subplot(projection="3d")
        for ctrl, trs in traces.items():
            for label, tr in trs.items():
                a = tr.arrays()
                p = a["position"]
                ax.plot(p[:, 0], p[:, 1], p[:, 2], label=f"{ctrl} {label}")
                if case.name == "waypoints" and label == "main":
                    for k in range(0, len(p), 200):
                        r = so3.quat_to_rot(a["quat"][k])
                        for col, c in ((0, "r"), (1, "g")):
                            ax.quiver(*p[k], *(0.25 * r[:, col]), color=c, linewidth=0.8)
        g = np.array([g.position_m for g in case.goals])
        ax.scatter(g[:, 0], g[:, 1], g[:, 2], c="k", marker="x", label="waypoints")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_zlabel("z (m)")
        ax.legend(fontsize=8)
        ax.set_title(f"{case.name}: trajectory")
        p = out_dir / f"{case.name}_trajectory.png"
        fig.tight_layout()
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    return paths


# ---------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------


def _floats(text: str, n: int, flag: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise UsageError(f"{flag}: expected {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise UsageError(f"{flag}: expected {n} finite comma-separated numbers, got {text!r}")
    return vals


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--case", choices=(*CASES, "all"), default="all")
    p.add_argument("--controller", choices=("paper", "robust", "both"), default="both")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", metavar="FILE", help="write per-case metrics as JSON")
    p.add_argument("--plots", metavar="DIR", help="write the paper's figures as PNG")
    p.add_argument("--rerun", metavar="FILE", help="write a Rerun recording (.rrd)")
    p.add_argument("--target", metavar="X,Y,Z", help="position case target (m)")
    p.add_argument("--attitude", metavar="R,P,Y", help="attitude case target, XYZ Euler (deg)")
    p.add_argument(
        "--payload-mass", type=float, metavar="KG", default=6.0, help="payload case mass (kg)"
    )


def run_validation(
    cases: Sequence[str] = CASES,
    controllers: Sequence[str] = ("paper", "robust"),
    seed: int = 0,
    target_m: Sequence[float] = (1.0, 2.0, 4.0),
    attitude_deg: Sequence[float] = (70.0, -50.0, 30.0),
    payload_mass_kg: float = 6.0,
    plots_dir: Path | None = None,
    rerun_path: Path | None = None,
) -> dict[str, dict[str, dict[str, object]]]:
    """Run cases x controllers; returns ``{case: {controller: metrics}}``."""
    built = build_cases(target_m, attitude_deg, payload_mass_kg)
    module = ModuleBox()
    for name in cases:
        c = built[name]
        for g in c.goals:
            if not module.contains(g.position_m, 0.26):
                raise UsageError(
                    f"{name}: goal {g.position_m} is outside the module "
                    f"{module.min_m}..{module.max_m}"
                )
    recorder = None
    if rerun_path is not None:
        from observer.recorder import FleetRecorder, RerunSink

        recorder = FleetRecorder(
            module.min_m,
            module.max_m,
            [RerunSink.save(rerun_path)],
            application_id="cobot-validate",
        )
    results: dict[str, dict[str, dict[str, object]]] = {}
    try:
        for name in cases:
            case = built[name]
            results[name] = {}
            traces: dict[str, dict[str, Trace]] = {}
            for ctrl in controllers:
                rec = (
                    recorder
                    if (recorder is not None and ctrl == controllers[0] and name == cases[0])
                    else None
                )
                results[name][ctrl], traces[ctrl] = run_case(case, ctrl, seed, rec)
            if plots_dir is not None:
                write_plots(case, traces, Path(plots_dir))
    finally:
        if recorder is not None:
            recorder.close()
    return results


def summary_table(results: dict[str, dict[str, dict[str, object]]]) -> str:
    cols = (
        "converged",
        "settling_time_s",
        "overshoot",
        "final_position_error_m",
        "final_attitude_error_deg",
        "rms_position_error_m",
        "peak_abs_u",
        "waypoints_reached",
    )
    head = f"{'case':<11}{'ctrl':<8}" + "".join(f"{c[:14]:>15}" for c in cols)
    lines = [head]
    for name, per in results.items():
        for ctrl, m in per.items():
            row = f"{name:<11}{ctrl:<8}"
            for c in cols:
                v = m.get(c, "-")
                row += f"{v!s:>15}" if not isinstance(v, float) else f"{v:>15.4g}"
            lines.append(row)
            if name == "heavy":
                t1 = m["waypoints"][-1].get("reached_at_s")
                t2 = m["stack"]["waypoints"][-1].get("reached_at_s")
                lines.append(
                    f"{'':<19}last waypoint reached at: one robot {_fmt_s(t1)}, "
                    f"stack of two {_fmt_s(t2)} (stack converged: {m['stack']['converged']}); "
                    f"attainable force {m['attainable_force_n']:.3f} N vs "
                    f"{m['stack']['attainable_force_n']:.3f} N for {m['carried_mass_kg']:.2f} vs "
                    f"{m['stack']['carried_mass_kg']:.2f} kg"
                )
            if name == "saturation":
                lines.append(
                    f"{'':<19}max path deviation: preserve_direction "
                    f"{m['max_path_deviation_m']:.4f} m, clip "
                    f"{m['clip']['max_path_deviation_m']:.4f} m"
                )
    return "\n".join(lines)


def _fmt_s(t: object) -> str:
    return "never" if t is None else f"{float(t):.2f} s"  # type: ignore[arg-type]


def run(args: argparse.Namespace) -> int:
    target = _floats(args.target, 3, "--target") if args.target else (1.0, 2.0, 4.0)
    att = _floats(args.attitude, 3, "--attitude") if args.attitude else (70.0, -50.0, 30.0)
    if not (math.isfinite(args.payload_mass) and args.payload_mass > 0):
        raise UsageError(f"--payload-mass: must be > 0, got {args.payload_mass}")
    cases = CASES if args.case == "all" else (args.case,)
    ctrls = ("paper", "robust") if args.controller == "both" else (args.controller,)
    results = run_validation(
        cases,
        ctrls,
        args.seed,
        target,
        att,
        args.payload_mass,
        Path(args.plots) if args.plots else None,
        Path(args.rerun) if args.rerun else None,
    )
    print(summary_table(results))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(results, indent=2, default=float))
    ok = all(m["converged"] for per in results.values() for m in per.values())
    if not ok:
        print("validation: some case did not converge", file=sys.stderr)
    return 0 if ok else 1


__all__ = ["CASES", "Case", "build_cases", "case_metrics", "run_case", "run_validation", "simulate"]
