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
from hil.tools.live import check_network, lane_changes_toml, netns_command, network_devices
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


def test_a_backlog_is_timed_as_it_happened_first_in_first_out():
    timing = LinkTiming(10 * MS)
    for k in range(10):
        timing.camera_sent(k * 10 * MS)
        if k not in (4, 5):
            timing.command_received(k * 10 * MS + 300 * US)
        if k == 5:  # the controller was stalled: frames 4 and 5 answered now, back to back
            timing.command_received(k * 10 * MS + 7 * MS)
            timing.command_received(k * 10 * MS + 7 * MS + 200 * US)
    s = timing.summary()
    assert s["responses"] == 10 and s["unanswered_camera_frames"] == 0
    assert s["camera_to_eps_cmd_us"]["max"] == 17_000.0  # frame 4's answer, 17 ms late
    assert s["responses_over_a_period"] == 1


def test_a_camera_frame_never_answered_expires_and_the_gap_shows():
    timing = LinkTiming(10 * MS)
    for k in range(100):
        t = k * 10 * MS
        timing.camera_sent(t)
        if k != 50:
            timing.command_received(t + 500 * US)
    s = timing.summary()
    assert s["unanswered_camera_frames"] == 1 and s["responses"] == 99
    # the next answer is timed against the unanswered frame, then the queue re-aligns
    assert s["responses_over_a_period"] == 1 and s["camera_to_eps_cmd_us"]["max"] == 10_500.0
    assert s["camera_to_eps_cmd_us"]["p90"] == 500.0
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


def test_a_backlog_then_a_refused_frame_re_aligns_after_two_answers():
    timing = LinkTiming(10 * MS)
    answers = {k: [k * 10 * MS + 300 * US] for k in range(20)}
    answers[4] = []  # stalled...
    answers[5] = [5 * 10 * MS + 6 * MS]  # ...frame 4 answered late, frame 5 refused as too early
    for k in range(20):
        timing.camera_sent(k * 10 * MS)
        for t in answers[k]:
            timing.command_received(t)
    s = timing.summary()
    assert s["unanswered_camera_frames"] == 1 and s["responses"] == 19
    assert sorted(timing.response_ns)[-2:] == [300 * US, 16_000 * US]  # frame 4's late answer, nothing mis-paired
    assert s["camera_to_eps_cmd_us"]["p50"] == 300.0


def test_commands_without_camera_frames_count_in_the_period_not_in_the_response():
    timing = LinkTiming(10 * MS)
    timing.camera_sent(0)
    timing.command_received(1 * MS)
    for k in range(1, 10):  # the camera is lost: the controller's timer ticks every 12 ms
        timing.command_received(1 * MS + k * 12 * MS)
    s = timing.summary()
    assert s["responses"] == 1 and s["camera_to_eps_cmd_us"]["p50"] == 1000.0
    assert s["eps_cmd_period_ms"]["mean"] == pytest.approx(12.0)


def test_no_figures_before_two_commands_and_no_response_figures_without_answers():
    timing = LinkTiming(10 * MS)
    timing.camera_sent(0)
    assert timing.summary() is None
    timing.command_received(100 * US)
    assert timing.summary() is None
    only_timer = LinkTiming(10 * MS)
    for k in range(5):
        only_timer.command_received(k * 12 * MS)
    s = only_timer.summary()
    assert s["camera_to_eps_cmd_us"] is None and s["eps_cmd_period_ms"]["mean"] == pytest.approx(12.0)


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
        check_network({"interface": "udp_multicast"})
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
        (["--duration", "20"], "--duration only with --live"),
        (["--load", "0"], "--load only with --live"),
        (["--netns"], "--netns only with --live"),
        (["--live", "--plant", "linear"], "--plant not with --live"),
        (["--live", "--interface", "virtual"], "virtual bus does not cross processes"),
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
    # Loaded without SCHED_FIFO, 5 minutes here lost 2.4 % of the commands with a p99 of 10 ms
    # (README): the bounds leave room for CI's shared cores.
    assert s["commands"] >= 0.9 * periods  # one EPS_CMD per camera frame, from the other process
    assert s["lost_commands"] <= 0.1 * periods
    assert s["unanswered_camera_frames"] <= 0.1 * periods
    assert s["deadline_misses"] <= 0.05 * periods
    # One EPS_CMD per camera frame: the mean period near 10 ms. The report flags 3 %; a plant
    # process starved on loaded cores sent its frames 3.5 % slow once (make test under load).
    period = s["eps_cmd_period_ms"]
    assert abs(period["mean"] - period["nominal"]) <= 0.1 * period["nominal"], period
    assert s["eps_cmd_period_ms"]["max"] < 1000.0  # a whole second without a command would be a stall
    response = s["camera_to_eps_cmd_us"]
    assert 0 < response["p50"] < 5_000, response  # the median answer well inside the 10 ms period
    assert response["p99"] < 50_000, response
    assert s["max_eyL_error_m"] < 0.5  # and it steered: four lane changes of 3.5 m
    assert "camera to EPS_CMD" in run.stdout and "EPS_CMD period: mean" in run.stdout
