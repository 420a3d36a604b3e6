import numpy as np
import pytest

from hil.control.prediction import Horizon, lift

HORIZONS = [Horizon(8, 4, 3), Horizon(12), Horizon(16), Horizon(1, 5, 4), Horizon(3, 2, 7), Horizon(5, 5, 5)]


def brute_force_outputs(fine, horizon, x, du, u_prev, psi_dot_d):
    """Step the fine model one Tc at a time with the move-blocked input:
    increment j takes effect at its move offset and is held until the next."""
    moves = dict(zip(horizon.move_offsets.tolist(), du))
    points = set(horizon.output_offsets.tolist())
    u = u_prev
    ys = []
    for i in range(horizon.span_steps):
        u += moves.get(i, 0.0)
        x = fine.step(x, u, psi_dot_d)
        if i + 1 in points:
            ys.append(fine.C @ x)
    return np.array(ys)


@pytest.mark.parametrize("horizon", HORIZONS, ids=str)
def test_lifted_prediction_equals_step_by_step_simulation(fine_model, horizon, rng):
    lifted = lift(fine_model, horizon)
    for _ in range(20):
        x = rng.normal(size=4) * [0.5, 0.3, 0.05, 0.05]
        du = rng.uniform(-7e-4, 7e-4, horizon.n_points)
        u_prev = rng.uniform(-0.007, 0.007)
        q = rng.normal() * 0.02
        expected = brute_force_outputs(fine_model, horizon, x, du, u_prev, q)
        np.testing.assert_allclose(lifted.predict(x, du, u_prev, q), expected, rtol=1e-10, atol=1e-13)


@pytest.mark.parametrize("horizon", HORIZONS, ids=str)
def test_theta_is_block_lower_triangular(fine_model, horizon):
    # An increment cannot affect a point that comes before it takes effect.
    theta = lift(fine_model, horizon).Theta.reshape(horizon.n_points, 3, horizon.n_points)
    for point in range(horizon.n_points):
        assert np.all(theta[point, :, point + 1 :] == 0.0)
        assert np.any(theta[point, :, point] != 0.0)


def test_paper_case_a_offsets():
    h = Horizon(8, 4, 3)
    assert h.output_offsets.tolist() == [1, 2, 3, 4, 5, 6, 7, 8, 11, 14, 17, 20]
    assert h.move_offsets.tolist() == [0, 1, 2, 3, 4, 5, 6, 7, 8, 11, 14, 17]
    assert h.n_points == 12 and h.span_steps == 20


def test_single_horizon_is_np2_zero():
    h = Horizon(12)
    assert h.output_offsets.tolist() == list(range(1, 13))
    assert h.span_steps == 12


@pytest.mark.parametrize(
    ("offset", "index"), [(0, 0), (7, 7), (8, 8), (10, 8), (11, 9), (16, 10), (17, 11), (19, 11), (500, 11)]
)
def test_input_in_force_at_an_offset(offset, index):
    assert Horizon(8, 4, 3).input_index_at(offset) == index


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(np1=0), "np1 must be >= 1"),
        (dict(np1=4, np2=-1), "np2 must be >= 0"),
        (dict(np1=4, np2=2, nn=0), "nn must be >= 1"),
        (dict(np1=4.0), "np1 must be an integer"),
        (dict(np1=True), "np1 must be an integer"),
    ],
)
def test_bad_horizon_is_rejected(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Horizon(**kwargs)
