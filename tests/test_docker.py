"""The docker/ files cannot be built here (no Docker engine): keep them
consistent with the package by checking what they name, and (``-m network``,
needs PyPI) that every runtime dependency installs on an aarch64 gateway."""

import re
import shlex
import subprocess
import sys
import tarfile
import tomllib
import urllib.error
import urllib.request
from pathlib import Path

import pytest
from packaging.requirements import Requirement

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
        # SocketCAN interfaces live in the host's network namespace; a campaign's cluster needs none.
        if "campaign" in service.get("profiles", ()):
            assert service["build"]["target"] == "campaign" and "network_mode" not in service
        else:
            assert service["network_mode"] == "host"


def test_the_campaign_services_run_a_dask_scheduler_and_workers_that_find_it():
    scheduler, worker = COMPOSE["services"]["scheduler"], COMPOSE["services"]["worker"]
    assert scheduler["command"][0] == "scheduler" and "8786:8786" in scheduler["ports"]
    assert worker["command"][:2] == ["worker", "tcp://scheduler:8786"] and "scheduler" in worker["depends_on"]
    assert eval(instructions("ENTRYPOINT")[1]) == ["dask"]
    assert 'pip install --no-index --find-links=/wheels "hil[plant,sweep]"' in runs("campaign")
    extras = PYPROJECT["project"]["optional-dependencies"]["sweep"]
    assert any(r.startswith("distributed") for r in extras)  # what provides the `dask scheduler/worker` commands


def test_entry_points_are_console_scripts_of_the_package_or_of_dask():
    from importlib.metadata import entry_points

    scripts = set(PYPROJECT["project"]["scripts"])
    dask = {e.name for e in entry_points(group="console_scripts") if e.name == "dask"}  # installed by the sweep extra
    assert dask == {"dask"}
    for entry in instructions("ENTRYPOINT"):
        program = eval(entry)[0]  # JSON-form ENTRYPOINT ["hil", "run"]
        assert program in scripts | dask


def stages() -> dict[str, list[str]]:
    """The Dockerfile's instructions per stage name (continuation lines joined)."""
    text = re.sub(r"\\\n\s*", " ", DOCKERFILE)
    result, current = {}, None
    for line in text.splitlines():
        m = re.match(r"FROM (\S+) AS (\S+)$", line)
        if m:
            current = result.setdefault(m.group(2), [f"FROM {m.group(1)}"])
        elif line and not line.startswith("#") and current is not None:
            current.append(line)
    return result


def runs(stage: str) -> str:
    return " ".join(line for line in stages()[stage] if line.startswith("RUN "))


def test_the_build_stage_has_a_compiler_and_builds_wheels_of_everything():
    build = runs("build")
    assert re.search(r"apt-get install .*\bgcc\b", build) and "libc6-dev" in build  # autosar-e2e is C
    assert "Python.h" in build  # the headers are checked, not assumed
    assert 'pip wheel --wheel-dir /wheels ".[plant,sweep]"' in build  # the package, its deps, the extras


@pytest.mark.parametrize(
    "target, requirement", [("controller", "hil"), ("plant", '"hil[plant]"'), ("campaign", '"hil[plant,sweep]"')]
)
def test_the_runtime_images_install_only_the_built_wheels_and_have_no_compiler(target, requirement):
    chain = stages()[target] + stages()["base"]
    assert stages()["base"][0] == "FROM python:3.11-slim" and stages()[target][0] == "FROM base"
    installs = runs(target)
    assert "--mount=type=bind,from=build,source=/wheels,target=/wheels" in installs  # no wheels left in a layer
    assert f"pip install --no-index --find-links=/wheels {requirement}" in installs
    assert not any("apt-get" in line or "gcc" in line for line in chain)


def test_absolute_paths_in_the_commands_are_copied_into_the_image():
    # The installed package does not carry dbc/ (pip installs only hil and plant): the
    # image must, and the commands must name it there.
    named = [eval(instructions("CMD")[0])[-1], COMPOSE["services"]["plant"]["command"][-1]]
    named.append(tomllib.loads((ROOT / "docker" / "hil.toml").read_text())["dbc"])
    assert "/app/dbc/hil.dbc" in named[:2] and all(path.startswith("/app/") for path in named)
    copied = {shlex.split(line)[-1].removeprefix("./") for line in stages()["base"] if line.startswith("COPY ")}
    for path in named:
        relative = path.removeprefix("/app/")
        assert (ROOT / relative).is_file(), path
        assert any(relative == c or relative.startswith(c.rstrip("/") + "/") for c in copied), path


def test_commands_parse_with_the_real_parsers():
    from hil.cli.main import build_parser
    from plant.cli import build_parser as plant_parser

    controller_cmd = ["run", *eval(instructions("CMD")[-1])]
    args = build_parser().parse_args(controller_cmd)
    assert (ROOT / "docker" / "hil.toml").is_file() and str(args.config).endswith("docker/hil.toml")
    plant_parser().parse_args(["run", *COMPOSE["services"]["plant"]["command"]])
    plant_parser().parse_args(["run", *eval(instructions("CMD")[0])])


