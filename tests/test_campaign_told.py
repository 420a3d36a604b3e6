"""What a campaign's controller knows of the plant (``told``): the truth (the
reference, the easy case, as every campaign before it), nothing (the
defaults, online estimation off), the defaults as they are (online), or what
hil identify finds on the same car's identification drive."""

import tomllib
from pathlib import Path

import pytest

from hil.campaign.run import run_one
from hil.campaign.spec import campaign_from_dict, load_campaign
from hil.config.settings import ControllerConfig, config_from_dict
from hil.tables import ConfigError

LATE = {
    "base": "lane_change",
    "duration_s": 12,
    "requests": [{"t_s": 3, "target_m": 3.5, "duration_s": 4}],
    "camera": {"latency_steps": 12},
    "eps": {"dead_time_steps": 4, "tau_s": 0.03},
    "vehicle_scale": {"cf": 1.2, "cr": 0.8},
}


def configs(told):
    c = campaign_from_dict({"scenario": LATE, "axes": {"told": told}})
    return [(r.told, config_from_dict(tomllib.loads(r.controller))) for r in c.runs()], c


def test_told_the_truth_the_controller_has_the_plants_car_and_latencies_and_learns_nothing():
    [(told, config)], _ = configs(["truth"])
    assert told == "truth"
    assert (config.estimator.camera_latency_steps, config.estimator.actuator_latency_steps) == (12, 7)
    assert config.vehicle.cf_n_per_rad == pytest.approx(1.2 * 80000.0)  # the sedan, scaled as the plant's
    assert not config.adaptation.enabled


def test_told_nothing_the_controller_has_the_defaults_with_or_without_online_estimation():
    runs, _ = configs(["nothing", "online", "identified"])
    default = ControllerConfig()
    for told, config in runs:
        assert config.estimator == default.estimator and config.vehicle == default.vehicle
        assert config.adaptation.enabled == (told == "online")


def test_each_told_is_its_own_run_and_told_truth_is_a_campaign_without_told():
    runs, c = configs(["truth", "nothing", "online", "identified"])
    assert len({r.key for r in c.runs()}) == 4
    plain = campaign_from_dict({"scenario": LATE})  # no told: the truth, as every campaign before told existed
    assert plain.runs()[0].key == c.runs()[0].key


@pytest.mark.parametrize(
    ("doc", "words"),
    [
        ({"told": "everything"}, "told must be one of truth, nothing, online, identified"),
        ({"axes": {"told": ["truth", "most"]}}, "axes.told: each value must be one of"),
        ({"derived": {"told": "1"}}, "derived.told"),
    ],
)
def test_a_bad_told_is_an_error_naming_it(doc, words):
    with pytest.raises(ConfigError, match=words):
        campaign_from_dict(doc)


def test_an_identified_run_drives_the_identification_first_and_steers_with_what_it_found():
    c = campaign_from_dict({"scenario": LATE, "told": "identified", "time_limit_s": 300})
    result = run_one(c.runs()[0])
    assert result["status"] == "ok", result["error"]
    figures = result["figures"]
    assert figures["identified_camera_steps"] == 12
    assert abs(figures["identified_actuator_steps"] - 7) <= 1
    assert figures["identified_yaw_gain"] > 0 and figures["max_eyL_error_m"] < 1.0
    # the wheels' offset, as the snippet writes it: none here (the IMU's bias, 0, gives none either)
    offset = figures["identified_offset_rad"]
    assert abs(offset) < 0.001 and figures["learnt_offset_rad"] == offset  # compensated as configured


def test_an_identified_run_is_told_the_wheels_offset_it_found():
    scenario = {**LATE, "eps": {**LATE["eps"], "angle_offset_rad": 0.006}}
    result = run_one(campaign_from_dict({"scenario": scenario, "told": "identified", "time_limit_s": 300}).runs()[0])
    assert result["status"] == "ok", result["error"]
    assert result["figures"]["identified_offset_rad"] == pytest.approx(0.006, abs=0.001)


#: campaigns/robust.toml's base: the BMW loaded, a wheel 0.5 deg off, the IMU's largest bias.
ROBUST = {
    "base": "lane_change",
    "vehicle": "bmw_320i",
    "duration_s": 8,
    "requests": [],
    "eps": {"rate_limit_rps": 0.5, "angle_offset_rad": 0.0087},
    "camera": {"lat_offset_noise_m": 0.005, "heading_noise_rad": 0.0005},
    "imu": {"yaw_rate_noise_rps": 0.001, "yaw_rate_bias_rps": 0.005, "lat_accel_noise_mps2": 0.05},
}


