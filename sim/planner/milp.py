"""The MILP that picks the faces (8)-(9): big-M disjunctions on HiGHS, with the L1 effort."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from sim.planner.constraints import PENALTY, Group, Linearisation
from sim.planner.model import OPTIMAL

MIP_GAP = 0.2
"""The MILP only picks faces (the QPs then optimise): a 20% gap is plenty, and fast."""
MILP_BLOCK = 4
"""Consecutive intervals that share one set of binaries in the MILP."""


def solve_milp(
    lin: Linearisation, max_nodes: int, time_limit: float | None, solver: str = "HIGHS", block: int = MILP_BLOCK
) -> tuple[str, np.ndarray | None, dict]:
    """Choose the faces: a MILP on HiGHS with the L1 effort. Returns the status, z and
    the face that holds for each group.

    Binaries are shared by MILP_BLOCK consecutive intervals of one obstacle and robot
    (the same face holds over all of them): fewer binaries, a much faster MILP, and
    still a choice of faces that the QP iterations then refine interval by interval.

    cvxpy is imported here: a run that never needs a MILP (most do not) starts 0.5-0.9 s
    sooner without it."""
    import cvxpy as cp

    z = cp.Variable(lin.nx + lin.nu)
    eq, e, le, g = lin.hard_blocks()
    cons = [eq @ z == e, le @ z <= g]
    miss = cp.norm1(z[lin.nx - 5 : lin.nx] - lin.end)  # |x(M) - xi_end|_1: an exact penalty
    blocks: dict[tuple[int, int, int], list[Group]] = {}
    for g in lin.groups:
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
        cons.append(lin.rows[idx] @ z >= lin.rhs[idx])
    n_bin = sum(len(f) for _, f in shared)
    lin.n_binaries = n_bin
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
        cons.append(lin.rows[idx] @ z >= lin.rhs[idx] - sel @ pi)
    prob = cp.Problem(cp.Minimize(cp.norm1(z[lin.nx :]) + PENALTY * miss), cons)
    try:
        if solver == cp.HIGHS:
            # One thread: HiGHS's MIP is then deterministic on any machine. No RINS or RENS:
            # with highspy 1.16.1 one of their sub-MIPs never returned on a random set-up's
            # first plan (seed 50: 26+ min, no incumbent, past the node limit, which does not
            # reach inside a sub-MIP); without them that plan stops at the node limit (58 s).
            opts = {
                "mip_rel_gap": MIP_GAP,
                "mip_max_nodes": max_nodes,
                "threads": 1,
                "mip_heuristic_run_rins": False,
                "mip_heuristic_run_rens": False,
            }
            prob.solve(solver=solver, **opts, **({} if time_limit is None else {"time_limit": time_limit}))
        else:
            prob.solve(solver=solver)
    except cp.SolverError as exc:
        return f"solver_error: {exc}", None, {}
    stats = prob.solver_stats.extra_stats if prob.solver_stats else None
    lin.milp_nodes = int(getattr(stats, "mip_node_count", 0) or 0)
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
