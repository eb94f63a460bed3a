"""Theorem 1 checked in simulation, on the discrete LPV error model itself (docs/method.md 5).

The plant here is the model the controller was designed for,

    e~_i(k+1) = A_i(theta_i(k)) e~_i(k) + B2 u~_i(k) + B1 w_i(k),

with theta_i = [v_place, phi_place, e~_i3]. Theorem 1 says that while the SDPs stay feasible

    sum_k |z(k)|^2 - gamma^2 r sum_k |w(k)|^2 <= J*(0),   z = [Qf^1/2 e~; sqrt(q3) u~],

where J*(k) = sum_i (alpha1_i + alpha2_i) is Lemma 1's bound on the team's optimal cost at
k. Its proof goes step by step,

    J*(k+1) - J*(k) <= -|z(k)|^2 + gamma^2 r |w(k)|^2,                          (D)

and that is checked at every sample too, since the sum alone is easily met: a random w
through the small B1 makes the right side large whatever the controller does. Here the
disturbance is by default the worst one, w = c w* of (29), each robot's own.

Where (D) fails, the step says why it may: at k = 0 the input bound (27e) of the first move
can bind (the paper's Remark 5: only the first move is constrained, so the cost-to-go of
the candidate at k + 1 is not bounded by the same problem), or a robot fell back.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from sim.controller import ControlDecision, TeamController, shifted_error
from sim.error_model import a_matrix
from sim.formation import stack_eta_sigma
from sim.reference import place_states
from sim.scenario import Scenario
from sim.sdp import Weights, worst_disturbance

DECREASE_TOL = 1e-6
"""Relative slack (of J*(k)) allowed in (D), for the solver's tolerance."""


@dataclass(frozen=True)
class StepFailure:
    k: int
    excess: float
    """J*(k+1) - J*(k) + |z(k)|^2 - gamma^2 r |w(k)|^2, as a fraction of J*(k)."""
    reason: str


@dataclass(frozen=True)
class TheoremCheck:
    z_energy: float
    """sum_k |z(k)|^2."""
    w_energy: float
    """gamma^2 r sum_k |w(k)|^2."""
    j0: float
    """J*(0) = sum_i (alpha1_i + alpha2_i) at k = 0."""
    steps: int
    fallbacks: int
    final_error: float
    """|e~| at the end."""
    failures: tuple[StepFailure, ...] = ()
    """Samples where the per-step decrease (D) does not hold."""

    @property
    def lhs(self) -> float:
        return self.z_energy - self.w_energy

    @property
    def holds(self) -> bool:
        """The theorem's inequality over the run (not (D) at every step: see `failures`)."""
        return self.fallbacks == 0 and self.lhs <= self.j0 * (1 + 1e-6) + 1e-9

    @property
    def ratio(self) -> float:
        """The measured H-infinity ratio sum|z|^2 / (gamma^2 r sum|w|^2 + J*(0)) (<= 1)."""
        return self.z_energy / (self.w_energy + self.j0)


@dataclass(frozen=True)
class LpvRun:
    """Per sample k of a run on the LPV model: J*(k), |z(k)|^2, gamma^2 r |w(k)|^2, why (D)
    may fail there, and the fallbacks; the final error."""

    j_star: np.ndarray
    z2: np.ndarray
    w2: np.ndarray
    notes: list[str]
    fallbacks: int
    final_error: float


Disturbance = Callable[[int, ControlDecision, TeamController], np.ndarray]
"""w(k) (Na, 2) from the sample, the controller's decision and the controller."""


def lpv_closed_loop(
    scenario: Scenario, steps: int, e0: np.ndarray, disturbance: Disturbance, input_gain: float = 1.0
) -> LpvRun:
    """The controller on the LPV model (4) for `steps` samples from shifted errors e0 (Na, 5)."""
    sc, f, w = scenario, scenario.formation, scenario.weights
    ctl = TeamController(sc.params, f, sc.period, sc.controller)
    qf = f.qf(w.q1, w.q2)
    e = np.array(e0, float)
    z_steps, w_steps, j_star, notes = [], [], [], []
    fallbacks = 0
    try:
        for k in range(steps):
            times = (k + np.arange(sc.controller.lookahead + 1)) * sc.period
            ahead, rates = place_states(sc.reference, f.places, times, f.rotate_with_heading)
            d = ctl.decide(e, ahead, rates[0] / sc.params.beta_nominal, w)
            j_star.append(float(sum(r.alpha1 + r.alpha2 for r in d.results if r.ok)))
            fallbacks += int(np.sum(d.fallback))
            u = input_gain * d.u_tilde
            dist = disturbance(k, d, ctl)
            stacked = stack_eta_sigma(e)
            z_steps.append(float(stacked @ qf @ stacked + w.q3 * np.sum(u**2)))
            w_steps.append(float(w.gamma**2 * w.r * np.sum(dist**2)))
            notes.append(_why(d, input_gain))
            nxt = np.empty_like(e)
            for i in range(sc.n_robots):
                a = a_matrix(sc.period, ahead[0, i, 3], ahead[0, i, 2], e[i, 2])
                nxt[i] = a @ e[i] + ctl.b2 @ u[i] + ctl.b1 @ dist[i]
            e = nxt
    finally:
        ctl.close()
    return LpvRun(np.array(j_star), np.array(z_steps), np.array(w_steps), notes, fallbacks, float(np.linalg.norm(e)))


