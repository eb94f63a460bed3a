"""Independent collision checks for tests: straight from the half-plane definition (7)."""

import numpy as np

ANGLES = np.linspace(0, 2 * np.pi, 32, endpoint=False)


def disc_outside(obstacle, centres: np.ndarray, times: np.ndarray, radius: np.ndarray) -> bool:
    """True when every disc (centre (K, Na, 2) at times (K,), radius (Na,)) lies outside the
    obstacle: each of 32 points on its rim and its centre violates some half-plane."""
    ring = np.stack([np.cos(ANGLES), np.sin(ANGLES)], axis=1)  # (32, 2)
    pts = np.concatenate([centres[..., None, :], centres[..., None, :] + radius[None, :, None, None] * ring], axis=-2)
    offsets = obstacle.offsets[None, :] + (obstacle.normals @ obstacle.velocity)[None, :] * times[:, None]  # (K, R)
    values = np.einsum("knpi,ri->knpr", pts, obstacle.normals) - offsets[:, None, None, :]
    return bool(np.all(np.max(values, axis=-1) > 0))
