"""What a body looks like in the recording, and the module around it.

Body geometry (envelope, rotors, ports, camera and screen) is logged by
:func:`log_geometry` on ``sim_time`` at the time the body was added (the caller
sets the time), so removing the body can clear it; the module's walls and the
planar testbed's table are static (:func:`log_module`).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import rerun as rr
from numpy.typing import ArrayLike, NDArray

from cobot.so3 import rot_to_quat
from cobot.vehicle import Vehicle
from observer.columns import finite, to_rerun_quat
from observer.settings import RecorderParams

Array = NDArray[np.float64]
log = logging.getLogger("cobot.recorder")

_SPIN_COLOUR = {1: (255, 140, 0, 255), -1: (0, 160, 255, 255)}


@dataclass(frozen=True)
class BodyLook:
    """Who a body is in the recording: its id, kind, entity path and colour (RGBA)."""

    body_id: str
    kind: str
    path: str
    colour: tuple[int, int, int, int]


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


def log_module(rec: rr.RecordingStream, lo: Array, hi: Array, table_z_m: float | None) -> None:
    """The view coordinates, the module's walls (box ``lo``..``hi``, m) and, for the
    planar testbed, the table at ``table_z_m`` (all static)."""
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log(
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
    if table_z_m is not None:  # the planar testbed's table, 2 cm thick
        z = float(table_z_m)
        rec.log(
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


def log_geometry(
    rec: rr.RecordingStream,
    params: RecorderParams,
    body: BodyLook,
    vehicle: Vehicle | None,
    radius_m: float | None,
    height_m: float | None,
    half_sizes_m: ArrayLike | None,
) -> None:
    """A body's envelope, body axes, rotor arrows (their fixed part), ports and, for
    a robot, camera and screen, at the recording's current time; everything is
    checked before anything is logged (nothing half-logged on bad input)."""
    p = body.path
    hs: Array | None = None
    r = h = None
    if half_sizes_m is not None:
        hs = finite(half_sizes_m, (3,), "half_sizes_m")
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
    rec.log(p, rr.TransformAxes3D(params.body_axis_length_m))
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
        _log_camera_and_screen(rec, params, body, vehicle, r, h, hs)


def _log_camera_and_screen(
    rec: rr.RecordingStream,
    prm: RecorderParams,
    body: BodyLook,
    vehicle: Vehicle,
    radius_m: float | None,
    height_m: float | None,
    half_sizes_m: Array | None,
) -> None:
    """The camera frustum and the screen arrow, both starting on the hull."""
    p = body.path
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
