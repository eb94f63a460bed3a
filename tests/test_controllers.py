"""Controllers as plug-ins (issue 24): a new one is a class and a registration line, the
safety layers act on every one alike, the baselines do what they say, and `compare`'s
table is what the logs it writes say."""

import csv
import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from sim.controller import ControlDecision
from sim.controllers import CONTROLLERS
from sim.error_model import a_matrix, b2_matrix
from sim.lqr import UNSTABILISABLE, lqr_gain
from sim.scenario import ScenarioError
from sim.scenario_file import parse_scenario, scenario_toml
from tests.conftest import SCENARIOS, run
from tests.test_safety import assert_safe

COMPARE = [sys.executable, "-m", "formation_sim", "compare"]


class FullAhead:
    """A controller of one file's worth: full forward torque, no turning, whatever the error."""

    def __init__(self, params, formation, period, settings=None, executor=None):
        self.params, self.formation = params, formation

    def decide(self, e_tilde, places_ahead, u_place, weights):
        u = np.tile([self.params.u_max_array[0], 0.0], (len(e_tilde), 1))
        return ControlDecision.of_law(u, u_place)

    def solves(self, e_tilde, places_ahead, u_place, weights):
        return True

    def close(self):
        pass


def with_kind(text: str, kind: str) -> str:
    """A scenario file's text (with no [controller] table) with `[controller] kind` set."""
    assert "[controller]" not in text
    return text + f'\n[controller]\nkind = "{kind}"\n'


def test_a_new_controller_is_one_class_and_one_registration_line(monkeypatch):
    """Registered, it is chosen by name in a scenario file; the obstacle filter keeps it off
    Example 1's strip (robot 1 drives straight into it at full torque), which it hits with
    the filter off: the filter is the controller's, whichever it is."""
    monkeypatch.setitem(CONTROLLERS, "full_ahead", FullAhead)
    text = (SCENARIOS / "example1.toml").read_text()
    scenario = parse_scenario(with_kind(text, "full_ahead"))
    scenario = replace(scenario, planner=replace(scenario.planner, enabled=False))
    assert scenario.controller.kind == "full_ahead"
    _, m, log = run(scenario, 30.0)
    assert set(log["controller"]) == {"full_ahead"}
    assert_safe(scenario, log)
    assert m.safety_interventions > 0 and m.min_clearance > 0.0
    unfiltered = replace(scenario, controller=replace(scenario.controller, safety_filter=False))
    assert run(unfiltered, 30.0)[1].min_clearance < 0.0


def test_an_unknown_controller_is_refused_by_name():
    text = with_kind((SCENARIOS / "example1.toml").read_text(), "pid")
    with pytest.raises(ScenarioError, match=r"controller\.kind: expected 'paper' or 'kanayama' or 'lqr', got 'pid'"):
        parse_scenario(text)
    lqr = parse_scenario(with_kind((SCENARIOS / "example1.toml").read_text(), "lqr"))
    assert parse_scenario(scenario_toml(lqr)).controller.kind == "lqr"


def riccati_by_iteration(a, b, q, r, rounds=20000):
    """The LQR gain by iterating the Riccati difference equation from P = Q to its fixed point."""
    p = q * np.eye(5)
    for _ in range(rounds):
        k = np.linalg.solve(r * np.eye(2) + b.T @ p @ b, b.T @ p @ a)
        p_next = q * np.eye(5) + a.T @ p @ (a - b @ k)
        if np.max(np.abs(p_next - p)) < 1e-12 * np.max(np.abs(p)):
            break
        p = p_next
    return np.linalg.solve(r * np.eye(2) + b.T @ p @ b, b.T @ p @ a)


def test_the_lqr_gain_is_the_riccati_fixed_point_and_none_at_rest(example1):
    params = example1.params
    b = b2_matrix(0.5, params.beta_nominal)
    for v_d, phi_d, e3, q, r in ((1.0, 0.0, 0.0, 3.0, 1.0), (0.6, 1.2, -0.3, 10.0, 0.1), (-0.8, -2.0, 0.5, 1.0, 5.0)):
        a = a_matrix(0.5, v_d, phi_d, e3)
        np.testing.assert_allclose(lqr_gain(a, b, q, r), riccati_by_iteration(a, b, q, r), rtol=1e-6, atol=1e-9)
    # At rest the sideways error has no input (PBH: [A - I, B] loses rank), so no gain exists.
    a = a_matrix(0.5, 0.0, 0.3, 0.0)
    assert np.linalg.matrix_rank(np.hstack([a - np.eye(5), b])) < 5
    assert lqr_gain(a, b, 1.0, 1.0) is None


