"""One run of a scenario, live or headless: the Session (issue 24, item 1).

A Session owns the Simulation, the edits a user makes (the weights, and the obstacle
registry with its ids) and the rules they obey, and the running totals (counted as the run
goes: a live run trims its records, these never are). It has no threads and no clock of its
own: `formation-sim run` drives it step by step (`run`), and `session.loop.SimulationLoop`
drives the same class on its thread, pacing it and planning ahead on a worker. An edit may
come from any thread (the API, the scene's GUI) and is answered at once, under the
Session's lock; the simulation takes it between steps (`take_edits`), so an edit never
waits for a step (one of 64 robots takes about a second here).
"""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Callable
from concurrent.futures import Executor
from dataclasses import replace

import numpy as np

from session.rules import MAX_OBSTACLES, RuleError
from sim.controllers import CONTROLLERS
from sim.formation import FormationChange, FormationError
from sim.obstacles import Obstacle
from sim.scenario import COORDINATE_LIMIT, Scenario, ScenarioError, check_budget, leaves_the_limit
from sim.sdp import Weights
from sim.simulation import Simulation, StepRecord

COLLISIONS_KEPT = 240
"""Steps with a contact whose records are kept for the collision list (the latest)."""


class UnknownObstacleError(RuleError):
    """No obstacle by that id."""


