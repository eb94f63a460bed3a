"""The global stage of regeneration: which way round the obstacles the team goes.

Problem 3's sequential convex programming (`sim.planner`) is local: from one first guess it
cannot change sides, and from a standstill in front of an obstacle it may find nothing.
So before it runs, a shortest path for the leader is found on a visibility graph among
the obstacles as the team's footprint sees them, and the best few route classes are
handed to it, each as a first rollout along the route (the local stage picks the faces
on it and refines).

[gap] The paper has no global stage. The footprint is taken as follows: leader position p
puts place i at p + R(phi) c_i (p + c_i for world-frame offsets), which must stay
rho_i = radius_i + margin away from the obstacle. The leader positions that break this for
some robot form the union over i of (O inflated by rho_i) - R(phi) c_i; the route avoids
each of these convex pieces (the disc drawn as a circumscribed octagon; with many
obstacles, their convex hull). phi is the heading from the start to the rejoin point. A moving obstacle
is swept over the times when the straight way would pass near it. All of this is
conservative: when it finds no route the MILP is still tried, and only when that fails
too is the team stopped, with the narrowest closed gap as the reason.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.obstacles import Obstacle
from sim.reference import rotation

OCTAGON = np.stack([np.cos(np.arange(8) * np.pi / 4), np.sin(np.arange(8) * np.pi / 4)], axis=1) / np.cos(np.pi / 8)
"""Corners of the octagon circumscribing the unit disc."""
CORNER_ROOM = 0.15
"""m added to the hulls: the rollout that tracks a route cuts its corners by about this."""
NEAR = 4.0
"""m: an obstacle further than this (plus the team's size) from the straight way and the
route's reach is left out of the graph; a moving one is swept while it is this near."""
MAX_REGIONS = 60
"""Above this many (obstacle, place) pairs near the way, each obstacle is one region (the
hull over the places): a smaller graph, more conservative."""
MAX_NODES = 300
"""Corners the route graph may hold (its segments grow as their square, each tested against
every region): above it each region is replaced by a circumscribed polygon of fewer
corners (still holding it, so a route round it stays clear). 40 obstacles of 64 corners
near the way once made a graph of some 10 000 corners and a load that ran for minutes."""
MAX_CLASSES = 3
"""Route classes handed to the local stage: the shortest, then the shortest that leaves
out the corners the best one used on one obstacle (it goes the other way round)."""


@dataclass(frozen=True)
class Footprint:
    """The team as the route sees it: places (Na, 2) in the leader's frame (or the world's),
    each robot's radius (Na,), and the safety margin."""

    places: np.ndarray
    radii: np.ndarray
    margin: float
    rotate: bool

    @property
    def rho(self) -> np.ndarray:
        return self.radii + self.margin

    def world_offsets(self, heading: float) -> np.ndarray:
        """Offsets of the places from the leader at this heading, (Na, 2)."""
        return self.places @ rotation(np.array(heading)).T if self.rotate else self.places

    def width(self, heading: float) -> float:
        """The team's width across this heading, radii included (margins not)."""
        side = np.array([-np.sin(heading), np.cos(heading)])
        lateral = self.world_offsets(heading) @ side
        return float(np.max(lateral + self.radii) - np.min(lateral - self.radii))


@dataclass(frozen=True)
class Route:
    """A polyline for the leader from the start to the rejoin point, (P, 2), and its length."""

    points: np.ndarray
    length: float


@dataclass(frozen=True)
class Routes:
    """The route classes found, shortest first (none when the obstacles shut the way)."""

    routes: tuple[Route, ...]
    closed_gap: str = ""
    """The widest gap on the straight way too narrow for the team, if any: the reason
    given when no plan is found ("gap 1.00 m < team 2.60 m + margins 0.40 m")."""

    def reason(self, steps: int, period: float) -> str:
        """Why no plan could be made, as the team's status says it."""
        scope = "" if not self.routes else f" within the plan's {steps * period:.0f} s"
        return f"no way round{scope}: " + (self.closed_gap or "the team is shut in by the obstacles")


def leader_regions(polygon: np.ndarray, offsets: np.ndarray, rho: np.ndarray, whole: bool) -> list[np.ndarray]:
    """Corners of the convex regions of leader positions where a place (leader + offsets
    (Na, 2)) comes within rho (Na,) of the convex polygon (P, 2): one region per place,
    or (`whole`) their convex hull, one for the team."""
    # scipy.spatial is imported here, when a plan is first made: a tenth of a second of the
    # start of every process, most of whose runs never plan.
    from scipy.spatial import ConvexHull

    pts = polygon[None, :, None, :] - offsets[:, None, None, :] + (rho + CORNER_ROOM)[:, None, None, None] * OCTAGON
    pts = pts.reshape(1 if whole else len(offsets), -1, 2)
    return [p[ConvexHull(p).vertices] for p in pts]


def circumscribed(polygon: np.ndarray, corners: int) -> np.ndarray:
    """A convex polygon of `corners` corners (counter-clockwise) holding a convex polygon
    (P, 2): the half-planes of its support lines in `corners` evenly spaced directions
    (a polygon with fewer corners is returned as it is)."""
    if len(polygon) <= corners:
        return polygon
    angles = 2.0 * np.pi * np.arange(corners) / corners
    u = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    h = np.max(polygon @ u.T, axis=0)
    # Corner m: where the support lines of directions m and m + 1 meet.
    a = np.stack([u, np.roll(u, -1, axis=0)], axis=1)  # (corners, 2, 2)
    return np.linalg.solve(a, np.stack([h, np.roll(h, -1)], axis=1)[..., None])[..., 0]


def _swept(obstacle: Obstacle, times: np.ndarray, half_width: float) -> np.ndarray:
    """The obstacle's corners over these times (finite polygons), (P, 2)."""
    return np.concatenate([obstacle.finite_polygon(float(t), half_width) for t in times])


def _crosses(a: np.ndarray, b: np.ndarray, hull: np.ndarray, normals: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Whether segments a -> b (E, 2) enter the interior of a convex hull (corners (H, 2),
    faces normals . p <= offsets): no face and not the segment's own line separates them."""
    tol = 1e-9
    sa, sb = a @ normals.T - offsets, b @ normals.T - offsets  # (E, F)
    by_face = np.any((sa >= -tol) & (sb >= -tol), axis=1)
    d = b - a
    n = np.stack([-d[:, 1], d[:, 0]], axis=1)
    side = hull @ n.T - np.sum(n * a, axis=1)  # (H, E)
    by_line = np.all(side >= -tol, axis=0) | np.all(side <= tol, axis=0)
    return ~(by_face | by_line)


def _faces(hull: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Outward unit normals and offsets of a counter-clockwise convex polygon."""
    edges = np.roll(hull, -1, axis=0) - hull
    normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return normals, np.sum(normals * hull, axis=1)


def _gap(a: Obstacle, b: Obstacle, t: float) -> float:
    """Distance between two obstacles at t (0 when they touch or overlap)."""
    pa, pb = a.finite_polygon(t, 100.0), b.finite_polygon(t, 100.0)
    return max(0.0, float(min(b.signed_distance(pa, t).min(), a.signed_distance(pb, t).min())))


def find_routes(
    start: np.ndarray,
    goal: np.ndarray,
    t0: float,
    t_end: float,
    obstacles: tuple[Obstacle, ...],
    footprint: Footprint,
) -> Routes:
    """Route classes for the leader from start to goal (positions, (2,)) over [t0, t_end]."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import dijkstra  # (imported here: see leader_regions)

    heading = float(np.arctan2(*(goal - start)[::-1])) if np.linalg.norm(goal - start) > 1e-9 else 0.0
    offsets = footprint.world_offsets(heading)
    size = float(np.max(np.linalg.norm(offsets, axis=1) + footprint.rho))
    straight = np.linalg.norm(goal - start)
    reach = 0.5 * straight + size + NEAR
    middle = 0.5 * (start + goal)
    times = np.linspace(t0, t_end, 25)
    way = start + np.outer((times - t0) / max(t_end - t0, 1e-9), goal - start)  # (25, 2)
    kept, corners_of = [], []
    for o in obstacles:
        if np.allclose(o.velocity, 0.0):
            if float(o.signed_distance(middle, t0)) > reach:
                continue  # too far from anywhere the route could go
            corners_of.append(o.finite_polygon(t0, 2.0 * reach + 10.0))
        else:
            near = np.array([o.signed_distance(p, float(t)) for p, t in zip(way, times, strict=True)])
            close = near <= size + NEAR
            if not close.any():
                continue
            k = np.flatnonzero(close)
            corners_of.append(_swept(o, times[max(k[0] - 1, 0) : k[-1] + 2], 2.0 * reach + 10.0))
        kept.append(o)
    # One region per obstacle and place (a team may straddle a thin obstacle), or per
    # obstacle when that would make the graph large.
    whole = len(kept) * len(offsets) > MAX_REGIONS
    regions, region_obstacle = [], []
    for n_o, corners in enumerate(corners_of):
        pieces = leader_regions(corners, offsets, footprint.rho, whole)
        regions += pieces
        region_obstacle += [n_o] * len(pieces)
    if regions and sum(len(r) for r in regions) > MAX_NODES:
        regions = [circumscribed(r, max(8, MAX_NODES // len(regions))) for r in regions]
    faces = [_faces(r) for r in regions]
    inside_start = [bool(np.all(start @ n.T - r < 0)) for n, r in faces]
    inside_goal = [bool(np.all(goal @ n.T - r < 0)) for n, r in faces]
    nodes = np.concatenate([start[None], goal[None], *regions]) if regions else np.stack([start, goal])
    owner = np.concatenate([[-1, -1], *[np.full(len(r), n) for n, r in enumerate(regions)]]).astype(int)
    n = len(nodes)
    i, j = np.triu_indices(n, 1)
    a, b = nodes[i], nodes[j]
    ok = np.ones(len(i), bool)
    for h, (region, (normals, offs)) in enumerate(zip(regions, faces, strict=True)):
        # Segments from a start or to a goal inside a region may leave or enter it.
        exempt = ((i == 0) & inside_start[h]) | ((j == 1) & inside_goal[h])
        # A corner of a region lies outside it to within rounding: shrink the test a little.
        ok &= exempt | ~_crosses(a, b, region, normals, offs - 1e-6)
        inside = np.all(nodes @ normals.T - offs < -1e-6, axis=-1)
        ok &= ~(inside[i] & (owner[i] != h)) & ~(inside[j] & (owner[j] != h))
    length = np.linalg.norm(b - a, axis=1)
    routes: list[Route] = []
    seen: set[tuple[int, ...]] = set()
    banned_sets: list[np.ndarray] = [np.zeros(0, int)]
    while banned_sets and len(routes) < MAX_CLASSES:
        banned = banned_sets.pop(0)
        use = ok & ~np.isin(i, banned) & ~np.isin(j, banned)
        graph = csr_matrix((length[use] + 1e-9, (i[use], j[use])), shape=(n, n))
        dist, pred = dijkstra(graph, directed=False, indices=0, return_predecessors=True)
        if not np.isfinite(dist[1]):
            continue
        path = [1]
        while path[-1] != 0:
            path.append(int(pred[path[-1]]))
        path = path[::-1]
        if tuple(path) in seen:
            continue
        seen.add(tuple(path))
        routes.append(Route(nodes[path], float(dist[1])))
        if len(routes) == 1:
            obstacle_of = {p: region_obstacle[owner[p]] for p in path if owner[p] >= 0}
            for h in dict.fromkeys(obstacle_of.values()):
                banned_sets.append(np.array([p for p, o in obstacle_of.items() if o == h]))
    gap = closed_gap(start, goal, kept, regions, region_obstacle, faces, footprint, heading, t0)
    return Routes(tuple(routes), gap)


def closed_gap(
    start: np.ndarray,
    goal: np.ndarray,
    obstacles: list[Obstacle],
    regions: list[np.ndarray],
    region_obstacle: list[int],
    faces: list[tuple[np.ndarray, np.ndarray]],
    footprint: Footprint,
    heading: float,
    t: float,
) -> str:
    """The widest gap too narrow for the team between two obstacles, one of which the
    straight way runs into ("gap 1.00 m < team 2.60 m + margins 0.40 m"); empty when there
    is none. Two obstacles shut their gap when regions of theirs overlap."""
    blocking = {
        region_obstacle[h]
        for h, (region, (normals, offs)) in enumerate(zip(regions, faces, strict=True))
        if _crosses(start[None], goal[None], region, normals, offs)[0]
    }
    shut = {
        tuple(sorted((region_obstacle[g], region_obstacle[h])))
        for g in range(len(regions))
        for h in range(g + 1, len(regions))
        if region_obstacle[g] != region_obstacle[h]
        and _overlap(regions[g], faces[h])
        and _overlap(regions[h], faces[g])
    }
    gaps = [_gap(obstacles[p], obstacles[q], t) for p, q in shut if p in blocking or q in blocking]
    team, margins = footprint.width(heading), 2.0 * footprint.margin
    return f"gap {max(gaps):.2f} m < team {team:.2f} m + margins {margins:.2f} m" if gaps else ""


def _overlap(corners: np.ndarray, faces: tuple[np.ndarray, np.ndarray]) -> bool:
    """Whether a convex polygon (corners) meets another (its faces), by separating axes
    on the second's faces (the caller checks both ways)."""
    normals, offs = faces
    return not np.any(np.all(corners @ normals.T - offs >= 0.0, axis=0))
