"""Encode typed records into protected frames and decode frames into records.

Decoding never raises on bus input: every frame comes back as a
:class:`Decoded` with a :class:`DecodeStatus`, and a record only when the
status is ``OK`` (right ID, length and CRC, every signal inside its DBC range).
Whether the counter is in sequence is for the receiver to judge
(:mod:`hil.inputs.validity`), because it needs the history.

In an authenticated matrix the codec also secures what it sends and verifies
what it receives through its :class:`hil.wire.secoc.SecOC` (which keeps the
freshness values): a frame that does not verify comes back ``NOT_AUTHENTIC``
(or ``NOT_SYNCED`` while the receiver has no freshness value for it yet).
"""

from __future__ import annotations

import enum
import math
from typing import NamedTuple

from cantools.database.errors import DecodeError, EncodeError

from hil.errors import UserError
from hil.wire import e2e, frames
from hil.wire.matrix import CanMatrix, MessageEntry, Overflow
from hil.wire.secoc import SecOC, Verdict


class DecodeStatus(enum.Enum):
    OK = "ok"
    NOT_DATA = "not_data"  #: an error frame or a remote frame
    UNKNOWN_ID = "unknown_id"  #: not in the matrix (extended IDs never are)
    WRONG_LENGTH = "wrong_length"
    WRONG_CRC = "wrong_crc"
    OUT_OF_RANGE = "out_of_range"  #: a signal outside its DBC [min|max] or an unknown enum value
    MALFORMED = "malformed"  #: cantools could not decode it
    NOT_AUTHENTIC = "not_authentic"  #: its MAC does not verify (a forgery, a replay, a wrong key)
    NOT_SYNCED = "not_synced"  #: authenticated, but no freshness value known for it yet


class Decoded(NamedTuple):
    status: DecodeStatus
    name: str | None = None  #: message name, once the ID is known
    record: frames.Record | None = None  #: only when ``status`` is OK
    counter: int | None = None  #: alive counter, once the CRC is right

    @property
    def ok(self) -> bool:
        return self.status is DecodeStatus.OK


class EncodeRangeError(ValueError):
    """A record holds a value its signal cannot carry; nothing was sent."""


_NOT_DATA = Decoded(DecodeStatus.NOT_DATA)
_UNKNOWN = Decoded(DecodeStatus.UNKNOWN_ID)


