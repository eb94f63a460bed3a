"""Obstacles as convex polygons, static or moving, docs/method.md section 3, (7)-(9).

O(t) = {p : a_p . (p - v t) <= r_p, p = 1..R}: half-planes with unit normals a_p and
offsets r_p at t = 0, translating at a constant velocity v. An obstacle may be unbounded
(Example 1's strip); distances use its polygon clipped to a large box.

A shape is one class (issue 24, item 6): `Obstacle` is the polygon, and what the rest of
the program asks of any shape is its interface (`Obstacle`'s docstring). `Disc` is the
second shape: the planner keeps the team out of a polygon round it, the clearances are
measured to the disc itself.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

FAR = 1e7
"""Half-width (m) of the box that closes unbounded obstacles for distance queries: far
beyond anywhere a team goes (at 1e4, corners 5 km out were taken for the box's own)."""


class ObstacleError(ValueError):
    """An obstacle that is not a convex polygon with a non-empty interior."""


@dataclass(frozen=True)
class Obstacle:
    """Half-planes normals (R, 2) . (p - velocity t) <= offsets (R,).

    The interface every shape gives, and all that the engine, the server and the views ask
    of one: `velocity`; `normals` and `offsets_at(t)`, a convex polygon holding the shape
    that Problem 3 keeps the team out of, (7)-(9) (also its cost: `len(normals)` binaries
    a robot and sample); `signed_distance` and `swept_signed_distance`, the clearances
    that decide safety and collisions; `finite_polygon` and `centre`, what is drawn and
    dragged; `translated`; `as_dict`, read back by `described`."""

    normals: np.ndarray
    offsets: np.ndarray
    velocity: np.ndarray

    def __post_init__(self) -> None:
        a = np.asarray(self.normals, float).reshape(-1, 2)
        r = np.asarray(self.offsets, float).reshape(-1)
        v = np.asarray(self.velocity, float).reshape(2)
        if len(a) != len(r) or len(a) == 0:
            raise ObstacleError("an obstacle needs as many offsets as normals, at least one")
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(r)) and np.all(np.isfinite(v))):
            raise ObstacleError("obstacle numbers must be finite")
        norm = np.linalg.norm(a, axis=1)
        if np.any(norm < 1e-12):
            raise ObstacleError("an obstacle normal is zero")
        object.__setattr__(self, "normals", a / norm[:, None])
        object.__setattr__(self, "offsets", r / norm)
        object.__setattr__(self, "velocity", v)
        if len(self.polygon(0.0)) < 3:
            raise ObstacleError("the half-planes leave no area: the obstacle is empty")

    @staticmethod
    def from_vertices(vertices: np.ndarray, velocity: np.ndarray | None = None) -> Obstacle:
        """A convex polygon from its corners (any orientation); raises unless convex."""
        pts = np.asarray(vertices, float).reshape(-1, 2)
        if len(pts) < 3:
            raise ObstacleError("a polygon needs at least 3 vertices")
        edges = np.roll(pts, -1, axis=0) - pts
        cross = edges[:, 0] * np.roll(edges, -1, axis=0)[:, 1] - edges[:, 1] * np.roll(edges, -1, axis=0)[:, 0]
        if np.all(cross <= 1e-12):
            pts, edges, cross = pts[::-1], -edges[::-1], -cross[::-1]
        if not np.all(cross > 1e-12):
            raise ObstacleError("the vertices do not form a convex polygon in order")
        turning = np.sum(np.arctan2(cross, np.sum(edges * np.roll(edges, -1, axis=0), axis=1)))
        if abs(turning - 2 * np.pi) > 1e-6:
            raise ObstacleError("the vertices wind more than once: not a simple convex polygon")
        normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)  # outward for CCW order
        offsets = np.sum(normals * pts, axis=1)
        return Obstacle(normals, offsets, np.zeros(2) if velocity is None else np.asarray(velocity, float))

    @staticmethod
    def described(
        vertices: np.ndarray | None = None,
        normals: np.ndarray | None = None,
        offsets: np.ndarray | None = None,
        velocity: np.ndarray | None = None,
        at_time: float = 0.0,
        centre: np.ndarray | None = None,
        radius: float | None = None,
    ) -> Obstacle:
        """An obstacle as people write it (a scenario file, the API): corners in order,
        half-planes, or a disc's centre and radius, as they stand at `at_time` while moving
        at `velocity`; stored as at t = 0. The one place that time shift is made."""
        v = np.zeros(2) if velocity is None else np.asarray(velocity, float)
        if (centre is None) != (radius is None):
            raise ObstacleError("a disc needs its centre and its radius")
        if centre is not None and (vertices is not None or normals is not None):
            raise ObstacleError("give vertices, normals and offsets, or a centre and radius: one of them")
        if centre is not None and radius is not None:
            ob: Obstacle = Disc.around(np.asarray(centre, float), float(radius), v)
        elif vertices is not None:
            ob = Obstacle.from_vertices(np.asarray(vertices, float), v)
        elif normals is not None and offsets is not None:
            ob = Obstacle(np.asarray(normals, float), np.asarray(offsets, float), v)
        else:
            raise ObstacleError("give vertices, or normals and offsets")
        return ob.translated(-v * at_time)

    def as_dict(self) -> dict[str, list]:
        """The one serialisation (logs, scenario files written back, the API): the
        half-planes at t = 0 and the velocity; `described(**as_dict())` gives it back."""
        return {"normals": self.normals.tolist(), "offsets": self.offsets.tolist(), "velocity": self.velocity.tolist()}

    def offsets_at(self, t: float) -> np.ndarray:
        """r_p(t) = r_p + a_p . v t: the half-planes at time t on the unmoved normals."""
        return self.offsets + self.normals @ self.velocity * t

    def translated(self, delta: np.ndarray) -> Obstacle:
        """The same obstacle moved by delta (m)."""
        return Obstacle(self.normals, self.offsets + self.normals @ np.asarray(delta, float), self.velocity)

    def polygon(self, t: float) -> np.ndarray:
        """Counter-clockwise vertices of O(t) clipped to the box |x|, |y| <= FAR around
        its motion, (P, 2)."""
        return self._polygon_at_zero + self.velocity * t

    @functools.cached_property
    def _polygon_at_zero(self) -> np.ndarray:
        # Computed once: clipping by each half-plane in turn costs a Python loop per face.
        poly = FAR * np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
        for a, r in zip(self.normals, self.offsets, strict=True):
            poly = clip_polygon(poly, a, r)
            if len(poly) == 0:
                break
        poly.flags.writeable = False
        return poly

    def finite_polygon(self, t: float, half_width: float = 30.0) -> np.ndarray:
        """O(t) as drawn and dragged: an unbounded obstacle clipped to a box of this half-width
        around its finite corners (a bounded one is returned whole)."""
        poly = self.polygon(t)
        inner = poly[np.all(np.abs(poly - self.velocity * t) < 0.5 * FAR, axis=1)]
        if len(inner) == len(poly):
            return poly
        # With no finite corner (one half-plane far off: x <= -1e5), the box goes round the
        # obstacle's point nearest where its motion started; round that start it held
        # nothing, and the empty polygon broke every view (issue 27).
        centre = inner.mean(axis=0) if len(inner) else nearest_point(poly, self.velocity * t)
        normals = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
        for a in normals:
            poly = clip_polygon(poly, a, float(a @ centre) + half_width)
        return poly

    def centre(self, t: float) -> np.ndarray:
        """The mean of `finite_polygon`'s corners: where the obstacle is, for people."""
        return self.finite_polygon(t).mean(axis=0)

    def signed_distance(self, points: np.ndarray, t: float) -> np.ndarray:
        """Distance from points (..., 2) to O(t): positive outside, negative inside."""
        pts = np.asarray(points, float)
        poly = self.polygon(t)
        inside_depth = np.max(pts @ self.normals.T - self.offsets_at(t), axis=-1)
        dist = np.min(point_segment_distance(pts[..., None, :], poly, np.roll(poly, -1, axis=0)), axis=-1)
        return np.where(inside_depth > 0, dist, inside_depth)

    def swept_signed_distance(self, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
        """The least signed distance to O(0) along the segments q0 -> q1 (..., 2), exact.

        Along a segment q(s) = q0 + s (q1 - q0) each face's depth a_p . q(s) - r_p is a line
        c_p + s m_p. Where the segment misses the polygon (some face's line positive all
        along: clipping the segment by the faces leaves nothing), the distance between the
        two convex sets is from an end of the segment to the polygon or from a corner of the
        polygon to the segment. Where it meets the polygon, the depth max_p (c_p + s m_p) is
        convex in s and its least value on [0, 1] is the largest over pairs of faces of
        their own (Helly's theorem on the line: pairwise-meeting intervals share a point)."""
        q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
        shape = np.broadcast_shapes(q0.shape, q1.shape)[:-1]
        q0, q1 = np.broadcast_to(q0, (*shape, 2)).reshape(-1, 2), np.broadcast_to(q1, (*shape, 2)).reshape(-1, 2)
        c = q0 @ self.normals.T - self.offsets  # (S, R)
        m = (q1 - q0) @ self.normals.T
        with np.errstate(divide="ignore", invalid="ignore"):
            cut = -c / m  # where each face's line crosses zero
        s_lo = np.max(np.where(m < 0, cut, 0.0), axis=1, initial=0.0)
        s_hi = np.min(np.where(m > 0, cut, 1.0), axis=1, initial=1.0)
        meets = (s_lo <= s_hi) & np.all((m != 0) | (c <= 0), axis=1)
        out = np.empty(len(c))
        poly = self.polygon(0.0)
        edge_to = np.roll(poly, -1, axis=0)  # the polygon's edges poly -> edge_to
        a, b = q0[~meets, None], q1[~meets, None]
        out[~meets] = np.minimum.reduce(
            [
                np.min(point_segment_distance(a, poly, edge_to), axis=1),
                np.min(point_segment_distance(b, poly, edge_to), axis=1),
                np.min(point_segment_distance(poly, a, b), axis=1),  # its corners to the segment
            ]
        )
        if meets.any():
            cp, mp = c[meets][:, :, None], m[meets][:, :, None]  # face p against face q: (H, R, R)
            cq, mq = c[meets][:, None, :], m[meets][:, None, :]
            with np.errstate(divide="ignore", invalid="ignore"):
                s = np.clip(np.nan_to_num((cq - cp) / (mp - mq), nan=0.0, posinf=1.0, neginf=0.0), 0.0, 1.0)
            pair = np.minimum.reduce(
                [np.maximum(cp, cq), np.maximum(cp + mp, cq + mq), np.maximum(cp + s * mp, cq + s * mq)]
            )
            out[meets] = np.minimum(pair.max(axis=(1, 2)), 0.0)
        return out.reshape(shape)


DISC_FACES = 16
"""Sides of the polygon round a disc that the planner keeps the team out of: its corners lie
1/cos(pi/16) - 1 = 2% of the radius out, 16 binaries a robot and sample."""


@dataclass(frozen=True)
class Disc(Obstacle):
    """A disc of `radius` round `middle` at t = 0, moving at `velocity`. Its half-planes
    (what the planner sees, and how it is drawn) are the regular DISC_FACES-gon round it;
    its distances are the disc's own, exactly."""

    middle: np.ndarray
    radius: float

    @staticmethod
    def around(centre: np.ndarray, radius: float, velocity: np.ndarray | None = None) -> Disc:
        c = np.asarray(centre, float).reshape(2)
        if not (np.all(np.isfinite(c)) and np.isfinite(radius) and radius > 0.0):
            raise ObstacleError(f"a disc needs a finite centre and a radius > 0, got {radius!r}")
        angles = 2.0 * np.pi * np.arange(DISC_FACES) / DISC_FACES
        normals = np.stack([np.cos(angles), np.sin(angles)], axis=1)
        v = np.zeros(2) if velocity is None else np.asarray(velocity, float)
        return Disc(normals, normals @ c + radius, v, c, float(radius))

    def as_dict(self) -> dict[str, list]:
        return {"centre": self.middle.tolist(), "radius": self.radius, "velocity": self.velocity.tolist()}

    def translated(self, delta: np.ndarray) -> Disc:
        return Disc.around(self.middle + np.asarray(delta, float), self.radius, self.velocity)

    def centre(self, t: float) -> np.ndarray:
        return self.middle + self.velocity * t

    def signed_distance(self, points: np.ndarray, t: float) -> np.ndarray:
        return np.linalg.norm(np.asarray(points, float) - self.centre(t), axis=-1) - self.radius

    def swept_signed_distance(self, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
        """The least signed distance to the disc at t = 0 along the segments q0 -> q1."""
        return point_segment_distance(self.middle, np.asarray(q0, float), np.asarray(q1, float)) - self.radius


def point_segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points to the segments a -> b, broadcast over their leading axes."""
    return np.linalg.norm(points - segment_feet(points, a, b), axis=-1)


def segment_feet(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The points of the segments a -> b nearest to points, broadcast over leading axes."""
    ab = b - a
    s = np.clip(np.sum((points - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-300), 0.0, 1.0)
    return a + s[..., None] * ab


def nearest_point(poly: np.ndarray, point: np.ndarray) -> np.ndarray:
    """The point of a convex polygon (P, 2), counter-clockwise, nearest to `point`."""
    a, b = poly, np.roll(poly, -1, axis=0)
    edge_normals = np.stack([(b - a)[:, 1], -(b - a)[:, 0]], axis=1)
    if np.all(np.sum(edge_normals * (point - a), axis=1) <= 0.0):
        return np.asarray(point, float)  # inside
    feet = segment_feet(np.asarray(point, float), a, b)
    return feet[np.argmin(np.linalg.norm(point - feet, axis=1))]


def clip_polygon(poly: np.ndarray, a: np.ndarray, r: float) -> np.ndarray:
    """Sutherland-Hodgman: the part of a convex polygon with a . p <= r."""
    if len(poly) == 0:
        return poly
    out = []
    vals = poly @ a - r
    for k in range(len(poly)):
        p, q, fp, fq = poly[k], poly[(k + 1) % len(poly)], vals[k], vals[(k + 1) % len(poly)]
        if fp <= 0:
            out.append(p)
        if fp * fq < 0:
            out.append(p + (q - p) * fp / (fp - fq))
    return np.array(out).reshape(-1, 2)


def clearance(obstacles: list[Obstacle], positions: np.ndarray, times: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Distance from each robot's disc to the nearest obstacle over time.

    positions (K, Na, 2) at times (K,), radii (Na,) -> (K, Na); +inf with no obstacles;
    negative means the disc overlaps an obstacle.
    """
    out = np.full(positions.shape[:2], np.inf)
    for obstacle in obstacles:
        if np.allclose(obstacle.velocity, 0.0):
            d = obstacle.signed_distance(positions, 0.0)
        else:
            d = np.stack([obstacle.signed_distance(p, t) for p, t in zip(positions, times, strict=True)])
        out = np.minimum(out, d)
    assert out.shape == positions.shape[:2] == (len(times), len(radii)), (out.shape, positions.shape)
    return out - radii[None, :]


def swept_clearance(
    obstacles: list[Obstacle], positions: np.ndarray, times: np.ndarray, radii: np.ndarray
) -> np.ndarray:
    """The least distance from each robot's disc to any obstacle over a whole motion, in
    continuous time: positions (K, Na, 2) at times (K,), each robot moving straight
    between them -> (Na,); +inf with no obstacles; negative means an overlap, that deep.

    The positions alone miss what happens between them: an obstacle at 40 m/s crosses a
    0.3 m disc within one 0.05 s substep. Seen from an obstacle, which translates at a
    constant velocity, a robot moving straight between two samples moves straight too, so
    each interval is one segment against the obstacle's polygon at t = 0
    (`Obstacle.swept_signed_distance`). A robot's path between its dense samples is taken
    as the chord: off the arc by at most |v| |omega| dt^2 / 8 (1 mm at 2 m/s, 2 rad/s and
    0.05 s)."""
    out = np.full(positions.shape[1], np.inf)
    for obstacle in obstacles:
        q = positions - np.asarray(times, float)[:, None, None] * obstacle.velocity
        ends = (q[:-1], q[1:]) if len(q) > 1 else (q, q)  # one sample: a segment of length 0
        out = np.minimum(out, obstacle.swept_signed_distance(*ends).min(axis=0))
    return out - radii
