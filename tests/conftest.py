from dataclasses import replace
from typing import NamedTuple

import numpy as np
import pytest

from hil.config.settings import ControllerConfig, TimingConfig
from hil.control.estimator import EstimatorConfig
from hil.control.model import discretise, lateral_error_model
from hil.control.presets import PAPER_CASES
from hil.control.vehicle import SEDAN
from hil.supervisor.controller import Controller
from hil.wire import frames as F
from hil.wire.codec import Codec


@pytest.fixture
def rng():
    return np.random.default_rng(20130626)


@pytest.fixture
def fine_model():
    """The paper's operating point: 30 m/s, 10 m look-ahead, Tc = 10 ms."""
    return discretise(lateral_error_model(SEDAN, 30.0, 10.0), 0.01)


# -- the safety tests' rig: a controller fed with encoded frames on a fabricated clock --
MS = 1_000_000
PERIOD_NS = 10 * MS  #: the nominal cycle (the camera period)


class Cycle(NamedTuple):
    """What one cycle put on the bus: its TickResult and its decoded CTRL_STATUS."""

    result: object  #: hil.supervisor.controller.TickResult
    status: F.ControllerStatus

    @property
    def angle(self) -> float:
        return self.result.command.angle_rad

    @property
    def active(self) -> bool:
        return self.result.command.active

    @property
    def state(self) -> F.ControllerState:
        return self.result.state


#: The rigs' frames carry no latency (the camera sees the world of its own
#: tick), so their controllers are told none.
NO_LATENCY = EstimatorConfig(camera_latency_steps=0, actuator_latency_steps=0)


class ControllerRig:
    """A :class:`Controller` fed only through ``on_frame``/``tick``/``status``,
    one cycle every 10 ms, with the senders' frames made by their own
    :class:`Codec` (their own counters). The world is not simulated: the
    camera does not answer the steering, so the estimator's innovation gate is
    opened unless ``gate`` is given."""

    def __init__(self, *, timing=None, validity=None, solver=None, gate=(100.0, 100.0, 100.0), speed_mps=30.0):
        # The supervisor's tests count in the paper's limits (0.007 rad, 0.0007 rad a cycle).
        base = replace(ControllerConfig(), mpc=PAPER_CASES["A"])
        # A small speed grid around the rig's speed: quick to build, the same MPC at 30 m/s.
        grid = dict(speed_min_mps=speed_mps - 2.0, speed_max_mps=speed_mps + 2.0)
        mpc = base.mpc if solver is None else replace(base.mpc, solver=replace(base.mpc.solver, **solver))
        config = replace(
            base,
            timing=replace(TimingConfig(), **{**grid, **(timing or {})}),
            estimator=replace(NO_LATENCY, innovation_gate=gate) if gate is not None else NO_LATENCY,
            validity=validity if validity is not None else base.validity,
            mpc=mpc,
        )
        self.config = config
        self.ctl = Controller(config)
        self.codec = Codec(self.ctl.matrix)  # the senders' side
        self.k = 0
        self.lane = F.CameraLane(0.2, 0.0, 0.0, F.LaneQuality.HIGH)
        self.imu = F.Imu(0.0, 0.0)
        self.speed = F.VehicleSpeed(speed_mps)
        self.eps = F.EpsStatus(F.EpsState.READY, 0.0, 0.0)
        self.send = {"CAM_LANE", "IMU", "VEH_SPEED", "EPS_STATUS"}
        self.order = ("IMU", "VEH_SPEED", "EPS_STATUS", "CAM_LANE")

    @property
    def t(self) -> int:
        return self.k * PERIOD_NS

    def feed(self, record, **encode) -> None:
        self.ctl.on_frame(*self.codec.encode(record, **encode), self.t)

    def record(self, name):
        return {"CAM_LANE": self.lane, "IMU": self.imu, "VEH_SPEED": self.speed, "EPS_STATUS": self.eps}[name]

    def step(self) -> Cycle:
        for name in self.order:
            if name in self.send and not (name == "VEH_SPEED" and self.k % 2):  # VEH_SPEED is a 20 ms message
                self.feed(self.record(name))
        result = self.ctl.tick(self.t)
        command = self.codec.decode(*result.frame)
        # What goes out is what the result says (to the signal's 1e-6 rad resolution).
        assert command.ok and command.record.active == result.command.active
        assert abs(command.record.angle_rad - result.command.angle_rad) <= 5e-7
        status = self.codec.decode(*self.ctl.status(cycle_time_us=100, deadline_missed=False))
        assert status.ok
        self.k += 1
        return Cycle(result, status.record)

    def run(self, n: int) -> list[Cycle]:
        return [self.step() for _ in range(n)]

    def run_until(self, state, limit: int = 100) -> list[Cycle]:
        """Cycles up to and including the first one in ``state``."""
        out = []
        for _ in range(limit):
            out.append(self.step())
            if out[-1].state is state:
                return out
        raise AssertionError(f"no {state.name} within {limit} cycles: {[c.state.name for c in out]}")


@pytest.fixture
def make_rig():
    """``make_rig(**options)``: a fresh :class:`ControllerRig`."""
    return ControllerRig


@pytest.fixture(scope="session")
def can_matrix():
    from hil.wire.matrix import CanMatrix

    return CanMatrix()
