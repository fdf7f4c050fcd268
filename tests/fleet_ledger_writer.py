"""A process that writes to a fleet ledger as fast as it can, printing a line after
every commit (``ack ...``): tests SIGKILL it mid-run and check nothing acked is lost.

Usage: ``python tests/fleet_ledger_writer.py DB``. Task ``i`` (request id ``req-i``)
is submitted, then taken through assigned, active and done, one commit each.
"""

from __future__ import annotations

import sys
import time

from cobot import wire
from fleet.ledger import Ledger

LIFE = ("assigned", "active", "done")


def main(path: str) -> None:
    led = Ledger(path)
    i = len(led)
    print("ready", flush=True)
    while True:
        body = wire.FleetTaskBody(kind="goto", position_m=(0.0, 0.0, float(i % 4)))
        task, created, _ = led.submit(body, time.time(), request_id=f"req-{i}")
        print(f"ack submit {task.task_id} req-{i} {int(created)}", flush=True)
        for state in LIFE:
            led.transition(task.task_id, state, time.time(), robot_id="r1", reason=f"{i}")
            print(f"ack {state} {task.task_id}", flush=True)
        i += 1


if __name__ == "__main__":
    main(sys.argv[1])
