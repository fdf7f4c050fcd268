"""The docking manoeuvre (pure): port geometry and the phase machine of a ``dock`` task.

Geometry. A port is a point on a body and its outward unit axis (body frame,
:class:`cobot.vehicle.Port`). Two ports mate when their points meet and their
axes are opposed. For a target port with world point ``P`` and outward world
axis ``n``, and an own port at ``r`` with outward axis ``a`` (own body frame),
the *mating attitude* is the rotation closest to the robot's current attitude
``R0`` with ``R a = -n`` (the current attitude turned by the smallest rotation
that takes ``R0 a`` onto ``-n``: the turn about the port axis, the "yaw" about
it, is kept; that is the closest one because the angle of ``Rot(k, phi)
Rot(a, theta)`` with ``k`` perpendicular to ``a`` has ``cos(Theta / 2) =
cos(phi / 2) cos(theta / 2)``, smallest at ``theta = 0``). With that attitude the
body pose that puts the own port at ``P + g n`` (a gap ``g`` along the target's
axis) is ``p = P + g n - R r``: ``g = standoff_m`` is the standoff pose,
``g = 0`` the contact pose.

Phases (:class:`Docking`, one :meth:`Docking.step` per control tick):

``approach``
    fly to the standoff pose (own port on the target port's axis, ``standoff_m``
    out, axes opposed) at the normal speed; the target is an obstacle as usual.
``align``
    hold the standoff pose until the estimate is within ``align_tolerance_m`` and
    ``align_tolerance_rad`` of it for ``align_hold_s``.
``final``
    fly the contact pose at ``approach_speed_m_s`` with the own port armed, the
    target left out of the safety filter and the walls too (a dock's port sits
    close to its wall; the motion is slow and along the port axis).
``confirm``
    the final reference has arrived (or should have): wait ``confirm_timeout_s``
    for the coupling.
``backoff``
    an attempt failed (a ``contact`` event, or no coupling in time): disarm and
    retreat to the standoff pose at the approach speed.
``retry``
    back at the standoff: align again, then another final leg.
``docked`` / ``failed``
    the coupling was seen (``Event coupled`` or ``Sensors.coupling`` holding the
    target): done; or the attempts ran out (``1 + retries``): the goal failed and
    :attr:`DockingStep.fault` says why; the robot retreats to the standoff pose.

A moving target (a hulk drifting with its motors off, a payload a dead robot let
go at speed): given the target's velocity (constant: nothing pushes it) and the
time of its pose, every goal moves with it (:class:`robot_agent.autopilot.Goal`'s
``velocity_m_s``): the approach is planned in the target's frame, so the robot
matches the target's velocity at the standoff, and the last leg closes at the
approach speed *relative* to it. The target's rotation is not followed (a hulk
whose port turns by more than the coupling cone during the last leg is missed and
retried from a fresh pose).

Nothing here talks to the network: the agent feeds it the estimate, the
autopilot's goal state and what the simulator said, and flies the goals it
returns.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cobot import so3
from cobot.validators import direction as _unit
from cobot.vehicle import Port, Vehicle
from robot_agent.autopilot import Goal

Array = NDArray[np.float64]

PHASES = ("approach", "align", "final", "confirm", "backoff", "retry", "docked", "failed")


# ---------------------------------------------------------------------------
# Geometry
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class PortPose:
    """A port in the world: its point (m) and outward unit axis."""

    position_m: tuple[float, float, float]
    axis: tuple[float, float, float]

    @property
    def point(self) -> Array:
        return np.asarray(self.position_m, dtype=float)

    @property
    def normal(self) -> Array:
        return np.asarray(self.axis, dtype=float)


def _quat(q: ArrayLike, name: str) -> Array:
    a = np.asarray(q, dtype=float).reshape(-1)
    n = float(np.linalg.norm(a)) if a.shape == (4,) else 0.0
    if a.shape != (4,) or not math.isfinite(n) or n < 1e-9:
        raise ValueError(f"{name} must be a non-zero quaternion (w, x, y, z), got {q!r}")
    return a / n


def port_pose(body_position_m: ArrayLike, body_quat_wxyz: ArrayLike, port: Port) -> PortPose:
    """The world pose of ``port`` of a body at the given pose.

    Parameters
    ----------
    body_position_m : (3,) world position of the body frame's origin, m.
    body_quat_wxyz : (4,) body-to-world attitude.
    port : the port in the body frame.
    """
    r = so3.quat_to_rot(_quat(body_quat_wxyz, "body_quat_wxyz"))
    p = np.asarray(body_position_m, dtype=float) + r @ np.asarray(port.position_m, dtype=float)
    n = r @ _unit(port.axis, f"port {port.name!r} axis")
    return PortPose(tuple(map(float, p)), tuple(map(float, n)))  # type: ignore[arg-type]


def _perpendicular(a: Array, rotation: Array) -> Array:
    """A unit vector perpendicular to ``a``: the body axis least aligned with it, made
    orthogonal (deterministic in the body frame, whatever the world attitude)."""
    cols = rotation.T  # rows: the body axes in the world
    e = cols[int(np.argmin(np.abs(cols @ a)))]
    p = e - (e @ a) * a
    return p / np.linalg.norm(p)


def mating_rotation(
    target_axis: ArrayLike, own_port_axis: ArrayLike, current_quat_wxyz: ArrayLike
) -> Array:
    """The attitude closest to the current one that opposes the own port's axis to the
    target's: ``R (own axis) = -(target axis)``.

    Parameters
    ----------
    target_axis : (3,) the target port's outward axis, world frame.
    own_port_axis : (3,) the own port's outward axis, body frame.
    current_quat_wxyz : (4,) the robot's current attitude.

    Returns
    -------
    (3, 3) body-to-world rotation (the current one turned by the smallest rotation
    taking the own axis onto ``-target_axis``; a half turn about a body-fixed
    perpendicular when they point the same way).
    """
    r0 = so3.quat_to_rot(_quat(current_quat_wxyz, "current_quat_wxyz"))
    a = r0 @ _unit(own_port_axis, "own_port_axis")
    b = -_unit(target_axis, "target_axis")
    c = float(np.clip(a @ b, -1.0, 1.0))
    k = np.cross(a, b)
    s = float(np.linalg.norm(k))
    if s < 1e-12:
        if c > 0.0:
            return r0
        return so3.axis_angle_to_rot(_perpendicular(a, r0), math.pi) @ r0
    return so3.axis_angle_to_rot(k / s, math.atan2(s, c)) @ r0


def mating_pose(
    target: PortPose, own_port: Port, rotation: ArrayLike, gap_m: float = 0.0
) -> tuple[Array, Array]:
    """The body pose that puts ``own_port`` at ``gap_m`` out along the target port's axis.

    Parameters
    ----------
    target : the target port in the world.
    own_port : this robot's port (body frame).
    rotation : (3, 3) the attitude to take (usually :func:`mating_rotation`).
    gap_m : distance between the two port points along the target's axis, m
        (the standoff; 0 for contact).

    Returns
    -------
    position (3,) of the body frame's origin, m; quaternion (4,) (w, x, y, z).
    """
    if not (isinstance(gap_m, int | float) and math.isfinite(gap_m)):
        raise ValueError(f"gap_m must be a finite number, got {gap_m!r}")
    r = np.asarray(rotation, dtype=float)
    p = target.point + gap_m * target.normal - r @ np.asarray(own_port.position_m, dtype=float)
    return p, so3.rot_to_quat(r)


def rotation_to_mate(target: PortPose, port: Port, current_quat_wxyz: ArrayLike) -> float:
    """Angle (rad) the robot must turn for ``port`` to face ``target``."""
    r0 = so3.quat_to_rot(_quat(current_quat_wxyz, "current_quat_wxyz"))
    a = r0 @ _unit(port.axis, f"port {port.name!r} axis")
    return math.acos(float(np.clip(-(a @ target.normal), -1.0, 1.0)))


def choose_own_port(
    vehicle: Vehicle,
    target: PortPose,
    current_quat_wxyz: ArrayLike,
    target_kind: str,
    busy: Sequence[str] = (),
) -> str:
    """The own port to dock with when the task names none: ``bottom`` for a dock (when
    free), otherwise the free port that needs the least rotation (ties: first listed).

    Raises
    ------
    ValueError if the vehicle has no free port.
    """
    free = [p for p in vehicle.ports if p.name not in busy]
    if not free:
        have = [p.name for p in vehicle.ports]
        raise ValueError(f"port: no free port (ports {have}, coupled {list(busy)})")
    if target_kind == "dock" and any(p.name == "bottom" for p in free):
        return "bottom"
    return min(free, key=lambda p: rotation_to_mate(target, p, current_quat_wxyz)).name


def default_target_port(
    kind: str,
    vehicle: Vehicle | None,
    body_position_m: ArrayLike,
    body_quat_wxyz: ArrayLike,
    own_position_m: ArrayLike,
    busy: Sequence[str] = (),
) -> str:
    """The target's port when the task names none: a dock's ``dock``, a payload's
    ``grip``, a robot's free port nearest to ``own_position_m``.

    Raises
    ------
    ValueError if a robot target has no free port (or no vehicle to tell).
    """
    if kind == "dock":
        return "dock"
    if kind == "payload":
        return "grip"
    if vehicle is None:
        raise ValueError("target_port: the target's ports are not known")
    free = [p for p in vehicle.ports if p.name not in busy]
    if not free:
        raise ValueError(f"target_port: the target has no free port (coupled {list(busy)})")
    own = np.asarray(own_position_m, dtype=float)

    def dist(p: Port) -> float:
        return float(np.linalg.norm(port_pose(body_position_m, body_quat_wxyz, p).point - own))

    return min(free, key=dist).name


# ---------------------------------------------------------------------------
# The phase machine
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class DockingParams:
    """How a docking manoeuvre is flown (the task's fields and the fixed tolerances).

    Parameters
    ----------
    standoff_m : distance between the port points at the standoff pose, m.
    approach_speed_m_s : speed cap of the final leg and of the back-off, m/s.
    retries : attempts after the first.
    approach_tolerance_m, approach_tolerance_rad : when the standoff counts as reached.
    align_tolerance_m, align_tolerance_rad : what ``align`` waits for (1 cm, 1 deg).
    align_hold_s : how long the estimate must stay aligned, s.
    align_timeout_s : longest align; then the attempt counts as failed, s.
    approach_timeout_s : longest approach or back-off, s (then the task fails).
    confirm_timeout_s : longest wait for the coupling once the final leg is over, s.
    final_slack : the final leg may take this times its nominal time
        (``standoff / approach speed``) before ``confirm`` starts.
    """

    standoff_m: float = 0.5
    approach_speed_m_s: float = 0.05
    retries: int = 2
    approach_tolerance_m: float = 0.02
    approach_tolerance_rad: float = math.radians(2.0)
    align_tolerance_m: float = 0.01
    align_tolerance_rad: float = math.radians(1.0)
    align_hold_s: float = 0.3
    align_timeout_s: float = 20.0
    approach_timeout_s: float = 120.0
    confirm_timeout_s: float = 3.0
    final_slack: float = 1.5

    def __post_init__(self) -> None:
        for name in (
            "standoff_m",
            "approach_speed_m_s",
            "approach_tolerance_m",
            "approach_tolerance_rad",
            "align_tolerance_m",
            "align_tolerance_rad",
            "align_timeout_s",
            "approach_timeout_s",
            "confirm_timeout_s",
            "final_slack",
        ):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if not (isinstance(self.align_hold_s, int | float) and self.align_hold_s >= 0):
            raise ValueError(f"align_hold_s must be >= 0, got {self.align_hold_s!r}")
        if not (isinstance(self.retries, int) and 0 <= self.retries <= 20):
            raise ValueError(f"retries must be an integer in 0..20, got {self.retries!r}")


@dataclass(frozen=True)
class DockingStep:
    """What the agent does after one :meth:`Docking.step`.

    ``goal``: the autopilot goal to fly (``new_goal``: it changed this step, so
    hand it to the autopilot); ``armed``: arm the own port; ``ignore_target``:
    leave the target out of the safety filter; ``walls``: keep the wall
    constraints; ``state``: ``active`` | ``reached`` (coupled) | ``failed``;
    ``fault``: why it failed (or why the last attempt did), else None.
    """

    phase: str
    goal: Goal
    new_goal: bool
    armed: bool
    ignore_target: bool
    walls: bool
    state: str
    fault: str | None
    attempt: int


class Docking:
    """One dock task's phase machine (see the module docstring).

    Parameters
    ----------
    target_id, target_port : the body and port to dock to (for messages).
    target : the target port's world pose.
    own_port : this robot's port (body frame).
    current_quat_wxyz : the robot's attitude when the task starts: the mating
        attitude is the closest to it and stays fixed for the whole task.
    t_s : simulation time the task starts, s.
    params : DockingParams
    task_id : carried by every goal (the Status names it).
    target_velocity_m_s : (3,) the target's velocity (world, m/s), None: at rest.
    target_time_s : the sim time of ``target``'s pose (default ``t_s``), s.
    """

    def __init__(
        self,
        target_id: str,
        target_port: str,
        target: PortPose,
        own_port: Port,
        current_quat_wxyz: ArrayLike,
        t_s: float,
        params: DockingParams | None = None,
        task_id: str | None = None,
        target_velocity_m_s: ArrayLike | None = None,
        target_time_s: float | None = None,
    ) -> None:
        self.params = params or DockingParams()
        self.target_id = target_id
        self.target_port = target_port
        self.own_port = own_port
        self.task_id = task_id
        self.velocity_m_s: tuple[float, float, float] | None = None
        self.epoch_s = float(t_s if target_time_s is None else target_time_s)
        self._set_velocity(target_velocity_m_s)
        self._set_target(target, current_quat_wxyz)
        self.phase = "approach"
        self.attempt = 1
        self.fault: str | None = None
        self._since_s = float(t_s)
        self._aligned_since_s: float | None = None
        self._goal = self._standoff
        self._issued: Goal = self._standoff  # the agent starts with first_goal
        self._near = False  # the robot is (or was, when it failed) close to the target

    def _set_velocity(self, velocity_m_s: ArrayLike | None) -> None:
        if velocity_m_s is None:
            self.velocity_m_s = None
            return
        u = np.asarray(velocity_m_s, dtype=float).reshape(-1)
        if u.shape != (3,) or not np.all(np.isfinite(u)):
            raise ValueError(f"target_velocity_m_s must be 3 finite numbers, got {velocity_m_s!r}")
        self.velocity_m_s = tuple(map(float, u))  # type: ignore[assignment]

    def standoff_at(self, t_s: float) -> Array:
        """Where the standoff pose's position is at sim time ``t_s`` (it moves with a
        moving target), m."""
        if self.velocity_m_s is None:
            return self.standoff_position_m
        return self.standoff_position_m + np.asarray(self.velocity_m_s) * (t_s - self.epoch_s)

    def _set_target(self, target: PortPose, current_quat_wxyz: ArrayLike) -> None:
        p = self.params
        self.target = target
        self.rotation = mating_rotation(target.axis, self.own_port.axis, current_quat_wxyz)
        sp, sq = mating_pose(target, self.own_port, self.rotation, p.standoff_m)
        cp, cq = mating_pose(target, self.own_port, self.rotation, 0.0)
        self.standoff_position_m, self.contact_position_m = sp, cp
        pose: dict[str, object] = {"task_id": self.task_id, "hold_s": 0.0}
        if self.velocity_m_s is not None:
            pose.update(velocity_m_s=self.velocity_m_s, epoch_s=self.epoch_s)
        near = {"tolerance_m": p.approach_tolerance_m, "tolerance_rad": p.approach_tolerance_rad}
        spos = tuple(map(float, sp))
        squat = tuple(map(float, sq))
        self._standoff = Goal(spos, squat, **near, **pose)  # type: ignore[arg-type]
        slow = {"max_speed_m_s": p.approach_speed_m_s}
        self._backoff = Goal(spos, squat, **slow, **near, **pose)  # type: ignore[arg-type]
        self._contact = Goal(
            tuple(map(float, cp)),  # type: ignore[arg-type]
            tuple(map(float, cq)),  # type: ignore[arg-type]
            **slow,
            tolerance_m=min(p.align_tolerance_m, 0.005),
            tolerance_rad=p.align_tolerance_rad,
            **pose,
        )

    def update_target(
        self,
        target: PortPose,
        velocity_m_s: ArrayLike | None = None,
        time_s: float | None = None,
    ) -> bool:
        """A fresher pose of the target port (it may have drifted or turned since the
        task began), with its velocity and the time of the pose when it moves: taken
        while approaching or aligning, when the last leg is still to come (the mating
        attitude stays the closest to the one chosen); the next :meth:`step` hands the
        new standoff goal over. Returns whether it was taken."""
        if self.phase not in ("approach", "align", "retry"):
            return False
        self._set_velocity(velocity_m_s)
        if time_s is not None:
            self.epoch_s = float(time_s)
        self._set_target(target, so3.rot_to_quat(self.rotation))
        self._goal = self._standoff
        self._aligned_since_s = None
        return True

    @property
    def first_goal(self) -> Goal:
        """The goal to start with (the standoff pose)."""
        return self._standoff

    @property
    def standoff_goal(self) -> Goal:
        return self._standoff

    @property
    def contact_goal(self) -> Goal:
        return self._contact

    @property
    def done(self) -> bool:
        return self.phase in ("docked", "failed")

    def _to(self, phase: str, t_s: float, goal: Goal | None = None) -> None:
        self.phase = phase
        self._since_s = t_s
        self._aligned_since_s = None
        if goal is not None:
            self._goal = goal

    def _attempt_failed(self, t_s: float, why: str) -> None:
        self.fault = f"dock {self.target_id}/{self.target_port} attempt {self.attempt}: {why}"
        if self.attempt > self.params.retries:
            tries = self.attempt
            self.fault = (
                f"dock {self.target_id}/{self.target_port}: failed after {tries} "
                f"attempt{'s' if tries != 1 else ''}, last: {why}"
            )
            self._near = self.phase in ("final", "confirm", "backoff")
            self._to("failed", t_s, self._backoff)
            return
        self.attempt += 1
        if self.phase in ("align", "retry"):
            self._to("retry", t_s)  # still at the standoff: just align again
        else:
            self._to("backoff", t_s, self._backoff)

    def _aligned(self, t_s: float, position_m: Array, rotation: Array) -> bool:
        p = self.params
        pe = float(np.linalg.norm(position_m - self.standoff_at(t_s)))
        ae = so3.rotation_angle(self.rotation.T @ rotation)
        if pe <= p.align_tolerance_m and ae <= p.align_tolerance_rad:
            if self._aligned_since_s is None:
                self._aligned_since_s = t_s
            return t_s - self._aligned_since_s >= p.align_hold_s - 1e-9
        self._aligned_since_s = None
        return False

    def step(
        self,
        t_s: float,
        position_m: ArrayLike,
        quat_wxyz: ArrayLike,
        goal_state: str,
        coupled: bool = False,
        contact: str | None = None,
    ) -> DockingStep:
        """Advance the machine by one control tick.

        Parameters
        ----------
        t_s : simulation time, s.
        position_m, quat_wxyz : the robot's estimated pose (body frame origin).
        goal_state : the autopilot's state of the goal handed over last
            (``reached`` once it holds there).
        coupled : the simulator reports this robot coupled to the target.
        contact : the reason of a ``contact`` event with the target this tick, or None.
        """
        p = self.params
        t = float(t_s)
        dt = t - self._since_s
        if coupled and self.phase != "docked":
            self.fault = None
            self._to("docked", t)
        elif self.phase == "approach":
            if goal_state == "reached":
                self._to("align", t)
            elif dt > p.approach_timeout_s:
                self.fault = (
                    f"dock {self.target_id}/{self.target_port}: the standoff pose was not "
                    f"reached in {p.approach_timeout_s:g} s"
                )
                self._to("failed", t)
        elif self.phase in ("align", "retry"):
            r = so3.quat_to_rot(_quat(quat_wxyz, "quat_wxyz"))
            if self._aligned(t, np.asarray(position_m, dtype=float), r):
                self._to("final", t, self._contact)
            elif dt > p.align_timeout_s:
                self._attempt_failed(
                    t,
                    f"not within {p.align_tolerance_m * 100:g} cm / "
                    f"{math.degrees(p.align_tolerance_rad):g} deg of the standoff pose "
                    f"in {p.align_timeout_s:g} s",
                )
        elif self.phase in ("final", "confirm"):
            nominal = p.standoff_m / p.approach_speed_m_s
            if contact is not None:
                self._attempt_failed(t, f"contact without coupling ({contact})")
            elif self.phase == "final" and (
                goal_state == "reached" or dt > p.final_slack * nominal
            ):
                self._to("confirm", t)
            elif self.phase == "confirm" and dt > p.confirm_timeout_s:
                self._attempt_failed(
                    t, f"no coupling within {p.confirm_timeout_s:g} s at the contact pose"
                )
        elif self.phase == "backoff":
            if goal_state == "reached":
                self._to("retry", t)
            elif dt > p.approach_timeout_s:
                self.fault = (
                    f"dock {self.target_id}/{self.target_port}: the back-off to the standoff "
                    f"was not done in {p.approach_timeout_s:g} s"
                )
                self._near = True
                self._to("failed", t, self._backoff)
        goal = self._goal
        new = goal is not self._issued
        self._issued = goal
        near = self.phase in ("final", "confirm", "backoff", "docked") or (
            self.phase == "failed" and self._near
        )
        state = {"docked": "reached", "failed": "failed"}.get(self.phase, "active")
        return DockingStep(
            phase=self.phase,
            goal=goal,
            new_goal=new,
            armed=self.phase in ("final", "confirm"),
            ignore_target=near,
            walls=not near,
            state=state,
            fault=self.fault,
            attempt=self.attempt,
        )


__all__ = [
    "PHASES",
    "Docking",
    "DockingParams",
    "DockingStep",
    "PortPose",
    "choose_own_port",
    "default_target_port",
    "mating_pose",
    "mating_rotation",
    "port_pose",
    "rotation_to_mate",
]
