"""One row of `formation-sim compare` (issue 24): what a controller's run came to, from its log.

Pure functions of the arrays of `sim.log.log_arrays` (a written log.npz holds the same), so
every number in the table can be recomputed from the files. Over the K logged samples and
Na robots, with e_i(k) = p_i(k) - place_i(k):

- tracking_rms, tracking_final (m): sqrt(mean over k, i of |e_i|^2); max over i of |e_i| at
  the last sample.
- formation_rms, formation_final (m): the same over the formation's edges of
  |e_i - e_j| (the final one as `sim.log.formation_error`).
- min_clearance, min_separation (m): least disc-to-obstacle and disc-to-disc distance over
  the dense states (None: no obstacle / one robot).
- effort (N^2 m^2 s): sum over k, i of |u_i(k)|^2 T.
- saturated_pct: % of robot-samples with a torque at its limit (within 0.01%).
- fallback_steps: robot-samples on the fallback law.
- control_ms: the controller's time for the team at one sample, median (the one
  column that depends on the machine).
"""

from __future__ import annotations

from typing import Any

import numpy as np

COLUMNS = (
    "tracking_rms",
    "tracking_final",
    "formation_rms",
    "formation_final",
    "min_clearance",
    "min_separation",
    "effort",
    "saturated_pct",
    "fallback_steps",
    "control_ms",
)
SATURATED = 1.0 - 1e-4
"""|u_j| / u_j,max at or above this counts as saturated: the baselines clip to the limit, the
paper's SDP meets its bound (27e) to the solver's accuracy (1e-5 of the limit, measured)."""


def edge_errors(position_error: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """|e_i - e_j| for each edge, (K, E), from position errors (K, Na, 2) and edges (E, 2)."""
    if len(edges) == 0:
        return np.zeros((len(position_error), 0))
    return np.linalg.norm(position_error[:, edges[:, 0]] - position_error[:, edges[:, 1]], axis=-1)


def least(values: np.ndarray) -> float | None:
    low = float(np.min(values)) if values.size else np.inf
    return low if np.isfinite(low) else None


def comparison_row(log: dict[str, Any]) -> dict[str, float | int | None]:
    """The table's numbers for one run (see the module docstring)."""
    t = np.asarray(log["t"])
    if len(t) == 0:
        raise ValueError("no samples to compare: the run took no step")
    period = float(t[1] - t[0]) if len(t) > 1 else float(log["dense_t"][-1] - t[0])
    error = log["state"][:, :, :2] - log["reference"][:, :, :2]
    track = np.linalg.norm(error, axis=-1)
    formation = edge_errors(error, np.asarray(log["formation_edges"], dtype=int).reshape(-1, 2))
    u, u_max = log["input"], log["u_max"]
    return {
        "tracking_rms": float(np.sqrt(np.mean(track**2))),
        "tracking_final": float(track[-1].max()),
        "formation_rms": float(np.sqrt(np.mean(formation**2))) if formation.size else 0.0,
        "formation_final": float(formation[-1].max()) if formation.size else 0.0,
        "min_clearance": least(log["clearance"]),
        "min_separation": least(log["separation"]),
        "effort": float(np.sum(u**2) * period),
        "saturated_pct": float(100.0 * np.mean(np.any(np.abs(u) >= SATURATED * u_max, axis=-1))),
        "fallback_steps": int(np.sum(log["fallback"])),
        "control_ms": float(1e3 * np.median(log["control_time"])),
    }
