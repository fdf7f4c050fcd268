"""The fleet manager in-process: its auction and execution state machine driven
through a stand-in :class:`fleet.link.FleetLink` (robots that bid and fly on
request, docks that reserve), the scenario's world view (no simulator answers)
and a real SQLite ledger. No Zenoh session, no subprocess."""

from __future__ import annotations

import pytest
from fleet_scenarios import fleet_scenario

from cobot import net, wire
from fleet.execution import Executor, Phase
from fleet.ledger import Ledger
from fleet.manager import FleetManager, FleetOptions, picture_from_scenario

SCENARIO = fleet_scenario("inprocess")


class StandInLink:
    """A :class:`fleet.link.FleetLink` with robots that bid a fixed cost, accept
    what they are given and number each goal; no simulator answers."""

    def __init__(self, costs: dict[str, float]) -> None:
        self.costs = dict(costs)
        self.refuse_assign: set[str] = set()
        self.sent: list[tuple[str, wire.TaskRequest]] = []  # every request, in order
        self.goal_seq = dict.fromkeys(costs, 0)
        self.events: list[wire.FleetEvent] = []
        self.docks: list[tuple[str, str, str]] = []

    def ask_many(self, reqs, timeout_s):
        return [self._answer(rid, req) for rid, req in reqs]

    def _answer(self, rid: str, req: wire.TaskRequest) -> wire.TaskReply | Exception:
        self.sent.append((rid, req))
        if rid not in self.costs:
            return net.NoReplyError(f"robot {rid}: no reply")
        if req.op == "bid":
            return wire.TaskReply(ok=True, robot_id=rid, task_id=req.task_id, cost=self.costs[rid])
        if req.op == "assign" and rid in self.refuse_assign:
            return wire.TaskReply(ok=False, reason="busy", robot_id=rid)
        if req.op in ("goto", "hold", "dock", "undock"):
            self.goal_seq[rid] += 1
            return wire.TaskReply(
                ok=True, robot_id=rid, detail={"goal_seq": self.goal_seq[rid], "time_s": 10.0}
            )
        return wire.TaskReply(ok=True, robot_id=rid, task_id=req.task_id)

    def dock(self, dock_id, req, timeout_s):
        self.docks.append((dock_id, req.op, req.owner))
        return wire.DockReply(ok=True)

    def world(self, req, timeout_s):
        raise net.NoReplyError("no simulator")

    def publish(self, ev):
        self.events.append(ev)

    def ops(self, rid: str) -> list[str]:
        return [r.op for who, r in self.sent if who == rid]


class Clock:
    """A settable clock (s), for both the wall and the monotonic one."""

    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def manager(scn, ledger, link, clock, keys) -> FleetManager:
    return FleetManager(
        None,
        keys,
        ledger,
        picture_from_scenario(scn),
        FleetOptions(reconcile_grace_s=0.0),
        clock=clock,
        link=link,
        monotonic=clock,
    )


@pytest.fixture
def scenario(tmp_path):
    scn = tmp_path / "scn.toml"
    scn.write_text(SCENARIO)
    return scn


@pytest.fixture
def fleet(tmp_path, scenario):
    ledger = Ledger(tmp_path / "fleet.db")
    link = StandInLink({"r1": 5.0, "r2": 3.0, "r3": 4.0})
    clock = Clock()
    keys = wire.Keys("inproc")
    m = manager(scenario, ledger, link, clock, keys)
    yield m, link, clock, keys
    m.close()
    ledger.close()


def status(m, keys, rid, *, seq=0, goal="none", task=None, time_s=10.0, soc=0.9):
    m.on_status(
        keys.status(rid),
        wire.Status(
            robot_id=rid,
            time_s=time_s,
            mode="idle",
            battery_soc=soc,
            task_id=task,
            goal_seq=seq,
            goal_state=goal,
        ),
    )


def all_present(m, keys, **kw):
    for rid in ("r1", "r2", "r3"):
        m.robot_token(rid, True)
        status(m, keys, rid, **kw)


def submit(m, **body) -> str:
    rep = m.submit(wire.FleetSubmit(request_id=None, task=wire.FleetTaskBody(**body)))
    assert rep.ok, rep
    return rep.task_id


def states(m, tid) -> list[str]:
    return [h.state for h in m.ledger.get(tid).history]


