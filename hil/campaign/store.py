"""The results of a campaign on disk, written as runs finish, so that a killed
campaign loses at most the runs in flight:

    DIR/campaign.toml            the campaign file, as given
    DIR/campaign.json            where its relative paths start (its own folder)
    DIR/columns.json             the columns and their types
    DIR/results.csv              one row per run, appended and flushed as each finishes
    DIR/results.parquet/part-*   the same rows as Parquet, a part every FLUSH_ROWS rows
                                 or FLUSH_S seconds, each written whole (temp file, rename),
                                 made one part of every run when the campaign ends

The CSV is the journal: a resume drops a last line cut short by a kill, judges
the rows again by the campaign's criteria (their limits may have changed), and
makes the Parquet folder anew from it. A run appears once per attempt in the
CSV; readers take its last row.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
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
CAMPAIGN_NAME, ORIGIN_NAME, LOCK_NAME = "campaign.toml", "campaign.json", ".lock"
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
    """The results directory of one campaign, open for appending; one campaign
    at a time holds it (a lock file, released when the process ends)."""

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
        self._lock = _lock(self.out)
        if have and (stored := _stored_columns(self.out)) != self.columns:
            raise UserError(_other_columns(self.out, stored, self.columns))
        (self.out / COLUMNS_NAME).write_text(json.dumps(self.columns) + "\n")
        (self.out / CAMPAIGN_NAME).write_text(campaign.source)
        (self.out / ORIGIN_NAME).write_text(json.dumps({"base_dir": str(Path(campaign.base_dir).resolve())}) + "\n")
        #: keys of the runs that finished: a run that raised or timed out runs again on a resume
        self.keys: set[str] = set()
        if have:
            table = repair(self.out, campaign)
            self.keys = {k for k, st in zip(table.column("key").to_pylist(), table.column("status").to_pylist())
                         if st == "ok"}  # fmt: skip
        self._csv = open(self.out / CSV_NAME, "a", newline="")
        self._writer = csv.writer(self._csv)
        if self._csv.tell() == 0:
            self._writer.writerow([n for n, _ in self.columns])
            self._csv.flush()

    def append(self, row: dict) -> None:
        self._writer.writerow([_csv_cell(row.get(n)) for n, _ in self.columns])
        self._csv.flush()  # in the kernel's hands now: a killed process loses nothing written
        if row.get("status") == "ok":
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
        _rebuild_parquet(self.out, _read_csv(self.out))  # one part, the journal's rows, each key once
        self._lock.close()

    def __enter__(self) -> Results:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _lock(out: Path):
    """Hold ``out`` for this process: two campaigns appending to one journal would interleave their rows."""
    import fcntl

    fh = open(out / LOCK_NAME, "w")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.close()
        raise UserError(f"{out} is in use by another `hil sweep`: wait for it, or use another --out") from None
    return fh


def load_stored_campaign(out: Path) -> Campaign:
    """The campaign a results directory was made by, its relative paths
    (a base scenario file) resolved where the original file was."""
    from hil.campaign.spec import load_campaign

    base = None
    origin = Path(out) / ORIGIN_NAME
    if origin.exists():
        try:
            base = Path(json.loads(origin.read_text())["base_dir"])
        except (ValueError, KeyError, TypeError):
            base = None  # then relative to the results: the report says what does not resolve
    return load_campaign(Path(out) / CAMPAIGN_NAME, base)


def read_results(out: Path) -> pa.Table:
    """Every run of a results directory, typed, each key once (its last row:
    a run retried on a resume replaces the one that failed). From the CSV
    journal, so that a campaign killed between two Parquet parts is read whole too."""
    out = Path(out)
    if not (out / CSV_NAME).exists() or not (out / COLUMNS_NAME).exists():
        raise UserError(f"{out} holds no campaign results (no {CSV_NAME} and {COLUMNS_NAME})")
    return _read_csv(out)


def repair(out: Path, campaign: Campaign | None = None) -> pa.Table:
    """After a kill, or before a resume: drop a line the kill cut, judge the
    rows by ``campaign``'s criteria (their limits may have changed), and make
    the Parquet folder the journal's rows again. The rows, each key once."""
    _drop_cut_line(out / CSV_NAME)
    table = _read_csv(out)
    if campaign is not None and campaign.criteria:
        table = _rejudge(out, table, campaign)
    _rebuild_parquet(out, table)
    return table


def _rejudge(out: Path, table: pa.Table, campaign: Campaign) -> pa.Table:
    from hil.campaign.spec import verdicts

    rows = table.to_pylist()
    changed = False
    for row in rows:
        judged = verdicts(campaign.criteria, row["status"] == "ok", row.get)
        new = {f"pass.{n}": ok for n, ok in judged.items()}
        new["passed"] = row["status"] == "ok" and all(judged.values())
        changed |= any(row[k] != v for k, v in new.items())
        row.update(new)
    if not changed:
        return table
    columns = [tuple(c) for c in json.loads((out / COLUMNS_NAME).read_text())]
    tmp = out / f".{CSV_NAME}.tmp"
    with open(tmp, "w", newline="") as fh:  # the journal rewritten whole, then swapped in
        writer = csv.writer(fh)
        writer.writerow([n for n, _ in columns])
        for row in rows:
            writer.writerow([_csv_cell(row.get(n)) for n, _ in columns])
    os.replace(tmp, out / CSV_NAME)
    return pa.Table.from_pylist(rows, schema=table.schema)


