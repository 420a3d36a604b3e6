"""A campaign file: a base scenario and controller, axes to vary, criteria to
judge each run by, and a time limit per run. Expanded into one :class:`RunSpec`
per point of the axes' product, each fully resolved and checked before any run
starts, so that a bad value is an error naming its key and not a failed row
an hour in.

    name = "bends"
    time_limit_s = 120          # per run; a run past it is a row with its error
    seed = 1                    # of the random axes
    run = "closed_loop"         # or "empty": no simulation, for the engine's own cost
    told = "truth"              # what the controller knows of the plant: "truth", "nothing", "online", "identified"
                                # (also an axis: told = ["truth", "nothing"])

    [scenario]                  # `base` = a built-in name or a scenario file, then any scenario key
    base = "lane_change"
    duration_s = 20

    [controller]                # `file` = a controller configuration, then any of its keys
    mpc.preset = "B"

    [axes]                      # path = values; the runs are every combination
    "scenario.speed[0].speed_mps" = [10, 20, 30]                # a list
    "scenario.road[1].curvature_1pm" = {start = 0, stop = 0.004, num = 5}   # or {start, stop, step}
    "controller.mpc.u_max_rad" = {low = 0.005, high = 0.02, samples = 4}    # seeded uniform samples
    faults = ["", "loss@12+0.3:message=IMU"]                    # `hil demo --fault` syntax; "" is none
    a_lat = [0.0, 1.5, 3.0]                                     # a name without a dot: a variable

    [derived]                   # path = arithmetic of the variables (simpleeval), per run
    "scenario.road[1].curvature_1pm" = "a_lat / 30**2"

    [criteria]                  # name = a limit on one figure (hil/campaign/figures.py)
    lane = {figure = "max_eyL_error_m", max = 0.3}
    limits = {figure = "limit_violations", max = 0}

A path names a key of the scenario or of the controller's configuration,
dotted, with ``[i]`` for an element of a list (``road``, ``speed``,
``requests``, ``faults``). An axis named without a dot is a variable: it sets
no key itself, and the ``[derived]`` keys are computed from the variables, so
that one key can follow another (a bend's curvature from the speed and the
lateral acceleration it should ask for). What the controller starts from is
``told``: ``"truth"`` (the default) what ``hil demo`` gives the scenario (its
vehicle, look-ahead and latencies: the easy case, the reference); ``"nothing"``
the default configuration, as a user who knows nothing of the car has it,
with its online estimation off; ``"online"`` the same with it on (the
default configuration as it is); ``"identified"`` the default configuration
with what ``hil identify`` finds on a log of the identification drive (plant
scenario ``identification``) on the same car, driven first in the same run,
online estimation off. The ``[controller]`` table and the controller axes go
on top of that.
"""

from __future__ import annotations

import ast
import copy
import hashlib
import itertools
import json
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hil.campaign.figures import FIGURES
from hil.config.settings import config_from_dict, dump_config, load_config
from hil.tables import ConfigError, check_keys, load_toml
from hil.tools.pairing import controller_config_for
from plant.faults import parse_fault
from plant.scenario import load_scenario, scenario_from_dict, scenario_to_dict

RUN_KINDS = ("closed_loop", "empty")
#: What the controller is told of the plant (see the module's docstring).
TOLD = ("truth", "nothing", "online", "identified")
#: A product past this is a typo, not a campaign: each run resolved takes about
#: 3.5 KB and 0.5 ms before the first starts (README, "Campaigns").
MAX_RUNS = 1_000_000
MAX_TIME_LIMIT_S = 86_400.0
#: Axes that are neither a key nor a variable: the faults of a run, what its controller is told.
_SPECIAL_AXES = ("faults", "told")
_TOP = {"name", "time_limit_s", "seed", "run", "told", "scenario", "controller", "axes", "derived", "criteria"}
_FUNCTIONS = {"sqrt": math.sqrt, "min": min, "max": max, "abs": abs, "round": round}
_RANGE = {"start", "stop", "step", "num"}
_SAMPLES = {"low", "high", "samples"}
_PATH = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)")


@dataclass(frozen=True)
class Criterion:
    name: str
    figure: str
    min: float | None = None
    max: float | None = None

    def passes(self, value) -> bool:
        """A figure that does not apply to the run (None: no fault to detect) passes."""
        if value is None:
            return True
        v = float(value)
        if math.isnan(v):
            return False
        return (self.min is None or v >= self.min) and (self.max is None or v <= self.max)

    def describe(self) -> str:
        parts = [f">= {self.min:g}" if self.min is not None else "", f"<= {self.max:g}" if self.max is not None else ""]
        return f"{self.figure} " + " and ".join(p for p in parts if p)


