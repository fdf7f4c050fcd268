"""Stand-in robots for the fleet manager's tests: real Zenoh peers that answer
``robot/<id>/task`` like an agent and publish ``Status`` and a liveliness token.

They are not the agent (no physics, no sim): a robot moves straight to its goal
at ``--speed`` m/s of its own simulated time (``--rate`` x wall time), counts a
goal reached after 0.5 s there, bids with the real :mod:`robot_agent.bidding`
from its position and battery, and docks in one simulated second. Every request
is printed (``op <op> <task id> ...``) so tests can check what the fleet asked.

Usage::

    python tests/fleet_robots.py --connect EP --key-root ROOT \
        --robot r1:0,0,1 [--robot r2:2,0,1:0.2] [--speed 1] [--rate 5] [--decline r2]

``ID:X,Y,Z[:SOC]`` per robot. The process runs until SIGTERM/SIGINT.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time

import numpy as np

from cobot import net, wire
from cobot.vehicle import space_cobot
from robot_agent.bidding import Capability, EnergyModel, bid, bid_reply

REACH_HOLD_S = 0.5
CAP = Capability.of(space_cobot("r"))
ENERGY = EnergyModel()


class FakeRobot:
    def __init__(self, session, keys, rid, pos, soc, speed, rate, decline, refuse_assign):
        self.rid, self.keys = rid, keys
        self.pos = np.array(pos, float)
        self.quat = (1.0, 0.0, 0.0, 0.0)
        self.soc = soc
        self.speed, self.rate = speed, rate
        self.decline, self.refuse_assign = decline, refuse_assign
        self.t0 = time.monotonic()
        self.lock = threading.Lock()
        self.seq = 0
        self.goal: dict | None = None  # position, task_id, kind, since
        self.state = "none"
        self.mode = "idle"
        self.docked_to: str | None = None
        self.drops = net.DropCounter()
        self.pub = session.declare_publisher(keys.status(rid))
        self.q = session.declare_queryable(
            keys.task(rid),
            net.guarded_queryable(self.on_task, wire.TaskRequest, self.drops, keys.task(rid)),
        )
        self.token = session.liveliness().declare_token(keys.alive(rid))

    def now(self) -> float:
        return (time.monotonic() - self.t0) * self.rate

    def say(self, text: str) -> None:
        sys.stdout.write(f"{self.rid} {text}\n")
        sys.stdout.flush()

    def on_task(self, key: str, req: wire.TaskRequest) -> wire.TaskReply:
        with self.lock:
            return self._task(req)

    def _reply(self, req, ok=True, reason="", **detail) -> wire.TaskReply:
        detail["time_s"] = self.now()
        return wire.TaskReply(
            ok=ok, reason=reason, robot_id=self.rid, task_id=req.task_id, detail=detail
        )

    def _task(self, req: wire.TaskRequest) -> wire.TaskReply:
        extra = ""
        if req.position_m is not None:
            extra = " " + ",".join(f"{x:.6f}" for x in (*req.position_m, *req.quat_wxyz))
        self.say(f"op {req.op} {req.task_id or '-'}{extra}")
        if req.op == "bid":
            if self.decline:
                return self._reply(req, False, "bid: declined by --decline")
            b = bid(CAP, ENERGY, req.task, self.pos, self.soc)
            return bid_reply(self.rid, req.task_id, b)
        if req.op == "assign":
            if self.refuse_assign:
                return self._reply(req, False, "assign: refused by --refuse-assign")
            return self._reply(req)
        if req.op == "goto":
            if self.docked_to is not None:
                return self._reply(req, False, "docked: undock first")
            self.seq += 1
            self.goal = {
                "position": np.array(req.position_m),
                "task_id": req.task_id,
                "kind": "goto",
                "since": None,
            }
            self.quat = req.quat_wxyz
            self.state, self.mode = "active", "goto"
            self.publish()
            return self._reply(req, goal_seq=self.seq)
        if req.op == "dock":
            self.seq += 1
            self.goal = {
                "position": self.pos.copy(),
                "task_id": req.task_id,
                "kind": "dock",
                "since": self.now(),
                "target": req.target_id,
            }
            self.state, self.mode = "active", "docking"
            self.publish()
            return self._reply(req, goal_seq=self.seq)
        if req.op == "undock":
            if self.docked_to is None:
                return self._reply(req, False, "undock: not coupled")
            self.docked_to, self.goal, self.state, self.mode = None, None, "none", "hold"
            self.publish()
            return self._reply(req)
        if req.op == "hold":
            self.goal, self.state, self.mode = None, "none", "hold"
            self.publish()
            return self._reply(req)
        if req.op == "cancel":
            hit = self.goal is not None and (
                req.task_id is None or self.goal["task_id"] == req.task_id
            )
            if hit:
                self.goal, self.state, self.mode = None, "none", "hold"
            return self._reply(req, cancelled=hit)
        return self._reply(req, False, f"{req.op}: not supported by the stand-in")

    def step(self, dt_s: float) -> None:
        with self.lock:
            g = self.goal
            t = self.now()
            if self.docked_to is not None:
                self.soc = min(1.0, self.soc + 0.05 * dt_s)
                self.mode = "charging" if self.soc < 1.0 else "docked"
            if g is None or self.state != "active":
                return
            if g["kind"] == "dock":
                if t - g["since"] >= 1.0:
                    self.docked_to = g.get("target")
                    self.state, self.mode = "reached", "docked"
                    self.publish()
                return
            d = g["position"] - self.pos
            dist = float(np.linalg.norm(d))
            move = self.speed * dt_s
            if dist > move:
                self.pos += d / dist * move
                return
            self.pos = g["position"].copy()
            if g["since"] is None:
                g["since"] = t
            if t - g["since"] >= REACH_HOLD_S:
                self.state = "reached"
                self.publish()

    def publish(self) -> None:
        g = self.goal
        st = wire.Status(
            robot_id=self.rid,
            time_s=self.now(),
            mode=self.mode,
            task_id=None if g is None else g["task_id"],
            battery_soc=self.soc,
            goal_state=self.state,
            goal_seq=self.seq,
            goal_position_m=None if g is None else tuple(g["position"]),
        )
        self.pub.put(wire.encode(st))

    def close(self) -> None:
        for d in (self.token, self.q, self.pub):
            d.undeclare()


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--robot", action="append", required=True)
    p.add_argument("--speed", type=float, default=1.0, help="m per simulated s")
    p.add_argument("--rate", type=float, default=5.0, help="simulated s per wall s")
    p.add_argument("--decline", action="append", default=[])
    p.add_argument("--refuse-assign", action="append", default=[])
    net.add_net_arguments(p)
    args = p.parse_args()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    keys = net.keys_from_args(args)
    with net.open_session(net.net_config_from_args(args)) as session:
        robots = []
        for spec in args.robot:
            parts = spec.split(":")
            pos = tuple(float(x) for x in parts[1].split(","))
            soc = float(parts[2]) if len(parts) > 2 else 0.9
            robots.append(
                FakeRobot(
                    session,
                    keys,
                    parts[0],
                    pos,
                    soc,
                    args.speed,
                    args.rate,
                    parts[0] in args.decline,
                    parts[0] in args.refuse_assign,
                )
            )
        print("ready", flush=True)
        last = time.monotonic()
        n = 0
        while not stop.wait(0.02):
            now = time.monotonic()
            for r in robots:
                r.step((now - last) * r.rate)
                if n % 5 == 0:
                    with r.lock:
                        r.publish()  # 10 Hz, like the agent
            last = now
            n += 1
        for r in robots:
            r.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
