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
A message is a frozen :class:`msgspec.Struct` (a :class:`Message`) registered
under its tag, the type name, with a schema version (:func:`message`). On the
wire it is one msgpack map::

    {"type": "sensors", "schema": 1, "robot_id": "r1", "tick": 12, ...}

whose other keys are the struct's field names (units in the names). A field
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

Adding a type is one struct::

    @message
    class DockStatus(Message, tag="dock_status"):
        dock_id: Id
        power_on: bool
        reserved_by: Id | None = None

Fields are typed with msgspec constraints (:data:`Finite`, :data:`Id`,
:data:`Vec3`, :data:`Quat`, :func:`rows`, :func:`number`, ...), checked by
msgspec's decoder, and marks for the checks it cannot express; a
:class:`Struct` is a nested map; :meth:`Struct.validate` checks across fields.
A changed copy is :func:`replace` (validated like any construction).
"""

from __future__ import annotations

import itertools
import math
import re
import sys
import types
from collections.abc import Callable, Iterator, Sequence
from typing import (
    Annotated,
    Any,
    ClassVar,
    Literal,
    NamedTuple,
    TypeVar,
    Union,
    get_args,
    get_origin,
    get_type_hints,
)

import msgpack
import msgspec
import msgspec.inspect
import numpy as np
from msgspec import Meta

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
#: Most neighbours (other robots) one :class:`Sensors` message carries (the nearest ones).
MAX_NEIGHBOURS = 16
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
    "world_view": "sim/world/describe",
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

    def world_view(self) -> str:
        """``describe`` only: what a read-only role (an observer) may query."""
        return self.key("world_view")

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
# Field types: msgspec constraints, checked by msgspec's decoder in C
# ---------------------------------------------------------------------------

_FMAX = sys.float_info.max


class _Mark:
    """A check msgspec's constraints cannot express, run by :meth:`Struct.__post_init__`."""

    __slots__ = ()

    def __repr__(self) -> str:
        return type(self).__name__


class _Unit(_Mark):
    """The vector has unit norm within :data:`QUAT_NORM_TOL`."""


class _Unique(_Mark):
    """No item appears twice."""


class _IsId(_Mark):
    """An id (:data:`ID_PATTERN`): checked in Python, about 10x faster than msgspec's regex."""


class _AsVehicle(_Mark):
    """A :class:`VehicleMap` on the wire, held as a :class:`~cobot.vehicle.Vehicle`."""


_UNIT, _UNIQUE, _AS_VEHICLE, _IS_ID = _Unit(), _Unique(), _AsVehicle(), _IsId()
_ID_CHARS = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_-"

#: A finite float (the bounds refuse inf and nan).
Finite = Annotated[float, Meta(ge=-_FMAX, le=_FMAX)]
#: A finite float >= 0 (times, durations, errors, costs, energies).
NonNeg = Annotated[float, Meta(ge=0.0, le=_FMAX)]
#: A finite float > 0 (speeds, time steps, radii, tolerances).
Positive = Annotated[float, Meta(gt=0.0, le=_FMAX)]
#: A float in [0, 1] (state of charge, saturation, efficiency).
Fraction = Annotated[float, Meta(ge=0.0, le=1.0)]
#: A tick or a counter: an integer in [0, 2**63).
Tick = Annotated[int, Meta(ge=0, le=_MAX_TICK)]
# (?!\n)$: "$" alone would let a trailing newline through (Python and JSON Schema agree on this).
_ID_RE = f"^{ID_PATTERN.pattern}(?!\\n)$"
_TOKEN_RE = f"^{TOKEN_PATTERN.pattern}(?!\\n)$"
#: An id (:data:`ID_PATTERN`), safe as one key-expression chunk.
Id = Annotated[
    str, Meta(max_length=64, extra_json_schema={"minLength": 1, "pattern": _ID_RE}), _IS_ID
]
#: A short lower-case word (:data:`TOKEN_PATTERN`) for open-ended modes and kinds.
Token = Annotated[str, Meta(max_length=32, pattern=_TOKEN_RE)]
#: Free text (reasons, names).
Text = Annotated[str, Meta(max_length=MAX_STR_LEN)]
ShortText = Annotated[str, Meta(max_length=128)]
Vec3 = tuple[Finite, Finite, Finite]
#: A unit quaternion ``(w, x, y, z)`` (norm within :data:`QUAT_NORM_TOL` of 1; not renormalised).
Quat = Annotated[
    tuple[Finite, Finite, Finite, Finite],
    Meta(description=f"unit quaternion (w, x, y, z): norm 1 within {QUAT_NORM_TOL}"),
    _UNIT,
]
Vec = tuple[float, ...]
Mat = tuple[tuple[float, ...], ...]


def rows(item: Any, max_len: int = MAX_ARRAY_LEN, min_len: int = 0) -> Any:
    """An array of up to ``max_len`` items of type ``item``, held as a tuple."""
    return Annotated[tuple[item, ...], Meta(min_length=min_len, max_length=max_len)]


def ids(max_len: int = MAX_ARRAY_LEN, min_len: int = 0) -> Any:
    """Distinct ids."""
    return Annotated[tuple[Id, ...], Meta(min_length=min_len, max_length=max_len), _UNIQUE]


def integer(lo: int = 0, hi: int = _MAX_TICK) -> Any:
    """An integer in ``[lo, hi]``."""
    return Annotated[int, Meta(ge=lo, le=hi)]


def number(lo: float = -_FMAX, hi: float = _FMAX) -> Any:
    """A finite float in ``[lo, hi]``."""
    return Annotated[float, Meta(ge=lo, le=hi)]


def _detail() -> Any:
    scalar = None | bool | int | Finite | Text
    key = Annotated[str, Meta(min_length=1, max_length=64)]
    return Annotated[dict[key, scalar | rows(scalar, MAX_MAP_LEN)], Meta(max_length=MAX_MAP_LEN)]


#: A small map of string keys to scalars or flat lists of scalars (no nested maps).
Detail = _detail()


# ---------------------------------------------------------------------------
# Structs and messages
# ---------------------------------------------------------------------------


class _Layout(NamedTuple):
    """What :meth:`Struct.__post_init__` checks of one class, computed once."""

    units: tuple[str, ...]  # unit-norm vectors
    unit_rows: tuple[str, ...]  # arrays of unit-norm vectors
    unique: tuple[str, ...]
    vehicles: tuple[str, ...]
    check: Callable[[Any], None] | None  # the decode-time checks
    plain: bool  # encoded through _plain (it holds vehicles, maybe nested)
    defaults: tuple[tuple[str, Any], ...]  # (field, default) for _plain's omissions


_LAYOUTS: dict[type, _Layout] = {}


class _Checks(dict[type, Callable[[Any], None] | None]):
    def __missing__(self, cls: type) -> Callable[[Any], None] | None:
        return _layout(cls).check


_CHECKS = _Checks()
_UNBUILT: Any = object()
_NOTHING: Any = msgspec.NODEFAULT


def _marks(hint: Any) -> tuple[set[type], set[type], Any]:
    """(marks on the field, marks on its items, the bare type) of a field's type hint."""
    if get_origin(hint) in (Union, types.UnionType):
        hint = next(a for a in get_args(hint) if a is not type(None))
    own: set[type] = set()
    if get_origin(hint) is Annotated:
        hint, *meta = get_args(hint)
        own = {type(m) for m in meta if isinstance(m, _Mark)}
    items: set[type] = set()
    args = get_args(hint) if get_origin(hint) is tuple else ()
    if len(args) == 2 and args[1] is Ellipsis and get_origin(args[0]) is Annotated:
        items = {type(m) for m in get_args(args[0])[1:] if isinstance(m, _Mark)}
    return own, items, hint


def _layout(cls: type) -> _Layout:
    lay = _LAYOUTS.get(cls)
    if lay is not None:
        return lay
    hints = get_type_hints(cls, include_extras=True)
    units, unit_rows, unique, vehicles, nested = [], [], [], [], []
    idents, ident_rows = [], []
    for name in cls.__struct_fields__:  # type: ignore[attr-defined]
        own, items, bare = _marks(hints[name])
        if _IsId in own:
            idents.append(name)
        if _IsId in items:
            ident_rows.append(name)
        if _Unit in own:
            units.append(name)
        if _Unit in items:
            unit_rows.append(name)
        if _Unique in own:
            unique.append(name)
        if _AsVehicle in own:
            vehicles.append(name)
        for t in (bare, *get_args(bare)):
            if isinstance(t, type) and issubclass(t, Struct) and t is not cls:
                nested.append(t)
    plain = bool(vehicles) or any(_layout(t).plain for t in nested)
    defaults = tuple(
        (f.name, f.default if f.default is not _NOTHING else f.default_factory())
        for f in msgspec.structs.fields(cls)
        if not f.required
    )
    check = _checker(
        cls,
        tuple(idents),
        tuple(ident_rows),
        tuple(units),
        tuple(unit_rows),
        tuple(unique),
        tuple(vehicles),
        cls.validate is not Struct.validate,
    )
    lay = _LAYOUTS[cls] = _Layout(
        tuple(units), tuple(unit_rows), tuple(unique), tuple(vehicles), check, plain, defaults
    )
    _CHECKS[cls] = check
    return lay


