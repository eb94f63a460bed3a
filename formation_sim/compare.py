"""`formation-sim compare`: one scenario under several controllers, side by side (issue 24).

Each controller (`sim.controllers.CONTROLLERS`) runs the same scenario with the same robots:
the same seed, so the same drawn parameter errors, and with `corners` also at the four
corners of the uncertainty box (every robot's dbeta_j = +-dbeta_j,max). Each run's log.npz
and summary.json are written under OUT/<case>/<controller>/; the table
(`sim.comparison`, recomputable from those logs) as compare.csv, compare.md and, with
the overlaid plots of the first case, compare.html. An I/O edge of the package.
"""

from __future__ import annotations

import base64
import csv
import html
import io
import itertools
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from formation_sim.files import save_npz_atomic, write_atomic
from formation_sim.plots import COLOURS
from session.session import Session
from sim.comparison import COLUMNS, comparison_row, edge_errors
from sim.controllers import CONTROLLERS
from sim.log import log_arrays, summary, summary_json
from sim.scenario import Scenario

CORNERS = tuple(itertools.product((1.0, -1.0), repeat=2))
"""(dbeta1, dbeta2) / dbeta_max at the box's corners."""
HEADINGS = {
    "tracking_rms": "tracking RMS (m)",
    "tracking_final": "tracking, last sample (m)",
    "formation_rms": "formation RMS (m)",
    "formation_final": "formation, last sample (m)",
    "min_clearance": "least clearance (m)",
    "min_separation": "least separation (m)",
    "effort": "effort sum u^2 T",
    "saturated_pct": "saturated (% samples)",
    "fallback_steps": "fallback (robot-steps)",
    "control_ms": "control (ms/step)",
}


@dataclass(frozen=True)
class ComparedRun:
    case: str
    """"scenario" (its own parameter errors, given or drawn from its seed) or "corner+-" (dbeta signs)."""
    controller: str
    folder: Path
    row: dict[str, float | int | None]
    log: dict[str, np.ndarray]
    collided: bool


def cases_names() -> list[tuple[str, tuple[float, float] | None]]:
    """Each case's name and its corner's signs (None: the scenario's own errors)."""
    return [("scenario", None)] + [("corner" + "".join("+" if s > 0 else "-" for s in c), c) for c in CORNERS]


def cases(scenario: Scenario, corners: bool) -> list[tuple[str, Scenario]]:
    out = []
    for name, signs in cases_names() if corners else cases_names()[:1]:
        errors = scenario.param_error if signs is None else np.tile(np.array(signs), (scenario.n_robots, 1))
        out.append((name, replace(scenario, param_error=errors)))
    return out


RUN_FILES = ("log.npz", "summary.json")
"""What compare writes in each run's folder."""


def earlier_runs(out: Path) -> set[tuple[str, str]]:
    """The (case, controller) runs an earlier compare's table in `out` lists (none without one)."""
    try:
        with open(out / "compare.csv", newline="") as f:
            return {(row["case"], row["controller"]) for row in csv.DictReader(f) if "case" in row}
    except (OSError, csv.Error, KeyError):
        return set()


def remove_earlier_runs(out: Path, listed: set[tuple[str, str]], keep: set[tuple[str, str]]) -> list[str]:
    """Remove the runs an earlier compare's table listed (`earlier_runs`) that this one does
    not make: their files (RUN_FILES) in OUT/<case>/<controller>/, for compare's own case
    and controller names only, and the folders they leave empty. Called once this compare's
    tables are written: a rerun with fewer controllers or without --corners once left the
    old runs beside tables that did not list them, and an interrupted one, removing them
    first, left the old tables listing runs that were gone. Nothing else in `out` is
    touched. Returns "case/controller" of each run removed."""
    names = {name for name, _ in cases_names()}
    removed = []
    for case, kind in sorted(listed - keep):
        folder = out / case / kind
        if case not in names or kind not in CONTROLLERS or not any((folder / f).is_file() for f in RUN_FILES):
            continue
        for f in RUN_FILES:
            (folder / f).unlink(missing_ok=True)
        for empty in (folder, folder.parent):
            if empty.is_dir() and not any(empty.iterdir()):
                empty.rmdir()
        removed.append(f"{case}/{kind}")
    return removed


