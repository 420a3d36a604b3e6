import gc
import math
import os

import pytest

from hil.runtime.realtime import QuietCollector, RealtimeConfig, apply
from hil.tables import ConfigError


def test_a_refused_request_is_a_warning_not_a_crash():
    before = os.sched_getaffinity(0)
    warnings = apply(RealtimeConfig(cpus=(4095,)))  # no such CPU
    assert len(warnings) == 1 and "cannot pin to CPUs [4095]" in warnings[0]
    assert os.sched_getaffinity(0) == before


def test_pinning_to_an_existing_cpu_works_and_is_undone():
    before = os.sched_getaffinity(0)
    cpu = min(before)
    try:
        assert apply(RealtimeConfig(cpus=(cpu,))) == []
        assert os.sched_getaffinity(0) == {cpu}
    finally:
        os.sched_setaffinity(0, before)


def test_nothing_asked_nothing_done():
    assert apply(RealtimeConfig()) == []


@pytest.mark.parametrize(
    "kwargs", [dict(priority=100), dict(priority=-1), dict(cpus=(1.5,)), dict(cpus=(math.inf,)), dict(cpus=(-1,))]
)
def test_bad_realtime_configuration(kwargs):
    with pytest.raises(ConfigError, match="realtime"):
        RealtimeConfig(**kwargs)


def test_quiet_collector_disables_and_restores_the_gc():
    assert gc.isenabled()
    with QuietCollector(every_cycles=2) as collector:
        assert not gc.isenabled()
        collector.slack()
        collector.slack()  # collects the young generation, stays disabled
        assert not gc.isenabled()
    assert gc.isenabled()
