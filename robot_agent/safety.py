"""Decentralised safety filter on the commanded acceleration (pure).

Each robot runs this at 100 Hz on its own commanded acceleration, with its
neighbours' last heard positions and velocities, and needs nothing else: no
negotiation, no shared plan, no state kept between calls.

Choice: a braking-distance control barrier function
----------------------------------------------------
A robot in the module is a double integrator ``p_dot = v, v_dot = u`` with
``|u| <= a_max``. For a *gap* ``g(t)`` that must stay non-negative
(``g = |p_i - p_j| - D`` for a pair, ``g`` = distance to a wall minus the
wall margin for a wall; ``D`` and the margin include a small ``buffer_m``)
we use the braking-distance barrier of Wang, Ames & Egerstedt (2017)

    h = g_dot + sqrt(2 A g),

``h >= 0`` meaning "the gap closes no faster than it can still be stopped
with the deceleration ``A``". ``A = 2 a_b`` for a pair (both robots brake),
``A = a_b`` for a wall, with ``a_b = braking_fraction * a_max``. The filter
asks for ``h_dot >= -gain h``, which is *linear in u*:

    g_ddot >= -gain h - A g_dot / sqrt(2 A g),

and for a pair ``g_ddot = n . (u_i - u_j) + (|w|^2 - (n . w)^2) / d``
(``n`` the unit vector from ``j`` to ``i``, ``w = v_i - v_j``, ``d = |p_i -
p_j|``). Reciprocal responsibility: robot ``i`` imposes half of the
right-hand side on its own ``n . u_i`` and robot ``j`` the other half on
``-n . u_j``; when both do their half the pair constraint holds without
either knowing what the other commands. A wall is all the robot's own.

Obstacles (crew members) do not cooperate: they keep their course whatever the
robots do. Their rows are a pair row with the wall's factors: the gap is
``|p - p_o| - D_o`` (``D_o`` = robot radius + obstacle radius + clearance, per
obstacle, plus ``buffer_m``), the rate and drift use the relative velocity
``v - v_o`` with the obstacle's own velocity, and the robot brakes alone
(``A = a_b``) and takes the whole right-hand side (share 1). For an obstacle at
constant velocity that is exact (``g_ddot = n . u + drift``), and the wall's
argument below holds unchanged in the obstacle's frame: ``u = a_b n`` meets the
row on its boundary. A crew member binding a robot at low speed triggers the
tie-breaker as a neighbour does (the robot goes round a person in its way).

Why it is safe under the acceleration bound: ``{h >= 0, g >= 0}`` is forward
invariant under any ``u`` meeting the constraint, and on its boundary
``h = 0`` the robot's half reads ``n . u_i >= a_b - (w_perp^2 / d) / 2``
(the ``gain`` term vanishes there and the tangential term only helps), which
``u_i = a_b n`` meets with ``|u_i| = a_b <= a_max``. So every constraint on
its own can always be met within the bound: the barrier is a valid CBF for
the bounded double integrator, unlike a plain distance barrier, which can
ask for more braking than the vehicle has. The rest, ``a_max - a_b``, is
there to meet several constraints at once (a robot between two neighbours
needs ``a_b / cos`` of the angle between them) and to keep tracking; hence
the conservative default ``braking_fraction = 0.25``. The constraints are
closed-form, so the filter is cheap.

Why not reciprocal velocity obstacles: ORCA works on velocities, so it needs
a velocity-to-acceleration layer that loses the guarantee under bounded
acceleration, and its 3-D linear programme with fallback is no cheaper.

The QP, exactly
---------------
``min |u - u_nom|^2  s.t.  n_k . u <= c_k (unit n_k),  |u| <= a_max``.
A constraint with ``c_k >= a_max`` is implied by the ball and dropped, so
usually none or a handful remain. The problem is strictly convex; in 3-D its
optimum has at most three active planes, with or without the sphere, and for
each such active set the candidate optimum is in closed form (projection onto
an affine subspace, or the stationary points of its intersection with the
sphere). :func:`closest_feasible` first runs a primal-dual active-set
iteration in plain floats (add the most violated plane, drop one with a
negative multiplier; each step a closed-form projection) and accepts its
point only if the KKT conditions hold, which makes it the optimum; should it
not settle, it builds the candidates by number of planes, vectorised, and
returns the feasible one nearest ``u_nom``. No convergence tolerance, no
scipy call: about 25x faster than SLSQP on the same QP (tests).

If no point meets every constraint (a robot squeezed from opposite sides,
or one already inside a margin), the filter *relaxes* all constraints by the
same smallest amount ``s`` (:func:`least_violation`, again by enumeration)
and returns the acceleration closest to the nominal one among those; the
diagnostics say so. The nominal acceleration is first saturated to
``a_max`` keeping its direction (what the robot would do without the filter).

Deadlock tie-breaker
--------------------
Symmetric encounters (two robots head-on, a ring of robots swapping through
the centre) put the nominal acceleration and the constraint normals in one
line (or a symmetric cone) and the filter brakes everyone to a standstill,
forever. So when a *neighbour* constraint binds and the robot is slower than
``tie_break_speed_m_s``, its nominal acceleration is turned towards the
robot's right (``u_nom x up``, the same ``up`` for every robot, like a
traffic rule) by an angle growing linearly from 0 at that speed to
``tie_break_deg`` (90) at standstill, and the QP is solved again; the turned
solution is kept only if it needs no more relaxation than the straight one.
The turn starts while the robot is still braking (default 0.4 m/s, about a
cruise speed), so a roundabout forms before a jam does. Two robots face to
face both move to their own right and pass; a stalled ring turns into a
roundabout that carries each robot towards its goal side (the ring's cone
of safe accelerations is narrow, about 36 deg for ten robots, which is why
the turn has to approach 90 deg). Walls never trigger it, so a robot sent
beyond a wall stops there instead of sliding along it. The turn depends
only on the robot's own state: the filter stays deterministic and
stateless. Known limit: robots whose goals are closer than the safety
distance circle each other instead of stopping.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cobot.attainable import analyse
from cobot.vec3 import cross3, dot3
from cobot.vehicle import MassProperties

Array = NDArray[np.float64]

_TOL = 1e-9  # m/s^2: feasibility and sign tolerance of the QP
_GAP_FLOOR_M = 1e-4  # keeps A g_dot / sqrt(2 A g) finite at the boundary
_WALL_NAMES = ("-x", "-y", "-z", "+x", "+y", "+z")


@dataclass(frozen=True, kw_only=True)
class SafetyParams:
    """Parameters of :func:`safe_acceleration`.

    Attributes
    ----------
    safety_distance_m : smallest allowed distance between robot centres, m
    wall_margin_m : smallest allowed distance from a robot centre to a wall
        (robot radius + clearance), m
    max_acceleration_m_s2 : bound on the returned acceleration, m/s^2
    braking_fraction : share of ``max_acceleration_m_s2`` the barrier assumes
        for braking (the rest serves several constraints at once), in (0, 1]
    gain_1_s : CBF gain: ``h_dot >= -gain h``, 1/s
    buffer_m : added to the safety distance and the wall margin to absorb the
        10 ms zero-order hold and message latency, m
    tie_break_speed_m_s : a robot held by a neighbour and slower than this
        turns right, the more the slower (see the module docstring), m/s
    tie_break_deg : turn of the nominal acceleration to the right at
        standstill (0 disables the tie-breaker), degrees in [0, 180)
    up : the shared "up" of the right-hand rule (unit vector, world frame)
    """

    safety_distance_m: float
    wall_margin_m: float
    max_acceleration_m_s2: float
    braking_fraction: float = 0.25
    gain_1_s: float = 2.0
    buffer_m: float = 0.01
    tie_break_speed_m_s: float = 0.4
    tie_break_deg: float = 90.0
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)

    def __post_init__(self) -> None:
        for name in (
            "safety_distance_m",
            "max_acceleration_m_s2",
            "gain_1_s",
            "tie_break_speed_m_s",
        ):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        for name in ("wall_margin_m", "buffer_m"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        b = self.braking_fraction
        if not (isinstance(b, int | float) and 0.0 < b <= 1.0):
            raise ValueError(f"braking_fraction must be in (0, 1], got {b!r}")
        t = self.tie_break_deg
        if not (isinstance(t, int | float) and 0.0 <= t < 180.0):
            raise ValueError(f"tie_break_deg must be in [0, 180), got {t!r}")
        up = np.asarray(self.up, dtype=float)
        if up.shape != (3,) or not np.isfinite(up).all() or abs(np.linalg.norm(up) - 1) > 1e-6:
            raise ValueError(f"up must be a unit 3-vector, got {self.up!r}")

    @property
    def braking_m_s2(self) -> float:
        """The deceleration ``a_b`` each robot is assumed to brake with, m/s^2."""
        return self.braking_fraction * self.max_acceleration_m_s2


class _HasActuation(Protocol):
    mass: MassProperties
    radius_m: float

    def effectiveness(self) -> Array: ...


def params_from_vehicle(
    vehicle: _HasActuation,
    safety_distance_m: float,
    clearance_m: float = 0.05,
    margin: float = 0.75,
    **overrides: float,
) -> SafetyParams:
    """Safety parameters for a vehicle: ``a_max = margin F_max / m`` and
    ``wall_margin = radius + clearance``.

    The default margin 0.75 sits above the reference trajectories' 0.5
    (:func:`robot_agent.trajectory.limits_from_vehicle`), so the filter can
    brake harder than any reference asks, and leaves a quarter of the
    attainable wrench set (convexity: ``0.75 F_max`` with ``0.25 M_max`` in any
    directions) to the attitude loop.
    """
    if not (isinstance(margin, int | float) and 0.0 < margin <= 1.0):
        raise ValueError(f"margin must be in (0, 1], got {margin!r}")
    att = analyse(vehicle.effectiveness())
    if not att.holonomic:
        raise ValueError(f"vehicle cannot produce every wrench: {att.message}")
    return SafetyParams(
        safety_distance_m=safety_distance_m,
        wall_margin_m=vehicle.radius_m + clearance_m,
        max_acceleration_m_s2=margin * att.F_max / vehicle.mass.mass_kg,
        **overrides,
    )


@dataclass(frozen=True)
class SafetyResult:
    """What :func:`safe_acceleration` decided.

    Attributes
    ----------
    acceleration_m_s2 : (3,) the safe acceleration, ``|a| <= max_acceleration_m_s2``
    active_neighbours : indices (rows of the neighbour arrays) of binding pair constraints
    active_walls : names ("-x", "+z", ...) of binding wall constraints
    min_distance_m : smallest distance to a neighbour centre (inf with none), m
    min_wall_gap_m : smallest distance to a wall minus the wall margin (inf without a box), m
    relaxed : True if the constraints could not all be met and were relaxed
    relaxation_m_s2 : by how much each was relaxed (0 if not)
    tie_break : True if the nominal was turned right to break a deadlock
    n_constraints : constraints that could bind (after dropping those the bound implies)
    active_obstacles : indices (rows of the obstacle arrays) of binding obstacle constraints
    min_obstacle_gap_m : smallest distance to an obstacle centre minus that obstacle's
        allowed distance (inf with none), m
    """

    acceleration_m_s2: Array
    active_neighbours: tuple[int, ...]
    active_walls: tuple[str, ...]
    min_distance_m: float
    min_wall_gap_m: float
    relaxed: bool
    relaxation_m_s2: float
    tie_break: bool
    n_constraints: int
    active_obstacles: tuple[int, ...] = ()
    min_obstacle_gap_m: float = math.inf

    @property
    def active(self) -> bool:
        """True if any constraint binds (the filter changed or held the nominal)."""
        return bool(self.active_neighbours or self.active_walls or self.active_obstacles)


# ---------------------------------------------------------------------------
# The QP: closest point of {n_k . u <= c_k} ∩ {|u| <= r} to u0
# ---------------------------------------------------------------------------


@functools.lru_cache(maxsize=64)
def _subsets(m: int, k: int) -> tuple[Array, ...]:
    """Index columns of every k-subset of range(m), as k int arrays."""
    if m < k:
        return tuple(np.zeros(0, dtype=int) for _ in range(k))
    idx = np.array(list(itertools.combinations(range(m), k)), dtype=int).reshape(-1, k)
    return tuple(idx[:, j].copy() for j in range(k))


def _dot(a: Array, b: Array) -> Array:
    """Row-wise dot products of (k, 3) arrays."""
    return (a * b).sum(axis=1)


def _cross(a: Array, b: Array) -> Array:
    """Row-wise cross products of (k, 3) arrays (np.cross is ~10x slower on small arrays)."""
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=1)


def _stage(stage: int, u0: Array, nu: Array, n: Array, c: Array, r: float) -> Array:
    """Candidate optima whose active set has ``stage`` planes, with or without the
    sphere: each one's closed-form stationary points (rows of a (k, 3) array)."""
    r2 = r * r
    out: list[Array] = []
    m = len(c)
    if stage == 1:
        # Projection onto the plane; nearest and farthest points of its circle.
        out.append(u0 - (nu - c)[:, None] * n)
        rho2 = r2 - c * c
        d = u0 - nu[:, None] * n
        nd = np.sqrt(_dot(d, d))
        ok = (rho2 >= 0) & (nd > 1e-12)
        if ok.any():
            p = c[ok, None] * n[ok]
            dd = d[ok] * (np.sqrt(rho2[ok]) / nd[ok])[:, None]
            out += [p + dd, p - dd]
    elif stage == 2 and m >= 2:
        i, j = _subsets(m, 2)
        ni, nj = n[i], n[j]
        g = _dot(ni, nj)
        det = 1.0 - g * g
        ok = det > 1e-12
        if ok.any():
            ni, nj, g, det = ni[ok], nj[ok], g[ok], det[ok]
            ci, cj = c[i][ok], c[j][ok]
            # Projection onto the line n_i.u = c_i, n_j.u = c_j: 2x2 Gram solve.
            ri, rj = nu[i][ok] - ci, nu[j][ok] - cj
            li, lj = (ri - g * rj) / det, (rj - g * ri) / det
            out.append(u0 - li[:, None] * ni - lj[:, None] * nj)
            # The line's point nearest the origin, and where it meets the sphere.
            ai, aj = (ci - g * cj) / det, (cj - g * ci) / det
            p = ai[:, None] * ni + aj[:, None] * nj
            rho2 = r2 - _dot(p, p)
            s = rho2 >= 0
            if s.any():
                line = _cross(ni[s], nj[s]) * (np.sqrt(rho2[s] / det[s]))[:, None]
                out += [p[s] + line, p[s] - line]
    elif stage == 3 and m >= 3:
        i, j, k = _subsets(m, 3)
        cjk, cki, cij = _cross(n[j], n[k]), _cross(n[k], n[i]), _cross(n[i], n[j])
        vol = _dot(n[i], cjk)
        ok = np.abs(vol) > 1e-9
        if ok.any():
            pt = c[i, None] * cjk + c[j, None] * cki + c[k, None] * cij
            out.append(pt[ok] / vol[ok, None])
    return np.concatenate(out) if out else np.zeros((0, 3))


