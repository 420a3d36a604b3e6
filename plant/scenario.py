"""Scenarios: what the plant drives. Built in by name, or from a TOML file.

A scenario file (every key optional except where noted; unknown keys are errors):

    name = "my run"
    duration_s = 30.0
    model = "linear"            # or "nonlinear" (CommonRoad STD, BMW 320i)
    vehicle = "sedan"           # parameters of the linear model: sedan or bmw_320i
    lookahead_m = 10.0
    seed = 1
    road = [{length_m = 200, curvature_1pm = 0.0}, {length_m = 300, curvature_1pm = 0.002}]
    # a transition curve (clothoid): the curvature linear from start to end
    # road = [{length_m = 100, curvature_1pm = 0.0, end_curvature_1pm = 0.002}, ...]
    speed = [{t_s = 0, speed_mps = 30}, {t_s = 20, speed_mps = 20}]   # piecewise linear
    requests = [{t_s = 10, target_m = -3.5, duration_s = 5}]          # LAT_REQUEST changes
    [camera]   latency_steps, lat_offset_noise_m, heading_noise_rad
    [imu]      yaw_rate_noise_rps, yaw_rate_bias_rps, lat_accel_noise_mps2
    [eps]      tau_s, rate_limit_rps, dead_time_steps, startup_steps, command_timeout_cycles, angle_offset_rad
    [vehicle_scale]  cf, cr, mass, inertia   # the car off its preset (0.5..2); nonlinear: cf = cr
    faults = [{kind = "loss", start_s = 12, duration_s = 0.5, message = "CAM_LANE", rate = 1.0}]
                                # see plant/faults.py for the kinds and their options

Every value is range-checked when the file is read (NaN and infinity never
pass): the bounds are the constants below and in ``plant/sensors.py`` and
``plant/eps.py``, each with why; an error names the key.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hil.control.vehicle import PRESETS
from hil.errors import UserError
from hil.tables import ConfigError, build, check_keys, load_toml, typed
from plant import bounds
from plant.eps import ActuatorParams
from plant.faults import Fault
from plant.road import STRAIGHT, Segment
from plant.sensors import CameraParams, ImuParams
from plant.vehicles import VehicleScale

MAX_DURATION_S = 7200.0
MIN_SPEED_MPS, MAX_SPEED_MPS = 1.0, 60.0
MAX_ROAD_M = MAX_DURATION_S * MAX_SPEED_MPS
MAX_LOOKAHEAD_M = 50.0  # the controller's bound (hil/config.py)
MAX_TARGET_M = 10.0
MIN_REQUEST_S, MAX_REQUEST_S = 0.01, 60.0
#: The camera's ranges (CAM_LANE: LatOffsetLA +-10 m, HeadingErr +-0.6 rad), with room for the look-ahead.
MAX_INITIAL_OFFSET_M, MAX_INITIAL_HEADING_RAD = 5.0, 0.3


@dataclass(frozen=True)
class Request:
    t_s: float
    target_m: float  #: lateral offset from the lane centre, positive to the left
    duration_s: float


@dataclass(frozen=True)
class Scenario:
    name: str
    duration_s: float = 30.0
    model: str = "linear"
    vehicle: str = "sedan"
    lookahead_m: float = 10.0
    seed: int = 1
    #: Where the car starts: its offset from the lane centre (positive to the
    #: left) and its heading to the road (positive to the left), at rest in yaw.
    initial_offset_m: float = 0.0
    initial_heading_rad: float = 0.0
    road: tuple[Segment, ...] = STRAIGHT
    speed: tuple[tuple[float, float], ...] = ((0.0, 30.0),)  #: (t_s, speed_mps), piecewise linear
    requests: tuple[Request, ...] = ()
    camera: CameraParams = CameraParams()
    imu: ImuParams = ImuParams()
    eps: ActuatorParams = ActuatorParams()
    faults: tuple[Fault, ...] = ()
    vehicle_scale: VehicleScale = VehicleScale()  #: the car off its preset; the controller is not told

    def __post_init__(self) -> None:
        if not (math.isfinite(self.duration_s) and 0 < self.duration_s <= MAX_DURATION_S):
            raise ConfigError(f"duration_s must be in (0, {MAX_DURATION_S:g}] s, got {self.duration_s!r}")
        if self.model not in ("linear", "nonlinear"):
            raise ConfigError(f"model must be 'linear' or 'nonlinear', got {self.model!r}")
        if self.vehicle not in PRESETS:
            raise ConfigError(f"vehicle must be one of {', '.join(PRESETS)}, got {self.vehicle!r}")
        if self.model == "nonlinear" and self.vehicle_scale.cf != self.vehicle_scale.cr:
            raise ConfigError(
                "vehicle_scale: the nonlinear plant scales both axles' tyres together (CommonRoad's Pacejka "
                f"parameters are shared), so cf and cr must be equal, got {self.vehicle_scale.cf:g} and "
                f"{self.vehicle_scale.cr:g}"
            )
        try:
            bounds.number("lookahead_m", self.lookahead_m, 0.0, MAX_LOOKAHEAD_M, "m")
            self._check_seed()
            bounds.number("initial_offset_m", self.initial_offset_m, -MAX_INITIAL_OFFSET_M, MAX_INITIAL_OFFSET_M, "m")
            bounds.number(
                "initial_heading_rad",
                self.initial_heading_rad,
                -MAX_INITIAL_HEADING_RAD,
                MAX_INITIAL_HEADING_RAD,
                "rad",
            )
            self._check_road()
            self._check_speed()
            self._check_requests()
        except ValueError as err:
            raise ConfigError(str(err)) from None

    def _check_seed(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:  # numpy's seeds
            raise ValueError(f"seed must be an integer >= 0, got {self.seed!r}")

    def _check_road(self) -> None:
        if not self.road:
            raise ValueError("road needs at least one segment")
        length_m = sum(s.length_m for s in self.road)
        if length_m > MAX_ROAD_M:  # sampled every 0.25 m: a longer road only costs memory
            raise ValueError(
                f"road must be at most {MAX_ROAD_M / 1e3:g} km long (the longest run, {MAX_DURATION_S:g} s "
                f"at {MAX_SPEED_MPS:g} m/s), got {length_m / 1e3:g} km"
            )

    def _check_speed(self) -> None:
        if not self.speed:
            raise ValueError("speed needs at least one point")
        for i, (t_s, speed_mps) in enumerate(self.speed):
            bounds.time_s(f"speed[{i}].t_s", t_s)
            bounds.number(f"speed[{i}].speed_mps", speed_mps, MIN_SPEED_MPS, MAX_SPEED_MPS, "m/s")
            if i and t_s < self.speed[i - 1][0]:
                raise ValueError(f"speed[{i}].t_s is before speed[{i - 1}]'s: the points must be in time order")

    def _check_requests(self) -> None:
        seen: dict[float, int] = {}
        for i, r in enumerate(self.requests):
            bounds.time_s(f"requests[{i}].t_s", r.t_s)
            # LAT_REQUEST's signals: TargetOffset [-10|10] m, Duration [0|60] s in steps of 0.01 s
            # (a shorter duration would go out as 0).
            bounds.number(f"requests[{i}].target_m", r.target_m, -MAX_TARGET_M, MAX_TARGET_M, "m")
            bounds.number(f"requests[{i}].duration_s", r.duration_s, MIN_REQUEST_S, MAX_REQUEST_S, "s")
            if r.t_s in seen:  # which would win is an accident of the sort
                raise ValueError(f"requests[{i}].t_s repeats requests[{seen[r.t_s]}]'s ({r.t_s:g} s)")
            seen[r.t_s] = i

    def speed_at(self, t_s: float) -> float:
        times = [t for t, _ in self.speed]
        speeds = [v for _, v in self.speed]
        return float(np.interp(t_s, times, speeds))


LANE = 3.5

BUILTIN: dict[str, Scenario] = {
    # The paper's experiment (sec. 4) through CAN: one lane, then two lanes back.
    # With target offsets positive to the left, e_y^d = -target follows the
    # profile `hil paper` uses (0 -> +3.5 -> -3.5 m).
    "lane_change": Scenario(
        "lane_change",
        requests=(Request(10.0, -LANE, 5.0), Request(20.0, LANE, 5.0)),
    ),
    # A road of left and right bends at 25 m/s on the nonlinear plant, with a
    # realistic camera, IMU and steering actuator. The bends are as tight as
    # the paper's steer limit allows: 0.0015 1/m needs 0.004 rad of the 0.007.
    "curvy_road": Scenario(
        "curvy_road",
        duration_s=40.0,
        model="nonlinear",
        vehicle="bmw_320i",
        road=(
            Segment(100.0, 0.0),
            Segment(200.0, 0.0015),
            Segment(100.0, 0.0),
            Segment(200.0, -0.0015),
            Segment(500.0, 0.0),
        ),
        speed=((0.0, 25.0),),
        camera=CameraParams(latency_steps=1, lat_offset_noise_m=0.005, heading_noise_rad=0.0005),
        imu=ImuParams(yaw_rate_noise_rps=0.001, yaw_rate_bias_rps=0.0005, lat_accel_noise_mps2=0.05),
        eps=ActuatorParams(tau_s=0.05, rate_limit_rps=0.5, dead_time_steps=1),
    ),
    # A drive to identify the car from (hil identify): a minute at 20 m/s with
    # two lane changes each way and a left and a right bend of 1.6 m/s^2,
    # realistic sensors, a camera 100 ms late and an EPS of 50 ms dead time
    # and 30 ms lag that the controller is not told of.
    "identification": Scenario(
        "identification",
        duration_s=60.0,
        road=(
            Segment(300.0, 0.0),
            Segment(300.0, 0.004),
            Segment(200.0, 0.0),
            Segment(300.0, -0.004),
            Segment(2000.0, 0.0),
        ),
        speed=((0.0, 20.0),),
        requests=(Request(5.0, LANE, 4.0), Request(15.0, 0.0, 4.0), Request(40.0, -LANE, 5.0), Request(50.0, 0.0, 4.0)),
        camera=CameraParams(latency_steps=10, lat_offset_noise_m=0.005, heading_noise_rad=0.0005),
        imu=ImuParams(yaw_rate_noise_rps=0.001, yaw_rate_bias_rps=0.002, lat_accel_noise_mps2=0.05),
        eps=ActuatorParams(tau_s=0.03, rate_limit_rps=0.5, dead_time_steps=5),
    ),
    # Speed from 30 down to 15 and back to 25 m/s through a gentle bend, then a
    # lane change on the straight: exercises the speed schedule of the
    # controller. (A lane change inside the bend would need more than the
    # paper's 0.007 rad of steer.)
    "speed_profile": Scenario(
        "speed_profile",
        duration_s=40.0,
        model="nonlinear",
        vehicle="bmw_320i",
        road=(Segment(300.0, 0.0), Segment(400.0, 0.002), Segment(600.0, 0.0)),
        speed=((0.0, 30.0), (10.0, 30.0), (20.0, 15.0), (30.0, 25.0)),
        requests=(Request(32.0, LANE, 6.0),),
        eps=ActuatorParams(tau_s=0.05, rate_limit_rps=0.5, dead_time_steps=1),
    ),
}

_TOP = {f.name for f in dataclasses.fields(Scenario)}
_CAMERA = {"latency_steps": int, "lat_offset_noise_m": float, "heading_noise_rad": float}
_IMU = {"yaw_rate_noise_rps": float, "yaw_rate_bias_rps": float, "lat_accel_noise_mps2": float}
_EPS = {
    "tau_s": float,
    "rate_limit_rps": float,
    "dead_time_steps": int,
    "startup_steps": int,
    "command_timeout_cycles": float,
    "angle_offset_rad": float,
}
_SCALE = {"cf": float, "cr": float, "mass": float, "inertia": float}


def _rows(value, keys: dict, where: str, optional: dict | None = None) -> list[dict]:
    if not isinstance(value, list):
        raise ConfigError(f"{where} must be a list of tables")
    rows = []
    for i, row in enumerate(value):
        if not isinstance(row, dict):
            raise ConfigError(f"{where}[{i}] must be a table")
        known = {**keys, **(optional or {})}
        check_keys(row, known, f"{where}[{i}]")
        missing = set(keys) - set(row)
        if missing:
            raise ConfigError(f"{where}[{i}] needs {', '.join(sorted(missing))}")
        rows.append({k: typed(v, known[k], f"{where}[{i}].{k}") for k, v in row.items()})
    return rows


_FAULT = {"kind": str, "start_s": float, "duration_s": float, "message": str, "rate": float, "value": float}


def _fault_rows(value) -> list[Fault]:
    if not isinstance(value, list):
        raise ConfigError("faults must be a list of tables")
    faults = []
    for i, row in enumerate(value):
        if not isinstance(row, dict):
            raise ConfigError(f"faults[{i}] must be a table")
        check_keys(row, _FAULT, f"faults[{i}]")
        missing = {"kind", "start_s", "duration_s"} - set(row)
        if missing:
            raise ConfigError(f"faults[{i}] needs {', '.join(sorted(missing))}")
        try:
            faults.append(Fault(**{k: typed(v, _FAULT[k], f"faults[{i}].{k}") for k, v in row.items()}))
        except UserError as err:
            raise ConfigError(f"faults[{i}]: {err}") from None
    return faults


def _segments(rows: list[dict]) -> list[Segment]:
    segments = []
    for i, row in enumerate(rows):
        try:
            segments.append(Segment(**row))
        except ValueError as err:
            raise ConfigError(f"road[{i}]: {err}") from None
    return segments


def scenario_from_dict(doc: dict, default_name: str) -> Scenario:
    check_keys(doc, _TOP, "")
    kinds = {
        "name": str,
        "duration_s": float,
        "model": str,
        "vehicle": str,
        "lookahead_m": float,
        "seed": int,
        "initial_offset_m": float,
        "initial_heading_rad": float,
    }
    values = {k: typed(doc[k], kinds[k], k) for k in kinds if k in doc}
    values.setdefault("name", default_name)
    try:
        if "road" in doc:
            rows = _rows(doc["road"], {"length_m": float, "curvature_1pm": float}, "road", {"end_curvature_1pm": float})
            values["road"] = tuple(_segments(rows))
        if "speed" in doc:
            values["speed"] = tuple(
                (r["t_s"], r["speed_mps"]) for r in _rows(doc["speed"], {"t_s": float, "speed_mps": float}, "speed")
            )
        if "requests" in doc:
            rows = _rows(doc["requests"], {"t_s": float, "target_m": float, "duration_s": float}, "requests")
            values["requests"] = tuple(Request(**r) for r in rows)
        if "camera" in doc:
            values["camera"] = build(CameraParams, doc["camera"], "camera", _CAMERA)
        if "imu" in doc:
            values["imu"] = build(ImuParams, doc["imu"], "imu", _IMU)
        if "eps" in doc:
            values["eps"] = build(ActuatorParams, doc["eps"], "eps", _EPS)
        if "faults" in doc:
            values["faults"] = tuple(_fault_rows(doc["faults"]))
        if "vehicle_scale" in doc:
            values["vehicle_scale"] = build(VehicleScale, doc["vehicle_scale"], "vehicle_scale", _SCALE)
        return Scenario(**values)
    except ConfigError:
        raise
    except ValueError as err:
        raise ConfigError(str(err)) from err


def scenario_to_dict(scenario: Scenario) -> dict:
    """``scenario`` as the table :func:`scenario_from_dict` reads, every key
    written out: the one form a campaign varies, hashes and writes to a file."""
    doc = {
        "name": scenario.name,
        "duration_s": scenario.duration_s,
        "model": scenario.model,
        "vehicle": scenario.vehicle,
        "lookahead_m": scenario.lookahead_m,
        "seed": scenario.seed,
        "initial_offset_m": scenario.initial_offset_m,
        "initial_heading_rad": scenario.initial_heading_rad,
        "road": [{k: v for k, v in dataclasses.asdict(s).items() if v is not None} for s in scenario.road],
        "speed": [{"t_s": t, "speed_mps": v} for t, v in scenario.speed],
        "requests": [dataclasses.asdict(r) for r in scenario.requests],
        "camera": {k: getattr(scenario.camera, k) for k in _CAMERA},
        "imu": {k: getattr(scenario.imu, k) for k in _IMU},
        "eps": {k: getattr(scenario.eps, k) for k in _EPS},
        "vehicle_scale": {k: getattr(scenario.vehicle_scale, k) for k in _SCALE},
        # TOML has no null: a fault without a value leaves the key out.
        "faults": [{k: v for k, v in dataclasses.asdict(f).items() if v is not None} for f in scenario.faults],
    }
    return doc


def load_scenario(name_or_path: str) -> Scenario:
    """A built-in scenario by name, or a scenario file (``.toml``)."""
    if name_or_path in BUILTIN:
        return BUILTIN[name_or_path]
    path = Path(name_or_path)
    if path.suffix != ".toml":
        raise UserError(f"unknown scenario {name_or_path!r}: built in are {', '.join(BUILTIN)}, or give a .toml file")
    return load_toml(path, lambda doc: scenario_from_dict(doc, path.stem))
