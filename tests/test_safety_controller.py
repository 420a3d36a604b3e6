"""The controller's safety behaviour, through its public interface only: frames
in (``on_frame``), one ``tick`` per 10 ms of a fabricated clock, and what goes
out (the ``TickResult``, the encoded ``EPS_CMD`` and the decoded ``CTRL_STATUS``).

The rig (``make_rig`` in conftest.py) ticks at the nominal period, where the
rate limit is 0.0007 rad per cycle."""

import pytest

from hil.inputs.validity import REQUIRED, Reason
from hil.supervisor.controller import (
    REASON_DRIVER_OVERRIDE,
    REASON_EPS_NOT_READY,
    REASON_INTERNAL_FAULT,
    REASON_QP_FALLBACK,
    warm_up,
)
from hil.supervisor.probe import Probe
from hil.wire import frames as F

S = F.ControllerState
DU_MAX = 0.0007  # rad per nominal 10 ms cycle
U_MAX = 0.007
EPS = 1e-9  # the EPS_CMD resolution is 1e-6 rad; the limits are exact to far better


def steer_until_saturated(rig, n=40):
    cycles = rig.run(n)
    assert cycles[-1].state is S.ACTIVE
    return cycles


# -- the reason codes CTRL_STATUS publishes (README, "The controller") --------------


@pytest.mark.parametrize("index", range(4))
def test_a_missing_input_is_16_times_its_index_plus_never_received(make_rig, index):
    rig = make_rig()
    rig.send.discard(REQUIRED[index])
    cycles = rig.run(3)
    assert all(c.state is S.INIT and not c.active for c in cycles)
    assert cycles[-1].status.reason == 16 * index + Reason.NEVER_RECEIVED
    assert cycles[-1].result.reason == cycles[-1].status.reason


def test_the_first_invalid_input_in_required_order_is_the_reason(make_rig):
    rig = make_rig()
    rig.send -= {"EPS_STATUS", "IMU"}
    assert rig.run(3)[-1].status.reason == 16 * 1 + Reason.NEVER_RECEIVED  # IMU before EPS_STATUS


@pytest.mark.parametrize("index", range(4))
def test_an_input_that_stops_degrades_with_its_timeout_reason(make_rig, index):
    rig = make_rig()
    steer_until_saturated(rig, 30)
    rig.send.discard(REQUIRED[index])
    cycles = rig.run(6)
    first = next(c for c in cycles if c.state is S.DEGRADED)
    assert first.status.reason == 16 * index + Reason.TIMEOUT
    assert first.status.state is S.DEGRADED


def test_a_lost_lane_is_reason_10(make_rig):
    rig = make_rig()
    steer_until_saturated(rig, 30)
    rig.lane = rig.lane._replace(quality=F.LaneQuality.NONE)
    cycle = rig.step()
    assert cycle.state is S.DEGRADED and cycle.status.reason == 16 * 0 + Reason.LANE_LOST


def test_an_implausible_imu_is_reason_25(make_rig):
    rig = make_rig()
    steer_until_saturated(rig, 30)
    rig.imu = F.Imu(0.2, 0.0)  # 30 m/s * 0.2 rad/s = 6 m/s^2 expected, 0 measured (5.4 tolerated at 30 m/s)
    cycle = rig.step()
    assert cycle.state is S.DEGRADED and cycle.status.reason == 16 * 1 + Reason.IMPLAUSIBLE


def test_an_eps_that_is_not_ready_is_reason_60_and_ready_or_active_are_fine(make_rig):
    for state, steers in ((F.EpsState.NOT_READY, False), (F.EpsState.FAULT, False), (F.EpsState.ACTIVE, True)):
        rig = make_rig()
        rig.eps = rig.eps._replace(state=state)
        cycles = rig.run(15)
        assert (cycles[-1].state is S.ACTIVE) is steers
        assert cycles[-1].status.reason == (0 if steers else REASON_EPS_NOT_READY)


# -- the driver takes over, either way --------------------------------------------


