"""Figures of the paper's experiment (Figs. 4-6), written as PNG. Needs matplotlib
(``pip install 'hil[plot]'``); imported only when figures are asked for."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hil.control.mpc import MpcConfig
from hil.errors import UserError
from hil.tools.closed_loop import Experiment, Trajectory


def _pyplot():
    try:
        import matplotlib
    except ImportError as err:
        raise UserError("figures need matplotlib: pip install 'hil[plot]'") from err
    matplotlib.use("Agg")  # files only, never a window
    import matplotlib.pyplot as plt

    return plt


def plot_paper(experiment: Experiment, runs: dict[str, tuple[MpcConfig, Trajectory]], out_dir: Path) -> list[Path]:
    """Write ``fig4_reference.png``, ``fig5_states.png`` and ``fig6_steer.png``; return their paths."""
    plt = _pyplot()
    out_dir = Path(out_dir)
    t = np.arange(int(round(experiment.duration_s / experiment.dt_s))) * experiment.dt_s
    y_d, dy_d, _ = experiment.profile.lateral(t)
    paths = []

    fig, ax = plt.subplots(2, 1, sharex=True, figsize=(8, 5))
    ax[0].plot(t, y_d)
    ax[0].set_ylabel("$e_y^d$ [m]")
    ax[1].plot(t, np.degrees(dy_d / experiment.vx_mps))
    ax[1].set_ylabel(r"$e_\psi^d$ [deg]")
    ax[1].set_xlabel("time [s]")
    fig.suptitle("Reference of the double lane change (cf. Fig. 4)")
    paths.append(_save(fig, out_dir / "fig4_reference.png"))

    fig, ax = plt.subplots(4, 1, sharex=True, figsize=(8, 10))
    any_traj = next(iter(runs.values()))[1]
    ax[0].plot(t, any_traj.ref[:, 0], "k--", lw=1, label="reference")
    ax[2].plot(t, np.degrees(any_traj.ref[:, 1]), "k--", lw=1)
    ax[3].plot(t, np.degrees(any_traj.ref[:, 2]), "k--", lw=1)
    for name, (config, traj) in runs.items():
        style = _style(config)
        ax[0].plot(traj.t, traj.x[:, 0], label=f"case {name}", **style)
        ax[1].plot(traj.t, traj.x[:, 1], **style)
        ax[2].plot(traj.t, np.degrees(traj.x[:, 2]), **style)
        ax[3].plot(traj.t, np.degrees(traj.x[:, 3]), **style)
    for a, label in zip(ax, ["$e_{yL}$ [m]", "$de_y/dt$ [m/s]", r"$e_\psi$ [deg]", r"$\dot\psi$ [deg/s]"]):
        a.set_ylabel(label)
        a.grid(alpha=0.3)
    ax[0].legend(loc="best", fontsize=8)
    ax[3].set_xlabel("time [s]")
    fig.suptitle("States for the horizons of Table 1 (cf. Fig. 5)")
    paths.append(_save(fig, out_dir / "fig5_states.png"))

    fig, ax = plt.subplots(2, 1, sharex=True, figsize=(8, 6))
    for name, (config, traj) in runs.items():
        style = _style(config)
        ax[0].plot(traj.t, np.degrees(traj.u), label=f"case {name}", **style)
        ax[1].plot(traj.t, np.degrees(traj.du), **style)
    config = next(iter(runs.values()))[0]
    for sign in (-1, 1):
        ax[0].axhline(sign * np.degrees(config.u_max_rad), color="k", ls=":", lw=1)
        ax[1].axhline(sign * np.degrees(config.du_max_rad), color="k", ls=":", lw=1)
    ax[0].set_ylabel(r"$\delta$ [deg]")
    ax[1].set_ylabel(r"$\Delta\delta$ [deg/$T_c$]")
    ax[1].set_xlabel("time [s]")
    ax[0].legend(loc="best", fontsize=8)
    for a in ax:
        a.grid(alpha=0.3)
    fig.suptitle("Steer angle and steer rate (cf. Fig. 6)")
    paths.append(_save(fig, out_dir / "fig6_steer.png"))
    return paths


def _style(config: MpcConfig) -> dict:
    # The terminal-constraint variant switches between two QPs and chatters;
    # drawn thin and dashed it does not hide the cases of Table 1 beneath it.
    return {"lw": 0.8, "ls": "--"} if config.terminal else {"lw": 1.3}


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    fig.clf()
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def plot_run(series_csv: Path, out_dir: Path) -> list[Path]:
    """``demo_lateral.png`` from a plant time series: e_yL against its reference,
    and the steer request against the road-wheel angle."""
    plt = _pyplot()
    data = np.genfromtxt(series_csv, delimiter=",", names=True)
    fig, ax = plt.subplots(3, 1, sharex=True, figsize=(8, 8))
    ax[0].plot(data["t_s"], data["e_yL_ref_m"], "k--", lw=1, label="reference")
    ax[0].plot(data["t_s"], data["e_yL_m"], label="plant")
    ax[0].set_ylabel("$e_{yL}$ [m]")
    ax[0].legend(loc="best", fontsize=8)
    ax[1].plot(data["t_s"], (data["e_yL_ref_m"] - data["e_yL_m"]) * 1e3)
    ax[1].set_ylabel("error [mm]")
    ax[2].plot(data["t_s"], np.degrees(data["steer_request_rad"]), label="request (EPS_CMD)")
    ax[2].plot(data["t_s"], np.degrees(data["steer_rad"]), lw=0.8, label="road wheel")
    ax[2].set_ylabel(r"$\delta$ [deg]")
    ax[2].set_xlabel("time [s]")
    ax[2].legend(loc="best", fontsize=8)
    for a in ax:
        a.grid(alpha=0.3)
    fig.suptitle("Plant and controller over CAN")
    return [_save(fig, Path(out_dir) / "demo_lateral.png")]
