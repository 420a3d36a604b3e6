"""Each configuration key is declared once (its dataclass field): the example
file and the file the demo writes follow from that declaration."""

import re
import tomllib
from dataclasses import replace
from pathlib import Path

import pytest

from hil.config.settings import (
    ControllerConfig,
    EstimatorConfig,
    RealtimeConfig,
    config_from_dict,
    config_keys,
    dump_config,
)
from hil.control.prediction import Horizon
from hil.control.presets import PAPER_CASES
from hil.control.vehicle import BMW_320I

EXAMPLE = Path(__file__).resolve().parents[1] / "docker" / "hil.toml"


def _example_keys() -> dict[str, set[str]]:
    """The keys of docker/hil.toml by table, those commented out (defaults shown) too."""
    keys: dict[str, set[str]] = {"": set()}
    table = ""
    for line in EXAMPLE.read_text().splitlines():
        header = re.match(r"^\[([\w.]+)\]", line)
        if header:
            table = header.group(1)
            keys.setdefault(table, set())
            continue
        key = re.match(r"^#?\s*(\w+)\s*=", line)
        if key:
            keys[table].add(key.group(1))
    keys.pop("bus", None)  # python-can's own keys
    return keys


def test_the_example_shows_every_key_and_no_other():
    assert _example_keys() == config_keys()


def test_the_example_with_every_default_uncommented_loads_to_the_defaults():
    text = re.sub(r"(?m)^#\s*(\w+\s*=)", r"\1", EXAMPLE.read_text())
    config = config_from_dict(tomllib.loads(text))
    default = ControllerConfig()
    assert config.mpc == default.mpc and config.vehicle == default.vehicle
    assert (config.validity, config.estimator, config.timing) == (default.validity, default.estimator, default.timing)


@pytest.mark.parametrize(
    "config",
    [
        ControllerConfig(),
        replace(ControllerConfig(), vehicle=BMW_320I, lookahead_m=8.0, estimator=EstimatorConfig(1, 6)),
        replace(ControllerConfig(), mpc=PAPER_CASES["C"], log_level="debug", bus={"interface": "socketcan"}),
        replace(ControllerConfig(), mpc=replace(PAPER_CASES["A_terminal"], horizon=Horizon(6, 3, 2), r=150.0)),
        replace(ControllerConfig(), realtime=RealtimeConfig(priority=50, cpus=(1,), lock_memory=True)),
    ],
    ids=["defaults", "vehicle-latencies", "case-c", "horizon-terminal", "realtime"],
)
def test_a_dumped_configuration_loads_to_the_same(config):
    assert config_from_dict(tomllib.loads(dump_config(config))) == config
