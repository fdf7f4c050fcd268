"""End to end: a heavy transport through the fleet manager with the real ``cobot sim``
(lockstep, no sensor noise) and two real ``cobot agent`` processes over Zenoh.

The 12 kg box needs two Space CoBots by the default rule (one reaches 0.088 m/s^2 <
0.15): the agents bid for the pair's parts, cobotB (the helper) stacks its bottom
port onto cobotA's top port, cobotA flies the stack onto the box's grip, carries it,
lets go, and cobotB undocks. The payload's pose on the simulator's ground truth at
the moment it is let go is its destination.
"""

from __future__ import annotations

import uuid

import numpy as np
import pytest
from cobot_procs import Proc, cobot_argv, wait_until

from cobot import net, wire
from fleet.client import FleetClient

pytestmark = pytest.mark.timeout(300)

SCENARIO = """
name = "fleet-heavy"
seed = 1
[world]
noise = "none"
[[payloads]]
id = "box1"
mass_kg = 12.0
radius_m = 0.15
position_m = [0.0, 0.0, 0.5]
[[robots]]
id = "cobotA"
position_m = [-1.5, 0.0, 1.5]
[[robots]]
id = "cobotB"
position_m = [1.5, 0.0, 1.5]
"""
DESTINATION = (0.0, 1.2, 1.7)


class Truth:
    """The newest ground-truth frames, by tick."""

    def __init__(self, session, keys: wire.Keys) -> None:
        self.frames: dict[int, wire.TruthFrame] = {}
        self.drops = net.DropCounter()
        self.sub = session.declare_subscriber(
            keys.truth_frame(),
            net.guarded(
                lambda k, m: self.frames.__setitem__(m.tick, m), wire.TruthFrame, self.drops
            ),
        )

    def position(self, tick: int, body_id: str) -> np.ndarray:
        f = self.frames[tick]
        return np.array(f.position_m[f.body_ids.index(body_id)])


class Events:
    def __init__(self, session, keys: wire.Keys) -> None:
        self.items: list[wire.Event] = []
        self.drops = net.DropCounter()
        self.sub = session.declare_subscriber(
            keys.events(), net.guarded(lambda k, m: self.items.append(m), wire.Event, self.drops)
        )

    def pairs(self, kind: str) -> list[frozenset]:
        return [frozenset(e.bodies) for e in list(self.items) if e.kind == kind]


def test_e2e_two_real_agents_stack_and_carry_a_heavy_box_for_the_fleet(
    router, session, tmp_path, no_orphans
):
    root = "h" + uuid.uuid4().hex[:12]
    keys = wire.Keys(root)
    scn = tmp_path / "heavy.toml"
    scn.write_text(SCENARIO)
    net_args = ("--connect", router, "--key-root", root)
    truth, events = Truth(session, keys), Events(session, keys)
    procs = [
        Proc(
            cobot_argv(
                "sim",
                "--world",
                str(scn),
                *net_args,
                "--duration",
                "400",
                "--step-timeout-ms",
                "10000",
            ),
            "cobot sim: ready",
        )
    ]
    try:
        for rid in ("cobotA", "cobotB"):
            procs.append(
                Proc(
                    cobot_argv("agent", "--id", rid, *net_args, "--neighbour-wait-ms", "5000"),
                    f"cobot agent {rid}: ready",
                )
            )
        procs.append(
            Proc(
                cobot_argv("fleet", "--world", str(scn), "--db", str(tmp_path / "f.db"), *net_args),
                "cobot fleet: ready",
            )
        )
        fc = FleetClient(session, keys)
        assert fc.wait_ready(10.0)
        assert wait_until(
            lambda: all(r.available for r in fc.robots() if r.robot_id in ("cobotA", "cobotB")),
            30.0,
        ), fc.robots()
        tid = fc.submit({"kind": "transport", "payload_id": "box1", "destination_m": DESTINATION})
        t = fc.wait(tid, timeout_s=240)
        assert (t.state, t.robot_id, t.attempts) == ("done", "cobotA", 1), t
        why = t.history[1].reason
        assert why.startswith("pair cobotA (leads) + cobotB: bid "), why
        assert "needs two: box1 12 kg: one robot reaches 0.088 m/s^2 < 0.15" in why
        # B on A's top, the stack onto the box; the box let go, B off A
        assert events.pairs("coupled") == [
            frozenset({"cobotA", "cobotB"}),
            frozenset({"cobotA", "box1"}),
        ]
        assert events.pairs("uncoupled") == [
            frozenset({"cobotA", "box1"}),
            frozenset({"cobotA", "cobotB"}),
        ]
        # where the box was when cobotA let go of it (after, the push moves it on)
        let_go = next(e for e in events.items if e.kind == "uncoupled")
        assert wait_until(lambda: let_go.tick in truth.frames, 10.0)
        err = np.linalg.norm(truth.position(let_go.tick, "box1") - DESTINATION)
        # the carry goal's position tolerance (the agent's default 0.05 m) and its
        # attitude tolerance on the 0.29 m lever from cobotA to the box's centre
        assert err < 0.10, err
    finally:
        for p in reversed(procs):
            if p.proc.poll() is None:
                p.stop()
        for x in (truth, events):
            x.sub.undeclare()
    assert truth.drops.total == 0 and events.drops.total == 0
