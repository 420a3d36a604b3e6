"""`hil sweep`: campaign files, the engine on a local cluster and on a real
scheduler, runs that raise or hang, results that survive a kill, --resume."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import cloudpickle
import pytest

from hil.campaign.engine import cluster, distinct_runs, run_campaign
from hil.campaign.figures import FIGURES
from hil.campaign.spec import campaign_from_dict, load_campaign
from hil.campaign.store import COLUMNS_NAME, CSV_NAME, PARQUET_NAME, read_results, repair
from hil.errors import UserError
from hil.tables import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def small(**extra) -> dict:
    """Four short closed-loop runs: two speeds, without and with a camera fault."""
    doc = {
        "name": "small",
        "time_limit_s": 120,
        "scenario": {
            "base": "lane_change",
            "duration_s": 3.0,
            "requests": [{"t_s": 0.5, "target_m": 1.0, "duration_s": 2.0}],
        },
        "axes": {"scenario.speed[0].speed_mps": [15, 30], "faults": ["", "loss@1.5+0.2:message=CAM_LANE"]},
        "criteria": {
            "lane": {"figure": "max_eyL_error_m", "max": 0.2},
            "limits": {"figure": "limit_violations", "max": 0},
            "detect": {"figure": "max_detection_latency_s", "max": 0.1},
        },
    }
    doc.update(extra)
    return doc


def exit_status(rows: list[dict]) -> int:
    """What `hil sweep` exits with on these results."""
    return 0 if all(r["passed"] for r in rows) else 1


def deterministic(table) -> list[dict]:
    cols = [c for c in table.column_names if c not in FIGURES or FIGURES[c].deterministic]
    return table.select(cols).sort_by("index").to_pylist()


@pytest.fixture(scope="module")
def serial(tmp_path_factory) -> list[dict]:
    out = tmp_path_factory.mktemp("serial")
    tally = run_campaign(campaign_from_dict(small()), out, progress=False)
    assert tally.ran == 4 and tally.errors == 0, tally
    return deterministic(read_results(out))


# -- the campaign file -------------------------------------------------------------


def test_axes_expand_to_their_product_in_order():
    c = campaign_from_dict(
        {
            "axes": {
                "scenario.speed[0].speed_mps": {"start": 10, "stop": 30, "step": 10},
                "controller.mpc.u_max_rad": {"start": 0.005, "stop": 0.007, "num": 3},
                "scenario.eps.tau_s": {"low": 0.0, "high": 0.1, "samples": 2},
            }
        }
    )
    assert [a.values for a in c.axes][:2] == [(10, 20, 30), (0.005, 0.006, 0.007)]
    assert all(0 <= v <= 0.1 for v in c.axes[2].values)
    runs = c.runs()
    assert len(runs) == c.n_runs == 18
    assert runs[1].axes == {
        "scenario.speed[0].speed_mps": 10,
        "controller.mpc.u_max_rad": 0.005,
        "scenario.eps.tau_s": c.axes[2].values[1],
    }
    assert runs[0].scenario["speed"][0]["speed_mps"] == 10 and runs[-1].scenario["speed"][0]["speed_mps"] == 30
    assert "u_max_rad = 0.006" in runs[2].controller
    assert len({r.key for r in runs}) == 18


def test_random_samples_are_seeded():
    doc = {"seed": 7, "axes": {"scenario.eps.tau_s": {"low": 0.0, "high": 0.1, "samples": 5}}}
    a, b = campaign_from_dict(doc), campaign_from_dict(doc)
    assert a.axes == b.axes
    assert campaign_from_dict({**doc, "seed": 8}).axes != a.axes


def test_the_controller_follows_the_scenario_and_the_campaign_overrides_it():
    c = campaign_from_dict(
        {
            "scenario": {"base": "curvy_road"},  # a camera latency of one step, EPS dead time
            "controller": {"mpc": {"preset": "B"}},
            "axes": {"controller.estimator.camera_latency_steps": [0, 1, 3]},
        }
    )
    texts = [r.controller for r in c.runs()]
    assert all('preset = "B"' in t or "np1 = " in t for t in texts)
    assert "camera_latency_steps = 1" in texts[1] and "camera_latency_steps = 3" in texts[2]
    assert all("actuator_latency_steps = 6" in t for t in texts)  # the scenario's EPS, untouched


def test_derived_keys_follow_the_variables():
    c = campaign_from_dict(
        {
            "scenario": {"base": "curvy_road"},
            "axes": {"v": [10, 20], "a_lat": [0.0, 3.0]},
            "derived": {"scenario.speed[0].speed_mps": "v", "scenario.road[1].curvature_1pm": "a_lat / v**2"},
        }
    )
    got = [(r.axes["v"], r.scenario["speed"][0]["speed_mps"], r.scenario["road"][1]["curvature_1pm"]) for r in c.runs()]
    assert got == [(10, 10.0, 0.0), (10, 10.0, 0.03), (20, 20.0, 0.0), (20, 20.0, 0.0075)]


@pytest.mark.parametrize(
    "axes, derived, words",
    [
        ({"v": [10]}, {"scenario.speed[0].speed_mps": "v + w"}, "'w' is not defined"),
        ({"v": [10]}, {"scenario.speed[0].speed_mps": "v + __import__('os')"}, "not defined"),
        ({"v": [10]}, {"scenario.speed[0].speed_mps": "v /"}, "derived.scenario.speed[0].speed_mps"),
        ({"v": [100, 0]}, {"scenario.road[0].curvature_1pm": "1 / v"}, "at v = 0"),
        ({"v": [10]}, {"scenario.speed[0].speed_mps": 10}, "must be an expression in a string"),
        ({"v": [10]}, {"v": "1"}, "a derived key is a scenario. or controller. path"),
        ({"scenario.seed": [1]}, {"scenario.seed": "2"}, "is an axis too"),
        ({"v": [1000]}, {"scenario.speed[0].speed_mps": "v"}, "speed[0].speed_mps must be in"),
        ({"v-1": [1]}, {}, "plain identifier"),
        ({"v": [1, 2], "w": [1]}, {"scenario.seed": "v"}, "axes.w is a variable no [derived] key uses"),
    ],
)
def test_a_bad_derived_key_is_an_error_naming_it(axes, derived, words):
    with pytest.raises(ConfigError) as err:
        campaign_from_dict({"axes": axes, "derived": derived})
    assert words in str(err.value)


def test_the_same_run_has_the_same_key_and_another_a_new_one():
    doc = small()
    keys = [r.key for r in campaign_from_dict(doc).runs()]
    assert keys == [r.key for r in campaign_from_dict(doc).runs()]
    other = small(scenario={**doc["scenario"], "seed": 2})
    assert not set(keys) & {r.key for r in campaign_from_dict(other).runs()}
    # faults "" and "none" are the same run: it runs once
    c = campaign_from_dict({"axes": {"faults": ["", "none"]}})
    runs, duplicates = distinct_runs(c)
    assert len(runs) == 1 and duplicates == 1


@pytest.mark.parametrize(
    "doc, words",
    [
        ({"nme": "x"}, "unknown key 'nme'"),
        ({"time_limit_s": 0}, "time_limit_s"),
        ({"time_limit_s": float("nan")}, "time_limit_s"),
        ({"run": "sleep"}, "run must be one of"),
        ({"scenario": {"base": "no_such"}}, "unknown scenario 'no_such'"),
        ({"scenario": {"duraton_s": 3}}, "unknown key 'duraton_s'"),
        ({"controller": {"mpc": {"u_max_rad": -1.0}}}, "u_max_rad"),
        ({"axes": {"scenario.speed[0].speed_mps": [10, -5]}}, "speed[0].speed_mps"),
        ({"axes": {"scenario.speed[3].speed_mps": [10]}}, "index [3] is not in the base"),
        ({"axes": {"scenario.eps.tua_s": [0.1]}}, "unknown key 'eps.tua_s'"),
        ({"axes": {"controller.mpc.q_ey": [1.0]}}, "mpc.q_ey"),
        ({"axes": {"controller.mpc.u_max_rad": [0.01, 7.0]}}, "u_max_rad = 7.0"),
        ({"axes": {"vehicle.mass": [1]}}, "starts with scenario. or controller."),
        ({"axes": {"scenario.camera.latency_steps": []}}, "has no values"),
        ({"axes": {"scenario.camera.latency_steps": {"start": 0, "stop": 4}}}, "one of step or num"),
        ({"axes": {"scenario.camera.latency_steps": {"start": 4, "stop": 0, "step": 1}}}, "towards stop"),
        ({"axes": {"scenario.eps.tau_s": {"low": 0.2, "high": 0.1, "samples": 3}}}, "low must not be above high"),
        ({"axes": {"faults": ["loss@x"]}}, "axes.faults"),
        ({"axes": {"faults": [3]}}, "axes.faults"),
        ({"criteria": {"lane": {"figure": "max_error", "max": 1}}}, "criteria.lane.figure must be one of"),
        ({"criteria": {"lane": {"figure": "max_eyL_error_m"}}}, "needs min or max"),
        ({"criteria": {"lane": {"figure": "max_eyL_error_m", "min": 2, "max": 1}}}, "min is above max"),
        ({"axes": {"scenario.seed": {"start": 0, "stop": 10**8, "step": 1}, "scenario.eps.tau_s": [0.0] * 200}},
         "more than"),
    ],
)  # fmt: skip
def test_a_bad_campaign_is_an_error_naming_the_key(doc, words):
    with pytest.raises(ConfigError) as err:
        campaign_from_dict(doc)
    assert words in str(err.value)


def test_a_campaign_file_with_a_relative_base_scenario(tmp_path):
    (tmp_path / "road.toml").write_text("duration_s = 2.0\nroad = [{length_m = 100, curvature_1pm = 0.001}]\n")
    (tmp_path / "c.toml").write_text('[scenario]\nbase = "road.toml"\n[axes]\nfaults = [""]\n')
    c = load_campaign(tmp_path / "c.toml")
    assert c.runs()[0].scenario["road"] == [{"length_m": 100.0, "curvature_1pm": 0.001}]
    assert "road.toml" in c.source
    with pytest.raises(ConfigError, match="no such file"):
        load_campaign(tmp_path / "missing.toml")


# -- the engine ---------------------------------------------------------------------


def test_the_rows_judge_the_runs(serial):
    assert [r["index"] for r in serial] == [0, 1, 2, 3]
    for r in serial:
        assert r["status"] == "ok" and r["steps"] == 300 and r["limit_violations"] == 0
        assert r["passed"] == (r["pass.lane"] and r["pass.limits"] and r["pass.detect"])
    with_fault = [r for r in serial if r["axis.faults"]]
    assert all(r["faults"] == 1 and r["max_detection_latency_s"] is not None for r in with_fault)
    assert all(r["faults"] == 0 and r["max_detection_latency_s"] is None and r["pass.detect"] for r in serial[::2])


def test_a_local_cluster_of_two_workers_equals_the_serial_run(serial, tmp_path):
    with cluster(2, None) as client:
        assert len(client.nthreads()) == 2
        tally = run_campaign(campaign_from_dict(small()), tmp_path, client=client, progress=False)
    assert tally.ran == 4
    assert deterministic(read_results(tmp_path)) == serial


def raising_or_hanging(spec):
    """A run of the test's own: index 1 raises, index 2 never returns."""
    if spec.index == 1:
        raise RuntimeError("boom <b>")
    if spec.index == 2:
        while True:
            time.sleep(1)
    return {"key": spec.key, "status": "ok", "error": "", "figures": {"max_eyL_error_m": 0.01}}


