"""The README's two tables of "Robustness" (hil/tools/robust.py):

- ``latencies``: failing (speed, car) pairs and the worst spectral radius over
  the uncertainty set (192 corners, 64 inside) at 5, 10, ..., 40 m/s, for each
  nominal camera/EPS latency the controller could compensate: how the
  default 7/7 was chosen;
- ``cars``: diverging cars of the same 256 at each speed, the default
  configuration with its configured latencies and with those its online
  estimates settle at.

    python tools/robust_sweep.py latencies|cars
"""

from __future__ import annotations

import sys
from dataclasses import replace

from hil.config.settings import ControllerConfig
from hil.control.estimator import EstimatorConfig
from hil.tools.robust import RHO_MAX, cars, check, check_car, nominal_at

SPEEDS = (5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0)
CANDIDATES = ((0, 0), (0, 3), (5, 3), (5, 5), (5, 7), (7, 3), (7, 5), (7, 7), (8, 5), (8, 7), (10, 3), (10, 5), (10, 7))


def latencies() -> None:
    samples = cars(64)
    print("| camera, EPS (periods) | failing pairs | worst spectral radius |")
    print("|---|---|---|")
    for dc, da in CANDIDATES:
        config = replace(
            ControllerConfig(), estimator=EstimatorConfig(camera_latency_steps=dc, actuator_latency_steps=da)
        )
        # The configured latencies only: the loop without online estimation.
        config = replace(config, adaptation=replace(config.adaptation, enabled=False))
        results = check(config, SPEEDS, samples)
        worst = max(r.worst_rho.rho for r in results)
        print(f"| {dc}, {da} | {sum(r.failed for r in results)} | {worst:.3f} |", flush=True)


def diverging() -> None:
    config = ControllerConfig()
    samples = cars(64)
    print("| speed, m/s | configured | learnt |")
    print("|---|---|---|")
    for v in SPEEDS:
        nominal = nominal_at(config, v)
        results = [check_car(config, nominal, car, v) for car in samples]
        configured = sum(r.rho > RHO_MAX for r in results)
        learnt = sum(r.adapted_rho > RHO_MAX for r in results)
        print(f"| {v:g} | {configured} | {learnt} |", flush=True)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    tables = {"latencies": latencies, "cars": diverging}
    if len(argv) != 1 or argv[0] not in tables:
        print("usage: python tools/robust_sweep.py latencies|cars", file=sys.stderr)
        return 2
    tables[argv[0]]()
    return 0


if __name__ == "__main__":
    sys.exit(main())
