import tomllib
from pathlib import Path

import pytest

from hil.config.settings import ConfigError, ControllerConfig, config_from_dict, load_config
from hil.control.prediction import Horizon
from hil.control.presets import PRESETS

DOCKER_CONFIG = Path(__file__).resolve().parents[1] / "docker" / "hil.toml"


def test_the_gateway_configuration_loads():
    config = load_config(DOCKER_CONFIG)
    assert config.bus == {"interface": "socketcan", "channel": "vcan0"}
    assert config.mpc == PRESETS["road"] == ControllerConfig().mpc
    assert str(config.dbc) == "/app/dbc/hil.dbc"


def test_empty_file_gives_the_defaults(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("")
    assert load_config(path) == ControllerConfig(dbc=ControllerConfig().dbc)


def test_preset_and_explicit_horizon():
    config = config_from_dict({"mpc": {"preset": "C", "np1": 6, "np2": 3, "nn": 2, "terminal": True}})
    assert config.mpc.horizon == Horizon(6, 3, 2)
    assert config.mpc.terminal and config.mpc.q_diag == (50.0, 13.0, 1.0)


def test_relative_dbc_path_is_relative_to_the_file(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('dbc = "matrix/x.dbc"')
    assert load_config(path).dbc == tmp_path / "matrix" / "x.dbc"


@pytest.mark.parametrize(
    ("doc", "match"),
    [
        ({"colour": 1}, "unknown key 'colour'"),
        ({"mpc": {"np9": 1}}, "unknown key 'mpc.np9'"),
        ({"mpc": {"solver": {"tolerance": 1}}}, "unknown key 'mpc.solver.tolerance'"),
        ({"vehicle": {"mass_kg": "heavy"}}, "vehicle.mass_kg must be a number"),
        ({"vehicle": {"mass_kg": -1.0}}, r"vehicle.mass_kg must be in 100..50000"),
        ({"mpc": {"preset": "Z"}}, "mpc.preset must be one of road, A, B, C, A_terminal"),
        ({"mpc": {"np1": 0}}, r"\[mpc\] horizon np1 must be >= 1"),
        ({"mpc": {"r": -5.0}}, r"mpc.r must be in 0.001..1e\+06"),
        ({"mpc": {"q_diag": [1, 2]}}, "mpc.q_diag must have 3 entries"),
        ({"validity": {"timeout_cycles": 0.1}}, r"validity.timeout_cycles must be in 1.5..5"),
        ({"estimator": {"camera_latency_steps": 50}}, "estimator.camera_latency_steps must be in 0..20"),
        ({"timing": {"camera_late_ms": 5.0}}, "camera_late_ms must be longer"),
        ({"timing": {"ready_cycles": 1.5}}, "timing.ready_cycles must be an integer"),
        ({"bus": {"channel": ["a"]}}, "bus.channel must be a string"),
        ({"bus": "vcan0"}, "bus must be a table"),
        ({"log_level": "loud"}, "log_level must be"),
        ({"lookahead_m": 80.0}, "lookahead_m must be in 0..50"),
    ],
)
def test_bad_values_are_errors_that_name_the_key(doc, match):
    with pytest.raises(ConfigError, match=match):
        config_from_dict(doc)


def test_file_errors_name_the_file(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[mpc]\nnp1 = 'x'\n")
    with pytest.raises(ConfigError, match=r"c.toml: mpc.np1 must be an integer"):
        load_config(path)
    path.write_text("this is = = not toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(path)
    with pytest.raises(ConfigError, match="no such file"):
        load_config(tmp_path / "missing.toml")


def test_every_key_of_the_example_is_known():
    # The example documents the tables; it must stay loadable key for key.
    doc = tomllib.loads(DOCKER_CONFIG.read_text())
    config_from_dict(doc)