def _field_error(name: str, reason: str) -> WireError:
    # The marker makes the error read "<struct>.<name>: reason" once msgspec has
    # prefixed it with the struct's path (see _reason).
    return WireError(f"\x1f{name}: {reason}")


class _StructMeta(msgspec.StructMeta):
    """Construction goes through :func:`_construct` (decoding does not call it)."""

    def __call__(cls, *args: Any, **kwargs: Any) -> Any:
        if args:  # positional values (pickle passes them): in field order
            kwargs.update(zip(cls.__struct_fields__, args, strict=False))  # type: ignore[attr-defined]
        return _construct(cls, kwargs)  # type: ignore[arg-type]


class Struct(
    msgspec.Struct,
    metaclass=_StructMeta,
    frozen=True,
    kw_only=True,
    forbid_unknown_fields=True,
    omit_defaults=True,
):
    """Base of the frozen structs that travel in messages (maps on the wire).

    Fields are typed with msgspec constraints (:data:`Finite`, :data:`Id`,
    :data:`Quat`, :func:`rows`, ...); :meth:`validate` checks across fields.
    Constructing one validates it like decoding does (and canonicalises numpy
    values and lists into floats and tuples), so a struct that exists is valid.
    """

    def __post_init__(self) -> None:
        """Hot path (every struct of every decoded message, and construction, which
        decodes too): the checks msgspec's constraints cannot express."""
        check = _CHECKS[type(self)]
        if check is not None:
            check(self)

    def validate(self) -> None:
        """Checks across fields; raise :class:`WireError` with the reason."""


def _unit_error(name: str, norm: float) -> WireError:
    return _field_error(name, f"norm {norm:.6g} is not 1 (tolerance {QUAT_NORM_TOL})")


def _check_unit_rows(v: Mat, name: str) -> None:
    norms = list(itertools.starmap(math.hypot, v))
    if 1.0 - QUAT_NORM_TOL <= min(norms) and max(norms) <= 1.0 + QUAT_NORM_TOL:
        return
    for i, norm in enumerate(norms):  # only to name the bad row
        if abs(norm - 1.0) > QUAT_NORM_TOL:
            raise _unit_error(f"{name}[{i}]", norm)


def _not_an_id(name: str, v: object) -> WireError:
    return _field_error(name, f"{_short(v)} is not an id (1-64 characters of A-Z a-z 0-9 _ -)")


def _check_id_rows(v: tuple[str, ...], name: str) -> None:
    # strip() leaves something iff a character is not an id character
    if "".join(v).strip(_ID_CHARS) or "" in v:
        i = next(i for i, x in enumerate(v) if not x or x.strip(_ID_CHARS))
        raise _not_an_id(f"{name}[{i}]", v[i])


def _duplicate(name: str, v: tuple[Any, ...]) -> WireError:
    dup = next(x for x in v if v.count(x) > 1)
    return _field_error(name, f"{dup!r} appears more than once")


def _checker(
    cls: type,
    idents: tuple[str, ...],
    ident_rows: tuple[str, ...],
    units: tuple[str, ...],
    unit_rows: tuple[str, ...],
    unique: tuple[str, ...],
    vehicles: tuple[str, ...],
    validate: bool,
) -> Callable[[Any], None] | None:
    """The decode-time checks of one struct class as one generated function (None:
    nothing to check). Hot path: straight-line code per field, no loops over names,
    measured 0.3 us less per message than a generic loop (benchmarks/wire.py)."""
    body: list[str] = []
    for n in idents:  # strip() leaves something iff a character is not an id character
        body += [
            f"v = obj.{n}",
            f"if v is not None and (not v or v.strip(chars)): raise bad_id({n!r}, v)",
        ]
    for n in ident_rows:
        body += [f"v = obj.{n}", f"if v: check_id_rows(v, {n!r})"]
    for n in units:
        body += [
            f"v = obj.{n}",
            "if v is not None:",
            "    norm = hypot(*v)",
            f"    if not lo <= norm <= hi: raise unit_error({n!r}, norm)",
        ]
    for n in unit_rows:
        body += [f"v = obj.{n}", f"if v: check_unit_rows(v, {n!r})"]
    for n in unique:
        body += [f"v = obj.{n}", f"if v and len(set(v)) != len(v): raise duplicate({n!r}, v)"]
    for n in vehicles:
        body += [f"v = obj.{n}", f"if isinstance(v, VehicleMap): set_(obj, {n!r}, vehicle_of(v))"]
    if validate:
        body.append("validate(obj)")
    if not body:
        return None
    scope: dict[str, Any] = {
        "chars": _ID_CHARS,
        "hypot": math.hypot,
        "lo": 1.0 - QUAT_NORM_TOL,
        "hi": 1.0 + QUAT_NORM_TOL,
        "bad_id": _not_an_id,
        "check_id_rows": _check_id_rows,
        "unit_error": _unit_error,
        "check_unit_rows": _check_unit_rows,
        "duplicate": _duplicate,
        "VehicleMap": VehicleMap,
        "set_": msgspec.structs.force_setattr,
        "vehicle_of": _vehicle_of,
        "validate": cls.validate,
    }
    exec("def check(obj):\n" + "".join(f"    {line}\n" for line in body), scope)
    return scope["check"]  # type: ignore[no-any-return]


def _canon_hook(x: object) -> object:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, Vehicle):
        return vehicle_to_wire(x)
    raise TypeError(f"cannot send a {type(x).__name__}")


_CANON_ENC = msgspec.msgpack.Encoder(enc_hook=_canon_hook)
_ENC = msgspec.msgpack.Encoder()
_STRUCT_DECODERS: dict[type, msgspec.msgpack.Decoder[Any]] = {}


def _struct_decoder(cls: type[S]) -> msgspec.msgpack.Decoder[S]:
    dec = _STRUCT_DECODERS.get(cls)
    if dec is None:
        dec = _STRUCT_DECODERS[cls] = msgspec.msgpack.Decoder(cls)
    return dec


def _plain(x: Any) -> Any:
    """What msgspec encodes for ``x``, with vehicles as :func:`vehicle_to_wire` maps."""
    if isinstance(x, Struct):
        cls = type(x)
        cfg = cls.__struct_config__
        out: dict[str, Any] = {} if cfg.tag is None else {cfg.tag_field: cfg.tag}
        skip = dict(_layout(cls).defaults)
        for name in cls.__struct_fields__:
            v = getattr(x, name)
            d = skip.get(name, _NOTHING)
            if d is _NOTHING or not (v is d or (type(v) is type(d) and v == d)):
                out[name] = _plain(v)
        return out
    if isinstance(x, Vehicle):
        return vehicle_to_wire(x)
    if isinstance(x, (tuple, list)):
        return [_plain(y) for y in x]
    if isinstance(x, dict):
        return {k: _plain(y) for k, y in x.items()}
    return x


def _construct(cls: type[S], fields: dict[str, Any]) -> S:
    """A struct built from keyword values, validated by a msgspec round trip:
    numpy values and lists become floats and tuples, and every check of
    decoding applies, with the same errors."""
    lay = _layout(cls)
    if lay.plain:
        fields = {k: _plain(v) for k, v in fields.items()}
    if issubclass(cls, Message):
        fields["schema"] = cls.SCHEMA
    try:
        data = _CANON_ENC.encode(fields)
    except (TypeError, OverflowError) as exc:
        raise WireError(f"{_prefix(cls) or cls.__name__}: {exc}") from None
    try:
        return _struct_decoder(cls).decode(data)
    except msgspec.ValidationError as exc:
        raise _wire_error(cls, exc, data, msgspec.msgpack.decode) from None


def replace(struct: S, /, **changes: Any) -> S:
    """A copy of a message or struct with ``changes``, validated like a construction.

    Not :func:`msgspec.structs.replace`, which skips the decoder's checks (ranges,
    lengths, patterns) and the canonicalisation of numpy values and lists: a copy
    that exists is valid, like every other struct.

    Raises
    ------
    WireError naming the field, as for a construction.
    """
    cls = type(struct)
    fields = {f: getattr(struct, f) for f in cls.__struct_fields__}  # type: ignore[attr-defined]
    fields.update(changes)
    return cls(**fields)


# ---------------------------------------------------------------------------
# Errors: msgspec's reasons in the words of this protocol, naming the field path
# ---------------------------------------------------------------------------

