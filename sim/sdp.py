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

Each problem is modelled once per vertex count in cvxpy, with the data, the weights and
the vertices as one parameter vector (DPP), and its Clarabel data read once as an affine
map of that vector (`cone_program`); a solve is a matrix product, the data replaced in
the thread's Clarabel solver, and one call of Clarabel, which releases the GIL. Retuning
needs no rebuild. The edge may keep those data between processes (a `ProgramStore`): a
process that finds them there never imports cvxpy. With solver "structured" the same
data go first to `structured_sdp`, an interior-point method for this one cone program
(numba, also without the GIL); its answer is used only after the eigenvalue check of
(27a)-(27e), and Clarabel solves whatever it does not finish or whose certificate fails
(`RobotSdp.solve`, `SdpResult.solver`). Each robot's solve starts from an early iterate
of its last one (`SdpResult.iterate`, kept per robot by the controller): 12 iterations
instead of 19-20 on Example 1, the same optimum.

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

import functools
import hashlib
import pickle
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any, Protocol

import clarabel
import numpy as np
from scipy import sparse

from sim import structured_sdp

ALPHA2_MIN = 1e-2
STRICT_EPS = 1e-7
BOUND_CAP = 1e4
SCALE_FLOOR = 1e-6
"""Errors below this (m, rad, ...) are solved at this scale: 1e-9 made Clarabel fail."""
OPTIMAL, OPTIMAL_INACCURATE, SOLVER_ERROR = "optimal", "optimal_inaccurate", "solver_error"
OK_STATUSES = (OPTIMAL, OPTIMAL_INACCURATE)
CLARABEL_STATUSES = {
    "Solved": OPTIMAL,
    "PrimalInfeasible": "infeasible",
    "DualInfeasible": "unbounded",
    "AlmostSolved": OPTIMAL_INACCURATE,
    "AlmostPrimalInfeasible": "infeasible_inaccurate",
    "AlmostDualInfeasible": "unbounded_inaccurate",
    "MaxIterations": "user_limit",
    "MaxTime": "user_limit",
    "NumericalError": SOLVER_ERROR,
    "InsufficientProgress": SOLVER_ERROR,
    "Unsolved": SOLVER_ERROR,
}
"""A solve's status in cvxpy's words (cvxpy's own map of Clarabel's statuses, the same
strings: tests/test_sdp.py checks it against cvxpy's), so that a solve needs no cvxpy."""
SOLVER_OPTS: dict = {
    "tol_gap_abs": 1e-6,
    "tol_gap_rel": 1e-6,
    "tol_feas": 1e-7,
    "chordal_decomposition_enable": False,
    "iterative_refinement_enable": False,
    "equilibrate_enable": False,
    "presolve_enable": False,
}
"""Clarabel's settings on the normalised problem: feasibility 1e-7 on its own scaled form,
the optimality gap 1e-6 (about 10% fewer iterations at no visible cost in u; looser gaps
move u by 50% and more: the optimum is flat in u). Measured on Example 1's 240 SDPs of
40 s: chordal decomposition (it splits the LMIs with identity blocks) and iterative
refinement cost 13.2 ms a solve, without them 10.0 ms. Equilibration off saves 0.8 ms
more, and with it (and presolve) off a solver's data can be replaced in place
(`RobotSdp.solve`) with a result equal to the bit to a new solver's (checked over 888
solves, extreme weights and failures among them), which saves its set-up; every
certificate of Example 1 still holds (worst -5.1e-6), and over a grid of extreme weights
(each 1e-3, 1, 1e3) more SDPs solve without it than with it (483 against 351 of 1080)."""
LMI_TOLERANCE = 1e-5
"""What the certificates are checked against: each LMI's least eigenvalue at unit error
scale (tests/lmi.py) is at least -LMI_TOLERANCE. Measured: -5.1e-6 over Example 1,
-4.4e-6 on team50, -2.4e-6 on the random curved cases of tests/test_sdp.py (Clarabel's
1e-7 is relative to its own scaling of the problem, not to these eigenvalues)."""


