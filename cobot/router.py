"""``cobot router``: a Zenoh router for the fleet's processes.

No ``zenohd`` binary exists in this platform's registries, but a Python session
opened in router mode is a full router: it forwards publications, queries and
liveliness between its clients and peers. Nothing in the clients is specific to
it, so a real ``zenohd`` listening on the same endpoint replaces it unchanged.

Once listening it prints one line, ``cobot router: ready ...``, on stdout (the
launcher and the tests wait for it), then runs until SIGINT or SIGTERM and
closes its session before exiting 0.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
from collections.abc import Callable
from types import FrameType

from cobot.net import (
    DEFAULT_ROUTER_ENDPOINT,
    NetConfig,
    add_net_arguments,
    net_config_from_args,
    open_session,
)

#: seconds the router may take to close after SIGINT/SIGTERM before it exits anyway
CLOSE_TIMEOUT_S = 5.0

HELP = f"run a Zenoh router (default listen {DEFAULT_ROUTER_ENDPOINT}) until SIGINT/SIGTERM"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_net_arguments(parser, modes=(), key_root=False)


def serve(net: NetConfig, stop: threading.Event, on_ready: Callable[[str], None]) -> None:
    """Run a router session until ``stop`` is set; ``on_ready(description)`` once listening."""
    with open_session(net.with_mode("router")) as session:
        on_ready(f"zid {session.zid()}, {net.with_mode('router').describe()}{_guard(net)}")
        while not stop.wait(0.2):
            pass


def _guard(net: NetConfig) -> str:
    """What the router enforces, for its ready line: its access control (a config
    from ``cobot secure init``) and whether it asks for user names; never secrets."""
    cfg = net.with_mode("router").to_zenoh()

    def get(key: str) -> object:
        try:
            return json.loads(cfg.get_json(key))
        except Exception:  # a key the config does not have
            return None

    acl = get("access_control") or {}
    if not (isinstance(acl, dict) and acl.get("enabled")):
        return ", access control off"
    rules, default = len(acl.get("rules") or []), acl.get("default_permission", "deny")
    users = "user/password required" if get("transport/auth/usrpwd/dictionary_file") else "no users"
    return f", access control on ({rules} rules, default {default}), {users}"


def run(args: argparse.Namespace) -> int:
    net = net_config_from_args(args, mode="router")
    stop = threading.Event()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        stop.set()
        # Closing the session normally takes milliseconds; if it ever hangs (seen
        # once under heavy load), do not outlive the launcher that asked us to stop.
        watchdog = threading.Timer(CLOSE_TIMEOUT_S, lambda: os._exit(0))
        watchdog.daemon = True
        watchdog.start()
        # The timer needs the GIL; a close stuck in native code while holding it (a
        # router outlived its SIGKILLed launcher by 30 s once) would starve it. The
        # kernel's default SIGALRM action ends the process whatever Python is doing.
        signal.signal(signal.SIGALRM, signal.SIG_DFL)
        signal.alarm(int(CLOSE_TIMEOUT_S) + 2)

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:

        def ready(description: str) -> None:
            sys.stdout.write(f"cobot router: ready, {description}\n")
            sys.stdout.flush()

        serve(net, stop, ready)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    sys.stdout.write("cobot router: stopped\n")
    sys.stdout.flush()
    return 0
