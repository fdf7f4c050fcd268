"""Arrow columns for Rerun's ``send_columns``, built straight from numpy, and the checks
of what the recorder is handed.

``Archetype.columns()`` converts through Python and costs about 50-100 us a call;
these are a few us. :class:`Sender` sends one entity's batch on the ``sim_time``
timeline and counts the calls (a measure of batching).
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pyarrow as pa
import rerun as rr
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

TIMELINE = "sim_time"
NS_PER_S = 1_000_000_000


def to_rerun_quat(quat_wxyz: ArrayLike) -> Array:
    """Project quaternion(s) ``(..., 4)`` in ``(w, x, y, z)`` -> Rerun's ``(x, y, z, w)``."""
    return np.asarray(quat_wxyz, dtype=float)[..., [1, 2, 3, 0]]


def _sdk_type(columns: rr.ComponentColumnList) -> pa.DataType:
    return next(iter(columns)).as_arrow_array().type.value_type


VEC3_TYPE = _sdk_type(rr.Transform3D.columns(translation=np.zeros((1, 3))))
QUAT_TYPE = _sdk_type(rr.Transform3D.columns(quaternion=np.array([[0.0, 0.0, 0.0, 1.0]])))
SCALAR_TYPE = _sdk_type(rr.Scalars.columns(scalars=np.zeros(1)))
_LINE_COLUMNS = {
    c.component_descriptor().component: c
    for c in rr.LineStrips3D.columns(
        strips=[np.zeros((2, 3))], colors=[(0, 0, 0, 255)], radii=[0.1], labels=["a"]
    )
}
STRIP_TYPE, COLOUR_TYPE, RADIUS_TYPE, LABEL_TYPE = (
    _LINE_COLUMNS[f"LineStrips3D:{n}"].as_arrow_array().type.value_type
    for n in ("strips", "colors", "radii", "labels")
)
D_STRIPS = rr.LineStrips3D.descriptor_strips()
D_LINE_COLOURS = rr.LineStrips3D.descriptor_colors()
D_LINE_RADII = rr.LineStrips3D.descriptor_radii()
D_LINE_LABELS = rr.LineStrips3D.descriptor_labels()
D_TRANSLATION = rr.Transform3D.descriptor_translation()
D_QUATERNION = rr.Transform3D.descriptor_quaternion()
D_VECTORS = rr.Arrows3D.descriptor_vectors()
D_SCALARS = rr.Scalars.descriptor_scalars()


class Column:
    """A ready component column for ``send_columns``: the two methods it calls on
    ``rr.ComponentColumn``, without rebuilding the list array on every call."""

    __slots__ = ("descriptor", "array")

    def __init__(self, descriptor: rr.ComponentDescriptor, array: pa.Array) -> None:
        self.descriptor = descriptor
        self.array = array

    def component_descriptor(self) -> rr.ComponentDescriptor:
        return self.descriptor

    def as_arrow_array(self) -> pa.Array:
        return self.array


class Times:
    """A ``rr.TimeColumnLike`` of ``sim_time`` from integer nanoseconds."""

    __slots__ = ("array",)

    def __init__(self, t_ns: NDArray[np.int64]) -> None:
        self.array = pa.array(np.asarray(t_ns, np.int64), type=pa.duration("ns"))

    def timeline_name(self) -> str:
        return TIMELINE

    def as_arrow_array(self) -> pa.Array:
        return self.array


@functools.lru_cache(maxsize=1024)
def offsets(rows: int, per_row: int) -> pa.Array:
    return pa.array(np.arange(0, rows * per_row + 1, per_row, dtype=np.int32))


def fixed_lists(values: NDArray, arrow_type: pa.DataType) -> pa.Array:
    flat = np.ascontiguousarray(values, dtype=np.float32).reshape(-1)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat), type=arrow_type)


def column(descriptor: rr.ComponentDescriptor, values: pa.Array, rows: int, per_row: int) -> Column:
    """``rows`` rows of ``per_row`` instances each, from ``rows * per_row`` values."""
    return Column(descriptor, pa.ListArray.from_arrays(offsets(rows, per_row), values))


def to_ns(t_s: float, what: str) -> int:
    try:
        t = float(t_s)
    except (TypeError, ValueError):
        t = math.nan
    if not math.isfinite(t):
        raise ValueError(f"{what}: t_s must be a finite number of seconds, got {t_s!r}")
    return round(t * NS_PER_S)


def finite(x: ArrayLike, shape: tuple[int, ...], what: str) -> Array:
    if type(x) is np.ndarray and x.dtype == np.float64:
        a = x
    else:
        try:
            a = np.asarray(x, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{what} must be numbers of shape {shape}, got {x!r}") from None
    if a.shape != shape:
        raise ValueError(f"{what} must have shape {shape}, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{what} must be finite, got {a!r}")
    return a


def unit_quats(q: Array, what: str) -> Array:
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < 1e-9):
        raise ValueError(f"{what} must be non-zero quaternions (w, x, y, z)")
    return q / n


class Sender:
    """``send_columns`` on one recording stream, each batch's time columns built once.

    Parameters
    ----------
    rec : the recording stream.
    """

    def __init__(self, rec: rr.RecordingStream) -> None:
        self.rec = rec
        self._times: dict[bytes, Times] = {}
        #: number of send_columns calls made
        self.sends = 0

    def new_batch(self) -> None:
        """Forget the time columns of the batch before."""
        self._times = {}

    def send(self, path: str, t_ns: NDArray[np.int64], columns: list[object]) -> None:
        """One entity's rows at times ``t_ns`` (ns of ``sim_time``)."""
        # Entities of one batch mostly share their times: build each column once.
        key = t_ns.tobytes()
        times = self._times.get(key)
        if times is None:
            times = self._times[key] = Times(t_ns)
        self.rec.send_columns(path, [times], columns)  # type: ignore[arg-type]
        self.sends += 1
