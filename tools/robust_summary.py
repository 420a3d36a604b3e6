"""The README's table of ``campaigns/robust.toml``: per ``told``, the runs that
passed, diverged, let go (left ACTIVE at least once), and went more than
0.5 m off without saying Limited, with the median and largest such error,
split by speed.

    python tools/robust_summary.py DIR      # DIR: the campaign's results (hil sweep --out)
"""

from __future__ import annotations

import csv
import math
import statistics
import sys
from collections import defaultdict
from pathlib import Path


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        return math.nan


def _flag(text: str) -> bool:
    return text.strip().lower() in ("true", "1")


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print(__doc__.strip().splitlines()[-1].strip(), file=sys.stderr)
        return 2
    path = Path(argv[0]) / "results.csv"
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for r in rows:
        groups[(r["axis.told"], r.get("axis.v", ""))].append(r)
    columns = ("told", "speed m/s", "runs", "passed", "diverged", "let go", "off > 0.5 m unflagged")
    print("| " + " | ".join(columns) + " | median / largest unflagged, m |")
    print("|---" * (len(columns) + 1) + "|")
    order = {"truth": 0, "nothing": 1, "online": 2, "identified": 3}
    for (told, v), rs in sorted(groups.items(), key=lambda kv: (order.get(kv[0][0], 9), _number(kv[0][1]))):
        ok = [r for r in rs if r["status"] == "ok"]
        off = [_number(r["max_unflagged_eyL_error_m"]) for r in ok]
        off = [x for x in off if math.isfinite(x)]
        print(
            f"| {told} | {v} | {len(rs)} | {sum(_flag(r['passed']) for r in rs)} | "
            f"{sum(_flag(r['diverged']) for r in ok)} | {sum(_number(r['dropouts']) > 0 for r in ok)} | "
            f"{sum(x > 0.5 for x in off)} | "
            f"{statistics.median(off):.2f} / {max(off):.2f} |"
            if off
            else f"| {told} | {v} | {len(rs)} | 0 | - | - | - | - |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
