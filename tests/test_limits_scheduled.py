"""The scheduled steer limits under the paths an adversarial review found: a
wheel turned beyond the limit when the controller engages, the deadline guard's
fallback, a request before the first tick, hil check against the MPC the
controller runs, a campaign's preset axis over a controller file, the speed the
plant judges at, the centre-of-gravity figure, and the envelope's tightest bend
at low speed with noise-free sensors."""

import math
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from rig import Rig
from road_rig import MS, RoadRig

from hil.config.settings import ControllerConfig, config_from_dict
from hil.control.envelope import tightest_curvature
from hil.control.presets import PAPER_CASES, ROAD
from hil.control.reference import TargetFollower
from hil.supervisor.controller import Controller, speed_ahead_mps
from hil.tools import check as C
from hil.tools.pairing import controller_config_for, run_pair
from hil.wire import frames as F
from plant.eps import ActuatorParams
from plant.record import RunRecord
from plant.report import TOLERANCE_RAD
from plant.road import Segment
from plant.scenario import Scenario, load_scenario
from plant.sensors import CameraParams, ImuParams

DATA = Path(__file__).parent / "data"


def _engage(speed: float, wheel: float):
    rig = RoadRig()
    rig.speed = speed
    rig.lane = F.CameraLane(0.0, 0.0, 0.0, F.LaneQuality.HIGH)
    rig.eps = F.EpsStatus(F.EpsState.READY, wheel, 0.0)  # the driver holds the wheel there
    active = []
    for _ in range(60):
        r = rig.step()
        if r.command.active:
            active.append((r.command.angle_rad, rig.limit_now()))
    assert active, "never engaged"
    return rig, active


def test_engaging_with_the_wheel_beyond_the_angle_limit_sends_nothing_beyond_it():
    rig, active = _engage(5.0, 0.30)  # a driver's turn at 5 m/s; the limit is 0.25
    assert max(abs(a) for a, _ in active) <= rig.config.mpc.u_max_rad + TOLERANCE_RAD
    rig, active = _engage(15.0, 0.08)  # the scheduled limit there is about 0.05
    assert all(abs(a) <= limit + TOLERANCE_RAD for a, limit in active)


def test_engaging_with_the_papers_preset_is_as_before():
    rig = Rig()
    rig.lane = F.CameraLane(0.0, 0.0, 0.0, F.LaneQuality.HIGH)
    rig.eps = F.EpsStatus(F.EpsState.READY, 0.01, 0.0)
    active = [r.command.angle_rad for r in rig.run(40) if r.command.active]
    assert active and max(abs(a) for a in active) <= 0.007 + 1e-12


def test_the_fallback_has_the_angle_limit_of_the_speed_just_received():
    rig = RoadRig()
    rig.speed = 7.45
    rig.lane = F.CameraLane(-1.0, 0.0, -0.05, F.LaneQuality.HIGH)
    rig.imu = F.Imu(7.45 * -0.05, 7.45**2 * -0.05)
    for _ in range(300):
        r = rig.step()
    assert r.state is F.ControllerState.ACTIVE
    if rig.k % 2:
        rig.step()
    rig.speed = 7.55  # into a tighter cell: this cycle's frames, then the guard is armed
    for record in (rig.imu, F.VehicleSpeed(rig.speed), rig.eps, rig.lane):
        rig.feed(record)
    fallback, _ = rig.ctl.fallback(rig.t)()
    cell = rig.ctl.schedule.at(7.55).u_max_rad
    assert abs(fallback.angle_rad) <= max(cell, abs(r.command.angle_rad) - rig.ctl.output.du_max) + 1e-9


def _shaped_for(ticks_before: int) -> float:
    rig = RoadRig()
    rig.speed = 10.0
    rig.lane = F.CameraLane(0.0, 0.0, 0.0, F.LaneQuality.HIGH)
    for _ in range(ticks_before):
        rig.step()
    rig.feed(F.Imu(0.0, 0.0))
    rig.feed(F.VehicleSpeed(10.0))
    rig.feed(F.LatRequest(3.5, 3.0))
    return rig.ctl.requests._shaped_until_s - rig.t * 1e-9


def test_a_request_before_the_first_tick_is_shaped_at_the_limit_of_its_speed():
    assert _shaped_for(0) == pytest.approx(_shaped_for(3))


def test_hil_check_judges_the_mpc_the_controller_runs():
    config = replace(ControllerConfig(), mpc=replace(ROAD, a_lat_max_mps2=2.0))
    v = 7.0
    steady = config.vehicle.road_angle(v, C._tightest_bend(config, v))
    grid = replace(config.timing, speed_min_mps=5.0, speed_max_mps=9.0)
    assert steady <= Controller(replace(config, timing=grid)).schedule.at(v).u_max_rad


