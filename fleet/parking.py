"""Dock approaches and parking spots (pure): where an idle robot may not wait, and
where it waits instead (issue 11).

**Approach volume.** A robot docks by flying to its standoff pose (its own port
on the dock's axis, :data:`fleet.plan.DOCK_STANDOFF_M` out from the port, the
agents' default) and then straight in along the axis to the contact pose. The
volume it needs is the capsule swept by its envelope sphere along that segment,
from the contact centre to ``lead_in_m`` beyond the standoff centre (it arrives
at the standoff from anywhere), widened by ``margin_m``:

    approach = { x : dist(x, [c_contact, c_standoff + lead_in n]) <= r_env + margin }

Another robot (envelope ``r_o``) *intrudes* when its centre is closer than
``r_env + margin + r_o`` to the segment: their envelopes would overlap with less
than ``margin`` between them somewhere on the way in. Only the robot holding
the dock's reservation may be inside.

**Parking spots.** Declared in the scenario (``[[parking]]``) or derived: the
points of a cubic lattice of pitch ``2 r_env + margin`` inside the module (the
walls kept ``r_env + margin`` away) that lie within one pitch of a wall (out of
the middle, where the traffic flies) and clear of every approach. A robot that
finishes its work and has nothing waiting goes to the nearest spot that is not
claimed by another robot, not occupied and not inside any approach
(:func:`choose_spot`).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from cobot.scenario import CrewSpec, ModuleBox, ParkingSpec
from fleet.plan import (
    DOCK_STANDOFF_M,
    BodyState,
    DockState,
    mate_pose,
    own_dock_port,
    robot_margin_m,
)

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class ApproachParams:
    """How big a dock's approach is.

    standoff_m : the standoff distance the docking robot starts its last leg from
        (the agents' and the manager's default), m.
    lead_in_m : how far beyond the standoff centre the volume reaches (the robot
        arrives there from any side), m.
    margin_m : clearance kept between envelopes, m.
    """

    standoff_m: float = DOCK_STANDOFF_M
    lead_in_m: float = 0.3
    margin_m: float = 0.1

    def __post_init__(self) -> None:
        for name in ("standoff_m", "lead_in_m", "margin_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"ApproachParams.{name}: {v!r} must be a number >= 0")


@dataclass(frozen=True)
class ApproachVolume:
    """A dock's approach: the capsule of ``radius_m`` about the segment ``inner_m`` (the
    docked robot's centre) to ``outer_m`` (past the standoff centre), world frame, m."""

    dock_id: str
    inner_m: Vec3
    outer_m: Vec3
    radius_m: float
    standoff_m: Vec3  # the docking robot's centre at the standoff pose

    def distance_m(self, point_m: ArrayLike) -> float:
        """Distance from ``point_m`` (3,) to the capsule's axis segment, m."""
        return segment_distance_m(point_m, self.inner_m, self.outer_m)

    def intrudes(self, point_m: ArrayLike, envelope_m: float = 0.0) -> bool:
        """Whether a body of ``envelope_m`` (m) centred at ``point_m`` reaches into it."""
        return self.distance_m(point_m) < self.radius_m + envelope_m

    def clearance_m(self, point_m: ArrayLike, envelope_m: float = 0.0) -> float:
        """How far such a body is from the volume (negative: that deep inside), m."""
        return self.distance_m(point_m) - self.radius_m - envelope_m


@dataclass(frozen=True)
class ParkingSpot:
    """Where an idle robot waits: centre (world frame, m) and heading about z (deg)."""

    spot_id: str
    position_m: Vec3
    yaw_deg: float = 0.0
    derived: bool = False


@dataclass(frozen=True)
class ParkingChoice:
    """The spot chosen for a robot and how far it is from it (m)."""

    robot_id: str
    spot: ParkingSpot
    distance_m: float


@dataclass(frozen=True)
class Intrusion:
    """A robot inside a dock's approach that is not the reservation's holder
    (``holder``: None when nobody holds it); ``depth_m`` how far inside, m."""

    robot_id: str
    dock_id: str
    holder: str | None
    depth_m: float


def segment_distance_m(point_m: ArrayLike, a_m: ArrayLike, b_m: ArrayLike) -> float:
    """Distance from ``point_m`` to the segment ``a_m``-``b_m`` (each (3,), m)."""
    p, a, b = (np.asarray(x, dtype=float) for x in (point_m, a_m, b_m))
    ab = b - a
    n2 = float(ab @ ab)
    s = 0.0 if n2 == 0.0 else min(1.0, max(0.0, float((p - a) @ ab) / n2))
    return float(np.linalg.norm(p - (a + s * ab)))


