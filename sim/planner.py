"""Trajectory regeneration by mixed-integer programming: Problem 3, docs/method.md section 3, (7)-(14).

Given the team's reference state xi_start at t0 and the original reference's state xi_end
at t0 + M T, find the leader's nominal torques u_d(0..M-1) minimising sum_k |u_d(k)|^2
subject to
- (11a) the leader's nominal model, here the exact RK4 map of (1) over one period
  (the reference must be one the nonlinear model really follows), linearised about the
  current rollout: x(k+1) = F(xb_k, ub_k) + A_k (x(k) - xb_k) + B_k (u(k) - ub_k);
- (11b), (11c) the leader's point and every robot's formation place outside every
  obstacle, each inflated by that robot's radius plus a safety margin, with big-M
  disjunctions (8)-(9): per obstacle one binary per face, sum_p pi_p <= R - 1 and
  a_p . q >= r_p(t) + rho - Mbig_p pi_p; moving obstacles through r_p(t);
- (11d) |u_jd| <= u_j,max;
- x(0) = xi_start and x(M) = xi_end: the detour rejoins the original schedule.

[reading] The paper leaves open where the cos/sin of (11a) are evaluated, and docs/method.md 3
records that a fixed heading cannot leave the line and that the plain fixed-point
iteration is ill-posed. This is sequential convex programming (the iterative MILP of the
paper's reference [15]): every iteration linearises the exact map in all states and
inputs about the rollout of the previous inputs, within a trust region, starting from a
rollout that tracks the original reference (`first_guess`). The first iteration chooses
the binaries (which face keeps each point out) as a MILP on HiGHS with the L1 effort
sum |u| (HiGHS solves MILPs, not MIQPs; SCIP's MIQP took seconds in early measurements,
and `formation-sim bench` compares the two on our MILP); later iterations keep those
faces, which makes each a convex QP with the paper's quadratic effort, solved by
Clarabel, until the rollout is feasible to TOLERANCE or stops moving. The end state and
the faces are exact penalties in the QPs, so an iteration is never infeasible just
because the trust region cannot reach yet; steps are accepted on the true merit.

[gap] A global stage comes first (`replan`, `sim.routes`): the QP iterations from rollouts
that track the shortest routes round the obstacles, each group's face chosen on the
rollout; the MILP above is the fallback when none of them plans.

[gap] No corner cutting: the same face must hold at both ends of every sampling
interval (one binary set per interval, not per sample), so the chord between samples is
outside too; the plan is then checked densely, every substep, on the rollout itself.
Binaries are only created for intervals where the trust region lets a point come near
an obstacle and only for the faces that can hold there, and MILP_BLOCK intervals share
them, which keeps their number at 40-150 and the MILP at 0.1-0.5 s.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import cvxpy as cp
import numpy as np
import scipy.sparse as sp

from sim.obstacles import Obstacle, clearance
from sim.reference import Reference, rotation, turning_places
from sim.robot import rk4_integrate
from sim.routes import Footprint, Route, find_routes
from sim.tracking import tracking_torques

OPTIMAL = "optimal"
"""A plan's status when every check passed (any other status says what failed)."""
STOPPING = "stopping"
"""The status of a plan that brakes the team to rest (`sim.avoidance.stopping_plan`)."""
PLAN_SUBSTEPS = 10
"""RK4 substeps per period of the nominal rollout (and of its dense check)."""
ROUTE_TIE = 1.05
"""Route classes within this ratio of the shortest's length are all refined (length does not
tell them apart), and the plan of least effort is taken; longer ones only when the shorter
ones fail, ..."""
ROUTE_DETOUR = 1.5
"""... and never those longer than this ratio, or than this ratio times the original
reference's own path over the plan (their effort is far higher)."""
MIP_GAP = 0.2
"""The MILP only picks faces (the QPs then optimise): a 20% gap is plenty, and fast."""
MILP_BLOCK = 4
"""Consecutive intervals that share one set of binaries in the MILP."""
MILP_TRUST = np.array([3.0, 3.0, 0.6, 1.0, 0.6])
"""Least trust region |X - Xb| of the MILP iteration: x, y (m), phi (rad), v (m/s),
omega (rad/s). The position part grows to what the obstacles in the way need
(`milp_trust`), so no constant cuts off a detour."""
QP_TRUST = np.array([1.5, 1.5, 0.3, 0.5, 0.3])
"""Initial trust region of the QP iterations (it grows up to MILP_TRUST and shrinks)."""
PENALTY = 1e3
"""Weight of the exact penalties on the end-state miss and on face violations."""
CONVERGED = 5e-3
"""Stop when the rollout moves less than this (m, rad, m/s, rad/s) in an iteration ..."""
TOLERANCE = 1e-2
"""... or when its summed end miss and face violations (m, rad) fall below this."""


