"""Fault injection: what the plant does to its own frames and its EPS, each
fault with a start time and a duration, several at once.

On the command line: ``--fault KIND@START+DURATION[:key=value,...]``, e.g.
``--fault loss@10+0.5:message=CAM_LANE,rate=1`` or ``--fault driver_torque@12+1:value=5``.
In a scenario file: ``faults = [{kind = "loss", start_s = 10, duration_s = 0.5, message = "CAM_LANE"}]``.

Kinds (``message`` picks the frame they act on, CAM_LANE by default):

- ``loss``: drop frames with probability ``rate`` (1: a burst);
- ``delay``: hold frames back ``value`` periods (default 3, at most 100);
- ``repeat``: send the previous frame again instead of the new one;
- ``reorder``: swap each pair of consecutive frames;
- ``corrupt_crc``: flip a bit of the CRC;
- ``counter_stuck``: keep the alive counter at the last value sent before the fault;
- ``counter_skip``: advance the counter by ``value`` (default 5, 1..15) per frame;
- ``sensor_stuck``: freeze the values (counter and CRC stay right);
- ``out_of_range``: send the first signal at ``value`` (default: twice its limit), outside
  its DBC range but inside what its bits can carry;
- ``nan``: the sensor yields NaN; it goes on the wire as the signal's largest
  raw value (fixed-point signals cannot carry a NaN), outside its range;
- ``eps_not_ready``, ``eps_fault``: the EPS reports that state and does not follow;
- ``driver_torque``: the driver applies ``value`` Nm (default 5, within the DBC's range) at the wheel;
- ``flood``: ``value`` random frames per period (default 200, at most 2000) on top: random
  IDs, lengths and payloads, and our own IDs with wrong CRCs;
- ``bias``: the message's first signal offset by ``value`` (required, in its unit: rad/s for
  the IMU's yaw rate) from the fault's start, as a step: a sensor gone wrong (a gyro's bias
  jumping with temperature, a camera knocked out of calibration), so the sender's own
  counter, CRC and MAC stay right.

Attacks, for the authenticated matrix (``dbc/hil_secoc.dbc``) and against the
CRC-only one, where they succeed; each replaces the real sender's frames, as
an attacker who silenced it (a bus-off attack) would:

- ``spoof``: the message's first signal offset by up to ``value`` (default 1, in its unit:
  1 m of lateral offset for CAM_LANE), ramped in over the fault so that no plausibility
  check sees a jump, with a right CRC and counter; no key, so a random MAC;
- ``replay``: the frames of ``value`` seconds ago (default 1, 0.01..10) again, as recorded;
- ``forge_flood``: ``value`` frames per period (default 20, at most 2000) on top, on the
  message's ID: random payloads with a right CRC, random freshness and MAC bits.

Only these nine take a ``value``; every value is checked when the fault is made
(and against the CAN matrix when the plant starts), never found bad mid-run.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from hil.errors import UserError
from hil.wire import e2e
from hil.wire.codec import Codec
from hil.wire.frames import EpsState

KINDS = (
    "loss", "delay", "repeat", "reorder", "corrupt_crc", "counter_stuck", "counter_skip", "sensor_stuck",
    "out_of_range", "nan", "eps_not_ready", "eps_fault", "driver_torque", "flood", "spoof", "replay", "forge_flood",
    "bias",
)  # fmt: skip
FRAME_KINDS = (*KINDS[:10], "spoof", "replay", "forge_flood", "bias")
TARGETS = ("CAM_LANE", "IMU", "VEH_SPEED", "EPS_STATUS", "LAT_REQUEST")
#: the kinds that take a value
VALUE_KINDS = (
    "delay", "counter_skip", "out_of_range", "driver_torque", "flood", "spoof", "replay", "forge_flood", "bias",
)  # fmt: skip
#: A replay from further back needs the plant to hold that much of the drive.
MAX_REPLAY_S = 10.0
#: A delay longer than a second is a lost message to any receiver (timeouts are
#: a few periods), and the plant holds every delayed frame meanwhile.
MAX_DELAY_PERIODS = 100
#: The alive counter is 4 bits: a skip of 16 is no skip, 17 the same as 1.
MAX_COUNTER_SKIP = e2e.COUNTER_MODULO - 1
#: Frames per 10 ms period. A saturated 1 Mbit/s classic CAN bus carries about
#: 210 (the shortest frame is 47 bits with its gap), the default is 200; 2000 is
#: ten times any real bus, and what the flood test uses. Each frame costs the
#: plant about 20 us to make and send, so 2000 already stretch a period to about
#: 40 ms; 1e6 made one period take 20 s.
MAX_FLOOD_FRAMES = 2000


@dataclass(frozen=True)
class Fault:
    kind: str
    start_s: float
    duration_s: float
    message: str = "CAM_LANE"
    rate: float = 1.0
    value: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise UserError(f"unknown fault kind {self.kind!r} (known: {', '.join(KINDS)})")
        if not (math.isfinite(self.start_s) and self.start_s >= 0):
            raise UserError(f"fault {self.kind}: start must be >= 0 s")
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise UserError(f"fault {self.kind}: duration must be positive")
        if self.message not in TARGETS:
            raise UserError(f"fault {self.kind}: message must be one of {', '.join(TARGETS)}")
        if not 0 < self.rate <= 1:
            raise UserError(f"fault {self.kind}: rate must be in (0, 1]")
        if self.value is not None:
            self._check_value(self.value)
        elif self.kind == "bias":  # no offset that is right for every message's unit
            raise UserError("fault bias: needs a value, the offset in the signal's unit (e.g. value=0.02 rad/s)")

    def _check_value(self, v: float) -> None:
        """What can be checked without the CAN matrix; :func:`check_against` does the rest."""
        if self.kind not in VALUE_KINDS:
            raise UserError(f"fault {self.kind} takes no value (only {', '.join(VALUE_KINDS)} do)")
        if not math.isfinite(v):
            raise UserError(f"fault {self.kind}: value must be finite, got {v!r}")
        if self.kind == "delay" and not _whole(v, 1, MAX_DELAY_PERIODS):
            raise UserError(
                f"fault delay: value must be a whole number of periods in 1..{MAX_DELAY_PERIODS}, got {v:g}"
            )
        if self.kind == "counter_skip" and not _whole(v, 1, MAX_COUNTER_SKIP):
            raise UserError(f"fault counter_skip: value must be a whole number in 1..{MAX_COUNTER_SKIP}, got {v:g}")
        if self.kind in ("flood", "forge_flood") and not _whole(v, 1, MAX_FLOOD_FRAMES):
            raise UserError(
                f"fault {self.kind}: value must be a whole number of frames per period in 1..{MAX_FLOOD_FRAMES}, "
                f"got {v:g}"
            )
        if self.kind == "replay" and not 0.01 <= v <= MAX_REPLAY_S:
            raise UserError(f"fault replay: value must be 0.01..{MAX_REPLAY_S:g} s back, got {v:g}")

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    def active(self, t_s: float) -> bool:
        return self.start_s <= t_s + 1e-9 < self.end_s


def _whole(v: float, lo: int, hi: int) -> bool:
    return float(v).is_integer() and lo <= v <= hi


def check_against(fault: Fault, matrix) -> None:
    """Refuse a value the fault's signal cannot carry: it would fail to encode mid-run."""
    if fault.value is None:
        return
    if fault.kind == "driver_torque":
        entry = matrix["EPS_STATUS"]
        i = next(i for i, field in enumerate(entry.spec.fields) if field.attr == "driver_torque_nm")
        lo, hi = entry.minimum[i], entry.maximum[i]
        if not lo <= fault.value <= hi:  # beyond it the controller sees an out-of-range frame, not a driver
            raise UserError(
                f"fault driver_torque: value {fault.value:g} Nm is outside {entry.signals[i]}'s range [{lo:g}, {hi:g}]"
            )
    elif fault.kind in ("spoof", "bias"):
        entry = matrix[fault.message]
        i = _first_number(entry)
        if abs(fault.value) > entry.maximum[i] - entry.minimum[i]:
            raise UserError(
                f"fault {fault.kind}: an offset of {fault.value:g} is more than {entry.signals[i]}'s whole range "
                f"[{entry.minimum[i]:g}, {entry.maximum[i]:g}]"
            )
    elif fault.kind == "out_of_range":
        entry = matrix[fault.message]
        i = _first_number(entry)
        lo, hi = _carried(entry, i)
        if not lo <= fault.value <= hi:
            raise UserError(
                f"fault out_of_range: value {fault.value:g} is beyond what {entry.signals[i]} can carry "
                f"([{lo:g}, {hi:g}] in its bits)"
            )
        if entry.minimum[i] <= fault.value <= entry.maximum[i]:
            raise UserError(
                f"fault out_of_range: value {fault.value:g} is inside {entry.signals[i]}'s range "
                f"[{entry.minimum[i]:g}, {entry.maximum[i]:g}]: not a fault"
            )


def _first_number(entry) -> int:
    """The index of the message's first numeric signal: what ``out_of_range``, ``nan``, ``spoof``, ``bias`` act on."""
    return next(i for i, field in enumerate(entry.spec.fields) if field.kind is float)


def _carried(entry, i: int) -> tuple[float, float]:
    """The physical values signal ``i``'s bits can carry, in or out of its DBC range."""
    signal = entry.message.get_signal_by_name(entry.signals[i])
    if signal.is_signed:
        raw_lo, raw_hi = -(1 << (signal.length - 1)), (1 << (signal.length - 1)) - 1
    else:
        raw_lo, raw_hi = 0, (1 << signal.length) - 1
    ends = (raw_lo * signal.scale + signal.offset, raw_hi * signal.scale + signal.offset)
    return min(ends), max(ends)


def parse_fault(spec: str) -> Fault:
    """``KIND@START+DURATION[:key=value,...]``."""
    try:
        head, _, options = spec.partition(":")
        kind, _, when = head.partition("@")
        start, _, duration = when.partition("+")
        kwargs: dict = {"kind": kind, "start_s": float(start), "duration_s": float(duration)}
        for item in filter(None, options.split(",")):
            key, _, val = item.partition("=")
            if key == "message":
                kwargs["message"] = val
            elif key in ("rate", "value"):
                kwargs[key] = float(val)
            else:
                raise UserError(f"fault {spec!r}: unknown option {key!r} (message, rate, value)")
    except ValueError:
        raise UserError(f"fault {spec!r}: expected KIND@START+DURATION[:key=value,...]") from None
    return Fault(**kwargs)


