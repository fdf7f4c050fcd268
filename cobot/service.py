"""The process shell every ``cobot`` process runs in: router, sim, agent, dock, fleet, observer.

:func:`serve` does what each process used to write out itself: logging to stderr,
SIGINT and SIGTERM as one clean stop (a flag, plus the wakers a process registers),
the Zenoh session, the declarations and closes (a :class:`contextlib.ExitStack`, so they
are undone in reverse order however the process ends), the ``<name>: ready, ...`` line
the launcher and the tests wait for, and the ``<name>: stopped...`` line after
everything is closed. A process that must not outlive its launcher when a close hangs
(the router) passes ``close_timeout_s``: after a stop signal it exits anyway then.

A process supplies ``build(shell)``: it constructs its parts on ``shell.session`` with
``shell.stop`` as their stop flag, registers their closes on ``shell.stack`` and its
wakers with ``shell.on_signal``, and returns a :class:`Service` (or an exit status to
end before ``ready``).
"""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable, Mapping
from contextlib import ExitStack
from dataclasses import dataclass, field
from types import FrameType

import zenoh

from cobot.net import NetConfig, open_session

#: The signals that stop a process cleanly (SIGTERM: launchers, ``timeout``, services).
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
#: How the processes log unless they say otherwise: ``logger: LEVEL: message`` on stderr.
DEFAULT_LOG_FORMAT = "%(name)s: %(levelname)s: %(message)s"


@dataclass
class Service:
    """A built process: what its ready line says, how it runs, what its stopped line says.

    ``run()`` blocks until ``shell.stop`` is set (or the work ends) and returns the exit
    status (``None``: 0). ``stopped()`` is called once everything is closed and returns
    the text after ``stopped`` (e.g. ``", {counters}"``). ``ready`` ``None``: the process
    prints its own ready line (when it knows it is ready, e.g. the observer).
    """

    ready: str | None
    run: Callable[[], int | None]
    stopped: Callable[[], str] = lambda: ""


def counters(stats: Callable[[], Mapping[str, object]]) -> Callable[[], str]:
    """A :attr:`Service.stopped` that reports ``stats()`` as JSON: ``", {...}"``."""
    return lambda: f", {json.dumps(stats(), sort_keys=True)}"


@dataclass
class Shell:
    """What :func:`serve` hands a process's ``build``."""

    name: str  # "cobot sim", "cobot agent cobot1": the prefix of its lines
    stop: threading.Event  # set by SIGINT / SIGTERM
    stack: ExitStack  # closes, undone in reverse order when the process ends
    session: zenoh.Session | None  # None when serve was given no NetConfig
    _wakers: list[Callable[[], None]] = field(default_factory=list)

    def on_signal(self, wake: Callable[[], None]) -> None:
        """Call ``wake()`` from the signal handler after setting ``stop`` (it must be
        safe there: set flags, notify conditions; no locks a loop may hold)."""
        self._wakers.append(wake)

    def say(self, text: str) -> None:
        """One line ``<name>: <text>`` on stdout, flushed (the launcher reads the logs)."""
        sys.stdout.write(f"{self.name}: {text}\n")
        sys.stdout.flush()


def _start_watchdog(timeout_s: float) -> None:
    # Closing normally takes milliseconds; if it ever hangs (seen once under heavy load
    # for the router), do not outlive the launcher that asked us to stop.
    watchdog = threading.Timer(timeout_s, lambda: os._exit(0))
    watchdog.daemon = True
    watchdog.start()
    # The timer needs the GIL; a close stuck in native code while holding it (a router
    # outlived its SIGKILLed launcher by 30 s once) would starve it. The kernel's default
    # SIGALRM action ends the process whatever Python is doing.
    signal.signal(signal.SIGALRM, signal.SIG_DFL)
    signal.alarm(int(timeout_s) + 2)


def serve(
    name: str,
    build: Callable[[Shell], Service | int],
    net: NetConfig | None = None,
    *,
    log_level: int | None = logging.INFO,
    log_format: str = DEFAULT_LOG_FORMAT,
    close_timeout_s: float | None = None,
) -> int:
    """Run one process in the shell; returns its exit status.

    Parameters
    ----------
    name : the prefix of its ``ready`` / ``stopped`` lines, e.g. ``"cobot dock dock1"``
    build : constructs the process (see the module docstring); an ``int`` ends it at once
        with that status (no ready or stopped line)
    net : the session to open for it (``None``: the process opens its own)
    log_level : the root logger's level when nothing configured logging yet (``None``:
        leave logging alone)
    log_format : their format
    close_timeout_s : after a stop signal, exit 0 anyway this many seconds later
    """
    if log_level is not None and not logging.getLogger().handlers:
        logging.basicConfig(stream=sys.stderr, level=log_level, format=log_format)
    stop = threading.Event()
    wakers: list[Callable[[], None]] = []

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        stop.set()
        for wake in wakers:
            wake()
        if close_timeout_s is not None:
            _start_watchdog(close_timeout_s)

    previous = {s: signal.signal(s, on_signal) for s in STOP_SIGNALS}
    try:
        with ExitStack() as stack:
            session = stack.enter_context(open_session(net)) if net is not None else None
            shell = Shell(name, stop, stack, session, wakers)
            service = build(shell)
            if isinstance(service, int):
                return service
            if service.ready is not None and not stop.is_set():
                shell.say(f"ready, {service.ready}")
            code = service.run() if not stop.is_set() else 0
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    shell.say(f"stopped{service.stopped()}")
    return int(code or 0)
