"""The timing benchmark of the complete control cycle (``hil bench``).

The frame stream comes from the plant models, in closed loop: each cycle the
plant's frames of one period are decoded, checked and used for one tick, whose
command goes back to the plant. Only the controller's part is timed, per stage:

- decode: the period's frames other than the camera's, through codec and
  receive validity (on a bus they arrive, and are decoded, before the camera);
- camera: the camera frame, which starts the tick;
- validity: the verdict and the state machine;
- estimator, reference, mpc (vector update and PIQP solve);
- command: limits and EPS_CMD encoding; status: CTRL_STATUS encoding.

"cycle" is all of it; "camera to command" is the path a frame's latency goes
through: from the camera frame's arrival to the EPS_CMD ready to send.

PIQP alone is then timed on the same QPs (its update and solve calls, from
Python), so our overhead shows as a difference and a ratio. The clock is
passed in.
"""

from __future__ import annotations

import logging
import resource
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from hil.config.settings import ControllerConfig
from hil.control.qp import QpSnapshot
from hil.errors import UserError, check_interrupted
from hil.runtime.guard import DeadlineGuard
from hil.runtime.realtime import QuietCollector
from hil.supervisor.controller import Controller, warm_up
from hil.supervisor.probe import Probe
from hil.tools.pairing import plant_secoc_for, with_throwaway_keys
from hil.wire.codec import Codec
from hil.wire.frames import CameraLane, ControllerStatus, LaneQuality, SteerCommand
from hil.wire.matrix import DEFAULT_DBC, CanMatrix
from hil.wire.secoc import for_node, init_freshness, load_keys
from plant.emulator import Emulator
from plant.scenario import BUILTIN, Request

STAGES = ("decode", "camera", "validity", "estimator", "reference", "mpc", "command", "status")
PERCENTILES = (50, 90, 99, 99.9)
WARM_UP_CYCLES = 200  # not counted: READY cycles and first touches
MIN_CYCLES = 100  # fewer give no percentile worth the name
# The plant's stream is a scenario of at most 7200 s (plant.scenario), 720 000
# periods with the warm-up; the per-cycle arrays and the QPs kept for PIQP alone
# take about 0.4 KiB a cycle, so the bound needs about 300 MiB (10**23 would
# have asked numpy for zettabytes).
MAX_CYCLES = 700_000
PIQP_SAMPLE = 5  # every 5th QP is kept to time PIQP alone (all of them would dominate the memory figure)


def bench_scenario(cycles: int, model: str = "linear"):
    """Lane changes back and forth every 10 s for as long as ``cycles`` needs."""
    duration = (cycles + WARM_UP_CYCLES + 1) * 0.01
    requests = tuple(Request(t, 3.5 if i % 2 == 0 else -3.5, 5.0) for i, t in enumerate(np.arange(5.0, duration, 10.0)))
    base = BUILTIN["lane_change"] if model == "linear" else BUILTIN["curvy_road"]
    return replace(base, name=f"bench_{model}", duration_s=duration, requests=requests)


class PlantStream:
    """Periods of frames from the plant models, in closed loop with the commands."""

    def __init__(self, cycles: int, model: str, matrix: CanMatrix, secoc=None) -> None:
        self.scenario = bench_scenario(cycles, model)
        self.emulator = Emulator(self.scenario, matrix, keep_series=False, secoc=secoc)

    def period(self) -> tuple[int, list[tuple[int, bytes]]] | None:
        return self.emulator.t_ns, self.emulator.frames(lockstep=False)

    def answer(self, *frames: tuple[int, bytes]) -> None:
        for frame in frames:
            self.emulator.on_frame(*frame)
        self.emulator.advance()

    def answer_sync(self, frames) -> None:
        """The controller's first freshness requests (the plant's answers come with the next period)."""
        for frame in frames:
            self.emulator.on_frame(*frame)


