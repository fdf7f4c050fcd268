"""Rerun recording throughput: FleetRecorder (batched send_columns) vs one rr.log per sample.

A fleet of R robots at F Hz for S seconds of simulation time: every tick each
robot has a pose, six rotor commands, a position and an attitude error. Both
sides write the same entities to an .rrd file; the time includes closing the
file (everything on disk). The naive side is what a straightforward observer
does: ``set_time`` then ``rr.log`` per entity per sample (trails decimated as
the recorder's).

    .venv/bin/python benchmarks/recorder.py [--robots 20] [--rate-hz 100] [--seconds 10]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
import uuid
from collections import deque
from pathlib import Path

import numpy as np
import rerun as rr

from cobot.vehicle import space_cobot
from observer.recorder import FleetRecorder, RecorderParams, RerunSink, to_rerun_quat

BOX_MIN, BOX_MAX = (-4.0, -3.0, -1.0), (4.0, 3.0, 5.0)


def make_data(robots: int, ticks: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(ticks, robots, 4))
    return dict(
        pos=rng.uniform(BOX_MIN, BOX_MAX, size=(ticks, robots, 3)),
        quat=q / np.linalg.norm(q, axis=-1, keepdims=True),
        u=rng.uniform(-1, 1, size=(ticks, robots, 6)),
        pos_err=rng.normal(size=(ticks, robots, 3)),
        att_err=rng.normal(size=(ticks, robots, 3)),
    )


def run_batched(path: Path, data: dict, dt_s: float, params: RecorderParams) -> None:
    ticks, robots = data["u"].shape[:2]
    ids = [f"r{i}" for i in range(robots)]
    vehicle = space_cobot()
    rec = FleetRecorder(
        BOX_MIN,
        BOX_MAX,
        RerunSink.save(path),
        application_id="bench_recorder",
        params=params,
    )
    for r in ids:
        rec.add_body(r, "robot", vehicle)
    for k in range(ticks):
        t = k * dt_s
        rec.log_truth(t, ids, data["pos"][k], data["quat"][k])
        for j, r in enumerate(ids):
            rec.log_commands(t, r, data["u"][k, j])
            rec.log_errors(t, r, data["pos_err"][k, j], data["att_err"][k, j])
    rec.close()


def run_naive(path: Path, data: dict, dt_s: float) -> None:
    ticks, robots = data["u"].shape[:2]
    ids = [f"r{i}" for i in range(robots)]
    vehicle = space_cobot()
    basis = np.array([r.axis for r in vehicle.rotors]) * vehicle.rotors[0].k1_n * 0.15
    defaults = RecorderParams()  # the same trail as the recorder's
    trail_every = max(1, round(defaults.trail_period_s / dt_s))
    trails = {r: deque(maxlen=defaults.trail_points) for r in ids}
    rec = rr.RecordingStream("bench_recorder_naive", recording_id=str(uuid.uuid4()))
    rec.save(path)
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log(
        "world/module",
        rr.Boxes3D(
            centers=[np.add(BOX_MIN, BOX_MAX) / 2], half_sizes=[np.subtract(BOX_MAX, BOX_MIN) / 2]
        ),
        static=True,
    )
    for r in ids:
        rec.log(f"world/robots/{r}/envelope", rr.Cylinders3D(lengths=[0.28], radii=[0.21]))
        rec.log(
            f"world/robots/{r}/rotors",
            rr.Arrows3D.from_fields(origins=[p.position_m for p in vehicle.rotors]),
        )
    for k in range(ticks):
        rec.set_time("sim_time", duration=k * dt_s)
        for j, r in enumerate(ids):
            p = data["pos"][k, j]
            rec.log(
                f"world/robots/{r}",
                rr.Transform3D(
                    translation=p, quaternion=rr.Quaternion(xyzw=to_rerun_quat(data["quat"][k, j]))
                ),
            )
            rec.log(
                f"world/robots/{r}/rotors", rr.Arrows3D(vectors=data["u"][k, j, :, None] * basis)
            )
            rec.log(f"plots/{r}/pos_err_m", rr.Scalars(data["pos_err"][k, j]))
            rec.log(f"plots/{r}/att_err", rr.Scalars(data["att_err"][k, j]))
            rec.log(f"plots/{r}/rotor_u", rr.Scalars(data["u"][k, j]))
            if k % trail_every == 0:
                trails[r].append(p)
                rec.log(f"world/trails/{r}", rr.LineStrips3D([np.array(trails[r])]))
    rec.flush()
    rec.disconnect()


def timed(fn, *args) -> tuple[float, float]:
    """(wall s, CPU s of all this process's threads, incl. the SDK's encoder)."""
    w0, c0 = time.perf_counter(), time.process_time()
    fn(*args)
    return time.perf_counter() - w0, time.process_time() - c0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, default=20)
    ap.add_argument("--rate-hz", type=float, default=100.0)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=2, help="best of N, runs interleaved")
    a = ap.parse_args()
    dt = 1.0 / a.rate_hz
    ticks = int(round(a.seconds * a.rate_hz))
    data = make_data(a.robots, ticks)
    samples = ticks * a.robots  # one robot's pose + commands + errors at one tick
    print(f"{a.robots} robots x {a.rate_hz:g} Hz x {a.seconds:g} s sim = {samples} robot-samples")
    print("(each: a pose, 6 rotor commands, 3+3 errors; written to an .rrd file)")
    variants: list[tuple[str, object, tuple]] = [("naive rr.log per sample", run_naive, ())]
    for scene_s, plot_s in ((0.1, 0.1), (0.1, 0.5), (0.5, 0.5)):
        params = RecorderParams(batch_period_s=scene_s, plot_batch_period_s=plot_s)
        name = f"FleetRecorder {scene_s:g}/{plot_s:g} s" + (
            " (default)" if params == RecorderParams() else ""
        )
        variants.append((name, run_batched, (params,)))
    best: dict[str, tuple[float, float]] = {}
    sizes: dict[str, int] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(a.repeats):
            for i, (name, fn, extra) in enumerate(variants):
                path = Path(tmp, f"{i}_{rep}.rrd")
                wall, cpu = timed(fn, path, data, dt, *extra)
                old = best.get(name)
                best[name] = (min(wall, old[0]), min(cpu, old[1])) if old else (wall, cpu)
                sizes[name] = os.path.getsize(path)
    naive_wall = best[variants[0][0]][0]
    print(
        f"{'method':32s} {'wall s':>7s} {'CPU s':>7s} {'samples/s':>10s} {'RTF':>6s} "
        f"{'ratio':>6s} {'MB':>5s}"
    )
    for name, (wall, cpu) in best.items():
        print(
            f"{name:32s} {wall:7.3f} {cpu:7.3f} {samples / wall:10.0f} {a.seconds / wall:6.2f} "
            f"{naive_wall / wall:6.2f} {sizes[name] / 1e6:5.1f}"
        )
    print(
        "a/b s: scene batch a, plot batch b (simulated seconds). Best of "
        f"{a.repeats}. RTF = simulated s per wall s (>= 1 keeps up with real time); "
        "ratio = naive wall / this wall."
    )


if __name__ == "__main__":
    main()
