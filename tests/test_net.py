"""Zenoh configuration, guarded callbacks and the router, over real Zenoh on loopback.

Every session uses free loopback ports with multicast scouting off and is closed
by a ``with`` block; every router subprocess is stopped and reaped.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import cobot_procs
import pytest
import zenoh

from cobot import net, wire
from cobot.errors import UsageError
from cobot.net import DropCounter, NetConfig, NetError, open_session

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(60)


def wait_until(pred: Callable[[], object], timeout_s: float = 5.0) -> object:
    """:func:`cobot_procs.wait_until` with this module's 5 s default."""
    return cobot_procs.wait_until(pred, timeout_s)


def cfg_json(cfg: zenoh.Config, key: str) -> object:
    return json.loads(cfg.get_json(key))


def client(endpoint: str) -> NetConfig:
    return NetConfig(mode="client", connect=(endpoint,))


# ---------------------------------------------------------------------------
# Router subprocess
# ---------------------------------------------------------------------------


class Router:
    """``cobot router`` in a subprocess; ``stop()`` sends a signal and reaps it."""

    def __init__(self, *args: str) -> None:
        env = {k: v for k, v in os.environ.items() if k != net.CONFIG_ENV}
        env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "launch.cli", "router", *args],
            cwd=REPO,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        self.ready_line = self.next_line(20.0)
        if "ready" not in self.ready_line:
            self.stop()
            pytest.fail(f"router did not start: {self.ready_line!r} {self.proc.stderr.read()}")

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))

    def next_line(self, timeout_s: float) -> str:
        try:
            return self.lines.get(timeout=timeout_s)
        except queue.Empty:
            return ""

    def stop(self, sig: int = signal.SIGTERM) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise


@pytest.fixture(scope="module")
def router() -> Iterator[str]:
    port = net.free_tcp_port()
    endpoint = net.tcp_endpoint(port)
    r = Router("--listen", endpoint)
    yield endpoint
    assert r.stop() == 0


# ---------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------


def test_client_defaults_need_nothing_installed():
    cfg = NetConfig().to_zenoh()
    assert cfg_json(cfg, "mode") == "client"
    assert cfg_json(cfg, "connect/endpoints") == [net.DEFAULT_ROUTER_ENDPOINT]
    assert cfg_json(cfg, "listen/endpoints") == []
    assert cfg_json(cfg, "scouting/multicast/enabled") is False
    assert cfg_json(cfg, "connect/timeout_ms") == net.DEFAULT_CLIENT_CONNECT_TIMEOUT_MS
    assert net.DEFAULT_ROUTER_ENDPOINT == "tcp/127.0.0.1:7447"


@pytest.mark.parametrize(
    "mode, connect, listen",
    [
        ("peer", [net.DEFAULT_ROUTER_ENDPOINT], ["tcp/127.0.0.1:0"]),
        ("router", [], [net.DEFAULT_ROUTER_ENDPOINT]),
    ],
)
def test_peer_and_router_defaults(mode, connect, listen):
    cfg = NetConfig(mode=mode).to_zenoh()
    assert cfg_json(cfg, "mode") == mode
    assert cfg_json(cfg, "connect/endpoints") == connect
    assert cfg_json(cfg, "listen/endpoints") == listen
    assert cfg_json(cfg, "scouting/multicast/enabled") is False
    assert cfg_json(cfg, "connect/timeout_ms") == 0  # never blocks at start-up


def test_explicit_settings():
    n = NetConfig(
        mode="peer",
        connect=("tcp/10.0.0.2:7447", "udp/[::1]:7000"),
        listen=("tcp/0.0.0.0:7448",),
        lease_ms=1000,
        keep_alive=4,
        connect_timeout_ms=-1,
    )
    cfg = n.to_zenoh()
    assert cfg_json(cfg, "connect/endpoints") == ["tcp/10.0.0.2:7447", "udp/[::1]:7000"]
    assert cfg_json(cfg, "listen/endpoints") == ["tcp/0.0.0.0:7448"]
    assert cfg_json(cfg, "transport/link/tx/lease") == 1000
    assert cfg_json(cfg, "transport/link/tx/keep_alive") == 4
    assert cfg_json(cfg, "connect/timeout_ms") == -1
    assert "peer" in n.describe() and "10.0.0.2" in n.describe()


