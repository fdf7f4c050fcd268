"""An operator that stays connected, for the multi-host test (run in a host's namespace).

``python tests/multihost_operator.py OPERATOR_CONFIG ADMIN_CONFIG READY_TIMEOUT_S`` opens
one session with the operator's Zenoh config (and one with the admin's, for the
world's describe), waits (bounded) for the fleet's token and prints ``operator:
ready``; then reads one JSON request a line on stdin (``{"op": "submit", "task":
{...}, "request_id": "..."}``, ``{"op": "get", "task_id": ...}``, ``{"op": "list"}``,
``{"op": "robots"}``, ``{"op": "describe"}``) and prints one JSON line per request:
``{"ok": true, "value": ...}`` or ``{"ok": false, "error": "..."}``.

One session for the whole test: a fresh ``cobot task`` per query opens a session,
declares and waits for ``fleet/alive`` each time, which on a loaded machine (and
right after a partition) took longer than its 10 s. Unanswered queries are asked
again, bounded in count (a submit with the same request id: the fleet takes it once).
"""

from __future__ import annotations

import json
import sys
import time
from typing import Any

import msgspec

from cobot import net, wire
from fleet.client import FleetClient

#: tries per request when the fleet does not answer within the client's timeout, and
#: the time they may take (the fleet answered nothing for 27 s at load 30, right after
#: a partition, while its own requests to the cut-off robot timed out)
TRIES = 30
ASK_S = 150.0


def _describe(admin: Any) -> dict[str, Any]:
    req = wire.WorldRequest(op="describe")
    r = net.request(admin, wire.Keys().world(), req, wire.WorldReply, 5.0)
    return {
        "stats": json.loads(r.reason),
        "time_s": r.time_s,
        "bodies": {b.body_id: list(b.position_m) for b in r.bodies},
    }


def _do(fc: FleetClient, admin: Any, req: dict[str, Any]) -> Any:
    op = req["op"]
    if op == "describe":
        return _describe(admin)
    if op == "submit":
        return fc.submit(req["task"], request_id=req["request_id"], retries=0)
    if op == "get":
        return msgspec.to_builtins(fc.get(req["task_id"]))
    if op == "list":
        return [msgspec.to_builtins(t) for t in fc.list()]
    if op == "robots":
        return [msgspec.to_builtins(r) for r in fc.robots()]
    raise ValueError(f"unknown op {op!r}")


def main(config: str, admin_config: str, ready_timeout_s: float) -> int:
    with (
        net.open_session(net.NetConfig(config_file=config)) as session,
        net.open_session(net.NetConfig(config_file=admin_config)) as admin,
    ):
        fc = FleetClient(session, wire.Keys(), timeout_s=5.0)
        if not fc.wait_ready(ready_timeout_s):
            print(f"operator: no fleet token within {ready_timeout_s:g} s", flush=True)
            return 1
        print("operator: ready", flush=True)
        for line in sys.stdin:
            req = json.loads(line)
            out: dict[str, Any] = {"ok": False, "error": "no reply"}
            deadline = time.monotonic() + ASK_S
            for attempt in range(TRIES):
                if attempt and time.monotonic() > deadline:
                    break
                try:
                    out = {"ok": True, "value": _do(fc, admin, req)}
                    break
                except net.NoReplyError as exc:
                    out = {"ok": False, "error": f"no reply after {attempt + 1} tries: {exc}"}
                    time.sleep(0.5)
                except Exception as exc:  # the test shows what went wrong
                    out = {"ok": False, "error": repr(exc)}
                    break
            print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2], float(sys.argv[3])))
