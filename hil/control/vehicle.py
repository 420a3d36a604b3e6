"""Vehicle parameters of the single-track (bicycle) model."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from hil.tables import Bound, check_bounds


@dataclass(frozen=True)
class VehicleParams:
    """Rigid-body and tyre parameters of a single-track vehicle.

    Cornering stiffnesses are *per tyre*: the axle stiffness is ``2 * cf``
    (front) and ``2 * cr`` (rear), as in Rajamani (2006), sec. 2.3.
    """

    mass_kg: float
    yaw_inertia_kgm2: float
    lf_m: float  #: distance from the centre of gravity to the front axle
    lr_m: float  #: distance from the centre of gravity to the rear axle
    cf_n_per_rad: float  #: front cornering stiffness, per tyre
    cr_n_per_rad: float  #: rear cornering stiffness, per tyre

    def __post_init__(self) -> None:
        check_bounds(self, VEHICLE_BOUNDS, "vehicle")

    def scaled(self, cf: float = 1.0, cr: float = 1.0, mass: float = 1.0, inertia: float = 1.0) -> VehicleParams:
        """This car with its cornering stiffnesses, mass and yaw inertia scaled:
        the same car loaded, on other tyres (the uncertainty set, the plant's
        ``vehicle_scale``)."""
        return replace(
            self,
            mass_kg=self.mass_kg * mass,
            yaw_inertia_kgm2=self.yaw_inertia_kgm2 * inertia,
            cf_n_per_rad=self.cf_n_per_rad * cf,
            cr_n_per_rad=self.cr_n_per_rad * cr,
        )

    def with_understeer(self, gradient_rad_per_mps2: float) -> VehicleParams:
        """This car with the understeer gradient ``K_us`` given, by its front and
        rear stiffnesses scaled by ``1/s`` and ``s``: the model of a car whose
        understeer was measured (hil/control/adaptation.py, ``hil identify``).
        The steady state tells only ``K_us`` (at low speed every car turns at
        ``V / l``), so the product ``cf cr`` is kept; any gradient is reached,
        unlike by one axle alone (``s`` solves ``a s^2 - q s - b = 0``), as far
        as the stiffnesses' bounds allow (:meth:`understeer_reach`)."""
        if gradient_rad_per_mps2 == self.understeer_gradient_rad_per_mps2:
            return self  # exactly this car, not one rounded off it
        m, lf, lr = self.mass_kg, self.lf_m, self.lr_m
        a, b = lr / (2 * self.cf_n_per_rad), lf / (2 * self.cr_n_per_rad)
        q = gradient_rad_per_mps2 * self.wheelbase_m / m
        s = (q + math.sqrt(q * q + 4 * a * b)) / (2 * a)
        return replace(self, cf_n_per_rad=self.cf_n_per_rad / s, cr_n_per_rad=self.cr_n_per_rad * s)

    def understeer_reach(self) -> tuple[float, float]:
        """The gradients :meth:`with_understeer` can give within the
        stiffnesses' bounds (``VEHICLE_BOUNDS``)."""
        cf, cr = VEHICLE_BOUNDS["cf_n_per_rad"], VEHICLE_BOUNDS["cr_n_per_rad"]
        margin = 1.0 + 1e-9  # inside the bounds, not on them
        lo = max(self.cf_n_per_rad / cf.hi, cr.lo / self.cr_n_per_rad) * margin
        hi = min(self.cf_n_per_rad / cf.lo, cr.hi / self.cr_n_per_rad) / margin
        return self._gradient_at(lo), self._gradient_at(hi)

    def _gradient_at(self, s: float) -> float:
        """``K_us`` with the front stiffness over ``s`` and the rear times ``s``."""
        return self.mass_kg / self.wheelbase_m * (self.lr_m * s / (2 * self.cf_n_per_rad)
                                                  - self.lf_m / (2 * self.cr_n_per_rad * s))  # fmt: skip

    @property
    def wheelbase_m(self) -> float:
        return self.lf_m + self.lr_m

    @property
    def understeer_gradient_rad_per_mps2(self) -> float:
        """Steady-state understeer gradient ``K_us`` (Rajamani 2006, eq. 3.15)."""
        m, lf, lr = self.mass_kg, self.lf_m, self.lr_m
        return m / self.wheelbase_m * (lr / (2 * self.cf_n_per_rad) - lf / (2 * self.cr_n_per_rad))

    def steer_per_accel(self, speed_mps: float) -> float:
        """``k(V) = l / V^2 + K_us``: the steady-state road-wheel angle per m/s^2
        of lateral acceleration, rad s^2/m (Rajamani 2006, eq. 3.15)."""
        return self.wheelbase_m / speed_mps**2 + self.understeer_gradient_rad_per_mps2

    def road_angle(self, speed_mps: float, curvature_1pm: float) -> float:
        """The steady-state |road-wheel angle| that holds a bend of ``curvature_1pm``, rad."""
        return abs(curvature_1pm) * (self.wheelbase_m + self.understeer_gradient_rad_per_mps2 * speed_mps**2)


#: Physical ranges from a small car to a heavy truck: beyond them the model's
#: numbers (and PIQP's) are no longer those of a vehicle.
VEHICLE_BOUNDS = {
    "mass_kg": Bound(100.0, 50_000.0, "kg"),
    "yaw_inertia_kgm2": Bound(10.0, 1e6, "kg m^2"),
    "lf_m": Bound(0.1, 10.0, "m"),
    "lr_m": Bound(0.1, 10.0, "m"),
    "cf_n_per_rad": Bound(1e3, 1e7, "N/rad per tyre"),
    "cr_n_per_rad": Bound(1e3, 1e7, "N/rad per tyre"),
}

#: The standard sedan of Rajamani (2006), the example values PAPER.md prescribes
#: because the paper gives none.
SEDAN = VehicleParams(
    mass_kg=1573.0,
    yaw_inertia_kgm2=2873.0,
    lf_m=1.1,
    lr_m=1.58,
    cf_n_per_rad=80000.0,
    cr_n_per_rad=80000.0,
)

#: The BMW 320i of the CommonRoad vehicle models (parameter set 2), linearised:
#: cornering stiffnesses are the slopes at zero slip of its Pacejka lateral
#: forces at the static axle loads (front 129 696 N/rad, rear 105 400 N/rad
#: per axle), halved per tyre. The controller's model when the plant emulator
#: runs the nonlinear single-track model of that car.
BMW_320I = VehicleParams(
    mass_kg=1093.3,
    yaw_inertia_kgm2=1791.6,
    lf_m=1.1562,
    lr_m=1.4227,
    cf_n_per_rad=64848.0,
    cr_n_per_rad=52700.0,
)

PRESETS = {"sedan": SEDAN, "bmw_320i": BMW_320I}
