"""Does ``cobot observe`` keep up with R robots at F Hz over Zenoh?

One run, real processes on loopback: a ``cobot router``; the observer
(``cobot observe --save``, default rate 50 Hz); and, as the baseline, a bare
subscriber process on the same keys that only decodes and counts (what any
listener pays before recording anything). This process plays the simulator
and the agents: it answers ``describe`` for R robots and publishes, paced to
the wall clock at F Hz for S seconds, every tick one TruthFrame of R bodies, a
Clock, R Motors and R Status (status every tick by default: the worst case,
real agents send it at 10 Hz).

It prints what arrived and what was recorded (read back from the .rrd), the
observer's CPU seconds (whole process, and its recorder worker thread alone)
against the bare subscriber's, and real-time factors: simulated seconds per
CPU second of the observer process and of its worker (> 1 means it keeps up
with headroom; the Zenoh callbacks run on other threads, the worker is the
one thread that must not fall behind).

    .venv/bin/python benchmarks/observer.py [--robots 20] [--rate-hz 100] [--seconds 10]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import zenoh

from cobot import net, wire
from cobot.vehicle import space_cobot

REPO = Path(__file__).resolve().parents[1]
BOX_MIN, BOX_MAX = (-4.0, -3.0, -1.0), (4.0, 3.0, 5.0)


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != net.CONFIG_ENV}
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _start(args: list[str], log_path: Path) -> subprocess.Popen[bytes]:
    log = open(log_path, "wb")  # noqa: SIM115 - the child owns it
    return subprocess.Popen(
        [sys.executable, *args], cwd=REPO, env=_env(), stdout=log, stderr=subprocess.STDOUT
    )


def _wait_for(path: Path, word: str, proc: subprocess.Popen[bytes], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and word in path.read_text(errors="replace"):
            return
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    raise RuntimeError(f"{path.name}: no {word!r}:\n{path.read_text(errors='replace')[-2000:]}")


def _stop(proc: subprocess.Popen[bytes]) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


# ---------------------------------------------------------------------------
# The baseline: decode and count, nothing else
# ---------------------------------------------------------------------------


def bare_subscriber(endpoint: str, root: str, out: str) -> None:
    keys = wire.Keys(root)
    counter = net.DropCounter()
    counts: dict[str, int] = defaultdict(int)
    lock = threading.Lock()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())

    def handler(kind: str):  # noqa: ANN202 - a closure
        def h(key: str, msg: wire.Message) -> None:
            with lock:
                counts[kind] += 1

        return h

    cfg = net.NetConfig(mode="client", connect=(endpoint,))
    with net.open_session(cfg) as session:
        subs = [
            session.declare_subscriber(key, net.guarded(handler(kind), cls, counter))
            for kind, key, cls in (
                ("truth", keys.truth_frame(), wire.TruthFrame),
                ("clock", keys.clock(), wire.Clock),
                ("motors", keys.motors_all(), wire.Motors),
                ("status", keys.status_all(), wire.Status),
                ("event", keys.events(), wire.Event),
            )
        ]
        cpu0 = time.process_time()
        print("bare subscriber: ready", flush=True)
        while not stop.wait(0.2):
            pass
        for s in subs:
            s.undeclare()
    Path(out).write_text(
        json.dumps({"counts": dict(counts), "process_cpu_s": time.process_time() - cpu0})
    )


# ---------------------------------------------------------------------------
# The played simulator and agents
# ---------------------------------------------------------------------------


def play(
    session: zenoh.Session,
    keys: wire.Keys,
    robots: int,
    rate_hz: float,
    seconds: float,
    status_every: int,
) -> dict[str, object]:
    ids = [f"r{i}" for i in range(robots)]
    block = zenoh.CongestionControl.BLOCK
    p_truth = session.declare_publisher(keys.truth_frame(), congestion_control=block)
    p_clock = session.declare_publisher(keys.clock(), congestion_control=block)
    p_motors = [session.declare_publisher(keys.motors(r), congestion_control=block) for r in ids]
    p_status = [session.declare_publisher(keys.status(r), congestion_control=block) for r in ids]
    rng = np.random.default_rng(0)
    ticks = round(seconds * rate_hz)
    dt = 1.0 / rate_hz
    zeros = np.zeros((robots, 3))
    sent: dict[str, int] = defaultdict(int)
    late = 0
    t0 = time.perf_counter()
    for k in range(ticks):
        due = t0 + k * dt
        wait = due - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        elif wait < -dt:
            late += 1
        t = k * dt
        q = rng.normal(size=(robots, 4))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        frame = wire.TruthFrame(
            tick=k,
            time_s=t,
            body_ids=ids,
            position_m=rng.uniform(BOX_MIN, BOX_MAX, size=(robots, 3)),
            quat_wxyz=q,
            velocity_m_s=zeros,
            omega_rad_s=zeros,
        )
        p_truth.put(wire.encode(frame))
        p_clock.put(wire.encode(wire.Clock(tick=k, time_s=t, mode="lockstep", dt_s=dt)))
        sent["truth"] += 1
        sent["clock"] += 1
        u = rng.uniform(-1, 1, size=(robots, 6))
        for j, r in enumerate(ids):
            p_motors[j].put(wire.encode(wire.Motors(robot_id=r, tick=k, commands=u[j])))
        sent["motors"] += robots
        if k % status_every == 0:
            for j, r in enumerate(ids):
                st = wire.Status(
                    robot_id=r,
                    time_s=t,
                    tick=k,
                    mode="goto",
                    goal_position_m=(1.0, 2.0, 3.0),
                    position_error_m=abs(u[j, 0]),
                    attitude_error_rad=abs(u[j, 1]),
                    saturation=abs(u[j, 2]),
                    goal_state="active",
                )
                p_status[j].put(wire.encode(st))
            sent["status"] += robots
    wall = time.perf_counter() - t0
    for p in (p_truth, p_clock, *p_motors, *p_status):
        p.undeclare()
    return {"sent": dict(sent), "wall_s": wall, "late_ticks": late}


def _rrd_rows(path: Path, entity: str, component: str) -> int:
    from rerun.chunk import RrdReader

    n = 0
    for chunk in RrdReader(path).stream().to_chunks():
        if chunk.entity_path == entity and not chunk.is_static:
            b = chunk.to_record_batch()
            if component in b.schema.names:
                n += b.num_rows
    return n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, default=20)
    ap.add_argument("--rate-hz", type=float, default=100.0)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--status-every", type=int, default=1, help="status every N ticks")
    ap.add_argument("--observe-rate", type=float, default=50.0, help="the observer's --rate")
    ap.add_argument("--bare-subscriber", nargs=3, metavar=("ENDPOINT", "ROOT", "OUT"))
    a = ap.parse_args()
    if a.bare_subscriber:
        bare_subscriber(*a.bare_subscriber)
        return

    keys = wire.Keys("bench_observe")
    ids = [f"r{i}" for i in range(a.robots)]
    bodies = tuple(
        wire.BodyInfo(
            body_id=r,
            kind="robot",
            position_m=(0.0, 0.0, 0.0),
            quat_wxyz=(1.0, 0.0, 0.0, 0.0),
            vehicle=space_cobot(),
        )
        for r in ids
    )
    reply = wire.WorldReply(
        ok=True,
        bodies=bodies,
        module_min_m=BOX_MIN,
        module_max_m=BOX_MAX,
        control_period_s=1.0 / a.rate_hz,
    )
    endpoint = net.tcp_endpoint(net.free_tcp_port())
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        rrd, stats_path, bare_out = tmp / "bench.rrd", tmp / "stats.json", tmp / "bare.json"
        procs: list[subprocess.Popen[bytes]] = []
        try:
            router = _start(
                ["-m", "launch.cli", "router", "--listen", endpoint], tmp / "router.log"
            )
            procs.append(router)
            _wait_for(tmp / "router.log", "ready", router, 30)
            counter = net.DropCounter()
            cfg = net.NetConfig(mode="client", connect=(endpoint,))
            with net.open_session(cfg) as session:
                queryable = session.declare_queryable(
                    keys.world_view(),  # the observer describes on sim/world/describe
                    net.guarded_queryable(lambda k, r: reply, wire.WorldRequest, counter),
                )
                observer = _start(
                    [
                        "-m",
                        "launch.cli",
                        "observe",
                        "--connect",
                        endpoint,
                        "--key-root",
                        keys.root,
                        "--save",
                        str(rrd),
                        "--rate",
                        str(a.observe_rate),
                        "--stats",
                        str(stats_path),
                    ],
                    tmp / "observer.log",
                )
                procs.append(observer)
                bare = _start(
                    [__file__, "--bare-subscriber", endpoint, keys.root, str(bare_out)],
                    tmp / "bare.log",
                )
                procs.append(bare)
                _wait_for(tmp / "observer.log", "ready", observer, 60)
                _wait_for(tmp / "bare.log", "ready", bare, 60)
                time.sleep(0.5)  # subscriptions reach the router
                played = play(session, keys, a.robots, a.rate_hz, a.seconds, a.status_every)
                sent = played["sent"]

                def received() -> dict[str, int]:
                    try:
                        c = json.loads(stats_path.read_text())["counts"]
                    except (OSError, ValueError, KeyError):
                        return {}
                    return {k: v["received"] for k, v in c.items() if v["received"]}

                # Wait (bounded) until the observer has everything, then stop both.
                t_end = time.perf_counter()
                while received() != sent and time.perf_counter() - t_end < 20:
                    time.sleep(0.1)
                drain_s = time.perf_counter() - t_end
                rc_obs = _stop(observer)
                rc_bare = _stop(bare)
                queryable.undeclare()
        finally:
            for p in reversed(procs):
                _stop(p)
        stats = json.loads(stats_path.read_text())
        bare_stats = json.loads(bare_out.read_text())
        truth_rows = _rrd_rows(rrd, "/world/robots/r0", "Transform3D:translation")
        motor_rows = _rrd_rows(rrd, "/plots/r0/rotor_u", "Scalars:scalars")
        rrd_mb = rrd.stat().st_size / 1e6

    sim_s = a.seconds
    total_sent = sum(sent.values())
    print(
        f"{a.robots} robots x {a.rate_hz:g} Hz x {a.seconds:g} s over Zenoh "
        f"(status every {a.status_every} tick(s)); observer --rate {a.observe_rate:g}"
    )
    print(
        f"published {total_sent} messages in {played['wall_s']:.2f} s wall "
        f"({total_sent / played['wall_s']:.0f}/s; {played['late_ticks']} ticks > 1 period late)"
    )
    print(f"  sent      {sent}")
    got = {k: v["received"] for k, v in stats["counts"].items() if v["received"]}
    print(f"  observer  received {got}  (caught up {drain_s:.2f} s after the last publish)")
    print(f"  bare sub  received {bare_stats['counts']}")
    logged = {k: v["logged"] for k, v in stats["counts"].items()}
    print(
        f"  observer  logged {logged}; dropped {sum(stats['dropped'].values())}, "
        f"queue overflow {stats['queue_overflow']}, queue high-water {stats['queue_high_water']}"
    )
    expected_rows = round(sim_s * min(a.observe_rate, a.rate_hz))
    print(
        f"  .rrd {rrd_mb:.1f} MB: r0 poses {truth_rows}, r0 rotor_u rows {motor_rows} "
        f"(expected {expected_rows} each at {min(a.observe_rate, a.rate_hz):g} Hz); "
        f"{stats['recorder_sends']} send_columns calls"
    )
    obs_cpu, worker_cpu, bare_cpu = (
        stats["process_cpu_s"],
        stats["worker_cpu_s"],
        bare_stats["process_cpu_s"],
    )
    print(
        f"CPU s: observer process {obs_cpu:.2f} (worker thread {worker_cpu:.2f}), "
        f"bare subscriber {bare_cpu:.2f}; observer / bare = {obs_cpu / bare_cpu:.2f}x"
    )
    print(
        f"real-time factor (sim s per CPU s): observer process {sim_s / obs_cpu:.1f}, "
        f"worker thread {sim_s / worker_cpu:.1f}, bare subscriber {sim_s / bare_cpu:.1f}"
    )
    kept_up = got == sent and stats["queue_overflow"] == 0 and truth_rows == expected_rows
    print(f"kept up: {'yes' if kept_up else 'NO'} (exit codes observer {rc_obs}, bare {rc_bare})")


if __name__ == "__main__":
    main()
