"""The fleet's keep-alive in-process (issue 11): battery care from the charging plan,
parking, the responsive wait (an idle robot in a dock's approach is moved and the
docking robot gets in) and step limits from the planned leg time.

The manager runs with a stand-in link whose robots fly a goto at once (the next
describe shows them at its goal), and whose docking robot gets in only while no
other robot's centre is inside the dock's approach (:mod:`fleet.parking`): the
blocked approach of the issue's day."""

from __future__ import annotations

import math

import pytest

from cobot import net, wire
from fleet.charging import PRIORITY
from fleet.execution import DOCKING_EXTRA_S, Phase
from fleet.keepalive import PARK_PREFIX, remaining_route
from fleet.ledger import Ledger
from fleet.manager import FleetManager, FleetOptions, picture_from_scenario
from fleet.plan import Step

# dock1 on the floor at x=-3, y=-2 (axis +z): its approach runs up from the port
SCENARIO = """
name = "keepalive"
[world]
module_min_m = [-4.0, -3.5, -1.0]
module_max_m = [4.0, 3.5, 2.5]
battery_capacity_wh = 2.0
[[docks]]
id = "dock1"
port_position_m = [-3.0, -2.0, -0.70]
port_axis = [0.0, 0.0, 1.0]
rated_power_w = 200.0
[[robots]]
id = "r1"
position_m = [2.0, 1.0, 1.0]
[[robots]]
id = "r2"
position_m = [-3.0, -2.0, 0.2]
"""


class MovingLink:
    """Robots that bid, accept and fly gotos at once; a dock that reserves; a world
    that describes the robots where they are. A robot's dock goal is reached only
    while nobody else is inside that dock's approach."""

    def __init__(self, positions: dict[str, tuple[float, float, float]]) -> None:
        self.pos = dict(positions)
        self.goals: dict[str, tuple[int, str | None, tuple[float, float, float] | None]] = {}
        self.seq = dict.fromkeys(positions, 0)
        self.sent: list[tuple[str, wire.TaskRequest]] = []
        self.docks: list[tuple[str, str, str]] = []
        self.holders: dict[str, str | None] = {}
        self.links: tuple[wire.CouplingLink, ...] = ()  # what the describe says is coupled
        self.time_s = 10.0

    @property
    def holder(self) -> str | None:
        return self.holders.get("dock1")

    def ask_many(self, reqs, timeout_s):
        return [self._answer(rid, req) for rid, req in reqs]

    def _answer(self, rid: str, req: wire.TaskRequest):
        self.sent.append((rid, req))
        if req.op in ("bid", "assign"):
            return wire.TaskReply(ok=True, robot_id=rid, task_id=req.task_id, cost=5.0)
        if req.op in ("goto", "dock", "undock", "hold"):
            self.seq[rid] += 1
            if req.op == "goto":
                self.pos[rid] = tuple(req.position_m)
            self.goals[rid] = (self.seq[rid], req.op, None)
            return wire.TaskReply(
                ok=True, robot_id=rid, detail={"goal_seq": self.seq[rid], "time_s": self.time_s}
            )
        return wire.TaskReply(ok=True, robot_id=rid, task_id=req.task_id)

    def dock(self, dock_id, req, timeout_s):
        self.docks.append((dock_id, req.op, req.owner))
        held = self.holders.get(dock_id)
        if req.op == "reserve":
            if held not in (None, req.owner):
                return wire.DockReply(ok=False, reason=f"reserved by {held}")
            self.holders[dock_id] = req.owner
        elif req.op == "release" and held == req.owner:
            self.holders[dock_id] = None
        return wire.DockReply(ok=True)

    def world(self, req, timeout_s):
        if req.op != "describe":
            raise net.NoReplyError("describe only")
        bodies = tuple(
            wire.BodyInfo(body_id=r, kind="robot", position_m=p, quat_wxyz=(1.0, 0.0, 0.0, 0.0))
            for r, p in sorted(self.pos.items())
        )
        return wire.WorldReply(ok=True, time_s=self.time_s, bodies=bodies, links=self.links)

    def publish(self, ev):
        pass

    def ops(self, rid: str) -> list[tuple[str, str | None]]:
        return [(q.op, q.task_id) for who, q in self.sent if who == rid]


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _fleet(tmp_path, text: str, docks: tuple[str, ...]):
    """A manager on the scenario ``text`` with a :class:`MovingLink`; its robots and
    ``docks`` present. Yields (manager, link, clock, keys)."""
    scn = tmp_path / "scn.toml"
    scn.write_text(text)
    world = picture_from_scenario(scn)
    link = MovingLink({r: b.position_m for r, b in world.picture.bodies.items()})
    ledger = Ledger(tmp_path / "fleet.db")
    clock = Clock()
    keys = wire.Keys("keepalive")
    m = FleetManager(
        None,
        keys,
        ledger,
        world,
        FleetOptions(reconcile_grace_s=0.0, describe_every_s=0.1, charge_below_soc=0.1),
        clock=clock,
        link=link,
        monotonic=clock,
    )
    for r in sorted(link.pos):
        m.robot_token(r, True)
    for d in docks:
        m.dock_token(d, True)
    yield m, link, clock, keys
    m.close()
    ledger.close()


