"""Online estimation (hil/control/adaptation.py): with the truth hidden it
finds the plant's latencies and the controller compensates them; fed biased,
forged, wild or still inputs no estimate leaves its bounds and nothing moves
without excitation; it can be switched off; what it learnt is on the bus
(CTRL_ADAPT), in the log and kept across restarts."""

import json
import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.cli.main import main
from hil.config.settings import ControllerConfig
from hil.control.adaptation import (
    OFFSET_BOUND_RAD,
    UNDERSTEER_STEP,
    Adaptation,
    AdaptationConfig,
    Sample,
)
from hil.control.delay_fit import DelayFit, YawModel
from hil.control.vehicle import SEDAN
from hil.runtime.adaptation_store import Saver, load
from hil.tools.logfile import messages
from hil.tools.pairing import run_pair
from hil.wire.codec import Codec
from hil.wire.matrix import CanMatrix
from plant.scenario import BUILTIN

DT = 0.01


def fresh(enabled=True, camera=7, actuator=7) -> Adaptation:
    return Adaptation(AdaptationConfig(enabled=enabled), SEDAN, DT, camera, actuator)


def feed(a: Adaptation, periods: int, make) -> None:
    """``make(k) -> (Sample, command)`` for each period."""
    for k in range(periods):
        sample, command = make(k)
        a.observe(sample)
        a.commanded(command, sample.speed_mps)


def test_the_sums_in_batches_equal_the_sums_one_by_one():
    rng = np.random.default_rng(2)
    xs, ys, use = rng.standard_normal((500, 3)), rng.standard_normal(500), rng.random(500) > 0.2
    one, batch = DelayFit(10, 0.99, 3), DelayFit(10, 0.99, 3)
    for k in range(500):
        one.push_regressor(xs[k])
        if k >= 10 and use[k]:
            one.add(ys[k])
    ends = np.arange(1, 501)
    for start in range(0, 500, 37):
        sl = slice(start, start + 37)
        batch.add_batch(xs, ends[sl], ys[sl], use[sl] & (np.arange(500)[sl] >= 10))
    for name in ("w", "sx", "sxx", "sxy", "sy", "syy"):
        np.testing.assert_allclose(getattr(batch, name), getattr(one, name), rtol=1e-12, atol=1e-12)
    assert batch.estimate() == pytest.approx(one.estimate())


@pytest.fixture(scope="module")
def hidden_run(tmp_path_factory):
    """The identification drive (camera 100 ms, EPS 50 ms dead time and 30 ms
    lag, a loaded car with stiffer tyres) steered by the defaults, which are
    told none of it (they compensate 70 and 70 ms)."""
    from plant.vehicles import VehicleScale

    scenario = replace(BUILTIN["identification"], vehicle_scale=VehicleScale(1.2, 1.2, 1.1, 0.9))
    log = tmp_path_factory.mktemp("adapt") / "drive.log"
    summary, emulator, service = run_pair(scenario, "adapt-hidden", log_path=log, config=ControllerConfig())
    return scenario, summary, service.controller, log


def adapt_frames(log):
    codec = Codec(CanMatrix())
    frame_id = CanMatrix()["CTRL_ADAPT"].frame_id
    t0, out = None, []
    for msg in messages(log, "log"):
        t0 = msg.timestamp if t0 is None else t0
        if msg.arbitration_id == frame_id:
            d = codec.decode(msg.arbitration_id, msg.data)
            assert d.ok, d
            out.append((msg.timestamp - t0, d.record))
    return out


def test_with_the_truth_hidden_the_latencies_are_found_within_30_s_and_compensated(hidden_run):
    scenario, summary, controller, log = hidden_run
    truth = (scenario.camera.latency_steps, scenario.eps.dead_time_steps + round(scenario.eps.tau_s / DT))
    est = controller.adaptation.estimates
    assert est.camera_confident and est.actuator_confident and est.yaw_confident
    assert controller.estimator.latencies == (est.camera_steps, est.actuator_steps)
    assert abs(est.camera_steps - truth[0]) <= 2 and abs(est.actuator_steps - truth[1]) <= 2  # within 20 ms
    frames = adapt_frames(log)
    assert len(frames) >= 590  # every 100 ms of the minute, in the log as on the bus
    within = [t for t, r in frames if abs(r.camera_latency_steps - truth[0]) <= 2
              and abs(r.actuator_latency_steps - truth[1]) <= 2]  # fmt: skip
    assert within and within[0] <= 30.0
    # Once within 20 ms, it stays there.
    first = next(i for i, (t, _) in enumerate(frames) if t == within[0])
    assert all(abs(r.camera_latency_steps - truth[0]) <= 2 for _, r in frames[first:])
    assert frames[-1][1].enabled and frames[0][1].camera_latency_steps == 7  # it starts from the configuration
    # The campaign figure learnt_at_s: when the latencies compensated last changed (CTRL_ADAPT every 100 ms).
    steps = [(r.camera_latency_steps, r.actuator_latency_steps) for _, r in frames]
    last = max(i for i in range(1, len(steps)) if steps[i] != steps[i - 1])
    assert frames[last - 1][0] - 0.02 <= controller.learnt_at_ns * 1e-9 <= frames[last][0] + 0.02


def test_with_the_truth_hidden_the_yaw_gain_is_found_within_10_percent(hidden_run):
    from hil.control.delay_fit import YawModel

    scenario, _, controller, _ = hidden_run
    v = scenario.speed[0][1]
    truth = YawModel(scenario.vehicle_scale.apply(SEDAN), DT).steady_gain(v) / YawModel(SEDAN, DT).steady_gain(v)
    assert controller.adaptation.yaw_gain == pytest.approx(truth, rel=0.10)


