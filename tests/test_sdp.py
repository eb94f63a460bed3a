"""Lemma 1's SDP: every LMI of the returned solution checked by eigenvalues with numpy,
the inputs within bounds; infeasible set-ups give a status, and the loop a fallback."""

import itertools
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

import numpy as np
import pytest
from scipy.optimize import linprog

from sim import structured_sdp
from sim.controller import ControllerSettings, TeamController
from sim.error_model import a_matrix, b1_matrix, b2_matrix, polytope_vertices
from sim.formation import Formation
from sim.robot import RobotParams
from sim.sdp import (
    LMI_TOLERANCE,
    SOLVERS,
    RobotSdp,
    SdpInput,
    Weights,
    error_scale,
    lmi_margins,
    worst_disturbance,
)
from tests.lmi import lmi_min_eigs

P = RobotParams()
T = 0.5
B1, B2 = b1_matrix(T, P.dbeta_max), b2_matrix(T, P.beta_nominal)
Q_I = 2 * (2 + np.sqrt(3))


def random_case(rng, curved: bool):
    v = rng.uniform(0.2, 1.5, 11) if curved else np.ones(11)
    phi = np.cumsum(rng.uniform(-0.1, 0.1, 11)) if curved else np.zeros(11)
    e = rng.normal(size=5) * [1.0, 1.0, 0.2, 0.3, 0.1] * rng.choice([1e-3, 1.0, 3.0])
    a = a_matrix(T, v[0], phi[0], e[2])
    u_d = rng.uniform(-0.5, 0.5, 2) * P.u_max_array
    vertices = polytope_vertices(T, v, phi, (min(e[2], 0) - 0.1, max(e[2], 0) + 0.1))
    return SdpInput(
        hbar=float(rng.uniform(0, 5) * e @ e),
        ae=a @ e,
        vertices=vertices,
        lo=-P.u_max_array - u_d,
        hi=P.u_max_array - u_d,
    )


def certificate_eigs(res, data: SdpInput, weights: Weights) -> dict[str, float]:
    """tests/lmi.py's check of one solution."""
    return lmi_min_eigs(
        Z=res.z,
        Y=res.y,
        alpha1=res.alpha1,
        alpha2=res.alpha2,
        u=res.u,
        Ae=data.ae,
        vertices=data.vertices,
        Hbar=data.hbar,
        lo=data.lo,
        hi=data.hi,
        B1=B1,
        B2=B2,
        Q=Q_I,
        q3=weights.q3,
        gamma=weights.gamma,
        r=weights.r,
    )


@pytest.mark.parametrize("curved", [False, True])
def test_solutions_satisfy_every_lmi(curved):
    rng = np.random.default_rng(11 if curved else 12)
    weights = Weights()
    sdps: dict[int, RobotSdp] = {}
    for _ in range(8):
        data = random_case(rng, curved)
        sdp = sdps.setdefault(len(data.vertices), RobotSdp(B1, B2, len(data.vertices)))
        res = sdp.solve(data, weights, Q_I)
        assert res.ok, res.status
        eigs = certificate_eigs(res, data, weights)
        assert min(eigs.values()) > -LMI_TOLERANCE and eigs["27c"] > 0, eigs
        # P = alpha2 Z^-1 makes (29)'s inverse exist: r I - gamma^-2 B1^T P B1 > 0.
        m = weights.r * np.eye(2) - weights.gamma**-2 * B1.T @ res.p @ B1
        assert np.linalg.eigvalsh(m).min() > 0
        assert np.all(np.isfinite(worst_disturbance(res.p, B1, data.ae + B2 @ res.u, weights)))


def test_cost_bound_is_tight_at_the_optimum():
    # alpha1 >= Hbar + q3 |u|^2 (27a) is active at the optimum (alpha1 is minimised).
    rng = np.random.default_rng(3)
    data = random_case(rng, False)
    res = RobotSdp(B1, B2, len(data.vertices)).solve(data, Weights(), Q_I)
    assert res.alpha1 == pytest.approx(data.hbar + np.sum(res.u**2), rel=1e-5, abs=1e-7)


