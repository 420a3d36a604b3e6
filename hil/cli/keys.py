"""``hil keys``: the key file and the freshness files of authenticated frames
(``dbc/hil_secoc.dbc``; README, "Authenticated frames")."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

#: What each node sends: its freshness file holds those counters only.
ROLES = {"controller": ("EPS_CMD",), "plant": ("CAM_LANE", "IMU", "VEH_SPEED", "EPS_STATUS", "LAT_REQUEST")}


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "keys",
        help="make the SecOC key file and freshness files",
        description=(
            "new: fresh random 128-bit keys for every authenticated message, and freshness files with "
            "their counters at 0 under them. freshness: the first freshness file of a node set up from a "
            "copied key file. Neither overwrites anything. A freshness file made again under keys in use "
            "would send values already sent: a lost one means new keys."
        ),
    )
    what = p.add_subparsers(dest="keys_command", metavar="ACTION", required=True)
    new = what.add_parser("new", help="new keys, and new freshness files for them")
    new.add_argument("key_file", type=Path, help="the key file to write (mode 600)")
    for role, names in ROLES.items():
        new.add_argument(
            f"--{role}", type=Path, metavar="FILE", help=f"the {role}'s freshness file ({', '.join(names)})"
        )
    new.set_defaults(func=run_new)
    fresh = what.add_parser("freshness", help="a first freshness file for new keys copied from elsewhere")
    fresh.add_argument("key_file", type=Path)
    fresh.add_argument("freshness_file", type=Path)
    fresh.add_argument("--for", dest="role", choices=tuple(ROLES), required=True, help="the node it is for")
    fresh.set_defaults(func=run_freshness)


def run_new(args: argparse.Namespace) -> int:
    from hil.wire.matrix import PROTECTED
    from hil.wire.secoc import FreshnessError, init_freshness, load_keys, write_new_keys

    files = {role: getattr(args, role) for role in ROLES if getattr(args, role) is not None}
    for path in files.values():  # before the keys exist: nothing half made
        if os.path.lexists(path):
            raise FreshnessError(f"{path}: exists; a freshness file is made once, for new keys")
    write_new_keys(args.key_file, PROTECTED)
    keys = load_keys(args.key_file, PROTECTED)
    for role, path in files.items():
        init_freshness(path, keys, ROLES[role])
    print(f"wrote {args.key_file} ({len(PROTECTED)} keys)" + "".join(f", {p} ({r})" for r, p in files.items()))
    return 0


def run_freshness(args: argparse.Namespace) -> int:
    from hil.wire.secoc import init_freshness, load_keys

    keys = load_keys(args.key_file, ROLES[args.role])
    init_freshness(args.freshness_file, keys, ROLES[args.role])
    print(f"wrote {args.freshness_file}: the {args.role}'s counters at 0 under the keys of {args.key_file}")
    return 0
