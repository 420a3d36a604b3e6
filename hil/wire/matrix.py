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
from hil.wire.secoc import Secured, SyncLayout

DBC_DIR = Path(__file__).resolve().parents[2] / "dbc"
DEFAULT_DBC = DBC_DIR / "hil.dbc"
#: The authenticated variant: the same signals, SecOC on the messages that can move the steering.
SECOC_DBC = DBC_DIR / "hil_secoc.dbc"
FRAME_LENGTH = 8  #: classic frames, and the authentic PDU of a secured one
#: The messages that can move the steering: in an authenticated matrix, every one of them is.
PROTECTED = ("EPS_CMD", "CAM_LANE", "IMU", "VEH_SPEED", "EPS_STATUS", "LAT_REQUEST")
#: SecOC profile 1 truncates the MAC to 24 bits; fewer let a flood forge a frame within hours.
MIN_MAC_BITS = 24
FD_LENGTHS = (12, 16, 20, 24, 32, 48, 64)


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
    MessageSpec(
        "CTRL_ADAPT",
        frames.Adaptation,
        (
            Field("camera_latency_steps", "CameraLatency", 1, int),
            Field("actuator_latency_steps", "ActuatorLatency", 1, int),
            Field("camera_confident", "CameraConfident", kind=bool),
            Field("actuator_confident", "ActuatorConfident", kind=bool),
            Field("yaw_gain", "YawGain", 1e-3, overflow=Overflow.SATURATE),
            Field("steer_offset_rad", "SteerOffset", 1e-5, overflow=Overflow.SATURATE),
            Field("yaw_confident", "YawConfident", kind=bool),
            Field("enabled", "Enabled", kind=bool),
            Field("understeer_rad_per_mps2", "Understeer", 5e-6, overflow=Overflow.SATURATE),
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
    secured: Secured | None = None  #: SecOC fields, in an authenticated matrix
    extra_signals: tuple[str, ...] = ()  #: signals filled in after encoding (freshness, MAC)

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
        secured = [e.name for e in entries if e.secured is not None]
        #: True for an authenticated matrix: SecOC on every PROTECTED message
        self.secured = bool(secured)
        self.sync: SyncLayout | None = None
        if secured:
            if sorted(secured) != sorted(PROTECTED):
                raise MatrixError(
                    f"{self.path}: an authenticated matrix secures exactly {', '.join(PROTECTED)} "
                    f"(here: {', '.join(secured)})"
                )
            self.sync = self._sync_layout(db)
            ids = [e.secured.secoc_data_id for e in entries if e.secured] + [
                self.sync.sync_data_id,
                self.sync.request_data_id,
            ]
            if len(set(ids)) != len(ids):
                raise MatrixError(f"{self.path}: every secured message needs its own SecOCDataID")
        #: The bus must carry CAN FD frames
        self.fd = any(m.is_fd for m in db.messages)

    def __getitem__(self, name: str) -> MessageEntry:
        return self.by_name[name]

    def _resolve(self, db, spec: MessageSpec) -> MessageEntry:
        where = f"{self.path}: message {spec.name}"
        try:
            msg = db.get_message_by_name(spec.name)
        except KeyError:
            raise MatrixError(f"{where} is missing") from None
        attrs = msg.dbc.attributes if msg.dbc is not None else {}
        secured = self._secured(msg, attrs, where) if "SecOCDataID" in attrs else None
        if secured is None and (msg.length != FRAME_LENGTH or msg.is_extended_frame or msg.is_fd):
            raise MatrixError(f"{where} must be a classic 8-byte frame with an 11-bit ID")
        crc = self._signal(msg, f"{spec.name}_CRC", where)
        counter = self._signal(msg, f"{spec.name}_Counter", where)
        if (crc.start, crc.length, crc.byte_order, crc.is_signed) != (0, 8, "little_endian", False):
            raise MatrixError(f"{where}: {crc.name} must be the unsigned byte 0 (0|8@1+)")
        if (counter.start, counter.length, counter.byte_order, counter.is_signed) != (8, 4, "little_endian", False):
            raise MatrixError(f"{where}: {counter.name} must be the low nibble of byte 1 (8|4@1+)")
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
            if sig.start + sig.length > FRAME_LENGTH * 8 and sig.byte_order == "little_endian":
                raise MatrixError(f"{where}: {sig.name} must be in bytes 0-7 (the authentic PDU)")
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
            secured=secured,
            extra_signals=(f"{spec.name}_Freshness", f"{spec.name}_MAC") if secured is not None else (),
        )

    def _secured(self, msg: Message, attrs, where: str) -> Secured:
        """A SecOC-secured message: a CAN FD frame of the authentic PDU (bytes
        0-7), the freshness value's low byte, then the MAC's first bytes, MSB first."""
        if not msg.is_fd or msg.is_extended_frame or msg.length not in FD_LENGTHS:
            raise MatrixError(f"{where} has a SecOCDataID: it must be a CAN FD frame with an 11-bit ID")
        fv = self._signal(msg, f"{msg.name}_Freshness", where)
        mac = self._signal(msg, f"{msg.name}_MAC", where)
        if (fv.start, fv.length, fv.byte_order, fv.is_signed) != (64, 8, "little_endian", False):
            raise MatrixError(f"{where}: {fv.name} must be the unsigned byte 8 (64|8@1+)")
        # Motorola: the start bit is the MSB's, bit 7 of byte 9.
        if (mac.start, mac.byte_order, mac.is_signed) != (79, "big_endian", False) or mac.length % 8:
            raise MatrixError(f"{where}: {mac.name} must start at byte 9, big-endian, whole bytes (79|N@0+)")
        if mac.length < MIN_MAC_BITS or 9 + mac.length // 8 > msg.length:
            raise MatrixError(f"{where}: {mac.name} must have at least {MIN_MAC_BITS} bits and fit the frame")
        return Secured(int(attrs["SecOCDataID"].value), FRAME_LENGTH, 8, 8, 9, mac.length // 8)

    def _sync_layout(self, db) -> SyncLayout:
        """FV_SYNC and FV_SYNC_REQ at the places :mod:`hil.wire.secoc` writes them."""
        wanted = {
            "FV_SYNC": {"DataID": (0, 16, "little_endian"), "Freshness": (16, 64, "little_endian"),
                        "Nonce": (80, 64, "little_endian"), "MAC": (151, 64, "big_endian")},
            "FV_SYNC_REQ": {"DataID": (0, 16, "little_endian"), "Nonce": (16, 64, "little_endian"),
                            "MAC": (87, 64, "big_endian")},
        }  # fmt: skip
        msgs = {}
        for name, signals in wanted.items():
            where = f"{self.path}: message {name}"
            try:
                msg = db.get_message_by_name(name)
            except KeyError:
                raise MatrixError(f"{where} is missing (an authenticated matrix needs it)") from None
            if not msg.is_fd or msg.is_extended_frame:
                raise MatrixError(f"{where} must be a CAN FD frame with an 11-bit ID")
            for short, layout in signals.items():
                sig = self._signal(msg, f"{name}_{short}", where)
                if (sig.start, sig.length, sig.byte_order) != layout or sig.is_signed:
                    raise MatrixError(f"{where}: {sig.name} must be {layout[1]} unsigned bits at {layout[0]}")
            msgs[name] = msg
        sync, request = msgs["FV_SYNC"], msgs["FV_SYNC_REQ"]
        ids = []
        for msg in (sync, request):
            attrs = msg.dbc.attributes if msg.dbc is not None else {}
            if "SecOCDataID" not in attrs:
                raise MatrixError(f"{self.path}: message {msg.name} has no SecOCDataID attribute")
            ids.append(int(attrs["SecOCDataID"].value))
        if sync.length < 26 or request.length < 18:
            raise MatrixError(f"{self.path}: FV_SYNC needs 26 bytes and FV_SYNC_REQ 18")
        return SyncLayout(sync.frame_id, sync.length, ids[0], request.frame_id, request.length, 8, ids[1])

    @staticmethod
    def _signal(msg: Message, name: str, where: str):
        try:
            return msg.get_signal_by_name(name)
        except KeyError:
            raise MatrixError(f"{where} has no signal {name}") from None
