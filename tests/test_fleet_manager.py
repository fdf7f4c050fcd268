"""The fleet manager as a real process over real Zenoh (loopback router), with the
Python client, the ``cobot task`` CLI and stand-in robots (tests/fleet_robots.py:
real Zenoh peers answering bids with robot_agent.bidding)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
import uuid

import msgpack
import numpy as np
import pytest
from cobot_procs import REPO, Proc, child_env, cobot_argv, wait_until
from fleet_scenarios import fleet_scenario

from cobot import net, so3, wire
from fleet import plan
from fleet.client import FleetClient, FleetError, TaskNotFound, TaskRejected

SCENARIO = (
    fleet_scenario("fleet-test")
    + """[[payloads]]
id = "anvil"
mass_kg = 40.0
radius_m = 0.15
position_m = [-1.0, -1.5, 1.0]
"""
)
#: The payloads as the stand-in simulator (tests/fleet_robots.py --world) has them.
PAYLOADS = ("--payload", "box1:1,1.5,1:2", "--payload", "crate:1,-1.5,1:12")


@pytest.fixture
def fleet(router, session, tmp_path, no_orphans):
    """A helper to start the manager and stand-in robots under a fresh key root."""
    root = "t" + uuid.uuid4().hex[:12]
    scn = tmp_path / "scenario.toml"
    scn.write_text(SCENARIO)
    procs: list[Proc] = []

    class Fleet:
        keys = wire.Keys(root)
        client = FleetClient(session, wire.Keys(root))
        db = tmp_path / "fleet.db"

        def manager(self, *extra: str) -> Proc:
            p = Proc(
                cobot_argv(
                    "fleet",
                    "--world",
                    str(scn),
                    "--db",
                    str(self.db),
                    "--connect",
                    router,
                    "--key-root",
                    root,
                    "--reconcile-grace-s",
                    "0.5",
                    "--bid-timeout-s",
                    "1",
                    *extra,
                ),
                "cobot fleet: ready",
            )
            procs.append(p)
            # its token comes after its queryable: from then on queries are answered
            assert self.client.wait_ready(10.0)
            return p

        def robots(
            self, *specs: str, speed: float = 2.0, rate: float = 5.0, extra=(), world=False
        ) -> Proc:
            """Stand-in robots; with ``world`` the process is the simulator too."""
            if world:
                extra = ("--world", *PAYLOADS, *extra)
            argv = [
                sys.executable,
                "tests/fleet_robots.py",
                "--connect",
                router,
                "--key-root",
                root,
                "--speed",
                str(speed),
                "--rate",
                str(rate),
                *extra,
            ]
            for s in specs:
                argv += ["--robot", s]
            p = Proc(argv, "ready")
            procs.append(p)
            return p

        def cli(self, *args: str) -> subprocess.CompletedProcess:
            return subprocess.run(
                cobot_argv("task", *args, "--connect", router, "--key-root", root),
                cwd=REPO,
                env=child_env(),
                capture_output=True,
                text=True,
                timeout=30,
            )

        def present(self, *ids: str) -> None:
            def ok():
                rs = {r.robot_id: r for r in self.client.robots()}
                return all(i in rs and rs[i].available for i in ids)

            assert wait_until(ok, 15.0), self.client.robots()

    yield Fleet()
    for p in reversed(procs):
        if p.proc.poll() is None:
            p.stop()


def lines(p: Proc) -> list[str]:
    """Every line a process printed so far."""
    while p.next_line(0.0):
        pass
    return p.seen


def ops(p: Proc) -> list[list[str]]:
    """Requests a stand-in robot process printed so far: [robot, op, task, pose?]."""
    lines(p)
    return [ln.split()[:1] + ln.split()[2:] for ln in p.seen if " op " in ln]


def states(t: wire.FleetTask) -> list[str]:
    return [h.state for h in t.history]


GOTO = {"kind": "goto", "position_m": [2.5, 0.0, 1.0]}


def test_submit_get_list_cancel_watch_round_trip(fleet):
    m = fleet.manager()
    fc = fleet.client
    with fc.watch() as events:
        t1 = fc.submit(GOTO)
        t2 = fc.submit({"kind": "hold", "duration_s": 5.0, "robot_id": "r3"})
        assert (t1, t2) == ("t-000001", "t-000002")
        task = fc.get(t1)
        assert task.state == "queued" and states(task) == ["queued"] and task.robot_id is None
        assert task.body.position_m == (2.5, 0.0, 1.0) and task.created_s > 0
        assert [t.task_id for t in fc.list()] == [t1, t2]
        assert [t.task_id for t in fc.list(kind="hold")] == [t2]
        assert [t.task_id for t in fc.list(state=["queued"], robot=None)] == [t1, t2]
        c = fc.cancel(t1, "changed my mind")
        assert c.state == "cancelled" and c.reason == "changed my mind" and c.ended_s
        with pytest.raises(FleetError, match="t-000001 is cancelled already"):
            fc.cancel(t1)
        with pytest.raises(TaskNotFound, match="unknown task 't-999999'"):
            fc.get("t-999999")
        assert [t.task_id for t in fc.list(state="cancelled")] == [t1]
        seen = [next(events) for _ in range(3)]
    assert [(e.task_id, e.state, e.previous) for e in seen] == [
        (t1, "queued", None),
        (t2, "queued", None),
        (t1, "cancelled", "queued"),
    ]
    assert seen[0].seq < seen[1].seq < seen[2].seq
    # the command line: the same over Zenoh queries
    out = fleet.cli("list", "--json-out")
    assert out.returncode == 0, out.stderr
    assert [(t["task_id"], t["state"]) for t in json.loads(out.stdout)] == [
        (t1, "cancelled"),
        (t2, "queued"),
    ]
    got = fleet.cli("get", t2)
    assert got.returncode == 0 and "submitted" in got.stdout and "hold" in got.stdout
    bad = fleet.cli("submit", "hold", "--duration", "-1")
    assert bad.returncode == 1 and "duration_s: -1 is negative" in bad.stderr
    assert m.stop() == 0
    assert m.stats()["submitted"] == 2 and m.stats()["rejected"] == 1


def test_repeated_submit_with_one_request_id_makes_one_task(fleet):
    fleet.manager()
    fc = fleet.client
    ids = {fc.submit(GOTO, request_id="op-42") for _ in range(5)}
    assert ids == {"t-000001"}
    with pytest.raises(TaskRejected) as info:
        fc.submit({"kind": "hold"}, request_id="op-42")
    assert "request_id: 'op-42' was used for task t-000001" in str(info.value)
    out = fleet.cli("submit", "goto", "--position", "2.5,0,1", "--request-id", "op-42")
    assert out.returncode == 0 and out.stdout.strip() == "t-000001"
    assert len(fc.list()) == 1


def test_invalid_tasks_are_rejected_naming_the_field_and_nothing_is_stored(fleet, session):
    fleet.manager()
    fc = fleet.client
    cases = [
        ({"kind": "fly"}, "kind: 'fly' is not one of"),
        ({"kind": "hold", "duration_s": -2.0}, "duration_s: -2 is negative"),
        ({"kind": "goto", "position_m": [9.0, 0.0, 1.0]}, "position_m: (9, 0, 1) is outside"),
        ({"kind": "telepresence", "target_id": "ghost", "duration_s": 5}, "target_id: unknown"),
        ({"kind": "transport", "payload_id": "ghost", "destination_m": [0, 0, 1]}, "payload_id"),
        ({"kind": "goto", "position_m": [0, 0, 1], "robot_id": "r9"}, "robot_id: unknown robot"),
        (
            {"kind": "transport", "payload_id": "anvil", "destination_m": [0, 0, 1]},
            "payload_id: anvil 40 kg: one robot reaches 0.029 m/s^2 < 0.15",
        ),
    ]
    for task, field in cases:
        with pytest.raises(TaskRejected) as info:
            fc.submit(task)
        assert any(e.startswith(field) for e in info.value.errors), (field, info.value.errors)
    # several bad fields at once: each is named
    with pytest.raises(TaskRejected) as info:
        fc.submit({"kind": "telepresence", "target_m": [0, 0, 9], "duration_s": -1, "dock_id": "d"})
    assert [e.split(":")[0] for e in info.value.errors] == ["dock_id", "target_m", "duration_s"]
    # a wrong type sent raw (another client's bytes): refused by the wire, field named
    raw = msgpack.packb(
        {"type": "fleet_submit", "schema": 1, "task": {"kind": "hold", "duration_s": "ten"}}
    )
    replies = list(session.get(fleet.keys.fleet_submit(), payload=raw, timeout=5.0))
    err = wire.decode(wire.ErrorReply, replies[0].err.payload.to_bytes())
    assert "fleet_submit.task.duration_s: expected a number, got str" in err.reason
    assert fc.list() == []


def test_the_assignment_keeps_what_the_winning_bid_said_of_itself(fleet):
    """A bid's own reason (a stack leader's names its stack; here a robot that does
    not know its charge) goes into the assignment's history."""
    fleet.manager()
    fleet.robots("r1:0,0,1:none")
    fleet.present("r1")
    fc = fleet.client
    t = fc.wait(fc.submit(GOTO), timeout_s=30)
    assert (t.state, t.robot_id) == ("done", "r1")
    why = t.history[1].reason
    assert why.startswith("bid ") and why.split(" s", 1)[1].startswith(
        " [battery unknown: bid on time only]"
    ), why


