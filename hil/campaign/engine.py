"""Running a campaign: every run not yet in the results, on a Dask cluster (an
embedded ``LocalCluster`` or a scheduler given by address) or serially in this
process, each row judged by the criteria and stored as it arrives.

Dask does the scheduling, the shipping and the worker processes; this module
only keeps as many runs in flight as the cluster has threads, so that a run
that hangs can be told apart from one still queued: one that has not answered
``grace_s`` past its time limit is cancelled and its worker restarted (which
kills the thread that hangs), and it becomes a row with its error.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import logging
import os
import signal
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from hil.campaign.figures import FIGURES
from hil.campaign.run import ERROR, OK, TIMEOUT, run_one
from hil.campaign.spec import Campaign, RunSpec, package_version, verdicts
from hil.campaign.store import Results, axis_cell, columns_of, figure_cell
from hil.errors import UserError

log = logging.getLogger(__name__)

POLL_S = 0.5  #: how often the engine looks for runs past their time
CANCEL_S = 10.0  #: the longest wait for the scheduler to drop a cancelled run


@dataclass
class Tally:
    total: int  #: distinct runs of the campaign
    skipped: int = 0  #: already in the results (--resume)
    ran: int = 0
    passed: int = 0
    failed: int = 0  #: ran, and a criterion failed
    errors: int = 0  #: raised, timed out, or hung
    duplicates: int = 0  #: points of the axes that resolve to a run already counted
    wall_s: float = 0.0

    @property
    def line(self) -> str:
        rate = self.ran / self.wall_s * 60 if self.wall_s > 0 else 0.0
        return (
            f"{self.ran} runs in {self.wall_s:.1f} s ({rate:.1f} per minute): {self.passed} passed, "
            f"{self.failed} failed, {self.errors} errors; {self.skipped} already done"
        )


def distinct_runs(campaign: Campaign) -> tuple[list[RunSpec], int]:
    """The campaign's runs, each key once; and how many points repeated one."""
    seen: set[str] = set()
    runs = []
    for spec in campaign.runs():
        if spec.key not in seen:
            seen.add(spec.key)
            runs.append(spec)
    return runs, campaign.n_runs - len(runs)


def judge(campaign: Campaign, spec: RunSpec, result: dict) -> dict:
    """The row of one run: its axes, what it returned, and each criterion."""
    figures = result.get("figures") or {}
    status = result["status"]
    version = result.get("version", package_version())
    error = " ".join(str(result.get("error") or "").split())  # one line, whatever the exception said
    if status == OK and version != package_version():
        status, error = ERROR, f"the worker runs hil {version}, the campaign {package_version()}"
    row = {"key": spec.key, "index": spec.index, "status": status, "error": error, "version": version}
    kinds = dict(columns_of(campaign))
    row.update({f"axis.{p}": axis_cell(v, kinds[f"axis.{p}"]) for p, v in spec.axes.items()})
    row.update({n: figure_cell(n, v) for n, v in figures.items() if n in FIGURES})
    judged = verdicts(campaign.criteria, status == OK, row.get)
    row.update({f"pass.{n}": ok for n, ok in judged.items()})
    row["passed"] = status == OK and all(judged.values())
    return row


def run_campaign(
    campaign: Campaign,
    out: Path,
    *,
    client=None,
    resume: bool = False,
    run: Callable[[RunSpec], dict] = run_one,
    progress: bool = True,
    grace_s: float | None = None,
) -> Tally:
    """Run what ``out`` lacks of ``campaign``: on ``client`` (a
    ``distributed.Client``), or one after another in this process if None."""
    runs, duplicates = distinct_runs(campaign)
    if client is not None:
        check_workers(client)
    t0 = time.perf_counter()
    with Results(out, campaign, resume) as results:
        todo = [s for s in runs if s.key not in results.keys]
        tally = Tally(total=len(runs), skipped=len(runs) - len(todo), duplicates=duplicates)
        if duplicates:
            log.warning("%d points of the axes repeat a run already counted: each runs once", duplicates)
        bar = _progress(tally, enabled=progress)
        try:
            rows = _serial(todo, run) if client is None else _on_cluster(todo, run, client, grace_s)
            for spec, result in rows:
                row = judge(campaign, spec, result)
                results.append(row)
                tally.ran += 1
                if row["status"] != OK:
                    tally.errors += 1
                elif row["passed"]:
                    tally.passed += 1
                else:
                    tally.failed += 1
                bar.update(1)
                bar.set_postfix_str(f"failed {tally.failed}, errors {tally.errors}", refresh=False)
        finally:
            bar.close()
            tally.wall_s = time.perf_counter() - t0
    return tally


