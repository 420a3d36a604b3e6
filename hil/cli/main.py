"""``hil``: the controller's command line."""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING

from hil.errors import run_main

if TYPE_CHECKING:
    import argparse

# Imported when the parser is built, inside run_main (argparse too): with them
# numpy, scipy, PIQP and cantools take a second to import, and a Ctrl-C then
# must end in ``error: interrupted`` like one at any later point.
SUBCOMMANDS = ("run", "check", "identify", "adaptation", "demo", "paper", "bench", "tune", "sweep", "keys")


def build_parser() -> argparse.ArgumentParser:
    import argparse
    import importlib

    parser = argparse.ArgumentParser(
        prog="hil",
        description="Dual-prediction-horizon MPC lateral controller (CAN hardware-in-the-loop).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in SUBCOMMANDS:
        importlib.import_module(f"hil.cli.{name}").add_subparser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    return run_main(build_parser, argv, "hil")


if __name__ == "__main__":
    sys.exit(main())
