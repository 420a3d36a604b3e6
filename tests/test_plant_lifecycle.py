"""The plant as a process: stopped by a signal while it waits, killed while it
logs, or losing its bus. Subprocesses on python-can's ``virtual`` bus, which
lives inside the one process: a lone plant there never gets a controller,
which is exactly the waiting case. Time bounds are generous: the machine may
be loaded."""

import json
import os
import selectors
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
STARTUP_S = 60.0  # the interpreter, numpy, cantools and the DBC, on a busy machine
PROMPT_S = 5.0  # the bound on stopping; the defect was 120 s


def start_plant(tmp_path: Path, *args: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    cmd = [sys.executable, "-m", "plant", "run", "--interface", "virtual", "--channel", "lone", *args]
    return subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def wait_for_line(proc: subprocess.Popen, text: str, timeout_s: float = STARTUP_S) -> bytes:
    """Read the process's stderr until a line holds ``text``; what was read."""
    seen = b""
    deadline = time.monotonic() + timeout_s
    with selectors.DefaultSelector() as sel:
        sel.register(proc.stderr, selectors.EVENT_READ)
        while text.encode() not in seen:
            left = deadline - time.monotonic()
            if left <= 0 or proc.poll() is not None:
                proc.kill()
                pytest.fail(f"no {text!r} from the plant; stderr so far:\n{seen.decode(errors='replace')}")
            if sel.select(left):
                chunk = os.read(proc.stderr.fileno(), 65536)
                seen += chunk
    return seen


def finish(proc: subprocess.Popen, timeout_s: float) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        pytest.fail(f"the plant did not stop within {timeout_s} s")
    return proc.returncode, out.decode(), err.decode()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_lockstep_stops_promptly_on_a_signal_while_waiting_for_a_controller(tmp_path, sig):
    proc = start_plant(tmp_path, "--lockstep", "--json", "s.json", "--log", "s.log")
    early = wait_for_line(proc, "waiting up to 120 s for a controller")
    time.sleep(0.5)  # into the wait proper, past its first resend
    proc.send_signal(sig)
    sent = time.monotonic()
    code, out, err = finish(proc, timeout_s=30)
    assert time.monotonic() - sent < PROMPT_S
    err = early.decode() + err
    assert code == 0 and "Traceback" not in err, err
    assert "scenario lane_change" in out  # the summary, of what it did: no step
    assert json.loads((tmp_path / "s.json").read_text())["duration_s"] == 0.0
    assert (tmp_path / "s.log").stat().st_size > 0  # the frames it sent meanwhile


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


class SilentBus:
    """A bus on which nobody answers; each wait moves the fake clock on, and
    ``stop`` is set once the clock passes ``stop_at``."""

    channel_info = "a fake bus"

    def __init__(self, clock: FakeClock, stop, stop_at: float) -> None:
        self.clock, self.stop, self.stop_at = clock, stop, stop_at
        self.waits: list[float] = []

    def send(self, msg, timeout=None) -> None:
        pass

    def recv(self, timeout: float):
        self.waits.append(timeout)
        self.clock.now += timeout
        if self.clock.now >= self.stop_at:
            self.stop.set()  # as the signal handler would, during the wait
        return None


def lone_node(stop_at: float, **kwargs):
    import threading

    from hil.wire.matrix import CanMatrix
    from plant.emulator import Emulator
    from plant.node import PlantNode
    from plant.scenario import load_scenario

    clock, stop = FakeClock(), threading.Event()
    bus = SilentBus(clock, stop, stop_at)
    node = PlantNode(Emulator(load_scenario("lane_change"), CanMatrix()), bus, lockstep=True, clock=clock, **kwargs)
    return node, bus, clock, stop


def test_a_stop_during_the_wait_for_a_command_is_seen_within_a_poll():
    from plant.node import POLL_S

    # Step 0 gives up on the controller after 0.1 s and on its command after 30 s;
    # step 1 then waits up to 30 s for its command, and is stopped 0.5 s into it.
    node, bus, clock, stop = lone_node(stop_at=30.6, startup_timeout_s=0.1, command_timeout_s=30.0)
    summary = node.run(stop)
    assert clock.now - bus.stop_at <= POLL_S + 1e-9
    assert max(bus.waits) <= POLL_S
    assert node.emulator.k == 1 and summary["frames"]["lost_commands"] == 1  # step 1 left undone, not lost


# -- the CAN log survives a kill ----------------------------------------------


def test_the_can_log_is_flushed_once_a_second_of_wall_time(tmp_path):
    import can

    path = tmp_path / "s.blf"
    writer = can.Logger(str(path))
    # A lone plant sends step 0 every 0.2 s while it waits; stopped at 2.5 s.
    node, bus, clock, stop = lone_node(stop_at=2.5, startup_timeout_s=60.0, logger=writer)
    node.run(stop)
    try:
        frames = list(can.BLFReader(str(path)))  # before writer.stop(): as a kill would leave it
    finally:
        writer.stop()
    assert len(frames) >= 6 * 10  # step 0's six frames, sent ten times in the first 2 s
    assert len(frames) < node.emulator.record.frames_sent  # the last second's are still buffered
    # Stopped as usual, the flushed log (a container per flush) has every frame.
    assert len(list(can.BLFReader(str(path)))) == node.emulator.record.frames_sent


@pytest.mark.parametrize(
    ("mode", "suffix"),
    [("--realtime", ".blf"), ("--realtime", ".log"), ("--lockstep", ".log"), ("--lockstep", ".blf")],
)
def test_a_killed_plant_leaves_a_readable_log_up_to_about_the_last_second(tmp_path, mode, suffix):
    import can

    path = tmp_path / f"s{suffix}"
    proc = start_plant(tmp_path, mode, "--duration", "600", "--log", path.name)
    wait_for_line(proc, "waiting up to" if mode == "--lockstep" else "plant running")
    started = time.monotonic()
    time.sleep(2.5)  # a wall-time matter: the interval of the flushes
    alive_s = time.monotonic() - started
    killed_at = time.time()
    proc.kill()
    proc.communicate(timeout=30)
    frames = list(can.LogReader(str(path)))
    assert frames, f"{path.name} has no frame ({path.stat().st_size} bytes)"
    if mode == "--realtime":  # stamped with the wall clock
        assert frames[-1].timestamp >= killed_at - 2.0, killed_at - frames[-1].timestamp
    else:  # stamped with the simulated time (0: step 0 while waiting); six frames every 0.2 s
        assert len(frames) >= 6 * int((alive_s - 2.0) / 0.2)


# -- a lost bus: logged, the summary written, error: ... and a non-zero exit ---


class FailingBus(SilentBus):
    """A silent bus whose ``recv`` (or ``send``) starts raising ``error`` at ``fail_at`` s."""

    def __init__(self, clock: FakeClock, fail_at: float, error: Exception, side: str = "recv") -> None:
        import threading

        super().__init__(clock, threading.Event(), stop_at=float("inf"))
        self.fail_at, self.error, self.side = fail_at, error, side
        self.shut_down = False

    def send(self, msg, timeout=None) -> None:
        if self.side == "send" and self.clock.now >= self.fail_at:
            self.clock.now += 0.001
            raise self.error

    def recv(self, timeout: float):
        if self.side == "recv" and self.clock.now >= self.fail_at:
            raise self.error
        return super().recv(timeout)

    def shutdown(self) -> None:
        self.shut_down = True


def realtime_node(bus: FailingBus, **kwargs):
    from hil.wire.matrix import CanMatrix
    from plant.emulator import Emulator
    from plant.node import PlantNode
    from plant.scenario import load_scenario

    emulator = Emulator(load_scenario("lane_change"), CanMatrix())
    return PlantNode(emulator, bus, lockstep=False, clock=bus.clock, **kwargs)


@pytest.mark.parametrize(
    "error", [OSError(100, "Network is down"), "can.CanOperationError"], ids=["OSError", "CanOperationError"]
)
def test_a_bus_that_fails_to_receive_ends_the_run_with_its_summary(error):
    import can

    from plant.node import RunAborted

    if error == "can.CanOperationError":
        error = can.CanOperationError("Failed to receive: [Errno 100] Network is down")
    node = realtime_node(FailingBus(FakeClock(), fail_at=1.0, error=error))
    with pytest.raises(RunAborted, match="receiving from the CAN bus failed: .*Network is down") as exc:
        node.run()
    assert exc.value.summary["duration_s"] == pytest.approx(1.0, abs=0.011)


def test_a_frame_that_cannot_be_sent_now_and_then_is_counted_and_the_run_goes_on():
    import can

    class Flaky(FailingBus):
        def send(self, msg, timeout=None) -> None:
            self.sends = getattr(self, "sends", 0) + 1
            if self.sends % 50 == 0:
                raise can.CanOperationError("Transmit buffer full")

    bus = Flaky(FakeClock(), fail_at=float("inf"), error=None)
    summary = realtime_node(bus).run()
    assert summary["duration_s"] == 30.0 and summary["frames"]["not_sent"] == bus.sends // 50


def test_a_bus_that_refuses_every_frame_for_a_second_ends_the_run():
    import can

    from plant.node import RunAborted

    bus = FailingBus(FakeClock(), fail_at=2.0, error=can.CanOperationError("Network is down"), side="send")
    with pytest.raises(RunAborted, match="sending on the CAN bus failed for 1 s: Network is down") as exc:
        realtime_node(bus).run()
    assert 3.0 <= exc.value.summary["duration_s"] <= 3.1 and exc.value.summary["frames"]["not_sent"] > 0


def test_a_can_log_that_cannot_be_written_ends_the_run():
    from plant.node import RunAborted

    class DiskFull:
        def on_message_received(self, msg) -> None:
            raise OSError(28, "No space left on device")

    node = realtime_node(FailingBus(FakeClock(), fail_at=float("inf"), error=None), logger=DiskFull())
    with pytest.raises(RunAborted, match="cannot write the CAN log: .*No space left on device"):
        node.run()


def test_plant_run_on_a_lost_bus_writes_its_summary_and_says_error(tmp_path, capsys, monkeypatch):
    import functools

    import plant.cli
    import plant.run
    from plant.node import PlantNode

    bus = FailingBus(FakeClock(), fail_at=0.5, error=OSError(100, "Network is down"))
    monkeypatch.setattr(plant.run, "open_bus", lambda kwargs: bus)
    monkeypatch.setattr(plant.run, "PlantNode", functools.partial(PlantNode, clock=bus.clock))
    summary = tmp_path / "s.json"
    code = plant.cli.main(["run", "--json", str(summary), "--series", str(tmp_path / "s.csv")])
    captured = capsys.readouterr()
    assert code == 2 and "Traceback" not in captured.err
    assert captured.err.splitlines()[-1] == "error: receiving from the CAN bus failed: [Errno 100] Network is down"
    assert "scenario lane_change" in captured.out and bus.shut_down
    assert json.loads(summary.read_text())["duration_s"] == pytest.approx(0.5, abs=0.011)
    assert len((tmp_path / "s.csv").read_text().splitlines()) == 1 + 50


def test_a_lost_bus_and_a_failed_output_are_both_reported(tmp_path, capsys, monkeypatch):
    import functools

    import plant.cli
    import plant.run
    from plant.node import PlantNode
    from plant.record import RunRecord

    def disk_full(self, path):
        raise OSError(28, "No space left on device")

    bus = FailingBus(FakeClock(), fail_at=0.5, error=OSError(100, "Network is down"))
    monkeypatch.setattr(plant.run, "open_bus", lambda kwargs: bus)
    monkeypatch.setattr(plant.run, "PlantNode", functools.partial(PlantNode, clock=bus.clock))
    monkeypatch.setattr(RunRecord, "write_series", disk_full)
    assert plant.cli.main(["run", "--json", str(tmp_path / "s.json"), "--series", str(tmp_path / "s.csv")]) == 2
    last = capsys.readouterr().err.splitlines()[-1]
    assert "Network is down" in last and "No space left on device" in last
    assert (tmp_path / "s.json").exists()
