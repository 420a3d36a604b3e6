"""The authenticated loop closed: controller and plant on dbc/hil_secoc.dbc, a
wrong key, restarts of either side, and the attacks of plant/faults.py
against both matrices."""

from dataclasses import replace

import pytest

from hil.inputs.validity import input_code
from hil.supervisor.controller import Controller
from hil.tools.pairing import controller_config_for, plant_freshness_file, run_pair, with_throwaway_keys
from hil.wire.frames import ControllerState as S
from hil.wire.frames import EpsState
from hil.wire.matrix import PROTECTED, SECOC_DBC, CanMatrix
from hil.wire.receive import Reason
from hil.wire.secoc import for_node, init_freshness, load_keys, write_new_keys
from plant.emulator import Emulator
from plant.faults import parse_fault
from plant.scenario import load_scenario

NOT_AUTHENTIC_CAM = input_code("CAM_LANE", Reason.NOT_AUTHENTIC)


def write_keys(path, freshness=()):
    """New keys, and a freshness file under them for each of ``freshness``."""
    write_new_keys(path, PROTECTED)
    for fv in freshness:
        init_freshness(fv, load_keys(path, ()), PROTECTED)
    return path


def scenario(duration_s=16.0, faults=()):
    return replace(load_scenario("lane_change"), duration_s=duration_s, faults=tuple(parse_fault(f) for f in faults))


def secured(config, tmp_path):
    """``config`` on the authenticated matrix, keys and both freshness files in ``tmp_path``."""
    return with_throwaway_keys(config, tmp_path)


MATRIX = CanMatrix(SECOC_DBC)


def plant_secoc(config, keys=None, freshness=None):
    """The plant's layer: the controller's keys and the paired freshness file (or ``keys``, ``freshness``)."""
    return for_node(
        MATRIX,
        keys or config.secoc.key_file,
        freshness or plant_freshness_file(config),
        sends=PROTECTED[1:],
        receives=("EPS_CMD",),
    )


class Loop:
    """Controller and emulator exchanging frames directly, in lock-step (no bus)."""

    def __init__(self, config, sc, plant_layer):
        self.ctl = Controller(config)
        self.em = Emulator(sc, self.ctl.matrix, secoc=plant_layer)
        self.states, self.reasons = [], []
        self.commands = []  # every EPS_CMD sent, as a frame
        self._to_plant(self.ctl.outgoing())  # the first requests, as the service sends them at start

    def _to_controller(self, frames):
        for frame_id, data in frames:
            self.ctl.on_frame(frame_id, data, self.em.t_ns)
            self._to_plant(self.ctl.outgoing())

    def _to_plant(self, frames):
        for frame_id, data in frames:
            self.em.on_frame(frame_id, data)
            self._to_controller(self.em.outgoing())

    def step(self, extra=()):
        self._to_controller(self.em.frames(lockstep=False))
        self._to_controller(extra)
        result = self.ctl.tick(self.em.t_ns)
        self.commands.append(result.frame)
        self._to_plant([result.frame, self.ctl.status(100, False)])
        self._to_plant(self.ctl.outgoing())
        self.states.append(result.state)
        self.reasons.append(result.reason)
        self.em.advance()

    def run(self, n):
        for _ in range(n):
            self.step()


def test_authentication_changes_nothing_in_the_steering(tmp_path):
    sc = scenario(16.0)
    base = controller_config_for(sc)
    plain = Loop(base, sc, None)
    config = secured(base, tmp_path)
    auth = Loop(config, sc, plant_secoc(config))
    plain.run(1600)
    auth.run(1600)
    assert auth.states == plain.states and S.ACTIVE in auth.states
    angles = [c.angle_rad for c in auth.em.record.command_log.values()]
    assert angles == [c.angle_rad for c in plain.em.record.command_log.values()]
    assert auth.ctl.secoc.rejected == 0 and auth.em.secoc.receivers["EPS_CMD"].rejected == 0


def test_a_wrong_key_never_reaches_active_and_the_eps_never_follows(tmp_path):
    sc = scenario(3.0)
    config = secured(controller_config_for(sc), tmp_path)
    other = write_keys(tmp_path / "other.toml", [tmp_path / "other.fv"])
    loop = Loop(config, sc, plant_secoc(config, keys=other, freshness=tmp_path / "other.fv"))
    loop.run(300)
    assert S.ACTIVE not in loop.states and S.READY not in loop.states
    assert set(loop.reasons[5:]) == {NOT_AUTHENTIC_CAM}  # told apart from a loss (2) in CTRL_STATUS
    assert loop.em.eps.following is False and loop.em.eps.state is not EpsState.ACTIVE
    summary = loop.em.summary()
    assert summary["secoc"]["rejected_commands"] >= 290 and summary["secoc"]["syncs"] == 0


