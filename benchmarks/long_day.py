"""The long day with the fleet's allocation and charging against a simple baseline, in
the same run, and the ratios of the day's figures (issue 11).

``--mode model`` (the default, what runs today): both policies
(:data:`fleet.policies.FLEET`, :data:`fleet.policies.BASELINE`) drive a
kinematic model of the day, the same for both: the scenario's robots, docks,
payloads and crew, its ``[traffic]`` stream (:func:`fleet.traffic.stream_of`),
routes planned as the manager plans them (:func:`fleet.plan.route_for`), each
job's time and energy from the bids' estimate (:func:`cobot.energy.estimate_route`;
hovering costs the avionics, as in the simulator: free fall, no drag), charging at
:func:`fleet.charging.dock_charge_w`. A robot arriving at a dock whose approach an
idle robot occupies (:func:`fleet.parking.intrusions`) is blocked: with the fleet's
policy the blocker is moved after ``ChargeParams.blocked_s`` (the diagnosis and the
responsive wait) and robots that finish go to a parking spot; with the baseline the
robot waits out the fixed 120 s standoff timeout (the charge fails) and robots stay
where they finish (the issue's day). The figures are :func:`launch.day_metrics.day_metrics`
over the model's task records and one status sample per robot per second.

``--mode processes`` runs the real day twice, one after the other in the same
run: ``cobot run`` (router, simulator in lockstep, agents, docks, the manager)
on a copy of the scenario whose ``[fleet] policy`` is ``fleet``, then
``baseline`` (``cobot fleet --policy``: nearest idle robot, charge below the
fixed ``charge_below``, no parking, the fixed step timeout), arrivals cut to
``--hours`` and the run to ``--tail-s`` after them; the figures are the run's own
(:func:`launch.day_metrics.day_metrics` of its FleetWatch). Two hours of sim take
hours of wall on a loaded machine: give ``--hours 0.1`` for a quick look.
(``--mode inprocess`` is not built: the stack has no in-process runner.)

    .venv/bin/python benchmarks/long_day.py [--scenario examples/long_day.toml] [--hours 2]
    .venv/bin/python benchmarks/long_day.py --mode processes --hours 0.1 --tail-s 600
"""

from __future__ import annotations

import argparse
import math
import re
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

from cobot.energy import Capability, EnergyModel, Leg, estimate_route, legs_of
from cobot.scenario import Scenario, load_scenario
from fleet import plan
from fleet.charging import ChargeParams, FleetSnapshot, RobotEnergy
from fleet.keepalive import dock_energies
from fleet.manager import picture_from_scenario
from fleet.parking import approach_volumes, choose_spot, docks_of, intrusions, spots_for
from fleet.policies import BASELINE, FLEET, Offer, Policy
from fleet.traffic import stream_of
from launch.day_metrics import DayMetrics, RobotSample, day_metrics, verdict
from launch.fleet_run import TaskResult

ROOT = Path(__file__).resolve().parents[1]
DT_S = 1.0
DOCKING_S = 10.0  # align, final leg, confirm
UNDOCK_S = 10.0
STANDOFF_TIMEOUT_S = 120.0  # the agents' fixed approach timeout (the baseline's)


@dataclass
class Bot:
    rid: str
    pos: tuple[float, float, float]
    soc: float
    cap: Capability
    energy: EnergyModel
    mode: str = "idle"  # idle task to_dock queued docking blocked charging leaving parking empty
    until_s: float = 0.0
    rate_w: float = 0.0  # draw during the job
    end: tuple[float, float, float] | None = None
    task: int | None = None
    dock: str | None = None
    charge: TaskResult | None = None


