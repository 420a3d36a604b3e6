import math
from dataclasses import replace

import numpy as np
import pytest

from hil.errors import UserError
from hil.tables import ConfigError
from hil.wire import frames as F
from hil.wire.codec import Codec
from hil.wire.matrix import CanMatrix
from plant.cli import main as plant_main
from plant.eps import ActuatorParams, Eps
from plant.road import Road, Segment
from plant.scenario import BUILTIN, load_scenario, scenario_from_dict, scenario_to_dict

MS = 1_000_000


@pytest.fixture(scope="module")
def matrix():
    return CanMatrix()


def test_builtin_scenarios_load():
    for name in BUILTIN:
        assert load_scenario(name).name == name


def test_unknown_scenario_is_a_clear_error():
    with pytest.raises(UserError, match="unknown scenario 'motorway'"):
        load_scenario("motorway")


def test_scenario_file(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(
        "duration_s = 5\nroad = [{length_m = 100, curvature_1pm = 0.001}]\n"
        "requests = [{t_s = 1, target_m = 1.0, duration_s = 3}]\n[eps]\ntau_s = 0.02\n"
    )
    s = load_scenario(str(path))
    assert s.name == "s" and s.duration_s == 5 and s.road == (Segment(100.0, 0.001),) and s.eps.tau_s == 0.02


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("colour = 1", "unknown key 'colour'"),
        ("model = 'hovercraft'", "model must be"),
        ("[eps]\ntau = 1", "unknown key 'eps.tau'"),
        ("road = [{length_m = 100}]", r"road\[0\] needs curvature_1pm"),
        ("road = [{length_m = 100, curvature_1pm = 0.5}]", "curvature must be within"),
        ("requests = [{t_s = 1, target_m = 50, duration_s = 3}]", "target_m"),
    ],
)
def test_bad_scenario_files_name_the_key(tmp_path, text, match):
    path = tmp_path / "s.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_scenario(str(path))


def test_road_projection_on_a_circle():
    road = Road((Segment(500.0, 0.01),))  # radius 100 m, turning left
    s = 100.0 * math.pi / 4  # 45 degrees round
    x, y = 100 * math.sin(math.pi / 4), 100 * (1 - math.cos(math.pi / 4))
    # A point 2 m outside (to the right of) the circle.
    r = 102.0
    px, py = r * math.sin(math.pi / 4), 100 - r * math.cos(math.pi / 4)
    s_hat, offset, heading = road.project(px, py, s_guess=70.0)
    assert s_hat == pytest.approx(s, abs=0.2)
    assert offset == pytest.approx(-2.0, abs=0.01)
    assert heading == pytest.approx(math.pi / 4, abs=1e-3)
    assert (x, y) == pytest.approx((road.x[int(s / 0.25)], road.y[int(s / 0.25)]), abs=0.2)


def test_a_transition_curve_turns_the_heading_as_a_clothoid_does_and_round_trips_through_a_file(tmp_path):
    # The curvature linear from 0 to 0.01 over 200 m: the heading at its end is
    # half of a circle's of the end curvature, kappa L / 2 (1 rad); then a
    # reverse clothoid back through 0 to -0.01.
    road = Road((Segment(200.0, 0.0, 0.01), Segment(400.0, 0.01, -0.01)))
    end = int(200.0 / 0.25)
    assert road.curvature_at(100.0) == pytest.approx(0.005, abs=1e-4)
    assert road.theta[end] == pytest.approx(0.01 * 200.0 / 2, rel=1e-3)
    assert road.curvature_at(400.0) == pytest.approx(0.0, abs=1e-4)  # the reverse curve's inflexion
    assert road.theta[-1] == pytest.approx(1.0, rel=1e-3)  # symmetric: back to the heading it had at 200 m
    scenario = replace(BUILTIN["lane_change"], road=road.segments)
    path = tmp_path / "clothoid.toml"
    path.write_text(
        "road = [{length_m = 200, curvature_1pm = 0.0, end_curvature_1pm = 0.01},"
        " {length_m = 400, curvature_1pm = 0.01, end_curvature_1pm = -0.01}]\n"
    )
    assert load_scenario(str(path)).road == scenario.road
    assert scenario_from_dict(scenario_to_dict(scenario), "x").road == scenario.road
    assert "end_curvature_1pm" not in scenario_to_dict(BUILTIN["lane_change"])["road"][0]
    with pytest.raises(ValueError, match=r"road end_curvature must be within"):
        Segment(10.0, 0.0, 0.08)
    for bad in (False, True, "0.01"):
        with pytest.raises(ValueError, match=r"must be a number"):
            Segment(10.0, 0.0, bad)
        with pytest.raises(ValueError, match=r"must be a number"):
            Segment(10.0, bad)
    numpy_made = Segment(10.0, np.float32(0.01), np.int64(0))
    assert type(numpy_made.curvature_1pm) is float and numpy_made.end_curvature_1pm == 0.0
    with pytest.raises(ConfigError, match=r"road\[0\]\.end_curvature_1pm"):
        scenario_from_dict({"road": [{"length_m": 10.0, "curvature_1pm": 0.0, "end_curvature_1pm": "x"}]}, "x")


