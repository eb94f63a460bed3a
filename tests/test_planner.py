"""Obstacle avoidance: the paper's examples end to end, the planner alone on many random
cases, several and moving obstacles, and an obstacle dropped on the team."""

from dataclasses import replace

import numpy as np
import pytest

from formation_sim.bench import request_for
from sim.log import log_arrays
from sim.obstacles import Obstacle
from sim.planner import place_points, replan
from sim.robot import rk4_integrate
from sim.simulation import Simulation
from tests.conftest import run
from tests.geometry import disc_outside


def assert_no_collision(scenario, obstacles, log):
    for o in obstacles:
        assert disc_outside(o, log["dense_state"][..., :2], log["dense_t"], scenario.radii)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["example1", "example2"])
def test_paper_examples_avoid_and_rejoin(name, request):
    sc = request.getfixturevalue(name)
    _, m, log = run(sc)
    assert_no_collision(sc, sc.obstacles, log)
    assert m.min_clearance > 0.1
    assert np.all(np.abs(log["input"]) <= sc.params.u_max_array + 1e-12)
    assert m.replans >= 1 and m.replan_failures == 0
    assert set(log["replan_action"]) == {"new plan"}
    # Passed the obstacle, back in formation and on the original reference, on schedule.
    obstacle_x = sc.obstacles[0].polygon(float(log["t"][-1]))[:, 0].max()
    assert log["state"][-1, :, 0].min() > obstacle_x + 5
    assert m.formation_error < 0.02 and m.tracking_error < 0.02
    np.testing.assert_allclose(log["reference"][-1, 0], log["original_reference"][-1], atol=1e-9)
    # The detour really left the original reference.
    assert np.max(np.abs(log["reference"][:, 0, 1] - log["original_reference"][:, 1])) > 0.5
    if name == "example2":
        near = log["t"][log["clearance"].min(axis=1) < 2.0]
        assert 24.0 <= near[0] <= 30.0  # the paper: "at t = 26 s the robots encountered" it


def random_polygon(rng, centre, size):
    ang = np.sort(rng.uniform(0, 2 * np.pi, 7))
    rad = size * rng.uniform(0.6, 1.0, 7)
    pts = centre + np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1)
    # Convex hull by keeping the points that turn left (gift wrapping on sorted angles).
    from scipy.spatial import ConvexHull

    hull = ConvexHull(pts)
    return pts[hull.vertices]


def check_plan(sc, req, plan):
    """Every returned plan: within limits, what the nominal model does, clear densely."""
    assert np.all(np.abs(plan.inputs) <= sc.params.u_max_array + 1e-12)
    x = req.start.copy()
    for k, u in enumerate(plan.inputs):
        x = rk4_integrate(x, u, req.beta, req.period, 10)[-1]
        np.testing.assert_allclose(x, plan.states[k + 1], atol=1e-9)
    end = req.base.state(np.array([req.t0 + req.period * req.steps]))[0]
    assert np.max(np.abs(plan.states[-1] - end)) < 0.05
    places = place_points(plan.dense_states, req.places, req.rotate)
    for o in req.obstacles:
        assert disc_outside(o, places, plan.dense_t, req.radii)


def test_planner_on_random_obstacles(example1):
    rng = np.random.default_rng(2024)
    statuses = []
    for _ in range(14):
        centre = np.array([rng.uniform(-4, 4), rng.uniform(-2.5, 2.5)])
        velocity = rng.uniform(-0.15, 0.15, 2) if rng.random() < 0.4 else np.zeros(2)
        obstacle = Obstacle.from_vertices(random_polygon(rng, centre, rng.uniform(0.4, 1.5)), velocity)
        req = request_for(example1, 36.0, 44, (obstacle,))
        plan = replan(req)
        statuses.append(plan.status)
        assert isinstance(plan.status, str) and plan.status
        if plan.ok:
            check_plan(example1, req, plan)
    assert statuses.count("optimal") >= 10, statuses


