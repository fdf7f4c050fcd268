"""``cobot run SCENARIO``: start a whole fleet, run its script, judge it, stop it.

The launcher starts a router, the simulator server, one agent process per
robot (and the Rerun observer), all on a fresh loopback port, then acts as the
scenario's *director*: it hands each robot its scripted route through
``robot/<id>/task`` queries (the first goal replaces, the rest are queued, so
the agent itself switches goals on its own criterion and a lockstep run is
deterministic), watches the ground truth, and judges every goal on it: a goal
counts as reached when the agent says so *and* the ground truth at that tick is
within the goal's tolerances. It stops when every goal is reached and held,
when the scenario's duration of simulated time is over, when the router, the
simulator or the observer exits, or on Ctrl-C; in every case every child is
stopped (see :mod:`launch.procs`). An agent that exits does not stop the run:
the simulator flies its robot with motors off (after its bounded wait, with a
``robot_timeout`` event) and the others carry on to their goals; the run then
counts as failed.

Agents run with ``--await-task``: the lockstep simulator's tick 0 waits for the
routes, so a run is deterministic and equals an in-process run of the same
World and Autopilots (``RunOptions.keep_truth`` keeps every truth frame to
compare).

Exit status: 0 when every goal was reached, 1 when one was missed or a child
failed, 2 for a bad scenario or argument, 130 on Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from cobot import so3, wire
from cobot.errors import UsageError
from cobot.net import (
    DropCounter,
    NetConfig,
    NoReplyError,
    RemoteError,
    free_tcp_port,
    guarded,
    open_session,
    request,
    tcp_endpoint,
)
from cobot.scenario import RobotSpec, Scenario, ScenarioError, load_scenario
from launch.procs import Child, Supervisor

HELP = "run a fleet scenario: router, simulator, agents, observer; print a summary"
log = logging.getLogger("cobot.run")

PY = [sys.executable, "-m", "launch.cli"]


# ---------------------------------------------------------------------------
# results
# ---------------------------------------------------------------------------


@dataclass
class GoalResult:
    index: int
    position_m: list[float]
    attitude_deg: list[float]
    reached: bool = False
    reached_at_s: float | None = None
    position_error_m: float | None = None  # ground truth when the agent said reached
    attitude_error_deg: float | None = None


@dataclass
class RobotResult:
    robot_id: str
    goals: list[GoalResult]
    final_position_error_m: float | None = None  # truth vs the last goal at the end
    final_attitude_error_deg: float | None = None
    status_mode: str | None = None
    alive_at_end: bool = True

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
            f"{'robot':<12}{'goals':>8}{'final pos err m':>17}{'final att err deg':>19}"
            f"{'last reached s':>16}",
        ]
        for r in self.robots:
            last = max(
                (g.reached_at_s for g in r.goals if g.reached_at_s is not None), default=None
            )
            lines.append(
                f"{r.robot_id:<12}{f'{r.reached}/{len(r.goals)}':>8}"
                f"{_fmt(r.final_position_error_m, 4):>17}{_fmt(r.final_attitude_error_deg, 2):>19}"
                f"{_fmt(last, 2):>16}"
            )
        return "\n".join(lines)


def _fmt(x: float | None, digits: int) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


# ---------------------------------------------------------------------------
# the director
# ---------------------------------------------------------------------------


def _attitude_error_deg(q_wxyz: Sequence[float], goal_q: Sequence[float]) -> float:
    r = so3.quat_to_rot(np.asarray(goal_q)).T @ so3.quat_to_rot(np.asarray(q_wxyz))
    return math.degrees(so3.rotation_angle(r))


class Director:
    """Hands out the scripted routes and judges them on the ground truth."""

    def __init__(
        self, scenario: Scenario, session: object, keys: wire.Keys, keep_truth: bool = False
    ) -> None:
        self.scenario = scenario
        self.session = session
        self.keys = keys
        self.counter = DropCounter(log)  # a Logger: a str here raised inside the callback
        self.lock = threading.Lock()
        self.results = {
            r.id: RobotResult(
                r.id,
                [
                    GoalResult(i, list(g.position_m), list(g.attitude_deg))
                    for i, g in enumerate(r.goals)
                ],
            )
            for r in scenario.robots
        }
        self.robot_ids = [r.id for r in scenario.robots]
        self.truth: deque[wire.TruthFrame] = deque(maxlen=4096)
        # Every frame, in arrival order (one publisher, reliable: tick order).
        self.trajectory: list[wire.TruthFrame] | None = [] if keep_truth else None
        self.latest_truth: wire.TruthFrame | None = None
        self.status: dict[str, wire.Status] = {}
        self.events: list[dict[str, object]] = []
        self.tick = -1
        self.time_s = 0.0
        self.min_sep = math.inf
        self._pending: list[tuple[str, GoalResult, int]] = []  # statuses ahead of truth
        self._subs = [
            session.declare_subscriber(
                keys.truth_frame(), guarded(self._on_truth, wire.TruthFrame, self.counter)
            ),
            session.declare_subscriber(
                keys.status_all(), guarded(self._on_status, wire.Status, self.counter)
            ),
            session.declare_subscriber(
                keys.events(), guarded(self._on_event, wire.Event, self.counter)
            ),
        ]
        self._radius = {r.id: r.vehicle.radius_m for r in scenario.robots}

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass

    # -- callbacks ---------------------------------------------------------
    def _on_truth(self, key: str, frame: wire.TruthFrame) -> None:
        with self.lock:
            self.truth.append(frame)
            if self.trajectory is not None:
                self.trajectory.append(frame)
            self.latest_truth = frame
            self.tick, self.time_s = frame.tick, frame.time_s
            if self._pending:
                due = [p for p in self._pending if p[2] <= frame.tick]
                self._pending = [p for p in self._pending if p[2] > frame.tick]
                for robot_id, g, tick in due:
                    self._judge(robot_id, g, self._truth_at(tick))
            pos = [frame.position_m[i] for i, b in enumerate(frame.body_ids) if b in self._radius]
            if len(pos) >= 2:
                p = np.asarray(pos)
                d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
                d[np.diag_indices(len(p))] = np.inf
                self.min_sep = min(self.min_sep, float(d.min()))

    def _on_status(self, key: str, st: wire.Status) -> None:
        with self.lock:
            self.status[st.robot_id] = st
            res = self.results.get(st.robot_id)
            if res is None or st.goal_state != "reached" or not 1 <= st.goal_seq <= len(res.goals):
                return
            g = res.goals[st.goal_seq - 1]
            if g.reached:
                return
            if st.tick is not None and (
                self.latest_truth is None or self.latest_truth.tick < st.tick
            ):
                # The status overtook the truth frame of its tick: judge it on arrival.
                self._pending.append((st.robot_id, g, st.tick))
                return
            self._judge(st.robot_id, g, self._truth_at(st.tick))

    def _judge(self, robot_id: str, g: GoalResult, frame: wire.TruthFrame | None) -> None:
        """A goal the agent says it reached, checked on the ground truth of that tick."""
        if g.reached or frame is None or robot_id not in frame.body_ids:
            return
        i = frame.body_ids.index(robot_id)
        spec = self.scenario.robot(robot_id).goals[g.index]
        pe = float(np.linalg.norm(np.asarray(frame.position_m[i]) - spec.position_m))
        ae = _attitude_error_deg(frame.quat_wxyz[i], spec.quat_wxyz)
        g.position_error_m, g.attitude_error_deg = pe, ae
        if pe <= spec.tolerance_m and ae <= spec.tolerance_deg:
            g.reached, g.reached_at_s = True, frame.time_s

    def _on_event(self, key: str, ev: wire.Event) -> None:
        with self.lock:
            self.events.append(
                {
                    "kind": ev.kind,
                    "time_s": ev.time_s,
                    "tick": ev.tick,
                    "bodies": list(ev.bodies),
                    "detail": dict(ev.detail),
                }
            )

    def _truth_at(self, tick: int | None) -> wire.TruthFrame | None:
        if tick is None:
            return self.latest_truth
        for f in reversed(self.truth):
            if f.tick <= tick:
                return f
        return None

    # -- script --------------------------------------------------------------
    def send_routes(self, timeout_s: float = 10.0) -> None:
        """Give every robot its whole route (:func:`route_requests`)."""
        for r in self.scenario.robots:
            for i, req in enumerate(route_requests(r)):
                reply = _retry_request(
                    self.session, self.keys.task(r.id), req, wire.TaskReply, timeout_s
                )
                if not reply.ok:
                    raise RuntimeError(f"robot {r.id} refused {req.op} {i}: {reply.reason}")

    def all_reached(self, robot_ids: Iterable[str] | None = None) -> bool:
        """Every goal of ``robot_ids`` (default: every robot) reached."""
        with self.lock:
            ids = self.results.keys() if robot_ids is None else robot_ids
            return all(g.reached for r in ids for g in self.results[r].goals)

    def finish(self) -> None:
        """Final errors against each robot's last goal, from the latest truth."""
        with self.lock:
            frame = self.latest_truth
            for r in self.scenario.robots:
                res = self.results[r.id]
                st = self.status.get(r.id)
                res.status_mode = None if st is None else st.mode
                if frame is None or r.id not in frame.body_ids or not r.goals:
                    continue
                i = frame.body_ids.index(r.id)
                last = r.goals[-1]
                res.final_position_error_m = float(
                    np.linalg.norm(np.asarray(frame.position_m[i]) - last.position_m)
                )
                res.final_attitude_error_deg = _attitude_error_deg(
                    frame.quat_wxyz[i], last.quat_wxyz
                )