@pytest.mark.parametrize("kind", ["kanayama", "lqr"])
def test_each_baseline_takes_example1_past_the_strip_to_its_places(example1, kind):
    """The whole run (the replan round the strip included): safe, apart, at the places."""
    scenario = replace(example1, controller=replace(example1.controller, kind=kind))
    _, m, log = run(scenario)
    assert_safe(scenario, log)
    assert m.min_separation > 0.0 and m.replans >= 1
    assert m.tracking_error < 0.05 and m.sdp_fallbacks == 0
    assert m.controller == kind and m.sdp_solvers == {} and m.sdp_not_optimal == 0
    paper = run(example1, 10.0)[2]["input"]
    assert not np.allclose(log["input"][: len(paper)], paper, atol=1e-3)  # another law, not the paper's


def test_sdp_times_are_of_the_sdps_solved_none_for_a_baseline(example1):
    """A baseline solves no SDP: its summary once said "SDP median 0.0 ms", a time nobody
    measured; a run switched live counts the paper's steps only."""
    from sim.log import log_arrays, metrics
    from sim.simulation import Simulation

    baseline = run(replace(example1, controller=replace(example1.controller, kind="kanayama")), 2.0)[1]
    assert baseline.sdp_time_median_ms is None and baseline.sdp_time_p95_ms is None
    with Simulation(example1) as sim:
        sim.run(2.0)
        sim.set_controller("lqr")
        sim.run(4.0)
        m, log = metrics(sim, 1.0), log_arrays(sim)
    solved = log["sdp_time"][log["sdp_status"] != ""] * 1e3
    assert len(solved) == 4 * 3  # the paper's 4 steps (T = 0.5 s) of 3 robots
    assert m.sdp_time_median_ms == pytest.approx(np.median(solved), rel=1e-12)
    assert m.sdp_time_p95_ms == pytest.approx(np.percentile(solved, 95), rel=1e-12)


def test_the_lqr_falls_back_with_its_reason_while_the_reference_rests(example1):
    from sim.reference import StraightLine

    resting = replace(
        example1,
        reference=StraightLine((-50.0, 0.0), 0.0, 0.0),
        controller=replace(example1.controller, kind="lqr"),
    )
    log = run(resting, 3.0)[2]
    assert log["fallback"].all()
    assert set(log["sdp_reason"].ravel()) == {UNSTABILISABLE}
    assert np.all(np.abs(log["input"]) <= example1.params.u_max_array + 1e-12)
    assert np.abs(log["input"]).max() > 0.0  # not frozen


def recomputed(log) -> dict[str, float]:
    """The table's columns from a log.npz, computed here from their definitions."""
    e = log["state"][:, :, :2] - log["reference"][:, :, :2]
    dist = np.sqrt(e[..., 0] ** 2 + e[..., 1] ** 2)
    edges = log["formation_edges"]
    pair = np.stack([np.hypot(*(e[:, i] - e[:, j]).T) for i, j in edges], axis=1)
    t = log["t"]
    sat = np.abs(log["input"]) >= log["u_max"] * 0.9999  # within 0.01% of the limit
    return {
        "tracking_rms": np.sqrt(np.sum(dist**2) / dist.size),
        "tracking_final": dist[-1].max(),
        "formation_rms": np.sqrt(np.sum(pair**2) / pair.size),
        "formation_final": pair[-1].max(),
        "min_clearance": log["clearance"].min(),
        "min_separation": log["separation"].min(),
        "effort": np.sum(log["input"] ** 2) * (t[1] - t[0]),
        "saturated_pct": 100.0 * np.count_nonzero(sat[..., 0] | sat[..., 1]) / sat[..., 0].size,
        "fallback_steps": np.count_nonzero(log["fallback"]),
        "control_ms": 1e3 * np.median(log["control_time"]),
    }


