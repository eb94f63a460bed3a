"""The rules every request to the live simulation obeys, whether it comes over HTTP or from
the scene's GUI over its websocket: one home, so that neither path can bypass the other.

A broken rule raises RuleError with a message for people; the app answers it with 422 and
the GUI shows it in the status and puts the control back."""

from __future__ import annotations

import math
from pathlib import Path

from sim.scenario import MAX_OBSTACLES

__all__ = [
    "MAX_OBSTACLES",
    "RuleError",
    "check_speed",
    "scenario_file",
    "scenario_names",
    "typed_number",
]

SPEED_RANGE = (0.01, 100.0)
"""Simulated seconds per wall second the loop can be asked for."""


class RuleError(ValueError):
    """A request that the live simulation refuses; the message says why."""


def typed_number(text: object, what: str) -> float:
    """The number a person typed in a box: any form Python reads (`1e3`, `2.5e1`, `.001`,
    `1e-3`), surrounding spaces ignored. Anything else is refused in words: a decimal comma
    is not guessed at (`0,5` once became 5), and neither is a non-finite value."""
    cleaned = str(text).strip()  # a websocket message may carry any JSON value
    if "," in cleaned:
        raise RuleError(f"{what}: {cleaned!r} has a comma; write the decimal point as '.', as in 0.5")
    try:
        value = float(cleaned)
    except ValueError:
        raise RuleError(f"{what}: {cleaned[:40]!r} is not a number") from None
    if not math.isfinite(value):
        raise RuleError(f"{what} must be a finite number, got {cleaned!r}")
    return value


def check_speed(speed: object) -> float:
    lo, hi = SPEED_RANGE
    number = isinstance(speed, int | float) and not isinstance(speed, bool)
    if not (number and math.isfinite(speed) and lo <= speed <= hi):  # type: ignore[arg-type]
        raise RuleError(f"speed must be a number from {lo:g} to {hi:g}, got {speed!r}")
    return float(speed)


def scenario_names(directory: Path) -> list[str]:
    return sorted(p.stem for p in directory.glob("*.toml"))


def scenario_file(name: object, directory: Path) -> Path:
    """The file of a scenario known by name; only names listed in the folder are valid, so
    no path ever reaches the file system from a request."""
    names = scenario_names(directory)
    if not isinstance(name, str) or name not in names:
        raise RuleError(f"no scenario {name!r}; known: {', '.join(names)}")
    return directory / f"{name}.toml"
