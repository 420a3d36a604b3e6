"""The controller's pure core: frames in, commands out, time as an argument.

``on_frame`` takes every received frame; ``tick`` runs one control cycle
(validity verdict, estimator, reference preview, MPC, the state machine's one
update, limits) and returns the ``EPS_CMD`` frame; ``status`` returns
``CTRL_STATUS`` once the shell knows how long the cycle took. No bus, no clock,
no sleeping here. The states and their transitions are in
:mod:`hil.supervisor.states`.

The steer angle and rate limits are applied to every command whatever its
source, and a command is never NaN or Inf (:func:`hil.control.limits.limit_steer`).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from hil.config.settings import ControllerConfig
from hil.control.estimator import LateralEstimator
from hil.control.limits import limit_steer
from hil.control.mpc import Receding
from hil.control.reference import TargetFollower
from hil.control.schedule import SpeedSchedule
from hil.control.shaping import SteerLimits, shape
from hil.inputs.validity import InputMonitor, Reason, Verdict, input_code
from hil.supervisor.probe import NO_PROBE, Probe
from hil.supervisor.states import Mode, Supervisor, Tick
from hil.tables import ConfigError
from hil.wire import e2e
from hil.wire.codec import Codec
from hil.wire.frames import ControllerState, ControllerStatus, EpsState, LatRequest, SteerCommand
from hil.wire.matrix import CanMatrix

log = logging.getLogger(__name__)

#: Driver torque above which the driver has taken over, Nm.
DRIVER_OVERRIDE_NM = 3.0

# CTRL_STATUS reason codes: an input fault is validity.input_code(name, Reason);
# the rest are these.
REASON_EPS_NOT_READY = 60
REASON_DRIVER_OVERRIDE = 61
REASON_QP_FALLBACK = 62
REASON_INTERNAL_FAULT = 63

#: A camera frame less than this share of the period after the last tick does
#: not start a cycle: frames faster than the camera's rate (a babbling or
#: forged sender) must not run the estimator's clock fast.
MIN_TICK_SHARE = 0.5
#: A plan that leaves its output limits by more than this share of them means
#: the controller cannot follow (CTRL_STATUS.Limited).
SLACK_REPORTED = 1e-3


class TickResult(NamedTuple):
    frame: tuple[int, bytes]  #: the EPS_CMD to send now
    command: SteerCommand
    state: ControllerState
    reason: int
    solved: bool  #: the MPC produced this cycle's plan


class Controller:
    def __init__(
        self,
        config: ControllerConfig,
        matrix: CanMatrix | None = None,
        probe: Probe = NO_PROBE,
    ) -> None:
        """``probe`` sees the stages of each cycle end and the MPC solved in it
        (the benchmark's stopwatch; :mod:`hil.supervisor.probe`). The core reads no clock."""
        self.config = config
        self._probe = probe
        self.matrix = matrix if matrix is not None else CanMatrix(config.dbc)
        _check_against_matrix(config, self.matrix)
        self.codec = Codec(self.matrix)
        self.inputs = InputMonitor(self.matrix, config.validity)
        timing = config.timing
        self.schedule = SpeedSchedule(
            config.vehicle,
            config.lookahead_m,
            config.mpc,
            config.estimator,
            timing.speed_min_mps,
            timing.speed_max_mps,
            timing.speed_step_mps,
        )
        self.estimator = LateralEstimator(config.estimator)
        self.target = TargetFollower()
        self._period_s = config.timing.period_ms / 1e3
        self._period_ns = int(round(config.timing.period_ms * 1e6))
        self._offsets_s = config.mpc.horizon.output_offsets * self._period_s
        self._u_max = config.mpc.u_max_rad
        self._du_max = config.mpc.du_max_rad
        self._speed_range = (
            float(self.schedule.speeds[0]),
            float(self.schedule.speeds[-1]) + 0.5 * config.timing.speed_step_mps,
        )
        self._steer_limits = SteerLimits(
            self._u_max,
            self._du_max / self._period_s,
            min(-config.mpc.y_min[0], config.mpc.y_max[0]),
        )

        self.supervisor = Supervisor(config.timing.ready_cycles, config.timing.hold_cycles)
        self._command = SteerCommand(0.0, False)
        self._command_ns: int | None = None  #: when the last command was made
        self._tick_ns: int | None = None  #: time of the last tick
        self.receding = Receding(config.mpc.horizon)
        self._camera_new = False
        # LAT_REQUEST: the last one acted on, as received, and what shaping made of it.
        self._request: LatRequest | None = None
        self._shaped_until_s = -math.inf
        self._refused = False
        self._cannot_follow = False
        self.limited = False  #: CTRL_STATUS.Limited
        # Lock-step time: the last SIM_STEP taken, and its counter.
        self._step: int | None = None
        self._step_counter: int | None = None
        # Figures for CTRL_STATUS and the logs.
        self.solve_time_s = 0.0
        self.iterations = 0
        self.fallbacks = 0
        self.deadline_misses = 0
        self.ticks = 0
        self.early_camera_frames = 0  #: camera frames too soon after a tick to start one
        self.rejected_steps = 0  #: SIM_STEP frames that were not the next step

    # -- receive -----------------------------------------------------------

    def on_frame(
        self,
        frame_id: int,
        data: bytes,
        t_ns: int,
        *,
        is_extended: bool = False,
        is_error: bool = False,
        is_remote: bool = False,
    ) -> bool:
        """Take one received frame; True if it starts a control cycle now: a
        valid, new camera frame, not sooner than half a period after the last
        tick. Nothing else does (junk on the camera's ID, a remote frame, a
        repeated counter, frames faster than the camera's rate)."""
        decoded = self.codec.decode(frame_id, data, is_extended=is_extended, is_error=is_error, is_remote=is_remote)
        if self.inputs.on_frame(decoded, t_ns) is not Reason.OK:
            return False
        if decoded.name == "CAM_LANE":
            self._camera_new = True
            if self._tick_ns is not None and t_ns - self._tick_ns < MIN_TICK_SHARE * self._period_ns:
                self.early_camera_frames += 1
                return False
            return True
        if decoded.name == "LAT_REQUEST" and self.inputs.status("LAT_REQUEST", t_ns) is Reason.OK:
            # Only a valid message is acted on: a frame inside the message's
            # recovery (after a fault, before recover_frames good ones) is not.
            self._take_request(decoded.record, t_ns * 1e-9)
        return False

    def _take_request(self, request: LatRequest, t_s: float) -> None:
        """Follow a new LAT_REQUEST, shaped to what the steer limits can do."""
        if request == self._request and not self._refused:
            return  # repeated every 100 ms (a refused one is tried again: the bend may have ended)
        again = request == self._request
        self._request = request
        speed = self.inputs.latest("VEH_SPEED")
        lane = self.inputs.latest("CAM_LANE")
        shaped = shape(
            request.target_offset_m,
            request.duration_s,
            -self.target.lateral_at(t_s),
            max(speed.speed_mps if speed is not None else 0.0, self._speed_range[0]),
            lane.curvature_1pm if lane is not None else 0.0,
            self.config.vehicle,
            self._steer_limits,
        )
        if shaped.why and not (again and shaped.refused):  # a refusal is logged once
            log.warning("LAT_REQUEST %.3f m in %.2f s: %s", request.target_offset_m, request.duration_s, shaped.why)
        self._refused = shaped.refused
        if shaped.refused:
            return
        self._shaped_until_s = t_s + shaped.duration_s if shaped.limited else -math.inf
        if self.target.request(shaped.offset_m, shaped.duration_s, t_s):
            log.info("new lateral target %.3f m over %.2f s", shaped.offset_m, shaped.duration_s)

    def on_sim_step(self, data: bytes) -> int | None:
        """Lock-step: the step of a SIM_STEP frame to tick at, or None if the
        frame is not the plant's next step (a bad CRC, a counter out of
        sequence, a step that jumps or goes back): such a frame never sets the
        time, which every freshness check depends on."""
        decoded = self.codec.decode(self.matrix["SIM_STEP"].frame_id, data)
        if not decoded.ok:
            return self._reject_step(f"a SIM_STEP frame that is not valid ({decoded.status.value})")
        seq = e2e.sequence(self._step_counter, decoded.counter, self.config.validity.max_delta_counter)
        if seq in (e2e.Sequence.REPEATED, e2e.Sequence.WRONG_SEQUENCE):
            return self._reject_step(f"a SIM_STEP counter out of sequence ({decoded.counter})")
        step = decoded.record.step
        if self._step is not None and step == self._step:
            # The plant repeats step 0 while it waits for a controller: answered
            # already (a second cycle would put the plant's count of steps and
            # commands off by one, and the run would depend on who started first).
            self._step_counter = decoded.counter
            return None
        # A lost frame skips a step (as many as the counter tolerates).
        if self._step is not None and not self._step < step <= self._step + self.config.validity.max_delta_counter:
            return self._reject_step(f"SIM_STEP {step} after {self._step}: time may not jump or go back")
        self._step, self._step_counter = step, decoded.counter
        return step

    def _reject_step(self, what: str) -> None:
        self.rejected_steps += 1
        if self.rejected_steps == 1 or self.rejected_steps % 1000 == 0:
            log.warning("ignored %s (%d so far)", what, self.rejected_steps)
        return None

    # -- one cycle -----------------------------------------------------------

    def tick(self, t_ns: int) -> TickResult:
        self.ticks += 1
        if self._tick_ns is not None and t_ns < self._tick_ns:
            # Every freshness check measures against this clock: if it goes
            # back, nothing the inputs say can be trusted any more.
            if self.state is not ControllerState.FAULT:
                log.error("time went back from %d to %d ns; entering FAULT", self._tick_ns, t_ns)
            return self._fault()
        self._tick_ns = t_ns
        try:
            return self._tick(t_ns)
        except Exception:  # an internal error must not take the loop down: FAULT, no request
            if self.state is not ControllerState.FAULT:
                log.exception("internal error in the control cycle; entering FAULT")
            return self._fault()

    def _fault(self) -> TickResult:
        """FAULT until restart: no request, the safe command now."""
        self.supervisor.fault(REASON_INTERNAL_FAULT)
        self._command = SteerCommand(0.0, False)
        return TickResult(self.codec.encode(self._command), self._command, self.state, self.reason, False)

    def _tick(self, t_ns: int) -> TickResult:
        if self.supervisor.state is ControllerState.FAULT:
            return self._send(SteerCommand(0.0, False), False, t_ns)
        verdict = self.inputs.verdict(t_ns)
        eps = self.inputs.latest("EPS_STATUS")
        cam = self.inputs.latest("CAM_LANE")
        imu = self.inputs.latest("IMU")
        speed = self.inputs.latest("VEH_SPEED")
        reason = self._input_reason(verdict, eps, speed)
        probe = self._probe
        probe.stage("validity")

        solved = cannot_follow = qp_failed = plan_exhausted = False
        u_req = self._command.angle_rad
        if cam is not None and imu is not None and speed is not None:
            op = self.schedule.at(speed.speed_mps)
            psi_dot_d = op.speed_mps * cam.curvature_1pm
            camera = (cam.lat_offset_m, cam.heading_err_rad) if self._camera_new else None
            x0 = self.estimator.update(op.model, op.gain, camera, imu.yaw_rate_rps, psi_dot_d)
            self._camera_new = False
            if self.estimator.implausible and reason == 0:
                # A stuck or drifting sensor passes every frame check: only the
                # model can tell. Blame it, and do not steer on it this cycle.
                name = "CAM_LANE" if self.estimator.suspect == 0 else "IMU"
                self.inputs.blame(name)
                reason = input_code(name, Reason.IMPLAUSIBLE)
            probe.stage("estimator")
            if self.supervisor.solves(reason == 0):
                t_s = t_ns * 1e-9
                preview = self.target.outputs(t_s + self._offsets_s, op.speed_mps, self.config.lookahead_m)
                u_prev = self.estimator.last_command
                probe.stage("reference")
                sol = op.mpc.solve(x0, u_prev, preview, psi_dot_d)
                probe.stage("mpc")
                if sol.ok:
                    probe.solved(op.mpc)
                self.solve_time_s, self.iterations = sol.solve_time_s, sol.iterations
                u_req = self.receding.input(sol, u_prev)
                solved, qp_failed = sol.ok, not sol.ok
                cannot_follow = sol.ok and sol.output_slack > SLACK_REPORTED
                plan_exhausted = qp_failed and self.receding.exhausted
                self.fallbacks += qp_failed

        self._report_limited(t_ns * 1e-9, cannot_follow)
        mode = self.supervisor.update(
            Tick(reason, qp_failed, plan_exhausted, REASON_QP_FALLBACK, self._command.angle_rad)
        )
        return self._send(self._command_for(mode, u_req, eps), solved, t_ns)

    def _command_for(self, mode: Mode, u_req: float, eps) -> SteerCommand:
        if mode is Mode.STEER:
            return SteerCommand(u_req, True)
        if mode is Mode.HOLD:
            return SteerCommand(self._command.angle_rad, True)
        if mode is Mode.RAMP:
            return SteerCommand(0.0, True)  # limit_steer turns this into one rate-limited step
        if mode is Mode.PASSIVE:
            # Not steering: the EPS follows the driver, so the MPC's u(k-1) is the wheel angle.
            return SteerCommand(eps.steer_angle_rad if eps is not None else 0.0, False)
        return SteerCommand(0.0, False)  # RELEASE, FAULT

    @property
    def last_command(self) -> SteerCommand:
        """The last command made (and sent, unless the deadline guard sent its own)."""
        return self._command

    @property
    def state(self) -> ControllerState:
        return self.supervisor.state

    @property
    def reason(self) -> int:
        return self.supervisor.reason

    def _report_limited(self, t_s: float, cannot_follow: bool) -> None:
        """CTRL_STATUS.Limited: a request refused or shaped to the limits (while
        its manoeuvre lasts), or a plan that must leave its output limits. Logged
        once per episode."""
        limited = self._refused or t_s < self._shaped_until_s or cannot_follow
        if cannot_follow and not self._cannot_follow:
            log.warning("the steer limits cannot keep the output limits: the plan leaves them")
        self._cannot_follow = cannot_follow
        if limited != self.limited:
            log.log(logging.WARNING if limited else logging.INFO, "limited %s", "on" if limited else "off")
        self.limited = limited

    def _input_reason(self, verdict: Verdict, eps, speed) -> int:
        if not verdict.valid:  # the required messages come first
            return input_code(*verdict.first)
        if not self._speed_range[0] <= speed.speed_mps <= self._speed_range[1]:
            # No model for this speed (below the schedule: not a speed to steer at).
            return input_code("VEH_SPEED", Reason.OUTSIDE_ENVELOPE)
        if eps.state not in (EpsState.READY, EpsState.ACTIVE):
            return REASON_EPS_NOT_READY
        if abs(eps.driver_torque_nm) > DRIVER_OVERRIDE_NM:
            return REASON_DRIVER_OVERRIDE
        return 0

    def _rate_step(self, t_ns: int) -> float:
        """The largest steer change allowed at ``t_ns``: the rate limit holds
        per unit of time (the EPS sees rad/s), so a cycle that comes early gets
        a share of a period's step; never more than one period's."""
        if self._command_ns is None:
            return self._du_max
        return self._du_max * min(max(t_ns - self._command_ns, 0) / self._period_ns, 1.0)

    def _send(self, command: SteerCommand, solved: bool, t_ns: int) -> TickResult:
        if command.active:
            angle = limit_steer(command.angle_rad, self._command.angle_rad, self._u_max, self._rate_step(t_ns))
        else:
            angle = limit_steer(command.angle_rad, command.angle_rad, 0.5, 0.5)  # only the NaN guard
        command = SteerCommand(angle, command.active)
        self._command, self._command_ns = command, t_ns
        self.estimator.commanded(angle)
        frame = self.codec.encode(command)
        return TickResult(frame, command, self.state, self.reason, solved)

    def fallback(self, t_ns: int) -> Callable[[], tuple[SteerCommand, tuple[int, bytes]]]:
        """The command to send if the cycle of ``t_ns`` misses its deadline, as
        a function of immutable values only: the service's deadline guard may
        call it from its own thread while :meth:`tick` runs. It carries the
        counter the cycle's own EPS_CMD would have, so exactly one of the two
        goes out.

        Active: the next step of the last plan, within the limits; otherwise
        the last command again."""
        last, plan, age = self._command, self.receding.plan, self.receding.age + 1
        counter = self.codec.next_counter("EPS_CMD")
        codec, u_max, du_max = self.codec, self._u_max, self._rate_step(t_ns)
        steering = self.state is ControllerState.ACTIVE and last.active and plan is not None

        def make() -> tuple[SteerCommand, tuple[int, bytes]]:
            angle = plan.input_at(age) if steering else last.angle_rad
            command = SteerCommand(limit_steer(angle, last.angle_rad, u_max, du_max), last.active)
            return command, codec.encode(command, counter)

        return make

    def fallback_sent(self, command: SteerCommand) -> None:
        """The deadline guard sent ``command`` instead of this cycle's own."""
        self._command = command
        self.estimator.correct_last(command.angle_rad)

    def status(self, cycle_time_us: int, deadline_missed: bool) -> tuple[int, bytes]:
        """The CTRL_STATUS frame for the cycle that just ended."""
        if deadline_missed:
            self.deadline_misses += 1
        status = ControllerStatus(
            self.state,
            self.reason,
            int(cycle_time_us),
            int(round(self.solve_time_s * 1e6)),
            self.iterations,
            self.deadline_misses,
            self.limited,
        )
        return self.codec.encode(status)

    def release(self) -> tuple[int, bytes]:
        """A final inactive command (on shutdown)."""
        self._command = SteerCommand(0.0, False)
        return self.codec.encode(self._command)


def _check_against_matrix(config: ControllerConfig, matrix: CanMatrix) -> None:
    """What the configuration needs from the CAN matrix: a cycle the camera
    really has, and steer angles EPS_CMD can carry."""
    camera_ms = matrix["CAM_LANE"].cycle_ns / 1e6
    if abs(config.timing.period_ms - camera_ms) > 1e-9:
        raise ConfigError(
            f"timing.period_ms = {config.timing.period_ms:g} but CAM_LANE's cycle time in {matrix.path} "
            f"is {camera_ms:g} ms"
        )
    entry = matrix["EPS_CMD"]
    i = entry.spec.fields.index(next(f for f in entry.spec.fields if f.attr == "angle_rad"))
    largest = min(-entry.minimum[i], entry.maximum[i])
    if config.mpc.u_max_rad > largest:
        raise ConfigError(f"mpc.u_max_rad = {config.mpc.u_max_rad:g} is beyond EPS_CMD's range of +-{largest:g} rad")


def warm_up(controller: Controller, solves: int = 20) -> None:
    """Run every grid point's solver a few times so that the first real cycles
    do not pay for first-touch memory and code paths."""
    npts = controller.config.mpc.horizon.n_points
    x = np.zeros(4)
    ref = np.zeros((npts, 3))
    for point in controller.schedule.points:
        for _ in range(max(1, solves // len(controller.schedule.points))):
            point.mpc.solve(x, 0.0, ref)
