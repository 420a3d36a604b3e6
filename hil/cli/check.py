"""``hil check``: the stability of a configuration over the operating envelope,
at every speed of its schedule (hil/tools/check.py says how it is judged)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hil.config.settings import ControllerConfig, load_config


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "check",
        help="is a configuration stable over the operating envelope? (exit 0 all pass, 1 a speed fails)",
        description=__doc__.splitlines()[0] + " Exit status: 0 when every speed passes, 1 when one fails, 2 on a "
        "bad file.",
    )
    p.add_argument("--config", type=Path, metavar="FILE", help="the controller configuration (default: the defaults)")
    p.add_argument("--json", type=Path, metavar="PATH", help="write the table as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.paths import check_writable
    from hil.tools.check import check, format_table

    config = load_config(args.config) if args.config is not None else ControllerConfig()
    if args.json is not None:
        check_writable(args.json, "--json")
    results = check(config)
    print(format_table(results))
    if args.json is not None:
        args.json.write_text(json.dumps([r.as_dict() for r in results], indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0 if all(r.ok for r in results) else 1