def test_compensating_what_it_found_brings_the_error_near_the_told_the_truth_run(hidden_run):
    """The reference runs told the truth: the online run's error within 20 %
    of it, RMS and largest. (Against the defaults compensated all along it is
    a near tie on this drive: the IMU's bias, taken in part for a steering
    offset, is compensated too; tests/test_robustness.py weighs that over the
    set.)"""
    from hil.tools.pairing import controller_config_for

    scenario, online, _, _ = hidden_run
    told, _, _ = run_pair(scenario, "adapt-told", keep_series=False, config=controller_config_for(scenario))
    off = replace(ControllerConfig(), adaptation=AdaptationConfig(enabled=False))
    fixed, _, _ = run_pair(scenario, "adapt-off", keep_series=False, config=off)
    assert online["rms_eyL_error_m"] <= 1.2 * told["rms_eyL_error_m"] + 0.01
    assert online["max_eyL_error_m"] <= 1.2 * told["max_eyL_error_m"]
    assert online["max_eyL_error_m"] <= 1.1 * fixed["max_eyL_error_m"]


def test_a_steering_offset_found_online_is_compensated_and_the_car_kept_in_lane():
    """The identification drive with the wheels 0.5 deg off (the set's
    largest) and the IMU biased: the controller told the plant's latencies
    and vehicle but not the offset (adaptation off) drifts 0.9 m off;
    online, the offset is found, compensated (within the output's window, at
    its rate) and the car stays within 0.3 m."""
    from hil.supervisor.controller import OFFSET_RATE_RPS
    from hil.supervisor.output import MAX_CENTRE_RAD
    from hil.tools.pairing import controller_config_for

    offset = 0.0087
    scenario = BUILTIN["identification"]
    scenario = replace(scenario, eps=replace(scenario.eps, angle_offset_rad=offset))
    online, _, service = run_pair(scenario, "offset-online", keep_series=False, config=ControllerConfig())
    truth = controller_config_for(scenario)
    unknown = replace(truth, estimator=replace(truth.estimator, steer_offset_rad=0.0))
    told, _, _ = run_pair(scenario, "offset-told", keep_series=False, config=unknown)
    truth_run, _, _ = run_pair(scenario, "offset-truth", keep_series=False, config=truth)
    controller = service.controller
    assert controller.adaptation.steer_offset_rad == pytest.approx(offset, rel=0.1)
    assert abs(controller.offset_rad) <= MAX_CENTRE_RAD
    assert controller.offset_rad == pytest.approx(min(offset, MAX_CENTRE_RAD), rel=0.1)
    assert OFFSET_RATE_RPS * scenario.duration_s > MAX_CENTRE_RAD  # it has the time to get there
    assert told["max_eyL_error_m"] > 0.8  # what the offset does to a controller that does not learn it
    assert online["max_eyL_error_m"] < 0.35
    assert truth_run["max_eyL_error_m"] < 0.35  # told the offset too (configured: compensated from the start)
    assert online["rms_eyL_error_m"] < 0.5 * told["rms_eyL_error_m"]


def test_a_configured_steering_offset_is_compensated_from_the_first_command():
    """What hil identify measured, configured (``[estimator] steer_offset_rad``):
    the straight-ahead command is the wheels' offset from the start, with
    adaptation off, and the online estimate starts from it (the closed loop:
    the test above, told the truth)."""
    from hil.supervisor.controller import Controller
    from hil.tools.pairing import controller_config_for

    offset = 0.0087
    scenario = BUILTIN["identification"]
    config = controller_config_for(replace(scenario, eps=replace(scenario.eps, angle_offset_rad=offset)))
    assert config.estimator.steer_offset_rad == offset and not config.adaptation.enabled
    controller = Controller(config)
    assert controller.offset_rad == offset and controller.output.centre == -offset
    online = Adaptation(AdaptationConfig(), SEDAN, DT, 7, 7, offset)
    assert online.steer_offset_rad == offset and online.estimates.steer_offset_rad == offset
    # a plant's offset beyond what is compensated is told as far as it goes
    far = controller_config_for(replace(scenario, eps=replace(scenario.eps, angle_offset_rad=-0.02)))
    assert far.estimator.steer_offset_rad == -math.radians(0.5)


def test_the_offset_compensated_moves_at_its_rate_and_never_beyond_the_window():
    """Whatever the estimate says (here beyond every bound, as a forged or
    broken one could), the compensated offset moves at most OFFSET_RATE_RPS
    and stops at the output's window; with adaptation off it stays 0."""
    from hil.supervisor.controller import OFFSET_RATE_RPS, Controller
    from hil.supervisor.output import MAX_CENTRE_RAD

    controller = Controller(ControllerConfig())
    step = OFFSET_RATE_RPS * DT
    for target in (1.0, -1.0, math.nan):
        controller.adaptation.steer_offset_rad = target
        for _ in range(2000):
            before = controller.offset_rad
            controller._follow_offset()
            assert abs(controller.offset_rad - before) <= step + 1e-15
            assert abs(controller.offset_rad) <= MAX_CENTRE_RAD
            assert controller.output.centre == -controller.offset_rad  # the window moves with it, never ahead
        # NaN holds it where the last estimate left it.
        expected = math.copysign(MAX_CENTRE_RAD, target) if math.isfinite(target) else -MAX_CENTRE_RAD
        assert controller.offset_rad == expected
    off = Controller(replace(ControllerConfig(), adaptation=AdaptationConfig(enabled=False)))
    off.adaptation.steer_offset_rad = 0.005
    for k in range(100):
        off.tick(k * 10_000_000)
    assert off.offset_rad == 0.0 and off.output.centre == 0.0


def steady_drive(k, *, command=None, eps=None, yaw=None, heading=None, steering=True, speed=20.0):
    c = 0.01 * math.sin(0.02 * k) if command is None else command(k)
    return (
        Sample(
            steering,
            True,
            0.01 * math.sin(0.02 * k) if heading is None else heading(k),
            0.0,
            0.05 * math.sin(0.02 * k) if yaw is None else yaw(k),
            speed,
            c if eps is None else eps(k),
        ),
        c,
    )


