"""The controller's configuration: one TOML file, one frozen, typed object.

Every table and key is checked: an unknown key, a wrong type or a bad value is a
:class:`ConfigError` that names the key (``mpc.np1``). A missing key takes its
default. The ``[bus]`` table follows python-can's own conventions: its keys are
the keyword arguments of ``can.Bus`` (``interface``, ``channel``, ``bitrate``,
...); without it python-can's own configuration applies (``CAN_INTERFACE`` and
``CAN_CHANNEL`` in the environment, or ``~/can.ini``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.control.adaptation import AdaptationConfig
from hil.control.estimator import EstimatorConfig
from hil.control.mpc import MpcConfig
from hil.control.prediction import Horizon
from hil.control.presets import DEFAULT_PRESET, PAPER_LOOKAHEAD_M, PRESETS
from hil.control.qp import SolverSettings
from hil.control.vehicle import SEDAN, VehicleParams
from hil.inputs.validity import ValidityConfig
from hil.tables import Bound, ConfigError, changed_keys, check_bounds, kinds_of, load_toml, toml_value
from hil.tables import build as _build
from hil.tables import check_keys as _check_keys
from hil.tables import typed as _typed
from hil.wire.matrix import DEFAULT_DBC


@dataclass(frozen=True)
class TimingConfig:
    """Cycle timing of the service."""

    period_ms: float = 10.0  #: the camera period Tc
    #: With no camera frame this long after the last tick, the timer ticks
    #: instead, so that a command (or the safe behaviour) still goes out.
    camera_late_ms: float = 12.0
    #: A cycle's EPS_CMD must be out this long after the cycle started; if the
    #: cycle is not done by then, the service sends the fallback (the next step
    #: of the last plan) and counts a deadline miss.
    deadline_ms: float = 8.0
    #: Speeds at which the MPC is built at start-up; the loop picks the nearest.
    speed_min_mps: float = 5.0
    speed_max_mps: float = 40.0
    speed_step_mps: float = 1.0
    #: Cycles of valid inputs (READY) before steering may start.
    ready_cycles: int = 10
    #: Cycles to hold the last request when inputs are lost, before ramping out.
    hold_cycles: int = 5

    def __post_init__(self) -> None:
        check_bounds(self, TIMING_BOUNDS, "timing")
        if not self.period_ms < self.camera_late_ms <= 2 * self.period_ms:
            raise ConfigError(
                "timing.camera_late_ms must be longer than timing.period_ms and at most twice it "
                f"(a later timer tick delays the reaction to a lost camera), got {self.camera_late_ms!r}"
            )
        if not self.deadline_ms <= self.period_ms:
            raise ConfigError("timing.deadline_ms must be at most timing.period_ms")
        if not self.speed_min_mps < self.speed_max_mps:
            raise ConfigError("timing.speed_min_mps must be below timing.speed_max_mps")
        if self.speed_step_mps > 0.2 * self.speed_min_mps:
            raise ConfigError(
                "timing.speed_step_mps must be at most a fifth of timing.speed_min_mps "
                f"({0.2 * self.speed_min_mps:g}), so that the nearest grid point is never more than 10 % off "
                f"the speed, got {self.speed_step_mps!r}"
            )
        if (self.speed_max_mps - self.speed_min_mps) / self.speed_step_mps > 200:
            raise ConfigError("timing: the speed grid would have more than 200 points")


TIMING_BOUNDS = {
    "period_ms": Bound(1.0, 100.0, "the camera period; it must also equal CAM_LANE's cycle time in the DBC"),
    "camera_late_ms": Bound(1.0, 200.0, "ms"),
    "deadline_ms": Bound(0.5, 100.0, "ms after the cycle starts"),
    "speed_min_mps": Bound(2.0, 30.0, "below it the controller does not steer"),
    "speed_max_mps": Bound(5.0, 60.0, "above it the controller does not steer"),
    "speed_step_mps": Bound(0.1, 6.0, "m/s between the models of the speed schedule"),
    "ready_cycles": Bound(3, 1000, "the filter needs a few periods to reconstruct de_y/dt", integer=True),
    "hold_cycles": Bound(0, 50, "holding a request longer than 0.5 s steers blind", integer=True),
}


@dataclass(frozen=True)
class RealtimeConfig:
    priority: int = 0  #: SCHED_FIFO priority 1..99; 0 leaves the scheduler alone
    cpus: tuple[int, ...] = ()  #: CPUs to pin the process to; empty: all
    lock_memory: bool = False  #: mlockall(), so no page of the loop is ever swapped or faulted in late

    def __post_init__(self) -> None:
        check_bounds(self, REALTIME_BOUNDS, "realtime")


REALTIME_BOUNDS = {
    "priority": Bound(0, 99, "SCHED_FIFO priorities", integer=True),
    "cpus": Bound(0, 4095, "CPU numbers", integer=True),
}


@dataclass(frozen=True)
class CheckConfig:
    """The stability check of ``hil check``, which ``hil run`` makes at start-up."""

    #: Start even where the check fails (a WARNING at every start): for a
    #: configuration being developed, never for a car on a road.
    allow_failing: bool = False


@dataclass(frozen=True)
class SecocConfig:
    """Authenticated frames (``dbc/hil_secoc.dbc``): both files are required
    with an authenticated matrix and refused without one."""

    #: TOML ``[keys]`` of 128-bit keys by message; only the owner may read it.
    key_file: Path | None = None
    #: Where the controller reserves the freshness values of EPS_CMD (written at start-up).
    freshness_file: Path | None = None

    def __post_init__(self) -> None:
        if (self.key_file is None) != (self.freshness_file is None):
            raise ConfigError("secoc.key_file and secoc.freshness_file go together")


@dataclass(frozen=True)
class ControllerConfig:
    bus: dict[str, Any] | None = None  #: keyword arguments of ``can.Bus``; None: python-can's own config
    dbc: Path = DEFAULT_DBC
    vehicle: VehicleParams = SEDAN
    lookahead_m: float = PAPER_LOOKAHEAD_M
    mpc: MpcConfig = PRESETS[DEFAULT_PRESET]
    validity: ValidityConfig = ValidityConfig()
    estimator: EstimatorConfig = EstimatorConfig()
    adaptation: AdaptationConfig = AdaptationConfig()
    timing: TimingConfig = TimingConfig()
    realtime: RealtimeConfig = RealtimeConfig()
    check: CheckConfig = CheckConfig()
    secoc: SecocConfig = SecocConfig()
    log_level: str = "info"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lookahead_m) and 0 <= self.lookahead_m <= 50):
            raise ConfigError(f"lookahead_m must be in 0..50 m, got {self.lookahead_m!r}")
        if abs(self.mpc.dt_s * 1e3 - self.timing.period_ms) > 1e-9:
            raise ConfigError("mpc.dt_s must equal timing.period_ms")
        if self.log_level not in ("debug", "info", "warning", "error"):
            raise ConfigError(f"log_level must be debug, info, warning or error, got {self.log_level!r}")


# Each table's keys come from its dataclass's fields: declared once.
_VEHICLE_KINDS = kinds_of(VehicleParams)
_VALIDITY_KINDS = kinds_of(ValidityConfig)
_ESTIMATOR_KINDS = kinds_of(EstimatorConfig)
_ADAPTATION_KINDS = {**kinds_of(AdaptationConfig, skip=("state_file",)), "state_file": str}
_TIMING_KINDS = kinds_of(TimingConfig)
_SOLVER_KINDS = kinds_of(SolverSettings, skip=("compute_timings",))  # CTRL_STATUS needs the timings
_HORIZON_KINDS = kinds_of(Horizon)
_MPC_KINDS = {
    "preset": str,
    **_HORIZON_KINDS,
    **kinds_of(MpcConfig, skip=("horizon", "dt_s", "solver")),  # dt_s is timing.period_ms
    "solver": dict,
}
_REALTIME_KINDS = kinds_of(RealtimeConfig)
_CHECK_KINDS = kinds_of(CheckConfig)
_TABLES = {
    "vehicle": _VEHICLE_KINDS,
    "mpc": _MPC_KINDS,
    "mpc.solver": _SOLVER_KINDS,
    "validity": _VALIDITY_KINDS,
    "estimator": _ESTIMATOR_KINDS,
    "adaptation": _ADAPTATION_KINDS,
    "timing": _TIMING_KINDS,
    "realtime": _REALTIME_KINDS,
    "check": _CHECK_KINDS,
}
_TOP_KINDS = {"dbc": str, "lookahead_m": float, "log_level": str}
_SECOC_KEYS = {"key_file": str, "freshness_file": str}
_TOP_KEYS = {*_TOP_KINDS, "bus", "secoc", *(t for t in _TABLES if "." not in t)}
_BUS_VALUE_TYPES = (str, int, float, bool)


def _mpc(table: dict, period_ms: float) -> MpcConfig:
    if not isinstance(table, dict):
        raise ConfigError("mpc must be a table")
    if "du_max_rad" in table:  # the paper's notation, and this file's before the rate was physical
        raise ConfigError("mpc.du_max_rad is now mpc.rate_max_rps, in rad/s: du_max_rad divided by the period")
    _check_keys(table, _MPC_KINDS, "mpc")
    preset = table.get("preset", DEFAULT_PRESET)
    if preset not in PRESETS:
        raise ConfigError(f"mpc.preset must be one of {', '.join(PRESETS)}, got {preset!r}")
    base = PRESETS[preset]
    horizon = base.horizon
    if any(k in table for k in ("np1", "np2", "nn")):
        try:
            horizon = Horizon(
                _typed(table.get("np1", horizon.np1), int, "mpc.np1"),
                _typed(table.get("np2", horizon.np2), int, "mpc.np2"),
                _typed(table.get("nn", horizon.nn), int, "mpc.nn"),
            )
        except ConfigError:
            raise
        except ValueError as err:
            raise ConfigError(f"[mpc] {err}") from err
    solver = base.solver
    if "solver" in table:
        solver = _build(SolverSettings, table["solver"], "mpc.solver", _SOLVER_KINDS, base=solver)
    values = {
        k: _typed(v, _MPC_KINDS[k], f"mpc.{k}")
        for k, v in table.items()
        if k not in ("preset", "np1", "np2", "nn", "solver")
    }
    try:
        return dataclasses.replace(base, horizon=horizon, solver=solver, dt_s=period_ms / 1e3, **values)
    except ConfigError:
        raise
    except ValueError as err:
        raise ConfigError(f"[mpc] {err}") from err


def _path(value, where: str, base_dir: Path) -> Path:
    path = Path(_typed(value, str, where))
    return path if path.is_absolute() else base_dir / path


def _secoc(table, base_dir: Path) -> SecocConfig:
    if not isinstance(table, dict):
        raise ConfigError("secoc must be a table")
    _check_keys(table, _SECOC_KEYS, "secoc")
    return SecocConfig(**{k: _path(v, f"secoc.{k}", base_dir) for k, v in table.items()})


def _adaptation(table, base_dir: Path) -> AdaptationConfig:
    if not isinstance(table, dict):
        raise ConfigError("adaptation must be a table")
    table = dict(table)
    state_file = table.pop("state_file", None)
    config = _build(AdaptationConfig, table, "adaptation", _ADAPTATION_KINDS)
    if state_file is None:
        return config
    return dataclasses.replace(config, state_file=_path(state_file, "adaptation.state_file", base_dir))


def config_from_dict(doc: dict, base_dir: Path = Path(".")) -> ControllerConfig:
    _check_keys(doc, _TOP_KEYS, "")
    timing = _build(TimingConfig, doc.get("timing", {}), "timing", _TIMING_KINDS)
    bus = doc.get("bus")
    if bus is not None:
        if not isinstance(bus, dict):
            raise ConfigError("bus must be a table of can.Bus arguments")
        for k, v in bus.items():
            if not isinstance(v, _BUS_VALUE_TYPES):
                raise ConfigError(f"bus.{k} must be a string, number or boolean, got {v!r}")
    dbc = doc.get("dbc")
    dbc_path = DEFAULT_DBC if dbc is None else _path(dbc, "dbc", base_dir)
    try:
        return ControllerConfig(
            bus=dict(bus) if bus is not None else None,
            dbc=dbc_path,
            vehicle=_build(VehicleParams, doc.get("vehicle", {}), "vehicle", _VEHICLE_KINDS, base=SEDAN),
            lookahead_m=_typed(doc.get("lookahead_m", PAPER_LOOKAHEAD_M), float, "lookahead_m"),
            mpc=_mpc(doc.get("mpc", {}), timing.period_ms),
            validity=_build(ValidityConfig, doc.get("validity", {}), "validity", _VALIDITY_KINDS),
            estimator=_build(EstimatorConfig, doc.get("estimator", {}), "estimator", _ESTIMATOR_KINDS),
            adaptation=_adaptation(doc.get("adaptation", {}), base_dir),
            timing=timing,
            realtime=_build(RealtimeConfig, doc.get("realtime", {}), "realtime", _REALTIME_KINDS),
            check=_build(CheckConfig, doc.get("check", {}), "check", _CHECK_KINDS),
            secoc=_secoc(doc.get("secoc", {}), base_dir),
            log_level=_typed(doc.get("log_level", "info"), str, "log_level"),
        )
    except ConfigError:
        raise
    except ValueError as err:
        raise ConfigError(str(err)) from err


def load_config(path: str | Path) -> ControllerConfig:
    path = Path(path)
    return load_toml(path, lambda doc: config_from_dict(doc, base_dir=path.parent))


def config_keys() -> dict[str, set[str]]:
    """Every key of the configuration file, by table ("" for the top level;
    ``bus`` takes python-can's own keys)."""
    return {
        "": set(_TOP_KINDS),
        **{table: set(kinds) - {"solver"} for table, kinds in _TABLES.items()},
        "secoc": set(_SECOC_KEYS),
    }


def _mpc_keys(mpc: MpcConfig) -> dict[str, Any]:
    """The ``[mpc]`` table of ``mpc``: the preset it differs least from (named
    unless it is the default), and the keys that differ from that preset, so
    that a file made from preset A with an override stays "A plus that
    override" (a campaign that then sets another preset gets that preset, not
    A's values written out against the default)."""
    value_keys = set(_MPC_KINDS) - {"preset", "solver", *_HORIZON_KINDS}

    def changed(base: MpcConfig) -> dict[str, Any]:
        return {
            **changed_keys(mpc.horizon, base.horizon, _HORIZON_KINDS),
            **changed_keys(mpc, base, value_keys),
        }

    name = min(PRESETS, key=lambda n: (len(changed(PRESETS[n])), n != DEFAULT_PRESET))
    return {**({"preset": name} if name != DEFAULT_PRESET else {}), **changed(PRESETS[name])}


def dump_config(config: ControllerConfig) -> str:
    """``config`` as a file for ``hil run --config``: every key that differs
    from the defaults (the mpc table: from the default preset), so that loading it
    gives ``config`` again."""
    default = ControllerConfig()
    lines = [f"{k} = {toml_value(v)}" for k, v in changed_keys(config, default, ("lookahead_m", "log_level")).items()]
    if config.dbc != default.dbc:
        lines.append(f"dbc = {toml_value(str(config.dbc))}")
    if config.bus is not None:
        lines += ["", "[bus]", *(f"{k} = {toml_value(v)}" for k, v in config.bus.items())]
    if config.secoc.key_file is not None:
        lines += ["", "[secoc]", f"key_file = {toml_value(str(config.secoc.key_file))}",
                  f"freshness_file = {toml_value(str(config.secoc.freshness_file))}"]  # fmt: skip
    tables = {
        "vehicle": changed_keys(config.vehicle, default.vehicle, _VEHICLE_KINDS),
        "mpc": _mpc_keys(config.mpc),
        "mpc.solver": changed_keys(config.mpc.solver, default.mpc.solver, _SOLVER_KINDS),
        "validity": changed_keys(config.validity, default.validity, _VALIDITY_KINDS),
        "estimator": changed_keys(config.estimator, default.estimator, _ESTIMATOR_KINDS),
        "adaptation": {
            **changed_keys(config.adaptation, default.adaptation, set(_ADAPTATION_KINDS) - {"state_file"}),
            **({"state_file": str(config.adaptation.state_file)} if config.adaptation.state_file is not None else {}),
        },
        "timing": changed_keys(config.timing, default.timing, _TIMING_KINDS),
        "realtime": changed_keys(config.realtime, default.realtime, _REALTIME_KINDS),
        "check": changed_keys(config.check, default.check, _CHECK_KINDS),
    }
    for table, values in tables.items():
        if values:
            lines += ["", f"[{table}]", *(f"{k} = {toml_value(v)}" for k, v in values.items())]
    return "\n".join(lines) + "\n"
