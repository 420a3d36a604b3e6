"""What the controller sends is what tests/golden/behaviour.json recorded, cycle
for cycle (see tests/golden/behaviour.py for what it holds and how to record
it anew after a deliberate change of behaviour)."""

import json

import pytest
from golden.behaviour import GOLDEN, RUNS, record_paper, record_run

RECORDED = json.loads(GOLDEN.read_text())


def _first_difference(a, b):
    return next((i for i, (x, y) in enumerate(zip(a, b)) if x != y), min(len(a), len(b)))


@pytest.mark.parametrize(("name", "scenario", "duration", "faults"), RUNS, ids=[r[0] for r in RUNS])
def test_the_commands_of_a_lockstep_run_are_as_recorded(name, scenario, duration, faults):
    now, then = record_run(name, scenario, duration, faults), RECORDED["runs"][name]
    # A microradian either way: the resolution of EPS_CMD, where another CPU's
    # rounding could tip a value over; the states and reasons must be exact.
    assert len(now["commands_urad"]) == len(then["commands_urad"])
    worst = max((abs(a - b) for a, b in zip(now["commands_urad"], then["commands_urad"])), default=0)
    assert worst <= 1, f"commands differ by {worst} urad"
    for key in ("active", "status"):
        i = _first_difference(now[key], then[key])
        assert now[key] == then[key], f"{key} differs from step {i} on: {now[key][i : i + 3]} != {then[key][i : i + 3]}"
    assert now["faults"] == then["faults"]
    for key in ("rms_eyL_error_m", "max_eyL_error_m"):
        assert now[key] == pytest.approx(then[key], rel=1e-6), key


def test_the_papers_figures_are_as_recorded():
    now = record_paper()
    assert now.keys() == RECORDED["paper"].keys()
    for case, figures in now.items():
        for key, value in figures.items():
            then = RECORDED["paper"][case][key]
            if isinstance(value, float):
                assert value == pytest.approx(then, rel=1e-9, abs=1e-12), (case, key)
            else:  # the saturation intervals (to 0.01 s) and counts
                assert value == then, (case, key)
