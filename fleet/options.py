"""The fleet manager's options (its command-line flags) and its roster of robots."""

from __future__ import annotations

import threading
from dataclasses import dataclass, replace

from cobot import wire
from cobot.errors import UsageError, check_number_flag


@dataclass(frozen=True)
class FleetOptions:
    """How the manager dispatches (the command-line flags).

    Parameters
    ----------
    charge_below_soc : a robot under this state of charge is sent to charge and not bid on.
    charge_to_soc : a charging robot stays docked until this state of charge.
    bid_timeout_s : longest wait for the bids of one auction (they run in parallel), s.
    request_timeout_s : longest wait for a robot's or a dock's answer to a primitive, s.
    status_stale_s : a robot whose last status is older is not bid on (wall s).
    lost_after_s : a robot whose status is this much older than the newest robot's
        counts as gone (hung): its tasks are put back (wall s; the launcher sets the
        Zenoh lease of every process to it, so a hung process's token goes too).
    named_wait_s : a queued task naming a robot that is gone waits this long for it,
        then fails naming it (wall s).
    reconcile_grace_s : after a start, time given to robots' tokens and statuses
        before in-flight tasks are judged (wall s).
    auction_retry_s : a task nobody took is auctioned again after this long (wall s).
    describe_every_s : the world is described at most this often (wall s).
    reservation_s : dock reservations last this long (sim s; renewed at half).
    step_timeout_s : a primitive that takes longer (robot sim time) fails the task.
    queueing : bid on busy robots too (their bid counts their queue).
    policy : ``fleet`` (the charging plan, parking, the responsive wait, leg limits,
        the lowest bid) or ``baseline`` (charge below ``charge_below_soc`` at the
        nearest free dock, no parking, fixed step timeout, the nearest idle robot).
    track_every_s, track_moved_m : a telepresence re-aim is checked this often (robot
        sim s) and sent when its aim, predicted at the robot's arrival, moved this far (m).
    """

    charge_below_soc: float = 0.3
    charge_to_soc: float = 0.9
    bid_timeout_s: float = 1.0
    request_timeout_s: float = 2.0
    status_stale_s: float = 5.0
    lost_after_s: float = 3.0
    named_wait_s: float = 60.0
    reconcile_grace_s: float = 3.0
    auction_retry_s: float = 1.0
    describe_every_s: float = 1.0
    reservation_s: float = 600.0
    step_timeout_s: float = 900.0
    track_every_s: float = 0.5
    track_moved_m: float = 0.1
    queueing: bool = False
    policy: str = "fleet"

    def __post_init__(self) -> None:
        if self.policy not in ("fleet", "baseline"):
            raise UsageError(f"--policy: {self.policy!r} is not fleet or baseline")
        for name in ("charge_below_soc", "charge_to_soc"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise UsageError(f"--{name.replace('_', '-')[:-4]}: {v!r} is not in [0, 1]")
        if self.charge_to_soc <= self.charge_below_soc:
            raise UsageError(
                f"--charge-to {self.charge_to_soc} must be above --charge-below "
                f"{self.charge_below_soc}"
            )
        for name in (
            "bid_timeout_s",
            "request_timeout_s",
            "status_stale_s",
            "lost_after_s",
            "named_wait_s",
            "auction_retry_s",
            "describe_every_s",
            "reservation_s",
            "step_timeout_s",
            "track_every_s",
            "track_moved_m",
        ):
            check_number_flag(getattr(self, name), "--" + name.replace("_", "-"), False)
        check_number_flag(self.reconcile_grace_s, "--reconcile-grace-s", True)


@dataclass
class RobotInfo:
    """What the fleet knows of one robot (updated by Zenoh callbacks)."""

    robot_id: str
    present: bool = False
    status: wire.Status | None = None
    status_wall_s: float | None = None


class Roster:
    """Thread-safe robots table: presence from liveliness, the last :class:`Status`."""

    def __init__(self, known: tuple[str, ...] = ()) -> None:
        self._lock = threading.Lock()
        self._robots: dict[str, RobotInfo] = {r: RobotInfo(r) for r in known}

    def set_present(self, robot_id: str, present: bool) -> bool:
        """Record presence; True if it changed."""
        with self._lock:
            info = self._robots.setdefault(robot_id, RobotInfo(robot_id))
            changed = info.present != present
            info.present = present
            return changed

    def set_status(self, robot_id: str, status: wire.Status, wall_s: float) -> None:
        with self._lock:
            info = self._robots.setdefault(robot_id, RobotInfo(robot_id))
            info.status, info.status_wall_s = status, wall_s

    def newest_status_wall_s(self) -> float | None:
        """When the newest status of any robot came (wall s; None: none yet)."""
        with self._lock:
            walls = [i.status_wall_s for i in self._robots.values() if i.status_wall_s is not None]
            return max(walls) if walls else None

    def get(self, robot_id: str) -> RobotInfo:
        with self._lock:
            info = self._robots.get(robot_id)
            return replace(info) if info is not None else RobotInfo(robot_id)

    def ids(self) -> tuple[str, ...]:
        with self._lock:
            return tuple(sorted(self._robots))
