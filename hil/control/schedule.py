"""Gain scheduling on speed: the model, its Kalman gain and a ready MPC solver
for every point of a speed grid, all built at start-up. Switching speed in the
loop is a lookup, so it never costs a rebuild inside the 10 ms cycle. The
angle limit is not the grid's: each tick sets the one of the speed driven.

A point can be rebuilt for another model of the car (:meth:`SpeedSchedule.rebuild`,
one point about 2 ms): the controller does so, one point a period, when its
online estimate of the car's understeer changes. The angle limits stay those
of the configured vehicle: an estimate never moves a limit."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hil.control.estimator import EstimatorConfig, filter_gains
from hil.control.model import DiscreteModel, discretise, lateral_error_model
from hil.control.mpc import Mpc, MpcConfig, condense
from hil.control.prediction import lift
from hil.control.vehicle import VehicleParams
from hil.tables import ConfigError


@dataclass(frozen=True)
class OperatingPoint:
    speed_mps: float
    model: DiscreteModel
    gain: np.ndarray  #: steady-state Kalman gain
    mpc: Mpc
    yaw_gain: np.ndarray  #: of the yaw rates between the camera's time and now (estimator.yaw_rate_gain)

    @property
    def u_max_rad(self) -> float:
        """The angle limit of the MPC's box now (the controller sets the one of the speed driven)."""
        return self.mpc.u_max_rad


class SpeedSchedule:
    def __init__(
        self,
        vehicle: VehicleParams,
        lookahead_m: float,
        mpc: MpcConfig,
        estimator: EstimatorConfig,
        speed_min_mps: float,
        speed_max_mps: float,
        speed_step_mps: float,
    ) -> None:
        n = int(round((speed_max_mps - speed_min_mps) / speed_step_mps)) + 1
        self.speeds = speed_min_mps + speed_step_mps * np.arange(n)
        self._min, self._step = speed_min_mps, speed_step_mps
        half = 0.5 * speed_step_mps
        _check_limits(vehicle, mpc, np.concatenate([self.speeds - half, self.speeds + half]))
        self.vehicle = vehicle  #: the configured one: the angle limits' (and the model's until rebuilt)
        self._args = (lookahead_m, mpc, estimator, speed_step_mps)
        self.points = [build_point(vehicle, vehicle, float(v), *self._args) for v in self.speeds]
        #: The model vehicle each point was built for.
        self.models = [vehicle] * n

    def rebuild(self, index: int, model_vehicle: VehicleParams) -> None:
        """Point ``index`` for a car of ``model_vehicle``'s dynamics, within the configured limits."""
        self.points[index] = build_point(model_vehicle, self.vehicle, float(self.speeds[index]), *self._args)
        self.models[index] = model_vehicle

    def index(self, speed_mps: float) -> int:
        """The grid point nearest to ``speed_mps`` (clamped to the grid; the lowest if not finite)."""
        if not math.isfinite(speed_mps):
            return 0
        i = int(round((speed_mps - self._min) / self._step))
        return min(max(i, 0), len(self.points) - 1)

    def at(self, speed_mps: float) -> OperatingPoint:
        """The grid point nearest to ``speed_mps`` (clamped to the grid)."""
        return self.points[self.index(speed_mps)]


def build_point(
    model_vehicle: VehicleParams,
    limit_vehicle: VehicleParams,
    speed: float,
    lookahead_m: float,
    mpc_config: MpcConfig,
    est_config: EstimatorConfig,
    step: float,
) -> OperatingPoint:
    """One grid point: the model, filter and MPC of ``model_vehicle`` at
    ``speed``, with the angle limit ``limit_vehicle`` gives."""
    model = discretise(lateral_error_model(model_vehicle, speed, lookahead_m), mpc_config.dt_s)
    # The box it is built with; the controller sets the limit of the speed
    # driven on every tick (Mpc.set_angle_limit), the stated one at that speed.
    limited = mpc_config.at_speed(limit_vehicle, speed + 0.5 * step)
    mpc = Mpc(condense(lift(model, mpc_config.horizon), limited))
    gain, yaw_gain = filter_gains(model, est_config)
    return OperatingPoint(speed, model, gain, mpc, yaw_gain)


def _check_limits(vehicle: VehicleParams, mpc: MpcConfig, speeds: np.ndarray) -> None:
    """The angle limit at every speed the schedule serves must be positive and
    at least one period's rate step: else a clear error before the car steers."""
    limits = [mpc.feasible_limit_at(vehicle, float(v)) for v in speeds]
    for v, u_max in zip(speeds, limits):
        if not u_max > 0.0:
            critical = math.sqrt(vehicle.wheelbase_m / -vehicle.understeer_gradient_rad_per_mps2)
            raise ConfigError(
                f"mpc.a_lat_max_mps2: the vehicle oversteers (critical speed {critical:.1f} m/s), so at "
                f"{v:g} m/s no steer angle keeps to a lateral acceleration; set a_lat_max_mps2 = inf or lower "
                "timing.speed_max_mps below the critical speed"
            )
    tightest = min(limits)
    if mpc.du_max_rad > tightest:
        v = float(speeds[limits.index(tightest)])
        largest = math.floor(tightest / mpc.dt_s * 1e4) / 1e4  # rounded down: following the advice passes
        raise ConfigError(
            f"mpc.rate_max_rps = {mpc.rate_max_rps:g} steps {mpc.du_max_rad:g} rad a period, more than the angle "
            f"limit of {tightest:g} rad that mpc.a_lat_max_mps2 = {mpc.a_lat_max_mps2:g} gives at {v:g} m/s: "
            f"at most {largest:g} rad/s, or a larger a_lat_max_mps2"
        )
