"""An hour of simulated driving in lock-step over the bus: nothing lost."""

import threading
from dataclasses import replace

import numpy as np
import pytest

from hil.bench import bench_scenario
from hil.bus import open_bus
from hil.cli.demo import controller_config_for
from hil.controller import Controller, warm_up
from hil.service import Service
from plant.emulator import Emulator
from plant.node import PlantNode

pytestmark = pytest.mark.long
HOUR_STEPS = int(__import__("os").environ.get("HIL_LONG_STEPS", 360_000))


def test_an_hour_in_lockstep_every_command_counter_reaches_the_plant():
    scenario = replace(bench_scenario(HOUR_STEPS), duration_s=HOUR_STEPS * 0.01)
    config = controller_config_for(scenario)
    controller = Controller(config)
    warm_up(controller)
    ctrl_bus = open_bus({"interface": "virtual", "channel": "hour"})
    plant_bus = open_bus({"interface": "virtual", "channel": "hour"})
    stop = threading.Event()
    service = Service(controller, ctrl_bus, lockstep=True)
    thread = threading.Thread(target=service.run, args=(stop,), daemon=True)
    thread.start()
    emulator = Emulator(scenario, controller.matrix, keep_series=False)
    try:
        summary = PlantNode(emulator, plant_bus, lockstep=True).run()
    finally:
        stop.set()
        thread.join(timeout=10)
        ctrl_bus.shutdown()
        plant_bus.shutdown()
    counters = np.array(emulator.command_counters)
    assert summary["frames"]["lost_commands"] == 0
    assert len(counters) == HOUR_STEPS
    assert np.all(np.diff(counters) % 16 == 1)  # every counter value, in order, none twice
    assert service.stats.send_errors == 0
    assert summary["rms_eyL_error_m"] < 0.05  # and it kept driving the lane changes all along
