"""The controller's input checks: a receive monitor per message
(:mod:`hil.wire.receive`), the checks across messages that physics allows
(yaw rate against lateral acceleration, a speed that cannot jump, a stuck
sensor, a yaw rate that drifts off the camera's heading), and the verdict that gates steering.

Time comes in as ``t_ns``; nothing here reads a clock.
"""

from __future__ import annotations

import math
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
    #: A yaw rate drifting off: over this many camera frames (1 s) the heading
    #: error must move as the IMU's yaw rate says within ``drift_rps`` times
    #: the span, once ``heading_lag_s`` times the change of the yaw rate in
    #: the window is allowed for (the camera's heading lags the IMU's rate by
    #: its latency). Measured on a sound car the controller was not told
    #: about (campaigns/gates.toml: the envelope's bias of 0.005 rad/s, a
    #: camera up to 150 ms late, the tightest bends): the mismatch reaches
    #: 0.7 of 12 mrad/s and 0.2 s; these are that with half again as margin.
    #: A bias of 0.02 rad/s is found within a second of steady driving.
    drift_frames: int = 100
    drift_rps: float = 0.014
    heading_lag_s: float = 0.25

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
    "drift_frames": Bound(10, 500, "camera frames in the yaw-rate drift window", integer=True),
    "drift_rps": Bound(0.006, 0.1, "rad/s; at most the envelope's IMU bias of 0.005 rad/s is the car's, not a fault"),
    "heading_lag_s": Bound(0.0, 0.5, "s; a camera later than half a second is broken, not slow"),
    "max_accel_mps2": Bound(5.0, 30.0, "m/s^2; a car brakes at about 10"),
}


