"""Authenticated frames (hil/wire/secoc.py, dbc/hil_secoc.dbc): MACs, freshness,
synchronisation, keys, and what a forger, a replayer and a wrong key get."""

import json
import os
import secrets
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import cantools
import pytest
from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms

from hil.config.settings import ControllerConfig, SecocConfig
from hil.errors import UserError
from hil.supervisor.controller import Controller
from hil.wire import e2e
from hil.wire import frames as F
from hil.wire.codec import Codec, DecodeStatus
from hil.wire.matrix import DEFAULT_DBC, PROTECTED, SECOC_DBC, CanMatrix, MatrixError
from hil.wire.receive import Reason
from hil.wire.secoc import (
    MAX_FRESHNESS,
    RESERVATION,
    RETRY_FRAMES,
    FreshnessError,
    FreshnessStore,
    KeyFileError,
    for_node,
    init_freshness,
    load_keys,
)

SENSORS = PROTECTED[1:]
LANE = F.CameraLane(0.1, 0.001, 0.0001, F.LaneQuality.HIGH)


def write_keys(path: Path, keys=None, mode=0o600) -> Path:
    keys = keys or {name: secrets.token_hex(16) for name in PROTECTED}
    path.write_text("[keys]\n" + "".join(f'{n} = "{k}"\n' for n, k in keys.items()))
    path.chmod(mode)
    return path


@pytest.fixture(scope="module")
def matrix():
    return CanMatrix(SECOC_DBC)


@pytest.fixture
def keys(tmp_path):
    return write_keys(tmp_path / "keys.toml")


def fresh(path, keys, start=None):
    """A freshness file under ``keys`` (counters at 0, or at ``start``), unless there is one."""
    if not path.exists():
        init_freshness(path, load_keys(keys, ()), PROTECTED)
    if start is not None:
        doc = json.loads(path.read_text())
        doc["CAM_LANE"]["next"] = start
        path.write_text(json.dumps(doc))
    return path


def sensor_side(matrix, keys, path):
    """The sensors' node (the plant's role): sends the inputs, verifies EPS_CMD."""
    return for_node(matrix, keys, fresh(path, keys), sends=SENSORS, receives=("EPS_CMD",))


def controller_side(matrix, keys, path):
    return for_node(matrix, keys, fresh(path, keys), sends=("EPS_CMD",), receives=SENSORS)


def exchange(a, b):
    """Deliver each side's synchronisation frames to the other until both are quiet."""
    for _ in range(10):
        out_a, out_b = a.take_outgoing(), b.take_outgoing()
        if not out_a and not out_b:
            return
        for frame in out_a:
            b.on_sync_frame(*frame)
        for frame in out_b:
            a.on_sync_frame(*frame)
    raise AssertionError("synchronisation does not settle")


@pytest.fixture
def pair(matrix, keys, tmp_path):
    """(sending codec, receiving codec), synchronised."""
    tx = sensor_side(matrix, keys, tmp_path / "tx.fv")
    rx = controller_side(matrix, keys, tmp_path / "rx.fv")
    exchange(tx, rx)
    yield Codec(matrix, tx), Codec(matrix, rx)
    tx.close()
    rx.close()


def decode(codec, frame):
    return codec.decode(*frame)


# -- the frame --------------------------------------------------------------------


def test_the_mac_is_the_truncated_aes_cmac_of_data_id_pdu_and_full_freshness(matrix, keys, pair):
    tx, _ = pair
    entry = matrix["CAM_LANE"]
    fv = tx.secoc.next_freshness("CAM_LANE")
    frame_id, data = tx.encode(LANE)
    assert frame_id == entry.frame_id and len(data) == 12
    assert data[8] == fv & 0xFF
    key = load_keys(keys, ()).key("CAM_LANE")
    mac = cmac.CMAC(algorithms.AES128(key))
    mac.update(entry.secured.secoc_data_id.to_bytes(2, "big") + data[:8] + fv.to_bytes(8, "big"))
    assert data[9:12] == mac.finalize()[:3]
    assert e2e.crc_ok(data[:8], entry.data_id)  # E2E on the authentic PDU, as in the classic matrix


def test_cantools_decodes_both_matrices_and_their_authentic_pdus_agree(matrix):
    classic = cantools.database.load_file(DEFAULT_DBC, strict=True)
    secured = cantools.database.load_file(SECOC_DBC, strict=True)
    for name in (*PROTECTED, "CTRL_STATUS", "SIM_STEP"):
        a, b = classic.get_message_by_name(name), secured.get_message_by_name(name)
        assert a.frame_id == b.frame_id
        layout = {(s.name, s.start, s.length, s.byte_order, s.is_signed, s.scale, s.offset, s.minimum, s.maximum)
                  for s in a.signals}  # fmt: skip
        assert layout <= {(s.name, s.start, s.length, s.byte_order, s.is_signed, s.scale, s.offset, s.minimum,
                           s.maximum) for s in b.signals}  # fmt: skip
        assert b.is_fd == (name in PROTECTED)
    codec = Codec(matrix)  # no keys: decoding for a look, never for acting on
    values = secured.decode_message("CAM_LANE", bytes(12))
    assert set(values) >= {"CAM_LANE_MAC", "CAM_LANE_Freshness"}
    assert codec.decode(0x120, bytes(12)).status is DecodeStatus.WRONG_CRC


