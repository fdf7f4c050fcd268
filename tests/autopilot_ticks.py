"""Recorded autopilot ticks: the inputs and outputs of ``Autopilot.update`` over a few
hundred ticks, for the per-tick path's regression test and its benchmark.

Three scenarios, each one autopilot fed recorded sensor readings of a closed-loop
:class:`sim.world.World` run with the paper's sensor noise:

* ``turn``: the paper controller along a trajectory to a goal 1.2 m away with a
  90 degree turn, while a second robot crosses its path 0.25 m to the side (a
  neighbour present every tick; the safety filter acts), inside the module's walls;
* ``saturate``: the robust controller with a step reference to a goal 2.5 m away,
  tilted 60 degrees (the allocator saturates, the anti-windup and identification run);
* ``stack``: the paper controller flying a two-robot assembly (centre of mass off
  the body origin) to a goal with a turn, a neighbour held still nearby.

The inputs are replayed open loop (the autopilot does not know): ``t``, the
measured state, and the neighbour's position and velocity. Running this module
writes the reference file::

    .venv/bin/python tests/autopilot_ticks.py tests/data/autopilot_ticks.npz

The committed file was written by main's code at fd50fda (before the per-tick
path was made cheaper); rewriting it with newer code would pin that code instead.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cobot.state import RigidBodyState
from cobot.vehicle import Assembly, Vehicle, combine, space_cobot
from robot_agent.autopilot import Autopilot, AutopilotOutput, AutopilotParams, Goal
from robot_agent.estimator import EstimatorParams

DATA = Path(__file__).parent / "data" / "autopilot_ticks.npz"
PAPER_NOISE = (0.02, 0.02, 5.0, 1.0)  # m, m/s, deg, deg/s


def _quat_z(deg: float) -> tuple[float, float, float, float]:
    h = math.radians(deg) / 2.0
    return (math.cos(h), 0.0, 0.0, math.sin(h))


def _quat_x(deg: float) -> tuple[float, float, float, float]:
    h = math.radians(deg) / 2.0
    return (math.cos(h), math.sin(h), 0.0, 0.0)


@dataclass(frozen=True)
class Scenario:
    name: str
    ticks: int
    params: AutopilotParams
    start_m: tuple[float, float, float]
    goal: Goal
    neighbour_start_m: tuple[float, float, float] | None
    neighbour_goal_m: tuple[float, float, float] | None
    stack: bool = False


SCENARIOS = (
    Scenario(
        "turn",
        500,
        AutopilotParams(controller="paper"),
        (0.0, 0.0, 1.0),
        Goal((1.2, 0.0, 1.0), _quat_z(90.0), hold_s=0.2),
        (1.2, 0.25, 1.0),
        (0.0, 0.25, 1.0),
    ),
    Scenario(
        "saturate",
        200,
        AutopilotParams(controller="robust", reference="step"),
        (0.0, 0.0, 1.0),
        Goal((2.5, 0.0, 1.0), _quat_x(60.0)),
        None,
        None,
    ),
    Scenario(
        "stack",
        150,
        AutopilotParams(controller="paper"),
        (0.0, 0.0, 1.0),
        Goal((0.6, 0.3, 1.2), _quat_z(-45.0)),
        (0.0, 1.0, 1.0),
        None,
    ),
)


def _stack_vehicle() -> Assembly:
    """Two space cobots side by side (the second 0.5 m along +y of the first)."""
    a, b = space_cobot("a"), space_cobot("b")
    return combine(
        [(a, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)), (b, (0.0, 0.5, 0.0), (1.0, 0.0, 0.0, 0.0))]
    )


def make_autopilot(s: Scenario, module: object, control_period_s: float = 0.01) -> Autopilot:
    """The scenario's autopilot, as built before its first tick (goal given)."""
    vehicle: Vehicle | Assembly = _stack_vehicle() if s.stack else space_cobot()
    ap = Autopilot(
        vehicle,
        s.params,
        module,  # type: ignore[arg-type]
        radius_m=0.6 if s.stack else None,
        control_period_s=control_period_s,
        sensor_noise=EstimatorParams.from_noise(*PAPER_NOISE),
    )
    ap.goto(s.goal)
    return ap


def _module() -> object:
    from cobot.scenario import ModuleBox

    return ModuleBox()