@pytest.fixture
def day(tmp_path):
    yield from _fleet(tmp_path, SCENARIO, ("dock1",))


def status(m, keys, rid, link, *, soc, mode="idle", goal="none", task=None, seq=None, blocked=None):
    m.on_status(
        keys.status(rid),
        wire.Status(
            robot_id=rid,
            time_s=link.time_s,
            mode=mode,
            battery_soc=soc,
            task_id=task,
            goal_seq=link.seq[rid] if seq is None else seq,
            goal_state=goal,
            blocked=blocked,
        ),
    )


def dock_status(m, link, dock="dock1", port=(-3.0, -2.0, -0.70), occupants=()):
    held = link.holders.get(dock)
    m.on_dock_status(
        m.keys.dock_status(dock),
        wire.DockStatus(
            dock_id=dock,
            state="occupied" if occupants else ("free" if held is None else "reserved"),
            reserved_by=held,
            occupants=tuple(occupants),
            port_position_m=port,
            port_axis=(0.0, 0.0, 1.0),
            time_s=link.time_s,
            power_on=True,
            rated_power_w=200.0,
            link_efficiency=0.95,
        ),
    )


def round_(m, link, clock, dt=1.1):
    clock.t += dt
    link.time_s += dt
    dock_status(m, link)
    m.tick()


def approach(m):
    return m.caretaker.keep.approaches[0]


