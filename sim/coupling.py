"""Docking ports and coupling: geometry, the coupling rule, momentum at a join or a
separation, and the coupling graph. Pure numpy, no MuJoCo.

The coupling rule (docs/ARCHITECTURE.md, "World"): two armed, free ports of two
bodies that are not in the same stack couple when the port points are within
``distance_m``, their outward axes are opposed within ``angle_deg`` (the angle
between ``axis_a`` and ``-axis_b``), the port points' relative speed is at most
``speed_m_s`` and the bodies' relative angular speed at most ``omega_rad_s``.

A join is a perfectly inelastic collision of rigid parts (:func:`inelastic_join`):
every body of the new stack takes the one rigid motion that has the parts' total
linear momentum and angular momentum about the joint centre of mass. A separation
(:func:`separation_impulses`) applies, at each released link, equal and opposite
impulses along the link axis through the link point, sized so that the two sides'
port points move apart along the axis at the requested speed; collinear equal and
opposite impulses conserve linear and angular momentum.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cobot import so3

Array = NDArray[np.float64]
IntArray = NDArray[np.intp]

#: A generic direction for the sweep of :func:`near_pairs`: not along any axis or
#: diagonal, so bodies on a grid do not all project to a few values.
_SWEEP_DIR = np.array([0.8090169943749475, 0.5, 0.30901699437494745])
_SWEEP_DIR = _SWEEP_DIR / np.linalg.norm(_SWEEP_DIR)

#: Contact reasons, in the order they are checked (the first that applies is named):
#: misalignment before distance, since a tilted body touches with its port still away;
#: ``blocked``: the rule holds but the pair has not been apart since a failed contact
#: or an uncoupling; ``not_coupled``: the rule held at impact but not after the period.
REASONS = (
    "no_port",
    "port_busy",
    "unarmed",
    "misaligned",
    "too_fast",
    "spinning",
    "too_far",
    "blocked",
    "not_coupled",
)


@dataclass(frozen=True)
class CouplingRule:
    """The thresholds of the coupling rule (see the module docstring)."""

    distance_m: float = 0.03
    angle_deg: float = 6.0
    speed_m_s: float = 0.15
    omega_rad_s: float = 0.3


def port_states(
    com_m: Array,
    rotation: Array,
    velocity_m_s: Array,
    omega_body_rad_s: Array,
    local_m: Array,
    local_axis: Array,
) -> tuple[Array, Array, Array, Array]:
    """World pose and motion of P ports on their bodies.

    Parameters
    ----------
    com_m : (P, 3) centre of mass of each port's body (world, m).
    rotation : (P, 3, 3) body-to-world rotation of each port's body.
    velocity_m_s : (P, 3) centre-of-mass velocity (world, m/s).
    omega_body_rad_s : (P, 3) angular velocity (body frame, rad/s).
    local_m : (P, 3) port point relative to the centre of mass, body frame (m).
    local_axis : (P, 3) outward unit axis, body frame.

    Returns
    -------
    position (P, 3) m, axis (P, 3), velocity of the port point (P, 3) m/s and the
    body's angular velocity (P, 3) rad/s, all in the world frame.
    """
    r = np.einsum("pij,pj->pi", rotation, local_m)
    axis = np.einsum("pij,pj->pi", rotation, local_axis)
    omega = np.einsum("pij,pj->pi", rotation, omega_body_rad_s)
    return com_m + r, axis, velocity_m_s + np.cross(omega, r), omega


def near_pairs(position_m: Array, radius_m: float) -> IntArray:
    """Index pairs ``(i, j)``, ``i < j``, of points at most ``radius_m`` apart, (K, 2).

    Sweep and prune along one generic direction (sort once, ``searchsorted`` for
    the window), then the exact distance: about O(P log P) when points are spread,
    O(P^2) only when they all crowd within ``radius_m`` along the sweep.
    """
    p = np.asarray(position_m, dtype=float)
    n = p.shape[0]
    if n < 2:
        return np.zeros((0, 2), dtype=np.intp)
    s = p @ _SWEEP_DIR
    order = np.argsort(s, kind="stable")
    ss = s[order]
    hi = np.searchsorted(ss, ss + radius_m, side="right")
    counts = hi - np.arange(n) - 1
    total = int(counts.sum())
    if total == 0:
        return np.zeros((0, 2), dtype=np.intp)
    first = np.repeat(np.arange(n), counts)
    # second index: first + 1, first + 2, ... within each window
    starts = np.cumsum(counts) - counts
    second = first + 1 + (np.arange(total) - np.repeat(starts, counts))
    a, b = order[first], order[second]
    diff = p[a] - p[b]
    keep = np.einsum("ki,ki->k", diff, diff) <= radius_m * radius_m
    if not keep.any():  # the common case: points near along the sweep only
        return np.zeros((0, 2), dtype=np.intp)
    a, b = a[keep], b[keep]
    pairs = np.stack([np.minimum(a, b), np.maximum(a, b)], axis=1)
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]


@dataclass(frozen=True)
class PairMetrics:
    """The coupling rule's quantities for K port pairs (each (K,))."""

    distance_m: Array
    angle_deg: Array
    speed_m_s: Array
    omega_rad_s: Array