def test_a_restarted_controller_resynchronises_and_returns_through_ready(tmp_path):
    sc = scenario(12.0)
    config = secured(controller_config_for(sc), tmp_path)
    loop = Loop(config, sc, plant_secoc(config))
    loop.run(400)
    assert loop.states[-1] is S.ACTIVE and loop.em.eps.following
    old_commands = list(loop.commands[-200:])
    loop.ctl.secoc.close()
    loop.ctl = Controller(config)  # a new process: its freshness reserved anew, its inputs' unknown
    loop._to_plant(loop.ctl.outgoing())
    before = loop.em.secoc.receivers["EPS_CMD"].rejected
    loop.states.clear()
    loop.run(300)
    assert S.READY in loop.states and loop.states[-1] is S.ACTIVE
    assert loop.states.index(S.READY) < loop.states.index(S.ACTIVE)
    assert loop.em.eps.following
    # The old controller's commands, replayed to the plant: every one is refused.
    last = loop.em.last_command
    rejected = loop.em.secoc.receivers["EPS_CMD"].rejected
    for frame in old_commands:
        assert loop.em.on_frame(*frame) is None
    assert loop.em.secoc.receivers["EPS_CMD"].rejected == rejected + len(old_commands)
    assert loop.em.last_command == last and rejected >= before


def test_a_restarted_plant_resynchronises_and_its_recorded_frames_stay_refused(tmp_path):
    sc = scenario(12.0)
    config = secured(controller_config_for(sc), tmp_path)
    loop = Loop(config, sc, plant_secoc(config))
    recorded = []
    for _ in range(400):
        frames = loop.em.frames(lockstep=False)
        recorded += frames
        loop._to_controller(frames)
        result = loop.ctl.tick(loop.em.t_ns)
        loop._to_plant([result.frame, loop.ctl.status(100, False)])
        loop.states.append(result.state)
        loop.em.advance()
    assert loop.states[-1] is S.ACTIVE
    k = loop.em.k
    loop.em.secoc.close()
    loop.em = Emulator(sc, loop.ctl.matrix, secoc=plant_secoc(config))  # a new plant process
    loop.em.k = k  # its clock goes on (lock-step time never goes back)
    rejected = loop.ctl.secoc.rejected
    loop.states.clear()
    loop.run(300)
    assert S.READY in loop.states and loop.states[-1] is S.ACTIVE
    assert loop.states.index(S.READY) < len(loop.states) - loop.states[::-1].index(S.ACTIVE)
    assert loop.ctl.secoc.rejected > rejected  # the first frames after the restart, until the answer
    # The first plant's frames, replayed (sync answers included): none gets in.
    accepted_before = {n: m.last_ok_ns for n, m in loop.ctl.inputs.monitors.items()}
    loop._to_controller(recorded[-600:])
    assert {n: m.last_ok_ns for n, m in loop.ctl.inputs.monitors.items()} == accepted_before


# -- attacks, against both matrices (run_pair: the services on the virtual bus) -------


def run(tmp_path, faults, authenticated, channel):
    sc = scenario(16.0, faults)
    config = controller_config_for(sc)
    if authenticated:
        config = secured(config, tmp_path)
    summary, emulator, service = run_pair(sc, channel, config=config)
    return summary, emulator, service


def test_a_spoofed_camera_is_refused_with_authentication_and_steers_the_car_without(tmp_path):
    fault = "spoof@3+2:value=1"  # 1 m of lateral offset, ramped in over 2 s, on the straight before the lane change
    auth, _, _ = run(tmp_path, [fault], True, "spoof-a")
    (report,) = auth["faults"]
    assert report["detected"] and report["detection_reason"] == NOT_AUTHENTIC_CAM
    assert report["detection_latency_s"] <= 0.03 and not report["limit_violations"]
    assert report["back_through_ready"]
    plain, _, _ = run(tmp_path, [fault], False, "spoof-p")
    (report,) = plain["faults"]
    # A right CRC and counter, no jump: believed until the spoof stops (the jump back is seen).
    assert not report["detected"] or report["detection_latency_s"] >= 2.0
    assert plain["max_eyL_error_m"] > 0.9 > 0.1 > auth["max_eyL_error_m"]


def test_a_replay_is_refused_then_the_sender_is_resynchronised(tmp_path):
    auth, _, service = run(tmp_path, ["replay@12+3:value=2"], True, "replay-a")
    (report,) = auth["faults"]
    assert report["detected"] and report["detection_reason"] == NOT_AUTHENTIC_CAM
    assert report["back_to_active_s"] is not None and report["back_through_ready"]
    cam = service.controller.secoc.receivers["CAM_LANE"]
    # 3 s of old frames: refused (after a silence, as out of step, asking again), then resynchronised
    assert cam.rejected >= 5 and cam.rejected + cam.unsynced >= 290 and cam.syncs >= 2


