"""Lock-step time: the plant's SIM_STEP frames are the clock, checked like any
input, so that a bad frame can never set the time every freshness check
measures against."""

from __future__ import annotations

import logging

from hil.wire import e2e
from hil.wire.codec import Codec

log = logging.getLogger(__name__)


class StepClock:
    def __init__(self, codec: Codec, max_delta_counter: int) -> None:
        self.codec = codec
        self.max_delta = max_delta_counter  #: counter steps, and steps, a lost frame may skip
        self._frame_id = codec.matrix["SIM_STEP"].frame_id
        self._step: int | None = None  #: the last step taken
        self._counter: int | None = None
        self.rejected = 0  #: SIM_STEP frames that were not the plant's next step
        self.repeated = False  #: the last frame repeated the step already answered

    def take(self, data: bytes) -> int | None:
        """The step of a SIM_STEP frame to tick at, or None if the frame is not
        the plant's next step (a bad CRC, a counter out of sequence, a step that
        jumps or goes back) or a step already answered."""
        self.repeated = False
        decoded = self.codec.decode(self._frame_id, data)
        if not decoded.ok:
            return self._reject(f"a SIM_STEP frame that is not valid ({decoded.status.value})")
        seq = e2e.sequence(self._counter, decoded.counter, self.max_delta)
        if seq in (e2e.Sequence.REPEATED, e2e.Sequence.WRONG_SEQUENCE):
            return self._reject(f"a SIM_STEP counter out of sequence ({decoded.counter})")
        step = decoded.record.step
        if self._step is not None and step == self._step:
            # The plant repeats step 0 while it waits for a controller: answered
            # already (a second cycle would put the plant's count of steps and
            # commands off by one, and the run would depend on who started first).
            self._counter = decoded.counter
            self.repeated = True
            return None
        # A lost frame skips a step (as many as the counter tolerates).
        if self._step is not None and not self._step < step <= self._step + self.max_delta:
            return self._reject(f"SIM_STEP {step} after {self._step}: time may not jump or go back")
        self._step, self._counter = step, decoded.counter
        return step

    def _reject(self, what: str) -> None:
        self.rejected += 1
        if self.rejected == 1 or self.rejected % 1000 == 0:
            log.warning("ignored %s (%d so far)", what, self.rejected)
        return None
