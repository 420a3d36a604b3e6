"""``hil sweep report DIR``: one self-contained HTML page on a campaign's results.

    DIR/report/index.html                 the page: counts and criteria, pass share
                                          over pairs of axes, each figure's
                                          distribution, the worst runs, the failed ones
    DIR/report/*.png                      its images, referenced relatively
    DIR/report/failed/<key>/scenario.toml     each failed or errored run, to replay
    DIR/report/failed/<key>/controller.toml   alone with ``hil demo --in-process``

The runs to replay come from DIR/campaign.toml expanded again: the results
hold each run's axis values, not its whole scenario. A campaign file that no
longer loads there (a base scenario given relative to where it once was)
still gets its page, which says why it has no replay files.
"""

from __future__ import annotations

import hashlib
import html
import itertools
import math
import re
import shlex
import shutil
import tomllib
from dataclasses import dataclass, replace
from datetime import datetime
from pathlib import Path

import numpy as np
import pyarrow as pa

from hil.campaign.figures import FIGURES
from hil.campaign.run import OK
from hil.campaign.spec import Axis, Campaign, Criterion, RunSpec
from hil.campaign.store import CAMPAIGN_NAME, load_stored_campaign, read_results
from hil.errors import UserError

REPORT_DIR, PAGE_NAME, FAILED_DIR = "report", "index.html", "failed"
MAX_PAIRS = 15  #: pair images beyond this say little a reader would look at
MAX_REPLAYS = 200  #: replay folders written, and listed on the page
WORST = 10
MAX_FOLDER_NAME = 120  #: a report's folder name, before it is shortened with a hash
MAX_LEVELS = 30  #: an axis with more distinct numbers is cut into BINS bins
BINS = 12
HISTOGRAMS_PER_IMAGE = 12
#: The figures the table of the worst runs shows beside the axes.
KEY_FIGURES = ("max_eyL_error_m", "rms_eyL_error_m", "max_abs_steer_rad", "limit_violations", "faults_undetected")


@dataclass(frozen=True)
class _Results:
    """What every section reads: the rows (by index), and the campaign if it loads again."""

    out: Path
    folder: Path
    table: pa.Table
    campaign: Campaign | None
    why_no_campaign: str
    where: str = ""  #: the rows' selection, as the user gave it; empty: every row

    @property
    def axes(self) -> list[str]:
        return [n for n in self.table.column_names if n.startswith("axis.")]

    def column(self, name: str) -> list:
        return self.table.column(name).to_pylist()


def write_report(out: str | Path, where: dict[str, str] | None = None) -> list[Path]:
    """Write ``out/report/index.html`` and what it shows; the paths written, the page first.

    ``where`` (axis -> value, as ``hil sweep report DIR --where AXIS=VALUE``)
    reports only the runs at those values, into ``out/report-AXIS=VALUE``."""
    out = Path(out)
    if not out.is_dir():
        raise UserError(f"{out}: no such directory (the --out of `hil sweep`)")
    table = read_results(out)
    table = table.take(np.argsort(table.column("index").to_numpy(), kind="stable"))
    folder, selection = REPORT_DIR, ""
    if where:
        table = _select(table, where)
        selection = ", ".join(f"{k} = {v}" for k, v in where.items())
        folder += "-" + "-".join(re.sub(r"[^\w.=-]", "_", f"{k}={v}") for k, v in where.items())
        if len(folder) > MAX_FOLDER_NAME:  # a file name has 255 bytes at most
            digest = hashlib.sha256(folder.encode()).hexdigest()[:12]
            folder = folder[: MAX_FOLDER_NAME - len(digest) - 1] + "-" + digest
    campaign, why = _campaign(out)
    results = _Results(out, _fresh_folder(out / folder), table, campaign, why, selection)
    sections, paths = [_header(results)], []
    if table.num_rows:
        with _plain_text():
            for section in (_heatmaps, _histograms, _worst, _replays):
                text, written = section(results)
                sections.append(text)
                paths += written
    page = results.folder / PAGE_NAME
    page.write_text(_page(f"Campaign {_name(results)}", "\n".join(sections)))
    return [page, *paths]