def _is_kkt(u: Array, u0: Array, n: Array, c: Array, r: float, tol: float) -> bool:
    """Whether a feasible ``u`` meets the KKT conditions (then it is the optimum)."""
    cols = n[n @ u >= c - 1e3 * tol]
    if float(u @ u) >= r * r - 1e3 * tol * r:
        cols = np.concatenate([cols, u[None, :]])
    if len(cols) == 0 or len(cols) > 3:
        d = u - u0
        return len(cols) == 0 and float(d @ d) <= tol * tol
    # u0 - u = sum of multipliers * active gradients, multipliers >= 0.
    gram = cols @ cols.T
    if abs(np.linalg.det(gram)) < 1e-12:
        return False
    coef = np.linalg.solve(gram, cols @ (u0 - u))
    resid = u0 - u - coef @ cols
    return bool((coef >= -1e3 * tol).all() and resid @ resid <= (1e3 * tol) ** 2)


_MAX_ACTIVE_SET_STEPS = 12


def _solve3(m: list[list[float]], b: list[float]) -> list[float] | None:
    """Solve a k x k system (k <= 3) by Cramer's rule; None when singular."""
    k = len(b)
    if k == 1:
        return None if abs(m[0][0]) < 1e-12 else [b[0] / m[0][0]]
    if k == 2:
        det = m[0][0] * m[1][1] - m[0][1] * m[1][0]
        if abs(det) < 1e-12:
            return None
        return [(b[0] * m[1][1] - m[0][1] * b[1]) / det, (m[0][0] * b[1] - b[0] * m[1][0]) / det]
    (a, b_, c), (d, e, f), (g, h, i) = m
    co0, co1, co2 = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * co0 + b_ * co1 + c * co2
    if abs(det) < 1e-12:
        return None
    x, y, z = b
    return [
        (x * co0 + b_ * (f * z - y * i) + c * (y * h - e * z)) / det,
        (a * (y * i - f * z) + x * co1 + c * (d * z - y * g)) / det,
        (a * (e * z - y * h) + b_ * (y * g - d * z) + x * co2) / det,
    ]


