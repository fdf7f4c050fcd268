"""A killed robot's hulk, recovered (issue 17), with real processes (``cobot run``:
router, lockstep sim, a dock station, three agents, the fleet manager, over real
Zenoh).

r1 flies a slow goto (8 cm/s) and its agent is SIGKILLed while it coasts: its
body drifts on with its motors off. The fleet puts the goto back (another robot
flies it) and recovers the hulk with a task of its own: a live robot matches the
hulk's drift, docks to it, tows it onto the dock by its free port and lets go;
the hulk charges there (its battery rises, on the world's truth). An agent
started again for r1 comes up on the dock (charging); charged, the fleet undocks
it, and later tasks are done.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess

import pytest
from cobot_procs import wait_until
from conftest import cmdline, descendants, find_child, leftovers
from test_e2e_runtime import cobot_run, open_client
from test_fleet_e2e import write

from cobot import net, wire
from fleet.client import FleetClient

# slow: the goto it kills r1 in may end first when the machine is loaded (seen in CI); issue 17 open
pytestmark = [pytest.mark.timeout(600), pytest.mark.slow]
KEYS = wire.Keys()
DRIFT_M_S = 0.08

SCENARIO = f"""
name = "fleet-hulk"
duration_s = 900.0
seed = 5
[world]
control_period_s = 0.02
battery_capacity_wh = 4.0
max_charge_w = 150.0
[fleet]
charge_to = 0.6
[[docks]]
id = "dock1"
port_position_m = [1.0, -2.0, -0.70]
port_axis = [0.0, 0.0, 1.0]
rated_power_w = 200.0
[[robots]]
id = "r1"
position_m = [-2.6, -1.0, 0.3]
initial_soc = 0.5
[[robots]]
id = "r2"
position_m = [-1.0, 1.8, 1.5]
[[robots]]
id = "r3"
position_m = [2.5, 1.2, 1.5]
[[tasks]]
at_s = 0.5
request_id = "slow-goto"
kind = "goto"
position_m = [-0.4, -1.0, 0.3]
max_speed_m_s = {DRIFT_M_S}
"""


def describe(s, body_id: str | None = None) -> wire.WorldReply:
    req = wire.WorldRequest(op="describe", body_id=body_id)
    return net.request(s, KEYS.world(), req, wire.WorldReply, 5.0)


def body(reply: wire.WorldReply, body_id: str) -> wire.BodyInfo:
    return next(b for b in reply.bodies if b.body_id == body_id)


def linked(reply: wire.WorldReply, a: str, b: str) -> bool:
    return any({x.body_a, x.body_b} == {a, b} for x in reply.links)


def test_a_killed_robots_hulk_is_towed_to_a_dock_charges_and_later_tasks_are_done(
    tmp_path, no_orphans
):
    path = write(tmp_path, SCENARIO)
    port = net.free_tcp_port()
    endpoint = net.tcp_endpoint(port)
    agent_out = open(tmp_path / "agent-r1-again.log", "wb")  # noqa: SIM115 - closed below
    again: subprocess.Popen[bytes] | None = None
    args = ("--port", str(port), "--keep-alive", "--json", str(tmp_path / "r.json"))
    with cobot_run(tmp_path, path, *args) as p:
        s = open_client(endpoint)
        try:
            fc = FleetClient(s, KEYS)
            assert fc.wait_ready(90.0)

            events: list[wire.Event] = []
            ev_sub = s.declare_subscriber(
                KEYS.events(),
                net.guarded(lambda k, m: events.append(m), wire.Event, net.DropCounter()),
            )

            def running() -> None:
                assert p.poll() is None, (tmp_path / "run.out").read_text()

            # r1 (the nearest) flies the slow goto; killed while it coasts along +x
            def coasting() -> bool:
                running()
                try:  # the sim may still be starting (the fleet is ready without it)
                    r1 = body(describe(s, "r1"), "r1")
                except net.NoReplyError:
                    return False
                v = r1.velocity_m_s or (0.0, 0.0, 0.0)
                return r1.position_m[0] > -2.0 and v[0] > 0.9 * DRIFT_M_S

            assert wait_until(coasting, 240.0)
            (goto,) = fc.list(kind="goto")
            assert goto.robot_id == "r1" and goto.state == "active", goto
            pid = find_child(p.pid, "agent", "r1")
            assert pid is not None, [cmdline(x) for x in descendants(p.pid)]
            argv = cmdline(pid)
            os.kill(pid, signal.SIGKILL)
            t_kill = describe(s)
            hulk0 = body(t_kill, "r1")
            print(f"r1 killed at {t_kill.time_s:.2f} s sim, drifting {hulk0.velocity_m_s} m/s")

            # the fleet recovers the hulk with a task of its own
            def recovery() -> list[wire.FleetTask]:
                running()
                return fc.list(kind="recover")

            assert wait_until(lambda: bool(recovery()), 60.0)
            (rec,) = recovery()
            assert rec.source == "recovery" and rec.body.target_id == "r1", rec
            rec = fc.wait(rec.task_id, timeout_s=420.0)
            assert rec.state == "done", (rec, fc.get(rec.task_id).history)
            tower = rec.robot_id
            assert tower in ("r2", "r3")
            w = describe(s)
            print(f"recovered by {tower} at {w.time_s:.2f} s sim: {rec.reason}")
            # on the world's truth: the hulk on the dock, the tower free of both
            assert linked(w, "r1", "dock1"), w.links
            assert not linked(w, tower, "r1") and not linked(w, tower, "dock1"), w.links
            # the hulk drifted at 8 cm/s; the tower met it at its 5 cm/s approach speed
            # *relative* to it (unmatched: sqrt(0.05^2 + 0.08^2) = 0.094 m/s)
            ev_sub.undeclare()
            coupled = {frozenset(e.bodies): e for e in events if e.kind == "coupled"}
            grab, onto = coupled[frozenset(("r1", tower))], coupled[frozenset(("r1", "dock1"))]
            drift = math.hypot(*(hulk0.velocity_m_s or (0.0, 0.0, 0.0)))
            speed = float(grab.detail["relative_speed_m_s"])
            print(
                f"hulk drift {drift:.3f} m/s; {tower} coupled to it at {grab.time_s:.1f} s sim, "
                f"{speed:.3f} m/s relative; r1 onto dock1 at {onto.time_s:.1f} s sim, "
                f"{float(onto.detail['relative_speed_m_s']):.3f} m/s"
            )
            assert drift > 0.9 * DRIFT_M_S and speed < 0.06
            assert onto.detail["anchored"] and grab.time_s < onto.time_s
            # it charges: the world's battery of r1 rises
            soc0, t0 = body(w, "r1").battery_soc, w.time_s
            assert wait_until(lambda: describe(s).time_s > t0 + 3.0, 60.0)
            w1 = describe(s)
            soc1 = body(w1, "r1").battery_soc
            print(f"r1 on dock1: soc {soc0:.4f} -> {soc1:.4f} over {w1.time_s - t0:.1f} s sim")
            assert soc1 > soc0 + 0.01, (soc0, soc1)

            # r1's agent again (as the launcher started it): it comes up on the dock
            statuses: list[wire.Status] = []
            sub = s.declare_subscriber(
                KEYS.status("r1"),
                net.guarded(lambda k, m: statuses.append(m), wire.Status, net.DropCounter()),
            )
            again = subprocess.Popen(argv, stdout=agent_out, stderr=subprocess.STDOUT)
            assert wait_until(
                lambda: any(st.mode in ("charging", "docked") for st in statuses[-5:]), 120.0
            ), [(st.mode, st.stack_role) for st in statuses[-5:]]
            sub.undeclare()
            last = statuses[-1]
            print(
                f"r1's agent again: mode {last.mode}, stack {last.stack_id}, soc {last.battery_soc}"
            )
            assert last.stack_id == "stack-dock1" and last.battery_soc is not None
            assert last.battery_soc > soc0

            # charged to the fleet's charge_to, the recovery undocks it: it rejoins
            def undocked() -> list[wire.FleetTask]:
                running()
                return [t for t in fc.list(kind="undock") if t.state == "done"]

            assert wait_until(undocked, 180.0), fc.list(kind="undock")
            (u,) = undocked()
            assert u.robot_id == "r1" and u.source == "recovery", u
            w2 = describe(s)
            assert not linked(w2, "r1", "dock1"), w2.links
            print(f"r1 undocked at {w2.time_s:.1f} s sim, soc {body(w2, 'r1').battery_soc:.3f}")

            # later tasks are done; and the goto r1 had, put back, by another robot
            later = [
                fc.submit(wire.FleetTaskBody(kind="goto", position_m=(-2.0, 1.5, 1.5))),
                fc.submit(wire.FleetTaskBody(kind="goto", position_m=(2.0, 1.0, 1.0))),
            ]
            for tid in later:
                t = fc.wait(tid, timeout_s=180.0)
                assert t.state == "done", (t, fc.get(tid).history)
            g = fc.wait(goto.task_id, timeout_s=240.0)
            assert g.state == "done" and g.robot_id != "r1" and g.attempts == 2, g
            tasks = fc.list()
            print("tasks:", [(t.task_id, t.kind, t.state, t.robot_id) for t in tasks])
            assert all(t.state == "done" for t in tasks), tasks
            p.send_signal(signal.SIGTERM)
            p.wait(90)
        finally:
            if p.poll() is None:  # (a failure: stopped as Ctrl-C would, children with it)
                p.send_signal(signal.SIGTERM)
                p.wait(90)
            if again is not None and again.poll() is None:
                again.terminate()
                again.wait(30)
            agent_out.close()
            s.close()
    text = (tmp_path / "logs" / "fleet.log").read_text()
    assert "robot r1 is a hulk (liveliness token gone)" in text
    assert leftovers(no_orphans) == []
