"""``hil bench --live``: the controller and the plant as two processes in real
time on a bus, timed from the plant's side.

``hil run`` and ``plant run --realtime --wait-for-controller`` are started as
child processes on the bus of the options (python-can's own configuration
without them); the plant measures each camera frame's answer and the EPS_CMD
period (:mod:`plant.timing`), the controller reports its cycle and deadline
misses in CTRL_STATUS. Optional: busy processes to load every core, SCHED_FIFO
for both processes and one CPU each.

Where the kernel has no SocketCAN, ``--netns`` re-runs the same command inside
a network namespace of its own (``unshare``), on python-can's ``udp_multicast``
interface over that namespace's loopback device: no frame can leave the
machine, and the two processes still talk through the kernel's sockets at
native speed. The emulator plays the car on the bus it is given: a rig's bus
or a virtual one, never a car's.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

from hil.config.settings import ControllerConfig, RealtimeConfig, dump_config
from hil.errors import UserError
from hil.tables import toml_value
from hil.tools.pairing import controller_config_for, plant_secoc_options, simulation_config, with_throwaway_keys
from plant.scenario import MAX_DURATION_S, load_scenario

log = logging.getLogger(__name__)

#: python-can's default IPv4 group of udp_multicast; inside our own namespace any group would do.
NETNS_CHANNEL = "239.74.163.2"
NETNS_SETUP = "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo"
MIN_DURATION_S = 2.0
STARTUP_TIMEOUT_S = 120.0  #: for the controller's start-up check and warm-up
STOP_TIMEOUT_S = 10.0
LANE_M = 3.5


@dataclass(frozen=True)
class LiveOptions:
    duration_s: float = 20.0
    scenario: str | None = None  #: a built-in name or a file; default: lane changes every 10 s
    interface: str | None = None
    channel: str | None = None
    load: int = 0  #: busy processes started beside the pair
    priority: int = 0  #: SCHED_FIFO priority of both processes; 0: the default scheduler
    pin: bool = False  #: the plant on the first CPU, the controller on the last
    config: ControllerConfig | None = None  #: the controller's; default: the built-in one for the scenario
    auth: bool = False  #: on the authenticated matrix, with throw-away keys in the work directory

    def __post_init__(self) -> None:
        if not MIN_DURATION_S <= self.duration_s <= MAX_DURATION_S:  # also refuses NaN
            raise UserError(f"--duration must be in [{MIN_DURATION_S:g}, {MAX_DURATION_S:g}] s, got {self.duration_s}")
        if not 0 <= self.load <= 64:
            raise UserError(f"--load must be between 0 and 64 processes, got {self.load}")
        if not 0 <= self.priority <= 99:
            raise UserError(f"--priority must be a SCHED_FIFO priority 1..99 (0: none), got {self.priority}")


# -- the network namespace -----------------------------------------------------


def netns_command(argv: list[str]) -> list[str]:
    """``argv`` run inside a new network namespace whose loopback device carries
    multicast: a network namespace where this process may make one (root with
    CAP_SYS_ADMIN), else one inside a user namespace (where the kernel allows
    unprivileged ones, also in a container without CAP_SYS_ADMIN)."""
    missing = [tool for tool in ("unshare", "ip") if shutil.which(tool) is None]
    if missing:
        raise UserError(f"--netns needs {' and '.join(missing)} (Debian: util-linux and iproute2), not found on PATH")
    for unshare in (["unshare", "--net"], ["unshare", "--net", "--map-root-user"]):
        probe = subprocess.run([*unshare, "--", "true"], capture_output=True, text=True, check=False)
        if probe.returncode == 0:
            return [*unshare, "--", "sh", "-c", f'{NETNS_SETUP} && exec "$@"', "sh", *argv]
    raise UserError(
        f"--netns: cannot make a network namespace here ({probe.stderr.strip() or 'unshare failed'}); it needs "
        "CAP_SYS_ADMIN or unprivileged user namespaces"
    )


def network_devices() -> list[str]:
    """This network namespace's devices other than loopback."""
    return [name for _, name in socket.if_nameindex() if name != "lo"]


def effective_bus(options: LiveOptions, config: ControllerConfig) -> dict:
    """The bus both processes will use: the options, else the configuration's
    ``[bus]``, else python-can's own configuration (environment, can.ini);
    passed to both explicitly, so that they cannot end up on different buses."""
    bus = {k: v for k, v in (config.bus or {}).items() if k in ("interface", "channel")}
    if options.interface is not None:
        bus = {"interface": options.interface}
    if options.channel is not None:
        bus["channel"] = options.channel
    if "interface" not in bus:
        import can

        found = can.util.load_config()
        bus = {k: found[k] for k in ("interface", "channel") if found.get(k) is not None} | bus
    if bus.get("interface") is None:
        raise UserError("no CAN interface: give --interface (and --channel), or --netns")
    if bus["interface"] == "virtual":
        raise UserError("python-can's virtual bus does not cross processes: use a real bus, or --netns")
    if bus["interface"] == "udp_multicast":
        bus.setdefault("channel", NETNS_CHANNEL)  # the namespace routes IPv4 multicast only
    return bus


