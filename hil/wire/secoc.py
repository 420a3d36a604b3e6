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
import errno
import fcntl
import hashlib
import hmac
import json
import os
import secrets
import stat
import threading
import tomllib
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms

from hil.errors import UserError
from hil.paths import write_json_atomically

KEY_BYTES = 16
FRESHNESS_BYTES = 8
MAX_FRESHNESS = (1 << 64) - 1
#: Values a sender reserves at a time: a start skips what is left of the last
#: reservation. 2^32 frames are 497 days of a 10 ms message, so the file is
#: written once per start; 2^32 starts exhaust the 64-bit counter.
RESERVATION = 1 << 32
#: Without a clock (tests), a receiver asks again after this many failures.
RETRY_FRAMES = 3
#: A receiver takes its message as out of step when nothing of it has verified
#: (and no answer come) for this long, or three of its cycle times if longer
#: (LAT_REQUEST's 100 ms), and then asks; no more often than that either. A
#: flood of forgeries between the sender's genuine frames never makes it ask.
RESYNC_NS = 50_000_000
#: After asking, failures count as out of step (not forged) this long: the
#: answer's round trip. Failures after an answer, or with none by then, are forgeries.
ANSWER_WAIT_NS = 20_000_000
#: Requests a receiver without a freshness value makes, while its message's
#: frames keep arriving, before it calls them not authentic (a wrong key).
UNANSWERED_REQUESTS = 3
#: The nonces of answered requests a sender remembers: a recorded request
#: replayed gets no second answer.
SEEN_NONCES = 64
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

    def fingerprint(self, name: str) -> str:
        """What a freshness file records of the key it counts under: 64 bits of
        SHA-256 over a label and the key (no MAC under the traffic key, whose
        input could look like a frame's), which tells keys apart and reveals nothing."""
        return hashlib.sha256(b"hil freshness file key fingerprint\x00" + self.key(name)).hexdigest()[:16]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._keys)


def read_private(path: Path, what: str, error: type[UserError]) -> bytes:
    """The contents of a regular file of ours that neither group nor others
    may read or write, checked on the open file (no symlink, no race between
    the check and the read)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK)  # a FIFO must not block
    except FileNotFoundError:
        raise error(f"{path}: no such {what}") from None
    except OSError as err:
        if err.errno == errno.ELOOP:
            raise error(f"{path}: the {what} is a symbolic link; name the file itself") from None
        raise error(f"{path}: cannot read the {what}: {err.strerror or err}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise error(f"{path}: the {what} must be a regular file")
        if st.st_uid != os.geteuid():
            raise error(f"{path}: the {what} belongs to another user (uid {st.st_uid})")
        if st.st_mode & 0o077:
            raise error(
                f"{path}: the {what} is open to group or others (mode {stat.S_IMODE(st.st_mode):04o}); chmod 600 it"
            )
        with os.fdopen(os.dup(fd), "rb") as fh:
            return fh.read()
    except OSError as err:
        raise error(f"{path}: cannot read the {what}: {err.strerror or err}") from None
    finally:
        os.close(fd)


def write_new_keys(path: Path, names: Iterable[str]) -> None:
    """A key file of fresh random keys (``secrets``), created with mode 600,
    never over an existing file."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
    except FileExistsError:
        raise KeyFileError(f"{path}: exists; new keys go into a new file") from None
    except OSError as err:
        raise KeyFileError(f"{path}: cannot write the key file: {err.strerror or err}") from None
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        fh.write("# SecOC keys (AES-128), one per message: never share, never log\n[keys]\n")
        fh.write("".join(f'{name} = "{secrets.token_hex(16)}"\n' for name in names))


