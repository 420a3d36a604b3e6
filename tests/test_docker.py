"""The docker/ files cannot be built here (no Docker engine): keep them
consistent with the package by checking what they name."""

import re
import shlex
import tomllib
from pathlib import Path

import pytest

yaml = pytest.importorskip("yaml")

ROOT = Path(__file__).resolve().parents[1]
DOCKERFILE = (ROOT / "docker" / "Dockerfile").read_text()
COMPOSE = yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())


def instructions(name):
    return [line.split(None, 1)[1] for line in DOCKERFILE.splitlines() if line.startswith(name + " ")]


def test_every_copied_path_exists():
    for args in instructions("COPY"):
        *sources, _dest = shlex.split(args)
        for src in sources:
            assert (ROOT / src).exists(), src


def test_targets_named_by_compose_exist():
    stages = {m.group(1) for m in re.finditer(r"^FROM \S+ AS (\S+)$", DOCKERFILE, re.M)}
    for name, service in COMPOSE["services"].items():
        assert service["build"]["target"] in stages, name
        assert (ROOT / "docker" / service["build"]["context"] / service["build"]["dockerfile"]).is_file()
        assert service["network_mode"] == "host"


def test_entry_points_are_console_scripts_of_the_package():
    scripts = PYPROJECT["project"]["scripts"]
    for entry in instructions("ENTRYPOINT"):
        program = eval(entry)[0]  # JSON-form ENTRYPOINT ["hil", "run"]
        assert program in scripts


def test_the_plant_image_installs_the_plant_extra():
    assert "plant" in PYPROJECT["project"]["optional-dependencies"]
    assert 'pip install ".[plant]"' in DOCKERFILE


def test_commands_parse_with_the_real_parsers():
    from hil.cli.main import build_parser
    from plant.cli import build_parser as plant_parser

    controller_cmd = ["run", *eval(instructions("CMD")[-1])]
    args = build_parser().parse_args(controller_cmd)
    assert (ROOT / "docker" / "hil.toml").is_file() and str(args.config).endswith("docker/hil.toml")
    plant_parser().parse_args(["run", *COMPOSE["services"]["plant"]["command"]])
    plant_parser().parse_args(["run", *eval(instructions("CMD")[0])])
