"""``plant run``: drive a scenario over the bus (the command behind ``plant``'s
command line, :mod:`plant.cli`)."""

from __future__ import annotations

import argparse
import json
import logging
import signal
import threading
from dataclasses import replace
from pathlib import Path

import can

from hil.errors import UserError, check_interrupted
from hil.paths import check_writable
from hil.wire.bus import open_bus, with_fd
from hil.wire.matrix import PROTECTED, CanMatrix
from hil.wire.secoc import for_node
from plant.canlog import open_log
from plant.emulator import Emulator
from plant.faults import parse_fault
from plant.node import PlantNode, RunAborted
from plant.scenario import BUILTIN, MAX_DURATION_S, load_scenario

log = logging.getLogger(__name__)

LOG_SUFFIXES = (".log", ".asc", ".blf")


def _check_output(path: Path, option: str, suffixes=None) -> None:
    """Refuse, before the run, an output that could not be written after it."""
    if suffixes and path.suffix not in suffixes:
        raise UserError(f"{path}: a CAN log must end in {', '.join(suffixes)}")
    check_writable(path, option)


def _check_outputs(args: argparse.Namespace) -> None:
    outputs = {"--log": args.log, "--series": args.series, "--json": args.json}
    outputs = {option: path for option, path in outputs.items() if path is not None}
    inputs = {"the CAN matrix": args.dbc, "the key file": args.keys, "the freshness file": args.freshness}
    inputs = {what: path for what, path in inputs.items() if path is not None}
    if args.scenario not in BUILTIN:
        inputs["the scenario file"] = Path(args.scenario)
    seen: dict[Path, str] = {}
    for option, path in outputs.items():
        where = path.resolve()
        for what, source in inputs.items():
            if source.resolve() == where:
                raise UserError(f"{option} would overwrite {what} {source}")
        if where in seen:
            raise UserError(f"{seen[where]} and {option} are the same file {path}: one would overwrite the other")
        seen[where] = option
        _check_output(path, option, LOG_SUFFIXES if option == "--log" else None)


#: Bounds of the time options, s. The plant waits for a command in slices,
#: so a bound only stops a typo (a wait of days); NaN would wait for ever
#: (every comparison with it is false) and inf overflows the bus's timeout.
TIME_OPTIONS = {"--command-timeout": 60.0, "--startup-timeout": 3600.0, "--duration": MAX_DURATION_S}


def _check_times(args: argparse.Namespace) -> None:
    for option, most in TIME_OPTIONS.items():
        value = getattr(args, option[2:].replace("-", "_"))
        if value is not None and not 0 < value <= most:  # also refuses NaN
            raise UserError(f"{option} must be in (0, {most:g}] s, got {value:g}")


def bus_kwargs(interface: str | None, channel: str | None) -> dict | None:
    if interface is None and channel is None:
        return None
    kwargs = {}
    if interface is not None:
        kwargs["interface"] = interface
    if channel is not None:
        kwargs["channel"] = channel
    return kwargs


def cmd_run(args: argparse.Namespace) -> int:
    _check_times(args)
    if args.wait_for_controller and args.lockstep:
        raise UserError("--wait-for-controller is for real time: lock-step always waits for its controller")
    scenario = load_scenario(args.scenario)
    if args.duration is not None:
        scenario = replace(scenario, duration_s=args.duration)
    if args.fault:
        scenario = replace(scenario, faults=scenario.faults + tuple(parse_fault(f) for f in args.fault))
    _check_outputs(args)
    matrix = CanMatrix(args.dbc)
    secoc = for_node(matrix, args.keys, args.freshness, sends=PROTECTED[1:], receives=("EPS_CMD",))
    emulator = Emulator(scenario, matrix, secoc=secoc)
    bus = open_bus(with_fd(bus_kwargs(args.interface, args.channel), matrix.fd))
    try:
        logger = open_log(args.log, args.channel) if args.log is not None else None
    except UserError:
        bus.shutdown()
        raise
    stop = _stop_on_signals()
    log.info(
        "plant running scenario %s on %s (%s)",
        scenario.name, bus.channel_info, "lock-step" if args.lockstep else "real time",
    )  # fmt: skip
    aborted = None
    try:
        summary = PlantNode(
            emulator,
            bus,
            lockstep=args.lockstep,
            command_timeout_s=args.command_timeout,
            startup_timeout_s=args.startup_timeout,
            wait_for_controller=args.wait_for_controller,
            logger=logger,
        ).run(stop)
    except RunAborted as err:  # a lost bus: what was done is still written below
        aborted, summary = err, err.summary
    finally:
        _close(logger, bus)
    problems = [str(aborted)] if aborted is not None else []
    problems += _write_results(args, summary, emulator)  # the files first: a closed stdout cannot lose them
    print(format_summary(summary))
    if problems:
        raise UserError("; ".join(problems))
    return 0


