"""How the fleet turns a task into what robots bid on and fly (pure).

* :func:`route_for` plans, for one candidate robot, the route of a task as a
  :class:`cobot.wire.TaskSpec` (waypoints with per-leg speed cap, carried load
  and hold; the dwell at the end; the dock approach points for the trip to a
  charger afterwards): what the robot's bid (:mod:`robot_agent.bidding`)
  estimates.
* :func:`steps_for` decomposes a task into the primitives the manager sends as
  ``robot/<id>/task`` requests, one after the other:

  ================  ===================================================================
  ``goto``          ``goto`` the pose
  ``hold``          ``hold``, then wait ``duration_s`` of the robot's sim time
  ``telepresence``  ``track``: ``goto`` the standoff point facing the target with the
                    screen axis; once reached, keep facing it (re-sent, aimed where a
                    moving target will be on arrival: :func:`predicted_aim`) for
                    ``duration_s``; then ``hold``
  ``transport``     ``dock`` to the payload's grip port, ``carry`` (``goto`` the pose
                    that puts the payload at its destination), ``undock`` from it
  heavy transport   two robots (:func:`heavy_steps`): the leader holds (``hold``), the
                    helper docks its bottom port onto the leader's top (``dock``), the
                    leader, flying the stack, onto the grip (``dock``), ``carry``,
                    ``undock`` (leader from the payload), ``undock`` (helper from leader)
  ``dock``          ``reserve`` the station, ``dock``; with ``charge_to_soc``:
                    ``charge`` (wait for the state of charge), ``undock``, ``release``
  ``undock``        ``undock``, ``release`` whatever dock the robot held
  ================  ===================================================================

Geometry: a robot mates its port with a target port when its port sits on the
target's port point with the axes opposed; its approach point is the same pose
``standoff`` further out along the target's port axis. Facing: the rotation that
takes the body's screen axis onto the direction to the target, with the body z
axis as close to the world's z as the direction allows.

**Heavy payloads** (:class:`TransportRule`, the scenario's ``[fleet]`` table): the
*carrier* is the robot(s) with the payload welded at the port it is grasped by
(a second robot's bottom port on the first one's top port; the payload's grip on
the first one's bottom port), one rigid body about its combined centre of mass
(:func:`cobot.vehicle.combine`). Its attainable acceleration is ``F_max / M``:
``F_max`` the force :func:`cobot.attainable.analyse` finds in every direction at
zero torque about that centre of mass, ``M`` the total mass. One robot carries a
payload when its carrier reaches ``min_acceleration_m_s2``; else two, when theirs
does; else nobody (the task is refused). A payload whose mass is not declared is
carried by one robot (the fleet, like the controllers, does not know its mass).

**Bids of a carrier.** A robot bids with its own vehicle: ``a = 0.5 F_own / (m_own
+ load)`` per leg (:mod:`robot_agent.bidding`). For a leg flown as a carrier the
route states the *equivalent load* (:func:`equivalent_load_kg`) ``F_own M / F_max
- m_own``, with which that formula gives the carrier's own reference acceleration
``0.5 F_max / M`` exactly, and the rotor force the robot counts, ``(m_own + load)
a``, is its share of the carrier's ``M a`` in proportion to its own ``F_own``.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import ArrayLike

from cobot import so3, wire
from cobot.motion import REFERENCE_MAX_SPEED_M_S, REFERENCE_TRAJECTORY_MARGIN, move_time_s
from cobot.scenario import ModuleBox
from cobot.vehicle import MassProperties, Port, Vehicle, combine, space_cobot

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
IDENTITY: Quat = (1.0, 0.0, 0.0, 0.0)

#: The agents' docking defaults (robot_agent): approach standoff and last-leg speed.
DOCK_STANDOFF_M = 0.5
DOCK_APPROACH_SPEED_M_S = 0.05
#: Time a bid counts for aligning at the approach point and confirming the coupling.
DOCK_ALIGN_S = 2.0
DOCK_CONFIRM_S = 1.0
UNDOCK_S = 2.0
_DEFAULT = space_cobot("robot")
#: A payload's port; a robot's ports a helper stacks with (its bottom onto the leader's top).
GRIP, TOP, BOTTOM = "grip", "top", "bottom"
#: Relative speed (m/s) the fleet asks for when it uncouples a payload from a robot
#: that can no longer carry it: small, so that the payload (which takes the larger
#: share of the push only when it is the lighter side) barely drifts before the next
#: robot docks to it, yet the two come apart.
FREE_SEPARATION_M_S = 0.02
#: Default of ``[fleet] min_acceleration_m_s2``: a Space CoBot's carrier reaches
#: 0.427 m/s^2 empty, 0.240 with a 3 kg sphere on its bottom port, 0.088 with
#: 12 kg; two stacked with 12 kg 0.185 (test_fleet_plan checks these figures).
DEFAULT_MIN_ACCELERATION_M_S2 = 0.15


@dataclass(frozen=True)
class BodyState:
    """A body as the fleet last saw it (world frame): kind ``robot``, ``payload``,
    ``dock`` or ``other``; envelope, declared mass (None: not declared), ports in
    its body frame, and for robots the screen axis (body frame)."""

    body_id: str
    kind: str
    position_m: Vec3
    quat_wxyz: Quat = IDENTITY
    radius_m: float = _DEFAULT.radius_m
    height_m: float = _DEFAULT.height_m
    mass_kg: float | None = None
    ports: tuple[Port, ...] = ()
    screen_axis: Vec3 = (1.0, 0.0, 0.0)
    #: the full vehicle model when known (robots: their rotors, for the carrier check)
    vehicle: Vehicle | None = field(default=None, compare=False, hash=False)

    def port(self, name: str) -> Port | None:
        return next((p for p in self.ports if p.name == name), None)


@dataclass(frozen=True)
class DockState:
    """A dock: its port (world frame, axis pointing into the module), whether its
    station is alive, and what it last said (state, reservation holder, the bodies
    coupled in its chain)."""

    dock_id: str
    port_position_m: Vec3
    port_axis: Vec3
    alive: bool = False
    state: str = "free"
    reserved_by: str | None = None
    occupants: tuple[str, ...] = ()


@dataclass(frozen=True)
class Picture:
    """What the fleet knows of the world now: the bodies, the docks and the
    coupling graph (``links``; ``links_known`` once a simulator described them)."""

    module: ModuleBox = field(default_factory=ModuleBox)
    bodies: Mapping[str, BodyState] = field(default_factory=dict)
    docks: Mapping[str, DockState] = field(default_factory=dict)
    links: tuple[wire.CouplingLink, ...] = ()
    links_known: bool = False
    #: robots that are hulks (no agent, or an empty battery away from a dock) and the
    #: docks whose approach one of them reaches into (no robot is sent there)
    hulks: frozenset[str] = frozenset()
    blocked_docks: frozenset[str] = frozenset()

    def robot(self, robot_id: str) -> BodyState:
        """The robot (a default-sized one at the module's centre if never seen)."""
        b = self.bodies.get(robot_id)
        return b if b is not None else BodyState(robot_id, "robot", self.module.centre_m)

    def coupled_to(self, body_id: str) -> tuple[str, ...]:
        """The bodies coupled directly to ``body_id``, sorted."""
        out = set()
        for ln in self.links:
            if ln.body_a == body_id:
                out.add(ln.body_b)
            elif ln.body_b == body_id:
                out.add(ln.body_a)
        return tuple(sorted(out))

    def linked(self, a: str, b: str) -> bool:
        """Whether ``a`` and ``b`` are coupled to each other."""
        return any({ln.body_a, ln.body_b} == {a, b} for ln in self.links)

    def component(self, body_id: str) -> frozenset[str]:
        """The bodies welded to ``body_id`` through any chain of links (itself included)."""
        seen, todo = {body_id}, [body_id]
        while todo:
            for other in self.coupled_to(todo.pop()):
                if other not in seen:
                    seen.add(other)
                    todo.append(other)
        return frozenset(seen)


# ---------------------------------------------------------------------------
# Geometry
# ---------------------------------------------------------------------------


def _unit(v: ArrayLike) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    n = float(np.linalg.norm(a))
    if n < 1e-12:
        raise ValueError("zero-length direction")
    return a / n


def _frame(a: np.ndarray, up: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Orthonormal columns (a, u, a x u), u the part of ``up`` perpendicular to ``a``."""
    u = up - a * float(a @ up)
    if np.linalg.norm(u) < 1e-6:
        u = fallback - a * float(a @ fallback)
    u = u / np.linalg.norm(u)
    return np.column_stack([a, u, np.cross(a, u)])


def facing_quat(
    body_axis: ArrayLike, direction_m: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)
) -> Quat:
    """The attitude (body-to-world quaternion) that points ``body_axis`` (body frame)
    along ``direction_m`` (world frame), keeping body z as near world ``up`` as it can.
    """
    a_b = _unit(body_axis)
    d_w = _unit(direction_m)
    body = _frame(a_b, np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
    world = _frame(d_w, _unit(up), np.array([1.0, 0.0, 0.0]))
    r = world @ body.T
    return tuple(map(float, so3.rot_to_quat(r)))  # type: ignore[return-value]


def port_in_world(body: BodyState, port: Port) -> tuple[np.ndarray, np.ndarray]:
    """``(point, axis)`` of a body's port in the world frame."""
    r = so3.quat_to_rot(body.quat_wxyz)
    return (
        np.asarray(body.position_m) + r @ np.asarray(port.position_m),
        r @ np.asarray(port.axis),
    )


def mate_pose(
    target_point_m: ArrayLike, target_axis: ArrayLike, own_port: Port, standoff_m: float = 0.0
) -> tuple[Vec3, Quat]:
    """The robot pose (centre, attitude) that puts ``own_port`` on the target port's
    axis ``standoff_m`` out from its point, with the two axes opposed."""
    axis = _unit(target_axis)
    q = facing_quat(own_port.axis, -axis)
    r = so3.quat_to_rot(q)
    centre = (
        np.asarray(target_point_m, float) + axis * standoff_m - r @ np.asarray(own_port.position_m)
    )
    return tuple(map(float, centre)), q  # type: ignore[return-value]


def standoff_point(
    target_m: ArrayLike,
    standoff_m: float,
    from_m: ArrayLike,
    module: ModuleBox,
    margin_m: float,
) -> Vec3:
    """Where to stand ``standoff_m`` from ``target_m``: on the side the robot comes
    from (``from_m``) if that is inside the module with ``margin_m``, else towards
    the module's centre, else along the first axis that fits; clamped into the
    module as a last resort."""
    t = np.asarray(target_m, dtype=float)
    tries: list[np.ndarray] = []
    for d in (np.asarray(from_m, float) - t, np.asarray(module.centre_m) - t):
        if np.linalg.norm(d) > 1e-9:
            tries.append(d / np.linalg.norm(d))
    tries += [s * e for e in np.eye(3) for s in (1.0, -1.0)]
    for d in tries:
        p = t + standoff_m * d
        if module.contains(p, margin_m):
            return tuple(map(float, p))  # type: ignore[return-value]
    lo = np.asarray(module.min_m) + margin_m
    hi = np.asarray(module.max_m) - margin_m
    return tuple(map(float, np.clip(t + standoff_m * tries[0], lo, hi)))  # type: ignore[return-value]


def robot_margin_m(robot: BodyState) -> float:
    """How far inside the walls the robot's centre stays: half its envelope's diagonal."""
    return 0.5 * math.hypot(2.0 * robot.radius_m, robot.height_m)


def own_dock_port(robot: BodyState) -> Port:
    """The robot's port used to dock (its "bottom", else its first, else a nominal one)."""
    return (
        robot.port("bottom")
        or (robot.ports[0] if robot.ports else None)
        or Port("bottom", (0.0, 0.0, -robot.height_m / 2), (0.0, 0.0, -1.0))
    )


def target_port(body: BodyState, name: str) -> tuple[np.ndarray, np.ndarray]:
    """World point and axis of ``body``'s port ``name`` (a payload without it: the
    top of its sphere, axis +z)."""
    p = body.port(name)
    if p is None:
        p = Port(name, (0.0, 0.0, body.radius_m), (0.0, 0.0, 1.0))
    return port_in_world(body, p)


def carry_goal(
    robot_now: BodyState,
    payload_now: BodyState,
    destination_m: ArrayLike,
    destination_quat_wxyz: ArrayLike | None,
) -> tuple[Vec3, Quat]:
    """The robot's goal that brings the payload it holds to its destination.

    The robot and the payload are welded: the robot's pose relative to the
    payload stays what it is now, so ``T_robot_goal = T_dest T_payload^-1 T_robot``.
    Without a destination attitude the payload keeps its current one.
    """
    rp = so3.quat_to_rot(payload_now.quat_wxyz)
    rr = so3.quat_to_rot(robot_now.quat_wxyz)
    rel_p = rp.T @ (np.asarray(robot_now.position_m) - np.asarray(payload_now.position_m))
    rel_r = rp.T @ rr
    rd = rp if destination_quat_wxyz is None else so3.quat_to_rot(destination_quat_wxyz)
    pos = np.asarray(destination_m, float) + rd @ rel_p
    return tuple(map(float, pos)), tuple(map(float, so3.rot_to_quat(rd @ rel_r)))  # type: ignore[return-value]


# ---------------------------------------------------------------------------
# Heavy payloads: carriers, the rule, equivalent loads
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class TransportRule:
    """When a payload needs two robots: the scenario's ``[fleet]`` table.

    Parameters
    ----------
    min_acceleration_m_s2 : the carrier (the robot, or two stacked, with the payload
        welded at the port) must reach this attainable acceleration ``F_max / M``
        in every direction, m/s^2 (default :data:`DEFAULT_MIN_ACCELERATION_M_S2`).
    """

    min_acceleration_m_s2: float = DEFAULT_MIN_ACCELERATION_M_S2

    KEYS = ("min_acceleration_m_s2",)

    def __post_init__(self) -> None:
        v = self.min_acceleration_m_s2
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise ValueError(f"fleet.min_acceleration_m_s2: {v!r} is not a number > 0")

    @staticmethod
    def from_table(table: object) -> TransportRule:
        """From a scenario's ``[fleet]`` table (None: the defaults). Its other keys
        (the manager's options) are the scenario loader's to check.

        Raises
        ------
        ValueError
            Naming the field: not a table, a value that is not a positive number.
        """
        if table is None:
            return TransportRule()
        if not isinstance(table, Mapping):
            raise ValueError(f"fleet: expected a table, got {type(table).__name__}")
        return TransportRule(**{k: table[k] for k in TransportRule.KEYS if k in table})


def vehicle_of(body: BodyState) -> Vehicle:
    """A robot's vehicle model (the paper's Space CoBot when the fleet has none)."""
    return body.vehicle if body.vehicle is not None else _DEFAULT


def payload_vehicle(body: BodyState) -> Vehicle | None:
    """A payload as a rotor-less vehicle (its mass properties and grip port), or None
    when its mass is not declared."""
    if body.mass_kg is None:
        return None
    v = body.vehicle
    if v is not None and v.mass.mass_kg == body.mass_kg:
        mass = v.mass
    else:
        mass = MassProperties.solid_sphere(body.mass_kg, body.radius_m)
    grip = body.port(GRIP) or Port(GRIP, (0.0, 0.0, body.radius_m), (0.0, 0.0, 1.0))
    return Vehicle("payload", mass, (), (grip,), body.radius_m, body.height_m)


def _port_of(v: Vehicle, name: str) -> Port:
    try:
        return v.port(name)
    except KeyError:
        raise ValueError(f"vehicle {v.name!r} has no {name!r} port") from None


def mated_pose(port_a: Port, port_b: Port) -> tuple[Vec3, Quat]:
    """Pose, in body A's frame, of a body B whose ``port_b`` is mated with A's
    ``port_a`` (the points together, the axes opposed; B's z as near A's z as it goes)."""
    return mate_pose(port_a.position_m, port_a.axis, port_b, 0.0)


def _compose(a: tuple[Vec3, Quat], b: tuple[Vec3, Quat]) -> tuple[Vec3, Quat]:
    ra = so3.quat_to_rot(a[1])
    p = np.asarray(a[0], float) + ra @ np.asarray(b[0], float)
    q = so3.rot_to_quat(ra @ so3.quat_to_rot(b[1]))
    return tuple(map(float, p)), tuple(map(float, q))  # type: ignore[return-value]


def carrier_members(
    vehicles: Sequence[Vehicle], payload: Vehicle | None
) -> list[tuple[Vehicle, Vec3, Quat]]:
    """The carrier's bodies and their poses in the first robot's frame: each next
    robot's bottom port on the one before's top port, the payload's grip on the
    first robot's bottom port.

    Raises
    ------
    ValueError
        When a robot lacks the port its place needs.
    """
    if not vehicles:
        raise ValueError("a carrier needs at least one robot")
    pose: tuple[Vec3, Quat] = ((0.0, 0.0, 0.0), IDENTITY)
    out = [(vehicles[0], *pose)]
    for below, v in zip(vehicles, vehicles[1:], strict=False):
        pose = _compose(pose, mated_pose(_port_of(below, TOP), _port_of(v, BOTTOM)))
        out.append((v, *pose))
    if payload is not None:
        rel = mated_pose(_port_of(vehicles[0], BOTTOM), _port_of(payload, GRIP))
        out.append((payload, *rel))
    return out  # type: ignore[return-value]


@functools.lru_cache(maxsize=512)
def _carrier(vehicles: tuple[Vehicle, ...], payload: Vehicle | None) -> tuple[float, float]:
    from cobot.attainable import analyse  # here: it imports SciPy (seconds at a manager's start)

    asm = combine(carrier_members(vehicles, payload))
    att = analyse(asm.effectiveness())
    return (float(att.F_max) if att.holonomic else 0.0), float(asm.mass.mass_kg)


def _anonymous(v: Vehicle) -> Vehicle:
    return replace(v, name="", extra={})  # the cache should not tell robots apart by name


def carrier_force_mass(
    vehicles: Sequence[Vehicle], payload: Vehicle | None = None
) -> tuple[float, float]:
    """``(F_max, M)`` of a carrier (:func:`carrier_members`): the force available in
    every direction at zero torque about its centre of mass (N, 0 if not
    holonomic) and its total mass (kg). Cached: two robots take ~12 ms."""
    return _carrier(
        tuple(_anonymous(v) for v in vehicles), None if payload is None else _anonymous(payload)
    )


def carrier_acceleration_m_s2(vehicles: Sequence[Vehicle], payload: Vehicle | None) -> float:
    """The carrier's attainable acceleration ``F_max / M`` (m/s^2)."""
    f, m = carrier_force_mass(vehicles, payload)
    return f / m


def equivalent_load_kg(
    vehicle: Vehicle, vehicles: Sequence[Vehicle], payload: Vehicle | None
) -> float:
    """The load that makes ``vehicle``'s own bid formula ``0.5 F_own / (m_own + load)``
    equal the carrier's reference acceleration ``0.5 F_max / M`` (kg, >= 0: a
    carrier never gets a better figure than the robot alone)."""
    f_own, m_own = carrier_force_mass((vehicle,), None)
    f, m = carrier_force_mass(vehicles, payload)
    if f <= 0:
        return float("inf")
    return max(0.0, f_own * m / f - m_own)


@dataclass(frozen=True)
class CarryCheck:
    """How many robots a payload needs (``robots``: 1, 2, or 0 when even two do not
    reach the rule), with the carriers' accelerations (m/s^2; None: not computed)."""

    robots: int
    one_m_s2: float | None = None
    two_m_s2: float | None = None
    why: str = ""


def carry_check(vehicles: Sequence[Vehicle], payload: BodyState, rule: TransportRule) -> CarryCheck:
    """Whether one robot of ``vehicles[0]`` carries ``payload``, else two
    (``vehicles[0]`` leading, ``vehicles[1]`` or the same again helping), by ``rule``."""
    pv = payload_vehicle(payload)
    if pv is None:
        return CarryCheck(1, why=f"{payload.body_id}: mass not declared, one robot")
    lo = rule.min_acceleration_m_s2
    one = carrier_acceleration_m_s2(vehicles[:1], pv)
    m = payload.mass_kg
    if one >= lo:
        return CarryCheck(1, one, None, f"{payload.body_id} {m:g} kg: one robot {one:.3f} m/s^2")
    pair = (vehicles[0], vehicles[1] if len(vehicles) > 1 else vehicles[0])
    try:
        two = carrier_acceleration_m_s2(pair, pv)
    except ValueError as exc:
        return CarryCheck(0, one, None, f"{payload.body_id}: {exc}")
    head = (
        f"{payload.body_id} {m:g} kg: one robot reaches {one:.3f} m/s^2 < {lo:g} "
        "([fleet] min_acceleration_m_s2)"
    )
    if two >= lo:
        return CarryCheck(2, one, two, f"{head}; two stacked {two:.3f}")
    return CarryCheck(0, one, two, f"{head}, two stacked {two:.3f}: too heavy")


def too_heavy(picture: Picture, rule: TransportRule) -> dict[str, str]:
    """Payload id -> why neither one robot nor two stacked (of any of the picture's
    robot vehicles; the Space CoBot if it has none) can carry it."""
    vehicles: list[Vehicle] = []
    for b in sorted(picture.bodies.values(), key=lambda b: b.body_id):
        if b.kind == "robot" and _anonymous(vehicle_of(b)) not in vehicles:
            vehicles.append(_anonymous(vehicle_of(b)))
    vehicles = vehicles or [_DEFAULT]
    out: dict[str, str] = {}
    for pid, b in sorted(picture.bodies.items()):
        if b.kind != "payload" or b.mass_kg is None:
            continue
        checks = [carry_check([u, w], b, rule) for u in vehicles for w in vehicles]
        if all(c.robots == 0 for c in checks):
            out[pid] = checks[0].why
    return out


# ---------------------------------------------------------------------------
# Docks
# ---------------------------------------------------------------------------


def dock_usable(dock: DockState, robot_id: str) -> bool:
    """A dock a robot may go to: its station alive, free or reserved by this robot, or
    holding it already (in its chain: a robot whose agent was restarted on the dock
    charges where it is; any other dock would be refused "undock first")."""
    if not dock.alive:
        return False
    if dock.reserved_by is not None:
        return dock.reserved_by == robot_id
    return dock.state == "free" or robot_id in dock.occupants


def nearest_dock(picture: Picture, robot_id: str, from_m: ArrayLike) -> DockState | None:
    """The nearest usable dock from ``from_m`` (ties by id), or None."""
    p = np.asarray(from_m, dtype=float)
    usable = [
        d
        for d in picture.docks.values()
        if dock_usable(d, robot_id) and d.dock_id not in picture.blocked_docks
    ]
    if not usable:
        return None
    return min(
        usable, key=lambda d: (float(np.linalg.norm(np.asarray(d.port_position_m) - p)), d.dock_id)
    )


def dock_approach_points(picture: Picture, robot: BodyState) -> tuple[Vec3, ...]:
    """The approach point of every dock with a live station (for a bid's trip home)."""
    port = own_dock_port(robot)
    return tuple(
        mate_pose(d.port_position_m, d.port_axis, port, DOCK_STANDOFF_M)[0]
        for d in sorted(picture.docks.values(), key=lambda d: d.dock_id)
        if d.alive
    )


# ---------------------------------------------------------------------------
# Steps
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Step:
    """One primitive of a task. ``op``: goto, hold, track, reserve, dock, charge,
    carry, undock, release (see the module docstring). ``robot_id``: the robot that
    flies it (None: the task's robot); ``port``: that robot's own port (dock)."""

    op: str
    position_m: Vec3 | None = None
    quat_wxyz: Quat | None = None
    target_id: str | None = None
    target_port: str | None = None
    target_m: Vec3 | None = None
    standoff_m: float | None = None
    duration_s: float | None = None
    soc: float | None = None
    max_speed_m_s: float | None = None
    robot_id: str | None = None
    port: str | None = None
    port_of: str | None = None  # dock: the stack member whose ``port`` docks (a towed hulk)

    def to_json(self) -> dict[str, object]:
        return {
            k: (list(v) if isinstance(v, tuple) else v)
            for k, v in self.__dict__.items()
            if v is not None
        }

    @staticmethod
    def from_json(d: Mapping[str, object]) -> Step:
        kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()}  # type: ignore[arg-type]
        return Step(**kw)  # type: ignore[arg-type]


def steps_for(body: wire.FleetTaskBody, dock_id: str | None = None) -> list[Step]:
    """The primitives of a validated task (``dock_id``: the station chosen for a
    dock task, when it said "nearest")."""
    v = body.max_speed_m_s
    k = body.kind
    if k == "goto":
        return [Step("goto", body.position_m, body.quat_wxyz, max_speed_m_s=v)]  # type: ignore[arg-type]
    if k == "hold":
        return [Step("hold", duration_s=body.duration_s or 0.0)]
    if k == "telepresence":
        return [
            Step(
                "track",
                target_id=body.target_id,
                target_m=body.target_m,  # type: ignore[arg-type]
                standoff_m=body.standoff_m or 1.0,
                duration_s=body.duration_s or 0.0,
                max_speed_m_s=v,
            ),
            Step("hold"),
        ]
    if k == "transport":
        return [
            Step("dock", target_id=body.payload_id, target_port="grip"),
            Step(
                "carry",
                body.destination_m,  # type: ignore[arg-type]
                body.destination_quat_wxyz,  # type: ignore[arg-type]
                target_id=body.payload_id,
                max_speed_m_s=v,
            ),
            Step("undock", target_id=body.payload_id),
        ]
    if k == "dock":
        d = dock_id or body.dock_id
        steps = [Step("reserve", target_id=d), Step("dock", target_id=d, target_port="dock")]
        if body.charge_to_soc is not None:
            steps += [
                Step("charge", target_id=d, soc=body.charge_to_soc),
                Step("undock", target_id=d),
                Step("release", target_id=d),
            ]
        return steps
    if k == "undock":
        return [Step("undock"), Step("release")]
    if k == "recover":
        # fleet.recovery's primitives: arm the hulk's latches, reserve the dock nearest
        # it, dock to it, tow it onto the dock by its free port, let go, free the dock
        h = body.target_id
        d = dock_id or body.dock_id or "nearest"
        return [
            Step("hulk_arm", target_id=h),
            Step("hulk_reserve", target_id=d),
            Step("dock", target_id=h),
            Step("tow", target_id=h),
            Step("undock", target_id=h),
            Step("release"),
        ]
    raise ValueError(f"kind: {k!r} has no steps")


def heavy_steps(body: wire.FleetTaskBody, leader_id: str, helper_id: str) -> list[Step]:
    """The primitives of a transport by two robots. The leader is the lower id: the
    agents elect the lowest live robot id of a stack to fly it, and only the leader
    takes goals while stacked.

    ``hold`` (leader: a still target), ``dock`` (helper: its bottom port onto the
    leader's top), ``dock`` (leader, flying the stack: its bottom port onto the
    payload's grip), ``carry``, ``undock`` (leader from the payload), ``undock``
    (helper from the leader).
    """
    if not leader_id < helper_id:
        raise ValueError(f"the leader {leader_id!r} must be the lower id (helper {helper_id!r})")
    pay = body.payload_id
    return [
        Step("hold", duration_s=0.0, robot_id=leader_id),
        Step("dock", target_id=leader_id, target_port=TOP, robot_id=helper_id, port=BOTTOM),
        Step("dock", target_id=pay, target_port=GRIP, robot_id=leader_id, port=BOTTOM),
        Step(
            "carry",
            body.destination_m,  # type: ignore[arg-type]
            body.destination_quat_wxyz,  # type: ignore[arg-type]
            target_id=pay,
            max_speed_m_s=body.max_speed_m_s,
            robot_id=leader_id,
        ),
        Step("undock", target_id=pay, robot_id=leader_id),
        Step("undock", target_id=leader_id, robot_id=helper_id),
    ]


def links_to_free(
    payload_id: str,
    picture: Picture,
    dead: Iterable[str],
    previous: Iterable[str] = (),
    busy: Mapping[str, str] | None = None,
) -> tuple[list[wire.CouplingLink], str | None]:
    """What the fleet uncouples before a transport is auctioned (again), from where
    things are.

    Every link of the payload's stack (the payload welded to a robot that vanished,
    or to one that is no longer flying it), and every link between a robot of the
    task's earlier attempt (``previous``) and a ``dead`` robot (a helper stacked on
    a leader that vanished before the grasp). Returns ``(links, None)`` -- links
    with the payload first -- or ``([], why)`` when the task must wait: the payload
    sits on a dock, or a live robot of its stack is busy with another fleet task
    (``busy``: robot -> task).
    """
    busy = busy or {}
    dead = set(dead)
    previous = set(previous)
    kinds = {i: b.kind for i, b in picture.bodies.items()}
    kinds.update({d: "dock" for d in picture.docks})
    comp = picture.component(payload_id)
    docks = sorted(m for m in comp if kinds.get(m) == "dock")
    if docks:
        return [], f"{payload_id} is coupled to dock {docks[0]}: left there"
    held = sorted(f"{r} ({busy[r]})" for r in comp if r in busy and r not in dead)
    if held:
        return [], f"{payload_id} is held by {', '.join(held)}"
    out = [ln for ln in picture.links if ln.body_a in comp]
    for ln in picture.links:
        a, b = ln.body_a, ln.body_b
        if ln in out or kinds.get(a) != "robot" or kinds.get(b) != "robot":
            continue
        if (a in previous or b in previous) and (a in dead or b in dead):
            if not any(x in busy and x not in dead for x in (a, b)):
                out.append(ln)
    out.sort(key=lambda ln: (payload_id not in (ln.body_a, ln.body_b), ln.body_a, ln.body_b))
    return out, None


# ---------------------------------------------------------------------------
# What a robot bids on
# ---------------------------------------------------------------------------


@dataclass
class _Route:
    points: list[Vec3] = field(default_factory=list)
    speed: list[float] = field(default_factory=list)
    load: list[float] = field(default_factory=list)
    hold: list[float] = field(default_factory=list)

    def add(
        self, p: Sequence[float], speed: float = 0.0, load: float = 0.0, hold: float = 0.0
    ) -> None:
        self.points.append(tuple(map(float, p)))  # type: ignore[arg-type]
        self.speed.append(speed)
        self.load.append(load)
        self.hold.append(hold)


def telepresence_pose(
    picture: Picture, robot: BodyState, target_m: ArrayLike, standoff_m: float
) -> tuple[Vec3, Quat]:
    """Standoff point and attitude facing the target with the robot's screen axis."""
    p = standoff_point(
        target_m, standoff_m, robot.position_m, picture.module, robot_margin_m(robot)
    )
    d = np.asarray(target_m, float) - np.asarray(p)
    q = robot.quat_wxyz if np.linalg.norm(d) < 1e-9 else facing_quat(robot.screen_axis, d)
    return p, q


def reference_acceleration_m_s2(robot: BodyState) -> float:
    """The acceleration of the robot's reference trajectory:
    ``REFERENCE_TRAJECTORY_MARGIN F_max / m`` of its vehicle (m/s^2)."""
    return REFERENCE_TRAJECTORY_MARGIN * carrier_acceleration_m_s2((vehicle_of(robot),), None)


@dataclass(frozen=True)
class Motion:
    """A body's motion as successive describes show it: its last seen position
    (m, world) at ``time_s`` (sim s) and the velocity (m/s) over the last interval
    of at least ``min_dt_s`` (zero when unknown).

    ``base_*`` is the sample the velocity is measured from."""

    time_s: float
    position_m: Vec3
    velocity_m_s: Vec3 = (0.0, 0.0, 0.0)
    base_time_s: float | None = None
    base_position_m: Vec3 | None = None

    def update(
        self, time_s: float, position_m: Sequence[float], min_dt_s: float, max_dt_s: float
    ) -> Motion:
        """With a new sample: the velocity over ``[base, time_s]`` once that spans
        ``min_dt_s``; zero after a gap over ``max_dt_s`` (sim s) or time going back
        (the mean over a long gap would say little about the motion now)."""
        p = tuple(map(float, position_m))
        t0 = self.base_time_s if self.base_time_s is not None else self.time_s
        p0 = self.base_position_m if self.base_position_m is not None else self.position_m
        dt = time_s - t0
        if dt < 0.0 or time_s - self.time_s > max_dt_s:
            return Motion(time_s, p)  # type: ignore[arg-type]
        if dt < min_dt_s:  # too close to the base: keep the velocity, move the point
            return replace(self, time_s=time_s, position_m=p)  # type: ignore[arg-type]
        v = tuple((a - b) / dt for a, b in zip(p, p0, strict=True))
        return Motion(time_s, p, v, time_s, p)  # type: ignore[arg-type]

    def at(self, time_s: float, module: ModuleBox) -> Vec3:
        """Constant-velocity extrapolation to ``time_s`` (sim s), clipped to the module."""
        dt = max(0.0, time_s - self.time_s)
        p = np.asarray(self.position_m) + dt * np.asarray(self.velocity_m_s)
        return tuple(map(float, np.clip(p, module.min_m, module.max_m)))  # type: ignore[return-value]


def predicted_aim(
    picture: Picture,
    robot: BodyState,
    target_at: Callable[[float], Sequence[float]],
    standoff_m: float,
    max_speed_m_s: float | None = None,
    iterations: int = 2,
) -> tuple[Vec3, float]:
    """Where to aim a telepresence re-aim: the target where it will be when the robot
    gets to its standoff.

    The lead is the robot's rest-to-rest time (:func:`cobot.motion.move_time_s` at its
    reference acceleration, cruise capped at ``max_speed_m_s`` or the agents'
    :data:`REFERENCE_MAX_SPEED_M_S`) from where it is to the standoff of the
    predicted point; it depends on that point, so it is iterated ``iterations``
    times from a lead of zero.

    Parameters
    ----------
    target_at : the target's position (3,) m, ``lead_s`` seconds from now.

    Returns
    -------
    (aim_m, lead_s) : the predicted target position (3,) m and the lead (s).
    """
    a = reference_acceleration_m_s2(robot)
    vmax = REFERENCE_MAX_SPEED_M_S
    if max_speed_m_s is not None:
        vmax = min(vmax, max_speed_m_s)
    lead = 0.0
    aim = tuple(map(float, target_at(0.0)))
    if not a > 0.0:
        return aim, lead  # type: ignore[return-value]
    here = np.asarray(robot.position_m, float)
    margin = robot_margin_m(robot)
    for _ in range(iterations):
        p = standoff_point(aim, standoff_m, robot.position_m, picture.module, margin)
        lead = move_time_s(float(np.linalg.norm(np.asarray(p) - here)), a, vmax)[0]
        aim = tuple(map(float, target_at(lead)))
    return aim, lead  # type: ignore[return-value]


def target_point(picture: Picture, body: wire.FleetTaskBody) -> Vec3 | None:
    """Where a telepresence target is now (None: a body the fleet has not seen)."""
    if body.target_m is not None:
        return body.target_m  # type: ignore[return-value]
    b = picture.bodies.get(body.target_id or "")
    return None if b is None else b.position_m


def route_for(
    body: wire.FleetTaskBody,
    task_id: str,
    picture: Picture,
    robot_id: str,
    dock_id: str | None = None,
) -> wire.TaskSpec:
    """The :class:`cobot.wire.TaskSpec` robot ``robot_id`` bids on for this task."""
    robot = picture.robot(robot_id)
    r = _Route()
    dwell = 0.0
    k = body.kind
    port = own_dock_port(robot)
    payload_id = None
    if k == "goto":
        r.add(body.position_m)  # type: ignore[arg-type]
    elif k == "hold":
        dwell = body.duration_s or 0.0
    elif k == "telepresence":
        t = target_point(picture, body)
        if t is not None:
            r.add(telepresence_pose(picture, robot, t, body.standoff_m or 1.0)[0])
        dwell = body.duration_s or 0.0
    elif k == "transport":
        payload_id = body.payload_id
        pay = picture.bodies.get(body.payload_id or "")
        if pay is not None:
            point, axis = target_port(pay, GRIP)
            r.add(mate_pose(point, axis, port, DOCK_STANDOFF_M)[0], hold=DOCK_ALIGN_S)
            contact, q = mate_pose(point, axis, port, 0.0)
            r.add(contact, speed=DOCK_APPROACH_SPEED_M_S, hold=DOCK_CONFIRM_S)
            held = replace(robot, position_m=contact, quat_wxyz=q)
            goal, _ = carry_goal(held, pay, body.destination_m, body.destination_quat_wxyz)  # type: ignore[arg-type]
            v = vehicle_of(robot)
            pv = payload_vehicle(pay)
            load = 0.0 if pv is None else _finite_load(equivalent_load_kg(v, (v,), pv))
            r.add(goal, load=load, hold=UNDOCK_S)
        else:
            r.add(body.destination_m, hold=UNDOCK_S)  # type: ignore[arg-type]
    elif k == "dock":
        d = picture.docks.get(dock_id or body.dock_id or "")
        if d is None:
            d = nearest_dock(picture, robot_id, robot.position_m)
        if d is not None:
            r.add(
                mate_pose(d.port_position_m, d.port_axis, port, DOCK_STANDOFF_M)[0],
                hold=DOCK_ALIGN_S,
            )
            r.add(
                mate_pose(d.port_position_m, d.port_axis, port, 0.0)[0],
                speed=DOCK_APPROACH_SPEED_M_S,
                hold=DOCK_CONFIRM_S,
            )
    elif k == "undock":
        dwell = UNDOCK_S
    elif k == "recover":
        _recover_route(r, picture, robot, body, port)
    n = len(r.points)
    return wire.TaskSpec(
        task_id=task_id,
        kind=k,
        position_m=body.position_m,
        quat_wxyz=body.quat_wxyz,
        payload_id=payload_id,
        destination_m=body.destination_m,
        destination_quat_wxyz=body.destination_quat_wxyz,
        duration_s=dwell,
        max_speed_m_s=body.max_speed_m_s,
        priority=body.priority,
        route_m=tuple(r.points) if n else None,
        leg_max_speed_m_s=tuple(r.speed) if n else None,
        leg_load_kg=tuple(r.load) if n else None,
        leg_hold_s=tuple(r.hold) if n else None,
        docks_m=dock_approach_points(picture, robot) or None,
        target_id=body.target_id,
    )


def _recover_route(
    r: _Route, picture: Picture, robot: BodyState, body: wire.FleetTaskBody, port: Port
) -> None:
    """A recovery's route as a bid counts it: to the hulk's nearest port (standoff,
    last leg), then the tow with the hulk as load to the dock nearest the hulk (its
    standoff, last leg, letting go)."""
    hulk = picture.bodies.get(body.target_id or "")
    if hulk is None:
        return
    here = np.asarray(robot.position_m, dtype=float)
    hp = np.asarray(hulk.position_m, dtype=float)
    away = here - hp
    n = away / (np.linalg.norm(away) or 1.0)
    reach = hulk.height_m / 2 + robot.height_m / 2
    r.add(tuple(map(float, hp + n * (reach + DOCK_STANDOFF_M))), hold=DOCK_ALIGN_S)  # type: ignore[arg-type]
    r.add(tuple(map(float, hp + n * reach)), speed=DOCK_APPROACH_SPEED_M_S, hold=DOCK_CONFIRM_S)  # type: ignore[arg-type]
    d = picture.docks.get(body.dock_id or "") or nearest_dock(picture, robot.body_id, hp)
    if d is None:
        return
    # the hulk's rotors do nothing: a point load of its mass (its inertia and the
    # shifted centre of mass are the agent's, flying the stack)
    load = hulk.mass_kg if hulk.mass_kg is not None else vehicle_of(hulk).mass.mass_kg
    gap = DOCK_STANDOFF_M + hulk.height_m
    r.add(mate_pose(d.port_position_m, d.port_axis, port, gap)[0], load=load, hold=DOCK_ALIGN_S)
    r.add(
        mate_pose(d.port_position_m, d.port_axis, port, hulk.height_m)[0],
        speed=DOCK_APPROACH_SPEED_M_S,
        load=load,
        hold=DOCK_CONFIRM_S + UNDOCK_S,
    )


def _finite_load(load_kg: float) -> float:
    # a carrier that cannot move at all: a load that makes any bid hopeless, not inf
    return load_kg if math.isfinite(load_kg) else 1e6


def pair_routes(
    body: wire.FleetTaskBody,
    task_id: str,
    picture: Picture,
    leader_id: str,
    helper_id: str,
) -> tuple[wire.TaskSpec, wire.TaskSpec]:
    """The routes the leader and the helper of a two-robot transport bid on.

    The helper's route is the whole joint work as it lives it: to the standoff
    above the leader's top port, the last leg at the docking speed, then -- welded
    -- the stack's legs at the helper's place in the stack: to the standoff above
    the payload's grip, down onto it, the carry to where the payload reaches its
    destination; then the two undocks. The leader's route is the stack's legs at
    its own place (its wait while the helper docks is not counted: avionics only).
    On the stack's legs each robot's load is its :func:`equivalent_load_kg` for
    the stack (empty, then with the payload). The pair's cost is the later of the
    two bids (the helper's, when neither has a queue).
    """
    lead, help_ = picture.robot(leader_id), picture.robot(helper_id)
    pay = picture.bodies.get(body.payload_id or "")
    if pay is None:
        raise ValueError(f"payload_id: {body.payload_id!r} not in the picture")
    lv, hv = vehicle_of(lead), vehicle_of(help_)
    pv = payload_vehicle(pay)
    # the helper onto the leader's top port, where the leader holds now
    top_point, top_axis = port_in_world(lead, _port_of(lv, TOP))
    hb = _port_of(hv, BOTTOM)
    h_approach = mate_pose(top_point, top_axis, hb, DOCK_STANDOFF_M)[0]
    h_contact = mate_pose(top_point, top_axis, hb, 0.0)[0]
    rel = mated_pose(_port_of(lv, TOP), hb)  # the helper in the leader's frame
    # the stack (flown by the leader) onto the payload's grip with its bottom port
    point, axis = target_port(pay, GRIP)
    lb = _port_of(lv, BOTTOM)
    s_approach = mate_pose(point, axis, lb, DOCK_STANDOFF_M)
    s_contact = mate_pose(point, axis, lb, 0.0)
    held = replace(lead, position_m=s_contact[0], quat_wxyz=s_contact[1])
    s_dest = carry_goal(held, pay, body.destination_m, body.destination_quat_wxyz)  # type: ignore[arg-type]
    stack = (lv, hv)
    # (pose of the leader, hold at the end, the docking speed?, the payload on board?)
    legs = (
        (s_approach, DOCK_ALIGN_S, False, False),
        (s_contact, DOCK_CONFIRM_S, True, False),
        (s_dest, UNDOCK_S, False, True),
    )

    def spec(robot: BodyState, v: Vehicle, r: _Route, role: str, partner: str) -> wire.TaskSpec:
        for pose, hold, slow, loaded in legs:
            p = pose[0] if robot is lead else _compose(pose, rel)[0]
            load = _finite_load(equivalent_load_kg(v, stack, pv if loaded else None))
            r.add(p, speed=DOCK_APPROACH_SPEED_M_S if slow else 0.0, load=load, hold=hold)
        return wire.TaskSpec(
            task_id=task_id,
            kind="transport",
            payload_id=body.payload_id,
            destination_m=body.destination_m,
            destination_quat_wxyz=body.destination_quat_wxyz,
            duration_s=UNDOCK_S,  # the helper's undock from the leader
            max_speed_m_s=body.max_speed_m_s,
            priority=body.priority,
            route_m=tuple(r.points),
            leg_max_speed_m_s=tuple(r.speed),
            leg_load_kg=tuple(r.load),
            leg_hold_s=tuple(r.hold),
            docks_m=dock_approach_points(picture, robot) or None,
            detail={"role": role, "partner": partner, "robots": 2},
        )

    hr = _Route()
    hr.add(h_approach, hold=DOCK_ALIGN_S)
    hr.add(h_contact, speed=DOCK_APPROACH_SPEED_M_S, hold=DOCK_CONFIRM_S)
    return (
        spec(lead, lv, _Route(), "leader", helper_id),
        spec(help_, hv, hr, "helper", leader_id),
    )
