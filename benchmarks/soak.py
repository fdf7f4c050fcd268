"""Soak: the busy day kept alive under random faults (issue 17, part 4).

``cobot run examples/busy_day --keep-alive`` (router, lockstep sim, dock stations,
five agents, the fleet manager) while this script, seeded:

- submits a random task (goto, hold, telepresence at a point; one in ten names a
  robot) every ``--task-every-s`` of sim time, each with its own request id;
- every ``--fault-every-s`` of sim time does one fault: SIGSTOP an agent for a few
  seconds, SIGKILL an agent (started again, same argv, a few seconds later: a new
  agent takes over the robot where it is), SIGSTOP the manager, or SIGKILL it
  (the launcher starts it again on the same ledger; at most ``--manager-kills``);
- after ``--sim-s`` of sim time: no more faults or tasks; it waits for every task
  to end, then checks the ledger against the submissions.

Invariants (exit 1 if one fails): every task ended ``done``, or ``failed`` /
``cancelled`` with a reason; every submission is in the ledger exactly once
(none lost, none made twice); no task's history says ``done`` twice. Printed: the
tasks by state, the failure reasons, the faults done, the sim and wall time, and
the RSS of every process at the start and at the end.

Run::

    python benchmarks/soak.py --seed 1 --sim-s 600

The busy day kept alive with nothing added (issue 11's check: no task failed, no
robot under the charging plan's reserve, for ten minutes of wall at least)::

    python benchmarks/soak.py --fault-every-s 0 --task-every-s 0 --sim-s 900 \
        --min-wall-s 600 --keep-alive-check
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from cobot import net, wire  # noqa: E402
from fleet.client import FleetClient  # noqa: E402

PY = [sys.executable, "-m", "launch.cli"]
KEYS = wire.Keys()
#: Where random tasks go in the busy day's module (m): clear of walls and docks.
BOX_MIN_M = (-2.5, -1.8, 0.0)
BOX_MAX_M = (2.5, 1.8, 3.0)
ROBOTS = ("cobot1", "cobot2", "cobot3", "cobot4", "cobot5")
#: Sim seconds between two RSS samples of every process.
RSS_EVERY_S = 100.0


# ---------------------------------------------------------------------------
# processes
# ---------------------------------------------------------------------------


def _cmdline(pid: int) -> list[str]:
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return []
    return [a.decode(errors="replace") for a in raw.split(b"\0") if a]


def _children() -> dict[int, list[int]]:
    out: dict[int, list[int]] = {}
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        try:
            stat = (p / "stat").read_text()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()
        if fields[0] not in ("Z", "X"):
            out.setdefault(int(fields[1]), []).append(int(p.name))
    return out


def descendants(roots: list[int]) -> list[int]:
    """Running descendants of ``roots`` and the roots themselves."""
    kids = _children()
    out, todo = [], list(roots)
    while todo:
        pid = todo.pop(0)
        out.append(pid)
        todo += kids.get(pid, [])
    return [p for p in out if _cmdline(p)]


def role(pid: int) -> str:
    """A process's role from its argv: ``agent cobot3``, ``fleet``, ``sim``, ..."""
    argv = _cmdline(pid)
    if "launch.cli" not in argv:
        return "other"
    sub = argv[argv.index("launch.cli") + 1] if argv.index("launch.cli") + 1 < len(argv) else "?"
    if sub == "agent" and "--id" in argv:
        return f"agent {argv[argv.index('--id') + 1]}"
    if sub == "dock" and "--id" in argv:
        return f"dock {argv[argv.index('--id') + 1]}"
    return sub


def rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def find(roots: list[int], name: str) -> int | None:
    for pid in descendants(roots):
        if role(pid) == name:
            return pid
    return None


# ---------------------------------------------------------------------------
# the soak
# ---------------------------------------------------------------------------


