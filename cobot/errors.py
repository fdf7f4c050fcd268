"""Errors that reach the user as one clear line."""

from __future__ import annotations


class UsageError(ValueError):
    """A bad command-line argument or input file; the CLI prints it and exits 2.

    The message names the argument, e.g. ``--phi: expected 6 angles, got 5``.
    """
