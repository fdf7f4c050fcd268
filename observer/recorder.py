"""Rerun recorder for the fleet: plain numpy in, batched Rerun columns out.

The observer (``cobot observe``) and the in-process validation runs feed a
:class:`FleetRecorder` with ground-truth poses, rotor commands, control errors,
goals and events; it buffers them and emits one ``send_columns`` call per
entity per batch, on the timeline ``sim_time`` (a duration, seconds of
simulation time). One ``rr.log`` per sample costs about 100 us, so 20 robots at
100 Hz through single calls barely keep up; batching is what makes it cheap
(see ``benchmarks/recorder.py``).

Entities
--------
``world``                        view coordinates, right-handed z up (static)
``world/module``                 the module's walls, a wireframe box (static)
``world/<kind>s/<id>``           body pose: Transform3D (translation, quaternion)
                                 and its body axes
``world/<kind>s/<id>/envelope``  collision envelope (cylinder or box)
``world/<kind>s/<id>/rotors``    one arrow per rotor from its hub along its axis,
                                 length ``K1 u * thrust_arrow_m_per_n``
``world/<kind>s/<id>/ports``     docking ports (points)
``world/robots/<id>/camera``     the camera: a fixed Transform3D (on the hull
                                 along ``camera_axis``, rotation from the
                                 pinhole's RDF frame, see
                                 :func:`camera_rotation`) and a Pinhole (a
                                 frustum, ``camera_fov_deg`` across
                                 ``camera_resolution_px``)
``world/robots/<id>/screen``     the screen axis: an arrow from the hull along
                                 ``screen_axis``
``world/telepresence/<task>``    a line from the robot to what it faces, while
                                 its telepresence task is active
                                 (:meth:`FleetRecorder.log_telepresence`)
``world/goals/<id>``             the body's goal pose
``world/trails``                 one decimated line strip per body
``plots/<id>/pos_err_m``         position error, series x, y, z
``plots/<id>/att_err``           attitude error ``e_R``, series x, y, z
``plots/<id>/rotor_u``           rotor commands, series u1..uN
``plots/<id>/<name>``            any other series (:meth:`FleetRecorder.log_series`)
``events``                       text log

Body geometry (envelope, rotors, ports, camera and screen) is logged on
``sim_time`` at the time the body was added, so :meth:`FleetRecorder.remove_body`
can clear it (a temporal clear does not hide static data): "fixed" here means
logged once, not Rerun-static. A Pinhole with nothing logged under it adds a
frustum to the 3-D view and no 2-D view: the viewer's heuristics spawn 2-D views
only for subspaces with 2-D content (images, 2-D primitives), and the camera
visualiser prefers neither kind, so the default blueprint is unchanged.

Quaternions are the project's ``(w, x, y, z)`` everywhere in this API;
:func:`to_rerun_quat` is the one place they become Rerun's ``(x, y, z, w)``.
"""

from __future__ import annotations

import functools
import logging
import math
import os
import re
import threading
import uuid
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import pyarrow as pa
import rerun as rr
from numpy.typing import ArrayLike, NDArray
from rerun.chunk import OptimizationProfile, RrdReader

from cobot.so3 import rot_to_quat
from cobot.vehicle import Vehicle

Array = NDArray[np.float64]
log = logging.getLogger("cobot.recorder")

TIMELINE = "sim_time"
#: body kind -> entity group under ``world/``
BODY_KINDS: dict[str, str] = {
    "robot": "robots",
    "payload": "payloads",
    "dock": "docks",
    "stack": "stacks",
    "crew": "crew",
}
LEVELS = ("TRACE", "DEBUG", "INFO", "WARN", "ERROR", "CRITICAL")
_ID_RE = re.compile(r"^[A-Za-z0-9_\-][A-Za-z0-9_.\-]*$")
_NS_PER_S = 1_000_000_000

# Distinct colours (RGBA) cycled over robots; other kinds have one colour each.
_PALETTE = (
    (31, 119, 180, 255),
    (255, 127, 14, 255),
    (44, 160, 44, 255),
    (214, 39, 40, 255),
    (148, 103, 189, 255),
    (140, 86, 75, 255),
    (227, 119, 194, 255),
    (188, 189, 34, 255),
    (23, 190, 207, 255),
    (127, 127, 127, 255),
)
_KIND_COLOUR = {
    "payload": (170, 140, 90, 255),
    "dock": (60, 170, 90, 255),
    "stack": (200, 200, 200, 255),
    "crew": (235, 200, 160, 255),
}
_SPIN_COLOUR = {1: (255, 140, 0, 255), -1: (0, 160, 255, 255)}


def to_rerun_quat(quat_wxyz: ArrayLike) -> Array:
    """Project quaternion(s) ``(..., 4)`` in ``(w, x, y, z)`` -> Rerun's ``(x, y, z, w)``."""
    return np.asarray(quat_wxyz, dtype=float)[..., [1, 2, 3, 0]]


def camera_rotation(camera_axis_body: ArrayLike) -> Array:
    """Rotation (3, 3) from a pinhole's RDF frame to the body frame.

    Rerun's default pinhole convention (``ViewCoordinates.RDF``) looks along
    its +z with image right +x and image down +y. The returned ``R`` maps +z
    onto the unit camera axis, and keeps the image's up (-y) along the body's
    +z projected square to the axis, or along the body's +y when the axis is
    (within 1e-6 rad of) parallel to z; the columns are then right, down,
    forward, right-handed.

    Parameters
    ----------
    camera_axis_body : (3,) the camera's looking direction in the body frame
        (any non-zero length; normalised here).

    Returns
    -------
    R : (3, 3) orthonormal, ``det R = +1``: ``R @ (0, 0, 1)`` is the unit axis.

    Raises
    ------
    ValueError
        The axis is not three finite numbers of non-zero length.
    """
    a = np.asarray(camera_axis_body, dtype=float)
    n = float(np.linalg.norm(a)) if a.shape == (3,) else math.nan
    if not (math.isfinite(n) and n > 0):
        raise ValueError(f"camera axis must be 3 finite numbers, not all zero, got {a.tolist()}")
    f = a / n
    for hint in ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0)):
        up = np.asarray(hint) - np.dot(hint, f) * f
        norm = float(np.linalg.norm(up))
        if norm > 1e-6:  # |sin| of the angle between the axis and the hint
            break
    up /= norm
    right = np.cross(f, up)
    return np.column_stack((right, -up, f))


