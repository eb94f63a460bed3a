"""The distributed moving-horizon control law (32), docs/method.md sections 5 and 6 (Steps 2-5).

At every sample each robot i, knowing its own shifted error e~_i and its neighbours',
solves its SDP (27) (`sdp.RobotSdp`) and applies u_i = u_d + u_cei + u~_ei*(k|k). Here
each robot's desired state is its formation place (`reference.place_states`), so the
feedforward u_p = u_d + u_cei is that place's nominal torque and e~_i = xi_i - xi_place.

All robots are solved at once on a thread pool: a solve is almost all inside Clarabel,
which releases the GIL, so on 2 cores two SDPs run truly in parallel (1.9x measured).

[gap] Fallback. When robot i's SDP is infeasible or fails (a gamma too small for the
weights; a stopped reference, where v_d = 0 leaves the y-error uncontrollable, docs/method.md 2; a
heading error so large that Omega(k) holds an A with no control over the position), it
applies the nonlinear tracking law of `sim.tracking`, which drives it towards its place
from any heading, saturated to the limits. The step is flagged, and `diagnose` names the
constraint that failed (one more solve of the same SDP, only on failures). A robot is
never left with zero torque because its SDP cannot help it.
"""

from __future__ import annotations

import pickle
from collections.abc import Callable, Iterable
from concurrent.futures import Executor, ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import TypeVar

import numpy as np

from sim.error_model import a_matrix, b1_matrix, b2_matrix, polytope_vertices
from sim.formation import Formation, hbar
from sim.robot import RobotParams, saturate
from sim.sdp import WEIGHT_RANGES, SdpInput, SdpResult, Weights, compiled_sdp, solve_pickled_sdps
from sim.structured_sdp import Iterate
from sim.tracking import fallback_torques

T = TypeVar("T")
COVER_ROUNDS = 3
"""Solves at most, after the first, that widen a robot's Omega_i(k) to the plant's next
heading error (`TeamController.decide`); one was enough in every case measured."""
GAMMA_LARGE = WEIGHT_RANGES["gamma"][1]
"""The diagnosis's gamma -> inf: at 1e3 the disturbance terms of (27c)-(27d) are ~1e-6."""


@dataclass(frozen=True)
class ControllerSettings:
    lookahead: int = 1
    """Samples ahead whose reference the polytope Omega_i(k) covers. One is what the
    proof of Theorem 1 uses: the candidate at k + 1 (the gain found at k) needs A(k + 1)
    in Omega_i(k). More samples enclose more of the future, at more vertices."""
    e3_margin: float = 0.1
    """rad: Omega_i(k) covers e3 from min(e3, e3 + T e5, 0) - margin to max(...) + margin
    (`heading_error_range`)."""
    workers: int = 2
    """Cores solving the robots' SDPs concurrently (1: one after another; up to twice as
    many robots get a thread each, see TeamController); with an
    executor of the caller's (a cluster), the number of tasks each sample's SDPs are
    split into."""
    safety_filter: bool = True
    """Check every input against the obstacles before it is applied (`sim.safety`)."""
    keep_apart: bool = True
    """Keep every pair of robots apart, and let a robot with another in its way pass it on
    its right (`sim.separation`)."""
    solver: str = "structured"
    """Who solves the SDPs: "structured" (`sim.structured_sdp`; Clarabel solves every
    instance it does not finish or whose certificate fails the eigenvalue check), or
    "clarabel" alone (`sim.sdp.SOLVERS`). The two agree to the solvers' tolerances, but the
    team layer's choices are sensitive to such differences: with the structured solver one
    of the 58 random set-ups (seed 29) is in place 20.5 s after its reference's arrival,
    where Clarabel's is within 10 s, a liveness fragility of the team layer (issue 22)."""
    cover_plant_turn: bool = True
    """Solve a robot's SDP again, over a wider Omega_i(k), where its input would turn it out
    of its Omega within the step (`next_heading_errors`): Theorem 1's proof needs
    A(theta(k + 1)) in Omega_i(k) for the plant's next state, not the Euler model's. About
    1% more solves on the random set-ups, all still safe, arriving as without it (issue
    22)."""
    kind: str = "paper"
    """Which controller decides the inputs: the paper's robust law (32), or a baseline to
    compare it with (`sim.controllers.CONTROLLERS`). The team layer and the obstacle filter
    apply to every one alike."""
    model: str = "euler"
    """The error model of the SDP: the paper's (4), or "hold" (`sim.error_model.CONTROLLER_MODELS`)."""
    input_bound: bool = True
    """(27e) in the SDP. Only `sim.theorem` lifts it, to test Remark 5's explanation of a
    per-step failure."""


