"""``cobot schema``: the JSON Schema of every wire message, from :mod:`cobot.wire`.

The checked-in copy is ``docs/schema/wire.schema.json`` (a test fails when it
differs from the code): regenerate it with ``cobot schema --out
docs/schema/wire.schema.json`` after changing a message.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from cobot import wire

HELP = "write the JSON Schema of every wire message (docs/schema/wire.schema.json)"
#: Where the repository keeps it.
SCHEMA_PATH = Path(__file__).resolve().parent.parent / "docs" / "schema" / "wire.schema.json"


def render() -> str:
    """The schema as the checked-in file holds it (sorted keys, 2-space indent)."""
    return json.dumps(wire.json_schema(), indent=2, sort_keys=True) + "\n"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--out", metavar="PATH", default="-", help="file to write (default - : standard output)"
    )
    p.add_argument(
        "--check",
        metavar="PATH",
        help="do not write: exit 1 if PATH differs from the code's schema",
    )


def run(args: argparse.Namespace) -> int:
    text = render()
    if args.check:
        path = Path(args.check)
        if not path.is_file() or path.read_text() != text:
            sys.stderr.write(f"cobot schema: {path} differs from the code; regenerate it\n")
            return 1
        return 0
    if args.out == "-":
        sys.stdout.write(text)
    else:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    return 0
