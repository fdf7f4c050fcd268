"""What a ``cobot run`` reports: per goal, per robot, per run (a table and JSON)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

from cobot import wire
from launch.fleet_run import (
    FleetSummary,
)

#: Events a run reports apart: couplings and batteries.
COUPLING_EVENTS = ("coupled", "uncoupled")
BATTERY_EVENTS = ("battery_empty", "battery_full", "charging_started", "charging_stopped")
#: Port distance at which the simulator couples, unless the scenario's [world] says.
DEFAULT_COUPLE_DISTANCE_M = 0.03


@dataclass
class GoalResult:
    """How one goal of a route went. ``position_error_m`` is the ground truth's error
    when it was judged: for a goto the distance to the goal, for a dock the distance
    between the two coupled ports."""

    index: int
    position_m: list[float] | None
    attitude_deg: list[float]
    reached: bool = False
    reached_at_s: float | None = None
    position_error_m: float | None = None  # ground truth when the agent said reached
    attitude_error_deg: float | None = None
    kind: str = "goto"
    target: str | None = None
    failed: str | None = None  # why the goal cannot be reached any more


@dataclass
class RobotResult:
    robot_id: str
    goals: list[GoalResult]
    final_position_error_m: float | None = None  # truth vs the last goal (a goto) at the end
    final_attitude_error_deg: float | None = None
    status_mode: str | None = None
    alive_at_end: bool = True
    final_battery_soc: float | None = None  # the agent's last Status.battery_soc
    min_battery_soc: float | None = None

    @property
    def reached(self) -> int:
        return sum(g.reached for g in self.goals)


@dataclass
class RunResult:
    scenario: str
    ok: bool
    reason: str
    sim_time_s: float
    wall_time_s: float
    ticks: int
    robots: list[RobotResult]
    min_separation_m: float | None  # closest approach of two robot centres (truth)
    events: list[dict[str, object]] = field(default_factory=list)
    log_dir: str | None = None
    dropped: dict[str, int] = field(default_factory=dict)  # director: malformed, per key
    truth: list[wire.TruthFrame] | None = None  # every frame, with RunOptions.keep_truth
    couplings: list[dict[str, object]] = field(default_factory=list)  # coupled / uncoupled
    battery_events: list[dict[str, object]] = field(default_factory=list)
    # each dock station's last status: state, power, per-robot shares, energy totals
    docks: dict[str, dict[str, object]] = field(default_factory=dict)
    fleet: FleetSummary | None = None  # a scenario with fleet tasks: how they went
    stop_signal: int | None = None  # SIGINT / SIGTERM number when a signal ended the run

    def to_json(self) -> dict[str, object]:
        d = asdict(replace(self, truth=None))
        d.pop("truth")
        for r, rr in zip(d["robots"], self.robots, strict=True):
            r["goals_reached"] = rr.reached
            r["goals_total"] = len(rr.goals)
        return d

    def table(self) -> str:
        lines = [
            f"scenario {self.scenario}: {'OK' if self.ok else 'FAILED'} ({self.reason})",
            f"simulated {self.sim_time_s:.2f} s in {self.wall_time_s:.1f} s wall, "
            f"{self.ticks} ticks"
            + (
                ""
                if self.min_separation_m is None
                else f", closest robots {self.min_separation_m:.3f} m"
            ),
        ]
        if self.fleet is not None and not any(r.goals for r in self.robots):
            lines += self._fleet_robot_lines(self.fleet)
        else:
            lines += self._robot_lines()
        if self.couplings or self.battery_events:
            n = {k: 0 for k in (*COUPLING_EVENTS, *BATTERY_EVENTS)}
            for e in (*self.couplings, *self.battery_events):
                n[str(e["kind"])] += 1
            lines.append("events: " + ", ".join(f"{k} {v}" for k, v in n.items() if v))
        for d, st in self.docks.items():
            lines.append(
                f"dock {d}: {st['state']}, energy supplied {st['energy_supplied_j']:.0f} J = "
                f"stored {st['energy_stored_j']:.0f} + lost in links {st['energy_lost_j']:.0f}"
                f" + used by the docked robots {st['energy_consumed_j']:.0f}"
                f" (unexplained {st['balance_j']:.2g} J)"
            )
        if self.fleet is not None:
            lines += self.fleet.lines()
        return "\n".join(lines)

    def _robot_lines(self) -> list[str]:
        """Per robot, its scenario goals: reached, final errors, battery at the end."""
        lines = [
            f"{'robot':<12}{'goals':>8}{'final pos err m':>17}{'final att err deg':>19}"
            f"{'last reached s':>16}{'battery':>9}"
        ]
        for r in self.robots:
            last = max(
                (g.reached_at_s for g in r.goals if g.reached_at_s is not None), default=None
            )
            soc = "-" if r.final_battery_soc is None else f"{100 * r.final_battery_soc:.1f}%"
            lines.append(
                f"{r.robot_id:<12}{f'{r.reached}/{len(r.goals)}':>8}"
                f"{_fmt(r.final_position_error_m, 4):>17}{_fmt(r.final_attitude_error_deg, 2):>19}"
                f"{_fmt(last, 2):>16}{soc:>9}"
            )
            for g in r.goals:
                if g.failed:
                    lines.append(f"  goal {g.index} ({g.kind}) failed: {g.failed}")
        return lines

    def _fleet_robot_lines(self, fleet: FleetSummary) -> list[str]:
        """Per robot, the fleet's work (no scenario goals): tasks it finished, tasks it
        was assigned to (a pair's helper too), battery at the start and the end."""
        lines = [f"{'robot':<12}{'tasks done':>11}{'assigned':>10}{'battery start -> end':>23}"]
        for r in self.robots:
            done = sum(t.state == "done" and t.robot_id == r.robot_id for t in fleet.tasks)
            assigned = sum(r.robot_id in t.robots for t in fleet.tasks)
            soc = fleet.socs.get(r.robot_id)
            bat = "-" if soc is None else f"{100 * soc[0]:.1f}% -> {100 * soc[1]:.1f}%"
            lines.append(f"{r.robot_id:<12}{done:>11}{assigned:>10}{bat:>23}")
        return lines


def _fmt(x: float | None, digits: int) -> str:
    return "-" if x is None else f"{x:.{digits}f}"
