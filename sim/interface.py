"""The world's interface under its older name: :class:`sim.api.WorldAPI` is the one
Protocol (with its value types); ``SimWorld`` is that same class, kept for imports.
"""

from __future__ import annotations

from sim.api import WorldAPI

SimWorld = WorldAPI

__all__ = ["SimWorld", "WorldAPI"]