@dataclass
class Soak:
    """What the soak did and saw."""

    rng: random.Random
    launcher: subprocess.Popen[bytes]
    client: FleetClient
    restarted: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)
    stopped: list[tuple[float, int]] = field(default_factory=list)  # (wall s to CONT, pid)
    to_start: list[tuple[float, str, list[str]]] = field(default_factory=list)
    submitted: dict[str, dict[str, object]] = field(default_factory=dict)  # request id -> body
    faults: list[str] = field(default_factory=list)
    manager_kills: int = 0
    sim_s: float = 0.0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def roots(self) -> list[int]:
        return [self.launcher.pid, *(p.pid for p in self.restarted.values() if p.poll() is None)]

    def on_clock(self, _key: str, c: wire.Clock) -> None:
        with self.lock:
            self.sim_s = max(self.sim_s, c.time_s)

    def on_status(self, _key: str, st: wire.Status) -> None:
        if st.battery_soc is None:
            return
        with self.lock:
            self.lowest[st.robot_id] = min(self.lowest.get(st.robot_id, 1.0), st.battery_soc)

    def now_sim(self) -> float:
        with self.lock:
            return self.sim_s

    def random_task(self) -> dict[str, object]:
        r = self.rng
        p = [round(r.uniform(lo, hi), 2) for lo, hi in zip(BOX_MIN_M, BOX_MAX_M, strict=True)]
        kind = r.choice(("goto", "goto", "hold", "telepresence"))
        body: dict[str, object] = {"kind": kind}
        if kind == "goto":
            body["position_m"] = p
        elif kind == "hold":
            body["duration_s"] = round(r.uniform(2.0, 6.0), 1)
        else:
            body.update(target_m=p, standoff_m=1.0, duration_s=round(r.uniform(4.0, 8.0), 1))
        if r.random() < 0.1:
            body["robot_id"] = r.choice(ROBOTS)
        return body

    def submit(self) -> None:
        rid = f"soak-{len(self.submitted):04d}"
        body = self.random_task()
        self.submitted[rid] = body
        try:
            self.client.submit(body, rid, retries=5)
        except Exception as exc:  # a manager being restarted: retried at the end
            print(f"  submit {rid} deferred: {exc!r}", flush=True)

    def fault(self, manager_kills: int) -> None:
        r = self.rng
        kinds = ["stop_agent", "kill_agent", "stop_manager"]
        if self.manager_kills < manager_kills:
            kinds.append("kill_manager")
        kind = r.choice(kinds)
        roots = self.roots()
        if kind.endswith("agent"):
            robot = r.choice(ROBOTS)
            pid = find(roots, f"agent {robot}")
            what = f"agent {robot}"
        else:
            pid, what = find(roots, "fleet"), "manager"
        if pid is None or any(p == pid for _, p in self.stopped):
            return
        t = f"{self.now_sim():7.1f} s"
        if kind.startswith("stop"):
            hold = r.uniform(2.0, 10.0)
            os.kill(pid, signal.SIGSTOP)
            self.stopped.append((time.monotonic() + hold, pid))
            self.faults.append(f"{t} SIGSTOP {what} for {hold:.1f} s")
        else:
            argv = _cmdline(pid)
            os.kill(pid, signal.SIGKILL)
            if kind == "kill_agent":
                self.to_start.append((time.monotonic() + r.uniform(3.0, 8.0), robot, argv))
            else:
                self.manager_kills += 1
            self.faults.append(f"{t} SIGKILL {what}")
        print(f"  fault: {self.faults[-1]}", flush=True)

    def housekeeping(self, final: bool = False) -> None:
        """SIGCONT what is due, start again the agents that are due (all when final)."""
        now = time.monotonic()
        for due, pid in list(self.stopped):
            if final or now >= due:
                try:
                    os.kill(pid, signal.SIGCONT)
                except ProcessLookupError:
                    pass
                self.stopped.remove((due, pid))
        for item in list(self.to_start):
            due, robot, argv = item
            if final or now >= due:
                self.to_start.remove(item)
                old = self.restarted.get(robot)
                if old is not None and old.poll() is None:
                    continue
                log = open(Path(self.log_dir) / f"agent-{robot}-soak.log", "ab")  # noqa: SIM115
                self.restarted[robot] = subprocess.Popen(
                    argv, cwd=REPO, stdout=log, stderr=subprocess.STDOUT
                )
                print(f"  agent {robot} started again (pid {self.restarted[robot].pid})")

    log_dir: str = "."
    rss: list[tuple[float, dict[str, int]]] = field(default_factory=list)  # (sim s, KiB by process)
    lowest: dict[str, float] = field(default_factory=dict)  # robot -> lowest soc its status said
    t0: float = 0.0  # wall (monotonic) at the start
    min_wall_s: float = 0.0  # run on until this much wall time has passed too


def _rss(roots: list[int]) -> dict[str, int]:
    out: dict[str, int] = {}
    for pid in descendants(roots):
        kb = rss_kb(pid)
        if kb is not None and role(pid) != "other":
            out[f"{role(pid)} ({pid})"] = kb
    return out


def check(client: FleetClient, submitted: dict[str, dict[str, object]]) -> list[str]:
    """The soak's invariants on the ledger; the list of what broke (empty: all held)."""
    tasks = client.list(limit=wire.MAX_FLEET_LIST)
    broke = []
    per_request = Counter(t.request_id for t in tasks if t.request_id)
    for rid in submitted:
        if per_request[rid] != 1:
            broke.append(f"submission {rid}: {per_request[rid]} tasks in the ledger")
    for t in tasks:
        if t.state not in ("done", "failed", "cancelled"):
            broke.append(f"task {t.task_id} ({t.request_id}) still {t.state}")
        elif t.state != "done" and not t.reason:
            broke.append(f"task {t.task_id} {t.state} without a reason")
        full = client.get(t.task_id)
        dones = sum(h.state == "done" for h in full.history)
        if dones > 1:
            broke.append(f"task {t.task_id} done {dones} times")
    return broke