class TurnWindow:
    """The last ``frames`` intervals between camera frames: the heading the
    camera saw and how far the IMU says the car turned relative to the road
    meanwhile, a running sum. The frames' own times count, not the nominal
    period: a lost frame (a tolerated counter step) must not make a car that
    turns look stuck. A gap longer than ``longest_gap_ns`` starts it afresh."""

    def __init__(self, frames: int, longest_gap_ns: int | None = None, before: int = 0) -> None:
        #: (camera heading, IMU yaw rate, yaw rate relative to the road, t_ns)
        self.rows: deque[tuple[float, float, float, int]] = deque(maxlen=frames + 1)
        self.turned = 0.0  #: sum of relative rate * dt over the window, rad
        self._unknown = 0.0  #: sum of half the change of the relative rate * dt, rad (see unknown)
        self.longest_gap_ns = longest_gap_ns
        #: The highest and lowest IMU yaw rates of the window and of ``before``
        #: frames before it, as (frame number, rate), each falling (rising)
        #: from its first: the first is the window's (a running max and min:
        #: max() over the window each frame cost 11 us).
        self._span = frames + 1 + before
        self._frame = 0
        self._highs: deque[tuple[int, float]] = deque()
        self._lows: deque[tuple[int, float]] = deque()

    def append(self, heading: float, yaw: float, relative: float, t_ns: int) -> None:
        rows = self.rows
        if rows and self.longest_gap_ns is not None and t_ns - rows[-1][3] > self.longest_gap_ns:
            rows.clear()
            self._highs.clear()
            self._lows.clear()
            self.turned = self._unknown = 0.0
        # Each interval's turn by the trapezoid of its two frames' rates: with
        # the rate of one end only, a step in curvature between two frames (a
        # bend entered without a transition curve) left Vx dkappa Tc unexplained,
        # 3 mrad at 6 m/s into R = 20 m, more than the tolerance.
        if len(rows) == rows.maxlen:  # the interval between rows[0] and rows[1] leaves the sums
            (_, _, a, ta), (_, _, b, tb) = rows[0], rows[1]
            self.turned -= 0.5 * (a + b) * (tb - ta) * 1e-9
            self._unknown -= 0.5 * abs(b - a) * (tb - ta) * 1e-9
        if rows:
            (_, _, a, ta) = rows[-1]
            self.turned += 0.5 * (a + relative) * (t_ns - ta) * 1e-9
            self._unknown += 0.5 * abs(relative - a) * (t_ns - ta) * 1e-9
        rows.append((heading, yaw, relative, t_ns))
        self._frame += 1
        highs, lows, frame = self._highs, self._lows, self._frame
        while highs and highs[-1][1] <= yaw:
            highs.pop()
        highs.append((frame, yaw))
        while lows and lows[-1][1] >= yaw:
            lows.pop()
        lows.append((frame, yaw))
        if highs[0][0] <= frame - self._span:
            highs.popleft()
        if lows[0][0] <= frame - self._span:
            lows.popleft()

    @property
    def full(self) -> bool:
        return len(self.rows) == self.rows.maxlen and self.span_s > 0.0

    @property
    def span_s(self) -> float:
        return (self.rows[-1][3] - self.rows[0][3]) * 1e-9

    def unexplained(self) -> float:
        """|camera heading change + the IMU's turn|: 0 if both agree, rad."""
        return abs(self.rows[-1][0] - self.rows[0][0] + self.turned)

    def unknown(self) -> float:
        """What the trapezoid cannot know: where inside an interval its rate
        changed (half the change, over the interval), rad. A step into R = 20 m
        at 7.5 m/s on the nonlinear plant left 2 mrad after the trapezoid; a
        stuck sensor's rate does not change, so it adds nothing there."""
        return max(self._unknown, 0.0)  # (a running sum: never below 0 by rounding)

    def constant(self, column: int) -> bool:
        first = self.rows[0][column]
        return all(row[column] == first for row in self.rows)

    def yaw_rate_range(self) -> float:
        """How much the IMU's yaw rate changed over the window and the frames before it, rad/s."""
        return self._highs[0][1] - self._lows[0][1]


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
        self._stuck = TurnWindow(config.stuck_frames)
        camera_timeout_ns = int(config.timeout_cycles * matrix["CAM_LANE"].cycle_ns)
        # The camera's heading at the window's start is of a moment up to
        # heading_lag_s earlier: the yaw rate's range must include it.
        lag_frames = math.ceil(config.heading_lag_s * 1e9 / matrix["CAM_LANE"].cycle_ns)
        self._drift = TurnWindow(config.drift_frames, longest_gap_ns=camera_timeout_ns, before=lag_frames)
        self._last_speed: tuple[float, int] | None = None  #: (speed, t_ns) of the last VEH_SPEED frame
        #: The largest |a_y - Vx r| compared, m/s^2, and over the tolerance at
        #: its speed: what the tolerance must leave room for (campaign figures).
        self.peak_yaw_accel_residual_mps2 = 0.0
        self.peak_yaw_accel_share = 0.0
        #: The largest heading mismatch over the long window, over its tolerance.
        self.peak_heading_drift_share = 0.0
        #: The IMU's yaw rate drifted off the camera's heading and has not come
        #: back: not to be learnt from (see _check_drift).
        self.drifting = False
        #: The drift check has judged the yaw rate sound, on a window quiet
        #: enough to tell, and nothing since casts doubt: it may be learnt from.
        self.yaw_trusted = False
        self._judged_sound = False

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
                self._check_heading(decoded.record, t_ns)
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

    def _check_heading(self, lane, t_ns: int) -> None:
        """The camera's heading error must change as the IMU says the car turns
        relative to the road: d(e_psi)/dt = -(r - Vx kappa) (eq. 1, row 3).
        Two windows judge it: a short one for a sensor that stopped, a long one
        for a yaw rate that drifted off (a bias the filter would absorb)."""
        imu, speed = self.monitors["IMU"].latest, self.monitors["VEH_SPEED"].latest
        if imu is None or speed is None:
            return
        relative = imu.yaw_rate_rps - speed.speed_mps * lane.curvature_1pm
        self._stuck.append(lane.heading_err_rad, imu.yaw_rate_rps, relative, t_ns)
        self._drift.append(lane.heading_err_rad, imu.yaw_rate_rps, relative, t_ns)
        self._check_stuck()
        self._check_drift()

    def _check_stuck(self) -> None:
        """Over ``stuck_frames`` camera frames, if the heading does not turn as
        the IMU says, and one of the two did not change at all (bit for bit),
        that one is stuck."""
        window = self._stuck
        if not window.full or window.unexplained() <= self.config.turning_rps * window.span_s + window.unknown():
            return
        if window.constant(0):
            self.monitors["CAM_LANE"].mark_implausible()
        elif window.constant(1):
            self.monitors["IMU"].mark_implausible()

    def _check_drift(self) -> None:
        """Over ``drift_frames`` camera frames, the heading the IMU says the car
        turned and the heading the camera saw differ by at most ``drift_rps``
        times the span, plus what neither can know: the camera's lag behind
        the IMU times how much the yaw rate changed. A camera's heading is
        geometry (the lane's own direction) and cannot drift; a yaw-rate gyro
        can. Its bias grows with the window, the rest does not, which a
        filter's innovation or |a_y - Vx r| cannot tell.

        A drift does not make the IMU invalid: the filter steers on the
        camera's heading and absorbs it (measured: a bias of 0.06 rad/s from
        the start, or one drifting to 0.15 over 12 s, held as well as none),
        and handing the car back would be the worse choice. What it must not
        do is teach the online estimates (an understeer learnt from a biased
        yaw rate): ``yaw_trusted`` keeps the IMU out of them.

        A turn widens the tolerance by its allowance for the camera's lag: a
        lane change at 20 m/s hides a bias of 0.03 rad/s. So a window with
        more allowance than drift (not quiet) may find a drift, never clear
        one: once found, it holds until a quiet window shows less than half
        the tolerance. And the yaw rate is trusted only once a quiet window
        has judged it sound, and not while a window shows half its tolerance
        or more, quiet or not (an adversarial review: the flag cleared in
        every lane change, and the offset fit learnt the bias there)."""
        window = self._drift
        if not window.full:  # (after a camera gap) a drift found holds until a full window judges again
            return
        drift = self.config.drift_rps * window.span_s
        lag = self.config.heading_lag_s * window.yaw_rate_range()
        share = window.unexplained() / (drift + window.unknown() + lag)
        self.peak_heading_drift_share = max(self.peak_heading_drift_share, share)
        quiet = lag <= drift
        if share > 1.0:
            self.drifting = True
        elif quiet and share < 0.5:
            self.drifting = False
        self._judged_sound = self._judged_sound or (quiet and not self.drifting)
        self.yaw_trusted = self._judged_sound and not self.drifting and share < 0.5

    def verdict(self, t_ns: int) -> Verdict:
        bad = []
        for name, monitor in self.monitors.items():
            reason = monitor.status(t_ns)
            if reason is not Reason.OK:
                bad.append((name, reason))
        required_bad = [b for b in bad if b[0] in self._required]
        ordered = tuple(required_bad + [b for b in bad if b[0] not in self._required])
        return Verdict(not required_bad, ordered)
