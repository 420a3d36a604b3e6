"""``hil paper``: the paper's experiment (Table 1, Figs. 4-6) in closed loop on the linear model."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from hil.control.presets import PAPER_CASES
from hil.paths import check_writable, make_output_dir
from hil.tools.closed_loop import PAPER_EXPERIMENT, Experiment, case_summary, simulate


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "paper",
        help="reproduce the paper's experiment (cases A, B, C and A with the terminal constraint)",
        description=(
            "Simulate the paper's cases in closed loop on the linear lateral model over its 30 s "
            "double lane change and print a table like Table 1 with the results."
        ),
    )
    p.add_argument(
        "--case",
        action="append",
        choices=list(PAPER_CASES),
        help="run only this case (repeatable; default: all)",
    )
    p.add_argument("--json", type=Path, metavar="PATH", help="write the results as JSON to PATH")
    p.add_argument("--out", type=Path, metavar="DIR", help="write the figures (PNG) into DIR")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    names = args.case or list(PAPER_CASES)
    # In the order they are made: --json may lie inside the --out directory.
    if args.out is not None:
        make_output_dir(args.out, "--out")
    if args.json is not None:
        check_writable(args.json, "--json")

    experiment = PAPER_EXPERIMENT
    trajectories, summaries = {}, {}
    for name in names:
        config = PAPER_CASES[name]
        trajectories[name] = simulate(experiment, config, clock_ns=time.perf_counter_ns)
        summaries[name] = case_summary(config, trajectories[name])

    print(format_table(experiment, summaries))
    if args.json is not None:
        document = {"experiment": describe(experiment), "cases": summaries}
        args.json.write_text(json.dumps(document, indent=2) + "\n")
        print(f"wrote {args.json}")
    if args.out is not None:
        from hil.tools.plots import plot_paper  # matplotlib only when figures are asked for

        for path in plot_paper(experiment, {n: (PAPER_CASES[n], t) for n, t in trajectories.items()}, args.out):
            print(f"wrote {path}")
    return 0


def describe(experiment: Experiment) -> dict:
    return {
        "vx_mps": experiment.vx_mps,
        "lookahead_m": experiment.lookahead_m,
        "tc_s": experiment.dt_s,
        "duration_s": experiment.duration_s,
        "plant": "linear lateral error model (eq. 1), ZOH at Tc, full state measured",
        "reference": [
            {"t_start_s": m.t_start_s, "duration_s": m.duration_s, "from_m": m.start_m, "to_m": m.end_m}
            for m in experiment.profile.manoeuvres
        ],
    }


def format_table(experiment: Experiment, summaries: dict[str, dict]) -> str:
    header = (
        f"{'case':<11}{'NP1':>4}{'NP2':>4}{'NP':>4}{'Nn':>4}  {'method':<16}{'horizon':>8}"
        f"{'rms e_yL':>10}{'max e_yL':>10}{'rms e_psi':>11}{'max |u|':>9}"
        f"{'solve p50/p99':>15}{'fails':>6}  saturated"
    )
    units = (
        f"{'':<11}{'':>4}{'':>4}{'':>4}{'':>4}  {'':<16}{'s':>8}{'mm':>10}{'mm':>10}{'mrad':>11}"
        f"{'mrad':>9}{'us':>15}{'':>6}  s"
    )
    lines = [
        f"Paper experiment: Vx = {experiment.vx_mps:g} m/s, L = {experiment.lookahead_m:g} m, "
        f"Tc = {experiment.dt_s * 1e3:g} ms, {experiment.duration_s:g} s double lane change, linear plant",
        header,
        units,
    ]
    for name, s in summaries.items():
        method = "single horizon" if s["np2"] == 0 else "dual horizon"
        if s["terminal"]:
            method += " +T"
        sat = ", ".join(f"{a:.2f}-{b:.2f}" for a, b in s["steer_saturated_s"]) or "-"
        solve = s["solve_us"]
        solve_txt = f"{solve['p50']:.0f}/{solve['p99']:.0f}" if solve else "-"
        lines.append(
            f"{name:<11}{s['np1']:>4}{s['np2']:>4}{s['n_vars']:>4}{s['nn']:>4}  {method:<16}"
            f"{s['horizon_s']:>8.2f}{s['rms_eyL_error_m'] * 1e3:>10.1f}{s['max_eyL_error_m'] * 1e3:>10.1f}"
            f"{s['rms_epsi_error_rad'] * 1e3:>11.3f}{s['max_abs_steer_rad'] * 1e3:>9.3f}"
            f"{solve_txt:>15}{s['qp_failures']:>6}  {sat}"
        )
        if s.get("terminal_infeasible"):
            lines.append(
                f"{'':<11}terminal constraint infeasible on {s['terminal_infeasible']} of "
                f"{sum(s['qp_status_counts'].values())} ticks: solved without it there"
            )
    return "\n".join(lines)