def test_a_flood_of_right_crcs_and_random_macs_changes_nothing(tmp_path):
    flooded, em_flooded, service = run(tmp_path, ["forge_flood@12+0.5:value=200"], True, "forge-a")
    (report,) = flooded["faults"]
    assert not report["detected"]
    cam = service.controller.secoc.receivers["CAM_LANE"]
    # Every forged frame refused: as forged, or (where the shell's own clock saw
    # no frame verify for a window, as a loaded machine makes a period of 200
    # frames last: 9478 of 10 000 as forged once in make test under load) as
    # out of step, beside the start's few. No genuine one counted as forged.
    assert cam.rejected <= 200 * 50 <= cam.rejected + cam.unsynced and cam.rejected > 0
    (tmp_path / "clean").mkdir()
    _, em_clean, _ = run(tmp_path / "clean", [], True, "forge-c")
    assert [c.angle_rad for c in em_flooded.record.command_log.values()] == [
        c.angle_rad for c in em_clean.record.command_log.values()
    ]


def test_the_benchmark_runs_authenticated_and_never_with_a_configuration_s_own_keys(tmp_path):
    from hil.tools.bench import run_bench

    summary = run_bench(150, auth=True).summary()
    assert summary["authenticated"] and summary["deadline_misses"] >= 0
    assert set(summary["secoc_per_frame_us"]) == {"secure", "verify", "encode", "encode_crc_only", "decode",
                                                  "decode_crc_only"}  # fmt: skip
    own = secured(controller_config_for(scenario()), tmp_path)
    before = own.secoc.freshness_file.read_bytes()
    assert run_bench(150, own).summary()["authenticated"]
    assert own.secoc.freshness_file.read_bytes() == before  # its counters untouched: other keys were used


def test_hil_demo_auth_steers_on_the_authenticated_matrix(tmp_path, capsys):
    from hil.cli.main import main

    scenario_file = tmp_path / "s.toml"
    scenario_file.write_text("duration_s = 2.0\nrequests = [{t_s = 0.3, target_m = -0.3, duration_s = 1.5}]\n")
    assert (
        main(["demo", "--in-process", "--auth", "--scenario", str(scenario_file), "--json", str(tmp_path / "d.json")])
        == 0
    )
    out = capsys.readouterr().out
    assert "authentication: EPS_CMD rejected 0" in out
    import json

    summary = json.loads((tmp_path / "d.json").read_text())
    assert summary["secoc"]["syncs"] >= 1 and summary["frames"]["lost_commands"] == 0
    assert summary["frames"]["commands"] == 200 and summary["secoc"]["rejected_commands"] == 0
    assert summary["max_abs_steer_rad"] > 0  # it steered: ACTIVE on authenticated frames


@pytest.mark.parametrize("plant_first", [True, False], ids=["plant-first", "controller-first"])
def test_lock_step_starts_in_either_order(tmp_path, plant_first):
    """The plant's first request may go out before the controller is up, and
    the controller answers step 0 once: the plant asks again with each
    repetition of step 0, and the controller repeats its step-0 command under
    a new freshness value, so the run starts within a repetition or two."""
    import threading
    import time

    from hil.runtime.service import Service
    from hil.tools.pairing import plant_secoc_for
    from hil.wire.bus import open_bus
    from plant.node import PlantNode

    sc = scenario(0.5)
    config = secured(controller_config_for(sc), tmp_path)
    channel = f"order-{plant_first}"
    em = Emulator(sc, MATRIX, secoc=plant_secoc_for(config))
    plant_bus = open_bus({"interface": "virtual", "channel": channel})
    node = PlantNode(em, plant_bus, lockstep=True, startup_timeout_s=60.0, command_timeout_s=5.0)
    controller = Controller(config)
    ctl_bus = open_bus({"interface": "virtual", "channel": channel})
    stop = threading.Event()
    service = Service(controller, ctl_bus, lockstep=True)
    plant = threading.Thread(target=node.run, daemon=True)
    ctl = threading.Thread(target=service.run, args=(stop,), daemon=True)
    first, second = (plant, ctl) if plant_first else (ctl, plant)
    try:
        first.start()
        time.sleep(0.5)
        started = time.monotonic()
        second.start()
        plant.join(timeout=60)
        assert not plant.is_alive()
    finally:
        stop.set()
        ctl.join(timeout=5)
        plant_bus.shutdown()
        ctl_bus.shutdown()
    assert em.k == 50 and em.record.commands_received >= 50
    assert em.summary()["frames"]["lost_commands"] == 0
    assert time.monotonic() - started < 30  # not the 60 s start-up timeout
    controller.secoc.close()
    em.secoc.close()


def test_real_time_on_authenticated_frames_paces_itself_and_steers(tmp_path):
    """The service and the plant in real time (the shells' clocks pace the
    requests): generous bounds, as for the CRC-only run in tests/test_loop.py."""
    sc = scenario(3.0)
    config = secured(controller_config_for(sc), tmp_path)
    summary, emulator, service = run_pair(sc, "rt-auth", lockstep=False, config=config)
    assert summary["frames"]["lost_commands"] <= 75 and summary["frames"]["commands"] >= 225  # of 300 periods
    assert summary["max_eyL_error_m"] < 0.05 and service.stats.send_errors == 0
    assert summary["secoc"]["rejected_commands"] == 0 and summary["secoc"]["syncs"] >= 1
    assert service.controller.secoc.rejected == 0
    assert service.controller.state is S.ACTIVE
