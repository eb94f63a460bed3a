"""Robots keep apart (issue 22): the bound the team layer's futures rest on, checked against
the true motion at the corners and inside of the parameter box; the layer leaving a team
that is nowhere near contact as the paper has it; symmetric and crowded set-ups that drove
robots through each other, now apart and at their places; formation changes live."""

import io
from dataclasses import replace

import numpy as np
import pytest

from sim.formation import SHAPES, Formation, FormationError, reshaped, shape_places
from sim.reference import StraightLine
from sim.robot import RobotParams, rk4_integrate
from sim.safety import braking_torques
from sim.scenario_file import find_scenario, load_scenario, parse_scenario, scenario_toml
from sim.separation import (
    DELTA,
    PIECES,
    SUBSTEPS,
    Steering,
    checked_gaps,
    futures,
    horizon_steps,
    keep_apart,
    least_gaps,
    steer,
)
from sim.simulation import Simulation
from tests.conftest import run


def true_paths(state, u, beta, params, period, periods, fine=40):
    """The robots' true positions (K, B, 2) every period / fine under u for one period,
    then the braking law as the robots compute it (nominal betas), at true betas beta."""
    x, points = state, [state[:, :2]]
    for k in range(periods):
        uk = u if k == 0 else braking_torques(x, params.beta_nominal, period, params.u_max_array)
        dense = rk4_integrate(x, uk, beta, period, fine)
        points += list(dense[..., :2])
        x = dense[-1]
    return np.stack(points)


def bound_slack(shrink: float, trials: int = 40) -> float:
    """The least margin, over random robots and true betas (the box's corners and inside),
    by which the bound `futures` gives covers the true path; the bound times `shrink`."""
    params, period = RobotParams(), 0.5
    rng = np.random.default_rng(1)
    least = np.inf
    for _ in range(trials):
        n = 6
        state = np.zeros((n, 5))
        state[:, :2] = rng.uniform(-5, 5, (n, 2))
        state[:, 2] = rng.uniform(-np.pi, np.pi, n)
        state[:, 3:5] = rng.uniform([-2.5, -1.5], [2.5, 1.5], (n, 2))
        u = rng.uniform(-1, 1, (n, 2)) * params.u_max_array
        steps = horizon_steps(state, params, period)
        f = futures(state, u, params, period, steps)
        k_times = np.arange(len(f.points)) * period / SUBSTEPS
        for corner in [(-1, -1), (-1, 1), (1, -1), (1, 1), None]:
            frac = rng.uniform(-1, 1, (n, 2)) if corner is None else np.tile(corner, (n, 1)).astype(float)
            piece = np.minimum(((frac[:, 0] + 1) / 2 * PIECES).astype(int), PIECES - 1)
            truth = true_paths(state, u, params.beta_nominal + frac * params.dbeta_max, params, period, steps + 8)
            t = np.arange(len(truth)) * period / 40
            for b in range(n):
                path = f.points[:, b, piece[b]]
                line = np.stack([np.interp(np.minimum(t, k_times[-1]), k_times, path[:, c]) for c in range(2)], -1)
                eps = f.eps[np.minimum(np.searchsorted(k_times, t), len(k_times) - 1), b, piece[b]]
                least = min(least, float(np.min(shrink * eps - np.linalg.norm(truth[:, b] - line, axis=1))))
    return least


def test_the_futures_bound_covers_every_true_path():
    """The true path, for true betas anywhere in the box (3) (corners and inside), followed
    in 1/40 of a period, stays within eps of the piece's path (linear between its samples)
    and beyond the horizon; the bound is not loose by much: halved, it is broken."""
    assert bound_slack(1.0) >= 0.0
    assert bound_slack(0.5, trials=10) < 0.0


