"""Batteries and charging: the pure model, then the World's integration of it."""

from __future__ import annotations

import numpy as np
import pytest

from cobot.vehicle import PROPELLER_4IN, space_cobot
from sim import battery
from sim.battery import BatteryParams, ChainNode, share_chain
from sim.config import WorldConfig
from sim.world import World

COBOT = space_cobot()
H = COBOT.height_m / 2.0
P_RATED = PROPELLER_4IN.rated_power_w
CAPACITY_J = 60.0 * 3600.0
DOCK_Z = -0.9


# ----------------------------------------------------------------- the model


def test_defaults_and_the_rotor_power_law():
    p = BatteryParams()
    assert (p.capacity_wh, p.avionics_w, p.motor_efficiency, p.max_charge_w) == (60, 12, 0.8, 60)
    assert p.rotor_rated_power_w == pytest.approx(24.35, abs=0.01)  # C_P rho n^3 D^5
    u = np.array([[1.0, -1.0, 0.25, 0.0, -0.25, 0.0]])
    # P = P_rated |u|^1.5 / eta: full command 30.4 W electric, a quarter 1/8 of it
    want = P_RATED * (2 + 2 * 0.125) / 0.8
    assert battery.rotor_power_w(u, P_RATED, 0.8)[0] == pytest.approx(want, rel=1e-14)


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"capacity_wh": 0.0}, "capacity_wh"),
        ({"avionics_w": -1.0}, "avionics_w"),
        ({"motor_efficiency": 1.5}, "motor_efficiency"),
        ({"charge_efficiency": 0.0}, "charge_efficiency"),
        ({"max_charge_w": float("nan")}, "max_charge_w"),
    ],
)
def test_bad_parameters_name_the_field(kw, message):
    with pytest.raises(ValueError, match=message):
        BatteryParams(**kw)


def test_charge_limit_stops_at_full():
    p = BatteryParams()
    assert battery.charge_limit_w(0.5, p, 0.01) == 60.0
    assert battery.charge_limit_w(1.0, p, 0.01) == 0.0
    room_j = 1e-7 * CAPACITY_J  # 0.0216 J: less than 60 W for 10 ms
    assert battery.charge_limit_w(1 - 1e-7, p, 0.01) == pytest.approx(room_j / 0.01, rel=1e-8)


def test_chain_shares_by_depth_then_id():
    nodes = [
        ChainNode("r3", 3, 12.0, 60.0),
        ChainNode("r2b", 2, 12.0, 60.0),
        ChainNode("r1", 1, 12.0, 60.0),
        ChainNode("r2a", 2, 12.0, 0.0),  # full: only its own consumption
    ]
    f = share_chain(100.0, 0.95, nodes)
    assert [n.body_id for n in f.nodes] == ["r1", "r2a", "r2b", "r3"]
    r1, r2a, r2b, r3 = f.nodes
    assert (r1.taken_w, r1.powering_w, r1.charging_w) == (72.0, 12.0, 60.0)
    assert (r2a.taken_w, r2a.charging_w) == (12.0, 0.0)
    # what is left at the dock after r1 and r2a, times eta^2, reaches r2b
    left = 100.0 - 72.0 / 0.95 - 12.0 / 0.95**2
    assert r2b.taken_w == pytest.approx(left * 0.95**2, rel=1e-14)
    # 9.85 W: less than its consumption, so all of it powers it and none charges
    assert r2b.powering_w == r2b.taken_w and r2b.charging_w == 0.0
    assert r3.taken_w == 0.0
    assert f.supplied_w == pytest.approx(100.0, rel=1e-14)
    assert f.supplied_w == pytest.approx(sum(n.taken_w for n in f.nodes) + f.lost_w, rel=1e-15)
    # plenty of power: everyone takes its need and the dock supplies only that
    g = share_chain(1000.0, 0.9, nodes)
    assert [n.taken_w for n in g.nodes] == [72.0, 12.0, 72.0, 72.0]
    assert g.supplied_w == pytest.approx(72 / 0.9 + 12 / 0.81 + 72 / 0.81 + 72 / 0.729)
    assert share_chain(0.0, 0.95, nodes).supplied_w == 0.0


# ----------------------------------------------------------------- the World