class DayModel:
    """The kinematic day under one policy (see the module docstring)."""

    def __init__(self, scenario: Scenario, path: Path, policy: Policy, hours: float) -> None:
        self.s, self.policy = scenario, policy
        self.world = picture_from_scenario(path)
        self.pic = self.world.picture
        self.params = ChargeParams(charge_to_soc=(scenario.fleet.charge_to or 0.9))
        self.charge_below = scenario.fleet.charge_below or 0.3
        w = scenario.world
        self.bots = {}
        for r in scenario.robots:
            e = EnergyModel.from_vehicle(r.vehicle)
            self.bots[r.id] = Bot(r.id, r.position_m, r.initial_soc, Capability.of(r.vehicle, e), e)
        vols = approach_volumes(docks_of(scenario.docks))
        self.vols = {v.dock_id: v for v in vols}
        avionics = next(iter(self.bots.values())).energy.avionics_w
        self.docks = dock_energies(scenario, avionics)
        self.holder: dict[str, str | None] = {d: None for d in self.docks}
        self.env = max(r.envelope_m for r in scenario.robots)
        self.spots = spots_for(
            w.module, docks_of(scenario.docks), scenario.parking, self.env, crew=scenario.crew
        )
        end = scenario.traffic.end_s if scenario.traffic else 0.0
        self.stream = [t for t in stream_of(scenario) if t.at_s <= min(end, hours * 3600.0)]
        self.tasks = {t.n: t for t in self.stream}
        self.records = [
            TaskResult(
                t.request_id, t.body.kind, "queued", t.n, submit_s=t.at_s, request_id=t.request_id
            )
            for t in self.stream
        ]
        self.queue: list[int] = []
        self.samples: list[RobotSample] = []
        self.own: list[TaskResult] = []
        self.payload_at = {p.id: p.position_m for p in scenario.payloads}
        self.t = 0.0

    # -- the snapshot the policies see -----------------------------------------
    def snapshot(self) -> FleetSnapshot:
        robots = []
        for b in self.bots.values():
            if b.mode == "empty":
                continue
            mode = {"idle": "idle", "parking": "idle", "task": "busy", "charging": "charging"}.get(
                b.mode, "to_dock"
            )
            left = max(0.0, b.until_s - self.t) if b.mode == "task" else 0.0
            robots.append(
                RobotEnergy(
                    b.rid,
                    b.pos,
                    max(b.soc, 0.0),
                    b.cap,
                    b.energy,
                    mode,
                    left,
                    b.rate_w * left,
                    b.end if b.mode == "task" else None,
                    b.dock,
                    self.params.charge_to_soc,
                )
            )
        docks = tuple(replace(d, holder=self.holder[d.dock_id]) for d in self.docks.values())
        return FleetSnapshot(self.t, tuple(robots), docks)

    def picture(self) -> plan.Picture:
        bodies = dict(self.pic.bodies)
        for b in self.bots.values():
            bodies[b.rid] = replace(bodies[b.rid], position_m=b.pos)
        for pid, at in self.payload_at.items():
            bodies[pid] = replace(bodies[pid], position_m=at)
        for cid, c in self.world.crew.items():
            bodies[cid] = plan.BodyState(cid, "other", c.position_at(self.t))
        return replace(self.pic, bodies=bodies)

    # -- jobs -------------------------------------------------------------------
    def fly(
        self, b: Bot, mode: str, legs: list[Leg], dwell_s: float = 0.0, extra_s: float = 0.0
    ) -> None:
        est = estimate_route(b.cap, b.energy, b.pos, legs, dwell_s)
        dur = est.time_s + extra_s
        b.mode, b.until_s, b.end = mode, self.t + max(dur, DT_S), est.end_m
        b.rate_w = (est.energy_j + b.energy.avionics_w * extra_s) / max(dur, DT_S)

    def hover(self, b: Bot, mode: str, seconds: float) -> None:
        b.mode, b.until_s, b.end, b.rate_w = mode, self.t + seconds, b.pos, b.energy.avionics_w

    def park(self, b: Bot) -> None:
        others = {o.rid: o.pos for o in self.bots.values() if o.rid != b.rid}
        claimed = {}
        for o in self.bots.values():
            if o.rid != b.rid and o.mode == "parking" and o.end is not None:
                for sp in self.spots:
                    if sp.position_m == o.end:
                        claimed[sp.spot_id] = o.rid
        pick = choose_spot(
            b.rid, b.pos, self.spots, claimed, others, tuple(self.vols.values()), self.env
        )
        if pick is None or pick.distance_m < 0.05:
            b.mode, b.rate_w = "idle", b.energy.avionics_w
        else:
            self.fly(b, "parking", [Leg(pick.spot.position_m)])

    def step(self) -> None:
        self.t += DT_S
        while self.stream and self.stream[0].at_s <= self.t:
            self.queue.append(self.stream.pop(0).n)
        for b in self.bots.values():
            self.advance(b)
        self.decide()
        for b in self.bots.values():
            self.samples.append(
                RobotSample(b.rid, self.t, max(b.soc, 0.0), b.mode, b.mode != "idle")
            )

    def advance(self, b: Bot) -> None:
        if b.mode == "empty":
            return
        if b.mode == "charging":
            d = self.docks[b.dock]  # type: ignore[index]
            b.soc = min(self.params.charge_to_soc, b.soc + d.charge_w * DT_S / b.energy.capacity_j)
            if b.soc >= self.params.charge_to_soc - 1e-9:
                self.hover(b, "leaving", UNDOCK_S)
            return
        drawn = (b.rate_w if b.mode != "idle" else b.energy.avionics_w) * DT_S
        b.soc -= drawn / b.energy.capacity_j
        if b.soc <= 0.0:
            b.soc, b.mode = 0.0, "empty"
            if b.task is not None:  # put back, as the fleet does
                self.records[b.task].state = "queued"
                self.queue.insert(0, b.task)
            if b.dock is not None and self.holder.get(b.dock) == b.rid:
                self.holder[b.dock] = None
            return
        if b.mode in ("idle", "queued") or self.t < b.until_s:
            return
        self.finish(b)

    def finish(self, b: Bot) -> None:
        b.pos = b.end or b.pos
        if b.mode == "task":
            rec = self.records[b.task]  # type: ignore[index]
            rec.state, rec.done_s = "done", self.t
            body = self.tasks[b.task].body  # type: ignore[index]
            if body.kind == "transport" and body.destination_m is not None:
                self.payload_at[body.payload_id] = body.destination_m  # type: ignore[index]
            b.task = None
            if self.policy is FLEET and not self.queue:
                self.park(b)
            else:
                b.mode = "idle"
        elif b.mode == "to_dock":
            self.arrive(b)
        elif b.mode == "blocked":  # the baseline's timeout ran out
            b.charge.state, b.charge.done_s = "failed", self.t  # type: ignore[union-attr]
            self.holder[b.dock], b.dock, b.mode = None, None, "idle"  # type: ignore[index]
        elif b.mode == "docking":
            b.mode, b.rate_w = "charging", 0.0
        elif b.mode == "leaving":
            b.charge.state, b.charge.done_s = "done", self.t  # type: ignore[union-attr]
            self.holder[b.dock], b.dock = None, None  # type: ignore[index]
            if self.policy is FLEET:
                self.park(b)
            else:
                b.mode = "idle"  # the baseline holds where it undocked: in the approach
        else:  # parking, blocked-and-cleared
            b.mode = "idle"

    def arrive(self, b: Bot) -> None:
        """At the standoff: blocked if an idle robot is inside the approach."""
        idle = {
            o.rid: (o.pos, self.env)
            for o in self.bots.values()
            if o.rid != b.rid and o.mode in ("idle", "empty")
        }
        hit = [i for i in intrusions(idle, [self.vols[b.dock]], {b.dock: b.rid})]  # type: ignore[index]
        if not hit:
            self.hover(b, "docking", DOCKING_S)
        elif self.policy is FLEET:
            for i in hit:  # responsive wait: the blocker moves aside
                if self.bots[i.robot_id].mode == "idle":
                    self.park(self.bots[i.robot_id])
            self.hover(b, "to_dock", self.params.blocked_s)
        else:
            self.hover(b, "blocked", STANDOFF_TIMEOUT_S)

    def decide(self) -> None:
        snap = self.snapshot()
        for o in self.policy.charge(snap):
            b = self.bots[o.robot_id]
            if b.mode not in ("idle", "parking") or b.dock is not None:
                continue
            b.charge = TaskResult(
                f"c-{b.rid}-{self.t:.0f}",
                "dock",
                "active",
                source="battery",
                robot_id=b.rid,
                submit_s=self.t,
                assigned_s=self.t,
                wait_s=0.0,
            )
            self.own.append(b.charge)
            b.dock = o.dock_id
            if self.holder[o.dock_id] is None:
                self.holder[o.dock_id] = b.rid
                self.fly(b, "to_dock", [Leg(self.docks[o.dock_id].approach_m)])
            else:
                b.mode, b.rate_w = "queued", b.energy.avionics_w
        for b in self.bots.values():  # a queued robot flies once its dock is free
            if b.mode == "queued" and self.holder[b.dock] is None:  # type: ignore[index]
                self.holder[b.dock] = b.rid  # type: ignore[index]
                self.fly(b, "to_dock", [Leg(self.docks[b.dock].approach_m)])  # type: ignore[index]
        pic = None
        for n in list(self.queue):
            free = [
                b for b in self.bots.values() if b.mode in ("idle", "parking") and b.dock is None
            ]
            if not free:
                return
            pic = pic or self.picture()
            body = self.tasks[n].body
            offers = {}
            for b in free:
                spec = plan.route_for(body, f"t{n}", pic, b.rid)
                legs = tuple(legs_of(spec))
                first = legs[0].end_m if legs else b.pos
                offers[b.rid] = Offer(b.rid, legs, spec.duration_s or 0.0, first)
            rid = self.policy.assign(self.snapshot(), offers)
            if rid is None:
                continue
            b = self.bots[rid]
            self.fly(b, "task", list(offers[rid].legs), offers[rid].dwell_s)
            b.task = n
            rec = self.records[n]
            rec.state, rec.robot_id, rec.assigned_s = "active", rid, self.t
            rec.wait_s = self.t - (rec.submit_s or self.t)
            self.queue.remove(n)
            pic = None

    def run(self, until_s: float) -> DayMetrics:
        while self.t < until_s and (
            self.stream or self.queue or any(r.state != "done" for r in self.records)
        ):
            self.step()
        cap = {b.rid: b.energy.capacity_j for b in self.bots.values()}
        return day_metrics([*self.records, *self.own], self.samples, cap)


