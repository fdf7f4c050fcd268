"""The wire protocol: key expressions, message types and their msgpack codec.

Every process meets the others only through what this module defines.

Keys
----
All keys live under a configurable root (default
:data:`cobot.conventions.DEFAULT_KEY_ROOT`, so several fleets can share one Zenoh
network). :class:`Keys` builds them and parses ids back out of received keys;
the table :data:`TOPICS` is the single source of both.

Messages
--------
A message is a frozen dataclass registered under a type name with a schema
version (:func:`message`). On the wire it is one msgpack map::

    {"type": "sensors", "schema": 1, "robot_id": "r1", "tick": 12, ...}

whose other keys are the dataclass's field names (units in the names). A field
that holds ``None`` is left out; a field with a default may be left out by the
sender. Unknown fields are rejected (a misspelt optional field would otherwise be
ignored silently), and so is any schema version this code does not know.

Arrays are msgpack arrays of numbers (ints or floats; floats are always packed
as float64, so values round-trip exactly); a matrix is an array of rows. They
are held in messages as tuples of floats (tuples of tuples for matrices), which
keeps messages immutable and comparable; use ``np.asarray`` to compute with
them. Lists and numpy arrays are accepted when constructing a message in Python.

Validation
----------
Construction and decoding share one path: every field has a :class:`Spec` that
checks type, shape, finiteness and range and returns the canonical value, so a
message that exists is valid and :func:`encode` never sends garbage. Anything
wrong raises :class:`WireError` whose text names the message, the field and the
reason, e.g. ``sensors.quat_wxyz: norm 0.5 is not 1 (tolerance 0.001)``.
Huge inputs are refused before any per-element work: a payload larger than its
type's ``MAX_BYTES`` (64 KiB; 1 MiB for :class:`TruthFrame` and
:class:`WorldReply`) is not unpacked, and msgpack itself refuses arrays, maps,
strings and binaries longer than the limits below.

Ranges that are checked: ids match :data:`ID_PATTERN`; ticks are integers in
``[0, 2**63)``; times, durations, errors and costs are ``>= 0``; speeds and time
steps are ``> 0``; quaternions have unit norm within :data:`QUAT_NORM_TOL`
(they are not renormalised); battery state of charge and saturation lie in
``[0, 1]``; closed sets (clock modes, event kinds, ...) are checked by name.
Rotor commands only need to be finite: the
simulator clips them to ``|u| <= 1`` as real motor drivers do, so an allocator's
rounding (``1.0000001``) does not cost a whole command.

Adding a type is one dataclass::

    @message("dock_status")
    @dataclass(frozen=True, kw_only=True)
    class DockStatus(Message):
        dock_id: str = ident()
        power_on: bool = flag()
        reserved_by: str | None = ident(default=None)

Fields are declared with the helpers :func:`ident`, :func:`number`,
:func:`vector`, :func:`quaternion`, :func:`matrix`, :func:`nested`, ...; a
:class:`Struct` is a nested map; :meth:`Struct.validate` checks across fields.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import re
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple, TypeVar

import msgpack
import numpy as np

from cobot.conventions import DEFAULT_KEY_ROOT
from cobot.vehicle import MassProperties, Port, Rotor, Vehicle

# ---------------------------------------------------------------------------
# Limits
# ---------------------------------------------------------------------------

#: Largest payload accepted; larger ones are refused before unpacking.
MAX_PAYLOAD_BYTES = 1 << 20
#: Longest msgpack array (a TruthFrame column has one row per body).
MAX_ARRAY_LEN = 4096
#: Most entries in one msgpack map (a message's fields, a detail map).
MAX_MAP_LEN = 64
#: Longest string (reasons, names); ids are shorter, see ID_PATTERN.
MAX_STR_LEN = 1024
#: Longest binary blob (no message uses one; refused cheaply).
MAX_BIN_LEN = 0
#: Most rotors on one vehicle or in one command.
MAX_ROTORS = 64
#: Most bodies in a TruthFrame or a describe reply.
MAX_BODIES = MAX_ARRAY_LEN
#: Most members of one stack (robots and payloads welded together).
MAX_STACK_MEMBERS = 64
#: Most waypoints of a fleet task's route (:class:`TaskSpec`).
MAX_ROUTE_LEGS = 32
#: Most obstacles one :class:`Sensors` message carries (the nearest ones).
MAX_OBSTACLES = 16
#: Default largest payload of one message type (see ``message(max_bytes=...)``).
DEFAULT_MAX_MESSAGE_BYTES = 64 * 1024
#: Allowed deviation of a quaternion's norm from 1.
QUAT_NORM_TOL = 1e-3
#: Robot, body, stack, dock and task ids: safe as one key-expression chunk.
ID_PATTERN = re.compile(r"[A-Za-z0-9_-]{1,64}")
#: Short lower-case words (modes, kinds) that are not closed enumerations.
TOKEN_PATTERN = re.compile(r"[a-z][a-z0-9_]{0,31}")
_MAX_TICK = 2**63 - 1


class WireError(ValueError):
    """A message that is malformed or out of range; ``str()`` is the reason."""


# ---------------------------------------------------------------------------
# Key expressions
# ---------------------------------------------------------------------------

#: topic -> key pattern below the root; ``{id}`` is one id chunk.
TOPICS: dict[str, str] = {
    "clock": "sim/clock",
    "truth_frame": "sim/truth",
    "truth": "sim/truth/{id}",
    "events": "sim/events",
    "world": "sim/world",
    "sensors": "robot/{id}/sensors",
    "motors": "robot/{id}/motors",
    "status": "robot/{id}/status",
    "task": "robot/{id}/task",
    "alive": "robot/{id}/alive",
    "state": "robot/{id}/state",
    "stack_allocation": "stack/{id}/allocation",
    "dock_status": "dock/{id}/status",
    "dock_reserve": "dock/{id}/reserve",
    "dock_release": "dock/{id}/release",
    "dock_power": "dock/{id}/power",
    "dock_flow": "dock/{id}/flow",
    "dock_alive": "dock/{id}/alive",
    # fleet: "submit" is listed before the task-id pattern, so it wins in parse()
    "fleet_submit": "fleet/tasks/submit",
    "fleet_list": "fleet/tasks",
    "fleet_task": "fleet/tasks/{id}",
    "fleet_cancel": "fleet/tasks/{id}/cancel",
    "fleet_robots": "fleet/robots",
    "fleet_events": "fleet/events",
    "fleet_alive": "fleet/alive",
}


def check_id(value: object, what: str = "id") -> str:
    """Return ``value`` if it is a valid id (see :data:`ID_PATTERN`), else raise WireError."""
    if type(value) is not str or not ID_PATTERN.fullmatch(value):
        raise WireError(f"{what}: {value!r} is not an id (1-64 characters of A-Z a-z 0-9 _ -)")
    return value


class KeyMatch(NamedTuple):
    """What a received key is: its topic (a :data:`TOPICS` name) and its id, if any."""

    topic: str
    id: str | None


class Keys:
    """Key expressions of one fleet under ``root``.

    Parameters
    ----------
    root : one or more id chunks joined by ``/``, e.g. ``"cobot"`` or ``"lab2/cobot"``.

    Every ``<topic>(id)`` method returns the concrete key; ``<topic>_all()``
    returns the wildcard over every id. :meth:`parse` does the reverse.
    """

    def __init__(self, root: str = DEFAULT_KEY_ROOT) -> None:
        if type(root) is not str or not root:
            raise WireError(f"key root: expected a non-empty string, got {root!r}")
        for chunk in root.split("/"):
            check_id(chunk, f"key root {root!r}")
        self._root = root
        self._patterns = {t: tuple(p.split("/")) for t, p in TOPICS.items()}

    @property
    def root(self) -> str:
        return self._root

    def __repr__(self) -> str:
        return f"Keys({self._root!r})"

    def key(self, topic: str, id: str | None = None) -> str:
        """The key of ``topic`` for ``id`` (``"*"`` gives the wildcard over ids)."""
        try:
            pattern = TOPICS[topic]
        except KeyError:
            raise WireError(f"unknown topic {topic!r} (known: {', '.join(TOPICS)})") from None
        if "{id}" in pattern:
            if id != "*":
                check_id(id, f"{topic} id")
            return f"{self._root}/{pattern.replace('{id}', id)}"
        if id is not None:
            raise WireError(f"topic {topic!r} takes no id, got {id!r}")
        return f"{self._root}/{pattern}"

    # Simulator
    def clock(self) -> str:
        return self.key("clock")

    def truth(self, body_id: str) -> str:
        return self.key("truth", body_id)

    def truth_all(self) -> str:
        return self.key("truth", "*")

    def truth_frame(self) -> str:
        """The batched ground truth of every body (:class:`TruthFrame`)."""
        return self.key("truth_frame")

    def events(self) -> str:
        return self.key("events")

    def world(self) -> str:
        return self.key("world")

    # Robots
    def sensors(self, robot_id: str) -> str:
        return self.key("sensors", robot_id)

    def sensors_all(self) -> str:
        return self.key("sensors", "*")

    def motors(self, robot_id: str) -> str:
        return self.key("motors", robot_id)

    def motors_all(self) -> str:
        return self.key("motors", "*")

    def status(self, robot_id: str) -> str:
        return self.key("status", robot_id)

    def status_all(self) -> str:
        return self.key("status", "*")

    def task(self, robot_id: str) -> str:
        return self.key("task", robot_id)

    def task_all(self) -> str:
        return self.key("task", "*")

    def state(self, robot_id: str) -> str:
        return self.key("state", robot_id)

    def state_all(self) -> str:
        return self.key("state", "*")

    def alive(self, robot_id: str) -> str:
        return self.key("alive", robot_id)

    def alive_all(self) -> str:
        return self.key("alive", "*")

    # Stacks
    def stack_allocation(self, stack_id: str) -> str:
        return self.key("stack_allocation", stack_id)

    def stack_allocation_all(self) -> str:
        return self.key("stack_allocation", "*")

    # Docks
    def dock_status(self, dock_id: str) -> str:
        return self.key("dock_status", dock_id)

    def dock_status_all(self) -> str:
        return self.key("dock_status", "*")

    def dock_reserve(self, dock_id: str) -> str:
        return self.key("dock_reserve", dock_id)

    def dock_release(self, dock_id: str) -> str:
        return self.key("dock_release", dock_id)

    def dock_power(self, dock_id: str) -> str:
        """Query: switch the dock's power on or off (:class:`DockRequest` op ``power``)."""
        return self.key("dock_power", dock_id)

    def dock_flow(self, dock_id: str) -> str:
        """Sim -> dock: the power flowing from the dock through its chain (:class:`DockFlow`)."""
        return self.key("dock_flow", dock_id)

    def dock_flow_all(self) -> str:
        return self.key("dock_flow", "*")

    def dock_alive(self, dock_id: str) -> str:
        return self.key("dock_alive", dock_id)

    def dock_alive_all(self) -> str:
        return self.key("dock_alive", "*")

    # Fleet
    def fleet_submit(self) -> str:
        return self.key("fleet_submit")

    def fleet_list(self) -> str:
        return self.key("fleet_list")

    def fleet_task(self, task_id: str) -> str:
        return self.key("fleet_task", task_id)

    def fleet_cancel(self, task_id: str) -> str:
        return self.key("fleet_cancel", task_id)

    def fleet_robots(self) -> str:
        return self.key("fleet_robots")

    def fleet_events(self) -> str:
        return self.key("fleet_events")

    def fleet_alive(self) -> str:
        return self.key("fleet_alive")

    def fleet_all(self) -> str:
        """Wildcard over every fleet key (one queryable can serve them all)."""
        return f"{self._root}/fleet/**"

    def parse(self, key: object) -> KeyMatch:
        """Topic and id of a concrete key under this root.

        Raises
        ------
        WireError
            If the key is not under the root or matches no topic.
        """
        k = str(key)
        prefix = self._root + "/"
        if not k.startswith(prefix):
            raise WireError(f"key {k!r} is not under root {self._root!r}")
        chunks = tuple(k[len(prefix) :].split("/"))
        for topic, pattern in self._patterns.items():
            if len(pattern) != len(chunks):
                continue
            found: str | None = None
            for p, c in zip(pattern, chunks, strict=True):
                if p == "{id}":
                    if not ID_PATTERN.fullmatch(c):
                        break
                    found = c
                elif p != c:
                    break
            else:
                return KeyMatch(topic, found)
        raise WireError(f"key {k!r} matches no topic")

    def id_of(self, key: object, topic: str) -> str:
        """The id in ``key``, which must be a key of ``topic``."""
        m = self.parse(key)
        if m.topic != topic or m.id is None:
            raise WireError(f"key {str(key)!r} is a {m.topic} key, expected {topic}")
        return m.id


