"""The fleet's presence logic (:mod:`fleet.presence`) in the in-process manager: a
hung robot (token there, status silent) is gone after ``lost_after_s`` behind the
others, its task put back and re-auctioned, and it is told to drop the task when
it answers again; a manager that was itself stopped blames nobody; a task naming
a gone robot fails after ``named_wait_s``, naming it."""

from __future__ import annotations

import pytest
from test_fleet_inprocess import Clock, StandInLink, all_present, scenario, status, submit  # noqa: F401

from cobot import wire
from fleet.ledger import Ledger
from fleet.manager import FleetManager, FleetOptions, picture_from_scenario
from fleet.options import RobotInfo
from fleet.presence import absence

OPTIONS = FleetOptions(reconcile_grace_s=0.0, lost_after_s=3.0, named_wait_s=20.0)


@pytest.fixture
def fleet(tmp_path, scenario):  # noqa: F811
    ledger = Ledger(tmp_path / "fleet.db")
    link = StandInLink({"r1": 5.0, "r2": 3.0, "r3": 4.0})
    clock = Clock()
    keys = wire.Keys("presence")
    m = FleetManager(
        None,
        keys,
        ledger,
        picture_from_scenario(scenario),
        OPTIONS,
        clock=clock,
        link=link,
        monotonic=clock,
    )
    yield m, link, clock, keys
    m.close()
    ledger.close()


def test_absence_is_the_token_or_a_status_behind_the_newest_by_the_bound():
    st = wire.Status(robot_id="r1", time_s=1.0, mode="idle")
    assert absence(RobotInfo("r1", False, st, 100.0), 100.0, 3.0) == "liveliness token gone"
    assert absence(RobotInfo("r1", True, st, 97.1), 100.0, 3.0) is None
    assert absence(RobotInfo("r1", True, st, 96.9), 100.0, 3.0) == (
        "status 3.1 s behind the others (hung)"
    )
    assert absence(RobotInfo("r1", True, None, None), 100.0, 3.0) is None  # not heard yet


def test_a_hung_robots_task_goes_to_another_and_it_drops_it_when_it_answers(fleet):
    m, link, clock, keys = fleet
    all_present(m, keys)
    tid = submit(m, kind="goto", position_m=(2.5, 0.0, 1.0))
    m.tick()
    assert m.ledger.get(tid).robot_id == "r2"
    # r2 stops answering (SIGSTOP: its token stays until the lease); the others go on
    for dt in (1.0, 1.0, 1.0):
        clock.t += dt
        for rid in ("r1", "r3"):
            status(m, keys, rid)
        m.tick()
        if m.ledger.get(tid).state == "queued" or m.ledger.get(tid).robot_id != "r2":
            break
    assert m.ledger.get(tid).robot_id == "r2", "not gone within the bound (3 s)"
    clock.t += 0.5
    for rid in ("r1", "r3"):
        status(m, keys, rid)
    m.tick()
    t = m.ledger.get(tid)
    assert "robot r2 vanished (status 3.5 s behind the others (hung))" in t.history[3].reason
    assert (t.state, t.robot_id) == ("active", "r3")
    assert "cancel" not in link.ops("r2")  # a hung robot is not asked (it would not answer)
    assert m._unavailable("r2", None) == "status 3.5 s behind the others (hung)"
    # SIGCONT: it answers again, still flying the task; it is told to drop it and rejoins
    status(m, keys, "r2", seq=1, goal="active", task=tid)
    m.tick()
    assert [q.task_id for r, q in link.sent if r == "r2" and q.op == "cancel"] == [tid]
    assert m.ledger.get(tid).robot_id == "r3"
    status(m, keys, "r2")
    assert m._unavailable("r2", None) is None


def test_a_manager_that_was_stopped_blames_no_robot(fleet):
    m, _link, clock, keys = fleet
    all_present(m, keys)
    tid = submit(m, kind="goto", position_m=(2.5, 0.0, 1.0))
    m.tick()
    clock.t += 30.0  # every status equally old: the manager was the one stopped
    m.tick()
    t = m.ledger.get(tid)
    assert (t.state, t.robot_id) == ("active", "r2")