def test_a_goto_goes_to_the_lowest_bid_and_is_done_when_the_robot_reports_reached(fleet):
    m, link, clock, keys = fleet
    all_present(m, keys)
    tid = submit(m, kind="goto", position_m=(2.5, 0.0, 1.0))
    m.tick()
    t = m.ledger.get(tid)
    # every robot bid; r2's 3.0 s is the lowest, so it is assigned and told to go
    assert sorted(r for r, q in link.sent if q.op == "bid") == ["r1", "r2", "r3"]
    assert (t.state, t.robot_id) == ("active", "r2")
    assert "bid 3.0 s (also r3 4.0 s, r1 5.0 s)" in t.history[1].reason
    assert link.ops("r2") == ["bid", "assign", "goto"]
    goto = [q for r, q in link.sent if r == "r2" and q.op == "goto"][0]
    assert goto.position_m == pytest.approx((2.5, 0.0, 1.0))
    assert m._exec[tid].phase is Phase.WAIT and m._exec[tid].goal_seq == 1
    # still on its way: nothing changes
    clock.t += 1.0
    status(m, keys, "r2", seq=1, goal="active", task=tid)
    m.tick()
    assert m.ledger.get(tid).state == "active"
    # reached: done, and free for the next task
    status(m, keys, "r2", seq=1, goal="reached", task=tid)
    m.tick()
    assert states(m, tid) == ["queued", "assigned", "active", "done"]
    assert m._task_of("r2") is None and m.counters["done"] == 1
    assert [e.state for e in link.events if e.task_id == tid] == [
        "queued",
        "assigned",
        "active",
        "done",
    ]


def test_a_refused_assignment_passes_the_task_to_the_next_bidder(fleet):
    m, link, _clock, keys = fleet
    all_present(m, keys)
    link.refuse_assign.add("r2")
    tid = submit(m, kind="goto", position_m=(2.5, 0.0, 1.0))
    m.tick()
    t = m.ledger.get(tid)
    assert (t.state, t.robot_id) == ("active", "r3")
    assert "r2: assign refused: busy" in t.history[1].reason


def test_a_vanished_robots_task_is_put_back_reauctioned_and_dropped_when_it_returns(fleet):
    m, link, clock, keys = fleet
    all_present(m, keys)
    tid = submit(m, kind="goto", position_m=(2.5, 0.0, 1.0))
    m.tick()
    assert m.ledger.get(tid).robot_id == "r2"
    m.robot_token("r2", False)
    clock.t += 1.0
    m.tick()
    t = m.ledger.get(tid)
    hist = [(h.state, h.robot_id) for h in t.history]
    assert hist[:4] == [("queued", None), ("assigned", "r2"), ("active", "r2"), ("queued", None)]
    assert "r2 vanished (liveliness token gone)" in t.history[3].reason
    # re-auctioned at once among the robots left: r3 (4.0 s) wins
    assert (t.state, t.robot_id) == ("active", "r3")
    assert "cancel" not in link.ops("r2")  # it is gone: told when it comes back
    assert m._unavailable("r2", t) == "not present"
    m.robot_token("r2", True)
    status(m, keys, "r2")
    m.tick()
    assert link.ops("r2")[-1] == "cancel"
    assert [q.task_id for r, q in link.sent if r == "r2" and q.op == "cancel"] == [tid]
    assert m.ledger.get(tid).robot_id == "r3"


def test_a_cancel_ends_the_task_and_the_robot_is_told_to_drop_it(fleet):
    m, link, _clock, keys = fleet
    all_present(m, keys)
    tid = submit(m, kind="hold", duration_s=30.0, robot_id="r1")
    m.tick()
    assert (m.ledger.get(tid).state, m.ledger.get(tid).robot_id) == ("active", "r1")
    assert link.ops("r1") == ["bid", "assign", "hold"]  # a named robot: only it bids
    rep = m.cancel(tid, "changed my mind")
    assert rep.ok and rep.task.state == "cancelled" and rep.task.reason == "changed my mind"
    assert tid not in m._exec
    m.tick()
    assert link.ops("r1")[-1] == "cancel"
    assert not m.cancel(tid, "again").ok
    assert states(m, tid) == ["queued", "assigned", "active", "cancelled"]


def test_a_hold_ends_after_its_duration_on_the_robots_clock(fleet):
    m, _link, _clock, keys = fleet
    all_present(m, keys, time_s=10.0)
    tid = submit(m, kind="hold", duration_s=5.0, robot_id="r3")
    m.tick()
    assert m._exec[tid].phase is Phase.TIME
    status(m, keys, "r3", seq=1, goal="active", task=tid, time_s=14.0)
    m.tick()
    assert m.ledger.get(tid).state == "active"
    status(m, keys, "r3", seq=1, goal="active", task=tid, time_s=15.0)
    m.tick()
    assert m.ledger.get(tid).state == "done"