def verdicts(criteria, ok: bool, figure_of) -> dict[str, bool]:
    """Each criterion's verdict on a run: only a run that finished (``ok``) can
    pass; ``figure_of(name)`` gives its figures."""
    return {c.name: ok and c.passes(figure_of(c.figure)) for c in criteria}


@dataclass(frozen=True)
class Axis:
    path: str
    values: tuple

    @property
    def column(self) -> str:
        return f"axis.{self.path}"


@dataclass(frozen=True)
class RunSpec:
    """One run, resolved: what a worker needs, and the key it is known by."""

    index: int
    key: str
    axes: dict  #: axis path -> the value of this run
    scenario: dict  #: every key (plant.scenario.scenario_to_dict)
    controller: str  #: the configuration file's text (dump_config)
    kind: str
    time_limit_s: float
    told: str = "truth"  #: "identified": the worker identifies the car first, on top of ``controller``


@dataclass(frozen=True)
class Campaign:
    name: str
    time_limit_s: float
    seed: int
    kind: str
    scenario: dict
    controller: dict
    axes: tuple[Axis, ...]
    derived: dict  #: path -> expression of the variables
    criteria: tuple[Criterion, ...]
    told: str = "truth"
    source: str = field(default="", compare=False)  #: the file's text, kept with the results
    base_dir: Path = field(default=Path("."), compare=False)  #: where its relative paths start

    @property
    def n_runs(self) -> int:
        return math.prod(len(a.values) for a in self.axes)

    def runs(self) -> list[RunSpec]:
        """Every run, in the order of the axes' product (the last axis fastest)."""
        version = package_version()
        derived: dict[str, dict] = {}  # scenario key -> its controller table, made once
        out = []
        for index, point in enumerate(itertools.product(*(a.values for a in self.axes))):
            values = dict(zip((a.path for a in self.axes), point))
            out.append(self._resolve(index, values, version, derived))
        return out

    def _resolve(self, index: int, values: dict, version: str, derived: dict) -> RunSpec:
        scenario_doc = copy.deepcopy(self.scenario)
        controller_doc: dict = {}
        where = ", ".join(f"{p} = {_show(v)}" for p, v in values.items()) or "the base"
        variables = {p: v for p, v in values.items() if _is_variable(p)}
        settings = {p: v for p, v in values.items() if not _is_variable(p)}
        told_here = settings.pop("told", self.told)
        for path, expression in self.derived.items():
            settings[path] = _evaluate(path, expression, variables, where)
        for path, value in settings.items():
            if path == "faults":
                scenario_doc["faults"] = _faults(value, path)
                continue
            root, keys = _split(path)
            set_path(scenario_doc if root == "scenario" else controller_doc, keys, copy.deepcopy(value), path)
        try:
            scenario = scenario_from_dict(scenario_doc, self.scenario.get("name", "campaign"))
        except ConfigError as err:
            raise ConfigError(f"scenario at {where}: {err}") from None
        resolved = scenario_to_dict(scenario)
        if told_here == "truth":
            s_key = json.dumps(resolved, sort_keys=True)
            if s_key not in derived:
                derived[s_key] = tomllib.loads(dump_config(controller_config_for(scenario)))
            told = derived[s_key]
        elif told_here == "online":
            told = {}  # the defaults, which learn the latencies on the way
        else:
            told = {"adaptation": {"enabled": False}}  # the defaults (and what is identified), learning nothing
        doc = deep_merge(deep_merge(told, self.controller), controller_doc)
        try:
            config = config_from_dict(doc)
        except ConfigError as err:
            raise ConfigError(f"controller at {where}: {err}") from None
        text = dump_config(config)
        what = {"scenario": resolved, "controller": text, "version": version, "run": self.kind}
        if told_here != "truth":  # told = truth adds nothing: a campaign without told has the same keys
            what["told"] = told_here
        digest = hashlib.sha256(json.dumps(what).encode()).hexdigest()[:16]
        return RunSpec(index, digest, values, resolved, text, self.kind, self.time_limit_s, told_here)


def package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("hil")
    except PackageNotFoundError:  # a source tree on PYTHONPATH
        return "0+unknown"