def check_table(out, cases, kinds):
    with (out / "compare.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [(r["case"], r["controller"]) for r in rows] == [(c, k) for c in cases for k in kinds]
    for row in rows:
        log = np.load(out / row["case"] / row["controller"] / "log.npz")
        assert set(log["controller"]) == {row["controller"]}
        for name, value in recomputed(log).items():
            assert float(row[name]) == pytest.approx(float(value), rel=1e-12, abs=1e-12), (row["case"], name)
    page = (out / "compare.html").read_text()
    assert "<img" in page and all(f"<td>{k}</td>" in page for k in kinds)
    return rows


@pytest.mark.slow
def test_compare_on_example1_at_the_box_corners(tmp_path):
    kinds = ["paper", "kanayama", "lqr"]
    proc = subprocess.run(
        [*COMPARE, "example1", "--out", str(tmp_path), "--corners", "--duration", "12"],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    cases = ["scenario", "corner++", "corner+-", "corner-+", "corner--"]
    rows = check_table(tmp_path, cases, kinds)
    assert "| scenario | paper |" in proc.stdout
    # The corners are other robots: the same controller's runs differ between them.
    effort = {(r["case"], r["controller"]): float(r["effort"]) for r in rows}
    assert len({effort[(c, "paper")] for c in cases}) == len(cases)
    summary = json.loads((tmp_path / "corner+-" / "lqr" / "summary.json").read_text())
    assert summary["metrics"]["controller"] == "lqr"


@pytest.mark.slow
def test_compare_on_a_random_setup(tmp_path):
    from formation_sim.random_setups import random_setup

    path = tmp_path / "setup.toml"
    path.write_text(scenario_toml(random_setup(3)))
    out = tmp_path / "out"
    proc = subprocess.run(
        [*COMPARE, str(path), "--out", str(out), "--controllers", "kanayama,paper", "--duration", "15"],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    check_table(out, ["scenario"], ["kanayama", "paper"])


def test_compare_refuses_unknown_or_repeated_controllers(tmp_path):
    for bad in ("paper,pid", "paper,paper", ",", "lqr,,kanayama"):
        proc = subprocess.run(
            [*COMPARE, "example1", "--out", str(tmp_path), "--controllers", bad], capture_output=True, text=True
        )
        assert proc.returncode == 2 and "--controllers: expected distinct names" in proc.stderr, proc.stderr


def test_a_sweep_takes_the_controllers_in_turn(tmp_path):
    """`--vary controller=...` is a sweep axis: the runs take each kind in turn (with the
    weights' grid), each run's file names its controller, and a wrong name exits 2."""
    from sim.scenario_file import load_scenario
    from sim.sweep import parse_spec, run_scenario

    spec = parse_spec({}, {"controller": "lqr,paper", "gamma": [1.2, 2.0], "runs": 4})
    base = load_scenario(str(SCENARIOS / "example1.toml"))
    runs = [run_scenario(base, spec, n, 0) for n in range(4)]
    assert [(r.weights.gamma, r.controller.kind) for r in runs] == [
        (1.2, "lqr"),
        (1.2, "paper"),
        (2.0, "lqr"),
        (2.0, "paper"),
    ]
    assert parse_scenario(scenario_toml(runs[0])).controller.kind == "lqr"
    sweep = [sys.executable, "-m", "formation_sim", "sweep", "example1", "--out", str(tmp_path / "s")]
    proc = subprocess.run(
        [*sweep, "--runs", "2", "--duration", "2", "--workers", "1", "--vary", "controller=kanayama,lqr"],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    with (tmp_path / "s" / "runs.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [r["controller"] for r in rows] == ["kanayama", "lqr"]
    # The report's numbers, one set a controller (pooled, they once mixed the two).
    report = json.loads((tmp_path / "s" / "report.json").read_text())
    for row in rows:
        numbers = report["by_controller"][row["controller"]]
        assert numbers["runs"] == 1 and numbers["worst_clearance"] == pytest.approx(float(row["min_clearance"]))
        assert numbers["max_input_ratio"] == pytest.approx(float(row["max_input_ratio"]))
    assert report["runs"] == 2
    page = (tmp_path / "s" / "report.html").read_text()
    assert "<th>all</th><th>kanayama</th><th>lqr</th>" in page
    proc = subprocess.run([*sweep, "--vary", "controller=paper,pid"], capture_output=True, text=True)
    assert proc.returncode == 2 and "sweep.controller: expected distinct names" in proc.stderr


def test_theorem_refuses_a_baseline_and_the_replay_names_the_controller(tmp_path, example1):
    from session.replay import recording
    from sim.log import log_arrays, summary
    from sim.simulation import Simulation

    path = tmp_path / "lqr.toml"
    path.write_text(with_kind((SCENARIOS / "example1.toml").read_text(), "lqr"))
    theorem = [sys.executable, "-m", "formation_sim", "theorem", str(path), "--steps", "2"]
    proc = subprocess.run(theorem, capture_output=True, text=True)
    assert proc.returncode == 2 and "Theorem 1 is the paper's controller's" in proc.stderr, proc.stderr
    with Simulation(example1) as sim:
        sim.step()
        sim.set_controller("kanayama")
        sim.step()
        rec = recording(log_arrays(sim), summary(sim, 1.0))
    said = [[rec["status"]["lines"][i] for i in at] for at in rec["status"]["at"]]
    # said[0]: before the first step; then after each.
    assert "controller: paper (the paper's robust law)" in said[1] and "robot 1: SDP solved" in said[1]
    assert "controller: kanayama (a baseline)" in said[2] and "robot 1: kanayama law" in said[2]


@pytest.mark.parametrize("command", ["run", "compare"])
def test_a_duration_shorter_than_a_period_is_one_period(tmp_path, command):
    """An outside probe: --duration 1e-9 ended in a KeyError traceback, exit 1."""
    extra = ["--controllers", "lqr"] if command == "compare" else []
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "formation_sim",
            command,
            "example1",
            "--out",
            str(tmp_path),
            "--duration",
            "1e-9",
            *extra,
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    log = np.load(next(tmp_path.rglob("log.npz")))
    assert len(log["t"]) == 1


def test_compare_says_when_its_folders_cannot_be_made(tmp_path):
    """An outside probe: a file named `scenario` in --out ended in a traceback, exit 1."""
    (tmp_path / "scenario").write_text("in the way")
    proc = subprocess.run(
        [*COMPARE, "example1", "--out", str(tmp_path), "--controllers", "lqr", "--duration", "1"],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2 and "cannot write the runs there" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr


def test_compare_again_in_the_same_folder_keeps_only_its_own_runs(tmp_path):
    """An outside probe: a rerun with fewer controllers left the earlier runs (their log.npz
    and summary.json) beside tables that did not list them. They are removed and said so;
    nothing else in the folder is touched."""
    (tmp_path / "notes.txt").write_text("mine")

    def compare(kinds: str) -> subprocess.CompletedProcess:
        command = [*COMPARE, "example1", "--out", str(tmp_path), "--controllers", kinds, "--duration", "1"]
        proc = subprocess.run(command, capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr
        return proc

    assert "removed" not in compare("paper,lqr").stdout
    proc = compare("lqr")
    assert "removed 1 run of an earlier compare" in proc.stdout and "scenario/paper" in proc.stdout
    assert sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*.*")) == [
        "compare.csv",
        "compare.html",
        "compare.md",
        "compare.png",
        "notes.txt",
        "scenario/lqr/log.npz",
        "scenario/lqr/summary.json",
    ]
    check_table(tmp_path, ["scenario"], ["lqr"])


def test_a_compare_cut_short_leaves_the_earlier_one_whole(tmp_path, monkeypatch, example1):
    """An outside probe: the earlier compare's runs were removed before this one ran, so a
    compare interrupted (or failing) midway left the old tables listing runs that were gone.
    Now they are removed once the new tables are written, and only runs an earlier table
    listed: a run the user put in a controller's folder is left alone."""
    from formation_sim import compare as compare_module
    from session.session import Session

    compare_module.compare(example1, ["paper", "kanayama"], tmp_path, duration=1.0)
    table = (tmp_path / "compare.csv").read_text()
    mine = tmp_path / "corner++" / "lqr"
    mine.mkdir(parents=True)
    (mine / "summary.json").write_text("{}")
    real = Session.run

    def cut_short(self, duration=None):
        if self.scenario.controller.kind == "lqr":
            raise KeyboardInterrupt
        real(self, duration)

    monkeypatch.setattr(Session, "run", cut_short)
    with pytest.raises(KeyboardInterrupt):
        compare_module.compare(example1, ["paper", "lqr"], tmp_path, duration=1.0)
    assert (tmp_path / "compare.csv").read_text() == table
    assert (tmp_path / "scenario" / "kanayama" / "log.npz").is_file()
    monkeypatch.setattr(Session, "run", real)
    _, removed = compare_module.compare(example1, ["paper", "lqr"], tmp_path, duration=1.0)
    assert removed == ["scenario/kanayama"] and not (tmp_path / "scenario" / "kanayama").exists()
    assert (mine / "summary.json").read_text() == "{}"