#: A process whose RSS grows more than this share (or :data:`RSS_SLACK_MIB`) from the
#: middle of the soak to its end grows without bound (the invariant's test).
RSS_GROWTH = 0.25
RSS_SLACK_MIB = 32.0


def _print_rss(samples: list[tuple[float, dict[str, int]]]) -> None:
    """Every process's RSS at each sample (start, every ``RSS_EVERY_S`` of sim, end)."""
    names = sorted({n for _, r in samples for n in r})
    print("RSS (MiB) by process at sim s: " + " ".join(f"{t:>6.0f}" for t, _ in samples))
    for name in names:
        cells = " ".join(
            f"{r[name] / 1024:>6.1f}" if name in r else f"{'-':>6}" for _, r in samples
        )
        print(f"  {name:<30} {cells}")


def rss_bounded(samples: list[tuple[float, dict[str, int]]]) -> list[str]:
    """What grew without bound: a process alive at the soak's middle sample and at its
    end whose RSS grew more than :data:`RSS_GROWTH` (and :data:`RSS_SLACK_MIB`) between."""
    if len(samples) < 3:
        return []
    end_t, end = samples[-1]
    mid_t, mid = min(samples[1:-1], key=lambda s: abs(s[0] - end_t / 2))
    out = []
    for name, kb in sorted(end.items()):
        if name not in mid:
            continue
        a, b = mid[name] / 1024, kb / 1024
        if b - a > max(RSS_GROWTH * a, RSS_SLACK_MIB):
            out.append(
                f"RSS of {name} grew {a:.0f} -> {b:.0f} MiB from sim {mid_t:.0f} s to the end"
            )
    return out


def _wait_sim(soak: Soak, until_s: float, task_every_s: float, fault_every_s: float,
              manager_kills: int) -> None:  # fmt: skip
    next_task = soak.now_sim() + task_every_s
    next_fault = soak.now_sim() + fault_every_s * soak.rng.uniform(0.5, 1.5)
    last_print = 0.0
    while soak.now_sim() < until_s or time.monotonic() - soak.t0 < soak.min_wall_s:
        if soak.launcher.poll() is not None:
            raise RuntimeError(f"cobot run exited {soak.launcher.returncode}")
        t = soak.now_sim()
        if task_every_s > 0 and t >= next_task:
            soak.submit()
            next_task += task_every_s
        if fault_every_s > 0 and t >= next_fault:
            soak.fault(manager_kills)
            next_fault = t + fault_every_s * soak.rng.uniform(0.5, 1.5)
        soak.housekeeping()
        if t >= soak.rss[-1][0] + RSS_EVERY_S:
            soak.rss.append((t, _rss(soak.roots())))
        if time.monotonic() - last_print > 30.0:
            last_print = time.monotonic()
            print(f"  sim {t:.0f} s, {len(soak.submitted)} submitted", flush=True)
        time.sleep(0.1)


