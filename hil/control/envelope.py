"""The operating envelope: where the car may drive, and so where the controller
must be stable. Defined once: `hil check` takes its corners from here, and a
test holds `campaigns/envelope.toml` (the campaign that drives it through the
whole controller) to the same numbers."""

from __future__ import annotations

import itertools
import math
from typing import NamedTuple

import numpy as np

from hil.control.vehicle import VehicleParams


class Envelope(NamedTuple):
    speed_min_mps: float = 5.0
    speed_max_mps: float = 40.0
    #: Bends up to the curvature where V^2 kappa reaches this, or the steer limit, whichever comes first.
    a_lat_max_mps2: float = 3.0
    #: Tighter than this no road is (R = 20 m): the plant's own bound, and the campaign's at low speed.
    curvature_max_1pm: float = 0.05
    lane_change_m: float = 3.5
    lane_change_s: tuple[float, float] = (3.0, 6.0)  #: the quickest and the slowest asked for
    offset_m: float = 1.5  #: initial lateral offset, either side
    heading_rad: float = 0.05  #: initial heading error, either side
    camera_latency_s: tuple[float, float] = (0.0, 0.05)


ENVELOPE = Envelope()


def tightest_curvature(speed_mps: float, envelope: Envelope = ENVELOPE) -> float:
    """The tightest bend of the envelope at ``speed_mps`` (before the steer limit), 1/m."""
    return min(envelope.a_lat_max_mps2 / speed_mps**2, envelope.curvature_max_1pm)


class Uncertainty(NamedTuple):
    """What the controller must hold without being told, against the nominal
    values of its configuration: no deployment knows its car's latencies or
    tyres exactly, and the car changes with load, tyres and temperature.
    ``hil check`` checks the loop over this set (hil/control/robustness.py)."""

    camera_latency_s: tuple[float, float] = (0.0, 0.15)
    #: The EPS's dead time plus its first-order lag, together.
    actuator_latency_s: tuple[float, float] = (0.0, 0.10)
    cornering_stiffness_scale: tuple[float, float] = (0.7, 1.3)  #: front and rear, each on its own
    mass_scale: tuple[float, float] = (0.8, 1.2)  #: mass and yaw inertia, each on its own
    yaw_rate_bias_rps: float = 0.005  #: of the IMU, either sign
    steer_offset_rad: float = 0.5 * math.pi / 180.0  #: of the road wheel, either sign
    #: The cars the plant emulator has (plant/vehicles.py): the controller's
    #: nominal vehicle may be any of them and the car any other.
    vehicles: tuple[str, ...] = ("sedan", "bmw_320i")


UNCERTAINTY = Uncertainty()


class CarSample(NamedTuple):
    """One car of the uncertainty set: a vehicle preset and how far it is off."""

    vehicle: str
    cf_scale: float = 1.0
    cr_scale: float = 1.0
    mass_scale: float = 1.0
    inertia_scale: float = 1.0
    camera_latency_s: float = 0.0
    dead_time_s: float = 0.0
    tau_s: float = 0.0
    yaw_rate_bias_rps: float = 0.0
    steer_offset_rad: float = 0.0

    def params(self, presets: dict) -> VehicleParams:
        """The vehicle's parameters with the sample's scales applied."""
        return presets[self.vehicle].scaled(self.cf_scale, self.cr_scale, self.mass_scale, self.inertia_scale)


def uncertainty_corners(u: Uncertainty = UNCERTAINTY) -> list[CarSample]:
    """Every corner of the set: each latency at its ends (the actuator's as all
    dead time or all lag), each scale at its ends, every vehicle, the bias and
    the offset at their largest (``hil check --robust`` tries each pair of
    signs: by speed they add or partly cancel)."""
    cam_lo, cam_hi = u.camera_latency_s
    act_lo, act_hi = u.actuator_latency_s
    actuators = ((act_lo, 0.0), (act_hi, 0.0), (act_lo, act_hi - act_lo))  # (dead time, lag)
    stiff, mass = u.cornering_stiffness_scale, u.mass_scale
    return [
        CarSample(v, cf, cr, m, iz, cam, dead, tau, u.yaw_rate_bias_rps, u.steer_offset_rad)
        for v, cf, cr, m, iz, cam, (dead, tau) in itertools.product(
            u.vehicles, stiff, stiff, mass, mass, (cam_lo, cam_hi), actuators
        )
    ]


def understeer_range(presets: dict, u: Uncertainty = UNCERTAINTY) -> tuple[float, float]:
    """The understeer gradients of the set's cars, rad s^2/m: what a learnt
    model may take (hil/control/adaptation.py). ``K_us`` is monotonic in each
    stiffness and linear in mass, so its ends are at the corners."""
    gradients = [
        presets[v].scaled(cf, cr, m).understeer_gradient_rad_per_mps2
        for v, cf, cr, m in itertools.product(
            u.vehicles, u.cornering_stiffness_scale, u.cornering_stiffness_scale, u.mass_scale
        )
    ]
    return min(gradients), max(gradients)


def uncertainty_interior(n: int, seed: int = 0, u: Uncertainty = UNCERTAINTY) -> list[CarSample]:
    """``n`` cars sampled inside the set (a Latin hypercube, so that each axis
    is covered evenly however small ``n`` is), every vehicle in turn."""
    if n <= 0:
        return []
    from scipy.stats import qmc

    x = qmc.LatinHypercube(d=9, seed=seed).random(n)

    def at(col: int, lo: float, hi: float) -> np.ndarray:
        return lo + (hi - lo) * x[:, col]

    act = at(5, *u.actuator_latency_s)
    lag_share = x[:, 6]
    return [
        CarSample(
            u.vehicles[i % len(u.vehicles)],
            float(at(0, *u.cornering_stiffness_scale)[i]),
            float(at(1, *u.cornering_stiffness_scale)[i]),
            float(at(2, *u.mass_scale)[i]),
            float(at(3, *u.mass_scale)[i]),
            float(at(4, *u.camera_latency_s)[i]),
            float(act[i] * (1 - lag_share[i])),
            float(act[i] * lag_share[i]),
            float(at(7, -u.yaw_rate_bias_rps, u.yaw_rate_bias_rps)[i]),
            float(at(8, -u.steer_offset_rad, u.steer_offset_rad)[i]),
        )
        for i in range(n)
    ]
