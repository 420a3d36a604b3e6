"""Lateral reference: minimum-jerk (quintic) lateral-offset manoeuvres and the
output references the MPC tracks.

For a desired lateral error ``e_y^d(t)`` on a straight road the outputs follow
from the model's kinematics (PAPER.md sec. 1, small angles):

    e_psi^d   = (d e_y^d / dt) / Vx
    e_yL^d    = e_y^d + L e_psi^d
    psi_dot^d = -(d^2 e_y^d / dt^2) / Vx
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hil.control.model import N_OUTPUTS


@dataclass(frozen=True)
class Manoeuvre:
    """Move the lateral error target from ``start_m`` to ``end_m`` between
    ``t_start_s`` and ``t_start_s + duration_s`` along a quintic."""

    t_start_s: float
    duration_s: float
    start_m: float
    end_m: float

    def __post_init__(self) -> None:
        if not np.isfinite(self.duration_s) or self.duration_s <= 0:
            raise ValueError(f"manoeuvre duration must be positive, got {self.duration_s!r}")
        if not all(np.isfinite(v) for v in (self.t_start_s, self.start_m, self.end_m)):
            raise ValueError("manoeuvre start time and offsets must be finite")

    @property
    def t_end_s(self) -> float:
        return self.t_start_s + self.duration_s


@dataclass(frozen=True)
class LateralProfile:
    """A sequence of non-overlapping manoeuvres; between them the target is held."""

    manoeuvres: tuple[Manoeuvre, ...] = ()
    initial_m: float = 0.0

    def __post_init__(self) -> None:
        level = self.initial_m
        prev_end = -np.inf
        for m in self.manoeuvres:
            if m.t_start_s < prev_end:
                raise ValueError(f"manoeuvre at {m.t_start_s} s overlaps the one before it")
            if not np.isclose(m.start_m, level):
                raise ValueError(f"manoeuvre at {m.t_start_s} s starts at {m.start_m} m, but the target is {level} m")
            level, prev_end = m.end_m, m.t_end_s

    def lateral(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(e_y^d, d e_y^d/dt, d^2 e_y^d/dt^2)`` at the times ``t_s``."""
        t = np.asarray(t_s, dtype=float)
        y = np.full(t.shape, self.initial_m)
        dy = np.zeros(t.shape)
        ddy = np.zeros(t.shape)
        for m in self.manoeuvres:
            # Offsets add: before a manoeuvre its term is 0, after it is `span`.
            s, ds, dds = quintic(np.clip((t - m.t_start_s) / m.duration_s, 0.0, 1.0))
            span, T = m.end_m - m.start_m, m.duration_s
            y += span * s
            dy += span * ds / T
            ddy += span * dds / T**2
        return y, dy, ddy

    def outputs(self, t_s: np.ndarray, vx_mps: float, lookahead_m: float) -> np.ndarray:
        """Output references ``[e_yL^d, e_psi^d, psi_dot^d]``, shape ``(len(t), 3)``."""
        y, dy, ddy = self.lateral(t_s)
        out = np.empty((np.size(y), N_OUTPUTS))
        e_psi = dy / vx_mps
        out[:, 0] = y + lookahead_m * e_psi
        out[:, 1] = e_psi
        out[:, 2] = -ddy / vx_mps
        return out


_POWERS = np.arange(6)
#: The minimum-jerk move from 0 to 1 over ``tau`` in [0, 1],
#: ``s = 10 tau^3 - 15 tau^4 + 6 tau^5``, and its first and second derivatives
#: by ``tau``: coefficients of ``tau^0 .. tau^5``, one row each. The one
#: definition of the manoeuvre's shape.
QUINTIC = np.array(
    [
        [0.0, 0.0, 0.0, 10.0, -15.0, 6.0],
        [0.0, 0.0, 30.0, -60.0, 30.0, 0.0],
        [0.0, 60.0, -180.0, 120.0, 0.0, 0.0],
    ]
)


