"""Keeping robots apart: the team safety layer on top of the paper's law, docs/method.md 6.

**[gap]** The paper keeps the team off obstacles and each robot near its formation place,
but says nothing of robots avoiding each other: a team that starts away from its places,
catches up at speed, swaps sides or changes its formation drives one robot through another.
Two parts close the gap; a robot whose future conflicts with no other's keeps the paper's
input (after the obstacle filter), bit for bit.

Safety, a backup-future filter (`keep_apart`). Each robot's future under a candidate torque
is that torque held one period, then the braking law of `sim.safety` until rest. Its path
is integrated at the centre of each of `PIECES` slices of the beta1 box; a bound covers
every beta of the slice and of beta2's box (3): v and omega lie in intervals propagated
period by period (the braking law is nondecreasing in v and affine in beta, so each end of
an interval maps to an end), the heading in the integral of omega's interval, and

    |p(t) - p^(t)| <= eps(t) = int_0^t (dv + |v^| dphi) ds + chord (+ the creep after the horizon),

where dv, dphi are the intervals' widths about the path's and `chord` bounds the path's
distance from the straight line between two samples (|p^''| <= beta1 u1,max + |v||w|). Two
futures are apart when the exact least distance between the sampled paths, less
eps_i + eps_j, stays above r_i + r_j + delta_ij for every pair of slices, delta_ij =
min(`DELTA`, half the gap now) (robots that start nearly touching may still part). Every
accepted future is checked against every other robot's, so at the next sample braking, the
tail of the accepted future, is admissible whatever the true betas: the layer never runs out
of an input. Where the futures of a pair conflict, the robots of the conflict choose in
turn (robot order) the candidate nearest to their input, among the obstacle filter's
candidates, that keeps apart from the futures already chosen and from the braking futures of
those still to choose (so braking stays open to them) and is as clear of the obstacles as
the obstacle filter's choice; a robot whose braking is blocked by a robot that kept its
input pulls that robot into the turn.

Liveness (`steer`), for the robots the filter held back or found in conflict. The
right-hand rule (`give_way`): when such a robot's straight way to its place passes within
r_i + r_j + `WAY_CLEARANCE` of another robot, it steers for a point beside that robot on its
own right, `PASS_GAP` clear of it, while that robot is in its way. Every blocked pair turns
the same way round, so head-on meetings, swaps and the four corners of a square (all
crossing at the centre) unwind like a roundabout instead of locking. And a robot the layer
left more than `REJOIN_FAR` behind its place follows its place's recent path until it is
back within `REJOIN_NEAR`. Both steer with `pursuit_torques`; then the filter above checks
what they ask like any other input.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from sim.obstacles import Obstacle, point_segment_distance, swept_clearance
from sim.robot import RobotParams, rk4_integrate
from sim.safety import CLEARANCE, braking_torques, fallback_options, options_clearance
from sim.tracking import GAIN

DELTA = 0.05
"""m kept between two robots' discs beyond their radii (less when they are nearer now)."""
WAY_CLEARANCE = 0.1
"""m: a robot whose straight way to its place passes nearer another robot gives way."""
PASS_GAP = 0.4
"""m between the discs when a robot passes another on its right."""
CATCH_UP = 0.75
"""m/s faster than its place that a robot steering for a point goes at most (half a m/s per
m from its place below that). At 1 m/s a robot rejoining from behind closed on the
robots beside its place faster than the braking futures allowed: held within about 2 m of
its place again and again, it ended 2.4 m off (random set-up 29); at 0.5 m/s another came
too late (seed 6, 0.69 m off at the end). At 0.75 all 58 random set-ups of the tests arrive."""
CARROT = 3.0
"""m ahead on its place's path: where a robot rejoining its place aims."""
TURN_GAIN = 0.8
"""1/s: turn rate asked per radian of heading error when steering for a point."""
WAY_CLEAR = 2.0
"""m: a robot rejoining its place goes straight only while that way keeps this far from every
obstacle (a turning robot sweeps wider than its straight way; at 0.5 m one turned into an
obstacle's corner and the obstacle filter held it there, facing it)."""
REJOIN_FAR, REJOIN_NEAR = 2.0, 1.0
"""m from its place where a robot the layer held back starts and stops rejoining it (`steer`)."""
SUBSTEPS = 2
"""Samples of a future a period: the chord bound covers what lies between them (at 2 m/s
turning at 1 rad/s, 1.8 cm; 4 a period cost twice the time for 0.45 cm)."""
INTEGRATION_SLACK = 1e-4
"""m added to every bound for the integrators' own error."""


