"""``Agent._step`` per tick in-process: this tree's agent against a baseline commit, same run.

What the agent adds around ``Autopilot.update`` each tick (the stack follower,
the task desk's per-tick pieces, the snapshot, the neighbour gather, building
and putting ``RobotState`` and ``Motors``), without the transport's noise:
each variant runs in its own process with the baseline's (``git archive`` of
``cobot``, ``robot_agent`` and ``sim``) or this tree's packages first on
``PYTHONPATH``, builds a real :class:`robot_agent.agent.Agent` on a Zenoh peer
session of its own (loopback, nobody else on its key root: the puts go
nowhere, nobody answers its describe, which costs 2 s at start) and calls its
``_step`` directly on the same recorded ``Sensors`` of a one-robot world
(paper noise, a held robot flown by an in-process autopilot), open loop.

The processes alternate for ``--rounds`` rounds; each reports the median and
mean time per step of its best of ``--repeats`` passes over the ticks; the
table gives the median over the rounds and the ratio baseline / new, for the
whole step and for the agent's own part of it (the step less the autopilot
update and the two puts, timed inside: the part the agent's code decides).

    .venv/bin/python benchmarks/agent_step.py [--rounds 5] [--repeats 3] [--ticks 1500]
        [--baseline 57b8bb0]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path
from typing import Any

from _baseline import alternate

ROBOT = "r0"
#: Per step: all of it (median, mean), and the agent's own part (step less the
#: autopilot update and the two puts; its 10th percentile is the least disturbed).
STATS = ("p50", "mean", "own p10", "own p50")


def sensors_stream(ticks: int) -> list[bytes]:
    """Encoded Sensors of a one-robot world whose robot holds (in-process autopilot)."""
    from cobot import wire
    from cobot.vehicle import space_cobot
    from robot_agent.agent import state_from_sensors
    from robot_agent.autopilot import Autopilot, AutopilotParams
    from sim.config import WorldConfig
    from sim.world import World

    world = World(WorldConfig(noise="paper", seed=3))
    world.add_robot(ROBOT, space_cobot(), (0.0, 0.0, 1.0))
    ap = Autopilot(
        world.vehicle(ROBOT),
        AutopilotParams(),
        world.config.module,
        control_period_s=world.config.control_period_s,
    )
    ap.hold()
    out = []
    for _ in range(ticks):
        b = world.sensors_batch()
        msg = wire.Sensors(
            robot_id=ROBOT,
            tick=world.tick,
            time_s=world.time_s,
            position_m=tuple(b.position_m[0].tolist()),
            velocity_m_s=tuple(b.velocity_m_s[0].tolist()),
            quat_wxyz=tuple(b.quat_wxyz[0].tolist()),
            omega_rad_s=tuple(b.omega_rad_s[0].tolist()),
        )
        out.append(wire.encode(msg))
        cmd = ap.update(msg.time_s, state_from_sensors(msg), None, None).commands
        world.step({ROBOT: cmd})
    return out


class _TimedPut:
    """A publisher whose ``put`` time is added to ``sink[0]``."""

    def __init__(self, pub: Any, sink: list[float]) -> None:
        self._pub, self._sink = pub, sink

    def put(self, data: bytes) -> None:
        t0 = time.perf_counter()
        self._pub.put(data)
        self._sink[0] += time.perf_counter() - t0

    def undeclare(self) -> None:
        self._pub.undeclare()


def _time_inner(agent: Any) -> list[float]:
    """Time the agent's autopilot update and its two puts into the returned cell (what
    is left of a step is the agent's own work: the rooms, the messages built)."""
    cell = [0.0]
    update = agent.autopilot.update

    def timed_update(*args: object, **kwargs: object) -> object:
        t0 = time.perf_counter()
        try:
            return update(*args, **kwargs)
        finally:
            cell[0] += time.perf_counter() - t0

    agent.autopilot.update = timed_update
    agent._pub_state = _TimedPut(agent._pub_state, cell)
    agent._pub_motors = _TimedPut(agent._pub_motors, cell)
    return cell


def worker(repeats: int, ticks: int) -> None:
    """Time ``Agent._step`` with whatever ``robot_agent`` is first on the path; print JSON."""
    import robot_agent
    from cobot import net, wire
    from cobot.vehicle import space_cobot
    from robot_agent.agent import Agent, AgentOptions
    from sim.config import WorldConfig

    stream = sensors_stream(ticks)
    cfg = WorldConfig()
    keys = wire.Keys(f"bench-step-{os.getpid()}")
    best = dict.fromkeys(STATS, float("inf"))
    with net.open_session(net.NetConfig(mode="peer", connect=())) as session:
        for _ in range(repeats):
            agent = Agent(
                session,
                keys,
                AgentOptions(robot_id=ROBOT, neighbour_wait_ms=0.0),
                space_cobot(),
                cfg.module,
                cfg.control_period_s,
            )
            inner = _time_inner(agent)
            msgs = [wire.decode(wire.Sensors, d) for d in stream]
            times, own = [], []
            pc = time.perf_counter
            for msg in msgs:
                inner[0] = 0.0
                t0 = pc()
                agent._step(msg)
                dt = pc() - t0
                times.append(dt)
                own.append(dt - inner[0])
            agent.close()
            n0 = len(times) // 5  # past the start and the settle
            steady, own = times[n0:], sorted(own[n0:])
            best["p50"] = min(best["p50"], statistics.median(steady) * 1e6)
            best["mean"] = min(best["mean"], statistics.fmean(steady) * 1e6)
            best["own p10"] = min(best["own p10"], own[len(own) // 10] * 1e6)
            best["own p50"] = min(best["own p50"], statistics.median(own) * 1e6)
    out = {**best, "_from": str(Path(robot_agent.__file__).parent)}
    print(json.dumps(out))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5, help="alternating rounds per variant")
    ap.add_argument("--repeats", type=int, default=3, help="passes per round (best taken)")
    ap.add_argument("--ticks", type=int, default=1500, help="recorded ticks per pass")
    ap.add_argument("--baseline", default="57b8bb0", help="git revision of the baseline")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        worker(a.repeats, a.ticks)
        return
    if a.rounds < 1 or a.repeats < 1 or a.ticks < 10:
        ap.error("--rounds and --repeats must be >= 1, --ticks >= 10")
    args = ("--repeats", str(a.repeats), "--ticks", str(a.ticks))
    packages = ("cobot", "robot_agent", "sim")
    runs = alternate(__file__, a.baseline, packages, a.rounds, args, "agent-step-baseline-")
    load = os.getloadavg()[0]
    print(
        f"Agent._step per tick (held robot, paper noise, no neighbours), median over "
        f"{a.rounds} alternating rounds (best of {a.repeats} passes of {a.ticks} ticks); "
        f"{os.cpu_count()} cores, 1-min load {load:.1f}"
    )
    print(f"{'statistic':10} {'baseline us':>12} {'new us':>8} {'baseline/new':>13}")
    for k in STATS:
        b = statistics.median(x[k] for x in runs["baseline"])
        n = statistics.median(x[k] for x in runs["new"])
        print(f"{k:10} {b:12.1f} {n:8.1f} {b / n:12.2f}x")


if __name__ == "__main__":
    main()