def _hull_distance_m(
    axis: Array, radius_m: float | None, height_m: float | None, half_sizes_m: Array | None
) -> float:
    """Distance from the body origin along the unit ``axis`` to the envelope's surface."""
    with np.errstate(divide="ignore"):
        if half_sizes_m is not None:
            return float(np.min(half_sizes_m / np.abs(axis)))
        assert radius_m is not None and height_m is not None
        radial = float(np.hypot(axis[0], axis[1]))
        side = radius_m / radial if radial > 0 else math.inf
        cap = 0.5 * height_m / abs(axis[2]) if axis[2] != 0 else math.inf
        return min(side, cap)


def compact_rrd(path: str | Path) -> tuple[int, int]:
    """Rewrite the recording at ``path`` with its chunks merged, atomically.

    Reads the file back, compacts it with Rerun's ``object-store`` profile (the
    one ``rerun rrd optimize`` uses by default: chunks up to 2 MiB, merged per
    entity and component set) and replaces ``path`` by the result only once it is
    written whole, so a reader sees the old file or the new one, never half.
    The data are the same (rows, times, values); only their grouping changes.

    Parameters
    ----------
    path : a complete ``.rrd`` file holding one recording (as a closed
        :class:`FleetRecorder` leaves it).

    Returns
    -------
    (size_before_bytes, size_after_bytes)

    Raises
    ------
    ValueError
        The file does not hold exactly one recording.
    OSError
        It cannot be read or the result cannot be written.
    """
    p = Path(path)
    before = p.stat().st_size
    reader = RrdReader(p)
    recordings = reader.recordings()
    if len(recordings) != 1:
        raise ValueError(f"compact_rrd: {p} holds {len(recordings)} recordings, expected one")
    entry = recordings[0]
    store = reader.stream().collect(optimize=OptimizationProfile.OBJECT_STORE)
    tmp = p.with_name(f".{p.name}.{os.getpid()}.compacting")
    try:
        store.write_rrd(tmp, application_id=entry.application_id, recording_id=entry.recording_id)
        os.replace(tmp, p)
    finally:
        tmp.unlink(missing_ok=True)
    return before, p.stat().st_size


# ---------------------------------------------------------------------------
# Sinks and parameters
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class RerunSink:
    """Where a recording goes; build with :meth:`save`, :meth:`spawn`, :meth:`serve`,
    :meth:`connect`. A recorder may have several (e.g. save and serve)."""

    kind: Literal["save", "spawn", "serve", "connect"]
    path: str | None = None
    url: str | None = None
    port: int = 9876
    bind_ip: str = "127.0.0.1"
    server_memory_limit: str = "1GiB"

    def __post_init__(self) -> None:
        if self.kind not in ("save", "spawn", "serve", "connect"):
            raise ValueError(
                f"RerunSink.kind must be save, spawn, serve or connect, got {self.kind!r}"
            )
        if self.kind == "save" and not self.path:
            raise ValueError("RerunSink.save needs a file path")
        if not (isinstance(self.port, int) and 0 < self.port < 65536):
            raise ValueError(f"RerunSink.port must be an integer in 1..65535, got {self.port!r}")

    @staticmethod
    def save(path: str | Path) -> RerunSink:
        """Write an ``.rrd`` file (overwritten)."""
        return RerunSink("save", path=str(path))

    @staticmethod
    def spawn(port: int = 9876) -> RerunSink:
        """Start a native viewer listening on ``port`` and stream to it."""
        return RerunSink("spawn", port=port)

    @staticmethod
    def serve(port: int = 9876, bind_ip: str = "127.0.0.1") -> RerunSink:
        """Host a gRPC server that viewers connect to (buffers for late viewers)."""
        return RerunSink("serve", port=port, bind_ip=bind_ip)

    @staticmethod
    def connect(url: str | None = None) -> RerunSink:
        """Stream to a running viewer or server, e.g. ``rerun+http://host:9876/proxy``."""
        return RerunSink("connect", url=url)


@dataclass(frozen=True)
class RecorderParams:
    """Batching and drawing parameters of a :class:`FleetRecorder`.

    ``batch_period_s``: the 3-D scene (poses, thrust arrows, trails, goals,
    events) is sent once this much simulation time has passed since its last
    batch; ``plot_batch_period_s`` likewise for the plots. Every batch costs
    one chunk per entity (~35 us in the SDK and ~1 kB on disk, whatever its
    length), so the plots, which nobody reads at 100 ms latency, go in
    longer batches. :meth:`FleetRecorder.flush` sends everything at once.
    ``max_buffered_rows``: a batch is sent early when this many samples wait
    (bounds memory when simulation time stalls).
    ``trail_period_s`` and ``trail_points``: one trail point per body per
    period, the last ``trail_points`` of them drawn.
    ``thrust_arrow_m_per_n``: rotor arrow length per newton of thrust.
    ``camera_fov_deg``: the camera frustum's horizontal field of view across
    ``camera_resolution_px`` (width, height), whose focal length in pixels
    follows (``(w / 2) / tan(fov / 2)``, square pixels);
    ``camera_plane_m``: how far the frustum reaches (drawing only).
    ``screen_arrow_m``: length of the screen-axis arrow, from the hull.
    ``telepresence_radius_m``: line radius of the robot-to-target lines.
    ``compact_on_close``: a saved file is rewritten at close with its small
    batches merged into few large chunks (a 90 s busy day: about 21,000
    chunks -> a few hundred), so it loads and queries fast; the batches stay
    small while recording, for a live viewer's latency.
    """

    batch_period_s: float = 0.1
    plot_batch_period_s: float = 0.5
    max_buffered_rows: int = 50_000
    trail_period_s: float = 0.2
    trail_points: int = 50
    thrust_arrow_m_per_n: float = 0.15
    body_axis_length_m: float = 0.15
    trail_radius_m: float = 0.01
    camera_fov_deg: float = 90.0
    camera_resolution_px: tuple[int, int] = (640, 480)
    camera_plane_m: float = 0.3
    screen_arrow_m: float = 0.25
    telepresence_radius_m: float = 0.008
    #: the planar testbed: draw the air-bearing table's surface at this height (m)
    table_z_m: float | None = None
    #: rewrite a saved ``.rrd`` at :meth:`FleetRecorder.close` with its chunks
    #: merged (see :func:`compact_rrd`); live sinks are not affected
    compact_on_close: bool = True

    def __post_init__(self) -> None:
        if self.table_z_m is not None and not np.isfinite(self.table_z_m):
            raise ValueError(f"RecorderParams.table_z_m must be finite, got {self.table_z_m!r}")
        for name in (
            "batch_period_s",
            "plot_batch_period_s",
            "trail_period_s",
            "thrust_arrow_m_per_n",
            "body_axis_length_m",
            "trail_radius_m",
            "camera_plane_m",
            "screen_arrow_m",
            "telepresence_radius_m",
        ):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"RecorderParams.{name} must be finite and > 0, got {v!r}")
        fov = self.camera_fov_deg
        if not (np.isfinite(fov) and 0 < fov < 180):
            raise ValueError(f"RecorderParams.camera_fov_deg must be in (0, 180), got {fov!r}")
        res = self.camera_resolution_px
        if not (
            isinstance(res, tuple)
            and len(res) == 2
            and all(isinstance(v, int) and v >= 1 for v in res)
        ):
            raise ValueError(
                f"RecorderParams.camera_resolution_px must be two integers >= 1, got {res!r}"
            )
        for name in ("max_buffered_rows", "trail_points"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"RecorderParams.{name} must be an integer >= 1, got {v!r}")

    @property
    def camera_focal_px(self) -> float:
        """Focal length (pixels) of the frustum's ``camera_fov_deg`` across its width."""
        return 0.5 * self.camera_resolution_px[0] / math.tan(math.radians(self.camera_fov_deg) / 2)


