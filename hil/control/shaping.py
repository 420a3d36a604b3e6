"""Shaping a lateral request into one the steer limits can follow.

A ``LAT_REQUEST`` asks for a quintic move of the lateral target by ``span``
metres in ``duration`` seconds (:mod:`hil.control.reference`). At speed ``V`` a path
curvature ``kappa`` needs a road-wheel angle of about ``(l + K_us V^2) kappa``
(steady state: wheelbase ``l``, understeer gradient ``K_us``; Rajamani 2006,
eq. 3.15), and the path's curvature is its lateral acceleration over ``V^2``.
The quintic's largest lateral acceleration is ``10/sqrt(3) span / T^2`` and its
largest jerk ``60 span / T^3``, so a move of ``span`` in ``T`` seconds needs at
its peak about

    angle  = k(V) * 5.77 span / T^2        k(V) = l / V^2 + K_us   (rad per m/s^2)
    rate   = k(V) * 60 span / T^3

on top of what the road's own curvature takes. A request whose peak exceeds
the limits is stretched in time until it fits; a target offset beyond the
output limit on ``e_yL`` is brought inside it; a request that no duration can
fit (the bend already takes nearly all of the steer) is refused. Each of these
is reported (``CTRL_STATUS.Limited``), so that an HMI can ask the driver to take
over. Pure functions, no state.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from hil.control.vehicle import VehicleParams

#: The quintic's largest |d^2 tau^3 (10 - 15 tau + 6 tau^2) / d tau^2| and
#: |d^3 ... / d tau^3|: peak lateral acceleration and jerk per metre of span
#: for a one-second move.
PEAK_ACCEL_PER_M = 10.0 / math.sqrt(3.0)
PEAK_JERK_PER_M = 60.0

#: A request may ask up to this multiple of the angle limit at its peak before
#: it is stretched. The paper's own second lane change (7 m in 5 s at 30 m/s)
#: asks 1.09 times the paper's 0.007 rad and is followed within 0.1 m (the
#: MPC saturates for a second and catches up: `hil paper`); 1.5 times (3.5 m in
#: 3 s) left the car 1.8 m behind its reference (measured with `hil demo`).
ANGLE_MARGIN = 1.1
#: The same for the rate limit, which the estimate above follows less closely
#: (the steer leads the path): no allowance beyond the limit.
RATE_MARGIN = 1.0
#: A target offset is kept this far inside the output limit on e_yL, so that
#: the tracking error around it does not reach the limit.
OFFSET_MARGIN_M = 0.25
#: A manoeuvre needs at least this share of the angle limit left over by the
#: road's curvature, else it is refused.
MIN_FREE_ANGLE_SHARE = 0.2
#: The longest a manoeuvre may be stretched to (the DBC's Duration range).
MAX_DURATION_S = 60.0


class SteerLimits(NamedTuple):
    """What the steering allows, and the output limit on ``e_yL``."""

    angle_rad: float  #: |road-wheel angle|
    rate_rps: float  #: |road-wheel angle rate|, rad/s
    offset_m: float  #: |e_yL| the controller keeps to (its output limit)


class Shaped(NamedTuple):
    offset_m: float  #: the target offset to follow
    duration_s: float  #: the duration to follow it in
    limited: bool  #: the request was changed (or refused) to fit the limits
    refused: bool  #: no duration fits: keep the current target
    why: str  #: what was changed, for the log; empty when nothing was


def min_duration_s(span_m: float, k: float, free_angle_rad: float, rate_rps: float) -> float:
    """The shortest quintic of ``span_m`` whose peak angle and rate fit."""
    span = abs(span_m)
    by_angle = math.sqrt(PEAK_ACCEL_PER_M * span * k / (ANGLE_MARGIN * free_angle_rad))
    by_rate = (PEAK_JERK_PER_M * span * k / (RATE_MARGIN * rate_rps)) ** (1.0 / 3.0)
    return max(by_angle, by_rate)


def shape(
    offset_m: float,
    duration_s: float,
    start_m: float,
    speed_mps: float,
    curvature_1pm: float,
    vehicle: VehicleParams,
    limits: SteerLimits,
) -> Shaped:
    """Fit the request "move to ``offset_m`` (from the lane centre, positive to
    the left) in ``duration_s``", starting from the target ``start_m`` (same
    convention), to ``limits`` at ``speed_mps`` on a bend of ``curvature_1pm``."""
    why = []
    largest = limits.offset_m - OFFSET_MARGIN_M
    if abs(offset_m) > largest:
        why.append(f"offset {offset_m:.2f} m brought to the output limit {math.copysign(largest, offset_m):.2f} m")
        offset_m = math.copysign(largest, offset_m)
    span = offset_m - start_m
    if span == 0.0:
        return Shaped(offset_m, duration_s, bool(why), False, "; ".join(why))
    free = limits.angle_rad - vehicle.road_angle(speed_mps, curvature_1pm)
    shortest = (
        min_duration_s(span, vehicle.steer_per_accel(speed_mps), free, limits.rate_rps)
        if free >= MIN_FREE_ANGLE_SHARE * limits.angle_rad
        else math.inf
    )
    if shortest > MAX_DURATION_S:
        reason = f"refused: a {span:+.2f} m move at {speed_mps:.1f} m/s does not fit the steer limits"
        return Shaped(start_m, duration_s, True, True, reason)
    if duration_s < shortest:
        why.append(f"duration {duration_s:.2f} s stretched to {shortest:.2f} s to fit the steer limits")
        duration_s = shortest
    return Shaped(offset_m, duration_s, bool(why), False, "; ".join(why))