@dataclass(frozen=True)
class PlanRequest:
    """What the planner needs. Shapes: start (5,), places (Na, 2), radii (Na,)."""

    t0: float
    period: float
    steps: int
    """M."""
    start: np.ndarray
    base: Reference
    """The original reference: the plan ends on it at t0 + M T."""
    places: np.ndarray
    rotate: bool
    radii: np.ndarray
    margin: float
    obstacles: tuple[Obstacle, ...]
    beta: np.ndarray
    """Nominal [beta1, beta2]."""
    u_max: np.ndarray
    along_reference: bool = False
    """[reading] Hold the plan's heading and turn rate to the reference's, as (11a) does
    when its cos/sin are taken at the reference's heading: the team can then only slow,
    stop, back up and catch up along its path (the paper's Figure 4), never swerve."""
    max_nodes: int = 5000
    """Branch-and-bound nodes of the MILP: the planner's work limit, the same on any
    machine under any load (headless runs are deterministic)."""
    time_limit: float | None = None
    """s of wall clock, on top of the work limits; only for live runs (the server)."""


@dataclass(frozen=True)
class Plan:
    """A regenerated reference for the leader over [t0, t0 + M T] (or why there is none)."""

    status: str
    """OPTIMAL when every check passed, STOPPING for a stop; otherwise what failed."""
    t0: float
    period: float
    inputs: np.ndarray
    """u_d(k), (M, 2), within the limits."""
    states: np.ndarray
    """The nominal rollout at the samples, (M + 1, 5)."""
    dense_t: np.ndarray
    dense_states: np.ndarray
    """The rollout at every substep, (M S + 1, 5)."""
    min_clearance: float
    """Least distance from any robot's disc (at its place) to any obstacle, densely."""
    end_error: float
    iterations: int
    n_binaries: int
    solve_time: float
    """Wall time (s): reported, never used to decide anything in a headless run."""
    milp_time: float
    beta: np.ndarray
    milp_nodes: int = 0
    """The nominal betas of the rollout."""

    @property
    def ok(self) -> bool:
        return self.status == OPTIMAL

    @property
    def t_end(self) -> float:
        return self.t0 + self.period * (len(self.states) - 1)


def rollout(start: np.ndarray, inputs: np.ndarray, beta: np.ndarray, period: float) -> tuple[np.ndarray, np.ndarray]:
    """The nominal model (1) under piecewise-constant inputs, by RK4 on PLAN_SUBSTEPS
    substeps per period: samples (M+1, 5) and every substep (M S + 1, 5).

    Sequential in time, so written on Python floats: numpy's per-call overhead would
    dominate on a 5-vector. v and omega are exactly linear within a period."""
    h = period / PLAN_SUBSTEPS
    x, y, phi, v, w = (float(c) for c in start)
    dense = [(x, y, phi, v, w)]
    for u1, u2 in inputs:
        dv, dw = float(beta[0] * u1), float(beta[1] * u2)
        for _ in range(PLAN_SUBSTEPS):
            # RK4 on (x, y, phi) with v(t), omega(t) linear in t.
            v1, w1 = v, w
            v2, w2 = v + 0.5 * h * dv, w + 0.5 * h * dw
            v4, w4 = v + h * dv, w + h * dw
            p2 = phi + 0.5 * h * w1
            p3 = phi + 0.5 * h * w2
            p4 = phi + h * w2
            x += h / 6.0 * (v1 * math.cos(phi) + 2 * v2 * math.cos(p2) + 2 * v2 * math.cos(p3) + v4 * math.cos(p4))
            y += h / 6.0 * (v1 * math.sin(phi) + 2 * v2 * math.sin(p2) + 2 * v2 * math.sin(p3) + v4 * math.sin(p4))
            phi += h / 6.0 * (w1 + 4 * w2 + w4)
            v, w = v4, w4
            dense.append((x, y, phi, v, w))
    out = np.array(dense)
    return out[::PLAN_SUBSTEPS], out


def _jacobians(xb: np.ndarray, ub: np.ndarray, beta: np.ndarray, period: float) -> tuple[np.ndarray, ...]:
    """F(xb_k, ub_k) and its Jacobians A_k (M, 5, 5), B_k (M, 5, 2) by central differences,
    all steps at once."""
    m = len(ub)
    h = 1e-6
    pert = np.concatenate([np.zeros((1, 7)), h * np.eye(7), -h * np.eye(7)])  # (15, 7)
    xs = xb[:, None, :] + pert[None, :, :5]
    us = ub[:, None, :] + pert[None, :, 5:]
    betas = np.broadcast_to(beta, (m, 15, 2))
    out = rk4_integrate(xs, us, betas, period, PLAN_SUBSTEPS)[-1]  # (M, 15, 5)
    jac = (out[:, 1:8] - out[:, 8:15]) / (2 * h)  # (M, 7, 5)
    f, a, b = out[:, 0], np.transpose(jac[:, :5], (0, 2, 1)), np.transpose(jac[:, 5:], (0, 2, 1))
    assert f.shape == (m, 5) and a.shape == (m, 5, 5) and b.shape == (m, 5, 2), (f.shape, a.shape, b.shape)
    return f, a, b


def place_points(states: np.ndarray, places: np.ndarray, rotate: bool) -> np.ndarray:
    """Each robot's place for leader states (..., 5) -> (..., Na, 2)."""
    if not rotate:
        return states[..., None, :2] + places
    return states[..., None, :2] + np.einsum("...ij,nj->...ni", rotation(states[..., 2]), places)


def plan_clearance(req: PlanRequest, dense_t: np.ndarray, dense: np.ndarray) -> float:
    if not req.obstacles:
        return np.inf
    pts = place_points(dense, req.places, req.rotate)
    return float(np.min(clearance(list(req.obstacles), pts, dense_t, req.radii)))


