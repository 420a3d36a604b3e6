"""The online estimates kept across restarts: a small JSON file, written
atomically (hil/paths.py) by ``hil run`` every :data:`SAVE_INTERVAL_S` and at
its stop, read at its start. A file that cannot be used is a warning and the
configuration's values, never a refusal: the estimates are a head start, not
the configuration."""

from __future__ import annotations

import json
import logging
import threading
from pathlib import Path

from hil.errors import UserError
from hil.paths import write_json_atomically

log = logging.getLogger(__name__)

SAVE_INTERVAL_S = 10.0
MAX_BYTES = 64 * 1024  #: a state is a few hundred bytes; a larger file is not one


def load(path: Path) -> tuple[dict | None, str]:
    """``(state, "")``, or ``(None, why)`` when there is none to use."""
    try:
        if not path.exists():
            return None, "none kept yet"
        if not path.is_file():
            return None, "not a file"
        if path.stat().st_size > MAX_BYTES:
            return None, f"over {MAX_BYTES} bytes"
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as err:
        return None, f"unreadable ({type(err).__name__}: {err})"
    if not isinstance(doc, dict):
        return None, "not a JSON object"
    return doc, ""


def save(path: Path, state: dict) -> None:
    try:
        write_json_atomically(path, state)
    except OSError as err:
        raise UserError(f"{path}: cannot write the adaptation state: {err.strerror or err}") from None


def check_writable(path: Path) -> None:
    """Before the loop starts: the file must be writable (it is written later, from a thread)."""
    from hil.paths import check_writable as writable

    writable(path, "adaptation.state_file")


class Saver:
    """Writes ``state()`` every :data:`SAVE_INTERVAL_S` from a thread of its
    own (the control loop never waits on a disk), and once more at :meth:`stop`."""

    def __init__(self, path: Path, state, interval_s: float = SAVE_INTERVAL_S) -> None:
        self.path, self._state, self._interval = path, state, interval_s
        self._stop = threading.Event()
        self._last: dict | None = None
        self._thread = threading.Thread(target=self._run, name="adaptation-saver", daemon=True)
        self._thread.start()

    def _save(self) -> None:
        state = self._state()
        if state != self._last:
            try:
                save(self.path, state)
                self._last = state
            except UserError as err:
                log.warning("%s", err)

    def _run(self) -> None:
        while not self._stop.wait(self._interval):
            self._save()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self._save()
