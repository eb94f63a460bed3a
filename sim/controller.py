"""The distributed moving-horizon control law (32), SPEC sections 5 and 6 (Steps 2-5).

At every sample each robot i, knowing its own shifted error e~_i and its neighbours',
solves its SDP (27) (`sdp.RobotSdp`) and applies u_i = u_d + u_cei + u~_ei*(k|k). Here
each robot's desired state is its formation place (`reference.place_states`), so the
feedforward u_p = u_d + u_cei is that place's nominal torque and e~_i = xi_i - xi_place.

All robots are solved at once on a thread pool: Clarabel releases the GIL while it
solves, so on 2 cores two SDPs run truly in parallel.

[gap] Fallback. When robot i's SDP is infeasible or fails (a gamma far too small; a
stopped reference, where v_d = 0 leaves the y-error uncontrollable, SPEC 2), it applies
the feedback u~ = K_i e~ of its last successful solve (K = Y Z^-1), or u~ = 0 (pure
feedforward) before any success, clipped to the shifted bounds (27e); the step is
flagged. Either way the torque stays within its limits.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from sim.error_model import a_matrix, b1_matrix, b2_matrix, polytope_vertices
from sim.formation import Formation, hbar
from sim.robot import RobotParams, saturate
from sim.sdp import RobotSdp, SdpInput, SdpResult, Weights


@dataclass(frozen=True)
class ControllerSettings:
    lookahead: int = 1
    """Samples ahead whose reference the polytope Omega_i(k) covers. One is what the
    proof of Theorem 1 uses: the candidate at k + 1 (the gain found at k) needs A(k + 1)
    in Omega_i(k). More samples enclose more of the future, at more vertices."""
    e3_margin: float = 0.1
    """rad: Omega_i(k) covers e3 in [min(e3, 0) - margin, max(e3, 0) + margin]."""
    workers: int = 2
    """Threads solving the robots' SDPs concurrently (1: one after another)."""


@dataclass(frozen=True)
class ControlDecision:
    """One sample's inputs for the team. Shapes: (Na, 2) arrays, (Na,) flags."""

    u: np.ndarray
    """Torques applied over the coming period, within the limits."""
    u_tilde: np.ndarray
    """The shifted inputs u~_ei actually used (SDP solution or fallback)."""
    fallback: np.ndarray
    inputs: list[SdpInput]
    results: list[SdpResult]


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def shifted_error(state: np.ndarray, place: np.ndarray) -> np.ndarray:
    """e~_i = xi_i - xi_place with the heading error wrapped, (Na, 5)."""
    e = state - place
    e[:, 2] = wrap_angle(e[:, 2])
    return e


class TeamController:
    """Owns every robot's SDPs (one per vertex count, built on first use) and its gains."""

    def __init__(
        self,
        params: RobotParams,
        formation: Formation,
        period: float,
        settings: ControllerSettings = ControllerSettings(),
    ) -> None:
        self.params, self.formation, self.period, self.settings = params, formation, period, settings
        self.b1 = b1_matrix(period, params.dbeta_max)
        self.b2 = b2_matrix(period, params.beta_nominal)
        n = formation.n_robots
        self._sdps: list[dict[int, RobotSdp]] = [{} for _ in range(n)]
        self._gains: list[np.ndarray | None] = [None] * n
        workers = min(settings.workers, n)
        self._pool = ThreadPoolExecutor(workers, thread_name_prefix="sdp") if workers > 1 else None

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def sdp_inputs(
        self, e_tilde: np.ndarray, places_ahead: np.ndarray, u_place: np.ndarray, weights: Weights
    ) -> list[SdpInput]:
        """What each robot's SDP needs at this sample.

        e_tilde (Na, 5); places_ahead (H + 1, Na, 5), the places from now on at the
        sample times; u_place (Na, 2), the places' nominal torques now.
        """
        hb = hbar(self.formation, e_tilde, weights.q1, weights.q2)
        u_max = self.params.u_max_array
        margin = self.settings.e3_margin
        out = []
        for i, e in enumerate(e_tilde):
            now = places_ahead[0, i]
            a = a_matrix(self.period, now[3], now[2], e[2])
            e3_range = (min(e[2], 0.0) - margin, max(e[2], 0.0) + margin)
            vertices = polytope_vertices(self.period, places_ahead[:, i, 3], np.unwrap(places_ahead[:, i, 2]), e3_range)
            out.append(
                SdpInput(hbar=float(hb[i]), ae=a @ e, vertices=vertices, lo=-u_max - u_place[i], hi=u_max - u_place[i])
            )
        return out

    def _solve(self, i: int, data: SdpInput, weights: Weights, q_i: float) -> SdpResult:
        n_vertices = data.vertices.shape[0]
        sdp = self._sdps[i].get(n_vertices)
        if sdp is None:
            sdp = self._sdps[i][n_vertices] = RobotSdp(self.b1, self.b2, n_vertices)
        return sdp.solve(data, weights, q_i)

    def decide(
        self, e_tilde: np.ndarray, places_ahead: np.ndarray, u_place: np.ndarray, weights: Weights
    ) -> ControlDecision:
        """Solve every robot's SDP and apply the law (32), with the fallback above."""
        inputs = self.sdp_inputs(e_tilde, places_ahead, u_place, weights)
        q_i = self.formation.q_scalar(weights.q1, weights.q2)
        n = len(inputs)
        if self._pool is None:
            results = [self._solve(i, inputs[i], weights, q_i) for i in range(n)]
        else:
            results = list(self._pool.map(lambda i: self._solve(i, inputs[i], weights, q_i), range(n)))
        u_tilde = np.zeros((n, 2))
        fallback = np.zeros(n, dtype=bool)
        for i, (data, res) in enumerate(zip(inputs, results, strict=True)):
            if res.ok and np.all(np.isfinite(res.u)):
                u_tilde[i] = res.u
                gain = res.k
                if np.all(np.isfinite(gain)):
                    self._gains[i] = gain
            else:
                fallback[i] = True
                gain = self._gains[i]
                u_tilde[i] = gain @ e_tilde[i] if gain is not None else 0.0
            u_tilde[i] = np.clip(u_tilde[i], data.lo, data.hi)
        u = saturate(u_place + u_tilde, self.params.u_max_array)
        return ControlDecision(u=u, u_tilde=u_tilde, fallback=fallback, inputs=inputs, results=results)
