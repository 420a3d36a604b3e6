"""``hil``: the controller's command line."""

from __future__ import annotations

import argparse
import sys

from hil.cli import bench, demo, paper, run, tune
from hil.errors import run_command

SUBCOMMANDS = (run, demo, paper, bench, tune)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hil",
        description="Dual-prediction-horizon MPC lateral controller (CAN hardware-in-the-loop).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in SUBCOMMANDS:
        module.add_subparser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    return run_command(build_parser().parse_args(argv), "hil")


if __name__ == "__main__":
    sys.exit(main())
