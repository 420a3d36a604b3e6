"""The loop on a car the controller was not told about (hil/control/robustness.py,
hil/tools/robust.py): the linear map is the controller's own filter and law
stepped by hand, the uncertainty set is what the issue states, and the
measurements it rests on (a default that ignores latency diverges; one that
compensates it does not) hold."""

import math
from dataclasses import replace

import numpy as np
import pytest

from hil.config.settings import ControllerConfig
from hil.control.envelope import UNCERTAINTY, CarSample, uncertainty_corners, uncertainty_interior
from hil.control.estimator import EstimatorConfig, LateralEstimator
from hil.control.model import N_STATES
from hil.control.robustness import Truth, closed_loop
from hil.control.vehicle import BMW_320I, PRESETS, SEDAN
from hil.tools.robust import check_car, check_speed, format_table, nominal_at, truth_for

OPEN_GATE = (100.0, 100.0, 100.0)  # no measurement is refused: the map has no gate


def config_with(dc: int, da: int, **estimator) -> ControllerConfig:
    return replace(
        ControllerConfig(),
        estimator=EstimatorConfig(camera_latency_steps=dc, actuator_latency_steps=da, **estimator),
    )


def run_by_hand(
    truth: Truth, config: ControllerConfig, speed: float, x0, steps: int, bias=0.0, offset=0.0, pdd=0.0, comp=0.0
):
    """The plant of ``truth`` with its delay lines, and the controller's real
    LateralEstimator with the MPC's unconstrained law, stepped tick by tick;
    ``comp`` the steering offset it compensates (the EPS is sent the wheels'
    angle less it, as hil/supervisor/controller.py does)."""
    nominal = nominal_at(config, speed)
    est = LateralEstimator(config.estimator)
    est.initialised = True  # from x^ = 0, as the map starts
    law = nominal.law
    x, a = np.array(x0, dtype=float), 0.0
    cams = [np.zeros(2)] * truth.camera_steps  # what the camera has in its pipe
    commands = [0.0] * 64  # commands[-1 - j] = c(k-1-j)
    alpha = 1.0 if truth.tau_s == 0 else 1.0 - math.exp(-nominal.model.dt_s / truth.tau_s)
    xs = []
    for _ in range(steps):
        view = x[[0, 2]]
        cams.append(view)
        seen = cams.pop(0) if truth.camera_steps else view
        pred = est.update(nominal.model, nominal.gain, (seen[0], seen[1]), x[3] + bias, pdd, nominal.yaw_gain)
        c_prev = est.last_command
        p = np.concatenate([pred, [c_prev, pdd], np.zeros(len(law) - N_STATES - 2)])
        c = c_prev + law @ p
        est.commanded(c)
        commands.append(c)
        target = commands[-1 - truth.dead_steps] - comp
        a = a + alpha * (target + offset - a)
        x = truth.model.Phi @ x + truth.model.Gamma2 * a + truth.model.Gammaq * pdd
        xs.append(x)
    return np.array(xs)


@pytest.mark.parametrize(
    ("car", "dc", "da", "speed"),
    [
        (CarSample("sedan"), 0, 0, 20.0),
        (CarSample("sedan", camera_latency_s=0.05, dead_time_s=0.03), 5, 3, 30.0),
        (CarSample("bmw_320i", 1.2, 0.8, 1.1, 0.9, 0.12, 0.04, 0.03), 7, 5, 15.0),
        (CarSample("sedan", camera_latency_s=0.02, tau_s=0.08), 10, 2, 40.0),
    ],
)
def test_the_map_is_the_estimator_and_the_law_stepped_by_hand(car, dc, da, speed):
    config = config_with(dc, da, innovation_gate=OPEN_GATE)
    bias, offset, pdd, comp = 0.003, 0.004, 0.02, 0.0025
    truth = truth_for(car, speed, config.lookahead_m, config.mpc.dt_s)
    x0 = (0.3, -0.1, 0.02, 0.01)
    by_hand = run_by_hand(truth, config, speed, x0, 200, bias, offset, pdd, comp)
    loop = closed_loop(truth._replace(yaw_bias_rps=bias, steer_offset_rad=offset, psi_dot_d_rps=pdd),
                       nominal_at(config, speed)._replace(offset_rad=comp))  # fmt: skip
    s = np.zeros(len(loop.d))
    s[loop.layout["x"]] = x0
    for k in range(200):
        s = loop.T @ s + loop.d
        np.testing.assert_allclose(s[loop.layout["x"]], by_hand[k], rtol=1e-9, atol=1e-12)


def test_told_the_truth_the_loop_is_the_loop_without_latency():
    """Compensated exactly, latency changes nothing the loop can see: the
    spectral radius with latencies told equals the one without any."""
    for speed in (10.0, 30.0):
        none = closed_loop(truth_for(CarSample("sedan"), speed, 10.0, 0.01), nominal_at(config_with(0, 0), speed))
        car = CarSample("sedan", camera_latency_s=0.08, dead_time_s=0.05)
        told = closed_loop(truth_for(car, speed, 10.0, 0.01), nominal_at(config_with(8, 5), speed))
        assert told.spectral_radius == pytest.approx(none.spectral_radius, abs=1e-9)