# ---------------------------------------------------------------------------
# Arrow columns built straight from numpy (Archetype.columns() converts
# through Python and costs ~50-100 us a call; this is a few us).
# ---------------------------------------------------------------------------


def _sdk_type(columns: rr.ComponentColumnList) -> pa.DataType:
    return next(iter(columns)).as_arrow_array().type.value_type


_VEC3_TYPE = _sdk_type(rr.Transform3D.columns(translation=np.zeros((1, 3))))
_QUAT_TYPE = _sdk_type(rr.Transform3D.columns(quaternion=np.array([[0.0, 0.0, 0.0, 1.0]])))
_SCALAR_TYPE = _sdk_type(rr.Scalars.columns(scalars=np.zeros(1)))
_LINE_COLUMNS = {
    c.component_descriptor().component: c
    for c in rr.LineStrips3D.columns(
        strips=[np.zeros((2, 3))], colors=[(0, 0, 0, 255)], radii=[0.1], labels=["a"]
    )
}
_STRIP_TYPE, _COLOUR_TYPE, _RADIUS_TYPE, _LABEL_TYPE = (
    _LINE_COLUMNS[f"LineStrips3D:{n}"].as_arrow_array().type.value_type
    for n in ("strips", "colors", "radii", "labels")
)
_D_STRIPS = rr.LineStrips3D.descriptor_strips()
_D_LINE_COLOURS = rr.LineStrips3D.descriptor_colors()
_D_LINE_RADII = rr.LineStrips3D.descriptor_radii()
_D_LINE_LABELS = rr.LineStrips3D.descriptor_labels()
_D_TRANSLATION = rr.Transform3D.descriptor_translation()
_D_QUATERNION = rr.Transform3D.descriptor_quaternion()
_D_VECTORS = rr.Arrows3D.descriptor_vectors()
_D_SCALARS = rr.Scalars.descriptor_scalars()


class _Column:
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


class _Times:
    """A ``rr.TimeColumnLike`` of ``sim_time`` from integer nanoseconds."""

    __slots__ = ("array",)

    def __init__(self, t_ns: NDArray[np.int64]) -> None:
        self.array = pa.array(np.asarray(t_ns, np.int64), type=pa.duration("ns"))

    def timeline_name(self) -> str:
        return TIMELINE

    def as_arrow_array(self) -> pa.Array:
        return self.array


@functools.lru_cache(maxsize=1024)
def _offsets(rows: int, per_row: int) -> pa.Array:
    return pa.array(np.arange(0, rows * per_row + 1, per_row, dtype=np.int32))


def _fixed_lists(values: NDArray, arrow_type: pa.DataType) -> pa.Array:
    flat = np.ascontiguousarray(values, dtype=np.float32).reshape(-1)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat), type=arrow_type)


def _column(
    descriptor: rr.ComponentDescriptor, values: pa.Array, rows: int, per_row: int
) -> _Column:
    """``rows`` rows of ``per_row`` instances each, from ``rows * per_row`` values."""
    return _Column(descriptor, pa.ListArray.from_arrays(_offsets(rows, per_row), values))


def _to_ns(t_s: float, what: str) -> int:
    try:
        t = float(t_s)
    except (TypeError, ValueError):
        t = math.nan
    if not math.isfinite(t):
        raise ValueError(f"{what}: t_s must be a finite number of seconds, got {t_s!r}")
    return round(t * _NS_PER_S)


def _finite(x: ArrayLike, shape: tuple[int, ...], what: str) -> Array:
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


def _unit_quats(q: Array, what: str) -> Array:
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < 1e-9):
        raise ValueError(f"{what} must be non-zero quaternions (w, x, y, z)")
    return q / n


# ---------------------------------------------------------------------------
# The recorder
# ---------------------------------------------------------------------------


@dataclass
class _Lane:
    """One batching schedule: due time of the next batch and samples waiting."""

    period_ns: int
    due_ns: int | None = None
    rows: int = 0


@dataclass
class _Series:
    path: str
    width: int
    t_ns: list[int] = field(default_factory=list)
    values: list[Array] = field(default_factory=list)


@dataclass
class _Body:
    body_id: str
    kind: str
    path: str
    index: int
    colour: tuple[int, int, int, int]
    rotor_basis: Array  # (N, 3) arrow vector per unit command, metres
    trail: deque[Array] | None
    trail_last_k: int = -(2**62)
    cmd_t_ns: list[int] = field(default_factory=list)
    cmd_u: list[Array] = field(default_factory=list)