def _project_face(
    u0: list[float], ns: list[list[float]], cs: list[float], r: float
) -> tuple[list[float], list[float]] | None:
    """Projection of ``u0`` onto ``{n_k . u = c_k} ∩ ball`` (unit ``n_k``, at most
    three) and the multipliers of the planes; None if the planes are dependent or
    miss the ball. Closed form for each number of planes."""
    k = len(ns)
    x0, y0, z0 = u0
    if k == 0:
        p, lam, ua = (0.0, 0.0, 0.0), [], (x0, y0, z0)
    elif k == 1:
        (a0, a1, a2), c = ns[0], cs[0]
        s = a0 * x0 + a1 * y0 + a2 * z0 - c
        p, lam, ua = (c * a0, c * a1, c * a2), [s], (x0 - s * a0, y0 - s * a1, z0 - s * a2)
    elif k == 2:
        (a0, a1, a2), (b0, b1, b2) = ns
        c1, c2 = cs
        g = a0 * b0 + a1 * b1 + a2 * b2
        det = 1.0 - g * g
        if det < 1e-12:
            return None
        y1, y2 = (c1 - g * c2) / det, (c2 - g * c1) / det
        p = (y1 * a0 + y2 * b0, y1 * a1 + y2 * b1, y1 * a2 + y2 * b2)
        r1 = a0 * x0 + a1 * y0 + a2 * z0 - c1
        r2 = b0 * x0 + b1 * y0 + b2 * z0 - c2
        l1, l2 = (r1 - g * r2) / det, (r2 - g * r1) / det
        lam = [l1, l2]
        ua = (x0 - l1 * a0 - l2 * b0, y0 - l1 * a1 - l2 * b1, z0 - l1 * a2 - l2 * b2)
    else:
        n1, n2, n3 = ns
        k1, k2, k3 = cross3(n2, n3), cross3(n3, n1), cross3(n1, n2)
        det = dot3(n1, k1)
        if abs(det) < 1e-12:
            return None
        c1, c2, c3 = cs
        p = tuple((c1 * k1[i] + c2 * k2[i] + c3 * k3[i]) / det for i in range(3))
        d = (x0 - p[0], y0 - p[1], z0 - p[2])
        lam = [dot3(k1, d) / det, dot3(k2, d) / det, dot3(k3, d) / det]
        ua = p
    r2 = r * r
    if dot3(ua, ua) <= r2 * (1.0 + 1e-12):
        return list(ua), lam
    rho2 = r2 - dot3(p, p)
    d = (ua[0] - p[0], ua[1] - p[1], ua[2] - p[2])
    nd = math.sqrt(dot3(d, d))
    if rho2 < 0.0 or nd < 1e-15:
        return None
    s = math.sqrt(rho2) / nd
    u = [p[0] + s * d[0], p[1] + s * d[1], p[2] + s * d[2]]
    # KKT on the sphere: u0 - u = mu u + sum lam_j n_j; solve the normal equations.
    cols = [u, *ns]
    rhs = (x0 - u[0], y0 - u[1], z0 - u[2])
    coef = _solve3([[dot3(a, b) for b in cols] for a in cols], [dot3(a, rhs) for a in cols])
    if coef is None or coef[0] < -1e-9:
        return None
    return u, coef[1:]