@dataclass(frozen=True)
class ControlDecision:
    """One sample's inputs for the team. Shapes: (Na, 2) arrays, (Na,) flags."""

    u: np.ndarray
    """Torques applied over the coming period, within the limits."""
    u_tilde: np.ndarray
    """The shifted inputs u~_ei actually used (SDP solution or fallback)."""
    fallback: np.ndarray
    inputs: list[SdpInput]
    """The SDPs solved (one per robot; empty for a controller that solves none)."""
    results: list[SdpResult]
    reasons: tuple[str, ...]
    """Per robot: why its SDP (or the controller's own law) gave no input ('' when it did),
    see `diagnose`."""
    certificate_margin: np.ndarray | None = None
    """Per robot, the least eigenvalue of (27a)-(27d) and slack of (27e) at unit error scale
    (`sim.sdp.lmi_margins`; NaN on the fallback law): below -LMI_TOLERANCE, the solver's
    certificate misses the tolerance, and the log says so."""

    @classmethod
    def of_law(
        cls, u: np.ndarray, u_place: np.ndarray, fallback: np.ndarray | None = None, reasons: tuple[str, ...] = ()
    ) -> ControlDecision:
        """The decision of a controller that solves no SDP (a baseline): torques u (Na, 2)
        within the limits, the places' nominal torques u_place; which robots it gave up on
        (the fallback law's input in u) and why."""
        n = len(u)
        return cls(
            u=u,
            u_tilde=u - u_place,
            fallback=np.zeros(n, bool) if fallback is None else fallback,
            inputs=[],
            results=[],
            reasons=reasons or ("",) * n,
            certificate_margin=np.full(n, np.nan),
        )


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def solved(result: SdpResult) -> bool:
    """Whether a solve of (27) gives an input the law (32) can use."""
    return result.ok and bool(np.all(np.isfinite(result.u)))


def heading_error_range(e_tilde: np.ndarray, period: float, margin: float) -> np.ndarray:
    """Per robot, the heading errors Omega_i(k) covers first, (Na, 2): e3 now, the LPV model's
    e3(k+1) = e3 + T e5, and 0, widened by `margin` on each side (the proof of Theorem 1
    needs A(theta(k)) and A(theta(k + 1)) in Omega_i(k)). The plant's own e3(k+1) is covered
    afterwards, with the input solved for (`TeamController.decide`, `next_heading_errors`)."""
    e3, e5 = e_tilde[:, 2], e_tilde[:, 4]
    e3_next = e3 + period * e5
    lo = np.minimum.reduce([e3, e3_next, np.zeros_like(e3)]) - margin
    hi = np.maximum.reduce([e3, e3_next, np.zeros_like(e3)]) + margin
    return np.stack([lo, hi], axis=1)


