"""The closed loop stays safe and live: regression tests for the cases that once collided,
froze or stranded the team, each checked in continuous time (dense states, radius
included) and against the torque limits."""

from dataclasses import replace

import numpy as np
import pytest

from sim.avoidance import stopping_plan
from sim.formation import Formation
from sim.obstacles import Obstacle
from sim.planner import PlannedReference
from sim.reference import StraightLine, place_states, rotation
from sim.scenario_file import load_scenario
from tests.conftest import SCENARIOS, run
from tests.geometry import disc_outside


def assert_safe(scenario, log):
    """No disc ever overlaps an obstacle (independent check on every substep) and no
    torque exceeds its limit."""
    for o in scenario.obstacles:
        assert disc_outside(o, log["dense_state"][..., :2], log["dense_t"], scenario.radii)
    assert np.all(np.abs(log["input"]) <= scenario.params.u_max_array + 1e-12)


def turning(scenario):
    f = scenario.formation
    return replace(scenario, formation=Formation(f.n_robots, f.edges, f.offsets, True))


def test_place_rates_are_one_sided_at_a_junction(example1):
    """Across the start of a regenerated reference the leader's input jumps. Each place's
    rates must be those of its own piece: checked against forward differences of the
    place's position taken inside the piece (never across the junction)."""
    places = np.array([[0.0, 0.0], [-2.0, 1.0], [-2.0, -1.0]])
    base = StraightLine((-50.0, 0.0), 0.0, 1.0)
    start = base.state(np.array([10.0]))[0]
    ref = PlannedReference(base, stopping_plan(start, example1.params, 0.5, 10.0, 8))
    h = 1e-4

    def position(t):
        xi = ref.state(t)
        return xi[..., None, :2] + np.einsum("...ij,nj->...ni", rotation(xi[..., 2]), places)

    for t in (9.5, 10.0, 10.5, 11.0, 13.0, 14.0):
        xi, rates = place_states(ref, places, np.array([t]), True)
        p = [position(np.array([t + k * h]))[0] for k in range(4)]
        v1 = (-11 * p[0] + 18 * p[1] - 9 * p[2] + 2 * p[3]) / (6 * h)
        v2 = (2 * p[0] - 5 * p[1] + 4 * p[2] - p[3]) / h**2
        speed = np.linalg.norm(v1, axis=1)
        np.testing.assert_allclose(np.abs(xi[0, :, 3]), speed, atol=1e-5)
        accel = np.sum(v1 * v2, axis=1) / np.maximum(speed, 1e-9) * np.sign(xi[0, :, 3])
        np.testing.assert_allclose(rates[0, :, 0], accel, atol=1e-2)
        # The braking leader asks its followers for torques of the same order, never ten times more.
        assert np.all(np.abs(rates[0] / example1.params.beta_nominal) <= 2.5 * example1.params.u_max_array)


@pytest.mark.slow
def test_turning_offsets_round_an_obstacle_on_a_circle():
    """scenarios/circle.toml with offsets that turn with the heading: once a robot inside
    the box (clearance -0.19 m), 179 fallbacks, formation error 10.6 m."""
    sc = turning(load_scenario(str(SCENARIOS / "circle.toml")))
    _, m, log = run(sc, 60.0)
    assert_safe(sc, log)
    assert m.replans >= 1
    assert m.sdp_fallbacks == 0
    assert m.formation_error < 0.02 and m.tracking_error < 0.02


def with_robot(scenario, i, initial):
    init = np.array(scenario.initial_states)
    init[i] = initial
    return replace(scenario, initial_states=init)


def test_a_robot_facing_away_is_driven_to_its_place(example1):
    """Robot 2 facing away, 1.4 m from its place: its SDP is infeasible (Omega(k) spans a
    heading error of 3.1 rad); it once sat still for ever (formation error 61.9 m)."""
    sc = with_robot(replace(example1, obstacles=()), 1, [-53.0, 2.0, 3.1, 0.0, 0.0])
    _, m, log = run(sc, 40.0)
    assert_safe(sc, log)
    assert log["fallback"][0, 1]
    assert "(27d)" in log["sdp_reason"][0, 1]
    assert np.any(np.abs(log["input"][:4, 1]) > 0.5)  # it moves at once
    # The fallback hands back to the SDP once the robot has turned round.
    assert not log["fallback"][-20:, 1].any()
    assert m.formation_error < 1e-3 and m.tracking_error < 1e-3


