"""`formation-sim run` end to end: the files it writes and what is in them; the
certificates let an independent check of (27a)-(27e) pass at every sample."""

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from sim.obstacles import Obstacle
from sim.sdp import LMI_TOLERANCE
from tests.conftest import SCENARIOS
from tests.lmi import lmi_min_eigs

RUN = [sys.executable, "-m", "formation_sim", "run"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ex1")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "formation_sim",
            "run",
            str(SCENARIOS / "example1.toml"),
            "--out",
            str(out),
            "--certificates",
            "--plots",
            "--duration",
            "6",
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    return out


def test_log_fields(run_dir):
    log = np.load(run_dir / "log.npz")
    n = 12  # 6 s at T = 0.5 s
    assert log["t"].shape == (n,) and log["state"].shape == (n, 3, 5)
    assert log["input"].shape == (n, 3, 2) and log["reference"].shape == (n, 3, 5)
    k = log["dense_t"].shape[0]
    assert k == 1 + n * 10 and log["dense_state"].shape == (k, 3, 5)
    np.testing.assert_allclose(np.diff(log["dense_t"]), 0.05)
    # Samples are the dense states at the sample times.
    np.testing.assert_allclose(log["dense_state"][::10][:n], log["state"])
    # The reference is each robot's formation place: the leader's line plus d_1j.
    np.testing.assert_allclose(log["reference"][:, 1, :2] - log["reference"][:, 0, :2], np.tile([-2, 1], (n, 1)))


def test_summary_fields(run_dir):
    info = json.loads((run_dir / "summary.json").read_text())
    assert info["robot_radius"] == [0.3, 0.3, 0.3]
    assert info["u_max"] == [2.0, 1.0]
    ob = info["obstacles"][0]
    assert set(ob) == {"normals", "offsets", "velocity"}
    m = info["metrics"]
    for key in (
        "min_clearance",
        "max_input_ratio",
        "formation_error",
        "tracking_error",
        "sdp_fallbacks",
        "sdp_time_median_ms",
        "sdp_time_p95_ms",
        "wall_seconds",
        "simulated_seconds",
    ):
        assert key in m
    assert m["simulated_seconds"] == 6.0
    assert 0 < m["max_input_ratio"] <= 1.0
    log = np.load(run_dir / "log.npz")
    # The clearance, recomputed by hand for (44), the strip -1.5 <= x <= 1, y >= 0.
    x, y = log["dense_state"][..., 0], log["dense_state"][..., 1]
    dx = np.maximum(np.maximum(-1.5 - x, x - 1.0), 0.0)
    dy = np.maximum(-y, 0.0)
    assert m["min_clearance"] == pytest.approx(np.min(np.hypot(dx, dy)) - 0.3, abs=1e-9)


def test_certificates_pass_an_independent_check(run_dir):
    c = np.load(run_dir / "certificates.npz")
    n_steps, n_robots = c["alpha1"].shape
    worst, least = 0.0, np.full((n_steps, n_robots), np.nan)
    for k in range(n_steps):
        for i in range(n_robots):
            assert c["status"][k, i] in ("optimal", "optimal_inaccurate")
            nv = int(c["n_vertices"][k, i])
            eigs = lmi_min_eigs(
                Z=c["Z"][k, i],
                Y=c["Y"][k, i],
                alpha1=c["alpha1"][k, i],
                alpha2=c["alpha2"][k, i],
                u=c["u"][k, i],
                Ae=c["Ae"][k, i],
                vertices=c["vertices"][k, i, :nv],
                Hbar=c["Hbar"][k, i],
                lo=c["lo"][k, i],
                hi=c["hi"][k, i],
                B1=c["B1"],
                B2=c["B2"],
                Q=c["Q"][k],
                q3=c["q3"][k],
                gamma=c["gamma"][k],
                r=c["r"][k],
            )
            worst, least[k, i] = min(worst, min(eigs.values())), min(eigs.values())
            assert eigs["27c"] > 0  # strict
    assert worst > -LMI_TOLERANCE
    # The run checks each certificate as it goes and logs the margin (issue 25): the same
    # numbers as this independent check, and the summary counts the misses.
    logged = np.load(run_dir / "log.npz")["certificate_margin"]
    np.testing.assert_allclose(logged, least, atol=1e-9)
    metrics = json.loads((run_dir / "summary.json").read_text())["metrics"]
    assert metrics["certificate_misses"] == int(np.sum(least < -LMI_TOLERANCE)) == 0
    assert metrics["certificate_worst"] == pytest.approx(least.min(), abs=1e-9)
    # P, K and w* as (29) gives them from the solution.
    k, i = 3, 1
    p = c["alpha2"][k, i] * np.linalg.inv(c["Z"][k, i])
    np.testing.assert_allclose(c["P"][k, i], p, rtol=1e-9)
    np.testing.assert_allclose(c["K"][k, i], c["Y"][k, i] @ np.linalg.inv(c["Z"][k, i]), rtol=1e-9, atol=1e-12)
    g2 = c["gamma"][k] ** -2
    x = c["Ae"][k, i] + c["B2"] @ c["u"][k, i]
    w = g2 * np.linalg.solve(c["r"][k] * np.eye(2) - g2 * c["B1"].T @ p @ c["B1"], c["B1"].T @ p @ x)
    np.testing.assert_allclose(c["w_star"][k, i], w, rtol=1e-9, atol=1e-12)
    log = np.load(run_dir / "log.npz")
    # The torque applied is the place's feedforward plus the SDP's u (within the limits).
    np.testing.assert_allclose(log["u_tilde"], c["u"])


def test_plots_written(run_dir):
    for name in ("positions.png", "formation.png", "inputs.png", "errors.png"):
        data = (run_dir / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_plots_draw_a_moving_obstacle_where_it_is(example2):
    """Figures 1-2 once drew Example 2's box where it was at t = 0 (above the path), a false
    picture of a collision; now along its path and solidly at the closest approach."""
    from formation_sim.plots import obstacle_times

    box, t = example2.obstacles[0], np.arange(0.0, 60.0, 0.5)
    frames = obstacle_times(box, t, 30.0)
    solid = [tt for tt, alpha in frames if alpha > 0.1]
    assert solid == [30.0]
    assert min(tt for tt, _ in frames) == 0.0 and max(tt for tt, _ in frames) == t[-1]
    static = obstacle_times(Obstacle.from_vertices(np.array([[0, 0], [1, 0], [0, 1.0]])), t, 30.0)
    assert len(static) == 1


@pytest.mark.slow
def test_run_on_a_dask_cluster_gives_the_same_log(run_dir, tmp_path):
    # `run --scheduler`: the robots' SDPs solved on a LocalCluster's worker processes.
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        proc = subprocess.run(
            [*RUN, "example1", "--out", str(tmp_path), "--duration", "6", "--scheduler", cluster.scheduler_address],
            capture_output=True,
            text=True,
        )
        assert proc.returncode == 0, proc.stderr
    local, remote = np.load(run_dir / "log.npz"), np.load(tmp_path / "log.npz")
    for key in ("state", "input", "dense_state", "sdp_status"):
        np.testing.assert_array_equal(local[key], remote[key])


@pytest.mark.slow
def test_run_refuses_an_unreachable_scheduler(tmp_path):
    proc = subprocess.run(
        [*RUN, "example1", "--out", str(tmp_path), "--duration", "1", "--scheduler", "tcp://127.0.0.1:9"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2 and "cannot reach a Dask scheduler" in proc.stderr, proc.stderr


@pytest.mark.slow
def test_run_refuses_a_cluster_without_workers(tmp_path):
    # It waited for workers that never came (the plain executor); now the actors need them.
    from distributed import LocalCluster

    with LocalCluster(n_workers=0, processes=True, dashboard_address=None) as cluster:
        proc = subprocess.run(
            [*RUN, "example1", "--out", str(tmp_path), "--duration", "1", "--scheduler", cluster.scheduler_address],
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert proc.returncode == 2 and "the cluster has no workers" in proc.stderr, proc.stderr


def test_run_imports_nothing_it_does_not_use(tmp_path):
    # Process start counts in a run's time: the web app, plots and clusters stay unloaded.
    code = (
        "import sys; from formation_sim.cli import main; "
        f"main(['run', 'example1', '--out', {str(tmp_path)!r}, '--duration', '1']); "
        "print([m for m in ('viser', 'fastapi', 'uvicorn', 'matplotlib', 'dask', 'distributed', 'pydantic') "
        "if m in sys.modules])"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "[]"


def test_a_run_whose_out_goes_away_keeps_its_results(tmp_path, monkeypatch, capsys):
    """Issue 27: --out made unwritable during a run (here: the folder replaced by a file)
    lost the whole run with a traceback. Now the results are written to a new folder,
    named on stderr, and the exit is 2."""
    import re
    import shutil

    from formation_sim.cli import main
    from session.session import Session

    out = tmp_path / "out"
    real = Session.run

    def run_then_lose_out(self, duration=None):
        real(self, duration)
        shutil.rmtree(out)
        out.write_text("not a folder any more")

    monkeypatch.setattr(Session, "run", run_then_lose_out)
    assert main(["run", "example1", "--out", str(out), "--duration", "0.5"]) == 2
    err = capsys.readouterr().err
    found = re.search(r"cannot write there now .*; the results are in (\S+) instead", err)
    assert found, err
    spare = Path(found.group(1))
    try:
        info = json.loads((spare / "summary.json").read_text())
        assert info["metrics"]["simulated_seconds"] == pytest.approx(0.5)
        assert len(np.load(spare / "log.npz")["t"]) == info["metrics"]["steps"]
    finally:
        shutil.rmtree(spare)


def test_theorem_lists_its_explained_steps_and_fails_on_a_shrunk_certificate(capsys):
    """Issue 25: 'Theorem 1 holds' and exit 0 came from the summed bound alone."""
    from formation_sim.cli import main

    assert main(["theorem", "example1", "--steps", "40"]) == 0
    out = capsys.readouterr().out
    assert "fails at 3 of 39 samples: 3 explained by the input bound (Remark 5), 0 unexplained" in out
    assert "Theorem 1 holds" in out and "UNEXPLAINED" not in out
    assert main(["theorem", "example1", "--steps", "40", "--shrink-certificate", "0.6"]) == 1
    out = capsys.readouterr().out
    assert "8 unexplained" in out and "(UNEXPLAINED)" in out
    assert "Theorem 1 FAILS: 8 unexplained per-step failures" in out


def test_a_slow_first_solver_load_says_what_it_is(monkeypatch):
    from formation_sim import cli
    from sim import structured_sdp

    said: list[str] = []
    cli.warm_solver(announce_after=10.0, say=said.append)  # loaded from the cache: no word
    assert said == []
    heard = threading.Event()
    monkeypatch.setattr(structured_sdp, "warm", lambda: heard.wait(30))  # a compile, as long as it takes
    cli.warm_solver(announce_after=0.01, say=lambda text: (said.append(text), heard.set()))
    assert said == [cli.SLOW_LOAD_NOTE] and "once per install" in said[0]


def test_figures_draws_the_papers_four_and_says_what_differs(tmp_path, capsys):
    """Issue 25 item 3: `formation-sim figures` writes Figures 1-4 from the Euler-plant runs
    and a page whose numbers are the runs' own (recomputed here from the logs)."""
    import html
    import re

    from matplotlib.image import imread

    from formation_sim import figures
    from formation_sim.cli import main

    assert main(["figures", "--out", str(tmp_path), "--duration", "16"]) == 0
    names = {Path(line).name for line in capsys.readouterr().out.split()}
    assert names == {"fig1.png", "fig2.png", "fig3.png", "fig4.png", "figures.html"}
    for name in ("fig1.png", "fig3.png", "fig4.png"):
        pixels = imread(tmp_path / name)
        assert pixels.shape[0] > 300 and np.ptp(pixels[..., :3]) > 0.5  # drawn, not blank

    runs = figures.paper_runs(16.0)
    ex1 = runs["example1"][0]
    u2 = ex1["input"][:30, :, 1]
    by_hand = []
    for j in range(u2.shape[1]):
        s = np.sign(u2[:, j][np.abs(u2[:, j]) > 1e-3])
        by_hand.append(int(np.sum(s[1:] != s[:-1])))
    assert max(by_hand) <= 8  # the Euler plant: no sample-by-sample alternation
    page = (tmp_path / "figures.html").read_text()
    cells = [html.unescape(c) for c in re.findall(r"<td>(.*?)</td>", page)]
    assert len(cells) == 9 and cells[0] == "1, 2" and cells[6] == "4"
    assert f"first 30 samples (beyond 1e-3 N m): {by_hand}" in cells[5]
    assert f"|u2| {np.abs(ex1['input'][..., 1]).max():.2f} N m" in cells[5]
    assert f"Lowest robot y {ex1['dense_state'][..., 1].min():.2f} m" in cells[2]
    assert figures.sign_changes(u2) == by_hand


@pytest.mark.parametrize("command", [["run", "example1"], ["compare", "example1", "--controllers", "lqr"]])
def test_a_duration_past_the_scenario_limit_is_refused(command, tmp_path, capsys):
    """An outside probe: a scenario's `duration = 1e9` is refused, but `--duration 1e9` was
    taken and the run went on for ever. The flag now has the file's limit."""
    from formation_sim.cli import main

    with pytest.raises(SystemExit) as stop:
        main([*command, "--duration", "1e9", "--out", str(tmp_path)])
    assert stop.value.code == 2
    assert "expected at most 100000 s" in capsys.readouterr().err


def test_the_command_lines_processes_keep_blas_to_one_thread():
    """OpenBLAS's own threads took the cores from the robots' SDP threads (two SDP threads
    solved no faster than one): every process of the edge starts with one BLAS thread. In a
    new process told to use 2, as a 2-core machine's default is, with both OpenBLAS builds
    loaded (numpy's, and scipy's that numba's kernel calls)."""
    probe = (
        "import numpy, scipy.linalg\n"
        "from threadpoolctl import threadpool_info\n"
        "from formation_sim.quiet import prepare_solvers\n"
        "before = sorted(i['num_threads'] for i in threadpool_info() if i['user_api'] == 'blas')\n"
        "prepare_solvers()\n"
        "print(before, sorted(i['num_threads'] for i in threadpool_info() if i['user_api'] == 'blas'))\n"
    )
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "2"}
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=env, check=True).stdout
    assert out.split() == ["[2,", "2]", "[1,", "1]"], out