def record_inputs(s: Scenario) -> dict[str, np.ndarray]:
    """Fly the scenario closed loop in a world with the paper's noise; return the inputs."""
    from sim.config import WorldConfig
    from sim.world import World

    world = World(WorldConfig(noise="paper", seed=11))
    world.add_robot("r0", space_cobot(), s.start_m)
    if s.neighbour_start_m is not None:
        world.add_robot("r1", space_cobot(), s.neighbour_start_m)
    ap = make_autopilot(s, world.config.module, world.config.control_period_s)
    nb_ap = None
    if s.neighbour_goal_m is not None:
        nb_ap = Autopilot(
            space_cobot(),
            AutopilotParams(controller="paper"),
            world.config.module,
            control_period_s=world.config.control_period_s,
        )
        nb_ap.goto(Goal(s.neighbour_goal_m))
    t, x, nq, nv = [], [], [], []
    for _ in range(s.ticks):
        b = world.sensors_batch()
        st = b.state(0)
        q = qv = None
        cmds = {}
        if s.neighbour_start_m is not None:
            sn = b.state(1)
            q, qv = sn.position_m[None, :], sn.velocity_m_s[None, :]
            if nb_ap is not None:
                cmds["r1"] = nb_ap.update(
                    b.time_s, sn, st.position_m[None], st.velocity_m_s[None]
                ).commands
        out = ap.update(b.time_s, st, q, qv)
        # The stack is flown as one robot would be: its body's commands are not
        # applied to the single robot in the world; the robot gets the first 6.
        cmds["r0"] = out.commands[:6]
        t.append(b.time_s)
        x.append(np.concatenate([st.position_m, st.velocity_m_s, st.quat_wxyz, st.omega_rad_s]))
        nq.append(np.full(3, np.nan) if q is None else q[0])
        nv.append(np.full(3, np.nan) if qv is None else qv[0])
        world.step(cmds)
    return {"t": np.array(t), "x": np.array(x), "nq": np.array(nq), "nv": np.array(nv)}


def replay(
    s: Scenario,
    inputs: dict[str, np.ndarray],
    module: object,
    each: Callable[[AutopilotOutput], None] | None = None,
) -> list[AutopilotOutput]:
    """Feed the recorded inputs to a fresh autopilot of the scenario; its outputs."""
    ap = make_autopilot(s, module)
    outs = []
    for k in range(len(inputs["t"])):
        x = inputs["x"][k]
        st = RigidBodyState(x[0:3], x[3:6], x[6:10], x[10:13])
        nq = inputs["nq"][k]
        q = qv = None
        if not np.isnan(nq[0]):
            q, qv = nq[None, :], inputs["nv"][k][None, :]
        out = ap.update(float(inputs["t"][k]), st, q, qv)
        if each is not None:
            each(out)
        outs.append(out)
    return outs


OUTPUT_FIELDS = (
    "commands",
    "wrench",
    "achieved",
    "ref_p",
    "ref_v",
    "ref_a",
    "ref_R",
    "ref_w",
    "ref_wdot",
    "errors",
    "flags",
    "est",
)


def outputs_array(outs: list[AutopilotOutput]) -> dict[str, np.ndarray]:
    """The outputs as arrays, one row per tick (what the regression test compares)."""
    states = {"none": 0, "active": 1, "reached": 2}
    rows: dict[str, list[np.ndarray]] = {k: [] for k in OUTPUT_FIELDS}
    for o in outs:
        r = o.reference
        e = o.estimate
        rows["commands"].append(o.commands)
        rows["wrench"].append(o.wrench)
        rows["achieved"].append(o.allocation.achieved)
        rows["ref_p"].append(r.position_m)
        rows["ref_v"].append(r.velocity_m_s)
        rows["ref_a"].append(r.acceleration_m_s2)
        rows["ref_R"].append(np.asarray(r.rotation).reshape(9))
        rows["ref_w"].append(r.omega_rad_s)
        rows["ref_wdot"].append(r.omega_dot_rad_s2)
        rows["errors"].append(
            np.array([o.position_error_m, o.attitude_error_rad, o.min_neighbour_distance_m])
        )
        rows["flags"].append(
            np.array([states[o.goal_state], o.goal_seq, float(o.safety_active), o.saturation])
        )
        rows["est"].append(
            np.concatenate([e.position_m, e.velocity_m_s, e.quat_wxyz, e.omega_rad_s])
        )
    return {k: np.array(v, dtype=float) for k, v in rows.items()}


def load() -> dict[str, np.ndarray]:
    with np.load(DATA) as z:
        return dict(z)


def inputs_of(data: dict[str, np.ndarray], name: str) -> dict[str, np.ndarray]:
    return {k: data[f"{name}/in/{k}"] for k in ("t", "x", "nq", "nv")}


def main(path: str) -> None:
    out: dict[str, np.ndarray] = {}
    module = _module()
    for s in SCENARIOS:
        inputs = record_inputs(s)
        for k, v in inputs.items():
            out[f"{s.name}/in/{k}"] = v
        for k, v in outputs_array(replay(s, inputs, module)).items():
            out[f"{s.name}/out/{k}"] = v
        f = out[f"{s.name}/out/flags"]
        err = out[f"{s.name}/out/errors"]
        print(
            f"{s.name}: {len(inputs['t'])} ticks, safety active {int(f[:, 2].sum())}, "
            f"saturated {int((f[:, 3] >= 1.0 - 1e-9).sum())}, reached {int((f[:, 0] == 2).sum())}, "
            f"min neighbour distance {np.min(err[:, 2]):.3f} m, "
            f"final position error {err[-1, 0]:.3f} m"
        )
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **out)
    print(f"wrote {path}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else str(DATA))
