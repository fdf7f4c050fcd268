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

import logging
import os
import re
import threading
import uuid
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr
from numpy.typing import ArrayLike, NDArray
from rerun.chunk import OptimizationProfile, RrdReader

from cobot.vehicle import Vehicle
from observer.columns import (
    TIMELINE,
    Sender,
    finite,
    to_ns,
    to_rerun_quat,
    unit_quats,
)
from observer.geometry import BodyLook, camera_rotation, log_geometry, log_module
from observer.plots import Plots
from observer.poses import Body, Poses
from observer.settings import RecorderParams, RerunSink
from observer.telepresence import TelepresenceLines

__all__ = [
    "BODY_KINDS",
    "LEVELS",
    "TIMELINE",
    "FleetRecorder",
    "RecorderParams",
    "RerunSink",
    "camera_rotation",
    "compact_rrd",
    "to_rerun_quat",
]

Array = NDArray[np.float64]
log = logging.getLogger("cobot.recorder")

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


def _colour(kind: str, colour: Sequence[int] | None, n_robots: int) -> tuple[int, ...]:
    """A body's RGBA: ``colour`` (RGB or RGBA 0..255) or its kind's (robots cycle the
    palette by how many robots came before)."""
    if colour is None:
        return _PALETTE[n_robots % len(_PALETTE)] if kind == "robot" else _KIND_COLOUR[kind]
    c = [int(v) for v in colour]
    if len(c) not in (3, 4) or not all(0 <= v <= 255 for v in c):
        raise ValueError(f"colour must be 3 or 4 integers in 0..255, got {colour!r}")
    return tuple(c + [255] * (4 - len(c)))


def _rotor_basis(vehicle: Vehicle | None, arrow_m_per_n: float) -> Array:
    """Each rotor's arrow per unit command (N, 3), m: its axis times ``K1`` times
    ``arrow_m_per_n`` ((0, 3) without rotors)."""
    rotors = vehicle.rotors if vehicle is not None else ()
    if not rotors:
        return np.zeros((0, 3))
    axes = np.array([r.axis for r in rotors])
    k1 = np.array([r.k1_n for r in rotors])
    return axes * (k1 * arrow_m_per_n)[:, None]


# ---------------------------------------------------------------------------
# The recorder
# ---------------------------------------------------------------------------


