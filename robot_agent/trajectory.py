"""Feasible reference trajectories for ``goto`` and ``hold`` goals (pure).

A goal is never handed to the controllers as a raw step: the robot agent
plans a reference ``x_d(t), v_d(t), a_d(t)`` and ``R_d(t), omega_d(t),
omega_dot_d(t)`` that the vehicle can follow with headroom to spare, and
re-plans from the *current reference* (not the measured state) when the goal
changes, so the reference never jumps.

Translation
-----------
Minimum time under ``|a| <= a_max`` and ``|v| <= v_max`` for a 3-D double
integrator has no closed form when the start velocity is not along the line
to the goal, so the plan splits the motion into two orthogonal 1-D problems
in the plane of ``(goal - x_0, v_0)``:

* along ``e_1 = (goal - x_0) / |goal - x_0|``: from ``(0, v_0 . e_1)`` to
  ``(D, 0)``;
* along ``e_2``, the direction of the sideways part of ``v_0``: from
  ``(0, |v_perp|)`` back to ``(0, 0)``.

Each axis gets the share ``cos(theta)``, ``sin(theta)`` of both ``a_max``
and ``v_max``, so ``|a| <= a_max`` and ``|v| <= v_max`` hold exactly
(``cos^2 + sin^2 = 1``), and each axis runs its own closed-form
time-optimal 1-D profile (accelerate, coast at the speed limit, brake:
piecewise-constant acceleration). ``theta`` is found once per plan by
bisection so that the two axes finish together (minimising the later one).
Because the split is fixed for the whole move, a large sideways speed would
cripple the along-line axis; so the planner also tries "brake straight to
rest, then go straight" and keeps whichever arrives first. From rest
``theta = 0``: a straight line, and the profile *is* the minimum-time
bang-coast-bang move. Evaluation is a look-up into at most three segments
per axis: no solver runs at 100 Hz (planning, once per goal, bisects one
angle: tens of microseconds).

Attitude
--------
The same planner runs in rotation-vector space: ``R_d(t) = R_0 Exp(phi(t))``
with ``phi(0) = 0``, ``phi_dot(0) = omega_0`` and ``phi(T) =
Log(R_0^T R_goal)``. From rest ``phi`` stays on the fixed axis of
``R_0^T R_goal`` (the shortest rotation) and then ``omega_d = phi_dot``,
``omega_dot_d = phi_ddot`` exactly, bounded by the angular limits. After a
re-plan from a spinning state ``phi`` leaves that axis; then ``omega_d =
J_r(phi) phi_dot`` (right Jacobian, ``||J_r|| <= 1`` so the speed bound
still holds) and ``omega_dot_d = J_r phi_ddot + J_r_dot phi_dot``, whose
second term is a small excess over the acceleration bound of order
``|phi_dot|^2``.

Units: metres, seconds, radians; ``omega`` in the desired body frame
(:mod:`cobot.conventions`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cobot import validators
from cobot.attainable import analyse
from cobot.so3 import hat, quat_to_rot, rot_to_quat, vee
from cobot.state import Reference, RigidBodyState, _trusted_reference
from cobot.validators import vec3 as _vec3
from cobot.vec3 import M3, V3, hat3, mm3, mv3, rows3
from cobot.vehicle import MassProperties

Array = NDArray[np.float64]

_BISECTION_STEPS = 48  # theta to ~1e-14 rad: far below anything physical
_EPS_SPEED = 1e-12  # a velocity component below this is treated as zero
_EPS_DIST = 1e-12


# ---------------------------------------------------------------------------
# Limits
# ---------------------------------------------------------------------------


def _positive(name: str, value: float, allow_inf: bool) -> None:
    validators.positive(value, name, allow_inf)


@dataclass(frozen=True, kw_only=True)
class TrajectoryLimits:
    """Bounds a reference respects. Speeds may be ``math.inf`` (no limit)."""

    max_acceleration_m_s2: float
    max_speed_m_s: float = math.inf
    max_angular_acceleration_rad_s2: float
    max_angular_speed_rad_s: float = math.inf

    def __post_init__(self) -> None:
        _positive("max_acceleration_m_s2", self.max_acceleration_m_s2, False)
        _positive("max_speed_m_s", self.max_speed_m_s, True)
        _positive("max_angular_acceleration_rad_s2", self.max_angular_acceleration_rad_s2, False)
        _positive("max_angular_speed_rad_s", self.max_angular_speed_rad_s, True)

    def with_max_speed(self, max_speed_m_s: float | None) -> TrajectoryLimits:
        """These limits with a goal's optional speed cap (the lower one wins)."""
        if max_speed_m_s is None:
            return self
        _positive("max_speed_m_s", max_speed_m_s, True)
        return replace(self, max_speed_m_s=min(self.max_speed_m_s, float(max_speed_m_s)))


