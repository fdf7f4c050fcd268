"""launch.day_metrics on synthetic records with hand-computed figures (pure)."""

from __future__ import annotations

import pytest

from launch.day_metrics import RobotSample, day_metrics, keep_sample, percentile, verdict
from launch.fleet_run import TaskResult

C = 7200.0  # 2 Wh


def _task(tid: str, sub: float, asg: float | None, end: float | None, robot: str, **kw: object):
    state = kw.pop("state", "done")
    return TaskResult(
        tid,
        str(kw.pop("kind", "goto")),
        str(state),
        source=str(kw.pop("source", "client")),
        robot_id=robot,
        submit_s=sub,
        assigned_s=asg,
        done_s=end,
        wait_s=None if asg is None else asg - sub,
        **kw,  # type: ignore[arg-type]
    )


def _day() -> tuple[list[TaskResult], list[RobotSample]]:
    tasks = [
        _task("t1", 0.0, 0.0, 100.0, "r1"),
        _task("t2", 100.0, 110.0, 300.0, "r2"),
        _task("t3", 200.0, 230.0, 400.0, "r1"),
        _task("t4", 300.0, 340.0, 600.0, "r2"),
        _task("c1", 400.0, 400.0, 500.0, "r1", kind="dock", source="battery"),
    ]
    # r1: 0.9 -> 0.5 by 400 s, charging 400-500 s to 0.9, then still
    samples = [
        RobotSample("r1", 0.0, 0.9, "goto", True),
        RobotSample("r1", 200.0, 0.7, "idle"),
        RobotSample("r1", 400.0, 0.5, "charging", True),
        RobotSample("r1", 450.0, 0.7, "charging", True),
        RobotSample("r1", 500.0, 0.9, "idle"),
        RobotSample("r1", 600.0, 0.9, "idle"),
        # r2: 1.0 -> 0.4 over the day, lowest 0.4 at 600 s
        RobotSample("r2", 0.0, 1.0, "idle"),
        RobotSample("r2", 300.0, 0.7, "goto", True),
        RobotSample("r2", 600.0, 0.4, "idle"),
    ]
    return tasks, samples


def test_figures_of_a_synthetic_day() -> None:
    tasks, samples = _day()
    m = day_metrics(tasks, samples, {"r1": C, "r2": C})
    assert m.window_s == pytest.approx(600.0)
    assert (m.client_total, m.client_done) == (4, 4)
    assert m.throughput_per_h == pytest.approx(4 * 3600 / 600)
    # waits 0, 10, 30, 40: p50 20, p95 = 30 + 0.85 * 10
    assert m.wait_p50_s == pytest.approx(20.0) and m.wait_p95_s == pytest.approx(38.5)
    # r1 on client work 100 + 170 s, r2 190 + 260 s, of 600
    assert m.utilisation == pytest.approx({"r1": 270 / 600, "r2": 450 / 600})
    assert m.utilisation_mean == pytest.approx((270 + 450) / 1200)
    assert m.charging_s == pytest.approx({"r1": 100.0, "r2": 0.0})
    # drawn: r1 0.4 of C, r2 0.6 of C (the charge is not a negative draw)
    assert m.energy_drawn_j == pytest.approx(1.0 * C)
    assert m.energy_per_task_j == pytest.approx(C / 4)
    assert (m.lowest_soc, m.lowest_robot, m.lowest_t_s) == (0.4, "r2", 600.0)
    assert m.emptied == () and m.charge_tasks == 1 and m.charge_failed == ()
    ok, why = verdict(m)
    assert ok and "4 tasks" in why
    assert any("throughput 24.0 tasks/h" in ln for ln in m.lines())


def test_the_criteria_fail_on_an_empty_battery_a_failed_charge_and_a_lost_task() -> None:
    tasks, samples = _day()
    tasks.append(_task("t5", 500.0, None, None, "r2", state="queued"))
    tasks.append(
        _task("c2", 500.0, 500.0, 620.0, "r2", kind="dock", source="battery", state="failed")
    )
    tasks.append(_task("t6", 10.0, 20.0, 50.0, "r1", judged=False))
    samples.append(RobotSample("r2", 620.0, 0.0, "idle"))
    m = day_metrics(tasks, samples, {"r1": C, "r2": C})
    ok, why = verdict(m)
    assert not ok
    assert "tasks not done: t5, t6" in why
    assert "battery emptied: r2" in why and "charging tasks failed: c2" in why
    # the never-assigned t5 counts its wait so far: 620 - 500
    assert m.client_total == 6 and m.client_done == 4
    assert m.wait_p95_s == pytest.approx(percentile([0, 10, 30, 40, 120, 10], 95))


def test_sampling_keeps_one_a_second() -> None:
    last: dict[str, float] = {}
    kept = []
    for k in range(0, 250):
        t = 0.02 * k
        if keep_sample(last, "r", t):
            last["r"] = t
            kept.append(t)
    assert kept == pytest.approx([0.0, 1.0, 2.0, 3.0, 4.0])
    assert keep_sample(last, "r", 0.5)  # a restarted simulator: a new history
    assert percentile([], 50) is None