def test_soc_drop_is_the_energy_drawn():
    """Constant commands for T seconds: ``dsoc = (avionics + sum P_i) T / capacity``."""
    w = World()
    w.add_robot("r1", COBOT, [0, 0, 1])
    yaw = np.linalg.solve(COBOT.effectiveness(), [0, 0, 0, 0, 0, 1.0])
    u = 0.4 * yaw / np.abs(yaw).max()  # spins in place: stays inside the module
    t_s = 2.0
    w.step({"r1": u}, n_periods=round(t_s / w.config.control_period_s))
    power = 12.0 + (P_RATED * np.abs(u) ** 1.5).sum() / 0.8
    assert w.power_draw_w("r1") == pytest.approx(power, rel=1e-13)
    assert 1.0 - w.battery_soc("r1") == pytest.approx(power * t_s / CAPACITY_J, rel=1e-10)
    assert w.charge_power_w("r1") == 0.0


def test_motor_lag_draws_the_lagged_rotors_power():
    w = World(WorldConfig(motor_time_constant_s=0.05))
    w.add_robot("r1", COBOT, [0, 0, 1])
    u = np.full(6, 0.5) * np.array([1, -1, 1, -1, 1, -1])
    w.step({"r1": u}, n_periods=300)  # 3 s: six time constants to full speed
    # integral of |u (1 - exp(-t/tau))|^1.5 over 3 s, by the lag's own steps
    g = 1 - np.exp(-0.002 / 0.05)
    x, shaft = 0.0, 0.0
    for _ in range(1500):
        x += g * (0.5 - x)
        shaft += x**1.5 * 0.002
    energy = 12.0 * 3.0 + 6 * P_RATED * shaft / 0.8
    assert 1.0 - w.battery_soc("r1") == pytest.approx(energy / CAPACITY_J, rel=1e-9)


def test_an_empty_battery_stops_the_robot():
    w = World()
    w.add_robot("r1", COBOT, [0, 0, 1], battery_soc=2e-5)  # 4.3 J
    push = np.linalg.solve(COBOT.effectiveness(), [1.0, 0, 0, 0, 0, 0])
    push /= np.abs(push).max()
    events = []
    for _ in range(50):
        events += w.step({"r1": push})
    empty = [e for e in events if e.kind == "battery_empty"]
    assert len(empty) == 1 and empty[0].bodies == ("r1",)
    assert w.battery_soc("r1") == 0.0
    # from then on its commands are ignored: it coasts, motors off, avionics dark
    v = w.truth("r1").velocity_m_s
    assert v[0] > 0
    assert not [e for e in w.step({"r1": push}, n_periods=20) if e.kind == "battery_empty"]
    np.testing.assert_allclose(w.truth("r1").velocity_m_s, v, atol=1e-15)
    np.testing.assert_array_equal(w.rotor_commands("r1"), 0.0)
    assert w.battery_soc("r1") == 0.0


def docked_chain(socs=(0.5, 0.5, 0.5), rated_w: float = 100.0) -> World:
    """A dock on the floor and three robots stacked on it, 2 cm apart: they all couple
    at the first tick (nearest pairs first)."""
    w = World()
    w.add_dock("dock1", [0, 0, DOCK_Z], [0, 0, 1], rated_power_w=rated_w)
    for k, (r, soc) in enumerate(zip(("r1", "r2", "r3"), socs, strict=True)):
        w.add_robot(r, COBOT, [0, 0, DOCK_Z + 0.02 + H + k * (2 * H + 0.02)], battery_soc=soc)
        w.set_armed(r, ["top", "bottom"])
    events = w.step()
    assert [e.kind for e in events] == ["coupled"] * 3
    assert w.stack("r3").members == ("dock1", "r1", "r2", "r3")
    return w


