"""LAT_REQUEST turned into the reference the MPC previews: each new request
shaped to what the steer limits can do (:mod:`hil.control.shaping`), a refused
one tried again as the planner repeats it, and ``CTRL_STATUS.Limited`` while
the limits cannot follow. Pure: time comes in as an argument."""

from __future__ import annotations

import logging
import math

import numpy as np

from hil.control.reference import TargetFollower
from hil.control.shaping import SteerLimits, shape
from hil.control.vehicle import VehicleParams
from hil.wire.frames import LatRequest

log = logging.getLogger(__name__)


class LateralRequests:
    def __init__(self, vehicle: VehicleParams, limits: SteerLimits, min_speed_mps: float) -> None:
        self.vehicle = vehicle
        self.limits = limits
        self.min_speed_mps = min_speed_mps  #: shaping assumes no lower speed (the slowest needs the most steer)
        self.target = TargetFollower()
        self._request: LatRequest | None = None  #: the last one acted on, as received
        self._shaped_until_s = -math.inf
        self._refused = False
        self._cannot_follow = False
        self.limited = False  #: CTRL_STATUS.Limited

    def take(self, request: LatRequest, t_s: float, speed_mps: float | None, curvature_1pm: float) -> None:
        """Follow ``request`` (received at ``t_s``, while its message is valid)."""
        if request == self._request and not self._refused:
            return  # repeated every 100 ms (a refused one is tried again: the bend may have ended)
        again = request == self._request
        self._request = request
        shaped = shape(
            request.target_offset_m,
            request.duration_s,
            -self.target.lateral_at(t_s),
            max(speed_mps if speed_mps is not None else 0.0, self.min_speed_mps),
            curvature_1pm,
            self.vehicle,
            self.limits,
        )
        if shaped.why and not (again and shaped.refused):  # a refusal is logged once
            log.warning("LAT_REQUEST %.3f m in %.2f s: %s", request.target_offset_m, request.duration_s, shaped.why)
        self._refused = shaped.refused
        if shaped.refused:
            return
        self._shaped_until_s = t_s + shaped.duration_s if shaped.limited else -math.inf
        if self.target.request(shaped.offset_m, shaped.duration_s, t_s):
            log.info("new lateral target %.3f m over %.2f s", shaped.offset_m, shaped.duration_s)

    def outputs(self, t_s: np.ndarray, speed_mps: float, lookahead_m: float) -> np.ndarray:
        """The output references at the times ``t_s`` (see :meth:`TargetFollower.outputs`)."""
        return self.target.outputs(t_s, speed_mps, lookahead_m)

    def report(self, t_s: float, cannot_follow: bool) -> bool:
        """``CTRL_STATUS.Limited`` at ``t_s``: a request refused or shaped (while
        its manoeuvre lasts), or a plan that must leave its output limits
        (``cannot_follow``). Logged once per episode."""
        limited = self._refused or t_s < self._shaped_until_s or cannot_follow
        if cannot_follow and not self._cannot_follow:
            log.warning("the steer limits cannot keep the output limits: the plan leaves them")
        self._cannot_follow = cannot_follow
        if limited != self.limited:
            log.log(logging.WARNING if limited else logging.INFO, "limited %s", "on" if limited else "off")
        self.limited = limited
        return limited
