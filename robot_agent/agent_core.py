"""What the agent's rooms share: constants, the state-machine vocabularies, the
per-tick snapshot, a dock/undock job, the stack view and the world-link work items.

The rooms (:mod:`robot_agent.inboxes`, :mod:`robot_agent.task_desk`,
:mod:`robot_agent.stack_follower`, :mod:`robot_agent.world_link`,
:mod:`robot_agent.agent_status`) import this module and never
:mod:`robot_agent.agent`, which composes them.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from cobot import wire
from cobot.state import RigidBodyState
from robot_agent.autopilot import Autopilot, AutopilotOutput
from robot_agent.blocked import BlockedWatch, Diagnosis
from robot_agent.docking import Docking, DockingParams, PortPose
from robot_agent.stack import StackModel

Array = NDArray[np.float64]

#: Most goals waiting in the queue: a flood of queued gotos cannot grow memory.
MAX_QUEUED_GOALS = 1024
#: The worker looks at the stop flag at least this often (signals only set it).
POLL_S = 0.1
#: StackAllocation messages kept (by stack and tick) for members that are behind.
ALLOCATION_HISTORY = 32
#: Goals a leader hands on in its StackAllocation (the wire's limit).
MAX_STACK_GOALS = 64
#: Default separation speed of an undock, m/s.
DEFAULT_SEPARATION_M_S = 0.05
#: Seconds between two tries of the world thread's first full describe.
DESCRIBE_RETRY_S = 0.5

#: A port task in progress.
JobKind = Literal["dock", "undock"]
#: A job's outcome so far (reported as ``Status.goal_state``).
JobState = Literal["active", "reached", "failed"]
#: This robot's part in a stack (``Status.stack_role``).
StackRole = Literal["none", "leader", "member"]
#: What the stack decides about the mode, whatever the goals (None: the goals decide).
StackMode = Literal["docked", "charging", "stacked"]
#: ``Status.mode``: the goals', a job's, the stack's, no sensors, or ``off`` at close.
Mode = Literal[
    "idle",
    "goto",
    "hold",
    "docking",
    "undocking",
    "stacked",
    "docked",
    "charging",
    "no_sensors",
    "off",
]


@dataclass
class Snapshot:
    """What the last control step decided (read by the status thread and the task
    desk, under the flight's lock; replaced whole, never changed in place)."""

    tick: int | None = None
    time_s: float = 0.0
    out: AutopilotOutput | None = None
    battery_soc: float | None = None
    late: tuple[str, ...] = ()
    stack_role: StackRole = "none"
    stack_id: str | None = None
    mode: StackMode | None = None
    estimate: RigidBodyState | None = None
    blocked: Diagnosis | None = None  # the leg flown makes no progress: what binds


@dataclass
class Job:
    """A dock or undock task in progress (or its outcome, until the next task)."""

    kind: JobKind
    ident: int
    task_id: str | None
    seq: int  # the goal number it was given (Status.goal_seq)
    state: JobState = "active"
    fault: str | None = None
    # dock
    docking: Docking | None = None
    ready: bool = False  # the fresh target pose (and, for a robot, its arming) came in
    target_id: str | None = None
    target_port: str | None = None
    target_kind: str = "robot"
    own_port: str | None = None
    port_of: str | None = None  # the stack member whose port docks (None: this robot)
    params: DockingParams | None = None
    # undock
    other_id: str | None = None
    separation_m_s: float = DEFAULT_SEPARATION_M_S
    sent: bool = False  # the uncouple request is out


@dataclass
class StackView:
    """The stack this robot is in, as the control loop sees it."""

    comp: tuple[Any, ...]  # composition: stack id, members, kinds, links
    coupling: wire.Coupling  # as first seen with this composition (the welds fix the poses)
    model: StackModel
    live: frozenset[str]
    known: frozenset[str]
    leader: str
    role: Literal["leader", "member"]
    anchored: bool
    effectiveness: Array = field(default_factory=lambda: np.zeros((6, 0)))  # model's, 6 x N


class Flight:
    """The state the control loop and the task handler share, behind one lock: the
    autopilot (not thread-safe; replaced when the simulator restarts), the last
    step's snapshot, and the stack as last followed (its view and the coupling of
    the last sensors)."""

    __slots__ = ("lock", "autopilot", "snap", "view", "coupling", "watch")

    def __init__(self, autopilot: Autopilot) -> None:
        self.lock = threading.Lock()
        self.autopilot = autopilot
        self.snap = Snapshot()
        self.view: StackView | None = None
        self.coupling: wire.Coupling | None = None
        self.watch = BlockedWatch()  # the blocked diagnosis of the leg flown (issue 11)


def own_ports_in(c: wire.Coupling | None, robot_id: str) -> tuple[str, ...]:
    """This robot's ports in the coupling's links."""
    if c is None:
        return ()
    out = [ln.port_a for ln in c.links if ln.body_a == robot_id]
    return tuple(out + [ln.port_b for ln in c.links if ln.body_b == robot_id])


@dataclass
class WorldCache:
    """The world as the last full ``describe`` said (bodies by id, the coupling links).
    Replaced whole on every describe, never changed in place."""

    bodies: dict[str, wire.BodyInfo] = field(default_factory=dict)
    links: tuple[wire.CouplingLink, ...] = ()
    loaded: bool = False
    tick: int | None = None  # of the describe
    time_s: float | None = None

    def busy_ports(self, body_id: str) -> tuple[str, ...]:
        """Ports of ``body_id`` that are in a coupling link."""
        out = [ln.port_a for ln in self.links if ln.body_a == body_id]
        return tuple(out + [ln.port_b for ln in self.links if ln.body_b == body_id])


# ---------------------------------------------------------------------------
# The world link's work items (what the task desk and the control loop ask of it)
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Refresh:
    """A full describe; ``queued_s`` (monotonic): skipped if a describe started later."""

    queued_s: float = float("inf")


@dataclass(frozen=True)
class PrepareDock:
    """A dock target port's pose now (at the start and before each last leg); a
    robot target arms its port too."""

    ident: int
    target_id: str
    target_port: str
    target_kind: str


@dataclass(frozen=True)
class Uncouple:
    """An undock's uncouple request."""

    ident: int
    other_id: str | None
    separation_m_s: float


@dataclass(frozen=True)
class ArmRemote:
    """Arm (or disarm) another robot's port for us."""

    target_id: str
    port: str
    armed: bool


WorkItem = Refresh | PrepareDock | Uncouple | ArmRemote


@dataclass(frozen=True)
class PrepResult:
    """A :class:`PrepareDock`'s answer: the target pose, or why there is none; a
    moving target's velocity (world, m/s) and the sim time of the pose."""

    ident: int
    target: PortPose | None
    fault: str | None
    velocity_m_s: tuple[float, float, float] | None = None
    time_s: float | None = None


@dataclass(frozen=True)
class UncoupleResult:
    """An :class:`Uncouple`'s answer: None, or why the world refused."""

    ident: int
    fault: str | None
