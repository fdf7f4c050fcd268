"""The ``rerun rrd`` command line in tests: ``verify`` and ``stats``' chunk figures."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path


def rerun_cli() -> str:
    """The ``rerun`` executable installed with the SDK (next to this Python, else on PATH)."""
    here = Path(sys.executable).with_name("rerun")
    found = str(here) if here.exists() else shutil.which("rerun")
    if found is None:
        raise RuntimeError("no `rerun` executable next to the interpreter or on PATH")
    return found


def verify(path: Path | str) -> subprocess.CompletedProcess[str]:
    """``rerun rrd verify PATH`` (footers checked), its output captured."""
    return subprocess.run(
        [rerun_cli(), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120
    )


def chunk_figures(path: Path | str) -> tuple[int, int]:
    """(effective chunks, theoretical lower bound) from ``rerun rrd stats PATH``."""
    out = subprocess.run(
        [rerun_cli(), "rrd", "stats", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    ).stdout
    bound = re.search(r"theoretical lower bound:\s*([\d\s,]+?)\s*chunks", out)
    effective = re.search(r"effective:\s*([\d\s,]+?)\s*chunks", out)
    if bound is None or effective is None:
        raise AssertionError(f"no chunk figures in `rerun rrd stats` output:\n{out[-3000:]}")
    return tuple(int(re.sub(r"[\s,]", "", m.group(1))) for m in (effective, bound))  # type: ignore[return-value]