def _select(table: pa.Table, where: dict[str, str]) -> pa.Table:
    """The rows whose axes have the values of ``where`` (compared as the
    campaign wrote them, or as numbers: ``v=5`` matches 5 and 5.0)."""
    keep = np.ones(table.num_rows, dtype=bool)
    axes = [n.removeprefix("axis.") for n in table.column_names if n.startswith("axis.")]
    for name, wanted in where.items():
        column = "axis." + name.removeprefix("axis.")
        if column not in table.column_names:
            raise UserError(f"--where {name}: no such axis; the axes are {', '.join(axes) or 'none'}")
        keep &= np.array([_same(value, wanted) for value in table.column(column).to_pylist()], dtype=bool)
    if not keep.any():
        raise UserError(f"--where {', '.join(f'{k}={v}' for k, v in where.items())}: no run has those values")
    return table.filter(pa.array(keep))


def _same(value, wanted: str) -> bool:
    if str(value) == wanted:
        return True
    if isinstance(value, bool):  # as the campaign file writes it, or as Python prints it
        return wanted.lower() == str(value).lower()
    try:
        return isinstance(value, (int, float)) and not isinstance(value, bool) and float(value) == float(wanted)
    except ValueError:
        return False


def _campaign(out: Path) -> tuple[Campaign | None, str]:
    try:
        return load_stored_campaign(out), ""
    except (UserError, OSError) as err:  # a ConfigError is a UserError
        return None, f"{out / CAMPAIGN_NAME} does not load: {err}"


def _fresh_folder(folder: Path) -> Path:
    """The report's folder without what an earlier report left (a run failed then, passes now)."""
    folder.mkdir(exist_ok=True)
    shutil.rmtree(folder / FAILED_DIR, ignore_errors=True)
    for old in [folder / PAGE_NAME, *folder.glob("*.png")]:
        old.unlink(missing_ok=True)
    return folder


def _name(results: _Results) -> str:
    if results.campaign is not None:
        return results.campaign.name
    try:  # the name, at least, may still be read from a campaign that no longer resolves
        name = tomllib.loads((results.out / CAMPAIGN_NAME).read_text()).get("name")
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        name = None
    return name if isinstance(name, str) and name else results.out.name


# -- the header -------------------------------------------------------------------


def _header(results: _Results) -> str:
    status, passed = results.column("status"), results.column("passed")
    errors = sum(s != OK for s in status)
    n_passed = sum(bool(p) and s == OK for s, p in zip(status, passed))
    counts = [
        ("results", str(results.out.resolve())),
        *([("only the runs with", results.where)] if results.where else []),
        ("runs", _runs_line(results)),
        ("passed", str(n_passed)),
        ("failed", str(len(status) - errors - n_passed)),
        ("errors", f"{errors} (raised or timed out)"),
        ("made", datetime.now().astimezone().isoformat(timespec="seconds")),
    ]
    text = [f"<h1>Campaign {_e(_name(results))}</h1>", _definitions(counts)]
    if results.campaign is None:
        text.append(f'<p class="warn">{_e(results.why_no_campaign)}: no replay files.</p>')
    text.append(_criteria(results))
    if not results.table.num_rows:
        text.append('<p class="warn" id="no-runs">No runs: the results hold no rows yet.</p>')
    return '<section id="summary">\n' + "\n".join(text) + "\n</section>"


def _runs_line(results: _Results) -> str:
    n = results.table.num_rows
    if results.campaign is None:
        return str(n)
    return f"{n} (the campaign has {results.campaign.n_runs} points; points that repeat a run count once)"


def _criteria(results: _Results) -> str:
    if results.campaign is not None:
        rows = [(c.name, c.figure, _limit(c)) for c in results.campaign.criteria]
    else:  # only their names survive in the columns
        rows = [(n.removeprefix("pass."), "?", "?") for n in results.table.column_names if n.startswith("pass.")]
    if not rows:
        return "<p>No criteria: every run that ends without an error passes.</p>"
    return "<h2>Criteria</h2>\n" + _html_table(["criterion", "figure", "limit"], rows)


