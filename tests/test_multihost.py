"""The secure fleet across hosts, and a partition, with real processes.

Four hosts are network namespaces the test builds (:mod:`netns`: a bridge in its
own namespace, one veth per host, addresses 10.231.0.1-4 on those veths only):
``hub`` runs the router (authentication, ACL), the lockstep sim and the fleet
manager; ``a1`` and ``a2`` one agent each; ``dk`` the dock station and the
observer. Every process has its role's config from ``cobot secure init`` (lease
2 s) and the fleet a status staleness of 2 s and the baseline policy (no parking).

Robust at load (three clean-clone runs at load 10-30 failed on wall-clock bounds):
every host's ready line and the fleet's token before the first query; one operator
session for the whole test (tests/multihost_operator.py) that asks again when the
fleet does not answer; every wait bounded in count and, generously, in wall time;
the assertions are on values (states, histories, the ground truth) and sim time.

1. A goto for r1 is done across the hosts (the run works, secure, over veths).
2. A goto that r2 wins; once r2 flies it, a2's link goes down for 5 s. r2's token
   goes with the lease: the fleet puts the task back and r1 gets it while the link
   is still down; the sim flew r2 with its motors off (no sensors reach its agent,
   none of its commands reach the sim). When the link returns r2 rejoins, is told
   to drop the task, and r1 finishes it: every task is done exactly once, its robot
   on the task's target on the ground truth.

Skipped, saying why, without root or ``ip netns``. Every wait is bounded.
"""

from __future__ import annotations

import json
import queue
import signal
import subprocess
import sys
import textwrap
import threading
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
    pytest.mark.timeout(1200),  # the whole test; each wait inside has its own bound
    # Out of the 10-minute suite (`pytest -m slow tests/test_multihost.py`): four hosts and a
    # partition take 140-190 s of one worker at load 30-78 (it passes there now, waiting on
    # values, not on wall-clock bounds), a third of the suite's budget on 2 cores for one
    # test; run it before changing the wire, the roles or the fleet's presence handling.
    pytest.mark.slow,
]

PORT = 7447  # a fresh namespace: nothing else listens there
#: the Zenoh lease of every role: 1 s flapped the healthy agents' links at load 30
LEASE_MS = 2000
PARTITION_S = 5.0
TARGET = (3.0, -2.0, 1.0)
AWAY = (-1.0, -2.0, 1.0)  # where r2 goes once back: off r1's way to the target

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

OPERATOR = str(REPO / "tests" / "multihost_operator.py")
#: wall-clock bounds: generous (a loaded 2-core machine runs the lockstep sim at a
#: fraction of real time); every wait is also bounded in count
READY_S = 300.0
ASK_S = 200.0  # more than the operator's own 150 s of asking again