# ---------------------------------------------------------------------------
# Field specs: one check per field, shared by construction and decoding
# ---------------------------------------------------------------------------

_NO_DEFAULT: Any = dataclasses.MISSING


def _tname(v: object) -> str:
    return "nil" if v is None else type(v).__name__


def _number(x: object, name: str) -> float:
    t = type(x)
    if t is bool or t is np.bool_ or not isinstance(x, (int, float, np.integer, np.floating)):
        raise WireError(f"{name}: expected a number, got {_tname(x)}")
    try:
        f = float(x)
    except OverflowError:  # a Python int beyond float range
        raise WireError(f"{name}: {x} is not finite as a float") from None
    if not math.isfinite(f):
        raise WireError(f"{name}: {f} is not finite")
    return f


def _as_seq(v: object, name: str) -> Sequence[Any]:
    if type(v) is tuple or type(v) is list:
        return v  # type: ignore[return-value]
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise WireError(f"{name}: expected an array, got {_tname(v)}")


class Spec:
    """How one field is checked and encoded.

    ``check(value, name)`` returns the canonical Python value or raises
    :class:`WireError` naming ``name``; ``encode(value)`` returns what msgpack packs.
    """

    __slots__ = ()

    def check(self, value: object, name: str) -> Any:
        raise NotImplementedError

    def encode(self, value: Any) -> Any:
        return value


class Int(Spec):
    __slots__ = ("lo", "hi")

    def __init__(self, lo: int = 0, hi: int = _MAX_TICK) -> None:
        self.lo, self.hi = lo, hi

    def check(self, value: object, name: str) -> int:
        if type(value) is not int:
            if isinstance(value, np.integer):
                value = int(value)
            else:
                raise WireError(f"{name}: expected an integer, got {_tname(value)}")
        if not self.lo <= value <= self.hi:  # type: ignore[operator]
            raise WireError(f"{name}: {value} is outside [{self.lo}, {self.hi}]")
        return value  # type: ignore[return-value]


class Float(Spec):
    """A finite float in ``[lo, hi]`` (``lo`` excluded when ``positive``)."""

    __slots__ = ("lo", "hi", "positive")

    def __init__(self, lo: float = -math.inf, hi: float = math.inf, positive: bool = False) -> None:
        self.lo, self.hi, self.positive = lo, hi, positive

    def check(self, value: object, name: str) -> float:
        f = _number(value, name)
        if not self.lo <= f <= self.hi:
            raise WireError(f"{name}: {f} is outside [{self.lo}, {self.hi}]")
        if self.positive and f <= 0:
            raise WireError(f"{name}: {f} is not > 0")
        return f


class Bool(Spec):
    __slots__ = ()

    def check(self, value: object, name: str) -> bool:
        if type(value) is not bool:
            raise WireError(f"{name}: expected a boolean, got {_tname(value)}")
        return value


class Str(Spec):
    """A string, optionally matching a pattern or one of ``choices``."""

    __slots__ = ("max_len", "pattern", "choices", "what")

    def __init__(
        self,
        max_len: int = MAX_STR_LEN,
        pattern: re.Pattern[str] | None = None,
        choices: Sequence[str] | None = None,
        what: str = "",
    ) -> None:
        self.max_len, self.pattern, self.what = max_len, pattern, what
        self.choices = None if choices is None else tuple(choices)

    def check(self, value: object, name: str) -> str:
        if type(value) is not str:
            raise WireError(f"{name}: expected a string, got {_tname(value)}")
        if len(value) > self.max_len:
            raise WireError(f"{name}: string of {len(value)} characters exceeds {self.max_len}")
        if self.choices is not None and value not in self.choices:
            raise WireError(f"{name}: {value!r} is not one of {', '.join(self.choices)}")
        if self.pattern is not None and not self.pattern.fullmatch(value):
            raise WireError(f"{name}: {value!r} is not {self.what or self.pattern.pattern}")
        return value


_ID = Str(64, ID_PATTERN, what="an id (1-64 characters of A-Z a-z 0-9 _ -)")
_TOKEN = Str(32, TOKEN_PATTERN, what="a lower-case word ([a-z][a-z0-9_]{0,31})")


class Floats(Spec):
    """A vector of ``n_min..n_max`` finite floats, optionally of unit norm."""

    __slots__ = ("n_min", "n_max", "lo", "hi", "unit")

    def __init__(
        self,
        n_min: int,
        n_max: int | None = None,
        lo: float = -math.inf,
        hi: float = math.inf,
        unit: bool = False,
    ) -> None:
        self.n_min, self.n_max = n_min, n_min if n_max is None else n_max
        self.lo, self.hi, self.unit = lo, hi, unit

    def _shape(self) -> str:
        if self.n_min == self.n_max:
            return f"{self.n_min} numbers"
        return f"{self.n_min} to {self.n_max} numbers"

    def check(self, value: object, name: str) -> tuple[float, ...]:
        if (
            type(value) is tuple
            and self.n_min <= len(value) <= self.n_max
            and set(map(type, value)) == {float}
            # A finite sum means no inf or nan (an overflow just takes the slow path).
            and math.isfinite(sum(value))
        ):
            out: tuple[float, ...] = value
        else:  # slow path: converts ints and numpy values, and names the bad element
            v = _as_seq(value, name)
            if not self.n_min <= len(v) <= self.n_max:
                raise WireError(f"{name}: expected {self._shape()}, got {len(v)}")
            out = tuple(
                x if type(x) is float and math.isfinite(x) else _number(x, f"{name}[{i}]")
                for i, x in enumerate(v)
            )
        if out and (self.lo > -math.inf or self.hi < math.inf):
            if min(out) < self.lo or max(out) > self.hi:
                i, x = next((i, x) for i, x in enumerate(out) if not self.lo <= x <= self.hi)
                raise WireError(f"{name}[{i}]: {x} is outside [{self.lo}, {self.hi}]")
        if self.unit:
            norm = math.hypot(*out)
            if abs(norm - 1.0) > QUAT_NORM_TOL:
                raise WireError(f"{name}: norm {norm:.6g} is not 1 (tolerance {QUAT_NORM_TOL})")
        return out


