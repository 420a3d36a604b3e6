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
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from hil.config.settings import ControllerConfig
from hil.control.adaptation import Adaptation, Sample
from hil.control.estimator import LateralEstimator
from hil.control.limits import limit_steer_about
from hil.control.model import MIN_SPEED_MPS
from hil.control.mpc import MpcConfig, Receding
from hil.control.schedule import SpeedSchedule
from hil.control.shaping import SteerLimits
from hil.inputs.validity import InputMonitor, Reason, Verdict, input_code
from hil.supervisor.lockstep import StepClock
from hil.supervisor.output import SteerOutput
from hil.supervisor.probe import NO_PROBE, Probe
from hil.supervisor.requests import LateralRequests
from hil.supervisor.states import Mode, Supervisor, Tick
from hil.tables import ConfigError
from hil.wire import e2e
from hil.wire.codec import Codec
from hil.wire.frames import Adaptation as AdaptationFrame
from hil.wire.frames import ControllerState, ControllerStatus, EpsState, SteerCommand
from hil.wire.matrix import CanMatrix, MessageEntry
from hil.wire.secoc import for_node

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
#: How fast the steering offset compensated follows its online estimate: 0.5
#: deg in 0.87 s. A ramp is a disturbance the loop rides out; a new estimate
#: is never a step in what the car does. (0.002 rad/s took 4.4 s: an offset
#: learnt on the straight a drive begins with was still half uncompensated
#: in the bend 3 s on, the wheels beyond the angle limit twice as often;
#: `campaigns/robust.toml`, online, at 35 m/s no error grew by it.)
OFFSET_RATE_RPS = 0.01

#: Angle limits kept per (speed, look-ahead): a steady speed asks two, a speed ramp a new one per frame.
LIMIT_MEMO_SIZE = 8


def speed_ahead_mps(mpc: MpcConfig, speed_entry: MessageEntry) -> float:
    """How much faster than the last VEH_SPEED the next may say the car is:
    what it gains in a frame's cycle at ``mpc.accel_max_mps2``, plus one step
    of the signal's resolution (a speed rounded down, the next rounded up).
    The angle limit is taken that far ahead (:meth:`MpcConfig.feasible_limit_at`)."""
    index = [f.attr for f in speed_entry.spec.fields].index("speed_mps")
    resolution = speed_entry.message.get_signal_by_name(speed_entry.signals[index]).scale
    return mpc.accel_max_mps2 * speed_entry.cycle_ns * 1e-9 + abs(resolution)


