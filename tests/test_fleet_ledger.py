"""The fleet's task ledger (fleet.ledger): durable, idempotent, restored on open,
and nothing acknowledged lost when the writing process is SIGKILLed."""

from __future__ import annotations

import signal
import sqlite3
import sys

import pytest
from cobot_procs import Proc

from cobot import wire
from fleet.ledger import Ledger, LedgerError, RequestIdConflict, canonical_body
from fleet.tasks import IllegalTransition

GOTO = wire.FleetTaskBody(kind="goto", position_m=(1.0, 2.0, 3.0))
HOLD = wire.FleetTaskBody(kind="hold", duration_s=5.0)


def test_wal_mode_and_restore_with_history(tmp_path):
    db = tmp_path / "fleet.db"
    with Ledger(db) as led:
        t1, created, ev = led.submit(GOTO, 10.0, request_id="a", sim_time_s=1.5)
        assert created and t1.task_id == "t-000001" and ev.seq == 1 and ev.state == "queued"
        t2, _, _ = led.submit(HOLD, 11.0)
        led.transition(t1.task_id, "assigned", 12.0, robot_id="r1", reason="bid 12.5 s")
        _, ev = led.transition(t1.task_id, "active", 13.0, step="goto 1/1", progress={"k": 1})
        assert (ev.seq, ev.previous, ev.robot_id) == (4, "assigned", "r1")
        led.set_progress(t1.task_id, {"k": 2, "goal_seq": 7}, step="goto 1/1 (sent)")
    assert sqlite3.connect(db).execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    with Ledger(db) as led:
        assert len(led) == 2 and led.task_ids() == ("t-000001", "t-000002")
        t = led.get("t-000001")
        assert (t.state, t.robot_id, t.step, t.request_id) == (
            "active",
            "r1",
            "goto 1/1 (sent)",
            "a",
        )
        assert [h.state for h in t.history] == ["queued", "assigned", "active"]
        assert t.history[0].sim_time_s == 1.5 and t.history[1].reason == "bid 12.5 s"
        assert t.history_total == 3 and t.assigned_s == 12.0 and t.started_s == 13.0
        assert led.progress("t-000001") == {"k": 2, "goal_seq": 7}
        assert [x.task_id for x in led.open_tasks()] == ["t-000001", "t-000002"]
        assert led.list(states=("queued",))[0][0].task_id == "t-000002"
        assert led.list(robot_id="r1")[1] == 1 and led.list(kind="hold")[1] == 1
        assert [x.task_id for x in led.list(limit=1)[0]] == ["t-000002"]
        # the next id carries on
        t3, _, ev = led.submit(GOTO, 20.0)
        assert t3.task_id == "t-000003" and ev.seq == 5
        assert led.last_event_seq() == 5


def test_submit_is_idempotent_by_request_id(tmp_path):
    db = tmp_path / "fleet.db"
    with Ledger(db) as led:
        t, created, _ = led.submit(GOTO, 1.0, request_id="req-7")
        again, created2, ev = led.submit(
            wire.FleetTaskBody(kind="goto", position_m=[1, 2, 3]), 2.0, request_id="req-7"
        )
        assert created and not created2 and ev is None and again == t
        with pytest.raises(
            RequestIdConflict, match=r"request_id: 'req-7' was used for task t-000001"
        ):
            led.submit(HOLD, 3.0, request_id="req-7")
        assert len(led) == 1
    with Ledger(db) as led:  # after a restart too
        assert led.submit(GOTO, 4.0, request_id="req-7")[0].task_id == "t-000001"
        with pytest.raises(RequestIdConflict):
            led.submit(HOLD, 5.0, request_id="req-7")
        assert len(led) == 1 and led.by_request("req-7").task_id == "t-000001"


def test_canonical_body_ignores_how_numbers_were_given():
    a = wire.FleetTaskBody(kind="goto", position_m=(1, 2, 3))
    b = wire.FleetTaskBody(kind="goto", position_m=[1.0, 2.0, 3.0], priority=0)
    assert canonical_body(a) == canonical_body(b)
    assert canonical_body(a) != canonical_body(
        wire.FleetTaskBody(kind="goto", position_m=(1, 2, 4))
    )


def test_illegal_transition_writes_nothing(tmp_path):
    with Ledger(tmp_path / "f.db") as led:
        t, _, _ = led.submit(GOTO, 1.0)
        with pytest.raises(IllegalTransition):
            led.transition(t.task_id, "done", 2.0)
        with pytest.raises(KeyError):
            led.transition("t-999999", "assigned", 2.0)
        assert led.get(t.task_id).state == "queued" and led.last_event_seq() == 1


def test_a_second_process_cannot_open_the_same_ledger(tmp_path):
    db = tmp_path / "f.db"
    with Ledger(db):
        with pytest.raises(LedgerError, match="in use by another fleet manager"):
            Ledger(db)
    Ledger(db).close()  # released


def test_not_a_ledger(tmp_path):
    bad = tmp_path / "bad.db"
    bad.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(LedgerError, match="not a usable SQLite ledger"):
        Ledger(bad)


ORDER = {"queued": 0, "assigned": 1, "active": 2, "done": 3}


def test_sigkill_mid_run_loses_nothing_acknowledged(tmp_path):
    db = tmp_path / "fleet.db"
    acked: dict[str, str] = {}  # task id -> last acknowledged state
    requests: dict[str, str] = {}

    def take(line: str) -> None:
        assert line.startswith("ack "), (line, p.stderr)
        parts = line.split()
        if parts[1] == "submit":
            acked[parts[2]] = "queued"
            requests[parts[3]] = parts[2]
        else:
            acked[parts[2]] = parts[1]

    for _run in range(2):  # killed twice: the second run carries on from the first
        p = Proc([sys.executable, "tests/fleet_ledger_writer.py", str(db)], "ready")
        for _ in range(150):
            take(p.next_line(20.0))
        assert p.stop(signal.SIGKILL) == -signal.SIGKILL
        # what it acknowledged while the kill was on its way (still in the pipe)
        while line := p.next_line(0.0):
            take(line)
    with Ledger(db) as led:
        for task_id, state in acked.items():
            t = led.get(task_id)
            assert t is not None, f"{task_id} acknowledged but lost"
            # what was acked is there; at most one more commit got in before the kill
            assert ORDER[t.state] >= ORDER[state], (task_id, t.state, state)
            assert ORDER[t.state] - ORDER[state] <= 1
            assert t.history_total == ORDER[t.state] + 1
        for req, task_id in requests.items():
            assert led.by_request(req).task_id == task_id
        # no duplicates: one task per request id, ids dense in submission order
        ids = led.task_ids()
        assert len({led.get(i).request_id for i in ids}) == len(ids)
        assert ids == tuple(f"t-{k:06d}" for k in range(1, len(ids) + 1))
        assert len(ids) - len(acked) in (0, 1)  # a submit committed but not printed
