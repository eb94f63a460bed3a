"""Wheeled robot with torque inputs, docs/method.md section 1, equations (1)-(3).

State xi = [x, y, phi, v, omega], input u = [u1, u2] (N m):

    x' = v cos(phi)   y' = v sin(phi)   phi' = omega   v' = beta1 u1   omega' = beta2 u2

with beta1 = 1 / (b m), beta2 = l / (b I). Saturation (2): |u_j| <= u_j,max.
Uncertainty (3): the true beta_j = nominal_j + dbeta_j with |dbeta_j| <= dbeta_j,max.
All functions are vectorised over a leading robot axis.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

STATE_DIM = 5
INPUT_DIM = 2


@dataclass(frozen=True)
class RobotParams:
    """Physical parameters and limits shared by the team (paper Section 5 defaults)."""

    mass: float = 80.0
    inertia: float = 2.0
    wheel_radius: float = 0.075
    half_axle: float = 0.325
    u_max: tuple[float, float] = (2.0, 1.0)
    dbeta_frac: tuple[float, float] = (0.1, 0.1)
    """Bound on the parameter error as a fraction of the nominal beta_j (3)."""
    radius: float = 0.3
    """Body radius (m), for clearance."""

    @property
    def beta_nominal(self) -> np.ndarray:
        """[beta1, beta2] of (1), shape (2,)."""
        b = self.wheel_radius
        return np.array([1.0 / (b * self.mass), self.half_axle / (b * self.inertia)])

    @property
    def dbeta_max(self) -> np.ndarray:
        """[dbeta1,max, dbeta2,max] of (3), shape (2,)."""
        return self.beta_nominal * np.asarray(self.dbeta_frac)

    @property
    def u_max_array(self) -> np.ndarray:
        return np.asarray(self.u_max, dtype=float)


@dataclass(frozen=True)
class Team:
    """The robots' true parameters: beta = nominal + dbeta, per robot."""

    params: RobotParams
    dbeta: np.ndarray = field(repr=False)
    """True parameter errors, shape (Na, 2), each within +-dbeta_max."""

    @property
    def beta_true(self) -> np.ndarray:
        """Shape (Na, 2)."""
        return self.params.beta_nominal[None, :] + self.dbeta

    @staticmethod
    def draw(params: RobotParams, n_robots: int, rng: np.random.Generator) -> Team:
        """Parameter errors drawn uniformly within the bound (3)."""
        frac = rng.uniform(-1.0, 1.0, size=(n_robots, INPUT_DIM))
        return Team(params, frac * params.dbeta_max[None, :])


def dynamics(state: np.ndarray, u: np.ndarray, beta: np.ndarray) -> np.ndarray:
    """Right-hand side of (1). state (..., 5), u (..., 2), beta (..., 2) -> (..., 5)."""
    phi, v = state[..., 2], state[..., 3]
    # np.broadcast, not np.broadcast_shapes: the same shape at a third of the cost, and this
    # runs some 25,000 times in Example 1's 80 s (the plant, the team layer's futures).
    out = np.empty((*np.broadcast(phi, u[..., 0], beta[..., 0]).shape, 5))
    out[..., 0] = v * np.cos(phi)
    out[..., 1] = v * np.sin(phi)
    out[..., 2] = state[..., 4]
    out[..., 3:] = beta * u
    return out


def rk4_integrate(
    state: np.ndarray, u: np.ndarray, beta: np.ndarray, period: float | np.ndarray, substeps: int
) -> np.ndarray:
    """Integrate (1) over one sampling period with u held (zero-order hold).

    Returns the states at every substep end, shape (substeps, ..., 5); the last is
    the state at t + period. period may be an array (..., 1): each state its own span.
    """
    h = period / substeps
    out = np.empty((substeps, *state.shape))
    x = state
    for s in range(substeps):
        k1 = dynamics(x, u, beta)
        k2 = dynamics(x + 0.5 * h * k1, u, beta)
        k3 = dynamics(x + 0.5 * h * k2, u, beta)
        k4 = dynamics(x + h * k3, u, beta)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        out[s] = x
    return out


def euler_integrate(state: np.ndarray, u: np.ndarray, beta: np.ndarray, period: float, substeps: int) -> np.ndarray:
    """One step of the paper's discrete model (4) with the true parameters: x(k+1) =
    x + T f(x, u), u held. Returns the states at every substep end (substeps, ..., 5), on the
    straight line the step makes (its positions move along the heading at k at the speed at
    k, so that line is the path, and collision checks on it are exact)."""
    step = period * dynamics(state, u, beta)
    fraction = (np.arange(1, substeps + 1) / substeps).reshape(-1, *([1] * step.ndim))
    return state + fraction * step


PLANTS = ("continuous", "euler")
"""How the robots move over a period (`[simulation] plant`): "continuous", the model (1)
integrated with RK4 (`rk4_integrate`); "euler", the paper's discrete model (4) itself
(`euler_integrate`), which is what the paper's figures show (its u2 does not chatter)."""


def saturate(u: np.ndarray, u_max: np.ndarray) -> np.ndarray:
    """Clip torques to the limits (2); the last guard before an input is applied."""
    return np.clip(u, -u_max, u_max)