def test_a_run_that_raises_and_one_that_hangs_are_rows_and_the_campaign_completes(tmp_path):
    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import this file
    campaign = campaign_from_dict(small(time_limit_s=1.0, run="empty"))
    t0 = time.monotonic()
    with cluster(2, None) as client:
        tally = run_campaign(campaign, tmp_path, client=client, run=raising_or_hanging, progress=False, grace_s=2.0)
        # the hung run's worker was restarted, and the run went nowhere else: both workers take work again
        workers = list(client.nthreads())
        assert len(workers) == 2
        checks = [client.submit(sum, [1, i], workers=[w], allow_other_workers=False, pure=False) for i, w in
                  enumerate(workers)]  # fmt: skip
        assert [f.result(timeout=60) for f in checks] == [1, 2]
    assert time.monotonic() - t0 < 90
    rows = read_results(tmp_path).sort_by("index").to_pylist()
    assert [r["status"] for r in rows] == ["ok", "error", "timeout", "ok"]
    assert "RuntimeError: boom <b>" in rows[1]["error"]
    assert "time limit" in rows[2]["error"]
    assert [r["passed"] for r in rows] == [True, False, False, True]
    assert tally.errors == 2 and tally.passed == 2


def test_a_closed_loop_run_past_its_time_limit_stops_with_its_figures(tmp_path):
    campaign = campaign_from_dict(small(time_limit_s=3.0, scenario={"base": "lane_change", "duration_s": 600.0}))
    run_campaign(campaign, tmp_path, progress=False)
    rows = read_results(tmp_path).to_pylist()
    assert {r["status"] for r in rows} == {"timeout"}
    assert all(0 < r["steps"] < 60000 and "time limit of 3 s" in r["error"] for r in rows), rows