def approach_volume(
    dock: DockState, robot: BodyState | None = None, params: ApproachParams | None = None
) -> ApproachVolume:
    """The approach of ``dock`` for ``robot`` (None: a default Space CoBot): the segment
    from its docked centre (:func:`fleet.plan.mate_pose`, standoff 0) through its
    standoff centre to ``lead_in_m`` beyond, radius its envelope + ``margin_m``."""
    p = params or ApproachParams()
    body = robot or BodyState("robot", "robot", (0.0, 0.0, 0.0))
    port = own_dock_port(body)
    inner = np.asarray(mate_pose(dock.port_position_m, dock.port_axis, port, 0.0)[0])
    stand = np.asarray(mate_pose(dock.port_position_m, dock.port_axis, port, p.standoff_m)[0])
    axis = np.asarray(dock.port_axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    outer = stand + p.lead_in_m * axis
    return ApproachVolume(
        dock.dock_id,
        tuple(map(float, inner)),  # type: ignore[arg-type]
        tuple(map(float, outer)),  # type: ignore[arg-type]
        robot_margin_m(body) + p.margin_m,
        tuple(map(float, stand)),  # type: ignore[arg-type]
    )


def approach_volumes(
    docks: Iterable[DockState], robot: BodyState | None = None, params: ApproachParams | None = None
) -> tuple[ApproachVolume, ...]:
    """:func:`approach_volume` of every dock, sorted by dock id."""
    return tuple(approach_volume(d, robot, params) for d in sorted(docks, key=lambda d: d.dock_id))


def approaches_hit(
    point_m: ArrayLike, approaches: Iterable[ApproachVolume], envelope_m: float = 0.0
) -> tuple[str, ...]:
    """The docks whose approach a body of ``envelope_m`` at ``point_m`` reaches into."""
    return tuple(a.dock_id for a in approaches if a.intrudes(point_m, envelope_m))


def intrusions(
    robots: Mapping[str, tuple[ArrayLike, float]],
    approaches: Iterable[ApproachVolume],
    holders: Mapping[str, str | None],
) -> tuple[Intrusion, ...]:
    """Every robot inside an approach it does not hold (the manager asks the idle ones
    to move: responsive wait).

    Parameters
    ----------
    robots : robot id -> (centre (3,) m, envelope radius m).
    approaches : the docks' approach volumes.
    holders : dock id -> the robot holding its reservation (None or absent: nobody).

    Returns
    -------
    The intrusions, deepest first (ties by robot id, dock id).
    """
    out = []
    for a in approaches:
        holder = holders.get(a.dock_id)
        for rid, (pos, env) in robots.items():
            if rid != holder and a.intrudes(pos, env):
                out.append(Intrusion(rid, a.dock_id, holder, -a.clearance_m(pos, env)))
    return tuple(sorted(out, key=lambda i: (-i.depth_m, i.robot_id, i.dock_id)))


def derived_spots(
    module: ModuleBox,
    approaches: Sequence[ApproachVolume],
    envelope_m: float,
    margin_m: float = 0.1,
) -> tuple[ParkingSpot, ...]:
    """Parking spots from the module and the docks (see the module docstring).

    Parameters
    ----------
    module : the module box.
    approaches : the docks' approach volumes (spots keep ``envelope_m + margin_m`` off).
    envelope_m : the robots' envelope radius (the largest), m.
    margin_m : clearance between envelopes and from the walls, m.

    Returns
    -------
    Spots two envelopes plus the margin apart, nearest a wall first (ties by
    position), named ``auto1``, ``auto2``, ...; empty if the module is too small.
    """
    pitch = 2.0 * envelope_m + margin_m
    lo = np.asarray(module.min_m) + envelope_m + margin_m
    hi = np.asarray(module.max_m) - envelope_m - margin_m
    if np.any(hi < lo):
        return ()
    axes = []
    for a, b in zip(lo, hi, strict=True):
        n = int(math.floor((b - a) / pitch)) + 1
        # centred in the room left on that axis
        start = a + 0.5 * ((b - a) - (n - 1) * pitch)
        axes.append([start + k * pitch for k in range(n)])
    keep: list[tuple[float, tuple[float, float, float]]] = []
    for pt in itertools.product(*axes):
        p = np.asarray(pt)
        wall = float(min(np.min(p - lo), np.min(hi - p)))
        if wall >= pitch - 1e-9:
            continue  # the middle: where the traffic flies
        if any(a.intrudes(p, envelope_m + margin_m) for a in approaches):
            continue
        keep.append((wall, tuple(round(float(c), 9) for c in pt)))  # type: ignore[arg-type]
    keep.sort()
    return tuple(
        ParkingSpot(f"auto{i + 1}", pos, 0.0, derived=True) for i, (_, pos) in enumerate(keep)
    )


def declared_spots(
    parking: Sequence[ParkingSpec], approaches: Sequence[ApproachVolume], envelope_m: float
) -> tuple[ParkingSpot, ...]:
    """The scenario's ``[[parking]]`` spots, each checked clear of every approach.

    Raises
    ------
    ValueError naming ``parking[i].position_m`` and the dock whose approach it is in.
    """
    out = []
    for i, s in enumerate(parking):
        for a in approaches:
            if a.intrudes(s.position_m, envelope_m):
                raise ValueError(
                    f"parking[{i}].position_m: {s.position_m} is inside dock {a.dock_id!r}'s "
                    f"approach ({a.distance_m(s.position_m):.2f} m from its axis; a parked "
                    f"robot needs {a.radius_m + envelope_m:.2f} m)"
                )
        out.append(ParkingSpot(s.id, s.position_m, s.yaw_deg))
    return tuple(out)


def crew_volumes(crew: Iterable[CrewSpec], clearance_m: float = 0.1) -> tuple[ApproachVolume, ...]:
    """Capsules about every segment of the crew's paths (radius: the crew member's
    plus ``clearance_m``), for derived spots to keep off; named by the crew id."""
    out = []
    for c in crew:
        pts = [tuple(p[1:]) for p in c.path]
        segs = list(itertools.pairwise(pts)) or [(pts[0], pts[0])]
        if c.loop and len(pts) > 1:
            segs.append((pts[-1], pts[0]))
        for a, b in segs:
            out.append(ApproachVolume(c.id, a, b, c.radius_m + clearance_m, a))  # type: ignore[arg-type]
    return tuple(out)


def spots_for(
    module: ModuleBox,
    docks: Iterable[DockState],
    parking: Sequence[ParkingSpec],
    envelope_m: float,
    params: ApproachParams | None = None,
    crew: Iterable[CrewSpec] = (),
) -> tuple[ParkingSpot, ...]:
    """The scenario's spots if it declares any (checked clear of the approaches), else
    :func:`derived_spots` clear of the approaches and of the crew's paths."""
    p = params or ApproachParams()
    approaches = approach_volumes(docks, None, p)
    if parking:
        return declared_spots(parking, approaches, envelope_m)
    keep_out = approaches + crew_volumes(crew, p.margin_m)
    return derived_spots(module, keep_out, envelope_m, p.margin_m)


def choose_spot(
    robot_id: str,
    position_m: ArrayLike,
    spots: Sequence[ParkingSpot],
    claimed: Mapping[str, str],
    others_m: Mapping[str, ArrayLike],
    approaches: Sequence[ApproachVolume],
    envelope_m: float,
) -> ParkingChoice | None:
    """The nearest free spot for ``robot_id`` at ``position_m``, or None.

    A spot is free when no other robot claims it (``claimed``: spot id -> robot), no
    other robot's centre (``others_m``: robot id -> (3,)) is within two envelopes of
    it, and it is clear of every approach for a body of ``envelope_m``. Ties by id.
    """
    here = np.asarray(position_m, dtype=float)
    best: tuple[float, str, ParkingSpot] | None = None
    for s in spots:
        owner = claimed.get(s.spot_id)
        if owner is not None and owner != robot_id:
            continue
        spot = np.asarray(s.position_m)
        if any(
            rid != robot_id and float(np.linalg.norm(np.asarray(o) - spot)) < 2.0 * envelope_m
            for rid, o in others_m.items()
        ):
            continue
        if any(a.intrudes(spot, envelope_m) for a in approaches):
            continue
        d = float(np.linalg.norm(spot - here))
        if best is None or (d, s.spot_id) < best[:2]:
            best = (d, s.spot_id, s)
    return None if best is None else ParkingChoice(robot_id, best[2], best[0])


def docks_of(scenario_docks: Iterable[object]) -> tuple[DockState, ...]:
    """:class:`fleet.plan.DockState` of scenario docks (``id``, ``port_position_m``,
    ``port_axis``), as alive stations."""
    return tuple(
        DockState(d.id, d.port_position_m, d.port_axis, alive=True)  # type: ignore[attr-defined]
        for d in scenario_docks
    )


@dataclass(frozen=True)
class MoveAside:
    """Ask idle ``robot_id`` out of ``dock_id``'s approach, to ``spot`` (responsive wait)."""

    robot_id: str
    dock_id: str
    spot: ParkingSpot | None


def move_aside(
    robots: Mapping[str, tuple[ArrayLike, float]],
    idle: Iterable[str],
    approaches: Sequence[ApproachVolume],
    holders: Mapping[str, str | None],
    spots: Sequence[ParkingSpot],
    claimed: Mapping[str, str],
) -> tuple[MoveAside, ...]:
    """The idle robots inside an approach they do not hold and where each goes: the
    nearest free spot (:func:`choose_spot`; spots given to an earlier one count as
    claimed; None: no spot free, hold where it is). Robots flying work are left to
    their own safety filter. Deepest intrusion first."""
    idle = set(idle)
    taken = dict(claimed)
    centres = {r: p for r, (p, _) in robots.items()}
    out = []
    seen: set[str] = set()
    for i in intrusions(robots, approaches, holders):
        if i.robot_id not in idle or i.robot_id in seen:
            continue
        seen.add(i.robot_id)
        pos, env = robots[i.robot_id]
        pick = choose_spot(i.robot_id, pos, spots, taken, centres, approaches, env)
        if pick is not None:
            taken[pick.spot.spot_id] = i.robot_id
        out.append(MoveAside(i.robot_id, i.dock_id, None if pick is None else pick.spot))
    return tuple(out)


#: What the fleet does about a blocked leg (:func:`react_to_block`).
REACTIONS = ("move_blocker", "wait", "other_dock", "replan")


@dataclass(frozen=True)
class Reaction:
    """The fleet's answer to a robot's blocked diagnosis: ``action`` (:data:`REACTIONS`),
    the blocker to move, the dock to try instead, and why."""

    action: str
    blocker: str | None = None
    dock_id: str | None = None
    reason: str = ""


def react_to_block(
    kind: str,
    body_id: str | None,
    blocked_for_s: float,
    idle: Iterable[str],
    other_docks: Sequence[str] = (),
    wait_limit_s: float = 20.0,
) -> Reaction:
    """What to do when a robot's leg is blocked (its ``Status.blocked``).

    ``kind``, ``body_id``: what binds (``robot``, ``obstacle``, ``wall``, ``stalled``);
    ``blocked_for_s``: how long (s); ``idle``: robots that may be moved; ``other_docks``:
    for a dock leg, the other usable docks, nearest first. An idle robot is moved
    aside at once; a busy robot or a crew member is waited for up to ``wait_limit_s``,
    then a dock leg goes to another dock and any other leg is planned again; a wall
    or nothing binding: planned again.
    """
    if kind == "robot" and body_id in set(idle):
        return Reaction("move_blocker", body_id, None, f"{body_id} idle in the way")
    if kind in ("robot", "obstacle") and blocked_for_s < wait_limit_s:
        return Reaction("wait", None, None, f"{kind} {body_id} moving: wait")
    if other_docks:
        return Reaction(
            "other_dock", None, other_docks[0], f"{kind} {body_id}: try {other_docks[0]}"
        )
    return Reaction("replan", None, None, f"{kind} {body_id or ''}: plan the leg again".strip())


def detour_point(
    from_m: ArrayLike,
    to_m: ArrayLike,
    blocker_m: ArrayLike,
    clearance_m: float,
    module: ModuleBox,
    wall_margin_m: float = 0.0,
) -> Vec3 | None:
    """A way point that takes a leg from ``from_m`` to ``to_m`` round a body that
    does not move at ``blocker_m`` (the re-planned route: the robot flies there,
    then on to its goal).

    The point lies beside the blocker, ``clearance_m`` from its centre, square to
    the leg, on the side away from it (the side the leg already passes it on;
    with the blocker dead ahead, the horizontal sides first, then up and down),
    inside the module with ``wall_margin_m``. Of those four sides the first that
    keeps the clearance after being pulled inside the walls wins; None if none
    does, or the goal itself is within ``clearance_m`` of the blocker (no route
    round it reaches the goal).
    """
    a, b, c = (np.asarray(v, dtype=float) for v in (from_m, to_m, blocker_m))
    if float(np.linalg.norm(b - c)) < clearance_m:
        return None
    d = b - a
    n_d = float(np.linalg.norm(d))
    d = d / n_d if n_d > 1e-9 else np.array([1.0, 0.0, 0.0])
    off = (a - c) - float((a - c) @ d) * d  # from the blocker to the leg's line, square to it
    sides = []
    if float(np.linalg.norm(off)) > 1e-6:
        sides.append(off / float(np.linalg.norm(off)))
    for ref in ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0), (1.0, 0.0, 0.0)):
        h = np.cross(d, ref)
        if float(np.linalg.norm(h)) > 1e-6:
            h = h / float(np.linalg.norm(h))
            sides += [h, -h]
            break
    up = np.cross(d, sides[-1]) if sides else np.array([0.0, 0.0, 1.0])
    up = up / max(float(np.linalg.norm(up)), 1e-12)
    sides += [up, -up]
    lo = np.asarray(module.min_m) + wall_margin_m
    hi = np.asarray(module.max_m) - wall_margin_m
    for n in sides:
        p = np.clip(c + clearance_m * n, lo, hi)
        if float(np.linalg.norm(p - c)) >= clearance_m - 1e-9:
            return (float(p[0]), float(p[1]), float(p[2]))
    return None
