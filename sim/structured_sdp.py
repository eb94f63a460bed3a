"""A primal-dual interior-point solver for the robot SDP's one cone program (issue 26).

The SDP (27) of `sim.sdp` is, in Clarabel's form, min q^T x subject to A x + s = b with s in
a product of a nonnegative orthant (5 rows) and a few small PSD cones (3, 6, 7, 12 and one
10 per vertex of Omega), x of 44 entries. Clarabel solves it as a general sparse problem:
it factors a 347-row KKT system holding a dense block per cone at every iteration. Here
the Newton system is reduced to its 44x44 Schur complement instead, formed directly from
A's nonzero entries (about half of cvxpy's pattern is zero in every instance), with
Nesterov-Todd scaling and Mehrotra's predictor-corrector (L. Vandenberghe, "The CVXOPT
linear and quadratic cone program solvers", 2010, sections 3-5, without the homogeneous
embedding), compiled with numba (`nogil`: robots' solves run on threads side by side).

It cannot tell infeasibility from slow progress: it gives up at an iteration cap or on a
lost Cholesky factor, and the caller hands that instance to Clarabel, which also stands
behind every solution this solver returns that fails the eigenvalue check.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

MAX_ITERATIONS = 40
"""Seen: 16-24 iterations on Example 1 (median 20), up to 36 on curved 12-vertex random
cases; past this, Clarabel solves the instance."""
WARM_MAX_ITERATIONS = 30
"""A warm-started solve (see WARM_ITERATION) that has not converged by then, or stops
otherwise, starts again from CVXOPT's point. Warm solves that converge took at most 26
iterations on Example 1, the circle and Example 2; without the restart 6 of Example 2's 240
ran to MAX_ITERATIONS and went to Clarabel."""
TOL_FEAS = 1e-8
"""Primal and dual residuals, relative to the data's size."""
TOL_GAP = 1e-7
"""Duality gap s^T z, absolute or relative to the objective (the problem is solved at unit
error scale, so the objective is of order 1)."""
STEP_FRACTION = 0.99
WARM_ITERATION, WARM_GAP = 3, 3.0
"""The iterate a solve keeps for the same robot's next one (`Iterate`): the first after
this many iterations whose gap s^T z is below WARM_GAP (the problem is at unit error scale).
Consecutive samples' problems differ little, and such an early iterate is well inside the
cone and near the new problem's central path: on Example 1's 240 SDPs of 40 s, 20 -> 12
iterations (median); an iterate from near the optimum (gap 1e-3) saved one."""


@dataclass(frozen=True)
class ConeLayout:
    """Where each row of the cone program lies: the first `n_nonneg` rows are the orthant;
    then each PSD block's svec (Clarabel's: upper triangle by columns, off-diagonal entries
    times sqrt 2). PSD row r (counted from n_nonneg) is entry (i[r], j[r]) of block
    blocks[r], held in a stack of size x size matrices (block k in its top-left
    block_sizes[k] corner), its matrix entry the svec entry times weight[r]."""

    n_nonneg: int
    size: int
    block_sizes: tuple[int, ...]
    blocks: np.ndarray
    i: np.ndarray
    j: np.ndarray
    weight: np.ndarray


def cone_layout(n_nonneg: int, block_sizes: tuple[int, ...]) -> ConeLayout:
    blocks, ii, jj, weight = [], [], [], []
    for b, d in enumerate(block_sizes):
        for col in range(d):
            for r in range(col + 1):
                blocks.append(b)
                ii.append(r)
                jj.append(col)
                weight.append(1.0 if r == col else 1.0 / np.sqrt(2.0))
    return ConeLayout(
        n_nonneg,
        max(block_sizes),
        tuple(int(d) for d in block_sizes),
        *(np.array(a, dtype=np.int64) for a in (blocks, ii, jj)),
        np.array(weight),
    )


@dataclass(frozen=True)
class Iterate:
    """An interior point of one solve to start the next from: x, and s and z in the rows
    of the cone program (svec, as b)."""

    x: np.ndarray
    s: np.ndarray
    z: np.ndarray


@dataclass(frozen=True)
class StructuredSolution:
    """x (Clarabel's variable order), the iterations and why they stopped; converged
    False means the caller must not use x. iterate: the point kept for a next solve (see
    WARM_ITERATION; None when the iteration stopped before it)."""

    converged: bool
    x: np.ndarray
    iterations: int
    reason: str
    iterate: Iterate | None = None


