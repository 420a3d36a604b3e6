"""Authenticated frames in the style of AUTOSAR SecOC profile 1 ("24Bit-CMAC-8Bit-FV").

A secured frame is the authentic PDU (bytes 0-7, E2E protected as in the
classic matrix) followed by the low bits of the message's freshness value and
the truncated MAC: the first bytes of the AES-128-CMAC (RFC 4493, from the
`cryptography` package) over

    SecOCDataID (2 bytes, big-endian) | authentic PDU | full freshness value (8 bytes, big-endian)

The freshness value is a 64-bit counter per message. Its sender reserves values
in a file before it uses them (:class:`FreshnessStore`), so that no value is
used twice, even across a crash. A receiver rebuilds the full value as the
smallest one above the last it accepted whose low bits are those in the frame,
and verifies the MAC with it: a frame whose freshness is not newer (a replay)
cannot verify. A receiver that has no freshness value for a message (after its
own start, or when the sender restarted further ahead than the window of 256
frames) asks for one: ``FV_SYNC_REQ`` carries a random nonce, and the sender
answers with ``FV_SYNC`` (its next value, authenticated with the message's key
over the nonce), so that no recorded answer can be replayed either.

Pure apart from reading the key file and the freshness file at start-up (and
writing the latter when a reservation runs out); no clock.
"""

from __future__ import annotations

import enum
import fcntl
import itertools
import json
import os
import stat
import tomllib
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms

from hil.errors import UserError

KEY_BYTES = 16
FRESHNESS_BYTES = 8
MAX_FRESHNESS = (1 << 64) - 1
#: Values a sender reserves at a time: a start skips what is left of the last
#: reservation. 2^32 frames are 497 days of a 10 ms message, so the file is
#: written once per start; 2^32 starts exhaust the 64-bit counter.
RESERVATION = 1 << 32
#: A receiver asks for the freshness value again after this many frames of the
#: message failed verification since its last request (100 ms of a 10 ms message).
RETRY_FRAMES = 10
NONCE_BYTES = 8


class KeyFileError(UserError):
    """The key file is missing, malformed, or readable by others."""


class FreshnessError(UserError):
    """The freshness file cannot be read or written, or the counter is exhausted."""


# -- keys -----------------------------------------------------------------------


class Keys:
    """128-bit keys by message name. Never printed: ``repr`` names the messages only."""

    def __init__(self, keys: dict[str, bytes], source: str) -> None:
        self._keys = dict(keys)
        self.source = source

    def __repr__(self) -> str:
        return f"Keys({self.source}: {', '.join(sorted(self._keys))})"

    def __contains__(self, name: str) -> bool:
        return name in self._keys

    def key(self, name: str) -> bytes:
        try:
            return self._keys[name]
        except KeyError:
            raise KeyFileError(f"{self.source}: no key for {name}") from None


def check_private(path: Path, what: str, error: type[UserError]) -> os.stat_result:
    """A regular file that neither group nor others may read or write."""
    try:
        st = path.stat()
    except FileNotFoundError:
        raise error(f"{path}: no such {what}") from None
    except OSError as err:
        raise error(f"{path}: cannot read the {what}: {err.strerror or err}") from None
    if not stat.S_ISREG(st.st_mode):
        raise error(f"{path}: the {what} must be a regular file")
    if st.st_mode & 0o077:
        raise error(
            f"{path}: the {what} is open to group or others (mode {stat.S_IMODE(st.st_mode):04o}); chmod 600 it"
        )
    return st


def load_keys(path: str | Path, needed: Iterable[str]) -> Keys:
    """The keys of ``needed`` from a TOML file: a ``[keys]`` table of
    ``MESSAGE = "32 hex digits"``. Refused: a missing file, one open to group
    or others, a malformed one, a missing, short, repeated or all-zero key.
    No message ever contains a key."""
    path = Path(path)
    check_private(path, "key file", KeyFileError)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as err:
        raise KeyFileError(f"{path}: cannot read the key file: {err}") from None
    except tomllib.TOMLDecodeError:
        # The decoder's message can quote the offending line: a key.
        raise KeyFileError(f"{path}: the key file is not valid TOML") from None
    if set(doc) != {"keys"} or not isinstance(doc["keys"], dict):
        raise KeyFileError(f"{path}: the key file must hold exactly one table, [keys]")
    keys: dict[str, bytes] = {}
    for name, value in doc["keys"].items():
        try:
            key = bytes.fromhex(value) if isinstance(value, str) else b""
        except ValueError:
            key = b""
        if len(key) != KEY_BYTES:
            raise KeyFileError(f"{path}: the key of {name} must be 32 hexadecimal digits (128 bits)")
        if not any(key):
            raise KeyFileError(f"{path}: the key of {name} is all zeros (a placeholder, not a key)")
        keys[name] = key
    for name in needed:
        if name not in keys:
            raise KeyFileError(f"{path}: no key for {name}")
    seen: dict[bytes, str] = {}
    for name, key in keys.items():
        if key in seen:  # a key used twice lets a frame of one message pass as the other's
            raise KeyFileError(f"{path}: {seen[key]} and {name} have the same key")
        seen[key] = name
    return Keys(keys, str(path))


