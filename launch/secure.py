"""``cobot secure init DIR --world SCENARIO``: credentials and Zenoh files for every role.

Writes into DIR (created, mode 0700), every file mode 0600:

* ``router.json5``: the router's listen endpoints, the ``usrpwd`` dictionary and the
  access-control rules (default deny) of :mod:`cobot.security`, from the scenario's
  robot and dock ids; ``credentials.txt``: the dictionary (``user:password``);
* ``<user>.json5`` per role (``sim``, ``agent-<id>``, ``dock-<id>``, ``fleet``,
  ``observer``, ``operator``, ``admin``): client mode, the router's endpoints, the
  role's user and password;
* with ``--tls``: ``tls/ca.pem``, a key and certificate per role (common name = the
  user) and the router's (subject names = the listen hosts), made by ``openssl``;
  the endpoints are ``tls/...`` and the router asks for the clients' certificates
  (mutual TLS).
* ``roles.json``: user -> file (no secrets), for launchers.

Every process takes its file through ``--zenoh-config`` as before. Passwords are
printed nowhere: the command lists the files only.

The rules are fixed when the router starts: a robot or dock that joins later needs
its id at ``init`` (``--extra-robot ID``, ``--extra-dock ID``) or new files and a
router restart; an agent or dock started with another role's file stops at once
with a clear error and exit 2 (:func:`cobot.security.check_user`).
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import shutil
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cobot import security, wire
from cobot.conventions import DEFAULT_KEY_ROOT
from cobot.errors import UsageError
from cobot.net import DEFAULT_ROUTER_ENDPOINT, check_endpoint
from cobot.scenario import ScenarioError, load_scenario

HELP = "secure a fleet: `cobot secure init DIR --world SCENARIO` writes every role's config"

#: days the generated certificates are valid
CERT_DAYS = 30


@dataclass(frozen=True)
class SecureSet:
    """What :func:`init_dir` wrote: the folder and each user's configuration file."""

    dir: Path
    files: dict[str, Path]  # user -> <user>.json5, and "router"
    connect: tuple[str, ...]

    def config(self, user: str) -> Path:
        try:
            return self.files[user]
        except KeyError:
            raise UsageError(
                f"no role {user!r} in {self.dir} (have {sorted(self.files)})"
            ) from None

    def args(self, user: str) -> list[str]:
        """``--zenoh-config FILE`` of ``user``, for a child's command line."""
        return ["--zenoh-config", str(self.config(user))]


def _write_secret(path: Path, text: str) -> None:
    # Created 0600 from the start: a password never sits in a world-readable file.
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(path, 0o600)


def _tls_swap(endpoint: str) -> str:
    proto, _, rest = endpoint.partition("/")
    if proto not in ("tcp", "tls"):
        raise UsageError(f"--tls: endpoint {endpoint!r} must be tcp/ or tls/")
    return f"tls/{rest}"


def _host(endpoint: str) -> str:
    return endpoint.partition("/")[2].rpartition(":")[0].strip("[]")


def _openssl(*args: str) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise UsageError("--tls needs the `openssl` command")
    res = subprocess.run([exe, *args], capture_output=True, text=True, timeout=60)
    if res.returncode != 0:
        raise UsageError(f"openssl {args[0]} failed: {res.stderr.strip()[:300]}")


def make_tls(dir_: Path, users: list[str], hosts: list[str]) -> dict[str, security.TlsFiles]:
    """A CA, the router's certificate (for ``hosts``) and one per user (CN = user)."""
    d = dir_ / "tls"
    d.mkdir(mode=0o700, exist_ok=True)
    ca_key, ca = d / "ca.key", d / "ca.pem"
    _openssl("ecparam", "-name", "prime256v1", "-genkey", "-noout", "-out", str(ca_key))
    _openssl(
        "req", "-x509", "-new", "-key", str(ca_key), "-out", str(ca), "-days", str(CERT_DAYS),
        "-subj", "/CN=cobot-fleet-ca",
    )  # fmt: skip
    out: dict[str, security.TlsFiles] = {}
    for user in [security.ROUTER_USER, *users]:
        key, csr, cert = d / f"{user}.key", d / f"{user}.csr", d / f"{user}.pem"
        _openssl("ecparam", "-name", "prime256v1", "-genkey", "-noout", "-out", str(key))
        _openssl("req", "-new", "-key", str(key), "-out", str(csr), "-subj", f"/CN={user}")
        names = ["DNS:localhost", *(f"IP:{h}" if h[:1].isdigit() else f"DNS:{h}" for h in hosts)]
        ext = d / f"{user}.ext"
        ext.write_text(f"subjectAltName={','.join(dict.fromkeys(names))}\n")
        _openssl(
            "x509", "-req", "-in", str(csr), "-CA", str(ca), "-CAkey", str(ca_key),
            "-CAcreateserial", "-out", str(cert), "-days", str(CERT_DAYS), "-extfile", str(ext),
        )  # fmt: skip
        csr.unlink()
        ext.unlink()
        for p in (key, cert):
            os.chmod(p, 0o600)
        out[user] = security.TlsFiles(
            ca=str(ca.resolve()), key=str(key.resolve()), cert=str(cert.resolve())
        )
    os.chmod(ca_key, 0o600)
    return out