def test_an_idle_robot_in_a_docks_approach_is_moved_and_the_docking_robot_gets_in(day):
    m, link, clock, keys = day
    env = m.caretaker.keep.envelope_m
    assert approach(m).intrudes(link.pos["r2"], env)  # r2 idles right above the port
    # r1 is low: the charging plan sends it to dock1 (its only dock), at high priority
    status(m, keys, "r1", link, soc=0.22)
    status(m, keys, "r2", link, soc=0.8, goal="reached")
    round_(m, link, clock)
    charge = m.ledger.list(("queued", "assigned", "active"), kind="dock")[0]
    assert [t.body.robot_id for t in charge] == ["r1"] and charge[0].source == "battery"
    assert charge[0].body.dock_id in ("dock1", "nearest")
    # the responsive wait: r2 is idle in an approach it does not hold: moved to a spot
    park = [q for r, q in link.sent if r == "r2" and q.op == "goto"]
    assert len(park) == 1 and park[0].task_id == PARK_PREFIX + "r2"
    assert not approach(m).intrudes(park[0].position_m, env)
    spot = m.caretaker.keep.claims["r2"]
    assert m.counters["moved_aside"] == 1
    # r1 reserves dock1 and is sent to dock; it gets in: nobody is in the approach now
    for _ in range(3):
        status(m, keys, "r2", link, soc=0.8, goal="reached", task=PARK_PREFIX + "r2")
        status(m, keys, "r1", link, soc=0.22, goal="active", task=charge[0].task_id)
        round_(m, link, clock)
    ex = m._exec[charge[0].task_id]
    assert ex.step.op == "dock" and ex.phase is Phase.WAIT and link.holder == "r1"
    assert not any(
        approach(m).intrudes(p, env) for r, p in link.pos.items() if r != "r1"
    )  # what lets the dock goal be reached
    # from the planned leg (about 6 m) and the agent's docking attempts, not a fixed 120 s
    assert ex.limit_s is not None and DOCKING_EXTRA_S < ex.limit_s < DOCKING_EXTRA_S + 60.0
    status(m, keys, "r1", link, soc=0.22, mode="docked", goal="reached", task=charge[0].task_id)
    round_(m, link, clock)
    status(m, keys, "r1", link, soc=0.91, mode="charging", goal="reached", task=charge[0].task_id)
    round_(m, link, clock)
    status(m, keys, "r1", link, soc=0.91, goal="reached", task=charge[0].task_id)
    for _ in range(3):
        round_(m, link, clock)
    done = m.ledger.get(charge[0].task_id)
    assert done.state == "done", done.history
    assert link.holder is None
    # r2 stayed at its spot (claimed, not sent again); r1, released, goes to park too
    assert m.caretaker.keep.claims["r2"] == spot
    assert len([q for r, q in link.sent if r == "r2" and q.op == "goto"]) == 1
    r1_moves = [q for r, q in link.sent if r == "r1" and q.task_id == PARK_PREFIX + "r1"]
    assert len(r1_moves) == 1 and not approach(m).intrudes(r1_moves[0].position_m, env)
    assert m.caretaker.keep.claims["r1"] != spot


def test_a_robot_at_its_charge_level_takes_no_client_work_and_a_full_one_does(day):
    m, link, clock, keys = day
    status(m, keys, "r1", link, soc=0.9, goal="reached")
    status(m, keys, "r2", link, soc=0.9, goal="reached")
    round_(m, link, clock)
    assert m.caretaker.keep.level("r1") == "ok" and m._unavailable("r1", None) is None
    status(m, keys, "r1", link, soc=0.26, goal="reached")  # above --charge-below 0.1
    round_(m, link, clock)
    lv = m.caretaker.keep.levels["r1"]
    assert lv.level in ("charge", "alarm"), lv
    assert (m.caretaker.keep.no_work("r1") or "").startswith(f"battery: {lv.level}")
    # it is sent to charge at once, before client work (the level's priority)
    t = m.ledger.list(kind="dock")[0][0]
    assert (t.body.robot_id, t.source, t.body.priority) == ("r1", "battery", PRIORITY[lv.level])
    assert m.caretaker.keep.level("r2") == "ok"


def test_a_goal_over_its_planned_time_is_sent_again_then_a_client_task_fails(day):
    m, link, clock, keys = day
    status(m, keys, "r1", link, soc=0.9, goal="reached")
    status(m, keys, "r2", link, soc=0.9, goal="reached")
    tid = m.submit(
        wire.FleetSubmit(
            request_id=None,
            task=wire.FleetTaskBody(kind="goto", position_m=(1.0, 1.0, 1.0), robot_id="r1"),
        )
    ).task_id
    round_(m, link, clock)
    ex = m._exec[tid]
    limit = ex.limit_s
    # 1 m from r1's 2.0, 1.0, 1.0 (moved there at once: planned from where it was)
    assert limit is not None and 10.0 < limit < 30.0
    for sends in (2, 3, 3):
        link.time_s += limit + 0.5  # the robot's clock: still flying it
        status(m, keys, "r1", link, soc=0.9, goal="active", task=tid)
        round_(m, link, clock, dt=0.0)
        assert [op for op, t in link.ops("r1") if t == tid].count("goto") == sends
    t = m.ledger.get(tid)
    assert t.state == "failed" and "took more than" in t.reason


def test_the_remaining_route_of_a_task_counts_its_legs_and_dwells():
    steps = [
        Step("goto", (1.0, 0.0, 0.0)),
        Step("hold", duration_s=5.0),
        Step("track", target_id="x", duration_s=7.0),
        Step("reserve", target_id="dock1"),
    ]
    legs, dwell = remaining_route(steps)
    assert [leg.end_m for leg in legs] == [(1.0, 0.0, 0.0)] and math.isclose(dwell, 12.0)


