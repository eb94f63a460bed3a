"""Robustness studies: the same rows on local processes and on a Dask LocalCluster, resume,
a failing run recorded, the report's numbers, and a run replayed alone."""

import csv
import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from formation_sim.sweep_runner import run_job, run_sweep
from sim.scenario import ScenarioError
from sim.sweep import SweepSpec, parse_spec
from tests.conftest import SCENARIOS

OUTCOMES = (
    "collided",
    "min_clearance",
    "max_input_ratio",
    "formation_error",
    "tracking_error",
    "replans",
    "sdp_fallbacks",
    "hinf_ratio",
    "gamma",
    "seed",
)
DURATION = 8.0


@pytest.fixture(scope="module")
def spec():
    return parse_spec(
        {},
        {
            "runs": 12,
            "seed": 5,
            "param_error": "corners",
            "initial_position": 0.3,
            "obstacle_position": 0.5,
            "gamma": [1.2, 2.0],
        },
    )


def outcomes(rows):
    return [{k: r.as_dict()[k] for k in OUTCOMES} for r in rows]


@pytest.fixture(scope="module")
def local_rows(example1, spec, tmp_path_factory):
    out = tmp_path_factory.mktemp("local")
    return out, run_sweep(example1, spec, out, workers=2, duration=DURATION, progress=False)


def test_spec_from_table_and_errors():
    s = parse_spec({"runs": 3, "weights": {"gamma": [1.0, 2.0], "q1": 3}})
    assert s.grid == [{"gamma": 1.0, "q1": 3.0}, {"gamma": 2.0, "q1": 3.0}]
    assert SweepSpec(runs=3, seed=1).seeds() == SweepSpec(runs=5, seed=1).seeds()[:3]  # extending keeps seeds
    for table, match in [
        ({"runs": 0}, "sweep.runs"),
        ({"param_error": "wild"}, "sweep.param_error"),
        ({"gamma": [-1]}, r"sweep.weights.gamma"),
        ({"speed": 1}, "unknown key"),
        ({"initial_position": -1}, "sweep.initial_position"),
        ({"gamma": [1.2, 5000]}, r"sweep.weights.gamma: .*from 0.001 to 1000.*5000"),
        ({"weights": {"r": 0.0001}}, r"sweep.weights.r: .*from 0.001 to 1000"),
    ]:
        with pytest.raises(ScenarioError, match=match):
            parse_spec(table)


