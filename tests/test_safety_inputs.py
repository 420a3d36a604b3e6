"""Safety under hostile or broken inputs (issue 9, items 2-6): only a valid new
camera frame ticks, the rate limit holds per unit of time, a speed the car is
not driving is not believed, LAT_REQUEST counts only while valid, lock-step
time cannot be pushed around, and a lost bus ends cleanly."""

import math
from dataclasses import replace

import can
import numpy as np
import pytest
from rig import MS, Rig

from hil.config.settings import ControllerConfig
from hil.inputs.validity import Reason
from hil.runtime.service import BusLost, Service
from hil.supervisor.controller import REASON_INTERNAL_FAULT, Controller
from hil.supervisor.requests import HOLD_S
from hil.wire import frames as F

S = F.ControllerState
DU_MAX = 0.0007
SPEED_INDEX = 2  # VEH_SPEED in REQUIRED


def _active_rig(**timing):
    rig = Rig(**timing)
    rig.lane = F.CameraLane(1.0, 0.0, 0.0, F.LaneQuality.HIGH)  # far enough off to keep steering
    rig.run(40)
    assert rig.ctl.state is S.ACTIVE
    return rig


def _camera_frame(rig, counter=None):
    return rig.codec.encode(rig.lane, counter)


# -- item 2: what may start a cycle -------------------------------------------------


def test_only_a_valid_new_camera_frame_starts_a_cycle():
    rig = _active_rig()
    rig.k += 1
    fid, data = _camera_frame(rig)
    bad_crc = bytes([data[0] ^ 0x01]) + data[1:]
    assert rig.ctl.on_frame(fid, bad_crc, rig.t) is False
    assert rig.ctl.on_frame(fid, b"", rig.t, is_remote=True) is False
    assert rig.ctl.on_frame(fid, data, rig.t, is_error=True) is False
    assert rig.ctl.on_frame(fid, data[:5], rig.t) is False  # wrong length
    assert rig.ctl.on_frame(fid, data, rig.t) is True  # the real one
    assert rig.ctl.on_frame(fid, data, rig.t) is False  # the same again: a repeated counter, no news
    assert rig.feed(F.Imu(0.0, 0.0)) is False  # other messages never tick


def test_camera_frames_faster_than_half_a_period_do_not_tick():
    rig = _active_rig()
    rig.ctl.tick(rig.t + 10 * MS)
    t_tick = rig.t + 10 * MS
    for dt_ms, due in ((1, False), (4, False), (5, True)):
        fid, data = _camera_frame(rig)
        assert rig.ctl.on_frame(fid, data, t_tick + dt_ms * MS) is due, dt_ms
    assert rig.ctl.stats.early_camera_frames == 2


def test_the_rate_limit_holds_per_unit_of_time_whatever_the_number_of_cycles():
    rig = _active_rig()
    start = rig.ctl.tick(rig.t + 10 * MS).command.angle_rad
    t0 = rig.t + 10 * MS
    # One cycle per millisecond for 10 ms: together no more than one period's step.
    angles = [rig.ctl.tick(t0 + k * MS).command.angle_rad for k in range(1, 11)]
    steps = np.abs(np.diff([start, *angles]))
    assert steps.max() <= DU_MAX / 10 + 1e-12
    assert abs(angles[-1] - start) <= DU_MAX + 1e-12


def test_a_cycle_one_period_after_the_last_gets_the_whole_step():
    rig = _active_rig()
    r0 = rig.ctl.tick(rig.t + 10 * MS)
    rig.lane = F.CameraLane(3.0, 0.0, 0.0, F.LaneQuality.HIGH)
    r1 = rig.ctl.tick(rig.t + 20 * MS)
    assert abs(r1.command.angle_rad - r0.command.angle_rad) <= DU_MAX + 1e-12


