"""``hil identify``: the car's camera and actuator latencies, its yaw gain,
understeer and steering offset, from a recorded CAN log of a drive
(hil/tools/identify.py says how). Exit status: 0 with both latencies
identified, 2 when the drive cannot give them (the error says what it must
contain) or on a bad file."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hil.config.settings import ControllerConfig, load_config


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "identify",
        help="latencies, yaw gain and steering offset of the car from a CAN log of a drive",
        description=__doc__.splitlines()[0] + " " + " ".join(__doc__.split("\n\n")[0].split("\n")[1:]),
    )
    p.add_argument("log", type=Path, metavar="LOG", help="the CAN log (.log, .asc or .blf) of a drive, steered")
    p.add_argument("--dbc", type=Path, help="the CAN matrix of the log (default: the configuration's)")
    p.add_argument(
        "--config",
        type=Path,
        metavar="FILE",
        help="the configuration the drive was steered with: its vehicle is what the yaw gain is measured "
        "against (default: the defaults)",
    )
    p.add_argument("--json", type=Path, metavar="PATH", help="write every figure, with its interval, as JSON")
    p.add_argument("--out", type=Path, metavar="TOML", help="write an [estimator]/[vehicle] snippet for the config")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.errors import UserError
    from hil.paths import check_writable
    from hil.tools.identify import format_report, identify, read_drive, toml_snippet
    from hil.wire.matrix import CanMatrix

    config = load_config(args.config) if args.config is not None else ControllerConfig()
    for path, what in ((args.json, "--json"), (args.out, "--out")):
        if path is not None:
            check_writable(path, what)
    dbc = args.dbc if args.dbc is not None else config.dbc
    if not dbc.is_file():
        raise UserError(f"{dbc}: no such file (--dbc)")
    dt_s = config.timing.period_ms / 1e3
    drive = read_drive(args.log, CanMatrix(dbc))
    result = identify(drive, config.vehicle, dt_s)
    print(format_report(result, dt_s))
    if args.json is not None:
        args.json.write_text(json.dumps(result.as_dict(), indent=2) + "\n")
        print(f"wrote {args.json}")
    if result.camera is None or result.actuator_latency_steps is None:
        raise UserError(
            "the drive cannot give the latencies: "
            + "; ".join(result.problems)
            + ". Record a drive with the controller steering for at least a minute: lane changes (3.5 m in 3-5 s) "
            "and bends, at a steady speed between 10 and 30 m/s"
        )
    if args.out is not None:
        args.out.write_text(toml_snippet(result, config.vehicle))
        print(f"wrote {args.out}")
    return 0
