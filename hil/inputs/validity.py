"""The controller's input checks: a receive monitor per message
(:mod:`hil.wire.receive`), the checks across messages that physics allows
(yaw rate against lateral acceleration, a speed that cannot jump, a stuck
sensor), and the verdict that gates steering.

Time comes in as ``t_ns``; nothing here reads a clock.
"""

from __future__ import annotations

import itertools
from collections import deque
from dataclasses import dataclass
from typing import NamedTuple

from hil.tables import Bound, check_bounds
from hil.wire.codec import Decoded
from hil.wire.matrix import CanMatrix
from hil.wire.receive import MessageMonitor, Reason

#: Two steps of VEH_SPEED's resolution (0.01 m/s): quantisation, not acceleration.
SPEED_RESOLUTION_MPS = 0.02

#: Messages the controller must have, valid, before it may steer.
REQUIRED = ("CAM_LANE", "IMU", "VEH_SPEED", "EPS_STATUS")


def input_code(name: str, reason: Reason) -> int:
    """``CTRL_STATUS.Reason`` for a required input that is not valid:
    ``16 * (its index in REQUIRED) + reason`` (0-59; the controller's own codes are 60-63)."""
    return 16 * REQUIRED.index(name) + int(reason)


@dataclass(frozen=True)
class ValidityConfig:
    """Thresholds of the receive checks."""

    #: A message times out this many cycle times after its last good frame.
    #: 2.5 detects a 10 ms message within two missed periods plus jitter.
    timeout_cycles: float = 2.5
    #: Largest accepted counter step (3: up to two lost frames in a row).
    max_delta_counter: int = 3
    #: Consecutive good frames needed to clear a fault.
    recover_frames: int = 3
    #: |a_y - Vx * yaw_rate| allowed before the IMU is implausible, m/s^2:
    #: this, or ``sideslip_rate_rps`` times the speed if more. The
    #: steady-state relation a_y = Vx r ignores dv_y/dt: below 1 m/s^2 in a
    #: lane change, but 2.24 m/s^2 measured when the controller turns round a
    #: car heading 0.05 rad off the lane at 40 m/s (campaigns/envelope_start.toml;
    #: 2.0 let it go there).
    yaw_accel_tolerance_mps2: float = 3.0
    #: dv_y/dt is Vx times the rate the sideslip angle changes, so it grows
    #: with speed: on a car the controller was not told about, the fault-free
    #: runs of campaigns/robust.toml show |a_y - Vx r| up to 1.05 m/s^2 at
    #: 15 m/s and 4.05 at 35 (tyres x0.7, loaded, a camera 150 ms late: the
    #: sideslip changing at 0.116 rad/s), which a fixed 3 took for a wrong
    #: yaw rate and let go of the car. 0.18 is that with half again as margin.
    #: A yaw rate wrong by more than 0.18 rad/s (3/Vx below 17 m/s) is still
    #: caught here, where 3/Vx alone caught 0.086 rad/s at 35 m/s. A sudden
    #: error of 0.04 rad/s is the estimator's innovation gate's; a bias or a
    #: slow drift between the two, which the filter absorbs, neither sees.
    sideslip_rate_rps: float = 0.18
    #: Below this speed a_y and Vx r are too small to compare, m/s.
    plausibility_min_speed_mps: float = 5.0
    #: A stuck sensor: over this many camera frames the heading error must move
    #: as the IMU's yaw rate says (within ``turning_rps``); if it does not and
    #: the camera's heading or the IMU's yaw rate did not change at all, that
    #: one is stuck. 0.02 rad/s is 3 standard deviations of the heading rate a
    #: camera with 0.5 mrad of noise shows over 100 ms.
    stuck_frames: int = 10
    turning_rps: float = 0.02

    #: A speed that changes faster than this between two frames is implausible:
    #: full braking on dry asphalt is about 10 m/s^2.
    max_accel_mps2: float = 15.0

    def __post_init__(self) -> None:
        check_bounds(self, VALIDITY_BOUNDS, "validity")


