"""The operating envelope: where the car may drive, and so where the controller
must be stable. Defined once: `hil check` takes its corners from here, and a
test holds `campaigns/envelope.toml` (the campaign that drives it through the
whole controller) to the same numbers."""

from __future__ import annotations

from typing import NamedTuple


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
