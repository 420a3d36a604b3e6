"""Camera and IMU models: latency, noise, bias. Quantisation happens where it
does on a real bus, in the DBC's resolution when the frame is encoded."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from hil.can.frames import CameraLane, Imu, LaneQuality
from plant.vehicles import Pose


@dataclass(frozen=True)
class CameraParams:
    latency_steps: int = 0
    lat_offset_noise_m: float = 0.0
    heading_noise_rad: float = 0.0


@dataclass(frozen=True)
class ImuParams:
    yaw_rate_noise_rps: float = 0.0
    yaw_rate_bias_rps: float = 0.0
    lat_accel_noise_mps2: float = 0.0


class Camera:
    def __init__(self, params: CameraParams, lookahead_m: float, rng: np.random.Generator) -> None:
        self.params, self.L, self.rng = params, lookahead_m, rng
        self._pipe: deque[CameraLane] = deque(maxlen=params.latency_steps + 1)

    def measure(self, pose: Pose) -> CameraLane:
        p = self.params
        e_psi = pose.e_psi_rad + p.heading_noise_rad * self.rng.standard_normal()
        e_yl = pose.e_y_m + self.L * pose.e_psi_rad + p.lat_offset_noise_m * self.rng.standard_normal()
        self._pipe.append(CameraLane(e_yl, e_psi, pose.curvature_1pm, LaneQuality.HIGH))
        return self._pipe[0]


class ImuModel:
    def __init__(self, params: ImuParams, rng: np.random.Generator) -> None:
        self.params, self.rng = params, rng

    def measure(self, pose: Pose) -> Imu:
        p = self.params
        r = pose.yaw_rate_rps + p.yaw_rate_bias_rps + p.yaw_rate_noise_rps * self.rng.standard_normal()
        a = pose.lat_accel_mps2 + p.lat_accel_noise_mps2 * self.rng.standard_normal()
        return Imu(r, a)