class Session:
    """One run of `scenario`. `live` lets the planner stop on its wall-clock limit (a run
    watched in the browser); a headless one (the default) never lets the clock decide."""

    def __init__(
        self,
        scenario: Scenario,
        *,
        live: bool = False,
        max_records: int | None = None,
        executor: Executor | None = None,
    ) -> None:
        self.live, self.max_records, self.executor = live, max_records, executor
        self.lock = threading.RLock()
        """Held while an edit is made or taken (edits come from any thread)."""
        self.on_edit: Callable[[], None] = lambda: None
        """Called after every edit, outside the lock (the live loop shows it and wakes)."""
        self.start(scenario)  # if it cannot be built, nothing of the Session exists yet
        self.scenario = scenario
        self.formation_choice: tuple[str, float] = ("scenario", FormationChange.spacing)
        """The formation picked live ("scenario": the scenario's own); Reset keeps it."""
        self._obstacle_ids = itertools.count(1)
        self.obstacles: dict[str, Obstacle] = {self._new_id(): o for o in scenario.obstacles}
        """The registry by id. Replaced whole on every edit, never changed in place: a
        reader on another thread holds the old one whole."""
        self.obstacles_edited = False
        """The registry changed since the simulation last took it (`take_obstacles`)."""

    # -- the run ---------------------------------------------------------------------
    def start(self, scenario: Scenario) -> None:
        """A new Simulation of `scenario` at t = 0, and the totals from zero."""
        self.sim = Simulation(scenario, max_records=self.max_records, executor=self.executor, live=self.live)
        self.weights_wanted: Weights | None = None
        """Weights edited and not yet taken by the simulation (the new run has its own)."""
        self.wall_stepping = 0.0
        """Wall seconds spent in `step` (what the real-time factor is of)."""
        self.safety_interventions = 0
        """Robot-periods the safety filter braked."""
        self.apart_interventions = 0
        """Robot-periods the team layer held a robot back from another."""
        self.min_clearance = np.full(scenario.n_robots, np.inf)
        """Per robot, the least disc-to-obstacle distance (m; inf with none)."""
        self.collision_steps: list[StepRecord] = []
        """The latest COLLISIONS_KEPT steps with a contact (`sim.log.collisions` reads them)."""

    def step(self, plan: bool = True) -> StepRecord:
        """One period (plan=False: Step 4 is the caller's, `sim.Simulation.step`), counted."""
        began = time.perf_counter()
        rec = self.sim.step(plan=plan)
        self.wall_stepping += time.perf_counter() - began
        self.safety_interventions += int(rec.safety_intervention.sum())
        self.apart_interventions += int(rec.apart_intervention.sum())
        self.min_clearance = np.minimum(self.min_clearance, rec.clearance)
        if np.any(rec.clearance < 0.0) or np.any(rec.separation < 0.0):
            self.collision_steps.append(rec)
            del self.collision_steps[:-COLLISIONS_KEPT]
        return rec

    def run(self, duration: float | None = None) -> None:
        """Step until `duration` (default: the scenario's) of simulated time has passed, and
        at least once (as `sim.Simulation.run`; a duration shorter than a period is one)."""
        end = self.scenario.duration if duration is None else self.sim.t + duration
        self.step()
        while self.sim.t < end - 1e-9:
            self.step()

    def close(self) -> None:
        self.sim.close()

    def __enter__(self) -> Session:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def scenario_now(self) -> Scenario:
        """The scenario with the weights, obstacles and controller now in force (what Reset
        starts again from, and what a link carries)."""
        return replace(
            self.scenario,
            obstacles=tuple(self.obstacles.values()),
            weights=self.weights,
            controller=self.sim.scenario.controller,
        )

    def reset(self) -> None:
        """Back to t = 0 with the scenario's robots, keeping the weights, obstacles,
        controller and formation now in force."""
        with self.lock:
            scenario = self.scenario_now()
            self.sim.close()
            self.start(scenario)
            self.obstacles_edited = False
        if self.formation_choice[0] != "scenario":
            self.sim.set_formation(*self.formation_choice)

    def set_formation(self, shape: str, spacing: float) -> None:
        """The team takes another shape from now on (`sim.formation.SHAPES`)."""
        try:
            self.sim.set_formation(shape, spacing)
        except FormationError as exc:
            raise RuleError(str(exc)) from None
        self.formation_choice = (shape, float(spacing))

    def set_controller(self, kind: str) -> None:
        """Another controller decides from the next step on (`sim.controllers.CONTROLLERS`)."""
        try:
            self.sim.set_controller(kind)
        except KeyError:
            raise RuleError(f"controller: expected one of {', '.join(CONTROLLERS)}, got {kind!r}") from None

    # -- edits, from any thread --------------------------------------------------------
    @property
    def weights(self) -> Weights:
        """The weights in force: those edited last, taken at the next step."""
        wanted = self.weights_wanted
        return self.sim.weights if wanted is None else wanted

    def update_weights(self, **changes: object) -> Weights:
        """Some weights changed (`Weights.changed`, RuleError if one is refused), from those
        last asked for: read, modify and write under the lock, so that two clients' partial
        updates both land (the API and the GUI both come here)."""
        with self.lock:
            try:
                self.weights_wanted = self.weights.changed(**changes)
            except (TypeError, ValueError) as exc:
                raise RuleError(str(exc)) from None
            wanted = self.weights_wanted
        self.on_edit()
        return wanted

    def take_edits(self) -> bool:
        """Between steps: the simulation takes the weights and obstacles edited since. True
        when the obstacles changed (Step 4 then looks at them afresh)."""
        with self.lock:
            weights, self.weights_wanted = self.weights_wanted, None
            edited, self.obstacles_edited = self.obstacles_edited, False
            obstacles = list(self.obstacles.values())
        if weights is not None:
            self.sim.set_weights(weights)
        if edited:
            self.sim.set_obstacles(obstacles)
        return edited

    # -- the obstacle registry ---------------------------------------------------------
    def _new_id(self) -> str:
        return f"obstacle-{next(self._obstacle_ids)}"

    def obstacle(self, oid: str) -> Obstacle:
        """The obstacle by id; UnknownObstacleError (HTTP 404, a notice in the GUI) if none."""
        if oid not in self.obstacles:
            raise UnknownObstacleError(f"no obstacle {oid!r}")
        return self.obstacles[oid]

    def add_obstacle(self, obstacle: Obstacle) -> str:
        with self.lock:
            if len(self.obstacles) >= MAX_OBSTACLES:
                raise RuleError(f"at most {MAX_OBSTACLES} obstacles")
            try:
                check_budget(replace(self.scenario, obstacles=(*self.obstacles.values(), obstacle)))
            except ScenarioError as exc:
                raise RuleError(str(exc)) from None
            oid = self._new_id()
            self._set_obstacles({**self.obstacles, oid: obstacle})
        self.on_edit()
        return oid

    def move_obstacle(
        self, oid: str, t: float, delta: np.ndarray | None = None, position: np.ndarray | None = None
    ) -> Obstacle:
        """Move by `delta`, or put the obstacle's centre at `position` at time t (the time shown)."""
        with self.lock:
            ob = self.obstacle(oid)
            if delta is None:
                assert position is not None
                delta = np.asarray(position, float) - ob.centre(t)
            moved = ob.translated(np.asarray(delta, float))
            # The API checks each move's numbers, not where moves add up to: a hundred `delta`
            # moves walked a box to 1e7 m, and a gizmo drag took it to 5e6 (then a 500).
            # One whose drawn centre lies just past it (a half-plane at the limit) may come back.
            far, was = np.abs(moved.centre(t)).max(), np.abs(ob.centre(t)).max()
            if not np.isfinite(far) or (far > COORDINATE_LIMIT and far > was):
                raise RuleError(f"an obstacle must stay within {COORDINATE_LIMIT:g} m of the origin: not moved")
            if (why := leaves_the_limit(moved, self.scenario.duration)) is not None:
                raise RuleError(f"{why}: not moved")
            self._set_obstacles({**self.obstacles, oid: moved})
        self.on_edit()
        return moved

    def remove_obstacle(self, oid: str) -> None:
        with self.lock:
            self.obstacle(oid)
            self._set_obstacles({k: o for k, o in self.obstacles.items() if k != oid})
        self.on_edit()

    def _set_obstacles(self, obstacles: dict[str, Obstacle]) -> None:
        self.obstacles = obstacles
        self.obstacles_edited = True

    def take_obstacles(self) -> None:
        """The simulation takes the registry as it is now (a new Session's first look)."""
        with self.lock:
            self.obstacles_edited = False
            obstacles = list(self.obstacles.values())
        self.sim.set_obstacles(obstacles)
