"""Fault injection: what the plant does to its own frames and its EPS, each
fault with a start time and a duration, several at once.

On the command line: ``--fault KIND@START+DURATION[:key=value,...]``, e.g.
``--fault loss@10+0.5:message=CAM_LANE,rate=1`` or ``--fault driver_torque@12+1:value=5``.
In a scenario file: ``faults = [{kind = "loss", start_s = 10, duration_s = 0.5, message = "CAM_LANE"}]``.

Kinds (``message`` picks the frame they act on, CAM_LANE by default):

- ``loss``: drop frames with probability ``rate`` (1: a burst);
- ``delay``: hold frames back ``value`` periods (default 3);
- ``repeat``: send the previous frame again instead of the new one;
- ``reorder``: swap each pair of consecutive frames;
- ``corrupt_crc``: flip a bit of the CRC;
- ``counter_stuck``: keep the alive counter at the last value sent before the fault;
- ``counter_skip``: advance the counter by ``value`` (default 5) per frame;
- ``sensor_stuck``: freeze the values (counter and CRC stay right);
- ``out_of_range``: send the first signal at ``value`` (default: twice its limit);
- ``nan``: the sensor yields NaN; it goes on the wire as the signal's largest
  raw value (fixed-point signals cannot carry a NaN), outside its range;
- ``eps_not_ready``, ``eps_fault``: the EPS reports that state and does not follow;
- ``driver_torque``: the driver applies ``value`` Nm (default 5) at the wheel;
- ``flood``: ``value`` random frames per period (default 200) on top: random
  IDs, lengths and payloads, and our own IDs with wrong CRCs.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from hil.can import e2e
from hil.can.codec import Codec
from hil.can.frames import EpsState
from hil.errors import UserError

KINDS = (
    "loss", "delay", "repeat", "reorder", "corrupt_crc", "counter_stuck", "counter_skip", "sensor_stuck",
    "out_of_range", "nan", "eps_not_ready", "eps_fault", "driver_torque", "flood",
)  # fmt: skip
FRAME_KINDS = KINDS[:10]
TARGETS = ("CAM_LANE", "IMU", "VEH_SPEED", "EPS_STATUS", "LAT_REQUEST")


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

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    def active(self, t_s: float) -> bool:
        return self.start_s <= t_s + 1e-9 < self.end_s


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
        self.faults = faults
        self.codec = codec
        self.rng = np.random.default_rng(seed + 7919)
        self._last: dict[str, tuple[int, bytes]] = {}  # the last frame sent, per message
        self._held: dict[str, deque] = {}  # delayed or reordered frames, per message
        self._frozen: dict[tuple[int, str], object] = {}  # sensor_stuck: the record at the start
        self._counter: dict[tuple[int, str], int] = {}  # counter_stuck / counter_skip state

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
        previous = self._last.get(name)
        self._last[name] = frame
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
        return out

    def _out_of_range(self, name: str, record, value: float | None, raw_max: bool = False):
        """``record`` with its first numeric signal beyond its range."""
        entry = self.codec.matrix[name]
        i = next(i for i, field in enumerate(entry.spec.fields) if field.kind is float)
        signal = entry.message.get_signal_by_name(entry.signals[i])
        raw = (1 << (signal.length - 1)) - 1 if signal.is_signed else (1 << signal.length) - 1
        largest = raw * signal.scale + signal.offset  # what the bits can carry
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
