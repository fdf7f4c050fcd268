"""An outside tool drives the fleet in JSON: the ``zenoh`` command of zenoh-cli (no
msgpack, no project code) submits, gets, lists and cancels tasks of a real fleet
manager process with stand-in robots (tests/fleet_robots.py), over a real router."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import pytest
from cobot_procs import REPO, Proc, child_env, cobot_argv, wait_until
from fleet_scenarios import fleet_scenario

SCENARIO = fleet_scenario("fleet-json", robots=1, payloads=False)

ZENOH = shutil.which("zenoh", path=str(Path(sys.executable).parent))


@pytest.fixture
def fleet(router, tmp_path, no_orphans):
    """(key root, router endpoint) of a running manager and one stand-in robot."""
    root = "j" + uuid.uuid4().hex[:12]
    scn = tmp_path / "scenario.toml"
    scn.write_text(SCENARIO)
    common = ("--connect", router, "--key-root", root)
    procs = [
        Proc(
            cobot_argv("fleet", "--world", str(scn), "--db", str(tmp_path / "f.db"), *common),
            "cobot fleet: ready",
        ),
        Proc(
            [sys.executable, "tests/fleet_robots.py", *common, "--robot", "r1:0,0,1"]
            + ["--speed", "2", "--rate", "5"],
            "ready",
        ),
    ]
    yield root, router
    for p in reversed(procs):
        p.stop()


def zenoh_get(router: str, selector: str, value: dict) -> tuple[list[dict], list[dict]]:
    """The replies (one JSON object per line) and the errors of one ``zenoh get``."""
    out = subprocess.run(
        [ZENOH, "--mode", "client", "--connect", router, "get", "-s", selector]
        + ["--encoder", "json", "-v", json.dumps(value), "--decoder", "json"],
        cwd=REPO,
        env=child_env(),
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert out.returncode == 0, out.stderr
    errors = []
    for line in out.stderr.splitlines():  # zenoh-cli logs "Received error (b'...') on get(...)"
        if "Received error (b'" in line:
            errors.append(json.loads(line.split("(b'", 1)[1].rsplit("') on get", 1)[0]))
    return [json.loads(line) for line in out.stdout.splitlines() if line.strip()], errors


@pytest.mark.skipif(ZENOH is None, reason="zenoh-cli (the dev extra) is not installed")
def test_zenoh_cli_submits_gets_lists_and_cancels_in_json(fleet):
    root, router = fleet
    query = {"type": "fleet_query", "schema": 1}

    def r1_available() -> bool:
        (roster,), _ = zenoh_get(router, f"{root}/fleet/robots", query)
        return any(r["robot_id"] == "r1" and r.get("available") for r in roster["robots"])

    assert wait_until(r1_available, 30.0)
    submit = {"type": "fleet_submit", "schema": 1, "request_id": "json-1"}
    goto = {"kind": "goto", "position_m": [2.5, 0.0, 1.0]}
    (sub,), errs = zenoh_get(router, f"{root}/fleet/tasks/submit", submit | {"task": goto})
    assert errs == [] and sub["type"] == "fleet_reply" and sub["ok"] and sub["created"]
    tid = sub["task_id"]
    assert sub["task"]["body"]["position_m"] == [2.5, 0.0, 1.0]

    def state() -> str:
        (got,), _ = zenoh_get(router, f"{root}/fleet/tasks/{tid}", query)
        return got["task"]["state"]

    assert wait_until(lambda: state() == "done", 40.0)
    # A long hold: list it, then cancel it in flight.
    hold = {"kind": "hold", "duration_s": 600.0, "robot_id": "r1"}
    (sub2,), _ = zenoh_get(
        router, f"{root}/fleet/tasks/submit", submit | {"request_id": "json-2", "task": hold}
    )
    tid2 = sub2["task_id"]
    (listed,), _ = zenoh_get(router, f"{root}/fleet/tasks", query)
    assert listed["type"] == "fleet_list" and listed["total"] == 2
    assert [t["task_id"] for t in listed["tasks"]] == [tid, tid2]
    assert listed["tasks"][0]["state"] == "done" and listed["tasks"][1]["kind"] == "hold"
    (cancel,), _ = zenoh_get(
        router, f"{root}/fleet/tasks/{tid2}/cancel", query | {"reason": "from json"}
    )
    assert cancel["ok"] and cancel["task"]["state"] == "cancelled"
    assert cancel["task"]["reason"] == "from json"
    # Bad input: the error comes back in JSON, naming the field.
    bad = goto | {"position_m": [1.0, "x", 1.0]}
    replies, errs = zenoh_get(router, f"{root}/fleet/tasks/submit", submit | {"task": bad})
    assert replies == [] and errs[0]["type"] == "error"
    assert errs[0]["reason"] == "fleet_submit.task.position_m[1]: expected a number, got str"