def load_campaign(path: str | Path, base_dir: Path | None = None) -> Campaign:
    """A campaign file; its relative paths start at ``base_dir`` (default: the file's folder)."""
    from dataclasses import replace

    path = Path(path)
    base = (base_dir or path.parent).resolve()
    campaign = load_toml(path, lambda doc: campaign_from_dict(doc, base, path.stem))
    return replace(campaign, source=path.read_text(), base_dir=base)


def campaign_from_dict(doc: dict, base_dir: Path = Path("."), default_name: str = "campaign") -> Campaign:
    check_keys(doc, _TOP, "")
    name = doc.get("name", default_name)
    if not isinstance(name, str) or not name:
        raise ConfigError(f"name must be a non-empty string, got {name!r}")
    time_limit_s = _number(doc.get("time_limit_s", 600.0), "time_limit_s", 0.0, MAX_TIME_LIMIT_S, open_low=True)
    seed = doc.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"seed must be an integer >= 0, got {seed!r}")
    kind = doc.get("run", "closed_loop")
    if kind not in RUN_KINDS:
        raise ConfigError(f"run must be one of {', '.join(RUN_KINDS)}, got {kind!r}")
    told = doc.get("told", "truth")
    if told not in TOLD:
        raise ConfigError(f"told must be one of {', '.join(TOLD)}, got {told!r}")
    scenario = _base_scenario(_table(doc.get("scenario", {}), "scenario"), base_dir)
    controller = _base_controller(_table(doc.get("controller", {}), "controller"), base_dir)
    rng = np.random.default_rng(seed)
    axes = tuple(_axis(p, v, rng) for p, v in _flatten(_table(doc.get("axes", {}), "axes"), "").items())
    derived = _derived(_table(doc.get("derived", {}), "derived"), axes)
    criteria = tuple(_criterion(n, v) for n, v in _table(doc.get("criteria", {}), "criteria").items())
    campaign = Campaign(name, time_limit_s, seed, kind, scenario, controller, axes, derived, criteria, told)
    if campaign.n_runs > MAX_RUNS:
        raise ConfigError(f"the axes make {campaign.n_runs} runs, more than {MAX_RUNS}")
    # Each value of each axis, the other axes at their first: an error names the axis and the value.
    first = {a.path: a.values[0] for a in axes}
    for axis in axes:
        for value in axis.values:
            campaign._resolve(0, {**first, axis.path: value}, "", {})
    return campaign


# -- the parts --------------------------------------------------------------------


def _table(value, where: str) -> dict:
    if not isinstance(value, dict):
        raise ConfigError(f"{where} must be a table")
    return value


