"""The plant under hostile input: files, scenario keys, fault values and
command-line options that are wrong in every way we could think of. Each must
end in ``error: ...`` naming what is wrong (exit status 2), before anything
runs, never in a traceback or a crash mid-run."""

from pathlib import Path

import pytest

from hil.tables import ConfigError
from plant.cli import main as plant_main
from plant.scenario import load_scenario


def scenario_file(tmp_path, text: str) -> Path:
    path = tmp_path / "s.toml"
    path.write_text(text)
    return path


def plant_error(capsys, *argv: str) -> str:
    """Run ``plant`` expecting a user error; its stderr."""
    assert plant_main(list(argv)) == 2
    captured = capsys.readouterr()
    assert captured.err.startswith("error: ") and "Traceback" not in captured.err
    return captured.err


# -- files ---------------------------------------------------------------------


def test_a_scenario_file_that_is_a_directory_is_a_user_error(tmp_path, capsys):
    folder = tmp_path / "s.toml"
    folder.mkdir()
    assert "is a directory" in plant_error(capsys, "run", "--scenario", str(folder))


def test_a_scenario_file_that_is_not_utf8_is_a_user_error(tmp_path, capsys):
    path = tmp_path / "s.toml"
    path.write_bytes(b"\xff\xfeduration_s = 5\n")
    assert "not UTF-8" in plant_error(capsys, "run", "--scenario", str(path))


def test_an_unreadable_scenario_file_is_a_user_error(tmp_path, monkeypatch):
    # Faked: the tests may run as root, who can read a file of mode 000.
    path = scenario_file(tmp_path, "duration_s = 5\n")

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(Path, "open", refuse)
    with pytest.raises(ConfigError, match="cannot read it: Permission denied"):
        load_scenario(str(path))


# -- outputs: checked before the run, so that no run's results are lost --------

RUN = ("run", "--interface", "virtual", "--channel", "plant-inputs", "--duration", "0.05")


@pytest.mark.parametrize("option", ["--json", "--series", "--log"])
def test_an_output_that_is_a_directory_is_refused_before_the_run(tmp_path, capsys, option):
    folder = tmp_path / ("out.log" if option == "--log" else "out")
    folder.mkdir()
    assert plant_main([*RUN, option, str(folder)]) == 2
    captured = capsys.readouterr()
    assert captured.err == f"error: cannot write {folder} ({option}): it is a directory\n"
    assert captured.out == ""  # refused before the run, not after it


@pytest.mark.parametrize("option", ["--json", "--series"])
def test_an_output_that_cannot_be_written_is_refused_before_the_run(capsys, option):
    unwritable = Path("/proc/version")  # exists, and not even root may write it
    if not unwritable.exists():
        pytest.skip("needs Linux's /proc")
    assert plant_main([*RUN, option, str(unwritable)]) == 2
    captured = capsys.readouterr()
    assert captured.err.startswith(f"error: cannot write {unwritable} ({option}): ") and captured.out == ""
    assert unwritable.read_text()  # untouched


def test_the_writability_check_leaves_no_file_behind_and_truncates_nothing(tmp_path, capsys):
    existing = tmp_path / "old.json"
    existing.write_text("keep me")
    missing = tmp_path / "new.csv"
    # The check passes; the run then fails for another reason (no such bus).
    err = plant_error(capsys, "run", "--interface", "no-such-bus", "--json", str(existing), "--series", str(missing))
    assert "unknown CAN interface" in err
    assert existing.read_text() == "keep me" and not missing.exists()


def test_two_outputs_on_one_file_are_refused(tmp_path, capsys):
    same = tmp_path / "out.txt"
    err = plant_error(capsys, *RUN, "--json", str(same), "--series", str(tmp_path / "." / "out.txt"))
    assert "--series and --json are the same file" in err


def test_an_output_over_an_input_is_refused(tmp_path, capsys):
    scenario = scenario_file(tmp_path, "duration_s = 1\n")
    err = plant_error(capsys, *RUN, "--scenario", str(scenario), "--json", str(scenario))
    assert "--json would overwrite the scenario file" in err
    assert scenario.read_text() == "duration_s = 1\n"


def test_an_output_that_fails_after_the_run_keeps_the_others(tmp_path, capsys, monkeypatch):
    from plant.record import RunRecord

    def disk_full(self, path):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(RunRecord, "write_series", disk_full)
    summary = tmp_path / "s.json"
    err = plant_error(capsys, *RUN, "--json", str(summary), "--series", str(tmp_path / "s.csv"))
    assert "cannot write" in err and "No space left on device" in err
    assert '"scenario": "lane_change"' in summary.read_text()


