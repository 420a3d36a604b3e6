"""The default preset where the car may drive (issue "Stable wherever it may
drive"): steer limits in physical units, scheduled over speed; and, through the
whole controller in lock-step, a bend at 3 m/s^2 on the nonlinear plant, a start
1.5 m off the lane, and speed ramps across the whole schedule. Those runs give
the controller the plant's truth (its vehicle and latencies: the easy case);
campaigns/robust.toml and tests/test_campaign_told.py hide it."""

import math
from dataclasses import replace
from pathlib import Path

import pytest

from hil.config.settings import ControllerConfig, config_from_dict
from hil.control.mpc import MpcConfig
from hil.control.presets import PAPER_CASES, PRESETS, ROAD
from hil.control.vehicle import BMW_320I, SEDAN
from hil.supervisor.controller import REASON_EPS_NOT_READY
from hil.tables import ConfigError
from hil.tools.pairing import controller_config_for, run_pair, simulation_config
from hil.wire import frames as F
from plant.eps import ActuatorParams
from plant.report import TOLERANCE_RAD
from plant.road import Segment
from plant.scenario import BUILTIN, Request, Scenario, scenario_from_dict, scenario_to_dict
from plant.sensors import CameraParams, ImuParams

# -- the limits ----------------------------------------------------------------


def test_the_angle_limit_follows_the_lateral_acceleration_limit_over_speed():
    for v in (10.0, 20.0, 30.0, 40.0):
        u_max = ROAD.angle_limit_at(SEDAN, v)
        # In steady state that angle gives exactly a_lat_max (Rajamani eq. 3.15).
        assert u_max / SEDAN.steer_per_accel(v) == pytest.approx(ROAD.a_lat_max_mps2)
    assert ROAD.angle_limit_at(SEDAN, 5.0) == ROAD.u_max_rad  # slow: the angle limit itself
    assert ROAD.angle_limit_at(SEDAN, 0.0) == ROAD.u_max_rad  # a standstill (a VEH_SPEED of 0): no division by it
    speeds = [5.0 + i for i in range(36)]
    limits = [ROAD.angle_limit_at(SEDAN, v) for v in speeds]
    assert all(a >= b for a, b in zip(limits, limits[1:]))  # never looser as speed grows
    # The paper's presets have no lateral-acceleration limit: their fixed angle.
    assert all(PAPER_CASES["A"].angle_limit_at(SEDAN, v) == 0.007 for v in speeds)
    at = ROAD.at_speed(SEDAN, 30.0)
    assert at.u_max_rad == ROAD.angle_limit_at(SEDAN, 30.0) and at.at_speed(SEDAN, 30.0) == at


def test_the_rate_limit_is_in_rad_per_second_and_the_old_key_says_how_to_convert():
    assert ROAD.rate_max_rps == 0.2 and ROAD.du_max_rad == pytest.approx(0.002)
    assert PAPER_CASES["A"].du_max_rad == pytest.approx(0.0007)  # the paper's 0.0007 rad per Tc
    config = config_from_dict({"mpc": {"rate_max_rps": 0.1}, "timing": {"period_ms": 10.0}})
    assert config.mpc.du_max_rad == pytest.approx(0.001)
    with pytest.raises(ConfigError, match=r"mpc.du_max_rad is now mpc.rate_max_rps, in rad/s"):
        config_from_dict({"mpc": {"du_max_rad": 0.0007}})
    with pytest.raises(ConfigError, match=r"mpc.a_lat_max_mps2 must be in"):
        config_from_dict({"mpc": {"a_lat_max_mps2": 0.0}})
    with pytest.raises(ConfigError, match=r"mpc.a_lat_max_mps2"):
        config_from_dict({"mpc": {"a_lat_max_mps2": math.nan}})
    assert config_from_dict({"mpc": {"a_lat_max_mps2": math.inf}}).mpc.angle_limit_at(SEDAN, 40.0) == 0.25
    for bad in (0.0, -5.0, math.nan, math.inf, 100.0):
        with pytest.raises(ConfigError, match=r"mpc.accel_max_mps2 must be in"):
            config_from_dict({"mpc": {"accel_max_mps2": bad}})
    with pytest.raises(ConfigError, match=r"mpc.accel_max_mps2"):
        config_from_dict({"mpc": {"accel_max_mps2": "fast"}})
    # A faster car's limit is lower where it falls fastest, and the same where it falls slowly.
    quick = config_from_dict({"mpc": {"accel_max_mps2": 12.0}}).mpc
    assert quick.feasible_limit_at(SEDAN, 6.5) < ROAD.feasible_limit_at(SEDAN, 6.5)
    assert quick.feasible_limit_at(SEDAN, 30.0) == ROAD.feasible_limit_at(SEDAN, 30.0)