def load_keys(path: str | Path, needed: Iterable[str]) -> Keys:
    """The keys of ``needed`` from a TOML file: a ``[keys]`` table of
    ``MESSAGE = "32 hex digits"``. Refused: a missing file, one open to group
    or others, a malformed one, a missing, short, repeated or all-zero key.
    No message ever contains a key."""
    path = Path(path)
    raw = read_private(path, "key file", KeyFileError)
    try:
        doc = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise KeyFileError(f"{path}: the key file is not UTF-8 text") from None
    except (tomllib.TOMLDecodeError, RecursionError, MemoryError):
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
    """A sender's reservations, per message: the first value not yet reserved,
    and the fingerprint of the key it counts under, in a JSON file that
    :func:`init_freshness` creates and that is replaced atomically.

    A missing file is refused, not taken as zero: a counter that starts again
    under the same key would send values its receivers have seen, and a
    receiver that restarts would take recordings of them. A file of other keys
    is refused too."""

    def __init__(self, path: str | Path, keys: Keys) -> None:
        self.path = Path(path)
        self.keys = keys
        if not self.path.parent.is_dir():
            raise FreshnessError(f"{self.path}: its directory does not exist")
        self._lock = self._take_lock()
        try:
            raw = read_private(self.path, "freshness file", FreshnessError)
            self._doc = _parse_freshness(self.path, raw)
        except FreshnessError as err:
            self.close()
            if "no such" in str(err):
                raise FreshnessError(
                    f"{self.path}: no such freshness file. A new key starts its freshness values at 0: "
                    "`hil keys new` makes both; a lost file under an old key means a new key"
                ) from None
            raise

    def _take_lock(self):
        """Two processes on one file would each write back the other's old
        reservations, and a value would be used twice: the second is refused."""
        lock = self.path.with_name(self.path.name + ".lock")
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
        except OSError as err:
            raise FreshnessError(f"{lock}: cannot open the lock file: {err.strerror or err}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise FreshnessError(f"{self.path}: the freshness file is in use by another process") from None
        return fd

    def close(self) -> None:
        """Release the file for another process (a restart in the same one, in tests)."""
        if self._lock is not None:
            os.close(self._lock)
            self._lock = None

    def reserve(self, name: str) -> tuple[int, int]:
        """``(first, end)``: values ``first <= v < end`` are this sender's to use;
        written to the file before it returns."""
        entry = self._doc.get(name)
        fingerprint = self.keys.fingerprint(name)
        if entry is None or entry["key"] != fingerprint:
            raise FreshnessError(
                f"{self.path}: the freshness file holds no counter of {name} under this key; "
                "a new key needs a new file (`hil keys new`)"
            )
        first = entry["next"]
        if first > MAX_FRESHNESS:
            raise FreshnessError(f"{self.path}: the freshness of {name} is exhausted; rotate its key")
        end = min(first + RESERVATION, MAX_FRESHNESS + 1)
        entry["next"] = end
        _write_private(self.path, self._doc, FreshnessError)
        return first, end


def _parse_freshness(path: Path, raw: bytes) -> dict:
    try:
        doc = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError, MemoryError) as err:
        # Starting again at 0 would send values the receivers have seen: refuse.
        raise FreshnessError(f"{path}: the freshness file cannot be read: {err}") from None
    ok = isinstance(doc, dict) and all(
        isinstance(v, dict)
        and set(v) == {"next", "key"}
        and isinstance(v["next"], int)
        and not isinstance(v["next"], bool)
        and 0 <= v["next"] <= MAX_FRESHNESS + 1
        and isinstance(v["key"], str)
        for v in doc.values()
    )
    if not ok:
        raise FreshnessError(f'{path}: the freshness file must map messages to {{"next": 0..2^64, "key": "..."}}')
    return doc


def _write_private(path: Path, doc: dict, error: type[UserError]) -> None:
    try:
        write_json_atomically(path, doc)
    except OSError as err:
        raise error(f"{path}: cannot write the freshness file: {err.strerror or err}") from None


def init_freshness(path: str | Path, keys: Keys, names: Iterable[str]) -> None:
    """A new freshness file for ``names`` under ``keys``, every counter at 0:
    only for new keys (refused if the file exists)."""
    path = Path(path)
    if os.path.lexists(path):
        raise FreshnessError(f"{path}: exists; a freshness file is made once, for new keys")
    if not path.parent.is_dir():
        raise FreshnessError(f"{path}: its directory does not exist")
    _write_private(path, {name: {"next": 0, "key": keys.fingerprint(name)} for name in names}, FreshnessError)