def test_auction_lowest_bid_wins_and_tasks_run_through_their_primitives(fleet):
    fleet.manager()
    bots = fleet.robots("r1:0,0,1", "r2:2,0,1")
    fleet.present("r1", "r2")
    fc = fleet.client
    # r2 is 0.5 m away, r1 2.5 m: r2 wins
    t = fc.wait(fc.submit(GOTO), timeout_s=30)
    assert (t.state, t.robot_id, t.attempts) == ("done", "r2", 1)
    assert states(t) == ["queued", "assigned", "active", "done"]
    assert t.history[1].reason.startswith("bid ") and "also r1" in t.history[1].reason
    assert "r3: not present" in t.history[1].reason
    assert t.created_s <= t.assigned_s <= t.started_s <= t.ended_s
    # a task naming its robot goes to it
    named = fc.wait(fc.submit({**GOTO, "robot_id": "r1"}), timeout_s=30)
    assert (named.state, named.robot_id) == ("done", "r1")
    # telepresence: goto the standoff facing the target with the screen axis, hold
    target = np.array([1.0, 2.0, 1.0])
    tp = fc.wait(
        fc.submit(
            {
                "kind": "telepresence",
                "target_m": target.tolist(),
                "standoff_m": 1.2,
                "duration_s": 2.0,
            }
        ),
        timeout_s=30,
    )
    assert tp.state == "done", tp
    mine = [o for o in ops(bots) if len(o) > 2 and o[2] == tp.task_id]
    assert [o[1] for o in mine] == ["bid", "bid", "assign", "goto", "hold"]
    pose = np.array([float(x) for x in mine[3][3].split(",")])
    pos, quat = pose[:3], pose[3:]
    assert np.linalg.norm(target - pos) == pytest.approx(1.2, abs=1e-5)  # printed to 1e-6
    screen = so3.quat_to_rot(quat) @ np.array([1.0, 0.0, 0.0])  # space_cobot's screen axis
    assert np.allclose(screen, (target - pos) / 1.2, atol=1e-6)
    # hold for a duration of the robot's time
    h = fc.wait(fc.submit({"kind": "hold", "duration_s": 1.0, "robot_id": "r2"}), timeout_s=30)
    assert h.state == "done" and [o[1] for o in ops(bots) if o[2:3] == [h.task_id]] == [
        "bid",
        "assign",
        "hold",
    ]


