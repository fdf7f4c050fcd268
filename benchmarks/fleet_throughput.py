"""Lockstep ticks per second of a fleet as separate processes, against the same fleet in-process.

For each fleet size R (default 1, 5, 10, 20, 50), one run of real processes on
loopback: a ``cobot router``, ``cobot sim`` (lockstep, no sensor noise) on a
generated scenario of R robots 1.2 m apart on a grid (beyond the safety
distance, so every safety filter sees the up to 8 neighbours within 3 m that its
sensors report but stays inactive), and R ``cobot agent`` processes with no task
(each holds where it starts). This
process subscribes to ``sim/clock`` and times, from the Clock messages'
arrivals, a fixed number of ticks after a warm-up. CPU seconds per tick of the
router, the simulator and the agents come from /proc over the same window. The
messages per tick through the router: what goes in (a subscriber on
``<root>/**`` in this process counts every publication; the router forwards
each once more to it, which costs the router a little) and what the agents are
handed (their ``received`` counters).

The baseline, in the same run: the same scenario built in-process
(``sim.server.build_world``, so the same MuJoCo world) and one
:class:`robot_agent.autopilot.Autopilot` per robot (the agents' settings), in
one loop per tick: sensors of every robot, every autopilot's update with the
neighbours its sensors report (the simulator's rows as the agent reads them),
one ``World.step``. No messages, no Zenoh.

It prints ticks per second of both, their ratio, and real-time factors at the
control rate (``--control-period-s``, default 0.01 s: a real-time factor of 1 is
100 ticks/s).

    .venv/bin/python benchmarks/fleet_throughput.py [--robots 1,5,10,20,50] [--ticks 300]
        [--control-period-s 0.02]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from loop_latency import PY, child_env, start_router, wait_for_line

from cobot import net, wire
from launch.procs import Child, Supervisor
from robot_agent.autopilot import Autopilot, AutopilotParams
from robot_agent.inboxes import sensed_neighbours
from sim.publish import wire_neighbours
from sim.server import build_world, load_world_file

SPACING_M = 1.2
GRID_X = (-2.4, -1.2, 0.0, 1.2, 2.4)
GRID_Y = (-1.8, -0.6, 0.6, 1.8)
GRID_Z = (2.0, 0.8, 3.2)
MAX_ROBOTS = len(GRID_X) * len(GRID_Y) * len(GRID_Z)
CLK_TCK = os.sysconf("SC_CLK_TCK")
#: Wall seconds the agents are watched idle after the simulator stops.
IDLE_WINDOW_S = 2.0


def scenario_text(n_robots: int, control_period_s: float = 0.01) -> str:
    """A scenario of ``n_robots`` at rest on a grid, no noise, no goals."""
    if not 1 <= n_robots <= MAX_ROBOTS:
        raise ValueError(f"robots: expected 1..{MAX_ROBOTS}, got {n_robots}")
    points = [(x, y, z) for z in GRID_Z for y in GRID_Y for x in GRID_X]
    lines = [
        f'name = "hold{n_robots}"',
        "seed = 1",
        "",
        "[world]",
        'noise = "none"',
        f"control_period_s = {control_period_s!r}",
    ]
    for i in range(n_robots):
        x, y, z = points[i]
        lines += ["", "[[robots]]", f'id = "r{i:02d}"', f"position_m = [{x}, {y}, {z}]"]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------
# In-process: World + one Autopilot per robot in one loop
# ---------------------------------------------------------------------------


@dataclass
class Result:
    ticks_per_s: float
    control_period_s: float
    tick_ms: dict[str, float] = field(default_factory=dict)  # p50, p99 of one tick
    cpu_ms_per_tick: dict[str, float] = field(default_factory=dict)
    notes: dict[str, object] = field(default_factory=dict)

    @property
    def real_time_factor(self) -> float:
        return self.ticks_per_s * self.control_period_s


def in_process(path: Path, warmup: int, ticks: int) -> Result:
    world = build_world(load_world_file(path))
    cfg = world.config
    ids = world.robot_ids
    aps = [
        Autopilot(
            world.vehicle(r),
            AutopilotParams(controller="paper"),
            cfg.module,
            control_period_s=cfg.control_period_s,
        )
        for r in ids
    ]
    template = wire.Sensors(
        robot_id="x",
        tick=0,
        time_s=0.0,
        position_m=(0.0, 0.0, 0.0),
        velocity_m_s=(0.0, 0.0, 0.0),
        quat_wxyz=(1.0, 0.0, 0.0, 0.0),
        omega_rad_s=(0.0, 0.0, 0.0),
    )
    start = world.truth_batch(ids).position_m.copy()
    stamps = []
    cpu0 = 0.0
    for k in range(warmup + ticks + 1):
        if k >= warmup:
            stamps.append(time.perf_counter())
            if k == warmup:
                cpu0 = time.process_time()
        s = world.sensors_batch()
        near = wire_neighbours(world.neighbours_batch())
        cmds = {}
        for i, r in enumerate(s.ids):
            nb = sensed_neighbours(wire.replace(template, neighbours=near[i]))
            cmds[r] = (
                aps[i].update(s.time_s, s.state(i), nb.positions_m, nb.velocities_m_s).commands
            )
        world.step(cmds)
    cpu_ms = 1e3 * (time.process_time() - cpu0) / ticks
    dt = np.diff(stamps)
    drift = np.linalg.norm(world.truth_batch(ids).position_m - start, axis=1).max()
    return Result(
        ticks / (stamps[-1] - stamps[0]),
        cfg.control_period_s,
        {"p50": 1e3 * np.percentile(dt, 50), "p99": 1e3 * np.percentile(dt, 99)},
        {"total": cpu_ms},
        notes={"max_drift_m": float(drift)},
    )


# ---------------------------------------------------------------------------
# Separate processes: router, sim, agents
# ---------------------------------------------------------------------------


def _stat_cpu_s(path: Path) -> float:
    """utime + stime from a /proc stat file, s (its fields 14 and 15)."""
    try:
        stat = path.read_text()
    except OSError:
        return 0.0  # a thread that ended
    fields = stat.rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def _cpu_s(pid: int) -> float:
    """CPU seconds of a whole process."""
    return _stat_cpu_s(Path(f"/proc/{pid}/stat"))


def _thread_cpu_s(pid: int) -> dict[str, float]:
    """CPU seconds of a process by kind of thread: ``main`` (the control loop),
    ``zenoh`` (the runtime's named threads: rx, tx, net, app, acc) and
    ``python`` (the others: where Zenoh delivers callbacks, the status timer)."""
    out = {"main": 0.0, "python": 0.0, "zenoh": 0.0}
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            name = (task / "comm").read_text().strip()
        except OSError:
            continue
        kind = "main" if task.name == str(pid) else "python" if name == "python" else "zenoh"
        out[kind] += _stat_cpu_s(task / "stat")
    return out


class KeyCount:
    """Every sample under a key root, counted (Zenoh callback thread)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.n = 0

    def __call__(self, sample: object) -> None:
        with self._lock:
            self.n += 1


class ClockLog:
    """Arrival time of every Clock message, by tick (Zenoh callback thread)."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self.arrivals: dict[int, float] = {}
        self.last = -1

    def on_clock(self, key: str, msg: wire.Clock) -> None:
        t = time.perf_counter()
        with self._cond:
            self.arrivals.setdefault(msg.tick, t)
            self.last = max(self.last, msg.tick)
            self._cond.notify_all()

    def wait_tick(self, tick: int, timeout_s: float, children: list[Child]) -> int:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self.last < tick:
                dead = [c for c in children if c.returncode() is not None]
                if dead:
                    raise RuntimeError(
                        f"{dead[0].name} exited with {dead[0].returncode()}:\n{dead[0].log_tail()}"
                    )
                if time.monotonic() > deadline:
                    raise RuntimeError(
                        f"tick {tick} not reached in {timeout_s:g} s (at {self.last})"
                    )
                self._cond.wait(0.2)
            return self.last


def _stopped_json(child: Child) -> dict[str, object]:
    for line in reversed(child.log_tail(10).splitlines()):
        if "stopped" in line and "{" in line:
            return json.loads(line[line.index("{") :])
    return {}


def processes(path: Path, n_robots: int, warmup: int, ticks: int, log_dir: Path) -> Result:
    ids = [f"r{i:02d}" for i in range(n_robots)]
    keys = wire.Keys("bench_fleet")
    t_launch = time.monotonic()
    with Supervisor(log_dir) as sup:
        endpoint = start_router(sup)
        netargs = ["--connect", endpoint, "--key-root", keys.root]
        clock = ClockLog()
        cfg = net.NetConfig(mode="client", connect=(endpoint,))
        with net.open_session(cfg) as session:
            sub = session.declare_subscriber(
                keys.clock(), net.guarded(clock.on_clock, wire.Clock, net.DropCounter())
            )
            every = KeyCount()
            sub_all = session.declare_subscriber(f"{keys.root}/**", every)
            sim = sup.start(
                "sim",
                [
                    *PY,
                    "sim",
                    "--world",
                    str(path),
                    *netargs,
                    # A slow tick on a loaded machine must not become motors-off.
                    "--step-timeout-ms",
                    "10000",
                    "--start-timeout-s",
                    "300",
                ],
                env=child_env(),
            )
            wait_for_line(sim, "cobot sim: ready", 120.0)
            agents = [
                sup.start(f"agent-{r}", [*PY, "agent", "--id", r, *netargs], env=child_env())
                for r in ids
            ]
            children = list(sup.children)
            clock.wait_tick(0, 300.0, children)
            startup_s = time.monotonic() - t_launch
            pids = {c.name: c.pid for c in children}
            a = clock.wait_tick(warmup, 600.0, children)
            threads_a = [_thread_cpu_s(c.pid) for c in agents]
            cpu_a = {n: _cpu_s(p) for n, p in pids.items()}
            n_a = every.n
            b = clock.wait_tick(warmup + ticks, 600.0, children)
            n_b = every.n
            cpu_b = {n: _cpu_s(p) for n, p in pids.items()}
            threads_b = [_thread_cpu_s(c.pid) for c in agents]
            sub.undeclare()
            sub_all.undeclare()
        sup.stop(sim, 30.0)
        # What an agent burns with no ticks (status timer, polling, Zenoh's own threads).
        idle_a, t_idle = [_cpu_s(c.pid) for c in agents], time.monotonic()
        time.sleep(IDLE_WINDOW_S)
        idle_b = [_cpu_s(c.pid) for c in agents]
        idle_share = (sum(idle_b) - sum(idle_a)) / (time.monotonic() - t_idle) / n_robots
        for c in agents:
            sup.stop(c, 30.0)
        sim_stats = _stopped_json(sim)
        agent_stats = [_stopped_json(c) for c in agents]
    t = np.array([clock.arrivals[k] for k in range(warmup, warmup + ticks + 1)])
    dt = np.diff(t)
    cpu = {n: cpu_b[n] - cpu_a[n] for n in pids}
    per_tick = 1e3 / (b - a)
    agents_ms = sum(v for n, v in cpu.items() if n.startswith("agent-")) * per_tick
    return Result(
        ticks / (t[-1] - t[0]),
        load_world_file(path).config.control_period_s,
        {"p50": 1e3 * np.percentile(dt, 50), "p99": 1e3 * np.percentile(dt, 99)},
        {
            "router": cpu["router"] * per_tick,
            "sim": cpu["sim"] * per_tick,
            "agents": agents_ms,
            "per_agent": agents_ms / n_robots,
            **{
                f"agent_{k}": sum(
                    tb[k] - ta[k] for ta, tb in zip(threads_a, threads_b, strict=True)
                )
                * per_tick
                / n_robots
                for k in ("main", "python", "zenoh")
            },
            "total": sum(cpu.values()) * per_tick,
        },
        {
            "startup_s": startup_s,
            "step_timeouts": sim_stats.get("step_timeouts"),
            "timed_out_ticks": sim_stats.get("timed_out_ticks"),
            "sim_dropped": sim_stats.get("dropped"),
            "late_neighbour_ticks": sum(int(s.get("late_neighbour_ticks", 0)) for s in agent_stats),
            "agent_dropped": sum(int(s.get("dropped", 0)) for s in agent_stats),
            "update_errors": sum(int(s.get("update_errors", 0)) for s in agent_stats),
            "idle_cpu_per_agent": idle_share,
            "cpu_share": sum(cpu.values()) / (t[-1] - t[0]) / (os.cpu_count() or 1),
            "published_per_tick": (n_b - n_a) / (b - a),
            # the whole run's deliveries to the agents, per tick flown
            "agents_received_per_tick": sum(
                int(s.get("received", 0)) / max(int(s.get("ticks", 0)), 1) for s in agent_stats
            ),
        },
    )


# ---------------------------------------------------------------------------
# The run
# ---------------------------------------------------------------------------


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", default="1,5,10,20,50", help="comma-separated fleet sizes")
    ap.add_argument(
        "--control-period-s", type=float, default=0.01, help="control period (default 0.01 s)"
    )
    ap.add_argument("--ticks", type=int, default=300, help="timed ticks per run")
    ap.add_argument("--warmup", type=int, default=100, help="ticks before timing starts")
    a = ap.parse_args()
    try:
        sizes = [int(x) for x in a.robots.split(",") if x.strip()]
    except ValueError:
        ap.error(f"--robots: expected comma-separated integers, got {a.robots!r}")
    if not sizes or any(not 1 <= n <= MAX_ROBOTS for n in sizes):
        ap.error(f"--robots: each size must be in 1..{MAX_ROBOTS}, got {a.robots!r}")
    if a.ticks < 2 or a.warmup < 1:
        ap.error(f"--ticks >= 2 and --warmup >= 1 expected, got {a.ticks} and {a.warmup}")

    rows = []
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        for n in sizes:
            path = tmp / f"hold{n}.toml"
            path.write_text(scenario_text(n, a.control_period_s))
            print(f"{n} robots ...", file=sys.stderr, flush=True)
            # The baseline before and after, the faster kept: load from others only slows.
            before = in_process(path, a.warmup, a.ticks)
            load = os.getloadavg()[0]
            proc = processes(path, n, a.warmup, a.ticks, tmp / f"logs{n}")
            proc.notes["load"] = (load + os.getloadavg()[0]) / 2
            after = in_process(path, a.warmup, a.ticks)
            inproc = max(before, after, key=lambda r: r.ticks_per_s)
            inproc.notes["other_ticks_per_s"] = min(before.ticks_per_s, after.ticks_per_s)
            rows.append((n, proc, inproc))

    hz = 1.0 / a.control_period_s
    print(
        f"lockstep ticks/s over {a.ticks} ticks after {a.warmup} warm-up ticks; robots holding, "
        f"no noise, {hz:g} Hz control; {os.cpu_count()} cores shared (load: 1-min load average)"
    )
    print(
        f"{'robots':>6} | {'processes':>9} {'RTF':>5} {'tick p50':>8} {'p99 ms':>7} | "
        f"{'in-process':>10} {'RTF':>6} | {'processes/in-process':>20} | {'load':>5}"
    )
    for n, p, q in rows:
        print(
            f"{n:6d} | {p.ticks_per_s:9.1f} {p.real_time_factor:5.2f} {p.tick_ms['p50']:8.2f} "
            f"{p.tick_ms['p99']:7.2f} | {q.ticks_per_s:10.1f} {q.real_time_factor:6.2f} | "
            f"{p.ticks_per_s / q.ticks_per_s:20.3f} | {p.notes['load']:5.1f}"
        )
    print(f"RTF: real-time factor, simulated s per wall s = ticks/s x {a.control_period_s:g} s.")
    print("\nCPU ms per tick over the same window (less sensitive to other users than wall time):")
    print(
        f"{'robots':>6} | {'router':>6} {'sim':>6} {'agents':>7} {'/agent':>6} {'total':>7} | "
        f"{'in-process':>10} {'/robot':>6} | {'total/in-process':>16} | {'CPU use':>7} "
        f"{'start-up s':>10}"
    )
    for n, p, q in rows:
        c, ci = p.cpu_ms_per_tick, q.cpu_ms_per_tick["total"]
        print(
            f"{n:6d} | {c['router']:6.2f} {c['sim']:6.2f} {c['agents']:7.2f} "
            f"{c['per_agent']:6.2f} {c['total']:7.2f} | {ci:10.2f} {ci / n:6.2f} | "
            f"{c['total'] / ci:16.2f} | {p.notes['cpu_share']:7.0%} {p.notes['startup_s']:10.1f}"
        )
    print(
        "CPU use: the children's CPU / (window x cores); start-up: launch to tick 0 "
        "(router, sim, agents' imports and describe)."
    )
    print("\none agent's CPU ms per tick by thread (mean over the agents):")
    print(
        f"{'robots':>6} | {'main (control loop)':>19} {'callbacks+status':>16} "
        f"{'Zenoh runtime':>13} | {'in-process /robot':>17}"
    )
    for n, p, q in rows:
        c = p.cpu_ms_per_tick
        print(
            f"{n:6d} | {c['agent_main']:19.2f} {c['agent_python']:16.2f} "
            f"{c['agent_zenoh']:13.2f} | {q.cpu_ms_per_tick['total'] / n:17.2f}"
        )
    print("\nper robot and tick: CPU ms (router / sim / agents) and messages through the router")
    print(
        f"{'robots':>6} | {'router':>6} {'sim':>6} {'agents':>6} {'total':>6} | "
        f"{'published':>9} {'per robot':>9} | {'agents handed':>13} {'per robot':>9}"
    )
    for n, p, _ in rows:
        c, s = p.cpu_ms_per_tick, p.notes
        pub, got = float(s["published_per_tick"]), float(s["agents_received_per_tick"])
        print(
            f"{n:6d} | {c['router'] / n:6.3f} {c['sim'] / n:6.3f} {c['agents'] / n:6.3f} "
            f"{c['total'] / n:6.3f} | {pub:9.1f} {pub / n:9.2f} | {got:13.1f} {got / n:9.2f}"
        )
    print(
        "published: every sample under the root per tick (seen by a subscriber on <root>/**); "
        "agents handed: what their subscriptions delivered, per tick flown."
    )
    print(
        "checks (processes: sim step timeouts, motors-off ticks, late neighbour ticks, "
        "dropped, update errors; in-process: largest drift from the start)"
    )
    for n, p, q in rows:
        s = p.notes
        print(
            f"  {n:3d} robots: step_timeouts {s['step_timeouts']}, timed_out_ticks "
            f"{s['timed_out_ticks']}, late_neighbour_ticks {s['late_neighbour_ticks']}, "
            f"dropped {s['sim_dropped']}+{s['agent_dropped']}, update_errors {s['update_errors']}; "
            f"in-process drift {q.notes['max_drift_m']:.1e} m, "
            f"slower of its two runs {q.notes['other_ticks_per_s']:.0f} ticks/s; "
            f"an idle agent uses {s['idle_cpu_per_agent']:.1%} of a core"
        )


if __name__ == "__main__":
    main()