def test_a_campaigns_preset_axis_over_a_controller_file_gives_that_preset():
    from hil.campaign.spec import load_campaign

    for run in load_campaign(DATA / "campaign_preset" / "campaign.toml").runs():
        mpc = config_from_dict(tomllib.loads(run.controller)).mpc
        assert mpc == PAPER_CASES[run.axes["controller.mpc.preset"]]


CAMERA = CameraParams(lat_offset_noise_m=0.005, heading_noise_rad=0.0005)
IMU = ImuParams(yaw_rate_noise_rps=0.001, yaw_rate_bias_rps=0.0005, lat_accel_noise_mps2=0.05)
EPS = ActuatorParams(tau_s=0.05, rate_limit_rps=0.5, dead_time_steps=1)


@pytest.mark.parametrize("speed", [7.4951, 7.5049])  # both sent as 7.50 m/s
def test_commands_are_judged_at_the_speed_the_controller_was_told(speed):
    road = (Segment(3 * speed, 0.0), Segment(500.0, 0.05))
    sc = Scenario(f"q{speed}", duration_s=8.0, speed=((0.0, speed),), road=road, camera=CAMERA, imu=IMU, eps=EPS)
    _, emulator, _ = run_pair(sc, f"quant-{speed}", keep_series=False, config=controller_config_for(sc))
    assert emulator.record.limit_violations == 0


def test_a_perfectly_followed_lane_change_has_no_centre_of_gravity_error():
    v, lookahead, dt = 10.0, 10.0, 0.01
    follower = TargetFollower()
    follower.request(3.5, 3.0, 1.0)
    record = RunRecord(False, False)
    for k in range(600):
        t = k * dt
        y = follower.lateral_at(t)
        ref = follower.outputs(np.array([t]), v, lookahead)[0]
        e_yl = y + lookahead * ref[1]
        record.step((t, e_yl, ref[0], y, ref[1], ref[1], 0.0, v, 0.0, 1, 0.0, 2), y)
    assert record.max_cg_error_m < 1e-9 and record._err_max < 1e-9


@pytest.mark.parametrize(("speed", "model"), [(6.0, "linear"), (7.5, "nonlinear")])
def test_the_envelopes_tightest_bend_at_low_speed_with_noise_free_sensors(speed, model):
    # R = 20 m entered as a step: the stuck-sensor check took the IMU for stuck
    # (its rate by one end of each interval; the road's curvature one sample late).
    sc = replace(
        load_scenario("lane_change"),
        name=f"tight{speed:g}",
        duration_s=12.0,
        model=model,
        vehicle="bmw_320i",
        speed=((0.0, speed),),
        road=(Segment(3 * speed, 0.0), Segment(20 * speed, min(3.0 / speed**2, 0.05))),
        requests=(),
        eps=EPS,
    )
    _, emulator, _ = run_pair(sc, f"tight-{speed}-{model}", keep_series=False, config=controller_config_for(sc))
    record = emulator.record
    assert record.dropouts == 0 and record.limit_violations == 0
    assert record.final_error_m < 0.5 and math.isfinite(record.max_unflagged_error_m)


def test_the_plant_judges_the_angle_limit_on_the_wheels_about_straight_ahead():
    """With the wheels 0.004 rad off the EPS's angle, a command of -(limit +
    0.004) puts them at -limit: within it (a controller compensating the
    offset saturates there); a command at +limit puts them 0.004 beyond it."""
    from hil.wire.frames import SteerCommand

    record = RunRecord(False, False, wheel_offset_rad=0.004)
    record.watch_limits(lambda speed: 0.01, 1.0, 1e-6)
    record.command(0, SteerCommand(-0.014, True), 0, 20.0)
    assert record.limit_violations == 0
    record.command(1, SteerCommand(0.01, True), 1, 20.0)
    assert record.limit_violations == 1
    plain = RunRecord(False, False)
    plain.watch_limits(lambda speed: 0.01, 1.0, 1e-6)
    plain.command(0, SteerCommand(-0.014, True), 0, 20.0)
    assert plain.limit_violations == 1


# -- the limit at the speed driven, rate-feasible (issue 22) --------------------

SPEEDS_FINE = np.arange(0.0, 45.0, 0.01)