SOLVERS = ("clarabel", "structured")
"""`[controller] solver`: "clarabel" alone, or "structured" (the default;
`sim.structured_sdp`, with Clarabel behind every solve it does not finish or whose
certificate fails the eigenvalue check)."""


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

    def changed(self, **changes: object) -> Weights:
        """These weights with some changed, each checked against its range: ValueError (or
        TypeError for an unknown name) saying which and why. What every writer calls (the
        API, the GUI, a link), so the rule is this class's alone."""
        return Weights(**{**self.as_dict(), **changes})  # type: ignore[arg-type]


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
    """The solver's own time (s): Clarabel's report, or the structured solver's call."""
    solver: str = "clarabel"
    """Which solver produced it: "structured" or "clarabel" (see SOLVERS)."""
    certificate_margin: float = np.nan
    """The least of `lmi_margins` (NaN when the solve failed): at least -LMI_TOLERANCE, with
    (27c) > 0, for every structured solution returned (it is checked before it is used)."""
    iterate: structured_sdp.Iterate | None = None
    """The structured solver's point for the same robot's next solve (`warm_start`), 5 kB:
    the controller takes it out before the result is kept."""

    @property
    def p(self) -> np.ndarray:
        """P_i = alpha2 Z^-1."""
        return self.alpha2 * np.linalg.inv(self.z)

    @property
    def k(self) -> np.ndarray:
        """K_i = Y Z^-1, shape (2, 5)."""
        return self.y @ np.linalg.inv(self.z)


def error_scale(data: SdpInput) -> float:
    """s of the module's Numerics: the problem is solved at unit error scale."""
    return max(float(np.linalg.norm(data.ae)), np.sqrt(max(data.hbar, 0.0)), SCALE_FLOOR)


