"""The plant's CAN log: opened with a clear error."""

from __future__ import annotations

from pathlib import Path

import can

from hil.errors import UserError


def open_log(path: Path) -> can.Listener:
    """A python-can writer for ``path``, by its suffix (``.log``, ``.asc``, ``.blf``)."""
    try:
        return can.Logger(str(path))
    except OSError as err:
        raise UserError(f"cannot write {path}: {err.strerror or err}") from None