def test_a_leg_blocked_by_an_idle_robot_has_the_blocker_moved_once_per_diagnosis(day):
    m, link, clock, keys = day
    status(m, keys, "r1", link, soc=0.9, goal="reached")
    status(m, keys, "r2", link, soc=0.9, goal="reached")
    round_(m, link, clock)  # r2 leaves dock1's approach (moved aside), r1 parks
    tid = m.submit(
        wire.FleetSubmit(
            request_id=None,
            task=wire.FleetTaskBody(kind="goto", position_m=(1.0, -2.0, 0.5), robot_id="r1"),
        )
    ).task_id
    round_(m, link, clock)
    moves = len([q for r, q in link.sent if r == "r2" and q.op == "goto"])
    status(m, keys, "r2", link, soc=0.9, goal="reached", task=PARK_PREFIX + "r2")
    # r1's agent: no progress for 4 s, the pair constraint with r2 binds at 0.61 m
    blocked = wire.Blocked(
        kind="robot", body_id="r2", distance_m=0.61, constraint="pair", since_s=link.time_s
    )
    for _ in range(3):
        m.on_status(
            keys.status("r1"),
            wire.Status(
                robot_id="r1",
                time_s=link.time_s + 4.0,
                mode="goto",
                battery_soc=0.9,
                task_id=tid,
                goal_seq=link.seq["r1"],
                goal_state="active",
                blocked=blocked,
            ),
        )
        round_(m, link, clock)
    sent = [q for r, q in link.sent if r == "r2" and q.op == "goto"]
    assert len(sent) == moves + 1, [q.position_m for q in sent]  # once for this diagnosis
    assert math.dist(sent[-1].position_m, sent[-2].position_m) >= 2 * m.caretaker.keep.envelope_m
    assert m.counters["blocked_reactions"] == 1 and m.ledger.get(tid).state == "active"


# two docks; r2 holds a client task (busy: not moved aside) right above dock1's port
TWO_DOCKS = SCENARIO.replace(
    '[[robots]]\nid = "r1"\nposition_m = [2.0, 1.0, 1.0]',
    """[[docks]]
id = "dock2"
port_position_m = [3.0, 2.0, -0.70]
port_axis = [0.0, 0.0, 1.0]
rated_power_w = 200.0
[[robots]]
id = "r1"
position_m = [-2.0, -0.5, 1.0]""",
)
assert TWO_DOCKS.count("[[docks]]") == 2


@pytest.fixture
def two(tmp_path):
    yield from _fleet(tmp_path, TWO_DOCKS, ("dock1", "dock2"))


def docks_round(m, link, clock, dt=1.1, occupants=None):
    clock.t += dt
    link.time_s += dt
    for d, port in (("dock1", (-3.0, -2.0, -0.70)), ("dock2", (3.0, 2.0, -0.70))):
        dock_status(m, link, d, port, (occupants or {}).get(d, ()))
    m.tick()


def blocked_status(m, keys, link, rid, tid, body, since_s, *, mode="goto", soc=0.9):
    blocked = wire.Blocked(
        kind="robot", body_id=body, distance_m=0.61, constraint="pair", since_s=since_s
    )
    status(m, keys, rid, link, soc=soc, mode=mode, goal="active", task=tid, blocked=blocked)


def hold_r2(m, keys, link, clock):
    """r2 takes a long client hold where it is (in dock1's approach): busy, not idle."""
    tid = m.submit(
        wire.FleetSubmit(
            request_id=None,
            task=wire.FleetTaskBody(kind="hold", robot_id="r2", duration_s=120.0),
        )
    ).task_id
    status(m, keys, "r1", link, soc=0.9, goal="reached")
    status(m, keys, "r2", link, soc=0.9, goal="reached")
    docks_round(m, link, clock)
    assert m._task_of("r2") == tid and m.ledger.get(tid).state == "active"
    return tid


