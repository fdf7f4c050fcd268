"""The scenarios the fleet tests share: a module with robots r1.. in a row at 1 m
height and the payloads box1 (2 kg) and crate (12 kg) or none."""

from __future__ import annotations

_HEAD = """
name = "{name}"
[world]
module_min_m = [-4.0, -3.0, -1.0]
module_max_m = [4.0, 3.0, 5.0]
"""
_ROBOTS = (
    """[[robots]]
id = "r1"
position_m = [0.0, 0.0, 1.0]
""",
    """[[robots]]
id = "r2"
position_m = [2.0, 0.0, 1.0]
""",
    """[[robots]]
id = "r3"
position_m = [-2.0, 0.0, 1.0]
""",
)
PAYLOADS = """[[payloads]]
id = "box1"
mass_kg = 2.0
radius_m = 0.15
position_m = [1.0, 1.5, 1.0]
[[payloads]]
id = "crate"
mass_kg = 12.0
radius_m = 0.15
position_m = [1.0, -1.5, 1.0]
"""


def fleet_scenario(name: str, robots: int = 3, payloads: bool = True) -> str:
    """The scenario TOML ``name`` with the first ``robots`` robots (1 to 3), and the
    payloads box1 and crate unless ``payloads`` is False."""
    return _HEAD.format(name=name) + "".join(_ROBOTS[:robots]) + (PAYLOADS if payloads else "")