def test_polytope_contains_every_a_of_the_look_ahead():
    rng = np.random.default_rng(5)
    for _ in range(300):
        h = int(rng.integers(1, 12))
        v = rng.uniform(0, 2, h)
        phi = np.cumsum(rng.uniform(-0.4, 0.4, h))
        lo, hi = -rng.uniform(0, 0.6), rng.uniform(0, 0.6)
        vertices = polytope_vertices(T, v, phi, (lo, hi))
        assert len(vertices) <= 36
        pts = vertices[:, [0, 1, 0, 1], [2, 2, 3, 3]]
        k = rng.integers(h)
        a = a_matrix(T, v[k], phi[k], rng.uniform(lo, hi))
        # A lies in the hull: a convex combination of the vertices reproduces it.
        res = linprog(
            np.zeros(len(pts)),
            A_eq=np.vstack([pts.T, np.ones(len(pts))]),
            b_eq=np.r_[a[[0, 1, 0, 1], [2, 2, 3, 3]], 1.0],
            bounds=(0, None),
        )
        assert res.status == 0
        assert np.allclose(vertices[:, [2, 3, 4]], a[[2, 3, 4]])


def test_straight_reference_needs_three_vertices():
    assert len(polytope_vertices(T, np.ones(11), np.zeros(11), (-0.1, 0.1))) == 3


def test_gamma_far_too_small_is_infeasible_and_falls_back():
    rng = np.random.default_rng(8)
    data = random_case(rng, False)
    tiny = Weights(gamma=1e-3)
    res = RobotSdp(B1, B2, len(data.vertices)).solve(data, tiny, Q_I)
    assert not res.ok
    assert np.all(np.isnan(res.u))

    formation = Formation(2, ((0, 1),), np.array([[-1.0, 0.0]]))
    ctl = TeamController(P, formation, T)
    try:
        places = np.zeros((11, 2, 5))
        places[..., 3] = 1.0
        e = np.array([[0.5, -0.3, 0.1, 0.2, 0.0], [0.1, 0.4, -0.1, 0.0, 0.05]])
        u_place = np.array([[1.9, -0.9], [0.0, 0.0]])
        good = ctl.decide(e, places, u_place, Weights())
        assert not good.fallback.any()
        bad = ctl.decide(e, places, u_place, tiny)
        assert bad.fallback.all()
        # The fallback uses the last gain and stays within the limits.
        assert np.all(np.abs(bad.u) <= P.u_max_array + 1e-12)
        assert np.all(bad.u_tilde >= np.array([d.lo for d in bad.inputs]) - 1e-12)
    finally:
        ctl.close()


def hull_gap(point: np.ndarray, vertices: np.ndarray) -> float:
    """The least 1-norm distance from point (d,) to the convex hull of vertices (L, d): an
    LP, independent of how the polytope was built. As a distance, not a feasibility test:
    on a flat hull (3 vertices in 4 entries, two of them constant) HiGHS called points on
    it infeasible, 6 of Example 1's 237 robot-steps, each at distance 0."""
    n, d = vertices.shape
    cost = np.r_[np.zeros(n), np.ones(2 * d)]
    a_eq = np.block([[vertices.T, np.eye(d), -np.eye(d)], [np.ones((1, n)), np.zeros((1, 2 * d))]])
    res = linprog(cost, A_eq=a_eq, b_eq=np.append(point, 1.0), bounds=[(0, None)] * (n + 2 * d), method="highs")
    assert res.status == 0, res.message
    return float(res.fun)


def in_hull(point: np.ndarray, vertices: np.ndarray) -> bool:
    return hull_gap(point, vertices) <= 1e-9