def test_least_gaps_is_the_least_distance_less_the_bounds():
    """Against the two paths cut into 200 pieces a sample (every pair of pieces of the box)."""
    params, period = RobotParams(), 0.5
    rng = np.random.default_rng(2)
    for _ in range(20):
        state = np.zeros((2, 5))
        state[:, :2] = rng.uniform(-2, 2, (2, 2))
        state[:, 2:4] = rng.uniform([-np.pi, -1.5], [np.pi, 1.5], (2, 2))
        u = rng.uniform(-1, 1, (2, 2)) * params.u_max_array
        steps = horizon_steps(state, params, period)
        f = futures(state, u, params, period, steps)
        gap = least_gaps(f, np.array([0]), f, np.array([1]))[0]
        s = np.linspace(0, 1, 200)[None, :, None, None]
        a, b = f.points[:, 0], f.points[:, 1]  # (K, PIECES, 2)
        fine_a = a[:-1, None] + s * np.diff(a, axis=0)[:, None]  # (K - 1, 200, PIECES, 2)
        fine_b = b[:-1, None] + s * np.diff(b, axis=0)[:, None]
        dist = np.linalg.norm(fine_a[:, :, :, None] - fine_b[:, :, None, :], axis=-1)
        brute = dist - (f.eps[1:, 0][:, None, :, None] + f.eps[1:, 1][:, None, None, :])
        assert gap <= brute.min() + 1e-9 and gap > brute.min() - 1e-3


def test_far_apart_robots_keep_their_inputs_bit_for_bit():
    params = RobotParams()
    state = np.array([[0.0, 0.0, 0.0, 1.0, 0.0], [0.0, 8.0, 0.0, 1.0, 0.0], [-9.0, 0.0, 0.0, 1.0, 0.0]])
    u = np.array([[2.0, 0.3], [-1.0, 1.0], [0.5, -0.2]])
    out = keep_apart(state, u, params, np.full(3, 0.3), 0.5, [], 0.0)
    assert out.u is not u and np.array_equal(out.u, u) and not out.held.any() and not out.conflicted.any()


def test_two_robots_driving_at_each_other_are_held_and_their_futures_keep_apart():
    """Head-on at 1 m/s each, 4 m apart, both told to speed up: the layer changes their
    inputs, and the futures of what it chose stay apart, by the bound, at any true betas."""
    params = RobotParams()
    state = np.array([[0.0, 0.0, 0.0, 1.0, 0.0], [4.0, 0.05, np.pi, 1.0, 0.0]])
    u = np.array([[2.0, 0.0], [2.0, 0.0]])
    radii = np.full(2, 0.3)
    out = keep_apart(state, u, params, radii, 0.5, [], 0.0)
    assert out.held.all() and out.conflicted.all()
    steps = horizon_steps(state, params, 0.5)
    f = futures(state, out.u, params, 0.5, steps)
    assert least_gaps(f, np.array([0]), f, np.array([1]))[0] >= 0.6
    unfiltered = futures(state, u, params, 0.5, steps)
    assert least_gaps(unfiltered, np.array([0]), unfiltered, np.array([1]))[0] < 0.6


def test_in_random_crowds_the_futures_applied_keep_the_gaps_the_layer_claims():
    """Every pair of the futures the layer applies keeps apart by the bound when both robots'
    least_gap says so. A robot in conflict tried its options against each neighbour by the
    box of its first option's future alone: when that box was clear of a neighbour, every
    option was taken to be, and an option heading into the neighbour could be chosen (2 of
    these 400 crowds, 0.134 m inside the bound in one)."""
    params, period = RobotParams(), 0.5
    checked = 0
    for seed in range(400):
        rng = np.random.default_rng(seed)
        n = int(rng.integers(3, 9))
        side = rng.uniform(2.0, 5.0)
        state = np.zeros((n, 5))
        state[:, :2] = rng.uniform(0, side, (n, 2))
        state[:, 2] = rng.uniform(-np.pi, np.pi, n)
        state[:, 3] = rng.uniform(0, 1.2, n)
        state[:, 4] = rng.uniform(-0.5, 0.5, n)
        u = rng.uniform(-1, 1, (n, 2)) * params.u_max_array
        centres = np.linalg.norm(state[:, None, :2] - state[None, :, :2], axis=2) + 10 * np.eye(n)
        if centres.min() < 0.7:  # discs (r = 0.3) not yet apart by DELTA
            continue
        radii = np.full(n, 0.3)
        out = keep_apart(state, u, params, radii, period, [], 0.0)
        f = futures(state, out.u, params, period, horizon_steps(state, params, period))
        pi, pj = np.triu_indices(n, 1)
        gap_now = np.linalg.norm(state[pi, :2] - state[pj, :2], axis=1) - 0.6
        need = 0.6 + np.minimum(DELTA, gap_now / 2)
        gaps = least_gaps(f, pi, f, pj) - need
        claimed = (out.least_gap[pi] >= 0.0) & (out.least_gap[pj] >= 0.0)
        assert np.all(gaps[claimed] >= -1e-9), (seed, pi[claimed][gaps[claimed] < 0], gaps[claimed].min())
        checked += int(out.held.any())
    assert checked >= 50  # crowds where the layer did change inputs


