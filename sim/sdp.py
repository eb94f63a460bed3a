"""Distributed moving-horizon H-infinity control: each robot's SDP, docs/method.md section 5.

Problem 4 for robot i at sample k is solved by Lemma 1 as the SDP

    min  alpha1 + alpha2   over alpha1, alpha2 > 0, u in R^2, Z = Z^T in R^5x5, Y in R^2x5
    (27a) [[alpha1 - Hbar, sqrt(q3) u^T], [sqrt(q3) u, I2]] >= 0
    (27b) [[1, (A e + B2 u)^T], [A e + B2 u, Z - alpha2 g^-2 r^-1 B1 B1^T]] >= 0
    (27c) [[r alpha2 I2, g^-1 alpha2 B1^T], [g^-1 alpha2 B1, Z]] > 0
    (27d) for every vertex A_n of Omega_i(k):
          [[Z, *, *, *], [A_n Z + B2 Y, Z - alpha2 g^-2 r^-1 B1 B1^T, *, *],
           [Q_i^1/2 Z, 0, alpha2 I5, *], [sqrt(q3) Y, 0, 0, alpha2 I2]] >= 0
    (27e) lo <= u <= hi   (the shifted input bounds of Section 4)

with P = alpha2 Z^-1, K = Y Z^-1 and the worst disturbance (29)
w* = g^-2 (r I - g^-2 B1^T P B1)^-1 B1^T P (A e + B2 u).

Each problem is built once per vertex count with cvxpy Parameters (DPP) and re-solved
with Clarabel; weights are Parameters too, so retuning needs no rebuild.

Numerics (docs/method.md 2): as the error vanishes alpha2 and Z go to zero and the SDP degenerates.
The SDP is homogeneous in the error: replacing e by e/s and the bounds by lo/s, hi/s
scales an optimal (u, alpha, Z, Y) to (u/s, alpha/s^2, Z/s^2, Y/s^2) and leaves P and K
unchanged. So every solve is done at unit error scale, s = |A e| (or Hbar^1/2 when that
is larger), and the solution scaled back: exactly the same problem, always well posed.
A lower bound alpha2 >= ALPHA2_MIN on the normalised problem keeps it away from the
degenerate corner; a floor on the raw alpha2 would instead make a dead band (no control
below some error). It binds now and then (18 of 480 robot-steps of Example 1, at small
errors), where it costs optimality, not validity: the LMIs still hold. The strict (27c) is
imposed with a margin STRICT_EPS, also at unit scale.

This module only solves: a failed or infeasible solve is reported in the result's
status, and the caller decides the fallback.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cvxpy as cp
import numpy as np

ALPHA2_MIN = 1e-2
STRICT_EPS = 1e-7
BOUND_CAP = 1e4
SCALE_FLOOR = 1e-6
"""Errors below this (m, rad, ...) are solved at this scale: 1e-9 made Clarabel fail."""
OK_STATUSES = (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)
SOLVER_OPTS: dict = {"tol_gap_abs": 1e-6, "tol_gap_rel": 1e-6, "tol_feas": 1e-7}
"""Clarabel's tolerances on the normalised problem: feasibility 1e-7 on its own scaled form,
the optimality gap 1e-6 (about 10% fewer iterations at no visible cost in u)."""
LMI_TOLERANCE = 1e-5
"""What the certificates are checked against: each LMI's least eigenvalue at unit error
scale (tests/lmi.py) is at least -LMI_TOLERANCE. Measured: -2.1e-7 over Example 1,
-2.4e-6 on the random curved cases of tests/test_sdp.py (Clarabel's 1e-7 is relative to
its own scaling of the problem, not to these eigenvalues)."""


WEIGHT_RANGES: dict[str, tuple[float, float]] = {
    "q1": (1e-3, 1e3),
    "q2": (1e-3, 1e3),
    "q3": (1e-3, 1e3),
    "r": (1e-3, 1e3),
    "gamma": (1e-3, 1e3),
}
"""Each weight's valid range, wherever a weight comes from (scenario file, API, slider).
The one home of the weights: their names, ranges, meanings (below) and defaults
(`Weights`); the API's models, the sliders, the scenario parser and the sweeps derive
from these."""
WEIGHT_MEANINGS: dict[str, str] = {
    "q1": "formation: how much the errors between neighbours' places count (q1 D^T D in Qf)",
    "q2": "tracking: how much each robot's own heading and speed errors count",
    "q3": "effort: what the torque corrections cost",
    "r": "disturbance: the weight of the disturbance w in the cost (with gamma^2)",
    "gamma": "attenuation level the SDP must guarantee: smaller is more robust, too small is infeasible",
}


@dataclass(frozen=True)
class Weights:
    """The paper's weights (q1, q2, q3, r, gamma) of (16)-(17)."""

    q1: float = 2.0
    q2: float = 1.0
    q3: float = 1.0
    r: float = 1.0
    gamma: float = 1.2

    def __post_init__(self) -> None:
        for name, (lo, hi) in WEIGHT_RANGES.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not (lo <= value <= hi):
                raise ValueError(f"weight {name} must be a number from {lo:g} to {hi:g}, got {value!r}")

    def as_dict(self) -> dict[str, float]:
        return {name: getattr(self, name) for name in WEIGHT_RANGES}