def _active_set(u0: Array, n: Array, c: Array, r: float, tol: float) -> Array | None:
    """Primal-dual active set in plain floats (3-D is too small for numpy to pay):
    add the most violated plane, drop a plane with a negative multiplier, until the
    KKT conditions hold. None if it does not settle (the caller then enumerates)."""
    nl, cl, u0l = n.tolist(), c.tolist(), u0.tolist()
    m = len(cl)
    act: list[int] = []
    for _ in range(_MAX_ACTIVE_SET_STEPS):
        sol = _project_face(u0l, [nl[j] for j in act], [cl[j] for j in act], r)
        if sol is None:
            return None
        u, lam = sol
        if lam:
            j = min(range(len(lam)), key=lam.__getitem__)
            if lam[j] < -tol:
                del act[j]
                continue
        worst, jw = tol, -1
        for j in range(m):
            viol = dot3(nl[j], u) - cl[j]
            if viol > worst:
                worst, jw = viol, j
        if jw < 0:
            return np.array(u)
        if jw in act:
            return None
        if len(act) < 3:
            trial = _project_face(u0l, [nl[j] for j in (*act, jw)], [cl[j] for j in (*act, jw)], r)
            if trial is not None:
                act.append(jw)
                continue
        # The full face is empty or over-determined: keep the violated plane and the
        # subset of the others with valid multipliers and the largest cost (dual ascent).
        du = [u[i] - u0l[i] for i in range(3)]
        cost = dot3(du, du)
        best, best_cost = None, cost
        for size in (2, 1, 0):
            for keep in itertools.combinations(act, size):
                cand = [*keep, jw]
                sol = _project_face(u0l, [nl[j] for j in cand], [cl[j] for j in cand], r)
                if sol is None or (sol[1] and min(sol[1]) < -tol):
                    continue
                du = [sol[0][i] - u0l[i] for i in range(3)]
                if dot3(du, du) > best_cost:
                    best, best_cost = cand, dot3(du, du)
        if best is None:
            return None
        act = best
    return None