@dataclass
class _Link:
    path: str
    colour: tuple[int, int, int, int]
    label: str
    t_ns: list[int] = field(default_factory=list)
    ends: list[Array] = field(default_factory=list)  # (2, 3) each: robot, target
    sent_ns: int | None = None  # newest row sent since the line was last cleared


class FleetRecorder:
    """Batched Rerun logging of a fleet on the ``sim_time`` timeline.

    Parameters
    ----------
    module_box_min_m, module_box_max_m : (3,) corners of the module's interior
        (world frame, metres), drawn as the walls.
    sinks : one :class:`RerunSink` or several.
    application_id : Rerun application id (groups recordings in the viewer).
    recording_id : join an existing recording (several processes, one
        recording); default a fresh UUID, so recorders in one process never mix.
    params : :class:`RecorderParams`.

    All ``log_*`` methods only buffer (and check their input); data reaches
    the sinks in batches, at :meth:`flush` and at :meth:`close`. The methods
    are safe to call from several threads (e.g. Zenoh callbacks).
    """

    def __init__(
        self,
        module_box_min_m: ArrayLike,
        module_box_max_m: ArrayLike,
        sinks: RerunSink | Sequence[RerunSink],
        *,
        application_id: str = "cobot",
        recording_id: str | None = None,
        params: RecorderParams | None = None,
    ) -> None:
        lo = _finite(module_box_min_m, (3,), "module_box_min_m")
        hi = _finite(module_box_max_m, (3,), "module_box_max_m")
        if np.any(hi <= lo):
            raise ValueError(
                f"module_box_max_m {hi} must exceed module_box_min_m {lo} on every axis"
            )
        sink_list = [sinks] if isinstance(sinks, RerunSink) else list(sinks)
        if not sink_list or not all(isinstance(s, RerunSink) for s in sink_list):
            raise ValueError("sinks must be one or more RerunSink (save, spawn, serve, connect)")
        self.params = params or RecorderParams()
        self._lock = threading.RLock()
        self._closed = False
        self._rec = rr.RecordingStream(
            application_id, recording_id=recording_id or str(uuid.uuid4())
        )
        # Only sim_time: wall-clock log_time and log_tick would only clutter.
        self._rec.set_log_time_enabled(False)
        self._rec.set_log_tick_enabled(False)
        #: URI of the gRPC server when a ``serve`` sink is used, for viewers to open.
        self.serve_uri: str | None = self._open_sinks(sink_list)
        self._saved = [s.path for s in sink_list if s.kind == "save" and s.path]

        self._bodies: dict[str, _Body] = {}
        self._by_index: list[_Body | None] = []
        self._series: dict[tuple[str, str], _Series] = {}
        self._truth_t_ns: list[int] = []
        self._truth_idx: list[NDArray[np.intp]] = []
        self._truth_pos: list[Array] = []
        self._truth_quat: list[Array] = []
        self._last_ids: tuple[str, ...] = ()
        self._last_idx: NDArray[np.intp] = np.zeros(0, np.intp)
        self._goals: dict[str, list[tuple[int, Array, Array]]] = {}
        self._events: list[tuple[int, str, str]] = []
        self._links: dict[str, _Link] = {}
        self._scene = _Lane(_to_ns(self.params.batch_period_s, "batch_period_s"))
        self._plots = _Lane(_to_ns(self.params.plot_batch_period_s, "plot_batch_period_s"))
        self._trail_ns = _to_ns(self.params.trail_period_s, "trail_period_s")
        self._times_cache: dict[bytes, _Times] = {}
        self._trail_t_ns = -(2**62)  # time of the newest trail point not yet sent
        self._trail_dirty = False
        #: number of send_columns calls made (a measure of batching)
        self.sends = 0

        self._rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._rec.log(
            "world/module",
            rr.Boxes3D(
                centers=[(lo + hi) / 2],
                half_sizes=[(hi - lo) / 2],
                colors=[(160, 160, 160, 255)],
                fill_mode=rr.components.FillMode.MajorWireframe,
                labels=["module"],
            ),
            static=True,
        )
        if self.params.table_z_m is not None:  # the planar testbed's table, 2 cm thick
            z = float(self.params.table_z_m)
            self._rec.log(
                "world/table",
                rr.Boxes3D(
                    centers=[((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, z - 0.01)],
                    half_sizes=[((hi[0] - lo[0]) / 2, (hi[1] - lo[1]) / 2, 0.01)],
                    colors=[(90, 90, 100, 255)],
                    fill_mode=rr.components.FillMode.Solid,
                    labels=["air-bearing table"],
                ),
                static=True,
            )

    # -- sinks -------------------------------------------------------------

    def _open_sinks(self, sinks: list[RerunSink]) -> str | None:
        native: list[object] = []
        uri = None
        for s in sinks:
            if s.kind == "save":
                native.append(rr.FileSink(s.path))
            elif s.kind == "connect":
                native.append(rr.GrpcSink(s.url))
            elif s.kind == "spawn":
                self._rec.spawn(port=s.port, connect=False)
                native.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{s.port}/proxy"))
            else:
                server = rr.GrpcServerSink(
                    s.bind_ip, s.port, server_memory_limit=s.server_memory_limit
                )
                uri = server.uri
                native.append(server)
        self._rec.set_sinks(*native)
        return uri

    # -- bodies ------------------------------------------------------------

    def add_body(
        self,
        body_id: str,
        kind: str = "robot",
        vehicle: Vehicle | None = None,
        *,
        radius_m: float | None = None,
        height_m: float | None = None,
        half_sizes_m: ArrayLike | None = None,
        colour: Sequence[int] | None = None,
        trail: bool | None = None,
        t_s: float = 0.0,
    ) -> None:
        """Describe a body: its envelope, rotors (from ``vehicle``) and ports.

        Parameters
        ----------
        body_id : entity-path-safe name (letters, digits, ``_ - .``).
        kind : ``robot``, ``payload``, ``dock`` or ``stack``.
        vehicle : rotor positions/axes/K1 and ports (body frame), and default
            envelope; ``None`` for a body without rotors.
        radius_m, height_m : cylinder envelope along body z (default: the
            vehicle's).
        half_sizes_m : (3,) box envelope instead of a cylinder.
        colour : RGB(A) 0..255; default from the kind (robots cycle a palette).
        trail : draw a trail (default: every kind but docks).
        t_s : simulation time from which the body exists (its geometry is
            drawn from then on: pass the time of its first pose).
        """
        with self._lock:
            self._check_open()
            if not isinstance(body_id, str) or not _ID_RE.match(body_id):
                raise ValueError(
                    f"body_id must be letters, digits, '_', '-' or '.', got {body_id!r}"
                )
            if body_id in self._bodies:
                raise ValueError(f"body {body_id!r} was already added")
            if kind not in BODY_KINDS:
                raise ValueError(f"kind must be one of {sorted(BODY_KINDS)}, got {kind!r}")
            if vehicle is not None and not isinstance(vehicle, Vehicle):
                raise ValueError(f"vehicle must be a cobot.vehicle.Vehicle, got {type(vehicle)}")
            t_ns = _to_ns(t_s, "add_body")
            n_robots = sum(b.kind == "robot" for b in self._bodies.values())
            if colour is None:
                rgba = _PALETTE[n_robots % len(_PALETTE)] if kind == "robot" else _KIND_COLOUR[kind]
            else:
                c = [int(v) for v in colour]
                if len(c) not in (3, 4) or not all(0 <= v <= 255 for v in c):
                    raise ValueError(f"colour must be 3 or 4 integers in 0..255, got {colour!r}")
                rgba = tuple(c + [255] * (4 - len(c)))
            path = f"world/{BODY_KINDS[kind]}/{body_id}"

            rotors = vehicle.rotors if vehicle is not None else ()
            if rotors:
                axes = np.array([r.axis for r in rotors])
                k1 = np.array([r.k1_n for r in rotors])
                basis = axes * (k1 * self.params.thrust_arrow_m_per_n)[:, None]
            else:
                basis = np.zeros((0, 3))
            do_trail = kind != "dock" if trail is None else bool(trail)
            body = _Body(
                body_id,
                kind,
                path,
                len(self._by_index),
                rgba,
                basis,
                deque(maxlen=self.params.trail_points) if do_trail else None,
            )

            self._rec.set_time(TIMELINE, duration=np.timedelta64(t_ns, "ns"))
            try:
                self._log_geometry(body, vehicle, radius_m, height_m, half_sizes_m)
            finally:
                self._rec.reset_time()
            self._bodies[body_id] = body
            self._by_index.append(body)
            self._last_ids = ()  # id -> index cache is stale
            if rotors:
                self._series_for(
                    body_id, "rotor_u", len(rotors), [f"u{i + 1}" for i in range(len(rotors))]
                )

    def _log_geometry(
        self,
        body: _Body,
        vehicle: Vehicle | None,
        radius_m: float | None,
        height_m: float | None,
        half_sizes_m: ArrayLike | None,
    ) -> None:
        rec, p = self._rec, body.path
        hs: Array | None = None
        r = h = None
        if half_sizes_m is not None:
            hs = _finite(half_sizes_m, (3,), "half_sizes_m")
            if np.any(hs <= 0):
                raise ValueError(f"half_sizes_m must be > 0, got {hs}")
            env: object = rr.Boxes3D(
                half_sizes=[hs], colors=[body.colour], labels=[body.body_id], show_labels=False
            )
        else:
            r = radius_m if radius_m is not None else (vehicle.radius_m if vehicle else None)
            h = height_m if height_m is not None else (vehicle.height_m if vehicle else None)
            if r is None or h is None:
                raise ValueError(
                    f"body {body.body_id!r}: give a vehicle, radius_m and height_m, or half_sizes_m"
                )
            try:
                r, h = float(r), float(h)
            except (TypeError, ValueError):
                r = h = math.nan
            if not (math.isfinite(r) and math.isfinite(h) and r > 0 and h > 0):
                raise ValueError(
                    f"radius_m and height_m must be finite and > 0, got {radius_m!r}, {height_m!r}"
                )
            env = rr.Cylinders3D(
                lengths=[h],
                radii=[r],
                colors=[body.colour],
                labels=[body.body_id],
                show_labels=False,
                fill_mode=rr.components.FillMode.MajorWireframe,
            )
        # Everything checked: now log (nothing half-logged on bad input).
        rec.log(p, rr.TransformAxes3D(self.params.body_axis_length_m))
        rec.log(f"{p}/envelope", env)
        if vehicle is not None and vehicle.rotors:
            rec.log(
                f"{p}/rotors",
                # Vectors are temporal (the commands); only the rest is fixed.
                rr.Arrows3D.from_fields(
                    origins=[r.position_m for r in vehicle.rotors],
                    colors=[_SPIN_COLOUR[r.spin] for r in vehicle.rotors],
                    radii=0.006,
                    labels=[str(i + 1) for i in range(vehicle.n_rotors)],
                    show_labels=False,
                ),
            )
        if vehicle is not None and vehicle.ports:
            rec.log(
                f"{p}/ports",
                rr.Points3D(
                    [q.position_m for q in vehicle.ports],
                    radii=0.015,
                    colors=[(255, 255, 255, 255)],
                    labels=[q.name for q in vehicle.ports],
                    show_labels=False,
                ),
            )
        if vehicle is not None and body.kind == "robot":
            self._log_camera_and_screen(body, vehicle, r, h, hs)

    def _log_camera_and_screen(
        self,
        body: _Body,
        vehicle: Vehicle,
        radius_m: float | None,
        height_m: float | None,
        half_sizes_m: Array | None,
    ) -> None:
        """The camera frustum and the screen arrow, both starting on the hull."""
        rec, p, prm = self._rec, body.path, self.params
        try:
            cam_r = camera_rotation(vehicle.camera_axis)
            screen = camera_rotation(vehicle.screen_axis)[:, 2]  # the unit screen axis
        except ValueError as exc:
            # A describe from the wire is not checked for this: draw the body without.
            log.warning("body %r: no camera or screen drawn: %s", body.body_id, exc)
            return
        cam_axis = cam_r[:, 2]
        cam_at = cam_axis * _hull_distance_m(cam_axis, radius_m, height_m, half_sizes_m)
        rec.log(
            f"{p}/camera",
            rr.Transform3D(translation=cam_at, quaternion=to_rerun_quat(rot_to_quat(cam_r))),
            rr.Pinhole(
                resolution=list(prm.camera_resolution_px),
                focal_length=prm.camera_focal_px,
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=prm.camera_plane_m,
                color=body.colour,
            ),
        )
        screen_at = screen * _hull_distance_m(screen, radius_m, height_m, half_sizes_m)
        rec.log(
            f"{p}/screen",
            rr.Arrows3D(
                origins=[screen_at],
                vectors=[screen * prm.screen_arrow_m],
                colors=[(255, 255, 255, 255)],
                radii=0.008,
                labels=["screen"],
                show_labels=False,
            ),
        )

    def remove_body(self, t_s: float, body_id: str) -> None:
        """The body is gone from ``t_s`` on (its pose, geometry and goal are cleared)."""
        with self._lock:
            body = self._body(body_id, "remove_body")
            t_ns = _to_ns(t_s, "remove_body")
            self._flush_locked()
            self._rec.set_time(TIMELINE, duration=np.timedelta64(t_ns, "ns"))
            try:
                self._rec.log(body.path, rr.Clear(recursive=True))
                self._rec.log(f"world/goals/{body_id}", rr.Clear(recursive=True))
            finally:
                self._rec.reset_time()
            del self._bodies[body_id]
            self._by_index[body.index] = None
            self._last_ids = ()
            if body.trail is not None:
                self._trail_t_ns = t_ns
                self._send_trails()

    def _body(self, body_id: str, what: str) -> _Body:
        self._check_open()
        try:
            return self._bodies[body_id]
        except (KeyError, TypeError):
            raise ValueError(f"{what}: unknown body {body_id!r} (call add_body first)") from None

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError("FleetRecorder is closed")

    # -- samples -----------------------------------------------------------

    def log_truth(
        self, t_s: float, ids: Sequence[str], positions_m: ArrayLike, quats_wxyz: ArrayLike
    ) -> None:
        """Ground-truth poses of K bodies at one instant.

        Parameters
        ----------
        t_s : simulation time (s).
        ids : K body ids, each added with :meth:`add_body`.
        positions_m : (K, 3) world positions (m).
        quats_wxyz : (K, 4) body-to-world quaternions ``(w, x, y, z)``
            (normalised here).
        """
        with self._lock:
            self._check_open()
            t_ns = _to_ns(t_s, "log_truth")
            ids_t = tuple(ids)
            if ids_t != self._last_ids:
                idx = np.empty(len(ids_t), np.intp)
                for i, b in enumerate(ids_t):
                    idx[i] = self._body(b, "log_truth").index
                if len(set(ids_t)) != len(ids_t):
                    raise ValueError(f"log_truth: ids repeat a body: {list(ids_t)}")
                self._last_ids, self._last_idx = ids_t, idx
            k = len(ids_t)
            pos = _finite(positions_m, (k, 3), "log_truth: positions_m")
            quat = _unit_quats(_finite(quats_wxyz, (k, 4), "log_truth: quats_wxyz"), "quats_wxyz")
            self._truth_t_ns.append(t_ns)
            self._truth_idx.append(self._last_idx)
            self._truth_pos.append(pos)
            self._truth_quat.append(quat)
            self._scene.rows += k
            self._maybe_flush(t_ns)

    def log_commands(self, t_s: float, robot_id: str, u: ArrayLike) -> None:
        """Rotor commands ``u`` (N,) of one robot: the thrust arrows and the
        ``rotor_u`` plot (``|u| <= 1`` is the robot's business, not checked)."""
        with self._lock:
            body = self._body(robot_id, "log_commands")
            t_ns = _to_ns(t_s, "log_commands")
            n = len(body.rotor_basis)
            if n == 0:
                raise ValueError(f"log_commands: body {robot_id!r} has no rotors")
            cmd = _finite(u, (n,), f"log_commands: u of {robot_id!r}")
            body.cmd_t_ns.append(t_ns)
            body.cmd_u.append(cmd)
            self._append_series(self._series[(robot_id, "rotor_u")], t_ns, cmd)
            self._scene.rows += 1
            self._plots.rows += 1
            self._maybe_flush(t_ns)

    def log_errors(
        self, t_s: float, robot_id: str, pos_err_m: ArrayLike, att_err: ArrayLike
    ) -> None:
        """Position error (3,) in metres and attitude error ``e_R`` (3,) of one robot."""
        with self._lock:
            self._body(robot_id, "log_errors")
            t_ns = _to_ns(t_s, "log_errors")
            pe = _finite(pos_err_m, (3,), "log_errors: pos_err_m")
            ae = _finite(att_err, (3,), "log_errors: att_err")
            self._append_series(self._series_for(robot_id, "pos_err_m", 3), t_ns, pe)
            self._append_series(self._series_for(robot_id, "att_err", 3), t_ns, ae)
            self._plots.rows += 2
            self._maybe_flush(t_ns)

    def log_series(
        self,
        t_s: float,
        body_id: str,
        name: str,
        values: ArrayLike,
        names: Sequence[str] | None = None,
    ) -> None:
        """Any other per-body plot, e.g. ``battery_soc``: ``values`` is a scalar
        or (n,), always the same n for one ``name``; ``names`` labels the series."""
        with self._lock:
            self._body(body_id, "log_series")
            if not isinstance(name, str) or not _ID_RE.match(name):
                raise ValueError(f"log_series: name must be entity-path safe, got {name!r}")
            t_ns = _to_ns(t_s, "log_series")
            v = np.atleast_1d(np.asarray(values, dtype=float))
            series = self._series_for(body_id, name, v.size, names)
            v = _finite(v, (series.width,), f"log_series: {name} of {body_id!r}")
            self._append_series(series, t_ns, v)
            self._plots.rows += 1
            self._maybe_flush(t_ns)

    def log_goal(
        self,
        t_s: float,
        robot_id: str,
        position_m: ArrayLike,
        quat_wxyz: ArrayLike = (1.0, 0.0, 0.0, 0.0),
    ) -> None:
        """The body's goal pose from ``t_s`` on: a point with axes at ``world/goals/<id>``."""
        with self._lock:
            self._body(robot_id, "log_goal")
            t_ns = _to_ns(t_s, "log_goal")
            p = _finite(position_m, (3,), "log_goal: position_m")
            q = _unit_quats(_finite(quat_wxyz, (4,), "log_goal: quat_wxyz"), "quat_wxyz")
            self._goals.setdefault(robot_id, []).append((t_ns, p, q))
            self._scene.rows += 1
            self._maybe_flush(t_ns)

    def log_event(self, t_s: float, text: str, level: str = "INFO") -> None:
        """A line in the ``events`` text log; ``level`` one of TRACE .. CRITICAL."""
        with self._lock:
            self._check_open()
            t_ns = _to_ns(t_s, "log_event")
            lvl = str(level).upper()
            if lvl not in LEVELS:
                raise ValueError(f"log_event: level must be one of {LEVELS}, got {level!r}")
            self._events.append((t_ns, str(text), lvl))
            self._scene.rows += 1
            self._maybe_flush(t_ns)

    def log_telepresence(
        self,
        t_s: float,
        task_id: str,
        robot_id: str,
        robot_m: ArrayLike,
        target_m: ArrayLike,
        label: str | None = None,
    ) -> None:
        """The line from a robot to what its telepresence task faces, at ``t_s``.

        Drawn at ``world/telepresence/<task_id>`` in the robot's colour (grey if
        the robot is not a known body) until :meth:`clear_telepresence`.

        Parameters
        ----------
        t_s : simulation time (s).
        task_id : entity-path-safe task id.
        robot_id : the robot flying the task (for the colour and the label).
        robot_m, target_m : (3,) world positions (m) of the robot and its target.
        label : the line's label (default ``"<task_id>: <robot_id>"``).
        """
        with self._lock:
            self._check_open()
            if not isinstance(task_id, str) or not _ID_RE.match(task_id):
                raise ValueError(
                    f"log_telepresence: task_id must be entity-path safe, got {task_id!r}"
                )
            t_ns = _to_ns(t_s, "log_telepresence")
            a = _finite(robot_m, (3,), "log_telepresence: robot_m")
            b = _finite(target_m, (3,), "log_telepresence: target_m")
            link = self._links.get(task_id)
            if link is None:
                body = self._bodies.get(robot_id)
                colour = body.colour if body is not None else _KIND_COLOUR["stack"]
                link = self._links[task_id] = _Link(
                    f"world/telepresence/{task_id}",
                    colour,
                    label if label is not None else f"{task_id}: {robot_id}",
                )
            link.t_ns.append(t_ns)
            link.ends.append(np.stack((a, b)))
            self._scene.rows += 1
            self._maybe_flush(t_ns)

    def clear_telepresence(self, t_s: float, task_id: str) -> None:
        """Hide the task's line from ``t_s`` on (rows buffered at or after ``t_s`` are
        dropped; if a row at or after ``t_s`` was already sent, the clear goes 1 ns
        after it, so the line does not come back). Unknown task ids are ignored."""
        with self._lock:
            self._check_open()
            t_ns = _to_ns(t_s, "clear_telepresence")
            link = self._links.pop(task_id, None)
            if link is None:
                return
            keep = [i for i, t in enumerate(link.t_ns) if t < t_ns]
            link.t_ns = [link.t_ns[i] for i in keep]
            link.ends = [link.ends[i] for i in keep]
            self._send_link(link)
            if link.sent_ns is None:
                return  # never drawn: nothing to clear
            t_ns = max(t_ns, link.sent_ns + 1)
            self._rec.set_time(TIMELINE, duration=np.timedelta64(t_ns, "ns"))
            try:
                self._rec.log(link.path, rr.Clear(recursive=False))
            finally:
                self._rec.reset_time()

    def _send_link(self, link: _Link) -> None:
        if not link.t_ns:
            return
        # Arrow straight from numpy, as for the poses: LineStrips3D.columns costs
        # about 1 ms a call, which at one call per task per batch was most of the cost.
        n = len(link.t_ns)
        points = _fixed_lists(np.array(link.ends).reshape(-1, 3), _VEC3_TYPE)
        strips = pa.ListArray.from_arrays(_offsets(n, 2), points, type=_STRIP_TYPE)
        r, g, b, a = link.colour
        cols = [
            _column(_D_STRIPS, strips, n, 1),
            _column(
                _D_LINE_COLOURS,
                pa.array(np.full(n, (r << 24) | (g << 16) | (b << 8) | a, np.uint32), _COLOUR_TYPE),
                n,
                1,
            ),
            _column(
                _D_LINE_RADII,
                pa.array(np.full(n, self.params.telepresence_radius_m, np.float32), _RADIUS_TYPE),
                n,
                1,
            ),
            _column(_D_LINE_LABELS, pa.array([link.label] * n, _LABEL_TYPE), n, 1),
        ]
        t = np.array(link.t_ns, np.int64)
        self._send(link.path, t, cols)
        link.sent_ns = int(t.max()) if link.sent_ns is None else max(link.sent_ns, int(t.max()))
        link.t_ns, link.ends = [], []

    # -- series bookkeeping --------------------------------------------------

    def _series_for(
        self, body_id: str, name: str, width: int, names: Sequence[str] | None = None
    ) -> _Series:
        key = (body_id, name)
        s = self._series.get(key)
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
        s = _Series(f"plots/{body_id}/{name}", width)
        self._rec.log(s.path, rr.SeriesLines(names=names), static=True)
        self._series[key] = s
        return s

    @staticmethod
    def _append_series(s: _Series, t_ns: int, values: Array) -> None:
        s.t_ns.append(t_ns)
        s.values.append(values)

    # -- batching ------------------------------------------------------------

    def _maybe_flush(self, t_ns: int) -> None:
        for lane, send in ((self._scene, self._flush_scene), (self._plots, self._flush_plots)):
            if lane.due_ns is None or t_ns < lane.due_ns - 2 * lane.period_ns:
                # First sample, or time went back (a new run): restart the clock.
                lane.due_ns = t_ns + lane.period_ns
            elif t_ns >= lane.due_ns or lane.rows >= self.params.max_buffered_rows:
                self._times_cache = {}
                send()
                lane.due_ns = t_ns + lane.period_ns

    def flush(self) -> None:
        """Send everything buffered now (does not wait for the sinks)."""
        with self._lock:
            if not self._closed:
                self._flush_locked()

    def _send(self, path: str, t_ns: NDArray[np.int64], columns: list[object]) -> None:
        # Entities of one batch mostly share their times: build each column once.
        key = t_ns.tobytes()
        times = self._times_cache.get(key)
        if times is None:
            times = self._times_cache[key] = _Times(t_ns)
        self._rec.send_columns(path, [times], columns)  # type: ignore[arg-type]
        self.sends += 1

    def _flush_locked(self) -> None:
        self._times_cache = {}
        self._flush_scene()
        self._flush_plots()

    def _flush_plots(self) -> None:
        for s in self._series.values():
            if s.t_ns:
                v = np.array(s.values)
                arr = pa.array(v.reshape(-1), type=_SCALAR_TYPE)
                self._send(
                    s.path, np.array(s.t_ns, np.int64), [_column(_D_SCALARS, arr, len(v), s.width)]
                )
                s.t_ns, s.values = [], []
        self._plots.rows = 0

    def _flush_scene(self) -> None:
        self._flush_truth()
        for body in self._by_index:
            if body is not None and body.cmd_t_ns:
                u = np.array(body.cmd_u)
                rows, n = u.shape
                vec = (u[:, :, None] * body.rotor_basis[None]).reshape(-1, 3)
                col = _column(_D_VECTORS, _fixed_lists(vec, _VEC3_TYPE), rows, n)
                self._send(f"{body.path}/rotors", np.array(body.cmd_t_ns, np.int64), [col])
                body.cmd_t_ns, body.cmd_u = [], []
        for body_id, goals in self._goals.items():
            if goals and body_id in self._bodies:
                t = np.array([g[0] for g in goals], np.int64)
                p = np.array([g[1] for g in goals])
                q = to_rerun_quat(np.array([g[2] for g in goals]))
                colour = self._bodies[body_id].colour
                cols = [
                    *rr.Transform3D.columns(translation=p, quaternion=q),
                    *rr.TransformAxes3D.columns(axis_length=np.full(len(t), 0.2)),
                    *rr.Points3D.columns(
                        positions=np.zeros((len(t), 3)),
                        radii=np.full(len(t), 0.03),
                        colors=np.tile(colour, (len(t), 1)),
                    ),
                ]
                self._send(f"world/goals/{body_id}", t, cols)
        self._goals.clear()
        for link in self._links.values():
            self._send_link(link)
        if self._events:
            t = np.array([e[0] for e in self._events], np.int64)
            cols = list(
                rr.TextLog.columns(
                    text=[e[1] for e in self._events], level=[e[2] for e in self._events]
                )
            )
            self._send("events", t, cols)
            self._events = []
        if self._trail_dirty:
            self._send_trails()
        self._scene.rows = 0

    def _flush_truth(self) -> None:
        if not self._truth_t_ns:
            return
        counts = [len(i) for i in self._truth_idx]
        t_ns = np.repeat(np.array(self._truth_t_ns, np.int64), counts)
        idx = np.concatenate(self._truth_idx)
        pos = np.concatenate(self._truth_pos)
        quat = np.concatenate(self._truth_quat)
        self._truth_t_ns, self._truth_idx, self._truth_pos, self._truth_quat = [], [], [], []
        # Group rows by body, keeping each body's samples in arrival order.
        if len(idx) == 0:
            return
        order = np.argsort(idx, kind="stable")
        idx, t_ns, pos, quat = idx[order], t_ns[order], pos[order], quat[order]
        starts = np.flatnonzero(np.r_[True, idx[1:] != idx[:-1]])
        ends = np.r_[starts[1:], len(idx)]
        for a, b in zip(starts, ends, strict=True):
            body = self._by_index[idx[a]]
            if body is None:  # removed after these samples were buffered
                continue
            rows = b - a
            cols = [
                _column(_D_TRANSLATION, _fixed_lists(pos[a:b], _VEC3_TYPE), rows, 1),
                _column(_D_QUATERNION, _fixed_lists(to_rerun_quat(quat[a:b]), _QUAT_TYPE), rows, 1),
            ]
            self._send(body.path, t_ns[a:b], cols)
            if body.trail is not None:
                self._extend_trail(body, t_ns[a:b], pos[a:b])

    def _extend_trail(self, body: _Body, t_ns: NDArray[np.int64], pos: Array) -> None:
        # One point per trail period: the first sample in each new period.
        k = t_ns // self._trail_ns
        if k[0] < body.trail_last_k - 1:
            body.trail.clear()  # time went back: a new run
            body.trail_last_k = -(2**62)
        first = np.r_[True, k[1:] != k[:-1]] & (k > body.trail_last_k)
        if np.any(first):
            body.trail.extend(pos[first])
            body.trail_last_k = int(k[first][-1])
            self._trail_t_ns = max(self._trail_t_ns, int(t_ns[first][-1]))
            self._trail_dirty = True

    def _send_trails(self) -> None:
        # One row holds every body's strip (one chunk per batch, not per body);
        # a row without strips hides the trails of bodies that are gone.
        bodies = [b for b in self._by_index if b is not None and b.trail]
        cols = rr.LineStrips3D.columns(
            strips=[np.array(b.trail) for b in bodies],
            colors=np.array([b.colour for b in bodies], np.uint8).reshape(-1, 4),
            radii=np.full(len(bodies), self.params.trail_radius_m),
        ).partition([len(bodies)])
        self._send("world/trails", np.array([self._trail_t_ns], np.int64), list(cols))
        self._trail_dirty = False
        self._trail_t_ns = -(2**62)

    # -- lifetime ------------------------------------------------------------

    def close(self, timeout_s: float = 30.0) -> None:
        """Flush, wait for the sinks to take everything (the file is complete
        afterwards), disconnect, and compact saved files (``compact_on_close``).
        Calling it twice is harmless."""
        with self._lock:
            if self._closed:
                return
            self._flush_locked()
            self._closed = True
            self._rec.flush(timeout_sec=timeout_s)
            self._rec.disconnect()
            if self.params.compact_on_close:
                for path in self._saved:
                    try:
                        before, after = compact_rrd(path)
                        log.info("compacted %s: %d -> %d bytes", path, before, after)
                    except (OSError, ValueError, RuntimeError) as exc:
                        # The file as written is complete: keep it rather than fail the run.
                        log.warning("recording %s kept uncompacted: %s", path, exc)

    def __enter__(self) -> FleetRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def recording_id(self) -> str:
        """The Rerun recording id (pass it to another recorder to join this recording)."""
        return str(self._rec.get_recording_id())

    @property
    def body_ids(self) -> tuple[str, ...]:
        return tuple(self._bodies)
