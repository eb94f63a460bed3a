"""The paper's Figures 1-4 redrawn from our runs, in the paper's layout and axis ranges,
and a page that sets what the paper's text and tick labels say beside what ours show
(issue 25). An I/O edge of the package, used by `formation-sim figures` only.

Both examples run with `plant = "euler"`: the paper's figures show its discrete model (4)
(its u2 does not alternate sign at every sample, as it does against the continuous plant).
And without the team layer (`keep_apart`), which the paper does not have: it predicts on
the continuous model (1), and against the Euler plant it once held Example 2's robot 3 back
into a swing that left it 3 m off its place at 14 s (0.03 m without it). The page gives the
least separation of the robots, so a run where they touch would show it.
"""

from __future__ import annotations

import html
from dataclasses import replace
from pathlib import Path

import numpy as np

from formation_sim.plots import COLOURS, MARKERS, _draw_obstacle, draw_snapshot
from sim.log import formation_error, sign_changes
from sim.obstacles import Obstacle

PAPER_FIGURE3_TICKS = ((-1.0, 2.0), (-0.4, 0.4), (-0.2, 0.6))
"""The value ranges of Figure 3's three panels' tick labels, as the paper's text has them
(it does not say which panel is which robot's)."""


def paper_runs(duration: float | None = None) -> dict[str, tuple[dict[str, np.ndarray], list[Obstacle]]]:
    """Example 1 and Example 2 (the `_paper` reading) on the Euler plant: their logs and
    obstacle sets."""
    from sim.log import log_arrays
    from sim.scenario_file import find_scenario, load_scenario
    from sim.simulation import Simulation

    out = {}
    for name in ("example1", "example2_paper"):
        sc = load_scenario(find_scenario(name))
        sc = replace(sc, plant="euler", controller=replace(sc.controller, keep_apart=False))
        with Simulation(sc) as sim:
            sim.run(duration)
            out[name] = (log_arrays(sim), list(sim.obstacles))
    return out


def comparison(runs: dict[str, tuple[dict[str, np.ndarray], list[Obstacle]]]) -> list[tuple[str, str, str]]:
    """(figure, what the paper says or shows, what ours shows), each measured on the logs."""
    ex1, _ = runs["example1"]
    ex2, _ = runs["example2_paper"]
    rows = []
    y1 = ex1["dense_state"][..., 1]
    edges = tuple(map(tuple, ex1["formation_edges"]))
    shape_error = formation_error(ex1["state"][-1][:, :2], ex1["reference"][-1][:, :2], edges)
    rows.append(
        (
            "1, 2",
            "The team dips below y = 0 to pass the strip -1.5 <= x <= 1, y >= 0, keeps its "
            "formation and rejoins the line; plotted over y in [-2.5, 2] (its x axis, [-10, 60], "
            "cannot hold x_d = t - 50 over the 80 s: that spans [-50, 30]).",
            f"Lowest robot y {y1.min():.2f} m; least clearance {ex1['clearance'].min():.3f} m; least separation "
            f"of two robots {ex1['separation'].min():.3f} m; "
            f"at t = {ex1['t'][-1]:.0f} s the formation error is "
            f"{shape_error:.3f} m "
            f"and x spans [{ex1['dense_state'][..., 0].min():.1f}, {ex1['dense_state'][..., 0].max():.1f}] m.",
        )
    )
    u = ex1["input"]
    ranges = "; ".join(
        f"robot {i + 1}: u1 [{u[1:, i, 0].min():.2f}, {u[1:, i, 0].max():.2f}], "
        f"u2 [{u[1:, i, 1].min():.2f}, {u[1:, i, 1].max():.2f}]"
        for i in range(u.shape[1])
    )
    ticks = ", ".join(f"[{lo:g}, {hi:g}]" for lo, hi in PAPER_FIGURE3_TICKS)
    rows.append(
        (
            "3",
            f"Inputs within +-2 and +-1 N m; the three panels' tick labels span {ticks} N m.",
            f"Largest |u1| {np.abs(u[..., 0]).max():.2f}, |u2| {np.abs(u[..., 1]).max():.2f} N m "
            f"(first sample included). After the first sample, {ranges}. u2 sign changes in the "
            f"first 30 samples (beyond 1e-3 N m): {sign_changes(u[:30, :, 1])}.",
        )
    )
    t2, v2, y2 = ex2["t"], ex2["state"][..., 3], ex2["dense_state"][..., 1]
    back = t2[np.any(v2 < -1e-3, axis=1)]
    backing = f"from {back.min():.1f} to {back.max():.1f} s" if len(back) else "never"
    fallback = int(ex2["fallback"].sum())
    rest = t2[np.abs(ex2["reference"][:, 0, 3]) < 0.02]
    waits = f"waits at rest from {rest.min():.1f} to {rest.max():.1f} s" if len(rest) else "never waits at rest"
    cross = t2[np.flatnonzero(ex2["state"][:, 0, 0] > 0.5)[:1]]
    passes = f"t = {cross[0]:.1f} s" if len(cross) else "no time in the run"
    rows.append(
        (
            "4",
            "The robots meet the box at t = 26 s, move forward and backward within [26, 32] s "
            "to let it pass, and carry on; the figure's y range is [-2, 2].",
            f"The team {waits}; a robot reverses {backing}; robot 1 passes x = 0.5 at "
            f"{passes}, its reference shifted up by at most {ex2['reference'][:, 0, 1].max():.2f} m; robot y within "
            f"[{y2.min():.2f}, {y2.max():.2f}] m; least clearance {ex2['clearance'].min():.3f} m; least "
            f"separation {ex2['separation'].min():.3f} m; "
            f"{fallback} of {ex2['fallback'].size} robot-steps on the fallback law.",
        )
    )
    return rows


