"""The closed loop, docs/method.md section 6: robots, reference, obstacles and weights, stepped by T.

Each step (Steps 3 and 5 of the paper's algorithm): measure the states, take each robot's
formation place along the current reference, let the controller decide the torques
(`sim.controllers`; the paper's solves each robot's SDP), hold them over the period and
integrate the true nonlinear model with RK4 on substeps. Weights, the reference and the
obstacles may be replaced between steps.
Headless runs are deterministic for a given scenario (its seed fixes any drawn
parameters; the planner is limited by work, not time), on any machine under any load.
"""

from __future__ import annotations

import copy
import time
from concurrent.futures import Executor
from dataclasses import dataclass, field, replace

import numpy as np

from sim.avoidance import Avoidance, Need, ReplanEvent
from sim.bands import Band, workable_band
from sim.controller import ControlDecision, shifted_error
from sim.controllers import CONTROLLERS, build_controller
from sim.formation import reshaped
from sim.obstacles import Obstacle, point_segment_distance, swept_clearance
from sim.planner import Plan
from sim.reference import Reference, place_states
from sim.robot import Team, euler_integrate, rk4_integrate
from sim.safety import filter_inputs
from sim.scenario import Scenario
from sim.sdp import WEIGHT_RANGES, Weights
from sim.separation import ApartResult, Steering, keep_apart, steer

TRAIL = 120
"""Samples of the places' recent path a robot rejoining its place may follow (`steer`)."""


def sample_index(times: list[float] | np.ndarray, t: float) -> int:
    """The last sample at or before t (the first when t is before them all)."""
    return max(int(np.searchsorted(np.asarray(times), t + 1e-9, side="right")) - 1, 0)


@dataclass(frozen=True)
class StepRecord:
    """What happened over one period [t, t + T). Shapes: Na robots, S substeps."""

    t: float
    state: np.ndarray
    """(Na, 5) at t."""
    place: np.ndarray
    """(Na, 5): each robot's desired state (its formation place) at t."""
    original: np.ndarray
    """(5,): the original (not regenerated) reference at t."""
    decision: ControlDecision
    u: np.ndarray
    """(Na, 2): the torques applied over the period (the controller's, or the safety
    filter's or the team layer's where they intervened)."""
    safety_intervention: np.ndarray
    """(Na,): where the safety filter replaced the controller's input."""
    giving_way: np.ndarray
    """(Na,): the robot each robot steered round on its right (-1: none), `sim.separation`."""
    apart_intervention: np.ndarray
    """(Na,): where the team layer replaced the input to keep the robot apart from others."""
    apart_blocked_by: np.ndarray
    """(Na,): for those, the robot it kept apart from (-1 otherwise)."""
    rejoining: np.ndarray
    """(Na,): robots following their place's path back to it after the layer held them."""
    weights: Weights
    dense_t: np.ndarray
    """(S,) substep end times in (t, t + T]."""
    dense_state: np.ndarray
    """(S, Na, 5)."""
    clearance: np.ndarray
    """(Na,): the least disc-to-obstacle distance over [t, t + T] (inf with no obstacle)."""
    separation: np.ndarray
    """(Na,): the least distance between the robot's disc and another robot's over
    [t, t + T] (inf alone); negative where they overlap."""
    robot_overlaps: tuple[tuple[int, int, float], ...]
    """(i, j, depth) for every pair of robots i < j whose discs overlapped over [t, t + T]."""
    wall_time: float
    layer_time: float = 0.0
    """s of wall_time spent in the team layer (`sim.separation`): the bench's figure."""
    control_time: float = 0.0
    """s of wall_time spent in the controller's `decide` (all robots' solves)."""
    controller: str = "paper"
    """Which controller decided (`[controller] kind`; it may change live)."""


