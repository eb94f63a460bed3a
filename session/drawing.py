"""What the scene draws, as geometry and colours: pure functions, no viser (`server.viewer`
puts them on screen)."""

from __future__ import annotations

import numpy as np

from sim.obstacles import Obstacle

COLOURS = np.array(
    [
        [31, 119, 180],
        [44, 160, 44],
        [148, 103, 189],
        [227, 119, 194],
        [23, 190, 207],
        [140, 86, 75],
        [188, 189, 34],
        [0, 0, 160],
        [214, 39, 40],
        [0, 110, 90],
    ]
)
"""Robot colours: none black, grey or orange, which the references and the detour use."""


BODY = np.array([[0.4, 0.0], [0.1, 0.25], [-0.3, 0.25], [-0.3, -0.25], [0.1, -0.25]])
"""The robots' outline (m), pointing along +x; scaled to each robot's radius / 0.3."""


LEGEND = """**In the scene:** robots in their colours with trails; small spheres: their formation
places; rings: collision regions (radius + margin); black line: the reference followed;
grey: the original reference; thick orange: the regenerated detour; grey blocks: obstacles
(drag the gizmo; a red arrow shows where a moving one is in 8 s)."""


def css_colour(i: int) -> str:
    """Robot i's colour for the plots, as CSS ("rgb(np.int64(220), ...)" is not a colour)."""
    r, g, b = (int(c) for c in COLOURS[i % len(COLOURS)])
    return f"rgb({r}, {g}, {b})"


def grip_point(polygon: np.ndarray, towards: np.ndarray) -> np.ndarray:
    """Where an obstacle's gizmo goes: on its visible part nearest `towards` (the team),
    half a metre in from the edge (Example 1's strip once had it 15 m from the path)."""
    a, b = polygon, np.roll(polygon, -1, axis=0)
    ab = b - a
    s = np.clip(np.sum((towards - a) * ab, axis=1) / np.sum(ab * ab, axis=1), 0.0, 1.0)
    edge = a + s[:, None] * ab
    nearest = edge[np.argmin(np.linalg.norm(edge - towards, axis=1))]
    inward = polygon.mean(axis=0) - nearest
    depth = np.linalg.norm(inward)
    return nearest + inward / depth * min(0.5, 0.5 * depth) if depth > 1e-9 else nearest


def translated(a: Obstacle, b: Obstacle) -> bool:
    """Whether b is a moved copy of a (same faces and velocity; only the offsets differ)."""
    same_faces = a.normals.shape == b.normals.shape and np.allclose(a.normals, b.normals)
    return same_faces and np.allclose(a.velocity, b.velocity)


def extrude(polygon: np.ndarray, height: float) -> tuple[np.ndarray, np.ndarray]:
    """A prism over a convex polygon (P, 2) (counter-clockwise): vertices, faces."""
    p = len(polygon)
    vertices = np.concatenate([np.c_[polygon, np.zeros(p)], np.c_[polygon, np.full(p, height)]]).astype(np.float32)
    faces = [[p, p + k, p + k + 1] for k in range(1, p - 1)]  # top
    faces += [[0, k + 1, k] for k in range(1, p - 1)]  # bottom
    for k in range(p):
        n = (k + 1) % p
        faces += [[k, n, p + n], [k, p + n, p + k]]
    return vertices, np.array(faces, dtype=np.uint32)


def heading_wxyz(phi: float) -> tuple[float, float, float, float]:
    return (float(np.cos(phi / 2)), 0.0, 0.0, float(np.sin(phi / 2)))


def ring(radius: float, n: int = 40) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, n + 1)
    pts = np.stack([radius * np.cos(a), radius * np.sin(a), np.full(n + 1, 0.02)], axis=1)
    return np.stack([pts[:-1], pts[1:]], axis=1)


def polyline(points: np.ndarray, z: float = 0.03) -> np.ndarray:
    """(K, 2) -> segments (K-1, 2, 3); a degenerate segment when K < 2."""
    if len(points) < 2:
        points = np.zeros((2, 2)) if len(points) == 0 else np.repeat(points[:1], 2, axis=0)
    p3 = np.c_[points, np.full(len(points), z)]
    return np.stack([p3[:-1], p3[1:]], axis=1)
