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


def leg_time_limit_s(
    distance_m: float,
    accel_m_s2: float,
    max_speed_m_s: float = REFERENCE_MAX_SPEED_M_S,
    factor: float = 2.0,
    slack_s: float = 10.0,
) -> float:
    """A leg's time limit from its planned rest-to-rest time (instead of a fixed 120 s).

    ``factor * T + slack_s`` with ``T`` = :func:`move_time_s` over ``distance_m``: room
    for the safety filter's detours and the settle, yet a leg that takes twice its
    plan is over long before the battery is (a blocked leg is diagnosed sooner:
    ``robot_agent.blocked``).

    Parameters
    ----------
    distance_m : the leg's straight-line length, m.
    accel_m_s2, max_speed_m_s : the reference's acceleration bound and speed cap.
    factor : multiple of the planned time allowed (>= 1).
    slack_s : fixed allowance on top (settling, alignment), s (>= 0).

    Raises
    ------
    ValueError for a factor below 1, a negative slack or bounds that are not > 0.
    """
    if not (factor >= 1 and slack_s >= 0 and accel_m_s2 > 0 and max_speed_m_s > 0):
        raise ValueError(
            f"leg_time_limit_s: factor {factor} >= 1, slack_s {slack_s} >= 0 and positive "
            f"bounds ({accel_m_s2}, {max_speed_m_s}) required"
        )
    return factor * move_time_s(distance_m, accel_m_s2, max_speed_m_s)[0] + slack_s
