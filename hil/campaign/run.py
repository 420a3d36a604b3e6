"""One campaign run, where a worker runs it: the closed loop through the real
codec and controller, lock-step in this process (what ``hil demo
--in-process`` does), deterministic for its seed. Whatever happens, the
answer is one row: a run that raises or passes its time limit says so in
``status`` and ``error`` and never takes the campaign down."""

from __future__ import annotations

import threading
import time
import tomllib
import traceback
import uuid

from hil.campaign.figures import controller_figures, figures_of
from hil.campaign.spec import RunSpec
from hil.config.settings import config_from_dict
from hil.tools.pairing import run_pair
from plant.scenario import scenario_from_dict

OK, ERROR, TIMEOUT = "ok", "error", "timeout"


def run_one(spec: RunSpec) -> dict:
    """``{"key", "status", "error", "figures"}`` of one run."""
    t0 = time.perf_counter()
    try:
        status, error, figures = _RUNS[spec.kind](spec)
    except Exception as err:  # the row says what went wrong, and where
        where = traceback.extract_tb(err.__traceback__)[-1]
        status, error, figures = ERROR, f"{type(err).__name__}: {err} ({where.filename}:{where.lineno})", {}
    figures["wall_s"] = time.perf_counter() - t0
    return {"key": spec.key, "status": status, "error": error, "figures": figures}


def _closed_loop(spec: RunSpec) -> tuple[str, str, dict]:
    scenario = scenario_from_dict(spec.scenario, spec.scenario["name"])
    config = config_from_dict(tomllib.loads(spec.controller))
    identified = {}
    if spec.told == "identified":
        config, identified = identified_config(scenario, config, f"sweep-id-{spec.key}-{uuid.uuid4().hex[:8]}")
    stop = threading.Event()
    timer = threading.Timer(spec.time_limit_s, stop.set)
    timer.daemon = True
    timer.start()
    try:
        # A channel of its own: python-can's virtual channels are shared by the whole process.
        channel = f"sweep-{spec.key}-{uuid.uuid4().hex[:8]}"
        summary, emulator, service = run_pair(
            scenario,
            channel,
            keep_series=False,
            config=config,
            stop=stop,
        )
    finally:
        timer.cancel()
    figures = figures_of(summary, emulator.record, emulator.k) | controller_figures(service.controller) | identified
    if stop.is_set() and not emulator.done:
        done = f"{emulator.k} of {emulator.n_steps} steps"
        return TIMEOUT, f"passed its time limit of {spec.time_limit_s:g} s after {done}", figures
    return OK, "", figures


def identified_config(scenario, config, channel: str):
    """``config`` with what ``hil identify`` finds on a log of the
    identification drive of ``scenario``'s car (its plant, vehicle, scale,
    sensors and EPS), steered by ``config``, as its snippet writes it (the
    latencies and the steering offset; the car at the understeer measured
    is written commented out, so not applied); and
    the figures of that. What the drive cannot give, ``config``'s stays."""
    import tempfile
    import tomllib
    from dataclasses import replace
    from pathlib import Path

    from hil.config.settings import config_from_dict, dump_config
    from hil.tools.identify import identify, read_drive, toml_snippet
    from hil.wire.matrix import CanMatrix
    from plant.scenario import BUILTIN

    drive = replace(
        BUILTIN["identification"],
        name=f"{scenario.name}-identification",
        model=scenario.model,
        vehicle=scenario.vehicle,
        vehicle_scale=scenario.vehicle_scale,
        lookahead_m=scenario.lookahead_m,
        camera=scenario.camera,
        imu=scenario.imu,
        eps=scenario.eps,
        seed=scenario.seed + 1,
    )
    with tempfile.TemporaryDirectory(prefix="hil-identify-") as work:
        log = Path(work) / "drive.log"
        run_pair(drive, channel, keep_series=False, log_path=log, config=config)
        result = identify(read_drive(log, CanMatrix(config.dbc)), config.vehicle, config.timing.period_ms / 1e3)
    # What a user does with it: the snippet hil identify --out writes, over the configuration.
    doc = tomllib.loads(dump_config(config))
    for table, keys in tomllib.loads(toml_snippet(result, config.vehicle)).items():
        doc.setdefault(table, {}).update(keys)
    config = config_from_dict(doc)
    est = config.estimator
    return config, {
        "identified_camera_steps": float(est.camera_latency_steps),
        "identified_actuator_steps": float(est.actuator_latency_steps),
        "identified_yaw_gain": float("nan") if result.yaw_gain is None else result.yaw_gain,
        "identified_offset_rad": est.steer_offset_rad,
    }


def _empty(spec: RunSpec) -> tuple[str, str, dict]:
    """No simulation: what the engine costs per run."""
    return OK, "", {}


_RUNS = {"closed_loop": _closed_loop, "empty": _empty}
