"""State estimation: a steady-state Kalman filter on the discrete lateral model,
with the known sensor and actuator latencies compensated by prediction.

``de_y/dt`` is not measured; the filter reconstructs it from ``e_yL``,
``e_psi`` (camera), ``psi_dot`` (IMU) and the steer applied. A camera
measurement that is ``d_c`` periods old is fused at its own time, with the yaw
rate of that time, and the estimate is then predicted forward over the inputs
applied since, fusing the yaw rate the IMU reported at each of those periods
(the IMU is not late). A command takes effect ``d_a`` periods after it is
sent, so the MPC starts from the state predicted ``d_a`` periods ahead, over
the commands already in flight.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from hil.control.model import N_STATES, DiscreteModel
from hil.tables import Bound, ConfigError, check_bounds


@dataclass(frozen=True)
class EstimatorConfig:
    """Kalman filter on the discrete lateral model, with latency compensation."""

    #: Age of a camera measurement when it arrives, in periods of Tc.
    camera_latency_steps: int = 7
    #: Periods between sending a steer request and the EPS applying it.
    actuator_latency_steps: int = 7
    #: The wheels stand this far left of the angle EPS_STATUS reports, rad
    #: (``hil identify`` measures it): compensated from the first command;
    #: the online estimate, where on, starts from it. 0 if not known.
    steer_offset_rad: float = 0.0
    #: Process noise standard deviations per state and period
    #: (e_yL m, de_y/dt m/s, e_psi rad, psi_dot rad/s).
    process_std: tuple[float, float, float, float] = (1e-3, 2e-2, 2e-4, 2e-3)
    #: Measurement noise standard deviations (e_yL m, e_psi rad, psi_dot rad/s).
    measurement_std: tuple[float, float, float] = (5e-3, 1e-3, 1e-3)
    #: A measurement this far from the filter's prediction (e_yL m, e_psi rad,
    #: psi_dot rad/s) is not used; several in a row make the sensor implausible.
    #: What a fault-free sensor can show is the model's error, not its noise:
    #: on cars the controller was not told about (campaigns/robust.toml with
    #: every gate open, 96 runs) the innovations reached 0.060 m, 0.0059 rad and
    #: 0.025 rad/s, in the tightest bend at 15 m/s with a camera 150 ms late.
    #: The gates are those with half again as margin, or more (the heading's:
    #: 0.01 is 10 of its noise's standard deviations); campaigns/gates.toml
    #: measures it. The former 0.05 m and 0.02 rad/s blamed sound sensors for
    #: a model error there: the controller let go of the car in 29 of those
    #: runs and lost it in 8. The price: a camera jump up to 0.1 m and a
    #: yaw-rate step or bias up to 0.04 rad/s are no longer refused here.
    innovation_gate: tuple[float, float, float] = (0.1, 0.01, 0.04)
    #: Consecutive out-of-gate measurements that make the sensor implausible.
    gate_frames: int = 3
    #: After this many, the filter starts over from the measurement.
    reinit_after: int = 20

    def __post_init__(self) -> None:
        check_bounds(self, ESTIMATOR_BOUNDS, "estimator")
        for name, n in (("process_std", 4), ("measurement_std", 3), ("innovation_gate", 3)):
            if len(getattr(self, name)) != n:
                raise ConfigError(f"estimator.{name} must have {n} entries, got {getattr(self, name)!r}")


#: The most periods of latency the filter compensates (the configuration's bound).
MAX_LATENCY_STEPS = 20
#: The largest steering offset compensated: the uncertainty set's
#: (hil/control/envelope.py), as far as the output lets the straight-ahead
#: command go (hil/supervisor/output.py MAX_CENTRE_RAD).
MAX_STEER_OFFSET_RAD = math.radians(0.5)

ESTIMATOR_BOUNDS = {
    "camera_latency_steps": Bound(0, MAX_LATENCY_STEPS, "a camera 200 ms late cannot steer a car", integer=True),
    "actuator_latency_steps": Bound(0, MAX_LATENCY_STEPS, "an EPS 200 ms late cannot be steered through", integer=True),
    "steer_offset_rad": Bound(
        -MAX_STEER_OFFSET_RAD,
        MAX_STEER_OFFSET_RAD,
        "rad; the uncertainty set's largest, 0.5 deg, as far as compensated",
    ),
    "process_std": Bound(1e-9, 10.0, "per period, in the states' units; beyond is no model at all"),
    "measurement_std": Bound(1e-9, 10.0, "in the outputs' units; beyond is no sensor at all"),
    "innovation_gate": Bound(1e-6, 100.0, "in the outputs' units"),
    "gate_frames": Bound(1, 20, "a sensor out of the gate for 200 ms is implausible", integer=True),
    "reinit_after": Bound(1, 1000, "periods of coasting before the filter starts over", integer=True),
}


def filter_gains(model: DiscreteModel, config: EstimatorConfig) -> tuple[np.ndarray, np.ndarray]:
    """:func:`steady_state_gain` and :func:`yaw_rate_gain` from one solution
    of the Riccati equation (the schedule needs both at every speed)."""
    Q = np.diag(np.square(config.process_std))
    R = np.diag(np.square(config.measurement_std))
    C = model.C
    P = scipy.linalg.solve_discrete_are(model.Phi.T, C.T, Q, R)  # a priori covariance
    c = C[2]
    return P @ C.T @ np.linalg.inv(C @ P @ C.T + R), P @ c / (c @ P @ c + R[2, 2])


def steady_state_gain(model: DiscreteModel, config: EstimatorConfig) -> np.ndarray:
    """Kalman gain ``K`` (4 x 3) of the filter ``x+ = x- + K (y - C x-)``."""
    return filter_gains(model, config)[0]


def yaw_rate_gain(model: DiscreteModel, config: EstimatorConfig) -> np.ndarray:
    """Gain (4,) of the IMU's yaw rate alone, fused at each period between the
    camera's time and now while the estimate is predicted forward. The IMU is
    not late: without these the prediction over the camera's latency runs on
    the model alone, and on a car whose tyres are not the model's it is wrong
    by the time it reaches now (``tools/robust_sweep.py cars``: at 30 m/s 38
    of 256 cars diverged without them, 25 with them). The full filter's
    covariance stands in for the one after each of these updates: an
    approximation, which the robustness check judges with the rest of the
    loop. On such a car it moves the lateral speed away from the car's, to
    what the model needs to turn at the yaw rate measured; corrections of the
    yaw rate and heading alone held fewer cars on the map (at 30 m/s 33 of
    208 diverging, 25 with this gain)."""
    return filter_gains(model, config)[1]


def _settled_lateral_velocity(model: DiscreteModel, y: np.ndarray, u: float, psi_dot_d: float) -> float:
    """``de_y/dt`` at which the model's lateral-velocity row stands still with
    the measured ``(e_yL, e_psi, psi_dot)`` and the steer ``u``: ``V e_psi``
    for a car on a straight with its wheels straight and no yaw rate, plus the
    slip a steady turn has. A filter that started from 0 saw a car that starts
    at a heading to its lane move off faster than it predicts (2 m/s at 10 m/s
    and 0.2 rad), left its innovation gate within five periods, and blamed its
    fault-free camera and IMU for it: the car was never engaged (issue 22)."""
    phi = model.Phi[1]
    rest = phi[0] * y[0] + phi[2] * y[1] + phi[3] * y[2] + model.Gamma2[1] * u + model.Gammaq[1] * psi_dot_d
    return float(rest / (1.0 - phi[1]))  # |Phi[1, 1]| < 1: the lateral velocity's own dynamics are damped


class LateralEstimator:
    """Per-tick filter. Call :meth:`update` once per period, with or without a
    camera measurement, then :meth:`commanded` with the steer actually sent.

    Indices, with ``k`` the current tick: command ``c_j`` is sent at tick ``j``;
    the vehicle applies ``a_j = c_(j - d_a)`` over ``[j, j + 1)``.
    """

    def __init__(self, config: EstimatorConfig) -> None:
        self._dc = config.camera_latency_steps
        self._da = config.actuator_latency_steps
        # Room for any latency the configuration allows, so that an online
        # estimate can change them (:meth:`set_latencies`) without losing history.
        depth = MAX_LATENCY_STEPS * 2 + 2
        self._commands: deque[float] = deque([0.0] * depth, maxlen=depth)  # [-1] is c_(k-1)
        self._yaw: deque[float] = deque([0.0] * (MAX_LATENCY_STEPS + 1), maxlen=MAX_LATENCY_STEPS + 1)  # [-1] now
        self.x = np.zeros(N_STATES)  #: estimate at the camera's time, k - d_c
        self._shift = 0  #: a change of d_c not yet applied to x
        self.initialised = False
        self._gate = tuple(config.innovation_gate)
        self._gate_frames = config.gate_frames
        self._reinit_after = config.reinit_after
        self.rejected_in_a_row = 0
        #: Which measurement left the gate last: 0 camera (e_yL, e_psi), 1 IMU (psi_dot), or None.
        self.suspect: int | None = None
        #: The largest |innovation| seen at the camera's time (e_yL, e_psi, psi_dot), gated or not:
        #: what the gates must leave room for on a sound car (campaign figures).
        self.peak_innovation = (0.0, 0.0, 0.0)

    @property
    def latencies(self) -> tuple[int, int]:
        """``(d_c, d_a)`` compensated now."""
        return self._dc, self._da

    def set_latencies(self, camera_steps: int, actuator_steps: int) -> None:
        """Compensate other latencies from the next period on (an online
        estimate's). The estimate is at the camera's time, so a new camera
        latency moves it: at the next update it is predicted forward over a
        shorter latency, or held over a longer one (exact for one period more;
        a larger jump up leaves it ahead of the camera until it has waited
        the jump out)."""
        dc, da = int(camera_steps), int(actuator_steps)
        if not (0 <= dc <= MAX_LATENCY_STEPS and 0 <= da <= MAX_LATENCY_STEPS):
            raise ValueError(f"latencies must be in 0..{MAX_LATENCY_STEPS} periods, got {dc} and {da}")
        if self.initialised:  # periods the estimate must move on (negative: wait) at the next update
            self._shift += self._dc - dc
        self._dc, self._da = dc, da

    @property
    def implausible(self) -> bool:
        """Several measurements in a row were far from the prediction."""
        return self.rejected_in_a_row >= self._gate_frames

    @property
    def last_command(self) -> float:
        """``c_(k-1)``: the MPC's ``u(k-1)``."""
        return self._commands[-1]

    def _applied(self, offset: int) -> float:
        """``a_(k + offset)`` for ``offset <= d_a - 1``; zero before the first command."""
        back = self._da - offset
        return self._commands[-back] if back <= len(self._commands) else 0.0

    def update(
        self,
        model: DiscreteModel,
        gain: np.ndarray,
        camera: tuple[float, float] | None,
        yaw_rate: float,
        psi_dot_d: float,
        yaw_gain: np.ndarray | None = None,
    ) -> np.ndarray:
        """Advance one period; return the state the MPC starts from (``d_a``
        periods ahead of now). ``camera`` is ``(e_yL, e_psi)``, or None when no
        new camera frame came this period. ``yaw_gain`` (:func:`yaw_rate_gain`)
        fuses the yaw rates since the camera's time on the way to now; None:
        the model alone (the filter as it was, for comparison)."""
        self._yaw.append(yaw_rate)
        # From the camera's time of the last period to this one's: one step, or
        # as many as a new camera latency moved it (none while the camera's
        # time waits for a longer latency to catch up).
        steps, self._shift = 1 + self._shift, 0
        x = self.x
        for j in range(steps):
            x = model.step(x, self._applied(-1 - self._dc - (steps - 1) + j), psi_dot_d)
        if steps < 0:
            self._shift = steps  # a jump of more than a period: wait the rest out
        if camera is not None:
            y = np.array([camera[0], camera[1], self._yaw[-1 - self._dc]])
            if self.initialised:
                innovation = y - model.C @ x
                i_yl, i_psi, i_yaw = innovation.tolist()  # three floats: cheaper than numpy here
                a_yl, a_psi, a_yaw = abs(i_yl), abs(i_psi), abs(i_yaw)
                p_yl, p_psi, p_yaw = self.peak_innovation
                if a_yl > p_yl or a_psi > p_psi or a_yaw > p_yaw:  # rare once settled: no tuple a period
                    self.peak_innovation = (max(p_yl, a_yl), max(p_psi, a_psi), max(p_yaw, a_yaw))
                g_yl, g_psi, g_yaw = self._gate
                camera_out = a_yl > g_yl or a_psi > g_psi
                if not (camera_out or a_yaw > g_yaw):
                    x = x + gain @ innovation
                    self.rejected_in_a_row = 0
                    self.suspect = None
                else:  # coast on the model; the measurement is not trusted
                    self.rejected_in_a_row += 1
                    self.suspect = 0 if camera_out else 1
                    if self.rejected_in_a_row >= self._reinit_after:
                        self.initialised = False
            if not self.initialised:  # start from the measurement
                u = self._applied(-1 - self._dc)
                x = np.array([y[0], _settled_lateral_velocity(model, y, u, psi_dot_d), y[1], y[2]])
                self.initialised = True
                self._shift = 0
        self.x = x
        for offset in range(-self._dc, self._da):
            x = model.step(x, self._applied(offset), psi_dot_d)
            if offset < 0 and yaw_gain is not None and self.initialised:
                # The yaw rate of period k + offset + 1, as the IMU reported it;
                # out of the gate it is left to the camera's time to judge.
                innovation = self._yaw[offset] - float(x[3])
                if abs(innovation) <= self._gate[2]:
                    x = x + yaw_gain * innovation
        return x

    def commanded(self, u: float) -> None:
        """Record ``c_k``, the steer sent this period (after the limits)."""
        self._commands.append(u)

    def correct_last(self, u: float) -> None:
        """What went out this period was ``u`` after all (a deadline fallback)."""
        self._commands[-1] = u
