"""Stand-in robots (and, with ``--world``, a stand-in simulator) for the fleet
manager's tests: real Zenoh peers that answer ``robot/<id>/task`` like an agent
and publish ``Status`` and a liveliness token.

They are not the agent (no physics, no sim): a robot moves straight to its goal
at ``--speed`` m/s of its own simulated time (``--rate`` x wall time), counts a
goal reached after 0.5 s there, bids with the real :mod:`robot_agent.bidding`
from its position and battery, and docks in ``--dock-s`` simulated seconds.
Every request is printed (``op <op> <task id> ...``) so tests can check what the
fleet asked.

With ``--world`` the process also plays the simulator's part the fleet uses:
``sim/world`` answers ``describe`` (every robot and ``--payload``, their poses,
vehicles and the coupling links) and ``uncouple`` (from anyone), and
``sim/events`` carries ``coupled``/``uncoupled``. A dock then puts the robot's
port on the target's port (:func:`fleet.plan.mate_pose`), couples the two and
publishes the event; welded bodies move together (translation) when their
stack's leader flies; stacks follow the agents' rules (leader: the lowest live
robot id; members refuse goals, ``stacked`` mode; ``already coupled`` and ``not
coupled`` refusals). A robot named on ``<root>/test/vanish`` vanishes like a
SIGKILLed agent: token, queryable and status gone, its body (and whatever is
welded to it) left in the world. ``--stall-describe-s`` plays a loaded
simulator: for that long after each coupling, ``describe`` answers only late.

Usage::

    python tests/fleet_robots.py --connect EP --key-root ROOT \
        --robot r1:0,0,1 [--robot r2:2,0,1:0.2] [--speed 1] [--rate 5] [--decline r2] \
        [--world] [--payload crate:1,1.5,1:12] [--coupled r1:bottom:crate:grip] \
        [--stall-describe-s 1.5]

``ID:X,Y,Z[:SOC]`` per robot (SOC ``none``: not known), ``ID:X,Y,Z:MASS[:RADIUS]``
per payload. The process runs until SIGTERM/SIGINT.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time

import numpy as np
import zenoh

from cobot import net, wire
from cobot.vehicle import MassProperties, Port, Vehicle, space_cobot
from fleet.plan import BodyState as _Pose
from fleet.plan import mate_pose, port_in_world
from robot_agent.bidding import Capability, EnergyModel, bid, bid_reply

REACH_HOLD_S = 0.5
CAP = Capability.of(space_cobot("r"))
ENERGY = EnergyModel()
IDENTITY = (1.0, 0.0, 0.0, 0.0)


class FakeWorld:
    """Bodies, poses and coupling links; optionally served on ``sim/world``."""

    def __init__(self, session, keys, now, serve: bool, stall_s: float = 0.0) -> None:
        self.lock = threading.RLock()
        self.stall_s = stall_s  # describes this long after each coupling do not answer
        self.stall_until = 0.0
        self.now = now
        self.stepped_s: float | None = None  # the clock the poses are at (the last step)
        self.bodies: dict[str, dict] = {}
        self.links: dict[frozenset, tuple[str, str, str, str]] = {}
        self.dead: set[str] = set()
        self.drops = net.DropCounter()
        self.q = self.pub = None
        if serve:
            self.pub = session.declare_publisher(keys.events())
            # sim/world and its describe and uncouple keys (as the sim serves them)
            self.q = session.declare_queryable(
                f"{keys.world()}/**",
                net.guarded_queryable(self.on_world, wire.WorldRequest, self.drops),
            )

    # -- bodies
    def add(self, body_id, kind, pos, vehicle) -> None:
        with self.lock:
            self.bodies[body_id] = {
                "kind": kind,
                "pos": np.array(pos, float),
                "quat": IDENTITY,
                "vehicle": vehicle,
            }

    def pos(self, body_id) -> np.ndarray:
        with self.lock:
            return self.bodies[body_id]["pos"].copy()

    def knows(self, body_id) -> bool:
        return body_id in self.bodies

    def port(self, body_id, name):
        b = self.bodies[body_id]
        p = b["vehicle"].port(name)
        return p, port_in_world(_Pose(body_id, b["kind"], tuple(b["pos"]), b["quat"]), p)

    # -- the coupling graph
    def component(self, body_id) -> set[str]:
        with self.lock:
            seen, todo = {body_id}, [body_id]
            while todo:
                x = todo.pop()
                for k in self.links:
                    if x in k:
                        for y in k:
                            if y not in seen:
                                seen.add(y)
                                todo.append(y)
            return seen

    def linked(self, a, b=None) -> bool:
        with self.lock:
            return any(a in k and (b is None or b in k) for k in self.links)

    def move(self, body_id, delta) -> None:
        with self.lock:
            for m in self.component(body_id):
                self.bodies[m]["pos"] = self.bodies[m]["pos"] + delta

    def dock(self, rid, own_port, target, target_port) -> None:
        """Put ``rid``'s port on the target's (its stack moves with it) and couple."""
        with self.lock:
            own = self.bodies[rid]["vehicle"].port(own_port)
            _, (point, axis) = self.port(target, target_port)
            pos, quat = mate_pose(point, axis, own, 0.0)
            self.move(rid, np.array(pos) - self.bodies[rid]["pos"])
            self.bodies[rid]["quat"] = quat
            self.links[frozenset((rid, target))] = (rid, own_port, target, target_port)
            self.stall_until = time.monotonic() + self.stall_s
        self.event("coupled", (rid, target), {"ports": [own_port, target_port]})

    def uncouple(self, body_id, other=None) -> list[str]:
        with self.lock:
            keys = [k for k in self.links if body_id in k and (other is None or other in k)]
            if not keys:
                what = "anything" if other is None else repr(other)
                raise ValueError(f"body {body_id!r} is not coupled to {what}")
            gone = [self.links.pop(k) for k in sorted(keys, key=sorted)]
        out = []
        for a, pa, b, pb in gone:
            o = b if a == body_id else a
            ports = [pa, pb] if a == body_id else [pb, pa]
            self.event("uncoupled", (body_id, o), {"ports": ports})
            out.append(o)
        return out

    def role(self, rid) -> tuple[str, str | None, str | None]:
        """(stack role, stack id, leader) as the agents elect them."""
        with self.lock:
            comp = self.component(rid)
            if len(comp) < 2:
                return "none", None, None
            live = sorted(
                m for m in comp if self.bodies[m]["kind"] == "robot" and m not in self.dead
            )
            leader = live[0] if live else None
            return ("leader" if rid == leader else "member"), f"stack-{min(comp)}", leader

    def event(self, kind, bodies, detail) -> None:
        if self.pub is None:
            return
        t = self.now()
        ev = wire.Event(kind=kind, tick=int(t * 100), time_s=t, bodies=bodies, detail=detail)
        self.pub.put(wire.encode(ev))

    # -- sim/world
    def on_world(self, key, req: wire.WorldRequest) -> wire.WorldReply:
        if req.op == "uncouple":
            try:
                self.uncouple(req.body_id, req.other_id)
            except (ValueError, KeyError) as exc:
                return wire.WorldReply(ok=False, reason=f"uncouple: {exc}")
            print(f"world uncouple {req.body_id} {req.other_id} by {req.requester}", flush=True)
            return wire.WorldReply(ok=True, body_id=req.body_id, links=self.wire_links())
        if req.op != "describe":
            return wire.WorldReply(ok=False, reason=f"{req.op}: not supported by the stand-in")
        late = self.stall_until - time.monotonic()
        if late > 0:  # like a loaded simulator: the answer comes after the asker gave up
            time.sleep(late)
            return wire.WorldReply(ok=False, reason="describe: stalled (--stall-describe-s)")
        with self.lock:
            infos = []
            for bid_, b in sorted(self.bodies.items()):
                role, stack, _ = self.role(bid_)
                infos.append(
                    wire.BodyInfo(
                        body_id=bid_,
                        kind=b["kind"],
                        position_m=tuple(map(float, b["pos"])),
                        quat_wxyz=b["quat"],
                        vehicle=b["vehicle"],
                        stack_id=stack,
                    )
                )
            # the poses' own time, as a simulator's describe gives it
            t = self.now() if self.stepped_s is None else self.stepped_s
            return wire.WorldReply(ok=True, time_s=t, bodies=tuple(infos), links=self.wire_links())

    def wire_links(self) -> tuple[wire.CouplingLink, ...]:
        with self.lock:
            return tuple(
                wire.CouplingLink(body_a=a, port_a=pa, body_b=b, port_b=pb)
                for a, pa, b, pb in (self.links[k] for k in sorted(self.links, key=sorted))
            )

    def close(self) -> None:
        for d in (self.q, self.pub):
            if d is not None:
                d.undeclare()


class FakeRobot:
    def __init__(
        self, session, keys, world, rid, soc, speed, rate, decline, refuse_assign, dock_s, t0
    ):
        self.rid, self.keys, self.world = rid, keys, world
        self.soc = soc
        self.speed, self.rate = speed, rate
        self.decline, self.refuse_assign = decline, refuse_assign
        self.dock_s = dock_s
        self.t0 = t0
        self.lock = threading.Lock()
        self.seq = 0
        self.goal: dict | None = None  # position, task_id, kind, since
        self.state = "none"
        self.mode = "idle"
        self.docked_to: str | None = None  # a dock the world does not know (charging)
        self.vanished = False
        self.drops = net.DropCounter()
        self.pub = session.declare_publisher(keys.status(rid))
        self.q = session.declare_queryable(
            keys.task(rid),
            net.guarded_queryable(self.on_task, wire.TaskRequest, self.drops, keys.task(rid)),
        )
        self.token = session.liveliness().declare_token(keys.alive(rid))

    @property
    def pos(self) -> np.ndarray:
        return self.world.pos(self.rid)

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
        elif req.target_id is not None:
            extra = f" {req.target_id}"
        self.say(f"op {req.op} {req.task_id or '-'}{extra}")
        if req.position_m is not None:  # where everything is as the goal comes in
            with self.world.lock:
                seen = " ".join(
                    f"{b}=" + ",".join(f"{x:.6f}" for x in self.world.pos(b))
                    for b in sorted(self.world.bodies)
                )
                self.say(f"seen {self.world.stepped_s} {seen}")
        w = self.world
        role, _, leader = w.role(self.rid)
        if role == "member" and req.op in ("goto", "hold", "dock"):
            return self._reply(req, False, f"stacked: send goals to leader {leader}")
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
            self.state, self.mode = "active", "goto"
            self.publish()
            return self._reply(req, goal_seq=self.seq)
        if req.op == "dock":
            if w.linked(self.rid, req.target_id):
                return self._reply(req, False, f"target_id: already coupled to {req.target_id!r}")
            self.seq += 1
            self.goal = {
                "position": self.pos,
                "task_id": req.task_id,
                "kind": "dock",
                "since": self.now(),
                "target": req.target_id,
                "target_port": req.target_port,
                "port": req.port or "bottom",
            }
            self.state, self.mode = "active", "docking"
            self.publish()
            return self._reply(req, goal_seq=self.seq)
        if req.op == "undock":
            if self.docked_to is not None and not w.linked(self.rid):
                self.docked_to, self.goal, self.state, self.mode = None, None, "none", "hold"
                self.publish()
                return self._reply(req)
            if not w.linked(self.rid):
                return self._reply(req, False, "undock: not coupled")
            if req.target_id is not None and not w.linked(self.rid, req.target_id):
                return self._reply(req, False, f"undock: not coupled to {req.target_id!r}")
            w.uncouple(self.rid, req.target_id)
            self.seq += 1  # an undock counts as a goal, as with the agent
            self.goal = {
                "position": self.pos,
                "task_id": req.task_id,
                "kind": "undock",
                "since": self.now(),
            }
            self.state, self.mode = "reached", "hold"
            self.publish()
            return self._reply(req, goal_seq=self.seq)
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
            if self.vanished:
                return
            g = self.goal
            t = self.now()
            if self.docked_to is not None:
                self.soc = min(1.0, (self.soc or 0.0) + 0.05 * dt_s)
                self.mode = "charging" if self.soc < 1.0 else "docked"
            if g is None or self.state != "active":
                return
            if g["kind"] == "dock":
                if t - g["since"] >= self.dock_s:
                    target = g.get("target")
                    if self.world.knows(target):
                        port = g["target_port"] or (
                            "grip" if self.world.bodies[target]["kind"] == "payload" else "top"
                        )
                        self.world.dock(self.rid, g["port"], target, port)
                        self.state, self.mode = "reached", "hold"
                    else:
                        self.docked_to = target
                        self.state, self.mode = "reached", "docked"
                    self.publish()
                return
            d = g["position"] - self.pos
            dist = float(np.linalg.norm(d))
            move = self.speed * dt_s
            if dist > move:
                self.world.move(self.rid, d / dist * move)
                return
            self.world.move(self.rid, d)
            if g["since"] is None:
                g["since"] = t
            if t - g["since"] >= REACH_HOLD_S:
                self.state = "reached"
                self.publish()

    def publish(self) -> None:
        if self.vanished:
            return
        g = self.goal
        role, stack, _ = self.world.role(self.rid)
        mode = "stacked" if role == "member" else self.mode
        st = wire.Status(
            robot_id=self.rid,
            time_s=self.now(),
            mode=mode,
            task_id=None if g is None else g["task_id"],
            battery_soc=self.soc,
            goal_state=self.state,
            goal_seq=self.seq,
            goal_position_m=None if g is None else tuple(g["position"]),
            stack_role=role,
            stack_id=stack,
        )
        self.pub.put(wire.encode(st))

    def vanish(self) -> None:
        """Like a SIGKILLed agent: token, queryable and status gone; the body stays."""
        with self.lock:
            if self.vanished:
                return
            self.vanished = True
            self.world.dead.add(self.rid)
        self.close()  # outside the lock: a task callback may be waiting for it
        self.say("vanished")

    def close(self) -> None:
        for d in (self.token, self.q, self.pub):
            try:
                d.undeclare()
            except Exception:
                pass


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--robot", action="append", required=True)
    p.add_argument("--speed", type=float, default=1.0, help="m per simulated s")
    p.add_argument("--rate", type=float, default=5.0, help="simulated s per wall s")
    p.add_argument("--dock-s", type=float, default=1.0, help="simulated s a dock takes")
    p.add_argument("--decline", action="append", default=[])
    p.add_argument("--refuse-assign", action="append", default=[])
    p.add_argument("--world", action="store_true", help="serve sim/world and sim/events")
    p.add_argument("--payload", action="append", default=[], help="ID:X,Y,Z:MASS[:RADIUS]")
    p.add_argument("--coupled", action="append", default=[], help="ROBOT:PORT:BODY:PORT")
    p.add_argument(
        "--stall-describe-s",
        type=float,
        default=0.0,
        help="for this many wall s after each coupling, describes answer only at its end",
    )
    net.add_net_arguments(p)
    args = p.parse_args()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    keys = net.keys_from_args(args)
    t0 = time.monotonic()
    with net.open_session(net.net_config_from_args(args)) as session:
        world = FakeWorld(
            session,
            keys,
            lambda: (time.monotonic() - t0) * args.rate,
            args.world,
            args.stall_describe_s,
        )
        for spec in args.payload:
            parts = spec.split(":")
            mass = float(parts[2])
            radius = float(parts[3]) if len(parts) > 3 else 0.15
            grip = Port("grip", (0.0, 0.0, radius), (0.0, 0.0, 1.0))
            v = Vehicle(
                parts[0], MassProperties.solid_sphere(mass, radius), (), (grip,), radius, 2 * radius
            )
            world.add(parts[0], "payload", tuple(float(x) for x in parts[1].split(",")), v)
        robots = []
        for spec in args.robot:
            parts = spec.split(":")
            pos = tuple(float(x) for x in parts[1].split(","))
            # "none": a robot that does not know its charge (bids on time alone)
            soc = (None if parts[2] == "none" else float(parts[2])) if len(parts) > 2 else 0.9
            world.add(parts[0], "robot", pos, space_cobot(parts[0]))
            robots.append(
                FakeRobot(
                    session,
                    keys,
                    world,
                    parts[0],
                    soc,
                    args.speed,
                    args.rate,
                    parts[0] in args.decline,
                    parts[0] in args.refuse_assign,
                    args.dock_s,
                    t0,
                )
            )
        for spec in args.coupled:
            rid, port, other, oport = spec.split(":")
            world.dock(rid, port, other, oport)
        by_id = {r.rid: r for r in robots}

        def on_vanish(sample: zenoh.Sample) -> None:
            r = by_id.get(sample.payload.to_bytes().decode())
            if r is not None:
                threading.Thread(target=r.vanish, daemon=True).start()

        vanish_sub = session.declare_subscriber(f"{keys.root}/test/vanish", on_vanish)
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
            with world.lock:
                world.stepped_s = (now - t0) * args.rate
            last = now
            n += 1
        vanish_sub.undeclare()
        for r in robots:
            if not r.vanished:
                r.close()
        world.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