# --- installable on an aarch64 gateway (needs PyPI) ---------------------------------------------------

AARCH64 = ["--platform", "manylinux2014_aarch64", "--python-version", "3.11", "--implementation", "cp"]
# Published with x86_64 wheels only: compiled in the Dockerfile's build stage on aarch64.
BUILT_FROM_SOURCE = {"autosar-e2e"}
RUNTIME = [Requirement(r) for r in PYPROJECT["project"]["dependencies"]] + [
    Requirement(r) for extra in ("plant", "sweep") for r in PYPROJECT["project"]["optional-dependencies"][extra]
]


@pytest.fixture(scope="module")
def pypi():
    try:
        urllib.request.urlopen("https://pypi.org/simple/pip/", timeout=15).close()
    except (urllib.error.URLError, OSError) as err:
        pytest.skip(f"PyPI cannot be reached: {err}")


def pip_download(*args: str, dest: Path) -> list[Path]:
    cmd = [sys.executable, "-m", "pip", "download", "--quiet", "--disable-pip-version-check", "-d", str(dest), *args]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, f"{' '.join(args)}:\n{done.stderr[-2000:]}"
    return sorted(dest.iterdir())


def wheel_platforms(path: Path) -> set[str]:
    return set(path.name.removesuffix(".whl").split("-")[-1].split("."))


@pytest.mark.network
def test_every_wheel_only_runtime_dependency_resolves_to_aarch64_wheels(pypi, tmp_path):
    # With their own dependencies (bitstruct, wrapt, pyyaml, ...): nothing left to compile.
    wheel_only = [str(r) for r in RUNTIME if r.name not in BUILT_FROM_SOURCE]
    files = pip_download("--only-binary=:all:", *AARCH64, *wheel_only, dest=tmp_path)
    names = {f.name.split("-")[0].lower().replace("_", "-") for f in files}
    assert {r.name.lower() for r in RUNTIME} - BUILT_FROM_SOURCE <= names
    for f in files:
        assert f.suffix == ".whl"
        platforms = wheel_platforms(f)
        assert platforms == {"any"} or all("aarch64" in p for p in platforms), f.name


@pytest.mark.network
@pytest.mark.parametrize("name", sorted(BUILT_FROM_SOURCE))
def test_what_must_be_built_has_an_sdist_and_its_build_tools_have_aarch64_wheels(pypi, tmp_path, name):
    (requirement,) = [r for r in RUNTIME if r.name == name]
    (sdist,) = pip_download("--no-binary", name, "--no-deps", str(requirement), dest=tmp_path / "sdist")
    assert sdist.name.endswith(".tar.gz")
    with tarfile.open(sdist) as tar:
        top = tar.getnames()[0].split("/")[0]
        project = tomllib.loads(tar.extractfile(f"{top}/pyproject.toml").read().decode())
        cmake = tar.extractfile(f"{top}/CMakeLists.txt").read().decode()
    assert "LANGUAGES C)" in cmake  # C only: gcc in the build stage suffices, no g++
    # What pip installs to build it, on the gateway: the backend, and the cmake and
    # ninja that scikit-build-core asks for when the image has none.
    tools = project["build-system"]["requires"]
    if project["build-system"]["build-backend"].startswith("scikit_build_core"):
        skbuild = project["tool"]["scikit-build"]
        tools += [f"cmake{skbuild['cmake']['version']}", "ninja"]
        if "setuptools_scm" in skbuild.get("metadata", {}).get("version", {}).get("provider", ""):
            tools.append("setuptools-scm")
    for f in pip_download("--only-binary=:all:", *AARCH64, *tools, dest=tmp_path / "tools"):
        platforms = wheel_platforms(f)
        assert platforms == {"any"} or all("aarch64" in p for p in platforms), f.name


def test_the_authenticated_configuration_loads_and_the_auth_services_use_it():
    from hil.config.settings import load_config

    config = load_config(ROOT / "docker" / "hil_secoc.toml")
    assert str(config.dbc) == "/app/dbc/hil_secoc.dbc" and config.bus["fd"] is True
    assert str(config.secoc.key_file).startswith("/etc/hil/") and str(config.secoc.freshness_file).startswith("/var/")
    controller, plant = COMPOSE["services"]["controller-auth"], COMPOSE["services"]["plant-auth"]
    assert controller["command"] == ["--config", "/app/docker/hil_secoc.toml"]
    assert {"/app/dbc/hil_secoc.dbc", "--keys", "--freshness"} <= set(plant["command"])
    mounted = {v.split(":")[1] for v in controller["volumes"]}
    assert (
        config.secoc.key_file.parent.as_posix() in mounted and config.secoc.freshness_file.parent.as_posix() in mounted
    )