_KINDS = {
    "float": "a number",
    "int": "an integer",
    "str": "a string",
    "bool": "a boolean",
    "array": "an array",
    "object": "a map",
    "null": "nil",
    "None": "nil",
}
_GOT_NAMES = {"object": "map", "None": "nil", "null": "nil"}
_PATTERNS = {
    _ID_RE: "an id (1-64 characters of A-Z a-z 0-9 _ -)",
    _TOKEN_RE: "a lower-case word ([a-z][a-z0-9_]{0,31})",
}
_SEG = re.compile(r"\.([^.\[]+)|\[(\d+|\.\.\.)\]")
_BOUND = re.compile(r"Expected `(?:float|int)` (>=|<=|>|<) (\S+)")
_LENGTH = re.compile(r"Expected `(array|object|str)` of length (>=|<=)? ?(\d+)(?:, got (\d+))?")
_GOT = re.compile(r"Expected `([^`]+)`, got `([^`]+)`")


def _prefix(cls: type) -> str:
    return getattr(cls, "TYPE", "")


def _segments(path: str) -> list[str | int]:
    return [
        m[1] if m[1] is not None else (int(m[2]) if m[2] != "..." else -1)
        for m in _SEG.finditer(path)
    ]


def _value_at(data: Any, loads: Callable[[Any], Any], segs: list[str | int]) -> Any:
    """The raw value at a path of the payload (only on the error path), or _NOTHING."""
    if data is None:
        return _NOTHING
    try:
        v = loads(data)
        for s in segs:
            v = v[s] if s != -1 else _NOTHING
            if v is _NOTHING:
                break
        return v
    except Exception:
        return _NOTHING


def _type_at(cls: type, segs: list[str | int]) -> Any:
    """msgspec's type info at a path (for the choices of an enumeration), or None."""
    try:
        t: Any = msgspec.inspect.type_info(cls)
        for s in segs:
            if isinstance(t, msgspec.inspect.UnionType):
                t = next(a for a in t.types if not isinstance(a, msgspec.inspect.NoneType))
            if isinstance(t, msgspec.inspect.DictType):
                t = t.value_type
            elif isinstance(s, str):
                t = next(f.type for f in t.fields if f.encode_name == s)
            elif isinstance(t, msgspec.inspect.TupleType):
                t = t.item_types[s]
            else:
                t = t.item_type
        if isinstance(t, msgspec.inspect.UnionType):
            t = next(a for a in t.types if not isinstance(a, msgspec.inspect.NoneType))
        return t
    except Exception:
        return None


def _bounds(value: Any, cls: type, segs: list[str | int], op: str, bound: str) -> str:
    if isinstance(value, float) and not math.isfinite(value):
        return f"{value} is not finite"
    t = _type_at(cls, segs)
    if value is _NOTHING or t is None:
        return f"value is not {op} {bound}"
    if t.gt is not None and value <= t.gt:
        return f"{value} is not > {t.gt}"
    lo = t.ge if t.ge is not None else t.gt
    hi = t.le if t.le is not None else t.lt
    lo = -math.inf if lo is None or lo == -_FMAX else lo
    hi = math.inf if hi is None or hi == _FMAX else hi
    return f"{value} is outside [{lo}, {hi}]"


def _reason(what: str, value: Any, cls: type, segs: list[str | int]) -> str:
    m = _BOUND.fullmatch(what)
    if m:
        return _bounds(value, cls, segs, m[1], m[2])
    m = _LENGTH.fullmatch(what)
    if m:
        kind = {"str": "characters", "object": "entries"}.get(m[1], "items")
        got = m[4] if m[4] is not None else (len(value) if value is not _NOTHING else "?")
        if m[1] == "str" and m[2] == "<=":
            return f"string of {got} characters exceeds {m[3]}"
        t = _type_at(cls, segs)
        if m[2] and getattr(t, "max_length", None) is not None:
            return f"expected {t.min_length or 0} to {t.max_length} {kind}, got {got}"
        return f"expected {m[2] + ' ' if m[2] else ''}{m[3]} {kind}, got {got}"
    if what.startswith("Expected `str` matching regex "):
        regex = what[len("Expected `str` matching regex ") :].strip("'").replace("\\\\", "\\")
        return f"{value!r} is not {_PATTERNS.get(regex, 'matching ' + regex)}"
    m = _GOT.fullmatch(what)
    if m:
        kinds = m[1].split(" | ")
        if len(kinds) > 1 and "null" in kinds:  # optional: "absent" goes without saying
            kinds.remove("null")
        want = " or ".join(_KINDS.get(k, k) for k in kinds)
        return f"expected {want}, got {_GOT_NAMES.get(m[2], m[2])}"
    if what.startswith("Invalid enum value "):
        t = _type_at(cls, segs)
        values = getattr(t, "values", None)
        choices = f" one of {', '.join(map(str, values))}" if values else " an allowed value"
        return f"{what[len('Invalid enum value ') :]} is not{choices}"
    for start, say in (
        ("Object missing required field ", "missing field"),
        ("Object contains unknown field ", "unknown field"),
    ):
        if what.startswith(start):
            return f"{say} '{what[len(start) :].strip('`')}'"
    return what


def _short(v: object) -> str:
    r = repr(v)
    return r if len(r) <= 80 else r[:77] + "..."


def _flat_scalar(v: object) -> bool:
    if isinstance(v, float):
        return math.isfinite(v)
    return v is None or isinstance(v, (bool, int, str))


def _name_key(path: str, data: Any, loads: Callable[[Any], Any], cls: type) -> str:
    """``detail[...]`` -> ``detail.<key>``: the first key whose value is not a scalar
    or a flat list of scalars, or not a number in a map of numbers (msgspec does
    not say which key it was)."""
    head, _, tail = path.partition("[...]")
    d = _value_at(data, loads, _segments(head))
    t = _type_at(cls, _segments(head))
    numbers = isinstance(getattr(t, "value_type", None), msgspec.inspect.FloatType)
    if isinstance(d, dict):
        for k, v in d.items():
            if numbers:
                ok = type(v) in (int, float) and math.isfinite(v)
            else:
                ok = _flat_scalar(v) or (isinstance(v, (list, tuple)) and all(map(_flat_scalar, v)))
            if not ok:
                return f"{head}.{k}{tail}"
    return path


def _wire_error(
    cls: type,
    exc: msgspec.ValidationError,
    data: Any,
    loads: Callable[[Any], Any],
    prefix: str | None = None,
) -> WireError:
    """A :class:`WireError` naming ``<type>.<field path>`` and the reason of ``exc``."""
    text = str(exc)
    what, sep, where = text.rpartition(" - at `")
    if not sep:
        what, where = text, "$`"
    key = where.startswith("key` in `")
    path = where.removeprefix("key` in `").rstrip("`")[1:]  # "$.a[0].b" -> ".a[0].b"
    if what.startswith("\x1f"):  # a field's own check in __post_init__
        path, what = f"{path}.{what[1:].split(': ', 1)[0]}", what[1:].split(": ", 1)[1]
    prefix = _prefix(cls) if prefix is None else prefix
    if "[...]" in path:  # a map's value: name its key
        path = _name_key(path, data, loads, cls)
    segs = _segments(path)
    name = (prefix + path) if prefix else path.lstrip(".")
    if key:
        reason = f"map key: {_reason(what, _NOTHING, cls, segs)}"
    else:
        reason = _reason(what, _value_at(data, loads, segs), cls, segs)
    return WireError(f"{name}: {reason}" if name else reason)


# ---------------------------------------------------------------------------
# Vehicles on the wire
# ---------------------------------------------------------------------------


class VehicleMap(Struct, kw_only=True):
    """A :class:`~cobot.vehicle.Vehicle` as columns: one array per rotor or port
    attribute (one row per rotor or port) rather than a list of maps, about half the bytes."""

    name: ShortText
    mass_kg: Positive
    com_m: Vec3
    inertia_kg_m2: tuple[Vec3, Vec3, Vec3]
    rotor_position_m: rows(Vec3, MAX_ROTORS)
    rotor_axis: rows(Vec3, MAX_ROTORS)
    rotor_spin: rows(integer(-1, 1), MAX_ROTORS)
    rotor_k1_n: rows(Positive, MAX_ROTORS)
    rotor_k2_nm: rows(NonNeg, MAX_ROTORS)
    port_name: Annotated[
        tuple[Annotated[str, Meta(max_length=64)], ...], Meta(max_length=16), _UNIQUE
    ]
    port_position_m: rows(Vec3, 16)
    port_axis: rows(Vec3, 16)
    radius_m: Positive
    height_m: Positive
    screen_axis: Vec3
    camera_axis: Vec3
    extra: Annotated[
        dict[Annotated[str, Meta(min_length=1, max_length=64)], Finite],
        Meta(max_length=MAX_MAP_LEN),
    ] = {}

    def validate(self) -> None:
        n = len(self.rotor_position_m)
        for k in ("rotor_axis", "rotor_spin", "rotor_k1_n", "rotor_k2_nm"):
            if len(getattr(self, k)) != n:
                raise _field_error(k, f"{len(getattr(self, k))} entries but {n} rotor positions")
        n_ports = len(self.port_name)
        for k in ("port_position_m", "port_axis"):
            if len(getattr(self, k)) != n_ports:
                raise _field_error(k, f"{len(getattr(self, k))} entries but {n_ports} port names")
        _vehicle_of(self)  # the vehicle's own checks (inertia, unit axes, spins)