@dataclass
class _Lane:
    """One batching schedule: due time of the next batch and samples waiting."""

    period_ns: int
    due_ns: int | None = None
    rows: int = 0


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
        lo = finite(module_box_min_m, (3,), "module_box_min_m")
        hi = finite(module_box_max_m, (3,), "module_box_max_m")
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

        self._bodies: dict[str, Body] = {}
        self._by_index: list[Body | None] = []
        self._last_ids: tuple[str, ...] = ()
        self._last_idx: NDArray[np.intp] = np.zeros(0, np.intp)
        self._goals: dict[str, list[tuple[int, Array, Array]]] = {}
        self._events: list[tuple[int, str, str]] = []
        self._send = Sender(self._rec)
        self._plot = Plots(self._send)
        self._lines = TelepresenceLines(self._send, self.params.telepresence_radius_m)
        self._scene = _Lane(to_ns(self.params.batch_period_s, "batch_period_s"))
        self._plots = _Lane(to_ns(self.params.plot_batch_period_s, "plot_batch_period_s"))
        trail_ns = to_ns(self.params.trail_period_s, "trail_period_s")
        self._poses = Poses(self._send, trail_ns, self.params.trail_radius_m)

        log_module(self._rec, lo, hi, self.params.table_z_m)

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
            t_ns = to_ns(t_s, "add_body")
            n_robots = sum(b.kind == "robot" for b in self._bodies.values())
            rgba = _colour(kind, colour, n_robots)
            path = f"world/{BODY_KINDS[kind]}/{body_id}"

            rotors = vehicle.rotors if vehicle is not None else ()
            basis = _rotor_basis(vehicle, self.params.thrust_arrow_m_per_n)
            do_trail = kind != "dock" if trail is None else bool(trail)
            body = Body(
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
                look = BodyLook(body_id, kind, path, rgba)  # type: ignore[arg-type]
                log_geometry(
                    self._rec, self.params, look, vehicle, radius_m, height_m, half_sizes_m
                )
            finally:
                self._rec.reset_time()
            self._bodies[body_id] = body
            self._by_index.append(body)
            self._last_ids = ()  # id -> index cache is stale
            if rotors:
                self._plot.series_for(
                    body_id, "rotor_u", len(rotors), [f"u{i + 1}" for i in range(len(rotors))]
                )

    def remove_body(self, t_s: float, body_id: str) -> None:
        """The body is gone from ``t_s`` on (its pose, geometry and goal are cleared)."""
        with self._lock:
            body = self._body(body_id, "remove_body")
            t_ns = to_ns(t_s, "remove_body")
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
                self._poses.trail_t_ns = t_ns
                self._poses.send_trails(self._by_index)

    def _body(self, body_id: str, what: str) -> Body:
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
            t_ns = to_ns(t_s, "log_truth")
            ids_t = tuple(ids)
            if ids_t != self._last_ids:
                idx = np.empty(len(ids_t), np.intp)
                for i, b in enumerate(ids_t):
                    idx[i] = self._body(b, "log_truth").index
                if len(set(ids_t)) != len(ids_t):
                    raise ValueError(f"log_truth: ids repeat a body: {list(ids_t)}")
                self._last_ids, self._last_idx = ids_t, idx
            k = len(ids_t)
            pos = finite(positions_m, (k, 3), "log_truth: positions_m")
            quat = unit_quats(finite(quats_wxyz, (k, 4), "log_truth: quats_wxyz"), "quats_wxyz")
            self._poses.add(t_ns, self._last_idx, pos, quat)
            self._scene.rows += k
            self._maybe_flush(t_ns)

    def log_commands(self, t_s: float, robot_id: str, u: ArrayLike) -> None:
        """Rotor commands ``u`` (N,) of one robot: the thrust arrows and the
        ``rotor_u`` plot (``|u| <= 1`` is the robot's business, not checked)."""
        with self._lock:
            body = self._body(robot_id, "log_commands")
            t_ns = to_ns(t_s, "log_commands")
            n = len(body.rotor_basis)
            if n == 0:
                raise ValueError(f"log_commands: body {robot_id!r} has no rotors")
            cmd = finite(u, (n,), f"log_commands: u of {robot_id!r}")
            body.cmd_t_ns.append(t_ns)
            body.cmd_u.append(cmd)
            self._plot.series[(robot_id, "rotor_u")].append(t_ns, cmd)
            self._scene.rows += 1
            self._plots.rows += 1
            self._maybe_flush(t_ns)

    def log_errors(
        self, t_s: float, robot_id: str, pos_err_m: ArrayLike, att_err: ArrayLike
    ) -> None:
        """Position error (3,) in metres and attitude error ``e_R`` (3,) of one robot."""
        with self._lock:
            self._body(robot_id, "log_errors")
            t_ns = to_ns(t_s, "log_errors")
            pe = finite(pos_err_m, (3,), "log_errors: pos_err_m")
            ae = finite(att_err, (3,), "log_errors: att_err")
            self._plot.series_for(robot_id, "pos_err_m", 3).append(t_ns, pe)
            self._plot.series_for(robot_id, "att_err", 3).append(t_ns, ae)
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
            t_ns = to_ns(t_s, "log_series")
            v = np.atleast_1d(np.asarray(values, dtype=float))
            series = self._plot.series_for(body_id, name, v.size, names)
            v = finite(v, (series.width,), f"log_series: {name} of {body_id!r}")
            series.append(t_ns, v)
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
            t_ns = to_ns(t_s, "log_goal")
            p = finite(position_m, (3,), "log_goal: position_m")
            q = unit_quats(finite(quat_wxyz, (4,), "log_goal: quat_wxyz"), "quat_wxyz")
            self._goals.setdefault(robot_id, []).append((t_ns, p, q))
            self._scene.rows += 1
            self._maybe_flush(t_ns)

    def log_event(self, t_s: float, text: str, level: str = "INFO") -> None:
        """A line in the ``events`` text log; ``level`` one of TRACE .. CRITICAL."""
        with self._lock:
            self._check_open()
            t_ns = to_ns(t_s, "log_event")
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
            t_ns = to_ns(t_s, "log_telepresence")
            a = finite(robot_m, (3,), "log_telepresence: robot_m")
            b = finite(target_m, (3,), "log_telepresence: target_m")
            body = self._bodies.get(robot_id)
            colour = body.colour if body is not None else _KIND_COLOUR["stack"]
            text = label if label is not None else f"{task_id}: {robot_id}"
            self._lines.add(t_ns, task_id, colour, text, np.stack((a, b)))
            self._scene.rows += 1
            self._maybe_flush(t_ns)

    def clear_telepresence(self, t_s: float, task_id: str) -> None:
        """Hide the task's line from ``t_s`` on (rows buffered at or after ``t_s`` are
        dropped; if a row at or after ``t_s`` was already sent, the clear goes 1 ns
        after it, so the line does not come back). Unknown task ids are ignored."""
        with self._lock:
            self._check_open()
            t_ns = to_ns(t_s, "clear_telepresence")
            self._lines.clear(t_ns, task_id)

    # -- batching ------------------------------------------------------------

    def _maybe_flush(self, t_ns: int) -> None:
        for lane, send in ((self._scene, self._flush_scene), (self._plots, self._flush_plots)):
            if lane.due_ns is None or t_ns < lane.due_ns - 2 * lane.period_ns:
                # First sample, or time went back (a new run): restart the clock.
                lane.due_ns = t_ns + lane.period_ns
            elif t_ns >= lane.due_ns or lane.rows >= self.params.max_buffered_rows:
                self._send.new_batch()
                send()
                lane.due_ns = t_ns + lane.period_ns

    def flush(self) -> None:
        """Send everything buffered now (does not wait for the sinks)."""
        with self._lock:
            if not self._closed:
                self._flush_locked()

    def _flush_locked(self) -> None:
        self._send.new_batch()
        self._flush_scene()
        self._flush_plots()

    def _flush_plots(self) -> None:
        self._plot.flush()
        self._plots.rows = 0

    def _flush_scene(self) -> None:
        self._poses.flush(self._by_index)
        self._poses.send_commands(self._by_index)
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
                self._send.send(f"world/goals/{body_id}", t, cols)
        self._goals.clear()
        self._lines.flush()
        if self._events:
            t = np.array([e[0] for e in self._events], np.int64)
            cols = list(
                rr.TextLog.columns(
                    text=[e[1] for e in self._events], level=[e[2] for e in self._events]
                )
            )
            self._send.send("events", t, cols)
            self._events = []
        if self._poses.trails_dirty:
            self._poses.send_trails(self._by_index)
        self._scene.rows = 0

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
    def sends(self) -> int:
        """Number of send_columns calls made (a measure of batching)."""
        return self._send.sends

    @property
    def body_ids(self) -> tuple[str, ...]:
        return tuple(self._bodies)
