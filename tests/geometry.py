"""Independent collision checks for tests: straight from the half-plane definition (7)."""

import numpy as np

ANGLES = np.linspace(0, 2 * np.pi, 32, endpoint=False)


def disc_outside(obstacle, centres: np.ndarray, times: np.ndarray, radius: np.ndarray, step: float = 0.01) -> bool:
    """True when every disc (centre (K, Na, 2) at times (K,), radius (Na,)) lies outside the
    obstacle all the time, the centres moving straight between samples: each of 32 points
    on its rim and its centre violates some half-plane. Between samples the motion relative
    to the obstacle is cut into pieces of at most `step` metres, so that an obstacle
    crossing a disc between two samples is seen too."""
    rel = centres - times[:, None, None] * obstacle.velocity  # seen from the obstacle, at rest as at t = 0
    pieces = np.ceil(np.max(np.linalg.norm(np.diff(rel, axis=0), axis=-1), axis=-1, initial=0.0) / step)
    fine = [
        rel[j] + (np.arange(n) / n)[:, None, None] * (rel[j + 1] - rel[j]) for j, n in enumerate(np.maximum(pieces, 1))
    ]
    rel = np.concatenate([*fine, rel[-1:]])
    ring = np.stack([np.cos(ANGLES), np.sin(ANGLES)], axis=1)  # (32, 2)
    pts = np.concatenate([rel[..., None, :], rel[..., None, :] + radius[None, :, None, None] * ring], axis=-2)
    values = np.einsum("knpi,ri->knpr", pts, obstacle.normals) - obstacle.offsets
    return bool(np.all(np.max(values, axis=-1) > 0))