def vehicle_to_wire(v: Vehicle) -> dict[str, Any]:
    """Compact msgpack-ready map of a :class:`cobot.vehicle.Vehicle` (a :class:`VehicleMap`)."""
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


def _vehicle_of(f: VehicleMap) -> Vehicle:
    try:
        mass = MassProperties(f.mass_kg, f.com_m, f.inertia_kg_m2)
        rotors = tuple(
            Rotor(p, a, s, k1, k2)
            for p, a, s, k1, k2 in zip(
                f.rotor_position_m,
                f.rotor_axis,
                f.rotor_spin,
                f.rotor_k1_n,
                f.rotor_k2_nm,
                strict=True,
            )
        )
        ports = tuple(
            Port(nm, p, a)
            for nm, p, a in zip(f.port_name, f.port_position_m, f.port_axis, strict=True)
        )
        return Vehicle(
            f.name,
            mass,
            rotors,
            ports,
            f.radius_m,
            f.height_m,
            f.screen_axis,
            f.camera_axis,
            {k: float(x) for k, x in f.extra.items()},
        )
    except (ValueError, TypeError) as exc:
        raise WireError(str(exc)) from None


def vehicle_from_wire(d: object, name: str = "vehicle") -> Vehicle:
    """The :class:`~cobot.vehicle.Vehicle` of a map made by :func:`vehicle_to_wire`.

    Raises
    ------
    WireError
        Naming the field when the map is malformed or describes no valid vehicle.
    """
    try:
        vm = msgspec.convert(d, VehicleMap)
    except msgspec.ValidationError as exc:
        raise _wire_error(VehicleMap, exc, d, lambda x: x, name) from None
    return _vehicle_of(vm)


#: A vehicle field's type: a :class:`VehicleMap` on the wire, a Vehicle in Python.
VehicleField = Annotated[VehicleMap, _AS_VEHICLE]


class Message(Struct, tag_field="type", kw_only=True):
    """Base of the top-level message types: ``type`` (the tag) and ``schema`` on the wire.

    ``schema`` is set to the class's :attr:`SCHEMA` on construction; a decoded
    message must carry it.
    """

    TYPE: ClassVar[str] = ""
    SCHEMA: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = DEFAULT_MAX_MESSAGE_BYTES

    schema: Literal[1] | None = None


#: type name -> message class
REGISTRY: dict[str, type[Message]] = {}

T = TypeVar("T", bound=Message)
S = TypeVar("S", bound=Struct)


def message(cls: type[T] | None = None, *, max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> Any:
    """Register a :class:`Message` subclass under its tag (its ``type`` on the wire).

    ``max_bytes`` (at most :data:`MAX_PAYLOAD_BYTES`) is the largest payload
    :func:`decode` accepts for this type: a flood of big payloads costs nothing::

        @message
        class DockStatus(Message, tag="dock_status"):
            dock_id: Id
            power_on: bool
            reserved_by: Id | None = None
    """
    if not 0 < max_bytes <= MAX_PAYLOAD_BYTES:
        raise ValueError(f"max_bytes must be in (0, {MAX_PAYLOAD_BYTES}], got {max_bytes}")

    def register(cls: type[T]) -> type[T]:
        if not (isinstance(cls, type) and issubclass(cls, Message)):
            raise TypeError(f"{cls!r} is not a Message subclass")
        tag = cls.__struct_config__.tag
        if type(tag) is not str or not TOKEN_PATTERN.fullmatch(tag):
            raise TypeError(f"{cls.__name__} needs a lower-case word as its tag, got {tag!r}")
        if tag in REGISTRY and REGISTRY[tag] is not cls:
            raise ValueError(f"message type {tag!r} is already {REGISTRY[tag]}")
        cls.TYPE = tag
        cls.MAX_BYTES = max_bytes
        REGISTRY[tag] = cls
        _ANY.clear()
        _FAST.pop(tag, None)
        return cls

    return register if cls is None else register(cls)


# ---------------------------------------------------------------------------
# Encoding and decoding
# ---------------------------------------------------------------------------


def encode(msg: Message) -> bytes:
    """The msgpack bytes of a message."""
    cls = type(msg)
    if not cls.TYPE if isinstance(msg, Message) else True:
        raise TypeError(f"encode expects a registered Message, got {cls.__name__}")
    if (_LAYOUTS.get(cls) or _layout(cls)).plain:
        return _ENC.encode(_plain(msg))
    return _ENC.encode(msg)


def encode_trusted(cls: type[Message], fields: dict[str, Any]) -> bytes:
    """The msgpack bytes of a ``cls`` message with ``fields``, without building (and
    so without validating) the message: for a producer whose values are valid by
    construction, in a per-tick hot path (the simulator's ``Sensors``, one per
    robot and tick). Values are floats, ints, strings, tuples, structs and maps
    of a struct's fields; a None is left out, as :func:`encode` does. What comes
    out decodes to ``cls(**fields)`` (tests/test_wire.py); receivers validate it
    as any message."""
    if not getattr(cls, "TYPE", ""):
        raise TypeError(f"encode_trusted expects a registered Message, got {cls.__name__}")
    out: dict[str, Any] = {"type": cls.TYPE, "schema": cls.SCHEMA}
    for k, v in fields.items():
        if v is not None:
            out[k] = _plain(v) if isinstance(v, Struct) else v
    return _ENC.encode(out)


_JSON_ENC = msgspec.json.Encoder()


def encode_json(msg: Message) -> bytes:
    """The JSON bytes of a message (the same fields as msgpack; what JSON clients get)."""
    cls = type(msg)
    if not cls.TYPE if isinstance(msg, Message) else True:
        raise TypeError(f"encode_json expects a registered Message, got {cls.__name__}")
    if _layout(cls).plain:
        return _JSON_ENC.encode(_plain(msg))
    return _JSON_ENC.encode(msg)


class _Other(Message, tag="\x00", kw_only=True):
    """Never sent: makes the decoders' ``type`` field required (a union needs its tag)."""


_DECODERS: dict[tuple[type, bool], Any] = {}
_ANY: dict[bool, Any] = {}


def _decoder_for(cls: type[Message], json: bool) -> Any:
    dec = _DECODERS.get((cls, json))
    if dec is None:
        mod = msgspec.json if json else msgspec.msgpack
        dec = _DECODERS[(cls, json)] = mod.Decoder(cls | _Other)
    return dec


def _as_bytes(payload: object) -> bytes | bytearray | memoryview:
    if isinstance(payload, (bytes, bytearray, memoryview)):
        return payload
    raise WireError(
        f"payload: expected bytes, got {'nil' if payload is None else type(payload).__name__}"
    )


def _run(dec: Any, data: Any, cls: type, json: bool) -> Any:
    """Decode with msgspec's decoder; every failure as a WireError."""
    try:
        return dec.decode(data)
    except msgspec.ValidationError as exc:
        loads = _json_loads if json else _msgpack_loads
        text = str(exc)
        if text.endswith("- at `$.type`") or text.startswith(
            "Object missing required field `type`"
        ):
            got = _value_at(bytes(data), loads, ["type"])
            got = None if got is _NOTHING else got
            if cls is Message:
                raise WireError(f"unknown message type {_short(got)}") from None
            raise WireError(f"expected a {cls.TYPE} message, got type {_short(got)}") from None
        if text.endswith("- at `$.schema`"):
            got = _value_at(bytes(data), loads, ["schema"])
            raise WireError(
                f"{_type_name(data, loads, cls)}: unknown schema version {got!r} (supported: 1)"
            ) from None
        if text.startswith("Expected `object`, got") and " - at " not in text:
            raise WireError(
                f"payload: expected a map, got {text.split('got `')[1].rstrip('`')}"
            ) from None
        real = REGISTRY.get(_type_name(data, loads, cls), cls)
        raise _wire_error(real, exc, bytes(data), loads) from None
    except msgspec.DecodeError as exc:
        raise WireError(f"payload is not valid {'JSON' if json else 'msgpack'}: {exc}") from None


def _type_name(data: Any, loads: Callable[[bytes], Any], cls: type) -> str:
    if cls is not Message:
        return cls.TYPE  # type: ignore[attr-defined]
    got = _value_at(bytes(data), loads, ["type"])
    return got if type(got) is str else ""


def _msgpack_loads(data: bytes) -> Any:
    return msgpack.unpackb(data, raw=False, strict_map_key=False, max_bin_len=0, max_ext_len=0)


def _json_loads(data: bytes) -> Any:
    return msgspec.json.decode(data)


def _checked(msg: Any, cls: type, size: int) -> Any:
    """The decoded ``msg`` if it is a ``cls`` (any registered type for Message)
    with a schema version, within its type's size limit."""
    t = type(msg)
    if t is _Other or (cls is not Message and t is not cls):
        raise WireError(f"expected a {cls.TYPE} message, got type {msg.TYPE!r}")
    if msg.schema is None:
        raise WireError(f"{t.TYPE}: unknown schema version None (supported: {t.SCHEMA})")
    if size > t.MAX_BYTES:
        raise WireError(f"payload of {size} bytes exceeds {t.MAX_BYTES} (the limit for {t.TYPE})")
    return msg


def _kind(kind: object) -> type[Message]:
    cls = REGISTRY.get(kind) if isinstance(kind, str) else kind
    if not (isinstance(cls, type) and issubclass(cls, Message) and cls.TYPE):
        raise TypeError(f"decode: unknown message kind {kind!r}")
    return cls


def _decode_slow(cls: type[T], payload: object, json: bool) -> T:
    data = _as_bytes(payload)
    if len(data) > cls.MAX_BYTES:
        raise WireError(
            f"payload of {len(data)} bytes exceeds {cls.MAX_BYTES} (the limit for {cls.TYPE})"
        )
    return _checked(_run(_decoder_for(cls, json), data, cls, json), cls, len(data))


def decode(kind: type[T] | str, payload: object, *, json: bool = False) -> T:
    """Decode and validate a message of the expected kind.

    Parameters
    ----------
    kind : message class (or its type name) the payload must hold.
    payload : msgpack bytes (bytes, bytearray or memoryview); JSON text with ``json``.

    Raises
    ------
    WireError
        For anything malformed, out of range, of another type or of an unknown
        schema version; the text names the field and the reason.
    """
    if json:
        return _decode_slow(_kind(kind), payload, True)
    return (_FAST.get(kind) or decoder(_kind(kind)))(payload)


def decode_any(payload: object, *, json: bool = False) -> Message:
    """Decode a message of whatever registered type its ``type`` field names."""
    data = _as_bytes(payload)
    if len(data) > MAX_PAYLOAD_BYTES:
        raise WireError(f"payload of {len(data)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    dec = _ANY.get(json)
    if dec is None:
        mod = msgspec.json if json else msgspec.msgpack
        dec = _ANY[json] = mod.Decoder(Union[tuple(REGISTRY.values()) + (_Other,)])  # noqa: UP007
    return _checked(_run(dec, data, Message, json), Message, len(data))


_FAST: dict[object, Callable[[object], Any]] = {}


def decoder(kind: type[T]) -> Callable[[object], T]:
    """``payload -> message`` for one kind (what :func:`cobot.net.guarded` takes).

    Hot path: msgspec's decoder and the size limit; anything unusual (an error,
    another payload type) goes the slow way, which names the reason.
    """
    fast = _FAST.get(kind)
    if fast is not None:
        return fast
    cls = _kind(kind)
    dec = _decoder_for(cls, False).decode
    max_bytes = cls.MAX_BYTES

    def _decode(payload: object) -> T:
        if type(payload) is bytes and len(payload) <= max_bytes:
            try:
                msg = dec(payload)
            except Exception:
                msg = None
            if msg.__class__ is cls and msg.schema is not None:  # type: ignore[union-attr]
                return msg  # type: ignore[return-value]
        return _decode_slow(cls, payload, False)

    _decode.__name__ = f"decode_{cls.TYPE}"
    _FAST[cls] = _FAST[cls.TYPE] = _decode
    return _decode


def _tidy(node: Any) -> Any:
    """Drop the float bounds that only say "finite" (every JSON number is)."""
    if isinstance(node, dict):
        out = {k: _tidy(v) for k, v in node.items()}
        for k in ("minimum", "maximum"):
            if out.get(k) in (-_FMAX, _FMAX):
                del out[k]
        return out
    if isinstance(node, list):
        return [_tidy(v) for v in node]
    return node


def json_schema() -> dict[str, Any]:
    """The JSON Schema of every registered message (draft 2020-12, one ``$defs`` table).

    JSON clients send and receive exactly these objects (``type`` and ``schema``
    included); msgpack carries the same maps.
    """
    kinds = [REGISTRY[k] for k in sorted(REGISTRY)]
    (refs,), defs = msgspec.json.schema_components([Union[tuple(kinds)]])  # noqa: UP007
    defs = _tidy(defs)
    for cls in kinds:  # the schema version is required on the wire
        d = defs[cls.__name__]
        d["properties"]["schema"] = {"const": cls.SCHEMA}
        d["required"] = sorted({*d.get("required", ()), "schema"})
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "Space CoBot fleet wire messages",
        "description": "Every message type on the wire, told apart by its `type` field "
        "(see docs/ARCHITECTURE.md). MessagePack between the project's processes; JSON "
        "for queries sent as JSON. Also checked, beyond this schema: quaternions "
        f"(`quat_wxyz` fields) have unit norm within {QUAT_NORM_TOL}; lists of ids hold "
        "no id twice; per-message rules across fields (the message descriptions).",
        **refs,
        "$defs": defs,
    }


# ---------------------------------------------------------------------------
# The messages
# ---------------------------------------------------------------------------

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
    "bearing_limit",  # the planar table: a robot's rotors lift it off or tip it
)
HEALTH = ("ok", "degraded", "fault")
#: What a body is; docks are held fixed in the module.
MEMBER_KINDS = ("robot", "payload", "dock")
STACK_ROLES = ("none", "leader", "member")
WORLD_OPS = (
    "spawn_robot",
    "spawn_payload",
    "spawn_dock",
    "remove",
    "describe",
    "uncouple",
    "arm",
)
BODY_KINDS = ("robot", "payload", "dock", "crew")
TASK_OPS = ("goto", "hold", "cancel", "bid", "assign", "dock", "undock", "arm")
#: Dock station states (see :class:`DockStatus`).
DOCK_STATES = ("free", "reserved", "occupied", "charging")
DOCK_OPS = ("reserve", "release", "power", "status")
#: ``none``: no goal; ``active``: moving to it; ``reached``: inside its tolerance
#: (and it keeps holding there); ``failed``: given up, ``faults`` says why.
GOAL_STATES = ("none", "active", "reached", "failed")


