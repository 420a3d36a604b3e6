"""The controller's state machine: one update per tick, from what the tick
found, and the kind of command that state sends. Pure, no clock.

    INIT ──inputs valid──> READY ──ready_cycles valid in a row──> ACTIVE
      ^                      │                                      │
      └──────inputs lost─────┘           inputs lost, or the plan ran out
      ^                                                             v
      └──────────── ramped out ──────────────────────────────── DEGRADED
                                                 (hold hold_cycles, then ramp out)
    any state ──internal error, time going back──> FAULT (until restart)

Control returns only through READY: DEGRADED finishes its ramp-out first,
whatever the inputs do meanwhile.
"""

from __future__ import annotations

import enum
import logging
from typing import NamedTuple

from hil.wire.frames import ControllerState

log = logging.getLogger(__name__)

State = ControllerState

#: A command this close to the centre has been ramped out.
CENTRED_RAD = 1e-12


class Mode(enum.Enum):
    """What the command of a tick is (the controller makes it)."""

    PASSIVE = "passive"  #: no request; the angle field follows the wheel (the MPC's u(k-1))
    STEER = "steer"  #: the plan's input, requested
    HOLD = "hold"  #: the last request again
    RAMP = "ramp"  #: towards the centre, one rate-limited step
    RELEASE = "release"  #: centred: the request flag goes off
    FAULT = "fault"  #: no request, centred


class Tick(NamedTuple):
    """What a tick found before the state is updated."""

    reason: int  #: 0 when every input is valid and the EPS follows; else why not (CTRL_STATUS.Reason)
    qp_failed: bool = False  #: the MPC ran and gave no plan
    no_plan: bool = False  #: nothing to steer by: no plan made yet, or the last one has run out
    qp_reason: int = 0  #: the reason to publish for a failed QP while steering
    #: The last command sent, from where a ramp-out ends (the EPS's zero, or
    #: the nearest angle to it the output's window allows).
    ramp_left_rad: float = 0.0


class Supervisor:
    def __init__(self, ready_cycles: int, hold_cycles: int) -> None:
        self.ready_cycles = ready_cycles
        self.hold_cycles = hold_cycles
        self.state = State.INIT
        self.reason = 0
        self._valid_run = 0  #: ticks with valid inputs in a row
        self._degraded_for = 0  #: ticks in DEGRADED

    def solves(self, inputs_ok: bool) -> bool:
        """Whether this tick runs the MPC: with valid inputs, in every state
        that is or becomes READY or ACTIVE by them."""
        return inputs_ok and self.state in (State.INIT, State.READY, State.ACTIVE)

    def update(self, tick: Tick) -> Mode:
        """The one state transition of a tick, and the kind of command to send."""
        previous = self.state
        self.state, mode = self._next(tick)
        # A failed QP is the reason while the inputs are fine (the MPC runs only then).
        self.reason = tick.qp_reason if tick.qp_failed else tick.reason
        if self.state is not previous:
            log.info("state %s -> %s (reason %d)", previous.name, self.state.name, self.reason)
        return mode

    def _next(self, tick: Tick) -> tuple[State, Mode]:
        ok = tick.reason == 0
        self._valid_run = self._valid_run + 1 if ok else 0
        state = self.state
        if state is State.FAULT:
            return State.FAULT, Mode.FAULT
        if state is State.DEGRADED:
            return self._degrading(tick.ramp_left_rad)
        if state is State.ACTIVE:
            if ok and not tick.no_plan:
                return State.ACTIVE, Mode.STEER
            self._valid_run = 0
            self._degraded_for = 0
            return self._degrading(tick.ramp_left_rad)
        if not ok:  # INIT, READY
            return State.INIT, Mode.PASSIVE
        if state is State.INIT:
            self._valid_run = 1
        if self._valid_run > self.ready_cycles and not tick.no_plan:  # never ACTIVE without a plan
            return State.ACTIVE, Mode.STEER
        return State.READY, Mode.PASSIVE

    def _degrading(self, ramp_left_rad: float) -> tuple[State, Mode]:
        """Hold the last request, then ramp it out at the rate limit, then release."""
        self._degraded_for += 1
        if self._degraded_for <= self.hold_cycles:
            return State.DEGRADED, Mode.HOLD
        if abs(ramp_left_rad) > CENTRED_RAD:
            return State.DEGRADED, Mode.RAMP
        return State.INIT, Mode.RELEASE

    def fault(self, reason: int) -> None:
        """FAULT until restart."""
        self.state, self.reason = State.FAULT, reason