def unit_bounds(data: SdpInput, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """(27e)'s bounds at unit error scale. Far-away bounds are capped: a normalised |u| of
    BOUND_CAP means a gain |K| of that order, orders of magnitude above any solution seen,
    and huge bounds hurt accuracy."""
    return np.maximum(data.lo / scale, -BOUND_CAP), np.minimum(data.hi / scale, BOUND_CAP)


def lmi_margins(
    res: SdpResult, data: SdpInput, b1: np.ndarray, b2: np.ndarray, weights: Weights, q_i: float
) -> dict[str, float]:
    """The least eigenvalue of each LMI (27a)-(27d), (27d) in the paper's 17x17 form at
    every vertex, and the least slack of (27e), at unit error scale (see Numerics): a
    certificate holds when all are >= -LMI_TOLERANCE and (27c) > 0. Every solve's own check
    (`RobotSdp.solve`) and the benchmark's;
    tests/lmi.py is the tests' own, independent check."""
    s = error_scale(data)
    z, y, a1, a2 = res.z / s**2, res.y / s**2, res.alpha1 / s**2, res.alpha2 / s**2
    u, ae = res.u / s, data.ae / s
    n, m = b2.shape
    zw = z - a2 / (weights.gamma**2 * weights.r) * b1 @ b1.T
    x = (ae + b2 @ u)[:, None]
    q3 = np.sqrt(weights.q3)
    # Written into preallocated matrices, (27d) for every vertex in one stack and one
    # batched eigvalsh: 0.45 of the time of np.block per LMI (380 us a solve at 3 vertices,
    # with the GIL held), the same matrices to the bit.
    lmi_a = np.eye(1 + m)
    lmi_a[0, 0] = a1 - data.hbar / s**2
    lmi_a[0, 1:] = lmi_a[1:, 0] = q3 * u
    lmi_b = np.empty((1 + n, 1 + n))
    lmi_b[0, 0], lmi_b[0, 1:], lmi_b[1:, 0], lmi_b[1:, 1:] = 1.0, x[:, 0], x[:, 0], zw
    lmi_c = np.empty((m + n, m + n))
    lmi_c[:m, :m] = weights.r * a2 * np.eye(m)
    lmi_c[:m, m:] = a2 / weights.gamma * b1.T
    lmi_c[m:, :m] = a2 / weights.gamma * b1
    lmi_c[m:, m:] = z
    vertices = np.asarray(data.vertices, dtype=float).reshape(-1, n, n)
    xn = vertices @ z + b2 @ y  # (V, n, n)
    lmi_d = np.zeros((len(vertices), 3 * n + m, 3 * n + m))
    lmi_d[:, :n, :n] = z
    lmi_d[:, n : 2 * n, :n] = xn
    lmi_d[:, :n, n : 2 * n] = np.swapaxes(xn, 1, 2)
    lmi_d[:, 2 * n : 3 * n, :n] = np.sqrt(q_i) * z
    lmi_d[:, :n, 2 * n : 3 * n] = np.sqrt(q_i) * z
    lmi_d[:, 3 * n :, :n] = q3 * y
    lmi_d[:, :n, 3 * n :] = q3 * y.T
    lmi_d[:, n : 2 * n, n : 2 * n] = zw
    lmi_d[:, 2 * n :, 2 * n :] = a2 * np.eye(n + m)
    out = {name: float(np.linalg.eigvalsh(mat).min()) for name, mat in (("27a", lmi_a), ("27b", lmi_b), ("27c", lmi_c))}
    out.update({f"27d[{k}]": float(v) for k, v in enumerate(np.linalg.eigvalsh(lmi_d).min(axis=1))})
    lo, hi = unit_bounds(data, s)
    out["27e"] = float(min(np.min(u - lo), np.min(hi - u)))
    return out


def worst_disturbance(p: np.ndarray, b1: np.ndarray, x_next: np.ndarray, weights: Weights) -> np.ndarray:
    """w* of (29) for the nominal next error x_next = A e + B2 u, shape (2,)."""
    g2 = weights.gamma**-2
    m = weights.r * np.eye(b1.shape[1]) - g2 * b1.T @ p @ b1
    return g2 * np.linalg.solve(m, b1.T @ p @ x_next)


def _symmetric(vec: Any, n: int) -> Any:
    """The n x n symmetric matrix whose lower triangle, column by column, is vec (cvxpy)."""
    import cvxpy as cp

    rows, cols = _lower_triangle(n)
    place = np.zeros((n * n, len(rows)))
    place[rows + n * cols, np.arange(len(rows))] = 1.0
    place[cols + n * rows, np.arange(len(rows))] = 1.0
    return cp.reshape(place @ vec, (n, n), order="F")


@functools.cache
def _lower_triangle(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of an n x n lower triangle, column by column (read-only: cached,
    as every solve's result reads them)."""
    cols, rows = np.triu_indices(n)
    rows.flags.writeable = cols.flags.writeable = False
    return rows, cols


@dataclass(frozen=True)
class ConeProgram:
    """Clarabel's data of the SDP as an affine function of the parameter vector theta:
    A(theta) = csc(a_values @ [theta, 1], a_indices, a_indptr), b(theta) = b_values @ [theta, 1],
    with the cones' sizes (zero, nonneg, soc, psd) as cvxpy made them."""

    q: np.ndarray
    a_values: np.ndarray
    a_indices: np.ndarray
    a_indptr: np.ndarray
    a_shape: tuple[int, int]
    b_values: np.ndarray
    zero: int
    nonneg: int
    soc: tuple[int, ...]
    psd: tuple[int, ...]

    def arrays(self) -> dict[str, np.ndarray]:
        """These data as named arrays (what a `ProgramStore` keeps)."""
        fields = {name: np.asarray(getattr(self, name)) for name in self.__dataclass_fields__}
        return {**fields, "soc": np.array(self.soc, np.int64), "psd": np.array(self.psd, np.int64)}

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray]) -> ConeProgram:
        """The inverse of `arrays`; ValueError (or KeyError) if they do not make a program."""
        program = cls(
            q=np.asarray(arrays["q"], float),
            a_values=np.asarray(arrays["a_values"], float),
            a_indices=np.asarray(arrays["a_indices"], np.int64),
            a_indptr=np.asarray(arrays["a_indptr"], np.int64),
            a_shape=(int(arrays["a_shape"][0]), int(arrays["a_shape"][1])),
            b_values=np.asarray(arrays["b_values"], float),
            zero=int(arrays["zero"]),
            nonneg=int(arrays["nonneg"]),
            soc=tuple(int(k) for k in arrays["soc"]),
            psd=tuple(int(k) for k in arrays["psd"]),
        )
        rows, cols = program.a_shape
        width = program.b_values.shape[1] if program.b_values.ndim == 2 else -1
        cone_rows = program.zero + program.nonneg + sum(program.soc) + sum(k * (k + 1) // 2 for k in program.psd)
        if not (
            program.q.shape == (cols,)
            and program.a_indptr.shape == (cols + 1,)
            and program.a_values.shape == (program.a_indices.shape[0], width)
            and program.a_indptr[0] == 0
            and np.all(np.diff(program.a_indptr) >= 0)
            and program.a_indptr[-1] == program.a_indices.shape[0]
            and program.b_values.shape[0] == rows == cone_rows
            and np.all((program.a_indices >= 0) & (program.a_indices < rows))
        ):
            raise ValueError("the arrays do not make one cone program")
        return program

    @functools.cached_property
    def cones(self) -> list:
        """Clarabel's cones."""
        cones = [clarabel.ZeroConeT(self.zero)] if self.zero else []
        cones += [clarabel.NonnegativeConeT(self.nonneg)] if self.nonneg else []
        cones += [clarabel.SecondOrderConeT(k) for k in self.soc]
        return cones + [clarabel.PSDTriangleConeT(k) for k in self.psd]

    @functools.cached_property
    def layout(self) -> structured_sdp.ConeLayout | None:
        """The cones' shape for `structured_sdp`; None if cvxpy ever made other cones."""
        return None if self.zero or self.soc else structured_sdp.cone_layout(self.nonneg, self.psd)


class ProgramStore(Protocol):
    """Where compiled cone programs are kept between processes (the edge's, on disk:
    `formation_sim.program_store`); this package only asks and hands over arrays."""

    def load(self, key: str) -> Mapping[str, np.ndarray] | None: ...

    def save(self, key: str, arrays: Mapping[str, np.ndarray]) -> None: ...


@dataclass(frozen=True)
class SdpModel:
    """The cvxpy model of (27) for one vertex count: the parameter vector theta and the
    variable vector x (see `RobotSdp`)."""

    problem: Any
    theta: Any
    x: Any


def sdp_model(b1: np.ndarray, b2: np.ndarray, n_vertices: int) -> SdpModel:
    """(27a)-(27e) in cvxpy, with the data, weights and vertices as one parameter vector
    (DPP). cvxpy is imported here, not at the module's top: importing it takes 0.5-0.9 s
    of a process's start, and a run whose programs come from a `ProgramStore` needs none."""
    import cvxpy as cp

    n, m = b2.shape
    w = b1.shape[1]
    bbt = b1 @ b1.T
    tri = n * (n + 1) // 2
    # One parameter vector: [A e (n), the vertices stacked (L n x n, row-major), lo (m),
    # hi (m), Hbar, sqrt(q3), sqrt(q_i), r, 1/gamma, 1/(gamma^2 r)].
    theta = cp.Parameter(n + n * n * n_vertices + 2 * m + 6)
    ae = theta[:n]
    at = n + n * n * n_vertices
    stacked = cp.reshape(theta[n:at], (n * n_vertices, n), order="C")
    lo, hi = theta[at : at + m], theta[at + m : at + 2 * m]
    hbar, sqrt_q3, sqrt_qi, r, g_inv, w_scale = (theta[at + 2 * m + k] for k in range(6))
    # One variable vector: [alpha1, alpha2, u (m), Z (lower triangle), Y (m x n, by
    # columns), S (lower triangle)], so a solution is read by slicing (`RobotSdp`).
    x = cp.Variable(2 + m + tri + m * n + tri)
    a1, a2, u = x[0], x[1], x[2 : 2 + m]
    z = _symmetric(x[2 + m : 2 + m + tri], n)
    y = cp.reshape(x[2 + m + tri : 2 + m + tri + m * n], (m, n), order="F")
    s = _symmetric(x[2 + m + tri + m * n :], n)

    x_next = cp.reshape(ae + b2 @ u, (n, 1), order="F")
    u_col = cp.reshape(u, (m, 1), order="F")
    z_w = z - a2 * (w_scale * bbt)
    cons = [
        a2 >= ALPHA2_MIN,
        cp.bmat(
            [
                [cp.reshape(a1 - hbar, (1, 1), order="F"), sqrt_q3 * u_col.T],
                [sqrt_q3 * u_col, np.eye(m)],
            ]
        )
        >> 0,  # (27a)
        cp.bmat([[np.ones((1, 1)), x_next.T], [x_next, z_w]]) >> 0,  # (27b)
        cp.bmat([[r * a2 * np.eye(w), g_inv * a2 * b1.T], [g_inv * a2 * b1, z]]) >> STRICT_EPS * np.eye(w + n),  # (27c)
        u >= lo,  # (27e)
        u <= hi,
    ]
    # (27d), in an equivalent smaller form: with G = (q_i Z Z + q3 Y^T Y) / alpha2,
    # Schur on the alpha2 blocks turns (27d) into [[Z - G, X_n^T], [X_n, Zw]] >= 0,
    # X_n = A_n Z + B2 Y. One shared S >= G (a 12x12 LMI, by Schur again) and
    # [[Z - S, X_n^T], [X_n, Zw]] >= 0 per vertex (10x10) hold iff (27d) holds
    # (S = G one way, Z - G >= Z - S the other), and cost a fraction of L 17x17 cones.
    gains = cp.vstack([sqrt_qi * z, sqrt_q3 * y])
    cons.append(cp.bmat([[s, gains.T], [gains, a2 * np.eye(n + m)]]) >> 0)
    for k in range(n_vertices):
        x_n = stacked[n * k : n * (k + 1), :] @ z + b2 @ y
        cons.append(cp.bmat([[z - s, x_n.T], [x_n, z_w]]) >> 0)
    problem = cp.Problem(cp.Minimize(a1 + a2), cons)
    assert problem.is_dcp(dpp=True)
    return SdpModel(problem, theta, x)


def cone_program(model: SdpModel) -> ConeProgram:
    """Clarabel's (q, A, b) of the model as affine maps of theta, read from cvxpy once.

    A DPP problem's canonical data are affine in its parameters, and cvxpy keeps that map
    as a tensor (the data's values = tensor @ [theta, 1], in a fixed sparsity pattern): it
    is taken as it is, in one call (probing it at theta = 0 and each unit vector, as
    before, took 0.08 s for 3 vertices and 0.47 s for 12). A solve is then one small matrix
    product and Clarabel's own call: cvxpy's per-solve work (parameters in, solution out,
    about 2.5 ms here, holding the GIL) is gone, and two threads solve two SDPs at once."""
    import cvxpy as cp
    from cvxpy.lin_ops.lin_op import CONSTANT_ID
    from cvxpy.reductions.solvers.conic_solvers.conic_solver import ConicSolver

    problem, theta = model.problem, model.theta
    theta.value = np.zeros(theta.size)
    data = problem.get_problem_data(cp.CLARABEL)[0]
    param_prog = data[cp.settings.PARAM_PROB]
    if param_prog.param_id_to_col != {theta.id: 0, CONSTANT_ID: theta.size}:
        raise ValueError("theta must be the problem's only parameter")
    tensor = param_prog.reduced_A
    tensor.cache()
    indices, indptr, (rows, cols) = tensor.problem_data_index
    values = tensor.reduced_mat.toarray()  # (entries, theta.size + 1), column-major entries
    n_var = cols - 1  # the last column is the offset b
    in_a = indptr[n_var]
    b_values = np.zeros((rows, theta.size + 1))
    b_values[indices[in_a:]] = values[in_a:]
    q_map = param_prog.q.toarray()
    if np.any(q_map[:, :-1]):
        raise ValueError("the objective must not depend on the parameters")
    dims = data[ConicSolver.DIMS]
    if dims.exp or dims.p3d or getattr(dims, "pnd", None):
        raise ValueError("unexpected cones in the SDP")
    if n_var != model.x.size:
        raise ValueError("cvxpy added variables of its own; the solution could not be read")
    return ConeProgram(
        # Clarabel's form is A x + s = b: cvxpy's tensor holds -A (ConicSolver.apply).
        q=q_map[:n_var, -1].copy(),
        a_values=-values[:in_a],
        a_indices=indices[:in_a].astype(np.int64),
        a_indptr=indptr[: n_var + 1].astype(np.int64),
        a_shape=(rows, n_var),
        b_values=b_values,
        zero=int(dims.zero),
        nonneg=int(dims.nonneg),
        soc=tuple(int(k) for k in dims.soc),
        psd=tuple(int(k) for k in dims.psd),
    )


class RobotSdp:
    """The SDP (27a)-(27e) for a fixed vertex count, solved from its cone program (built
    once from the cvxpy model, `cone_program`, or given). A solve's result depends on its
    input alone (each thread keeps a Clarabel solver whose data it replaces, equal to the
    bit to a new one), so one instance serves every robot, from any thread."""

    def __init__(self, b1: np.ndarray, b2: np.ndarray, n_vertices: int, program: ConeProgram | None = None) -> None:
        self.b1, self.b2, self.n_vertices = b1, b2, n_vertices
        n, m = b2.shape
        tri = n * (n + 1) // 2
        self._size = 2 + m + tri + m * n + tri  # sdp_model's x
        self._slices = (slice(2, 2 + m), slice(2 + m, 2 + m + tri), slice(2 + m + tri, 2 + m + tri + m * n))
        self._program = cone_program(self.model) if program is None else program
        theta_size = n + n * n * n_vertices + 2 * m + 6  # sdp_model's theta
        if self._program.a_shape[1] != self._size or self._program.b_values.shape[1] != theta_size + 1:
            raise ValueError(f"the cone program is not this SDP's ({n_vertices} vertices)")
        self._no_quadratic = sparse.csc_matrix((self._size, self._size))
        self._settings = clarabel.DefaultSettings()
        self._settings.verbose = False
        for key, value in SOLVER_OPTS.items():
            setattr(self._settings, key, value)
        self._solvers = threading.local()
        """Each thread's Clarabel solver of this problem, its data replaced at every solve."""

    @functools.cached_property
    def model(self) -> SdpModel:
        """The cvxpy model behind the cone program (built when first asked for)."""
        return sdp_model(self.b1, self.b2, self.n_vertices)

    @property
    def program(self) -> ConeProgram:
        """The cone program this SDP is solved from."""
        return self._program

    def parameters(self, data: SdpInput, weights: Weights, q_i: float) -> tuple[np.ndarray, float]:
        """theta for `data` at unit error scale, and the scale s (see the module's Numerics)."""
        if data.vertices.shape[0] != self.n_vertices:
            raise ValueError(f"built for {self.n_vertices} vertices, got {data.vertices.shape[0]}")
        scale = error_scale(data)
        theta = np.concatenate(
            [
                data.ae / scale,
                data.vertices.ravel(),
                *unit_bounds(data, scale),
                [
                    max(float(data.hbar), 0.0) / scale**2,
                    np.sqrt(weights.q3),
                    np.sqrt(q_i),
                    weights.r,
                    1.0 / weights.gamma,
                    1.0 / (weights.gamma**2 * weights.r),
                ],
            ]
        )
        return theta, scale

    def solve(
        self,
        data: SdpInput,
        weights: Weights,
        q_i: float,
        solver: str = "clarabel",
        warm_start: structured_sdp.Iterate | None = None,
    ) -> SdpResult:
        """Solve (27) for one robot at one sample; q_i is the scalar of Q_i = q_i I.

        solver "structured": `structured_sdp` first, its solution used only when its
        certificate passes the eigenvalue check (`lmi_margins`: every LMI's least eigenvalue
        >= -LMI_TOLERANCE, (27c) > 0); otherwise, or when it does not converge, Clarabel
        solves the same instance. "clarabel": Clarabel alone. warm_start: the `iterate` of
        the robot's last result, where the structured solver starts (the problem is solved
        at unit error scale, so consecutive samples' problems are near one another)."""
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
        theta, scale = self.parameters(data, weights, q_i)
        prog = self._program
        ones = np.append(theta, 1.0)
        start = time.perf_counter()
        a_values, b = prog.a_values @ ones, prog.b_values @ ones
        iterate = None
        if solver == "structured" and prog.layout is not None:
            found = structured_sdp.solve_cone_program(
                prog.layout, prog.q, a_values, prog.a_indices, prog.a_indptr, b, warm_start
            )
            iterate = found.iterate
            if found.converged:
                status = OPTIMAL if found.reason == "solved" else OPTIMAL_INACCURATE
                res = self._result(status, found.x, scale, start, time.perf_counter() - start, "structured")
                res, holds = self._checked(res, data, weights, q_i)
                if holds:
                    return replace(res, iterate=iterate)
        try:
            clarabel_solver = getattr(self._solvers, "solver", None)
            if clarabel_solver is None:
                a = sparse.csc_matrix((a_values, prog.a_indices, prog.a_indptr), shape=prog.a_shape)
                clarabel_solver = clarabel.DefaultSolver(self._no_quadratic, prog.q, a, b, prog.cones, self._settings)
                self._solvers.solver = clarabel_solver
            else:  # same pattern, new values: the same as a new solver (SOLVER_OPTS), without its set-up
                clarabel_solver.update(A=a_values, b=b)
            solution = clarabel_solver.solve()
            status = CLARABEL_STATUSES.get(str(solution.status), SOLVER_ERROR)
            solver_time = float(solution.solve_time)
        except (RuntimeError, ValueError) as exc:  # Clarabel's own errors
            self._solvers.solver = None  # the next solve starts from a new solver
            status, solver_time = f"solver_error: {exc}", np.nan
        if status not in OK_STATUSES:
            nan = np.full(self._size, np.nan)
            return replace(self._result(status, nan, scale, start, solver_time, "clarabel"), ok=False, iterate=iterate)
        res = self._result(status, np.asarray(solution.x), scale, start, solver_time, "clarabel")
        return replace(self._checked(res, data, weights, q_i)[0], iterate=iterate)

    def _result(self, status: str, x: np.ndarray, scale: float, start: float, own: float, solver: str) -> SdpResult:
        """The SdpResult of a solution x of the normalised problem, scaled back."""
        n = self.b2.shape[0]
        u_part, z_part, y_part = (x[sl] for sl in self._slices)
        z = np.zeros((n, n))
        rows, cols = _lower_triangle(n)
        z[rows, cols] = z[cols, rows] = z_part
        s2 = scale**2
        return SdpResult(
            status=status,
            ok=True,
            u=scale * u_part,
            alpha1=s2 * float(x[0]),
            alpha2=s2 * float(x[1]),
            z=s2 * z,
            y=s2 * y_part.reshape(self.b2.shape[1], n, order="F"),
            solve_time=time.perf_counter() - start,
            solver_time=own,
            solver=solver,
        )

    def _checked(self, res: SdpResult, data: SdpInput, weights: Weights, q_i: float) -> tuple[SdpResult, bool]:
        """res with its certificate margin, and whether the certificate holds."""
        margins = lmi_margins(res, data, self.b1, self.b2, weights, q_i)
        least = min(margins.values())
        return replace(res, certificate_margin=least), least >= -LMI_TOLERANCE and margins["27c"] > 0


_program_stores: list[ProgramStore] = []
"""The store `compiled_sdp` reads cone programs from and adds to, if the edge gave one."""


def use_program_store(store: ProgramStore | None) -> None:
    """Keep compiled cone programs in `store` (None: build them in each process). The
    edge's processes give one at their start (`formation_sim.quiet.prepare_solvers`)."""
    _program_stores[:] = [] if store is None else [store]
    _compiled.cache_clear()


def program_key(b1: np.ndarray, b2: np.ndarray, n_vertices: int) -> str:
    """What names the cone program of these B1, B2 and vertex count in a `ProgramStore`."""
    digest = hashlib.sha256()
    for array in (b1, b2):
        digest.update(np.ascontiguousarray(array, float).tobytes() + repr(array.shape).encode())
    return f"{digest.hexdigest()[:24]}-{n_vertices}"


def compiled_sdp(b1: np.ndarray, b2: np.ndarray, n_vertices: int) -> RobotSdp:
    """The SDP for these B1, B2 and vertex count, built once per process and kept: every
    robot, thread and task of the process solves the same instance. Building one from
    cvxpy takes 0.1-0.3 s and cvxpy's import 0.5-0.9 s more; with a `ProgramStore` that
    holds its program it takes milliseconds (a cluster worker keeps its own)."""
    return _compiled(b1.tobytes(), b1.shape, b2.tobytes(), b2.shape, n_vertices)


@functools.lru_cache(maxsize=64)
def _compiled(b1_bytes: bytes, b1_shape: tuple, b2_bytes: bytes, b2_shape: tuple, n_vertices: int) -> RobotSdp:
    b1, b2 = np.frombuffer(b1_bytes).reshape(b1_shape), np.frombuffer(b2_bytes).reshape(b2_shape)
    key = program_key(b1, b2, n_vertices)
    for store in _program_stores:
        arrays = store.load(key)
        if arrays is not None:
            try:
                return RobotSdp(b1, b2, n_vertices, ConeProgram.from_arrays(arrays))
            except (KeyError, ValueError, TypeError, IndexError):
                pass  # not a program of this SDP (a damaged or foreign entry): built again below
    sdp = RobotSdp(b1, b2, n_vertices)
    for store in _program_stores:
        store.save(key, sdp.program.arrays())
    return sdp


def solve_sdps(
    b1: np.ndarray,
    b2: np.ndarray,
    batch: list[SdpInput],
    weights: Weights,
    q_i: float,
    solver: str = "clarabel",
    warm_starts: list[structured_sdp.Iterate | None] | None = None,
) -> list[SdpResult]:
    """Several robots' SDPs, one after another: the task a process pool or a cluster runs
    (warm_starts: each robot's, see `RobotSdp.solve`)."""
    starts = warm_starts or [None] * len(batch)
    return [
        compiled_sdp(b1, b2, data.vertices.shape[0]).solve(data, weights, q_i, solver, start)
        for data, start in zip(batch, starts, strict=True)
    ]


def solve_pickled_sdps(batch: bytes) -> bytes:
    """`solve_sdps` on its arguments pickled, its results pickled: the task the controller
    sends an executor. Dask serialises each NumPy array of a task's arguments and results on
    its own, about 0.2 ms an array here: a step of 200 robots in two batches sent some 1,400
    arrays each way, 90-300 ms a step; one bytes object goes as one frame (1.2 MB: 20 ms)."""
    return pickle.dumps(solve_sdps(*pickle.loads(batch)))
