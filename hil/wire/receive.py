"""The receive side of the wire, per message: is its latest frame fresh, in
sequence, its sender's and (in an authenticated matrix) authentic? A message is valid when its last accepted frame is
fresh (younger than ``timeout_cycles`` cycle times), and no fault has been seen
since the last ``recover_frames`` consecutive good frames. Faults of the sender,
in frames whose CRC is right: a counter out of sequence, a signal outside its
range or not finite, a lost lane. A frame with a wrong CRC or length is not the
sender's (noise, a babbling node, a forgery): it is dropped and counted, and if
the sender's own frames stop getting through, the message times out within two
missed periods. A frame whose MAC does not verify is dropped the same way, and
if the message then times out, its reason is ``NOT_AUTHENTIC``, not
``TIMEOUT``: someone sends on its ID without the key (or with another), which
is an attack (or a wrong key), not a loss. A repeated counter is not a fault by itself but brings no new
data, so a stuck sender times out (with the reason ``COUNTER_STUCK``).

Used by the controller (:mod:`hil.inputs.validity`) and by the plant's EPS for
its watchdog on EPS_CMD. Time comes in as ``t_ns``; nothing here reads a clock.
"""

from __future__ import annotations

import enum
import math

from hil.wire import e2e, frames
from hil.wire.codec import Decoded, DecodeStatus


class Reason(enum.IntEnum):
    """Why a message is not valid. Values are stable: they go into CTRL_STATUS."""

    OK = 0
    NEVER_RECEIVED = 1
    TIMEOUT = 2
    COUNTER_STUCK = 3
    WRONG_SEQUENCE = 4
    #: Frames arrive for it but none verifies, in an authenticated matrix. (5
    #: was WRONG_CRC, which never went into CTRL_STATUS: a wrong CRC is a frame
    #: verdict, the message then times out. Every value left that the codes of
    #: EPS_STATUS, index 3, can take without colliding with 60-63 was in use.)
    NOT_AUTHENTIC = 5
    WRONG_LENGTH = 6
    OUT_OF_RANGE = 7
    NOT_FINITE = 8
    IMPLAUSIBLE = 9
    LANE_LOST = 10
    MALFORMED = 11
    #: Valid, but outside the controller's operating envelope (a speed below or
    #: above its schedule): it does not steer there. Only for VEH_SPEED, whose
    #: CTRL_STATUS code is then 44 (values of 12 and up would collide with the
    #: controller's own codes 60-63 for EPS_STATUS, index 3).
    OUTSIDE_ENVELOPE = 12
    #: Frame verdicts only (a message's status is never one of these): dropped frames.
    WRONG_CRC = 13
    NOT_SYNCED = 14  #: authenticated, and the receiver waits for the freshness value


_FROM_DECODE = {DecodeStatus.OUT_OF_RANGE: Reason.OUT_OF_RANGE}
#: Frames that are not the sender's: dropped without a fault (see above).
_DROPPED = {
    DecodeStatus.WRONG_CRC: Reason.WRONG_CRC,
    DecodeStatus.WRONG_LENGTH: Reason.WRONG_LENGTH,
    DecodeStatus.MALFORMED: Reason.MALFORMED,
    DecodeStatus.NOT_SYNCED: Reason.NOT_SYNCED,
}


def _finite(record: frames.Record) -> bool:
    # One sum: a NaN or an Inf anywhere makes it non-finite (enums and flags are ints).
    return math.isfinite(sum(record))


class MessageMonitor:
    """Validity of one message from the frames that arrive for it."""

    def __init__(
        self, name: str, cycle_ns: int, *, timeout_cycles: float, max_delta_counter: int, recover_frames: int
    ) -> None:
        """A message of cycle time ``cycle_ns`` times out ``timeout_cycles``
        cycle times after its last good frame; a counter may step by at most
        ``max_delta_counter``; ``recover_frames`` good frames in a row clear a fault."""
        self.name = name
        self.timeout_ns = int(timeout_cycles * cycle_ns)
        self._max_delta = max_delta_counter
        self._recover = recover_frames
        self.latest: frames.Record | None = None  #: the last accepted record
        self.last_ok_ns: int | None = None
        self._counter: int | None = None
        self._fault = Reason.OK
        self._good_run = 0
        self._repeats = 0
        self.dropped = 0  #: frames with a wrong CRC or length
        self.not_authentic = 0  #: frames whose MAC did not verify
        self._forged = False  #: a frame failed verification since the last accepted one

    def on_frame(self, decoded: Decoded, t_ns: int) -> Reason:
        """Take one frame of this message; returns the frame's own verdict."""
        if decoded.status is DecodeStatus.NOT_AUTHENTIC:
            self.not_authentic += 1
            self._forged = True
            return Reason.NOT_AUTHENTIC
        dropped = _DROPPED.get(decoded.status)
        if dropped is not None:
            self.dropped += 1
            return dropped
        reason = _FROM_DECODE.get(decoded.status)
        if reason is not None:
            return self._reject(reason)
        seq = e2e.sequence(self._counter, decoded.counter, self._max_delta)
        if seq is e2e.Sequence.REPEATED:
            self._repeats += 1
            return Reason.COUNTER_STUCK  # no new data; the timeout will tell
        self._counter = decoded.counter
        self._repeats = 0
        if seq is e2e.Sequence.WRONG_SEQUENCE:
            return self._reject(Reason.WRONG_SEQUENCE)  # re-synchronised on this counter
        record = decoded.record
        if not _finite(record):
            return self._reject(Reason.NOT_FINITE)
        if self.name == "CAM_LANE" and record.quality is frames.LaneQuality.NONE:
            return self._reject(Reason.LANE_LOST)
        self.latest = record
        self.last_ok_ns = t_ns
        self._forged = False
        self._good_run += 1
        if self._fault is not Reason.OK and self._good_run >= self._recover:
            self._fault = Reason.OK
        return Reason.OK

    def mark_implausible(self) -> None:
        """A cross-message check failed on the latest record."""
        self._reject(Reason.IMPLAUSIBLE)

    def _reject(self, reason: Reason) -> Reason:
        self._fault = reason
        self._good_run = 0
        return reason

    def status(self, t_ns: int) -> Reason:
        if self.last_ok_ns is None:
            if self._fault is not Reason.OK:
                return self._fault
            return Reason.NOT_AUTHENTIC if self._forged else Reason.NEVER_RECEIVED
        if self._fault is not Reason.OK:
            return self._fault
        age = t_ns - self.last_ok_ns
        # A frame newer than the question is a clock out of order (lock-step
        # time from a bad SIM_STEP): its age is unknown, so it is not fresh.
        if age > self.timeout_ns or age < 0:
            if self._forged:
                return Reason.NOT_AUTHENTIC
            return Reason.COUNTER_STUCK if self._repeats else Reason.TIMEOUT
        return Reason.OK
