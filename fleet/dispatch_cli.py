"""``cobot task submit|list|get|cancel|watch|robots``: the fleet from the command line.

Only Zenoh queries and subscriptions (through :class:`fleet.client.FleetClient`),
as any user's script would do. Examples::

    cobot task submit goto --position 1,0,1 --attitude-deg 0,0,90
    cobot task submit telepresence --target-id crew1 --standoff 1.2 --duration 60
    cobot task submit transport --payload box1 --destination 2,1,1 --wait
    cobot task submit --json '{"kind": "dock", "dock_id": "nearest", "robot_id": "r2"}'
    cobot task list --state queued --state active
    cobot task get t-000003
    cobot task cancel t-000003 --reason "crew changed their mind"
    cobot task watch --count 5

Exit status: 0 done, 1 refused (invalid task, unknown id, a task that ended
badly with ``--wait``, no manager answering), 2 bad arguments.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from typing import Any

from cobot import net, so3, wire
from cobot.errors import UsageError
from fleet.client import FleetClient, FleetError, TaskRejected, body_of

HELP = "talk to the fleet manager: submit, list, get, cancel, watch tasks; the robot roster"


def _floats(n: int, flag: str) -> Any:
    def parse(text: str) -> tuple[float, ...]:
        try:
            v = tuple(float(x) for x in text.replace(" ", "").split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"{flag}: expected {n} numbers like 1,0,2") from None
        if len(v) != n:
            raise argparse.ArgumentTypeError(f"{flag}: expected {n} numbers, got {len(v)}")
        return v

    return parse


def _quat(deg: tuple[float, ...] | None) -> tuple[float, ...] | None:
    if deg is None:
        return None
    return tuple(map(float, so3.rot_to_quat(so3.euler_xyz_to_rot(deg))))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)

    s = sub.add_parser("submit", help="submit a task; prints its id")
    s.add_argument("kind", nargs="?", help=f"one of {', '.join(wire.FLEET_TASK_KINDS)}")
    s.add_argument("--json", dest="json_task", metavar="JSON", help="the whole task as a JSON map")
    s.add_argument("--robot", metavar="ID", help="the robot that must do it (default: auction)")
    s.add_argument("--position", type=_floats(3, "--position"), metavar="X,Y,Z", help="goto: m")
    s.add_argument("--attitude-deg", type=_floats(3, "--attitude-deg"), metavar="R,P,Y")
    s.add_argument("--target", type=_floats(3, "--target"), metavar="X,Y,Z", help="telepresence")
    s.add_argument("--target-id", metavar="ID", help="telepresence: a body to face")
    s.add_argument("--standoff", type=float, metavar="M", help="telepresence distance, m")
    s.add_argument("--duration", type=float, metavar="S", help="telepresence, hold: s")
    s.add_argument("--payload", metavar="ID", help="transport: the payload")
    s.add_argument("--destination", type=_floats(3, "--destination"), metavar="X,Y,Z")
    s.add_argument("--destination-attitude-deg", type=_floats(3, "--destination-attitude-deg"))
    s.add_argument("--dock", metavar="ID", help='dock: a station or "nearest"')
    s.add_argument("--charge-to", type=float, metavar="SOC", help="dock: charge, then undock")
    s.add_argument("--max-speed", type=float, metavar="M_S")
    s.add_argument("--priority", type=int)
    s.add_argument("--request-id", metavar="ID", help="makes a retried submit idempotent")
    s.add_argument("--wait", action="store_true", help="wait until it is done, failed or cancelled")
    s.add_argument("--timeout", type=float, default=600.0, metavar="S", help="for --wait (600)")

    ls = sub.add_parser("list", help="list tasks")
    ls.add_argument("--state", action="append", choices=wire.FLEET_TASK_STATES)
    ls.add_argument("--robot", metavar="ID")
    ls.add_argument("--kind", choices=wire.FLEET_TASK_KINDS)
    ls.add_argument("--limit", type=int, default=1000)

    g = sub.add_parser("get", help="one task with its history")
    g.add_argument("task_id")

    c = sub.add_parser("cancel", help="cancel a task")
    c.add_argument("task_id")
    c.add_argument("--reason", default="", help="kept in the task's history")

    w = sub.add_parser("watch", help="print state changes as they happen")
    w.add_argument("--id", dest="task_id", metavar="ID", help="only this task")
    w.add_argument("--count", type=int, metavar="N", help="stop after N changes")
    w.add_argument("--timeout", type=float, metavar="S", help="stop after S s without one")

    sub.add_parser("robots", help="the robot roster: presence, mode, battery, task")

    for p in (s, ls, g, c, w, sub.choices["robots"]):
        p.add_argument("--json-out", action="store_true", help="print JSON instead of text")
        p.add_argument(
            "--ready-timeout",
            type=float,
            default=10.0,
            metavar="S",
            help="wait this long for the fleet manager to be there (default 10)",
        )
        net.add_net_arguments(p)


def _task_body(args: argparse.Namespace) -> wire.FleetTaskBody:
    if args.json_task is not None:
        try:
            d = json.loads(args.json_task)
        except json.JSONDecodeError as exc:
            raise UsageError(f"--json: not JSON ({exc})") from None
        if args.kind is not None:
            d.setdefault("kind", args.kind)
    else:
        if args.kind is None:
            raise UsageError("submit: give the kind (or --json)")
        d = {"kind": args.kind}
    fields = {
        "robot_id": args.robot,
        "position_m": args.position,
        "quat_wxyz": _quat(args.attitude_deg),
        "target_m": args.target,
        "target_id": args.target_id,
        "standoff_m": args.standoff,
        "duration_s": args.duration,
        "payload_id": args.payload,
        "destination_m": args.destination,
        "destination_quat_wxyz": _quat(args.destination_attitude_deg),
        "dock_id": args.dock,
        "charge_to_soc": args.charge_to,
        "max_speed_m_s": args.max_speed,
        "priority": args.priority,
    }
    d.update({k: v for k, v in fields.items() if v is not None})
    try:
        return body_of(d)
    except wire.WireError as exc:
        raise UsageError(f"invalid task: {exc}") from None


def _task_json(t: wire.FleetTask) -> dict[str, Any]:
    out: dict[str, Any] = {
        "task_id": t.task_id,
        "kind": t.kind,
        "state": t.state,
        "robot_id": t.robot_id,
        "request_id": t.request_id,
        "source": t.source,
        "reason": t.reason,
        "step": t.step,
        "created_s": t.created_s,
        "assigned_s": t.assigned_s,
        "started_s": t.started_s,
        "ended_s": t.ended_s,
        "attempts": t.attempts,
        "body": {
            k: getattr(t.body, k)
            for k in type(t.body).__struct_fields__
            if getattr(t.body, k) is not None
        },
    }
    if t.history:
        out["history"] = [
            {
                "time_s": h.time_s,
                "sim_time_s": h.sim_time_s,
                "state": h.state,
                "robot_id": h.robot_id,
                "reason": h.reason,
            }
            for h in t.history
        ]
    return out


def _line(t: wire.FleetTask) -> str:
    return (
        f"{t.task_id:<10} {t.kind:<13} {t.state:<10} {t.robot_id or '-':<10} "
        f"{t.step or '-':<14} {t.reason}"
    )


def _print(args: argparse.Namespace, obj: Any, text: str) -> None:
    sys.stdout.write((json.dumps(obj, sort_keys=True) if args.json_out else text) + "\n")
    sys.stdout.flush()


def run(args: argparse.Namespace) -> int:
    body = _task_body(args) if args.action == "submit" else None
    netcfg = net.net_config_from_args(args)
    keys = net.keys_from_args(args)
    try:
        with net.open_session(netcfg) as session:
            fc = FleetClient(session, keys)
            if not fc.wait_ready(args.ready_timeout):
                sys.stderr.write(
                    f"cobot task: no fleet manager ({keys.fleet_alive()} not seen within "
                    f"{args.ready_timeout:g} s)\n"
                )
                return 1
            return _act(args, fc, body)
    except TaskRejected as exc:
        sys.stderr.write(f"cobot task: {exc}\n")
        return 1
    except (FleetError, net.NoReplyError, net.RemoteError, TimeoutError) as exc:
        sys.stderr.write(f"cobot task: {exc}\n")
        return 1


def _act(args: argparse.Namespace, fc: FleetClient, body: wire.FleetTaskBody | None) -> int:
    a = args.action
    if a == "submit":
        assert body is not None
        tid = fc.submit(body, request_id=args.request_id)
        if not args.wait:
            _print(args, {"task_id": tid}, tid)
            return 0
        t = fc.wait(tid, timeout_s=args.timeout)
        _print(args, _task_json(t), _line(t))
        return 0 if t.state == "done" else 1
    if a == "list":
        tasks = fc.list(args.state, args.robot, args.kind, args.limit)
        _print(args, [_task_json(t) for t in tasks], "\n".join(_line(t) for t in tasks) or "(none)")
        return 0
    if a == "get":
        t = fc.get(args.task_id)
        hist = "\n".join(
            f"  {h.time_s:.3f} {h.state:<10} {h.robot_id or '-':<10} {h.reason}" for h in t.history
        )
        _print(args, _task_json(t), _line(t) + ("\n" + hist if hist else ""))
        return 0
    if a == "cancel":
        t = fc.cancel(args.task_id, args.reason)
        _print(args, _task_json(t), _line(t))
        return 0
    if a == "watch":
        n = 0
        for ev in fc.watch(args.task_id, args.timeout):
            d = {k: getattr(ev, k) for k in type(ev).__struct_fields__}
            _print(
                args,
                d,
                f"{ev.seq:>6} {ev.task_id:<10} {ev.previous or '-':>9} -> "
                f"{ev.state:<10} {ev.robot_id or '-':<10} {ev.reason}",
            )
            n += 1
            if args.count is not None and n >= args.count:
                break
        return 0
    if a == "robots":
        rs = fc.robots()
        rows = [
            f"{r.robot_id:<10} {'present' if r.present else 'gone':<8} {r.mode or '-':<10} "
            f"{'-' if r.battery_soc is None else f'{r.battery_soc:.2f}':>5} {r.task_id or '-':<10} "
            f"{'available' if r.available else r.why}"
            for r in rs
        ]
        _print(
            args,
            [{k: getattr(r, k) for k in type(r).__struct_fields__} for r in rs],
            "\n".join(rows) or "(none)",
        )
        return 0
    raise UsageError(f"unknown action {a!r}")


def main(argv: Sequence[str] | None = None) -> int:  # pragma: no cover - via launch.cli
    p = argparse.ArgumentParser(prog="cobot task")
    add_arguments(p)
    return run(p.parse_args(argv))