def eps_rig(matrix, **params):
    return Eps(ActuatorParams(startup_steps=0, **params), matrix["EPS_CMD"].cycle_ns, 0.01), Codec(matrix)


def test_eps_follows_an_active_command(matrix):
    eps, codec = eps_rig(matrix)
    eps.on_command(codec.decode(*codec.encode(F.SteerCommand(0.005, True))), 0)
    eps.step(0)
    assert eps.angle == pytest.approx(0.005, abs=1e-6) and eps.state is F.EpsState.ACTIVE


def test_eps_times_out_a_silent_controller_instead_of_freezing(matrix):
    eps, codec = eps_rig(matrix)
    for k in range(10):
        eps.on_command(codec.decode(*codec.encode(F.SteerCommand(0.005, True))), k * 10 * MS)
        eps.step(k * 10 * MS)
    for k in range(10, 15):  # the controller died
        eps.step(k * 10 * MS)
    assert eps.state is F.EpsState.READY and not eps.following
    assert eps.angle == 0.0


def test_eps_dead_time_lag_and_rate_limit(matrix):
    eps, codec = eps_rig(matrix, dead_time_steps=2, tau_s=0.05, rate_limit_rps=0.2)
    angles = []
    for k in range(30):
        eps.on_command(codec.decode(*codec.encode(F.SteerCommand(0.007, True))), k * 10 * MS)
        eps.step(k * 10 * MS)
        angles.append(eps.angle)
    assert angles[0] == angles[1] == 0.0  # dead time
    assert np.all(np.diff(angles) <= 0.2 * 0.01 + 1e-12)  # rate limit
    assert 0 < angles[5] < 0.007 and angles[-1] == pytest.approx(0.007, abs=2e-4)  # lag


def test_plant_cli_help_and_errors(capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        plant_main(["run", "--help"])
    assert exc.value.code == 0
    assert plant_main(["run", "--scenario", "nowhere"]) == 2
    assert "error: unknown scenario" in capsys.readouterr().err
    assert plant_main(["run", "--log", str(tmp_path / "x.txt"), "--interface", "virtual"]) == 2
    assert "a CAN log must end in" in capsys.readouterr().err
    assert plant_main(["run", "--interface", "no-such-bus"]) == 2
    assert "unknown CAN interface 'no-such-bus'" in capsys.readouterr().err


def test_fault_specs_parse_and_bad_ones_are_named():
    from plant.faults import Fault, parse_fault

    assert parse_fault("loss@10+0.5:message=IMU,rate=0.3") == Fault("loss", 10.0, 0.5, "IMU", 0.3)
    assert parse_fault("driver_torque@1+2:value=4").value == 4.0
    for spec, match in [
        ("meteor@1+1", "unknown fault kind 'meteor'"),
        ("loss@x+1", "expected KIND@START"),
        ("loss@1+1:colour=red", "unknown option 'colour'"),
        ("loss@1+0", "duration must be positive"),
        ("loss@1+1:message=EPS_CMD", "message must be one of"),
        ("loss@1+1:rate=2", "rate must be in"),
    ]:
        with pytest.raises(UserError, match=match):
            parse_fault(spec)


def test_faults_in_a_scenario_file(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text('faults = [{kind = "delay", start_s = 2, duration_s = 1, value = 4}]\n')
    (fault,) = load_scenario(str(path)).faults
    assert (fault.kind, fault.start_s, fault.value) == ("delay", 2.0, 4.0)
    path.write_text('faults = [{kind = "delay", start_s = 2}]\n')
    with pytest.raises(ConfigError, match=r"faults\[0\] needs duration_s"):
        load_scenario(str(path))


def test_plant_json_reports_each_fault(tmp_path):
    from hil.cli.main import main as hil_main

    out = tmp_path / "s.json"
    assert (
        hil_main(["demo", "--scenario", str(write_short(tmp_path)), "--fault", "loss@1+0.2", "--json", str(out)]) == 0
    )
    import json

    (report,) = json.loads(out.read_text())["faults"]
    assert report["kind"] == "loss" and report["detected"] and report["detection_latency_s"] <= 0.02
    assert set(report) >= {"safe_command_latency_s", "max_abs_steer_rad", "max_steer_step_rad", "limit_violations"}


def write_short(tmp_path):
    path = tmp_path / "short.toml"
    path.write_text("duration_s = 3\n")
    return path