class _HasActuation(Protocol):
    mass: MassProperties

    def effectiveness(self) -> Array: ...


def limits_from_vehicle(
    vehicle: _HasActuation,
    margin: float = 0.5,
    max_speed_m_s: float = math.inf,
    max_angular_speed_rad_s: float = math.inf,
) -> TrajectoryLimits:
    """Reference limits from what the vehicle can do in every direction.

    ``a_max = margin F_max / m`` and ``alpha_max = margin M_max / J_max``,
    with ``F_max``, ``M_max`` from :func:`cobot.attainable.analyse` (the
    largest force / torque available in *every* direction) and ``J_max`` the
    largest principal moment of inertia.

    Why 0.5 by default: the attainable wrench set is convex (a zonotope), so
    ``(lambda F_max e_F, mu M_max e_M)`` is attainable for any directions
    whenever ``lambda + mu <= 1``. A reference using half of the force
    budget therefore always leaves half of the torque budget to the attitude
    loop at the same instant (and vice versa), and leaves the position
    feedback and the safety filter acceleration beyond ``a_max`` to correct
    errors and to brake harder than the reference ever asks.

    Parameters
    ----------
    vehicle : a :class:`cobot.vehicle.Vehicle` or :class:`cobot.vehicle.Assembly`
        anything with ``mass`` and ``effectiveness()`` (6 x N).
    margin : float in (0, 1]
    max_speed_m_s, max_angular_speed_rad_s : float, optional speed caps.

    Raises
    ------
    ValueError if the margin is out of range or the layout is not holonomic.
    """
    if not (isinstance(margin, int | float) and 0.0 < margin <= 1.0):
        raise ValueError(f"margin must be in (0, 1], got {margin!r}")
    att = analyse(vehicle.effectiveness())
    if not att.holonomic:
        raise ValueError(f"vehicle cannot produce every wrench: {att.message}")
    j_max = float(np.linalg.eigvalsh(vehicle.mass.inertia).max())
    return TrajectoryLimits(
        max_acceleration_m_s2=margin * att.F_max / vehicle.mass.mass_kg,
        max_speed_m_s=max_speed_m_s,
        max_angular_acceleration_rad_s2=margin * att.M_max / j_max,
        max_angular_speed_rad_s=max_angular_speed_rad_s,
    )


# ---------------------------------------------------------------------------
# 1-D time-optimal profile (closed form)
# ---------------------------------------------------------------------------


def _segments_1d(dist: float, v0: float, acc: float, vmax: float) -> list[tuple[float, float]]:
    """Time-optimal ``(duration, acceleration)`` segments from ``(0, v0)`` to ``(dist, 0)``.

    ``|a| <= acc``, and ``|v| <= max(vmax, |v0|)`` (an over-speed start
    brakes down to ``vmax`` first). ``acc <= 0`` with motion still needed
    gives an infinite duration.
    """
    if abs(dist) <= _EPS_DIST and abs(v0) <= _EPS_SPEED:
        return []
    if acc <= 0.0:
        return [(math.inf, 0.0)]
    # Work in the orientation where the first push is positive.
    sign = 1.0 if dist - v0 * abs(v0) / (2.0 * acc) >= 0.0 else -1.0
    d, v = sign * dist, sign * v0
    # Peak speed of the accelerate-then-brake (triangle) profile.
    vp = math.sqrt(max(acc * d + 0.5 * v * v, 0.0))
    if vp <= vmax:
        segs = [(max(vp - v, 0.0) / acc, acc), (vp / acc, -acc)]
    else:
        # Reach vmax (accelerate, or brake if over-speed), coast, brake.
        first_acc = acc if v <= vmax else -acc
        t1 = abs(vmax - v) / acc
        d1 = (vmax * vmax - v * v) / (2.0 * first_acc)
        d3 = vmax * vmax / (2.0 * acc)
        t2 = max(d - d1 - d3, 0.0) / vmax
        segs = [(t1, first_acc), (t2, 0.0), (vmax / acc, -acc)]
    return [(t, sign * a) for t, a in segs if t > 0.0]


