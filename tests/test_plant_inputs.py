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
    assert captured.err == f"error: cannot write {folder}: it is a directory\n"
    assert captured.out == ""  # refused before the run, not after it


@pytest.mark.parametrize("option", ["--json", "--series"])
def test_an_output_that_cannot_be_written_is_refused_before_the_run(capsys, option):
    unwritable = Path("/proc/version")  # exists, and not even root may write it
    if not unwritable.exists():
        pytest.skip("needs Linux's /proc")
    assert plant_main([*RUN, option, str(unwritable)]) == 2
    captured = capsys.readouterr()
    assert captured.err.startswith(f"error: cannot write {unwritable}: ") and captured.out == ""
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
    from plant.emulator import Emulator

    def disk_full(self, path):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Emulator, "write_series", disk_full)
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
        ("driver_torque@0+1:value=50", r"driver_torque: value 50 Nm is outside EPS_STATUS_DriverTorque's range \[-20, 20\]"),
        ("out_of_range@0+1:value=1e9", r"out_of_range: value 1e\+09 is beyond what CAM_LANE_LatOffsetLA can carry"),
        ("out_of_range@0+1:value=-5,message=VEH_SPEED", "beyond what VEH_SPEED_Speed can carry"),
        ("out_of_range@0+1:value=1", r"value 1 is inside CAM_LANE_LatOffsetLA's range \[-10, 10\]: not a fault"),
    ],
)
def test_a_fault_value_beyond_its_signal_is_refused_before_the_run(capsys, spec, match):
    import re

    err = plant_error(capsys, *RUN, "--fault", spec)
    assert re.search(match, err), err
    assert capsys.readouterr().out == ""


def test_a_bad_fault_value_in_a_scenario_file_names_the_fault(tmp_path):
    path = scenario_file(tmp_path, 'faults = [{kind = "loss", start_s = 1, duration_s = 1}, {kind = "delay", start_s = 2, duration_s = 1, value = nan}]\n')
    with pytest.raises(ConfigError, match=r"faults\[1\]: fault delay: value must be finite, got nan"):
        load_scenario(str(path))


def test_the_largest_values_allowed_still_run(tmp_path, capsys):
    faults = ["delay@0+0.05:value=100", "counter_skip@0+0.05:value=15", "flood@0+0.02:value=2000",
              "driver_torque@0+0.05:value=-20", "out_of_range@0+0.05:value=32,message=LAT_REQUEST"]  # fmt: skip
    assert plant_main([*RUN, *(f"--fault={f}" for f in faults)]) == 0
    assert "fault flood" in capsys.readouterr().out
