"""Zenoh configuration and the safe edges of every process's networking.

One place decides how processes find each other:

* By default a process is a **client** of a ``cobot router`` at
  :data:`DEFAULT_ROUTER_ENDPOINT` (``tcp/127.0.0.1:7447``): everything stays on
  loopback, multicast scouting is off, every listen endpoint is explicit, and
  nothing but this package needs to be installed. A client started before the
  router waits for it (:data:`DEFAULT_CLIENT_CONNECT_TIMEOUT_MS`).
* ``--connect`` / ``--listen`` endpoints move the same processes onto other
  machines (a real ``zenohd`` works as well as ``cobot router``), ``--mode peer``
  makes a process a peer, and ``--zenoh-config FILE`` (or the ``ZENOH_CONFIG``
  environment variable) takes a full Zenoh JSON5 configuration, e.g. for
  authentication and access control. With a file, only the flags given
  explicitly override it; the loopback defaults are not applied on top.

Every subcommand takes the same flags through :func:`add_net_arguments` and
:func:`net_config_from_args`.

Receiving is where malformed data meets the process: :func:`guarded` and
:func:`guarded_queryable` wrap Zenoh callbacks so that nothing raises inside
them; bad messages are dropped and counted per key by a :class:`DropCounter`,
which logs once per key per second with the reason.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import re
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import zenoh

from cobot import wire
from cobot.conventions import DEFAULT_KEY_ROOT
from cobot.errors import UsageError

log = logging.getLogger("cobot.net")

DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"
#: A peer's default listener: loopback, a port chosen by the OS.
DEFAULT_PEER_LISTEN = "tcp/127.0.0.1:0"
#: How long a client waits at start-up for its router (launchers start them together).
DEFAULT_CLIENT_CONNECT_TIMEOUT_MS = 10_000
MODES = ("client", "peer", "router")
CONFIG_ENV = "ZENOH_CONFIG"

_ENDPOINT = re.compile(r"([a-z][a-z0-9-]*)/([^?#]+)([?#].*)?")
_PORTED = ("tcp", "udp", "tls", "quic", "ws")


class NetError(UsageError):
    """A network setup the user must fix: unreachable router, bad endpoint or config file."""


class NoReplyError(RuntimeError):
    """A query got no usable reply in time."""


class RemoteError(RuntimeError):
    """A queryable answered with an error; ``str()`` is its reason."""


def check_endpoint(endpoint: object, what: str = "endpoint") -> str:
    """Return ``endpoint`` if it looks like a Zenoh locator (``tcp/host:port``), else raise.

    Raises
    ------
    UsageError
        Naming ``what`` (e.g. ``--connect``) and the bad value.
    """
    if type(endpoint) is not str:
        raise UsageError(f"{what}: expected an endpoint string, got {endpoint!r}")
    m = _ENDPOINT.fullmatch(endpoint.strip())
    ok = m is not None
    if m is not None and m.group(1) in _PORTED:
        host, _, port = m.group(2).rpartition(":")
        ok = bool(host) and port.isdigit() and 0 <= int(port) <= 65535
    if not ok:
        raise UsageError(f"{what}: {endpoint!r} is not an endpoint like {DEFAULT_ROUTER_ENDPOINT}")
    return endpoint.strip()


@dataclass(frozen=True)
class NetConfig:
    """How a process joins the Zenoh network. ``None`` means "the default".

    Parameters
    ----------
    mode : ``client`` | ``peer`` | ``router``; default the config file's mode, else client.
    connect : endpoints to connect to; default the router endpoint (client, peer), none
        (router), or the config file's.
    listen : endpoints to listen on; default none (client), ``tcp/127.0.0.1:0`` (peer),
        the router endpoint (router), or the config file's.
    config_file : a Zenoh JSON5 config file used as the base instead of the defaults.
    lease_ms, keep_alive : the transport lease this process advertises (the others
        declare it gone, e.g. drop its liveliness tokens, after this long without
        hearing from it, so it bounds how soon a hung process is noticed) and
        keep-alive messages per lease (Zenoh default 10000 ms, 4).
    connect_timeout_ms : how long opening a session waits for its ``connect`` endpoints;
        ``-1`` waits forever. Default 10 s for clients, 0 (retry in background) otherwise.
    """

    mode: str | None = None
    connect: tuple[str, ...] | None = None
    listen: tuple[str, ...] | None = None
    config_file: str | None = None
    lease_ms: int | None = None
    keep_alive: int | None = None
    connect_timeout_ms: int | None = None

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in MODES:
            raise UsageError(f"--mode: {self.mode!r} is not one of {', '.join(MODES)}")
        for name in ("connect", "listen"):
            eps = getattr(self, name)
            if eps is not None:
                if isinstance(eps, str):
                    eps = (eps,)
                object.__setattr__(self, name, tuple(check_endpoint(e, f"--{name}") for e in eps))
        if self.lease_ms is not None and not (type(self.lease_ms) is int and self.lease_ms > 0):
            raise UsageError(f"--lease-ms: expected a positive integer, got {self.lease_ms!r}")
        if self.keep_alive is not None and not (
            type(self.keep_alive) is int and self.keep_alive > 0
        ):
            raise UsageError(f"keep_alive: expected a positive integer, got {self.keep_alive!r}")
        t = self.connect_timeout_ms
        if t is not None and not (type(t) is int and t >= -1):
            raise UsageError(f"connect timeout: expected -1 or an integer >= 0 ms, got {t!r}")
        if self.config_file is not None and not Path(self.config_file).is_file():
            raise UsageError(f"--zenoh-config: no such file {self.config_file!r}")

    def with_mode(self, mode: str) -> NetConfig:
        return dataclasses.replace(self, mode=mode)

    def _base(self) -> tuple[zenoh.Config, bool]:
        if self.config_file is None:
            return zenoh.Config(), False
        try:
            return zenoh.Config.from_file(self.config_file), True
        except Exception as exc:  # zenoh.ZError; the text names the JSON5 problem
            raise NetError(f"--zenoh-config {self.config_file}: {_zerr(exc)}") from None

    def _mode(self, cfg: zenoh.Config) -> str:
        if self.mode is not None:
            return self.mode
        file_mode = json.loads(cfg.get_json("mode"))
        return str(file_mode) if file_mode in MODES else "client"

    def effective_mode(self) -> str:
        """The mode the session will have: explicit, else the config file's, else client."""
        return self._mode(self._base()[0])

    def to_zenoh(self) -> zenoh.Config:
        """The :class:`zenoh.Config` this describes."""
        cfg, from_file = self._base()
        mode = self._mode(cfg)

        def put(key: str, value: Any) -> None:
            cfg.insert_json5(key, json.dumps(value))

        put("mode", mode)
        connect, listen, timeout = self.connect, self.listen, self.connect_timeout_ms
        if not from_file:
            put("scouting/multicast/enabled", False)
            # Retry quickly so a client started with its router finds it within 0.1 s.
            put(
                "connect/retry",
                {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2},
            )
            if connect is None:
                connect = () if mode == "router" else (DEFAULT_ROUTER_ENDPOINT,)
            if listen is None:
                listen = {
                    "client": (),
                    "peer": (DEFAULT_PEER_LISTEN,),
                    "router": (DEFAULT_ROUTER_ENDPOINT,),
                }[mode]
            if timeout is None:
                timeout = DEFAULT_CLIENT_CONNECT_TIMEOUT_MS if mode == "client" else 0
        if connect is not None:
            put("connect/endpoints", list(connect))
        if listen is not None:
            put("listen/endpoints", list(listen))
        if timeout is not None:
            put("connect/timeout_ms", timeout)
            # A peer or router must come up even if nobody answers yet.
            put("connect/exit_on_failure", mode == "client")
        if self.lease_ms is not None:
            put("transport/link/tx/lease", self.lease_ms)
        if self.keep_alive is not None:
            put("transport/link/tx/keep_alive", self.keep_alive)
        return cfg

    def user(self) -> str | None:
        """The user name the config authenticates as (``transport/auth/usrpwd/user``), or
        None without one (an unsecured fleet)."""
        if self.config_file is None:
            return None
        try:
            user = json.loads(self._base()[0].get_json("transport/auth/usrpwd/user"))
        except Exception:  # no such entry
            return None
        return str(user) if user else None

    def describe(self) -> str:
        """One line for logs: mode and endpoints as Zenoh will use them."""
        cfg = self.to_zenoh()
        mode, eps, lst = (
            json.loads(cfg.get_json(k)) for k in ("mode", "connect/endpoints", "listen/endpoints")
        )
        src = f", config {self.config_file}" if self.config_file else ""
        return f"{mode}, connect {eps or '-'}, listen {lst or '-'}{src}"