class LogStream:
    """Periods of frames replayed from a CAN log (candump .log, .asc, .blf), open
    loop: a period ends with each CAM_LANE frame, the log's time stamps are the
    clock, and the controller's answers go nowhere."""

    def __init__(self, path: Path, matrix: CanMatrix) -> None:
        from hil.tools.logfile import messages

        camera, sim_step = matrix["CAM_LANE"].frame_id, matrix["SIM_STEP"].frame_id
        ours = {e.frame_id for e in matrix.by_name.values() if e.spec.record not in (SteerCommand, ControllerStatus)}
        self.periods: list[tuple[int, list[tuple[int, bytes]]]] = []
        pending: list[tuple[int, bytes]] = []
        t0 = None
        for msg in messages(path, "--log"):
            if msg.arbitration_id == sim_step or msg.arbitration_id not in ours:
                continue  # the lock-step clock, and the controller's own frames of the recorded run
            t0 = msg.timestamp if t0 is None else t0
            pending.append((msg.arbitration_id, bytes(msg.data)))
            if msg.arbitration_id == camera:
                self.periods.append((int(round((msg.timestamp - t0) * 1e9)), pending))
                pending = []
        if len(self.periods) <= WARM_UP_CYCLES + 100:
            raise UserError(f"{path}: {len(self.periods)} camera frames; at least {WARM_UP_CYCLES + 101} are needed")
        self._i = 0

    def period(self) -> tuple[int, list[tuple[int, bytes]]] | None:
        if self._i >= len(self.periods):
            return None
        self._i += 1
        return self.periods[self._i - 1]

    def answer(self, *frames: tuple[int, bytes]) -> None:
        pass

    def answer_sync(self, frames) -> None:
        pass


@dataclass
class BenchResult:
    cycles: int
    cycle_ns: np.ndarray
    critical_ns: np.ndarray  #: camera frame in to EPS_CMD out
    stage_ns: dict[str, np.ndarray]
    piqp_ns: np.ndarray  #: PIQP alone (Python calls of update + solve) on the same QPs
    piqp_own_ns: np.ndarray  #: PIQP's own run_time, as it reports it
    iterations: np.ndarray
    deadline_misses: int  #: timed cycles whose command was not ready by the deadline
    deadline_ms: float  #: from the camera frame's arrival, as the service's deadline guard counts it
    cpu_ns_per_cycle: float
    peak_rss_kib: int  #: of the whole process (controller, plant, the recorded timings)
    rss_growth_kib: int  #: peak during the timed loop minus peak before it
    secoc_us: dict | None = None  #: SecOC per frame, with authentication on (:func:`time_secoc`)

    def summary(self) -> dict:
        pct = _percentiles

        overhead = float(np.median(self.cycle_ns) - np.median(self.piqp_ns)) / 1e3
        critical_overhead = float(np.median(self.critical_ns) - np.median(self.piqp_ns)) / 1e3
        return {
            "cycles": self.cycles,
            "cycle_us": pct(self.cycle_ns),
            "camera_to_command_us": pct(self.critical_ns),
            "camera_to_command_overhead_p50_us": round(critical_overhead, 2),
            "stages_us": {name: pct(v) for name, v in self.stage_ns.items() if len(v)},
            "piqp_alone_us": pct(self.piqp_ns),
            "piqp_own_run_time_us": pct(self.piqp_own_ns),
            "overhead_p50_us": round(overhead, 2),
            "cycle_over_piqp_p50": round(float(np.median(self.cycle_ns) / np.median(self.piqp_ns)), 3),
            "iterations": {"p50": float(np.median(self.iterations)), "max": int(self.iterations.max())},
            "cpu_us_per_cycle": round(self.cpu_ns_per_cycle / 1e3, 2),
            "peak_rss_mib": round(self.peak_rss_kib / 1024, 1),
            "rss_growth_during_run_mib": round(self.rss_growth_kib / 1024, 1),
            "deadline_ms": self.deadline_ms,
            "deadline_misses": self.deadline_misses,
            "cycles_over_10ms": int((self.cycle_ns > 10_000_000).sum()),
            "authenticated": self.secoc_us is not None,
            "secoc_per_frame_us": self.secoc_us,
            "targets": {
                "cycle_p99_under_500us": bool(np.percentile(self.cycle_ns, 99) < 500_000),
                "cycle_p99_9_under_1ms": bool(np.percentile(self.cycle_ns, 99.9) < 1_000_000),
                "no_cycle_over_10ms": bool((self.cycle_ns <= 10_000_000).all()),
                "overhead_p50_under_50us": bool(overhead < 50.0),
            },
        }


def run_bench(
    cycles: int,
    config: ControllerConfig | None = None,
    model: str = "linear",
    clock_ns: Callable[[], int] = time.perf_counter_ns,
    cpu_ns: Callable[[], int] = time.process_time_ns,
    progress: Callable[[int, int], None] | None = None,
    log: Path | None = None,
    auth: bool = False,
) -> BenchResult:
    """Time ``cycles`` cycles on the plant's stream, or on the periods of a
    recorded CAN log (``log``; then at most as many as it holds). ``auth``:
    on the authenticated matrix, with throw-away keys."""
    with tempfile.TemporaryDirectory(prefix="hil-bench-") as work:
        config = config or ControllerConfig()
        # Never the configuration's own keys: counters started again under them would
        # make frames that a replay could use later. Its matrix and the rest, our keys.
        if auth or config.secoc.key_file is not None:
            config = with_throwaway_keys(config, Path(work))
        return _run_bench(cycles, config, model, clock_ns, cpu_ns, progress, log, Path(work))


