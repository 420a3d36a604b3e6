"""Condensed dual-horizon MPC (paper eqs. 4, 7-12, and the terminal constraint of sec. 3.4).

    min  sum_points (y - r)' Q (y - r) + sum_i du_i' R du_i
    s.t. y_min <= y <= y_max,  u_min <= u <= u_max,  du_min <= du <= du_max
         [y at the last point = r there]            (optional terminal constraint)

condensed with eq. 5 to ``min 1/2 dU' H dU + f' dU``,
``H = 2 (Theta' Q~ Theta + R~)``, ``f = -2 Theta' Q~ (r~ - Psi x - Gamma u(k-1) - Xi psi_dot_d)``.

Everything that depends only on the configuration (``H``, the constraint matrix,
the maps from the measured vector to ``f`` and the bounds) is built once in
:func:`condense`; a tick is one matrix-vector product plus the PIQP solve.

Scaling: the increments are about 1e-4 rad while ``H`` is about 1e4, so PIQP
sees ``z = dU / du_max`` (a unit box), the cost divided by the mean of its
scaled diagonal, and every constraint row divided by its own limit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np

from hil.control.model import N_OUTPUTS, N_STATES
from hil.control.prediction import Horizon, LiftedPrediction
from hil.control.qp import DenseQp, QpResult, QpSnapshot, QpStatus, SolverSettings
from hil.control.vehicle import VehicleParams
from hil.tables import Bound, ConfigError, check_bounds


def _vec3(name: str, value) -> tuple[float, float, float]:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (N_OUTPUTS,):
        raise ConfigError(f"mpc.{name} must have {N_OUTPUTS} entries (e_yL, e_psi, psi_dot), got {value!r}")
    return tuple(float(v) for v in arr)


#: Largest |limit| per output (e_yL m, e_psi rad, psi_dot rad/s): what the
#: camera and the IMU measure (plant/sensors.py, the DBC's ranges).
OUTPUT_RANGE = (10.0, 0.6, 1.3)
#: Decision variables: PIQP's dense solve grows with their cube (16: case C).
MAX_POINTS = 40
#: Fine steps of prediction: 5 s at 10 ms.
MAX_SPAN_STEPS = 500

MPC_BOUNDS = {
    "q_diag": Bound(0.0, 1e6, "weights on e_yL, e_psi, psi_dot"),
    "r": Bound(1e-3, 1e6, "weight on the increments; it keeps H positive definite"),
    "u_max_rad": Bound(1e-4, 0.5, "rad; also within EPS_CMD's range"),
    "rate_max_rps": Bound(1e-4, 10.0, "rad/s of road-wheel angle"),
    "a_lat_max_mps2": Bound(0.1, math.inf, "m/s^2; inf: no limit"),
    "accel_max_mps2": Bound(0.5, 30.0, "m/s^2 of speed gained; a car brakes at about 10"),
    "dt_s": Bound(1e-3, 0.1, "s"),
}


@dataclass(frozen=True)
class MpcConfig:
    """Weights, limits and horizon of the MPC (one configuration, immutable)."""

    horizon: Horizon
    q_diag: tuple[float, float, float] = (50.0, 13.0, 1.0)  #: weights on e_yL, e_psi, psi_dot
    r: float = 200.0  #: weight on each input increment, 1/rad^2
    y_min: tuple[float, float, float] = (-4.0, -0.3, -0.3)  #: m, rad, rad/s
    y_max: tuple[float, float, float] = (4.0, 0.3, 0.3)
    u_max_rad: float = 0.007  #: |road-wheel angle| limit, rad
    rate_max_rps: float = 0.07  #: |road-wheel angle rate| limit, rad/s (the paper's 0.0007 rad per 10 ms)
    #: Lateral-acceleration limit, m/s^2: it tightens the angle limit as speed
    #: grows, through the steady-state yaw gain (:meth:`at_speed`); inf: none.
    a_lat_max_mps2: float = math.inf
    #: The fastest the car gains speed, m/s^2. The angle limit falls as speed
    #: grows; where it would fall faster than the rate limit can follow while
    #: the car gains speed this fast, it is lowered ahead of time
    #: (:meth:`feasible_limit_at`), so that no command is ever beyond it. A
    #: passenger car gains up to about 5 m/s^2 from low speed (0-100 km/h in
    #: 5.5 s); a faster one needs this raised (its angle limit then lower
    #: between about 6 and 8 m/s). Beyond it, the rate limit wins.
    accel_max_mps2: float = 5.0
    terminal: bool = False  #: y at the last predicted point equals the reference (sec. 3.4)
    dt_s: float = 0.01  #: ``Tc``
    solver: SolverSettings = SolverSettings()

    def __post_init__(self) -> None:
        object.__setattr__(self, "q_diag", _vec3("q_diag", self.q_diag))
        object.__setattr__(self, "y_min", _vec3("y_min", self.y_min))
        object.__setattr__(self, "y_max", _vec3("y_max", self.y_max))
        check_bounds(self, MPC_BOUNDS, "mpc")
        if any(lo >= hi or np.isnan(lo) or np.isnan(hi) for lo, hi in zip(self.y_min, self.y_max)):
            raise ConfigError(f"mpc.y_min must be below mpc.y_max, got {self.y_min} and {self.y_max}")
        for name, side in (("y_min", -1.0), ("y_max", 1.0)):
            for value, largest, output in zip(getattr(self, name), OUTPUT_RANGE, ("e_yL", "e_psi", "psi_dot")):
                if not (np.isinf(value) and value * side > 0) and not abs(value) <= largest:
                    raise ConfigError(
                        f"mpc.{name}: the {output} limit must be within +-{largest:g} (what the sensors measure) "
                        f"or {'-' if side < 0 else ''}inf, got {value!r}"
                    )
        if self.du_max_rad > self.u_max_rad:
            raise ConfigError(
                f"mpc.rate_max_rps allows {self.du_max_rad:g} rad per period, more than mpc.u_max_rad = "
                f"{self.u_max_rad:g}: at most {self.u_max_rad / self.dt_s:g} rad/s"
            )
        h = self.horizon
        if h.n_points > MAX_POINTS or h.span_steps > MAX_SPAN_STEPS:
            raise ConfigError(
                f"mpc: a horizon of {h.n_points} points over {h.span_steps} steps is too large "
                f"(at most {MAX_POINTS} points, the QP's variables, and {MAX_SPAN_STEPS} steps)"
            )

    @property
    def du_max_rad(self) -> float:
        """The rate limit as the paper writes it: the largest step per period ``Tc``."""
        return self.rate_max_rps * self.dt_s

    def angle_limit_at(self, vehicle: VehicleParams, speed_mps: float) -> float:
        """The road-wheel angle limit at ``speed_mps``: ``u_max_rad``, or less
        where that angle would ask more than ``a_lat_max_mps2`` in steady state.
        (Not positive beyond an oversteering car's critical speed, where no
        angle keeps to a lateral acceleration: :class:`SpeedSchedule` refuses it.)"""
        if math.isinf(self.a_lat_max_mps2) or speed_mps <= 0.0:  # at a standstill no angle turns the car
            return self.u_max_rad
        return min(self.u_max_rad, self.a_lat_max_mps2 * vehicle.steer_per_accel(speed_mps))

    def feasible_limit_at(self, vehicle: VehicleParams, speed_mps: float, ahead_mps: float = 0.0) -> float:
        """The angle limit at ``speed_mps`` that the rate limit can always keep
        to: :meth:`angle_limit_at`, or lower where that falls, as the car gains
        speed at ``accel_max_mps2``, faster than ``rate_max_rps`` follows.
        ``ahead_mps``: how much faster the next speed measurement may say the
        car is (what it gains until then at ``accel_max_mps2``, plus the
        measurement's resolution): the command must reach that speed's limit
        in one rate step, so the limit is no higher than that one plus a step.
        It falls by at most a rate step per period as ``ahead_mps`` grows at
        the acceleration, so a measurement that is late, lost or refused
        still finds the command within the limit it brings."""
        here = self._falling_limit(vehicle, speed_mps)
        if ahead_mps > 0.0 and math.isfinite(speed_mps):
            ahead = self._falling_limit(vehicle, speed_mps + ahead_mps)
            here = min(here, ahead + self.du_max_rad)
        return here

    def _falling_limit(self, vehicle: VehicleParams, speed_mps: float) -> float:
        """:meth:`feasible_limit_at` for a speed measured continuously:
        ``min over w >= V of limit(w) + c (w - V)``, ``c`` the rate over the
        acceleration (rad per m/s): it never falls by more than ``c`` per m/s,
        so a command at it is still within it a period later, at one rate step.
        In closed form: the stated limit ``a (l / w^2 + K_us)``, capped at
        ``u_max_rad``, is convex beyond the cap, so the minimum is at ``V``, at
        the cap's speed, or where its slope is ``-c``."""
        stated = self.angle_limit_at(vehicle, speed_mps)
        a = self.a_lat_max_mps2
        if math.isinf(a) or not math.isfinite(speed_mps):
            return stated
        base, k = vehicle.wheelbase_m, vehicle.understeer_gradient_rad_per_mps2
        headroom = self.u_max_rad / a - k  # l / w^2 at the cap
        if headroom <= 0.0:  # the cap holds at every speed: the limit never falls
            return stated
        c = self.rate_max_rps / self.accel_max_mps2
        w = max(speed_mps, math.sqrt(base / headroom), (2.0 * a * base / c) ** (1.0 / 3.0))
        return min(stated, a * (base / (w * w) + k) + c * (w - max(speed_mps, 0.0)))

    def at_speed(self, vehicle: VehicleParams, speed_mps: float) -> MpcConfig:
        """This configuration with its angle limit scheduled for ``speed_mps``:
        what the MPC of that operating point is built with."""
        u_max = self.angle_limit_at(vehicle, speed_mps)
        return self if u_max == self.u_max_rad else replace(self, u_max_rad=u_max)

    @property
    def horizon_s(self) -> float:
        return self.horizon.span_steps * self.dt_s

    @property
    def n_constraints(self) -> int:
        """Rows of the paper's ``G dU <= b`` (eq. 11): output, input and rate
        limits, each one-sided, plus the terminal equalities."""
        npts = self.horizon.n_points
        return 2 * (N_OUTPUTS * npts + npts + npts) + (N_OUTPUTS if self.terminal else 0)


#: Penalties on the two slack variables of the soft QP, in the units of the
#: scaled QP (its cost has a mean Hessian diagonal of 1; a slack of 1 is a
#: violation by the whole limit). The linear term makes the penalty exact:
#: where the hard QP is feasible the soft one has the same solution, so the
#: soft QP only needs solving when the hard one fails. Measured on 600 random
#: ticks against the hard solutions (tests/test_mpc.py): 1e3 differed on 19,
#: 1e4 on 1, 1e5 on none, at 15 PIQP iterations (median) against 12 for 1e3.
SLACK_LINEAR = 1e5
#: The soft QP's own stopping tolerance. With penalties this large PIQP cannot
#: reach 1e-8 on some ticks (measured: at a 4.5 m target beyond a 4 m limit it
#: stopped at max_iter on every one); 1e-6 of the rate limit is 7e-10 rad,
#: far below the steer request's resolution of 1e-6 rad.
SOFT_EPS_ABS = 1e-6
SLACK_QUADRATIC = 10.0
#: The input limits are softened too, so that a previous input beyond them
#: (the driver's wheel angle before engaging, a limit that tightens with speed)
#: never leaves the controller without a plan, but at a much higher price than
#: the outputs: the plan leaves its input limits only when nothing else is
#: possible (and the limiter clamps what is sent anyway).
INPUT_SLACK_FACTOR = 10.0
N_SLACKS = 2  #: [output slack, input slack]


@dataclass(frozen=True)
class CondensedQp:
    """The condensed QP in the variables ``z = dU / du_max``.

    The per-tick vector ``p = [x (4), u(k-1), psi_dot_d, r~ (3 NP)]`` enters
    linearly: ``[c; g; b] = W p + w0`` with ``h_l = lo + g``, ``h_u = hi + g``.
    """

    lifted: LiftedPrediction
    config: MpcConfig
    H: np.ndarray  #: unscaled Hessian of eq. 12, for reference and tests
    P: np.ndarray  #: scaled Hessian handed to PIQP
    G: np.ndarray  #: scaled inequality rows: outputs (3 NP), then inputs (NP); each in units of its limit
    A: np.ndarray | None  #: scaled terminal equality rows (3) or None
    W: np.ndarray  #: (NP + rows(G) + rows(A), len(p))
    lo: np.ndarray
    hi: np.ndarray
    z_bound: float  #: the box |z| <= z_bound
    du_scale: float
    cost_scale: float
    row_scale: np.ndarray  #: what each row of G was multiplied by
    soft: SoftQp  #: the same QP with every limit softened, for the ticks the hard one fails

    @property
    def n_vars(self) -> int:
        return self.lifted.horizon.n_points

    def physical(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
        """The same QP for the vector ``p`` in physical units (rad, the cost of
        eq. 12), undoing the scaling: ``(H, f, G, h_l, h_u, du_max)`` of
        ``min 1/2 dU' H dU + f' dU  s.t.  h_l <= G dU <= h_u, |dU| <= du_max``
        (``hil tune-solver`` compares PIQP on it with the scaled one)."""
        n, ng = self.n_vars, self.G.shape[0]
        w = self.W @ p
        row = self.row_scale
        G = self.G / (row[:, None] * self.du_scale)
        g = w[n : n + ng]
        return (
            self.H,
            w[:n] / (self.cost_scale * self.du_scale),
            G,
            (self.lo + g) / row,
            (self.hi + g) / row,
            self.du_scale,
        )

    @property
    def n_params(self) -> int:
        return N_STATES + 2 + N_OUTPUTS * self.n_vars


@dataclass(frozen=True)
class SoftQp:
    """The condensed QP with soft limits, in ``v = [z, s_y, s_u]``.

    Every output row may be violated by ``s_y >= 0`` and every input row by
    ``s_u >= 0``, in units of the row's own limit, at an exact penalty: this QP
    is feasible from every state the car can be in, and equals the hard QP
    wherever that one is feasible. PIQP's rows hold each finite side of a hard
    row once, with its slack: ``G z - s <= hi`` (rows ``upper``) and
    ``G z + s >= lo`` (rows ``lower``).
    """

    P: np.ndarray
    G: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    v_lo: np.ndarray  #: box on v: |z| <= z_bound, slacks >= 0
    v_hi: np.ndarray
    rows: np.ndarray  #: index of the hard row behind each soft row
    c_slack: np.ndarray  #: the slacks' linear penalties

    @classmethod
    def of(cls, P, G, lo, hi, n_output_rows: int, z_bound: float) -> SoftQp:
        m, n = G.shape
        slack = np.zeros((m, N_SLACKS))
        slack[:n_output_rows, 0] = 1.0
        slack[n_output_rows:, 1] = 1.0
        upper, lower = np.flatnonzero(np.isfinite(hi)), np.flatnonzero(np.isfinite(lo))
        P_v = np.zeros((n + N_SLACKS, n + N_SLACKS))
        P_v[:n, :n] = P
        P_v[n:, n:] = np.diag([SLACK_QUADRATIC, SLACK_QUADRATIC * INPUT_SLACK_FACTOR])
        return cls(
            P=P_v,
            G=np.vstack([np.hstack([G[upper], -slack[upper]]), np.hstack([G[lower], slack[lower]])]),
            lo=np.concatenate([np.full(len(upper), -np.inf), lo[lower]]),
            hi=np.concatenate([hi[upper], np.full(len(lower), np.inf)]),
            v_lo=np.concatenate([np.full(n, -z_bound), np.zeros(N_SLACKS)]),
            v_hi=np.concatenate([np.full(n, z_bound), np.full(N_SLACKS, np.inf)]),
            rows=np.concatenate([upper, lower]),
            c_slack=np.array([SLACK_LINEAR, SLACK_LINEAR * INPUT_SLACK_FACTOR]),
        )


def _row_scale(G: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Scale each constraint row to its own limit, so that it reads "fraction of
    the limit" (bounds within +-1 around a zero free response).

    Measured on the paper's run (`hil tune-solver`), this halves PIQP's
    iterations against rows normalised to unit length. A row with only one
    finite limit is scaled to that one.
    """
    limit = np.fmax(np.where(np.isfinite(lo), np.abs(lo), np.nan), np.where(np.isfinite(hi), np.abs(hi), np.nan))
    limit = np.where(np.isnan(limit), np.linalg.norm(G, axis=1), limit)  # no finite limit: unit length
    return 1.0 / np.where(limit > 0.0, limit, 1.0)


def condense(lifted: LiftedPrediction, config: MpcConfig) -> CondensedQp:
    """Build the scaled condensed QP for one model (one speed) and one configuration."""
    horizon = lifted.horizon
    if config.horizon != horizon:
        raise ValueError("the lifted prediction and the MPC configuration have different horizons")
    npts = horizon.n_points
    ny = N_OUTPUTS * npts
    q_lift = np.tile(np.asarray(config.q_diag), npts)
    Theta = lifted.Theta

    H = 2.0 * (Theta.T @ (q_lift[:, None] * Theta) + config.r * np.eye(npts))

    # Maps from p = [x, u_prev, psi_d, r~] to the free response and to c = r~ - free response.
    free = np.hstack([lifted.Psi, lifted.Gamma[:, None], lifted.Xi[:, None], np.zeros((ny, ny))])
    track = np.hstack([-lifted.Psi, -lifted.Gamma[:, None], -lifted.Xi[:, None], np.eye(ny)])
    n_p = free.shape[1]

    d = config.du_max_rad
    H_z = d * d * H
    cost_scale = 1.0 / float(np.mean(np.diag(H_z)))
    P = cost_scale * H_z
    W_f = cost_scale * d * (-2.0 * Theta.T @ (q_lift[:, None] * track))

    # Output rows: y_min - free <= Theta dU <= y_max - free.
    Gy = Theta * d
    # Input rows: u_min - u_prev <= cumsum(dU) <= u_max - u_prev.
    Gu = np.tril(np.ones((npts, npts))) * d
    u_prev_col = np.zeros((npts, n_p))
    u_prev_col[:, N_STATES] = 1.0
    G = np.vstack([Gy, Gu])
    W_g = np.vstack([-free, -u_prev_col])
    lo = np.concatenate([np.tile(config.y_min, npts), np.full(npts, -config.u_max_rad)])
    hi = np.concatenate([np.tile(config.y_max, npts), np.full(npts, config.u_max_rad)])
    # An output with no finite limit on either side is no constraint at all;
    # PIQP would zero such rows and print a warning on every update.
    keep = np.isfinite(lo) | np.isfinite(hi)
    n_output_rows = int(keep[:ny].sum())
    G, W_g, lo, hi = G[keep], W_g[keep], lo[keep], hi[keep]
    row = _row_scale(G, lo, hi)
    G, W_g, lo, hi = G * row[:, None], W_g * row[:, None], lo * row, hi * row

    blocks = [W_f, W_g]
    A = None
    if config.terminal:
        last = slice(ny - N_OUTPUTS, ny)
        # In the units of the output limits, like the inequality rows.
        arow = _row_scale(Gy[last], np.asarray(config.y_min), np.asarray(config.y_max))
        A = Gy[last] * arow[:, None]
        blocks.append(track[last] * arow[:, None])

    W = np.vstack(blocks)
    # Mpc.solve relies on this: finite p and finite W give finite QP vectors.
    if not (np.isfinite(W).all() and np.isfinite(P).all() and np.isfinite(G).all()):
        raise ValueError("the model gives non-finite QP matrices; check the vehicle parameters")
    return CondensedQp(
        lifted=lifted,
        config=config,
        H=H,
        P=P,
        G=G,
        A=A,
        W=W,
        lo=lo,
        hi=hi,
        z_bound=1.0,
        du_scale=d,
        cost_scale=cost_scale,
        row_scale=row,
        soft=SoftQp.of(P, G, lo, hi, n_output_rows, 1.0),
    )


class MpcSolution(NamedTuple):
    """The outcome of one tick. (A named tuple: it is made on every tick.)"""

    status: QpStatus  #: of the QP as configured (with the terminal constraint, if any)
    du: np.ndarray  #: planned increments, rad (NP); zeros unless ``ok``
    u0: float  #: the input to apply now, ``u(k-1) + du[0]``; ``u(k-1)`` unless ``ok``
    iterations: int  #: of every QP solved this tick
    solve_time_s: float  #: PIQP's own update + solve time, every QP of this tick
    relaxed: bool = False  #: the terminal QP failed and this plan comes from the QP without it
    #: The hard QP failed and this plan comes from the soft one; it may leave
    #: the output limits by ``output_slack`` (in units of the limit).
    softened: bool = False
    output_slack: float = 0.0

    @property
    def ok(self) -> bool:
        """A plan is available (from the configured QP or its relaxation)."""
        return self.status is QpStatus.SOLVED or self.relaxed or self.softened


class Mpc:
    """One solver instance for one condensed QP; :meth:`solve` is the per-tick call.

    The per-tick work is one product ``W p`` into preallocated buffers; ``p`` is
    assembled in a preallocated vector too.

    With the terminal constraint the problem can be infeasible: under the
    paper's rate limit a short horizon cannot always reach the reference
    exactly. Such a tick is re-solved without the terminal rows (a second
    solver, set up once) and marked ``relaxed``. Any tick whose hard QP still
    fails (a state from which the limits cannot all be kept: the car far off
    its target, a previous input beyond the input limit) is re-solved with the
    soft limits (a third solver) and marked ``softened``: that QP is always
    feasible, and it equals the hard one wherever that one is, so this order
    only saves the soft QP's cost (more rows, more iterations) on the ticks that
    do not need it.
    """

    def __init__(self, qp: CondensedQp) -> None:
        self.qp = qp
        n = qp.n_vars
        self._n = n
        self._ng = qp.G.shape[0]
        box = np.full(n, qp.z_bound)
        self._solver = DenseQp(qp.P, qp.G, -box, box, qp.A, qp.config.solver)
        self._relaxed = None if qp.A is None else DenseQp(qp.P, qp.G, -box, box, None, qp.config.solver)
        soft = qp.soft
        loose = replace(qp.config.solver, eps_abs=max(qp.config.solver.eps_abs, SOFT_EPS_ABS))
        loose = replace(loose, eps_rel=max(loose.eps_rel, SOFT_EPS_ABS / 10))
        self._soft = DenseQp(soft.P, soft.G, soft.v_lo, soft.v_hi, None, loose)
        self._c_soft = np.concatenate([np.zeros(n), soft.c_slack])
        # The angle limit is set per tick (:meth:`set_angle_limit`): its rows
        # (G's last NP, each scaled to the limit it was built with) get new
        # bounds, here and in this solver's copy of the soft QP's.
        self._soft_lo, self._soft_hi = soft.lo.copy(), soft.hi.copy()
        first_input = self._ng - n
        self._input_scale = float(qp.row_scale[first_input])
        self._soft_upper_inputs = np.flatnonzero(np.isfinite(soft.hi) & (soft.rows >= first_input))
        self._soft_lower_inputs = np.flatnonzero(np.isfinite(soft.lo) & (soft.rows >= first_input))
        self.u_max_rad = qp.config.u_max_rad  #: the angle limit of the box now
        self._p = np.zeros(qp.n_params)
        self._w = np.empty(qp.W.shape[0])
        # h_l and h_u are rows of one buffer, filled by a single broadcast add.
        self._lohi = np.vstack([qp.lo, qp.hi])
        self._h = np.empty((2, self._ng))
        self._h_l, self._h_u = self._h[0], self._h[1]
        # The e_yL rows of the prediction, one map of (x, u(k-1), psi_dot_d, dU):
        # what the plan foresees (:meth:`foreseen_error`), in one product.
        lifted, e = qp.lifted, slice(0, None, N_OUTPUTS)
        self._e_map = np.hstack([lifted.Psi[e], lifted.Gamma[e, None], lifted.Xi[e, None], lifted.Theta[e]])
        self._e_in = np.empty(self._e_map.shape[1])
        self._e = np.empty(self._e_map.shape[0])

    @property
    def horizon(self) -> Horizon:
        return self.qp.lifted.horizon

    def set_angle_limit(self, u_max_rad: float) -> None:
        """The input box ``|u| <= u_max_rad`` from the next solve on: the
        limit of the speed driven now, which the output holds the command to
        (the point was built with its cell's). A few slice writes, no rebuild."""
        if u_max_rad == self.u_max_rad or not u_max_rad > 0.0:
            return
        bound = self._input_scale * u_max_rad
        inputs = slice(self._ng - self._n, self._ng)
        self._lohi[0, inputs] = -bound
        self._lohi[1, inputs] = bound
        self._soft_hi[self._soft_upper_inputs] = bound
        self._soft_lo[self._soft_lower_inputs] = -bound
        self.u_max_rad = u_max_rad

    def last_qp(self) -> QpSnapshot:
        """The QP of the last solve, copied, to solve again (``hil bench``)."""
        n, ng = self._n, self._ng
        b = self._w[n + ng :].copy() if self.qp.A is not None else None
        return QpSnapshot(self._solver, self._w[:n].copy(), self._h_l.copy(), self._h_u.copy(), b)

    def solve(self, x: np.ndarray, u_prev: float, reference: np.ndarray, psi_dot_d: float = 0.0) -> MpcSolution:
        """Solve one tick.

        ``reference`` holds the desired outputs at the predicted points, shape
        ``(NP, 3)`` or flat ``(3 NP,)``.
        """
        p = self._p
        p[:N_STATES] = x
        p[N_STATES] = u_prev
        p[N_STATES + 1] = psi_dot_d
        p[N_STATES + 2 :] = np.ravel(reference)
        # One sum checks every entry for NaN/Inf; W is finite, so then are the
        # QP vectors and the solver need not check them again.
        if not math.isfinite(p.sum()):
            return MpcSolution(QpStatus.INVALID_INPUT, np.zeros(self._n), float(u_prev), 0, 0.0)
        w = np.matmul(self.qp.W, p, out=self._w)
        n, ng = self._n, self._ng
        g = w[n : n + ng]
        c = w[:n]
        np.add(self._lohi, g, out=self._h)
        b = w[n + ng :] if self.qp.A is not None else None
        res: QpResult = self._solver.solve(c, self._h_l, self._h_u, b, inputs_checked=True)
        status, iterations, run_time, relaxed = res.status, res.iterations, res.run_time_s, False
        if not res.ok and self._relaxed is not None:
            res = self._relaxed.solve(c, self._h_l, self._h_u, inputs_checked=True)
            iterations += res.iterations
            run_time += res.run_time_s
            relaxed = res.ok
        softened, slack = False, 0.0
        if not res.ok:
            res = self._solve_soft(c, g)
            iterations += res.iterations
            run_time += res.run_time_s
            if not res.ok:
                return MpcSolution(status, np.zeros(n), float(u_prev), iterations, run_time)
            softened, slack = True, max(float(res.z[n]), 0.0)
        du = np.multiply(res.z[:n], self.qp.du_scale, out=res.z[:n])  # z is our copy: scale it in place
        return MpcSolution(status, du, float(u_prev + du[0]), iterations, run_time, relaxed, softened, slack)

    def foreseen_error(
        self, x: np.ndarray, u_prev: float, reference: np.ndarray, du: np.ndarray, psi_dot_d: float = 0.0
    ) -> float:
        """The largest lateral error at the look-ahead, ``|e_yL - reference|``
        in m, that the plan ``du`` foresees at the predicted points: what the
        limits let the car do, as the model sees it. A non-finite input gives inf."""
        v = self._e_in
        v[:N_STATES] = x
        v[N_STATES] = u_prev
        v[N_STATES + 1] = psi_dot_d
        v[N_STATES + 2 :] = du
        e = np.matmul(self._e_map, v, out=self._e)
        e -= np.ravel(reference)[::N_OUTPUTS]
        worst = float(np.abs(e, out=e).max())
        return worst if math.isfinite(worst) else math.inf

    def _solve_soft(self, c: np.ndarray, g: np.ndarray) -> QpResult:
        """The soft QP on this tick's vectors (off the common path: allocations are fine)."""
        soft = self.qp.soft
        self._c_soft[: self._n] = c
        g_soft = g[soft.rows]
        return self._soft.solve(self._c_soft, self._soft_lo + g_soft, self._soft_hi + g_soft, inputs_checked=True)


class Plan(NamedTuple):
    """The input sequence of the last good solution, for use when a later tick
    cannot solve: the plan is shifted, i.e. read at the fine-step offset since
    it was made (beyond its end the last input is held). Immutable, so another
    thread may read it (the deadline guard of the service)."""

    horizon: Horizon
    u_prev: float  #: ``u(k-1)`` when the plan was made
    du: np.ndarray  #: the planned increments

    def input_at(self, offset: int) -> float:
        idx = self.horizon.input_index_at(offset)
        return float(self.u_prev + self.du[: idx + 1].sum())


class Receding:
    """The receding-horizon policy, the one the controller and ``hil paper``
    share: apply the first input of a new plan; when a tick has none, read the
    last plan on, shifted by the ticks since it was made. The plan has run
    out once that is more than its span."""

    def __init__(self, horizon: Horizon) -> None:
        self.horizon = horizon
        self.plan: Plan | None = None
        self.age = 0  #: ticks since the plan was made

    def input(self, sol: MpcSolution, u_prev: float) -> float:
        """The input to request this tick, given its solution and ``u(k-1)``."""
        if sol.ok:
            self.plan, self.age = Plan(self.horizon, u_prev, sol.du), 0
            return sol.u0
        self.age += 1
        return self.plan.input_at(self.age) if self.plan is not None else u_prev

    @property
    def exhausted(self) -> bool:
        return self.age > self.horizon.span_steps
