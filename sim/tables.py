"""The world's tables: what :class:`sim.world.World` and its rooms share.

One :class:`WorldTables` holds the world's state (MuJoCo's :class:`sim.physics.Physics`,
the body records, the docks, the crew, the coupling links, the armed ports, the
contact episodes, the energy accounts, the port table, the clock) and the
primitives every room needs over it: look-ups that raise a clear error, the
structural edits (welds, recompiles) that keep the derived tables in step, the
stacks, the events. The rooms (:mod:`sim.links` coupling and contacts,
:mod:`sim.readout` the readings) are functions over it; :class:`sim.world.World`
composes them and is the :class:`sim.api.WorldAPI`.

The contract for a room or a subclass of the world (:class:`sim.planar.PlanarWorld`):
read the public attributes; change the structure only through :meth:`recompile`
(after a ``Physics`` spec edit), which bumps :attr:`WorldTables.structure`; the
``ports`` table is rebuilt by every recompile (read it through the tables each time).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from cobot import so3
from cobot.scenario import ID_RE
from sim import battery, coupling
from sim.api import FREE_KINDS, Link, Stack, WorldEvent
from sim.bodies import Body, Crew, DockFrame
from sim.config import WorldConfig
from sim.contacts import ContactEpisodes
from sim.energy import EnergyAccounts
from sim.graph import stack_map
from sim.physics import Physics
from sim.ports import PortOwner, PortTable
from sim.sensors import NoiseDraws, robot_key

Array = NDArray[np.float64]


class WorldTables:
    """The world's state and the primitives over it.

    Parameters
    ----------
    config : the world's configuration (checked by the caller).

    Attributes
    ----------
    config, rule : the configuration and its coupling rule.
    ph : MuJoCo's model, data, rows and welds (:class:`sim.physics.Physics`).
    bodies : body id -> its record, in the order they were added.
    docks, crew : dock id -> its frame; crew id -> its path.
    robots : robot ids in the order they were added.
    kind_of : body id -> its kind.
    links : the coupled port pairs by body pair.
    armed : robot id -> its armed ports (as set).
    contacts, energy : contact episodes; batteries and dock accounts.
    ports : the port table (rebuilt by every :meth:`recompile`).
    tick : control periods stepped so far.
    draws, noise_keys : the sensor noise draws and each robot's key.
    structure : a counter bumped at every recompile (what was built from the
        tables before is stale when it changed).
    """

    def __init__(self, config: WorldConfig) -> None:
        self.config = config
        self.rule = config.coupling_rule
        self.ph = Physics(config)
        self.bodies: dict[str, Body] = {}
        self.docks: dict[str, DockFrame] = {}
        self.crew: dict[str, Crew] = {}
        self.robots: list[str] = []
        self.kind_of: dict[str, str] = {}
        self.links: dict[frozenset[str], Link] = {}
        self.armed: dict[str, frozenset[str]] = {}
        gap_ticks = round(config.contact_gap_s / config.control_period_s)
        self.contacts = ContactEpisodes(gap_ticks)
        self.energy = EnergyAccounts(config.control_period_s)
        self.tick = 0
        self.draws = NoiseDraws()
        self.noise_keys: dict[str, int] = {}
        self.structure = 0
        self._stacks: dict[str, Stack] | None = None
        self.relayout()

    @property
    def time_s(self) -> float:
        """Simulated time: ``tick * control_period_s``."""
        return self.tick * self.config.control_period_s

    # --------------------------------------------------------------- look-ups

    def body(self, body_id: str) -> Body:
        try:
            return self.bodies[body_id]
        except (KeyError, TypeError):
            raise ValueError(f"unknown body {body_id!r} (bodies: {sorted(self.bodies)})") from None

    def robot(self, robot_id: str) -> Body:
        b = self.bodies.get(robot_id) if isinstance(robot_id, str) else None
        if b is None:
            raise ValueError(f"unknown robot {robot_id!r} (robots: {self.robots})")
        if b.kind != "robot":
            raise ValueError(f"{robot_id!r} is a {b.kind}, not a robot")
        return b

    def free(self, body_id: str) -> Body:
        b = self.body(body_id)
        if b.kind not in FREE_KINDS:
            raise ValueError(f"{body_id!r} is a {b.kind}, not a robot or payload")
        return b

    def dock(self, dock_id: str) -> DockFrame:
        d = self.docks.get(dock_id) if isinstance(dock_id, str) else None
        if d is None:
            raise ValueError(f"unknown dock {dock_id!r} (docks: {sorted(self.docks)})")
        return d

    def port_index(self, body_id: str, port: str) -> int:
        b = self.body(body_id)
        k = self.ports.index.get((body_id, port)) if isinstance(port, str) else None
        if k is None:
            names = [p.name for p in b.ports]
            raise ValueError(f"body {body_id!r} has no port {port!r} (ports: {names})")
        return k

    def port_pose(self, body_id: str, port: str) -> tuple[Array, Array]:
        """A port's world position (3,) m and outward unit axis (3,) now."""
        k = self.port_index(body_id, port)
        idx = np.array([k], dtype=np.intp)
        pos, axis, _, _ = self.ports.world_states(idx, self.ph.qpos7, self.ph.qvel6)
        return pos[0], axis[0]

    def rows(self, robot_ids: Sequence[str] | None) -> tuple[tuple[str, ...], NDArray[np.intp]]:
        """Robot ids (default: all, in the order they were added) and their state rows."""
        ids = tuple(self.robots) if robot_ids is None else tuple(robot_ids)
        rows = np.array([self.ph.row[self.robot(r).body_id] for r in ids], dtype=np.intp)
        return ids, rows

    def check_new_id(self, body_id: str, what: str) -> None:
        if not isinstance(body_id, str) or not ID_RE.match(body_id):
            raise ValueError(f"{what}: id must be 1-64 characters of A-Z a-z 0-9 _ -")
        if body_id in self.bodies:
            raise ValueError(f"{what}: a body with this id already exists")

    # -------------------------------------------------------------- structure

    def forget(self, body_id: str) -> None:
        """Drop a body's records (its MuJoCo body is the caller's; recompile next)."""
        del self.bodies[body_id]
        self.docks.pop(body_id, None)
        self.energy.docks.pop(body_id, None)
        self.crew.pop(body_id, None)

    def frame_pose(self, body_id: str) -> Array:
        """The MuJoCo frame's pose as (7,) ``[p; q_wxyz]``: a free body's centre of mass
        and attitude, a dock's port frame."""
        b = self.body(body_id)
        if b.kind == "dock":
            d = self.docks[body_id]
            return np.concatenate([d.position_m, d.quat_wxyz])
        return self.ph.data.qpos[b.qadr : b.qadr + 7].copy()

    def add_weld(self, a: str, b: str) -> None:
        self.ph.add_weld(a, b, self.frame_pose(a), self.frame_pose(b))

    def delete_weld(self, key: frozenset[str]) -> None:
        self.ph.delete_weld(key)
        self.links.pop(key, None)

    def recompile(self) -> None:
        """Recompile MuJoCo's model keeping every body's state; the derived tables follow."""
        old_row = self.ph.recompile(self.bodies, self.crew, self.docks, self.time_s)
        self.relayout(keep_from=old_row)

    def relayout(self, keep_from: Mapping[str, int] | None = None) -> None:
        """After a (re)compile: the rooms' rows and tables (``keep_from``: the rows
        before, whose battery states carry over)."""
        if keep_from is None:
            self.ph.layout(self.bodies, self.crew, self.docks)
        order = [self.bodies[b] for b in self.ph.order]
        self.robots = [b.body_id for b in self.bodies.values() if b.kind == "robot"]
        self.kind_of = {b.body_id: b.kind for b in self.bodies.values()}
        self.noise_keys = {b.body_id: robot_key(b.body_id) for b in order if b.kind == "robot"}
        self.energy.layout(
            self.ph.order,
            [b.battery or battery.BatteryParams() for b in order],
            [b.kind == "robot" for b in order],
            [b.initial_soc if b.kind == "robot" else 1.0 for b in order],
            keep_from,
        )
        self._stacks = None
        owners = [
            PortOwner(
                b.body_id,
                b.kind,
                b.ports,
                b.com_m,
                self.docks[b.body_id].position_m if b.kind == "dock" else None,
                self.docks[b.body_id].quat_wxyz if b.kind == "dock" else None,
            )
            for b in self.bodies.values()
        ]
        self.ports = PortTable(owners, self.ph.row, self.links.values())
        self.refresh_armed()
        self.structure += 1

    def refresh_armed(self) -> None:
        self.ports.refresh_armed(self.armed, {k: d.armed for k, d in self.docks.items()})

    # ----------------------------------------------------------------- stacks

    def stack_map(self) -> dict[str, Stack]:
        """Body id -> its stack, for coupled bodies (cached until the links change)."""
        if self._stacks is None:
            self._stacks = stack_map(self.kind_of, self.links.values())
        return self._stacks

    def same_stack(self, a: str, b: str) -> bool:
        st = self.stack_map().get(a)
        return st is not None and b in st.members

    def coupled(self, a: str, b: str) -> bool:
        """Whether a and b are welded or in one stack."""
        return frozenset((a, b)) in self.ph.welds or self.same_stack(a, b)

    def part(self, members: Sequence[str]) -> coupling.Part:
        """The rigid part made of these bodies (fixed if a dock is among them)."""
        fixed = any(self.bodies[x].kind == "dock" for x in members)
        free = [x for x in members if self.bodies[x].kind in FREE_KINDS]
        if not free:
            d = self.docks[members[0]]
            return coupling.Part(1.0, d.position_m.copy(), np.eye(3), True)
        rows = np.array([self.ph.row[x] for x in free], dtype=np.intp)
        q7 = self.ph.qpos7[rows]
        return coupling.part_of(
            np.array([self.bodies[x].mass.mass_kg for x in free]),
            q7[:, :3],
            so3.quat_to_rot(q7[:, 3:]).reshape(len(free), 3, 3),
            np.array([self.bodies[x].mass.inertia for x in free]),
            fixed,
        )

    # ----------------------------------------------------------------- events

    def event(self, kind: str, bodies: tuple[str, ...], detail: dict[str, object]) -> WorldEvent:
        return WorldEvent(kind, self.tick, self.time_s, bodies, detail)
