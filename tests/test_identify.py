"""``hil identify``: the car's latencies and yaw gain from a log of a drive
steered with the truth hidden (the default configuration, which is told none
of the plant's latencies), against the plant's own values; the delay fit on
signals made by hand; logs that cannot give them. The whole grid of vehicles
and latencies is tools/identify_validation.py (README, "Identification")."""

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from hil.cli.main import main
from hil.config.settings import ControllerConfig, config_from_dict, load_config
from hil.control.delay_fit import DelayFit, YawModel
from hil.control.vehicle import BMW_320I, SEDAN
from hil.tools.identify import identify, read_drive
from hil.tools.pairing import run_pair
from hil.wire.matrix import CanMatrix
from plant.scenario import BUILTIN
from plant.vehicles import VehicleScale

SCALE = VehicleScale(1.2, 1.2, 1.1, 0.9)


@pytest.fixture(scope="module")
def drive_log(tmp_path_factory):
    """The identification drive on a heavier car with stiffer tyres, a camera
    100 ms late, an EPS of 50 ms dead time and 30 ms lag, a wheel 0.29 deg
    off: steered by the defaults, which know none of it."""
    scenario = replace(
        BUILTIN["identification"],
        vehicle_scale=SCALE,
        eps=replace(BUILTIN["identification"].eps, angle_offset_rad=0.005),
    )
    log = tmp_path_factory.mktemp("identify") / "drive.log"
    summary, _, _ = run_pair(scenario, "identify-drive", log_path=log, keep_series=False, config=ControllerConfig())
    assert summary["max_eyL_error_m"] < 0.6
    return log, scenario


def test_the_drive_gives_the_plants_latencies_and_yaw_gain(drive_log):
    log, scenario = drive_log
    result = identify(read_drive(log, CanMatrix()), SEDAN, 0.01)
    assert result.problems == ()
    assert result.camera.delay_steps == scenario.camera.latency_steps
    truth = scenario.eps.dead_time_steps + round(scenario.eps.tau_s / 0.01)
    assert abs(result.actuator_latency_steps - truth) <= 1
    speed = scenario.speed[0][1]
    true_gain = YawModel(SCALE.apply(SEDAN), 0.01).steady_gain(speed) / YawModel(SEDAN, 0.01).steady_gain(speed)
    assert result.yaw_gain == pytest.approx(true_gain, rel=0.10)
    # The IMU's bias (0.002 rad/s) from the camera's heading, and taken out:
    # in the offset it would be l r / V = 0.00027 rad at 20 m/s.
    assert result.imu_bias_rps == pytest.approx(scenario.imu.yaw_rate_bias_rps, abs=1e-4)
    assert result.steady.offset_rad == pytest.approx(0.005, abs=0.0001)
    assert result.offset_rad == pytest.approx(0.005, abs=0.0002)
    assert result.steady.understeer == pytest.approx(SCALE.apply(SEDAN).understeer_gradient_rad_per_mps2, abs=3e-4)


