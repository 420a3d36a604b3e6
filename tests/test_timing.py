"""Timing-budget tests: a fake clock where the deadline logic is tested, and
bounds ten times wider than the targets where real time is measured (the
targets themselves are shown by `hil bench`, not asserted here)."""

import threading
from dataclasses import replace

import pytest
from test_service import FakeBus, FakeClock, frames_until

from hil.bench import run_bench
from hil.can import frames as F
from hil.can.codec import Codec
from hil.cli.demo import run_in_process
from hil.config import ControllerConfig
from hil.controller import Controller
from hil.service import Service
from plant.scenario import load_scenario

MS = 1_000_000


def test_a_stuck_solve_gets_the_fallback_out_by_the_deadline_and_counts_it():
    clock = FakeClock()
    config = ControllerConfig()
    controller = Controller(config)
    codec = Codec(controller.matrix)
    bus = FakeBus(clock, frames_until(codec, t_end_ms=400, camera_until_ms=400))
    service = Service(controller, bus, clock_ns=clock)
    stop = threading.Event()
    state = {"cycles": 0, "slow_cycle_start": None}
    point = controller.schedule.at(30.0)
    real_solve = point.mpc.solve
    deadline_ns = int(config.timing.deadline_ms * MS)

    def slow_solve(*args, **kwargs):
        state["cycles"] += 1
        if state["cycles"] == 25:  # well into ACTIVE: this solve "takes" 20 ms
            start = clock.t
            state["slow_cycle_start"] = start - 1  # the cycle began just before the solve
            clock.t = start + deadline_ns  # the deadline arrives mid-solve...
            for _ in range(500):  # ...the guard must act now, from its own thread
                service.guard.poke()
                if any(m.arbitration_id == 0x100 and t == clock.t for t, m in bus.sent):
                    break
                threading.Event().wait(0.01)
            clock.t = start + 20 * MS
        if clock.t >= 390 * MS:
            stop.set()
        return real_solve(*args, **kwargs)

    point.mpc.solve = slow_solve
    stats = service.run(stop)
    commands = [(t, codec.decode(m.arbitration_id, bytes(m.data))) for t, m in bus.sent if m.arbitration_id == 0x100]
    start = state["slow_cycle_start"]
    in_slow_cycle = [(t, d) for t, d in commands if start <= t <= start + 20 * MS]
    assert len(in_slow_cycle) == 1, "exactly one EPS_CMD for the slow cycle: the fallback"
    t_sent, decoded = in_slow_cycle[0]
    assert t_sent - start <= deadline_ns + 1 <= 10 * MS  # within the period
    assert decoded.ok and decoded.record.active  # the next step of the plan, still steering
    assert stats.deadline_misses == 1
    # The counters stay in sequence across the fallback: the EPS sees no gap.
    counters = [d.counter for _, d in commands]
    assert all((b - a) % 16 == 1 for a, b in zip(counters, counters[1:]))
    status = [codec.decode(m.arbitration_id, bytes(m.data)).record for _, m in bus.sent if m.arbitration_id == 0x200]
    assert status[-1].deadline_misses == 1  # published in CTRL_STATUS


def test_cycle_p99_is_far_inside_the_budget():
    # Targets: p99 < 0.5 ms (shown by hil bench). Here only a bound 10x wider, so it never flakes.
    summary = run_bench(2000).summary()
    assert summary["cycle_us"]["p99"] < 5000
    assert summary["cycles_over_10ms"] == 0
    assert summary["piqp_alone_us"]["p50"] > 0 and summary["iterations"]["max"] <= 50


def test_reported_cycle_times_agree_with_what_the_plant_sees():
    scenario = replace(load_scenario("lane_change"), duration_s=5.0)
    summary, _ = run_in_process(scenario, None, channel="test-timing")
    reported = summary["controller"]["cycle_us"]
    seen = summary["controller"]["response_us_seen_by_plant"]
    # The plant's view includes the bus hops and thread switches, so it is longer, never shorter...
    assert seen["p50"] >= reported["p50"]
    # ...but not by more than a generous bound.
    assert seen["p50"] <= reported["p50"] + 5000
    assert summary["controller"]["deadline_misses"] == 0


@pytest.mark.parametrize("deadline_ms", [0.1, 11.0])
def test_deadline_must_fit_in_the_period(deadline_ms):
    from hil.config import TimingConfig
    from hil.tables import ConfigError

    with pytest.raises(ConfigError, match="deadline_ms"):
        TimingConfig(deadline_ms=deadline_ms)


def test_fallback_when_not_active_repeats_the_last_command():
    controller = Controller(ControllerConfig())
    make = controller.fallback(0)
    command, frame = make()
    assert command == F.SteerCommand(0.0, False)
    assert Codec(controller.matrix).decode(*frame).ok