@pytest.mark.parametrize("torque_nm", [5.0, -5.0, 3.01, -3.01])
def test_the_driver_takes_over_steering_either_way(make_rig, torque_nm):
    rig = make_rig()
    held = steer_until_saturated(rig, 30)[-1].angle
    rig.eps = F.EpsStatus(F.EpsState.ACTIVE, held, torque_nm)
    cycles = rig.run(25)
    assert cycles[0].state is S.DEGRADED and cycles[0].status.reason == REASON_DRIVER_OVERRIDE
    assert not cycles[-1].active and cycles[-1].state is S.INIT


@pytest.mark.parametrize("torque_nm", [3.0, -3.0, 2.5, -2.5])
def test_a_hand_resting_on_the_wheel_is_not_an_override(make_rig, torque_nm):
    rig = make_rig()
    steer_until_saturated(rig, 30)
    rig.eps = F.EpsStatus(F.EpsState.ACTIVE, 0.0, torque_nm)  # |torque| <= 3 Nm
    cycles = rig.run(5)
    assert all(c.state is S.ACTIVE and c.status.reason == 0 for c in cycles)


@pytest.mark.parametrize("torque_nm", [5.0, -5.0])
def test_a_driver_override_in_ready_goes_back_to_init(make_rig, torque_nm):
    rig = make_rig()
    rig.run(5)
    rig.eps = F.EpsStatus(F.EpsState.READY, 0.0, torque_nm)
    cycle = rig.step()
    assert cycle.state is S.INIT and not cycle.active and cycle.status.reason == REASON_DRIVER_OVERRIDE


# -- DEGRADED: hold, ramp out, release; both directions ---------------------------


def assert_hold_ramp_release(cycles, held, hold_cycles):
    """From the first DEGRADED cycle: ``held`` for ``hold_cycles``, then steps of
    exactly the rate limit towards zero, then the request flag goes off (INIT)."""
    first = next(i for i, c in enumerate(cycles) if c.state is S.DEGRADED)
    hold = cycles[first : first + hold_cycles]
    assert [c.angle for c in hold] == pytest.approx([held] * hold_cycles, abs=EPS)
    assert all(c.active and c.state is S.DEGRADED for c in hold)
    rest = cycles[first + hold_cycles :]
    release = next(i for i, c in enumerate(rest) if not c.active)
    ramp = [held] + [c.angle for c in rest[:release]]
    steps = [b - a for a, b in zip(ramp, ramp[1:])]
    sign = 1.0 if held > 0 else -1.0
    assert len(steps) == pytest.approx(abs(held) / DU_MAX, abs=1.0)  # no step skipped, none wasted
    assert all(-DU_MAX - EPS <= sign * s <= 0.0 for s in steps)  # towards zero, within the rate limit
    assert all(sign * s == pytest.approx(-DU_MAX, abs=EPS) for s in steps[:-1])  # at the rate limit
    assert ramp[-1] == 0.0 and all(sign * a >= 0.0 for a in ramp)  # down to zero, never beyond
    assert rest[release].angle == 0.0 and rest[release].state is S.INIT
    return first + hold_cycles + release


@pytest.mark.parametrize("side", [+1, -1])
def test_lost_camera_holds_then_ramps_out_then_releases_either_way(make_rig, side):
    rig = make_rig(timing=dict(hold_cycles=5))
    rig.lane = rig.lane._replace(lat_offset_m=0.2 * side)
    held = steer_until_saturated(rig)[-1].angle
    assert held == pytest.approx(side * U_MAX, abs=EPS)  # left for a lane to the left, right for one to the right
    rig.send.discard("CAM_LANE")
    cycles = rig.run(30)
    released = assert_hold_ramp_release(cycles, held, 5)
    assert all(c.state is S.INIT and not c.active for c in cycles[released:])


@pytest.mark.parametrize("hold_cycles", [0, 3])
def test_the_hold_lasts_hold_cycles(make_rig, hold_cycles):
    rig = make_rig(timing=dict(hold_cycles=hold_cycles))
    held = steer_until_saturated(rig)[-1].angle
    rig.send.discard("CAM_LANE")
    assert_hold_ramp_release(rig.run(25), held, hold_cycles)


