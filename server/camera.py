"""Camera poses for the scene's views (pure numpy): where a tab's camera goes to follow the
team, to fit a set of points, or to come back to a new team without losing its zoom."""

from __future__ import annotations

import math

import numpy as np

TOP_DOWN = np.array([0.0, 0.02, -1.0])
"""The top-down view's direction (a hair off vertical, so that +y stays up on the screen)."""
MARGIN = 1.15
"""How much room a fit leaves round what it fits ..."""
ROOM = 4.0
"""... and m more round the points: a team fitted close left the view at the first lag of
the follow (the circle's four robots were fitted from 6 m)."""


def initial_scale(team: np.ndarray, room: float = 6.0) -> float:
    """How much further than the usual opening view a page must open to see the whole
    team (x, y (N, 2)): 1 for a team within `room` m of its middle (the examples)."""
    extent = 0.5 * float(np.linalg.norm(np.ptp(team, axis=0))) + 2.0
    return max(1.0, extent / room)


def translated_pose(position: np.ndarray, look_at: np.ndarray, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The view moved, not turned nor zoomed, so that it looks at `centre` (x, y on the
    ground). Absolute, not incremental: a camera report that lags what was last sent gives
    the same pose again, where adding the team's motion to a stale report lost some of it
    at every step and the team drifted out of view (issue 23)."""
    target = np.r_[np.asarray(centre, float)[:2], 0.0]
    return target + (np.asarray(position, float) - np.asarray(look_at, float)), target


def fitted_pose(points: np.ndarray, direction: np.ndarray, fov: float, aspect: float) -> tuple[np.ndarray, np.ndarray]:
    """A camera looking along `direction` at the middle of `points` (N, 2), far enough that
    a disc round all of them fits the narrower of the vertical field of view `fov` and the
    horizontal one (a narrow canvas has the smaller horizontal field)."""
    points = np.asarray(points, float)
    lo, hi = points.min(axis=0), points.max(axis=0)
    centre = np.r_[0.5 * (lo + hi), 0.0]
    extent = 0.5 * float(np.linalg.norm(hi - lo)) + ROOM
    half = min(fov / 2, math.atan(math.tan(fov / 2) * max(aspect, 1e-3)))
    distance = MARGIN * extent / math.sin(half)
    direction = np.asarray(direction, float) / np.linalg.norm(direction)
    return centre - distance * direction, centre
