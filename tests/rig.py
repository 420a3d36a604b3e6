"""A controller fed with hand-made frames on a fabricated clock: the shared
rig of the controller's tests (a helper module, like wire.py)."""

from dataclasses import replace

from hil.config.settings import ControllerConfig, TimingConfig
from hil.control.estimator import EstimatorConfig
from hil.control.presets import PAPER_CASES
from hil.supervisor.controller import Controller
from hil.wire import frames as F
from hil.wire.codec import Codec

MS = 1_000_000
S = F.ControllerState


class Rig:
    """A controller fed with hand-made frames on a fabricated clock."""

    def __init__(self, **timing):
        # The rig's camera does not answer the steering (the world is not simulated),
        # which the estimator's innovation gate would rightly call implausible.
        no_gate = EstimatorConfig(
            camera_latency_steps=0, actuator_latency_steps=0, innovation_gate=(100.0, 100.0, 100.0)
        )
        # Counted in the paper's limits (0.007 rad, 0.0007 rad a cycle) and its horizon.
        config = replace(
            ControllerConfig(), mpc=PAPER_CASES["A"], timing=replace(TimingConfig(), **timing), estimator=no_gate
        )
        self.ctl = Controller(config)
        self.codec = Codec(self.ctl.matrix)  # the senders' side, with their own counters
        self.k = 0
        self.lane = F.CameraLane(0.2, 0.0, 0.0, F.LaneQuality.HIGH)
        self.eps = F.EpsStatus(F.EpsState.READY, 0.0, 0.0)
        self.imu = F.Imu(0.0, 0.0)
        self.speed = 30.0
        self.send = {"CAM_LANE", "IMU", "VEH_SPEED", "EPS_STATUS"}

    @property
    def t(self):
        return self.k * 10 * MS

    def feed(self, record, counter=None):
        """Send one frame as its sender would; True if it starts a cycle."""
        return self.ctl.on_frame(*self.codec.encode(record, counter), self.t)

    def step(self):
        if "IMU" in self.send:
            self.feed(self.imu)
        if "VEH_SPEED" in self.send and self.k % 2 == 0:
            self.feed(F.VehicleSpeed(self.speed))
        if "EPS_STATUS" in self.send:
            self.feed(self.eps)
        if "CAM_LANE" in self.send:
            self.feed(self.lane)
        result = self.ctl.tick(self.t)
        decoded = self.codec.decode(*result.frame)
        assert decoded.ok  # what goes on the bus is always a well-formed, protected frame
        self.k += 1
        return result

    def run(self, n):
        return [self.step() for _ in range(n)]