def counting(spec, calls=[]):  # noqa: B006 -- the serial engine calls it in this process
    calls.append(spec.index)
    return {"key": spec.key, "status": "ok", "error": "", "figures": {}}


def test_resume_runs_only_what_is_missing(tmp_path):
    calls = counting.__defaults__[0]
    calls.clear()
    two = {"run": "empty", "axes": {"scenario.speed[0].speed_mps": [10, 20]}}
    run_campaign(campaign_from_dict(two), tmp_path, run=counting, progress=False)
    assert calls == [0, 1]
    with pytest.raises(UserError, match="already holds results"):
        run_campaign(campaign_from_dict(two), tmp_path, run=counting, progress=False)
    four = {"run": "empty", "axes": {"scenario.speed[0].speed_mps": [10, 15, 20, 25]}}
    tally = run_campaign(campaign_from_dict(four), tmp_path, run=counting, resume=True, progress=False)
    assert calls == [0, 1, 1, 3] and tally.skipped == 2 and tally.ran == 2
    assert sorted(read_results(tmp_path).column("axis.scenario.speed[0].speed_mps").to_pylist()) == [10, 15, 20, 25]
    other = {"run": "empty", "axes": {"scenario.seed": [1]}}
    with pytest.raises(UserError, match="other axes or criteria") as err:
        run_campaign(campaign_from_dict(other), tmp_path, run=counting, resume=True, progress=False)
    assert "only in the results: axis.scenario.speed[0].speed_mps; only in this campaign: axis.scenario.seed" in str(
        err.value
    )


