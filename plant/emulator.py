"""The plant's pure core: one step of the vehicle, its EPS and its sensors.

Per step ``k`` (time ``t_k = k Tc``): :meth:`Emulator.frames` gives the sensor
frames describing the state at ``t_k``; the controller's answer goes to
:meth:`Emulator.on_frame`; :meth:`Emulator.advance` applies the EPS over
``[t_k, t_k+1)`` and moves the vehicle on. No bus, no clock.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from hil.can.codec import Codec
from hil.can.frames import ControllerStatus, LatRequest, SimStep, SteerCommand, VehicleSpeed
from hil.can.matrix import CanMatrix
from hil.reference import TargetFollower
from hil.vehicle import PRESETS
from plant.eps import Eps
from plant.faults import FaultInjector
from plant.report import fault_report
from plant.road import Road
from plant.scenario import Scenario
from plant.sensors import Camera, ImuModel
from plant.vehicles import LinearVehicle, NonlinearVehicle

SERIES_COLUMNS = (
    "t_s", "e_yL_m", "e_yL_ref_m", "e_y_m", "e_psi_rad", "e_psi_ref_rad", "yaw_rate_rps",
    "speed_mps", "steer_request_rad", "request_active", "steer_rad", "eps_state",
)  # fmt: skip


class Emulator:
    def __init__(self, scenario: Scenario, matrix: CanMatrix, keep_series: bool = True) -> None:
        self.scenario = scenario
        self.matrix = matrix
        self.codec = Codec(matrix)
        self.period_ns = matrix["CAM_LANE"].cycle_ns
        self.dt = self.period_ns * 1e-9
        self.n_steps = int(round(scenario.duration_s / self.dt))
        road = Road(scenario.road)
        v0 = scenario.speed_at(0.0)
        if scenario.model == "linear":
            self.vehicle = LinearVehicle(PRESETS[scenario.vehicle], scenario.lookahead_m, self.dt, road, v0)
        else:
            self.vehicle = NonlinearVehicle(self.dt, road, v0)
        self.eps = Eps(scenario.eps, matrix["EPS_CMD"].cycle_ns, self.dt)
        rng = np.random.default_rng(scenario.seed)
        self.camera = Camera(scenario.camera, scenario.lookahead_m, rng)
        self.imu = ImuModel(scenario.imu, rng)
        self.follower = TargetFollower()
        self.injector = FaultInjector(scenario.faults, self.codec, scenario.seed)
        # Per step: the controller's CTRL_STATUS (state, reason) and EPS_CMD seen, for the fault report.
        self.status_log: dict[int, tuple[int, int, bool]] = {}  #: step -> (state, reason, limited)
        self.command_log: dict[int, SteerCommand] = {}
        self.command_counters: list[int] = []
        self._command_step = 0
        self._requests = sorted(scenario.requests, key=lambda r: r.t_s)
        self._target = (0.0, 1.0)
        self.k = 0
        self.rows: list[tuple] = []
        self._keep_series = keep_series
        self._keep_log = keep_series or bool(scenario.faults)  # the per-step logs the fault report reads
        self._err_sq = 0.0  # running figures, so a run without a kept series still has its summary
        self._err_max = 0.0
        # What the summary reports.
        self.frames_sent = 0
        self.frames_received = 0
        self.commands_received = 0
        self.lost_commands = 0
        self.max_abs_steer_rad = 0.0
        self.cycle_us: list[int] = []  #: as the controller reports them in CTRL_STATUS
        self.response_us: list[int] = []  #: lock-step: from SIM_STEP sent to EPS_CMD received, as seen here
        self._misses_wire: int | None = None
        self.deadline_misses = 0
        self.limited_cycles = 0
        self.last_command: SteerCommand | None = None

    @property
    def t_ns(self) -> int:
        return self.k * self.period_ns

    @property
    def done(self) -> bool:
        return self.k >= self.n_steps

    def _lat_request(self, t_s: float) -> tuple[float, float]:
        target = (0.0, 1.0)
        for r in self._requests:
            if r.t_s <= t_s + 1e-9:
                target = (r.target_m, r.duration_s)
        return target

    def frames(self, lockstep: bool) -> list[tuple[int, bytes]]:
        """Sensor frames of this step, the camera last (it is the controller's tick),
        after the active faults have done their work."""
        pose = self.vehicle.pose()
        t_s = self.k * self.dt
        records = [("IMU", self.imu.measure(pose))]
        if self.k % 2 == 0:  # VEH_SPEED is a 20 ms message
            records.append(("VEH_SPEED", VehicleSpeed(pose.speed_mps)))
        self.injector.apply_eps(self.eps, t_s)
        records.append(("EPS_STATUS", self.eps.status()))
        target = self._lat_request(t_s)
        changed = target != self._target or self.k == 0
        if changed:
            self.follower.request(target[0], target[1], t_s)
            self._target = target
        if changed or self.k % 10 == 0:  # every 100 ms, and at once on change
            records.append(("LAT_REQUEST", LatRequest(*target)))
        records.append(("CAM_LANE", self.camera.measure(pose)))
        out = self.injector.flood(t_s)
        for name, record in records:
            out.extend(self.injector.encode(name, record, t_s))
        if lockstep:
            out.append(self.codec.encode(SimStep(self.k)))
        self.frames_sent += len(out)
        return out

    def frames_again(self) -> list[tuple[int, bytes]]:
        """The frames of step 0 once more, while waiting for a controller to start."""
        if self.k != 0:
            raise RuntimeError("only step 0 is repeated")
        return self.frames(lockstep=True)

    def on_frame(self, frame_id: int, data: bytes, **flags) -> str | None:
        """Take a frame from the bus; returns the name of a valid EPS_CMD or CTRL_STATUS."""
        self.frames_received += 1
        decoded = self.codec.decode(frame_id, data, **flags)
        if decoded.name == "EPS_CMD":
            self.eps.on_command(decoded, self.t_ns)
            if decoded.ok:
                self.commands_received += 1
                self.last_command = decoded.record
                if self._keep_log:
                    self.command_log[self.k] = decoded.record
                self.command_counters.append(decoded.counter)
                self._command_step = self.k
                if decoded.record.active:
                    self.max_abs_steer_rad = max(self.max_abs_steer_rad, abs(decoded.record.angle_rad))
                return "EPS_CMD"
        elif decoded.name == "CTRL_STATUS" and decoded.ok:
            self._on_status(decoded.record)
            return "CTRL_STATUS"
        return None

    def _on_status(self, status: ControllerStatus) -> None:
        # CTRL_STATUS follows its cycle's EPS_CMD, possibly after the plant moved on.
        if self._keep_log:
            self.status_log[self._command_step] = (int(status.state), status.reason, status.limited)
        self.limited_cycles += status.limited
        self.cycle_us.append(status.cycle_time_us)
        if self._misses_wire is not None:
            self.deadline_misses += (status.deadline_misses - self._misses_wire) % 128  # sent modulo 128
        self._misses_wire = status.deadline_misses

    def advance(self) -> None:
        pose = self.vehicle.pose()
        t_s = self.k * self.dt
        self.eps.step(self.t_ns)
        ref = self.follower.outputs(np.array([t_s]), pose.speed_mps, self.scenario.lookahead_m)[0]
        cmd = self.last_command or SteerCommand(0.0, False)
        e_yl = pose.e_y_m + self.scenario.lookahead_m * pose.e_psi_rad
        err = ref[0] - e_yl
        self._err_sq += err * err
        self._err_max = max(self._err_max, abs(err))
        if self._keep_series:
            self.rows.append(
                (
                    t_s, e_yl, ref[0], pose.e_y_m, pose.e_psi_rad, ref[1], pose.yaw_rate_rps, pose.speed_mps,
                    cmd.angle_rad, int(cmd.active), self.eps.angle, int(self.eps.state),
                )
            )  # fmt: skip
        self.vehicle.step(self.eps.angle, self.scenario.speed_at(t_s + self.dt))
        self.k += 1

    def summary(self) -> dict:
        cyc = np.array(self.cycle_us) if self.cycle_us else None
        return {
            "scenario": self.scenario.name,
            "model": self.scenario.model,
            "duration_s": round(self.k * self.dt, 6),
            "rms_eyL_error_m": float(np.sqrt(self._err_sq / max(self.k, 1))),
            "max_eyL_error_m": float(self._err_max),
            "max_abs_steer_rad": self.max_abs_steer_rad,
            "frames": {
                "sent": self.frames_sent,
                "received": self.frames_received,
                "commands": self.commands_received,
                "lost_commands": self.lost_commands,
            },
            "controller": {
                "cycle_us": None
                if cyc is None
                else {
                    "p50": float(np.percentile(cyc, 50)),
                    "p99": float(np.percentile(cyc, 99)),
                    "max": float(cyc.max()),
                },
                "deadline_misses": self.deadline_misses,
                #: cycles whose CTRL_STATUS said the limits could not follow (shaped or refused request)
                "limited_cycles": self.limited_cycles,
                "status_frames": len(self.cycle_us),
                "response_us_seen_by_plant": None
                if not self.response_us
                else {
                    "p50": float(np.percentile(self.response_us, 50)),
                    "p99": float(np.percentile(self.response_us, 99)),
                    "max": float(max(self.response_us)),
                },
            },
            "faults": self.fault_reports(),
        }

    def fault_reports(self) -> list[dict]:
        return [fault_report(f, self) for f in self.scenario.faults]

    def write_series(self, path: Path) -> None:
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(SERIES_COLUMNS)
            for row in self.rows:
                w.writerow([f"{v:.9g}" if isinstance(v, float) else v for v in row])