def test_a_robot_rejoining_from_just_behind_its_place_gets_back_to_it():
    """Random set-up 2's robot 3 at 64 s, 1.2 m behind and beside its place (0.81 m/s
    straight on), rejoining with the way clear: aimed at the place itself it weaved about the
    place's path 1.0-1.45 m off and never came within REJOIN_NEAR (rejoining to the end);
    aimed ahead of the place it is back within 5 s."""
    params, period = RobotParams(), 0.5
    beta = params.beta_nominal + np.array([-0.363214, -0.90197322]) * params.dbeta_max
    state = np.array([[-1.07, -0.53, -0.50, 0.95, 0.39]])
    last = Steering(np.full(1, -1), np.ones(1, bool), np.zeros(1, bool), np.zeros(1, bool))
    no = np.zeros(1, bool)
    for k in range(10):
        place = np.array([[0.81 * k * period, 0.0, 0.0, 0.81, 0.0]])
        trail = place[None, :, :2]
        u, last = steer(state, place, trail, np.zeros((1, 2)), np.full(1, 0.3), params, period, last, no, no, [], 0.0)
        if not last.rejoining[0]:
            break
        state = rk4_integrate(state, u, beta[None], period, 10)[-1]
    assert not last.rejoining[0], np.hypot(*(place[0, :2] - state[0, :2]))


def swapped_example1(example1):
    start = example1.initial_states.copy()
    start[[1, 2]] = start[[2, 1]]
    return replace(example1, initial_states=start, obstacles=())


def test_robots_started_on_each_others_side_pass_without_touching(example1):
    """Robots 2 and 3 of Example 1 started on each other's side drove through each other
    (0.539 m deep) to their places; now they pass apart and every robot is at its place."""
    _, m, _ = run(swapped_example1(example1), 40.0)
    assert m.min_separation > 0.0 and not m.collided
    assert m.apart_interventions + m.giving_way > 0
    assert m.tracking_error < 0.1


def test_the_live_status_says_which_robot_the_layer_held_and_why(example1):
    from session.loop import SimulationLoop
    from session.status import status_text

    loop = SimulationLoop(swapped_example1(example1), autoplay=False)
    try:
        notes = []
        for _ in range(30):
            snap = loop.step_once()
            notes += [n for n in snap.team_notes if n]
            if any("held back to keep apart from robot" in n for n in snap.team_notes):
                break
        assert any("held back to keep apart from robot" in n for n in notes), notes
        text = status_text(snap, snap.t, None)
        assert "held back to keep apart from robot" in text and "team layer held" in text
        assert snap.apart_interventions > 0
    finally:
        loop.stop()


def test_the_layer_switched_off_lets_them_collide_and_says_so(example1):
    sc = swapped_example1(example1)
    _, m, _ = run(replace(sc, controller=replace(sc.controller, keep_apart=False)), 10.0)
    assert m.collided and m.min_separation < -0.3 and m.apart_interventions == 0


