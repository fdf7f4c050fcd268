"""Wire protocol: keys, round trips of every message type, and every rejection."""

from __future__ import annotations

import json
import math
import random
from typing import Annotated

import msgpack
import msgspec
import numpy as np
import pytest
import zenoh

from cobot import wire
from cobot.vehicle import MassProperties, Port, Vehicle, space_cobot
from cobot.wire import Keys, WireError

# ---------------------------------------------------------------------------
# One valid instance of every message type
# ---------------------------------------------------------------------------

Q_TILT = (math.cos(0.3), math.sin(0.3), 0.0, 0.0)  # 0.6 rad about x
COUPLING = wire.Coupling(
    stack_id="s1",
    members=("r1", "r2"),
    member_position_m=((0.0, 0.0, 0.0), (0.0, 0.0, 0.28)),
    member_quat_wxyz=((1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0)),
)
PAYLOAD = Vehicle(
    "box",
    MassProperties.solid_sphere(2.0, 0.15),
    ports=(Port("top", (0.0, 0.0, 0.15), (0.0, 0.0, 1.0)),),
    radius_m=0.15,
    height_m=0.3,
)
TASK = wire.TaskSpec(
    task_id="t7",
    kind="transport",
    payload_id="box",
    destination_m=(1.0, 2.0, 4.0),
    destination_quat_wxyz=Q_TILT,
    max_speed_m_s=0.3,
    priority=2,
    detail={"note": "fragile", "weight_kg": 2.0, "tags": ["a", "b"], "rush": True, "n": None},
    route_m=((1.0, 1.0, 1.5), (1.0, 1.0, 1.2), (1.0, 2.0, 4.0)),
    leg_max_speed_m_s=(0.0, 0.05, 0.0),
    leg_load_kg=(0.0, 0.0, 2.0),
    leg_hold_s=(0.0, 2.0, 0.5),
    docks_m=((0.0, 0.0, -0.5),),
)

_FLEET_BODY = wire.FleetTaskBody(
    kind="telepresence", target_id="crew1", standoff_m=1.0, duration_s=30.0, priority=1
)
_FLEET_TASK = wire.FleetTask(
    task_id="t-000001",
    kind="telepresence",
    state="active",
    body=_FLEET_BODY,
    robot_id="r1",
    request_id="req-1",
    step="track 2/2",
    created_s=1.7e9,
    updated_s=1.7e9 + 2.0,
    assigned_s=1.7e9 + 0.1,
    started_s=1.7e9 + 0.2,
    attempts=1,
    history=(
        wire.FleetHistoryEntry(time_s=1.7e9, state="queued", reason="submitted"),
        wire.FleetHistoryEntry(time_s=1.7e9 + 0.1, state="assigned", robot_id="r1"),
    ),
    history_total=2,
)

_DOCK_STATUS = wire.DockStatus(
    dock_id="d1",
    time_s=3.0,
    state="reserved",
    power_on=True,
    rated_power_w=100.0,
    link_efficiency=0.95,
    port_position_m=(0.0, 0.0, -0.75),
    port_axis=(0.0, 0.0, 1.0),
    reserved_by="r1",
    reservation_expires_s=63.0,
)