REASONS = (
    "solved",
    "iteration cap",
    "lost positive definiteness",
    "singular Newton system",
    "data not finite",
    "almost solved",
)
"""Why the iteration stopped, by the kernel's code. "almost solved": it stopped (any of codes
1-3) after an iterate within ALMOST times every tolerance, which is returned: Clarabel's
AlmostSolved, cvxpy's optimal_inaccurate. Near the optimum the scaling's conditioning is
what ends the iteration, a few times in a hundred on the shipped scenarios."""
ALMOST = 10.0


def solve_cone_program(
    layout: ConeLayout,
    q: np.ndarray,
    a_values: np.ndarray,
    a_rows: np.ndarray,
    a_ptr: np.ndarray,
    b: np.ndarray,
    warm_start: Iterate | None = None,
) -> StructuredSolution:
    """min q^T x s.t. A x + s = b, s in the layout's cone; A in compressed columns.
    warm_start: a previous solve's iterate to start from (any interior point will do, as
    the method starts infeasible anyway; one of other shapes is ignored), else CVXOPT's."""
    x = np.zeros(q.shape[0])
    if not (np.all(np.isfinite(a_values)) and np.all(np.isfinite(b))):
        return StructuredSolution(False, x, 0, REASONS[4])
    w = warm_start
    use = w is not None and w.x.shape == q.shape and w.s.shape == w.z.shape == b.shape
    total = 0
    for warm in (True, False) if use else (False,):
        start = (w.x, w.s, w.z) if warm and w is not None else (x, b, b)
        kept_x, kept_s, kept_z = np.zeros(q.shape[0]), np.zeros(b.shape[0]), np.zeros(b.shape[0])
        kept = np.zeros(1, np.int64)
        cap = WARM_MAX_ITERATIONS if warm else MAX_ITERATIONS
        code, iterations = _ipm(
            q, a_values, a_rows, a_ptr, b, layout.n_nonneg, layout.blocks, layout.i, layout.j, layout.weight,
            np.array(layout.block_sizes, dtype=np.int64), layout.size, x, cap, warm, *start, kept_x, kept_s, kept_z,
            kept,
        )  # fmt: skip
        total += int(iterations)
        if code in (0, 5):
            break
    iterate = Iterate(kept_x, kept_s, kept_z) if kept[0] else None
    return StructuredSolution(code in (0, 5), x, total, REASONS[code], iterate)


def warm() -> StructuredSolution:
    """Compile the kernel (numba's first compile takes about a minute) or load it from
    numba's cache (`sim/__pycache__` beside this file, or NUMBA_CACHE_DIR when set), by
    solving min x s.t. x >= 1 in both kinds of cone."""
    layout = cone_layout(1, (1,))
    return solve_cone_program(
        layout, np.ones(1), np.array([-1.0, -1.0]), np.array([0, 1]), np.array([0, 2]), np.array([-1.0, -1.0])
    )


