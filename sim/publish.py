"""The simulator's publishers: sensors, truth, clock, events and dock flows.

One :class:`Publishers` per server, declared on its session; each call reads
the world it is handed (:class:`sim.api.WorldAPI`) and puts the messages of
:mod:`cobot.wire` on their keys. Lockstep must not lose a message (a lost
``Sensors`` is a timeout): everything goes with ``BLOCK``; in real time the
truth goes with ``DROP`` so that a slow observer does not slow the world.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence

import numpy as np
import zenoh
from numpy.typing import NDArray

from cobot import net, wire
from sim.api import Link, NeighbourBatch, SensedObstacle, WorldAPI, WorldEvent

log = logging.getLogger("cobot.sim")

#: Sim seconds between two ``DockFlow`` of a dock through which nothing flows.
DOCK_FLOW_EVERY_S = 1.0

Array = NDArray[np.float64]


class Publishers:
    """Every publisher of the simulator and what it remembers between ticks.

    Parameters
    ----------
    session : the open Zenoh session.
    keys : the fleet's key expressions.
    realtime : the clock mode (the truth's congestion control, the Clock's mode).
    truth_every : publish the ground truth every this many ticks.
    """

    def __init__(
        self, session: zenoh.Session, keys: wire.Keys, realtime: bool, truth_every: int
    ) -> None:
        self._session = session
        self._keys = keys
        self._mode = "realtime" if realtime else "lockstep"
        self._truth_every = truth_every
        self.events_published = 0
        block = zenoh.CongestionControl.BLOCK
        truth_cc = zenoh.CongestionControl.DROP if realtime else block
        self._clock = session.declare_publisher(keys.clock(), congestion_control=block)
        self._events = session.declare_publisher(keys.events(), congestion_control=block)
        self._truth = session.declare_publisher(keys.truth_frame(), congestion_control=truth_cc)
        self.sensors: dict[str, zenoh.Publisher] = {}
        self.flow: dict[str, zenoh.Publisher] = {}
        self._links_seen: tuple[Link, ...] | None = None
        self._coupling_of: dict[str, wire.Coupling] = {}
        self._flow_tick: dict[str, int] = {}  # tick of each dock's last DockFlow
        # what each dock's last DockFlow said: (supplying, occupants, power on)
        self._flow_said: dict[str, tuple[bool, tuple[str, ...], bool]] = {}

    def sync(self, robots: Sequence[str], docks: Sequence[str]) -> set[str]:
        """Sensors and flow publishers for exactly these robots and docks; returns the
        robots whose publisher went (removed from the world)."""
        block = zenoh.CongestionControl.BLOCK
        for r in robots:
            if r not in self.sensors:
                self.sensors[r] = self._session.declare_publisher(
                    self._keys.sensors(r), congestion_control=block
                )
        gone = set(self.sensors) - set(robots)
        for r in gone:
            net.undeclare(self.sensors.pop(r))
        for d in docks:
            if d not in self.flow:
                self.flow[d] = self._session.declare_publisher(
                    self._keys.dock_flow(d), congestion_control=block
                )
        for d in set(self.flow) - set(docks):
            net.undeclare(self.flow.pop(d))
            self._flow_tick.pop(d, None)
            self._flow_said.pop(d, None)
        return gone

    def close(self) -> None:
        """Undeclare every publisher (sensors and flows first)."""
        for p in [*self.sensors.values(), *self.flow.values()]:
            net.undeclare(p)
        for p in (self._clock, self._events, self._truth):
            net.undeclare(p)
        self.sensors, self.flow = {}, {}

    def event(
        self,
        world: WorldAPI,
        kind: str,
        bodies: tuple[str, ...],
        detail: dict[str, object] | None = None,
    ) -> None:
        """One server event (spawned, removed, robot_timeout) at the world's tick."""
        ev = wire.Event(
            kind=kind,
            tick=world.tick,
            time_s=world.time_s,
            bodies=bodies,
            detail=detail or {},
        )
        self._events.put(wire.encode(ev))
        self.events_published += 1
        log.info("event %s %s %s", kind, ",".join(bodies), detail or "")

    def world_events(self, events: Iterable[WorldEvent]) -> None:
        """The world's own events, in their order."""
        for e in events:
            msg = wire.Event(
                kind=e.kind, tick=e.tick, time_s=e.time_s, bodies=e.bodies, detail=e.detail
            )
            self._events.put(wire.encode(msg))
            self.events_published += 1
            log.info("event %s %s %s", e.kind, ",".join(e.bodies), e.detail)

    def _couplings(self, world: WorldAPI) -> dict[str, wire.Coupling]:
        """Robot id -> its stack's ``Coupling`` (rebuilt only when the links change)."""
        links = world.links()
        if links != self._links_seen:
            self._links_seen = links
            out: dict[str, wire.Coupling] = {}
            for st in world.stacks():
                msg = wire.Coupling(
                    stack_id=st.stack_id,
                    members=st.members,
                    member_kinds=st.kinds,
                    member_position_m=_rows(st.position_m),
                    member_quat_wxyz=_rows(st.quat_wxyz),
                    links=tuple(wire_link(x) for x in st.links),
                )
                for m, kind in zip(st.members, st.kinds, strict=True):
                    if kind == "robot":
                        out[m] = msg
            self._coupling_of = out
        return self._coupling_of

    def tick(self, w: WorldAPI) -> None:
        """Sensors of every robot, the truth (every ``truth_every`` ticks), dock flows,
        the clock."""
        tick, t = w.tick, w.time_s
        if w.robot_ids:
            b = w.sensors_batch()
            p, v = b.position_m.tolist(), b.velocity_m_s.tolist()
            q, om = b.quat_wxyz.tolist(), b.omega_rad_s.tolist()
            soc, charge = (x.tolist() for x in w.battery_batch(b.ids))
            coupling = self._couplings(w)
            sensed = w.obstacles_batch(b.ids)
            near = neighbour_rows(w.neighbours_batch())  # rows as b.ids: both all robots
            # Hot path: the world's values are valid by construction, so each Sensors
            # is encoded straight from its fields (the agents validate on decode).
            for i, r in enumerate(b.ids):
                data = wire.encode_trusted(
                    wire.Sensors,
                    {
                        "robot_id": r,
                        "tick": tick,
                        "time_s": t,
                        "position_m": p[i],
                        "velocity_m_s": v[i],
                        "quat_wxyz": q[i],
                        "omega_rad_s": om[i],
                        "battery_soc": soc[i],
                        "charge_power_w": charge[i] if charge[i] > 0.0 else None,
                        "coupling": coupling.get(r),
                        "obstacles": _wire_obstacles(sensed.get(r)),
                        "neighbours": near[i],
                    },
                )
                self.sensors[r].put(data)
        if tick % self._truth_every == 0:
            self._truth_frame(w)
        if w.dock_ids:
            self._flows(w)
        self._clock.put(
            wire.encode(
                wire.Clock(tick=tick, time_s=t, mode=self._mode, dt_s=w.config.control_period_s)
            )
        )

    def _flows(self, w: WorldAPI) -> None:
        """``DockFlow`` of every dock that supplied power in the last period, of every
        dock whose supply stopped, occupants or switch changed (the tick it happens: a
        station must not report charging after the robot left), and of every dock at
        least once per second of sim time."""
        every = max(1, round(DOCK_FLOW_EVERY_S / w.config.control_period_s))
        for d in w.dock_ids:
            st = w.dock(d)
            last = self._flow_tick.get(d)
            said = (st.supplied_w > 0.0, tuple(st.occupants), bool(st.power_on))
            if (
                st.supplied_w <= 0.0
                and last is not None
                and w.tick - last < every
                and self._flow_said.get(d) == said
            ):
                continue
            msg = wire.DockFlow(
                dock_id=d,
                tick=w.tick,
                time_s=w.time_s,
                power_on=st.power_on,
                occupants=st.occupants,
                supplied_w=st.supplied_w,
                loss_w=st.loss_w,
                shares=tuple(
                    wire.ChargeShare(
                        robot_id=x.robot_id,
                        depth=x.depth,
                        power_w=x.power_w,
                        battery_soc=x.battery_soc,
                    )
                    for x in st.shares
                ),
                energy_supplied_j=st.energy_supplied_j,
                energy_stored_j=st.energy_stored_j,
                energy_lost_j=st.energy_lost_j,
                consumed_w=st.consumed_w,
                energy_consumed_j=st.energy_consumed_j,
            )
            self.flow[d].put(wire.encode(msg))
            self._flow_tick[d] = w.tick
            self._flow_said[d] = said

    def _truth_frame(self, w: WorldAPI) -> None:
        # Hot path (every tick by default): the world's values are valid by construction,
        # so the frame is encoded straight from its fields, as the Sensors are (building
        # and validating a TruthFrame of 50 bodies cost more than the world's step).
        tb = w.truth_batch()
        data = wire.encode_trusted(
            wire.TruthFrame,
            {
                "tick": tb.tick,
                "time_s": tb.time_s,
                "body_ids": tb.ids,
                "position_m": tb.position_m.tolist(),
                "quat_wxyz": tb.quat_wxyz.tolist(),
                "velocity_m_s": tb.velocity_m_s.tolist(),
                "omega_rad_s": tb.omega_rad_s.tolist(),
            },
        )
        self._truth.put(data)


