"""Exceptions that reach the user. Each CLI prints ``error: <message>`` for a
:class:`UserError` and exits 2, without a traceback (:func:`run_command`)."""

import argparse
import logging
import sys


class UserError(Exception):
    """A mistake in what the user asked for: a bad option, file or value."""


def run_command(args: argparse.Namespace, program: str) -> int:
    """Run a parsed subcommand the way every command line of the project does:
    logging to stderr, user errors as ``error: ...`` and exit status 2."""
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s {program} %(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
