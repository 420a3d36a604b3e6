"""Two processes in real time: ``hil run`` and ``plant run --realtime`` on
python-can's udp_multicast inside a network namespace of the test's own
(``hil bench --live --netns``), timed from the plant's side; and the pieces
of that measurement on a fabricated clock.

The live test's bounds are generous (it shares two cores with the rest of the
suite, and CI with other jobs): the figures worth quoting are in the README,
from ``hil bench --live``.
"""

import json
import shutil
import subprocess
import sys

import pytest

from hil.cli.main import main
from hil.errors import UserError
from hil.tools.live import LiveOptions, check_network, lane_changes_toml, netns_command, network_devices
from plant.scenario import scenario_from_dict
from plant.timing import LinkTiming

US = 1_000
MS = 1_000_000


# -- the plant's timing figures, on a fabricated clock --------------------------------


def test_each_camera_frame_is_paired_with_the_first_eps_cmd_after_it():
    timing = LinkTiming(10 * MS)
    for k in range(100):
        t = k * 10 * MS
        timing.camera_sent(t)
        timing.command_received(t + 300 * US)
        timing.command_received(t + 400 * US)  # a second one in the same period: not an answer
    s = timing.summary()
    assert s["responses"] == 100 and s["unanswered_camera_frames"] == 0
    assert s["camera_to_eps_cmd_us"]["p50"] == 300.0 and s["camera_to_eps_cmd_us"]["max"] == 300.0


def test_a_camera_frame_without_an_answer_in_its_period_is_counted_and_the_gap_shows():
    timing = LinkTiming(10 * MS)
    for k in range(100):
        t = k * 10 * MS
        timing.camera_sent(t)
        if k != 50:
            timing.command_received(t + 500 * US)
    s = timing.summary()
    assert s["unanswered_camera_frames"] == 1 and s["responses"] == 99
    period = s["eps_cmd_period_ms"]
    assert period["max"] == pytest.approx(20.0) and period["min"] == pytest.approx(10.0)
    assert period["gaps_over_2_periods"] == 0  # exactly two periods is not over
    assert period["mean_within_3_percent"]  # 99 commands over 99 periods + one


def test_the_mean_period_outside_3_percent_is_flagged():
    timing = LinkTiming(10 * MS)
    for k in range(50):
        t = k * 11 * MS  # the loop runs at 91 Hz
        timing.camera_sent(t)
        timing.command_received(t + 200 * US)
    period = timing.summary()["eps_cmd_period_ms"]
    assert period["mean"] == pytest.approx(11.0) and not period["mean_within_3_percent"]


def test_commands_without_camera_frames_count_in_the_period_not_in_the_response():
    timing = LinkTiming(10 * MS)
    timing.camera_sent(0)
    timing.command_received(1 * MS)
    for k in range(1, 10):  # the camera is lost: the controller's timer ticks every 12 ms
        timing.command_received(1 * MS + k * 12 * MS)
    s = timing.summary()
    assert s["responses"] == 1 and s["camera_to_eps_cmd_us"]["p50"] == 1000.0
    assert s["eps_cmd_period_ms"]["mean"] == pytest.approx(12.0)


def test_no_figures_before_two_commands():
    timing = LinkTiming(10 * MS)
    timing.camera_sent(0)
    assert timing.summary() is None
    timing.command_received(100 * US)
    assert timing.summary() is None


# -- the command and its refusals ---------------------------------------------------


def test_the_bench_scenario_is_lane_changes_back_and_forth():
    import tomllib

    scenario = scenario_from_dict(tomllib.loads(lane_changes_toml(60.0)), "x")
    assert scenario.duration_s == 60.0
    assert [(r.t_s, r.target_m) for r in scenario.requests] == [(5.0, 3.5), (15.0, -3.5), (25.0, 3.5), (35.0, -3.5),
                                                                (45.0, 3.5), (55.0, -3.5)]  # fmt: skip


@pytest.mark.skipif(not network_devices(), reason="this namespace has loopback only")
def test_udp_multicast_is_refused_where_frames_could_reach_a_network(capsys):
    with pytest.raises(UserError, match="use --netns"):
        check_network(LiveOptions(interface="udp_multicast"))
    assert main(["bench", "--live", "--interface", "udp_multicast", "--duration", "2"]) == 2
    assert "error: udp_multicast here could send the frames to a network" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--live", "--duration", "1"], "--duration must be in"),
        (["--live", "--duration", "nan"], "--duration must be in"),
        (["--live", "--load", "-1"], "--load must be"),
        (["--live", "--priority", "100"], "--priority must be"),
        (["--live", "-n", "1000"], "--cycles not with --live"),
        (["--live", "--netns", "--interface", "socketcan"], "--netns runs on udp_multicast"),
        (["--duration", "30"], "--duration only with --live"),
        (["--netns"], "--netns only with --live"),
    ],
)
def test_bad_live_options_are_refused_before_anything_starts(argv, message, capsys):
    assert main(["bench", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_the_namespace_command_brings_up_loopback_with_a_multicast_route():
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        pytest.skip("no unshare or ip here")
    cmd = netns_command(["echo", "inside"])
    assert cmd[:2] == ["unshare", "--net"]
    script = cmd[cmd.index("-c") + 1]
    assert "ip link set lo up" in script and "ip route add 224.0.0.0/4 dev lo" in script


# -- the two processes, for real ------------------------------------------------------


def _netns_works() -> bool:
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return False
    probe = subprocess.run(netns_command(["true"]), capture_output=True, check=False)
    return probe.returncode == 0


@pytest.mark.live
def test_controller_and_plant_as_two_processes_in_real_time(tmp_path):
    if not _netns_works():
        pytest.skip("no network namespace may be made here (unshare --net needs CAP_SYS_ADMIN or user namespaces)")
    out = tmp_path / "live.json"
    run = subprocess.run(
        [sys.executable, "-m", "hil", "bench", "--live", "--netns", "--duration", "20", "--json", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert run.returncode == 0, run.stdout + run.stderr
    s = json.loads(out.read_text())
    assert s["interface"] == "udp_multicast" and s["duration_s"] == 20.0
    periods = 2000
    assert s["commands"] >= 0.98 * periods  # one EPS_CMD per camera frame, from the other process
    assert s["lost_commands"] <= 0.02 * periods
    assert s["unanswered_camera_frames"] <= 0.02 * periods
    assert s["deadline_misses"] <= 0.01 * periods
    assert s["eps_cmd_period_ms"]["mean_within_3_percent"], s["eps_cmd_period_ms"]
    assert s["eps_cmd_period_ms"]["max"] < 500.0  # a whole second without a command would be a stall
    response = s["camera_to_eps_cmd_us"]
    assert 0 < response["p50"] < 5_000, response  # the median answer well inside the 10 ms period
    assert response["p99"] < 10_000, response
    assert s["max_eyL_error_m"] < 0.5  # and it steered: four lane changes of 3.5 m
    # the plant's own summary, with the same figures in its words
    assert "camera frame to EPS_CMD" in run.stdout or "camera to EPS_CMD" in run.stdout
