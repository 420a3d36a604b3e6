"""Adversarial tests of `hil sweep` (issue 11): each one is a defect found by
review; it fails until the defect is fixed. All serial, no cluster: quick."""

from __future__ import annotations

import json
import tomllib

import pyarrow.parquet as pq
import pytest

from hil.campaign import store
from hil.campaign.engine import run_campaign
from hil.campaign.report import write_report
from hil.campaign.spec import campaign_from_dict
from hil.campaign.store import COLUMNS_NAME, CSV_NAME, PARQUET_NAME, read_results
from hil.errors import UserError
from hil.tables import ConfigError


def fixed(spec):
    """A run of the test's own: the same figures for every point."""
    return {"key": spec.key, "status": "ok", "error": "", "figures": {"max_eyL_error_m": 0.5}}


def empty(**extra) -> dict:
    return {"run": "empty", "axes": {"scenario.seed": [1, 2, 3]}, **extra}


# -- criteria and resume -------------------------------------------------------------


def test_resume_with_a_changed_criterion_limit_rejudges_the_rows_or_refuses(tmp_path):
    """The limit is not in the columns, so a resume with another limit is taken,
    every run is skipped, and the rows keep the verdicts of the old limit while
    the report shows the new one."""
    strict = empty(criteria={"lane": {"figure": "max_eyL_error_m", "max": 0.3}})
    run_campaign(campaign_from_dict(strict), tmp_path, run=fixed, progress=False)
    assert not any(read_results(tmp_path).column("passed").to_pylist())
    lenient = empty(criteria={"lane": {"figure": "max_eyL_error_m", "max": 1.0}})
    try:
        run_campaign(campaign_from_dict(lenient), tmp_path, run=fixed, resume=True, progress=False)
    except UserError:
        return  # refused: fine
    # taken: then the rows must be judged by the limit the campaign now has
    assert all(read_results(tmp_path).column("pass.lane").to_pylist())


def test_resume_reruns_a_run_that_timed_out_when_the_time_limit_grew(tmp_path):
    """Doubtful by the letter of the issue (the key is scenario, controller and
    version), but a timed-out or errored row is never run again by --resume, even
    with a larger time limit: the only way out is a new --out."""
    doc = {
        "time_limit_s": 0.05,
        "scenario": {"base": "lane_change", "duration_s": 600.0},
        "axes": {"scenario.seed": [1]},
    }
    run_campaign(campaign_from_dict(doc), tmp_path, progress=False)
    assert read_results(tmp_path).column("status").to_pylist() == ["timeout"]
    doc["time_limit_s"] = 600.0
    calls = []
    run_campaign(
        campaign_from_dict(doc), tmp_path, resume=True, progress=False, run=lambda s: calls.append(s) or fixed(s)
    )
    assert len(calls) == 1


# -- the campaign file -----------------------------------------------------------------


def test_an_axis_given_twice_is_not_silently_dropped():
    """A quoted dotted key and a TOML dotted key are two keys to TOML, one path to the campaign."""
    doc = tomllib.loads('run = "empty"\n[axes]\n"scenario.seed" = [1, 2]\nscenario.seed = [3, 4, 5]\n')
    try:
        campaign = campaign_from_dict(doc)
    except ConfigError as err:
        assert "scenario.seed" in str(err)
        return
    assert campaign.n_runs == 6, [a.values for a in campaign.axes]


@pytest.mark.parametrize(
    "expression",
    [
        "v * 10**400",  # an int math.isfinite cannot take: OverflowError
        "-" * 5000 + "v",  # RecursionError in the parser
    ],
)
def test_a_derived_expression_that_breaks_the_evaluator_is_a_config_error(expression):
    with pytest.raises(ConfigError, match="derived.scenario.seed"):
        campaign_from_dict({"run": "empty", "axes": {"v": [1]}, "derived": {"scenario.seed": expression}})


@pytest.mark.parametrize("figure", [["wall_s"], {"a": 1}])
def test_a_criterion_whose_figure_is_not_a_string_is_a_config_error(figure):
    with pytest.raises(ConfigError, match="criteria.c.figure"):
        campaign_from_dict(empty(criteria={"c": {"figure": figure, "max": 1}}))


def test_an_axis_of_numbers_and_strings_is_stored_or_refused(tmp_path):
    """TOML arrays may mix types: the column is typed string, the cell stays an int,
    and the Parquet part fails with ArrowTypeError when the campaign closes."""
    doc = {"run": "empty", "axes": {"tag": [1, "a"], "scenario.seed": [1, 2]}}  # an unused variable
    try:
        campaign = campaign_from_dict(doc)
    except ConfigError:
        return
    run_campaign(campaign, tmp_path, progress=False)
    assert pq.read_table(tmp_path / PARQUET_NAME).num_rows == read_results(tmp_path).num_rows == 2


# -- the results directory ---------------------------------------------------------------


def test_resume_of_a_results_csv_left_empty_by_a_kill_is_repaired_or_a_user_error(tmp_path):
    """A kill before the header's flush, or a full disk, leaves results.csv empty:
    the report says --resume repairs it; --resume raises pyarrow's ArrowInvalid."""
    run_campaign(campaign_from_dict(empty()), tmp_path, progress=False)
    (tmp_path / CSV_NAME).write_text("")
    write_report(tmp_path)  # a journal without its header holds no runs yet
    try:
        run_campaign(campaign_from_dict(empty()), tmp_path, resume=True, progress=False)
    except UserError:
        return
    assert read_results(tmp_path).num_rows == 3


