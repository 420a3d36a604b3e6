"""Typed records at the CAN boundary, one per message of ``dbc/hil.dbc``.

Named tuples: immutable, and cheap enough to make several per 10 ms tick.
Units are in the field names; signs follow the DBC (positive to the left).
"""

from __future__ import annotations

import enum
from typing import NamedTuple


class LaneQuality(enum.IntEnum):
    NONE = 0
    LOW = 1
    MEDIUM = 2
    HIGH = 3


class EpsState(enum.IntEnum):
    NOT_READY = 0
    READY = 1
    ACTIVE = 2
    FAULT = 3


class ControllerState(enum.IntEnum):
    INIT = 0
    READY = 1
    ACTIVE = 2
    DEGRADED = 3  #: inputs lost while active: holding, then ramping the request out
    FAULT = 4


class CameraLane(NamedTuple):
    lat_offset_m: float  #: e_yL, desired minus actual, at the look-ahead distance
    heading_err_rad: float  #: e_psi, desired minus actual
    curvature_1pm: float
    quality: LaneQuality


class Imu(NamedTuple):
    yaw_rate_rps: float
    lat_accel_mps2: float


class VehicleSpeed(NamedTuple):
    speed_mps: float


class EpsStatus(NamedTuple):
    state: EpsState
    steer_angle_rad: float
    driver_torque_nm: float


class SteerCommand(NamedTuple):
    angle_rad: float
    active: bool


class LatRequest(NamedTuple):
    target_offset_m: float
    duration_s: float


class ControllerStatus(NamedTuple):
    state: ControllerState
    reason: int
    cycle_time_us: int
    solve_time_us: int
    qp_iterations: int
    deadline_misses: int  #: total count; sent modulo 128
    #: The request or the road asks for more than the steer limits give (see the DBC).
    limited: bool = False


class Adaptation(NamedTuple):
    """What the controller has learnt of the car online (hil/control/adaptation.py)."""

    camera_latency_steps: int  #: compensated now
    actuator_latency_steps: int  #: compensated now (dead time plus lag)
    camera_confident: bool  #: the online estimate backs the camera latency in use
    actuator_confident: bool
    yaw_gain: float  #: the car's yaw response over the configured vehicle's (1 until known)
    steer_offset_rad: float  #: the wheel stands this far left of the angle reported (0 until known)
    yaw_confident: bool
    enabled: bool  #: [adaptation] enabled: false sends the configured latencies, never confident
    #: The vehicle model's understeer gradient now, rad s^2/m (the configured car's until learnt)
    understeer_rad_per_mps2: float = 0.0


class SimStep(NamedTuple):
    """Lock-step marker of the plant emulator (simulation only)."""

    step: int


Record = (
    CameraLane | Imu | VehicleSpeed | EpsStatus | SteerCommand | LatRequest | ControllerStatus | Adaptation | SimStep
)
