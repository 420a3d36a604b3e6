"""Camera and IMU models: latency, noise, bias. Quantisation happens where it
does on a real bus, in the DBC's resolution when the frame is encoded."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from hil.wire.frames import CameraLane, Imu, LaneQuality
from plant import bounds
from plant.vehicles import Pose

LANE_RANGE_M = 9.9  # inside the DBC ranges of CAM_LANE and IMU
HEADING_RANGE_RAD = 0.59
YAW_RANGE_RPS = 1.29
ACCEL_RANGE_MPS2 = 19.9


#: Half a second: a camera later than that is broken, not slow (and the EPS's
#: dead time has the same bound).
MAX_LATENCY_STEPS = 50


@dataclass(frozen=True)
class CameraParams:
    latency_steps: int = 0
    lat_offset_noise_m: float = 0.0
    heading_noise_rad: float = 0.0

    def __post_init__(self) -> None:
        # A noise wider than the sensor's whole range is no longer a measurement.
        bounds.whole("latency_steps", self.latency_steps, 0, MAX_LATENCY_STEPS)
        bounds.number("lat_offset_noise_m", self.lat_offset_noise_m, 0.0, LANE_RANGE_M, "m")
        bounds.number("heading_noise_rad", self.heading_noise_rad, 0.0, HEADING_RANGE_RAD, "rad")


@dataclass(frozen=True)
class ImuParams:
    yaw_rate_noise_rps: float = 0.0
    yaw_rate_bias_rps: float = 0.0
    lat_accel_noise_mps2: float = 0.0

    def __post_init__(self) -> None:
        bounds.number("yaw_rate_noise_rps", self.yaw_rate_noise_rps, 0.0, YAW_RANGE_RPS, "rad/s")
        bounds.number("yaw_rate_bias_rps", self.yaw_rate_bias_rps, -YAW_RANGE_RPS, YAW_RANGE_RPS, "rad/s")
        bounds.number("lat_accel_noise_mps2", self.lat_accel_noise_mps2, 0.0, ACCEL_RANGE_MPS2, "m/s^2")


class Camera:
    def __init__(self, params: CameraParams, lookahead_m: float, rng: np.random.Generator) -> None:
        self.params, self.L, self.rng = params, lookahead_m, rng
        self._pipe: deque[CameraLane] = deque(maxlen=params.latency_steps + 1)

    def measure(self, pose: Pose) -> CameraLane:
        p = self.params
        e_psi = pose.e_psi_rad + p.heading_noise_rad * self.rng.standard_normal()
        e_yl = pose.e_y_m + self.L * pose.e_psi_rad + p.lat_offset_noise_m * self.rng.standard_normal()
        # Beyond the camera's range the lane is lost, as a real camera would report it.
        seen = abs(e_yl) <= LANE_RANGE_M and abs(e_psi) <= HEADING_RANGE_RAD
        quality = LaneQuality.HIGH if seen else LaneQuality.NONE
        e_yl = min(max(e_yl, -LANE_RANGE_M), LANE_RANGE_M)
        e_psi = min(max(e_psi, -HEADING_RANGE_RAD), HEADING_RANGE_RAD)
        self._pipe.append(CameraLane(e_yl, e_psi, pose.curvature_1pm, quality))
        return self._pipe[0]


class ImuModel:
    def __init__(self, params: ImuParams, rng: np.random.Generator) -> None:
        self.params, self.rng = params, rng

    def measure(self, pose: Pose) -> Imu:
        p = self.params
        r = pose.yaw_rate_rps + p.yaw_rate_bias_rps + p.yaw_rate_noise_rps * self.rng.standard_normal()
        a = pose.lat_accel_mps2 + p.lat_accel_noise_mps2 * self.rng.standard_normal()
        return Imu(min(max(r, -YAW_RANGE_RPS), YAW_RANGE_RPS), min(max(a, -ACCEL_RANGE_MPS2), ACCEL_RANGE_MPS2))