JSON5 = """{
  // a user's own Zenoh configuration
  mode: "peer",
  connect: { endpoints: ["tcp/192.168.1.10:7447"] },
  listen: { endpoints: ["tcp/127.0.0.1:0"] },
  scouting: { multicast: { enabled: true } },
}"""


def test_config_file_is_the_base(tmp_path):
    f = tmp_path / "zenoh.json5"
    f.write_text(JSON5)
    cfg = NetConfig(config_file=str(f)).to_zenoh()
    assert cfg_json(cfg, "mode") == "peer"
    assert cfg_json(cfg, "connect/endpoints") == ["tcp/192.168.1.10:7447"]
    assert cfg_json(cfg, "scouting/multicast/enabled") is True  # the file's choice stands
    # Explicit flags override the file; a forced mode (cobot router) wins.
    cfg = NetConfig(config_file=str(f), connect=("tcp/127.0.0.1:9000",), mode="router").to_zenoh()
    assert cfg_json(cfg, "connect/endpoints") == ["tcp/127.0.0.1:9000"]
    assert cfg_json(cfg, "mode") == "router"
    assert cfg_json(cfg, "listen/endpoints") == ["tcp/127.0.0.1:0"]


def test_config_file_from_env_and_flag(tmp_path, monkeypatch):
    f = tmp_path / "zenoh.json5"
    f.write_text(JSON5)
    parser = argparse.ArgumentParser()
    net.add_net_arguments(parser)
    monkeypatch.setenv(net.CONFIG_ENV, str(f))
    assert net.net_config_from_args(parser.parse_args([])).config_file == str(f)
    other = tmp_path / "other.json5"
    other.write_text("{mode: 'client'}")
    args = parser.parse_args(["--zenoh-config", str(other)])
    n = net.net_config_from_args(args)
    assert n.config_file == str(other) and n.effective_mode() == "client"
    monkeypatch.delenv(net.CONFIG_ENV)
    assert net.net_config_from_args(parser.parse_args([])).config_file is None


def test_bad_config_files(tmp_path):
    with pytest.raises(UsageError, match="--zenoh-config: no such file"):
        NetConfig(config_file=str(tmp_path / "missing.json5"))
    bad = tmp_path / "bad.json5"
    bad.write_text("{mode: ")
    with pytest.raises(NetError, match=r"--zenoh-config .*bad.json5"):
        NetConfig(config_file=str(bad)).to_zenoh()


@pytest.mark.parametrize(
    "endpoint",
    [
        "tcp/127.0.0.1:7447",
        "tcp/[::1]:7447",
        "udp/host.local:9",
        "tcp/0.0.0.0:0",
        "tls/example.org:7447",
        "unixsock-stream/tmp/z.sock",
        "tcp/127.0.0.1:7447#iface=lo",
    ],
)
def test_good_endpoints(endpoint):
    assert net.check_endpoint(endpoint) == endpoint


@pytest.mark.parametrize(
    "endpoint",
    [
        "",
        "127.0.0.1:7447",
        "tcp/127.0.0.1",
        "tcp/:7447",
        "tcp/127.0.0.1:port",
        "tcp/127.0.0.1:70000",
        "TCP/x:1",
        7447,
    ],
)
def test_bad_endpoints(endpoint):
    with pytest.raises(UsageError, match="--connect"):
        NetConfig(connect=(endpoint,))


def test_cli_flags():
    parser = argparse.ArgumentParser()
    net.add_net_arguments(parser)
    args = parser.parse_args(
        [
            "--connect",
            "tcp/10.0.0.1:7447,tcp/10.0.0.2:7447",
            "--connect",
            "tcp/10.0.0.3:1",
            "--listen",
            "tcp/127.0.0.1:7500",
            "--mode",
            "peer",
            "--lease-ms",
            "1000",
            "--key-root",
            "lab2/cobot",
        ]
    )
    n = net.net_config_from_args(args)
    assert n.connect == ("tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447", "tcp/10.0.0.3:1")
    assert n.listen == ("tcp/127.0.0.1:7500",) and n.mode == "peer" and n.lease_ms == 1000
    assert net.keys_from_args(args).sensors("r1") == "lab2/cobot/robot/r1/sensors"
    defaults = net.net_config_from_args(parser.parse_args([]))
    assert defaults.connect is None and defaults.mode is None
    assert net.keys_from_args(parser.parse_args([])).root == "cobot"
    with pytest.raises(UsageError, match="--key-root"):
        net.keys_from_args(parser.parse_args(["--key-root", "a/*"]))
    with pytest.raises(UsageError, match="--lease-ms"):
        net.net_config_from_args(parser.parse_args(["--lease-ms", "0"]))
    with pytest.raises(UsageError, match="--connect: 'nowhere'"):
        net.net_config_from_args(parser.parse_args(["--connect", "nowhere"]))
    router_parser = argparse.ArgumentParser()
    net.add_net_arguments(router_parser, modes=(), key_root=False)
    with pytest.raises(SystemExit):
        router_parser.parse_args(["--mode", "peer"])