PIECES = 4
"""The box of beta1 is cut into this many pieces, each with a path and a bound of its own:
the bound grows with the box's width, and a quarter of it keeps two robots abreast at 1 m
(Example 2) apart, where one bound over the whole box made them look too near."""


@dataclass(frozen=True)
class Futures:
    """B robots' futures on K sample times (SUBSTEPS a period), one per piece of the box.
    points (K, B, PIECES, 2): the paths at the pieces' centres; eps (K, B, PIECES): the bound
    on the distance of any true path of that piece from its path, nondecreasing in time, the
    last one also bounding everything after the horizon."""

    points: np.ndarray
    eps: np.ndarray
    lo: np.ndarray = None  # type: ignore[assignment]
    """(B, 2), (B, 2), (B,): the corners of the box holding each robot's paths, and its
    largest bound (for `checked_gaps`)."""
    hi: np.ndarray = None  # type: ignore[assignment]
    eps_max: np.ndarray = None  # type: ignore[assignment]

    def __post_init__(self) -> None:
        if self.lo is None:
            object.__setattr__(self, "lo", self.points.min(axis=(0, 2)))
            object.__setattr__(self, "hi", self.points.max(axis=(0, 2)))
            object.__setattr__(self, "eps_max", self.eps.max(axis=(0, 2)))

    @staticmethod
    def concatenate(parts: list[Futures]) -> Futures:
        """The futures of parts one after another, their boxes taken, not made again."""
        return Futures(
            np.concatenate([f.points for f in parts], axis=1),
            np.concatenate([f.eps for f in parts], axis=1),
            np.concatenate([f.lo for f in parts]),
            np.concatenate([f.hi for f in parts]),
            np.concatenate([f.eps_max for f in parts]),
        )


def horizon_steps(state: np.ndarray, params: RobotParams, period: float) -> int:
    """Periods that bring every robot of `state` (B, 5) to the linear part of the braking law
    at the slowest beta, after any first torque, and one more."""
    slowest = params.beta_nominal - params.dbeta_max
    fastest = params.beta_nominal + params.dbeta_max
    u_max = params.u_max_array
    speed = np.abs(state[:, 3:5]) + fastest * u_max * period
    return 2 + int(np.ceil(np.max(speed / (slowest * u_max), initial=0.0) / period))


def _braking_step(rate: np.ndarray, beta: np.ndarray, nominal: np.ndarray, period: float, u_max: np.ndarray):
    """[v, omega] (..., 2) one period later under the braking law (made with the nominal
    betas, as the robots make it), at true betas beta (..., 2)."""
    return rate + period * beta * np.clip(-rate / (period * nominal), -u_max, u_max)