class Matrix(Spec):
    """An array of rows, each ``cols`` finite floats (unit norm rows if ``unit``)."""

    __slots__ = ("row", "max_rows", "min_rows")

    def __init__(
        self, cols: int, max_rows: int = MAX_ARRAY_LEN, min_rows: int = 0, unit: bool = False
    ) -> None:
        self.row = Floats(cols, unit=unit)
        self.max_rows, self.min_rows = max_rows, min_rows

    def check(self, value: object, name: str) -> tuple[tuple[float, ...], ...]:
        v = _as_seq(value, name)
        if not self.min_rows <= len(v) <= self.max_rows:
            raise WireError(
                f"{name}: expected {self.min_rows} to {self.max_rows} rows, got {len(v)}"
            )
        if type(v) is tuple and self._fast_ok(v):
            return v  # type: ignore[return-value]
        # Slow path: converts ints and numpy values, and names the bad element.
        row = self.row.check
        return tuple(row(r, f"{name}[{i}]") for i, r in enumerate(v))

    def _fast_ok(self, v: tuple[Any, ...]) -> bool:
        """True when ``v`` is already canonical: tuples of ``cols`` finite floats."""
        cols = self.row.n_min
        if not v:
            return True
        # set(map(...)) iterates in C: a few microseconds for a hundred rows.
        if set(map(type, v)) != {tuple} or set(map(len, v)) != {cols}:
            return False
        if set(map(type, itertools.chain.from_iterable(v))) != {float}:
            return False
        # A finite sum means no inf or nan (an overflow only sends us to the slow path).
        if not math.isfinite(sum(itertools.chain.from_iterable(v))):
            return False
        if self.row.unit:
            a = np.array(v)
            norms = np.sqrt(np.einsum("ij,ij->i", a, a))
            return bool(np.all(np.abs(norms - 1.0) <= QUAT_NORM_TOL))
        return True


class Seq(Spec):
    """An array of up to ``max_len`` items, each checked by ``item``."""

    __slots__ = ("item", "max_len", "min_len", "unique")

    def __init__(
        self, item: Spec, max_len: int = MAX_ARRAY_LEN, min_len: int = 0, unique: bool = False
    ) -> None:
        self.item, self.max_len, self.min_len, self.unique = item, max_len, min_len, unique

    def check(self, value: object, name: str) -> tuple[Any, ...]:
        v = _as_seq(value, name)
        if not self.min_len <= len(v) <= self.max_len:
            raise WireError(
                f"{name}: expected {self.min_len} to {self.max_len} items, got {len(v)}"
            )
        if type(v) is tuple and self._fast_ok(v):
            out = v
        else:  # slow path: converts, and names the bad item
            out = tuple(self.item.check(x, f"{name}[{i}]") for i, x in enumerate(v))
        if self.unique and len(set(out)) != len(out):
            dup = next(x for x in out if out.count(x) > 1)
            raise WireError(f"{name}: {dup!r} appears more than once")
        return out

    def _fast_ok(self, v: tuple[Any, ...]) -> bool:
        """True when ``v`` is tuple of strings the item spec accepts as they are."""
        item = self.item
        if not v or type(item) is not Str or item.choices is not None:
            return False
        if set(map(type, v)) != {str} or max(map(len, v)) > item.max_len:
            return False
        return item.pattern is None or all(map(item.pattern.fullmatch, v))

    def encode(self, value: Any) -> Any:
        enc = self.item.encode
        return [enc(x) for x in value]


def _detail_value(x: object, name: str, in_list: bool = False) -> object:
    t = type(x)
    if x is None or t is bool:
        return x
    if t is int or isinstance(x, np.integer):
        if not -(2**63) <= x < 2**64:  # type: ignore[operator]
            raise WireError(f"{name}: {x} does not fit in 64 bits")
        return int(x)  # type: ignore[call-overload]
    if t is str:
        return Str().check(x, name)
    if isinstance(x, (float, np.floating)):
        return _number(x, name)
    if t is list or t is tuple or isinstance(x, Mapping):
        if in_list:
            raise WireError(f"{name}: nested lists or maps are not allowed")
        if isinstance(x, Mapping):
            raise WireError(f"{name}: maps are not allowed in a detail map")
        if len(x) > MAX_MAP_LEN:  # type: ignore[arg-type]
            raise WireError(f"{name}: list of {len(x)} items exceeds {MAX_MAP_LEN}")  # type: ignore[arg-type]
        return tuple(_detail_value(y, f"{name}[{i}]", True) for i, y in enumerate(x))  # type: ignore[arg-type]
    raise WireError(f"{name}: expected nil, bool, int, float, string or list, got {_tname(x)}")


class Detail(Spec):
    """A small map of string keys to scalars (or flat lists of scalars)."""

    __slots__ = ()

    def check(self, value: object, name: str) -> dict[str, object]:
        if not isinstance(value, Mapping):
            raise WireError(f"{name}: expected a map, got {_tname(value)}")
        if len(value) > MAX_MAP_LEN:
            raise WireError(f"{name}: map of {len(value)} entries exceeds {MAX_MAP_LEN}")
        out: dict[str, object] = {}
        for k, x in value.items():
            if type(k) is not str or not 0 < len(k) <= 64:
                raise WireError(f"{name}: key {k!r} is not a string of 1-64 characters")
            out[k] = _detail_value(x, f"{name}.{k}")
        return out


M = TypeVar("M", bound="Struct")


class Nested(Spec):
    """A nested :class:`Struct` (a map on the wire)."""

    __slots__ = ("cls",)

    def __init__(self, cls: type[Struct]) -> None:
        self.cls = cls

    def check(self, value: object, name: str) -> Struct:
        if isinstance(value, self.cls):
            return value
        if not isinstance(value, dict):
            raise WireError(f"{name}: expected a {self.cls.__name__} map, got {_tname(value)}")
        try:
            return self.cls._from_map(value)
        except _StructError as exc:
            raise WireError(f"{name}: {exc}") from None
        except WireError as exc:
            raise WireError(f"{name}.{exc}") from None

    def encode(self, value: Any) -> Any:
        return value._to_map()


# ---------------------------------------------------------------------------
# Vehicles on the wire
# ---------------------------------------------------------------------------

_V3 = Floats(3)
_POS = Float(positive=True)
_VEHICLE_FIELDS = {
    "name": Str(128),
    "mass_kg": _POS,
    "com_m": _V3,
    "inertia_kg_m2": Matrix(3, 3, 3),
    "rotor_position_m": Matrix(3, MAX_ROTORS),
    "rotor_axis": Matrix(3, MAX_ROTORS),
    "rotor_spin": Seq(Int(-1, 1), MAX_ROTORS),
    "rotor_k1_n": Seq(_POS, MAX_ROTORS),
    "rotor_k2_nm": Seq(Float(0.0), MAX_ROTORS),
    "port_name": Seq(Str(64), 16, unique=True),
    "port_position_m": Matrix(3, 16),
    "port_axis": Matrix(3, 16),
    "radius_m": _POS,
    "height_m": _POS,
    "screen_axis": _V3,
    "camera_axis": _V3,
    "extra": Detail(),
}


def vehicle_to_wire(v: Vehicle) -> dict[str, Any]:
    """Compact msgpack-ready map of a :class:`cobot.vehicle.Vehicle`.

    Rotors and ports are stored as columns (one array per attribute, one row
    per rotor or port) rather than as a list of maps: about half the bytes.
    """
    return {
        "name": v.name,
        "mass_kg": float(v.mass.mass_kg),
        "com_m": [float(x) for x in v.mass.com_m],
        "inertia_kg_m2": [[float(x) for x in row] for row in v.mass.inertia_kg_m2],
        "rotor_position_m": [[float(x) for x in r.position_m] for r in v.rotors],
        "rotor_axis": [[float(x) for x in r.axis] for r in v.rotors],
        "rotor_spin": [int(r.spin) for r in v.rotors],
        "rotor_k1_n": [float(r.k1_n) for r in v.rotors],
        "rotor_k2_nm": [float(r.k2_nm) for r in v.rotors],
        "port_name": [p.name for p in v.ports],
        "port_position_m": [[float(x) for x in p.position_m] for p in v.ports],
        "port_axis": [[float(x) for x in p.axis] for p in v.ports],
        "radius_m": float(v.radius_m),
        "height_m": float(v.height_m),
        "screen_axis": [float(x) for x in v.screen_axis],
        "camera_axis": [float(x) for x in v.camera_axis],
        "extra": {k: float(x) for k, x in v.extra.items()},
    }


def vehicle_from_wire(d: object, name: str = "vehicle") -> Vehicle:
    """The :class:`~cobot.vehicle.Vehicle` of a map made by :func:`vehicle_to_wire`.

    Raises
    ------
    WireError
        Naming the field when the map is malformed or describes no valid vehicle.
    """
    if not isinstance(d, dict):
        raise WireError(f"{name}: expected a vehicle map, got {_tname(d)}")
    extra = set(d) - set(_VEHICLE_FIELDS)
    if extra:
        raise WireError(f"{name}: unknown field {sorted(map(str, extra))[0]!r}")
    missing = [k for k in _VEHICLE_FIELDS if k not in d]
    if missing:
        raise WireError(f"{name}: missing field {missing[0]!r}")
    f = {k: spec.check(d[k], f"{name}.{k}") for k, spec in _VEHICLE_FIELDS.items()}
    n = len(f["rotor_position_m"])
    for k in ("rotor_axis", "rotor_spin", "rotor_k1_n", "rotor_k2_nm"):
        if len(f[k]) != n:
            raise WireError(f"{name}.{k}: {len(f[k])} entries but {n} rotor positions")
    n_ports = len(f["port_name"])
    for k in ("port_position_m", "port_axis"):
        if len(f[k]) != n_ports:
            raise WireError(f"{name}.{k}: {len(f[k])} entries but {n_ports} port names")
    for k, x in f["extra"].items():
        if type(x) is not float and type(x) is not int:
            raise WireError(f"{name}.extra.{k}: expected a number, got {_tname(x)}")
    try:
        mass = MassProperties(f["mass_kg"], f["com_m"], f["inertia_kg_m2"])
        rotors = tuple(
            Rotor(p, a, s, k1, k2)
            for p, a, s, k1, k2 in zip(
                f["rotor_position_m"],
                f["rotor_axis"],
                f["rotor_spin"],
                f["rotor_k1_n"],
                f["rotor_k2_nm"],
                strict=True,
            )
        )
        ports = tuple(
            Port(nm, p, a)
            for nm, p, a in zip(f["port_name"], f["port_position_m"], f["port_axis"], strict=True)
        )
        return Vehicle(
            f["name"],
            mass,
            rotors,
            ports,
            f["radius_m"],
            f["height_m"],
            f["screen_axis"],
            f["camera_axis"],
            {k: float(x) for k, x in f["extra"].items()},
        )
    except (ValueError, TypeError) as exc:
        raise WireError(f"{name}: {exc}") from None