def test_router_command_rejects_bad_endpoint(capsys):
    from launch.cli import main

    assert main(["router", "--listen", "bogus"]) == 2
    assert "--listen: 'bogus' is not an endpoint" in capsys.readouterr().err


def test_free_tcp_port_is_bindable():
    port = net.free_tcp_port()
    assert 0 < port < 65536
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))


# ---------------------------------------------------------------------------
# Drop counter
# ---------------------------------------------------------------------------


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_drop_counter_logs_once_per_key_per_second(caplog):
    clock = FakeClock()
    c = DropCounter(interval_s=1.0, clock=clock)
    with caplog.at_level(logging.WARNING, logger="cobot.net"):
        for _ in range(5):
            c.drop("cobot/robot/r1/motors", "motors.commands[0]: nan is not finite")
        c.drop("cobot/robot/r2/motors", "not valid msgpack")
        clock.t += 0.999
        c.drop("cobot/robot/r1/motors", "still bad")
        clock.t += 0.002
        c.drop("cobot/robot/r1/motors", "bad again")
    msgs = [r.getMessage() for r in caplog.records]
    assert msgs == [
        "dropped message on cobot/robot/r1/motors: motors.commands[0]: nan is not finite",
        "dropped message on cobot/robot/r2/motors: not valid msgpack",
        "dropped message on cobot/robot/r1/motors: bad again (+5 more since last report)",
    ]
    assert c.count("cobot/robot/r1/motors") == 7 and c.count("cobot/robot/r2/motors") == 1
    assert c.total == 8 and c.last_reason("cobot/robot/r1/motors") == "bad again"
    assert c.counts() == {"cobot/robot/r1/motors": 7, "cobot/robot/r2/motors": 1}


def test_drop_counter_bounds_its_memory():
    c = DropCounter(max_keys=3, clock=FakeClock(), logger=logging.getLogger("quiet"))
    for i in range(10):
        c.drop(f"k/{i}", "bad")
    assert len(c.counts()) == 4 and c.count(DropCounter.OTHER) == 7 and c.total == 10


