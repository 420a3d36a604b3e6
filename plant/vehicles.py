"""Vehicle models of the plant.

- ``linear``: the paper's lateral error model (eq. 1) discretised exactly at the
  step, so that a run can be compared with ``hil paper``;
- ``nonlinear``: the single-track drift model (STD) of the CommonRoad vehicle
  models, with Pacejka tyres that saturate and wheel dynamics, for the BMW 320i
  parameter set, driven along the road geometry.

Both report errors in the controller's convention: desired (lane centre) minus
actual, positive to the left.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hil.control.model import discretise, lateral_error_model
from hil.control.vehicle import VehicleParams
from plant import bounds
from plant.road import Road

#: Half or twice a car's own: beyond that it is another car, not the same one loaded or worn.
SCALE_RANGE = (0.5, 2.0)


@dataclass(frozen=True)
class VehicleScale:
    """How far the car is from its preset: tyres, load, temperature. The
    controller is not told (a campaign with the truth hidden varies these)."""

    cf: float = 1.0  #: front cornering stiffness
    cr: float = 1.0  #: rear cornering stiffness
    mass: float = 1.0
    inertia: float = 1.0  #: yaw inertia

    def __post_init__(self) -> None:
        for name in ("cf", "cr", "mass", "inertia"):
            bounds.number(name, getattr(self, name), *SCALE_RANGE, "times the preset's")

    def apply(self, params: VehicleParams) -> VehicleParams:
        return params.scaled(self.cf, self.cr, self.mass, self.inertia)


@dataclass(frozen=True)
class Pose:
    """What the sensors see after a step."""

    e_y_m: float  #: lateral error at the centre of gravity
    e_y_dot_mps: float
    e_psi_rad: float
    yaw_rate_rps: float
    lat_accel_mps2: float
    speed_mps: float
    curvature_1pm: float  #: of the road at the vehicle


class LinearVehicle:
    def __init__(self, params: VehicleParams, lookahead_m: float, dt_s: float, road: Road, speed_mps: float) -> None:
        self.params, self.L, self.dt, self.road = params, lookahead_m, dt_s, road
        self.x = np.zeros(4)  # [e_yL, de_y/dt, e_psi, psi_dot]
        self.s = 0.0
        self.speed = speed_mps
        self._models: dict[float, tuple] = {}
        self._xdot = np.zeros(4)

    def place(self, offset_m: float, heading_rad: float) -> None:
        """Start ``offset_m`` left of the lane centre, heading ``heading_rad`` to
        the left of the road, without sideslip (``v_y = 0``)."""
        e_y, e_psi = -offset_m, -heading_rad  # desired minus actual
        self.x = np.array([e_y + self.L * e_psi, self.speed * e_psi, e_psi, 0.0])

    def _model(self, speed: float):
        key = round(speed, 2)
        if key not in self._models:
            cont = lateral_error_model(self.params, max(key, 1.0), self.L)
            self._models[key] = (cont, discretise(cont, self.dt))
        return self._models[key]

    def step(self, delta_rad: float, speed_target_mps: float) -> None:
        self.speed = speed_target_mps  # the linear model has no longitudinal dynamics
        cont, disc = self._model(self.speed)
        psi_dot_d = self.speed * self.road.curvature_at(self.s)
        self._xdot = cont.A @ self.x + cont.B2 * delta_rad + cont.Bq * psi_dot_d
        self.x = disc.step(self.x, delta_rad, psi_dot_d)
        self.s += self.speed * self.dt

    def pose(self) -> Pose:
        x, xd, v = self.x, self._xdot, self.speed
        # v_y = -de_y/dt + Vx e_psi (Rajamani's e1_dot = v_y + Vx e2), a_y = dv_y/dt + Vx psi_dot.
        a_y = -xd[1] + v * xd[2] + v * x[3]
        return Pose(x[0] - self.L * x[2], x[1], x[2], x[3], a_y, v, self.road.curvature_at(self.s))


class NonlinearVehicle:
    """CommonRoad STD, integrated with RK4 on ``substeps`` per step.

    ``scale``: mass and yaw inertia as they are; the tyres' cornering
    stiffness through Pacejka's ``p_ky1``, which the library shares between
    the axles, so front and rear scale together (each axle's stiffness also
    follows its load, as a tyre's does)."""

    def __init__(
        self, dt_s: float, road: Road, speed_mps: float, substeps: int = 5, scale: VehicleScale | None = None
    ) -> None:
        try:
            from vehiclemodels.init_std import init_std
            from vehiclemodels.parameters_vehicle2 import parameters_vehicle2
            from vehiclemodels.vehicle_dynamics_std import vehicle_dynamics_std
        except ImportError as err:  # pragma: no cover - depends on the install
            raise RuntimeError("the nonlinear plant needs commonroad-vehicle-models: pip install 'hil[plant]'") from err
        self._f = vehicle_dynamics_std
        self.p = parameters_vehicle2()
        if scale is not None:
            if scale.cf != scale.cr:
                raise ValueError(
                    "the nonlinear plant scales both axles' tyres together (CommonRoad's Pacejka parameters "
                    f"are shared): vehicle_scale.cf and cr must be equal, got {scale.cf:g} and {scale.cr:g}"
                )
            self.p.m *= scale.mass
            self.p.I_z *= scale.inertia
            self.p.tire.p_ky1 *= scale.cf
        self.x = list(init_std([0.0, 0.0, 0.0, speed_mps, 0.0, 0.0, 0.0], self.p))
        self.dt, self.road, self.substeps = dt_s, road, substeps
        self.s = 0.0
        self._deriv = [0.0] * 9

    def place(self, offset_m: float, heading_rad: float) -> None:
        """Start ``offset_m`` left of the road's start, heading ``heading_rad`` to
        its left (the road starts at the origin along +X)."""
        self.x[1], self.x[4] = offset_m, heading_rad

    def _rhs(self, x, accel):
        return self._f(list(x), [0.0, accel], self.p)

    def step(self, delta_rad: float, speed_target_mps: float) -> None:
        accel = 2.0 * (speed_target_mps - self.x[3])  # a simple speed controller, 1/s
        accel = max(-5.0, min(3.0, accel))
        h = self.dt / self.substeps
        x = self.x
        for _ in range(self.substeps):
            x[2] = delta_rad  # the steering actuator model owns the road-wheel angle
            k1 = self._rhs(x, accel)
            k2 = self._rhs([a + 0.5 * h * b for a, b in zip(x, k1)], accel)
            k3 = self._rhs([a + 0.5 * h * b for a, b in zip(x, k2)], accel)
            k4 = self._rhs([a + h * b for a, b in zip(x, k3)], accel)
            x = [a + h / 6.0 * (b + 2 * c + 2 * d + e) for a, b, c, d, e in zip(x, k1, k2, k3, k4)]
            x[2] = delta_rad
        self.x = x
        self._deriv = self._rhs(x, accel)
        self.s, _, _ = self.road.project(x[0], x[1], self.s)

    def pose(self) -> Pose:
        X, Y, _, v, psi, r, beta = self.x[:7]
        s, offset, theta = self.road.project(X, Y, self.s)
        course = psi + beta
        e_psi = _wrap(theta - psi)
        e_y_dot = -v * math.sin(course - theta)
        a_y = v * (self._deriv[6] + r) + self._deriv[3] * math.sin(beta)
        return Pose(-offset, e_y_dot, e_psi, r, a_y, v, self.road.curvature_at(s))


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi
