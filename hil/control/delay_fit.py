"""Latency and yaw gain from what the car does: the numerics shared by the
offline identification (``hil identify``) and the controller's online
estimate (hil/control/adaptation.py).

A latency is found as the delay ``d`` (whole periods) at which a regressor
``x`` best explains a response ``y``: ``y(k) = g x(k - d) + c``, fitted by
least squares for every candidate ``d`` at once from running sums (weighted
by a forgetting factor online, all samples alike offline). Two such fits:

- **actuator** (command to car): ``y`` the IMU's yaw rate, ``x`` the yaw rate
  the configured vehicle would have under the commands sent, undelayed
  (:class:`YawModel`). ``d`` is the EPS's dead time plus lag, as the
  controller's ``actuator_latency_steps`` counts it; ``g`` is the car's yaw
  gain over the configured one's; ``c`` is the yaw rate that a steering-angle
  offset (and the IMU's bias) adds.
- **camera**: the camera's heading error is the integral of ``V kappa - r``
  (the lateral model, PAPER.md eq. 1), so over a window of ``N`` periods the
  change of ``integral(V kappa) - e_psi`` seen by the camera equals the
  change of the IMU's integrated yaw rate ``d`` periods earlier (``g`` near 1).
  Windows rather than single steps: the camera's heading noise, divided by
  one period, would swamp the yaw rate.

The understeer gradient comes from the drive's quasi-steady moments
(:class:`SteadyMoments`), for both as well.

Pure numerics: samples in, estimates out, no clock.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from hil.control.vehicle import VehicleParams

#: The likelihood ratio of a 95 % interval on one parameter (chi-squared, one degree of freedom).
CHI2_95 = 3.84
#: Neighbouring samples of a 10 ms loop are far from independent: the fit's
#: effective sample count is taken as one per this many periods (a tenth of
#: a second, about the yaw dynamics' time constant).
SAMPLES_PER_INDEPENDENT = 10


class DelayEstimate(NamedTuple):
    delay_steps: int  #: the best delay
    low_steps: int  #: 95 % interval on the delay (whole periods)
    high_steps: int
    gain: float  #: g at the best delay
    intercept: float  #: c at the best delay
    r2: float  #: share of the response's variance the fit explains at the best delay
    regressor_std: float  #: how much the regressor moved: the excitation
    samples: float  #: weight of the samples behind it
    row: int = 0  #: which of the regressors fitted best

    @property
    def interval_width(self) -> int:
        return self.high_steps - self.low_steps


class DelayFit:
    """``y(k) = g x_i(k - d) + c`` for every ``d`` in ``0..max_steps`` and every
    regressor ``x_i`` (``rows`` of them: the same signal through different
    filters, say), from running sums.

    ``forgetting`` in (0, 1]: each period's samples weigh that much less than
    the next one's (1: a batch fit). A period that is not to be used is not
    added: it changes nothing (while the car is not steered, what was learnt
    stays)."""

    def __init__(self, max_steps: int, forgetting: float = 1.0, rows: int = 1) -> None:
        if not 0.0 < forgetting <= 1.0:
            raise ValueError(f"forgetting must be in (0, 1], got {forgetting!r}")
        self.max_steps = int(max_steps)
        self.forgetting = float(forgetting)
        shape = (int(rows), self.max_steps + 1)
        self._x = np.zeros(shape)  # _x[i, d] = x_i(k - d)
        self._seen = 0  # samples of x so far (a delay is usable once x(k - d) exists)
        self._valid = np.zeros(shape)
        self.w = np.zeros(shape)
        self.sx = np.zeros(shape)
        self.sxx = np.zeros(shape)
        self.sxy = np.zeros(shape)
        self.sy = np.zeros(shape)
        self.syy = np.zeros(shape)

    def push_regressor(self, x) -> None:
        """The regressor(s) of this period, before :meth:`add` of its response."""
        self._x[:, 1:] = self._x[:, :-1]
        self._x[:, 0] = x
        if self._seen <= self.max_steps:
            self._valid[:, self._seen] = 1.0
        self._seen += 1

    def add(self, y: float) -> None:
        """The response of this period, explained by the regressors pushed so far."""
        lam, valid, x = self.forgetting, self._valid, self._x
        if lam != 1.0:
            for arr in (self.w, self.sx, self.sxx, self.sxy, self.sy, self.syy):
                arr *= lam
        vx = valid * x
        self.w += valid
        self.sx += vx
        self.sxx += vx * x
        self.sxy += vx * y
        self.sy += valid * y
        self.syy += valid * (y * y)

    def add_batch(self, history: np.ndarray, ends: np.ndarray, ys: np.ndarray, use: np.ndarray) -> None:
        """Several periods at once, as :meth:`add` would take them one by one:
        response ``ys[j]`` (used where ``use[j]``) explained by the regressors
        ``history[: ends[j]]`` (rows of ``(rows,)``, oldest first; the last is
        ``x(k)``). For a loop that cannot spend the sums' cost every period.
        A response without ``max_steps + 1`` regressors before it is not used.
        The regressors need not be pushed (:meth:`push_regressor` keeps its own)."""
        n = self.max_steps + 1
        ends = np.asarray(ends, dtype=int)
        use = np.asarray(use, dtype=bool) & (ends >= n)
        if not use.any():
            return
        ys, ends = np.asarray(ys, dtype=float)[use], ends[use]
        lam = self.forgetting
        # Each response's weight: lam to the number of responses after it; the old sums age by all of them.
        m = len(ys)
        weight = lam ** np.arange(m - 1, -1, -1, dtype=float) if lam != 1.0 else np.ones(m)
        if lam != 1.0:
            decay = lam**m
            for arr in (self.w, self.sx, self.sxx, self.sxy, self.sy, self.syy):
                arr *= decay
        x = history[ends[:, None] - 1 - np.arange(n)[None, :]].T  # (rows, delays, m)
        wy = weight * ys
        self.w += weight.sum()
        self.sx += x @ weight
        self.sxx += (x * x) @ weight
        self.sxy += x @ wy
        self.sy += wy.sum()
        self.syy += wy @ ys

    def estimate(self) -> DelayEstimate | None:
        """The best delay and its interval; None before two samples at every
        delay, or while the regressor has not moved."""
        w = self.w
        if not (w > 1.0).all():
            return None
        mx, my = self.sx / w, self.sy / w
        var_x = np.maximum(self.sxx / w - mx * mx, 0.0)
        var_y = np.maximum(self.syy / w - my * my, 0.0)
        cov = self.sxy / w - mx * my
        with np.errstate(divide="ignore", invalid="ignore"):
            gain = np.where(var_x > 0, cov / var_x, 0.0)
            mse = np.where(var_x > 0, np.maximum(var_y - cov * gain, 0.0), np.inf)
        row, best = np.unravel_index(int(np.argmin(mse)), mse.shape)
        row, best = int(row), int(best)
        if not math.isfinite(float(mse[row, best])):
            return None  # the regressor never moved: no delay explains anything
        floor = max(float(mse[row, best]), 1e-30)
        n_eff = float(w[row, best]) / SAMPLES_PER_INDEPENDENT
        with np.errstate(divide="ignore"):
            inside = np.flatnonzero(n_eff * np.log(np.maximum(mse[row], floor) / floor) <= CHI2_95)
        vy = float(var_y[row, best])
        r2 = 1.0 - float(mse[row, best]) / vy if vy > 0 else 0.0
        return DelayEstimate(
            best,
            int(inside.min()),
            int(inside.max()),
            float(gain[row, best]),
            float(my[row, best] - gain[row, best] * mx[row, best]),
            r2,
            math.sqrt(float(var_x[row, best])),
            float(w[row, best]),
            row,
        )


class YawModel:
    """The yaw rate the configured vehicle would have under a road-wheel
    angle: the single-track model's lateral velocity and yaw rate (Rajamani
    2006, eq. 2.31), stepped exactly (zero-order hold) at the speed of each
    period, cached per 0.5 m/s."""

    #: Speeds the model is prepared for (0.5 m/s apart); beyond them, the nearest.
    SPEEDS = (1.0, 60.0)

    def __init__(self, vehicle: VehicleParams, dt_s: float, prepared: bool = False) -> None:
        """``prepared``: every speed's matrices made now, so that no step ever
        pays for a matrix exponential (the control loop's)."""
        self.vehicle, self.dt = vehicle, float(dt_s)
        self.state = np.zeros(2)  # [v_y, r]
        self._cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        if prepared:
            lo, hi = self.SPEEDS
            for i in range(int((hi - lo) * 2) + 1):
                self._matrices(lo + 0.5 * i)

    def _matrices(self, speed_mps: float) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.SPEEDS
        key = round(min(max(speed_mps, lo), hi) * 2.0) / 2.0
        if key not in self._cache:
            import scipy.linalg

            p, v = self.vehicle, key
            cf2, cr2 = 2 * p.cf_n_per_rad, 2 * p.cr_n_per_rad
            m, iz, lf, lr = p.mass_kg, p.yaw_inertia_kgm2, p.lf_m, p.lr_m
            a = np.array(
                [
                    [-(cf2 + cr2) / (m * v), -v - (cf2 * lf - cr2 * lr) / (m * v)],
                    [-(cf2 * lf - cr2 * lr) / (iz * v), -(cf2 * lf**2 + cr2 * lr**2) / (iz * v)],
                ]
            )
            b = np.array([cf2 / m, cf2 * lf / iz])
            aug = np.zeros((3, 3))
            aug[:2, :2], aug[:2, 2] = a, b
            e = scipy.linalg.expm(aug * self.dt)
            self._cache[key] = (e[:2, :2], e[:2, 2].copy())
        return self._cache[key]

    @property
    def yaw_rate(self) -> float:
        """The yaw rate now: what this period's measurement sees."""
        return float(self.state[1])

    def advance(self, angle_rad: float, speed_mps: float) -> None:
        """Apply ``angle_rad`` over one period."""
        phi, gamma = self._matrices(speed_mps)
        self.state = phi @ self.state + gamma * angle_rad

    def step(self, angle_rad: float, speed_mps: float) -> float:
        """:attr:`yaw_rate` now, then :meth:`advance`."""
        r = self.yaw_rate
        self.advance(angle_rad, speed_mps)
        return r

    def steady_gain(self, speed_mps: float) -> float:
        """Steady-state yaw rate per radian of road-wheel angle: ``V / (l + K_us V^2)``."""
        p, v = self.vehicle, max(speed_mps, 1.0)
        return v / (p.wheelbase_m + p.understeer_gradient_rad_per_mps2 * v * v)


#: A moment is quasi-steady when the yaw rate and the wheel angle, each through
#: a first-order filter of STEADY_FILTER_S (the IMU's noise alone spans 0.004
#: rad/s over half a second), have stayed within half of these spans of where
#: the moment began for STEADY_S.
STEADY_S = 0.5
STEADY_FILTER_S = 0.2
STEADY_YAW_RPS = 0.004
STEADY_STEER_RAD = 0.0005
#: Steady moments count only this fast: slower, ``l / V^2`` is most of the
#: steer, and a wheelbase a centimetre off would read as understeer.
STEADY_MIN_SPEED_MPS = 10.0
STEADY_MAX_SPEED_MPS = 100.0  #: beyond, no road car: a finite but absurd speed must not poison the sums
#: Steady samples are one moment per half a second: counted as that many.
SAMPLES_PER_STEADY = 50
#: A steady fit needs at least this many of them (hil identify's and the online one's).
MIN_STEADY_SAMPLES = 200


class SteadyMoments:
    """The quasi-steady moments of a drive, one period at a time, for the
    steady-state understeer fit ``delta - l r / V = K_us a_y - offset`` (the
    constant-radius method of ISO 4138; ``a_y = V r``): ``hil identify``'s
    and the online estimate's. A few comparisons a period, no window to scan."""

    def __init__(self, wheelbase_m: float, dt_s: float) -> None:
        self.wheelbase = float(wheelbase_m)
        self.alpha = 1.0 - math.exp(-dt_s / STEADY_FILTER_S)
        self.periods = max(int(round(STEADY_S / dt_s)), 2)
        self.reset()

    def reset(self) -> None:
        """A gap: the next moment begins after it."""
        self._f: list[float] | None = None  # (r, delta) filtered
        self._ref: tuple[float, float] | None = None  # where the moment began
        self._run = 0

    def push(self, yaw_rps: float, angle_rad: float, speed_mps: float) -> tuple[float, float] | None:
        """One period of valid measurements; ``(a_y, delta - l r / V)`` if it
        is steady (filtered values), else None. Too slow: a gap."""
        if not STEADY_MIN_SPEED_MPS <= speed_mps <= STEADY_MAX_SPEED_MPS:
            self.reset()
            return None
        f = self._f
        if f is None:
            f = self._f = [yaw_rps, angle_rad]
        else:
            f[0] += self.alpha * (yaw_rps - f[0])
            f[1] += self.alpha * (angle_rad - f[1])
        r, delta, ref = f[0], f[1], self._ref
        if ref is None or abs(r - ref[0]) > 0.5 * STEADY_YAW_RPS or abs(delta - ref[1]) > 0.5 * STEADY_STEER_RAD:
            self._ref, self._run = (r, delta), 1
            return None
        self._run += 1
        if self._run < self.periods:
            return None
        return speed_mps * r, delta - self.wheelbase * r / speed_mps
