"""The robots' reference motion as every process counts it: the defaults of the
agents' reference trajectory and its rest-to-rest time.

The autopilot (``robot_agent``) flies goals on a bang-coast-bang reference limited
to a share of the attainable force and a cruise speed; the agents' bids
(``robot_agent.bidding``) and the fleet's telepresence lead (``fleet.plan``) time
moves with the same formula. It lives here so that all three use one copy.
"""

from __future__ import annotations

import math

#: Share of the attainable force ``F_max`` the reference may use (the rest is for
#: feedback and the safety filter).
REFERENCE_TRAJECTORY_MARGIN = 0.5
#: Cruise speed cap of the reference, m/s.
REFERENCE_MAX_SPEED_M_S = 0.5


def move_time_s(distance_m: float, accel_m_s2: float, max_speed_m_s: float) -> tuple[float, float]:
    """Rest-to-rest minimum time over ``distance_m`` under ``|a| <= accel``, ``|v| <= vmax``.

    Parameters
    ----------
    distance_m : the straight-line distance, m (its sign is ignored).
    accel_m_s2 : the acceleration bound, m/s^2 (> 0).
    max_speed_m_s : the speed cap, m/s (> 0).

    Returns
    -------
    (total_s, thrusting_s) : the move's duration and the part spent accelerating
        or braking (s).
    """
    d = abs(float(distance_m))
    if d == 0.0:
        return 0.0, 0.0
    if d <= max_speed_m_s**2 / accel_m_s2:  # triangle: never reaches the cap
        t = 2.0 * math.sqrt(d / accel_m_s2)
        return t, t
    ramp = max_speed_m_s / accel_m_s2
    return d / max_speed_m_s + ramp, 2.0 * ramp
