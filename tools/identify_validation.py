"""``hil identify`` against the plant's truth: the identification drive
(plant scenario ``identification``) on every vehicle of the plant, over the
latency range of the uncertainty set, steered by the default configuration
(which is told none of it); each log identified, and the figures set beside
the scenario's own.

    python tools/identify_validation.py [--quick] [--out DIR]

Prints a Markdown table (the README's, "Identification") and exits 1 if a
latency is off by more than one period or a yaw gain by more than 10 %.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

from hil.config.settings import ControllerConfig
from hil.control.delay_fit import YawModel
from hil.control.vehicle import PRESETS
from hil.tools.identify import identify, read_drive
from hil.tools.pairing import run_pair
from hil.wire.matrix import CanMatrix
from plant.scenario import BUILTIN
from plant.vehicles import VehicleScale

CARS = (("linear", "sedan"), ("linear", "bmw_320i"), ("nonlinear", "bmw_320i"))
CAMERA_STEPS = (0, 5, 10, 15)
ACTUATORS = ((0, 0.0), (5, 0.0), (10, 0.0), (0, 0.05), (3, 0.07), (5, 0.03))  #: (dead time steps, lag s)
SCALES = (VehicleScale(), VehicleScale(1.2, 1.2, 1.1, 0.9))


def cases(quick: bool):
    if quick:
        yield from (
            ("linear", "sedan", 10, (5, 0.03), SCALES[1]),
            ("linear", "bmw_320i", 15, (0, 0.05), SCALES[0]),
            ("nonlinear", "bmw_320i", 5, (3, 0.07), SCALES[1]),
        )
        return
    for (model, vehicle), cam, act, scale in itertools.product(CARS, CAMERA_STEPS, ACTUATORS, SCALES):
        yield model, vehicle, cam, act, scale


def run_case(model, vehicle, cam, act, scale, out: Path) -> dict:
    base = BUILTIN["identification"]
    dead, tau = act
    scenario = replace(
        base,
        name=f"{model}-{vehicle}-c{cam}-d{dead}-t{tau:g}-s{scale.cf:g}",
        model=model,
        vehicle=vehicle,
        camera=replace(base.camera, latency_steps=cam),
        eps=replace(base.eps, dead_time_steps=dead, tau_s=tau, angle_offset_rad=0.005),
        vehicle_scale=scale,
    )
    config = ControllerConfig()  # the defaults: the truth hidden
    log = out / f"{scenario.name}.log"
    summary, _, _ = run_pair(scenario, scenario.name, log_path=log, keep_series=False, config=config)
    dt = config.timing.period_ms / 1e3
    result = identify(read_drive(log, CanMatrix()), config.vehicle, dt)
    truth_act = dead + int(round(tau / dt))
    car = scale.apply(PRESETS[vehicle])
    speed = base.speed[0][1]
    true_gain = YawModel(car, dt).steady_gain(speed) / YawModel(config.vehicle, dt).steady_gain(speed)
    row = {
        "case": scenario.name,
        "max_error_m": summary["max_eyL_error_m"],
        "camera": (cam, None if result.camera is None else result.camera.delay_steps),
        "actuator": (truth_act, result.actuator_latency_steps),
        "yaw_gain": (true_gain, result.yaw_gain),
    }
    cam_ok = result.camera is not None and abs(result.camera.delay_steps - cam) <= 1
    act_ok = result.actuator is not None and abs(result.actuator_latency_steps - truth_act) <= 1
    gain_ok = result.yaw_gain is not None and abs(result.yaw_gain / true_gain - 1) <= 0.10
    row["ok"] = cam_ok and act_ok and gain_ok
    return row


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="three representative drives only")
    parser.add_argument("--out", type=Path, help="keep the logs here (default: a temporary directory)")
    args = parser.parse_args(argv)
    out = args.out or Path(tempfile.mkdtemp(prefix="hil-identify-"))
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    print("| drive | max error m | camera true / identified | actuator true / identified | yaw gain true / found |")
    print("|---|---|---|---|---|")
    for case in cases(args.quick):
        r = run_case(*case, out)
        rows.append(r)
        fmt = lambda v: "-" if v is None else f"{v:.3f}" if isinstance(v, float) else str(v)  # noqa: E731
        print(
            f"| {r['case']} | {r['max_error_m']:.2f} | {r['camera'][0]} / {fmt(r['camera'][1])} | "
            f"{r['actuator'][0]} / {fmt(r['actuator'][1])} | {r['yaw_gain'][0]:.3f} / {fmt(r['yaw_gain'][1])} |"
            + ("" if r["ok"] else " **off**"),
            flush=True,
        )
    bad = [r for r in rows if not r["ok"]]
    print(f"\n{len(rows) - len(bad)} of {len(rows)} drives identified within one period and 10 %")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
