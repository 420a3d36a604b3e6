"""The CAN matrix: ``dbc/hil.dbc`` loaded once with cantools and checked against
what the code needs, so that a mismatch fails at start-up, not on the bus."""

from __future__ import annotations

import enum
from dataclasses import dataclass
from pathlib import Path

import cantools
from cantools.database.can import Message

from hil.errors import UserError
from hil.wire import frames

DEFAULT_DBC = Path(__file__).resolve().parents[2] / "dbc" / "hil.dbc"
FRAME_LENGTH = 8


class MatrixError(UserError):
    """The DBC does not define what the code needs."""


class Overflow(enum.Enum):
    ERROR = "error"  #: a value outside the signal's range is a bug: refuse to send it
    SATURATE = "saturate"  #: clamp to the range (diagnostic times, iteration counts)
    WRAP = "wrap"  #: send modulo the range (running counts)


@dataclass(frozen=True)
class Field:
    attr: str  #: field of the record
    signal: str  #: signal name in the DBC, without the message prefix
    resolution: float | None = None  #: the coarsest scale the numbers tolerate
    kind: type = float  #: float, bool, int or an IntEnum
    overflow: Overflow = Overflow.ERROR


@dataclass(frozen=True)
class MessageSpec:
    name: str
    record: type
    fields: tuple[Field, ...]


# What the code needs from the DBC. The resolutions come from the paper's
# numbers: steer limit 0.007 rad, rate limit 0.0007 rad per 10 ms.
SPECS: tuple[MessageSpec, ...] = (
    MessageSpec(
        "EPS_CMD",
        frames.SteerCommand,
        (Field("angle_rad", "SteerAngleReq", 1e-5), Field("active", "Active", kind=bool)),
    ),
    MessageSpec(
        "CAM_LANE",
        frames.CameraLane,
        (
            Field("lat_offset_m", "LatOffsetLA", 1e-3),
            Field("heading_err_rad", "HeadingErr", 1e-4),
            Field("curvature_1pm", "Curvature", 1e-5),
            Field("quality", "Quality", kind=frames.LaneQuality),
        ),
    ),
    MessageSpec(
        "IMU",
        frames.Imu,
        (Field("yaw_rate_rps", "YawRate", 1e-4), Field("lat_accel_mps2", "LatAccel", 1e-2)),
    ),
    MessageSpec("VEH_SPEED", frames.VehicleSpeed, (Field("speed_mps", "Speed", 0.1),)),
    MessageSpec(
        "EPS_STATUS",
        frames.EpsStatus,
        (
            Field("state", "State", kind=frames.EpsState),
            Field("steer_angle_rad", "SteerAngle", 1e-5),
            Field("driver_torque_nm", "DriverTorque", 0.1),
        ),
    ),
    MessageSpec(
        "LAT_REQUEST",
        frames.LatRequest,
        (Field("target_offset_m", "TargetOffset", 1e-3), Field("duration_s", "Duration", 0.1)),
    ),
    MessageSpec(
        "CTRL_STATUS",
        frames.ControllerStatus,
        (
            Field("state", "State", kind=frames.ControllerState),
            Field("reason", "Reason", kind=int),
            Field("cycle_time_us", "CycleTime", 1, int, Overflow.SATURATE),
            Field("solve_time_us", "SolveTime", 1, int, Overflow.SATURATE),
            Field("qp_iterations", "QpIterations", 1, int, Overflow.SATURATE),
            Field("deadline_misses", "DeadlineMisses", 1, int, Overflow.WRAP),
            Field("limited", "Limited", kind=bool),
        ),
    ),
    MessageSpec("SIM_STEP", frames.SimStep, (Field("step", "Step", 1, int, Overflow.WRAP),)),
)


@dataclass(frozen=True)
class MessageEntry:
    """One message of the matrix, resolved against its spec."""

    spec: MessageSpec
    message: Message
    frame_id: int
    data_id: int
    cycle_ns: int
    signals: tuple[str, ...]  #: full signal names, in the order of ``spec.fields``
    minimum: tuple[float, ...]
    maximum: tuple[float, ...]
    crc_signal: str
    counter_signal: str
    converters: tuple  #: per field, from the decoded number to the record's type

    @property
    def name(self) -> str:
        return self.spec.name


