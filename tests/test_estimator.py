import numpy as np
import pytest

from hil.control.estimator import EstimatorConfig, LateralEstimator, steady_state_gain
from hil.control.model import discretise, lateral_error_model
from hil.control.vehicle import SEDAN

#: These runs' plant has exactly the latencies each test names (none unless it says).
NONE = EstimatorConfig(camera_latency_steps=0, actuator_latency_steps=0)


def run(fine_model, config, steps=400, camera_latency=0, actuator_latency=0, seed=0):
    """Simulate the linear plant with latencies; return (true states, estimates)."""
    rng = np.random.default_rng(seed)
    est = LateralEstimator(config)
    K = steady_state_gain(fine_model, config)
    x = np.array([0.3, 0.1, 0.01, 0.0])
    sent = [0.0] * (actuator_latency + 1)
    ys = []
    truth, estimates = [], []
    for k in range(steps):
        ys.append(fine_model.C @ x)
        cam = ys[-1 - camera_latency] if k >= camera_latency else None  # the camera is late...
        yaw = ys[-1][2]  # ...the IMU is not
        x_hat = est.update(fine_model, K, None if cam is None else (cam[0], cam[1]), yaw, 0.0)
        u = 0.002 * np.sin(0.02 * k) + 0.001 * rng.standard_normal()
        est.commanded(u)
        sent.append(u)
        truth.append(x.copy())
        estimates.append(x_hat)
        x = fine_model.step(x, sent[-1 - actuator_latency])
    return np.array(truth), np.array(estimates)


def test_the_unmeasured_lateral_speed_is_reconstructed(fine_model):
    truth, est = run(fine_model, NONE)
    # After the transient the estimate of de_y/dt (not measured) tracks the truth.
    np.testing.assert_allclose(est[100:, 1], truth[100:, 1], atol=2e-3)
    np.testing.assert_allclose(est[100:, [0, 2, 3]], truth[100:, [0, 2, 3]], atol=1e-4)


def test_camera_latency_is_compensated(fine_model):
    # The camera reports what was 3 periods ago; the estimate is still of now.
    truth, est = run(fine_model, EstimatorConfig(camera_latency_steps=3, actuator_latency_steps=0), camera_latency=3)
    np.testing.assert_allclose(est[100:], truth[100:], atol=2e-3)


def test_actuator_latency_is_compensated(fine_model):
    # With commands taking 2 periods to act, the MPC must start from the state
    # 2 periods ahead: the estimate then equals the truth 2 steps later.
    d = 2
    truth, est = run(fine_model, EstimatorConfig(camera_latency_steps=0, actuator_latency_steps=d), actuator_latency=d)
    np.testing.assert_allclose(est[100:-d], truth[100 + d :], atol=2e-3)


def test_uncompensated_latency_is_visibly_worse(fine_model):
    truth, good = run(fine_model, EstimatorConfig(camera_latency_steps=3, actuator_latency_steps=0), camera_latency=3)
    _, bad = run(fine_model, NONE, camera_latency=3)
    err_good = np.abs(good[100:, 0] - truth[100:, 0]).max()
    err_bad = np.abs(bad[100:, 0] - truth[100:, 0]).max()
    assert err_bad > 5 * err_good


def test_gain_is_stabilising(fine_model):
    K = steady_state_gain(fine_model, EstimatorConfig())
    # Error dynamics of the a-priori estimate: (I - K C) Phi.
    A_err = (np.eye(4) - K @ fine_model.C) @ fine_model.Phi
    assert np.abs(np.linalg.eigvals(A_err)).max() < 1.0


def test_first_measurement_initialises_the_state(fine_model):
    est = LateralEstimator(NONE)
    K = steady_state_gain(fine_model, NONE)
    x = est.update(fine_model, K, (0.5, 0.02), 0.01, 0.0)
    assert x[0] == pytest.approx(0.5) and x[2] == pytest.approx(0.02) and x[3] == pytest.approx(0.01)


