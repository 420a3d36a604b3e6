"""The deadline guard: a cycle that is late still gets a command out in time."""

from __future__ import annotations

import os
import threading
from collections.abc import Callable


class DeadlineGuard:
    """Sends a cycle's fallback command if the cycle is not done by its deadline.

    A thread of its own waits for the deadline of the armed cycle; PIQP releases
    the GIL while it solves, and the service shortens the interpreter's switch
    interval, so the guard gets to run even while a solve is stuck. Exactly one
    EPS_CMD goes out per cycle: whoever of the cycle and the guard comes first
    (:meth:`finish` tells the cycle whether it still may send its own).

    Arming does not wake the thread: a wake-up in the middle of the cycle would
    make the two threads trade the GIL (measured: about a sixth of the cycle's
    time beyond PIQP). Instead the thread, when nothing is armed, sleeps at most
    ``idle_ns``, shorter than any time from arming to the deadline (half of it), so
    it is awake again by any deadline armed meanwhile; in a healthy loop it
    wakes between cycles.
    """

    def __init__(
        self, send: Callable[[tuple[int, bytes]], None], clock_ns: Callable[[], int], idle_ns: int = 1_000_000
    ) -> None:
        self._send = send
        self._clock_ns = clock_ns
        self._idle_s = idle_ns * 1e-9
        self._cond = threading.Condition()
        self._deadline_ns: int | None = None
        self._make = None
        self._fired = None  # the fallback command sent this cycle, if any
        self._stopped = False
        self._thread = threading.Thread(target=self._run, name="deadline-guard", daemon=True)
        self._thread.start()

    def arm(self, deadline_ns: int, make_fallback) -> None:
        """Arm a cycle; ``deadline_ns`` at least ``idle_ns`` from now."""
        with self._cond:
            self._deadline_ns, self._make, self._fired = deadline_ns, make_fallback, None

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
        _above_the_loop()
        with self._cond:
            while not self._stopped:
                if self._deadline_ns is None:
                    self._cond.wait(self._idle_s)
                    continue
                remaining = self._deadline_ns - self._clock_ns()
                if remaining > 0:
                    self._cond.wait(remaining * 1e-9)
                    continue
                command, frame = self._make()
                self._send(frame)
                self._fired = command
                self._deadline_ns = None


def _above_the_loop() -> None:
    """Under SCHED_FIFO (``[realtime] priority``), run one priority above the
    thread that started the guard: on a single CPU a FIFO thread of the same
    priority would wait until the loop blocks, i.e. never while a solve is stuck."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_FIFO:
            return
        priority = os.sched_getparam(0).sched_priority
        if priority < os.sched_get_priority_max(os.SCHED_FIFO):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority + 1))
    except OSError:  # not allowed: the guard keeps the loop's priority
        pass
