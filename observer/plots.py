"""The recorder's plots: per-body series under ``plots/<id>/<name>``, sent in batches.

:class:`Plots` keeps each series' buffered samples (declared once, with static
``SeriesLines`` names) and sends every series as one scalar column per batch.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
import rerun as rr
from numpy.typing import NDArray

from observer.columns import D_SCALARS, SCALAR_TYPE, Sender, column

Array = NDArray[np.float64]


@dataclass
class Series:
    path: str
    width: int
    t_ns: list[int] = field(default_factory=list)
    values: list[Array] = field(default_factory=list)

    def append(self, t_ns: int, values: Array) -> None:
        self.t_ns.append(t_ns)
        self.values.append(values)


class Plots:
    """Every body's series of one recording.

    Parameters
    ----------
    sender : the recording's sender (its stream also takes the series' names).
    """

    def __init__(self, sender: Sender) -> None:
        self._sender = sender
        self.series: dict[tuple[str, str], Series] = {}

    def series_for(
        self, body_id: str, name: str, width: int, names: Sequence[str] | None = None
    ) -> Series:
        """The series ``name`` of ``body_id`` with ``width`` values a sample (declared
        at first use, labelled ``names``: default x, y, z or ``name[i]``)."""
        key = (body_id, name)
        s = self.series.get(key)
        if s is not None:
            if s.width != width:
                raise ValueError(
                    f"series {name!r} of {body_id!r} has {s.width} values, got {width}"
                )
            return s
        if width < 1:
            raise ValueError(f"series {name!r} of {body_id!r} needs at least one value")
        if names is None:
            names = ["x", "y", "z"] if width == 3 else [f"{name}[{i}]" for i in range(width)]
        names = [str(n) for n in names]
        if len(names) != width:
            raise ValueError(f"series {name!r}: {len(names)} names for {width} values")
        s = Series(f"plots/{body_id}/{name}", width)
        self._sender.rec.log(s.path, rr.SeriesLines(names=names), static=True)
        self.series[key] = s
        return s

    def flush(self) -> None:
        """Send every series' buffered samples."""
        for s in self.series.values():
            if s.t_ns:
                v = np.array(s.values)
                arr = pa.array(v.reshape(-1), type=SCALAR_TYPE)
                self._sender.send(
                    s.path, np.array(s.t_ns, np.int64), [column(D_SCALARS, arr, len(v), s.width)]
                )
                s.t_ns, s.values = [], []
