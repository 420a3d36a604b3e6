"""An hour of simulated driving in lock-step over the bus: nothing lost."""

from dataclasses import replace

import numpy as np
import pytest

from hil.tools.bench import bench_scenario
from hil.tools.pairing import run_pair

pytestmark = pytest.mark.long
HOUR_STEPS = int(__import__("os").environ.get("HIL_LONG_STEPS", 360_000))


def test_an_hour_in_lockstep_every_command_counter_reaches_the_plant():
    scenario = replace(bench_scenario(HOUR_STEPS), duration_s=HOUR_STEPS * 0.01)
    summary, emulator, service = run_pair(scenario, "hour", keep_series=False)
    counters = np.array(emulator.record.command_counters)
    assert summary["frames"]["lost_commands"] == 0
    assert len(counters) == HOUR_STEPS
    assert np.all(np.diff(counters) % 16 == 1)  # every counter value, in order, none twice
    assert service.stats.send_errors == 0
    assert summary["rms_eyL_error_m"] < 0.05  # and it kept driving the lane changes all along
