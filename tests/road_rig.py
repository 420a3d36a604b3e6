"""A controller with the default (road) preset fed hand-made frames, one cycle
every 10 ms (like tests/rig.py, which has the paper's preset), and the angle
limit the plant's record judges by at the speed last sent."""

from dataclasses import replace

from hil.config.settings import ControllerConfig
from hil.control.estimator import EstimatorConfig
from hil.supervisor.controller import Controller
from hil.wire import frames as F
from hil.wire.codec import Codec

MS = 1_000_000
S = F.ControllerState


class RoadRig:
    def __init__(self, config=None, **timing):
        no_gate = EstimatorConfig(
            camera_latency_steps=0, actuator_latency_steps=0, innovation_gate=(100.0, 100.0, 100.0)
        )
        base = config or ControllerConfig()
        self.config = replace(base, timing=replace(base.timing, **timing), estimator=no_gate)
        self.ctl = Controller(self.config)
        self.codec = Codec(self.ctl.matrix)
        self.k = 0
        self.lane = F.CameraLane(2.0, 0.0, 0.0, F.LaneQuality.HIGH)
        self.eps = F.EpsStatus(F.EpsState.READY, 0.0, 0.0)
        self.imu = F.Imu(0.0, 0.0)
        self.speed = 6.0
        self.speed_sent = None
        self.send = {"CAM_LANE", "IMU", "VEH_SPEED", "EPS_STATUS"}

    @property
    def t(self):
        return self.k * 10 * MS

    def feed(self, record, counter=None):
        return self.ctl.on_frame(*self.codec.encode(record, counter), self.t)

    def step(self):
        if "IMU" in self.send:
            self.feed(self.imu)
        if "VEH_SPEED" in self.send and self.k % 2 == 0:
            self.feed(F.VehicleSpeed(self.speed))
            self.speed_sent = self.speed
        if "EPS_STATUS" in self.send:
            self.feed(self.eps)
        if "CAM_LANE" in self.send:
            self.feed(self.lane)
        result = self.ctl.tick(self.t)
        self.k += 1
        return result

    def limit_now(self):
        """The record's judgement: the angle limit at the speed last sent (plant/record.py)."""
        return self.config.mpc.angle_limit_at(self.config.vehicle, self.speed_sent)
