"""Closed loops on the nonlinear model with true parameters off the nominal ones:
tracking and formation errors shrink below stated bounds and the torques stay within
their limits; Theorem 1 on the LPV model; determinism."""

from dataclasses import replace

import numpy as np
import pytest

from sim.formation import Formation
from sim.log import formation_error, sign_changes
from sim.reference import Circle, WaypointPath
from sim.simulation import Simulation
from sim.theorem import altered, check_theorem
from tests.conftest import run


def assert_within_limits(scenario, log):
    assert np.all(np.abs(log["input"]) <= scenario.params.u_max_array + 1e-12)


def moved_to(scenario, reference, rotate=False):
    """The scenario's robots, placed relative to a new reference's start as they were."""
    start = reference.state(np.zeros(1))[0]
    old = scenario.reference.state(np.zeros(1))[0]
    init = np.array(scenario.initial_states)
    init[:, :2] += start[:2] - old[:2]
    init[:, 2] += start[2] - old[2]
    f = scenario.formation
    return replace(
        scenario,
        reference=reference,
        initial_states=init,
        obstacles=(),
        formation=Formation(f.n_robots, f.edges, f.offsets, rotate),
    )


def test_example1_without_obstacle_converges(example1):
    sc = replace(example1, obstacles=())
    _, m, log = run(sc, 40.0)
    assert_within_limits(sc, log)
    assert m.sdp_fallbacks == 0
    assert m.formation_error < 1e-3 and m.tracking_error < 1e-3
    # The errors shrink: after 20 s every robot is within 5 cm of its place and stays there.
    track = np.linalg.norm(log["state"][..., :2] - log["reference"][..., :2], axis=-1)
    assert track[0].max() > 0.9
    assert track[log["t"] >= 20.0].max() < 0.05


@pytest.mark.parametrize("corner", [(1, 1), (-1, -1), (1, -1), (-1, 1)])
def test_converges_with_parameters_off_by_the_full_bound(example1, corner):
    sc = replace(example1, obstacles=(), param_error=np.tile(np.array(corner, float), (3, 1)))
    sim, m, log = run(sc, 40.0)
    np.testing.assert_allclose(np.abs(sim.team.dbeta), np.tile(sc.params.dbeta_max, (3, 1)))
    assert_within_limits(sc, log)
    assert m.formation_error < 1e-2 and m.tracking_error < 1e-2


@pytest.mark.slow
@pytest.mark.parametrize("rotate", [False, True])
def test_circle_reference(example1, rotate):
    sc = moved_to(example1, Circle((0.0, 0.0), 10.0, 1.0, -np.pi / 2), rotate)
    _, m, log = run(sc, 40.0)
    assert_within_limits(sc, log)
    assert m.formation_error < 1e-2 and m.tracking_error < 1e-2
    # The team really goes round: the leader has turned by 40 s / 10 s = 4 rad.
    heading = np.unwrap(log["reference"][:, 0, 2])
    assert heading[-1] - heading[0] > 3.5
    if rotate:
        # Robots 2 and 3 sit at their offsets in the leader's frame, not the world's.
        lead = log["state"][-1, 0]
        rot = np.array([[np.cos(lead[2]), -np.sin(lead[2])], [np.sin(lead[2]), np.cos(lead[2])]])
        rel = (log["state"][-1, 1:, :2] - lead[:2]) @ rot
        np.testing.assert_allclose(rel, sc.formation.places[1:], atol=0.05)


@pytest.mark.slow
def test_waypoint_reference(example1):
    sc = moved_to(example1, WaypointPath(((0.0, -10.0), (15.0, -5.0), (25.0, 5.0), (40.0, 0.0))))
    log = run(sc, 30.0)[2]
    assert_within_limits(sc, log)
    err = [
        formation_error(s[:, :2], p[:, :2], sc.formation.edges)
        for s, p in zip(log["state"], log["reference"], strict=True)
    ]
    assert max(err[-10:]) < 0.05


@pytest.mark.slow
def test_theorem_1_holds_on_the_lpv_model(example1):
    """Against the worst disturbance w = c w* (29): the summed inequality holds, and the
    per-step decrease of the proof fails only on the first moves, where the input bound
    (27e) binds (the paper's Remark 5), never later."""
    for c in (0.5, 1.0, 3.0):
        res = check_theorem(example1, 40, c)
        assert res.fallbacks == 0
        assert res.holds, (res.lhs, res.j0)
        assert res.ratio < 1.0
        assert all(f.k <= 3 and f.explained for f in res.failures), res.failures
    assert check_theorem(example1, 40, 2.0, seed=1, random_w=True).holds
    # Vanishing disturbance: asymptotic stability.
    assert check_theorem(example1, 50, 0.0, seed=1).final_error < 1e-3


