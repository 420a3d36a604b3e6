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
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import can

from hil.controller import Controller
from hil.errors import UserError
from hil.realtime import QuietCollector

log = logging.getLogger(__name__)

SWITCH_INTERVAL_S = 0.0005


class BusLost(UserError):
    """The CAN interface failed while serving (unplugged, taken down)."""


#: Tries per frame: a full transmit queue (ENOBUFS) usually clears within one
#: frame time; python-can waits up to the send timeout for writability.
SEND_ATTEMPTS = 3


class DeadlineGuard:
    """Sends a cycle's fallback command if the cycle is not done by its deadline.

    A thread of its own waits for the deadline of the armed cycle; PIQP releases
    the GIL while it solves, and the service shortens the interpreter's switch
    interval, so the guard gets to run even while a solve is stuck. Exactly one
    EPS_CMD goes out per cycle: whoever of the cycle and the guard comes first
    (:meth:`finish` tells the cycle whether it still may send its own).
    """

    def __init__(self, send: Callable[[tuple[int, bytes]], None], clock_ns: Callable[[], int]) -> None:
        self._send = send
        self._clock_ns = clock_ns
        self._cond = threading.Condition()
        self._deadline_ns: int | None = None
        self._make = None
        self._fired = None  # the fallback command sent this cycle, if any
        self._stopped = False
        self._thread = threading.Thread(target=self._run, name="deadline-guard", daemon=True)
        self._thread.start()

    def arm(self, deadline_ns: int, make_fallback) -> None:
        with self._cond:
            self._deadline_ns, self._make, self._fired = deadline_ns, make_fallback, None
            self._cond.notify()

    def finish(self):
        """End the cycle: None if the cycle may send its own command, else the
        fallback command the guard sent."""
        with self._cond:
            self._deadline_ns = None
            return self._fired

    def poke(self) -> None:
        """Re-check the deadline now (for a fake clock)."""
        with self._cond:
            self._cond.notify()

    def stop(self) -> None:
        with self._cond:
            self._stopped = True
            self._cond.notify()
        self._thread.join(timeout=1.0)

    def _run(self) -> None:
        with self._cond:
            while not self._stopped:
                if self._deadline_ns is None:
                    self._cond.wait()
                    continue
                remaining = self._deadline_ns - self._clock_ns()
                if remaining > 0:
                    self._cond.wait(remaining * 1e-9)
                    continue
                command, frame = self._make()
                self._send(frame)
                self._fired = command
                self._deadline_ns = None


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
        self.guard = DeadlineGuard(self._send, self.clock_ns)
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
                    continue
                t = sim_next_ns if self.lockstep else now
                tick = self.controller.on_frame(
                    msg.arbitration_id,
                    bytes(msg.data),
                    t,
                    is_extended=msg.is_extended_id,
                    is_error=msg.is_error_frame,
                    is_remote=msg.is_remote_frame,
                )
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
            except (can.CanError, OSError) as err:  # e.g. ENOBUFS: the queue is full for a moment
                error = err
        self.stats.send_errors += 1
        now = self.clock_ns()
        if now - self._last_send_error_log > 1_000_000_000:  # at most once a second
            self._last_send_error_log = now
            log.warning("cannot send frame 0x%03X (%d so far): %s", frame_id, self.stats.send_errors, error)
