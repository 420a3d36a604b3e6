"""Output paths checked before a run, so that a long run does not end by losing
its results to a path that cannot be written.

The checks really write: a directory that is read-only, on a read-only file
system or full of someone else's files is found by trying, not by looking at
permission bits (which root ignores and which say nothing about ``EROFS``).
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path

from hil.errors import UserError


def check_writable(path: Path, what: str) -> None:
    """Raise :class:`UserError` unless ``path`` can be written as a file now.

    ``what`` names the option or file the user gave (``"--json"``), for the
    message. An existing file is opened for appending and left unchanged; a
    new one is created and removed again, so a run that fails later leaves no
    empty file behind.
    """
    if path.is_dir():
        raise UserError(f"cannot write {path} ({what}): it is a directory")
    parent = path.parent
    if not parent.is_dir():
        raise UserError(f"cannot write {path} ({what}): directory {parent} does not exist")
    existed = path.exists()
    try:
        # O_NONBLOCK: a FIFO without a reader is an error now, not a hang.
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NONBLOCK, 0o666)
        try:
            # Writing nothing changes no file, but is refused where a write would
            # be: /proc's files open for writing even for root, then fail (EIO).
            os.write(fd, b"")
        finally:
            os.close(fd)
    except OSError as err:
        raise UserError(f"cannot write {path} ({what}): {err.strerror}") from err
    if not existed:
        path.unlink(missing_ok=True)


def make_output_dir(path: Path, what: str) -> None:
    """Create directory ``path`` (with its parents) and check that files can be
    written into it; :class:`UserError` if not."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UserError(f"cannot create output directory {path} ({what}): {err.strerror}") from err
    try:
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as err:
        raise UserError(f"cannot write into output directory {path} ({what}): {err.strerror}") from err


def write_json_atomically(path: Path, doc: dict) -> None:
    """Write ``doc`` as JSON through a new private file in the same directory,
    fsync it, rename it over ``path`` and fsync the directory: after a crash
    the file is the old one or the new one, never a mix, and the rename holds.
    Raises OSError."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(doc, fh, sort_keys=True)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    dirfd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(dirfd)
    finally:
        os.close(dirfd)