def test_an_axis_whose_values_changed_type_is_the_campaigns_doing_when_resumed(tmp_path):
    run_campaign(campaign_from_dict({"run": "empty", "axes": {"scenario.seed": [1, 2]}}), tmp_path, progress=False)
    columns = json.loads((tmp_path / COLUMNS_NAME).read_text())
    as_float = [[n, "float" if n == "axis.scenario.seed" else t] for n, t in columns]
    (tmp_path / COLUMNS_NAME).write_text(json.dumps(as_float))
    again = campaign_from_dict({"run": "empty", "axes": {"scenario.seed": [1, 2]}})
    with pytest.raises(UserError, match="other axes or criteria") as err:
        run_campaign(again, tmp_path, run=lambda *a, **k: {}, resume=True, progress=False)
    assert "of another type: axis.scenario.seed (float there, int here)" in str(err.value)


def test_results_of_another_version_with_other_figures_say_so_when_resumed(tmp_path):
    campaign = campaign_from_dict({"run": "empty", "axes": {"scenario.seed": [1, 2]}})
    run_campaign(campaign, tmp_path, progress=False)
    columns = json.loads((tmp_path / COLUMNS_NAME).read_text())
    older = [c for c in columns if c[0] != "peak_heading_drift_share"] + [["a_figure_since_dropped", "float"]]
    (tmp_path / COLUMNS_NAME).write_text(json.dumps(older))
    with pytest.raises(UserError, match="another version of hil, whose figures differ") as err:
        run_campaign(campaign, tmp_path, resume=True, progress=False)
    assert "only in the results: a_figure_since_dropped; only in this campaign: peak_heading_drift_share" in str(
        err.value
    )


