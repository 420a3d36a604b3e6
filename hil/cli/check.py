"""``hil check``: the stability of a configuration over the operating envelope,
at every speed of its schedule (hil/tools/check.py says how it is judged);
with ``--robust``, also on every car of the uncertainty set, which the
configuration was not told about (hil/tools/robust.py)."""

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
    p.add_argument(
        "--robust",
        action="store_true",
        help="also check the loop on every car of the uncertainty set (other tyres, mass, latencies, bias, "
        "offset; hil/control/envelope.py), the controller as configured; fails like a speed that fails",
    )
    p.add_argument(
        "--samples",
        type=_samples,
        default=None,
        metavar="N",
        help="with --robust: cars sampled inside the set beside its corners (default 64)",
    )
    p.set_defaults(func=run)


def _samples(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
    if not 0 <= n <= 10_000:
        raise argparse.ArgumentTypeError(f"must be in 0..10000, got {n}")
    return n


def run(args: argparse.Namespace) -> int:
    from hil.errors import UserError
    from hil.paths import check_writable
    from hil.tools import robust
    from hil.tools.check import check, format_table, schedule_speeds

    if args.samples is not None and not args.robust:
        raise UserError("--samples needs --robust")
    config = load_config(args.config) if args.config is not None else ControllerConfig()
    if args.json is not None:
        check_writable(args.json, "--json")
    results = check(config)
    print(format_table(results))
    ok = all(r.ok for r in results)
    doc: dict | list = [r.as_dict() for r in results]
    if args.robust:
        n = robust.INTERIOR_SAMPLES if args.samples is None else args.samples
        robust_results = robust.check(config, schedule_speeds(config), robust.cars(n))
        print()
        print(robust.format_table(robust_results))
        ok = ok and all(r.ok for r in robust_results)
        doc = {"nominal": doc, "robust": [r.as_dict() for r in robust_results]}
    if args.json is not None:
        args.json.write_text(json.dumps(doc, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0 if ok else 1