def face_slacks(req: PlanRequest, states: np.ndarray) -> list[np.ndarray]:
    """For each obstacle, a_p . q - r_p(t) - rho of every face at every place of a rollout
    (M+1, 5): (M+1, Na, R), negative where the inflated place is on the obstacle's side."""
    pts = place_points(states, req.places, req.rotate)  # (M+1, Na, 2)
    times = req.t0 + req.period * np.arange(len(states))
    rho = req.radii + req.margin
    out = []
    for o in req.obstacles:
        offs = np.stack([o.offsets_at(t) for t in times])  # (M+1, R)
        out.append(np.einsum("kni,pi->knp", pts, o.normals) - offs[:, None, :] - rho[None, :, None])
    return out


def interval_violation(req: PlanRequest, states: np.ndarray) -> float:
    """How far the rollout breaks (11b)-(11c) with the no-corner-cutting rule: for every
    obstacle, robot and sampling interval, the best face's smaller slack at the two ends,
    a_p . q - r_p(t) - rho; the sum of the negative ones (0 when the plan is safe)."""
    total = 0.0
    for slack in face_slacks(req, states):
        best = np.max(np.minimum(slack[:-1], slack[1:]), axis=-1)  # (M, Na)
        total += float(np.sum(np.maximum(-best, 0.0)))
    return total


