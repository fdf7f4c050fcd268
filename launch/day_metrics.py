"""A long day's success criteria and figures (pure, over the run's records; issue 11).

Inputs: the run's task records (:class:`launch.fleet_run.TaskResult`: kind,
source ``client`` or the fleet's own ``battery``, state, submit / assigned / end
sim times, robot) and robot status samples (:class:`RobotSample`: sim time,
state of charge, mode, whether it flies a task), which
:class:`launch.fleet_run.FleetWatch` keeps once per :data:`SAMPLE_EVERY_S`.

Figures, over the window from the first submit to the last end (or given):

- **throughput**: client tasks done per hour of sim time;
- **wait p50 / p95**: submit to first assigned (sim s) of the client tasks; one
  never assigned counts with its wait so far (submit to the window's end: a lower
  bound);
- **utilisation**: per robot, the share of the window it spent on client tasks
  (assigned to ended, the time it was committed to them), and the fleet's mean;
- **time charging**: per robot, the sampled time in mode ``charging`` (each sample
  stands for the time to the next);
- **energy per task**: energy drawn from the batteries, ``sum C (soc_k - soc_k+1)``
  over every *drop* between consecutive samples of a robot (a charge is not a
  negative draw), over the client tasks done;
- **lowest battery**: the smallest state of charge sampled, which robot, when.

**Criteria** (:func:`verdict`): every client task done (and, when the launcher
judged its pose, within tolerance), no robot ever at an empty battery
(``soc <= EMPTY_SOC``), no charging task of the fleet failed.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

#: A battery at or under this state of charge is empty.
EMPTY_SOC = 1e-6
#: Sim seconds between two kept status samples of one robot.
SAMPLE_EVERY_S = 1.0


class TaskRecord(Protocol):
    """What the figures read of a task (``launch.fleet_run.TaskResult`` has it)."""

    task_id: str | None
    kind: str
    state: str
    source: str
    robot_id: str | None
    submit_s: float | None
    assigned_s: float | None
    done_s: float | None
    wait_s: float | None
    judged: bool | None


@dataclass(frozen=True)
class RobotSample:
    """One robot's status at sim time ``t_s``: state of charge (None: unknown), mode,
    and whether it was flying a task."""

    robot_id: str
    t_s: float
    soc: float | None
    mode: str
    busy: bool = False


@dataclass(frozen=True)
class DayMetrics:
    """The day's figures (see the module docstring); times in sim s, energy in J."""

    window_s: float
    client_total: int
    client_done: int
    throughput_per_h: float
    wait_p50_s: float | None
    wait_p95_s: float | None
    utilisation: Mapping[str, float]
    utilisation_mean: float
    charging_s: Mapping[str, float]
    energy_drawn_j: float
    energy_per_task_j: float | None
    lowest_soc: float | None
    lowest_robot: str | None
    lowest_t_s: float | None
    emptied: tuple[str, ...]
    charge_tasks: int
    charge_failed: tuple[str, ...]
    not_done: tuple[str, ...] = field(default=())

    def lines(self) -> list[str]:
        """The summary's day lines."""
        f = _fmt
        low = (
            "-"
            if self.lowest_soc is None
            else f"{self.lowest_soc:.3f} ({self.lowest_robot} at {self.lowest_t_s:.0f} s)"
        )
        return [
            f"day: {self.client_done}/{self.client_total} tasks done in {self.window_s:.0f} s: "
            f"throughput {self.throughput_per_h:.1f} tasks/h, wait p50 {f(self.wait_p50_s)} s "
            f"p95 {f(self.wait_p95_s)} s",
            f"day: utilisation {self.utilisation_mean:.2f} ("
            + ", ".join(f"{r} {u:.2f}" for r, u in sorted(self.utilisation.items()))
            + "), time charging "
            + ", ".join(f"{r} {s:.0f} s" for r, s in sorted(self.charging_s.items())),
            f"day: energy per task {f(self.energy_per_task_j, 0)} J (drawn "
            f"{self.energy_drawn_j:.0f} J), lowest battery {low}, emptied "
            f"{', '.join(self.emptied) or 'none'}, charging tasks {self.charge_tasks} "
            f"(failed {', '.join(self.charge_failed) or 'none'})",
        ]


def _fmt(x: float | None, digits: int = 1) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def percentile(values: Sequence[float], q: float) -> float | None:
    """The ``q``-th percentile (0-100, linear interpolation) of ``values`` (None: empty)."""
    return None if not values else float(np.percentile(np.asarray(values, float), q))


def _by_robot(samples: Iterable[RobotSample]) -> dict[str, list[RobotSample]]:
    out: dict[str, list[RobotSample]] = {}
    for s in samples:
        out.setdefault(s.robot_id, []).append(s)
    for v in out.values():
        v.sort(key=lambda s: s.t_s)
    return out