def _why(d: ControlDecision, input_gain: float) -> str:
    """What may make (D) fail at this sample."""
    if input_gain != 1.0:
        return "not the SDP's input"
    if d.fallback.any():
        return "a robot fell back"
    for r, data in zip(d.results, d.inputs, strict=True):
        # A bound the solver meets holds to ~1e-7 at unit error scale: 1e-5 relative is "at it".
        tol = 1e-5 * max(1.0, float(np.abs(np.concatenate([data.lo, data.hi])).max()))
        if np.any((np.abs(r.u - data.lo) <= tol) | (np.abs(r.u - data.hi) <= tol)):
            return "the input bound (27e) binds on the first move (Remark 5)"
    return "unexplained"


def worst_case(scale: float, weights: Weights) -> Disturbance:
    """w = scale w* (29), each robot's own worst disturbance at this sample."""

    def w(k: int, d: ControlDecision, ctl: TeamController) -> np.ndarray:
        return np.array(
            [
                scale * worst_disturbance(r.p, ctl.b1, data.ae + ctl.b2 @ r.u, weights) if r.ok else np.zeros(2)
                for r, data in zip(d.results, d.inputs, strict=True)
            ]
        )

    return w


def check_theorem(
    scenario: Scenario,
    steps: int,
    w_scale: float = 1.0,
    seed: int = 0,
    *,
    random_w: bool = False,
    input_gain: float = 1.0,
) -> TheoremCheck:
    """Run the controller on the LPV model for `steps` samples from the scenario's initial
    errors, with w = w_scale w* (29) per robot, or (random_w) w uniform in
    [-w_scale, w_scale]^2. input_gain multiplies the SDP's input before it is applied:
    anything but 1 is a controller the theorem does not cover (to show the check fails)."""
    rng = np.random.default_rng(seed)
    sc, f = scenario, scenario.formation
    places = place_states(sc.reference, f.places, np.zeros(1), f.rotate_with_heading)[0][0]

    def uniform(k: int, d: ControlDecision, ctl: TeamController) -> np.ndarray:
        return rng.uniform(-w_scale, w_scale, size=(sc.n_robots, 2))

    run = lpv_closed_loop(
        sc,
        steps,
        shifted_error(sc.initial_states, places),
        uniform if random_w else worst_case(w_scale, sc.weights),
        input_gain,
    )
    j = run.j_star
    failures = tuple(
        StepFailure(k, float(excess / j[k]) if j[k] > 0 else np.inf, run.notes[k])
        for k in range(len(j) - 1)
        if (excess := j[k + 1] - j[k] + run.z2[k] - run.w2[k]) > DECREASE_TOL * j[k] + 1e-12
    )
    return TheoremCheck(
        float(run.z2.sum()), float(run.w2.sum()), float(j[0]), steps, run.fallbacks, run.final_error, failures
    )


def measured_gain(scenario: Scenario, steps: int = 40) -> tuple[float, float]:
    """A measured L2 gain of the closed loop from w to z, from rest on the reference
    (J*(0) = 0, so Theorem 1 bounds it by gamma sqrt(r)): the largest
    sqrt(sum|z|^2 / sum|w|^2) over a unit impulse in each of the leader's two channels
    and the worst-case feedback w = w* (29) after such an impulse. A lower bound on the
    true gain (a search, not an optimisation), printed beside gamma sqrt(r)."""
    n = scenario.n_robots
    g = scenario.weights.gamma * np.sqrt(scenario.weights.r)
    best = 0.0
    follow = worst_case(1.0, scenario.weights)
    for channel in (0, 1):

        def impulse(k: int, d: ControlDecision, ctl: TeamController, channel: int = channel) -> np.ndarray:
            w = np.zeros((n, 2))
            w[0, channel] = 1.0 if k == 0 else 0.0
            return w

        def chased(k: int, d: ControlDecision, ctl: TeamController, channel: int = channel) -> np.ndarray:
            return impulse(k, d, ctl) if k == 0 else follow(k, d, ctl)

        for disturbance in (impulse, chased):
            run = lpv_closed_loop(scenario, steps, np.zeros((n, 5)), disturbance)
            if run.w2.sum() > 0:
                # w2 holds gamma^2 r |w|^2: back to |w|^2 for the gain.
                best = max(best, float(np.sqrt(run.z2.sum() / (run.w2.sum() / g**2))))
    return best, float(g)