SAMPLES: dict[str, wire.Message] = {
    "clock": wire.Clock(tick=42, time_s=0.084, mode="lockstep", dt_s=0.002),
    "sensors": wire.Sensors(
        robot_id="r1",
        tick=42,
        time_s=0.084,
        position_m=(0.1, -0.2, 1.3),
        velocity_m_s=(0.01, 0.0, -0.02),
        quat_wxyz=Q_TILT,
        omega_rad_s=(0.001, 0.002, -0.003),
        battery_soc=0.87,
        coupling=COUPLING,
        obstacles=(
            wire.Obstacle(
                body_id="astronaut1",
                position_m=(1.1, -0.2, 1.3),
                velocity_m_s=(-0.05, 0.0, 0.0),
                radius_m=0.25,
            ),
        ),
        neighbours=(
            wire.Neighbour(
                robot_id="r2",
                position_m=(0.6, -0.2, 1.3),
                velocity_m_s=(0.0, 0.05, 0.0),
                radius_m=0.252,
            ),
        ),
    ),
    "motors": wire.Motors(robot_id="r1", tick=42, commands=(0.1, -0.2, 0.3, -0.4, 0.5, -1.0)),
    "robot_state": wire.RobotState(
        robot_id="r1",
        tick=42,
        time_s=0.42,
        position_m=(0.1, -0.2, 1.3),
        velocity_m_s=(0.0, 0.1, 0.0),
        radius_m=0.25,
    ),
    "status": wire.Status(
        robot_id="r1",
        time_s=3.5,
        mode="goto",
        tick=1750,
        task_id="t7",
        goal_position_m=(1.0, 2.0, 4.0),
        goal_quat_wxyz=(1.0, 0.0, 0.0, 0.0),
        position_error_m=0.05,
        attitude_error_rad=0.01,
        saturation=0.4,
        battery_soc=0.6,
        health="degraded",
        faults=("rotor 3 failed",),
        failed_rotors=(3,),
        stack_role="leader",
        stack_id="s1",
        sensor_gap_s=0.004,
    ),
    "truth": wire.Truth(
        body_id="box",
        tick=3,
        time_s=0.006,
        position_m=(1.0, 1.0, 1.0),
        quat_wxyz=Q_TILT,
        velocity_m_s=(0.0, 0.0, 0.0),
        omega_rad_s=(0.0, 0.0, 0.1),
    ),
    "truth_frame": wire.TruthFrame(
        tick=3,
        time_s=0.006,
        body_ids=("r1", "box"),
        position_m=((0.0, 0.0, 1.0), (1.0, 1.0, 1.0)),
        quat_wxyz=((1.0, 0.0, 0.0, 0.0), Q_TILT),
        velocity_m_s=((0.1, 0.0, 0.0), (0.0, 0.0, 0.0)),
        omega_rad_s=((0.0, 0.0, 0.0), (0.0, 0.0, 0.1)),
    ),
    "event": wire.Event(
        kind="coupled",
        tick=900,
        time_s=1.8,
        bodies=("r1", "r2"),
        detail={"ports": ["top", "bottom"], "stack_id": "s1", "gap_m": 0.001},
    ),
    "world_request": wire.WorldRequest(
        op="spawn_robot",
        body_id="r3",
        vehicle=space_cobot("r3"),
        position_m=(0.0, 0.0, 1.0),
        quat_wxyz=Q_TILT,
    ),
    "world_reply": wire.WorldReply(
        ok=True,
        tick=5,
        time_s=0.01,
        bodies=(
            wire.BodyInfo(
                body_id="r1",
                kind="robot",
                position_m=(0.0, 0.0, 1.0),
                quat_wxyz=(1.0, 0.0, 0.0, 0.0),
                vehicle=space_cobot("r1"),
                stack_id="s1",
            ),
            wire.BodyInfo(
                body_id="box", kind="payload", position_m=(1, 1, 1), quat_wxyz=(1, 0, 0, 0)
            ),
        ),
    ),
    "task_request": wire.TaskRequest(
        op="goto", task_id="t1", position_m=(1.0, 2.0, 4.0), quat_wxyz=Q_TILT, max_speed_m_s=0.5
    ),
    "task_reply": wire.TaskReply(
        ok=True, robot_id="r1", task_id="t7", cost=12.5, eta_s=30.0, detail={"route": "direct"}
    ),
    "stack_allocation": wire.StackAllocation(
        stack_id="s1",
        tick=901,
        leader="r1",
        members=(
            wire.MemberCommands(robot_id="r1", commands=(0.1,) * 6),
            wire.MemberCommands(robot_id="r2", commands=(-0.1,) * 6),
        ),
    ),
    "error": wire.ErrorReply(reason="sensors.tick: expected an integer, got str", key="a/b"),
    "dock_flow": wire.DockFlow(
        dock_id="d1",
        tick=42,
        time_s=0.42,
        power_on=True,
        occupants=("r1", "r2"),
        supplied_w=100.0,
        loss_w=7.5,
        shares=(
            wire.ChargeShare(robot_id="r1", depth=1, power_w=60.0, battery_soc=0.5),
            wire.ChargeShare(robot_id="r2", depth=2, power_w=32.5, battery_soc=0.25),
        ),
        energy_supplied_j=1000.0,
        energy_stored_j=925.0,
        energy_lost_j=75.0,
    ),
    "dock_status": _DOCK_STATUS,
    "dock_request": wire.DockRequest(op="reserve", owner="r1", duration_s=60.0),
    "dock_reply": wire.DockReply(ok=True, status=_DOCK_STATUS),
    "fleet_submit": wire.FleetSubmit(request_id="req-1", task=_FLEET_BODY),
    "fleet_query": wire.FleetQuery(states=("queued", "active"), robot_id="r1", limit=10),
    "fleet_reply": wire.FleetReply(ok=True, task_id="t-000001", created=True, task=_FLEET_TASK),
    "fleet_list": wire.FleetList(tasks=(_FLEET_TASK,), total=1),
    "fleet_robots": wire.FleetRobots(
        robots=(
            wire.RobotEntry(
                robot_id="r1",
                present=True,
                mode="goto",
                battery_soc=0.8,
                goal_state="active",
                task_id="t-000001",
                status_age_s=0.1,
                why="busy",
            ),
        ),
        time_s=1.7e9,
    ),
    "fleet_event": wire.FleetEvent(
        seq=3,
        task_id="t-000001",
        kind="telepresence",
        state="active",
        previous="assigned",
        robot_id="r1",
        time_s=1.7e9,
        sim_time_s=12.5,
    ),
}


def test_every_registered_type_has_a_sample():
    assert set(SAMPLES) == set(wire.REGISTRY)
    for name, msg in SAMPLES.items():
        assert msg.TYPE == name and msg.SCHEMA == 1


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_round_trip(name):
    msg = SAMPLES[name]
    data = wire.encode(msg)
    assert isinstance(data, bytes)
    back = wire.decode(type(msg), data)
    assert back == msg
    assert wire.decode(name, data) == msg  # by type name
    assert wire.decode_any(data) == msg  # by the payload's own type
    assert wire.encode(back) == data  # canonical: re-encoding is byte-identical
    raw = msgpack.unpackb(data)
    assert raw["type"] == name and raw["schema"] == 1


def test_floats_round_trip_exactly():
    rng = np.random.default_rng(1)
    for _ in range(50):
        p, v, w = rng.normal(size=(3, 3)) * 10.0 ** rng.integers(-8, 8)
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        m = wire.Truth(
            body_id="b",
            tick=1,
            time_s=0.0,
            position_m=p,
            quat_wxyz=q,
            velocity_m_s=v,
            omega_rad_s=w,
        )
        back = wire.decode(wire.Truth, wire.encode(m))
        assert np.array_equal(back.position_m, p) and np.array_equal(back.quat_wxyz, q)


def test_optional_fields_are_omitted_and_default():
    m = wire.Sensors(
        robot_id="r1",
        tick=0,
        time_s=0,
        position_m=[0, 0, 0],
        velocity_m_s=[0, 0, 0],
        quat_wxyz=[1, 0, 0, 0],
        omega_rad_s=[0, 0, 0],
    )
    raw = msgpack.unpackb(wire.encode(m))
    assert "battery_soc" not in raw and "coupling" not in raw and "obstacles" not in raw
    back = wire.decode(wire.Sensors, wire.encode(m))
    assert back.battery_soc is None and back.coupling is None and back.obstacles is None
    # A message from before the obstacles field decodes as "nobody near".
    old = msgpack.unpackb(wire.encode(SAMPLES["sensors"]))
    del old["obstacles"]
    assert wire.decode(wire.Sensors, msgpack.packb(old)).obstacles is None
    s = wire.decode(
        wire.Status,
        msgpack.packb(
            {"type": "status", "schema": 1, "robot_id": "r1", "time_s": 0.0, "mode": "idle"}
        ),
    )
    assert s.health == "ok" and s.stack_role == "none" and s.faults == () and s.tick is None


