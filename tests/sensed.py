"""The neighbours an agent gets, for in-process reference runs.

A lockstep run over the wire must equal, tick for tick, an in-process run of the
same autopilots; since the safety filter's neighbours come with the sensors, the
in-process run must feed each autopilot the very rows its agent reads: the
simulator's :func:`sim.server.wire_neighbours` through the agent's
:func:`robot_agent.inboxes.sensed_neighbours`.
"""

from __future__ import annotations

from cobot import wire
from robot_agent.inboxes import Gathered, sensed_neighbours
from sim.publish import wire_neighbours
from sim.world import World

_TEMPLATE = wire.Sensors(
    robot_id="x",
    tick=0,
    time_s=0.0,
    position_m=(0.0, 0.0, 0.0),
    velocity_m_s=(0.0, 0.0, 0.0),
    quat_wxyz=(1.0, 0.0, 0.0, 0.0),
    omega_rad_s=(0.0, 0.0, 0.0),
)


def sensed_in_process(world: World) -> list[Gathered]:
    """Every robot's neighbours now, rows as ``world.robot_ids``."""
    return [
        sensed_neighbours(wire.replace(_TEMPLATE, neighbours=n))
        for n in wire_neighbours(world.neighbours_batch())
    ]
