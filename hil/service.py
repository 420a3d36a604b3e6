"""The controller's I/O shell: python-can in, python-can out, one clock read per
event, passed down. Everything else happens in :class:`hil.controller.Controller`.

Two ways to keep time:

- real time: the camera frame is the tick; if none comes ``camera_late_ms``
  after the last tick, a timer tick runs instead, so a command (or the safe
  behaviour) still goes out;
- lock-step: the plant's ``SIM_STEP`` frame is the tick and the clock
  (``step * period``), so a run is the same at any machine speed.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import can

from hil.controller import Controller
from hil.realtime import QuietCollector

log = logging.getLogger(__name__)

#: Tries per frame: a full transmit queue (ENOBUFS) usually clears within one
#: frame time; python-can waits up to the send timeout for writability.
SEND_ATTEMPTS = 3


@dataclass
class ServiceStats:
    cycles: int = 0
    timer_ticks: int = 0  #: cycles started by the timer, not by a camera frame
    frames_received: int = 0
    send_errors: int = 0
    deadline_misses: int = 0


class Service:
    def __init__(
        self,
        controller: Controller,
        bus: can.BusABC,
        *,
        lockstep: bool = False,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.controller = controller
        self.bus = bus
        self.lockstep = lockstep
        self.clock_ns = clock_ns
        timing = controller.config.timing
        self.period_ns = int(timing.period_ms * 1e6)
        self.late_ns = int(timing.camera_late_ms * 1e6)
        #: A command later than one period after its cycle started is a miss.
        self.deadline_ns = self.period_ns
        self.stats = ServiceStats()
        self._sim_step_id = controller.matrix["SIM_STEP"].frame_id
        self._camera_id = controller.matrix["CAM_LANE"].frame_id
        self._last_send_error_log = -1 << 62

    def run(self, stop: threading.Event, max_cycles: int | None = None) -> ServiceStats:
        """Serve until ``stop`` is set (or ``max_cycles``), then send a final
        inactive command. The bus is left open: its owner shuts it down."""
        with QuietCollector() as collector:
            self._collector = collector
            self._loop(stop, max_cycles)
        self._send(self.controller.release())
        return self.stats

    def _loop(self, stop: threading.Event, max_cycles: int | None) -> None:
        last_tick = self.clock_ns()
        sim_next_ns = 0  # lock-step time of the frames now arriving
        while not stop.is_set():
            if max_cycles is not None and self.stats.cycles >= max_cycles:
                break
            if self.lockstep:
                timeout = 0.1  # only to look at `stop` now and then
            else:
                timeout = max(0.0, (last_tick + self.late_ns - self.clock_ns()) * 1e-9)
            msg = self.bus.recv(timeout)
            now = self.clock_ns()
            if msg is not None:
                self.stats.frames_received += 1
                if self.lockstep and msg.arbitration_id == self._sim_step_id and not msg.is_extended_id:
                    step = self.controller.decode_step(bytes(msg.data))
                    if step is not None:
                        sim_next_ns = (step + 1) * self.period_ns
                        self._cycle(step * self.period_ns)
                    continue
                t = sim_next_ns if self.lockstep else now
                self.controller.on_frame(
                    msg.arbitration_id,
                    bytes(msg.data),
                    t,
                    is_extended=msg.is_extended_id,
                    is_error=msg.is_error_frame,
                    is_remote=msg.is_remote_frame,
                )
                if not self.lockstep and msg.arbitration_id == self._camera_id and not msg.is_extended_id:
                    last_tick = now
                    self._cycle(now)
                    continue
            if not self.lockstep and now - last_tick >= self.late_ns:
                last_tick = now
                self.stats.timer_ticks += 1
                self._cycle(now)

    def _cycle(self, t_ns: int) -> None:
        start = self.clock_ns()
        result = self.controller.tick(t_ns)
        self._send(result.frame)
        elapsed = self.clock_ns() - start
        missed = elapsed > self.deadline_ns
        if missed:
            self.stats.deadline_misses += 1
        self._send(self.controller.status(elapsed // 1000, missed))
        self.stats.cycles += 1
        self._collector.slack()

    def _send(self, frame: tuple[int, bytes]) -> None:
        frame_id, data = frame
        msg = can.Message(arbitration_id=frame_id, data=data, is_extended_id=False)
        error: can.CanError | None = None
        for _ in range(SEND_ATTEMPTS):
            try:
                self.bus.send(msg, timeout=0.002)
                return
            except can.CanError as err:  # e.g. ENOBUFS: the interface queue is full for a moment
                error = err
        self.stats.send_errors += 1
        now = self.clock_ns()
        if now - self._last_send_error_log > 1_000_000_000:  # at most once a second
            self._last_send_error_log = now
            log.warning("cannot send frame 0x%03X (%d so far): %s", frame_id, self.stats.send_errors, error)
