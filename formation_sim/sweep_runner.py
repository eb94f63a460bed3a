"""`formation-sim sweep`: runs a study's runs on local processes or a Dask cluster, and
writes what they found. The I/O edge of `sweep` (files, processes, progress bar).

DIR/sweep.json the spec; DIR/runs/NNNNN.toml each run's concrete scenario (replay one with
`formation-sim run DIR/runs/00017.toml --out ...`); DIR/results.jsonl a row per finished run,
appended as runs finish, which is what `--resume` reads to skip them; DIR/runs.csv the table
sorted by run; DIR/report.html with PNG figures beside it.
"""

from __future__ import annotations

import csv
import html as html_text
import io
import json
import math
import multiprocessing
import os
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

from formation_sim.files import write_atomic
from sim.scenario import Scenario, ScenarioError
from sim.scenario_file import parse_scenario, scenario_toml
from sim.sdp import Weights
from sim.sweep import WEIGHT_NAMES, RunRow, SweepSpec, run_outcome, run_scenario


def run_job(scenario_text: str, run: int, seed: int, duration: float | None = None) -> RunRow:
    """One run on a worker: its scenario travels as TOML text (`run_outcome`)."""
    return run_outcome(lambda: parse_scenario(scenario_text), run, seed, duration)


COLUMNS = [name for name in RunRow(0, 0).as_dict() if name != "traceback"]
"""runs.csv's columns: a RunRow's fields, the weights flattened."""


WORST_COLUMNS = [
    "run",
    "seed",
    "controller",
    "min_clearance",
    "collided",
    "hinf_ratio",
    "formation_error",
    "gamma",
    "scenario_file",
]
"""The report's table of the worst runs."""


def _local(jobs: list[tuple[str, int, int, float | None]], workers: int) -> Iterator[RunRow]:
    # Spawned workers: no threads or solver state inherited from this process.
    ctx = multiprocessing.get_context("spawn")
    from formation_sim.quiet import prepare_solvers

    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=prepare_solvers)
    futures = []
    try:
        futures = [pool.submit(run_job, *job) for job in jobs]
        for fut in as_completed(futures):
            yield fut.result()
    finally:
        # Interrupted (Ctrl-C, SIGTERM) or done: no worker outlives the sweep. shutdown alone
        # would wait for the runs under way, so the workers are ended here.
        workers_now = list((pool._processes or {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for p in workers_now:
            p.terminate()
        for p in workers_now:
            p.join(timeout=10)


def _dask(jobs: list[tuple[str, int, int, float | None]], scheduler: Any) -> Iterator[RunRow]:
    """On a Dask cluster: `scheduler` is an address or a distributed.Client / LocalCluster."""
    from distributed import Client
    from distributed import as_completed as dask_completed

    from formation_sim.quiet import prepare_solvers

    client = scheduler if isinstance(scheduler, Client) else Client(scheduler)
    try:
        client.run(prepare_solvers)
        futures = [client.submit(run_job, *job, pure=False) for job in jobs]
        for fut in dask_completed(futures):
            yield fut.result()
    finally:
        if client is not scheduler:
            client.close()


def run_sweep(
    base: Scenario,
    spec: SweepSpec,
    out: Path,
    *,
    workers: int | None = None,
    scheduler: Any = None,
    duration: float | None = None,
    resume: bool = False,
    progress: bool = True,
    runner: Callable[..., Iterable[RunRow]] | None = None,
) -> list[RunRow]:
    out.mkdir(parents=True, exist_ok=True)
    spec_file = out / "sweep.json"
    spec_json = json.dumps({"spec": asdict(spec), "duration": duration, "scenario": base.name}, indent=2)
    results = out / "results.jsonl"
    if resume and spec_file.exists() and _same_study(json.loads(spec_file.read_text()), json.loads(spec_json)) is False:
        raise ScenarioError(f"{out}: a sweep with another spec is there; use another --out or drop --resume")
    if not resume and results.exists():
        raise ScenarioError(f"{out}: holds results already; pass --resume to carry on, or another --out")
    write_atomic(spec_file, spec_json)
    done = {}
    if resume and results.exists():
        for line in results.read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:  # a row torn by an interruption: that run is done again
                continue
            if not (isinstance(row, dict) and isinstance(row.get("run"), int)):
                continue
            try:
                done[row["run"]] = RunRow.of(row)
            except (TypeError, ValueError):  # a row not as written (`{"run": 7}` once crashed --resume): done again
                continue
        # Only whole rows stay, so that what is appended starts on a line of its own.
        write_atomic(results, "".join(json.dumps(r.as_dict(), default=_json_default) + "\n" for r in done.values()))
    (out / "runs").mkdir(exist_ok=True)
    jobs = []
    for run, seed in enumerate(spec.seeds()):
        if run in done:
            continue
        text = scenario_toml(run_scenario(base, spec, run, seed))
        path = out / "runs" / f"{run:05d}.toml"
        write_atomic(path, text)
        jobs.append((text, run, seed, duration))
    workers = workers or os.cpu_count() or 1
    if runner is not None:
        stream = runner(jobs)
    elif scheduler is not None:
        stream = _dask(jobs, scheduler)
    else:
        stream = _local(jobs, workers)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=spec.runs, initial=len(done), unit="run", desc="sweep")
    failures = sum(r.status != "ok" for r in done.values())
    with results.open("a") as f:
        for row in stream:
            row.scenario_file = f"runs/{row.run:05d}.toml"
            f.write(json.dumps(row.as_dict(), default=_json_default) + "\n")
            f.flush()
            done[row.run] = row
            failures += row.status != "ok"
            if bar is not None:
                bar.set_postfix(failures=failures)
                bar.update(1)
    if bar is not None:
        bar.close()
    rows = [done[k] for k in sorted(done)]
    write_table(rows, out / "runs.csv")
    write_report(rows, spec, base, out)
    return rows


def _same_study(old: dict[str, Any], new: dict[str, Any]) -> bool:
    """Resuming may ask for more runs (run n's seed does not depend on how many there are),
    but not for anything else."""
    strip = [{**d, "spec": {k: v for k, v in d["spec"].items() if k != "runs"}} for d in (old, new)]
    return strip[0] == strip[1]


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON")


def write_table(runs: list[RunRow], path: Path) -> None:
    rows = [r.as_dict() for r in runs]
    buf = io.StringIO(newline="")
    writer = csv.DictWriter(buf, fieldnames=COLUMNS, extrasaction="ignore")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: row.get(k, "") if row.get(k) is not None else "" for k in COLUMNS})
    write_atomic(path, buf.getvalue())