def test_example1_is_the_papers_where_no_robot_comes_near_another(example1):
    """The layer never acts in Example 1: its log is the one without it, to the bit."""
    on = run(example1, 45.0)[2]
    off = run(replace(example1, controller=replace(example1.controller, keep_apart=False)), 45.0)[2]
    assert not on["apart_intervention"].any() and np.all(on["giving_way"] < 0)
    for key in ("state", "input", "dense_state"):
        assert np.array_equal(on[key], off[key]), key


def team(places, starts, speed=0.5, duration=40.0, headings=None):
    """A star formation (every robot's edge to the leader) on a straight reference from the
    origin, started at `starts` (at rest, facing `headings`), no obstacles."""

    base = load_scenario(find_scenario("example1"))
    places, starts = np.asarray(places, float), np.asarray(starts, float)
    n = len(places)
    initial = np.zeros((n, 5))
    initial[:, :2] = starts
    if headings is not None:
        initial[:, 2] = headings
    return replace(
        base,
        name="crowd",
        formation=Formation(n, tuple((0, j) for j in range(1, n)), places[1:] - places[0]),
        initial_states=initial,
        radii=np.full(n, 0.3),
        param_error=np.tile([1.0, -1.0], (n, 1)),
        reference=StraightLine((0.0, 0.0), 0.0, speed),
        obstacles=(),
        duration=duration,
    )


RING = np.linspace(0, 2 * np.pi, 7)[:-1]
CROWDS = {
    "swap abreast": team([[0, 0], [0, 1.5], [0, -1.5]], [[0, 0], [0, -1.5], [0, 1.5]]),
    "head-on in a column": team([[0, 0], [-3, 0]], [[-3, 0], [0, 0]]),
    "opposite corners of a square": team([[0, 0], [-2, 2], [-2, 0], [0, 2]], [[-2, 2], [0, 0], [0, 2], [-2, 0]]),
    "a robot parked on another's way": team([[0, 0], [-2, 0], [-4, 0]], [[0, 0], [-2, 0], [-1, 0.05]]),
    "the last robot ahead of the leader": team(
        [[0, 0], [-1.5, 0], [-5, 0]], [[0, 0], [-1.5, 0], [1.5, 0.05]], duration=60.0
    ),
    "nine in reverse order": team([[-1.2 * k, 0] for k in range(9)], [[-1.2 * (8 - k), 0] for k in range(9)], 0.5, 80),
    "antipodal ring, facing away": team(
        np.stack([2 * np.cos(RING) - 2, 2 * np.sin(RING)], 1),
        np.stack([2 * np.cos(RING + np.pi) - 2, 2 * np.sin(RING + np.pi)], 1),
        0.3,
        60.0,
        headings=RING,
    ),
    "mirrored: each robot started at its place mirrored about the line": team(
        [[0, 0], [-1.5, 1.5], [-1.5, -1.5], [-3, 0.6]], [[0, 0], [-1.5, -1.5], [-1.5, 1.5], [-3, -0.6]]
    ),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(CROWDS))
def test_crowded_and_symmetric_teams_keep_apart_and_arrive(name):
    _, m, log = run(CROWDS[name])
    assert m.min_separation > 0.0 and not m.collided, m.collisions
    assert m.tracking_error < 0.1
    assert np.max(np.abs(log["input"]) / CROWDS[name].params.u_max_array) <= 1.0 + 1e-12


def test_formation_shapes_keep_their_neighbours_apart():
    for shape in SHAPES[1:]:
        for n in (2, 3, 4, 9, 12):
            p = shape_places(shape, n, 1.5)
            d = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.diag(np.full(n, np.inf))
            assert abs(d.min() - 1.5) < 1e-9 and np.all(p[0] == 0.0), (shape, n)
    f = Formation(4, ((0, 1), (1, 2), (0, 3)), np.zeros((3, 2)) + 1.0)
    v = reshaped(f, "V", 2.0, np.full(4, 0.3))
    assert v.edges == f.edges and np.allclose(v.places, shape_places("V", 4, 2.0))
    assert reshaped(f, "scenario", 2.0, np.full(4, 0.3)) is f
    for bad in (0.7, 25.0, float("nan")):
        with pytest.raises(FormationError, match="spacing"):
            reshaped(f, "column", bad, np.full(4, 0.3))
    with pytest.raises(FormationError, match="unknown formation shape"):
        reshaped(f, "circle", 2.0, np.full(4, 0.3))