@pytest.mark.slow
def test_two_obstacles_and_a_diagonal_crossing(example1):
    two = [
        Obstacle.from_vertices(np.array([[-1, 0.3], [1, 0.3], [1, 2], [-1, 2]], float)),
        Obstacle.from_vertices(np.array([[6, -2.5], [8, -2.5], [8, -0.6], [6, -0.6]], float)),
    ]
    diagonal = [
        Obstacle.from_vertices(
            np.array([[-6.5, 9.5], [-5.5, 9.5], [-5.5, 10.5], [-6.5, 10.5]]),
            velocity=np.array([0.12, -0.2]),
        )
    ]
    for obstacles in (two, diagonal):
        sc = replace(example1, obstacles=tuple(obstacles), duration=90.0)
        _, m, log = run(sc)
        assert_no_collision(sc, obstacles, log)
        assert m.replans >= 1
        assert m.formation_error < 0.05 and m.tracking_error < 0.05
        assert np.all(np.abs(log["input"]) <= sc.params.u_max_array + 1e-12)


@pytest.mark.slow
def test_obstacle_dropped_on_the_team(example1):
    # A box over the leader from the start: no plan can exist; the team stops, retries, and nothing crashes.
    box = Obstacle.from_vertices(np.array([[-52.0, -0.6], [-49.5, -0.6], [-49.5, 0.6], [-52.0, 0.6]]))
    sc = replace(example1, obstacles=(box,))
    with Simulation(sc) as sim:
        sim.run(12.0)
        log = log_arrays(sim)
        assert "stopping" in set(log["replan_action"])
        assert all(s != "optimal" for s in log["replan_status"])
        assert len(log["replan_t"]) >= 3  # retried, at the retry period
        assert np.all(np.abs(log["input"]) <= sc.params.u_max_array + 1e-12)
        # The reference comes to rest instead of driving on.
        assert abs(log["reference"][-1, 0, 3]) < 1e-6
        # Taking the obstacle away lets the team go on: the next attempt succeeds.
        sim.set_obstacles([])
        sim.run(2.0)
        assert sim.avoidance.events[-1].action == "new plan"


def test_a_lateral_limit_bounds_how_far_a_plan_strays(example1):
    """[planner] lateral_limit, on the paper's MILP alone (routes = false): a box that the
    team (offsets +-1 m, radius 0.3 m, margin 0.2 m) passes only with the leader 1.8 m below
    the line is passed within a 2 m limit, and not within 1.5 m."""
    box = Obstacle.from_vertices(np.array([[-4.0, -0.3], [-2.0, -0.3], [-2.0, 0.9], [-4.0, 0.9]]))
    for limit, passes in ((2.0, True), (1.5, False)):
        sc = replace(example1, planner=replace(example1.planner, routes=False, lateral_limit=limit))
        req = request_for(sc, 36.0, 44, (box,))
        plan = replan(req)
        assert plan.ok == passes, (limit, plan.status)
        if passes:
            check_plan(sc, req, plan)
            assert 1.7 < np.abs(plan.dense_states[:, 1]).max() <= limit + 0.05


@pytest.mark.slow
def test_example2_as_in_figure_4_waits_then_passes_shifted():
    """Figure 4: the team stops short of the box sliding down across its line, waits, then
    passes above it shifted up by at most 1 m (within the figure's y in [-2, 2]) and catches
    up. Planned by the paper's MILP (no route stage) within a 1 m lateral limit; held to the
    line's heading instead it waited on the line until 45.5 s, with 106 of 360 robot-steps on
    the fallback law; plain Example 2 swerves over the box to y = 3.2."""
    from sim.scenario_file import load_scenario
    from tests.conftest import SCENARIOS

    sc = load_scenario(str(SCENARIOS / "example2_paper.toml"))
    assert not sc.planner.routes and sc.planner.lateral_limit == 1.0
    _, m, log = run(sc)
    assert_no_collision(sc, sc.obstacles, log)
    t, ref = log["t"], log["reference"]
    assert 0.5 < ref[:, 0, 1].max() <= 1.05 and ref[:, 0, 1].min() > -0.05  # shifted up, at most 1 m
    assert np.abs(log["dense_state"][log["dense_t"] > 15.0][..., 1]).max() < 2.1  # the figure's range
    rest = t[np.abs(ref[:, 0, 3]) < 0.02]
    assert len(rest) >= 10 and 26.0 < rest.min() and rest.max() < 40.0  # a wait of 5 s or more
    passes = t[np.flatnonzero(log["state"][:, :, 0].min(axis=1) > 0.5)[0]]
    assert rest.max() < passes < 46.0
    # The paper's controller has no gain at rest (its LPV model is in the reference's speed):
    # the fallback law holds the robots only while their places rest.
    assert np.all(np.abs(ref[log["fallback"]][:, 3]) < 0.3)
    assert m.formation_error < 0.1 and m.tracking_error < 0.1