@pytest.mark.parametrize("speed", [5.0, 10.0, 30.0])
def test_a_car_that_starts_at_a_heading_to_its_lane_is_met_moving_off_it(speed):
    # Wheels straight, no yaw: the car moves off its lane at V e_psi, and the
    # filter starts there (it started at 0 and then blamed its sensors, issue 22).
    model = discretise(lateral_error_model(SEDAN, speed, 10.0), 0.01)
    est = LateralEstimator(NONE)
    K = steady_state_gain(model, NONE)
    x = est.update(model, K, (-2.0, -0.2), 0.0, 0.0)
    assert x[1] == pytest.approx(speed * -0.2, rel=0.02)
    # ... and follows the car that does so, never leaving its gate.
    truth = np.array([-2.0, speed * -0.2, -0.2, 0.0])
    for _ in range(100):
        truth = model.step(truth, 0.0)
        est.commanded(0.0)
        est.update(model, K, (truth[0], truth[2]), truth[3], 0.0)
        assert est.rejected_in_a_row == 0
    np.testing.assert_allclose(est.x, truth, atol=1e-3)


def test_latencies_changed_on_the_way_are_compensated_from_then_on(fine_model):
    """An online estimate's new latencies: after the change the estimate of
    now is as good as a filter configured with them from the start."""
    est = LateralEstimator(NONE)
    K = steady_state_gain(fine_model, NONE)
    rng = np.random.default_rng(5)
    x = np.array([0.3, 0.1, 0.01, 0.0])
    ys, sent, truth, estimates = [], [0.0] * 4, [], []
    for k in range(600):
        if k == 200:
            est.set_latencies(3, 2)
            assert est.latencies == (3, 2)
        ys.append(fine_model.C @ x)
        cam = ys[-1 - 3] if k >= 3 else None  # the camera is 3 periods late, the EPS 2, all along
        x_hat = est.update(fine_model, K, None if cam is None else (cam[0], cam[1]), ys[-1][2], 0.0)
        u = 0.002 * np.sin(0.02 * k) + 0.001 * rng.standard_normal()
        est.commanded(u)
        sent.append(u)
        truth.append(x.copy())
        estimates.append(x_hat)
        x = fine_model.step(x, sent[-1 - 2])
    truth, estimates = np.array(truth), np.array(estimates)
    np.testing.assert_allclose(estimates[300:-2], truth[302:], atol=2e-3)
    with pytest.raises(ValueError, match="latencies must be in 0..20"):
        est.set_latencies(21, 0)
    with pytest.raises(ValueError):
        est.set_latencies(0, -1)


@pytest.mark.parametrize(("before", "after"), [(3, 2), (2, 3), (1, 2), (4, 1)])  # up one at a time, as adoption moves
def test_a_new_camera_latency_moves_the_estimate_with_it(fine_model, before, after):
    """No noise, a moving car, the camera's latency changing at k = 300 as the
    filter is told: right after the change the estimate of now is as good as
    before it (predicted on over a shorter latency, held over a longer one),
    not a period off."""
    da = 2
    est = LateralEstimator(EstimatorConfig(camera_latency_steps=before, actuator_latency_steps=da))
    K = steady_state_gain(fine_model, NONE)
    x = np.array([0.3, 0.4, 0.02, 0.05])
    ys, sent, truth, estimates = [], [0.0] * 10, [], []
    for k in range(340):
        if k == 300:
            est.set_latencies(after, da)
        dc = before if k < 300 else after
        ys.append(fine_model.C @ x)
        cam = ys[-1 - dc] if k >= dc else None
        estimates.append(est.update(fine_model, K, None if cam is None else (cam[0], cam[1]), ys[-1][2], 0.0))
        u = 0.003 * np.sin(0.05 * k)
        est.commanded(u)
        sent.append(u)
        truth.append(x.copy())
        x = fine_model.step(x, sent[-1 - da])
    err = np.abs(np.array(estimates[:-da]) - np.array(truth[da:]))[:, 0]
    before_change, after_change = err[280:300].max(), err[300:320].max()
    assert after_change <= 3 * before_change + 1e-9


def _run_on(plant, model, dc, yaw_gain, steps=600, spike_at=None, spike=1.0):
    """The filter of ``model`` on the linear plant ``plant`` (another car), its
    camera ``dc`` periods late and its IMU on time; (true states, estimates of now)."""
    config = EstimatorConfig(camera_latency_steps=dc, actuator_latency_steps=0)
    est = LateralEstimator(config)
    K = steady_state_gain(model, config)
    x = np.array([0.2, 0.1, 0.01, 0.0])
    ys, truth, estimates = [], [], []
    for k in range(steps):
        ys.append(plant.C @ x)
        cam = ys[-1 - dc] if k >= dc else None
        yaw = ys[-1][2] + (spike if k == spike_at else 0.0)
        estimates.append(est.update(model, K, None if cam is None else (cam[0], cam[1]), yaw, 0.0, yaw_gain))
        u = 0.004 * np.sin(0.03 * k)
        est.commanded(u)
        truth.append(x.copy())
        x = plant.step(x, u)
    return np.array(truth), np.array(estimates)