def test_nothing_moves_while_not_steering_or_without_excitation():
    for make in (
        lambda k: steady_drive(k, steering=False),  # the driver steers: frozen
        lambda k: steady_drive(k, speed=3.0),  # below the speeds it steers at
    ):  # fmt: skip
        a = fresh()
        feed(a, 6000, make)
        assert a.latencies == (7, 7) and not (a.camera_confident or a.actuator_confident or a.yaw_confident)
        assert a.yaw_gain == 1.0 and a.steer_offset_rad == 0.0 and a.offset_source == "configured"
    # A straight road held: no latency or yaw gain to learn, only the offset
    # (the wheels straight ahead; the IMU's 0.01 rad/s is a bias, not a turn).
    a = fresh()
    feed(a, 6000, lambda k: steady_drive(k, command=lambda k: 0.002, eps=lambda k: 0.002, yaw=lambda k: 0.01,
                                         heading=lambda k: 0.0))  # fmt: skip
    assert a.latencies == (7, 7) and not (a.camera_confident or a.actuator_confident or a.yaw_confident)
    assert a.yaw_gain == 1.0 and a.steer_offset_rad == pytest.approx(-0.002) and a.offset_source == "straight"


def straight(k, *, offset=0.004, curvature=0.0, heading=None, yaw=0.005, speed=15.0):
    """A car held on a straight lane, its wheels straight ahead: the EPS at
    minus the offset, the IMU biased by ``yaw``, the camera's heading noisy."""
    noise = 0.0005 * math.sin(1.7 * k) * math.cos(0.31 * k)
    h = (heading(k) if heading is not None else 0.01) + noise
    return Sample(True, True, h, curvature, yaw, speed, -offset), -offset


@pytest.mark.parametrize("speed", [5.0, 15.0, 40.0])
def test_the_offset_is_learnt_on_a_straight_within_two_seconds_whatever_the_imu_says(speed):
    a = fresh()
    feed(a, 90, lambda k: straight(k, speed=speed))
    assert a.steer_offset_rad == 0.0  # not yet: a window (0.5 s), then half a second of samples
    feed(a, 100, lambda k: straight(k, speed=speed))  # 1.9 s, and a judgement (every 0.3 s)
    assert a.offset_source == "straight" and a.steer_offset_rad == pytest.approx(0.004, abs=2e-5)
    assert not a.yaw_confident and a.yaw_gain == 1.0