def test_a_lateral_acceleration_limit_below_one_rate_step_is_refused_at_start_up_with_advice_that_works():
    import re

    from hil.supervisor.controller import Controller

    tight = replace(ControllerConfig(), mpc=replace(ROAD, a_lat_max_mps2=0.1))  # 0.0003 rad at 40.5 m/s
    with pytest.raises(
        ConfigError, match=r"mpc.rate_max_rps = 0.2 steps .* mpc.a_lat_max_mps2 = 0.1 gives at 40.5 m/s"
    ) as err:
        Controller(tight)
    advised = float(re.search(r"at most ([0-9.e-]+) rad/s", str(err.value)).group(1))
    Controller(replace(tight, mpc=replace(tight.mpc, rate_max_rps=advised)))  # following the advice starts


def test_an_oversteering_car_with_the_paper_preset_starts_and_with_a_lateral_acceleration_limit_is_told_why():
    from hil.supervisor.controller import Controller

    oversteer = replace(SEDAN, lf_m=1.58, lr_m=1.1)  # critical speed about 24 m/s
    assert oversteer.understeer_gradient_rad_per_mps2 < 0
    Controller(replace(ControllerConfig(), vehicle=oversteer, mpc=PAPER_CASES["A"]))  # no lateral-acceleration limit
    with pytest.raises(ConfigError, match=r"mpc.a_lat_max_mps2: the vehicle oversteers \(critical speed"):
        Controller(replace(ControllerConfig(), vehicle=oversteer))


def test_each_speed_of_the_schedule_has_the_limit_of_its_cells_fastest_speed():
    from hil.supervisor.controller import Controller

    controller = Controller(ControllerConfig())
    step = ControllerConfig().timing.speed_step_mps
    for point in controller.schedule.points:
        assert point.u_max_rad == pytest.approx(ROAD.angle_limit_at(SEDAN, point.speed_mps + step / 2))
        # and within the limit wherever in the cell the car is
        assert point.u_max_rad <= ROAD.angle_limit_at(SEDAN, point.speed_mps + step / 2 - 1e-9)


def test_the_default_is_the_road_preset_and_the_papers_stay_selectable():
    assert ControllerConfig().mpc == PRESETS["road"] == ROAD
    assert ROAD.horizon.n_points <= PAPER_CASES["C"].horizon.n_points == 16
    for name, preset in PAPER_CASES.items():
        assert config_from_dict({"mpc": {"preset": name}}).mpc == preset
        assert preset.a_lat_max_mps2 == math.inf and preset.u_max_rad == 0.007


# -- the scenario's initial state -----------------------------------------------


def test_a_scenario_can_start_off_the_lane_centre_and_bad_values_are_refused():
    doc = scenario_to_dict(replace(BUILTIN["lane_change"], initial_offset_m=1.5, initial_heading_rad=-0.05))
    assert doc["initial_offset_m"] == 1.5 and scenario_from_dict(doc, "x").initial_heading_rad == -0.05
    for key, value in (("initial_offset_m", 6.0), ("initial_heading_rad", 0.5), ("initial_offset_m", math.nan)):
        with pytest.raises(ConfigError, match=key):
            scenario_from_dict({**doc, key: value}, "x")


# -- through the whole controller ----------------------------------------------

EPS = ActuatorParams(tau_s=0.05, rate_limit_rps=0.5, dead_time_steps=1)
CAMERA = CameraParams(latency_steps=5, lat_offset_noise_m=0.005, heading_noise_rad=0.0005)
IMU = ImuParams(yaw_rate_noise_rps=0.001, yaw_rate_bias_rps=0.0005, lat_accel_noise_mps2=0.05)


def _run(scenario: Scenario, channel: str):
    """The scenario with the controller told the plant's truth (controller_config_for)."""
    config = controller_config_for(scenario)
    assert config.mpc == ROAD
    summary, emulator, _ = run_pair(scenario, channel, keep_series=False, config=config)
    return summary, emulator.record, config


def _road(name: str, **kw) -> Scenario:
    return Scenario(name, model="nonlinear", vehicle="bmw_320i", eps=EPS, camera=CAMERA, imu=IMU, **kw)