def _limit(criterion: Criterion) -> str:
    unit = FIGURES[criterion.figure].unit
    parts = [
        f"≥ {criterion.min:g}" if criterion.min is not None else "",
        f"≤ {criterion.max:g}" if criterion.max is not None else "",
    ]
    return " and ".join(p for p in parts if p) + (f" {unit}" if unit else "")


# -- pass share over pairs of axes ------------------------------------------------


def _heatmaps(results: _Results) -> tuple[str, list[Path]]:
    axes = results.axes
    head = "<h2>Share of runs passing</h2>"
    if not axes:
        return f'<section id="heatmaps">{head}<p>No axes: nothing to show the share over.</p></section>', []
    passed = np.array([bool(p) for p in results.column("passed")], dtype=float)
    levels = {a: _levels(results.table.column(a)) for a in axes}
    pairs = list(itertools.combinations(axes, 2)) or [(None, axes[0])]
    note = "Each cell: the share of its runs that passed, over every value of the other axes; grey: no run."
    if len(pairs) > MAX_PAIRS:
        note += f" {len(pairs)} pairs of axes: shown are the first {MAX_PAIRS}, in the order of the axes."
    text, paths = [head, f"<p>{_e(note)}</p>"], []
    for i, (row_axis, col_axis) in enumerate(pairs[:MAX_PAIRS], 1):
        path = results.folder / f"pass-share-{i:02d}.png"
        _draw_share(path, passed, levels.get(row_axis), levels[col_axis], _axis_name(row_axis), _axis_name(col_axis))
        caption = f"{_axis_name(row_axis)} × {_axis_name(col_axis)}" if row_axis else _axis_name(col_axis)
        text.append(_figure(path, f"share passing over {caption}", caption))
        paths.append(path)
    return '<section id="heatmaps">\n' + "\n".join(text) + "\n</section>", paths


def _axis_name(column: str | None) -> str:
    return column.removeprefix("axis.") if column else ""


def _levels(column: pa.ChunkedArray) -> tuple[list[str], np.ndarray]:
    """The labels of an axis's cells, and each row's cell: numbers sorted (and
    binned when there are many), anything else in the order the runs met it."""
    values = column.to_pylist()
    if not pa.types.is_string(column.type):
        distinct = sorted(set(values))
        if len(distinct) > MAX_LEVELS:
            return _bins(np.array(values, dtype=float))
        where = {v: i for i, v in enumerate(distinct)}
        return [_number(v) for v in distinct], np.array([where[v] for v in values], dtype=int)
    where: dict[str, int] = {}
    for v in values:
        where.setdefault(v, len(where))
    return [v if v else "(none)" for v in where], np.array([where[v] for v in values], dtype=int)


def _bins(values: np.ndarray) -> tuple[list[str], np.ndarray]:
    edges = np.linspace(values.min(), values.max(), BINS + 1)
    codes = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, BINS - 1)
    labels = [f"{_number(lo)}..{_number(hi)}" for lo, hi in zip(edges[:-1], edges[1:])]
    return labels, codes


def _ink(rgba) -> str:
    """Black on the light middle of the scale, white on its dark ends."""
    r, g, b = rgba[:3]
    return "black" if 0.299 * r + 0.587 * g + 0.114 * b > 0.5 else "white"


def _wrap(name: str, width: int = 22) -> str:
    """An axis path on lines of about ``width``, broken after its dots: a long one beside a short plot."""
    lines = [""]
    for part in name.split("."):
        if lines[-1] and len(lines[-1]) + 1 + len(part) > width:
            lines[-1] += "."
            lines.append(part)
        else:
            lines[-1] += f".{part}" if lines[-1] else part
    return "\n".join(lines)


