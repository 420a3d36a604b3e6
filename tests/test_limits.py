import math

import pytest

from hil.control.limits import limit_steer

U_MAX, DU_MAX = 0.007, 0.0007


@pytest.mark.parametrize(
    ("u", "u_prev", "expected"),
    [
        (0.0, 0.0, 0.0),
        (0.0007, 0.0, 0.0007),  # exactly the rate limit passes
        (0.00070001, 0.0, 0.0007),  # just past it is clamped
        (-0.0008, 0.0, -0.0007),
        (0.007, 0.0065, 0.007),  # exactly the angle limit
        (0.0071, 0.0068, 0.007),  # rate allows it, angle does not
        (-0.0071, -0.0068, -0.007),
        (0.02, 0.0069, 0.007),
        (0.0, 0.007, 0.0063),  # ramp out at the rate limit
        # A previous command beyond the angle limit (one that tightened with
        # speed): brought inside at the rate limit, never in one step.
        (0.0, 0.01, 0.0093),
        (0.02, 0.01, 0.0093),
        (-0.02, -0.0075, -0.007),
    ],
)
def test_steer_limits_at_their_boundaries(u, u_prev, expected):
    assert limit_steer(u, u_prev, U_MAX, DU_MAX) == pytest.approx(expected, abs=1e-15)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_request_holds_the_previous_command(bad):
    assert limit_steer(bad, 0.003, U_MAX, DU_MAX) == 0.003


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_previous_command_counts_as_centre(bad):
    assert limit_steer(0.005, bad, U_MAX, DU_MAX) == pytest.approx(0.0007)
    assert math.isfinite(limit_steer(bad, bad, U_MAX, DU_MAX))
