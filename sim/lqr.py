"""Baseline: a nominal LQR on the paper's error model (4), frozen at each sample.

At sample k robot i takes A = A(theta_i(k)) of (4) at its own place's (v_d, phi_d) and its
heading error, B = B2 with the nominal betas, and the infinite-horizon gain of
sum_k e^T Q_i e + q3 u~^T u~ with Q_i = q_i I5, the weights of the paper's cost (16)
without the disturbance (no B1, no gamma, no r): u = u_place + u~, u~ = -K e~, saturated.
What the robust law buys over the same model and weights without the uncertainty.

[gap] With the reference at rest (v_d = 0) the sideways error is not stabilisable and the
Riccati equation has no stabilising solution: that robot takes the fallback law of
`sim.tracking`, as the paper's controller does, flagged with the reason.
"""

from __future__ import annotations

from concurrent.futures import Executor

import numpy as np
from scipy.linalg import solve_discrete_are

from sim.controller import ControlDecision, ControllerSettings
from sim.error_model import a_matrix, b2_matrix
from sim.formation import Formation
from sim.robot import RobotParams, saturate
from sim.sdp import Weights
from sim.tracking import fallback_torques

UNSTABILISABLE = "LQR: no stabilising Riccati solution (the reference at rest leaves the sideways error uncontrollable)"


def lqr_gain(a: np.ndarray, b: np.ndarray, q: float, r: float) -> np.ndarray | None:
    """K (2, 5) of the discrete infinite-horizon LQR, or None where no stabilising one exists."""
    try:
        p = solve_discrete_are(a, b, q * np.eye(5), r * np.eye(2))
    except (np.linalg.LinAlgError, ValueError):
        return None
    k = np.linalg.solve(r * np.eye(2) + b.T @ p @ b, b.T @ p @ a)
    stable = np.all(np.isfinite(k)) and np.max(np.abs(np.linalg.eigvals(a - b @ k))) < 1.0 - 1e-9
    return k if stable else None


class LqrController:
    def __init__(
        self,
        params: RobotParams,
        formation: Formation,
        period: float,
        settings: ControllerSettings | None = None,
        executor: Executor | None = None,
    ) -> None:
        self.params, self.formation, self.period = params, formation, period
        self.b2 = b2_matrix(period, params.beta_nominal)

    def gains(self, e_tilde: np.ndarray, places_ahead: np.ndarray, weights: Weights) -> list[np.ndarray | None]:
        q = self.formation.q_scalar(weights.q1, weights.q2)
        return [
            lqr_gain(a_matrix(self.period, place[3], place[2], e[2]), self.b2, q, weights.q3)
            for e, place in zip(e_tilde, places_ahead[0], strict=True)
        ]

    def decide(
        self, e_tilde: np.ndarray, places_ahead: np.ndarray, u_place: np.ndarray, weights: Weights
    ) -> ControlDecision:
        gains = self.gains(e_tilde, places_ahead, weights)
        fallback = np.array([k is None for k in gains])
        u_tilde = np.array([np.zeros(2) if k is None else -k @ e for k, e in zip(gains, e_tilde, strict=True)])
        u_max = self.params.u_max_array
        u = saturate(u_place + u_tilde, u_max)
        if fallback.any():
            place = places_ahead[0, fallback]
            u[fallback] = fallback_torques(self.params, self.period, place, e_tilde[fallback], u_place[fallback])
        reasons = tuple(UNSTABILISABLE if f else "" for f in fallback)
        return ControlDecision.of_law(u, u_place, fallback, reasons)

    def solves(self, e_tilde: np.ndarray, places_ahead: np.ndarray, u_place: np.ndarray, weights: Weights) -> bool:
        return all(k is not None for k in self.gains(e_tilde, places_ahead, weights))

    def close(self) -> None:
        pass
