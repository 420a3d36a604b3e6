"""``hil demo``: plant and controller over CAN on the paper's lane change.

On a host with vcan0 the two run as separate processes on it (``plant run`` and
``hil run``, in lock-step). Elsewhere they run in this process, in two threads,
on python-can's in-process ``virtual`` bus; the demo says which.
"""

from __future__ import annotations

import argparse
import json
import logging
import subprocess
import sys
import tempfile
import threading
from dataclasses import replace
from pathlib import Path

from hil.bus import host_has_vcan, open_bus
from hil.config import ControllerConfig, EstimatorConfig, dump_config
from hil.controller import Controller, warm_up
from hil.errors import UserError
from hil.paths import check_writable, make_output_dir
from hil.service import Service
from hil.vehicle import PRESETS
from plant.canlog import open_log
from plant.emulator import Emulator
from plant.faults import parse_fault
from plant.node import PlantNode
from plant.scenario import BUILTIN, load_scenario

log = logging.getLogger(__name__)


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="plant and controller over CAN on the paper's lane change",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("--scenario", default="lane_change", help=f"built-in name ({', '.join(BUILTIN)}) or a .toml file")
    p.add_argument("--out", type=Path, metavar="DIR", help="write the time series, CAN log and figures into DIR")
    p.add_argument("--json", type=Path, metavar="PATH", help="write the plant's summary as JSON")
    p.add_argument("--channel", default="vcan0", help="SocketCAN channel to use when the host has it (default vcan0)")
    p.add_argument("--in-process", action="store_true", help="use the in-process virtual bus even if vcan0 exists")
    p.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="KIND@START+DURATION[:k=v,...]",
        help="inject a fault in the plant (repeatable), e.g. loss@12+0.3:message=IMU",
    )
    p.set_defaults(func=run)


def controller_config_for(scenario) -> ControllerConfig:
    """The controller's configuration for a scenario: its vehicle, look-ahead,
    and the latencies it knows of (camera delay; EPS dead time plus its lag,
    rounded to periods)."""
    dt_s = ControllerConfig().timing.period_ms / 1e3
    estimator = EstimatorConfig(
        camera_latency_steps=scenario.camera.latency_steps,
        actuator_latency_steps=scenario.eps.dead_time_steps + int(round(scenario.eps.tau_s / dt_s)),
    )
    return replace(
        ControllerConfig(), vehicle=PRESETS[scenario.vehicle], lookahead_m=scenario.lookahead_m, estimator=estimator
    )


def run(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario)
    if args.fault:
        scenario = replace(scenario, faults=scenario.faults + tuple(parse_fault(f) for f in args.fault))
    out = args.out
    # In the order they are made: --json may lie inside the --out directory.
    if out is not None:
        make_output_dir(out, "--out")
    if args.json is not None:
        check_writable(args.json, "--json")
    if not args.in_process and host_has_vcan(args.channel):
        print(f"{args.channel} found: plant and controller run as two processes on SocketCAN")
        faults = [arg for f in args.fault for arg in ("--fault", f)]
        summary, series = run_two_processes(args.scenario, controller_config_for(scenario), args.channel, out, faults)
    else:
        print("no vcan0 on this host: plant and controller run in this process on python-can's virtual bus")
        summary, series = run_in_process(scenario, out)
    from plant.run import format_summary

    print(format_summary(summary))
    if args.json is not None:
        args.json.write_text(json.dumps(summary, indent=2) + "\n")
        print(f"wrote {args.json}")
    if out is not None:
        from hil.plots import plot_run

        for path in plot_run(series, out):
            print(f"wrote {path}")
    return 0


def run_pair(
    scenario,
    channel: str,
    *,
    lockstep: bool = True,
    keep_series: bool = True,
    log_path: Path | None = None,
) -> tuple[dict, Emulator, Service]:
    """Plant in this thread, controller in another, each on its own virtual bus
    of ``channel``; returns the plant's summary, the emulator and the service."""
    config = controller_config_for(scenario)
    controller = Controller(config)
    warm_up(controller)
    ctrl_bus = open_bus({"interface": "virtual", "channel": channel})
    plant_bus = open_bus({"interface": "virtual", "channel": channel})
    stop = threading.Event()
    service = Service(controller, ctrl_bus, lockstep=lockstep)
    thread = threading.Thread(target=service.run, args=(stop,), name="controller", daemon=True)
    thread.start()
    logger = open_log(log_path, channel) if log_path is not None else None
    emulator = Emulator(scenario, controller.matrix, keep_series=keep_series)
    try:
        summary = PlantNode(emulator, plant_bus, lockstep=lockstep, logger=logger).run()
    finally:
        stop.set()
        thread.join(timeout=5)
        if logger is not None:
            logger.stop()
        ctrl_bus.shutdown()
        plant_bus.shutdown()
    return summary, emulator, service


def run_in_process(scenario, out: Path | None, channel: str = "hil-demo") -> tuple[dict, Path]:
    """The demo in one process, lock-step: summary and the path of its time series."""
    summary, emulator, _ = run_pair(scenario, channel, log_path=out / "demo.log" if out is not None else None)
    series = (out or Path(tempfile.mkdtemp())) / "demo_series.csv"
    emulator.record.write_series(series)
    return summary, series


def run_two_processes(
    scenario: str, config: ControllerConfig, channel: str, out: Path | None, extra: list[str] = ()
) -> tuple[dict, Path]:
    """``hil run`` and ``plant run`` as child processes on SocketCAN, in lock-step."""
    work = out or Path(tempfile.mkdtemp())
    summary_path, series = work / "demo_summary.json", work / "demo_series.csv"
    config_path = work / "demo_controller.toml"
    config_path.write_text(dump_config(config))
    bus = ["--interface", "socketcan", "--channel", channel]
    controller = subprocess.Popen(
        [sys.executable, "-m", "hil", "run", "--config", str(config_path), *bus, "--lockstep"]
    )
    try:
        plant = subprocess.run(
            [
                sys.executable, "-m", "plant", "run", "--scenario", scenario, *bus, "--lockstep",
                "--json", str(summary_path), "--series", str(series), "--log", str(work / "demo.log"), *extra,
            ],
            check=False,
        )  # fmt: skip
    finally:
        controller.terminate()
        try:
            controller.wait(timeout=10)
        except subprocess.TimeoutExpired:
            controller.kill()
    if plant.returncode != 0:
        raise UserError(f"the plant exited with status {plant.returncode}")
    return json.loads(summary_path.read_text()), series
