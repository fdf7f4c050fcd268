"""Fleet task kinds, validation naming every field, and the state machine (fleet.tasks)."""

from __future__ import annotations

import pytest

from cobot import wire
from cobot.scenario import ModuleBox
from fleet.tasks import (
    IllegalTransition,
    TaskError,
    WorldFacts,
    advance,
    check_transition,
    new_task,
    validate,
)

WORLD = WorldFacts(
    module=ModuleBox((-4.0, -3.0, -1.0), (4.0, 3.0, 5.0)),
    robots=frozenset({"r1", "r2"}),
    payloads=frozenset({"box1"}),
    docks=frozenset({"d1"}),
    others=frozenset({"crew1"}),
    margin_m=0.25,
)


def body(**kw) -> wire.FleetTaskBody:
    return wire.FleetTaskBody(**kw)


VALID = [
    body(kind="telepresence", target_m=(1.0, 0.0, 1.0), duration_s=30.0),
    body(kind="telepresence", target_id="crew1", standoff_m=1.5, duration_s=0.0, robot_id="r2"),
    body(kind="transport", payload_id="box1", destination_m=(2.0, 1.0, 1.0)),
    body(kind="goto", position_m=(3.7, 2.7, 4.7), quat_wxyz=(1.0, 0.0, 0.0, 0.0)),
    body(kind="dock"),
    body(kind="dock", dock_id="nearest", charge_to_soc=0.9),
    body(kind="dock", dock_id="d1", robot_id="r1"),
    body(kind="undock", robot_id="r1"),
    body(kind="hold"),
    body(kind="hold", duration_s=5.0, priority=-3, max_speed_m_s=0.2),
]


@pytest.mark.parametrize("b", VALID, ids=lambda b: b.kind)
def test_valid_tasks_pass_unchanged(b):
    assert validate(b, WORLD) is b


@pytest.mark.parametrize(
    ("b", "errors"),
    [
        (body(kind="fly"), ["kind: 'fly' is not one of telepresence, transport, goto, dock"]),
        (body(kind="hold", duration_s=-5.0), ["duration_s: -5 is negative"]),
        (body(kind="telepresence", target_m=(0, 0, 1)), ["duration_s: missing"]),
        (
            body(kind="telepresence", target_m=(9, 0, 1), target_id="ghost", duration_s=-1),
            [
                "target_m: give a target point (target_m) or a body (target_id), one",
                "target_m: (9, 0, 1) is outside the module",
                "target_id: unknown body 'ghost'",
                "duration_s: -1 is negative",
            ],
        ),
        (body(kind="telepresence", duration_s=1.0), ["target_m: give a target point"]),
        (
            body(kind="telepresence", target_id="r1", robot_id="r1", duration_s=1.0),
            ["target_id: the robot 'r1' cannot face itself"],
        ),
        (
            body(kind="telepresence", target_m=(0, 0, 1), standoff_m=0.0, duration_s=1.0),
            ["standoff_m: 0 is not > 0"],
        ),
        (
            body(kind="transport", payload_id="crate", destination_m=(3.9, 0.0, 1.0)),
            [
                "payload_id: unknown payload 'crate'",
                "destination_m: (3.9, 0, 1) is outside the module (-4, -3, -1)..(4, 3, 5) "
                "with the robot's 0.25 m envelope",
            ],
        ),
        (body(kind="transport"), ["payload_id: missing", "destination_m: missing"]),
        (body(kind="goto"), ["position_m: missing"]),
        (
            body(kind="goto", position_m=(0, 0, 1), duration_s=3.0, payload_id="box1"),
            ["duration_s: not used by a goto task", "payload_id: not used by a goto task"],
        ),
        (
            body(kind="goto", position_m=(0, 0, 1), robot_id="r9", max_speed_m_s=-1.0),
            ["robot_id: unknown robot 'r9'", "max_speed_m_s: -1 is not > 0"],
        ),
        (body(kind="dock", dock_id="d7"), ["dock_id: unknown dock 'd7' (known: d1, or 'nearest')"]),
        (body(kind="dock", charge_to_soc=1.5), ["charge_to_soc: 1.5 is not in (0, 1]"]),
        (body(kind="undock"), ["robot_id: an undock task names its robot"]),
        (body(kind="hold", duration_s=1e9), ["duration_s: 1e+09 s is more than 86400 s"]),
    ],
)
def test_invalid_tasks_name_every_field(b, errors):
    with pytest.raises(TaskError) as info:
        validate(b, WORLD)
    got = info.value.errors
    assert len(got) == len(errors), got
    for g, e in zip(got, errors, strict=True):
        assert g.startswith(e), (g, e)
    assert str(info.value).startswith("invalid task: ")


