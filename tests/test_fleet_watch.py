"""The fleet run's watch keeps a bounded window of truth frames (the launcher's memory
over a long day or a soak), and still judges on the recent ones."""

from __future__ import annotations

import threading
import tracemalloc

from cobot import wire
from launch import fleet_run
from launch.fleet_run import TRUTH_DROP_S, TRUTH_KEEP_EVERY_S, TRUTH_WINDOW_S, FleetWatch

IDS = tuple(f"b{i}" for i in range(12))


def _frame(tick: int, dt_s: float) -> wire.TruthFrame:
    n = len(IDS)
    x = tick * 1e-4
    return wire.TruthFrame(
        tick=tick,
        time_s=tick * dt_s,
        body_ids=IDS,
        position_m=tuple((x, float(i), 1.0) for i in range(n)),
        quat_wxyz=((1.0, 0.0, 0.0, 0.0),) * n,
        velocity_m_s=((0.0, 0.0, 0.0),) * n,
        omega_rad_s=((0.0, 0.0, 0.0),) * n,
    )


def _watch() -> FleetWatch:
    w = FleetWatch.__new__(FleetWatch)  # the truth callback alone: no session
    w.lock = threading.Lock()
    w._times, w._frames = [], []
    w.latest, w.tick, w.time_s = None, -1, 0.0
    w.min_sep = float("inf")
    w._robots = set()
    return w


def test_the_truth_window_is_bounded_and_recent_frames_are_judged():
    dt = TRUTH_KEEP_EVERY_S  # a frame per kept interval: every one is kept
    w = _watch()
    per_s = round(1.0 / TRUTH_KEEP_EVERY_S)
    bound = round((TRUTH_WINDOW_S + TRUTH_DROP_S) * per_s) + 2
    tracemalloc.start()
    try:
        peak_at = {}
        for tick in range(round(2.4 * TRUTH_WINDOW_S / dt)):
            w._on_truth("k", _frame(tick, dt))
            assert len(w._frames) <= bound
            if tick in (round(1.3 * TRUTH_WINDOW_S / dt), round(2.4 * TRUTH_WINDOW_S / dt) - 1):
                peak_at[tick] = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    now = w.time_s
    assert now - w._times[0] <= TRUTH_WINDOW_S + TRUTH_DROP_S + 1e-9
    assert now - w._times[0] >= TRUTH_WINDOW_S - 1e-9  # what judging needs is kept
    f = w._frame_at(now - 12.0)  # a telepresence's last 12 s, judged at its end
    assert f is not None and abs(f.time_s - (now - 12.0)) <= TRUTH_KEEP_EVERY_S + 1e-9
    assert len(w._frames_between(now - 12.0, now)) >= 12 * per_s
    # memory at 1.3 and 2.4 windows: the same to within the drop batch (not growing)
    a, b = sorted(peak_at.values())
    assert b <= a * (1 + 1.5 * TRUTH_DROP_S / TRUTH_WINDOW_S), peak_at
    assert fleet_run.TRUTH_WINDOW_S >= 60.0