class Codec:
    """Decoder and counter-keeping encoder over one :class:`CanMatrix`; with an
    authenticated matrix, ``secoc`` secures and verifies (without it, no
    secured frame is ever accepted, and none can be sent)."""

    def __init__(self, matrix: CanMatrix, secoc: SecOC | None = None) -> None:
        self.matrix = matrix
        self.secoc = secoc
        self._counters = {name: 0 for name in matrix.by_name}

    # -- receive -----------------------------------------------------------

    def decode(
        self,
        frame_id: int,
        data: bytes | bytearray,
        *,
        is_extended: bool = False,
        is_error: bool = False,
        is_remote: bool = False,
        verify: bool = True,
        t_ns: int | None = None,
    ) -> Decoded:
        """``verify=False`` skips the MAC (and keeps the freshness state as it
        is): for looking at frames a node sent itself or logged, never for
        acting on them. ``t_ns``, the receiver's clock, paces its freshness requests."""
        if is_error or is_remote:
            return _NOT_DATA
        entry = None if is_extended else self.matrix.by_frame_id.get(frame_id)
        if entry is None:
            return _UNKNOWN
        if len(data) != entry.message.length:
            return Decoded(DecodeStatus.WRONG_LENGTH, entry.name)
        secured = entry.secured
        if not e2e.crc_ok(data[:8] if secured is not None else data, entry.data_id):
            return Decoded(DecodeStatus.WRONG_CRC, entry.name)
        counter = e2e.counter_of(data)
        if secured is not None and verify:
            verdict = self.secoc.verify(entry.name, data, t_ns) if self.secoc is not None else Verdict.NOT_AUTHENTIC
            if verdict is not Verdict.OK and verdict is not Verdict.REPEATED:  # a repeat: the counter tells
                status = DecodeStatus.NOT_SYNCED if verdict is Verdict.NOT_SYNCED else DecodeStatus.NOT_AUTHENTIC
                return Decoded(status, entry.name, None, counter)
        try:
            values = entry.message.decode(bytes(data), decode_choices=False, scaling=True)
        except (DecodeError, ValueError):
            return Decoded(DecodeStatus.MALFORMED, entry.name, None, counter)
        record = _build(entry, values)
        if record is None:
            return Decoded(DecodeStatus.OUT_OF_RANGE, entry.name, None, counter)
        return Decoded(DecodeStatus.OK, entry.name, record, counter)

    # -- send --------------------------------------------------------------

    def next_counter(self, name: str) -> int:
        """The counter the next frame of ``name`` will carry (not advanced)."""
        return self._counters[name]

    def encode(self, record: frames.Record, counter: int | None = None, *, strict: bool = True) -> tuple[int, bytes]:
        """``(frame_id, data)`` for ``record``, with counter and CRC filled in.

        Without ``counter`` the message's own alive counter is used and then
        advanced. ``strict=False`` lets values outside the DBC range through
        (as far as the raw bits allow): for fault injection only.
        """
        entry = self.matrix.by_record[type(record)]
        values = {entry.crc_signal: 0, entry.counter_signal: 0}
        for extra in entry.extra_signals:
            values[extra] = 0
        for field, signal, lo, hi, value in zip(entry.spec.fields, entry.signals, entry.minimum, entry.maximum, record):
            values[signal] = _wire_value(field.overflow, signal, value, lo, hi, strict)
        # The ranges are checked above; cantools' own strict check would cost
        # two thirds of the encoding time.
        try:
            buf = bytearray(entry.message.encode(values, scaling=True, strict=False))
        except (EncodeError, OverflowError, ValueError) as err:
            raise EncodeRangeError(f"{entry.name}: {err}") from err
        if counter is None:
            counter = self._counters[entry.name]
            self._counters[entry.name] = (counter + 1) % e2e.COUNTER_MODULO
        if entry.secured is None:
            e2e.protect(buf, entry.data_id, counter)
        else:
            if self.secoc is None:
                raise UserError(f"{entry.name} is authenticated in {self.matrix.path}: sending it needs the keys")
            head = buf[:8]
            e2e.protect(head, entry.data_id, counter)  # E2E on the authentic PDU, then SecOC over it
            buf[:8] = head
            self.secoc.secure(entry.name, buf)
        return entry.frame_id, bytes(buf)


def _wire_value(overflow: Overflow, signal: str, value, lo: float, hi: float, strict: bool) -> float:
    v = float(value)  # bools and IntEnums become numbers
    if math.isnan(v) or math.isinf(v):
        raise EncodeRangeError(f"{signal}: cannot send {value!r}")
    if overflow is Overflow.SATURATE:
        return min(max(v, lo), hi)
    if overflow is Overflow.WRAP:
        span = hi - lo + 1
        return lo + (v - lo) % span
    if strict and not lo <= v <= hi:
        raise EncodeRangeError(f"{signal} = {v:g} is outside its range [{lo:g}, {hi:g}]")
    return v


def _build(entry: MessageEntry, values: dict) -> frames.Record | None:
    """The record for decoded signal values, or None if any is out of range."""
    args = []
    for signal, lo, hi, convert in zip(entry.signals, entry.minimum, entry.maximum, entry.converters):
        v = values[signal]
        if not lo <= v <= hi:  # also False for NaN
            return None
        try:
            args.append(convert(v))
        except ValueError:  # an IntEnum without this value
            return None
    return entry.spec.record(*args)