def closest_feasible(
    u0: ArrayLike, normals: ArrayLike, bounds: ArrayLike, radius: float
) -> tuple[Array, bool]:
    """Exact solution of ``min |u - u0|^2 s.t. normals @ u <= bounds, |u| <= radius``.

    The optimum's active set has at most three planes (3-D), with or without
    the sphere, and for each such set the optimum is one of its stationary
    points in closed form. Every feasible candidate costs at least the
    optimum, so the feasible candidate nearest ``u0`` over all active sets *is*
    the optimum. Candidates are built stage by stage (one plane, two, three;
    vectorised over the planes) and the search stops early as soon as the
    best feasible one so far meets the KKT conditions. Before that, a
    primal-dual active-set iteration in plain floats (add the most violated
    plane, drop one with a negative multiplier) usually lands on the KKT point
    in a few steps; it is only trusted when the KKT conditions hold.

    Parameters
    ----------
    u0 : (3,) the point to project
    normals : (m, 3) unit constraint normals
    bounds : (m,) right-hand sides
    radius : float > 0

    Returns
    -------
    (u (3,), True) at the optimum, or (u0 clipped to the ball, False) when the
    constraints are infeasible within the ball.
    """
    u0 = np.asarray(u0, dtype=float)
    n = np.asarray(normals, dtype=float).reshape(-1, 3)
    c = np.asarray(bounds, dtype=float).reshape(-1)
    tol = _TOL * max(1.0, radius)
    nu0 = math.sqrt(float(u0 @ u0))
    clip = u0 if nu0 <= radius else u0 * (radius / nu0)
    if len(c) == 0 or (n @ clip <= c + tol).all():
        # The projection onto the ball is optimal when the planes allow it.
        return clip.copy(), True
    fast = _active_set(u0, n, c, radius, tol)
    if fast is not None:
        return fast, True
    nu = n @ u0
    best, best_cost = clip, math.inf
    for stage in (1, 2, 3):
        cand = _stage(stage, u0, nu, n, c, radius)
        if len(cand):
            ok = (_dot(cand, cand) <= radius * radius + 2 * tol * radius) & (
                cand @ n.T <= c + tol
            ).all(axis=1)
            if ok.any():
                cand = cand[ok]
                diff = cand - u0
                cost = _dot(diff, diff)
                k = int(np.argmin(cost))
                if cost[k] < best_cost:
                    best, best_cost = cand[k].copy(), float(cost[k])
        if best_cost < math.inf and (stage == 3 or _is_kkt(best, u0, n, c, radius, tol)):
            return best, True
    return best, best_cost < math.inf


def least_violation(normals: ArrayLike, bounds: ArrayLike, radius: float) -> tuple[float, Array]:
    """``min over |u| <= radius of max_k (n_k . u - c_k)`` and a minimiser.

    The value is the smallest uniform relaxation ``s`` that makes
    ``n_k . u <= c_k + s`` feasible within the ball (``<= 0``: feasible as is).
    Candidates: ``-radius n_k``; the sphere point minimising two equal
    constraints; the sphere points where three are equal; the point where four
    are equal. A minimiser is always among them (the minimum of a convex
    piecewise-linear function on a ball sits at such a point).
    """
    n = np.asarray(normals, dtype=float).reshape(-1, 3)
    c = np.asarray(bounds, dtype=float).reshape(-1)
    m = len(c)
    if m == 0:
        return -math.inf, np.zeros(3)
    r2 = radius * radius
    out = [-radius * n]
    if m >= 2:
        i, j = _subsets(m, 2)
        q = n[i] - n[j]
        nq = np.sqrt(_dot(q, q))
        ok = nq > 1e-12
        q, nq, ni = q[ok], nq[ok], n[i][ok]
        qh = q / nq[:, None]
        e = (c[i][ok] - c[j][ok]) / nq
        rho2 = r2 - e * e
        t = ni - _dot(ni, qh)[:, None] * qh
        nt = np.sqrt(_dot(t, t))
        s = (rho2 >= 0) & (nt > 1e-12)
        out.append(e[s, None] * qh[s] - (np.sqrt(rho2[s]) / nt[s])[:, None] * t[s])
    if m >= 3:
        i, j, k = _subsets(m, 3)
        q1, q2 = n[i] - n[j], n[i] - n[k]
        e1, e2 = c[i] - c[j], c[i] - c[k]
        d = _cross(q1, q2)
        det = _dot(d, d)  # Gram determinant of (q1, q2)
        ok = det > 1e-12
        g11, g12, g22 = _dot(q1, q1), _dot(q1, q2), _dot(q2, q2)
        with np.errstate(divide="ignore", invalid="ignore"):
            a = (g22 * e1 - g12 * e2) / det
            b = (g11 * e2 - g12 * e1) / det
        p = a[:, None] * q1 + b[:, None] * q2
        rho2 = r2 - _dot(p, p)
        s = ok & (rho2 >= 0)
        line = d[s] * np.sqrt(rho2[s] / det[s])[:, None]
        out += [p[s] + line, p[s] - line]
    if m >= 4:
        i, j, k, l_ = _subsets(m, 4)
        q1, q2, q3 = n[i] - n[j], n[i] - n[k], n[i] - n[l_]
        e1, e2, e3 = c[i] - c[j], c[i] - c[k], c[i] - c[l_]
        c23, c31, c12 = _cross(q2, q3), _cross(q3, q1), _cross(q1, q2)
        vol = _dot(q1, c23)
        ok = np.abs(vol) > 1e-12
        u = (e1[ok, None] * c23[ok] + e2[ok, None] * c31[ok] + e3[ok, None] * c12[ok]) / vol[
            ok, None
        ]
        out.append(u[_dot(u, u) <= r2])
    pts = np.concatenate(out)
    vals = (pts @ n.T - c).max(axis=1)
    best = int(np.argmin(vals))
    return float(vals[best]), pts[best].copy()