def test_drop_counter_is_thread_safe():
    c = DropCounter(logger=logging.getLogger("quiet"))
    threads = [
        threading.Thread(target=lambda: [c.drop("k", "bad") for _ in range(2000)]) for _ in range(4)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert c.count("k") == 8000


# ---------------------------------------------------------------------------
# Guarded callbacks on a real session
# ---------------------------------------------------------------------------

MOTORS = wire.Motors(robot_id="r1", tick=5, commands=(0.1, 0.2, 0.3, 0.4, 0.5, 0.6))


@pytest.fixture
def lone_peer() -> Iterator[zenoh.Session]:
    """A peer with nobody to talk to: its own publications reach its own subscribers."""
    n = NetConfig(mode="peer", connect=(), listen=(net.tcp_endpoint(net.free_tcp_port()),))
    with open_session(n) as s:
        yield s


def test_guarded_counts_garbage_without_raising(lone_peer):
    keys = wire.Keys()
    counter = DropCounter(logger=logging.getLogger("quiet"))
    got: list[tuple[str, wire.Motors]] = []

    def handler(key: str, msg: wire.Motors) -> None:
        if msg.tick == 13:
            raise RuntimeError("handler bug")
        got.append((key, msg))

    sub = lone_peer.declare_subscriber(
        keys.motors_all(), net.guarded(handler, wire.Motors, counter)
    )
    k1 = keys.motors("r1")
    lone_peer.put(k1, wire.encode(MOTORS))
    lone_peer.put(k1, b"\x00garbage")
    lone_peer.put(k1, wire.encode(wire.Clock(tick=1, time_s=0.0, mode="realtime")))
    lone_peer.put(keys.motors("r2"), wire.encode(wire.Motors(robot_id="r2", tick=13, commands=[0])))
    lone_peer.delete(k1)  # a DELETE sample has no payload: ignored, not counted
    lone_peer.put(k1, wire.encode(MOTORS))
    assert wait_until(lambda: len(got) == 2 and counter.total == 3)
    sub.undeclare()
    assert got == [(k1, MOTORS), (k1, MOTORS)]
    assert counter.count(k1) == 2 and counter.count(keys.motors("r2")) == 1
    assert "expected a motors message, got type 'clock'" == counter.last_reason(k1)
    assert "handler failed: RuntimeError('handler bug')" == counter.last_reason(keys.motors("r2"))


def test_guarded_accepts_a_decode_function(lone_peer):
    counter = DropCounter(logger=logging.getLogger("quiet"))
    got: list[wire.Message] = []
    sub = lone_peer.declare_subscriber(
        "cobot/any", net.guarded(lambda k, m: got.append(m), wire.decode_any, counter)
    )
    lone_peer.put("cobot/any", wire.encode(MOTORS))
    lone_peer.put("cobot/any", wire.encode(wire.ErrorReply(reason="x")))
    lone_peer.put("cobot/any", b"")
    assert wait_until(lambda: len(got) == 2 and counter.total == 1)
    sub.undeclare()
    assert got[0] == MOTORS and isinstance(got[1], wire.ErrorReply)


def test_guarded_keyed_drops_a_message_for_another_id(lone_peer):
    keys = wire.Keys("lab")
    counter = DropCounter(logger=logging.getLogger("quiet"))
    got: list[tuple[str, wire.Motors]] = []
    sub = lone_peer.declare_subscriber(
        "lab/**",
        net.guarded_keyed(
            lambda k, m: got.append((k, m)), wire.Motors, counter, keys, "motors", "robot_id"
        ),
    )
    lone_peer.put(keys.motors("r1"), wire.encode(MOTORS))  # robot_id r1: passed on
    lone_peer.put(keys.motors("r2"), wire.encode(MOTORS))  # r1's commands on r2's key
    lone_peer.put(keys.status("r1"), wire.encode(MOTORS))  # not a motors key
    lone_peer.put(keys.motors("r1"), b"\x00")  # malformed: guarded counts it as ever
    assert wait_until(lambda: len(got) == 1 and counter.total == 3)
    sub.undeclare()
    assert got == [(keys.motors("r1"), MOTORS)]
    assert counter.last_reason(keys.motors("r2")) == "robot_id 'r1' on the key of 'r2'"
    assert counter.last_reason(keys.status("r1")) == "key 'lab/robot/r1/status' is not a motors key"


# ---------------------------------------------------------------------------
# Through the router
# ---------------------------------------------------------------------------


def test_pub_sub_between_clients(router):
    keys = wire.Keys()
    counter = DropCounter()
    got: list[wire.Motors] = []
    with open_session(client(router)) as a, open_session(client(router)) as b:
        assert b.info.routers_zid(), "client is not connected to the router"
        sub = b.declare_subscriber(
            keys.motors("r1"), net.guarded(lambda k, m: got.append(m), wire.Motors, counter)
        )
        pub = a.declare_publisher(keys.motors("r1"))
        assert wait_until(lambda: pub.put(wire.encode(MOTORS)) or got)  # until routed
        pub.undeclare()
        sub.undeclare()
    assert got[0] == MOTORS and counter.total == 0


def task_server(
    session: zenoh.Session, keys: wire.Keys, robot_id: str, counter: DropCounter
) -> zenoh.Queryable:
    def handle(key: str, req: wire.TaskRequest) -> wire.TaskReply:
        if req.op == "cancel":
            raise RuntimeError("cancel not supported")
        cost = None if req.task is None else float(len(robot_id))
        return wire.TaskReply(ok=True, robot_id=robot_id, task_id=req.task_id, cost=cost)

    key = keys.task(robot_id)
    return session.declare_queryable(
        key, net.guarded_queryable(handle, wire.TaskRequest, counter, reply_key=key)
    )


GOTO = wire.TaskRequest(op="goto", task_id="t1", position_m=(1, 2, 4), quat_wxyz=(1, 0, 0, 0))


def test_get_reply_between_clients(router):
    keys = wire.Keys()
    counter = DropCounter(logger=logging.getLogger("quiet"))
    with open_session(client(router)) as a, open_session(client(router)) as b:
        qa = task_server(a, keys, "r1", counter)

        def ask() -> wire.TaskReply | None:
            try:
                return net.request(b, keys.task("r1"), GOTO, wire.TaskReply, timeout_s=2.0)
            except net.NoReplyError:
                return None  # the queryable's declaration has not reached b yet

        reply = wait_until(ask)
        assert reply == wire.TaskReply(ok=True, robot_id="r1", task_id="t1")
        # A refused request: the querier gets the reason, the server counts it.
        cancel = wire.TaskRequest(op="cancel")
        with pytest.raises(net.RemoteError, match=r"handler failed: RuntimeError\('cancel not"):
            net.request(b, keys.task("r1"), cancel, wire.TaskReply)
        # The refused query is finalised at once, although the logged traceback
        # (kept by pytest's log capture) still refers to it: no "Timeout" reply.
        raw = list(b.get(keys.task("r1"), payload=wire.encode(cancel), timeout=5.0))
        reasons = [net._error_reason(r.err)[0] for r in raw if r.err is not None]
        assert reasons == ["handler failed: RuntimeError('cancel not supported')"]
        # A malformed request (wrong type) is refused with the validation reason.
        with pytest.raises(net.RemoteError, match="expected a task_request message"):
            net.request(b, keys.task("r1"), MOTORS, wire.TaskReply)
        replies = list(b.get(keys.task("r1"), payload=b"\xc1", timeout=2.0))
        assert len(replies) == 1 and replies[0].err is not None
        err = wire.decode(wire.ErrorReply, replies[0].err.payload.to_bytes())
        assert "not valid msgpack" in err.reason and err.key == keys.task("r1")
        with pytest.raises(net.NoReplyError, match="no reply on cobot/robot/r9/task"):
            net.request(b, keys.task("r9"), GOTO, wire.TaskReply, timeout_s=0.5)
        qa.undeclare()
    assert counter.total == 4 and counter.count(keys.task("r1")) == 4


def test_json_queries_get_json_replies(router):
    # The same queryable answers JSON in JSON (errors too), msgpack in msgpack, and
    # every reply says which; a tool that sets no encoding is recognised by the "{".
    keys = wire.Keys()
    counter = DropCounter(logger=logging.getLogger("quiet"))
    goto = json.loads(wire.encode_json(GOTO))
    assert goto["type"] == "task_request" and goto["schema"] == 1
    with open_session(client(router)) as a, open_session(client(router)) as b:
        qa = task_server(a, keys, "r1", counter)
        wait_until(lambda: net.request(b, keys.task("r1"), GOTO, wire.TaskReply, timeout_s=2.0))

        def ask(payload: bytes, encoding: zenoh.Encoding | None) -> zenoh.Reply:
            kw = {} if encoding is None else {"encoding": encoding}
            (r,) = list(b.get(keys.task("r1"), payload=payload, timeout=2.0, **kw))
            return r

        for enc in (zenoh.Encoding.APPLICATION_JSON, None):
            r = ask(json.dumps(goto).encode(), enc)
            assert str(r.ok.encoding) == "application/json"
            assert json.loads(r.ok.payload.to_bytes()) == {
                "type": "task_reply",
                "schema": 1,
                "ok": True,
                "robot_id": "r1",
                "task_id": "t1",
            }
        bad = ask(json.dumps({**goto, "position_m": [1, "x", 3]}).encode(), None)
        assert str(bad.err.encoding) == "application/json"
        err = json.loads(bad.err.payload.to_bytes())
        assert err["type"] == "error" and err["key"] == keys.task("r1")
        assert err["reason"] == "task_request.position_m[1]: expected a number, got str"
        garbage = ask(b'{"type": "task_request", ', zenoh.Encoding.APPLICATION_JSON)
        assert "not valid JSON" in json.loads(garbage.err.payload.to_bytes())["reason"]
        r = ask(wire.encode(GOTO), None)
        assert str(r.ok.encoding) == "application/msgpack"
        assert wire.decode(wire.TaskReply, r.ok.payload.to_bytes()).task_id == "t1"
        qa.undeclare()
    assert counter.total == 2


def test_request_all_gathers_one_reply_per_robot(router):
    keys = wire.Keys()
    counter = DropCounter(logger=logging.getLogger("quiet"))
    bid = wire.TaskRequest(op="bid", task=wire.TaskSpec(task_id="t9", kind="telepresence"))
    with (
        open_session(client(router)) as a,
        open_session(client(router)) as b,
        open_session(client(router)) as fleet,
    ):
        q1 = task_server(a, keys, "r1", counter)
        q2 = task_server(b, keys, "robot22", counter)

        def gather() -> list:
            got = net.request_all(fleet, keys.task_all(), bid, wire.TaskReply, timeout_s=1.0)
            return got if len(got) == 2 else []

        replies = dict(wait_until(gather))
        q1.undeclare()
        q2.undeclare()
    assert set(replies) == {keys.task("r1"), keys.task("robot22")}
    assert replies[keys.task("r1")].cost == 2.0 and replies[keys.task("robot22")].cost == 7.0


def test_liveliness_through_router(router):
    keys = wire.Keys()
    events: list[tuple[str, zenoh.SampleKind]] = []
    with open_session(client(router)) as watcher, open_session(client(router)) as robot:
        sub = watcher.liveliness().declare_subscriber(
            keys.alive_all(),
            lambda s: events.append((str(s.key_expr), s.kind)),
            history=True,
        )
        token = robot.liveliness().declare_token(keys.alive("r1"))
        assert wait_until(lambda: (keys.alive("r1"), zenoh.SampleKind.PUT) in events)

        def alive() -> list[str]:
            return [str(r.ok.key_expr) for r in watcher.liveliness().get(keys.alive_all()) if r.ok]

        # asked again if a get under load ends before the router's answer (seen in CI)
        assert wait_until(lambda: alive() == [keys.alive("r1")], 30.0), alive()
        token.undeclare()
        assert wait_until(lambda: (keys.alive("r1"), zenoh.SampleKind.DELETE) in events)
        # A session that closes takes its token with it.
        with open_session(client(router)) as other:
            kept = other.liveliness().declare_token(keys.alive("r2"))  # not undeclared
            assert wait_until(lambda: (keys.alive("r2"), zenoh.SampleKind.PUT) in events)
            assert (keys.alive("r2"), zenoh.SampleKind.DELETE) not in events
        assert wait_until(lambda: (keys.alive("r2"), zenoh.SampleKind.DELETE) in events)
        del kept
        sub.undeclare()


def test_peer_mode_with_and_without_router(router):
    keys = wire.Keys()
    got: list[wire.Motors] = []
    counter = DropCounter()
    # A peer and a client meet through the router.
    with (
        open_session(NetConfig(mode="peer", connect=(router,))) as peer,
        open_session(client(router)) as c,
    ):
        sub = c.declare_subscriber(
            keys.motors("r1"), net.guarded(lambda k, m: got.append(m), wire.Motors, counter)
        )
        assert wait_until(lambda: peer.put(keys.motors("r1"), wire.encode(MOTORS)) or got)
        sub.undeclare()
    # Two peers, no router: one listens, the other connects to it directly.
    listen = net.tcp_endpoint(net.free_tcp_port())
    got.clear()
    with (
        open_session(NetConfig(mode="peer", connect=(), listen=(listen,))) as p1,
        open_session(NetConfig(mode="peer", connect=(listen,))) as p2,
    ):
        sub = p1.declare_subscriber(
            keys.motors("r1"), net.guarded(lambda k, m: got.append(m), wire.Motors, counter)
        )
        assert wait_until(lambda: p2.put(keys.motors("r1"), wire.encode(MOTORS)) or got)
        sub.undeclare()
    assert got[0] == MOTORS and counter.total == 0


# ---------------------------------------------------------------------------
# Router lifecycle
# ---------------------------------------------------------------------------


def port_is_free(port: int) -> bool:
    with socket.socket() as s:
        # SO_REUSEADDR: connections in TIME_WAIT do not count, only a live listener.
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_router_exits_cleanly_on_signal(sig):
    port = net.free_tcp_port()
    r = Router("--listen", net.tcp_endpoint(port))
    assert f"tcp/127.0.0.1:{port}" in r.ready_line
    assert not port_is_free(port)
    with open_session(client(net.tcp_endpoint(port))) as c:
        assert c.info.routers_zid()
        assert r.stop(sig) == 0
    assert r.next_line(5.0) == "cobot router: stopped"
    assert r.proc.poll() == 0
    assert wait_until(lambda: port_is_free(port))  # nothing left holding the port
    assert r.proc.stderr.read() == ""


def test_router_from_config_file_and_late_client(tmp_path):
    # The client starts first and waits; the router comes up from a JSON5 file.
    port = net.free_tcp_port()
    f = tmp_path / "router.json5"
    f.write_text(
        f'{{ mode: "router", listen: {{ endpoints: ["tcp/127.0.0.1:{port}"] }},'
        f" scouting: {{ multicast: {{ enabled: false }} }} }}"
    )
    result: queue.Queue[object] = queue.Queue()

    def open_early() -> None:
        try:
            n = NetConfig(connect=(net.tcp_endpoint(port),), connect_timeout_ms=20_000)
            with open_session(n) as s:
                result.put(bool(s.info.routers_zid()))
        except Exception as exc:
            result.put(exc)

    t = threading.Thread(target=open_early)
    t.start()
    r = Router("--zenoh-config", str(f))
    try:
        t.join(25)
        assert result.get_nowait() is True
    finally:
        assert r.stop() == 0


def test_client_without_router_fails_with_a_clear_error():
    port = net.free_tcp_port()
    n = NetConfig(connect=(net.tcp_endpoint(port),), connect_timeout_ms=0)
    with pytest.raises(NetError, match=rf"cannot open a Zenoh session \(client, connect .*{port}"):
        open_session(n)


HUNG_ROBOT = """
import sys, time
from cobot import net, wire
n = net.NetConfig(connect=(sys.argv[1],), lease_ms=1000, keep_alive=4)
with net.open_session(n) as s:
    token = s.liveliness().declare_token(wire.Keys().alive("hung"))  # kept: GC would undeclare
    print("ready", flush=True)
    time.sleep(60)
"""


def test_lease_setting_catches_a_hung_process():
    # A stopped process keeps its socket open, so only the lease can notice it.
    # The lease a process advertises is what the others wait for: the robot's 1 s
    # lease makes its token go long before Zenoh's default 10 s lease would (with
    # the robot at the default, this test fails).
    port = net.free_tcp_port()
    endpoint = net.tcp_endpoint(port)
    r = Router("--listen", endpoint)
    env = {k: v for k, v in os.environ.items() if k != net.CONFIG_ENV}
    env["PYTHONPATH"] = str(REPO)
    robot = subprocess.Popen(
        [sys.executable, "-c", HUNG_ROBOT, endpoint],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        text=True,
    )
    events: list[zenoh.SampleKind] = []
    try:
        assert robot.stdout.readline().strip() == "ready"
        with open_session(client(endpoint)) as watcher:
            sub = watcher.liveliness().declare_subscriber(
                wire.Keys().alive("hung"), lambda s: events.append(s.kind), history=True
            )
            assert wait_until(lambda: zenoh.SampleKind.PUT in events)
            robot.send_signal(signal.SIGSTOP)
            assert wait_until(lambda: zenoh.SampleKind.DELETE in events, timeout_s=6.0)
            sub.undeclare()
    finally:
        robot.kill()
        robot.wait(timeout=10)
        robot.stdout.close()
        assert r.stop() == 0


def test_clients_reconnect_after_router_restart():
    endpoint = net.tcp_endpoint(net.free_tcp_port())
    r = Router("--listen", endpoint)
    got: list[wire.Motors] = []
    counter = DropCounter()
    with open_session(client(endpoint)) as a, open_session(client(endpoint)) as b:
        sub = b.declare_subscriber(
            "cobot/robot/r1/motors", net.guarded(lambda k, m: got.append(m), wire.Motors, counter)
        )
        data = wire.encode(MOTORS)
        assert wait_until(lambda: a.put("cobot/robot/r1/motors", data) or got)
        assert r.stop() == 0
        r = Router("--listen", endpoint)
        try:
            got.clear()
            assert wait_until(lambda: a.put("cobot/robot/r1/motors", data) or got, 10.0)
        finally:
            sub.undeclare()
            assert r.stop() == 0
    assert got[0] == MOTORS