def test_python_inputs_are_canonicalised():
    m = wire.Sensors(
        robot_id="r1",
        tick=np.int64(3),
        time_s=np.float32(0.5),
        position_m=np.array([1, 2, 3]),
        velocity_m_s=[np.float32(0.25), 0, 1],
        quat_wxyz=np.array([1.0, 0.0, 0.0, 0.0]),
        omega_rad_s=(0, 0, 0),
    )
    assert m.tick == 3 and type(m.tick) is int
    assert m.position_m == (1.0, 2.0, 3.0) and all(type(x) is float for x in m.position_m)
    assert m.velocity_m_s == (0.25, 0.0, 1.0)
    f = wire.TruthFrame(
        tick=0,
        time_s=0.0,
        body_ids=["a"],
        position_m=np.zeros((1, 3)),
        quat_wxyz=np.array([[1, 0, 0, 0]]),
        velocity_m_s=[[0, 0, 0]],
        omega_rad_s=[[0, 0, 0]],
    )
    assert f.quat_wxyz == ((1.0, 0.0, 0.0, 0.0),)


def test_huge_finite_values_are_accepted():
    # The fast path sums a vector to detect inf/nan; an overflowing sum of finite
    # values must still be accepted (via the element-by-element path).
    big = (1e308, 1e308, -1e308)
    m = wire.Truth(
        body_id="b",
        tick=0,
        time_s=0.0,
        position_m=big,
        quat_wxyz=(1.0, 0.0, 0.0, 0.0),
        velocity_m_s=big,
        omega_rad_s=(0.0, 0.0, 0.0),
    )
    assert wire.decode(wire.Truth, wire.encode(m)).position_m == big
    f = wire.TruthFrame.of(0, 0.0, [m])
    assert wire.decode(wire.TruthFrame, wire.encode(f)).velocity_m_s == (big,)


def test_construction_validates_like_decoding():
    with pytest.raises(WireError, match=r"motors.commands\[1\]: nan is not finite"):
        wire.Motors(robot_id="r1", tick=0, commands=[0.0, float("nan")])
    with pytest.raises(ValueError, match="sensors.robot_id"):  # WireError is a ValueError
        wire.Sensors(
            robot_id="r/1",
            tick=0,
            time_s=0,
            position_m=[0, 0, 0],
            velocity_m_s=[0, 0, 0],
            quat_wxyz=[1, 0, 0, 0],
            omega_rad_s=[0, 0, 0],
        )
    with pytest.raises(WireError, match=r"clock.tick: expected an integer, got nil"):
        wire.Clock(tick=None, time_s=0.0, mode="realtime")


def test_truth_frame_batches_and_splits():
    frame = SAMPLES["truth_frame"]
    truths = list(frame.bodies())
    assert [t.body_id for t in truths] == ["r1", "box"] and len(frame) == 2
    assert truths[1].quat_wxyz == Q_TILT and truths[1].tick == frame.tick
    assert wire.TruthFrame.of(frame.tick, frame.time_s, truths) == frame


def test_stack_allocation_lookup():
    alloc = SAMPLES["stack_allocation"]
    assert alloc.commands_for("r2") == (-0.1,) * 6 and alloc.commands_for("r9") is None


# ---------------------------------------------------------------------------
# Vehicles
# ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "v",
    [
        space_cobot(),
        space_cobot("tilted", phi_deg=(30, -40, 50, -60, 70, -80), spins=(1, 1, -1, -1, 1, -1)),
        space_cobot().with_rotors_removed([2]),
        PAYLOAD,
    ],
    ids=["cobot", "custom", "failed-rotor", "payload"],
)
def test_vehicle_round_trip(v):
    back = wire.vehicle_from_wire(msgpack.unpackb(msgpack.packb(wire.vehicle_to_wire(v))))
    assert back == v
    assert np.array_equal(back.effectiveness(), v.effectiveness())
    assert back.mass.inertia_kg_m2 == v.mass.inertia_kg_m2 and back.ports == v.ports


def test_vehicle_is_compact():
    # Columns of rotor attributes: a six-rotor vehicle in about 1 kB of msgpack.
    assert len(msgpack.packb(wire.vehicle_to_wire(space_cobot()))) < 1200


def _vehicle_map(**changes):
    d = wire.vehicle_to_wire(space_cobot())
    d.update(changes)
    return d


@pytest.mark.parametrize(
    "changes, reason",
    [
        ({"mass_kg": -1.0}, r"vehicle.mass_kg: -1.0 is not > 0"),
        ({"rotor_spin": [1, -1, 1, -1, 1]}, r"rotor_spin: 5 entries but 6 rotor positions"),
        ({"rotor_spin": [2, -1, 1, -1, 1, -1]}, r"rotor_spin\[0\]: 2 is outside \[-1, 1\]"),
        ({"rotor_spin": [0, -1, 1, -1, 1, -1]}, r"Rotor.spin must be -1 or 1"),
        ({"rotor_axis": [[0, 0, 2.0]] * 6}, r"Rotor.axis must be a finite unit 3-vector"),
        ({"inertia_kg_m2": [[1, 0, 0], [0, 1, 0], [0, 0, 5]]}, r"triangle inequality"),
        ({"inertia_kg_m2": [[1, 0, 0], [0, 1, 0]]}, r"inertia_kg_m2: expected 3 items, got 2"),
        ({"port_name": ["top", "top"]}, r"port_name: 'top' appears more than once"),
        ({"extra": {"k": "x"}}, r"vehicle.extra.k: expected a number, got str"),
        ({"colour": "red"}, r"vehicle: unknown field 'colour'"),
    ],
)
def test_vehicle_rejections(changes, reason):
    with pytest.raises(WireError, match=reason):
        wire.vehicle_from_wire(_vehicle_map(**changes))


def test_vehicle_missing_field():
    d = _vehicle_map()
    del d["rotor_k1_n"]
    with pytest.raises(WireError, match="vehicle: missing field 'rotor_k1_n'"):
        wire.vehicle_from_wire(d)


# ---------------------------------------------------------------------------
# Malformed payloads: each rejected with its reason
# ---------------------------------------------------------------------------