def futures(state: np.ndarray, u_first: np.ndarray, params: RobotParams, period: float, steps: int) -> Futures:
    """The futures of B robot states (B, 5) under u_first (B, 2) for one period, then braking,
    over `steps` periods (see the module's docstring for the bound)."""
    nominal, u_max, n = params.beta_nominal, params.u_max_array, len(state)
    # Each robot once per piece (B PIECES rows): the pieces' centres and half widths.
    edges = np.linspace(-1.0, 1.0, PIECES + 1)
    centre = np.tile(np.stack([0.5 * (edges[1:] + edges[:-1]), np.zeros(PIECES)], axis=1), (n, 1))
    half = np.tile([[1.0 / PIECES, 1.0]], (n * PIECES, 1))
    centre, half = nominal + centre * params.dbeta_max, half * params.dbeta_max
    betas = (centre - half, centre + half)
    state, u_first = np.repeat(state, PIECES, axis=0), np.repeat(u_first, PIECES, axis=0)
    frac = (np.arange(1, SUBSTEPS + 1) / SUBSTEPS)[:, None, None]
    x, lo, hi = state, state[:, 3:5], state[:, 3:5]
    states, lows, highs = [state[None]], [lo[None]], [hi[None]]
    for k in range(steps):
        if k == 0:
            u = u_first
            reach = [period * b * u_first for b in betas]
            end_lo, end_hi = lo + np.minimum(*reach), hi + np.maximum(*reach)
        else:
            u = braking_torques(x, nominal, period, u_max)
            end_lo = np.minimum(*(_braking_step(lo, b, nominal, period, u_max) for b in betas))
            end_hi = np.maximum(*(_braking_step(hi, b, nominal, period, u_max) for b in betas))
        dense = rk4_integrate(x, u, centre, period, SUBSTEPS)
        # Within a period each true rate moves linearly from its start to its end, and both
        # ends are nondecreasing in the start: the bounds interpolate linearly too.
        states.append(dense)
        lows.append((1 - frac) * lo + frac * end_lo)
        highs.append((1 - frac) * hi + frac * end_hi)
        x, lo, hi = dense[-1], end_lo, end_hi
    xs, low, high = np.concatenate(states), np.concatenate(lows), np.concatenate(highs)
    h = period / SUBSTEPS
    v, phi = xs[..., 3], xs[..., 2]
    dv = np.maximum(high[..., 0] - v, v - low[..., 0])
    # The heading's bounds: omega's bounds integrated (exact: they are linear on each piece).
    start = np.zeros((1, len(state)))
    phi_lo = state[:, 2] + np.concatenate([start, np.cumsum(0.5 * h * (low[1:, :, 1] + low[:-1, :, 1]), axis=0)])
    phi_hi = state[:, 2] + np.concatenate([start, np.cumsum(0.5 * h * (high[1:, :, 1] + high[:-1, :, 1]), axis=0)])
    dphi = np.maximum(np.maximum(phi_hi - phi, phi - phi_lo), 0.0)
    # dv is convex on each piece and dphi nondecreasing: the larger end bounds each piece.
    speed = np.maximum(np.abs(v[1:]), np.abs(v[:-1]))
    eps = np.concatenate([start, np.cumsum(h * (np.maximum(dv[1:], dv[:-1]) + speed * dphi[1:]), axis=0)])
    chord = h * h / 8.0 * (centre[:, 0] * u_max[0] + np.abs(v).max(axis=0) * np.abs(xs[..., 4]).max(axis=0))
    # After the horizon every true speed is in the braking law's linear part, where it shrinks
    # by the factor |1 - beta / nominal| <= rho each period: what is left to travel.
    rho = float(np.max(params.dbeta_max / nominal))
    tail = period * np.maximum(np.abs(low[-1, :, 0]), np.abs(high[-1, :, 0])) / (1.0 - rho)
    eps = eps + chord + INTEGRATION_SLACK
    eps[-1] += tail
    k = len(xs)
    return Futures(xs[..., :2].reshape(k, n, PIECES, 2), eps.reshape(k, n, PIECES))


def checked_gaps(a: Futures, ia: np.ndarray, b: Futures, ib: np.ndarray, need: np.ndarray) -> np.ndarray:
    """least_gaps - need (P,) where that can be negative; elsewhere a lower bound of it less
    need, which is not: the distance between the boxes that hold the two futures less their
    largest bounds (a crowd's robots have many neighbours, few of them near). In loops
    (`_checked_gaps`): in numpy, with its fancy indexing a call, team200's layer took 55 ms
    a sample in these (0.3 of it)."""
    ia, ib = np.asarray(ia, np.int64), np.asarray(ib, np.int64)
    return _checked_gaps(a.points, a.eps, a.lo, a.hi, a.eps_max, ia, b.points, b.eps, b.lo, b.hi, b.eps_max, ib, need)


def least_gaps(a: Futures, ia: np.ndarray, b: Futures, ib: np.ndarray) -> np.ndarray:
    """For each pair (a's future ia[p], b's future ib[p]), the least distance between the two
    true paths over the horizon that the bound guarantees (P,), over every pair of pieces.
    Between two samples both paths move straight, so their offset does: the origin's
    distance from a segment (`sim.obstacles.point_segment_distance`, the same operations in
    the same order, so the same numbers to the bit: `_least_gap`)."""
    return _least_gaps(a.points, a.eps, np.asarray(ia, np.int64), b.points, b.eps, np.asarray(ib, np.int64))


@njit(cache=True, nogil=True, inline="always")
def _least_gap(a_points, a_eps, i, b_points, b_eps, j):  # type: ignore[no-untyped-def]
    """least_gaps of one pair in loops: in numpy its (K, P, PIECES, PIECES, 2) arrays took a
    sixth of team50's closed loop (0.8 of 4.5 s over 10 s), of which this is a fraction."""
    least = np.inf
    for k in range(a_points.shape[0] - 1):
        for u in range(a_points.shape[2]):
            for v in range(b_points.shape[2]):
                d0x = a_points[k, i, u, 0] - b_points[k, j, v, 0]
                d0y = a_points[k, i, u, 1] - b_points[k, j, v, 1]
                abx = (a_points[k + 1, i, u, 0] - b_points[k + 1, j, v, 0]) - d0x
                aby = (a_points[k + 1, i, u, 1] - b_points[k + 1, j, v, 1]) - d0y
                along = ((0.0 - d0x) * abx + (0.0 - d0y) * aby) / max(abx * abx + aby * aby, 1e-300)
                along = min(max(along, 0.0), 1.0)
                fx, fy = 0.0 - (d0x + along * abx), 0.0 - (d0y + along * aby)
                gap = np.sqrt(fx * fx + fy * fy) - (a_eps[k + 1, i, u] + b_eps[k + 1, j, v])
                least = min(least, gap)
    return least