def _ratio(a: float | None, b: float | None) -> str:
    if a is None or b is None or b == 0 or not math.isfinite(a) or not math.isfinite(b):
        return "-"
    return f"{a / b:.2f}"


def scenario_copy(path: Path, policy: str, hours: float, tail_s: float, out: Path) -> Path:
    """A copy of the scenario with ``[fleet] policy``, arrivals until ``hours`` and the
    run ``tail_s`` after them (text edits of the keys: the copy reads as the original)."""
    text = path.read_text()
    scn = load_scenario(path)
    if scn.traffic is None:
        raise SystemExit(f"{path}: no [traffic] table")
    end = min(scn.traffic.end_s, scn.traffic.start_s + hours * 3600.0)
    text, n_end = re.subn(r"(?m)^end_s\s*=.*$", f"end_s = {end}", text, count=1)
    text, n_dur = re.subn(r"(?m)^duration_s\s*=.*$", f"duration_s = {end + tail_s}", text, count=1)
    text, n_pol = re.subn(r"(?m)^\[fleet\]$", f'[fleet]\npolicy = "{policy}"', text, count=1)
    if not (n_end and n_dur and n_pol):
        raise SystemExit(f"{path}: needs top-level duration_s, [traffic] end_s and [fleet]")
    dest = out / f"{path.stem}-{policy}.toml"
    dest.write_text(text)
    return dest