VALIDITY_BOUNDS = {
    "timeout_cycles": Bound(1.5, 5.0, "cycle times; 5 is four missed periods of data steered on"),
    "max_delta_counter": Bound(1, 7, "half the 4-bit counter: beyond, an old frame's counter looks new", integer=True),
    "recover_frames": Bound(1, 100, "good frames in a row to clear a fault", integer=True),
    "yaw_accel_tolerance_mps2": Bound(0.1, 5.0, "m/s^2; beyond, the check no longer sees a wrong sensor in town"),
    "sideslip_rate_rps": Bound(0.0, 0.3, "rad/s; beyond, a yaw rate 0.3 rad/s wrong passes at any speed"),
    "plausibility_min_speed_mps": Bound(0.0, 10.0, "m/s"),
    "stuck_frames": Bound(2, 100, "camera frames in the stuck-sensor window", integer=True),
    "turning_rps": Bound(1e-4, 0.2, "rad/s"),
    "max_accel_mps2": Bound(5.0, 30.0, "m/s^2; a car brakes at about 10"),
}


class Verdict(NamedTuple):
    valid: bool  #: every required message valid: the controller may steer
    reasons: tuple[tuple[str, Reason], ...]  #: the invalid messages, in REQUIRED order then the rest

    @property
    def first(self) -> tuple[str, Reason] | None:
        return self.reasons[0] if self.reasons else None