def test_battery_too_low_declines_and_an_in_flight_cancel_reaches_the_robot(fleet):
    fleet.manager()
    # r1 is nearest but at 35 %: an hour of telepresence needs ~25 % + 15 % in reserve
    bots = fleet.robots("r1:0,0,1:0.35", "r2:2,0,1:0.95", speed=0.5, rate=1.0)
    fleet.present("r1", "r2")
    fc = fleet.client
    tid = fc.submit({"kind": "telepresence", "target_m": [0.0, 1.0, 1.0], "duration_s": 3600.0})
    t = fc.wait(tid, states=("active",), timeout_s=30)
    assert t.robot_id == "r2"
    assert "r1: declined: battery: soc 0.350 cannot cover" in t.history[1].reason
    c = fc.cancel(tid, "crew left")
    assert c.state == "cancelled"
    assert wait_until(lambda: ["r2", "cancel", tid] in [o[:3] for o in ops(bots)], 10.0)
    assert not any(o[0] == "r1" and o[1] != "bid" for o in ops(bots))


def test_a_robot_that_vanishes_has_its_task_requeued_and_done_by_another(fleet):
    fleet.manager()
    slow = fleet.robots("r2:2,0,1", speed=0.1, rate=1.0)  # nearest: wins, then dies
    fast = fleet.robots("r1:0,0,1", speed=5.0, rate=5.0)
    fleet.present("r1", "r2")
    fc = fleet.client
    tid = fc.submit({"kind": "goto", "position_m": [3.0, 0.0, 1.0]})
    t = fc.wait(tid, states=("active",), timeout_s=30)
    assert t.robot_id == "r2"
    assert slow.stop(signal.SIGKILL) == -signal.SIGKILL
    t = fc.wait(tid, timeout_s=30)
    assert (t.state, t.robot_id, t.attempts) == ("done", "r1", 2)
    assert states(t) == ["queued", "assigned", "active", "queued", "assigned", "active", "done"]
    assert t.history[3].reason == "robot r2 vanished (liveliness token gone)"
    # it bid (and lost) first, then won the re-auction
    assert [o[1] for o in ops(fast) if o[2:3] == [tid]] == ["bid", "bid", "assign", "goto"]