def _mutated(name: str, **changes: object) -> bytes:
    d = msgpack.unpackb(wire.encode(SAMPLES[name]))
    for k, v in changes.items():
        if v is _DELETE:
            del d[k]
        else:
            d[k] = v
    return msgpack.packb(d, use_bin_type=True)


_DELETE = object()
NAN, INF = float("nan"), float("inf")
_OBSTACLE = {"body_id": "a1", "position_m": [1, 0, 1], "velocity_m_s": [0, 0, 0], "radius_m": 0.25}

MALFORMED = [
    # (expected kind, payload, reason pattern)
    ("sensors", b"", r"not valid msgpack"),
    ("sensors", b"\xc1", r"not valid msgpack: .*invalid opcode"),
    ("sensors", wire.encode(SAMPLES["sensors"])[:-3], r"not valid msgpack"),  # truncated
    ("sensors", wire.encode(SAMPLES["sensors"]) + b"\x00", r"not valid msgpack"),  # trailing
    ("sensors", msgpack.packb([1, 2, 3]), r"payload: expected a map, got array"),
    ("sensors", msgpack.packb({1: 2}), r"map key: expected a string, got int"),
    ("sensors", wire.encode(SAMPLES["motors"]), r"expected a sensors message, got type 'motors'"),
    ("sensors", _mutated("sensors", type=_DELETE), r"expected a sensors message, got type None"),
    ("sensors", _mutated("sensors", schema=2), r"sensors: unknown schema version 2 \(supported"),
    ("sensors", _mutated("sensors", schema="1"), r"unknown schema version '1'"),
    ("sensors", _mutated("sensors", schema=_DELETE), r"unknown schema version None"),
    ("sensors", _mutated("sensors", tick=_DELETE), r"sensors: missing field 'tick'"),
    ("sensors", _mutated("sensors", tick=None), r"sensors.tick: expected an integer, got nil"),
    ("sensors", _mutated("sensors", colour="red"), r"sensors: unknown field 'colour'"),
    ("sensors", _mutated("sensors", tick="12"), r"sensors.tick: expected an integer, got str"),
    ("sensors", _mutated("sensors", tick=True), r"sensors.tick: expected an integer, got bool"),
    ("sensors", _mutated("sensors", tick=1.0), r"sensors.tick: expected an integer, got float"),
    ("sensors", _mutated("sensors", tick=-1), r"sensors.tick: -1 is outside \[0, "),
    ("sensors", _mutated("sensors", tick=2**64 - 1), r"sensors.tick: \d+ is outside"),
    ("sensors", _mutated("sensors", time_s=-0.1), r"sensors.time_s: -0.1 is outside \[0.0, inf\]"),
    ("sensors", _mutated("sensors", time_s=NAN), r"sensors.time_s: nan is not finite"),
    ("sensors", _mutated("sensors", position_m=[0, NAN, 0]), r"position_m\[1\]: nan is not fin"),
    ("sensors", _mutated("sensors", velocity_m_s=[INF, 0, 0]), r"velocity_m_s\[0\]: inf is not"),
    ("sensors", _mutated("sensors", omega_rad_s=[0, 0, -INF]), r"omega_rad_s\[2\]: -inf is not"),
    ("sensors", _mutated("sensors", position_m=[0, 0]), r"position_m: expected 3 items, got 2"),
    ("sensors", _mutated("sensors", position_m=[0] * 4), r"position_m: expected 3 items, got 4"),
    ("sensors", _mutated("sensors", position_m=1.0), r"position_m: expected an array, got float"),
    ("sensors", _mutated("sensors", position_m=[0, "1", 0]), r"position_m\[1\]: expected a number"),
    ("sensors", _mutated("sensors", position_m=[0, None, 0]), r"position_m\[1\]: .* got nil"),
    ("sensors", _mutated("sensors", position_m=[0, True, 0]), r"position_m\[1\]: .* got bool"),
    ("sensors", _mutated("sensors", position_m=[[0], 0, 0]), r"position_m\[0\]: .* got array"),
    ("sensors", _mutated("sensors", quat_wxyz=[0.5, 0, 0, 0]), r"quat_wxyz: norm 0.5 is not 1"),
    ("sensors", _mutated("sensors", quat_wxyz=[0, 0, 0, 0]), r"quat_wxyz: norm 0 is not 1"),
    ("sensors", _mutated("sensors", battery_soc=1.5), r"battery_soc: 1.5 is outside \[0.0, 1.0\]"),
    ("sensors", _mutated("sensors", battery_soc=-0.01), r"battery_soc: -0.01 is outside"),
    ("sensors", _mutated("sensors", robot_id="r/1"), r"sensors.robot_id: 'r/1' is not an id"),
    ("sensors", _mutated("sensors", robot_id="r*"), r"robot_id: 'r\*' is not an id"),
    ("sensors", _mutated("sensors", robot_id="$r"), r"robot_id: '\$r' is not an id"),
    ("sensors", _mutated("sensors", robot_id="r?#"), r"robot_id: 'r\?#' is not an id"),
    ("sensors", _mutated("sensors", robot_id=""), r"robot_id: '' is not an id"),
    ("sensors", _mutated("sensors", robot_id="r" * 65), r"robot_id: string of 65 characters"),
    ("sensors", _mutated("sensors", robot_id=7), r"robot_id: expected a string, got int"),
    (
        "sensors",
        _mutated("sensors", coupling={"stack_id": "s1"}),
        r"sensors.coupling: missing field 'members'",
    ),
    (
        "sensors",
        _mutated(
            "sensors",
            coupling=dict(
                stack_id="s1",
                members=["r2"],
                member_position_m=[[0, 0, 0]],
                member_quat_wxyz=[[1, 0, 0, 0]],
            ),
        ),
        r"coupling.members does not include robot 'r1'",
    ),
    (
        "sensors",
        _mutated(
            "sensors",
            coupling=dict(
                stack_id="s1",
                members=["r1", "r2"],
                member_position_m=[[0, 0, 0]],
                member_quat_wxyz=[[1, 0, 0, 0]] * 2,
            ),
        ),
        r"sensors.coupling: 2 members but 1 positions",
    ),
    (
        "sensors",
        _mutated(
            "sensors",
            coupling=dict(
                stack_id="s1",
                members=["r1", "r1"],
                member_position_m=[[0, 0, 0]] * 2,
                member_quat_wxyz=[[1, 0, 0, 0]] * 2,
            ),
        ),
        r"coupling.members: 'r1' appears more than once",
    ),
    (
        "sensors",
        _mutated("sensors", coupling=[1]),
        r"sensors.coupling: expected a map, got array",
    ),
    (
        "sensors",
        _mutated("sensors", obstacles=[{"body_id": "a1", "position_m": [0, 0, 0]}]),
        r"sensors.obstacles\[0\]: missing field 'velocity_m_s'",
    ),
    (
        "sensors",
        _mutated("sensors", obstacles=[_OBSTACLE | {"radius_m": 0.0}]),
        r"sensors.obstacles\[0\].radius_m: 0.0 is not > 0",
    ),
    (
        "sensors",
        _mutated("sensors", obstacles=[_OBSTACLE | {"position_m": [0, NAN, 0]}]),
        r"sensors.obstacles\[0\].position_m\[1\]: nan is not finite",
    ),
    (
        "sensors",
        _mutated("sensors", obstacles=[_OBSTACLE] * 17),
        r"sensors.obstacles: expected 0 to 16 items, got 17",
    ),
    (
        "sensors",
        _mutated("sensors", obstacles=[_OBSTACLE] * 2),
        r"obstacles: 'a1' is the robot itself or repeated",
    ),
    (
        "sensors",
        _mutated("sensors", obstacles=[_OBSTACLE | {"body_id": "r1"}]),
        r"obstacles: 'r1' is the robot itself or repeated",
    ),
    ("sensors", _mutated("sensors", obstacles={"a": 1}), r"sensors.obstacles: expected an array"),
    (
        "motors",
        _mutated("motors", commands=[]),
        r"motors.commands: expected 1 to 64 items, got 0",
    ),
    (
        "motors",
        _mutated("motors", commands=[0.0] * 65),
        r"commands: expected 1 to 64 items, got 65",
    ),
    ("motors", _mutated("motors", commands=[0.1, NAN]), r"motors.commands\[1\]: nan is not"),
    ("motors", _mutated("motors", commands=[0.1, INF]), r"motors.commands\[1\]: inf is not"),
    ("clock", _mutated("clock", mode="fast"), r"clock.mode: 'fast' is not one of lockstep, real"),
    ("clock", _mutated("clock", dt_s=0.0), r"clock.dt_s: 0.0 is not > 0"),
    ("event", _mutated("event", kind="exploded"), r"event.kind: 'exploded' is not one of"),
    ("event", _mutated("event", detail={"a": {"b": 1}}), r"event.detail.a: expected .*, got map"),
    ("event", _mutated("event", detail={"a": [[1]]}), r"detail.a\[0\]: expected .*, got array"),
    ("event", _mutated("event", detail={"a": NAN}), r"event.detail.a: nan is not finite"),
    ("event", _mutated("event", detail=[1]), r"event.detail: expected a map, got array"),
    ("status", _mutated("status", mode="Flying"), r"status.mode: 'Flying' is not a lower-case"),
    ("status", _mutated("status", stack_id=_DELETE), r"status: stack_role 'leader' with stack_id"),
    (
        "status",
        _mutated("status", health="sick"),
        r"status.health: 'sick' is not one of degraded, fault, ok",
    ),
    ("status", _mutated("status", failed_rotors=[64]), r"failed_rotors\[0\]: 64 is outside"),
    ("status", _mutated("status", saturation=1.2), r"status.saturation: 1.2 is outside"),
    (
        "truth_frame",
        _mutated("truth_frame", position_m=[[0, 0, 0]]),
        r"truth_frame: position_m: 1 rows but 2 body_ids",
    ),
    (
        "truth_frame",
        _mutated("truth_frame", quat_wxyz=[[1, 0, 0, 0], [2, 0, 0, 0]]),
        r"truth_frame.quat_wxyz\[1\]: norm 2 is not 1",
    ),
    (
        "truth_frame",
        _mutated("truth_frame", velocity_m_s=[[0, 0, 0], [0, NAN, 0]]),
        r"truth_frame.velocity_m_s\[1\]\[1\]: nan is not finite",
    ),
    (
        "truth_frame",
        _mutated("truth_frame", omega_rad_s=[[0, 0, 0], [0, 0]]),
        r"truth_frame.omega_rad_s\[1\]: expected 3 items, got 2",
    ),
    (
        "truth_frame",
        _mutated("truth_frame", body_ids=["a", "a"]),
        r"body_ids: 'a' appears more than once",
    ),
    (
        "world_request",
        _mutated("world_request", vehicle=_DELETE),
        r"world_request: op spawn_robot needs a vehicle",
    ),
    ("world_request", _mutated("world_request", body_id=_DELETE), r"op spawn_robot needs body_id"),
    (
        "world_request",
        _mutated("world_request", op="spawn_payload"),
        r"op spawn_payload with a vehicle of 6 rotors",
    ),
    ("world_request", _mutated("world_request", op="describe"), r"op describe takes no vehicle"),
    ("world_request", _mutated("world_request", op="explode"), r"world_request.op: 'explode'"),
    (
        "world_request",
        _mutated("world_request", vehicle={"name": "x"}),
        r"world_request.vehicle: missing field",
    ),
    ("world_reply", _mutated("world_reply", ok="yes"), r"world_reply.ok: expected a boolean"),
    (
        "world_reply",
        _mutated("world_reply", bodies=[{"body_id": "x", "kind": "robot"}]),
        r"world_reply.bodies\[0\]: missing field 'position_m'",
    ),
    (
        "task_request",
        _mutated("task_request", quat_wxyz=_DELETE),
        r"task_request: op goto needs position_m and quat_wxyz",
    ),
    ("task_request", _mutated("task_request", op="bid"), r"task_request: op bid needs a task"),
    ("task_request", _mutated("task_request", max_speed_m_s=0.0), r"max_speed_m_s: 0.0 is not > 0"),
    (
        "task_request",
        _mutated("task_request", op="bid", task={"task_id": "t", "kind": "Big"}),
        r"task_request.task.kind: 'Big' is not a lower-case word",
    ),
    ("task_reply", _mutated("task_reply", cost=-1.0), r"task_reply.cost: -1.0 is outside"),
    (
        "stack_allocation",
        _mutated("stack_allocation", leader="r9"),
        r"stack_allocation: leader 'r9' is not among the members",
    ),
    (
        "stack_allocation",
        _mutated(
            "stack_allocation",
            members=[{"robot_id": "r1", "commands": [0.1]}, {"robot_id": "r1", "commands": [0.2]}],
        ),
        r"stack_allocation: members: a robot appears more than once",
    ),
]