# -- fault values: refused at parse time, not mid-run --------------------------


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ("delay@1+1:value=nan", "value must be finite, got nan"),
        ("driver_torque@1+1:value=inf", "value must be finite, got inf"),
        ("out_of_range@1+1:value=-inf", "value must be finite, got -inf"),
        ("delay@1+1:value=0", r"delay: value must be a whole number of periods in 1\.\.100, got 0"),
        ("delay@1+1:value=-3", "delay: value must be a whole number"),
        ("delay@1+1:value=2.5", "delay: value must be a whole number"),
        ("delay@1+1:value=1e9", "delay: value must be a whole number"),
        ("counter_skip@1+1:value=0", r"counter_skip: value must be a whole number in 1\.\.15"),
        ("counter_skip@1+1:value=16", "counter_skip: value must be a whole number in 1..15"),
        ("flood@1+1:value=1e6", r"flood: value must be a whole number of frames per period in 1\.\.2000"),
        ("flood@1+1:value=0.5", "flood: value must be a whole number of frames"),
        ("loss@1+1:value=3", "loss takes no value"),
        ("nan@1+1:value=1", "nan takes no value"),
        ("bias@1+1:message=IMU", "bias: needs a value, the offset in the signal's unit"),
        ("loss@1+1:rate=nan", "rate must be in"),
        ("loss@inf+1", "start must be"),
        ("loss@1+nan", "duration must be positive"),
    ],
)
def test_a_fault_value_that_would_crash_the_run_is_refused(spec, match):
    from hil.errors import UserError
    from plant.faults import parse_fault

    with pytest.raises(UserError, match=match):
        parse_fault(spec)


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        (
            "driver_torque@0+1:value=50",
            r"driver_torque: value 50 Nm is outside EPS_STATUS_DriverTorque's range \[-20, 20\]",
        ),
        ("out_of_range@0+1:value=1e9", r"out_of_range: value 1e\+09 is beyond what CAM_LANE_LatOffsetLA can carry"),
        ("out_of_range@0+1:value=-5,message=VEH_SPEED", "beyond what VEH_SPEED_Speed can carry"),
        ("out_of_range@0+1:value=1", r"value 1 is inside CAM_LANE_LatOffsetLA's range \[-10, 10\]: not a fault"),
        ("bias@0+1:value=3,message=IMU", r"bias: an offset of 3 is more than IMU_YawRate's whole range \[-1.3, 1.3\]"),
    ],
)
def test_a_fault_value_beyond_its_signal_is_refused_before_the_run(capsys, spec, match):
    import re

    err = plant_error(capsys, *RUN, "--fault", spec)
    assert re.search(match, err), err
    assert capsys.readouterr().out == ""


def test_a_bad_fault_value_in_a_scenario_file_names_the_fault(tmp_path):
    path = scenario_file(
        tmp_path,
        'faults = [{kind = "loss", start_s = 1, duration_s = 1},\n'
        '          {kind = "delay", start_s = 2, duration_s = 1, value = nan}]\n',
    )
    with pytest.raises(ConfigError, match=r"faults\[1\]: fault delay: value must be finite, got nan"):
        load_scenario(str(path))


def test_the_largest_values_allowed_still_run(tmp_path, capsys):
    faults = ["delay@0+0.05:value=100", "counter_skip@0+0.05:value=15", "flood@0+0.02:value=2000",
              "driver_torque@0+0.05:value=-20", "out_of_range@0+0.05:value=32,message=LAT_REQUEST"]  # fmt: skip
    assert plant_main([*RUN, *(f"--fault={f}" for f in faults)]) == 0
    assert "fault flood" in capsys.readouterr().out


# -- scenario keys: every one, as an adversary would set it --------------------