def _duration(segs: list[tuple[float, float]]) -> float:
    return sum(t for t, _ in segs)


@dataclass(frozen=True)
class _Profile1D:
    """Piecewise-constant acceleration; state at each segment start."""

    starts_s: tuple[float, ...]
    x0: tuple[float, ...]
    v0: tuple[float, ...]
    acc: tuple[float, ...]
    duration_s: float
    end_x: float

    @staticmethod
    def build(segs: list[tuple[float, float]], v_start: float, end_x: float) -> _Profile1D:
        starts, xs, vs, accs = [], [], [], []
        t = x = 0.0
        v = v_start
        for dur, a in segs:
            starts.append(t)
            xs.append(x)
            vs.append(v)
            accs.append(a)
            x += v * dur + 0.5 * a * dur * dur
            v += a * dur
            t += dur
        return _Profile1D(tuple(starts), tuple(xs), tuple(vs), tuple(accs), t, end_x)

    def at(self, t: float) -> tuple[float, float, float]:
        if t >= self.duration_s:
            return self.end_x, 0.0, 0.0
        k = len(self.starts_s) - 1
        while self.starts_s[k] > t:
            k -= 1
        dt = max(t - self.starts_s[k], 0.0)
        a = self.acc[k]
        return self.x0[k] + self.v0[k] * dt + 0.5 * a * dt * dt, self.v0[k] + a * dt, a


# ---------------------------------------------------------------------------
# Planar (2-axis) profile in R^3: translation, and rotation vectors
# ---------------------------------------------------------------------------