def test_a_command_already_near_zero_is_released_after_the_hold(make_rig):
    rig = make_rig(timing=dict(hold_cycles=2))
    rig.lane = rig.lane._replace(lat_offset_m=0.0)
    cycles = rig.run(20)
    assert cycles[-1].state is S.ACTIVE and abs(cycles[-1].angle) < 1e-12
    rig.send.discard("CAM_LANE")
    cycles = rig.run(8)
    first = next(i for i, c in enumerate(cycles) if c.state is S.DEGRADED)
    assert [c.active for c in cycles[first : first + 3]] == [True, True, False]


# -- back from DEGRADED only through INIT and a full READY warm-up ------------------


def test_inputs_back_while_degraded_finish_the_ramp_then_init_ready_active(make_rig):
    rig = make_rig(timing=dict(hold_cycles=5, ready_cycles=10))
    held = steer_until_saturated(rig)[-1].angle
    rig.send.discard("CAM_LANE")
    cycles = rig.run_until(S.DEGRADED)
    rig.send.add("CAM_LANE")  # the camera is back during the hold
    cycles = cycles[-1:] + rig.run(60)
    released = assert_hold_ramp_release(cycles, held, 5)
    after = cycles[released:]
    states = [c.state for c in after]
    assert states[0] is S.INIT
    first_active = states.index(S.ACTIVE)
    assert states[1:first_active] == [S.READY] * 10  # the full warm-up, not a cycle less
    assert all(not c.active for c in after[:first_active])
    assert all(c.state is S.ACTIVE and c.active for c in after[first_active:])


def test_a_second_degraded_episode_gets_its_full_hold(make_rig):
    rig = make_rig(timing=dict(hold_cycles=5, ready_cycles=3))
    held = steer_until_saturated(rig)[-1].angle
    rig.send.discard("CAM_LANE")
    assert_hold_ramp_release(rig.run(25), held, 5)
    rig.send.add("CAM_LANE")
    held = steer_until_saturated(rig)[-1].angle
    rig.send.discard("CAM_LANE")
    assert_hold_ramp_release(rig.run(25), held, 5)


def test_invalid_inputs_in_ready_go_back_to_init_and_restart_the_warm_up(make_rig):
    rig = make_rig(timing=dict(ready_cycles=10))
    rig.run(6)  # READY for a few cycles
    rig.lane = rig.lane._replace(quality=F.LaneQuality.NONE)
    cycle = rig.step()
    assert cycle.state is S.INIT and cycle.status.reason == Reason.LANE_LOST
    rig.lane = rig.lane._replace(quality=F.LaneQuality.HIGH)
    states = [c.state for c in rig.run(20)]
    # The lane is valid again after recover_frames = 3 good frames, then 10 READY cycles.
    first_active = states.index(S.ACTIVE)
    assert states[first_active - 10 : first_active] == [S.READY] * 10
    assert S.READY not in states[: first_active - 10]


# -- a failed solve: the shifted plan, counted ---------------------------------------


def first_harder_cycle(cycles):
    """The first ACTIVE cycle, still steering at the rate limit, whose QP needed
    more iterations than every cycle before it; and that many of the others."""
    most = 0
    for i, c in enumerate(cycles):
        moving = i > 0 and abs(c.angle - cycles[i - 1].angle) > DU_MAX / 2
        if c.state is S.ACTIVE and moving and c.status.qp_iterations > most and most > 0:
            return i, most
        most = max(most, c.status.qp_iterations)
    raise AssertionError("no harder QP while steering; the calibration needs another manoeuvre")


def test_a_failed_solve_sends_the_next_step_of_the_last_plan(make_rig):
    # Calibrate: with the usual solver settings, find a cycle whose QP needs more
    # iterations than any before; then allow only as many as those before needed
    # (PIQP stops with MAX_ITER when it reaches max_iter, so a solve that takes
    # n iterations needs max_iter = n + 1). The same inputs give the same cycles
    # up to there, and that cycle's QP fails.
    cycles = make_rig().run(40)
    k, most = first_harder_cycle(cycles)
    rig = make_rig(solver=dict(max_iter=most + 1))
    limited = rig.run(k)
    assert [c.angle for c in limited] == [c.angle for c in cycles[:k]]
    fallback, _ = rig.ctl.fallback(rig.t)()  # what the deadline guard would send now
    failed = rig.run(3)
    last = limited[-1].angle
    assert not failed[0].result.solved and failed[0].state is S.ACTIVE and failed[0].active
    assert failed[0].status.reason == REASON_QP_FALLBACK and failed[0].result.reason == REASON_QP_FALLBACK
    # Not a hold, not u(k-1): the plan's next step, towards the lane, within the rate limit.
    assert failed[0].angle == pytest.approx(fallback.angle_rad, abs=EPS)
    assert DU_MAX / 2 < failed[0].angle - last <= DU_MAX + EPS
    # A second failure reads the plan one step further on.
    if not failed[1].result.solved:
        assert DU_MAX / 2 < failed[1].angle - failed[0].angle <= DU_MAX + EPS


