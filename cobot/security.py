"""Who may say what on the wire (pure): roles, their allow-lists, Zenoh's configuration.

A secure fleet runs as a hub: one router holds the user/password dictionary and
the access-control rules (default deny); every process is a client of it with its
role's credentials (Zenoh's access control does not apply in a peer mesh). This
module only builds data; :mod:`launch.secure` writes it to files.

Roles and their user names: ``sim``, ``agent-<robot id>`` (one per robot),
``dock-<dock id>`` (one per dock), ``fleet``, ``observer``, ``operator``
(submits and cancels fleet tasks), ``admin`` (everything: the launcher, tools).
What each may do is a :class:`Grants`, key expressions under the fleet's root:

* ``pub``: keys it may put on; ``sub``: keys it may subscribe to (and receive);
* ``query``: keys it may query (and receive replies from); ``serve``: keys it may
  declare a queryable on and reply from;
* ``token``: liveliness tokens it may declare; ``watch``: liveliness keys it may
  subscribe to or query.

The router checks what comes *in* from a client against its grants (put, query,
reply, declarations) and what goes *out* to it (puts on its ``sub`` keys, replies
on its ``query`` keys, tokens on its ``watch`` keys). A declaration must be
included in a granted key expression: a subscriber on ``robot/*/motors`` needs
the grant ``robot/*/motors``, ``robot/r1/motors`` is not enough. Queries and
declarations going out are allowed for every authenticated role: the router sends
them only to whoever declared a matching queryable or interest, which the
ingress rules already decided.

What a key cannot say the receiver checks: a stack member flies only the
allocation put on its elected leader's own ``robot/<leader>/allocation`` key (the
election from the sim's coupling in ``Sensors``); ``sim/world/describe`` answers
describes only and ``sim/world/uncouple/<id>`` only the uncouple of body ``<id>``;
``robot/<id>/arm`` only ``arm``. Spawn and remove (``sim/world``) and every other
task op (``robot/<id>/task``) are for admin (the launcher) and the fleet.

The lists are fixed when the files are made (the router loads them at start): a
robot or dock not in the scenario has no role. ``extra_robots`` / ``extra_docks``
of :func:`roles` reserve ids for ones that join later; otherwise regenerate and
restart the router (an agent started with another robot's file stops with a
clear error, :func:`check_user`).
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from cobot.conventions import DEFAULT_KEY_ROOT
from cobot.errors import UsageError

#: the role kinds; ``agent`` and ``dock`` have one user per robot / dock id
ROLE_KINDS = ("sim", "agent", "dock", "fleet", "observer", "operator", "admin")
#: the router's own user name (it presents it; clients do not check it)
ROUTER_USER = "router"

_ALL_MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)
_PASSWORD = re.compile(r"[A-Za-z0-9_-]{16,128}")


@dataclass(frozen=True)
class Grants:
    """What one role may do, as key expressions relative to the root (see the module)."""

    pub: tuple[str, ...] = ()
    sub: tuple[str, ...] = ()
    query: tuple[str, ...] = ()
    serve: tuple[str, ...] = ()
    token: tuple[str, ...] = ()
    watch: tuple[str, ...] = ()
    #: queries denied although ``query`` includes them (an explicit deny wins in Zenoh)
    no_query: tuple[str, ...] = ()
    everything: bool = False  # admin


@dataclass(frozen=True)
class Role:
    """One user: its kind, the robot or dock it speaks for, its grants."""

    user: str
    kind: str
    grants: Grants
    id: str | None = None
    #: the configuration file's name, ``<user>.json5``
    file: str = field(default="")

    def __post_init__(self) -> None:
        if not self.file:
            object.__setattr__(self, "file", f"{self.user}.json5")


def _robot(rid: str) -> str:
    return f"robot/{rid}"


def agent_grants(robot_id: str, robot_ids: Sequence[str]) -> Grants:
    """Agent ``robot_id``: its own state, motors, status, token and stack allocations
    (on its own ``allocation`` key, so the key says who leads); it hears its sensors
    (which carry the robots near it: no other robot's state), the others'
    allocations and the sim's events; it asks the world's describe and its own
    robot's uncouple, dock reservations and other robots' ``arm`` (their ``task``
    key, which carries goto and cancel, is the fleet's)."""
    me = _robot(robot_id)
    others = tuple(f"{_robot(r)}/arm" for r in robot_ids if r != robot_id)
    return Grants(
        pub=(f"{me}/state", f"{me}/motors", f"{me}/status", f"{me}/allocation"),
        sub=(f"{me}/sensors", "sim/events", "sim/clock", "robot/*/allocation"),
        query=(
            "sim/world/describe",
            f"sim/world/uncouple/{robot_id}",
            "sim/world/arm/*",
            "dock/*/reserve",
            "dock/*/release",
            *others,
        ),
        serve=(f"{me}/task", f"{me}/arm"),
        token=(f"{me}/alive",),
        watch=("robot/*/alive",),
    )


def sim_grants(robot_ids: Sequence[str], dock_ids: Sequence[str]) -> Grants:
    """The simulator: sensors, truth, clock, events and dock flows out; motors and dock
    status in; it serves ``sim/world`` and watches the agents' and stations' tokens."""
    return Grants(
        pub=(
            "sim/clock",
            "sim/truth",
            "sim/truth/*",
            "sim/events",
            *(f"{_robot(r)}/sensors" for r in robot_ids),
            *(f"dock/{d}/flow" for d in dock_ids),
        ),
        sub=("robot/*/motors", "dock/*/status"),
        serve=("sim/world", "sim/world/describe", "sim/world/uncouple/*", "sim/world/arm/*"),
        token=("sim/world",),
        watch=("robot/*/alive", "dock/*/alive"),
    )


def dock_grants(dock_id: str) -> Grants:
    """Dock station ``dock_id``: its status out, its flow, the clock and events in, its
    reserve / release / power queryables and token."""
    me = f"dock/{dock_id}"
    return Grants(
        pub=(f"{me}/status",),
        sub=("sim/clock", "sim/events", f"{me}/flow"),
        serve=(f"{me}/reserve", f"{me}/release", f"{me}/power"),
        token=(f"{me}/alive",),
    )


FLEET = Grants(
    pub=("fleet/events",),
    sub=("robot/*/status", "dock/*/status", "sim/events", "sim/clock"),
    query=(
        "robot/*/task",
        "dock/*/reserve",
        "dock/*/release",
        "dock/*/power",
        "sim/world/describe",
        "sim/world/uncouple/*",
        "sim/world/arm/*",
    ),
    serve=("fleet/**",),
    token=("fleet/alive",),
    watch=("robot/*/alive", "dock/*/alive"),
)
"""The fleet manager: robots' task keys (only it and admin), docks, the world's describe
and any body's uncouple (freeing a payload) queried, its own task API served."""

OBSERVER = Grants(
    sub=(
        "sim/truth",
        "sim/clock",
        "sim/events",
        "robot/*/motors",
        "robot/*/status",
        "robot/*/state",
        "dock/*/status",
        "fleet/events",
    ),
    # describe only (sim/world also spawns and removes); the fleet's task list and
    # tasks (fleet/tasks/<id>, not .../<id>/cancel), but not a submit
    query=("sim/world/describe", "fleet/tasks", "fleet/tasks/*", "fleet/robots"),
    no_query=("fleet/tasks/submit",),
)
"""An observer: subscribes, describes the world and reads the fleet's tasks, nothing else."""

OPERATOR = Grants(
    sub=("fleet/events",),
    query=("fleet/tasks/**", "fleet/robots"),
    watch=("fleet/alive",),
)
"""An operator: the fleet's task API (submit, list, get, cancel, watch) and roster."""

ADMIN = Grants(everything=True)


def check_user(user: str | None, kind: str, ident: str) -> None:
    """Stop a process that would run as ``kind`` ``ident`` under another role's user.

    ``user``: the config's user name (None: unsecured, anything goes; ``admin`` may be
    anyone). The router would deny every key of ``ident`` to another user, silently:
    a robot or dock that was not in the scenario when the files were made has no role.

    Raises
    ------
    UsageError
        ``user`` is not ``<kind>-<ident>`` (nor admin), saying how to make the role.
    """
    want = f"{kind}-{ident}"
    if user is None or user in (want, "admin"):
        return
    flag = "--extra-robot" if kind == "agent" else "--extra-dock"
    raise UsageError(
        f"--zenoh-config authenticates as {user!r}, not {want!r}: the router's access "
        f"control would deny {kind} {ident!r} every key. A robot or dock added after "
        f"`cobot secure init` has no role: make the files again with it in the scenario "
        f"(or `{flag} {ident}`) and restart the router with the new router.json5"
    )


def roles(robot_ids: Sequence[str], dock_ids: Sequence[str]) -> tuple[Role, ...]:
    """Every role of a fleet with these robots and docks, in a stable order.

    Raises
    ------
    UsageError
        An id repeated, or no robot.
    """
    for what, ids in (("robot", robot_ids), ("dock", dock_ids)):
        if len(set(ids)) != len(ids):
            raise UsageError(f"{what} ids repeat: {sorted(ids)}")
    if not robot_ids:
        raise UsageError("a fleet needs at least one robot")
    out = [Role("sim", "sim", sim_grants(robot_ids, dock_ids))]
    out += [Role(f"agent-{r}", "agent", agent_grants(r, robot_ids), r) for r in robot_ids]
    out += [Role(f"dock-{d}", "dock", dock_grants(d), d) for d in dock_ids]
    out += [
        Role("fleet", "fleet", FLEET),
        Role("observer", "observer", OBSERVER),
        Role("operator", "operator", OPERATOR),
        Role("admin", "admin", ADMIN),
    ]
    return tuple(out)


# ---------------------------------------------------------------------------
# Zenoh's access control
# ---------------------------------------------------------------------------


def _rule(
    rid: str,
    flow: str,
    messages: Iterable[str],
    keys: Iterable[str],
    root: str,
    permission: str = "allow",
) -> dict[str, Any] | None:
    kx = [f"{root}/{k}" for k in keys]
    if not kx:
        return None
    return {
        "id": rid,
        "permission": permission,
        "flows": [flow],
        "messages": list(messages),
        "key_exprs": kx,
    }


def role_rules(role: Role, root: str = DEFAULT_KEY_ROOT) -> list[dict[str, Any]]:
    """The ACL rules of one role (see the module docstring for the mapping)."""
    g, u = role.grants, role.user
    if g.everything:
        specs = [(f"{u}:all-in", "ingress", _ALL_MESSAGES, ("**",))]
        specs.append((f"{u}:all-out", "egress", _ALL_MESSAGES, ("**",)))
    else:
        specs = [
            (f"{u}:put", "ingress", ("put",), g.pub),
            (f"{u}:subscribe", "ingress", ("declare_subscriber",), g.sub),
            (f"{u}:hear", "egress", ("put",), g.sub),
            (f"{u}:ask", "ingress", ("query",), g.query),
            (f"{u}:answers", "egress", ("reply",), g.query),
            (f"{u}:serve", "ingress", ("declare_queryable", "reply"), g.serve),
            (f"{u}:token", "ingress", ("liveliness_token",), g.token),
            (
                f"{u}:watch",
                "ingress",
                ("declare_liveliness_subscriber", "liveliness_query"),
                g.watch,
            ),
            (f"{u}:tokens", "egress", ("liveliness_token", "reply"), g.watch),
            # Routing only: queries and declarations reach it only where its own
            # (ingress-checked) queryables and interests match.
            (
                f"{u}:routing",
                "egress",
                ("query", "declare_subscriber", "declare_queryable"),
                ("**",),
            ),
        ]
    rules = [_rule(rid, flow, msgs, keys, root) for rid, flow, msgs, keys in specs]
    rules.append(_rule(f"{u}:no-query", "ingress", ("query",), g.no_query, root, "deny"))
    return [r for r in rules if r is not None]


def access_control(
    all_roles: Sequence[Role], root: str | Sequence[str] = DEFAULT_KEY_ROOT
) -> dict[str, Any]:
    """Zenoh 1.x ``access_control`` for the router: default deny, one subject per user.

    ``root`` may list several key roots (fleets sharing a router): each role gets its
    grants under every one."""
    roots = [root] if isinstance(root, str) else list(root)
    rules: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    for role in all_roles:
        mine = []
        for r in roots:
            for rule in role_rules(role, r):
                if len(roots) > 1:
                    rule["id"] = f"{r}:{rule['id']}"
                mine.append(rule)
        rules += mine
        subjects.append({"id": role.user, "usernames": [role.user]})
        policies.append(
            {"id": role.user, "rules": [r["id"] for r in mine], "subjects": [role.user]}
        )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


# ---------------------------------------------------------------------------
# Configuration files' contents
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class TlsFiles:
    """Paths of one side's TLS material (PEM): the CA, its key and certificate."""

    ca: str
    key: str
    cert: str


def check_password(password: str) -> str:
    """Return ``password`` if it is usable in a dictionary file, else raise UsageError."""
    if not _PASSWORD.fullmatch(password):
        raise UsageError("a password must be 16-128 characters of A-Z a-z 0-9 _ -")
    return password


def dictionary(passwords: Mapping[str, str]) -> str:
    """The router's ``usrpwd`` dictionary file: ``user:password`` lines."""
    return "".join(f"{u}:{check_password(p)}\n" for u, p in passwords.items())


def _common(mode: str, lease_ms: int | None) -> dict[str, Any]:
    cfg: dict[str, Any] = {
        "mode": mode,
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    if lease_ms is not None:
        # A link that takes nothing for a lease is as good as gone: close it then, not
        # after Zenoh's 5 s. A partitioned host's link blocks the router's routing of
        # every BLOCK put (lockstep sensors, states) to it, and with that the others'
        # keep-alives: with 5 s, the healthy agents' leases ran out too (seen in
        # tests/test_multihost.py), and new sessions could not declare.
        block = {"block": {"wait_before_close": lease_ms * 1000}}  # microseconds
        tx = {"lease": lease_ms, "keep_alive": 4, "queue": {"congestion_control": block}}
        cfg["transport"] = {"link": {"tx": tx}}
    return cfg


def _tls_link(tls: TlsFiles | None, side: str) -> dict[str, Any] | None:
    """``transport/link/tls`` for the ``listen`` (router) or ``connect`` (client) side:
    the CA, this side's key and certificate, mutual TLS."""
    if tls is None:
        return None
    return {
        "root_ca_certificate": tls.ca,
        f"{side}_private_key": tls.key,
        f"{side}_certificate": tls.cert,
        "enable_mtls": True,
    }


def _auth(cfg: dict[str, Any], usrpwd: dict[str, str], tls: dict[str, Any] | None) -> None:
    transport = cfg.setdefault("transport", {})
    transport["auth"] = {"usrpwd": usrpwd}
    if tls is not None:
        transport.setdefault("link", {})["tls"] = tls


def router_config(
    listen: Sequence[str],
    router_password: str,
    dictionary_file: str,
    acl: Mapping[str, Any],
    tls: TlsFiles | None = None,
    lease_ms: int | None = None,
) -> dict[str, Any]:
    """The router's configuration: listen endpoints, the dictionary, the ACL; with
    ``tls`` its certificate and mutual TLS (clients must show a certificate of the CA)."""
    cfg = _common("router", lease_ms)
    cfg["listen"] = {"endpoints": list(listen)}
    cfg["connect"] = {"endpoints": []}
    _auth(
        cfg,
        {
            "user": ROUTER_USER,
            "password": check_password(router_password),
            "dictionary_file": dictionary_file,
        },
        _tls_link(tls, "listen"),
    )
    cfg["access_control"] = dict(acl)
    return cfg


def client_config(
    user: str,
    password: str,
    connect: Sequence[str],
    tls: TlsFiles | None = None,
    lease_ms: int | None = None,
    connect_timeout_ms: int = 10_000,
) -> dict[str, Any]:
    """One role's client configuration: the router's endpoints, its user and password,
    a bounded connect (a refused password ends the process instead of a silent retry)."""
    cfg = _common("client", lease_ms)
    cfg["connect"] = {
        "endpoints": list(connect),
        "timeout_ms": connect_timeout_ms,
        "exit_on_failure": True,
        "retry": {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2},
    }
    cfg["listen"] = {"endpoints": []}
    _auth(cfg, {"user": user, "password": check_password(password)}, _tls_link(tls, "connect"))
    return cfg


def dumps(cfg: Mapping[str, Any]) -> str:
    """A configuration as text (JSON, which is JSON5)."""
    return json.dumps(cfg, indent=2) + "\n"


def allowed_keys_table(all_roles: Sequence[Role], root: str = DEFAULT_KEY_ROOT) -> str:
    """A Markdown table of every role's grants (one row per role kind), keys below
    ``root``: what docs/ARCHITECTURE.md lists (:func:`docs_table`)."""
    head = "| role | put | subscribe | query | serve | token | watch | denied |"
    lines = [head, "|" + " --- |" * 8]
    seen: set[str] = set()
    for r in all_roles:
        name = f"`{r.kind}-<id>`" if r.kind in ("agent", "dock") else f"`{r.user}`"
        if name in seen:
            continue
        seen.add(name)
        g = r.grants
        if g.everything:
            lines.append(f"| {name} | " + " | ".join(["`**`"] * 6) + " | - |")
            continue
        cells = [
            ", ".join(f"`{k}`" for k in ks) or "-"
            for ks in (g.pub, g.sub, g.query, g.serve, g.token, g.watch, g.no_query)
        ]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + f"\n\n(keys below `{root}/`)\n"


#: the placeholder ids of :func:`docs_table`
DOC_ID, DOC_OTHER = "<id>", "<other>"


def docs_table() -> str:
    """The allow-lists as docs/ARCHITECTURE.md shows them: a fleet of robots ``<id>``
    and ``<other>`` (standing for every other robot) and a dock ``<id>``;
    tests/test_security.py fails when the document's copy differs."""
    return allowed_keys_table(roles([DOC_ID, DOC_OTHER], [DOC_ID]))