def place_torques(req: PlanRequest, states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """The nominal torques (..., Na, 2) each robot's place asks for at the samples, for
    leader states (..., 5) under inputs (..., 2) (constant over the period, so the
    reference's rate derivatives are zero). The leader's own, for world-frame offsets."""
    rates = inputs * req.beta
    if not req.rotate:
        return np.broadcast_to(inputs[..., None, :], (*inputs.shape[:-1], len(req.places), 2))
    return turning_places(states, rates, np.zeros_like(rates), req.places)[1] / req.beta


def torque_violation(req: PlanRequest, states: np.ndarray, inputs: np.ndarray) -> float:
    """How far the places' torques exceed the limits, summed (0 when every place's are within)."""
    return float(np.sum(np.maximum(np.abs(place_torques(req, states[:-1], inputs)) - req.u_max, 0.0)))


def merit(req: PlanRequest, end: np.ndarray, states: np.ndarray, inputs: np.ndarray) -> float:
    """The exact-penalty merit the trust-region iterations decrease."""
    miss = np.sum(np.abs(states[-1] - end)) + interval_violation(req, states)
    if req.rotate:
        miss += torque_violation(req, states, inputs)
    return float(np.sum(inputs**2) + PENALTY * miss)


@dataclass(frozen=True)
class _Group:
    """The obstacle rows of one (obstacle, robot, interval): for each face that can hold
    within the trust region, its row at both ends of the interval."""

    key: tuple[int, int, int]
    faces: np.ndarray
    """Face ids, (F,)."""
    rows: np.ndarray
    """Row indices, (2, F): end k, end k + 1."""
    big: np.ndarray
    """Big-M per row, (2, F)."""


class _Linearisation:
    """Problem 3 linearised about a rollout, over z = [vec X (M+1, 5), vec U (M, 2)]."""

    def __init__(self, req: PlanRequest, end: np.ndarray, xb: np.ndarray, ub: np.ndarray, trust: np.ndarray) -> None:
        self.req, self.end, self.xb, self.ub, self.trust = req, end, xb, ub, trust
        m = req.steps
        self.nx, self.nu = 5 * (m + 1), 2 * m
        fb, a, b = _jacobians(xb[:-1], ub, req.beta, req.period)
        # X[k+1] - A_k X[k] - B_k U[k] = F_k - A_k xb_k - B_k ub_k.
        shift = sp.eye(5 * m, self.nx, k=5)
        a_blk = sp.hstack([sp.block_diag(list(a)), sp.csr_matrix((5 * m, 5))])
        self.dyn = sp.hstack([shift - a_blk, -sp.block_diag(list(b))]).tocsr()
        self.dyn_rhs = (fb - np.einsum("kij,kj->ki", a, xb[:-1]) - np.einsum("kij,kj->ki", b, ub)).ravel()
        self.zb = np.concatenate([xb.ravel(), ub.ravel()])
        # Along the reference: phi and omega of samples 1..M held to the reference's.
        self.held = np.zeros(0, dtype=int)
        self.held_values = np.zeros(0)
        if req.along_reference:
            ref = req.base.state(req.t0 + req.period * np.arange(1, m + 1))
            self.held = (5 * np.arange(1, m + 1)[:, None] + np.array([2, 4])).ravel()
            phi = req.start[2] + np.unwrap(np.concatenate([[req.start[2]], ref[:, 2]]))[1:] - req.start[2]
            self.held_values = np.stack([phi, ref[:, 4]], axis=1).ravel()
        self.rows, self.rhs, self.groups, self.blocked = self._obstacle_rows()
        self.torque_rows, self.torque_rhs = self._torque_rows() if req.rotate else (None, np.zeros(0))
        self.n_binaries = 0
        """Binaries of the MILP, once solve_milp has built it."""
        self.milp_nodes = 0
        """Branch-and-bound nodes the MILP took."""

    def _obstacle_rows(self) -> tuple[sp.csr_matrix, np.ndarray, list[_Group], bool]:
        """Rows a_p . q_j >= r_p(t_j) + rho (- Mbig pi_p) for the intervals that need them.

        q_j, robot i's place at sample j, is linearised in the leader's state:
        q = p + R(phib) c + J R(phib) c (phi - phib) (just p + c for world-frame offsets).
        Within the trust region q stays within `reach` of its rollout value, so a face
        whose slack s = a . q - r - rho is below -reach |a|_1 cannot hold (dropped), and an
        interval where some face has s >= reach |a|_1 at both ends is safe whatever the
        iteration does (no rows). `blocked`: an interval where no face can hold.
        """
        req = self.req
        reach = float(np.hypot(self.trust[0], self.trust[1]))
        if req.rotate:
            reach += float(self.trust[2] * np.max(np.linalg.norm(req.places, axis=1), initial=0.0))
        pts = place_points(self.xb, req.places, req.rotate)  # (M+1, Na, 2)
        if req.rotate:
            rc = np.einsum("kij,nj->kni", rotation(self.xb[:, 2]), req.places)
            drc = np.stack([-rc[..., 1], rc[..., 0]], axis=-1)  # d(R c)/dphi, (M+1, Na, 2)
        else:
            drc = np.zeros_like(pts)
        const = pts - self.xb[:, None, :2] - drc * self.xb[:, None, 2:3]  # q = [x, y] + drc phi + const
        times = req.t0 + req.period * np.arange(req.steps + 1)
        r_i, c_i, v_i, rhs, groups = [], [], [], [], []
        n_rows, blocked = 0, False
        for n_o, o in enumerate(req.obstacles):
            a = o.normals
            spread = reach * np.sum(np.abs(a), axis=1)  # (R,)
            offs = np.stack([o.offsets_at(t) for t in times])  # (M+1, R)
            for i in range(len(req.places)):
                rho = req.radii[i] + req.margin
                slack = pts[:, i] @ a.T - offs - rho  # (M+1, R)
                can = np.minimum(slack[:-1], slack[1:]) >= -spread  # (M, R)
                sure = np.any(np.minimum(slack[:-1], slack[1:]) >= spread, axis=1)  # (M,)
                for k in np.flatnonzero(~sure):
                    faces = np.flatnonzero(can[k])
                    if len(faces) == 0:
                        blocked = True
                        continue
                    rows = np.empty((2, len(faces)), dtype=int)
                    big = np.empty((2, len(faces)))
                    for end, j in enumerate((k, k + 1)):
                        af = a[faces]
                        idx = n_rows + np.arange(len(faces))
                        rows[end] = idx
                        r_i += [idx, idx, idx]
                        c_i += [np.full(len(faces), 5 * j + c) for c in range(3)]
                        v_i += [af[:, 0], af[:, 1], af @ drc[j, i]]
                        rhs.append(offs[j, faces] + rho - af @ const[j, i])
                        # Big-M: enough to switch a face off anywhere in the trust region.
                        big[end] = np.maximum(-slack[j, faces], 0.0) + spread[faces] + 1.0
                        n_rows += len(faces)
                    groups.append(_Group((n_o, i, int(k)), faces, rows, big))
        mat = (
            sp.csr_matrix(
                (np.concatenate(v_i), (np.concatenate(r_i), np.concatenate(c_i))), shape=(n_rows, self.nx + self.nu)
            )
            if groups
            else sp.csr_matrix((0, self.nx + self.nu))
        )
        return mat, np.concatenate(rhs) if rhs else np.zeros(0), groups, blocked

    def _torque_rows(self) -> tuple[sp.csr_matrix, np.ndarray]:
        """Rows T z >= t that keep every place's torques within the limits, linearised
        about the rollout (central differences in the leader's state and input at each
        sample): tau_b + J (z_k - zb_k) within [-u_max, u_max], both sides as >= rows.

        [gap] With offsets that turn with the heading, a place's torques are not the
        leader's (an outer robot speeds up as the leader turns); bounding the leader's
        alone let sharp detours ask followers for ten times their limits."""
        req = self.req
        m, n_places = req.steps, len(req.places)
        h = 1e-6
        pert = np.concatenate([np.zeros((1, 7)), h * np.eye(7), -h * np.eye(7)])  # (15, 7)
        xs = self.xb[:-1, None, :] + pert[None, :, :5]
        us = self.ub[:, None, :] + pert[None, :, 5:]
        tau = place_torques(req, xs, us)  # (M, 15, Na, 2)
        jac = (tau[:, 1:8] - tau[:, 8:15]) / (2 * h)  # (M, 7, Na, 2)
        base = tau[:, 0]  # (M, Na, 2)
        cols = np.concatenate(
            [5 * np.arange(m)[:, None] + np.arange(5), self.nx + 2 * np.arange(m)[:, None] + np.arange(2)], axis=1
        )  # (M, 7): z indices of x_k and u_k
        zb_k = self.zb[cols]  # (M, 7)
        coef = np.transpose(jac, (0, 2, 3, 1)).reshape(m, n_places * 2, 7)  # row (k, i, j) over the 7 columns
        lin = base.reshape(m, -1) - np.einsum("krc,kc->kr", coef, zb_k)  # tau = lin + coef . z_k
        u_max = np.tile(req.u_max, n_places)
        rows = np.concatenate([-coef, coef], axis=1).reshape(-1, 7)  # -tau >= -u_max and tau >= -u_max
        rhs = np.concatenate([lin - u_max, -u_max - lin], axis=1).ravel()
        r_idx = np.repeat(np.arange(len(rows)), 7)
        c_idx = np.repeat(cols, 4 * n_places, axis=0).ravel()
        mat = sp.csr_matrix((rows.ravel(), (r_idx, c_idx)), shape=(len(rows), self.nx + self.nu))
        return mat, rhs

    def _common(self, z: cp.Variable) -> tuple[list, cp.Expression]:
        """Dynamics, start, trust region and torque limits; and the end-state miss
        |x(M) - xi_end|_1, which the objectives penalise (an exact penalty: zero whenever
        the linearisation can reach the end, and never infeasible when it cannot yet)."""
        req = self.req
        x, u = z[: self.nx], z[self.nx :]
        cons = [
            self.dyn @ z == self.dyn_rhs,
            x[:5] == req.start,
            cp.abs(x - self.xb.ravel()) <= np.tile(self.trust, req.steps + 1),
            cp.abs(u) <= np.tile(req.u_max, req.steps),
        ]
        if len(self.held):
            cons.append(x[self.held] == self.held_values)
        return cons, cp.norm1(x[-5:] - self.end)

    def solve_milp(
        self, max_nodes: int, time_limit: float | None, solver: str = cp.HIGHS, block: int = MILP_BLOCK
    ) -> tuple[str, np.ndarray | None, dict]:
        """Choose the faces: a MILP on HiGHS with the L1 effort. Returns the status, z and
        the face that holds for each group.

        Binaries are shared by MILP_BLOCK consecutive intervals of one obstacle and robot
        (the same face holds over all of them): fewer binaries, a much faster MILP, and
        still a choice of faces that the QP iterations then refine interval by interval."""
        z = cp.Variable(self.nx + self.nu)
        cons, miss = self._common(z)
        blocks: dict[tuple[int, int, int], list[_Group]] = {}
        for g in self.groups:
            blocks.setdefault((g.key[0], g.key[1], g.key[2] // block), []).append(g)
        hard, shared = [], []  # (group, face column) rows that must hold; (groups, faces) to choose
        for members in blocks.values():
            common = set(members[0].faces.tolist()).intersection(*(m.faces.tolist() for m in members[1:]))
            units = [(members, sorted(common))] if common else [([m], m.faces.tolist()) for m in members]
            for groups, faces in units:
                if len(faces) == 1:
                    hard += [(g, int(np.flatnonzero(g.faces == faces[0])[0])) for g in groups]
                else:
                    shared.append((groups, faces))
        if hard:
            idx = np.concatenate([g.rows[:, col] for g, col in hard])
            cons.append(self.rows[idx] @ z >= self.rhs[idx])
        n_bin = sum(len(f) for _, f in shared)
        self.n_binaries = n_bin
        pi = cp.Variable(n_bin, boolean=True) if n_bin else None
        if shared:
            idx, col, big, first = [], [], [], 0
            for groups, faces in shared:
                for g in groups:
                    cols = [int(np.flatnonzero(g.faces == f)[0]) for f in faces]
                    for end in range(2):
                        idx.append(g.rows[end, cols])
                        col.append(first + np.arange(len(faces)))
                        big.append(g.big[end, cols])
                cons.append(cp.sum(pi[first : first + len(faces)]) <= len(faces) - 1)
                first += len(faces)
            idx, col, big = np.concatenate(idx), np.concatenate(col), np.concatenate(big)
            sel = sp.csr_matrix((big, (np.arange(len(idx)), col)), shape=(len(idx), n_bin))
            cons.append(self.rows[idx] @ z >= self.rhs[idx] - sel @ pi)
        prob = cp.Problem(cp.Minimize(cp.norm1(z[self.nx :]) + PENALTY * miss), cons)
        try:
            if solver == cp.HIGHS:
                # One thread: HiGHS's MIP is then deterministic on any machine.
                opts = {"mip_rel_gap": MIP_GAP, "mip_max_nodes": max_nodes, "threads": 1}
                prob.solve(solver=solver, **opts, **({} if time_limit is None else {"time_limit": time_limit}))
            else:
                prob.solve(solver=solver)
        except cp.SolverError as exc:
            return f"solver_error: {exc}", None, {}
        stats = prob.solver_stats.extra_stats if prob.solver_stats else None
        self.milp_nodes = int(getattr(stats, "mip_node_count", 0) or 0)
        # At the node limit HiGHS returns its best solution so far (USER_LIMIT): the faces it
        # picks are as good a start for the QPs as any.
        if prob.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE, cp.USER_LIMIT) or z.value is None:
            return str(prob.status), None, {}
        chosen = {g.key: int(g.faces[col]) for g, col in hard}
        values = np.round(pi.value).astype(int) if pi is not None else np.zeros(0, int)
        first = 0
        for groups, faces in shared:
            face = faces[int(np.flatnonzero(values[first : first + len(faces)] == 0)[0])]
            chosen.update({g.key: face for g in groups})
            first += len(faces)
        return OPTIMAL, np.asarray(z.value), chosen

    def solve_qp(self, faces: dict) -> tuple[str, np.ndarray | None, float]:
        """Faces fixed: a convex QP with the paper's quadratic effort. A group whose face is
        unknown or no longer possible takes the face that holds best on the rollout. The
        end state and the face rows are soft (exact penalties). Returns status, z, objective.

        Built as sparse matrices and handed to Clarabel directly: the structure changes with
        every linearisation, so cvxpy would recompile each time, at several times the cost
        of the solve itself."""
        import clarabel

        req = self.req
        n = self.nx + self.nu
        keep = []
        slack = self.rows @ self.zb - self.rhs  # every row's slack on the rollout
        for g in self.groups:
            hit = np.flatnonzero(g.faces == faces.get(g.key, -1))
            if len(hit):
                col = int(hit[0])
            else:
                col = int(np.argmax(np.min(slack[g.rows], axis=0)))
                faces[g.key] = int(g.faces[col])
            keep += [g.rows[0, col], g.rows[1, col]]
        soft_rows, soft_rhs = self.rows[np.array(keep, dtype=int)], self.rhs[np.array(keep, dtype=int)]
        if self.torque_rows is not None:  # the places' torque limits, soft like the faces
            soft_rows, soft_rhs = sp.vstack([soft_rows, self.torque_rows]), np.concatenate([soft_rhs, self.torque_rhs])
        k = soft_rows.shape[0]
        total = n + 5 + k  # z, end slack e, soft-row slack s
        eye_x = sp.eye(self.nx, total, format="csr")
        eye_u = sp.eye(self.nu, total, k=self.nx, format="csr")
        end_x = sp.eye(5, total, k=self.nx - 5, format="csr")
        end_e = sp.eye(5, total, k=n, format="csr")
        face_s = sp.eye(k, total, k=n + 5, format="csr")
        pad = sp.csr_matrix((0, 0))
        face_rows = sp.hstack([soft_rows, sp.csr_matrix((k, 5 + k))]) if k else pad
        blocks = [
            (sp.hstack([self.dyn, sp.csr_matrix((self.dyn.shape[0], 5 + k))]), self.dyn_rhs),
            (sp.eye(5, total, format="csr"), req.start),
        ]
        if len(self.held):
            held_rows = sp.csr_matrix(
                (np.ones(len(self.held)), (np.arange(len(self.held)), self.held)), (len(self.held), total)
            )
            blocks.append((held_rows, self.held_values))
        n_zero = sum(b.shape[0] for b, _ in blocks)
        trust = np.tile(self.trust, req.steps + 1)
        umax = np.tile(req.u_max, req.steps)
        blocks += [
            (eye_x, self.xb.ravel() + trust),
            (-eye_x, -self.xb.ravel() + trust),
            (eye_u, umax),
            (-eye_u, umax),
            (end_x - end_e, self.end),
            (-end_x - end_e, -self.end),
            (-end_e, np.zeros(5)),
        ]
        if k:
            blocks += [(-face_rows - face_s, -soft_rhs), (-face_s, np.zeros(k))]
        a_mat = sp.vstack([b for b, _ in blocks]).tocsc()
        b_vec = np.concatenate([v for _, v in blocks])
        p_mat = sp.diags(np.concatenate([np.zeros(self.nx), 2.0 * np.ones(self.nu), np.zeros(5 + k)])).tocsc()
        q_vec = np.concatenate([np.zeros(n), PENALTY * np.ones(5 + k)])
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        cones = [clarabel.ZeroConeT(n_zero), clarabel.NonnegativeConeT(a_mat.shape[0] - n_zero)]
        sol = clarabel.DefaultSolver(p_mat, q_vec, a_mat, b_vec, cones, settings).solve()
        status = str(sol.status)
        if status not in ("Solved", "AlmostSolved"):
            return status.lower(), None, np.inf
        return OPTIMAL, np.asarray(sol.x)[:n], float(sol.obj_val)


def first_guess(req: PlanRequest, route: Route | None = None) -> np.ndarray:
    """Inputs that bring the nominal model onto the original reference, obstacles ignored:
    the reference's feedforward plus the tracking law of `sim.tracking` (aimed at the next
    sample's reference), within the limits. From a start on the reference this is the reference
    itself; from rest or from the middle of a detour it gives the linearisation speed and
    heading to work with (at v = 0 the linearised model cannot move sideways).

    With a route of the global stage (`sim.routes`), the law tracks the route instead, at
    a constant speed along it, arriving on the original reference's state at t0 + M T."""
    times = req.t0 + req.period * np.arange(req.steps + 1)
    ref, rates = req.base.state(times), req.base.rates(times)
    if route is not None:
        ref, rates = route_targets(route, ref[-1], req.steps, req.period), np.zeros_like(rates)
    x = req.start.copy()
    inputs = np.zeros((req.steps, 2))
    for k in range(req.steps):
        inputs[k] = tracking_torques(x, ref[k + 1], rates[k], req.beta, req.period, req.u_max)
        if req.along_reference:  # keep the reference's own turn: the heading is held
            inputs[k, 1] = np.clip(rates[k, 1] / req.beta[1], -req.u_max[1], req.u_max[1])
        x = rollout(x, inputs[k : k + 1], req.beta, req.period)[0][-1]
    return inputs


def route_targets(route: Route, end: np.ndarray, steps: int, period: float) -> np.ndarray:
    """States (M + 1, 5) that run along a route at a constant speed: its length over M T,
    heading along each segment, and the end state itself at the last sample."""
    seg = np.diff(route.points, axis=0)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
    s = np.linspace(0.0, cum[-1], steps + 1)
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    frac = (s - cum[k]) / np.maximum(cum[k + 1] - cum[k], 1e-12)
    out = np.zeros((steps + 1, 5))
    out[:, :2] = route.points[k] + frac[:, None] * seg[k]
    out[:, 2] = np.arctan2(seg[k, 1], seg[k, 0])
    out[:, 3] = cum[-1] / (steps * period)
    out[-1] = end
    return out


def trust_for_detour(req: PlanRequest, xb: np.ndarray) -> np.ndarray:
    """The MILP's trust region: MILP_TRUST, widened to reach round every obstacle that the
    rollout's places run into.

    Pushing the places that are inside an inflated obstacle out through one of its faces
    takes a move of max (r_p(t) + rho - a_p . q) along a_p. The region holds that move for
    every face of every such obstacle (so the MILP may choose any way round, not only the
    nearest), plus a metre for the path to curve; the heading and turn-rate parts grow
    with it (a quarter of a radian per metre, at most 1.5), since a path that moves d
    sideways within a few metres must turn."""
    need = 0.0
    for slack in face_slacks(req, xb):
        inside = np.all(slack < 0.0, axis=-1)  # (M+1, Na)
        if inside.any():
            need = max(need, float(np.max(-slack[inside])))
    trust = MILP_TRUST.copy()
    trust[:2] = np.maximum(trust[:2], need + 1.0)
    trust[[2, 4]] = np.maximum(trust[[2, 4]], min(1.5, 0.25 * need))
    return trust


def _refine(
    req: PlanRequest,
    end: np.ndarray,
    ub: np.ndarray,
    faces: dict,
    cap: np.ndarray,
    deadline: float | None,
    limit: int,
    reselect: bool = False,
) -> tuple[str, np.ndarray, int]:
    """The QP iterations from inputs ub with these faces (a group missing from `faces`
    takes the face that holds best on the rollout; with `reselect`, every group does, at
    every iteration, so the rollout may slide from face to face round a corner). Each step is accepted only if the true
    merit (on the nonlinear rollout) falls by at least a tenth of what the linear model
    predicted; the trust region grows (up to `cap`) after good steps and shrinks after bad
    ones (a standard SCP safeguard). Returns the status, the inputs and the iterations."""
    m = req.steps
    xb, _ = rollout(req.start, ub, req.beta, req.period)
    trust = np.minimum(QP_TRUST, cap)
    current = merit(req, end, xb, ub)
    iterations, status = 0, OPTIMAL
    while iterations < limit:
        if deadline is not None and time.perf_counter() > deadline:
            return "time_limit", ub, iterations
        iterations += 1
        lin = _Linearisation(req, end, xb, ub, trust)
        if reselect:
            faces = {}
        qp_status, z, predicted = lin.solve_qp(faces)
        if qp_status != OPTIMAL or z is None:
            return qp_status, ub, iterations
        new_u = np.clip(z[lin.nx :].reshape(m, 2), -req.u_max, req.u_max)
        new_x, _ = rollout(req.start, new_u, req.beta, req.period)
        new = merit(req, end, new_x, new_u)
        gain, actual = current - predicted, current - new
        if gain <= 1e-7 * max(1.0, current):
            break  # the linear model sees no better point: converged
        if actual >= 0.1 * gain:
            change = np.max(np.abs(new_x - xb))
            xb, ub, current = new_x, new_u, new
            if actual >= 0.7 * gain:
                trust = np.minimum(trust * 1.5, cap)
            # Done when the rollout stops moving, or when it is feasible to within
            # TOLERANCE (m, rad: far inside the margin). The effort is by then the QP's
            # optimum to within the linearisation error.
            infeasibility = (current - float(np.sum(ub**2))) / PENALTY
            if change < CONVERGED or infeasibility < TOLERANCE:
                break
        else:
            trust = trust * 0.5
            if trust[0] < 1e-3:
                break
    return status, ub, iterations


def _checked(req: PlanRequest, end: np.ndarray, status: str, ub: np.ndarray) -> tuple[str, tuple]:
    """The rollout of ub checked densely: the final status, and the rollout's pieces."""
    states, dense = rollout(req.start, ub, req.beta, req.period)
    dense_t = req.t0 + req.period * np.arange(len(dense)) / PLAN_SUBSTEPS
    clear = plan_clearance(req, dense_t, dense)
    end_err = float(np.max(np.abs(states[-1] - end)))
    if status == OPTIMAL:
        if end_err > 0.05:
            status = "does_not_rejoin"
        elif clear < 0.5 * req.margin:
            status = "unsafe"
        elif np.max(np.abs(place_torques(req, states[:-1], ub)) / req.u_max) > 1.0 + 1e-3:
            status = "beyond_a_place_torque_limit"
    return status, (states, dense_t, dense, clear, end_err)


def replan(
    req: PlanRequest,
    max_iterations: int = 15,
    milp_solver: str = cp.HIGHS,
    global_stage: bool = True,
    milp_block: int = MILP_BLOCK,
) -> Plan:
    """Solve Problem 3 and check the result densely.

    First the global stage (`sim.routes`, unless the plan must hold the reference's
    heading): for each route class, shortest first, the QP iterations from a rollout that
    tracks the route, its faces chosen on that rollout. When none of them plans, the
    sequential scheme of the module's docstring: the MILP picks the faces, the QPs refine.
    `global_stage=False, milp_block=1` is the MILP alone with a binary set per interval:
    the bench's reference for the plans' effort.
    """
    start_time = time.perf_counter()
    deadline = None if req.time_limit is None else start_time + req.time_limit
    m = req.steps
    end = req.base.state(np.array([req.t0 + req.period * m]))[0]
    iterations, n_binaries, milp_nodes, milp_time, found = 0, 0, 0, 0.0, None
    status, ub = "no_route", first_guess(req)
    if global_stage and req.obstacles and not req.along_reference:
        found = find_routes(
            req.start[:2],
            end[:2],
            req.t0,
            req.t0 + req.period * m,
            req.obstacles,
            Footprint(req.places, req.radii, req.margin, req.rotate),
        )
        best = np.inf
        path = req.base.state(req.t0 + req.period * np.linspace(0.0, m, 50))[:, :2]
        travel = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))
        for route in found.routes:
            ratio = route.length / found.routes[0].length
            if ratio > ROUTE_TIE and (ratio > ROUTE_DETOUR or best < np.inf):
                continue  # clearly longer: tried only while nothing has planned, and never far longer
            if route.length > ROUTE_DETOUR * travel + 2.0:
                continue  # the team would have to run at over 1.5 times the reference's speed
            got, u, used = _refine(req, end, first_guess(req, route), {}, MILP_TRUST, deadline, max_iterations, True)
            iterations += used
            got, _ = _checked(req, end, got, u)
            if got == OPTIMAL and np.sum(u**2) < best:
                status, ub, best = got, u, float(np.sum(u**2))
    if status != OPTIMAL:
        ub = first_guess(req)
        xb, _ = rollout(req.start, ub, req.beta, req.period)
        t_milp = time.perf_counter()
        # The MILP at the usual trust region first (fewer binaries, fast); only when no way is
        # found within it, again with the region widened to reach round what is in the way.
        for milp_trust in dict.fromkeys([tuple(MILP_TRUST), tuple(trust_for_detour(req, xb))]):
            milp_trust = np.array(milp_trust)
            lin = _Linearisation(req, end, xb, ub, milp_trust)
            if lin.blocked:
                status, z, faces = "blocked", None, {}
            else:
                status, z, faces = lin.solve_milp(req.max_nodes, req.time_limit, milp_solver, milp_block)
            iterations += 1
            if status == OPTIMAL:
                break
        milp_time = time.perf_counter() - t_milp
        n_binaries, milp_nodes = lin.n_binaries, lin.milp_nodes
        if status == OPTIMAL and z is not None:
            ub = np.clip(z[lin.nx :].reshape(m, 2), -req.u_max, req.u_max)
            status, ub, used = _refine(req, end, ub, faces, milp_trust, deadline, max_iterations - 1)
            iterations += used
    status, (states, dense_t, dense, clear, end_err) = _checked(req, end, status, ub)
    if status != OPTIMAL and found is not None and (found.closed_gap or not found.routes):
        status = found.reason(m, req.period)  # says why, better than the last solver's status
    return Plan(
        status=status,
        t0=req.t0,
        period=req.period,
        inputs=ub,
        states=states,
        dense_t=dense_t,
        dense_states=dense,
        min_clearance=clear,
        end_error=end_err,
        iterations=iterations,
        n_binaries=n_binaries,
        milp_nodes=milp_nodes,
        solve_time=time.perf_counter() - start_time,
        milp_time=milp_time,
        beta=req.beta,
    )