def test_a_solver_that_never_solves_never_becomes_active(make_rig):
    # One iteration is never enough for these QPs: no plan ever exists. (It used
    # to go ACTIVE anyway and hold a centred wheel until the absent plan "ran out".)
    rig = make_rig(solver=dict(max_iter=1), timing=dict(ready_cycles=3))
    cycles = rig.run(40)
    assert not any(c.result.solved for c in cycles)
    assert all(not c.active and abs(c.angle) < 1e-12 for c in cycles)
    assert all(c.state in (S.INIT, S.READY) for c in cycles)
    ready = [c for c in cycles if c.state is S.READY]
    assert ready and all(c.status.reason == REASON_QP_FALLBACK for c in ready)  # ready, but without a plan


# -- the deadline guard's fallback --------------------------------------------------


def test_fallback_while_steering_is_the_next_plan_step_with_the_cycles_counter(make_rig):
    rig = make_rig()
    cycles = rig.run(13)
    assert cycles[-1].state is S.ACTIVE and cycles[-1].angle > 0
    make = rig.ctl.fallback(rig.t)
    command, frame = make()
    decoded = rig.codec.decode(*frame)
    assert (
        decoded.ok and decoded.record.active and decoded.record.angle_rad == pytest.approx(command.angle_rad, abs=5e-7)
    )
    assert command.active
    assert command.angle_rad == pytest.approx(cycles[-1].angle + DU_MAX, abs=EPS)  # still ramping left
    own = rig.step()  # the cycle's own EPS_CMD carries the same counter: one of the two goes out
    assert rig.codec.decode(*own.result.frame).counter == decoded.counter
    assert make() == (command, frame)  # made of values fixed when fallback() was called


@pytest.mark.parametrize("state", [S.INIT, S.READY])
def test_fallback_when_not_steering_repeats_the_inactive_command(make_rig, state):
    rig = make_rig()
    rig.eps = rig.eps._replace(steer_angle_rad=0.0021)
    if state is S.INIT:
        rig.send.discard("CAM_LANE")
    cycles = rig.run(5)
    assert cycles[-1].state is state
    command, frame = rig.ctl.fallback(rig.t)()
    assert command == F.SteerCommand(0.0021, False) == cycles[-1].result.command
    assert rig.codec.decode(*frame).record == F.SteerCommand(pytest.approx(0.0021, abs=5e-7), False)


def test_fallback_while_degraded_holds_the_last_request(make_rig):
    rig = make_rig(timing=dict(hold_cycles=5))
    steer_until_saturated(rig, 13)
    rig.send.discard("CAM_LANE")
    cycles = rig.run_until(S.DEGRADED)
    held = cycles[-2].angle  # the last ACTIVE command
    assert 0 < held < U_MAX - DU_MAX  # the plan would still steer further left
    command, _ = rig.ctl.fallback(rig.t)()
    assert command == F.SteerCommand(cycles[-1].angle, True)
    assert command.angle_rad == pytest.approx(held, abs=EPS)


def test_fallback_after_a_limit_is_still_inside_the_limits(make_rig):
    rig = make_rig()
    steer_until_saturated(rig)
    command, _ = rig.ctl.fallback(rig.t)()
    assert command.active and command.angle_rad == pytest.approx(U_MAX, abs=EPS)


