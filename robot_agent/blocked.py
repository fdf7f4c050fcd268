"""Blocked is a diagnosis, not a timeout (pure; issue 11).

Two parts the agent feeds once per tick:

- :func:`binding_constraints` reads the safety filter's result
  (:class:`robot_agent.safety.SafetyResult`: the indices of the binding
  neighbour and obstacle rows and the names of the binding walls) back into what
  binds: kind ``robot`` / ``obstacle`` / ``wall``, which body (the neighbour's or
  crew member's id, the wall's name), how far (centre to centre, or centre to the
  wall) and how far from that row's boundary (the gap the barrier keeps), and
  how much it lies in the way (the cosine between the direction to the goal and
  the direction to the body). The one most in the way comes first.
- :func:`progress_step` is a small monitor of the distance to the goal: the leg
  *makes progress* while that distance drops by ``min_progress_m`` within
  ``window_s``; once it has not for ``window_s`` (and the robot is not at the
  goal), :func:`diagnosis` says the leg is blocked, since when, and by what (the
  binding constraint seen last while stalled; ``stalled`` when none binds: the
  robot is held by something else, e.g. saturation or a coupling).

The :class:`Diagnosis` carries the fields of the wire's ``Status.blocked``
(``kind``, ``body_id``, ``distance_m``, ``constraint``, ``since_s``), so the
agent copies it field by field.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike

from robot_agent.safety import SafetyResult

#: Kinds of a binding constraint; ``stalled``: no progress and nothing binds.
BLOCK_KINDS = ("robot", "obstacle", "wall", "stalled")
_WALL_AXES = {"-x": (0, -1), "-y": (1, -1), "-z": (2, -1), "+x": (0, 1), "+y": (1, 1), "+z": (2, 1)}


@dataclass(frozen=True)
class Binding:
    """One binding row of the safety filter.

    kind : ``robot``, ``obstacle`` or ``wall``.
    body_id : the neighbour's or crew member's id, or the wall's name (``"-z"``).
    distance_m : centre to centre (robot, obstacle) or centre to the wall, m.
    gap_m : ``distance_m`` minus what that row keeps (safety distance, the
        obstacle's allowed distance, the wall margin), m.
    constraint : which barrier binds, in words (and ``relaxed`` / ``tie-break``).
    in_way : cosine between the direction to the goal and the direction to the
        body (1: straight ahead; 0 with no goal direction).
    """

    kind: str
    body_id: str
    distance_m: float
    gap_m: float
    constraint: str
    in_way: float


def _cos(a: np.ndarray, b: np.ndarray) -> float:
    na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
    return 0.0 if na < 1e-12 or nb < 1e-12 else float(a @ b) / (na * nb)


@dataclass(frozen=True)
class Around:
    """What the safety filter was given besides the robot: its rows' bodies.

    ``neighbour_ids``, ``neighbour_positions_m``: (K,) ids and (K, 3) positions (m)
    in the order given to the filter; ``safety_distance_m`` the pair distance it
    keeps. ``obstacle_ids``, ``obstacle_positions_m``, ``obstacle_distances_m``:
    (J,), (J, 3), (J,) the same for the obstacle rows (crew members). ``box_m``:
    (2, 3) the module box given to the filter (for the walls), m; ``wall_margin_m``
    the margin it keeps.
    """

    neighbour_ids: Sequence[str] = ()
    neighbour_positions_m: ArrayLike = ()
    safety_distance_m: float = 0.0
    obstacle_ids: Sequence[str] = ()
    obstacle_positions_m: ArrayLike = ()
    obstacle_distances_m: ArrayLike = ()
    box_m: ArrayLike | None = None
    wall_margin_m: float = 0.0


#: Nothing around (no neighbours, no obstacles, no box).
NOTHING_AROUND = Around()


def binding_constraints(
    result: SafetyResult,
    position_m: ArrayLike,
    goal_m: ArrayLike | None,
    around: Around = NOTHING_AROUND,
) -> tuple[Binding, ...]:
    """What binds in ``result``, the most in the way first (ties: the smaller gap, id).

    Parameters
    ----------
    result : the safety filter's result at this tick.
    position_m : (3,) own position, m; ``goal_m`` (3,) the leg's goal (None: unknown).
    around : the bodies and the box of the filter's rows (:class:`Around`).
    """
    a = around
    neighbour_ids, safety_distance_m = a.neighbour_ids, a.safety_distance_m
    obstacle_ids, box_m, wall_margin_m = a.obstacle_ids, a.box_m, a.wall_margin_m
    p = np.asarray(position_m, dtype=float).reshape(3)
    ahead = np.zeros(3) if goal_m is None else np.asarray(goal_m, dtype=float) - p
    tags = (" (relaxed)" if result.relaxed else "") + (" (tie-break)" if result.tie_break else "")
    out: list[Binding] = []
    nbr = np.asarray(a.neighbour_positions_m, dtype=float).reshape(-1, 3)
    obs = np.asarray(a.obstacle_positions_m, dtype=float).reshape(-1, 3)
    keeps = np.asarray(a.obstacle_distances_m, dtype=float).reshape(-1)
    # the bodies' rows: (kind, binding row indices, ids, positions, distance each keeps)
    rows = (
        ("robot", result.active_neighbours, neighbour_ids, nbr, None, "pair"),
        ("obstacle", result.active_obstacles, obstacle_ids, obs, keeps, "obstacle"),
    )
    for kind, active, ids, pos, keep, name in rows:
        for i in active:
            d = pos[i] - p
            dist = float(np.linalg.norm(d))
            kept = safety_distance_m if keep is None else float(keep[i])
            out.append(
                Binding(
                    kind,
                    ids[i],
                    dist,
                    dist - kept,
                    f"{name} braking barrier" + tags,
                    _cos(ahead, d),
                )
            )
    if result.active_walls and box_m is not None:
        box = np.asarray(box_m, dtype=float).reshape(2, 3)
        for name in result.active_walls:
            axis, sign = _WALL_AXES[name]
            dist = float(box[1, axis] - p[axis]) if sign > 0 else float(p[axis] - box[0, axis])
            normal = np.zeros(3)
            normal[axis] = sign
            out.append(
                Binding(
                    "wall",
                    name,
                    dist,
                    dist - wall_margin_m,
                    f"wall braking barrier {name}" + tags,
                    _cos(ahead, normal),
                )
            )
    return tuple(sorted(out, key=lambda b: (-round(b.in_way, 9), b.gap_m, b.body_id)))


@dataclass(frozen=True)
class ProgressParams:
    """When a leg counts as blocked.

    window_s : no progress for this long is blocked (the issue: "within a few
        seconds"), s.
    min_progress_m : the distance to the goal must drop by this within the window, m.
    arrive_m : closer than this to the goal is never blocked (settling), m.
    """

    window_s: float = 4.0
    min_progress_m: float = 0.05
    arrive_m: float = 0.1

    def __post_init__(self) -> None:
        for name in ("window_s", "min_progress_m", "arrive_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"ProgressParams.{name}: {v!r} must be a positive number")


@dataclass(frozen=True)
class Progress:
    """The monitor's state: the best distance to the goal (m) and when the distance
    last dropped by ``min_progress_m`` (s); while stalled, since when and the last
    binding seen."""

    best_m: float
    best_t_s: float
    stalled_since_s: float | None = None
    binding: Binding | None = None


@dataclass(frozen=True)
class Diagnosis:
    """What blocks a leg (the wire's ``Status.blocked``): ``kind`` (:data:`BLOCK_KINDS`),
    ``body_id`` (None when stalled with nothing binding), ``distance_m`` (NaN then),
    ``constraint`` and ``since_s`` (sim time the leg stopped progressing)."""

    kind: str
    body_id: str | None
    distance_m: float
    constraint: str
    since_s: float


def progress_start(t_s: float, distance_m: float) -> Progress:
    """The monitor at the start of a leg (a new goal), ``distance_m`` from it."""
    return Progress(float(distance_m), float(t_s))


def progress_step(
    prev: Progress,
    t_s: float,
    distance_m: float,
    bindings: Sequence[Binding] = (),
    params: ProgressParams | None = None,
) -> Progress:
    """The monitor after one tick at sim time ``t_s``, ``distance_m`` from the goal,
    with this tick's :func:`binding_constraints` (hot path: a few float operations)."""
    p = params or ProgressParams()
    if distance_m <= prev.best_m - p.min_progress_m or distance_m <= p.arrive_m:
        return Progress(min(distance_m, prev.best_m), t_s)
    if t_s - prev.best_t_s < p.window_s:
        return replace(prev, binding=bindings[0] if bindings else prev.binding)
    # stalled since the last real progress
    return replace(
        prev, stalled_since_s=prev.best_t_s, binding=bindings[0] if bindings else prev.binding
    )


def diagnosis(progress: Progress) -> Diagnosis | None:
    """The blocked diagnosis of the monitor's state (None: making progress)."""
    if progress.stalled_since_s is None:
        return None
    b = progress.binding
    if b is None:
        return Diagnosis(
            "stalled", None, math.nan, "no progress, no constraint binds", progress.stalled_since_s
        )
    return Diagnosis(b.kind, b.body_id, b.distance_m, b.constraint, progress.stalled_since_s)


class BlockedWatch:
    """The agent's blocked monitor of the leg it flies, fed once per tick: restarts on
    every new goal (``goal_key``), reads the safety filter's binding rows only when
    some bind (hot path: a distance and a comparison otherwise) and keeps the
    :class:`Diagnosis` (None while the leg progresses, or with no active goal)."""

    def __init__(self, params: ProgressParams | None = None) -> None:
        self.params = params or ProgressParams()
        self._key: object = None
        self._progress: Progress | None = None
        self.diagnosis: Diagnosis | None = None

    def step(
        self,
        t_s: float,
        position_m: Sequence[float],
        goal_m: Sequence[float] | None,
        goal_key: object,
        result: SafetyResult | None,
        around: Around = NOTHING_AROUND,
    ) -> Diagnosis | None:
        """One tick (sim time ``t_s``): the diagnosis of the leg to ``goal_m`` (None: no
        active goal, a new one, or it makes progress). Arguments as
        :func:`binding_constraints`'s."""
        if goal_m is None:
            self._key, self._progress, self.diagnosis = None, None, None
            return None
        d = math.dist(position_m, goal_m)
        if goal_key != self._key or self._progress is None:
            self._key, self._progress, self.diagnosis = goal_key, progress_start(t_s, d), None
            return None
        bindings: tuple[Binding, ...] = ()
        if result is not None and (
            result.active_neighbours or result.active_obstacles or result.active_walls
        ):
            bindings = binding_constraints(result, position_m, goal_m, around)
        self._progress = progress_step(self._progress, t_s, d, bindings, self.params)
        self.diagnosis = diagnosis(self._progress)
        return self.diagnosis