def _converter(kind: type):
    if kind in (float, bool):
        return kind
    return lambda v: kind(int(v))  # int and the IntEnums: raw integers on the wire


class CanMatrix:
    """The loaded and checked matrix: entries by name, frame ID and record type."""

    def __init__(self, path: str | Path = DEFAULT_DBC) -> None:
        self.path = Path(path)
        try:
            db = cantools.database.load_file(self.path, database_format="dbc", strict=True)
        except FileNotFoundError as err:
            raise MatrixError(f"{self.path}: no such file") from err
        except Exception as err:  # cantools raises several parser and layout errors
            raise MatrixError(f"{self.path}: cannot load the CAN matrix: {err}") from err
        self.database = db
        entries = [self._resolve(db, spec) for spec in SPECS]
        data_ids = [e.data_id for e in entries]
        if len(set(data_ids)) != len(data_ids):
            raise MatrixError(f"{self.path}: every message needs its own E2EDataID")
        self.by_name = {e.name: e for e in entries}
        self.by_frame_id = {e.frame_id: e for e in entries}
        self.by_record = {e.spec.record: e for e in entries}

    def __getitem__(self, name: str) -> MessageEntry:
        return self.by_name[name]

    def _resolve(self, db, spec: MessageSpec) -> MessageEntry:
        where = f"{self.path}: message {spec.name}"
        try:
            msg = db.get_message_by_name(spec.name)
        except KeyError:
            raise MatrixError(f"{where} is missing") from None
        if msg.length != FRAME_LENGTH or msg.is_extended_frame or msg.is_fd:
            raise MatrixError(f"{where} must be a classic 8-byte frame with an 11-bit ID")
        crc = self._signal(msg, f"{spec.name}_CRC", where)
        counter = self._signal(msg, f"{spec.name}_Counter", where)
        if (crc.start, crc.length, crc.byte_order, crc.is_signed) != (0, 8, "little_endian", False):
            raise MatrixError(f"{where}: {crc.name} must be the unsigned byte 0 (0|8@1+)")
        if (counter.start, counter.length, counter.byte_order, counter.is_signed) != (8, 4, "little_endian", False):
            raise MatrixError(f"{where}: {counter.name} must be the low nibble of byte 1 (8|4@1+)")
        attrs = msg.dbc.attributes if msg.dbc is not None else {}
        if "E2EDataID" not in attrs:
            raise MatrixError(f"{where} has no E2EDataID attribute")
        if not msg.cycle_time:
            raise MatrixError(f"{where} has no GenMsgCycleTime attribute")
        names, lows, highs = [], [], []
        for field in spec.fields:
            sig = self._signal(msg, f"{spec.name}_{field.signal}", where)
            if field.resolution is not None and sig.scale > field.resolution * (1 + 1e-9):
                raise MatrixError(
                    f"{where}: {sig.name} has a resolution of {sig.scale:g}, needs {field.resolution:g} or finer"
                )
            if sig.minimum is None or sig.maximum is None:
                raise MatrixError(f"{where}: {sig.name} needs a [min|max] range")
            names.append(sig.name)
            lows.append(float(sig.minimum))
            highs.append(float(sig.maximum))
        return MessageEntry(
            spec=spec,
            message=msg,
            frame_id=msg.frame_id,
            data_id=int(attrs["E2EDataID"].value),
            cycle_ns=int(msg.cycle_time) * 1_000_000,
            signals=tuple(names),
            minimum=tuple(lows),
            maximum=tuple(highs),
            crc_signal=crc.name,
            counter_signal=counter.name,
            converters=tuple(_converter(f.kind) for f in spec.fields),
        )

    @staticmethod
    def _signal(msg: Message, name: str, where: str):
        try:
            return msg.get_signal_by_name(name)
        except KeyError:
            raise MatrixError(f"{where} has no signal {name}") from None