def run_processes(args: argparse.Namespace, path: Path) -> dict[str, DayMetrics]:
    """The real day under each policy, one after the other (module docstring)."""
    from launch.run import RunOptions, run_scenario

    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    got: dict[str, DayMetrics] = {}
    for pol in ("fleet", "baseline"):
        copy = scenario_copy(path, pol, args.hours, args.tail_s, out_dir)
        t0 = time.perf_counter()
        res = run_scenario(copy, RunOptions(log_dir=out_dir / f"logs-{pol}"))
        wall = time.perf_counter() - t0
        day = None if res.fleet is None else res.fleet.day
        print(f"--- {pol} (processes, {wall:.0f} s wall, {res.sim_time_s:.0f} s sim): {res.reason}")
        if day is None:
            print("no day figures (not a [traffic] run?)")
            continue
        print("\n".join(day.lines()))
        got[pol] = day
    return got


def print_ratios(f: DayMetrics, b: DayMetrics) -> None:
    print(
        "ratios fleet/baseline: throughput "
        f"{_ratio(f.throughput_per_h, b.throughput_per_h)}, "
        f"wait p95 {_ratio(f.wait_p95_s, b.wait_p95_s)}, "
        f"energy per task {_ratio(f.energy_per_task_j, b.energy_per_task_j)}, lowest battery "
        f"{_ratio(f.lowest_soc, b.lowest_soc)}, tasks done {f.client_done}/{b.client_done}, "
        f"batteries emptied {len(f.emptied)}/{len(b.emptied)}, charges failed "
        f"{len(f.charge_failed)}/{len(b.charge_failed)}"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(ROOT / "examples" / "long_day.toml"))
    ap.add_argument("--hours", type=float, default=2.0, help="hours of arrivals (default 2)")
    ap.add_argument("--mode", choices=("model", "processes"), default="model")
    ap.add_argument("--tail-s", type=float, default=900.0, help="processes: sim s after arrivals")
    ap.add_argument("--out", default="out/long_day_bench", help="processes: copies and logs")
    args = ap.parse_args(argv)
    path = Path(args.scenario)
    if args.mode == "processes":
        got = run_processes(args, path)
        if len(got) == 2:
            print_ratios(got["fleet"], got["baseline"])
        return 0 if len(got) == 2 else 1
    scenario = load_scenario(path)
    if scenario.traffic is None:
        print(f"{path}: no [traffic] table")
        return 2
    until = args.hours * 3600.0 + 1800.0
    out: dict[str, DayMetrics] = {}
    for pol in (FLEET, BASELINE):
        t0 = time.perf_counter()
        out[pol.name] = m = DayModel(scenario, path, pol, args.hours).run(until)
        ok, why = verdict(m)
        print(
            f"--- {pol.name} ({time.perf_counter() - t0:.1f} s wall): "
            f"{'PASS' if ok else 'FAIL'}: {why}"
        )
        print("\n".join(m.lines()))
    print_ratios(out["fleet"], out["baseline"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