def test_the_polytope_holds_this_sample_and_the_plants_next(example1):
    """Omega_i(k) must contain A(theta(k)) and A(theta(k + 1)) (the proof of Theorem 1 uses
    both). Built from the Euler prediction e3 + T e5 alone, it missed the plant's e3(k + 1)
    at k = 0 for robot 3 of Example 1 (0.129 rad against a range ending at 0.100): the
    plant also turns within the step by (T^2/2) beta2 u2. Checked here against the next
    state the plant actually reached, as logged, at every robot-step of 40 s."""
    from sim.error_model import a_matrix
    from sim.simulation import Simulation

    assert example1.controller.cover_plant_turn  # the default
    sc = example1  # its obstacles too: the reference is regenerated at 36.5 s
    entries = [(0, 2), (1, 2), (0, 3), (1, 3)]
    with Simulation(sc) as sim:
        sim.run(40.0)
        records = sim.records
    T = sc.period

    def a_entries(rec, i: int) -> np.ndarray:
        e3 = (rec.state[i, 2] - rec.place[i, 2] + np.pi) % (2 * np.pi) - np.pi
        a = a_matrix(T, rec.place[i, 3], rec.place[i, 2], e3)
        return np.array([a[r, c] for r, c in entries])

    checked = 0
    for rec, nxt in itertools.pairwise(records):
        for i, data in enumerate(rec.decision.inputs):
            verts = np.array([[v[r, c] for r, c in entries] for v in data.vertices])
            assert in_hull(a_entries(rec, i), verts), (rec.t, i)
            assert in_hull(a_entries(nxt, i), verts), (rec.t, i, "the plant's next heading error is outside")
            checked += 1
    assert checked == 3 * 79


def test_direct_clarabel_call_solves_the_modelled_problem():
    # The solve skips cvxpy: its data are an affine map read once (sdp.cone_program). The
    # same parameters through cvxpy's own Clarabel path give the same solution.
    rng = np.random.default_rng(21)
    for curved in (False, True):
        data = random_case(rng, curved)
        sdp = RobotSdp(B1, B2, len(data.vertices))
        weights = Weights(q1=3.0, q3=0.5, r=2.0, gamma=1.5)
        res = sdp.solve(data, weights, Q_I, "clarabel")
        theta, scale = sdp.parameters(data, weights, Q_I)
        sdp.model.theta.value = theta
        sdp.model.problem.solve(solver="CLARABEL", tol_gap_abs=1e-9, tol_gap_rel=1e-9, tol_feas=1e-9)
        x = sdp.model.x.value
        assert res.ok and sdp.model.problem.status == "optimal"
        assert res.u == pytest.approx(scale * x[2:4], rel=1e-3, abs=1e-5 * scale)
        assert res.alpha1 + res.alpha2 == pytest.approx(scale**2 * (x[0] + x[1]), rel=1e-4)


@pytest.mark.parametrize("solver", SOLVERS)
def test_threads_give_the_serial_decisions(solver):
    """On threads, or in batches on an executor (a cluster's stand-in), the serial decisions:
    with the structured solver, each robot's solve starts from its own last iterate, which
    the controller keeps, wherever the robot was solved."""
    formation = Formation(3, ((0, 1), (0, 2)), np.array([[-2.0, -1.5], [-2.0, 1.5]]))
    rng = np.random.default_rng(4)
    places = np.zeros((2, 3, 5))
    places[..., 3] = 1.0
    errors = rng.normal(size=(4, 3, 5)) * 0.3
    decisions = []
    with ThreadPoolExecutor(2) as executor:
        for workers, on in ((1, None), (3, None), (2, executor)):
            ctl = TeamController(P, formation, T, ControllerSettings(workers=workers, solver=solver), on)
            try:
                decisions.append([ctl.decide(e, places, np.zeros((3, 2)), Weights()) for e in errors])
            finally:
                ctl.close()
    for serial, *others in zip(*decisions, strict=True):
        assert all(r.iterate is None for r in serial.results)  # 5 kB each: not kept in the records
        for other in others:
            assert np.array_equal(serial.u, other.u)
            assert [r.solver for r in serial.results] == [r.solver for r in other.results]


def test_a_robot_without_a_start_of_its_own_starts_from_the_first_robots(monkeypatch):
    """The first sample: one robot's SDP is solved cold, ahead of the others, which start
    from its iterate (`TeamController._solve_all`): each the cold solve's answer, certified,
    in fewer iterations; on threads as serially."""
    n = 8
    formation = Formation(n, tuple((k - 1, k) for k in range(1, n)), np.tile([-1.5, 0.0], (n - 1, 1)))
    rng = np.random.default_rng(12)
    places = np.zeros((2, n, 5))
    places[..., 3] = 1.0
    # As a team starts (bench.team_scenario): at rest, each robot up to 0.5 m off its place.
    errors = np.column_stack([rng.uniform(-0.5, 0.5, (n, 2)), rng.uniform(-0.1, 0.1, n), -np.ones(n), np.zeros(n)])
    weights = Weights()
    q_i = formation.q_scalar(weights.q1, weights.q2)
    calls: list[tuple[bool, int]] = []
    solve = structured_sdp.solve_cone_program

    def recording(*args):
        found = solve(*args)
        calls.append((args[-1] is not None, found.iterations))
        return found

    monkeypatch.setattr(structured_sdp, "solve_cone_program", recording)
    decisions = []
    for workers in (1, 2):
        calls.clear()
        ctl = TeamController(P, formation, T, ControllerSettings(workers=workers, solver="structured"))
        try:
            decisions.append(ctl.decide(errors, places, np.zeros((n, 2)), weights))
        finally:
            ctl.close()
        assert [warm for warm, _ in calls].count(False) == 1 and len(calls) == n, calls
    assert np.array_equal(decisions[0].u, decisions[1].u)
    shared = [its for warm, its in calls if warm]
    calls.clear()
    sdp = RobotSdp(B1, B2, 3)
    for data, res in zip(decisions[0].inputs, decisions[0].results, strict=True):
        cold = sdp.solve(data, weights, q_i, "structured")
        assert res.solver == cold.solver == "structured"
        eigs = certificate_eigs(res, data, weights)
        assert min(eigs.values()) > -LMI_TOLERANCE and eigs["27c"] > 0, eigs
        s2 = error_scale(data) ** 2
        assert res.alpha1 + res.alpha2 == pytest.approx(cold.alpha1 + cold.alpha2, rel=1e-5, abs=1e-7 * s2)
        assert np.linalg.norm(res.u - cold.u) < 1e-2 * np.sqrt(s2)
    cold_its = [its for _, its in calls]
    assert np.median(shared) <= 0.75 * np.median(cold_its), (shared, cold_its)


def test_the_benchmarks_certificate_check_agrees_with_the_tests():
    rng = np.random.default_rng(5)
    data = random_case(rng, True)
    weights = Weights(q2=2.0, gamma=1.4)
    res = RobotSdp(B1, B2, len(data.vertices)).solve(data, weights, Q_I)
    ours = lmi_margins(res, data, B1, B2, weights, Q_I)
    theirs = certificate_eigs(res, data, weights)
    assert ours.keys() == theirs.keys()
    assert all(ours[k] == pytest.approx(theirs[k], abs=1e-9) for k in ours)
    # A certificate made wrong (Z shrunk) fails both.
    bad = replace(res, z=0.5 * res.z)
    assert min(lmi_margins(bad, data, B1, B2, weights, Q_I).values()) < -LMI_TOLERANCE


@pytest.mark.parametrize("solver", SOLVERS)
def test_a_solve_depends_on_its_input_alone(solver):
    # Each thread's Clarabel solver is reused, its data replaced (RobotSdp.solve): after any
    # other solves, infeasible ones among them, a result must be the one a new solver gives.
    rng = np.random.default_rng(8)
    cases = [
        (random_case(rng, curved=False), Weights(q1=3.0, q3=w, r=2.0, gamma=g))
        for w, g in [(0.5, 1.5), (1e3, 1e-3), (1.0, 1.2), (1e-3, 1e3), (2.0, 0.9)]
    ]
    used = RobotSdp(B1, B2, 3)
    again = [used.solve(data, weights, Q_I, solver) for data, weights in cases]
    assert sum(r.ok for r in again) >= 3 and not all(r.ok for r in again)
    for (data, weights), res in zip(cases, again, strict=True):
        fresh = RobotSdp(B1, B2, 3).solve(data, weights, Q_I, solver)
        assert res.status == fresh.status and res.solver == fresh.solver
        assert np.array_equal(res.u, fresh.u, equal_nan=True) and np.array_equal(res.z, fresh.z, equal_nan=True)


