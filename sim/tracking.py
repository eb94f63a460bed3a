"""A nonlinear tracking law for the robot model (1): the controller's fallback, the planner's
first guess, not the paper's method.

[gap] docs/method.md 2 notes that the SDP (27) can be infeasible (a stopped reference, a heading
error so large that Omega(k) holds an A with no control over the position, a gamma too
small for the weights); the paper says nothing of what a robot does then. A robot must
still be driven towards its place within its limits, so it falls back on the classical
law of Kanayama et al. (1990), defined for any heading error: with the errors in the
robot's frame (x_e ahead, y_e to the left, th_e = phi_d - phi),

    v_c = v_d cos th_e + KX x_e
    w_c = w_d + s (KY y_e) + |s| KTH sin th_e,   s = v_d, or +-SLOW_SPEED min(|p_d - p|, 1)
                                                  while the reference is (almost) at rest,

and the velocity loop u = [v_d', w_d'] / beta + (GAIN / (T beta)) ([v_c, w_c] - [v, w]),
saturated. The slow-reference speed s keeps a robot that is off its resting place moving
towards it (forwards or backwards, whichever faces the place) instead of freezing.
"""

from __future__ import annotations

import numpy as np

from sim.robot import RobotParams

KX, KY, KTH = 0.5, 0.3, 1.0
"""Kanayama's gains: along-track (1/s), cross-track (1/m^2), heading (1/m)."""
GAIN = 0.5
"""Fraction of the speed error the velocity loop removes in one period."""
SLOW_SPEED = 0.3
"""m/s per m of distance: the steering speed used while the reference is slower than this."""


def tracking_torques(
    state: np.ndarray,
    desired: np.ndarray,
    desired_rates: np.ndarray,
    beta: np.ndarray,
    period: float,
    u_max: np.ndarray,
) -> np.ndarray:
    """Torques (..., 2) within +-u_max that drive states (..., 5) towards desired states
    (..., 5) with rates [v_d', w_d'] (..., 2); beta (2,) or (..., 2)."""
    phi = state[..., 2]
    dx, dy = desired[..., 0] - state[..., 0], desired[..., 1] - state[..., 1]
    c, s = np.cos(phi), np.sin(phi)
    x_e, y_e = c * dx + s * dy, -s * dx + c * dy
    th_e = (desired[..., 2] - phi + np.pi) % (2 * np.pi) - np.pi
    v_d, w_d = desired[..., 3], desired[..., 4]
    slow = SLOW_SPEED * np.minimum(np.hypot(dx, dy), 1.0) * np.where(x_e < 0.0, -1.0, 1.0)
    steer = np.where(np.abs(v_d) >= SLOW_SPEED, v_d, np.where(np.abs(v_d) >= np.abs(slow), v_d, slow))
    v_c = v_d * np.cos(th_e) + KX * x_e
    w_c = w_d + steer * KY * y_e + np.abs(steer) * KTH * np.sin(th_e)
    speed_error = np.stack([v_c - state[..., 3], w_c - state[..., 4]], axis=-1)
    u = desired_rates / beta + GAIN * speed_error / (period * beta)
    return np.clip(u, -u_max, u_max)


def fallback_torques(
    params: RobotParams, period: float, place: np.ndarray, e_tilde: np.ndarray, u_place: np.ndarray
) -> np.ndarray:
    """`tracking_torques` for robots at place + e_tilde (places (N, 5), shifted errors (N, 5))
    whose places need the nominal torques u_place (N, 2): the fallback of every controller,
    and the Kanayama baseline's whole law."""
    beta = params.beta_nominal
    return tracking_torques(place + e_tilde, place, u_place * beta, beta, period, params.u_max_array)