def _share(passed: np.ndarray, rows: np.ndarray, n_rows: int, cols: np.ndarray, n_cols: int) -> np.ndarray:
    """The share passing per cell, NaN where no run fell."""
    cell = rows * n_cols + cols
    total = np.bincount(cell, minlength=n_rows * n_cols)
    good = np.bincount(cell, weights=passed, minlength=n_rows * n_cols)
    with np.errstate(invalid="ignore", divide="ignore"):
        return (good / total).reshape(n_rows, n_cols)


def _draw_share(path: Path, passed, row_levels, col_levels, row_name: str, col_name: str) -> None:
    col_labels, cols = col_levels
    row_labels, rows = row_levels if row_levels is not None else ([""], np.zeros_like(cols))
    share = _share(passed, rows, len(row_labels), cols, len(col_labels))
    width_in, height_in = min(16.0, 4.0 + 0.7 * len(col_labels)), min(14.0, 2.4 + 0.45 * len(row_labels))
    fig = _figure_of(width_in, height_in)
    ax = fig.add_subplot()
    cmap = _colormap("RdYlGn", bad="lightgrey")
    image = ax.imshow(np.ma.masked_invalid(share), cmap=cmap, vmin=0.0, vmax=1.0, aspect="auto")
    # "0.00" across about two thirds of a cell, the plot being about two thirds of the figure
    cell_pt = 72 * min(0.65 * width_in / len(col_labels) / 2.5, 0.65 * height_in / len(row_labels))
    size = max(5.0, min(12.0, cell_pt * 0.6))
    for (r, c), v in np.ndenumerate(share):
        if np.isfinite(v):
            ax.text(c, r, f"{v:.2f}", ha="center", va="center", fontsize=size, color=_ink(cmap(v)))
    crowded = len(col_labels) > 6 or max(map(len, col_labels)) > 8
    ax.set_xticks(range(len(col_labels)), col_labels)
    if crowded:
        ax.tick_params(axis="x", labelrotation=30)
        for label in ax.get_xticklabels():
            label.set_horizontalalignment("right")
            label.set_rotation_mode("anchor")
    ax.set_yticks(range(len(row_labels)), row_labels)
    ax.set_xlabel(col_name)
    ax.set_ylabel(_wrap(row_name))
    fig.colorbar(image, ax=ax, label="share passing")
    _save(fig, path)


# -- each figure's distribution ---------------------------------------------------


def _histograms(results: _Results) -> tuple[str, list[Path]]:
    shown, empty, left_out = [], [], {}
    for name in FIGURES:
        if name in results.table.column_names:
            values = _numbers(results.table.column(name))
            (shown if np.isfinite(values).any() else empty).append(name)
            left_out[name] = _left_out(values, results.table.num_rows)
    text = ["<h2>Distributions of the figures</h2>"]
    if empty:
        text.append(f"<p>Without a finite value in any run: {_e(', '.join(_with(n, left_out[n]) for n in empty))}.</p>")
    shown_left_out = [_with(n, left_out[n]) for n in shown if left_out[n]]
    if shown_left_out:
        text.append(f"<p>Not plotted: {_e('; '.join(shown_left_out))}.</p>")
    paths = []
    for i in range(0, len(shown), HISTOGRAMS_PER_IMAGE):
        path = results.folder / f"figures-{i // HISTOGRAMS_PER_IMAGE + 1}.png"
        names = shown[i : i + HISTOGRAMS_PER_IMAGE]
        _draw_histograms(path, results.table, names)
        text.append(_figure(path, "histograms of " + ", ".join(names), f"{names[0]} to {names[-1]}"))
        paths.append(path)
    return '<section id="figures">\n' + "\n".join(text) + "\n</section>", paths


def _with(name: str, note: str) -> str:
    return f"{name} ({note})" if note else name


def _numbers(column: pa.ChunkedArray) -> np.ndarray:
    """The column's values as floats, a run without the figure left out."""
    return np.array([float(v) for v in column.to_pylist() if v is not None], dtype=float)


