"""The world's coupling room: attach and detach, armed ports, coupling, uncoupling, contacts.

:class:`Couplings` works on the world's tables (:class:`sim.tables.WorldTables`)
and nothing else: it applies the decisions of the port table (:mod:`sim.ports`),
the contact episodes (:mod:`sim.contacts`) and the coupling math
(:mod:`sim.coupling`) to MuJoCo's state and returns the events. The rule and its
physics: the module docstring of :mod:`sim.world`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence

import mujoco
import numpy as np
from numpy.typing import NDArray

from cobot import so3
from cobot.state import RigidBodyState
from cobot.validators import nonneg
from sim import coupling
from sim.api import FREE_KINDS, Link, Stack, WorldEvent
from sim.graph import link_of, split_stack
from sim.tables import WorldTables

Array = NDArray[np.float64]


class Couplings:
    """Welds, links and contact episodes of one world.

    Parameters
    ----------
    tables : the world's tables (shared with the world that composes this room).
    truth : a body's true state by id (the link's relative pose at a coupling).
    """

    def __init__(self, tables: WorldTables, truth: Callable[[str], RigidBodyState]) -> None:
        self.t = tables
        self._truth = truth

    # ---------------------------------------------------------- attach/detach

    def attach(self, a: str, b: str) -> None:
        """Weld body ``b`` to body ``a`` at their current relative pose
        (:meth:`sim.api.WorldAPI.attach`)."""
        t = self.t
        ba, bb = t.body(a), t.body(b)
        if a == b:
            raise ValueError(f"cannot attach body {a!r} to itself")
        for x in (ba, bb):
            if x.kind == "crew":
                raise ValueError(f"cannot attach crew {x.body_id!r}: it follows its path")
        if ba.kind == "dock" and bb.kind == "dock":
            raise ValueError(f"cannot attach dock {a!r} to dock {b!r}: both are fixed")
        key = frozenset((a, b))
        if key in t.ph.welds:
            raise ValueError(f"bodies {a!r} and {b!r} are already attached")
        t.add_weld(a, b)
        t.recompile()

    def detach(self, a: str, b: str) -> None:
        """Undo :meth:`attach` (or a coupling, without a push); both keep their velocities."""
        t = self.t
        t.body(a)
        t.body(b)
        key = frozenset((a, b))
        if key not in t.ph.welds:
            raise ValueError(f"bodies {a!r} and {b!r} are not attached")
        t.delete_weld(key)
        t.recompile()

    def set_armed(self, robot_id: str, ports: Iterable[str]) -> None:
        """Arm exactly these ports of a robot (:meth:`sim.api.WorldAPI.set_armed`)."""
        t = self.t
        b = t.robot(robot_id)
        if isinstance(ports, str):
            raise ValueError(f"robot {robot_id!r}: ports must be a collection of names")
        wanted = frozenset(ports)
        names = {p.name for p in b.ports}
        for p in sorted(wanted, key=str):
            if p not in names:
                raise ValueError(f"robot {robot_id!r} has no port {p!r} (ports: {sorted(names)})")
        if t.armed.get(robot_id, frozenset()) != wanted:
            t.armed[robot_id] = wanted
            t.refresh_armed()

    # ------------------------------------------------------------- uncoupling

    def uncouple(
        self,
        body_id: str,
        other_id: str | None = None,
        separation_m_s: float = 0.0,
        requester: str | None = None,
    ) -> tuple[WorldEvent, ...]:
        """Release ``body_id`` from ``other_id`` (from every body coupled to it when None).

        The contract: :meth:`sim.api.WorldAPI.uncouple`.
        """
        t = self.t
        t.body(body_id)
        try:
            sep = nonneg(separation_m_s, "separation_m_s")
        except ValueError as exc:
            raise ValueError(f"uncouple {body_id!r}: {exc}") from None
        if other_id is not None:
            t.body(other_id)
            key = frozenset((body_id, other_id))
            if key not in t.links:
                raise ValueError(f"body {body_id!r} is not coupled to {other_id!r}")
            keys = [key]
        else:
            keys = sorted((k for k in t.links if body_id in k), key=lambda k: sorted(k - {body_id}))
            if not keys:
                raise ValueError(f"body {body_id!r} is not coupled to anything")
        old = t.stack_map()[body_id]
        released = [t.links[k] for k in keys]
        velocities = self._separation_velocities(old, keys, released, sep)
        for k in keys:
            t.delete_weld(k)
        t.recompile()
        for m, (v, w) in velocities.items():
            k = t.ph.row[m]
            t.ph.qvel6[k, :3] = v
            t.ph.qvel6[k, 3:] = w
        events = []
        for k, x in zip(keys, released, strict=True):
            t.contacts.released(k, t.tick)
            other = x.body_b if x.body_a == body_id else x.body_a
            ports = [x.port_a, x.port_b] if x.body_a == body_id else [x.port_b, x.port_a]
            detail: dict[str, object] = {
                "ports": ports,
                "stack_id": old.stack_id,
                "separation_m_s": sep,
                "requester": requester,
            }
            events.append(t.event("uncoupled", (body_id, other), detail))
        return tuple(events)

    def _separation_velocities(
        self,
        old: Stack,
        keys: Sequence[frozenset[str]],
        released: Sequence[Link],
        sep: float,
    ) -> dict[str, tuple[Array, Array]]:
        """Each free member's velocity and body angular velocity once the ``released``
        links of stack ``old`` open at ``sep`` m/s (:func:`sim.coupling.separation_impulses`)."""
        t = self.t
        kept = [(x.body_a, x.body_b) for k, x in t.links.items() if k not in set(keys)]
        groups, part_of_body = split_stack(old.members, kept)
        parts = [t.part(g) for g in groups]
        releases = []
        for x in released:
            pa, axis = t.port_pose(x.body_a, x.port_a)
            pb, _ = t.port_pose(x.body_b, x.port_b)
            ia, ib = part_of_body[x.body_a], part_of_body[x.body_b]
            releases.append(coupling.Release(ia, ib, (pa + pb) / 2, axis))
        impulses = coupling.separation_impulses(parts, releases, sep)
        velocities: dict[str, tuple[Array, Array]] = {}
        for i, (g, part) in enumerate(zip(groups, parts, strict=True)):
            dv, dw = coupling.impulse_response(part, i, releases, impulses)
            for m in g:
                if t.bodies[m].kind not in FREE_KINDS:
                    continue
                k = t.ph.row[m]
                c = t.ph.qpos7[k, :3]
                r = so3.quat_to_rot(t.ph.qpos7[k, 3:])
                v = t.ph.qvel6[k, :3] + dv + np.cross(dw, c - part.com_m)
                velocities[m] = (v, t.ph.qvel6[k, 3:] + r.T @ dw)
        return velocities

    # --------------------------------------------------------------- coupling

    def check_couplings(self, events: list[WorldEvent]) -> None:
        """Couple every port pair that meets the rule now (nearest pairs first)."""
        t = self.t
        if t.contacts.blocked:
            t.contacts.expire(self._ports_near)
        if t.ports.cand.size < 2:
            return
        rot = t.ph.rotations()
        for p in t.ports.proposals(t.ph.qpos7, t.ph.qvel6, rot, t.rule):
            ports = t.ports  # rebuilt by every coupling; the rows stay
            if ports.busy[p.i] or ports.busy[p.j]:
                continue
            key = frozenset((p.port_1[0], p.port_2[0]))
            if t.coupled(*key):
                continue
            if key in t.contacts.blocked:
                continue  # uncoupled or a failed contact: apart first
            if t.contacts.failed_at_impact(key):
                continue  # hit this period and failed the rule at impact
            events.append(self._couple(p.port_1, p.port_2, p.distance_m, p.angle_deg, p.speed_m_s))

    def _couple(
        self,
        port_1: tuple[str, str],
        port_2: tuple[str, str],
        distance_m: float,
        angle_deg: float,
        speed_m_s: float,
    ) -> WorldEvent:
        """Join two bodies at these ports: inelastic join, weld, link, event."""
        t = self.t
        (a, pa), (b, pb) = sorted((port_1, port_2))
        sa, sb = t.stack_map().get(a), t.stack_map().get(b)
        members = sorted({*(sa.members if sa else (a,)), *(sb.members if sb else (b,))})
        anchored = any(t.bodies[x].kind == "dock" for x in members)
        free = [x for x in members if t.bodies[x].kind in FREE_KINDS]
        rows = np.array([t.ph.row[x] for x in free], dtype=np.intp)
        q7, v6 = t.ph.qpos7[rows], t.ph.qvel6[rows]
        rot = so3.quat_to_rot(q7[:, 3:])
        masses = np.array([t.bodies[x].mass.mass_kg for x in free])
        inertia = np.array([t.bodies[x].mass.inertia for x in free])
        v, w = coupling.inelastic_join(
            masses, q7[:, :3], rot, inertia, v6[:, :3], v6[:, 3:], fixed=anchored
        )
        link = link_of((a, pa), (b, pb), self._truth(a), self._truth(b))
        t.add_weld(a, b)
        t.links[frozenset((a, b))] = link
        t.recompile()
        for x, vi, wi in zip(free, v, w, strict=True):
            k = t.ph.row[x]
            t.ph.qvel6[k, :3] = vi
            t.ph.qvel6[k, 3:] = wi
        st = t.stack_map()[a]
        detail: dict[str, object] = {
            "ports": [pa, pb],
            "stack_id": st.stack_id,
            "members": list(st.members),
            "relative_speed_m_s": speed_m_s,
            "distance_m": distance_m,
            "angle_deg": angle_deg,
            "anchored": st.anchored,
        }
        return t.event("coupled", (a, b), detail)

    def _ports_near(self, a: str, b: str) -> bool:
        """Whether some port of ``a`` is within the capture range of one of ``b``."""
        t = self.t
        return t.ports.within(a, b, t.rule.distance_m, t.ph.qpos7, t.ph.qvel6)

    # --------------------------------------------------------------- contacts

    def collect_contacts(self, m: mujoco.MjModel, d: mujoco.MjData) -> None:
        """Note the body pairs touching in this physics step (walls aside)."""
        n = d.ncon
        b1 = m.geom_bodyid[d.contact.geom1[:n]]
        b2 = m.geom_bodyid[d.contact.geom2[:n]]
        keep = (b1 > 0) & (b2 > 0) & (b1 != b2)
        if not keep.any():
            return
        t = self.t
        names = t.ph.bid_name
        pairs = set(zip(b1[keep].tolist(), b2[keep].tolist(), strict=True))
        t.contacts.touching(
            ((names[x], names[y]) for x, y in pairs), t.tick + 1, self.contact_detail
        )

    def finish_contacts(self, events: list[WorldEvent]) -> None:
        """Publish new contact episodes that did not end in a coupling."""
        t = self.t
        for a, b, detail in t.contacts.finish(t.tick, t.coupled, self.contact_detail):
            events.append(t.event("contact", (a, b), detail))

    def contact_detail(self, a: str, b: str) -> dict[str, object]:
        """Why bodies a and b touching do not couple, judged on their nearest port pair."""
        t = self.t
        blocked = frozenset((a, b)) in t.contacts.blocked
        return t.ports.contact_detail(a, b, t.ph.qpos7, t.ph.qvel6, t.rule, blocked)