def test_the_next_cycle_starts_from_what_the_guard_sent(make_rig):
    rig = make_rig()
    before = rig.run(15)[-1]
    assert before.state is S.ACTIVE
    command, _ = rig.ctl.fallback(rig.t)()
    assert command.angle_rad == pytest.approx(before.angle + DU_MAX, abs=EPS)
    rig.lane = rig.lane._replace(lat_offset_m=-0.3)  # for one cycle the lane is to the right
    own = rig.step()  # late: the guard's command went out instead of this one
    rig.ctl.fallback_sent(command)
    assert own.angle == pytest.approx(before.angle - DU_MAX, abs=EPS)
    rig.lane = rig.lane._replace(lat_offset_m=0.2)  # and back to the left
    after = rig.step()
    # The MPC starts from what was sent, and the rate limit counts from it:
    # one step on from the guard's command, not from the cycle's own.
    assert after.angle == pytest.approx(command.angle_rad + DU_MAX, abs=EPS)


def test_the_fallback_reads_the_plan_one_step_on_like_a_failed_solve(make_rig):
    # A gentle lane change (no step at the rate limit), and a QP that fails in
    # the middle of it (max_iter calibrated as above): the deadline guard's
    # fallback and the failed cycle both take the plan's next step.
    def script(rig, n):
        rig.lane = rig.lane._replace(lat_offset_m=0.0)
        cycles = rig.run(15)
        for k in range(n):
            if k % 10 == 0:
                rig.feed(F.LatRequest(0.5, 5.0))
            cycles.append(rig.step())
        return cycles

    cycles = script(make_rig(), 40)
    iterations = [c.status.qp_iterations for c in cycles]
    k = next(i for i in range(16, len(cycles)) if iterations[i] > max(iterations[:i]))  # during the manoeuvre
    most = max(iterations[:k])
    rig = make_rig(solver=dict(max_iter=most + 1))
    limited = script(rig, k - 15)
    assert [c.angle for c in limited] == [c.angle for c in cycles[:k]]
    fallback, _ = rig.ctl.fallback(rig.t)()
    if (k - 15) % 10 == 0:
        rig.feed(F.LatRequest(0.5, 5.0))
    failed = rig.step()
    assert not failed.result.solved and failed.state is S.ACTIVE
    step = failed.angle - limited[-1].angle
    assert 0 < step < DU_MAX / 2  # the plan's next step: neither a hold nor a jump
    assert fallback.angle_rad == pytest.approx(failed.angle, abs=EPS)


# -- what else a cycle reports ----------------------------------------------------------


def test_no_solve_and_a_centred_inactive_command_without_inputs(make_rig):
    rig = make_rig()
    rig.send = set()
    cycles = rig.run(3)
    assert all(not c.result.solved and c.result.command == F.SteerCommand(0.0, False) for c in cycles)
    assert all(c.status.solve_time_us == 0 and c.status.qp_iterations == 0 for c in cycles)


def test_ready_solves_without_requesting_and_reports_the_solve(make_rig):
    rig = make_rig()
    rig.eps = rig.eps._replace(steer_angle_rad=-0.0013)
    cycles = rig.run(5)
    assert all(c.state is S.READY and c.result.solved for c in cycles[1:])
    assert all(c.result.command == F.SteerCommand(-0.0013, False) for c in cycles)  # the wheel's own angle
    last = cycles[-1].status
    assert last.qp_iterations > 0 and last.solve_time_us == int(round(rig.ctl.stats.solve_time_s * 1e6)) > 0
    assert rig.ctl.stats.ticks == 5


def test_status_counts_every_missed_deadline(make_rig):
    rig = make_rig()
    rig.run(3)
    for missed, total in ((True, 1), (False, 1), (True, 2)):
        frame = rig.ctl.status(cycle_time_us=9000, deadline_missed=missed)
        status = rig.codec.decode(*frame).record
        assert status.deadline_misses == total and status.cycle_time_us == 9000


def test_a_failed_solve_is_counted(make_rig):
    rig = make_rig(solver=dict(max_iter=1))
    cycles = rig.run(6)
    attempted = sum(1 for c in cycles if c.state in (S.READY, S.ACTIVE))
    assert attempted > 0 and rig.ctl.stats.fallbacks == attempted


