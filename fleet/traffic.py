"""A seeded stream of fleet tasks from a scenario's ``[traffic]`` table (pure).

Arrivals are a Poisson process of ``rate_per_h``: gaps ``-ln(1 - u) 3600 / rate``
from ``start_s``, none after ``end_s``. Each task's kind is drawn by the mix's
weights and its fields as the busy day's tasks have them:

==============  ============================================================================
``goto``        a point inside the module (the robots' envelope and ``margin_m`` off the
                walls), clear of every dock's approach; with ``yaw``: a random heading
``hold``        ``duration_s`` uniform in the kind's range
``telepresence`` a crew member of ``targets`` or, with probability ``point_share``, a point
                (as for a goto); ``standoff_m``; ``duration_s`` uniform in the range
``transport``   a payload of ``payloads`` to a point low enough for the robot above it
==============  ============================================================================

Only ``random.Random(seed).random()`` is drawn (its sequence is fixed for a seed
across Python versions), so the stream is a function of the table alone. Each
task has the request id ``traffic-<seed>-<n>``: a resubmit (a restarted
launcher or manager) never makes two tasks.
"""

from __future__ import annotations

import math
import random
from collections.abc import Sequence
from dataclasses import dataclass

from cobot import wire
from cobot.scenario import ModuleBox, Scenario, TrafficKind, TrafficSpec, envelope_radius_m
from fleet.parking import ApproachVolume, approach_volumes, docks_of

Vec3 = tuple[float, float, float]
#: Draws for one point before giving up (a module all approaches).
MAX_POINT_DRAWS = 1000


@dataclass(frozen=True)
class TrafficTask:
    """One task of the stream: its number ``n`` (0-based), when it is submitted (sim
    s), its request id and its body."""

    n: int
    at_s: float
    request_id: str
    body: wire.FleetTaskBody


@dataclass(frozen=True)
class TrafficWorld:
    """What the stream needs of the scenario: the module, the dock approaches, the
    robots' envelope (the largest, m), the payloads' radii (m) and the robots' height."""

    module: ModuleBox
    approaches: tuple[ApproachVolume, ...]
    envelope_m: float
    payload_radius_m: dict[str, float]
    robot_height_m: float = 0.28


def world_of(scenario: Scenario) -> TrafficWorld:
    """The :class:`TrafficWorld` of a scenario."""
    vehicles = [r.vehicle for r in scenario.robots]
    env = max((envelope_radius_m(v) for v in vehicles), default=0.2524)
    height = max((v.height_m for v in vehicles), default=0.28)
    return TrafficWorld(
        scenario.world.module,
        approach_volumes(docks_of(scenario.docks)),
        env,
        {p.id: p.radius_m for p in scenario.payloads},
        height,
    )


def arrival_times_s(
    rate_per_h: float, start_s: float, end_s: float, rng: random.Random
) -> list[float]:
    """Poisson arrivals of ``rate_per_h`` in ``[start_s, end_s]`` (sim s)."""
    out: list[float] = []
    t = start_s
    while True:
        t += -math.log(1.0 - rng.random()) * 3600.0 / rate_per_h
        if t > end_s:
            return out
        out.append(t)


def _point(rng: random.Random, world: TrafficWorld, margin_m: float, top_m: float = 0.0) -> Vec3:
    """A uniform point of the module shrunk by the envelope and ``margin_m`` (and
    ``top_m`` more below the ceiling), clear of every approach."""
    inset = world.envelope_m + margin_m
    lo = [a + inset for a in world.module.min_m]
    hi = [b - inset for b in world.module.max_m]
    hi[2] -= top_m
    if any(b <= a for a, b in zip(lo, hi, strict=True)):
        raise ValueError(f"traffic.margin_m: {margin_m} leaves no room in the module")
    for _ in range(MAX_POINT_DRAWS):
        p = tuple(a + (b - a) * rng.random() for a, b in zip(lo, hi, strict=True))
        if not any(v.intrudes(p, world.envelope_m) for v in world.approaches):
            return p  # type: ignore[return-value]
    raise ValueError("traffic: no point of the module is clear of the dock approaches")


def _uniform(rng: random.Random, lo_hi: tuple[float, float]) -> float:
    lo, hi = lo_hi
    return lo + (hi - lo) * rng.random()


def _pick(rng: random.Random, items: Sequence[str]) -> str:
    return items[min(len(items) - 1, int(rng.random() * len(items)))]


def _body(
    k: TrafficKind, rng: random.Random, world: TrafficWorld, margin: float
) -> wire.FleetTaskBody:
    if k.kind == "goto":
        pos = _point(rng, world, margin)
        quat = None
        if k.yaw:
            yaw = 2.0 * math.pi * rng.random()
            quat = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        return wire.FleetTaskBody(
            kind="goto", position_m=pos, quat_wxyz=quat, max_speed_m_s=k.max_speed_m_s
        )
    if k.kind == "hold":
        return wire.FleetTaskBody(kind="hold", duration_s=_uniform(rng, k.duration_s))
    if k.kind == "telepresence":
        point = not k.targets or rng.random() < k.point_share
        target_m = _point(rng, world, margin) if point else None
        target_id = None if point else _pick(rng, k.targets)
        return wire.FleetTaskBody(
            kind="telepresence",
            target_m=target_m,
            target_id=target_id,
            standoff_m=k.standoff_m,
            duration_s=_uniform(rng, k.duration_s),
            max_speed_m_s=k.max_speed_m_s,
        )
    if k.kind == "transport":
        pid = _pick(rng, k.payloads)
        # the robot rides on top of the payload: keep its height and the payload's off
        top = world.robot_height_m + 2.0 * world.payload_radius_m.get(pid, 0.15)
        return wire.FleetTaskBody(
            kind="transport",
            payload_id=pid,
            destination_m=_point(rng, world, margin, top),
            max_speed_m_s=k.max_speed_m_s,
        )
    raise ValueError(f"traffic: kind {k.kind!r} has no generator")


def task_stream(spec: TrafficSpec, world: TrafficWorld) -> tuple[TrafficTask, ...]:
    """The tasks of ``spec`` in the order of their times (see the module docstring)."""
    rng = random.Random(spec.seed)
    times = arrival_times_s(spec.rate_per_h, spec.start_s, spec.end_s, rng)
    total = sum(k.weight for k in spec.kinds)
    out = []
    for n, t in enumerate(times):
        u = rng.random() * total
        acc = 0.0
        kind = spec.kinds[-1]
        for k in spec.kinds:
            acc += k.weight
            if u < acc:
                kind = k
                break
        body = _body(kind, rng, world, spec.margin_m)
        out.append(TrafficTask(n, t, f"traffic-{spec.seed}-{n}", body))
    return tuple(out)


def stream_of(scenario: Scenario) -> tuple[TrafficTask, ...]:
    """The scenario's ``[traffic]`` stream (empty without one)."""
    if scenario.traffic is None:
        return ()
    return task_stream(scenario.traffic, world_of(scenario))
