"""The paper's MPC (sec. 4, Table 1): speed, look-ahead, weights, limits, and its cases A, B, C."""

from __future__ import annotations

from dataclasses import replace

from hil.control.mpc import MpcConfig
from hil.control.prediction import Horizon

PAPER_VX_MPS = 30.0
PAPER_LOOKAHEAD_M = 10.0
PAPER_TC_S = 0.01  # Tc = Tcam

#: Weights and limits shared by every case of Table 1 (only the horizon differs).
_PAPER_BASE = MpcConfig(
    horizon=Horizon(8, 4, 3),
    q_diag=(50.0, 13.0, 1.0),
    r=200.0,
    y_min=(-4.0, -0.3, -0.3),
    y_max=(4.0, 0.3, 0.3),
    u_max_rad=0.007,
    du_max_rad=0.0007,
    dt_s=PAPER_TC_S,
)

#: Table 1, plus case A with the terminal constraint of sec. 3.4.
PAPER_CASES: dict[str, MpcConfig] = {
    "A": _PAPER_BASE,
    "B": replace(_PAPER_BASE, horizon=Horizon(12)),
    "C": replace(_PAPER_BASE, horizon=Horizon(16)),
    "A_terminal": replace(_PAPER_BASE, terminal=True),
}
