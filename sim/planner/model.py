"""Problem 3's model: the request, the plan, the nominal rollout and its derivatives, the
places' points and torques, and the regenerated reference a plan makes."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.obstacles import Obstacle
from sim.reference import Reference, rotation, turning_places
from sim.robot import rk4_integrate

OPTIMAL = "optimal"
"""A plan's status when every check passed (any other status says what failed)."""
STOPPING = "stopping"
"""The status of a plan that brakes the team to rest (`sim.avoidance.stopping_plan`)."""
PLAN_SUBSTEPS = 10
"""RK4 substeps per period of the nominal rollout (and of its dense check)."""


@dataclass(frozen=True)
class PlanRequest:
    """What the planner needs. Shapes: start (5,), places (Na, 2), radii (Na,)."""

    t0: float
    period: float
    steps: int
    """M."""
    start: np.ndarray
    base: Reference
    """The original reference: the plan ends on it at t0 + M T."""
    places: np.ndarray
    rotate: bool
    radii: np.ndarray
    margin: float
    obstacles: tuple[Obstacle, ...]
    beta: np.ndarray
    """Nominal [beta1, beta2]."""
    u_max: np.ndarray
    along_reference: bool = False
    """[reading] Hold the plan's heading and turn rate to the reference's, as (11a) does
    when its cos/sin are taken at the reference's heading: the team can then only slow,
    stop, back up and catch up along its path (the paper's Figure 4), never swerve."""
    routes: bool = True
    """The global stage first (`sim.routes`); False: the paper's MILP alone picks the faces."""
    lateral_limit: float = 0.0
    """m the plan may stray from the original reference across its heading, at every
    sample (0: no limit). [gap] The paper's Figure 4 passes its box shifted by at most
    1 m; without a bound a plan swerves as far as the obstacles allow."""
    max_nodes: int = 1000
    """Branch-and-bound nodes of the MILP: the planner's work limit, the same on any
    machine under any load (headless runs are deterministic)."""
    time_limit: float | None = None
    """s of wall clock, on top of the work limits; only for live runs (the server)."""


@dataclass(frozen=True)
class Plan:
    """A regenerated reference for the leader over [t0, t0 + M T] (or why there is none)."""

    status: str
    """OPTIMAL when every check passed, STOPPING for a stop; otherwise what failed."""
    t0: float
    period: float
    inputs: np.ndarray
    """u_d(k), (M, 2), within the limits."""
    states: np.ndarray
    """The nominal rollout at the samples, (M + 1, 5)."""
    dense_t: np.ndarray
    dense_states: np.ndarray
    """The rollout at every substep, (M S + 1, 5)."""
    beta: np.ndarray
    """The nominal betas of the rollout."""
    min_clearance: float = np.nan
    """Least distance from any robot's disc (at its place) to any obstacle, densely (nan:
    not checked, as for a stop)."""
    end_error: float = np.nan
    iterations: int = 0
    n_binaries: int = 0
    solve_time: float = 0.0
    """Wall time (s): reported, never used to decide anything in a headless run."""
    milp_time: float = 0.0
    milp_nodes: int = 0

    @property
    def ok(self) -> bool:
        return self.status == OPTIMAL

    @property
    def t_end(self) -> float:
        return self.t0 + self.period * (len(self.states) - 1)


def rollout(start: np.ndarray, inputs: np.ndarray, beta: np.ndarray, period: float) -> tuple[np.ndarray, np.ndarray]:
    """The nominal model (1) under piecewise-constant inputs, by RK4 on PLAN_SUBSTEPS
    substeps per period: samples (M+1, 5) and every substep (M S + 1, 5).

    Sequential in time, so written on Python floats: numpy's per-call overhead would
    dominate on a 5-vector. v and omega are exactly linear within a period."""
    h = period / PLAN_SUBSTEPS
    x, y, phi, v, w = (float(c) for c in start)
    dense = [(x, y, phi, v, w)]
    for u1, u2 in inputs:
        dv, dw = float(beta[0] * u1), float(beta[1] * u2)
        for _ in range(PLAN_SUBSTEPS):
            # RK4 on (x, y, phi) with v(t), omega(t) linear in t.
            v1, w1 = v, w
            v2, w2 = v + 0.5 * h * dv, w + 0.5 * h * dw
            v4, w4 = v + h * dv, w + h * dw
            p2 = phi + 0.5 * h * w1
            p3 = phi + 0.5 * h * w2
            p4 = phi + h * w2
            x += h / 6.0 * (v1 * math.cos(phi) + 2 * v2 * math.cos(p2) + 2 * v2 * math.cos(p3) + v4 * math.cos(p4))
            y += h / 6.0 * (v1 * math.sin(phi) + 2 * v2 * math.sin(p2) + 2 * v2 * math.sin(p3) + v4 * math.sin(p4))
            phi += h / 6.0 * (w1 + 4 * w2 + w4)
            v, w = v4, w4
            dense.append((x, y, phi, v, w))
    out = np.array(dense)
    return out[::PLAN_SUBSTEPS], out


