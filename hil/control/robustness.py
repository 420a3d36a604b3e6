"""Is the loop stable on a car the controller was not told about?

The controller's linear loop -- its Kalman filter with the latencies it is
configured to compensate, the MPC's unconstrained law -- closed around a
*different* linear plant: other cornering stiffnesses, mass and yaw inertia, a
camera and an actuator of other latencies (dead time plus first-order lag).
The whole loop is one linear map of

    s = [x (4), a(k-1), c(k-1) .. c(k-M), cam(k-1) .. cam(k-Dc), r(k-1) .. r(k-dc), x^ (4)]

(plant state, the angle the actuator applied, the commands sent, the camera's
delay line of [e_yL, e_psi], the filter's delay line of yaw rates, and its
estimate). Its spectral radius says whether the car converges; its fixed point
under a constant IMU bias, steering-angle offset or bend says where it settles.

The map is built by running one tick of the loop, written once
(:func:`_tick`), on every unit vector of ``s`` at the same time: the columns of
the identity. So the loop analysed is the loop the estimator's code describes,
not a second derivation of it.

Pure numerics: no clock, no bus.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from hil.control.model import N_STATES, DiscreteModel

_CAMERA_ROWS = (0, 2)  #: what the camera sees of x: e_yL, e_psi


class Truth(NamedTuple):
    """The plant the loop is closed around, as the controller does not know it."""

    model: DiscreteModel  #: the real car at this speed and look-ahead
    camera_steps: int  #: camera latency, periods
    dead_steps: int  #: actuator dead time, periods
    tau_s: float = 0.0  #: actuator first-order lag
    yaw_bias_rps: float = 0.0  #: IMU yaw-rate bias
    steer_offset_rad: float = 0.0  #: the wheel stands this far off the angle it is asked for
    psi_dot_d_rps: float = 0.0  #: a constant bend, V kappa (the camera reports it, late like the rest)


class Nominal(NamedTuple):
    """The controller: the model, filter gain and latencies it was configured with, and its law."""

    model: DiscreteModel
    gain: np.ndarray  #: (4, 3) Kalman gain
    camera_steps: int  #: d_c the filter compensates
    actuator_steps: int  #: d_a the filter compensates
    law: np.ndarray  #: du = law @ [x, u(k-1), psi_dot_d, r~] (hil/control/stability.py)
    yaw_gain: np.ndarray | None = None  #: of the yaw rates on the way to now (None: the model alone)
    offset_rad: float = 0.0  #: the steering offset it compensates (its online estimate's)


class Loop(NamedTuple):
    """``s(k+1) = T s(k) + d``."""

    T: np.ndarray
    d: np.ndarray
    layout: dict[str, slice]

    @property
    def spectral_radius(self) -> float:
        return float(np.max(np.abs(np.linalg.eigvals(self.T))))

    def steady_state(self) -> np.ndarray | None:
        """The fixed point of a stable loop (None if ``I - T`` is singular)."""
        try:
            return np.linalg.solve(np.eye(len(self.d)) - self.T, self.d)
        except np.linalg.LinAlgError:
            return None

    def steady_lateral_error_m(self) -> float:
        """|e_yL| at the fixed point: how far from the lane the car settles."""
        s = self.steady_state()
        return math.inf if s is None or not np.isfinite(s).all() else float(abs(s[self.layout["x"]][0]))


def _layout(truth: Truth, nominal: Nominal) -> dict[str, slice]:
    dc, da = nominal.camera_steps, nominal.actuator_steps
    n_cmd = max(dc + da + 1, truth.dead_steps, 1)
    sizes = {"x": N_STATES, "a": 1, "c": n_cmd, "cam": 2 * truth.camera_steps, "yaw": dc, "xh": N_STATES}
    layout, at = {}, 0
    for name, size in sizes.items():
        layout[name] = slice(at, at + size)
        at += size
    return layout


def _tick(s: np.ndarray, truth: Truth, nominal: Nominal, layout: dict[str, slice], one: np.ndarray) -> np.ndarray:
    """One period of the loop on the columns of ``s`` (each a state); ``one``
    is the row that multiplies the constant inputs (zeros: the linear part,
    ones: the constant part)."""
    x, a_prev, xh = s[layout["x"]], s[layout["a"]][0], s[layout["xh"]]
    c = s[layout["c"]]  # c[j] = c(k-1-j)
    cam = s[layout["cam"]].reshape(truth.camera_steps, 2, s.shape[1])  # cam[j] = camera's view of x(k-1-j)
    yaw = s[layout["yaw"]]  # yaw[j] = r(k-1-j), as the IMU reported it
    nm, dc, da = nominal.model, nominal.camera_steps, nominal.actuator_steps
    psi_dot_d = truth.psi_dot_d_rps * one

    # What the sensors report now: the camera Dc periods late, the IMU biased.
    seen = x[list(_CAMERA_ROWS)] if truth.camera_steps == 0 else cam[-1]
    r_now = x[3] + truth.yaw_bias_rps * one
    r_fused = r_now if dc == 0 else yaw[dc - 1]  # the filter fuses the yaw rate of the camera's time
    # hil/control/estimator.py, LateralEstimator.update: predict, correct, predict d_c + d_a ahead.
    prior = nm.Phi @ xh + np.outer(nm.Gamma2, c[dc + da]) + np.outer(nm.Gammaq, psi_dot_d)
    y = np.vstack([seen, r_fused])
    xh_new = prior + nominal.gain @ (y - nm.C @ prior)
    pred = xh_new
    for offset in range(-dc, da):
        pred = nm.Phi @ pred + np.outer(nm.Gamma2, c[da - offset - 1]) + np.outer(nm.Gammaq, psi_dot_d)
        if offset < 0 and nominal.yaw_gain is not None:  # the IMU's yaw rate of period k + offset + 1
            r_then = r_now if offset == -1 else yaw[-offset - 2]
            pred = pred + np.outer(nominal.yaw_gain, r_then - pred[3])
    # The MPC's first move without its limits.
    law = nominal.law
    c_now = c[0] + law[:N_STATES] @ pred + law[N_STATES] * c[0] + law[N_STATES + 1] * psi_dot_d
    # The actuator: the command D periods old, through its lag, off by the offset.
    target = c_now if truth.dead_steps == 0 else c[truth.dead_steps - 1]
    alpha = 1.0 if truth.tau_s == 0 else 1.0 - math.exp(-nm.dt_s / truth.tau_s)
    # The EPS is sent the wheels' angle less the offset compensated; the wheels stand the true offset off it.
    a_now = a_prev + alpha * (target + (truth.steer_offset_rad - nominal.offset_rad) * one - a_prev)
    tm = truth.model
    x_new = tm.Phi @ x + np.outer(tm.Gamma2, a_now) + np.outer(tm.Gammaq, psi_dot_d)

    out = np.empty_like(s)
    out[layout["x"]] = x_new
    out[layout["a"]] = a_now
    out[layout["c"]] = np.vstack([c_now, c[:-1]])
    if truth.camera_steps:
        out[layout["cam"]] = np.concatenate([x[list(_CAMERA_ROWS)][None], cam[:-1]]).reshape(-1, s.shape[1])
    if dc:
        out[layout["yaw"]] = np.vstack([r_now, yaw[:-1]])
    out[layout["xh"]] = xh_new
    return out


def closed_loop(truth: Truth, nominal: Nominal) -> Loop:
    """The loop of ``nominal``'s controller on ``truth``'s plant."""
    layout = _layout(truth, nominal)
    n = layout["xh"].stop
    T = _tick(np.eye(n), truth, nominal, layout, np.zeros(n))
    d = _tick(np.zeros((n, 1)), truth, nominal, layout, np.ones(1))[:, 0]
    return Loop(T, d, layout)
