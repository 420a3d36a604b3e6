import importlib
import json
import logging
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from hil.cli.main import main
from hil.errors import check_interrupted
from plant.cli import main as plant_main

ROOT = Path(__file__).resolve().parents[1]
EXPECTED_CASE_KEYS = {
    "np1", "np2", "nn", "n_vars", "n_constraints", "horizon_s", "rms_eyL_error_m", "max_eyL_error_m",
    "rms_epsi_error_rad", "max_abs_steer_rad", "steer_saturated_s", "solve_us", "qp_failures",
}  # fmt: skip


def test_help_of_every_subcommand(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    assert "paper" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:
        main(["paper", "--help"])
    assert exc.value.code == 0


def test_console_script_runs_as_a_module():
    out = subprocess.run([sys.executable, "-m", "hil", "--help"], capture_output=True, text=True, check=True)
    assert "usage: hil" in out.stdout


def test_paper_writes_the_json_of_the_issue(tmp_path, capsys):
    path = tmp_path / "paper.json"
    assert main(["paper", "--case", "A", "--case", "B", "--json", str(path)]) == 0
    doc = json.loads(path.read_text())
    assert set(doc["cases"]) == {"A", "B"}
    a = doc["cases"]["A"]
    assert EXPECTED_CASE_KEYS <= set(a)
    assert (a["np1"], a["np2"], a["nn"], a["n_vars"], a["horizon_s"]) == (8, 4, 3, 12, 0.2)
    assert (doc["cases"]["B"]["np1"], doc["cases"]["B"]["np2"], doc["cases"]["B"]["nn"]) == (12, 0, 1)
    assert a["n_constraints"] == 120
    assert set(a["solve_us"]) == {"p50", "p99", "max"}
    assert 0 < a["solve_us"]["p50"] <= a["solve_us"]["p99"] <= a["solve_us"]["max"]
    table = capsys.readouterr().out
    assert "dual horizon" in table and "single horizon" in table


def test_paper_writes_figures(tmp_path):
    pytest.importorskip("matplotlib")
    out = tmp_path / "figs"
    assert main(["paper", "--case", "A", "--out", str(out)]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["fig4_reference.png", "fig5_states.png", "fig6_steer.png"]
    assert all((out / n).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for n in names)


def test_json_into_a_missing_directory_is_a_user_error(tmp_path, capsys):
    assert main(["paper", "--case", "A", "--json", str(tmp_path / "no" / "x.json")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: cannot write") and "Traceback" not in err


def test_output_directory_that_is_a_file_is_a_user_error(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["paper", "--case", "A", "--out", str(blocker / "figs")]) == 2
    assert capsys.readouterr().err.startswith("error: cannot create output directory")


def test_unknown_case_is_rejected_by_the_parser(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["paper", "--case", "Z"])
    assert exc.value.code == 2
    assert "invalid choice: 'Z'" in capsys.readouterr().err


# --- output paths are checked before the run, in the order they are made ---------------------------

RUN_ARGS = {"bench": ["bench", "-n", "100"], "demo": ["demo", "--in-process"], "paper": ["paper", "--case", "A"]}


@pytest.fixture
def no_run(monkeypatch):
    """Each command's run fails the test: the mistake must be found before it."""

    def started(*args, **kwargs):
        raise AssertionError("the run started before the paths were checked")

    for target in ("hil.cli.bench.run_bench", "hil.cli.demo.run_in_process", "hil.cli.demo.run_two_processes"):
        monkeypatch.setattr(target, started)
    monkeypatch.setattr("hil.cli.paper.simulate", started)


@pytest.fixture
def unwritable_dir(tmp_path):
    """A directory nobody may create files in; root ignores permission bits, but not procfs."""
    if os.geteuid() == 0:
        return Path("/proc")
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    return locked


@pytest.mark.parametrize("command", RUN_ARGS)
def test_json_that_is_a_directory_is_refused_before_the_run(no_run, tmp_path, capsys, command):
    assert main([*RUN_ARGS[command], "--json", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err == f"error: cannot write {tmp_path} (--json): it is a directory\n"


@pytest.mark.parametrize("command", RUN_ARGS)
def test_json_in_an_unwritable_directory_is_refused_before_the_run(no_run, unwritable_dir, capsys, command):
    assert main([*RUN_ARGS[command], "--json", str(unwritable_dir / "hil-test.json")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: cannot write {unwritable_dir / 'hil-test.json'} (--json): ")


@pytest.mark.parametrize("command", ["demo", "paper"])
def test_out_directory_that_cannot_be_written_into_is_refused_before_the_run(no_run, unwritable_dir, capsys, command):
    assert main([*RUN_ARGS[command], "--out", str(unwritable_dir)]) == 2
    assert capsys.readouterr().err.startswith(f"error: cannot write into output directory {unwritable_dir} (--out)")


def test_paper_json_inside_the_out_directory_that_it_creates(tmp_path):
    pytest.importorskip("matplotlib")
    out = tmp_path / "new"
    assert main(["paper", "--case", "A", "--out", str(out), "--json", str(out / "paper.json")]) == 0
    assert set(json.loads((out / "paper.json").read_text())["cases"]) == {"A"}


# --- hil bench: its options and its output -----------------------------------------------------------


@pytest.mark.parametrize("text, cycles", [("2000", 2000), ("100_000", 100_000), ("1e5", 100_000), ("2.5e3", 2500)])
def test_cycles_are_read_as_a_user_types_them(text, cycles):
    from hil.cli.bench import cycle_count

    assert cycle_count(text) == cycles


@pytest.mark.parametrize("text", ["1.5", "nan", "inf", "1e400", "ten", ""])
def test_cycles_that_are_no_whole_number_are_refused_by_the_parser(capsys, text):
    with pytest.raises(SystemExit) as exc:
        main(["bench", "-n", text])
    assert exc.value.code == 2
    assert "argument -n/--cycles: not a" in capsys.readouterr().err


@pytest.mark.parametrize("text", ["1e7", "100000000000000000000000", "1e23", "99", "-5"])
def test_cycles_out_of_bounds_are_a_user_error_that_names_the_option(no_run, capsys, text):
    assert main(["bench", "-n", text]) == 2
    assert capsys.readouterr().err.startswith("error: --cycles must be between 100 and 700000")


def _blf_of_camera_frames(path: Path, count: int) -> bytes:
    import can

    with can.Logger(str(path)) as log:
        for i in range(count):
            log.on_message_received(can.Message(timestamp=i * 0.01, arbitration_id=0x120, data=bytes(8)))
    return path.read_bytes()


def _bad_logs(tmp_path: Path) -> dict[str, bytes]:
    noise = random.Random(9).randbytes(5000)
    blf = _blf_of_camera_frames(tmp_path / "good.blf", 400)
    corrupt = bytearray(blf)
    corrupt[len(blf) // 2] ^= 0xFF  # inside the zlib stream of a container
    return {
        "empty.blf": b"",
        "random.blf": noise,
        "text.blf": b"hello\n",
        "truncated_header.blf": blf[:50],
        "truncated.blf": blf[: len(blf) // 2],
        "corrupt.blf": bytes(corrupt),
        "empty.log": b"",
        "random.log": noise,
        "garbage.log": b"garbage line\n",
        "empty.asc": b"",
        "random.asc": noise,
    }


BAD_LOGS = [
    "empty.blf", "random.blf", "text.blf", "truncated_header.blf", "truncated.blf", "corrupt.blf",
    "empty.log", "random.log", "garbage.log", "empty.asc", "random.asc",
]  # fmt: skip


@pytest.mark.parametrize("name", BAD_LOGS)
def test_a_log_that_is_not_a_usable_can_log_is_a_user_error(tmp_path, capsys, name):
    path = tmp_path / name
    path.write_bytes(_bad_logs(tmp_path)[name])
    assert main(["bench", "--log", str(path), "-n", "1000"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and f"{path}" in err and "Traceback" not in err


@pytest.mark.parametrize("name, reason", [("missing.blf", "no such file"), (".", "not a file")])
def test_a_log_that_is_no_file_is_named_with_the_reason(tmp_path, capsys, name, reason):
    path = tmp_path / name
    assert main(["bench", "--log", str(path), "-n", "1000"]) == 2
    assert capsys.readouterr().err == f"error: cannot read the CAN log {path} (--log): {reason}\n"


def test_bench_prints_its_figures_and_no_log_lines(capsys, caplog):
    caplog.set_level(logging.INFO)
    controller_log = logging.getLogger("hil.supervisor.controller")
    level = controller_log.level
    assert main(["bench", "-n", "1000"]) == 0  # 12 s of the stream: one lane change, READY and ACTIVE
    out = capsys.readouterr().out
    assert "1000 cycles" in out and "deadline misses (EPS_CMD later than 8 ms" in out
    assert not [r for r in caplog.records if r.name == "hil.supervisor.controller" and r.levelno < logging.WARNING]
    assert controller_log.level == level  # restored after the run


# --- Ctrl-C ------------------------------------------------------------------------------------------


def test_ctrl_c_while_the_parser_is_built_is_an_interrupt_not_a_traceback(monkeypatch, capsys):
    # Building the parser imports numpy, PIQP, cantools: a second in which Ctrl-C is likely.
    def interrupted(sub):
        raise KeyboardInterrupt

    monkeypatch.setattr("hil.cli.bench.add_subparser", interrupted)
    try:
        status = main(["bench"])
    except KeyboardInterrupt:  # caught here, or pytest would take it for the user's and stop the session
        pytest.fail("KeyboardInterrupt escaped hil's main()")
    assert status == 130
    assert capsys.readouterr().err == "error: interrupted\n"


@pytest.fixture
def pythons_sigint_handler():
    """Python's own SIGINT handler for the test: pytest started as a background
    job of a shell without job control (CI, `make test &`) has SIGINT ignored,
    and then hil rightly leaves it ignored (test_an_ignored_sigint_stays_ignored)."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def _lose_a_ctrl_c() -> None:
    """A Ctrl-C whose KeyboardInterrupt is lost, as C code that clears the
    error where the handler ran loses it (``_elementtree``'s import under load)."""
    try:
        signal.raise_signal(signal.SIGINT)
    except KeyboardInterrupt:
        pass


def _losing_on_call(monkeypatch, target: str, nth: int) -> list[int]:
    """Wrap ``target`` ("module:attribute" or "module:Class.method"): its ``nth``
    call loses a Ctrl-C first. Returns the list its calls are counted in."""
    module_name, _, path = target.partition(":")
    owner = importlib.import_module(module_name)
    *parents, name = path.split(".")
    for parent in parents:
        owner = getattr(owner, parent)
    original, calls = getattr(owner, name), []

    def wrapped(*args, **kwargs):
        calls.append(1)
        if len(calls) == nth:
            _lose_a_ctrl_c()
        return original(*args, **kwargs)

    monkeypatch.setattr(owner, name, wrapped)
    return calls


def test_a_ctrl_c_lost_while_the_parser_is_built_still_stops_the_command(pythons_sigint_handler, monkeypatch, capsys):
    # This lost one let `hil bench -n 100000` run its cycles to the end with status 0 (CI, under load).
    _losing_on_call(monkeypatch, "hil.cli.bench:add_subparser", 1)
    monkeypatch.setattr("hil.cli.bench.run_bench", lambda *a, **k: pytest.fail("the bench ran after the Ctrl-C"))
    assert main(["bench", "-n", "1000"]) == 130
    assert capsys.readouterr().err == "error: interrupted\n"
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # Python's own again
    try:
        check_interrupted()
    except KeyboardInterrupt:  # caught, or pytest would take it for the user's and stop the session
        pytest.fail("the Ctrl-C is remembered after main() returned: later library calls would stop")


@pytest.mark.parametrize(
    ("command", "target", "nth", "at_most"),
    [
        (["bench", "-n", "100000"], "hil.tools.bench:Controller.tick", 1500, 2000),  # stops at the next 1000
        (["demo", "--in-process"], "plant.node:PlantNode._step_lockstep", 300, 301),
        (["paper", "--case", "A"], "hil.tools.closed_loop:limit_steer", 100, 101),
    ],
)
def test_a_ctrl_c_lost_in_a_long_loop_stops_it_soon(
    pythons_sigint_handler, monkeypatch, tmp_path, capsys, command, target, nth, at_most
):
    monkeypatch.chdir(tmp_path)
    calls = _losing_on_call(monkeypatch, target, nth)
    assert main(command) == 130
    assert "error: interrupted" in capsys.readouterr().err.splitlines()
    assert nth <= len(calls) <= at_most


def test_an_error_that_a_lost_ctrl_c_became_is_reported_as_the_interrupt(pythons_sigint_handler, monkeypatch, capsys):
    def broken(sub):
        _lose_a_ctrl_c()
        raise ImportError("cannot import name 'XMLParser'")  # what C code may leave instead

    monkeypatch.setattr("hil.cli.bench.add_subparser", broken)
    assert main(["bench"]) == 130
    assert capsys.readouterr().err == "error: interrupted\n"


def test_a_run_after_an_interrupted_one_is_not_taken_for_interrupted(
    pythons_sigint_handler, monkeypatch, tmp_path, capsys
):
    test_a_ctrl_c_lost_while_the_parser_is_built_still_stops_the_command(None, monkeypatch, capsys)
    monkeypatch.undo()
    assert main(["paper", "--case", "A", "--json", str(tmp_path / "a.json")]) == 0


@pytest.mark.parametrize(
    ("program", "argv", "target", "served"),
    [
        (main, ["run", "--interface", "virtual", "--channel", "lost-ctrl-c", "--lockstep"],
         "hil.cli.run:warm_up", "hil.cli.run.Service"),
        (plant_main, ["run", "--interface", "virtual", "--channel", "lost-ctrl-c", "--lockstep"],
         "plant.run:open_bus", "plant.run.PlantNode"),
    ],
)  # fmt: skip
def test_a_ctrl_c_lost_before_a_service_takes_its_signals_stops_it_before_it_serves(
    pythons_sigint_handler, monkeypatch, capsys, program, argv, target, served
):
    # Their own handlers (stop at once, with a final command or the outputs) would never
    # learn of it: hil run served on and exited 130 after a clean SIGTERM, plant run waited
    # for its controller until the start-up timeout.
    _losing_on_call(monkeypatch, target, 1)
    monkeypatch.setattr(served, lambda *a, **k: pytest.fail("it served after the Ctrl-C"))
    assert program(argv) == 130
    assert "error: interrupted" in capsys.readouterr().err.splitlines()


def test_a_bug_in_a_clean_up_after_a_ctrl_c_keeps_its_traceback(pythons_sigint_handler, monkeypatch):
    def warm_up(controller):
        try:
            signal.raise_signal(signal.SIGINT)
        finally:
            None.close()  # AttributeError: what a broken clean-up raises

    monkeypatch.setattr("hil.tools.bench.warm_up", warm_up)
    with pytest.raises(AttributeError):
        main(["bench", "-n", "1000"])


def test_a_thread_of_a_long_loop_goes_on_after_a_lost_ctrl_c(pythons_sigint_handler, monkeypatch):
    # Only the main thread stops: a plant run in a thread beside the code that drives it goes on.
    from hil import errors

    monkeypatch.setattr(errors, "_interrupt_seen", True)
    outcome = []
    thread = threading.Thread(target=lambda: outcome.append(errors.check_interrupted()))
    thread.start()
    thread.join()
    assert outcome == [None]
    with pytest.raises(KeyboardInterrupt):
        errors.check_interrupted()


def test_an_ignored_sigint_stays_ignored(monkeypatch, tmp_path):
    # A background job of a shell without job control: Ctrl-C is not meant for it.
    seen = []
    original = importlib.import_module("hil.cli.bench").add_subparser

    def recording(sub):
        seen.append(signal.getsignal(signal.SIGINT))
        original(sub)

    monkeypatch.setattr("hil.cli.bench.add_subparser", recording)
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        assert main(["paper", "--case", "A", "--json", str(tmp_path / "a.json")]) == 0
        assert seen == [signal.SIG_IGN] and signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, previous)


def _wait_for_sigint_handler(pid: int, timeout_s: float = 60.0) -> None:
    """Until the process catches SIGINT (its bit in SigCgt of /proc/PID/status)."""
    give_up = time.monotonic() + timeout_s
    while time.monotonic() < give_up:
        try:
            status = Path(f"/proc/{pid}/status").read_text()
        except OSError:
            return  # gone already: the test's assertions will say why
        caught = next((int(line.split()[1], 16) for line in status.splitlines() if line.startswith("SigCgt:")), 0)
        if caught & (1 << (signal.SIGINT - 1)):
            return
        time.sleep(0.01)


@pytest.mark.parametrize("delay_s", [0.3, 1.5])
@pytest.mark.parametrize("command", [["bench", "-n", "100000"], ["demo", "--in-process"], ["paper"]])
def test_ctrl_c_during_start_up_ends_in_error_interrupted(tmp_path, command, delay_s):
    # SIGINT's default action is restored in the child: a shell without job control
    # (CI, `make test &`) starts it ignored, and Python then never raises KeyboardInterrupt.
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    child = subprocess.Popen(
        [sys.executable, "-m", "hil", *command],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    # Before the interpreter has installed its SIGINT handler a Ctrl-C kills it
    # silently, before any code of ours runs (no program can catch that); on a
    # loaded machine that can take longer than the delays below, so wait for it.
    _wait_for_sigint_handler(child.pid)
    time.sleep(delay_s)  # start-up takes seconds (imports, speed schedule, PIQP warm-up), longer under load
    child.send_signal(signal.SIGINT)
    _, err = child.communicate(timeout=120)
    # (A log line of a thread that was stopping may follow the message.)
    assert "Traceback" not in err and "error: interrupted" in err.splitlines(), (child.returncode, err[-2000:])
    # 130, or killed by SIGINT after that message, which a shell reports as 130 too: CPython 3.11
    # remembers a KeyboardInterrupt that passed through exec() of a string (dataclasses and
    # namedtuple do that while modules import) as unhandled, even when it was caught, and then
    # ends the process with SIGINT, as it does for a real unhandled one.
    assert child.returncode in (130, -signal.SIGINT), (child.returncode, err[-2000:])
