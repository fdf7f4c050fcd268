"""The fleet manager's view of the world: the scenario's picture kept up to date
from the simulator's describes, the dock stations' status and the simulator's
events, each body's motion, and where telepresence targets are and will be.

The :class:`WorldView` is given the manager's :class:`~fleet.link.FleetLink` (to
describe the world) and its :class:`~fleet.options.Roster` (robots first seen in a
describe join it, absent); it knows nothing of tasks.
"""

from __future__ import annotations

import logging
import threading
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from cobot import net, wire
from cobot.errors import UsageError
from cobot.scenario import ScenarioError, load_scenario
from fleet import plan
from fleet.link import FleetLink
from fleet.options import Roster
from fleet.plan import BodyState, DockState, Picture, Step
from fleet.tasks import WorldFacts

log = logging.getLogger("cobot.fleet")

#: A body's velocity is measured over describes at least this far apart (sim s), and
#: unknown (zero) after a gap longer than the max (a mean over it says little of now).
MOTION_MIN_DT_S = 0.2
MOTION_MAX_DT_S = 2.0

Point = tuple[float, float, float]


class StaleWorld(Exception):
    """A simulator described the world before but did not answer now: a decision
    that needs a fresh picture waits (try again shortly)."""


@dataclass(frozen=True)
class ScenarioWorld:
    """What the manager takes from the scenario file: the picture, the facts for
    validation, and the crew (whose paths give their positions at any sim time:
    the simulator moves them along the same paths and does not describe them)."""

    picture: Picture
    facts: WorldFacts
    crew: dict[str, Any] = field(default_factory=dict)  # id -> cobot.scenario.CrewSpec
    rule: plan.TransportRule = field(default_factory=plan.TransportRule)
    #: the loaded scenario (parking, dock power, batteries: the keep-alive's facts)
    scenario: Any = field(default=None, compare=False)


def picture_from_scenario(path: str | Path) -> ScenarioWorld:
    """The module, robots, payloads, docks and crew of a scenario file, and its
    ``[fleet]`` table (:class:`fleet.plan.TransportRule`).

    Raises
    ------
    UsageError
        Naming the file and the field when it is not a valid scenario.
    """
    try:
        scn = load_scenario(path)
    except ScenarioError as exc:
        raise UsageError(f"--world: {exc}") from None
    try:
        with open(path, "rb") as f:
            rule = plan.TransportRule.from_table(tomllib.load(f).get("fleet"))
    except ValueError as exc:  # tomllib.TOMLDecodeError is one too
        raise UsageError(f"--world: {path}: {exc}") from None
    bodies: dict[str, BodyState] = {}
    margin = 0.0
    for r in scn.robots:
        v = r.vehicle
        bodies[r.id] = BodyState(
            r.id,
            "robot",
            r.position_m,
            r.quat_wxyz,
            v.radius_m,
            v.height_m,
            v.mass.mass_kg,
            v.ports,
            v.screen_axis,
            vehicle=v,
        )
        margin = max(margin, plan.robot_margin_m(bodies[r.id]))
    for p in scn.payloads:
        port = getattr(p, "port", None)
        bodies[p.id] = BodyState(
            p.id,
            "payload",
            p.position_m,
            radius_m=p.radius_m,
            height_m=2 * p.radius_m,
            mass_kg=p.mass_kg if getattr(p, "mass_declared", True) else None,
            ports=() if port is None else (port,),
        )
    docks = {
        d.id: DockState(d.id, d.port_position_m, d.port_axis) for d in getattr(scn, "docks", ())
    }
    crew = {c.id: c for c in getattr(scn, "crew", ())}
    module = scn.world.module
    picture = Picture(module, bodies, docks)
    facts = WorldFacts(
        module=module,
        robots=frozenset(r.id for r in scn.robots),
        payloads=frozenset(p.id for p in scn.payloads),
        docks=frozenset(docks),
        others=frozenset(crew),
        margin_m=margin or plan.robot_margin_m(BodyState("x", "robot", (0.0, 0.0, 0.0))),
    )
    return ScenarioWorld(picture, facts, crew, rule, scn)