def test_the_deadline_fallback_keeps_the_rate_per_unit_of_time():
    rig = _active_rig()
    rig.ctl.tick(rig.t + 10 * MS)
    last = rig.ctl.tick(rig.t + 20 * MS).command.angle_rad
    command, _ = rig.ctl.fallback(rig.t + 21 * MS)()  # a cycle 1 ms after the last
    assert abs(command.angle_rad - last) <= DU_MAX / 10 + 1e-12


class _JunkBus:
    """Each period: the sender's frames, then junk on the camera's ID (bad CRCs
    and remote frames). recv() advances a fake clock instead of waiting."""

    def __init__(self, rig, periods, junk_per_period):
        self.clock_ns = 0
        self.sent = []
        queue = []
        for k in range(periods):
            t = k * 10 * MS
            records = [rig.imu, rig.eps] + ([F.VehicleSpeed(30.0)] if k % 2 == 0 else []) + [rig.lane]
            for r in records:
                fid, data = rig.codec.encode(r)
                queue.append((t, can.Message(arbitration_id=fid, data=data, is_extended_id=False)))
            camera_id = rig.ctl.matrix["CAM_LANE"].frame_id
            for j in range(junk_per_period):
                at = t + (j + 1) * MS
                junk = bytes(np.random.default_rng(k * 100 + j).bytes(8))
                if j % 2:
                    msg = can.Message(arbitration_id=camera_id, is_remote_frame=True, dlc=8, is_extended_id=False)
                else:
                    msg = can.Message(arbitration_id=camera_id, data=junk, is_extended_id=False)
                queue.append((at, msg))
        self.queue = sorted(queue, key=lambda m: m[0])

    def recv(self, timeout):
        deadline = self.clock_ns + int(timeout * 1e9)
        if self.queue and self.queue[0][0] <= deadline:
            t, msg = self.queue.pop(0)
            self.clock_ns = max(self.clock_ns, t)
            return msg
        self.clock_ns = deadline
        return None

    def send(self, msg, timeout=None):
        self.sent.append((self.clock_ns, msg))


def test_junk_on_the_camera_id_changes_nothing_in_real_time():
    # The adversarial finding: 8 junk frames per period gave 9 EPS_CMD per period
    # and 6.5 times the rate limit. Now: one command per camera frame.
    rig = Rig()
    rig.lane = F.CameraLane(1.0, 0.0, 0.0, F.LaneQuality.HIGH)
    bus = _JunkBus(rig, periods=60, junk_per_period=8)
    service = Service(rig.ctl, bus, clock_ns=lambda: bus.clock_ns)
    service.run(_StopWhenEmpty(bus))
    cmd_id = rig.ctl.matrix["EPS_CMD"].frame_id
    commands = [(t, rig.codec.decode(cmd_id, bytes(m.data)).record) for t, m in bus.sent if m.arbitration_id == cmd_id]
    assert service.stats.cycles == 60 and service.stats.timer_ticks == 0
    assert len(commands) == 61  # one per camera frame, and the final inactive one
    active = [(t, c.angle_rad) for t, c in commands if c.active]
    assert len(active) > 30  # it did steer
    steps = np.abs(np.diff([a for _, a in active]))
    assert steps.max() <= DU_MAX + 1e-12


class _StopWhenEmpty:
    def __init__(self, bus):
        self.bus = bus

    def is_set(self):
        return not self.bus.queue

    def set(self):
        pass


# -- item 3: a speed the car is not driving --------------------------------------------


def test_a_speed_below_the_schedule_is_not_steered_at():
    rig = Rig()
    rig.speed = 4.0
    results = rig.run(40)
    assert all(not r.command.active for r in results)
    assert results[-1].reason == 16 * SPEED_INDEX + Reason.OUTSIDE_ENVELOPE == 44


def test_a_speed_above_the_schedule_is_not_steered_at():
    rig = Rig()
    rig.speed = 45.0
    results = rig.run(40)
    assert all(not r.command.active for r in results)
    assert results[-1].reason == 44