class VehicleSpec(Spec):
    """A :class:`~cobot.vehicle.Vehicle`, as :func:`vehicle_to_wire` writes it."""

    __slots__ = ()

    def check(self, value: object, name: str) -> Vehicle:
        if isinstance(value, Vehicle):
            return value
        return vehicle_from_wire(value, name)

    def encode(self, value: Any) -> Any:
        return vehicle_to_wire(value)


# ---------------------------------------------------------------------------
# Field helpers (use as dataclass field defaults)
# ---------------------------------------------------------------------------


def _field(spec: Spec, default: Any) -> Any:
    meta = {"wire": spec}
    if default is _NO_DEFAULT:
        return dataclasses.field(metadata=meta)
    if isinstance(default, (dict, list)):
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def ident(default: Any = _NO_DEFAULT) -> Any:
    """An id (:data:`ID_PATTERN`)."""
    return _field(_ID, default)


def ident_list(max_len: int = MAX_ARRAY_LEN, min_len: int = 0, default: Any = ()) -> Any:
    """Distinct ids."""
    return _field(Seq(_ID, max_len, min_len, unique=True), default)


def token(default: Any = _NO_DEFAULT) -> Any:
    """A lower-case word (:data:`TOKEN_PATTERN`), for open-ended modes and kinds."""
    return _field(_TOKEN, default)


def choice(*choices: str, default: Any = _NO_DEFAULT) -> Any:
    """One of the given strings."""
    return _field(Str(64, choices=choices), default)


def text(max_len: int = MAX_STR_LEN, default: Any = _NO_DEFAULT) -> Any:
    """Free text (reasons, names)."""
    return _field(Str(max_len), default)


def text_list(max_len: int = MAX_MAP_LEN, default: Any = ()) -> Any:
    return _field(Seq(Str(), max_len), default)


def integer(lo: int = 0, hi: int = _MAX_TICK, default: Any = _NO_DEFAULT) -> Any:
    """An integer in ``[lo, hi]`` (default: a tick, ``[0, 2**63)``)."""
    return _field(Int(lo, hi), default)


def integer_list(
    lo: int = 0, hi: int = _MAX_TICK, max_len: int = MAX_ROTORS, default: Any = ()
) -> Any:
    return _field(Seq(Int(lo, hi), max_len), default)


def number(
    lo: float = -math.inf, hi: float = math.inf, positive: bool = False, default: Any = _NO_DEFAULT
) -> Any:
    """A finite float in ``[lo, hi]``; ``positive`` also excludes 0."""
    return _field(Float(lo, hi, positive), default)


def flag(default: Any = _NO_DEFAULT) -> Any:
    return _field(Bool(), default)


def vector(
    n: int,
    n_max: int | None = None,
    lo: float = -math.inf,
    hi: float = math.inf,
    default: Any = _NO_DEFAULT,
) -> Any:
    """``n`` finite floats (``n..n_max`` if ``n_max`` is given), held as a tuple."""
    return _field(Floats(n, n_max, lo, hi), default)


def quaternion(default: Any = _NO_DEFAULT) -> Any:
    """A unit quaternion ``(w, x, y, z)`` (norm within :data:`QUAT_NORM_TOL` of 1)."""
    return _field(Floats(4, unit=True), default)


def matrix(
    cols: int, max_rows: int = MAX_ARRAY_LEN, unit: bool = False, default: Any = _NO_DEFAULT
) -> Any:
    """Rows of ``cols`` finite floats, held as a tuple of tuples."""
    return _field(Matrix(cols, max_rows, unit=unit), default)


def detail_map(default: Any = None) -> Any:
    """A small map of string keys to scalars or flat lists (default: empty)."""
    return _field(Detail(), {} if default is None else default)


def nested(cls: type[Struct], default: Any = _NO_DEFAULT) -> Any:
    """A nested :class:`Struct`."""
    return _field(Nested(cls), default)


def nested_list(cls: type[Struct], max_len: int = MAX_ARRAY_LEN, default: Any = ()) -> Any:
    return _field(Seq(Nested(cls), max_len), default)


def vehicle_field(default: Any = _NO_DEFAULT) -> Any:
    """A :class:`~cobot.vehicle.Vehicle` (see :func:`vehicle_to_wire`)."""
    return _field(VehicleSpec(), default)


# ---------------------------------------------------------------------------
# Structs and messages
# ---------------------------------------------------------------------------


class _Layout(NamedTuple):
    """A struct's fields as the codec needs them, computed once per class."""

    fields: tuple[tuple[str, Spec], ...]
    names: frozenset[str]
    required: tuple[str, ...]
    none_ok: frozenset[str]  # fields whose default is None: None means absent


_LAYOUTS: dict[type, _Layout] = {}


def _layout(cls: type) -> _Layout:
    lay = _LAYOUTS.get(cls)
    if lay is None:
        fields, required, none_ok = [], [], []
        for f in dataclasses.fields(cls):
            spec = f.metadata.get("wire")
            if spec is None:
                raise TypeError(f"{cls.__name__}.{f.name} has no wire spec")
            fields.append((f.name, spec))
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                required.append(f.name)
            if f.default is None:
                none_ok.append(f.name)
        lay = _LAYOUTS[cls] = _Layout(
            tuple(fields),
            frozenset(n for n, _ in fields),
            tuple(required),
            frozenset(none_ok),
        )
    return lay


class _StructError(WireError):
    """A reason about a nested struct as a whole (not about one of its fields)."""


def _whole(cls: type, reason: str) -> WireError:
    """An error about a struct as a whole: ``sensors: reason`` for a message."""
    t = getattr(cls, "TYPE", "")
    return WireError(f"{t}: {reason}") if t else _StructError(reason)


def _within(cls: type, exc: WireError) -> WireError:
    """A field's error seen from its struct: ``sensors.position_m: reason``."""
    t = getattr(cls, "TYPE", "")
    return WireError(f"{t}.{exc}") if t else exc


