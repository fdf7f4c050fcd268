"""The coupling graph: which bodies form stacks, given the links between their ports.

Pure: the world hands in its bodies' kinds and links; a stack is a connected
component of two or more bodies (``stack-<smallest id>``), anchored when a dock
is in it, with each member's pose in the frame of ``members[0]`` composed from
the links' poses at coupling (:func:`sim.coupling.member_poses`).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from cobot import so3
from cobot.state import RigidBodyState
from sim import coupling
from sim.api import Link, Stack


def _link_order(x: Link) -> tuple[str, str]:
    return (x.body_a, x.body_b)


def link_of(
    port_a: tuple[str, str], port_b: tuple[str, str], a: RigidBodyState, b: RigidBodyState
) -> Link:
    """The link of two ports ``(body, port)`` (``body_a < body_b``), from the bodies'
    states now: ``b``'s body frame in ``a``'s, which the weld then holds."""
    rel_pos = a.rotation.T @ (b.position_m - a.position_m)
    rel_q = so3.quat_mul(a.quat_wxyz * np.array([1.0, -1.0, -1.0, -1.0]), b.quat_wxyz)
    rel_q = rel_q / np.linalg.norm(rel_q)
    pos, quat = tuple(map(float, rel_pos)), tuple(map(float, rel_q))
    return Link(*port_a, *port_b, pos, quat)  # type: ignore[arg-type]


def stack_map(kind_of: Mapping[str, str], links: Iterable[Link]) -> dict[str, Stack]:
    """Body id -> its stack, for every coupled body (``kind_of``: every body, in order)."""
    links = list(links)
    edges = [(x.body_a, x.body_b) for x in links]
    out: dict[str, Stack] = {}
    for members in coupling.components(kind_of, edges):
        ms = set(members)
        own = tuple(sorted((x for x in links if x.body_a in ms), key=_link_order))
        pos, quat = coupling.member_poses(
            members, [(x.body_a, x.body_b, x.position_m, x.quat_wxyz) for x in own]
        )
        kinds = tuple(kind_of[x] for x in members)
        st = Stack(coupling.stack_id(members), members, kinds, pos, quat, own, "dock" in kinds)
        for x in members:
            out[x] = st
    return out


def split_stack(
    members: Sequence[str], kept: Iterable[tuple[str, str]]
) -> tuple[list[tuple[str, ...]], dict[str, int]]:
    """The parts a stack of ``members`` falls into when only the ``kept`` links stay:
    the groups (connected, then the loose members one by one) and each member's group."""
    groups = coupling.components(members, [e for e in kept if e[0] in members])
    part_of_body = {m: i for i, g in enumerate(groups) for m in g}
    for m in members:
        if m not in part_of_body:
            part_of_body[m] = len(groups)
            groups.append((m,))
    return groups, part_of_body
