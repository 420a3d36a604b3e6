"""``hil bench``: the whole control cycle, timed stage by stage."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from hil.errors import UserError
from hil.paths import check_writable
from hil.tools.bench import MAX_CYCLES, MIN_CYCLES, PERCENTILES, STAGES, print_progress, run_bench


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bench",
        help="time the complete control cycle (decode to encode) and each stage",
        description=(
            "Run the controller's complete cycle on a frame stream from the plant models (lane changes "
            "back and forth, in closed loop) or from a recorded CAN log, and report percentiles of the "
            "cycle and of each stage, PIQP alone on the same QPs, CPU time per cycle and peak memory."
        ),
    )
    p.add_argument(
        "-n",
        "--cycles",
        type=cycle_count,
        default=100_000,
        help=f"cycles to time, {MIN_CYCLES} to {MAX_CYCLES}; 1e5 and 100_000 are read too (default 100000)",
    )
    p.add_argument("--plant", choices=("linear", "nonlinear"), default="linear", help="plant model of the stream")
    p.add_argument(
        "--log", type=Path, metavar="PATH", help="replay the frames of a CAN log (.log/.asc/.blf) instead, open loop"
    )
    p.add_argument("--json", type=Path, metavar="PATH", help="write the figures as JSON")
    p.set_defaults(func=run)


def cycle_count(text: str) -> int:
    """``--cycles`` as a user types it: ``100000``, ``100_000`` or ``1e5``
    (a float is taken when it is a whole number)."""
    try:
        return int(text)
    except ValueError:
        pass
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of cycles: {text!r}") from None
    if not (math.isfinite(value) and value == int(value)):
        raise argparse.ArgumentTypeError(f"not a whole number of cycles: {text!r}")
    return int(value)


def run(args: argparse.Namespace) -> int:
    if not MIN_CYCLES <= args.cycles <= MAX_CYCLES:
        raise UserError(
            f"--cycles must be between {MIN_CYCLES} and {MAX_CYCLES} (the plant's stream is at most a "
            f"2-hour scenario, and every cycle keeps its timings in memory), got {args.cycles}"
        )
    if args.json is not None:
        check_writable(args.json, "--json")
    if args.log is not None and not args.log.is_file():
        what = "not a file" if args.log.exists() else "no such file"
        raise UserError(f"cannot read the CAN log {args.log} (--log): {what}")
    result = run_bench(args.cycles, model=args.plant, progress=print_progress, log=args.log)
    summary = result.summary()
    print(format_summary(summary))
    if args.json is not None:
        args.json.write_text(json.dumps(summary, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


def format_summary(s: dict) -> str:
    keys = [f"p{p:g}".replace(".", "_") for p in PERCENTILES] + ["max"]
    head = f"{'us':<22}" + "".join(f"{k.replace('_', '.'):>10}" for k in keys)
    rows = [f"{s['cycles']} cycles", head]

    def row(name, d):
        rows.append(f"{name:<22}" + "".join(f"{d[k]:>10.1f}" for k in keys))

    row("cycle", s["cycle_us"])
    row("camera to command", s["camera_to_command_us"])
    for stage in STAGES:
        if stage in s["stages_us"]:
            row(f"  {stage}", s["stages_us"][stage])
    row("PIQP alone", s["piqp_alone_us"])
    row("PIQP run_time", s["piqp_own_run_time_us"])
    t = s["targets"]
    rows += [
        f"overhead beyond PIQP at the median: {s['overhead_p50_us']:.1f} us for the cycle "
        f"(cycle/PIQP {s['cycle_over_piqp_p50']:.2f}), "
        f"{s['camera_to_command_overhead_p50_us']:.1f} us from camera to command",
        f"iterations p50 {s['iterations']['p50']:.0f}, max {s['iterations']['max']}; "
        f"CPU {s['cpu_us_per_cycle']:.1f} us per cycle (with the stream's source); "
        f"peak RSS {s['peak_rss_mib']:.0f} MiB "
        f"(+{s['rss_growth_during_run_mib']:.1f} MiB during the run)",
        f"deadline misses (EPS_CMD later than {s['deadline_ms']:g} ms after the camera frame): "
        f"{s['deadline_misses']}; cycles over 10 ms: {s['cycles_over_10ms']}",
        "targets: " + ", ".join(f"{name} {'met' if ok else 'MISSED'}" for name, ok in t.items()),
    ]
    return "\n".join(rows)