class Struct:
    """Base of the frozen dataclasses that travel in messages (maps on the wire).

    Subclasses declare fields with the helpers above (:func:`ident`,
    :func:`vector`, ...) and may override :meth:`validate` for checks that
    involve several fields.
    """

    def __post_init__(self) -> None:
        cls = type(self)
        lay = _layout(cls)
        set_ = object.__setattr__
        for name, spec in lay.fields:
            v = getattr(self, name)
            if v is None:
                if name in lay.none_ok:
                    continue
                raise _within(cls, WireError(f"{name}: missing (nil)"))
            try:
                set_(self, name, spec.check(v, name))
            except WireError as exc:
                raise _within(cls, exc) from None
        try:
            self.validate()
        except WireError as exc:
            raise _whole(cls, str(exc)) from None

    def validate(self) -> None:
        """Checks across fields; raise :class:`WireError` with the reason."""

    def _to_map(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for name, spec in _layout(type(self)).fields:
            v = getattr(self, name)
            if v is not None:
                out[name] = spec.encode(v)
        return out

    @classmethod
    def _from_map(cls: type[M], d: Mapping[Any, Any], skip: frozenset[str] = frozenset()) -> M:
        lay = _layout(cls)
        extra = d.keys() - lay.names - skip
        if extra:
            raise _whole(cls, f"unknown field {sorted(map(repr, extra))[0]}")
        for n in lay.required:
            if d.get(n) is None:
                raise _whole(cls, f"missing field {n!r}")
        if skip:
            d = {k: v for k, v in d.items() if k not in skip}
        return cls(**d)


class Message(Struct):
    """Base of the top-level message types; see :func:`message`."""

    TYPE: ClassVar[str] = ""
    SCHEMA: ClassVar[int] = 0
    MAX_BYTES: ClassVar[int] = DEFAULT_MAX_MESSAGE_BYTES


#: type name -> message class
REGISTRY: dict[str, type[Message]] = {}

T = TypeVar("T", bound=Message)


def message(
    type_name: str, schema: int = 1, max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES
) -> Callable[[type[T]], type[T]]:
    """Register a frozen, keyword-only dataclass as the message ``type_name``.

    ``max_bytes`` (at most :data:`MAX_PAYLOAD_BYTES`) is the largest payload
    :func:`decode` unpacks for this type: a flood of big payloads costs nothing.
    """
    if not 0 < max_bytes <= MAX_PAYLOAD_BYTES:
        raise ValueError(f"max_bytes must be in (0, {MAX_PAYLOAD_BYTES}], got {max_bytes}")
    if not TOKEN_PATTERN.fullmatch(type_name):
        raise ValueError(f"message type name {type_name!r} is not a lower-case word")

    def register(cls: type[T]) -> type[T]:
        if not dataclasses.is_dataclass(cls) or not cls.__dataclass_params__.frozen:  # type: ignore[attr-defined]
            raise TypeError(f"{cls.__name__} must be a frozen dataclass")
        if type_name in REGISTRY and REGISTRY[type_name] is not cls:
            raise ValueError(f"message type {type_name!r} is already {REGISTRY[type_name]}")
        cls.TYPE = type_name
        cls.SCHEMA = schema
        cls.MAX_BYTES = max_bytes
        _layout(cls)  # fail at import time if a field lacks a spec
        REGISTRY[type_name] = cls
        return cls

    return register


def encode(msg: Message) -> bytes:
    """The msgpack bytes of a message."""
    if not isinstance(msg, Message) or not msg.TYPE:
        raise TypeError(f"encode expects a registered Message, got {type(msg).__name__}")
    d = {"type": msg.TYPE, "schema": msg.SCHEMA}
    d.update(msg._to_map())
    return msgpack.packb(d, use_bin_type=True)


_ENVELOPE = frozenset(("type", "schema"))


def _unpack(payload: object, max_bytes: int = MAX_PAYLOAD_BYTES, what: str = "") -> dict[Any, Any]:
    if isinstance(payload, memoryview):
        payload = payload.tobytes()
    if not isinstance(payload, (bytes, bytearray)):
        raise WireError(f"payload: expected bytes, got {_tname(payload)}")
    if len(payload) > max_bytes:
        raise WireError(f"payload of {len(payload)} bytes exceeds {max_bytes}{what}")
    try:
        d = msgpack.unpackb(
            payload,
            raw=False,
            use_list=False,
            strict_map_key=True,
            max_str_len=MAX_STR_LEN,
            max_bin_len=MAX_BIN_LEN,
            max_array_len=MAX_ARRAY_LEN,
            max_map_len=MAX_MAP_LEN,
            max_ext_len=0,
        )
    except Exception as exc:  # msgpack raises several unrelated types for bad bytes
        why = str(exc) or {"FormatError": "reserved byte", "StackError": "nested too deep"}.get(
            type(exc).__name__, type(exc).__name__
        )
        raise WireError(f"payload is not valid msgpack within limits: {why}") from None
    if not isinstance(d, dict):
        raise WireError(f"payload: expected a map, got {_tname(d)}")
    return d


def _message_class(d: Mapping[Any, Any]) -> type[Message]:
    name = d.get("type")
    cls = REGISTRY.get(name) if type(name) is str else None
    if cls is None:
        raise WireError(f"unknown message type {name!r}")
    return cls


def _build(cls: type[T], d: Mapping[Any, Any]) -> T:
    schema = d.get("schema")
    if type(schema) is not int or schema != cls.SCHEMA:
        raise WireError(f"{cls.TYPE}: unknown schema version {schema!r} (supported: {cls.SCHEMA})")
    return cls._from_map(d, skip=_ENVELOPE)


def decode(kind: type[T] | str, payload: object) -> T:
    """Decode and validate a message of the expected kind.

    Parameters
    ----------
    kind : message class (or its type name) the payload must hold.
    payload : msgpack bytes (bytes, bytearray or memoryview).

    Raises
    ------
    WireError
        For anything malformed, out of range, of another type or of an unknown
        schema version; the text names the field and the reason.
    """
    cls = REGISTRY.get(kind) if isinstance(kind, str) else kind
    if cls is None or not isinstance(cls, type) or not issubclass(cls, Message):
        raise TypeError(f"decode: unknown message kind {kind!r}")
    d = _unpack(payload, cls.MAX_BYTES, f" (the limit for {cls.TYPE})")
    got = d.get("type")
    if got != cls.TYPE:
        raise WireError(f"expected a {cls.TYPE} message, got type {got!r}")
    return _build(cls, d)  # type: ignore[return-value]


def decode_any(payload: object) -> Message:
    """Decode a message of whatever registered type its ``type`` field names."""
    d = _unpack(payload)
    return _build(_message_class(d), d)


def decoder(kind: type[T]) -> Callable[[object], T]:
    """``payload -> message`` for one kind (what :func:`cobot.net.guarded` takes)."""

    def _decode(payload: object) -> T:
        return decode(kind, payload)

    _decode.__name__ = f"decode_{kind.TYPE}"
    return _decode


# ---------------------------------------------------------------------------
# The messages
# ---------------------------------------------------------------------------

Vec = tuple[float, ...]
Mat = tuple[tuple[float, ...], ...]

CLOCK_MODES = ("lockstep", "realtime")
#: Kinds of :class:`Event`. Add new ones here (receivers reject unknown kinds).
EVENT_KINDS = (
    "coupled",
    "uncoupled",
    "contact",
    "battery_empty",
    "battery_full",
    "charging_started",
    "charging_stopped",
    "robot_timeout",
    "rotor_failed",
    "spawned",
    "removed",
)
HEALTH = ("ok", "degraded", "fault")
#: What a body is; docks are held fixed in the module.
MEMBER_KINDS = ("robot", "payload", "dock")
STACK_ROLES = ("none", "leader", "member")
WORLD_OPS = ("spawn_robot", "spawn_payload", "spawn_dock", "remove", "describe", "uncouple")
BODY_KINDS = ("robot", "payload", "dock", "crew")
TASK_OPS = ("goto", "hold", "cancel", "bid", "assign", "dock", "undock", "arm")
#: Dock station states (see :class:`DockStatus`).
DOCK_STATES = ("free", "reserved", "occupied", "charging")
DOCK_OPS = ("reserve", "release", "power", "status")
#: ``none``: no goal; ``active``: moving to it; ``reached``: inside its tolerance
#: (and it keeps holding there); ``failed``: given up, ``faults`` says why.
GOAL_STATES = ("none", "active", "reached", "failed")


@message("clock")
@dataclass(frozen=True, kw_only=True)
class Clock(Message):
    """``<root>/sim/clock``: the simulator's tick. In lockstep mode the sim waits
    for every live robot's :class:`Motors` of this tick before stepping."""

    tick: int = integer()
    time_s: float = number(0.0)
    mode: str = choice(*CLOCK_MODES)
    dt_s: float | None = number(positive=True, default=None)  # physics step per tick


@dataclass(frozen=True, kw_only=True)
class CouplingLink(Struct):
    """One coupled pair of ports: ``body_a``'s ``port_a`` to ``body_b``'s ``port_b``."""

    body_a: str = ident()
    port_a: str = ident()
    body_b: str = ident()
    port_b: str = ident()


@dataclass(frozen=True, kw_only=True)
class Coupling(Struct):
    """Which stack a robot is part of, and where each member sits in it.

    ``members`` are sorted by id; ``member_kinds[i]`` is ``robot``, ``payload`` or
    ``dock``; ``member_position_m[i]``, ``member_quat_wxyz[i]``: the pose of member
    ``i``'s body frame in the body frame of ``members[0]`` (the sim's welds hold
    it fixed); ``links``: the coupled port pairs (a tree over the members).
    """

    stack_id: str = ident()
    members: tuple[str, ...] = ident_list(MAX_STACK_MEMBERS, min_len=1, default=_NO_DEFAULT)
    member_kinds: tuple[str, ...] = text_list(MAX_STACK_MEMBERS)
    member_position_m: Mat = matrix(3, MAX_STACK_MEMBERS)
    member_quat_wxyz: Mat = matrix(4, MAX_STACK_MEMBERS, unit=True)
    links: tuple[CouplingLink, ...] = nested_list(CouplingLink, MAX_STACK_MEMBERS)

    def validate(self) -> None:
        n = len(self.members)
        if len(self.member_position_m) != n or len(self.member_quat_wxyz) != n:
            raise WireError(
                f"{n} members but {len(self.member_position_m)} positions and "
                f"{len(self.member_quat_wxyz)} quaternions"
            )
        if self.member_kinds and len(self.member_kinds) != n:
            raise WireError(f"{n} members but {len(self.member_kinds)} member_kinds")
        for k in self.member_kinds:
            if k not in MEMBER_KINDS:
                raise WireError(f"member_kinds: {k!r} is not one of {', '.join(MEMBER_KINDS)}")
        ids = set(self.members)
        for link in self.links:
            for b in (link.body_a, link.body_b):
                if b not in ids:
                    raise WireError(f"links: {b!r} is not among the members")

    def kind_of(self, body_id: str) -> str:
        """The kind of member ``body_id`` (``robot`` when kinds were not sent)."""
        if not self.member_kinds:
            return "robot"
        return self.member_kinds[self.members.index(body_id)]

    def robots(self) -> tuple[str, ...]:
        """The members that are robots, sorted by id."""
        return tuple(m for m in self.members if self.kind_of(m) == "robot")


@dataclass(frozen=True, kw_only=True)
class Obstacle(Struct):
    """A body the robot senses near it that is not a robot on the wire (a crew
    member): its centre's world position and velocity and the radius of the sphere
    that holds it, at the tick of the :class:`Sensors` that carries it."""

    body_id: str = ident()
    position_m: Vec = vector(3)
    velocity_m_s: Vec = vector(3)
    radius_m: float = number(positive=True)


@message("sensors")
@dataclass(frozen=True, kw_only=True)
class Sensors(Message):
    """``<root>/robot/<id>/sensors``: what the robot measures at ``tick`` (noisy).

    World-frame position and velocity, body-to-world quaternion, body-frame
    angular velocity (see :mod:`cobot.conventions`). ``obstacles``: the crew
    members within the sensing range (a proximity sensor's stand-in), nearest
    first, at most :data:`MAX_OBSTACLES`; None (left out on the wire) when none is
    in range, so a message from before the field decodes as "none" and a receiver
    from before it still reads the messages of a robot with nobody near.
    """

    robot_id: str = ident()
    tick: int = integer()
    time_s: float = number(0.0)
    position_m: Vec = vector(3)
    velocity_m_s: Vec = vector(3)
    quat_wxyz: Vec = quaternion()
    omega_rad_s: Vec = vector(3)
    battery_soc: float | None = number(0.0, 1.0, default=None)
    # power into the battery from a dock (through a chain), W; None: not charging
    charge_power_w: float | None = number(0.0, default=None)
    coupling: Coupling | None = nested(Coupling, default=None)
    obstacles: tuple[Obstacle, ...] | None = nested_list(Obstacle, MAX_OBSTACLES, default=None)

    def validate(self) -> None:
        if self.coupling is not None and self.robot_id not in self.coupling.members:
            raise WireError(f"coupling.members does not include robot {self.robot_id!r}")
        seen: set[str] = set()
        for ob in self.obstacles or ():
            if ob.body_id == self.robot_id or ob.body_id in seen:
                raise WireError(f"obstacles: {ob.body_id!r} is the robot itself or repeated")
            seen.add(ob.body_id)


@message("motors")
@dataclass(frozen=True, kw_only=True)
class Motors(Message):
    """``<root>/robot/<id>/motors``: rotor commands ``u_i`` for ``tick`` (the sim clips
    to ``|u| <= 1``)."""

    robot_id: str = ident()
    tick: int = integer()
    commands: Vec = vector(1, MAX_ROTORS)
    # the robot's ports that are armed (latch when they meet an armed port) from this tick
    armed_ports: tuple[str, ...] = ident_list(8)


#: What binds a blocked leg (``robot_agent.blocked``); ``stalled``: nothing binds.
BLOCK_KINDS = ("robot", "obstacle", "wall", "stalled")


@dataclass(frozen=True, kw_only=True)
class Blocked(Struct):
    """What blocks the leg a robot flies (its ``Status.blocked``): the binding
    constraint's ``kind``, the body (a robot's or crew member's id, a wall's name
    like ``-z``; empty when stalled with nothing binding), how far (centre to centre,
    or to the wall; 0 when nothing binds), the constraint in words, and the sim time
    the leg stopped making progress."""

    kind: str = choice(*BLOCK_KINDS)
    body_id: str = text(default="")
    distance_m: float = number(0.0, default=0.0)
    constraint: str = text(default="")
    since_s: float = number(0.0, default=0.0)


@message("status")
@dataclass(frozen=True, kw_only=True)
class Status(Message):
    """``<root>/robot/<id>/status``: what the agent is doing and how well."""

    robot_id: str = ident()
    time_s: float = number(0.0)
    mode: str = token()  # e.g. idle, goto, hold, docking, charging, stacked, off
    tick: int | None = integer(default=None)
    task_id: str | None = ident(default=None)
    goal_position_m: Vec | None = vector(3, default=None)
    goal_quat_wxyz: Vec | None = quaternion(default=None)
    position_error_m: float | None = number(0.0, default=None)
    attitude_error_rad: float | None = number(0.0, math.pi + 1e-9, default=None)
    saturation: float | None = number(0.0, 1.0, default=None)  # max |u_i| before clipping, capped
    battery_soc: float | None = number(0.0, 1.0, default=None)
    health: str = choice(*HEALTH, default="ok")
    faults: tuple[str, ...] = text_list()
    failed_rotors: tuple[int, ...] = integer_list(0, MAX_ROTORS - 1)
    stack_role: str = choice(*STACK_ROLES, default="none")
    stack_id: str | None = ident(default=None)
    sensor_gap_s: float | None = number(0.0, default=None)  # age of the last sensor message
    goal_state: str = choice(*GOAL_STATES, default="none")
    goal_seq: int = integer(default=0)  # counts goals accepted, so a director can tell them apart
    blocked: Blocked | None = nested(Blocked, default=None)  # the leg makes no progress: why

    def validate(self) -> None:
        if (self.stack_role == "none") != (self.stack_id is None):
            raise WireError(f"stack_role {self.stack_role!r} with stack_id {self.stack_id!r}")


@message("robot_state")
@dataclass(frozen=True, kw_only=True)
class RobotState(Message):
    """``<root>/robot/<id>/state``: the robot's own estimate at ``tick``, for its
    neighbours' safety filters (published every tick, before its motors)."""

    robot_id: str = ident()
    tick: int = integer()
    time_s: float = number(0.0)
    position_m: Vec = vector(3)
    velocity_m_s: Vec = vector(3)
    radius_m: float = number(positive=True)
    stack_id: str | None = ident(default=None)


@message("truth")
@dataclass(frozen=True, kw_only=True)
class Truth(Message):
    """``<root>/sim/truth/<body>``: exact pose and twist of one body."""

    body_id: str = ident()
    tick: int = integer()
    time_s: float = number(0.0)
    position_m: Vec = vector(3)
    quat_wxyz: Vec = quaternion()
    velocity_m_s: Vec = vector(3)
    omega_rad_s: Vec = vector(3)


@message("truth_frame", max_bytes=MAX_PAYLOAD_BYTES)
@dataclass(frozen=True, kw_only=True)
class TruthFrame(Message):
    """``<root>/sim/truth``: every body's :class:`Truth` at one tick, as columns
    (row ``i`` of each belongs to ``body_ids[i]``)."""

    tick: int = integer()
    time_s: float = number(0.0)
    body_ids: tuple[str, ...] = ident_list(MAX_BODIES, default=_NO_DEFAULT)
    position_m: Mat = matrix(3, MAX_BODIES)
    quat_wxyz: Mat = matrix(4, MAX_BODIES, unit=True)
    velocity_m_s: Mat = matrix(3, MAX_BODIES)
    omega_rad_s: Mat = matrix(3, MAX_BODIES)

    def validate(self) -> None:
        n = len(self.body_ids)
        for name in ("position_m", "quat_wxyz", "velocity_m_s", "omega_rad_s"):
            if len(getattr(self, name)) != n:
                raise WireError(f"{name}: {len(getattr(self, name))} rows but {n} body_ids")

    def __len__(self) -> int:
        return len(self.body_ids)

    def bodies(self) -> Iterator[Truth]:
        """One :class:`Truth` per body."""
        for i, b in enumerate(self.body_ids):
            yield Truth(
                body_id=b,
                tick=self.tick,
                time_s=self.time_s,
                position_m=self.position_m[i],
                quat_wxyz=self.quat_wxyz[i],
                velocity_m_s=self.velocity_m_s[i],
                omega_rad_s=self.omega_rad_s[i],
            )

    @staticmethod
    def of(tick: int, time_s: float, truths: Sequence[Truth]) -> TruthFrame:
        """Batch single-body truths (their own tick and time are ignored)."""
        return TruthFrame(
            tick=tick,
            time_s=time_s,
            body_ids=tuple(t.body_id for t in truths),
            position_m=tuple(t.position_m for t in truths),
            quat_wxyz=tuple(t.quat_wxyz for t in truths),
            velocity_m_s=tuple(t.velocity_m_s for t in truths),
            omega_rad_s=tuple(t.omega_rad_s for t in truths),
        )


@message("event")
@dataclass(frozen=True, kw_only=True)
class Event(Message):
    """``<root>/sim/events``: something happened to ``bodies`` (see :data:`EVENT_KINDS`).

    ``detail`` carries kind-specific facts, e.g. ``{"ports": ["top", "bottom"],
    "stack_id": "s1"}`` for ``coupled``.
    """

    kind: str = choice(*EVENT_KINDS)
    tick: int = integer()
    time_s: float = number(0.0)
    bodies: tuple[str, ...] = ident_list(MAX_BODIES)
    detail: dict[str, object] = detail_map()


@dataclass(frozen=True, kw_only=True)
class BodyInfo(Struct):
    """One body of the world, as ``describe`` reports it."""

    body_id: str = ident()
    kind: str = choice(*BODY_KINDS)
    position_m: Vec = vector(3)
    quat_wxyz: Vec = quaternion()
    vehicle: Vehicle | None = vehicle_field(default=None)
    stack_id: str | None = ident(default=None)
    # robots: battery state of charge; payloads: False when the mass is not declared
    battery_soc: float | None = number(0.0, 1.0, default=None)
    mass_declared: bool = flag(default=True)
    armed_ports: tuple[str, ...] = ident_list(8)


@message("world_request")
@dataclass(frozen=True, kw_only=True)
class WorldRequest(Message):
    """Query on ``<root>/sim/world``.

    ``spawn_robot`` (a vehicle with rotors), ``spawn_payload`` (a vehicle without
    rotors), ``spawn_dock`` (a body without rotors held fixed in the module) need
    ``body_id``, ``vehicle`` and a pose; ``remove`` needs ``body_id``;
    ``describe`` lists every body (or only ``body_id``); ``uncouple`` separates
    ``body_id`` from ``other_id`` (from every body coupled to it when None),
    pushing the two apart at ``separation_m_s`` along the port axis.
    """

    op: str = choice(*WORLD_OPS)
    body_id: str | None = ident(default=None)
    vehicle: Vehicle | None = vehicle_field(default=None)
    position_m: Vec = vector(3, default=(0.0, 0.0, 0.0))
    quat_wxyz: Vec = quaternion(default=(1.0, 0.0, 0.0, 0.0))
    velocity_m_s: Vec = vector(3, default=(0.0, 0.0, 0.0))
    omega_rad_s: Vec = vector(3, default=(0.0, 0.0, 0.0))
    other_id: str | None = ident(default=None)  # uncouple: the other body
    separation_m_s: float = number(0.0, 1.0, default=0.0)  # uncouple: relative speed apart
    mass_declared: bool = flag(default=True)  # spawn_payload: controllers may know its mass
    requester: str | None = ident(default=None)  # who asks (logged, named in events)

    def validate(self) -> None:
        if self.op.startswith("spawn_") or self.op in ("remove", "uncouple"):
            if self.body_id is None:
                raise WireError(f"op {self.op} needs body_id")
        if self.op.startswith("spawn_"):
            if self.vehicle is None:
                raise WireError(f"op {self.op} needs a vehicle")
            has_rotors = self.vehicle.n_rotors > 0
            if has_rotors != (self.op == "spawn_robot"):
                raise WireError(
                    f"op {self.op} with a vehicle of {self.vehicle.n_rotors} rotors "
                    "(robots have rotors, payloads and docks none)"
                )
        elif self.vehicle is not None:
            raise WireError(f"op {self.op} takes no vehicle")


@message("world_reply", max_bytes=MAX_PAYLOAD_BYTES)
@dataclass(frozen=True, kw_only=True)
class WorldReply(Message):
    """Reply to a :class:`WorldRequest`; ``reason`` says why when not ``ok``."""

    ok: bool = flag()
    reason: str = text(default="")
    body_id: str | None = ident(default=None)
    tick: int | None = integer(default=None)
    time_s: float | None = number(0.0, default=None)
    bodies: tuple[BodyInfo, ...] = nested_list(BodyInfo, MAX_BODIES)
    module_min_m: Vec | None = vector(3, default=None)  # the module's interior box
    module_max_m: Vec | None = vector(3, default=None)
    control_period_s: float | None = number(positive=True, default=None)
    # the robots' sensor noise std: position m, velocity m/s, attitude deg, omega deg/s
    sensor_noise_std: Vec | None = vector(4, default=None)
    links: tuple[CouplingLink, ...] = nested_list(CouplingLink, MAX_BODIES)  # coupling graph


@dataclass(frozen=True, kw_only=True)
class TaskSpec(Struct):
    """A fleet task as robots bid on it and execute it.

    ``kind`` is open-ended (e.g. ``telepresence``: be at ``position_m`` facing
    ``quat_wxyz`` for ``duration_s``; ``transport``: take ``payload_id`` to
    ``destination_m``); ``detail`` carries anything else.
    """

    task_id: str = ident()
    kind: str = token()
    position_m: Vec | None = vector(3, default=None)
    quat_wxyz: Vec | None = quaternion(default=None)
    payload_id: str | None = ident(default=None)
    destination_m: Vec | None = vector(3, default=None)
    destination_quat_wxyz: Vec | None = quaternion(default=None)
    duration_s: float | None = number(0.0, default=None)
    max_speed_m_s: float | None = number(positive=True, default=None)
    priority: int = integer(-1000, 1000, default=0)
    detail: dict[str, object] = detail_map()
    # The route the fleet planned for it (what a robot bids on): waypoints in order;
    # per leg (the leg that ends at route_m[i]) a speed cap (0: the robot's own), the
    # mass carried besides the robot's own, and the time spent at its end (docking,
    # confirming); then ``duration_s`` at the last waypoint.
    route_m: Mat | None = matrix(3, MAX_ROUTE_LEGS, default=None)
    leg_max_speed_m_s: Vec | None = vector(0, MAX_ROUTE_LEGS, lo=0.0, default=None)
    leg_load_kg: Vec | None = vector(0, MAX_ROUTE_LEGS, lo=0.0, default=None)
    leg_hold_s: Vec | None = vector(0, MAX_ROUTE_LEGS, lo=0.0, default=None)
    # where the robot could charge once done (dock approach points): the nearest counts
    docks_m: Mat | None = matrix(3, MAX_STACK_MEMBERS, default=None)
    target_id: str | None = ident(default=None)  # telepresence: the body to face

    def validate(self) -> None:
        n = 0 if self.route_m is None else len(self.route_m)
        for name in ("leg_max_speed_m_s", "leg_load_kg", "leg_hold_s"):
            col = getattr(self, name)
            if col is not None and len(col) != n:
                raise WireError(f"{name}: {len(col)} legs but {n} route_m waypoints")


@message("task_request")
@dataclass(frozen=True, kw_only=True)
class TaskRequest(Message):
    """Query on ``<root>/robot/<id>/task``.

    ``goto`` needs ``position_m`` and ``quat_wxyz``; ``hold`` keeps the current
    pose; ``cancel`` drops ``task_id`` (or whatever is running); ``bid`` asks
    what ``task`` would cost this robot; ``assign`` hands it ``task``.
    """

    op: str = choice(*TASK_OPS)
    task_id: str | None = ident(default=None)
    position_m: Vec | None = vector(3, default=None)
    quat_wxyz: Vec | None = quaternion(default=None)
    max_speed_m_s: float | None = number(positive=True, default=None)
    task: TaskSpec | None = nested(TaskSpec, default=None)
    # goto only: when the goal counts as reached, and route scripting
    tolerance_m: float | None = number(positive=True, default=None)
    tolerance_rad: float | None = number(positive=True, default=None)
    hold_s: float | None = number(0.0, default=None)  # inside tolerance this long
    not_before_s: float | None = number(0.0, default=None)  # sim time it may start
    queue: bool = flag(default=False)  # append after the current goals instead of replacing
    # dock / undock / arm: the target body's port, this robot's port
    target_id: str | None = ident(default=None)
    target_port: str | None = ident(default=None)
    port: str | None = ident(default=None)
    armed: bool | None = flag(default=None)  # arm: True arms ``port``, False disarms it
    standoff_m: float | None = number(positive=True, default=None)  # dock: approach point
    approach_speed_m_s: float | None = number(positive=True, default=None)  # dock: last leg
    retries: int | None = integer(0, 20, default=None)  # dock: attempts after the first
    separation_m_s: float | None = number(0.0, 1.0, default=None)  # undock: push apart

    def validate(self) -> None:
        if self.op == "goto" and (self.position_m is None or self.quat_wxyz is None):
            raise WireError("op goto needs position_m and quat_wxyz")
        if self.op == "dock" and self.target_id is None:
            raise WireError("op dock needs target_id")
        if self.op == "arm" and (self.port is None or self.armed is None):
            raise WireError("op arm needs port and armed")
        if self.op in ("bid", "assign") and self.task is None:
            raise WireError(f"op {self.op} needs a task")


@message("task_reply")
@dataclass(frozen=True, kw_only=True)
class TaskReply(Message):
    """Reply to a :class:`TaskRequest`; for a bid, ``cost`` (lower wins) and ``eta_s``."""

    ok: bool = flag()
    reason: str = text(default="")
    robot_id: str | None = ident(default=None)
    task_id: str | None = ident(default=None)
    cost: float | None = number(0.0, default=None)
    eta_s: float | None = number(0.0, default=None)
    detail: dict[str, object] = detail_map()


@dataclass(frozen=True, kw_only=True)
class MemberCommands(Struct):
    robot_id: str = ident()
    commands: Vec = vector(1, MAX_ROTORS)


@dataclass(frozen=True, kw_only=True)
class StackGoal(Struct):
    """A stack's goal, in the world, for the pose of the body frame of ``frame_id``
    (the leader that planned it; a successor re-expresses it for its own frame)."""

    frame_id: str = ident()
    position_m: Vec = vector(3)
    quat_wxyz: Vec = quaternion()
    tolerance_m: float = number(positive=True)
    tolerance_rad: float = number(positive=True)
    hold_s: float = number(0.0)
    max_speed_m_s: float | None = number(positive=True, default=None)
    task_id: str | None = ident(default=None)


@message("stack_allocation")
@dataclass(frozen=True, kw_only=True)
class StackAllocation(Message):
    """``<root>/stack/<stack>/allocation``: the leader's share of rotor commands
    for every member at ``tick``."""

    stack_id: str = ident()
    tick: int = integer()
    leader: str = ident()
    members: tuple[MemberCommands, ...] = nested_list(MemberCommands, MAX_STACK_MEMBERS)
    # robots the leader left out (no liveliness): their rotors are not used
    dropped: tuple[str, ...] = ident_list(MAX_STACK_MEMBERS)
    # the current goal then the queued ones, so a successor carries on with them
    goals: tuple[StackGoal, ...] = nested_list(StackGoal, 64)
    goal_seq: int = integer(default=0)

    def validate(self) -> None:
        ids = [m.robot_id for m in self.members]
        if len(set(ids)) != len(ids):
            raise WireError("members: a robot appears more than once")
        if self.leader not in ids:
            raise WireError(f"leader {self.leader!r} is not among the members")

    def commands_for(self, robot_id: str) -> Vec | None:
        for m in self.members:
            if m.robot_id == robot_id:
                return m.commands
        return None


# ---------------------------------------------------------------------------
# Dock stations
# ---------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class ChargeShare(Struct):
    """One robot charging through a dock: ``depth`` links from the dock (1: coupled
    to the dock itself), the power reaching its battery, its state of charge."""

    robot_id: str = ident()
    depth: int = integer(1, MAX_STACK_MEMBERS)
    power_w: float = number(0.0)
    battery_soc: float = number(0.0, 1.0)


@message("dock_flow")
@dataclass(frozen=True, kw_only=True)
class DockFlow(Message):
    """``<root>/dock/<id>/flow``, sim -> dock station: what flows out of the dock.

    ``supplied_w`` leaves the dock; ``shares`` reach the batteries, ``consumed_w``
    powers the docked robots themselves (avionics, rotors), ``loss_w`` is lost in
    the links: ``supplied = stored + consumed + lost``. Energies are totals since the
    sim started.
    """

    dock_id: str = ident()
    tick: int = integer()
    time_s: float = number(0.0)
    power_on: bool = flag()
    occupants: tuple[str, ...] = ident_list(MAX_STACK_MEMBERS)  # bodies coupled in its chain
    supplied_w: float = number(0.0)
    loss_w: float = number(0.0)
    consumed_w: float = number(0.0, default=0.0)  # the docked robots' own use, paid by the dock
    shares: tuple[ChargeShare, ...] = nested_list(ChargeShare, MAX_STACK_MEMBERS)
    energy_supplied_j: float = number(0.0)
    energy_stored_j: float = number(0.0)
    energy_lost_j: float = number(0.0)
    energy_consumed_j: float = number(0.0, default=0.0)


@message("dock_status")
@dataclass(frozen=True, kw_only=True)
class DockStatus(Message):
    """``<root>/dock/<id>/status``: a dock station's state, port and power."""

    dock_id: str = ident()
    time_s: float = number(0.0)  # sim time of the last clock seen
    state: str = choice(*DOCK_STATES)
    power_on: bool = flag()
    rated_power_w: float = number(0.0)
    link_efficiency: float = number(0.0, 1.0)
    port_position_m: Vec = vector(3)  # world frame
    port_axis: Vec = vector(3)  # outward unit axis, world frame
    reserved_by: str | None = ident(default=None)
    reservation_expires_s: float | None = number(0.0, default=None)  # sim time
    occupants: tuple[str, ...] = ident_list(MAX_STACK_MEMBERS)
    power_w: float = number(0.0, default=0.0)  # leaving the dock now
    loss_w: float = number(0.0, default=0.0)
    shares: tuple[ChargeShare, ...] = nested_list(ChargeShare, MAX_STACK_MEMBERS)
    energy_supplied_j: float = number(0.0, default=0.0)
    energy_stored_j: float = number(0.0, default=0.0)
    energy_lost_j: float = number(0.0, default=0.0)
    energy_consumed_j: float = number(0.0, default=0.0)


@message("dock_request")
@dataclass(frozen=True, kw_only=True)
class DockRequest(Message):
    """Query on ``dock/<id>/reserve`` (op ``reserve``), ``release``, ``power``
    (``power_on``) or ``status``.

    A reservation holds for ``duration_s`` of sim time (default: the station's)
    and is renewed by reserving again with the same ``owner``.
    """

    op: str = choice(*DOCK_OPS)
    owner: str | None = ident(default=None)
    duration_s: float | None = number(positive=True, default=None)
    power_on: bool | None = flag(default=None)

    def validate(self) -> None:
        if self.op in ("reserve", "release") and self.owner is None:
            raise WireError(f"op {self.op} needs owner")
        if self.op == "power" and self.power_on is None:
            raise WireError("op power needs power_on")


@message("dock_reply")
@dataclass(frozen=True, kw_only=True)
class DockReply(Message):
    """Reply to a :class:`DockRequest`: ``ok`` or the ``reason``, and the status after it."""

    ok: bool = flag()
    reason: str = text(default="")
    status: DockStatus | None = nested(DockStatus, default=None)


# ---------------------------------------------------------------------------
# Fleet manager (fleet/tasks/..., fleet/robots, fleet/events)
# ---------------------------------------------------------------------------

#: What a fleet task can be. The wire carries any lower-case word as the kind so
#: that :func:`fleet.tasks.validate` can name an unknown one with the others.
FLEET_TASK_KINDS = ("telepresence", "transport", "goto", "dock", "undock", "hold")
#: A fleet task's life: queued -> assigned -> active -> done | failed | cancelled
#: (assigned or active go back to queued when their robot vanishes).
FLEET_TASK_STATES = ("queued", "assigned", "active", "done", "failed", "cancelled")
#: Most history entries one :class:`FleetTask` carries (the newest; the ledger keeps all).
MAX_FLEET_HISTORY = 256
#: Most tasks in one :class:`FleetList` reply.
MAX_FLEET_LIST = 2048


def _fleet_states(default: Any = ()) -> Any:
    return _field(Seq(Str(16, choices=FLEET_TASK_STATES), 6, unique=True), default)


@dataclass(frozen=True, kw_only=True)
class FleetTaskBody(Struct):
    """A task as a client asks for it (``fleet/tasks/submit``).

    The wire checks only types (and unit quaternions); ranges, the kind, known
    bodies and the module box are checked by :func:`fleet.tasks.validate`,
    which names every invalid field at once.

    ``telepresence``: ``target_m`` (a point) or ``target_id`` (a body, which may
    move), ``standoff_m``, ``duration_s``. ``transport``: ``payload_id``,
    ``destination_m`` (and ``destination_quat_wxyz``) for the payload.
    ``goto``: ``position_m`` (and ``quat_wxyz``). ``dock``: ``dock_id`` (a
    station or ``"nearest"``), optionally ``charge_to_soc`` (stay until charged,
    then undock). ``undock``. ``hold``: optionally ``duration_s``. Any kind may
    name its robot (``robot_id``); otherwise robots bid for it.
    """

    kind: str = token()
    robot_id: str | None = ident(default=None)
    position_m: Vec | None = vector(3, default=None)
    quat_wxyz: Vec | None = quaternion(default=None)
    target_m: Vec | None = vector(3, default=None)
    target_id: str | None = ident(default=None)
    standoff_m: float | None = number(default=None)
    duration_s: float | None = number(default=None)
    payload_id: str | None = ident(default=None)
    destination_m: Vec | None = vector(3, default=None)
    destination_quat_wxyz: Vec | None = quaternion(default=None)
    dock_id: str | None = ident(default=None)
    charge_to_soc: float | None = number(default=None)
    max_speed_m_s: float | None = number(default=None)
    priority: int = integer(-1000, 1000, default=0)


@dataclass(frozen=True, kw_only=True)
class FleetHistoryEntry(Struct):
    """One state change of a task: wall time (Unix s), sim time if known, the new
    state, its robot and why."""

    time_s: float = number(0.0)
    state: str = choice(*FLEET_TASK_STATES)
    sim_time_s: float | None = number(0.0, default=None)
    robot_id: str | None = ident(default=None)
    reason: str = text(default="")


@dataclass(frozen=True, kw_only=True)
class FleetTask(Struct):
    """A task as the fleet manager's ledger holds it.

    Times are wall-clock Unix seconds: ``created_s`` (submitted), ``assigned_s``,
    ``started_s`` (first primitive accepted), ``ended_s`` (done, failed or
    cancelled); the latest of each when a task was put back. ``step`` names the
    primitive being flown (e.g. ``"goto 2/3"``). ``history`` holds the newest
    :data:`MAX_FLEET_HISTORY` changes (``history_total`` counts all; a list
    reply leaves it empty).
    """

    task_id: str = ident()
    kind: str = token()
    state: str = choice(*FLEET_TASK_STATES)
    body: FleetTaskBody = nested(FleetTaskBody)
    robot_id: str | None = ident(default=None)
    request_id: str | None = ident(default=None)
    source: str = token(default="client")  # client | battery (the fleet's own charge task)
    reason: str = text(default="")
    step: str = text(128, default="")
    created_s: float = number(0.0)
    updated_s: float = number(0.0)
    assigned_s: float | None = number(0.0, default=None)
    started_s: float | None = number(0.0, default=None)
    ended_s: float | None = number(0.0, default=None)
    attempts: int = integer(default=0)  # times it was assigned
    history: tuple[FleetHistoryEntry, ...] = nested_list(FleetHistoryEntry, MAX_FLEET_HISTORY)
    history_total: int = integer(default=0)


@message("fleet_submit")
@dataclass(frozen=True, kw_only=True)
class FleetSubmit(Message):
    """Query on ``fleet/tasks/submit``. A retried submit with the same
    ``request_id`` gets the same task id (never a second task)."""

    request_id: str | None = ident(default=None)
    task: FleetTaskBody = nested(FleetTaskBody)


@message("fleet_query")
@dataclass(frozen=True, kw_only=True)
class FleetQuery(Message):
    """Query on ``fleet/tasks`` (list: filters ``states``, ``robot_id``, ``kind``,
    newest ``limit``), ``fleet/tasks/<id>`` (get), ``fleet/tasks/<id>/cancel``
    (``reason``) or ``fleet/robots`` (the roster)."""

    states: tuple[str, ...] = _fleet_states()
    robot_id: str | None = ident(default=None)
    kind: str | None = token(default=None)
    limit: int = integer(1, MAX_FLEET_LIST, default=1000)
    reason: str = text(default="")


@message("fleet_reply", max_bytes=MAX_PAYLOAD_BYTES)
@dataclass(frozen=True, kw_only=True)
class FleetReply(Message):
    """Reply to submit, get and cancel: ``ok`` and the task, or ``reason`` and, for
    an invalid task, one entry per invalid field in ``errors``
    (``"duration_s: -1 is negative"``). ``created`` is False when a submit's
    request id was already known (the same task is returned)."""

    ok: bool = flag()
    reason: str = text(default="")
    errors: tuple[str, ...] = text_list()
    task_id: str | None = ident(default=None)
    created: bool = flag(default=False)
    task: FleetTask | None = nested(FleetTask, default=None)


@message("fleet_list", max_bytes=MAX_PAYLOAD_BYTES)
@dataclass(frozen=True, kw_only=True)
class FleetList(Message):
    """Reply to a list query: the matching tasks (oldest first, without history);
    ``total`` counts every match (more than listed when over the limit)."""

    tasks: tuple[FleetTask, ...] = nested_list(FleetTask, MAX_FLEET_LIST)
    total: int = integer(default=0)


@dataclass(frozen=True, kw_only=True)
class RobotEntry(Struct):
    """One robot in the fleet's roster.

    ``present``: its liveliness token is there; ``mode``, ``battery_soc``,
    ``goal_state`` from its last :class:`Status` (``status_age_s`` wall seconds
    ago); ``task_id``: the fleet task it is on; ``available``: it could be bid on
    now, else ``why`` not (busy, charging, battery low, gone, ...).
    """

    robot_id: str = ident()
    present: bool = flag()
    mode: str | None = token(default=None)
    battery_soc: float | None = number(0.0, 1.0, default=None)
    goal_state: str | None = choice(*GOAL_STATES, default=None)
    task_id: str | None = ident(default=None)
    charging: bool = flag(default=False)
    status_age_s: float | None = number(0.0, default=None)
    available: bool = flag(default=False)
    why: str = text(default="")


@message("fleet_robots", max_bytes=MAX_PAYLOAD_BYTES)
@dataclass(frozen=True, kw_only=True)
class FleetRobots(Message):
    """Reply to a ``fleet/robots`` query: every robot the fleet knows of, by id."""

    robots: tuple[RobotEntry, ...] = nested_list(RobotEntry, MAX_BODIES)
    time_s: float = number(0.0)  # wall clock, Unix s


@message("fleet_event")
@dataclass(frozen=True, kw_only=True)
class FleetEvent(Message):
    """``fleet/events``: a task changed state (published after the ledger committed it).

    ``seq`` increases by one per change across all tasks (the ledger's history
    row), so a watcher can tell whether it missed one.
    """

    seq: int = integer()
    task_id: str = ident()
    kind: str = token()
    state: str = choice(*FLEET_TASK_STATES)
    previous: str | None = choice(*FLEET_TASK_STATES, default=None)
    robot_id: str | None = ident(default=None)
    time_s: float = number(0.0)
    sim_time_s: float | None = number(0.0, default=None)
    reason: str = text(default="")


@message("error")
@dataclass(frozen=True, kw_only=True)
class ErrorReply(Message):
    """The payload of a Zenoh ``reply_err``: why a query was refused."""

    reason: str = text()
    key: str | None = text(default=None)  # the refusing queryable's key