def tight_solution(sdp: RobotSdp, data: SdpInput, weights: Weights) -> tuple[np.ndarray, float]:
    """u and alpha1 + alpha2 of (27) solved through cvxpy's own Clarabel path, tolerances 1e-10."""
    theta, scale = sdp.parameters(data, weights, Q_I)
    sdp.model.theta.value = theta
    sdp.model.problem.solve(solver="CLARABEL", tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    assert sdp.model.problem.status == "optimal"
    x = sdp.model.x.value
    return scale * x[2:4], scale**2 * (x[0] + x[1])


def test_the_structured_solver_agrees_with_clarabel_and_where_they_differ_is_the_nearer():
    rng = np.random.default_rng(31)
    sdps: dict[int, RobotSdp] = {}
    differ, structured = 0, 0
    for k in range(16):
        data = random_case(rng, curved=k % 2 == 1)
        weights = Weights(q1=float(rng.uniform(0.5, 4)), gamma=float(rng.uniform(1.0, 3.0)))
        sdp = sdps.setdefault(len(data.vertices), RobotSdp(B1, B2, len(data.vertices)))
        ours, theirs = sdp.solve(data, weights, Q_I, "structured"), sdp.solve(data, weights, Q_I, "clarabel")
        assert theirs.solver == "clarabel"
        if ours.solver != "structured":  # it did not converge: Clarabel answered, as theirs
            assert ours.status == theirs.status and np.array_equal(ours.u, theirs.u, equal_nan=True)
            continue
        structured += 1
        eigs = certificate_eigs(ours, data, weights)  # tests/lmi.py's own check, not the solver's
        assert min(eigs.values()) > -LMI_TOLERANCE and eigs["27c"] > 0, eigs
        s2 = error_scale(data) ** 2
        assert ours.alpha1 + ours.alpha2 == pytest.approx(theirs.alpha1 + theirs.alpha2, rel=2e-3, abs=1e-4 * s2)
        # The optimum is flat in u (sdp.SOLVER_OPTS): the inputs agree to 1% of the error
        # scale, and where they differ by more than 1e-4 of it, the structured one is the
        # nearer to a solve at tolerances 1e-10.
        du = np.linalg.norm(ours.u - theirs.u) / np.sqrt(s2)
        assert du < 1e-2, du
        if du > 1e-4:
            differ += 1
            u_tight, _ = tight_solution(sdp, data, weights)
            assert np.linalg.norm(ours.u - u_tight) <= np.linalg.norm(theirs.u - u_tight)
    # Measured: 13 of these 16 (curved 12-vertex cases reach the iteration cap; on one of
    # them Clarabel fails too).
    assert structured >= 12 and differ >= 1  # and the comparison with the tight solve is exercised


def test_clarabel_answers_what_the_structured_solver_cannot(monkeypatch):
    rng = np.random.default_rng(8)
    data = random_case(rng, False)
    sdp = RobotSdp(B1, B2, len(data.vertices))
    # Infeasible (gamma far too small): the structured solver stops unconverged, Clarabel
    # says why.
    res = sdp.solve(data, Weights(gamma=1e-3), Q_I, "structured")
    assert not res.ok and res.solver == "clarabel" and "infeasible" in res.status
    # A structured answer whose certificate fails the eigenvalue check is never used.
    good = sdp.solve(data, Weights(), Q_I, "structured")
    assert good.solver == "structured"
    solve = structured_sdp.solve_cone_program

    def shrunk(*args):
        found = solve(*args)
        x = found.x.copy()
        x[1:] *= 0.5  # alpha2, u, Z, Y, S halved: (27b)-(27d) fail
        return replace(found, x=x)

    monkeypatch.setattr(structured_sdp, "solve_cone_program", shrunk)
    res = sdp.solve(data, Weights(), Q_I, "structured")
    assert res.ok and res.solver == "clarabel"
    assert res.certificate_margin >= -LMI_TOLERANCE
    assert res.u == pytest.approx(sdp.solve(data, Weights(), Q_I, "clarabel").u)


def test_structured_solves_on_two_threads_are_the_serial_ones():
    rng = np.random.default_rng(9)
    cases = [random_case(rng, curved=k % 2 == 1) for k in range(8)]
    sdps = {n: RobotSdp(B1, B2, n) for n in {len(c.vertices) for c in cases}}
    serial = [sdps[len(c.vertices)].solve(c, Weights(), Q_I, "structured") for c in cases]
    with ThreadPoolExecutor(2) as pool:
        threaded = list(pool.map(lambda c: sdps[len(c.vertices)].solve(c, Weights(), Q_I, "structured"), cases))
    assert sum(r.solver == "structured" for r in serial) >= 6
    for a, b in zip(serial, threaded, strict=True):
        assert np.array_equal(a.u, b.u, equal_nan=True) and np.array_equal(a.z, b.z, equal_nan=True)
        assert a.solver == b.solver


def test_a_closed_loop_on_the_structured_solver(example1):
    from sim.log import log_arrays
    from sim.simulation import Simulation

    runs = {}
    for solver in SOLVERS:
        sc = replace(example1, controller=replace(example1.controller, solver=solver))
        with Simulation(sc) as sim:
            sim.run(5.0)
            runs[solver] = log_arrays(sim)
    ours = runs["structured"]
    assert set(ours["sdp_solver"].ravel()) == {"structured"} and not ours["fallback"].any()
    assert np.nanmin(ours["certificate_margin"]) >= -LMI_TOLERANCE
    assert set(runs["clarabel"]["sdp_solver"].ravel()) == {"clarabel"}
    # The same first sample, the same torques to the solvers' agreement.
    assert np.abs(ours["input"][0] - runs["clarabel"]["input"][0]).max() < 1e-2


def test_the_structured_solvers_least_eigenvalue_is_lapacks():
    """`_below` (the step length's least eigenvalue, in place of LAPACK's eigvalsh) against
    numpy's eigvalsh: every size of the solver's blocks, scales from 1e-8 to 1e8, nearly
    singular matrices, and bounds below, between and above the eigenvalues."""
    rng = np.random.default_rng(26)
    for trial in range(3000):
        n = int(rng.integers(1, 13))
        a = rng.standard_normal((n, n)) * 10.0 ** rng.uniform(-8, 8)
        if trial % 3 == 0:  # low rank and graded: eigenvalues near zero
            a = a @ np.diag(10.0 ** rng.uniform(-6, 0, n)) @ a.T
        sym = 0.5 * (a + a.T)
        eigs = np.linalg.eigvalsh(sym)
        bound = (0.0, 0.5 * eigs[0], 2.0 * eigs[0], eigs[-1] + 1.0)[trial % 4]
        padded = np.zeros((12, 12))
        padded[:n, :n] = sym
        got = structured_sdp._below(padded, n, bound)
        assert abs(got - min(bound, eigs[0])) <= 1e-12 * np.abs(eigs).max(), (n, got, eigs[0], bound)


def test_the_structured_solvers_eigenvectors_are_lapacks():
    """`_eigh` (the scaling's eigendecomposition, in place of LAPACK's eigh) against numpy's:
    every size of the solver's blocks, scales from 1e-8 to 1e8, graded spectra, repeated
    eigenvalues, diagonal and zero matrices: eigenvalues within 1e-13 of the norm, the
    vectors orthonormal and A V = V diag(w) to 1e-13."""
    rng = np.random.default_rng(27)
    for trial in range(3000):
        n = int(rng.integers(1, 13))
        a = rng.standard_normal((n, n)) * 10.0 ** rng.uniform(-8, 8)
        kind = trial % 5
        if kind == 1:  # graded, eigenvalues over 8 orders (the scaling's G^T G near the optimum)
            a = a @ np.diag(10.0 ** rng.uniform(-8, 0, n)) @ a.T
        elif kind == 2:  # repeated eigenvalues
            q = np.linalg.qr(rng.standard_normal((n, n)))[0]
            a = q @ np.diag(np.repeat(rng.uniform(0.1, 2.0, (n + 1) // 2), 2)[:n]) @ q.T
        elif kind == 3:
            a = np.diag(rng.standard_normal(n))
        elif kind == 4 and trial % 50 == 4:
            a = np.zeros((n, n))
        sym = 0.5 * (a + a.T)
        ok, w, v = structured_sdp._eigh(sym)
        size = max(np.abs(np.linalg.eigvalsh(sym)).max(), 1e-300)
        assert ok
        assert np.abs(np.sort(w) - np.linalg.eigvalsh(sym)).max() <= 1e-13 * size, (trial, n)
        assert np.abs(v.T @ v - np.eye(n)).max() <= 1e-13, (trial, n)
        assert np.abs(sym @ v - v * w).max() <= 1e-13 * size, (trial, n)


def test_a_warm_started_solve_is_a_cold_ones_answer_in_fewer_iterations(example1, monkeypatch):
    """Each robot's solve starts from its last one's early iterate (structured_sdp.WARM_ITERATION):
    over Example 1's first 10 s, the same optimum (within the solver's tolerances; every
    certificate checked by tests/lmi.py) in a median 12 iterations instead of 19-20."""
    from sim.simulation import Simulation

    with Simulation(replace(example1, duration=10.0)) as sim:
        sim.run()
        robots = [[rec.decision.inputs[i] for rec in sim.records] for i in range(3)]
        weights = sim.weights
        q_i = example1.formation.q_scalar(weights.q1, weights.q2)
    counted: list[int] = []
    solve = structured_sdp.solve_cone_program

    def counting(*args):
        found = solve(*args)
        counted.append(found.iterations)
        return found

    monkeypatch.setattr(structured_sdp, "solve_cone_program", counting)
    sdp = RobotSdp(B1, B2, 3)
    cold_its, warm_its = [], []
    for inputs in robots:
        start = None
        for data in inputs:
            cold = sdp.solve(data, weights, q_i, "structured")
            cold_its.append(counted[-1])
            warm = sdp.solve(data, weights, q_i, "structured", start)
            warm_its.append(counted[-1])
            start = warm.iterate
            assert cold.solver == warm.solver == "structured" and start is not None
            eigs = certificate_eigs(warm, data, weights)
            assert min(eigs.values()) > -LMI_TOLERANCE and eigs["27c"] > 0, eigs
            s2 = error_scale(data) ** 2
            assert warm.alpha1 + warm.alpha2 == pytest.approx(cold.alpha1 + cold.alpha2, rel=1e-5, abs=1e-7 * s2)
            assert np.linalg.norm(warm.u - cold.u) < 1e-2 * np.sqrt(s2)
    assert len(warm_its) == 60
    assert np.median(warm_its) <= 0.7 * np.median(cold_its), (np.median(warm_its), np.median(cold_its))


def test_a_warm_start_of_another_shape_or_outside_the_cone_changes_nothing():
    """A 6-vertex problem's iterate given to a 3-vertex one is ignored; one outside the cone
    (or that never converges: WARM_MAX_ITERATIONS) is given up for CVXOPT's start: the
    cold answer to the bit, by the structured solver, not Clarabel."""
    rng = np.random.default_rng(12)
    data = random_case(rng, curved=False)
    sdp = RobotSdp(B1, B2, len(data.vertices))
    cold = sdp.solve(data, Weights(), Q_I, "structured")
    assert cold.solver == "structured" and cold.iterate is not None
    other = random_case(rng, curved=True)
    assert len(other.vertices) != len(data.vertices)
    foreign = RobotSdp(B1, B2, len(other.vertices)).solve(other, Weights(), Q_I, "structured").iterate
    outside = replace(cold.iterate, s=-cold.iterate.s)
    for start in (foreign, outside):
        res = sdp.solve(data, Weights(), Q_I, "structured", start)
        assert res.solver == "structured"
        assert np.array_equal(res.u, cold.u) and np.array_equal(res.z, cold.z)


def test_the_cluster_batches_share_the_cost_and_hold_every_robot_once():
    """balanced_batches: what the cluster's batches are made of (costliest first to the least
    loaded). On costs where the halves in order are far apart (the slow robots together),
    the batches' totals are within the largest single cost."""
    from sim.controller import balanced_batches

    rng = np.random.default_rng(0)
    costs = list(np.sort(rng.uniform(2e-3, 6e-3, 200)))
    batches = balanced_batches(costs, 2)
    assert sorted(k for b in batches for k in b) == list(range(200))
    totals = [sum(costs[k] for k in b) for b in batches]
    halves = [sum(costs[:100]), sum(costs[100:])]
    assert abs(totals[0] - totals[1]) <= max(costs) < abs(halves[0] - halves[1])
    assert balanced_batches([0.0] * 5, 2) == [[0, 2, 4], [1, 3]]  # no times yet: in turn
    assert balanced_batches([1.0], 3) == [[0], [], []]
