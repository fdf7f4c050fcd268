"""SIGINT and SIGTERM as one clean stop of ``cobot run``.

``timeout``, service managers and container runtimes send SIGTERM; a launcher started
in the background from a script has SIGINT ignored by the shell, so SIGTERM is its
only clean stop. Inside :class:`StopSignals` both raise :class:`Stopped` (a
``KeyboardInterrupt``, so the run loops treat them exactly like Ctrl-C: they end, the
summary is built, every child is stopped); a signal after the first is only noted, so
the stop itself is not interrupted. An ignored SIGINT stays ignored.
"""

from __future__ import annotations

import signal
import threading
from types import FrameType, TracebackType
from typing import Any

#: The signals that stop a run.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Stopped(KeyboardInterrupt):
    """A stop signal arrived; ``signum`` says which (the exit status is 128 + it)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class StopSignals:
    """Context manager: SIGINT/SIGTERM raise :class:`Stopped` once, then are noted.

    Disabled, or outside the main thread (where Python cannot install handlers), it
    does nothing.
    """

    def __init__(self, enabled: bool = True) -> None:
        self.enabled = enabled
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    def reason(self) -> str:
        """The run's end reason for a stop: ``stopped (SIGTERM)`` or ``stopped (Ctrl-C)``."""
        if self.signum is None or self.signum == signal.SIGINT:
            return "stopped (Ctrl-C)"
        return f"stopped ({signal.Signals(self.signum).name})"

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        if self.signum is not None:
            return  # stopping already: let the children be stopped and the summary built
        self.signum = signum
        raise Stopped(signum)

    def __enter__(self) -> StopSignals:
        if self.enabled and threading.current_thread() is threading.main_thread():
            for s in STOP_SIGNALS:
                if signal.getsignal(s) is signal.SIG_IGN:
                    continue  # a background job's SIGINT: the shell meant it ignored
                self._previous[s] = signal.signal(s, self._on_signal)
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous.clear()
