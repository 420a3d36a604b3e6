"""The electric power steering: its own watchdog on EPS_CMD, and the steering
actuator (dead time, first-order lag, rate limit)."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from hil.wire.codec import Decoded
from hil.wire.frames import EpsState, EpsStatus
from hil.wire.receive import MessageMonitor, Reason
from plant import bounds

# Bounds a reviewer can check against a real EPS: a steering actuator's lag is
# tens of ms (1 s is ten times the slowest), its dead time a few periods, its
# start-up well under 10 s; a watchdog must see at least one period's silence
# (less would time out a healthy controller) and releases within 200 ms (more
# is no watchdog for a 10 ms command).
MAX_TAU_S = 1.0
MAX_DEAD_TIME_STEPS = 50
MAX_STARTUP_STEPS = 1000
MAX_TIMEOUT_CYCLES = 20.0
#: A wheel misaligned by more than 3 degrees is a broken car, not an offset to learn.
MAX_ANGLE_OFFSET_RAD = 0.05


@dataclass(frozen=True)
class ActuatorParams:
    tau_s: float = 0.0  #: first-order lag of the road-wheel angle; 0: none
    rate_limit_rps: float = math.inf  #: road-wheel angle rate limit
    dead_time_steps: int = 0  #: periods between a request and its effect
    startup_steps: int = 10  #: NOT_READY for this long after power-up
    #: EPS_CMD timeout of the EPS's watchdog, in its cycle times.
    command_timeout_cycles: float = 3.0
    #: The road wheels stand this far (left, positive) from the angle the EPS
    #: reports and controls: a misaligned wheel or a biased angle sensor.
    angle_offset_rad: float = 0.0

    def __post_init__(self) -> None:
        bounds.number("tau_s", self.tau_s, 0.0, MAX_TAU_S, "s")
        if not self.rate_limit_rps > 0:  # also refuses NaN; inf is the default, no limit
            raise ValueError(f"rate_limit_rps must be positive (inf: no limit), got {self.rate_limit_rps!r}")
        bounds.whole("dead_time_steps", self.dead_time_steps, 0, MAX_DEAD_TIME_STEPS)
        bounds.whole("startup_steps", self.startup_steps, 0, MAX_STARTUP_STEPS)
        bounds.number("command_timeout_cycles", self.command_timeout_cycles, 1.0, MAX_TIMEOUT_CYCLES, "cycles")
        bounds.number("angle_offset_rad", self.angle_offset_rad, -MAX_ANGLE_OFFSET_RAD, MAX_ANGLE_OFFSET_RAD, "rad")


class Eps:
    """Follows a valid, active request; otherwise releases the wheel (the angle
    returns to zero, as a hands-off steering wheel self-aligns)."""

    def __init__(self, params: ActuatorParams, cycle_ns: int, dt_s: float) -> None:
        self.params = params
        self.dt = dt_s
        self.watchdog = MessageMonitor(
            "EPS_CMD",
            cycle_ns,
            timeout_cycles=params.command_timeout_cycles,
            max_delta_counter=3,  # two lost commands in a row are tolerated
            recover_frames=1,
        )
        self.angle = 0.0
        self.state = EpsState.NOT_READY
        self.forced_state: EpsState | None = None  #: fault injection
        self.driver_torque_nm = 0.0
        self._pipe: deque[float] = deque([0.0] * (params.dead_time_steps + 1), maxlen=params.dead_time_steps + 1)
        self._steps = 0
        self.following = False

    def on_command(self, decoded: Decoded, t_ns: int) -> Reason:
        return self.watchdog.on_frame(decoded, t_ns)

    def step(self, t_ns: int) -> None:
        """Advance one period, using the request valid at ``t_ns``."""
        self._steps += 1
        if self.forced_state is not None:
            self.state = self.forced_state
        elif self._steps <= self.params.startup_steps:
            self.state = EpsState.NOT_READY
        elif self.state is EpsState.NOT_READY:
            self.state = EpsState.READY
        cmd = self.watchdog.latest
        ok = (
            self.state in (EpsState.READY, EpsState.ACTIVE)
            and self.watchdog.status(t_ns) is Reason.OK
            and cmd is not None
            and cmd.active
        )
        if self.forced_state is None and self._steps > self.params.startup_steps:
            self.state = EpsState.ACTIVE if ok else EpsState.READY
        self.following = ok
        self._pipe.append(cmd.angle_rad if ok else 0.0)
        target = self._pipe[0]
        p = self.params
        desired = target if p.tau_s == 0 else self.angle + (target - self.angle) * (1 - math.exp(-self.dt / p.tau_s))
        max_step = p.rate_limit_rps * self.dt
        self.angle += min(max(desired - self.angle, -max_step), max_step)

    @property
    def road_wheel_rad(self) -> float:
        """The angle the wheels really stand at: what steers the car."""
        return self.angle + self.params.angle_offset_rad

    def status(self) -> EpsStatus:
        return EpsStatus(self.state, self.angle, self.driver_torque_nm)