# ---------------------------------------------------------------------------
# Barrier constraints
# ---------------------------------------------------------------------------


def _as_points(x: ArrayLike, name: str) -> Array:
    a = np.asarray(x, dtype=float)
    if a.size == 0:
        return np.zeros((0, 3))
    if a.ndim != 2 or a.shape[1] != 3 or not np.isfinite(a).all():
        raise ValueError(f"{name} must be a finite K x 3 array, got shape {a.shape}")
    return a


def _as_vec(x: ArrayLike, name: str) -> Array:
    a = np.asarray(x, dtype=float)
    if a.shape != (3,) or not np.isfinite(a).all():
        raise ValueError(f"{name} must be 3 finite numbers, got {x!r}")
    return a


def _obstacle_arrays(
    positions: ArrayLike | None, velocities: ArrayLike | None, distances: ArrayLike | None
) -> tuple[Array, Array, Array]:
    """Checked obstacle positions (K, 3), velocities (K, 3) and distances (K,)."""
    given = [x is not None for x in (positions, velocities, distances)]
    if not any(given):
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)
    if not all(given):
        raise ValueError(
            "obstacle_positions_m, obstacle_velocities_m_s and obstacle_distances_m "
            "go together: give all three or none"
        )
    op = _as_points(positions, "obstacle_positions_m")
    ov = _as_points(velocities, "obstacle_velocities_m_s")
    if op.shape != ov.shape:
        raise ValueError(
            f"obstacle_positions_m {op.shape} and obstacle_velocities_m_s {ov.shape} differ"
        )
    od = np.asarray(distances, dtype=float)
    if od.shape == (0,) or od.size == 0:
        od = np.zeros(0)
    if od.shape != (len(op),) or not np.isfinite(od).all() or (od <= 0).any():
        raise ValueError(
            f"obstacle_distances_m must be {len(op)} finite values > 0 (one per obstacle), "
            f"got {distances!r}"
        )
    return op, ov, od


def safe_acceleration(
    position_m: ArrayLike,
    velocity_m_s: ArrayLike,
    nominal_m_s2: ArrayLike,
    neighbour_positions_m: ArrayLike,
    neighbour_velocities_m_s: ArrayLike,
    box_m: ArrayLike | None,
    params: SafetyParams,
    neighbour_age_s: ArrayLike = 0.0,
    obstacle_positions_m: ArrayLike | None = None,
    obstacle_velocities_m_s: ArrayLike | None = None,
    obstacle_distances_m: ArrayLike | None = None,
) -> SafetyResult:
    """The acceleration closest to ``nominal_m_s2`` that keeps this robot safe.

    The nominal acceleration is first saturated to ``max_acceleration_m_s2``
    (direction kept: what the robot would do without the filter), then
    projected onto the barrier constraints within the bound.

    Parameters
    ----------
    position_m, velocity_m_s : (3,) own world position (m) and velocity (m/s)
    nominal_m_s2 : (3,) the commanded acceleration (e.g. from the PD position loop), m/s^2
    neighbour_positions_m, neighbour_velocities_m_s : (K, 3), K >= 0, as last heard
    box_m : (2, 3) ``[min corner, max corner]`` of the module interior (m), or None
    params : SafetyParams
    neighbour_age_s : scalar or (K,), how old each neighbour's state is (s); its
        position is carried forward by ``velocity * age``
    obstacle_positions_m, obstacle_velocities_m_s : (J, 3), J >= 0, bodies that do
        not take part (crew members): the robot alone keeps clear of each, as of a
        wall that moves at the obstacle's velocity (all three obstacle arguments or
        none)
    obstacle_distances_m : (J,) smallest allowed distance between this robot's
        centre and each obstacle's (robot radius + obstacle radius + clearance), m;
        ``buffer_m`` is added as for a pair

    Returns
    -------
    SafetyResult with ``|acceleration_m_s2| <= params.max_acceleration_m_s2``.

    Raises
    ------
    ValueError naming the argument with a bad shape or value.
    """
    p = _as_vec(position_m, "position_m")
    v = _as_vec(velocity_m_s, "velocity_m_s")
    u_nom = _as_vec(nominal_m_s2, "nominal_m_s2")
    q = _as_points(neighbour_positions_m, "neighbour_positions_m")
    qv = _as_points(neighbour_velocities_m_s, "neighbour_velocities_m_s")
    if q.shape != qv.shape:
        raise ValueError(
            f"neighbour_positions_m {q.shape} and neighbour_velocities_m_s {qv.shape} differ"
        )
    k = len(q)
    age = np.asarray(neighbour_age_s, dtype=float)
    if age.ndim > 1 or (age.ndim == 1 and age.shape != (k,)) or not np.isfinite(age).all():
        raise ValueError(f"neighbour_age_s must be a finite scalar or {k} values, got {age!r}")
    if (age < 0).any():
        raise ValueError(f"neighbour_age_s must be >= 0, got {age!r}")
    if k and age.any():
        q = q + qv * (age[:, None] if age.ndim else age)
    op, ov, od = _obstacle_arrays(
        obstacle_positions_m, obstacle_velocities_m_s, obstacle_distances_m
    )
    walls = None
    if box_m is not None:
        box = np.asarray(box_m, dtype=float)
        if box.shape != (2, 3) or not np.isfinite(box).all():
            raise ValueError(f"box_m must be a finite 2 x 3 array [min, max], got {box_m!r}")
        walls = wall_limits(box, params.wall_margin_m)
    obstacles = (op.tolist(), ov.tolist(), od.tolist()) if len(op) else None
    return safe_acceleration_floats(
        p.tolist(), v.tolist(), u_nom.tolist(), q.tolist(), qv.tolist(), walls, params, obstacles
    )


