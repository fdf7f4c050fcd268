"""The fleet's task ledger: an embedded SQLite database (stdlib ``sqlite3``, WAL mode).

Nothing acknowledged is lost: every submission and every state change is
written and committed (``synchronous = FULL``: the commit has reached the disk,
not only the OS) *before* the call returns, and the manager acknowledges (a
query reply, a ``fleet/events`` sample) only after that. A process killed with
SIGKILL at any instant leaves either the whole change or none of it (SQLite's
atomic commit); :class:`Ledger` restores every task on open.

Tables::

    tasks(seq INTEGER PRIMARY KEY,     -- submission order; the task id is t-<seq>
          task_id TEXT UNIQUE, request_id TEXT UNIQUE, kind, state, robot_id,
          body TEXT,                   -- canonical JSON of the FleetTaskBody
          record BLOB,                 -- the FleetTask (without history), msgpack
          progress TEXT)               -- the manager's execution progress, JSON
    history(n INTEGER PRIMARY KEY AUTOINCREMENT,  -- one row per change, all tasks
            task_id, time_s, sim_time_s, state, robot_id, reason)
    meta(key PRIMARY KEY, value)       -- schema version

Submitting is idempotent by the client's request id: the same id with the same
task returns the task made the first time (``created`` False), never a second
one; the same id with a *different* task is refused (:class:`RequestIdConflict`
names ``request_id``). One process at a time may hold a ledger: an exclusive
``flock`` on ``FILE.lock`` (released by the kernel even on SIGKILL) refuses a
second manager on the same file.
"""

from __future__ import annotations

import fcntl
import json
import os
import sqlite3
import threading
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from cobot import wire
from fleet.tasks import TERMINAL, advance, new_task

SCHEMA_VERSION = 1

_SCHEMA = """
CREATE TABLE IF NOT EXISTS tasks (
    seq INTEGER PRIMARY KEY,
    task_id TEXT NOT NULL UNIQUE,
    request_id TEXT UNIQUE,
    kind TEXT NOT NULL,
    state TEXT NOT NULL,
    robot_id TEXT,
    body TEXT NOT NULL,
    record BLOB NOT NULL,
    progress TEXT NOT NULL DEFAULT '{}'
);
CREATE TABLE IF NOT EXISTS history (
    n INTEGER PRIMARY KEY AUTOINCREMENT,
    task_id TEXT NOT NULL,
    time_s REAL NOT NULL,
    sim_time_s REAL,
    state TEXT NOT NULL,
    robot_id TEXT,
    reason TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS history_by_task ON history (task_id, n);
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
"""


class LedgerError(RuntimeError):
    """The ledger file cannot be used (locked by another process, corrupt, newer schema)."""


class RequestIdConflict(ValueError):
    """A request id already used for a different task."""


def task_id_of(seq: int) -> str:
    """The task id of submission number ``seq`` (``t-000042``)."""
    return f"t-{seq:06d}"


def canonical_body(body: wire.FleetTaskBody) -> str:
    """The task body as canonical JSON (sorted keys, absent fields left out): two
    submissions are the same task exactly when these strings are equal."""
    msg = wire.FleetSubmit(task=body)
    d = wire.decode_any(wire.encode(msg))  # the wire's canonical values
    fields = {
        k: getattr(d.task, k)  # type: ignore[attr-defined]
        for k in type(body).__struct_fields__
        if getattr(d.task, k) is not None  # type: ignore[attr-defined]
    }
    return json.dumps(fields, sort_keys=True, separators=(",", ":"))


def _pack(task: wire.FleetTask) -> bytes:
    return wire.encode(
        wire.FleetReply(ok=True, task=wire.replace(task, history=(), history_total=0))
    )


def _unpack(data: bytes, task_id: str) -> wire.FleetTask:
    try:
        t = wire.decode(wire.FleetReply, bytes(data)).task
    except wire.WireError as exc:
        raise LedgerError(f"task {task_id}: corrupt record ({exc})") from None
    if t is None:
        raise LedgerError(f"task {task_id}: record without a task")
    return t


