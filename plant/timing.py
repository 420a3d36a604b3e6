"""The loop's timing as the plant sees it in real time: from each camera frame
it sends to the EPS_CMD that answers it, and the EPS_CMD period.

Pure bookkeeping: the plant's shell (:mod:`plant.node`) passes in the times
(monotonic nanoseconds) at which it sent a camera frame and received a valid
EPS_CMD. The first EPS_CMD after a camera frame and before the next one is
that frame's answer; an EPS_CMD with no camera frame before it (a timer tick of
the controller while the camera is lost) counts in the period, not in the
response time. The figures follow openpilot's on-road timing test for a
100 Hz loop: the mean period within 3 % of the nominal one, and the largest gap.
"""

from __future__ import annotations

from array import array
from collections import deque

import numpy as np

PERCENTILES = (50, 90, 99, 99.9)
PERIOD_TOLERANCE = 0.03  #: the mean EPS_CMD period, relative to the nominal one
EXPIRY_PERIODS = 3  #: a camera frame unanswered this long is taken as never answered


class LinkTiming:
    def __init__(self, period_ns: int) -> None:
        self.period_ns = period_ns
        self.response_ns = array("q")  #: camera frame sent -> its EPS_CMD received
        self.command_ns = array("q")  #: every valid EPS_CMD's arrival
        self.unanswered = 0  #: camera frames not answered within EXPIRY_PERIODS
        self._waiting: deque[int] = deque()  #: camera frames sent and not yet answered, oldest first
        self._crowded = False  #: the last answer found two or more frames waiting

    def camera_sent(self, t_ns: int) -> None:
        self._expire(t_ns)
        self._waiting.append(t_ns)

    def command_received(self, t_ns: int) -> None:
        self.command_ns.append(t_ns)
        self._expire(t_ns)
        waiting = self._waiting
        crowded = len(waiting) >= 2
        if crowded and self._crowded:  # a shift, not a backlog: the oldest was never answered
            waiting.popleft()
            self.unanswered += 1
        self._crowded = crowded
        if waiting:
            self.response_ns.append(t_ns - waiting.popleft())

    def _expire(self, now_ns: int) -> None:
        oldest = now_ns - EXPIRY_PERIODS * self.period_ns
        while self._waiting and self._waiting[0] < oldest:
            self._waiting.popleft()
            self.unanswered += 1

    def summary(self) -> dict | None:
        """The figures, in microseconds and milliseconds; None before two commands
        (the response figures are None while no camera frame was answered)."""
        if len(self.command_ns) < 2:
            return None
        response_us = np.frombuffer(self.response_ns, dtype=np.int64) / 1e3
        gaps_ms = np.diff(np.frombuffer(self.command_ns, dtype=np.int64)) / 1e6
        nominal_ms = self.period_ns / 1e6
        mean_ms = float(gaps_ms.mean())
        out = None
        if len(response_us):
            out = {f"p{p:g}".replace(".", "_"): round(float(np.percentile(response_us, p)), 1) for p in PERCENTILES}
            out["max"] = round(float(response_us.max()), 1)
        return {
            "camera_to_eps_cmd_us": out,
            "responses": len(self.response_ns),
            "responses_over_a_period": int((response_us > self.period_ns / 1e3).sum()),
            "unanswered_camera_frames": self.unanswered,
            "eps_cmd_period_ms": {
                "nominal": nominal_ms,
                "mean": round(mean_ms, 4),
                "min": round(float(gaps_ms.min()), 3),
                "max": round(float(gaps_ms.max()), 3),
                "mean_within_3_percent": bool(abs(mean_ms - nominal_ms) <= PERIOD_TOLERANCE * nominal_ms),
                "gaps_over_2_periods": int((gaps_ms > 2 * nominal_ms).sum()),
            },
        }
