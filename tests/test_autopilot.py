"""The autopilot composed with the MuJoCo world, in-process."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cobot.scenario import ModuleBox
from cobot.vehicle import space_cobot
from robot_agent.autopilot import Autopilot, AutopilotParams, Goal, Obstacles, goal_from_euler
from sim.config import WorldConfig
from sim.world import World


def fly(ap: Autopilot, world: World, seconds: float, rid: str = "r1") -> list:
    outs = []
    for _ in range(int(round(seconds / world.config.control_period_s))):
        s = world.sensors(rid)
        out = ap.update(s.time_s, s.state)
        outs.append(out)
        world.step({rid: out.commands})
    return outs


def test_goto_reaches_goal_and_respects_trajectory_limits():
    v = space_cobot("r1")
    w = World(WorldConfig())
    w.add_robot("r1", v, [0, 0, 1])
    ap = Autopilot(v, AutopilotParams(), ModuleBox())
    ap.goto(goal_from_euler([1, 0, 1], [0, 0, 90]))
    outs = fly(ap, w, 12.0)
    truth = w.truth("r1")
    assert np.linalg.norm(truth.position_m - [1, 0, 1]) < 1e-3
    assert outs[-1].goal_state == "reached" and outs[-1].goal_seq == 1
    acc = [np.linalg.norm(o.reference.acceleration_m_s2) for o in outs]
    assert max(acc) <= ap.limits.max_acceleration_m_s2 + 1e-12
    # the reference is feasible with margin: rotors never saturate on this move
    assert max(o.saturation for o in outs) < 1.0


def test_queue_runs_in_order_and_not_before_is_honoured():
    v = space_cobot("r1")
    w = World(WorldConfig())
    w.add_robot("r1", v, [0, 0, 1])
    ap = Autopilot(v, AutopilotParams(), ModuleBox())
    ap.goto(Goal((0.3, 0, 1), hold_s=0.2))
    ap.goto(Goal((0.3, 0.3, 1), hold_s=0.2, not_before_s=8.0), queue=True)
    outs = fly(ap, w, 14.0)
    seq = np.array([o.goal_seq for o in outs])
    t = np.arange(len(outs)) * w.config.control_period_s
    first_two = t[np.argmax(seq == 2)]
    assert 8.0 <= first_two < 8.0 + 0.011
    assert outs[-1].goal_state == "reached"
    assert np.linalg.norm(w.truth("r1").position_m - [0.3, 0.3, 1]) < 5e-3


def test_cancel_holds_in_place():
    v = space_cobot("r1")
    w = World(WorldConfig())
    w.add_robot("r1", v, [0, 0, 1])
    ap = Autopilot(v, AutopilotParams(), ModuleBox())
    ap.goto(Goal((2, 0, 1), task_id="t1"))
    fly(ap, w, 3.0)
    assert ap.cancel("t1")
    fly(ap, w, 8.0)
    p = w.truth("r1").position_m
    assert 0.05 < p[0] < 2.0 - 0.05  # stopped on the way, not at the goal
    assert np.linalg.norm(w.truth("r1").velocity_m_s) < 1e-3
    assert ap.goal is None and not ap.cancel("t1")


def test_bad_goal_is_named():
    with pytest.raises(ValueError, match="position_m"):
        Goal((0, 0, math.nan))
    with pytest.raises(ValueError, match="quat_wxyz"):
        Goal((0, 0, 0), (2, 0, 0, 0))
    with pytest.raises(ValueError, match="controller"):
        AutopilotParams(controller="fuzzy")


def _hold_tilt_deg(seed: int, settle_s: float) -> float:
    import dataclasses

    from cobot import so3
    from robot_agent.estimator import EstimatorParams
    from sim.config import WorldConfig
    from sim.world import World

    w = World(WorldConfig(noise="paper", seed=seed))
    w.add_robot("r", space_cobot("r"), (0.0, 0.0, 1.0))
    ap = Autopilot(
        space_cobot("r"),
        AutopilotParams(initial_hold_settle_s=settle_s),
        ModuleBox(),
        control_period_s=0.01,
        sensor_noise=EstimatorParams(**dataclasses.asdict(w.config.noise)),
    )
    ap.hold()
    for _ in range(600):
        s = w.sensors("r")
        w.step({"r": ap.update(s.time_s, s.state).commands})
    return math.degrees(so3.rotation_angle(w.truth("r").rotation))


def test_a_hold_from_the_start_under_noise_keeps_the_true_attitude():
    """A robot starting level and told to hold must stay level, whatever its first
    (raw, 5 deg per axis) attitude reading: the hold follows the filtered estimate
    while it converges. Latching the first reading instead tilts it by that
    reading's error (several degrees for some seeds), which a 6 deg docking cone
    cannot take; the filtered estimate is good to well under 2 deg."""
    with_settle = [_hold_tilt_deg(seed, 2.0) for seed in range(4)]
    latched = [_hold_tilt_deg(seed, 0.0) for seed in range(4)]
    assert max(with_settle) < 2.0, with_settle
    assert max(latched) > 3.0, latched  # what the settling is for


def _crew_walks_through_a_holding_robot(feed: bool, walls: bool) -> tuple[float, int]:
    """An astronaut (0.25 m) walks at 0.3 m/s straight through where r1 holds; the
    autopilot gets the world's sensed crew (``feed``) or nothing. Returns the closest
    approach of the centres on the truth and the number of contact events."""
    v = space_cobot("r1")
    w = World(WorldConfig())
    w.add_robot("r1", v, [0.0, 0.0, 1.5])
    w.add_crew("astro", 0.25, [(1.0, -2.5, 0.0, 1.5), (1.0 + 5.0 / 0.3, 2.5, 0.0, 1.5)])
    ap = Autopilot(v, AutopilotParams(), ModuleBox())
    closest, contacts = math.inf, 0
    for _ in range(2000):
        s = w.sensors("r1")
        sensed = w.obstacles_batch().get("r1", ()) if feed else ()
        obstacles = (
            Obstacles(
                np.array([o.position_m for o in sensed]),
                np.array([o.velocity_m_s for o in sensed]),
                np.array([o.radius_m for o in sensed]),
            )
            if sensed
            else None
        )
        out = ap.update(s.time_s, s.state, walls=walls, obstacles=obstacles)
        contacts += sum(e.kind == "contact" for e in w.step({"r1": out.commands}))
        d = np.linalg.norm(w.truth("r1").position_m - w.truth("astro").position_m)
        closest = min(closest, float(d))
    return closest, contacts


def test_crew_stay_in_the_filter_without_walls_and_are_kept_clear_of():
    # As on a docking leg's last part (walls off): the crew member is still avoided,
    # at the envelope (0.252) + crew radius (0.25) + clearance (0.1) + buffer (0.01);
    # without the feed it walks into the robot (0.21 + 0.25 = 0.46 m on the side).
    ap = Autopilot(space_cobot("r1"), AutopilotParams(), ModuleBox())
    d = ap.radius_m + 0.25 + ap.params.obstacle_clearance_m
    closest, contacts = _crew_walks_through_a_holding_robot(feed=True, walls=False)
    assert contacts == 0 and d <= closest <= d + ap.safety.buffer_m + 0.005
    closest, contacts = _crew_walks_through_a_holding_robot(feed=False, walls=False)
    assert contacts >= 1 and closest < 0.21 + 0.25
    with pytest.raises(ValueError, match="radii differ"):
        Obstacles(np.zeros((2, 3)), np.zeros((2, 3)), np.ones(1))
    with pytest.raises(ValueError, match="obstacle_clearance_m"):
        AutopilotParams(obstacle_clearance_m=-0.1)