def test_a_row_cut_short_by_a_kill_is_dropped_and_parquet_catches_up_with_the_csv(tmp_path):
    run_campaign(campaign_from_dict({"run": "empty", "axes": {"scenario.seed": [1, 2, 3]}}), tmp_path, progress=False)
    csv = tmp_path / CSV_NAME
    csv.write_text(csv.read_text() + "deadbeef,3,4,o")  # a kill in the middle of a line
    for part in (tmp_path / PARQUET_NAME).glob("part-*"):
        part.unlink()  # a kill before the first part
    assert len(repair(tmp_path)) == 3
    import pyarrow.parquet as pq

    assert sorted(pq.read_table(tmp_path / PARQUET_NAME).column("axis.scenario.seed").to_pylist()) == [1, 2, 3]
    assert read_results(tmp_path).num_rows == 3


# -- the command line ---------------------------------------------------------------


def hil(*args, **kw) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "hil", *args], capture_output=True, text=True, env=env, **kw)


def write_campaign(path: Path, doc: dict) -> Path:
    import tomli_w

    path.write_text(tomli_w.dumps(doc))
    return path


@pytest.mark.parametrize(
    "args, words",
    [
        (["sweep", "missing.toml", "--out", "x"], "missing.toml: no such file"),
        (["sweep", "report"], "which results directory"),
        (["sweep", "report", "o", "--out", "x"], "takes no --out"),
        (["sweep", "report", "/nonexistent/dir"], "/nonexistent/dir: no such directory"),
        (["sweep", "c.toml"], "--out DIR is required"),
        (["sweep", "c.toml", "--out", "o", "--workers", "2", "--scheduler", "tcp://127.0.0.1:1"], "exclude each other"),
        (["sweep", "c.toml", "--out", "o", "--workers", "-1"], "--workers must be in"),
        (["sweep", "c.toml", "--out", "o", "--scheduler", "tcp://127.0.0.1:1"], "cannot reach the Dask scheduler"),
    ],
)
def test_command_line_mistakes_are_errors(tmp_path, args, words):
    write_campaign(tmp_path / "c.toml", {"run": "empty", "axes": {"scenario.seed": [1]}})
    r = hil(*args, cwd=tmp_path, timeout=120)
    assert r.returncode == 2, r.stderr
    assert words in r.stderr and "Traceback" not in r.stderr


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def dask_processes(workers: int = 2):
    """A real `dask scheduler` and `dask worker` processes on 127.0.0.1: the address, and the scheduler's process."""
    address = f"tcp://127.0.0.1:{_free_port()}"
    bin_dir = Path(sys.executable).parent
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    common = {"env": env, "stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, "start_new_session": True}
    port = address.rsplit(":", 1)[1]
    procs = [
        subprocess.Popen(
            [bin_dir / "dask", "scheduler", "--host", "127.0.0.1", "--port", port, "--no-dashboard"], **common
        )
    ]
    try:
        for _ in range(workers):
            procs.append(
                subprocess.Popen(
                    [bin_dir / "dask", "worker", address, "--nworkers", "1", "--nthreads", "1", "--no-dashboard"],
                    **common,
                )
            )
        yield address, procs[0]
    finally:
        for p in reversed(procs):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)


def test_a_campaign_through_a_real_dask_scheduler_and_two_workers(serial, tmp_path):
    campaign = write_campaign(tmp_path / "c.toml", small())
    with dask_processes() as (address, _):
        r = hil("sweep", str(campaign), "--out", str(tmp_path / "out"), "--scheduler", address, "--no-progress",
                timeout=300)  # fmt: skip
    assert r.returncode == exit_status(serial), r.stdout + r.stderr
    assert f"on {address}" in r.stdout
    assert deterministic(read_results(tmp_path / "out")) == serial