class FaultInjector:
    """Encodes the plant's records into frames, doing to them what the active faults say."""

    def __init__(self, faults: tuple[Fault, ...], codec: Codec, seed: int) -> None:
        for fault in faults:
            check_against(fault, codec.matrix)
        self.faults = faults
        self.codec = codec
        self.rng = np.random.default_rng(seed + 7919)
        self._last: dict[str, tuple[int, bytes]] = {}  # the last frame sent, per message
        self._held: dict[str, deque] = {}  # delayed or reordered frames, per message
        self._frozen: dict[tuple[int, str], object] = {}  # sensor_stuck: the record at the start
        self._counter: dict[tuple[int, str], int] = {}  # counter_stuck / counter_skip state
        # replay: per replay fault, the frames of its message over its last seconds (what an attacker records)
        self._recorded: dict[int, deque] = {}
        for i, f in enumerate(faults):
            if f.kind == "replay":
                periods = int(round((1.0 if f.value is None else f.value) / (codec.matrix[f.message].cycle_ns * 1e-9)))
                self._recorded[i] = deque(maxlen=max(periods, 1) + 1)

    def active(self, t_s: float) -> list[tuple[int, Fault]]:
        return [(i, f) for i, f in enumerate(self.faults) if f.active(t_s)]

    def apply_eps(self, eps, t_s: float) -> None:
        """Set the EPS's forced state and the driver's torque for this period."""
        forced, torque = None, 0.0
        for _, f in self.active(t_s):
            if f.kind == "eps_not_ready":
                forced = EpsState.NOT_READY
            elif f.kind == "eps_fault":
                forced = EpsState.FAULT
            elif f.kind == "driver_torque":
                torque = 5.0 if f.value is None else f.value
        eps.forced_state = forced
        if forced is not None:
            eps.state = forced  # reported in this period's EPS_STATUS already
        eps.driver_torque_nm = torque

    def encode(self, name: str, record, t_s: float) -> list[tuple[int, bytes]]:
        """The frames to send for ``record`` of message ``name`` in this period."""
        faults = [(i, f) for i, f in self.active(t_s) if f.kind in FRAME_KINDS and f.message == name]
        for i, f in faults:
            if f.kind == "sensor_stuck":
                record = self._frozen.setdefault((i, name), record)
            elif f.kind == "out_of_range":
                record = self._out_of_range(name, record, f.value)
            elif f.kind == "nan":
                record = self._out_of_range(name, record, None, raw_max=True)
            elif f.kind == "spoof":  # ramped in, as an attacker who stays under the plausibility checks would
                share = min(1.0, (t_s - f.start_s) / f.duration_s)
                record = self._spoofed(name, record, share * (1.0 if f.value is None else f.value))
            elif f.kind == "bias":  # a step, from the sender itself: its frame stays genuine
                record = self._spoofed(name, record, f.value)
        counter = None
        for i, f in faults:
            key = (i, name)
            if f.kind == "counter_stuck":  # stuck at the last value sent: the first faulty frame repeats it
                counter = self._counter.setdefault(key, (self.codec.next_counter(name) - 1) % e2e.COUNTER_MODULO)
            elif f.kind == "counter_skip":
                step = int(5 if f.value is None else f.value)
                counter = (self._counter.get(key, self.codec.next_counter(name)) + step) % e2e.COUNTER_MODULO
                self._counter[key] = counter
        frame = self.codec.encode(record, counter, strict=False)
        for i, ring in self._recorded.items():
            if self.faults[i].message == name:
                ring.append(frame)  # the genuine frame, before any fault
        previous = self._last.get(name)
        self._last[name] = frame
        forged = []
        for i, f in faults:
            if f.kind == "spoof":
                frame = self._without_key(frame)
            elif f.kind == "replay":
                frame = self._recorded[i][0]  # the oldest held: value seconds ago (or the start of the run)
            elif f.kind == "forge_flood":
                forged += self._forgeries(name, int(20 if f.value is None else f.value))
        for _, f in faults:
            if f.kind == "repeat" and previous is not None:
                frame = previous
                self._last[name] = previous
            elif f.kind == "corrupt_crc":
                data = bytearray(frame[1])
                data[0] ^= 1 << int(self.rng.integers(8))
                frame = (frame[0], bytes(data))
        out = [frame]
        for _, f in faults:
            if f.kind == "loss" and self.rng.random() < f.rate:
                out = []
            elif f.kind == "delay":
                held = self._held.setdefault(name, deque())
                held.extend(out)
                steps = int(3 if f.value is None else f.value)
                out = [held.popleft()] if len(held) > steps else []
            elif f.kind == "reorder":
                held = self._held.setdefault(name, deque())
                if held:
                    out = out + [held.popleft()]  # this period's frame first, then the one held back
                else:
                    held.extend(out)
                    out = []
        if not any(f.kind in ("delay", "reorder") for _, f in faults) and self._held.get(name):
            out = list(self._held.pop(name)) + out  # a delay or reordering ended: what was held goes now
        return forged + out

    def _spoofed(self, name: str, record, offset: float):
        """``record`` with its first numeric signal moved by ``offset``, kept in its range."""
        entry = self.codec.matrix[name]
        i = _first_number(entry)
        v = min(max(record[i] + offset, entry.minimum[i]), entry.maximum[i])
        return record._replace(**{entry.spec.fields[i].attr: v})

    def _without_key(self, frame: tuple[int, bytes]) -> tuple[int, bytes]:
        """What a forger without the key sends: the right CRC and counter, the
        freshness a receiver expects, random MAC bits (in the CRC-only matrix, the frame as it is)."""
        entry = self.codec.matrix.by_frame_id[frame[0]]
        sec = entry.secured
        if sec is None:
            return frame
        data = bytearray(frame[1])
        data[sec.mac_offset : sec.mac_offset + sec.mac_bytes] = self.rng.bytes(sec.mac_bytes)
        return frame[0], bytes(data)

    def _forgeries(self, name: str, n: int) -> list[tuple[int, bytes]]:
        """``n`` frames on ``name``'s ID with random payloads and a right CRC (and random SecOC bits)."""
        entry = self.codec.matrix[name]
        out = []
        for _ in range(n):
            data = bytearray(self.rng.bytes(entry.message.length))
            data[0] = e2e.crc(data[:8], entry.data_id)
            out.append((entry.frame_id, bytes(data)))
        return out

    def _out_of_range(self, name: str, record, value: float | None, raw_max: bool = False):
        """``record`` with its first numeric signal beyond its range."""
        entry = self.codec.matrix[name]
        i = _first_number(entry)
        largest = _carried(entry, i)[1]
        if raw_max:
            v = largest
        else:
            v = min(2 * entry.maximum[i], largest) if value is None else value
        return record._replace(**{entry.spec.fields[i].attr: v})

    def flood(self, t_s: float) -> list[tuple[int, bytes]]:
        """Random frames to add in this period."""
        out = []
        for _, f in self.active(t_s):
            if f.kind != "flood":
                continue
            ids = list(self.codec.matrix.by_frame_id)
            for _ in range(int(200 if f.value is None else f.value)):
                if self.rng.random() < 0.5:
                    frame_id = int(self.rng.choice(ids))
                    data = bytearray(self.rng.bytes(8))
                    entry = self.codec.matrix.by_frame_id[frame_id]
                    if e2e.crc_ok(data, entry.data_id):
                        data[0] ^= 0x01  # "valid IDs with bad CRCs": never a right one by chance
                    out.append((frame_id, bytes(data)))
                else:
                    frame_id = int(self.rng.integers(0x800))
                    if frame_id in self.codec.matrix.by_frame_id:
                        continue
                    out.append((frame_id, self.rng.bytes(int(self.rng.integers(9)))))
        return out