@pytest.mark.slow
def test_weights_the_sdp_cannot_meet_still_move_the_team(example1):
    """q1 = q2 = 20 at gamma = 1.2: no SDP solves; the team once sat still while its error
    grew. It tracks on the fallback, and the log says gamma is too small."""
    sc = replace(example1, obstacles=(), weights=replace(example1.weights, q1=20.0, q2=20.0))
    _, m, log = run(sc, 30.0)
    assert_safe(sc, log)
    assert log["fallback"].all()
    assert all("gamma too small" in r for r in log["sdp_reason"].ravel())
    assert m.formation_error < 0.05 and m.tracking_error < 0.05


@pytest.mark.slow
def test_a_run_is_the_same_under_load(example1):
    """The planner once stopped on wall-clock time: two runs of one file gave 42 and 25
    failed attempts. With a time limit that binds when the machine is busy, a quiet run
    and one beside two spinning processes must still give the same log, bit for bit."""
    import subprocess
    import sys

    sc = replace(example1, planner=replace(example1.planner, time_limit=0.3))
    quiet = run(sc, 40.0)[2]
    spinners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        busy = run(sc, 40.0)[2]
    finally:
        for p in spinners:
            p.kill()
            p.wait()
    assert len(quiet["replan_t"]) >= 1
    for key in ("state", "input", "dense_state", "reference", "replan_t", "replan_status", "plan_state"):
        np.testing.assert_array_equal(quiet[key], busy[key], err_msg=key)


@pytest.mark.slow
def test_a_way_round_further_aside_than_three_metres_is_found(example1):
    """A 7 m wide box across the path: the nearest way round is 4.5 m aside, beyond the
    MILP's old fixed 3 m trust region; the team stopped short and waited for ever."""
    box = Obstacle.from_vertices(np.array([[-1.0, -4.0], [1.0, -4.0], [1.0, 3.0], [-1.0, 3.0]]))
    sc = replace(example1, obstacles=(box,))
    _, m, log = run(sc, 70.0)
    assert_safe(sc, log)
    assert m.replans >= 1 and m.replan_failures == 0
    assert "stopping" not in set(log["replan_action"])
    assert log["state"][-1, :, 0].min() > 10.0  # past the box, on schedule
    assert m.formation_error < 0.02 and m.tracking_error < 0.02


@pytest.mark.slow
@pytest.mark.parametrize("moving", [False, True])
def test_the_safety_filter_stops_a_robot_short_of_an_obstacle(example1, moving):
    """With replanning off, the reference leads robot 2 into Example 1's strip (or into a
    box sliding across the path). The paper's method alone collides; the filter brakes in
    time, says so, and the controller's inputs are what it applies elsewhere."""
    obstacles = example1.obstacles
    if moving:
        box = Obstacle.from_vertices(np.array([[-3.0, 3.0], [-1.0, 3.0], [-1.0, 5.0], [-3.0, 5.0]]), [0.0, -0.1])
        obstacles = (box,)
    off = replace(example1, obstacles=obstacles, planner=replace(example1.planner, enabled=False))
    unfiltered = replace(off, controller=replace(off.controller, safety_filter=False))
    m0 = run(unfiltered, 56.0)[1]
    assert m0.min_clearance < 0.0 and m0.safety_interventions == 0
    _, m, log = run(off, 56.0)
    assert_safe(off, log)
    assert m.min_clearance > 0.0
    assert m.safety_interventions > 0
    first = int(np.argmax(log["safety_intervention"].any(axis=1)))
    assert first > 0 and not log["safety_intervention"][:first].any()  # nothing until it matters


