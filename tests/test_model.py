"""The robot model (1) integrated by RK4 against closed-form motion, and the matrices of
(4), (15)-(18) against values computed by hand for the paper's examples."""

import numpy as np
import pytest
from scipy.optimize import minimize

from sim.error_model import a_matrix, b1_matrix, b2_matrix
from sim.formation import Formation, FormationError, hbar, stack_eta_sigma
from sim.robot import RobotParams, euler_integrate, rk4_integrate
from sim.sdp import Weights, worst_disturbance

P = RobotParams()


def test_paper_parameters():
    # beta1 = 1 / (b m) = 1/6, beta2 = l / (b I) = 0.325 / 0.15 (docs/method.md 1).
    np.testing.assert_allclose(P.beta_nominal, [1 / 6, 0.325 / 0.15])
    np.testing.assert_allclose(P.dbeta_max, [1 / 60, 0.0325 / 0.15])


def test_rk4_straight_line_with_constant_torque():
    # v' = beta1 u1 constant: x = x0 + v0 t + a t^2 / 2 exactly (RK4 is exact on quadratics).
    beta = np.array([[0.2, 2.0]])
    x0 = np.array([[1.0, -2.0, 0.3, 0.5, 0.0]])
    u = np.array([[1.5, 0.0]])
    out = rk4_integrate(x0, u, beta, 2.0, 8)
    a = 0.2 * 1.5
    dist = 0.5 * 2.0 + 0.5 * a * 4.0
    np.testing.assert_allclose(
        out[-1, 0], [1.0 + dist * np.cos(0.3), -2.0 + dist * np.sin(0.3), 0.3, 0.5 + a * 2.0, 0.0], atol=1e-12
    )
    assert out.shape == (8, 1, 5)


def test_rk4_constant_turn_is_a_circle():
    v, w, t = 1.2, 0.4, 3.0
    x0 = np.array([[0.0, 0.0, 0.0, v, w]])
    out = rk4_integrate(x0, np.zeros((1, 2)), np.ones((1, 2)), t, 30)[-1, 0]
    radius = v / w
    expected = [radius * np.sin(w * t), radius * (1 - np.cos(w * t)), w * t, v, w]
    np.testing.assert_allclose(out, expected, atol=1e-8)


def test_error_matrices_by_hand():
    a = a_matrix(0.5, 2.0, np.pi / 6, 0.1)
    expected = np.eye(5)
    expected[0, 2] = -0.5 * 2.0 * 0.5
    expected[1, 2] = 0.5 * 2.0 * np.sqrt(3) / 2
    expected[0, 3] = 0.5 * np.cos(np.pi / 6 + 0.1)
    expected[1, 3] = 0.5 * np.sin(np.pi / 6 + 0.1)
    expected[2, 4] = 0.5
    np.testing.assert_allclose(a, expected)
    b2 = b2_matrix(0.5, P.beta_nominal)
    b1 = b1_matrix(0.5, P.dbeta_max)
    np.testing.assert_allclose(b2, [[0, 0], [0, 0], [0, 0], [0.5 / 6, 0], [0, 0.5 * 0.325 / 0.15]])
    np.testing.assert_allclose(b1, 0.1 * b2)


def test_euler_error_step_is_the_lpv_model():
    # One Euler step of (1) with true betas: e(k+1) = A e + B2 u_e + B1 w, w_j = dbeta_j u_j / dbeta_max.
    T = 0.5
    ref = np.array([0.3, -0.2, 0.4, 0.8, 0.05])
    u_d = np.array([0.2, -0.1])
    e = np.array([0.1, -0.2, 0.05, 0.1, -0.02])
    u = np.array([0.5, 0.3])
    dbeta = np.array([0.7, -0.4]) * P.dbeta_max
    beta = P.beta_nominal + dbeta

    def euler(xi, uu, bb):
        return xi + T * np.array([xi[3] * np.cos(xi[2]), xi[3] * np.sin(xi[2]), xi[4], bb[0] * uu[0], bb[1] * uu[1]])

    e_next = euler(ref + e, u, beta) - euler(ref, u_d, P.beta_nominal)
    w = dbeta * u / P.dbeta_max
    lpv = (
        a_matrix(T, ref[3], ref[2], e[2]) @ e + b2_matrix(T, P.beta_nominal) @ (u - u_d) + b1_matrix(T, P.dbeta_max) @ w
    )
    # A linearises only cos/sin(phi_d + e3) v_d: the remaining gap is second order in e.
    assert np.max(np.abs(e_next - lpv)) < 0.02
    np.testing.assert_allclose(e_next[2:], lpv[2:], atol=1e-14)


