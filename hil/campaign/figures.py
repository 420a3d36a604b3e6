"""The figures of one campaign run: the columns of the results, what the
criteria can limit. Each is a number (or a flag) of the whole run, from the
plant's record of it; a figure that does not apply (no fault to detect) is
missing, and a criterion on it passes."""

from __future__ import annotations

import math
from typing import NamedTuple

#: |e_yL - reference| beyond this, the car has left its lane: the loop diverged.
DIVERGED_M = 3.5


class Figure(NamedTuple):
    kind: str  #: "float", "int" or "bool"
    unit: str
    what: str
    deterministic: bool = True  #: the same for the same seed on any machine (not a timing)


FIGURES: dict[str, Figure] = {
    "rms_eyL_error_m": Figure("float", "m", "RMS lateral error at the look-ahead point against the reference"),
    "max_eyL_error_m": Figure("float", "m", "largest lateral error at the look-ahead point"),
    "max_unflagged_eyL_error_m": Figure(
        "float", "m", "largest lateral error while ACTIVE and CTRL_STATUS did not say Limited (off without telling)"
    ),
    "final_eyL_error_m": Figure("float", "m", "lateral error at the end of the run"),
    "max_cg_error_m": Figure("float", "m", "largest lateral error of the centre of gravity: the car in its lane"),
    "takeover_lead_s": Figure(
        "float", "s", "from Limited raised to 0.5 m off while steering (< 0: late; -inf: never; empty: never off)"
    ),
    "max_abs_steer_rad": Figure("float", "rad", "largest steer angle commanded"),
    "max_steer_step_rad": Figure("float", "rad", "largest change of the command from one period to the next"),
    "limit_violations": Figure("int", "", "commands beyond the configured angle or rate limit"),
    "lost_commands": Figure("int", "", "periods without an EPS_CMD"),
    "limited_cycles": Figure("int", "", "cycles whose CTRL_STATUS said a request was shaped or refused"),
    "active_fraction": Figure("float", "", "share of CTRL_STATUS frames that said ACTIVE"),
    "dropouts": Figure("int", "", "times the controller left ACTIVE"),
    "diverged": Figure(
        "bool",
        "",
        f"the lateral error passed {DIVERGED_M:g} m without the controller saying Limited, or ended beyond it",
    ),
    "faults": Figure("int", "", "faults injected"),
    "faults_undetected": Figure("int", "", "faults no CTRL_STATUS reason reported"),
    "max_detection_latency_s": Figure("float", "s", "slowest detection of a fault (inf: one was not detected)"),
    "max_safe_command_latency_s": Figure("float", "s", "slowest safe command after a fault (inf: none came)"),
    "max_recovery_s": Figure("float", "s", "slowest return to ACTIVE after a fault ended (inf: none)"),
    "steps": Figure("int", "", "plant steps simulated"),
    # told = "identified": what hil identify found on the car's identification drive
    "identified_camera_steps": Figure("float", "periods", "camera latency identified (told = identified)"),
    "identified_actuator_steps": Figure("float", "periods", "actuator latency identified (told = identified)"),
    "identified_yaw_gain": Figure("float", "", "yaw gain identified, over the configured car's (told = identified)"),
    "identified_offset_rad": Figure("float", "rad", "steering offset identified, as configured (told = identified)"),
    # what the controller compensates at the end of the run: its online estimates, or what it was told
    "learnt_camera_steps": Figure("int", "periods", "camera latency compensated at the end"),
    "learnt_actuator_steps": Figure("int", "periods", "actuator latency (dead time plus lag) compensated at the end"),
    "learnt_understeer": Figure("float", "rad s^2/m", "understeer gradient of the controller's model at the end"),
    "learnt_offset_rad": Figure("float", "rad", "steering-angle offset compensated at the end"),
    "learnt_at_s": Figure("float", "s", "when the latencies compensated or the model's understeer last changed"),
    # what a sound car shows the plausibility checks: the room their thresholds must leave
    "peak_innovation_eyl_m": Figure("float", "m", "largest lateral-offset innovation of the Kalman filter"),
    "peak_innovation_epsi_rad": Figure("float", "rad", "largest heading innovation of the Kalman filter"),
    "peak_innovation_yaw_rps": Figure("float", "rad/s", "largest yaw-rate innovation of the Kalman filter"),
    "peak_yaw_accel_residual_mps2": Figure("float", "m/s^2", "largest |a_y - Vx r| the IMU check compared"),
    "peak_yaw_accel_share": Figure("float", "", "largest |a_y - Vx r| over the IMU check's tolerance at that speed"),
    "peak_heading_drift_share": Figure(
        "float", "", "largest gap between the IMU's turn and the camera's heading over the drift check's tolerance"
    ),
    "deadline_misses": Figure("int", "", "cycles over the deadline (lock-step: counted, not enforced)", False),
    "cycle_us_p50": Figure("float", "us", "median cycle time the controller reported", False),
    "cycle_us_p99": Figure("float", "us", "99th percentile cycle time", False),
    "cycle_us_max": Figure("float", "us", "longest cycle time", False),
    "wall_s": Figure("float", "s", "wall time of the run", False),
}


