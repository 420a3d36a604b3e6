"""Real-time hygiene of the service process: optional SCHED_FIFO priority, CPU
affinity and memory locking, and a garbage collector that stays out of the
cycle. Each request that the system refuses is a warning, never a crash."""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import logging
import os

from hil.config.settings import RealtimeConfig

log = logging.getLogger(__name__)

MCL_CURRENT, MCL_FUTURE = 1, 2


def apply(config: RealtimeConfig) -> list[str]:
    """Apply what is asked; returns the warnings (also logged) for what was refused."""
    warnings = []
    if config.cpus:
        try:
            os.sched_setaffinity(0, set(config.cpus))
        except (OSError, ValueError) as err:
            warnings.append(f"cannot pin to CPUs {list(config.cpus)}: {err}")
    if config.priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(config.priority))
        except (OSError, AttributeError) as err:
            warnings.append(f"cannot use SCHED_FIFO priority {config.priority} (needs CAP_SYS_NICE): {err}")
    if config.lock_memory:
        libc_name = ctypes.util.find_library("c")
        libc = ctypes.CDLL(libc_name, use_errno=True) if libc_name else None
        if libc is None or libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
            errno = ctypes.get_errno() if libc is not None else 0
            warnings.append(f"cannot lock memory (needs CAP_IPC_LOCK or a higher RLIMIT_MEMLOCK): {os.strerror(errno)}")
    for w in warnings:
        log.warning(w)
    return warnings


class QuietCollector:
    """Keep the garbage collector out of the cycle: freeze what exists at
    start-up (it is never scanned again), disable automatic collection, and
    collect the youngest generation only when the loop says it has slack."""

    def __init__(self, every_cycles: int = 100) -> None:
        self.every = every_cycles
        self._count = 0

    def __enter__(self) -> QuietCollector:
        gc.collect()
        gc.freeze()
        gc.disable()
        return self

    def __exit__(self, *exc) -> None:
        gc.enable()
        gc.unfreeze()

    def slack(self) -> None:
        """Called after a cycle's command is out."""
        self._count += 1
        if self._count >= self.every:
            self._count = 0
            gc.collect(0)