def test_the_imus_yaw_rates_across_the_camera_latency_correct_a_model_that_is_not_the_car(fine_model):
    """A car with front tyres 30 % stiffer and rear ones 30 % softer than the
    model, a camera 150 ms late: predicted on the model alone, the estimate of
    now is off in yaw rate and heading; with the IMU's yaw rates of those
    periods fused on the way it is many times closer in both. (Its lateral
    speed moves further from the car's, to what the model needs to turn at
    the yaw rate measured: the loop is what judges that,
    tests/test_robustness.py.)"""
    from hil.control.estimator import yaw_rate_gain

    car = discretise(lateral_error_model(SEDAN.scaled(1.3, 0.7, 1.0, 1.0), 30.0, 10.0), 0.01)
    truth, alone = _run_on(car, fine_model, 15, None)
    _, fused = _run_on(car, fine_model, 15, yaw_rate_gain(fine_model, NONE))
    err_alone, err_fused = np.abs(alone - truth)[100:].max(axis=0), np.abs(fused - truth)[100:].max(axis=0)
    assert err_fused[3] < err_alone[3] / 10  # yaw rate
    assert err_fused[2] < err_alone[2] / 3  # heading


def test_a_yaw_rate_out_of_the_gate_does_not_move_the_prediction_and_without_latency_there_is_nothing_to_fuse(
    fine_model,
):
    """The yaw rates between the camera's time and now pass the innovation
    gate as the camera-time one does: a 1 rad/s spike now leaves the estimate
    of now where it was (the camera-time fusion judges it 15 periods later),
    one of 0.005 rad/s inside the gate moves it. With no camera latency the
    filter is the one without them, exactly."""
    from hil.control.estimator import yaw_rate_gain

    gain = yaw_rate_gain(fine_model, NONE)
    _, clean = _run_on(fine_model, fine_model, 15, gain, steps=300)
    _, spiked = _run_on(fine_model, fine_model, 15, gain, steps=300, spike_at=299)
    np.testing.assert_array_equal(spiked[299], clean[299])
    _, inside = _run_on(fine_model, fine_model, 15, gain, steps=300, spike_at=299, spike=0.005)
    assert abs(inside[299][3] - clean[299][3]) > 0.002
    truth, none = _run_on(fine_model, fine_model, 0, None, steps=300)
    _, zero = _run_on(fine_model, fine_model, 0, gain, steps=300)
    np.testing.assert_array_equal(zero, none)
    assert np.abs(none - truth)[50:].max() < 1e-3


def test_the_default_gates_are_the_measured_ones_and_each_refuses_just_beyond_itself(fine_model):
    # campaigns/gates.toml: fault-free peaks 0.060 m, 0.0059 rad, 0.025 rad/s, with half again as margin.
    assert EstimatorConfig().innovation_gate == (0.1, 0.01, 0.04)
    config = EstimatorConfig(camera_latency_steps=0, actuator_latency_steps=0)
    K = steady_state_gain(fine_model, config)
    for i, gate in enumerate(config.innovation_gate):
        for step, refused in ((0.98 * gate, False), (1.02 * gate, True)):
            est = LateralEstimator(config)
            for _ in range(5):  # at rest, on the measurement
                est.update(fine_model, K, (0.0, 0.0), 0.0, 0.0)
                est.commanded(0.0)
            y = [0.0, 0.0, 0.0]
            y[i] = step  # one output jumps; the prediction of a car at rest stays at 0
            est.update(fine_model, K, (y[0], y[1]), y[2], 0.0)
            assert (est.rejected_in_a_row == 1) is refused, (i, step)
            assert est.suspect == (None if not refused else (0 if i < 2 else 1))
            # The peak is the innovation, refused or not.
            assert est.peak_innovation[i] == pytest.approx(step, rel=1e-9)


def test_the_peak_innovation_does_not_count_the_measurement_that_starts_the_filter(fine_model):
    est = LateralEstimator(NONE)
    est.update(fine_model, steady_state_gain(fine_model, NONE), (1.5, 0.05), 0.1, 0.0)  # the first: the start
    assert est.peak_innovation == (0.0, 0.0, 0.0)