def test_manager_sigkilled_and_restarted_restores_every_task_without_duplicates(fleet):
    m = fleet.manager()
    bots = fleet.robots("r1:0,0,1", "r2:2,0,1", speed=0.2, rate=1.0)
    fleet.present("r1", "r2")
    fc = fleet.client
    quick = fc.submit({"kind": "hold", "robot_id": "r1"}, request_id="q")
    fc.wait(quick, timeout_s=30)
    long_ = fc.submit({"kind": "goto", "position_m": [3.0, 0.0, 1.0]}, request_id="long")
    waiting = fc.submit({"kind": "hold", "robot_id": "r3"}, request_id="w")  # r3 never comes
    fc.wait(long_, states=("active",), timeout_s=30)
    before = {t.task_id: fc.get(t.task_id) for t in fc.list()}
    assert m.stop(signal.SIGKILL) == -signal.SIGKILL
    assert wait_until(lambda: not fc.wait_ready(0.2), 10.0)  # the router saw it go
    m2 = fleet.manager("--reconcile-grace-s", "1.5")
    after = {t.task_id: fc.get(t.task_id) for t in fc.list()}
    assert set(after) == set(before) == {quick, long_, waiting}
    for tid, t in before.items():  # restored as they were (the long one is still active)
        a = after[tid]
        assert (a.state, a.robot_id, a.history, a.attempts, a.created_s, a.request_id) == (
            t.state,
            t.robot_id,
            t.history,
            t.attempts,
            t.created_s,
            t.request_id,
        )
    # retried submits after the restart: the same tasks
    assert [
        fc.submit(b, request_id=r)
        for r, b in [
            ("q", {"kind": "hold", "robot_id": "r1"}),
            ("long", {"kind": "goto", "position_m": [3.0, 0.0, 1.0]}),
            ("w", {"kind": "hold", "robot_id": "r3"}),
        ]
    ] == [quick, long_, waiting]
    done = fc.wait(long_, timeout_s=60)
    # carried on with the robot that was flying it: one assignment, one goto sent
    assert (done.state, done.attempts) == ("done", 1)
    assert states(done) == ["queued", "assigned", "active", "done"]
    assert [o[1] for o in ops(bots) if o[2:3] == [long_]].count("goto") == 1
    assert fc.get(waiting).state == "queued" and len(fc.list()) == 3
    assert m2.stop() == 0 and m2.stats()["resumed"] == 1


DOCK = """
[[docks]]
id = "d1"
port_position_m = [3.0, 0.0, -0.85]
port_axis = [0.0, 0.0, 1.0]
"""


def test_a_low_robot_is_sent_to_charge_at_a_reserved_dock_and_released(fleet, router, tmp_path):
    scn = tmp_path / "scenario.toml"  # the file the fixture's manager reads
    scn.write_text(SCENARIO + DOCK)
    station = Proc(
        cobot_argv(
            "dock",
            "--id",
            "d1",
            "--world",
            str(scn),
            "--connect",
            router,
            "--key-root",
            fleet.keys.root,
        ),
        "ready",
    )
    try:
        fleet.manager("--charge-below", "0.3", "--charge-to", "0.6")
        bots = fleet.robots("r1:0,0,1:0.25")  # charges at 0.05/s of its time, 5x wall
        fc = fleet.client

        def charge_task():
            ts = fc.list(kind="dock")
            return ts[0] if ts else None

        t = wait_until(charge_task, 20.0)
        assert t and t.source == "battery" and t.body.robot_id == "r1"
        assert t.body.charge_to_soc == 0.6 and t.body.dock_id == "nearest"
        done = fc.wait(t.task_id, timeout_s=60)
        assert done.state == "done", done
        assert [o[1] for o in ops(bots) if o[2:3] == [t.task_id]] == [
            "bid",
            "assign",
            "dock",
            "undock",
        ]
        rs = {r.robot_id: r for r in fc.robots()}
        assert rs["r1"].battery_soc >= 0.6 and rs["r1"].available
        assert len(fc.list(kind="dock")) == 1  # charged: no second charge task
    finally:
        assert station.stop() == 0
    assert "d1 reserve by r1: ok" in station.stderr
    assert "d1 release by r1: ok" in station.stderr