@pytest.mark.parametrize(
    "make",
    [
        lambda k: straight(k, curvature=1e-3),  # a bend (R = 1 km): the wheels are not straight ahead
        lambda k: straight(k, heading=lambda k: 0.02 * math.sin(0.05 * k)),  # weaving: the car turns
        lambda k: (straight(k)[0]._replace(steering=False), -0.004),  # the driver steers
        lambda k: (straight(k)[0]._replace(heading_rad=math.nan), -0.004),  # a forged frame: not finite
        lambda k: (straight(k)[0]._replace(eps_angle_rad=0.004 * (-1) ** (k // 20)), -0.004),  # the EPS does not follow
        lambda k: (straight(k)[0]._replace(eps_angle_rad=0.004 * (-1) ** (k // 20)), 0.004 * (-1) ** (k // 20)),
    ],
    ids=["bend", "weaving", "not steering", "nan", "eps moving", "steer moving"],
)
def test_no_straight_offset_from_a_bend_a_turning_car_a_moving_steer_or_without_steering(make):
    a = fresh()
    feed(a, 3000, make)
    assert a.steer_offset_rad == 0.0 and a.offset_source == "configured"


def test_the_straight_offset_never_leaves_its_bound_and_outranks_the_yaw_fits_once_learnt():
    a = fresh()
    feed(a, 400, lambda k: straight(k, offset=0.05))  # an EPS at 0.05 rad on a straight: beyond any offset
    assert a.steer_offset_rad == OFFSET_BOUND_RAD and a.rejected > 0
    b = fresh()
    feed(b, 6000, lambda k: steady_drive(k))  # no straight yet: the yaw fit's intercept (0 here)
    assert b.yaw_confident and b.offset_source == "yaw" and abs(b.steer_offset_rad) < 5e-4
    feed(b, 400, lambda k: straight(k, offset=0.004))
    assert b.offset_source == "straight" and b.steer_offset_rad == pytest.approx(0.004, abs=2e-5)
    feed(b, 3000, lambda k: steady_drive(k))  # turning again: the straight's offset stands (no alternating)
    assert b.yaw_confident and b.offset_source == "straight" and b.steer_offset_rad == pytest.approx(0.004, abs=2e-5)


def test_a_straight_ahead_that_changes_is_learnt_anew_and_the_old_offset_held_meanwhile():
    """Found by a review: with the samples of two offsets in its sums the
    straight was not confident for about 22 s, and the yaw fit's offset
    (with the IMU's bias in it) stepped in; now the last confident one is
    held, and the sums start again once the samples disagree for 0.5 s."""
    a = fresh()
    feed(a, 200, lambda k: straight(k, offset=0.004))
    assert a.offset_source == "straight" and a.steer_offset_rad == pytest.approx(0.004, abs=2e-5)
    seen = []
    for k in range(300):
        sample, command = straight(k, offset=0.0)
        a.observe(sample)
        a.commanded(command, sample.speed_mps)
        seen.append(a.steer_offset_rad)
    assert all(v == pytest.approx(0.004, abs=2e-5) or abs(v) < 2e-5 for v in seen)  # the old one, then the new
    assert a.offset_source == "straight" and abs(a.steer_offset_rad) < 2e-5


@pytest.mark.parametrize(
    "sample",
    [
        lambda k: straight(k)[0]._replace(eps_angle_rad=0.002),  # the EPS reports 0.006 from the command
        lambda k: straight(k)[0]._replace(eps_angle_rad=0.012),  # frozen at an angle not commanded
        lambda k: straight(k)[0]._replace(yaw_rps=0.04),  # the IMU turns where the camera sees a straight lane
    ],
    ids=["eps biased", "eps frozen", "imu turning"],
)
def test_a_straight_the_eps_or_the_imu_contradicts_teaches_no_offset(sample):
    """Found by a review: an EPS whose angle is not the command's, or a camera
    that calls an R = 500 m bend straight, was learnt as an offset (-0.002,
    -0.012, -0.0028 rad) within 1.5 s."""
    a = fresh()
    feed(a, 3000, lambda k: (sample(k), -0.004))
    assert a.steer_offset_rad == 0.0 and a.offset_source == "configured"


def forged_eps(delay_steps: int):
    history = {}

    def make(k):
        c = 0.01 * math.sin(0.05 * k) + 0.003 * math.sin(0.31 * k)
        history[k] = c
        return steady_drive(k, command=lambda _: c, eps=lambda _: history.get(k - delay_steps, 0.0))

    return make


def test_an_eps_angle_that_no_latency_in_the_bounds_explains_is_not_believed():
    """An EPS that 'reports' its angle 310 ms late: no fit within the set's
    100 ms explains it, so nothing is confident and nothing moves."""
    a = fresh()
    feed(a, 8000, forged_eps(31))
    assert a.latencies == (7, 7) and not a.actuator_confident


def test_an_eps_angle_just_beyond_the_bounds_stops_at_them_and_says_it_clamped():
    a = fresh()
    feed(a, 8000, forged_eps(14))  # 130 ms as the fit counts it (the angle reports the period before)
    assert a.actuator_steps == a.actuator_range[1] == 10 and a.rejected > 0


def test_a_disabled_adaptation_learns_nothing_and_says_so():
    a = fresh(enabled=False)
    feed(a, 3000, steady_drive)
    assert a.latencies == (7, 7) and not a.camera_confident


@settings(max_examples=30, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.booleans(),
            st.booleans(),
            st.floats(-1.0, 1.0),
            st.floats(-0.06, 0.06),
            st.floats(-2.0, 2.0) | st.sampled_from([math.nan, math.inf, -math.inf]),
            st.floats(0.0, 70.0),
            st.floats(-0.6, 0.6) | st.sampled_from([math.nan, math.inf]),
            st.floats(-0.6, 0.6) | st.sampled_from([math.nan, -math.inf]),
        ),
        min_size=1,
        max_size=60,
    ),
    st.integers(20, 200),
)
def test_whatever_the_inputs_no_estimate_leaves_its_bounds(chunks, repeat):
    """Wild, biased and non-finite inputs, repeated to give the fits weight."""
    a = fresh()
    for k in range(len(chunks) * repeat):
        steering, new, heading, kappa, yaw, speed, eps, command = chunks[(k // repeat) % len(chunks)]
        jitter = 1e-3 * math.sin(0.7 * k)
        a.observe(Sample(steering, new, heading + jitter, kappa, yaw + jitter, speed, eps - jitter))
        a.commanded(command + jitter, speed)
        if k % a.judge_periods == 0:
            lo_c, hi_c = a.camera_range
            lo_a, hi_a = a.actuator_range
            assert lo_c <= a.camera_steps <= hi_c and lo_a <= a.actuator_steps <= hi_a
            assert 0.5 <= a.yaw_gain <= 2.0 and abs(a.steer_offset_rad) <= math.radians(1.0) + 1e-12
            assert math.isfinite(a.yaw_gain) and math.isfinite(a.steer_offset_rad)
            assert a.understeer_range[0] <= a.understeer <= a.understeer_range[1]
    json.dumps(a.state(), allow_nan=False)  # a state that can always be kept


def test_a_configured_latency_beyond_the_set_is_kept_not_clamped():
    a = Adaptation(AdaptationConfig(), SEDAN, DT, 18, 12)
    assert a.latencies == (18, 12)
    assert a.camera_range == (0, 18) and a.actuator_range == (0, 12)


def test_the_state_is_kept_and_used_only_for_the_same_configured_latencies(tmp_path):
    a = fresh()
    a.camera_steps, a.actuator_steps, a.yaw_gain = 10, 8, 1.1
    path = tmp_path / "adaptation.json"
    saver = Saver(path, a.state, interval_s=0.05)
    saver.stop()
    state, why = load(path)
    assert why == "" and state["camera_latency_steps"] == 10
    b = fresh()
    assert b.restore(state) == "" and b.latencies == (10, 8) and b.yaw_gain == 1.1
    other = fresh(camera=5)
    assert "other configured latencies" in other.restore(state) and other.latencies == (5, 7)
    for bad, why in (
        ({**state, "version": 99}, "version"),
        ({**state, "camera_latency_steps": 1.5}, "whole periods"),
        ({**state, "yaw_gain": "x"}, "malformed"),
        ({k: v for k, v in state.items() if k != "nominal"}, "malformed"),
    ):
        c = fresh()
        assert why in c.restore(bad) and c.latencies == (7, 7)
    # A state made before the offset was configured is one of offset 0.
    before = {**state, "nominal": {k: v for k, v in state["nominal"].items() if k != "steer_offset_rad"}}
    assert fresh().restore(before) == ""
    for configured in (0.001, -1e-10):
        aligned = Adaptation(AdaptationConfig(), SEDAN, DT, 7, 7, steer_offset_rad=configured)
        assert "another configured steering offset" in aligned.restore(state)
        assert "another configured steering offset" in aligned.restore(before)
        assert (aligned.yaw_gain, aligned.steer_offset_rad) == (1.0, configured)
    wild = fresh()
    assert wild.restore({**state, "camera_latency_steps": 99, "yaw_gain": 50.0}) == ""
    assert wild.camera_steps == 15 and wild.yaw_gain == 2.0  # within the bounds, whatever the file says


@pytest.mark.parametrize(
    ("content", "why"),
    [(b"{not json", "unreadable"), (b"[1, 2]", "not a JSON object"), (b"\xff\xfe", "unreadable")],
)
def test_a_kept_state_that_cannot_be_read_is_a_reason_not_a_crash(tmp_path, content, why):
    path = tmp_path / "adaptation.json"
    path.write_bytes(content)
    state, reason = load(path)
    assert state is None and why in reason


def test_hil_adaptation_show_and_reset(tmp_path, capsys):
    path = tmp_path / "adaptation.json"
    assert main(["adaptation", "show", str(path)]) == 2
    assert "no estimates to show (none kept yet)" in capsys.readouterr().err
    a = fresh()
    feed(a, 300, lambda k: straight(k, offset=0.004))
    a.camera_steps, a.camera_confident = 10, True
    Saver(path, a.state, interval_s=60).stop()
    assert main(["adaptation", "show", str(path)]) == 0
    out = capsys.readouterr().out
    assert "camera latency     10 periods = 100 ms  (confident)" in out and "begins from these" in out
    assert "steering offset    +0.00400 rad  (learnt on a straight)" in out
    for bad in (["straight"], {"a": 1}, 3):  # a malformed file: shown, no origin, no traceback
        path.write_text(json.dumps(a.state() | {"steer_offset_from": bad}))
        assert main(["adaptation", "show", str(path)]) == 0
        assert "steering offset    +0.00400 rad\n" in capsys.readouterr().out
    Saver(path, a.state, interval_s=60).stop()
    assert "understeer         +0.00176 rad s^2/m in the model (configured vehicle: +0.00176)" in out
    other = tmp_path / "other.toml"
    other.write_text("[estimator]\ncamera_latency_steps = 3\n")
    assert main(["adaptation", "show", str(path), "--config", str(other)]) == 0
    assert "will not use them: made with other configured latencies" in capsys.readouterr().out
    assert main(["adaptation", "reset", str(path)]) == 0 and not path.exists()
    assert main(["adaptation", "reset", str(path)]) == 0
    assert "nothing kept" in capsys.readouterr().out


def test_the_controller_restores_and_compensates_what_was_kept():
    from hil.supervisor.controller import Controller

    controller = Controller(ControllerConfig())
    a = fresh()
    a.camera_steps, a.actuator_steps = 12, 4
    assert controller.restore_adaptation(a.state()) == ""
    assert controller.estimator.latencies == (12, 4) and controller.adaptation.offset_source == "kept"
    feed(a, 300, lambda k: straight(k, offset=0.004))
    assert controller.restore_adaptation(a.state()) == ""
    assert controller.adaptation.offset_source == "straight"  # where it came from, kept with it
    for bad in (["straight"], {"a": 1}, 3, None):
        assert controller.restore_adaptation(a.state() | {"steer_offset_from": bad}) == ""
        assert controller.adaptation.offset_source == "kept"


def test_periods_without_measurements_keep_the_history_in_step_and_bounded():
    """commanded() without observe() (no camera, IMU or speed ever seen): nothing
    is learnt, and the history does not grow without end."""
    a = fresh()
    for k in range(20000):
        a.commanded(0.01 * math.sin(0.02 * k), 20.0)
    assert max(len(h) for h in a._hist.values()) < 200 and a.latencies == (7, 7)
    # and then measurements again: it learns as if from the start
    feed(a, 3000, steady_drive)
    assert all(len(h) < 200 for h in a._hist.values())


def test_hil_run_starts_from_the_kept_state_and_keeps_its_own(tmp_path, caplog):
    import logging

    from hil.cli.run import _restore_adaptation
    from hil.supervisor.controller import Controller

    path = tmp_path / "adaptation.json"
    config = replace(ControllerConfig(), adaptation=AdaptationConfig(state_file=path))
    caplog.set_level(logging.INFO)
    saver = _restore_adaptation(Controller(config))  # none kept yet: a note, not a warning
    saver.stop()
    assert "none kept yet" in caplog.text and not [r for r in caplog.records if r.levelno >= logging.WARNING]
    kept = json.loads(path.read_text())
    kept.update(camera_latency_steps=12, actuator_latency_steps=3)
    path.write_text(json.dumps(kept))
    controller = Controller(config)
    saver = _restore_adaptation(controller)
    assert controller.estimator.latencies == (12, 3)
    saver.stop()
    path.write_text("garbage")
    caplog.clear()
    controller = Controller(config)
    _restore_adaptation(controller).stop()
    assert "unreadable" in caplog.text and controller.estimator.latencies == (7, 7)
    missing = replace(config, adaptation=AdaptationConfig(state_file=tmp_path / "no" / "a.json"))
    from hil.errors import UserError

    with pytest.raises(UserError, match="does not exist"):
        _restore_adaptation(Controller(missing))


def test_the_controllers_batches_equal_the_sums_one_period_at_a_time():
    """Adaptation's own path (its histories, ends and batches) against a fit fed period by period."""
    from hil.control.adaptation import LAG_GRID_S

    a = fresh()
    lam = math.exp(-DT / a.config.memory_s)
    ref = DelayFit(a.actuator_range[1], lam, rows=len(LAG_GRID_S))
    alpha = [1.0 if t == 0 else 1.0 - math.exp(-DT / t) for t in LAG_GRID_S]
    lagged = [0.0] * len(LAG_GRID_S)
    for k in range(1000):
        sample, command = steady_drive(k)
        a.observe(sample)
        if k + 1 > a.actuator_range[1] + 1:  # every candidate delay's window steered
            ref.add(sample.eps_angle_rad)
        a.commanded(command, sample.speed_mps)
        lagged = [x + al * (command - x) for x, al in zip(lagged, alpha)]
        ref.push_regressor(lagged)
    a._take("eps")
    for name in ("w", "sx", "sxx", "sxy", "sy", "syy"):
        np.testing.assert_allclose(getattr(a._eps, name), getattr(ref, name), rtol=1e-9, atol=1e-12)


def test_with_an_offset_wider_than_the_angle_limit_the_ramp_out_ends_at_the_window_and_lets_go():
    """The BMW at 36 m/s, where the lateral-acceleration limit leaves an angle
    limit (0.0068 rad) narrower than the offset compensated (0.5 deg): the
    EPS's zero is outside the window about straight ahead. When the camera is
    lost the ramp-out ends at the window's edge nearest it and the request is
    released, within the hold and the ramp at the rate limit (found by an
    adversarial review: it ramped toward 0 for ever, never letting go)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from road_rig import RoadRig

    from hil.control.vehicle import PRESETS
    from hil.supervisor.output import MAX_CENTRE_RAD
    from hil.wire import frames as F

    rig = RoadRig(replace(ControllerConfig(), vehicle=PRESETS["bmw_320i"]))
    rig.speed = 36.0
    rig.lane = F.CameraLane(0.0, 0.0, 0.0, F.LaneQuality.HIGH)
    rig.ctl.adaptation.steer_offset_rad = MAX_CENTRE_RAD

    def step():
        rig.ctl.adaptation.steer_offset_rad = MAX_CENTRE_RAD  # as learnt (the straight would learn it again)
        r = rig.step()
        rig.eps = F.EpsStatus(F.EpsState.ACTIVE if r.command.active else F.EpsState.READY, r.command.angle_rad, 0.0)
        return r

    for _ in range(800):
        r = step()
    assert r.command.active and rig.ctl.offset_rad == MAX_CENTRE_RAD
    assert rig.ctl.output.u_max < MAX_CENTRE_RAD  # 0 is outside the window about -offset
    rig.send.discard("CAM_LANE")
    results = [step() for _ in range(300)]
    released = next(i for i, r in enumerate(results) if not r.command.active)
    assert released < 200
    edge = -MAX_CENTRE_RAD + rig.ctl.output.u_max
    assert results[released - 1].command.angle_rad == pytest.approx(edge, abs=1e-9)
    assert all(not r.command.active for r in results[released:])


def drive_car(a: Adaptation, car, speed: float, periods: int, eps=lambda c: c, **sample) -> None:
    """``car`` on a road of steady bends (the wheel held 3 s at each of seven
    angles, up to about 2 m/s^2, with 3 s of weaving between them, which
    tells the actuator fit that EPS_STATUS follows the commands) at
    ``speed``, its yaw rate as the IMU reports it; EPS_STATUS's angle
    ``eps(command)``; the rest of the sample as steady_drive's, and
    ``sample``'s fields."""
    truth = YawModel(car, DT)
    scale = (20.0 / speed) ** 2
    for k in range(periods):
        block = k // 300
        if block % 2:
            c = 0.004 * math.sin(2 * math.pi * block / 14.0) * scale + 0.004 * math.sin(0.05 * k)
        else:
            c = 0.004 * math.sin(2 * math.pi * block / 14.0) * scale
        base, _ = steady_drive(k, speed=speed)
        a.observe(base._replace(yaw_rps=truth.yaw_rate, eps_angle_rad=eps(c), **sample))
        a.commanded(c, speed)
        truth.advance(c, speed)


def test_a_car_that_understeers_otherwise_gets_its_gradient_into_the_model():
    """The sedan on other tyres (front x1.3, rear x0.7) oversteers. The
    steady moments of a drive give its understeer gradient, to a step, at any
    speed from 10 m/s; the model takes it."""
    car = SEDAN.scaled(1.3, 0.7)
    for speed in (20.0, 35.0):
        a = fresh()
        assert a.understeer == SEDAN.understeer_gradient_rad_per_mps2
        drive_car(a, car, speed, 6000)
        assert a.understeer_confident, speed
        assert abs(a.understeer - car.understeer_gradient_rad_per_mps2) <= UNDERSTEER_STEP, speed
        assert a.estimates.understeer_rad_per_mps2 == a.understeer


def test_a_drifting_yaw_rate_teaches_no_yaw_gain_offset_or_understeer_but_the_actuator_still_learns():
    """While the inputs say the IMU drifts off the camera's heading, its bias
    would be the yaw fit's intercept (read as a steering offset) and move the
    understeer: those fits skip it. The drive that teaches the oversteering
    car's gradient (the test above) teaches none of it; EPS_STATUS's angle
    against the commands is still fitted."""
    a = fresh()
    drive_car(a, SEDAN.scaled(1.3, 0.7), 20.0, 6000, yaw_trusted=False)
    assert not (a.understeer_confident or a.yaw_confident)
    assert a.understeer == SEDAN.understeer_gradient_rad_per_mps2
    assert a.yaw_gain == 1.0
    # What offset there is comes from the straight moments (no IMU in it): the car's own, 0.
    assert a.offset_source in ("configured", "straight") and abs(a.steer_offset_rad) < 1e-6
    assert a.actuator_confident


def test_the_controller_tells_the_estimates_when_the_imu_drifts_and_logs_it_once(make_rig, caplog):
    rig = make_rig()
    seen = []
    observe = rig.ctl.adaptation.observe
    rig.ctl.adaptation.observe = lambda sample: (seen.append(sample.yaw_trusted), observe(sample))
    inputs = rig.ctl.inputs
    rig.run(2)  # nothing judged yet: not trusted
    inputs.yaw_trusted = True  # what the inputs' drift check says (tests/test_safety_validity.py)
    rig.run(3)
    inputs.drifting, inputs.yaw_trusted = True, False
    with caplog.at_level("INFO", logger="hil"):
        rig.run(3)
        inputs.drifting, inputs.yaw_trusted = False, True
        rig.run(2)
    assert seen == [False] * 2 + [True] * 3 + [False] * 3 + [True] * 2
    said = [r.getMessage() for r in caplog.records if "heading" in r.getMessage()]
    assert len(said) == 2 and "drifts off" in said[0] and "agrees" in said[1]


def test_the_understeer_is_not_learnt_from_the_drivers_steering_slow_driving_or_a_straight_road():
    """Only while the controller steers (the fit reads EPS_STATUS's angle,
    which only the controller's commands can vouch for)."""
    car = SEDAN.scaled(1.3, 0.7)
    for speed, sample in ((20.0, {"steering": False}), (8.0, {})):
        a = fresh()
        drive_car(a, car, speed, 6000, **sample)
        assert not a.understeer_confident and a.understeer == SEDAN.understeer_gradient_rad_per_mps2, speed
    straight = fresh()
    feed(straight, 3000, lambda k: steady_drive(k, command=lambda k: 0.0, eps=lambda k: 0.0, yaw=lambda k: 0.0))
    assert not straight.understeer_confident and straight.understeer == SEDAN.understeer_gradient_rad_per_mps2


@pytest.mark.parametrize(
    ("name", "eps"),
    [("frozen", lambda c: 0.0), ("half again as large", lambda c: 1.5 * c), ("stuck at a bend", lambda c: 0.004)],
)
def test_an_eps_angle_that_does_not_follow_the_commands_teaches_no_understeer(name, eps):
    """A frozen EPS_STATUS angle would read as the most oversteering car of
    the set (every yaw rate with no steer), a scaled one as another car."""
    a = fresh()
    drive_car(a, SEDAN.scaled(1.3, 0.7), 20.0, 6000, eps=eps)
    assert not a.understeer_confident and a.understeer == SEDAN.understeer_gradient_rad_per_mps2, name


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-1e6, 1e6), st.floats(-1e6, 1e6)), min_size=1, max_size=400))
def test_whatever_the_steady_moments_say_the_understeer_stays_in_its_bounds(moments):
    """The fit's own input forged: any gradient it gives is clamped."""
    a = fresh()
    a._eps_follows = True
    for _ in range(3):
        a._steady_new.extend(moments * (600 // len(moments) + 1))
        a._judge_understeer()
        lo, hi = a.understeer_range
        assert lo <= a.understeer <= hi and math.isfinite(a.understeer)


def test_a_learnt_understeer_beyond_the_sets_cars_stops_at_their_end_and_says_it_clamped():
    car = SEDAN.scaled(2.0, 0.5)  # no car of the set oversteers so much (critical speed 23 m/s)
    a = fresh()
    drive_car(a, car, 15.0, 6000)
    assert a.understeer == a.understeer_range[0] and a.rejected > 0
    assert a.understeer_range[0] > car.understeer_gradient_rad_per_mps2


def test_the_learnt_understeer_is_kept_across_a_restart_and_a_state_from_before_it_is_still_read():
    a = fresh()
    a.understeer = -0.002
    b = fresh()
    assert b.restore(a.state()) == "" and b.understeer == -0.002
    old = {k: v for k, v in a.state().items() if k != "understeer_rad_per_mps2"} | {"version": 2}
    c = fresh()
    assert c.restore(old) == "" and c.understeer == SEDAN.understeer_gradient_rad_per_mps2
    wild = fresh()
    assert wild.restore({**a.state(), "understeer_rad_per_mps2": -1.0}) == ""
    assert wild.understeer == wild.understeer_range[0]
    assert "not finite" in fresh().restore({**a.state(), "understeer_rad_per_mps2": math.nan})


def test_the_controller_rebuilds_its_schedule_for_a_learnt_understeer_one_point_a_period():
    """Nearest the speed driven first; the angle limits stay the configured
    car's; a kept state is built in whole before the first cycle."""
    from hil.control.model import discretise, lateral_error_model
    from hil.supervisor.controller import Controller

    controller = Controller(ControllerConfig())
    schedule = controller.schedule
    limits = [p.u_max_rad for p in schedule.points]
    before = [p.model for p in schedule.points]
    controller.adaptation.understeer = -0.002
    here = schedule.index(30.0)
    controller.tick(0)  # a cycle does not rebuild: the shell's idle() does, after the frames are out
    assert all(p.model is before[i] for i, p in enumerate(schedule.points))
    controller._follow_understeer(30.0)
    changed = [i for i, p in enumerate(schedule.points) if p.model is not before[i]]
    assert changed == [here]
    controller._follow_understeer(30.0)
    changed = {i for i, p in enumerate(schedule.points) if p.model is not before[i]}
    assert len(changed) == 2 and here in changed and max(abs(i - here) for i in changed) == 1
    for _ in range(len(schedule.points)):
        controller._follow_understeer(31.0)
    assert all(m.understeer_gradient_rad_per_mps2 == pytest.approx(-0.002) for m in schedule.models)
    assert [p.u_max_rad for p in schedule.points] == limits
    expected = SEDAN.with_understeer(-0.002)
    config = ControllerConfig()
    model = discretise(lateral_error_model(expected, float(schedule.speeds[here]), config.lookahead_m), DT)
    assert schedule.points[here].model.Phi == pytest.approx(model.Phi)
    kept = Controller(ControllerConfig())
    assert kept.restore_adaptation(controller.adaptation.state()) == ""
    assert all(m.understeer_gradient_rad_per_mps2 == pytest.approx(-0.002) for m in kept.schedule.models)
    off = Controller(replace(ControllerConfig(), adaptation=AdaptationConfig(enabled=False)))
    assert off.restore_adaptation(controller.adaptation.state()) == ""
    assert all(m is SEDAN for m in off.schedule.models)  # adaptation off: the configured car, whatever was kept
    assert off.model_understeer == SEDAN.understeer_gradient_rad_per_mps2 and off.learnt_at_ns is None
    assert kept.model_understeer == pytest.approx(-0.002)


def test_with_the_truth_hidden_the_understeer_is_found_on_the_drives_bends_and_a_close_one_not_rebuilt(hidden_run):
    """The identification drive's two bends (1.6 m/s^2 each way) give the
    car's understeer gradient (stiffer tyres, 10 % heavier: 0.00161 against
    the configured 0.00176). That is within the hysteresis of the model in
    use, so the schedule is not rebuilt, and CTRL_ADAPT says so all along.
    (The rebuild itself: test_the_controller_rebuilds_its_schedule_...)"""
    from hil.control.adaptation import steady_estimate

    scenario, _, controller, log = hidden_run
    truth = scenario.vehicle_scale.apply(SEDAN).understeer_gradient_rad_per_mps2
    a = controller.adaptation
    assert a.understeer_confident
    assert steady_estimate(a._steady)[0] == pytest.approx(truth, abs=5e-5)
    configured = SEDAN.understeer_gradient_rad_per_mps2
    assert abs(truth - configured) < 0.75 * UNDERSTEER_STEP and a.understeer == configured
    assert not controller._rebuild and all(m is SEDAN for m in controller.schedule.models)
    frames = adapt_frames(log)
    assert all(r.understeer_rad_per_mps2 == pytest.approx(configured, abs=5e-6) for _, r in frames)


@pytest.mark.parametrize("period_s", [0.01, 0.045, 0.05, 0.1])
def test_every_fit_takes_its_samples_whatever_the_camera_period(period_s):
    """Seven work slots, each in a period of its own, at any period: at 50 ms
    they once all fell on one slot and no fit ever took a sample."""
    a = Adaptation(AdaptationConfig(), SEDAN, period_s, 0, 0)
    assert len(a._work) == 7 and a.judge_periods >= 7
    for k in range(40 * a.judge_periods):
        sample, command = steady_drive(k)
        a.observe(sample)
        a.commanded(command, sample.speed_mps)
    assert all(len(p) <= a.judge_periods for p in a._pending.values())
    assert a._camera.w.max() > 0 and a._eps.w.max() > 0 and a._yaw.w.max() > 0


def test_no_gradient_in_the_bounds_is_one_the_stiffness_bounds_cannot_reach():
    """Cars across VEHICLE_BOUNDS, far from the presets: the bounds are
    within what with_understeer can build, so no cycle faults on it."""
    from hil.control.adaptation import understeer_bounds
    from hil.control.vehicle import VehicleParams

    rng = np.random.default_rng(0)
    for _ in range(2000):
        logs = rng.uniform(np.log([100, 10, 0.1, 0.1, 1e3, 1e3]), np.log([5e4, 1e6, 10, 10, 1e7, 1e7]))
        car = VehicleParams(*np.exp(logs).tolist())
        lo, hi = understeer_bounds(car)
        assert lo <= car.understeer_gradient_rad_per_mps2 <= hi
        for k in (lo, hi):
            assert car.with_understeer(k).understeer_gradient_rad_per_mps2 == pytest.approx(k, rel=1e-6, abs=1e-12)


@pytest.mark.parametrize("value", [True, "0.004", None, [0.001]])
def test_a_kept_understeer_that_is_not_a_number_is_refused(value):
    state = fresh().state()
    why = fresh().restore({**state, "understeer_rad_per_mps2": value})
    assert why, value


def test_an_absurd_speed_does_not_poison_the_steady_fit():
    a = fresh()
    for _ in range(100):  # a steady moment at a finite speed far beyond any car's
        a.observe(Sample(True, True, 0.0, 0.0, 0.01, 1e300, 0.0))
        a.commanded(0.0, 20.0)
    drive_car(a, SEDAN.scaled(1.3, 0.7), 20.0, 6000)
    assert a.understeer_confident


def test_a_new_estimate_moves_the_command_no_faster_than_the_offset_rate():
    """Found by a review of d95debd: a window that jumped to a new estimate
    moved the command at the output's full rate (10.7 mrad in 60 ms) and left
    the MPC's own box behind it (soft QPs, the plan overridden unreported).
    The BMW at 36 m/s on a straight, the estimate forged from one bound to
    the other."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from road_rig import RoadRig

    from hil.control.vehicle import PRESETS
    from hil.supervisor.controller import OFFSET_RATE_RPS
    from hil.supervisor.output import MAX_CENTRE_RAD
    from hil.wire import frames as F

    rig = RoadRig(replace(ControllerConfig(), vehicle=PRESETS["bmw_320i"]))
    rig.speed, rig.lane = 36.0, F.CameraLane(0.0, 0.0, 0.0, F.LaneQuality.HIGH)
    estimate = [MAX_CENTRE_RAD]

    def step():
        rig.ctl.adaptation.steer_offset_rad = estimate[0]
        r = rig.step()
        rig.eps = F.EpsStatus(F.EpsState.ACTIVE if r.command.active else F.EpsState.READY, r.command.angle_rad, 0.0)
        return r

    for _ in range(800):
        step()
    assert rig.ctl.output.last.active
    before = rig.ctl.output.last.angle_rad
    estimate[0] = -MAX_CENTRE_RAD
    for k in range(1, 31):
        r = step()
        assert abs(r.command.angle_rad - before) <= OFFSET_RATE_RPS * DT * k + 2e-4, (
            k
        )  # the ramp, and what the MPC adds
        assert rig.ctl.output.centre == -rig.ctl.offset_rad
        assert not rig.ctl.stats.fallbacks
