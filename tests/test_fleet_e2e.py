"""The fleet end to end with real processes: ``cobot run`` on fleet scenarios (router,
lockstep sim, real agents, dock stations, the fleet manager), over real Zenoh.

- an agent SIGKILLed while it flies a task: the fleet puts the task back and the
  other robot finishes it (judged on the ground truth);
- the fleet manager SIGKILLed mid-run: the launcher starts it again on the same
  ledger; no task is lost or made twice, the one in flight carries on;
- a running fleet (``--keep-alive``): a repeated submit with one request id makes
  one task, invalid tasks are refused naming each field and change nothing,
  ``examples/dispatch.py`` dispatches and follows its tasks, Ctrl-C ends the run
  with its summary;
- no task goes to a robot whose battery cannot cover it (with the trip to a
  dock and the reserve): the low robot declines, a full one does it, nobody runs
  empty.

Plus the scenario's ``[[tasks]]`` / ``[fleet]`` parsing (pure).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from cobot_procs import REPO, child_env, wait_until
from conftest import cmdline, descendants, find_child, leftovers
from test_e2e_runtime import assert_clean_logs, cobot_run, open_client

from cobot import net, wire
from cobot.scenario import ScenarioError, scenario_from_table
from fleet.client import FleetClient, TaskRejected
from launch.run import check_tasks

pytestmark = pytest.mark.timeout(240)
KEYS = wire.Keys()


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "scenario.toml"
    p.write_text(textwrap.dedent(text))
    return p


def summary(tmp_path: Path) -> dict:
    return json.loads((tmp_path / "r.json").read_text())


def by_request(data: dict) -> dict[str, dict]:
    return {t["request_id"]: t for t in data["fleet"]["tasks"] if t["request_id"]}


def history(client: FleetClient, task_id: str) -> list[tuple[str, str | None]]:
    return [(h.state, h.robot_id) for h in client.get(task_id).history]


# ---------------------------------------------------------------------------
# the scenario's tasks and fleet options (pure)
# ---------------------------------------------------------------------------

BASE = {
    "robots": [{"id": "r1", "position_m": [0.0, 0.0, 1.0]}],
    "payloads": [{"id": "box", "mass_kg": 1.0, "radius_m": 0.1, "position_m": [1, 1, 1]}],
    "crew": [{"id": "crew1", "path": [[0.0, -2.0, 0.0, 2.0]]}],
}


def test_scenario_tasks_and_fleet_options_are_parsed_and_checked_by_field():
    scn = scenario_from_table(
        {
            **BASE,
            "world": {"battery_capacity_wh": 2.0},
            "fleet": {"charge_below": 0.2, "charge_to": 0.7, "queueing": True},
            "tasks": [
                {"kind": "goto", "position_m": [1, 0, 1], "attitude_deg": [0, 0, 90], "at_s": 3},
                {"kind": "telepresence", "target_id": "crew1", "duration_s": 5, "tolerance_deg": 9},
            ],
        }
    )
    goto, tele = scn.tasks
    assert (
        goto.at_s == 3.0
        and goto.submit_request_id == "task-0"
        and goto.tolerances()
        == (
            0.05,
            5.0,
        )
    )
    assert goto.body.quat_wxyz == pytest.approx((2**-0.5, 0.0, 0.0, 2**-0.5))
    assert tele.tolerances() == (0.25, 9.0) and tele.body.target_id == "crew1"
    assert scn.fleet.argv() == ["--charge-below", "0.2", "--charge-to", "0.7", "--queueing"]
    # the world's battery figure travels with the robot's vehicle (the agent bids on it)
    assert scn.robots[0].vehicle.extra == {"battery_capacity_wh": 2.0}
    bad = [
        ({"tasks": [{"kind": "fly"}]}, "tasks[0].kind: must be one of"),
        ({"tasks": [{"kind": "goto", "position_m": [1, 2]}]}, "tasks[0].position_m: expected 3"),
        ({"tasks": [{"kind": "hold", "duration_s": "x"}]}, "tasks[0].duration_s: expected a"),
        ({"tasks": [{"kind": "transport", "payload_id": "crate"}]}, "tasks[0].payload_id: unknown"),
        ({"tasks": [{"kind": "hold", "at_s": -1}]}, "tasks[0].at_s: must be >= 0"),
        ({"tasks": [{"kind": "hold", "colour": "red"}]}, "tasks[0].colour: unknown field"),
        ({"fleet": {"charge_to": 0.2}}, "fleet.charge_to: 0.2 must be above charge_below 0.3"),
        ({"fleet": {"charge_below": 2}}, "fleet.charge_below: must be <= 1.0"),
        ({"fleet": {"speed": 1}}, "fleet.speed: unknown field"),
        (
            {"tasks": [{"kind": "hold", "request_id": "a"}, {"kind": "hold", "request_id": "a"}]},
            "tasks[1].request_id: 'a' is tasks[0]'s too",
        ),
        (
            {
                "robots": [{**BASE["robots"][0], "goals": [{"position_m": [0, 0, 2]}]}],
                "tasks": [{"kind": "hold"}],
            },
            "robots[0].goals: a scenario with [[tasks]]",
        ),
    ]
    for extra, message in bad:
        with pytest.raises(ScenarioError) as info:
            scenario_from_table({**BASE, **extra})
        assert str(info.value).startswith(message), (extra, str(info.value))


def test_the_launcher_checks_tasks_against_the_world_before_starting(tmp_path):
    path = write(
        tmp_path,
        """
        [[robots]]
        id = "r1"
        position_m = [0.0, 0.0, 1.0]
        [[tasks]]
        kind = "hold"
        [[tasks]]
        kind = "goto"
        position_m = [9.0, 0.0, 1.0]
        duration_s = 3.0
        """,
    )
    with pytest.raises(ScenarioError) as info:
        check_tasks(scenario_from_table_file(path), path)
    assert str(info.value) == (
        "tasks[1]: duration_s: not used by a goto task; position_m: (9, 0, 1) is outside the "
        "module (-4, -3, -1)..(4, 3, 5) with the robot's 0.25 m envelope"
    )
    out = subprocess.run(
        [sys.executable, "-m", "launch.cli", "run", str(path)],
        cwd=REPO,
        env=child_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and "tasks[1]: duration_s: not used" in out.stderr


def scenario_from_table_file(path: Path):
    from cobot.scenario import load_scenario

    return load_scenario(path)


# ---------------------------------------------------------------------------
# an agent killed while it flies a task
# ---------------------------------------------------------------------------

KILL_AGENT = """
name = "fleet-kill-agent"
duration_s = 120.0
seed = 4
[world]
noise = "paper"
[[robots]]
id = "r1"
position_m = [-2.2, 0.0, 1.5]
[[robots]]
id = "r2"
position_m = [2.5, 0.0, 1.5]
[[tasks]]
at_s = 0.5
request_id = "look-at-panel"
kind = "telepresence"
target_m = [0.0, 0.0, 1.5]
standoff_m = 1.0
duration_s = 15.0
"""


def test_an_agent_killed_mid_task_has_its_task_finished_by_the_other_robot(tmp_path, no_orphans):
    """r1 (nearer) wins the telepresence task and faces the point; its agent is
    SIGKILLed while it holds there. The fleet sees its token go, puts the task back
    and r2 takes it: it faces the point from its own side, 1.0 m away, judged on the
    ground truth at the end."""
    path = write(tmp_path, KILL_AGENT)
    port = net.free_tcp_port()
    endpoint = net.tcp_endpoint(port)
    with cobot_run(tmp_path, path, "--port", str(port), "--json", str(tmp_path / "r.json")) as p:
        s = open_client(endpoint)
        try:
            fc = FleetClient(s, KEYS)
            assert fc.wait_ready(60.0)
            # r1 reached the standoff and tracks (its goal reached for the task)
            got: list[wire.Status] = []
            sub = s.declare_subscriber(
                KEYS.status("r1"),
                net.guarded(lambda k, m: got.append(m), wire.Status, net.DropCounter()),
            )

            def tracking() -> bool:
                assert p.poll() is None, (tmp_path / "run.out").read_text()
                return any(st.goal_state == "reached" and st.task_id for st in got[-5:])

            assert wait_until(tracking, 120.0)
            sub.undeclare()
            tid = got[-1].task_id
            assert fc.get(tid).robot_id == "r1"
            pid = find_child(p.pid, "agent", "r1")
            assert pid is not None, [cmdline(x) for x in descendants(p.pid)]
            os.kill(pid, signal.SIGKILL)
            assert p.wait(180) == 0, (tmp_path / "run.out").read_text()
        finally:
            s.close()
    data = summary(tmp_path)
    (t,) = data["fleet"]["tasks"]
    assert data["ok"] and "agents exited: r1 (-9)" in data["reason"], data["reason"]
    assert (t["state"], t["robot_id"], t["robots"], t["attempts"]) == (
        "done",
        "r2",
        ["r1", "r2"],
        2,
    )
    # r2 ended 1.0 m from the point, its screen axis on it (truth)
    assert t["judged"] and t["position_error_m"] < 0.1 and t["attitude_error_deg"] < 10.0
    robots = {r["robot_id"]: r for r in data["robots"]}
    assert not robots["r1"]["alive_at_end"] and robots["r2"]["alive_at_end"]
    assert leftovers(no_orphans) == []
    fleet_log = (tmp_path / "logs" / "fleet.log").read_text()
    assert "robot r1 vanished (liveliness token gone)" in fleet_log


# ---------------------------------------------------------------------------
# the fleet manager killed mid-run
# ---------------------------------------------------------------------------

KILL_MANAGER = """
name = "fleet-kill-manager"
duration_s = 150.0
seed = 5
[world]
noise = "paper"
[[robots]]
id = "r1"
position_m = [-1.5, -1.0, 1.5]
[[robots]]
id = "r2"
position_m = [1.5, 1.0, 1.5]
"""
GOTOS = [
    (0.5, "a", [-1.5, 1.0, 1.5]),
    (0.5, "b", [1.5, -1.0, 2.0]),
    (2.0, "c", [-0.5, -1.5, 2.5]),
    (6.0, "d", [0.5, 1.5, 1.0]),
    (9.0, "e", [-1.0, 0.0, 3.0]),
    (12.0, "f", [1.0, 0.0, 1.5]),
]


def test_a_manager_killed_mid_run_is_restarted_and_no_task_is_lost_or_made_twice(
    tmp_path, no_orphans
):
    """The manager is SIGKILLed while tasks are in flight and others are still to
    be submitted; the launcher starts it again on the same ledger and submits the
    rest (same request ids: a submit that was committed before the kill is not made
    again). Every scenario task is there once and done; the task in flight when it
    died carried on with its robot (one assignment)."""
    text = KILL_MANAGER + "".join(
        f'[[tasks]]\nat_s = {at}\nrequest_id = "{rid}"\nkind = "goto"\nposition_m = {pos}\n'
        for at, rid, pos in GOTOS
    )
    path = write(tmp_path, text)
    port = net.free_tcp_port()
    with cobot_run(tmp_path, path, "--port", str(port), "--json", str(tmp_path / "r.json")) as p:
        s = open_client(net.tcp_endpoint(port))
        try:
            fc = FleetClient(s, KEYS)
            assert fc.wait_ready(60.0)

            def some_active() -> list[wire.FleetTask]:
                assert p.poll() is None, (tmp_path / "run.out").read_text()
                try:
                    return [t for t in fc.list() if t.state == "active"]
                except net.NoReplyError:
                    return []

            flying = wait_until(some_active, 120.0)
            assert flying
            before = {t.request_id: t.task_id for t in fc.list()}
            assert len(before) < len(GOTOS)  # some are still to come
            pid = find_child(p.pid, "fleet", "--db")
            os.kill(pid, signal.SIGKILL)
            assert p.wait(180) == 0, (tmp_path / "run.out").read_text()
        finally:
            s.close()
    data = summary(tmp_path)
    assert data["ok"], data["reason"]
    assert data["fleet"]["manager_restarts"] == 1
    tasks = by_request(data)
    assert sorted(tasks) == sorted(r for _, r, _ in GOTOS)  # each once, none lost
    ids = [t["task_id"] for t in data["fleet"]["tasks"]]
    assert len(ids) == len(set(ids)) == len(GOTOS)
    for rid, tid in before.items():
        assert tasks[rid]["task_id"] == tid  # the same task after the restart
    for t in data["fleet"]["tasks"]:
        assert t["state"] == "done" and t["judged"], t
    for t in flying:  # in flight when it died: carried on by the same robot
        r = next(x for x in data["fleet"]["tasks"] if x["task_id"] == t.task_id)
        assert r["attempts"] == 1 and r["robots"] == [t.robot_id], r
    logs = sorted(f.name for f in (tmp_path / "logs").glob("fleet*.log"))
    assert logs == ["fleet-1.log", "fleet.log"]
    assert "resumed" in (tmp_path / "logs" / "fleet-1.log").read_text()
    assert leftovers(no_orphans) == []


# ---------------------------------------------------------------------------
# a running fleet: request ids, invalid tasks, examples/dispatch.py, Ctrl-C
# ---------------------------------------------------------------------------


def test_a_running_fleet_takes_idempotent_submits_refuses_bad_tasks_and_serves_dispatch(
    tmp_path, no_orphans
):
    port = net.free_tcp_port()
    endpoint = net.tcp_endpoint(port)
    scenario = REPO / "examples" / "transport.toml"
    with cobot_run(
        tmp_path, scenario, "--keep-alive", "--port", str(port), "--json", str(tmp_path / "r.json")
    ) as p:
        s = open_client(endpoint)
        try:
            fc = FleetClient(s, KEYS)
            assert fc.wait_ready(60.0)
            # the scenario's own task is there (request id from the file)
            assert wait_until(lambda: any(t.request_id == "shelf-box1" for t in fc.list()), 60)
            n0 = len(fc.list())
            hold = {"kind": "hold", "duration_s": 1.0}
            ids = {fc.submit(hold, request_id="op-7") for _ in range(4)}
            again = FleetClient(s, KEYS).submit(hold, request_id="op-7")  # another client too
            assert len(ids) == 1 and again in ids
            assert len(fc.list()) == n0 + 1
            with pytest.raises(TaskRejected) as info:
                fc.submit({"kind": "goto", "position_m": [0, 0, 1]}, request_id="op-7")
            assert "request_id: 'op-7' was used for task" in str(info.value)
            cases = [
                ({"kind": "fly"}, ["kind"]),
                ({"kind": "goto", "position_m": [0.0, 0.0, 9.0]}, ["position_m"]),
                ({"kind": "hold", "duration_s": -3.0}, ["duration_s"]),
                (
                    {"kind": "transport", "payload_id": "crate", "destination_m": [9, 0, 0]},
                    ["payload_id", "destination_m"],
                ),
                ({"kind": "telepresence", "target_id": "ghost"}, ["target_id", "duration_s"]),
                ({"kind": "goto", "position_m": [0, 0, 1], "robot_id": "r9"}, ["robot_id"]),
            ]
            for task, fields in cases:
                with pytest.raises(TaskRejected) as info:
                    fc.submit(task)
                assert [e.split(":")[0] for e in info.value.errors] == fields, info.value.errors
            assert len(fc.list()) == n0 + 1  # nothing stored
            out = subprocess.run(
                [sys.executable, "examples/dispatch.py", "--connect", endpoint, "--run-id", "e2e"],
                cwd=REPO,
                env=child_env(),
                capture_output=True,
                text=True,
                timeout=180,
            )
            assert out.returncode == 0, out.stdout + out.stderr
            done = [ln for ln in out.stdout.splitlines() if " done " in ln and "robot cobot1" in ln]
            assert len(done) == 4, out.stdout
            assert "-> assigned on cobot1" in out.stdout
            assert p.poll() is None  # still serving
        finally:
            s.close()
        p.send_signal(signal.SIGINT)  # Ctrl-C: the run ends with its summary
        code = p.wait(60)
    text = (tmp_path / "run.out").read_text()
    assert "cobot run: fleet running: --connect " + endpoint in text
    data = summary(tmp_path)
    assert code == 0 and data["ok"], (code, text)
    assert "stopped (Ctrl-C)" in data["reason"]
    reqs = by_request(data)
    assert {"shelf-box1", "op-7", "e2e-0", "e2e-1", "e2e-2", "e2e-3"} <= set(reqs)
    assert reqs["shelf-box1"]["judged"] and reqs["shelf-box1"]["position_error_m"] < 0.1
    assert len(data["fleet"]["tasks"]) == 6
    assert leftovers(no_orphans) == []
    assert_clean_logs(tmp_path / "logs")


# ---------------------------------------------------------------------------
# batteries: no task to a robot that cannot finish it
# ---------------------------------------------------------------------------

LOW_BATTERY = """
name = "fleet-battery"
duration_s = 80.0
seed = 6
[world]
noise = "none"
battery_capacity_wh = 0.3    # 1080 J: 20 s of telepresence with its approach, x 1.25, is 38 %
[fleet]
charge_below = 0.05          # the low robot is bid on (no dock to send it to anyway)
[[robots]]
id = "near"
position_m = [-1.5, 0.0, 1.5]
initial_soc = 0.5
[[robots]]
id = "far"
position_m = [2.5, 0.0, 1.5]
[[tasks]]
at_s = 0.5
request_id = "long-call"
kind = "telepresence"
target_m = [0.0, 0.0, 1.5]
standoff_m = 1.0
duration_s = 20.0
[[tasks]]
at_s = 1.0
request_id = "short-hop"
kind = "goto"
robot_id = "near"
position_m = [-1.5, 0.0, 2.0]
"""


def test_no_task_is_assigned_to_a_robot_that_cannot_finish_it_on_its_battery(tmp_path, no_orphans):
    """'near' is nearer but at 50 % of 1080 J: 20 s of telepresence would leave it
    under the 15 % reserve, so it declines and 'far' (full) takes the task; a short
    hop 'near' can afford is done by it. Neither battery runs empty (the sim's
    battery_empty event never comes)."""
    path = write(tmp_path, LOW_BATTERY)
    with cobot_run(tmp_path, path, "--json", str(tmp_path / "r.json")) as p:
        assert p.wait(200) == 0, (tmp_path / "run.out").read_text()
    data = summary(tmp_path)
    assert data["ok"], data["reason"]
    tasks = by_request(data)
    assert tasks["long-call"]["robot_id"] == "far" and tasks["long-call"]["robots"] == ["far"]
    assert tasks["short-hop"]["robot_id"] == "near"
    fleet_log = (tmp_path / "logs" / "fleet.log").read_text()
    # declined on its battery: below the 50 % it started at (its avionics drain it while
    # it waits; how long depends on when the auction ran), above the reserve
    m = re.search(r"near: declined: bid: battery: soc (0\.\d+) cannot cover", fleet_log)
    assert m is not None and 0.15 < float(m.group(1)) < 0.5, fleet_log[-2000:]
    assert not [e for e in data["events"] if e["kind"] == "battery_empty"]
    socs = data["fleet"]["socs"]
    # 'far' used about 20 s x 12 W of avionics plus the flight: above the reserve still
    assert 0.15 < socs["far"][1] < 0.8 and socs["near"][1] > 0.0
    assert leftovers(no_orphans) == []
