"""Authentication and per-role access control, with real processes.

One secure fleet (``cobot run --secure --keep-alive``: router with the generated
ACL, lockstep sim, two agents, the fleet manager, every one with its role's
config) is shared by the tests of this module:

- an anonymous session cannot even open (the router refuses it): it learns and
  changes nothing;
- agent a's puts on b's motors never reach the simulator (its stale-motors count
  does not move, b holds its pose), while the same puts on a's own key do arrive
  (so the measurement can fail);
- an observer cannot submit or cancel, nor see who is alive;
- an operator submits and cancels, and cannot command a robot directly;
- a wrong password is a clear error and exit code 2 from every ``cobot`` process
  that connects (sim, agent, dock, fleet, observe, task);
- no password is in any log.

Plus the pure parts: the generated rules, files 0600, the stack leader's check.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from cobot_procs import REPO, Proc, child_env, cobot_argv, wait_until
from test_e2e_runtime import cobot_run

from cobot import net, security, wire
from cobot.errors import UsageError
from fleet.client import FleetClient
from launch import cli
from launch.secure import SecureSet, init_dir
from robot_agent.inboxes import StackInbox
from robot_agent.stack import leaders_allocation

pytestmark = pytest.mark.timeout(400)
KEYS = wire.Keys()
USERS = ("router", "sim", "agent-a", "agent-b", "fleet", "observer", "operator", "admin")

SCENARIO = """
    name = "secure-pair"
    duration_s = 600
    [world]
    control_period_s = 0.02
    [fleet]
    charge_below = 0.05
    [[robots]]
    id = "a"
    position_m = [-1.0, 0.0, 1.0]
    [[robots]]
    id = "b"
    position_m = [1.0, 0.0, 1.0]
"""


# ---------------------------------------------------------------------------
# pure
# ---------------------------------------------------------------------------


def _rules(role: str, all_roles: tuple[security.Role, ...]) -> dict[str, dict]:
    acl = security.access_control(all_roles)
    policy = next(p for p in acl["policies"] if p["subjects"] == [role])
    return {r["id"]: r for r in acl["rules"] if r["id"] in policy["rules"]}


def test_rules_are_default_deny_and_per_role():
    all_roles = security.roles(["a", "b"], ["d1"])
    acl = security.access_control(all_roles)
    assert acl["default_permission"] == "deny" and acl["enabled"] is True
    assert {s["id"] for s in acl["subjects"]} == {
        "sim", "agent-a", "agent-b", "dock-d1", "fleet", "observer", "operator", "admin",
    }  # fmt: skip
    a = _rules("agent-a", all_roles)
    assert a["agent-a:put"]["key_exprs"] == [
        "cobot/robot/a/state", "cobot/robot/a/motors", "cobot/robot/a/status",
        "cobot/robot/a/allocation",
    ]  # fmt: skip
    assert a["agent-a:put"]["flows"] == ["ingress"]
    asks = a["agent-a:ask"]["key_exprs"]
    assert "cobot/robot/b/arm" in asks and "cobot/robot/a/arm" not in asks  # arm requests
    assert not any(k.endswith("/task") for k in asks)  # goto, cancel, ...: the fleet's
    assert "cobot/sim/world" not in asks  # spawn, remove: admin's
    assert {"cobot/sim/world/describe", "cobot/sim/world/uncouple/a"} <= set(asks)
    assert not any("uncouple/b" in k or "uncouple/*" in k for k in asks)
    fl = _rules("fleet", all_roles)
    assert "cobot/robot/*/task" in fl["fleet:ask"]["key_exprs"]
    assert "cobot/sim/world" not in fl["fleet:ask"]["key_exprs"]
    task_askers = {
        p["subjects"][0]
        for p in acl["policies"]
        for r in acl["rules"]
        if r["id"] in p["rules"] and "query" in r["messages"] and r["flows"] == ["ingress"]
        and r["permission"] == "allow"
        and any(k.endswith("/task") or k.endswith("/**") for k in r["key_exprs"])
        and not all(k.startswith("cobot/fleet/") for k in r["key_exprs"])
    }  # fmt: skip
    assert task_askers == {"fleet", "admin"}, task_askers
    obs = _rules("observer", all_roles)
    assert "observer:put" not in obs and "observer:serve" not in obs
    assert "cobot/sim/world" not in obs["observer:ask"]["key_exprs"]
    assert obs["observer:no-query"]["key_exprs"] == ["cobot/fleet/tasks/submit"]
    assert obs["observer:no-query"]["permission"] == "deny"
    op = _rules("operator", all_roles)
    assert op["operator:ask"]["key_exprs"] == ["cobot/fleet/tasks/**", "cobot/fleet/robots"]
    sim = _rules("sim", all_roles)
    assert "cobot/robot/b/sensors" in sim["sim:put"]["key_exprs"]
    assert "cobot/dock/d1/flow" in sim["sim:put"]["key_exprs"]
    with pytest.raises(Exception, match="robot ids repeat"):
        security.roles(["a", "a"], [])


def test_the_docs_list_every_roles_allowed_keys():
    """docs/ARCHITECTURE.md's table is the one cobot/security.py makes (stale: fails)."""
    doc = (REPO / "docs" / "ARCHITECTURE.md").read_text()
    m = re.search(r"<!-- allowed-keys:[^\n]*-->\n(.*?)<!-- /allowed-keys -->", doc, re.S)
    assert m, "docs/ARCHITECTURE.md has no allowed-keys table"
    assert m.group(1) == security.docs_table(), (
        "docs/ARCHITECTURE.md's allowed keys are stale: paste `cobot secure keys` between "
        "the allowed-keys markers"
    )
    rows = {ln.split(" | ")[0].strip("| `") for ln in m.group(1).splitlines()[2:] if ln}
    assert rows >= {"sim", "agent-<id>", "dock-<id>", "fleet", "observer", "operator", "admin"}


