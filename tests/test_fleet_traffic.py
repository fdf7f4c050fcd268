"""fleet.traffic: the seeded [traffic] stream (pure), and its entries for the launcher."""

from __future__ import annotations

import math
import random
from collections import Counter
from dataclasses import replace
from pathlib import Path

import pytest

from cobot.scenario import load_scenario
from fleet import traffic
from fleet.manager import picture_from_scenario
from fleet.tasks import validate
from launch import traffic_feed

LONG_DAY = Path(__file__).resolve().parents[1] / "examples" / "long_day.toml"


@pytest.fixture(scope="module")
def day():  # type: ignore[no-untyped-def]
    return load_scenario(LONG_DAY)


def test_poisson_arrivals_have_the_rate() -> None:
    """36 000 expected arrivals: count and mean gap within 4 standard deviations."""
    t = traffic.arrival_times_s(3600.0, 0.0, 36000.0, random.Random(1))
    n = len(t)
    assert abs(n - 36000) < 4 * math.sqrt(36000)
    gaps = [b - a for a, b in zip([0.0, *t], t, strict=False)]
    mean = sum(gaps) / n
    assert abs(mean - 1.0) < 4 / math.sqrt(n)  # exponential: sd = mean
    assert all(g > 0 for g in gaps) and t[-1] <= 36000.0


def test_the_stream_is_seeded_and_follows_the_mix(day) -> None:  # type: ignore[no-untyped-def]
    spec = replace(day.traffic, rate_per_h=3600.0, end_s=day.traffic.start_s + 3600.0)
    world = traffic.world_of(day)
    a = traffic.task_stream(spec, world)
    assert a == traffic.task_stream(spec, world)
    assert a != traffic.task_stream(replace(spec, seed=spec.seed + 1), world)
    n = len(a)
    total = sum(k.weight for k in spec.kinds)
    counts = Counter(t.body.kind for t in a)
    for k in spec.kinds:
        p = k.weight / total
        assert abs(counts[k.kind] - n * p) < 4 * math.sqrt(n * p * (1 - p)), k.kind
    tele = [t.body for t in a if t.body.kind == "telepresence"]
    points = sum(b.target_m is not None for b in tele)
    share = spec.kind("telepresence").point_share
    assert abs(points - len(tele) * share) < 4 * math.sqrt(len(tele) * share * (1 - share))
    assert {b.target_id for b in tele if b.target_id} == {"astronaut1", "astronaut2"}
    holds = [t.body.duration_s for t in a if t.body.kind == "hold"]
    assert min(holds) >= 2.0 and max(holds) <= 6.0
    assert [t.request_id for t in a[:2]] == [f"traffic-{spec.seed}-0", f"traffic-{spec.seed}-1"]


def test_every_task_is_valid_and_clear_of_the_approaches(day) -> None:  # type: ignore[no-untyped-def]
    facts = picture_from_scenario(LONG_DAY).facts
    world = traffic.world_of(day)
    stream = traffic.stream_of(day)
    # two hours at 60 per hour: 120 expected
    assert abs(len(stream) - 120) < 4 * math.sqrt(120)
    assert all(day.traffic.start_s <= t.at_s <= day.traffic.end_s for t in stream)
    assert [t.at_s for t in stream] == sorted(t.at_s for t in stream)
    for t in stream:
        validate(t.body, facts)
        for p in (t.body.position_m, t.body.target_m, t.body.destination_m):
            if p is not None:
                assert not any(v.intrudes(p, world.envelope_m) for v in world.approaches)
                assert day.world.module.contains(p, world.envelope_m + day.traffic.margin_m)
        if t.body.kind == "transport":
            top = day.world.module.max_m[2] - world.envelope_m - 0.3 - 0.28 - 0.3
            assert t.body.destination_m[2] <= top + 1e-9


def test_entries_follow_the_scripted_tasks(day) -> None:  # type: ignore[no-untyped-def]
    es = traffic_feed.entries(day)
    assert [e.index for e in es] == list(range(len(day.tasks), len(day.tasks) + len(es)))
    assert len({e.submit_request_id for e in es}) == len(es)
    assert traffic_feed.all_entries(day)[len(day.tasks) :] == es
    busy = load_scenario(LONG_DAY.with_name("busy_day.toml"))
    assert traffic_feed.entries(busy) == ()


def test_a_module_full_of_approaches_is_an_error(day) -> None:  # type: ignore[no-untyped-def]
    world = traffic.world_of(day)
    with pytest.raises(ValueError, match="traffic.margin_m"):
        traffic.task_stream(replace(day.traffic, margin_m=10.0), world)


def test_the_launcher_checks_the_stream(day) -> None:  # type: ignore[no-untyped-def]
    from cobot.scenario import ScenarioError
    from launch.run import check_tasks

    check_tasks(day, LONG_DAY)
    bad = replace(
        day, traffic=replace(day.traffic, kinds=(replace(day.traffic.kinds[0], weight=1.0),))
    )
    check_tasks(bad, LONG_DAY)  # still valid: one kind only
    with pytest.raises(ScenarioError, match=r"traffic task traffic-11-\d+: standoff_m"):
        tele = replace(day.traffic.kind("telepresence"), standoff_m=1e3)
        check_tasks(replace(day, traffic=replace(day.traffic, kinds=(tele,))), LONG_DAY)