def test_a_scheduler_lost_mid_campaign_is_an_error_and_the_runs_done_are_kept(tmp_path):
    doc = {"scenario": {"duration_s": 8.0}, "axes": {"scenario.seed": {"start": 1, "stop": 10, "step": 1}}}
    campaign = write_campaign(tmp_path / "c.toml", doc)
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    with dask_processes() as (address, scheduler):
        cmd = [sys.executable, "-m", "hil", "sweep", str(campaign), "--out", str(out), "--scheduler", address,
               "--no-progress"]  # fmt: skip
        p = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and p.poll() is None:  # kill the scheduler after the first row
            if (out / CSV_NAME).exists() and (out / CSV_NAME).read_text().count("\n") >= 2:
                break
            time.sleep(0.05)
        os.killpg(scheduler.pid, signal.SIGKILL)
        _, stderr = p.communicate(timeout=120)
    assert p.returncode == 2, stderr
    assert "error: lost the Dask scheduler" in stderr and "--resume" in stderr and "Traceback" not in stderr
    done = read_results(out).num_rows
    assert 1 <= done < 10
    r = hil("sweep", str(campaign), "--out", str(out), "--workers", "0", "--resume", "--no-progress", timeout=300)
    assert r.returncode == 0 and f"{done} already done" in r.stdout, r.stdout + r.stderr
    assert sorted(read_results(out).column("axis.scenario.seed").to_pylist()) == list(range(1, 11))


def test_ctrl_c_on_a_local_cluster_stops_cleanly_and_keeps_the_rows(tmp_path):
    doc = {"scenario": {"duration_s": 8.0}, "axes": {"scenario.seed": {"start": 1, "stop": 20, "step": 1}}}
    campaign = write_campaign(tmp_path / "c.toml", doc)
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "hil", "sweep", str(campaign), "--out", str(out), "--workers", "2", "--no-progress"]
    p = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         start_new_session=True)  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and p.poll() is None:
            if (out / CSV_NAME).exists() and (out / CSV_NAME).read_text().count("\n") >= 2:
                break
            time.sleep(0.05)
        os.killpg(p.pid, signal.SIGINT)  # what Ctrl-C in a terminal does: every process of the group
        output, _ = p.communicate(timeout=120)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 130 and "error: interrupted" in output, output
    assert "Traceback" not in output and "KeyboardInterrupt" not in output, output
    assert 1 <= read_results(out).num_rows < 20


def test_a_killed_campaign_resumes_to_the_results_of_an_uninterrupted_one(serial, tmp_path):
    campaign = write_campaign(tmp_path / "c.toml", small())
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "hil", "sweep", str(campaign), "--out", str(out), "--workers", "0", "--no-progress"]
    p = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and p.poll() is None:  # kill it after its first row
            if (out / CSV_NAME).exists() and (out / CSV_NAME).read_text().count("\n") >= 2:
                break
            time.sleep(0.02)
        p.send_signal(signal.SIGKILL)
    finally:
        p.wait(timeout=30)
    before = read_results(out).num_rows
    assert 1 <= before < 4, "the kill came too late to test a resume"
    r = hil("sweep", str(campaign), "--out", str(out), "--workers", "0", "--resume", "--no-progress", timeout=300)
    assert r.returncode == exit_status(serial), r.stderr
    assert f"{4 - before} runs in" in r.stdout and f"{before} already done" in r.stdout
    assert deterministic(read_results(out)) == serial
    import pyarrow.parquet as pq

    assert sorted(pq.read_table(out / PARQUET_NAME).column("key").to_pylist()) == sorted(r["key"] for r in serial)


def test_a_second_local_cluster_takes_a_free_port_and_says_one_worker(tmp_path):
    import socket

    campaign = write_campaign(tmp_path / "c.toml", {"run": "empty", "axes": {"scenario.seed": [1]}})
    with socket.socket() as held:  # another campaign's scheduler, on Dask's default port
        held.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            held.bind(("127.0.0.1", 8787))
            held.listen()
        except OSError:
            pass  # taken already: the same case
        r = hil("sweep", str(campaign), "--out", str(tmp_path / "out"), "--workers", "1", timeout=300)
    assert r.returncode == 0, r.stderr
    assert "on a local cluster of 1 worker\n" in r.stdout
    assert "already in use" not in r.stderr, r.stderr