def test_a_speed_that_jumps_to_zero_is_implausible_and_steering_stops():
    # The adversarial finding: VEH_SPEED = 0 at 30 m/s stayed ACTIVE on the 5 m/s model.
    rig = _active_rig()
    rig.speed = 0.0
    results = rig.run(30)
    assert results[1].state is S.DEGRADED  # the frame comes every 20 ms
    assert results[1].reason == 16 * SPEED_INDEX + Reason.IMPLAUSIBLE
    assert not results[-1].command.active and results[-1].state is not S.ACTIVE


def test_a_speed_that_changes_like_a_braking_car_is_believed():
    rig = _active_rig()
    for _ in range(100):  # 9 m/s^2 for a second
        rig.speed -= 0.09
        result = rig.step()
    assert result.state is S.ACTIVE, result.reason


# -- item 5: LAT_REQUEST only while valid ---------------------------------------------------


def test_a_lateral_request_inside_its_recovery_is_not_acted_on():
    rig = _active_rig()
    request = F.LatRequest(3.0, 5.0)
    counter = rig.codec.next_counter("LAT_REQUEST")
    rig.feed(F.LatRequest(0.0, 5.0), counter)  # the planner's frame
    # Two forged frames: the first out of sequence (a fault), the second in sequence again.
    rig.feed(request, (counter + 8) % 16)
    rig.feed(request, (counter + 9) % 16)
    rig.feed(request, (counter + 10) % 16)
    assert rig.ctl.requests.target.target_m == 0.0  # the forged target is not followed
    rig.feed(request, (counter + 11) % 16)  # three good frames in a row: valid again
    assert rig.ctl.requests.target.target_m == 3.0


# -- item 6: lock-step time ----------------------------------------------------------


def _sim_step(codec, step, counter=None):
    return codec.encode(F.SimStep(step), counter)[1]


def test_a_sim_step_from_the_future_is_refused():
    rig = Rig()
    assert rig.ctl.on_sim_step(_sim_step(rig.codec, 0)) == 0
    assert rig.ctl.on_sim_step(_sim_step(rig.codec, 0)) is None  # the plant waiting: answered already
    assert rig.ctl.on_sim_step(_sim_step(rig.codec, 1)) == 1
    assert rig.ctl.on_sim_step(_sim_step(rig.codec, 10**9)) is None  # jumps
    assert rig.ctl.on_sim_step(_sim_step(rig.codec, 0)) is None  # goes back
    assert rig.ctl.on_sim_step(_sim_step(rig.codec, 2)) == 2  # the real next one
    assert rig.ctl.steps.rejected == 2


def test_a_sim_step_out_of_sequence_or_corrupt_is_refused():
    rig = Rig()
    counter = rig.codec.next_counter("SIM_STEP")
    assert rig.ctl.on_sim_step(_sim_step(rig.codec, 5, counter)) == 5
    assert rig.ctl.on_sim_step(_sim_step(rig.codec, 6, counter)) is None  # counter repeated
    assert rig.ctl.on_sim_step(_sim_step(rig.codec, 6, (counter + 9) % 16)) is None  # counter jumps
    data = bytearray(_sim_step(rig.codec, 6, (counter + 1) % 16))
    data[0] ^= 0x80
    assert rig.ctl.on_sim_step(bytes(data)) is None  # CRC
    assert rig.ctl.on_sim_step(_sim_step(rig.codec, 6, (counter + 1) % 16)) == 6


def test_time_going_back_is_a_fault():
    rig = _active_rig()
    result = rig.ctl.tick(rig.t - 50 * MS)
    assert result.state is S.FAULT and result.reason == REASON_INTERNAL_FAULT
    assert not result.command.active and result.command.angle_rad == 0.0
    assert not rig.step().command.active  # and it stays so


def test_a_frame_newer_than_the_tick_is_not_fresh():
    rig = _active_rig()
    monitor = rig.ctl.inputs.monitors["CAM_LANE"]
    assert monitor.status(rig.t) is Reason.OK
    assert monitor.status(monitor.last_ok_ns - 1) is Reason.TIMEOUT


