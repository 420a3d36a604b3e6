"""``hil run``: the controller service on a CAN bus."""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from dataclasses import replace
from pathlib import Path

from hil.config.settings import ControllerConfig, load_config
from hil.errors import UserError, check_interrupted
from hil.runtime import realtime
from hil.runtime.service import Service
from hil.supervisor.controller import Controller, warm_up
from hil.wire.bus import open_bus, with_fd

log = logging.getLogger(__name__)


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run",
        help="run the controller service on a CAN bus",
        description="Read CAM_LANE, IMU, VEH_SPEED, EPS_STATUS and LAT_REQUEST; write EPS_CMD and CTRL_STATUS.",
    )
    p.add_argument("--config", type=Path, help="controller configuration (TOML); default: built-in defaults")
    p.add_argument("--interface", help="python-can interface, overrides [bus] interface")
    p.add_argument("--channel", help="python-can channel, overrides [bus] channel")
    p.add_argument("--lockstep", action="store_true", help="take time and ticks from the plant's SIM_STEP frames")
    p.add_argument("--max-cycles", type=int, help="stop after this many control cycles")
    p.add_argument(
        "--allow-failing-check",
        action="store_true",
        help="start even if the stability check (hil check) fails; a WARNING then (also: [check] allow_failing)",
    )
    p.set_defaults(func=run)


def with_bus(config: ControllerConfig, interface: str | None, channel: str | None) -> ControllerConfig:
    if interface is None and channel is None:
        return config
    bus = dict(config.bus or {})
    if interface is not None:
        bus["interface"] = interface
    if channel is not None:
        bus["channel"] = channel
    return replace(config, bus=bus)


def _check_stability(config: ControllerConfig, allow: bool) -> None:
    """Refuse, before anything steers, a configuration that ``hil check`` fails."""
    import time

    from hil.tools.check import CheckFailed, startup_check

    t0 = time.perf_counter()
    try:
        results = startup_check(config)
    except CheckFailed as err:
        if not allow:
            raise UserError(
                f"the configuration fails the stability check {err}; `hil check` shows every speed "
                "(--allow-failing-check or [check] allow_failing = true to start anyway)"
            ) from None
        log.warning("starting although the configuration fails the stability check %s", err)
        return
    speeds = ", ".join(f"{r.speed_mps:g}" for r in results)
    log.info("stability check passed at %s m/s in %.1f s", speeds, time.perf_counter() - t0)


def _restore_adaptation(controller: Controller):
    """The estimates kept by the last run, and the thread that keeps this run's (None: not kept)."""
    from hil.runtime.adaptation_store import Saver, check_writable, load

    adaptation = controller.config.adaptation
    path = adaptation.state_file
    if path is None or not adaptation.enabled:
        return None
    check_writable(path)
    state, why = load(path)
    if state is not None:
        why = controller.restore_adaptation(state)
    if why:
        level = logging.INFO if state is None and not path.exists() else logging.WARNING
        log.log(level, "adaptation: starting from the configured latencies, not %s: %s", path, why)
    else:
        log.info("adaptation: starting from the latencies kept in %s: camera %d, actuator %d periods",
                 path, *controller.adaptation.latencies)  # fmt: skip
    return Saver(path, controller.adaptation.state)


def run(args: argparse.Namespace) -> int:
    config = load_config(args.config) if args.config is not None else ControllerConfig()
    config = with_bus(config, args.interface, args.channel)
    logging.getLogger().setLevel(config.log_level.upper())
    if args.lockstep:  # an emulator steps the time: nothing real steers (hil check says how it would)
        log.info("lock-step: no stability check at start-up")
    else:
        _check_stability(config, allow=args.allow_failing_check or config.check.allow_failing)
    controller = Controller(config)
    saver = _restore_adaptation(controller)
    warm_up(controller)
    realtime.apply(config.realtime)
    bus = open_bus(with_fd(config.bus, controller.matrix.fd))
    stop = threading.Event()
    check_interrupted()  # a Ctrl-C lost while it started: the handler below would not know of it
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    log.info("controller running on %s (%s)", bus.channel_info, "lock-step" if args.lockstep else "real time")
    try:
        stats = Service(controller, bus, lockstep=args.lockstep).run(stop, max_cycles=args.max_cycles)
    finally:
        bus.shutdown()
        if saver is not None:
            saver.stop()
    cycles = controller.stats
    log.info(
        "stopped after %d cycles (%d timer ticks, %d deadline misses, %d send errors, %d QP fallbacks); "
        "frames dropped for a wrong CRC or length: %d; not authentic: %d; camera frames too early to tick: %d; "
        "SIM_STEP refused: %d",
        stats.cycles, stats.timer_ticks, cycles.deadline_misses, stats.send_errors, cycles.fallbacks,
        controller.inputs.dropped, controller.inputs.not_authentic, cycles.early_camera_frames,
        controller.steps.rejected,
    )  # fmt: skip
    return 0
