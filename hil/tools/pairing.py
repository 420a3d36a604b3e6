"""Plant and controller paired: the one place that runs both, for the demo,
the benchmark's stream, the tests and campaigns. Neither program imports the
other; this module imports both.

In one process they run lock-step (or real time) on python-can's in-process
``virtual`` bus; as two processes (``hil run`` and ``plant run``) on SocketCAN.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import threading
from dataclasses import replace
from pathlib import Path

from hil.config.settings import ControllerConfig, SecocConfig, dump_config
from hil.control.adaptation import AdaptationConfig
from hil.control.estimator import MAX_STEER_OFFSET_RAD, EstimatorConfig
from hil.control.vehicle import PRESETS
from hil.errors import UserError
from hil.runtime.service import Service
from hil.supervisor.controller import Controller, warm_up
from hil.wire.bus import open_bus
from hil.wire.matrix import PROTECTED, SECOC_DBC, CanMatrix
from hil.wire.secoc import for_node, init_freshness, load_keys, write_new_keys
from plant.canlog import open_log
from plant.emulator import Emulator
from plant.node import PlantNode
from plant.report import TOLERANCE_RAD as LIMIT_TOLERANCE_RAD


def controller_config_for(scenario) -> ControllerConfig:
    """The controller's configuration for a scenario, told the plant's truth:
    its vehicle (scaled as the scenario scales it), look-ahead, latencies
    (camera delay; EPS dead time plus its lag, rounded to periods) and
    steering offset, and so no
    online estimation (nothing to learn: the reference stays what it was).
    The easy case: no deployment knows these (``told = "nothing"`` in a
    campaign)."""
    dt_s = ControllerConfig().timing.period_ms / 1e3
    estimator = EstimatorConfig(
        camera_latency_steps=scenario.camera.latency_steps,
        actuator_latency_steps=scenario.eps.dead_time_steps + int(round(scenario.eps.tau_s / dt_s)),
        # (a plant's offset beyond what the controller compensates, told as far as it goes)
        steer_offset_rad=min(max(scenario.eps.angle_offset_rad, -MAX_STEER_OFFSET_RAD), MAX_STEER_OFFSET_RAD),
    )
    return replace(
        ControllerConfig(),
        vehicle=scenario.vehicle_scale.apply(PRESETS[scenario.vehicle]),
        lookahead_m=scenario.lookahead_m,
        estimator=estimator,
        adaptation=AdaptationConfig(enabled=False),
    )


def run_pair(
    scenario,
    channel: str,
    *,
    lockstep: bool = True,
    keep_series: bool = True,
    log_path: Path | None = None,
    config: ControllerConfig | None = None,
    stop: threading.Event | None = None,
) -> tuple[dict, Emulator, Service]:
    """Plant in this thread, controller in another, each on its own virtual bus
    of ``channel``; returns the plant's summary, the emulator and the service.

    The controller runs ``config`` (default: :func:`controller_config_for`
    the scenario: told the plant's truth, the easy case); an authenticated one with throw-away keys, as every
    simulation (a configuration's own keys, with counters started again for
    a simulated plant, would make frames a replay could use). Setting
    ``stop`` ends the run within a bus poll, with the summary of the steps done.
    """
    if config is None:
        config = controller_config_for(scenario)
    if config.secoc.key_file is None:
        return _run_pair(scenario, channel, lockstep, keep_series, log_path, config, stop)
    with tempfile.TemporaryDirectory(prefix="hil-pair-keys-") as keys_dir:
        config = with_throwaway_keys(config, Path(keys_dir))
        return _run_pair(scenario, channel, lockstep, keep_series, log_path, config, stop)


def _run_pair(scenario, channel, lockstep, keep_series, log_path, config, stop):
    controller = Controller(config)
    warm_up(controller)
    ctrl_bus = open_bus({"interface": "virtual", "channel": channel})
    plant_bus = open_bus({"interface": "virtual", "channel": channel})
    stop_controller = threading.Event()
    service = Service(controller, ctrl_bus, lockstep=lockstep)
    thread = threading.Thread(target=service.run, args=(stop_controller,), name="controller", daemon=True)
    thread.start()
    logger = open_log(log_path, channel) if log_path is not None else None
    emulator = Emulator(scenario, controller.matrix, keep_series=keep_series, secoc=plant_secoc_for(config))
    # Commands are counted against the limits the controller was configured
    # with, the angle limit at the car's speed.
    mpc, vehicle = config.mpc, config.vehicle
    emulator.record.watch_limits(
        lambda speed_mps: mpc.angle_limit_at(vehicle, speed_mps), mpc.du_max_rad, LIMIT_TOLERANCE_RAD
    )
    try:
        summary = PlantNode(emulator, plant_bus, lockstep=lockstep, logger=logger).run(stop)
    finally:
        stop_controller.set()
        thread.join(timeout=5)
        if logger is not None:
            logger.stop()
        ctrl_bus.shutdown()
        plant_bus.shutdown()
        for layer in (controller.secoc, emulator.secoc):
            if layer is not None:
                layer.close()  # the freshness files' locks: another run may take them
    return summary, emulator, service


def simulation_config(config: ControllerConfig) -> ControllerConfig:
    """``config`` for a controller that steers a simulated plant: it keeps no
    online estimates (what it learns of the emulator must never reach the
    car whose configuration this is, nor the car's estimates the emulator)."""
    if config.adaptation.state_file is None:
        return config
    return replace(config, adaptation=replace(config.adaptation, state_file=None))


def plant_freshness_file(config: ControllerConfig) -> Path | None:
    """Where a plant paired with ``config``'s controller keeps its freshness
    values: next to the controller's (each sender needs its own file)."""
    path = config.secoc.freshness_file
    return None if path is None else path.with_name(path.name + ".plant")


def plant_secoc_for(config: ControllerConfig):
    """The plant's SecOC layer for a controller of ``config``: the same keys, its own freshness file."""
    matrix = CanMatrix(config.dbc)
    return for_node(
        matrix, config.secoc.key_file, plant_freshness_file(config), sends=PROTECTED[1:], receives=("EPS_CMD",)
    )


def with_throwaway_keys(config: ControllerConfig, directory: Path) -> ControllerConfig:
    """``config`` on the authenticated matrix with fresh random keys and
    freshness files (the controller's and its paired plant's) in ``directory``:
    a benchmark's or a test's, never a car's."""
    keys = directory / "throwaway_keys.toml"
    write_new_keys(keys, PROTECTED)
    config = replace(config, dbc=SECOC_DBC, secoc=SecocConfig(keys, directory / "controller.fv"))
    loaded = load_keys(keys, PROTECTED)
    init_freshness(config.secoc.freshness_file, loaded, PROTECTED[:1])
    init_freshness(plant_freshness_file(config), loaded, PROTECTED[1:])
    return config


def plant_secoc_options(config: ControllerConfig) -> list[str]:
    """``plant run`` options for the matrix and keys of ``config``'s controller."""
    options = ["--dbc", str(config.dbc)]
    if config.secoc.key_file is not None:
        options += ["--keys", str(config.secoc.key_file), "--freshness", str(plant_freshness_file(config))]
    return options


def run_in_process(
    scenario, out: Path | None, channel: str = "hil-demo", config: ControllerConfig | None = None
) -> tuple[dict, Path]:
    """The demo in one process, lock-step: summary and the path of its time series."""
    log_path = out / "demo.log" if out is not None else None
    summary, emulator, _ = run_pair(scenario, channel, log_path=log_path, config=config)
    series = (out or Path(tempfile.mkdtemp())) / "demo_series.csv"
    emulator.record.write_series(series)
    return summary, series


def run_two_processes(
    scenario: str, config: ControllerConfig, channel: str, out: Path | None, extra: list[str] = ()
) -> tuple[dict, Path]:
    """``hil run`` and ``plant run`` as child processes on SocketCAN, in lock-step."""
    work = out or Path(tempfile.mkdtemp())
    summary_path, series = work / "demo_summary.json", work / "demo_series.csv"
    config_path = work / "demo_controller.toml"
    config_path.write_text(dump_config(simulation_config(config)))
    bus = ["--interface", "socketcan", "--channel", channel]
    controller = subprocess.Popen(
        [sys.executable, "-m", "hil", "run", "--config", str(config_path), *bus, "--lockstep"]
    )
    try:
        plant = subprocess.run(
            [
                sys.executable, "-m", "plant", "run", "--scenario", scenario, *bus, "--lockstep",
                "--json", str(summary_path), "--series", str(series), "--log", str(work / "demo.log"),
                *plant_secoc_options(config), *extra,
            ],
            check=False,
        )  # fmt: skip
    finally:
        controller.terminate()
        try:
            controller.wait(timeout=30)  # its final inactive command and its log: milliseconds, more in a VM
        except subprocess.TimeoutExpired:
            controller.kill()
    if plant.returncode != 0:
        raise UserError(f"the plant exited with status {plant.returncode}")
    return json.loads(summary_path.read_text()), series