def test_a_forged_future_sim_step_does_not_keep_a_dead_camera_fresh():
    # The adversarial finding: one SIM_STEP from the future made every later
    # frame look fresh, and a dead camera never timed out.
    rig = _active_rig()
    ctl, codec = rig.ctl, rig.codec
    step = ctl.on_sim_step(_sim_step(codec, rig.k))
    assert step == rig.k
    assert ctl.on_sim_step(_sim_step(codec, 10**6)) is None
    rig.send.discard("CAM_LANE")
    results = rig.run(10)
    assert any(r.state is S.DEGRADED and r.reason == 2 for r in results)  # CAM_LANE timed out


# -- item 4: a lost bus ------------------------------------------------------------------


class _DyingBus:
    def __init__(self):
        self.sent = []

    def recv(self, timeout):
        raise can.CanOperationError("Network is down [Error Code 100]")

    def send(self, msg, timeout=None):
        self.sent.append(msg)


def test_a_lost_bus_ends_the_service_after_a_final_inactive_command():
    controller = Controller(ControllerConfig())
    bus = _DyingBus()
    with pytest.raises(BusLost, match="lost the CAN bus: Network is down"):
        Service(controller, bus, clock_ns=lambda: 0).run(_Never())
    decoded = controller.codec.decode(bus.sent[-1].arbitration_id, bytes(bus.sent[-1].data))
    assert decoded.name == "EPS_CMD" and decoded.record == F.SteerCommand(0.0, False)


class _Never:
    def is_set(self):
        return False


def test_hil_run_on_a_lost_bus_says_error_and_exits_2(monkeypatch, capsys):
    import hil.cli.run as run_cli
    from hil.cli.main import main

    monkeypatch.setattr(run_cli, "open_bus", lambda kwargs: _ShutdownableDyingBus())
    monkeypatch.setattr(run_cli, "warm_up", lambda controller: None)
    assert main(["run", "--interface", "virtual", "--channel", "lost"]) == 2
    err = capsys.readouterr().err
    assert "error: lost the CAN bus" in err and "Traceback" not in err


class _ShutdownableDyingBus(_DyingBus):
    channel_info = "a bus about to die"

    def shutdown(self):
        pass


# -- the configuration against the matrix (item 7) ---------------------------------------


def test_a_period_other_than_the_cameras_cycle_is_refused():
    from hil.config.settings import TimingConfig
    from hil.tables import ConfigError

    base = ControllerConfig()
    timing = replace(TimingConfig(), period_ms=20.0, camera_late_ms=24.0)
    config = replace(base, timing=timing, mpc=replace(base.mpc, dt_s=0.02))
    with pytest.raises(ConfigError, match="CAM_LANE's cycle time"):
        Controller(config)


def test_a_steer_limit_beyond_eps_cmd_is_refused(tmp_path):
    from hil.tables import ConfigError
    from hil.wire.matrix import DEFAULT_DBC

    dbc = tmp_path / "narrow.dbc"
    text = DEFAULT_DBC.read_text().replace(
        "SG_ EPS_CMD_SteerAngleReq : 16|20@1- (1E-006,0) [-0.5|0.5]",
        "SG_ EPS_CMD_SteerAngleReq : 16|20@1- (1E-006,0) [-0.1|0.1]",
    )
    dbc.write_text(text)
    config = replace(ControllerConfig(), dbc=dbc, mpc=replace(ControllerConfig().mpc, u_max_rad=0.2, rate_max_rps=0.1))
    with pytest.raises(ConfigError, match=r"mpc.u_max_rad = 0.2 is beyond EPS_CMD's range of \+-0.1 rad"):
        Controller(config)


def test_non_finite_rate_step_never_leaves():
    rig = _active_rig()
    result = rig.ctl.tick(rig.t + 10 * MS)
    assert math.isfinite(result.command.angle_rad)