# -- the freshness a sender keeps -------------------------------------------------


class FreshnessStore:
    """The sender's reservations: ``{message: first value not yet reserved}`` in
    a JSON file, replaced atomically. A missing file starts every counter at 0
    (a new key: see the README's key rotation)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._next: dict[str, int] = {}
        if not self.path.parent.is_dir():
            raise FreshnessError(f"{self.path}: its directory does not exist")
        self._lock = self._take_lock()
        if self.path.exists():
            check_private(self.path, "freshness file", FreshnessError)
            try:
                doc = json.loads(self.path.read_text(encoding="utf-8"))
            except (OSError, UnicodeDecodeError, ValueError) as err:
                # Starting again at 0 would send values the receivers have seen: refuse.
                raise FreshnessError(f"{self.path}: the freshness file cannot be read: {err}") from None
            if not isinstance(doc, dict) or not all(
                isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= MAX_FRESHNESS + 1 for v in doc.values()
            ):
                raise FreshnessError(f"{self.path}: the freshness file must map messages to counters 0..2^64")
            self._next = dict(doc)

    def _take_lock(self):
        """Two processes on one file would each write back the other's old
        reservations, and a value would be used twice: the second is refused."""
        lock = self.path.with_name(self.path.name + ".lock")
        try:
            fh = open(lock, "a")  # noqa: SIM115 - held for the life of the store
        except OSError as err:
            raise FreshnessError(f"{lock}: cannot open the lock file: {err.strerror or err}") from None
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.close()
            raise FreshnessError(f"{self.path}: the freshness file is in use by another process") from None
        return fh

    def close(self) -> None:
        """Release the file for another process (a restart in the same one, in tests)."""
        self._lock.close()

    def reserve(self, name: str) -> tuple[int, int]:
        """``(first, end)``: values ``first <= v < end`` are this sender's to use;
        written to the file before it returns."""
        first = self._next.get(name, 0)
        if first > MAX_FRESHNESS:
            raise FreshnessError(f"{self.path}: the freshness of {name} is exhausted; rotate its key")
        end = min(first + RESERVATION, MAX_FRESHNESS + 1)
        self._next[name] = end
        self._write()
        return first, end

    def _write(self) -> None:
        tmp = self.path.with_name(self.path.name + ".tmp")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                json.dump(self._next, fh, sort_keys=True)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, self.path)
        except OSError as err:
            raise FreshnessError(f"{self.path}: cannot write the freshness file: {err.strerror or err}") from None


class _Sender:
    """The freshness counter of one message this node sends."""

    def __init__(self, name: str, store: FreshnessStore) -> None:
        self.name = name
        self.store = store
        first, self._end = store.reserve(name)
        self._count = itertools.count(first)  # next() is atomic: the deadline guard's thread may encode too
        self.peek = first

    def next(self) -> int:
        value = next(self._count)
        if value >= self._end:  # once per 2^32 frames
            first, self._end = self.store.reserve(self.name)
            if value < first:  # the store's next value is the end of ours
                value = first
            self._count = itertools.count(value + 1)
        self.peek = value + 1
        return value


# -- the layer ------------------------------------------------------------------


@dataclass(frozen=True)
class Secured:
    """Where a message's SecOC fields are (read from the DBC by :mod:`hil.wire.matrix`)."""

    secoc_data_id: int
    authentic_length: int  #: bytes 0.. of the authentic PDU
    fv_offset: int  #: byte of the truncated freshness value
    fv_bits: int
    mac_offset: int  #: first byte of the truncated MAC, most significant byte first
    mac_bytes: int


@dataclass(frozen=True)
class SyncLayout:
    """FV_SYNC and FV_SYNC_REQ, as the matrix defines them."""

    sync_id: int
    sync_length: int
    sync_data_id: int  #: FV_SYNC's own SecOCDataID: its MACs cannot pass as a frame's
    request_id: int
    request_length: int
    mac_bytes: int  #: of FV_SYNC's MAC


class Verdict(enum.Enum):
    OK = "ok"
    NOT_SYNCED = "not_synced"  #: no freshness value for the message yet: dropped, not counted as an attack
    NOT_AUTHENTIC = "not_authentic"  #: the MAC does not verify: a forgery, a replay or a wrong key


