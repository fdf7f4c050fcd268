"""The children's command lines of a ``cobot run``: a pure function, checked without a process."""

from __future__ import annotations

from pathlib import Path

import pytest

from cobot.errors import UsageError
from cobot.scenario import load_scenario
from launch.commands import child_commands
from launch.options import RunOptions
from launch.secure import SecureSet

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
EP = "tcp/127.0.0.1:7999"
PY = ("py", "-m", "launch.cli")


def commands(name: str, duration_s: float = 20.0, secure: SecureSet | None = None, **opts: object):
    path = EXAMPLES / f"{name}.toml"
    return child_commands(
        load_scenario(path), path, RunOptions(**opts), EP, "/logs", duration_s, python=PY,
        secure=secure,
    )  # fmt: skip


def test_a_scripted_scenario_starts_router_sim_and_agents_awaiting_their_routes():
    c = commands("paper_waypoints")
    world = str(EXAMPLES / "paper_waypoints.toml")
    assert c.router == [*PY, "router", "--listen", EP]
    assert c.sim == [
        *PY, "sim", "--world", world, "--connect", EP, "--start-timeout-s", "60.0",
        "--duration", "20.0", "--step-timeout-ms", "2000.0",
    ]  # fmt: skip
    assert list(c.agents) == ["cobot1"]
    assert c.agents["cobot1"] == [
        *PY, "agent", "--id", "cobot1", "--connect", EP, "--lease-ms", "3000",
        "--controller", "paper", "--await-task", "--neighbour-wait-ms", "500.0",
    ]  # fmt: skip
    assert c.docks == {} and c.fleet is None and c.fleet_first is None and c.observer is None


def test_a_fleet_scenario_adds_its_docks_and_the_manager_with_a_fresh_ledger():
    c = commands("busy_day", rerun="save:/tmp/x.rrd")
    world = str(EXAMPLES / "busy_day.toml")
    assert list(c.docks) == ["dock1", "dock2"]
    assert c.docks["dock1"] == [*PY, "dock", "--id", "dock1", "--world", world, "--connect", EP]
    assert c.fleet is not None and c.fleet_first is not None
    assert c.fleet[:7] == [*PY, "fleet", "--world", world, "--db"]
    assert c.fleet[7] == "/logs/fleet.db" and c.fleet[8:10] == ["--connect", EP]
    assert "--charge-below" in c.fleet  # the scenario's [fleet] options
    # the first start has nothing in flight to reconcile; a restart keeps the grace
    assert c.fleet_first == [*c.fleet, "--reconcile-grace-s", "0"]
    assert all("--await-task" not in a for a in c.agents.values())
    # the agents' lease is the fleet's bound on a silent robot; the others keep Zenoh's
    assert all(a[a.index("--lease-ms") + 1] == "3000" for a in c.agents.values())
    assert "--lease-ms" not in c.fleet and "--lease-ms" not in c.sim
    assert len(c.agents) == 5
    # a truth frame every 20 ms for the observer (50 Hz): busy_day ticks at 20 ms;
    # without the observer every 50 ms is enough
    i = c.sim.index("--truth-every")
    assert c.sim[i + 1] == "1"
    assert commands("busy_day").sim[i + 1] == "2"  # round(0.05 / 0.02)
    assert c.observer == [
        *PY, "observe", "--connect", EP, "--describe-timeout", "60.0", "--save", "/tmp/x.rrd"
    ]  # fmt: skip


def test_realtime_and_an_endless_run_drop_the_lockstep_flags_and_the_duration():
    c = commands("paper_waypoints", duration_s=float("inf"), realtime=True, rerun="spawn")
    assert "--duration" not in c.sim and "--step-timeout-ms" not in c.sim
    assert c.sim[-1] == "--realtime"
    assert "--neighbour-wait-ms" not in c.agents["cobot1"]
    assert c.observer is not None and c.observer[-1] == "--spawn"


def test_a_bad_rerun_option_is_refused_before_anything_starts():
    with pytest.raises(UsageError, match="--rerun: expected save:FILE, spawn or serve"):
        commands("paper_waypoints", rerun="nowhere")


def test_secure_gives_every_child_its_own_roles_config_and_the_router_the_acl():
    users = ["router", "sim", "fleet", "observer", "operator", "admin"]
    users += [f"dock-dock{i}" for i in (1, 2)] + [f"agent-cobot{i}" for i in range(1, 6)]
    sec = SecureSet(Path("/logs"), {u: Path(f"/logs/{u}.json5") for u in users}, (EP,))
    c = commands("busy_day", secure=sec, rerun="save:/tmp/x.rrd")
    assert c.router == [*PY, "router", "--listen", EP, "--zenoh-config", "/logs/router.json5"]

    def config_of(argv: list[str]) -> str:
        i = argv.index("--connect")
        assert argv[i + 1] == EP and argv[i + 2] == "--zenoh-config"
        return argv[i + 3]

    assert config_of(c.sim) == "/logs/sim.json5"
    assert {d: config_of(a) for d, a in c.docks.items()} == {
        "dock1": "/logs/dock-dock1.json5",
        "dock2": "/logs/dock-dock2.json5",
    }
    assert c.fleet is not None and c.fleet_first is not None
    assert config_of(c.fleet) == config_of(c.fleet_first) == "/logs/fleet.json5"
    assert {r: config_of(a) for r, a in c.agents.items()} == {
        f"cobot{i}": f"/logs/agent-cobot{i}.json5" for i in range(1, 6)
    }
    assert c.observer is not None and config_of(c.observer) == "/logs/observer.json5"
    # without --secure no child names a config
    plain = commands("busy_day", rerun="save:/tmp/x.rrd")
    assert all("--zenoh-config" not in a for a in [plain.router, plain.sim, *plain.agents.values()])


def test_secure_without_the_roles_configs_or_with_a_role_missing_is_refused():
    path = EXAMPLES / "paper_waypoints.toml"
    with pytest.raises(UsageError, match="--secure: child_commands needs the roles' configs"):
        child_commands(load_scenario(path), path, RunOptions(secure=True), EP, "/logs", 20.0)
    partial = SecureSet(Path("/logs"), {"router": Path("/logs/router.json5")}, (EP,))
    with pytest.raises(UsageError, match=r"no role '[a-z0-9-]+' in /logs \(have \['router'\]\)"):
        commands("paper_waypoints", secure=partial)


def test_a_router_whose_free_port_was_taken_meanwhile_is_started_on_another(
    tmp_path, monkeypatch, no_orphans
):
    """The launcher's router, given a port somebody bound after it was picked (the other
    test worker's run), exits; the launcher starts it again on the next free port and
    builds every child's command for that one."""
    import socket

    from cobot import net
    from launch import run
    from launch.procs import Supervisor

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        taken = busy.getsockname()[1]
        free = net.free_tcp_port()
        ports = iter([taken, free])
        monkeypatch.setattr(run, "free_tcp_port", lambda: next(ports))
        path = EXAMPLES / "paper_waypoints.toml"
        with Supervisor(tmp_path / "logs") as sup:
            ep, sec, cmds = run._start_router(
                sup, load_scenario(path), path, RunOptions(), tmp_path / "logs", 5.0
            )
            (router,) = sup.children
            assert router.returncode() is None
        assert ep == net.tcp_endpoint(free) and sec is None
        assert cmds.router[-1] == ep and ep in cmds.sim
