"""The plant's CAN log: opened with a clear error, and pushed to the operating
system at a bounded interval, so that a killed plant loses at most the last
``FLUSH_INTERVAL_S`` of it (see the README's plant section)."""

from __future__ import annotations

from pathlib import Path

import can

from hil.errors import UserError

FLUSH_INTERVAL_S = 1.0  #: wall time between flushes of the CAN log


def open_log(path: Path, channel: str | None = None) -> can.Listener:
    """A python-can writer for ``path``, by its suffix (``.log``, ``.asc``, ``.blf``).

    The frames received carry the bus's channel; the plant's own have none, and
    the candump writer would name them ``vcan0``: with ``channel`` it names
    them as the bus is named, so one bus has one channel in the log."""
    try:
        if channel is not None and path.suffix == ".log":
            return can.Logger(str(path), channel=channel)
        return can.Logger(str(path))
    except OSError as err:
        raise UserError(f"cannot write {path}: {err.strerror or err}") from None


def flush(writer: can.Listener) -> None:
    """Hand what ``writer`` buffers to the operating system (not to the disk:
    a killed process loses nothing the kernel has; a power cut may).

    The text writers (``.log``, ``.asc``) only need their file flushed. A
    ``BLFWriter`` also holds a whole log container (128 KiB before compression,
    about six seconds of the plant's traffic) and writes one only when it is
    full; its ``_flush()``, which its own ``stop()`` calls, compresses and
    writes the container so far. python-can has no public call for that, so a
    flushed ``.blf`` has a container per flush: a little less compression. Its
    file header, with the start time that readers add to every frame's time
    stamp, the object count and the file size, is written at the start with
    placeholders and completed by ``stop()``; it is rewritten here as ``stop()``
    does, so that a killed log has the right times too."""
    if isinstance(writer, can.BLFWriter):
        _flush_blf(writer)
    file = getattr(writer, "file", None)
    if file is not None and not file.closed:
        file.flush()


def _flush_blf(writer: can.BLFWriter) -> None:
    if writer.file.closed:
        return
    writer._flush()
    if writer.file.seekable():
        end = writer.file.tell()
        writer.file.seek(0)
        writer._write_header(end)
        writer.file.seek(end)