def route_requests(robot: RobotSpec) -> list[wire.TaskRequest]:
    """A robot's scripted route as task requests, in the order they are sent.

    The first goal replaces, the rest queue, so the agent switches goals on its
    own criterion. A robot without goals gets one ``hold``: the agents run with
    ``--await-task`` (their token, which the lockstep sim waits for before tick 0,
    comes with the first task), so every route starts at tick 0 as in-process.
    """
    if not robot.goals:
        return [wire.TaskRequest(op="hold", task_id=f"{robot.id}-hold")]
    return [
        wire.TaskRequest(
            op="goto",
            task_id=f"{robot.id}-goal{i}",
            position_m=g.position_m,
            quat_wxyz=g.quat_wxyz,
            max_speed_m_s=g.max_speed_m_s,
            tolerance_m=g.tolerance_m,
            tolerance_rad=math.radians(g.tolerance_deg),
            hold_s=g.hold_s,
            not_before_s=g.at_s if g.after == "time" else None,
            queue=i > 0,
        )
        for i, g in enumerate(robot.goals)
    ]


def _retry_request(
    session: object, key: str, msg: wire.Message, kind: type, timeout_s: float
) -> wire.Message:
    """``request`` until a queryable answers (agents may still be starting)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return request(session, key, msg, kind, timeout_s=1.0)
        except NoReplyError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


# ---------------------------------------------------------------------------
# the launcher
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class RunOptions:
    realtime: bool = False
    duration_s: float | None = None  # simulated; default the scenario's
    rerun: str | None = None  # "save:FILE" | "spawn" | "serve"
    controller: str = "paper"
    log_dir: Path | None = None
    wall_timeout_s: float | None = None  # default: generous, from the duration
    start_timeout_s: float = 60.0
    port: int | None = None  # the router's loopback TCP port; default a free one
    keep_truth: bool = False  # keep every truth frame in RunResult.truth
    # The sim's lockstep wait for a live agent's motors, and an agent's wait for its
    # neighbours' states. Wall time enters a lockstep run only through these two, so
    # they are generous by default (a machine under load must not change the result);
    # a dead agent is noticed at once through its liveliness token anyway.
    step_timeout_ms: float | None = 2000.0
    neighbour_wait_ms: float = 500.0


def scenario_path(path: str | Path) -> Path:
    """``examples/swap10``, ``examples/swap10.py`` and ``examples/swap10.toml`` all name
    the scenario file ``examples/swap10.toml``."""
    p = Path(path)
    if p.suffix in ("", ".py") and p.with_suffix(".toml").exists():
        return p.with_suffix(".toml")
    return p


def example(module_file: str) -> tuple[Callable[..., RunResult], Callable[[], None]]:
    """``run(**options)`` and ``main()`` of an example beside its TOML scenario.

    ``run`` takes :class:`RunOptions` fields as keywords and returns the
    :class:`RunResult`; ``main`` runs it, prints the summary and exits with its status.
    """

    def run(**options: object) -> RunResult:
        return run_scenario(module_file, RunOptions(**options))  # type: ignore[arg-type]

    def main() -> None:
        result = run()
        print(result.table())
        raise SystemExit(0 if result.ok else 1)

    return run, main


def run_scenario(path: str | Path, options: RunOptions | None = None) -> RunResult:
    """Run a scenario file end to end and return its judged result.

    Raises
    ------
    ScenarioError for a bad scenario file (nothing is started then).
    """
    opts = options or RunOptions()
    path = scenario_path(path)
    scenario = load_scenario(path)
    duration = opts.duration_s if opts.duration_s is not None else scenario.duration_s
    stamp = time.strftime("%Y%m%d-%H%M%S")
    log_dir = opts.log_dir or Path("out") / "runs" / f"{scenario.name}-{stamp}"
    port = opts.port if opts.port is not None else free_tcp_port()
    ep = tcp_endpoint(port)
    net = ["--connect", ep]
    t0 = time.monotonic()
    keys = wire.Keys()
    wall_timeout = opts.wall_timeout_s or (
        60.0 + (4.0 if not opts.realtime else 1.5) * duration + 2.0 * len(scenario.robots)
    )
    with Supervisor(log_dir) as sup:
        router = sup.start("router", [*PY, "router", "--listen", ep], stop_last=True)
        router.wait_for_line("ready", 20.0)
        sim_cmd = [
            *PY,
            "sim",
            "--world",
            str(path),
            *net,
            "--duration",
            f"{duration}",
            "--start-timeout-s",
            f"{opts.start_timeout_s}",
        ]
        if opts.realtime:
            sim_cmd.append("--realtime")
        if opts.step_timeout_ms is not None and not opts.realtime:
            sim_cmd += ["--step-timeout-ms", f"{opts.step_timeout_ms}"]
        sup.start("sim", sim_cmd)
        agents: dict[str, Child] = {}
        for r in scenario.robots:
            cmd = [*PY, "agent", "--id", r.id, *net, "--controller", opts.controller]
            cmd.append("--await-task")  # tick 0 waits for the routes: deterministic start
            if not opts.realtime:
                cmd += ["--neighbour-wait-ms", f"{opts.neighbour_wait_ms}"]
            if r.vehicle_path:
                cmd += ["--vehicle", r.vehicle_path]
            agents[r.id] = sup.start(f"agent-{r.id}", cmd)
        if opts.rerun:
            cmd = [*PY, "observe", *net]
            if opts.rerun.startswith("save:"):
                cmd += ["--save", opts.rerun[5:]]
            elif opts.rerun in ("spawn", "serve"):
                cmd.append(f"--{opts.rerun}")
            else:
                raise UsageError(f"--rerun: expected save:FILE, spawn or serve, got {opts.rerun!r}")
            sup.start("observer", cmd)
        client = NetConfig(mode="client", connect=(ep,))
        reason = "all goals reached"
        ok = True
        lost: list[str] = []  # robots whose agent exited: the rest fly on without them
        with open_session(client) as session:
            director = Director(scenario, session, keys, keep_truth=opts.keep_truth)
            try:
                try:
                    director.send_routes(timeout_s=opts.start_timeout_s)
                    started = True
                except (RuntimeError, NoReplyError, RemoteError, wire.WireError) as exc:
                    ok, reason, started = False, f"could not hand out the routes: {exc}", False
                while started:
                    for rid, child in agents.items():
                        if rid not in lost and child.returncode() is not None:
                            lost.append(rid)
                            log.warning("%s exited with %s", child.name, child.returncode())
                    if director.all_reached(r for r in agents if r not in lost):
                        if lost:
                            reason = "the robots still flying reached their goals"
                        break
                    crashed = [
                        c for c in sup.crashed() if c.name != "sim" and c not in agents.values()
                    ]
                    sim = next(c for c in sup.children if c.name == "sim")
                    if crashed:
                        c = crashed[0]
                        ok, reason = False, f"{c.name} exited with {c.returncode()}"
                        break
                    if sim.returncode() is not None:
                        if sim.returncode() != 0:
                            ok, reason = False, f"sim exited with {sim.returncode()}"
                        else:
                            reason = "duration over"
                        break
                    if director.time_s >= duration:
                        reason = "duration over"
                        break
                    if time.monotonic() - t0 > wall_timeout:
                        ok, reason = False, f"wall-clock timeout after {wall_timeout:.0f} s"
                        break
                    time.sleep(0.02)
                director.finish()
            finally:
                director.close()
        robots = list(director.results.values())
        for rid in lost:
            director.results[rid].alive_at_end = False
            c = agents[rid]
            ok, reason = False, f"{reason}; {c.name} exited with {c.returncode()}"
        if not all(g.reached for r in robots for g in r.goals):
            missed = [f"{r.robot_id}#{g.index}" for r in robots for g in r.goals if not g.reached]
            ok, reason = False, f"{reason}; goals missed: {', '.join(missed)}"
        result = RunResult(
            scenario.name,
            ok,
            reason,
            director.time_s,
            time.monotonic() - t0,
            director.tick + 1,
            robots,
            None if math.isinf(director.min_sep) else director.min_sep,
            director.events,
            str(log_dir),
            director.counter.counts(),
            director.trajectory,
        )
    return result


# ---------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario TOML file (see examples/)")
    p.add_argument("--realtime", action="store_true", help="step with the wall clock")
    p.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="simulated seconds at most (default: the scenario's)",
    )
    p.add_argument("--rerun", metavar="save:FILE|spawn|serve", help="also start the observer")
    p.add_argument("--json", metavar="FILE", help="write the summary as JSON")
    p.add_argument("--controller", choices=("paper", "robust"), default="paper")
    p.add_argument("--log-dir", metavar="DIR", help="where the children's logs go")
    p.add_argument(
        "--step-timeout-ms",
        type=float,
        default=2000.0,
        metavar="MS",
        help="lockstep: how long the sim waits for a live agent's motors (default 2000)",
    )


def run(args: argparse.Namespace) -> int:
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise UsageError(f"--duration: must be > 0, got {args.duration}")
    if not (math.isfinite(args.step_timeout_ms) and args.step_timeout_ms > 0):
        raise UsageError(f"--step-timeout-ms: must be > 0, got {args.step_timeout_ms}")
    try:
        result = run_scenario(
            args.scenario,
            RunOptions(
                realtime=args.realtime,
                duration_s=args.duration,
                rerun=args.rerun,
                controller=args.controller,
                log_dir=Path(args.log_dir) if args.log_dir else None,
                step_timeout_ms=args.step_timeout_ms,
            ),
        )
    except ScenarioError as exc:
        raise UsageError(str(exc)) from None
    print(result.table())
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result.to_json(), indent=2))
    return 0 if result.ok else 1