def test_the_command_line_runs_a_campaign_on_a_local_cluster(tmp_path):
    campaign = write_campaign(tmp_path / "c.toml", {"run": "empty", "axes": {"scenario.seed": [1, 2, 3]}})
    r = hil("sweep", str(campaign), "--out", str(tmp_path / "out"), "--workers", "2", timeout=300)
    assert r.returncode == 0, r.stderr
    assert "on a local cluster of 2 workers" in r.stdout and "3 runs in" in r.stdout
    assert json.loads((tmp_path / "out" / "columns.json").read_text())[0] == ["key", "string"]


@pytest.mark.parametrize("path", sorted((ROOT / "campaigns").glob("*.toml")), ids=lambda p: p.name)
def test_the_shipped_campaigns_load_and_resolve(path):
    campaign = load_campaign(path)
    runs, duplicates = distinct_runs(campaign)
    assert runs and duplicates == 0 and (campaign.criteria or campaign.kind == "empty")


def test_the_exit_status_says_whether_every_run_passed(tmp_path):
    doc = {"scenario": {"duration_s": 1.0}, "axes": {"scenario.seed": [1, 2]}}
    good = write_campaign(tmp_path / "good.toml", {**doc, "criteria": {"c": {"figure": "steps", "min": 100}}})
    bad = write_campaign(tmp_path / "bad.toml", {**doc, "criteria": {"c": {"figure": "steps", "min": 101}}})
    r = hil("sweep", str(good), "--out", str(tmp_path / "g"), "--workers", "0", timeout=300)
    assert r.returncode == 0 and "2 of 2 runs passed" in r.stdout, r.stdout + r.stderr
    r = hil("sweep", str(bad), "--out", str(tmp_path / "b"), "--workers", "0", timeout=300)
    assert r.returncode == 1 and "0 of 2 runs passed" in r.stdout, r.stdout + r.stderr


class FakeClient:
    def __init__(self, versions):
        self.versions = versions

    def run(self, function):
        if isinstance(self.versions, Exception):
            raise self.versions
        return self.versions


def test_workers_at_another_version_or_without_hil_are_refused_before_a_run():
    from hil.campaign.engine import check_workers
    from hil.campaign.spec import package_version

    check_workers(FakeClient({"tcp://a:1": package_version()}))
    with pytest.raises(UserError, match="tcp://b:1 has 0.0.1"):
        check_workers(FakeClient({"tcp://a:1": package_version(), "tcp://b:1": "0.0.1"}))
    with pytest.raises(UserError, match="cannot run hil: ModuleNotFoundError"):
        check_workers(FakeClient(ModuleNotFoundError("No module named 'hil'")))


def test_a_finished_campaign_leaves_one_parquet_part(tmp_path, monkeypatch):
    import hil.campaign.store as store

    monkeypatch.setattr(store, "FLUSH_ROWS", 2)
    run_campaign(campaign_from_dict({"run": "empty", "axes": {"scenario.seed": [1, 2, 3, 4, 5]}}), tmp_path,
                 progress=False)  # fmt: skip
    parts = list((tmp_path / PARQUET_NAME).iterdir())
    assert [p.name for p in parts] == ["part-00000.parquet"]
    import pyarrow.parquet as pq

    assert sorted(pq.read_table(parts[0]).column("axis.scenario.seed").to_pylist()) == [1, 2, 3, 4, 5]


def junk_figures(spec, calls=[]):  # noqa: B006
    return {"key": spec.key, "status": "ok", "error": "", "figures": {"steps": "many", "wall_s": None, "other": 1}}


def test_mixed_axis_values_and_junk_figures_are_stored_not_a_crash(tmp_path):
    faults = ["", ["loss@1+0.1", "delay@2+0.1:value=2"]]
    doc = {"run": "empty", "axes": {"faults": faults}, "criteria": {"s": {"figure": "steps", "max": 5}}}
    run_campaign(campaign_from_dict(doc), tmp_path, run=junk_figures, progress=False)
    rows = read_results(tmp_path).sort_by("index").to_pylist()
    assert [r["axis.faults"] for r in rows] == ["", '["loss@1+0.1", "delay@2+0.1:value=2"]']
    assert all(r["steps"] is None and r["pass.s"] for r in rows)  # a figure that is not there passes
