"""[gap] The workable band of a weight: the values, round the one in force, for which every
robot's SDP (27) solves at the present state. The paper fixes its weights; a user moving a
slider meets a cliff (every robot on the fallback law past it) with no sign of where it is.
Found on a log10 grid and refined by bisection at both ends; the SDPs decide, nothing here
is tabulated."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

GRID_STEP = 0.5
"""decades between the grid's points."""
REFINE = 3
"""bisections at each end: the band's ends to GRID_STEP / 2**REFINE decades (0.06, 15%)."""


@dataclass(frozen=True)
class Band:
    """Where the SDPs solve: [lo, hi] (the range's own ends where they never tip), and
    whether the value in force is inside. Outside, the band is the nearest one found."""

    lo: float
    hi: float
    holds_now: bool


def workable_band(solves: Callable[[float], bool], value: float, lo: float, hi: float) -> Band | None:
    """The band of values in [lo, hi] round `value` where solves(v) holds, None where it
    holds nowhere on the grid (nor at value)."""
    grid = sorted({*(10.0**x for x in _steps(math.log10(lo), math.log10(hi))), value})
    ok = {v: solves(v) for v in grid}
    good = [v for v in grid if ok[v]]
    if not good:
        return None
    centre = value if ok[value] else min(good, key=lambda v: abs(math.log10(v / value)))
    i = grid.index(centre)
    a = i
    while a > 0 and ok[grid[a - 1]]:
        a -= 1
    b = i
    while b < len(grid) - 1 and ok[grid[b + 1]]:
        b += 1
    low = grid[a] if a == 0 else _edge(solves, grid[a - 1], grid[a])
    high = grid[b] if b == len(grid) - 1 else _edge(solves, grid[b + 1], grid[b])
    return Band(low, high, ok[value])


def _steps(a: float, b: float) -> list[float]:
    n = max(1, math.ceil((b - a) / GRID_STEP))
    return [a + (b - a) * k / n for k in range(n + 1)]


def _edge(solves: Callable[[float], bool], bad: float, good: float) -> float:
    """The last value that solves between a failing and a solving one (log bisection)."""
    for _ in range(REFINE):
        middle = math.sqrt(bad * good)
        if solves(middle):
            good = middle
        else:
            bad = middle
    return good
