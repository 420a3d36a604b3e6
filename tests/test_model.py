import numpy as np
import pytest
import scipy.integrate

from hil.control.model import discretise, lateral_error_model
from hil.control.vehicle import SEDAN, VehicleParams


def rajamani_error_model(v: VehicleParams, vx: float):
    """Rajamani (2006) eq. 2.45, written out independently: state
    [e1, e1_dot, e2, e2_dot] with e1 = y - y_des, e2 = psi - psi_des (actual
    minus desired), input delta, disturbance psi_dot_des."""
    m, iz, lf, lr = v.mass_kg, v.yaw_inertia_kgm2, v.lf_m, v.lr_m
    cf, cr = v.cf_n_per_rad, v.cr_n_per_rad
    A = np.array(
        [
            [0, 1, 0, 0],
            [0, -(2 * cf + 2 * cr) / (m * vx), (2 * cf + 2 * cr) / m, (-2 * cf * lf + 2 * cr * lr) / (m * vx)],
            [0, 0, 0, 1],
            [
                0,
                -(2 * cf * lf - 2 * cr * lr) / (iz * vx),
                (2 * cf * lf - 2 * cr * lr) / iz,
                -(2 * cf * lf**2 + 2 * cr * lr**2) / (iz * vx),
            ],
        ]
    )
    B1 = np.array([0, 2 * cf / m, 0, 2 * cf * lf / iz])
    B2 = np.array([0, -(2 * cf * lf - 2 * cr * lr) / (m * vx) - vx, 0, -(2 * cf * lf**2 + 2 * cr * lr**2) / (iz * vx)])
    return A, B1, B2


@pytest.mark.parametrize("vx", [5.0, 15.0, 30.0, 40.0])
@pytest.mark.parametrize("lookahead", [0.0, 10.0, 25.0])
def test_model_agrees_with_rajamani_error_coordinates(vx, lookahead):
    # x_paper = T x_raj + t psi_dot_d with e_y = -e1, e_psi = -e2,
    # e_yL = e_y + L e_psi, psi_dot = e2_dot + psi_dot_d (psi_dot_d constant).
    # Then x_paper' = T x_raj' must hold for every x_raj, delta and psi_dot_d.
    model = lateral_error_model(SEDAN, vx, lookahead)
    Ar, Br, Bqr = rajamani_error_model(SEDAN, vx)
    T = np.array([[-1, 0, -lookahead, 0], [0, -1, 0, 0], [0, 0, -1, 0], [0, 0, 0, 1.0]])
    t = np.array([0, 0, 0, 1.0])
    scale = np.abs(T @ Ar).max()
    np.testing.assert_allclose(model.A @ T, T @ Ar, rtol=1e-12, atol=1e-12 * scale)
    np.testing.assert_allclose(model.B2, T @ Br, rtol=1e-12)
    np.testing.assert_allclose(model.A @ t + model.Bq, T @ Bqr, rtol=1e-12, atol=1e-12 * scale)


def test_output_is_lateral_offset_heading_and_yaw_rate():
    model = lateral_error_model(SEDAN, 30.0, 10.0)
    x = np.array([1.0, 2.0, 3.0, 4.0])
    np.testing.assert_array_equal(model.C @ x, [1.0, 3.0, 4.0])


def test_left_steer_reduces_lateral_error_and_turns_left():
    # Desired minus actual: a left steer moves the car left of the path.
    model = lateral_error_model(SEDAN, 30.0, 10.0)
    assert model.B2[1] < 0
    assert model.B2[3] > 0


def test_zoh_matches_numerical_integration(fine_model):
    model = lateral_error_model(SEDAN, 30.0, 10.0)
    x0 = np.array([0.3, -0.2, 0.01, 0.02])
    u, q = 0.004, 0.01

    def rhs(_t, x):
        return model.A @ x + model.B2 * u + model.Bq * q

    sol = scipy.integrate.solve_ivp(rhs, (0.0, 0.01), x0, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(fine_model.step(x0, u, q), sol.y[:, -1], rtol=1e-9, atol=1e-13)


def test_repeated_model_equals_stepping_with_held_input(fine_model, rng):
    far = fine_model.repeated(5)
    x = rng.normal(size=4)
    u, q = 0.003, -0.02
    y = x
    for _ in range(5):
        y = fine_model.step(y, u, q)
    np.testing.assert_allclose(far.step(x, u, q), y, rtol=1e-12, atol=1e-15)
    assert far.dt_s == pytest.approx(0.05)


def test_repeated_model_equals_zoh_at_the_long_period(fine_model):
    model = lateral_error_model(SEDAN, 30.0, 10.0)
    coarse = discretise(model, 0.03)
    far = fine_model.repeated(3)
    np.testing.assert_allclose(far.Phi, coarse.Phi, atol=1e-12)
    np.testing.assert_allclose(far.Gamma2, coarse.Gamma2, atol=1e-12)
    np.testing.assert_allclose(far.Gammaq, coarse.Gammaq, atol=1e-12)


@pytest.mark.parametrize("vx", [0.0, 0.5, -3.0, float("nan"), float("inf")])
def test_speed_outside_the_model_is_rejected(vx):
    with pytest.raises(ValueError, match="speed must be"):
        lateral_error_model(SEDAN, vx, 10.0)


def test_negative_lookahead_is_rejected():
    with pytest.raises(ValueError, match="look-ahead"):
        lateral_error_model(SEDAN, 30.0, -1.0)


@pytest.mark.parametrize("dt", [0.0, -0.01, float("nan")])
def test_bad_sample_time_is_rejected(dt):
    with pytest.raises(ValueError, match="sample time"):
        discretise(lateral_error_model(SEDAN, 30.0, 10.0), dt)


@pytest.mark.parametrize("field", ["mass_kg", "yaw_inertia_kgm2", "lf_m", "lr_m", "cf_n_per_rad", "cr_n_per_rad"])
@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), "heavy", True])
def test_vehicle_parameters_must_be_positive_numbers(field, bad):
    params = dict(mass_kg=1573.0, yaw_inertia_kgm2=2873.0, lf_m=1.1, lr_m=1.58, cf_n_per_rad=8e4, cr_n_per_rad=8e4)
    params[field] = bad
    with pytest.raises(ValueError, match=f"vehicle.{field}"):
        VehicleParams(**params)


def test_sedan_understeers():
    # lr > lf with equal stiffnesses: the front saturates first (K_us > 0).
    assert SEDAN.understeer_gradient_rad_per_mps2 == pytest.approx(1573 / 2.68 * (1.58 - 1.1) / 160000)