def test_hil_identify_writes_json_and_a_snippet_the_controller_loads(drive_log, tmp_path, capsys):
    log, scenario = drive_log
    out, js = tmp_path / "car.toml", tmp_path / "car.json"
    assert main(["identify", str(log), "--json", str(js), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "camera latency      10 periods =   100 ms" in text and f"wrote {out}" in text
    config = load_config(out)
    assert config.estimator.camera_latency_steps == 10
    assert abs(config.estimator.actuator_latency_steps - 8) <= 1
    # the wheel's 0.005 rad, the IMU's bias taken out (the test above), compensated from the start
    assert config.estimator.steer_offset_rad == pytest.approx(0.005, abs=0.0001)
    assert "the IMU's yaw-rate bias (+0.0020 rad/s) taken out" in out.read_text()
    # The configured car at the gradient measured, as the online estimate builds it
    # into the model: written commented out (it diverged at 35 m/s, hil/tools/identify.py).
    assert config.vehicle == ControllerConfig().vehicle
    measured = json.loads(js.read_text())["steady_state"]["understeer_rad_s2_per_m"]
    lines = out.read_text().splitlines()
    uncommented = "\n".join(x[2:] if x.startswith("# ") and ("=" in x or x == "# [vehicle]") else x for x in lines)
    import tomllib

    car = config_from_dict(tomllib.loads(uncommented)).vehicle
    assert car.understeer_gradient_rad_per_mps2 == pytest.approx(measured, abs=1e-6)
    assert car.cf_n_per_rad * car.cr_n_per_rad == pytest.approx(SEDAN.cf_n_per_rad * SEDAN.cr_n_per_rad, rel=1e-4)
    doc = json.loads(js.read_text())
    assert doc["camera_latency"]["steps"] == 10 and doc["problems"] == []
    assert doc["actuator_latency"]["steps"] == doc["actuator_latency_steps"]


def test_a_drive_with_no_steering_is_an_error_that_says_what_the_drive_needs(tmp_path, capsys):
    straight = replace(BUILTIN["lane_change"], requests=(), duration_s=15.0)
    log = tmp_path / "straight.log"
    run_pair(straight, "identify-straight", log_path=log, keep_series=False, config=ControllerConfig())
    out = tmp_path / "car.toml"
    assert main(["identify", str(log), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: the drive cannot give the latencies")
    assert "lane changes" in err and "Traceback" not in err
    assert not out.exists()  # nothing half-written


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("empty.log", b"", "no CAM_LANE frame"),
        ("other.log", b"(0.0) vcan0 123#DEADBEEF\n(0.1) vcan0 7FF#00\n", "no CAM_LANE frame"),
        ("random.blf", bytes(range(256)) * 8, "cannot read the CAN log"),
        ("random.asc", b"\xff\xfe" * 300, "cannot read the CAN log"),
        ("notes.txt", b"hello", "a CAN log is .log, .asc or .blf"),
        ("missing.log", None, "no such file"),
    ],
)
def test_what_is_not_a_log_of_a_drive_is_a_clear_error(tmp_path, capsys, name, content, message):
    path = tmp_path / name
    if content is not None:
        path.write_bytes(content)
    assert main(["identify", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and "Traceback" not in err


def test_frames_with_a_wrong_crc_are_left_out(drive_log, tmp_path):
    """Every CAM_LANE frame with a flipped bit: no period can be formed, as the controller would see none."""
    log, _ = drive_log
    lines = log.read_text().splitlines()
    camera_id = f"{CanMatrix()['CAM_LANE'].frame_id:03X}#"
    bad = []
    for line in lines:
        if camera_id in line:
            head, data = line.split("#")
            data = f"{int(data[0], 16) ^ 1:X}" + data[1:]
            line = f"{head}#{data}"
        bad.append(line)
    corrupt = tmp_path / "corrupt.log"
    corrupt.write_text("\n".join(bad) + "\n")
    with pytest.raises(Exception, match="no CAM_LANE frame"):
        read_drive(corrupt, CanMatrix())


@pytest.mark.parametrize(("delay", "noise"), [(0, 0.0), (3, 0.01), (12, 0.05), (20, 0.02)])
def test_the_delay_fit_finds_a_delay_made_by_hand(delay, noise):
    rng = np.random.default_rng(delay)
    x = np.convolve(rng.standard_normal(4000), np.ones(15) / 15, mode="same")
    fit = DelayFit(20)
    for k in range(len(x)):
        fit.push_regressor(x[k])
        y = 1.7 * (x[k - delay] if k >= delay else 0.0) + 0.3 + noise * rng.standard_normal()
        fit.add(y)
    est = fit.estimate()
    assert est.delay_steps == delay and est.low_steps <= delay <= est.high_steps
    assert est.gain == pytest.approx(1.7, rel=0.02) and est.intercept == pytest.approx(0.3, abs=0.02)


def test_the_delay_fit_forgets():
    fit = DelayFit(5, forgetting=0.99)
    assert fit.estimate() is None  # nothing yet
    rng = np.random.default_rng(1)
    xs = rng.standard_normal(3000)
    for k, x in enumerate(xs):  # delay 2 first, then 4: the old one is forgotten
        fit.push_regressor(x)
        d = 2 if k < 1500 else 4
        fit.add(xs[k - d] if k >= d else 0.0)
    assert fit.estimate().delay_steps == 4
    with pytest.raises(ValueError, match="forgetting"):
        DelayFit(5, forgetting=1.5)


def test_the_yaw_model_holds_the_single_track_cars_steady_state():
    for vehicle in (SEDAN, BMW_320I):
        for v in (10.0, 25.0):
            model = YawModel(vehicle, 0.01)
            for _ in range(2000):
                r = model.step(0.01, v)
            assert r == pytest.approx(0.01 * model.steady_gain(v), rel=1e-3)
            assert model.steady_gain(v) == pytest.approx(
                v / (vehicle.wheelbase_m + vehicle.understeer_gradient_rad_per_mps2 * v**2)
            )
    assert math.isfinite(YawModel(SEDAN, 0.01).step(0.01, 0.0))  # below walking pace: no division by zero


def test_an_eps_that_reports_no_angle_gives_the_yaw_rates_latency_and_says_so(drive_log):
    log, scenario = drive_log
    drive = read_drive(log, CanMatrix())
    blind = replace(drive, eps_angle_rad=np.zeros(len(drive)))  # a column angle that never moves, or none
    result = identify(blind, SEDAN, 0.01)
    truth = scenario.eps.dead_time_steps + round(scenario.eps.tau_s / 0.01)
    assert result.actuator is None and result.yaw is not None and result.problems == ()
    assert abs(result.actuator_latency_steps - truth) <= 2  # the car's dynamics count in it
    assert any("does not follow the commands" in n for n in result.notes)
    assert result.steady is None  # the steady fit reads that angle: not used


def test_an_eps_slower_than_the_controller_compensates_is_written_at_the_bound():
    from hil.control.delay_fit import DelayEstimate
    from hil.tools.identify import Identified, toml_snippet

    slow = DelayEstimate(19, 19, 19, 1.0, 0.0, 0.99, 0.01, 5000.0, 5)
    result = Identified(60.0, 60.0, 20.0, slow, 0.1, slow, 0.1, slow, 1.0, 0.01, 0.0, None, (), (), 0.01)
    assert result.actuator_latency_steps == 29
    text = toml_snippet(result, SEDAN)
    assert "actuator_latency_steps = 20  # measured 29" in text
    assert "steer_offset_rad = 0.000000" in text  # the yaw fit's (no steady fit)
    import tomllib

    assert config_from_dict(tomllib.loads(text)).estimator.actuator_latency_steps == 20
    far = toml_snippet(replace(result, offset_rad=0.02), SEDAN)
    assert "steer_offset_rad = 0.008726  # measured 0.020000: beyond what is compensated" in far
    assert config_from_dict(tomllib.loads(far)).estimator.steer_offset_rad == pytest.approx(math.radians(0.5), abs=1e-5)


def test_the_imus_bias_is_its_turn_against_the_cameras_heading():
    """Made by hand: a car weaving on a road that bends, the camera 12
    periods late, the IMU 0.012 rad/s off (under the drift check's
    threshold, and as an offset 0.002 rad at 20 m/s: an adversarial review)."""
    from hil.tools.identify import Drive, imu_bias

    n, late, dt, v = 6000, 12, 0.01, 20.0
    t = np.arange(n + late) * dt
    curvature = 0.002 * np.sin(0.1 * t)
    relative = 0.05 * np.sin(1.3 * t)  # the car's yaw rate relative to the road
    heading = -np.concatenate([[0.0], np.cumsum(0.5 * (relative[1:] + relative[:-1]) * dt)])
    yaw = relative + v * curvature + 0.012
    k = np.arange(n) + late  # row k: the IMU now, the camera of `late` periods ago
    nothing = np.zeros(n)
    drive = Drive(t[k], nothing, nothing > 0, nothing, yaw[k], np.full(n, v), heading[k - late], curvature[k - late])
    assert imu_bias(drive, dt, late) == pytest.approx(0.012, abs=2e-6)


def test_a_biased_imu_with_the_wheels_straight_gives_no_steering_offset(tmp_path):
    scenario = replace(BUILTIN["identification"], imu=replace(BUILTIN["identification"].imu, yaw_rate_bias_rps=0.012))
    log = tmp_path / "drive.log"
    run_pair(scenario, "identify-bias", log_path=log, keep_series=False, config=ControllerConfig())
    result = identify(read_drive(log, CanMatrix()), SEDAN, 0.01)
    assert result.imu_bias_rps == pytest.approx(0.012, abs=2e-4)
    assert abs(result.steady.offset_rad) < 1e-4 and abs(result.offset_rad) < 2e-4  # was 0.00203 with the bias in it
