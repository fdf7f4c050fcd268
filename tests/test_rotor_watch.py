"""The agent's rotor watch (:mod:`robot_agent.rotor_watch`) in closed loop with
MuJoCo under the paper's noise, fed as the agent feeds it (after the motors): a
rotor stuck at zero is declared failed within 1 s, dropped from the allocation,
and the robot holds the goal it flew with five rotors; the status says which
rotor, rank 5, the one wrench direction lost, and asks for rescue; the fleet reads
that status as a robot that takes no work."""

from __future__ import annotations

import dataclasses

import numpy as np
from test_agent_rooms import inputs

from cobot import attainable, so3
from cobot.scenario import ModuleBox
from cobot.vehicle import space_cobot
from fleet.availability import rotor_fault
from robot_agent.agent_core import Snapshot
from robot_agent.agent_status import status_of
from robot_agent.autopilot import Autopilot, AutopilotParams, Goal
from robot_agent.estimator import EstimatorParams
from robot_agent.rotor_watch import RotorWatch
from sim.config import NOISE_PRESETS, WorldConfig
from sim.world import World

T_FAULT_S = 2.0
ROTOR = 2  # 0-based: the paper's rotor 3
HOME = np.array([0.0, 0.0, 1.0])


def test_a_rotor_stuck_at_zero_is_found_dropped_and_reported_for_rescue():
    v = space_cobot("r")
    module = ModuleBox()
    world = World(WorldConfig(module=module, noise=NOISE_PRESETS["paper"], seed=7))
    world.add_robot("r", v, HOME, np.array([1.0, 0.0, 0.0, 0.0]))
    noise = EstimatorParams(**dataclasses.asdict(world.config.noise))
    dt = world.config.control_period_s
    ap = Autopilot(v, AutopilotParams(), module, control_period_s=dt, sensor_noise=noise)
    # a path with a turn: a rotor is seen only when it is asked to push
    q1 = so3.rot_to_quat(so3.euler_xyz_to_rot((0.0, 0.0, 60.0)))
    ap.goto(Goal(np.array([1.5, 1.0, 2.0]), q1))
    ap.goto(Goal(np.array([-1.0, 0.5, 1.0]), np.array([1.0, 0.0, 0.0, 0.0])), queue=True)
    watch = RotorWatch(v, dt, noise)
    found_at = None
    for _ in range(int(round(30.0 / dt))):
        s = world.sensors("r")
        out = ap.update(s.time_s, s.state)
        u = np.array(out.commands, dtype=float)
        loss, apply = watch.feed(s.time_s, s.state, out.estimate, tuple(u.tolist()))
        if apply is not None:
            ap.set_rotor_faults(*apply)
        if loss is not None:
            assert found_at is None, "declared twice"
            found_at = s.time_s
        if s.time_s >= T_FAULT_S:
            u[ROTOR] = 0.0  # the fault, between the commands and the world
        world.step({"r": u})
    assert found_at is not None and T_FAULT_S < found_at <= T_FAULT_S + 1.0, found_at
    loss = watch.loss
    assert loss is not None and loss.failed == (ROTOR,) and loss.modes == ("stuck_zero",)
    # five of six columns: rank 5, one direction lost, orthogonal to every working column
    a = v.effectiveness()
    working = np.delete(a, ROTOR, axis=1)
    assert loss.rank == 5 and len(loss.lost_wrench) == 1
    d = np.array(loss.lost_wrench[0])
    assert abs(np.linalg.norm(d) - 1.0) < 1e-9 and np.max(np.abs(d @ working)) < 1e-9
    assert abs(d @ a[:, ROTOR]) > 0.1  # the failed rotor pushed along it
    np.testing.assert_allclose(d, attainable.lost_directions(working)[0])
    # it holds what it still can: at the goal it flew when the rotor failed (measured
    # 2.2 cm off, 8 mm/s at 30 s; the last goal is not reached, rank 5 cannot do all)
    t = world.truth("r")
    assert ap.goal is not None
    assert np.linalg.norm(t.position_m - ap.goal.position_m) < 0.05
    assert np.linalg.norm(t.velocity_m_s) < 0.05
    st = status_of(inputs(snap=Snapshot(tick=1, time_s=4.0), rotors=loss))
    assert st.failed_rotors == (ROTOR,) and st.actuation_rank == 5 and st.rescue
    assert st.lost_wrench == loss.lost_wrench and st.health == "degraded"
    assert st.faults[0].startswith(f"rotor 3 failed (stuck_zero) at {found_at:.2f} s: rank 5")
    assert rotor_fault(st) == "rotor 3 failed, rank 5: asks for rescue"