def _any_perpendicular(e: Array) -> Array:
    trial = np.array([1.0, 0.0, 0.0]) if abs(e[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    p = trial - (trial @ e) * e
    return p / np.linalg.norm(p)


@dataclass(frozen=True)
class _SplitMove:
    """``x(t) = origin + e_1 s_1(t) + e_2 s_2(t)`` with two closed-form 1-D profiles."""

    origin: Array
    axis_1: Array
    axis_2: Array
    along: _Profile1D
    across: _Profile1D
    goal: Array

    @property
    def duration_s(self) -> float:
        return max(self.along.duration_s, self.across.duration_s)

    def at(self, t: float) -> tuple[Array, Array, Array]:
        x, v, a = self.at_floats(t)
        return np.array(x), np.array(v), np.array(a)

    def at_floats(self, t: float) -> tuple[V3, V3, V3]:
        """:meth:`at` as float tuples (the same operations, element by element)."""
        f = self.__dict__.get("_floats")
        if f is None:  # the frozen arrays as floats, once
            f = (
                tuple(self.origin.tolist()),
                tuple(self.axis_1.tolist()),
                tuple(self.axis_2.tolist()),
                tuple(self.goal.tolist()),
            )
            object.__setattr__(self, "_floats", f)
        o, e1, e2, g = f
        if t >= self.duration_s:
            return g, _ZERO3, _ZERO3
        x1, v1, a1 = self.along.at(t)
        x2, v2, a2 = self.across.at(t)
        return (
            (
                o[0] + x1 * e1[0] + x2 * e2[0],
                o[1] + x1 * e1[1] + x2 * e2[1],
                o[2] + x1 * e1[2] + x2 * e2[2],
            ),
            (v1 * e1[0] + v2 * e2[0], v1 * e1[1] + v2 * e2[1], v1 * e1[2] + v2 * e2[2]),
            (a1 * e1[0] + a2 * e2[0], a1 * e1[1] + a2 * e2[1], a1 * e1[2] + a2 * e2[2]),
        )


@dataclass(frozen=True)
class VectorProfile:
    """A planned motion ``x(t)`` in R^3 from ``t = 0`` (seconds after the plan): one
    or two closed-form moves back to back. Use :func:`plan_vector` to build one."""

    moves: tuple[_SplitMove, ...]
    goal: Array

    @property
    def duration_s(self) -> float:
        return sum(m.duration_s for m in self.moves)

    def at(self, t_s: float) -> tuple[Array, Array, Array]:
        """Position, velocity, acceleration (3,) each at ``t_s`` seconds after the plan.

        Before 0 it is the start; after :attr:`duration_s` it is the goal at rest.
        """
        x, v, a = self.at_floats(t_s)
        return np.array(x), np.array(v), np.array(a)

    def at_floats(self, t_s: float) -> tuple[V3, V3, V3]:
        """:meth:`at` as float tuples."""
        t = max(float(t_s), 0.0)
        for move in self.moves:
            if t < move.duration_s:
                return move.at_floats(t)
            t -= move.duration_s
        g = self.__dict__.get("_goal")
        if g is None:
            g = tuple(self.goal.tolist())
            object.__setattr__(self, "_goal", g)
        return g, _ZERO3, _ZERO3


def plan_vector(
    start: ArrayLike,
    start_rate: ArrayLike,
    goal: ArrayLike,
    max_acceleration: float,
    max_speed: float = math.inf,
) -> VectorProfile:
    """Near minimum-time motion from ``(start, start_rate)`` to ``(goal, 0)`` in R^3.

    ``|x_ddot| <= max_acceleration`` always; ``|x_dot| <= max_speed`` when
    ``|start_rate| <= max_speed`` (otherwise the speed only decreases until it
    is within the limit). Exactly minimum-time and straight when starting at
    rest. From a moving start it takes the faster of the split plan (module
    docstring) and "brake straight to rest, then go straight": the split plan
    is best for small sideways speeds, whose share of the speed limit it keeps
    for the whole move, braking first is better for large ones.

    Parameters
    ----------
    start, start_rate, goal : (3,) arrays (e.g. m, m/s, m)
    max_acceleration : float > 0
    max_speed : float > 0 or inf
    """
    _positive("max_acceleration", max_acceleration, False)
    _positive("max_speed", max_speed, True)
    x0 = _vec3(start, "start")
    v0 = _vec3(start_rate, "start_rate")
    g = _vec3(goal, "goal")
    acc, vmax = float(max_acceleration), float(max_speed)
    split = _split_move(x0, v0, g, acc, vmax)
    speed = float(np.linalg.norm(v0))
    if speed > _EPS_SPEED and split.split_angle_rad > 0.0:
        stop = x0 + v0 * (speed / (2.0 * acc))
        brake = _split_move(x0, v0, stop, acc, vmax).move
        go = _split_move(stop, np.zeros(3), g, acc, vmax).move
        if brake.duration_s + go.duration_s < split.move.duration_s:
            return VectorProfile((brake, go), g)
    return VectorProfile((split.move,), g)


@dataclass(frozen=True)
class _Split:
    move: _SplitMove
    split_angle_rad: float  # share of the limits given to the sideways axis


def _split_move(x0: Array, v0: Array, g: Array, acc: float, vmax: float) -> _Split:
    d = g - x0
    dist = float(np.linalg.norm(d))
    speed = float(np.linalg.norm(v0))
    if dist > _EPS_DIST:
        e1 = d / dist
    elif speed > _EPS_SPEED:
        e1, dist = v0 / speed, 0.0
    else:
        e1, dist = np.array([1.0, 0.0, 0.0]), 0.0
    v_along = float(v0 @ e1)
    w = v0 - v_along * e1
    v_across = float(np.linalg.norm(w))
    e2 = w / v_across if v_across > _EPS_SPEED else _any_perpendicular(e1)

    def times(theta: float) -> tuple[float, float]:
        c, s = math.cos(theta), math.sin(theta)
        t1 = _duration(_segments_1d(dist, v_along, acc * c, vmax * c))
        t2 = _duration(_segments_1d(0.0, v_across, acc * s, vmax * s))
        return t1, t2

    if v_across <= _EPS_SPEED:
        theta, v_across = 0.0, 0.0
    else:
        # Angles that keep each component within its share of the speed limit.
        lo = math.asin(min(1.0, v_across / vmax))
        hi = math.acos(min(1.0, abs(v_along) / vmax))
        if lo > hi:  # over-speed start: split as the velocity is split
            theta = math.atan2(v_across, abs(v_along))
        elif dist <= _EPS_DIST and abs(v_along) <= _EPS_SPEED:
            theta = hi  # nothing to do along e_1: everything to the sideways stop
        else:
            # t1 grows and t2 shrinks with theta: bisect for the crossing.
            lo = max(lo, 1e-12)
            t1, t2 = times(lo)
            if t1 >= t2:
                theta = lo
            else:
                for _ in range(_BISECTION_STEPS):
                    mid = 0.5 * (lo + hi)
                    t1, t2 = times(mid)
                    if t1 < t2:
                        lo = mid
                    else:
                        hi = mid
                theta = hi
    c, s = math.cos(theta), math.sin(theta)
    along = _Profile1D.build(_segments_1d(dist, v_along, acc * c, vmax * c), v_along, dist)
    across = _Profile1D.build(_segments_1d(0.0, v_across, acc * s, vmax * s), v_across, 0.0)
    return _Split(_SplitMove(x0, e1, e2, along, across, g), theta)


# ---------------------------------------------------------------------------
# SO(3) helpers: Exp, Log, right Jacobian and its time derivative
# ---------------------------------------------------------------------------


def _exp(phi: Array) -> Array:
    th = float(np.linalg.norm(phi))
    k = hat(phi)
    if th < 1e-8:
        return np.eye(3) + k + 0.5 * k @ k
    return np.eye(3) + (math.sin(th) / th) * k + ((1.0 - math.cos(th)) / th**2) * (k @ k)


def log_rotation(r: ArrayLike) -> Array:
    """Rotation vector (3,) of a rotation matrix, angle in [0, pi]."""
    r = np.asarray(r, dtype=float)
    if r.shape != (3, 3) or not np.all(np.isfinite(r)):
        raise ValueError("rotation must be a finite 3x3 matrix")
    c = float(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))
    th = math.acos(c)
    skew = vee(r - r.T)  # = 2 sin(th) axis
    if th < 1e-6:
        return 0.5 * skew
    if th < 3.0:
        return th / (2.0 * math.sin(th)) * skew
    # Near pi sin(th) is tiny: the symmetric part (1 - cos th) a a^T gives the axis.
    sym = 0.5 * (r + r.T) - c * np.eye(3)
    k = int(np.argmax(np.diag(sym)))
    axis = sym[:, k] / np.linalg.norm(sym[:, k])
    if axis @ skew < 0:
        axis = -axis
    return th * axis


def _jr_coeffs(th: float) -> tuple[float, float, float, float]:
    """a, b of ``J_r = I - a hat(phi) + b hat(phi)^2`` and a'(th)/th, b'(th)/th."""
    if th < 0.05:
        t2 = th * th
        a = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
        b = 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0
        da = -1.0 / 12.0 + t2 / 180.0 - t2 * t2 / 6720.0
        db = -1.0 / 60.0 + t2 / 1260.0 - t2 * t2 / 60480.0
        return a, b, da, db
    s, c = math.sin(th), math.cos(th)
    a = (1.0 - c) / th**2
    b = (th - s) / th**3
    da = (th * s - 2.0 * (1.0 - c)) / th**4
    db = ((1.0 - c) * th - 3.0 * (th - s)) / th**5
    return a, b, da, db


def _body_rates(phi: Array, phi_dot: Array, phi_ddot: Array) -> tuple[Array, Array]:
    """``omega = J_r phi_dot`` and ``omega_dot = J_r phi_ddot + J_r_dot phi_dot``."""
    th = float(np.linalg.norm(phi))
    a, b, da, db = _jr_coeffs(th)
    k, kd = hat(phi), hat(phi_dot)
    k2 = k @ k
    jr = np.eye(3) - a * k + b * k2
    rate = float(phi @ phi_dot)  # th * th_dot
    jr_dot = -da * rate * k - a * kd + db * rate * k2 + b * (kd @ k + k @ kd)
    return jr @ phi_dot, jr @ phi_ddot + jr_dot @ phi_dot


_ZERO3: V3 = (0.0, 0.0, 0.0)


_I3F: M3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def _i_plus(c1: float, m1: M3, c2: float, m2: M3) -> M3:
    """``I + c1 m1 + c2 m2`` element-wise, summed left to right (as numpy does)."""
    return tuple(  # type: ignore[return-value]
        tuple(e + c1 * x + c2 * y for e, x, y in zip(ri, r1, r2, strict=True))
        for ri, r1, r2 in zip(_I3F, m1, m2, strict=True)
    )


def _exp_f(phi: V3) -> M3:
    """:func:`_exp` in floats."""
    x, y, z = phi
    th = math.sqrt(x * x + y * y + z * z)
    k = hat3(phi)
    k2 = mm3(k, k)
    if th < 1e-8:
        return _i_plus(1.0, k, 0.5, k2)
    return _i_plus(math.sin(th) / th, k, (1.0 - math.cos(th)) / th**2, k2)


def _body_rates_f(phi: V3, phi_dot: V3, phi_ddot: V3) -> tuple[V3, V3]:
    """:func:`_body_rates` in floats."""
    x, y, z = phi
    th = math.sqrt(x * x + y * y + z * z)
    a, b, da, db = _jr_coeffs(th)
    k, kd = hat3(phi), hat3(phi_dot)
    k2 = mm3(k, k)
    jr = _i_plus(-a, k, b, k2)
    rate = x * phi_dot[0] + y * phi_dot[1] + z * phi_dot[2]  # th * th_dot
    c1, c3 = -da * rate, db * rate
    kdk, kkd = mm3(kd, k), mm3(k, kd)
    jr_dot = tuple(
        tuple(
            c1 * e1 - a * e2 + c3 * e3 + b * (e4 + e5)
            for e1, e2, e3, e4, e5 in zip(r1, r2, r3, r4, r5, strict=True)
        )
        for r1, r2, r3, r4, r5 in zip(k, kd, k2, kdk, kkd, strict=True)
    )
    w = mv3(jr, phi_dot)
    u, v = mv3(jr, phi_ddot), mv3(jr_dot, phi_dot)  # type: ignore[arg-type]
    return w, (u[0] + v[0], u[1] + v[1], u[2] + v[2])


@dataclass(frozen=True)
class RotationProfile:
    """``R_d(t) = R_0 Exp(phi(t))`` with a planned rotation vector ``phi(t)``."""

    rotation_0: Array
    phi: VectorProfile
    goal_rotation: Array

    @property
    def duration_s(self) -> float:
        return self.phi.duration_s

    def at(self, t_s: float) -> tuple[Array, Array, Array]:
        """``R_d`` (3, 3), ``omega_d``, ``omega_dot_d`` (3,) body frame, ``t_s`` after the plan."""
        r, w, wd = self.at_floats(t_s)
        return np.array(r), np.array(w), np.array(wd)

    def at_floats(self, t_s: float) -> tuple[M3, V3, V3]:
        """:meth:`at` in plain floats (rows of ``R_d``): numpy costs ~1 us a call on
        3-vectors, and this is on the 100 Hz path."""
        f = self.__dict__.get("_floats")
        if f is None:
            f = (rows3(self.rotation_0), rows3(self.goal_rotation))
            object.__setattr__(self, "_floats", f)
        if t_s >= self.duration_s:
            return f[1], _ZERO3, _ZERO3
        p, pd, pdd = self.phi.at_floats(t_s)
        omega, omega_dot = _body_rates_f(p, pd, pdd)
        return mm3(f[0], _exp_f(p)), omega, omega_dot


def _rotation(r: ArrayLike, name: str) -> Array:
    m = np.asarray(r, dtype=float)
    if m.shape != (3, 3) or not np.all(np.isfinite(m)):
        raise ValueError(f"{name} must be a finite 3x3 rotation matrix")
    if not np.allclose(m.T @ m, np.eye(3), atol=1e-6) or np.linalg.det(m) < 0:
        raise ValueError(f"{name} must be a proper rotation matrix")
    return m


def plan_rotation(
    rotation: ArrayLike,
    omega_rad_s: ArrayLike,
    goal_rotation: ArrayLike,
    max_angular_acceleration_rad_s2: float,
    max_angular_speed_rad_s: float = math.inf,
) -> RotationProfile:
    """Attitude profile from ``(R_0, omega_0)`` to ``(R_goal, 0)``.

    From rest it turns about the fixed axis of ``R_0^T R_goal`` (shortest
    way) in minimum time under the angular limits.

    Parameters
    ----------
    rotation, goal_rotation : (3, 3) body-to-world rotation matrices
    omega_rad_s : (3,) start angular velocity, body frame, rad/s
    """
    r0 = _rotation(rotation, "rotation")
    rg = _rotation(goal_rotation, "goal_rotation")
    phi_goal = log_rotation(r0.T @ rg)
    prof = plan_vector(
        np.zeros(3),
        _vec3(omega_rad_s, "omega_rad_s"),
        phi_goal,
        max_angular_acceleration_rad_s2,
        max_angular_speed_rad_s,
    )
    return RotationProfile(r0, prof, rg)


# ---------------------------------------------------------------------------
# Reference trajectories
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Trajectory:
    """A planned reference from ``start_time_s`` on (simulation clock, s)."""

    start_time_s: float
    translation: VectorProfile
    attitude: RotationProfile
    limits: TrajectoryLimits
    goal_quat_wxyz: Array

    @property
    def duration_s(self) -> float:
        return max(self.translation.duration_s, self.attitude.duration_s)

    @property
    def end_time_s(self) -> float:
        return self.start_time_s + self.duration_s

    @property
    def goal_position_m(self) -> Array:
        return self.translation.goal.copy()

    def done(self, t_s: float) -> bool:
        """True once the reference is at the goal, at rest."""
        return t_s >= self.end_time_s

    def at(self, t_s: float) -> Reference:
        """The reference at time ``t_s`` (clamped to the start before ``start_time_s``)."""
        if not math.isfinite(t_s):
            raise ValueError(f"time must be finite, got {t_s!r}")
        x, v, a, r, w, wd = self.at_floats(t_s)
        return _trusted_reference(
            np.array(x), np.array(v), np.array(a), np.array(r), np.array(w), np.array(wd)
        )

    def at_floats(self, t_s: float) -> tuple[V3, V3, V3, M3, V3, V3]:
        """:meth:`at` as float tuples: position, velocity, acceleration, the rows of
        the rotation, angular velocity and acceleration (finite by construction)."""
        tau = t_s - self.start_time_s
        x, v, a = self.translation.at_floats(tau)
        r, w, wd = self.attitude.at_floats(tau)
        return x, v, a, r, w, wd


@dataclass(frozen=True)
class MovingTrajectory(Trajectory):
    """A :class:`Trajectory` planned in a frame that moves at a constant velocity
    (a goal that drifts with its target, e.g. a docking standoff on a hulk): the
    reference is the plan's plus the frame's origin ``v (t - epoch_s)``, its
    velocity plus ``v``. Past its end it holds the moving point at velocity ``v``:
    the target's velocity is matched.

    ``velocity_m_s`` (3,) world, m/s; ``epoch_s`` : the sim time at which the
    frame's origin is the world's, s.
    """

    velocity_m_s: V3 = (0.0, 0.0, 0.0)
    epoch_s: float = 0.0

    @property
    def goal_position_m(self) -> Array:
        """Where the goal is at the plan's end (it moves on at the frame's velocity)."""
        u = np.asarray(self.velocity_m_s)
        return self.translation.goal + u * (self.end_time_s - self.epoch_s)

    def at_floats(self, t_s: float) -> tuple[V3, V3, V3, M3, V3, V3]:
        x, v, a, r, w, wd = super().at_floats(t_s)
        u0, u1, u2 = self.velocity_m_s
        d = t_s - self.epoch_s
        return (
            (x[0] + u0 * d, x[1] + u1 * d, x[2] + u2 * d),
            (v[0] + u0, v[1] + u1, v[2] + u2),
            a,
            r,
            w,
            wd,
        )


def plan_moving(
    start: Reference,
    goal_position_m: ArrayLike,
    goal_quat_wxyz: ArrayLike | None,
    velocity_m_s: ArrayLike,
    epoch_s: float,
    limits: TrajectoryLimits,
    start_time_s: float = 0.0,
) -> MovingTrajectory:
    """Plan to a goal that moves at a constant velocity: rest-to-rest *relative to a
    frame moving with it*, so the reference arrives with the goal's velocity.

    Parameters
    ----------
    start : the current reference (world frame).
    goal_position_m : (3,) where the goal is at ``epoch_s``, m.
    goal_quat_wxyz : (4,) the goal attitude (None: keep the start's).
    velocity_m_s : (3,) the goal's constant velocity, world frame, m/s.
    epoch_s : the sim time of ``goal_position_m``, s.
    limits : the limits of the motion relative to the frame (an inertial frame: the
        same accelerations; the speed cap is the speed relative to the goal).
    start_time_s : the sim time the plan starts, s.
    """
    u = _vec3(velocity_m_s, "velocity_m_s")
    if not math.isfinite(epoch_s):
        raise ValueError(f"epoch_s must be finite, got {epoch_s!r}")
    origin = u * (float(start_time_s) - float(epoch_s))
    rel = Reference(
        start.position_m - origin,
        start.velocity_m_s - u,
        start.acceleration_m_s2,
        start.rotation,
        start.omega_rad_s,
        start.omega_dot_rad_s2,
    )
    t = plan(rel, goal_position_m, goal_quat_wxyz, limits, start_time_s)
    return MovingTrajectory(
        t.start_time_s,
        t.translation,
        t.attitude,
        t.limits,
        t.goal_quat_wxyz,
        tuple(map(float, u)),  # type: ignore[arg-type]
        float(epoch_s),
    )


def reference_from_state(state: RigidBodyState) -> Reference:
    """A reference equal to a measured state (zero acceleration): where to plan from
    when a robot first takes a goal."""
    return Reference(
        state.position_m,
        state.velocity_m_s,
        np.zeros(3),
        state.rotation,
        state.omega_rad_s,
        np.zeros(3),
    )


def plan(
    start: Reference,
    goal_position_m: ArrayLike,
    goal_quat_wxyz: ArrayLike | None,
    limits: TrajectoryLimits,
    start_time_s: float = 0.0,
) -> Trajectory:
    """Plan a ``goto``: from ``start`` (position, velocity, rotation, omega) to the
    goal pose at rest.

    Parameters
    ----------
    start : Reference
        Usually the current reference (``trajectory.at(now)``), so that a
        re-plan is continuous in position, velocity, attitude and omega.
    goal_position_m : (3,) world position, m
    goal_quat_wxyz : (4,) body-to-world quaternion, or None to keep the start attitude
    limits : TrajectoryLimits (apply a goal's speed cap with ``with_max_speed``)
    start_time_s : float, simulation time at which the plan starts

    Raises
    ------
    ValueError naming the bad argument (shape, non-finite, zero quaternion).
    """
    if not isinstance(start, Reference):
        raise ValueError(f"start must be a cobot.state.Reference, got {type(start).__name__}")
    if not math.isfinite(start_time_s):
        raise ValueError(f"start_time_s must be finite, got {start_time_s!r}")
    if goal_quat_wxyz is None:
        goal_r = start.rotation
    else:
        q = np.asarray(goal_quat_wxyz, dtype=float)
        if q.shape != (4,) or not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-9:
            raise ValueError(
                f"goal_quat_wxyz must be 4 finite numbers, not all zero, got {goal_quat_wxyz!r}"
            )
        goal_r = quat_to_rot(q)
    trans = plan_vector(
        start.position_m,
        start.velocity_m_s,
        _vec3(goal_position_m, "goal_position_m"),
        limits.max_acceleration_m_s2,
        limits.max_speed_m_s,
    )
    att = plan_rotation(
        start.rotation,
        start.omega_rad_s,
        goal_r,
        limits.max_angular_acceleration_rad_s2,
        limits.max_angular_speed_rad_s,
    )
    return Trajectory(float(start_time_s), trans, att, limits, rot_to_quat(goal_r))


def plan_hold(start: Reference, limits: TrajectoryLimits, start_time_s: float = 0.0) -> Trajectory:
    """Plan a ``hold``: brake to rest as fast as the limits allow and stay there.

    Translation brakes straight along the current velocity (to ``x + v |v| /
    (2 a_max)``), rotation about the current angular velocity (to ``R Exp(w |w|
    / (2 alpha_max))``, however many turns that is); a reference at rest holds
    where it is.
    """
    if not isinstance(start, Reference):
        raise ValueError(f"start must be a cobot.state.Reference, got {type(start).__name__}")
    v, w = start.velocity_m_s, start.omega_rad_s
    a, alpha = limits.max_acceleration_m_s2, limits.max_angular_acceleration_rad_s2
    stop = start.position_m + v * (np.linalg.norm(v) / (2.0 * a))
    trans = plan_vector(start.position_m, v, stop, a, limits.max_speed_m_s)
    # Straight in rotation-vector space, not via Log: a fast spin may stop past pi.
    phi_stop = w * (np.linalg.norm(w) / (2.0 * alpha))
    r_stop = start.rotation @ _exp(phi_stop)
    phi = plan_vector(np.zeros(3), w, phi_stop, alpha, limits.max_angular_speed_rad_s)
    att = RotationProfile(start.rotation, phi, r_stop)
    return Trajectory(float(start_time_s), trans, att, limits, rot_to_quat(r_stop))


def replan(
    trajectory: Trajectory,
    t_s: float,
    goal_position_m: ArrayLike,
    goal_quat_wxyz: ArrayLike | None,
    limits: TrajectoryLimits | None = None,
) -> Trajectory:
    """Change the goal at ``t_s`` without a jump: plan from ``trajectory.at(t_s)``."""
    return plan(
        trajectory.at(t_s),
        goal_position_m,
        goal_quat_wxyz,
        trajectory.limits if limits is None else limits,
        t_s,
    )
