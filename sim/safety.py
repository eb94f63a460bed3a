"""A last line of defence: no robot is sent into an obstacle, whatever its reference.

[gap] The paper keeps the reference clear of obstacles (Problem 3) and the robots near it
(Theorem 1), but nothing stops a robot that is far off its reference (a start off
formation, a fallback, an obstacle dropped or dragged onto the team) from driving into an
obstacle. So each robot's input is checked before it is applied, in the manner of a
backup-policy safety filter: the candidate torques held over the coming period, then
braking at the torque limits until the robot rests, must keep the robot's disc at least
`CLEARANCE` from every obstacle (moving ones at their future positions). The motion is
predicted on the model (1) at the nominal parameters and at both ends of the uncertainty
bound (3), densely. When the controller's input fails, the robot applies the input nearest
to it (scaled by the limits) that passes, among braking, braking with the controller's
turn, and a grid of torques; so a robot stopped against an obstacle can still turn away
and go round instead of freezing. When none passes, it takes the one that stays clearest.

On by default; `[controller] safety_filter = false` switches it off so that the paper's
method alone can be studied. Every intervention is recorded.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.obstacles import Obstacle, clearance, swept_clearance
from sim.robot import RobotParams, rk4_integrate

CLEARANCE = 0.05
"""m between a robot's disc and an obstacle that the filter keeps."""
SUBSTEPS = 4
"""RK4 substeps per period of the prediction (a point every 0.125 s at T = 0.5 s)."""


@dataclass(frozen=True)
class FilterResult:
    """Shapes: u (Na, 2), intervened (Na,), predicted_clearance (Na,)."""

    u: np.ndarray
    intervened: np.ndarray
    predicted_clearance: np.ndarray
    """Least clearance of what is applied, followed by braking (inf with no obstacle; a
    lower bound of it for a robot far from every obstacle, see `filter_inputs`)."""


def braking_torques(state: np.ndarray, beta: np.ndarray, period: float, u_max: np.ndarray) -> np.ndarray:
    """Torques (..., 2) that bring v and omega towards 0 as fast as the limits allow."""
    return np.clip(-state[..., 3:5] / (period * beta), -u_max, u_max)


GRID = np.array([[a, b] for a in (-1.0, -0.5, 0.0, 0.5, 1.0) for b in (-1.0, -0.5, 0.0, 0.5, 1.0)])
"""Torques tried (as fractions of the limits) when the controller's input fails, (25, 2)."""


def _horizon_steps(state: np.ndarray, params: RobotParams, period: float) -> int:
    """Periods the prediction spans: one under the candidate, then braking to rest at the
    slowest beta."""
    slowest = params.beta_nominal - params.dbeta_max
    return 1 + int(np.ceil(np.max(np.abs(state[:, 3:5]) / (slowest * params.u_max_array), initial=0.0) / period))


def predicted_clearance(
    state: np.ndarray,
    u_first: np.ndarray | None,
    obstacles: list[Obstacle],
    t: float,
    params: RobotParams,
    radii: np.ndarray,
    period: float,
    steps: int | None = None,
) -> np.ndarray:
    """Least clearance (B,) of each of B robot states (B, 5) under u_first (B, 2) over one
    period (None: braking from the start), then braking to rest, for the nominal betas and
    both bounds; over `steps` periods (default: until the fastest of them rests)."""
    u_max, nominal = params.u_max_array, params.beta_nominal
    steps = _horizon_steps(state, params, period) if steps is None else steps
    # The three betas as one batch (3 B robots): one integration instead of three.
    betas = np.repeat(np.stack([nominal, nominal - params.dbeta_max, nominal + params.dbeta_max]), len(state), axis=0)
    x = np.tile(state, (3, 1))
    u_held = None if u_first is None else np.tile(u_first, (3, 1))
    points = [x[:, :2]]
    for k in range(steps):
        u = u_held if (k == 0 and u_held is not None) else braking_torques(x, nominal, period, u_max)
        dense = rk4_integrate(x, u, betas, period, SUBSTEPS)
        points += list(dense[..., :2])
        x = dense[-1]
    times = t + period / SUBSTEPS * np.arange(len(points))
    least = swept_clearance(obstacles, np.stack(points), times, np.tile(radii, 3))
    return least.reshape(3, len(state)).min(axis=0)


def fallback_options(state: np.ndarray, u: np.ndarray, params: RobotParams, period: float) -> np.ndarray:
    """One robot's torques (C, 2) to try when u (2,) fails at state (5,): braking, braking
    with u's turn, and GRID."""
    brake = braking_torques(state, params.beta_nominal, period, params.u_max_array)
    return np.vstack([brake, [brake[0], u[1]], GRID * params.u_max_array])


def options_clearance(
    state: np.ndarray,
    options: np.ndarray,
    obstacles: list[Obstacle],
    t: float,
    params: RobotParams,
    radius: float,
    period: float,
) -> np.ndarray:
    """`predicted_clearance` (C,) of one robot at state (5,) under each of options (C, 2)."""
    n = len(options)
    return predicted_clearance(np.repeat(state[None], n, 0), options, obstacles, t, params, np.full(n, radius), period)


def filter_inputs(
    state: np.ndarray,
    u: np.ndarray,
    obstacles: list[Obstacle],
    t: float,
    params: RobotParams,
    radii: np.ndarray,
    period: float,
) -> FilterResult:
    """The inputs to apply (Na, 2): u where it keeps CLEARANCE, else the nearest that does
    (or the clearest). state (Na, 5) at time t."""
    if not obstacles:
        return FilterResult(u, np.zeros(len(u), bool), np.full(len(u), np.inf))
    steps = _horizon_steps(state, params, period)  # the whole team's, as for every robot
    # First a lower bound of each robot's clearance: the clearance now less the farthest
    # the robot and the obstacles can travel over the prediction's horizon (braking never
    # raises |v|; the first period's torque is at most max(|u|, u_max) at the largest beta).
    # A robot it keeps CLEARANCE away would pass the dense prediction, which is skipped:
    # most robots, most of the time.
    horizon = steps * period
    accel = (params.beta_nominal[0] + params.dbeta_max[0]) * np.maximum(np.abs(u[:, 0]), params.u_max_array[0])
    travel = (np.abs(state[:, 3]) + accel * period) * horizon
    drift = max(float(np.linalg.norm(o.velocity)) for o in obstacles) * horizon
    candidate = clearance(obstacles, state[None, :, :2], np.array([t]), radii)[0] - travel - drift
    near = candidate <= CLEARANCE + 1e-9
    if near.any():
        candidate[near] = predicted_clearance(state[near], u[near], obstacles, t, params, radii[near], period, steps)
    unsafe = candidate < CLEARANCE
    out, clear = u.copy(), candidate.copy()
    u_max = params.u_max_array
    for i in np.flatnonzero(unsafe):
        options = fallback_options(state[i], u[i], params, period)
        c = options_clearance(state[i], options, obstacles, t, params, radii[i], period)
        distance = np.linalg.norm((options - u[i]) / u_max, axis=1)
        ok = c >= CLEARANCE
        best = int(np.argmin(np.where(ok, distance, np.inf))) if ok.any() else int(np.argmax(c))
        if ok.any() or c[best] > candidate[i]:
            out[i], clear[i] = options[best], c[best]
    intervened = np.any(out != u, axis=1)
    return FilterResult(out, intervened, clear)
