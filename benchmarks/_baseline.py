"""The benchmarks' baseline harness: this tree against a git revision, in one run.

:func:`alternate` unpacks the revision's packages (``git archive``) into a
temporary directory and runs the benchmark's worker (the script itself with
``--worker``) with that directory or this tree first on ``PYTHONPATH``, in
alternating order over the rounds, so that both see the same machine load. Each
worker prints one JSON line (its last), with ``_from`` the package directory it
imported.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent


def run_worker(script: str, pythonpath: str, args: Sequence[str]) -> dict[str, Any]:
    """The JSON line of ``script --worker ARGS`` run with ``pythonpath`` first."""
    res = subprocess.run(
        [sys.executable, script, "--worker", *args],
        env=dict(os.environ, PYTHONPATH=pythonpath),
        check=True,
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    return json.loads(res.stdout.strip().splitlines()[-1])


def alternate(
    script: str,
    rev: str,
    packages: Sequence[str],
    rounds: int,
    args: Sequence[str],
    prefix: str,
) -> dict[str, list[dict[str, Any]]]:
    """``rounds`` runs each of the worker on revision ``rev``'s ``packages``
    (``baseline``) and on this tree (``new``), alternating which goes first;
    prints where each imported its code from."""
    with tempfile.TemporaryDirectory(prefix=prefix) as tmp:
        archive = subprocess.run(
            ["git", "archive", rev, *packages], cwd=ROOT, check=True, capture_output=True
        ).stdout
        subprocess.run(["tar", "-x", "-C", tmp], input=archive, check=True)
        runs: dict[str, list[dict[str, Any]]] = {"baseline": [], "new": []}
        for r in range(rounds):
            for v in ("baseline", "new") if r % 2 == 0 else ("new", "baseline"):
                runs[v].append(run_worker(script, tmp if v == "baseline" else str(ROOT), args))
    for v, rs in runs.items():
        print(f"{v:8} code from {rs[0]['_from']}")
    return runs
