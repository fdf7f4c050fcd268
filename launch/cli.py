"""The ``cobot`` command: one subcommand per module, imported only when used.

Each subcommand module defines ``HELP: str``,
``add_arguments(parser: argparse.ArgumentParser) -> None`` and
``run(args: argparse.Namespace) -> int``. A :class:`cobot.errors.UsageError`
raised by ``run`` (the one error type for bad arguments and input files)
prints one line and exits 2.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
from collections.abc import Sequence

from cobot.errors import UsageError

#: subcommand -> (module implementing it, one-line help for ``cobot --help``)
COMMANDS: dict[str, tuple[str, str]] = {
    "design": ("cobot.design.cli", "rotor-layout design: evaluate a layout, the Pareto front"),
    "validate": ("launch.validate", "the paper's validation runs, in-process"),
    "router": ("cobot.router", "a Zenoh router for the fleet"),
    "sim": ("sim.server", "the simulator server: the shared MuJoCo world over Zenoh"),
    "agent": ("robot_agent.agent", "one robot's agent process"),
    "dock": ("dock_station.station", "a charging dock's station: reservations, power, status"),
    "observe": ("observer.observer", "watch the fleet in Rerun, live or saved to a recording"),
    "fleet": ("fleet.manager", "the fleet manager: task queries, auction, execution, ledger"),
    "task": ("fleet.dispatch_cli", "submit, list, get, cancel, watch fleet tasks"),
    "secure": ("launch.secure", "credentials, role configs and the router's access control"),
    "run": ("launch.run", "run a fleet scenario end to end and print its summary"),
    "schema": ("launch.schema", "the JSON Schema of every wire message"),
}


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2, no usage dump
        sys.stderr.write(f"cobot: error: {message}\n")
        raise SystemExit(2)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    parser = _Parser(prog="cobot", description="Space CoBot fleet framework")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, (module_name, help_text) in COMMANDS.items():
        if name != command:  # only the chosen command's module is imported
            sub.add_parser(name, help=help_text)
            continue
        module = importlib.import_module(module_name)
        p = sub.add_parser(
            name, help=getattr(module, "HELP", None), description=getattr(module, "HELP", None)
        )
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = argv[0] if argv and argv[0] in COMMANDS else None
    parser = build_parser(command)
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except UsageError as exc:
        sys.stderr.write(f"cobot {args.command}: error: {exc}\n")
        return 2
    except KeyboardInterrupt as exc:  # Ctrl-C, or launch.stopping's SIGTERM before a run began
        return 128 + int(getattr(exc, "signum", signal.SIGINT))


if __name__ == "__main__":
    raise SystemExit(main())
