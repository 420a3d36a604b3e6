import numpy as np
import pytest

from hil.control.reference import PAPER_LANE_CHANGE, LateralProfile, Manoeuvre


def test_paper_lane_change_levels():
    y, dy, ddy = PAPER_LANE_CHANGE.lateral(np.array([0.0, 10.0, 12.5, 15.0, 17.0, 20.0, 22.5, 25.0, 30.0]))
    np.testing.assert_allclose(y, [0, 0, 1.75, 3.5, 3.5, 3.5, 0.0, -3.5, -3.5], atol=1e-12)
    # Minimum jerk: rest to rest, peak speed 1.875 * distance / duration at mid-manoeuvre.
    np.testing.assert_allclose(dy[[0, 1, 3, 5, 7]], 0, atol=1e-12)
    assert dy[2] == pytest.approx(1.875 * 3.5 / 5)
    assert dy[6] == pytest.approx(-1.875 * 7 / 5)
    np.testing.assert_allclose(ddy[[1, 2, 3, 6, 7]], 0, atol=1e-12)


def away_from_knots(t, h):
    # The jerk of a quintic rest-to-rest move jumps at its ends, so central
    # differences of the acceleration are only second-order accurate elsewhere.
    knots = np.array([10.0, 15.0, 20.0, 25.0])
    return np.min(np.abs(t[:, None] - knots), axis=1) > 1.5 * h


def test_derivatives_agree_with_finite_differences():
    t = np.linspace(9.0, 26.0, 3401)
    y, dy, ddy = PAPER_LANE_CHANGE.lateral(t)
    h = t[1] - t[0]
    keep = away_from_knots(t, h)
    keep[[0, -1]] = False
    np.testing.assert_allclose(np.gradient(y, h)[keep], dy[keep], atol=1e-4)
    np.testing.assert_allclose(np.gradient(dy, h)[keep], ddy[keep], atol=1e-4)


def test_output_reference_follows_the_model_kinematics():
    t = np.linspace(0.0, 30.0, 3001)
    vx, L = 30.0, 10.0
    ref = PAPER_LANE_CHANGE.outputs(t, vx, L)
    y, dy, ddy = PAPER_LANE_CHANGE.lateral(t)
    np.testing.assert_allclose(ref[:, 1], dy / vx)
    np.testing.assert_allclose(ref[:, 0], y + L * dy / vx)
    # On a straight road the model has d(e_psi)/dt = -psi_dot.
    keep = away_from_knots(t, t[1] - t[0])
    keep[[0, -1]] = False
    np.testing.assert_allclose(np.gradient(ref[:, 1], t)[keep], -ref[keep, 2], atol=2e-5)


def test_overlapping_manoeuvres_are_rejected():
    with pytest.raises(ValueError, match="overlaps"):
        LateralProfile((Manoeuvre(0.0, 5.0, 0.0, 1.0), Manoeuvre(4.0, 5.0, 1.0, 0.0)))


def test_a_manoeuvre_must_start_where_the_target_is():
    with pytest.raises(ValueError, match="starts at 0.0 m, but the target is 1.0 m"):
        LateralProfile((Manoeuvre(0.0, 5.0, 0.0, 1.0), Manoeuvre(6.0, 5.0, 0.0, 2.0)))


@pytest.mark.parametrize("duration", [0.0, -1.0, float("nan")])
def test_manoeuvre_needs_a_positive_duration(duration):
    with pytest.raises(ValueError, match="duration must be positive"):
        Manoeuvre(0.0, duration, 0.0, 1.0)


def test_target_follower_equals_the_quintic_profile():
    from hil.control.reference import TargetFollower

    f = TargetFollower()
    f.request(0.0, 1.0, 0.0)
    f.request(-3.5, 5.0, 10.0)
    t = np.linspace(0.0, 30.0, 3001)
    expected = LateralProfile((Manoeuvre(10.0, 5.0, 0.0, 3.5),)).outputs(t, 30.0, 10.0)
    np.testing.assert_allclose(f.outputs(t, 30.0, 10.0), expected, atol=1e-12)
    np.testing.assert_allclose(f.profile().outputs(t, 30.0, 10.0), expected, atol=1e-12)


def test_a_new_target_mid_manoeuvre_starts_from_where_the_reference_is():
    from hil.control.reference import TargetFollower

    f = TargetFollower()
    f.request(-3.5, 5.0, 0.0)
    mid = f.lateral_at(2.5)
    assert mid == pytest.approx(1.75)
    assert f.request(0.0, 4.0, 2.5)
    assert f.lateral_at(2.5) == pytest.approx(mid) and f.lateral_at(6.5) == pytest.approx(0.0)
    assert not f.request(0.0, 4.0, 3.0)  # the same target again: nothing new