class InputMonitor:
    """All receive monitors of the controller, and the aggregate verdict."""

    def __init__(self, matrix: CanMatrix, config: ValidityConfig = ValidityConfig(), names=None) -> None:
        names = tuple(names) if names is not None else (*REQUIRED, "LAT_REQUEST")
        self.config = config
        self.monitors = {
            n: MessageMonitor(
                n,
                matrix[n].cycle_ns,
                timeout_cycles=config.timeout_cycles,
                max_delta_counter=config.max_delta_counter,
                recover_frames=config.recover_frames,
            )
            for n in names
        }
        self._required = tuple(n for n in REQUIRED if n in self.monitors)
        # (camera heading, IMU yaw rate, yaw rate relative to the road, t_ns) at the last camera frames
        self._window: deque[tuple[float, float, float, int]] = deque(maxlen=config.stuck_frames + 1)
        self._turned = 0.0  #: the heading change the IMU says over the window: sum of relative rate * dt, rad
        self._last_speed: tuple[float, int] | None = None  #: (speed, t_ns) of the last VEH_SPEED frame
        #: The largest |a_y - Vx r| compared, m/s^2, and over the tolerance at
        #: its speed: what the tolerance must leave room for (campaign figures).
        self.peak_yaw_accel_residual_mps2 = 0.0
        self.peak_yaw_accel_share = 0.0

    def on_frame(self, decoded: Decoded, t_ns: int) -> Reason | None:
        """Route one decoded frame; ``None`` if it is not an input of ours."""
        monitor = self.monitors.get(decoded.name) if decoded.name is not None else None
        if monitor is None:
            return None
        reason = monitor.on_frame(decoded, t_ns)
        if reason is Reason.OK:
            if decoded.name == "VEH_SPEED":
                self._check_speed_step(decoded.record.speed_mps, t_ns)
            if decoded.name in ("IMU", "VEH_SPEED"):
                self._check_yaw_against_accel()
            if decoded.name == "CAM_LANE" and "IMU" in self.monitors and "VEH_SPEED" in self.monitors:
                self._check_stuck(decoded.record, t_ns)
        return reason

    @property
    def dropped(self) -> int:
        """Frames on our IDs that were not their sender's (wrong CRC or length)."""
        return sum(m.dropped for m in self.monitors.values())

    @property
    def not_authentic(self) -> int:
        """Frames on our IDs whose MAC did not verify (an authenticated matrix)."""
        return sum(m.not_authentic for m in self.monitors.values())

    def status(self, name: str, t_ns: int) -> Reason:
        return self.monitors[name].status(t_ns)

    def blame(self, name: str) -> None:
        """A check beyond the message's own (the estimator's model) found its latest record implausible."""
        self.monitors[name].mark_implausible()

    def latest(self, name: str):
        return self.monitors[name].latest

    def _check_speed_step(self, speed_mps: float, t_ns: int) -> None:
        """A car's speed cannot jump: from 30 to 0 m/s between two 20 ms frames
        is not a car braking but a wrong value (which, believed, would steer
        with the model of another speed)."""
        previous, self._last_speed = self._last_speed, (speed_mps, t_ns)
        if previous is None:
            return
        dt_s = (t_ns - previous[1]) * 1e-9
        if abs(speed_mps - previous[0]) > self.config.max_accel_mps2 * dt_s + SPEED_RESOLUTION_MPS:
            self.monitors["VEH_SPEED"].mark_implausible()

    def _check_yaw_against_accel(self) -> None:
        imu = self.monitors["IMU"].latest if "IMU" in self.monitors else None
        speed = self.monitors["VEH_SPEED"].latest if "VEH_SPEED" in self.monitors else None
        if imu is None or speed is None or speed.speed_mps < self.config.plausibility_min_speed_mps:
            return
        v = speed.speed_mps
        residual = abs(imu.lat_accel_mps2 - v * imu.yaw_rate_rps)
        tolerance = max(self.config.yaw_accel_tolerance_mps2, self.config.sideslip_rate_rps * v)
        self.peak_yaw_accel_residual_mps2 = max(self.peak_yaw_accel_residual_mps2, residual)
        self.peak_yaw_accel_share = max(self.peak_yaw_accel_share, residual / tolerance)
        if residual > tolerance:
            self.monitors["IMU"].mark_implausible()

    def _check_stuck(self, lane, t_ns: int) -> None:
        """The camera's heading error must change as the IMU says the car turns
        relative to the road: d(e_psi)/dt = -(r - Vx kappa) (eq. 1, row 3).
        Over ``stuck_frames`` camera frames, if it does not, and one of the two
        did not change at all (bit for bit), that one is stuck. The frames'
        own times count, not the nominal period: a lost frame (a tolerated
        counter step) must not make a car that turns look stuck."""
        imu, speed = self.monitors["IMU"].latest, self.monitors["VEH_SPEED"].latest
        if imu is None or speed is None:
            return
        window = self._window
        relative = imu.yaw_rate_rps - speed.speed_mps * lane.curvature_1pm
        # Each interval's turn by the trapezoid of its two frames' rates: with
        # the rate of one end only, a step in curvature between two frames (a
        # bend entered without a transition curve) left Vx dkappa Tc unexplained,
        # 3 mrad at 6 m/s into R = 20 m, more than the tolerance.
        if len(window) == window.maxlen:  # the turn between window[0] and window[1] leaves the sum
            self._turned -= 0.5 * (window[0][2] + window[1][2]) * (window[1][3] - window[0][3]) * 1e-9
        if window:  # (the window never empties: _turned starts at 0 once)
            self._turned += 0.5 * (window[-1][2] + relative) * (t_ns - window[-1][3]) * 1e-9
        window.append((lane.heading_err_rad, imu.yaw_rate_rps, relative, t_ns))
        if len(window) < window.maxlen:
            return
        span_s = (window[-1][3] - window[0][3]) * 1e-9
        unexplained = abs(window[-1][0] - window[0][0] + self._turned)
        if span_s <= 0.0 or unexplained <= self.config.turning_rps * span_s:
            return
        # What the trapezoid cannot know: where inside an interval its rate
        # changed (half the change, over the interval). A step into R = 20 m
        # at 7.5 m/s on the nonlinear plant left 2 mrad after the trapezoid;
        # a stuck sensor's rate does not change, so it adds nothing there.
        unknown = sum(abs(b[2] - a[2]) * (b[3] - a[3]) for a, b in itertools.pairwise(window)) * 0.5e-9
        if unexplained <= self.config.turning_rps * span_s + unknown:
            return
        if all(w[0] == window[0][0] for w in window):
            self.monitors["CAM_LANE"].mark_implausible()
        elif all(w[1] == window[0][1] for w in window):
            self.monitors["IMU"].mark_implausible()

    def verdict(self, t_ns: int) -> Verdict:
        bad = []
        for name, monitor in self.monitors.items():
            reason = monitor.status(t_ns)
            if reason is not Reason.OK:
                bad.append((name, reason))
        required_bad = [b for b in bad if b[0] in self._required]
        ordered = tuple(required_bad + [b for b in bad if b[0] not in self._required])
        return Verdict(not required_bad, ordered)