def _drain(soak: Soak, timeout_s: float) -> bool:
    soak.housekeeping(final=True)
    for rid, body in soak.submitted.items():  # idempotent: a deferred one is made now
        soak.client.submit(body, rid, retries=10)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        soak.housekeeping()
        try:
            if not soak.client.list(("queued", "assigned", "active")):
                return True
        except Exception:  # noqa: S110 - a manager restarting: ask again
            pass
        time.sleep(1.0)
    return False


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--sim-s", type=float, default=600.0, help="sim time under faults (s)")
    p.add_argument("--task-every-s", type=float, default=12.0, help="sim s between tasks")
    p.add_argument("--fault-every-s", type=float, default=30.0, help="mean sim s between faults")
    p.add_argument("--manager-kills", type=int, default=2, help="at most this many (<= 3)")
    p.add_argument("--drain-s", type=float, default=900.0, help="wall s for the tasks to end")
    p.add_argument("--log-dir", default="out/soak")
    p.add_argument(
        "--min-wall-s", type=float, default=0.0, help="and at least this much wall time (s)"
    )
    p.add_argument(
        "--keep-alive-check",
        action="store_true",
        help="the issue-11 check (with --fault-every-s 0 --task-every-s 0: the busy day "
        "kept alive, nothing added): no task failed, no battery under the charging "
        "plan's reserve",
    )
    args = p.parse_args(argv)
    log_dir = Path(args.log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    port = net.free_tcp_port()
    endpoint = net.tcp_endpoint(port)
    out = open(log_dir / "run.out", "wb")  # noqa: SIM115
    cmd = [*PY, "run", str(REPO / "examples" / "busy_day"), "--keep-alive", "--port", str(port),
           "--log-dir", str(log_dir / "logs"), "--json", str(log_dir / "r.json")]  # fmt: skip
    t0 = time.monotonic()
    launcher = subprocess.Popen(cmd, cwd=REPO, stdout=out, stderr=subprocess.STDOUT)
    session = None
    soak: Soak | None = None
    try:
        session = _open(endpoint, launcher)
        client = FleetClient(session, KEYS, timeout_s=5.0)
        if not client.wait_ready(120.0):
            raise RuntimeError("no fleet manager")
        soak = Soak(random.Random(args.seed), launcher, client, log_dir=str(log_dir))
        soak.t0, soak.min_wall_s = t0, args.min_wall_s
        sub = session.declare_subscriber(
            KEYS.clock(), net.guarded(soak.on_clock, wire.Clock, net.DropCounter())
        )
        sub_status = session.declare_subscriber(
            KEYS.status_all(), net.guarded(soak.on_status, wire.Status, net.DropCounter())
        )
        while soak.now_sim() <= 0.0:
            time.sleep(0.2)
        soak.rss.append((soak.now_sim(), _rss(soak.roots())))
        print(f"soak: seed {args.seed}, {args.sim_s:.0f} s of sim time under faults", flush=True)
        _wait_sim(soak, args.sim_s, args.task_every_s, args.fault_every_s, args.manager_kills)
        sim_end = soak.now_sim()
        drained = _drain(soak, args.drain_s)
        soak.rss.append((soak.now_sim(), _rss(soak.roots())))
        broke = [] if drained else ["tasks still open after the drain"]
        broke += check(client, soak.submitted)
        broke += rss_bounded(soak.rss)
        sub.undeclare()
        sub_status.undeclare()
        tasks = client.list(limit=wire.MAX_FLEET_LIST)
        if args.keep_alive_check:
            broke += keep_alive_broken(tasks, soak.lowest)
        _report(soak, tasks, sim_end, time.monotonic() - t0, broke)
        (log_dir / "soak.json").write_text(json.dumps({"faults": soak.faults, "broke": broke}))
        return 1 if broke else 0
    finally:
        if session is not None:
            session.close()
        if soak is not None:
            soak.housekeeping(final=True)
        if launcher.poll() is None:
            launcher.send_signal(signal.SIGINT)
            try:
                launcher.wait(60)
            except subprocess.TimeoutExpired:
                launcher.kill()
                launcher.wait(10)
        if soak is not None:
            for proc in soak.restarted.values():
                if proc.poll() is None:
                    proc.terminate()
                    proc.wait(20)
        out.close()


def _open(endpoint: str, launcher: subprocess.Popen[bytes]):  # noqa: ANN202 - zenoh.Session
    deadline = time.monotonic() + 60.0
    while True:
        try:
            return net.open_session(net.NetConfig(mode="client", connect=(endpoint,)))
        except Exception:
            if time.monotonic() > deadline or launcher.poll() is not None:
                raise
            time.sleep(0.2)


def keep_alive_broken(tasks: list[wire.FleetTask], lowest: dict[str, float]) -> list[str]:
    """Issue 11's busy day kept alive: no task failed, every robot stayed above the
    charging plan's reserve (:attr:`fleet.charging.ChargeParams.reserve_soc`)."""
    from fleet.charging import ChargeParams

    reserve = ChargeParams().reserve_soc
    out = [f"task {t.task_id} failed: {t.reason}" for t in tasks if t.state == "failed"]
    out += [
        f"{r} fell to soc {s:.3f} <= reserve {reserve}" for r, s in lowest.items() if s <= reserve
    ]
    return out


def _report(soak, tasks, sim_end, wall_s, broke) -> None:  # noqa: ANN001
    states = Counter(t.state for t in tasks)
    print(f"sim time under faults: {sim_end:.1f} s, wall {wall_s:.0f} s")
    kinds = Counter(" ".join(f.split()[2:4]) for f in soak.faults)
    print(f"faults: {len(soak.faults)} ({dict(kinds)})")
    for f in soak.faults:
        print(f"  {f}")
    print(f"tasks: {len(tasks)} in the ledger ({len(soak.submitted)} submitted by the soak): "
          f"{dict(states)}")  # fmt: skip
    for t in tasks:
        if t.state != "done":
            print(f"  {t.task_id} {t.kind} {t.state}: {t.reason}")
    _print_rss(soak.rss)
    low = ", ".join(f"{r} {v:.3f}" for r, v in sorted(soak.lowest.items()))
    print(f"lowest battery seen (Status): {low}")
    print("invariants: " + ("all held" if not broke else f"{len(broke)} broken"))
    for b in broke:
        print(f"  {b}")


if __name__ == "__main__":
    sys.exit(main())