def pair_metrics(
    position_m: Array, axis: Array, velocity_m_s: Array, omega_rad_s: Array, pairs: IntArray
) -> PairMetrics:
    """Distance, axis opposition angle, relative port speed, relative angular speed.

    Inputs are the world-frame outputs of :func:`port_states`; ``pairs`` (K, 2).
    """
    i, j = pairs[:, 0], pairs[:, 1]
    dist = np.linalg.norm(position_m[i] - position_m[j], axis=1)
    cos = np.clip(-np.einsum("ki,ki->k", axis[i], axis[j]), -1.0, 1.0)
    angle = np.degrees(np.arccos(cos))
    speed = np.linalg.norm(velocity_m_s[i] - velocity_m_s[j], axis=1)
    omega = np.linalg.norm(omega_rad_s[i] - omega_rad_s[j], axis=1)
    return PairMetrics(dist, angle, speed, omega)


def rule_failure(rule: CouplingRule, m: PairMetrics, k: int) -> str:
    """Why pair ``k`` does not couple by geometry and motion ("" if it does):
    ``misaligned``, ``too_fast``, ``spinning`` or ``too_far`` (the first that applies,
    in the order of :data:`REASONS`)."""
    if m.angle_deg[k] > rule.angle_deg:
        return "misaligned"
    if m.speed_m_s[k] > rule.speed_m_s:
        return "too_fast"
    if m.omega_rad_s[k] > rule.omega_rad_s:
        return "spinning"
    if m.distance_m[k] > rule.distance_m:
        return "too_far"
    return ""


def rule_holds(rule: CouplingRule, m: PairMetrics) -> NDArray[np.bool_]:
    """(K,) True where the pair meets every threshold."""
    return (
        (m.distance_m <= rule.distance_m)
        & (m.angle_deg <= rule.angle_deg)
        & (m.speed_m_s <= rule.speed_m_s)
        & (m.omega_rad_s <= rule.omega_rad_s)
    )


# ---------------------------------------------------------------------------
# Rigid parts: joins and separations
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Part:
    """A rigid part in the world frame: total mass (kg), centre of mass (3,) m,
    inertia (3, 3) about it (kg m^2). ``fixed`` parts (anchored to a dock) do not move."""

    mass_kg: float
    com_m: Array
    inertia: Array
    fixed: bool = False


def part_of(
    mass_kg: Array, com_m: Array, rotation: Array, inertia_body: Array, fixed: bool = False
) -> Part:
    """The rigid part made of B bodies.

    Parameters
    ----------
    mass_kg : (B,) masses.
    com_m : (B, 3) centres of mass (world).
    rotation : (B, 3, 3) body-to-world rotations.
    inertia_body : (B, 3, 3) inertia about each centre of mass, body axes.
    fixed : the part is anchored (its motion is not changed by impulses).
    """
    m = np.asarray(mass_kg, dtype=float)
    total = float(m.sum())
    c = (m[:, None] * com_m).sum(axis=0) / total
    r = com_m - c
    inertia = np.einsum("bij,bjk,blk->il", rotation, inertia_body, rotation)
    inertia = inertia + np.einsum("b,bij->ij", m, _parallel_axis(r))
    return Part(total, c, inertia, fixed)


def _parallel_axis(r: Array) -> Array:
    """(B, 3, 3) ``|r|^2 I - r r^T`` per row of r (B, 3)."""
    return np.einsum("bi,bi->b", r, r)[:, None, None] * np.eye(3) - r[:, :, None] * r[:, None, :]


def inelastic_join(
    mass_kg: Array,
    com_m: Array,
    rotation: Array,
    inertia_body: Array,
    velocity_m_s: Array,
    omega_body_rad_s: Array,
    fixed: bool = False,
) -> tuple[Array, Array]:
    """The common rigid motion of B bodies after they lock together.

    Linear momentum ``P = sum m v`` and angular momentum about the joint centre of
    mass ``L = sum (c_i - c) x m_i v_i + R_i J_i w_i`` are kept: the new motion is
    ``V = P / M``, ``omega = I^-1 L`` and each body moves with it. ``fixed``: the
    bodies join something anchored: they stop.

    Returns
    -------
    velocities (B, 3) world m/s and angular velocities (B, 3) body frame rad/s.
    """
    b = len(mass_kg)
    if fixed:
        return np.zeros((b, 3)), np.zeros((b, 3))
    m = np.asarray(mass_kg, dtype=float)
    part = part_of(m, com_m, rotation, inertia_body)
    r = com_m - part.com_m
    p = (m[:, None] * velocity_m_s).sum(axis=0)
    spin = np.einsum("bij,bjk,bk->bi", rotation, inertia_body, omega_body_rad_s)
    ang = (np.cross(r, m[:, None] * velocity_m_s) + spin).sum(axis=0)
    v_c = p / part.mass_kg
    omega = np.linalg.solve(part.inertia, ang)
    v = v_c + np.cross(omega, r)
    w_body = np.einsum("bji,j->bi", rotation, omega)
    return v, w_body


@dataclass(frozen=True)
class Release:
    """One released link: impulse ``+J n`` on part ``part_b`` and ``-J n`` on
    ``part_a``, both through ``point_m``; ``n`` (unit, world) points from a to b."""

    part_a: int
    part_b: int
    point_m: Array
    axis: Array


def separation_impulses(
    parts: Sequence[Part], releases: Sequence[Release], speed_m_s: float
) -> Array:
    """Impulse magnitudes (K,) N s that make every released link open at ``speed_m_s``.

    For link ``k`` the relative velocity of the two sides at ``point_k`` along
    ``n_k`` changes by ``sum_j G_kj J_j`` with the Delassus operator
    ``G_kj = sum_P s_kP s_jP (n_k . n_j / M_P + (r_kP x n_k) . I_P^-1 (r_jP x n_j))``
    (``s = +1`` on side b, ``-1`` on side a, fixed parts contribute nothing); the
    impulses solve ``G J = speed``. A link between two fixed parts gets none.
    """
    k = len(releases)
    g = np.zeros((k, k))
    inv = [_inverse(p) for p in parts]
    for a in range(k):
        for b in range(k):
            ra, rb = releases[a], releases[b]
            for pi in {ra.part_a, ra.part_b} & {rb.part_a, rb.part_b}:
                inv_m, inv_i = inv[pi]
                sa = 1.0 if ra.part_b == pi else -1.0
                sb = 1.0 if rb.part_b == pi else -1.0
                c = parts[pi].com_m
                ta = np.cross(ra.point_m - c, ra.axis)
                tb = np.cross(rb.point_m - c, rb.axis)
                g[a, b] += sa * sb * (inv_m * ra.axis @ rb.axis + ta @ inv_i @ tb)
    target = np.full(k, float(speed_m_s))
    j, *_ = np.linalg.lstsq(g, target, rcond=None)
    return j


def impulse_response(
    part: Part, index: int, releases: Sequence[Release], impulses: Array
) -> tuple[Array, Array]:
    """Change of part ``index``'s centre-of-mass velocity (3,) and angular velocity
    (3,) (world) under the released links' impulses (zero for a fixed part)."""
    inv_m, inv_i = _inverse(part)
    dp = np.zeros(3)
    dl = np.zeros(3)
    for rel, jm in zip(releases, impulses, strict=True):
        s = 1.0 if rel.part_b == index else -1.0 if rel.part_a == index else 0.0
        if s:
            f = s * jm * rel.axis
            dp += f
            dl += np.cross(rel.point_m - part.com_m, f)
    return inv_m * dp, inv_i @ dl