def test_the_euler_plant_is_the_models_step_and_the_hold_model_has_the_plants_heading():
    """Issue 25 item 3. plant = "euler" moves by one step of (4) itself (here written out by
    hand), on the straight line it makes; the controller model "hold" predicts the
    continuous plant's next heading error exactly, where the paper's Euler row misses it
    by the turn within the step, (T^2/2) beta2 u~2."""
    T = 0.5
    ref = np.array([0.3, -0.2, 0.4, 0.8, 0.05])
    e = np.array([0.1, -0.2, 0.05, 0.1, -0.02])
    u_d, u = np.array([0.2, -0.1]), np.array([0.5, 0.3])
    dbeta = np.array([0.7, -0.4]) * P.dbeta_max
    beta = P.beta_nominal + dbeta
    xi = ref + e
    by_hand = xi + T * np.array([xi[3] * np.cos(xi[2]), xi[3] * np.sin(xi[2]), xi[4], beta[0] * u[0], beta[1] * u[1]])
    dense = euler_integrate(xi, u, beta, T, 4)
    np.testing.assert_allclose(dense[-1], by_hand, atol=1e-15)
    np.testing.assert_allclose(dense[1], xi + 0.5 * (by_hand - xi), atol=1e-15)  # halfway along the line

    w = dbeta * u / P.dbeta_max
    e_next = rk4_integrate(xi, u, beta, T, 50)[-1] - rk4_integrate(ref, u_d, P.beta_nominal, T, 50)[-1]
    for model, gap in (("hold", 1e-12), ("euler", None)):
        b2, b1 = b2_matrix(T, P.beta_nominal, model), b1_matrix(T, P.dbeta_max, model)
        heading = (a_matrix(T, ref[3], ref[2], e[2]) @ e + b2 @ (u - u_d) + b1 @ w)[2]
        if gap is not None:
            assert heading == pytest.approx(e_next[2], abs=gap)
        else:  # the Euler row misses exactly the within-step turn
            turn = 0.5 * T**2 * (beta[1] * u[1] - P.beta_nominal[1] * u_d[1])
            assert e_next[2] - heading == pytest.approx(turn, abs=1e-12) and abs(turn) > 0.05


def example_formation():
    return Formation(3, ((0, 1), (0, 2)), np.array([[-2.0, 1.0], [-2.0, -1.0]]))


def test_formation_matrices_for_example_1():
    f = example_formation()
    np.testing.assert_allclose(f.incidence, [[1, -1, 0], [1, 0, -1], [1, 0, 0]])
    assert f.d_matrix.shape == (6, 6)
    np.testing.assert_allclose(f.d_vector, [-2, 1, -2, -1, 0, 0])
    # Robot j's place is the leader's plus d_1j (f = 0 gives eta_j = eta_i + d_ij).
    np.testing.assert_allclose(f.places, [[0, 0], [-2, 1], [-2, -1]], atol=1e-12)
    qf = f.qf(2.0, 1.0)
    dtd = np.array([[3, -1, -1], [-1, 1, 0], [-1, 0, 1]], float)
    np.testing.assert_allclose(qf[:6, :6], 2.0 * np.kron(dtd, np.eye(2)))
    np.testing.assert_allclose(qf[6:, 6:], np.eye(9))
    # lambda_max(D^T D) = 2 + sqrt(3) (characteristic polynomial by hand), times q1 = 2.
    assert f.q_scalar(2.0, 1.0) == pytest.approx(2 * (2 + np.sqrt(3)))
    # Worked out once per pair of weights (and places once): new weights, new answers.
    assert f.q_scalar(1.0, 9.0) == 9.0 and f.q_scalar(3.0, 1.0) == pytest.approx(3 * (2 + np.sqrt(3)))
    assert f.q_scalar(2.0, 1.0) == pytest.approx(2 * (2 + np.sqrt(3)))
    with pytest.raises(ValueError):
        f.places[1] = 0.0  # shared, so read-only


def test_hbar_sums_to_the_global_cost():
    f = example_formation()
    rng = np.random.default_rng(0)
    e = rng.normal(size=(3, 5))
    stacked = stack_eta_sigma(e)
    assert hbar(f, e, 2.0, 1.0).sum() == pytest.approx(stacked @ f.qf(2.0, 1.0) @ stacked)


@pytest.mark.parametrize(
    ("edges", "offsets", "match"),
    [
        (((0, 1),), [[1, 0]], "not connected to the leader"),
        (((0, 1), (1, 2), (0, 2)), [[1, 0], [1, 0], [1, 0]], "disagree around a cycle"),
        (((0, 0), (0, 2)), [[1, 0], [1, 0]], "itself"),
        (((0, 1), (1, 0), (0, 2)), [[1, 0], [-1, 0], [0, 1]], "given twice"),
        (((0, 5), (0, 2)), [[1, 0], [1, 0]], "outside"),
    ],
)
def test_formation_validation(edges, offsets, match):
    with pytest.raises(FormationError, match=match):
        Formation(3, edges, np.array(offsets, float))


def test_consistent_cycle_is_accepted():
    f = Formation(3, ((0, 1), (1, 2), (0, 2)), np.array([[1.0, 0], [0, 1.0], [1.0, 1.0]]))
    np.testing.assert_allclose(f.places, [[0, 0], [1, 0], [1, 1]], atol=1e-12)


def test_worst_disturbance_maximises_the_cost():
    rng = np.random.default_rng(4)
    b1 = b1_matrix(0.5, P.dbeta_max)
    m = rng.normal(size=(5, 5))
    p = m @ m.T + np.eye(5)
    x = rng.normal(size=5)
    weights = Weights(gamma=1.2, r=1.0)

    def neg_cost(w):
        nxt = x + b1 @ w
        return -(nxt @ p @ nxt - weights.gamma**2 * weights.r * w @ w)

    numeric = minimize(neg_cost, np.zeros(2), method="BFGS", options={"gtol": 1e-12}).x
    np.testing.assert_allclose(worst_disturbance(p, b1, x, weights), numeric, rtol=1e-5, atol=1e-8)
