"""Reading a Rerun recording back in tests (rerun.chunk.RrdReader + pyarrow)."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
from rerun.chunk import RrdReader


def read_rrd(
    path: Path | str,
) -> tuple[dict[str, list[pa.RecordBatch]], dict[str, list[pa.RecordBatch]]]:
    """Temporal and static record batches of a recording, by entity path."""
    temporal: dict[str, list[pa.RecordBatch]] = defaultdict(list)
    static: dict[str, list[pa.RecordBatch]] = defaultdict(list)
    for chunk in RrdReader(path).stream().to_chunks():
        (static if chunk.is_static else temporal)[chunk.entity_path].append(chunk.to_record_batch())
    return temporal, static


def column(batches: list[pa.RecordBatch], component: str) -> tuple[np.ndarray, list]:
    """(sim_time ns, row values) of every row that has ``component``, time-sorted."""
    times, rows = [], []
    for b in batches:
        if component in b.schema.names:
            times.extend(b.column("sim_time").cast(pa.int64()).to_pylist())
            rows.extend(b.column(component).to_pylist())
    order = np.argsort(times, kind="stable")
    return np.asarray(times, dtype=np.int64)[order], [rows[i] for i in order]
