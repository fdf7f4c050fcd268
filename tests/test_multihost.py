"""The secure fleet across hosts, and a partition, with real processes.

Four hosts are network namespaces the test builds (:mod:`netns`: a bridge in its
own namespace, one veth per host, addresses 10.231.0.1-4 on those veths only):
``hub`` runs the router (authentication, ACL), the lockstep sim and the fleet
manager; ``a1`` and ``a2`` one agent each; ``dk`` the dock station and the
observer. Every process has its role's config from ``cobot secure init`` (lease
1 s) and the fleet a status staleness of 2 s.

1. A goto for r1 is done across the hosts (the run works, secure, over veths).
2. A goto that r2 wins; once r2 flies it, a2's link goes down for 5 s. r2's token
   goes with the lease: the fleet puts the task back and r1 gets it while the link
   is still down; the sim flew r2 with its motors off (no sensors reach its agent,
   none of its commands reach the sim). When the link returns r2 rejoins, is told
   to drop the task, and r1 finishes it: every task is done exactly once, r1 on the
   task's target on the ground truth.

Skipped, saying why, without root or ``ip netns``. Every wait is bounded.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from cobot_procs import REPO, child_env, cobot_argv
from netns import Hosts, why_not

from launch.secure import SecureSet, init_dir

_WHY = why_not()
pytestmark = [
    pytest.mark.skipif(_WHY is not None, reason=f"multi-host test: {_WHY}"),
    pytest.mark.timeout(600),
]

PORT = 7447  # a fresh namespace: nothing else listens there
PARTITION_S = 5.0
TARGET = (3.0, -2.0, 1.0)

SCENARIO = """
    name = "multihost"
    duration_s = 900
    [world]
    control_period_s = 0.02
    [[robots]]
    id = "r1"
    position_m = [0.0, 0.5, 1.0]
    [[robots]]
    id = "r2"
    position_m = [0.0, -2.0, 1.0]
    [[docks]]
    id = "d1"
    port_position_m = [-3.0, 2.0, -0.7]
    port_axis = [0.0, 0.0, 1.0]
"""

DESCRIBE = """
import json, sys
from cobot import net, wire
with net.open_session(net.NetConfig(config_file=sys.argv[2])) as s:
    r = net.request(s, wire.Keys().world(), wire.WorldRequest(op="describe"), wire.WorldReply, 5.0)
    print(json.dumps({"stats": json.loads(r.reason), "time_s": r.time_s,
                      "bodies": {b.body_id: list(b.position_m) for b in r.bodies}}))