@pytest.mark.slow
def test_a_collision_is_never_silent(tmp_path):
    """`formation-sim run` once printed a collision as an ordinary line and exited 0. Now it
    names the robot, the time and the depth, and exits 3 unless --allow-collision."""
    import json
    import subprocess
    import sys

    text = (SCENARIOS / "example1.toml").read_text()
    text = text.replace("[weights]", "[planner]\nenabled = false\n\n[controller]\nsafety_filter = false\n\n[weights]")
    scenario = tmp_path / "into_the_strip.toml"
    scenario.write_text(text)

    def cli(*extra):
        cmd = [
            sys.executable,
            "-m",
            "formation_sim",
            "run",
            str(scenario),
            "--out",
            str(tmp_path / "out"),
            "--duration",
            "56",
        ]
        return subprocess.run([*cmd, *extra], capture_output=True, text=True)

    proc = cli()
    assert proc.returncode == 3, proc.stderr
    assert "COLLISION: robot 2 overlapped an obstacle from t = " in proc.stderr and "m deep" in proc.stderr
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())  # the log is kept
    episodes = summary["metrics"]["collisions"]
    # The leader (on y = 0, the strip's edge) and robot 2 (at y = 1) go in; robot 3 (y = -1) does not.
    assert summary["metrics"]["collided"] and sorted(c["robot"] for c in episodes) == [1, 2]
    assert all(45.0 < c["t_start"] < 52.0 for c in episodes)
    assert np.isclose(max(c["depth"] for c in episodes), -summary["metrics"]["min_clearance"])
    assert cli("--allow-collision").returncode == 0


@pytest.mark.parametrize("t0", [36.0, 38.0])
def test_plans_keep_every_place_within_its_torque_limits(example1, t0):
    """With offsets that turn with the heading, an outer robot's place speeds up as the
    leader turns. Round a 7 m wide box the planner bounded the leader's torques alone and
    asked robot 3's place for 2.3 times its limit. Checked independently: the places'
    speeds along the plan, differentiated, against beta u_max."""
    from formation_sim.bench import request_for
    from sim.planner import replan

    box = Obstacle.from_vertices(np.array([[-1.0, -4.0], [1.0, -4.0], [1.0, 3.0], [-1.0, 3.0]]))
    sc = turning(example1)
    plan = replan(request_for(sc, t0, 46, (box,)))
    assert plan.ok, plan.status
    ref = PlannedReference(sc.reference, plan)
    beta, u_max = sc.params.beta_nominal, sc.params.u_max_array
    samples = plan.t0 + plan.period * np.arange(len(plan.inputs))
    h = 1e-4
    for t in samples:  # one-sided differences, inside each period
        xi = [place_states(ref, sc.formation.places, np.array([t + k * h]), True)[0][0] for k in range(3)]
        accel = (-3 * xi[0][:, 3:5] + 4 * xi[1][:, 3:5] - xi[2][:, 3:5]) / (2 * h)
        assert np.all(np.abs(accel / beta) <= u_max * 1.01), (t, accel / beta)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 2, 3, 4])
def test_random_setups_are_safe_and_arrive(seed):
    """The property over random teams (3-4 robots here, any heading, world or turning
    offsets, 1-2 random obstacles, some moving); `formation-sim bench` runs it over 50
    larger set-ups. No collision (checked independently, densely), no torque beyond a
    limit, every robot within 0.1 m of its place at the end when there is room there."""
    from formation_sim.random_setups import ARRIVAL, ROOM, random_setup

    sc = random_setup(seed, max_robots=4, max_obstacles=2)
    sim, _, log = run(sc)
    assert_safe(sc, log)
    places = sim.places_ahead(sim.t, 0)[0][0][:, :2]
    if all(np.all(o.signed_distance(places, sim.t) > ROOM + sc.radii) for o in sc.obstacles):
        assert np.max(np.linalg.norm(sim.state[:, :2] - places, axis=1)) < ARRIVAL


def test_a_robot_stopped_against_an_obstacle_turns_away(example1):
    """A robot that faces a box from 0.1 m away, its place beside the box: the filter once
    could only brake (v and omega), and the robot stood there for ever. Now it may apply
    the safe input nearest the controller's (turning in place, reversing) and goes round."""
    box = Obstacle.from_vertices(np.array([[0.4, -1.0], [2.0, -1.0], [2.0, 1.0], [0.4, 1.0]]))
    sc = replace(
        example1,
        initial_states=np.array([[0.0, 0.0, 0.0, 0.0, 0.0]]),
        param_error=np.zeros((1, 2)),
        radii=np.array([0.3]),
        formation=Formation(1, (), np.zeros((0, 2))),
        reference=StraightLine((0.0, 2.0), 0.0, 0.3),
        obstacles=(box,),
    )
    _, m, log = run(sc, 40.0)
    assert_safe(sc, log)
    assert m.safety_interventions > 0
    assert m.tracking_error < 0.1


