"""The scenario: what one run is (robots, reference, formation, obstacles, weights and the
settings of each stage), the limits every source of one obeys (a file, the API, a link, the
GUI) and the budget that bounds a run's work. Read from and written to TOML by
`sim.scenario_file`; the engine needs only this.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sim.avoidance import AvoidanceSettings
from sim.controller import ControllerSettings
from sim.formation import Formation, FormationChange
from sim.obstacles import Obstacle
from sim.reference import Reference
from sim.robot import RobotParams
from sim.sdp import Weights


class ScenarioError(ValueError):
    """A scenario that cannot be run; the message names the field and the problem."""


MAX_FORMATION_CHANGES = 100
MAX_ROBOTS = 64
MAX_OBSTACLES = 50
COORDINATE_LIMIT = 1e5
"""Largest |coordinate| (m) or speed (m/s) of an obstacle, wherever it comes from (a file, the API)."""
TIME_LIMIT = 1e5
"""Longest duration (s), and the largest |time| a file or the API gives (a change, an obstacle's at_time)."""
MAX_INITIAL_SPEED = 100.0
"""Largest |v| (m/s) and |omega| (rad/s) of a robot at the start: the shipped robots drive at a few m/s."""
MAX_CORNERS = 64
"""Half-planes (or vertices) of one obstacle."""
MAX_STEP_WORK = 200_000
"""robots x substeps x (1 + the obstacles' corners): what one period costs to integrate
and check (Example 1: 150). Above it a step would take seconds to minutes."""
MAX_TRIGGER_POINTS = 200_000
"""robots x the samples of the trigger's look-ahead (4 a period): its arrays' size."""
MAX_TRIGGER_WORK = 1_000_000
"""robot-samples of the look-ahead x the obstacles' corners: the trigger's work each step
and at a load (about 0.3 s at the cap here; 62 robots against 50 obstacles of 64 corners,
within every other limit, once took 184 s to load and kept the loop from answering)."""
MAX_KEY_DEPTH = 32
"""Dots in one key (a scenario's go 2 deep)."""
MAX_FILE_BYTES = 4_000_000
"""A scenario file's size (team50's is 15 kB; the API takes 1 MB bodies)."""
MAX_STEP_BYTES = 1_000_000
"""The dense states one step records (robots x substeps x 5 numbers)."""


def check_budget(sc: Scenario) -> None:
    """Refuse a scenario whose one step would cost too much time or memory, or whose moving
    obstacle leaves the coordinate limit within its duration: checked wherever a scenario
    is read or an obstacle added (files, the API, the GUI), with the numbers in the message."""
    corners = sum(len(o.normals) for o in sc.obstacles)
    work = sc.n_robots * sc.substeps * (1 + corners)
    if work > MAX_STEP_WORK:
        raise ScenarioError(
            f"cost: one step is {sc.n_robots} robots x {sc.substeps} substeps x (1 + {corners} obstacle corners)"
            f" = {work} units of work, at most {MAX_STEP_WORK}: use fewer substeps, robots or obstacles"
        )
    points = sc.n_robots * int(np.ceil(sc.planner.lookahead / (0.25 * sc.period)))
    if sc.planner.enabled and points > MAX_TRIGGER_POINTS:
        raise ScenarioError(
            f"cost: planner.lookahead = {sc.planner.lookahead:g} s at simulation.period = {sc.period:g} s checks "
            f"{points} robot-samples, at most {MAX_TRIGGER_POINTS}: a shorter look-ahead or a longer period"
        )
    if sc.planner.enabled and points * corners > MAX_TRIGGER_WORK:
        raise ScenarioError(
            f"cost: the look-ahead checks {points} robot-samples against {corners} obstacle corners"
            f" = {points * corners} units of work a step, at most {MAX_TRIGGER_WORK}:"
            " a shorter look-ahead, a longer period, fewer robots or simpler obstacles"
        )
    step_bytes = sc.n_robots * sc.substeps * 5 * 8
    if step_bytes > MAX_STEP_BYTES:
        raise ScenarioError(f"cost: one step records {step_bytes} bytes, at most {MAX_STEP_BYTES}: fewer substeps")
    for k, o in enumerate(sc.obstacles, 1):
        if (why := leaves_the_limit(o, sc.duration)) is not None:
            raise ScenarioError(f"obstacles[{k}]: {why}")


def leaves_the_limit(o: Obstacle, duration: float) -> str | None:
    """Why a moving obstacle leaves COORDINATE_LIMIT within [0, duration] (None if it stays).
    It goes on a line, so its centre at both ends bounds it. One at 1e5 m/s was taken,
    walked to 5e5 m, and the run's own link then refused it."""
    far = max(float(np.abs(o.centre(t)).max()) for t in (0.0, duration))
    if not np.any(o.velocity) or far <= COORDINATE_LIMIT:
        return None
    return (
        f"moving at {np.linalg.norm(o.velocity):g} m/s it leaves the {COORDINATE_LIMIT:g} m limit within"
        f" the run's {duration:g} s (its centre reaches {far:.6g} m)"
    )


@dataclass(frozen=True)
class Scenario:
    name: str
    params: RobotParams
    initial_states: np.ndarray
    """(Na, 5)."""
    param_error: np.ndarray | None
    """(Na, 2): dbeta_j / dbeta_j,max in [-1, 1]; None draws it from the seed."""
    radii: np.ndarray
    """(Na,) body radius of each robot (m)."""
    reference: Reference
    formation: Formation
    obstacles: tuple[Obstacle, ...] = ()
    weights: Weights = Weights()
    period: float = 0.5
    duration: float = 60.0
    seed: int = 0
    substeps: int = 10
    plant: str = "continuous"
    """How the robots move over a period: `sim.robot.PLANTS`."""
    controller: ControllerSettings = ControllerSettings()
    planner: AvoidanceSettings = AvoidanceSettings()
    description: str = ""
    formation_changes: tuple[FormationChange, ...] = ()
    """Timed changes of the formation's shape (`[[formation_change]]`), in time order."""
    sweep: dict[str, Any] = field(default_factory=dict)
    """The raw `[sweep]` table; `sweep.parse_spec` checks it."""

    @property
    def n_robots(self) -> int:
        return len(self.initial_states)
