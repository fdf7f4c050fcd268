"""The world's energy accounts: every robot's battery and every dock's books.

Pure bookkeeping over numpy rows (one row per free body, in the world's body
order; payload rows have no avionics and no rated power and stay full): the
world hands in what it knows (each period's mean ``|u|^1.5`` per rotor, the
stacks the docks are in) and gets back the events to report. Physics and
numbers: :mod:`sim.battery`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sim import battery, coupling
from sim.api import ChargeShare, DockState, Stack

Array = NDArray[np.float64]

#: A state of charge this close to 1 counts as full.
FULL_TOL = 1e-12

#: An event to report: (kind, body id, detail).
EnergyEvent = tuple[str, str, dict[str, object]]


@dataclass
class DockAccount:
    """One dock's electrical side: rating, switch, the last period's flow (W) and
    the energies since it was added (J)."""

    rated_power_w: float
    link_efficiency: float
    power_on: bool = True
    supplied_j: float = 0.0
    stored_j: float = 0.0
    lost_j: float = 0.0
    consumed_j: float = 0.0
    supplied_w: float = 0.0
    loss_w: float = 0.0
    consumed_w: float = 0.0
    shares: tuple[ChargeShare, ...] = ()

    def state(
        self,
        dock_id: str,
        port_position_m: Array,
        port_axis: Array,
        armed: bool,
        occupants: tuple[str, ...],
    ) -> DockState:
        """The dock's :class:`sim.api.DockState` with its port, armed flag and occupants."""
        return DockState(
            dock_id,
            tuple(map(float, port_position_m)),  # type: ignore[arg-type]
            tuple(map(float, port_axis)),  # type: ignore[arg-type]
            self.rated_power_w,
            self.link_efficiency,
            self.power_on,
            armed,
            occupants,
            self.supplied_w,
            self.loss_w,
            self.consumed_w,
            self.shares,
            self.supplied_j,
            self.stored_j,
            self.lost_j,
            self.consumed_j,
        )