def check_network(bus: dict) -> None:
    """udp_multicast sends IP multicast: with any device but loopback it could
    reach a network. Refused then; ``--netns`` makes a namespace with loopback only."""
    if bus.get("interface") != "udp_multicast":
        return
    devices = network_devices()
    if devices:
        raise UserError(
            f"udp_multicast here could send the frames to a network (devices: {', '.join(devices)}): "
            "use --netns (a network namespace of its own, loopback only)"
        )


# -- the run -------------------------------------------------------------------


def lane_changes_toml(duration_s: float) -> str:
    """A scenario of lane changes back and forth every 10 s (as ``hil bench``'s stream)."""
    requests = ", ".join(
        f"{{t_s = {toml_value(float(t))}, target_m = {toml_value(LANE_M if i % 2 == 0 else -LANE_M)}, "
        "duration_s = 5.0}"
        for i, t in enumerate(range(5, int(duration_s), 10))
    )
    return f'name = "live_lane_changes"\nduration_s = {toml_value(float(duration_s))}\nrequests = [{requests}]\n'


def _cpus() -> list[int]:
    return sorted(os.sched_getaffinity(0))


def _pinned(options: LiveOptions) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """(plant CPUs, controller CPUs): one each, different where there are two."""
    if not options.pin:
        return (), ()
    cpus = _cpus()
    return (cpus[0],), (cpus[-1],)


def _plant_setup(priority: int, cpus: tuple[int, ...]):
    """The plant's real-time settings, applied in the child before it starts;
    refused ones are seen afterwards (:func:`_scheduling`)."""
    die = _die_with_parent(signal.SIGTERM)

    def setup() -> None:
        die()
        try:
            if cpus:
                os.sched_setaffinity(0, cpus)
            if priority:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except OSError:
            pass

    return setup


POLICIES = {os.SCHED_FIFO: "SCHED_FIFO", os.SCHED_OTHER: "SCHED_OTHER", os.SCHED_RR: "SCHED_RR"}


def _scheduling(pid: int) -> dict:
    try:
        policy = os.sched_getscheduler(pid)
        return {
            "policy": "SCHED_FIFO"
            if policy == os.SCHED_FIFO
            else "SCHED_OTHER"
            if policy == os.SCHED_OTHER
            else policy,
            "priority": os.sched_getparam(pid).sched_priority,
            "cpus": sorted(os.sched_getaffinity(pid)),
        }
    except OSError:  # gone already
        return {}


def _bus_args(bus: dict) -> list[str]:
    args = ["--interface", str(bus["interface"])]
    if bus.get("channel") is not None:
        args += ["--channel", str(bus["channel"])]
    return args


PR_SET_PDEATHSIG = 1


def _die_with_parent(sig: int, ignore_sigint: bool = False):
    """A child's set-up: it gets ``sig`` when the bench dies, however it dies
    (a SIGKILL included), so that no process of the pair or its load outlives it."""
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)

    def setup() -> None:
        libc.prctl(PR_SET_PDEATHSIG, sig)
        if ignore_sigint:  # a Ctrl-C on the terminal is the bench's to handle
            signal.signal(signal.SIGINT, signal.SIG_IGN)

    return setup


def _tail(path: Path, lines: int = 5) -> str:
    try:
        text = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return "\n".join(text[-lines:])


