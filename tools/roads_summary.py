"""The README's tables of "Any start, and roads as roads are":

- ``roads DIR``: ``campaigns/roads.toml`` per road (curvature steps or
  clothoids), lane change in the bend and ``told``: runs passed, the largest
  unflagged and off-centre errors, runs beyond a limit, that let go, that
  diverged; then the take-over warning's lead (``takeover_lead_s``) of the
  runs that went 0.5 m off while steering;
- ``starts DIR``: ``campaigns/starts.toml``'s runs passed, and the smallest
  and largest of the figures the README quotes.

    python tools/roads_summary.py roads|starts DIR   # DIR: the campaign's results (hil sweep --out)
"""

from __future__ import annotations

import csv
import math
import statistics
import sys
from collections import defaultdict
from pathlib import Path


def _rows(results: Path) -> list[dict]:
    with open(results / "results.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def _number(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


def _passed(r: dict) -> bool:
    return r["passed"].strip().lower() in ("true", "1")


def roads(rows: list[dict]) -> None:
    groups: dict[tuple[str, str, str], list[dict]] = defaultdict(list)
    for r in rows:
        groups[(r["axis.clothoid"], r["axis.lane_change"], r["axis.told"])].append(r)
    order = sorted(groups, key=lambda k: (k[0], k[1], k[2] != "truth"))
    name = {"0": "curvature steps", "1": "clothoids"}

    def largest(rs, figure):
        return max(_number(r[figure]) for r in rs)

    def count(rs, figure):
        return sum(_number(r[figure]) > 0 for r in rs)

    print("| road | lane change in the bend | told | runs | passed | largest unflagged, m "
          "| largest off centre, m | beyond a limit | let go | diverged |")  # fmt: skip
    print("|---" * 10 + "|")
    for key in order:
        rs = groups[key]
        print(
            f"| {name[key[0]]} | {'yes' if key[1] == '1' else 'no'} | {key[2]} | {len(rs)} | "
            f"{sum(map(_passed, rs))} | {largest(rs, 'max_unflagged_eyL_error_m'):.2f} | "
            f"{largest(rs, 'max_cg_error_m'):.2f} | {count(rs, 'limit_violations')} | {count(rs, 'dropouts')} | "
            f"{sum(r['diverged'].strip().lower() in ('true', '1') for r in rs)} |"
        )
    print()
    print("| road | lane change in the bend | told | runs 0.5 m off while steering | warned before "
          "| warned late | never warned | lead, median / least, s |")  # fmt: skip
    print("|---" * 8 + "|")
    for key in order:
        rs = groups[key]
        leads = [x for x in (_number(r["takeover_lead_s"]) for r in rs) if x is not None]
        ahead = [x for x in leads if x >= 0.0]
        late = sum(x < 0.0 and math.isfinite(x) for x in leads)
        never = sum(x == -math.inf for x in leads)
        lead = f"{statistics.median(ahead):.2f} / {min(ahead):.2f}" if ahead else "-"
        counts = f"{len(ahead)} | {late} | {never}" if leads else "- | - | -"
        print(f"| {name[key[0]]} | {'yes' if key[1] == '1' else 'no'} | {key[2]} | {len(leads)} of {len(rs)} "
              f"| {counts} | {lead} |")  # fmt: skip


def starts(rows: list[dict]) -> None:
    print(f"{sum(map(_passed, rows))} of {len(rows)} runs passed")
    for figure in ("active_fraction", "max_unflagged_eyL_error_m", "final_eyL_error_m", "dropouts", "limit_violations"):
        values = [_number(r[figure]) for r in rows]
        print(f"{figure}: least {min(values):.3f}, largest {max(values):.3f}")


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    tables = {"roads": roads, "starts": starts}
    if len(argv) != 2 or argv[0] not in tables:
        print(__doc__.strip().splitlines()[-1].strip(), file=sys.stderr)
        return 2
    try:
        rows = _rows(Path(argv[1]))
        tables[argv[0]](rows)
    except (OSError, KeyError, ValueError) as err:  # not a campaign's results, or another campaign's
        print(f"error: {argv[1]}: not the results of campaigns/{argv[0]}.toml ({err})", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