# ---------------------------------------------------------------------------
# Transport: heavy payloads (two robots), loss with the payload in hand, restart
# ---------------------------------------------------------------------------


def describe(session, keys) -> wire.WorldReply:
    """The stand-in simulator's world."""
    return net.request(session, keys.world(), wire.WorldRequest(op="describe"), wire.WorldReply, 5)


def where(session, keys, body_id: str) -> np.ndarray:
    return np.array(
        next(b for b in describe(session, keys).bodies if b.body_id == body_id).position_m
    )


def links(session, keys) -> set[frozenset]:
    return {frozenset((x.body_a, x.body_b)) for x in describe(session, keys).links}


def vanish(session, keys, robot_id: str) -> None:
    """The stand-in robot goes like a SIGKILLed agent (its body stays in the world)."""
    session.put(f"{keys.root}/test/vanish", robot_id.encode())


def mine(p: Proc, task_id: str) -> list[tuple[str, str, str]]:
    """(robot, op, target or '') of every request for ``task_id``, in order."""
    return [
        (o[0], o[1], o[3] if len(o) > 3 and o[1] != "goto" else "")
        for o in ops(p)
        if o[2:3] == [task_id]
    ]


def wait_carried(session, fleet, task_id: str, payload_id: str) -> None:
    """Until the payload is on its way: mid-carry (the task's step is named "carry"
    before its goal is sent, so the step alone does not say the robot flies it)."""
    start = where(session, fleet.keys, payload_id)
    assert wait_until(
        lambda: np.linalg.norm(where(session, fleet.keys, payload_id) - start) > 0.3, 30.0
    ), fleet.client.get(task_id)
    assert fleet.client.get(task_id).step.startswith("carry"), fleet.client.get(task_id)


HEAVY = {"kind": "transport", "payload_id": "crate", "destination_m": [-1.0, 1.0, 2.0]}


def test_a_heavy_payload_gets_two_robots_that_stack_carry_it_and_separate(fleet, session):
    fleet.manager()
    bots = fleet.robots("r1:0,0,1", "r2:2,0,1", "r3:-2.5,0,1", world=True)
    fleet.present("r1", "r2", "r3")
    fc = fleet.client
    tid = fc.submit(HEAVY)
    t = fc.wait(tid, states=("active",), timeout_s=30)
    # both robots fly it: the roster shows both busy with it
    rs = {r.robot_id: r for r in fc.robots()}
    assert (rs["r1"].task_id, rs["r2"].task_id, rs["r3"].task_id) == (tid, tid, None)
    assert not rs["r2"].available and "busy with " + tid in rs["r2"].why
    t = fc.wait(tid, timeout_s=60)
    assert (t.state, t.robot_id, t.attempts) == ("done", "r1", 1), t
    assert states(t) == ["queued", "assigned", "active", "done"]
    why = t.history[1].reason
    # the pair with the earliest joint finish; r3 is 2.5 m from r1, r2 2 m: r1 + r2
    assert why.startswith("pair r1 (leads) + r2: bid "), why
    assert "also r1+r3" in why and "r2+r3" in why
    assert "needs two: crate 12 kg: one robot reaches 0.088 m/s^2 < 0.15" in why
    assert "two stacked 0.185" in why
    # helper onto the leader's top, the stack onto the grip, carry, release, separate
    assert [m for m in mine(bots, tid) if m[1] not in ("bid", "assign")] == [
        ("r1", "hold", ""),
        ("r2", "dock", "r1"),
        ("r1", "dock", "crate"),
        ("r1", "goto", ""),
        ("r1", "undock", "crate"),
        ("r2", "undock", "r1"),
    ]
    assert sorted(m[0] for m in mine(bots, tid) if m[1] == "assign") == ["r1", "r2"]
    # every robot bid for each pair it is in (leader's part, helper's part)
    assert sorted(m[0] for m in mine(bots, tid) if m[1] == "bid") == [
        "r1",
        "r1",
        "r2",
        "r2",
        "r3",
        "r3",
    ]
    # the payload sits at its destination (the stand-in moves bodies exactly), all apart
    assert np.allclose(where(session, fleet.keys, "crate"), HEAVY["destination_m"], atol=1e-4)
    assert links(session, fleet.keys) == set()