@pytest.mark.slow
def test_a_detour_no_longer_needed_is_dropped(example1):
    """After the obstacle was removed the team followed its detour to the end (t = 59.5 s).
    Now it rejoins the original reference as soon as it can, and says why."""
    with Simulation(example1) as sim:
        sim.run(39.0)
        assert sim.avoidance.plan is not None and sim.avoidance.plan.t_end > 55.0
        sim.set_obstacles([])
        sim.run(14.0)
        log = log_arrays(sim)
    event = sim.avoidance.events[-1]
    assert (event.t, event.reason, event.action) == (39.0, "detour no longer needed", "new plan")
    late = log["t"] >= 52.0
    np.testing.assert_allclose(log["reference"][late, 0], log["original_reference"][late], atol=1e-6)
    assert np.all(np.abs(log["input"]) <= example1.params.u_max_array + 1e-12)


@pytest.mark.slow
def test_a_box_dragged_clear_mid_detour_drops_the_detour(example1):
    """Issue 23: a box put 10 m ahead of the team at 3 s is planned round; dragged clear
    (to y = 7) at 9.5 s, the detour stayed, with "no way round: the team is shut in by the
    obstacles - kept last plan": the rejoin plan was aimed 40 s on, at the far side of
    Example 1's wall. Now the detour is dropped: the team is back on the original reference
    within the plan's length, and no event says the team is shut in."""
    with Simulation(example1) as sim:
        sim.run(3.0)
        lead = sim.state[0]
        centre = lead[:2] + 10.0 * np.array([np.cos(lead[2]), np.sin(lead[2])])
        box = Obstacle.from_vertices(np.array([[-0.75, -0.75], [0.75, -0.75], [0.75, 0.75], [-0.75, 0.75]]) + centre)
        wall = list(sim.obstacles)
        sim.set_obstacles([*wall, box])
        sim.run(6.5)
        assert sim.avoidance.plan is not None and sim.avoidance.plan.status == "optimal"
        sim.set_obstacles([*wall, box.translated(np.array([0.0, 7.0 - centre[1]]))])
        sim.run(15.0)
        log = log_arrays(sim)
    events = [(e.t, e.reason, e.action) for e in sim.avoidance.events]
    assert (9.5, "detour no longer needed", "new plan") in events, events
    assert not any("shut in" in e.status for e in sim.avoidance.events)
    late = (log["t"] >= 24.0) & (log["t"] <= 30.0)  # before the wall's own replan at 36.5 s
    np.testing.assert_allclose(log["reference"][late, 0], log["original_reference"][late], atol=1e-6)


def test_a_region_is_simplified_only_to_a_polygon_that_holds_it():
    """The route graph's regions are replaced by fewer-cornered polygons when it grows too
    large (40 obstacles of 64 corners made a load run for minutes): each must hold the
    region whole, or a route round it could cut through the obstacle."""
    from scipy.spatial import ConvexHull

    from sim.routes import circumscribed

    rng = np.random.default_rng(3)
    for _ in range(50):
        points = rng.normal(size=(80, 2)) * rng.uniform(0.2, 5.0, size=2) + rng.uniform(-50, 50, size=2)
        region = points[ConvexHull(points).vertices]
        for corners in (8, 11):
            simple = circumscribed(region, corners)
            assert len(simple) == min(corners, len(region)) or len(region) <= corners
            edges = np.roll(simple, -1, axis=0) - simple
            normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
            outside = np.einsum("fk,pfk->pf", normals, region[:, None, :] - simple[None])
            assert outside.max() <= 1e-9 * np.abs(region).max() ** 2  # every corner inside
            hull = ConvexHull(simple)
            assert hull.volume <= 2.0 * ConvexHull(region).volume  # and not much larger
