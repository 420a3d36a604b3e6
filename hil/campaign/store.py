"""The results of a campaign on disk, written as runs finish, so that a killed
campaign loses at most the runs in flight:

    DIR/campaign.toml            the campaign file, as given
    DIR/campaign.json            where its relative paths start (its own folder)
    DIR/columns.json             the columns and their types
    DIR/results.csv              one row per run, appended and flushed as each finishes
    DIR/results.parquet/part-*   the same rows as Parquet, a part every FLUSH_ROWS rows
                                 or FLUSH_S seconds, each written whole (temp file, rename),
                                 made one part when the campaign ends

The CSV is the journal: opening the directory again puts every row that it has
and the Parquet parts lack into a new part (a campaign killed between two
parts), and drops a last line cut short by the kill.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.csv as pa_csv
import pyarrow.parquet as pq

from hil.campaign.figures import FIGURES
from hil.campaign.spec import Campaign
from hil.errors import UserError

FLUSH_ROWS = 500
FLUSH_S = 30.0
CSV_NAME, PARQUET_NAME, COLUMNS_NAME = "results.csv", "results.parquet", "columns.json"
CAMPAIGN_NAME, ORIGIN_NAME = "campaign.toml", "campaign.json"
_TYPES = {"string": pa.string(), "int": pa.int64(), "float": pa.float64(), "bool": pa.bool_()}


def columns_of(campaign: Campaign) -> list[tuple[str, str]]:
    """``[(name, type), ...]`` of a campaign's results, in order."""
    cols = [("key", "string"), ("index", "int")]
    cols += [(axis.column, _axis_type(axis.values)) for axis in campaign.axes]
    cols += [("status", "string"), ("error", "string"), ("version", "string")]
    cols += [(name, f.kind) for name, f in FIGURES.items()]
    cols += [(f"pass.{c.name}", "bool") for c in campaign.criteria]
    cols += [("passed", "bool")]
    return cols


def _axis_type(values) -> str:
    if all(isinstance(v, bool) for v in values):
        return "bool"
    if all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        return "int"
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        return "float"
    return "string"  # strings as they are, lists and tables as JSON


def axis_cell(value, kind: str) -> object:
    """An axis value as its column (of ``kind``, :func:`columns_of`) holds it:
    in a string column a number is its text, a list or table its JSON."""
    if kind != "string":
        return value
    return value if isinstance(value, str) else json.dumps(value, sort_keys=True)


def figure_cell(name: str, value) -> object:
    """A figure as its column holds it; None where the run gave nothing usable."""
    kind = FIGURES[name].kind
    try:
        if value is None:
            return None
        if kind == "bool":
            return bool(value)
        if kind == "int":
            return int(value)
        return float(value)
    except (TypeError, ValueError, OverflowError):  # a run function of the user's own returned junk
        return None


class Results:
    """The results directory of one campaign, open for appending."""

    def __init__(self, out: Path, campaign: Campaign, resume: bool) -> None:
        self.out = Path(out)
        self.columns = columns_of(campaign)
        self.schema = pa.schema([(n, _TYPES[t]) for n, t in self.columns])
        self._pending: list[dict] = []
        self._last_flush = time.monotonic()
        have = (self.out / CSV_NAME).exists()
        if have and not resume:
            raise UserError(f"{self.out} already holds results: --resume to go on with them, or another --out")
        self.out.mkdir(parents=True, exist_ok=True)
        if have:
            stored = json.loads((self.out / COLUMNS_NAME).read_text()) if (self.out / COLUMNS_NAME).exists() else None
            if stored is None or [tuple(c) for c in stored] != self.columns:
                raise UserError(
                    f"{self.out} holds the results of a campaign with other axes or criteria: "
                    "resume only the same campaign (values may change, axes and criteria not), or use another --out"
                )
        (self.out / COLUMNS_NAME).write_text(json.dumps(self.columns) + "\n")
        (self.out / CAMPAIGN_NAME).write_text(campaign.source)
        (self.out / ORIGIN_NAME).write_text(json.dumps({"base_dir": str(Path(campaign.base_dir).resolve())}) + "\n")
        self.keys = repair(self.out) if have else set()
        new = not (self.out / CSV_NAME).exists()
        self._csv = open(self.out / CSV_NAME, "a", newline="")
        self._writer = csv.writer(self._csv)
        if new:
            self._writer.writerow([n for n, _ in self.columns])
            self._csv.flush()

    def append(self, row: dict) -> None:
        self._writer.writerow([_csv_cell(row.get(n)) for n, _ in self.columns])
        self._csv.flush()  # in the kernel's hands now: a killed process loses nothing written
        self.keys.add(row["key"])
        self._pending.append(row)
        if len(self._pending) >= FLUSH_ROWS or time.monotonic() - self._last_flush >= FLUSH_S:
            self.flush()

    def flush(self) -> None:
        if self._pending:
            _write_part(self.out, pa.Table.from_pylist(self._pending, schema=self.schema))
            self._pending = []
        self._last_flush = time.monotonic()

    def close(self) -> None:
        self.flush()
        self._csv.close()
        _compact(self.out)

    def __enter__(self) -> Results:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def load_stored_campaign(out: Path) -> Campaign:
    """The campaign a results directory was made by, its relative paths
    (a base scenario file) resolved where the original file was."""
    from hil.campaign.spec import load_campaign

    base = None
    if (Path(out) / ORIGIN_NAME).exists():
        base = Path(json.loads((Path(out) / ORIGIN_NAME).read_text())["base_dir"])
    return load_campaign(Path(out) / CAMPAIGN_NAME, base)