def test_a_goal_the_robot_reports_failed_fails_the_task(fleet):
    m, _link, _clock, keys = fleet
    all_present(m, keys)
    tid = submit(m, kind="goto", position_m=(2.5, 0.0, 1.0))
    m.tick()
    m.roster.set_status(
        "r2",
        wire.Status(
            robot_id="r2",
            time_s=11.0,
            mode="idle",
            battery_soc=0.9,
            task_id=tid,
            goal_seq=1,
            goal_state="failed",
            faults=("blocked",),
        ),
        m.clock(),
    )
    m.tick()
    t = m.ledger.get(tid)
    assert t.state == "failed" and t.reason == "goto 1/1 failed on r2: blocked"


def test_a_payload_too_heavy_for_one_is_auctioned_to_the_pair_that_finishes_first(fleet):
    m, link, _clock, keys = fleet
    all_present(m, keys)
    tid = submit(m, kind="transport", payload_id="crate", destination_m=(-1.0, 1.0, 2.0))
    m.tick()
    t = m.ledger.get(tid)
    # pairs finish at the later bid: r1+r2 5.0, r1+r3 5.0, r2+r3 4.0: r2 leads, r3 helps
    assert (t.state, t.robot_id) == ("active", "r2"), t.history[-1].reason
    ex = m._exec[tid]
    assert ex.helper == "r3" and m._task_of("r3") == tid
    assert "pair r2 (leads) + r3: bid 4.0 s (r2 3.0 s, r3 4.0 s)" in t.history[1].reason
    assert "needs two" in t.history[1].reason
    assert link.ops("r2")[:2] == ["bid", "bid"] and "assign" in link.ops("r3")
    assert "assign" not in link.ops("r1")
    assert m.counters["pairs"] == 1
    # the helper vanishing puts the pair's task back; the two left take it
    m.robot_token("r3", False)
    m.tick()
    t = m.ledger.get(tid)
    assert t.history[3].state == "queued" and "r3 vanished" in t.history[3].reason
    assert (t.state, t.robot_id, m._exec[tid].helper) == ("active", "r1", "r2")
    assert "pair r1 (leads) + r2: bid 5.0 s" in t.history[4].reason


def test_a_transport_one_robot_can_carry_goes_solo(fleet):
    m, _link, _clock, keys = fleet
    all_present(m, keys)
    tid = submit(m, kind="transport", payload_id="box1", destination_m=(-1.0, 1.0, 2.0))
    m.tick()
    t = m.ledger.get(tid)
    assert (t.state, t.robot_id) == ("active", "r2") and m._exec[tid].helper is None


def test_every_primitive_has_a_send_handler_and_every_phase_but_send_a_follow_one(fleet):
    m = fleet[0]
    ex: Executor = m.executor
    ops = {"goto", "carry", "track", "hold", "reserve", "dock", "charge", "undock", "release"}
    ops |= {"hulk_arm", "hulk_reserve", "tow"}  # the recovery's own (fleet.recovery)
    assert set(ex.SEND) == ops
    assert set(ex.FOLLOW) == set(Phase) - {Phase.SEND}


@pytest.mark.parametrize("back", [True, False])
def test_a_restarted_manager_carries_on_with_a_robot_still_flying_its_task_or_puts_it_back(
    fleet, scenario, back
):
    m, link, _clock, keys = fleet
    all_present(m, keys)
    tid = submit(m, kind="goto", position_m=(2.5, 0.0, 1.0))
    m.tick()
    assert m.ledger.get(tid).state == "active"
    m.close()  # "killed": a new manager on the same ledger, robots as they are
    m2 = manager(scenario, m.ledger, link, m.clock, keys)
    assert m2._exec[tid].resumed and m2._exec[tid].phase is Phase.WAIT
    for rid in ("r1", "r3") + (("r2",) if back else ()):
        m2.robot_token(rid, True)
        status(m2, keys, rid)
    status(m2, keys, "r2", seq=1, goal="active", task=tid)
    m2.tick()
    t = m2.ledger.get(tid)
    if not back:
        # r2 did not come back: the task is queued again and goes to r3 (4.0 s)
        assert "after a restart: robot r2 is not present" in t.history[3].reason
        assert (t.state, t.robot_id) == ("active", "r3")
        return
    assert (t.state, t.robot_id) == ("active", "r2") and m2.counters["resumed"] == 1
    assert link.ops("r2") == ["bid", "assign", "goto"]  # not sent again: it flies it
    status(m2, keys, "r2", seq=1, goal="reached", task=tid)
    m2.tick()
    assert states(m2, tid) == ["queued", "assigned", "active", "done"]