@pytest.mark.parametrize("kind, payload, reason", MALFORMED)
def test_malformed_is_rejected_with_reason(kind, payload, reason):
    with pytest.raises(WireError, match=reason):
        wire.decode(kind, payload)


def test_unknown_type_rejected_by_decode_any():
    with pytest.raises(WireError, match="unknown message type 'teleport'"):
        wire.decode_any(msgpack.packb({"type": "teleport", "schema": 1}))
    with pytest.raises(TypeError, match="unknown message kind"):
        wire.decode("teleport", b"")


def test_payload_types():
    data = wire.encode(SAMPLES["clock"])
    assert wire.decode(wire.Clock, bytearray(data)) == SAMPLES["clock"]
    assert wire.decode(wire.Clock, memoryview(data)) == SAMPLES["clock"]
    with pytest.raises(WireError, match="payload: expected bytes, got str"):
        wire.decode(wire.Clock, "hello")


@pytest.mark.parametrize(
    "payload, reason",
    [
        # Size first: a payload over the type's limit is never unpacked.
        (b"\x00" * (wire.DEFAULT_MAX_MESSAGE_BYTES + 1), r"exceeds 65536 \(the limit for motors\)"),
        # msgspec checks lengths and types while it parses (no generic objects are
        # built): an array, string, blob or extension is refused where it stands.
        (
            msgpack.packb({"type": "motors", "commands": [0.0] * (wire.MAX_ARRAY_LEN + 1)}),
            r"motors.commands: expected 1 to 64 items, got 4097",
        ),
        (msgpack.packb({f"k{i}": 0 for i in range(wire.MAX_MAP_LEN + 1)}), r"got type None"),
        (msgpack.packb({"type": "x" * (wire.MAX_STR_LEN + 1)}), r"got type 'xxxx.*\.\.\.$"),
        (msgpack.packb({"type": b"motors"}, use_bin_type=True), r"expected a motors message"),
        (msgpack.packb({"type": msgpack.ExtType(1, b"ab")}), r"expected a motors message"),
        (b"\x91" * 5000, r"payload: expected a map, got array"),
    ],
    ids=["size", "array", "map", "string", "bin", "ext", "deep"],
)
def test_huge_or_exotic_payloads_rejected_cheaply(payload, reason):
    with pytest.raises(WireError, match=reason):
        wire.decode(wire.Motors, payload)


