"""Formation graph and objective, docs/method.md section 4, (15)-(18).

Graph Psi = (tau, E0) with an edge l = (i, j) and a desired relative vector d_ij. The
formation vector F = D eta + d has f_l = eta_i - eta_j + d_ij for every edge and
f_{m+1} = eta_1 (robot 1 is the leader); F = 0 means "in formation, leader on the
reference". Its equilibrium eta_c solves D eta_c = -d, so eta_j = eta_i + d_ij along every
edge: `places` gives these offsets c_i relative to the leader.

Qf = blkdiag(q1 D^T D, q2 I) in the ordering (eta_1..eta_Na, sigma_1..sigma_Na) (18), and
[reading] Q_i = lambda_max(Qf) I5 for every robot so that diag(Q_i) >= Qf (docs/method.md 4).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np


class FormationError(ValueError):
    """A formation graph that cannot define a formation."""


@dataclass(frozen=True)
class Formation:
    """Edges (0-based robot indices), one d_ij per edge, and the frame of the offsets."""

    n_robots: int
    edges: tuple[tuple[int, int], ...]
    offsets: np.ndarray
    """d_ij per edge, shape (m, 2)."""
    rotate_with_heading: bool = False
    """[gap] False: world-frame offsets as in the paper. True: the offsets turn with the
    reference heading (the places are p_d + R(phi_d) c_i)."""

    def __post_init__(self) -> None:
        offsets = np.asarray(self.offsets, dtype=float).reshape(-1, 2)
        object.__setattr__(self, "offsets", offsets)
        validate(self)

    @property
    def incidence(self) -> np.ndarray:
        """D of (15) for scalar positions, shape (m + 1, Na); the full D is kron(., I2)."""
        d = np.zeros((len(self.edges) + 1, self.n_robots))
        for row, (i, j) in enumerate(self.edges):
            d[row, i], d[row, j] = 1.0, -1.0
        d[-1, 0] = 1.0
        return d

    @property
    def d_matrix(self) -> np.ndarray:
        """D of (15)-(17), shape (2(m + 1), 2 Na), acting on (eta_1, ..., eta_Na)."""
        return np.kron(self.incidence, np.eye(2))

    @property
    def d_vector(self) -> np.ndarray:
        """d of (15): the d_ij stacked, then zero for the leader row, shape (2(m + 1),)."""
        return np.concatenate([self.offsets.ravel(), np.zeros(2)])

    @cached_property
    def places(self) -> np.ndarray:
        """c_i, each robot's place relative to the leader: eta_c of D eta_c = -d, (Na, 2).
        Solved once (read-only; at 200 robots the solve took 22 ms of every sample)."""
        sol, *_ = np.linalg.lstsq(self.d_matrix, -self.d_vector, rcond=None)
        out = sol.reshape(self.n_robots, 2)
        out.flags.writeable = False
        return out

    def neighbours(self, i: int) -> list[int]:
        """N_i: robots sharing an edge with robot i."""
        return sorted({b for a, b in self.edges if a == i} | {a for a, b in self.edges if b == i})

    def qf(self, q1: float, q2: float) -> np.ndarray:
        """Qf of (18), shape (5 Na, 5 Na), ordering (eta_1..eta_Na, sigma_1..sigma_Na)."""
        dm = self.d_matrix
        n = self.n_robots
        out = np.zeros((5 * n, 5 * n))
        out[: 2 * n, : 2 * n] = q1 * dm.T @ dm
        out[2 * n :, 2 * n :] = q2 * np.eye(3 * n)
        return out

    def q_scalar(self, q1: float, q2: float) -> float:
        """q_i with Q_i = q_i I5 = lambda_max(Qf) I5 (docs/method.md 4 [reading]), worked out
        once per pair of weights: at 200 robots the 1000 x 1000 eigenvalues took 70 ms of
        every sample (the controller asks each sample, the log each record)."""
        key = (float(q1), float(q2))
        if key not in self._q_scalars:
            self._q_scalars[key] = float(np.linalg.eigvalsh(self.qf(q1, q2)).max())
        return self._q_scalars[key]

    @cached_property
    def _q_scalars(self) -> dict[tuple[float, float], float]:
        return {}


def validate(f: Formation) -> None:
    """Raise FormationError unless the graph is connected and its offsets consistent."""
    n = f.n_robots
    if n < 1:
        raise FormationError("a formation needs at least one robot")
    if len(f.offsets) != len(f.edges):
        raise FormationError(f"{len(f.edges)} edges but {len(f.offsets)} offsets d_ij")
    seen_edges: set[frozenset[int]] = set()
    for i, j in f.edges:
        if not (0 <= i < n and 0 <= j < n):
            raise FormationError(f"edge ({i + 1}, {j + 1}) names a robot outside 1..{n}")
        if i == j:
            raise FormationError(f"edge ({i + 1}, {j + 1}) joins a robot to itself")
        if frozenset((i, j)) in seen_edges:
            raise FormationError(f"edge ({i + 1}, {j + 1}) is given twice")
        seen_edges.add(frozenset((i, j)))
    reached, frontier = {0}, [0]
    while frontier:
        k = frontier.pop()
        for j in f.neighbours(k):
            if j not in reached:
                reached.add(j)
                frontier.append(j)
    missing = sorted(set(range(n)) - reached)
    if missing:
        names = ", ".join(str(m + 1) for m in missing)
        raise FormationError(f"robots {names} are not connected to the leader (robot 1)")
    residual = f.d_matrix @ f.places.ravel() + f.d_vector
    if np.max(np.abs(residual), initial=0.0) > 1e-9:
        raise FormationError(
            "the offsets d_ij disagree around a cycle of the graph: no formation satisfies "
            f"them all (largest mismatch {np.max(np.abs(residual)):.3g} m)"
        )


def hbar(formation: Formation, e_tilde: np.ndarray, q1: float, q2: float) -> np.ndarray:
    """Hbar_i of (23) for every robot at the measured shifted errors e~ (Na, 5) -> (Na,).

    Hbar_i = (q1/2) sum_{j in N_i} |eta_i - eta_j|^2 + q2 |sigma_i|^2 + L_i, L_1 = q1 |eta_1|^2;
    the factor 1/2 makes sum_i Hbar_i = |e~|^2_Qf (docs/method.md 5 [reading]).
    """
    eta, sigma = e_tilde[:, :2], e_tilde[:, 2:]
    out = q2 * np.sum(sigma**2, axis=1)
    for i, j in formation.edges:
        half = 0.5 * q1 * np.sum((eta[i] - eta[j]) ** 2)
        out[i] += half
        out[j] += half
    out[0] += q1 * np.sum(eta[0] ** 2)
    return out


def stack_eta_sigma(e_tilde: np.ndarray) -> np.ndarray:
    """Reorder per-robot errors (Na, 5) into Qf's ordering (eta_1..eta_Na, sigma_1..)."""
    return np.concatenate([e_tilde[:, :2].ravel(), e_tilde[:, 2:].ravel()])


