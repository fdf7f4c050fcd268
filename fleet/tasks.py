"""Fleet tasks: the kinds, their validation and their state machine (pure).

A task travels as a :class:`cobot.wire.FleetTaskBody` (what a client asks for)
and lives in the ledger as a :class:`cobot.wire.FleetTask` (its state, robot,
times and history). The wire checks types; :func:`validate` checks everything
else against what the fleet knows of the world (:class:`WorldFacts`: the module
box, the bodies, robots, payloads and docks) and names **every** invalid field
at once, so a client fixes its task in one round.

Kinds (:data:`KINDS`) and the fields each uses:

================  ====================================================================
``telepresence``  ``target_m`` (a point) *or* ``target_id`` (a body that may move),
                  ``standoff_m`` (default 1 m), ``duration_s`` (required)
``transport``     ``payload_id``, ``destination_m``, optional ``destination_quat_wxyz``
                  (one robot, or two stacked when the payload is heavy; refused when
                  even two cannot carry it)
``goto``          ``position_m``, optional ``quat_wxyz``
``dock``          ``dock_id`` (a station, or ``"nearest"``: the default),
                  optional ``charge_to_soc`` (stay docked until charged, then undock)
``undock``        ``robot_id`` (required: the robot to undock)
``hold``          optional ``duration_s`` (hold where it is this long; 0: just stop)
``recover``       ``target_id`` (a robot's hulk), optional ``dock_id``: the fleet's own
                  (:mod:`fleet.recovery`): a live robot tows the hulk onto a dock
================  ====================================================================

Every kind may name its robot (``robot_id``), a speed cap (``max_speed_m_s``)
and a ``priority`` (higher first). A field a kind does not use is an error too:
it is usually a mistake (``position_m`` on a transport task).

State machine (:data:`TRANSITIONS`)::

    queued -> assigned -> active -> done | failed | cancelled
    queued -> cancelled | failed;  assigned -> cancelled | failed
    assigned | active -> queued      (its robot vanished: put back, re-auctioned)

Anything else raises :class:`IllegalTransition`; a terminal state is final.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

from cobot import wire
from cobot.scenario import ModuleBox

KINDS = wire.FLEET_TASK_KINDS
STATES = wire.FLEET_TASK_STATES
TERMINAL = frozenset(("done", "failed", "cancelled"))
IN_FLIGHT = frozenset(("assigned", "active"))
#: state -> the states it may change to
TRANSITIONS: dict[str, frozenset[str]] = {
    "queued": frozenset(("assigned", "cancelled", "failed")),
    "assigned": frozenset(("active", "queued", "cancelled", "failed")),
    "active": frozenset(("done", "failed", "cancelled", "queued")),
    "done": frozenset(),
    "failed": frozenset(),
    "cancelled": frozenset(),
}
#: The dock id that means "the nearest free station".
NEAREST = "nearest"
DEFAULT_STANDOFF_M = 1.0
#: Longest task duration accepted (a day of simulated time): a typo guard.
MAX_DURATION_S = 86_400.0

_COMMON = frozenset(("kind", "robot_id", "max_speed_m_s", "priority"))
#: kind -> the body fields it uses (besides robot_id, max_speed_m_s, priority)
USES: dict[str, frozenset[str]] = {
    "telepresence": frozenset(("target_m", "target_id", "standoff_m", "duration_s")),
    "transport": frozenset(("payload_id", "destination_m", "destination_quat_wxyz")),
    "goto": frozenset(("position_m", "quat_wxyz")),
    "dock": frozenset(("dock_id", "charge_to_soc")),
    "undock": frozenset(),
    "hold": frozenset(("duration_s",)),
    "recover": frozenset(("target_id", "dock_id")),
}


class TaskError(ValueError):
    """An invalid task; ``errors`` has one ``"field: why"`` entry per invalid field."""

    def __init__(self, errors: Iterable[str]) -> None:
        self.errors = tuple(errors)
        super().__init__("invalid task: " + "; ".join(self.errors))


class IllegalTransition(ValueError):
    """A state change the state machine does not allow."""


@dataclass(frozen=True)
class WorldFacts:
    """What validation knows of the world.

    Parameters
    ----------
    module : the module's interior box (world frame, m).
    robots, payloads, docks, others : ids of the bodies of each kind (``others``:
        any other body, e.g. a crew member, that a telepresence task may face).
    margin_m : how far inside every wall a robot's centre must stay (its envelope:
        half the diagonal of its cylinder), m.
    too_heavy : payload id -> why no robot, nor two stacked, can carry it (see
        :func:`fleet.plan.carry_check`); a transport of it is refused.
    """

    module: ModuleBox = field(default_factory=ModuleBox)
    robots: frozenset[str] = frozenset()
    payloads: frozenset[str] = frozenset()
    docks: frozenset[str] = frozenset()
    others: frozenset[str] = frozenset()
    margin_m: float = 0.25
    too_heavy: Mapping[str, str] = field(default_factory=dict)

    @property
    def bodies(self) -> frozenset[str]:
        return self.robots | self.payloads | self.docks | self.others


def _fmt(v: Iterable[float]) -> str:
    return "(" + ", ".join(f"{x:g}" for x in v) + ")"


def _check_point(
    errors: list[str], name: str, p: tuple[float, ...], world: WorldFacts, margin: float
) -> None:
    if not world.module.contains(p, margin):
        m = world.module
        errors.append(
            f"{name}: {_fmt(p)} is outside the module {_fmt(m.min_m)}..{_fmt(m.max_m)}"
            + (f" with the robot's {margin:.2f} m envelope" if margin > 0 else "")
        )


def _check_nonneg(errors: list[str], name: str, v: float | None, required: bool) -> None:
    if v is None:
        if required:
            errors.append(f"{name}: missing")
    elif v < 0:
        errors.append(f"{name}: {v:g} is negative")
    elif v > MAX_DURATION_S:
        errors.append(f"{name}: {v:g} s is more than {MAX_DURATION_S:g} s")


def validate(body: wire.FleetTaskBody, world: WorldFacts) -> wire.FleetTaskBody:
    """Check a task against the world; return it unchanged if it is valid.

    Raises
    ------
    TaskError
        With one entry per invalid field: unknown kind, fields the kind does not
        use, missing ones, negative durations, points outside the module (with the
        robot's envelope for where a robot goes), unknown robots, bodies, payloads
        or docks.
    """
    errors: list[str] = []
    kind = body.kind
    if kind not in KINDS:
        errors.append(f"kind: {kind!r} is not one of {', '.join(KINDS)}")
        raise TaskError(errors)
    given = {
        name
        for name in type(body).__struct_fields__
        if name not in _COMMON and getattr(body, name) is not None
    }
    for name in sorted(given - USES[kind]):
        errors.append(f"{name}: not used by a {kind} task")
    if body.robot_id is not None and world.robots and body.robot_id not in world.robots:
        errors.append(f"robot_id: unknown robot {body.robot_id!r}")
    if body.max_speed_m_s is not None and body.max_speed_m_s <= 0:
        errors.append(f"max_speed_m_s: {body.max_speed_m_s:g} is not > 0")

    if kind == "telepresence":
        if (body.target_m is None) == (body.target_id is None):
            errors.append("target_m: give a target point (target_m) or a body (target_id), one")
        if body.target_m is not None:
            _check_point(errors, "target_m", body.target_m, world, 0.0)
        if body.target_id is not None:
            if body.target_id not in world.bodies:
                errors.append(f"target_id: unknown body {body.target_id!r}")
            elif body.target_id == body.robot_id:
                errors.append(f"target_id: the robot {body.target_id!r} cannot face itself")
        if body.standoff_m is not None:
            diag = math.dist(world.module.min_m, world.module.max_m)
            if body.standoff_m <= 0:
                errors.append(f"standoff_m: {body.standoff_m:g} is not > 0")
            elif body.standoff_m > diag:
                errors.append(f"standoff_m: {body.standoff_m:g} m is more than the module's")
        _check_nonneg(errors, "duration_s", body.duration_s, True)
    elif kind == "transport":
        if body.payload_id is None:
            errors.append("payload_id: missing")
        elif body.payload_id not in world.payloads:
            errors.append(f"payload_id: unknown payload {body.payload_id!r}")
        elif body.payload_id in world.too_heavy:
            errors.append(f"payload_id: {world.too_heavy[body.payload_id]}")
        if body.destination_m is None:
            errors.append("destination_m: missing")
        else:
            _check_point(errors, "destination_m", body.destination_m, world, world.margin_m)
    elif kind == "goto":
        if body.position_m is None:
            errors.append("position_m: missing")
        else:
            _check_point(errors, "position_m", body.position_m, world, world.margin_m)
    elif kind == "dock":
        d = body.dock_id
        if d is not None and d != NEAREST and d not in world.docks:
            known = ", ".join(sorted(world.docks)) or "none"
            errors.append(f"dock_id: unknown dock {d!r} (known: {known}, or {NEAREST!r})")
        c = body.charge_to_soc
        if c is not None and not 0.0 < c <= 1.0:
            errors.append(f"charge_to_soc: {c:g} is not in (0, 1]")
    elif kind == "undock":
        if body.robot_id is None:
            errors.append("robot_id: an undock task names its robot")
    elif kind == "hold":
        _check_nonneg(errors, "duration_s", body.duration_s, False)
    elif kind == "recover":
        h = body.target_id
        if h is None or h not in world.robots:
            errors.append(f"target_id: a recovery names the robot to recover, not {h!r}")
        elif h == body.robot_id:
            errors.append(f"target_id: the robot {h!r} cannot recover itself")
        d = body.dock_id
        if d is not None and d != NEAREST and d not in world.docks:
            errors.append(f"dock_id: unknown dock {d!r}")
    if errors:
        raise TaskError(errors)
    return body


# ---------------------------------------------------------------------------
# The state machine
# ---------------------------------------------------------------------------


def check_transition(task_id: str, old: str, new: str) -> None:
    """Raise :class:`IllegalTransition` unless ``old -> new`` is allowed."""
    if old not in TRANSITIONS or new not in TRANSITIONS:
        raise IllegalTransition(f"task {task_id}: unknown state in {old} -> {new}")
    if new not in TRANSITIONS[old]:
        allowed = ", ".join(sorted(TRANSITIONS[old])) or "nothing: it is final"
        raise IllegalTransition(
            f"task {task_id}: {old} -> {new} is not allowed (from {old}: {allowed})"
        )


def new_task(
    task_id: str,
    body: wire.FleetTaskBody,
    now_s: float,
    request_id: str | None = None,
    source: str = "client",
    sim_time_s: float | None = None,
) -> wire.FleetTask:
    """A freshly submitted task: queued, one history entry."""
    entry = wire.FleetHistoryEntry(
        time_s=now_s, state="queued", sim_time_s=sim_time_s, reason="submitted"
    )
    return wire.FleetTask(
        task_id=task_id,
        kind=body.kind,
        state="queued",
        body=body,
        robot_id=None,
        request_id=request_id,
        source=source,
        created_s=now_s,
        updated_s=now_s,
        history=(entry,),
        history_total=1,
    )


_KEEP = object()


def advance(
    task: wire.FleetTask,
    state: str,
    now_s: float,
    *,
    robot_id: str | None | object = _KEEP,
    reason: str = "",
    sim_time_s: float | None = None,
    step: str | None = None,
) -> wire.FleetTask:
    """``task`` moved to ``state`` at ``now_s`` (wall, Unix s), with its history entry.

    ``robot_id`` defaults to the task's robot (None when put back in the queue);
    the state's timestamp is set (``assigned_s``, ``started_s``, ``ended_s``) and
    ``attempts`` counts assignments.

    Raises
    ------
    IllegalTransition
        When the state machine does not allow the change.
    """
    check_transition(task.task_id, task.state, state)
    robot = task.robot_id if robot_id is _KEEP else robot_id
    if state == "queued":
        robot = None
    entry = wire.FleetHistoryEntry(
        time_s=now_s,
        state=state,
        sim_time_s=sim_time_s,
        robot_id=robot,  # type: ignore[arg-type]
        reason=reason[: wire.MAX_STR_LEN],
    )
    history = (*task.history, entry)[-wire.MAX_FLEET_HISTORY :]
    kw: dict[str, object] = {}
    if state == "assigned":
        kw["assigned_s"] = now_s
        kw["attempts"] = task.attempts + 1
    elif state == "active":
        kw["started_s"] = now_s
    elif state in TERMINAL:
        kw["ended_s"] = now_s
    return wire.replace(
        task,
        state=state,
        robot_id=robot,
        reason=reason[: wire.MAX_STR_LEN],
        updated_s=now_s,
        step=""
        if state in TERMINAL or state == "queued"
        else (task.step if step is None else step),
        history=history,
        history_total=task.history_total + 1,
        **kw,
    )