def read_results(out: Path) -> pa.Table:
    """Every row of a results directory, typed (the CSV journal, so that a
    campaign killed between two Parquet parts is read whole too)."""
    out = Path(out)
    if not (out / CSV_NAME).exists() or not (out / COLUMNS_NAME).exists():
        raise UserError(f"{out} holds no campaign results (no {CSV_NAME} and {COLUMNS_NAME})")
    return _read_csv(out)


def repair(out: Path) -> set[str]:
    """Bring the Parquet parts level with the CSV journal; the keys of every row."""
    _drop_cut_line(out / CSV_NAME)
    rows = _read_csv(out)
    keys = rows.column("key").to_pylist()
    parts = sorted((out / PARQUET_NAME).glob("part-*.parquet")) if (out / PARQUET_NAME).exists() else []
    stored: set[str] = set()
    for part in parts:
        stored.update(pq.read_table(part, columns=["key"]).column("key").to_pylist())
    missing = [i for i, k in enumerate(keys) if k not in stored]
    if missing:
        _write_part(out, rows.take(missing))
    return set(keys)


def _read_csv(out: Path) -> pa.Table:
    columns = [tuple(c) for c in json.loads((out / COLUMNS_NAME).read_text())]
    types = {n: _TYPES[t] for n, t in columns}
    table = pa_csv.read_csv(
        out / CSV_NAME,
        convert_options=pa_csv.ConvertOptions(
            column_types=types,
            null_values=[""],
            true_values=["true"],
            false_values=["false"],
            strings_can_be_null=False,
        ),
    )
    return table.select([n for n, _ in columns]).cast(pa.schema([(n, types[n]) for n, _ in columns]))


def _drop_cut_line(path: Path) -> None:
    """A kill while a row was written leaves a line without its newline: the run is lost, not half-kept."""
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        with open(path, "r+b") as fh:
            fh.truncate(data.rfind(b"\n") + 1)


def _compact(out: Path) -> None:
    """One part for a finished (or stopped) campaign instead of one per flush.
    A kill in the middle leaves the CSV journal, from which a resume repairs."""
    folder = out / PARQUET_NAME
    parts = sorted(folder.glob("part-*.parquet")) if folder.exists() else []
    if len(parts) < 2:
        return
    table = pa.concat_tables(pq.read_table(p) for p in parts)
    tmp = folder / ".compact.tmp"
    pq.write_table(table, tmp)
    for p in parts:
        p.unlink()
    os.replace(tmp, folder / "part-00000.parquet")


def _write_part(out: Path, table: pa.Table) -> None:
    folder = out / PARQUET_NAME
    folder.mkdir(exist_ok=True)
    n = len(list(folder.glob("part-*.parquet")))
    final = folder / f"part-{n:05d}.parquet"
    tmp = folder / f".{final.name}.tmp"
    pq.write_table(table, tmp)
    os.replace(tmp, final)  # a reader never sees half a part


def _csv_cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return "inf" if value == math.inf else "-inf" if value == -math.inf else repr(value)
    return str(value)