@njit(cache=True, nogil=True)
def _ipm(
    q, a_val, a_row, a_ptr, b, p, row_block, row_i, row_j, row_w, sizes, d, x, max_iterations, warm, warm_x, warm_s,
    warm_z, kept_x, kept_s, kept_z, kept
):  # fmt: skip
    """The iteration, in place on x; returns (reason code, iterations). Rows >= p of A and b
    are svec entries; row r's (row_block, row_i, row_j, row_w) place it in a stack of
    d x d matrices, block k in its top-left sizes[k] x sizes[k] corner (the rest unused).
    At most max_iterations. warm: start from (warm_x, warm_s, warm_z) instead of CVXOPT's
    point. The iterate for a next solve goes to kept_x, kept_s, kept_z, with kept[0] = 1."""
    n, rows, nb = q.shape[0], b.shape[0], sizes.shape[0]
    a = np.zeros((rows, n))
    for j in range(n):
        for e in range(a_ptr[j], a_ptr[j + 1]):
            a[a_row[e], j] = a_val[e]
    # A's nonzero entries by columns: the products with A and A^T at each iteration.
    nz_ptr = np.zeros(n + 1, np.int64)
    for j in range(n):
        nz_ptr[j + 1] = nz_ptr[j]
        for e in range(a_ptr[j], a_ptr[j + 1]):
            if a_val[e] != 0.0:
                nz_ptr[j + 1] += 1
    nz_row, nz_val = np.empty(nz_ptr[n], np.int64), np.empty(nz_ptr[n])
    for j in range(n):
        at = nz_ptr[j]
        for e in range(a_ptr[j], a_ptr[j + 1]):
            if a_val[e] != 0.0:
                nz_row[at], nz_val[at] = a_row[e], a_val[e]
                at += 1
    h_m = _mat(b, p, row_block, row_i, row_j, row_w, nb, d)
    h_nn = b[:p].copy()
    m_deg = p + np.sum(sizes)
    # A's nonzero entries in the PSD blocks, block by block: (column, k, l, v) with
    # mat(A_j) = sum v (E_kl + E_lk) (a diagonal entry's v halved). About half of the
    # pattern's entries are zero in every instance (the vertices' constant entries).
    e_count = np.zeros(nb + 1, np.int64)
    for e in range(a_val.shape[0]):
        if a_row[e] >= p and a_val[e] != 0.0:
            e_count[row_block[a_row[e] - p] + 1] += 1
    e_start = np.cumsum(e_count)
    fill = e_start[:-1].copy()
    total = e_start[-1]
    e_col, e_k, e_l = np.empty(total, np.int64), np.empty(total, np.int64), np.empty(total, np.int64)
    e_v = np.empty(total)
    for j in range(n):
        for e in range(a_ptr[j], a_ptr[j + 1]):
            r = a_row[e]
            if r < p or a_val[e] == 0.0:
                continue
            blk = row_block[r - p]
            at = fill[blk]
            fill[blk] += 1
            e_col[at], e_k[at], e_l[at] = j, row_i[r - p], row_j[r - p]
            e_v[at] = a_val[e] * row_w[r - p] * (0.5 if row_i[r - p] == row_j[r - p] else 1.0)

    if warm:
        x[:] = warm_x
        s_nn, s_m = warm_s[:p].copy(), _mat(warm_s, p, row_block, row_i, row_j, row_w, nb, d)
        z_nn, z_m = warm_z[:p].copy(), _mat(warm_z, p, row_block, row_i, row_j, row_w, nb, d)
    else:
        # Start (CVXOPT's): x least squares in A x ~ b, s = b - A x; z least norm with
        # A^T z = -q; each moved into the cone's interior by a multiple of the identity.
        # Not through BLAS: OpenBLAS splits products of this size between its threads, and
        # their sums' rounding then depends on how many it has (a run's log did, by 7e-6 m
        # on Example 1's states after 8 s, between one BLAS thread and two).
        ok, chol = _cholesky(_gram(a))
        if not ok:
            return 3, 0
        x[:] = _cho_solve(chol, _at_times(nz_ptr, nz_row, nz_val, b))
        ax = _a_times(nz_ptr, nz_row, nz_val, x, rows)
        s_nn, s_m = h_nn - ax[:p], h_m - _mat(ax, p, row_block, row_i, row_j, row_w, nb, d)
        ay = _a_times(nz_ptr, nz_row, nz_val, _cho_solve(chol, -q), rows)
        z_nn, z_m = ay[:p].copy(), _mat(ay, p, row_block, row_i, row_j, row_w, nb, d)
        _into_interior(s_nn, s_m, sizes)
        _into_interior(z_nn, z_m, sizes)

    h_norm = max(1.0, np.sqrt(np.sum(b * b)))
    q_norm = max(1.0, np.sqrt(np.sum(q * q)))
    r_inv = np.zeros((nb, d, d))
    r_scaled = np.zeros((nb, d, d))
    lam = np.ones((nb, d))
    x_almost = np.full(n, np.nan)
    for it in range(max_iterations):
        r_x = q + _at_times(nz_ptr, nz_row, nz_val, _vec(z_nn, z_m, p, row_block, row_i, row_j, rows))
        ax = _a_times(nz_ptr, nz_row, nz_val, x, rows)
        r_nn = ax[:p] + s_nn - h_nn
        r_m = _mat(ax, p, row_block, row_i, row_j, row_w, nb, d) + s_m - h_m
        gap = np.sum(s_nn * z_nn) + np.sum(s_m * z_m)
        p_res = np.sqrt(np.sum(r_nn * r_nn) + np.sum(r_m * r_m)) / h_norm
        d_res = np.sqrt(np.sum(r_x * r_x)) / q_norm
        pcost = np.sum(q * x)
        if p_res < TOL_FEAS and d_res < TOL_FEAS and (gap < TOL_GAP or gap < TOL_GAP * abs(pcost)):
            return 0, it
        tol_p, tol_g = ALMOST * TOL_FEAS, ALMOST * TOL_GAP
        if p_res < tol_p and d_res < tol_p and (gap < tol_g or gap < tol_g * abs(pcost)):
            x_almost[:] = x
        mu = gap / m_deg
        if kept[0] == 0 and it >= WARM_ITERATION and gap < WARM_GAP:
            kept[0] = 1
            kept_x[:] = x
            kept_s[:] = _vec(s_nn, s_m, p, row_block, row_i, row_j, rows)
            kept_z[:] = _vec(z_nn, z_m, p, row_block, row_i, row_j, rows)
        # Nesterov-Todd scaling: W z = W^-T s = lambda, R^T Z R = R^-1 S R^-T = Lambda.
        for blk in range(nb):
            db = sizes[blk]
            ok_s, ls = _cholesky(s_m[blk, :db, :db])
            ok_z, lz = _cholesky(z_m[blk, :db, :db])
            if not (ok_s and ok_z):
                return _stopped(2, it, x, x_almost)
            # V and Lambda^2 from the eigenvalues of G^T G = Ls^T Z Ls, G = Lz^T Ls, and
            # R^-1 = Lambda^-1 R^T Z (as R^T Z R = Lambda), instead of G's SVD (CVXOPT's
            # way): it squares G's conditioning, but the iterates keep near the central
            # path, where Lambda's entries are of one size. LAPACK's SVD through numba took
            # a quarter of an iteration; measured on 540 instances of five scenarios, the
            # objectives agree with the SVD's to 5e-7 (6e-9 of their size), no instance
            # more failed, and an iteration takes 0.71 of the time.
            g = lz.T @ ls
            ok_eig, w2, v = _eigh(g.T @ g)
            if not ok_eig:
                return _stopped(2, it, x, x_almost)
            sv = np.sqrt(w2)
            isq = 1.0 / np.sqrt(sv)
            lam[blk, :db] = sv
            rm = ls @ v * isq[None, :]
            r_inv[blk, :db, :db] = (1.0 / sv)[:, None] * (rm.T @ np.ascontiguousarray(z_m[blk, :db, :db]))
        w_nn = np.sqrt(s_nn / z_nn)
        lam_nn = np.sqrt(s_nn * z_nn)
        # Schur complement H = G^T (W^T W)^-1 G, H_ij = sum over blocks of tr(A_i Q A_j Q),
        # Q = R^-T R^-1, from the entries of A alone: with A_i = sum v (E_kl + E_lk),
        # tr((E_ab + E_ba) Q (E_cd + E_dc) Q) = 2 (Q_bc Q_ad + Q_bd Q_ac).
        a_nn = a[:p]
        h_mat = (a_nn.T / (w_nn * w_nn)) @ a_nn
        # The blocks' part is h_half + h_half^T: each pair of entries written once, below the
        # diagonal (a block's entries are in column order), a pair of one entry with itself
        # halved. Writing each pair to both triangles cost a twentieth of the solve.
        h_half = np.zeros((n, n))
        for blk in range(nb):
            db = sizes[blk]
            ri = np.ascontiguousarray(r_inv[blk, :db, :db])
            qm = ri.T @ ri
            # The scaled primal residual R^-1 r_z R^-T, which both Newton systems use.
            r_scaled[blk, :db, :db] = ri @ np.ascontiguousarray(r_m[blk, :db, :db]) @ ri.T
            for e in range(e_start[blk], e_start[blk + 1]):
                ce, ke, le, ve = e_col[e], e_k[e], e_l[e], 2.0 * e_v[e]
                h_half[ce, ce] += 0.5 * ve * e_v[e] * (qm[le, ke] * qm[ke, le] + qm[le, le] * qm[ke, ke])
                for f in range(e + 1, e_start[blk + 1]):
                    kf, lf = e_k[f], e_l[f]
                    h_half[e_col[f], ce] += ve * e_v[f] * (qm[le, kf] * qm[ke, lf] + qm[le, lf] * qm[ke, kf])
        h_mat += h_half + h_half.T
        ok, h_chol = _cholesky(h_mat)
        if not ok:
            return _stopped(3, it, x, x_almost)
        args = (
            nz_ptr, nz_row, nz_val, a_nn, h_chol, r_x, r_nn, r_m, r_scaled, w_nn, lam_nn, lam, r_inv, p, row_block,
            row_i, row_j, row_w, sizes, d,
        )  # fmt: skip
        rc_nn = -lam_nn * lam_nn
        rc_m = np.zeros((nb, d, d))
        for blk in range(nb):
            for k in range(sizes[blk]):
                rc_m[blk, k, k] = -(lam[blk, k] ** 2)
        dx, ds_nn, ds_m, dz_nn, dz_m, dst_nn, dst_m, dzt_nn, dzt_m = _newton(rc_nn, rc_m, False, *args)
        alpha = min(
            _max_step(lam_nn, lam, dst_nn, dst_m, sizes, 1.0), _max_step(lam_nn, lam, dzt_nn, dzt_m, sizes, 1.0)
        )
        sigma = (1.0 - alpha) ** 3
        # Mehrotra's corrector: the affine step's second-order term, and sigma mu e.
        for blk in range(nb):
            cross = dst_m[blk] @ dzt_m[blk]
            rc_m[blk] -= 0.5 * (cross + cross.T)
            for k in range(sizes[blk]):
                rc_m[blk, k, k] += sigma * mu
        rc_nn = rc_nn - dst_nn * dzt_nn + sigma * mu
        dx, ds_nn, ds_m, dz_nn, dz_m, dst_nn, dst_m, dzt_nn, dzt_m = _newton(rc_nn, rc_m, True, *args)
        alpha = min(
            1.0,
            STEP_FRACTION * _max_step(lam_nn, lam, dst_nn, dst_m, sizes, np.inf),
            STEP_FRACTION * _max_step(lam_nn, lam, dzt_nn, dzt_m, sizes, np.inf),
        )
        x += alpha * dx
        s_nn, z_nn = s_nn + alpha * ds_nn, z_nn + alpha * dz_nn
        s_m, z_m = s_m + alpha * ds_m, z_m + alpha * dz_m
        for blk in range(nb):
            s_m[blk] = 0.5 * (s_m[blk] + s_m[blk].T)
            z_m[blk] = 0.5 * (z_m[blk] + z_m[blk].T)
    return _stopped(1, max_iterations, x, x_almost)


