"""Measure PIQP settings on the QPs of a real run: speed, iterations and accuracy.

The ticks come from a closed-loop run of the paper's case; every setting
re-solves exactly those QPs, and accuracy is the largest difference of the
first increment from a reference solve with very tight tolerances.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace

import numpy as np

from hil.control.mpc import MpcConfig
from hil.control.qp import DenseQp, SolverSettings
from hil.tools.closed_loop import Experiment, build_mpc, simulate

REFERENCE_SETTINGS = SolverSettings(eps_abs=1e-11, eps_rel=1e-12, max_iter=200, preconditioner_iter=10)


@dataclass(frozen=True)
class Tick:
    x: np.ndarray
    u_prev: float
    preview: np.ndarray


@dataclass(frozen=True)
class SettingResult:
    label: str
    solve_us_p50: float
    solve_us_p99: float
    iterations_p50: float
    iterations_max: int
    failures: int
    max_du0_error_rad: float


def record_ticks(experiment: Experiment, config: MpcConfig) -> list[Tick]:
    traj = simulate(experiment, config)
    offsets = config.horizon.output_offsets * experiment.dt_s
    u_prev = np.concatenate([[0.0], traj.u[:-1]])
    return [
        Tick(
            traj.x[k],
            float(u_prev[k]),
            experiment.profile.outputs(t + offsets, experiment.vx_mps, experiment.lookahead_m),
        )
        for k, t in enumerate(traj.t)
    ]


def reference_du0(experiment: Experiment, config: MpcConfig, ticks: list[Tick]) -> np.ndarray:
    mpc, _ = build_mpc(experiment, replace(config, solver=REFERENCE_SETTINGS))
    return np.array([mpc.solve(t.x, t.u_prev, t.preview).du[0] for t in ticks])


def measure_scaled(
    experiment: Experiment, config: MpcConfig, settings: SolverSettings, ticks: list[Tick], du0_ref: np.ndarray
) -> SettingResult:
    mpc, _ = build_mpc(experiment, replace(config, solver=settings))
    times, iters, du0 = [], [], []
    failures = 0
    for t in ticks:
        sol = mpc.solve(t.x, t.u_prev, t.preview)
        if not sol.ok:
            failures += 1
            du0.append(np.nan)
            continue
        times.append(sol.solve_time_s)
        iters.append(sol.iterations)
        du0.append(sol.du[0])
    label = (
        f"scaled   eps_abs={settings.eps_abs:g} eps_rel={settings.eps_rel:g} "
        f"precond={settings.preconditioner_iter} max_iter={settings.max_iter}"
    )
    return _result(label, times, iters, failures, np.array(du0), du0_ref)


def measure_unscaled(
    experiment: Experiment, config: MpcConfig, ticks: list[Tick], du0_ref: np.ndarray, preconditioner_iter: int
) -> SettingResult:
    """The same QPs in physical units (rad, cost as in eq. 12), PIQP at its default
    tolerances, with its own (Ruiz) preconditioner on or off."""
    mpc, _ = build_mpc(experiment, config)
    qp = mpc.qp
    params = [np.concatenate([t.x, [t.u_prev, 0.0], np.ravel(t.preview)]) for t in ticks]
    H, _, G, _, _, du_max = qp.physical(params[0])
    box = np.full(qp.n_vars, du_max)
    # SolverSettings' tolerances are PIQP's defaults.
    solver = DenseQp(H, G, -box, box, None, SolverSettings(preconditioner_iter=preconditioner_iter))
    times, iters, du0 = [], [], []
    failures = 0
    for p in params:
        _, f, _, h_l, h_u, _ = qp.physical(p)
        res = solver.solve(f, h_l, h_u)
        if not res.ok:
            failures += 1
            du0.append(np.nan)
            continue
        times.append(res.run_time_s)
        iters.append(res.iterations)
        du0.append(res.z[0])
    label = f"unscaled eps_abs=1e-08 eps_rel=1e-09 precond={preconditioner_iter} (PIQP defaults, rad)"
    return _result(label, times, iters, failures, np.array(du0), du0_ref)


def _result(label, times, iters, failures, du0, du0_ref) -> SettingResult:
    ok = ~np.isnan(du0)
    times_us = np.array(times) * 1e6
    return SettingResult(
        label=label,
        solve_us_p50=float(np.median(times_us)) if len(times) else float("nan"),
        solve_us_p99=float(np.percentile(times_us, 99)) if len(times) else float("nan"),
        iterations_p50=float(np.median(iters)) if iters else float("nan"),
        iterations_max=int(max(iters)) if iters else 0,
        failures=failures,
        max_du0_error_rad=float(np.abs(du0[ok] - du0_ref[ok]).max()) if ok.any() else float("nan"),
    )


def default_grid() -> Iterable[SolverSettings]:
    for eps in (1e-4, 1e-6, 1e-8):
        for precond in (0, 10):
            yield SolverSettings(eps_abs=eps, eps_rel=eps / 10, preconditioner_iter=precond)


def sweep(
    experiment: Experiment,
    config: MpcConfig,
    grid: Iterable[SolverSettings],
    progress: Callable[[str], None] = lambda _msg: None,
) -> list[SettingResult]:
    ticks = record_ticks(experiment, config)
    du0_ref = reference_du0(experiment, config, ticks)
    results = []
    for precond in (10, 0):
        results.append(measure_unscaled(experiment, config, ticks, du0_ref, precond))
        progress(results[-1].label)
    for settings in grid:
        results.append(measure_scaled(experiment, config, settings, ticks, du0_ref))
        progress(results[-1].label)
    return results