def _close(logger, bus) -> None:
    """Close the log and the bus; a failure of either is logged, not raised
    over what is being handled (and the outputs still get written)."""
    if logger is not None:
        try:
            logger.stop()
        except OSError as err:
            log.error("cannot finish the CAN log: %s", err)
    try:
        bus.shutdown()
    except (can.CanError, OSError) as err:
        log.warning("closing the bus: %s", err)


def _write_results(args: argparse.Namespace, summary: dict, emulator: Emulator) -> list[str]:
    """Write the summary, then the series; one failing does not stop the other.
    What failed, as messages."""
    writers = []
    if args.json is not None:
        writers.append((args.json, lambda: args.json.write_text(json.dumps(summary, indent=2) + "\n")))
    if args.series is not None:
        writers.append((args.series, lambda: emulator.record.write_series(args.series)))
    failed = []
    for path, write in writers:
        try:
            write()
        except OSError as err:  # checked before the run, but a disk fills up, a directory goes
            failed.append(f"cannot write {path}: {err.strerror or err}")
    return failed


def _stop_on_signals() -> threading.Event:
    """An event set by the first SIGINT or SIGTERM: the run stops at once and
    still writes its outputs. A second signal acts as it would by default (a
    Ctrl-C interrupts, a SIGTERM kills), should the shutdown itself hang."""
    stop = threading.Event()
    check_interrupted()  # a Ctrl-C lost while it started: the handler below would not know of it

    def on_signal(signum, _frame) -> None:
        stop.set()
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    return stop


def format_summary(s: dict) -> str:
    cyc = s["controller"]["cycle_us"]
    cyc_txt = f"p50 {cyc['p50']:.0f} us, p99 {cyc['p99']:.0f} us, max {cyc['max']:.0f} us" if cyc else "no CTRL_STATUS"
    return "\n".join(
        [
            f"scenario {s['scenario']} ({s['model']} plant), {s['duration_s']:g} s",
            f"  lateral error at look-ahead: rms {s['rms_eyL_error_m'] * 1e3:.1f} mm, "
            f"max {s['max_eyL_error_m'] * 1e3:.1f} mm",
            f"  largest steer request: {s['max_abs_steer_rad'] * 1e3:.3f} mrad",
            f"  frames sent {s['frames']['sent']}, received {s['frames']['received']}, "
            f"commands {s['frames']['commands']}, lost commands {s['frames']['lost_commands']}"
            + (f", not sent {s['frames']['not_sent']}" if s["frames"].get("not_sent") else ""),
            f"  controller cycle: {cyc_txt}; deadline misses {s['controller']['deadline_misses']}",
            *_timing_lines(s.get("timing")),
            *_secoc_lines(s.get("secoc")),
            *(_fault_line(f) for f in s.get("faults", [])),
        ]
    )


def _timing_lines(t: dict | None) -> list[str]:
    """Real time: what the plant measured of the loop (see plant.timing)."""
    if t is None:
        return []
    r, p = t["camera_to_eps_cmd_us"], t["eps_cmd_period_ms"]
    answers = f"{t['responses']} answers, {t['unanswered_camera_frames']} unanswered"
    response = (
        f"p50 {r['p50']:.0f} us, p99 {r['p99']:.0f} us, p99.9 {r['p99_9']:.0f} us, max {r['max']:.0f} us ({answers})"
        if r is not None
        else f"no camera frame answered ({answers})"
    )
    return [
        f"  camera frame to EPS_CMD: {response}",
        f"  EPS_CMD period: mean {p['mean']:.3f} ms ({'within' if p['mean_within_3_percent'] else 'NOT within'} 3 % "
        f"of {p['nominal']:g} ms), largest gap {p['max']:.1f} ms",
    ]


def _secoc_lines(a: dict | None) -> list[str]:
    if a is None:
        return []
    return [
        f"  authentication: EPS_CMD rejected {a['rejected_commands']} (never applied), dropped while "
        f"synchronising {a['unsynced_commands']}; freshness syncs {a['syncs']}, answers sent "
        f"{a['sync_answers_sent']}, sync frames refused {a['sync_rejected']}"
    ]


def _fault_line(f: dict) -> str:
    det = f"detected after {f['detection_latency_s'] * 1e3:.0f} ms" if f["detected"] else "not detected"
    safe = f["safe_command_latency_s"]
    safe_txt = f"safe command after {safe * 1e3:.0f} ms" if safe is not None else "no safe command"
    back = f["back_to_active_s"]
    back_txt = f"ACTIVE again {back:.2f} s after it ended" if back is not None else "not ACTIVE again"
    return (
        f"  fault {f['kind']} on {f['message']} at {f['start_s']:g} s for {f['duration_s']:g} s: {det}, {safe_txt}, "
        f"largest steer {f['max_abs_steer_rad'] * 1e3:.3f} mrad, step {f['max_steer_step_rad'] * 1e3:.3f} mrad, "
        f"{len(f['limit_violations'])} limit violations, {back_txt}"
    )