def test_init_writes_private_files_and_never_prints_passwords(tmp_path, capsys):
    scn = tmp_path / "s.toml"
    scn.write_text(textwrap.dedent(SCENARIO))
    argv = ["secure", "init", str(tmp_path / "sec"), "--world", str(scn)]
    assert cli.main([*argv, "--connect", "tcp/127.0.0.1:7999"]) == 0
    printed = capsys.readouterr().out
    assert "agent-a: --zenoh-config" in printed
    s = SecureSet(tmp_path / "sec", {u: tmp_path / "sec" / f"{u}.json5" for u in USERS}, ())
    expected = set(USERS)
    for p in [*s.files.values(), tmp_path / "sec" / "credentials.txt"]:
        assert (p.stat().st_mode & 0o777) == 0o600, p
    cfg = json.loads(s.config("agent-a").read_text())
    assert cfg["mode"] == "client" and cfg["transport"]["auth"]["usrpwd"]["user"] == "agent-a"
    assert cfg["connect"]["endpoints"] == ["tcp/127.0.0.1:7999"]
    router = json.loads(s.config("router").read_text())
    assert router["access_control"]["default_permission"] == "deny"
    users = dict(ln.split(":") for ln in (tmp_path / "sec" / "credentials.txt").read_text().split())
    assert set(users) == expected - {"router"}
    assert len(set(users.values())) == len(users)  # one password each
    assert not any(pw in printed for pw in users.values())
    with pytest.raises(UsageError, match="--world"):
        init_dir(tmp_path / "x", tmp_path / "missing.toml")


def test_only_the_elected_leaders_allocation_counts():
    alloc = wire.StackAllocation(
        stack_id="stack-a",
        tick=3,
        leader="b",
        members=(wire.MemberCommands(robot_id="b", commands=(0.0,) * 6),),
    )
    assert leaders_allocation(alloc, "stack-a", "b")
    assert not leaders_allocation(alloc, "stack-a", "a")  # a claims b's role: ignored
    assert not leaders_allocation(alloc, "stack-x", "b")
    assert not leaders_allocation(alloc, "stack-a", None)


