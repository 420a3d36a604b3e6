"""LAT_REQUEST turned into the reference the MPC previews: each new request
shaped to what the steer limits can do (:mod:`hil.control.shaping`), a refused
one tried again as the planner repeats it, and ``CTRL_STATUS.Limited`` while
the limits cannot follow (a shaped or refused request, a steer saturated too
long, a car too far off its reference): the take-over request of an HMI. Pure: time comes in as an argument."""

from __future__ import annotations

import logging
import math

import numpy as np

from hil.control.reference import TargetFollower
from hil.control.shaping import SteerLimits, shape
from hil.control.vehicle import VehicleParams
from hil.wire.frames import LatRequest

log = logging.getLogger(__name__)

#: The steer at its angle limit this long: the road or the request asks for
#: more than the limits give. The paper's own lane change saturates for 1.5 s
#: and is followed within 0.1 m (`hil paper`): that is no reason to call the driver.
SATURATED_S = 2.0
#: The car this far from its reference now (the estimated e_yL against the
#: next point of the preview): it is not following, whatever the reason.
#: Below the 0.5 m a driver must be warned by, with room for what the
#: camera's latency hides of the error (`campaigns/robust.toml`).
TRACKING_ERROR_M = 0.4
#: ... or where the plan, within the limits, foresees it over the horizon:
#: the 0.5 m itself, as the warning comes a horizon ahead. (At 0.4 m a plan
#: that foresaw it for a tick raised false alarms on runs that kept within
#: 0.35 m: `campaigns/envelope.toml`.)
FORESEEN_ERROR_M = 0.5
#: Limited stays on this long after its last reason has gone, so that an
#: error about the threshold does not flicker the take-over request.
HOLD_S = 1.0
SATURATION_SHARE = 0.999  #: |steer| at this share of the limit counts as at it


class LateralRequests:
    def __init__(self, vehicle: VehicleParams, limits: SteerLimits, min_speed_mps: float) -> None:
        self.vehicle = vehicle
        self.limits = limits
        self.min_speed_mps = min_speed_mps  #: shaping assumes no lower speed (the slowest needs the most steer)
        self.target = TargetFollower()
        self._request: LatRequest | None = None  #: the last one acted on, as received
        self._shaped_until_s = -math.inf
        self._refused = False
        self._cannot_follow = ""  #: why the plan cannot follow, while it cannot
        self._held_until_s = -math.inf  #: Limited for a reason that has gone, until then
        self._saturated_since_s: float | None = None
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

    def following(
        self, t_s: float, steer_rad: float, tracking_error_m: float, slack: bool, foreseen_m: float = 0.0
    ) -> str:
        """Why the car cannot follow at ``t_s`` ("" if it can): the plan leaves
        its output limits (``slack``), the steer has stayed at its limit for
        ``SATURATED_S``, or the car is ``TRACKING_ERROR_M`` off its reference
        now (``tracking_error_m``), or ``FORESEEN_ERROR_M`` in the plan
        (``foreseen_m``, the largest error it foresees: non-finite is no plan
        to judge by)."""
        if abs(steer_rad) >= SATURATION_SHARE * self.limits.angle_rad:
            if self._saturated_since_s is None:
                self._saturated_since_s = t_s
        else:
            self._saturated_since_s = None
        if slack:
            return "the steer limits cannot keep the output limits: the plan leaves them"
        if self._saturated_since_s is not None and t_s - self._saturated_since_s >= SATURATED_S:
            return f"the steer has been at its limit for {SATURATED_S:g} s"
        if abs(tracking_error_m) >= TRACKING_ERROR_M:
            return f"the car is {abs(tracking_error_m):.2f} m off its reference"
        if math.isfinite(foreseen_m) and foreseen_m >= FORESEEN_ERROR_M:
            return f"the plan foresees the car {foreseen_m:.2f} m off its reference"
        return ""

    def not_steering(self) -> None:
        """No plan this cycle: the saturation clock starts again with the next."""
        self._saturated_since_s = None

    def report(self, t_s: float, cannot_follow: str) -> bool:
        """``CTRL_STATUS.Limited`` at ``t_s``: a request refused or shaped (while
        its manoeuvre lasts), or the car cannot follow (``cannot_follow``, its
        reason) or could not within the last ``HOLD_S``, whatever the
        controller's state since. Each episode of a reason is logged once
        (one within a held Limited too)."""
        if cannot_follow:
            self._held_until_s = t_s + HOLD_S
        limited = self._refused or t_s < self._shaped_until_s or t_s < self._held_until_s
        if cannot_follow and not self._cannot_follow:
            log.warning("cannot follow: %s", cannot_follow)
        self._cannot_follow = cannot_follow
        if limited != self.limited:
            log.log(logging.WARNING if limited else logging.INFO, "limited %s", "on" if limited else "off")
        self.limited = limited
        return limited