def test_a_heavy_transport_whose_leader_vanishes_mid_carry_is_freed_and_redone(fleet, session):
    m = fleet.manager()
    bots = fleet.robots("r1:0,0,1", "r2:2,0,1", "r3:-2.5,0,1", world=True, speed=1.0, rate=2.0)
    fleet.present("r1", "r2", "r3")
    fc = fleet.client
    tid = fc.submit({**HEAVY, "destination_m": [-2.0, 2.0, 3.0]})
    wait_carried(session, fleet, tid, "crate")
    held = where(session, fleet.keys, "crate")
    vanish(session, fleet.keys, "r1")  # the leader, welded to the crate and to r2
    t = fc.wait(tid, timeout_s=60)
    assert (t.state, t.robot_id, t.attempts) == ("done", "r2", 2), t
    assert states(t) == ["queued", "assigned", "active", "queued", "assigned", "active", "done"]
    assert t.history[3].reason.startswith(
        "robot r1 vanished (liveliness token gone); crate is coupled to r1"
    )
    # re-planned from where things are: the crate freed from the dead leader, the helper too
    again = t.history[4].reason
    assert again.startswith(
        "re-planned from where things are: uncoupled crate from r1 (r1 gone); "
        "uncoupled r1 from r2 (r1 gone); pair r2 (leads) + r3: bid"
    ), again
    assert [ln for ln in lines(bots) if ln.startswith("world uncouple")] == [
        "world uncouple crate r1 by fleet",
        "world uncouple r1 r2 by fleet",
    ]
    second = mine(bots, tid)
    second = second[max(i for i, x in enumerate(second) if x == ("r1", "goto", "")) + 1 :]
    assert [x for x in second if x[1] not in ("bid", "assign", "cancel")] == [
        ("r2", "hold", ""),
        ("r3", "dock", "r2"),
        ("r2", "dock", "crate"),  # where it is now: where the dead leader left it
        ("r2", "goto", ""),
        ("r2", "undock", "crate"),
        ("r3", "undock", "r2"),
    ]
    assert ("r2", "cancel", "") in second  # told to drop the first attempt's goal
    assert np.allclose(where(session, fleet.keys, "crate"), (-2.0, 2.0, 3.0), atol=1e-4)
    assert np.linalg.norm(held - (-2.0, 2.0, 3.0)) > 0.5  # it was not there yet
    assert links(session, fleet.keys) == set()
    assert m.stop() == 0 and m.stats()["uncoupled"] == 2 and m.stats()["pairs"] == 2


def test_a_light_transport_whose_robot_vanishes_holding_the_payload_is_freed_first(fleet, session):
    fleet.manager()
    bots = fleet.robots("r1:0,0,1", "r2:1,1,1", world=True, speed=1.0, rate=2.0)
    fleet.present("r1", "r2")
    fc = fleet.client
    dest = [-2.0, -1.0, 3.0]
    tid = fc.submit({"kind": "transport", "payload_id": "box1", "destination_m": dest})
    wait_carried(session, fleet, tid, "box1")
    assert fc.get(tid).robot_id == "r2"  # nearest
    vanish(session, fleet.keys, "r2")
    t = fc.wait(tid, timeout_s=60)
    assert (t.state, t.robot_id, t.attempts) == ("done", "r1", 2), t
    assert t.history[3].reason.startswith(
        "robot r2 vanished (liveliness token gone); box1 is coupled to r2"
    )
    assert t.history[4].reason.startswith(
        "re-planned from where things are: uncoupled box1 from r2 (r2 gone); bid "
    )
    assert [ln for ln in lines(bots) if ln.startswith("world uncouple")] == [
        "world uncouple box1 r2 by fleet"
    ]
    assert [x for x in mine(bots, tid) if x[0] == "r1" and x[1] not in ("bid", "assign")] == [
        ("r1", "dock", "box1"),
        ("r1", "goto", ""),
        ("r1", "undock", "box1"),
    ]
    assert np.allclose(where(session, fleet.keys, "box1"), dest, atol=1e-4)


def test_a_carry_waits_for_a_fresh_pose_when_the_simulator_answers_late(fleet, session):
    """The carry goal comes from where the robot coupled to the payload: while the
    simulator does not describe the world (a loaded machine), the fleet waits and asks
    again rather than plan from the pose it had before the dock (the box would end
    up off by the robot's approach, here 1.5 m)."""
    fleet.manager()
    bots = fleet.robots("r1:1,0,1", world=True, extra=("--stall-describe-s", "2.5"))
    fleet.present("r1")
    dest = [-1.0, -1.0, 2.0]
    tid = fleet.client.submit({"kind": "transport", "payload_id": "box1", "destination_m": dest})
    t = fleet.client.wait(tid, timeout_s=60)
    assert (t.state, t.attempts) == ("done", 1), t
    assert [x[1] for x in mine(bots, tid) if x[1] not in ("bid", "assign")] == [
        "dock",
        "goto",
        "undock",
    ]
    assert np.allclose(where(session, fleet.keys, "box1"), dest, atol=1e-4)