def test_a_forged_allocation_does_not_push_out_the_leaders():
    """Member c of stack-a waits for leader a's allocation of tick 3; b puts one for
    the same stack and tick claiming to lead, after a's: c still flies a's, and a
    successor takes over a's goals, not b's."""

    def alloc(leader: str, u: float) -> wire.StackAllocation:
        return wire.StackAllocation(
            stack_id="stack-a",
            tick=3,
            leader=leader,
            members=(wire.MemberCommands(robot_id=leader, commands=(u,) * 6),),
        )

    inbox = StackInbox("c")
    inbox.offer(alloc("a", 0.1))
    inbox.offer(alloc("b", 1.0))
    got = inbox.wait("stack-a", 3, time.monotonic() + 0.1, lambda: False, leader="a")
    assert got is not None and got.leader == "a" and got.members[0].commands[0] == 0.1
    assert inbox.latest("stack-a", "a").leader == "a"
    assert inbox.wait("stack-a", 3, time.monotonic() + 0.05, lambda: False, leader="d") is None


# ---------------------------------------------------------------------------
# a secure fleet, shared
# ---------------------------------------------------------------------------


class Fleet:
    def __init__(self, root: Path, endpoint: str, run_out: Path) -> None:
        self.logs = root / "logs"
        self.endpoint = endpoint
        self.run_out = run_out

    def config(self, user: str) -> Path:
        return self.logs / f"{user}.json5"

    def open(self, user: str) -> object:
        return net.open_session(net.NetConfig(config_file=str(self.config(user))))

    def describe(self, session: object, key: str = KEYS.world()) -> wire.WorldReply:
        req = wire.WorldRequest(op="describe")
        return net.request(session, key, req, wire.WorldReply, timeout_s=10.0)


@pytest.fixture(scope="module")
def fleet(tmp_path_factory) -> Iterator[Fleet]:
    root = tmp_path_factory.mktemp("secure")
    scn = root / "scenario.toml"
    scn.write_text(textwrap.dedent(SCENARIO))
    port = net.free_tcp_port()
    with cobot_run(root, scn, "--secure", "--keep-alive", "--port", str(port)) as proc:
        f = Fleet(root, net.tcp_endpoint(port), root / "run.out")
        line = wait_until(
            lambda: re.search(r"fleet running: .*", f.run_out.read_text(errors="replace")), 180
        )
        assert line, f.run_out.read_text(errors="replace")[-3000:]
        f.running_line = line.group(0)
        with f.open("admin") as admin:  # the sim answers (a loaded machine starts slowly)
            assert wait_until(lambda: _described(f, admin), 60.0), f.run_out.read_text()[-3000:]
            # and both agents are up (their tokens): at load they came 60 s after the sim
            assert wait_until(lambda: _alive(admin) >= {"a", "b"}, 240.0), _alive(admin)
        yield f
        assert proc.poll() is None, f.run_out.read_text(errors="replace")[-3000:]


def test_fleet_running_line_names_the_operators_config(fleet):
    ready = (fleet.logs / "router.log").read_text()
    assert "access control on (" in ready and "default deny), user/password required" in ready
    assert f"--zenoh-config {fleet.config('operator')}" in fleet.running_line
    assert fleet.endpoint in fleet.running_line


def test_anonymous_session_is_refused(fleet):
    cfg = fleet.logs / "anonymous.json5"
    cfg.write_text(
        json.dumps(
            {
                "mode": "client",
                "connect": {"endpoints": [fleet.endpoint], "timeout_ms": 1500},
                "scouting": {"multicast": {"enabled": False}},
            }
        )
    )
    with pytest.raises(net.NetError, match="Timeout"):
        net.open_session(net.NetConfig(config_file=str(cfg)))