def _zerr(exc: BaseException) -> str:
    # Zenoh appends the Rust source location (" at /root/.cargo/..."): not for users.
    return str(exc).split(" at /", 1)[0].strip()


def open_session(net: NetConfig) -> zenoh.Session:
    """Open a Zenoh session; use it as a context manager so it is always closed.

    Raises
    ------
    NetError
        When the session cannot open (e.g. no router at the connect endpoint within
        the timeout, or a listen port already in use), naming the configuration.
    """
    cfg = net.to_zenoh()
    try:
        return zenoh.open(cfg)
    except Exception as exc:  # zenoh.ZError
        why = _refused(cfg)
        raise NetError(
            f"cannot open a Zenoh session ({net.describe()}): {why or _zerr(exc)}"
        ) from None


def _refused(cfg: zenoh.Config) -> str | None:
    """Why a client with a user name could not open: its router answers on TCP but
    turned the session down (a wrong user/password or certificate), or None if
    the config has no user or no router answers (then Zenoh's own text says it)."""
    try:
        user = json.loads(cfg.get_json("transport/auth/usrpwd/user"))
        endpoints = json.loads(cfg.get_json("connect/endpoints"))
    except Exception:
        return None
    if not user or not isinstance(endpoints, list):
        return None
    for ep in endpoints:
        m = _ENDPOINT.fullmatch(str(ep))
        if m is None or m.group(1) not in ("tcp", "tls"):
            continue
        host, _, port = m.group(2).rpartition(":")
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=1.0):
                pass
        except (OSError, ValueError):
            continue
        return (
            f"the router at {ep} is up but refused the session of user {user!r}: "
            "wrong user/password (or certificate) in the Zenoh config"
        )
    return None