def _progress(tally: Tally, enabled: bool):
    from tqdm import tqdm

    tty = sys.stderr.isatty()
    return tqdm(
        total=tally.total,
        initial=tally.skipped,
        unit="run",
        desc="runs",
        disable=not enabled,
        mininterval=0.5 if tty else 30.0,  # a CI log gets a line every half minute, not a flood
        dynamic_ncols=True,
        file=sys.stderr,
    )


def _serial(todo: list[RunSpec], run) -> Iterator[tuple[RunSpec, dict]]:
    for spec in todo:
        yield spec, _answer(run, spec)


def _answer(run, spec: RunSpec) -> dict:
    try:
        result = dict(run(spec))
    except Exception as err:  # a run function of the caller's own that raises
        return {"key": spec.key, "status": ERROR, "error": f"{type(err).__name__}: {err}", "figures": {}}
    result.setdefault("version", package_version())
    return result


def _worker_run(run, spec: RunSpec) -> dict:
    """What a worker executes: the run, with the worker's own package version."""
    return _answer(run, spec)


def _on_cluster(todo: list[RunSpec], run, client, grace_s: float | None) -> Iterator[tuple[RunSpec, dict]]:
    from distributed import wait

    queue = list(reversed(todo))
    pending: dict = {}  # future -> (spec, deadline)
    while queue or pending:
        try:
            window = _threads(client, wait_for_one=not pending)
            while queue and len(pending) < window:
                spec = queue.pop()
                future = client.submit(_worker_run, run, spec, key=f"hil-run-{spec.key}-{time.time_ns()}", pure=False)
                limit = spec.time_limit_s + (grace_s if grace_s is not None else 30.0 + 0.25 * spec.time_limit_s)
                pending[future] = (spec, time.monotonic() + limit)
            with contextlib.suppress(TimeoutError):
                wait(list(pending), timeout=POLL_S, return_when="FIRST_COMPLETED")
        except (OSError, asyncio.CancelledError, concurrent.futures.CancelledError) as err:  # the scheduler, gone
            raise _lost(client, err) from None
        for future in [f for f in pending if f.done()]:
            spec, _ = pending.pop(future)
            try:  # a finished run's result is still fetched over the scheduler's connections
                result = _collect(future, spec, client)
            except (OSError, asyncio.CancelledError, concurrent.futures.CancelledError) as err:
                raise _lost(client, err) from None
            yield spec, result
        now = time.monotonic()
        for future in [f for f, (_, deadline) in pending.items() if now > deadline]:
            spec, _ = pending.pop(future)
            yield spec, _hung(client, future, spec)


def _lost(client, err: BaseException) -> UserError:
    where = getattr(client.scheduler, "address", "the scheduler")
    return UserError(
        f"lost the Dask scheduler ({where}: {type(err).__name__} {err}); the runs done are in the results: "
        "--resume goes on with a scheduler again"
    )


def _collect(future, spec: RunSpec, client) -> dict:
    if future.status == "finished":
        return future.result()
    if future.status == "cancelled":  # not by us (a hung run is popped before): the scheduler went away
        raise _lost(client, asyncio.CancelledError("the run was cancelled"))
    try:
        future.result()
    except Exception as err:  # the worker died under it (KilledWorker), or it was lost
        return {"key": spec.key, "status": ERROR, "error": f"{type(err).__name__}: {err}", "figures": {}}
    return {"key": spec.key, "status": ERROR, "error": f"the run ended as {future.status}", "figures": {}}


