"""The plant's I/O shell: sends the emulator's frames, feeds it what comes back,
keeps time (real time or lock-step) and writes the CAN log."""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable

import can

from hil.errors import UserError, check_interrupted
from plant import canlog
from plant.emulator import Emulator
from plant.timing import LinkTiming

log = logging.getLogger(__name__)

SEND_GRACE_S = 1.0  #: failing sends are taken as transient (a full queue) for this long, then as a lost bus
POLL_S = 0.05  #: the longest single wait on the bus, so that a stop is seen this soon
RESEND_S = 0.2  #: step 0 is sent again this often while no controller answers


class RunAborted(UserError):
    """The run cannot go on: the bus failed, or the CAN log cannot be written.
    ``summary`` is that of the steps done, for the caller to still write."""

    summary: dict | None = None


class PlantNode:
    def __init__(
        self,
        emulator: Emulator,
        bus: can.BusABC,
        *,
        lockstep: bool,
        command_timeout_s: float = 5.0,
        startup_timeout_s: float = 120.0,
        wait_for_controller: bool = False,
        logger: can.Listener | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.emulator = emulator
        self.bus = bus
        self.lockstep = lockstep
        self.command_timeout_s = command_timeout_s
        self.startup_timeout_s = startup_timeout_s
        #: real time: repeat step 0 until a controller answers, then start the clock (lock-step always waits)
        self.wait_for_controller = wait_for_controller
        self.logger = logger
        self.clock = clock
        self._stop = threading.Event()
        self.not_sent = 0  #: frames a send refused
        self._failing_since: float | None = None  #: when the current run of failed sends began
        self._flush_due = -math.inf  # the first frame goes out at once (a .blf's header with it)
        self._camera_id = emulator.matrix["CAM_LANE"].frame_id
        #: real time only: camera frame to EPS_CMD, and the EPS_CMD period, as seen here
        self.timing = LinkTiming(emulator.period_ns)
        self._camera_sent_ns: int | None = None

    def _sim_time(self) -> float:
        return self.emulator.k * self.emulator.dt

    def _send(self, frames) -> None:
        for frame_id, data in frames:
            msg = can.Message(
                arbitration_id=frame_id, data=data, is_extended_id=False, is_rx=False, is_fd=len(data) > 8
            )
            try:
                self.bus.send(msg, timeout=0.05)
            except (can.CanError, OSError) as err:
                self._send_failed(frame_id, err)
                continue
            self._sent()
            if frame_id == self._camera_id:
                self._camera_sent_ns = self._now_ns()
            if self.logger is not None:
                msg.timestamp = self._sim_time() if self.lockstep else time.time()
                self._log(msg)

    def _send_failed(self, frame_id: int, err: Exception) -> None:
        """Count a refused frame; a bus that refuses every frame for ``SEND_GRACE_S`` is lost.
        (python-can raises CanOperationError for a full transmit queue, which passes.)"""
        self.not_sent += 1
        now = self.clock()
        if self._failing_since is None:
            self._failing_since = now
            log.warning("cannot send frame 0x%03X: %s (counting the frames that fail)", frame_id, err)
        elif now - self._failing_since >= SEND_GRACE_S:
            raise RunAborted(f"sending on the CAN bus failed for {SEND_GRACE_S:g} s: {err}") from err

    def _sent(self) -> None:
        if self._failing_since is not None:
            log.info("sending again; %d frames could not be sent so far", self.not_sent)
            self._failing_since = None

    def _now_ns(self) -> int:
        return int(self.clock() * 1e9)

    def _take(self, msg: can.Message, received_ns: int) -> str | None:
        if self.logger is not None:
            if self.lockstep:
                msg.timestamp = self._sim_time()
            self._log(msg)
        taken = self.emulator.on_frame(
            msg.arbitration_id,
            bytes(msg.data),
            now_ns=received_ns,
            is_extended=msg.is_extended_id,
            is_error=msg.is_error_frame,
            is_remote=msg.is_remote_frame,
        )
        if taken == "EPS_CMD" and not self.lockstep and self.emulator.k > 0:
            self.timing.command_received(received_ns)
        outgoing = self.emulator.outgoing()
        if outgoing:  # a freshness-sync answer: at once, the controller waits for it
            self._send(outgoing)
        return taken

    def _log(self, msg: can.Message) -> None:
        """Log a frame; flush the log if the last flush is a second old (of wall
        time, whatever the mode), so that a kill loses at most that second."""
        try:
            self.logger.on_message_received(msg)
            now = self.clock()
            if now >= self._flush_due:
                canlog.flush(self.logger)
                self._flush_due = now + canlog.FLUSH_INTERVAL_S
        except OSError as err:  # a full disk: the log is the point of the run, do not run on without it
            raise RunAborted(f"cannot write the CAN log: {err}") from err

    def run(self, stop: threading.Event | None = None) -> dict:
        """Run the scenario to its end, or until ``stop`` is set; the summary of
        the steps done."""
        self._stop = stop or threading.Event()
        step = self._step_lockstep if self.lockstep else self._step_realtime
        due = self.clock()
        try:
            while not self.emulator.done and not self._stop.is_set():
                due = step(due)
                check_interrupted()  # a demo or a campaign in this process, stopped by Ctrl-C
        except RunAborted as err:
            log.error("%s; stopping after %d steps", err, self.emulator.k)
            err.summary = self.summary()
            raise
        return self.summary()

    def summary(self) -> dict:
        summary = self.emulator.summary()
        summary["frames"]["not_sent"] = self.not_sent
        if not self.lockstep:
            summary["timing"] = self.timing.summary()
        return summary

    def _receive(self, timeout_s: float) -> None:
        try:
            msg = self.bus.recv(timeout_s)
        except (can.CanError, OSError) as err:  # a lost bus: interface down, adapter unplugged
            raise RunAborted(f"receiving from the CAN bus failed: {err}") from err
        if msg is not None:
            self._take(msg, self._now_ns())

    def _receive_until(self, done: Callable[[], bool], give_up: float) -> bool:
        """Take frames until ``done()``; False at ``give_up`` or on a stop.

        A signal handler only sets the stop flag, and python-can's ``recv``
        resumes its wait after the handler (PEP 475), so the wait is cut into
        slices of ``POLL_S`` to see the flag within a fraction of a second."""
        while not done():
            remaining = give_up - self.clock()
            if remaining <= 0 or self._stop.is_set():
                return False
            self._receive(min(remaining, POLL_S))
        return True

    def _step_lockstep(self, due: float) -> float:
        """Send the step's frames, then wait for the EPS_CMD that answers them.

        Step 0 is repeated until a controller answers (it may still be starting),
        for at most ``startup_timeout_s``. A stop while waiting leaves the step
        undone: the summary covers the steps that had their answer or timeout."""
        em = self.emulator
        before = em.record.commands_received
        if em.k == 0:
            self._wait_for_controller()
        else:
            self._send(em.frames(lockstep=True))
        sent = self.clock()
        answered = self._receive_until(lambda: em.record.commands_received != before, sent + self.command_timeout_s)
        if not answered and self._stop.is_set():
            return due
        if not answered:
            em.record.lost_command()
        elif em.k > 0:  # step 0 may have waited for the controller to start
            em.record.response(int((self.clock() - sent) * 1e6))
        em.advance()
        return due

    def _wait_for_controller(self, lockstep: bool = True) -> None:
        em = self.emulator
        give_up = self.clock() + self.startup_timeout_s
        log.info("waiting up to %g s for a controller to answer step 0", self.startup_timeout_s)
        while em.record.commands_received == 0 and self.clock() < give_up and not self._stop.is_set():
            self._send(em.frames_again(lockstep))
            self._receive_until(lambda: em.record.commands_received > 0, min(self.clock() + RESEND_S, give_up))
        if self._stop.is_set():
            log.info("stopped while waiting for a controller")
        elif em.record.commands_received == 0:
            log.warning("no controller answered within %.0f s; running without one", self.startup_timeout_s)

    def _step_realtime(self, due: float) -> float:
        """Send the step's frames, take what arrives until the next period, advance."""
        em = self.emulator
        before = em.record.commands_received
        if em.k == 0 and self.wait_for_controller:
            self._wait_for_controller(lockstep=False)
            due = self.clock()
        self._camera_sent_ns = None
        self._send(em.frames(lockstep=False))
        # Step 0 may have waited for the controller; under a fault the controller may rightly refuse the frame.
        if self._camera_sent_ns is not None and em.k > 0 and not em.injector.active(em.k * em.dt):
            self.timing.camera_sent(self._camera_sent_ns)
        due += em.dt
        while True:
            remaining = due - self.clock()
            if remaining <= 0:
                break
            self._receive(remaining)
        if em.record.commands_received == before:
            em.record.lost_command()
        em.advance()
        if self.clock() - due > 10 * em.dt:  # far behind (suspended?): do not try to catch up
            due = self.clock()
        return due
