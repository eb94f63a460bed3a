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

Where (D) fails, it is explained only if the input bound (27e) binds on that step's first
move (the paper's Remark 5: only the first move is constrained, so the candidate at k + 1
that the proof shifts from k need not meet the bound) and the same step, from the same
error, with the bound lifted, meets (D). Any other failure is unexplained, and the verdict
fails with it: the check has to be able to fail (a shrunk certificate, scaled inputs).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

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
    explained: bool = False
    """The input bound binds at k and, lifted, the same step meets (D) (Remark 5)."""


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
    def summed(self) -> bool:
        """The theorem's inequality over the run."""
        return self.lhs <= self.j0 * (1 + 1e-6) + 1e-9

    @property
    def unexplained(self) -> tuple[StepFailure, ...]:
        return tuple(f for f in self.failures if not f.explained)

    @property
    def holds(self) -> bool:
        """The verdict: no fallback, the summed inequality, and (D) at every step but those
        the input bound explains (Remark 5)."""
        return self.fallbacks == 0 and self.summed and not self.unexplained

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
    errors: np.ndarray
    """e~(k) at every sample, (steps + 1, Na, 5)."""


Disturbance = Callable[[int, ControlDecision, TeamController], np.ndarray]
"""w(k) (Na, 2) from the sample, the controller's decision and the controller."""
Alteration = Callable[[ControlDecision], ControlDecision]
"""What is done to each decision before it is used: a controller the theorem does not cover
(scaled inputs, a shrunk certificate), to show that the check fails for it."""


@dataclass(frozen=True)
class LpvStep:
    """One sample k on the LPV model: the decision and what (D) is made of."""

    decision: ControlDecision
    j_star: float
    z2: float
    w2: float
    next_error: np.ndarray


def lpv_step(
    scenario: Scenario, ctl: TeamController, k: int, e: np.ndarray, disturbance: Disturbance, alter: Alteration
) -> LpvStep:
    """The controller at sample k from shifted errors e (Na, 5), and the model (4) one step on."""
    sc, f, w = scenario, scenario.formation, scenario.weights
    times = (k + np.arange(sc.controller.lookahead + 1)) * sc.period
    ahead, rates = place_states(sc.reference, f.places, times, f.rotate_with_heading)
    d = alter(ctl.decide(e, ahead, rates[0] / sc.params.beta_nominal, w))
    u, dist = d.u_tilde, disturbance(k, d, ctl)
    stacked = stack_eta_sigma(e)
    nxt = np.empty_like(e)
    for i in range(sc.n_robots):
        a = a_matrix(sc.period, ahead[0, i, 3], ahead[0, i, 2], e[i, 2])
        nxt[i] = a @ e[i] + ctl.b2 @ u[i] + ctl.b1 @ dist[i]
    return LpvStep(
        decision=d,
        j_star=float(sum(r.alpha1 + r.alpha2 for r in d.results if r.ok)),
        z2=float(stacked @ f.qf(w.q1, w.q2) @ stacked + w.q3 * np.sum(u**2)),
        w2=float(w.gamma**2 * w.r * np.sum(dist**2)),
        next_error=nxt,
    )


def _unaltered(d: ControlDecision) -> ControlDecision:
    return d


def altered(shrink: float | None = None, input_gain: float | None = None) -> Alteration:
    """Each certificate's alpha2 and Z times `shrink` (P = alpha2 Z^-1, hence w*, unchanged;
    J* smaller than Lemma 1 gives), and the SDP's inputs times `input_gain`: a controller
    the theorem does not cover unless both are 1 (or None)."""

    def alter(d: ControlDecision) -> ControlDecision:
        if shrink is not None:
            d = replace(d, results=[replace(r, alpha2=shrink * r.alpha2, z=shrink * r.z) for r in d.results])
        if input_gain is not None:
            d = replace(d, u_tilde=input_gain * d.u_tilde)
        return d

    return alter


