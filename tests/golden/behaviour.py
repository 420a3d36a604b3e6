"""The controller's behaviour, recorded: what it sends, cycle by cycle, on the
demo's scenarios (with and without faults) in lock-step, and the figures of
`hil paper`. A refactoring must leave all of it unchanged
(tests/test_behaviour.py); a deliberate change of behaviour records it anew:

    .venv/bin/python tests/golden/behaviour.py    # rewrites tests/golden/behaviour.json

and says so in its commit.
"""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path

GOLDEN = Path(__file__).with_name("behaviour.json")

#: (name, scenario, duration s or None, fault specs)
RUNS = (
    ("lane_change", "lane_change", None, ()),
    ("curvy_road", "curvy_road", 12.0, ()),
    ("loss", "lane_change", 14.0, ("loss@12+0.3",)),
    ("sensor_stuck", "lane_change", 14.0, ("sensor_stuck@12+0.5",)),
    ("driver_torque", "lane_change", 14.0, ("driver_torque@12+0.5",)),
    ("request_shaped", "lane_change", 10.0, ()),  # requests below
    # The paper's case A through the whole loop, as it was before the road
    # preset became the default (and the engage from a turned wheel, below).
    ("lane_change_A", "lane_change", None, ()),
    ("curvy_road_A", "curvy_road", 12.0, ()),
)
#: Runs with another preset than the default.
PRESET_OF_RUN = {"lane_change_A": "A", "curvy_road_A": "A"}
SHAPED_REQUESTS = ((2.0, -3.5, 2.0), (6.0, -4.5, 3.0))  # too fast, then beyond the output limit


def record_run(name: str, scenario_name: str, duration: float | None, faults) -> dict:
    from hil.tools.pairing import run_pair
    from plant.faults import parse_fault
    from plant.scenario import Request, load_scenario

    scenario = load_scenario(scenario_name)
    if duration is not None:
        scenario = replace(scenario, duration_s=duration)
    if faults:
        scenario = replace(scenario, faults=tuple(parse_fault(f) for f in faults))
    if name == "request_shaped":
        scenario = replace(scenario, requests=tuple(Request(*r) for r in SHAPED_REQUESTS))
    config = None
    if name in PRESET_OF_RUN:
        from hil.control.presets import PRESETS
        from hil.tools.pairing import controller_config_for

        config = replace(controller_config_for(scenario), mpc=PRESETS[PRESET_OF_RUN[name]])
    summary, emulator, _ = run_pair(scenario, f"golden-{name}", config=config)
    steps = sorted(emulator.record.command_log)
    return {
        "commands_urad": [round(emulator.record.command_log[k].angle_rad * 1e6) for k in steps],
        "active": "".join("1" if emulator.record.command_log[k].active else "0" for k in steps),
        "status": [list(emulator.record.status_log[k]) for k in sorted(emulator.record.status_log)],
        "rms_eyL_error_m": round(summary["rms_eyL_error_m"], 9),
        "max_eyL_error_m": round(summary["max_eyL_error_m"], 9),
        "faults": [
            {k: f[k] for k in ("detection_latency_s", "detection_reason", "safe_command_latency_s", "back_to_active_s")}
            for f in summary["faults"]
        ],
    }


def record_paper() -> dict:
    from hil.control.presets import PAPER_CASES
    from hil.tools.closed_loop import PAPER_EXPERIMENT, case_summary, simulate

    keep = ("rms_eyL_error_m", "max_eyL_error_m", "rms_epsi_error_rad", "max_abs_steer_rad", "steer_saturated_s")
    out = {}
    for name, config in PAPER_CASES.items():
        s = case_summary(config, simulate(PAPER_EXPERIMENT, config))
        out[name] = {k: (round(s[k], 12) if isinstance(s[k], float) else s[k]) for k in keep}
        out[name]["terminal_infeasible"] = s["terminal_infeasible"]
    return out


def record() -> dict:
    return {"runs": {name: record_run(name, *rest) for name, *rest in RUNS}, "paper": record_paper()}


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
    GOLDEN.write_text(json.dumps(record(), separators=(",", ":")) + "\n")
    print(f"wrote {GOLDEN}")
