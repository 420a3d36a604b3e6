"""The last guard before the bus: every command, whatever its source, within
the steer angle limit and the rate limit, and never NaN or Inf. The rate limit
holds per unit of time (the EPS sees rad/s): a cycle that comes early gets its
share of a period's step, so no number of cycles beats it. The angle limit is
about the command that steers the wheels straight ahead (:attr:`SteerOutput.centre`,
minus the steering offset learnt online), never more than
:data:`MAX_CENTRE_RAD` from the EPS's own zero."""

from __future__ import annotations

import math

from hil.control.limits import limit_steer, limit_steer_about
from hil.wire.frames import SteerCommand

#: The angle field of an inactive command only needs the NaN guard.
INACTIVE_RANGE_RAD = 0.5
#: The farthest the straight-ahead command may be from the EPS's zero: the
#: uncertainty set's largest steering offset, 0.5 deg (hil/control/envelope.py).
#: A wrong estimate is bounded by it, not covered: one at the edge against an
#: offset at the other side's is 1 deg for the car (settling twice as far
#: off as the uncompensated worst case on the linear loop).
MAX_CENTRE_RAD = math.radians(0.5)


class SteerOutput:
    def __init__(self, u_max_rad: float, du_max_rad: float, period_ns: int) -> None:
        self.u_max = u_max_rad
        self.du_max = du_max_rad  #: per period
        self.period_ns = period_ns
        self.last = SteerCommand(0.0, False)  #: the last command made
        self._last_ns: int | None = None
        self._centre = 0.0

    @property
    def centre(self) -> float:
        """The command that steers the wheels straight ahead: the angle limit is about it."""
        return self._centre

    @centre.setter
    def centre(self, rad: float) -> None:
        # Clamped, not refused: the limit must hold whatever its caller computed.
        self._centre = min(max(rad, -MAX_CENTRE_RAD), MAX_CENTRE_RAD) if math.isfinite(rad) else 0.0

    def step_at(self, t_ns: int) -> float:
        """The largest steer change allowed at ``t_ns``: never more than one period's."""
        if self._last_ns is None:
            return self.du_max
        return self.du_max * min(max(t_ns - self._last_ns, 0) / self.period_ns, 1.0)

    @property
    def previous(self) -> float:
        """The angle the next active command is rate-limited from. After an
        inactive one (the driver's wheel angle, followed while not steering)
        it is brought inside the angle limit first: engaging never sends an
        angle beyond it. (Between active commands the rate limit wins: an
        angle limit that tightens with speed is met at the rate.)"""
        last, c = self.last, self._centre
        if last.active or not math.isfinite(last.angle_rad):
            return last.angle_rad
        return min(max(last.angle_rad, c - self.u_max), c + self.u_max)

    def limit(self, command: SteerCommand, t_ns: int) -> SteerCommand:
        """``command`` within the limits at ``t_ns``; it becomes the last command."""
        if command.active:
            angle = limit_steer_about(command.angle_rad, self.previous, self._centre, self.u_max, self.step_at(t_ns))
        else:
            angle = limit_steer(command.angle_rad, command.angle_rad, INACTIVE_RANGE_RAD, INACTIVE_RANGE_RAD)
        self.last, self._last_ns = SteerCommand(angle, command.active), t_ns
        return self.last

    def replaced(self, command: SteerCommand) -> None:
        """What went out instead (the deadline guard's, or the final release)."""
        self.last = command
