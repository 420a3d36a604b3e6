"""Timing-budget tests: a fake clock where the deadline logic is tested, and
bounds ten times wider than the targets where real time is measured (the
targets themselves are shown by `hil bench`, not asserted here)."""

import itertools
import threading
from dataclasses import replace

import pytest
from test_service import FakeBus, FakeClock, frames_until

from hil.config.settings import ControllerConfig, TimingConfig
from hil.runtime.service import Service
from hil.supervisor.controller import Controller
from hil.supervisor.probe import Probe
from hil.tools import bench
from hil.tools.bench import WARM_UP_CYCLES, run_bench
from hil.tools.pairing import run_in_process
from hil.wire import frames as F
from hil.wire.codec import Codec
from plant.scenario import load_scenario

MS = 1_000_000


def test_a_stuck_solve_gets_the_fallback_out_by_the_deadline_and_counts_it():
    clock = FakeClock()
    config = ControllerConfig()
    state = {"cycles": 0, "slow_cycle_start": None}
    deadline_ns = int(config.timing.deadline_ms * MS)

    class SlowSolve(Probe):
        """The MPC stage of one cycle "takes" 20 ms: the deadline comes while it runs."""

        def stage(self, name):
            if name != "reference":  # the MPC's solve comes next
                return
            state["cycles"] += 1
            if state["cycles"] == 25:  # well into ACTIVE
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

    controller = Controller(config, probe=SlowSolve())
    codec = Codec(controller.matrix)
    bus = FakeBus(clock, frames_until(codec, t_end_ms=400, camera_until_ms=400))
    service = Service(controller, bus, clock_ns=clock)
    stop = threading.Event()
    service.run(stop)
    commands = [(t, codec.decode(m.arbitration_id, bytes(m.data))) for t, m in bus.sent if m.arbitration_id == 0x100]
    start = state["slow_cycle_start"]
    in_slow_cycle = [(t, d) for t, d in commands if start <= t <= start + 20 * MS]
    assert len(in_slow_cycle) == 1, "exactly one EPS_CMD for the slow cycle: the fallback"
    t_sent, decoded = in_slow_cycle[0]
    assert t_sent - start <= deadline_ns + 1 <= 10 * MS  # within the period
    assert decoded.ok and decoded.record.active  # the next step of the plan, still steering
    assert controller.stats.deadline_misses == 1
    # The counters stay in sequence across the fallback: the EPS sees no gap.
    counters = [d.counter for _, d in commands]
    assert all((b - a) % 16 == 1 for a, b in zip(counters, counters[1:]))
    status = [codec.decode(m.arbitration_id, bytes(m.data)).record for _, m in bus.sent if m.arbitration_id == 0x200]
    assert status[-1].deadline_misses == 1  # published in CTRL_STATUS


def test_bench_reports_percentiles_and_late_cycles_without_judging_them():
    # The targets (p99 < 0.5 ms, ...) are hil bench's report, not asserted here: on a
    # loaded machine any cycle may be late. Only what load cannot change is checked.
    summary = run_bench(2000).summary()
    cycle = summary["cycle_us"]
    assert summary["cycles"] == 2000
    assert 0 < cycle["p50"] <= cycle["p99"] <= cycle["max"]
    assert 0 <= summary["deadline_misses"] <= 2000 and summary["deadline_ms"] == 8.0
    assert summary["piqp_alone_us"]["p50"] > 0 and summary["iterations"]["max"] <= 50


def test_a_late_cycle_of_the_bench_is_counted_and_the_run_goes_on():
    # A fake clock that jumps by a second in one tick: the guard sends the fallback,
    # the bench counts one miss and finishes all its cycles instead of aborting.
    jump = [0]
    ticks = itertools.count()
    fired = threading.Event()

    def clock():
        return next(ticks) * 1000 + jump[0]

    class LateOnce(Controller):
        calls = 0

        def fallback(self, t_ns):
            make = super().fallback(t_ns)

            def sent_by_the_guard():
                fired.set()
                return make()

            return sent_by_the_guard

        def tick(self, t_ns):
            self.calls += 1
            if self.calls == WARM_UP_CYCLES + 150:
                jump[0] += 1_000_000_000
                assert fired.wait(30), "the deadline guard did not act"
            return super().tick(t_ns)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(bench, "Controller", LateOnce)
        result = run_bench(300, clock_ns=clock)
    assert fired.is_set()
    assert result.cycles == 300 and len(result.cycle_ns) == 300
    assert result.deadline_misses == 1
    assert result.summary()["deadline_misses"] == 1


def test_the_bench_uses_the_configured_deadline():
    config = ControllerConfig(timing=TimingConfig(deadline_ms=9.5))
    assert run_bench(100, config=config).summary()["deadline_ms"] == 9.5


def test_reported_cycle_times_agree_with_what_the_plant_sees():
    scenario = replace(load_scenario("lane_change"), duration_s=5.0)
    summary, _ = run_in_process(scenario, None, channel="test-timing")
    reported = summary["controller"]["cycle_us"]
    seen = summary["controller"]["response_us_seen_by_plant"]
    # The plant's view includes the bus hops and thread switches, so it is longer, never shorter...
    assert seen["p50"] >= reported["p50"]
    # ...but not by more than a bound that a loaded machine keeps (the usual gap is under 1 ms).
    assert seen["p50"] <= reported["p50"] + 100_000
    # Late cycles are counted (how many depends on the machine's load, so no number here).
    assert 0 <= summary["controller"]["deadline_misses"] <= 500


@pytest.mark.parametrize("deadline_ms", [0.1, 11.0])
def test_deadline_must_fit_in_the_period(deadline_ms):
    from hil.tables import ConfigError

    with pytest.raises(ConfigError, match="deadline_ms"):
        TimingConfig(deadline_ms=deadline_ms)


def test_fallback_when_not_active_repeats_the_last_command():
    controller = Controller(ControllerConfig())
    make = controller.fallback(0)
    command, frame = make()
    assert command == F.SteerCommand(0.0, False)
    assert Codec(controller.matrix).decode(*frame).ok