def test_the_stages_are_marked_in_order_each_cycle(make_rig):
    rig = make_rig()
    marks = []

    class Marks(Probe):
        def stage(self, name):
            marks.append(name)

    rig.ctl = type(rig.ctl)(rig.config, rig.ctl.matrix, probe=Marks())
    rig.send.discard("CAM_LANE")
    rig.step()
    assert marks == ["validity"]  # no camera yet: nothing to estimate
    rig.send.add("CAM_LANE")
    marks.clear()
    rig.step()
    assert marks == ["validity", "estimator", "reference", "mpc"]


def test_an_internal_error_is_fault_for_good(make_rig, caplog):
    rig = make_rig()
    rig.eps = rig.eps._replace(steer_angle_rad=0.002)
    failing = {"on": False}

    class Broken(Probe):
        def stage(self, name):
            if failing["on"] and name == "mpc":
                raise RuntimeError("stopwatch broke")

    rig.ctl = type(rig.ctl)(rig.config, rig.ctl.matrix, probe=Broken())
    assert rig.run(15)[-1].state is S.ACTIVE
    failing["on"] = True
    with caplog.at_level("ERROR", logger="hil.supervisor.controller"):
        cycles = rig.run(2)
    failing["on"] = False
    cycles += rig.run(3)
    for c in cycles:
        assert c.state is S.FAULT and c.status.state is S.FAULT and c.status.reason == REASON_INTERNAL_FAULT
        assert c.result.command == F.SteerCommand(0.0, False) and not c.result.solved
    assert len([r for r in caplog.records if "internal error" in r.getMessage()]) == 1


def test_release_is_inactive_and_so_is_the_fallback_after_it(make_rig):
    rig = make_rig()
    rig.run(20)
    assert rig.codec.decode(*rig.ctl.release()).record == F.SteerCommand(0.0, False)
    command, _ = rig.ctl.fallback(rig.t)()
    assert command == F.SteerCommand(0.0, False)


def test_on_frame_ticks_only_on_a_camera_frame(make_rig):
    rig = make_rig()
    assert rig.ctl.on_frame(*rig.codec.encode(F.Imu(0.0, 0.0)), 0) is False
    assert rig.ctl.on_frame(0x7FF, bytes(8), 0) is False
    assert rig.ctl.on_frame(*rig.codec.encode(rig.lane), 0) is True


def test_a_sim_step_is_read_only_when_valid(make_rig):
    rig = make_rig()
    _, data = rig.codec.encode(F.SimStep(1234))
    assert rig.ctl.on_sim_step(bytes([data[0] ^ 0xFF]) + data[1:]) is None
    assert rig.ctl.on_sim_step(data) == 1234


@pytest.mark.parametrize("side", [+1, -1])
def test_a_lane_change_request_steers_towards_its_side(make_rig, side):
    rig = make_rig()
    rig.lane = rig.lane._replace(lat_offset_m=0.0)
    assert all(abs(c.angle) < 1e-9 for c in rig.run(15))  # centred: no steering
    cycles = []
    for k in range(60):
        if k % 10 == 0:  # LAT_REQUEST is a 100 ms message; one good frame makes it valid
            rig.feed(F.LatRequest(0.5 * side, 5.0))
        cycles.append(rig.step())
    assert all(c.state is S.ACTIVE for c in cycles)
    assert side * cycles[-1].angle > 0.001
    assert all(side * c.angle >= -1e-9 for c in cycles[:30])  # towards the target from the start
    # The MPC previews the manoeuvre from the cycle it starts in: it steers at
    # once, and gently (a quintic starts slowly), not at the rate limit.
    assert 1e-7 < side * cycles[0].angle < DU_MAX / 2


def test_a_fresh_controller_reports_init_and_would_send_a_centred_inactive_command(make_rig):
    rig = make_rig()
    status = rig.codec.decode(*rig.ctl.status(cycle_time_us=0, deadline_missed=False)).record
    assert status == F.ControllerStatus(S.INIT, 0, 0, 0, 0, 0)
    command, frame = rig.ctl.fallback(rig.t)()
    assert command == F.SteerCommand(0.0, False) and rig.codec.decode(*frame).record == command
    solved = []

    class Solved(Probe):
        def solved(self, mpc):
            solved.append(mpc)

    rig.ctl = type(rig.ctl)(rig.config, rig.ctl.matrix, probe=Solved())
    rig.run(2)
    assert solved and solved[-1] is rig.ctl.schedule.at(30.0).mpc  # the benchmark sees the solver


