"""Dispatch tasks to a running fleet from your own code, through Zenoh queries only.

This is what an operator's script looks like: it connects to the fleet's Zenoh
router, waits for the fleet manager (its ``fleet/alive`` token), submits a few
tasks with :class:`fleet.client.FleetClient` (each with a request id, so
running the script twice does not make the tasks twice), follows them as they
change state and prints how they ended.

Start a fleet for it, either with the launcher, which runs the scenario's own
tasks and then keeps the fleet up for you::

    cobot run examples/busy_day --keep-alive --port 7450
    # prints: cobot run: fleet running: --connect tcp/127.0.0.1:7450 --key-root cobot

or as separate processes (each in its own terminal)::

    cobot router --listen tcp/127.0.0.1:7450
    cobot sim --world examples/transport.toml --connect tcp/127.0.0.1:7450
    cobot fleet --world examples/transport.toml --db out/fleet.db --connect tcp/127.0.0.1:7450
    cobot agent --id cobot1 --connect tcp/127.0.0.1:7450

then, in another terminal::

    python examples/dispatch.py --connect tcp/127.0.0.1:7450 --key-root cobot

The tasks below fit any of the example modules (a goto, a hold, a telepresence
call on a point); pass ``--robot ID`` to name the robot instead of letting the
fleet auction them. Exit status: 0 if every task ended done, 1 otherwise.
"""

from __future__ import annotations

import argparse
import sys
import time
import uuid

from cobot import net, so3, wire
from fleet.client import FleetClient, TaskRejected


def tasks(robot: str | None) -> list[dict[str, object]]:
    """The tasks this script dispatches (fields as ``cobot task submit`` takes them)."""
    facing = tuple(so3.rot_to_quat(so3.euler_xyz_to_rot((0.0, 0.0, 90.0))).tolist())
    out: list[dict[str, object]] = [
        {"kind": "goto", "position_m": [0.5, 1.0, 2.0], "quat_wxyz": list(facing)},
        {"kind": "telepresence", "target_m": [0.5, -2.5, 2.0], "standoff_m": 1.0, "duration_s": 5},
        {"kind": "hold", "duration_s": 3.0},
        {"kind": "goto", "position_m": [-0.5, 0.0, 1.5]},
    ]
    if robot is not None:
        for t in out:
            t["robot_id"] = robot
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--robot", metavar="ID", help="the robot that must do the tasks")
    p.add_argument("--timeout", type=float, default=300.0, metavar="S", help="wall s per task")
    p.add_argument(
        "--run-id",
        default=None,
        metavar="ID",
        help="request ids are '<run id>-<n>': the same run id never makes a task twice "
        "(default: a new one each time)",
    )
    net.add_net_arguments(p)  # --connect ENDPOINT, --key-root ROOT, ...
    args = p.parse_args(argv)
    run_id = args.run_id or uuid.uuid4().hex[:8]
    keys = net.keys_from_args(args)
    with net.open_session(net.net_config_from_args(args)) as session:
        try:
            return dispatch(FleetClient(session, keys), args, run_id)
        except net.NoReplyError as exc:
            print(f"the fleet stopped answering: {exc}", file=sys.stderr)
            return 1


def dispatch(fleet: FleetClient, args: argparse.Namespace, run_id: str) -> int:
    """Submit the tasks, follow them, print how they ended; 0 if all were done."""
    if not fleet.wait_ready(15.0):
        print(f"no fleet manager under key root {fleet.keys.root!r}", file=sys.stderr)
        return 1
    ids = []
    for n, task in enumerate(tasks(args.robot)):
        t0 = time.monotonic()
        try:
            tid = fleet.submit(task, request_id=f"{run_id}-{n}")
        except TaskRejected as exc:  # names every invalid field
            print(f"rejected: {exc}", file=sys.stderr)
            return 1
        ids.append(tid)
        print(f"submitted {tid} ({task['kind']}) in {1e3 * (time.monotonic() - t0):.1f} ms")
    with fleet.watch() as changes:  # every state change, as it happens
        left = set(ids)
        deadline = time.monotonic() + args.timeout * len(ids)
        while left and time.monotonic() < deadline:
            ev = changes.poll(1.0)
            if ev is not None and ev.task_id in ids:
                who = f" on {ev.robot_id}" if ev.robot_id else ""
                print(f"  {ev.task_id}: {ev.previous} -> {ev.state}{who}  {ev.reason[:70]}")
            left = {t for t in left if fleet.get(t).state not in ("done", "failed", "cancelled")}
    ok = True
    for tid in ids:
        t: wire.FleetTask = fleet.get(tid)
        first = next((h for h in t.history if h.state == "assigned"), None)
        wait = "-" if first is None else f"{first.time_s - t.created_s:.2f} s"
        print(
            f"{tid} {t.kind:<13} {t.state:<9} robot {t.robot_id or '-':<8} "
            f"submit->assigned {wait}  {t.reason}"
        )
        ok = ok and t.state == "done"
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
