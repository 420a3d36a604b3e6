import threading
from collections import deque

import can

from hil.config.settings import ControllerConfig
from hil.runtime.service import Service
from hil.supervisor.controller import Controller
from hil.wire import frames as F
from hil.wire.codec import Codec

MS = 1_000_000


class FakeClock:
    def __init__(self):
        self.t = 0

    def __call__(self):
        return self.t


class FakeBus:
    """Frames scheduled at fake times; recv() advances the fake clock instead of waiting."""

    def __init__(self, clock, schedule):
        self.clock = clock
        self.schedule = deque(sorted(schedule, key=lambda m: m[0]))  # (t_ns, can.Message)
        self.sent = []

    def recv(self, timeout):
        deadline = self.clock.t + int(timeout * 1e9)
        if self.schedule and self.schedule[0][0] <= deadline:
            t, msg = self.schedule.popleft()
            self.clock.t = max(self.clock.t, t)
            return msg
        self.clock.t = deadline
        return None

    def send(self, msg, timeout=None):
        self.sent.append((self.clock.t, msg))


def frames_until(codec, t_end_ms, camera_until_ms):
    out = []
    for k in range(0, t_end_ms // 10):
        t = k * 10 * MS
        records = [F.Imu(0.0, 0.0), F.EpsStatus(F.EpsState.READY, 0.0, 0.0)]
        if k % 2 == 0:
            records.append(F.VehicleSpeed(30.0))
        if k * 10 < camera_until_ms:
            records.append(F.CameraLane(0.1, 0.0, 0.0, F.LaneQuality.HIGH))
        for r in records:
            fid, data = codec.encode(r)
            out.append((t, can.Message(arbitration_id=fid, data=data, is_extended_id=False)))
    return out


def test_a_late_camera_still_gets_a_command_in_time_and_the_end_is_inactive():
    clock = FakeClock()
    controller = Controller(ControllerConfig())
    codec = Codec(controller.matrix)
    bus = FakeBus(clock, frames_until(codec, t_end_ms=600, camera_until_ms=300))
    stop = threading.Event()
    service = Service(controller, bus, clock_ns=clock)

    def stop_at_600ms():  # run() polls; stop once the schedule is used up
        return clock.t >= 600 * MS

    original_recv = bus.recv

    def recv(timeout):
        msg = original_recv(timeout)
        if stop_at_600ms():
            stop.set()
        return msg

    bus.recv = recv
    stats = service.run(stop)
    cmd_id = controller.matrix["EPS_CMD"].frame_id
    commands = [
        (t, codec.decode(m.arbitration_id, bytes(m.data)).record) for t, m in bus.sent if m.arbitration_id == cmd_id
    ]
    times = [t for t, _ in commands]
    # Camera ticks every 10 ms until 300 ms, then the 12 ms timer: never a gap longer than that.
    assert max(b - a for a, b in zip(times, times[1:])) <= 12 * MS
    assert stats.timer_ticks >= 20
    assert any(c.active for _, c in commands)
    assert commands[-1][1] == F.SteerCommand(0.0, False)  # the final inactive command
    status_id = controller.matrix["CTRL_STATUS"].frame_id
    assert sum(m.arbitration_id == status_id for _, m in bus.sent) == stats.cycles


def test_send_errors_are_counted_not_raised():
    clock = FakeClock()
    controller = Controller(ControllerConfig())
    bus = FakeBus(clock, [])

    def broken_send(msg, timeout=None):
        raise can.CanOperationError("bus off")

    bus.send = broken_send
    stats = Service(controller, bus, clock_ns=clock).run(threading.Event(), max_cycles=3)
    assert stats.cycles == 3 and stats.send_errors == 3 * 2 + 1
