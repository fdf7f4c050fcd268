"""The blocked approach end to end (issue 11): real router, simulator in lockstep,
agents, a dock station and the fleet manager, as `cobot run` starts them.

cobot2 idles right above dock1's port, inside its approach (where the issue's
cobot2 held after undocking); cobot1 is low and must charge there. The fleet
moves cobot2 out of the approach (the responsive wait), cobot1 docks, charges and
then flies its task; no charge fails and no battery empties."""

from __future__ import annotations

import pytest

from cobot.scenario import load_scenario
from fleet.parking import approach_volumes, docks_of

SCENARIO = """
name = "blocked-approach"
duration_s = 150.0
seed = 3

[world]
noise = "paper"
control_period_s = 0.02
battery_capacity_wh = 2.0
max_charge_w = 150.0

[fleet]
charge_below = 0.3
charge_to = 0.5

[[docks]]
id = "dock1"
port_position_m = [-3.0, -2.0, -0.70]
port_axis = [0.0, 0.0, 1.0]
rated_power_w = 200.0

[[robots]]
id = "cobot1"
position_m = [-1.0, -1.0, 1.0]
initial_soc = 0.25

[[robots]]
id = "cobot2"
position_m = [-3.0, -2.0, 0.25]
initial_soc = 0.9

[[tasks]]
at_s = 1.0
kind = "goto"
robot_id = "cobot1"
position_m = [0.0, 0.0, 1.0]
"""


@pytest.mark.timeout(420)
def test_an_idle_robot_in_the_approach_is_moved_and_the_low_robot_docks(tmp_path, no_orphans):
    from launch.run import RunOptions, run_scenario

    path = tmp_path / "blocked.toml"
    path.write_text(SCENARIO)
    scn = load_scenario(path)
    (vol,) = approach_volumes(docks_of(scn.docks))
    env = max(r.envelope_m for r in scn.robots)
    assert vol.intrudes(scn.robots[1].position_m, env)  # cobot2 starts in the way
    result = run_scenario(path, RunOptions(log_dir=tmp_path / "logs"))
    f = result.fleet
    assert f is not None, result.table()
    log = (tmp_path / "logs" / "fleet.log").read_text()
    moved = [ln for ln in log.splitlines() if "robot cobot2 to spot" in ln]
    assert moved and "(in dock1's approach): ok" in moved[0], log[-2000:]
    own = [t for t in f.tasks if t.source == "battery"]
    assert own and all(t.state == "done" for t in own), [(t.task_id, t.state) for t in own]
    assert {t.robot_id for t in own} == {"cobot1"}
    started = [e for e in result.battery_events if e["kind"] == "charging_started"]
    assert [e["bodies"][0] for e in started][:1] == ["cobot1"]
    assert not [e for e in result.battery_events if e["kind"] == "battery_empty"]
    client = [t for t in f.tasks if t.source == "client"]
    assert [t.state for t in client] == ["done"], result.table()
    soc0, soc1 = f.socs["cobot1"]
    assert soc1 > soc0  # charged (to 0.5) before its goto
    assert result.ok, result.reason