SHAPES = ("scenario", "line abreast", "column", "V", "diamond")
"""The formation shapes a user can switch to live: the scenario's own, then four classics."""
SPACING_RANGE = (0.5, 20.0)
"""m between neighbouring places; at least 2 r + 0.2 for the team's largest radius r too."""


@dataclass(frozen=True)
class FormationChange:
    """A scenario file's `[[formation_change]]`: from time t on, the team takes `shape`."""

    t: float
    shape: str
    spacing: float = 1.5


def shape_places(shape: str, n: int, spacing: float) -> np.ndarray:
    """Places c_i (n, 2) relative to the leader for one of SHAPES but "scenario", in the
    reference's frame (x ahead, y to the left), neighbours `spacing` apart: line abreast
    alternates left and right of the leader, the column trails it, the V's arms trail it at
    45 degrees on both sides (each robot `spacing` from the one ahead of it), and the
    diamond is the square lattice turned 45 degrees, filled row behind row (four robots:
    the classic diamond). No two places are nearer than spacing."""
    k = np.arange(1, n)
    rank = (k + 1) // 2  # 1, 1, 2, 2, ...: the k-th robot's distance out, in spacings
    side = np.where(k % 2 == 1, 1.0, -1.0)  # left, then right
    out = np.zeros((n, 2))
    if shape == "line abreast":
        out[1:, 1] = side * rank * spacing
    elif shape == "column":
        out[1:, 0] = -k * spacing
    elif shape == "V":
        out[1:] = np.stack([-rank, side * rank], axis=1) * spacing / np.sqrt(2.0)
    elif shape == "diamond":
        m = int(np.ceil(np.sqrt(n)))
        lattice = sorted(((a, b) for a in range(m) for b in range(m)), key=lambda ab: (ab[0] + ab[1], -ab[0]))[:n]
        out = np.array([[-(a + b), a - b] for a, b in lattice], float) * spacing / np.sqrt(2.0)
    else:
        raise FormationError(f"unknown formation shape {shape!r}: one of {', '.join(SHAPES)}")
    return out


def check_spacing(spacing: float, radii: np.ndarray) -> None:
    """FormationError unless spacing lies in SPACING_RANGE and leaves 0.2 m between the
    largest two discs of the team (radii (Na,))."""
    lo, hi = SPACING_RANGE
    lo = max(lo, 2.0 * float(np.max(radii)) + 0.2)
    if not (isinstance(spacing, int | float) and np.isfinite(spacing) and lo <= spacing <= hi):
        raise FormationError(
            f"spacing must be a number of metres from {lo:g} (two radii and 0.2 m) to {hi:g}, got {spacing!r}"
        )


def reshaped(own: Formation, shape: str, spacing: float, radii: np.ndarray) -> Formation:
    """The formation of `shape` on the same graph as `own` (the scenario's formation, which
    "scenario" gives back unchanged; spacing then unused): d_ij = c_j - c_i along each edge,
    so Q_i, the neighbours and every edge-based figure stay as they were."""
    check_spacing(spacing, radii)
    if shape == "scenario":
        return own
    places = shape_places(shape, own.n_robots, spacing)
    offsets = np.array([places[j] - places[i] for i, j in own.edges]).reshape(-1, 2)
    return Formation(own.n_robots, own.edges, offsets, own.rotate_with_heading)