class Ledger:
    """The task ledger in ``path`` (created if missing); every task is restored on open.

    Thread-safe: one lock serialises every call (Zenoh callbacks and the
    manager's dispatcher share it). All times are the caller's (wall, Unix s).

    Raises
    ------
    LedgerError
        When another process holds the file, or it is not a ledger this code reads.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._lock = threading.RLock()
        self._lock_fd = os.open(str(self.path) + ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self._lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(self._lock_fd)
            raise LedgerError(f"{self.path}: in use by another fleet manager") from None
        try:
            self._db = sqlite3.connect(
                str(self.path), isolation_level=None, check_same_thread=False, timeout=10.0
            )
            self._db.execute("PRAGMA journal_mode=WAL")
            # FULL: a commit is on disk when it returns (NORMAL would survive a
            # killed process but not a power cut).
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.executescript(_SCHEMA)
            self._check_schema()
            self._tasks: dict[str, wire.FleetTask] = {}
            self._progress: dict[str, dict[str, Any]] = {}
            self._by_request: dict[str, str] = {}
            self._order: list[str] = []
            self._restore()
        except sqlite3.DatabaseError as exc:
            self._release_lock()
            raise LedgerError(f"{self.path}: not a usable SQLite ledger ({exc})") from None
        except LedgerError:
            self._release_lock()
            raise

    # ------------------------------------------------------------------ setup

    def _check_schema(self) -> None:
        row = self._db.execute("SELECT value FROM meta WHERE key = 'schema'").fetchone()
        if row is None:
            self._db.execute(
                "INSERT INTO meta (key, value) VALUES ('schema', ?)", (str(SCHEMA_VERSION),)
            )
        elif row[0] != str(SCHEMA_VERSION):
            raise LedgerError(
                f"{self.path}: ledger schema {row[0]}, this code reads {SCHEMA_VERSION}"
            )

    def _restore(self) -> None:
        hist: dict[str, list[wire.FleetHistoryEntry]] = {}
        counts: dict[str, int] = {}
        for task_id, time_s, sim_s, state, robot, reason in self._db.execute(
            "SELECT task_id, time_s, sim_time_s, state, robot_id, reason FROM history ORDER BY n"
        ):
            counts[task_id] = counts.get(task_id, 0) + 1
            lst = hist.setdefault(task_id, [])
            lst.append(
                wire.FleetHistoryEntry(
                    time_s=time_s, sim_time_s=sim_s, state=state, robot_id=robot, reason=reason
                )
            )
            if len(lst) > 2 * wire.MAX_FLEET_HISTORY:
                del lst[: -wire.MAX_FLEET_HISTORY]
        for task_id, request_id, record, progress in self._db.execute(
            "SELECT task_id, request_id, record, progress FROM tasks ORDER BY seq"
        ):
            t = _unpack(record, task_id)
            h = tuple(hist.get(task_id, ())[-wire.MAX_FLEET_HISTORY :])
            self._tasks[task_id] = wire.replace(t, history=h, history_total=counts.get(task_id, 0))
            self._progress[task_id] = json.loads(progress)
            self._order.append(task_id)
            if request_id is not None:
                self._by_request[request_id] = task_id

    def _release_lock(self) -> None:
        try:
            fcntl.flock(self._lock_fd, fcntl.LOCK_UN)
        finally:
            os.close(self._lock_fd)

    def close(self) -> None:
        """Close the database and release the file (idempotent)."""
        with self._lock:
            if self._db is None:
                return
            self._db.close()
            self._db = None  # type: ignore[assignment]
            self._release_lock()

    def __enter__(self) -> Ledger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ writes

    def submit(
        self,
        body: wire.FleetTaskBody,
        now_s: float,
        request_id: str | None = None,
        source: str = "client",
        sim_time_s: float | None = None,
    ) -> tuple[wire.FleetTask, bool, wire.FleetEvent | None]:
        """Store a new (already validated) task, committed before it returns.

        Returns
        -------
        (task, created, event) : ``created`` False and ``event`` None when
            ``request_id`` was already used for the same task (that task is returned).

        Raises
        ------
        RequestIdConflict
            ``request_id`` was used for a different task.
        """
        canon = canonical_body(body)
        with self._lock:
            if request_id is not None and request_id in self._by_request:
                old = self._tasks[self._by_request[request_id]]
                if canonical_body(old.body) != canon:
                    raise RequestIdConflict(
                        f"request_id: {request_id!r} was used for task {old.task_id} "
                        "with a different task"
                    )
                return old, False, None
            db = self._db
            db.execute("BEGIN IMMEDIATE")
            try:
                seq = db.execute("SELECT COALESCE(MAX(seq), 0) + 1 FROM tasks").fetchone()[0]
                task = new_task(task_id_of(seq), body, now_s, request_id, source, sim_time_s)
                db.execute(
                    "INSERT INTO tasks (seq, task_id, request_id, kind, state, robot_id, body,"
                    " record) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                    (
                        seq,
                        task.task_id,
                        request_id,
                        task.kind,
                        task.state,
                        None,
                        canon,
                        _pack(task),
                    ),
                )
                n = self._insert_history(task.task_id, task.history[-1])
                db.execute("COMMIT")
            except BaseException:
                db.execute("ROLLBACK")
                raise
            self._tasks[task.task_id] = task
            self._progress[task.task_id] = {}
            self._order.append(task.task_id)
            if request_id is not None:
                self._by_request[request_id] = task.task_id
            return task, True, self._event(n, task, None)

    def transition(
        self,
        task_id: str,
        state: str,
        now_s: float,
        *,
        robot_id: Any = ...,
        reason: str = "",
        sim_time_s: float | None = None,
        step: str | None = None,
        progress: dict[str, Any] | None = None,
    ) -> tuple[wire.FleetTask, wire.FleetEvent]:
        """Move a task to ``state`` (committed before it returns) and say so as an event.

        ``progress`` replaces the manager's execution progress in the same commit
        (default: cleared when the task leaves flight, else kept).

        Raises
        ------
        KeyError
            Unknown task.
        fleet.tasks.IllegalTransition
            The state machine does not allow it (nothing is written).
        """
        with self._lock:
            old = self._tasks[task_id]
            kw: dict[str, Any] = {} if robot_id is ... else {"robot_id": robot_id}
            task = advance(old, state, now_s, reason=reason, sim_time_s=sim_time_s, step=step, **kw)
            if progress is None:
                progress = {} if state in TERMINAL or state == "queued" else self._progress[task_id]
            db = self._db
            db.execute("BEGIN IMMEDIATE")
            try:
                db.execute(
                    "UPDATE tasks SET state = ?, robot_id = ?, record = ?, progress = ?"
                    " WHERE task_id = ?",
                    (task.state, task.robot_id, _pack(task), json.dumps(progress), task_id),
                )
                n = self._insert_history(task_id, task.history[-1])
                db.execute("COMMIT")
            except BaseException:
                db.execute("ROLLBACK")
                raise
            self._tasks[task_id] = task
            self._progress[task_id] = dict(progress)
            return task, self._event(n, task, old.state)

    def set_progress(
        self, task_id: str, progress: dict[str, Any], step: str | None = None
    ) -> wire.FleetTask:
        """Store the manager's execution progress of a task (and its ``step`` label),
        committed before it returns; not a state change (no history, no event)."""
        with self._lock:
            task = self._tasks[task_id]
            if step is not None and step != task.step:
                task = wire.replace(task, step=step)
            self._db.execute(
                "UPDATE tasks SET record = ?, progress = ? WHERE task_id = ?",
                (_pack(task), json.dumps(progress), task_id),
            )  # autocommit: one statement, one transaction
            self._tasks[task_id] = task
            self._progress[task_id] = dict(progress)
            return task

    def _insert_history(self, task_id: str, h: wire.FleetHistoryEntry) -> int:
        cur = self._db.execute(
            "INSERT INTO history (task_id, time_s, sim_time_s, state, robot_id, reason)"
            " VALUES (?, ?, ?, ?, ?, ?)",
            (task_id, h.time_s, h.sim_time_s, h.state, h.robot_id, h.reason),
        )
        return int(cur.lastrowid or 0)

    @staticmethod
    def _event(n: int, task: wire.FleetTask, previous: str | None) -> wire.FleetEvent:
        h = task.history[-1]
        return wire.FleetEvent(
            seq=n,
            task_id=task.task_id,
            kind=task.kind,
            state=task.state,
            previous=previous,
            robot_id=task.robot_id,
            time_s=h.time_s,
            sim_time_s=h.sim_time_s,
            reason=h.reason,
        )

    # ------------------------------------------------------------------ reads

    def get(self, task_id: str) -> wire.FleetTask | None:
        with self._lock:
            return self._tasks.get(task_id)

    def progress(self, task_id: str) -> dict[str, Any]:
        with self._lock:
            return dict(self._progress.get(task_id, {}))

    def by_request(self, request_id: str) -> wire.FleetTask | None:
        with self._lock:
            tid = self._by_request.get(request_id)
            return None if tid is None else self._tasks[tid]

    def list(
        self,
        states: Iterable[str] = (),
        robot_id: str | None = None,
        kind: str | None = None,
        limit: int | None = None,
    ) -> tuple[list[wire.FleetTask], int]:
        """Tasks in submission order matching every filter given (``states``: any
        of them), the newest ``limit``; and how many matched in all."""
        want = frozenset(states)
        with self._lock:
            out = [
                t
                for t in (self._tasks[i] for i in self._order)
                if (not want or t.state in want)
                and (robot_id is None or t.robot_id == robot_id)
                and (kind is None or t.kind == kind)
            ]
        total = len(out)
        if limit is not None and total > limit:
            out = out[total - limit :]
        return out, total

    def open_tasks(self) -> list[wire.FleetTask]:
        """Every task not done, failed or cancelled, in submission order."""
        return self.list(("queued", "assigned", "active"))[0]

    def __len__(self) -> int:
        with self._lock:
            return len(self._tasks)

    def task_ids(self) -> Sequence[str]:
        with self._lock:
            return tuple(self._order)

    def last_event_seq(self) -> int:
        with self._lock:
            row = self._db.execute("SELECT COALESCE(MAX(n), 0) FROM history").fetchone()
            return int(row[0])