class _Sender:
    """The freshness counter of one message this node sends."""

    def __init__(self, name: str, store: FreshnessStore) -> None:
        self.name = name
        self.store = store
        first, self._end = store.reserve(name)
        self._next = first
        self.peek = first  #: the value the next frame will carry
        self._lock = threading.Lock()  # the deadline guard's thread encodes EPS_CMD too

    def next(self) -> int:
        with self._lock:
            value = self._next
            if value >= self._end:  # once per 2^32 frames
                value, self._end = self.store.reserve(self.name)
            self._next = self.peek = value + 1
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
    mac_bytes: int  #: of FV_SYNC's and FV_SYNC_REQ's MACs
    request_data_id: int  #: FV_SYNC_REQ's own SecOCDataID


class Verdict(enum.Enum):
    OK = "ok"
    NOT_SYNCED = "not_synced"  #: no freshness value for the message yet: dropped, not counted as an attack
    NOT_AUTHENTIC = "not_authentic"  #: the MAC does not verify: a forgery, a replay or a wrong key
    #: byte for byte the last frame accepted: a stuck sender or gateway (no new data: the E2E counter says so)
    REPEATED = "repeated"


class _Receiver:
    """What a receiver knows of one message's freshness."""

    def __init__(self, name: str, cycle_ns: int) -> None:
        self.name = name
        self.stale_after_ns = max(RESYNC_NS, 3 * cycle_ns)
        self.floor: int | None = None  #: the smallest value still acceptable; None: not synchronised
        self.last_data: bytes | None = None  #: the last frame accepted
        self.answer_due_ns: int | None = None  #: asked because out of step: the answer is due by then
        #: of the outstanding FV_SYNC_REQs: the last few stay valid, so that
        #: frames that make us ask again cannot make every answer stale
        self.nonces: deque[bytes] = deque(maxlen=3)
        self.failures = 0  #: frames that failed since the last request
        self.last_ok_ns: int | None = None  #: the receiver's time of the last verified frame
        self.synced_ns: int | None = None  #: of the last FV_SYNC taken
        self.requested_ns: int | None = None  #: of the last request
        self.sync_failed = False  #: an FV_SYNC for it did not verify (a wrong key)
        self.unanswered = 0  #: requests since the last answer taken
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
        self.receivers = {name: _Receiver(name, entries[name].cycle_ns) for name in receives}
        self._sync_prefix = layout.sync_data_id.to_bytes(2, "big")
        self._request_prefix = layout.request_data_id.to_bytes(2, "big")
        self._seen: dict[str, deque[bytes]] = {name: deque(maxlen=SEEN_NONCES) for name in sends}
        self._outgoing: list[tuple[int, bytes]] = []
        #: at most one FV_SYNC per message between two of its frames, whatever
        #: the requests (authentic ones, recorded and replayed, included)
        self._answered: set[str] = set()
        self.sync_unanswered = 0  #: authentic requests left for a later one, over that budget
        self.requests_refused = 0  #: FV_SYNC_REQs that did not verify, or replayed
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
        self._answered.discard(name)
        buf[sec.fv_offset] = fv & ((1 << sec.fv_bits) - 1)
        pdu = bytes(buf[: sec.authentic_length])
        buf[sec.mac_offset : sec.mac_offset + sec.mac_bytes] = self._mac(
            name, prefix + pdu + fv.to_bytes(FRESHNESS_BYTES, "big"), sec.mac_bytes
        )

    def next_freshness(self, name: str) -> int:
        return self._senders[name].peek

    # -- receive ---------------------------------------------------------------

    def verify(self, name: str, data: bytes, t_ns: int | None = None) -> Verdict:
        """Verify a frame of ``name``; on success its freshness becomes the last
        accepted. ``t_ns`` is the receiver's own clock (real time, also in
        lock-step): it paces the requests. A message this node does not receive
        (its own, echoed by the bus) is never authentic here."""
        rx = self.receivers.get(name)
        if rx is None:
            return Verdict.NOT_AUTHENTIC
        _, prefix, sec = self._auth[name]
        if rx.floor is None:
            self._ask_if_due(rx, t_ns, RESYNC_NS)
            # Frames keep coming, and no answer to three requests: someone sends on the
            # message's ID who cannot prove it (or with another key), not a slow start.
            if rx.sync_failed or rx.unanswered >= UNANSWERED_REQUESTS:
                rx.rejected += 1
                return Verdict.NOT_AUTHENTIC
            rx.unsynced += 1
            return Verdict.NOT_SYNCED
        data = bytes(data)
        if data == rx.last_data:
            return Verdict.REPEATED
        mask = (1 << sec.fv_bits) - 1
        fv = (rx.floor & ~mask) | (data[sec.fv_offset] & mask)
        if fv < rx.floor:
            fv += mask + 1
        if fv <= MAX_FRESHNESS:
            expected = self._mac(
                name, prefix + data[: sec.authentic_length] + fv.to_bytes(FRESHNESS_BYTES, "big"), sec.mac_bytes
            )
            if hmac.compare_digest(expected, data[sec.mac_offset : sec.mac_offset + sec.mac_bytes]):
                rx.floor = fv + 1
                rx.failures = 0
                rx.last_ok_ns = t_ns
                rx.last_data = data
                rx.answer_due_ns = None
                return Verdict.OK
        if self._out_of_step(rx, t_ns):
            rx.unsynced += 1
            return Verdict.NOT_SYNCED
        rx.rejected += 1
        return Verdict.NOT_AUTHENTIC

    def _out_of_step(self, rx: _Receiver, t_ns: int | None) -> bool:
        """A failure of a synchronised receiver: out of step (True: ask, and
        do not count it as forged until the answer is due) when nothing has
        verified or been answered for ``stale_after_ns``; else a forgery."""
        if t_ns is None:
            rx.failures += 1
            if not rx.nonces or rx.failures >= RETRY_FRAMES:
                self.request(rx.name, t_ns)
            return False
        if rx.answer_due_ns is not None and 0 <= rx.answer_due_ns - t_ns:
            return True  # asked: the answer may still come
        known = [since for since in (rx.last_ok_ns, rx.synced_ns) if since is not None]
        if (
            known
            and all(t_ns - since >= rx.stale_after_ns for since in known)
            and self._ask_if_due(rx, t_ns, rx.stale_after_ns)
        ):
            rx.answer_due_ns = t_ns + ANSWER_WAIT_NS
            return True
        return False

    def _ask_if_due(self, rx: _Receiver, t_ns: int | None, interval_ns: int) -> bool:
        """Ask for the freshness value unless asked within ``interval_ns`` of
        ``t_ns`` (without a clock: every ``RETRY_FRAMES`` failures)."""
        rx.failures += 1
        if t_ns is None:
            due = not rx.nonces or rx.failures >= RETRY_FRAMES
        else:
            due = rx.requested_ns is None or not 0 <= t_ns - rx.requested_ns < interval_ns
        if due:
            self.request(rx.name, t_ns)
        return due

    def request(self, name: str, t_ns: int | None = None) -> None:
        """Queue an FV_SYNC_REQ for ``name`` with a new nonce, authenticated
        with the message's key: nobody without it can spend the sender's answers."""
        rx = self.receivers[name]
        nonce = self._nonce(NONCE_BYTES)
        rx.nonces.append(nonce)
        rx.failures = 0
        rx.requested_ns = t_ns
        rx.unanswered += 1
        _, _, sec = self._auth[name]
        data = bytearray(self.layout.request_length)
        data[0:2] = sec.secoc_data_id.to_bytes(2, "little")
        data[2:10] = nonce
        data[10 : 10 + self.layout.mac_bytes] = self._request_mac(name, sec.secoc_data_id, nonce)
        self._outgoing.append((self.layout.request_id, bytes(data)))

    def start(self) -> None:
        """Ask for every received message's freshness (at start-up)."""
        for name in self.receivers:
            self.request(name)

    def request_unsynced(self, t_ns: int | None = None) -> None:
        """Ask again for every message still without a freshness value (the plant
        does so each time it repeats step 0 for a controller that may have just started)."""
        for name, rx in self.receivers.items():
            if rx.floor is None:
                self.request(name, t_ns)

    def on_sync_frame(self, frame_id: int, data: bytes, t_ns: int | None = None) -> bool:
        """Take an FV_SYNC_REQ or FV_SYNC; False if ``frame_id`` is neither."""
        lay = self.layout
        if frame_id == lay.request_id:
            if len(data) == lay.request_length:
                self._answer(bytes(data))
            else:
                self.requests_refused += 1
            return True
        if frame_id == lay.sync_id:
            if len(data) == lay.sync_length:
                self._take_sync(bytes(data), t_ns)
            else:
                self.sync_rejected += 1
            return True
        return False

    def _sync_mac(self, name: str, data_id: int, fv: int, nonce: bytes) -> bytes:
        msg = self._sync_prefix + data_id.to_bytes(2, "big") + fv.to_bytes(FRESHNESS_BYTES, "big") + nonce
        return self._mac(name, msg, self.layout.mac_bytes)

    def _request_mac(self, name: str, data_id: int, nonce: bytes) -> bytes:
        return self._mac(name, self._request_prefix + data_id.to_bytes(2, "big") + nonce, self.layout.mac_bytes)

    def _answer(self, data: bytes) -> None:
        data_id = int.from_bytes(data[0:2], "little")
        name = self._by_data_id.get(data_id)
        if name not in self._senders:
            return  # another sender's message, or none
        nonce, mac = data[2:10], data[10 : 10 + self.layout.mac_bytes]
        seen = self._seen[name]
        if nonce in seen or not hmac.compare_digest(self._request_mac(name, data_id, nonce), mac):
            self.requests_refused += 1  # forged, or a recorded one replayed
            return
        fv = self._senders[name].peek
        if fv > MAX_FRESHNESS:
            return  # exhausted: nothing more will be sent under this key
        if name in self._answered:
            self.sync_unanswered += 1  # the asker asks again
            return
        seen.append(nonce)
        self._answered.add(name)
        out = bytearray(self.layout.sync_length)
        out[0:2] = data_id.to_bytes(2, "little")
        out[2:10] = fv.to_bytes(FRESHNESS_BYTES, "little")
        out[10:18] = nonce
        out[18 : 18 + self.layout.mac_bytes] = self._sync_mac(name, data_id, fv, nonce)
        self._outgoing.append((self.layout.sync_id, bytes(out)))
        self.answers += 1

    def _take_sync(self, data: bytes, t_ns: int | None) -> None:
        data_id = int.from_bytes(data[0:2], "little")
        name = self._by_data_id.get(data_id)
        rx = self.receivers.get(name) if name is not None else None
        if rx is None:
            return  # an answer for another receiver's message
        nonce = data[10:18]
        if nonce not in rx.nonces:
            self.sync_rejected += 1  # not an answer to a request of ours: old, or someone else's
            return
        fv = int.from_bytes(data[2:10], "little")
        if not hmac.compare_digest(self._sync_mac(name, data_id, fv, nonce), data[18 : 18 + self.layout.mac_bytes]):
            self.sync_rejected += 1
            rx.sync_failed = True  # (the nonce stays: the sender's own answer may still come)
            return
        rx.nonces.clear()
        rx.sync_failed = False
        rx.unanswered = 0
        rx.syncs += 1
        rx.synced_ns = t_ns
        rx.answer_due_ns = None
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
    store = FreshnessStore(freshness_file, keys) if sends else None
    secoc = SecOC(matrix.by_name, matrix.sync, keys, store, sends=sends, receives=receives, nonce=nonce)
    secoc.start()
    return secoc
