"""Closed-loop simulation of one MPC on the linear model, and the figures of merit
`hil paper` reports. Bus-free; the clock, if any, is passed in."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hil.control.limits import limit_steer
from hil.control.model import DiscreteModel, discretise, lateral_error_model
from hil.control.mpc import Mpc, MpcConfig, Receding, condense
from hil.control.prediction import lift
from hil.control.presets import PAPER_LOOKAHEAD_M, PAPER_TC_S, PAPER_VX_MPS
from hil.control.qp import QpStatus
from hil.control.reference import PAPER_DURATION_S, PAPER_LANE_CHANGE, LateralProfile
from hil.control.vehicle import SEDAN, VehicleParams
from hil.errors import check_interrupted


@dataclass(frozen=True)
class Experiment:
    vehicle: VehicleParams = SEDAN
    vx_mps: float = PAPER_VX_MPS
    lookahead_m: float = PAPER_LOOKAHEAD_M
    dt_s: float = PAPER_TC_S
    duration_s: float = PAPER_DURATION_S
    profile: LateralProfile = PAPER_LANE_CHANGE
    curvature_1pm: float = 0.0  #: of the road, from the start: psi_dot_d = Vx kappa
    x0: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  #: the state at t = 0


PAPER_EXPERIMENT = Experiment()


SATURATION_TOL_RAD = 1e-6  # |u| this close to its bound counts as saturated


@dataclass(frozen=True)
class Trajectory:
    """Time series of one closed-loop run, sample ``k`` at ``t[k] = k Tc``."""

    t: np.ndarray  #: (K,) s
    x: np.ndarray  #: (K, 4) state at t
    y: np.ndarray  #: (K, 3) outputs at t
    ref: np.ndarray  #: (K, 3) output reference at t
    u: np.ndarray  #: (K,) steer applied over [t, t + Tc)
    status: tuple[QpStatus, ...]  #: status of the configured QP per tick
    relaxed: np.ndarray  #: (K,) bool, the plan came from the QP without the terminal constraint
    iterations: np.ndarray  #: (K,)
    solve_s: np.ndarray  #: (K,) PIQP's own time per tick
    cycle_s: np.ndarray | None  #: (K,) wall time of the whole `Mpc.solve` call, if a clock was given

    @property
    def du(self) -> np.ndarray:
        return np.diff(self.u, prepend=0.0)


def build_mpc(experiment: Experiment, config: MpcConfig) -> tuple[Mpc, DiscreteModel]:
    """The controller for ``config`` and the fine-step model it was built on."""
    continuous = lateral_error_model(experiment.vehicle, experiment.vx_mps, experiment.lookahead_m)
    fine = discretise(continuous, config.dt_s)
    return Mpc(condense(lift(fine, config.horizon), config)), fine


def simulate(
    experiment: Experiment,
    config: MpcConfig,
    clock_ns: Callable[[], int] | None = None,
) -> Trajectory:
    """Run ``config`` in closed loop on the linear model it was designed for,
    with the full state measured and the reference previewed over the horizon.

    A tick whose QP does not solve applies the previous plan, shifted; the
    steer limits are enforced on every tick either way.
    """
    if abs(config.dt_s - experiment.dt_s) > 1e-12:
        raise ValueError("the MPC sample time must equal the experiment's")
    config = config.at_speed(experiment.vehicle, experiment.vx_mps)
    mpc, plant = build_mpc(experiment, config)
    horizon = config.horizon
    n_steps = int(round(experiment.duration_s / experiment.dt_s))
    t = np.arange(n_steps) * experiment.dt_s
    preview_offsets = horizon.output_offsets * experiment.dt_s
    ref_now = experiment.profile.outputs(t, experiment.vx_mps, experiment.lookahead_m)

    xs = np.zeros((n_steps, 4))
    us = np.zeros(n_steps)
    iters = np.zeros(n_steps, dtype=int)
    solve_s = np.zeros(n_steps)
    cycle_s = np.zeros(n_steps) if clock_ns is not None else None
    status: list[QpStatus] = []
    relaxed = np.zeros(n_steps, dtype=bool)
    x = np.array(experiment.x0, dtype=float)
    u_prev = 0.0
    psi_dot_d = experiment.vx_mps * experiment.curvature_1pm
    policy = Receding(horizon)  # the controller's own
    for k in range(n_steps):
        preview = experiment.profile.outputs(t[k] + preview_offsets, experiment.vx_mps, experiment.lookahead_m)
        t0 = clock_ns() if clock_ns is not None else 0
        sol = mpc.solve(x, u_prev, preview, psi_dot_d)
        if cycle_s is not None:
            cycle_s[k] = (clock_ns() - t0) * 1e-9
        u = limit_steer(policy.input(sol, u_prev), u_prev, config.u_max_rad, config.du_max_rad)
        xs[k], us[k] = x, u
        status.append(sol.status)
        relaxed[k] = sol.relaxed
        iters[k], solve_s[k] = sol.iterations, sol.solve_time_s
        x = plant.step(x, u, psi_dot_d)
        u_prev = u
        check_interrupted()  # hil paper, check and tune run thousands of these
    return Trajectory(
        t=t,
        x=xs,
        y=xs[:, [0, 2, 3]],
        ref=ref_now,
        u=us,
        status=tuple(status),
        relaxed=relaxed,
        iterations=iters,
        solve_s=solve_s,
        cycle_s=cycle_s,
    )


def saturated_intervals(
    t: np.ndarray, u: np.ndarray, u_max: float, tol: float = SATURATION_TOL_RAD
) -> list[list[float]]:
    """``[[t_start, t_end], ...]`` of the runs of samples with ``|u|`` within ``tol`` of ``u_max``."""
    sat = np.abs(u) >= u_max - tol
    edges = np.diff(sat.astype(int), prepend=0, append=0)
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1) - 1
    return [[float(t[a]), float(t[b])] for a, b in zip(starts, ends)]


def _percentiles_us(seconds: np.ndarray) -> dict[str, float]:
    us = seconds * 1e6
    return {
        "p50": round(float(np.percentile(us, 50)), 1),
        "p99": round(float(np.percentile(us, 99)), 1),
        "max": round(float(us.max()), 1),
    }


def case_summary(config: MpcConfig, traj: Trajectory) -> dict:
    """The figures of merit of one case, as `hil paper --json` writes them."""
    err = traj.ref - traj.y
    h = config.horizon
    solved = np.array([s is QpStatus.SOLVED for s in traj.status])
    planned = solved | traj.relaxed
    summary = {
        "np1": h.np1,
        "np2": h.np2,
        "nn": h.nn,
        "n_vars": h.n_points,
        "n_constraints": config.n_constraints,
        "terminal": config.terminal,
        "horizon_s": round(config.horizon_s, 6),
        "rms_eyL_error_m": float(np.sqrt(np.mean(err[:, 0] ** 2))),
        "max_eyL_error_m": float(np.abs(err[:, 0]).max()),
        "rms_epsi_error_rad": float(np.sqrt(np.mean(err[:, 1] ** 2))),
        "max_abs_steer_rad": float(np.abs(traj.u).max()),
        "rms_steer_increment_rad": float(np.sqrt(np.mean(traj.du**2))),
        "steer_saturated_s": saturated_intervals(traj.t, traj.u, config.u_max_rad),
        "solve_us": _percentiles_us(traj.solve_s[solved]) if solved.any() else None,
        "iterations": {"p50": float(np.median(traj.iterations)), "max": int(traj.iterations.max())},
        "qp_failures": int((~planned).sum()),
        "terminal_infeasible": int(traj.relaxed.sum()) if config.terminal else None,
        "qp_status_counts": _count_status(traj.status),
    }
    if traj.cycle_s is not None and solved.any():
        summary["cycle_us"] = _percentiles_us(traj.cycle_s[solved])
        summary["cycle_over_solve_p50"] = round(
            float(np.median(traj.cycle_s[solved]) / np.median(traj.solve_s[solved])), 3
        )
    return summary


def _count_status(status: tuple[QpStatus, ...]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for s in status:
        counts[s.value] = counts.get(s.value, 0) + 1
    return counts
