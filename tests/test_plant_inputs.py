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