def day_metrics(
    tasks: Sequence[TaskRecord],
    samples: Iterable[RobotSample],
    capacity_j: Mapping[str, float],
    window_s: tuple[float, float] | None = None,
) -> DayMetrics:
    """The day's figures from its task records and status samples.

    Parameters
    ----------
    tasks : every task of the run (client and the fleet's own).
    samples : robot status samples, any order.
    capacity_j : robot id -> battery capacity (J).
    window_s : (start, end) sim s; default first submit to last end (or sample).
    """
    by = _by_robot(samples)
    client = [t for t in tasks if t.source == "client"]
    own = [t for t in tasks if t.source != "client"]
    if window_s is None:
        starts = [t.submit_s for t in tasks if t.submit_s is not None]
        ends = [t.done_s for t in tasks if t.done_s is not None]
        ends += [v[-1].t_s for v in by.values() if v]
        t0 = min(starts) if starts else 0.0
        window_s = (t0, max([t0, *ends]))
    t0, t1 = window_s
    span = max(t1 - t0, 1e-9)
    done = [t for t in client if t.state == "done" and t.judged is not False]
    waits = []
    for t in client:
        if t.wait_s is not None:
            waits.append(t.wait_s)
        elif t.submit_s is not None and t.assigned_s is None:
            waits.append(max(0.0, t1 - t.submit_s))  # never assigned: its wait so far
    busy: dict[str, float] = {r: 0.0 for r in capacity_j}
    for t in client:
        if t.robot_id is not None and t.assigned_s is not None:
            end = t.done_s if t.done_s is not None else t1
            busy[t.robot_id] = busy.get(t.robot_id, 0.0) + max(0.0, end - t.assigned_s)
    util = {r: b / span for r, b in busy.items()}
    charging: dict[str, float] = {r: 0.0 for r in capacity_j}
    drawn = 0.0
    lowest: tuple[float, str, float] | None = None
    emptied = set()
    for rid, ss in by.items():
        for a, b in zip(ss, ss[1:], strict=False):
            if a.mode == "charging":
                charging[rid] = charging.get(rid, 0.0) + (b.t_s - a.t_s)
            if a.soc is not None and b.soc is not None and b.soc < a.soc:
                drawn += (a.soc - b.soc) * capacity_j.get(rid, 0.0)
        for s in ss:
            if s.soc is None:
                continue
            if lowest is None or s.soc < lowest[0]:
                lowest = (s.soc, rid, s.t_s)
            if s.soc <= EMPTY_SOC:
                emptied.add(rid)
    charge_failed = tuple(
        sorted(str(t.task_id) for t in own if t.kind == "dock" and t.state == "failed")
    )
    not_done = tuple(
        sorted(str(t.task_id or "?") for t in client if t.state != "done" or t.judged is False)
    )
    return DayMetrics(
        window_s=span,
        client_total=len(client),
        client_done=len(done),
        throughput_per_h=len(done) * 3600.0 / span,
        wait_p50_s=percentile(waits, 50),
        wait_p95_s=percentile(waits, 95),
        utilisation=util,
        utilisation_mean=sum(util.values()) / len(util) if util else 0.0,
        charging_s=charging,
        energy_drawn_j=drawn,
        energy_per_task_j=drawn / len(done) if done else None,
        lowest_soc=None if lowest is None else lowest[0],
        lowest_robot=None if lowest is None else lowest[1],
        lowest_t_s=None if lowest is None else lowest[2],
        emptied=tuple(sorted(emptied)),
        charge_tasks=sum(t.kind == "dock" for t in own),
        charge_failed=charge_failed,
        not_done=not_done,
    )


def verdict(m: DayMetrics) -> tuple[bool, str]:
    """Whether the day passes (every task done, no battery emptied, no charging task
    failed) and why not."""
    why = []
    if m.not_done:
        more = "..." if len(m.not_done) > 8 else ""
        why.append(f"tasks not done: {', '.join(m.not_done[:8])}{more}")
    if m.emptied:
        why.append(f"battery emptied: {', '.join(m.emptied)}")
    if m.charge_failed:
        why.append(f"charging tasks failed: {', '.join(m.charge_failed)}")
    if not why:
        return (
            True,
            f"the day passes: {m.client_done} tasks, lowest battery {_fmt(m.lowest_soc, 3)}",
        )
    return False, "; ".join(why)


def keep_sample(
    last: Mapping[str, float], robot_id: str, t_s: float, every_s: float = SAMPLE_EVERY_S
) -> bool:
    """Whether a status at ``t_s`` is kept (the robot's first, or ``every_s`` after the
    last kept one; an earlier time is a restarted simulator: kept)."""
    prev = last.get(robot_id)
    return prev is None or t_s >= prev + every_s - 1e-9 or t_s < prev - math.ulp(prev)
