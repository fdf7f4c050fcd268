"""robot_agent.blocked: what binds, the progress monitor, and the blocked approach
(pure: the real safety filter on a double integrator), plus cobot.motion's leg limit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cobot.motion import leg_time_limit_s
from robot_agent import blocked
from robot_agent.safety import SafetyParams, SafetyResult, safe_acceleration

SAFETY = SafetyParams(safety_distance_m=0.6, wall_margin_m=0.3, max_acceleration_m_s2=0.6)
BOX = np.array([[-4.0, -3.0, -1.0], [4.0, 3.0, 5.0]])


def _result(**kw: object) -> SafetyResult:
    base = dict(
        acceleration_m_s2=np.zeros(3),
        active_neighbours=(),
        active_walls=(),
        min_distance_m=math.inf,
        min_wall_gap_m=math.inf,
        relaxed=False,
        relaxation_m_s2=0.0,
        tie_break=False,
        n_constraints=0,
    )
    base.update(kw)
    return SafetyResult(**base)  # type: ignore[arg-type]


def test_binding_constraints_name_the_body_and_order_by_the_way() -> None:
    res = _result(
        active_neighbours=(1,), active_walls=("-z",), active_obstacles=(0,), tie_break=True
    )
    got = blocked.binding_constraints(
        res,
        (0.0, 0.0, 0.0),
        (2.0, 0.0, 0.0),  # the goal: +x
        blocked.Around(
            ("cobot2", "cobot3"),
            [(0.0, 3.0, 0.0), (0.7, 0.0, 0.0)],
            0.6,
            ("astronaut1",),
            [(0.0, 0.9, 0.0)],
            [0.6],
            BOX,
            0.3,
        ),
    )
    assert [(b.kind, b.body_id) for b in got] == [
        ("robot", "cobot3"),  # straight ahead (cos 1)
        ("obstacle", "astronaut1"),  # to the side (cos 0), gap 0.3
        ("wall", "-z"),  # to the side too, gap 1 - 0.3 = 0.7
    ]
    r, o, w = got
    assert r.distance_m == pytest.approx(0.7) and r.gap_m == pytest.approx(0.1)
    assert r.in_way == pytest.approx(1.0) and r.constraint == "pair braking barrier (tie-break)"
    assert o.distance_m == pytest.approx(0.9) and o.gap_m == pytest.approx(0.3)
    assert w.distance_m == pytest.approx(1.0) and w.gap_m == pytest.approx(0.7)
    assert w.constraint.startswith("wall braking barrier -z")
    assert blocked.binding_constraints(_result(), (0, 0, 0), None) == ()


def test_progress_monitor_says_blocked_after_the_window() -> None:
    p = blocked.ProgressParams(window_s=4.0, min_progress_m=0.05, arrive_m=0.1)
    mon = blocked.progress_start(0.0, 3.0)
    b = blocked.Binding("robot", "cobot2", 0.61, 0.01, "pair braking barrier", 1.0)
    t = 0.0
    # progress at 0.1 m/s for 10 s, then stuck at 2.0 m from the goal
    while t < 10.0 - 1e-9:
        t += 0.1
        mon = blocked.progress_step(mon, t, 3.0 - 0.1 * t, (), p)
        assert blocked.diagnosis(mon) is None
    last = mon.best_t_s
    assert last == pytest.approx(10.0, abs=0.051)
    while t < last + 4.0 - 0.05:
        t += 0.1
        mon = blocked.progress_step(mon, t, 2.0, (b,), p)
        assert blocked.diagnosis(mon) is None, t
    t += 0.1
    mon = blocked.progress_step(mon, t, 2.0, (), p)
    d = blocked.diagnosis(mon)
    assert d == blocked.Diagnosis("robot", "cobot2", 0.61, "pair braking barrier", last)
    # moving again clears it; at the goal (settling) it never starts
    mon = blocked.progress_step(mon, t + 0.1, 1.9, (), p)
    assert blocked.diagnosis(mon) is None
    mon = blocked.progress_start(0.0, 0.05)
    for k in range(100):
        mon = blocked.progress_step(mon, 0.1 * k, 0.05, (), p)
    assert blocked.diagnosis(mon) is None
    stuck = blocked.progress_start(0.0, 1.0)
    stuck = blocked.progress_step(stuck, 5.0, 1.0, (), p)
    d = blocked.diagnosis(stuck)
    assert d is not None and (d.kind, d.body_id, d.since_s) == ("stalled", None, 0.0)
    assert math.isnan(d.distance_m)


def _fly(goal: np.ndarray, parked: np.ndarray | None, seconds: float) -> tuple:
    """A double integrator under a PD nominal (omega 1 rad/s) and the real safety
    filter, with a robot parked (still) at ``parked``; the monitor fed each tick."""
    dt = 0.02
    p = np.array([0.0, 0.0, 0.0])
    v = np.zeros(3)
    mon = blocked.progress_start(0.0, float(np.linalg.norm(goal - p)))
    nbr = np.zeros((0, 3)) if parked is None else parked.reshape(1, 3)
    first = None
    for k in range(1, int(seconds / dt) + 1):
        t = k * dt
        nominal = 1.0 * (goal - p) - 2.0 * v
        res = safe_acceleration(p, v, nominal, nbr, np.zeros_like(nbr), BOX, SAFETY)
        binds = blocked.binding_constraints(
            res,
            p,
            goal,
            blocked.Around(
                ("cobot2",), nbr, SAFETY.safety_distance_m, box_m=BOX, wall_margin_m=0.3
            ),
        )
        v = v + res.acceleration_m_s2 * dt
        p = p + v * dt
        mon = blocked.progress_step(mon, t, float(np.linalg.norm(goal - p)), binds)
        if first is None and blocked.diagnosis(mon) is not None:
            first = (t, blocked.diagnosis(mon))
    return p, first


def test_a_robot_parked_on_the_standoff_is_diagnosed_within_seconds() -> None:
    """The docking robot flies 2 m to its standoff; an idle robot sits 0.2 m past it:
    the pair barrier keeps 0.6 m + buffer, the leg stalls, and the monitor names
    cobot2 at about the safety distance a few seconds after (not 120 s)."""
    goal = np.array([2.0, 0.0, 0.0])
    end, first = _fly(goal, goal + np.array([0.2, 0.0, 0.0]), 30.0)
    assert first is not None
    t, d = first
    assert d.kind == "robot" and d.body_id == "cobot2"
    # the barrier holds the centres at the safety distance (+ the 1 cm buffer)
    assert SAFETY.safety_distance_m - 0.02 <= d.distance_m <= SAFETY.safety_distance_m + 0.1
    assert t <= 20.0  # 2 m at <= 0.5 m/s under this PD, then the 4 s window
    assert np.linalg.norm(end - goal) > 0.3  # it never got in
    # the same leg with the spot clear: reached, never blocked
    end, first = _fly(goal, None, 30.0)
    assert first is None and np.linalg.norm(end - goal) < 0.05


def test_leg_time_limit_from_the_planned_time() -> None:
    # 2 m at 0.2 m/s^2, 0.5 m/s: trapezoid, 2 / 0.5 + 0.5 / 0.2 = 6.5 s
    assert leg_time_limit_s(2.0, 0.2, 0.5) == pytest.approx(2 * 6.5 + 10.0)
    # 0.1 m: triangle, 2 sqrt(0.1 / 0.2)
    assert leg_time_limit_s(0.1, 0.2, 0.5, 3.0, 0.0) == pytest.approx(3 * 2 * math.sqrt(0.5))
    assert leg_time_limit_s(0.0, 0.2) == pytest.approx(10.0)
    with pytest.raises(ValueError, match="factor"):
        leg_time_limit_s(1.0, 0.2, 0.5, 0.5)


def test_the_autopilot_keeps_its_filter_result_for_the_diagnosis() -> None:
    """A robot flying at 0.3 m/s towards a neighbour 0.65 m ahead: the autopilot's
    last safety result names the pair row, and binding_constraints reads it back."""
    from cobot.scenario import ModuleBox
    from cobot.state import RigidBodyState
    from cobot.vehicle import space_cobot
    from robot_agent.autopilot import Autopilot, AutopilotParams, Goal

    ap = Autopilot(space_cobot("r1"), AutopilotParams(), ModuleBox())
    assert ap.last_safety is None
    ap.goto(Goal((2.0, 0.0, 1.0)))
    st = RigidBodyState((0.0, 0.0, 1.0), (0.3, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    nbr = np.array([[0.65, 0.0, 1.0]])
    ap.update(0.0, st, nbr, np.zeros((1, 3)))
    res = ap.last_safety
    assert res is not None and res.active_neighbours == (0,)
    (b,) = [
        x
        for x in blocked.binding_constraints(
            res,
            st.position_m,
            (2.0, 0.0, 1.0),
            blocked.Around(("r2",), nbr, ap.safety.safety_distance_m),
        )
        if x.kind == "robot"
    ]
    assert b.body_id == "r2" and b.distance_m == pytest.approx(0.65)
    assert b.gap_m == pytest.approx(0.65 - ap.safety.safety_distance_m) and b.in_way == 1.0


def test_the_agents_watch_restarts_on_a_new_goal_and_names_the_blocker() -> None:
    """BlockedWatch (what the agent feeds per tick): the parked robot's leg is named
    as _fly's monitor names it; a new goal (another key) starts clean; no goal: None."""
    goal = np.array([2.0, 0.0, 0.0])
    parked = (goal + np.array([0.2, 0.0, 0.0])).reshape(1, 3)
    w = blocked.BlockedWatch()
    p, v, dt, first = np.zeros(3), np.zeros(3), 0.02, None
    for k in range(1, 1501):
        t = k * dt
        res = safe_acceleration(p, v, (goal - p) - 2.0 * v, parked, np.zeros((1, 3)), BOX, SAFETY)
        around = blocked.Around(("cobot2",), parked, SAFETY.safety_distance_m, box_m=BOX)
        d = w.step(t, p, goal, 7, res, around)
        v = v + res.acceleration_m_s2 * dt
        p = p + v * dt
        if first is None and d is not None:
            first = (t, d)
    assert first is not None and (first[1].kind, first[1].body_id) == ("robot", "cobot2")
    assert first[0] <= 20.0 and w.diagnosis is not None
    assert w.step(30.1, p, goal + 1.0, 8, None) is None and w.diagnosis is None  # new goal
    assert w.step(30.2, p, None, None, None) is None