def tightest_bend(v: float, tyres: float, **plant) -> dict:
    """ROBUST in the envelope's tightest bend at ``v``, 3 s into the drive, on tyres scaled by ``tyres``."""
    road = [{"length_m": 3 * v, "curvature_1pm": 0.0}, {"length_m": 8 * v, "curvature_1pm": min(3.0 / v**2, 0.05)}]
    scale = {"mass": 1.2, "inertia": 1.2, "cf": tyres, "cr": tyres}
    return {**ROBUST, "speed": [{"t_s": 0.0, "speed_mps": v}], "road": road, "vehicle_scale": scale, **plant}


@pytest.mark.parametrize(
    ("v", "tyres", "camera_steps", "eps"),
    [
        # the model's yaw rate 0.025 rad/s off (the gate was 0.02), and |a_y - Vx r| 3.7 m/s^2 (3 was tolerated)
        (35, 0.7, 0, {"dead_time_steps": 10}),
        # the model's e_yL 0.06 m off (the gate was 0.05): the camera was blamed, four times, and the car lost
        (15, 1.3, 15, {}),
    ],
)
def test_on_a_car_it_was_not_told_about_no_sound_sensor_is_blamed_and_it_never_lets_go(v, tyres, camera_steps, eps):
    scenario = tightest_bend(v, tyres, camera={**ROBUST["camera"], "latency_steps": camera_steps})
    scenario["eps"] = {**ROBUST["eps"], **eps}
    c = campaign_from_dict({"scenario": scenario, "told": "online", "time_limit_s": 300})
    result = run_one(c.runs()[0])
    assert result["status"] == "ok", result["error"]
    figures = result["figures"]
    assert figures["dropouts"] == 0 and figures["active_fraction"] > 0.9
    assert not figures["diverged"] and figures["max_eyL_error_m"] < 1.0
    # What the thresholds leave room for on this car (campaigns/gates.toml measures the set).
    assert 0.0 < figures["peak_innovation_yaw_rps"] < 0.04 and 0.0 < figures["peak_innovation_eyl_m"] < 0.1


def test_the_gates_campaign_drives_the_robust_campaigns_cars_and_manoeuvres():
    # campaigns/gates.toml measures what robust.toml's runs show the checks: the two must not drift apart.
    root = Path(__file__).resolve().parents[1] / "campaigns"
    robust, gates = (tomllib.loads((root / f"{n}.toml").read_text()) for n in ("robust", "gates"))
    assert gates["scenario"] == robust["scenario"] and gates["derived"] == robust["derived"]
    assert gates["axes"] == {k: v for k, v in robust["axes"].items() if k != "told"} and gates["told"] == "online"


def test_the_imu_bias_campaign_drives_the_gates_campaigns_cars_with_only_the_imu_biased():
    root = Path(__file__).resolve().parents[1] / "campaigns"
    gates, bias = (tomllib.loads((root / f"{n}.toml").read_text()) for n in ("gates", "imu_bias"))
    assert bias["derived"] == gates["derived"]
    assert {**bias["scenario"], "imu": gates["scenario"]["imu"]} == gates["scenario"]
    assert {k: v for k, v in bias["scenario"]["imu"].items() if k != "yaw_rate_bias_rps"} == {
        k: v for k, v in gates["scenario"]["imu"].items() if k != "yaw_rate_bias_rps"
    }


def test_a_biased_imu_is_found_and_teaches_the_model_no_understeer():
    """campaigns/imu_bias.toml's run where, before the drift check, the bias
    was learnt as understeer (the model's gradient went from 0.0018 to 0):
    the tightest bend at 15 m/s, an IMU 0.02 rad/s off, tyres x0.7."""
    c = load_campaign(Path(__file__).resolve().parents[1] / "campaigns" / "imu_bias.toml")
    want = {
        "v": 15,
        "bend": 1.0,
        "scenario.camera.latency_steps": 0,
        "tyres": 0.7,
        "scenario.imu.yaw_rate_bias_rps": 0.02,
    }
    [run] = [r for r in c.runs() if all(r.axes[k] == v for k, v in want.items())]
    result = run_one(run)
    assert result["status"] == "ok", result["error"]
    figures = result["figures"]
    assert figures["peak_heading_drift_share"] > 1.0  # found
    assert figures["dropouts"] == 0 and not figures["diverged"]  # and steered through
    assert figures["learnt_understeer"] == pytest.approx(ControllerConfig().vehicle.understeer_gradient_rad_per_mps2)
