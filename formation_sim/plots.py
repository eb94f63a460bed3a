"""PNG figures in the manner of the paper's Figures 1-3 (and 4 for moving obstacles).

Takes the arrays of `log.log_arrays` and writes files: an I/O edge of the package,
used by the command line only. matplotlib is imported lazily, with the Agg backend.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sim.log import formation_error
from sim.obstacles import Obstacle

COLOURS = [
    "tab:red",
    "tab:blue",
    "tab:green",
    "tab:orange",
    "tab:purple",
    "tab:brown",
    "tab:pink",
    "tab:olive",
    "tab:cyan",
    "tab:gray",
]
MARKERS = ["+", "^", "o", "s", "x", "d", "v", "*", "<", ">"]


def _draw_obstacle(ax, obstacle: Obstacle, t: float, alpha: float = 0.35, edge: str = "k") -> None:
    from matplotlib.patches import Polygon

    poly = obstacle.finite_polygon(t)
    ax.add_patch(Polygon(poly, closed=True, facecolor="0.4", edgecolor=edge, alpha=alpha, lw=0.8))


def draw_snapshot(ax, state: np.ndarray, t: np.ndarray, k: int, obstacles: list[Obstacle], ms: float) -> None:
    """One panel of a Figure 4: the obstacles and each robot (its track so far) at sample k."""
    for o in obstacles:
        _draw_obstacle(ax, o, float(t[k]), 0.6)
    for i in range(state.shape[1]):
        c = COLOURS[i % len(COLOURS)]
        ax.plot(state[: k + 1, i, 0], state[: k + 1, i, 1], color=c, lw=0.8)
        ax.plot(state[k, i, 0], state[k, i, 1], MARKERS[i % len(MARKERS)], color=c, ms=ms)


def obstacle_times(obstacle: Obstacle, t: np.ndarray, t_close: float) -> list[tuple[float, float]]:
    """When to draw an obstacle on a whole-run figure, as (time, opacity): a static one once;
    a moving one faintly along its path (its swept region) and solidly at t_close, the
    team's closest approach, never only where it was at t = 0."""
    if not np.any(obstacle.velocity != 0):
        return [(float(t[0]), 0.35)]
    return [(float(tt), 0.06) for tt in np.linspace(t[0], t[-1], 24)] + [(t_close, 0.45)]


