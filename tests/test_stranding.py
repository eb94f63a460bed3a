"""The stranding table (replanning, issue 9): each case a closed loop of Example 1's team,
checked in continuous time (every substep, radius included) against every obstacle, that
either gets back onto its original reference or stops short and says why."""

from dataclasses import replace

import numpy as np
import pytest

from sim.obstacles import Obstacle
from sim.scenario import Scenario
from sim.simulation import Simulation
from tests.geometry import disc_outside


def box(x0: float, x1: float, y0: float, y1: float, velocity=(0.0, 0.0)) -> Obstacle:
    return Obstacle.from_vertices(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]), np.array(velocity))


def drive(scenario: Scenario, duration: float, change_at: float | None = None, change=None):
    """Run with `change(obstacles) -> obstacles` applied at `change_at` (a user's edit);
    returns the simulation and every obstacle set it met, with its time span."""
    sim = Simulation(replace(scenario, duration=duration))
    spans = [(0.0, list(sim.obstacles))]
    while sim.t < duration - 1e-9:
        if change_at is not None and abs(sim.t - change_at) < 1e-9:
            sim.set_obstacles(change(sim.obstacles))
            spans.append((sim.t, list(sim.obstacles)))
        sim.step()
    return sim, spans


def assert_never_collides(sim: Simulation, spans) -> None:
    t = np.array([r.t for r in sim.records])
    dense_t = np.stack([r.dense_t for r in sim.records])
    dense = np.stack([r.dense_state for r in sim.records])[..., :2]  # (K, S, Na, 2)
    for n, (since, obstacles) in enumerate(spans):
        until = spans[n + 1][0] if n + 1 < len(spans) else np.inf
        rows = (t >= since) & (t < until)
        for o in obstacles:
            pts = dense[rows].reshape(-1, *dense.shape[2:])
            assert disc_outside(o, pts, dense_t[rows].ravel(), sim.scenario.radii), "a robot entered an obstacle"


def assert_rejoined(sim: Simulation) -> None:
    """Back on the original reference, in formation, and a plan was what got it there."""
    last = sim.records[-1]
    assert np.max(np.abs(last.place[:, :2] - last.state[:, :2])) < 0.05
    assert np.linalg.norm(last.state[0, :2] - last.original[:2]) < 0.05
    assert any(e.action == "new plan" for e in sim.avoidance.events)
    assert not any(e.action == "stopping" for e in sim.avoidance.events), "stopped although a way exists"


@pytest.mark.slow
@pytest.mark.parametrize(
    "case",
    [
        "dragged strip",
        "U-shaped trap",
        "wall with a gap wider than the team",
        "moving obstacle head-on",
        "obstacle dropped in front of the team",
    ],
)
def test_the_team_finds_its_way(example1, case):
    """Each of these has a way round; the team takes it and rejoins its reference. The
    dragged strip is the issue's: Example 1 paused at 34.5 s, the strip moved 6 m towards
    the team and 3.6 m towards -y (the team once stood before it, failing for 30 s)."""
    if case == "dragged strip":
        sim, spans = drive(example1, 80.0, 34.5, lambda obs: [o.translated(np.array([-6.0, -3.6])) for o in obs])
    elif case == "U-shaped trap":  # three boxes open towards the team, straight across its way
        trap = (box(5.0, 6.0, -4.0, 4.0), box(-2.0, 6.0, 3.0, 4.0), box(-2.0, 6.0, -4.0, -3.0))
        sim, spans = drive(replace(example1, obstacles=trap), 80.0)
    elif case == "wall with a gap wider than the team":  # 4.5 m, off the team's line by 1 m
        wall = (box(0.0, 1.0, -40.0, -1.2), box(0.0, 1.0, 3.3, 40.0))
        sim, spans = drive(replace(example1, obstacles=wall), 80.0)
    elif case == "moving obstacle head-on":
        sim, spans = drive(replace(example1, obstacles=(box(10.0, 11.5, -0.75, 0.75, (-0.5, 0.0)),)), 80.0)
    else:  # at 30 s, 2 m ahead of the leader's disc, nearer than the look-ahead's trigger
        sim, spans = drive(replace(example1, obstacles=()), 80.0, 30.0, lambda obs: [box(-17.7, -16.7, -0.6, 0.6)])
    assert_never_collides(sim, spans)
    assert_rejoined(sim)


@pytest.mark.slow
def test_a_gap_narrower_than_the_team_stops_it_and_says_why(example1):
    """A 1 m gap in a long wall: no way round within the plan's horizon. The team stops
    short, never touches the wall, and the log says why in numbers."""
    wall = (box(0.0, 1.0, -40.0, -0.5), box(0.0, 1.0, 0.5, 40.0))
    sim, spans = drive(replace(example1, obstacles=wall), 55.0)
    assert_never_collides(sim, spans)
    assert np.all(np.abs(sim.state[:, 3]) < 0.05), "the team should be at rest"
    assert np.all(sim.state[:, 0] < 0.0), "no robot is past the wall"
    assert any(e.action == "stopping" for e in sim.avoidance.events)
    assert "no way round" in sim.avoidance.events[-1].status
    assert "gap 1.00 m < team 2.60 m" in sim.avoidance.events[-1].status