# ---------------------------------------------------------------------------
# Command-line flags shared by every subcommand
# ---------------------------------------------------------------------------


def _endpoint_list(values: list[str] | None, flag: str) -> tuple[str, ...] | None:
    if not values:
        return None
    out = []
    for v in values:
        out.extend(check_endpoint(e, flag) for e in v.split(",") if e.strip())
    return tuple(out)


def add_net_arguments(
    parser: argparse.ArgumentParser,
    *,
    modes: tuple[str, ...] = ("client", "peer"),
    key_root: bool = True,
) -> None:
    """Add ``--connect``, ``--listen``, ``--zenoh-config``, ``--lease-ms`` and, when
    ``modes`` is not empty, ``--mode``; with ``key_root``, ``--key-root``.

    ``modes=()`` is for ``cobot router``, whose mode is fixed.
    """
    g = parser.add_argument_group("network (Zenoh)")
    is_router = not modes
    g.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to connect to, repeatable or comma-separated "
        + (
            "(default none; give other routers to form a mesh)"
            if is_router
            else f"(default {DEFAULT_ROUTER_ENDPOINT}, a `cobot router` or zenohd)"
        ),
    )
    g.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to listen on, repeatable or comma-separated "
        + (
            f"(default {DEFAULT_ROUTER_ENDPOINT}; tcp/0.0.0.0:7447 for other machines)"
            if is_router
            else "(default none for clients, tcp/127.0.0.1:0 for peers)"
        ),
    )
    g.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help=f"Zenoh JSON5 config file used instead of the loopback defaults "
        f"(default: ${CONFIG_ENV} if set); explicit flags still override it",
    )
    g.add_argument(
        "--lease-ms",
        type=int,
        metavar="MS",
        help="transport lease: others declare this process gone this long after it "
        "hangs (Zenoh default 10000)",
    )
    if modes:
        g.add_argument(
            "--mode",
            choices=modes,
            help="Zenoh session mode (default: client of the router, or the config file's)",
        )
    if key_root:
        g.add_argument(
            "--key-root",
            default=DEFAULT_KEY_ROOT,
            metavar="ROOT",
            help=f"root of every key, so fleets can share a network (default {DEFAULT_KEY_ROOT})",
        )


def net_config_from_args(args: argparse.Namespace, mode: str | None = None) -> NetConfig:
    """The :class:`NetConfig` of parsed :func:`add_net_arguments` flags.

    ``mode`` forces a mode (``cobot router`` forces ``router``). Without
    ``--zenoh-config`` the ``ZENOH_CONFIG`` environment variable names the file.
    """
    config_file = getattr(args, "zenoh_config", None) or os.environ.get(CONFIG_ENV) or None
    return NetConfig(
        mode=mode or getattr(args, "mode", None),
        connect=_endpoint_list(getattr(args, "connect", None), "--connect"),
        listen=_endpoint_list(getattr(args, "listen", None), "--listen"),
        config_file=config_file,
        lease_ms=getattr(args, "lease_ms", None),
    )