def test_telepresence_re_aims_on_the_robots_clock_while_its_target_is_carried(fleet, session):
    """r1 faces box1 from 1 m while r2 carries the box 2.2 m away: r1 is sent a new
    goto each time the box has moved 10 cm, checked every 0.5 s of simulated time
    (not of wall time: the stand-ins run 4 simulated s per wall s), and the last one
    faces the box where it came to rest."""
    fleet.manager()
    speed, rate = 0.25, 4.0
    bots = fleet.robots("r1:-2,0,1", "r2:1,1,1", world=True, speed=speed, rate=rate)
    fleet.present("r1", "r2")
    fc = fleet.client
    box0 = where(session, fleet.keys, "box1")
    tele = fc.submit(
        {
            "kind": "telepresence",
            "target_id": "box1",
            "standoff_m": 1.0,
            "duration_s": 40.0,
            "robot_id": "r1",
        }
    )

    def facing() -> bool:
        d = np.linalg.norm(where(session, fleet.keys, "r1") - box0)
        return abs(d - 1.0) < 1e-6

    assert wait_until(facing, 30.0), fc.get(tele)
    dest = np.array([-1.0, 2.0, 1.8])
    carry = fc.submit(
        {
            "kind": "transport",
            "payload_id": "box1",
            "destination_m": dest.tolist(),
            "robot_id": "r2",
        }
    )
    assert fc.wait(carry, timeout_s=60).state == "done"
    t = fc.wait(tele, timeout_s=60)
    assert t.state == "done", t
    gotos = [o for o in ops(bots) if o[1:3] == ["goto", tele]]
    poses = [np.array([float(x) for x in o[3].split(",")]) for o in gotos]
    # One goto to face it, then one per check while the box moved (each check sees it
    # 0.5 s x 0.25 m/s = 12.5 cm on, over the 10 cm threshold). A check falls on the
    # first status 0.5 s after the last, and the stand-ins report every 0.1 wall s =
    # 0.4 s of their clock; a 0.5 s wall timer would check every 2 s of it (5 gotos).
    moving_s = float(np.linalg.norm(dest - box0)) / speed
    status_s = 0.1 * rate
    low, high = moving_s / (0.5 + status_s), moving_s / 0.5
    assert 1 + int(low) - 1 <= len(poses) <= 1 + int(high) + 2, (len(poses), low, high)
    # each goto faces a point 1 m along its screen axis: the box where it was seen;
    # the last one within the 10 cm threshold of where the box came to rest
    aims = [p[:3] + so3.quat_to_rot(p[3:]) @ np.array([1.0, 0.0, 0.0]) for p in poses]
    assert np.linalg.norm(aims[0] - box0) < 1e-5
    assert np.linalg.norm(aims[-1] - dest) <= 0.1 + 1e-5, aims[-1]
    steps = np.linalg.norm(np.diff(aims, axis=0), axis=1)
    assert np.all(steps >= 0.1 - 1e-5), steps  # none re-sent for less than 10 cm
    # Each re-aim faces where the box will be when r1 gets to the standoff: the box
    # as seen when the goto came in, plus its velocity times r1's rest-to-rest time
    # there (fleet.plan.predicted_aim). Judged while the box moved steadily: over
    # 0.5 m (2 s, the longest interval a velocity is measured over) from its start,
    # not yet at rest. Tolerance: one status period of the stand-ins (0.4 s of their
    # clock) of the box's motion, for the manager's latency from status to goto.
    seen = [ln.split() for ln in lines(bots) if ln.startswith("r1 seen ")]
    seen = seen[len(seen) - len(poses) :]  # one per goto, the ones of this task last
    u = (dest - box0) / np.linalg.norm(dest - box0)
    checked = 0
    for aim, row in zip(aims, seen, strict=True):
        at = {kv.split("=")[0]: np.array(kv.split("=")[1].split(","), float) for kv in row[3:]}
        box = at["box1"]
        if np.linalg.norm(box - box0) < 0.5 or np.linalg.norm(box - dest) < 1e-3:
            continue
        r1 = plan.BodyState("r1", "robot", tuple(at["r1"]))
        want, lead = plan.predicted_aim(plan.Picture(), r1, lambda s, b=box: b + speed * s * u, 1.0)
        assert lead > 0.0, lead
        assert np.linalg.norm(aim - np.asarray(want)) <= speed * status_s, (aim, want, box)
        # Only a lead over one status period tells a predicted aim from one at the box
        # as seen (speed x lead > the tolerance). Most are (a 10 cm step from rest at
        # 0.21 m/s^2 takes 1.4 s), but r1 may be seen mid-way to its last standoff,
        # with less left to fly.
        checked += lead > status_s
    assert checked >= 3, checked


