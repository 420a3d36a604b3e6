"""What a plant run saw and did, apart from the dynamics: the frame counts, the
controller's commands and status per step, the lateral error, the time series,
and the summary and fault reports made of them. The emulator (and its shell,
the plant node) tell it what happened; nothing here changes the run."""

from __future__ import annotations

import csv
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from hil.wire.frames import ControllerState, ControllerStatus, SteerCommand

SERIES_COLUMNS = (
    "t_s", "e_yL_m", "e_yL_ref_m", "e_y_m", "e_psi_rad", "e_psi_ref_rad", "yaw_rate_rps",
    "speed_mps", "steer_request_rad", "request_active", "steer_rad", "eps_state",
)  # fmt: skip

#: The error at which the driver must have been told to take over (issue 22): the take-over lead's.
TAKEOVER_ERROR_M = 0.5

#: CTRL_STATUS.DeadlineMisses is sent modulo this.
DEADLINE_MISSES_MODULO = 128


class RunRecord:
    def __init__(self, keep_series: bool, keep_log: bool, wheel_offset_rad: float = 0.0) -> None:
        self._keep_series = keep_series
        self._keep_log = keep_log  #: the per-step logs the fault reports read
        #: step -> (state, reason, limited) of the CTRL_STATUS that followed the step's EPS_CMD
        self.status_log: dict[int, tuple[int, int, bool]] = {}
        self.command_log: dict[int, SteerCommand] = {}  #: step -> the EPS_CMD received in it
        self.command_counters: list[int] = []
        self.rows: list[tuple] = []  #: the time series (SERIES_COLUMNS), when kept
        self.frames_sent = 0
        self.frames_received = 0
        self.commands_received = 0
        self.lost_commands = 0
        self.max_abs_steer_rad = 0.0
        self.max_steer_step_rad = 0.0  #: between active commands of consecutive steps
        self.limit_violations = 0  #: commands beyond the limits given to :meth:`watch_limits`
        #: (step, {"angle_rad" or "step_rad": value, "limit": "angle" or "rate"}) of each
        self.violation_log: list[tuple[int, dict]] = []
        self._limits: tuple[Callable[[float], float], float, float] | None = None
        self._wheel_offset_rad = wheel_offset_rad  #: the wheels' offset from the EPS's angle (the plant's truth)
        self._previous: tuple[int, SteerCommand] | None = None
        self.cycle_us: list[int] = []  #: as the controller reports them in CTRL_STATUS
        self.response_us: list[int] = []  #: lock-step: from SIM_STEP sent to EPS_CMD received, as seen here
        self.deadline_misses = 0
        self.limited_cycles = 0
        self.active_status_frames = 0  #: CTRL_STATUS frames that said ACTIVE
        self.dropouts = 0  #: times the controller left ACTIVE after it had been
        self._was_active = False
        self._limited = False  #: the last CTRL_STATUS said Limited
        self._misses_wire: int | None = None
        #: The largest |error| while the controller steered (its last
        #: CTRL_STATUS said ACTIVE) and did not say Limited: off the reference
        #: without telling the driver it cannot follow. Before it engages the
        #: driver has the car (a start off the lane is the scenario's, not the
        #: controller's); one that never engages has active_fraction to say so.
        self.max_unflagged_error_m = 0.0
        self.final_error_m = 0.0  #: |error| at the last step
        #: The largest |error| of the centre of gravity (not the look-ahead point): the car in its lane.
        self.max_cg_error_m = 0.0
        #: The take-over warning's lead: from Limited raised to the car first
        #: TAKEOVER_ERROR_M off while steering, s (negative: it came that
        #: late; -inf: never; None: the car was never that far off).
        self.takeover_lead_s: float | None = None
        self._limited_since_s: float | None = None  #: when the Limited now on was raised
        self._off_at_s: float | None = None  #: first TAKEOVER_ERROR_M off while steering, unflagged
        self._t_s = 0.0
        self._command_step = 0
        self._err_sq = 0.0  # running figures, so a run without a kept series still has its summary
        self._err_max = 0.0

    def watch_limits(self, angle_limit: Callable[[float], float], du_max_rad: float, tolerance_rad: float) -> None:
        """Count every active command beyond ``angle_limit(speed)``, or a step
        beyond ``du_max_rad`` from the previous step's, by more than ``tolerance_rad``."""
        self._limits = (angle_limit, du_max_rad + tolerance_rad, tolerance_rad)

    # -- what happened ----------------------------------------------------------

    def sent(self, frames: int) -> None:
        self.frames_sent += frames

    def received(self) -> None:
        self.frames_received += 1

    def command(self, step: int, command: SteerCommand, counter: int, speed_mps: float) -> None:
        """A valid EPS_CMD arrived in ``step``, the car at ``speed_mps``."""
        self.commands_received += 1
        if self._keep_log:
            self.command_log[step] = command
        self.command_counters.append(counter)
        self._command_step = step
        if command.active:
            self.max_abs_steer_rad = max(self.max_abs_steer_rad, abs(command.angle_rad))
            previous = self._previous
            step_rad = 0.0
            if previous is not None and previous[0] == step - 1 and previous[1].active:
                step_rad = abs(command.angle_rad - previous[1].angle_rad)
                self.max_steer_step_rad = max(self.max_steer_step_rad, step_rad)
            if self._limits is not None:
                angle_limit, step_limit, tolerance = self._limits
                beyond = False
                # The angle limit is the wheels' about straight ahead: the
                # command plus the wheels' offset (a controller that
                # compensates the offset is sent the EPS's angle for it).
                if abs(command.angle_rad + self._wheel_offset_rad) > angle_limit(speed_mps) + tolerance:
                    self.violation_log.append((step, {"angle_rad": command.angle_rad, "limit": "angle"}))
                    beyond = True
                if step_rad > step_limit:
                    self.violation_log.append((step, {"step_rad": step_rad, "limit": "rate"}))
                    beyond = True
                self.limit_violations += beyond
        self._previous = (step, command)

    def status(self, status: ControllerStatus) -> None:
        """A valid CTRL_STATUS arrived: it follows its cycle's EPS_CMD, possibly after the plant moved on."""
        if self._keep_log:
            self.status_log[self._command_step] = (int(status.state), status.reason, status.limited)
        self.limited_cycles += status.limited
        if status.limited and not self._limited:
            self._limited_since_s = self._t_s
            if self._off_at_s is not None and self.takeover_lead_s == -math.inf:
                self.takeover_lead_s = self._off_at_s - self._t_s  # it came, late
        elif not status.limited:
            self._limited_since_s = None
        self._limited = bool(status.limited)
        active = status.state == ControllerState.ACTIVE
        self.active_status_frames += active
        self.dropouts += self._was_active and not active
        self._was_active = active
        self.cycle_us.append(status.cycle_time_us)
        if self._misses_wire is not None:
            self.deadline_misses += (status.deadline_misses - self._misses_wire) % DEADLINE_MISSES_MODULO
        self._misses_wire = status.deadline_misses

    def lost_command(self) -> None:
        """A step passed without its EPS_CMD."""
        self.lost_commands += 1

    def response(self, us: int) -> None:
        """Lock-step: the EPS_CMD came ``us`` after the step's SIM_STEP went out."""
        self.response_us.append(us)

    def step(self, row: tuple, cg_ref_m: float = 0.0) -> None:
        """The state of one step, in SERIES_COLUMNS: its lateral error counts;
        ``cg_ref_m``: the reference of the centre of gravity's offset then (the
        target's lateral position, not its look-ahead value)."""
        err = row[2] - row[1]
        self._err_sq += err * err
        self._err_max = max(self._err_max, abs(err))
        self.final_error_m = float(abs(err))
        self.max_cg_error_m = max(self.max_cg_error_m, float(abs(cg_ref_m - row[3])))
        if self._was_active and not self._limited:
            self.max_unflagged_error_m = max(self.max_unflagged_error_m, float(abs(err)))
        self._t_s = float(row[0])
        if self._was_active and self.takeover_lead_s is None and abs(err) > TAKEOVER_ERROR_M:
            if self._limited_since_s is not None:
                self.takeover_lead_s = self._t_s - self._limited_since_s
            else:
                self._off_at_s, self.takeover_lead_s = self._t_s, -math.inf
        if self._keep_series:
            self.rows.append(row)

    # -- what it says -----------------------------------------------------------

    def summary(self, name: str, model: str, steps: int, dt_s: float, fault_reports: list[dict]) -> dict:
        cyc = np.array(self.cycle_us) if self.cycle_us else None
        return {
            "scenario": name,
            "model": model,
            "duration_s": round(steps * dt_s, 6),
            "rms_eyL_error_m": float(np.sqrt(self._err_sq / max(steps, 1))),
            "max_eyL_error_m": float(self._err_max),
            "max_abs_steer_rad": self.max_abs_steer_rad,
            "frames": {
                "sent": self.frames_sent,
                "received": self.frames_received,
                "commands": self.commands_received,
                "lost_commands": self.lost_commands,
            },
            "controller": {
                "cycle_us": None if cyc is None else _percentiles(cyc),
                "deadline_misses": self.deadline_misses,
                #: cycles whose CTRL_STATUS said the limits could not follow (shaped or refused request)
                "limited_cycles": self.limited_cycles,
                "status_frames": len(self.cycle_us),
                "response_us_seen_by_plant": _percentiles(np.array(self.response_us)) if self.response_us else None,
            },
            "faults": fault_reports,
        }

    def write_series(self, path: Path) -> None:
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(SERIES_COLUMNS)
            for row in self.rows:
                w.writerow([f"{v:.9g}" if isinstance(v, float) else v for v in row])


def _percentiles(values: np.ndarray) -> dict[str, float]:
    return {
        "p50": float(np.percentile(values, 50)),
        "p99": float(np.percentile(values, 99)),
        "max": float(values.max()),
    }
