"""Theorem 1 checked in simulation, on the discrete LPV error model itself (SPEC 5).

The plant here is the model the controller was designed for,

    e~_i(k+1) = A_i(theta_i(k)) e~_i(k) + B2 u~_i(k) + B1 w_i(k),

with theta_i = [v_place, phi_place, e~_i3] and a bounded disturbance w. Theorem 1 says
that while the SDPs stay feasible

    sum_k |z(k)|^2 - gamma^2 r sum_k |w(k)|^2 <= J*(0),   z = [Qf^1/2 e~; sqrt(q3) u~],

where J*(0) is the team's optimal cost at k = 0; Lemma 1's SDP value sum_i (alpha1_i +
alpha2_i) is that cost's bound, and is what the check compares against.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.controller import TeamController, shifted_error
from sim.error_model import a_matrix
from sim.formation import stack_eta_sigma
from sim.reference import place_states
from sim.scenario import Scenario


@dataclass(frozen=True)
class TheoremCheck:
    z_energy: float
    """sum_k |z(k)|^2."""
    w_energy: float
    """gamma^2 r sum_k |w(k)|^2."""
    j0: float
    """sum_i (alpha1_i + alpha2_i) at k = 0."""
    steps: int
    fallbacks: int
    final_error: float
    """|e~| at the end."""

    @property
    def lhs(self) -> float:
        return self.z_energy - self.w_energy

    @property
    def holds(self) -> bool:
        return self.fallbacks == 0 and self.lhs <= self.j0 * (1 + 1e-6) + 1e-9

    @property
    def ratio(self) -> float:
        """The measured H-infinity ratio sum|z|^2 / (gamma^2 r sum|w|^2 + J*(0)) (<= 1)."""
        return self.z_energy / (self.w_energy + self.j0)


def check_theorem(scenario: Scenario, steps: int, w_amplitude: float, seed: int) -> TheoremCheck:
    """Run the controller on the LPV model for `steps` samples with w uniform in
    [-w_amplitude, w_amplitude]^2 per robot, from the scenario's initial errors."""
    rng = np.random.default_rng(seed)
    sc, f, w = scenario, scenario.formation, scenario.weights
    ctl = TeamController(sc.params, f, sc.period, sc.controller)
    qf = f.qf(w.q1, w.q2)
    try:
        places = place_states(sc.reference, f.places, np.zeros(1), f.rotate_with_heading)[0][0]
        e = shifted_error(sc.initial_states, places)
        z2 = w2 = j0 = 0.0
        fallbacks = 0
        for k in range(steps):
            times = (k + np.arange(sc.controller.lookahead + 1)) * sc.period
            ahead, rates = place_states(sc.reference, f.places, times, f.rotate_with_heading)
            u_place = rates[0] / sc.params.beta_nominal
            d = ctl.decide(e, ahead, u_place, w)
            if k == 0:
                j0 = float(sum(r.alpha1 + r.alpha2 for r in d.results))
            fallbacks += int(np.sum(d.fallback))
            dist = rng.uniform(-w_amplitude, w_amplitude, size=(sc.n_robots, 2))
            stacked = stack_eta_sigma(e)
            z2 += float(stacked @ qf @ stacked + w.q3 * np.sum(d.u_tilde**2))
            w2 += float(w.gamma**2 * w.r * np.sum(dist**2))
            nxt = np.empty_like(e)
            for i in range(sc.n_robots):
                a = a_matrix(sc.period, ahead[0, i, 3], ahead[0, i, 2], e[i, 2])
                nxt[i] = a @ e[i] + ctl.b2 @ d.u_tilde[i] + ctl.b1 @ dist[i]
            e = nxt
    finally:
        ctl.close()
    return TheoremCheck(z2, w2, j0, steps, fallbacks, float(np.linalg.norm(e)))
