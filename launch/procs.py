"""Child-process supervision for the launcher: no orphans, ever.

Every child is started with ``PR_SET_PDEATHSIG = SIGTERM`` (Linux), so even a
launcher killed with SIGKILL takes its children with it; on a normal exit,
Ctrl-C, a crashed child or a timeout, :meth:`Supervisor.stop_all` sends
SIGTERM, waits, then SIGKILLs what is left. Output goes to one log file per
child (never a pipe that could fill and block the child).
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO

_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    # Runs in the child between fork and exec.
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except OSError:
        pass


@dataclass
class Child:
    name: str
    argv: list[str]
    process: subprocess.Popen[bytes]
    log_path: Path
    _log: IO[bytes]
    stop_last: bool = False
    #: how long :meth:`Supervisor.stop_all` waits for it after SIGTERM (None: its default)
    stop_timeout_s: float | None = None

    @property
    def pid(self) -> int:
        return self.process.pid

    def returncode(self) -> int | None:
        return self.process.poll()

    def wait_for_line(self, text: str, timeout_s: float) -> None:
        """Wait until ``text`` appears in the log; raise if the child exits or time is up."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            # The whole log: a sim of 50 robots logs 50 "spawned" lines after "ready".
            if text in self.log_tail(1 << 30):
                return
            if self.returncode() is not None:
                raise RuntimeError(
                    f"{self.name} exited with {self.returncode()}:\n{self.log_tail()}"
                )
            time.sleep(0.05)
        raise RuntimeError(f"{self.name} did not say {text!r} within {timeout_s:g} s")

    def log_tail(self, n_lines: int = 20) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(lines[-n_lines:])


class Supervisor:
    """Starts and stops the launcher's children.

    Parameters
    ----------
    log_dir : folder for one ``<name>.log`` per child.
    """

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.children: list[Child] = []

    def start(
        self,
        name: str,
        argv: Sequence[str],
        env: Mapping[str, str] | None = None,
        stop_last: bool = False,
        stop_timeout_s: float | None = None,
    ) -> Child:
        """Start ``argv`` with its output in ``<log_dir>/<name>.log``.

        ``stop_last``: :meth:`stop_all` stops this child only once the others have
        exited (the router: stopped with everyone else, its clients would see every
        liveliness token vanish, and count or report that, while shutting down).
        ``stop_timeout_s``: how long :meth:`stop_all` waits for this child after
        SIGTERM before killing it (default its own ``timeout_s``), for a child that
        has work to finish (the observer compacting its recording).
        """
        log_path = self.log_dir / f"{name}.log"
        log = open(log_path, "wb")  # noqa: SIM115 - closed in stop_all
        full_env = dict(os.environ)
        full_env.setdefault("PYTHONUNBUFFERED", "1")
        if env:
            full_env.update(env)
        proc = subprocess.Popen(
            list(argv),
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            env=full_env,
            preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None,
        )
        child = Child(name, list(argv), proc, log_path, log, stop_last, stop_timeout_s)
        self.children.append(child)
        return child

    def crashed(self) -> list[Child]:
        """Children that have exited (any status) while they should be running."""
        return [c for c in self.children if c.returncode() is not None]

    def forget(self, child: Child) -> None:
        """Stop ``child`` and drop it from the children (a start that is retried)."""
        self.stop(child)
        self.children.remove(child)

    def stop(self, child: Child, timeout_s: float = 5.0) -> int | None:
        if child.returncode() is None:
            try:
                child.process.send_signal(signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                child.process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                _kill(child.process)
        child._log.close()
        return child.returncode()

    def stop_all(self, timeout_s: float = 5.0) -> None:
        """SIGTERM every child (in reverse start order), then SIGKILL stragglers;
        children started with ``stop_last`` only after the others have exited."""
        for last in (False, True):
            alive = [
                c for c in reversed(self.children) if c.stop_last == last and c.returncode() is None
            ]
            for c in alive:
                try:
                    c.process.send_signal(signal.SIGTERM)
                except ProcessLookupError:
                    pass
            t0 = time.monotonic()
            for c in alive:
                wait_s = timeout_s if c.stop_timeout_s is None else c.stop_timeout_s
                try:
                    c.process.wait(max(0.0, t0 + wait_s - time.monotonic()))
                except subprocess.TimeoutExpired:
                    _kill(c.process)
        for c in self.children:
            if not c._log.closed:
                c._log.close()

    def __enter__(self) -> Supervisor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()


#: how long a SIGKILLed child may take to be reaped before the launcher gives up on it
KILL_REAP_S = 30.0


def _kill(process: subprocess.Popen[bytes]) -> None:
    """SIGKILL ``process`` and reap it; on a loaded machine that can take seconds, and
    a child that is still not reaped after :data:`KILL_REAP_S` is left to init (the
    run's summary must still be written, not lost to a ``TimeoutExpired``)."""
    try:
        process.kill()
    except ProcessLookupError:
        pass
    try:
        process.wait(KILL_REAP_S)
    except subprocess.TimeoutExpired:
        pid, limit = process.pid, KILL_REAP_S
        sys.stderr.write(f"cobot run: child {pid} not reaped {limit:.0f} s after SIGKILL\n")