def _number(value, where: str, lo: float, hi: float, open_low: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{where} must be a finite number, got {value!r}")
    if value > hi or value < lo or (open_low and value == lo):
        raise ConfigError(f"{where} must be in {'(' if open_low else '['}{lo:g}, {hi:g}], got {value!r}")
    return float(value)


def _base_scenario(table: dict, base_dir: Path) -> dict:
    table = dict(table)
    base = table.pop("base", "lane_change")
    if not isinstance(base, str):
        raise ConfigError(f"scenario.base must be a built-in name or a file, got {base!r}")
    if base.endswith(".toml") and not Path(base).is_absolute():
        base = str(base_dir / base)
    try:
        doc = scenario_to_dict(load_scenario(base))
    except ConfigError as err:
        raise ConfigError(f"scenario.base: {err}") from None
    except Exception as err:  # UserError for an unknown name
        raise ConfigError(f"scenario.base: {err}") from None
    doc = deep_merge(doc, table)
    try:
        scenario_from_dict(doc, doc["name"])
    except ConfigError as err:
        raise ConfigError(f"scenario: {err}") from None
    return doc


def _base_controller(table: dict, base_dir: Path) -> dict:
    table = dict(table)
    file = table.pop("file", None)
    doc: dict = {}
    if file is not None:
        if not isinstance(file, str):
            raise ConfigError(f"controller.file must be a path, got {file!r}")
        path = Path(file) if Path(file).is_absolute() else base_dir / file
        doc = tomllib.loads(dump_config(load_config(path)))
    doc = deep_merge(doc, table)
    try:
        config_from_dict(doc)
    except ConfigError as err:
        raise ConfigError(f"controller: {err}") from None
    return doc


def _flatten(table: dict, prefix: str) -> dict:
    """TOML's dotted keys nest (``scenario.eps.tau_s = [...]``): the axes are the
    leaves, a list or a range/samples table."""
    out = {}
    for k, v in table.items():
        path = f"{prefix}.{k}" if prefix else k
        found = (
            _flatten(v, path) if isinstance(v, dict) and not (set(v) & (_RANGE | _SAMPLES | {"values"})) else {path: v}
        )
        for p, spec in found.items():
            if p in out:  # "a.b" = [...] and a.b = [...] are two keys to TOML, one path to us
                raise ConfigError(f"axes.{p} is given twice (once as a quoted key, once dotted)")
            out[p] = spec
    return out


def _axis(path: str, spec, rng: np.random.Generator) -> Axis:
    where = f"axes.{path}"
    if path not in _SPECIAL_AXES and not _is_variable(path):
        _split(path)  # names a scenario or controller key, well formed
    elif _is_variable(path) and not path.isidentifier():
        raise ConfigError(f"{where}: a variable's name is a plain identifier")
    if isinstance(spec, list):
        values = spec
    elif isinstance(spec, dict) and "values" in spec:
        check_keys(spec, {"values"}, where)
        values = spec["values"]
        if not isinstance(values, list):
            raise ConfigError(f"{where}.values must be a list")
    elif isinstance(spec, dict) and set(spec) & _RANGE:
        values = _range(spec, where)
    elif isinstance(spec, dict) and set(spec) & _SAMPLES:
        values = _samples(spec, where, rng)
    else:
        raise ConfigError(
            f"{where} must be a list, {{start, stop, step}}, {{start, stop, num}} or {{low, high, samples}}"
        )
    if not values:
        raise ConfigError(f"{where} has no values")
    if path == "told":
        for value in values:
            if value not in TOLD:
                raise ConfigError(f"{where}: each value must be one of {', '.join(TOLD)}, got {value!r}")
    return Axis(path, tuple(values))


def _is_variable(path: str) -> bool:
    return "." not in path and path not in _SPECIAL_AXES


def _derived(table: dict, axes: tuple[Axis, ...]) -> dict:
    paths = {a.path for a in axes}
    used: set[str] = set()
    for path, expression in table.items():
        if not isinstance(expression, str):
            raise ConfigError(f"derived.{path} must be an expression in a string, got {expression!r}")
        if path in _SPECIAL_AXES or _is_variable(path):
            raise ConfigError(f"derived.{path}: a derived key is a scenario. or controller. path")
        _split(path)
        if path in paths:
            raise ConfigError(f"derived.{path} is an axis too: one or the other")
        try:
            used |= {n.id for n in ast.walk(ast.parse(expression, mode="eval")) if isinstance(n, ast.Name)}
        except (SyntaxError, RecursionError, ValueError, MemoryError) as err:
            raise ConfigError(
                f"derived.{path} = {expression[:80]!r}: not an expression ({type(err).__name__})"
            ) from None
    for axis in axes:  # its values would all make the same run
        if _is_variable(axis.path) and axis.path not in used:
            raise ConfigError(f"axes.{axis.path} is a variable no [derived] key uses: it would change nothing")
    return dict(table)


def _evaluate(path: str, expression: str, variables: dict, where: str):
    from simpleeval import simple_eval

    try:
        value = simple_eval(expression, names=variables, functions=_FUNCTIONS)
        finite = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    except (Exception, RecursionError) as err:  # whatever the expression does wrong is the file's mistake
        raise ConfigError(f"derived.{path} = {expression!r} at {where}: {type(err).__name__}: {err}") from None
    if not finite:
        raise ConfigError(f"derived.{path} = {expression!r} at {where} is {value!r}, not a finite number")
    return value


def _range(spec: dict, where: str) -> list:
    check_keys(spec, _RANGE, where)
    if "start" not in spec or "stop" not in spec or ("step" in spec) == ("num" in spec):
        raise ConfigError(f"{where} needs start, stop and one of step or num")
    start, stop = (_number(spec[k], f"{where}.{k}", -1e12, 1e12) for k in ("start", "stop"))
    integers = all(isinstance(spec[k], int) for k in spec)
    if "num" in spec:
        num = spec["num"]
        if isinstance(num, bool) or not isinstance(num, int) or not 1 <= num <= MAX_RUNS:
            raise ConfigError(f"{where}.num must be an integer in 1..{MAX_RUNS}, got {num!r}")
        values = np.linspace(start, stop, num)
        integers = integers and bool(np.all(values == np.round(values)))
    else:
        step = _number(spec["step"], f"{where}.step", -1e12, 1e12)
        if step == 0 or (stop - start) / step < 0:
            raise ConfigError(f"{where}.step must be non-zero and go from start towards stop")
        count = (stop - start) / step + 1e-9
        if count >= MAX_RUNS:
            raise ConfigError(f"{where} has more than {MAX_RUNS} values")
        n = math.floor(count) + 1  # stop included when a step lands on it
        values = start + step * np.arange(n)
    if integers:
        return [int(round(v)) for v in values]
    return [round(float(v), 12) for v in values]  # 0.1 * 3 is 0.30000000000000004


def _samples(spec: dict, where: str, rng: np.random.Generator) -> list:
    check_keys(spec, _SAMPLES, where)
    if set(spec) != _SAMPLES:
        raise ConfigError(f"{where} needs low, high and samples")
    low, high = (_number(spec[k], f"{where}.{k}", -1e12, 1e12) for k in ("low", "high"))
    n = spec["samples"]
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_RUNS:
        raise ConfigError(f"{where}.samples must be an integer in 1..{MAX_RUNS}, got {n!r}")
    if low > high:
        raise ConfigError(f"{where}: low must not be above high")
    if isinstance(spec["low"], int) and isinstance(spec["high"], int):
        return [int(v) for v in rng.integers(spec["low"], spec["high"], n, endpoint=True)]
    return [float(v) for v in rng.uniform(low, high, n)]


def _criterion(name: str, spec) -> Criterion:
    where = f"criteria.{name}"
    if not isinstance(spec, dict):
        raise ConfigError(f"{where} must be a table {{figure, min and/or max}}")
    check_keys(spec, {"figure", "min", "max"}, where)
    figure = spec.get("figure")
    if not isinstance(figure, str) or figure not in FIGURES:
        raise ConfigError(f"{where}.figure must be one of {', '.join(FIGURES)}, got {figure!r}")
    if "min" not in spec and "max" not in spec:
        raise ConfigError(f"{where} needs min or max")
    lo = _number(spec["min"], f"{where}.min", -math.inf, math.inf) if "min" in spec else None
    hi = _number(spec["max"], f"{where}.max", -math.inf, math.inf) if "max" in spec else None
    if lo is not None and hi is not None and lo > hi:
        raise ConfigError(f"{where}: min is above max")
    return Criterion(name, figure, lo, hi)


def _faults(value, where: str) -> list[dict]:
    specs = value if isinstance(value, list) else [value]
    faults = []
    for spec in specs:
        if not isinstance(spec, str):
            raise ConfigError(f"axes.{where}: a value is a fault as `hil demo --fault` takes it, got {spec!r}")
        if spec.strip() in ("", "none"):
            continue
        try:
            fault = parse_fault(spec)
        except Exception as err:
            raise ConfigError(f"axes.{where}: {spec!r}: {err}") from None
        faults.append({k: v for k, v in vars(fault).items() if v is not None})
    return faults


def _split(path: str) -> tuple[str, list]:
    """``scenario.road[1].curvature_1pm`` -> ("scenario", ["road", 1, "curvature_1pm"])."""
    parts = path.split(".")
    if parts[0] not in ("scenario", "controller") or len(parts) < 2:
        raise ConfigError(f"axes.{path}: a path starts with scenario. or controller. (or is faults)")
    keys: list = []
    for part in parts[1:]:
        m = _PATH.fullmatch(part)
        if m is None:
            raise ConfigError(f"axes.{path}: {part!r} is not a key or key[index]")
        keys.append(m.group(1))
        keys += [int(i) for i in re.findall(r"\[(\d+)\]", m.group(2))]
    return parts[0], keys


def set_path(doc: dict, keys: list, value, path: str) -> None:
    """Set ``doc[k0][k1]...`` to ``value``, making tables on the way; a list
    index must exist in the base."""
    node = doc
    for i, k in enumerate(keys):
        last = i == len(keys) - 1
        if isinstance(k, int):
            if not isinstance(node, list) or k >= len(node):
                have = len(node) if isinstance(node, list) else "no"
                raise ConfigError(f"axes.{path}: index [{k}] is not in the base ({have} elements)")
        elif not isinstance(node, dict):
            raise ConfigError(f"axes.{path}: {k!r} is not in a table")
        if last:
            node[k] = value
        else:
            if isinstance(k, str) and k not in node:
                node[k] = [] if isinstance(keys[i + 1], int) else {}
            node = node[k]


def deep_merge(base: dict, top: dict) -> dict:
    """``top`` over ``base``: tables merge, every other value replaces."""
    out = copy.deepcopy(base)
    for k, v in top.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _show(value) -> str:
    return value if isinstance(value, str) else json.dumps(value)
