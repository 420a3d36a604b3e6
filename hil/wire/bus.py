"""Opening a python-can bus with a clear error instead of a traceback."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import can

from hil.errors import UserError


def with_fd(kwargs: dict[str, Any] | None, fd: bool) -> dict[str, Any] | None:
    """``kwargs`` for a matrix with CAN FD frames (``fd``): the bus must carry
    them (socketcan's ``fd`` option), unless the configuration says otherwise.
    python-can's own configuration still supplies what is not given."""
    if not fd:
        return kwargs
    return {**(kwargs or {}), "fd": (kwargs or {}).get("fd", True)}


def open_bus(kwargs: dict[str, Any] | None) -> can.BusABC:
    """``can.Bus(**kwargs)``; with ``None``, python-can's own configuration
    (``CAN_INTERFACE``/``CAN_CHANNEL``, ``~/can.ini``) decides."""
    kwargs = dict(kwargs or {})
    interface = kwargs.get("interface")
    if interface is not None and interface not in can.VALID_INTERFACES:
        raise UserError(
            f"unknown CAN interface {interface!r} (python-can knows: {', '.join(sorted(can.VALID_INTERFACES))})"
        )
    try:
        return can.Bus(**kwargs)
    except (can.CanError, OSError, ValueError, ImportError, NotImplementedError) as err:
        where = ", ".join(f"{k}={v}" for k, v in kwargs.items()) or "python-can's default configuration"
        raise UserError(f"cannot open the CAN bus ({where}): {err}") from err


def host_has_vcan(channel: str = "vcan0") -> bool:
    """True if the kernel has a SocketCAN interface of that name, up."""
    state = Path("/sys/class/net") / channel / "operstate"
    try:
        return state.read_text().strip() in ("up", "unknown")
    except OSError:
        return False
