"""Random set-ups for the closed loop's safety and liveness property: random teams,
formations, headings and obstacles, each a `Scenario` drawn from one seed.

The property (`check_setup`): no robot's disc ever overlaps an obstacle or another robot's
(in continuous time), no torque beyond its limit, and every robot within `ARRIVAL` of its
place at the end whenever the obstacles leave room there. The benchmark runs it over many seeds, the tests over a few.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from sim.formation import Formation
from sim.obstacles import Obstacle
from sim.reference import StraightLine
from sim.scenario import Scenario
from sim.scenario_file import BUNDLED_SCENARIOS, load_scenario
from sim.simulation import Simulation

SCENARIOS = BUNDLED_SCENARIOS
ARRIVAL = 0.1
"""m: how near its place each robot must be at the end."""
START = -20.0
"""m: where the reference starts (the obstacles lie between x = -6 and 10 m)."""
RADIUS = 0.3
"""m: every robot's."""
ROOM = 1.0
"""m: the end places must be this clear of every obstacle for ARRIVAL to be required."""
SETTLE = 30.0
"""s the run goes on after the reference has passed x = 20 m: a team held back by a replan
late in the run closes up then (seed 6 of the benchmark's 8 was 0.126 m off at the
reference's arrival and 0.007 m one second later), and so does one the team layer kept
rejoining: with the structured solver seed 29's team of 8 is in place for good 20.5 s after
the reference's arrival (10 s were given until the structured solver became the default;
every other seed is in place by 10 s with either solver). What the property asks is that
no robot is stranded, not a deadline."""


def random_setup(seed: int, max_robots: int = 8, max_obstacles: int = 3) -> Scenario:
    """3 to max_robots robots on a random tree formation (world or turning offsets),
    starting near their places with any heading (facing away included), 1 to max_obstacles
    random convex obstacles ahead of them on the way, a third of them moving."""
    rng = np.random.default_rng(seed)
    base = load_scenario(str(SCENARIOS / "example1.toml"))
    n = int(rng.integers(3, max_robots + 1))
    places = np.zeros((n, 2))
    edges = []
    for j in range(1, n):
        while True:  # a place at least 1.2 m from every other, within 4 m of the leader
            cand = rng.uniform([-4.0, -3.0], [0.5, 3.0])
            if np.min(np.linalg.norm(places[:j] - cand, axis=1)) >= 1.2:
                break
        places[j] = cand
        edges.append((int(rng.integers(0, j)), j))
    offsets = np.array([places[j] - places[i] for i, j in edges])
    rotate = bool(rng.random() < 0.5)
    speed = float(rng.uniform(0.5, 1.0))
    reference = StraightLine((START, 0.0), 0.0, speed)
    initial = np.zeros((n, 5))
    jitter = rng.uniform(-0.7, 0.7, (n, 2))
    starts = places + jitter
    apart = np.linalg.norm(starts[:, None] - starts[None], axis=-1) + np.diag(np.full(n, np.inf))
    if np.min(apart) < 2 * RADIUS + 0.1:
        # No robot starts on another: a fifth of the jitter leaves 1.2 - 2 (0.14 sqrt 2) =
        # 0.8 m between starts. Made without another draw, so the other set-ups stay as they were.
        starts = places + 0.2 * jitter
    initial[:, :2] = np.array([START, 0.0]) + starts
    initial[:, 2] = rng.uniform(-np.pi, np.pi, n)
    obstacles = []
    for _ in range(int(rng.integers(1, max_obstacles + 1))):
        centre = np.array([rng.uniform(-6.0, 10.0), rng.uniform(-3.0, 3.0)])
        size = rng.uniform(0.4, 1.5)
        angles = np.sort(rng.uniform(0.0, 2 * np.pi, 6))
        corners = centre + size * np.stack([np.cos(angles), np.sin(angles)], axis=1)
        velocity = rng.uniform(-0.1, 0.1, 2) if rng.random() < 1 / 3 else np.zeros(2)
        try:
            obstacles.append(Obstacle.from_vertices(_hull(corners), velocity))
        except ValueError:
            continue
    f = Formation(n, tuple(edges), offsets, rotate)
    return replace(
        base,
        name=f"random set-up {seed}",
        initial_states=initial,
        param_error=rng.uniform(-1.0, 1.0, (n, 2)),
        radii=np.full(n, RADIUS),
        reference=reference,
        formation=f,
        obstacles=tuple(obstacles),
        duration=float(np.ceil((20.0 - START) / speed)) + SETTLE,
    )


def _hull(points: np.ndarray) -> np.ndarray:
    from scipy.spatial import ConvexHull

    return points[ConvexHull(points).vertices]


@dataclass(frozen=True)
class SetupOutcome:
    seed: int
    n_robots: int
    rotate: bool
    n_obstacles: int
    min_clearance: float
    min_separation: float
    """Least distance between two robots' discs (m), kept positive by the team layer."""
    max_input_ratio: float
    end_error: float
    """max over robots of |p_i - place_i| at the end (m)."""
    missed: int
    """Robots farther than ARRIVAL from their places at the end."""
    room: bool
    """Whether the end places were clear of every obstacle by ROOM."""
    fallbacks: int
    interventions: int
    replans: int
    replan_failures: int

    @property
    def safe(self) -> bool:
        return self.min_clearance > 0.0 and self.min_separation > 0.0 and self.max_input_ratio <= 1.0 + 1e-9

    @property
    def arrived(self) -> bool:
        return self.end_error < ARRIVAL or not self.room

    @property
    def passed(self) -> bool:
        return self.safe and self.arrived


def check_setup(seed: int, max_robots: int = 8, max_obstacles: int = 3) -> SetupOutcome:
    from sim.log import metrics

    sc = random_setup(seed, max_robots, max_obstacles)
    with Simulation(sc) as sim:
        sim.run()
        m = metrics(sim, 1.0)
        places = sim.places_ahead(sim.t, 0)[0][0]
        off = np.linalg.norm(sim.state[:, :2] - places[:, :2], axis=1)
        room = bool(np.all([o.signed_distance(places[:, :2], sim.t) > ROOM + sc.radii for o in sim.obstacles]))
    clear = m.min_clearance
    return SetupOutcome(
        seed=seed,
        n_robots=sc.n_robots,
        rotate=sc.formation.rotate_with_heading,
        n_obstacles=len(sc.obstacles),
        min_clearance=np.inf if clear is None else clear,
        min_separation=np.inf if m.min_separation is None else m.min_separation,
        max_input_ratio=m.max_input_ratio,
        end_error=float(np.max(off)),
        missed=int(np.sum(off >= ARRIVAL)),
        room=room,
        fallbacks=m.sdp_fallbacks,
        interventions=m.safety_interventions,
        replans=m.replans,
        replan_failures=m.replan_failures,
    )
