"""Scenario files: the paper's examples parse to the paper's numbers; bad files give
messages that name the field and the problem."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sim.obstacles import Obstacle, ObstacleError
from sim.reference import StraightLine
from sim.scenario import ScenarioError
from sim.scenario_file import parse_scenario, scenario_toml

GOOD = """
[[robots]]
initial = [0, 0, 0, 0, 0]
[[robots]]
initial = [-1, 0, 0, 0, 0]
[formation]
edges = [[1, 2]]
offsets = [[-1, 0]]
"""


def test_examples_match_the_paper(example1, example2):
    for sc in (example1, example2):
        assert sc.period == 0.5 and sc.n_robots == 3
        assert (sc.weights.q1, sc.weights.q2, sc.weights.q3, sc.weights.r, sc.weights.gamma) == (2, 1, 1, 1, 1.2)
        assert sc.formation.edges == ((0, 1), (0, 2))
        np.testing.assert_allclose(sc.params.u_max_array, [2, 1])
    np.testing.assert_allclose(example1.reference.state(np.array(10.0)), [-40, 0, 0, 1, 0])
    np.testing.assert_allclose(example2.reference.state(np.array(10.0)), [-20, 0, 0, 1, 0])
    np.testing.assert_allclose(example1.formation.offsets, [[-2, 1], [-2, -1]])
    np.testing.assert_allclose(example2.formation.offsets, [[0, 1], [0, -1]])
    # (44): the strip -1.5 <= x <= 1, y >= 0.
    ob = example1.obstacles[0]
    assert ob.signed_distance(np.array([0.0, 5.0]), 0.0) < 0
    assert ob.signed_distance(np.array([0.0, -0.5]), 0.0) == pytest.approx(0.5)
    # (45): at t = 26 s the box is x in [-0.5, 0.5], y in [-0.1, 0.9], moving down at 0.1 m/s.
    mov = example2.obstacles[0]
    np.testing.assert_allclose(mov.velocity, [0, -0.1])
    poly = mov.polygon(26.0)
    np.testing.assert_allclose(poly.min(axis=0), [-0.5, -0.1], atol=1e-9)
    np.testing.assert_allclose(poly.max(axis=0), [0.5, 0.9], atol=1e-9)
    np.testing.assert_allclose(mov.polygon(36.0).min(axis=0), [-0.5, -1.1], atol=1e-9)


def test_minimal_file_takes_defaults():
    sc = parse_scenario(GOOD)
    assert isinstance(sc.reference, StraightLine)
    assert sc.param_error is None and sc.obstacles == ()


BAD = [
    ("[[robots]\n", "not valid TOML"),
    ("", "robots: expected one"),
    (GOOD.replace("[0, 0, 0, 0, 0]", "[0, 0, 0, 0]"), r"robots\[1\]\.initial: expected 5 numbers, got 4"),
    (GOOD.replace("[0, 0, 0, 0, 0]", '[0, 0, "a", 0, 0]'), r"robots\[1\]\.initial: expected a list of numbers"),
    (GOOD + "[simulation]\nperiod = -1\n", r"simulation\.period: must be >= 0.01"),
    (GOOD + "[simulation]\nperiode = 0.5\n", r"unknown key 'periode' in \[simulation\]"),
    (GOOD + "[weights]\ngamma = 0\n", r"weights\.gamma: must be >= 0.001"),
    (GOOD + "[weights]\nq1 = nan\n", r"weights\.q1: must be finite"),
    (GOOD + "[robot]\nu_max = [2, -1]\n", r"robot\.u_max: torque limits must be > 0"),
    (
        GOOD.replace("[[robots]]\ninitial = [-1", "[[robots]]\nparam_error = [2, 0]\ninitial = [-1"),
        r"robots\[2\]\.param_error: .* must lie in \[-1, 1\]",
    ),
    (
        GOOD.replace("[[robots]]\ninitial = [-1", "[[robots]]\nparam_error = [0.5, 0]\ninitial = [-1"),
        "give param_error for every robot or for none",
    ),
    (GOOD.replace("edges = [[1, 2]]", "edges = [[1, 3]]"), "formation: edge .* outside"),
    (GOOD.replace("offsets = [[-1, 0]]", "offsets = [[-1, 0], [1, 1]]"), "one d_ij per edge"),
    (GOOD.replace("edges = [[1, 2]]\noffsets = [[-1, 0]]", "edges = [[2, 2]]\noffsets = [[-1, 0]]"), "itself"),
    (GOOD + "[reference]\nkind = 'spiral'\n", "reference.kind: expected 'line', 'circle' or 'waypoints'"),
    (GOOD + "[reference]\nkind = 'waypoints'\npoints = [[0, 0]]\n", "at least 2 waypoints"),
    (GOOD + "[reference]\nkind = 'circle'\nradius = 0\n", r"reference\.radius: must be >= 0.5"),
    (GOOD + "[[obstacles]]\nvertices = [[0, 0], [1, 1], [1, 0], [0, 1]]\n", r"obstacles\[1\]: .*convex"),
    (GOOD + "[[obstacles]]\nnormals = [[1, 0], [-1, 0]]\noffsets = [1, -2]\n", r"obstacles\[1\]: .*empty"),
    (GOOD + "[[obstacles]]\nnormals = [[1, 0]]\noffsets = [1, 2]\n", r"obstacles\[1\]\.offsets: expected 1 numbers"),
    (GOOD + "[[obstacles]]\nvertices = [[0, 0], [1, 0], [0, 1]]\nnormals = [[1, 0]]\n", "not both"),
    # A triangle 1e12 m out was refused as "empty" (the clipping's rounding), not for where it is.
    (
        GOOD + "[[obstacles]]\nvertices = [[1e12, -0.5], [1e12, 0.5], [1.1e12, 0.5]]\n",
        r"obstacles\[1\]\.vertices: numbers must be within 100000 m, got 1\.1e\+12",
    ),
    (GOOD + "[[obstacles]]\nnormals = [[1, 0]]\noffsets = [1e6]\n", r"obstacles\[1\]\.offsets: .*within 100000 m"),
    (
        GOOD + "[[obstacles]]\nvertices = [[0, 0], [1, 0], [0, 1]]\nvelocity = [1e9, 0]\n",
        r"obstacles\[1\]\.velocity: .*within 100000 m/s",
    ),
    (GOOD + "[controller]\nworkers = 0\n", r"controller\.workers: must be between 1 and 64"),
    (GOOD + '[controller]\nsolver = "gurobi"\n', r"controller\.solver: expected 'clarabel' or .*, got 'gurobi'"),
    (GOOD + "[controller]\nsolver = 1\n", r"controller\.solver: expected 'clarabel' or 'structured', got 1"),
    (GOOD + "[planner]\nmax_steps = 1.5\n", r"planner\.max_steps: expected a whole number"),
]


@pytest.mark.parametrize(("text", "match"), BAD)
def test_bad_scenarios(text, match):
    with pytest.raises(ScenarioError, match=match):
        parse_scenario(text)


def test_obstacle_from_vertices_either_orientation():
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    for pts in (square, square[::-1]):
        ob = Obstacle.from_vertices(pts)
        assert ob.signed_distance(np.array([0.5, 0.5]), 0.0) == pytest.approx(-0.5)
        assert ob.signed_distance(np.array([2.0, 2.0]), 0.0) == pytest.approx(np.sqrt(2))
        assert ob.signed_distance(np.array([0.5, -0.25]), 0.0) == pytest.approx(0.25)
    with pytest.raises(ObstacleError):
        Obstacle.from_vertices(np.array([[0, 0], [1, 0], [2, 0]], float))


def test_command_line_reports_bad_files_without_traceback(tmp_path: Path):
    bad = tmp_path / "bad.toml"
    bad.write_text(GOOD.replace("[0, 0, 0, 0, 0]", "[0, 0, 0]"))
    for path in (bad, tmp_path / "missing.toml"):
        proc = subprocess.run(
            [sys.executable, "-m", "formation_sim", "run", str(path), "--out", str(tmp_path / "o")],
            capture_output=True,
            text=True,
        )
        assert proc.returncode == 2
        assert "Traceback" not in proc.stderr
        assert str(path) in proc.stderr
    assert (
        "expected 5 numbers, got 3"
        in subprocess.run(
            [sys.executable, "-m", "formation_sim", "run", str(bad), "--out", str(tmp_path / "o")],
            capture_output=True,
            text=True,
        ).stderr
    )


def test_where_an_obstacle_is_for_people(example1):
    # The unbounded strip (44) is drawn and dragged as its finite part: 30 m up from y = 0.
    strip = example1.obstacles[0]
    np.testing.assert_allclose(strip.centre(0.0), [-0.25, 15.0], atol=1e-9)
    box = Obstacle.from_vertices(np.array([[2, 1], [4, 1], [4, 2], [2, 2]], float), velocity=np.array([1.0, 0]))
    np.testing.assert_allclose(box.centre(3.0), [6.0, 1.5])


def test_an_obstacle_round_trips_through_its_one_serialisation():
    """One serialisation and one time shift for obstacles, wherever they are written."""
    from sim.obstacles import Obstacle

    moving = Obstacle.described([[0, 0], [2, 0], [2, 1], [0, 1]], velocity=[0.5, -0.25], at_time=4.0)
    np.testing.assert_allclose(moving.polygon(4.0).min(axis=0), [0.0, 0.0], atol=1e-12)  # as written, at 4 s
    again = Obstacle.described(**moving.as_dict())
    for t in (0.0, 4.0, 9.0):
        np.testing.assert_allclose(again.offsets_at(t), moving.offsets_at(t))
    with pytest.raises(ValueError, match="give vertices"):
        Obstacle.described(normals=[[1.0, 0.0]])


def test_the_sdp_solver_is_chosen_in_the_file_and_written_back():
    sc = parse_scenario(GOOD + '[controller]\nsolver = "clarabel"\n')
    assert sc.controller.solver == "clarabel"
    assert parse_scenario(scenario_toml(sc)).controller.solver == "clarabel"
    assert parse_scenario(GOOD).controller.solver == "structured"  # the default (issue 26)


def test_the_plant_and_the_controllers_model_are_chosen_in_the_file_and_written_back():
    """Issue 25 item 3: [simulation] plant and [controller] model, refused in words when
    unknown; input_bound, the theorem check's own switch, was taken and silently ignored."""
    sc = parse_scenario(GOOD + '[simulation]\nplant = "euler"\n[controller]\nmodel = "hold"\n')
    assert (sc.plant, sc.controller.model) == ("euler", "hold")
    again = parse_scenario(scenario_toml(sc))
    assert (again.plant, again.controller.model) == ("euler", "hold")
    plain = parse_scenario(GOOD)
    assert (plain.plant, plain.controller.model) == ("continuous", "euler")
    with pytest.raises(ScenarioError, match=r"simulation\.plant: expected 'continuous' or 'euler', got 'rk45'"):
        parse_scenario(GOOD + '[simulation]\nplant = "rk45"\n')
    with pytest.raises(ScenarioError, match=r"controller\.model: expected 'euler' or 'hold', got 3"):
        parse_scenario(GOOD + "[controller]\nmodel = 3\n")
    with pytest.raises(ScenarioError, match="input_bound"):
        parse_scenario(GOOD + "[controller]\ninput_bound = false\n")


def test_robots_overlapping_at_the_start_are_refused_by_name():
    """A stranger's run: two robots started on top of each other were taken, a collision
    from the first instant that no controller can avoid."""
    assert parse_scenario(GOOD.replace("initial = [-1, 0,", "initial = [-0.61, 0,")).n_robots == 2  # 1 cm apart
    with pytest.raises(ScenarioError, match=r"robots\[1\] and robots\[2\]: their discs overlap at the start by 0\.1 m"):
        parse_scenario(GOOD.replace("initial = [-1, 0,", "initial = [-0.5, 0,"))