"""


class Net:
    """The hosts, the secure configs and the processes started in them."""

    def __init__(self, hosts: Hosts, sec: SecureSet, tmp: Path, scenario: Path) -> None:
        self.hosts, self.sec, self.tmp, self.scenario = hosts, sec, tmp, scenario
        self.procs: dict[str, subprocess.Popen[str]] = {}

    def start(self, name: str, host: str, role: str, *args: str) -> subprocess.Popen[str]:
        log = open(self.tmp / f"{name}.log", "w")  # noqa: SIM115 - the child holds it
        argv = cobot_argv(*args, "--zenoh-config", str(self.sec.config(role)))
        p = subprocess.Popen(
            self.hosts.exec(host, argv),
            cwd=REPO,
            env=child_env(),
            stdout=log,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.procs[name] = p
        return p

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")

    def wait_line(self, name: str, text: str, timeout_s: float = 180.0) -> None:
        deadline = time.monotonic() + timeout_s
        while text not in self.log(name):
            p = self.procs[name]
            if p.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"{name}: no {text!r} (exit {p.poll()}):\n{self.log(name)[-3000:]}")
            time.sleep(0.1)

    def hub(self, role: str, *args: str, timeout_s: float = 60.0) -> str:
        """A short command in the hub host with ``role``'s config; its stdout."""
        argv = [*args, "--zenoh-config", str(self.sec.config(role))]
        res = subprocess.run(
            self.hosts.exec("hub", argv),
            cwd=REPO,
            env=child_env(),
            capture_output=True,
            text=True,
            timeout=timeout_s,
        )
        assert res.returncode == 0, (args, res.stderr[-2000:])
        return res.stdout

    def task(self, *args: str) -> object:
        return json.loads(self.hub("operator", *cobot_argv("task", *args, "--json-out")))

    def describe(self) -> dict:
        out = self.hub("admin", sys.executable, "-c", DESCRIBE).strip().splitlines()[-1]
        return json.loads(out)

    def stop_all(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs.values():
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(10)


@pytest.fixture
def fleet_net(tmp_path) -> Iterator[Net]:
    scn = tmp_path / "scenario.toml"
    scn.write_text(textwrap.dedent(SCENARIO))
    with Hosts(["hub", "a1", "a2", "dk"]) as hosts:
        ep = f"tcp/{hosts.address('hub')}:{PORT}"
        sec = init_dir(tmp_path / "sec", scn, connect=[ep], lease_ms=1000)
        n = Net(hosts, sec, tmp_path, scn)
        try:
            world = str(scn)
            n.start("router", "hub", "router", "router")
            n.wait_line("router", "cobot router: ready")
            n.start("sim", "hub", "sim", "sim", "--world", world, "--step-timeout-ms", "300")
            n.start("dock", "dk", "dock-d1", "dock", "--id", "d1", "--world", world)
            db = str(tmp_path / "fleet.db")
            fleet = ("fleet", "--world", world, "--db", db, "--reconcile-grace-s", "0")
            n.start("fleet", "hub", "fleet", *fleet, "--status-stale-s", "2")
            n.wait_line("fleet", "cobot fleet: ready")
            for rid, host in (("r1", "a1"), ("r2", "a2")):
                n.start(f"agent-{rid}", host, f"agent-{rid}", "agent", "--id", rid)
            n.start("observer", "dk", "observer", "observe", "--save", str(tmp_path / "o.rrd"))
            for rid in ("r1", "r2"):
                n.wait_line(f"agent-{rid}", f"cobot agent {rid}: ready")
            yield n
        finally:
            n.stop_all()


def _wait_task(n: Net, tid: str, pred, what: str, timeout_s: float) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        t = n.task("get", tid)
        if pred(t):
            return t
        if time.monotonic() > deadline:
            pytest.fail(f"{tid}: {what} not within {timeout_s} s: {t}\n{n.log('fleet')[-3000:]}")
        time.sleep(0.5)


#: sim seconds r1 may take for the re-auctioned goto: 3.6 m at 0.1 m/s is 36 s;
#: four times that for the safety filter's detours round r2
R1_BOUND_S = 150.0


def _wait_sim(n: Net, tid: str, since_s: float) -> dict:
    """Wait for ``tid`` to end, bounded in sim time (the physics) and in wall time (a
    loaded machine runs the lockstep sim slowly: the wall bound is generous)."""
    deadline = time.monotonic() + 420.0
    for i in range(10_000):
        t = n.task("get", tid)
        if t["state"] in ("done", "failed", "cancelled"):
            return t
        if i % 5 == 4:
            w = n.describe()  # bodies too, to say where they got stuck
            assert w["time_s"] - since_s < R1_BOUND_S, (w, t, n.log("fleet")[-3000:])
        assert time.monotonic() < deadline, (t, n.log("fleet")[-3000:])
        time.sleep(1.0)
    pytest.fail(f"{tid} did not end")


def test_secure_fleet_across_hosts_survives_a_partition(fleet_net):
    n = fleet_net
    # 1. across the hosts
    t0 = n.task("submit", "goto", "--robot", "r1", "--position=0,0,1", "--max-speed", "0.3")
    _wait_task(n, t0["task_id"], lambda t: t["state"] == "done", "done", 120)
    # 2. r2 wins a slow goto (3.0 m from it, 3.6 m from r1), then its host drops off
    pos = ",".join(str(x) for x in TARGET)
    t1 = n.task("submit", "goto", f"--position={pos}", "--max-speed", "0.1")["task_id"]
    _wait_task(n, t1, lambda t: t["robot_id"] == "r2" and t["state"] == "active", "r2", 60)
    n.hosts.link("a2", up=False)
    time.sleep(PARTITION_S)
    # still partitioned: the fleet has moved on (under load the re-auction may take a
    # little longer than the 5 s: the link stays down until it has, bounded)
    deadline = time.monotonic() + 60.0
    during = n.task("get", t1)
    while during["robot_id"] != "r1" and time.monotonic() < deadline:
        time.sleep(0.5)
        during = n.task("get", t1)
    n.hosts.link("a2", up=True)
    hist = [(h["state"], h["robot_id"], h["reason"]) for h in during["history"]]
    back = [h for h in hist if h[0] == "queued" and "r2 vanished" in h[2]]
    assert back, hist
    assert during["robot_id"] == "r1" and during["state"] in ("assigned", "active"), during
    # r2 rejoins and is told to drop the task (bounded wait on the fleet's log)
    deadline = time.monotonic() + 60
    while f"robot r2 told to drop {t1}: ok" not in n.log("fleet"):
        assert time.monotonic() < deadline, n.log("fleet")[-3000:]
        time.sleep(0.5)
    done = _wait_sim(n, t1, during["history"][-1]["sim_time_s"])
    assert done["state"] == "done" and done["robot_id"] == "r1", done
    # every task done once
    tasks = n.task("list")
    assert sorted(t["task_id"] for t in tasks) == sorted([t0["task_id"], t1])
    for t in tasks:
        full = n.task("get", t["task_id"])
        assert [h["state"] for h in full["history"]].count("done") == 1, full
    world = n.describe()
    r1 = world["bodies"]["r1"]
    assert max(abs(a - b) for a, b in zip(r1, TARGET, strict=True)) < 0.05, r1
    # the sim flew r2 with its motors off while its agent was cut off, and r2 is back
    assert world["stats"]["timed_out_ticks"].get("r2", 0) > 0, world["stats"]
    robots = {r["robot_id"]: r for r in n.task("robots")}
    assert robots["r2"]["present"], robots
    # the dock station and the observer heard the sim from their host
    n.stop_all()
    assert '"clocks": 0' not in n.log("dock") and "stopped" in n.log("dock"), n.log("dock")
    assert (n.tmp / "o.rrd").stat().st_size > 10_000
