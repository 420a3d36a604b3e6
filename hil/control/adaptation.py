"""Online estimation of what the configuration could not know: the camera's
latency, the actuator's (EPS dead time plus lag), the car's yaw gain and its
steering offset. The method is ``hil identify``'s (hil/control/delay_fit.py),
recursive, with a forgetting factor, one period at a time:

- the camera: the change of the integrated IMU yaw rate against the change of
  ``integral(V kappa) - e_psi`` the camera sees, over 0.2 s windows;
- the actuator: the commands sent, through a few first-order lags, against
  the angle EPS_STATUS reports;
- the yaw gain and offset: the yaw rate of the configured vehicle under the
  commands against the yaw rate measured;
- the understeer gradient: ``hil identify``'s steady-state fit
  (``delta - l r / V = K_us V r - offset``, the constant-radius method of
  ISO 4138) over the quasi-steady moments of the drive, believed only while
  EPS_STATUS's angle follows the commands at their scale. The controller's
  model takes it (hil/supervisor/controller.py rebuilds its
  schedule for it). Only steady moments: a yaw gain fitted to the dynamic
  response says little of a car near its critical speed (fitted 2.1 where
  the steady gain is 4.5, at 35 m/s).

Bounded and gated:

- every estimate is clamped to the uncertainty set's range
  (hil/control/envelope.py), which ``hil check --robust`` checks the loop over;
- a period is used only while the inputs are valid and the controller steers
  (and the EPS follows); otherwise nothing changes (frozen); the yaw gain,
  offset and understeer also not while the IMU's yaw rate drifts off the
  camera's heading;
- an estimate is *confident* only with enough samples, enough excitation, a
  fit that explains the response and a narrow interval;
- the latencies compensated move one period at a time toward a confident
  estimate, and only after it has held for :data:`AGREE_JUDGEMENTS`; the
  model's understeer gradient moves, in steps of :data:`UNDERSTEER_STEP`, to
  one that has.

Pure: samples in, latencies out; the shell persists :meth:`Adaptation.state`.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from hil.control.delay_fit import (
    MIN_STEADY_SAMPLES,
    SAMPLES_PER_STEADY,
    STEADY_MAX_SPEED_MPS,
    DelayEstimate,
    DelayFit,
    SteadyMoments,
    YawModel,
)
from hil.control.envelope import UNCERTAINTY, understeer_range
from hil.control.estimator import MAX_LATENCY_STEPS
from hil.control.vehicle import PRESETS, VehicleParams
from hil.tables import Bound, check_bounds

#: Lags tried with the actuator's dead time (the identification's grid, coarser: each row costs every period).
LAG_GRID_S = (0.0, 0.04, 0.08)
CAMERA_WINDOW = 20  #: periods, as hil identify
#: A fit is confident with this much behind it: seconds of samples (weighed),
#: regressor standard deviation, share of the response explained, interval.
MIN_SAMPLES_S = 5.0
MIN_YAW_STD_RPS = 0.01
MIN_HEADING_STD_RAD = 0.002
MIN_EPS_STD_RAD = 0.002
MIN_R2 = 0.9
MAX_INTERVAL_STEPS = 2
#: Each fit takes its samples, and each estimate is judged, once every this
#: long, each in a period of its own (each costs 40-70 us: a period bears
#: at most one of the seven; a period longer than JUDGE_S / 7 spreads them
#: over seven periods).
JUDGE_S = 0.3
#: The same confident target for this many judgements in a row (0.6 s) before the latency in use moves a period.
AGREE_JUDGEMENTS = 2
YAW_GAIN_BOUNDS = (0.5, 2.0)  #: beyond them it is another car, or a broken sensor
OFFSET_BOUND_RAD = math.radians(1.0)  #: twice the set's largest offset
MIN_SPEED_MPS = 5.0
#: The straight-road offset (:class:`StraightOffset`): a lane this straight
#: (R >= 5 km), the car's heading and the steer this steady over
#: STRAIGHT_WINDOW_S (filtered over STRAIGHT_FILTER_S: the camera's noise),
#: confident with STRAIGHT_MIN_S of such periods behind it (weighed) and a
#: spread this small.
STRAIGHT_CURVATURE_1PM = 2e-4
STRAIGHT_WINDOW_S = 0.5
STRAIGHT_FILTER_S = 0.1
#: The car's turn over the window (its heading to the lane, on a straight)
#: may ask for this much steer of the configured car (``(l / V + K_us V) r``):
#: the error a sample may carry (2 mrad/s at 15 m/s, 7 at 35).
STRAIGHT_TURN_STEER_RAD = 1e-3
STRAIGHT_STEER_RAD = 5e-4  #: the command's change over the window
#: EPS_STATUS's angle this close to the command: the EPS follows it (a frozen
#: or biased report is not the wheels' angle to learn from).
STRAIGHT_EPS_RAD = 1e-3
#: The IMU's yaw rate this close to the lane's (V kappa): twice the set's
#: largest bias. A camera that calls a bend straight is not believed.
STRAIGHT_YAW_RPS = 0.01
STRAIGHT_MIN_S = 0.5
STRAIGHT_MAX_STD_RAD = 1e-3
#: Samples this far from the offset held, for STRAIGHT_MIN_S in a row: the
#: straight-ahead has changed (a new wheel alignment, another road's camber);
#: the sums start again, the offset held until the new one is confident.
STRAIGHT_CHANGE_RAD = 2e-3
#: The steady fit (its moments: delay_fit.SteadyMoments) is confident with
#: MIN_STEADY_SAMPLES behind it (weighed), this spread of lateral
#: acceleration, and its 95 % interval this narrow.
MIN_LAT_ACCEL_STD_MPS2 = 0.5
MAX_UNDERSTEER_CI = 5e-4
#: ... and only while EPS_STATUS's angle follows the commands (the actuator
#: fit confident) at their scale, within this share.
MAX_EPS_GAIN_ERROR = 0.1
#: The model's understeer gradient changes in steps of this (rad s^2/m; 5 % of
#: yaw gain at 30 m/s): smaller changes do not pay for a rebuilt schedule.
UNDERSTEER_STEP = 2.5e-4
#: The estimate must lie this many steps from the gradient in use to move it
#: (past the midpoint to the next grid point by a quarter of a step).
HYSTERESIS_STEPS = 0.75


@dataclass(frozen=True)
class AdaptationConfig:
    """``[adaptation]``: online estimation of the latencies, yaw gain and offset."""

    #: Off: the configured latencies are compensated all along, nothing is learnt.
    enabled: bool = True
    #: The estimates, kept across restarts (written atomically by ``hil run``); none: not kept.
    state_file: Path | None = None
    #: Time constant of the forgetting: samples this old weigh 1/e.
    memory_s: float = 20.0

    def __post_init__(self) -> None:
        check_bounds(self, ADAPTATION_BOUNDS, "adaptation")


ADAPTATION_BOUNDS = {
    "memory_s": Bound(5.0, 600.0, "s: shorter forgets a lane change before it is understood, longer a new load"),
}


def steps_bounds(range_s: tuple[float, float], dt_s: float) -> tuple[int, int]:
    return int(math.ceil(range_s[0] / dt_s - 1e-9)), int(math.floor(range_s[1] / dt_s + 1e-9))


class Sample(NamedTuple):
    """What one period gives the estimates."""

    steering: bool  #: the controller steers, the EPS follows, the inputs are valid
    camera_new: bool
    heading_rad: float  #: CAM_LANE's
    curvature_1pm: float
    yaw_rps: float  #: IMU's
    speed_mps: float
    eps_angle_rad: float  #: EPS_STATUS's
    #: False while the IMU's yaw rate drifts off the camera's heading
    #: (hil/inputs/validity.py): its bias would be read as a steering offset
    #: (the yaw fit's intercept) and as understeer, so those two fits skip it.
    #: The latency fits still learn: a constant bias does not move a delay.
    yaw_trusted: bool = True


class Estimates(NamedTuple):
    camera_steps: int  #: compensated now
    actuator_steps: int
    camera_confident: bool
    actuator_confident: bool
    yaw_gain: float
    steer_offset_rad: float
    yaw_confident: bool
    #: The understeer gradient the controller's model is to have (the
    #: configured vehicle's until the steady fit says otherwise), rad s^2/m.
    understeer_rad_per_mps2: float


class StraightOffset:
    """The steering offset from driving straight: on a straight lane, with
    the car's heading to it and the command both steady, the car does not
    turn, so its wheels stand straight ahead whatever its tyres or load, and
    the command is minus the offset (less the little the configured car
    needs for what curvature is left). Believed only while EPS_STATUS's
    angle is the command's and the IMU does not contradict the camera's
    straight lane beyond a bias. The yaw fit needs the car to turn (its
    regressor's spread) and learns nothing on the straight a drive begins
    with; this learns there, in about a second once the car holds its line,
    and is not confounded with the IMU's bias as the yaw fit's intercept is.
    (openpilot's paramsd learns its angle offset on the straight too.) What
    it cannot tell from an offset: a steer held against a crosswind or a
    banked road. Pure, one period at a time."""

    def __init__(self, vehicle: VehicleParams, dt_s: float, lam: float) -> None:
        self.vehicle = vehicle
        self.lam = lam
        self.alpha = 1.0 - math.exp(-dt_s / STRAIGHT_FILTER_S)
        self.window = max(int(round(STRAIGHT_WINDOW_S / dt_s)), 1)
        self.window_s = self.window * dt_s
        self.min_weight = STRAIGHT_MIN_S / dt_s
        self.w = self.sx = self.sxx = 0.0
        self.held: float | None = None  #: the last confident estimate
        self._disagree = 0  #: samples in a row far from it
        self._relearning = False  #: the sums started again: no comparing with the held one until confident
        self.reset()

    def reset(self) -> None:
        """A gap: the filters start again (what was learnt is kept)."""
        self._f: list[float] | None = None  #: (heading, command) filtered
        w = self.window
        self._heading: deque[float] = deque(maxlen=w)  #: filtered, over the last window
        self._steer: deque[float] = deque(maxlen=w)
        self._follows: deque[float] = deque(maxlen=w)  #: |EPS_STATUS's angle - the command|

    def push(
        self,
        heading_rad: float,
        curvature_1pm: float,
        command_rad: float,
        eps_rad: float,
        yaw_rps: float,
        speed_mps: float,
    ) -> None:
        """One period of valid measurements, the controller steering;
        ``command_rad`` the last command sent. A sample while the lane is
        straight and, over the last window, the EPS at the command and the
        filtered heading and command within their tolerance (over the whole
        window: a weave's peaks are as far apart as its ends). A sliding
        window, not a run from a start: a run judged against where it began
        (203e4e3) took none of a car still settling at 15 m/s, and left the
        offset unlearnt on the first straight."""
        if not speed_mps <= STEADY_MAX_SPEED_MPS:  # a finite but absurd speed must not poison the sums
            self.reset()
            return
        f = self._f
        if f is None:
            f = self._f = [heading_rad, command_rad]
        else:
            f[0] += self.alpha * (heading_rad - f[0])
            f[1] += self.alpha * (command_rad - f[1])
        heading, steer, follows = self._heading, self._steer, self._follows
        heading.append(f[0])
        steer.append(f[1])
        follows.append(abs(eps_rad - command_rad))
        if len(heading) < self.window:
            return
        if abs(curvature_1pm) > STRAIGHT_CURVATURE_1PM or abs(yaw_rps - speed_mps * curvature_1pm) > STRAIGHT_YAW_RPS:
            return
        if max(follows) > STRAIGHT_EPS_RAD or max(steer) - min(steer) > STRAIGHT_STEER_RAD:
            return
        # The heading's change over the window asks (l / V + K_us V) r of steer.
        turn = (max(heading) - min(heading)) / self.window_s * self.vehicle.steer_per_accel(speed_mps) * speed_mps
        if turn > STRAIGHT_TURN_STEER_RAD:
            return
        x = math.copysign(self.vehicle.road_angle(speed_mps, curvature_1pm), curvature_1pm) - f[1]
        if self.held is not None and not self._relearning and abs(x - self.held) > STRAIGHT_CHANGE_RAD:
            self._disagree += 1
            if self._disagree >= self.min_weight:
                self.w = self.sx = self.sxx = 0.0
                self._disagree, self._relearning = 0, True
        else:
            self._disagree = 0
        lam = self.lam
        self.w = lam * self.w + 1.0
        self.sx = lam * self.sx + x
        self.sxx = lam * self.sxx + x * x

    def estimate(self) -> float | None:
        """The offset (rad): the last confident one, None until there is one.
        Held while the samples disagree, so that it never falls back on the
        yaw fit's (which has the IMU's bias in it)."""
        if self.w >= self.min_weight:
            mean = self.sx / self.w
            var = max(self.sxx / self.w - mean * mean, 0.0)
            if math.sqrt(var) <= STRAIGHT_MAX_STD_RAD and math.isfinite(mean):
                self.held, self._relearning = mean, False
        return self.held


class Adaptation:
    def __init__(
        self,
        config: AdaptationConfig,
        vehicle: VehicleParams,
        dt_s: float,
        camera_steps: int,
        actuator_steps: int,
        steer_offset_rad: float = 0.0,
    ) -> None:
        self.config, self.dt = config, float(dt_s)
        #: The configured vehicle, as the state file names it: estimates of another car are not used.
        self.vehicle_key = [vehicle.mass_kg, vehicle.yaw_inertia_kgm2, vehicle.lf_m, vehicle.lr_m,
                            vehicle.cf_n_per_rad, vehicle.cr_n_per_rad]  # fmt: skip
        # The set's range (no more than the filter compensates), and the
        # configured value if that lies beyond it.
        self.camera_range = _widened(_capped(steps_bounds(UNCERTAINTY.camera_latency_s, dt_s)), camera_steps)
        self.actuator_range = _widened(_capped(steps_bounds(UNCERTAINTY.actuator_latency_s, dt_s)), actuator_steps)
        self.vehicle = vehicle
        self.understeer_range = understeer_bounds(vehicle)
        configured = vehicle.understeer_gradient_rad_per_mps2
        work = [
            lambda: self._take("camera"),
            self._judge_camera,
            lambda: self._take("eps"),
            self._judge_actuator,
            lambda: self._take("yaw"),
            self._judge_yaw,
            self._judge_understeer,
        ]
        self.judge_periods = max(len(work), int(round(JUDGE_S / dt_s)))
        self.min_weight = MIN_SAMPLES_S / dt_s
        #: Where the configuration started (a state file of another start is not used).
        self.nominal = (int(camera_steps), int(actuator_steps))
        self.camera_steps = _clamp(camera_steps, self.camera_range)
        self.actuator_steps = _clamp(actuator_steps, self.actuator_range)
        lam = math.exp(-dt_s / config.memory_s)
        self._camera = DelayFit(self.camera_range[1], lam)
        self._eps = DelayFit(self.actuator_range[1], lam, rows=len(LAG_GRID_S))
        self._yaw = DelayFit(self.actuator_range[1], lam)
        self._alpha = [1.0 if t == 0 else 1.0 - math.exp(-dt_s / t) for t in LAG_GRID_S]
        self._lagged = [0.0] * len(LAG_GRID_S)
        self._model = YawModel(vehicle, dt_s, prepared=True)
        # The camera's windows: integrals of the yaw rate and of V kappa - e_psi.
        self._yaw_int = self._road_int = 0.0
        self._last: Sample | None = None
        self._filled = 0  #: periods of unbroken camera and IMU behind the windows
        self._steered = 0  #: periods in a row steered: a response counts once every candidate delay was
        # Per fit: its regressors, oldest first, and the responses since the last batch
        # as (regressors pushed before it, response, use). Plain lists: a period costs a few appends.
        self._hist: dict[str, list] = {"camera": [], "eps": [], "yaw": []}
        self._pending: dict[str, list] = {"camera": [], "eps": [], "yaw": []}
        self._cam_window: list[tuple[float, float]] = []  #: (yaw integral, road integral - e_psi), last N + 1
        self._agree = {"camera": (None, 0), "actuator": (None, 0)}  #: the target, and how often in a row
        self._speed = MIN_SPEED_MPS  #: the last measured speed
        self._period = 0
        self._observed = False  #: observe() came this period
        step = self.judge_periods // len(work)
        self._work = {i * step: w for i, w in enumerate(work)}
        #: The offset configured (what hil identify measured): the estimate until a confident one.
        self.configured_offset_rad = steer_offset_rad
        self.yaw_gain, self.steer_offset_rad, self.yaw_confident = 1.0, steer_offset_rad, False
        self.understeer = configured  #: of the model in use
        self._understeer_pending: float | None = None  #: a new gradient judged once, to be confirmed
        self.understeer_confident = False
        self._steady = DelayFit(0, lam)  #: y = K_us a_y + c, no delay: steady
        self._moments = SteadyMoments(vehicle.wheelbase_m, dt_s)
        self._straight = StraightOffset(vehicle, dt_s, lam)
        #: What the offset is from: "configured", "kept" (a state file), "straight" or "yaw" (learnt).
        self.offset_source = "configured"
        self._steady_new: list[tuple[float, float]] = []  #: (a_y, delta - l r / V) of the steady periods since
        self.camera_confident = self.actuator_confident = False
        self._eps_follows = False  #: the actuator fit says EPS_STATUS's angle is the commands', at their scale
        self.rejected = 0  #: estimates that fell outside their bounds (clamped, counted)

    # -- per period ---------------------------------------------------------

    def observe(self, s: Sample) -> None:
        """This period's measurements, before the command is chosen."""
        if not self.config.enabled:
            return
        self._observed = True
        finite = all(math.isfinite(v) for v in (s.heading_rad, s.curvature_1pm, s.yaw_rps, s.speed_mps,
                                                 s.eps_angle_rad))  # fmt: skip
        usable = s.steering and finite and s.speed_mps >= MIN_SPEED_MPS
        if finite:
            self._speed = s.speed_mps
        self._steered = self._steered + 1 if usable else 0
        ready = self._steered > self.actuator_range[1] + 1
        hist, pending = self._hist, self._pending
        # Actuator: the angle the EPS reports now answers the commands pushed so far.
        pending["eps"].append((len(hist["eps"]), s.eps_angle_rad if finite else 0.0, ready))
        # Yaw: the configured car's yaw rate under the commands so far, against the measured one.
        hist["yaw"].append((self._model.yaw_rate,))
        pending["yaw"].append((len(hist["yaw"]), s.yaw_rps if finite else 0.0, ready and s.yaw_trusted))
        self._observe_steady(s, usable and s.yaw_trusted)
        self._observe_camera(s, usable and s.camera_new)
        straight = self._straight
        if usable:
            straight.push(s.heading_rad, s.curvature_1pm, self._lagged[0], s.eps_angle_rad, s.yaw_rps, s.speed_mps)
        else:
            straight.reset()

    def _observe_steady(self, s: Sample, valid: bool) -> None:
        """A steady period for the understeer fit, if it is one: only while
        the controller steers, like the other fits. The physics would hold
        for the driver too, but the fit reads EPS_STATUS's angle, and only
        the controller's own commands tell whether that angle can be
        believed (a frozen one would teach the most oversteering model)."""
        if not valid:
            self._moments.reset()
            return
        moment = self._moments.push(s.yaw_rps, s.eps_angle_rad, s.speed_mps)
        if moment is not None:
            self._steady_new.append(moment)

    def _observe_camera(self, s: Sample, usable: bool) -> None:
        last, dt, window = self._last, self.dt, self._cam_window
        if usable and last is not None:
            self._yaw_int += 0.5 * (last.yaw_rps + s.yaw_rps) * dt
            self._road_int += 0.5 * (last.speed_mps * last.curvature_1pm + s.speed_mps * s.curvature_1pm) * dt
            window.append((self._yaw_int, self._road_int - s.heading_rad))
            if len(window) > CAMERA_WINDOW + 1:
                del window[0]
            self._filled += 1
        else:
            self._filled = 0  # a gap: the integrals no longer match the camera's heading
            window.clear()
        self._last = s if usable else None
        hist = self._hist["camera"]
        # Every period pushes a regressor (the delays count periods); a broken window's is 0 and unused.
        full = self._filled > CAMERA_WINDOW
        hist.append((window[-1][0] - window[0][0] if full else 0.0,))
        use = self._filled > CAMERA_WINDOW + self.camera_range[1]
        self._pending["camera"].append((len(hist), window[-1][1] - window[0][1] if full else 0.0, use))

    def commanded(self, angle_rad: float, speed_mps: float) -> None:
        """The command sent this period (after the limits): the period ends.
        Now and then a fit takes the periods since, or an estimate is judged
        (:data:`JUDGE_S`)."""
        if not self.config.enabled:
            return
        if not self._observed:  # a period without measurements: every fit's history stays in step, unused
            self._observe_nothing()
        self._observed = False
        a = angle_rad if math.isfinite(angle_rad) else 0.0
        lagged = self._lagged
        for i, alpha in enumerate(self._alpha):
            lagged[i] += alpha * (a - lagged[i])
        self._hist["eps"].append(tuple(lagged))
        self._model.advance(a, speed_mps if math.isfinite(speed_mps) and speed_mps >= 1.0 else MIN_SPEED_MPS)
        self._period += 1
        work = self._work.get(self._period % self.judge_periods)
        if work is not None:
            work()

    def _observe_nothing(self) -> None:
        self._moments.reset()
        self._straight.reset()
        self._steered = self._filled = 0
        self._last = None
        self._cam_window.clear()
        self._hist["yaw"].append((self._model.yaw_rate,))
        self._hist["camera"].append((0.0,))

    def _take(self, name: str) -> None:
        """The periods since the last time into the sums of fit ``name``; the
        history is cut to what the next responses can reach back to."""
        fit = {"camera": self._camera, "eps": self._eps, "yaw": self._yaw}[name]
        hist, pending = self._hist[name], self._pending[name]
        keep = fit.max_steps + 1 + len(pending)  # what the oldest pending response can reach back to
        drop = max(len(hist) - keep, 0)
        if pending:
            ends, ys, use = zip(*pending)
            fit.add_batch(np.asarray(hist[drop:]), np.asarray(ends) - drop, np.asarray(ys), np.asarray(use))
            pending.clear()
        del hist[:drop]

    @property
    def latencies(self) -> tuple[int, int]:
        """``(camera, actuator)`` periods to compensate now."""
        return self.camera_steps, self.actuator_steps

    def _judge_camera(self) -> None:
        cam = self._camera.estimate()
        self.camera_confident = _confident(cam, MIN_HEADING_STD_RAD, self.min_weight)
        target = cam.delay_steps if self.camera_confident else None
        self.camera_steps = self._move("camera", self.camera_steps, target, self.camera_range)

    def _judge_actuator(self) -> None:
        eps = self._eps.estimate()
        self.actuator_confident = _confident(eps, MIN_EPS_STD_RAD, self.min_weight)
        self._eps_follows = self.actuator_confident and abs(eps.gain - 1.0) <= MAX_EPS_GAIN_ERROR
        target = eps.delay_steps + int(round(LAG_GRID_S[eps.row] / self.dt)) if self.actuator_confident else None
        self.actuator_steps = self._move("actuator", self.actuator_steps, target, self.actuator_range)

    def _judge_yaw(self) -> None:
        """The yaw gain from the yaw fit; the offset from the straights once
        one has been driven (the more direct: no yaw model and no IMU bias in
        it), else from the yaw fit's intercept."""
        yaw = self._yaw.estimate()
        self.yaw_confident = _confident(yaw, MIN_YAW_STD_RPS, self.min_weight) and yaw.gain > 0
        offset, source = self._straight.estimate(), "straight"
        if self.yaw_confident:
            self.yaw_gain = _clamp_float(yaw.gain, YAW_GAIN_BOUNDS)
            self.rejected += self.yaw_gain != yaw.gain
            if offset is None:
                offset, source = yaw.intercept / (yaw.gain * self._model.steady_gain(self._speed)), "yaw"
        if offset is not None:
            self.steer_offset_rad = _clamp_float(offset, (-OFFSET_BOUND_RAD, OFFSET_BOUND_RAD))
            self.rejected += self.steer_offset_rad != offset
            self.offset_source = source

    def _take_steady(self) -> None:
        """The steady periods since the last time into the steady fit."""
        new = self._steady_new
        if new:
            ay, y = np.asarray(new).T
            self._steady.add_batch(ay[:, None], np.arange(1, len(ay) + 1), y, np.ones(len(ay), dtype=bool))
            new.clear()

    def _judge_understeer(self) -> None:
        """The steady fit's gradient, on the grid of :data:`UNDERSTEER_STEP`,
        within the set's; taken once judged twice in a row."""
        self._take_steady()
        fit = steady_estimate(self._steady)
        # The fit reads EPS_STATUS's angle: believed only while it follows the commands at their scale.
        self.understeer_confident = fit is not None and fit[1] <= MAX_UNDERSTEER_CI and self._eps_follows
        if not self.understeer_confident:
            self._understeer_pending = None
            return
        k = fit[0]
        target = learnt_understeer(k, self.understeer_range)
        self.rejected += target != round(k / UNDERSTEER_STEP) * UNDERSTEER_STEP
        same = abs(target - self.understeer) < 0.5 * UNDERSTEER_STEP
        near = abs(k - self.understeer) < HYSTERESIS_STEPS * UNDERSTEER_STEP  # no flipping about a midpoint
        if same or near:
            self._understeer_pending = None
        elif self._understeer_pending is not None and abs(target - self._understeer_pending) < 1.5 * UNDERSTEER_STEP:
            self.understeer, self._understeer_pending = target, None
        else:
            self._understeer_pending = target

    def _move(self, name: str, current: int, target: int | None, bounds: tuple[int, int]) -> int:
        """One period toward ``target`` once the same target has been judged
        confident :data:`AGREE_JUDGEMENTS` times in a row (None: not confident)."""
        if target is None:
            self._agree[name] = (None, 0)
            return current
        clamped = _clamp(target, bounds)
        self.rejected += clamped != target
        if clamped == current:
            self._agree[name] = (None, 0)
            return current
        last, count = self._agree[name]
        count = count + 1 if last == clamped else 1
        if count < AGREE_JUDGEMENTS:
            self._agree[name] = (clamped, count)
            return current
        self._agree[name] = (None, 0)
        return current + (1 if clamped > current else -1)

    @property
    def estimates(self) -> Estimates:
        return Estimates(
            self.camera_steps,
            self.actuator_steps,
            self.camera_confident,
            self.actuator_confident,
            self.yaw_gain,
            self.steer_offset_rad,
            self.yaw_confident,
            self.understeer,
        )

    # -- across restarts ------------------------------------------------------

    def state(self) -> dict:
        """What to keep across a restart (the shell writes it)."""
        return {
            "version": STATE_VERSION,
            "nominal": {
                "camera_latency_steps": self.nominal[0],
                "actuator_latency_steps": self.nominal[1],
                "steer_offset_rad": self.configured_offset_rad,
            },
            "period_s": self.dt,
            "vehicle": self.vehicle_key,
            "camera_latency_steps": self.camera_steps,
            "actuator_latency_steps": self.actuator_steps,
            "camera_confident": self.camera_confident,
            "actuator_confident": self.actuator_confident,
            "yaw_gain": self.yaw_gain,
            "steer_offset_rad": self.steer_offset_rad,
            "steer_offset_from": self.offset_source,
            "yaw_confident": self.yaw_confident,
            "understeer_rad_per_mps2": self.understeer,
        }

    def restore(self, state: dict) -> str:
        """Start from a kept state; returns why it was not used ("" when it was).
        Only a state of the same nominal latencies and steering offset is
        used (a changed configuration starts over), and only within the bounds."""
        try:
            if state.get("version") not in (2, STATE_VERSION):  # 2: before the understeer was learnt
                return f"version {state.get('version')!r}, not {STATE_VERSION}"
            nominal = state["nominal"]
            if (nominal["camera_latency_steps"], nominal["actuator_latency_steps"]) != self.nominal:
                return "made with other configured latencies"
            if nominal.get("steer_offset_rad", 0.0) != self.configured_offset_rad:  # (none before it was configurable)
                return "made with another configured steering offset"
            cam, act = state["camera_latency_steps"], state["actuator_latency_steps"]
            gain, offset = float(state["yaw_gain"]), float(state["steer_offset_rad"])
            understeer = state.get("understeer_rad_per_mps2", self.understeer)
            if isinstance(understeer, bool) or not isinstance(understeer, (int, float)):
                return "the understeer is not a number"
            understeer = float(understeer)
            if not all(isinstance(v, int) and not isinstance(v, bool) for v in (cam, act)):
                return "latencies are not whole periods"
            if not (math.isfinite(gain) and math.isfinite(offset) and math.isfinite(understeer)):
                return "a figure is not finite"
            if state.get("period_s") != self.dt:
                return f"made at a camera period of {state.get('period_s')!r} s, not {self.dt:g}"
            if state.get("vehicle") != self.vehicle_key:
                return "made for another configured vehicle"
        except (KeyError, TypeError, ValueError, AttributeError, OverflowError) as err:
            return f"malformed ({type(err).__name__}: {err})"
        self.camera_steps = _clamp(cam, self.camera_range)
        self.actuator_steps = _clamp(act, self.actuator_range)
        self.yaw_gain = _clamp_float(gain, YAW_GAIN_BOUNDS)
        self.steer_offset_rad = _clamp_float(offset, (-OFFSET_BOUND_RAD, OFFSET_BOUND_RAD))
        source = state.get("steer_offset_from")
        self.offset_source = source if source in ("straight", "yaw") else "kept"  # where it came from, kept
        self.understeer = _clamp_float(understeer, self.understeer_range)
        return ""


STATE_VERSION = 3


def steady_estimate(fit: DelayFit) -> tuple[float, float] | None:
    """``(K_us, half-width of its 95 % interval)`` from the steady fit's sums;
    None with too few samples or too little spread of lateral acceleration."""
    w = float(fit.w[0, 0])
    if w < MIN_STEADY_SAMPLES:
        return None
    mx, my = float(fit.sx[0, 0]) / w, float(fit.sy[0, 0]) / w
    var_x = float(fit.sxx[0, 0]) / w - mx * mx
    if not var_x >= MIN_LAT_ACCEL_STD_MPS2**2:
        return None
    cov = float(fit.sxy[0, 0]) / w - mx * my
    gain = cov / var_x
    mse = max(float(fit.syy[0, 0]) / w - my * my - cov * gain, 0.0)
    n_eff = w / SAMPLES_PER_STEADY
    return gain, 1.96 * math.sqrt(mse / (max(n_eff - 2.0, 1.0) * var_x))


def understeer_bounds(vehicle: VehicleParams) -> tuple[float, float]:
    """What the model's understeer gradient may learn: the set's cars', and
    the configured car's if beyond them; no more than the configured car's
    stiffnesses can be scaled to within their bounds (a car far from the
    presets reaches less)."""
    lo, hi = understeer_range(PRESETS)
    configured = vehicle.understeer_gradient_rad_per_mps2
    reach = vehicle.understeer_reach()
    # The configured car itself is always reachable (it is not rebuilt).
    return min(max(min(lo, configured), reach[0]), configured), max(min(max(hi, configured), reach[1]), configured)


def learnt_understeer(gradient: float, bounds: tuple[float, float]) -> float:
    """The understeer gradient a model takes for an estimate: on the grid of
    :data:`UNDERSTEER_STEP`, within ``bounds`` (``hil check --robust`` checks
    the loop at what a car's own gradient becomes here)."""
    return _clamp_float(round(gradient / UNDERSTEER_STEP) * UNDERSTEER_STEP, bounds)


def _confident(est: DelayEstimate | None, min_std: float, min_weight: float) -> bool:
    return (
        est is not None
        and est.samples >= min_weight
        and est.regressor_std >= min_std
        and est.r2 >= MIN_R2
        and est.interval_width <= MAX_INTERVAL_STEPS
    )


def _capped(bounds: tuple[int, int]) -> tuple[int, int]:
    return min(bounds[0], MAX_LATENCY_STEPS), min(bounds[1], MAX_LATENCY_STEPS)


def _widened(bounds: tuple[int, int], value: int) -> tuple[int, int]:
    return min(bounds[0], int(value)), max(bounds[1], int(value))


def _clamp(value: int, bounds: tuple[int, int]) -> int:
    return min(max(int(value), bounds[0]), bounds[1])


def _clamp_float(value: float, bounds: tuple[float, float]) -> float:
    return min(max(float(value), bounds[0]), bounds[1])