ClockMode = Literal[CLOCK_MODES]
EventKind = Literal[EVENT_KINDS]
Health = Literal[HEALTH]
MemberKind = Literal[MEMBER_KINDS]
StackRole = Literal[STACK_ROLES]
WorldOp = Literal[WORLD_OPS]
BodyKind = Literal[BODY_KINDS]
TaskOp = Literal[TASK_OPS]
DockState = Literal[DOCK_STATES]
DockOp = Literal[DOCK_OPS]
GoalState = Literal[GOAL_STATES]
#: What holds a robot up (:class:`Blocked`).
BLOCKED_KINDS = ("robot", "obstacle", "wall", "dock_approach", "unknown")
BlockedKind = Literal[BLOCKED_KINDS]

# Field types of the messages below (arrays hold tuples; limits from the top of the module).
Commands = rows(Finite, MAX_ROTORS, 1)
RotorIndices = rows(integer(0, MAX_ROTORS - 1), MAX_ROTORS)
ActuationRank = integer(0, 6)
LostWrench = rows(tuple[Finite, Finite, Finite, Finite, Finite, Finite], 6)
Texts = rows(Text, MAX_MAP_LEN)
PortIds = ids(8)
MemberIds = ids(MAX_STACK_MEMBERS)
StackMembers = ids(MAX_STACK_MEMBERS, 1)
BodyIds = ids(MAX_BODIES)
MemberKinds = rows(MemberKind, MAX_STACK_MEMBERS)
MemberVec3s = rows(Vec3, MAX_STACK_MEMBERS)
MemberQuats = rows(Quat, MAX_STACK_MEMBERS)
BodyVec3s = rows(Vec3, MAX_BODIES)
BodyQuats = rows(Quat, MAX_BODIES)
RoutePoints = rows(Vec3, MAX_ROUTE_LEGS)
LegColumn = rows(NonNeg, MAX_ROUTE_LEGS)
Priority = integer(-1000, 1000)
Depth = integer(1, MAX_STACK_MEMBERS)
Retries = integer(0, 20)
AttitudeError = number(0.0, math.pi + 1e-9)
#: An id, or empty (a wall has no body).
OptionalId = Annotated[str, Meta(max_length=64, pattern=f"^({ID_PATTERN.pattern})?(?!\\n)$")]


@message
class Clock(Message, tag="clock", kw_only=True):
    """``<root>/sim/clock``: the simulator's tick. In lockstep mode the sim waits
    for every live robot's :class:`Motors` of this tick before stepping."""

    tick: Tick
    time_s: NonNeg
    mode: ClockMode
    dt_s: Positive | None = None  # physics step per tick


class CouplingLink(Struct, kw_only=True):
    """One coupled pair of ports: ``body_a``'s ``port_a`` to ``body_b``'s ``port_b``."""

    body_a: Id
    port_a: Id
    body_b: Id
    port_b: Id


