"""``plant``: the plant emulator's command line."""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING

from hil.errors import run_main

if TYPE_CHECKING:
    import argparse


# The command's modules (numpy, python-can, cantools) are imported when the
# parser is built, inside run_main: a Ctrl-C while they load is then an
# ``error: interrupted`` like one at any later point.
def build_parser() -> argparse.ArgumentParser:
    import argparse
    from pathlib import Path

    from hil.wire.matrix import DEFAULT_DBC
    from plant.run import cmd_run
    from plant.scenario import BUILTIN

    parser = argparse.ArgumentParser(prog="plant", description="Vehicle, steering and sensor emulator on CAN.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    run = sub.add_parser("run", help="drive a scenario over the bus", description="Drive a scenario over the bus.")
    run.add_argument("--scenario", default="lane_change", help=f"built-in name ({', '.join(BUILTIN)}) or a .toml file")
    run.add_argument("--interface", default=None, help="python-can interface (default: python-can's configuration)")
    run.add_argument("--channel", default=None, help="python-can channel, e.g. vcan0")
    mode = run.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", action="store_true", help="advance one step per EPS_CMD received (deterministic)")
    mode.add_argument("--realtime", action="store_true", help="pace at the sensor rates (the default)")
    run.add_argument(
        "--wait-for-controller",
        action="store_true",
        help="real time: repeat step 0 until a controller answers (up to --startup-timeout), then start the clock",
    )
    run.add_argument("--duration", type=float, help="override the scenario's duration, s")
    run.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="KIND@START+DURATION[:k=v,...]",
        help="inject a fault (repeatable; added to the scenario's): e.g. loss@10+0.5:message=CAM_LANE",
    )
    run.add_argument("--dbc", type=Path, default=DEFAULT_DBC, help="CAN matrix (default: dbc/hil.dbc)")
    run.add_argument("--keys", type=Path, help="SecOC key file, for an authenticated matrix (dbc/hil_secoc.dbc)")
    run.add_argument("--freshness", type=Path, help="file where the plant reserves its freshness values (with --keys)")
    run.add_argument("--log", type=Path, help="write a CAN log (.log candump, .asc or .blf)")
    run.add_argument("--series", type=Path, help="write the run's time series as CSV")
    run.add_argument("--json", type=Path, help="write the summary as JSON")
    run.add_argument("--command-timeout", type=float, default=5.0, help="lock-step wait for EPS_CMD, s (default 5)")
    run.add_argument(
        "--startup-timeout",
        type=float,
        default=120.0,
        help="wait for a controller to start (lock-step, --wait-for-controller), s (default 120)",
    )
    run.set_defaults(func=cmd_run)
    return parser


def main(argv: list[str] | None = None) -> int:
    return run_main(build_parser, argv, "plant")


if __name__ == "__main__":
    sys.exit(main())
