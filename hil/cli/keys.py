"""``hil keys``: the key file and the freshness files of authenticated frames
(``dbc/hil_secoc.dbc``; README, "Authenticated frames")."""

from __future__ import annotations

import argparse
import os
from pathlib import Path


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "keys",
        help="make the SecOC key file and freshness files",
        description=(
            "new: fresh random 128-bit keys for every authenticated message, and for each --freshness "
            "file its counters at 0 under them. freshness: a first freshness file for keys made elsewhere "
            "(a node set up from a copied key file). Neither overwrites anything."
        ),
    )
    what = p.add_subparsers(dest="keys_command", metavar="ACTION", required=True)
    new = what.add_parser("new", help="new keys, and new freshness files for them")
    new.add_argument("key_file", type=Path, help="the key file to write (mode 600)")
    new.add_argument(
        "--freshness", type=Path, action="append", default=[], metavar="FILE", help="a freshness file (repeatable)"
    )
    new.set_defaults(func=run_new)
    fresh = what.add_parser("freshness", help="a first freshness file for an existing key file")
    fresh.add_argument("key_file", type=Path)
    fresh.add_argument("freshness_file", type=Path)
    fresh.set_defaults(func=run_freshness)


def run_new(args: argparse.Namespace) -> int:
    from hil.wire.matrix import PROTECTED
    from hil.wire.secoc import FreshnessError, init_freshness, load_keys, write_new_keys

    for path in args.freshness:  # before the keys exist: nothing half made
        if os.path.lexists(path):
            raise FreshnessError(f"{path}: exists; a freshness file is made once, for new keys")
    write_new_keys(args.key_file, PROTECTED)
    keys = load_keys(args.key_file, PROTECTED)
    for path in args.freshness:
        init_freshness(path, keys, PROTECTED)
    print(f"wrote {args.key_file} ({len(PROTECTED)} keys)" + "".join(f", {p}" for p in args.freshness))
    return 0


def run_freshness(args: argparse.Namespace) -> int:
    from hil.wire.secoc import init_freshness, load_keys

    keys = load_keys(args.key_file, ())
    init_freshness(args.freshness_file, keys, keys.names)
    print(f"wrote {args.freshness_file}: every counter at 0 under the keys of {args.key_file}")
    return 0