def write_plots(
    log: dict[str, np.ndarray],
    obstacles: list[Obstacle],
    edges: tuple[tuple[int, int], ...],
    u_max: np.ndarray,
    out: Path,
) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, state, ref, u = log["t"], log["state"], log["reference"], log["input"]
    dense = log["dense_state"]
    n = state.shape[1]
    xs, ys = dense[..., 0], dense[..., 1]
    pad = 3.0
    xlim = (xs.min() - pad, xs.max() + pad)
    y_lo, y_hi = min(ys.min(), ref[..., 1].min()) - pad, max(ys.max(), ref[..., 1].max()) + pad
    centre, half = 0.5 * (y_lo + y_hi), max(0.5 * (y_hi - y_lo), 0.08 * (xlim[1] - xlim[0]))
    ylim = (centre - half, centre + half)
    moving = [o for o in obstacles if np.any(o.velocity != 0)]
    written = []

    def finish(fig, ax, name: str) -> None:
        ax.set_xlim(*xlim)
        ax.set_ylim(*ylim)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize=8)
        fig.tight_layout()
        path = out / name
        fig.savefig(path, dpi=120, bbox_inches="tight")
        plt.close(fig)
        written.append(path)

    clear = log["clearance"].min(axis=1) if len(t) else np.zeros(0)
    t_close = float(t[int(np.argmin(clear))]) if len(t) else 0.0

    # Figure 1: position trajectories, a marker at every moving-horizon update.
    fig, ax = plt.subplots(figsize=(11, 4.5))
    for o in obstacles:
        for tt, alpha in obstacle_times(o, t, t_close):
            _draw_obstacle(ax, o, tt, alpha, edge="k" if alpha > 0.1 else "none")
        if np.any(o.velocity != 0):
            ax.annotate(f"at {t_close:.0f} s", o.centre(t_close), fontsize=7, ha="center")
    orig = log.get("original_reference")
    if orig is not None and len(orig):
        ax.plot(orig[:, 0], orig[:, 1], "k:", lw=0.8, label="original reference")
    ax.plot(ref[:, 0, 0], ref[:, 0, 1], "k--", lw=0.8, label="reference followed (leader)")
    for i in range(n):
        c = COLOURS[i % len(COLOURS)]
        ax.plot(xs[:, i], ys[:, i], color=c, lw=1.0)
        ax.plot(
            state[:, i, 0], state[:, i, 1], MARKERS[i % len(MARKERS)], color=c, ms=4, mfc="none", label=f"robot {i + 1}"
        )
    ax.set_title("Position trajectories (paper Figure 1)")
    finish(fig, ax, "positions.png")

    # Figure 2: the team's shape at a few instants, moving obstacles where they were then.
    fig, ax = plt.subplots(figsize=(11, 4.5))
    snaps = np.linspace(0, len(t) - 1, 9).astype(int)
    for o in obstacles:
        if np.any(o.velocity != 0):
            for k in snaps:
                _draw_obstacle(ax, o, float(t[k]), 0.15)
                ax.annotate(f"{t[k]:.0f} s", o.centre(float(t[k])), fontsize=6, ha="center", color="0.3")
        else:
            _draw_obstacle(ax, o, float(t[0]), 0.25)
    for k in snaps:
        for i, j in edges:
            ax.plot(state[k, [i, j], 0], state[k, [i, j], 1], color="0.5", lw=0.8)
        for i in range(n):
            ax.plot(
                state[k, i, 0],
                state[k, i, 1],
                MARKERS[i % len(MARKERS)],
                color=COLOURS[i % len(COLOURS)],
                ms=6,
                mfc="none",
                label=f"robot {i + 1}" if k == snaps[0] else None,
            )
        ax.annotate(
            f"{t[k]:.0f} s", state[k, 0, :2], textcoords="offset points", xytext=(0, 8), fontsize=7, ha="center"
        )
    ax.set_title("The formation at a few instants (paper Figure 2)")
    finish(fig, ax, "formation.png")

    # Figure 3: torques against their limits.
    fig, axes = plt.subplots(2, 1, figsize=(10, 5.5), sharex=True)
    for j, ax in enumerate(axes):
        for i in range(n):
            ax.step(t, u[:, i, j], where="post", color=COLOURS[i % len(COLOURS)], lw=1.0, label=f"robot {i + 1}")
        for s in (-1, 1):
            ax.axhline(s * u_max[j], color="k", ls=":", lw=0.8)
        ax.set_ylabel(f"u{j + 1} (N m)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, ncol=n)
    axes[-1].set_xlabel("t (s)")
    axes[0].set_title("Control inputs and their limits (paper Figure 3)")
    fig.tight_layout()
    fig.savefig(out / "inputs.png", dpi=120)
    plt.close(fig)
    written.append(out / "inputs.png")

    # Errors: how tracking and formation converge.
    fig, ax = plt.subplots(figsize=(10, 3.5))
    track = np.linalg.norm(state[..., :2] - ref[..., :2], axis=-1)
    form = [formation_error(state[k, :, :2], ref[k, :, :2], edges) for k in range(len(t))]
    for i in range(n):
        ax.semilogy(
            t, np.maximum(track[:, i], 1e-6), color=COLOURS[i % len(COLOURS)], lw=1, label=f"|p - place|, robot {i + 1}"
        )
    ax.semilogy(t, np.maximum(form, 1e-6), "k", lw=1.5, label="formation error")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("m")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "errors.png", dpi=120)
    plt.close(fig)
    written.append(out / "errors.png")

    if moving:
        # Figure 4: snapshots of the team around its closest approach to the moving obstacle.
        k_close = int(np.argmin(clear))
        snaps = [int(np.argmin(np.abs(t - tt))) for tt in np.linspace(t_close - 6.0, t_close + 8.0, 8)]
        centre_x = float(state[k_close, 0, 0])
        fig, axes = plt.subplots(2, 4, figsize=(14, 6.5), sharex=True, sharey=True)
        for ax, k in zip(axes.ravel(), snaps, strict=True):
            draw_snapshot(ax, state, t, k, obstacles, 7)
            ax.set_title(f"t = {t[k]:.1f} s", fontsize=9)
            ax.set_aspect("equal")
            ax.grid(alpha=0.3)
        axes[0, 0].set_xlim(centre_x - 9.0, centre_x + 9.0)
        axes[0, 0].set_ylim(float(state[k_close, :, 1].mean()) - 5.0, float(state[k_close, :, 1].mean()) + 5.0)
        fig.suptitle("The team and the moving obstacle around their closest approach (paper Figure 4)")
        fig.tight_layout()
        fig.savefig(out / "moving_obstacle.png", dpi=110)
        plt.close(fig)
        written.append(out / "moving_obstacle.png")
    return written
