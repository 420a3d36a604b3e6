"""Every safety-relevant configuration key has a bound, checked at load time:
one case per key and side, plus the values that once switched safety off."""

import dataclasses
import math

import pytest

from hil.config.settings import REALTIME_BOUNDS, TIMING_BOUNDS, ConfigError, TimingConfig, config_from_dict
from hil.control.adaptation import ADAPTATION_BOUNDS
from hil.control.estimator import ESTIMATOR_BOUNDS, EstimatorConfig
from hil.control.mpc import MPC_BOUNDS
from hil.control.presets import PAPER_CASES
from hil.control.qp import SOLVER_BOUNDS, SolverSettings
from hil.control.vehicle import SEDAN, VEHICLE_BOUNDS
from hil.inputs.validity import VALIDITY_BOUNDS, ValidityConfig

# (TOML table, its bounds, the defaults that give tuple keys their length)
TABLES = [
    ("timing", TIMING_BOUNDS, TimingConfig()),
    ("validity", VALIDITY_BOUNDS, ValidityConfig()),
    ("estimator", ESTIMATOR_BOUNDS, EstimatorConfig()),
    ("mpc", {k: b for k, b in MPC_BOUNDS.items() if k != "dt_s"}, PAPER_CASES["A"]),  # dt_s is timing.period_ms
    ("mpc.solver", SOLVER_BOUNDS, SolverSettings()),
    ("vehicle", VEHICLE_BOUNDS, SEDAN),
    ("realtime", REALTIME_BOUNDS, None),
    ("adaptation", ADAPTATION_BOUNDS, None),
]


def _document(table: str, key: str, value) -> dict:
    doc: dict = {}
    node = doc
    for part in table.split("."):
        node = node.setdefault(part, {})
    node[key] = value
    return doc


TABLES_BY_NAME = {t: b for t, b, _ in TABLES}


def _beyond(bound, side: int):
    step = 1 if bound.integer else max(abs(bound.hi if side > 0 else bound.lo) * 1e-3, 1e-9)
    return bound.hi + step if side > 0 else bound.lo - step


CASES = [
    pytest.param(table, key, side, id=f"{table}.{key}-{'above' if side > 0 else 'below'}")
    for table, bounds, _ in TABLES
    for key in bounds
    for side in (-1, 1)
    if side < 0 or math.isfinite(bounds[key].hi)  # nothing is above an unbounded side
]


@pytest.mark.parametrize(("table", "key", "side"), CASES)
def test_a_value_beyond_its_bound_is_refused_naming_the_key(table, key, side):
    bounds, defaults = next((b, d) for t, b, d in TABLES if t == table)
    bound = bounds[key]
    value = _beyond(bound, side)
    default = getattr(defaults, key) if defaults is not None and hasattr(defaults, key) else None
    if isinstance(default, tuple) or key == "cpus":
        value = [value, *(default[1:] if default else ())]
    with pytest.raises(ConfigError, match=rf"{table}\.{key} must be"):
        config_from_dict(_document(table, key, value))


@pytest.mark.parametrize(("table", "key"), [(t, k) for t, b, _ in TABLES for k, v in b.items() if not v.integer])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_value_is_refused_naming_the_key(table, key, bad):
    if table == "mpc" and key == "dt_s":
        pytest.skip("not a key of the file")
    if bad == math.inf and math.isinf(TABLES_BY_NAME[table][key].hi):
        pytest.skip("inf is this key's 'no limit'")
    bounds, defaults = next((b, d) for t, b, d in TABLES if t == table)
    default = getattr(defaults, key, None)
    value = [bad, *default[1:]] if isinstance(default, tuple) else bad
    with pytest.raises(ConfigError, match=rf"{key}"):
        config_from_dict(_document(table, key, value))


def test_every_bounded_key_is_a_field_of_its_table():
    # A bound on a name the dataclass does not have would check nothing.
    for table, bounds, defaults in TABLES:
        if defaults is None:
            continue
        names = {f.name for f in dataclasses.fields(defaults)}
        assert set(bounds) <= names, table


@pytest.mark.parametrize(
    ("doc", "match"),
    [
        # The values the adversarial test used to switch safety off.
        ({"timing": {"hold_cycles": 1e9}}, "timing.hold_cycles must be an integer"),
        ({"timing": {"hold_cycles": 1000000000}}, r"timing.hold_cycles must be in 0..50"),
        ({"validity": {"timeout_cycles": 1e6}}, r"validity.timeout_cycles must be in 1.5..5"),
        ({"timing": {"speed_step_mps": 100.0}}, r"timing.speed_step_mps must be in"),
        ({"timing": {"speed_step_mps": 2.0}}, r"at most a fifth of timing.speed_min_mps"),
        ({"timing": {"speed_step_mps": math.inf}}, r"timing.speed_step_mps must be in"),
        ({"timing": {"camera_late_ms": 1e6}}, r"timing.camera_late_ms must be"),
        ({"mpc": {"u_max_rad": 0.6}}, r"mpc.u_max_rad must be in"),
        ({"mpc": {"preset": "A", "rate_max_rps": 5.0}}, r"mpc.rate_max_rps allows 0.05 rad per period, more than"),
        ({"mpc": {"du_max_rad": 0.0007}}, r"mpc.du_max_rad is now mpc.rate_max_rps"),
        ({"mpc": {"np1": 1000}}, r"at most 40 points"),
        ({"mpc": {"np2": 40, "nn": 20}}, r"at most 40 points, the QP's variables, and 500 steps"),
        ({"mpc": {"y_max": [20.0, 0.3, 0.3]}}, r"mpc.y_max: the e_yL limit must be within \+-10"),
        ({"vehicle": {"cf_n_per_rad": 1e300}}, r"vehicle.cf_n_per_rad must be in"),
        ({"vehicle": {"mass_kg": 1e-300}}, r"vehicle.mass_kg must be in"),
        ({"estimator": {"process_std": [1e300, 1, 1, 1]}}, r"estimator.process_std must be in"),
        ({"realtime": {"cpus": [1.5]}}, r"realtime.cpus must be a list of integers"),
        ({"validity": {"max_delta_counter": 15}}, r"validity.max_delta_counter must be in 1..7"),
    ],
)
def test_values_that_switched_safety_off_are_refused(doc, match):
    with pytest.raises(ConfigError, match=match):
        config_from_dict(doc)


def test_the_defaults_are_inside_every_bound():
    config = config_from_dict({})
    for table, bounds, _ in TABLES:
        node = config
        for part in table.split("."):
            node = getattr(node, part)
        for key in bounds:
            values = getattr(node, key)
            for v in values if isinstance(values, tuple) else (values,):
                assert bounds[key].lo <= v <= bounds[key].hi, (table, key)
