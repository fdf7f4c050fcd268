"""Helpers shared by the tests that start real ``cobot`` processes."""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from cobot import net

REPO = Path(__file__).resolve().parents[1]


def cobot_argv(*args: str) -> list[str]:
    """The command line of ``cobot ARGS`` run with this interpreter."""
    return [sys.executable, "-m", "launch.cli", *args]


def child_env() -> dict[str, str]:
    """This environment, less a user's Zenoh config, with the repository importable."""
    env = {k: v for k, v in os.environ.items() if k != net.CONFIG_ENV}
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def wait_until(pred: Callable[[], object], timeout_s: float = 10.0) -> object:
    """Poll ``pred`` until it is truthy or the time is up; return its last value."""
    deadline = time.monotonic() + timeout_s
    while True:
        v = pred()
        if v or time.monotonic() > deadline:
            return v
        time.sleep(0.005)


class Proc:
    """A subprocess whose stdout lines are collected by a thread; ``stop`` reaps it."""

    def __init__(self, argv: list[str], ready: str | None = None) -> None:
        self.argv = argv
        self.proc = subprocess.Popen(
            argv,
            cwd=REPO,
            env=child_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        self.stderr = ""
        self._out = threading.Thread(target=self._read, daemon=True)
        self._out.start()
        self._err = threading.Thread(target=self._read_err, daemon=True)
        self._err.start()
        if ready is not None:
            line = self.next_line(30.0)
            if ready not in line:
                self.stop(signal.SIGKILL)
                pytest.fail(f"{argv[3:5]} did not start: {line!r}\n{self.stderr}")

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))

    def _read_err(self) -> None:
        self.stderr = self.proc.stderr.read()

    def next_line(self, timeout_s: float) -> str:
        try:
            line = self.lines.get(timeout=timeout_s)
        except queue.Empty:
            return ""
        self.seen.append(line)
        return line

    def wait(self, timeout_s: float = 20.0) -> int:
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 20.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        code = self.wait(timeout_s)
        self._out.join(5)
        self._err.join(5)
        return code

    def stats(self) -> dict:
        """The counters of the process's ``stopped`` line (call after :meth:`stop`)."""
        while self.next_line(0.0):
            pass
        stopped = [ln for ln in self.seen if ": stopped, " in ln]
        assert stopped, (self.seen, self.stderr)
        return json.loads(stopped[-1].split(": stopped, ", 1)[1])


ROUTER_READY = "cobot router: ready"


def start_router(attempts: int = 5) -> tuple[Proc, str]:
    """A ``cobot router`` on a free loopback port: ``(process, endpoint)``. A port free a
    moment ago may be bound by the other test worker first: the router then exits, and
    another port is tried (up to ``attempts``)."""
    for _ in range(attempts):
        endpoint = net.tcp_endpoint(net.free_tcp_port())
        r = Proc(cobot_argv("router", "--listen", endpoint))
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            line = r.next_line(0.2)
            if ROUTER_READY in line:
                return r, endpoint
            if not line and r.proc.poll() is not None:
                break
        r.stop(signal.SIGKILL)
    pytest.fail(f"no router started in {attempts} attempts: {r.stderr}")