def quintic(tau) -> np.ndarray:
    """``(s, ds/dtau, d^2s/dtau^2)`` at ``tau`` (clipped to [0, 1] by the caller)."""
    powers = np.asarray(tau, dtype=float)[..., None] ** _POWERS
    return np.moveaxis(powers @ QUINTIC.T, -1, 0)


LANE_WIDTH_M = 3.5

#: The paper's scenario (sec. 4, Fig. 4): one lane over 10-15 s, then two lanes
#: back over 20-25 s; 30 s in all.
PAPER_LANE_CHANGE = LateralProfile(
    (
        Manoeuvre(10.0, 5.0, 0.0, LANE_WIDTH_M),
        Manoeuvre(20.0, 5.0, LANE_WIDTH_M, -LANE_WIDTH_M),
    )
)
PAPER_DURATION_S = 30.0


class TargetFollower:
    """The planner's target offset turned into a previewable ``e_y^d``.

    ``LAT_REQUEST`` carries the target offset from the lane centre (positive to
    the left) and a duration. With errors desired minus actual, being ``d``
    to the left of the lane centre is ``e_y = -d``. A new target starts a
    quintic from the current reference value; the same target again changes
    nothing (the request is repeated every 100 ms).

    :meth:`outputs` is on the 10 ms path, so it evaluates the quintic as one
    product of the powers of ``tau`` with a coefficient matrix made once per
    manoeuvre and speed.
    """

    MIN_DURATION_S = 0.5  # a shorter move would ask for more than the steer limits give

    def __init__(self) -> None:
        self.target_m: float | None = None
        self._start_s = 0.0
        self._duration_s = 1.0
        self._from_m = 0.0
        self._span_m = 0.0
        self._coeffs_key: tuple[float, float] | None = None
        self._coeffs = np.zeros((6, N_OUTPUTS))

    def lateral_at(self, t_s: float) -> float:
        """``e_y^d`` at ``t_s``."""
        tau = min(max((t_s - self._start_s) / self._duration_s, 0.0), 1.0)
        return self._from_m + self._span_m * float(quintic(tau)[0])

    def request(self, target_offset_m: float, duration_s: float, t_s: float) -> bool:
        """Take a request received at ``t_s``; True if it starts a new manoeuvre."""
        if self.target_m is not None and abs(target_offset_m - self.target_m) < 1e-9:
            return False
        start = self.lateral_at(t_s)
        self._start_s, self._duration_s = t_s, max(duration_s, self.MIN_DURATION_S)
        self._from_m, self._span_m = start, -target_offset_m - start
        self._coeffs_key = None
        self.target_m = target_offset_m
        return True

    def profile(self) -> LateralProfile:
        """The same reference as a :class:`LateralProfile` (for plots and tests)."""
        if self._span_m == 0.0:
            return LateralProfile(initial_m=self._from_m)
        end = self._from_m + self._span_m
        return LateralProfile((Manoeuvre(self._start_s, self._duration_s, self._from_m, end),), initial_m=self._from_m)

    def _coefficients(self, vx_mps: float, lookahead_m: float) -> np.ndarray:
        key = (vx_mps, lookahead_m)
        if key != self._coeffs_key:
            S, T = self._span_m, self._duration_s
            y = S * QUINTIC[0]
            y[0] += self._from_m
            dy = QUINTIC[1] * (S / T)
            ddy = QUINTIC[2] * (S / T**2)
            self._coeffs = np.column_stack([y + lookahead_m * dy / vx_mps, dy / vx_mps, -ddy / vx_mps])
            self._coeffs_key = key
        return self._coeffs

    def outputs(self, t_s: np.ndarray, vx_mps: float, lookahead_m: float) -> np.ndarray:
        """``[e_yL^d, e_psi^d, psi_dot^d]`` at the times ``t_s``, shape ``(len(t), 3)``."""
        tau = (t_s - self._start_s) / self._duration_s
        np.minimum(np.maximum(tau, 0.0, out=tau), 1.0, out=tau)  # ufuncs: np.clip costs twice as much
        return (tau[:, None] ** _POWERS) @ self._coefficients(vx_mps, lookahead_m)
