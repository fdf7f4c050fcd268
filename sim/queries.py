"""The simulator's ``sim/world`` queries: spawn, remove, uncouple, arm, describe.

:class:`WorldQueries` applies a decoded ``WorldRequest`` to the world it is
handed and builds the ``WorldReply``; the server decides when (describes at
once, changes between ticks) and replies on the wire.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cobot import so3, wire
from cobot.vehicle import MassProperties, Vehicle
from sim.api import DOCK_PORT, PAYLOAD_PORT, WorldAPI
from sim.publish import Publishers, wire_link

Array = NDArray[np.float64]


class WorldQueries:
    """Applies ``sim/world`` requests to one world.

    Parameters
    ----------
    world : the world (the server's thread only).
    noise_std : the sensor noise figures every reply carries.
    publishers : where the ``spawned``, ``removed`` and ``uncoupled`` events go.
    on_change : called after every spawn or remove (also a failed one), so the
        server's bookkeeping follows whatever the world holds.
    stats_json : the server's counters, the ``describe`` reply's reason.
    has_agent : whether a robot's agent is there (its token): ``arm`` is for robots
        without one only (a hulk's latches; a live robot arms its own ports).
    """

    def __init__(
        self,
        world: WorldAPI,
        noise_std: tuple[float, float, float, float],
        publishers: Publishers,
        on_change: Callable[[], None],
        stats_json: Callable[[], str],
        has_agent: Callable[[str], bool] = lambda _robot_id: False,
    ) -> None:
        self.world = world
        self._has_agent = has_agent
        #: robots whose ports an ``arm`` set (hulks): real time keeps them from their
        #: last motors until their agent is back
        self.hulk_armed: set[str] = set()
        self._noise_std = noise_std
        self._pub = publishers
        self._on_change = on_change
        self._stats_json = stats_json

    def reply(self, ok: bool, reason: str = "", **kw: Any) -> wire.WorldReply:
        """A ``WorldReply`` with the module box, control period, noise, tick and time."""
        module = self.world.config.module
        return wire.WorldReply(
            ok=ok,
            reason=reason[: wire.MAX_STR_LEN],
            tick=self.world.tick,
            time_s=self.world.time_s,
            module_min_m=module.min_m,
            module_max_m=module.max_m,
            control_period_s=self.world.config.control_period_s,
            sensor_noise_std=self._noise_std,
            **kw,
        )

    def links(self) -> tuple[wire.CouplingLink, ...]:
        return tuple(wire_link(x) for x in self.world.links())

    def apply(self, req: wire.WorldRequest) -> wire.WorldReply:
        """Apply one request to the world (between ticks, except ``describe``) and
        answer it; a refusal leaves the world unchanged and says why."""
        w = self.world
        if req.op == "describe":
            if req.body_id is not None and req.body_id not in w.body_ids:
                return self.reply(False, f"describe: unknown body {req.body_id!r}")
            ids = w.body_ids if req.body_id is None else (req.body_id,)
            return self.reply(
                True,
                self._stats_json(),
                body_id=req.body_id,
                bodies=self.infos(ids),
                links=self.links(),
            )
        body_id = req.body_id
        assert body_id is not None  # WorldRequest.validate: spawn_*, remove, uncouple need one
        if req.op == "uncouple":
            try:
                events = w.uncouple(body_id, req.other_id, req.separation_m_s, req.requester)
            except ValueError as exc:  # the world is unchanged
                return self.reply(False, f"uncouple: {exc}", body_id=body_id)
            self._pub.world_events(events)
            return self.reply(True, body_id=body_id, links=self.links())
        if req.op == "arm":
            return self._arm(req, body_id)
        try:
            if req.op == "spawn_robot":
                assert req.vehicle is not None
                pose = (req.position_m, req.quat_wxyz, req.velocity_m_s, req.omega_rad_s)
                w.add_robot(body_id, req.vehicle, *pose)
            elif req.op == "spawn_payload":
                assert req.vehicle is not None
                # A payload is a sphere of the vehicle's mass and envelope radius; its
                # port the vehicle's "grip" if it has one, else on top.
                grips = [x for x in req.vehicle.ports if x.name == PAYLOAD_PORT]
                port = grips[0] if grips else None
                w.add_payload(
                    body_id,
                    req.vehicle.mass.mass_kg,
                    req.vehicle.radius_m,
                    req.position_m,
                    req.quat_wxyz,
                    req.velocity_m_s,
                    req.omega_rad_s,
                    port_position_m=None if port is None else port.position_m,
                    port_axis=(0.0, 0.0, 1.0) if port is None else port.axis,
                    mass_declared=req.mass_declared,
                )
            elif req.op == "spawn_dock":
                assert req.vehicle is not None
                pos, axis = _dock_port_of(req.vehicle, req.position_m, req.quat_wxyz)
                w.add_dock(
                    body_id,
                    pos,
                    axis,
                    half_width_m=req.vehicle.radius_m,
                    depth_m=req.vehicle.height_m,
                )
            else:  # remove
                w.remove(body_id)
        except ValueError as exc:  # the world is unchanged; its message names what is wrong
            return self.reply(False, f"{req.op}: {exc}", body_id=body_id)
        finally:
            # Even after a failure: the bookkeeping must follow whatever the world holds.
            self._on_change()
        if req.op == "remove":
            self._pub.event(w, "removed", (body_id,))
            return self.reply(True, body_id=body_id)
        self._pub.event(w, "spawned", (body_id,), {"kind": w.kind(body_id)})
        return self.reply(True, body_id=body_id, bodies=self.infos((body_id,)))

    def _arm(self, req: wire.WorldRequest, body_id: str) -> wire.WorldReply:
        """Arm (or disarm) free ports of a robot without an agent: a hulk's latches,
        so that a live robot can dock to it and a dock can take it (its recovery)."""
        w = self.world
        if body_id not in w.body_ids or w.kind(body_id) != "robot":
            return self.reply(False, f"arm: {body_id!r} is not a robot of the world")
        if self._has_agent(body_id):
            return self.reply(False, f"arm: {body_id} has an agent: ask it (its task key, op arm)")
        busy = {x.port_a for x in w.links() if x.body_a == body_id}
        busy |= {x.port_b for x in w.links() if x.body_b == body_id}
        names = [p.name for p in w.ports(body_id)]
        unknown = [p for p in req.ports if p not in names]
        if unknown:
            return self.reply(False, f"arm: {body_id} has no port {unknown[0]!r} (ports {names})")
        chosen = set(req.ports or [p for p in names if p not in busy])
        now = set(w.armed_ports(body_id))
        try:
            w.set_armed(body_id, (now | chosen) if req.armed else (now - chosen))
        except ValueError as exc:
            return self.reply(False, f"arm: {exc}", body_id=body_id)
        self.hulk_armed.add(body_id)
        return self.reply(True, body_id=body_id, bodies=self.infos((body_id,)))

    def infos(self, ids: tuple[str, ...]) -> tuple[wire.BodyInfo, ...]:
        """``BodyInfo`` of the bodies (crew members with their sphere; they move on
        their scenario path). A payload whose mass is not declared gets a geometry-only vehicle
        (its port and envelope, a placeholder mass of 1 kg): agents need its port,
        and ``mass_declared = false`` tells them the mass is not its own."""
        w = self.world
        if not ids:
            return ()
        kinds = {b.body_id: b for b in w.bodies()}
        batch = w.truth_batch(ids)
        p, q = batch.position_m.tolist(), batch.quat_wxyz.tolist()
        v, om = batch.velocity_m_s.tolist(), batch.omega_rad_s.tolist()
        out = []
        for i, b in enumerate(ids):
            info = kinds[b]
            vehicle = w.body_vehicle(b)
            if info.kind == "payload" and not info.mass_declared and vehicle is not None:
                vehicle = _geometry_only(vehicle)
            st = w.stack(b)
            out.append(
                wire.BodyInfo(
                    body_id=b,
                    kind=info.kind,
                    position_m=tuple(p[i]),
                    quat_wxyz=tuple(q[i]),
                    vehicle=vehicle,
                    stack_id=None if st is None else st.stack_id,
                    battery_soc=w.battery_soc(b) if info.kind == "robot" else None,
                    mass_declared=info.mass_declared,
                    armed_ports=w.armed_ports(b),
                    velocity_m_s=tuple(v[i]),
                    omega_rad_s=tuple(om[i]),
                )
            )
        return tuple(out)


def _geometry_only(v: Vehicle) -> Vehicle:
    """A payload's vehicle without its mass: ports and envelope, a placeholder 1 kg."""
    return dataclasses.replace(
        v, name="undeclared", mass=MassProperties.solid_sphere(1.0, v.radius_m)
    )


def _dock_port_of(
    vehicle: Vehicle, position_m: Sequence[float], quat_wxyz: Sequence[float]
) -> tuple[Array, Array]:
    """A spawned dock's port in the world: the vehicle's port ``dock`` at the pose (none:
    the pose's origin and body +z)."""
    r = so3.quat_to_rot(quat_wxyz)
    ports = [x for x in vehicle.ports if x.name == DOCK_PORT]
    if ports:
        local, axis = np.asarray(ports[0].position_m, float), np.asarray(ports[0].axis, float)
    else:
        local, axis = np.zeros(3), np.array([0.0, 0.0, 1.0])
    a = r @ axis
    return np.asarray(position_m, float) + r @ local, a / np.linalg.norm(a)