class EnergyAccounts:
    """Batteries per body row and the docks' accounts.

    Parameters
    ----------
    control_period_s : the period every :meth:`update` integrates over (s).
    """

    def __init__(self, control_period_s: float) -> None:
        self._dt = control_period_s
        self.docks: dict[str, DockAccount] = {}
        self.layout([], [], [], [])

    # ---------------------------------------------------------------- layout

    def layout(
        self,
        order: Sequence[str],
        params: Sequence[battery.BatteryParams],
        is_robot: Sequence[bool],
        initial_soc: Sequence[float],
        keep_from: Mapping[str, int] | None = None,
    ) -> None:
        """New rows for the bodies ``order`` (the world's free bodies after a recompile).

        ``keep_from``: body id -> its row before; those bodies' state (charge,
        charging, powers) carries over, the others start at their ``initial_soc``.
        """
        before = (self.soc, self.charging, self.charge_w, self.consumption_w) if keep_from else ()
        n = len(order)
        self.order = list(order)
        self.row = {b: k for k, b in enumerate(order)}
        self.params = list(params)
        robot = np.array(is_robot, dtype=bool).reshape(n)
        self.capacity_j = np.array([p.capacity_j for p in params]).reshape(n)
        self.avionics_w = np.array([p.avionics_w for p in params]).reshape(n) * robot
        self.charge_eff = np.array([p.charge_efficiency for p in params]).reshape(n)
        # electric power of one rotor at |u| = 1 (padded rotor columns have u = 0)
        self.rotor_w = np.array([p.rotor_rated_power_w / p.motor_efficiency for p in params])
        self.rotor_w = self.rotor_w.reshape(n) * robot
        self.dt_over_capacity = self._dt / self.capacity_j
        self.soc = np.array(initial_soc, dtype=float).reshape(n)
        self.charging = np.zeros(n, dtype=bool)
        self.charge_w = np.zeros(n)
        self.consumption_w = np.zeros(n)
        if keep_from:
            now = (self.soc, self.charging, self.charge_w, self.consumption_w)
            for k, b in enumerate(order):
                ko = keep_from.get(b)
                if ko is not None:
                    for new, old in zip(now, before, strict=True):
                        new[k] = old[ko]
        self.any_empty = bool(self.soc.min(initial=1.0) <= 0.0)

    def set_soc(self, k: int, soc: float) -> None:
        self.soc[k] = soc
        self.any_empty = bool(self.soc.min(initial=1.0) <= 0.0)

    # ---------------------------------------------------------------- period

    def update(
        self,
        shaft: Array,
        has_robots: bool,
        dock_stacks: Mapping[str, Stack],
        kinds: Mapping[str, str],
    ) -> list[EnergyEvent]:
        """Integrate every battery over one control period and charge from docks.

        Parameters
        ----------
        shaft : (B, N) mean ``|u|^1.5`` of each rotor over the period.
        has_robots : whether any row is a robot (nothing to do otherwise).
        dock_stacks : dock id -> the stack it is in (docks in no stack left out).
        kinds : body id -> kind, for the members of those stacks.

        Returns
        -------
        The events, in order: charging_started, battery_full, charging_stopped
        (each by row), then battery_empty.
        """
        if not has_robots:
            return []
        events: list[EnergyEvent] = []
        dt = self._dt
        consumption = self.avionics_w + self.rotor_w * shaft.sum(axis=1)
        old = self.soc
        if self.docks and (dock_stacks or self.charging.any()):
            powering = np.zeros_like(consumption)
            charging = np.zeros_like(consumption)
            self._charge(consumption, powering, charging, dock_stacks, kinds)
            gain_j = (charging * self.charge_eff - (consumption - powering)) * dt
            new = np.clip(old + gain_j / self.capacity_j, 0.0, 1.0)
            full = (charging > 0.0) & (new >= 1.0 - FULL_TOL)
            new[full] = 1.0
            charging_now = charging > 0.0
            was = self.charging
            for k in np.flatnonzero(charging_now & ~was):
                detail = {"power_w": float(charging[k]), "battery_soc": float(new[k])}
                events.append(("charging_started", self.order[k], detail))
            for k in np.flatnonzero(full & (old < 1.0)):
                events.append(("battery_full", self.order[k], {"battery_soc": 1.0}))
            for k in np.flatnonzero(~charging_now & was):
                detail = {"power_w": 0.0, "battery_soc": float(new[k])}
                events.append(("charging_stopped", self.order[k], detail))
            self.charging = charging_now
            self.charge_w = charging
            for d in self.docks.values():  # report the state of charge after the period
                d.shares = tuple(
                    dataclasses.replace(x, battery_soc=float(new[self.row[x.robot_id]]))
                    for x in d.shares
                )
        else:  # nothing to charge from: the common case, kept cheap
            new = old - consumption * self.dt_over_capacity
        self.any_empty = bool(new.min() <= 0.0)
        if self.any_empty:
            np.maximum(new, 0.0, out=new)
            for k in np.flatnonzero((new <= 0.0) & (old > 0.0)):
                events.append(("battery_empty", self.order[k], {"battery_soc": 0.0}))
        self.soc = new
        self.consumption_w = consumption
        return events

    def _charge(
        self,
        consumption: Array,
        powering: Array,
        charging: Array,
        dock_stacks: Mapping[str, Stack],
        kinds: Mapping[str, str],
    ) -> None:
        """Share every powered dock's output along its stack (docks in id order).

        Fills ``powering`` (the part of each robot's consumption the docks cover)
        and ``charging`` (power into its battery) in place; books each dock's energy.
        """
        soc, dt = self.soc, self._dt
        for dock_id in sorted(self.docks):
            d = self.docks[dock_id]
            st = dock_stacks.get(dock_id)
            d.supplied_w = d.loss_w = d.consumed_w = 0.0
            d.shares = ()
            if st is None:
                continue
            adj: dict[str, list[str]] = {m: [] for m in st.members}
            for x in st.links:
                adj[x.body_a].append(x.body_b)
                adj[x.body_b].append(x.body_a)
            depth = coupling.depths(dock_id, adj)
            nodes = []
            for r in st.members:
                if kinds[r] != "robot":
                    continue
                k = self.row[r]
                limit = battery.charge_limit_w(float(soc[k]), self.params[k], dt)
                limit -= float(charging[k])
                nodes.append(
                    battery.ChainNode(
                        r, depth[r], float(consumption[k] - powering[k]), max(0.0, limit)
                    )
                )
            if not d.power_on or not nodes:
                d.shares = tuple(
                    ChargeShare(n.body_id, n.depth, 0.0, 0.0, float(soc[self.row[n.body_id]]))
                    for n in sorted(nodes, key=lambda n: (n.depth, n.body_id))
                )
                continue
            flow = battery.share_chain(d.rated_power_w, d.link_efficiency, nodes)
            shares = []
            charge_loss = stored = consumed = 0.0
            for f in flow.nodes:
                k = self.row[f.body_id]
                powering[k] += f.powering_w
                charging[k] += f.charging_w
                ceff = float(self.charge_eff[k])
                stored += f.charging_w * ceff
                charge_loss += f.charging_w * (1.0 - ceff)
                consumed += f.powering_w
                shares.append(
                    ChargeShare(f.body_id, f.depth, f.charging_w, f.powering_w, float(soc[k]))
                )
            d.supplied_w = flow.supplied_w
            d.loss_w = flow.lost_w + charge_loss
            d.consumed_w = consumed
            d.shares = tuple(shares)
            d.supplied_j += flow.supplied_w * dt
            d.stored_j += stored * dt
            d.lost_j += d.loss_w * dt
            d.consumed_j += consumed * dt