def wall_limits(box_m: Array, wall_margin_m: float) -> tuple[list[float], list[float]]:
    """The box ``[min, max]`` (2, 3) shrunk by the wall margin, as float lists (checked)."""
    lo = (box_m[0] + wall_margin_m).tolist()
    hi = (box_m[1] - wall_margin_m).tolist()
    if any(a >= b for a, b in zip(lo, hi, strict=True)):
        raise ValueError(f"box_m {box_m.tolist()} leaves no room inside the wall margin")
    return lo, hi


def safe_acceleration_floats(
    p: list[float],
    v: list[float],
    u_nom: list[float],
    q: list[list[float]],
    qv: list[list[float]],
    walls: tuple[list[float], list[float]] | None,
    params: SafetyParams,
    obstacles: tuple[list[list[float]], list[list[float]], list[float]] | None = None,
) -> SafetyResult:
    """:func:`safe_acceleration` on checked inputs in plain floats: own position,
    velocity and nominal acceleration (3 finite floats each), the neighbours'
    positions (carried forward already) and velocities (K lists of 3 finite
    floats), the box shrunk by the wall margin (:func:`wall_limits`) or None, and
    the obstacles' positions, velocities and allowed distances (J, J, J) or None.

    The barrier bounds are the same element-wise operations as the numpy form (the
    same floats); only when some constraint can bind are arrays built for the QP.
    """
    a_max = params.max_acceleration_m_s2
    a_b = params.braking_m_s2
    gain = params.gain_1_s
    buf = params.buffer_m
    k = len(q)
    # Every gap, pairs first then walls: g_ddot = -normal . u + drift (own part).
    normals: list[tuple[float, float, float]] = []
    bounds: list[float] = []
    min_dist = min_gap = math.inf
    p0, p1, p2 = p
    v0, v1, v2 = v
    if k:
        a2 = 2.0 * a_b  # a pair brakes with both robots: A = 2 a_b, own share 1/2
        sd = params.safety_distance_m + buf
        for qi, wi in zip(q, qv, strict=True):
            dist, normal, rate, drift = _sphere_gap(p, v, qi, wi)
            if dist < min_dist:
                min_dist = dist
            normals.append(normal)
            bounds.append(0.5 * (drift - _least(dist - sd, rate, a2, gain)))
    if walls is not None:
        lo, hi = walls
        gaps = (p0 - lo[0], p1 - lo[1], p2 - lo[2], hi[0] - p0, hi[1] - p1, hi[2] - p2)
        min_gap = min(gaps)
        rates = (v0, v1, v2, -v0, -v1, -v2)
        for i in range(6):
            normals.append(_WALL_NORMAL_ROWS[i])
            bounds.append(1.0 * (0.0 - _least(gaps[i] - buf, rates[i], a_b, gain)))
    first_obs = len(bounds)
    min_obs_gap = math.inf
    if obstacles is not None:
        # As a pair row, but the obstacle's velocity is its own (it does not brake):
        # the robot alone brakes (A = a_b) and takes the whole constraint (share 1).
        for oi, wi, d_o in zip(*obstacles, strict=True):
            dist, normal, rate, drift = _sphere_gap(p, v, oi, wi)
            if dist - d_o < min_obs_gap:
                min_obs_gap = dist - d_o
            normals.append(normal)
            bounds.append(1.0 * (drift - _least(dist - (d_o + buf), rate, a_b, gain)))
    keep = [i for i, c in enumerate(bounds) if c < a_max]  # c >= a_max: the bound implies it

    ux, uy, uz = u_nom
    speed_nom = math.sqrt(ux * ux + uy * uy + uz * uz)
    if speed_nom > a_max:
        f = a_max / speed_nom
        ux, uy, uz = ux * f, uy * f, uz * f
        speed_nom = a_max
    if not keep:
        # Nothing can bind (the usual case in open space): the nominal within the ball.
        nu0 = math.sqrt(ux * ux + uy * uy + uz * uz)
        if nu0 > a_max:
            f = a_max / nu0
            ux, uy, uz = ux * f, uy * f, uz * f
        return SafetyResult(
            np.array((ux, uy, uz)), (), (), min_dist, min_gap, False, 0.0, False, 0, (), min_obs_gap
        )
    keep_a = np.array(keep, dtype=int)
    n_k = np.array([normals[i] for i in keep])
    c_k = np.array([bounds[i] for i in keep])
    u_nom_a = np.array((ux, uy, uz))
    u, relax = _solve(u_nom_a, n_k, c_k, a_max)
    active = _active(u, n_k, c_k, relax)
    tie = False
    held = [i for i in keep_a[active].tolist() if i < k or i >= first_obs]
    if params.tie_break_deg > 0 and speed_nom > 1e-9 and held:
        # A neighbour (or a crew member) holds this robot: turn right, more the slower
        # it goes.
        stall = max(0.0, 1.0 - math.sqrt(v0 * v0 + v1 * v1 + v2 * v2) / params.tie_break_speed_m_s)
        if stall > 0.0:
            psi = math.radians(params.tie_break_deg * stall)
            ahead = u_nom_a / speed_nom
            lateral = _right_of(ahead, np.asarray(params.up, dtype=float))
            turned = speed_nom * (math.cos(psi) * ahead + math.sin(psi) * lateral)
            u2, relax2 = _solve(turned, n_k, c_k, a_max)
            if relax2 <= relax + _TOL:  # never trade safety for the tie-break
                u, relax, tie = u2, relax2, True
                active = _active(u, n_k, c_k, relax)
    hit = keep_a[active].tolist()
    return SafetyResult(
        u,
        tuple(i for i in hit if i < k),
        tuple(_WALL_NAMES[i - k] for i in hit if k <= i < first_obs),
        min_dist,
        min_gap,
        relax > 0.0,
        relax,
        tie,
        len(keep),
        tuple(i - first_obs for i in hit if i >= first_obs),
        min_obs_gap,
    )