@dataclass
class CycleStats:
    """Figures of the cycles, for CTRL_STATUS and the logs."""

    ticks: int = 0
    solve_time_s: float = 0.0  #: PIQP's, in the last cycle
    iterations: int = 0  #: PIQP's, in the last cycle
    fallbacks: int = 0  #: cycles without a plan of their own
    deadline_misses: int = 0
    early_camera_frames: int = 0  #: camera frames too soon after a tick to start one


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
        self.inputs = InputMonitor(self.matrix, config.validity)
        #: Authenticated matrix: the freshness values and keys; FV_SYNC_REQs for every input queued.
        self.secoc = for_node(
            self.matrix,
            config.secoc.key_file,
            config.secoc.freshness_file,
            sends=("EPS_CMD",),
            receives=tuple(self.inputs.monitors),
        )
        self.codec = Codec(self.matrix, self.secoc)
        #: Frames on other IDs (our own EPS_CMD and CTRL_STATUS where the bus echoes them, other
        #: nodes' traffic) are not decoded at all: nothing here would use them.
        self._input_ids = frozenset(self.matrix[name].frame_id for name in self.inputs.monitors)
        if self.matrix.sync is not None:
            self._sync_ids = frozenset((self.matrix.sync.sync_id, self.matrix.sync.request_id))
            self._input_ids |= self._sync_ids
        else:
            self._sync_ids = frozenset()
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
        period_s = timing.period_ms / 1e3
        est = config.estimator
        #: Online estimates of the latencies (used once confident), yaw gain and offset.
        self.adaptation = Adaptation(
            config.adaptation,
            config.vehicle,
            period_s,
            est.camera_latency_steps,
            est.actuator_latency_steps,
            est.steer_offset_rad,
        )
        self.estimator.set_latencies(*self.adaptation.latencies)
        #: The understeer gradient the schedule is being built for, and the points still to rebuild.
        self._model_understeer = config.vehicle.understeer_gradient_rad_per_mps2
        self._model_vehicle = config.vehicle
        self._rebuild: list[int] = []
        #: When what the online estimates have the controller compensate (the
        #: latencies, the model's understeer) last changed: None, never.
        self.learnt_at_ns: int | None = None
        self._imu_drifting = False  #: the inputs' drift flag as last logged
        self._adapt_frame: tuple[int, bytes] | None = None  #: CTRL_ADAPT, sent with the cycle's status
        #: CTRL_ADAPT goes out every this many cycles (its cycle time in the DBC).
        self._adapt_periods = max(1, int(round(self.matrix["CTRL_ADAPT"].cycle_ns / (timing.period_ms * 1e6))))
        self._period_ns = int(round(timing.period_ms * 1e6))
        self._offsets_s = config.mpc.horizon.output_offsets * period_s
        # Each grid point serves half a step either side: a car held at the
        # schedule's lowest speed dips below it in a bend (measured: 4.98 m/s
        # at 5), and must not be let go there.
        half = 0.5 * timing.speed_step_mps
        self._speed_range = (
            max(float(self.schedule.speeds[0]) - half, MIN_SPEED_MPS),
            float(self.schedule.speeds[-1]) + half,
        )
        mpc = config.mpc
        #: The most the next VEH_SPEED may add to the last one: a frame's worth
        #: of acceleration and the signal's resolution (the angle limit's
        #: look-ahead); each period the last one ages adds a period's worth.
        speed_entry = self.matrix["VEH_SPEED"]
        self._speed_ahead_mps = speed_ahead_mps(config.mpc, speed_entry)
        self._speed_monitor = self.inputs.monitors["VEH_SPEED"]
        self._limit_memo: dict[tuple[float, float], float] = {}  #: (speed, ahead) -> angle limit
        # Until a speed is known, the tightest angle limit of the schedule.
        u_max = self._limit_at(self._speed_range[1], None)
        limits = SteerLimits(u_max, mpc.rate_max_rps, min(-mpc.y_min[0], mpc.y_max[0]))
        self.requests = LateralRequests(config.vehicle, limits, self._speed_range[0])
        self.steps = StepClock(self.codec, config.validity.max_delta_counter)
        self.output = SteerOutput(u_max, mpc.du_max_rad, self._period_ns)
        #: The steering offset compensated now: the wheels stand this far from
        #: the EPS's angle, by the online estimate. The MPC, the estimator and
        #: the request shaping work in the wheels' angle about straight ahead
        #: (the EPS's plus this); the EPS is sent its own (the wheels' minus
        #: this). From the configured one on.
        self.offset_rad = est.steer_offset_rad
        self.output.centre = -self.offset_rad
        self._offset_step = OFFSET_RATE_RPS * period_s
        self.supervisor = Supervisor(timing.ready_cycles, timing.hold_cycles)
        self.receding = Receding(mpc.horizon)
        self.stats = CycleStats()
        self._tick_ns: int | None = None  #: time of the last tick
        self._camera_new = False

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
        clock_ns: int | None = None,
    ) -> bool:
        """Take one received frame; True if it starts a control cycle now: a
        valid, new camera frame, not sooner than half a period after the last
        tick. Nothing else does (junk on the camera's ID, a remote frame, a
        repeated counter, frames faster than the camera's rate). ``clock_ns``
        is the shell's own clock, if ``t_ns`` is another (lock-step): it paces
        the freshness requests of an authenticated matrix, a real round trip."""
        if frame_id not in self._input_ids or is_extended:
            return False
        if frame_id in self._sync_ids:
            if not (is_error or is_remote):
                self.secoc.on_sync_frame(frame_id, data, t_ns if clock_ns is None else clock_ns)  # see outgoing()
            return False
        decoded = self.codec.decode(
            frame_id,
            data,
            is_extended=is_extended,
            is_error=is_error,
            is_remote=is_remote,
            t_ns=t_ns if clock_ns is None else clock_ns,
        )
        if self.inputs.on_frame(decoded, t_ns) is not Reason.OK:
            return False
        if decoded.name == "CAM_LANE":
            self._camera_new = True
            if self._tick_ns is not None and t_ns - self._tick_ns < MIN_TICK_SHARE * self._period_ns:
                self.stats.early_camera_frames += 1
                return False
            return True
        if decoded.name == "LAT_REQUEST" and self.inputs.status("LAT_REQUEST", t_ns) is Reason.OK:
            # Only a valid message is acted on: a frame inside the message's
            # recovery (after a fault, before recover_frames good ones) is not.
            speed, lane = self.inputs.latest("VEH_SPEED"), self.inputs.latest("CAM_LANE")
            if speed is not None:  # shaped to the limit of the speed it starts at
                self._angle_limit(self._limit_at(speed.speed_mps, t_ns))
            self.requests.take(
                decoded.record,
                t_ns * 1e-9,
                speed.speed_mps if speed is not None else None,
                lane.curvature_1pm if lane is not None else 0.0,
            )
        return False

    def outgoing(self) -> list[tuple[int, bytes]]:
        """Frames to send besides the cycle's own: freshness synchronisation
        (requests for our inputs, answers for EPS_CMD; none without SecOC),
        and CTRL_ADAPT every 100 ms."""
        frames = self.secoc.take_outgoing() if self.secoc is not None else []
        if self._adapt_frame is not None:
            frames = [*frames, self._adapt_frame]
            self._adapt_frame = None
        return frames

    def on_sim_step(self, data: bytes) -> int | None:
        """Lock-step: the step of a SIM_STEP frame to tick at, or None
        (:class:`hil.supervisor.lockstep.StepClock`)."""
        return self.steps.take(data)

    def repeat_command(self) -> tuple[int, bytes] | None:
        """Lock-step, authenticated: the plant repeated the step already
        answered, so our command did not count there (it came before the plant
        had EPS_CMD's freshness value). The same command with the same E2E
        counter again, under a new freshness value; None otherwise."""
        if self.secoc is None or not self.steps.repeated or self.stats.ticks == 0:
            return None
        counter = (self.codec.next_counter("EPS_CMD") - 1) % e2e.COUNTER_MODULO
        return self.codec.encode(self.output.last, counter)

    # -- one cycle -----------------------------------------------------------

    def tick(self, t_ns: int) -> TickResult:
        self.stats.ticks += 1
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
        command = SteerCommand(0.0, False)
        self.output.replaced(command)
        return TickResult(self.codec.encode(command), command, self.state, self.reason, False)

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

        solved = qp_failed = False
        cannot_follow = ""
        if self.config.adaptation.enabled:
            self._follow_offset()
        u_req = self.output.last.angle_rad + self.offset_rad  # the wheels', as the MPC's u
        if cam is not None and imu is not None and speed is not None:
            if self.config.adaptation.enabled:
                self._adapt(reason, eps, cam, imu, speed, t_ns)
            op = self.schedule.at(speed.speed_mps)
            self._angle_limit(self._limit_at(speed.speed_mps, t_ns))
            op.mpc.set_angle_limit(self.output.u_max)
            psi_dot_d = op.speed_mps * cam.curvature_1pm
            camera = (cam.lat_offset_m, cam.heading_err_rad) if self._camera_new else None
            x0 = self.estimator.update(op.model, op.gain, camera, imu.yaw_rate_rps, psi_dot_d, op.yaw_gain)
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
                preview = self.requests.outputs(t_s + self._offsets_s, op.speed_mps, self.config.lookahead_m)
                u_prev = self.estimator.last_command
                probe.stage("reference")
                sol = op.mpc.solve(x0, u_prev, preview, psi_dot_d)
                probe.stage("mpc")
                if sol.ok:
                    probe.solved(op.mpc)
                self.stats.solve_time_s, self.stats.iterations = sol.solve_time_s, sol.iterations
                u_req = self.receding.input(sol, u_prev)
                solved, qp_failed = sol.ok, not sol.ok
                slack = sol.ok and sol.output_slack > SLACK_REPORTED
                foreseen = op.mpc.foreseen_error(x0, u_prev, preview, sol.du, psi_dot_d) if sol.ok else math.inf
                cannot_follow = self.requests.following(t_s, u_req, preview[0, 0] - x0[0], slack, foreseen)
                self.stats.fallbacks += qp_failed
        if not solved:
            self.requests.not_steering()

        self.requests.report(t_ns * 1e-9, cannot_follow)
        mode = self.supervisor.update(
            Tick(
                reason,
                qp_failed,
                self._no_plan(qp_failed),
                REASON_QP_FALLBACK,
                self.output.last.angle_rad - self._ramp_end(),
            )
        )
        return self._send(self._command_for(mode, u_req, eps), solved, t_ns)

    def _adapt(self, reason: int, eps, cam, imu, speed, t_ns: int) -> None:
        """This period for the online estimates; the latencies they back, from now on."""
        if self.inputs.drifting != self._imu_drifting:
            self._imu_drifting = self.inputs.drifting
            if self._imu_drifting:
                log.warning("the IMU's yaw rate drifts off the camera's heading: not learning the yaw gain from it")
            else:
                log.info("the IMU's yaw rate agrees with the camera's heading again")
        steering = (
            reason == 0
            and self.supervisor.state is ControllerState.ACTIVE
            and self.output.last.active
            and eps is not None
            and eps.state is EpsState.ACTIVE
        )
        self.adaptation.observe(
            Sample(
                steering,
                self._camera_new,
                cam.heading_err_rad,
                cam.curvature_1pm,
                imu.yaw_rate_rps,
                speed.speed_mps,
                eps.steer_angle_rad if eps is not None else 0.0,
                self.inputs.yaw_trusted,
            )
        )
        if self.adaptation.latencies != self.estimator.latencies:
            log.info("compensating camera %d and actuator %d periods (online estimate)", *self.adaptation.latencies)
            self.estimator.set_latencies(*self.adaptation.latencies)
            self.learnt_at_ns = t_ns
        if self.adaptation.understeer != self._model_understeer:  # built in idle(), from the next period on
            self.learnt_at_ns = t_ns

    def _ramp_end(self) -> float:
        """Where a ramp-out ends before the release: the EPS's zero, or, where
        the window about the straight-ahead command leaves it out (an angle
        limit at speed narrower than the offset compensated), its nearest edge."""
        centre, u_max = self.output.centre, self.output.u_max
        return min(max(0.0, centre - u_max), centre + u_max)

    def _follow_offset(self) -> None:
        """The offset compensated, a step toward the estimate, as far as the
        output's window lets the straight-ahead command go
        (:data:`hil.supervisor.output.MAX_CENTRE_RAD`); a non-finite estimate
        holds it where it is. The window moves with it, never ahead: a window
        that jumped to a new estimate would move the command at the output's
        full rate (2 mrad a period) and leave the MPC's own box behind it
        (an adversarial review of d95debd)."""
        estimate = self.adaptation.steer_offset_rad
        if math.isfinite(estimate):
            step = self._offset_step
            self.output.centre = -min(max(estimate, self.offset_rad - step), self.offset_rad + step)
            self.offset_rad = -self.output.centre

    def _follow_understeer(self, speed_mps: float) -> None:
        """The schedule's model follows the understeer gradient the online
        estimate has taken: one point a period (about 2 ms each, in
        :meth:`idle`), the speed driven now first and then outward. Until a
        point is rebuilt, the old model serves there."""
        target = self.adaptation.understeer
        if target != self._model_understeer:
            log.info("the car's model: understeer gradient %.5f rad s^2/m (online estimate)", target)
            self._model_understeer = target
            try:
                self._model_vehicle = self.config.vehicle.with_understeer(target)
            except ValueError as err:  # bounded so it cannot, but a cycle must not fault on it: keep the model
                log.warning("no model for understeer %.5f (%s); keeping the one in use", target, err)
                self._rebuild = []
                return
            here, n = self.schedule.index(speed_mps), len(self.schedule.points)
            self._rebuild = sorted(range(n), key=lambda i: abs(i - here), reverse=True)  # popped nearest first
        if self._rebuild:
            self.schedule.rebuild(self._rebuild.pop(), self._model_vehicle)

    @property
    def model_understeer(self) -> float:
        """The understeer gradient of the model being built (CTRL_ADAPT's)."""
        return self._model_vehicle.understeer_gradient_rad_per_mps2

    def restore_adaptation(self, state: dict) -> str:
        """Start from estimates kept across a restart; returns why they were not used ("" if they were).
        A learnt understeer is built into the whole schedule now, before the first cycle."""
        why = self.adaptation.restore(state)
        self.estimator.set_latencies(*self.adaptation.latencies)
        if self.config.adaptation.enabled:
            self._follow_understeer(math.nan)
            while self._rebuild:
                self._follow_understeer(math.nan)
        return why

    def _limit_at(self, speed_mps: float, t_ns: int | None) -> float:
        """The angle limit at the speed driven, as stated (the
        lateral-acceleration limit at that very speed, not its grid cell's),
        lowered only where the rate limit could not follow its fall
        (:meth:`hil.control.mpc.MpcConfig.feasible_limit_at`); the configured
        vehicle's: an estimate never moves a limit. Below the schedule, its
        lowest speed's; an unknown speed, its highest's. Never below a rate
        step (beyond an oversteering car's critical speed no angle keeps to a
        lateral acceleration; the schedule refuses one below it, and the
        controller does not steer beyond the schedule)."""
        mpc = self.config.mpc
        ahead = self._speed_ahead_mps
        last_ns = self._speed_monitor.last_ok_ns
        if t_ns is not None and last_ns is not None and t_ns > last_ns:
            # the speed is this old: the car may have gained this much more (a late, lost or refused frame)
            ahead += mpc.accel_max_mps2 * (t_ns - last_ns) * 1e-9
        key = (speed_mps, ahead)
        limit = self._limit_memo.get(key)
        if limit is None:  # the same two keys tick after tick at a steady speed (VEH_SPEED every other period)
            lo, hi = self._speed_range
            v = max(speed_mps, lo) if math.isfinite(speed_mps) else hi
            limit = max(mpc.feasible_limit_at(self.config.vehicle, v, ahead), mpc.du_max_rad)
            if len(self._limit_memo) >= LIMIT_MEMO_SIZE:
                self._limit_memo.clear()
            self._limit_memo[key] = limit
        return limit

    def _angle_limit(self, u_max_rad: float) -> None:
        """The angle limit of the speed in use, for the output and the request
        shaping alike (the MPC of that speed was built with it)."""
        if u_max_rad != self.output.u_max:
            self.output.u_max = u_max_rad
            self.requests.limits = self.requests.limits._replace(angle_rad=u_max_rad)

    def _no_plan(self, qp_failed: bool) -> bool:
        """Nothing to steer by: no plan was ever made, or this tick has none
        and the last one has run out."""
        return self.receding.plan is None or (qp_failed and self.receding.exhausted)

    def _command_for(self, mode: Mode, u_req: float, eps) -> SteerCommand:
        if mode is Mode.STEER:
            return SteerCommand(u_req - self.offset_rad, True)  # the EPS's angle for the wheels' u_req
        if mode is Mode.HOLD:
            return SteerCommand(self.output.last.angle_rad, True)
        if mode is Mode.RAMP:
            return SteerCommand(self._ramp_end(), True)  # the output turns this into one rate-limited step
        if mode is Mode.PASSIVE:
            # Not steering: the EPS follows the driver, so the MPC's u(k-1) is the wheel angle.
            return SteerCommand(eps.steer_angle_rad if eps is not None else 0.0, False)
        return SteerCommand(0.0, False)  # RELEASE, FAULT

    @property
    def last_command(self) -> SteerCommand:
        """The last command made (and sent, unless the deadline guard sent its own)."""
        return self.output.last

    @property
    def state(self) -> ControllerState:
        return self.supervisor.state

    @property
    def reason(self) -> int:
        return self.supervisor.reason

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

    def _send(self, command: SteerCommand, solved: bool, t_ns: int) -> TickResult:
        command = self.output.limit(command, t_ns)
        self.estimator.commanded(command.angle_rad + self.offset_rad)
        speed = self.inputs.latest("VEH_SPEED")
        self.adaptation.commanded(command.angle_rad, speed.speed_mps if speed is not None else 0.0)
        if self.stats.ticks % self._adapt_periods == 0:
            e, enabled = self.adaptation.estimates, self.config.adaptation.enabled
            # The latest only: a shell that never asks for outgoing() holds one frame.
            frame = AdaptationFrame(
                e.camera_steps, e.actuator_steps, e.camera_confident, e.actuator_confident,
                e.yaw_gain, e.steer_offset_rad, e.yaw_confident, enabled,
                self.model_understeer,
            )  # fmt: skip
            self._adapt_frame = self.codec.encode(frame)
        return TickResult(self.codec.encode(command), command, self.state, self.reason, solved)

    def idle(self) -> None:
        """Work that waits until the cycle's frames are out (the shell calls
        it then, in the period's slack): a point of the schedule rebuilt for
        a learnt understeer (about 2 ms), so that no command waits for it."""
        if self.config.adaptation.enabled:
            speed = self.inputs.latest("VEH_SPEED")
            self._follow_understeer(speed.speed_mps if speed is not None else math.nan)

    def fallback(self, t_ns: int) -> Callable[[], tuple[SteerCommand, tuple[int, bytes]]]:
        """The command to send if the cycle of ``t_ns`` misses its deadline, as
        a function of immutable values only: the service's deadline guard may
        call it from its own thread while :meth:`tick` runs. It carries the
        counter the cycle's own EPS_CMD would have, so exactly one of the two
        goes out.

        Active: the next step of the last plan, within the limits; otherwise
        the last command again."""
        last, plan, age = self.output.last, self.receding.plan, self.receding.age + 1
        counter = self.codec.next_counter("EPS_CMD")
        speed = self.inputs.latest("VEH_SPEED")
        if speed is not None:  # the limit of the speed known now, not of the last tick's
            self._angle_limit(self._limit_at(speed.speed_mps, t_ns))
        codec, u_max, du_max = self.codec, self.output.u_max, self.output.step_at(t_ns)
        offset, centre = self.offset_rad, self.output.centre
        steering = self.state is ControllerState.ACTIVE and last.active and plan is not None

        def make() -> tuple[SteerCommand, tuple[int, bytes]]:
            angle = plan.input_at(age) - offset if steering else last.angle_rad  # the plan is the wheels'
            command = SteerCommand(limit_steer_about(angle, last.angle_rad, centre, u_max, du_max), last.active)
            return command, codec.encode(command, counter)

        return make

    def fallback_sent(self, command: SteerCommand) -> None:
        """The deadline guard sent ``command`` instead of this cycle's own."""
        self.output.replaced(command)
        self.estimator.correct_last(command.angle_rad + self.offset_rad)

    def status(self, cycle_time_us: int, deadline_missed: bool) -> tuple[int, bytes]:
        """The CTRL_STATUS frame for the cycle that just ended."""
        stats = self.stats
        stats.deadline_misses += deadline_missed
        status = ControllerStatus(
            self.state,
            self.reason,
            int(cycle_time_us),
            int(round(stats.solve_time_s * 1e6)),
            stats.iterations,
            stats.deadline_misses,
            self.requests.limited,
        )
        return self.codec.encode(status)

    def release(self) -> tuple[int, bytes]:
        """A final inactive command (on shutdown)."""
        command = SteerCommand(0.0, False)
        self.output.replaced(command)
        return self.codec.encode(command)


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