def compare(
    scenario: Scenario, controllers: list[str], out: Path, corners: bool = False, duration: float | None = None
) -> tuple[list[ComparedRun], list[str]]:
    """Run every case with every controller and write each run's files and the tables.
    Also returns the earlier runs removed from `out` (remove_earlier_runs)."""
    every = [(case, sc, kind) for case, sc in cases(scenario, corners) for kind in controllers]
    for case, _, kind in every:  # all of them first: an unwritable one (OSError) before any run
        (out / case / kind).mkdir(parents=True, exist_ok=True)
    listed = earlier_runs(out)
    runs = []
    for case, sc, kind in every:
        folder = out / case / kind
        start = time.perf_counter()
        with Session(replace(sc, controller=replace(sc.controller, kind=kind))) as run:
            run.run(duration)
            log, info = log_arrays(run.sim), summary(run.sim, time.perf_counter() - start)
        save_npz_atomic(folder / "log.npz", log)
        write_atomic(folder / "summary.json", summary_json(info))
        collided = bool(info["metrics"]["collided"])
        runs.append(ComparedRun(case, kind, folder, comparison_row(log), log, collided))
    write_tables(runs, out)
    write_page(scenario.name, runs, out)
    return runs, remove_earlier_runs(out, listed, {(case, kind) for case, _, kind in every})


def cell(value: float | int | None) -> str:
    if value is None:
        return "-"
    return str(value) if isinstance(value, int) else f"{value:.4g}"


def write_tables(runs: list[ComparedRun], out: Path) -> None:
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(["case", "controller", *COLUMNS])
    for r in runs:  # full precision: the test recomputes them
        writer.writerow([r.case, r.controller, *("" if r.row[c] is None else repr(r.row[c]) for c in COLUMNS)])
    write_atomic(out / "compare.csv", buffer.getvalue())
    write_atomic(out / "compare.md", markdown_table(runs))


def markdown_table(runs: list[ComparedRun]) -> str:
    lines = [
        "| case | controller | " + " | ".join(HEADINGS[c] for c in COLUMNS) + " |",
        "|---|---|" + "---:|" * len(COLUMNS),
    ]
    lines += [f"| {r.case} | {r.controller} | " + " | ".join(cell(r.row[c]) for c in COLUMNS) + " |" for r in runs]
    return "\n".join(lines) + "\n"


def overlaid_plots(runs: list[ComparedRun]) -> bytes:
    """The first case's runs over time: worst tracking error, worst formation error and the
    largest torque ratio of the team, one line per controller (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    first = [r for r in runs if r.case == runs[0].case]
    for n, r in enumerate(first):
        log = r.log
        error = log["state"][:, :, :2] - log["reference"][:, :, :2]
        edges = np.asarray(log["formation_edges"], dtype=int).reshape(-1, 2)
        formation = edge_errors(error, edges)
        colour = COLOURS[n % len(COLOURS)]
        axes[0].plot(log["t"], np.linalg.norm(error, axis=-1).max(axis=1), color=colour, label=r.controller)
        axes[1].plot(log["t"], formation.max(axis=1) if formation.size else 0 * log["t"], color=colour)
        axes[2].plot(log["t"], np.abs(log["input"] / log["u_max"]).max(axis=(1, 2)), color=colour)
    axes[0].set_ylabel("tracking error (m)\nworst robot")
    axes[1].set_ylabel("formation error (m)\nworst edge")
    axes[2].set_ylabel("|u| / u_max\nlargest")
    axes[2].set_xlabel("t (s)")
    axes[0].legend()
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    png = io.BytesIO()
    fig.savefig(png, format="png", dpi=90)
    plt.close(fig)
    return png.getvalue()


def write_page(name: str, runs: list[ComparedRun], out: Path) -> None:
    """compare.html, one self-contained page: the table and the overlaid plots."""
    png = overlaid_plots(runs)
    write_atomic(out / "compare.png", png)
    head = "".join(f"<th>{html.escape(h)}</th>" for h in ["case", "controller", *(HEADINGS[c] for c in COLUMNS)])
    rows = "".join(
        "<tr>"
        + "".join(f"<td>{html.escape(v)}</td>" for v in [r.case, r.controller, *(cell(r.row[c]) for c in COLUMNS)])
        + "</tr>"
        for r in runs
    )
    collided = [f"{r.case}/{r.controller}" for r in runs if r.collided]
    warning = f"<p><b>Collision</b> in {html.escape(', '.join(collided))}</p>" if collided else ""
    page = (
        f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(name)}: controllers compared</title>"
        "<style>body{font-family:sans-serif;margin:2em}td,th{padding:2px 8px;border-bottom:1px solid #ccc;"
        "text-align:right}</style></head><body>"
        f"<h1>{html.escape(name)}: controllers compared</h1>{warning}<table><tr>{head}</tr>{rows}</table>"
        f"<h2>Over time ({html.escape(runs[0].case)})</h2>"
        f"<img alt='tracking, formation error and torque over time' src='data:image/png;base64,"
        f"{base64.b64encode(png).decode()}'></body></html>"
    )
    write_atomic(out / "compare.html", page)