def keys_from_args(args: argparse.Namespace) -> wire.Keys:
    """The :class:`cobot.wire.Keys` of ``--key-root``."""
    try:
        return wire.Keys(getattr(args, "key_root", DEFAULT_KEY_ROOT))
    except wire.WireError as exc:
        raise UsageError(f"--key-root: {exc}") from None


def undeclare(entity: Any) -> None:
    """Undeclare a Zenoh publisher, subscriber, queryable or token; one that went
    with a closed session already is only logged (at debug level)."""
    try:
        entity.undeclare()
    except Exception as exc:
        log.debug("undeclare failed: %r", exc)


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (for tests and launchers)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def tcp_endpoint(port: int, host: str = "127.0.0.1") -> str:
    return f"tcp/{host}:{port}"


# ---------------------------------------------------------------------------
# Dropping malformed messages without crashing
# ---------------------------------------------------------------------------


class DropCounter:
    """Counts dropped messages per key; logs the first of each second per key.

    Thread-safe (Zenoh runs callbacks on its own threads). At most ``max_keys``
    distinct keys are tracked; the rest are counted under ``"<other>"`` so that a
    flood of made-up keys cannot grow memory.

    Parameters
    ----------
    logger : where warnings go (default ``cobot.net``).
    interval_s : at most one log line per key per interval.
    clock : monotonic seconds; injectable for tests.
    """

    OTHER = "<other>"

    def __init__(
        self,
        logger: logging.Logger | None = None,
        interval_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
        max_keys: int = 1024,
    ) -> None:
        self._log = logger or log
        self._interval = interval_s
        self._clock = clock
        self._max_keys = max_keys
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}
        self._reasons: dict[str, str] = {}
        self._last_log: dict[str, float] = {}
        self._unlogged: dict[str, int] = {}

    def drop(self, key: str, reason: str, exc_info: BaseException | None = None) -> None:
        """Count one dropped message on ``key`` and log it unless logged recently."""
        now = self._clock()
        with self._lock:
            if key not in self._counts and len(self._counts) >= self._max_keys:
                key = self.OTHER
            self._counts[key] = self._counts.get(key, 0) + 1
            self._reasons[key] = reason
            last = self._last_log.get(key)
            if last is not None and now - last < self._interval:
                self._unlogged[key] = self._unlogged.get(key, 0) + 1
                return
            self._last_log[key] = now
            suppressed = self._unlogged.pop(key, 0)
        more = f" (+{suppressed} more since last report)" if suppressed else ""
        self._log.warning("dropped message on %s: %s%s", key, reason, more, exc_info=exc_info)

    def count(self, key: str) -> int:
        with self._lock:
            return self._counts.get(key, 0)

    def last_reason(self, key: str) -> str | None:
        with self._lock:
            return self._reasons.get(key)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    def counts(self) -> dict[str, int]:
        """A snapshot: key -> messages dropped."""
        with self._lock:
            return dict(self._counts)


M = TypeVar("M", bound=wire.Message)
Decode = Callable[[bytes], M]


def _decoder(decode: type[M] | Decode[M]) -> Decode[M]:
    if isinstance(decode, type) and issubclass(decode, wire.Message):
        return wire.decoder(decode)
    return decode  # type: ignore[return-value]


def guarded(
    handler: Callable[[str, M], object],
    decode: type[M] | Decode[M],
    counter: DropCounter,
) -> Callable[[zenoh.Sample], None]:
    """A subscriber callback that decodes, then calls ``handler(key, message)``.

    Parameters
    ----------
    handler : called with the sample's key and the decoded message.
    decode : a message class or a ``bytes -> message`` function raising
        :class:`cobot.wire.WireError`.
    counter : where malformed messages (and handler failures) are counted.

    The callback never raises: a malformed payload is dropped with its reason, and
    an exception in ``handler`` is logged with its traceback and counted too.
    DELETE samples (no payload) are ignored.
    """
    dec = _decoder(decode)

    def callback(sample: zenoh.Sample) -> None:
        key = "?"
        try:
            key = str(sample.key_expr)
            if sample.kind != zenoh.SampleKind.PUT:
                return
            msg = dec(sample.payload.to_bytes())
        except wire.WireError as exc:
            counter.drop(key, str(exc))
            return
        except Exception as exc:  # a broken decoder must not take the process down
            counter.drop(key, f"decoder failed: {exc!r}", exc)
            return
        try:
            handler(key, msg)
        except Exception as exc:
            counter.drop(key, f"handler failed: {exc!r}", exc)

    return callback