def _other_columns(out: Path, stored: list, columns: list) -> str:
    """Why the results in ``out`` cannot be resumed: which columns differ, and
    whether the campaign or the version of hil that made them does."""
    there, here = dict(stored), dict(columns)
    only_there, only_here = [n for n in there if n not in here], [n for n in here if n not in there]
    retyped = [f"{n} ({there[n]} there, {here[n]} here)" for n in there if n in here and there[n] != here[n]]
    what = (
        "; ".join(
            f"{side}: {', '.join(names[:6])}{' ...' if len(names) > 6 else ''}"
            for side, names in (
                ("only in the results", only_there),
                ("only in this campaign", only_here),
                ("of another type", retyped),
            )
            if names
        )
        or "the same columns in another order"
    )
    # An axis's values of another type (20 there, 20.5 here) is the campaign's doing, not hil's.
    changed = only_there + only_here + [n for n in there if n in here and there[n] != here[n]]
    if all(not n.startswith(("axis.", "pass.")) for n in changed):
        return (
            f"{out} holds results made by another version of hil, whose figures differ ({what}): "
            "resume them with that version, or start this one in another --out"
        )
    return (
        f"{out} holds the results of a campaign with other axes or criteria ({what}): resume only the same "
        "campaign (axis values and criteria limits may change, axes and criterion names not), or another --out"
    )


def _stored_columns(out: Path) -> list[tuple[str, str]]:
    path = out / COLUMNS_NAME
    try:
        stored = json.loads(path.read_text())
        columns = [(str(n), str(t)) for n, t in stored]
        if not all(t in _TYPES for _, t in columns):
            raise ValueError("unknown column type")
        return columns
    except (OSError, ValueError, TypeError) as err:
        raise UserError(f"{path} is damaged ({err}): the results cannot be read; use another --out") from None


def _read_csv(out: Path) -> pa.Table:
    columns = _stored_columns(out)
    types = {n: _TYPES[t] for n, t in columns}
    schema = pa.schema([(n, types[n]) for n, _ in columns])
    path = out / CSV_NAME
    if path.stat().st_size == 0:  # killed before its header was written
        return schema.empty_table()
    try:
        table = pa_csv.read_csv(
            path,
            convert_options=pa_csv.ConvertOptions(
                column_types=types,
                null_values=[""],
                true_values=["true"],
                false_values=["false"],
                strings_can_be_null=False,
            ),
        )
        table = table.select([n for n, _ in columns]).cast(schema)
    except (pa.ArrowInvalid, KeyError) as err:
        raise UserError(
            f"{path} does not read ({err}). A line cut by a kill is dropped by `hil sweep ... --resume`; "
            "other damage (two campaigns writing one directory?) needs another --out"
        ) from None
    return _last_per_key(table)


def _last_per_key(table: pa.Table) -> pa.Table:
    keys = table.column("key").to_pylist()
    last = {k: i for i, k in enumerate(keys)}
    if len(last) == len(keys):
        return table
    return table.take(sorted(last.values()))


def _drop_cut_line(path: Path) -> None:
    """A kill while a row was written leaves a line without its newline: the run is lost, not half-kept."""
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        with open(path, "r+b") as fh:
            fh.truncate(data.rfind(b"\n") + 1)


def _parts(folder: Path) -> list[Path]:
    return sorted(folder.glob("part-*.parquet")) if folder.exists() else []


def _write_part(out: Path, table: pa.Table) -> None:
    """A new part, numbered after the last (never over one): a reader never sees half a part."""
    folder = out / PARQUET_NAME
    folder.mkdir(exist_ok=True)
    parts = _parts(folder)
    n = int(parts[-1].stem.split("-")[1]) + 1 if parts else 0
    final = folder / f"part-{n:05d}.parquet"
    tmp = folder / f".{final.name}.tmp"
    pq.write_table(table, tmp)
    os.replace(tmp, final)


def _rebuild_parquet(out: Path, table: pa.Table) -> None:
    """The Parquet folder made anew from ``table``, as one part: written beside
    the old folder and swapped in. A kill in between leaves the old folder or
    none, never a mix; the next repair makes it again from the journal."""
    folder, new, old = out / PARQUET_NAME, out / f".{PARQUET_NAME}.new", out / f".{PARQUET_NAME}.old"
    shutil.rmtree(new, ignore_errors=True)
    new.mkdir()
    pq.write_table(table, new / "part-00000.parquet")
    shutil.rmtree(old, ignore_errors=True)
    if folder.exists():
        os.replace(folder, old)
    os.replace(new, folder)
    shutil.rmtree(old, ignore_errors=True)


def _csv_cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return "inf" if value == math.inf else "-inf" if value == -math.inf else repr(value)
    return str(value)
