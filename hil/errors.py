"""Exceptions that reach the user. Each CLI prints ``error: <message>`` for a
:class:`UserError` and exits 2, without a traceback (:func:`run_command`)."""

from __future__ import annotations

import contextlib
import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # imported where they are used: a Ctrl-C while they load is then caught too
    import argparse
    from collections.abc import Callable, Iterator, Sequence

INTERRUPTED = 130  #: exit status after Ctrl-C, as a shell reports a SIGINT (128 + 2)


class UserError(Exception):
    """A mistake in what the user asked for: a bad option, file or value."""


_interrupt_seen = False  # a Ctrl-C reached the handler of run_main


def _on_sigint(signum, frame) -> None:
    global _interrupt_seen
    _interrupt_seen = True
    raise KeyboardInterrupt


def check_interrupted() -> None:
    """Raise KeyboardInterrupt, in the main thread, if a Ctrl-C came whose
    KeyboardInterrupt was lost.

    CPython raises it wherever the main thread is when the handler runs, and
    C code that clears the error there loses it: seen under load while
    ``xml.etree`` imported ``_elementtree``, after which ``hil bench`` ran its
    100 000 cycles to the end. Long loops call this now and then; a thread of
    theirs (a plant run beside the test that drives it) goes on.
    """
    if _interrupt_seen:
        import threading

        if threading.current_thread() is threading.main_thread():
            raise KeyboardInterrupt


def _after_a_ctrl_c(err: Exception) -> bool:
    """Whether ``err`` is what a Ctrl-C broke off: an ImportError that C code
    left in place of the KeyboardInterrupt, or a user error of the half-done
    work. Anything else, a bug in a clean-up say, keeps its traceback."""
    return _interrupt_seen and isinstance(err, (ImportError, UserError))


@contextlib.contextmanager
def _remembering_sigint() -> Iterator[None]:
    """Python's SIGINT handler, and a note that it ran, for :func:`check_interrupted`.

    Only where Python's own handler is installed, in the main thread: an
    ignored SIGINT (a background job of a shell without job control) stays
    ignored, and a handler of the caller's stays too.
    """
    import signal  # here, not at the top: a Ctrl-C while they load is caught too
    import threading

    global _interrupt_seen
    ours = threading.current_thread() is threading.main_thread()
    ours = ours and signal.getsignal(signal.SIGINT) is signal.default_int_handler
    if not ours:
        yield
        return
    _interrupt_seen = False
    signal.signal(signal.SIGINT, _on_sigint)
    try:
        yield
    finally:
        try:
            signal.signal(signal.SIGINT, signal.default_int_handler)
        finally:  # after: a Ctrl-C in between would leave the note set for later library calls
            _interrupt_seen = False


def run_command(args: argparse.Namespace, program: str) -> int:
    """Run a parsed subcommand the way every command line of the project does:
    logging to stderr, user errors as ``error: ...`` and exit status 2."""
    import logging

    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s {program} %(levelname)s %(name)s: %(message)s")
    try:
        status = int(args.func(args) or 0)
        check_interrupted()  # the work ended, but a Ctrl-C asked it to stop and was lost on the way
        return status
    except KeyboardInterrupt:
        return interrupted()
    except Exception as err:
        if _after_a_ctrl_c(err):
            return interrupted()
        if isinstance(err, UserError):
            print(f"error: {err}", file=sys.stderr)
            return 2
        raise


def run_main(build_parser: Callable[[], argparse.ArgumentParser], argv: Sequence[str] | None, program: str) -> int:
    """Build the parser, parse ``argv`` and run the subcommand (:func:`run_command`).

    Building the parser imports the subcommands' modules, which takes a while:
    a Ctrl-C there ends in ``error: interrupted`` too, not in a traceback.
    """
    try:
        with _remembering_sigint():
            try:
                args = build_parser().parse_args(argv)
                check_interrupted()
            except Exception as err:
                if _after_a_ctrl_c(err):
                    return interrupted()
                raise
            return run_command(args, program)
    except KeyboardInterrupt:
        return interrupted()


def interrupted() -> int:
    print("error: interrupted", file=sys.stderr)
    return INTERRUPTED