def test_swept_clearance_is_the_least_over_the_whole_motion():
    """`swept_clearance` against a brute-force one: the straight pieces between samples cut
    into 4000, on random convex polygons, static and moving up to about 15 m/s, the
    segments crossing them or not. Exact means never above the brute force (which only
    samples) and below it by no more than its resolution."""
    from sim.obstacles import swept_clearance

    rng = np.random.default_rng(0)
    radii = np.array([0.2, 0.0])
    gaps = []
    for _ in range(150):
        angles = np.sort(rng.uniform(0, 2 * np.pi, rng.integers(3, 7)))
        corners = np.c_[np.cos(angles), np.sin(angles)] * rng.uniform(0.3, 2.0) + rng.normal(0, 1, 2)
        try:
            obstacle = Obstacle.from_vertices(corners, rng.normal(0, 5, 2) * rng.integers(0, 2))
        except ValueError:  # corners too close to a straight line
            continue
        positions, times = rng.normal(0, 3, (4, 2, 2)), np.sort(rng.uniform(0, 1, 4))
        s = np.linspace(0.0, 1.0, 4001)[:, None, None]
        fine_p = np.concatenate([positions[j] + s * (positions[j + 1] - positions[j]) for j in range(3)])
        fine_t = np.concatenate([times[j] + s[:, 0, 0] * (times[j + 1] - times[j]) for j in range(3)])
        # O(t) is O(0) moved by v t: each fine sample against O(0), from the obstacle's view.
        seen = fine_p - fine_t[:, None, None] * obstacle.velocity
        brute = np.min(obstacle.signed_distance(seen, 0.0), axis=0) - radii
        gaps.append(brute - swept_clearance([obstacle], positions, times, radii))
    gaps = np.concatenate(gaps)
    assert len(gaps) > 200 and np.any(gaps > 1e-6)  # enough cases, some between the brute force's samples
    assert np.all(gaps >= -1e-8) and np.all(gaps < 2e-3)


def test_an_obstacle_crossing_a_robot_between_substeps_is_a_collision(example1):
    """A box at 1000 m/s crosses the leader's disc within the first substep (0.05 s). Its
    clearance was only taken at the substeps, where the box is 10 m away on either side:
    the run reported a least clearance of 9.7 m and no collision. It is now a collision,
    as the tests' own check (which follows the relative motion in 1 cm pieces) says."""
    bullet = Obstacle.from_vertices(np.array([[10.0, -0.5], [11.0, -0.5], [11.0, 0.5]]), [-1000.0, 0.0])
    sc = replace(example1, obstacles=(bullet,))
    _, m, log = run(sc, 2.0)
    assert not disc_outside(bullet, log["dense_state"][..., :2], log["dense_t"], sc.radii)
    assert m.collided and m.min_clearance < -0.25  # the leader's centre (radius 0.3) goes through it
    assert log["clearance"][0, 0] < -0.25 and np.all(log["clearance"][0, 1:] > 0)


def test_robots_driving_through_each_other_is_a_collision(example1):
    """Robots 2 and 3 start on each other's side of Example 1's team and cross to their
    places: they drove through each other (centres 7 cm apart, radii 0.3 m) and the run
    said nothing. It is now a collision of the two, as deep as the dense states say
    (checked here on the states cut into 100 pieces a substep). With the team layer off:
    on, it keeps them apart (tests/test_separation.py)."""
    from sim.log import describe_collision

    start = example1.initial_states.copy()
    start[[1, 2]] = start[[2, 1]]
    sc = replace(example1, initial_states=start, obstacles=())
    sc = replace(sc, controller=replace(sc.controller, keep_apart=False))
    _, m, log = run(sc, 10.0)
    p = log["dense_state"][:, 1, :2] - log["dense_state"][:, 2, :2]
    s = np.linspace(0.0, 1.0, 100, endpoint=False)[:, None, None]
    fine = (p[:-1] + s * np.diff(p, axis=0)).reshape(-1, 2)
    depth = sc.radii[1] + sc.radii[2] - np.min(np.linalg.norm(fine, axis=1))
    assert depth > 0.3
    assert m.collided and m.min_separation < 0.0
    (c,) = m.collisions
    assert (c["robot"], c["other_robot"]) == (2, 3) and c["t_start"] < c["t_end"] < 10.0
    assert abs(c["depth"] - depth) < 1e-3 and np.isclose(-m.min_separation, c["depth"])
    assert describe_collision(c).startswith("robot 2 overlapped robot 3 from t = ")
    assert np.all(log["separation"][:, 0] > 0.0)  # the leader is never touched


