"""The coordination traffic per tick grows with N, not N squared (issue 12).

Two short lockstep runs, of 2 and of 6 robots in a row close enough to sense each
other (as separate agent processes). The protocol says, per tick and robot: the
simulator publishes one ``Sensors`` (which carries the robot's neighbours) and
receives one ``Motors``; an agent receives its own ``Sensors`` and nothing else
per tick (events, liveliness and stack allocations are rare or absent here;
``RobotState`` only goes out at the status rate, for observers, and no agent
subscribes to it). So what each agent receives per tick is 1 whatever N is, and
the router forwards about 2 N messages per tick; with every agent listening to
every other's state (the protocol before), an agent would receive N per tick.

A subscriber on ``<root>/**`` counts what is published on the lockstep path, the
agents' own counters (``received``) what each is handed. The same runs are the
multi-robot determinism check: the truth over the wire equals the in-process run
fed the same sensed neighbours, tick for tick.
"""

from __future__ import annotations

import threading
from collections import Counter
from pathlib import Path

import pytest
import zenoh
from conftest import leftovers
from test_e2e_runtime import (
    KEYS,
    STEP_TIMEOUT_MS,
    assert_same_flight,
    fly_in_process,
    open_client,
    stopped_stats,
)

from cobot import net
from launch.run import RunOptions, run_scenario

#: Events an agent may get in a short run besides one Sensors per tick (spawns,
#: the end of the run): a handful, not one per tick.
RARE_MESSAGES = 10
#: Longest start-up of the agents, s (not a speed bound: a loaded machine is slow).
START_TIMEOUT_S = 300.0


def crowd(path: Path, n: int) -> Path:
    """``n`` robots 0.7 m apart along x, each holding its start for 0.8 s."""
    lines = [
        f'name = "row{n}"',
        "duration_s = 3.0",
        "seed = 4",
        "[world]",
        'noise = "none"',
    ]
    for i in range(n):
        x = -0.35 * (n - 1) + 0.7 * i
        lines += [
            "[[robots]]",
            f'id = "r{i}"',
            f"position_m = [{x:.2f}, 0.0, 1.0]",
            "[[robots.goals]]",
            f"position_m = [{x:.2f}, 0.0, 1.0]",
            "tolerance_m = 0.05",
            "hold_s = 0.8",  # the run ends when every goal is reached: about 80 ticks
        ]
    path.write_text("\n".join(lines) + "\n")
    return path


class KeyCounter:
    """Counts every sample under the fleet's root, by topic."""

    def __init__(self) -> None:
        self.by_topic: Counter[str] = Counter()
        self._lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        try:
            topic = KEYS.parse(str(sample.key_expr)).topic
        except Exception:
            topic = "?"
        with self._lock:
            self.by_topic[topic] += 1


def one_run(tmp_path: Path, n: int, no_orphans: object) -> tuple[float, dict[str, float]]:
    """Received per agent per tick (the largest over the agents), and what was
    published per tick and robot, by topic."""
    path = crowd(tmp_path / f"row{n}.toml", n)
    port = net.free_tcp_port()
    counter = KeyCounter()
    log_dir = tmp_path / f"logs{n}"
    # Start-up is generous: at load 30 niced agent processes got under 1 s of CPU
    # in their first minute (six of them missed the default 60 s).
    opts = RunOptions(
        log_dir=log_dir,
        step_timeout_ms=STEP_TIMEOUT_MS,
        port=port,
        keep_truth=True,
        start_timeout_s=START_TIMEOUT_S,
    )
    box: dict[str, object] = {}

    def run() -> None:
        box["result"] = run_scenario(path, opts)

    runner = threading.Thread(target=run)
    runner.start()
    try:
        with open_client(net.tcp_endpoint(port)) as s:
            sub = s.declare_subscriber(f"{KEYS.root}/**", counter)
            runner.join(600)
            sub.undeclare()
    finally:
        runner.join(600)
    result = box["result"]
    assert result.ok, result.table()  # type: ignore[attr-defined]
    assert leftovers(no_orphans) == []
    truth = result.truth  # type: ignore[attr-defined]
    assert_same_flight(truth, fly_in_process(path, len(truth)))
    per_agent = []
    for i in range(n):
        st = stopped_stats(log_dir / f"agent-r{i}.log", f"cobot agent r{i}: stopped")
        assert st["ticks"] > 50 and st["dropped"] == 0, st
        assert st["received"] - st["ticks"] <= RARE_MESSAGES, (f"r{i}", st)
        per_agent.append(st["received"] / st["ticks"])
    ticks = len(truth)
    published = {t: c / (ticks * n) for t, c in counter.by_topic.items()}
    return max(per_agent), published


@pytest.mark.timeout(1200)
def test_traffic_per_tick_and_robot_is_flat_in_n(tmp_path, no_orphans):
    figures = {n: one_run(tmp_path, n, no_orphans) for n in (2, 6)}
    print(figures)  # in the test log: handed per agent and tick, published per robot and tick
    for n, (received, published) in figures.items():
        # one Sensors and one Motors per robot and tick: the subscriber joined a
        # little after tick 0 and left a little before the end (a few ticks' worth)
        # start-up repeats give a little over 1; N^2 traffic would be 2x at N=2
        assert 0.9 <= published["sensors"] <= 1.10, (n, published)
        assert 0.9 <= published["motors"] <= 1.05, (n, published)
        assert received <= 1.0 + RARE_MESSAGES / 50, (n, received)
    # flat in N: 6 robots cost each agent what 2 do (N squared would be 3x)
    assert figures[6][0] <= 1.1 * figures[2][0], figures
