"""An independent check of Lemma 1's LMIs (27a)-(27e), by eigenvalues with numpy only.

Written from docs/method.md section 5 in the paper's original 17x17 form of (27d), not the smaller
equivalent the solver uses, so it checks that reformulation too.
"""

from __future__ import annotations

import numpy as np


def lmi_min_eigs(*, Z, Y, alpha1, alpha2, u, Ae, vertices, Hbar, lo, hi, B1, B2, Q, q3, gamma, r):
    """Smallest eigenvalue of each LMI (27a)-(27d) and the worst bound slack (27e), in the
    problem rescaled to unit error: (27) is homogeneous, so with s = max(|A e|, Hbar^1/2,
    1e-6) the solution (u, alpha, Z, Y) / (s, s^2, s^2, s^2) solves the problem of e / s.
    There the matrices are of order one, so the eigenvalues are absolute: a relative check
    is blind when the error (and so every entry) is tiny. Valid: all >= -sdp.LMI_TOLERANCE,
    and (27c), which is strict, > 0."""
    s = max(float(np.linalg.norm(Ae)), float(np.sqrt(max(Hbar, 0.0))), 1e-6)
    Z, Y, alpha1, alpha2, Hbar = Z / s**2, Y / s**2, alpha1 / s**2, alpha2 / s**2, Hbar / s**2
    u, Ae, lo, hi = u / s, Ae / s, np.maximum(lo / s, -1e4), np.minimum(hi / s, 1e4)
    n, m = B2.shape
    w = B1.shape[1]
    zw = Z - alpha2 / (gamma**2 * r) * B1 @ B1.T
    x = Ae + B2 @ u
    mats = {
        "27a": np.block(
            [[np.array([[alpha1 - Hbar]]), np.sqrt(q3) * u[None, :]], [np.sqrt(q3) * u[:, None], np.eye(m)]]
        ),
        "27b": np.block([[np.ones((1, 1)), x[None, :]], [x[:, None], zw]]),
        "27c": np.block([[r * alpha2 * np.eye(w), alpha2 / gamma * B1.T], [alpha2 / gamma * B1, Z]]),
    }
    for k, a_n in enumerate(vertices):
        azby = a_n @ Z + B2 @ Y
        sq = np.sqrt(Q)
        mats[f"27d[{k}]"] = np.block(
            [
                [Z, azby.T, sq * Z, np.sqrt(q3) * Y.T],
                [azby, zw, np.zeros((n, n)), np.zeros((n, m))],
                [sq * Z, np.zeros((n, n)), alpha2 * np.eye(n), np.zeros((n, m))],
                [np.sqrt(q3) * Y, np.zeros((m, n)), np.zeros((m, n)), alpha2 * np.eye(m)],
            ]
        )
    out = {}
    for name, mat in mats.items():
        assert np.allclose(mat, mat.T)
        out[name] = np.linalg.eigvalsh(mat).min()
    out["27e"] = min(np.min(u - lo), np.min(hi - u))
    return out