def _run_bench(cycles, config, model, clock_ns, cpu_ns, progress, log, work: Path) -> BenchResult:
    matrix = CanMatrix(config.dbc)
    if log is not None:
        if matrix.secured:
            raise UserError(
                "a CAN log cannot be replayed authenticated: its freshness values are spent (that is the point)"
            )
        stream = LogStream(log, matrix)
        cycles = min(cycles, len(stream.periods) - WARM_UP_CYCLES)
    else:
        stream = PlantStream(cycles, model, matrix, plant_secoc_for(config) if matrix.secured else None)
        config = replace(config, lookahead_m=stream.scenario.lookahead_m)
    probe = Stopwatch(clock_ns)
    marks = probe.marks
    controller = Controller(config, matrix, probe=probe)
    warm_up(controller)
    stream.answer_sync(controller.outgoing())
    secoc_us = time_secoc(matrix, config.secoc.key_file, work) if matrix.secured else None
    rss_start_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss

    total = cycles + WARM_UP_CYCLES
    cycle_ns = np.zeros(total, dtype=np.int64)
    critical_ns = np.zeros(total, dtype=np.int64)
    stage_ns = {s: np.full(total, -1, dtype=np.int64) for s in STAGES}
    iterations = np.zeros(total, dtype=np.int64)
    missed = np.zeros(total, dtype=bool)
    recorded = probe.solved_qps  # every PIQP_SAMPLE-th solved QP, for PIQP alone
    deadline_ns = int(config.timing.deadline_ms * 1e6)
    fallbacks: list[tuple[int, bytes]] = []  # what the guard sent instead of a late cycle's command
    guard = DeadlineGuard(fallbacks.append, clock_ns, idle_ns=deadline_ns // 2)
    collector = QuietCollector(every_cycles=100)
    collector.__enter__()
    cpu_start = cpu_ns()
    try:
        with quiet_info("hil"):  # a line per lane change and state would mix into the report
            for k in range(total):
                t_ns, frames = stream.period()
                marks.clear()
                start = clock_ns()
                for frame_id, data in frames[:-1]:
                    controller.on_frame(frame_id, data, t_ns)
                camera_in = clock_ns()
                marks.append(("decode", camera_in))
                controller.on_frame(*frames[-1], t_ns)  # the camera's frame comes last
                marks.append(("camera", clock_ns()))
                guard.arm(camera_in + deadline_ns, controller.fallback(t_ns))  # as the service does
                result = controller.tick(t_ns)
                fallback = guard.finish()
                command_out = clock_ns()
                marks.append(("command", command_out))
                # A late cycle is counted, as the service counts it, and the run goes on:
                # a benchmark reports its misses instead of stopping at the first one.
                missed[k] = fallback is not None or command_out - camera_in > deadline_ns
                if fallback is not None:
                    controller.fallback_sent(fallback)
                command_frame = fallbacks.pop() if fallback is not None else result.frame
                previous_us = int(cycle_ns[k - 1] // 1000) if k else 0
                status = controller.status(cycle_time_us=previous_us, deadline_missed=bool(missed[k]))
                end = clock_ns()
                marks.append(("status", end))
                cycle_ns[k] = end - start
                critical_ns[k] = command_out - camera_in
                previous = start
                for stage, t in marks:
                    stage_ns[stage][k] = t - previous
                    previous = t
                iterations[k] = controller.stats.iterations
                probe.keep_next = (k + 1) % PIQP_SAMPLE == 0
                stream.answer(command_frame, status, *controller.outgoing())
                controller.idle()  # untimed, as in the service: after the command is out
                collector.slack()
                if progress is not None and k % 1000 == 999:
                    progress(k + 1, total)
    finally:
        collector.__exit__()
        guard.stop()
    cpu = (cpu_ns() - cpu_start) / total
    peak_rss_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    piqp_ns, piqp_own = time_piqp_alone(recorded[WARM_UP_CYCLES // PIQP_SAMPLE :], clock_ns)
    keep = slice(WARM_UP_CYCLES, total)
    return BenchResult(
        cycles=cycles,
        cycle_ns=cycle_ns[keep],
        critical_ns=critical_ns[keep],
        stage_ns={s: v[keep][v[keep] >= 0] for s, v in stage_ns.items()},
        piqp_ns=piqp_ns,
        piqp_own_ns=piqp_own,
        iterations=iterations[keep],
        deadline_misses=int(missed[keep].sum()),
        deadline_ms=config.timing.deadline_ms,
        cpu_ns_per_cycle=cpu,
        peak_rss_kib=peak_rss_kib,
        rss_growth_kib=peak_rss_kib - rss_start_kib,
        secoc_us=secoc_us,
    )


def time_secoc(matrix: CanMatrix, key_file: Path, work: Path, n: int = 5000) -> dict:
    """What authentication costs per frame, on CAM_LANE (a sender and a
    receiver of their own): the freshness and MAC alone (``secure``,
    ``verify``), and encode and decode with them and on the CRC-only matrix."""
    init_freshness(work / "secoc_timing.fv", load_keys(key_file, ()), ("CAM_LANE",))
    sender = for_node(matrix, key_file, work / "secoc_timing.fv", sends=("CAM_LANE",), receives=())
    receiver = for_node(matrix, key_file, None, sends=(), receives=("CAM_LANE",))
    secured, checker, plain = Codec(matrix, sender), Codec(matrix, receiver), Codec(CanMatrix(DEFAULT_DBC))
    lane = CameraLane(0.1, 0.01, 0.001, LaneQuality.HIGH)
    camera_id = matrix["CAM_LANE"].frame_id
    clock = time.perf_counter_ns

    def timed(fn, args) -> np.ndarray:
        times = np.empty(len(args), dtype=np.int64)
        for i, a in enumerate(args):
            t0 = clock()
            fn(a)
            times[i] = clock() - t0
        return times

    buf = bytearray(secured.encode(lane)[1])
    figures = {"secure": timed(lambda b: sender.secure("CAM_LANE", b), [buf] * n)}
    figures["encode"] = timed(secured.encode, [lane] * n)
    figures["encode_crc_only"] = timed(plain.encode, [lane] * n)
    # Synchronised now, then 2n frames in sequence: each verifies once.
    for frame in receiver.take_outgoing():
        sender.on_sync_frame(*frame)
    for frame in sender.take_outgoing():
        receiver.on_sync_frame(*frame)
    stream = [secured.encode(lane)[1] for _ in range(2 * n)]
    figures["verify"] = timed(lambda d: receiver.verify("CAM_LANE", d), stream[:n])
    decoded = []
    figures["decode"] = timed(lambda d: decoded.append(checker.decode(camera_id, d).ok), stream[n:])
    if not all(decoded):
        raise RuntimeError("a frame in sequence did not verify")  # the figures would time the failure path
    figures["decode_crc_only"] = timed(lambda d: plain.decode(camera_id, d), [plain.encode(lane)[1] for _ in range(n)])
    sender.close()
    return {name: _percentiles(t) for name, t in figures.items()}


def _percentiles(ns: np.ndarray) -> dict:
    us = ns / 1e3
    out = {f"p{p:g}".replace(".", "_"): round(float(np.percentile(us, p)), 2) for p in PERCENTILES}
    out["max"] = round(float(us.max()), 2)
    return out


@contextmanager
def quiet_info(name: str) -> Iterator[None]:
    """Raise logger ``name`` to WARNING for a while, then restore its level:
    a benchmark's output is its figures; warnings still get through."""
    logger = logging.getLogger(name)
    level = logger.level
    logger.setLevel(max(logging.WARNING, logger.getEffectiveLevel()))
    try:
        yield
    finally:
        logger.setLevel(level)


class Stopwatch(Probe):
    """The benchmark's probe: the time each stage of the controller's cycle
    ends, and a copy of the QP of every cycle it is told to keep."""

    def __init__(self, clock_ns: Callable[[], int]) -> None:
        self.clock_ns = clock_ns
        self.marks: list[tuple[str, int]] = []
        self.solved_qps: list[QpSnapshot] = []
        self.keep_next = True

    def stage(self, name: str) -> None:
        self.marks.append((name, self.clock_ns()))

    def solved(self, mpc) -> None:
        if self.keep_next:
            self.solved_qps.append(mpc.last_qp())


def time_piqp_alone(recorded: list[QpSnapshot], clock_ns) -> tuple[np.ndarray, np.ndarray]:
    """Re-solve recorded QPs with PIQP's own Python calls and nothing else."""
    wall = np.zeros(len(recorded), dtype=np.int64)
    own = np.zeros(len(recorded), dtype=np.int64)
    for i, qp in enumerate(recorded):
        t0 = clock_ns()
        run_time = qp.solve_again()
        wall[i] = clock_ns() - t0
        own[i] = int(run_time * 1e9)
    return wall, own


def print_progress(done: int, total: int) -> None:
    """The command line's progress bar (on a terminal), and its point to stop at a Ctrl-C."""
    check_interrupted()
    if sys.stderr.isatty():
        width = 40
        filled = width * done // total
        sys.stderr.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {done}/{total} cycles")
        if done == total:
            sys.stderr.write("\n")
        sys.stderr.flush()
