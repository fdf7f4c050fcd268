"""Hosts for multi-host tests: Linux network namespaces joined by veth links.

:class:`Hosts` builds, as root, one namespace per host plus one holding a bridge;
each host gets a veth pair whose far end is on the bridge, and an address
``10.231.<net>.<n>/24`` on its own end only (nothing is added to the caller's
namespace, so traffic goes only to these addresses). :meth:`Hosts.link` takes a
host's link down or up (a partition). :meth:`Hosts.close` removes every namespace
(their veths go with them), also after a failure; every command is bounded in time.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Sequence

#: the hosts' addresses are 10.231.NET.<n>/24
DEFAULT_NET = 0


def why_not() -> str | None:
    """Why multi-host tests cannot run here (None: they can)."""
    if os.geteuid() != 0:
        return "needs root (ip netns add, veth links)"
    if shutil.which("ip") is None:
        return "needs the `ip` command (iproute2)"
    probe = f"cobot-probe-{os.getpid()}"
    try:
        _ip("netns", "add", probe)
    except RuntimeError as exc:
        return f"`ip netns add` does not work here: {exc}"
    _ip("netns", "del", probe, check=False)
    return None


def _ip(*args: str, ns: str | None = None, check: bool = True) -> str:
    cmd = ["ip", *args] if ns is None else ["ip", "netns", "exec", ns, "ip", *args]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=10)
    if check and res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: {res.stderr.strip()}")
    return res.stdout


class Hosts:
    """Namespaces ``<tag>-<name>`` for ``names``, on one bridge; see the module.

    Use as a context manager. ``address(name)`` is the host's IPv4 address,
    ``exec(name, argv)`` the argv that runs ``argv`` inside it.
    """

    def __init__(self, names: Sequence[str], tag: str | None = None, net: int = DEFAULT_NET):
        if len(set(names)) != len(names) or not names:
            raise ValueError(f"host names must be distinct and not empty: {names}")
        self.tag = tag or f"cb{os.getpid() % 100000}"
        self.names = tuple(names)
        self.net = net
        self._made: list[str] = []
        self.bridge_ns = f"{self.tag}-br"

    def ns(self, name: str) -> str:
        return f"{self.tag}-{name}"

    def address(self, name: str) -> str:
        return f"10.231.{self.net}.{self.names.index(name) + 1}"

    def _veth(self, name: str) -> tuple[str, str]:
        i = self.names.index(name)
        return f"{self.tag}h{i}", f"{self.tag}b{i}"  # host end, bridge end (<= 15 chars)

    def __enter__(self) -> Hosts:
        try:
            self._build()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _build(self) -> None:
        _ip("netns", "add", self.bridge_ns)
        self._made.append(self.bridge_ns)
        _ip("link", "add", "br0", "type", "bridge", ns=self.bridge_ns)
        _ip("link", "set", "br0", "up", ns=self.bridge_ns)
        for name in self.names:
            ns = self.ns(name)
            _ip("netns", "add", ns)
            self._made.append(ns)
            host_end, bridge_end = self._veth(name)
            _ip("link", "add", host_end, "type", "veth", "peer", "name", bridge_end)
            _ip("link", "set", host_end, "netns", ns)
            _ip("link", "set", bridge_end, "netns", self.bridge_ns)
            _ip("link", "set", bridge_end, "master", "br0", ns=self.bridge_ns)
            _ip("link", "set", bridge_end, "up", ns=self.bridge_ns)
            _ip("addr", "add", f"{self.address(name)}/24", "dev", host_end, ns=ns)
            _ip("link", "set", host_end, "up", ns=ns)
            _ip("link", "set", "lo", "up", ns=ns)

    def link(self, name: str, up: bool) -> None:
        """Take ``name``'s link to the bridge down (a partition) or up again."""
        _ip("link", "set", self._veth(name)[1], "up" if up else "down", ns=self.bridge_ns)

    def exec(self, name: str, argv: Sequence[str]) -> list[str]:
        return ["ip", "netns", "exec", self.ns(name), *argv]

    def close(self) -> None:
        """Remove every namespace made (their veths and the bridge go with them)."""
        while self._made:
            _ip("netns", "del", self._made.pop(), check=False)