class Coupling(Struct, kw_only=True):
    """Which stack a robot is part of, and where each member sits in it.

    ``members`` are sorted by id; ``member_kinds[i]`` is ``robot``, ``payload`` or
    ``dock``; ``member_position_m[i]``, ``member_quat_wxyz[i]``: the pose of member
    ``i``'s body frame in the body frame of ``members[0]`` (the sim's welds hold
    it fixed); ``links``: the coupled port pairs (a tree over the members).
    """

    stack_id: Id
    members: StackMembers
    member_kinds: MemberKinds = ()
    member_position_m: MemberVec3s
    member_quat_wxyz: MemberQuats
    links: Annotated[tuple[CouplingLink, ...], Meta(max_length=MAX_STACK_MEMBERS)] = ()

    def validate(self) -> None:
        n = len(self.members)
        if len(self.member_position_m) != n or len(self.member_quat_wxyz) != n:
            raise WireError(
                f"{n} members but {len(self.member_position_m)} positions and "
                f"{len(self.member_quat_wxyz)} quaternions"
            )
        if self.member_kinds and len(self.member_kinds) != n:
            raise WireError(f"{n} members but {len(self.member_kinds)} member_kinds")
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


class Obstacle(Struct, kw_only=True):
    """A body the robot senses near it that is not a robot on the wire (a crew
    member): its centre's world position and velocity and the radius of the sphere
    that holds it, at the tick of the :class:`Sensors` that carries it."""

    body_id: Id
    position_m: Vec3
    velocity_m_s: Vec3
    radius_m: Positive


class Neighbour(Struct, kw_only=True):
    """Another robot the robot senses near it (a depth camera's stand-in): its
    body frame's origin in the world, its velocity and the radius of the sphere
    around that origin that holds its envelope, at the tick of the
    :class:`Sensors` that carries it (ground truth)."""

    robot_id: Id
    position_m: Vec3
    velocity_m_s: Vec3
    radius_m: Positive


@message
class Sensors(Message, tag="sensors", kw_only=True):
    """``<root>/robot/<id>/sensors``: what the robot measures at ``tick`` (noisy).

    World-frame position and velocity, body-to-world quaternion, body-frame
    angular velocity (see :mod:`cobot.conventions`). ``obstacles``: the crew
    members within the sensing range (a proximity sensor's stand-in), nearest
    first, at most :data:`MAX_OBSTACLES`; None (left out on the wire) when none is
    in range, so a message from before the field decodes as "none" and a receiver
    from before it still reads the messages of a robot with nobody near.
    ``neighbours``: the other robots within the neighbour range, nearest first, at
    most :data:`MAX_NEIGHBOURS`, None when none is in range (the same rules): what
    the safety filter keeps clear of, so no agent needs another's state.
    """

    robot_id: Id
    tick: Tick
    time_s: NonNeg
    position_m: Vec3
    velocity_m_s: Vec3
    quat_wxyz: Quat
    omega_rad_s: Vec3
    battery_soc: Fraction | None = None
    # power into the battery from a dock (through a chain), W; None: not charging
    charge_power_w: NonNeg | None = None
    coupling: Coupling | None = None
    obstacles: Annotated[tuple[Obstacle, ...], Meta(max_length=MAX_OBSTACLES)] | None = None
    neighbours: Annotated[tuple[Neighbour, ...], Meta(max_length=MAX_NEIGHBOURS)] | None = None

    def validate(self) -> None:
        if self.coupling is not None and self.robot_id not in self.coupling.members:
            raise WireError(f"coupling.members does not include robot {self.robot_id!r}")
        seen: set[str] = set()
        for ob in self.obstacles or ():
            if ob.body_id == self.robot_id or ob.body_id in seen:
                raise WireError(f"obstacles: {ob.body_id!r} is the robot itself or repeated")
            seen.add(ob.body_id)
        seen.clear()
        for nb in self.neighbours or ():
            if nb.robot_id == self.robot_id or nb.robot_id in seen:
                raise WireError(f"neighbours: {nb.robot_id!r} is the robot itself or repeated")
            seen.add(nb.robot_id)


@message
class Motors(Message, tag="motors", kw_only=True):
    """``<root>/robot/<id>/motors``: rotor commands ``u_i`` for ``tick`` (the sim clips
    to ``|u| <= 1``)."""

    robot_id: Id
    tick: Tick
    commands: Commands
    # the robot's ports that are armed (latch when they meet an armed port) from this tick
    armed_ports: PortIds = ()


class Blocked(Struct, kw_only=True):
    """Why a robot makes no progress towards its goal (:attr:`Status.blocked`).

    ``kind``: what holds it up (:data:`BLOCKED_KINDS`); ``body_id``: that body
    (empty for a wall); ``distance_m``: how far it is; ``constraint``: the
    safety-filter row that binds (short text); ``since_s``: how long without progress.
    """

    kind: BlockedKind
    body_id: OptionalId = ""
    distance_m: NonNeg
    constraint: ShortText = ""
    since_s: NonNeg


@message
class Status(Message, tag="status", kw_only=True):
    """``<root>/robot/<id>/status``: what the agent is doing and how well.

    ``blocked``: set while the robot makes no progress (None, left out on the
    wire, otherwise; a receiver from before the field reads the others).
    """

    robot_id: Id
    time_s: NonNeg
    mode: Token  # e.g. idle, goto, hold, docking, charging, stacked, off
    tick: Tick | None = None
    task_id: Id | None = None
    goal_position_m: Vec3 | None = None
    goal_quat_wxyz: Quat | None = None
    position_error_m: NonNeg | None = None
    attitude_error_rad: AttitudeError | None = None
    saturation: Fraction | None = None  # max |u_i| before clipping, capped
    battery_soc: Fraction | None = None
    health: Health = "ok"
    faults: Texts = ()
    failed_rotors: RotorIndices = ()
    stack_role: StackRole = "none"
    stack_id: Id | None = None
    sensor_gap_s: NonNeg | None = None  # age of the last sensor message
    goal_state: GoalState = "none"
    goal_seq: Tick = 0  # counts goals accepted, so a director can tell them apart
    blocked: Blocked | None = None
    # rotor faults (issue 17): the rank of its working actuation (6: holonomic; None:
    # not known), the unit wrench directions [F; M] it can no longer push (body
    # frame, 6 - rank rows), and whether it asks the fleet for a rescue dock
    actuation_rank: ActuationRank | None = None
    lost_wrench: LostWrench = ()
    rescue: bool = False

    def validate(self) -> None:
        if self.actuation_rank is not None and len(self.lost_wrench) > 6 - self.actuation_rank:
            raise WireError(
                f"lost_wrench: {len(self.lost_wrench)} directions for rank {self.actuation_rank}"
            )
        if (self.stack_role == "none") != (self.stack_id is None):
            raise WireError(f"stack_role {self.stack_role!r} with stack_id {self.stack_id!r}")


@message
class RobotState(Message, tag="robot_state", kw_only=True):
    """``<root>/robot/<id>/state``: the robot's own estimate at ``tick``, for
    observers (published with the agent's periodic status; the neighbours' safety
    filters take other robots from :attr:`Sensors.neighbours`)."""

    robot_id: Id
    tick: Tick
    time_s: NonNeg
    position_m: Vec3
    velocity_m_s: Vec3
    radius_m: Positive
    stack_id: Id | None = None


@message
class Truth(Message, tag="truth", kw_only=True):
    """``<root>/sim/truth/<body>``: exact pose and twist of one body."""

    body_id: Id
    tick: Tick
    time_s: NonNeg
    position_m: Vec3
    quat_wxyz: Quat
    velocity_m_s: Vec3
    omega_rad_s: Vec3


@message(max_bytes=MAX_PAYLOAD_BYTES)
class TruthFrame(Message, tag="truth_frame", kw_only=True):
    """``<root>/sim/truth``: every body's :class:`Truth` at one tick, as columns
    (row ``i`` of each belongs to ``body_ids[i]``)."""

    tick: Tick
    time_s: NonNeg
    body_ids: BodyIds
    position_m: BodyVec3s
    quat_wxyz: BodyQuats
    velocity_m_s: BodyVec3s
    omega_rad_s: BodyVec3s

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


@message
class Event(Message, tag="event", kw_only=True):
    """``<root>/sim/events``: something happened to ``bodies`` (see :data:`EVENT_KINDS`).

    ``detail`` carries kind-specific facts, e.g. ``{"ports": ["top", "bottom"],
    "stack_id": "s1"}`` for ``coupled``.
    """

    kind: EventKind
    tick: Tick
    time_s: NonNeg
    bodies: BodyIds = ()
    detail: Detail = {}


class BodyInfo(Struct, kw_only=True):
    """One body of the world, as ``describe`` reports it."""

    body_id: Id
    kind: BodyKind
    position_m: Vec3
    quat_wxyz: Quat
    vehicle: VehicleField | None = None
    stack_id: Id | None = None
    # robots: battery state of charge; payloads: False when the mass is not declared
    battery_soc: Fraction | None = None
    mass_declared: bool = True
    armed_ports: PortIds = ()
    # the body's twist (world frame; omega in the body frame), None from an older sim
    velocity_m_s: Vec3 | None = None
    omega_rad_s: Vec3 | None = None