def test_why_the_protected_messages_are_can_fd_frames(matrix):
    """The signals at the resolution the code needs, plus E2E (12 bits) and
    SecOC profile 1's 32 bits, do not fit 64 bits for CAM_LANE."""
    import math

    entry = matrix["CAM_LANE"]
    bits = 0
    for field, lo, hi in zip(entry.spec.fields, entry.minimum, entry.maximum):
        step = field.resolution or 1
        bits += math.ceil(math.log2((hi - lo) / step + 1))
    assert bits + 12 + 32 > 64, bits


# -- verification -----------------------------------------------------------------


def test_nothing_is_accepted_before_synchronisation(matrix, keys, tmp_path):
    tx = Codec(matrix, sensor_side(matrix, keys, tmp_path / "tx.fv"))
    rx = Codec(matrix, controller_side(matrix, keys, tmp_path / "rx.fv"))
    first = rx.secoc.take_outgoing()
    assert len(first) == len(SENSORS)  # one FV_SYNC_REQ per input, at start
    assert rx.decode(*tx.encode(LANE)).status is DecodeStatus.NOT_SYNCED
    for frame in first:
        tx.secoc.on_sync_frame(*frame)
    for frame in tx.secoc.take_outgoing():
        rx.secoc.on_sync_frame(*frame)
    assert rx.decode(*tx.encode(LANE)).ok


def test_a_replayed_drive_is_rejected_frame_by_frame(matrix, keys, tmp_path, pair):
    tx, rx = pair
    drive = [tx.encode(LANE._replace(lat_offset_m=0.001 * i)) for i in range(300)]
    assert all(rx.decode(*f).ok for f in drive)
    assert [rx.decode(*f).status for f in drive[:-1]] == [DecodeStatus.NOT_AUTHENTIC] * 299
    # The last one is byte for byte the frame last accepted: no new data (its E2E counter repeats).
    last = rx.decode(*drive[-1])
    assert last.record == rx.decode(*drive[-1]).record and last.counter == e2e.counter_of(drive[-1][1])
    # ... and by a receiver restarted since: it synchronises on the sender's present value.
    rx.secoc.close()
    again = Codec(matrix, controller_side(matrix, keys, tmp_path / "rx.fv"))
    exchange(tx.secoc, again.secoc)
    assert [again.decode(*f).status for f in drive] == [DecodeStatus.NOT_AUTHENTIC] * 300
    assert again.decode(*tx.encode(LANE)).ok
    again.secoc.close()


def test_forged_frames_with_a_right_crc_and_counter_are_rejected_and_change_nothing(matrix, pair):
    tx, rx = pair
    entry = matrix["CAM_LANE"]
    assert rx.decode(*tx.encode(LANE)).ok
    fv, counter = tx.secoc.next_freshness("CAM_LANE"), tx.next_counter("CAM_LANE")
    rng = secrets.SystemRandom()
    for _ in range(2000):
        head = bytearray(Codec(CanMatrix(DEFAULT_DBC)).encode(LANE._replace(lat_offset_m=2.0), counter)[1])
        data = bytes(head) + bytes((fv & 0xFF,)) + rng.randbytes(3)  # the freshness expected, a guessed MAC
        assert e2e.crc_ok(data[:8], entry.data_id) and e2e.counter_of(data) == counter
        assert rx.decode(entry.frame_id, data).status is DecodeStatus.NOT_AUTHENTIC
    assert rx.decode(*tx.encode(LANE)).ok  # the sender's next frame still verifies