def init_dir(
    dir_: str | Path,
    scenario_path: str | Path,
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    tls: bool = False,
    key_root: str = DEFAULT_KEY_ROOT,
    lease_ms: int | None = None,
    extra_robots: Sequence[str] = (),
    extra_docks: Sequence[str] = (),
) -> SecureSet:
    """Write every role's files for ``scenario_path`` into ``dir_`` (see the module).

    ``connect``: the endpoints clients use (default the router's default endpoint);
    ``listen``: the router's (default the connect endpoints). ``extra_robots`` and
    ``extra_docks``: ids not in the scenario that may join later (spawned by admin):
    the router's rules are fixed at its start, so a robot without a role cannot fly.

    Raises
    ------
    UsageError
        A bad scenario, endpoint or password setup, naming what was wrong.
    """
    try:
        scenario = load_scenario(scenario_path)
    except (ScenarioError, OSError) as exc:
        raise UsageError(f"--world: {exc}") from None
    connect = [check_endpoint(e, "--connect") for e in (connect or [DEFAULT_ROUTER_ENDPOINT])]
    listen = [check_endpoint(e, "--listen") for e in (listen or connect)]
    if tls:
        connect, listen = [_tls_swap(e) for e in connect], [_tls_swap(e) for e in listen]
    d = Path(dir_)
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    for x in (*extra_robots, *extra_docks):
        try:
            wire.check_id(x, "--extra-robot/--extra-dock")
        except wire.WireError as exc:
            raise UsageError(str(exc)) from None
    all_roles = security.roles(
        [*(r.id for r in scenario.robots), *extra_robots],
        [*(k.id for k in scenario.docks if k.station), *extra_docks],
    )
    passwords = {r.user: secrets.token_urlsafe(24) for r in all_roles}
    router_pw = secrets.token_urlsafe(24)
    certs = make_tls(d, list(passwords), [_host(e) for e in listen]) if tls else {}
    dict_file = (d / "credentials.txt").resolve()
    _write_secret(dict_file, security.dictionary(passwords))
    acl = security.access_control(all_roles, key_root)
    router = security.router_config(
        listen, router_pw, str(dict_file), acl, certs.get(security.ROUTER_USER), lease_ms
    )
    files = {security.ROUTER_USER: d / "router.json5"}
    _write_secret(files[security.ROUTER_USER], security.dumps(router))
    for r in all_roles:
        cfg = security.client_config(
            r.user, passwords[r.user], connect, certs.get(r.user), lease_ms
        )
        files[r.user] = d / r.file
        _write_secret(files[r.user], security.dumps(cfg))
    roles_json = {"connect": connect, "files": {u: p.name for u, p in files.items()}}
    (d / "roles.json").write_text(json.dumps(roles_json, indent=2) + "\n")
    return SecureSet(d, files, tuple(connect))


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="secure_command", metavar="ACTION")
    keys = sub.add_parser("keys", help="print every role's allowed keys (Markdown)")
    keys.add_argument("--world", metavar="SCENARIO", help="with its ids (default placeholders)")
    init = sub.add_parser("init", help="write credentials, role configs and the router's ACL")
    init.add_argument("dir", help="folder for the files (created; keep it private)")
    init.add_argument("--world", required=True, metavar="SCENARIO", help="scenario TOML file")
    init.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"the router's endpoint as clients reach it (default {DEFAULT_ROUTER_ENDPOINT}); "
        "repeatable",
    )
    init.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="the router's listen endpoints (default the --connect ones), e.g. tcp/0.0.0.0:7447",
    )
    init.add_argument("--tls", action="store_true", help="TLS endpoints, mutual, made by openssl")
    init.add_argument("--key-root", default=DEFAULT_KEY_ROOT, metavar="ROOT")
    init.add_argument("--lease-ms", type=int, metavar="MS", help="transport lease of every role")
    init.add_argument(
        "--extra-robot",
        action="append",
        default=[],
        metavar="ID",
        help="a robot id not in the scenario that may join later (repeatable): the ACL is "
        "fixed when the router starts",
    )
    init.add_argument(
        "--extra-dock", action="append", default=[], metavar="ID", help="the same for a dock"
    )


def _keys(world: str | None) -> str:
    if world is None:
        return security.docs_table()
    try:
        scenario = load_scenario(world)
    except (ScenarioError, OSError) as exc:
        raise UsageError(f"--world: {exc}") from None
    robots = [r.id for r in scenario.robots]
    return security.allowed_keys_table(
        security.roles(robots, [k.id for k in scenario.docks if k.station])
    )


def run(args: argparse.Namespace) -> int:
    if args.secure_command == "keys":
        sys.stdout.write(_keys(args.world))
        return 0
    if args.secure_command != "init":
        raise UsageError("expected `cobot secure init DIR --world SCENARIO` or `cobot secure keys`")
    s = init_dir(
        args.dir,
        args.world,
        args.connect,
        args.listen,
        args.tls,
        args.key_root,
        args.lease_ms,
        args.extra_robot,
        args.extra_dock,
    )
    print(f"cobot secure: wrote {len(s.files)} configurations to {s.dir} (files 0600):")
    for user, path in s.files.items():
        print(f"  {user:>14}: --zenoh-config {path}")
    return 0


def for_run(log_dir: str | Path, scenario_path: str | Path, endpoint: str) -> SecureSet:
    """``cobot run --secure``: the files in the run's log folder, the router on
    ``endpoint`` (loopback), every role a client of it."""
    return init_dir(log_dir, scenario_path, connect=[endpoint], listen=[endpoint])
