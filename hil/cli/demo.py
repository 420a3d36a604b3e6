"""``hil demo``: plant and controller over CAN on the paper's lane change.

On a host with vcan0 the two run as separate processes on it (``plant run`` and
``hil run``, in lock-step). Elsewhere they run in this process, in two threads,
on python-can's in-process ``virtual`` bus; the demo says which.
"""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
from dataclasses import replace
from pathlib import Path

from hil.config.settings import load_config
from hil.paths import check_writable, make_output_dir
from hil.tools.pairing import controller_config_for, run_in_process, run_two_processes, with_throwaway_keys
from hil.wire.bus import host_has_vcan
from plant.faults import parse_fault
from plant.scenario import BUILTIN, load_scenario

log = logging.getLogger(__name__)


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="plant and controller over CAN on the paper's lane change",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("--scenario", default="lane_change", help=f"built-in name ({', '.join(BUILTIN)}) or a .toml file")
    p.add_argument(
        "--config",
        type=Path,
        metavar="FILE",
        help="the controller's configuration (default: the defaults, with the scenario's vehicle and latencies)",
    )
    p.add_argument("--out", type=Path, metavar="DIR", help="write the time series, CAN log and figures into DIR")
    p.add_argument("--json", type=Path, metavar="PATH", help="write the plant's summary as JSON")
    p.add_argument("--channel", default="vcan0", help="SocketCAN channel to use when the host has it (default vcan0)")
    p.add_argument("--in-process", action="store_true", help="use the in-process virtual bus even if vcan0 exists")
    p.add_argument(
        "--auth",
        action="store_true",
        help="authenticated frames (dbc/hil_secoc.dbc) with throw-away keys (as for a --config with [secoc])",
    )
    p.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="KIND@START+DURATION[:k=v,...]",
        help="inject a fault in the plant (repeatable), e.g. loss@12+0.3:message=IMU",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario)
    config = load_config(args.config) if args.config is not None else controller_config_for(scenario)
    if args.fault:
        scenario = replace(scenario, faults=scenario.faults + tuple(parse_fault(f) for f in args.fault))
    out = args.out
    # In the order they are made: --json may lie inside the --out directory.
    if out is not None:
        make_output_dir(out, "--out")
    if args.json is not None:
        check_writable(args.json, "--json")
    with tempfile.TemporaryDirectory(prefix="hil-demo-keys-") as keys_dir:
        # A simulation never uses a configuration's own keys: its plant's counters, started
        # at 0 under them, would make frames a replay could use against the real nodes.
        if args.auth or config.secoc.key_file is not None:
            config = with_throwaway_keys(config, Path(keys_dir))
        if not args.in_process and host_has_vcan(args.channel):
            print(f"{args.channel} found: plant and controller run as two processes on SocketCAN")
            faults = [arg for f in args.fault for arg in ("--fault", f)]
            summary, series = run_two_processes(args.scenario, config, args.channel, out, faults)
        else:
            print("no vcan0 on this host: plant and controller run in this process on python-can's virtual bus")
            summary, series = run_in_process(scenario, out, config=config)
    from plant.run import format_summary

    print(format_summary(summary))
    if args.json is not None:
        args.json.write_text(json.dumps(summary, indent=2) + "\n")
        print(f"wrote {args.json}")
    if out is not None:
        from hil.tools.plots import plot_run

        for path in plot_run(series, out):
            print(f"wrote {path}")
    return 0
