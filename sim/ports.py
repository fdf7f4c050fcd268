"""The port table: every port of the world's bodies as rows of numpy arrays.

Built by the world after every structural change (a recompile); read with the
free bodies' ``qpos`` / ``qvel`` rows it is handed. It answers where the ports
are and how they move, which port pairs may couple now (nearest first: the
world applies them), and why two touching bodies do not couple. It holds no
MuJoCo objects and changes nothing outside itself.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cobot import so3
from cobot.vehicle import Port
from sim import coupling
from sim.api import FREE_KINDS, Link

Array = NDArray[np.float64]

#: Extra reach of the coupling check's broad phase (m): it uses attitudes up to one
#: physics step old (a port 0.2 m out turning at 5 rad/s moves 2 mm in 2 ms).
BROAD_MARGIN_M = 0.01


@dataclass(frozen=True)
class PortOwner:
    """What the table needs of a body: id, kind, ports (body frame), centre of mass
    (body frame), and for a dock its fixed frame in the world."""

    body_id: str
    kind: str
    ports: tuple[Port, ...]
    com_m: Array
    frame_position_m: Array | None = None
    frame_quat_wxyz: Array | None = None


@dataclass(frozen=True)
class Proposal:
    """A port pair that meets the coupling rule now (port keys ``(body, port)``)."""

    i: int
    j: int
    port_1: tuple[str, str]
    port_2: tuple[str, str]
    distance_m: float
    angle_deg: float
    speed_m_s: float


class PortTable:
    """Every port: owner, MuJoCo row (-1: a dock's, fixed), local geometry, armed, busy.

    Parameters
    ----------
    owners : the bodies in the world's order.
    rows : free body id -> its row in ``qpos7`` / ``qvel6``.
    links : the coupled port pairs (their ports are busy).
    """

    def __init__(
        self, owners: Sequence[PortOwner], rows: Mapping[str, int], links: Iterable[Link]
    ) -> None:
        keys: list[tuple[str, str]] = []
        owner, row, local, axis, wpos, waxis, kinds = [], [], [], [], [], [], []
        for i, b in enumerate(owners):
            for p in b.ports:
                keys.append((b.body_id, p.name))
                owner.append(i)
                kinds.append(b.kind)
                pp, pa = np.asarray(p.position_m, float), np.asarray(p.axis, float)
                if b.kind in FREE_KINDS:
                    row.append(rows[b.body_id])
                    local.append(pp - b.com_m)
                    axis.append(pa)
                    wpos.append(np.zeros(3))
                    waxis.append(np.zeros(3))
                else:  # a dock: fixed in the world
                    assert b.frame_position_m is not None and b.frame_quat_wxyz is not None
                    r = so3.quat_to_rot(b.frame_quat_wxyz)
                    row.append(-1)
                    local.append(np.zeros(3))
                    axis.append(np.zeros(3))
                    wpos.append(b.frame_position_m + r @ pp)
                    waxis.append(r @ pa)
        n = len(keys)
        self.keys = keys
        self._kinds = kinds
        self.index = {k: i for i, k in enumerate(keys)}
        self._of_body: dict[str, list[int]] = {}
        for i, (bid, _) in enumerate(keys):
            self._of_body.setdefault(bid, []).append(i)
        self.owner = np.array(owner, dtype=np.intp)
        self.row = np.array(row, dtype=np.intp)
        self.local = np.array(local, dtype=float).reshape(n, 3)
        self.axis = np.array(axis, dtype=float).reshape(n, 3)
        self.wpos = np.array(wpos, dtype=float).reshape(n, 3)
        self.waxis = np.array(waxis, dtype=float).reshape(n, 3)
        self.busy = np.zeros(n, dtype=bool)
        for x in links:
            self.busy[self.index[(x.body_a, x.port_a)]] = True
            self.busy[self.index[(x.body_b, x.port_b)]] = True
        self.armed = np.zeros(n, dtype=bool)
        self.cand = np.zeros(0, dtype=np.intp)

    def of_body(self, body_id: str) -> list[int]:
        """The rows of a body's ports (empty for a body without ports)."""
        return self._of_body.get(body_id, [])

    def refresh_armed(
        self, robot_armed: Mapping[str, frozenset[str]], dock_armed: Mapping[str, bool]
    ) -> None:
        """Armed flags: a robot's as set, a dock's while armed, a payload's always."""
        armed = np.zeros(len(self.keys), dtype=bool)
        for i, ((bid, port), kind) in enumerate(zip(self.keys, self._kinds, strict=True)):
            if kind == "robot":
                armed[i] = port in robot_armed.get(bid, ())
            elif kind == "dock":
                armed[i] = dock_armed[bid]
            else:
                armed[i] = True
        self.armed = armed
        self.cand = np.flatnonzero(armed & ~self.busy)  # may couple

    def world_states(
        self, idx: NDArray[np.intp], qpos7: Array, qvel6: Array
    ) -> tuple[Array, Array, Array, Array]:
        """World position, axis, point velocity and body angular velocity of ports (each (P, 3))."""
        rows = self.row[idx]
        pos, axis = self.wpos[idx].copy(), self.waxis[idx].copy()
        vel, om = np.zeros_like(pos), np.zeros_like(pos)
        free = rows >= 0
        if free.any():
            r = rows[free]
            q7, v6 = qpos7[r], qvel6[r]
            rot = so3.quat_to_rot(q7[:, 3:]).reshape(len(r), 3, 3)
            pos[free], axis[free], vel[free], om[free] = coupling.port_states(
                q7[:, :3],
                rot,
                v6[:, :3],
                v6[:, 3:],
                self.local[idx][free],
                self.axis[idx][free],
            )
        return pos, axis, vel, om

    def proposals(
        self, qpos7: Array, qvel6: Array, xmat: Array, rule: coupling.CouplingRule
    ) -> list[Proposal]:
        """The armed free port pairs of different bodies that meet the rule now,
        nearest first (ties by port keys).

        ``xmat``: (B, 9) or (B, 3, 3) attitudes of the free bodies at the last
        physics step (the broad phase: at most one step old, well under
        :data:`BROAD_MARGIN_M`); the exact states of the few near ones follow.
        """
        cand = self.cand
        if cand.size < 2:
            return []
        rows = self.row[cand]
        free = rows >= 0
        rough = self.wpos[cand]
        rot = xmat.reshape(-1, 3, 3)[rows[free]]
        local = self.local[cand[free]]
        rough[free] = qpos7[rows[free], :3] + np.einsum("pij,pj->pi", rot, local)
        near = coupling.near_pairs(rough, rule.distance_m + BROAD_MARGIN_M)
        if not len(near):
            return []
        cand = cand[np.unique(near)]
        pos, axis, vel, om = self.world_states(cand, qpos7, qvel6)
        pairs = coupling.near_pairs(pos, rule.distance_m)
        if not len(pairs):
            return []
        bi, bj = self.owner[cand[pairs[:, 0]]], self.owner[cand[pairs[:, 1]]]
        static = self.row[cand[pairs[:, 0]]] < 0
        static &= self.row[cand[pairs[:, 1]]] < 0
        pairs = pairs[(bi != bj) & ~static]
        if not len(pairs):
            return []
        metrics = coupling.pair_metrics(pos, axis, vel, om, pairs)
        ok = np.flatnonzero(coupling.rule_holds(rule, metrics))
        keys = self.keys
        order = sorted(
            ok.tolist(),
            key=lambda k: (
                float(metrics.distance_m[k]),
                keys[cand[pairs[k, 0]]],
                keys[cand[pairs[k, 1]]],
            ),
        )
        out = []
        for k in order:
            i, j = int(cand[pairs[k, 0]]), int(cand[pairs[k, 1]])
            out.append(
                Proposal(
                    i,
                    j,
                    keys[i],
                    keys[j],
                    float(metrics.distance_m[k]),
                    float(metrics.angle_deg[k]),
                    float(metrics.speed_m_s[k]),
                )
            )
        return out

    def within(self, a: str, b: str, distance_m: float, qpos7: Array, qvel6: Array) -> bool:
        """Whether some port of ``a`` is within ``distance_m`` of some port of ``b``
        (False when either has no port)."""
        ia, ib = self.of_body(a), self.of_body(b)
        if not ia or not ib:
            return False
        pos, _, _, _ = self.world_states(np.array(ia + ib, dtype=np.intp), qpos7, qvel6)
        gap = np.linalg.norm(pos[: len(ia), None] - pos[None, len(ia) :], axis=2)
        return bool(gap.min() <= distance_m)

    def contact_detail(
        self,
        a: str,
        b: str,
        qpos7: Array,
        qvel6: Array,
        rule: coupling.CouplingRule,
        blocked: bool,
    ) -> dict[str, object]:
        """Why bodies a and b touching do not couple, judged on their nearest port pair
        (``reason == ""``: they would). ``blocked``: the pair has not parted since a
        failed contact or an uncoupling."""
        ia, ib = self.of_body(a), self.of_body(b)
        if not ia or not ib:
            return {"reason": "no_port"}
        idx = np.array(ia + ib, dtype=np.intp)
        pos, axis, vel, om = self.world_states(idx, qpos7, qvel6)
        pairs = np.array([(i, len(ia) + j) for i in range(len(ia)) for j in range(len(ib))])
        m = coupling.pair_metrics(pos, axis, vel, om, pairs)
        k = int(np.argmin(m.distance_m))
        pi, pj = int(idx[pairs[k, 0]]), int(idx[pairs[k, 1]])
        if self.busy[pi] or self.busy[pj]:
            reason = "port_busy"
        elif not (self.armed[pi] and self.armed[pj]):
            reason = "unarmed"
        else:
            reason = coupling.rule_failure(rule, m, k)
            if reason == "" and blocked:
                reason = "blocked"  # fine now, but not apart since a failed contact
        return {
            "reason": reason,
            "ports": [self.keys[pi][1], self.keys[pj][1]],
            "distance_m": float(m.distance_m[k]),
            "angle_deg": float(m.angle_deg[k]),
            "relative_speed_m_s": float(m.speed_m_s[k]),
            "relative_omega_rad_s": float(m.omega_rad_s[k]),
        }