def test_the_status_carries_the_diagnosis_with_finite_fields() -> None:
    """agent_status.blocked_of: a named body as is; a wall's name in the constraint
    (no body); stalled with nothing binding: ``unknown``, no body, distance 0 (the wire
    takes no NaN); None while the leg progresses."""
    from cobot import wire
    from robot_agent.agent_status import blocked_of

    b = blocked_of(blocked.Diagnosis("robot", "cobot2", 0.61, "pair braking barrier", 3.96))
    assert b == wire.Blocked(
        kind="robot", body_id="cobot2", distance_m=0.61, constraint="pair braking barrier",
        since_s=3.96,
    )  # fmt: skip
    w = blocked_of(blocked.Diagnosis("wall", "-z", 0.3, "wall braking barrier -z", 2.0))
    assert (w.kind, w.body_id, w.constraint) == ("wall", "", "wall braking barrier -z")
    s = blocked_of(blocked.Diagnosis("stalled", None, math.nan, "no progress", 1.0))
    assert (s.kind, s.body_id, s.distance_m) == ("unknown", "", 0.0)
    for x in (b, w, s):
        st = wire.Status(robot_id="r1", time_s=5.0, mode="goto", blocked=x)
        assert wire.decode(wire.Status, wire.encode(st)).blocked == x
    assert blocked_of(None) is None
