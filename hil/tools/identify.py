"""``hil identify``: a car's latencies, yaw gain and steering offset from a
recorded CAN log of a drive (hil/control/delay_fit.py has the method).

The log is cut into the camera's periods: each CAM_LANE frame starts one, and
the IMU, VEH_SPEED and EPS_STATUS frames last seen before it, and the EPS_CMD
that answers it, belong to it. Frames that fail their CRC are left out, as
the controller would; an authenticated matrix's MACs are not checked (a log
is looked at, not acted on).

Besides the two delay fits, the understeer gradient and the steering offset
come from the car's quasi-steady moments (yaw rate and steer both steady for
half a second): ``delta - l r / V = K_us a_y - offset`` with ``a_y = V r``
(Rajamani 2006, eq. 3.15), a straight line with its 95 % intervals.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from hil.control.delay_fit import (
    MIN_STEADY_SAMPLES,
    SAMPLES_PER_INDEPENDENT,
    SAMPLES_PER_STEADY,
    DelayEstimate,
    DelayFit,
    SteadyMoments,
    YawModel,
)
from hil.control.estimator import ESTIMATOR_BOUNDS, MAX_STEER_OFFSET_RAD
from hil.control.vehicle import VehicleParams
from hil.errors import UserError, check_interrupted
from hil.tables import ConfigError
from hil.wire.codec import Codec
from hil.wire.frames import EpsState
from hil.wire.matrix import CanMatrix

MAX_DELAY_STEPS = int(ESTIMATOR_BOUNDS["camera_latency_steps"].hi)  #: what the configuration can take
CAMERA_WINDOW = 20  #: periods over which the camera's heading change is compared (0.2 s)
#: Excitation a fit needs: the regressor's standard deviation (yaw rate of
#: the model, rad/s; change of integrated yaw over the window, rad), and
#: seconds of samples.
MIN_YAW_STD_RPS = 0.01
MIN_HEADING_STD_RAD = 0.002
MIN_SECONDS = 10.0
MIN_R2 = 0.5  #: a fit explaining less of its response is no fit
MIN_LAT_ACCEL_SPAN = 1.0  #: m/s^2 of lateral acceleration the steady moments must span


@dataclass
class Drive:
    """One row per camera period."""

    t_s: np.ndarray
    command_rad: np.ndarray  #: EPS_CMD's angle answering the period (NaN: none)
    active: np.ndarray  #: the command was active and the EPS followed
    eps_angle_rad: np.ndarray  #: EPS_STATUS's angle
    yaw_rps: np.ndarray
    speed_mps: np.ndarray
    heading_rad: np.ndarray  #: the camera's e_psi
    curvature_1pm: np.ndarray  #: the camera's

    def __len__(self) -> int:
        return len(self.t_s)


def read_drive(path: Path, matrix: CanMatrix) -> Drive:
    from hil.tools.logfile import messages

    if path.suffix.lower() not in (".log", ".asc", ".blf"):
        raise UserError(f"{path}: a CAN log is .log, .asc or .blf (LOG)")
    codec = Codec(matrix)
    rows: list[list[float]] = []
    latest: dict[str, object] = {}
    pending: list[float] | None = None
    for n, msg in enumerate(messages(path, "LOG")):
        if n % 10000 == 0:
            check_interrupted()
        d = codec.decode(msg.arbitration_id, msg.data, is_extended=msg.is_extended_id, verify=False)
        if not d.ok:
            continue
        if d.name == "EPS_CMD":
            if pending is not None and math.isnan(pending[1]):
                pending[1], pending[2] = d.record.angle_rad, float(d.record.active)
            continue
        if d.name != "CAM_LANE":
            latest[d.name] = d.record
            continue
        imu, speed, eps = latest.get("IMU"), latest.get("VEH_SPEED"), latest.get("EPS_STATUS")
        if imu is None or speed is None or eps is None:
            continue
        following = 1.0 if eps.state is EpsState.ACTIVE else 0.0
        cam = d.record
        pending = [msg.timestamp, math.nan, 0.0, following, eps.steer_angle_rad, imu.yaw_rate_rps,
                   speed.speed_mps, cam.heading_err_rad, cam.curvature_1pm]  # fmt: skip
        rows.append(pending)
    if not rows:
        raise UserError(
            f"{path}: no CAM_LANE frame with IMU, VEH_SPEED and EPS_STATUS before it on the matrix {matrix.path}"
        )
    a = np.array(rows)
    return Drive(
        t_s=a[:, 0] - a[0, 0],
        command_rad=a[:, 1],
        active=(a[:, 2] > 0) & (a[:, 3] > 0) & np.isfinite(a[:, 1]),
        eps_angle_rad=a[:, 4],
        yaw_rps=a[:, 5],
        speed_mps=a[:, 6],
        heading_rad=a[:, 7],
        curvature_1pm=a[:, 8],
    )


#: First-order lags tried beside the dead time: an EPS's lag is tens of ms,
#: and a lag is not a delay (fitting it as one takes a 70 ms lag for 20-50 ms).
LAG_GRID_S = (0.0, 0.02, 0.04, 0.06, 0.08, 0.10)


def _lagged_commands(drive: Drive, dt_s: float) -> np.ndarray:
    """(periods, lags): each period's command (the EPS's angle while not
    steering) through a first-order lag of each of :data:`LAG_GRID_S`."""
    import scipy.signal

    c = np.where(drive.active, drive.command_rad, drive.eps_angle_rad)
    c = np.nan_to_num(c)
    out = np.empty((len(c), len(LAG_GRID_S)))
    for i, lag in enumerate(LAG_GRID_S):
        alpha = 1.0 if lag == 0 else 1.0 - math.exp(-dt_s / lag)
        out[:, i] = scipy.signal.lfilter([alpha], [1.0, alpha - 1.0], c)
    return out


def _steered_for(drive: Drive, k: int, steps: int) -> bool:
    return bool(drive.active[max(k - steps, 0) : k + 1].all())


def actuator_fit(drive: Drive, vehicle: VehicleParams, dt_s: float) -> DelayFit:
    """Command, through each lag of :data:`LAG_GRID_S`, to the yaw rate of the
    configured vehicle, against the yaw rate measured: samples only while the
    EPS follows an active command."""
    lagged = _lagged_commands(drive, dt_s)
    models = [YawModel(vehicle, dt_s) for _ in LAG_GRID_S]
    fit = DelayFit(MAX_DELAY_STEPS, rows=len(LAG_GRID_S))
    for k in range(len(drive)):
        v = float(drive.speed_mps[k])
        fit.push_regressor([m.step(float(a), v) for m, a in zip(models, lagged[k])])
        if _steered_for(drive, k, MAX_DELAY_STEPS):  # every candidate delay's window was steered
            fit.add(float(drive.yaw_rps[k]))
    return fit


def eps_fit(drive: Drive, dt_s: float) -> DelayFit:
    """Command, through each lag of :data:`LAG_GRID_S`, against the angle
    EPS_STATUS reports: the actuator alone, whatever the car. The angle a
    period reports is the one the EPS reached over the period before (the
    command's effect over ``[k, k + 1)`` is seen at ``k + 1``), so the
    regressor of a period is pushed after its response."""
    lagged = _lagged_commands(drive, dt_s)
    fit = DelayFit(MAX_DELAY_STEPS, rows=len(LAG_GRID_S))
    for k in range(len(drive)):
        if _steered_for(drive, k, MAX_DELAY_STEPS + 1):
            fit.add(float(drive.eps_angle_rad[k]))
        fit.push_regressor(lagged[k])
    return fit


def _with_lag(fit: DelayFit) -> tuple[DelayFit, DelayEstimate | None, float]:
    est = fit.estimate()
    return fit, est, (LAG_GRID_S[est.row] if est is not None else 0.0)


def best_actuator_fit(
    drive: Drive, vehicle: VehicleParams, dt_s: float
) -> tuple[DelayFit, DelayEstimate | None, float]:
    """The dead time and lag of :data:`LAG_GRID_S` that explain the yaw rate best."""
    return _with_lag(actuator_fit(drive, vehicle, dt_s))


def best_eps_fit(drive: Drive, dt_s: float) -> tuple[DelayFit, DelayEstimate | None, float]:
    """The dead time and lag that explain EPS_STATUS's angle best."""
    return _with_lag(eps_fit(drive, dt_s))


def camera_fit(drive: Drive, dt_s: float, forgetting: float = 1.0) -> DelayFit:
    """Integrated yaw rate against the camera's heading, over windows of :data:`CAMERA_WINDOW`."""
    r, v, kappa = drive.yaw_rps, drive.speed_mps, drive.curvature_1pm
    yaw_int = np.concatenate([[0.0], np.cumsum(0.5 * (r[1:] + r[:-1]) * dt_s)])
    road = v * kappa
    road_int = np.concatenate([[0.0], np.cumsum(0.5 * (road[1:] + road[:-1]) * dt_s)])
    z = road_int - drive.heading_rad
    fit = DelayFit(MAX_DELAY_STEPS, forgetting)
    n = CAMERA_WINDOW
    for k in range(n, len(drive)):
        fit.push_regressor(float(yaw_int[k] - yaw_int[k - n]))
        fit.add(float(z[k] - z[k - n]))
    return fit


def imu_bias(drive: Drive, dt_s: float, camera_steps: int) -> float:
    """The IMU's yaw-rate bias over the drive, rad/s: what it says the car
    turned relative to the road, less what the camera's heading says (which
    is geometry and cannot drift), over the time between. The camera's
    heading is ``camera_steps`` late: its last frame is of the IMU's that
    many periods before. Gaps in the camera count as periods (as in
    :func:`camera_fit`)."""
    n = len(drive) - camera_steps
    # the road's turn as the camera saw it, at the IMU's (and the speed's) time
    relative = drive.yaw_rps[:n] - drive.speed_mps[:n] * drive.curvature_1pm[camera_steps:]
    turned = float(np.sum(0.5 * (relative[1:] + relative[:-1]))) * dt_s
    seen = float(
        drive.heading_rad[camera_steps] - drive.heading_rad[-1]
    )  # e_psi falls as the car turns left of the road
    return (turned - seen) / ((n - 1) * dt_s)


@dataclass(frozen=True)
class SteadyFit:
    understeer: float  #: K_us, rad s^2/m
    understeer_ci: float  #: half-width of its 95 % interval
    offset_rad: float  #: the wheel stands this far left of the angle reported
    offset_ci: float
    samples: int
    lat_accel_span: float


def steady_fit(drive: Drive, vehicle: VehicleParams, dt_s: float) -> SteadyFit | None:
    """``delta - l r / V = K_us V r - offset`` over the quasi-steady moments (None: too few)."""
    moments = SteadyMoments(vehicle.wheelbase_m, dt_s)
    found = []
    for r, delta, v in zip(drive.yaw_rps.tolist(), drive.eps_angle_rad.tolist(), drive.speed_mps.tolist()):
        if math.isfinite(r) and math.isfinite(delta) and math.isfinite(v):
            moment = moments.push(r, delta, v)
            if moment is not None:
                found.append(moment)
        else:
            moments.reset()
    if len(found) < MIN_STEADY_SAMPLES:
        return None
    ay, y = np.asarray(found).T
    span = float(np.ptp(ay))
    if span < MIN_LAT_ACCEL_SPAN:
        return None
    x = np.column_stack([ay, -np.ones(len(ay))])
    coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    resid = y - x @ coef
    dof = max(len(ay) / SAMPLES_PER_STEADY - 2, 1.0)
    sigma2 = float(resid @ resid) / max(len(ay) - 2, 1)
    cov = sigma2 * np.linalg.inv(x.T @ x) * (len(ay) / (dof + 2))
    half = 1.96 * np.sqrt(np.diag(cov))
    return SteadyFit(float(coef[0]), float(half[0]), float(coef[1]), float(half[1]), len(ay), span)


@dataclass(frozen=True)
class Identified:
    drive_s: float
    steered_s: float
    speed_mps: float  #: mean while steered
    actuator: DelayEstimate | None  #: command to the EPS's angle: the dead time, beside the lag
    actuator_lag_s: float
    yaw: DelayEstimate | None  #: command to the yaw rate, through the configured vehicle
    yaw_lag_s: float
    camera: DelayEstimate | None
    yaw_gain: float | None  #: the car's yaw response over the configured vehicle's
    yaw_gain_ci: float | None
    offset_rad: float | None  #: from the yaw fit's intercept
    steady: SteadyFit | None
    problems: tuple[str, ...]  #: why a figure could not be had
    notes: tuple[str, ...] = ()  #: what the user should know of a figure that was had
    dt_s: float = 0.01
    #: The IMU's yaw-rate bias, from the camera's heading over the drive (None:
    #: no camera fit), taken out of the yaw rate before the yaw and steady fits.
    imu_bias_rps: float | None = None

    def _steps(self, fit: DelayEstimate | None, lag_s: float) -> int | None:
        return _total_steps(fit, lag_s, self.dt_s)

    @property
    def actuator_latency_steps(self) -> int | None:
        """Dead time plus lag in periods, as ``actuator_latency_steps`` counts them:
        from the EPS's angle, or from the yaw rate where the angle does not tell."""
        steps = self._steps(self.actuator, self.actuator_lag_s)
        return steps if steps is not None else self._steps(self.yaw, self.yaw_lag_s)

    @property
    def yaw_latency_steps(self) -> int | None:
        return self._steps(self.yaw, self.yaw_lag_s)

    def as_dict(self) -> dict:
        def delay(e: DelayEstimate | None, lag_s: float | None = None) -> dict | None:
            if e is None:
                return None
            out = {
                "steps": e.delay_steps,
                "interval_steps": [e.low_steps, e.high_steps],
                "r2": e.r2,
                "excitation": e.regressor_std,
                "gain": e.gain,
            }
            if lag_s is not None:
                total = e.delay_steps + int(round(lag_s / self.dt_s))
                out = {"dead_time_" + k if k in ("steps", "interval_steps") else k: v for k, v in out.items()}
                out.update(lag_s=lag_s, steps=total)
            out["ms"] = round(out["steps"] * self.dt_s * 1e3, 3)
            return out

        return {
            "drive_s": self.drive_s,
            "steered_s": self.steered_s,
            "mean_speed_mps": self.speed_mps,
            "camera_latency": delay(self.camera),
            "actuator_latency": delay(self.actuator, self.actuator_lag_s),
            "actuator_latency_steps": self.actuator_latency_steps,
            "yaw_response_latency": delay(self.yaw, self.yaw_lag_s),
            "yaw_gain": self.yaw_gain,
            "yaw_gain_ci95": self.yaw_gain_ci,
            "steer_offset_rad": self.offset_rad,
            "imu_yaw_rate_bias_rps": self.imu_bias_rps,
            "steady_state": None
            if self.steady is None
            else {
                "understeer_rad_s2_per_m": self.steady.understeer,
                "understeer_ci95": self.steady.understeer_ci,
                "steer_offset_rad": self.steady.offset_rad,
                "steer_offset_ci95": self.steady.offset_ci,
                "samples": self.steady.samples,
                "lat_accel_span_mps2": self.steady.lat_accel_span,
            },
            "problems": list(self.problems),
            "notes": list(self.notes),
        }


def _total_steps(fit: DelayEstimate | None, lag_s: float, dt_s: float) -> int | None:
    """Dead time plus lag, in periods."""
    return None if fit is None else fit.delay_steps + int(round(lag_s / dt_s))


#: The EPS's angle explains its command this well, or it is not a measured angle.
MIN_EPS_R2 = 0.95


def identify(drive: Drive, vehicle: VehicleParams, dt_s: float) -> Identified:
    problems, notes = [], []
    steered_s = float(drive.active.sum()) * dt_s
    cam, cam_problem = _camera(drive, dt_s)
    # An IMU's bias would be the yaw fits' intercept, read as a steering offset
    # (b (l/V + K V) at the drive's speed): the camera's heading measures it.
    bias = imu_bias(drive, dt_s, cam.delay_steps) if cam is not None else None
    if bias is not None and math.isfinite(bias):
        drive = replace(drive, yaw_rps=drive.yaw_rps - bias)
    act_fit, act, lag_s = best_eps_fit(drive, dt_s)
    yaw_fit, yaw, yaw_lag_s = best_actuator_fit(drive, vehicle, dt_s)
    if steered_s < MIN_SECONDS:
        problems.append(
            f"the controller steered for {steered_s:.1f} s: the actuator's latency needs at least {MIN_SECONDS:g} s "
            "of active steering"
        )
        act = yaw = None
    elif yaw is None or yaw.regressor_std < MIN_YAW_STD_RPS or yaw.r2 < MIN_R2:
        moved = 0.0 if yaw is None else yaw.regressor_std
        explained = 0.0 if yaw is None else max(yaw.r2, 0.0)
        problems.append(
            f"the steering moved the yaw rate by {moved:.4f} rad/s (std; at least {MIN_YAW_STD_RPS:g}) "
            f"and explained {100 * explained:.0f} % of it: the actuator's latency needs steering that turns "
            "the car (lane changes, bends)"
        )
        act = yaw = None
    elif act is None or act.r2 < MIN_EPS_R2:
        notes.append(
            "EPS_STATUS's angle does not follow the commands (a column angle, or none): the actuator's latency is "
            "the yaw rate's, which counts the car's own dynamics against the configured vehicle's"
        )
        act = None
    if cam_problem:
        problems.append(cam_problem)
    speed = float(np.mean(drive.speed_mps[drive.active])) if drive.active.any() else float(np.mean(drive.speed_mps))
    yaw_gain = yaw_ci = offset = None
    if yaw is not None:
        w = yaw_fit.w[yaw.row, yaw.delay_steps]
        var_y = float(
            yaw_fit.syy[yaw.row, 0] / yaw_fit.w[yaw.row, 0] - (yaw_fit.sy[yaw.row, 0] / yaw_fit.w[yaw.row, 0]) ** 2
        )
        mse = (1.0 - yaw.r2) * var_y
        yaw_gain = yaw.gain
        yaw_ci = 1.96 * math.sqrt(max(mse, 0.0) / (w * yaw.regressor_std**2) * SAMPLES_PER_INDEPENDENT)
        offset = yaw.intercept / (yaw.gain * YawModel(vehicle, dt_s).steady_gain(speed)) if yaw.gain > 0 else None
    # The steady moments read EPS_STATUS's angle: not where it does not follow the commands.
    steady = steady_fit(drive, vehicle, dt_s) if act is not None else None
    total = _total_steps(act, lag_s, dt_s) if act is not None else _total_steps(yaw, yaw_lag_s, dt_s)
    if total is not None and total > MAX_DELAY_STEPS:
        notes.append(
            f"the actuator's latency ({total} periods) is beyond what the controller "
            f"compensates ({MAX_DELAY_STEPS}): an EPS that slow cannot be steered through; the snippet says "
            f"{MAX_DELAY_STEPS}"
        )
    return Identified(
        float(len(drive) * dt_s), steered_s, speed, act, lag_s, yaw, yaw_lag_s, cam, yaw_gain, yaw_ci, offset,
        steady, tuple(problems), tuple(notes), dt_s, bias,
    )  # fmt: skip


def _camera(drive: Drive, dt_s: float) -> tuple[DelayEstimate | None, str]:
    """The camera's latency, or why it could not be had."""
    cam = camera_fit(drive, dt_s).estimate() if len(drive) > CAMERA_WINDOW + MAX_DELAY_STEPS + 2 else None
    if cam is None or len(drive) * dt_s < MIN_SECONDS:
        return None, f"the drive is {len(drive) * dt_s:.1f} s long: the camera's latency needs {MIN_SECONDS:g} s"
    if cam.regressor_std < MIN_HEADING_STD_RAD:
        return None, (
            f"the car's heading changed by {cam.regressor_std:.4f} rad over {CAMERA_WINDOW * dt_s:g} s windows (std; "
            f"at least {MIN_HEADING_STD_RAD:g}): the camera's latency needs the car to turn"
        )
    if cam.r2 < MIN_R2:
        return None, (
            f"the camera's heading followed the yaw rate by {100 * max(cam.r2, 0):.0f} % (at least "
            f"{100 * MIN_R2:.0f}): a lane lost, a camera that does not see the road, or a drive off the lane"
        )
    return cam, ""


def toml_snippet(result: Identified, vehicle: VehicleParams) -> str:
    """``[estimator]`` (and ``[vehicle]``, when the steady fit allows) for the configuration file."""
    lines = ["# hil identify: the car's latencies, steering offset and understeer, from a log (docs: README)"]
    est = []
    if result.camera is not None:
        est.append(f"camera_latency_steps = {result.camera.delay_steps}")
    if result.actuator_latency_steps is not None:
        steps = min(result.actuator_latency_steps, MAX_DELAY_STEPS)
        note = (
            ""
            if steps == result.actuator_latency_steps
            else f"  # measured {result.actuator_latency_steps}: beyond the bound"
        )
        est.append(f"actuator_latency_steps = {steps}{note}")
    # The steady fit's offset where there is one (it has an interval; the yaw
    # fit's reads every transient through the model); either has the IMU's bias in it.
    offset = result.steady.offset_rad if result.steady is not None else result.offset_rad
    if offset is not None and math.isfinite(offset):
        told = min(max(offset, -MAX_STEER_OFFSET_RAD), MAX_STEER_OFFSET_RAD)
        # The fits' intercept: an IMU's yaw-rate bias b reads as an offset of
        # b (l/V + K V) at the drive's speed (an adversarial review: 0.012 rad/s,
        # under the drift check's threshold, gave 0.00203 rad with the wheels
        # straight), unless the camera measured it (identify takes it out).
        if told != offset:
            note = f"  # measured {offset:.6f}: beyond what is compensated"
        elif result.imu_bias_rps is None:
            note = "  # with the IMU's yaw-rate bias in it (b (l/V + K V)): no camera fit to measure the bias by"
        else:
            note = f"  # the IMU's yaw-rate bias ({result.imu_bias_rps:+.4f} rad/s) taken out"
        # to the microradian, toward zero: a bound's own value written rounded would be beyond it
        est.append(f"steer_offset_rad = {math.copysign(math.floor(abs(told) * 1e6) / 1e6, told):.6f}{note}")
    if est:
        lines += ["[estimator]", *est]
    car = _vehicle_for(vehicle, result.steady.understeer) if result.steady is not None else None
    if car is not None:
        # Commented out: the configured car at a near-neutral gradient measured
        # on a soft-tyred BMW left the road at 35 m/s in the envelope's tightest
        # bend (13 of 48 identified runs of campaigns/robust.toml diverged, none
        # without this block): its angle limit halves, and the rest of the car
        # (mass, inertia) stays the configured one's. The online estimate
        # learns the gradient with its own checks; set it here only where
        # `hil check --robust` and a campaign say it holds.
        lines += [
            "",
            "# The configured car at the understeer measured, as the online estimate takes it.",
            "# Not applied: check it first (hil check --robust, a campaign); README, Identification.",
            "# [vehicle]",
            f"# mass_kg = {car.mass_kg:g}",
            f"# yaw_inertia_kgm2 = {car.yaw_inertia_kgm2:g}",
            f"# lf_m = {car.lf_m:g}",
            f"# lr_m = {car.lr_m:g}",
            f"# cf_n_per_rad = {car.cf_n_per_rad:.0f}",
            f"# cr_n_per_rad = {car.cr_n_per_rad:.0f}",
        ]
    return "\n".join(lines) + "\n"


def _vehicle_for(vehicle: VehicleParams, understeer: float) -> VehicleParams | None:
    """The configured car with ``understeer`` (VehicleParams.with_understeer,
    as the controller's model takes a learnt one); None if its stiffnesses
    would leave the configuration's bounds."""
    try:
        return vehicle.with_understeer(understeer)
    except ConfigError:
        return None


def format_report(result: Identified, dt_s: float) -> str:
    def delay(name: str, e: DelayEstimate | None) -> str:
        if e is None:
            return f"{name:<18} not identified"
        ms = 1e3 * dt_s
        return (
            f"{name:<18} {e.delay_steps:3d} periods = {e.delay_steps * ms:5.0f} ms  (95 %: {e.low_steps * ms:.0f}-"
            f"{e.high_steps * ms:.0f} ms; fit explains {100 * e.r2:.1f} %, excitation {e.regressor_std:.4f})"
        )

    lines = [
        f"drive {result.drive_s:.1f} s, steered {result.steered_s:.1f} s, mean speed {result.speed_mps:.1f} m/s",
        delay("camera latency", result.camera),
    ]
    ms = 1e3 * dt_s
    if result.actuator_latency_steps is None:
        lines.append(delay("actuator latency", None))
    else:
        a = result.actuator if result.actuator is not None else result.yaw
        lag = result.actuator_lag_s if result.actuator is not None else result.yaw_lag_s
        source = "EPS_STATUS's angle" if result.actuator is not None else "the yaw rate"
        lines.append(
            f"{'actuator latency':<18} {result.actuator_latency_steps:3d} periods = "
            f"{result.actuator_latency_steps * ms:5.0f} ms  (dead time {a.delay_steps * ms:.0f} ms, 95 %: "
            f"{a.low_steps * ms:.0f}-{a.high_steps * ms:.0f}, and lag {1e3 * lag:.0f} ms, from {source}; fit "
            f"explains {100 * a.r2:.2f} %)"
        )
    if result.yaw is not None:
        lines.append(
            f"{'yaw response':<18} {result.yaw_latency_steps:3d} periods = {result.yaw_latency_steps * ms:5.0f} ms "
            f"after the command, through the configured vehicle (fit explains {100 * result.yaw.r2:.2f} %)"
        )
    if result.yaw_gain is not None:
        lines.append(
            f"{'yaw gain':<18} {result.yaw_gain:.3f} x the configured car's  (95 %: +-{result.yaw_gain_ci:.3f})"
        )
    if result.offset_rad is not None:
        lines.append(
            f"{'steering offset':<18} {math.degrees(result.offset_rad):+.3f} deg (from the yaw rate's offset; "
            + ("an IMU bias adds to it)" if result.imu_bias_rps is None else "the IMU's bias taken out)")
        )
    if result.imu_bias_rps is not None:
        lines.append(
            f"{'IMU yaw-rate bias':<18} {result.imu_bias_rps:+.4f} rad/s (its turn against the camera's heading over "
            "the drive; taken out of the yaw rate before the yaw and steady fits)"
        )
    if result.steady is not None:
        s = result.steady
        lines.append(
            f"{'understeer':<18} {s.understeer:.5f} rad s^2/m (95 %: +-{s.understeer_ci:.5f}); offset "
            f"{math.degrees(s.offset_rad):+.3f} deg (+-{math.degrees(s.offset_ci):.3f}), {s.samples} steady samples "
            f"over {s.lat_accel_span:.1f} m/s^2"
        )
    else:
        lines.append(f"{'understeer':<18} not identified (needs steady cornering over {MIN_LAT_ACCEL_SPAN:g} m/s^2)")
    lines += [f"note: {p}" for p in (*result.notes, *result.problems)]
    return "\n".join(lines)
