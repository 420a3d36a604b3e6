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


# -- the window about the straight-ahead command (a steering offset compensated) --

C = -0.004  #: the wheels stand 0.004 rad left of the EPS's angle: straight ahead is -0.004


@pytest.mark.parametrize(
    ("u", "u_prev", "expected"),
    [
        (C, C, C),
        (C + U_MAX, C + U_MAX - 0.0005, C + U_MAX),  # exactly the limit about the centre
        (0.02, C + U_MAX - 0.0001, C + U_MAX),  # beyond it: clamped there, not at +U_MAX
        (-0.02, C - U_MAX + 0.0001, C - U_MAX),  # the other side reaches further from the EPS's zero
        (0.02, 0.0, 0.0007),  # the rate limit is the same
        (0.0, C + U_MAX + 0.003, C + U_MAX + 0.003 - DU_MAX),  # from beyond: in at the rate
    ],
)
def test_the_angle_limit_about_the_straight_ahead_command(u, u_prev, expected):
    from hil.control.limits import limit_steer_about

    assert limit_steer_about(u, u_prev, C, U_MAX, DU_MAX) == pytest.approx(expected, abs=1e-15)
    assert limit_steer_about(u, u_prev, 0.0, U_MAX, DU_MAX) == pytest.approx(limit_steer(u, u_prev, U_MAX, DU_MAX))


def test_the_outputs_centre_is_bounded_to_the_sets_offset_and_never_nan():
    """Whatever computes it, the window never moves further from the EPS's zero
    than the uncertainty set's largest offset (what the robustness check
    covers), and a non-finite centre is the EPS's zero."""
    from hil.control.envelope import UNCERTAINTY
    from hil.supervisor.output import MAX_CENTRE_RAD, SteerOutput
    from hil.wire.frames import SteerCommand

    assert MAX_CENTRE_RAD == pytest.approx(UNCERTAINTY.steer_offset_rad)
    out = SteerOutput(U_MAX, DU_MAX, 10_000_000)
    for asked, got in (
        (0.003, 0.003),
        (0.1, MAX_CENTRE_RAD),
        (-0.1, -MAX_CENTRE_RAD),
        (math.nan, 0.0),
        (math.inf, 0.0),
    ):
        out.centre = asked
        assert out.centre == got
    out.centre = C
    # An inactive command (the driver's wheel) beyond the shifted window: the
    # next active one starts from inside it, about the centre.
    out.limit(SteerCommand(0.02, False), 0)
    assert out.previous == pytest.approx(C + U_MAX)
    out.limit(SteerCommand(-0.02, False), 10_000_000)
    assert out.previous == pytest.approx(C - U_MAX)
    sent = out.limit(SteerCommand(-0.02, True), 20_000_000)
    assert sent.angle_rad == pytest.approx(C - U_MAX)
    for k in range(3, 40):  # pushed to the other side: the rate limit, then the window about C
        sent = out.limit(SteerCommand(0.02, True), k * 10_000_000)
    assert sent.angle_rad == pytest.approx(C + U_MAX)
