"""Shared fixtures for tests that start real processes: free ports, cleanup, an orphan check.

Processes are found through ``/proc`` (Linux; psutil is not a dependency).
Every process a test starts, directly or through a launcher, inherits the
environment variable :data:`TAG_ENV` with a value unique to the test (set by
:func:`no_orphans`), so whatever is left behind is found by its environment
even after it was re-parented to init: a process tree walk would miss exactly
the orphans this check is for.
"""

from __future__ import annotations

import os
import signal
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from cobot_procs import start_router

from cobot import net
from cobot.net import NetConfig, open_session
from launch.procs import Supervisor

#: Environment variable that marks every process started during one test.
TAG_ENV = "COBOT_TEST_TAG"

_PROC = Path("/proc")


def _stat_fields(pid: int) -> list[str] | None:
    """Fields of ``/proc/<pid>/stat`` after the command name (state is [0], ppid [1])."""
    try:
        text = (_PROC / str(pid) / "stat").read_text()
    except OSError:
        return None
    # The command name is in parentheses and may itself hold spaces or ')'.
    return text[text.rindex(")") + 2 :].split()


def is_running(pid: int) -> bool:
    """True while ``pid`` exists and is not a zombie (an exited, unreaped child)."""
    f = _stat_fields(pid)
    return f is not None and f[0] not in ("Z", "X")


def cmdline(pid: int) -> list[str]:
    """The process's argv ([] if it is gone or unreadable)."""
    try:
        raw = (_PROC / str(pid) / "cmdline").read_bytes()
    except OSError:
        return []
    return [a.decode(errors="replace") for a in raw.split(b"\0") if a]


def _pids() -> list[int]:
    return [int(p.name) for p in _PROC.iterdir() if p.name.isdigit()]


def tagged(tag: str) -> list[int]:
    """Running processes (not zombies) whose environment carries ``TAG_ENV=tag``."""
    marker = f"{TAG_ENV}={tag}".encode()
    out = []
    for pid in _pids():
        try:
            env = (_PROC / str(pid) / "environ").read_bytes()
        except OSError:  # gone, or another user's
            continue
        if marker in env.split(b"\0") and is_running(pid):
            out.append(pid)
    return out


def descendants(root: int) -> list[int]:
    """Running descendants of ``root`` (children first, breadth first)."""
    children: dict[int, list[int]] = {}
    for pid in _pids():
        f = _stat_fields(pid)
        if f is not None and f[0] not in ("Z", "X"):
            children.setdefault(int(f[1]), []).append(pid)
    out, todo = [], [root]
    while todo:
        kids = children.get(todo.pop(0), [])
        out += kids
        todo += kids
    return out


def find_child(root: int, *words: str) -> int | None:
    """The first running descendant of ``root`` whose argv holds every one of ``words``."""
    for pid in descendants(root):
        argv = cmdline(pid)
        if all(w in argv for w in words):
            return pid
    return None


def leftovers(tag: str, grace_s: float = 0.0) -> list[tuple[int, list[str]]]:
    """Processes of test ``tag`` still running after ``grace_s`` (polled): (pid, argv)."""
    deadline = time.monotonic() + grace_s
    while True:
        left = tagged(tag)
        if not left or time.monotonic() >= deadline:
            return [(pid, cmdline(pid)) for pid in left]
        time.sleep(0.05)


@pytest.fixture
def no_orphans(monkeypatch: pytest.MonkeyPatch) -> Iterator[str]:
    """Tag every process the test starts; at the end fail if any is still running.

    Yields the tag (for :func:`leftovers` checks inside the test). Leftovers are
    SIGKILLed after they have been reported, so one test cannot leak into the next.
    """
    tag = uuid.uuid4().hex
    monkeypatch.setenv(TAG_ENV, tag)
    yield tag
    left = leftovers(tag)
    for pid, _ in left:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert not left, f"processes left behind by the test: {left}"


@pytest.fixture
def free_endpoint() -> str:
    """A loopback TCP endpoint on a port that was free a moment ago."""
    return net.tcp_endpoint(net.free_tcp_port())


@pytest.fixture
def supervisor(
    tmp_path: Path, no_orphans: str, monkeypatch: pytest.MonkeyPatch
) -> Iterator[Supervisor]:
    """The launcher's own :class:`launch.procs.Supervisor` (logs in ``tmp_path/logs``),
    with every child stopped (SIGTERM, then SIGKILL) at the end, before the orphan
    check. A user's Zenoh configuration file is not passed on to the children."""
    monkeypatch.delenv(net.CONFIG_ENV, raising=False)
    sup = Supervisor(tmp_path / "logs")
    try:
        yield sup
    finally:
        sup.stop_all()


@pytest.fixture(scope="module")
def router() -> Iterator[str]:
    """A ``cobot router`` on a free loopback port for a test module; yields its endpoint
    (process tests of the sim and the agent share it)."""
    r, endpoint = start_router()
    yield endpoint
    assert r.stop() == 0


@pytest.fixture
def session(router: str) -> Iterator[zenoh.Session]:
    """A client session of :func:`router`, closed after the test."""
    with open_session(NetConfig(connect=(router,))) as s:
        yield s