@njit(cache=True, nogil=True)
def _least_gaps(a_points, a_eps, ia, b_points, b_eps, ib):  # type: ignore[no-untyped-def]
    out = np.empty(ia.shape[0])
    for p in range(ia.shape[0]):
        out[p] = _least_gap(a_points, a_eps, ia[p], b_points, b_eps, ib[p])
    return out


@njit(cache=True, nogil=True)
def _checked_gaps(a_points, a_eps, a_lo, a_hi, a_eps_max, ia, b_points, b_eps, b_lo, b_hi, b_eps_max, ib, need):  # type: ignore[no-untyped-def]
    out = np.empty(ia.shape[0])
    for p in range(ia.shape[0]):
        i, j = ia[p], ib[p]
        dx = max(max(b_lo[j, 0] - a_hi[i, 0], a_lo[i, 0] - b_hi[j, 0]), 0.0)
        dy = max(max(b_lo[j, 1] - a_hi[i, 1], a_lo[i, 1] - b_hi[j, 1]), 0.0)
        gap = np.sqrt(dx * dx + dy * dy) - a_eps_max[i] - b_eps_max[j] - need[p]
        if gap < 0.0:
            gap = _least_gap(a_points, a_eps, i, b_points, b_eps, j) - need[p]
        out[p] = gap
    return out


def warm() -> None:
    """Compile `_checked_gaps`, the layer's kernel (a few seconds, once), or load it from
    numba's cache (`least_gaps` alone is the tests' and compiles when first called)."""
    f = Futures(np.zeros((2, 1, PIECES, 2)), np.zeros((2, 1, PIECES)))
    one = np.zeros(1, np.int64)
    checked_gaps(f, one, f, one, np.zeros(1))


def give_way(positions: np.ndarray, places: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The right-hand rule: for each robot the robot in its way (-1: none) and the point to
    steer for (its place when the way is clear). positions, places (Na, 2)."""
    n = len(positions)
    way = places - positions
    length = np.linalg.norm(way, axis=1)
    blocker = np.full(n, -1)
    target = places.copy()
    # Every robot's distance from every robot's way at once (row i: from i's way), then the
    # few robots with another in their way one by one (200 robots: 16 -> 3 ms).
    in_way = point_segment_distance(positions[None], positions[:, None], places[:, None]) < (
        radii[:, None] + radii[None] + WAY_CLEARANCE
    )
    np.fill_diagonal(in_way, False)
    in_way[length <= 1e-6] = False
    for i in np.flatnonzero(in_way.any(axis=1)):
        others = np.delete(np.arange(n), i)
        rel = positions[others] - positions[i]
        along = rel @ way[i] / length[i]
        near = np.delete(in_way[i], i)
        j = int(others[near][np.argmin(along[near])])  # the first in the way
        direction = way[i] / length[i]
        right = np.array([direction[1], -direction[0]])
        blocker[i] = j
        target[i] = positions[j] + right * (radii[i] + radii[j] + PASS_GAP)
    return blocker, target


@dataclass(frozen=True)
class Steering:
    """What the liveness part remembers from one sample to the next. Shapes (Na,)."""

    giving_way: np.ndarray
    """The robot each robot is passing on its right (-1: none)."""
    rejoining: np.ndarray
    """Robots steering back to their places (see `steer`)."""
    on_trail: np.ndarray
    """Those of them following their place's path, not going straight."""
    detouring: np.ndarray
    """Those of them going round an obstacle (`detour_points`)."""

    @staticmethod
    def start(n: int) -> Steering:
        return Steering(np.full(n, -1), np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool))