def guarded_keyed(
    handler: Callable[[str, M], object],
    decode: type[M] | Decode[M],
    counter: DropCounter,
    keys: wire.Keys,
    topic: str,
    field: str,
) -> Callable[[zenoh.Sample], None]:
    """:func:`guarded` for a topic with an id in its key (``robot/<id>/status``, ...):
    a message whose ``field`` is not the key's id is dropped and counted
    (``robot_id 'r2' on the key of 'r1'``), so ``handler`` may trust ``msg.<field>``.

    Hot path (every Sensors and RobotState): two string compares, no key parsing.
    """
    head, _, tail = keys.key(topic, "*").partition("*")
    cut = len(tail)

    def checked(key: str, msg: M) -> None:
        got = getattr(msg, field)
        if key.startswith(head) and key.endswith(tail) and key[len(head) : len(key) - cut] == got:
            handler(key, msg)
            return
        if not (key.startswith(head) and key.endswith(tail)):
            counter.drop(key, f"key {key!r} is not a {topic} key")
        else:
            counter.drop(key, f"{field} {got!r} on the key of {key[len(head) : len(key) - cut]!r}")

    return guarded(checked, decode, counter)


def token_id(sample: zenoh.Sample, keys: wire.Keys, topic: str, counter: DropCounter) -> str | None:
    """The id in a liveliness token's key (e.g. the robot of ``robot/<id>/alive``),
    or None, counted, for a key that is not one (never raises: for callbacks)."""
    key = "?"
    try:
        key = str(sample.key_expr)
        return keys.id_of(key, topic)
    except Exception as exc:
        counter.drop(key, f"liveliness token: {exc}")
        return None


#: Encoding of every payload between the project's processes.
MSGPACK = zenoh.Encoding("application/msgpack")
#: Encoding of the replies to a JSON query.
JSON = zenoh.Encoding.APPLICATION_JSON
_JSON_ENCODINGS = ("application/json", "text/json")


def query_is_json(query: zenoh.Query) -> bool:
    """True when a query's payload is JSON: its encoding says so (``application/json``,
    ``text/json``) or, as tools that set no encoding (e.g. zenoh-cli) send it, the
    payload starts with ``{`` (never the first byte of a msgpack map)."""
    enc = str(query.encoding)
    if enc.startswith(_JSON_ENCODINGS):
        return True
    if enc.startswith("application/msgpack") or query.payload is None:
        return False
    return query.payload.to_bytes()[:64].lstrip()[:1] == b"{"


def decode_query(query: zenoh.Query, decode: type[M] | Decode[M]) -> M:
    """The request a query carries, decoded from msgpack or JSON (see :func:`query_is_json`).

    Raises
    ------
    cobot.wire.WireError
        No payload, or a malformed one (naming the field).
    """
    payload = query.payload
    if payload is None:
        raise wire.WireError("query has no payload")
    if query_is_json(query):
        return _json_decoder(decode)(payload.to_bytes())
    return _decoder(decode)(payload.to_bytes())


def _encoded(msg: wire.Message, json: bool) -> tuple[bytes, zenoh.Encoding]:
    return (wire.encode_json(msg), JSON) if json else (wire.encode(msg), MSGPACK)


def reply(query: zenoh.Query, key: Any, msg: wire.Message) -> None:
    """Answer ``query`` with ``msg`` on ``key``, in JSON for a JSON query, else msgpack;
    the reply carries its encoding. Raises what Zenoh raises (the querier may have gone)."""
    data, encoding = _encoded(msg, query_is_json(query))
    query.reply(key, data, encoding=encoding)


def reply_error(query: zenoh.Query, reason: str, key: str) -> None:
    """Refuse ``query`` with a :class:`cobot.wire.ErrorReply` (JSON for a JSON query).
    Never raises: the querier may have gone."""
    err = wire.ErrorReply(reason=reason[: wire.MAX_STR_LEN], key=key)
    try:
        data, encoding = _encoded(err, query_is_json(query))
        query.reply_err(data, encoding=encoding)
    except Exception as e:
        log.debug("could not reply_err on %s: %r", key, e)


def _json_decoder(decode: type[M] | Decode[M]) -> Decode[M]:
    if isinstance(decode, type) and issubclass(decode, wire.Message):
        kind = decode
        return lambda data: wire.decode(kind, data, json=True)
    if decode is wire.decode_any:
        return lambda data: wire.decode_any(data, json=True)  # type: ignore[return-value]

    def refuse(data: bytes) -> M:
        raise wire.WireError("this queryable takes msgpack only")

    return refuse


