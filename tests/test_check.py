"""`hil check` and the start-up check of `hil run`: a configuration shown to
diverge is refused before it steers; the default passes."""

import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from hil.config.settings import ControllerConfig
from hil.control.presets import PAPER_CASES
from hil.tools.check import CheckFailed, check_speed, startup_check, startup_speeds

ROOT = Path(__file__).resolve().parents[1]
#: The paper's preset with a steer limit a real car needs, and the paper's rate
#: limit (0.07 rad/s): measured, the car ends 100 m and more off the road.
DIVERGING = '[mpc]\npreset = "A"\nu_max_rad = 0.1\n'


def diverging() -> ControllerConfig:
    return replace(ControllerConfig(), mpc=replace(PAPER_CASES["A"], u_max_rad=0.1))


def hil(*args, timeout=300) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "hil", *args], capture_output=True, text=True, env=env,
                          timeout=timeout)  # fmt: skip


def test_the_default_passes_at_the_ends_of_its_schedule_and_the_diverging_one_fails():
    for speed in (5.0, 40.0):
        result = check_speed(ControllerConfig(), speed)
        assert result.ok, result.failure()
        assert result.rho < 1.0 and result.dead_steps >= 2
    bad = check_speed(diverging(), 30.0)
    assert not bad.ok and bad.rho < 1.0  # stable unconstrained: the limits make it diverge
    offset = bad.corners[0]
    assert offset.name == "offset" and offset.max_error_m > 50
    assert "offset run goes" in bad.failure()


def test_the_startup_check_names_the_speed_and_the_case():
    assert list(startup_speeds(ControllerConfig())) == [5.0, 17.0, 28.0, 40.0]
    assert all(r.ok for r in startup_check(ControllerConfig()))
    with pytest.raises(CheckFailed, match=r"at 17 m/s the offset run goes \d+\.\d+ m off"):
        startup_check(diverging())


def test_hil_check_exits_0_on_the_default_and_1_on_a_diverging_configuration(tmp_path):
    r = hil("check", "--json", str(tmp_path / "ok.json"))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "36 of 36 speeds pass" in r.stdout
    (tmp_path / "bad.toml").write_text(DIVERGING)
    r = hil("check", "--config", str(tmp_path / "bad.toml"))
    assert r.returncode == 1, r.stdout + r.stderr
    assert "FAIL: the offset run goes" in r.stdout and "speeds pass; fails at" in r.stdout
    (tmp_path / "broken.toml").write_text("[mpc]\nu_max_rad = -1\n")
    r = hil("check", "--config", str(tmp_path / "broken.toml"))
    assert r.returncode == 2 and r.stderr.startswith("error: ") and "u_max_rad" in r.stderr


def test_hil_run_refuses_a_diverging_configuration_unless_told_and_then_warns(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(DIVERGING)
    bus = ["--interface", "virtual", "--channel", "check-test", "--max-cycles", "0"]
    r = hil("run", "--config", str(bad), *bus)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "error: the configuration fails the stability check at 17 m/s the offset run" in r.stderr
    r = hil("run", "--config", str(bad), *bus, "--allow-failing-check")
    assert r.returncode == 0, r.stderr
    assert "WARNING hil.cli.run: starting although the configuration fails the stability check" in r.stderr
    allowed = tmp_path / "allowed.toml"
    allowed.write_text(DIVERGING + "\n[check]\nallow_failing = true\n")
    r = hil("run", "--config", str(allowed), *bus)
    assert r.returncode == 0 and "WARNING" in r.stderr and "stability check" in r.stderr
    r = hil("run", *bus)  # the default: checked, and it passes
    assert r.returncode == 0 and "stability check passed at 5, 17, 28, 40 m/s" in r.stderr


def test_the_envelope_campaign_drives_the_envelope_hil_check_takes_its_corners_from():
    """One definition (hil/control/envelope.py): the campaign file is held to it."""
    from hil.campaign.spec import load_campaign
    from hil.control.envelope import ENVELOPE, tightest_curvature

    campaign = load_campaign(ROOT / "campaigns" / "envelope.toml")
    axes = {a.path: a.values for a in campaign.axes}
    assert min(axes["v"]) == ENVELOPE.speed_min_mps and max(axes["v"]) == ENVELOPE.speed_max_mps
    assert set(axes["scenario.requests[0].duration_s"]) == set(ENVELOPE.lane_change_s)
    assert {s * 10 for s in axes["scenario.camera.latency_steps"]} == {1e3 * t for t in ENVELOPE.camera_latency_s}
    assert set(axes["scenario.model"]) == {"linear", "nonlinear"}
    runs = campaign.runs()
    # A lane change in every bend but the tightest, which is already at the lateral-acceleration limit.
    targets = {abs(r.scenario["requests"][0]["target_m"]) for r in runs if r.axes["bend"] < 1.0}
    assert targets == {ENVELOPE.lane_change_m}
    for r in runs:  # the tightest bend at each speed is the envelope's
        if r.axes["bend"] == 1.0:
            assert r.scenario["road"][1]["curvature_1pm"] == pytest.approx(tightest_curvature(r.axes["v"]))
