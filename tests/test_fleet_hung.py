"""A hung agent with real processes (``cobot run``: router, lockstep sim, two agents,
the fleet manager, over real Zenoh): r1 flies a telepresence task and is SIGSTOPped.
The fleet counts it gone (its status falls ``lost_after_s`` behind, its token goes
with the 3 s lease the launcher gives every process), puts the task back, and r2
takes it; the world steps on meanwhile. SIGCONT: r1 answers again, is told to drop
the task and rejoins; r2 finishes the task (judged on the ground truth)."""

from __future__ import annotations

import os
import signal
import threading
import time

import pytest
from cobot_procs import wait_until
from conftest import cmdline, descendants, find_child, leftovers
from test_e2e_runtime import cobot_run, open_client
from test_fleet_e2e import KILL_AGENT, summary, write

from cobot import net, wire
from fleet.client import FleetClient

pytestmark = pytest.mark.timeout(300)
KEYS = wire.Keys()
STOPPED_WALL_S = 3.0  # how long r1 stays stopped once its task went to r2 (wall)
RUNNING_WALL_S = 5.0  # the window of the world's rate before the stop (wall)


class ClockRate:
    """Counts the sim's ``Clock`` ticks (a thread-safe tally, read as (wall s, tick))."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.tick = -1

    def on_clock(self, _key: str, c: wire.Clock) -> None:
        with self.lock:
            self.tick = max(self.tick, c.tick)

    def read(self) -> tuple[float, int]:
        with self.lock:
            return time.monotonic(), self.tick


def test_a_stopped_agents_task_goes_to_another_and_it_drops_it_when_continued(tmp_path, no_orphans):
    # the task lasts long enough that r2 still flies it when r1 comes back (the world runs
    # several times real time while the test waits in wall time), and the run is long
    # enough for r2 to finish it whenever the stop came; it ends when the task is done
    scenario = KILL_AGENT.replace("duration_s = 120.0", "duration_s = 600.0")
    path = write(tmp_path, scenario.replace("duration_s = 15.0", "duration_s = 60.0"))
    port = net.free_tcp_port()
    endpoint = net.tcp_endpoint(port)
    with cobot_run(tmp_path, path, "--port", str(port), "--json", str(tmp_path / "r.json")) as p:
        s = open_client(endpoint)
        try:
            fc = FleetClient(s, KEYS)
            assert fc.wait_ready(60.0)
            rate = ClockRate()
            drops = net.DropCounter()
            subs = [
                s.declare_subscriber(KEYS.clock(), net.guarded(rate.on_clock, wire.Clock, drops))
            ]
            got: list[wire.Status] = []
            subs.append(
                s.declare_subscriber(
                    KEYS.status("r1"), net.guarded(lambda k, m: got.append(m), wire.Status, drops)
                )
            )

            def tracking() -> bool:
                assert p.poll() is None, (tmp_path / "run.out").read_text()
                return any(st.goal_state == "reached" and st.task_id for st in got[-5:])

            assert wait_until(tracking, 150.0)
            tid = got[-1].task_id
            assert fc.get(tid).robot_id == "r1"
            pid = find_child(p.pid, "agent", "r1")
            assert pid is not None, [cmdline(x) for x in descendants(p.pid)]
            # the world's rate with everyone answering, over as long as the stop lasts
            w0, k0 = rate.read()
            time.sleep(RUNNING_WALL_S)
            w1, k1 = rate.read()
            os.kill(pid, signal.SIGSTOP)
            try:
                assert wait_until(lambda: fc.get(tid).robot_id == "r2", 60.0), fc.get(tid)
                time.sleep(STOPPED_WALL_S)
                w2, k2 = rate.read()
            finally:
                os.kill(pid, signal.SIGCONT)
            running = (k1 - k0) / (w1 - w0)
            stopped = (k2 - k1) / (w2 - w1)
            print(
                f"world rate: {running:.1f} ticks/s running, {stopped:.1f} while r1 was "
                f"stopped ({w2 - w1:.1f} s)"
            )
            # r2 still flies it: r1 comes back to a task that is no longer its own
            assert fc.get(tid).state == "active", fc.get(tid)
            assert stopped > 0.3 * running, (running, stopped)
            fleet_log = tmp_path / "logs" / "fleet.log"
            assert wait_until(lambda: f"robot r1 told to drop {tid}" in fleet_log.read_text(), 60.0)
            for sub in subs:
                sub.undeclare()
            assert p.wait(240) == 0, (tmp_path / "run.out").read_text()
        finally:
            s.close()
    data = summary(tmp_path)
    (t,) = data["fleet"]["tasks"]
    assert data["ok"], data["reason"]
    assert (t["state"], t["robot_id"], t["robots"], t["attempts"]) == (
        "done",
        "r2",
        ["r1", "r2"],
        2,
    )
    assert t["judged"] and t["position_error_m"] < 0.1 and t["attitude_error_deg"] < 10.0
    robots = {r["robot_id"]: r for r in data["robots"]}
    assert robots["r1"]["alive_at_end"] and robots["r2"]["alive_at_end"]  # r1 rejoined
    text = (tmp_path / "logs" / "fleet.log").read_text()
    assert "robot r1 vanished (" in text
    assert f"robot r1 told to drop {tid}: ok" in text
    assert leftovers(no_orphans) == []