def _draw_histograms(path: Path, table: pa.Table, names: list[str]) -> None:
    from matplotlib.ticker import MaxNLocator

    n_cols = min(4, len(names))
    n_rows = math.ceil(len(names) / n_cols)
    fig = _figure_of(3.6 * n_cols, 2.9 * n_rows)
    for i, name in enumerate(names, 1):
        ax = fig.add_subplot(n_rows, n_cols, i)
        values = _numbers(table.column(name))
        finite = values[np.isfinite(values)]
        ax.hist(finite, bins=_bin_edges(finite, FIGURES[name].kind), color="tab:blue")
        integer = FIGURES[name].kind != "float"
        ax.xaxis.set_major_locator(MaxNLocator(nbins=4, integer=integer, min_n_ticks=1))
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
        ax.ticklabel_format(axis="x", useOffset=False)  # 1200 steps, not 0 and "+1.2e3"
        ax.set_title(_histogram_title(name, values, table.num_rows), fontsize=8)
        ax.tick_params(labelsize=7)
    _save(fig, path)


def _histogram_title(name: str, values: np.ndarray, n_rows: int) -> str:
    unit = FIGURES[name].unit
    title = f"{name} [{unit}]" if unit else name
    left_out = _left_out(values, n_rows)
    return f"{title}\n(not plotted: {left_out})" if left_out else title


def _left_out(values: np.ndarray, n_rows: int) -> str:
    """What a histogram cannot show: infinities, NaN, and runs without the figure (not applicable, or an error)."""
    counts = [
        (int(np.isinf(values).sum()), "inf"),
        (int(np.isnan(values).sum()), "NaN"),
        (n_rows - values.size, "runs lack it"),
    ]
    return ", ".join(f"{n} {what}" for n, what in counts if n)


def _bin_edges(finite: np.ndarray, kind: str):
    """Counts and flags get a bar per value; measured numbers up to 30 bins."""
    lo, hi = finite.min(), finite.max()
    if kind == "float" and hi - lo <= 1e-9 * max(abs(lo), abs(hi)):
        # One bar at the value: 0.0007 and 0.0007000000000000001 are one value, and
        # matplotlib's bins over a span of 1e-19 draw nothing.
        middle = (lo + hi) / 2
        half = abs(middle) * 0.05 or 0.5
        return np.array([middle - half, middle + half])
    if kind in ("int", "bool") and hi - lo <= 50:
        return np.arange(lo - 0.5, hi + 1.5)
    return int(min(30, max(5, math.sqrt(finite.size))))


# -- the worst runs ---------------------------------------------------------------


def _worst(results: _Results) -> tuple[str, list[Path]]:
    order = _worst_first(results)[:WORST]
    figures = [f for f in KEY_FIGURES if f in results.table.column_names]
    head = ["#", "key", "verdict", *map(_axis_name, results.axes), *figures, "error"]
    rows = []
    for i in order:
        row = {n: results.table.column(n)[int(i)].as_py() for n in results.table.column_names}
        cells = [row["index"], row["key"], _verdict(row), *(_cell(row[a]) for a in results.axes)]
        rows.append([*cells, *(_cell(row[f]) for f in figures), row["error"]])
    note = "Errors first, then failed runs, each by the largest lateral error (max_eyL_error_m)."
    text = f'<section id="worst">\n<h2>The worst runs</h2>\n<p>{_e(note)}</p>\n'
    return text + '<div class="wide">' + _html_table(head, rows) + "</div>\n</section>", []


def _worst_first(results: _Results) -> np.ndarray:
    status, passed = results.column("status"), results.column("passed")
    rank = np.array([0 if s != OK else 2 if p else 1 for s, p in zip(status, passed)])
    error_m = np.array([_worse_is_larger(v) for v in results.column("max_eyL_error_m")])
    return np.lexsort((results.table.column("index").to_numpy(), -error_m, rank))