def test_a_controller_not_told_of_150_ms_of_camera_and_100_ms_of_eps_diverges_and_one_told_half_does_not():
    """The issue's measurement, in the linear loop: latency decides."""
    car = CarSample("sedan", camera_latency_s=0.15, dead_time_s=0.10)
    for speed in (30.0, 40.0):
        truth = truth_for(car, speed, 10.0, 0.01)
        assert closed_loop(truth, nominal_at(config_with(0, 0), speed)).spectral_radius > 1.0
        assert closed_loop(truth, nominal_at(config_with(8, 5), speed)).spectral_radius < 1.0


def test_the_set_is_the_one_the_issue_states():
    u = UNCERTAINTY
    assert u.camera_latency_s == (0.0, 0.15) and u.actuator_latency_s == (0.0, 0.10)
    assert u.cornering_stiffness_scale == (0.7, 1.3) and u.mass_scale == (0.8, 1.2)
    assert u.yaw_rate_bias_rps == 0.005 and u.steer_offset_rad == pytest.approx(math.radians(0.5))
    assert set(u.vehicles) == set(PRESETS)
    corners = uncertainty_corners()
    assert len(corners) == len(PRESETS) * 2**4 * 2 * 3
    assert {c.camera_latency_s for c in corners} == set(u.camera_latency_s)
    assert {(c.dead_time_s, c.tau_s) for c in corners} == {(0.0, 0.0), (0.1, 0.0), (0.0, 0.1)}
    inside = uncertainty_interior(200, seed=4)
    for c in inside:
        assert 0.0 <= c.camera_latency_s <= 0.15 and 0.0 <= c.dead_time_s + c.tau_s <= 0.1 + 1e-12
        assert 0.7 <= min(c.cf_scale, c.cr_scale) and max(c.cf_scale, c.cr_scale) <= 1.3
        assert 0.8 <= min(c.mass_scale, c.inertia_scale) and max(c.mass_scale, c.inertia_scale) <= 1.2
        assert abs(c.yaw_rate_bias_rps) <= 0.005 and abs(c.steer_offset_rad) <= u.steer_offset_rad
    assert {c.vehicle for c in inside} == set(PRESETS)
    p = CarSample("bmw_320i", 1.3, 0.7, 1.2, 0.8).params(PRESETS)
    assert p.cf_n_per_rad == pytest.approx(1.3 * BMW_320I.cf_n_per_rad)
    assert p.cr_n_per_rad == pytest.approx(0.7 * BMW_320I.cr_n_per_rad)
    assert p.mass_kg == pytest.approx(1.2 * BMW_320I.mass_kg)
    assert p.yaw_inertia_kgm2 == pytest.approx(0.8 * BMW_320I.yaw_inertia_kgm2)


def test_a_steering_offset_moves_where_the_car_settles_and_the_check_sees_it():
    config = config_with(5, 3)
    nominal = nominal_at(config, 20.0)
    clean = check_car(config, nominal, CarSample("sedan"), 20.0)
    off = check_car(config, nominal, CarSample("sedan", steer_offset_rad=0.0087, yaw_rate_bias_rps=0.005), 20.0)
    assert clean.bias_error_m == pytest.approx(0.0, abs=1e-9)
    assert off.bias_error_m > 0.01
    assert off.rho == pytest.approx(clean.rho)


def test_the_check_fails_a_speed_where_a_car_diverges_and_names_it():
    result = check_speed(config_with(0, 0), 40.0, [CarSample("sedan"), CarSample("sedan", camera_latency_s=0.15,
                                                                                     dead_time_s=0.1)])  # fmt: skip
    assert not result.ok and result.failed == 1
    assert "diverges on sedan" in result.failure() and "camera 150 ms" in result.failure()
    table = format_table([result])
    assert "FAIL" in table and "0 of 1 speeds pass" in table
    ok = check_speed(config_with(8, 5), 40.0, [CarSample("sedan", camera_latency_s=0.15, dead_time_s=0.1)])
    assert ok.ok and "1 of 1 speeds pass" in format_table([ok])
    assert ok.as_dict()["pass"] is True and ok.as_dict()["worst_spectral_radius"]["car"]["vehicle"] == "sedan"


def test_the_default_vehicle_is_the_nominal_one():
    assert ControllerConfig().vehicle == SEDAN


def hil(*args, timeout=300):
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "hil", *args], capture_output=True, text=True, timeout=timeout)


