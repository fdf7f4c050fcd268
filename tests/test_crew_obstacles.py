"""Crew members as obstacles, end to end: ``cobot run`` (router, ``cobot sim`` in
lockstep with the paper's sensor noise, ``cobot agent``) with an astronaut whose
path goes straight through the point where a robot holds.

The agent hears of the astronaut only through its ``Sensors.obstacles`` (the
sim's proximity-sensor stand-in); with the default 3 m range it keeps clear, with
a range of 0 (no sensing) the astronaut walks into it. The closest approach of
the two centres is taken from every tick's truth frame.
"""

from __future__ import annotations

import math
import textwrap
from pathlib import Path

import numpy as np
import pytest

from cobot.vehicle import space_cobot
from launch.run import RunOptions, RunResult, run_scenario
from robot_agent.autopilot import AutopilotParams, envelope_radius_m
from robot_agent.safety import SafetyParams

pytestmark = pytest.mark.timeout(120)

SPEED_M_S = 0.3  # the astronaut's walk: -2.5 -> 2.5 m along x through the robot's hold point
CREW_RADIUS_M = 0.25
SCENARIO = textwrap.dedent(
    """
    name = "crew-walks-through"
    duration_s = 30.0
    seed = 5
    [world]
    noise = "paper"
    {range}
    [[robots]]
    id = "r1"
    position_m = [0.0, 0.0, 1.5]
    [[robots.goals]]
    kind = "hold"
    hold_s = {hold_s}
    [[crew]]
    id = "astronaut1"
    radius_m = {radius}
    path = [[1.0, -2.5, 0.0, 1.5], [{t_end}, 2.5, 0.0, 1.5]]
    """
)
T_END_S = 1.0 + 5.0 / SPEED_M_S  # 17.7 s


def _run(tmp_path: Path, range_line: str) -> tuple[RunResult, float]:
    tmp_path.mkdir()
    f = tmp_path / "crew.toml"
    f.write_text(
        SCENARIO.format(range=range_line, hold_s=T_END_S + 1.0, radius=CREW_RADIUS_M, t_end=T_END_S)
    )
    result = run_scenario(f, RunOptions(keep_truth=True, log_dir=tmp_path / "logs"))
    assert result.truth, result.table()
    closest = math.inf
    for frame in result.truth:
        ids = frame.body_ids
        p = np.array(frame.position_m)
        d = float(np.linalg.norm(p[ids.index("r1")] - p[ids.index("astronaut1")]))
        closest = min(closest, d)
    ticks = sorted(fr.tick for fr in result.truth)
    assert ticks == list(range(ticks[0], ticks[0] + len(ticks)))  # every tick's frame
    return result, closest


def test_a_holding_robot_keeps_clear_of_an_astronaut_walking_through_it(tmp_path, no_orphans):
    vehicle = space_cobot("r1")
    envelope = envelope_radius_m(vehicle)  # 0.252 m: the sphere the filter keeps clear
    clearance = AutopilotParams().obstacle_clearance_m
    buffer = SafetyParams(
        safety_distance_m=1.0, wall_margin_m=0.0, max_acceleration_m_s2=1.0
    ).buffer_m
    # What the filter keeps between the *estimated* centre and the astronaut's.
    kept = envelope + CREW_RADIUS_M + clearance + buffer  # 0.612 m
    # Contact: the astronaut's sphere on the robot's cylinder (0.21 m radius) from the
    # side, 0.46 m between centres (0.502 m at the cylinder's rim).
    touching = vehicle.radius_m + CREW_RADIUS_M

    with_feed, closest = _run(tmp_path / "on", "")
    assert with_feed.ok, with_feed.table()
    contacts = [e for e in with_feed.events if e["kind"] == "contact"]
    assert not contacts, contacts
    # The truth may differ from what the filter kept by the estimate's error (2 cm
    # position noise, filtered to under 1 cm) and the 10 ms hold (v dt = 3 mm at the
    # crew's 0.3 m/s, absorbed by the buffer): 2 cm below ``kept`` at most.
    assert kept - 0.02 <= closest <= kept + 0.03, closest
    assert closest > touching + 0.1
    # Back at its hold point once the astronaut has passed.
    final = with_feed.truth[-1]
    p = np.array(final.position_m)[final.body_ids.index("r1")]
    assert np.linalg.norm(p - [0.0, 0.0, 1.5]) < 0.1, p

    # The old behaviour: no crew in the sensors (range 0), so nothing in the filter.
    blind, closest_blind = _run(tmp_path / "off", "obstacle_range_m = 0.0")
    assert any(e["kind"] == "contact" and "r1" in e["bodies"] for e in blind.events)
    assert closest_blind < touching, closest_blind
    print(f"\nclosest approach: {closest:.3f} m with the crew feed, {closest_blind:.3f} m without")