def _worse_is_larger(value) -> float:
    """A NaN error counts as the largest (the numbers gave out); a run without the figure, as the smallest."""
    if value is None:
        return -math.inf
    return math.inf if math.isnan(value) else float(value)


def _verdict(row: dict) -> str:
    if row["status"] != OK:
        return row["status"]
    failed = [n.removeprefix("pass.") for n, v in row.items() if n.startswith("pass.") and v is False]
    return "failed: " + ", ".join(failed) if failed else "passed"


# -- the failed runs, to replay ---------------------------------------------------


def _replays(results: _Results) -> tuple[str, list[Path]]:
    failed = [i for i, (s, p) in enumerate(zip(results.column("status"), results.column("passed"))) if s != OK or not p]
    text = ['<section id="failed">', "<h2>Failed runs, to replay alone</h2>"]
    if not failed:
        text.append("<p>Every run passed.</p>")
        return "\n".join([*text, "</section>"]), []
    if len(failed) > MAX_REPLAYS:
        text.append(f"<p>{len(failed)} failed or errored runs: the first {MAX_REPLAYS} by index are here.</p>")
    if results.campaign is None:
        text.append(f'<p class="warn">No replay files: {_e(results.why_no_campaign)}.</p>')
    paths = []
    for i in failed[:MAX_REPLAYS]:
        row = {n: results.table.column(n)[i].as_py() for n in results.table.column_names}
        entry, written = _replay(results, row)
        text.append(entry)
        paths += written
    return "\n".join([*text, "</section>"]), paths


def _replay(results: _Results, row: dict) -> tuple[str, list[Path]]:
    axes = ", ".join(f"{_axis_name(a)} = {_cell(row[a])}" for a in results.axes) or "the base"
    what = f"#{row['index']} ({axes}): {_verdict(row)}" + (f": {row['error']}" if row["error"] else "")
    head = f'<div class="run" id="run-{_e(row["key"])}">\n<h3>{_e(row["key"])}</h3>\n<p>{_e(what)}</p>'
    if results.campaign is None:
        return head + "\n</div>", []
    spec, why = _spec_of(results.campaign, row)
    if spec is None:
        return f'{head}\n<p class="warn">No replay files: {_e(why)}</p>\n</div>', []
    folder = results.folder / FAILED_DIR / spec.key
    paths = _write_replay(folder, spec)
    command = _replay_command(*paths)
    return f'{head}\n<pre class="command">{_e(command)}</pre>\n</div>', paths


def _spec_of(campaign: Campaign, row: dict) -> tuple[RunSpec | None, str]:
    """The run of a row, resolved again from its index alone: a campaign of the
    one point, so that a large campaign is not expanded whole for a few replays."""
    shape = tuple(len(a.values) for a in campaign.axes)
    if not 0 <= row["index"] < campaign.n_runs:
        return None, f"index {row['index']} is beyond the campaign's {campaign.n_runs} points (changed since?)"
    point = np.unravel_index(row["index"], shape) if shape else ()
    one = replace(campaign, axes=tuple(Axis(a.path, (a.values[int(i)],)) for a, i in zip(campaign.axes, point)))
    try:
        spec = one.runs()[0]
    except UserError as err:  # a ConfigError: the code that resolves it changed since the run
        return None, f"{CAMPAIGN_NAME} no longer resolves this point: {err}"
    if spec.key != row["key"]:
        return None, (
            f"{CAMPAIGN_NAME} now gives this point the key {spec.key}: its values, "
            "or the version of hil, changed since the run"
        )
    return replace(spec, index=row["index"]), ""


def _write_replay(folder: Path, spec: RunSpec) -> list[Path]:
    try:
        import tomli_w
    except ImportError as err:
        raise UserError("the report needs tomli-w: pip install 'hil[sweep]'") from err
    folder.mkdir(parents=True, exist_ok=True)
    scenario, controller = folder / "scenario.toml", folder / "controller.toml"
    scenario.write_text(tomli_w.dumps(spec.scenario))
    controller.write_text(spec.controller)
    return [scenario, controller]