def figures_of(summary: dict, record, steps: int) -> dict:
    """The figures of a run from the plant's ``summary`` and ``record``."""
    reports = summary["faults"]
    cycle = summary["controller"]["cycle_us"] or {}
    status_frames = summary["controller"]["status_frames"]
    max_err = summary["max_eyL_error_m"]
    return {
        "rms_eyL_error_m": summary["rms_eyL_error_m"],
        "max_eyL_error_m": max_err,
        "max_unflagged_eyL_error_m": record.max_unflagged_error_m,
        "final_eyL_error_m": record.final_error_m,
        "max_cg_error_m": record.max_cg_error_m,
        "takeover_lead_s": record.takeover_lead_s,  # None: never that far off
        "max_abs_steer_rad": summary["max_abs_steer_rad"],
        "max_steer_step_rad": record.max_steer_step_rad,
        "limit_violations": record.limit_violations,
        "lost_commands": summary["frames"]["lost_commands"],
        "limited_cycles": summary["controller"]["limited_cycles"],
        "active_fraction": record.active_status_frames / status_frames if status_frames else 0.0,
        "dropouts": record.dropouts,
        # Against the request as asked: a request the controller stretched or
        # refused (and said so) may lag it by the whole lane change. Off the
        # road is off a lane's width without warning, or at the end off by
        # more than a refused lane change leaves (two lanes).
        "diverged": bool(
            not math.isfinite(max_err)
            or record.max_unflagged_error_m > DIVERGED_M
            or record.final_error_m > 2 * DIVERGED_M
        ),
        "faults": len(reports),
        "faults_undetected": sum(not r["detected"] for r in reports),
        "max_detection_latency_s": _slowest(reports, "detection_latency_s"),
        "max_safe_command_latency_s": _slowest(reports, "safe_command_latency_s"),
        "max_recovery_s": _slowest(reports, "back_to_active_s"),
        "steps": steps,
        "deadline_misses": summary["controller"]["deadline_misses"],
        "cycle_us_p50": cycle.get("p50"),
        "cycle_us_p99": cycle.get("p99"),
        "cycle_us_max": cycle.get("max"),
    }


def _slowest(reports: list[dict], key: str) -> float | None:
    if not reports:
        return None
    return max(math.inf if r[key] is None else r[key] for r in reports)


def controller_figures(controller) -> dict:
    """The figures of a run from the controller at its end (a
    :class:`hil.supervisor.controller.Controller`)."""
    camera, actuator = controller.estimator.latencies
    eyl, epsi, yaw = controller.estimator.peak_innovation
    at = controller.learnt_at_ns
    return {
        "learnt_camera_steps": camera,
        "learnt_actuator_steps": actuator,
        "learnt_understeer": controller.model_understeer,
        "learnt_offset_rad": controller.offset_rad,
        "learnt_at_s": None if at is None else at * 1e-9,
        "peak_innovation_eyl_m": eyl,
        "peak_innovation_epsi_rad": epsi,
        "peak_innovation_yaw_rps": yaw,
        "peak_yaw_accel_residual_mps2": controller.inputs.peak_yaw_accel_residual_mps2,
        "peak_yaw_accel_share": controller.inputs.peak_yaw_accel_share,
        "peak_heading_drift_share": controller.inputs.peak_heading_drift_share,
    }
