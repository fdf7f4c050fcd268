"""Where a recording goes and how it is drawn: :class:`RerunSink`, :class:`RecorderParams`
(of :class:`observer.recorder.FleetRecorder`, which re-exports both)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np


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
