"""What a run says about each injected fault: how fast it was detected, when
the safe command came, what was sent meanwhile, and how control came back."""

from __future__ import annotations

from hil.wire.frames import ControllerState

TOLERANCE_RAD = 1.5e-6  # one step of EPS_CMD's resolution, plus rounding
TAIL_S = 2.0  # observed after the fault ends, for recovery


def fault_report(fault, record, steps: int, dt: float) -> dict:
    """The report of ``fault`` from the ``record`` of a run of ``steps`` steps of ``dt``."""
    start = int(round(fault.start_s / dt))
    end = int(round(fault.end_s / dt))
    last = min(steps, end + int(round(TAIL_S / dt)))
    status = record.status_log
    active_before = status.get(start - 1, (None, None))[0] == ControllerState.ACTIVE

    detected = next((k for k in range(start, last) if k in status and status[k][1] != 0), None)
    safe = next((k for k in range(start, last) if k in status and status[k][0] != ControllerState.ACTIVE), None)
    commands = [(k, record.command_log[k]) for k in range(start, last) if k in record.command_log]
    angles = [abs(c.angle_rad) for _, c in commands if c.active]
    rates = []
    previous = record.command_log.get(start - 1)
    prev_k = start - 1
    for k, c in commands:
        if c.active and previous is not None and previous.active and k == prev_k + 1:
            rates.append(abs(c.angle_rad - previous.angle_rad))
        previous, prev_k = c, k
    # Judged by the record against the limits it watches (the controller's).
    violations = [{"t_s": round(k * dt, 3), **what} for k, what in record.violation_log if start <= k < last]
    recovered = next((k for k in range(end, last) if k in status and status[k][0] == ControllerState.ACTIVE), None)
    through_ready = None
    if recovered is not None:
        states = [status[k][0] for k in range(safe if safe is not None else end, recovered) if k in status]
        through_ready = ControllerState.READY in states or active_before is False
    return {
        "kind": fault.kind,
        "message": fault.message,
        "start_s": fault.start_s,
        "duration_s": fault.duration_s,
        "controller_active_before": active_before,
        "detected": detected is not None,
        "detection_latency_s": None if detected is None else round((detected - start) * dt, 6),
        "detection_reason": None if detected is None else status[detected][1],
        "safe_command_latency_s": None if safe is None else round((safe - start) * dt, 6),
        "max_abs_steer_rad": max(angles, default=0.0),
        "max_steer_step_rad": max(rates, default=0.0),
        "limit_violations": violations,
        "back_to_active_s": None if recovered is None else round((recovered - end) * dt, 6),
        "back_through_ready": through_ready,
    }