def test_the_feasible_limit_is_never_above_the_stated_one_and_never_falls_faster_than_the_rate():
    mpc, vehicle = ROAD, ControllerConfig().vehicle
    stated = np.array([mpc.angle_limit_at(vehicle, v) for v in SPEEDS_FINE])
    feasible = np.array([mpc.feasible_limit_at(vehicle, v) for v in SPEEDS_FINE])
    assert (feasible <= stated + 1e-15).all()
    # per m/s, no more than the rate limit follows at the largest acceleration
    c = mpc.rate_max_rps / mpc.accel_max_mps2
    assert (np.diff(feasible) >= -c * np.diff(SPEEDS_FINE) - 1e-12).all()
    # the tightest such: the brute-force min over the speeds ahead
    ahead = np.minimum.accumulate((stated + c * SPEEDS_FINE)[::-1])[::-1] - c * SPEEDS_FINE
    assert np.allclose(feasible, np.minimum(stated, ahead), atol=2e-5)
    # It leaves the envelope's tightest bend its steady angle, with margin, at every speed.
    bends = SPEEDS_FINE[SPEEDS_FINE >= 5.0]
    steady = np.array([vehicle.road_angle(v, tightest_curvature(v)) for v in bends])
    framed = np.array([mpc.feasible_limit_at(vehicle, v, mpc.accel_max_mps2 * 0.02 + 0.01) for v in bends])
    assert (steady <= 0.95 * framed).all()


@pytest.mark.parametrize("speed", [6.3, 8.0, 9.6, 10.0, 10.37, 12.5, 15.5, 27.3, 40.0])
def test_the_angle_limit_is_the_stated_one_at_the_speed_driven_not_its_cells(speed):
    # 3.5 m/s^2 at that very speed: each cell's MPC was built with its fastest
    # speed's (3.17 at 10 m/s). Below 10.2 m/s a little less, where the stated
    # one falls by more than a rate step between two speed frames.
    rig = RoadRig()
    rig.speed = speed
    rig.lane = F.CameraLane(0.0, 0.0, 0.0, F.LaneQuality.HIGH)
    for _ in range(30):
        rig.step()
    mpc, vehicle = rig.config.mpc, rig.config.vehicle
    stated = mpc.a_lat_max_mps2 * vehicle.steer_per_accel(speed)
    ahead = speed_ahead_mps(mpc, rig.ctl.matrix["VEH_SPEED"])
    assert ahead == pytest.approx(mpc.accel_max_mps2 * 0.02 + 0.01)  # a frame's gain and a step of resolution
    used = mpc.feasible_limit_at(vehicle, speed, ahead)
    assert used <= stated
    if speed >= 10.2:
        assert used == pytest.approx(stated, rel=1e-12)
    else:
        assert used >= 0.85 * stated
    # the last tick's: its speed that much older (VEH_SPEED comes every other period)
    age_s = ((rig.k - 1) * 10 * MS - rig.ctl._speed_monitor.last_ok_ns) * 1e-9
    now = mpc.feasible_limit_at(vehicle, speed, ahead + mpc.accel_max_mps2 * age_s)
    assert rig.ctl.output.u_max == pytest.approx(now, rel=1e-12)
    assert rig.ctl.schedule.at(speed).mpc.u_max_rad == pytest.approx(now, rel=1e-12)
    assert now >= used - mpc.du_max_rad  # a period older costs at most a rate step


def test_the_mpc_box_follows_the_limit_set_and_its_plan_keeps_to_it():
    rig = RoadRig()
    mpc = rig.ctl.schedule.at(10.0).mpc
    x0 = np.array([3.0, 0.0, 0.0, 0.0])  # far off: the plan saturates
    reference = np.zeros((mpc.horizon.n_points, 3))
    for limit in (0.05, 0.1, 0.12):
        mpc.set_angle_limit(limit)
        u_prev = limit - 0.001
        sol = mpc.solve(x0, u_prev, reference)
        assert sol.ok
        plan = u_prev + np.cumsum(sol.du)
        assert plan.max() <= limit + 1e-6 and plan.max() >= limit - 2e-3


def _gaining(name: str) -> Scenario:
    """R = 20 m held at 5 m/s for 3 s, then 5 to 12 m/s at the largest
    acceleration. Its tests tell the controller the truth (controller_config_for):
    the limits are what they judge, not a car it was not told about."""
    a = ROAD.accel_max_mps2
    return Scenario(
        name,
        duration_s=3.0 + 7.0 / a,
        speed=((0.0, 5.0), (3.0, 5.0), (3.0 + 7.0 / a, 12.0)),
        road=(Segment(10.0, 0.0), Segment(500.0, 0.05)),
        camera=CAMERA,
        imu=IMU,
        eps=EPS,
    )


