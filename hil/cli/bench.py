"""``hil bench``: the whole control cycle, timed stage by stage."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

from hil.errors import UserError
from hil.paths import check_writable
from hil.tools.bench import MAX_CYCLES, MIN_CYCLES, PERCENTILES, STAGES, print_progress, run_bench


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bench",
        help="time the complete control cycle (decode to encode) and each stage",
        description=(
            "Run the controller's complete cycle on a frame stream from the plant models (lane changes "
            "back and forth, in closed loop) or from a recorded CAN log, and report percentiles of the "
            "cycle and of each stage, PIQP alone on the same QPs, CPU time per cycle and peak memory."
        ),
    )
    p.add_argument(
        "-n",
        "--cycles",
        type=cycle_count,
        help=f"cycles to time, {MIN_CYCLES} to {MAX_CYCLES}; 1e5 and 100_000 are read too (default 100000)",
    )
    p.add_argument("--plant", choices=("linear", "nonlinear"), help="plant model of the stream (default linear)")
    p.add_argument(
        "--log", type=Path, metavar="PATH", help="replay the frames of a CAN log (.log/.asc/.blf) instead, open loop"
    )
    p.add_argument("--json", type=Path, metavar="PATH", help="write the figures as JSON")
    p.add_argument("--config", type=Path, help="the controller's configuration (default: built-in)")
    p.add_argument(
        "--auth",
        action="store_true",
        help="authenticated frames (dbc/hil_secoc.dbc) with throw-away keys: the cycle, and SecOC per frame",
    )
    live = p.add_argument_group(
        "live",
        "--live runs `hil run` and `plant run --realtime` as two processes on a bus and times the loop from the "
        "plant's side: camera frame to EPS_CMD, the EPS_CMD period, lost commands, deadline misses. The plant "
        "plays the car on that bus: a rig's or a virtual one.",
    )
    live.add_argument("--live", action="store_true", help="time a running pair of processes instead")
    live.add_argument("--duration", type=float, help="plant time to run, s (default 20)")
    live.add_argument("--scenario", help="built-in name or .toml file (default: lane changes every 10 s)")
    live.add_argument("--interface", help="python-can interface (default: python-can's configuration)")
    live.add_argument("--channel", help="python-can channel")
    live.add_argument(
        "--netns",
        action="store_true",
        help="run in a network namespace of its own on udp_multicast over loopback (a kernel without SocketCAN)",
    )
    live.add_argument("--load", type=int, metavar="N", help="busy processes beside the pair (default 0)")
    live.add_argument("--priority", type=int, help="SCHED_FIFO priority of both processes (default: none)")
    live.add_argument("--pin", action="store_true", help="the plant on the first CPU, the controller on the last")
    p.set_defaults(func=run)


def cycle_count(text: str) -> int:
    """``--cycles`` as a user types it: ``100000``, ``100_000`` or ``1e5``
    (a float is taken when it is a whole number)."""
    try:
        return int(text)
    except ValueError:
        pass
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of cycles: {text!r}") from None
    if not (math.isfinite(value) and value == int(value)):
        raise argparse.ArgumentTypeError(f"not a whole number of cycles: {text!r}")
    return int(value)


LIVE_ONLY = ("duration", "scenario", "interface", "channel", "netns", "load", "priority", "pin")


def run(args: argparse.Namespace) -> int:
    if args.json is not None:
        check_writable(args.json, "--json")
    if args.live:
        return run_live_bench(args)
    given = [f"--{name}" for name in LIVE_ONLY if getattr(args, name) is not None and getattr(args, name) is not False]
    if given:
        raise UserError(f"{', '.join(given)} only with --live")
    args.cycles = 100_000 if args.cycles is None else args.cycles
    if not MIN_CYCLES <= args.cycles <= MAX_CYCLES:
        raise UserError(
            f"--cycles must be between {MIN_CYCLES} and {MAX_CYCLES} (the plant's stream is at most a "
            f"2-hour scenario, and every cycle keeps its timings in memory), got {args.cycles}"
        )
    if args.log is not None and not args.log.is_file():
        what = "not a file" if args.log.exists() else "no such file"
        raise UserError(f"cannot read the CAN log {args.log} (--log): {what}")
    from hil.config.settings import load_config

    config = load_config(args.config) if args.config is not None else None
    result = run_bench(
        args.cycles, config, model=args.plant or "linear", progress=print_progress, log=args.log, auth=args.auth
    )
    summary = result.summary()
    print(format_summary(summary))
    if args.json is not None:
        args.json.write_text(json.dumps(summary, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


def format_summary(s: dict) -> str:
    keys = [f"p{p:g}".replace(".", "_") for p in PERCENTILES] + ["max"]
    head = f"{'us':<22}" + "".join(f"{k.replace('_', '.'):>10}" for k in keys)
    rows = [f"{s['cycles']} cycles", head]

    def row(name, d):
        rows.append(f"{name:<22}" + "".join(f"{d[k]:>10.1f}" for k in keys))

    row("cycle", s["cycle_us"])
    row("camera to command", s["camera_to_command_us"])
    for stage in STAGES:
        if stage in s["stages_us"]:
            row(f"  {stage}", s["stages_us"][stage])
    row("PIQP alone", s["piqp_alone_us"])
    row("PIQP run_time", s["piqp_own_run_time_us"])
    for name, d in (s.get("secoc_per_frame_us") or {}).items():
        row(f"SecOC {name}", d)
    t = s["targets"]
    rows += [
        f"overhead beyond PIQP at the median: {s['overhead_p50_us']:.1f} us for the cycle "
        f"(cycle/PIQP {s['cycle_over_piqp_p50']:.2f}), "
        f"{s['camera_to_command_overhead_p50_us']:.1f} us from camera to command",
        f"iterations p50 {s['iterations']['p50']:.0f}, max {s['iterations']['max']}; "
        f"CPU {s['cpu_us_per_cycle']:.1f} us per cycle (with the stream's source); "
        f"peak RSS {s['peak_rss_mib']:.0f} MiB "
        f"(+{s['rss_growth_during_run_mib']:.1f} MiB during the run)",
        f"deadline misses (EPS_CMD later than {s['deadline_ms']:g} ms after the camera frame): "
        f"{s['deadline_misses']}; cycles over 10 ms: {s['cycles_over_10ms']}",
        "targets: " + ", ".join(f"{name} {'met' if ok else 'MISSED'}" for name, ok in t.items()),
    ]
    return "\n".join(rows)


def run_live_bench(args: argparse.Namespace) -> int:
    from hil.config.settings import load_config
    from hil.tools.live import NETNS_CHANNEL, LiveOptions, netns_command, run_live

    given = [option for option, value in (("--cycles", args.cycles), ("--log", args.log)) if value is not None]
    if args.plant is not None:
        given.append("--plant")
    if given:
        raise UserError(f"{', '.join(given)} not with --live (the scenario sets the plant)")
    options = LiveOptions(
        duration_s=20.0 if args.duration is None else args.duration,
        scenario=args.scenario,
        interface=args.interface,
        channel=args.channel,
        load=args.load or 0,
        priority=args.priority or 0,
        pin=args.pin,
        config=load_config(args.config) if args.config is not None else None,
        auth=args.auth,
    )  # every option checked here, before a namespace is made
    if args.netns:
        if args.interface not in (None, "udp_multicast"):
            raise UserError("--netns runs on udp_multicast; leave out --interface")
        inner = [sys.executable, "-m", "hil", "bench", *_live_argv(options, args), "--interface", "udp_multicast"]
        inner += ["--channel", args.channel or NETNS_CHANNEL]
        command = netns_command(inner)
        sys.stdout.flush()
        sys.stderr.flush()
        os.execvp(command[0], command)  # this process becomes the namespace's: signals reach the run itself
    summary = run_live(options)
    print(format_live(summary))
    if args.json is not None:
        args.json.write_text(json.dumps(summary, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


def _live_argv(options, args: argparse.Namespace) -> list[str]:
    """The options of this --live run, for the same run inside the namespace
    (paths made absolute; a built-in scenario's name stays a name)."""
    from plant.scenario import BUILTIN

    argv = ["--live", "--duration", repr(options.duration_s), "--load", str(options.load)]
    argv += ["--priority", str(options.priority)]
    if options.scenario is not None:
        argv += [
            "--scenario",
            options.scenario if options.scenario in BUILTIN else str(Path(options.scenario).absolute()),
        ]
    for option, value in (("--config", args.config), ("--json", args.json)):
        if value is not None:
            argv += [option, str(Path(value).absolute())]
    if options.pin:
        argv.append("--pin")
    if options.auth:
        argv.append("--auth")
    return argv


def format_live(s: dict) -> str:
    keys = [f"p{p:g}".replace(".", "_") for p in PERCENTILES] + ["max"]
    head = f"{'us':<22}" + "".join(f"{k.replace('_', '.'):>10}" for k in keys)
    ctl, plant = s["scheduling"].get("controller", {}), s["scheduling"].get("plant", {})

    def sched(d: dict) -> str:
        if not d:
            return "unknown"
        return f"{d['policy']} {d['priority']} on CPUs {','.join(map(str, d['cpus']))}"

    period = s["eps_cmd_period_ms"]
    rows = [
        f"live: {s['duration_s']:g} s of {s['scenario']} on {s['interface'] or 'the default bus'}"
        f"{' ' + s['channel'] if s['channel'] else ''}, {s['load_processes']} busy processes on {s['cpus']} CPUs",
        f"controller {sched(ctl)}; plant {sched(plant)}",
        head,
        f"{'camera to EPS_CMD':<22}" + "".join(f"{s['camera_to_eps_cmd_us'][k]:>10.1f}" for k in keys),
    ]
    cycle = s["controller_cycle_us"]
    if cycle:
        rows.append(
            f"{'  controller cycle':<22}{cycle['p50']:>10.1f}{'':>10}{cycle['p99']:>10.1f}{'':>10}{cycle['max']:>10.1f}"
        )
    within = "within" if period["mean_within_3_percent"] else "NOT within"
    rows += [
        f"EPS_CMD period: mean {period['mean']:.3f} ms ({within} 3 % of {period['nominal']:g} ms), "
        f"smallest gap {period['min']:.2f} ms, largest {period['max']:.2f} ms, "
        f"{period['gaps_over_2_periods']} gaps over two periods",
        f"commands {s['commands']}, lost {s['lost_commands']}, camera frames unanswered "
        f"{s['unanswered_camera_frames']}; deadline misses {s['deadline_misses']}",
    ]
    return "\n".join(rows)