def lpv_closed_loop(
    scenario: Scenario, steps: int, e0: np.ndarray, disturbance: Disturbance, alter: Alteration = _unaltered
) -> LpvRun:
    """The controller on the LPV model (4) for `steps` samples from shifted errors e0 (Na, 5)."""
    sc = scenario
    ctl = TeamController(sc.params, sc.formation, sc.period, sc.controller)
    errors, taken = [np.array(e0, float)], []
    try:
        for k in range(steps):
            taken.append(lpv_step(sc, ctl, k, errors[-1], disturbance, alter))
            errors.append(taken[-1].next_error)
    finally:
        ctl.close()
    return LpvRun(
        np.array([s.j_star for s in taken]),
        np.array([s.z2 for s in taken]),
        np.array([s.w2 for s in taken]),
        [_binding(s.decision) for s in taken],
        sum(int(np.sum(s.decision.fallback)) for s in taken),
        float(np.linalg.norm(errors[-1])),
        np.array(errors),
    )


def _binding(d: ControlDecision) -> str:
    """What may make (D) fail at this sample: a fallback, the input bound, or nothing."""
    if d.fallback.any():
        return "a robot fell back"
    for r, data in zip(d.results, d.inputs, strict=True):
        # A bound the solver meets holds to ~1e-7 at unit error scale: 1e-5 relative is "at it".
        tol = 1e-5 * max(1.0, float(np.abs(np.concatenate([data.lo, data.hi])).max()))
        if np.any((np.abs(r.u - data.lo) <= tol) | (np.abs(r.u - data.hi) <= tol)):
            return "the input bound (27e) binds on the first move (Remark 5)"
    return ""


def decrease_excess(j_now: float, j_next: float, z2: float, w2: float) -> float:
    """(D)'s excess J*(k+1) - J*(k) + |z(k)|^2 - gamma^2 r |w(k)|^2 (> 0: it fails)."""
    return j_next - j_now + z2 - w2


def lifted_excess(
    scenario: Scenario, k: int, e: np.ndarray, disturbance: Disturbance, alter: Alteration
) -> tuple[float, float]:
    """(D) at sample k from the same error e with the input bound (27e) lifted: its excess
    and J*(k) of that problem (the test of Remark 5's explanation)."""
    sc = replace(scenario, controller=replace(scenario.controller, input_bound=False))
    ctl = TeamController(sc.params, sc.formation, sc.period, sc.controller)
    try:
        now = lpv_step(sc, ctl, k, e, disturbance, alter)
        later = lpv_step(sc, ctl, k + 1, now.next_error, disturbance, alter)
    finally:
        ctl.close()
    return decrease_excess(now.j_star, later.j_star, now.z2, now.w2), now.j_star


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
    alter: Alteration = _unaltered,
) -> TheoremCheck:
    """Run the controller on the LPV model for `steps` samples from the scenario's initial
    errors, with w = w_scale w* (29) per robot, or (random_w) w uniform in
    [-w_scale, w_scale]^2, and check (D) at every sample (see the module's docstring).
    alter changes each decision before it is used: anything but the identity is a
    controller the theorem does not cover (to show the check fails)."""
    sc, f = scenario, scenario.formation
    places = place_states(sc.reference, f.places, np.zeros(1), f.rotate_with_heading)[0][0]
    # Drawn at once, so that a step checked again (with the bound lifted) sees the same w.
    draws = np.random.default_rng(seed).uniform(-w_scale, w_scale, size=(steps + 1, sc.n_robots, 2))

    def uniform(k: int, d: ControlDecision, ctl: TeamController) -> np.ndarray:
        return draws[k]

    disturbance = uniform if random_w else worst_case(w_scale, sc.weights)
    run = lpv_closed_loop(sc, steps, shifted_error(sc.initial_states, places), disturbance, alter)
    j, failures = run.j_star, []
    for k in range(len(j) - 1):
        excess = decrease_excess(j[k], j[k + 1], run.z2[k], run.w2[k])
        if excess <= DECREASE_TOL * j[k] + 1e-12:
            continue
        share = float(excess / j[k]) if j[k] > 0 else np.inf
        reason, explained = run.notes[k], False
        if "(27e)" in reason:
            lifted, j_lifted = lifted_excess(sc, k, run.errors[k], disturbance, alter)
            explained = lifted <= DECREASE_TOL * j_lifted + 1e-12
            verdict = "holds" if explained else f"still fails by {100 * lifted / max(j_lifted, 1e-300):.1f}% of J*(k)"
            reason += f"; with the bound lifted, (D) {verdict} at this step"
        failures.append(StepFailure(k, share, reason or "no bound binds and no robot fell back", explained))
    return TheoremCheck(
        float(run.z2.sum()), float(run.w2.sum()), float(j[0]), steps, run.fallbacks, run.final_error, tuple(failures)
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