@njit(cache=True, nogil=True)
def _stopped(code, it, x, x_almost):
    """code, or 5 (almost solved) with the last iterate near enough kept in x."""
    if np.isnan(x_almost[0]):
        return code, it
    x[:] = x_almost
    return 5, it


@njit(cache=True, nogil=True)
def _newton(
    rc_nn, rc_m, want_dz, nz_ptr, nz_row, nz_val, a_nn, h_chol, r_x, r_nn, r_m, r_scaled, w_nn, lam_nn, lam, r_inv, p,
    row_block, row_i, row_j, row_w, sizes, d
):  # fmt: skip
    """The direction of lambda o (W dz + W^-T ds) = rc, G dx + ds = -r_z, G^T dz = -r_x,
    through the Schur complement; with W dz and W^-T ds, which the step length needs, and
    dz itself only when want_dz (the predictor needs only the step length). In the blocks,
    W^-T ds = R^-1 ds R^-T and W dz = R^T dz R, R^-1 = Lambda^-1 R^T Z; as R^T Z R = Lambda,
    R^-1 R = I, and both follow from R^-1 (G dx) R^-T and the scaled residual r_scaled =
    R^-1 r_z R^-T with no product by R: 6 small products a block instead of 12. Each block's
    products in its own size (the stack's padding would be a 12x12 product for a 3x3 block)."""
    rows, nb = p + row_block.shape[0], sizes.shape[0]
    t_nn = rc_nn / lam_nn  # lambda \ rc
    inner = np.zeros((nb, d, d))  # R^-1 r_z R^-T + Lambda \ rc
    winv = np.zeros((nb, d, d))  # (W^T W)^-1 r_z + W^-1 (lambda \ rc)
    for blk in range(nb):
        db = sizes[blk]
        ri = np.ascontiguousarray(r_inv[blk, :db, :db])
        t_b = np.empty((db, db))
        for k in range(db):
            for c in range(db):
                t_b[k, c] = r_scaled[blk, k, c] + 2.0 * rc_m[blk, k, c] / (lam[blk, k] + lam[blk, c])
        inner[blk, :db, :db] = t_b
        winv[blk, :db, :db] = ri.T @ t_b @ ri
    rhs = -r_x - a_nn.T @ (r_nn / (w_nn * w_nn) + t_nn / w_nn)
    rhs -= _at_times(nz_ptr, nz_row, nz_val, _vec(np.zeros(p), winv, p, row_block, row_i, row_j, rows))
    dx = _cho_solve(h_chol, rhs)
    adx = _a_times(nz_ptr, nz_row, nz_val, dx, rows)
    gdx_m = _mat(adx, p, row_block, row_i, row_j, row_w, nb, d)
    dz_nn = (adx[:p] + r_nn) / (w_nn * w_nn) + t_nn / w_nn
    # ds from the primal equation itself, not as W^T (t - W dz): the primal residual then
    # falls exactly as (1 - alpha) however ill-conditioned W has become.
    ds_nn = -r_nn - adx[:p]
    ds_m = -r_m - gdx_m
    dz_m = np.zeros((nb, d, d))
    dzt_m = np.zeros((nb, d, d))
    dst_m = np.zeros((nb, d, d))
    for blk in range(nb):
        db = sizes[blk]
        ri = np.ascontiguousarray(r_inv[blk, :db, :db])
        g_scaled = ri @ np.ascontiguousarray(gdx_m[blk, :db, :db]) @ ri.T
        dzt_b = g_scaled + inner[blk, :db, :db]
        dzt_m[blk, :db, :db] = dzt_b
        dst_m[blk, :db, :db] = -r_scaled[blk, :db, :db] - g_scaled
        if want_dz:
            dz_m[blk, :db, :db] = ri.T @ dzt_b @ ri
    return dx, ds_nn, ds_m, dz_nn, dz_m, ds_nn / w_nn, dst_m, w_nn * dz_nn, dzt_m


