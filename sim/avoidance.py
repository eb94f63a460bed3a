"""When to regenerate the reference, and what to do when it cannot be: docs/method.md 3 and Step 4.

Trigger (Problem 1, Step 4): at every sample, predict every robot's formation place along
the reference being followed, and every obstacle's motion, over a look-ahead; when some
robot's disc (its radius plus half the safety margin) would meet an obstacle, regenerate
(`planner.replan`) from the reference's current state, over M steps that cover the
conflict plus a rejoin time, ending on the original reference at t + M T. Plans are made
with the full margin and the trigger uses half of it, so a plan that just keeps its
margin never triggers a replan by itself; when nothing is near nothing is solved.

[gap] When no plan is found (infeasible, not in time, a gap too narrow, an obstacle
dropped on the team), the team does not drive on into the obstacle: it keeps the last
plan if that is still clear, and otherwise stops short along its reference (the nominal
model braking within the torque limits) and waits. Either way an event is logged, and a
new attempt is made every `retry_period` seconds, or at once when the obstacles change.
[gap] A stop pauses the schedule: the team resumes along the original reference later by
the time it waited (`Delayed`), since the schedule it missed cannot be caught up.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from sim.formation import Formation
from sim.obstacles import Obstacle, clearance
from sim.planner import (
    PLAN_SUBSTEPS,
    ROUTE_DETOUR,
    STOPPING,
    Plan,
    PlannedReference,
    PlanRequest,
    replan,
    rollout,
)
from sim.reference import Delayed, Reference, place_states
from sim.robot import RobotParams
from sim.routes import Footprint, find_routes
from sim.safety import braking_torques

ROUTE_SLACK = 1.2
"""A way round up to this much longer than the reference's own path fits in the same M."""
STOP_HOLD = 60.0
"""s a stopping plan lasts before it is renewed from where the team rests."""


@dataclass(frozen=True)
class AvoidanceSettings:
    enabled: bool = True
    lookahead: float = 12.0
    """s of reference ahead that the trigger checks."""
    safety_margin: float = 0.2
    """m added to each robot's radius when planning."""
    rejoin_time: float = 6.0
    """s after the last predicted conflict within which the plan must be back on schedule."""
    max_steps: int = 80
    """The longest plan, M (samples)."""
    min_steps: int = 12
    along_reference: bool = False
    """Plans keep the reference's heading and only change speed (`PlanRequest.along_reference`)."""
    routes: bool = True
    """The global stage (`sim.routes`) before the MILP (`PlanRequest.routes`)."""
    lateral_limit: float = 0.0
    """m a plan may stray across the reference (`PlanRequest.lateral_limit`; 0: no limit)."""
    max_nodes: int = 1000
    """Branch-and-bound nodes of one regeneration's MILP: the planner's work limit. Over 12
    random set-ups the MILPs that led to a plan took at most 841 nodes; those that reached
    5000 (the old limit: 500-850 binaries, 7 ms a node) led to none and held a headless
    run for 35 s each (seed 6 of the benchmark: 190 s in all, 87 s at 1000, same outcome)."""
    time_limit: float = 5.0
    """s of wall clock for one regeneration, applied only in live runs (the server):
    headless runs are bounded by work alone, so that they are the same under any load."""
    retry_period: float = 2.0
    """s between attempts while stopped (while still moving on a last plan: every sample)."""


def plan_request(
    settings: AvoidanceSettings,
    params: RobotParams,
    formation: Formation,
    radii: np.ndarray,
    period: float,
    base: Reference,
    t0: float,
    start: np.ndarray,
    steps: int,
    obstacles: tuple[Obstacle, ...] | list[Obstacle],
    live: bool = False,
) -> PlanRequest:
    """Problem 3 for this team from `start` at t0 over M = steps, ending on `base`: the one
    place a PlanRequest is made (the closed loop's trigger, `formation_sim.bench.request_for`)."""
    return PlanRequest(
        t0=t0,
        period=period,
        steps=steps,
        start=start,
        base=base,
        places=formation.places,
        rotate=formation.rotate_with_heading,
        radii=radii,
        margin=settings.safety_margin,
        obstacles=tuple(obstacles),
        beta=params.beta_nominal,
        u_max=params.u_max_array,
        along_reference=settings.along_reference,
        routes=settings.routes,
        lateral_limit=settings.lateral_limit,
        max_nodes=settings.max_nodes,
        time_limit=settings.time_limit if live else None,
    )


