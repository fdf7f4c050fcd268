"""The command lines of a ``cobot run``'s children, as a pure function of the scenario.

:func:`child_commands` decides every child's argv (router, simulator, dock stations,
fleet manager, agents, observer) from the scenario, the run's options, the router's
endpoint and the log folder; it starts nothing and reads no file, so a test checks
the command lines without a process. An option every child gets (how to reach and
trust the router) goes in :func:`_client_args` / :func:`_router_args`, once.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from cobot.errors import UsageError
from cobot.scenario import RobotSpec, Scenario
from launch.options import RunOptions

#: How the launcher starts a ``cobot`` subcommand: this interpreter, this package.
PY: tuple[str, ...] = (sys.executable, "-m", "launch.cli")


@dataclass(frozen=True)
class ChildCommands:
    """Every child's argv, in start order (the router first, the observer last).

    ``fleet`` restarts the manager on the same ledger; ``fleet_first`` is its first start
    (a fresh ledger: no reconcile grace unless the scenario sets one). ``docks`` and
    ``agents`` map a dock / robot id to its argv.
    """

    router: list[str]
    sim: list[str]
    docks: dict[str, list[str]] = field(default_factory=dict)
    fleet_first: list[str] | None = None
    fleet: list[str] | None = None
    agents: dict[str, list[str]] = field(default_factory=dict)
    observer: list[str] | None = None


def _router_args(endpoint: str, opts: RunOptions) -> list[str]:
    """How the router listens (every child connects to it)."""
    return ["--listen", endpoint]


def _client_args(endpoint: str, opts: RunOptions) -> list[str]:
    """How every other child reaches the router."""
    return ["--connect", endpoint]


def _sim_argv(
    py: list[str],
    net: list[str],
    scenario: Scenario,
    world: str,
    opts: RunOptions,
    duration_s: float,
) -> list[str]:
    sim = [*py, "sim", "--world", world, *net, "--start-timeout-s", f"{opts.start_timeout_s}"]
    if math.isfinite(duration_s):
        sim += ["--duration", f"{duration_s}"]
    if opts.realtime:
        sim.append("--realtime")
    if scenario.uses_fleet:
        # Fleet runs judge poses at task ends: a truth frame every 50 ms is enough
        # (every tick's would cost the sim and the launcher for nothing); the
        # observer draws at 50 Hz.
        every = max(1, round((0.02 if opts.rerun else 0.05) / scenario.world.control_period_s))
        sim += ["--truth-every", f"{every}"]
    if opts.step_timeout_ms is not None and not opts.realtime:
        sim += ["--step-timeout-ms", f"{opts.step_timeout_ms}"]
    return sim


def _agent_argv(
    py: list[str], net: list[str], scenario: Scenario, robot: RobotSpec, opts: RunOptions
) -> list[str]:
    cmd = [*py, "agent", "--id", robot.id, *net, "--controller", opts.controller]
    if not scenario.uses_fleet:
        # tick 0 waits for the routes: deterministic start. Under the fleet the agents'
        # tokens come at once (tasks arrive from the manager, at any tick).
        cmd.append("--await-task")
    if not opts.realtime:
        cmd += ["--neighbour-wait-ms", f"{opts.neighbour_wait_ms}"]
    if robot.vehicle_path:
        cmd += ["--vehicle", robot.vehicle_path]
    if scenario.world.kind == "planar":
        cmd.append("--planar")
    return cmd


def child_commands(
    scenario: Scenario,
    path: str | Path,
    opts: RunOptions,
    endpoint: str,
    log_dir: str | Path,
    duration_s: float,
    python: Sequence[str] = PY,
) -> ChildCommands:
    """The children's command lines of one run.

    Parameters
    ----------
    scenario : the loaded scenario of ``path``
    path : the scenario file, as the children will open it
    opts : the run's options
    endpoint : the router's endpoint, e.g. ``tcp/127.0.0.1:7447``
    log_dir : the run's log folder (the fleet's ledger goes there)
    duration_s : simulated seconds (``inf``: until stopped)
    python : the command that runs ``cobot`` (default: this interpreter)

    Raises
    ------
    UsageError for an ``opts.rerun`` that is not ``save:FILE``, ``spawn`` or ``serve``.
    """
    py = list(python)
    net = _client_args(endpoint, opts)
    world = str(path)
    docks = {
        d.id: [*py, "dock", "--id", d.id, "--world", world, *net]
        for d in scenario.docks
        if d.station
    }
    fleet = fleet_first = None
    if scenario.uses_fleet:
        fleet = [
            *py, "fleet", "--world", world, "--db", str(Path(log_dir) / "fleet.db"), *net,
            *(scenario.fleet.argv() if scenario.fleet is not None else []),
        ]  # fmt: skip
        fleet_first = list(fleet)
        if scenario.fleet is None or scenario.fleet.reconcile_grace_s is None:
            # A fresh ledger has nothing in flight to reconcile: auction from the start
            # (a restarted manager keeps the grace, for the robots to show up).
            fleet_first += ["--reconcile-grace-s", "0"]
    agents = {r.id: _agent_argv(py, net, scenario, r, opts) for r in scenario.robots}
    observer = None
    if opts.rerun:
        observer = [*py, "observe", *net]
        if opts.rerun.startswith("save:"):
            observer += ["--save", opts.rerun[5:]]
        elif opts.rerun in ("spawn", "serve"):
            observer.append(f"--{opts.rerun}")
        else:
            raise UsageError(f"--rerun: expected save:FILE, spawn or serve, got {opts.rerun!r}")
        if scenario.world.kind == "planar":
            observer += ["--table-z", "0"]  # the table's surface (see sim/planar.py)
    return ChildCommands(
        router=[*py, "router", *_router_args(endpoint, opts)],
        sim=_sim_argv(py, net, scenario, world, opts, duration_s),
        docks=docks,
        fleet_first=fleet_first,
        fleet=fleet,
        agents=agents,
        observer=observer,
    )