def _stop(process: subprocess.Popen) -> None:
    if process.poll() is not None:
        return
    process.send_signal(signal.SIGTERM)
    try:
        process.wait(timeout=STOP_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


class _Terminated(Exception):
    """SIGTERM while the pair runs: stop them as a Ctrl-C would."""


def run_live(options: LiveOptions) -> dict:
    """Run the pair for ``options.duration_s`` of plant time; the figures. The
    work directory (configuration, scenario, both logs) is removed after a
    good run and kept, and named, after a failed one."""
    work = Path(tempfile.mkdtemp(prefix="hil-live-"))
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        result = _run_live(options, work)
    except _Terminated:
        raise UserError(f"terminated; the run's files are in {work}") from None
    except UserError as err:
        raise UserError(f"{err}\n(the run's files are in {work})") from None
    finally:
        signal.signal(signal.SIGTERM, previous)
    shutil.rmtree(work, ignore_errors=True)
    return result


def _raise_terminated(*_) -> None:
    raise _Terminated


def _run_live(options: LiveOptions, work: Path) -> dict:
    if options.scenario is None:
        scenario_arg = work / "live_scenario.toml"
        scenario_arg.write_text(lane_changes_toml(options.duration_s))
    else:
        scenario_arg = options.scenario
    scenario = load_scenario(str(scenario_arg))  # errors before anything starts
    config = options.config
    if config is None:
        config = controller_config_for(scenario)
    # Never the configuration's own keys: counters started again under them would
    # make frames that a replay could use later. Its matrix and the rest, our keys.
    if options.auth or config.secoc.key_file is not None:
        config = with_throwaway_keys(config, work)
    bus = effective_bus(options, config)
    check_network(bus)
    plant_cpus, controller_cpus = _pinned(options)
    realtime = RealtimeConfig(
        priority=options.priority or config.realtime.priority,
        cpus=controller_cpus or config.realtime.cpus,
        lock_memory=config.realtime.lock_memory,
    )
    config_path = work / "live_controller.toml"
    config_path.write_text(dump_config(replace(simulation_config(config), realtime=realtime, bus=None)))
    summary_path = work / "live_plant.json"
    bus_args = _bus_args(bus)
    ctl_log, plant_log = work / "controller.log", work / "plant.log"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    load: list[subprocess.Popen] = []
    with open(ctl_log, "wb") as ctl_out, open(plant_log, "wb") as plant_out:
        controller = subprocess.Popen(
            [sys.executable, "-m", "hil", "run", "--config", str(config_path), *bus_args],
            stdout=ctl_out, stderr=subprocess.STDOUT, env=env, preexec_fn=_die_with_parent(signal.SIGTERM),
        )  # fmt: skip
        plant = None
        try:
            load = [
                subprocess.Popen(
                    [sys.executable, "-c", "while True: pass"],
                    stdin=subprocess.DEVNULL,
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                    preexec_fn=_die_with_parent(signal.SIGKILL, ignore_sigint=True),
                )  # fmt: skip
                for _ in range(options.load)
            ]
            plant = subprocess.Popen(
                [
                    sys.executable, "-m", "plant", "run", "--scenario", str(scenario_arg), "--realtime",
                    "--wait-for-controller", "--startup-timeout", str(STARTUP_TIMEOUT_S), *plant_secoc_options(config),
                    "--duration", str(options.duration_s), "--json", str(summary_path), *bus_args,
                ],
                stdout=plant_out, stderr=subprocess.STDOUT, env=env,
                preexec_fn=_plant_setup(options.priority, plant_cpus),
            )  # fmt: skip
            give_up = time.monotonic() + STARTUP_TIMEOUT_S + options.duration_s + 60.0
            scheduling = {}
            while plant.poll() is None:
                if controller.poll() is not None:
                    raise UserError(f"the controller exited with status {controller.returncode}:\n{_tail(ctl_log)}")
                if time.monotonic() > give_up:
                    raise UserError(f"the plant did not finish in time:\n{_tail(plant_log)}")
                time.sleep(0.2)
                # the latest reading: the controller applies its [realtime] after its start-up check
                scheduling = {"controller": _scheduling(controller.pid), "plant": _scheduling(plant.pid)}
        finally:
            for p in load:
                p.kill()
            if plant is not None and plant.poll() is None:
                _stop(plant)  # it still writes its summary
            _stop(controller)
            for p in load:
                p.wait()
    if plant.returncode != 0 or not summary_path.exists():
        raise UserError(f"the plant exited with status {plant.returncode}:\n{_tail(plant_log)}")
    summary = json.loads(summary_path.read_text())
    timing = summary.get("timing")
    if timing is None or timing["camera_to_eps_cmd_us"] is None:
        raise UserError(f"the controller never answered a camera frame:\n{_tail(ctl_log)}")
    requested = {"priority": realtime.priority, "pinned": options.pin}
    refused = [
        who
        for who, cpus in (("controller", controller_cpus), ("plant", plant_cpus))
        if realtime.priority
        and scheduling.get(who, {}).get("policy") != "SCHED_FIFO"
        or cpus
        and scheduling.get(who, {}).get("cpus") != list(cpus)
    ]
    if refused:
        log.warning(
            "the system refused the real-time settings of the %s (SCHED_FIFO needs CAP_SYS_NICE)", " and ".join(refused)
        )
    cycle = summary["controller"]["cycle_us"]
    return {
        "interface": bus["interface"],
        "channel": bus.get("channel"),
        "duration_s": summary["duration_s"],
        "scenario": summary["scenario"],
        "load_processes": options.load,
        "cpus": len(_cpus()),
        "requested": requested,
        "scheduling": scheduling,
        **timing,
        "commands": summary["frames"]["commands"],
        "lost_commands": summary["frames"]["lost_commands"],
        "deadline_misses": summary["controller"]["deadline_misses"],
        "controller_cycle_us": {k: round(v, 1) for k, v in cycle.items()} if cycle else None,
        "max_eyL_error_m": summary["max_eyL_error_m"],
        "faults": summary["faults"],
    }
