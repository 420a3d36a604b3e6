"""The output-path checks that every command runs before its run (hil/paths.py)."""

import os
import threading
from pathlib import Path

import pytest

from hil.errors import UserError
from hil.paths import check_writable, make_output_dir


def test_a_new_file_is_writable_and_not_left_behind(tmp_path):
    check_writable(tmp_path / "out.json", "--json")
    assert list(tmp_path.iterdir()) == []


def test_an_existing_file_is_writable_and_left_unchanged(tmp_path):
    path = tmp_path / "out.json"
    path.write_text("old results\n")
    check_writable(path, "--json")
    assert path.read_text() == "old results\n"


def test_a_directory_is_not_a_file(tmp_path):
    with pytest.raises(UserError, match=r"\(--json\): it is a directory"):
        check_writable(tmp_path, "--json")


def test_a_missing_directory_is_named(tmp_path):
    with pytest.raises(UserError, match=f"directory {tmp_path / 'no'} does not exist"):
        check_writable(tmp_path / "no" / "out.json", "--json")


def test_a_place_that_cannot_be_written_is_found_by_trying(tmp_path):
    # Root ignores permission bits, so the check must try; procfs refuses even root.
    target = "/proc/hil-test.json" if os.geteuid() == 0 else None
    if target is None:
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        target = locked / "out.json"
    with pytest.raises(UserError, match=r"cannot write .*\(--json\): "):
        check_writable(type(tmp_path)(target), "--json")


def test_a_fifo_without_a_reader_is_an_error_not_a_hang(tmp_path):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    done = threading.Event()

    def check():
        with pytest.raises(UserError, match="--json"):
            check_writable(fifo, "--json")
        done.set()

    threading.Thread(target=check, daemon=True).start()
    assert done.wait(30), "check_writable blocked on a FIFO"


def test_an_output_directory_is_made_with_its_parents(tmp_path):
    make_output_dir(tmp_path / "a" / "b", "--out")
    assert (tmp_path / "a" / "b").is_dir() and list((tmp_path / "a" / "b").iterdir()) == []


def test_an_output_directory_under_a_file_is_refused(tmp_path):
    (tmp_path / "file").write_text("")
    with pytest.raises(UserError, match=r"cannot create output directory .*\(--out\)"):
        make_output_dir(tmp_path / "file" / "figs", "--out")


def test_a_file_that_opens_for_writing_but_cannot_be_written_is_refused():
    # /proc's files open for writing even for root, then refuse the write.
    proc = Path("/proc/version")
    if not proc.exists():
        pytest.skip("needs Linux's /proc")
    with pytest.raises(UserError, match=r"cannot write /proc/version \(--json\)"):
        check_writable(proc, "--json")