@dataclass(frozen=True)
class PlannedReference:
    """The regenerated reference: the plan over [t0, t_end), the original elsewhere.

    Inside the plan the state is exact: integrated from the sample under that period's
    input; the rates are beta * u_d(k), so u_d is the feedforward the robots get."""

    base: Reference
    plan: Plan

    def _split(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p = self.plan
        inside = (t >= p.t0) & (t < p.t_end)
        k = np.clip(((t[inside] - p.t0) / p.period).astype(int), 0, len(p.inputs) - 1)
        return inside, k, t[inside] - (p.t0 + k * p.period)

    def state(self, t: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, float))
        out = np.array(self.base.state(t), dtype=float)
        inside, k, frac = self._split(t)
        p = self.plan
        for n, kk, ff in zip(np.flatnonzero(inside), k, frac, strict=True):
            out[n] = rk4_integrate(p.states[kk], p.inputs[kk], p.beta, ff, 4)[-1] if ff > 0 else p.states[kk]
        return out

    def rates(self, t: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, float))
        out = np.array(self.base.rates(t), dtype=float)
        inside, k, _ = self._split(t)
        out[inside] = self.plan.inputs[k] * self.plan.beta
        return out

    def rate_derivatives(self, t: np.ndarray) -> np.ndarray:
        """Zero inside the plan: its inputs are constant over each period."""
        t = np.atleast_1d(np.asarray(t, float))
        out = np.array(self.base.rate_derivatives(t), dtype=float)
        out[self._split(t)[0]] = 0.0
        return out