def pursuit_points(positions: np.ndarray, trail: np.ndarray, places: np.ndarray) -> np.ndarray:
    """For robots at positions (B, 2) following their places' recent paths trail (L, B, 2)
    (the last row: the places now), the point of each path CARROT past the path's point
    nearest to the robot; for a robot within CARROT of its place (places (B, 5)), the point
    CARROT ahead of the place along its heading (aimed at the place itself, a robot a metre
    behind it weaved about its path)."""
    out = ahead_of(places)
    for b, path in enumerate(np.swapaxes(trail, 0, 1)):
        gone = np.linalg.norm(path - positions[b], axis=1)
        ahead = np.flatnonzero((np.arange(len(path)) > np.argmin(gone)) & (gone >= CARROT))
        if len(ahead):
            out[b] = path[ahead[0]]
    return out


def ahead_of(places: np.ndarray) -> np.ndarray:
    """The points (B, 2) CARROT ahead of places (B, 5) along their headings."""
    return places[:, :2] + CARROT * np.stack([np.cos(places[:, 2]), np.sin(places[:, 2])], axis=1)


def pursuit_torques(
    state: np.ndarray, target: np.ndarray, speed: np.ndarray, params: RobotParams, period: float
) -> np.ndarray:
    """Torques (B, 2) within the limits that turn robots (B, 5) towards points (B, 2) and
    drive them there at `speed` (B,), slower the farther they face away (turning on the spot
    beyond a quarter turn): omega_c = TURN_GAIN * heading error, v_c = speed max(cos, 0)^2,
    each reached by the velocity loop of `sim.tracking` (phi'' = (TURN_GAIN e - omega) GAIN / T,
    damped). Kanayama's law aimed at such a point snaked at +-1 rad and 1.2 m/s behind a
    place at 0.8 m/s."""
    rel = target - state[:, :2]
    error = (np.arctan2(rel[:, 1], rel[:, 0]) - state[:, 2] + np.pi) % (2 * np.pi) - np.pi
    command = np.stack([speed * np.maximum(np.cos(error), 0.0) ** 2, TURN_GAIN * error], axis=1)
    u = GAIN * (command - state[:, 3:5]) / (period * params.beta_nominal)
    return np.clip(u, -params.u_max_array, params.u_max_array)


def steer(
    state: np.ndarray,
    places: np.ndarray,
    trail: np.ndarray,
    u: np.ndarray,
    radii: np.ndarray,
    params: RobotParams,
    period: float,
    last: Steering,
    engaged: np.ndarray,
    braked: np.ndarray,
    obstacles: list[Obstacle],
    t: float,
) -> tuple[np.ndarray, Steering]:
    """The liveness part: u (Na, 2) with some robots steering for a point instead
    (`pursuit_torques`, at the place's speed plus up to CATCH_UP), and what to remember. state, places
    (Na, 5); trail (L, Na, 2), the places' recent path ending at the places now; braked
    (Na,): where the obstacle filter intervened at the last sample; the obstacles at time t.

    Only robots `engaged` (Na,), those the layer held back or found in conflict at the last
    sample, start to: a robot that merely has another along its way, which the paper's law
    passes clear of (Example 1's robot 2 behind the leader at the start), keeps the paper's
    input. An engaged robot with another in its way (`give_way`) passes it on its right,
    while it is in the way. An engaged robot more than REJOIN_FAR from its place rejoins it
    until it is within REJOIN_NEAR: straight for it (within REJOIN_FAR of it, for the point
    CARROT ahead of it) while that way is WAY_CLEAR of the obstacles and the obstacle filter
    has not braked it, else along the path its place took (which the planner kept clear of
    them), round an obstacle its way to that point would pass too near (`detour_points`).
    Far behind its place and turned round by the layer, the paper's SDP and its
    fallback took turns with saturated torques and the robot circled for good (random set-up
    2: 44 m behind after 56 s)."""
    blocker, target = give_way(state[:, :2], places[:, :2], radii)
    blocker = np.where(engaged | (last.giving_way >= 0), blocker, -1)
    error = np.linalg.norm(places[:, :2] - state[:, :2], axis=1)
    rejoining = np.where(last.rejoining, error > REJOIN_NEAR, engaged & (error > REJOIN_FAR))
    on_trail = rejoining & (last.on_trail | braked)
    if obstacles and rejoining.any():
        way = np.stack([state[rejoining, :2], places[rejoining, :2]])  # (2, B, 2): a segment each
        on_trail[rejoining] |= swept_clearance(obstacles, way, np.array([t, t]), radii[rejoining]) < WAY_CLEAR
    steering = (blocker >= 0) | rejoining
    if not steering.any():
        return u, Steering(blocker, rejoining, on_trail, np.zeros(len(state), bool))
    follow = on_trail & (blocker < 0)
    target[follow] = pursuit_points(state[follow, :2], trail[:, follow], places[follow])
    # Straight for a place within REJOIN_FAR of it: CARROT ahead of the place, as on the
    # trail. Aimed at the place itself, a robot behind it weaved about the place's path
    # 1.0-1.45 m off, never within REJOIN_NEAR, rejoining for good (random set-up 2's robot
    # 3). Within CARROT instead, set-ups 18 and 29 ended 6.7 m and 1.0 m short.
    near = rejoining & ~on_trail & (blocker < 0) & (error < REJOIN_FAR)
    target[near] = ahead_of(places[near])
    # Round an obstacle once the obstacle filter has stopped a rejoining robot steering for a
    # point beyond it, until that way is open: on any blocked way, or whenever braked,
    # set-up 29's robot 3 went round from 23.5 s, and its robot 2 ended 3.0-3.5 m short.
    stuck = braked & (np.abs(state[:, 3]) < STUCK_SPEED)
    round_ = rejoining & (blocker < 0) & (stuck | last.detouring)
    if obstacles and round_.any():
        goals = target[round_]
        target[round_] = detour_points(state[round_, :2], goals, radii[round_], obstacles, t)
        round_[round_] = np.any(target[round_] != goals, axis=1)
    out = u.copy()
    speed = np.abs(places[steering, 3]) + np.minimum(CATCH_UP, 0.5 * error[steering])
    out[steering] = pursuit_torques(state[steering], target[steering], speed, params, period)
    return out, Steering(blocker, rejoining, on_trail, round_ & bool(obstacles))