@njit(cache=True, nogil=True)
def _a_times(nz_ptr, nz_row, nz_val, x, rows):
    """A x, A by its nonzero entries in columns."""
    out = np.zeros(rows)
    for j in range(x.shape[0]):
        xj = x[j]
        for e in range(nz_ptr[j], nz_ptr[j + 1]):
            out[nz_row[e]] += nz_val[e] * xj
    return out


@njit(cache=True, nogil=True)
def _gram(a):
    """A^T A, summed over A's rows in order, each row's nonzero entries only."""
    rows, n = a.shape
    g = np.zeros((n, n))
    cols = np.empty(n, np.int64)
    for r in range(rows):
        m = 0
        for j in range(n):
            if a[r, j] != 0.0:
                cols[m] = j
                m += 1
        for u in range(m):
            v = a[r, cols[u]]
            for w in range(m):
                g[cols[u], cols[w]] += v * a[r, cols[w]]
    return g


@njit(cache=True, nogil=True)
def _at_times(nz_ptr, nz_row, nz_val, y):
    """A^T y, A by its nonzero entries in columns."""
    n = nz_ptr.shape[0] - 1
    out = np.empty(n)
    for j in range(n):
        acc = 0.0
        for e in range(nz_ptr[j], nz_ptr[j + 1]):
            acc += nz_val[e] * y[nz_row[e]]
        out[j] = acc
    return out


