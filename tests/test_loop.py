"""Plant and controller together over python-can's virtual bus, in lock-step."""

from dataclasses import replace

import numpy as np
import pytest

from hil.control.presets import PAPER_CASES
from hil.tools.closed_loop import PAPER_EXPERIMENT, case_summary, simulate
from hil.tools.pairing import controller_config_for, run_in_process, run_pair
from plant.scenario import load_scenario


@pytest.fixture(scope="module")
def lane_change_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    scenario = load_scenario("lane_change")
    config = replace(controller_config_for(scenario), mpc=PAPER_CASES["A"])  # the paper's, to compare with it
    return run_in_process(scenario, out, channel="test-loop-1", config=config)


def test_linear_lockstep_matches_hil_paper_case_a(lane_change_run):
    summary, _ = lane_change_run
    paper = case_summary(PAPER_CASES["A"], simulate(PAPER_EXPERIMENT, PAPER_CASES["A"]))
    # Through CAN the state is estimated from quantised frames and the
    # manoeuvre is known from its request on, not before: close, not equal.
    assert summary["rms_eyL_error_m"] == pytest.approx(paper["rms_eyL_error_m"], rel=0.05)
    assert summary["max_eyL_error_m"] == pytest.approx(paper["max_eyL_error_m"], rel=0.05)
    assert summary["max_abs_steer_rad"] == pytest.approx(paper["max_abs_steer_rad"], abs=1e-6)
    assert summary["frames"]["lost_commands"] == 0
    assert summary["frames"]["commands"] == 3000


def test_every_cycle_reports_its_time(lane_change_run):
    summary, _ = lane_change_run
    ctl = summary["controller"]
    assert ctl["status_frames"] >= 2999
    assert 0 < ctl["cycle_us"]["p50"] <= ctl["cycle_us"]["max"]


def test_the_time_series_follows_the_reference(lane_change_run):
    _, series = lane_change_run
    data = np.genfromtxt(series, delimiter=",", names=True)
    assert len(data) == 3000
    assert data["e_yL_m"][-1] == pytest.approx(-3.5, abs=0.01)
    assert np.abs(data["e_yL_ref_m"] - data["e_yL_m"]).max() < 0.15


def test_the_can_log_is_readable_by_python_can(lane_change_run, tmp_path):
    import can

    summary, series = lane_change_run
    frames = list(can.LogReader(str(series.parent / "demo.log")))
    assert len(frames) >= summary["frames"]["sent"]
    assert {f.arbitration_id for f in frames} >= {0x100, 0x120, 0x130, 0x140, 0x150, 0x180, 0x200, 0x7F0}


def test_the_can_log_names_one_channel_for_the_one_bus(lane_change_run):
    import can

    _, series = lane_change_run
    channels = {f.channel for f in can.LogReader(str(series.parent / "demo.log"))}
    assert channels == {"test-loop-1"}  # the controller's frames and the plant's alike


def test_lockstep_is_deterministic():
    scenario = replace(load_scenario("lane_change"), duration_s=12.0)
    a, sa = run_in_process(scenario, None, channel="test-loop-2")
    b, sb = run_in_process(scenario, None, channel="test-loop-3")
    assert a["rms_eyL_error_m"] == b["rms_eyL_error_m"]
    assert sa.read_text() == sb.read_text()


def test_nonlinear_plant_with_latencies_tracks_the_curvy_road():
    scenario = replace(load_scenario("curvy_road"), duration_s=20.0)
    summary, _ = run_in_process(scenario, None, channel="test-loop-4")
    assert summary["rms_eyL_error_m"] < 0.05
    assert summary["max_eyL_error_m"] < 0.2
    assert controller_config_for(scenario).estimator.actuator_latency_steps == 6


def test_bench_replays_a_recorded_can_log(lane_change_run):
    import can

    from hil.tools.bench import WARM_UP_CYCLES, run_bench

    _, series = lane_change_run
    log = series.parent / "demo.log"
    result = run_bench(100_000, log=log)
    # One cycle per camera frame of the log: 3000, and one more for each time the
    # plant repeated step 0 because the controller was slow to answer (a loaded machine).
    cameras = sum(1 for msg in can.LogReader(str(log)) if msg.arbitration_id == 0x120)
    assert 3000 <= cameras <= 3010
    assert result.cycles == cameras - WARM_UP_CYCLES
    assert result.iterations.max() > 0  # the replayed frames made the controller solve
    summary = result.summary()  # no timing bound: a loaded machine may make any cycle late
    assert summary["cycle_us"]["p50"] > 0 and summary["piqp_alone_us"]["p50"] > 0
    assert 0 <= summary["deadline_misses"] <= result.cycles


def test_bench_refuses_a_log_that_is_too_short(tmp_path):
    from hil.errors import UserError
    from hil.tools.bench import run_bench

    path = tmp_path / "short.log"
    path.write_text("(0.000000) vcan0 120#0000000000000000 R\n")
    with pytest.raises(UserError, match="camera frames; at least"):
        run_bench(1000, log=path)


def test_real_time_mode_paces_itself_and_the_commands_keep_up():
    # Real time on a shared machine: generous bounds only (the timing itself is hil bench's).
    # With both cores kept busy by other processes 2 to 9 of 300 were lost; a quarter may be.
    scenario = replace(load_scenario("lane_change"), duration_s=3.0)
    summary, _, service = run_pair(scenario, "realtime", lockstep=False)
    assert summary["frames"]["lost_commands"] <= 75  # of 300 periods
    assert summary["frames"]["commands"] >= 225
    assert summary["max_eyL_error_m"] < 0.05
    assert service.stats.cycles >= 225 and service.stats.send_errors == 0