def test_a_timed_formation_change_in_a_scenario_file(example1):
    text = scenario_toml(example1) + '\n[[formation_change]]\nt = 5.0\nshape = "column"\nspacing = 2.0\n'
    sc = parse_scenario(text)
    assert [(c.t, c.shape, c.spacing) for c in sc.formation_changes] == [(5.0, "column", 2.0)]
    assert parse_scenario(scenario_toml(sc)).formation_changes == sc.formation_changes
    with Simulation(replace(sc, obstacles=())) as sim:
        sim.run(5.0)
        assert np.allclose(sim.scenario.formation.places, example1.formation.places)
        record = sim.step()  # the step from t = 5 s on has the new places
        assert record.t == 5.0 and np.allclose(
            record.place[:, :2] - record.place[0, :2], shape_places("column", 3, 2.0)
        )
        assert np.allclose(sim.scenario.formation.places, shape_places("column", 3, 2.0))
        assert sim.formation_history == [(5.0, "column", 2.0)]
    for bad, match in (('shape = "ring"', "shape"), ("spacing = 0.1", "spacing"), ("when = 3", "unknown")):
        body = f"\n[[formation_change]]\nt = 1.0\n{bad}\n" + ('shape = "V"\n' if "shape" not in bad else "")
        with pytest.raises(Exception, match=match):
            parse_scenario(scenario_toml(example1) + body)


def test_the_api_changes_the_formation_and_refuses_bad_ones(client_example1):
    c = client_example1
    assert c.get("/api/formation").json()["shape"] == "scenario"
    got = c.put("/api/formation", json={"shape": "line abreast", "spacing": 2.0}).json()
    assert got["shape"] == "line abreast" and np.allclose(got["places"], shape_places("line abreast", 3, 2.0))
    assert c.get("/api/state").json()["formation"]["shape"] == "line abreast"
    for body in (
        {"shape": "ring"},
        {"shape": "V", "spacing": 0.2},
        {"shape": "V", "spacing": "2"},
        {"shape": "V", "spacing": 1e9},
        {"shape": "V", "extra": 1},
    ):
        r = c.put("/api/formation", json=body)
        assert r.status_code == 422, (body, r.status_code)
    assert c.get("/api/formation").json()["shape"] == "line abreast"
    c.post("/api/reset")
    assert c.get("/api/formation").json()["shape"] == "line abreast"  # Reset keeps what is in force


def every_ordered_pair(shapes):
    """A walk through every ordered pair of shapes once (an Euler circuit of the complete
    digraph), starting and ending on the first."""
    todo = {a: [b for b in shapes if b != a] for a in shapes}
    walk, stack = [], [shapes[0]]
    while stack:
        a = stack[-1]
        if todo[a]:
            stack.append(todo[a].pop())
        else:
            walk.append(stack.pop())
    return walk[::-1]


@pytest.mark.slow
def test_live_formation_changes_between_every_pair_of_shapes(client_example1):
    """Through the API, as a user would: a change, 15 s of stepping, the next change, over
    every ordered pair of SHAPES; then the log the server hands out: no two discs ever
    touched (continuous time) and every robot at its place at the end."""
    c = client_example1
    walk = every_ordered_pair(list(SHAPES))
    assert len(walk) == len(SHAPES) * (len(SHAPES) - 1) + 1
    c.put("/api/speed", json={"speed": 100})
    for shape in walk:
        assert c.put("/api/formation", json={"shape": shape, "spacing": 1.6}).status_code == 200
        for _ in range(30):
            c.post("/api/step")
    for _ in range(30):
        c.post("/api/step")
    log = np.load(io.BytesIO(c.get("/api/log.npz").content))
    assert list(log["formation_shape"]) == walk
    assert np.min(log["separation"]) > 0.0
    last = log["state"][-1, :, :2] - log["reference"][-1, :, :2]
    assert np.max(np.linalg.norm(last, axis=1)) < 0.1
    state = c.get("/api/state").json()
    assert state["collisions"] == []