def test_a_task_naming_a_gone_robot_waits_the_bound_then_fails_naming_it(fleet):
    m, _link, clock, keys = fleet
    all_present(m, keys)
    m.robot_token("r1", False)
    tid = submit(m, kind="hold", duration_s=5.0, robot_id="r1")
    back = submit(m, kind="hold", duration_s=5.0, robot_id="r1", priority=1)
    m.tick()
    assert m.ledger.get(tid).state == "queued"
    clock.t += 19.0
    m._next_auction.clear()
    m.tick()
    assert m.ledger.get(tid).state == "queued"
    clock.t += 2.0
    m._next_auction.clear()
    m.tick()
    t = m.ledger.get(tid)
    assert t.state == "failed", t.history
    assert t.reason == "robot r1 gone (liveliness token gone) for 21 s", t.reason
    # both waited the same: the other one failed too (named waits are per task)
    assert m.ledger.get(back).state == "failed"
    # a robot back within the bound: the wait is forgotten, the task flies
    later = submit(m, kind="hold", duration_s=5.0, robot_id="r1")
    m.tick()
    clock.t += 15.0
    m.robot_token("r1", True)
    for rid in ("r1", "r2", "r3"):
        status(m, keys, rid)
    m._next_auction.clear()
    m.tick()
    assert (m.ledger.get(later).state, m.ledger.get(later).robot_id) == ("active", "r1")


def test_a_robot_that_reports_a_failed_rotor_has_its_task_put_back_and_takes_no_work(fleet):
    m, _link, clock, keys = fleet
    all_present(m, keys)
    tid = submit(m, kind="goto", position_m=(2.5, 0.0, 1.0))
    m.tick()
    assert m.ledger.get(tid).robot_id == "r2"
    clock.t += 0.5
    lost = ((0.0, 0.0, 0.0, 0.0, 0.0, 1.0),)
    m.on_status(
        keys.status("r2"),
        wire.Status(
            robot_id="r2", time_s=11.0, mode="hold", battery_soc=0.9, task_id=tid, goal_seq=1,
            goal_state="active", health="degraded", failed_rotors=(1,), actuation_rank=5,
            lost_wrench=lost, rescue=True,
        ),
    )  # fmt: skip
    m.tick()
    t = m.ledger.get(tid)
    assert "robot r2: rotor 2 failed, rank 5: asks for rescue" in t.history[3].reason
    assert (t.state, t.robot_id) == ("active", "r3")
    assert m._unavailable("r2", None) == "rotor 2 failed, rank 5: asks for rescue"


def test_every_token_going_at_once_is_the_managers_link_until_it_lasts_the_bound(fleet):
    m, _link, clock, keys = fleet
    all_present(m, keys)
    tid = submit(m, kind="goto", position_m=(2.5, 0.0, 1.0))
    m.tick()
    for rid in ("r1", "r2", "r3"):  # the manager's session dropped: every token goes
        m.robot_token(rid, False)
    clock.t += 2.0
    m.tick()
    assert (m.ledger.get(tid).state, m.ledger.get(tid).robot_id) == ("active", "r2")
    for rid in ("r1", "r2", "r3"):  # reconnected
        m.robot_token(rid, True)
    m.tick()
    assert (m.ledger.get(tid).state, m.ledger.get(tid).robot_id) == ("active", "r2")
    for rid in ("r1", "r2", "r3"):  # gone for good (3 s and more): the task goes back
        m.robot_token(rid, False)
    clock.t += 3.5
    m.tick()
    t = m.ledger.get(tid)
    assert t.state == "queued" and "robot r2 vanished (liveliness token gone)" in t.reason


def test_a_task_naming_a_robot_stranded_with_an_empty_battery_fails_after_the_bound(fleet):
    m, _link, clock, keys = fleet
    all_present(m, keys)
    status(m, keys, "r1", soc=0.0)
    m.world.battery_empty.add("r1")  # the simulator's battery_empty event
    tid = submit(m, kind="dock", dock_id="nearest", robot_id="r1")
    m.tick()
    assert m.ledger.get(tid).state == "queued"
    clock.t += 21.0
    for rid in ("r1", "r2", "r3"):
        status(m, keys, rid, soc=0.0 if rid == "r1" else 0.9)
    m._next_auction.clear()
    m.tick()
    t = m.ledger.get(tid)
    assert (t.state, t.reason) == ("failed", "robot r1 gone (battery empty) for 21 s")
    # and no new charge task is made for it: it is a hulk to tow
    clock.t += 2.0
    m._battery_care_due = 0.0
    m.tick()
    assert m._open_charge_task("r1") is None
