"""Problem 3's constraints (11b)-(11d), linearised about a rollout and built once as sparse
blocks for both the MILP (`sim.planner.milp`) and the QPs (`sim.planner.qp`); the checks
and the merit the iterations decrease."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from sim.obstacles import swept_clearance
from sim.planner.model import PlanRequest, jacobians, place_points, place_torques
from sim.reference import rotation

PENALTY = 1e3
"""Weight of the exact penalties on the end-state miss and on face violations."""
LATERAL_HEADING = 0.5
"""rad a plan under a lateral limit may turn from the reference's heading."""


def plan_clearance(req: PlanRequest, dense_t: np.ndarray, dense: np.ndarray) -> float:
    if not req.obstacles:
        return np.inf
    pts = place_points(dense, req.places, req.rotate)
    return float(np.min(swept_clearance(list(req.obstacles), pts, dense_t, req.radii)))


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
class Group:
    """The obstacle rows of one (obstacle, robot, interval): for each face that can hold
    within the trust region, its row at both ends of the interval."""

    key: tuple[int, int, int]
    faces: np.ndarray
    """Face ids, (F,)."""
    rows: np.ndarray
    """Row indices, (2, F): end k, end k + 1."""
    big: np.ndarray
    """Big-M per row, (2, F)."""


class Linearisation:
    """Problem 3 linearised about a rollout, over z = [vec X (M+1, 5), vec U (M, 2)]."""

    def __init__(self, req: PlanRequest, end: np.ndarray, xb: np.ndarray, ub: np.ndarray, trust: np.ndarray) -> None:
        self.req, self.end, self.xb, self.ub, self.trust = req, end, xb, ub, trust
        m = req.steps
        self.nx, self.nu = 5 * (m + 1), 2 * m
        fb, a, b = jacobians(xb[:-1], ub, req.beta, req.period)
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

    def _obstacle_rows(self) -> tuple[sp.csr_matrix, np.ndarray, list[Group], bool]:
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
                    groups.append(Group((n_o, i, int(k)), faces, rows, big))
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

    def hard_blocks(self) -> tuple[sp.csr_matrix, np.ndarray, sp.csr_matrix, np.ndarray]:
        """The constraints both the MILP and the QPs take as they are, built once over z:
        equalities E z = e (the dynamics (11a), the start, a held heading) and inequalities
        G z <= g (the trust region, the torque limits (11d), a lateral limit)."""
        req, n = self.req, self.nx + self.nu
        eq = [(self.dyn, self.dyn_rhs), (sp.eye(5, n, format="csr"), req.start)]
        if len(self.held):
            held = sp.csr_matrix((np.ones(len(self.held)), (np.arange(len(self.held)), self.held)), (len(self.held), n))
            eq.append((held, self.held_values))
        eye_x, eye_u = sp.eye(self.nx, n, format="csr"), sp.eye(self.nu, n, k=self.nx, format="csr")
        trust, umax = np.tile(self.trust, req.steps + 1), np.tile(req.u_max, req.steps)
        le = [(eye_x, self.xb.ravel() + trust), (-eye_x, trust - self.xb.ravel()), (eye_u, umax), (-eye_u, umax)]
        if req.lateral_limit > 0.0:
            # |n_k . (p_k - r_k)| <= d at samples 1..M, n_k the reference's left normal.
            m = req.steps
            ref = req.base.state(req.t0 + req.period * np.arange(1, m + 1))
            normal = np.stack([-np.sin(ref[:, 2]), np.cos(ref[:, 2])], axis=1)  # (M, 2)
            cols = 5 * np.arange(1, m + 1)[:, None] + np.arange(2)
            side = sp.csr_matrix((normal.ravel(), (np.repeat(np.arange(m), 2), cols.ravel())), (m, n))
            across = np.sum(normal * ref[:, :2], axis=1)
            le += [(side, req.lateral_limit + across), (-side, req.lateral_limit - across)]
            # The heading within LATERAL_HEADING of the reference's: a shift, not a turn away.
            phi = req.start[2] + np.unwrap(np.concatenate([[req.start[2]], ref[:, 2]]))[1:] - req.start[2]
            head = sp.csr_matrix((np.ones(m), (np.arange(m), 5 * np.arange(1, m + 1) + 2)), (m, n))
            le += [(head, phi + LATERAL_HEADING), (-head, LATERAL_HEADING - phi)]
        return (
            sp.vstack([a for a, _ in eq]).tocsr(),
            np.concatenate([b for _, b in eq]),
            sp.vstack([a for a, _ in le]).tocsr(),
            np.concatenate([b for _, b in le]),
        )