@pytest.fixture
def client_example1():
    from server.app import create_app
    from server.local import free_port
    from server.settings import Settings
    from tests.client import local_client

    app = create_app(Settings(viser=False, autoplay=False, port=free_port(), viser_port=free_port()))
    with local_client(app) as c:
        yield c


@pytest.mark.slow
@pytest.mark.parametrize("n_robots", [12, 50])
def test_the_benchmark_teams_keep_apart_and_arrive(n_robots):
    """The bench's teams in rows of three 1.5 m apart, started off formation (team50 is the
    shipped scenario of 50): no two discs touch, every robot at its place at the end."""
    from formation_sim.bench import team_scenario

    sc = load_scenario(find_scenario("team50")) if n_robots == 50 else team_scenario(n_robots)
    _, m, _ = run(replace(sc, duration=40.0))
    assert m.min_separation > 0.0 and not m.collided, m.collisions
    assert m.tracking_error < 0.1


@pytest.mark.slow
@pytest.mark.parametrize(
    "seeds",
    [range(0, 8), range(8, 33), [k for k in range(33, 58) if k != 56]],
    ids=["bench", "8-32", "33-57 but 56"],
)
def test_random_setups_keep_apart_and_arrive(seeds):
    """The bench's quick set-ups (seeds 0-7: 6 of 8 had robots overlapping, up to 0.52 m
    deep) and 49 more (seed 56 below): no two discs touch, nothing touches an obstacle, no
    torque beyond a limit, every robot within 0.1 m of its place at the end where there is
    room. Seed 50's first plan once never ended in HiGHS (a RINS/RENS sub-MIP: 26+ minutes;
    now 116 s in all)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from formation_sim.random_setups import check_setup

    # Two at a time: half of each run is one Python thread's. Spawned: this process has threads.
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        outcomes = list(pool.map(check_setup, seeds))
    unsafe = [o for o in outcomes if not o.safe]
    assert not unsafe, unsafe
    # Seed 29 (8 robots) once left one robot 2.4 m off its place at the end: rejoining from
    # behind at 1 m/s faster than its place, it was held within about 2 m of it again and
    # again by the robots it closed up on (sim.separation.CATCH_UP). With the structured
    # solver its team is in place 20.5 s after the reference's arrival (random_setups.SETTLE).
    stranded = [o for o in outcomes if not o.arrived]
    assert not stranded, stranded


@pytest.mark.slow
def test_random_setup_56_arrives():
    """Seed 56 since the team layer checks each option's own future (see
    test_in_random_crowds_the_futures_applied_keep_the_gaps_the_layer_claims): robot 5,
    rejoining along its place's path, stopped 0.07 m from an obstacle at 26 s facing a trail
    point behind the obstacle's corner; pursuit asked for straight ahead, the obstacle filter
    braked, and it stood there to the end, 51 m behind (safe, not live). Stopped there, it
    now goes round the obstacle (`detour_points`)."""
    from formation_sim.random_setups import check_setup

    outcome = check_setup(56)
    assert outcome.safe, outcome
    assert outcome.arrived, outcome


def random_futures(rng: np.random.Generator, most: int, spread: float):
    """2..most robots anywhere within +-spread m, any heading, speed and torques: how many
    and their futures (a period of 0.5 s)."""
    params = RobotParams()
    n = int(rng.integers(2, most + 1))
    state = np.zeros((n, 5))
    state[:, :2] = rng.uniform(-spread, spread, (n, 2))
    state[:, 2:5] = rng.uniform([-np.pi, 0.0, -0.5], [np.pi, 1.2, 0.5], (n, 3))
    u = rng.uniform(-1, 1, (n, 2)) * params.u_max_array
    return n, futures(state, u, params, 0.5, horizon_steps(state, params, 0.5))


def test_the_least_gaps_are_the_segment_distances_of_every_pair_of_pieces_to_the_bit():
    """least_gaps in loops (numba) against the same bound in numpy, written out here: the
    origin's distance from each segment of the futures' offset, less both bounds, least over
    the samples and pieces. To the bit, so that the layer's choices are those it made before."""
    from sim.obstacles import point_segment_distance

    rng = np.random.default_rng(3)
    for _ in range(100):
        n, f = random_futures(rng, 8, 3.0)
        ia, ib = rng.integers(0, n, 20), rng.integers(0, n, 20)
        offset = f.points[:, ia, :, None] - f.points[:, ib, None, :]
        centre = point_segment_distance(np.zeros(2), offset[:-1], offset[1:])
        bound = f.eps[1:, ia, :, None] + f.eps[1:, ib, None, :]
        np.testing.assert_array_equal(least_gaps(f, ia, f, ib), np.min(centre - bound, axis=(0, 2, 3)))