STUCK_SPEED = 0.05
"""A rejoining robot braked by the obstacle filter and slower than this (m/s) is stuck."""
DETOUR_ROOM = 0.5
"""How far beyond its radius a rejoining robot keeps from an obstacle's corners as it goes
round (`detour_points`)."""


def detour_points(
    positions: np.ndarray, targets: np.ndarray, radii: np.ndarray, obstacles: list[Obstacle], t: float
) -> np.ndarray:
    """[gap] Where rejoining robots steer: each target (B, 2), or, where the straight way to
    it passes within WAY_CLEARANCE of an obstacle, the first corner of the shortest way
    round that obstacle: a path through its corners grown by the radius and DETOUR_ROOM,
    each leg clear of it (the first no nearer it than the robot is now). Steering straight
    at a point on its place's path beyond an obstacle, a robot was braked by the obstacle
    filter at its face and stood there for good (random set-up 56's robot 5, 51 m behind
    at the end)."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import dijkstra  # (imported here: see sim.routes)

    out = targets.copy()
    times = np.array([t, t])
    for b in range(len(positions)):
        way = np.stack([positions[b], targets[b]])[:, None, :]
        clear = np.array([swept_clearance([o], way, times, radii[b : b + 1])[0] for o in obstacles])
        k = int(np.argmin(clear))
        if clear[k] >= WAY_CLEARANCE:
            continue
        obstacle = obstacles[k]
        corners = _grown_corners(obstacle.finite_polygon(t), radii[b] + DETOUR_ROOM)
        corners = corners[np.min([o.signed_distance(corners, t) for o in obstacles], axis=0) > radii[b] + CLEARANCE]
        nodes = np.concatenate([positions[b][None], corners, targets[b][None]])  # start, corners, goal
        i, j = np.triu_indices(len(nodes), 1)
        legs = np.stack([nodes[i], nodes[j]])
        leg_clear = swept_clearance([obstacle], legs, times, np.full(len(i), radii[b]))
        now = float(obstacle.signed_distance(positions[b], t)) - radii[b]
        need = np.where(i == 0, min(now, 0.5 * DETOUR_ROOM) - 1e-6, 0.5 * DETOUR_ROOM)
        use = leg_clear >= need
        use &= ~((i == 0) & (j == len(nodes) - 1))  # the straight way is what is not clear
        legs = csr_matrix((np.linalg.norm(nodes[j[use]] - nodes[i[use]], axis=1), (i[use], j[use])), (len(nodes),) * 2)
        _, previous = dijkstra(legs, directed=False, indices=0, return_predecessors=True)
        node = len(nodes) - 1
        while previous[node] > 0:  # back along the shortest way to its first corner
            node = int(previous[node])
        if previous[node] == 0:
            out[b] = nodes[node]
    return out


def _grown_corners(polygon: np.ndarray, grow: float) -> np.ndarray:
    """Points `grow` out from a convex counter-clockwise polygon's corners (P, 2): along
    each corner's two faces' outward normals and their bisector, (3 P, 2)."""
    edges = np.roll(polygon, -1, axis=0) - polygon
    normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1) / np.linalg.norm(edges, axis=1, keepdims=True)
    before, after = np.roll(normals, 1, axis=0), normals  # the faces ending and starting at each corner
    middle = before + after
    middle /= np.maximum(np.linalg.norm(middle, axis=1, keepdims=True), 1e-12)
    return np.concatenate([polygon + grow * before, polygon + grow * middle, polygon + grow * after])


@dataclass(frozen=True)
class ApartResult:
    """Shapes: u (Na, 2), held (Na,), least_gap (Na,), blocked_by (Na,), conflicted (Na,)."""

    u: np.ndarray
    held: np.ndarray
    """Where the layer replaced the input it was given."""
    least_gap: np.ndarray
    """Guaranteed least distance of what is applied (then braking) to any other robot's
    accepted future, beyond r_i + r_j (inf for a robot near no other)."""
    blocked_by: np.ndarray
    """For a held robot, the robot whose future it kept apart from (-1 otherwise)."""
    conflicted: np.ndarray
    """Robots whose futures under the inputs given conflicted with another's."""

    @staticmethod
    def untouched(u: np.ndarray) -> ApartResult:
        """u as it was given: no robot near another (or the layer off)."""
        n = len(u)
        return ApartResult(u, np.zeros(n, bool), np.full(n, np.inf), np.full(n, -1), np.zeros(n, bool))


