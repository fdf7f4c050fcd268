"""``cobot run SCENARIO``: start a whole fleet, run its script, judge it, stop it.

The launcher starts a router, the simulator server, one ``cobot dock`` station
per scenario dock with ``station = true``, one agent process per robot (and the
Rerun observer), all on a fresh loopback port, then acts as the scenario's
*director*: it hands each robot its scripted route through ``robot/<id>/task``
queries (the first goal replaces, the rest are queued, so the agent itself
switches goals on its own criterion and a lockstep run is deterministic),
watches the ground truth and the simulator's events, and judges every goal on
them:

- ``goto``: the agent says it reached it *and* the ground truth at that tick is
  within the goal's tolerances;
- ``dock``: the agent says it reached it *and* the simulator's ``coupled`` event
  for the robot and its target has been seen, with the two ports within the
  coupling distance on the ground truth;
- ``undock``: the simulator's ``uncoupled`` event for the robot (and target);
- ``hold``: ``hold_s`` of simulated time after the goal before it (timed by the
  director; nothing is sent).

A dock or undock goal the agent will not queue is sent once the goal before it
is done, and so is whatever follows a hold. It stops when every goal is
reached and held, when a goal failed, when the scenario's duration of
simulated time is over, when the router, the simulator, a dock station or the
observer exits, or on Ctrl-C; in every case every child is stopped (see
:mod:`launch.procs`). An agent that exits does not stop the run: the simulator
flies its robot with motors off (after its bounded wait, with a
``robot_timeout`` event) and the others carry on to their goals; the run then
counts as failed.

Agents run with ``--await-task``: the lockstep simulator's tick 0 waits for the
routes (and the routes wait for the dock stations' liveliness tokens), so a
run is deterministic and equals an in-process run of the same World and
Autopilots (``RunOptions.keep_truth`` keeps every truth frame to compare).
Goals sent only once the one before is done start at whichever tick they
arrive.

SIGINT (Ctrl-C) and SIGTERM (``timeout``, service managers, container runtimes; the
only clean stop of a launcher started in the background from a script, whose SIGINT
the shell ignores) stop a run the same way: the loop ends, every child is stopped,
the summary so far is printed and ``--json`` written, with the reason ``stopped
(Ctrl-C)`` / ``stopped (SIGTERM)`` (:mod:`launch.stopping`).

Exit status: 0 when every goal was reached, 1 when one was missed or a child
failed, 2 for a bad scenario or argument, 130 on Ctrl-C and 143 on SIGTERM (with
``--keep-alive`` a stop is the end: 0 or 1 by the tasks).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import replace
from pathlib import Path

import msgspec
import zenoh

from cobot import wire
from cobot.errors import UsageError
from cobot.net import (
    NetConfig,
    NoReplyError,
    RemoteError,
    free_tcp_port,
    open_session,
    tcp_endpoint,
)
from cobot.scenario import Scenario, ScenarioError, load_scenario
from launch.commands import ChildCommands, child_commands
from launch.director import (  # noqa: F401 - goal_request, route_requests: launch.run's API
    Director,
    _wait_for_tokens,
    goal_request,
    route_requests,
)
from launch.fleet_run import (
    FleetWatch,
)
from launch.options import RunOptions
from launch.procs import Child, Supervisor
from launch.results import (  # noqa: F401 - GoalResult: launch.run's API
    BATTERY_EVENTS,
    COUPLING_EVENTS,
    GoalResult,
    RobotResult,
    RunResult,
)
from launch.secure import SecureSet
from launch.secure import for_run as secure_run
from launch.stopping import Stopped, StopSignals

#: how long the observer may take to close (flush and compact) its recording at the end
OBSERVER_STOP_S = 120.0
#: the router's ready line (not just "ready": "Address already in use" contains it)
ROUTER_READY = "cobot router: ready"
#: how many free ports the launcher tries for its router
ROUTER_ATTEMPTS = 5

HELP = "run a fleet scenario: router, simulator, agents, observer; print a summary"
log = logging.getLogger("cobot.run")


# ---------------------------------------------------------------------------
# the launcher
# ---------------------------------------------------------------------------


#: Start-up allowed per robot (its agent process) beyond ``RunOptions.start_timeout_s``, s.
#: Generous: the wait ends as soon as every agent answers (or one exits), and on 2
#: cores at load 30-40 ten niced agents were not up after 95 s (swap10), 50 took 190 s.
START_S_PER_ROBOT = 15.0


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
        result = run(stop_signals=True)
        print(result.table())
        raise SystemExit(0 if result.ok else 1)

    return run, main


def run_scenario(path: str | Path, options: RunOptions | None = None) -> RunResult:
    """Run a scenario file end to end and return its judged result.

    With ``stop_signals``, SIGINT (unless ignored, as in a background job) and SIGTERM
    end it early, the same way: every child stopped, the result so far returned (``ok``
    false, the reason names the signal); see :class:`launch.stopping.StopSignals`.

    Raises
    ------
    ScenarioError for a bad scenario file (nothing is started then).
    """
    opts = options or RunOptions()
    path = scenario_path(path)
    scenario = load_scenario(path)
    if scenario.uses_fleet:
        check_tasks(scenario, path)
    # One agent process per robot: on 2 loaded cores 50 of them took 190 s to start
    # (imports, describe), so the start-up wait grows with the fleet.
    start_s = START_S_PER_ROBOT * len(scenario.robots)
    if opts.start_timeout_s < start_s:
        opts = replace(opts, start_timeout_s=start_s)
    duration = opts.duration_s if opts.duration_s is not None else scenario.duration_s
    if opts.keep_alive and opts.duration_s is None and scenario.uses_fleet:
        duration = math.inf  # until Ctrl-C: the fleet serves whoever dispatches to it
    stamp = time.strftime("%Y%m%d-%H%M%S")
    log_dir = opts.log_dir or Path("out") / "runs" / f"{scenario.name}-{stamp}"
    t0 = time.monotonic()
    keys = wire.Keys()
    # The start-up's own allowance first (it grows with the fleet, or a test's own).
    wall_timeout = opts.wall_timeout_s or (
        opts.start_timeout_s
        + (4.0 if not opts.realtime else 1.5) * duration
        + 2.0 * len(scenario.robots)
    )
    with StopSignals(opts.stop_signals) as stops, Supervisor(log_dir) as sup:
        ep, sec, cmds = _start_router(sup, scenario, path, opts, Path(log_dir), duration)
        agents = _start_children(sup, cmds, Path(log_dir))
        # The launcher's own session (routes, tasks, truth) is the admin's when secure.
        admin = str(sec.config("admin")) if sec is not None else None
        client = NetConfig(mode="client", connect=(ep,), config_file=admin)
        if scenario.uses_fleet:
            return _run_fleet(
                scenario,
                opts,
                sup,
                agents,
                cmds.fleet or [],
                client,
                keys,
                # what the `fleet running` line tells a dispatcher: the operator's config
                ep if sec is None else f"{ep} --zenoh-config {sec.config('operator')}",
                duration,
                t0 + wall_timeout,
                log_dir,
                stops,
            )
        return _run_routes(
            scenario, opts, sup, agents, list(cmds.docks), client, keys, duration,
            t0, wall_timeout, log_dir, stops,
        )  # fmt: skip


def _start_router(
    sup: Supervisor,
    scenario: Scenario,
    path: Path,
    opts: RunOptions,
    log_dir: Path,
    duration: float,
) -> tuple[str, SecureSet | None, ChildCommands]:
    """Start the router on the given port, or on a free one; ``(endpoint, secure set,
    every child's command)``, all made for the port it listens on.

    A free port is only free until somebody binds it (another run starting at the same
    moment, e.g. the other test worker): a router that cannot listen exits, and is
    started again on another port, up to :data:`ROUTER_ATTEMPTS` times.
    """
    attempts = 1 if opts.port is not None else ROUTER_ATTEMPTS
    for attempt in range(1, attempts + 1):
        port = opts.port if opts.port is not None else free_tcp_port()
        ep = tcp_endpoint(port)
        # --secure: every role's credentials and the router's ACL in the log folder
        sec = secure_run(log_dir, path, ep) if opts.secure else None
        cmds = child_commands(scenario, path, opts, ep, log_dir, duration, secure=sec)
        router = sup.start("router", cmds.router, stop_last=True)
        try:
            router.wait_for_line(ROUTER_READY, 20.0)
            return ep, sec, cmds
        except RuntimeError:
            if attempt == attempts or router.returncode() is None:
                raise
            log.warning("router could not listen on %s: trying another port", ep)
            sup.forget(router)
    raise AssertionError("unreachable")


def _start_children(sup: Supervisor, cmds: ChildCommands, log_dir: Path) -> dict[str, Child]:
    """Start the children after the router in their order; the agents by robot id."""
    sup.start("sim", cmds.sim)
    # Dock stations after the sim (which holds the dock bodies), before the agents.
    for d, cmd in cmds.docks.items():
        sup.start(f"dock-{d}", cmd)
    if cmds.fleet_first is not None:
        # A run is a fresh day: a ledger left in a reused log folder goes first.
        for f in log_dir.glob("fleet.db*"):
            f.unlink()
        # After the docks, before the agents: it takes tasks from tick 0 on.
        # its imports alone take 10-20 s on a loaded machine
        sup.start("fleet", cmds.fleet_first).wait_for_line("cobot fleet: ready", 90.0)
    agents = {rid: sup.start(f"agent-{rid}", cmd) for rid, cmd in cmds.agents.items()}
    if cmds.observer is not None:
        # It compacts a saved recording after SIGTERM (seconds for a long day).
        sup.start("observer", cmds.observer, stop_timeout_s=OBSERVER_STOP_S)
    return agents


def _run_routes(
    scenario: Scenario,
    opts: RunOptions,
    sup: Supervisor,
    agents: dict[str, Child],
    stations: list[str],
    client: NetConfig,
    keys: wire.Keys,
    duration: float,
    t0: float,
    wall_timeout: float,
    log_dir: str | Path,
    stops: StopSignals,
) -> RunResult:
    """The director's run of a scripted scenario: hand out the routes, follow them to
    the end, judge them."""
    lost: list[str] = []  # robots whose agent exited: the rest fly on without them
    with open_session(client) as session:
        director = Director(scenario, session, keys, keep_truth=opts.keep_truth)

        def crashed_child(robot_id: str | None = None) -> str | None:
            """A child whose exit ends a wait: any but the other robots' agents."""
            mine = agents.get(robot_id) if robot_id is not None else None
            dead = [c for c in sup.crashed() if c not in agents.values() or c is mine]
            return f"{dead[0].name} exited with {dead[0].returncode()}" if dead else None

        director.abort = crashed_child
        try:
            ok, reason = _start_and_follow(
                director, session, sup, agents, stations, lost, keys, opts, duration, t0,
                wall_timeout, crashed_child, stops,
            )  # fmt: skip
            director.finish()
        finally:
            director.close()
    result = _routes_result(scenario, director, agents, lost, ok, reason, t0, log_dir)
    return replace(result, stop_signal=stops.signum)


def _start_and_follow(
    director: Director,
    session: zenoh.Session,
    sup: Supervisor,
    agents: dict[str, Child],
    stations: list[str],
    lost: list[str],
    keys: wire.Keys,
    opts: RunOptions,
    duration: float,
    t0: float,
    wall_timeout: float,
    crashed_child: Callable[[str | None], str | None],
    stops: StopSignals,
) -> tuple[bool, str]:
    """Hand out the routes and follow them; ``(ok, reason)``, a stop signal included."""
    try:
        try:
            # The sim arms a dock's port while its station's token is there:
            # have them all before tick 0 (which waits for the routes).
            _wait_for_tokens(
                session,
                [keys.dock_alive(d) for d in stations],
                opts.start_timeout_s,
                crashed_child,
            )
            director.send_routes(timeout_s=opts.start_timeout_s)
        except (RuntimeError, NoReplyError, RemoteError, wire.WireError) as exc:
            return False, f"could not hand out the routes: {exc}"
        return _follow_routes(director, sup, agents, lost, opts, duration, t0, wall_timeout)
    except Stopped:
        return False, stops.reason()


def _follow_routes(
    director: Director,
    sup: Supervisor,
    agents: dict[str, Child],
    lost: list[str],
    opts: RunOptions,
    duration: float,
    t0: float,
    wall_timeout: float,
) -> tuple[bool, str]:
    """Pump the routes until they end; ``(ok, reason)``. Robots whose agent exited are
    appended to ``lost`` (the others fly on)."""
    ok, reason = True, "all goals reached"
    while True:
        for rid, child in agents.items():
            if rid not in lost and child.returncode() is not None:
                lost.append(rid)
                log.warning("%s exited with %s", child.name, child.returncode())
        flying = [r for r in agents if r not in lost]
        if director.all_reached(flying):
            if lost:
                reason = "the robots still flying reached their goals"
            return ok, reason
        if director.all_done(flying):
            return ok, "a goal failed"
        director.pump(timeout_s=opts.start_timeout_s, skip=lost)
        sim = next(c for c in sup.children if c.name == "sim")
        ended = _children_ended(sup, sim, agents.values())
        if ended is not None:
            return ended[0] and ok, ended[1]
        if director.time_s >= duration:
            return ok, "duration over"
        if time.monotonic() - t0 > wall_timeout:
            return False, f"wall-clock timeout after {wall_timeout:.0f} s"
        time.sleep(0.02)


def robots_touching(scenario: Scenario, events: list[dict[str, object]]) -> list[str]:
    """The robot pairs that touched (``contact`` events between two robots), as
    ``"a-b at 1.23 s"``, in a scenario whose goals are all flights (goto): there
    two robots have no business touching, and the safety filter is meant to keep
    them apart. Scenarios with coupling goals may touch on the way to a latch."""
    if any(g.kind != "goto" for r in scenario.robots for g in r.goals):
        return []
    ids = {r.id for r in scenario.robots}
    out = []
    for e in events:
        bodies, t = e["bodies"], e["time_s"]
        if e["kind"] == "contact" and isinstance(bodies, list) and isinstance(t, float):
            if len(bodies) == 2 and set(bodies) <= ids:
                out.append(f"{bodies[0]}-{bodies[1]} at {t:.2f} s")
    return out


def _routes_result(
    scenario: Scenario,
    director: Director,
    agents: dict[str, Child],
    lost: list[str],
    ok: bool,
    reason: str,
    t0: float,
    log_dir: str | Path,
) -> RunResult:
    """Judge a scripted run: lost agents and missed goals fail it."""
    robots = list(director.results.values())
    for rid in lost:
        director.results[rid].alive_at_end = False
        c = agents[rid]
        ok, reason = False, f"{reason}; {c.name} exited with {c.returncode()}"
    if not all(g.reached for r in robots for g in r.goals):
        missed = [
            f"{r.robot_id}#{g.index}" + (f" ({g.failed})" if g.failed else "")
            for r in robots
            for g in r.goals
            if not g.reached
        ]
        ok, reason = False, f"{reason}; goals missed: {', '.join(missed)}"
    touched = robots_touching(scenario, director.events)
    if touched:
        ok, reason = False, f"{reason}; robots touched: {', '.join(touched)}"
    return RunResult(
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
        director.couplings,
        director.battery_events,
        {d: _dock_summary(st) for d, st in sorted(director.docks.items())},
    )


def check_tasks(scenario: Scenario, path: str | Path) -> None:
    """Validate a scenario's fleet tasks as the fleet manager will (against the
    scenario's module, robots, payloads, docks and crew) before anything starts.

    Raises
    ------
    ScenarioError
        ``tasks[i]: field: why; ...`` for the first invalid task.
    """
    from fleet.manager import picture_from_scenario
    from fleet.tasks import TaskError, validate
    from launch.traffic_feed import all_entries

    facts = picture_from_scenario(path).facts
    for t in all_entries(scenario):
        try:
            validate(t.body, facts)
        except TaskError as exc:
            own = t.index < len(scenario.tasks)
            where = f"tasks[{t.index}]" if own else f"traffic task {t.request_id}"
            raise ScenarioError(f"{where}: " + "; ".join(exc.errors)) from None


#: A fleet manager that exits during a run is started again (same ledger) this often.
MAX_MANAGER_RESTARTS = 3


def _run_fleet(
    scenario: Scenario,
    opts: RunOptions,
    sup: Supervisor,
    agents: dict[str, Child],
    fleet_argv: list[str],
    client: NetConfig,
    keys: wire.Keys,
    endpoint: str,
    duration: float,
    wall_deadline: float,
    log_dir: Path,
    stops: StopSignals,
) -> RunResult:
    """The loop of a fleet scenario: submit the tasks on time, follow them to the end.

    It ends when every task in the ledger has ended and every scenario task was
    submitted (unless ``keep_alive``), when the duration is over, at the wall
    deadline, when a child other than an agent or the manager exits, or on SIGINT or
    SIGTERM (``ok`` then only with ``keep_alive``). An agent that exits does not end it
    (the fleet puts its task back and another robot takes it); a manager that exits is
    started again on the same ledger (at most :data:`MAX_MANAGER_RESTARTS` times).
    ``ok`` means every task ended done, and the done goto, transport and telepresence
    tasks are within their tolerances on the ground truth.
    """
    t0 = time.monotonic()
    lost: list[str] = []
    with open_session(client) as session:
        watch = FleetWatch(scenario, session, keys)
        if opts.keep_alive:
            sys.stderr.write(
                f"cobot run: fleet running: --connect {endpoint} --key-root {keys.root} "
                f"(logs and ledger in {log_dir}; Ctrl-C to stop)\n"
            )
            sys.stderr.flush()
        try:
            try:
                ok, reason = _follow_tasks(
                    watch, opts, sup, agents, lost, fleet_argv, duration, wall_deadline
                )
            except Stopped:  # SIGINT or SIGTERM (StopSignals)
                ok, reason = opts.keep_alive, stops.reason()  # the end of a keep-alive run
            watch.refresh(force=True)
            summary = watch.summary(watch.final_socs())
        finally:
            watch.close()
    done, why = watch.ok(summary)
    if not done:
        ok = False
    reason = f"{reason}; {why}"
    if lost:
        reason += "; agents exited: " + ", ".join(f"{r} ({agents[r].returncode()})" for r in lost)
    robots = []
    for r in scenario.robots:
        st = watch.status.get(r.id)
        rr = RobotResult(r.id, [], status_mode=None if st is None else st.mode)
        rr.alive_at_end = r.id not in lost
        end = summary.socs.get(r.id)
        rr.final_battery_soc = end[1] if end else (None if st is None else st.battery_soc)
        robots.append(rr)
    ev = watch.events
    return RunResult(
        scenario.name,
        ok,
        reason,
        watch.time_s,
        time.monotonic() - t0,
        watch.tick + 1,
        robots,
        None if math.isinf(watch.min_sep) else watch.min_sep,
        ev,
        str(log_dir),
        watch.counter.counts(),
        None,
        [e for e in ev if e["kind"] in COUPLING_EVENTS],
        [e for e in ev if e["kind"] in BATTERY_EVENTS],
        {d: _dock_summary(st) for d, st in sorted(watch.docks.items())},
        summary,
        stops.signum,
    )


def _follow_tasks(
    watch: FleetWatch,
    opts: RunOptions,
    sup: Supervisor,
    agents: dict[str, Child],
    lost: list[str],
    fleet_argv: list[str],
    duration: float,
    wall_deadline: float,
) -> tuple[bool, str]:
    """Submit the tasks on time and follow them until the run ends; ``(ok, reason)``.
    Agents that exit are appended to ``lost``; a manager that exits is restarted."""
    fleet_child = next(c for c in sup.children if c.name == "fleet")
    retired: list[Child] = []
    while True:
        for rid, child in agents.items():
            if rid not in lost and child.returncode() is not None:
                lost.append(rid)
                log.warning("%s exited with %s", child.name, child.returncode())
        if fleet_child.returncode() is not None:
            code = fleet_child.returncode()
            if watch.manager_restarts >= MAX_MANAGER_RESTARTS:
                return False, f"fleet manager exited with {code} (again)"
            watch.manager_restarts += 1
            log.warning("fleet manager exited with %s: started again", code)
            retired.append(fleet_child)
            fleet_child = sup.start(f"fleet-{watch.manager_restarts}", fleet_argv)
        sim = next(c for c in sup.children if c.name == "sim")
        ended = _children_ended(sup, sim, [*agents.values(), fleet_child, *retired])
        if ended is not None:
            return ended
        watch.submit_due()
        watch.refresh()
        if not opts.keep_alive and watch.all_ended():
            return True, "all tasks ended"
        if watch.time_s >= duration:
            return True, "duration over"
        if time.monotonic() > wall_deadline:
            return False, "wall-clock timeout"
        time.sleep(0.02)


def _children_ended(
    sup: Supervisor, sim: Child, handled: Iterable[Child | None]
) -> tuple[bool, str] | None:
    """Whether the run must end because a child exited: a crashed child other than the
    sim and those the caller handles itself (agents, the fleet manager) fails it; the
    sim's own end is the duration's end (ok) or a failure. None: carry on."""
    skip = [c for c in handled if c is not None]
    crashed = [c for c in sup.crashed() if c is not sim and all(c is not h for h in skip)]
    if crashed:
        return False, f"{crashed[0].name} exited with {crashed[0].returncode()}"
    rc = sim.returncode()
    if rc is not None:
        return (True, "duration over") if rc == 0 else (False, f"sim exited with {rc}")
    return None


def _dock_summary(st: wire.DockStatus) -> dict[str, object]:
    """A dock's last status as plain data; ``balance_j`` is supplied - stored - lost -
    consumed (what the energy balance leaves unexplained)."""
    return {
        "state": st.state,
        "power_on": st.power_on,
        "time_s": st.time_s,
        "power_w": st.power_w,
        "loss_w": st.loss_w,
        "shares": [msgspec.structs.asdict(s) for s in st.shares],
        "energy_supplied_j": st.energy_supplied_j,
        "energy_stored_j": st.energy_stored_j,
        "energy_lost_j": st.energy_lost_j,
        "energy_consumed_j": st.energy_consumed_j,
        # what the three terms leave unexplained (0 up to rounding)
        "balance_j": st.energy_supplied_j
        - st.energy_stored_j
        - st.energy_lost_j
        - st.energy_consumed_j,
    }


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
    p.add_argument(
        "--keep-alive",
        action="store_true",
        help="fleet scenarios: keep running after the tasks ended (until the duration or "
        "Ctrl-C) for tasks dispatched from outside, e.g. examples/dispatch.py",
    )
    p.add_argument(
        "--port",
        type=int,
        metavar="PORT",
        help="the router's loopback TCP port (default: a free one); clients connect to "
        "tcp/127.0.0.1:PORT",
    )
    p.add_argument(
        "--secure",
        action="store_true",
        help="authentication and per-role access control: `cobot secure init` in the log "
        "folder, every process with its role's config (see README)",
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
                keep_alive=args.keep_alive,
                port=args.port,
                stop_signals=True,
                secure=args.secure,
            ),
        )
    except ScenarioError as exc:
        raise UsageError(str(exc)) from None
    print(result.table())
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result.to_json(), indent=2))
    if result.stop_signal is not None and not args.keep_alive:
        return 128 + result.stop_signal  # 130 for Ctrl-C, 143 for SIGTERM, as the shell's
    return 0 if result.ok else 1
