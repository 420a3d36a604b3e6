"""``hil check``: is a configuration stable over the operating envelope?

At each speed of the schedule: the spectral radius of the MPC's unconstrained
closed loop (hil/control/stability.py), the actuator dead time it tolerates,
and three constrained closed-loop runs on the linear model from the
envelope's worst corners (hil/control/envelope.py), through the real MPC, its limits and the controller's
request shaping:

    offset       the car 1.5 m off the lane centre, heading 0.05 rad further away
    bend         a bend from t = 0 as tight as the envelope has at that speed
                 (3 m/s^2 of lateral acceleration, or 90 % of the steer limit)
    lane_change  3.5 m in 3 s, shaped to the limits as the controller shapes it

A speed passes when the loop is stable unconstrained and every run stays
within a lane's width of its reference and settles by its end. ``hil run``
makes the same check at start-up, on fewer speeds, and refuses a
configuration that fails it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np

from hil.config.settings import ControllerConfig
from hil.control.envelope import ENVELOPE, tightest_curvature
from hil.control.mpc import MpcConfig
from hil.control.reference import LateralProfile, Manoeuvre
from hil.control.shaping import SteerLimits, shape
from hil.control.stability import closed_loop, spectral_radius, tolerated_dead_steps, unconstrained_law
from hil.supervisor.controller import speed_ahead_mps
from hil.tools.closed_loop import Experiment, build_mpc, simulate
from hil.wire.matrix import CanMatrix

BEND_STEER_SHARE = 0.9  #: the tightest bend takes at most this share of the angle limit

RHO_MAX = 1.0 - 1e-6  #: a spectral radius at 1 is an integrator left open, not convergence
DIVERGED_M = 3.5  #: beyond its reference by a lane's width: the car has left the road
SETTLED_M = {"offset": 0.5, "bend": 0.5, "lane_change": 0.2}  #: |error| at the end of a run
SETTLE_S = 12.0  #: how long a run goes on after its last move


@dataclass(frozen=True)
class Corner:
    name: str
    max_error_m: float
    final_error_m: float
    max_steer_rad: float
    note: str = ""

    @property
    def ok(self) -> bool:
        return (
            math.isfinite(self.max_error_m)
            and self.max_error_m < DIVERGED_M
            and abs(self.final_error_m) <= SETTLED_M[self.name]
        )


@dataclass(frozen=True)
class SpeedCheck:
    speed_mps: float
    rho: float  #: spectral radius of the unconstrained loop
    dead_steps: int  #: actuator dead time (periods) the unconstrained loop tolerates
    corners: tuple[Corner, ...]

    @property
    def ok(self) -> bool:
        return self.rho <= RHO_MAX and all(c.ok for c in self.corners)

    def as_dict(self) -> dict:
        return {
            "speed_mps": self.speed_mps,
            "pass": self.ok,
            "spectral_radius": self.rho,
            "dead_steps_tolerated": self.dead_steps,
            "corners": {
                c.name: {
                    "pass": c.ok,
                    "max_error_m": c.max_error_m,
                    "final_error_m": c.final_error_m,
                    "max_steer_rad": c.max_steer_rad,
                    "note": c.note,
                }
                for c in self.corners
            },
            "failure": self.failure(),
        }

    def failure(self) -> str:
        """What failed, for an ``error:``; empty when it passed."""
        why = [f"the unconstrained loop is unstable (spectral radius {self.rho:.6f})"] if self.rho > RHO_MAX else []
        for c in self.corners:
            if not c.ok:
                why.append(
                    f"the {c.name.replace('_', ' ')} run goes {c.max_error_m:.2f} m off its reference "
                    f"and ends {abs(c.final_error_m):.2f} m off (at most {DIVERGED_M:g} and {SETTLED_M[c.name]:g})"
                )
        return "; ".join(why)


def schedule_speeds(config: ControllerConfig) -> np.ndarray:
    t = config.timing
    n = int(round((t.speed_max_mps - t.speed_min_mps) / t.speed_step_mps)) + 1
    return t.speed_min_mps + t.speed_step_mps * np.arange(n)


def startup_speeds(config: ControllerConfig, n: int = 4) -> np.ndarray:
    """The speeds ``hil run`` checks at start-up: both ends of the schedule and between."""
    grid = schedule_speeds(config)
    return grid[np.unique(np.linspace(0, len(grid) - 1, n).round().astype(int))]


def check_speed(config: ControllerConfig, speed_mps: float) -> SpeedCheck:
    # The MPC the controller builds for this speed, with the tightest angle
    # limit it steers with in this speed's cell (it sets the limit of the
    # speed driven on every tick: the fastest of the cell has the tightest).
    mpc_config = replace(config.mpc, u_max_rad=_cell_limit(config, speed_mps))
    base = Experiment(
        vehicle=config.vehicle,
        vx_mps=float(speed_mps),
        lookahead_m=config.lookahead_m,
        dt_s=mpc_config.dt_s,
        profile=LateralProfile(),
    )
    mpc, model = build_mpc(base, mpc_config)
    law = unconstrained_law(mpc.qp)
    rho = spectral_radius(closed_loop(model, law))
    corners = (
        _run(
            "offset",
            replace(base, x0=(ENVELOPE.offset_m, 0.0, ENVELOPE.heading_rad, 0.0), duration_s=SETTLE_S),
            mpc_config,
        ),  # fmt: skip
        _run("bend", replace(base, curvature_1pm=_tightest_bend(config, speed_mps), duration_s=SETTLE_S), mpc_config),
        _lane_change(base, config, mpc_config),
    )
    return SpeedCheck(float(speed_mps), rho, tolerated_dead_steps(model, law), corners)


def check(config: ControllerConfig, speeds=None) -> list[SpeedCheck]:
    """The check at ``speeds`` (default: every speed of the schedule)."""
    return [check_speed(config, v) for v in (schedule_speeds(config) if speeds is None else speeds)]


def _cell_top(config: ControllerConfig, speed_mps: float) -> float:
    return float(speed_mps) + 0.5 * config.timing.speed_step_mps


def _cell_limit(config: ControllerConfig, speed_mps: float) -> float:
    """The angle limit the controller steers with at the top of this speed's cell,
    its speed fresh (``Controller._limit_at``: the rate-feasible one, VEH_SPEED's next frame ahead)."""
    mpc = config.mpc
    ahead = speed_ahead_mps(mpc, _speed_entry(config.dbc))
    return max(mpc.feasible_limit_at(config.vehicle, _cell_top(config, speed_mps), ahead), mpc.du_max_rad)


@lru_cache(maxsize=8)
def _speed_entry(dbc):
    return CanMatrix(dbc)["VEH_SPEED"]


def _tightest_bend(config: ControllerConfig, speed_mps: float) -> float:
    u_max = _cell_limit(config, speed_mps)
    by_steer = BEND_STEER_SHARE * u_max / config.vehicle.road_angle(speed_mps, 1.0)
    return min(tightest_curvature(speed_mps), by_steer)


def _limits(config: ControllerConfig, speed_mps: float) -> SteerLimits:
    mpc = config.mpc
    u_max = _cell_limit(config, speed_mps)
    return SteerLimits(u_max, mpc.rate_max_rps, min(abs(mpc.y_min[0]), abs(mpc.y_max[0])))


def _lane_change(base: Experiment, config: ControllerConfig, mpc_config: MpcConfig) -> Corner:
    quickest = ENVELOPE.lane_change_s[0]
    limits = _limits(config, base.vx_mps)
    shaped = shape(ENVELOPE.lane_change_m, quickest, 0.0, base.vx_mps, 0.0, config.vehicle, limits)
    if shaped.refused:
        return Corner("lane_change", math.inf, math.inf, 0.0, "refused: the limits cannot follow it")
    start = 1.0
    profile = LateralProfile((Manoeuvre(start, shaped.duration_s, 0.0, shaped.offset_m),))
    run = replace(base, profile=profile, duration_s=start + shaped.duration_s + SETTLE_S)
    note = f"{shaped.offset_m:.2f} m in {shaped.duration_s:.1f} s" if shaped.limited else ""
    return _run("lane_change", run, mpc_config, note)


def _run(name: str, experiment: Experiment, mpc_config: MpcConfig, note: str = "") -> Corner:
    traj = simulate(experiment, mpc_config)
    err = traj.ref[:, 0] - traj.y[:, 0]
    if not np.isfinite(err).all():
        return Corner(name, math.inf, math.inf, float(np.nanmax(np.abs(traj.u))), note)
    return Corner(name, float(np.abs(err).max()), float(err[-1]), float(np.abs(traj.u).max()), note)


def format_table(results: list[SpeedCheck]) -> str:
    """One line per speed: the margins, PASS or FAIL, and why."""
    head = (
        f"{'speed':>6} {'rho':>9} {'dead':>5}   {'offset max/end m':>17}   {'bend max/end m':>15}   "
        f"{'lane change max/end m':>22}  verdict"
    )
    lines = [head]
    for r in results:
        cells = [f"{c.max_error_m:7.3f} /{abs(c.final_error_m):6.3f}" for c in r.corners]
        lane = r.corners[2].note
        lines.append(
            f"{r.speed_mps:6.1f} {r.rho:9.6f} {r.dead_steps:5d}   {cells[0]:>17}   {cells[1]:>15}   {cells[2]:>22}  "
            + ("PASS" if r.ok else "FAIL: " + r.failure())
            + (f"  ({lane})" if lane and r.ok else "")
        )
    failed = [r for r in results if not r.ok]
    lines.append(
        f"{len(results) - len(failed)} of {len(results)} speeds pass"
        + (f"; fails at {', '.join(f'{r.speed_mps:g}' for r in failed)} m/s" if failed else "")
        + "  (rho: spectral radius of the unconstrained loop; dead: actuator dead time it tolerates, periods)"
    )
    return "\n".join(lines)


class CheckFailed(Exception):
    """The start-up check refused a configuration: the message names the speed and the case."""


def startup_check(config: ControllerConfig) -> list[SpeedCheck]:
    """The check ``hil run`` makes before it steers; raises :class:`CheckFailed`
    naming the first speed and run that fail, unless the configuration allows it."""
    results = check(config, startup_speeds(config))
    failed = [r for r in results if not r.ok]
    if failed:
        first = failed[0]
        raise CheckFailed(f"at {first.speed_mps:g} m/s {first.failure()}")
    return results