BAD_SCENARIO_KEYS = [
    ("lookahead_m = -1", r"lookahead_m must be in 0\.\.50 m, got -1"),
    ("lookahead_m = nan", "lookahead_m must be in 0..50 m, got nan"),
    ("lookahead_m = inf", "lookahead_m must be in 0..50 m, got inf"),
    ("seed = -1", "seed must be an integer >= 0, got -1"),
    ("seed = 1.5", "seed must be an integer"),
    ("road = []", "road needs at least one segment"),
    ("road = [{length_m = nan, curvature_1pm = 0}]", r"road\[0\]: road segment length must be positive"),
    ("road = [{length_m = 1e12, curvature_1pm = 0}]", "road must be at most 432 km long"),
    ("road = {length_m = 100}", "road must be a list of tables"),
    ("speed = []", "speed needs at least one point"),
    ("speed = [{t_s = nan, speed_mps = 30}]", r"speed\[0\]\.t_s must be finite and >= 0 s, got nan"),
    ("speed = [{t_s = -1, speed_mps = 30}]", r"speed\[0\]\.t_s must be finite and >= 0 s, got -1"),
    (
        "speed = [{t_s = 0, speed_mps = 30}, {t_s = 5, speed_mps = nan}]",
        r"speed\[1\]\.speed_mps must be in 1\.\.60 m/s",
    ),
    ("speed = [{t_s = 5, speed_mps = 30}, {t_s = 1, speed_mps = 20}]", r"speed\[1\]\.t_s is before speed\[0\]"),
    ("requests = [{t_s = nan, target_m = 1, duration_s = 3}]", r"requests\[0\]\.t_s must be finite and >= 0 s"),
    ("requests = [{t_s = inf, target_m = 1, duration_s = 3}]", r"requests\[0\]\.t_s must be finite"),
    ("requests = [{t_s = 1, target_m = nan, duration_s = 3}]", r"requests\[0\]\.target_m must be in -10\.\.10 m"),
    ("requests = [{t_s = 1, target_m = 1, duration_s = nan}]", r"requests\[0\]\.duration_s must be in 0\.01\.\.60 s"),
    ("requests = [{t_s = 1, target_m = 1, duration_s = 100}]", r"requests\[0\]\.duration_s must be in 0\.01\.\.60 s"),
    ("requests = [{t_s = 1, target_m = 1, duration_s = 0.001}]", r"requests\[0\]\.duration_s must be in 0\.01"),
    (
        "requests = [{t_s = 1, target_m = 1, duration_s = 3}, {t_s = 1, target_m = 2, duration_s = 3}]",
        r"requests\[1\]\.t_s repeats requests\[0\]'s",
    ),
    ("camera = 3", "camera must be a table"),
    ("[camera]\nlatency_steps = -1", r"\[camera\] latency_steps must be a whole number in 0\.\.50, got -1"),
    ("[camera]\nlatency_steps = 1.5", "camera.latency_steps must be an integer"),
    ("[camera]\nlat_offset_noise_m = nan", r"\[camera\] lat_offset_noise_m must be in 0\.\.9\.9 m, got nan"),
    ("[camera]\nlat_offset_noise_m = -0.1", r"\[camera\] lat_offset_noise_m must be in 0\.\.9\.9 m"),
    ("[camera]\nheading_noise_rad = inf", r"\[camera\] heading_noise_rad must be in 0\.\.0\.59 rad"),
    ("[imu]\nyaw_rate_noise_rps = -1", r"\[imu\] yaw_rate_noise_rps must be in 0\.\.1\.29 rad/s"),
    ("[imu]\nyaw_rate_bias_rps = nan", r"\[imu\] yaw_rate_bias_rps must be in -1\.29\.\.1\.29 rad/s"),
    ("[imu]\nyaw_rate_bias_rps = 5", r"\[imu\] yaw_rate_bias_rps must be in -1\.29\.\.1\.29 rad/s"),
    ("[imu]\nlat_accel_noise_mps2 = 1e300", r"\[imu\] lat_accel_noise_mps2 must be in 0\.\.19\.9 m/s\^2"),
    ("[eps]\ntau_s = nan", r"\[eps\] tau_s must be in 0\.\.1 s, got nan"),
    ("[eps]\ntau_s = inf", r"\[eps\] tau_s must be in 0\.\.1 s"),
    ("[eps]\ntau_s = -0.1", r"\[eps\] tau_s must be in 0\.\.1 s"),
    ("[eps]\nrate_limit_rps = nan", r"\[eps\] rate_limit_rps must be positive \(inf: no limit\), got nan"),
    ("[eps]\nrate_limit_rps = 0", r"\[eps\] rate_limit_rps must be positive"),
    ("[eps]\ndead_time_steps = -1", r"\[eps\] dead_time_steps must be a whole number in 0\.\.50"),
    ("[eps]\nstartup_steps = 1000000000", r"\[eps\] startup_steps must be a whole number in 0\.\.1000"),
    ("[eps]\ncommand_timeout_cycles = nan", r"\[eps\] command_timeout_cycles must be in 1\.\.20 cycles, got nan"),
    ("[eps]\ncommand_timeout_cycles = 0.5", r"\[eps\] command_timeout_cycles must be in 1\.\.20 cycles"),
    ("[eps]\ncommand_timeout_cycles = 1e6", r"\[eps\] command_timeout_cycles must be in 1\.\.20 cycles"),
]


