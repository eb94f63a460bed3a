"""Camera poses for the scene's views (pure numpy): where a tab's camera goes to follow the
team, to fit a set of points, or to come back to a new team without losing its zoom."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

TOP_DOWN = np.array([0.0, 0.02, -1.0])
"""The top-down view's direction (a hair off vertical, so that +y stays up on the screen)."""
MARGIN = 1.15
"""How much room a fit leaves round what it fits ..."""
ROOM = 4.0
"""... and m more round the points: a team fitted close left the view at the first lag of
the follow (the circle's four robots were fitted from 6 m)."""

VISER_DEFAULT = 3.0
"""viser's page camera before anyone sets it: at (3, 3, 3) in three.js coordinates, which a
page reports as world coordinates with the axes turned by the scene's up direction."""


def at_viser_default(position: np.ndarray, tol: float = 1e-2) -> bool:
    """Whether a page's reported camera position is still viser's default (any signs and
    order of the axes: the page reports it through whichever up direction it had then)."""
    return bool(np.all(np.abs(np.abs(np.asarray(position, float)) - VISER_DEFAULT) < tol))


ECHO_WINDOW = 2.0
"""s after a pose is put in which a tab's report of viser's default is taken for a late echo
(after that, for a pose that was lost: it is put again)."""


@dataclass(frozen=True)
class SentView:
    """What this side last put on a tab's camera: its offset (position - look_at), the
    offset the tab had before, and when (time.monotonic())."""

    offset: np.ndarray
    before: np.ndarray
    at: float


def believed_offset(reported: np.ndarray, sent: SentView | None) -> np.ndarray:
    """A tab's view offset (position - look_at) as the tab has it: its report, unless that
    is a late echo of the view before this side's last put. Reports lag what was sent, and
    following a stale one turned a top-down view back to the opening one (52.7 degrees)."""
    reported = np.asarray(reported, float)
    if sent is None or not np.allclose(reported, sent.before, atol=1e-3):
        return reported
    return reported if np.allclose(reported, sent.offset, atol=1e-3) else sent.offset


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
