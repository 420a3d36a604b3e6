"""The online estimates against the plant's truth: the identification drive
(plant scenario ``identification``) with a wheel 0.29 deg off, on a few cars
and latencies, steered three ways: the default configuration as it is (online
estimation on), told the truth (``controller_config_for``), and the defaults
with ``[adaptation] enabled = false``. Prints the latencies learnt and the
RMS/max lateral error after 30 s (the README's table, "Online estimation").

    python tools/online_validation.py
"""

from __future__ import annotations

import sys
from dataclasses import replace

import numpy as np

from hil.config.settings import ControllerConfig
from hil.control.adaptation import AdaptationConfig
from hil.tools.pairing import controller_config_for, run_pair
from plant.scenario import BUILTIN
from plant.vehicles import VehicleScale

#: (speed m/s, camera periods, EPS dead time periods, EPS lag s, plant, vehicle, tyre stiffness scale)
CASES = (
    (20.0, 10, 5, 0.03, "linear", "sedan", 1.2),
    (20.0, 0, 0, 0.0, "linear", "sedan", 1.0),
    (20.0, 15, 10, 0.0, "linear", "bmw_320i", 1.0),
    (20.0, 15, 0, 0.1, "nonlinear", "bmw_320i", 1.2),
    (15.0, 5, 3, 0.07, "nonlinear", "bmw_320i", 0.8),
)
AFTER_S = 30.0


def error_after(emulator, t0: float = AFTER_S) -> tuple[float, float]:
    rows = np.array([row[:3] for row in emulator.record.rows])  # t, e_yL, its reference
    err = np.abs(rows[rows[:, 0] >= t0, 1] - rows[rows[:, 0] >= t0, 2])
    return float(np.sqrt(np.mean(err**2))), float(err.max())


def main() -> int:
    base = BUILTIN["identification"]
    print("| drive | latencies learnt / truth | online | told the truth | defaults (7, 7) |")
    print("|---|---|---|---|---|")
    for v, cam, dead, tau, model, vehicle, stiffness in CASES:
        scenario = replace(
            base,
            model=model,
            vehicle=vehicle,
            speed=((0.0, v),),
            camera=replace(base.camera, latency_steps=cam),
            eps=replace(base.eps, dead_time_steps=dead, tau_s=tau, angle_offset_rad=0.005),
            vehicle_scale=VehicleScale(stiffness, stiffness, 1.1, 1.1),
        )
        ways = {
            "online": ControllerConfig(),
            "told": controller_config_for(scenario),
            "fixed": replace(ControllerConfig(), adaptation=AdaptationConfig(enabled=False)),
        }
        out = {}
        for name, config in ways.items():
            _, emulator, service = run_pair(scenario, f"online-{name}", config=config)
            out[name] = (error_after(emulator), service.controller.estimator.latencies)
        truth = (cam, dead + round(tau / 0.01))
        cells = " | ".join(f"{out[n][0][0]:.3f} / {out[n][0][1]:.3f}" for n in ways)
        learnt = out["online"][1]
        print(
            f"| {v:g} m/s, {10 * cam} ms, {10 * dead} + {1e3 * tau:.0f} ms, {model}, {vehicle}, x{stiffness:g} | "
            f"{learnt[0]}, {learnt[1]} / {truth[0]}, {truth[1]} | {cells} |",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
