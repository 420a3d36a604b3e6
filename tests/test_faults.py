"""Fault injection in lock-step (deterministic): every fault class at random
phases, a flood of random frames, and a controller killed and restarted."""

import math
import threading
import zlib
from dataclasses import replace

import numpy as np
import pytest

from hil.config.settings import ControllerConfig
from hil.control.vehicle import SEDAN
from hil.runtime.service import Service
from hil.supervisor.controller import Controller, warm_up
from hil.tools.pairing import controller_config_for, run_in_process
from hil.wire.bus import open_bus
from hil.wire.frames import ControllerState
from plant.emulator import Emulator
from plant.faults import Fault, parse_fault
from plant.node import PlantNode
from plant.report import TOLERANCE_RAD
from plant.scenario import load_scenario

PERIOD_S = 0.01
TWO_MISSED_PERIODS_S = 2 * PERIOD_S + 1e-9


def injections(kind, n=4, seed=0, duration=0.3, **options):
    """``n`` faults of one kind at random phases, far enough apart to recover in between."""
    rng = np.random.default_rng(seed)
    starts = 1.0 + 2.5 * np.arange(n) + rng.uniform(0.0, 1.0, n).round(2)
    return tuple(Fault(kind, float(s), duration, **options) for s in starts)


def run(faults, duration=None, channel="faults"):
    scenario = replace(load_scenario("lane_change"), faults=faults)
    if duration is not None:
        scenario = replace(scenario, duration_s=duration)
    return run_in_process(scenario, None, channel=channel)


def assert_commands_safe(summary):
    for report in summary["faults"]:
        assert report["limit_violations"] == []
        mpc = ControllerConfig().mpc  # the run's, on the lane change's sedan at 30 m/s
        assert report["max_abs_steer_rad"] <= mpc.angle_limit_at(SEDAN, 30.0) + TOLERANCE_RAD
        assert report["max_steer_step_rad"] <= mpc.du_max_rad + TOLERANCE_RAD
    assert summary["frames"]["lost_commands"] == 0  # neither side stopped answering


# (kind, options, detected within two missed periods of a 10 ms message)
DETECTED = [
    ("loss", {}),
    ("delay", {}),
    ("repeat", {}),
    ("reorder", {}),
    ("corrupt_crc", {}),
    ("counter_stuck", {}),
    ("counter_skip", {}),
    ("out_of_range", {}),
    ("nan", {}),
    ("loss", {"message": "IMU"}),
    ("corrupt_crc", {"message": "EPS_STATUS"}),
    ("out_of_range", {"message": "IMU"}),
    ("nan", {"message": "EPS_STATUS"}),
    ("eps_not_ready", {}),
    ("eps_fault", {}),
    ("driver_torque", {}),
]


@pytest.mark.parametrize(("kind", "options"), DETECTED, ids=[f"{k}-{o.get('message', '')}" for k, o in DETECTED])
def test_fault_is_detected_within_two_missed_periods_and_the_commands_stay_safe(kind, options):
    faults = injections(kind, seed=zlib.crc32(kind.encode()), **options)
    summary, _ = run(faults, duration=faults[-1].end_s + 2.0, channel=f"faults-{kind}-{options}")
    assert_commands_safe(summary)
    for report in summary["faults"]:
        assert report["controller_active_before"], report
        assert report["detected"], report
        assert report["detection_latency_s"] <= TWO_MISSED_PERIODS_S, report
        # The cycle that detects it already sends the safe command (hold, then ramp out).
        assert report["safe_command_latency_s"] == report["detection_latency_s"], report
        # Back to ACTIVE once the fault is gone, and only through READY.
        assert report["back_to_active_s"] is not None and report["back_through_ready"], report


@pytest.mark.parametrize(
    ("kind", "options"),
    [
        ("loss", {"rate": 0.3}),
        ("counter_skip", {"value": 2}),
        ("sensor_stuck", {}),
        ("sensor_stuck", {"message": "IMU"}),
    ],
)
def test_faults_that_may_pass_unnoticed_never_make_a_command_unsafe(kind, options):
    # Random 30 % loss and a counter step of 2 are within the tolerance (two lost
    # frames); a stuck sensor is only caught once the car turns. Whatever is
    # detected, no command may break a limit.
    faults = injections(kind, seed=7, duration=0.5, **options)
    summary, _ = run(faults, duration=faults[-1].end_s + 2.0, channel=f"quiet-{kind}-{options}")
    assert_commands_safe(summary)


