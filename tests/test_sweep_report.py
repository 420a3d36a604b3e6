"""``hil sweep report DIR``: the page, its images and the replay files of the
failed runs; checked in a real headless browser too."""

import html
import json
import math
import os
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from hil.campaign import report
from hil.campaign.engine import run_campaign
from hil.campaign.spec import campaign_from_dict, load_campaign
from hil.campaign.store import Results, read_results
from hil.cli.main import main
from hil.config.settings import dump_config, load_config
from hil.errors import UserError
from plant.scenario import load_scenario, scenario_to_dict

ROOT = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
FAULT = "loss@1+0.3:message=IMU"

#: Four short closed-loop runs with the paper's preset A: at 15 m/s the lane
#: change overshoots, and with the IMU lost the controller drops out of ACTIVE;
#: only 30 m/s without the fault passes.
REAL = f"""
name = "tiny"
time_limit_s = 60
[controller]
mpc.preset = "A"
[scenario]
base = "lane_change"
duration_s = 3
requests = [{{t_s = 0.5, target_m = -1.0, duration_s = 2.0}}]
[axes]
"scenario.speed[0].speed_mps" = [15, 30]
faults = ["", "{FAULT}"]
[criteria]
lane = {{figure = "max_eyL_error_m", max = 0.3}}
steady = {{figure = "dropouts", max = 0}}
"""