@pytest.mark.parametrize(("text", "match"), BAD_SCENARIO_KEYS, ids=[t for t, _ in BAD_SCENARIO_KEYS])
def test_a_bad_scenario_key_is_an_error_naming_it(tmp_path, text, match):
    with pytest.raises(ConfigError, match=match):
        load_scenario(str(scenario_file(tmp_path, text + "\n")))


def test_a_bad_scenario_key_ends_in_an_error_on_the_command_line(tmp_path, capsys):
    path = scenario_file(tmp_path, "seed = -1\n")
    err = plant_error(capsys, "run", "--scenario", str(path))
    assert err == f"error: {path}: seed must be an integer >= 0, got -1\n"


def test_a_scenario_at_every_limit_runs(tmp_path):
    from hil.wire.matrix import CanMatrix
    from plant.emulator import Emulator

    path = scenario_file(
        tmp_path,
        "lookahead_m = 50\nseed = 9223372036854775807\nmodel = 'nonlinear'\n"
        "road = [{length_m = 0.1, curvature_1pm = 0.05}, {length_m = 1000, curvature_1pm = -0.05}]\n"
        "speed = [{t_s = 0, speed_mps = 60}, {t_s = 0, speed_mps = 1}]\n"
        "requests = [{t_s = 0, target_m = -10, duration_s = 0.01}, {t_s = 0.05, target_m = 10, duration_s = 60}]\n"
        "[camera]\nlatency_steps = 50\nlat_offset_noise_m = 9.9\nheading_noise_rad = 0.59\n"
        "[imu]\nyaw_rate_noise_rps = 1.29\nyaw_rate_bias_rps = -1.29\nlat_accel_noise_mps2 = 19.9\n"
        "[eps]\ntau_s = 1\nrate_limit_rps = inf\ndead_time_steps = 50\nstartup_steps = 1000\n"
        "command_timeout_cycles = 20\n",
    )
    emulator = Emulator(load_scenario(str(path)), CanMatrix())
    for _ in range(20):
        assert emulator.frames(lockstep=True)
        emulator.advance()


# -- command-line options ------------------------------------------------------


@pytest.mark.parametrize("value", ["nan", "inf", "-inf", "-1", "0", "1e300"])
@pytest.mark.parametrize(
    ("option", "bound"),
    [("--command-timeout", "(0, 60] s"), ("--startup-timeout", "(0, 3600] s"), ("--duration", "(0, 7200] s")],
)
def test_a_bad_time_option_is_refused_before_the_run(capsys, option, bound, value):
    err = plant_error(capsys, *RUN, f"{option}={value}")  # "-1" alone would read as an option
    assert err == f"error: {option} must be in {bound}, got {float(value):g}\n"


def test_a_bad_fault_option_names_the_fault(capsys):
    err = plant_error(capsys, *RUN, "--fault", "delay@1+1:value=nan")
    assert err.startswith("error: fault delay: value must be finite")


@pytest.mark.parametrize("argv", [["--duration", "abc"], ["--command-timeout", "1s"], ["--fault"]])
def test_an_option_of_the_wrong_type_is_refused_by_the_parser(capsys, argv):
    with pytest.raises(SystemExit) as exc:
        plant_main(["run", *argv])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "plant run: error: argument" in err and "Traceback" not in err


def test_a_speed_biased_to_a_standstill_mid_run_is_judged_not_a_crash(tmp_path, capsys):
    # VEH_SPEED stepped down to 0 (clamped to its range) while a command is
    # active: the plant judges that command's angle limit at a speed of 0.
    from hil.cli.main import main as hil_main

    path = scenario_file(tmp_path, "duration_s = 2\n")
    out = tmp_path / "s.json"
    fault = "bias@0.5+1:message=VEH_SPEED,value=-30"
    assert hil_main(["demo", "--in-process", "--scenario", str(path), "--fault", fault, "--json", str(out)]) == 0
    import json

    (report,) = json.loads(out.read_text())["faults"]
    assert report["kind"] == "bias" and report["detected"] and report["limit_violations"] == []
