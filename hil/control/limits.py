"""Actuator limits: pure, stateless, applied to every command whatever the solver says."""

from __future__ import annotations

import math


def limit_steer(u_rad: float, u_prev_rad: float, u_max_rad: float, du_max_rad: float) -> float:
    """Clamp a steer request to ``|u| <= u_max`` and ``|u - u_prev| <= du_max``.

    Where both cannot hold, the rate limit wins: a previous command beyond an
    angle limit that has just tightened (with speed, by the lateral-acceleration
    limit) is brought inside it at the rate limit, never in one step.
    A non-finite request holds the previous command, so no NaN or Inf ever
    leaves; a non-finite previous command is treated as 0 (centre).
    """
    if not math.isfinite(u_prev_rad):
        u_prev_rad = 0.0
    if not math.isfinite(u_rad):
        u_rad = u_prev_rad
    u = min(max(u_rad, -u_max_rad), u_max_rad)
    return min(max(u, u_prev_rad - du_max_rad), u_prev_rad + du_max_rad)


def limit_steer_about(u_rad: float, u_prev_rad: float, centre_rad: float, u_max_rad: float, du_max_rad: float) -> float:
    """:func:`limit_steer` about ``centre_rad`` instead of zero: the angle limit
    is ``|u - centre| <= u_max``, where ``centre`` is the command that steers
    the road wheels straight ahead (minus a steering offset learnt online)."""
    return centre_rad + limit_steer(u_rad - centre_rad, u_prev_rad - centre_rad, u_max_rad, du_max_rad)
