"""The controller's I/O shell: python-can in, python-can out, one clock read per
event, passed down. Everything else happens in :class:`hil.supervisor.controller.Controller`.

Two ways to keep time:

- real time: the camera frame is the tick; if none comes ``camera_late_ms``
  after the last tick, a timer tick runs instead, so a command (or the safe
  behaviour) still goes out;
- lock-step: the plant's ``SIM_STEP`` frame is the tick and the clock
  (``step * period``), so a run is the same at any machine speed.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import can

from hil.errors import UserError
from hil.runtime.guard import DeadlineGuard
from hil.runtime.realtime import QuietCollector
from hil.supervisor.controller import Controller

log = logging.getLogger(__name__)

SWITCH_INTERVAL_S = 0.0005


class BusLost(UserError):
    """The CAN interface failed while serving (unplugged, taken down)."""


#: Tries per frame: a full transmit queue (ENOBUFS) usually clears within one
#: frame time; python-can waits up to the send timeout for writability.
SEND_ATTEMPTS = 3


@dataclass
class ServiceStats:
    cycles: int = 0
    timer_ticks: int = 0  #: cycles started by the timer, not by a camera frame
    frames_received: int = 0
    send_errors: int = 0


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
        self.deadline_ns = int(timing.deadline_ms * 1e6)
        self.stats = ServiceStats()
        self._sim_step_id = controller.matrix["SIM_STEP"].frame_id
        self._last_send_error_log = -1 << 62

    def run(self, stop: threading.Event, max_cycles: int | None = None) -> ServiceStats:
        """Serve until ``stop`` is set (or ``max_cycles``), then send a final
        inactive command. The bus is left open: its owner shuts it down."""
        switch = sys.getswitchinterval()
        sys.setswitchinterval(SWITCH_INTERVAL_S)  # lets the deadline guard in within 0.5 ms
        self.guard = DeadlineGuard(self._send, self.clock_ns, idle_ns=self.deadline_ns // 2)
        try:
            with QuietCollector() as collector:
                self._collector = collector
                self._loop(stop, max_cycles)
        except BusLost:
            log.error("lost the CAN bus; trying a final inactive command")
            raise
        finally:
            self.guard.stop()
            sys.setswitchinterval(switch)
            # Whatever ended the loop: the EPS must not keep following an
            # active request (its own watchdog is the last line).
            self._send(self.controller.release())
        return self.stats

    def _send_outgoing(self) -> None:
        for frame in self.controller.outgoing():  # freshness synchronisation, in an authenticated matrix
            self._send(frame)

    def _loop(self, stop: threading.Event, max_cycles: int | None) -> None:
        self._send_outgoing()  # the first FV_SYNC_REQs
        last_tick = self.clock_ns()
        sim_next_ns = 0  # lock-step time of the frames now arriving
        while not stop.is_set():
            if max_cycles is not None and self.stats.cycles >= max_cycles:
                break
            if self.lockstep:
                timeout = 0.1  # only to look at `stop` now and then
            else:
                timeout = max(0.0, (last_tick + self.late_ns - self.clock_ns()) * 1e-9)
            msg = self._recv(timeout)
            now = self.clock_ns()
            if msg is not None:
                self.stats.frames_received += 1
                if self.lockstep and msg.arbitration_id == self._sim_step_id and not msg.is_extended_id:
                    data_frame = not (msg.is_remote_frame or msg.is_error_frame)
                    step = self.controller.on_sim_step(bytes(msg.data)) if data_frame else None
                    if step is not None:
                        sim_next_ns = (step + 1) * self.period_ns
                        self._cycle(step * self.period_ns)
                    else:
                        again = self.controller.repeat_command()
                        if again is not None:
                            self._send(again)
                    continue
                t = sim_next_ns if self.lockstep else now
                tick = self.controller.on_frame(
                    msg.arbitration_id,
                    bytes(msg.data),
                    t,
                    is_extended=msg.is_extended_id,
                    is_error=msg.is_error_frame,
                    is_remote=msg.is_remote_frame,
                    clock_ns=now,
                )
                self._send_outgoing()
                if tick and not self.lockstep:  # only a valid, new camera frame
                    last_tick = now
                    self._cycle(now)
                    continue
            if not self.lockstep and now - last_tick >= self.late_ns:
                last_tick = now
                self.stats.timer_ticks += 1
                self._cycle(now)

    def _recv(self, timeout: float) -> can.Message | None:
        try:
            return self.bus.recv(timeout)
        except (can.CanError, OSError, ValueError) as err:  # the interface is gone
            raise BusLost(f"lost the CAN bus: {err}") from err

    def _cycle(self, t_ns: int) -> None:
        start = self.clock_ns()
        # In lock-step the plant waits for the command, and a fallback sent on
        # wall-clock time would make the run depend on the machine's speed.
        if not self.lockstep:
            self.guard.arm(start + self.deadline_ns, self.controller.fallback(t_ns))
        result = self.controller.tick(t_ns)
        fallback = None if self.lockstep else self.guard.finish()
        if fallback is None:
            self._send(result.frame)
        else:
            self.controller.fallback_sent(fallback)
        elapsed = self.clock_ns() - start
        missed = fallback is not None or elapsed > self.deadline_ns  # counted where it is published
        self._send(self.controller.status(elapsed // 1000, missed))
        self._send_outgoing()
        self.stats.cycles += 1
        self.controller.idle()
        self._collector.slack()

    def _send(self, frame: tuple[int, bytes]) -> None:
        frame_id, data = frame
        msg = can.Message(arbitration_id=frame_id, data=data, is_extended_id=False, is_fd=len(data) > 8)
        error: can.CanError | None = None
        for _ in range(SEND_ATTEMPTS):
            try:
                self.bus.send(msg, timeout=0.002)
                return
            except (can.CanError, OSError) as err:  # e.g. ENOBUFS: the queue is full for a moment
                error = err
        self.stats.send_errors += 1
        now = self.clock_ns()
        if now - self._last_send_error_log > 1_000_000_000:  # at most once a second
            self._last_send_error_log = now
            log.warning("cannot send frame 0x%03X (%d so far): %s", frame_id, self.stats.send_errors, error)