def test_without_known_robots_any_robot_id_is_accepted():
    world = WorldFacts(module=WORLD.module)
    validate(body(kind="goto", position_m=(0, 0, 1), robot_id="anyone"), world)


# ---------------------------------------------------------------------------
# State machine
# ---------------------------------------------------------------------------


def test_the_whole_life_of_a_task_with_timestamps_and_history():
    t = new_task("t-1", VALID[0], 100.0, request_id="req", sim_time_s=1.0)
    assert t.state == "queued" and t.history_total == 1 and t.history[0].reason == "submitted"
    t = advance(t, "assigned", 101.0, robot_id="r1", reason="won the auction")
    assert (t.state, t.robot_id, t.assigned_s, t.attempts) == ("assigned", "r1", 101.0, 1)
    t = advance(t, "active", 102.0, step="goto 1/2", sim_time_s=3.0)
    assert t.started_s == 102.0 and t.step == "goto 1/2" and t.robot_id == "r1"
    t = advance(t, "queued", 103.0, reason="robot r1 vanished")
    assert t.robot_id is None and t.step == "" and t.reason == "robot r1 vanished"
    t = advance(t, "assigned", 104.0, robot_id="r2")
    t = advance(t, "active", 105.0)
    t = advance(t, "done", 106.0)
    assert (t.state, t.robot_id, t.ended_s, t.attempts, t.history_total) == (
        "done",
        "r2",
        106.0,
        2,
        7,
    )
    assert [h.state for h in t.history] == [
        "queued",
        "assigned",
        "active",
        "queued",
        "assigned",
        "active",
        "done",
    ]
    assert t.history[2].sim_time_s == 3.0 and t.history[3].robot_id is None
    assert t.created_s == 100.0 and t.updated_s == 106.0


@pytest.mark.parametrize(
    ("old", "new"),
    [
        ("queued", "active"),
        ("queued", "done"),
        ("assigned", "done"),
        ("done", "queued"),
        ("failed", "active"),
        ("cancelled", "cancelled"),
        ("queued", "lost"),
    ],
)
def test_illegal_transitions_raise(old, new):
    with pytest.raises(IllegalTransition, match=f"task t-1: .*{old} -> {new}"):
        check_transition("t-1", old, new)


def test_advance_refuses_an_illegal_change_and_leaves_the_task():
    t = new_task("t-1", VALID[0], 100.0)
    with pytest.raises(IllegalTransition, match="queued -> done is not allowed"):
        advance(t, "done", 101.0)
    assert t.state == "queued"
    t = advance(t, "cancelled", 101.0, reason="by user")
    with pytest.raises(IllegalTransition, match="from cancelled: nothing: it is final"):
        advance(t, "queued", 102.0)


def test_history_keeps_the_newest_entries():
    t = new_task("t-1", VALID[0], 0.0)
    for i in range(wire.MAX_FLEET_HISTORY):
        t = advance(t, "assigned", 2.0 * i + 1, robot_id="r1")
        t = advance(t, "queued", 2.0 * i + 2, reason=f"put back {i}")
    assert len(t.history) == wire.MAX_FLEET_HISTORY
    assert t.history_total == 2 * wire.MAX_FLEET_HISTORY + 1
    assert t.history[-1].reason == f"put back {wire.MAX_FLEET_HISTORY - 1}"