def write_figures(runs: dict[str, tuple[dict[str, np.ndarray], list[Obstacle]]], out: Path) -> list[Path]:
    """fig1.png-fig4.png and figures.html in `out`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written: list[Path] = []

    def save(fig, name: str) -> None:
        fig.tight_layout()
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        written.append(out / name)

    log, obstacles = runs["example1"]
    t, state, dense, u = log["t"], log["state"], log["dense_state"], log["input"]
    n = state.shape[1]
    # The paper's y ranges; its x axes ([-10, 60] and [20, 45]) cannot hold x_d = t - 50 over
    # t in [0, 80] s, which spans [-50, 30]: ours are the run's, and its last 25 m.
    x_end = float(dense[..., 0].max())
    for name, xlim, ylim, title in (
        ("fig1.png", (float(dense[..., 0].min()) - 2.0, x_end + 2.0), (-2.5, 2.0), "Figure 1: position trajectories"),
        ("fig2.png", (x_end - 25.0, x_end), (-1.5, 1.5), "Figure 2: the three-robot formation"),
    ):
        fig, ax = plt.subplots(figsize=(9, 3.6))
        for o in obstacles:
            _draw_obstacle(ax, o, 0.0)
        for i in range(n):
            c = COLOURS[i % len(COLOURS)]
            ax.plot(dense[:, i, 0], dense[:, i, 1], color=c, lw=0.8)
            ax.plot(
                state[:, i, 0],
                state[:, i, 1],
                MARKERS[i % len(MARKERS)],
                color=c,
                ms=4,
                mfc="none",
                label=f"robot {i + 1}",
            )
        ax.set(xlim=xlim, ylim=ylim, xlabel="Horizontal position (m)", ylabel="Vertical position (m)", title=title)
        ax.legend(fontsize=8, loc="lower right")
        save(fig, name)

    fig, axes = plt.subplots(n, 1, figsize=(8, 2.2 * n), sharex=True)
    for i, ax in enumerate(np.atleast_1d(axes)):
        ax.step(t, u[:, i, 0], "--", where="post", color="k", lw=0.9, label="u1")
        ax.step(t, u[:, i, 1], "-", where="post", color="tab:blue", lw=0.9, label="u2")
        if i < len(PAPER_FIGURE3_TICKS):
            ax.axhspan(*PAPER_FIGURE3_TICKS[i], color="0.9", zorder=0, label="paper's tick range")
        ax.set(xlim=(0.0, 80.0), ylabel=f"robot {i + 1} (N m)")
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].legend(fontsize=7, ncol=3)
    np.atleast_1d(axes)[-1].set_xlabel("Time (s)")
    fig.suptitle("Figure 3: control inputs (u1 --, u2 -)")
    save(fig, "fig3.png")

    log, obstacles = runs["example2_paper"]
    t, state = log["t"], log["state"]
    times = np.linspace(26.0, 47.0, 8)
    fig, axes = plt.subplots(2, 4, figsize=(13, 5.5), sharex=True, sharey=True)
    for ax, tt in zip(axes.ravel(), times, strict=True):
        k = int(np.argmin(np.abs(t - tt)))
        draw_snapshot(ax, state, t, k, obstacles, 6)
        ax.set(title=f"t = {t[k]:.1f} s", xlim=(-8.0, 8.0), ylim=(-2.0, 2.0))
        ax.grid(alpha=0.3)
    fig.suptitle("Figure 4: the robots and the moving obstacle")
    save(fig, "fig4.png")

    rows = "".join(
        f"<tr><td>{html.escape(f)}</td><td>{html.escape(paper)}</td><td>{html.escape(ours)}</td></tr>"
        for f, paper, ours in comparison(runs)
    )
    images = "".join(f'<p><img src="{p.name}" alt="{p.stem}"></p>' for p in written)
    page = out / "figures.html"
    page.write_text(
        "<!doctype html><meta charset=utf-8><title>The paper's figures, and ours</title>"
        "<style>body{font-family:sans-serif;max-width:70em;margin:auto}td{vertical-align:top;"
        "padding:.3em;border-top:1px solid #ccc}img{max-width:100%}</style>"
        "<h1>The paper's figures, and ours</h1><p>Both examples on the Euler plant (the paper's "
        "model (4)) and without the team layer, as the paper has them; Example 2 in the reading "
        "of <code>example2_paper.toml</code> (the paper's MILP, plans within 1 m of the line).</p>"
        f"<table><tr><th>Figure</th><th>The paper</th><th>Ours</th></tr>{rows}</table>{images}",
        encoding="utf-8",
    )
    written.append(page)
    return written