@njit(cache=True, nogil=True)
def _max_step(lam_nn, lam, d_nn, d_m, sizes, cap):
    """The largest alpha <= cap with lambda + alpha d in the cone (scaled space, Lambda
    diagonal): by the least eigenvalue of Lambda^-1/2 d Lambda^-1/2, sought only below the
    least found so far (`_below`)."""
    least = -1.0 / cap
    for k in range(lam_nn.shape[0]):
        least = min(least, d_nn[k] / lam_nn[k])
    d = d_m.shape[1]
    scaled = np.empty((d, d))
    for blk in range(sizes.shape[0]):
        db = sizes[blk]
        # Gershgorin's discs first: a block whose discs all lie right of the least found so
        # far cannot lower it, and is not reduced (0.97 of a solve's time on Example 1).
        disc_least = np.inf
        for i in range(db):
            isq_i = 1.0 / np.sqrt(lam[blk, i])
            radius = 0.0
            for j in range(db):
                scaled[i, j] = 0.5 * (d_m[blk, i, j] + d_m[blk, j, i]) * isq_i / np.sqrt(lam[blk, j])
                if j != i:
                    radius += abs(scaled[i, j])
            disc_least = min(disc_least, scaled[i, i] - radius)
        if disc_least < least:
            least = _below(scaled, db, least)
    return cap if least >= -1.0 / cap else -1.0 / least


@njit(cache=True, nogil=True)
def _below(m, n, bound):
    """min(bound, the least eigenvalue of m's symmetric top-left n x n corner), m overwritten:
    `_tridiagonal`, then bisection on its Sturm sequence (Golub and Van Loan, 8.4.1). LAPACK's
    eigvalsh through numba took 2-8 us a block for these sizes, most of it the call's own
    work; this is a fraction of that, and bisects only when an eigenvalue lies below the bound."""
    diag, off = np.empty(n), np.empty(n)
    _tridiagonal(m, n, diag, off, False)
    if _count_below(diag, off, n, bound) == 0:
        return bound
    lo = np.inf
    for i in range(n):
        radius = abs(off[i]) + (abs(off[i - 1]) if i > 0 else 0.0)
        lo = min(lo, diag[i] - radius)
    hi = bound
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if not (lo < mid < hi) or hi - lo <= 1e-13 * (abs(lo) + abs(hi)):
            break
        if _count_below(diag, off, n, mid) > 0:
            hi = mid
        else:
            lo = mid
    return lo


