"""Exceptions that reach the user. Each CLI prints ``error: <message>`` for a
:class:`UserError` and exits 2, without a traceback (:func:`run_command`)."""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # imported where they are used: a Ctrl-C while they load is then caught too
    import argparse
    from collections.abc import Callable, Sequence

INTERRUPTED = 130  #: exit status after Ctrl-C, as a shell reports a SIGINT (128 + 2)


class UserError(Exception):
    """A mistake in what the user asked for: a bad option, file or value."""


def run_command(args: argparse.Namespace, program: str) -> int:
    """Run a parsed subcommand the way every command line of the project does:
    logging to stderr, user errors as ``error: ...`` and exit status 2."""
    import logging

    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s {program} %(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return interrupted()


def run_main(build_parser: Callable[[], argparse.ArgumentParser], argv: Sequence[str] | None, program: str) -> int:
    """Build the parser, parse ``argv`` and run the subcommand (:func:`run_command`).

    Building the parser imports the subcommands' modules, which takes a while:
    a Ctrl-C there ends in ``error: interrupted`` too, not in a traceback.
    """
    try:
        args = build_parser().parse_args(argv)
    except KeyboardInterrupt:
        return interrupted()
    return run_command(args, program)


def interrupted() -> int:
    print("error: interrupted", file=sys.stderr)
    return INTERRUPTED
