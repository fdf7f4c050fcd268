"""Cost of validation: ``cobot.wire.decode`` against bare ``msgpack.unpackb``.

For the hot messages (one robot's Sensors and Motors at every tick; the
observer's TruthFrame of 100 bodies) this times, on the same payloads in the
same run, the validated decode (unpack, type and schema check, every field's
type, shape, finiteness and range, unit quaternions, the frozen msgspec
Struct) and a bare unpack that checks nothing. It prints microseconds per
message of both and the ratio. Encoding is timed against ``msgpack.packb`` of
the same map. The timings are interleaved (one batch of each in turn, best
batch kept), so a machine loaded by others slows both sides alike; the load
average is printed with them.

    .venv/bin/python benchmarks/wire.py [--repeats 200]
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

import msgpack
import numpy as np

from cobot import wire


def best_us(fns: list[Callable[[], object]], n: int, repeats: int) -> list[float]:
    """Best of ``repeats`` interleaved batches of ``n`` calls of each, in us per call."""
    best = [float("inf")] * len(fns)
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            t = time.perf_counter()
            for _ in range(n):
                fn()
            best[i] = min(best[i], (time.perf_counter() - t) / n)
    return [b * 1e6 for b in best]


def samples() -> dict[str, wire.Message]:
    rng = np.random.default_rng(0)
    q = rng.normal(size=(100, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return {
        "sensors": wire.Sensors(
            robot_id="r12",
            tick=123456,
            time_s=246.912,
            position_m=rng.normal(size=3),
            velocity_m_s=rng.normal(size=3),
            quat_wxyz=q[0],
            omega_rad_s=rng.normal(size=3),
            battery_soc=0.73,
        ),
        "motors": wire.Motors(robot_id="r12", tick=123456, commands=rng.uniform(-1, 1, 6)),
        "truth_frame(100)": wire.TruthFrame(
            tick=123456,
            time_s=246.912,
            body_ids=[f"r{i}" for i in range(100)],
            position_m=rng.normal(size=(100, 3)),
            quat_wxyz=q,
            velocity_m_s=rng.normal(size=(100, 3)),
            omega_rad_s=rng.normal(size=(100, 3)),
        ),
    }


def row(name: str, msg: wire.Message, repeats: int) -> str:
    data = wire.encode(msg)
    kind = type(msg)
    as_map = msgpack.unpackb(data)
    # short batches, many of them: under load some batch runs unpreempted
    n = 10 if "frame" in name else 300
    dec, raw, enc, pack = best_us(
        [
            lambda: wire.decode(kind, data),
            lambda: msgpack.unpackb(data),
            lambda: wire.encode(msg),
            lambda: msgpack.packb(as_map),
        ],
        n,
        repeats,
    )
    return (
        f"{name:18} {len(data):6d} {dec:10.1f} {raw:11.1f} {dec / raw:6.1f}"
        f" {enc:10.1f} {pack:9.1f} {enc / pack:6.1f}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=200)
    args = ap.parse_args()
    print("load average (1, 5, 15 min): " + ", ".join(f"{x:.1f}" for x in os.getloadavg()))
    print(
        f"{'message':18} {'bytes':>6} {'decode us':>10} {'unpackb us':>11} {'ratio':>6}"
        f" {'encode us':>10} {'packb us':>9} {'ratio':>6}"
    )
    for name, msg in samples().items():
        print(row(name, msg, args.repeats))


if __name__ == "__main__":
    main()