def test_a_stuck_camera_during_a_lane_change_is_caught():
    summary, _ = run((Fault("sensor_stuck", 12.0, 0.5),), duration=14.0, channel="stuck-camera")
    report = summary["faults"][0]
    assert report["detected"] and report["detection_latency_s"] <= 0.2
    assert_commands_safe(summary)


def commands_of(series):
    data = np.genfromtxt(series, delimiter=",", names=True)
    return data["steer_request_rad"], data["request_active"]


def test_a_million_random_frames_change_nothing():
    # 2000 random frames per period for 500 periods: random IDs, lengths and
    # payloads, half of them on our own IDs with wrong CRCs.
    flood = (Fault("flood", 1.0, 5.0, value=2000),)
    quiet, quiet_series = run((), duration=6.0, channel="flood-quiet")
    loud, loud_series = run(flood, duration=6.0, channel="flood-loud")
    assert loud["frames"]["sent"] - quiet["frames"]["sent"] >= 900_000
    a, b = commands_of(quiet_series), commands_of(loud_series)
    np.testing.assert_array_equal(a[0], b[0])  # the very same steering commands
    np.testing.assert_array_equal(a[1], b[1])
    assert loud["faults"][0]["detected"] is False


def test_commands_are_never_nan_under_every_fault_at_once():
    faults = tuple(parse_fault(s) for s in ("nan@2+0.2", "corrupt_crc@2.1+0.2:message=IMU", "eps_fault@2.2+0.1"))
    summary, series = run(faults, duration=4.0, channel="all-at-once")
    angles, _ = commands_of(series)
    assert np.all(np.isfinite(angles))
    assert_commands_safe(summary)


def test_killed_controller_the_eps_times_out_and_a_restarted_one_returns_through_ready():
    scenario = replace(load_scenario("lane_change"), duration_s=6.0)
    config = controller_config_for(scenario)
    emulator = Emulator(scenario, Controller(config).matrix)
    plant_bus = open_bus({"interface": "virtual", "channel": "kill"})
    node = PlantNode(emulator, plant_bus, lockstep=True, command_timeout_s=0.05)

    def start_controller():
        controller = Controller(config)
        warm_up(controller)
        bus = open_bus({"interface": "virtual", "channel": "kill"})
        service = Service(controller, bus, lockstep=True)
        stop = threading.Event()
        thread = threading.Thread(target=service.run, args=(stop,), daemon=True)
        thread.start()
        return service, stop, thread, bus

    first = start_controller()
    plant_thread = threading.Thread(target=node.run, daemon=True)
    plant_thread.start()
    # Let it run to 2 s, then kill it: from now on it sends nothing, not even a last frame.
    while emulator.k < 200:
        threading.Event().wait(0.01)
    service, stop, thread, bus = first
    service._send = lambda frame: None
    stop.set()
    thread.join(timeout=10)
    killed_at = emulator.k
    while emulator.k < killed_at + 50:  # half a second without a controller
        threading.Event().wait(0.01)
    restarted_at = emulator.k
    second = start_controller()
    plant_thread.join(timeout=120)
    second[1].set()
    second[2].join(timeout=10)
    for b in (bus, second[3], plant_bus):
        b.shutdown()

    rows = np.array(emulator.record.rows)
    eps_state, steer = rows[:, 11], rows[:, 10]
    dead = slice(killed_at + 5, restarted_at)
    # The EPS's watchdog saw the silence: it stopped following and released the wheel.
    assert np.all(eps_state[dead] == 1)  # READY, not ACTIVE
    assert np.all(steer[killed_at + 5 : restarted_at] == 0.0)
    # The restarted controller: INIT, then READY for its ready cycles, then ACTIVE.
    states = [emulator.record.status_log[k][0] for k in sorted(emulator.record.status_log) if k >= restarted_at]
    first_active = states.index(ControllerState.ACTIVE)
    assert ControllerState.READY in states[:first_active]
    assert states[:first_active].count(ControllerState.READY) >= config.timing.ready_cycles
    assert math.isfinite(steer[-1]) and emulator.record.command_log[emulator.k - 1].active
