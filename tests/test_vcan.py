"""Plant and controller as two processes on real SocketCAN (vcan0).

Run where the kernel has vcan (a Linux laptop, a gateway), or in the small VM
of tests/vcan/run.sh, which is how CI runs them (../shared/VCAN.md). They are
lock-step, so they do not depend on the speed of the machine (the VM is about
20 times slower than the host).
"""

import json
import os
import re
import subprocess
import sys
import time

import can
import pytest

from hil.wire.bus import host_has_vcan

pytestmark = pytest.mark.vcan
CHANNEL = "vcan0"


@pytest.fixture(scope="module")
def vcan0():
    if not host_has_vcan(CHANNEL):
        if os.environ.get("HIL_REQUIRE_VCAN") == "1":
            pytest.fail(f"{CHANNEL} is required here (HIL_REQUIRE_VCAN=1) but missing")
        pytest.skip(f"no {CHANNEL} on this host: run tests/vcan/run.sh")
    return CHANNEL


def start_controller(channel, *extra):
    return subprocess.Popen(
        [sys.executable, "-m", "hil", "run", "--interface", "socketcan", "--channel", channel, "--lockstep", *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def run_plant(channel, tmp_path, duration="4", *extra):
    summary = tmp_path / "summary.json"
    log = tmp_path / "run.log"
    proc = subprocess.run(
        [
            sys.executable, "-m", "plant", "run", "--interface", "socketcan", "--channel", channel, "--lockstep",
            "--duration", duration, "--json", str(summary), "--log", str(log), "--command-timeout", "30", *extra,
        ],
        capture_output=True, text=True, timeout=1800,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return json.loads(summary.read_text()), log


def stop(controller):
    controller.terminate()
    out, _ = controller.communicate(timeout=120)
    return controller.returncode, out


def test_kernel_filters_deliver_only_what_was_asked(vcan0):
    with (
        can.Bus(interface="socketcan", channel=vcan0, can_filters=[{"can_id": 0x120, "can_mask": 0x7FF}]) as rx,
        can.Bus(interface="socketcan", channel=vcan0) as tx,
    ):
        for frame_id in (0x100, 0x120, 0x130, 0x120):
            tx.send(can.Message(arbitration_id=frame_id, data=bytes(8), is_extended_id=False))
        got = []
        while (msg := rx.recv(timeout=1.0)) is not None:
            got.append(msg.arbitration_id)
    assert got == [0x120, 0x120]


def test_garbage_on_the_bus_does_not_disturb_the_loop(vcan0, tmp_path):
    controller = start_controller(vcan0)
    # At a low priority: in the VM's one vCPU a flooder on a par with the controller took the
    # CPU that the controller needed to empty its receive queue (a garbage frame costs it
    # ~20 times what it costs on the host), and the kernel dropped SIM_STEPs (4 lost commands,
    # host loaded): a test of an overloaded CPU, not of the loop. Niced, it sends what the
    # CPU leaves (at least 20 bad CRCs on our IDs reach the controller, asserted below).
    flood = subprocess.Popen(
        [sys.executable, "-c", FLOOD, vcan0],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: os.nice(10),
    )
    try:
        # Niced, its start-up (imports, in the VM) would outlast the run: the plant waits for it.
        assert flood.stdout.readline() == "flooding\n", flood.communicate(timeout=60)
        summary, _ = run_plant(vcan0, tmp_path, "3")
    finally:
        flood.terminate()
        flood.wait(timeout=60)
        rc, out = stop(controller)
    assert rc == 0, out
    assert summary["frames"]["lost_commands"] == 0
    assert summary["rms_eyL_error_m"] < 0.01
    dropped = re.search(r"frames dropped for a wrong CRC or length: (\d+)", out)
    assert dropped and int(dropped.group(1)) >= 20, out  # the flood reached the controller


# Random IDs, lengths and payloads, and our own IDs with bad CRCs (made sure of:
# a random CRC is right one time in 256, and in the VM's minutes of wall time a
# forged frame with a right CRC and a fitting counter once got through and moved
# the car, rms 0.12 m, with the host loaded): bursts of 10 frames every 10 ms
# (1000 frames/s, an eighth of a 500 kbit/s bus). In the VM
# Python runs about 20 times slower than on the host: at 2000 frames/s, with the
# host's cores busy as well, the kernel once dropped a SIM_STEP from the
# controller's full receive queue (one lost command). A flood beyond the bus's
# capacity is issue 6's (and needs arbitration vcan lacks); the host tests run
# the controller under 2000 random frames a period.
FLOOD = """
import random, sys, time, can
from hil.wire import e2e
from hil.wire.matrix import CanMatrix
ours = {e.frame_id: e.data_id for e in CanMatrix().by_name.values()}
bus = can.Bus(interface="socketcan", channel=sys.argv[1])
rng = random.Random(7)
started = False
while True:
    for _ in range(10):
        if rng.random() < 0.5:  # one of our IDs, 8 bytes, and never the right CRC by chance
            fid = rng.choice(sorted(ours))
            data = bytearray(rng.randrange(256) for _ in range(8))
            if e2e.crc_ok(data, ours[fid]):
                data[0] ^= 0x01
        else:
            fid = rng.randrange(0x800)
            if fid in ours:
                continue
            data = bytes(rng.randrange(256) for _ in range(rng.randrange(9)))
        try:
            bus.send(can.Message(arbitration_id=fid, data=bytes(data), is_extended_id=False))
        except can.CanError:
            pass
    if not started:
        print("flooding", flush=True)
        started = True
    time.sleep(0.01)
"""


def test_killed_controller_the_eps_times_out_and_a_restart_returns_through_ready(vcan0):
    import signal
    import threading
    from dataclasses import replace

    import numpy as np

    from hil.wire.codec import Codec
    from hil.wire.frames import ControllerState
    from hil.wire.matrix import CanMatrix
    from plant.emulator import Emulator
    from plant.node import PlantNode
    from plant.scenario import load_scenario

    scenario = replace(load_scenario("lane_change"), duration_s=4.0)
    emulator = Emulator(scenario, CanMatrix())
    with can.Bus(interface="socketcan", channel=vcan0) as bus:
        node = PlantNode(emulator, bus, lockstep=True, command_timeout_s=0.5, startup_timeout_s=600)
        plant = threading.Thread(target=node.run, daemon=True)
        controller = start_controller(vcan0)
        plant.start()
        while emulator.k < 150 and plant.is_alive():
            time.sleep(0.05)
        controller.send_signal(signal.SIGKILL)  # no last frame
        controller.wait(timeout=60)
        killed_at = emulator.k
        while emulator.k < killed_at + 20 and plant.is_alive():
            time.sleep(0.05)
        restarted_at = emulator.k
        controller = start_controller(vcan0)
        plant.join(timeout=1500)
        with can.Bus(interface="socketcan", channel=vcan0, can_filters=[{"can_id": 0x100, "can_mask": 0x7FF}]) as rx:
            rc, out = stop(controller)
            after_the_plant = []  # the answer to the last step may come first; the SIGTERM's frame is last
            while (msg := rx.recv(timeout=2.0)) is not None:
                after_the_plant.append(msg)
    assert not plant.is_alive()
    assert rc == 0 and "stopped after" in out, out
    assert after_the_plant, "no EPS_CMD after SIGTERM"
    last = after_the_plant[-1]
    assert Codec(CanMatrix()).decode(last.arbitration_id, bytes(last.data)).record.active is False
    rows = np.array(emulator.record.rows)
    assert np.all(rows[killed_at + 5 : restarted_at, 11] == 1)  # the EPS's watchdog: READY, not following
    assert np.all(rows[killed_at + 5 : restarted_at, 10] == 0.0)  # the wheel released, not frozen
    states = [emulator.record.status_log[k][0] for k in sorted(emulator.record.status_log) if k >= restarted_at]
    assert ControllerState.ACTIVE in states, out
    first_active = states.index(ControllerState.ACTIVE)
    assert states[:first_active].count(ControllerState.READY) >= 10


def test_hil_demo_runs_two_processes_on_vcan0(vcan0, tmp_path):
    scenario = tmp_path / "short.toml"
    # A gentle move (0.3 m over 3 s) that the steer limits allow without saturating.
    scenario.write_text("duration_s = 4.0\nrequests = [{t_s = 0.5, target_m = -0.3, duration_s = 3.0}]\n")
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "hil", "demo", "--scenario", str(scenario), "--channel", vcan0, "--out", str(out),
         "--json", str(tmp_path / "demo.json")],
        capture_output=True, text=True, timeout=1800,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert f"{vcan0} found: plant and controller run as two processes on SocketCAN" in proc.stdout
    summary = json.loads((tmp_path / "demo.json").read_text())
    assert summary["frames"]["commands"] == 400 and summary["frames"]["lost_commands"] == 0
    assert summary["controller"]["status_frames"] >= 399
    assert summary["max_eyL_error_m"] < 0.01  # 0.5 mm in process, the same loop
    assert (out / "demo.log").is_file() and (out / "demo_series.csv").is_file()
    assert {0x100, 0x120, 0x200} <= {f.arbitration_id for f in can.LogReader(str(out / "demo.log"))}
    assert "stopped after" in proc.stderr  # the controller's SIGTERM: a clean shutdown


def test_the_authenticated_loop_as_two_processes_resynchronises_after_a_controller_restart(vcan0, tmp_path):
    """dbc/hil_secoc.dbc over vcan0 (CAN FD frames): the controller killed in
    the middle of the run and started again takes its freshness from a new
    reservation; the plant's EPS refuses its first commands, asks, and follows
    again after READY; no command of the first process is taken after it."""
    import signal
    import threading
    from dataclasses import replace

    from hil.wire.frames import ControllerState
    from hil.wire.matrix import PROTECTED, SECOC_DBC, CanMatrix
    from hil.wire.secoc import for_node, init_freshness, load_keys, write_new_keys
    from plant.emulator import Emulator
    from plant.node import PlantNode
    from plant.scenario import load_scenario

    keys = tmp_path / "keys.toml"
    write_new_keys(keys, PROTECTED)
    for fv in ("c.fv", "plant.fv"):
        init_freshness(tmp_path / fv, load_keys(keys, ()), PROTECTED)
    config = tmp_path / "controller.toml"
    config.write_text(f'dbc = "{SECOC_DBC}"\n[secoc]\nkey_file = "{keys}"\nfreshness_file = "{tmp_path / "c.fv"}"\n')
    matrix = CanMatrix(SECOC_DBC)
    secoc = for_node(matrix, keys, tmp_path / "plant.fv", sends=PROTECTED[1:], receives=("EPS_CMD",))
    emulator = Emulator(replace(load_scenario("lane_change"), duration_s=4.0), matrix, secoc=secoc)
    with can.Bus(interface="socketcan", channel=vcan0, fd=True) as bus:
        node = PlantNode(emulator, bus, lockstep=True, command_timeout_s=0.5, startup_timeout_s=600)
        plant = threading.Thread(target=node.run, daemon=True)
        controller = start_controller(vcan0, "--config", str(config))
        plant.start()
        while emulator.k < 150 and plant.is_alive():
            time.sleep(0.05)
        first_rejected = secoc.receivers["EPS_CMD"].rejected
        controller.send_signal(signal.SIGKILL)
        controller.wait(timeout=60)
        killed_at = emulator.k
        while emulator.k < killed_at + 20 and plant.is_alive():
            time.sleep(0.05)
        restarted_at = emulator.k
        controller = start_controller(vcan0, "--config", str(config))
        plant.join(timeout=1500)
        rc, out = stop(controller)
    assert not plant.is_alive()
    assert first_rejected == 0 and secoc.receivers["EPS_CMD"].syncs >= 2, out
    states = [emulator.record.status_log[k][0] for k in sorted(emulator.record.status_log) if k >= restarted_at]
    assert ControllerState.ACTIVE in states, out
    assert states[: states.index(ControllerState.ACTIVE)].count(ControllerState.READY) >= 10
    assert emulator.eps.following
