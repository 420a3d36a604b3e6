import math

import numpy as np
import pytest
from rig import Rig

from hil.supervisor.controller import REASON_DRIVER_OVERRIDE, REASON_EPS_NOT_READY
from hil.wire import frames as F

S = F.ControllerState


def test_init_until_inputs_valid_then_ready_then_active():
    rig = Rig(ready_cycles=10)
    rig.send = set()
    first = rig.run(3)
    assert all(r.state is S.INIT and not r.command.active for r in first)
    rig.send = {"CAM_LANE", "IMU", "VEH_SPEED", "EPS_STATUS"}
    results = rig.run(16)
    states = [r.state for r in results]
    assert states[0] is S.INIT  # VEH_SPEED (20 ms) has not come yet
    results, states = results[1:], states[1:]
    assert states[:10] == [S.READY] * 10  # warm-up cycles: solving, not requesting
    assert all(not r.command.active for r in results[:10])
    assert states[10:] == [S.ACTIVE] * 5
    assert all(r.command.active for r in results[10:])
    assert all(r.solved for r in results)


def test_active_request_steers_toward_the_lane_within_the_limits():
    rig = Rig()
    results = rig.run(40)
    active = [r.command.angle_rad for r in results if r.command.active]
    assert active and active[-1] > 0  # e_yL = +0.2 m: the lane centre is to the left, so steer left
    steps = np.diff([0.0] + active)
    assert np.abs(steps).max() <= 0.0007 + 1e-12
    assert np.abs(active).max() <= 0.007 + 1e-12


def test_losing_the_camera_holds_then_ramps_out_then_releases():
    rig = Rig(hold_cycles=5)
    rig.run(40)
    held = rig.ctl.last_command.angle_rad
    assert abs(held) > 0.001
    rig.send.discard("CAM_LANE")
    results = rig.run(40)
    # The camera times out 2.5 periods after its last frame, i.e. on the third cycle.
    degraded = [i for i, r in enumerate(results) if r.state is S.DEGRADED]
    first = degraded[0]
    assert first <= 3
    assert results[first].reason == 2  # CAM_LANE (index 0) timed out: 16 * 0 + TIMEOUT
    hold = [r.command.angle_rad for r in results[first : first + 5]]
    assert hold == pytest.approx([held] * 5) and all(r.command.active for r in results[first : first + 5])
    ramp = [r.command for r in results[first + 5 :]]
    angles = [c.angle_rad for c in ramp]
    assert np.all(np.abs(np.diff([held] + angles)) <= 0.0007 + 1e-12)
    released = [i for i, c in enumerate(ramp) if not c.active]
    assert released, "the request flag must go off after the ramp"
    assert angles[released[0]] == 0.0 and all(a == 0.0 for a in angles[released[0] - 1 : released[0] + 1])
    assert results[-1].state is S.INIT


def test_return_to_active_only_through_ready():
    rig = Rig(ready_cycles=10)
    rig.run(40)
    rig.send.discard("CAM_LANE")
    rig.run(30)
    rig.send.add("CAM_LANE")
    results = rig.run(20)
    states = [r.state for r in results]
    first_active = states.index(S.ACTIVE)
    assert set(states[:first_active]) <= {S.INIT, S.READY} and states[first_active - 1] is S.READY
    # The camera recovers only after recover_frames good frames, then 10 READY cycles.
    assert states[first_active - 10 : first_active] == [S.READY] * 10


def test_eps_not_ready_blocks_steering():
    rig = Rig()
    rig.eps = F.EpsStatus(F.EpsState.NOT_READY, 0.0, 0.0)
    results = rig.run(30)
    assert all(r.state is S.INIT and not r.command.active for r in results)
    assert results[-1].reason == REASON_EPS_NOT_READY


def test_driver_override_hands_back():
    rig = Rig()
    rig.run(30)
    rig.eps = F.EpsStatus(F.EpsState.ACTIVE, 0.001, 5.0)
    results = rig.run(30)
    assert results[0].state is S.DEGRADED and results[0].reason == REASON_DRIVER_OVERRIDE
    assert not results[-1].command.active


def test_an_internal_error_is_fault_with_no_request(monkeypatch):
    rig = Rig()
    rig.run(30)

    def boom(*_args, **_kw):
        raise RuntimeError("numerics exploded")

    monkeypatch.setattr(rig.ctl.estimator, "update", boom)
    results = rig.run(5)
    assert all(r.state is S.FAULT and not r.command.active and r.command.angle_rad == 0.0 for r in results)
    assert results[0].reason == 63


def test_a_nan_from_the_solver_never_leaves(monkeypatch):
    rig = Rig()
    rig.run(30)
    point = rig.ctl.schedule.at(30.0)
    real = point.mpc.solve

    def nan_solve(*args, **kwargs):
        sol = real(*args, **kwargs)
        return sol._replace(u0=math.nan)

    monkeypatch.setattr(point.mpc, "solve", nan_solve)
    results = rig.run(10)
    assert all(math.isfinite(r.command.angle_rad) for r in results)


def test_status_frame_reports_the_cycle():
    rig = Rig()
    rig.run(20)
    frame = rig.ctl.status(cycle_time_us=123, deadline_missed=True)
    status = rig.codec.decode(*frame).record
    assert status.state is S.ACTIVE and status.cycle_time_us == 123 and status.deadline_misses == 1
    assert status.qp_iterations > 0


def test_release_is_an_inactive_command():
    rig = Rig()
    rig.run(20)
    cmd = rig.codec.decode(*rig.ctl.release()).record
    assert cmd == F.SteerCommand(0.0, False)


def test_garbage_on_the_bus_changes_nothing(rng):
    rig = Rig()
    rig.run(20)
    before = rig.ctl.last_command
    for _ in range(2000):
        rig.ctl.on_frame(int(rng.integers(0, 0x800)), rng.bytes(int(rng.integers(0, 9))), rig.t)
    assert rig.ctl.state is S.ACTIVE and rig.ctl.last_command == before


def test_a_solver_that_keeps_failing_degrades_once_the_plan_runs_out(monkeypatch):
    from hil.control.qp import QpStatus

    rig = Rig()
    rig.run(30)
    point = rig.ctl.schedule.at(30.0)
    real = point.mpc.solve
    monkeypatch.setattr(point.mpc, "solve", lambda *a, **k: real(*a, **k)._replace(status=QpStatus.NUMERICS))
    results = rig.run(40)
    assert results[0].state is S.ACTIVE and results[0].reason == 62  # the shifted plan, counted
    degraded = [i for i, r in enumerate(results) if r.state is S.DEGRADED]
    assert degraded and degraded[0] == 20  # the plan (20 fine steps) used up, then DEGRADED
    assert rig.ctl.stats.fallbacks >= 21