@njit(cache=True, nogil=True)
def _eigh(m):
    """(converged, eigenvalues in no order, eigenvectors in columns) of the symmetric m:
    `_tridiagonal` with the transformations kept, then QL with implicit shifts (Wilkinson
    and Reinsch's tql2, as in Press et al., Numerical Recipes, 11.3). LAPACK's eigh through
    numba took 1.1-10.5 us for these blocks (3 to 12 rows), most of it the call's own copying
    and workspace; this, 0.5-5.7, backward stable as LAPACK's (residual and orthogonality
    within 4e-15 of the matrix's norm on spectra over 7 orders). False when an eigenvalue
    takes more than 60 QL steps."""
    n = m.shape[0]
    a = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            a[i, j] = m[i, j]
    d, e = np.zeros(n), np.zeros(n)
    _tridiagonal(a, n, d, e, True)
    # QL steps with Wilkinson's shift on the block from lo to the first negligible
    # off-diagonal entry, each a sweep of Givens rotations applied to the vectors too.
    eps = 2.220446049250313e-16
    for lo in range(n):
        it = 0
        while True:
            top = n - 1
            for k in range(lo, n - 1):
                dd = abs(d[k]) + abs(d[k + 1])
                if abs(e[k]) <= eps * dd:
                    top = k
                    break
            if top == lo:
                break
            it += 1
            if it > 60:
                return False, d, a
            g = (d[lo + 1] - d[lo]) / (2.0 * e[lo])
            r = np.hypot(g, 1.0)
            g = d[top] - d[lo] + e[lo] / (g + (r if g >= 0.0 else -r))
            s, c, p = 1.0, 1.0, 0.0
            early = False
            for i in range(top - 1, lo - 1, -1):
                f = s * e[i]
                b = c * e[i]
                r = np.hypot(f, g)
                e[i + 1] = r
                if r == 0.0:
                    d[i + 1] -= p
                    e[top] = 0.0
                    early = True
                    break
                s = f / r
                c = g / r
                g = d[i + 1] - p
                r = (d[i] - g) * s + 2.0 * c * b
                p = s * r
                d[i + 1] = g + p
                g = c * r - b
                for k in range(n):
                    f = a[k, i + 1]
                    a[k, i + 1] = s * a[k, i] + c * f
                    a[k, i] = c * a[k, i] - s * f
            if early:
                continue
            d[lo] -= p
            e[lo] = g
            e[top] = 0.0
    return True, d, a


@njit(cache=True, nogil=True)
def _tridiagonal(a, n, d, e, vectors):
    """Householder's reduction of the symmetric top-left n x n corner of a to a tridiagonal
    matrix, in place (Wilkinson and Reinsch's tred2, as in Press et al., Numerical Recipes,
    11.2): its diagonal in d, e[i] its entry (i, i + 1) (e[n - 1] = 0); with vectors, a's
    corner then holds the orthogonal matrix that reduces it (a = Q T Q^T), else the
    reflectors. d and e are the same either way."""
    # From the last row up: row i's part left of the diagonal reflected onto its last entry
    # (e[i]), the reflector kept in row i, h its scale.
    for i in range(n - 1, 0, -1):
        lo = i - 1
        h = 0.0
        scale = 0.0
        if lo > 0:
            for k in range(lo + 1):
                scale += abs(a[i, k])
            if scale == 0.0:
                e[i] = a[i, lo]
            else:
                for k in range(lo + 1):
                    a[i, k] /= scale
                    h += a[i, k] * a[i, k]
                f = a[i, lo]
                g = -np.sqrt(h) if f >= 0.0 else np.sqrt(h)
                e[i] = scale * g
                h -= f * g
                a[i, lo] = f - g
                f = 0.0
                for j in range(lo + 1):
                    a[j, i] = a[i, j] / h
                    g = 0.0
                    for k in range(j + 1):
                        g += a[j, k] * a[i, k]
                    for k in range(j + 1, lo + 1):
                        g += a[k, j] * a[i, k]
                    e[j] = g / h
                    f += e[j] * a[i, j]
                hh = f / (h + h)
                for j in range(lo + 1):
                    f = a[i, j]
                    g = e[j] - hh * f
                    e[j] = g
                    for k in range(j + 1):
                        a[j, k] -= f * e[k] + g * a[i, k]
        else:
            e[i] = a[i, lo]
        d[i] = h
    d[0] = 0.0
    e[0] = 0.0
    # The reflectors' product, accumulated in a (row i's diagonal entry is read before any
    # later row's product touches it, so d is the same without it).
    for i in range(n):
        if vectors:
            if d[i] != 0.0:
                for j in range(i):
                    g = 0.0
                    for k in range(i):
                        g += a[i, k] * a[k, j]
                    for k in range(i):
                        a[k, j] -= g * a[k, i]
        d[i] = a[i, i]
        if vectors:
            a[i, i] = 1.0
            for j in range(i):
                a[j, i] = 0.0
                a[i, j] = 0.0
    for i in range(1, n):
        e[i - 1] = e[i]
    if n > 0:
        e[n - 1] = 0.0


