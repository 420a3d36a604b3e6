"""The robustness half of ``hil check``: the controller as configured, on every
car of the uncertainty set (hil/control/envelope.py), at a speed of its schedule.

For each car: the spectral radius of the loop (hil/control/robustness.py),
and where the loop settles on a straight road with the IMU's yaw-rate bias
and the wheel's angle offset at their worst signs, and in the tightest bend of
the envelope at that speed. A speed passes when every car converges and
settles within :data:`SETTLED_M` of the lane centre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from hil.config.settings import ControllerConfig
from hil.control.adaptation import learnt_understeer, understeer_bounds
from hil.control.envelope import CarSample, tightest_curvature, uncertainty_corners, uncertainty_interior
from hil.control.estimator import filter_gains
from hil.control.model import DiscreteModel, discretise, lateral_error_model
from hil.control.mpc import Mpc, condense
from hil.control.prediction import lift
from hil.control.robustness import Nominal, Truth, closed_loop
from hil.control.stability import unconstrained_law
from hil.control.vehicle import PRESETS, VehicleParams
from hil.errors import check_interrupted

RHO_MAX = 1.0 - 1e-6  #: as the nominal check: at 1 the loop does not converge
#: Where a car may settle, off the lane centre at the look-ahead: the issue's
#: bound on an unflagged error, half a metre (a lane is 3.5 m, a car 1.8 m).
SETTLED_M = 0.5
#: Cars sampled inside the set, beside its corners.
INTERIOR_SAMPLES = 64


@dataclass(frozen=True)
class CarResult:
    car: CarSample
    rho: float
    bias_error_m: float  #: settled |e_yL| on a straight road, bias and offset at their worst signs
    bend_error_m: float  #: settled |e_yL| in the tightest bend
    #: With online estimation: the largest spectral radius with the controller
    #: compensating the car's own latencies, give or take a period, its model
    #: at the car's own understeer gradient (what its estimates converge to);
    #: None without it.
    adapted_rho: float | None = None

    @property
    def ok(self) -> bool:
        adapted = self.adapted_rho is None or self.adapted_rho <= RHO_MAX
        return self.rho <= RHO_MAX and adapted and self.bias_error_m <= SETTLED_M and self.bend_error_m <= SETTLED_M


@dataclass(frozen=True)
class RobustSpeed:
    speed_mps: float
    cars: int
    worst_rho: CarResult
    worst_bias: CarResult  #: of the cars that converge (a diverging one settles nowhere)
    worst_bend: CarResult
    failed: int
    worst_adapted: CarResult | None = None  #: the largest adapted_rho (online estimation on)

    @property
    def ok(self) -> bool:
        return self.failed == 0

    def as_dict(self) -> dict:
        def car(r: CarResult) -> dict:
            return {
                "car": r.car._asdict(),
                "spectral_radius": r.rho,
                "bias_error_m": r.bias_error_m,
                "bend_error_m": r.bend_error_m,
            }

        return {
            "speed_mps": self.speed_mps,
            "pass": self.ok,
            "cars": self.cars,
            "failed": self.failed,
            "worst_spectral_radius": car(self.worst_rho),
            "worst_bias": car(self.worst_bias),
            "worst_bend": car(self.worst_bend),
            "worst_adapted": None
            if self.worst_adapted is None
            else {**car(self.worst_adapted), "adapted_spectral_radius": self.worst_adapted.adapted_rho},
            "failure": self.failure(),
        }

    def failure(self) -> str:
        if self.ok:
            return ""
        why = []
        if self.worst_rho.rho > RHO_MAX:
            why.append(f"diverges on {describe(self.worst_rho.car)} (spectral radius {self.worst_rho.rho:.6f})")
        a = self.worst_adapted
        if a is not None and a.adapted_rho > RHO_MAX:
            why.append(
                f"diverges even with its latencies learnt on {describe(a.car)} (spectral radius {a.adapted_rho:.6f})"
            )
        if math.isfinite(self.worst_bias.bias_error_m) and self.worst_bias.bias_error_m > SETTLED_M:
            why.append(
                f"settles {self.worst_bias.bias_error_m:.2f} m off with bias and offset on "
                f"{describe(self.worst_bias.car)} (at most {SETTLED_M:g})"
            )
        if math.isfinite(self.worst_bend.bend_error_m) and self.worst_bend.bend_error_m > SETTLED_M:
            why.append(
                f"settles {self.worst_bend.bend_error_m:.2f} m off in the tightest bend on "
                f"{describe(self.worst_bend.car)} (at most {SETTLED_M:g})"
            )
        return f"{self.failed} of {self.cars} cars fail: " + "; ".join(why)


def describe(car: CarSample) -> str:
    """A car of the set in a few words, for a failure message."""
    parts = [car.vehicle]
    for name, value in (("cf", car.cf_scale), ("cr", car.cr_scale), ("m", car.mass_scale), ("Iz", car.inertia_scale)):
        if value != 1.0:
            parts.append(f"{name} x{value:.2f}")
    parts.append(f"camera {1e3 * car.camera_latency_s:.0f} ms")
    parts.append(f"EPS {1e3 * car.dead_time_s:.0f} ms dead + {1e3 * car.tau_s:.0f} ms lag")
    return ", ".join(parts)


def cars(interior: int = INTERIOR_SAMPLES) -> list[CarSample]:
    """The corners of the uncertainty set and ``interior`` cars inside it."""
    return uncertainty_corners() + uncertainty_interior(interior)


def nominal_at(config: ControllerConfig, speed_mps: float, vehicle: VehicleParams | None = None) -> Nominal:
    """The controller's linear loop at a speed of its schedule, as
    hil/control/schedule.py builds it (the angle limit is irrelevant here:
    the law is the MPC's without its limits); its model ``vehicle``'s, the
    configured one's unless given (a learnt understeer)."""
    vehicle = config.vehicle if vehicle is None else vehicle
    model = _model(vehicle, float(speed_mps), config.lookahead_m, config.mpc.dt_s)
    mpc = Mpc(condense(lift(model, config.mpc.horizon), config.mpc))
    est = config.estimator
    gain, yaw_gain = filter_gains(model, est)
    return Nominal(
        model, gain, est.camera_latency_steps, est.actuator_latency_steps, unconstrained_law(mpc.qp), yaw_gain
    )


@lru_cache(maxsize=4096)
def _model(vehicle, speed_mps: float, lookahead_m: float, dt_s: float) -> DiscreteModel:
    return discretise(lateral_error_model(vehicle, speed_mps, lookahead_m), dt_s)


def truth_for(car: CarSample, speed_mps: float, lookahead_m: float, dt_s: float, **constant) -> Truth:
    """The plant of ``car`` at a speed; latencies in whole periods (the camera
    and the EPS work in periods), the lag as it is."""
    model = _model(car.params(PRESETS), float(speed_mps), lookahead_m, dt_s)
    return Truth(
        model,
        int(round(car.camera_latency_s / dt_s)),
        int(round(car.dead_time_s / dt_s)),
        car.tau_s,
        **constant,
    )


def check_car(config: ControllerConfig, nominal: Nominal, car: CarSample, speed_mps: float) -> CarResult:
    dt, L = config.mpc.dt_s, config.lookahead_m
    loop = closed_loop(truth_for(car, speed_mps, L, dt), nominal)
    rho = loop.spectral_radius
    if rho > RHO_MAX:
        return CarResult(car, rho, math.inf, math.inf, adapted_rho(config, car, speed_mps))
    # Bias and offset at each pair of signs (they partly cancel or add, by speed).
    worst = max(
        closed_loop(
            truth_for(car, speed_mps, L, dt, yaw_bias_rps=b * car.yaw_rate_bias_rps,
                      steer_offset_rad=o * car.steer_offset_rad),
            nominal,
        ).steady_lateral_error_m()
        for b in (1.0, -1.0)
        for o in (1.0, -1.0)
    )  # fmt: skip
    bend = closed_loop(
        truth_for(car, speed_mps, L, dt, psi_dot_d_rps=speed_mps * tightest_curvature(speed_mps)), nominal
    ).steady_lateral_error_m()
    return CarResult(car, rho, worst, bend, adapted_rho(config, car, speed_mps))


#: The latencies the online estimates may settle at, about the car's own: theirs, and a period either way.
ADAPTED_OFFSETS = ((0, 0), (1, 1), (-1, -1), (1, -1), (-1, 1))


def adapted_rho(config: ControllerConfig, car: CarSample, speed_mps: float) -> float | None:
    """The worst spectral radius with the controller compensating what its
    online estimates converge to (None: adaptation is off): the latencies
    (the law and the filter gain do not depend on them: only the
    compensation moves) and the model at the car's understeer gradient."""
    if not config.adaptation.enabled:
        return None
    dt = config.mpc.dt_s
    truth = truth_for(car, speed_mps, config.lookahead_m, dt)
    own = (truth.camera_steps, truth.dead_steps + int(round(truth.tau_s / dt)))
    learnt = learnt_nominal(config, car, speed_mps)
    worst = 0.0
    for dc, da in ADAPTED_OFFSETS:
        compensating = learnt._replace(camera_steps=max(own[0] + dc, 0), actuator_steps=max(own[1] + da, 0))
        worst = max(worst, closed_loop(truth, compensating).spectral_radius)
    return worst


def learnt_nominal(config: ControllerConfig, car: CarSample, speed_mps: float) -> Nominal:
    """The controller's loop with its model at the understeer gradient the
    online estimate takes for ``car`` (hil/control/adaptation.py)."""
    bounds = understeer_bounds(config.vehicle)
    k = learnt_understeer(car.params(PRESETS).understeer_gradient_rad_per_mps2, bounds)
    return _learnt_nominal(config, float(speed_mps), k)


@lru_cache(maxsize=1024)
def _learnt_nominal(config: ControllerConfig, speed_mps: float, gradient: float) -> Nominal:
    return nominal_at(config, speed_mps, config.vehicle.with_understeer(gradient))


def check_speed(config: ControllerConfig, speed_mps: float, samples: list[CarSample]) -> RobustSpeed:
    nominal = nominal_at(config, speed_mps)
    results = []
    for car in samples:
        results.append(check_car(config, nominal, car, speed_mps))
        check_interrupted()
    converging = [r for r in results if r.rho <= RHO_MAX] or results
    adapted = [r for r in results if r.adapted_rho is not None]
    return RobustSpeed(
        float(speed_mps),
        len(results),
        max(results, key=lambda r: r.rho),
        max(converging, key=lambda r: r.bias_error_m),
        max(converging, key=lambda r: r.bend_error_m),
        sum(not r.ok for r in results),
        max(adapted, key=lambda r: r.adapted_rho) if adapted else None,
    )


def check(config: ControllerConfig, speeds, samples: list[CarSample] | None = None) -> list[RobustSpeed]:
    samples = cars() if samples is None else samples
    return [check_speed(config, v, samples) for v in np.asarray(speeds, dtype=float)]


def format_table(results: list[RobustSpeed]) -> str:
    head = f"{'speed':>6} {'cars':>5} {'worst rho':>10} {'learnt rho':>10} {'bias+offset m':>14} {'bend m':>8}  verdict"
    lines = [head]
    for r in results:
        learnt = f"{r.worst_adapted.adapted_rho:10.6f}" if r.worst_adapted is not None else f"{'-':>10}"
        lines.append(
            f"{r.speed_mps:6.1f} {r.cars:5d} {r.worst_rho.rho:10.6f} {learnt} {r.worst_bias.bias_error_m:14.3f} "
            f"{r.worst_bend.bend_error_m:8.3f}  " + ("PASS" if r.ok else "FAIL: " + r.failure())
        )
    failed = [r for r in results if not r.ok]
    margin = min((RHO_MAX - r.worst_rho.rho for r in results), default=math.nan)
    lines.append(
        f"{len(results) - len(failed)} of {len(results)} speeds pass on every car of the uncertainty set"
        + (f"; fails at {', '.join(f'{r.speed_mps:g}' for r in failed)} m/s" if failed else "")
        + f"  (margin to rho = 1: {margin:.2e}; learnt: the latencies compensated as the online estimates "
        f"settle, the car's own +-1 period; settled errors at most {SETTLED_M:g} m)"
    )
    return "\n".join(lines)