def _sphere_gap(
    p: Sequence[float], v: Sequence[float], q: Sequence[float], w: Sequence[float]
) -> tuple[float, tuple[float, float, float], float, float]:
    """For own position ``p`` and velocity ``v`` and another centre ``q`` moving at
    ``w`` (3 floats each): the distance, the row's normal (towards the other, so that
    ``n . u <= c`` limits the approach), the gap's rate and the drift of its second
    derivative, ``(|w_rel|^2 - rate^2) / d`` (the part the own acceleration does not
    set)."""
    r0, r1, r2 = p[0] - q[0], p[1] - q[1], p[2] - q[2]
    dist = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
    safe_d = max(dist, 1e-9)
    if dist < 1e-9:
        n0, n1, n2 = 1.0, 0.0, 0.0  # coincident: any fixed direction
    else:
        n0, n1, n2 = r0 / safe_d, r1 / safe_d, r2 / safe_d
    w0, w1, w2 = v[0] - w[0], v[1] - w[1], v[2] - w[2]
    rate = n0 * w0 + n1 * w1 + n2 * w2
    drift = ((w0 * w0 + w1 * w1 + w2 * w2) - rate * rate) / safe_d
    return dist, (-n0, -n1, -n2), rate, drift


def _least(gap: float, rate: float, decel: float, gain: float) -> float:
    """The least ``g_ddot`` the barrier allows for a gap ``gap`` (m) closing at
    ``rate`` with braking ``decel``; the bound is ``share * (drift - least)``.

    Bounds ``c`` of the half-spaces ``n . u <= c`` for gaps ``g`` whose second
    derivative is ``-n . u + drift`` (own part only): the CBF asks ``g_ddot >=
    -gain h - A g_dot / sqrt(2 A g)`` with ``h = g_dot + sqrt(2 A g)``; the robot
    takes ``share`` of it (1/2 for a pair, 1 for a wall). A negative gap (already
    inside) gives a negative ``h``: the constraint then pushes out instead of
    merely braking.
    """
    mag = abs(gap)
    sign = 1.0 if gap > 0.0 else (-1.0 if gap < 0.0 else 0.0)
    h = rate + sign * math.sqrt(2.0 * decel * mag)
    return -gain * h - decel * rate / math.sqrt(2.0 * decel * max(mag, _GAP_FLOOR_M))


_WALL_NORMAL_ROWS: tuple[tuple[float, float, float], ...] = tuple(
    tuple(r) for r in np.concatenate([-np.eye(3), np.eye(3)]).tolist()
)


def _solve(u0: Array, n: Array, c: Array, a_max: float) -> tuple[Array, float]:
    u, ok = closest_feasible(u0, n, c, a_max)
    if ok:
        return u, 0.0
    return _relaxed(u0, n, c, a_max)


def _relaxed(u0: Array, n: Array, c: Array, a_max: float) -> tuple[Array, float]:
    s, u_star = least_violation(n, c, a_max)
    s = max(s, 0.0)
    u, ok = closest_feasible(u0, n, c + s + 10 * _TOL * max(1.0, a_max), a_max)
    return (u if ok else u_star), s


def _active(u: Array, n: Array, c: Array, relax: float) -> Array:
    if not len(c):
        return np.zeros(0, dtype=int)
    return np.flatnonzero(n @ u >= c + relax - 1e3 * _TOL)


def _right_of(direction: Array, up: Array) -> Array:
    """Unit vector to the right of ``direction`` with ``up`` overhead (fallback: world x)."""
    d0, d1, d2 = float(direction[0]), float(direction[1]), float(direction[2])
    u0, u1, u2 = float(up[0]), float(up[1]), float(up[2])
    r = (d1 * u2 - d2 * u1, d2 * u0 - d0 * u2, d0 * u1 - d1 * u0)
    nr = math.sqrt(r[0] ** 2 + r[1] ** 2 + r[2] ** 2)
    if nr < 1e-6:  # heading along "up": the right of it is taken about world x (or y)
        r = (0.0, d2, -d1) if abs(u0) < 0.9 else (-d2, 0.0, d0)
        nr = math.sqrt(r[0] ** 2 + r[1] ** 2 + r[2] ** 2)
    return np.array(r) / nr