@njit(cache=True, nogil=True)
def _count_below(diag, off, n, x):
    """How many eigenvalues of the tridiagonal matrix (diag, off) are below x (Sturm)."""
    count = 0
    q = 1.0
    for i in range(n):
        q = diag[i] - x - (off[i - 1] * off[i - 1] / q if i > 0 else 0.0)
        if q == 0.0:
            q = -1e-300
        if q < 0.0:
            count += 1
    return count


@njit(cache=True, nogil=True)
def _mat(v, p, row_block, row_i, row_j, row_w, nb, d):
    """The padded symmetric matrices of an svec vector's rows >= p (pad zero)."""
    out = np.zeros((nb, d, d))
    for r in range(p, v.shape[0]):
        blk, i, j = row_block[r - p], row_i[r - p], row_j[r - p]
        val = v[r] * row_w[r - p]
        out[blk, i, j] = val
        out[blk, j, i] = val
    return out


@njit(cache=True, nogil=True)
def _vec(v_nn, v_m, p, row_block, row_i, row_j, rows):
    """The svec vector of (orthant part, padded matrices): off-diagonal entries times sqrt 2."""
    out = np.empty(rows)
    out[:p] = v_nn
    for r in range(p, rows):
        blk, i, j = row_block[r - p], row_i[r - p], row_j[r - p]
        out[r] = v_m[blk, i, j] * (1.0 if i == j else np.sqrt(2.0))
    return out


@njit(cache=True, nogil=True)
def _into_interior(v_nn, v_m, sizes):
    least = np.inf
    for k in range(v_nn.shape[0]):
        least = min(least, v_nn[k])
    for blk in range(sizes.shape[0]):
        least = min(least, np.linalg.eigvalsh(np.ascontiguousarray(v_m[blk, : sizes[blk], : sizes[blk]]))[0])
    shift = 0.0 if least > 0.0 else 1.0 - least
    v_nn += shift
    for blk in range(sizes.shape[0]):
        for k in range(sizes[blk]):
            v_m[blk, k, k] += shift


@njit(cache=True, nogil=True)
def _cholesky(m):
    """Lower Cholesky factor of m, and False instead of an exception when m is not
    positive definite (numba cannot catch LAPACK's). Scalar loops: with a slice sum per
    entry, the 44x44 factor took 43 us an iteration, more than the Schur complement's build."""
    n = m.shape[0]
    chol = np.zeros((n, n))
    for j in range(n):
        acc = m[j, j]
        for k in range(j):
            acc -= chol[j, k] * chol[j, k]
        if not acc > 0.0:
            return False, chol
        diag = np.sqrt(acc)
        chol[j, j] = diag
        for i in range(j + 1, n):
            acc = m[i, j]
            for k in range(j):
                acc -= chol[i, k] * chol[j, k]
            chol[i, j] = acc / diag
    return True, chol


@njit(cache=True, nogil=True)
def _cho_solve(chol, rhs):
    n = rhs.shape[0]
    y = np.empty(n)
    for i in range(n):
        acc = rhs[i]
        for k in range(i):
            acc -= chol[i, k] * y[k]
        y[i] = acc / chol[i, i]
    x = np.empty(n)
    for i in range(n - 1, -1, -1):
        acc = y[i]
        for k in range(i + 1, n):
            acc -= chol[k, i] * x[k]
        x[i] = acc / chol[i, i]
    return x