def next_heading_errors(
    e_tilde: np.ndarray, places_ahead: np.ndarray, u2: np.ndarray, period: float, beta2_box: tuple[float, float]
) -> np.ndarray:
    """Per robot, the interval of e3(k + 1) the plant (1) reaches with the torque u2 (Na,)
    held over the period, for every beta2 in its box (3), (Na, 2):
    phi + T omega + (T^2/2) beta2 u2 - phi_place(k + 1), exactly (omega' = beta2 u2).

    **[reading]** The paper's (4) is an Euler step, which leaves out the turn
    (T^2/2) beta2 u2 within the step (up to 0.29 rad at T = 0.5 s). Omega_i(k) built from
    the Euler prediction alone missed the plant's e3(k+1) once in Example 1 (k = 0,
    robot 3: 0.129 rad against a range ending at 0.100). Widening every Omega by the
    worst turn the torque limit allows changed the closed loop everywhere (a turned-round
    robot converged slower), so only a robot whose solved input would leave its Omega is
    solved again, over the range that covers it (`TeamController.decide`)."""
    place_now, place_next = places_ahead[0], places_ahead[1]
    e3, e5 = e_tilde[:, 2], e_tilde[:, 4]
    euler = e3 + period * (place_now[:, 4] + e5) - wrap_angle(place_next[:, 2] - place_now[:, 2])
    turns = 0.5 * period**2 * np.outer(u2, beta2_box)
    return np.stack([euler + turns.min(axis=1), euler + turns.max(axis=1)], axis=1)


def shifted_error(state: np.ndarray, place: np.ndarray) -> np.ndarray:
    """e~_i = xi_i - xi_place with the heading error wrapped, (Na, 5)."""
    e = state - place
    e[:, 2] = wrap_angle(e[:, 2])
    return e


def balanced_batches(costs: list[float], n: int) -> list[list[int]]:
    """The indices of costs in n batches of near-equal total: the costliest first, each to
    the batch with least so far (and, of equal totals, fewest), each batch in order."""
    loads = [(0.0, 0, b) for b in range(n)]
    batches: list[list[int]] = [[] for _ in range(n)]
    for k in sorted(range(len(costs)), key=lambda k: -costs[k]):
        total, count, b = min(loads)
        loads[b] = (total + costs[k], count + 1, b)
        batches[b].append(k)
    return [sorted(b) for b in batches]