@dataclass(frozen=True)
class SdpInput:
    """What robot i knows at sample k. Shapes: ae (5,), vertices (L, 5, 5), lo/hi (2,)."""

    hbar: float
    ae: np.ndarray
    vertices: np.ndarray
    lo: np.ndarray
    hi: np.ndarray


@dataclass(frozen=True)
class SdpResult:
    """The solution of (27); arrays are NaN when the solve failed."""

    status: str
    ok: bool
    u: np.ndarray
    """u~_ei(k|k), shape (2,)."""
    alpha1: float
    alpha2: float
    z: np.ndarray
    y: np.ndarray
    solve_time: float
    """Wall time of the whole solve call (s)."""
    solver_time: float
    """Clarabel's own reported time (s)."""

    @property
    def p(self) -> np.ndarray:
        """P_i = alpha2 Z^-1."""
        return self.alpha2 * np.linalg.inv(self.z)

    @property
    def k(self) -> np.ndarray:
        """K_i = Y Z^-1, shape (2, 5)."""
        return self.y @ np.linalg.inv(self.z)


def worst_disturbance(p: np.ndarray, b1: np.ndarray, x_next: np.ndarray, weights: Weights) -> np.ndarray:
    """w* of (29) for the nominal next error x_next = A e + B2 u, shape (2,)."""
    g2 = weights.gamma**-2
    m = weights.r * np.eye(b1.shape[1]) - g2 * b1.T @ p @ b1
    return g2 * np.linalg.solve(m, b1.T @ p @ x_next)