def test_robot_separation_is_the_least_over_the_whole_motion():
    """`robot_separation` against the motion cut into 1000 pieces an interval, on random
    teams (a crowd of 80 among them, where most pairs are left out), two robots crossing
    between two samples, and an overlap nearer than neither robot's nearest at the start."""
    from sim.simulation import robot_separation

    rng = np.random.default_rng(1)
    # Robots 0 and 1 overlap by 0.5 m, robots 2 and 3 by 0.45 m, and 2 and 3 pass robot 0
    # together, 2 overlapping it by 0.1 m on the way: that overlap is nearer than neither
    # robot's nearest at the start (followed only because it may overlap).
    passing = np.zeros((4, 4, 2))
    passing[:, 1, 0] = 0.1
    passing[:, 2:, 0] = np.linspace(-5.0, 5.0, 4)[:, None]
    passing[:, 2, 1], passing[:, 3, 1] = 0.5, 0.65
    crowd = np.cumsum(rng.normal(0.0, 0.3, (4, 80, 2)), axis=0) + rng.uniform(-6.0, 6.0, (1, 80, 2))
    cases = [rng.normal(0.0, 2.0, (4, n, 2)) for n in (2, 3, 5)] + [passing, crowd]
    for positions in cases:
        n = positions.shape[1]
        radii = rng.uniform(0.1, 0.4, n) if n != 4 else np.full(4, 0.3)
        gap, overlaps = robot_separation(positions, radii)
        s = np.linspace(0.0, 1.0, 1001)[:, None, None]
        fine = np.concatenate([positions[k] + s * (positions[k + 1] - positions[k]) for k in range(3)])
        centre = np.linalg.norm(fine[:, :, None] - fine[:, None, :], axis=-1).min(axis=0)
        brute = centre - radii[:, None] - radii[None, :]
        np.fill_diagonal(brute, np.inf)
        assert np.all(gap <= brute.min(axis=1) + 1e-12) and np.all(gap > brute.min(axis=1) - 1e-2)
        pairs = {(i, j) for i in range(n) for j in range(i + 1, n) if brute[i, j] < 0}
        assert {(i, j) for i, j, _ in overlaps} == pairs
        assert all(abs(depth + brute[i, j]) < 1e-2 for i, j, depth in overlaps)
    crossing = np.array([[[0.0, 0.0], [2.0, 0.1]], [[2.0, 0.0], [0.0, 0.1]]])  # they pass at t = 0.5
    gap, overlaps = robot_separation(crossing, np.array([0.3, 0.3]))
    assert np.allclose(gap, 0.1 - 0.6) and [(i, j) for i, j, _ in overlaps] == [(0, 1)]
    for k in (0, 1):  # 2 m apart at either sample
        assert np.all(robot_separation(crossing[k : k + 1], np.array([0.3, 0.3]))[0] > 1.0)


def test_every_pair_of_overlapping_robots_is_a_collision(example1):
    """Robot 1 overlaps robot 2 by 5 cm and robot 3 by 30 cm at the start. Each robot kept
    only its nearest other robot, so robot 2's overlap with robot 1 (whose nearest is 3)
    was in no episode: the run said robots 1 and 3 touched, and nothing of 1 and 2."""
    start = example1.initial_states.copy()
    start[:, :2] = [[0.0, 0.0], [0.55, 0.0], [-0.3, 0.0]]
    _, m, _ = run(replace(example1, initial_states=start, obstacles=()), 1.0)
    pairs = {(c["robot"], c["other_robot"]) for c in m.collisions}
    assert {(1, 2), (1, 3)} <= pairs and (2, 3) not in pairs


def test_a_run_is_the_same_with_one_blas_thread_or_two(example1):
    """The structured solver's first point once came from BLAS products large enough for
    OpenBLAS to split between its threads: Example 1's states after 8 s differed by 7e-6 m
    between a process with one BLAS thread (the command line's) and one with two (a
    notebook's, a test's). Now the same to the bit."""
    import scipy.linalg  # noqa: F401  (the OpenBLAS the kernel calls, loaded so the limit reaches it)
    from threadpoolctl import threadpool_limits

    logs = []
    for threads in (1, 2):
        with threadpool_limits(threads, user_api="blas"):
            logs.append(run(example1, 8.0)[2])
    assert (logs[0]["sdp_solver"] == "structured").any()
    for key in ("state", "input", "dense_state"):
        np.testing.assert_array_equal(logs[0][key], logs[1][key], err_msg=key)
