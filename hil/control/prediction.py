"""Dual-prediction-horizon lifting (paper sec. 3.1, eqs. 5, 6).

``NP1`` near steps of ``Tc`` are followed by ``NP2`` far steps of ``Nn * Tc``.
There is one input increment per predicted point; in the far horizon each input
is held for ``Nn`` fine steps (move blocking). The lifted prediction is

    Y = Psi x(k) + Theta dU + Gamma u(k-1) + Xi psi_dot_d(k)

with ``Y`` the outputs at the ``NP1 + NP2`` predicted points stacked point by
point, and ``psi_dot_d`` held over the prediction (the road curvature seen now).
A single horizon is ``NP2 = 0``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from hil.control.model import N_OUTPUTS, N_STATES, DiscreteModel


@dataclass(frozen=True)
class Horizon:
    """Shape of a dual prediction horizon, in fine steps of ``Tc``."""

    np1: int  #: near points, spaced ``Tc``
    np2: int = 0  #: far points, spaced ``nn * Tc``
    nn: int = 1  #: ratio of the far to the near spacing

    def __post_init__(self) -> None:
        for name in ("np1", "np2", "nn"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool):
                raise ValueError(f"horizon {name} must be an integer, got {value!r}")
        if self.np1 < 1:
            raise ValueError(f"horizon np1 must be >= 1, got {self.np1}")
        if self.np2 < 0:
            raise ValueError(f"horizon np2 must be >= 0, got {self.np2}")
        if self.nn < 1:
            raise ValueError(f"horizon nn must be >= 1, got {self.nn}")

    @property
    def n_points(self) -> int:
        """``NP``: predicted points, and decision variables (``NC = NP``)."""
        return self.np1 + self.np2

    @property
    def span_steps(self) -> int:
        """Prediction time in fine steps, ``NP1 + Nn NP2``."""
        return self.np1 + self.nn * self.np2

    @cached_property
    def output_offsets(self) -> np.ndarray:
        """Fine-step offsets of the predicted points: ``1..NP1, NP1+Nn, .., NP1+NP2 Nn``."""
        near = np.arange(1, self.np1 + 1)
        far = self.np1 + self.nn * np.arange(1, self.np2 + 1)
        return np.concatenate([near, far])

    @cached_property
    def move_offsets(self) -> np.ndarray:
        """Fine-step offsets at which each increment takes effect."""
        return np.concatenate([[0], self.output_offsets[:-1]])

    def input_index_at(self, offset: int) -> int:
        """Index of the planned input in force at fine-step ``offset`` (>= 0);
        beyond the plan the last input is held."""
        return int(np.searchsorted(self.move_offsets, offset, side="right")) - 1


@dataclass(frozen=True)
class LiftedPrediction:
    """Lifted prediction matrices of eq. 5 for the outputs ``Y``."""

    horizon: Horizon
    Psi: np.ndarray  #: (3 NP, 4)
    Theta: np.ndarray  #: (3 NP, NP)
    Gamma: np.ndarray  #: (3 NP,)
    Xi: np.ndarray  #: (3 NP,)

    def predict(self, x: np.ndarray, du: np.ndarray, u_prev: float, psi_dot_d: float = 0.0) -> np.ndarray:
        """Outputs at the predicted points, shape ``(NP, 3)``."""
        y = self.Psi @ x + self.Theta @ du + self.Gamma * u_prev + self.Xi * psi_dot_d
        return y.reshape(self.horizon.n_points, N_OUTPUTS)


def lift(fine: DiscreteModel, horizon: Horizon) -> LiftedPrediction:
    """Build ``Psi, Theta, Gamma, Xi`` by running the recursion of eqs. 2 and 3
    symbolically: each point's state is an affine map of ``(x, dU, u(k-1), psi_dot_d)``.
    Near steps use ``(Phi, Gamma2, Gammaq)``, far steps ``(Phi~, Gamma2~, Gammaq~)``."""
    npts = horizon.n_points
    far = fine.repeated(horizon.nn)
    steps = [fine] * horizon.np1 + [far] * horizon.np2

    px = np.eye(N_STATES)  # d x / d x(k)
    pu = np.zeros((N_STATES, npts))  # d x / d dU
    pg = np.zeros(N_STATES)  # d x / d u(k-1)
    pq = np.zeros(N_STATES)  # d x / d psi_dot_d
    rows_x, rows_u, rows_g, rows_q = [], [], [], []
    for j, step in enumerate(steps):
        # Input in force over this step: u(k-1) + dU_0 + .. + dU_j.
        moves = np.zeros(npts)
        moves[: j + 1] = 1.0
        px = step.Phi @ px
        pu = step.Phi @ pu + np.outer(step.Gamma2, moves)
        pg = step.Phi @ pg + step.Gamma2
        pq = step.Phi @ pq + step.Gammaq
        rows_x.append(px)
        rows_u.append(pu)
        rows_g.append(pg)
        rows_q.append(pq)

    C_lift = np.kron(np.eye(npts), fine.C)
    return LiftedPrediction(
        horizon=horizon,
        Psi=C_lift @ np.vstack(rows_x),
        Theta=C_lift @ np.vstack(rows_u),
        Gamma=C_lift @ np.concatenate(rows_g),
        Xi=C_lift @ np.concatenate(rows_q),
    )
