"""The least a reverse curve entered as a curvature step must take the car's
centre off its lane, within the stated steer limits and the loop's latency
(issue 22, "where physics forbids it, derive the bound"), against what
campaigns/roads.toml measured.

The car (the plants' BMW, its linear bicycle model: hil/control/model.py with
the look-ahead at its centre) steady in the first bend; at the step's instant
the road's curvature flips from +kappa to -kappa. Nothing can move the wheels
before the step is seen and acted on: the camera's latency and the EPS's
dead time (roads.toml's 50 + 30 ms, ``REACTION_S``; its 50 ms lag is left
out, a relaxation: it only makes matters worse); after that,
the steer that keeps the largest ``|e_y|`` least, knowing the road exactly,
within the angle limit the controller uses at that speed (its configured
vehicle's, ``MpcConfig.feasible_limit_at``) and the rate limit, back on the
lane within ``AFTER_S``. A linear programme (scipy's HiGHS) finds it. No
controller with those latencies and no preview does better (the camera gives
the curvature only at the car); "with preview" lets the steer move from
``BEFORE_S`` ahead of the step and at once, the best a driver who sees the
road ahead could do.

    python tools/reverse_curve_bound.py [RESULTS_DIR]   # RESULTS_DIR: hil sweep --out of campaigns/roads.toml
"""

from __future__ import annotations

import csv
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
from scipy.optimize import linprog

from hil.config.settings import ControllerConfig
from hil.control.model import discretise, lateral_error_model
from hil.control.vehicle import BMW_320I, SEDAN, VehicleParams

DT_S = 0.02  #: the programme's step
AFTER_S = 12.0  #: time after the step to come back onto the lane
BEFORE_S = 2.0  #: with preview: how long before the step the steer may move
REACTION_S = 0.08  #: campaigns/roads.toml's camera latency and EPS dead time: 50 + 30 ms
#: What the next VEH_SPEED may add (its 20 ms at accel_max_mps2 and its 0.01 m/s resolution,
#: dbc/hil.dbc), as the controller's limit allows for it: hil.supervisor.controller.speed_ahead_mps.
SPEED_AHEAD_MPS = 5.0 * 0.02 + 0.01


