"""Range checks for the plant's parameters: each error names the key and
shows the value, NaN and infinity included (``nan`` fails every comparison,
so ``not lo <= v <= hi`` catches it)."""

from __future__ import annotations

import math


def number(where: str, value, lo: float, hi: float, unit: str = "") -> None:
    """``value`` must be a finite number in ``lo..hi``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not lo <= value <= hi:
        raise ValueError(f"{where} must be in {lo:g}..{hi:g}{' ' + unit if unit else ''}, got {value!r}")


def whole(where: str, value, lo: int, hi: int) -> None:
    """``value`` must be an integer in ``lo..hi``."""
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ValueError(f"{where} must be a whole number in {lo}..{hi}, got {value!r}")


def time_s(where: str, value) -> None:
    """``value`` must be a time in a run: finite and not negative."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value >= 0):
        raise ValueError(f"{where} must be finite and >= 0 s, got {value!r}")