def test_big_types_have_bigger_limits():
    n = 1000  # a frame of 1000 bodies is ~130 kB, over the default 64 kB
    frame = wire.TruthFrame(
        tick=0,
        time_s=0.0,
        body_ids=[f"b{i}" for i in range(n)],
        position_m=np.ones((n, 3)),
        quat_wxyz=np.tile([1.0, 0, 0, 0], (n, 1)),
        velocity_m_s=np.zeros((n, 3)),
        omega_rad_s=np.zeros((n, 3)),
    )
    data = wire.encode(frame)
    assert len(data) > wire.DEFAULT_MAX_MESSAGE_BYTES
    assert wire.decode(wire.TruthFrame, data) == frame


def test_random_corruption_only_ever_raises_wire_error():
    # Flip, drop and insert bytes of valid payloads: decode either succeeds with
    # a valid message or raises WireError; never anything else.
    rng = random.Random(7)
    payloads = [wire.encode(m) for m in SAMPLES.values()]
    outcomes = {"ok": 0, "rejected": 0}
    for _ in range(3000):
        b = bytearray(rng.choice(payloads))
        for _ in range(rng.randint(1, 4)):
            i = rng.randrange(len(b))
            op = rng.random()
            if op < 0.6:
                b[i] = rng.randrange(256)
            elif op < 0.8:
                del b[i]
            else:
                b.insert(i, rng.randrange(256))
        try:
            msg = wire.decode_any(bytes(b))
        except WireError:
            outcomes["rejected"] += 1
        else:
            assert wire.decode_any(wire.encode(msg)) == msg
            outcomes["ok"] += 1
    assert outcomes["rejected"] > 1000


# ---------------------------------------------------------------------------
# Adding a type
# ---------------------------------------------------------------------------


class Ping(wire.Message, tag="ping_test", kw_only=True):
    robot_id: wire.Id
    seq: wire.Tick
    note: Annotated[str, msgspec.Meta(max_length=64)] | None = None


def test_registering_a_type_is_one_struct():
    try:
        wire.message(Ping)
        m = Ping(robot_id="r1", seq=3)
        assert wire.decode(Ping, wire.encode(m)) == m
        assert wire.decode_any(wire.encode(m)) == m
        assert wire.decode(Ping, wire.encode_json(m), json=True) == m
        with pytest.raises(WireError, match="ping_test.seq: expected an integer"):
            Ping(robot_id="r1", seq="3")
        with pytest.raises(ValueError, match="already"):
            wire.message(type("Other", (Ping,), {}))  # inherits the tag
    finally:
        wire.REGISTRY.pop("ping_test", None)


def test_a_message_needs_a_tag():
    class Untagged(wire.Message, kw_only=True):
        x: int

    with pytest.raises(TypeError, match="needs a lower-case word as its tag"):
        wire.message(Untagged)
    with pytest.raises(TypeError, match="not a Message subclass"):
        wire.message(wire.Coupling)
    assert all(c is not Untagged for c in wire.REGISTRY.values())