def test_a_charge_whose_dock_approach_a_robot_that_does_not_move_blocks_goes_to_another_dock(two):
    m, link, clock, keys = two
    hold = hold_r2(m, keys, link, clock)
    r2_moves = len([q for r, q in link.sent if r == "r2" and q.op == "goto"])
    # r1 low: the plan sends it to dock1 (the nearer); it reserves it and flies the dock goal
    status(m, keys, "r1", link, soc=0.22, goal="reached")
    docks_round(m, link, clock)
    (charge,) = m.ledger.list(("queued", "assigned", "active"), kind="dock")[0]
    for _ in range(3):
        status(m, keys, "r1", link, soc=0.22, goal="active", task=charge.task_id)
        status(m, keys, "r2", link, soc=0.9, goal="active", task=hold)
        docks_round(m, link, clock)
    ex = m._exec[charge.task_id]
    assert (ex.step.op, ex.dock_id, link.holders["dock1"]) == ("dock", "dock1", "r1")
    # no progress for 30 s with nothing named (the docking's own align or confirm): the
    # agent's attempts and the leg's limit decide, the fleet does not send it elsewhere
    stalled = wire.Blocked(kind="unknown", distance_m=0.0, since_s=link.time_s)
    link.time_s += 30.0
    status(m, keys, "r1", link, soc=0.22, mode="docking", goal="active", task=charge.task_id,
           blocked=stalled)  # fmt: skip
    status(m, keys, "r2", link, soc=0.9, goal="active", task=hold)
    docks_round(m, link, clock)
    assert m._exec[charge.task_id].dock_id == "dock1" and m.counters["redirected"] == 0
    # r1's agent: no progress, the pair row with r2 (busy, holding: never idle) binds
    link.time_s += 31.0
    since = link.time_s
    for _ in range(5):  # 5 s: a robot may move yet, the fleet waits
        blocked_status(m, keys, link, "r1", charge.task_id, "r2", since, mode="docking", soc=0.22)
        status(m, keys, "r2", link, soc=0.9, goal="active", task=hold)
        docks_round(m, link, clock)
    assert m._exec[charge.task_id].dock_id == "dock1" and m.counters["redirected"] == 0
    link.time_s = since + 25.0  # past the wait: r2 does not move
    blocked_status(m, keys, link, "r1", charge.task_id, "r2", since, mode="docking", soc=0.22)
    status(m, keys, "r2", link, soc=0.9, goal="active", task=hold)
    docks_round(m, link, clock)
    for _ in range(3):
        status(m, keys, "r1", link, soc=0.22, goal="active", task=charge.task_id)
        status(m, keys, "r2", link, soc=0.9, goal="active", task=hold)
        docks_round(m, link, clock)
    t = m.ledger.get(charge.task_id)
    back = [h for h in t.history if h.state == "queued"][1:]
    assert back and "dock1 blocked" in back[0].reason, t.history
    assert ("dock1", "release", "r1") in link.docks and link.holders["dock1"] is None
    assert ("cancel", charge.task_id) in link.ops("r1")  # it dropped the dock1 goal
    ex = m._exec[charge.task_id]
    assert ex.dock_id == "dock2" and link.holders["dock2"] == "r1"
    assert ex.step.op == "dock" and ex.step.target_id == "dock2"
    assert m.counters["redirected"] == 1
    # the busy blocker was left alone: no move asked of it, its hold goes on
    assert len([q for r, q in link.sent if r == "r2" and q.op == "goto"]) == r2_moves
    assert m.ledger.get(hold).state == "active", m.ledger.get(hold).history


