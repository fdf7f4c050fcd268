"""Whether a robot can be bid on for a task, and if not why: a pure function of
what the manager knows of it."""

from __future__ import annotations

from collections.abc import Callable

from cobot import wire
from fleet.options import FleetOptions, RobotInfo
from fleet.plan import Picture

#: Modes in which a robot takes no new work (besides undock tasks naming it).
BUSY_MODES = frozenset(("docked", "charging", "off", "no_sensors", "docking", "undocking"))


def unavailable(
    info: RobotInfo,
    task: wire.FleetTask | None,
    *,
    now_s: float,
    options: FleetOptions,
    busy_with: str | None,
    orphan: bool,
    battery_empty: bool,
    freed_at_s: float,
    picture: Picture,
    charge_task: Callable[[], str | None],
    energy: str | None = None,
) -> str | None:
    """Why the robot of ``info`` cannot be bid on for ``task`` (None: it can).

    Parameters
    ----------
    info : the robot's roster entry (presence, its last status and when, wall s).
    task : the task (None: any task, as the roster shows).
    now_s : wall clock now, s.
    options : the manager's thresholds (stale status, charge level, queueing).
    busy_with : the task it flies, if any.
    orphan : it came back after vanishing and still has old tasks to drop.
    battery_empty : the simulator said its battery is empty.
    freed_at_s : when the fleet last uncoupled it (wall s; -inf: never).
    picture : the world (its couplings, for a transport).
    charge_task : its open charge task, if any (asked last: a ledger query).
    energy : why its battery keeps it from client work (the keep-alive's level:
        charge, alarm, stranded; None: it may work).
    """
    robot_id = info.robot_id
    if not info.present:
        return "not present"
    st = info.status
    if st is None or info.status_wall_s is None:
        return "no status yet"
    age = now_s - info.status_wall_s
    if age > options.status_stale_s:
        return f"status {age:.1f} s old"
    kind = None if task is None else task.kind
    own = task is not None and task.body.robot_id == robot_id
    if busy_with is not None and not options.queueing:
        return f"busy with {busy_with}"
    if orphan:
        return "back after vanishing: dropping its old tasks first"
    if st.health == "fault":
        return "health fault"
    crippled = rotor_fault(st)
    if crippled is not None:
        return crippled
    if battery_empty and kind != "dock":
        return "battery empty"
    if st.mode in BUSY_MODES and not (own and kind in ("undock", "dock")):
        return f"mode {st.mode}"
    # a status from before the fleet uncoupled the robot is stale as to its stack
    freed = freed_at_s >= info.status_wall_s
    if st.stack_role == "member" and not freed:
        return f"stacked in {st.stack_id} (member)"
    if kind in ("transport", "recover"):
        # its ports must be free to grasp, to stack or to dock to a hulk: the coupling
        # graph when a simulator described it (fresh after the payload was freed), else
        # Status
        held = picture.coupled_to(robot_id) if picture.links_known else ()
        if held or (not picture.links_known and st.stack_role != "none" and not freed):
            return f"coupled to {', '.join(held) or st.stack_id}"
    soc = st.battery_soc
    if kind != "dock" and soc is not None and soc < options.charge_below_soc:
        return f"battery low ({soc:.2f} < {options.charge_below_soc:.2f})"
    if kind != "dock" and energy is not None:
        return energy
    if kind != "dock" and charge_task() is not None:
        return "waiting to charge"
    return None


def rotor_fault(st: wire.Status) -> str | None:
    """What a robot's status says it lost to failed rotors (None: nothing): such a
    robot takes no work; in flight, its task is put back. Rotors are named 1-based,
    as the paper numbers them (``failed_rotors`` holds 0-based indices)."""
    if not st.failed_rotors and (st.actuation_rank is None or st.actuation_rank >= 6):
        return None
    rotors = ", ".join(str(i + 1) for i in st.failed_rotors) or "?"
    rank = "" if st.actuation_rank is None else f", rank {st.actuation_rank}"
    return f"rotor {rotors} failed{rank}" + (": asks for rescue" if st.rescue else "")


#: Task id of the fleet's parking moves (a goto outside any task of the ledger).
PARK_PREFIX = "park-"


def idle(info: RobotInfo, busy: bool, battery_empty: bool) -> bool:
    """Whether the robot idles (it may be parked or moved aside): present, free of
    fleet work (``busy``: it has a task or old tasks to drop), not docked, stacked,
    faulty or empty, and holding or flying a parking move."""
    st = info.status
    if not info.present or st is None or busy or battery_empty:
        return False
    if st.mode in BUSY_MODES or st.stack_role != "none" or st.health == "fault":
        return False
    return st.goal_state != "active" or (st.task_id or "").startswith(PARK_PREFIX)


def roster_entry(
    info: RobotInfo, task_id: str | None, why: str | None, now_s: float
) -> wire.RobotEntry:
    """One robot as the fleet's roster shows it (``why``: why it is not available)."""
    st = info.status
    return wire.RobotEntry(
        robot_id=info.robot_id,
        present=info.present,
        mode=None if st is None else st.mode,
        battery_soc=None if st is None else st.battery_soc,
        goal_state=None if st is None else st.goal_state,
        task_id=task_id,
        charging=st is not None and st.mode == "charging",
        status_age_s=None if info.status_wall_s is None else max(0.0, now_s - info.status_wall_s),
        available=why is None,
        why=why or "",
    )
