"""A second obstacle shape in one class (issue 24, item 6): the disc. The planner keeps the
team out of the polygon round it, the clearances are the disc's own."""

from __future__ import annotations

import tomllib
from dataclasses import replace

import numpy as np
import pytest
import tomli_w

from server.app import create_app
from server.local import free_port
from server.settings import Settings
from sim.log import log_arrays, summary
from sim.obstacles import DISC_FACES, Disc, Obstacle, ObstacleError
from sim.scenario_file import parse_scenario, scenario_toml
from sim.simulation import Simulation
from tests.client import local_client


def test_distances_are_the_discs_own():
    disc = Disc.around(np.array([1.0, 2.0]), 0.5, np.array([1.0, 0.0]))
    pts = np.array([[1.0, 2.0], [1.0, 3.0], [4.0, 6.0]])
    np.testing.assert_allclose(disc.signed_distance(pts, 0.0), [-0.5, 0.5, 4.5])
    np.testing.assert_allclose(disc.signed_distance(pts + np.array([2.0, 0.0]), 2.0), [-0.5, 0.5, 4.5])
    # Along segments, against the distance at 4001 points of each (one passes through).
    rng = np.random.default_rng(3)
    q0, q1 = rng.uniform(-2, 4, (50, 2)), rng.uniform(-2, 4, (50, 2))
    q0[0], q1[0] = [-1.0, 2.0], [3.0, 2.0]
    s = np.linspace(0.0, 1.0, 4001)[:, None, None]
    sampled = disc.signed_distance(q0 + s * (q1 - q0), 0.0).min(axis=0)
    swept = disc.swept_signed_distance(q0, q1)
    assert np.all(swept <= sampled + 1e-12) and np.max(sampled - swept) < 1e-5
    assert swept[0] == pytest.approx(-0.5)


def test_the_planners_polygon_holds_the_disc():
    disc = Disc.around(np.array([-3.0, 1.0]), 1.5)
    angle = np.linspace(0.0, 2 * np.pi, 997)
    rim = disc.middle + 1.5 * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    assert len(disc.normals) == DISC_FACES
    assert np.all(rim @ disc.normals.T <= disc.offsets_at(0.0) + 1e-12)
    far = np.linalg.norm(disc.finite_polygon(0.0) - disc.middle, axis=1).max()
    assert 1.5 < far <= 1.5 / np.cos(np.pi / DISC_FACES) + 1e-9


def test_a_disc_is_read_written_moved_and_logged_back():
    disc = Obstacle.described(centre=np.array([2.0, 0.0]), radius=1.0, velocity=np.array([0.5, 0.0]), at_time=4.0)
    assert isinstance(disc, Disc)
    np.testing.assert_allclose(disc.centre(4.0), [2.0, 0.0])
    back = Obstacle.described(**disc.as_dict())
    assert isinstance(back, Disc) and back.radius == 1.0
    np.testing.assert_allclose(back.middle, disc.middle)
    moved = disc.translated(np.array([0.0, 3.0]))
    np.testing.assert_allclose(moved.centre(0.0), disc.centre(0.0) + np.array([0.0, 3.0]))
    np.testing.assert_allclose(moved.offsets, disc.offsets + 3.0 * disc.normals[:, 1])
    with pytest.raises(ObstacleError, match="radius > 0"):
        Disc.around(np.zeros(2), -1.0)
    with pytest.raises(ObstacleError, match="centre and its radius"):
        Obstacle.described(centre=np.zeros(2))


def disc_example1(example1):
    """Example 1 with a disc on the team's line instead of the strip, read from its file."""
    data = tomllib.loads(scenario_toml(example1))
    data["obstacles"] = [{"centre": [-0.2, 0.3], "radius": 1.2}]
    return parse_scenario(tomli_w.dumps(data))


def test_example1_goes_round_a_disc_without_touching_it(example1):
    """Example 1 with a disc on the team's line instead of the strip: a replan, no contact in
    continuous time (and by hand on the dense states), every robot at its place at the end."""
    sc = disc_example1(example1)
    (disc,) = sc.obstacles
    assert isinstance(disc, Disc)
    with Simulation(sc) as sim:
        sim.run(70.0)
        log, info = log_arrays(sim), summary(sim, 1.0)
    m = info["metrics"]
    assert m["replans"] >= 1 and not m["collided"] and m["min_clearance"] > 0.0
    by_hand = np.linalg.norm(log["dense_state"][:, :, :2] - disc.middle, axis=2) - disc.radius - sc.radii
    assert by_hand.min() > 0.0 and by_hand.min() == pytest.approx(m["min_clearance"], abs=0.02)
    assert m["tracking_error"] < 0.1
    # The file written back reads as the same disc.
    (again,) = parse_scenario(scenario_toml(sc)).obstacles
    assert isinstance(again, Disc) and again.radius == disc.radius


def test_a_disc_over_the_api():
    app = create_app(Settings(viser=False, autoplay=False, port=free_port(), viser_port=free_port()))
    with local_client(app) as client:
        made = client.post("/api/obstacles", json={"centre": [5.0, -1.0], "radius": 0.8})
        assert made.status_code == 201, made.text
        oid = made.json()["id"]
        shown = client.get(f"/api/obstacles/{oid}").json()
        assert shown["radius"] == 0.8 and shown["centre"] == [5.0, -1.0] and len(shown["normals"]) == DISC_FACES
        moved = client.put(f"/api/obstacles/{oid}", json={"position": [6.0, 0.0]}).json()
        assert moved["centre_now"] == pytest.approx([6.0, 0.0]) and moved["radius"] == 0.8
        assert client.post("/api/step").status_code == 200
        # An outside probe: NaN (which Python's JSON reads) was "less than or equal to 1000".
        for text in ('{"centre": [0, 0], "radius": NaN}', '{"centre": [0, 0], "radius": Infinity}'):
            bad = client.post("/api/obstacles", content=text, headers={"Content-Type": "application/json"})
            assert bad.status_code == 422 and "radius must be a finite number" in bad.text, bad.text


def test_the_disc_example_would_collide_without_its_replan(example1):
    """The closed-loop check can fail: with the planner off, the team drives into the disc."""
    sc = disc_example1(example1)
    sc = replace(sc, planner=replace(sc.planner, enabled=False))
    with Simulation(sc) as sim:
        sim.run(60.0)
        m = summary(sim, 1.0)["metrics"]
    assert m["min_clearance"] < 0.0 or m["safety_interventions"] > 0