def test_a_chain_of_three_charges_from_one_dock_and_the_energy_adds_up():
    w = docked_chain()
    soc0 = {r: w.battery_soc(r) for r in ("r1", "r2", "r3")}
    drawn = dict.fromkeys(soc0, 0.0)
    stored = dict.fromkeys(soc0, 0.0)
    dt = w.config.control_period_s
    events = []
    for _ in range(500):
        events += w.step()
        d = w.dock("dock1")
        for s in d.shares:
            stored[s.robot_id] += s.power_w * dt
            drawn[s.robot_id] += (w.power_draw_w(s.robot_id) - s.powering_w) * dt
    d = w.dock("dock1")
    assert d.occupants == ("r1", "r2", "r3")
    # the depth order: r1 charges at its full 60 W, r2 gets what is left after two
    # links, r3 nothing (it runs on its own battery)
    by = {s.robot_id: s for s in d.shares}
    assert [by[r].depth for r in ("r1", "r2", "r3")] == [1, 2, 3]
    assert by["r1"].power_w == 60.0 and by["r1"].powering_w == 12.0
    left = 100.0 - 72.0 / 0.95
    assert by["r2"].power_w == pytest.approx(left * 0.95**2 - 12.0, rel=1e-12)
    assert by["r3"].power_w == 0.0 and by["r3"].powering_w == 0.0
    assert d.supplied_w == pytest.approx(100.0, rel=1e-12)
    # energy in = stored + lost + the robots' own use paid by the dock, to rounding
    total = d.energy_stored_j + d.energy_lost_j + d.energy_consumed_j
    assert d.energy_supplied_j == pytest.approx(total, rel=1e-13)
    assert d.energy_supplied_j == pytest.approx(100.0 * 5.0, rel=1e-12)
    assert d.energy_stored_j == pytest.approx(sum(stored.values()), rel=1e-12)
    assert d.energy_consumed_j == pytest.approx(2 * 12.0 * 5.0, rel=1e-12)
    # and every battery holds what came in minus what it gave (to the rounding of 500
    # additions to a state of charge near 0.5: 500 x 1.1e-16 x 216 kJ = 1.2e-8 J)
    for r in soc0:
        got = (w.battery_soc(r) - soc0[r]) * CAPACITY_J
        assert got == pytest.approx(stored[r] - drawn[r], abs=2e-8)
    assert w.charge_power_w("r1") == 60.0 and w.charge_power_w("r3") == 0.0
    started = [e.bodies[0] for e in events if e.kind == "charging_started"]
    assert started == ["r1", "r2"]


def test_charging_stops_when_full_and_follows_the_dock_power():
    w = docked_chain(socs=(1.0 - 1e-4, 1.0, 0.2), rated_w=1000.0)
    events = []
    for _ in range(100):
        events += w.step()
    kinds = [(e.kind, e.bodies[0]) for e in events]
    # r1 fills in 0.36 s (21.6 J at 60 W) and says so; r3 charges on; r2, full, only
    # tops up the 0.12 J its avionics used in the tick before it coupled
    assert ("battery_full", "r1") in kinds and ("charging_stopped", "r1") in kinds
    assert kinds.index(("battery_full", "r1")) < kinds.index(("charging_stopped", "r1"))
    assert kinds[:5] == [
        ("charging_started", "r1"),
        ("charging_started", "r2"),
        ("charging_started", "r3"),
        ("battery_full", "r2"),
        ("charging_stopped", "r2"),
    ]
    assert w.battery_soc("r1") == 1.0 and w.battery_soc("r2") == 1.0
    assert w.charge_power_w("r3") == 60.0
    # full robots are still powered by the dock: they do not drain
    w.set_dock_power("dock1", False)
    events = w.step(n_periods=10)
    assert [(e.kind, e.bodies) for e in events] == [("charging_stopped", ("r3",))]
    assert w.dock("dock1").supplied_w == 0.0 and w.battery_soc("r1") < 1.0
    w.set_dock_power("dock1", True)
    events = w.step()  # all three drained a little while the power was off
    assert [(e.kind, e.bodies[0]) for e in events][:3] == [
        ("charging_started", "r1"),
        ("charging_started", "r2"),
        ("charging_started", "r3"),
    ]


def test_battery_overrides_from_the_world_and_the_vehicle():
    import dataclasses

    small = dataclasses.replace(COBOT, extra={"battery_capacity_wh": 10.0, "avionics_w": 5.0})
    w = World(WorldConfig.from_dict({"avionics_w": 20.0, "battery_capacity_wh": 30.0}))
    w.add_robot("big", COBOT, [0, 0, 1])
    w.add_robot("small", small, [1.5, 0, 1])
    assert w.battery_params("big").avionics_w == 20.0
    assert w.battery_params("small").capacity_wh == 10.0
    assert w.battery_params("small").avionics_w == 5.0
    w.step(n_periods=100)
    assert 1 - w.battery_soc("big") == pytest.approx(20.0 / (30 * 3600), rel=1e-10)
    assert 1 - w.battery_soc("small") == pytest.approx(5.0 / (10 * 3600), rel=1e-10)
    with pytest.raises(ValueError, match="robot 'x'.*battery_soc"):
        w.add_robot("x", COBOT, [-1.5, 0, 1], battery_soc=1.5)
    bad = dataclasses.replace(COBOT, extra={"motor_efficiency": 2.0})
    with pytest.raises(ValueError, match="robot 'y'.*motor_efficiency"):
        w.add_robot("y", bad, [-1.5, 0, 1])