@pytest.mark.parametrize("speed", [10.0, 20.0, 30.0])
def test_the_default_holds_a_bend_at_3_mps2_on_the_nonlinear_plant(speed):
    kappa = 3.0 / speed**2
    scenario = _road(
        f"bend{speed:g}",
        duration_s=15.0,
        speed=((0.0, speed),),
        road=(Segment(2.0 * speed, 0.0), Segment(20.0 * speed, kappa)),
    )
    summary, record, config = _run(scenario, f"env-bend-{speed:g}")
    assert record.dropouts == 0 and summary["frames"]["lost_commands"] == 0
    assert record.limit_violations == 0
    # Judged at the speed the controller was told (limit_violations); the tyres
    # of the nonlinear plant slow the car a little in the bend, where the limit is looser.
    assert summary["max_abs_steer_rad"] <= config.mpc.angle_limit_at(BMW_320I, 0.99 * speed) + TOLERANCE_RAD
    # A step into the bend, a curvature the limit just holds: off by up to a
    # metre on the way in (as measured: 0.6-1.0 m), then back on the lane.
    assert record.max_unflagged_error_m <= 1.2
    assert record.final_error_m <= 0.05
    assert summary["max_eyL_error_m"] < 3.5


@pytest.mark.parametrize(
    ("model", "speed", "heading"),
    [("linear", 30.0, 0.0), ("nonlinear", 30.0, 0.0), ("nonlinear", 10.0, 0.0), ("nonlinear", 40.0, -0.05)],
)
def test_a_start_1_5_m_off_the_lane_converges_without_leaving_it(model, speed, heading):
    # (Heading 0.05 rad further away at 30 m/s is 1.5 m/s towards the edge:
    # no steer within 3.5 m/s^2 turns that round inside the lane; README.)
    scenario = replace(
        _road(f"offset-{model}", duration_s=12.0, speed=((0.0, speed),)),
        model=model,
        initial_offset_m=1.5,
        initial_heading_rad=heading,  # 0, or towards the centre
    )
    summary, record, _ = _run(scenario, f"env-offset-{model}-{speed:g}")
    assert record.dropouts == 0 and record.limit_violations == 0
    assert summary["max_eyL_error_m"] < 3.5  # at the look-ahead point: 2 m at the start, the heading first
    assert record.max_cg_error_m <= 1.75  # the car's centre never beyond the lane's edge
    assert record.final_error_m <= 0.05


@pytest.mark.parametrize(("speed", "offset", "heading"), [(15.0, 1.5, 0.10), (30.0, 1.0, -0.10), (40.0, 1.5, 0.10)])
def test_told_the_truth_a_start_past_the_envelopes_heading_is_engaged_and_brought_back(speed, offset, heading):
    # Beyond the envelope's 0.05 rad the car may leave its lane before it is
    # turned round, but it must be steered: with innovation gates tight for
    # the model's error, the filter blamed its sound sensors and the
    # controller stayed INIT (issue 22; at 30 and 40 m/s here, and on the
    # linear plant it ended 30 and 42 m off).
    scenario = replace(
        _road(f"past-{speed:g}", duration_s=10.0, speed=((0.0, speed),)),
        initial_offset_m=offset,
        initial_heading_rad=heading,
    )
    summary, record, _ = _run(scenario, f"env-past-{speed:g}")
    assert record.dropouts == 0 and record.limit_violations == 0
    assert record.active_status_frames / summary["controller"]["status_frames"] > 0.9
    assert record.final_error_m <= 0.05


@pytest.mark.parametrize(
    ("start", "end", "kappa", "requests"),
    [
        # Down across the whole schedule with a lane change on the way (the case).
        (35.0, 8.0, 0.0, (Request(5.0, 3.5, 4.0),)),
        # Up in the envelope's tightest bend at 35 m/s: the angle limit tightens
        # with the speed, under a steer that holds the bend.
        (8.0, 35.0, 3.0 / 35.0**2, ()),
        # Down in it: on the nonlinear plant braking moves load to the front
        # axle and the car oversteers, a_y and Vx r part (the IMU's plausibility
        # check let go here at 2 m/s^2 of tolerance).
        (35.0, 8.0, 3.0 / 35.0**2, ()),
    ],
    ids=["down-lane-change", "up-in-a-bend", "down-in-a-bend"],
)
def test_a_speed_ramp_across_the_schedule_steps_the_steer_no_more_than_the_rate_limit(start, end, kappa, requests):
    scenario = _road(
        f"ramp{start:g}",
        duration_s=16.0,
        speed=((0.0, start), (2.0, start), (12.0, end)),
        road=(Segment(50.0, 0.0), Segment(1000.0, kappa)),
        requests=requests,
    )
    summary, record, config = _run(scenario, f"env-ramp-{start:g}")
    assert record.dropouts == 0 and summary["frames"]["lost_commands"] == 0
    assert record.max_steer_step_rad <= config.mpc.du_max_rad + TOLERANCE_RAD
    assert record.limit_violations == 0  # the angle limit too, as it moves with the speed
    assert record.final_error_m <= 0.1