def test_every_single_bit_flip_is_rejected(matrix, pair):
    tx, rx = pair
    entry = matrix["CAM_LANE"]
    frame_id, data = tx.encode(LANE)
    for bit in range(8 * 12):
        flipped = bytearray(data)
        flipped[bit // 8] ^= 1 << (bit % 8)
        if bit >= 8:  # past the CRC byte: a right CRC again, so that the MAC must catch it
            flipped[0] = e2e.crc(flipped[:8], entry.data_id)
        status = rx.decode(frame_id, bytes(flipped)).status
        assert status in (DecodeStatus.NOT_AUTHENTIC, DecodeStatus.WRONG_CRC), (bit, status)
        assert status is DecodeStatus.NOT_AUTHENTIC or bit < 8
    assert rx.decode(frame_id, data).ok


def test_lost_frames_within_the_window_verify_and_beyond_it_a_resync_recovers(matrix, pair):
    tx, rx = pair
    for _ in range(255):
        tx.encode(LANE)  # lost
    assert rx.decode(*tx.encode(LANE)).ok
    for _ in range(256):
        tx.encode(LANE)
    assert rx.decode(*tx.encode(LANE)).status is DecodeStatus.NOT_AUTHENTIC
    exchange(tx.secoc, rx.secoc)  # the failure asked for the freshness value at once
    assert rx.secoc.receivers["CAM_LANE"].syncs == 2
    assert rx.decode(*tx.encode(LANE)).ok


@pytest.mark.parametrize("start", [253, (1 << 32) - 3, (1 << 48) - 2], ids=["byte", "32-bit", "48-bit"])
def test_freshness_carries_across_its_truncation_and_32_bits(matrix, keys, tmp_path, start):
    fresh(tmp_path / "tx.fv", keys, start)
    tx = Codec(matrix, sensor_side(matrix, keys, tmp_path / "tx.fv"))
    rx = Codec(matrix, controller_side(matrix, keys, tmp_path / "rx.fv"))
    exchange(tx.secoc, rx.secoc)
    frames = [tx.encode(LANE) for _ in range(8)]
    assert [f[1][8] for f in frames] == [(start + i) & 0xFF for i in range(8)]
    assert all(rx.decode(*f).ok for f in frames)
    assert rx.secoc.receivers["CAM_LANE"].floor == start + 8


def test_an_exhausted_freshness_is_refused_not_reused(matrix, keys, tmp_path):
    path = fresh(tmp_path / "tx.fv", keys, MAX_FRESHNESS - 2)
    tx = Codec(matrix, sensor_side(matrix, keys, path))
    rx = Codec(matrix, controller_side(matrix, keys, tmp_path / "rx.fv"))
    exchange(tx.secoc, rx.secoc)
    assert all(rx.decode(*tx.encode(LANE)).ok for _ in range(3))  # ... up to 2^64 - 1
    with pytest.raises(FreshnessError, match="exhausted"):
        tx.encode(LANE)
    rx.secoc.request("CAM_LANE")
    for frame in rx.secoc.take_outgoing():
        tx.secoc.on_sync_frame(*frame)  # a request at the end of the counter: no answer, no crash
    assert not [f for f in tx.secoc.take_outgoing() if f[0] == matrix.sync.sync_id]
    tx.secoc.close()
    with pytest.raises(FreshnessError, match="exhausted"):
        sensor_side(matrix, keys, path)


# -- synchronisation --------------------------------------------------------------


def test_a_restarted_sender_is_resynchronised_and_its_old_frames_stay_rejected(matrix, keys, tmp_path, pair):
    tx, rx = pair
    old = [tx.encode(LANE) for _ in range(20)]
    assert all(rx.decode(*f).ok for f in old)
    tx.secoc.close()
    restarted = Codec(matrix, sensor_side(matrix, keys, tmp_path / "tx.fv"))
    assert restarted.secoc.next_freshness("CAM_LANE") >= RESERVATION  # a new reservation: no value twice
    restarted.secoc.take_outgoing()
    assert rx.decode(*restarted.encode(LANE)).status is DecodeStatus.NOT_AUTHENTIC
    exchange(restarted.secoc, rx.secoc)
    assert rx.decode(*restarted.encode(LANE)).ok
    assert all(rx.decode(*f).status is DecodeStatus.NOT_AUTHENTIC for f in old)
    restarted.secoc.close()


def test_a_recorded_or_forged_sync_answer_is_refused(matrix, keys, tmp_path):
    tx = sensor_side(matrix, keys, tmp_path / "tx.fv")
    rx = controller_side(matrix, keys, tmp_path / "rx.fv")
    for frame in rx.take_outgoing():
        tx.on_sync_frame(*frame)
    answers = [f for f in tx.take_outgoing() if f[0] == matrix.sync.sync_id]
    assert len(answers) == len(SENSORS)
    for frame in answers:
        rx.on_sync_frame(*frame)
    assert all(r.floor is not None for r in rx.receivers.values())
    # The same answers again, to a receiver that asks anew (a restart): the nonce is not theirs.
    rx.close()
    again = controller_side(matrix, keys, tmp_path / "rx.fv")
    again.take_outgoing()
    for frame in answers:
        again.on_sync_frame(*frame)
    assert all(r.floor is None for r in again.receivers.values())
    assert again.sync_rejected == len(answers)
    # A forged answer to its real nonce: the MAC is wrong; the message is then NOT_AUTHENTIC, not waiting.
    sync = matrix.sync
    rx_cam = again.receivers["CAM_LANE"]
    data = bytearray(sync.sync_length)
    data[0:2] = matrix["CAM_LANE"].secured.secoc_data_id.to_bytes(2, "little")
    data[10:18] = rx_cam.nonces[-1]
    again.on_sync_frame(sync.sync_id, bytes(data))
    assert rx_cam.floor is None and rx_cam.sync_failed
    codec = Codec(matrix, again)
    assert codec.decode(*Codec(matrix, tx).encode(LANE)).status is DecodeStatus.NOT_AUTHENTIC
    tx.close()
    again.close()


def test_requests_are_repeated_every_few_failures_not_for_each(matrix, keys, tmp_path):
    tx = Codec(matrix, sensor_side(matrix, keys, tmp_path / "tx.fv"))
    rx = Codec(matrix, controller_side(matrix, keys, tmp_path / "rx.fv"))
    rx.secoc.take_outgoing()
    for _ in range(3 * RETRY_FRAMES):
        rx.decode(*tx.encode(LANE))
    requests = [f for f in rx.secoc.take_outgoing() if f[0] == matrix.sync.request_id]
    assert len(requests) == 3


def test_a_sync_answer_never_moves_the_freshness_back(matrix, keys, tmp_path, pair):
    tx, rx = pair
    for _ in range(50):
        assert rx.decode(*tx.encode(LANE)).ok
    floor = rx.secoc.receivers["CAM_LANE"].floor
    rx.secoc.request("CAM_LANE")
    # An honest answer from a sender whose value is behind (its file restored from a backup).
    tx.secoc._senders["CAM_LANE"].peek = 10
    exchange(tx.secoc, rx.secoc)
    assert rx.secoc.receivers["CAM_LANE"].floor == floor


MS = 1_000_000


def test_plain_loss_beyond_the_window_is_a_timeout_not_an_attack(matrix, pair):
    from hil.wire.receive import MessageMonitor

    tx, rx = pair
    monitor = MessageMonitor("CAM_LANE", 10 * MS, timeout_cycles=2.5, max_delta_counter=3, recover_frames=3)
    for k in range(10):
        assert monitor.on_frame(rx.decode(*tx.encode(LANE), t_ns=k * 10 * MS), k * 10 * MS) is Reason.OK
    for _ in range(300):
        tx.encode(LANE)  # 3 s lost
    t = 3100 * MS
    assert rx.decode(*tx.encode(LANE), t_ns=t).status is DecodeStatus.NOT_SYNCED  # out of step, and asked
    monitor.on_frame(rx.decode(*tx.encode(LANE), t_ns=t + 10 * MS), t + 10 * MS)
    assert monitor.status(t + 10 * MS) is Reason.TIMEOUT  # CTRL_STATUS 2, not 5
    for frame in rx.secoc.take_outgoing():
        tx.secoc.on_sync_frame(*frame)
    for frame in tx.secoc.take_outgoing():
        rx.secoc.on_sync_frame(*frame, t + 15 * MS)
    back = rx.decode(*tx.encode(LANE), t_ns=t + 20 * MS)
    assert back.ok  # authentic again; the E2E counter jumped, as after any loss
    assert monitor.on_frame(back, t + 20 * MS) is Reason.WRONG_SEQUENCE
    assert monitor.status(t + 20 * MS) is not Reason.NOT_AUTHENTIC


def test_forged_frames_between_the_genuine_ones_make_no_requests(matrix, pair):
    tx, rx = pair
    entry = matrix["CAM_LANE"]
    rx.secoc.take_outgoing()
    for k in range(100):
        t = k * 10 * MS
        for _ in range(50):
            data = bytearray(secrets.token_bytes(12))
            data[0] = e2e.crc(data[:8], entry.data_id)
            assert rx.decode(entry.frame_id, bytes(data), t_ns=t).status is DecodeStatus.NOT_AUTHENTIC
        assert rx.decode(*tx.encode(LANE), t_ns=t).ok
    assert rx.secoc.take_outgoing() == []


def test_forged_frames_cannot_keep_a_restarted_receiver_from_synchronising(matrix, keys, tmp_path):
    """Frames that fail verification make it ask again, but by its clock, and
    the last few nonces stay valid: the sender's answer still counts."""
    tx = Codec(matrix, sensor_side(matrix, keys, tmp_path / "tx.fv"))
    rx = Codec(matrix, controller_side(matrix, keys, tmp_path / "rx.fv"))
    entry = matrix["CAM_LANE"]
    accepted = 0
    for k in range(100):
        t = k * 10 * MS
        requests = rx.secoc.take_outgoing()
        for frame in requests:
            tx.secoc.on_sync_frame(*frame)
        answers = tx.secoc.take_outgoing()
        for _ in range(10):  # ahead of each answer (a lower ID wins arbitration)
            data = bytearray(secrets.token_bytes(12))
            data[0] = e2e.crc(data[:8], entry.data_id)
            rx.decode(entry.frame_id, bytes(data), t_ns=t)
        for frame in answers:
            rx.secoc.on_sync_frame(*frame, t)
        accepted += rx.decode(*tx.encode(LANE), t_ns=t).ok
    assert accepted >= 98


def test_requests_are_authenticated_answered_once_each_and_once_per_frame_sent(matrix, pair):
    tx, rx = pair
    tx.encode(LANE)
    tx.secoc.take_outgoing()
    request_id, data_id = matrix.sync.request_id, matrix["CAM_LANE"].secured.secoc_data_id
    for _ in range(500):  # forged: anyone may send a request, nobody without the key is answered
        tx.secoc.on_sync_frame(request_id, data_id.to_bytes(2, "little") + secrets.token_bytes(18))
    assert tx.secoc.take_outgoing() == [] and tx.secoc.requests_refused == 500
    for _ in range(50):  # authentic: one answer until the next frame of the message
        rx.secoc.request("CAM_LANE")
    requests = rx.secoc.take_outgoing()
    for frame in requests:
        tx.secoc.on_sync_frame(*frame)
    assert len(tx.secoc.take_outgoing()) == 1 and tx.secoc.sync_unanswered == 49
    tx.encode(LANE)
    tx.secoc.on_sync_frame(*requests[0])  # recorded and replayed: answered once already
    tx.secoc.on_sync_frame(*requests[1])
    assert len(tx.secoc.take_outgoing()) == 1 and tx.secoc.requests_refused == 501


def test_a_frame_repeated_byte_for_byte_is_a_stuck_sender_not_an_attack(matrix, pair):
    from hil.wire.receive import MessageMonitor

    tx, rx = pair
    monitor = MessageMonitor("CAM_LANE", 10 * MS, timeout_cycles=2.5, max_delta_counter=3, recover_frames=3)
    frame = tx.encode(LANE)
    assert monitor.on_frame(rx.decode(*frame, t_ns=0), 0) is Reason.OK
    for k in range(1, 10):
        assert monitor.on_frame(rx.decode(*frame, t_ns=k * 10 * MS), k * 10 * MS) is Reason.COUNTER_STUCK
    assert monitor.status(90 * MS) is Reason.COUNTER_STUCK and rx.secoc.rejected == 0  # 3, as on the CRC-only matrix


def test_a_spoof_on_a_slow_message_or_after_a_silence_is_still_an_attack(matrix, keys, tmp_path, pair):
    """LAT_REQUEST comes every 100 ms: a forgery 100 ms after its last frame is
    not "out of step". After a silence, the receiver asks; once the answer is
    due and has not come (the sender silenced), failures are forgeries again."""
    from hil.wire.receive import MessageMonitor

    tx, rx = pair
    entry = matrix["LAT_REQUEST"]
    request = F.LatRequest(0.0, 1.0)
    assert rx.decode(*tx.encode(request), t_ns=0).ok
    forged = bytearray(tx.encode(request._replace(target_offset_m=3.0))[1])
    forged[9:12] = bytes(3)
    assert rx.decode(entry.frame_id, bytes(forged), t_ns=100 * MS).status is DecodeStatus.NOT_AUTHENTIC
    # CAM_LANE silenced for 60 ms, then spoofed by a node that does not answer for it.
    monitor = MessageMonitor("CAM_LANE", 10 * MS, timeout_cycles=2.5, max_delta_counter=3, recover_frames=3)
    assert monitor.on_frame(rx.decode(*tx.encode(LANE), t_ns=0), 0) is Reason.OK
    statuses = []
    for k in range(6, 30):
        t = k * 10 * MS
        data = bytearray(tx.encode(LANE._replace(lat_offset_m=1.0))[1])
        data[9:12] = secrets.token_bytes(3)
        monitor.on_frame(rx.decode(matrix["CAM_LANE"].frame_id, bytes(data), t_ns=t), t)
        statuses.append(monitor.status(t))
    rx.secoc.take_outgoing()  # the requests, which nobody answers
    assert statuses[-1] is Reason.NOT_AUTHENTIC and statuses.count(Reason.NOT_AUTHENTIC) >= 15


def test_bad_files_never_hang_or_raise_past_the_error(tmp_path, keys):
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000)
    deep.chmod(0o600)
    with pytest.raises(FreshnessError):
        FreshnessStore(deep, load_keys(keys, ()))
    deep_keys = tmp_path / "deep.toml"
    deep_keys.write_text("x = " + "[" * 100_000)
    deep_keys.chmod(0o600)
    with pytest.raises(KeyFileError):
        load_keys(deep_keys, ())
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo, 0o600)
    with pytest.raises(KeyFileError, match="regular file"):
        load_keys(fifo, ())  # no writer: opening it must not wait for one


