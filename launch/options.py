"""How a ``cobot run`` runs: the launcher's options (what ``RunOptions`` fields mean)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class RunOptions:
    realtime: bool = False
    duration_s: float | None = None  # simulated; default the scenario's
    rerun: str | None = None  # "save:FILE" | "spawn" | "serve"
    controller: str = "paper"
    log_dir: Path | None = None
    wall_timeout_s: float | None = None  # default: generous, from the duration
    start_timeout_s: float = 60.0
    port: int | None = None  # the router's loopback TCP port; default a free one
    secure: bool = False  # every process with its role's credentials, the router's ACL
    keep_truth: bool = False  # keep every truth frame in RunResult.truth
    # The sim's lockstep wait for a live agent's motors, and an agent's wait for its
    # neighbours' states. Wall time enters a lockstep run only through these two, so
    # they are generous by default (a machine under load must not change the result);
    # a dead agent is noticed at once through its liveliness token anyway.
    step_timeout_ms: float | None = 2000.0
    neighbour_wait_ms: float = 500.0
    # A fleet scenario: run on after its tasks ended (until the duration or Ctrl-C),
    # so that tasks can be dispatched from outside (examples/dispatch.py).
    keep_alive: bool = False
    # SIGINT / SIGTERM end the run with its result so far (the command line, an example's
    # main); False (in-process callers, tests): they raise as usual.
    stop_signals: bool = False