def test_a_goto_blocked_by_a_robot_that_does_not_move_is_replanned_round_it(two):
    m, link, clock, keys = two
    hold = hold_r2(m, keys, link, clock)
    for _ in range(2):
        status(m, keys, "r1", link, soc=0.9, goal="reached", task=PARK_PREFIX + "r1")
        docks_round(m, link, clock)
    # r2 holds its task mid-module; r1's goal lies beyond it: the straight leg runs into it
    start, r2, goal = (-2.0, 0.0, 1.0), (0.0, 0.0, 1.0), (2.0, 0.0, 1.0)
    link.pos.update(r1=start, r2=r2)
    docks_round(m, link, clock)
    tid = m.submit(
        wire.FleetSubmit(
            request_id=None, task=wire.FleetTaskBody(kind="goto", position_m=goal, robot_id="r1")
        )
    ).task_id
    link.pos["r1"] = start  # still where it was: it is blocked on the way
    docks_round(m, link, clock)
    assert m.ledger.get(tid).state == "active"
    since = link.time_s
    link.time_s += 25.0
    blocked_status(m, keys, link, "r1", tid, "r2", since)
    status(m, keys, "r2", link, soc=0.9, goal="active", task=hold)
    docks_round(m, link, clock)  # the leg is re-planned: a way point goes in before it
    status(m, keys, "r2", link, soc=0.9, goal="active", task=hold)
    docks_round(m, link, clock)  # and is sent
    gotos = [q for r, q in link.sent if r == "r1" and q.op == "goto" and q.task_id == tid]
    assert len(gotos) == 2, [q.position_m for q in gotos]
    via = gotos[1].position_m
    keep = m.caretaker.keep
    clearance = keep.envelope_m + 0.5 * math.hypot(2 * 0.21, 0.28)
    assert math.dist(via, r2) >= clearance  # beside r2, both envelopes and a gap apart
    assert math.dist(via, goal) < math.dist(start, goal) + clearance  # not a way back
    assert m.counters["detours"] == 1 and m.counters["blocked_reactions"] == 1
    # at the way point: the leg to the goal is sent again, then the task is done
    status(m, keys, "r1", link, soc=0.9, goal="reached", task=tid)
    status(m, keys, "r2", link, soc=0.9, goal="active", task=hold)
    docks_round(m, link, clock)
    gotos = [q for r, q in link.sent if r == "r1" and q.op == "goto" and q.task_id == tid]
    assert len(gotos) == 3 and tuple(gotos[2].position_m) == tuple(goal)
    status(m, keys, "r1", link, soc=0.9, goal="reached", task=tid)
    status(m, keys, "r2", link, soc=0.9, goal="active", task=hold)
    docks_round(m, link, clock)
    assert m.ledger.get(tid).state == "done"
    assert m.ledger.get(hold).state == "active", m.ledger.get(hold).history


def test_a_robot_left_on_a_dock_without_a_task_charges_there_and_undocks(two):
    m, link, clock, keys = two
    # r1's agent was restarted on dock2: docked, no task; its old charge task ended
    link.pos["r1"] = (3.0, 2.0, -0.55)
    link.links = (wire.CouplingLink(body_a="dock2", port_a="dock", body_b="r1", port_b="bottom"),)
    occ = {"dock2": ("r1",)}
    for _ in range(4):  # 12 s idle on the dock: over the grace
        status(m, keys, "r1", link, soc=0.5, mode="docked", goal="none")
        status(m, keys, "r2", link, soc=0.9, goal="reached")
        docks_round(m, link, clock, dt=4.0, occupants=occ)
    (t,) = m.ledger.list(kind="dock")[0]
    assert (t.body.robot_id, t.source, m.counters["docked_idle"]) == ("r1", "battery", 1)
    for _ in range(3):
        status(m, keys, "r1", link, soc=0.5, mode="docked", goal="none", task=t.task_id)
        docks_round(m, link, clock, occupants=occ)
    ex = m._exec[t.task_id]
    # charged in place (dock2, where it sits; not the nearest free dock1), no dock goal sent
    assert ex.dock_id == "dock2" and ex.step.op == "charge", ex.steps
    assert "dock" not in [op for op, _ in link.ops("r1")]
    assert ("dock2", "reserve", "r1") in link.docks