class _Receiver:
    """What a receiver knows of one message's freshness."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.floor: int | None = None  #: the smallest value still acceptable; None: not synchronised
        self.nonce: bytes | None = None  #: of the outstanding FV_SYNC_REQ
        self.failures = 0  #: frames that failed since the last request
        self.sync_failed = False  #: an FV_SYNC for it did not verify (a wrong key)
        self.rejected = 0  #: frames whose MAC did not verify
        self.unsynced = 0  #: frames dropped while not synchronised
        self.syncs = 0  #: FV_SYNC answers taken


class SecOC:
    """Securing and verifying one node's frames.

    ``entries`` are the matrix's secured messages by name (each with
    ``.secured`` and ``.frame_id``); ``sends`` and ``receives`` name the ones
    this node sends and verifies. Frames to send (sync requests and answers)
    collect in :meth:`take_outgoing`. ``nonce`` makes the requests' nonces
    (``os.urandom`` unless a test fixes it)."""

    def __init__(
        self,
        entries: dict,
        layout: SyncLayout,
        keys: Keys,
        store: FreshnessStore | None,
        *,
        sends: Iterable[str],
        receives: Iterable[str],
        nonce: Callable[[int], bytes] = os.urandom,
    ) -> None:
        self.layout = layout
        self._nonce = nonce
        sends, receives = tuple(sends), tuple(receives)
        if sends and store is None:
            raise FreshnessError("a node that sends authenticated frames needs a freshness file")
        self._auth = {}
        self._by_data_id = {}
        for name in (*sends, *receives):
            entry = entries[name]
            sec = entry.secured
            base = cmac.CMAC(algorithms.AES128(keys.key(name)))
            self._auth[name] = (base, sec.secoc_data_id.to_bytes(2, "big"), sec)
            self._by_data_id[sec.secoc_data_id] = name
        self._store = store
        self._senders = {name: _Sender(name, store) for name in sends}
        self.receivers = {name: _Receiver(name) for name in receives}
        self._sync_prefix = layout.sync_data_id.to_bytes(2, "big")
        self._outgoing: list[tuple[int, bytes]] = []
        self.sync_rejected = 0  #: FV_SYNC frames that did not verify or answered no request of ours
        self.answers = 0  #: FV_SYNC frames this node sent

    # -- MACs ------------------------------------------------------------------

    def _mac(self, name: str, data: bytes, n: int) -> bytes:
        base, _, _ = self._auth[name]
        c = base.copy()  # a copy of the keyed context: a third of making a new one
        c.update(data)
        return c.finalize()[:n]

    # -- send ------------------------------------------------------------------

    def secure(self, name: str, buf: bytearray) -> None:
        """Fill in the freshness value's low bits and the MAC of ``buf`` (in
        place; the authentic PDU must be final)."""
        _, prefix, sec = self._auth[name]
        fv = self._senders[name].next()
        buf[sec.fv_offset] = fv & ((1 << sec.fv_bits) - 1)
        pdu = bytes(buf[: sec.authentic_length])
        buf[sec.mac_offset : sec.mac_offset + sec.mac_bytes] = self._mac(
            name, prefix + pdu + fv.to_bytes(FRESHNESS_BYTES, "big"), sec.mac_bytes
        )

    def next_freshness(self, name: str) -> int:
        return self._senders[name].peek

    # -- receive ---------------------------------------------------------------

    def verify(self, name: str, data: bytes) -> str:
        """Verify a frame of ``name``; on success its freshness becomes the last
        accepted. A message this node does not receive (its own, echoed by the
        bus) is never authentic here: there is no freshness to judge it by."""
        rx = self.receivers.get(name)
        if rx is None:
            return Verdict.NOT_AUTHENTIC
        _, prefix, sec = self._auth[name]
        if rx.floor is None:
            self._failed(rx)
            if rx.sync_failed:
                rx.rejected += 1
                return Verdict.NOT_AUTHENTIC
            rx.unsynced += 1
            return Verdict.NOT_SYNCED
        mask = (1 << sec.fv_bits) - 1
        fv = (rx.floor & ~mask) | (data[sec.fv_offset] & mask)
        if fv < rx.floor:
            fv += mask + 1
        if fv <= MAX_FRESHNESS:
            expected = self._mac(
                name, prefix + bytes(data[: sec.authentic_length]) + fv.to_bytes(FRESHNESS_BYTES, "big"), sec.mac_bytes
            )
            if expected == bytes(data[sec.mac_offset : sec.mac_offset + sec.mac_bytes]):
                rx.floor = fv + 1
                rx.failures = 0
                return Verdict.OK
        rx.rejected += 1
        self._failed(rx)
        return Verdict.NOT_AUTHENTIC

    def _failed(self, rx: _Receiver) -> None:
        """Ask for the freshness value at once if never asked, then again every ``RETRY_FRAMES`` failures."""
        rx.failures += 1
        if rx.nonce is None or rx.failures >= RETRY_FRAMES:
            self.request(rx.name)

    def request(self, name: str) -> None:
        """Queue an FV_SYNC_REQ for ``name`` (a new nonce: an older answer no longer counts)."""
        rx = self.receivers[name]
        rx.nonce = self._nonce(NONCE_BYTES)
        rx.failures = 0
        _, _, sec = self._auth[name]
        data = bytearray(self.layout.request_length)
        data[0:2] = sec.secoc_data_id.to_bytes(2, "little")
        data[2:10] = rx.nonce
        self._outgoing.append((self.layout.request_id, bytes(data)))

    def start(self) -> None:
        """Ask for every received message's freshness (at start-up)."""
        for name in self.receivers:
            self.request(name)

    def on_sync_frame(self, frame_id: int, data: bytes) -> bool:
        """Take an FV_SYNC_REQ or FV_SYNC; False if ``frame_id`` is neither."""
        lay = self.layout
        if frame_id == lay.request_id:
            if len(data) == lay.request_length:
                self._answer(int.from_bytes(data[0:2], "little"), bytes(data[2:10]))
            return True
        if frame_id == lay.sync_id:
            if len(data) == lay.sync_length:
                self._take_sync(data)
            else:
                self.sync_rejected += 1
            return True
        return False

    def _sync_mac(self, name: str, data_id: int, fv: int, nonce: bytes) -> bytes:
        msg = self._sync_prefix + data_id.to_bytes(2, "big") + fv.to_bytes(FRESHNESS_BYTES, "big") + nonce
        return self._mac(name, msg, self.layout.mac_bytes)

    def _answer(self, data_id: int, nonce: bytes) -> None:
        name = self._by_data_id.get(data_id)
        if name not in self._senders:
            return  # another sender's message, or none
        fv = self._senders[name].peek
        data = bytearray(self.layout.sync_length)
        data[0:2] = data_id.to_bytes(2, "little")
        data[2:10] = fv.to_bytes(FRESHNESS_BYTES, "little")
        data[10:18] = nonce
        data[18 : 18 + self.layout.mac_bytes] = self._sync_mac(name, data_id, fv, nonce)
        self._outgoing.append((self.layout.sync_id, bytes(data)))
        self.answers += 1

    def _take_sync(self, data: bytes) -> None:
        data_id = int.from_bytes(data[0:2], "little")
        name = self._by_data_id.get(data_id)
        rx = self.receivers.get(name) if name is not None else None
        if rx is None:
            return  # an answer for another receiver's message
        nonce = bytes(data[10:18])
        if rx.nonce is None or nonce != rx.nonce:
            self.sync_rejected += 1  # not an answer to our outstanding request: old, or someone else's
            return
        fv = int.from_bytes(data[2:10], "little")
        if self._sync_mac(name, data_id, fv, nonce) != bytes(data[18 : 18 + self.layout.mac_bytes]):
            self.sync_rejected += 1
            rx.sync_failed = True
            return
        rx.nonce = None
        rx.sync_failed = False
        rx.syncs += 1
        # Only forward: an answer never makes a value acceptable again.
        rx.floor = fv if rx.floor is None else max(rx.floor, fv)

    def close(self) -> None:
        """Release the freshness file (for a restart within one process)."""
        if self._store is not None:
            self._store.close()

    def take_outgoing(self) -> list[tuple[int, bytes]]:
        out, self._outgoing = self._outgoing, []
        return out

    @property
    def rejected(self) -> int:
        """Frames whose MAC did not verify, over every received message."""
        return sum(rx.rejected for rx in self.receivers.values())


def for_node(
    matrix,
    key_file: Path | None,
    freshness_file: Path | None,
    *,
    sends: Iterable[str],
    receives: Iterable[str],
    nonce: Callable[[int], bytes] = os.urandom,
) -> SecOC | None:
    """The SecOC layer of a node on ``matrix`` (a :class:`hil.wire.matrix.CanMatrix`),
    with its first FV_SYNC_REQs queued; None for a CRC-only matrix. A key file
    without an authenticated matrix, or an authenticated matrix without one, is refused."""
    if not matrix.secured:
        if key_file is not None:
            raise UserError(
                f"{matrix.path} authenticates nothing, but a key file is given: use an authenticated matrix "
                "(dbc/hil_secoc.dbc) or no keys"
            )
        return None
    if key_file is None or (freshness_file is None and tuple(sends)):
        raise UserError(f"{matrix.path} is an authenticated matrix: it needs a key file and a freshness file")
    sends, receives = tuple(sends), tuple(receives)
    keys = load_keys(key_file, (*sends, *receives))
    store = FreshnessStore(freshness_file) if sends else None
    secoc = SecOC(matrix.by_name, matrix.sync, keys, store, sends=sends, receives=receives, nonce=nonce)
    secoc.start()
    return secoc