def robot_separation(positions: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, tuple[tuple[int, int, float], ...]]:
    """Each robot's least disc-to-disc distance to another robot over a motion, in
    continuous time (positions (K, Na, 2), each robot moving straight between samples ->
    (Na,), inf alone), and every pair (i, j, depth), i < j, whose discs overlapped.

    **[gap]** The paper keeps robots apart only through the formation's offsets; a team
    that starts away from its places, or swaps sides, can drive one robot through another.
    That is reported as a collision, never silently. Between two samples the offset of
    robot j from robot i moves straight: the least centre distance is the origin's from a
    segment."""
    n = positions.shape[1]
    i, j = np.triu_indices(n, 1)
    # Only the pairs that can be a robot's least or overlap are followed through the motion:
    # those whose paths' boxes are nearer than either robot's nearest neighbour at the first
    # sample (a crowd's robots have many pairs, few of them near; 200 robots: 27 -> 4 ms).
    lo, hi = positions.min(axis=0), positions.max(axis=0)
    rr = radii[i] + radii[j]
    boxes = np.linalg.norm(np.maximum(np.maximum(lo[j] - hi[i], lo[i] - hi[j]), 0.0), axis=1) - rr
    at_start = np.full((n, n), np.inf)
    at_start[i, j] = at_start[j, i] = np.linalg.norm(positions[0, i] - positions[0, j], axis=1) - rr
    nearest = at_start.min(axis=1, initial=np.inf)
    follow = (boxes <= np.maximum(nearest[i], nearest[j])) | (boxes < 0.0)
    i, j = i[follow], j[follow]
    d = positions[:, i] - positions[:, j]  # (K, P, 2)
    ends = (d[:-1], d[1:]) if len(d) > 1 else (d, d)
    pair_gap = point_segment_distance(np.zeros(2), *ends).min(axis=0) - radii[i] - radii[j]
    gap = np.full((n, n), np.inf)
    gap[i, j] = gap[j, i] = pair_gap
    hit = np.flatnonzero(pair_gap < 0.0)
    overlaps = tuple((int(i[k]), int(j[k]), float(-pair_gap[k])) for k in hit)
    return gap.min(axis=1, initial=np.inf), overlaps


