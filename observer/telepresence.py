"""The recorder's telepresence lines: robot to target at ``world/telepresence/<task>``.

:class:`TelepresenceLines` buffers each active task's line (its two ends per
sample), sends them as line strips built straight from numpy, and clears a
task's line so that it does not come back.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
import rerun as rr
from numpy.typing import NDArray

from observer.columns import (
    COLOUR_TYPE,
    D_LINE_COLOURS,
    D_LINE_LABELS,
    D_LINE_RADII,
    D_STRIPS,
    LABEL_TYPE,
    RADIUS_TYPE,
    STRIP_TYPE,
    TIMELINE,
    VEC3_TYPE,
    Sender,
    column,
    fixed_lists,
    offsets,
)

Array = NDArray[np.float64]


@dataclass
class Line:
    path: str
    colour: tuple[int, int, int, int]
    label: str
    t_ns: list[int] = field(default_factory=list)
    ends: list[Array] = field(default_factory=list)  # (2, 3) each: robot, target
    sent_ns: int | None = None  # newest row sent since the line was last cleared


class TelepresenceLines:
    """The lines of the active telepresence tasks.

    Parameters
    ----------
    sender : the recording's sender.
    radius_m : the lines' radius (m).
    """

    def __init__(self, sender: Sender, radius_m: float) -> None:
        self._sender = sender
        self._radius_m = radius_m
        self.lines: dict[str, Line] = {}

    def add(
        self,
        t_ns: int,
        task_id: str,
        colour: tuple[int, int, int, int],
        label: str,
        ends: Array,
    ) -> None:
        """A sample of the task's line (``ends`` (2, 3): robot, target; the colour and
        the label count when the line is new)."""
        line = self.lines.get(task_id)
        if line is None:
            line = self.lines[task_id] = Line(f"world/telepresence/{task_id}", colour, label)
        line.t_ns.append(t_ns)
        line.ends.append(ends)

    def clear(self, t_ns: int, task_id: str) -> None:
        """Hide the task's line from ``t_ns`` on (see
        :meth:`observer.recorder.FleetRecorder.clear_telepresence`)."""
        line = self.lines.pop(task_id, None)
        if line is None:
            return
        keep = [i for i, t in enumerate(line.t_ns) if t < t_ns]
        line.t_ns = [line.t_ns[i] for i in keep]
        line.ends = [line.ends[i] for i in keep]
        self._send(line)
        if line.sent_ns is None:
            return  # never drawn: nothing to clear
        t_ns = max(t_ns, line.sent_ns + 1)
        rec = self._sender.rec
        rec.set_time(TIMELINE, duration=np.timedelta64(t_ns, "ns"))
        try:
            rec.log(line.path, rr.Clear(recursive=False))
        finally:
            rec.reset_time()

    def flush(self) -> None:
        """Send every line's buffered samples."""
        for line in self.lines.values():
            self._send(line)

    def _send(self, line: Line) -> None:
        if not line.t_ns:
            return
        # Arrow straight from numpy, as for the poses: LineStrips3D.columns costs
        # about 1 ms a call, which at one call per task per batch was most of the cost.
        n = len(line.t_ns)
        points = fixed_lists(np.array(line.ends).reshape(-1, 3), VEC3_TYPE)
        strips = pa.ListArray.from_arrays(offsets(n, 2), points, type=STRIP_TYPE)
        r, g, b, a = line.colour
        cols = [
            column(D_STRIPS, strips, n, 1),
            column(
                D_LINE_COLOURS,
                pa.array(np.full(n, (r << 24) | (g << 16) | (b << 8) | a, np.uint32), COLOUR_TYPE),
                n,
                1,
            ),
            column(
                D_LINE_RADII,
                pa.array(np.full(n, self._radius_m, np.float32), RADIUS_TYPE),
                n,
                1,
            ),
            column(D_LINE_LABELS, pa.array([line.label] * n, LABEL_TYPE), n, 1),
        ]
        t = np.array(line.t_ns, np.int64)
        self._sender.send(line.path, t, cols)
        line.sent_ns = int(t.max()) if line.sent_ns is None else max(line.sent_ns, int(t.max()))
        line.t_ns, line.ends = [], []