@pytest.mark.parametrize("sim", [True, False], ids=["described", "no-sim"])
def test_a_dock_step_resumed_after_a_restart_on_a_docked_robot_counts_as_done(fleet, session, sim):
    """The manager went down after the robot took the dock and before it heard the
    coupling: restarted, it resumes the dock step (the robot is on something else
    now, so the step is to be sent again) and finds the robot docked: the
    simulator's links say so (nothing re-sent), or the robot refuses "already
    coupled" (no simulator answering): done either way, and the task goes on."""
    from fleet import plan
    from fleet.ledger import Ledger
    from fleet.manager import Execution

    body = wire.FleetTaskBody(kind="transport", payload_id="box1", destination_m=(-1.0, 0.0, 2.0))
    ex = Execution(plan.steps_for(body), phase="wait", goal_seq=1, t0_s=0.0, started=True)
    with Ledger(fleet.db) as led:
        now = time.time()
        t, _, _ = led.submit(body, now, "docked")
        led.transition(
            t.task_id, "assigned", now, robot_id="r1", reason="bid 9.9 s", progress=ex.to_json()
        )
        led.transition(t.task_id, "active", now, reason="dock 1/3 accepted", progress=ex.to_json())
    tid = t.task_id
    # r1 is docked to box1's grip: the coupling happened while the manager was down
    extra = ("--coupled", "r1:bottom:box1:grip")
    if not sim:  # the stand-in keeps its world to itself: the fleet sees no links
        bots = fleet.robots("r1:1,1.5,1.5", "r2:2,0,1", extra=(*PAYLOADS, *extra))
    else:
        bots = fleet.robots("r1:1,1.5,1.5", "r2:2,0,1", extra=extra, world=True)
    m = fleet.manager()
    done = fleet.client.wait(tid, timeout_s=30)
    assert (done.state, done.robot_id, done.attempts) == ("done", "r1", 1), done
    assert states(done) == ["queued", "assigned", "active", "done"]
    sent = [x[1:] for x in mine(bots, tid)]
    if sim:
        assert sent == [("goto", ""), ("undock", "box1")]  # the dock was not sent again
        assert np.allclose(where(session, fleet.keys, "box1"), (-1.0, 0.0, 2.0), atol=1e-4)
    else:
        assert sent == [("dock", "box1"), ("goto", ""), ("undock", "box1")]  # refused: docked
    assert m.stop() == 0 and m.stats()["dock_already"] == 1 and m.stats()["failed"] == 0


def test_manager_sigkilled_mid_heavy_carry_resumes_the_pair_without_resending(fleet, session):
    m = fleet.manager()
    bots = fleet.robots("r1:0,0,1", "r2:2,0,1", world=True, speed=1.0, rate=2.0)
    fleet.present("r1", "r2")
    fc = fleet.client
    tid = fc.submit({**HEAVY, "destination_m": [-2.0, 2.0, 3.0]})
    assert wait_until(lambda: fc.get(tid).step.startswith("carry"), 30.0), fc.get(tid)
    assert m.stop(signal.SIGKILL) == -signal.SIGKILL
    m2 = fleet.manager("--reconcile-grace-s", "1.0")
    rs = {r.robot_id: r for r in fc.robots()}  # the pair, restored from the ledger
    assert (rs["r1"].task_id, rs["r2"].task_id) == (tid, tid)
    t = fc.wait(tid, timeout_s=60)
    assert (t.state, t.robot_id, t.attempts) == ("done", "r1", 1), t
    assert [x for x in mine(bots, tid) if x[1] not in ("bid", "assign")] == [
        ("r1", "hold", ""),
        ("r2", "dock", "r1"),
        ("r1", "dock", "crate"),
        ("r1", "goto", ""),  # the carry, sent once
        ("r1", "undock", "crate"),
        ("r2", "undock", "r1"),
    ]
    assert np.allclose(where(session, fleet.keys, "crate"), (-2.0, 2.0, 3.0), atol=1e-4)
    assert m2.stop() == 0 and m2.stats()["resumed"] == 1