def _required(positions: np.ndarray, radii: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """r_i + r_j + delta_ij for pairs (i[p], j[p])."""
    gap_now = np.linalg.norm(positions[i] - positions[j], axis=1) - radii[i] - radii[j]
    return radii[i] + radii[j] + np.minimum(DELTA, np.maximum(gap_now, 0.0) / 2)


def keep_apart(
    state: np.ndarray,
    u: np.ndarray,
    params: RobotParams,
    radii: np.ndarray,
    period: float,
    obstacles: list[Obstacle],
    t: float,
) -> ApartResult:
    """The inputs to apply (Na, 2): u where every pair of futures keeps apart, else the
    nearest that do for the robots in conflict (see the module's docstring). state (Na, 5)
    at time t; u within the limits, already checked against the obstacles."""
    n = len(state)
    u_max = params.u_max_array
    out, held = u.copy(), np.zeros(n, bool)
    least, blocked_by = np.full(n, np.inf), np.full(n, -1)
    if n < 2:
        return ApartResult.untouched(u)
    steps = horizon_steps(state, params, period)
    # Pairs that no motion can bring together over the horizon are left out: the farthest a
    # robot travels is at its largest speed after the first period, for the whole horizon.
    fastest = params.beta_nominal[0] + params.dbeta_max[0]
    reach = (np.abs(state[:, 3]) + fastest * u_max[0] * period) * steps * period / (1.0 - 0.1) + 1e-3
    pi, pj = np.triu_indices(n, 1)
    apart_now = np.linalg.norm(state[pi, :2] - state[pj, :2], axis=1)
    close = apart_now - reach[pi] - reach[pj] <= radii[pi] + radii[pj] + DELTA
    pi, pj = pi[close], pj[close]
    if len(pi) == 0:
        return ApartResult.untouched(u)
    involved = np.unique(np.concatenate([pi, pj]))
    nominal = futures(state[involved], u[involved], params, period, steps)
    slot = np.full(n, -1)
    slot[involved] = np.arange(len(involved))
    gaps = checked_gaps(nominal, slot[pi], nominal, slot[pj], _required(state[:, :2], radii, pi, pj))
    np.minimum.at(least, pi, gaps)
    np.minimum.at(least, pj, gaps)
    conflicted = set(np.concatenate([pi[gaps < 0], pj[gaps < 0]]).tolist())
    first_conflicts = set(conflicted)
    if not conflicted:
        return ApartResult(out, held, least, blocked_by, np.zeros(n, bool))
    # Only now (a conflict: most samples of a team in formation have none) the braking futures.
    braking = futures(
        state[involved], braking_torques(state[involved], params.beta_nominal, period, u_max), params, period, steps
    )
    m = len(involved)
    pool = Futures.concatenate([nominal, braking])
    """Every future made, in one: a robot's nominal one at its slot, its braking one at m +
    its slot, then the options' (`make_candidates`); one `checked_gaps` call a robot checks
    its futures against its neighbours' current ones, wherever they are (a call per kind of
    future, grouped in Python: team200's layer took 0.4 more of the time)."""
    neighbours: dict[int, list[int]] = {int(k): [] for k in involved}
    for a, b in zip(pi, pj, strict=True):
        neighbours[int(a)].append(int(b))
        neighbours[int(b)].append(int(a))
    near: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    """Each robot's neighbours and r + delta to each."""
    candidates: dict[int, tuple[np.ndarray, int]] = {}
    """Each robot's options and the pool's row of the first one's future, made once
    (promotions go round again)."""

    def gaps_to_neighbours(i: int, rows: np.ndarray, current: np.ndarray) -> np.ndarray:
        """(neighbours, len(rows)): robot i's futures at the pool's `rows` against each
        neighbour's at its `current` row (the future it chose, or its braking one while it
        is still to choose), less r + delta."""
        if i not in near:
            js = np.array(neighbours[i])
            near[i] = js, _required(state[:, :2], radii, np.full(len(js), i), js)
        js, need = near[i]
        r = len(rows)
        gaps = checked_gaps(pool, np.tile(rows, len(js)), pool, np.repeat(current[js], r), np.repeat(need, r))
        return gaps.reshape(len(js), r)

    def make_candidates(robots: list[int]) -> None:
        """The options and their futures of those of robots that have none yet, in one call
        (a call per robot: team200's layer took 1.15-1.4x the time); each row's future is its
        own, so the batch changes no result."""
        new = [i for i in robots if i not in candidates]
        options = [np.vstack([u[i], fallback_options(state[i], u[i], params, period)]) for i in new]  # braking 2nd
        made = futures(
            np.repeat(state[new], [len(o) for o in options], 0), np.concatenate(options), params, period, steps
        )
        nonlocal pool
        at = len(pool.lo)
        pool = Futures.concatenate([pool, made])
        for i, o in zip(new, options, strict=True):
            candidates[i] = (o, at)
            at += len(o)

    while True:
        current = np.full(n, -1)
        current[involved] = m + slot[involved]
        calm = np.array([k for k in neighbours if k not in conflicted], int)
        current[calm] = slot[calm]
        choice: dict[int, tuple[np.ndarray, float, int]] = {}
        promote: set[int] = set()
        for i in sorted(conflicted):
            others = neighbours[i]
            own = gaps_to_neighbours(i, np.array([slot[i]]), current)[:, 0]
            if own.min() >= 0.0:  # its own input keeps apart from what the others do now
                choice[i], current[i] = (u[i], float(own.min()), -1), slot[i]
                continue
            if i not in candidates:
                make_candidates(sorted(conflicted))
            options, first = candidates[i]
            gaps = gaps_to_neighbours(i, first + np.arange(len(options)), current)
            worst = gaps.min(axis=0)
            ok = worst >= 0.0
            if obstacles and ok.any():
                clear = options_clearance(state[i], options, obstacles, t, params, radii[i], period)
                # As clear of the obstacles as the obstacle filter's own choice (the first) is.
                ok &= clear >= min(CLEARANCE, clear[0])
            if ok.any():
                nearest = np.argsort(np.linalg.norm((options - u[i]) / params.u_max_array, axis=1), kind="stable")
                best = int(nearest[np.argmax(ok[nearest])])
            else:
                # Braking (the second option) blocked by a robot that kept its nominal input:
                # that robot joins the turn. Otherwise (robots that start too near each other)
                # the option that keeps farthest apart.
                promote |= {j for j, g in zip(others, gaps[:, 1], strict=True) if g < 0.0 and j not in conflicted}
                best = int(np.argmax(worst))
            choice[i] = (options[best], float(worst[best]), int(others[int(np.argmin(gaps[:, best]))]))
            current[i] = first + best
        if not promote:
            break
        conflicted |= promote
    for i, (ui, gap, j) in choice.items():
        if np.any(ui != u[i]):
            out[i], held[i], blocked_by[i] = ui, True, j
        least[i] = gap
    in_conflict = np.zeros(n, bool)
    in_conflict[list(first_conflicts)] = True
    return ApartResult(out, held, least, blocked_by, in_conflict)


def team_note(held: bool, blocked_by: int, giving_way: int, rejoining: bool) -> str:
    """What the layer did with one robot over a period, in words ('' for nothing); robots
    numbered from 1 as everywhere the user reads them."""
    notes = []
    if held:
        notes.append(f"held back to keep apart from robot {blocked_by + 1}")
    if giving_way >= 0:
        notes.append(f"passing robot {giving_way + 1} on its right")
    elif rejoining:
        notes.append("rejoining its place along the place's path")
    return "; ".join(notes)