class Action(StrEnum):
    """What the team did about a regeneration (a str: logs and the API show the text)."""

    NEW_PLAN = "new plan"
    KEPT_LAST_PLAN = "kept last plan"
    """The attempt failed but the conflict is further ahead than the team needs to stop."""
    STOPPING = "stopping"
    STILL_STOPPED = "still stopped"


@dataclass(frozen=True)
class ReplanEvent:
    t: float
    reason: str
    status: str
    """The planner's status (OPTIMAL or what failed)."""
    action: Action
    solve_time: float
    iterations: int
    n_binaries: int
    steps: int
    min_clearance: float
    """Of the adopted plan's places, densely (m)."""

    def as_dict(self) -> dict[str, object]:
        """The event as people read it: summary.json's `replan_events` and the API's."""
        return {
            "t": self.t,
            "reason": self.reason,
            "status": self.status,
            "action": str(self.action),
            "solve_time_ms": 1e3 * self.solve_time,
            "iterations": self.iterations,
            "binaries": self.n_binaries,
            "steps": self.steps,
            "min_clearance": float(self.min_clearance) if np.isfinite(self.min_clearance) else None,
        }


def predicted_conflict(
    reference: Reference,
    formation: Formation,
    radii: np.ndarray,
    margin: float,
    obstacles: list[Obstacle],
    t: float,
    horizon: float,
    dt: float,
) -> np.ndarray:
    """Times in [t, t + horizon] (step dt) at which some robot's place, inflated by its
    radius plus margin, meets an obstacle (at its predicted position)."""
    if not obstacles:
        return np.zeros(0)
    times = t + dt * np.arange(int(np.ceil(horizon / dt)) + 1)
    places = place_states(reference, formation.places, times, formation.rotate_with_heading)[0][..., :2]
    clear = clearance(obstacles, places, times, radii)
    return times[np.any(clear < margin, axis=1)]


def first_episode_end(hits: np.ndarray, gap: float) -> float:
    """The end of the first run of conflict times whose gaps are shorter than `gap`: the
    plan covers that obstacle (or group of obstacles) and rejoins before the next, which
    gets a plan of its own when it comes near."""
    hits = np.sort(hits)
    breaks = np.flatnonzero(np.diff(hits) > gap)
    return float(hits[breaks[0]] if len(breaks) else hits[-1])


def stopping_plan(start: np.ndarray, params: RobotParams, period: float, t0: float, steps: int) -> Plan:
    """The nominal model braking to rest as fast as the torque limits allow, then resting."""
    beta, u_max = params.beta_nominal, params.u_max_array
    x = start.copy()
    inputs = []
    for _ in range(steps):
        u = braking_torques(x, beta, period, u_max)
        inputs.append(u)
        x = rollout(x, u[None], beta, period)[0][-1]
    inputs_arr = np.array(inputs)
    states, dense = rollout(start, inputs_arr, beta, period)
    dense_t = t0 + period / PLAN_SUBSTEPS * np.arange(len(dense))
    return Plan(STOPPING, t0, period, inputs_arr, states, dense_t, dense, beta)


