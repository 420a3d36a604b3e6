"""How an observer (the benchmark) sees into a control cycle, without hooks in
the core: the controller tells its probe when a stage of the cycle ends and
hands it the MPC that solved the cycle's QP. The default probe sees nothing
and costs a method call per event."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from hil.control.mpc import Mpc

#: The stages the controller reports, in the order they end.
CONTROLLER_STAGES = ("validity", "estimator", "reference", "mpc")


class Probe:
    def stage(self, name: str) -> None:
        """A stage of the cycle ended (one of ``CONTROLLER_STAGES``)."""

    def solved(self, mpc: Mpc) -> None:
        """``mpc`` solved this cycle's QP; ``mpc.last_qp()`` holds it."""


NO_PROBE = Probe()
