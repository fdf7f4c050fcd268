"""``cobot router``: a Zenoh router for the fleet's processes.

No ``zenohd`` binary exists in this platform's registries, but a Python session
opened in router mode is a full router: it forwards publications, queries and
liveliness between its clients and peers. Nothing in the clients is specific to
it, so a real ``zenohd`` listening on the same endpoint replaces it unchanged.

Once listening it prints one line, ``cobot router: ready ...``, on stdout (the
launcher and the tests wait for it), then runs until SIGINT or SIGTERM and
closes its session before exiting 0 (the process shell, :mod:`cobot.service`).
"""

from __future__ import annotations

import argparse
import json
import threading

from cobot.net import DEFAULT_ROUTER_ENDPOINT, NetConfig, add_net_arguments, net_config_from_args
from cobot.service import Service, Shell, serve

#: seconds the router may take to close after SIGINT/SIGTERM before it exits anyway
CLOSE_TIMEOUT_S = 5.0

HELP = f"run a Zenoh router (default listen {DEFAULT_ROUTER_ENDPOINT}) until SIGINT/SIGTERM"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_net_arguments(parser, modes=(), key_root=False)


def _until(stop: threading.Event) -> None:
    while not stop.wait(0.2):  # a short wait: the signal handler runs between them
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
    net = net_config_from_args(args, mode="router").with_mode("router")

    def build(shell: Shell) -> Service:
        assert shell.session is not None
        return Service(
            ready=f"zid {shell.session.zid()}, {net.describe()}{_guard(net)}",
            run=lambda: _until(shell.stop),
        )

    return serve("cobot router", build, net, log_level=None, close_timeout_s=CLOSE_TIMEOUT_S)