def jacobians(xb: np.ndarray, ub: np.ndarray, beta: np.ndarray, period: float) -> tuple[np.ndarray, ...]:
    """F(xb_k, ub_k) and its Jacobians A_k (M, 5, 5), B_k (M, 5, 2) by central differences,
    all steps at once."""
    m = len(ub)
    h = 1e-6
    pert = np.concatenate([np.zeros((1, 7)), h * np.eye(7), -h * np.eye(7)])  # (15, 7)
    xs = xb[:, None, :] + pert[None, :, :5]
    us = ub[:, None, :] + pert[None, :, 5:]
    betas = np.broadcast_to(beta, (m, 15, 2))
    out = rk4_integrate(xs, us, betas, period, PLAN_SUBSTEPS)[-1]  # (M, 15, 5)
    jac = (out[:, 1:8] - out[:, 8:15]) / (2 * h)  # (M, 7, 5)
    f, a, b = out[:, 0], np.transpose(jac[:, :5], (0, 2, 1)), np.transpose(jac[:, 5:], (0, 2, 1))
    assert f.shape == (m, 5) and a.shape == (m, 5, 5) and b.shape == (m, 5, 2), (f.shape, a.shape, b.shape)
    return f, a, b


def place_points(states: np.ndarray, places: np.ndarray, rotate: bool) -> np.ndarray:
    """Each robot's place for leader states (..., 5) -> (..., Na, 2)."""
    if not rotate:
        return states[..., None, :2] + places
    return states[..., None, :2] + np.einsum("...ij,nj->...ni", rotation(states[..., 2]), places)


def place_torques(req: PlanRequest, states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """The nominal torques (..., Na, 2) each robot's place asks for at the samples, for
    leader states (..., 5) under inputs (..., 2) (constant over the period, so the
    reference's rate derivatives are zero). The leader's own, for world-frame offsets."""
    rates = inputs * req.beta
    if not req.rotate:
        return np.broadcast_to(inputs[..., None, :], (*inputs.shape[:-1], len(req.places), 2))
    return turning_places(states, rates, np.zeros_like(rates), req.places)[1] / req.beta


@dataclass(frozen=True)
class PlannedReference:
    """The regenerated reference: the plan over [t0, t_end), the original elsewhere.

    Inside the plan the state is exact: integrated from the sample under that period's
    input; the rates are beta * u_d(k), so u_d is the feedforward the robots get."""

    base: Reference
    plan: Plan

    def _split(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p = self.plan
        inside = (t >= p.t0) & (t < p.t_end)
        k = np.clip(((t[inside] - p.t0) / p.period).astype(int), 0, len(p.inputs) - 1)
        return inside, k, t[inside] - (p.t0 + k * p.period)

    def state(self, t: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, float))
        out = np.array(self.base.state(t), dtype=float)
        inside, k, frac = self._split(t)
        if inside.any():  # every time at once, each from its sample over its own fraction
            p = self.plan
            x0, u = p.states[k], p.inputs[k]
            moved = rk4_integrate(x0, u, np.broadcast_to(p.beta, u.shape), frac[:, None], 4)[-1]
            out[inside] = np.where(frac[:, None] > 0, moved, x0)
        return out

    def rates(self, t: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, float))
        out = np.array(self.base.rates(t), dtype=float)
        inside, k, _ = self._split(t)
        out[inside] = self.plan.inputs[k] * self.plan.beta
        return out

    def rate_derivatives(self, t: np.ndarray) -> np.ndarray:
        """Zero inside the plan: its inputs are constant over each period."""
        t = np.atleast_1d(np.asarray(t, float))
        out = np.array(self.base.rate_derivatives(t), dtype=float)
        out[self._split(t)[0]] = 0.0
        return out