@dataclass
class Simulation:
    """Owns the team and steps it. What the server and the edge may use: `step`, `run`,
    `set_weights`, `set_reference`, `set_obstacles`, the Step 4 calls below, the read-only
    views and `view()`; the controller and avoidance inside are the engine's own."""

    scenario: Scenario
    max_records: int | None = None
    """Keep only the latest records (a long-running server); None keeps them all."""
    executor: Executor | None = None
    """Where the robots' SDPs are solved instead of this process's threads (a Dask
    cluster's executor, `formation-sim run --scheduler`); the results are the same."""
    live: bool = False
    """A run watched live (the server): the planner may also stop on its wall-clock
    time_limit. Headless runs never let the clock decide anything, so the same scenario
    gives the same log on any machine under any load."""
    team: Team = field(init=False)
    state: np.ndarray = field(init=False)
    k: int = field(init=False, default=0)
    weights: Weights = field(init=False)
    obstacles: list[Obstacle] = field(init=False)
    records: list[StepRecord] = field(init=False, default_factory=list)
    obstacle_history: list[tuple[float, tuple[Obstacle, ...]]] = field(init=False, default_factory=list)
    """Every set of obstacles the run has had, with the time it began: what a replay draws."""
    formation_history: list[tuple[float, str, float]] = field(init=False, default_factory=list)
    """Every change of the formation's shape: (t, shape, spacing)."""

    def __post_init__(self) -> None:
        sc = self.scenario
        rng = np.random.default_rng(sc.seed)
        if sc.param_error is None:
            self.team = Team.draw(sc.params, sc.n_robots, rng)
        else:
            self.team = Team(sc.params, sc.param_error * sc.params.dbeta_max[None, :])
        self.state = np.array(sc.initial_states, dtype=float)
        self.own_formation = sc.formation
        self.weights = sc.weights
        self.obstacles = list(sc.obstacles)
        self.obstacle_history = [(0.0, tuple(self.obstacles))]
        # The team layer's memory (`sim.separation`): who conflicted or was held at the last
        # sample, whom the obstacle filter braked, and who was steering for a point.
        self._engaged = self._braked = np.zeros(sc.n_robots, bool)
        self._steering = Steering.start(sc.n_robots)
        self.controller = build_controller(sc.params, sc.formation, sc.period, sc.controller, self.executor)
        self.avoidance = Avoidance(
            sc.planner, sc.params, sc.formation, sc.radii, sc.period, sc.reference, live=self.live
        )

    def close(self) -> None:
        self.controller.close()

    def __enter__(self) -> Simulation:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def reference(self) -> Reference:
        """The reference being followed: the original one, or a regenerated one."""
        return self.avoidance.current

    @property
    def t(self) -> float:
        return self.k * self.scenario.period

    def places_ahead(self, t: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """Places (steps + 1, Na, 5) and their nominal torques (steps + 1, Na, 2)."""
        sc = self.scenario
        times = t + sc.period * np.arange(steps + 1)
        xi, rates = place_states(self.reference, sc.formation.places, times, sc.formation.rotate_with_heading)
        return xi, rates / sc.params.beta_nominal

    def step(self, plan: bool = True) -> StepRecord:
        """One period. plan=False leaves Step 4 to the caller (a live loop that solves
        Problem 3 on a worker and adopts plans through `avoidance`)."""
        start = time.perf_counter()
        t = self.t
        for change in self.scenario.formation_changes:
            if t - self.scenario.period < change.t <= t + 1e-9:  # at the first sample at or after it
                self.set_formation(change.shape, change.spacing)
        sc = self.scenario
        if plan:
            self.avoidance.update(t, self.obstacles)  # Step 4: regenerate if an obstacle is near
        places, u_place = self.places_ahead(t, sc.controller.lookahead)
        e_tilde = shifted_error(self.state, places[0])
        tick = time.perf_counter()
        decision = self.controller.decide(e_tilde, places, u_place[0], self.weights)
        control = time.perf_counter() - tick
        n = sc.n_robots
        u, intervened = decision.u, np.zeros(n, bool)
        steering, apart = Steering.start(n), ApartResult.untouched(u)
        tick = time.perf_counter()
        if sc.controller.keep_apart:
            trail = np.stack([r.place[:, :2] for r in self.records[-TRAIL:]] + [places[0][:, :2]])
            last = (self._steering, self._engaged, self._braked)
            u, steering = steer(
                self.state, places[0], trail, u, sc.radii, sc.params, sc.period, *last, self.obstacles, t
            )
        layer = time.perf_counter() - tick
        if sc.controller.safety_filter:
            checked = filter_inputs(self.state, u, self.obstacles, t, sc.params, sc.radii, sc.period)
            u, intervened = checked.u, checked.intervened
        tick = time.perf_counter()
        if sc.controller.keep_apart:
            obstacles = self.obstacles if sc.controller.safety_filter else []
            apart = keep_apart(self.state, u, sc.params, sc.radii, sc.period, obstacles, t)
            u = apart.u
            self._steering, self._engaged, self._braked = steering, apart.conflicted | apart.held, intervened
        layer += time.perf_counter() - tick
        # [reading] "euler" is the paper's model (4) as the plant; the safety layers still
        # predict on (1), which it follows to O(T^2): its collisions are counted all the same.
        integrate = euler_integrate if sc.plant == "euler" else rk4_integrate
        dense = integrate(self.state, u, self.team.beta_true, sc.period, sc.substeps)
        dense_t = t + sc.period * np.arange(1, sc.substeps + 1) / sc.substeps
        positions = np.concatenate([self.state[None, :, :2], dense[:, :, :2]])
        times = np.concatenate([[t], dense_t])
        clear = swept_clearance(self.obstacles, positions, times, sc.radii)
        separation, overlaps = robot_separation(positions, sc.radii)
        record = StepRecord(
            t=t,
            state=self.state.copy(),
            place=places[0],
            original=self.avoidance.base.state(np.array([t]))[0],
            decision=decision,
            u=u,
            safety_intervention=intervened,
            giving_way=steering.giving_way,
            apart_intervention=apart.held,
            apart_blocked_by=apart.blocked_by,
            rejoining=steering.rejoining,
            weights=self.weights,
            dense_t=dense_t,
            dense_state=dense,
            clearance=clear,
            separation=separation,
            robot_overlaps=overlaps,
            wall_time=time.perf_counter() - start,
            layer_time=layer,
            control_time=control,
            controller=sc.controller.kind,
        )
        self.records.append(record)
        if self.max_records is not None and len(self.records) > self.max_records:
            del self.records[: len(self.records) - self.max_records]
            self.avoidance.trim(self.max_records)
            # The obstacle sets go with them, but for the one in force at the first kept record.
            kept = sample_index([t for t, _ in self.obstacle_history], self.records[0].t)
            del self.obstacle_history[:kept]
        self.state = dense[-1]
        self.k += 1
        return record

    def weight_band(self, name: str) -> Band | None:
        """Where weight `name` (q1, q2, q3, r, gamma) can go with every robot's SDP (27)
        still solving at the present state, the other weights as they are (sim.bands)."""
        places, u_place = self.places_ahead(self.t, self.scenario.controller.lookahead)
        e_tilde = shifted_error(self.state, places[0])
        lo, hi = WEIGHT_RANGES[name]

        def solves(value: float) -> bool:
            return self.controller.solves(e_tilde, places, u_place[0], replace(self.weights, **{name: value}))

        return workable_band(solves, float(getattr(self.weights, name)), lo, hi)

    def view(self) -> Simulation:
        """A copy that later steps leave as it is (records, events and plans copied, the
        rest shared and only read): logs are built from it off the thread that steps."""
        view = copy.copy(self)
        view.records, view.state, view.obstacles = list(self.records), self.state.copy(), list(self.obstacles)
        view.obstacle_history = list(self.obstacle_history)
        view.formation_history = list(self.formation_history)
        view.avoidance = copy.copy(self.avoidance)
        view.avoidance.events, view.avoidance.plans = list(self.avoidance.events), list(self.avoidance.plans)
        return view

    def run(self, duration: float | None = None) -> None:
        """Step until `duration` (default: the scenario's) of simulated time has passed, and at
        least once: a duration shorter than a period is one period (it once left no step to
        summarise, a traceback)."""
        end = self.scenario.duration if duration is None else self.t + duration
        self.step()
        while self.t < end - 1e-9:
            self.step()

    def set_weights(self, weights: Weights) -> None:
        self.weights = weights

    def set_reference(self, reference: Reference) -> None:
        """Replace the original reference (a regenerated one is dropped with it)."""
        self.avoidance.set_base(reference)

    def set_formation(self, shape: str, spacing: float) -> None:
        """Take one of `sim.formation.SHAPES` from now on (FormationError for a bad one): the
        places move, the graph stays; the team reconfigures from where it is, the team layer
        keeping the robots apart, and the planner looks at the new footprint."""
        formation = reshaped(self.own_formation, shape, spacing, self.scenario.radii)
        self.scenario = replace(self.scenario, formation=formation)
        self.controller.formation = self.avoidance.formation = formation
        self.avoidance.obstacles_changed()
        self.formation_history.append((self.t, shape, float(spacing)))

    def set_controller(self, kind: str) -> None:
        """Let another controller (`sim.controllers.CONTROLLERS`) decide from the next step on;
        KeyError for an unknown one. The team layer and the obstacle filter stay."""
        if kind not in CONTROLLERS:
            raise KeyError(kind)
        controller = replace(self.scenario.controller, kind=kind)
        sc = self.scenario
        built = build_controller(sc.params, sc.formation, sc.period, controller, self.executor)
        self.controller.close()
        self.controller, self.scenario = built, replace(sc, controller=controller)

    def set_obstacles(self, obstacles: list[Obstacle]) -> None:
        self.obstacles = list(obstacles)
        if self.obstacle_history and self.obstacle_history[-1][0] == self.t:
            self.obstacle_history.pop()  # changed twice at one time: the last one counts
        self.obstacle_history.append((self.t, tuple(self.obstacles)))
        self.avoidance.obstacles_changed()

    # -- Step 4 for a caller that solves Problem 3 elsewhere (a live loop, on a worker) --------
    def regeneration_due(self, lead: float) -> Need | None:
        """Whether a regeneration is due now, posed from where the team will be `lead` s
        ahead; solve it with `sim.avoidance.solve_need` (pure) and hand the answer to `adopt`."""
        return self.avoidance.need(self.t, self.obstacles, lead)

    def must_brake_before(self, need: Need, lead: float) -> bool:
        """The conflict is nearer than a plan made meanwhile could help: `brake` now."""
        return self.avoidance.must_brake_before(need, lead)

    def brake(self) -> None:
        self.avoidance.brake(self.t)

    def adopt(self, need: Need, plan: Plan) -> None:
        """The answer to `need`, now (at or after its t0)."""
        self.avoidance.adopt(self.t, need, plan)

    def regenerate_now(self) -> None:
        """Step 4 at once, on this thread (a paused live run that was just edited)."""
        self.avoidance.update(self.t, self.obstacles)

    # -- read-only views ------------------------------------------------------------------------
    @property
    def events(self) -> tuple[ReplanEvent, ...]:
        return tuple(self.avoidance.events)

    @property
    def plans_made(self) -> int:
        return len(self.avoidance.plans)

    @property
    def active_plan(self) -> Plan | None:
        """The regenerated reference's plan while one is followed (or a stop), else None."""
        return self.avoidance.plan

    @property
    def original_reference(self) -> Reference:
        """The original reference, as late as the stops so far have made it."""
        return self.avoidance.base
