"""The convex QP with the faces fixed: the paper's quadratic effort, on Clarabel directly."""

from __future__ import annotations

import clarabel
import numpy as np
import scipy.sparse as sp

from sim.planner.constraints import PENALTY, Linearisation
from sim.planner.model import OPTIMAL


def solve_qp(lin: Linearisation, faces: dict) -> tuple[str, np.ndarray | None, float]:
    """Faces fixed: a convex QP with the paper's quadratic effort. A group whose face is
    unknown or no longer possible takes the face that holds best on the rollout. The
    end state and the face rows are soft (exact penalties). Returns status, z, objective.

    Built as sparse matrices and handed to Clarabel directly: the structure changes with
    every linearisation, so cvxpy would recompile each time, at several times the cost
    of the solve itself."""
    n = lin.nx + lin.nu
    keep = []
    slack = lin.rows @ lin.zb - lin.rhs  # every row's slack on the rollout
    for g in lin.groups:
        hit = np.flatnonzero(g.faces == faces.get(g.key, -1))
        if len(hit):
            col = int(hit[0])
        else:
            col = int(np.argmax(np.min(slack[g.rows], axis=0)))
            faces[g.key] = int(g.faces[col])
        keep += [g.rows[0, col], g.rows[1, col]]
    soft_rows, soft_rhs = lin.rows[np.array(keep, dtype=int)], lin.rhs[np.array(keep, dtype=int)]
    if lin.torque_rows is not None:  # the places' torque limits, soft like the faces
        soft_rows, soft_rhs = sp.vstack([soft_rows, lin.torque_rows]), np.concatenate([soft_rhs, lin.torque_rhs])
    k = soft_rows.shape[0]
    total = n + 5 + k  # z, end slack e, soft-row slack s
    end_x = sp.eye(5, total, k=lin.nx - 5, format="csr")
    end_e = sp.eye(5, total, k=n, format="csr")
    face_s = sp.eye(k, total, k=n + 5, format="csr")
    eq, e, le, g = lin.hard_blocks()
    pad = sp.csr_matrix((0, 0))
    face_rows = sp.hstack([soft_rows, sp.csr_matrix((k, 5 + k))]) if k else pad
    blocks = [
        (sp.hstack([eq, sp.csr_matrix((eq.shape[0], 5 + k))]), e),
        (sp.hstack([le, sp.csr_matrix((le.shape[0], 5 + k))]), g),
        (end_x - end_e, lin.end),
        (-end_x - end_e, -lin.end),
        (-end_e, np.zeros(5)),
    ]
    n_zero = eq.shape[0]
    if k:
        blocks += [(-face_rows - face_s, -soft_rhs), (-face_s, np.zeros(k))]
    a_mat = sp.vstack([b for b, _ in blocks]).tocsc()
    b_vec = np.concatenate([v for _, v in blocks])
    p_mat = sp.diags(np.concatenate([np.zeros(lin.nx), 2.0 * np.ones(lin.nu), np.zeros(5 + k)])).tocsc()
    q_vec = np.concatenate([np.zeros(n), PENALTY * np.ones(5 + k)])
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    cones = [clarabel.ZeroConeT(n_zero), clarabel.NonnegativeConeT(a_mat.shape[0] - n_zero)]
    sol = clarabel.DefaultSolver(p_mat, q_vec, a_mat, b_vec, cones, settings).solve()
    status = str(sol.status)
    if status not in ("Solved", "AlmostSolved"):
        return status.lower(), None, np.inf
    return OPTIMAL, np.asarray(sol.x)[:n], float(sol.obj_val)
