"""``hil sweep``: a validation campaign of closed-loop runs on Dask, and its report.

    hil sweep CAMPAIGN.toml --out DIR [--workers N | --scheduler ADDRESS] [--resume]
    hil sweep report DIR

Exit status: 0 when every run in DIR passed, 1 when one failed or raised, 2 on a
user error. The campaign file is described in hil/campaign/spec.py and the README.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from hil.errors import UserError


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sweep",
        help="run a campaign of closed-loop runs on Dask; `hil sweep report DIR` writes its report",
        description=__doc__.splitlines()[0],
        epilog=(
            "`hil sweep report DIR` writes DIR/report/index.html and its images from the results in DIR. "
            "Exit status: 0 when every run in DIR passed, 1 when one failed or raised, 2 on a user error."
        ),
    )
    p.add_argument("campaign", metavar="CAMPAIGN.toml|report", help="the campaign file, or `report`")
    p.add_argument("dir", nargs="?", type=Path, metavar="DIR", help="with `report`: the results directory")
    p.add_argument("--out", type=Path, metavar="DIR", help="the results directory (required for a campaign)")
    p.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="worker processes of the embedded local cluster (default: one per core; 0: serially in this "
        "process, where a run stuck outside its loop is not stopped)",
    )
    p.add_argument("--scheduler", metavar="ADDRESS", help="a running Dask scheduler, e.g. tcp://HOST:8786")
    p.add_argument("--resume", action="store_true", help="go on with the results in DIR: run only what they lack")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--where",
        action="append",
        metavar="AXIS=VALUE",
        help="with `report`: only the runs at this value of an axis (repeatable), into DIR/report-AXIS=VALUE",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.campaign == "report":
        extra = [o for o, v in (("--out", args.out), ("--workers", args.workers), ("--scheduler", args.scheduler),
                                ("--resume", args.resume)) if v not in (None, False)]  # fmt: skip
        if extra:
            raise UserError(f"hil sweep report DIR takes no {', '.join(extra)}: the results directory is DIR")
        return _report(args)
    if args.where:
        raise UserError("--where goes with `hil sweep report DIR`: it selects the runs a report shows")
    if args.dir is not None:
        raise UserError(f"unexpected argument {args.dir}: the results directory goes after --out")
    if args.out is None:
        raise UserError("--out DIR is required: where the results go")
    if args.workers is not None and not 0 <= args.workers <= 1024:
        raise UserError(f"--workers must be in 0..1024, got {args.workers}")
    if args.workers is not None and args.scheduler is not None:
        raise UserError("--workers and --scheduler exclude each other: a scheduler has its own workers")
    from hil.campaign.engine import cluster, quiet_runs, run_campaign
    from hil.campaign.spec import load_campaign
    from hil.campaign.store import read_results
    from hil.paths import make_output_dir

    campaign = load_campaign(args.campaign)
    if not (args.resume and args.out.is_dir()):
        make_output_dir(args.out, "--out")
    quiet_runs()  # their log lines would tear the progress bar apart
    print(f"campaign {campaign.name}: {campaign.n_runs} runs, results in {args.out}", flush=True)
    if campaign.n_runs > 10_000:  # resolving them takes a while (about 0.5 ms a run) before the first starts
        print(f"resolving and checking {campaign.n_runs} runs ...", flush=True)
    if args.workers == 0:
        tally = run_campaign(campaign, args.out, resume=args.resume, progress=not args.no_progress)
    else:
        import distributed  # noqa: F401 -- its loggers exist from here on

        _quiet_dask()
        with cluster(args.workers, args.scheduler) as client:
            _quiet_dask()
            n = len(client.nthreads())
            where = args.scheduler or f"a local cluster of {n} worker{'s' if n != 1 else ''}"
            print(f"on {where}")
            tally = run_campaign(campaign, args.out, client=client, resume=args.resume, progress=not args.no_progress)
    print(tally.line)
    rows = read_results(args.out)
    bad = rows.num_rows - sum(rows.column("passed").to_pylist())
    print(f"results: {rows.num_rows - bad} of {rows.num_rows} runs passed; report: hil sweep report {args.out}")
    return 1 if bad else 0


def _report(args: argparse.Namespace) -> int:
    if args.dir is None:
        raise UserError("hil sweep report DIR: which results directory?")
    from hil.campaign.report import write_report

    where = {}
    for item in args.where or ():
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise UserError(f"--where {item}: give AXIS=VALUE, e.g. --where controller.mpc.preset=road")
        if name.strip() in where:
            raise UserError(f"--where {name.strip()} is given twice: a run has one value of an axis")
        where[name.strip()] = value.strip()
    page, *files = write_report(args.dir, where)
    images = [p for p in files if p.suffix == ".png"]
    replays = len(files) - len(images)
    print(f"wrote {page}, {len(images)} images and {replays // 2} failed runs' files to replay them")
    return 0


def _quiet_dask() -> None:
    """Dask logs every worker's start and stop at INFO, each of its loggers set
    on its own; and its errors (a scheduler gone) with a traceback each, where
    the message says it and ``error:`` says what to do."""
    for name in list(logging.root.manager.loggerDict):
        if name == "distributed" or name.startswith("distributed."):
            logging.getLogger(name).setLevel(logging.WARNING)
    for handler in logging.getLogger().handlers:
        if not any(isinstance(f, _NoDaskTracebacks) for f in handler.filters):
            handler.addFilter(_NoDaskTracebacks())


class _NoDaskTracebacks(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        if record.name.startswith("distributed"):
            record.exc_info, record.exc_text = None, None
        return True