class Avoidance:
    """Watches the reference for obstacles and swaps in regenerated references."""

    def __init__(
        self,
        settings: AvoidanceSettings,
        params: RobotParams,
        formation: Formation,
        radii: np.ndarray,
        period: float,
        base: Reference,
        live: bool = False,
    ) -> None:
        self.settings, self.params, self.formation = settings, params, formation
        self.live = live
        self.radii, self.period = radii, period
        self.original: Reference = base
        self.delay = 0.0
        self.current: Reference = base
        self.plan: Plan | None = None
        self.plans: list[Plan] = []
        self.events: list[ReplanEvent] = []
        self._next_attempt = -np.inf
        self._stopped_since = 0.0
        self._moved = False

    @property
    def base(self) -> Reference:
        """The original reference, as late as the stops so far have made it."""
        return Delayed(self.original, self.delay) if self.delay else self.original

    def set_base(self, base: Reference) -> None:
        """A new original reference (from the user): plans made for the old one are dropped."""
        self.original = self.current = base
        self.delay = 0.0
        self.plan = None
        self._next_attempt = -np.inf

    def trim(self, keep: int) -> None:
        """Keep only the latest `keep` events and plans (a long-running server)."""
        del self.events[:-keep], self.plans[:-keep]

    def obstacles_changed(self) -> None:
        self._next_attempt = -np.inf
        self._moved = True  # a detour may no longer be needed: `need` looks

    def _conflicts(self, reference: Reference, obstacles: list[Obstacle], t: float, horizon: float) -> np.ndarray:
        return predicted_conflict(
            reference,
            self.formation,
            self.radii,
            0.5 * self.settings.safety_margin,
            obstacles,
            t,
            horizon,
            0.25 * self.period,
        )

    def _stopping_time(self, state: np.ndarray) -> float:
        """s the nominal model needs to brake from this state to rest."""
        decel = self.params.beta_nominal * self.params.u_max_array
        return float(np.max(np.abs(state[3:5]) / decel))

    def _resume_delay(self, t: float, rest: np.ndarray) -> float:
        """The delay that puts the original reference, at t, where the team can fall in with it
        from rest: the reference point nearest the resting team, plus half the time the
        team needs to get up to the reference's speed (it covers half the distance)."""
        delays = self.delay + np.arange(0.0, t - self._stopped_since + 30.0, 0.05)
        pos = self.original.state(t - delays)[:, :2]
        best = float(delays[np.argmin(np.linalg.norm(pos - rest[:2], axis=1))])
        ref = self.original.state(np.array([t - best]))[0]
        return best + 0.5 * self._stopping_time(ref)

    def _stop_here(self, t: float) -> None:
        """Brake along the reference followed from t, and wait retry_period to try again."""
        self._stop(self.current.state(np.array([t]))[0], t)
        self._stopped_since = t
        self._next_attempt = t + self.settings.retry_period

    def _stop(self, start: np.ndarray, t: float) -> None:
        stop = stopping_plan(start, self.params, self.period, t, int(np.ceil(STOP_HOLD / self.period)))
        self.plan, self.current = stop, PlannedReference(self.base, stop)
        self.plans.append(stop)

    def update(self, t: float, obstacles: list[Obstacle]) -> Reference:
        """The reference to follow from t on (called once per sample, before control): any
        regeneration needed is solved here and now (headless runs: deterministic)."""
        need = self.need(t, obstacles)
        if need is not None:
            self.adopt(t, need, solve_need(need))
        return self.current

    def need(self, t: float, obstacles: list[Obstacle], lead: float = 0.0) -> Need | None:
        """Whether a regeneration is due at t, and the Problem 3 instances to try, posed from
        where the team will be at t + lead on the reference it follows (a live run solves
        them meanwhile and adopts the plan at t + lead, `adopt`)."""
        s = self.settings
        if not s.enabled:
            return None
        if self.plan is not None and t >= self.plan.t_end:
            if self.plan.status == STOPPING:  # still waiting: keep resting where it stopped
                self._stop(self.current.state(np.array([t]))[0], t)
            else:
                self.plan, self.current = None, self.base  # back on the original reference
        hits = self._conflicts(self.current, obstacles, t, s.lookahead)
        stopped = self.plan is not None and self.plan.status == STOPPING
        detour_done = self._detour_no_longer_needed(t, obstacles, hits, stopped)
        if (len(hits) == 0 and not stopped and not detour_done) or t < self._next_attempt:
            return None
        t0 = t + lead
        reason = "obstacle ahead" if len(hits) else "retry after stopping" if stopped else "detour no longer needed"
        start = self.current.state(np.array([t0]))[0]
        delay = self._resume_delay(t0, start) if stopped else self.delay
        base = Delayed(self.original, delay) if delay else self.original
        # The first run of conflicts, on the reference followed or on the original one (the
        # plan ends on it), and the time to get back up to speed after a stop, decide M.
        # [gap] A detour dropped because the original is clear again rejoins it within the
        # look-ahead: conflicts further on are another need's. Looking as far as the longest
        # plan once aimed a rejoin at an obstacle's far side (Example 1's wall, 40 s on) that
        # it could not reach, and the detour round an obstacle moved away stayed (issue 23).
        horizon = s.lookahead if reason == "detour no longer needed" else s.max_steps * self.period
        base_hits = self._conflicts(base, obstacles, t0, horizon)
        all_hits = np.concatenate([hits, base_hits])
        last = first_episode_end(all_hits, 2.0 * s.rejoin_time) if len(all_hits) else t0
        last = max(last, t0 + 2.0 * self._stopping_time(base.state(np.array([t0]))[0]))
        steps = int(np.clip(np.ceil((last - t0 + s.rejoin_time) / self.period), s.min_steps, s.max_steps))
        if not s.along_reference:
            steps = self._steps_for_route(start, base, obstacles, t0, steps)
        requests = tuple(
            plan_request(
                s, self.params, self.formation, self.radii, self.period, base, t0, start, n, obstacles, self.live
            )
            for n in dict.fromkeys((steps, min(s.max_steps, int(steps * 1.5))))
        )
        conflict_in = float(hits.min() - t) if len(hits) else np.inf
        return Need(t, reason, requests, delay, stopped, conflict_in)

    def _steps_for_route(
        self, start: np.ndarray, base: Reference, obstacles: list[Obstacle], t0: float, steps: int
    ) -> int:
        """M grown as the shortest way round needs (`sim.routes`): when it is longer than
        the original reference's path over M T by more than ROUTE_SLACK, M grows in
        proportion (up to max_steps), so that the detour is driven near the reference's
        speed; unless even then it would be more than ROUTE_DETOUR times longer (no way
        round within the horizon: the planner says so)."""
        footprint = Footprint(
            self.formation.places, self.radii, self.settings.safety_margin, self.formation.rotate_with_heading
        )
        grown = steps
        for _ in range(3):
            times = t0 + self.period * np.linspace(0.0, grown, 50)
            path = base.state(times)[:, :2]
            travel = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))
            found = find_routes(start[:2], path[-1], t0, times[-1], tuple(obstacles), footprint)
            if not found.routes:
                return steps
            ratio = found.routes[0].length / max(travel, 1e-6)
            if ratio <= ROUTE_SLACK or grown >= self.settings.max_steps:
                break
            grown = min(self.settings.max_steps, int(np.ceil(grown * ratio)))
        return grown if ratio <= ROUTE_DETOUR else steps

    def _detour_no_longer_needed(self, t: float, obstacles: list[Obstacle], hits: np.ndarray, stopped: bool) -> bool:
        """[gap] After the obstacles change, a detour whose original reference is clear again
        is dropped: True asks for a plan that rejoins the original as soon as it can (from a
        start on the original, that plan is the original itself)."""
        moved, self._moved = self._moved, False
        if not moved or self.plan is None or stopped or len(hits):
            return False
        return not len(self._conflicts(self.base, obstacles, t, self.settings.lookahead))

    def must_brake_before(self, need: Need, lead: float) -> bool:
        """Whether the conflict is nearer than a plan made meanwhile could help: a live run
        then brakes at once (`brake`) instead of waiting for one."""
        return need.conflict_in <= lead + self._stopping_time(need.requests[0].start) + 2.0 * self.period

    def brake(self, t: float) -> None:
        """Stop short now, along the reference followed; attempts resume from rest."""
        self._stop_here(t)
        self.events.append(
            ReplanEvent(t, "obstacle too near to plan first", "not tried", Action.STOPPING, 0.0, 0, 0, 0, np.nan)
        )

    def adopt(self, t: float, need: Need, plan: Plan) -> None:
        """Take the answer to `need` at t (>= the plan's t0: the team reaches its start then):
        the plan, or the fallback of the module's docstring. Logged as an event."""
        s = self.settings
        if plan.ok:
            self.delay = need.delay
            self.plan, self.current = plan, PlannedReference(self.base, plan)
            self.plans.append(plan)
            action = Action.NEW_PLAN
            self._next_attempt = -np.inf
        elif need.stopped:
            action = Action.STILL_STOPPED
            self._next_attempt = t + s.retry_period
        elif need.conflict_in - (t - need.t) > self._stopping_time(need.requests[0].start) + 2.0 * self.period:
            # The conflict is further ahead than the team needs to stop: keep going, and try
            # again at the next sample (the situation changes as the team comes nearer).
            action = Action.KEPT_LAST_PLAN
            self._next_attempt = t + self.period
            # A detour that is no longer needed is asked to end again at the next attempt.
            self._moved = self._moved or need.reason == "detour no longer needed"
        else:
            self._stop_here(t)
            action = Action.STOPPING
        self.events.append(
            ReplanEvent(
                t=need.t,
                reason=need.reason,
                status=plan.status,
                action=action,
                solve_time=plan.solve_time,
                iterations=plan.iterations,
                n_binaries=plan.n_binaries,
                steps=len(plan.inputs),
                min_clearance=plan.min_clearance,
            )
        )


@dataclass(frozen=True)
class Need:
    """A regeneration asked for at t: the Problem 3 instances to try in turn (the same,
    with M and 1.5 M samples) and what `Avoidance.adopt` needs to take the answer."""

    t: float
    reason: str
    requests: tuple[PlanRequest, ...]
    delay: float
    stopped: bool
    conflict_in: float
    """s from t to the first predicted conflict (inf with none)."""


def solve_need(need: Need) -> Plan:
    """Problem 3 for a need: the first instance that plans, or the last one's failure. Pure:
    it may run on any thread."""
    plan = None
    for request in need.requests:
        plan = replan(request)
        if plan.ok:
            break
    assert plan is not None
    return plan