def test_the_reports_advice_on_an_unreadable_csv_holds(tmp_path):
    """Any ArrowInvalid gets 'resume drops it and goes on'; only a last line without
    its newline is dropped, and resume on anything else is a traceback."""
    run_campaign(campaign_from_dict(empty()), tmp_path, progress=False)
    with open(tmp_path / CSV_NAME, "a") as fh:
        fh.write("deadbeef,7\r\n")  # a short row, whole (two campaigns writing one DIR, a full disk)
    with pytest.raises(UserError, match="does not read.*needs another --out"):
        write_report(tmp_path)
    try:
        run_campaign(campaign_from_dict(empty()), tmp_path, resume=True, progress=False)
    except UserError:
        return
    assert read_results(tmp_path).num_rows == 3


@pytest.mark.parametrize("damage", ["{", "[1, 2]"])
def test_a_damaged_columns_json_is_a_user_error(tmp_path, damage):
    run_campaign(campaign_from_dict(empty()), tmp_path, progress=False)
    (tmp_path / COLUMNS_NAME).write_text(damage)
    with pytest.raises(UserError):
        write_report(tmp_path)
    with pytest.raises(UserError):
        run_campaign(campaign_from_dict(empty()), tmp_path, resume=True, progress=False)


def test_a_kill_inside_the_parquet_rebuild_loses_no_rows(tmp_path, monkeypatch):
    """(Was: a kill inside the compaction left parts that new ones overwrote.) The
    Parquet folder is now made anew from the journal and swapped in: a kill
    between the two renames leaves no folder and the old one aside."""
    monkeypatch.setattr(store, "FLUSH_ROWS", 2)
    rebuild = store._rebuild_parquet
    monkeypatch.setattr(store, "_rebuild_parquet", lambda out, table: None)
    six = {"run": "empty", "axes": {"scenario.seed": [1, 2, 3, 4, 5, 6]}}
    run_campaign(campaign_from_dict(six), tmp_path, progress=False)
    parts = sorted((tmp_path / PARQUET_NAME).glob("part-*.parquet"))
    assert [p.name for p in parts] == ["part-00000.parquet", "part-00001.parquet", "part-00002.parquet"]
    parts[0].unlink()
    (tmp_path / PARQUET_NAME).rename(tmp_path / f".{PARQUET_NAME}.old")  # the kill, between the renames
    monkeypatch.setattr(store, "_rebuild_parquet", rebuild)
    eight = {"run": "empty", "axes": {"scenario.seed": [1, 2, 3, 4, 5, 6, 7, 8]}}
    run_campaign(campaign_from_dict(eight), tmp_path, resume=True, progress=False)
    seeds = pq.read_table(tmp_path / PARQUET_NAME).column("axis.scenario.seed").to_pylist()
    assert sorted(seeds) == [1, 2, 3, 4, 5, 6, 7, 8]
    assert not (tmp_path / f".{PARQUET_NAME}.old").exists()


# -- a lost scheduler ------------------------------------------------------------------------


class _Finished:
    """A Dask future whose run finished on the worker; fetching its result may
    still need the scheduler's connections, which may be gone by then."""

    status = "finished"

    def __init__(self, result=None, error=None):
        self.key, self._result, self._error = "k", result, error

    def done(self):
        return True

    def result(self):
        if self._error is not None:
            raise self._error
        return self._result


class _Client:
    """Just enough of ``distributed.Client`` for the engine: every submit has
    finished at once; the result of the second is lost with the scheduler."""

    scheduler = type("Scheduler", (), {"address": "tcp://127.0.0.1:1"})()

    def __init__(self, error):
        self.error, self.submitted = error, 0

    def run(self, fn):
        return {"w1": fn()}

    def nthreads(self):
        return {"w1": 1}

    def submit(self, fn, run, spec, **_):
        self.submitted += 1
        return _Finished(error=self.error) if self.submitted == 2 else _Finished(result=fn(run, spec))


def test_a_scheduler_lost_while_a_finished_result_is_fetched_is_the_campaigns_error(tmp_path, monkeypatch):
    """Seen once under load: CommClosedError (an OSError) out of the finished
    future's result() escaped as a traceback. It is the same lost scheduler as
    one lost while waiting: a user error, and the row done before is kept."""
    import distributed
    from distributed.comm.core import CommClosedError

    monkeypatch.setattr(distributed, "wait", lambda *a, **k: None)
    client = _Client(CommClosedError("in <TCP>: Stream is closed"))
    with pytest.raises(UserError, match="lost the Dask scheduler .*CommClosedError.*--resume"):
        run_campaign(campaign_from_dict(empty()), tmp_path, client=client, run=fixed, progress=False)
    assert read_results(tmp_path).column("axis.scenario.seed").to_pylist() == [1]


# -- the report ------------------------------------------------------------------------------


def test_the_report_draws_an_axis_value_with_dollar_signs(tmp_path):
    """matplotlib reads `$...$` in a tick label as mathtext: a scenario name like
    this one takes the whole report down with a ParseSyntaxException."""
    doc = {
        "run": "empty",
        "axes": {"scenario.name": ["$\\frac{a$", "b"], "scenario.seed": [1, 2]},
        "criteria": {"c": {"figure": "wall_s", "max": -1}},
    }
    run_campaign(campaign_from_dict(doc), tmp_path, progress=False)
    page = write_report(tmp_path)[0]
    assert "frac" in page.read_text()


def test_json_of_columns_is_what_resume_compares(tmp_path):
    """Held up (control): the same campaign resumes, other axes are refused."""
    run_campaign(campaign_from_dict(empty()), tmp_path, progress=False)
    assert json.loads((tmp_path / COLUMNS_NAME).read_text())[0] == ["key", "string"]
    tally = run_campaign(campaign_from_dict(empty()), tmp_path, resume=True, progress=False)
    assert tally.ran == 0 and tally.skipped == 3