def _described(fleet: Fleet, admin: object) -> bool:
    try:
        return {"a", "b"} <= {b.body_id for b in fleet.describe(admin).bodies}
    except net.NoReplyError:
        return False


def _alive(admin: object) -> set[str]:
    replies = admin.liveliness().get(KEYS.alive_all(), timeout=2.0)  # type: ignore[attr-defined]
    return {KEYS.id_of(r.ok.key_expr, "alive") for r in replies if r.ok is not None}


def _stale(fleet: Fleet, admin: object) -> int:
    return int(json.loads(fleet.describe(admin).reason)["stale_motors"])


def _body(reply: wire.WorldReply, body_id: str) -> wire.BodyInfo:
    return next(b for b in reply.bodies if b.body_id == body_id)


def test_agent_a_cannot_drive_b_but_reaches_its_own_key(fleet):
    with fleet.open("admin") as admin, fleet.open("agent-a") as rogue:
        w0 = fleet.describe(admin)
        b0 = _body(w0, "b").position_m
        stale0 = _stale(fleet, admin)
        n = 60
        tick = int(w0.tick or 0)
        for i in range(n):  # b's motors at full thrust, for ticks now on and far ahead
            if i % 20 == 0:
                tick = int(fleet.describe(admin).tick or 0)
            tick += 1
            for t in (tick, 10**9 + i):
                m = wire.Motors(robot_id="b", tick=t, commands=(1.0,) * 6)
                rogue.put(KEYS.motors("b"), wire.encode(m))
            time.sleep(0.01)
        time.sleep(1.0)
        stale1 = _stale(fleet, admin)
        b1 = _body(fleet.describe(admin), "b").position_m
        # the same session on its own motors key, a harmless far-future tick: counted
        for i in range(n):
            m = wire.Motors(robot_id="a", tick=2 * 10**9 + i, commands=(0.0,) * 6)
            rogue.put(KEYS.motors("a"), wire.encode(m))
        assert wait_until(lambda: _stale(fleet, admin) - stale1 >= n // 2, 10.0)
    assert stale1 - stale0 < 3, (stale0, stale1)  # none of b's reached the sim
    # b held its pose (full thrust for even one 20 ms tick moves it ~2.5 cm)
    assert max(abs(x - y) for x, y in zip(b0, b1, strict=True)) < 0.01, (b0, b1)


def test_observer_can_neither_submit_nor_cancel_nor_list_presence(fleet):
    with fleet.open("operator") as op_s, fleet.open("observer") as obs_s:
        op = FleetClient(op_s, KEYS)
        assert op.wait_ready(30.0)
        tid = op.submit({"kind": "hold", "duration_s": 120.0}, request_id="sec-obs")
        obs = FleetClient(obs_s, KEYS, timeout_s=1.0)
        with pytest.raises(net.NoReplyError):
            obs.submit({"kind": "hold", "duration_s": 1.0}, request_id="sec-obs-2", retries=0)
        with pytest.raises(net.NoReplyError):
            obs.cancel(tid, "observer says so")
        assert op.get(tid).state not in ("cancelled", "failed")
        assert not any(t.request_id == "sec-obs-2" for t in op.list())
        assert [r for r in obs_s.liveliness().get(f"{KEYS.root}/**", timeout=1.0) if r.ok] == []
        # it reads the tasks and describes the world, on the describe-only key
        assert obs.get(tid).task_id == tid and tid in {t.task_id for t in obs.list()}
        bodies = fleet.describe(obs_s, KEYS.world_view()).bodies
        assert {b.body_id for b in bodies} >= {"a", "b"}
        remove = wire.WorldRequest(op="remove", body_id="b")
        with pytest.raises(net.RemoteError, match="answers describe only"):
            net.request(obs_s, KEYS.world_view(), remove, wire.WorldReply, timeout_s=2.0)
        with pytest.raises(net.NoReplyError):  # sim/world itself: denied
            net.request(obs_s, KEYS.world(), remove, wire.WorldReply, timeout_s=1.0)
        assert "b" in {b.body_id for b in fleet.describe(obs_s, KEYS.world_view()).bodies}
        op.cancel(tid, "cleanup")


def test_operator_submits_and_cancels_but_cannot_command_a_robot(fleet):
    with fleet.open("operator") as s, fleet.open("admin") as admin:
        fc = FleetClient(s, KEYS)
        assert fc.wait_ready(30.0)
        tid = fc.submit({"kind": "hold", "duration_s": 120.0}, request_id="sec-op")
        assert wait_until(lambda: fc.get(tid).state in ("assigned", "active"), 30.0)
        assert fc.cancel(tid, "operator").state == "cancelled"
        cancel = wire.TaskRequest(op="cancel")
        with pytest.raises(net.NoReplyError):
            net.request(s, KEYS.task("a"), cancel, wire.TaskReply, timeout_s=1.0)
        stale0 = _stale(fleet, admin)
        for i in range(30):
            m = wire.Motors(robot_id="a", tick=3 * 10**9 + i, commands=(0.0,) * 6)
            s.put(KEYS.motors("a"), wire.encode(m))
        time.sleep(1.0)
        assert _stale(fleet, admin) - stale0 < 3


def test_only_the_fleet_and_admin_command_a_robot(fleet):
    """robot/<id>/task (goto, cancel, dock, ...) answers the fleet and admin only; an
    agent reaches another robot's arm key alone, and that key answers arm only."""
    cancel = wire.TaskRequest(op="cancel", task_id="nothing-running")
    disarm = wire.TaskRequest(op="arm", port="bottom", armed=False, target_id="a")
    with fleet.open("agent-a") as a, fleet.open("admin") as admin, fleet.open("fleet") as f:
        for s in (admin, f):  # the same request is answered for these two (can fail)
            r = net.request(s, KEYS.task("b"), cancel, wire.TaskReply, timeout_s=10.0)
            assert r.robot_id == "b" and r.ok, r
        with pytest.raises(net.NoReplyError):
            net.request(a, KEYS.task("b"), cancel, wire.TaskReply, timeout_s=1.0)
        r = net.request(a, KEYS.arm("b"), disarm, wire.TaskReply, timeout_s=10.0)
        assert r.ok and r.robot_id == "b", r
        goto = wire.TaskRequest(op="goto", position_m=(0.0, 0.0, 1.0), quat_wxyz=(1.0, 0, 0, 0))
        for req in (cancel, goto):  # refused, and nothing changes
            r = net.request(a, KEYS.arm("b"), req, wire.TaskReply, timeout_s=10.0)
            assert not r.ok and "answers arm only" in r.reason, r


def test_the_world_changes_only_for_admin_and_an_agent_uncouples_only_itself(fleet):
    """sim/world (spawn, remove) is admin's; agents and the fleet describe on
    sim/world/describe; agent a uncouples a only (its own key, the sim checks the body)."""
    remove = wire.WorldRequest(op="remove", body_id="b")
    with fleet.open("agent-a") as a, fleet.open("fleet") as f, fleet.open("admin") as admin:
        for s in (a, f):
            with pytest.raises(net.NoReplyError):
                net.request(s, KEYS.world(), remove, wire.WorldReply, timeout_s=1.0)
            assert {"a", "b"} <= {b.body_id for b in fleet.describe(s, KEYS.world_view()).bodies}
        # a refused remove of a body the world does not hold: admin reaches it (can fail)
        ghost = wire.WorldRequest(op="remove", body_id="ghost")
        r = net.request(admin, KEYS.world(), ghost, wire.WorldReply, timeout_s=10.0)
        assert not r.ok and "ghost" in r.reason, r
        free_b = wire.WorldRequest(op="uncouple", body_id="b", requester="a")
        with pytest.raises(net.NoReplyError):  # b's key: denied to a
            net.request(a, KEYS.world_uncouple("b"), free_b, wire.WorldReply, timeout_s=1.0)
        with pytest.raises(
            net.RemoteError, match="answers uncouple of 'a' only"
        ):  # a's key, b's body
            net.request(a, KEYS.world_uncouple("a"), free_b, wire.WorldReply, timeout_s=10.0)
        free_a = wire.WorldRequest(op="uncouple", body_id="a", requester="a")
        r = net.request(a, KEYS.world_uncouple("a"), free_a, wire.WorldReply, timeout_s=10.0)
        assert not r.ok and "coupled" in r.reason, r  # reached the world: a is not coupled
        # the fleet frees any body (a payload), on that body's key
        r = net.request(f, KEYS.world_uncouple("b"), free_b, wire.WorldReply, timeout_s=10.0)
        assert not r.ok and "coupled" in r.reason, r
        assert {"a", "b"} <= {x.body_id for x in fleet.describe(admin).bodies}


def test_an_allocation_comes_only_from_its_leaders_own_key(fleet):
    """Agent a's allocation claiming b leads: on b's key the router lets it reach no one;
    on a's own key a receiver drops it (the key's robot must be the leader), while a's
    allocation as leader on its own key arrives."""
    kept: list[wire.StackAllocation] = []
    drops = net.DropCounter()

    def alloc(leader: str) -> bytes:
        members = (wire.MemberCommands(robot_id=leader, commands=(1.0,) * 6),)
        m = wire.StackAllocation(stack_id="stack-x", tick=1, leader=leader, members=members)
        return wire.encode(m)

    with fleet.open("admin") as admin, fleet.open("agent-a") as a:
        cb = net.guarded_keyed(
            lambda k, m: kept.append(m), wire.StackAllocation, drops, KEYS, "allocation", "leader"
        )
        sub = admin.declare_subscriber(KEYS.allocation_all(), cb)
        try:
            time.sleep(0.5)
            for _ in range(5):
                a.put(KEYS.allocation("b"), alloc("b"))  # denied by the router
                a.put(KEYS.allocation("a"), alloc("b"))  # arrives, dropped: not a's claim
                a.put(KEYS.allocation("a"), alloc("a"))  # arrives, kept
            assert wait_until(lambda: len(kept) >= 5 and drops.total >= 5, 10.0), (kept, drops)
            time.sleep(0.5)
        finally:
            sub.undeclare()
    assert {m.leader for m in kept} == {"a"}, kept
    assert drops.count(KEYS.allocation("a")) == 5 and drops.count(KEYS.allocation("b")) == 0


def test_a_robot_without_a_role_stops_with_a_clear_error(fleet, tmp_path):
    """An agent for a robot not in the scenario, given another agent's file: exit 2 at
    once, saying how to make its role (the ACL is fixed at the router's start)."""
    p = subprocess.run(
        cobot_argv("agent", "--id", "z", "--zenoh-config", str(fleet.config("agent-a"))),
        cwd=REPO,
        env=child_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 2, (p.returncode, p.stderr[-2000:])
    assert "authenticates as 'agent-a', not 'agent-z'" in p.stderr, p.stderr[-2000:]
    assert "--extra-robot z" in p.stderr
    scn = tmp_path / "s.toml"
    scn.write_text(textwrap.dedent(SCENARIO))
    s = init_dir(tmp_path / "sec", scn, extra_robots=["z"], extra_docks=["d9"])
    assert {"agent-z", "dock-d9"} <= set(s.files)
    router = json.loads(s.config("router").read_text())
    sim = next(r for r in router["access_control"]["rules"] if r["id"] == "sim:put")
    assert "cobot/robot/z/sensors" in sim["key_exprs"] and "cobot/dock/d9/flow" in sim["key_exprs"]
    with pytest.raises(UsageError, match="is not an id"):
        init_dir(tmp_path / "sec2", scn, extra_robots=["bad id"])


def _bad(fleet: Fleet, user: str) -> Path:
    # the operator's file with another user name (a dock: this fleet has none) and a
    # password the router does not know
    cfg = json.loads(fleet.config("operator").read_text())
    cfg["transport"]["auth"]["usrpwd"]["user"] = user
    cfg["transport"]["auth"]["usrpwd"]["password"] = "not-the-password-0000"
    cfg["connect"]["timeout_ms"] = 2000
    p = fleet.logs / f"bad-{user}.json5"
    p.write_text(json.dumps(cfg))
    return p


def test_wrong_password_is_a_clear_error_and_exit_2_from_every_process(fleet):
    world = str(fleet.logs.parent / "scenario.toml")
    docked = fleet.logs.parent / "with-dock.toml"
    dock = '[[docks]]\nid = "d1"\nport_position_m = [0.0, 2.0, -0.7]\nport_axis = [0, 0, 1]\n'
    docked.write_text(textwrap.dedent(SCENARIO) + dock)
    cases = {
        "dock-d1": ["dock", "--id", "d1", "--world", str(docked)],
        "sim": ["sim", "--world", world],
        "agent-a": ["agent", "--id", "a"],
        "fleet": ["fleet", "--world", world, "--db", str(fleet.logs / "bad.db")],
        "observer": ["observe", "--save", str(fleet.logs / "bad.rrd")],
        "operator": ["task", "list"],
    }
    procs = {
        u: subprocess.Popen(
            cobot_argv(*argv, "--zenoh-config", str(_bad(fleet, u))),
            cwd=REPO,
            env=child_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for u, argv in cases.items()
    }
    for user, p in procs.items():
        try:
            out, err = p.communicate(timeout=90)
        except subprocess.TimeoutExpired:
            p.kill()
            p.communicate()
            pytest.fail(f"{user}: still running after 90 s with a wrong password")
        assert p.returncode == 2, (user, p.returncode, err[-2000:])
        assert f"refused the session of user {user!r}" in err, (user, err[-2000:])


def test_no_password_in_any_log(fleet):
    users = dict(ln.split(":", 1) for ln in (fleet.logs / "credentials.txt").read_text().split())
    texts = {p.name: p.read_text(errors="replace") for p in fleet.logs.glob("*.log")}
    texts["run.out"] = fleet.run_out.read_text(errors="replace")
    for name, text in texts.items():
        for user, pw in users.items():
            assert pw not in text, f"{user}'s password in {name}"
    assert os.stat(fleet.logs / "credentials.txt").st_mode & 0o077 == 0


def test_tls_option_is_mutual(tmp_path):
    """``--tls``: the router asks for a certificate of the fleet's CA; a client with the
    right password but no certificate is refused, one with its role's is let in."""
    scn = tmp_path / "s.toml"
    scn.write_text(textwrap.dedent(SCENARIO))
    ep = net.tcp_endpoint(net.free_tcp_port())
    s = init_dir(tmp_path / "sec", scn, connect=[ep], tls=True)
    op = json.loads(s.config("operator").read_text())
    assert op["connect"]["endpoints"] == [ep.replace("tcp/", "tls/")]
    router = Proc(
        cobot_argv("router", "--zenoh-config", str(s.config("router"))), "cobot router: ready"
    )
    try:
        with net.open_session(net.NetConfig(config_file=str(s.config("operator")))) as ok:
            assert ok.zid() is not None
        tls = op["transport"]["link"]["tls"]
        del tls["connect_private_key"], tls["connect_certificate"]
        op["connect"]["timeout_ms"] = 1500
        bare = tmp_path / "no-cert.json5"
        bare.write_text(json.dumps(op))
        with pytest.raises(net.NetError, match="refused the session of user 'operator'"):
            net.open_session(net.NetConfig(config_file=str(bare)))
    finally:
        router.stop()