def body_from_info(b: wire.BodyInfo) -> BodyState:
    """A :class:`fleet.plan.BodyState` from a describe reply's body."""
    v = b.vehicle
    kind = b.kind if b.kind in ("robot", "payload", "dock") else "other"
    if v is None:
        return BodyState(b.body_id, kind, b.position_m, b.quat_wxyz)  # type: ignore[arg-type]
    mass = v.mass.mass_kg if (kind != "payload" or b.mass_declared) else None
    return BodyState(
        b.body_id,
        kind,
        b.position_m,  # type: ignore[arg-type]
        b.quat_wxyz,  # type: ignore[arg-type]
        v.radius_m,
        v.height_m,
        mass,
        v.ports,
        v.screen_axis,
        vehicle=v,
    )


class WorldView:
    """What the manager knows of the world now (thread-safe).

    Parameters
    ----------
    world : the scenario's picture, facts, crew and transport rule at start.
    link : describes the world (``WorldRequest(op="describe")``).
    roster : robots first seen in a describe are added to it (absent).
    describe_every_s : the world is described at most this often unless events
        mark it dirty (wall s).
    monotonic : the clock the describe timing runs on (s).
    """

    def __init__(
        self,
        world: ScenarioWorld,
        link: FleetLink,
        roster: Roster,
        describe_every_s: float,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        self._lock = threading.RLock()
        self.link = link
        self.roster = roster
        self.describe_every_s = describe_every_s
        self.monotonic = monotonic
        self._picture = world.picture
        self._facts = world.facts
        self.crew = dict(world.crew)
        self.rule = world.rule
        self._motion: dict[str, plan.Motion] = {}  # body -> its motion over the describes
        self.sim_time_s: float | None = None
        self.coupled: set[frozenset[str]] = set()
        self.uncoupled: set[frozenset[str]] = set()  # pairs seen to uncouple
        self.battery_empty: set[str] = set()
        self._dock_tokens: dict[str, bool] = {}
        self._describe_due = 0.0  # next periodic describe (monotonic s)
        self._describe_next = 0.0  # no describe before this, even when dirty
        self._describe_dirty = True
        self._no_sim_until = 0.0
        self._sim_seen = False  # a simulator spoke (events, clock): describes must answer

    # -- what is known

    def picture(self) -> Picture:
        with self._lock:
            return self._picture

    def facts(self) -> WorldFacts:
        """The facts tasks are validated against (a transport's: with the payloads
        nobody can carry)."""
        with self._lock:
            return self._facts

    def set_hulks(self, hulks: frozenset[str], blocked_docks: frozenset[str]) -> None:
        """The hulks and the docks whose approach they block (:mod:`fleet.recovery`),
        kept in the picture (a describe keeps them)."""
        with self._lock:
            p = self._picture
            if p.hulks != hulks or p.blocked_docks != blocked_docks:
                self._picture = replace(p, hulks=hulks, blocked_docks=blocked_docks)

    def too_heavy(self) -> frozenset[str]:
        return plan.too_heavy(self.picture(), self.rule)

    # -- what the wire says

    def dock_token(self, dock_id: str, alive: bool) -> None:
        with self._lock:
            self._dock_tokens[dock_id] = alive
            d = self._picture.docks.get(dock_id)
            if d is None:
                d = DockState(dock_id, (0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
                if alive:
                    self._describe_dirty = True  # learn its port from its status
            self._set_dock(replace(d, alive=alive))

    def dock_status(self, dock_id: str, st: wire.DockStatus) -> None:
        with self._lock:
            self._set_dock(
                DockState(
                    dock_id,
                    st.port_position_m,  # type: ignore[arg-type]
                    st.port_axis,  # type: ignore[arg-type]
                    alive=self._dock_tokens.get(dock_id, True),
                    state=st.state,
                    reserved_by=st.reserved_by,
                    occupants=tuple(st.occupants),
                )
            )

    def _set_dock(self, d: DockState) -> None:
        docks = dict(self._picture.docks)
        docks[d.dock_id] = d
        self._picture = replace(self._picture, docks=docks)
        if d.dock_id not in self._facts.docks:
            self._facts = replace(self._facts, docks=self._facts.docks | {d.dock_id})

    def robot_status(self, robot_id: str, st: wire.Status) -> None:
        if st.battery_soc is not None and st.battery_soc > 0.0 and robot_id in self.battery_empty:
            with self._lock:
                self.battery_empty.discard(robot_id)  # charged again

    def _sim_spoke(self) -> None:
        # a simulator is there (it may have started after the manager's first describe)
        self._sim_seen = True
        self._no_sim_until = 0.0

    def event(self, ev: wire.Event) -> None:
        self._sim_spoke()
        with self._lock:
            pair = frozenset(ev.bodies[:2])
            if ev.kind == "coupled" and len(pair) == 2:
                self.coupled.add(pair)
                self.uncoupled.discard(pair)
            elif ev.kind == "uncoupled" and len(pair) == 2:
                self.coupled.discard(pair)
                self.uncoupled.add(pair)
            elif ev.kind == "battery_empty":
                self.battery_empty.update(ev.bodies)
            elif ev.kind in ("charging_started", "battery_full"):
                self.battery_empty.difference_update(ev.bodies)
            if ev.kind in ("spawned", "removed", "coupled", "uncoupled"):
                self._describe_dirty = True

    def clock(self, time_s: float) -> None:
        self.sim_time_s = time_s
        if not self._sim_seen:
            self._sim_spoke()

    def forget_coupled(self, robot_id: str, target: str) -> None:
        """Before a dock: an old coupled event of the pair must not count for it."""
        with self._lock:
            self.coupled.discard(frozenset((robot_id, target)))

    def forget_uncoupled(self, robot_id: str) -> None:
        """Before an undock: old uncoupled events of the robot must not count for it."""
        with self._lock:
            self.uncoupled = {p for p in self.uncoupled if robot_id not in p}

    # -- describing

    def refresh(self, force: bool = False) -> bool:
        """Describe the world (every ``describe_every_s``, at most 5 a second when
        events mark it dirty, at once when ``force``d).

        Returns whether the picture is fresh from the simulator now.
        """
        now = self.monotonic()
        if force and now < self._no_sim_until:
            return False
        if not force and (
            now < self._describe_next or (now < self._describe_due and not self._describe_dirty)
        ):
            return False
        # at most 5 describes a second even when events keep coming
        self._describe_next = now + 0.2
        self._describe_due = now + self.describe_every_s
        self._describe_dirty = False
        try:
            reply = self.link.world(wire.WorldRequest(op="describe"), 1.0 if force else 0.5)
        except (net.NoReplyError, net.RemoteError, wire.WireError):
            self._describe_due = now + 2.0
            if not self.sim_known():
                # no simulator yet: the scenario's picture stands, and no forced
                # describes meanwhile (each would wait for its timeout)
                self._no_sim_until = now + 2.0
            return False
        self._merge(reply)
        return True

    def _merge(self, reply: wire.WorldReply) -> None:
        bodies = {b.body_id: body_from_info(b) for b in reply.bodies}
        with self._lock:
            if reply.time_s is not None:
                self._track_motion(reply.time_s, bodies)
            merged = dict(self._picture.bodies)
            merged.update(bodies)
            self._picture = replace(
                self._picture, bodies=merged, links=tuple(reply.links), links_known=True
            )
            f = self._facts
            kinds = {
                k: frozenset(i for i, b in bodies.items() if b.kind == k)
                for k in ("robot", "payload", "dock", "other")
            }
            self._facts = replace(
                f,
                robots=f.robots | kinds["robot"],
                payloads=f.payloads | kinds["payload"],
                docks=f.docks | kinds["dock"],
                others=f.others | kinds["other"],
            )
            for rid in kinds["robot"]:
                if rid not in self.roster.ids():
                    self.roster.set_present(rid, False)

    def _track_motion(self, time_s: float, bodies: dict[str, BodyState]) -> None:
        """Each described body's velocity from its successive poses (sim time)."""
        for bid, b in bodies.items():
            m = self._motion.get(bid)
            self._motion[bid] = (
                plan.Motion(time_s, b.position_m)
                if m is None
                else m.update(time_s, b.position_m, MOTION_MIN_DT_S, MOTION_MAX_DT_S)
            )

    def sim_known(self) -> bool:
        """Whether a simulator is there: it described the world or spoke on the wire."""
        return self._sim_seen or self.picture().links_known

    def now(self, what: str) -> Picture:
        """The picture described afresh for a decision that needs it (a carry goal from
        where the robot coupled, whether it is docked already).

        Raises
        ------
        StaleWorld
            When a simulator has described the world before but did not answer now: a
            stale pose or coupling graph would send the robot to the wrong place (a
            loaded machine can delay one describe).
        """
        if not self.refresh(force=True) and self.sim_known():
            raise StaleWorld(f"{what}: the simulator did not describe the world in time")
        return self.picture()

    def robot_now(self, rid: str, fresh: bool) -> BodyState:
        if fresh:
            # e.g. the pose it coupled at, this very tick
            return self.now(f"robot {rid}'s pose").robot(rid)
        return self.picture().robot(rid)

    # -- questions about bodies

    def target_at(self, step: Step, sim_time_s: float | None) -> Callable[[float], Point] | None:
        """Where a telepresence target will be ``lead_s`` after ``sim_time_s`` (the
        robot's clock): a point stays; a crew member on its path; a body at constant
        velocity from its last describe (:class:`fleet.plan.Motion`, clipped to the
        module; where last described when never seen twice). None: not in the world."""
        if step.target_m is not None:
            point = step.target_m
            return lambda _lead_s: point
        t = sim_time_s if sim_time_s is not None else (self.sim_time_s or 0.0)
        crew = self.crew.get(step.target_id or "")
        if crew is not None:
            return lambda lead_s: tuple(map(float, crew.position_at(t + lead_s)))  # type: ignore[return-value]
        pic = self.picture()
        b = pic.bodies.get(step.target_id or "")
        if b is None:
            return None
        with self._lock:
            m = self._motion.get(b.body_id)
        if m is None:
            return lambda _lead_s: b.position_m
        now = max(t, m.time_s)  # a describe fresher than the robot's last status
        return lambda lead_s: m.at(now + lead_s, pic.module)

    def aim(self, step: Step, robot: BodyState, sim_time_s: float | None) -> Point | None:
        """The point a telepresence goto faces: a fixed point as it is; a moving
        target where it will be when the robot reaches its standoff
        (:func:`fleet.plan.predicted_aim`). None: the target is not in the world."""
        at = self.target_at(step, sim_time_s)
        if at is None or step.target_m is not None:
            return None if at is None else step.target_m
        aim, lead = plan.predicted_aim(
            self.picture(), robot, at, step.standoff_m or 1.0, step.max_speed_m_s
        )
        log.debug("telepresence %s: aim %s, %.2f s ahead", step.target_id, aim, lead)
        return aim

    def already_docked(self, rid: str, target: str, st: wire.Status | None) -> bool:
        """Whether ``rid`` is coupled to ``target`` now: the simulator's coupling graph
        (described afresh), else (no simulator answering) its anchored mode for a
        dock or the coupled events seen."""
        pic = self.now(f"whether {rid} is docked to {target}")
        if pic.links_known:
            return pic.linked(rid, target)
        if target in pic.docks:
            return st is not None and st.mode in ("docked", "charging")
        with self._lock:
            return frozenset((rid, target)) in self.coupled

    def uncoupled_seen(self, rid: str, target: str | None) -> bool:
        """Whether ``rid`` was seen to uncouple (from ``target``, when named)."""
        with self._lock:
            return any(rid in p and (target is None or target in p) for p in self.uncoupled)

    def coupled_seen(self, rid: str, target: str) -> bool:
        with self._lock:
            return frozenset((rid, target)) in self.coupled

    def dock_held_by(self, robot_id: str) -> str | None:
        for d in self.picture().docks.values():
            if d.reserved_by == robot_id:
                return d.dock_id
        return None

    def payload_note(self, kind: str, payload_id: str | None, robots: list[str]) -> str:
        """For a transport whose payload is coupled to a robot it loses: say so."""
        if kind != "transport" or payload_id is None:
            return ""
        pic = self.picture()
        with self._lock:
            held = [
                r
                for r in robots
                if frozenset((r, payload_id)) in self.coupled
                or r in pic.component(payload_id) - {payload_id}
            ]
        if not held:
            return ""
        return (
            f"; {payload_id} is coupled to {', '.join(held)}: the next attempt frees it first"
            " and docks to it where it is"
        )