@message
class WorldRequest(Message, tag="world_request", kw_only=True):
    """Query on ``<root>/sim/world``.

    ``spawn_robot`` (a vehicle with rotors), ``spawn_payload`` (a vehicle without
    rotors), ``spawn_dock`` (a body without rotors held fixed in the module) need
    ``body_id``, ``vehicle`` and a pose; ``remove`` needs ``body_id``;
    ``describe`` lists every body (or only ``body_id``); ``uncouple`` separates
    ``body_id`` from ``other_id`` (from every body coupled to it when None),
    pushing the two apart at ``separation_m_s`` along the port axis; ``arm``
    arms (``armed``) or disarms the free ``ports`` of ``body_id``, a robot without
    an agent (a hulk's passive latches, for its recovery; a live robot arms its own).
    """

    op: WorldOp
    body_id: Id | None = None
    vehicle: VehicleField | None = None
    position_m: Vec3 = (0.0, 0.0, 0.0)
    quat_wxyz: Quat = (1.0, 0.0, 0.0, 0.0)
    velocity_m_s: Vec3 = (0.0, 0.0, 0.0)
    omega_rad_s: Vec3 = (0.0, 0.0, 0.0)
    other_id: Id | None = None  # uncouple: the other body
    separation_m_s: Fraction = 0.0  # uncouple: relative speed apart
    mass_declared: bool = True  # spawn_payload: controllers may know its mass
    requester: Id | None = None  # who asks (logged, named in events)
    ports: PortIds = ()  # arm: the ports (none: every free port)
    armed: bool = True  # arm: arm them (False: disarm)

    def validate(self) -> None:
        if self.op.startswith("spawn_") or self.op in ("remove", "uncouple", "arm"):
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


@message(max_bytes=MAX_PAYLOAD_BYTES)
class WorldReply(Message, tag="world_reply", kw_only=True):
    """Reply to a :class:`WorldRequest`; ``reason`` says why when not ``ok``."""

    ok: bool
    reason: Text = ""
    body_id: Id | None = None
    tick: Tick | None = None
    time_s: NonNeg | None = None
    bodies: Annotated[tuple[BodyInfo, ...], Meta(max_length=MAX_BODIES)] = ()
    module_min_m: Vec3 | None = None  # the module's interior box
    module_max_m: Vec3 | None = None
    control_period_s: Positive | None = None
    # the robots' sensor noise std: position m, velocity m/s, attitude deg, omega deg/s
    sensor_noise_std: tuple[Finite, Finite, Finite, Finite] | None = None
    links: Annotated[tuple[CouplingLink, ...], Meta(max_length=MAX_BODIES)] = ()  # coupling graph


class TaskSpec(Struct, kw_only=True):
    """A fleet task as robots bid on it and execute it.

    ``kind`` is open-ended (e.g. ``telepresence``: be at ``position_m`` facing
    ``quat_wxyz`` for ``duration_s``; ``transport``: take ``payload_id`` to
    ``destination_m``); ``detail`` carries anything else.
    """

    task_id: Id
    kind: Token
    position_m: Vec3 | None = None
    quat_wxyz: Quat | None = None
    payload_id: Id | None = None
    destination_m: Vec3 | None = None
    destination_quat_wxyz: Quat | None = None
    duration_s: NonNeg | None = None
    max_speed_m_s: Positive | None = None
    priority: Priority = 0
    detail: Detail = {}
    # The route the fleet planned for it (what a robot bids on): waypoints in order;
    # per leg (the leg that ends at route_m[i]) a speed cap (0: the robot's own), the
    # mass carried besides the robot's own, and the time spent at its end (docking,
    # confirming); then ``duration_s`` at the last waypoint.
    route_m: RoutePoints | None = None
    leg_max_speed_m_s: LegColumn | None = None
    leg_load_kg: LegColumn | None = None
    leg_hold_s: LegColumn | None = None
    # where the robot could charge once done (dock approach points): the nearest counts
    docks_m: MemberVec3s | None = None
    target_id: Id | None = None  # telepresence: the body to face

    def validate(self) -> None:
        n = 0 if self.route_m is None else len(self.route_m)
        for name in ("leg_max_speed_m_s", "leg_load_kg", "leg_hold_s"):
            col = getattr(self, name)
            if col is not None and len(col) != n:
                raise WireError(f"{name}: {len(col)} legs but {n} route_m waypoints")


@message
class TaskRequest(Message, tag="task_request", kw_only=True):
    """Query on ``<root>/robot/<id>/task``.

    ``goto`` needs ``position_m`` and ``quat_wxyz``; ``hold`` keeps the current
    pose; ``cancel`` drops ``task_id`` (or whatever is running); ``bid`` asks
    what ``task`` would cost this robot; ``assign`` hands it ``task``.
    """

    op: TaskOp
    task_id: Id | None = None
    position_m: Vec3 | None = None
    quat_wxyz: Quat | None = None
    max_speed_m_s: Positive | None = None
    task: TaskSpec | None = None
    # goto only: when the goal counts as reached, and route scripting
    tolerance_m: Positive | None = None
    tolerance_rad: Positive | None = None
    hold_s: NonNeg | None = None  # inside tolerance this long
    not_before_s: NonNeg | None = None  # sim time it may start
    queue: bool = False  # append after the current goals instead of replacing
    # dock / undock / arm: the target body's port, this robot's port
    target_id: Id | None = None
    target_port: Id | None = None
    port: Id | None = None
    armed: bool | None = None  # arm: True arms ``port``, False disarms it
    standoff_m: Positive | None = None  # dock: approach point
    approach_speed_m_s: Positive | None = None  # dock: last leg
    retries: Retries | None = None  # dock: attempts after the first
    separation_m_s: Fraction | None = None  # undock: push apart
    # dock, for a stack's leader: the member whose ``port`` docks (default: itself)
    port_of: Id | None = None

    def validate(self) -> None:
        if self.op == "goto" and (self.position_m is None or self.quat_wxyz is None):
            raise WireError("op goto needs position_m and quat_wxyz")
        if self.op == "dock" and self.target_id is None:
            raise WireError("op dock needs target_id")
        if self.op == "arm" and (self.port is None or self.armed is None):
            raise WireError("op arm needs port and armed")
        if self.op in ("bid", "assign") and self.task is None:
            raise WireError(f"op {self.op} needs a task")


@message
class TaskReply(Message, tag="task_reply", kw_only=True):
    """Reply to a :class:`TaskRequest`; for a bid, ``cost`` (lower wins) and ``eta_s``."""

    ok: bool
    reason: Text = ""
    robot_id: Id | None = None
    task_id: Id | None = None
    cost: NonNeg | None = None
    eta_s: NonNeg | None = None
    detail: Detail = {}


class MemberCommands(Struct, kw_only=True):
    robot_id: Id
    commands: Commands


class StackGoal(Struct, kw_only=True):
    """A stack's goal, in the world, for the pose of the body frame of ``frame_id``
    (the leader that planned it; a successor re-expresses it for its own frame)."""

    frame_id: Id
    position_m: Vec3
    quat_wxyz: Quat
    tolerance_m: Positive
    tolerance_rad: Positive
    hold_s: NonNeg
    max_speed_m_s: Positive | None = None
    task_id: Id | None = None


@message
class StackAllocation(Message, tag="stack_allocation", kw_only=True):
    """``<root>/stack/<stack>/allocation``: the leader's share of rotor commands
    for every member at ``tick``."""

    stack_id: Id
    tick: Tick
    leader: Id
    members: Annotated[tuple[MemberCommands, ...], Meta(max_length=MAX_STACK_MEMBERS)] = ()
    # robots the leader left out (no liveliness): their rotors are not used
    dropped: MemberIds = ()
    # the current goal then the queued ones, so a successor carries on with them
    goals: Annotated[tuple[StackGoal, ...], Meta(max_length=64)] = ()
    goal_seq: Tick = 0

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


class ChargeShare(Struct, kw_only=True):
    """One robot charging through a dock: ``depth`` links from the dock (1: coupled
    to the dock itself), the power reaching its battery, its state of charge."""

    robot_id: Id
    depth: Depth
    power_w: NonNeg
    battery_soc: Fraction


@message
class DockFlow(Message, tag="dock_flow", kw_only=True):
    """``<root>/dock/<id>/flow``, sim -> dock station: what flows out of the dock.

    ``supplied_w`` leaves the dock; ``shares`` reach the batteries, ``consumed_w``
    powers the docked robots themselves (avionics, rotors), ``loss_w`` is lost in
    the links: ``supplied = stored + consumed + lost``. Energies are totals since the
    sim started.
    """

    dock_id: Id
    tick: Tick
    time_s: NonNeg
    power_on: bool
    occupants: MemberIds = ()  # bodies coupled in its chain
    supplied_w: NonNeg
    loss_w: NonNeg
    consumed_w: NonNeg = 0.0  # the docked robots' own use, paid by the dock
    shares: Annotated[tuple[ChargeShare, ...], Meta(max_length=MAX_STACK_MEMBERS)] = ()
    energy_supplied_j: NonNeg
    energy_stored_j: NonNeg
    energy_lost_j: NonNeg
    energy_consumed_j: NonNeg = 0.0


