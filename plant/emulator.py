"""The plant's pure core: one step of the vehicle, its EPS and its sensors.

Per step ``k`` (time ``t_k = k Tc``): :meth:`Emulator.frames` gives the sensor
frames describing the state at ``t_k``; the controller's answer goes to
:meth:`Emulator.on_frame`; :meth:`Emulator.advance` applies the EPS over
``[t_k, t_k+1)`` and moves the vehicle on. No bus, no clock.
"""

from __future__ import annotations

import numpy as np

from hil.control.presets import DEFAULT_PRESET
from hil.control.presets import PRESETS as MPC_PRESETS
from hil.control.reference import TargetFollower
from hil.control.vehicle import PRESETS
from hil.errors import UserError
from hil.wire.codec import Codec
from hil.wire.frames import LatRequest, SimStep, SteerCommand, VehicleSpeed
from hil.wire.matrix import CanMatrix
from hil.wire.receive import Reason
from hil.wire.secoc import SecOC
from plant.eps import Eps
from plant.faults import FaultInjector
from plant.record import RunRecord
from plant.report import TOLERANCE_RAD, fault_report
from plant.road import Road
from plant.scenario import Scenario
from plant.sensors import Camera, ImuModel
from plant.vehicles import LinearVehicle, NonlinearVehicle