def test_mpc_config_keeps_the_papers_limits_by_default():
    assert MpcConfig(horizon=ROAD.horizon).rate_max_rps == 0.07


@pytest.mark.parametrize(
    ("speed", "offset", "heading"),
    [(15.0, 0.0, 0.10), (40.0, 0.0, 0.06), (30.0, 1.0, -0.10), (10.0, 0.0, 0.20), (5.0, 1.5, 0.30)],
)
def test_a_start_at_a_heading_is_engaged_at_once_and_no_sound_sensor_is_blamed(speed, offset, heading):
    """Issue 22's starts, with the truth hidden (the default configuration):
    the filter started with the car not moving off its lane, left its gate,
    blamed the fault-free camera and IMU (reasons 9 and 25) and stayed INIT,
    7-30 m off at the end. (campaigns/starts.toml measures the whole class.)"""
    scenario = replace(
        _road(f"start{speed:g}", duration_s=8.0, speed=((0.0, speed),), road=(Segment(2000.0, 0.0),)),
        initial_offset_m=offset,
        initial_heading_rad=heading,
    )
    config = simulation_config(ControllerConfig())
    _, emulator, _ = run_pair(scenario, f"start-{speed:g}-{heading:g}", keep_series=True, config=config)
    record = emulator.record
    states = sorted(record.status_log.items())
    first_active = next(step for step, (state, _, _) in states if state == F.ControllerState.ACTIVE)
    assert first_active * 0.01 <= 0.3
    assert {reason for _, (_, reason, _) in states} <= {0, REASON_EPS_NOT_READY}
    assert record.dropouts == 0 and record.limit_violations == 0
    assert record.final_error_m <= 0.1


def _tool(name: str):
    import importlib.util

    path = Path(__file__).parents[1] / "tools" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_roads_summary_counts_the_runs_off_and_their_warnings(tmp_path, capsys):
    tool = _tool("roads_summary")
    columns = ("axis.clothoid", "axis.lane_change", "axis.told", "passed", "max_unflagged_eyL_error_m",
               "max_cg_error_m", "limit_violations", "dropouts", "diverged", "takeover_lead_s")  # fmt: skip
    runs = (("0", "0", "online", "false", "0.4", "2.0", "3", "0", "false", "0.25"),
            ("0", "0", "online", "false", "0.6", "1.0", "0", "1", "false", "-0.1"),
            ("0", "0", "online", "true", "0.1", "0.2", "0", "0", "false", ""))  # fmt: skip
    (tmp_path / "results.csv").write_text("\n".join(",".join(r) for r in (columns, *runs)) + "\n")
    assert tool.main(["roads", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "| curvature steps | no | online | 3 | 1 | 0.60 | 2.00 | 1 | 1 | 0 |" in out
    assert "| curvature steps | no | online | 2 of 3 | 1 | 1 | 0 | 0.25 / 0.25 |" in out
    assert tool.main(["nothing", str(tmp_path)]) == 2
    assert tool.main(["roads", str(tmp_path / "missing")]) == 2
    assert "error:" in capsys.readouterr().err


def test_a_reverse_curve_step_costs_what_the_latency_and_the_limits_bound_and_the_loop_comes_near_it():
    """campaigns/roads.toml's reverse curve entered as a curvature step at
    20 m/s and 2.5 m/s^2, the truth hidden, against the least any steer within
    the stated limits and the loop's latency could do (tools/reverse_curve_bound.py):
    above it (else the bound is wrong) and within 1.7 times it (measured 1.59)."""
    import tomllib

    from hil.campaign.spec import load_campaign

    tool = _tool("reverse_curve_bound")
    no_preview = tool.bound(20.0, 2.5, BMW_320I, SEDAN, preview=False)
    assert tool.bound(20.0, 2.5, BMW_320I, SEDAN, preview=True) < 0.1 * no_preview  # seeing the road ahead
    assert tool.bound(20.0, 3.0, BMW_320I, SEDAN, preview=False) > no_preview  # a tighter bend costs more
    want = {"told": "online", "v": 20, "clothoid": 0, "a_lat": 2.5, "lane_change": 0, "scenario.model": "linear"}
    campaign = Path(__file__).parents[1] / "campaigns" / "roads.toml"
    spec = next(r for r in load_campaign(str(campaign)).runs() if r.axes == want)
    scenario = scenario_from_dict(spec.scenario, spec.scenario["name"])
    config = config_from_dict(tomllib.loads(spec.controller))
    _, emulator, _ = run_pair(scenario, "reverse-step", keep_series=False, config=config)
    measured = emulator.record.max_cg_error_m
    assert no_preview <= measured <= 1.7 * no_preview
    assert emulator.record.max_unflagged_error_m <= 0.5  # flagged: the take-over warning came
