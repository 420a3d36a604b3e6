"""The MPC presets: ``road``, the default, for a car on a real road, and the
paper's cases A, B, C (sec. 4, Table 1) for reproducing the paper."""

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
    rate_max_rps=0.07,  # 0.0007 rad per Tc
    dt_s=PAPER_TC_S,
)

#: Table 1, plus case A with the terminal constraint of sec. 3.4.
PAPER_CASES: dict[str, MpcConfig] = {
    "A": _PAPER_BASE,
    "B": replace(_PAPER_BASE, horizon=Horizon(12)),
    "C": replace(_PAPER_BASE, horizon=Horizon(16)),
    "A_terminal": replace(_PAPER_BASE, terminal=True),
}


#: Steering limits of a passenger car, and what road vehicles may ask of them.
#: The angle: 0.25 rad of road wheel is about 200 degrees at the steering
#: wheel (ratio 14:1), more than the tightest bend of the envelope needs (R =
#: 20 m: 0.14 rad). The rate: 0.2 rad/s of road wheel (160 deg/s at the
#: wheel, about half of what a column EPS motor gives), the slowest that
#: keeps the car within 1.7 m of the envelope's tightest bend entered without
#: a transition curve (measured with `hil check`: 0.1 rad/s left it 4.5 m off
#: at 8 m/s), and enough for a 3.5 m lane change in 3 s from 10 m/s up
#: (hil/control/shaping.py stretches the slower ones). The lateral
#: acceleration: 3.5 m/s^2. The envelope's bends go to 3 m/s^2 (UN Regulation
#: 79's limit for lane keeping, ACSF category B1, and ISO 11270's); the limit
#: lies above it so that the tightest of them leaves the controller room to
#: correct an error, as the steady-state angle it gives is a model's (and that
#: of its speed cell's fastest speed). It takes the angle limit down to 0.018
#: rad at 40 m/s.
ROAD_U_MAX_RAD = 0.25
ROAD_RATE_MAX_RPS = 0.2
ROAD_A_LAT_MAX_MPS2 = 3.5

#: The default: chosen by measurement over the operating envelope (README,
#: "Stability"). The paper's argument carried further: 16 decision variables
#: like case C, but 8 near steps of Tc and 8 far steps of 10 Tc, so that the
#: prediction sees 0.88 s (a rate-limited slew of the steer, and the car's
#: answer to it) where case C sees 0.16 s. A hundred times the paper's
#: increment weight, and a fifth of its lateral-error weight, keep the loop
#: stable with 140 ms of actuator dead time at every speed of the envelope
#: (the paper's weights: 20 ms at 15 m/s and up), for lane-change errors
#: within 0.1 m from 20 m/s. The yaw-rate limit lets the car hold 3 m/s^2 at
#: 5 m/s (0.6 rad/s); every output limit is soft (hil/control/mpc.py).
ROAD = MpcConfig(
    horizon=Horizon(8, 8, 10),
    q_diag=(10.0, 13.0, 1.0),
    r=20000.0,
    y_min=(-4.0, -0.3, -0.8),
    y_max=(4.0, 0.3, 0.8),
    u_max_rad=ROAD_U_MAX_RAD,
    rate_max_rps=ROAD_RATE_MAX_RPS,
    a_lat_max_mps2=ROAD_A_LAT_MAX_MPS2,
    dt_s=PAPER_TC_S,
)

DEFAULT_PRESET = "road"
#: Every preset by its name in ``mpc.preset``.
PRESETS: dict[str, MpcConfig] = {DEFAULT_PRESET: ROAD, **PAPER_CASES}
