"""A piecewise-linear path in time: where a crew member is, and how fast it moves.

One function for everyone who follows such a path: the scenario's
:class:`cobot.scenario.CrewSpec` (and through it the fleet's predictions) and
the simulator's crew bodies, so that the manager predicts a crew member with the
same code the simulator moves it with.

Boundaries (tested in ``tests/test_scenario.py``):

- before the first time: at the first point, at rest;
- on a segment ``t_k <= t < t_{k+1}``: linear interpolation, moving with that
  segment's slope (the velocity is right-continuous: at a waypoint it is the
  velocity of the segment that starts there, which is where the body goes next);
- at or after the last time: at the last point, at rest; with ``loop``, a time
  ``t >= t_last`` is taken modulo the period ``t_last - t_first`` (at
  ``t_last`` exactly the next lap starts: the first point, moving with the first
  segment's slope).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence

from cobot.vec3 import V3

_REST: V3 = (0.0, 0.0, 0.0)


def path_state(
    times_s: Sequence[float], points_m: Sequence[V3], loop: bool, t_s: float
) -> tuple[V3, V3]:
    """Position (m) and velocity (m/s) on a piecewise-linear path at time ``t_s``.

    Parameters
    ----------
    times_s : (K,) strictly increasing times (s), K >= 1.
    points_m : (K,) points ``(x, y, z)`` (m, world frame), one per time.
    loop : repeat the path after its last time (period ``times_s[-1] - times_s[0]``).
    t_s : the time (s).

    Returns
    -------
    ``(position, velocity)``, each a 3-tuple of floats (see the module docstring
    for the boundaries).
    """
    t0, tn = times_s[0], times_s[-1]
    if loop and tn > t0 and t_s >= tn:
        t_s = t0 + math.fmod(t_s - t0, tn - t0)
    if len(times_s) == 1 or t_s < t0:
        return tuple(points_m[0]), _REST  # type: ignore[return-value]
    if t_s >= tn:
        return tuple(points_m[-1]), _REST  # type: ignore[return-value]
    k = bisect.bisect_right(times_s, t_s) - 1
    ta, tb = times_s[k], times_s[k + 1]
    a, b = points_m[k], points_m[k + 1]
    f = (t_s - ta) / (tb - ta)
    span = tb - ta
    pos = (a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), a[2] + f * (b[2] - a[2]))
    vel = ((b[0] - a[0]) / span, (b[1] - a[1]) / span, (b[2] - a[2]) / span)
    return pos, vel