def test_a_weight_out_of_range_is_refused_by_the_command_naming_it(tmp_path):
    # Was a traceback from sim/sdp.py (Weights) and exit 1, after the sweep had started.
    proc = subprocess.run(
        [sys.executable, "-m", "formation_sim", "sweep", "example1", "--vary", "gamma=5000", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2, proc.stderr
    assert "sweep.weights.gamma" in proc.stderr and "5000" in proc.stderr and "Traceback" not in proc.stderr
    assert not any(tmp_path.iterdir())


@pytest.mark.slow
def test_local_and_dask_give_the_same_rows(example1, spec, local_rows, tmp_path):
    from distributed import Client, LocalCluster

    _, rows = local_rows
    assert [r.run for r in rows] == list(range(12))
    assert all(r.status == "ok" for r in rows)
    assert {r.weights["gamma"] for r in rows} == {1.2, 2.0}
    with (
        LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster,
        Client(cluster) as client,
    ):
        dask_rows = run_sweep(example1, spec, tmp_path, scheduler=client, duration=DURATION, progress=False)
    assert outcomes(dask_rows) == outcomes(rows)


def interrupted_after(n):
    """A runner that finishes n runs in this process, then is interrupted."""

    def runner(jobs):
        for job in jobs[:n]:
            yield run_job(*job)
        raise KeyboardInterrupt

    return runner


def counting(ran):
    """A runner that runs every job in this process, noting which."""

    def runner(jobs):
        ran.extend(job[1] for job in jobs)
        yield from (run_job(*job) for job in jobs)

    return runner


@pytest.mark.slow
def test_resume_skips_finished_runs(example1, spec, local_rows, tmp_path):
    _, full = local_rows
    with pytest.raises(KeyboardInterrupt):
        run_sweep(example1, spec, tmp_path, duration=DURATION, progress=False, runner=interrupted_after(5))
    assert len((tmp_path / "results.jsonl").read_text().splitlines()) == 5
    with pytest.raises(ScenarioError, match="--resume"):
        run_sweep(example1, spec, tmp_path, duration=DURATION, progress=False)
    ran = []
    rows = run_sweep(example1, spec, tmp_path, duration=DURATION, progress=False, resume=True, runner=counting(ran))
    assert sorted(ran) == list(range(5, 12))
    assert outcomes(rows) == outcomes(full)


@pytest.mark.slow
def test_a_failing_run_is_recorded(example1, tmp_path):
    spec = SweepSpec(runs=4, seed=2)

    def one_breaks(jobs):
        for text, run, seed, duration in jobs:
            yield run_job(
                text.replace("[[robots]]", "[[robots]]\nbroken = 1", 1) if run == 2 else text, run, seed, duration
            )

    rows = run_sweep(example1, spec, tmp_path, duration=4.0, progress=False, runner=one_breaks)
    assert [r.status for r in rows] == ["ok", "ok", "failed", "ok"]
    assert "unknown key 'broken'" in rows[2].error and rows[2].seed == spec.seeds()[2]
    with (tmp_path / "runs.csv").open() as f:
        table = list(csv.DictReader(f))
    assert table[2]["status"] == "failed" and "broken" in table[2]["error"]


def test_report_holds_the_numbers_of_the_table(local_rows):
    out, _ = local_rows
    with (out / "runs.csv").open() as f:
        table = list(csv.DictReader(f))
    assert len(table) == 12
    clear = np.array([float(r["min_clearance"]) for r in table])
    ratio = np.array([float(r["hinf_ratio"]) for r in table])
    numbers = json.loads((out / "report.json").read_text())
    assert numbers["collisions"] == sum(r["collided"] == "True" for r in table) == 0
    assert numbers["worst_clearance"] == pytest.approx(clear.min())
    assert numbers["hinf_ratio"]["median"] == pytest.approx(np.median(ratio))
    assert np.all((ratio > 0) & (ratio < 1))  # the measured ratio stays within Theorem 1's bound here
    gains = numbers["measured_gain"]  # one per set of weights in the study: gamma 1.2 and 2
    assert [g["gamma"] for g in gains] == [1.2, 2.0]
    assert all(0 < g["gain"] < g["gamma_sqrt_r"] == pytest.approx(g["gamma"]) for g in gains)
    html = (out / "report.html").read_text()
    assert f"{clear.min():.4g}" in html
    for png in ("clearance.png", "hinf_ratio.png", "formation_vs_gamma.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"


def test_a_run_replays_alone(local_rows, tmp_path):
    out, rows = local_rows
    row = rows[7]
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "formation_sim",
            "run",
            str(out / row.scenario_file),
            "--out",
            str(tmp_path),
            "--duration",
            str(DURATION),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    m = json.loads((tmp_path / "summary.json").read_text())["metrics"]
    assert m["min_clearance"] == pytest.approx(row.min_clearance, abs=1e-12)
    assert m["formation_error"] == pytest.approx(row.formation_error, abs=1e-12)


def test_scenario_file_round_trip(example1, example2):
    from sim.scenario_file import parse_scenario, scenario_toml

    for sc in (example1, example2, replace(example1, param_error=None)):
        back = parse_scenario(scenario_toml(sc))
        np.testing.assert_allclose(back.initial_states, sc.initial_states)
        assert back.reference == sc.reference and back.weights == sc.weights
        assert back.formation.edges == sc.formation.edges
        for a, b in zip(back.obstacles, sc.obstacles, strict=True):
            np.testing.assert_allclose(a.offsets, b.offsets)
            np.testing.assert_allclose(a.velocity, b.velocity)


@pytest.mark.slow
def test_resume_reruns_a_torn_last_row(example1, spec, local_rows, tmp_path):
    """A sweep killed while writing left half a line in results.jsonl, and --resume then
    crashed with a JSONDecodeError; a row without its fields crashed it too."""
    _, full = local_rows
    with pytest.raises(KeyboardInterrupt):
        run_sweep(example1, spec, tmp_path, duration=DURATION, progress=False, runner=interrupted_after(4))
    results = tmp_path / "results.jsonl"
    lines = results.read_text().splitlines()
    # A row not as written ({"run": 7}: once a TypeError from --resume), then one torn mid-row.
    results.write_text("\n".join(lines[:3]) + '\n{"run": 7}\n{"run": "x"}\n' + lines[3][: len(lines[3]) // 2])
    ran = []
    rows = run_sweep(example1, spec, tmp_path, duration=DURATION, progress=False, resume=True, runner=counting(ran))
    assert sorted(ran) == list(range(3, 12))
    assert outcomes(rows) == outcomes(full)
    assert all(json.loads(line) for line in results.read_text().splitlines())


def test_sigterm_stops_a_sweep_and_its_workers(tmp_path):
    """SIGTERM once left both workers (and the resource tracker) running."""
    import signal
    import time

    out = tmp_path / "sweep"
    proc = subprocess.Popen(
        [sys.executable, "-m", "formation_sim", "sweep", "scenarios/example1.toml", "--out", str(out), "--runs", "6",
         "--workers", "2", "--duration", "60"],
        cwd=SCENARIOS.parent, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    children: list[int] = []
    end = time.monotonic() + 60
    while len(children) < 2 and time.monotonic() < end:
        time.sleep(0.5)
        found = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
        children = [int(p) for p in found]
    assert children, "the sweep started no workers"
    time.sleep(2.0)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) == 130

    def alive(pid):
        try:
            with open(f"/proc/{pid}/stat") as f:
                return f.read().split()[2] != "Z"
        except FileNotFoundError:
            return False

    deadline = time.monotonic() + 15
    while any(alive(p) for p in children) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(alive(p) for p in children)


def test_the_hinf_ratio_of_a_row_recomputed_from_its_log(local_rows):
    """The sweep's hinf_ratio, sum|z|^2 / (gamma^2 r sum|w|^2 + J*(0)), recomputed from the
    replayed run's log with the formation cost written out edge by edge (15)-(17), not Qf."""
    from sim.log import certificate_arrays, log_arrays
    from sim.scenario_file import load_scenario
    from sim.simulation import Simulation

    out, rows = local_rows
    row = rows[5]
    sc = load_scenario(str(out / row.scenario_file))
    with Simulation(sc) as sim:
        sim.run(DURATION)
        log, cert, dbeta = log_arrays(sim), certificate_arrays(sim), sim.team.dbeta
    w = sc.weights
    e = log["state"] - log["reference"]
    e[..., 2] = (e[..., 2] + np.pi) % (2 * np.pi) - np.pi
    formation = sum(np.sum((e[:, i, :2] - e[:, j, :2]) ** 2) for i, j in sc.formation.edges)
    z2 = w.q1 * (formation + np.sum(e[:, 0, :2] ** 2)) + w.q2 * np.sum(e[..., 2:] ** 2)
    z2 += w.q3 * np.sum(log["u_tilde"] ** 2)
    w_true = dbeta / sc.params.dbeta_max * log["input"]  # w_j = dbeta_j u_j / dbeta_j,max
    w2 = w.gamma**2 * w.r * np.sum(w_true**2)
    j0 = float(np.sum(cert["alpha1"][0] + cert["alpha2"][0]))
    assert row.hinf_ratio == pytest.approx(z2 / (w2 + j0), rel=1e-9)
    assert 0.0 < row.hinf_ratio < 1.0