def study_numbers(runs: list[RunRow]) -> dict[str, Any]:
    rows = [r.as_dict() for r in runs]
    ok = [r for r in rows if r["status"] == "ok"]

    def values(key: str) -> np.ndarray:
        return np.array([r[key] for r in ok if r.get(key) is not None and not _nan(r[key])], float)

    clear, ratio = values("min_clearance"), values("hinf_ratio")
    return {
        "runs": len(rows),
        "failed": len(rows) - len(ok),
        "collisions": sum(bool(r["collided"]) for r in ok),
        "collision_rate": sum(bool(r["collided"]) for r in ok) / len(ok) if ok else None,
        "worst_clearance": float(clear.min()) if len(clear) else None,
        "worst_clearance_run": min(ok, key=lambda r: r["min_clearance"])["run"] if len(clear) else None,
        "hinf_ratio": (
            {
                "min": float(ratio.min()),
                "median": float(np.median(ratio)),
                "p95": float(np.percentile(ratio, 95)),
                "max": float(ratio.max()),
            }
            if len(ratio)
            else None
        ),
        "max_input_ratio": float(values("max_input_ratio").max()) if ok else None,
        "formation_error_max": float(values("formation_error").max()) if ok else None,
        "tracking_error_max": float(values("tracking_error").max()) if ok else None,
        "sdp_fallbacks": int(values("sdp_fallbacks").sum()) if ok else 0,
        "replans_median": float(np.median(values("replans"))) if ok else None,
    }


def _nan(v: Any) -> bool:
    return isinstance(v, float) and math.isnan(v)