def test_each_state_change_is_logged_once(make_rig, caplog):
    rig = make_rig(timing=dict(ready_cycles=3))
    with caplog.at_level("INFO", logger="hil.supervisor"):
        rig.run(10)
    changes = [r.getMessage() for r in caplog.records if r.getMessage().startswith("state ")]
    assert changes == ["state INIT -> READY (reason 0)", "state READY -> ACTIVE (reason 0)"]


def test_an_estimate_the_camera_contradicts_blames_the_camera(make_rig):
    rig = make_rig(gate=None)  # the estimator's own innovation gate, as configured by default
    rig.lane = rig.lane._replace(lat_offset_m=0.0)
    assert rig.run(15)[-1].state is S.ACTIVE
    rig.lane = rig.lane._replace(lat_offset_m=0.3)  # a jump of 0.3 m in 10 ms
    cycles = rig.run(5)
    # Three measurements out of the gate in a row (gate_frames): no steering on
    # the third one already, in the very cycle it is found.
    assert [c.state for c in cycles[:3]] == [S.ACTIVE, S.ACTIVE, S.DEGRADED]
    first = cycles[2]
    assert first.status.reason == 16 * 0 + Reason.IMPLAUSIBLE
    assert first.angle == pytest.approx(cycles[1].angle, abs=EPS)  # the hold, not the MPC's answer
    # The blame is on the input itself: its receive monitor holds it invalid.
    assert rig.ctl.inputs.verdict(rig.t).first == ("CAM_LANE", Reason.IMPLAUSIBLE)


def test_an_estimate_the_imu_contradicts_blames_the_imu(make_rig):
    rig = make_rig(gate=None)
    rig.lane = rig.lane._replace(lat_offset_m=0.0)
    assert rig.run(15)[-1].state is S.ACTIVE
    rig.imu = F.Imu(0.08, 2.4)  # a yaw rate the camera and the model do not show (a_y agrees): twice the gate
    first = rig.run_until(S.DEGRADED, limit=5)[-1]
    assert first.status.reason == 16 * 1 + Reason.IMPLAUSIBLE
    assert ("IMU", Reason.IMPLAUSIBLE) in rig.ctl.inputs.verdict(rig.t).reasons


def test_warm_up_changes_no_command(make_rig):
    plain, warmed = make_rig(), make_rig()
    warm_up(warmed.ctl)
    assert [c.angle for c in warmed.run(20)] == [c.angle for c in plain.run(20)]


def test_a_cycle_without_a_new_camera_frame_does_not_reuse_the_old_one(make_rig):
    rig = make_rig(gate=None)
    rig.lane = rig.lane._replace(lat_offset_m=0.0)
    assert rig.run(15)[-1].state is S.ACTIVE
    rig.lane = rig.lane._replace(lat_offset_m=0.3)  # out of the gate: refused, one
    cycles = [rig.step()]
    rig.send.discard("CAM_LANE")  # one camera frame late (not yet timed out): nothing to refuse
    cycles.append(rig.step())
    rig.send.add("CAM_LANE")
    cycles += rig.run(3)  # refused, two; refused, three: implausible
    assert [c.state for c in cycles[:4]] == [S.ACTIVE, S.ACTIVE, S.ACTIVE, S.DEGRADED]
    assert cycles[3].status.reason == 16 * 0 + Reason.IMPLAUSIBLE


def test_a_repeated_lane_change_request_is_one_manoeuvre(make_rig, caplog):
    rig = make_rig()
    rig.run(12)
    with caplog.at_level("INFO", logger="hil.supervisor"):
        for target in (0.5, 0.5, 0.5, -0.5):
            rig.feed(F.LatRequest(target, 5.0))
            rig.run(10)
    started = [r.getMessage() for r in caplog.records if r.getMessage().startswith("new lateral target")]
    assert started == ["new lateral target 0.500 m over 5.00 s", "new lateral target -0.500 m over 5.00 s"]