class Emulator:
    def __init__(
        self, scenario: Scenario, matrix: CanMatrix, keep_series: bool = True, secoc: SecOC | None = None
    ) -> None:
        """``secoc``: with an authenticated matrix, the plant's keys and freshness
        values (:func:`hil.wire.secoc.for_node`, sending the sensors and verifying EPS_CMD)."""
        self.scenario = scenario
        self.matrix = matrix
        if matrix.secured and secoc is None:
            raise UserError(f"{matrix.path} is an authenticated matrix: the plant needs its keys (--keys)")
        self.secoc = secoc
        self.codec = Codec(matrix, secoc)
        self._sync_ids = (matrix.sync.sync_id, matrix.sync.request_id) if matrix.sync is not None else ()
        self.period_ns = matrix["CAM_LANE"].cycle_ns
        self.dt = self.period_ns * 1e-9
        self.n_steps = int(round(scenario.duration_s / self.dt))
        road = Road(scenario.road)
        v0 = scenario.speed_at(0.0)
        if scenario.model == "linear":
            params = scenario.vehicle_scale.apply(PRESETS[scenario.vehicle])
            self.vehicle = LinearVehicle(params, scenario.lookahead_m, self.dt, road, v0)
        else:
            self.vehicle = NonlinearVehicle(self.dt, road, v0, scale=scenario.vehicle_scale)
        self.vehicle.place(scenario.initial_offset_m, scenario.initial_heading_rad)
        self.eps = Eps(scenario.eps, matrix["EPS_CMD"].cycle_ns, self.dt)
        rng = np.random.default_rng(scenario.seed)
        self.camera = Camera(scenario.camera, scenario.lookahead_m, rng)
        self.imu = ImuModel(scenario.imu, rng)
        self.follower = TargetFollower()
        self.injector = FaultInjector(scenario.faults, self.codec, scenario.seed)
        self._requests = sorted(scenario.requests, key=lambda r: r.t_s)
        self._target = (0.0, 1.0)
        self.k = 0
        self.record = RunRecord(
            keep_series, keep_log=keep_series or bool(scenario.faults), wheel_offset_rad=scenario.eps.angle_offset_rad
        )
        # Until told the controller's own (hil/tools/pairing.py), commands are
        # judged by the default preset's limits for this vehicle.
        mpc, vehicle = MPC_PRESETS[DEFAULT_PRESET], PRESETS[scenario.vehicle]
        self.record.watch_limits(lambda v: mpc.angle_limit_at(vehicle, v), mpc.du_max_rad, TOLERANCE_RAD)
        self.last_command: SteerCommand | None = None
        self._speed_sent = v0  #: the speed of the last VEH_SPEED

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
        self._note_speed_sent(out)
        if lockstep:
            out.append(self.codec.encode(SimStep(self.k)))
        out = self.outgoing() + out
        self.record.sent(len(out))
        return out

    def outgoing(self) -> list[tuple[int, bytes]]:
        """Freshness synchronisation to send now (requests for EPS_CMD, answers for the sensors)."""
        return self.secoc.take_outgoing() if self.secoc is not None else []

    def _note_speed_sent(self, out: list[tuple[int, bytes]]) -> None:
        """The speed of the last good VEH_SPEED that went out, as the
        controller decodes it (quantised, and after the faults): the speed its
        limits are judged at."""
        speed_id = self.matrix["VEH_SPEED"].frame_id
        for frame_id, data in out:
            if frame_id == speed_id:
                decoded = self.codec.decode(frame_id, data, verify=False)  # our own frame: no MAC to check
                if decoded.ok and decoded.name == "VEH_SPEED":
                    self._speed_sent = decoded.record.speed_mps

    def frames_again(self, lockstep: bool = True) -> list[tuple[int, bytes]]:
        """The frames of step 0 once more, while waiting for a controller to start."""
        if self.k != 0:
            raise RuntimeError("only step 0 is repeated")
        if self.secoc is not None:
            # Our first request may have gone out before the controller was up: ask again with
            # each repetition, so that its first command, which may be its only one, verifies.
            self.secoc.request_unsynced()
        return self.frames(lockstep=lockstep)

    def on_frame(self, frame_id: int, data: bytes, now_ns: int | None = None, **flags) -> str | None:
        """Take a frame from the bus; returns the name of a valid EPS_CMD or CTRL_STATUS.
        ``now_ns``: the shell's clock, which paces the freshness requests (the
        emulator's own time stands still while it waits for a controller)."""
        self.record.received()
        pace = self.t_ns if now_ns is None else now_ns
        if frame_id in self._sync_ids and not flags.get("is_extended") and not flags.get("is_remote"):
            if not flags.get("is_error"):
                self.secoc.on_sync_frame(frame_id, data, pace)
            return None
        decoded = self.codec.decode(frame_id, data, **flags, t_ns=pace)
        if decoded.name == "EPS_CMD":
            # A repeated counter is no new command (the controller's repeat of a step-0 command).
            if self.eps.on_command(decoded, self.t_ns) is not Reason.COUNTER_STUCK and decoded.ok:
                self.last_command = decoded.record
                # Judged at the speed the controller was told: its limits follow what it knows.
                self.record.command(self.k, decoded.record, decoded.counter, self._speed_sent)
                return "EPS_CMD"
        elif decoded.name == "CTRL_STATUS" and decoded.ok:
            self.record.status(decoded.record)
            return "CTRL_STATUS"
        return None

    def advance(self) -> None:
        pose = self.vehicle.pose()
        t_s = self.k * self.dt
        self.eps.step(self.t_ns)
        ref = self.follower.outputs(np.array([t_s]), pose.speed_mps, self.scenario.lookahead_m)[0]
        cmd = self.last_command or SteerCommand(0.0, False)
        e_yl = pose.e_y_m + self.scenario.lookahead_m * pose.e_psi_rad
        self.record.step(
            (
                t_s, e_yl, ref[0], pose.e_y_m, pose.e_psi_rad, ref[1], pose.yaw_rate_rps, pose.speed_mps,
                cmd.angle_rad, int(cmd.active), self.eps.angle, int(self.eps.state),
            ),
            self.follower.lateral_at(t_s),
        )  # fmt: skip
        self.vehicle.step(self.eps.road_wheel_rad, self.scenario.speed_at(t_s + self.dt))
        self.k += 1

    def summary(self) -> dict:
        sc = self.scenario
        reports = [fault_report(f, self.record, self.k, self.dt) for f in sc.faults]
        summary = self.record.summary(sc.name, sc.model, self.k, self.dt, reports)
        if self.secoc is not None:
            rx = self.secoc.receivers["EPS_CMD"]
            summary["secoc"] = {
                "rejected_commands": rx.rejected,  #: EPS_CMD frames whose MAC did not verify: never applied
                "unsynced_commands": rx.unsynced,  #: dropped while waiting for EPS_CMD's freshness value
                "syncs": rx.syncs,
                "sync_answers_sent": self.secoc.answers,
                "sync_rejected": self.secoc.sync_rejected,
                "sync_requests_unanswered": self.secoc.sync_unanswered,
                "sync_requests_refused": self.secoc.requests_refused,  #: forged or replayed
            }
        return summary