def _inverse(part: Part) -> tuple[float, Array]:
    if part.fixed:
        return 0.0, np.zeros((3, 3))
    return 1.0 / part.mass_kg, np.linalg.inv(part.inertia)


# ---------------------------------------------------------------------------
# The coupling graph
# ---------------------------------------------------------------------------


def components(nodes: Iterable[str], edges: Iterable[tuple[str, str]]) -> list[tuple[str, ...]]:
    """Connected components (each sorted) of at least two nodes, sorted by first id."""
    adj: dict[str, set[str]] = {n: set() for n in nodes}
    for a, b in edges:
        adj.setdefault(a, set()).add(b)
        adj.setdefault(b, set()).add(a)
    seen: set[str] = set()
    out: list[tuple[str, ...]] = []
    for n in sorted(adj):
        if n in seen or not adj[n]:
            continue
        stack, comp = [n], []
        seen.add(n)
        while stack:
            x = stack.pop()
            comp.append(x)
            for y in adj[x]:
                if y not in seen:
                    seen.add(y)
                    stack.append(y)
        out.append(tuple(sorted(comp)))
    return out


def stack_id(members: Sequence[str]) -> str:
    """The id of a stack: ``stack-`` and its smallest member id."""
    return f"stack-{min(members)}"


def depths(root: str, adjacency: Mapping[str, Iterable[str]]) -> dict[str, int]:
    """Graph distance from ``root`` to every node reachable from it (breadth first)."""
    out = {root: 0}
    frontier = [root]
    while frontier:
        nxt: list[str] = []
        for x in sorted(frontier):
            for y in sorted(adjacency.get(x, ())):
                if y not in out:
                    out[y] = out[x] + 1
                    nxt.append(y)
        frontier = nxt
    return out


def axis_quat(axis: Sequence[float]) -> Array:
    """The quaternion (w, x, y, z) of the smallest rotation taking +z to ``axis`` (unit).

    For ``axis = -z`` the half turn about +x.
    """
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    c = float(a[2])
    if c < -1.0 + 1e-12:
        return np.array([0.0, 1.0, 0.0, 0.0])
    v = np.cross([0.0, 0.0, 1.0], a)  # sin(theta) * rotation axis
    w = math.sqrt((1.0 + c) / 2.0)
    q = np.array([w, *(v / (2.0 * w))])
    return q / np.linalg.norm(q)


def member_poses(
    members: Sequence[str],
    links: Sequence[tuple[str, str, Sequence[float], Sequence[float]]],
) -> tuple[Array, Array]:
    """Each member's body frame in the body frame of ``members[0]``.

    Parameters
    ----------
    members : the bodies of one tree of links.
    links : ``(a, b, position_m, quat_wxyz)``: b's frame in a's frame.

    Returns
    -------
    positions (N, 3) m and quaternions (N, 4) ``(w, x, y, z)``, composed along the
    tree from ``members[0]`` (row 0 is the identity).
    """
    index = {m: i for i, m in enumerate(members)}
    pos = np.zeros((len(members), 3))
    rot = np.zeros((len(members), 3, 3))
    rot[0] = np.eye(3)
    adj: dict[str, list[tuple[int, bool]]] = {m: [] for m in members}
    for k, (a, b, _, _) in enumerate(links):
        adj[a].append((k, True))
        adj[b].append((k, False))
    done = {members[0]}
    frontier = [members[0]]
    while frontier:
        nxt = []
        for u in frontier:
            iu = index[u]
            for k, forward in adj[u]:
                a, b, p_rel, q_rel = links[k]
                v = b if forward else a
                if v in done:
                    continue
                r_rel = so3.quat_to_rot(q_rel)
                iv = index[v]
                if forward:  # known a, find b: p_b = p_a + R_a p_rel, R_b = R_a R_rel
                    rot[iv] = rot[iu] @ r_rel
                    pos[iv] = pos[iu] + rot[iu] @ np.asarray(p_rel, dtype=float)
                else:  # known b, find a
                    rot[iv] = rot[iu] @ r_rel.T
                    pos[iv] = pos[iu] - rot[iv] @ np.asarray(p_rel, dtype=float)
                done.add(v)
                nxt.append(v)
        frontier = nxt
    quat = np.array([so3.rot_to_quat(r) for r in rot])
    quat[0] = (1.0, 0.0, 0.0, 0.0)
    return pos, quat