def test_the_checked_gaps_are_the_boxes_bound_or_the_least_gaps_to_the_bit():
    """checked_gaps in loops against numpy, written out here: the boxes' distance less their
    largest bounds less need where that is not negative, least_gaps less need where it is.
    To the bit, so that the layer's choices are those it made when it was numpy."""
    rng = np.random.default_rng(4)
    for _ in range(50):
        n, f = random_futures(rng, 11, 6.0)
        ia, ib = rng.integers(0, n, 30), rng.integers(0, n, 30)
        need = rng.uniform(0.2, 1.0, 30)
        apart = np.maximum(np.maximum(f.lo[ib] - f.hi[ia], f.lo[ia] - f.hi[ib]), 0.0)
        boxes = np.linalg.norm(apart, axis=1) - f.eps_max[ia] - f.eps_max[ib] - need
        expected = np.where(boxes < 0.0, least_gaps(f, ia, f, ib) - need, boxes)
        assert (boxes < 0.0).any() and (boxes >= 0.0).any()  # both branches taken
        np.testing.assert_array_equal(checked_gaps(f, ia, f, ib, need), expected)


def test_a_rejoining_robot_facing_an_obstacle_steers_round_it():
    """Random set-up 56's robot 5 stood 0.07 m from an obstacle's face for good, steering
    straight at a point of its place's path beyond it (the obstacle filter braking it). Now
    it steers for a corner of the way round: a leg clear of the obstacle, no nearer it than
    the robot is, and from there on a way to the point. (Independently of `detour_points`'s
    own search: the legs are checked here by sampling.)"""
    from sim.obstacles import Obstacle
    from sim.separation import DETOUR_ROOM, detour_points

    box = Obstacle.from_vertices(np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]), np.zeros(2))
    robot, point, radius = np.array([0.2, -1.37]), np.array([0.0, 3.0]), 0.3  # 0.07 m off its face

    def clearance(a: np.ndarray, b: np.ndarray) -> float:
        along = a + np.linspace(0.0, 1.0, 400)[:, None] * (b - a)
        return float(box.signed_distance(along, 0.0).min()) - radius

    assert clearance(robot, point) < 0  # the straight way goes through it
    corner = detour_points(robot[None], point[None], np.array([radius]), [box], 0.0)[0]
    assert not np.allclose(corner, point)
    assert clearance(robot, corner) >= 0.07 - 1e-3
    assert float(box.signed_distance(corner, 0.0)) > radius + 0.5 * DETOUR_ROOM
    # From the corner the rest of the way round exists: the next corner, then the point.
    after = detour_points(corner[None], point[None], np.array([radius]), [box], 0.0)[0]
    assert np.allclose(after, point) or (clearance(corner, after) > 0 and clearance(after, point) > 0)