def test_a_car_gaining_speed_in_a_bend_is_never_sent_an_angle_beyond_the_stated_limit():
    # R = 20 m held at 5 m/s, then 5 to 12 m/s at the largest acceleration: the
    # bend asks more than any limit from 6 m/s, so the wheel stays at the limit
    # while it falls. Where the stated limit falls faster than the rate
    # follows (6-7.5 m/s), the feasible one is lower ahead of time; with the
    # stated one per tick the command is beyond it by up to 2 mrad there.
    sc = _gaining("gaining")
    _, emulator, _ = run_pair(sc, "gaining", keep_series=False, config=controller_config_for(sc))
    record = emulator.record
    assert record.dropouts == 0
    assert record.max_abs_steer_rad > 0.2, "the bend did not take the wheel to the limit"
    assert record.limit_violations == 0, record.violation_log[:3]


@pytest.mark.parametrize(("accel", "resolution"), [(5.0, 0.01), (2.0, 0.1), (0.5, 0.1), (12.0, 0.1)])
def test_the_limit_allows_for_the_speeds_resolution_at_any_acceleration_it_is_configured_for(
    tmp_path, monkeypatch, accel, resolution
):
    """The controller itself, its plan asking for the most every tick (the
    command is the output's), the car gaining speed at ``accel_max_mps2``
    from 5 to 20 m/s, VEH_SPEED in steps of ``resolution`` (0.1 m/s is the
    coarsest the matrix takes): no command beyond the stated limit at the
    speed VEH_SPEED carried. Without the resolution in the look-ahead, 0.1
    m/s steps broke it by up to 5.5 mrad at every acceleration but 5 m/s^2
    (an adversarial review)."""
    from hil.control.mpc import Receding

    dbc = Path(ControllerConfig().dbc)
    text = dbc.read_text().replace(
        "SG_ VEH_SPEED_Speed : 16|16@1+ (0.01,0) [0|100]", f"SG_ VEH_SPEED_Speed : 16|16@1+ ({resolution:g},0) [0|100]"
    )
    assert resolution == 0.01 or text != dbc.read_text()
    (tmp_path / "hil.dbc").write_text(text)
    planned = Receding.input

    def beyond_every_limit(self, sol, u_prev):  # the plan kept, its input the most a bend could ask
        planned(self, sol, u_prev)
        return 1.0

    monkeypatch.setattr(Receding, "input", beyond_every_limit)
    base = ControllerConfig()
    config = replace(
        base,
        dbc=tmp_path / "hil.dbc",
        mpc=replace(base.mpc, accel_max_mps2=accel),
        adaptation=replace(base.adaptation, enabled=False),
    )
    rig = RoadRig(config)
    rig.eps = F.EpsStatus(F.EpsState.ACTIVE, 0.0, 0.0)
    rig.speed, start, beyond, active = 5.0, 60, [], 0
    while rig.speed < 20.0:
        r = rig.step()
        if r.command.active:
            active += 1
            told = rig.ctl.inputs.latest("VEH_SPEED").speed_mps
            beyond.append(abs(r.command.angle_rad) - rig.config.mpc.angle_limit_at(rig.config.vehicle, told))
        rig.eps = F.EpsStatus(F.EpsState.ACTIVE, r.command.angle_rad, 0.0)
        rig.speed = 5.0 + accel * (rig.k - start) * 0.01 if rig.k > start else 5.0
    assert active > 100 and max(beyond) <= TOLERANCE_RAD
    assert max(beyond) > -0.01  # the command was at the limit, not far inside it


def test_speed_frames_lost_or_refused_while_gaining_speed_leave_no_command_beyond_the_limit():
    # The gaining car with 30 % of VEH_SPEED lost between 3.0 and 4.4 s: a
    # timeout (DEGRADED, the wheel held), frames refused for their sequence,
    # told speeds 0.2 m/s apart. The limit is taken as far ahead as the last
    # speed is old: 16 commands were beyond it, by up to 9 mrad (review).
    from plant.faults import Fault

    sc = replace(_gaining("gaining-lossy"), faults=(Fault("loss", 3.0, 1.4, "VEH_SPEED", 0.3),), seed=3)
    _, emulator, _ = run_pair(sc, "gaining-lossy", keep_series=False, config=controller_config_for(sc))
    record = emulator.record
    assert record.max_abs_steer_rad > 0.2
    assert record.limit_violations == 0, record.violation_log[:3]
