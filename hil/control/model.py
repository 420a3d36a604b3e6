"""Lateral error model at a look-ahead distance (paper eq. 1) and its ZOH discretisation (eqs. 2, 3).

State ``x = [e_yL, de_y/dt, e_psi, psi_dot]``, input ``u = delta`` (front road-wheel
angle, rad, positive left), disturbance ``psi_dot_d = Vx * curvature`` (rad/s),
output ``y = [e_yL, e_psi, psi_dot]``. Errors are *desired minus actual*.
See ``../shared/paper/PAPER.md`` sec. 1 for where this departs from the printed
text and why.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from hil.control.vehicle import VehicleParams

N_STATES = 4
N_OUTPUTS = 3
#: Rows of the identity that the camera (e_yL, e_psi) and the IMU (psi_dot) see.
OUTPUT_ROWS = (0, 2, 3)

MIN_SPEED_MPS = 1.0  # below this the 1/Vx terms of the tyre model blow up


@dataclass(frozen=True)
class LateralModel:
    """Continuous model ``x_dot = A x + B2 u + Bq psi_dot_d``, ``y = C x``."""

    A: np.ndarray
    B2: np.ndarray  #: (4,) input column
    Bq: np.ndarray  #: (4,) road-disturbance column
    C: np.ndarray  #: (3, 4)
    vx_mps: float
    lookahead_m: float


@dataclass(frozen=True)
class DiscreteModel:
    """``x(k+1) = Phi x(k) + Gamma2 u(k) + Gammaq psi_dot_d(k)`` over one step of ``dt_s``."""

    Phi: np.ndarray
    Gamma2: np.ndarray
    Gammaq: np.ndarray
    C: np.ndarray
    dt_s: float

    def step(self, x: np.ndarray, u: float, psi_dot_d: float = 0.0) -> np.ndarray:
        return self.Phi @ x + self.Gamma2 * u + self.Gammaq * psi_dot_d

    def repeated(self, n: int) -> DiscreteModel:
        """The model over ``n`` steps with the input held (eq. 3):
        ``Phi~ = Phi^n``, ``Gamma~ = sum_{i<n} Phi^i Gamma``."""
        if n < 1:
            raise ValueError(f"step multiple must be >= 1, got {n}")
        phi_n = np.eye(N_STATES)
        acc = np.zeros((N_STATES, N_STATES))
        for _ in range(n):
            acc += phi_n
            phi_n = phi_n @ self.Phi
        return DiscreteModel(phi_n, acc @ self.Gamma2, acc @ self.Gammaq, self.C, self.dt_s * n)


def lateral_error_model(vehicle: VehicleParams, vx_mps: float, lookahead_m: float) -> LateralModel:
    """Build the matrices of eq. 1 for speed ``vx_mps`` and look-ahead ``lookahead_m``."""
    if not np.isfinite(vx_mps) or vx_mps < MIN_SPEED_MPS:
        raise ValueError(f"speed must be >= {MIN_SPEED_MPS} m/s for the lateral model, got {vx_mps!r}")
    if not np.isfinite(lookahead_m) or lookahead_m < 0.0:
        raise ValueError(f"look-ahead must be >= 0 m, got {lookahead_m!r}")
    m, iz = vehicle.mass_kg, vehicle.yaw_inertia_kgm2
    lf, lr = vehicle.lf_m, vehicle.lr_m
    cf2, cr2 = 2.0 * vehicle.cf_n_per_rad, 2.0 * vehicle.cr_n_per_rad
    vx, L = float(vx_mps), float(lookahead_m)

    a22 = -(cf2 + cr2) / (m * vx)
    a23 = -a22 * vx
    a24 = (cf2 * lf - cr2 * lr) / (m * vx)
    a42 = (cf2 * lf - cr2 * lr) / (iz * vx)
    a43 = -a42 * vx
    a44 = -(cf2 * lf**2 + cr2 * lr**2) / (iz * vx)
    b2 = -cf2 / m
    b41 = cf2 * lf / iz

    A = np.array(
        [
            [0.0, 1.0, 0.0, -L],
            [0.0, a22, a23, a24],
            [0.0, 0.0, 0.0, -1.0],
            [0.0, a42, a43, a44],
        ]
    )
    B2 = np.array([0.0, b2, 0.0, b41])
    Bq = np.array([L, vx, 1.0, 0.0])
    C = np.eye(N_STATES)[list(OUTPUT_ROWS)]
    return LateralModel(A, B2, Bq, C, vx, L)


def discretise(model: LateralModel, dt_s: float) -> DiscreteModel:
    """Zero-order-hold discretisation (eq. 2).

    ``A`` is singular (nothing depends on ``e_yL``), so the input integrals come
    from the exponential of the augmented matrix ``[[A, B], [0, 0]]`` rather than
    from ``A^-1 (Phi - I) B``.
    """
    if not np.isfinite(dt_s) or dt_s <= 0.0:
        raise ValueError(f"sample time must be positive, got {dt_s!r}")
    n = N_STATES
    aug = np.zeros((n + 2, n + 2))
    aug[:n, :n] = model.A
    aug[:n, n] = model.B2
    aug[:n, n + 1] = model.Bq
    e = scipy.linalg.expm(aug * dt_s)
    return DiscreteModel(e[:n, :n], e[:n, n].copy(), e[:n, n + 1].copy(), model.C, float(dt_s))