def test_hil_check_robust_passes_slow_speeds_fails_fast_ones_and_writes_both_tables(tmp_path):
    """The default at 5-7 m/s holds every corner; at 30-32 m/s it does not
    (README, "Robustness": not met there), and the exit status says so."""
    slow, fast = tmp_path / "slow.toml", tmp_path / "fast.toml"
    slow.write_text("[timing]\nspeed_min_mps = 5.0\nspeed_max_mps = 7.0\n")
    fast.write_text("[timing]\nspeed_min_mps = 30.0\nspeed_max_mps = 32.0\n")
    out = tmp_path / "check.json"
    ok = hil("check", "--config", str(slow), "--robust", "--samples", "4", "--json", str(out))
    assert ok.returncode == 0, ok.stderr
    assert "3 of 3 speeds pass on every car of the uncertainty set" in ok.stdout
    import json

    doc = json.loads(out.read_text())
    assert [r["cars"] for r in doc["robust"]] == [196] * 3 and len(doc["nominal"]) == 3
    bad = hil("check", "--config", str(fast), "--robust", "--samples", "0")
    assert bad.returncode == 1, bad.stderr
    assert "3 of 3 speeds pass  (rho" in bad.stdout  # the nominal check passes there
    assert "0 of 3 speeds pass on every car" in bad.stdout and "diverges on" in bad.stdout


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--samples", "3"], "error: --samples needs --robust"),
        (["--robust", "--samples", "-1"], "must be in 0..10000"),
        (["--robust", "--samples", "x"], "must be a whole number"),
    ],
)
def test_hil_check_robust_refuses_bad_options(args, message):
    r = hil("check", *args)
    assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr


def test_the_imus_yaw_rates_across_the_camera_latency_hold_a_car_the_model_alone_lets_diverge():
    """The oversteering BMW (front tyres x1.3, rear x0.7), camera 150 ms and EPS
    100 ms late, at 20 m/s, the default controller: the filter predicting
    across the camera's latency on its model alone lets it diverge; fusing
    the IMU's yaw rates of those periods holds it."""
    config = ControllerConfig()
    car = CarSample("bmw_320i", 1.3, 0.7, 0.8, 0.8, 0.15, 0.10, 0.0)
    truth = truth_for(car, 20.0, config.lookahead_m, config.mpc.dt_s)
    nominal = nominal_at(config, 20.0)
    assert nominal.yaw_gain is not None
    assert closed_loop(truth, nominal._replace(yaw_gain=None)).spectral_radius > 1.0
    assert closed_loop(truth, nominal).spectral_radius < 1.0


def test_the_offset_its_estimate_converges_to_compensated_the_car_settles_near_the_lane_centre():
    """On a straight road with the wheels 0.5 deg off and the IMU biased, the
    online estimate converges to the offset plus the bias over the car's yaw
    gain (the two share the fit's intercept at one speed). Compensating that
    settles the worst of the corners (every eighth here, each sign pair of
    bias and offset) three times closer than compensating nothing. (Over 208
    cars, 8 of 832 cases settle a little further: a bias with no offset.)"""
    from hil.control.delay_fit import YawModel
    from hil.supervisor.output import MAX_CENTRE_RAD

    config = ControllerConfig()
    worst_none = worst_compensated = 0.0
    for speed in (10.0, 30.0):
        nominal = nominal_at(config, speed)
        for car in uncertainty_corners()[::8]:
            if closed_loop(truth_for(car, speed, 10.0, 0.01), nominal).spectral_radius >= 1.0:
                continue
            gain = YawModel(car.params(PRESETS), 0.01).steady_gain(speed)
            for b in (1.0, -1.0):
                for o in (1.0, -1.0):
                    bias, offset = b * car.yaw_rate_bias_rps, o * car.steer_offset_rad
                    truth = truth_for(car, speed, 10.0, 0.01, yaw_bias_rps=bias, steer_offset_rad=offset)
                    none = closed_loop(truth, nominal).steady_lateral_error_m()
                    estimate = min(max(offset + bias / gain, -MAX_CENTRE_RAD), MAX_CENTRE_RAD)  # as compensated
                    compensated = closed_loop(truth, nominal._replace(offset_rad=estimate))
                    worst_none = max(worst_none, none)
                    worst_compensated = max(worst_compensated, compensated.steady_lateral_error_m())
    assert worst_none > 0.15
    assert worst_compensated < worst_none / 3


def test_with_its_understeer_learnt_the_oversteering_car_the_latencies_alone_cannot_hold_converges():
    """The BMW on front tyres x1.3 and rear x0.7, loaded (its critical speed
    26.5 m/s), camera 150 ms and EPS 100 ms late, at 35 m/s: the default
    compensating the car's own latencies still diverges on the sedan's model;
    with the model at the car's understeer gradient (what the online steady
    fit finds) it converges, and check_car counts that as learnt."""
    from hil.tools.robust import RHO_MAX, adapted_rho, learnt_nominal

    config = ControllerConfig()
    car = CarSample("bmw_320i", 1.3, 0.7, 1.2, 1.2, 0.15, 0.10, 0.0)
    truth = truth_for(car, 35.0, config.lookahead_m, config.mpc.dt_s)
    nominal = nominal_at(config, 35.0)
    own = nominal._replace(camera_steps=15, actuator_steps=10)
    assert closed_loop(truth, own).spectral_radius > 1.0
    learnt = learnt_nominal(config, car, 35.0)
    assert closed_loop(truth, learnt._replace(camera_steps=15, actuator_steps=10)).spectral_radius < 1.0
    assert adapted_rho(config, car, 35.0) <= RHO_MAX
    off = replace(config, adaptation=replace(config.adaptation, enabled=False))
    assert adapted_rho(off, car, 35.0) is None