def write_report(runs: list[RunRow], spec: SweepSpec, base: Scenario, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    numbers = study_numbers(runs)
    kinds = list(dict.fromkeys(r.controller for r in runs))
    if len(kinds) > 1:  # pooled, the numbers mixed the controllers a sweep compares
        numbers["by_controller"] = {k: study_numbers([r for r in runs if r.controller == k]) for k in kinds}
    numbers["measured_gain"] = measured_gains(base, [r for r in runs if r.status == "ok"])
    rows = [r.as_dict() for r in runs]  # the report reads the table's columns
    ok = [r for r in rows if r["status"] == "ok"]
    figures = []

    def hist(key: str, title: str, xlabel: str, name: str) -> None:
        vals = [r[key] for r in ok if r.get(key) is not None and not _nan(r[key])]
        fig, ax = plt.subplots(figsize=(6, 3.4))
        ax.hist(vals, bins=min(30, max(5, len(vals) // 3)), color="tab:blue", alpha=0.8)
        ax.set_title(title)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("runs")
        fig.tight_layout()
        fig.savefig(out / name, dpi=100)
        plt.close(fig)
        figures.append(name)

    if ok:
        hist("min_clearance", "Least clearance of any robot to any obstacle", "m (< 0: collision)", "clearance.png")
        hist("hinf_ratio", "Measured H-infinity ratio", "sum|z|^2 / (gamma^2 r sum|w|^2 + J*(0))", "hinf_ratio.png")
        hist("max_input_ratio", "Largest torque against its limit", "max |u| / u_max", "inputs.png")
        fig, ax = plt.subplots(figsize=(6, 3.4))
        ax.semilogy([r["gamma"] for r in ok], [max(r["formation_error"], 1e-9) for r in ok], "o", alpha=0.6)
        ax.set_xlabel("gamma")
        ax.set_ylabel("final formation error (m)")
        ax.set_title("Formation error against gamma")
        fig.tight_layout()
        fig.savefig(out / "formation_vs_gamma.png", dpi=100)
        plt.close(fig)
        figures.append("formation_vs_gamma.png")
    worst = sorted(ok, key=lambda r: r["min_clearance"] if r["min_clearance"] is not None else math.inf)[:10]
    failed = [r for r in rows if r["status"] != "ok"]

    def table(rs: list[dict[str, Any]], keys: list[str]) -> str:
        head = "".join(f"<th>{k}</th>" for k in keys)
        body = "".join("<tr>" + "".join(f"<td>{_fmt(r.get(k))}</td>" for k in keys) + "</tr>" for r in rs)
        return f"<table><tr>{head}</tr>{body}</table>"

    # One row a number; with more than one controller, a column each beside the pooled one.
    by_kind = numbers.get("by_controller", {})
    head = "<tr><th></th><th>all</th>" + "".join(f"<th>{html_text.escape(k)}</th>" for k in by_kind) + "</tr>"
    summary_rows = (head if by_kind else "") + "".join(
        f"<tr><th>{k}</th><td>{_fmt(v)}</td>"
        + "".join(f"<td>{_fmt(b.get(k))}</td>" for b in by_kind.values())
        + "</tr>"
        for k, v in numbers.items()
        if k != "by_controller"
    )
    html = f"""<!doctype html><html><head><meta charset="utf-8"><title>Sweep: {html_text.escape(base.name)}</title>
<style>body{{font:14px system-ui,sans-serif;margin:24px;max-width:1100px}}
table{{border-collapse:collapse;margin:8px 0 18px}} td,th{{border:1px solid #ccc;padding:3px 8px;text-align:right}}
img{{max-width:48%;margin:4px}}</style></head><body>
<h1>Sweep of {html_text.escape(base.name)}</h1>
<p>{len(rows)} runs; spec: <code>{html_text.escape(json.dumps(asdict(spec)))}</code>. Each run's scenario is in
<code>runs/NNNNN.toml</code>: <code>formation-sim run runs/00017.toml --out DIR</code> replays it alone.</p>
<h2>Summary</h2><table>{summary_rows}</table>
{"".join(f'<img src="{f}" alt="{f}">' for f in figures)}
<h2>Least clearance: the worst runs</h2>
{table(worst, WORST_COLUMNS)}
<h2>Failed runs</h2>{table(failed, ["run", "seed", "error"]) if failed else "<p>none</p>"}
</body></html>"""
    write_atomic(out / "report.html", html)
    write_atomic(out / "report.json", json.dumps(numbers, indent=2))


def measured_gains(base: Scenario, runs: list[RunRow]) -> list[dict[str, Any]]:
    """For each set of weights the runs used: the closed loop's measured L2 gain from w to
    z on the LPV model (`theorem.measured_gain`, 30 samples), beside gamma sqrt(r)."""
    from sim.theorem import measured_gain

    combos = sorted({tuple(r.weights[k] for k in WEIGHT_NAMES) for r in runs})
    out = []
    for combo in combos:
        gain, bound = measured_gain(replace(base, weights=Weights(**dict(zip(WEIGHT_NAMES, combo, strict=True)))), 30)
        out.append({**dict(zip(WEIGHT_NAMES, combo, strict=True)), "gain": gain, "gamma_sqrt_r": bound})
    return out


def _fmt(v: Any) -> str:
    """A value as the report's HTML shows it (escaped: a run's error text can hold anything)."""
    return html_text.escape(_text(v))


def _text(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, dict):
        return ", ".join(f"{k} {_text(x)}" for k, x in v.items())
    if isinstance(v, list):
        return "; ".join(_text(x) for x in v)
    return "" if v is None else str(v)