class Net:
    """The hosts, the secure configs and the processes started in them."""

    def __init__(self, hosts: Hosts, sec: SecureSet, tmp: Path, scenario: Path) -> None:
        self.hosts, self.sec, self.tmp, self.scenario = hosts, sec, tmp, scenario
        self.procs: dict[str, subprocess.Popen[str]] = {}
        self._op: subprocess.Popen[str] | None = None
        self._replies: queue.Queue[str] = queue.Queue()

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

    def wait_line(self, name: str, text: str, timeout_s: float = READY_S) -> None:
        deadline = time.monotonic() + timeout_s
        for _ in range(int(timeout_s / 0.1) + 1):
            if text in self.log(name):
                return
            p = self.procs[name]
            if p.poll() is not None or time.monotonic() > deadline:
                break
            time.sleep(0.1)
        pytest.fail(f"{name}: no {text!r} (exit {p.poll()}):\n{self.log(name)[-3000:]}")

    def start_operator(self) -> None:
        """The operator, connected once for the whole test (tests/multihost_operator.py)."""
        argv = [sys.executable, OPERATOR, str(self.sec.config("operator"))]
        argv += [str(self.sec.config("admin")), str(READY_S)]
        self._op = subprocess.Popen(
            self.hosts.exec("hub", argv),
            cwd=REPO,
            env=child_env(),
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        out = self._op.stdout
        assert out is not None
        threading.Thread(target=lambda: [self._replies.put(ln) for ln in out], daemon=True).start()
        line = self._next(READY_S)
        assert line.strip() == "operator: ready", (line, self.log("fleet")[-3000:])

    def _next(self, timeout_s: float) -> str:
        try:
            return self._replies.get(timeout=timeout_s)
        except queue.Empty:
            pytest.fail(
                f"the operator said nothing in {timeout_s:g} s:\n{self.log('fleet')[-3000:]}"
            )

    def ask(self, op: str, **kw: object) -> object:
        """One request to the operator (it asks the fleet again when unanswered, bounded)."""
        assert self._op is not None and self._op.stdin is not None
        self._op.stdin.write(json.dumps({"op": op, **kw}) + "\n")
        self._op.stdin.flush()
        reply = json.loads(self._next(ASK_S))
        assert reply["ok"], (op, kw, reply, self.log("fleet")[-3000:])
        return reply["value"]

    def get(self, tid: str) -> dict:
        return self.ask("get", task_id=tid)  # type: ignore[return-value]

    def submit(self, request_id: str, **task: object) -> str:
        return self.ask("submit", task=task, request_id=request_id)  # type: ignore[return-value]

    def describe(self) -> dict:
        return self.ask("describe")  # type: ignore[return-value]

    def stop_all(self) -> None:
        if self._op is not None and self._op.poll() is None:
            self._op.stdin.close()  # type: ignore[union-attr]  # ends its loop
            try:
                self._op.wait(20)
            except subprocess.TimeoutExpired:
                self._op.kill()
                self._op.wait(10)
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
        sec = init_dir(tmp_path / "sec", scn, connect=[ep], lease_ms=LEASE_MS)
        n = Net(hosts, sec, tmp_path, scn)
        try:
            world = str(scn)
            n.start("router", "hub", "router", "router")
            n.wait_line("router", "cobot router: ready")
            n.start("sim", "hub", "sim", "sim", "--world", world, "--step-timeout-ms", "300")
            n.start("dock", "dk", "dock-d1", "dock", "--id", "d1", "--world", world)
            db = str(tmp_path / "fleet.db")
            # baseline policy: the nearest idle robot, and no parking (an idle robot is
            # not sent away from the target it has just reached before the test looks)
            fleet = ("fleet", "--world", world, "--db", db, "--reconcile-grace-s", "0")
            fleet += ("--policy", "baseline")
            n.start("fleet", "hub", "fleet", *fleet, "--status-stale-s", "2")
            for rid, host in (("r1", "a1"), ("r2", "a2")):
                n.start(f"agent-{rid}", host, f"agent-{rid}", "agent", "--id", rid)
            n.start("observer", "dk", "observer", "observe", "--save", str(tmp_path / "o.rrd"))
            # every host's ready line, then the fleet's token (the operator waits for it)
            for name, line in (
                ("sim", "cobot sim: ready"),
                ("dock", "cobot dock d1: ready"),
                ("fleet", "cobot fleet: ready"),
                ("agent-r1", "cobot agent r1: ready"),
                ("agent-r2", "cobot agent r2: ready"),
                ("observer", "cobot observe: ready"),
            ):
                n.wait_line(name, line)
            n.start_operator()
            yield n
        finally:
            n.stop_all()


def _wait_task(n: Net, tid: str, pred, what: str, timeout_s: float, polls: int = 400) -> dict:
    """Poll ``tid`` until ``pred``: bounded in count and in (generous) wall time."""
    deadline = time.monotonic() + timeout_s
    t: dict = {}
    for _ in range(polls):
        t = n.get(tid)
        if pred(t):
            return t
        if time.monotonic() > deadline:
            break
        time.sleep(0.5)
    pytest.fail(f"{tid}: {what} not within {timeout_s} s: {t}\n{n.log('fleet')[-3000:]}")


#: sim seconds r1 may take for the re-auctioned goto: 3.6 m at 0.1 m/s is 36 s;
#: four times that for the safety filter's detours round r2
R1_BOUND_S = 150.0


def _wait_sim(n: Net, tid: str, since_s: float) -> dict:
    """Wait for ``tid`` to end, bounded in sim time (the physics) and, generously, in
    polls and wall time (a loaded machine runs the lockstep sim slowly)."""
    deadline = time.monotonic() + 900.0
    t: dict = {}
    for i in range(3000):
        t = n.get(tid)
        if t["state"] in ("done", "failed", "cancelled"):
            return t
        if i % 5 == 4:
            w = n.describe()  # bodies too, to say where they got stuck
            assert w["time_s"] - since_s < R1_BOUND_S, (w, t, n.log("fleet")[-3000:])
        assert time.monotonic() < deadline, (t, n.log("fleet")[-3000:])
        time.sleep(1.0)
    pytest.fail(f"{tid} did not end: {t}")


def test_secure_fleet_across_hosts_survives_a_partition(fleet_net):
    n = fleet_net
    # 1. across the hosts
    t0 = n.submit("mh-0", kind="goto", robot_id="r1", position_m=[0.0, 0.0, 1.0], max_speed_m_s=0.3)
    _wait_task(n, t0, lambda t: t["state"] == "done", "done", 600)
    # 2. r2 wins a slow goto (3.0 m from it, 3.6 m from r1), then its host drops off
    t1 = n.submit("mh-1", kind="goto", position_m=list(TARGET), max_speed_m_s=0.1)
    _wait_task(n, t1, lambda t: t.get("robot_id") == "r2" and t["state"] == "active", "r2", 600)
    n.hosts.link("a2", up=False)
    down = time.monotonic()
    # The link stays down for PARTITION_S and until the fleet has moved on (r2's token
    # goes with its 1 s lease; a loaded machine may take longer to re-auction): bounded.
    during = _wait_task(
        n,
        t1,
        lambda t: t.get("robot_id") == "r1" and time.monotonic() - down >= PARTITION_S,
        "re-assigned to r1 while r2 is cut off",
        600,
    )
    n.hosts.link("a2", up=True)
    hist = [(h["state"], h.get("robot_id"), h.get("reason", "")) for h in during["history"]]
    back = [h for h in hist if h[0] == "queued" and "r2 vanished" in h[2]]
    assert back, hist
    assert during["state"] in ("assigned", "active"), during
    # r2 rejoins and is told to drop the task (bounded wait on the fleet's log)
    deadline = time.monotonic() + 600
    for _ in range(1200):
        if f"robot r2 told to drop {t1}: ok" in n.log("fleet") or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    assert f"robot r2 told to drop {t1}: ok" in n.log("fleet"), n.log("fleet")[-3000:]
    # r2 flew on with its motors off while cut off (it coasted past the target in one
    # run: 0.25 m from it, r1 held off by the safety filter): the operator sends it away
    t2 = n.submit("mh-2", kind="goto", robot_id="r2", position_m=list(AWAY), max_speed_m_s=0.3)
    done = _wait_sim(n, t1, during["history"][-1].get("sim_time_s") or 0.0)
    # r1 normally; at heavy load a healthy link may flap too and the fleet re-auction
    # again (correctly): whoever finished it must be on the target, and only once
    doer = done.get("robot_id")
    assert done["state"] == "done" and doer in ("r1", "r2"), done
    # every task done once
    _wait_task(n, t2, lambda t: t["state"] in ("done", "failed", "cancelled"), "r2 away", 600)
    tasks = n.ask("list")
    assert sorted(t["task_id"] for t in tasks) == sorted([t0, t1, t2])  # type: ignore[union-attr]
    for tid in (t0, t1, t2):
        full = n.get(tid)
        assert [h["state"] for h in full["history"]].count("done") == 1, full
    world = n.describe()
    at = world["bodies"][doer]
    assert max(abs(a - b) for a, b in zip(at, TARGET, strict=True)) < 0.05, (doer, world)
    # the sim flew r2 with its motors off while its agent was cut off, and r2 is back
    assert world["stats"]["timed_out_ticks"].get("r2", 0) > 0, world["stats"]
    robots = {r["robot_id"]: r for r in n.ask("robots")}  # type: ignore[union-attr]
    assert robots["r2"].get("present"), robots
    # the dock station and the observer heard the sim from their host
    n.stop_all()
    assert '"clocks": 0' not in n.log("dock") and "stopped" in n.log("dock"), n.log("dock")
    assert (n.tmp / "o.rrd").stat().st_size > 10_000
