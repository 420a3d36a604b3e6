"""Reading a recorded CAN log (.log, .asc, .blf) for the tools that look at
one (``hil bench --log``, ``hil identify``): every frame, or one clear error."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from hil.errors import UserError


def messages(path: Path, what: str) -> Iterator:
    """The data frames of ``path``, as python-can's ``Message``; ``what`` names
    the option or argument the path came from, for the error."""
    import can

    if not path.is_file():
        reason = "not a file" if path.exists() else "no such file"
        raise UserError(f"cannot read the CAN log {path} ({what}): {reason}")
    try:
        for msg in can.LogReader(str(path)):
            if not (msg.is_error_frame or msg.is_remote_frame):
                yield msg
    except Exception as err:
        # python-can's readers raise whatever their parser meets in a random, empty or
        # truncated file (struct.error, zlib.error, EOFError, IndexError, BLFParseError,
        # UnicodeDecodeError, ...): any of them means this file is not a log we can read.
        raise UserError(f"cannot read the CAN log {path} ({what}): {type(err).__name__}: {err}") from err