def test_the_key_fingerprint_is_no_mac_under_the_key(keys):
    loaded = load_keys(keys, ())
    key = loaded.key("CAM_LANE")
    c = cmac.CMAC(algorithms.AES128(key))
    c.update(b"hil freshness file")
    assert loaded.fingerprint("CAM_LANE") != c.finalize()[:8].hex()
    assert len({loaded.fingerprint(n) for n in PROTECTED}) == len(PROTECTED)


# -- keys and files ---------------------------------------------------------------


@pytest.mark.parametrize(
    "content, message",
    [
        ("[keys]\nCAM_LANE = 'nothex'\n", "32 hexadecimal digits"),
        ("[keys]\nCAM_LANE = '0011'\n", "32 hexadecimal digits"),
        ("[keys]\nCAM_LANE = 7\n", "32 hexadecimal digits"),
        ("[keys]\nCAM_LANE = '" + "00" * 16 + "'\n", "all zeros"),
        ("keys = 1\n", "exactly one table"),
        ("[keys]\nCAM_LANE = '" + "ab" * 16 + "'\n[more]\n", "exactly one table"),
        ("[keys\n", "not valid TOML"),
        ("[keys]\nCAM_LANE = '" + "ab" * 16 + "'\nIMU = '" + "ab" * 16 + "'\n", "the same key"),
        ("[keys]\nIMU = '" + "cd" * 16 + "'\n", "no key for CAM_LANE"),
    ],
)
def test_a_bad_key_file_is_refused_and_never_quoted(tmp_path, content, message):
    path = tmp_path / "keys.toml"
    path.write_text(content)
    path.chmod(0o600)
    with pytest.raises(KeyFileError, match=message) as err:
        load_keys(path, ("CAM_LANE",))
    assert "abab" not in str(err.value) and "cdcd" not in str(err.value)


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o660, 0o666])
def test_a_key_file_open_to_group_or_others_is_refused(tmp_path, mode):
    path = write_keys(tmp_path / "keys.toml", mode=mode)
    with pytest.raises(KeyFileError, match="chmod 600"):
        load_keys(path, ())


