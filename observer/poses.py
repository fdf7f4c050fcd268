"""The recorder's poses: every body's ground-truth pose, thrust arrows and trail.

:class:`Poses` buffers the truth samples of all bodies (one array per instant)
and sends each body's as one translation/quaternion column batch, built straight
from numpy; the first sample of every trail period goes into the body's trail,
and all trails go as one row of line strips.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import rerun as rr
from numpy.typing import NDArray

from observer.columns import (
    D_QUATERNION,
    D_TRANSLATION,
    D_VECTORS,
    QUAT_TYPE,
    VEC3_TYPE,
    Sender,
    column,
    fixed_lists,
    to_rerun_quat,
)

Array = NDArray[np.float64]


@dataclass
class Body:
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


class Poses:
    """The buffered truth samples and the trails of one recording.

    Parameters
    ----------
    sender : the recording's sender.
    trail_period_ns : one trail point per body per this period (ns).
    trail_radius_m : the trails' line radius (m).
    """

    def __init__(self, sender: Sender, trail_period_ns: int, trail_radius_m: float) -> None:
        self._sender = sender
        self._trail_period_ns = trail_period_ns
        self._trail_radius_m = trail_radius_m
        self._t_ns: list[int] = []
        self._idx: list[NDArray[np.intp]] = []
        self._pos: list[Array] = []
        self._quat: list[Array] = []
        self.trail_t_ns = -(2**62)  # time of the newest trail point not yet sent
        self.trails_dirty = False

    def add(self, t_ns: int, idx: NDArray[np.intp], pos: Array, quat: Array) -> None:
        """The poses of the bodies ``idx`` (K,) at ``t_ns``: positions (K, 3) m and unit
        quaternions (K, 4) ``(w, x, y, z)``."""
        self._t_ns.append(t_ns)
        self._idx.append(idx)
        self._pos.append(pos)
        self._quat.append(quat)

    def send_commands(self, by_index: Sequence[Body | None]) -> None:
        """Send every body's buffered rotor commands as its thrust arrows."""
        for body in by_index:
            if body is not None and body.cmd_t_ns:
                u = np.array(body.cmd_u)
                rows, n = u.shape
                vec = (u[:, :, None] * body.rotor_basis[None]).reshape(-1, 3)
                col = column(D_VECTORS, fixed_lists(vec, VEC3_TYPE), rows, n)
                self._sender.send(f"{body.path}/rotors", np.array(body.cmd_t_ns, np.int64), [col])
                body.cmd_t_ns, body.cmd_u = [], []

    def flush(self, by_index: Sequence[Body | None]) -> None:
        """Send the buffered poses, one column batch per body, and extend the trails
        (``by_index``: the bodies by index, None where removed)."""
        if not self._t_ns:
            return
        counts = [len(i) for i in self._idx]
        t_ns = np.repeat(np.array(self._t_ns, np.int64), counts)
        idx = np.concatenate(self._idx)
        pos = np.concatenate(self._pos)
        quat = np.concatenate(self._quat)
        self._t_ns, self._idx, self._pos, self._quat = [], [], [], []
        # Group rows by body, keeping each body's samples in arrival order.
        if len(idx) == 0:
            return
        order = np.argsort(idx, kind="stable")
        idx, t_ns, pos, quat = idx[order], t_ns[order], pos[order], quat[order]
        starts = np.flatnonzero(np.r_[True, idx[1:] != idx[:-1]])
        ends = np.r_[starts[1:], len(idx)]
        for a, b in zip(starts, ends, strict=True):
            body = by_index[idx[a]]
            if body is None:  # removed after these samples were buffered
                continue
            rows = b - a
            cols = [
                column(D_TRANSLATION, fixed_lists(pos[a:b], VEC3_TYPE), rows, 1),
                column(D_QUATERNION, fixed_lists(to_rerun_quat(quat[a:b]), QUAT_TYPE), rows, 1),
            ]
            self._sender.send(body.path, t_ns[a:b], cols)
            if body.trail is not None:
                self._extend_trail(body, t_ns[a:b], pos[a:b])

    def _extend_trail(self, body: Body, t_ns: NDArray[np.int64], pos: Array) -> None:
        # One point per trail period: the first sample in each new period.
        k = t_ns // self._trail_period_ns
        if k[0] < body.trail_last_k - 1:
            body.trail.clear()  # time went back: a new run
            body.trail_last_k = -(2**62)
        first = np.r_[True, k[1:] != k[:-1]] & (k > body.trail_last_k)
        if np.any(first):
            body.trail.extend(pos[first])
            body.trail_last_k = int(k[first][-1])
            self.trail_t_ns = max(self.trail_t_ns, int(t_ns[first][-1]))
            self.trails_dirty = True

    def send_trails(self, by_index: Sequence[Body | None]) -> None:
        """Send every body's trail as one row."""
        # One row holds every body's strip (one chunk per batch, not per body);
        # a row without strips hides the trails of bodies that are gone.
        bodies = [b for b in by_index if b is not None and b.trail]
        cols = rr.LineStrips3D.columns(
            strips=[np.array(b.trail) for b in bodies],
            colors=np.array([b.colour for b in bodies], np.uint8).reshape(-1, 4),
            radii=np.full(len(bodies), self._trail_radius_m),
        ).partition([len(bodies)])
        self._sender.send("world/trails", np.array([self.trail_t_ns], np.int64), list(cols))
        self.trails_dirty = False
        self.trail_t_ns = -(2**62)
