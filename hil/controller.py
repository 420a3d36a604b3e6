"""The controller's pure core: frames in, commands out, time as an argument.

``on_frame`` takes every received frame; ``tick`` runs one control cycle
(validity verdict, state machine, estimator, reference preview, MPC, limits)
and returns the ``EPS_CMD`` frame; ``status`` returns ``CTRL_STATUS`` once the
shell knows how long the cycle took. No bus, no clock, no sleeping here.

States (published in CTRL_STATUS):

- INIT: waiting for valid inputs and a ready EPS; no request.
- READY: inputs valid; the MPC runs (warm-up) but no request is made until
  ``ready_cycles`` valid cycles in a row have passed.
- ACTIVE: the MPC's command is requested.
- DEGRADED: inputs became invalid while ACTIVE: the last request is held for
  ``hold_cycles``, then ramped to zero within the rate limit, then the request
  flag goes off and the state is INIT.
- FAULT: an internal error; no request until restart.

The steer angle and rate limits are applied to every command whatever its
source, and a command is never NaN or Inf (:func:`hil.limits.limit_steer`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from hil.can.codec import Codec
from hil.can.frames import ControllerState, ControllerStatus, EpsState, SteerCommand
from hil.can.matrix import CanMatrix
from hil.can.validity import REQUIRED, InputMonitor, Reason
from hil.config import ControllerConfig
from hil.estimator import LateralEstimator
from hil.limits import limit_steer
from hil.mpc import Plan
from hil.reference import TargetFollower
from hil.schedule import SpeedSchedule

log = logging.getLogger(__name__)

#: Driver torque above which the driver has taken over, Nm.
DRIVER_OVERRIDE_NM = 3.0

# CTRL_STATUS reason codes: an input fault is 16 * (index in REQUIRED) + Reason;
# the rest are these.
REASON_EPS_NOT_READY = 60
REASON_DRIVER_OVERRIDE = 61
REASON_QP_FALLBACK = 62
REASON_INTERNAL_FAULT = 63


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
        mark: Callable[[str], None] | None = None,
    ) -> None:
        """``mark``, if given, is called with a stage name as each stage of a
        cycle ends ("validity", "estimator", "reference", "mpc"; the shell marks
        the rest): the benchmark's stopwatch. The core itself reads no clock."""
        self.config = config
        self._mark = mark
        self.matrix = matrix if matrix is not None else CanMatrix(config.dbc)
        self.codec = Codec(self.matrix)
        self.inputs = InputMonitor(self.matrix, config.validity)
        self.schedule = SpeedSchedule(config.vehicle, config.lookahead_m, config.mpc, config.estimator, config.timing)
        self.estimator = LateralEstimator(config.estimator)
        self.target = TargetFollower()
        self._period_s = config.timing.period_ms / 1e3
        self._offsets_s = config.mpc.horizon.output_offsets * self._period_s
        self._u_max = config.mpc.u_max_rad
        self._du_max = config.mpc.du_max_rad

        self.state = ControllerState.INIT
        self.reason = 0
        self._valid_run = 0
        self._degraded_for = 0
        self._command = SteerCommand(0.0, False)
        self._plan: Plan | None = None
        self._plan_age = 0
        self._camera_new = False
        # Figures for CTRL_STATUS and the logs.
        self.solve_time_s = 0.0
        self.iterations = 0
        self.fallbacks = 0
        self.deadline_misses = 0
        self.ticks = 0
        self.last_mpc = None  #: the solver of the last MPC solve (for the benchmark)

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
    ) -> str | None:
        """Take one received frame; returns its message name if it is in the matrix."""
        decoded = self.codec.decode(frame_id, data, is_extended=is_extended, is_error=is_error, is_remote=is_remote)
        reason = self.inputs.on_frame(decoded, t_ns)
        if reason is Reason.OK:
            if decoded.name == "CAM_LANE":
                self._camera_new = True
            elif decoded.name == "LAT_REQUEST":
                req = decoded.record
                if self.target.request(req.target_offset_m, req.duration_s, t_ns * 1e-9):
                    log.info("new lateral target %.3f m over %.1f s", req.target_offset_m, req.duration_s)
        return decoded.name

    def decode_step(self, data: bytes) -> int | None:
        """The step index of a SIM_STEP frame (lock-step), or None if it is not valid."""
        decoded = self.codec.decode(self.matrix["SIM_STEP"].frame_id, data)
        return decoded.record.step if decoded.ok else None

    # -- one cycle -----------------------------------------------------------

    def tick(self, t_ns: int) -> TickResult:
        self.ticks += 1
        try:
            return self._tick(t_ns)
        except Exception:  # an internal error must not take the loop down: FAULT, no request
            if self.state is not ControllerState.FAULT:
                log.exception("internal error in the control cycle; entering FAULT")
            self.state = ControllerState.FAULT
            self.reason = REASON_INTERNAL_FAULT
            self._command = SteerCommand(0.0, False)
            return TickResult(self.codec.encode(self._command), self._command, self.state, self.reason, False)

    def _tick(self, t_ns: int) -> TickResult:
        if self.state is ControllerState.FAULT:
            return self._send(SteerCommand(0.0, False), solved=False)
        verdict = self.inputs.verdict(t_ns)
        eps = self.inputs.latest("EPS_STATUS")
        cam = self.inputs.latest("CAM_LANE")
        imu = self.inputs.latest("IMU")
        speed = self.inputs.latest("VEH_SPEED")

        reason = self._input_reason(verdict, eps)
        inputs_ok = reason == 0
        self._advance_state(inputs_ok, reason)
        mark = self._mark
        if mark is not None:
            mark("validity")

        solved = False
        u_req = self._command.angle_rad
        if cam is not None and imu is not None and speed is not None:
            op = self.schedule.at(speed.speed_mps)
            psi_dot_d = op.speed_mps * cam.curvature_1pm
            camera = (cam.lat_offset_m, cam.heading_err_rad) if self._camera_new else None
            x0 = self.estimator.update(op.model, op.gain, camera, imu.yaw_rate_rps, psi_dot_d)
            self._camera_new = False
            if self.estimator.implausible and inputs_ok:
                # A stuck or drifting sensor passes every frame check: only the
                # model can tell. Blame it, and do not steer on it this cycle.
                name = "CAM_LANE" if self.estimator.suspect == 0 else "IMU"
                self.inputs.monitors[name].mark_implausible()
                self._advance_state(False, 16 * REQUIRED.index(name) + int(Reason.IMPLAUSIBLE))
            if mark is not None:
                mark("estimator")
            if self.state in (ControllerState.READY, ControllerState.ACTIVE):
                t_s = t_ns * 1e-9
                preview = self.target.outputs(t_s + self._offsets_s, op.speed_mps, self.config.lookahead_m)
                u_prev = self.estimator.last_command
                if mark is not None:
                    mark("reference")
                sol = op.mpc.solve(x0, u_prev, preview, psi_dot_d)
                self.last_mpc = op.mpc
                if mark is not None:
                    mark("mpc")
                self.solve_time_s, self.iterations = sol.solve_time_s, sol.iterations
                if sol.ok:
                    solved = True
                    self._plan, self._plan_age = Plan(op.mpc.horizon, u_prev, sol.du), 0
                    u_req = sol.u0
                else:
                    self.fallbacks += 1
                    self._plan_age += 1
                    u_req = self._plan.input_at(self._plan_age) if self._plan is not None else u_prev
                    if self.state is ControllerState.ACTIVE:
                        self.reason = REASON_QP_FALLBACK
                        if self._plan_age > op.mpc.horizon.span_steps:  # the plan has run out
                            self._advance_state(False, REASON_QP_FALLBACK)

        if self.state is ControllerState.ACTIVE:
            command = SteerCommand(u_req, True)
        elif self.state is ControllerState.DEGRADED:
            command = self._degrade()
        else:
            # Not steering: the EPS follows the driver, so the MPC's u(k-1) is the wheel angle.
            command = SteerCommand(eps.steer_angle_rad if eps is not None else 0.0, False)
        return self._send(command, solved)

    def _input_reason(self, verdict, eps) -> int:
        for name, reason in verdict.reasons:
            if name in REQUIRED:
                return 16 * REQUIRED.index(name) + int(reason)
        if eps.state not in (EpsState.READY, EpsState.ACTIVE):
            return REASON_EPS_NOT_READY
        if abs(eps.driver_torque_nm) > DRIVER_OVERRIDE_NM:
            return REASON_DRIVER_OVERRIDE
        return 0

    def _advance_state(self, inputs_ok: bool, reason: int) -> None:
        previous = self.state
        if inputs_ok:
            self._valid_run += 1
            # DEGRADED finishes its ramp-out first (see _degrade), then INIT -> READY.
            if self.state is ControllerState.INIT:
                self.state = ControllerState.READY
                self._valid_run = 1
            if self.state is ControllerState.READY and self._valid_run > self.config.timing.ready_cycles:
                self.state = ControllerState.ACTIVE
        else:
            self._valid_run = 0
            if self.state is ControllerState.ACTIVE:
                self.state = ControllerState.DEGRADED
                self._degraded_for = 0
            elif self.state is ControllerState.READY:
                self.state = ControllerState.INIT
        self.reason = reason
        if self.state is not previous:
            log.info("state %s -> %s (reason %d)", previous.name, self.state.name, reason)

    def _degrade(self) -> SteerCommand:
        """Hold the last request, then ramp it out at the rate limit, then release."""
        self._degraded_for += 1
        last = self._command.angle_rad
        if self._degraded_for <= self.config.timing.hold_cycles:
            return SteerCommand(last, True)
        if abs(last) > 1e-12:
            return SteerCommand(0.0, True)  # limit_steer turns this into one rate-limited step
        self.state = ControllerState.INIT
        log.info("state DEGRADED -> INIT (request ramped out)")
        return SteerCommand(0.0, False)

    def _send(self, command: SteerCommand, solved: bool) -> TickResult:
        if command.active:
            angle = limit_steer(command.angle_rad, self._command.angle_rad, self._u_max, self._du_max)
        else:
            angle = limit_steer(command.angle_rad, command.angle_rad, 0.5, 0.5)  # only the NaN guard
        command = SteerCommand(angle, command.active)
        self._command = command
        self.estimator.commanded(angle)
        frame = self.codec.encode(command)
        return TickResult(frame, command, self.state, self.reason, solved)

    def fallback(self) -> Callable[[], tuple[SteerCommand, tuple[int, bytes]]]:
        """The command to send if this cycle misses its deadline, as a function
        of immutable values only: the service's deadline guard may call it from
        its own thread while :meth:`tick` runs. It carries the counter the
        cycle's own EPS_CMD would have, so exactly one of the two goes out.

        Active: the next step of the last plan, within the limits; otherwise
        the last command again."""
        last, plan, age = self._command, self._plan, self._plan_age + 1
        counter = self.codec.next_counter("EPS_CMD")
        codec, u_max, du_max = self.codec, self._u_max, self._du_max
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
        )
        return self.codec.encode(status)

    def release(self) -> tuple[int, bytes]:
        """A final inactive command (on shutdown)."""
        self._command = SteerCommand(0.0, False)
        return self.codec.encode(self._command)


def warm_up(controller: Controller, solves: int = 20) -> None:
    """Run every grid point's solver a few times so that the first real cycles
    do not pay for first-touch memory and code paths."""
    npts = controller.config.mpc.horizon.n_points
    x = np.zeros(4)
    ref = np.zeros((npts, 3))
    for point in controller.schedule.points:
        for _ in range(max(1, solves // len(controller.schedule.points))):
            point.mpc.solve(x, 0.0, ref)