def test_missing_key_file_and_directory_are_refused(tmp_path):
    with pytest.raises(KeyFileError, match="no such key file"):
        load_keys(tmp_path / "nope.toml", ())
    with pytest.raises(KeyFileError, match="regular file"):
        load_keys(tmp_path, ())


def test_keys_do_not_show_in_their_repr(keys):
    loaded = load_keys(keys, PROTECTED)
    text = keys.read_text()
    assert all(line.split('"')[1] not in repr(loaded) for line in text.splitlines()[1:])


@pytest.mark.parametrize(
    "content",
    ["{", "[1, 2]", '{"CAM_LANE": -1}', '{"CAM_LANE": {"next": 1.5, "key": "x"}}',
     '{"CAM_LANE": {"next": true, "key": "x"}}', '{"CAM_LANE": {"next": 1}}', '{"CAM_LANE": {"next": -1, "key": "x"}}'],
)  # fmt: skip
def test_a_damaged_freshness_file_is_refused_not_reset(tmp_path, keys, content):
    path = tmp_path / "fv.json"
    path.write_text(content)
    path.chmod(0o600)
    with pytest.raises(FreshnessError):
        FreshnessStore(path, load_keys(keys, ()))


def test_a_missing_freshness_file_is_refused_not_started_at_zero(keys, tmp_path):
    """A counter started again under the same key would make every recorded
    frame acceptable to a receiver that restarts: a lost file means new keys."""
    with pytest.raises(FreshnessError, match="no such freshness file"):
        FreshnessStore(tmp_path / "lost.fv", load_keys(keys, ()))
    with pytest.raises(FreshnessError, match="directory does not exist"):
        FreshnessStore(tmp_path / "no" / "fv.json", load_keys(keys, ()))


