"""Discrete LPV tracking-error model and its polytope, docs/method.md section 2, (4)-(6).

    e(k+1) = A(theta) e(k) + B2 u_e(k) + B1 w(k),   theta = [v_d, phi_d, e3]

Only four entries of A vary with theta: a13 = -T v_d sin(phi_d), a23 = T v_d cos(phi_d),
a14 = T cos(phi_d + e3), a24 = T sin(phi_d + e3).

[reading] B1 is taken 5x2, one disturbance channel per uncertain parameter:
B1 = [[0,0],[0,0],[0,0],[T dbeta1,max, 0],[0, T dbeta2,max]] with
w_j = dbeta_j u_j / dbeta_j,max, so |w_j| <= |u_j|. With true betas, the error of the
nonlinear model's Euler step is then A e + B2 u_e + B1 w exactly in its last three rows
and up to terms of second order in e3 in the position rows (tests/test_model.py). That is
the Euler step, not the plant: integrated over the period with the torque held, the robot
also turns by (T^2/2) beta2 u2 within it (covered by `sim.controller.TeamController.decide`).

[reading] The polytope Omega_i(k) of (6) must contain every A the look-ahead can take:
the reference's (v_d, phi_d) at the coming samples and e3 in an interval that contains
the measured e3 and zero, widened by a margin. Rather than the 16-vertex box of the four
entries, `polytope_vertices` encloses the two arcs they lie on by triangles, which is
tighter and gives 3 vertices on a straight reference at constant speed, at most 12 on
any reference (docs/method.md 2: each vertex costs solver time). theta_i(k) only matters at the
samples, so the reference's part of the look-ahead is a finite set of values.
"""

from __future__ import annotations

import itertools

import numpy as np


def a_matrix(period: float, v_d: float, phi_d: float, e3: float) -> np.ndarray:
    """A_i(theta) of (4)-(5), shape (5, 5)."""
    a = np.eye(5)
    a[0, 2] = -period * v_d * np.sin(phi_d)
    a[1, 2] = period * v_d * np.cos(phi_d)
    a[0, 3] = period * np.cos(phi_d + e3)
    a[1, 3] = period * np.sin(phi_d + e3)
    a[2, 4] = period
    return a


CONTROLLER_MODELS = ("euler", "hold")
"""The error model the SDP uses (`[controller] model`): "euler", the paper's (4); "hold",
(4) with the heading row of the torque held over the period, e3(k+1) = e3 + T e5 +
(T^2/2) beta2 u2 (`b2_matrix`)."""


def b2_matrix(period: float, beta_nominal: np.ndarray, model: str = "euler") -> np.ndarray:
    """B2 of (4) with the nominal betas, shape (5, 2).

    **[reading]** With model "hold" the heading row also gets the turn the held torque
    makes within the period, (T^2/2) beta2: the paper's Euler step leaves it out, and
    against the continuous plant that makes u2 alternate sign at almost every sample
    (README, "u2 alternates sign"). Not the paper's (4): an option, off by default."""
    b = np.zeros((5, 2))
    b[3, 0], b[4, 1] = period * beta_nominal[0], period * beta_nominal[1]
    if model == "hold":
        b[2, 1] = 0.5 * period**2 * beta_nominal[1]
    return b


def b1_matrix(period: float, dbeta_max: np.ndarray, model: str = "euler") -> np.ndarray:
    """B1 of (4), 5x2 (see the module's [reading]), shape (5, 2): the uncertain part of B2."""
    return b2_matrix(period, dbeta_max, model)


def _arc_polygon(angle_lo: float, angle_hi: float) -> np.ndarray:
    """A small polygon enclosing the unit-circle arc over [angle_lo, angle_hi], shape (P, 2).

    A point for a zero-width arc; for a half-width h <= pi/4 the triangle of the two end
    points and the tangents' intersection (at radius 1/cos h), which is tighter than a box
    and has one vertex fewer; otherwise the axis-aligned box of the arc.
    """
    h = 0.5 * (angle_hi - angle_lo)
    mid = 0.5 * (angle_hi + angle_lo)
    if h <= 1e-12:
        return np.array([[np.cos(mid), np.sin(mid)]])
    if h <= np.pi / 4:
        angles = np.array([angle_lo, angle_hi])
        ends = np.stack([np.cos(angles), np.sin(angles)], axis=1)
        apex = np.array([np.cos(mid), np.sin(mid)]) / np.cos(h)
        return np.vstack([ends, apex])
    quarter = np.pi / 2
    a = np.concatenate(
        [[angle_lo, angle_hi], quarter * np.arange(np.ceil(angle_lo / quarter), np.floor(angle_hi / quarter) + 1)]
    )
    c, s = np.cos(a), np.sin(a)
    return np.array([[c.min(), s.min()], [c.min(), s.max()], [c.max(), s.min()], [c.max(), s.max()]])


def _points_polygon(points: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Few vertices whose hull contains a finite set of points (P, 2): the point itself,
    the segment, or the bounding rectangle along the points' principal axis."""
    centre = points.mean(axis=0)
    rel = points - centre
    if np.max(np.abs(rel), initial=0.0) <= tol:
        return centre[None]
    _, _, vt = np.linalg.svd(rel, full_matrices=True)
    axis, normal = vt[0], vt[1]
    s, n = rel @ axis, rel @ normal
    if np.ptp(n) <= tol:
        return centre + np.outer([s.min(), s.max()], axis) + n.mean() * normal
    corners = [(a, b) for a in (s.min(), s.max()) for b in (n.min(), n.max())]
    return np.array([centre + a * axis + b * normal for a, b in corners])


def polytope_vertices(
    period: float,
    v_d: np.ndarray,
    phi_d: np.ndarray,
    e3_range: tuple[float, float],
) -> np.ndarray:
    """Vertices of Omega_i(k), (6): every A(theta) over the look-ahead lies in their hull.

    v_d, phi_d: the reference at the look-ahead samples, shape (H,), phi_d unwrapped.
    e3_range: an interval of heading errors, containing the measured e3.

    The varying entries come in two pairs. (a13, a23) = T v_d (-sin phi_d, cos phi_d)
    takes one value per look-ahead sample: its polygon is a point, a segment or a
    rectangle around those values. (a14, a24) = T (cos(phi_d + e3), sin(phi_d + e3)) lies
    on an arc, enclosed by `_arc_polygon`. The polytope is the product of the two
    polygons: L = 3 vertices on a straight reference at constant speed, 6 or 12 on curves.
    """
    v_d, phi_d = np.asarray(v_d, float), np.asarray(phi_d, float)
    pair1 = _points_polygon(period * v_d[:, None] * np.stack([-np.sin(phi_d), np.cos(phi_d)], axis=1))
    pair2 = period * _arc_polygon(phi_d.min() + e3_range[0], phi_d.max() + e3_range[1])
    base = a_matrix(period, 0.0, 0.0, 0.0)
    vertices = np.repeat(base[None], len(pair1) * len(pair2), axis=0)
    for n, (p1, p2) in enumerate(itertools.product(pair1, pair2)):
        vertices[n, 0, 2], vertices[n, 1, 2] = p1
        vertices[n, 0, 3], vertices[n, 1, 3] = p2
    return vertices