def test_a_flood_in_real_time_starts_no_extra_cycle_and_breaks_no_limit():
    # The same on python-can's virtual bus, plant and controller in real time
    # (threads; generous bounds on a shared machine): a flood of random frames,
    # among them our IDs with wrong CRCs, adds no cycle and moves no limit.
    from hil.tools.pairing import run_pair
    from plant.faults import Fault
    from plant.scenario import load_scenario

    flood = Fault("flood", 1.0, 1.5, value=100)
    scenario = replace(load_scenario("lane_change"), duration_s=3.0, faults=(flood,))
    summary, emulator, service = run_pair(scenario, "rt-flood", lockstep=False)
    assert summary["frames"]["sent"] > 300 * 5 + 150 * 50  # the flood went out
    # One cycle per camera frame (the old code: one per junk frame too, 5000 of them). A camera
    # frame late on a loaded machine also lets the timer start one (seen: 126 of 322 cycles).
    assert service.stats.cycles - service.stats.timer_ticks <= 300 + 5
    (report,) = summary["faults"]
    assert report["limit_violations"] == []
    assert summary["frames"]["commands"] >= 240


# -- item 1: a request the limits cannot follow ------------------------------------------


def test_a_refused_request_is_flagged_and_followed_once_the_bend_allows_it():
    rig = Rig()
    rig.lane = F.CameraLane(0.0, 0.0, 1 / 600, F.LaneQuality.HIGH)  # the bend takes all of 0.007 rad
    rig.imu = F.Imu(30.0 / 600, 30.0**2 / 600)  # and the car follows it
    rig.run(30)
    rig.feed(F.LatRequest(3.5, 5.0))
    result = rig.step()
    assert rig.ctl.requests.target.target_m is None  # refused: the lane centre stays the target
    status = rig.codec.decode(*rig.ctl.status(100, False)).record
    assert status.limited and result.state is S.ACTIVE
    rig.lane = F.CameraLane(0.0, 0.0, 0.0, F.LaneQuality.HIGH)  # the road straightens
    rig.imu = F.Imu(0.0, 0.0)
    rig.run(2)
    rig.feed(F.LatRequest(3.5, 5.0))  # the planner repeats its request every 100 ms
    rig.step()
    assert rig.ctl.requests.target.target_m == 3.5
    assert not rig.codec.decode(*rig.ctl.status(100, False)).record.limited


def test_a_shaped_request_is_flagged_while_its_manoeuvre_lasts():
    rig = Rig()
    rig.lane = F.CameraLane(0.0, 0.0, 0.0, F.LaneQuality.HIGH)
    rig.run(30)
    rig.feed(F.LatRequest(3.5, 2.0))  # stretched to about 3.5 s at 30 m/s
    flags = []
    for _ in range(500):
        # the camera sees a car that follows its reference (else it is "off its reference", flagged too)
        follow = rig.ctl.requests.outputs(np.array([rig.t * 1e-9]), 30.0, rig.ctl.config.lookahead_m)[0, 0]
        rig.lane = F.CameraLane(follow, 0.0, 0.0, F.LaneQuality.HIGH)
        rig.step()
        flags.append(rig.codec.decode(*rig.ctl.status(100, False)).record.limited)
    # The steer held at its limit near the end is a reason too: Limited holds HOLD_S after it.
    assert all(flags[:340]) and not any(flags[360 + round(HOLD_S / 0.01) :])


def test_a_car_that_does_not_follow_a_shaped_request_stays_flagged_after_it():
    rig = Rig()
    rig.lane = F.CameraLane(0.0, 0.0, 0.0, F.LaneQuality.HIGH)
    rig.run(30)
    rig.feed(F.LatRequest(3.5, 2.0))
    flags = []
    for _ in range(400):  # the camera says the car stays where it was: 3.5 m off at the end
        rig.step()
        flags.append(rig.codec.decode(*rig.ctl.status(100, False)).record.limited)
    assert all(flags[:340]) and all(flags[360:])