def test_a_freshness_file_of_other_keys_is_refused(tmp_path, keys):
    path = tmp_path / "fv.json"
    other = write_keys(tmp_path / "other.toml")
    init_freshness(path, load_keys(other, ()), PROTECTED)
    with pytest.raises(FreshnessError, match="under this key"):
        FreshnessStore(path, load_keys(keys, ())).reserve("EPS_CMD")
    with pytest.raises(FreshnessError, match="exists"):
        init_freshness(path, load_keys(keys, ()), PROTECTED)  # made once, for new keys


def test_a_freshness_file_is_one_process_s_private_and_followed_by_no_link(tmp_path, keys):
    loaded = load_keys(keys, ())
    path = tmp_path / "fv.json"
    init_freshness(path, loaded, PROTECTED)
    store = FreshnessStore(path, loaded)
    assert store.reserve("EPS_CMD") == (0, RESERVATION)
    assert (path.stat().st_mode & 0o777) == 0o600
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".fv.json")] == []  # no temporary left
    with pytest.raises(FreshnessError, match="in use"):
        FreshnessStore(path, loaded)
    store.close()
    again = FreshnessStore(path, loaded)
    assert again.reserve("EPS_CMD") == (RESERVATION, 2 * RESERVATION)
    again.close()
    path.chmod(0o644)
    with pytest.raises(FreshnessError, match="chmod 600"):
        FreshnessStore(path, loaded)
    path.chmod(0o600)
    link = tmp_path / "link.fv"
    link.symlink_to(path)
    with pytest.raises(FreshnessError, match="symbolic link"):
        FreshnessStore(link, loaded)


