"""Record, replay, share (issue 14): the self-contained replay page, opened in chromium from
a file URL with the network blocked; `replay`, `export` (HTML, MP4, GIF) and the API's
download; the obstacles' history that the page draws."""

import json
import os
import re
import shutil
import subprocess
import sys
import urllib.request
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from server.local import CHROMIUM, CHROMIUM_FLAGS
from session.replay import RecordingError, load_run, page, recording
from sim.log import log_arrays, summary
from sim.simulation import Simulation

RUN = [sys.executable, "-m", "formation_sim"]
ARTIFACTS = Path(os.environ.get("ARTIFACTS", Path(__file__).resolve().parent.parent / "test-artifacts"))


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """Example 1 past its replan (36.5 s)."""
    out = tmp_path_factory.mktemp("ex1")
    proc = subprocess.run(
        [*RUN, "run", "example1", "--out", str(out), "--duration", "40"], capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr
    return out


def test_obstacle_history_is_logged_and_replayed(example1):
    with Simulation(replace(example1, duration=2.0)) as sim:
        sim.run(1.0)
        moved = [ob.translated(np.array([0.0, 3.0])) for ob in sim.obstacles]
        sim.set_obstacles(moved)
        sim.run(1.0)
        log, info = log_arrays(sim), summary(sim, 1.0)
    assert list(log["obstacle_t"]) == [0.0, 1.0]
    rec = recording(log, info)
    assert [e["kind"] for e in rec["events"]] == ["obstacles"] and rec["events"][0]["t"] == 1.0
    before, after = (np.array(s["items"][0]["poly"]) for s in rec["obstacles"])
    assert np.allclose(after.min(axis=0) - before.min(axis=0), [0.0, 3.0], atol=1e-3)


def test_obstacle_history_is_kept_with_the_records(example1):
    """A long-running server keeps the latest records only; the obstacle sets went on
    growing with every edit (a drag while running is one a step)."""
    with Simulation(replace(example1, duration=100.0), max_records=5) as sim:
        for k in range(20):
            sim.set_obstacles([ob.translated(np.array([0.0, 0.01 * k])) for ob in sim.obstacles])
            sim.step(plan=False)
        first = sim.records[0].t
        assert len(sim.obstacle_history) <= 6
        assert sim.obstacle_history[0][0] <= first < sim.obstacle_history[1][0]  # the set then in force
        assert sim.obstacle_history[-1][1] == tuple(sim.obstacles)


def test_recording_of_a_run(run_dir):
    log, info = load_run(run_dir)
    rec = recording(log, info)
    assert rec["n"] == 3 and rec["name"].startswith("Example 1")
    assert [e["kind"] for e in rec["events"]] == ["replan"] and rec["events"][0]["t"] == pytest.approx(36.5)
    # States thinned to 0.1 s, positions to the millimetre.
    assert np.allclose(np.diff(rec["dense_t"]), 0.1)
    k = int(np.searchsorted(log["dense_t"], 20.0))
    assert np.allclose(rec["pose"][200], np.round(log["dense_state"][k, :, :3], 3))
    assert len(rec["plans"]) == 1 and len(rec["obstacles"]) == 1
    json.dumps(rec, allow_nan=False)  # what the page parses: no NaN


def test_bad_logs_are_refused(tmp_path):
    with pytest.raises(RecordingError, match=r"no log\.npz"):
        load_run(tmp_path)
    (tmp_path / "log.npz").write_bytes(b"not a zip")
    with pytest.raises(RecordingError, match="not a log"):
        load_run(tmp_path)
    np.savez(tmp_path / "log.npz", t=np.zeros(3))
    with pytest.raises(RecordingError, match="missing state"):
        load_run(tmp_path)
    proc = subprocess.run(
        [*RUN, "export", str(tmp_path), "--html", str(tmp_path / "a.html")], capture_output=True, text=True
    )
    assert proc.returncode == 2 and "missing state" in proc.stderr
    proc = subprocess.run(
        [*RUN, "export", str(tmp_path), "--html", "/no/such/dir/a.html"], capture_output=True, text=True
    )
    assert proc.returncode == 2 and "no such directory" in proc.stderr


@pytest.mark.slow
def test_export_writes_html_mp4_and_gif(run_dir, tmp_path):
    import imageio_ffmpeg
    from PIL import Image

    html, mp4, gif = tmp_path / "run.html", tmp_path / "run.mp4", tmp_path / "run.gif"
    cmd = [*RUN, "export", str(run_dir), "--html", str(html), "--mp4", str(mp4), "--gif", str(gif)]
    proc = subprocess.run([*cmd, "--speed", "8", "--fps", "10"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert html.stat().st_size < 5e6
    # 40 s at 8x and 10 fps: a frame every 0.8 s, the first at 0 s.
    frames = 1 + int(40 * 10 / 8)
    assert imageio_ffmpeg.count_frames_and_secs(str(mp4))[0] == frames
    with Image.open(gif) as image:
        assert image.n_frames == frames
    assert not list(tmp_path.glob(".*"))  # no partial files left


@pytest.mark.slow
def test_replay_serves_the_page(run_dir):
    proc = subprocess.Popen([*RUN, "replay", str(run_dir), "--port", "0"], stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        url = re.search(r"http://\S+/", line).group(0)
        assert url.startswith("http://127.0.0.1:")
        body = urllib.request.urlopen(url, timeout=10).read().decode()
        assert "Example 1" in body and "RECORDING_BASE64" not in body
        with pytest.raises(urllib.error.HTTPError):
            urllib.request.urlopen(url + "other", timeout=10)
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        proc.stdout.close()


@pytest.mark.slow
@pytest.mark.skipif(not shutil.which(CHROMIUM), reason="Debian's chromium is not installed")
def test_the_page_opens_offline_from_a_file(run_dir, tmp_path):
    from playwright.sync_api import sync_playwright

    log, info = load_run(run_dir)
    file = tmp_path / "run.html"
    file.write_text(page(recording(log, info)))
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_FLAGS)
        try:
            context = browser.new_context(viewport={"width": 1600, "height": 1000}, offline=True)
            asked: list[str] = []
            context.route("**/*", lambda route: (asked.append(route.request.url), route.continue_()))
            tab = context.new_page()
            errors: list[str] = []
            tab.on("pageerror", lambda exc: errors.append(str(exc)))
            tab.on("console", lambda msg: errors.append(msg.text) if msg.type == "error" else None)
            tab.goto(file.as_uri())
            tab.wait_for_selector("body[data-ready='1']", timeout=30_000)
            assert errors == [] and [u for u in asked if not u.startswith("file:")] == []
            robots = tab.evaluate("window.sceneRobots()")
            assert [r["name"] for r in robots] == ["robot 1", "robot 2", "robot 3"]
            assert tab.evaluate("window.sceneObstacles()") == 1
            # The plots' series: every robot in each of the four plots' legends.
            labels = tab.locator(".u-legend .u-label").all_inner_texts()
            assert labels.count("robot 1") == 4 and "limit" in labels and "formation" in labels
            # Scrubbing: the robots go where the log has them at that time.
            tab.evaluate("window.showTime(20)")
            k = int(np.searchsorted(log["dense_t"], 20.0))
            shown = np.array([[r["x"], r["y"]] for r in tab.evaluate("window.sceneRobots()")])
            assert np.allclose(shown, log["dense_state"][k, :, :2], atol=2e-3)
            # The replan's marker jumps there.
            tab.locator("#markers button.replan").click()
            assert tab.evaluate("window.shownTime") == pytest.approx(36.5)
            assert "36.5 s" in tab.locator("#status").inner_text()
            ARTIFACTS.mkdir(parents=True, exist_ok=True)
            tab.screenshot(path=str(ARTIFACTS / "replay-page.png"))
        finally:
            browser.close()


def test_a_log_declaring_more_than_it_holds_is_refused_before_reading(tmp_path):
    """A 3.9 MB log.npz declaring a 4 GB array ended `export` in MemoryError."""
    import io
    import zipfile

    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False, "shape": (1 << 29,)})
    with zipfile.ZipFile(tmp_path / "log.npz", "w") as archive:
        archive.writestr("t.npy", header.getvalue() + bytes(64))
    with pytest.raises(RecordingError, match=r"t\.npy declares 4294967296 bytes"):
        load_run(tmp_path)
    proc = subprocess.run(
        [*RUN, "export", str(tmp_path), "--html", str(tmp_path / "a.html")], capture_output=True, text=True
    )
    assert proc.returncode == 2 and "declares" in proc.stderr and "Traceback" not in proc.stderr


def test_a_tampered_log_is_refused_in_words(run_dir, tmp_path):
    log = dict(np.load(run_dir / "log.npz"))
    log["obstacle_sets"] = np.array(["not json"])
    np.savez(tmp_path / "log.npz", **log)
    cmd = [*RUN, "export", str(tmp_path), "--html", str(tmp_path / "a.html")]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 2 and "cannot be replayed" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.parametrize("case", ["example2", "robots crossing"])
def test_the_replay_page_says_what_the_live_status_said(example1, case):
    """One renderer (issue 24): the replay page once put its own words together from the
    recording. Now the status after each step is `session.status`'s, from the log: the lines
    the live status showed after that step, its time included (but for the SDP timings the
    log keeps and the page leaves out). Example 2: the team layer and replans; robots 2 and 3
    of Example 1 started on each other's side with the team layer off: a collision."""
    from session.loop import SimulationLoop
    from session.status import moment_lines, moment_of
    from sim.scenario_file import find_scenario, load_scenario

    if case == "example2":
        sc, steps = load_scenario(find_scenario("example2")), 30
    else:
        start = example1.initial_states.copy()
        start[[1, 2]] = start[[2, 1]]
        sc = replace(example1, initial_states=start, controller=replace(example1.controller, keep_apart=False))
        steps = 12
    loop = SimulationLoop(sc, autoplay=False)
    try:
        live = [[line.words() for line in moment_lines(replace(moment_of(loop.snapshot), sdp_ms=None))]]
        for _ in range(steps):
            loop.step_once()
            live.append([line.words() for line in moment_lines(replace(moment_of(loop.snapshot), sdp_ms=None))])
        view, wall = loop.log_view()
        rec = recording(log_arrays(view), summary(view, wall))
    finally:
        loop.stop()
    replayed = [[rec["status"]["lines"][i] for i in at] for at in rec["status"]["at"]]
    assert replayed == live
    said = "\n".join(replayed[-1])
    if case == "example2":
        assert "team layer held 0 robot" not in said and "held back to keep apart from robot" in "\n".join(
            "\n".join(lines) for lines in replayed
        )
    else:
        assert "COLLISION (1): robot 2 overlapped robot 3 from t = " in said


def test_a_logs_replanning_events_read_back_as_the_engines(run_dir):
    """One form of a replanning event (issue 24): the log's columns read back
    (`sim.log.replan_events`) are the engine's ReplanEvents, and summary.json's and the API's
    dicts are theirs (`ReplanEvent.as_dict`)."""
    from sim.log import replan_events

    log, info = load_run(run_dir)
    events = replan_events(log)
    assert events and [e.as_dict() for e in events] == info["metrics"]["replan_events"]
    assert all(np.isfinite(e.min_clearance) for e in events if e.action == "new plan")


@pytest.mark.parametrize("flag", ["--html", "--gif"])
def test_export_onto_a_directory_says_so(run_dir, flag, capsys):
    """An outside probe: `export RUN --html RUN` ended in IsADirectoryError's traceback, and
    `--gif RUN` said "unknown file extension: .partial". Now exit 2, naming the mistake."""
    from formation_sim.cli import main

    assert main(["export", str(run_dir), flag, str(run_dir)]) == 2
    assert f"{run_dir} is a directory: name the file to write" in capsys.readouterr().err
