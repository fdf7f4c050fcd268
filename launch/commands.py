"""The command lines of a ``cobot run``'s children, as a pure function of the scenario.

:func:`child_commands` decides every child's argv (router, simulator, dock stations,
fleet manager, agents, observer) from the scenario, the run's options, the router's
endpoint and the log folder; it starts nothing and reads no file, so a test checks
the command lines without a process. An option every child gets (how to reach and
trust the router) goes in :func:`_client_args` / :func:`_router_args`, once: with
``--secure`` (a :class:`launch.secure.SecureSet` the launcher wrote before), each
child's ``--zenoh-config`` is its role's file (``sim``, ``dock-<id>``, ``fleet``,
``agent-<id>``, ``observer``; the router's ``router``).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from cobot.errors import UsageError
from cobot.scenario import RobotSpec, Scenario
from fleet.options import FleetOptions
from launch.options import RunOptions
from launch.secure import SecureSet

#: How the launcher starts a ``cobot`` subcommand: this interpreter, this package.
PY: tuple[str, ...] = (sys.executable, "-m", "launch.cli")
#: The fleet's bound on a silent robot, and every agent's Zenoh lease (s).
LOST_AFTER_S = FleetOptions().lost_after_s


#: the observer's least wait for the simulator's first describe, s
OBSERVER_DESCRIBE_S = 30.0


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


def _router_args(endpoint: str, opts: RunOptions, secure: SecureSet | None) -> list[str]:
    """How the router listens (every child connects to it), and its ACL if secure."""
    return ["--listen", endpoint, *(secure.args("router") if secure is not None else [])]


def _client_args(endpoint: str, opts: RunOptions, secure: SecureSet | None, role: str) -> list[str]:
    """How every other child reaches the router: as ``role``'s user if secure."""
    return ["--connect", endpoint, *(secure.args(role) if secure is not None else [])]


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
    # The agent's lease matches the fleet's bound: a hung agent's token goes then (the
    # others keep Zenoh's 10 s: a manager stopped for a few seconds keeps its session).
    lost_after_s = (scenario.fleet.lost_after_s if scenario.fleet else None) or LOST_AFTER_S
    cmd = [*py, "agent", "--id", robot.id, *net, "--lease-ms", f"{round(1000 * lost_after_s)}"]
    cmd += ["--controller", opts.controller]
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
    secure: SecureSet | None = None,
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
    secure : every role's Zenoh config (``opts.secure``: the launcher wrote them into
        the log folder first); ``None``: no credentials

    Raises
    ------
    UsageError for an ``opts.rerun`` that is not ``save:FILE``, ``spawn`` or ``serve``,
    for ``opts.secure`` without ``secure``, or a role ``secure`` has no file for.
    """
    if opts.secure and secure is None:
        raise UsageError("--secure: child_commands needs the roles' configs (launch.secure)")
    py = list(python)

    def net(role: str) -> list[str]:
        return _client_args(endpoint, opts, secure, role)

    world = str(path)
    docks = {
        d.id: [*py, "dock", "--id", d.id, "--world", world, *net(f"dock-{d.id}")]
        for d in scenario.docks
        if d.station
    }
    fleet = fleet_first = None
    if scenario.uses_fleet:
        fleet = [
            *py, "fleet", "--world", world, "--db", str(Path(log_dir) / "fleet.db"), *net("fleet"),
            *(scenario.fleet.argv() if scenario.fleet is not None else []),
        ]  # fmt: skip
        fleet_first = list(fleet)
        if scenario.fleet is None or scenario.fleet.reconcile_grace_s is None:
            # A fresh ledger has nothing in flight to reconcile: auction from the start
            # (a restarted manager keeps the grace, for the robots to show up).
            fleet_first += ["--reconcile-grace-s", "0"]
    agents = {
        r.id: _agent_argv(py, net(f"agent-{r.id}"), scenario, r, opts) for r in scenario.robots
    }
    observer = None
    if opts.rerun:
        # Its describe waits as long as the sim waits for the agents (a loaded start-up)
        describe_s = max(OBSERVER_DESCRIBE_S, opts.start_timeout_s)
        observer = [*py, "observe", *net("observer"), "--describe-timeout", f"{describe_s}"]
        if opts.rerun.startswith("save:"):
            observer += ["--save", opts.rerun[5:]]
        elif opts.rerun in ("spawn", "serve"):
            observer.append(f"--{opts.rerun}")
        else:
            raise UsageError(f"--rerun: expected save:FILE, spawn or serve, got {opts.rerun!r}")
        if scenario.world.kind == "planar":
            observer += ["--table-z", "0"]  # the table's surface (see sim/planar.py)
    return ChildCommands(
        router=[*py, "router", *_router_args(endpoint, opts, secure)],
        sim=_sim_argv(py, net("sim"), scenario, world, opts, duration_s),
        docks=docks,
        fleet_first=fleet_first,
        fleet=fleet,
        agents=agents,
        observer=observer,
    )