@pytest.mark.parametrize(
    ("what", "alter"),
    [
        ("no feedback", altered(input_gain=0.0)),
        ("inputs x0.5", altered(input_gain=0.5)),
        ("inputs x1.5", altered(input_gain=1.5)),
        ("a certificate shrunk x0.8", altered(shrink=0.8)),
    ],
)
def test_the_theorem_check_fails_for_a_controller_it_does_not_cover(example1, what, alter):
    """Issue 25: the verdict read only the summed inequality, which all but the first meet;
    a shrunk certificate (alpha2 and Z x0.8) or inputs x0.7 / x2.5 were said to satisfy
    Theorem 1. Now each fails it by per-step failures that the input bound does not explain."""
    res = check_theorem(example1, 40, 1.0, alter=alter)
    assert res.fallbacks == 0 or what == "no feedback"
    assert not res.holds and res.unexplained, res.failures
    assert all(not f.explained for f in res.unexplained)
    if what != "no feedback":
        assert res.summed  # the old verdict: "holds"


@pytest.mark.parametrize("name", ["example1", "example2"])
def test_the_paper_examples_meet_theorem_1_with_each_failure_explained(name):
    """Unmodified, (D) fails only on the first moves, where the input bound binds, and the
    same steps with the bound lifted meet it (Remark 5): the verdict holds."""
    from sim.scenario_file import find_scenario, load_scenario

    res = check_theorem(load_scenario(find_scenario(name)), 40, 1.0)
    assert res.holds and res.failures and not res.unexplained
    assert [f.k for f in res.failures] == list(range(len(res.failures))) and len(res.failures) <= 4
    assert all("(27e)" in f.reason and "lifted, (D) holds" in f.reason for f in res.failures)


def test_same_seed_same_log(example1):
    sc = replace(example1, param_error=None, seed=7)
    logs = [run(sc, 5.0)[2] for _ in range(2)]
    for key in ("state", "input", "dense_state", "reference"):
        np.testing.assert_array_equal(logs[0][key], logs[1][key])
    other = run(replace(sc, seed=8), 5.0)[2]
    assert not np.array_equal(other["state"], logs[0]["state"])


def test_changes_between_steps(example1):
    with Simulation(replace(example1, obstacles=())) as sim:
        sim.run(2.0)
        sim.set_weights(replace(sim.weights, gamma=1e-3))
        rec = sim.step()
        assert rec.decision.fallback.all()
        assert np.all(np.abs(rec.decision.u) <= example1.params.u_max_array)
        sim.set_weights(replace(sim.weights, gamma=1.2))
        assert not sim.step().decision.fallback.any()


def test_the_measured_l2_gain_is_within_gamma(example1):
    """From rest (J*(0) = 0) Theorem 1 bounds the gain from w to z by gamma sqrt(r)."""
    from sim.theorem import measured_gain

    gain, bound = measured_gain(example1, 30)
    assert bound == pytest.approx(1.2)
    assert 0.05 < gain < bound


@pytest.mark.parametrize(
    "plant, model, most",
    [("continuous", "euler", None), ("euler", "euler", 8), ("continuous", "hold", 8)],
)
def test_u2_chatters_only_where_the_plant_outruns_the_model(example1, plant, model, most):
    """Issue 25 item 3: with the paper's Euler model (4) against the continuous plant, u2
    changes sign at almost every one of the first 30 samples (27-29 per robot); with the
    plant the model describes ("euler", as the paper's figures show) or the model with the
    held torque's turn ("hold"), at most 8, and u2 stays inside its limit after the first move."""
    sc = replace(example1, plant=plant, controller=replace(example1.controller, model=model))
    _, _, log = run(sc, 15.0)
    u2 = log["input"][:30, :, 1]
    flips = sign_changes(u2)
    assert_within_limits(sc, log)
    if most is None:
        assert min(flips) >= 25, flips
    else:
        assert max(flips) <= most, flips
        assert np.abs(u2[1:]).max() < sc.params.u_max_array[1] - 1e-3