def _campaign_file(folder: Path, text: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "campaign.toml"
    path.write_text(textwrap.dedent(text))
    return path


def _sweep(tmp: Path, text: str, run=None) -> Path:
    campaign = load_campaign(_campaign_file(tmp / "src", text))
    out = tmp / "out"
    kwargs = {"run": run} if run is not None else {}
    run_campaign(campaign, out, client=None, progress=False, **kwargs)
    return out


@pytest.fixture(scope="module")
def real(tmp_path_factory):
    """A results directory of real runs, and its report."""
    out = _sweep(tmp_path_factory.mktemp("real"), REAL)
    report.write_report(out)
    return out


def _page(out: Path) -> str:
    return (out / "report" / "index.html").read_text()


def _failed_rows(out: Path) -> list[dict]:
    return [r for r in read_results(out).to_pylist() if r["status"] != "ok" or not r["passed"]]


def _command(page: str, key: str) -> list[str]:
    found = re.search(rf"<pre class=\"command\">(hil demo [^<]*/{key}/[^<]*)</pre>", page)
    assert found, f"no replay command for {key}"
    return html.unescape(found.group(1)).split()


# -- the page and its files -------------------------------------------------------


def test_the_page_names_every_failed_runs_replay_command(real):
    failed, page = _failed_rows(real), _page(real)
    assert [(r["axis.scenario.speed[0].speed_mps"], r["axis.faults"]) for r in failed] == [
        (15, ""),
        (15, FAULT),
        (30, FAULT),
    ]
    for row in failed:
        folder = (real / "report" / "failed" / row["key"]).resolve()
        expected = f"--scenario {folder}/scenario.toml --config {folder}/controller.toml"
        assert " ".join(_command(page, row["key"])) == f"hil demo --in-process {expected}"


def test_the_replay_files_are_the_runs_scenario_and_controller(real):
    specs = {s.key: s for s in load_campaign(real / "campaign.toml").runs()}
    for row in _failed_rows(real):
        folder = real / "report" / "failed" / row["key"]
        spec = specs[row["key"]]
        assert scenario_to_dict(load_scenario(str(folder / "scenario.toml"))) == spec.scenario
        assert dump_config(load_config(folder / "controller.toml")) == spec.controller
    passed = {r["key"] for r in read_results(real).to_pylist() if r["passed"]}
    assert passed and not passed & {p.name for p in (real / "report" / "failed").iterdir()}


def test_a_replayed_failed_run_gives_the_rows_lateral_error(real, tmp_path):
    row = next(r for r in _failed_rows(real) if r["axis.faults"] == FAULT)
    assert row["max_eyL_error_m"] > 0.01  # a match that says something
    command = _command(_page(real), row["key"])
    summary = tmp_path / "summary.json"
    done = subprocess.run(
        [sys.executable, "-m", "hil", *command[1:], "--json", str(summary)],
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads(summary.read_text())["max_eyL_error_m"] == pytest.approx(row["max_eyL_error_m"], abs=1e-9)


def test_the_header_counts_the_runs_and_names_the_criteria(real):
    page = _page(real)
    for term, value in [("runs", "4 "), ("passed", "1"), ("failed", "3"), ("errors", "0 ")]:
        assert re.search(rf"<dt>{term}</dt><dd>{value}", page), term
    assert "<td>steady</td><td>dropouts</td><td>≤ 0</td>" in page
    assert "<td>lane</td><td>max_eyL_error_m</td><td>≤ 0.3 m</td>" in page


def test_the_images_are_pngs_one_pass_share_for_two_axes(real):
    folder = real / "report"
    assert [p.name for p in sorted(folder.glob("pass-share-*.png"))] == ["pass-share-01.png"]
    for path in folder.glob("*.png"):
        assert path.read_bytes()[:8] == PNG_MAGIC
        assert imread(path).std() > 0.05, f"{path.name} is blank"
        assert f'<img src="{path.name}"' in _page(real)


# -- synthetic rows: a run function of our own ------------------------------------

SYNTHETIC = """
name = "made <up> & odd"
run = "empty"
[axes]
"scenario.speed[0].speed_mps" = [10, 20, 30]
"scenario.camera.latency_steps" = [0, 1]
faults = ["", "loss@1+0.3:message=IMU"]
[criteria]
lane = {figure = "max_eyL_error_m", max = 0.3}
"""
NASTY = '<script>alert("x")</script> & <b>'


def _made_up(spec) -> dict:
    """Errors at 10 m/s (with markup in the message); at 20 m/s the lane fails;
    one inf and one NaN among the detection latencies."""
    speed = spec.axes["scenario.speed[0].speed_mps"]
    if speed == 10 and spec.axes["faults"]:
        return {"key": spec.key, "status": "error", "error": NASTY, "figures": {}}
    error_m = 0.001 * speed + 0.01 * spec.axes["scenario.camera.latency_steps"]
    latency = {(20, 1): math.inf, (30, 1): math.nan}.get((speed, spec.axes["scenario.camera.latency_steps"]), 0.02)
    figures = {"max_eyL_error_m": error_m if speed != 20 else 0.5 + error_m, "max_detection_latency_s": latency}
    return {"key": spec.key, "status": "ok", "error": "", "figures": figures}


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    out = _sweep(tmp_path_factory.mktemp("synthetic"), SYNTHETIC, run=_made_up)
    paths = report.write_report(out)
    return out, paths


def test_every_value_is_escaped(synthetic):
    page = _page(synthetic[0])
    assert "<script>alert" not in page and "<b>" not in page and "<up>" not in page
    assert html.escape(NASTY) in page
    assert "made &lt;up&gt; &amp; odd" in page
    assert page.count("<script>") == 1  # the page's own, counting the images


def test_the_worst_runs_are_errors_then_failed_by_their_lateral_error(synthetic):
    out = synthetic[0]
    section = _page(out).split('<section id="worst">')[1].split("</section>")[0]
    shown = re.findall(r"<tr><td>(\d+)</td><td>([0-9a-f]{16})</td><td>([^<]*)</td>", section)
    assert len(shown) == report.WORST
    verdicts = [v for _, _, v in shown]
    assert verdicts[:2] == ["error", "error"] and verdicts[2:6] == ["failed: lane"] * 4
    rows = {r["key"]: r for r in read_results(out).to_pylist()}
    failed_m = [rows[k]["max_eyL_error_m"] for _, k, _ in shown[2:6]]
    assert failed_m == sorted(failed_m, reverse=True)


def test_inf_and_nan_are_counted_not_plotted(synthetic):
    page = _page(synthetic[0])
    assert "max_detection_latency_s (2 inf, 2 NaN, 2 runs lack it)" in page


def test_three_axes_give_three_pairs_and_the_paths_written(synthetic):
    out, paths = synthetic
    folder = out / "report"
    assert paths[0] == folder / "index.html"
    assert [p.name for p in sorted(folder.glob("pass-share-*.png"))] == [f"pass-share-0{i}.png" for i in (1, 2, 3)]
    failed = {p.parent.name for p in paths if p.name == "scenario.toml"}
    assert len(failed) == 4 + 2  # 20 m/s fails, 10 m/s with the fault errs
    assert set(paths) == {folder / "index.html", *folder.glob("*.png"), *folder.glob("failed/*/*.toml")}


def test_pairs_beyond_the_cap_are_said_to_be_left_out(synthetic, monkeypatch):
    monkeypatch.setattr(report, "MAX_PAIRS", 2)
    out = synthetic[0]
    try:
        report.write_report(out)
        assert len(list((out / "report").glob("pass-share-*.png"))) == 2
        assert "3 pairs of axes: shown are the first 2" in _page(out)
    finally:
        monkeypatch.undo()
        report.write_report(out)


def test_replays_beyond_the_cap_are_said_to_be_left_out(synthetic, monkeypatch):
    monkeypatch.setattr(report, "MAX_REPLAYS", 3)
    out = synthetic[0]
    try:
        report.write_report(out)
        assert len(list((out / "report" / "failed").iterdir())) == 3
        assert "6 failed or errored runs: the first 3 by index are here" in _page(out)
    finally:
        monkeypatch.undo()
        report.write_report(out)


def _axes_campaign(tmp: Path, axes: str) -> Path:
    text = f'name = "n"\nrun = "empty"\n[axes]\n{axes}\n[criteria]\nlane = {{figure = "max_eyL_error_m", max = 0.3}}\n'
    return _sweep(tmp, text, run=_made_up_by_index)


def _made_up_by_index(spec) -> dict:
    return {"key": spec.key, "status": "ok", "error": "", "figures": {"max_eyL_error_m": 0.2 * spec.index}}


def test_one_axis_gives_a_strip(tmp_path):
    out = _axes_campaign(tmp_path, '"scenario.speed[0].speed_mps" = [10, 20, 30]')
    report.write_report(out)
    strip = imread(out / "report" / "pass-share-01.png")
    assert strip.shape[1] > strip.shape[0]
    assert not (out / "report" / "pass-share-02.png").exists()


def test_a_run_whose_point_changed_since_gets_no_replay_files(tmp_path):
    out = _axes_campaign(tmp_path, '"scenario.speed[0].speed_mps" = [10, 20, 30]')
    (out / "campaign.toml").write_text((out / "campaign.toml").read_text().replace("30]", "35]"))
    report.write_report(out)
    assert "now gives this point the key" in _page(out)
    assert not (out / "report" / "failed").exists()


def test_no_axes_no_share_images(tmp_path):
    out = _axes_campaign(tmp_path, "")
    report.write_report(out)
    assert not list((out / "report").glob("pass-share-*.png"))
    assert "No axes" in _page(out)


def test_a_second_report_drops_what_the_first_left(real):
    stale = real / "report" / "failed" / "0123456789abcdef"
    stale.mkdir()
    (real / "report" / "pass-share-99.png").write_bytes(PNG_MAGIC)
    report.write_report(real)
    assert not stale.exists() and not (real / "report" / "pass-share-99.png").exists()


# -- what is not there ------------------------------------------------------------


def test_a_missing_directory_is_a_user_error(tmp_path, capsys):
    with pytest.raises(UserError, match="no such directory"):
        report.write_report(tmp_path / "nothing")
    assert main(["sweep", "report", str(tmp_path / "nothing")]) == 2
    assert "error: " in capsys.readouterr().err


def test_a_directory_without_results_is_a_user_error(tmp_path):
    with pytest.raises(UserError, match="holds no campaign results"):
        report.write_report(tmp_path)


def test_a_row_cut_short_is_a_user_error_that_says_how_to_repair(real, tmp_path):
    copy = shutil.copytree(real, tmp_path / "copy")
    with open(copy / "results.csv", "a") as fh:
        fh.write("0123456789abcdef,9,15")
    with pytest.raises(UserError, match="--resume"):
        report.write_report(copy)


def test_results_without_rows_give_a_page_that_says_no_runs(tmp_path):
    campaign = campaign_from_dict({"name": "none yet", "run": "empty", "axes": {"faults": [""]}})
    with Results(tmp_path, campaign, resume=False):
        pass
    assert report.write_report(tmp_path) == [tmp_path / "report" / "index.html"]
    assert 'id="no-runs"' in _page(tmp_path)


def _relative_base_campaign(tmp_path) -> Path:
    src = tmp_path / "src"
    src.mkdir()
    (src / "base.toml").write_text('name = "based"\nduration_s = 3\n')
    axes = '"scenario.speed[0].speed_mps" = [10, 20]'
    text = f'name = "moved"\nrun = "empty"\n[scenario]\nbase = "base.toml"\n[axes]\n{axes}\n'
    text += '[criteria]\nlane = {figure = "max_eyL_error_m", max = 0.1}\n'
    return _sweep(tmp_path, text, run=_made_up_by_index)


def test_a_base_scenario_relative_to_the_campaign_file_resolves_beside_the_results(tmp_path):
    out = _relative_base_campaign(tmp_path)
    report.write_report(out)
    assert "hil demo --in-process" in _page(out)
    assert any((out / "report" / "failed").glob("*/scenario.toml"))


def test_a_campaign_that_no_longer_loads_still_gets_its_page(tmp_path):
    """The base scenario the campaign named is gone since the run."""
    out = _relative_base_campaign(tmp_path)
    (tmp_path / "src" / "base.toml").unlink()
    report.write_report(out)
    page = _page(out)
    assert "does not load" in page and "base.toml" in page and "no replay files" in page.lower()
    assert "<h1>Campaign moved</h1>" in page and "<td>lane</td><td>?</td>" in page
    assert not (out / "report" / "failed").exists()
    assert "hil demo" not in page


# -- in a real browser ------------------------------------------------------------


def _chromium() -> str:
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    if found is None:
        pytest.fail("no chromium on this host: `make setup` installs it (apt-get install chromium)")
    return found


def _browse(tmp_path: Path, page: Path, *args: str) -> subprocess.CompletedProcess:
    profile = tmp_path / "profile"
    command = [
        _chromium(), "--headless", "--no-sandbox", "--disable-gpu", f"--user-data-dir={profile}",
        "--virtual-time-budget=10000", *args, page.resolve().as_uri(),
    ]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, timeout=60)  # run() kills it on the timeout
    assert done.returncode == 0, done.stderr[-2000:]
    return done


def _images_loaded(tmp_path: Path, page: Path) -> tuple[int, int]:
    """(images loaded, images) as the page's script counted them in the browser."""
    dom = _browse(tmp_path, page, "--dump-dom").stdout
    body = re.search(r"<body([^>]*)>", dom)
    assert body, dom[:500]
    images = re.search(r'data-images="(\d+)"', body.group(1))
    loaded = re.search(r'data-images-loaded="(\d+)"', body.group(1))
    assert images and loaded, f"the page's script did not run: {body.group(0)}"
    return int(loaded.group(1)), int(images.group(1))


def test_a_headless_browser_loads_every_image(real, tmp_path):
    loaded, images = _images_loaded(tmp_path, real / "report" / "index.html")
    assert loaded == images > 0


def test_the_browser_check_sees_an_image_missing(real, tmp_path):
    copy = shutil.copytree(real / "report", tmp_path / "report")
    (copy / "pass-share-01.png").unlink()
    loaded, images = _images_loaded(tmp_path, copy / "index.html")
    assert loaded == images - 1


def test_a_headless_browser_screenshot_is_not_blank(real, tmp_path):
    shot = tmp_path / "page.png"
    _browse(tmp_path, real / "report" / "index.html", f"--screenshot={shot}", "--window-size=1280,2000")
    pixels = imread(shot)
    assert pixels.shape[:2] == (2000, 1280)
    assert np.std(pixels[..., :3]) > 0.05
    assert len(np.unique(pixels[..., :3].reshape(-1, 3), axis=0)) > 50  # text, colours: a page, not a fill


def test_where_reports_only_the_runs_at_an_axis_value_into_its_own_folder(synthetic):
    out = synthetic[0]
    page, *_ = report.write_report(out, {"scenario.speed[0].speed_mps": "30"})
    assert page == out / "report-scenario.speed_0_.speed_mps=30" / "index.html"
    text = page.read_text()
    assert "only the runs with" in text and "scenario.speed[0].speed_mps = 30" in text
    assert re.search(r"<dt>runs</dt><dd>4\b", text), "the 4 runs at 30 m/s, not the 12"
    assert (out / "report" / "index.html").exists()  # the whole campaign's report is left alone
    with pytest.raises(UserError, match=r"--where speed: no such axis; the axes are scenario.speed\[0\]"):
        report.write_report(out, {"speed": "30"})
    with pytest.raises(UserError, match="no run has those values"):
        report.write_report(out, {"scenario.speed[0].speed_mps": "31"})


def test_where_on_the_command_line(synthetic, capsys):
    out = synthetic[0]
    assert main(["sweep", "report", str(out), "--where", "scenario.camera.latency_steps=1"]) == 0
    assert "report-scenario.camera.latency_steps=1" in capsys.readouterr().out
    assert main(["sweep", "report", str(out), "--where", "latency"]) == 2
    assert "error: --where latency: give AXIS=VALUE" in capsys.readouterr().err


def test_where_takes_a_flag_as_the_campaign_file_writes_it_and_refuses_an_axis_twice(tmp_path, capsys):
    campaign = """
name = "edges"
run = "empty"
[axes]
"controller.mpc.terminal" = [true, false]
"scenario.model" = ["linear", "nonlinear"]
[criteria]
lane = {figure = "max_eyL_error_m", max = 0.3}
"""
    made_up = lambda spec: {"key": spec.key, "status": "ok", "error": "", "figures": {"max_eyL_error_m": 0.1}}  # noqa: E731
    out = _sweep(tmp_path, campaign, run=made_up)
    assert report.write_report(out, {"controller.mpc.terminal": "true"})[0].exists()
    argv = ["sweep", "report", str(out), "--where", "scenario.model=linear", "--where", "scenario.model=nonlinear"]
    assert main(argv) == 2 and "is given twice" in capsys.readouterr().err


def test_where_with_a_long_value_writes_a_folder_of_a_legal_name(tmp_path):
    long = "x" * 240
    campaign = f"""
name = "long"
run = "empty"
[axes]
"scenario.name" = ["{long}", "short"]
[criteria]
lane = {{figure = "max_eyL_error_m", max = 0.3}}
"""
    made_up = lambda spec: {"key": spec.key, "status": "ok", "error": "", "figures": {"max_eyL_error_m": 0.1}}  # noqa: E731
    out = _sweep(tmp_path, campaign, run=made_up)
    page = report.write_report(out, {"scenario.name": long})[0]
    assert page.exists() and len(page.parent.name) <= report.MAX_FOLDER_NAME