def test_a_key_file_of_another_user_or_behind_a_link_is_refused(tmp_path, keys):
    link = tmp_path / "link.toml"
    link.symlink_to(keys)
    with pytest.raises(KeyFileError, match="symbolic link"):
        load_keys(link, ())
    if os.geteuid() == 0:  # only root can give a file away
        os.chown(keys, 4242, -1)
        with pytest.raises(KeyFileError, match="another user"):
            load_keys(keys, ())


# -- configuration ------------------------------------------------------------------


def secured_config(tmp_path, keys=None, fv_name="ctrl.fv") -> ControllerConfig:
    keys = keys or write_keys(tmp_path / "keys.toml")
    return replace(ControllerConfig(), dbc=SECOC_DBC, secoc=SecocConfig(keys, tmp_path / fv_name))


def test_the_matrix_and_the_keys_go_together(tmp_path, keys):
    with pytest.raises(UserError, match="needs a key file"):
        Controller(replace(ControllerConfig(), dbc=SECOC_DBC))
    with pytest.raises(UserError, match="authenticates nothing"):
        Controller(replace(ControllerConfig(), secoc=SecocConfig(keys, tmp_path / "fv")))
    with pytest.raises(UserError, match="go together"):
        SecocConfig(keys, None)


def test_hil_run_says_error_for_a_key_file_open_to_others(tmp_path):
    keys = write_keys(tmp_path / "keys.toml", mode=0o644)
    config = tmp_path / "c.toml"
    config.write_text(f'dbc = "{SECOC_DBC}"\n[secoc]\nkey_file = "keys.toml"\nfreshness_file = "fv.json"\n')
    proc = subprocess.run(
        [sys.executable, "-m", "hil", "run", "--config", str(config), "--interface", "virtual", "--lockstep",
         "--max-cycles", "1"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert "error:" in proc.stderr and "chmod 600" in proc.stderr and "Traceback" not in proc.stderr
    assert keys.read_text().split('"')[1] not in proc.stderr


def test_a_matrix_that_secures_only_some_inputs_is_refused(tmp_path):
    text = SECOC_DBC.read_text().replace('BA_ "SecOCDataID" BO_ 304 8496;', "")
    assert text != SECOC_DBC.read_text()
    path = tmp_path / "half.dbc"
    path.write_text(text)
    with pytest.raises(MatrixError):
        CanMatrix(path)


def test_a_mac_shorter_than_24_bits_is_refused(tmp_path):
    text = SECOC_DBC.read_text().replace(
        "SG_ IMU_MAC : 79|24@0+ (1,0) [0|16777215]", "SG_ IMU_MAC : 79|16@0+ (1,0) [0|65535]"
    )
    path = tmp_path / "short.dbc"
    path.write_text(text)
    with pytest.raises(MatrixError, match="at least 24 bits"):
        CanMatrix(path)


def test_hostile_frames_on_every_id_never_raise_in_either_node(matrix, keys, tmp_path):
    """Random lengths and bytes on the secured and the sync IDs, and each node's
    own frames echoed back to it (udp_multicast does that)."""
    import random

    from plant.emulator import Emulator
    from plant.scenario import load_scenario

    config = replace(ControllerConfig(), dbc=SECOC_DBC, secoc=SecocConfig(keys, tmp_path / "c.fv"))
    fresh(tmp_path / "c.fv", keys)
    ctl = Controller(config)
    em = Emulator(load_scenario("lane_change"), matrix, secoc=sensor_side(matrix, keys, tmp_path / "p.fv"))
    rng = random.Random(5)
    ids = [*(matrix[n].frame_id for n in PROTECTED), matrix.sync.sync_id, matrix.sync.request_id]
    for i in range(3000):
        frame_id = rng.choice(ids)
        data = rng.randbytes(rng.choice((0, 1, 8, 10, 12, 26, 32, 64)))
        ctl.on_frame(frame_id, data, i * 1_000_000, is_remote=i % 97 == 0, is_error=i % 89 == 0)
        em.on_frame(frame_id, data)
    for frame in em.frames(lockstep=False):
        em.on_frame(*frame)  # its own sensor frames, echoed
    result = ctl.tick(5_000_000_000)
    for frame in (result.frame, *ctl.outgoing()):
        ctl.on_frame(*frame, 5_000_000_000)  # its own EPS_CMD and requests, echoed
    assert ctl.state is not F.ControllerState.FAULT
    assert ctl.secoc.rejected + ctl.secoc.sync_rejected + ctl.secoc.receivers["CAM_LANE"].unsynced > 0
    assert em.eps.watchdog.dropped > 0
    assert em.last_command is None  # nothing random was ever applied


def test_hil_keys_makes_private_keys_and_their_freshness_files_and_overwrites_nothing(tmp_path):
    def hil(*args):
        return subprocess.run([sys.executable, "-m", "hil", "keys", *args], capture_output=True, text=True, timeout=120)

    keys, ctl, plant = tmp_path / "k.toml", tmp_path / "c.fv", tmp_path / "p.fv"
    proc = hil("new", str(keys), "--controller", str(ctl))
    assert proc.returncode == 0, proc.stderr
    assert (keys.stat().st_mode & 0o777) == 0o600 and (ctl.stat().st_mode & 0o777) == 0o600
    assert set(json.loads(ctl.read_text())) == {"EPS_CMD"}  # the counters of what the controller sends, only
    assert keys.read_text().split('"')[1] not in proc.stdout + proc.stderr
    again = hil("new", str(keys))
    assert again.returncode == 2 and "error:" in again.stderr and "exists" in again.stderr
    assert hil("freshness", str(keys), str(plant), "--for", "plant").returncode == 0  # the plant's node
    assert set(json.loads(plant.read_text())) == set(PROTECTED[1:])
    again = hil("freshness", str(keys), str(plant), "--for", "plant")
    assert again.returncode == 2 and "exists" in again.stderr and "Traceback" not in again.stderr
    store = FreshnessStore(plant, load_keys(keys, ()))
    assert store.reserve("CAM_LANE") == (0, RESERVATION)
    with pytest.raises(FreshnessError, match="no counter of EPS_CMD"):
        store.reserve("EPS_CMD")
    store.close()


@pytest.mark.parametrize("case", ["no-keys", "no-freshness", "open-keys", "lost-freshness", "keys-on-classic"])
def test_plant_run_refuses_bad_keys_with_an_error(tmp_path, case):
    keys = write_keys(tmp_path / "keys.toml", mode=0o644 if case == "open-keys" else 0o600)
    fv = tmp_path / "plant.fv"
    if case != "lost-freshness":
        fresh(fv, keys) if case != "open-keys" else None
    args = {
        "no-keys": ["--dbc", str(SECOC_DBC)],
        "no-freshness": ["--dbc", str(SECOC_DBC), "--keys", str(keys)],
        "open-keys": ["--dbc", str(SECOC_DBC), "--keys", str(keys), "--freshness", str(fv)],
        "lost-freshness": ["--dbc", str(SECOC_DBC), "--keys", str(keys), "--freshness", str(fv)],
        "keys-on-classic": ["--keys", str(keys), "--freshness", str(fv)],
    }[case]
    proc = subprocess.run(
        [sys.executable, "-m", "plant", "run", "--interface", "virtual", "--lockstep", "--duration", "0.1", *args],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "error:" in proc.stderr and "Traceback" not in proc.stderr
    assert keys.read_text().split('"')[1] not in proc.stderr


def test_a_biased_sensor_is_its_own_sender_a_spoof_is_not(matrix, pair):
    """The plant's ``bias`` fault is a sensor gone wrong: a step in its value,
    sent with the sender's own key, so authentication must let it through (the
    inputs' plausibility checks are what can find it). A ``spoof`` of the same
    size, the attacker's, has no key."""
    from plant.faults import Fault, FaultInjector

    tx, rx = pair
    imu = F.Imu(0.1, 1.0)
    for kind in ("bias", "spoof"):
        injector = FaultInjector((Fault(kind, 1.0, 2.0, "IMU", value=0.03),), tx, seed=0)
        seen = []
        for t_s in (0.5, 0.99, 1.0, 1.5, 2.99, 3.0):
            (frame,) = injector.encode("IMU", imu, t_s)
            result = rx.decode(*frame, t_ns=int(t_s * 1e9))
            seen.append((result.status, None if result.record is None else round(result.record.yaw_rate_rps, 5)))
        ok = DecodeStatus.OK
        if kind == "bias":  # a step, at the fault's start, until its end
            assert seen == [(ok, 0.1), (ok, 0.1), (ok, 0.13), (ok, 0.13), (ok, 0.13), (ok, 0.1)]
        else:
            assert seen[:2] == [(ok, 0.1)] * 2 and seen[2][0] is DecodeStatus.NOT_AUTHENTIC
            assert all(status is not ok for status, _ in seen[2:5])  # then out of step: never believed
