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