@message
class DockStatus(Message, tag="dock_status", kw_only=True):
    """``<root>/dock/<id>/status``: a dock station's state, port and power."""

    dock_id: Id
    time_s: NonNeg  # sim time of the last clock seen
    state: DockState
    power_on: bool
    rated_power_w: NonNeg
    link_efficiency: Fraction
    port_position_m: Vec3  # world frame
    port_axis: Vec3  # outward unit axis, world frame
    reserved_by: Id | None = None
    reservation_expires_s: NonNeg | None = None  # sim time
    occupants: MemberIds = ()
    power_w: NonNeg = 0.0  # leaving the dock now
    loss_w: NonNeg = 0.0
    shares: Annotated[tuple[ChargeShare, ...], Meta(max_length=MAX_STACK_MEMBERS)] = ()
    energy_supplied_j: NonNeg = 0.0
    energy_stored_j: NonNeg = 0.0
    energy_lost_j: NonNeg = 0.0
    energy_consumed_j: NonNeg = 0.0


@message
class DockRequest(Message, tag="dock_request", kw_only=True):
    """Query on ``dock/<id>/reserve`` (op ``reserve``), ``release``, ``power``
    (``power_on``) or ``status``.

    A reservation holds for ``duration_s`` of sim time (default: the station's)
    and is renewed by reserving again with the same ``owner``.
    """

    op: DockOp
    owner: Id | None = None
    duration_s: Positive | None = None
    power_on: bool | None = None

    def validate(self) -> None:
        if self.op in ("reserve", "release") and self.owner is None:
            raise WireError(f"op {self.op} needs owner")
        if self.op == "power" and self.power_on is None:
            raise WireError("op power needs power_on")


@message
class DockReply(Message, tag="dock_reply", kw_only=True):
    """Reply to a :class:`DockRequest`: ``ok`` or the ``reason``, and the status after it."""

    ok: bool
    reason: Text = ""
    status: DockStatus | None = None


# ---------------------------------------------------------------------------
# Fleet manager (fleet/tasks/..., fleet/robots, fleet/events)
# ---------------------------------------------------------------------------

#: What a fleet task can be. The wire carries any lower-case word as the kind so
#: that :func:`fleet.tasks.validate` can name an unknown one with the others.
FLEET_TASK_KINDS = ("telepresence", "transport", "goto", "dock", "undock", "hold", "recover")
#: A fleet task's life: queued -> assigned -> active -> done | failed | cancelled
#: (assigned or active go back to queued when their robot vanishes).
FLEET_TASK_STATES = ("queued", "assigned", "active", "done", "failed", "cancelled")
#: Most history entries one :class:`FleetTask` carries (the newest; the ledger keeps all).
MAX_FLEET_HISTORY = 256
#: Most tasks in one :class:`FleetList` reply.
MAX_FLEET_LIST = 2048


FleetTaskState = Literal[FLEET_TASK_STATES]
FleetStates = Annotated[tuple[FleetTaskState, ...], Meta(max_length=6), _UNIQUE]
ListLimit = integer(1, MAX_FLEET_LIST)


class FleetTaskBody(Struct, kw_only=True):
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

    kind: Token
    robot_id: Id | None = None
    position_m: Vec3 | None = None
    quat_wxyz: Quat | None = None
    target_m: Vec3 | None = None
    target_id: Id | None = None
    standoff_m: Finite | None = None
    duration_s: Finite | None = None
    payload_id: Id | None = None
    destination_m: Vec3 | None = None
    destination_quat_wxyz: Quat | None = None
    dock_id: Id | None = None
    charge_to_soc: Finite | None = None
    max_speed_m_s: Finite | None = None
    priority: Priority = 0


class FleetHistoryEntry(Struct, kw_only=True):
    """One state change of a task: wall time (Unix s), sim time if known, the new
    state, its robot and why."""

    time_s: NonNeg
    state: FleetTaskState
    sim_time_s: NonNeg | None = None
    robot_id: Id | None = None
    reason: Text = ""


class FleetTask(Struct, kw_only=True):
    """A task as the fleet manager's ledger holds it.

    Times are wall-clock Unix seconds: ``created_s`` (submitted), ``assigned_s``,
    ``started_s`` (first primitive accepted), ``ended_s`` (done, failed or
    cancelled); the latest of each when a task was put back. ``step`` names the
    primitive being flown (e.g. ``"goto 2/3"``). ``history`` holds the newest
    :data:`MAX_FLEET_HISTORY` changes (``history_total`` counts all; a list
    reply leaves it empty).
    """

    task_id: Id
    kind: Token
    state: FleetTaskState
    body: FleetTaskBody
    robot_id: Id | None = None
    request_id: Id | None = None
    source: Token = "client"  # client | battery (the fleet's own charge task)
    reason: Text = ""
    step: ShortText = ""
    created_s: NonNeg
    updated_s: NonNeg
    assigned_s: NonNeg | None = None
    started_s: NonNeg | None = None
    ended_s: NonNeg | None = None
    attempts: Tick = 0  # times it was assigned
    history: Annotated[tuple[FleetHistoryEntry, ...], Meta(max_length=MAX_FLEET_HISTORY)] = ()
    history_total: Tick = 0


@message
class FleetSubmit(Message, tag="fleet_submit", kw_only=True):
    """Query on ``fleet/tasks/submit``. A retried submit with the same
    ``request_id`` gets the same task id (never a second task)."""

    request_id: Id | None = None
    task: FleetTaskBody


@message
class FleetQuery(Message, tag="fleet_query", kw_only=True):
    """Query on ``fleet/tasks`` (list: filters ``states``, ``robot_id``, ``kind``,
    newest ``limit``), ``fleet/tasks/<id>`` (get), ``fleet/tasks/<id>/cancel``
    (``reason``) or ``fleet/robots`` (the roster)."""

    states: FleetStates = ()
    robot_id: Id | None = None
    kind: Token | None = None
    limit: ListLimit = 1000
    reason: Text = ""


@message(max_bytes=MAX_PAYLOAD_BYTES)
class FleetReply(Message, tag="fleet_reply", kw_only=True):
    """Reply to submit, get and cancel: ``ok`` and the task, or ``reason`` and, for
    an invalid task, one entry per invalid field in ``errors``
    (``"duration_s: -1 is negative"``). ``created`` is False when a submit's
    request id was already known (the same task is returned)."""

    ok: bool
    reason: Text = ""
    errors: Texts = ()
    task_id: Id | None = None
    created: bool = False
    task: FleetTask | None = None


@message(max_bytes=MAX_PAYLOAD_BYTES)
class FleetList(Message, tag="fleet_list", kw_only=True):
    """Reply to a list query: the matching tasks (oldest first, without history);
    ``total`` counts every match (more than listed when over the limit)."""

    tasks: Annotated[tuple[FleetTask, ...], Meta(max_length=MAX_FLEET_LIST)] = ()
    total: Tick = 0


class RobotEntry(Struct, kw_only=True):
    """One robot in the fleet's roster.

    ``present``: its liveliness token is there; ``mode``, ``battery_soc``,
    ``goal_state`` from its last :class:`Status` (``status_age_s`` wall seconds
    ago); ``task_id``: the fleet task it is on; ``available``: it could be bid on
    now, else ``why`` not (busy, charging, battery low, gone, ...).
    """

    robot_id: Id
    present: bool
    mode: Token | None = None
    battery_soc: Fraction | None = None
    goal_state: GoalState | None = None
    task_id: Id | None = None
    charging: bool = False
    status_age_s: NonNeg | None = None
    available: bool = False
    why: Text = ""


@message(max_bytes=MAX_PAYLOAD_BYTES)
class FleetRobots(Message, tag="fleet_robots", kw_only=True):
    """Reply to a ``fleet/robots`` query: every robot the fleet knows of, by id."""

    robots: Annotated[tuple[RobotEntry, ...], Meta(max_length=MAX_BODIES)] = ()
    time_s: NonNeg  # wall clock, Unix s


@message
class FleetEvent(Message, tag="fleet_event", kw_only=True):
    """``fleet/events``: a task changed state (published after the ledger committed it).

    ``seq`` increases by one per change across all tasks (the ledger's history
    row), so a watcher can tell whether it missed one.
    """

    seq: Tick
    task_id: Id
    kind: Token
    state: FleetTaskState
    previous: FleetTaskState | None = None
    robot_id: Id | None = None
    time_s: NonNeg
    sim_time_s: NonNeg | None = None
    reason: Text = ""


@message
class ErrorReply(Message, tag="error", kw_only=True):
    """The payload of a Zenoh ``reply_err``: why a query was refused."""

    reason: Text
    key: Text | None = None  # the refusing queryable's key


for _cls in (*REGISTRY.values(), _Other):
    _layout(_cls)  # every struct's checks (and nested ones) at import time, not on first use
