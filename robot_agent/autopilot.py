"""One robot's flight computer: goals -> reference -> controller -> safety -> allocator.

The :class:`Autopilot` composes the pure pieces of this package (as rotorpy's
environment composes vehicle, controller and trajectory) and keeps the little
state they need between ticks: the goal queue, the planned reference, the
robust controller's integrator and the allocator's cached factorisation. The
same object runs in-process (``cobot validate``) and inside the agent process
(``cobot agent``), so both give the same commands for the same sensor data.

Each :meth:`Autopilot.update` (one control period):

1. goal bookkeeping: the current goal counts as *reached* once the estimate
   has stayed inside its tolerances for its hold time; then the next queued
   goal starts (not before its ``not_before_s``), planned from the current
   reference so the reference never jumps;
2. the reference at ``t`` (a feasible trajectory, or the raw goal as a step
   when ``reference="step"``, the paper's validation setting);
3. the controller (the paper's, or the robust variant) gives a body wrench;
4. its force is turned back into the commanded world acceleration
   ``p = R F / m`` and passed through the decentralised safety filter
   (neighbours, walls and sensed obstacles: crew members, which the robot alone
   keeps clear of), then ``F = m R^T p_safe``;
5. the allocator turns the wrench into rotor commands within ``|u| <= 1``;
   the robust controller's anti-windup sees what was achieved.

Stacks (:meth:`Autopilot.set_vehicle` with an :class:`cobot.vehicle.Assembly`):
the state in, the goals and the estimate out are those of the body frame's
origin (the leader's own frame); when the body's centre of mass ``c`` is not at
that origin, the controller, the reference and the safety filter work on the
centre of mass (``p_c = p + R c``, ``v_c = v + R (omega x c)``; a goal's
``p + R_goal c``). A change of body in flight re-plans the current goal (or
the hold) from the current reference moved to the new centre of mass, so the
reference stays continuous. :meth:`Autopilot.observe` runs only the estimator
(a stack member that does not fly), :meth:`Autopilot.retarget` changes the
current goal's target without counting a new goal (the docking phases).
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cobot import so3
from cobot.attainable import analyse
from cobot.motion import REFERENCE_MAX_SPEED_M_S, REFERENCE_TRAJECTORY_MARGIN
from cobot.scenario import ModuleBox
from cobot.state import Reference, RigidBodyState, _trusted_reference
from cobot.vec3 import M3, V3, rows3
from cobot.vehicle import Assembly, Vehicle
from robot_agent.allocation import AllocationResult, Allocator, PlaneConstraint
from robot_agent.control import (
    ControllerParams,
    IntegralState,
    PaperGainsFloats,
    RobustParams,
    integral_update,
    nominal_equivalent_wrench,
    paper_wrench_floats,
    robust_control,
)
from robot_agent.estimator import EstimatorParams, StateEstimator
from robot_agent.safety import SafetyParams, SafetyResult, safe_acceleration_floats, wall_limits
from robot_agent.trajectory import (
    Trajectory,
    TrajectoryLimits,
    limits_from_vehicle,
    plan,
    plan_hold,
    plan_moving,
    reference_from_state,
)

Array = NDArray[np.float64]
#: A hold's plan starts this long before the tick that plans it (see Autopilot._plan_hold).
_HOLD_LEAD_S = 1e-9
ControllerKind = Literal["paper", "robust"]


@dataclass(frozen=True)
class Goal:
    """A pose to reach and hold (world frame).

    A goal with ``velocity_m_s`` moves: it is at ``position_m`` at sim time
    ``epoch_s`` and at ``position_m + v (t - epoch_s)`` at ``t`` (a docking standoff
    on a drifting target); the autopilot plans it relative to a frame moving at
    ``v`` and, once there, flies along at ``v`` (the target's velocity matched).
    """

    position_m: tuple[float, float, float]
    quat_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    max_speed_m_s: float | None = None
    tolerance_m: float = 0.05
    tolerance_rad: float = math.radians(5.0)
    hold_s: float = 0.5
    not_before_s: float = 0.0
    task_id: str | None = None
    velocity_m_s: tuple[float, float, float] | None = None
    epoch_s: float = 0.0

    def position_at(self, t_s: float) -> tuple[float, float, float]:
        """Where the goal is at sim time ``t_s`` (a fixed goal: ``position_m``), m."""
        u = self.velocity_m_s
        if u is None:
            return self.position_m
        d = t_s - self.epoch_s
        p = self.position_m
        return (p[0] + u[0] * d, p[1] + u[1] * d, p[2] + u[2] * d)

    def __post_init__(self) -> None:
        if self.velocity_m_s is not None:
            u = tuple(map(float, self.velocity_m_s))
            if len(u) != 3 or not all(map(math.isfinite, u)) or not math.isfinite(self.epoch_s):
                raise ValueError(
                    f"goal velocity_m_s must be 3 finite numbers and epoch_s finite, got "
                    f"{self.velocity_m_s!r} at {self.epoch_s!r}"
                )
        p = np.asarray(self.position_m, dtype=float)
        q = np.asarray(self.quat_wxyz, dtype=float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"goal position_m must be 3 finite numbers, got {self.position_m!r}")
        if q.shape != (4,) or not np.all(np.isfinite(q)) or abs(np.linalg.norm(q) - 1) > 1e-3:
            raise ValueError(f"goal quat_wxyz must be a unit quaternion, got {self.quat_wxyz!r}")
        for name in ("tolerance_m", "tolerance_rad"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"goal {name} must be > 0, got {v!r}")
        for name in ("hold_s", "not_before_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"goal {name} must be >= 0, got {v!r}")
        if self.max_speed_m_s is not None and not (self.max_speed_m_s > 0):
            raise ValueError(f"goal max_speed_m_s must be > 0, got {self.max_speed_m_s!r}")

    @property
    def rotation(self) -> Array:
        return self._rotation.copy()

    @property
    def _rotation(self) -> Array:
        # computed once per goal: the autopilot reads it every tick
        r = self.__dict__.get("_rot")
        if r is None:
            r = so3.quat_to_rot(np.asarray(self.quat_wxyz, dtype=float))
            object.__setattr__(self, "_rot", r)
        return r

    @property
    def _rotation_rows(self) -> M3:
        r = self.__dict__.get("_rot_rows")
        if r is None:
            r = rows3(self._rotation)
            object.__setattr__(self, "_rot_rows", r)
        return r


@dataclass(frozen=True)
class Obstacles:
    """Sensed bodies the robot alone keeps clear of (crew members), world frame.

    Attributes
    ----------
    positions_m : (J, 3) centres, m
    velocities_m_s : (J, 3) velocities, m/s
    radii_m : (J,) radii of the spheres that hold them, m
    """

    positions_m: Array
    velocities_m_s: Array
    radii_m: Array

    def __post_init__(self) -> None:
        p = np.asarray(self.positions_m, dtype=float).reshape(-1, 3)
        v = np.asarray(self.velocities_m_s, dtype=float).reshape(-1, 3)
        r = np.asarray(self.radii_m, dtype=float).reshape(-1)
        if not (len(p) == len(v) == len(r)):
            raise ValueError(
                f"obstacles: {len(p)} positions, {len(v)} velocities and {len(r)} radii differ"
            )
        if not (np.isfinite(p).all() and np.isfinite(v).all() and np.isfinite(r).all()):
            raise ValueError("obstacles: positions, velocities and radii must be finite")
        if (r <= 0).any():
            raise ValueError(f"obstacles: radii_m must be > 0, got {r.tolist()}")
        object.__setattr__(self, "positions_m", p)
        object.__setattr__(self, "velocities_m_s", v)
        object.__setattr__(self, "radii_m", r)

    def __len__(self) -> int:
        return len(self.radii_m)


@dataclass(frozen=True)
class AutopilotParams:
    """How the autopilot flies. Gains are natural frequencies and damping ratios;
    the controllers derive their gains from them and the body's mass and inertia."""

    controller: ControllerKind = "paper"
    position_omega_n_rad_s: float = 0.8
    position_damping_ratio: float = 1.0
    attitude_omega_n_rad_s: float = 2.0
    attitude_damping_ratio: float = 1.0
    allocation: str = "preserve_direction"
    reference: Literal["trajectory", "step"] = "trajectory"
    # share of the attainable force the reference may use, its cruise speed cap (m/s)
    trajectory_margin: float = REFERENCE_TRAJECTORY_MARGIN
    max_speed_m_s: float = REFERENCE_MAX_SPEED_M_S
    max_angular_speed_rad_s: float = 1.0
    clearance_m: float = 0.1  # kept between two robots' envelopes and to the walls
    # kept between the robot's envelope and a sensed obstacle's sphere (a crew member):
    # 0.25 + 0.25 + 0.1 m stays well inside a telepresence standoff of 1 m
    obstacle_clearance_m: float = 0.1
    safety: bool = True  # the decentralised safety filter (neighbours, walls)
    # Share of the attainable force the filter may command: above the reference's
    # share, so it can brake harder than any reference asks, and a quarter of the
    # wrench budget stays with the attitude loop (see robot_agent.safety).
    safety_margin: float = 0.75
    integral_pole_ratio: float = 0.5  # robust controller only
    # With noisy sensors, a hold that starts before any goal follows the filtered
    # estimate this long (s of sim time): the first estimate is one raw reading (the
    # paper's 5 deg per axis can tilt it 15 deg), and holding that would turn the
    # robot by the reading's error.
    initial_hold_settle_s: float = 2.0
    # Planar mode (an air-bearing table): goals on the table, wrenches in its plane,
    # no floor or ceiling walls. None: free flight in 3-D.
    plane: PlaneConstraint | None = None

    def __post_init__(self) -> None:
        if self.controller not in ("paper", "robust"):
            raise ValueError(f"controller must be 'paper' or 'robust', got {self.controller!r}")
        if self.reference not in ("trajectory", "step"):
            raise ValueError(f"reference must be 'trajectory' or 'step', got {self.reference!r}")
        c = self.obstacle_clearance_m
        if not (isinstance(c, int | float) and math.isfinite(c) and c >= 0):
            raise ValueError(f"obstacle_clearance_m must be a finite number >= 0, got {c!r}")
        if self.allocation not in (
            "preserve_direction",
            "torque_priority",
            "least_squares",
            "clip",
        ):
            raise ValueError(f"allocation: unknown strategy {self.allocation!r}")


@dataclass(frozen=True)
class AutopilotOutput:
    """What one update decided (commands for the motors plus telemetry)."""

    commands: Array  # (N,) within |u| <= 1
    wrench: Array  # (6,) requested of the allocator (after the safety filter)
    allocation: AllocationResult
    reference: Reference
    position_error_m: float  # estimate vs the current goal (or the hold point)
    attitude_error_rad: float
    goal_state: str  # none | active | reached
    goal_seq: int  # 1-based index of the current goal among all accepted; 0: none
    goal: Goal | None
    safety_active: bool
    min_neighbour_distance_m: float
    estimate: RigidBodyState  # the state the autopilot used (filtered when noisy)

    @property
    def saturation(self) -> float:
        """Largest |u_i| the allocator used (1 = some rotor at its limit)."""
        return float(min(1.0, np.max(np.abs(self.commands)))) if self.commands.size else 0.0


@dataclass
class _GoalTracker:
    goal: Goal | None = None
    seq: int = 0
    inside_since_s: float | None = None
    reached: bool = False
    queue: deque[Goal] = field(default_factory=deque)
    retarget: bool = False  # the next goal replaces the current one under its number


def envelope_radius_m(vehicle: Vehicle) -> float:
    """Radius of the sphere around the body origin that holds the envelope cylinder."""
    return math.hypot(vehicle.radius_m, vehicle.height_m / 2.0)


class Autopilot:
    """Flies one body (a robot, or a stack as one vehicle) to its goals.

    Parameters
    ----------
    vehicle : the body it controls: a :class:`Vehicle`, or an :class:`Assembly`
        with a ``radius_m`` given (stacks; the docking issue).
    params : AutopilotParams
    module : the module box (for the wall constraints), or None for no walls.
    radius_m : envelope radius for the safety filter (default from ``vehicle``).
    control_period_s : the period of :meth:`update` calls (integrator step).
    sensor_noise : the sensors' noise figures; noisy sensors are filtered by a
        :class:`robot_agent.estimator.StateEstimator` fed the achieved wrench.

    ``last_safety``: the safety filter's result of the last update (None when it did
    not run), for the blocked diagnosis (``robot_agent.blocked``).
    """

    last_safety: SafetyResult | None = None

    def __init__(
        self,
        vehicle: Vehicle | Assembly,
        params: AutopilotParams | None = None,
        module: ModuleBox | None = None,
        radius_m: float | None = None,
        control_period_s: float = 0.01,
        sensor_noise: EstimatorParams | None = None,
    ) -> None:
        self.params = params or AutopilotParams()
        self.module = module
        self.control_period_s = float(control_period_s)
        if radius_m is None:
            if not isinstance(vehicle, Vehicle):
                raise ValueError("radius_m is needed for an assembly")
            radius_m = envelope_radius_m(vehicle)
        self.radius_m = float(radius_m)
        self._tracker = _GoalTracker()
        self._trajectory: Trajectory | None = None
        self._hold_goal: Goal | None = None
        self._settle_until_s: float | None = None  # see AutopilotParams.initial_hold_settle_s
        self._integral = IntegralState.zero()
        # The estimator filters noisy sensors; with noise-free sensors (or none
        # given) the measurement is used as it is.
        self._noise = sensor_noise
        self.estimator: StateEstimator | None = None
        self._last_achieved: Array | None = None
        self._com: Array | None = None  # the body's centre of mass when not at the origin
        self._replan: Array | None = None  # vehicle changed in flight: move by this, re-plan
        self._t_last: float | None = None
        self._stuck_wrench: Array | None = None  # what failed rotors push regardless (6,)
        self._table_z, self._table_n = 0.0, 0  # planar mode: the body's height, its samples
        self.set_vehicle(vehicle, self.radius_m)

    # -- configuration ------------------------------------------------------
    def set_vehicle(self, vehicle: Vehicle | Assembly, radius_m: float | None = None) -> None:
        """(Re)build gains, limits and the allocator for a body (e.g. after docking).

        Parameters
        ----------
        vehicle : the body now flown: a robot's :class:`Vehicle` or a stack's
            :class:`Assembly` (in the frame of the robot whose state is given).
        radius_m : the body's envelope radius about its centre of mass for the
            safety filter (needed for an assembly; default: a vehicle's envelope).

        In flight (after an update) the current goal, or the hold, is re-planned at
        the next update from the current reference moved to the new centre of
        mass, within the new body's limits: the reference does not jump.
        """
        if radius_m is None:
            if not isinstance(vehicle, Vehicle):
                raise ValueError("radius_m is needed for an assembly")
            radius_m = envelope_radius_m(vehicle)
        if not (math.isfinite(radius_m) and radius_m > 0):
            raise ValueError(f"radius_m must be finite and > 0, got {radius_m!r}")
        old = np.zeros(3) if self._com is None else self._com
        com = vehicle.mass.com
        self._com = None if not np.any(com) else com.copy()
        if self._t_last is not None:
            shift = (np.zeros(3) if self._com is None else self._com) - old
            self._replan = shift if self._replan is None else self._replan + shift
        self.radius_m = float(radius_m)
        p = self.params
        self.vehicle = vehicle
        self.mass = vehicle.mass
        self.effectiveness = vehicle.effectiveness()
        if self._noise is not None and not self._noise.passthrough:
            if self.estimator is None:
                self.estimator = StateEstimator(vehicle.mass, self._noise)
            else:
                self.estimator.set_mass(vehicle.mass)
        self.allocator = Allocator(self.effectiveness)
        self._stuck_wrench = None  # a new body: the caller re-declares its failed rotors
        self.gains = ControllerParams.from_mass_properties(
            vehicle.mass,
            p.position_omega_n_rad_s,
            p.position_damping_ratio,
            p.attitude_omega_n_rad_s,
            p.attitude_damping_ratio,
        )
        self._gains_f = PaperGainsFloats.of(self.gains)
        self.limits = limits_from_vehicle(
            vehicle, p.trajectory_margin, p.max_speed_m_s, p.max_angular_speed_rad_s
        )
        self.robust = RobustParams.from_mass_properties(
            vehicle.mass,
            p.position_omega_n_rad_s,
            p.position_damping_ratio,
            p.attitude_omega_n_rad_s,
            p.attitude_damping_ratio,
            integral_pole_ratio=p.integral_pole_ratio,
            excitation_acceleration_m_s2=self.limits.max_acceleration_m_s2,
        )
        # A known change of body (docking) replaces what was identified about the old one.
        self._integral = IntegralState(self._integral.position_m_s, self._integral.attitude_s)
        att = analyse(self.effectiveness)
        self.max_acceleration_m_s2 = att.F_max / vehicle.mass.mass_kg
        self.safety = SafetyParams(
            safety_distance_m=2.0 * self.radius_m + p.clearance_m,
            wall_margin_m=self.radius_m + p.clearance_m,
            max_acceleration_m_s2=p.safety_margin * self.max_acceleration_m_s2,
        )
        self._box = (
            None if self.module is None else np.array([self.module.min_m, self.module.max_m])
        )
        if self._box is not None and p.plane is not None:
            self._box = p.plane.filter_box(self._box)
        # The walls as the filter uses them (checked once, not every tick).
        self._walls = (
            None if self._box is None else wall_limits(self._box, self.safety.wall_margin_m)
        )

    def set_rotor_faults(
        self, failed: Iterable[int], outputs: Mapping[int, float] | None = None
    ) -> None:
        """Fly without the rotors ``failed`` (columns of the current effectiveness).

        Their columns leave the allocation (command 0, PX4's way), and a rotor that
        still pushes (``outputs[i]``, command units: stuck at a command) is a known
        wrench ``a_i c_i``: the others are asked for the request minus it, and the
        estimator is told the sum. A body change (:meth:`set_vehicle`) clears this.
        """
        idx = tuple(sorted({int(i) for i in failed}))
        self.allocator.set_failed(idx)
        stuck = {int(i): float(c) for i, c in (outputs or {}).items() if i in idx and c != 0.0}
        if not stuck:
            self._stuck_wrench = None
            return
        for c in stuck.values():
            if not (math.isfinite(c) and abs(c) <= 1.0):
                raise ValueError(f"a failed rotor's output must be within [-1, 1], got {c!r}")
        cols = list(stuck)
        self._stuck_wrench = self.effectiveness[:, cols] @ np.array([stuck[i] for i in cols])

    # -- goals -----------------------------------------------------------------
    @property
    def goal(self) -> Goal | None:
        return self._tracker.goal

    @property
    def goal_seq(self) -> int:
        return self._tracker.seq

    @property
    def queued(self) -> tuple[Goal, ...]:
        return tuple(self._tracker.queue)

    def goto(self, goal: Goal, queue: bool = False) -> int:
        """Replace the goals by ``goal`` (or append it with ``queue=True``).

        Returns the goal's sequence number (1-based, over all goals accepted).
        """
        tr = self._tracker
        if queue and (tr.goal is not None or tr.queue):
            tr.queue.append(goal)
            return tr.seq + len(tr.queue)
        tr.queue.clear()
        tr.queue.append(goal)
        tr.goal = None  # started at the next update (so it is planned at that time)
        return tr.seq + 1

    def hold(self) -> None:
        """Drop every goal and hold: brake to rest where the reference is."""
        tr = self._tracker
        tr.queue.clear()
        tr.goal = None
        tr.reached = False
        tr.retarget = False
        self._hold_goal = None
        self._trajectory = None  # re-planned as a hold at the next update
        self._replan = None

    def retarget(self, goal: Goal) -> int:
        """Fly to ``goal`` instead of the current goal, under the current goal's number
        (one task in several legs, e.g. docking); the queue is dropped. Without a
        current goal this is :meth:`goto`. Returns the goal's sequence number."""
        tr = self._tracker
        if tr.goal is None and not tr.queue:
            return self.goto(goal)
        same = tr.goal is not None
        tr.queue.clear()
        tr.queue.append(goal)
        tr.goal = None
        tr.retarget = same
        return tr.seq if same else tr.seq + 1

    def observe(self, t_s: float, state: RigidBodyState) -> RigidBodyState:
        """Only estimate (no goals, no commands): for a stack member whose motors the
        leader commands. Returns the estimate of the body frame's origin; tell the
        estimator what the rotors then do with :meth:`applied`."""
        if not math.isfinite(t_s):
            raise ValueError(f"t_s must be finite, got {t_s!r}")
        if self.estimator is not None:
            state = self.estimator.update(t_s, state, self._last_achieved)
        if self.params.plane is not None:
            state = self._table_state(state)
        self._t_last = float(t_s)
        return state

    def applied(self, wrench: ArrayLike | None) -> None:
        """The (6,) body wrench about the centre of mass held until the next
        :meth:`observe` or :meth:`update` (None: unknown)."""
        self._last_achieved = None if wrench is None else np.asarray(wrench, dtype=float)

    def cancel(self, task_id: str | None = None) -> bool:
        """Cancel the goal(s) of ``task_id`` (or everything) and hold. True if any went."""
        tr = self._tracker
        if task_id is None:
            had = tr.goal is not None or bool(tr.queue)
            self.hold()
            return had
        hit = tr.goal is not None and tr.goal.task_id == task_id
        before = len(tr.queue)
        tr.queue = deque(g for g in tr.queue if g.task_id != task_id)
        if hit:
            queue = tr.queue
            self.hold()
            tr.queue = queue
        return hit or len(tr.queue) != before

    # -- the control step ----------------------------------------------------
    def update(
        self,
        t_s: float,
        state: RigidBodyState,
        neighbour_positions_m: ArrayLike | None = None,
        neighbour_velocities_m_s: ArrayLike | None = None,
        walls: bool = True,
        obstacles: Obstacles | None = None,
    ) -> AutopilotOutput:
        """One control period at simulation time ``t_s`` from the estimated ``state``.

        Parameters
        ----------
        t_s : simulation time, s.
        state : the robot's measured state (its sensors; of the body frame's origin);
            filtered by the estimator when the autopilot was given noisy ``sensor_noise``.
        neighbour_positions_m, neighbour_velocities_m_s : (K, 3) other robots as
            last heard (K may be 0).
        walls : keep the module's walls in the safety filter (off for the last leg
            of a docking manoeuvre, whose target may sit near a wall).
        obstacles : sensed bodies that do not take part (crew members), kept clear
            of by ``radius_m + obstacle radius + obstacle_clearance_m``; they stay
            in the filter whatever ``walls`` says.
        """
        if not math.isfinite(t_s):
            raise ValueError(f"t_s must be finite, got {t_s!r}")
        if self.estimator is not None:
            state = self.estimator.update(t_s, state, self._last_achieved)
        if self.params.plane is not None:
            state = self._table_state(state)
        self._t_last = float(t_s)
        est = state
        state = self._at_com(est)  # what the controller flies: the centre of mass
        self._advance_goals(t_s, state)
        ref, ref_f = self._reference(t_s, state)
        # The state as floats, the rotation once: the per-tick path works on floats
        # (a numpy call on a 3-vector costs ~1 us).
        pos = tuple(state.position_m.tolist())
        vel = tuple(state.velocity_m_s.tolist())
        rot = so3.quat_to_rot_floats(state.quat_wxyz.tolist())
        if self.params.controller == "robust":
            wrench = robust_control(state, ref, self._integral, self.robust)
        else:
            om = tuple(state.omega_rad_s.tolist())
            wrench = np.array(paper_wrench_floats(pos, vel, rot, om, ref_f, self._gains_f))
        requested = wrench
        # The mass that turned the commanded acceleration into force (identified or nominal).
        mass_kg = (
            self._integral.mass_kg(self.robust)
            if self.params.controller == "robust"
            else self.mass.mass_kg
        )
        wrench, active, dmin = self._filter(
            pos,
            vel,
            rot,
            wrench,
            neighbour_positions_m,
            neighbour_velocities_m_s,
            mass_kg,
            walls,
            obstacles,
        )
        if self.params.plane is not None:  # the table carries the rest
            wrench = self.params.plane.project(wrench, rot)
        stuck = self._stuck_wrench
        if stuck is None:
            result = self.allocator.allocate(wrench, self.params.allocation)
            achieved = result.achieved
        else:  # a stuck rotor's push is given: the others make up the rest
            result = self.allocator.allocate(wrench - stuck, self.params.allocation)
            achieved = result.achieved + stuck
        if self.params.controller == "robust":
            # Anti-windup compares the controller's own request with what the rotors
            # deliver, so the filter's acceleration bound counts as saturation too.
            self._integral = integral_update(
                self._integral,
                state,
                ref,
                self.robust,
                self.control_period_s,
                requested,
                achieved,
            )
        self._last_achieved = achieved
        if self.params.controller == "robust":
            # The estimator models the nominal body: give it the wrench under which
            # that body moves as the adapted model (m_hat, c_hat) predicts.
            self._last_achieved = nominal_equivalent_wrench(achieved, self._integral, self.robust)
        if self._tracker.goal is not None:
            pe, ae = self._errors(est.position_m.tolist(), rot, self._tracker.goal, t_s)
        else:  # the hold is of the centre of mass
            pe, ae = self._errors(pos, rot, self._hold_goal)
        self._update_reached(t_s, pe, ae)
        return AutopilotOutput(
            commands=np.clip(result.commands, -1.0, 1.0),
            wrench=wrench,
            allocation=result,
            reference=ref,
            position_error_m=pe,
            attitude_error_rad=ae,
            goal_state=self.goal_state,
            goal_seq=self._tracker.seq,
            goal=self._tracker.goal,
            safety_active=active,
            min_neighbour_distance_m=dmin,
            estimate=est,
        )

    def _at_com(self, state: RigidBodyState) -> RigidBodyState:
        """The state of the centre of mass from that of the body frame's origin."""
        c = self._com
        if c is None:
            return state
        r = state.rotation
        return RigidBodyState(
            state.position_m + r @ c,
            state.velocity_m_s + r @ np.cross(state.omega_rad_s, c),
            state.quat_wxyz,
            state.omega_rad_s,
        )

    def _goal_point(self, goal: Goal) -> tuple[float, float, float] | Array:
        """Where the centre of mass is when the body frame is at ``goal``."""
        if self._com is None:
            return goal.position_m
        return np.asarray(goal.position_m, dtype=float) + goal._rotation @ self._com

    @property
    def goal_state(self) -> str:
        tr = self._tracker
        if tr.goal is None:
            return "none"
        return "reached" if tr.reached else "active"

    # -- internals -----------------------------------------------------------
    def _advance_goals(self, t_s: float, state: RigidBodyState) -> None:
        tr = self._tracker
        if self._trajectory is None:
            self._replan = None  # nothing planned yet: planned from the state anyway
        if self._trajectory is None and tr.goal is None and not tr.queue:
            # First update or after hold(): brake to rest from the estimate.
            self._plan_hold(reference_from_state(state), t_s)
            if self._settle_until_s is None:  # the very first update
                noisy = self.estimator is not None
                self._settle_until_s = t_s + (self.params.initial_hold_settle_s if noisy else 0.0)
            return
        if (
            tr.goal is None
            and not tr.queue
            and self._settle_until_s is not None
            and t_s < self._settle_until_s
            and self._hold_goal is not None
        ):
            # Holding from the start while the estimate converges: hold the estimate.
            self._plan_hold(reference_from_state(state), t_s)
            return
        if self._replan is not None and self._trajectory is not None:
            # The body changed in flight: carry on from the current reference, moved
            # to the new centre of mass, within the new limits.
            start = _shift_reference(self._trajectory.at(t_s), self._replan)
            self._replan = None
            self._plan_hold(start, t_s)
            g = tr.goal
            if g is not None:
                self._trajectory = self._plan_goal(start, g, t_s)
                self._hold_goal = None
        ready = tr.goal is None or tr.reached
        if ready and tr.queue and t_s >= tr.queue[0].not_before_s:
            goal = tr.queue.popleft()
            if self.params.plane is not None:
                goal = self._on_table(goal, state)
            start = (
                self._trajectory.at(t_s)
                if self._trajectory is not None
                else reference_from_state(state)
            )
            self._trajectory = self._plan_goal(start, goal, t_s)
            seq = tr.seq if tr.retarget else tr.seq + 1
            tr.goal, tr.seq, tr.reached, tr.inside_since_s = goal, seq, False, None
            tr.retarget = False
            self._hold_goal = None

    def _plan_goal(self, start: Reference, goal: Goal, t_s: float) -> Trajectory:
        """The plan from ``start`` to ``goal`` (a moving goal: in its moving frame)."""
        limits: TrajectoryLimits = self.limits.with_max_speed(goal.max_speed_m_s)
        if goal.velocity_m_s is None:
            return plan(start, self._goal_point(goal), goal.quat_wxyz, limits, t_s)
        return plan_moving(
            start,
            self._goal_point(goal),
            goal.quat_wxyz,
            goal.velocity_m_s,
            goal.epoch_s,
            limits,
            t_s,
        )

    def _table_state(self, state: RigidBodyState) -> RigidBodyState:
        """Planar mode: the estimate as the table constrains it: at the body's height
        (the running mean of the estimated heights, the body's is constant), upright in
        its mounting, no vertical velocity, turning about the vertical only."""
        assert self.params.plane is not None
        self._table_n += 1
        self._table_z += (float(state.position_m[2]) - self._table_z) / self._table_n
        rot = self.params.plane.table_rotation(state.rotation)
        up = rot[2]
        p, v, w = state.position_m, state.velocity_m_s, state.omega_rad_s
        return RigidBodyState(
            np.array((p[0], p[1], self._table_z)),
            np.array((v[0], v[1], 0.0)),
            so3.rot_to_quat(rot),
            float(w @ up) * up,
        )

    def _on_table(self, goal: Goal, state: RigidBodyState) -> Goal:
        """Planar mode: the goal moved onto the body's plane (its origin's height now)
        and its attitude to the nearest one the table allows (a turn about the vertical)."""
        assert self.params.plane is not None
        r = state.rotation  # on the table already (_table_state)
        rot = self.params.plane.goal_attitude(goal._rotation, r)
        q = so3.rot_to_quat(rot)
        position = (goal.position_m[0], goal.position_m[1], self._table_z)
        return dataclasses.replace(
            goal,
            position_m=position,
            quat_wxyz=tuple(map(float, q)),  # type: ignore[arg-type]
        )

    def _plan_hold(self, start: Reference, t_s: float) -> None:
        # Planned as if started a nanosecond ago: braking from a speed v aims at
        # exactly v|v| / 2a, and rounding may leave a first "accelerate" segment of
        # ~1e-16 s, whose +a_max the reference would show at the start instant (one
        # tick of full acceleration the wrong way). 1 ns moves the start by v * 1e-9.
        self._trajectory = plan_hold(start, self.limits, t_s - _HOLD_LEAD_S)
        self._hold_goal = Goal(
            tuple(self._trajectory.goal_position_m), tuple(self._trajectory.goal_quat_wxyz)
        )

    def _reference(self, t_s: float, state: RigidBodyState) -> tuple[Reference, _RefFloats]:
        """The reference at ``t_s``, and the same as floats (for the controller)."""
        goal = self._tracker.goal
        if self.params.reference == "step" and goal is not None:
            ref = Reference(np.asarray(self._goal_point(goal), float), rotation=goal.rotation)
            z = (0.0, 0.0, 0.0)
            return ref, (tuple(ref.position_m.tolist()), z, z, goal._rotation_rows, z, z)
        if self._trajectory is None:  # no goal ever: hold the current estimate
            self._plan_hold(reference_from_state(state), t_s)
        assert self._trajectory is not None
        f = self._trajectory.at_floats(t_s)
        x, v, a, r, w, wd = f
        ref = _trusted_reference(
            np.array(x), np.array(v), np.array(a), np.array(r), np.array(w), np.array(wd)
        )
        return ref, f  # type: ignore[return-value]

    def _filter(
        self,
        pos: V3,
        vel: V3,
        r: M3,
        wrench: Array,
        q: ArrayLike | None,
        qv: ArrayLike | None,
        m: float,
        walls: bool = True,
        obstacles: Obstacles | None = None,
    ) -> tuple[Array, bool, float]:
        box = self._walls if walls else None
        if obstacles is not None and not len(obstacles):
            obstacles = None
        self.last_safety = None
        if not self.params.safety or (box is None and q is None and obstacles is None):
            return wrench, False, math.inf
        ql, qvl = _neighbours(q, qv)
        f0, f1, f2 = wrench[:3].tolist()
        p_nom = [(row[0] * f0 + row[1] * f1 + row[2] * f2) / m for row in r]  # R F / m
        obs = None
        if obstacles is not None:  # checked finite by Obstacles
            reach = self.radius_m + self.params.obstacle_clearance_m
            obs = (
                obstacles.positions_m.tolist(),
                obstacles.velocities_m_s.tolist(),
                (obstacles.radii_m + reach).tolist(),
            )
        res = safe_acceleration_floats(list(pos), list(vel), p_nom, ql, qvl, box, self.safety, obs)
        self.last_safety = res
        active = bool(res.active or res.relaxed)
        a0, a1, a2 = res.acceleration_m_s2.tolist()
        if not active and not res.tie_break:
            # nothing binds: the filter only bounded |a| (keep the controller's wrench
            # unless that bound changed it)
            if max(abs(a0 - p_nom[0]), abs(a1 - p_nom[1]), abs(a2 - p_nom[2])) <= 1e-12:
                return wrench, False, res.min_distance_m
        out = wrench.copy()
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = r
        out[:3] = (  # m R^T a
            m * (r00 * a0 + r10 * a1 + r20 * a2),
            m * (r01 * a0 + r11 * a1 + r21 * a2),
            m * (r02 * a0 + r12 * a1 + r22 * a2),
        )
        return out, active, res.min_distance_m

    def _errors(
        self, pos: V3 | list[float], r: M3, goal: Goal | None, t_s: float = 0.0
    ) -> tuple[float, float]:
        """Distance (m) and rotation angle (rad) from the goal (where it is at ``t_s``),
        in floats."""
        if goal is None:
            return 0.0, 0.0
        g = goal.position_at(t_s)
        d0, d1, d2 = pos[0] - g[0], pos[1] - g[1], pos[2] - g[2]
        if self.params.plane is not None:
            d2 = 0.0  # on the table: the height is the bearing's, not the controller's
        pe = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        gr = goal._rotation_rows
        # trace(G^T R) = sum of the element-wise products
        tr = sum(gr[i][0] * r[i][0] + gr[i][1] * r[i][1] + gr[i][2] * r[i][2] for i in range(3))
        c = (tr - 1.0) / 2.0
        return pe, math.acos(min(1.0, max(-1.0, c)))

    def _update_reached(self, t_s: float, pe: float, ae: float) -> None:
        tr = self._tracker
        g = tr.goal
        if g is None or tr.reached:
            return
        # Only once the reference itself has arrived: passing through the goal
        # region at speed is not reaching it.
        arrived = self.params.reference == "step" or (
            self._trajectory is not None and self._trajectory.done(t_s)
        )
        if arrived and pe <= g.tolerance_m and ae <= g.tolerance_rad:
            if tr.inside_since_s is None:
                tr.inside_since_s = t_s
            if t_s - tr.inside_since_s >= g.hold_s - 1e-9:
                tr.reached = True
        else:
            tr.inside_since_s = None


_RefFloats = tuple[V3, V3, V3, M3, V3, V3]


def _neighbours(
    q: ArrayLike | None, qv: ArrayLike | None
) -> tuple[list[list[float]], list[list[float]]]:
    """The neighbours' positions and velocities as (K) lists of 3 floats, checked."""
    if q is None:
        return [], []
    qa = np.asarray(q, dtype=float).reshape(-1, 3)
    qva = np.zeros_like(qa) if qv is None else np.asarray(qv, dtype=float).reshape(-1, 3)
    if qa.shape != qva.shape:
        raise ValueError(
            f"neighbour_positions_m {qa.shape} and neighbour_velocities_m_s {qva.shape} differ"
        )
    ql, qvl = qa.tolist(), qva.tolist()
    if not math.isfinite(sum(map(sum, ql)) + sum(map(sum, qvl))):
        raise ValueError("neighbour positions and velocities must be finite")
    return ql, qvl


def _shift_reference(ref: Reference, offset_m: Array) -> Reference:
    """The reference of the point at body offset ``offset_m`` (3,) from ``ref``'s point."""
    if not np.any(offset_m):
        return ref
    r = ref.rotation
    w = ref.omega_rad_s
    return Reference(
        ref.position_m + r @ offset_m,
        ref.velocity_m_s + r @ np.cross(w, offset_m),
        ref.acceleration_m_s2
        + r @ (np.cross(ref.omega_dot_rad_s2, offset_m) + np.cross(w, np.cross(w, offset_m))),
        r,
        w,
        ref.omega_dot_rad_s2,
    )


def goal_from_euler(
    position_m: ArrayLike, attitude_deg: ArrayLike = (0.0, 0.0, 0.0), **kw: object
) -> Goal:
    """A :class:`Goal` from a position and XYZ Euler angles in degrees."""
    q = so3.rot_to_quat(so3.euler_xyz_to_rot(attitude_deg))
    return Goal(tuple(map(float, np.asarray(position_m, float))), tuple(map(float, q)), **kw)


__all__ = [
    "Autopilot",
    "AutopilotOutput",
    "AutopilotParams",
    "Goal",
    "Obstacles",
    "envelope_radius_m",
    "goal_from_euler",
]