def _rows(a: Array) -> tuple[tuple[float, ...], ...]:
    return tuple(map(tuple, a.tolist()))


def wire_link(x: Link) -> wire.CouplingLink:
    return wire.CouplingLink(body_a=x.body_a, port_a=x.port_a, body_b=x.body_b, port_b=x.port_b)


def _wire_obstacles(sensed: Sequence[SensedObstacle] | None) -> tuple[wire.Obstacle, ...] | None:
    """The sensed crew members as the wire's obstacles (None: nobody in range)."""
    if not sensed:
        return None
    return tuple(
        wire.Obstacle(
            body_id=o.body_id,
            position_m=tuple(o.position_m.tolist()),
            velocity_m_s=tuple(o.velocity_m_s.tolist()),
            radius_m=o.radius_m,
        )
        for o in sensed
    )


def neighbour_rows(batch: NeighbourBatch) -> list[list[dict[str, object]] | None]:
    """Each robot's sensed neighbours as the wire's ``Sensors.neighbours`` maps (rows
    of ``batch``; None: nobody in range). One map per robot and tick, shared by
    every robot that senses it. Hot path."""
    p, v, r = batch.position_m.tolist(), batch.velocity_m_s.tolist(), batch.radius_m.tolist()
    rows = [
        {"robot_id": rid, "position_m": p[j], "velocity_m_s": v[j], "radius_m": r[j]}
        for j, rid in enumerate(batch.ids)
    ]
    return [[rows[j] for j in near] if near else None for near in batch.near]


def wire_neighbours(batch: NeighbourBatch) -> list[tuple[wire.Neighbour, ...] | None]:
    """:func:`neighbour_rows` as :class:`cobot.wire.Neighbour` structs (what an agent
    decodes; for in-process runs)."""
    return [
        None if rows is None else tuple(wire.Neighbour(**row) for row in rows)  # type: ignore[arg-type]
        for rows in neighbour_rows(batch)
    ]