def _replay_command(scenario: Path, controller: Path) -> str:
    where = [shlex.quote(str(p.resolve())) for p in (scenario, controller)]
    return f"hil demo --in-process --scenario {where[0]} --config {where[1]}"


# -- HTML and images --------------------------------------------------------------


def _e(value) -> str:
    return html.escape(str(value), quote=True)


def _number(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    return f"{value:.4g}"


def _cell(value) -> str:
    if value is None:
        return "–"
    return _number(value) if isinstance(value, (int, float)) else str(value) or "(none)"


def _definitions(items: list[tuple[str, str]]) -> str:
    return "<dl>\n" + "\n".join(f"<dt>{_e(k)}</dt><dd>{_e(v)}</dd>" for k, v in items) + "\n</dl>"


def _html_table(head: list[str], rows: list[list]) -> str:
    lines = ["<table>", "<tr>" + "".join(f"<th>{_breakable(h)}</th>" for h in head) + "</tr>"]
    lines += ["<tr>" + "".join(f"<td>{_e(c)}</td>" for c in row) + "</tr>" for row in rows]
    return "\n".join([*lines, "</table>"])


def _breakable(name: str) -> str:
    """A column name that may wrap after its dots and underscores, not only where it has none."""
    return _e(name).replace("_", "_<wbr>").replace(".", ".<wbr>")


def _figure(path: Path, alt: str, caption: str) -> str:
    return f'<figure><img src="{_e(path.name)}" alt="{_e(alt)}"><figcaption>{_e(caption)}</figcaption></figure>'


_STYLE = """
body { font-family: sans-serif; margin: 2em; max-width: 110em; color: #222; }
dl { display: grid; grid-template-columns: max-content auto; gap: 0.2em 1em; }
dt { font-weight: bold; }
table { border-collapse: collapse; margin: 1em 0; font-size: 0.9em; }
th, td { border: 1px solid #bbb; padding: 0.2em 0.5em; text-align: left; vertical-align: top; }
th { background: #eee; }
figure { display: inline-block; margin: 0.5em; max-width: calc(100% - 1em); }
.wide { overflow-x: auto; }
img { max-width: 100%; }
figcaption { font-size: 0.85em; color: #555; }
pre.command { background: #f4f4f4; padding: 0.5em; white-space: pre-wrap; word-break: break-all; }
.warn { color: #a40; }
"""

# A headless browser reads the two counts off <body> to check that every image loaded.
_COUNT_IMAGES = """
window.addEventListener("load", function () {
  var images = document.images, loaded = 0;
  for (var i = 0; i < images.length; i++) {
    if (images[i].complete && images[i].naturalWidth > 0) loaded++;
  }
  document.body.dataset.images = images.length;
  document.body.dataset.imagesLoaded = loaded;
});
"""


def _page(title: str, body: str) -> str:
    return (
        f'<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n<title>{_e(title)}</title>\n'
        f"<style>{_STYLE}</style>\n</head>\n<body>\n{body}\n<script>{_COUNT_IMAGES}</script>\n</body>\n</html>\n"
    )


def _plain_text():
    """Labels as they are: an axis value with a ``$`` in it is text, not a formula for mathtext."""
    try:
        import matplotlib
    except ImportError as err:
        raise UserError("the report needs matplotlib: pip install 'hil[sweep]'") from err
    return matplotlib.rc_context({"text.parse_math": False})


def _figure_of(width_in: float, height_in: float):
    """A matplotlib figure outside pyplot: no global state, the Agg canvas for files."""
    try:
        from matplotlib.figure import Figure
    except ImportError as err:
        raise UserError("the report needs matplotlib: pip install 'hil[sweep]'") from err
    return Figure(figsize=(width_in, height_in), layout="constrained")


def _colormap(name: str, bad: str):
    import matplotlib

    return matplotlib.colormaps[name].with_extremes(bad=bad)  # a copy: the registered one stays as it is


def _save(fig, path: Path) -> None:
    fig.savefig(path, dpi=100)