class RobotSdp:
    """Robot i's SDP (27a)-(27e) for a fixed vertex count, built once, re-solved often."""

    def __init__(self, b1: np.ndarray, b2: np.ndarray, n_vertices: int) -> None:
        self.b1, self.b2, self.n_vertices = b1, b2, n_vertices
        n, m = b2.shape
        w = b1.shape[1]
        bbt = b1 @ b1.T
        # Few Parameters, since cvxpy checks each value on assignment: the vertices stacked
        # in one, and the scalars [Hbar, sqrt(q3), sqrt(q_i), r, 1/gamma, 1/(gamma^2 r)] in one.
        self.ae = cp.Parameter(n)
        self.stacked_vertices = cp.Parameter((n * n_vertices, n))
        self.lo, self.hi = cp.Parameter(m), cp.Parameter(m)
        self.scalars = cp.Parameter(6, nonneg=True)
        self.hbar, self.sqrt_q3, self.sqrt_qi = self.scalars[0], self.scalars[1], self.scalars[2]
        self.r, self.g_inv, self.w_scale = self.scalars[3], self.scalars[4], self.scalars[5]
        self.vertices = [self.stacked_vertices[n * k : n * (k + 1), :] for k in range(n_vertices)]

        self.alpha1, self.alpha2 = cp.Variable(), cp.Variable()
        self.u = cp.Variable(m)
        self.z = cp.Variable((n, n), symmetric=True)
        self.y = cp.Variable((m, n))

        a1, a2, u, z, y = self.alpha1, self.alpha2, self.u, self.z, self.y
        x_next = cp.reshape(self.ae + b2 @ u, (n, 1), order="F")
        u_col = cp.reshape(u, (m, 1), order="F")
        z_w = z - a2 * (self.w_scale * bbt)
        cons = [
            a2 >= ALPHA2_MIN,
            cp.bmat(
                [
                    [cp.reshape(a1 - self.hbar, (1, 1), order="F"), self.sqrt_q3 * u_col.T],
                    [self.sqrt_q3 * u_col, np.eye(m)],
                ]
            )
            >> 0,  # (27a)
            cp.bmat([[np.ones((1, 1)), x_next.T], [x_next, z_w]]) >> 0,  # (27b)
            cp.bmat([[self.r * a2 * np.eye(w), self.g_inv * a2 * b1.T], [self.g_inv * a2 * b1, z]])
            >> STRICT_EPS * np.eye(w + n),  # (27c)
            u >= self.lo,  # (27e)
            u <= self.hi,
        ]
        # (27d), in an equivalent smaller form: with G = (q_i Z Z + q3 Y^T Y) / alpha2,
        # Schur on the alpha2 blocks turns (27d) into [[Z - G, X_n^T], [X_n, Zw]] >= 0,
        # X_n = A_n Z + B2 Y. One shared S >= G (a 12x12 LMI, by Schur again) and
        # [[Z - S, X_n^T], [X_n, Zw]] >= 0 per vertex (10x10) hold iff (27d) holds
        # (S = G one way, Z - G >= Z - S the other), and cost a fraction of L 17x17 cones.
        self.s = s = cp.Variable((n, n), symmetric=True)
        stacked = cp.vstack([self.sqrt_qi * z, self.sqrt_q3 * y])
        cons.append(cp.bmat([[s, stacked.T], [stacked, a2 * np.eye(n + m)]]) >> 0)
        for a_n in self.vertices:
            x_n = a_n @ z + b2 @ y
            cons.append(cp.bmat([[z - s, x_n.T], [x_n, z_w]]) >> 0)
        self.problem = cp.Problem(cp.Minimize(a1 + a2), cons)
        assert self.problem.is_dcp(dpp=True)

    def solve(self, data: SdpInput, weights: Weights, q_i: float) -> SdpResult:
        """Solve (27) for one robot at one sample; q_i is the scalar of Q_i = q_i I."""
        if data.vertices.shape[0] != self.n_vertices:
            raise ValueError(f"built for {self.n_vertices} vertices, got {data.vertices.shape[0]}")
        scale = max(float(np.linalg.norm(data.ae)), np.sqrt(max(data.hbar, 0.0)), SCALE_FLOOR)
        self.ae.value = data.ae / scale
        self.stacked_vertices.value = data.vertices.reshape(-1, data.vertices.shape[-1])
        # Far-away bounds are capped: a normalised |u| of BOUND_CAP means a gain |K| of that
        # order, orders of magnitude above any solution seen, and huge bounds hurt accuracy.
        self.lo.value = np.maximum(data.lo / scale, -BOUND_CAP)
        self.hi.value = np.minimum(data.hi / scale, BOUND_CAP)
        self.scalars.value = np.array(
            [
                max(float(data.hbar), 0.0) / scale**2,
                np.sqrt(weights.q3),
                np.sqrt(q_i),
                weights.r,
                1.0 / weights.gamma,
                1.0 / (weights.gamma**2 * weights.r),
            ]
        )
        start = time.perf_counter()
        try:
            self.problem.solve(solver=cp.CLARABEL, **SOLVER_OPTS)
            status = str(self.problem.status)
        except cp.SolverError as exc:
            status = f"solver_error: {exc}"
        elapsed = time.perf_counter() - start
        stats = self.problem.solver_stats
        solver_time = float(stats.solve_time) if stats and stats.solve_time else np.nan
        ok = status in OK_STATUSES and self.u.value is not None
        if not ok:
            return SdpResult(
                status,
                False,
                np.full(2, np.nan),
                np.nan,
                np.nan,
                np.full((5, 5), np.nan),
                np.full((2, 5), np.nan),
                elapsed,
                solver_time,
            )
        s2 = scale**2
        return SdpResult(
            status=status,
            ok=True,
            u=scale * np.asarray(self.u.value),
            alpha1=s2 * float(self.alpha1.value),
            alpha2=s2 * float(self.alpha2.value),
            z=s2 * np.asarray(self.z.value),
            y=s2 * np.asarray(self.y.value),
            solve_time=elapsed,
            solver_time=solver_time,
        )