def guarded_queryable(
    handler: Callable[[str, M], wire.Message],
    decode: type[M] | Decode[M],
    counter: DropCounter,
    reply_key: str | None = None,
) -> Callable[[zenoh.Query], None]:
    """A queryable callback: decode the query's payload, reply ``handler(key, request)``.

    The reply goes out on ``reply_key`` (give the queryable's own concrete key so
    that a wildcard query over many robots gets one reply per robot), else on the
    query's key. A query in JSON (see :func:`query_is_json`) is answered in JSON,
    errors included; every reply carries its encoding. A malformed request, or a
    handler that raises, is counted and answered with ``reply_err`` carrying a
    :class:`cobot.wire.ErrorReply`, so the querier learns why instead of getting
    nothing. The handler sees the same message either way. Never raises.
    """

    def refuse(query: zenoh.Query, key: str, reason: str, exc: BaseException | None) -> None:
        counter.drop(key, reason, exc)
        reply_error(query, reason, reply_key or key)

    def callback(query: zenoh.Query) -> None:
        try:
            answer(query)
        finally:
            # Finalise now: a traceback kept by a log handler would otherwise keep
            # the query alive and the querier waiting until its timeout.
            try:
                query.drop()
            except Exception:
                pass

    def answer(query: zenoh.Query) -> None:
        key = "?"
        try:
            key = str(query.key_expr)
            request = decode_query(query, decode)
        except wire.WireError as exc:
            refuse(query, key, str(exc), None)
            return
        except Exception as exc:
            refuse(query, key, f"decoder failed: {exc!r}", exc)
            return
        try:
            data, encoding = _encoded(handler(key, request), query_is_json(query))
        except Exception as exc:
            refuse(query, key, f"handler failed: {exc!r}", exc)
            return
        try:
            query.reply(reply_key or query.key_expr, data, encoding=encoding)
        except Exception as exc:
            counter.drop(key, f"reply failed: {exc!r}")

    return callback


def _error_reason(err: Any) -> tuple[str, str]:
    """(reason, key) of an error reply; Zenoh's own (e.g. ``Timeout``) have key ``?``."""
    raw = err.payload.to_bytes()
    try:
        e = wire.decode(wire.ErrorReply, raw)
        return e.reason, e.key or "?"
    except wire.WireError:
        return raw.decode("utf-8", "replace")[:200] or "error reply", "?"


def request(
    session: zenoh.Session,
    key: str,
    msg: wire.Message,
    reply_kind: type[M],
    timeout_s: float = 2.0,
) -> M:
    """Send ``msg`` as a query on ``key`` and return the first reply, decoded.

    Raises
    ------
    RemoteError
        The queryable refused (its reason, e.g. a validation error).
    NoReplyError
        Nobody answered within ``timeout_s`` (or no queryable matches ``key``).
    cobot.wire.WireError
        The reply was malformed.
    """
    for r in session.get(key, payload=wire.encode(msg), encoding=MSGPACK, timeout=timeout_s):
        if r.ok is not None:
            return wire.decode(reply_kind, r.ok.payload.to_bytes())
        reason = _error_reason(r.err)[0]
        if reason != "Timeout":  # Zenoh's own error when time is up
            raise RemoteError(reason)
    raise NoReplyError(f"no reply on {key} within {timeout_s} s")


def request_all(
    session: zenoh.Session,
    key: str,
    msg: wire.Message,
    reply_kind: type[M],
    timeout_s: float = 2.0,
) -> list[tuple[str, M | Exception]]:
    """Send ``msg`` to every queryable matching ``key`` (e.g. ``robot/*/task`` for
    bids) and collect ``(reply key, reply or error)`` until ``timeout_s``.

    A malformed reply appears as its :class:`~cobot.wire.WireError`, a refusal
    as :class:`RemoteError`; the querier's own timeout is not listed.
    """
    out: list[tuple[str, M | Exception]] = []
    replies = session.get(
        key,
        payload=wire.encode(msg),
        encoding=MSGPACK,
        timeout=timeout_s,
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
    )
    for r in replies:
        if r.ok is not None:
            k = str(r.ok.key_expr)
            try:
                out.append((k, wire.decode(reply_kind, r.ok.payload.to_bytes())))
            except wire.WireError as exc:
                out.append((k, exc))
        else:
            reason, k = _error_reason(r.err)
            if reason != "Timeout":
                out.append((k, RemoteError(reason)))
    return out
