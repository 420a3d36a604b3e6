"""``hil tune-solver``: PIQP settings measured on the QPs of the paper's run."""

from __future__ import annotations

import argparse

from hil.control.presets import PAPER_CASES
from hil.tools.closed_loop import PAPER_EXPERIMENT
from hil.tools.solver_tuning import default_grid, sweep


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "tune-solver",
        help="measure PIQP settings (speed, iterations, accuracy) on the QPs of a closed-loop run",
        description=(
            "Record the 3000 QPs of a closed-loop run of a paper case, re-solve them with a grid of "
            "PIQP settings and, for comparison, unscaled in physical units, and report solve time, "
            "iterations, failures and the largest error of the applied increment against a very "
            "tight reference solve."
        ),
    )
    p.add_argument("--case", choices=list(PAPER_CASES), default="A", help="paper case (default: A)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    results = sweep(PAPER_EXPERIMENT, PAPER_CASES[args.case], default_grid())
    header = f"{'setting':<66}{'p50 us':>8}{'p99 us':>8}{'iter p50':>9}{'max':>5}{'fails':>6}  max|du0 err| rad"
    print(f"case {args.case}: {header}")
    for r in results:
        print(
            f"{'':8}{r.label:<66}{r.solve_us_p50:>8.1f}{r.solve_us_p99:>8.1f}{r.iterations_p50:>9.0f}"
            f"{r.iterations_max:>5}{r.failures:>6}  {r.max_du0_error_rad:.1e}"
        )
    return 0
