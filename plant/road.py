"""Road geometry: a reference line (the lane centre) built from segments of
constant curvature or of curvature linear in arc length (transition curves,
clothoids, as roads are built: a bend entered without one asks the driver
for a step of yaw rate), sampled by arc length, with the lateral and heading
error of a pose relative to it."""

from __future__ import annotations

import numbers
from dataclasses import dataclass

import numpy as np

SAMPLE_M = 0.25  # arc-length step of the sampled line


@dataclass(frozen=True)
class Segment:
    length_m: float
    curvature_1pm: float  #: positive to the left; at the segment's start
    #: The curvature at the segment's end: a transition curve (clothoid), the
    #: curvature linear in arc length from ``curvature_1pm``. None: constant.
    end_curvature_1pm: float | None = None

    def __post_init__(self) -> None:
        if not (np.isfinite(self.length_m) and self.length_m > 0):
            raise ValueError(f"road segment length must be positive, got {self.length_m!r}")
        for name in ("curvature_1pm", "end_curvature_1pm"):
            value = getattr(self, name)
            if value is None and name == "end_curvature_1pm":
                continue
            # A number (numpy's too), not a bool: stored as a float, so that a scenario file round-trips.
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise ValueError(f"road {name.replace('_1pm', '')} must be a number, got {value!r}")
            if not (np.isfinite(value) and abs(value) <= 0.05):
                raise ValueError(f"road {name.replace('_1pm', '')} must be within +-0.05 1/m, got {value!r}")
            object.__setattr__(self, name, float(value))

    @property
    def end(self) -> float:
        """The curvature at the segment's end."""
        return self.curvature_1pm if self.end_curvature_1pm is None else self.end_curvature_1pm


class Road:
    """A reference line starting at the origin heading along +X."""

    def __init__(self, segments: tuple[Segment, ...]) -> None:
        if not segments:
            raise ValueError("a road needs at least one segment")
        self.segments = segments
        lengths = np.array([s.length_m for s in segments])
        self.length_m = float(lengths.sum())
        self.s = np.arange(0.0, self.length_m + SAMPLE_M, SAMPLE_M)
        ends = np.cumsum(lengths)
        idx = np.minimum(np.searchsorted(ends, self.s, side="right"), len(segments) - 1)
        start, end = np.array([g.curvature_1pm for g in segments]), np.array([g.end for g in segments])
        along = np.clip((self.s - (ends - lengths)[idx]) / lengths[idx], 0.0, 1.0)  # share of its segment
        self.kappa = start[idx] + (end[idx] - start[idx]) * along
        # Heading and position by integrating the curvature (trapezoid, then midpoint heading).
        self.theta = np.concatenate([[0.0], np.cumsum(0.5 * (self.kappa[1:] + self.kappa[:-1]) * SAMPLE_M)])
        mid = 0.5 * (self.theta[1:] + self.theta[:-1])
        self.x = np.concatenate([[0.0], np.cumsum(np.cos(mid) * SAMPLE_M)])
        self.y = np.concatenate([[0.0], np.cumsum(np.sin(mid) * SAMPLE_M)])

    def curvature_at(self, s_m: float) -> float:
        """The curvature of the sample nearest to ``s_m``: the one :meth:`project`
        turns the heading by, so that a camera's curvature and heading agree
        (the sample below it made the heading turn up to one sample, 33 ms at
        7.5 m/s, before the curvature said so, and the stuck-sensor check
        took the IMU for stuck)."""
        i = int(np.clip(round(s_m / SAMPLE_M), 0, len(self.s) - 1))
        return float(self.kappa[i])

    def project(self, X: float, Y: float, s_guess: float) -> tuple[float, float, float]:
        """``(s, lateral offset to the left, line heading)`` of the point nearest
        to ``(X, Y)``, searched around ``s_guess`` (the last known position)."""
        i0 = int(np.clip(s_guess / SAMPLE_M, 0, len(self.s) - 1))
        lo, hi = max(0, i0 - 40), min(len(self.s), i0 + 200)
        d2 = (self.x[lo:hi] - X) ** 2 + (self.y[lo:hi] - Y) ** 2
        i = lo + int(np.argmin(d2))
        th = self.theta[i]
        dx, dy = X - self.x[i], Y - self.y[i]
        along = dx * np.cos(th) + dy * np.sin(th)
        offset = -dx * np.sin(th) + dy * np.cos(th)
        return float(self.s[i] + along), float(offset), float(th + self.kappa[i] * along)


STRAIGHT = (Segment(5000.0, 0.0),)