def _hung(client, future, spec: RunSpec) -> dict:
    """A run that never came back: cancel it, and restart the worker that holds it.

    The cancel must have reached the scheduler before the worker goes:
    restarted under a task the scheduler still knows, the worker would hand the
    run to another one, to hang there. ``cancel`` only sends a message, so the
    scheduler is asked until it no longer lists the run."""
    holders = [w for w, keys in client.processing().items() if future.key in keys]
    client.cancel(future)
    deadline = time.monotonic() + CANCEL_S
    while time.monotonic() < deadline and any(future.key in keys for keys in client.processing().values()):
        time.sleep(0.05)
    if holders:
        try:
            client.restart_workers(holders, timeout=60)
        except Exception as err:  # a worker without a nanny cannot be restarted: it keeps the stuck thread
            log.warning("could not restart %s after a hung run: %s", ", ".join(holders), err)
    return {
        "key": spec.key,
        "status": TIMEOUT,
        "error": f"no answer well past its time limit of {spec.time_limit_s:g} s: cancelled, its worker restarted",
        "figures": {},
    }


def check_workers(client) -> None:
    """Every worker runs the package at the client's version, or the campaign does not start."""
    try:
        versions = client.run(package_version)
    except Exception as err:  # the workers cannot import hil at all
        raise UserError(f"the Dask workers cannot run hil: {type(err).__name__}: {err}") from None
    wrong = {w: v for w, v in versions.items() if v != package_version()}
    if wrong:
        listed = ", ".join(f"{w} has {v}" for w, v in sorted(wrong.items()))
        raise UserError(f"the Dask workers must run hil {package_version()}, as this client does: {listed}")


def _threads(client, wait_for_one: bool) -> int:
    n = sum(client.nthreads().values())
    if n == 0 and wait_for_one:
        log.info("waiting for a worker to join the scheduler")
        try:
            client.wait_for_workers(1, timeout=300)
        except TimeoutError:
            raise UserError("no worker joined the scheduler in 300 s") from None
        n = sum(client.nthreads().values())
    return max(n, 1) if wait_for_one else n


def quiet_runs(level: int = logging.ERROR) -> None:
    """The runs' own log lines (a request stretched to fit the limits, ...) at
    ``level`` and above only: thousands of runs would bury what matters."""
    for name in ("hil", "plant"):
        logging.getLogger(name).setLevel(level)
    logging.getLogger(__name__).setLevel(logging.INFO)


def _quiet_plugin():
    """A Dask worker plugin: :func:`quiet_runs` on every worker, restarted ones too."""
    from distributed import WorkerPlugin

    class QuietRuns(WorkerPlugin):
        def setup(self, worker) -> None:
            quiet_runs()

    return QuietRuns()


@contextlib.contextmanager
def _spawned_deaf_to_ctrl_c():
    """Worker processes started in here ignore SIGINT (an ignored signal stays
    ignored across exec, and Python then installs no handler for it): Ctrl-C in
    the terminal reaches every process of its group, and the client alone should
    stop, closing the cluster, instead of each worker printing a traceback."""
    try:
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # not the main thread: leave it
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


@contextlib.contextmanager
def cluster(workers: int | None, scheduler: str | None):
    """A Dask client: to the scheduler at ``scheduler``, else to a LocalCluster
    of ``workers`` processes of one thread (default: one per core)."""
    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout=10)
        except (OSError, TimeoutError) as err:
            raise UserError(f"cannot reach the Dask scheduler at {scheduler}: {err}") from None
        with client:
            client.register_plugin(_quiet_plugin(), name="hil-quiet-runs")
            yield client
        return
    n = workers or os.cpu_count() or 1
    with _spawned_deaf_to_ctrl_c():
        # The scheduler serves HTTP even without a dashboard, on 8787 unless told: a
        # free port on loopback, so that a second campaign does not warn of a clash.
        local = LocalCluster(
            n_workers=n,
            threads_per_worker=1,
            processes=True,
            dashboard_address="127.0.0.1:0",
            silence_logs=logging.ERROR,
        )
    with local, Client(local) as client:
        client.register_plugin(_quiet_plugin(), name="hil-quiet-runs")
        yield client