class TeamController:
    """Owns every robot's SDPs (one per vertex count, built on first use) and its gains."""

    def __init__(
        self,
        params: RobotParams,
        formation: Formation,
        period: float,
        settings: ControllerSettings = ControllerSettings(),
        executor: Executor | None = None,
    ) -> None:
        """executor: where the SDPs are solved instead of this process's threads (a Dask
        cluster's `Client.get_executor()`): the robots are sent in `settings.workers`
        batches to `sdp.solve_pickled_sdps`, and each worker keeps its compiled problems."""
        self.params, self.formation, self.period, self.settings = params, formation, period, settings
        self.b1 = b1_matrix(period, params.dbeta_max, settings.model)
        self.b2 = b2_matrix(period, params.beta_nominal, settings.model)
        self._executor = executor
        self._warm_starts: dict[int, tuple[int, Iterate]] = {}
        """Per robot, its vertex count and the structured solver's iterate of its last
        sample's solve, where its next starts (`RobotSdp.solve`): 0.6 of the iterations. Kept
        here, not by the solving threads or workers, so that which thread or worker solves a
        robot changes nothing."""
        self._solve_times: dict[int, float] = {}
        """Per robot, the time its last SDP took on the executor (to balance its batches)."""
        n = formation.n_robots
        # One thread per robot when there are at most twice as many robots as workers: the
        # solves release the GIL and share the cores, so 3 robots on 2 cores take 1.5 solve
        # times, not 2 rounds of them (Example 1's run: 6.75 -> 5.9 s). Beyond that, rounds
        # of `workers` waste little and more threads only switch more.
        threads = n if settings.workers > 1 and n <= 2 * settings.workers else min(settings.workers, n)
        self._pool = ThreadPoolExecutor(threads, thread_name_prefix="sdp") if threads > 1 else None

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def sdp_inputs(
        self,
        e_tilde: np.ndarray,
        places_ahead: np.ndarray,
        u_place: np.ndarray,
        weights: Weights,
        ranges: np.ndarray | None = None,
        robots: Iterable[int] | None = None,
    ) -> list[SdpInput]:
        """What each robot's SDP needs at this sample (of `robots`, default all).

        e_tilde (Na, 5); places_ahead (H + 1, Na, 5), the places from now on at the
        sample times; u_place (Na, 2), the places' nominal torques now; ranges (Na, 2),
        the heading errors each Omega_i(k) covers (default `heading_error_range`).
        """
        hb = hbar(self.formation, e_tilde, weights.q1, weights.q2)
        u_max = self.params.u_max_array
        if ranges is None:
            ranges = heading_error_range(e_tilde, self.period, self.settings.e3_margin)
        out = []
        for i in range(len(e_tilde)) if robots is None else robots:
            e, now = e_tilde[i], places_ahead[0, i]
            a = a_matrix(self.period, now[3], now[2], e[2])
            e3_range = (float(ranges[i, 0]), float(ranges[i, 1]))
            vertices = polytope_vertices(self.period, places_ahead[:, i, 3], np.unwrap(places_ahead[:, i, 2]), e3_range)
            lo, hi = (-u_max - u_place[i], u_max - u_place[i]) if self.settings.input_bound else (-np.inf, np.inf)
            out.append(SdpInput(hbar=float(hb[i]), ae=a @ e, vertices=vertices, lo=lo * np.ones(2), hi=hi * np.ones(2)))
        return out

    def solves(self, e_tilde: np.ndarray, places_ahead: np.ndarray, u_place: np.ndarray, weights: Weights) -> bool:
        """Whether every robot's SDP (27) solves at these weights (no fallback, no diagnosis)."""
        inputs = self.sdp_inputs(e_tilde, places_ahead, u_place, weights)
        q_i = self.formation.q_scalar(weights.q1, weights.q2)
        return all(solved(res) for res in self._solve_all(inputs, weights, q_i, list(range(len(inputs)))))

    def _solve_all(
        self, inputs: list[SdpInput], weights: Weights, q_i: float, robots: list[int], keep: bool = False
    ) -> list[SdpResult]:
        """The SDPs of inputs, those of `robots`, each started from its robot's warm start;
        keep: the new iterates become the robots' warm starts. Results without iterates.

        A robot with no start of its vertex count (the first sample, a new count) starts from
        the lowest-numbered robot's of that count; when none has one (and the solver is the
        structured one), that robot's SDP is solved first, alone, and the rest of that count
        start from it. The problems are at unit error scale and such an early iterate is well
        inside the cone: the first sample of 200 robots took 11 iterations (median) instead of
        21, 0.85 -> 0.51 s on 2 threads."""
        counts = [d.vertices.shape[0] for d in inputs]
        own = [self._warm_starts.get(i) for i in robots]
        starts = [w[1] if w is not None and w[0] == n else None for w, n in zip(own, counts, strict=True)]
        donors: dict[int, Iterate] = {}
        for i in sorted(self._warm_starts):
            donors.setdefault(*self._warm_starts[i])
        first: dict[int, int] = {}  # vertex count -> the robot solved ahead of the others
        if self.settings.solver == "structured":  # (Clarabel keeps no iterates)
            for k, n in enumerate(counts):
                if starts[k] is None and n not in donors:
                    first.setdefault(n, k)
        results: list[SdpResult | None] = [None] * len(inputs)
        ahead = list(first.values())
        for k, res in zip(ahead, self._solve_batch(ahead, robots, inputs, {}, weights, q_i), strict=True):
            results[k] = res
            if res.iterate is not None:
                donors[counts[k]] = res.iterate
        rest = [k for k in range(len(inputs)) if results[k] is None]
        rest_starts = {k: donors.get(counts[k]) if starts[k] is None else starts[k] for k in rest}
        for k, res in zip(rest, self._solve_batch(rest, robots, inputs, rest_starts, weights, q_i), strict=True):
            results[k] = res
        if keep:
            for i, n, res in zip(robots, counts, results, strict=True):
                if res.iterate is None:
                    self._warm_starts.pop(i, None)
                else:
                    self._warm_starts[i] = (n, res.iterate)
        return [res if res.iterate is None else replace(res, iterate=None) for res in results]

    def _solve_batch(
        self,
        ks: list[int],
        robots: list[int],
        inputs: list[SdpInput],
        starts: dict[int, Iterate | None],
        weights: Weights,
        q_i: float,
    ) -> list[SdpResult]:
        """The SDPs of inputs[k] for k in ks (robot robots[k]'s), each from starts.get(k), on
        the robots' threads or the executor."""
        if not ks:
            return []
        solver = self.settings.solver
        if self._executor is None:
            # Built here, once, not by two threads at a time.
            sdps = {n: compiled_sdp(self.b1, self.b2, n) for n in {inputs[k].vertices.shape[0] for k in ks}}
            return self._map(
                lambda k: sdps[inputs[k].vertices.shape[0]].solve(inputs[k], weights, q_i, solver, starts.get(k)), ks
            )
        # The sample waits for the slowest batch: balanced by each robot's last solve time (the
        # threads take the robots one at a time; halves in order left 30-55 ms of team200's
        # sample, a median, between its two batches). Which batch solves a robot changes
        # nothing in its result.
        parts = balanced_batches([self._solve_times.get(robots[k], 0.0) for k in ks], self.settings.workers)
        batches = [[ks[p] for p in part] for part in parts if part]
        work = [
            pickle.dumps((self.b1, self.b2, [inputs[k] for k in b], weights, q_i, solver, [starts.get(k) for k in b]))
            for b in batches
        ]
        solved: dict[int, SdpResult] = {}
        for b, batch in zip(batches, self._executor.map(solve_pickled_sdps, work), strict=True):
            for k, res in zip(b, pickle.loads(batch), strict=True):
                solved[k] = res
                self._solve_times[robots[k]] = res.solve_time
        return [solved[k] for k in ks]

    def diagnose(
        self, i: int, data: SdpInput, result: SdpResult, place: np.ndarray, e3: float, weights: Weights
    ) -> str:
        """Which constraint of (27) made robot i's SDP fail, in words.

        (27a) and (27b) can always be met (alpha1 and Z large: (27c)-(27d) are homogeneous
        in Z, Y, alpha2), so an infeasible SDP has crossed bounds (27e) or no gain for
        (27c)-(27d). Those two are told apart by solving again as gamma -> inf, where (27c)
        holds and B1 drops out of (27d): if that solves, the H-infinity level gamma is too
        small; if not, no gain stabilises Omega(k) at all."""
        if np.any(data.lo > data.hi):
            return "(27e): the place's feedforward torque is beyond the limit"
        q_i = self.formation.q_scalar(weights.q1, weights.q2)
        # Only feasibility is asked: Clarabel, which tells infeasibility apart (the structured
        # solver would spend its whole iteration cap on an infeasible instance first).
        relaxed = compiled_sdp(self.b1, self.b2, data.vertices.shape[0]).solve(
            data, replace(weights, gamma=GAMMA_LARGE), q_i, "clarabel"
        )
        if relaxed.ok:
            # The state as much as the weights: at the default weights a robot knocked far off
            # its place (a box dropped on the team) lands here, and "for these weights" alone
            # sent the user to retune what was fine (issue 23).
            return (
                f"(27c)-(27d): {result.status.split(':')[0]} at gamma = {weights.gamma:g}, "
                f"solved at gamma = {GAMMA_LARGE:g}: gamma too small for this robot's error now "
                f"(position error {float(np.hypot(*data.ae[:2])):.2f} m a sample on, heading error {e3:+.2f} rad)"
            )
        if abs(place[3]) < 1e-3:
            return "(27d): the reference is at rest (v_d = 0): the sideways error is not controllable"
        return (
            f"(27d): no gain meets (27d) over Omega(k), even as gamma -> inf (heading error {e3:+.2f} rad: a "
            "wide one leaves the position uncontrolled at some vertex; so do very large q1, q2)"
        )

    def decide(
        self, e_tilde: np.ndarray, places_ahead: np.ndarray, u_place: np.ndarray, weights: Weights
    ) -> ControlDecision:
        """Solve every robot's SDP and apply the law (32), with the fallback above."""
        q_i = self.formation.q_scalar(weights.q1, weights.q2)
        ranges = heading_error_range(e_tilde, self.period, self.settings.e3_margin)
        inputs = self.sdp_inputs(e_tilde, places_ahead, u_place, weights, ranges)
        n = len(inputs)
        results = self._solve_all(inputs, weights, q_i, list(range(n)), keep=True)
        beta2 = self.params.beta_nominal[1]
        beta2_box = (beta2 - self.params.dbeta_max[1], beta2 + self.params.dbeta_max[1])
        kept = np.zeros(n, dtype=bool)
        for _ in range(COVER_ROUNDS if self.settings.cover_plant_turn else 0):
            # The plant's next heading error in Omega_i(k) too (see next_heading_errors):
            # a robot whose input would leave it is solved again over a range that covers it.
            # A widened SDP that fails keeps the solution it had (and is not widened again).
            u, _ = self._law(inputs, results, u_place)
            reach = next_heading_errors(e_tilde, places_ahead, u[:, 1], self.period, beta2_box)
            ok = np.array([solved(res) for res in results])
            outside = ok & ~kept & ((reach[:, 0] < ranges[:, 0]) | (reach[:, 1] > ranges[:, 1]))
            if not outside.any():
                break
            wider = ranges.copy()
            wider[outside, 0] = np.minimum(ranges[outside, 0], reach[outside, 0] - self.settings.e3_margin)
            wider[outside, 1] = np.maximum(ranges[outside, 1], reach[outside, 1] + self.settings.e3_margin)
            again = np.flatnonzero(outside)
            widened = self.sdp_inputs(e_tilde, places_ahead, u_place, weights, wider, again)
            retried = self._solve_all(widened, weights, q_i, list(again))
            for i, data, res in zip(again, widened, retried, strict=True):
                if solved(res):
                    inputs[i], results[i], ranges[i] = data, res, wider[i]
                else:
                    kept[i] = True
        ok = np.array([solved(res) for res in results])
        fallback = ~ok
        u, u_tilde = self._law(inputs, results, u_place)
        reasons = [""] * n
        if fallback.any():
            u[fallback] = fallback_torques(
                self.params, self.period, places_ahead[0, fallback], e_tilde[fallback], u_place[fallback]
            )
            u_tilde[fallback] = u[fallback] - u_place[fallback]
            failed = np.flatnonzero(fallback)
            diagnoses = self._map(
                lambda i: self.diagnose(i, inputs[i], results[i], places_ahead[0, i], e_tilde[i, 2], weights), failed
            )
            for i, reason in zip(failed, diagnoses, strict=True):
                reasons[i] = reason
        # Each certificate was checked as it was solved (`RobotSdp.solve`), on the robots' pool.
        margins = np.array([res.certificate_margin if solved(res) else np.nan for res in results])
        return ControlDecision(
            u=u,
            u_tilde=u_tilde,
            fallback=fallback,
            inputs=inputs,
            results=results,
            reasons=tuple(reasons),
            certificate_margin=margins,
        )

    def _law(
        self, inputs: list[SdpInput], results: list[SdpResult], u_place: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The law (32) where an SDP solved: u = u_place + u~_e within the limits, and u~_e,
        each (Na, 2); a robot whose SDP failed has u~_e = 0 here (the fallback replaces it)."""
        u_tilde = np.zeros((len(inputs), 2))
        for i, (data, res) in enumerate(zip(inputs, results, strict=True)):
            if solved(res):
                u_tilde[i] = np.clip(res.u, data.lo, data.hi)
        return saturate(u_place + u_tilde, self.params.u_max_array), u_tilde

    def _map(self, fn: Callable[[int], T], items: Iterable[int]) -> list[T]:
        """fn over the robots, on the pool when there is one."""
        return [fn(i) for i in items] if self._pool is None else list(self._pool.map(fn, items))