# ---------------------------------------------------------------------------
# Keys
# ---------------------------------------------------------------------------

EXPECTED_KEYS = {
    "clock": ("clock", None, "cobot/sim/clock"),
    "truth": ("truth", "box", "cobot/sim/truth/box"),
    "truth_frame": ("truth_frame", None, "cobot/sim/truth"),
    "events": ("events", None, "cobot/sim/events"),
    "world": ("world", None, "cobot/sim/world"),
    "world_view": ("world_view", None, "cobot/sim/world/describe"),
    "sensors": ("sensors", "r1", "cobot/robot/r1/sensors"),
    "motors": ("motors", "r1", "cobot/robot/r1/motors"),
    "status": ("status", "r1", "cobot/robot/r1/status"),
    "task": ("task", "r1", "cobot/robot/r1/task"),
    "alive": ("alive", "r1", "cobot/robot/r1/alive"),
    "state": ("state", "r1", "cobot/robot/r1/state"),
    "allocation": ("allocation", "r1", "cobot/robot/r1/allocation"),
    "arm": ("arm", "r1", "cobot/robot/r1/arm"),
    "world_uncouple": ("world_uncouple", "r1", "cobot/sim/world/uncouple/r1"),
    "world_arm": ("world_arm", "r1", "cobot/sim/world/arm/r1"),
    "dock_status": ("dock_status", "d1", "cobot/dock/d1/status"),
    "dock_reserve": ("dock_reserve", "d1", "cobot/dock/d1/reserve"),
    "dock_release": ("dock_release", "d1", "cobot/dock/d1/release"),
    "dock_power": ("dock_power", "d1", "cobot/dock/d1/power"),
    "dock_flow": ("dock_flow", "d1", "cobot/dock/d1/flow"),
    "dock_alive": ("dock_alive", "d1", "cobot/dock/d1/alive"),
    "fleet_submit": ("fleet_submit", None, "cobot/fleet/tasks/submit"),
    "fleet_list": ("fleet_list", None, "cobot/fleet/tasks"),
    "fleet_task": ("fleet_task", "t1", "cobot/fleet/tasks/t1"),
    "fleet_cancel": ("fleet_cancel", "t1", "cobot/fleet/tasks/t1/cancel"),
    "fleet_robots": ("fleet_robots", None, "cobot/fleet/robots"),
    "fleet_events": ("fleet_events", None, "cobot/fleet/events"),
    "fleet_alive": ("fleet_alive", None, "cobot/fleet/alive"),
}


def test_key_table_covers_every_topic():
    assert set(EXPECTED_KEYS) == set(wire.TOPICS)


@pytest.mark.parametrize("method", sorted(EXPECTED_KEYS))
def test_keys_build_and_parse(method):
    topic, ident, expected = EXPECTED_KEYS[method]
    keys = Keys()
    key = getattr(keys, method)(*(() if ident is None else (ident,)))
    assert key == expected
    assert keys.parse(key) == (topic, ident)
    assert keys.parse(zenoh.KeyExpr(key)) == (topic, ident)  # Zenoh accepts it as a key
    if ident is not None:
        assert keys.id_of(key, topic) == ident
        wildcard = zenoh.KeyExpr(keys.key(topic, "*"))
        assert wildcard.intersects(zenoh.KeyExpr(key))


def test_wildcards():
    keys = Keys("lab2/cobot")
    assert keys.sensors_all() == "lab2/cobot/robot/*/sensors"
    assert keys.alive_all() == "lab2/cobot/robot/*/alive"
    assert keys.fleet_all() == "lab2/cobot/fleet/**"
    truth_all = zenoh.KeyExpr(keys.truth_all())
    assert truth_all.intersects(zenoh.KeyExpr(keys.truth("r1")))
    assert not truth_all.intersects(zenoh.KeyExpr(keys.truth_frame()))  # * needs a chunk
    fleet_all = zenoh.KeyExpr(keys.fleet_all())
    for k in (keys.fleet_submit(), keys.fleet_list(), keys.fleet_cancel("t1"), keys.fleet_robots()):
        assert fleet_all.intersects(zenoh.KeyExpr(k))
    for m in ("motors_all", "status_all", "task_all", "allocation_all", "dock_status_all"):
        zenoh.KeyExpr(getattr(keys, m)())  # valid key expressions


def test_roots_keep_fleets_apart():
    a, b = Keys("fleet_a"), Keys("fleet_b")
    assert not zenoh.KeyExpr(a.sensors_all()).intersects(zenoh.KeyExpr(b.sensors("r1")))
    with pytest.raises(WireError, match="not under root 'fleet_a'"):
        a.parse(b.sensors("r1"))


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "**", "$x", "a?", "a#", "a b", "é", "x" * 65, 3])
def test_bad_ids_rejected(bad):
    with pytest.raises(WireError, match="is not an id"):
        Keys().sensors(bad)


@pytest.mark.parametrize("root", ["", "/cobot", "cobot/", "a//b", "co*bot", "a/$b"])
def test_bad_roots_rejected(root):
    with pytest.raises(WireError, match="key root"):
        Keys(root)


def test_parse_rejects_unknown_keys():
    keys = Keys()
    for k in ("cobot/robot/r1", "cobot/robot/r1/wheels", "cobot/sim/truth/a/b", "other/sim/clock"):
        with pytest.raises(WireError):
            keys.parse(k)
    with pytest.raises(WireError, match="is a status key, expected motors"):
        keys.id_of("cobot/robot/r1/status", "motors")
    with pytest.raises(WireError, match="unknown topic 'teleport'"):
        keys.key("teleport")
    with pytest.raises(WireError, match="takes no id"):
        keys.key("clock", "r1")


# ---------------------------------------------------------------------------
# Fleet messages and a task's route
# ---------------------------------------------------------------------------


def test_task_spec_route_round_trips_in_a_bid():
    req = wire.TaskRequest(op="bid", task=TASK)
    back = wire.decode(wire.TaskRequest, wire.encode(req))
    assert back == req and back.task.route_m[1] == (1.0, 1.0, 1.2)