def bound(speed_mps: float, a_lat_mps2: float, car: VehicleParams, limits_of: VehicleParams, preview: bool) -> float:
    """The least largest |e_y| (m) of the car's centre over a reverse-curve step."""
    mpc = ControllerConfig().mpc
    v = float(speed_mps)
    kappa = min(a_lat_mps2 / v**2, 0.05 * (a_lat_mps2 / 3.0))  # as campaigns/roads.toml: R = 20 m at 3 m/s^2
    u_max = mpc.feasible_limit_at(limits_of, v, SPEED_AHEAD_MPS)
    continuous = lateral_error_model(car, v, 0.0)  # e_y of the centre
    model = discretise(continuous, DT_S)
    # Steady in the first bend: A x + B2 delta + Bq V kappa = 0 with e_y = 0, for (x2, e_psi, psi_dot, delta).
    unknown = np.column_stack([continuous.A[:, 1:], continuous.B2])
    x2, e_psi, psi_dot, steady = np.linalg.lstsq(unknown, -continuous.Bq * v * kappa, rcond=None)[0]
    x0 = np.array([0.0, x2, e_psi, psi_dot])
    before = int(round(BEFORE_S / DT_S)) if preview else 0
    n = before + int(round(AFTER_S / DT_S))  # steer values delta_0 .. delta_(n-1); the step at index `before`
    road = np.where(np.arange(n) < before, v * kappa, -v * kappa)
    # The states, linear in delta: x_(k+1) = Phi x_k + Gamma2 delta_k + Gammaq psi_dot_d_k.
    sens, free = np.zeros((4, n)), x0.copy()
    e_map, e_free = np.zeros((n, n)), np.zeros(n)
    for k in range(n):
        sens = model.Phi @ sens
        sens[:, k] += model.Gamma2
        free = model.Phi @ free + model.Gammaq * road[k]
        e_map[k], e_free[k] = sens[0], free[0]
    last = (sens, free)
    # variables [delta_0 .. delta_(n-1), m]: minimise m
    c = np.zeros(n + 1)
    c[-1] = 1.0
    rows, rhs = [], []
    for sign in (1.0, -1.0):  # |e_k| <= m
        rows.append(np.hstack([sign * e_map, -np.ones((n, 1))]))
        rhs.append(-sign * e_free)
    du = mpc.rate_max_rps * DT_S
    rate = np.zeros((n, n + 1))  # |delta_k - delta_(k-1)| <= du, delta_(-1) the first bend's
    rate[np.arange(n), np.arange(n)] = 1.0
    rate[np.arange(1, n), np.arange(n - 1)] = -1.0
    first = np.zeros(n)
    first[0] = steady
    rows += [rate, -rate]
    rhs += [du + first, du - first]
    A_ub, b_ub = np.vstack(rows), np.concatenate(rhs)
    # back on the lane and going along it at the end (e_y and its rate 0)
    rate_row = continuous.A[0] @ last[0]
    A_eq = np.vstack([np.append(last[0][0], 0.0), np.append(rate_row, 0.0)])
    b_eq = np.array([-last[1][0], -continuous.A[0] @ last[1]])
    bounds = [(-u_max, u_max)] * n + [(0.0, None)]
    if not preview:  # the wheels hold the first bend's angle until the step is acted on
        held = int(round(REACTION_S / DT_S))
        bounds[:held] = [(steady, steady)] * held
    res = linprog(c, A_ub=A_ub, b_ub=b_ub, A_eq=A_eq, b_eq=b_eq, bounds=bounds, method="highs")
    if not res.success:
        # Not back on the lane within AFTER_S: the least largest error over
        # that time is still a bound on the whole manoeuvre's (a lower one).
        res = linprog(c, A_ub=A_ub, b_ub=b_ub, bounds=bounds, method="highs")
        if not res.success:
            return float("inf")
    return float(res.x[-1])


def measured(results: Path) -> dict[tuple, float]:
    """The largest off-centre error of each (told, speed, a_lat) of the campaign's
    curvature-step runs without a lane change, over both plants."""
    worst: dict[tuple, float] = defaultdict(float)
    with open(results / "results.csv", newline="") as fh:
        for r in csv.DictReader(fh):
            if r["axis.clothoid"] == "0" and r["axis.lane_change"] == "0":
                key = (r["axis.told"], float(r["axis.v"]), float(r["axis.a_lat"]))
                worst[key] = max(worst[key], float(r["max_cg_error_m"]))
    return worst


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        runs = measured(Path(argv[0])) if argv else {}
    except (OSError, KeyError, ValueError) as err:
        print(f"error: {argv[0]}: not the results of campaigns/roads.toml ({err})", file=sys.stderr)
        return 2
    columns = ("speed, m/s", "a_lat, m/s^2", "told", "bound, no preview, m", "with preview, m", "measured, m")
    print("| " + " | ".join(columns) + " | over the bound |")
    print("|---|---|---|---|---|---|---|")
    # told the truth the limits are the BMW's own; online they are the configured sedan's
    for told, limits_of in (("truth", BMW_320I), ("online", SEDAN)):
        for v in (5.0, 10.0, 20.0, 30.0, 40.0):
            for a in (2.5, 3.0):
                b0 = bound(v, a, BMW_320I, limits_of, preview=False)
                b1 = bound(v, a, BMW_320I, limits_of, preview=True)
                got = runs.get((told, v, a))
                ratio = f"{got / b0:.2f}" if got is not None and np.isfinite(b0) and b0 > 0 else "-"
                shown = f"{got:.2f}" if got is not None else "-"
                print(f"| {v:g} | {a:g} | {told} | {b0:.2f} | {b1:.2f} | {shown} | {ratio} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