def test_a_robot_that_cannot_afford_a_task_and_a_dock_after_it_does_not_win_it(day):
    m, link, clock, keys = day
    # r1 bids as low as r2 and wins ties by id, but a 200 s hold (2400 J of avionics
    # on a 7200 J battery) and the way to dock1 after it are more than its 0.45 holds
    status(m, keys, "r1", link, soc=0.45, goal="reached")
    status(m, keys, "r2", link, soc=0.9, goal="reached")
    round_(m, link, clock)
    assert m.caretaker.keep.no_work("r1") is None  # no charge due: it may work
    tid = m.submit(
        wire.FleetSubmit(request_id=None, task=wire.FleetTaskBody(kind="hold", duration_s=200.0))
    ).task_id
    status(m, keys, "r1", link, soc=0.45, goal="reached")
    status(m, keys, "r2", link, soc=0.9, goal="reached")
    round_(m, link, clock)
    t = m.ledger.get(tid)
    assert t.robot_id == "r2", t.history
    assigned = next(h for h in t.history if h.state == "assigned")
    assert "r1: cannot afford it: soc 0.450 <" in assigned.reason, assigned.reason
    # a short hold it can afford goes to it (ties by id)
    short = m.submit(
        wire.FleetSubmit(request_id=None, task=wire.FleetTaskBody(kind="hold", duration_s=5.0))
    ).task_id
    status(m, keys, "r1", link, soc=0.45, goal="reached")
    round_(m, link, clock)
    assert m.ledger.get(short).robot_id == "r1", m.ledger.get(short).history


def test_a_telepresence_approach_over_its_planned_time_is_sent_again_then_fails(day):
    m, link, clock, keys = day
    status(m, keys, "r1", link, soc=0.9, goal="reached")
    status(m, keys, "r2", link, soc=0.9, goal="reached")
    tid = m.submit(
        wire.FleetSubmit(
            request_id=None,
            task=wire.FleetTaskBody(
                kind="telepresence",
                target_m=(0.0, 1.0, 1.0),
                standoff_m=1.0,
                duration_s=8.0,
                robot_id="r1",
            ),
        )
    ).task_id
    round_(m, link, clock)
    ex = m._exec[tid]
    # the approach leg (a few m) + the 8 s it faces the target + 30 s: not 900 s
    assert ex.phase is Phase.APPROACH and ex.limit_s is not None and 38.0 < ex.limit_s < 90.0
    limit = ex.limit_s
    for sends in (2, 3, 3):  # never reached (the robot chased for 262 s, emptied)
        link.time_s += limit + 0.5
        status(m, keys, "r1", link, soc=0.9, goal="active", task=tid)
        round_(m, link, clock, dt=0.0)
        assert [op for op, t in link.ops("r1") if t == tid].count("goto") == sends
    t = m.ledger.get(tid)
    assert t.state == "failed" and "took more than" in t.reason


def test_a_robot_whose_battery_falls_to_alarm_mid_task_charges_first(day):
    m, link, clock, keys = day
    status(m, keys, "r1", link, soc=0.9, goal="reached")
    status(m, keys, "r2", link, soc=0.9, goal="reached")
    tid = m.submit(
        wire.FleetSubmit(
            request_id=None,
            task=wire.FleetTaskBody(kind="hold", duration_s=60.0, robot_id="r2"),
        )
    ).task_id
    round_(m, link, clock)
    assert m.ledger.get(tid).state == "active"
    # r2 drains faster than planned: what is left of the hold and the way to dock1 no
    # longer fit (level alarm): the task goes back, r2 takes no client work, charges
    for _ in range(2):
        status(m, keys, "r2", link, soc=0.12, goal="active", task=tid)
        status(m, keys, "r1", link, soc=0.9, goal="reached")
        round_(m, link, clock)
    assert m.caretaker.keep.level("r2") in ("alarm", "stranded"), m.caretaker.keep.levels["r2"]
    t = m.ledger.get(tid)
    back = [h for h in t.history if h.state == "queued"][1:]
    assert back and "robot r2 must charge first (battery" in back[0].reason, t.history
    assert ("cancel", tid) in link.ops("r2") and m.counters["preempted"] == 1
    charge = m.ledger.list(("queued", "assigned", "active"), kind="dock")[0]
    assert [c.body.robot_id for c in charge] == ["r2"]