def test_task_spec_route_columns_must_match_the_waypoints():
    with pytest.raises(WireError, match="leg_hold_s: 1 legs but 3 route_m waypoints"):
        wire.TaskSpec(
            task_id="t", kind="goto", route_m=((0, 0, 1), (1, 0, 1), (2, 0, 1)), leg_hold_s=(1.0,)
        )


@pytest.mark.parametrize(
    ("task", "match"),
    [
        ({"kind": "goto", "duration_s": "10"}, r"fleet_submit.task.duration_s: expected a number"),
        ({"kind": "goto", "position_m": [1, 2]}, r"fleet_submit.task.position_m: expected 3"),
        ({"kind": "Goto"}, r"fleet_submit.task.kind: 'Goto' is not a lower-case word"),
        ({"kind": "goto", "speed": 1.0}, r"fleet_submit.task: unknown field 'speed'"),
    ],
)
def test_fleet_submit_names_the_wrong_field(task, match):
    d = {"type": "fleet_submit", "schema": 1, "request_id": "r", "task": task}
    with pytest.raises(WireError, match=match):
        wire.decode(wire.FleetSubmit, msgpack.packb(d))


# ---------------------------------------------------------------------------
# Any MessagePack or JSON implementation reads the wire; the published schema
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_every_message_is_plain_msgpack_and_the_same_json(name):
    msg = SAMPLES[name]
    raw = msgpack.unpackb(wire.encode(msg))  # a plain MessagePack reader, no schema
    assert raw == json.loads(wire.encode_json(msg))  # the JSON form is the same map
    assert raw["type"] == name and raw["schema"] == 1
    assert wire.decode(name, wire.encode_json(msg), json=True) == msg
    assert wire.decode_any(wire.encode_json(msg), json=True) == msg
    schema = wire.json_schema()["$defs"][type(msg).__name__]
    assert set(schema["required"]) <= set(raw) <= set(schema["properties"])


def test_the_checked_in_schema_is_the_codes():
    from launch import schema

    assert schema.SCHEMA_PATH.read_text() == schema.render(), (
        "docs/schema/wire.schema.json is stale: run `cobot schema --out "
        "docs/schema/wire.schema.json`"
    )
    doc = json.loads(schema.render())
    assert set(doc["discriminator"]["mapping"]) == set(wire.REGISTRY)
    sensors = doc["$defs"]["Sensors"]["properties"]
    assert sensors["battery_soc"]["anyOf"][0] == {"maximum": 1.0, "minimum": 0.0, "type": "number"}
    assert sensors["robot_id"]["pattern"] == "^[A-Za-z0-9_-]{1,64}(?!\\n)$"
    assert doc["$defs"]["Status"]["properties"]["blocked"]["anyOf"][0] == {
        "$ref": "#/$defs/Blocked"
    }


def test_schema_command_checks_a_stale_file(tmp_path, capsys):
    from launch.cli import main

    out = tmp_path / "s.json"
    assert main(["schema", "--out", str(out)]) == 0
    assert main(["schema", "--check", str(out)]) == 0
    out.write_text(out.read_text().replace('"const": 1', '"const": 2', 1))
    assert main(["schema", "--check", str(out)]) == 1
    assert "differs from the code" in capsys.readouterr().err


def test_json_input_is_validated_like_msgpack():
    d = json.loads(wire.encode_json(SAMPLES["sensors"]))
    for change, reason in [
        ({"position_m": [0, "1", 0]}, r"sensors.position_m\[1\]: expected a number, got str"),
        ({"quat_wxyz": [0.5, 0, 0, 0]}, r"sensors.quat_wxyz: norm 0.5 is not 1"),
        ({"schema": 2}, r"sensors: unknown schema version 2"),
        ({"colour": "red"}, r"sensors: unknown field 'colour'"),
    ]:
        with pytest.raises(WireError, match=reason):
            wire.decode(wire.Sensors, json.dumps(d | change).encode(), json=True)
    with pytest.raises(WireError, match="not valid JSON"):
        wire.decode(wire.Sensors, b'{"type": "sensors", ', json=True)
    # JSON has no NaN: Python's json module writes it, the wire refuses it
    with pytest.raises(WireError, match="not valid JSON"):
        wire.decode(wire.Sensors, json.dumps(d | {"time_s": float("nan")}).encode(), json=True)


def test_blocked_status_round_trips_and_is_checked():
    blocked = wire.Blocked(
        kind="robot", body_id="r2", distance_m=0.4, constraint="separation r2", since_s=3.0
    )
    s = wire.Status(robot_id="r1", time_s=1.0, mode="goto", blocked=blocked)
    assert wire.decode(wire.Status, wire.encode(s)).blocked == blocked
    wall = wire.Blocked(kind="wall", distance_m=0.1, constraint="module +x", since_s=0.0)
    assert wall.body_id == ""
    with pytest.raises(WireError, match=r"distance_m: -0.1 is outside \[0.0, inf\]"):
        wire.Blocked(kind="robot", body_id="r2", distance_m=-0.1, since_s=0.0)
    with pytest.raises(WireError, match=r"kind: 'stuck' is not one of"):
        wire.Blocked(kind="stuck", distance_m=0.0, since_s=0.0)


def test_encode_trusted_decodes_to_the_constructed_message():
    """The simulator's hot path encodes Sensors from plain fields: the same message."""
    msg = SAMPLES["sensors"]
    fields = {name: getattr(msg, name) for name in msg.__struct_fields__ if name not in ("schema",)}
    fields["neighbours"] = [
        {
            "robot_id": n.robot_id,
            "position_m": list(n.position_m),
            "velocity_m_s": list(n.velocity_m_s),
            "radius_m": n.radius_m,
        }
        for n in msg.neighbours
    ]
    fields["charge_power_w"] = None  # left out, as encode leaves a None out
    back = wire.decode(wire.Sensors, wire.encode_trusted(wire.Sensors, fields))
    assert back == msg
    with pytest.raises(TypeError, match="registered Message"):
        wire.encode_trusted(wire.Obstacle, {})  # type: ignore[arg-type]
