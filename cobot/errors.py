"""Errors that reach the user as one clear line."""

from __future__ import annotations

import math


class UsageError(ValueError):
    """A bad command-line argument or input file; the CLI prints it and exits 2.

    The message names the argument, e.g. ``--phi: expected 6 angles, got 5``.
    """


def check_number_flag(value: object, flag: str, allow_zero: bool = False) -> None:
    """Raise :class:`UsageError` naming ``flag`` unless ``value`` is a finite number
    ``> 0`` (``>= 0`` with ``allow_zero``)."""
    ok = (
        isinstance(value, (int, float))
        and not isinstance(value, bool)
        and math.isfinite(value)
        and (value >= 0 if allow_zero else value > 0)
    )
    if not ok:
        bound = ">= 0" if allow_zero else "> 0"
        raise UsageError(f"{flag}: expected a finite number {bound}, got {value!r}")
