"""Is a configuration stable? The MPC without its inequality limits is a
linear law, ``du(k) = k_x x(k) + k_u u(k-1) + (reference terms)``: with the
model it was built on, it closes a linear loop whose spectral radius says
whether the controller converges, at each speed of its schedule. With an
actuator dead time the plant has and the law does not know of, the same loop
says how much delay it tolerates.

Pure numerics: no clock, no bus. ``hil check`` and the start-up of ``hil run``
read these numbers (hil/tools/check.py).
"""

from __future__ import annotations

import numpy as np

from hil.control.model import N_STATES, DiscreteModel
from hil.control.mpc import CondensedQp


def unconstrained_law(qp: CondensedQp) -> np.ndarray:
    """``k`` with ``du(k) = k @ p`` for ``p = [x, u(k-1), psi_dot_d, r~]``: the
    first move of the QP without its inequality rows (its terminal equalities,
    if any, kept: they are always active)."""
    n = qp.n_vars
    c_map = qp.W[:n]  # c = c_map @ p
    if qp.A is None:
        z_map = -np.linalg.solve(qp.P, c_map)
    else:
        m = qp.A.shape[0]
        b_map = qp.W[-m:]  # the equality right-hand side, b = b_map @ p
        kkt = np.block([[qp.P, qp.A.T], [qp.A, np.zeros((m, m))]])
        z_map = np.linalg.lstsq(kkt, np.vstack([-c_map, b_map]), rcond=None)[0][:n]
    return qp.du_scale * z_map[0]


def closed_loop(model: DiscreteModel, law: np.ndarray, dead_steps: int = 0) -> np.ndarray:
    """The transition matrix of ``s = [x(k), u(k-1), u(k-2), ..., u(k-d)]`` with
    zero reference, the plant applying each command ``d = dead_steps`` periods
    late while the law sees the state as it is."""
    k_x, k_u = law[:N_STATES], float(law[N_STATES])
    n = N_STATES + 1 + max(dead_steps - 1, 0)
    command = np.zeros(n)  # u(k) = u(k-1) + k_x x + k_u u(k-1)
    command[:N_STATES] = k_x
    command[N_STATES] = 1.0 + k_u
    applied = command if dead_steps == 0 else np.eye(n)[N_STATES + dead_steps - 1]  # u(k - d)
    a = np.zeros((n, n))
    a[:N_STATES, :N_STATES] = model.Phi
    a[:N_STATES] += np.outer(model.Gamma2, applied)
    a[N_STATES] = command
    for i in range(N_STATES + 1, n):  # each command in flight one period older
        a[i, i - 1] = 1.0
    return a


def spectral_radius(a: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(a))))


def tolerated_dead_steps(model: DiscreteModel, law: np.ndarray, limit: int = 20) -> int:
    """The largest actuator dead time, in periods, the loop stays stable with (up to ``limit``)."""
    for d in range(limit + 1):
        if spectral_radius(closed_loop(model, law, d)) >= 1.0:
            return d - 1
    return limit
