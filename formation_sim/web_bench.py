"""The web app's speed figures (part of `formation-sim bench`): how often the scene updates
while the simulation runs, with 3 and 12 robots and a real browser connected, and how long
after an obstacle is let go in the team's way the new plan shows."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace

import numpy as np

from formation_sim.bench import team_scenario
from server.app import create_app
from server.local import CHROMIUM, CHROMIUM_FLAGS, free_port, serving
from server.settings import Settings
from sim.obstacles import Obstacle
from sim.scenario import MAX_ROBOTS, Scenario

FRAME_RATE_JS = """() => new Promise(done => {
    let n = 0; const t0 = performance.now();
    function f(t) { n++; if (t - t0 < 2000) requestAnimationFrame(f); else done(n / ((t - t0) / 1000)); }
    requestAnimationFrame(f); })"""
"""The browser's own drawing rate over 2 s."""


@contextmanager
def _served(scenario: Scenario | None):
    http, viser_port = free_port(), free_port()
    app = create_app(Settings(port=http, viser_port=viser_port, autoplay=True, speed=1.0), scenario)
    with serving(app, http):
        yield app, f"http://127.0.0.1:{viser_port}/"


def _open(browser, url: str, app) -> object:
    page = browser.new_page(viewport={"width": 1200, "height": 800})
    page.goto(url)
    page.wait_for_selector("canvas", timeout=30000)
    while not app.state.scene.server.get_clients():
        time.sleep(0.1)
    return page


def run_web_bench(quick: bool = False) -> Iterator[str]:
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        yield "Web app: skipped (pip install playwright, and Debian's chromium, to measure it)"
        return
    seconds = 4.0 if quick else 8.0
    yield "Web app (server, scene and headless Debian chromium on this machine)"
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_FLAGS)
        for label, scenario in (("3 robots (Example 1)", None), ("12 robots", team_scenario(12))):
            with _served(scenario) as (app, url):
                page = _open(browser, url, app)
                time.sleep(1.0)
                scene = app.state.scene
                rates, start = [], time.monotonic()
                while time.monotonic() - start < seconds:
                    time.sleep(0.5)
                    rates.append(scene.updates_per_second or 0.0)
                fps = page.evaluate(FRAME_RATE_JS)
                snap = app.state.loop.snapshot
                yield (
                    f"  {label}: scene updates median {np.median(rates):.1f}/s (min {min(rates):.1f}, target >= 20) "
                    f"while simulating {snap.t:.1f} s; browser draws {fps:.0f} frames/s (software WebGL)"
                )
                page.close()
        with _served(None) as (app, url):
            page = _open(browser, url, app)
            loop, scene = app.state.loop, app.state.scene
            adopted, shown, replans = [], [], []
            for n in range(2 if quick else 5):
                time.sleep(1.5)
                # Let go on the reference the team follows, 8 s ahead (reference_path spans -10..30 s).
                centre = loop.snapshot.drawing.reference_path[int((10.0 + 8.0) / 0.25)] + np.array(
                    [0.0, 0.2 * (-1) ** n]
                )
                box = Obstacle.from_vertices(centre + np.array([[-0.6, -0.6], [0.6, -0.6], [0.6, 0.6], [-0.6, 0.6]]))
                made = loop.snapshot.plans_made
                let_go = time.monotonic()
                oid = loop.submit(lambda box=box: loop.session.add_obstacle(box)).result(timeout=30)
                while loop.snapshot.plans_made == made:
                    time.sleep(0.002)
                adopted.append(loop.snapshot.plan_adopted_at - let_go)
                while scene._plans_shown == made:  # the scene's own clock of its drawing
                    time.sleep(0.002)
                shown.append(scene.plan_latency)
                replans.append(loop.snapshot.events[-1].solve_time)
                loop.submit(lambda oid=oid: loop.session.remove_obstacle(oid)).result(timeout=30)
            yield (
                f"  obstacle let go in the way -> plan adopted after median {np.median(adopted) * 1e3:.0f} ms (its "
                f"solve median {np.median(replans) * 1e3:.0f} ms; it is planned from where the team will be a few "
                f"periods on, and adopted then); adopted -> shown in the scene median {np.median(shown) * 1e3:.0f} ms, "
                f"max {np.max(shown) * 1e3:.0f} ms (target <= 200 ms)"
            )
            page.close()
        yield from _replay_figures(browser, quick)
        browser.close()


def _replay_figures(browser, quick: bool) -> Iterator[str]:
    """Issue 14's figures: the replay page's size, build and load time for Example 1 and 12
    robots, the MP4 export's time, and the live timeline's scrubbing latency."""
    import tempfile
    from pathlib import Path

    from formation_sim.video import write_video
    from session.replay import page, recording
    from sim.log import log_arrays, summary
    from sim.scenario_file import BUNDLED_SCENARIOS, load_scenario
    from sim.simulation import Simulation

    yield "Replay (a whole run as one offline page; load: opened from a file in chromium until drawn)"
    ex1 = load_scenario(str(BUNDLED_SCENARIOS / "example1.toml"))
    cases = (("Example 1, 80 s", ex1, ex1.duration), ("12 robots, 40 s", team_scenario(12), 20.0 if quick else 40.0))
    with tempfile.TemporaryDirectory() as tmp:
        for label, scenario, duration in cases:
            with Simulation(scenario) as sim:
                sim.run(duration)
                log, info = log_arrays(sim), summary(sim, 1.0)
            start = time.perf_counter()
            text = page(recording(log, info))
            built = time.perf_counter() - start
            file = Path(tmp) / "run.html"
            file.write_text(text)
            loads = []
            for _ in range(2 if quick else 5):
                tab = browser.new_page(viewport={"width": 1600, "height": 1000})
                start = time.perf_counter()
                tab.goto(file.as_uri())
                tab.wait_for_selector("body[data-ready='1']", timeout=60000)
                loads.append(time.perf_counter() - start)
                draws = [
                    tab.evaluate(f"(window.showTime({t}), window.lastDrawMs)") for t in np.linspace(0, duration, 20)
                ]
                tab.close()
            yield (
                f"  {label}: {len(text.encode()) / 1e6:.2f} MB (target < 5 MB for Example 1), built in {built:.2f} s, "
                f"loads in {np.median(loads):.2f} s (median), a scrub redraws in {np.median(draws):.1f} ms"
            )
            if label.startswith("Example 1"):
                start = time.perf_counter()
                frames = write_video(recording(log, info), Path(tmp) / "run.mp4", "mp4")
                yield f"  MP4 of Example 1: {frames} frames (4x, 20 fps) in {time.perf_counter() - start:.1f} s"
    with _served(None) as (app, url):
        tab = _open(browser, url, app)
        loop, scene = app.state.loop, app.state.scene
        loop.call(lambda: loop.set_running(False))
        for _ in range(80):
            loop.call(loop.step_when_planned).result(timeout=120)
        waits = []
        for t in np.linspace(1.0, 39.0, 6 if quick else 20):
            scene.timeline.show(float(t))
            asked = scene.timeline.asked_at
            while scene.timeline_drawn_at < asked:
                time.sleep(0.002)
            waits.append(scene.timeline_drawn_at - asked)
        yield (
            f"  live timeline (40 s of Example 1): a move of the slider is drawn in the scene after median "
            f"{np.median(waits) * 1e3:.0f} ms, max {np.max(waits) * 1e3:.0f} ms (the recording rebuilt each time)"
        )
        tab.close()


def rss_mb() -> float:
    """This process's resident memory (MB), from /proc."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def run_soak(minutes: float = 10.0, max_records: int = 14400) -> Iterator[str]:
    """The server at full speed (100x) on the circle scenario, scene included, for
    `minutes`: its memory sampled every 30 s, and the growth as MB per minute (a fit over
    the samples after the first). Not part of the tests: it takes minutes."""
    from formation_sim.bench import SCENARIOS
    from sim.scenario_file import load_scenario

    scenario = replace(load_scenario(str(SCENARIOS / "circle.toml")), duration=1e5)  # never finishes
    http, viser_port = free_port(), free_port()
    settings = Settings(port=http, viser_port=viser_port, autoplay=True, speed=100.0, max_records=max_records)
    app = create_app(settings, scenario)
    yield f"Soak: circle scenario at 100x for {minutes:g} min, record cap {max_records}"
    samples = []
    with serving(app, http):
        start = time.monotonic()
        while (elapsed := time.monotonic() - start) < 60.0 * minutes:
            samples.append((elapsed / 60.0, rss_mb(), app.state.loop.snapshot.t))
            yield f"  {samples[-1][0]:5.1f} min: RSS {samples[-1][1]:7.1f} MB, simulated {samples[-1][2]:8.1f} s"
            time.sleep(min(30.0, max(0.0, 60.0 * minutes - elapsed)))
        samples.append(((time.monotonic() - start) / 60.0, rss_mb(), app.state.loop.snapshot.t))
    m, mb, _ = np.array(samples[1:]).T
    slope = float(np.polyfit(m, mb, 1)[0]) if len(m) > 1 else float("nan")
    yield f"  growth {slope:+.1f} MB/min (RSS {samples[0][1]:.0f} -> {samples[-1][1]:.0f} MB)"


def run_command_bench(quick: bool = False) -> Iterator[str]:
    """How long a command waits for the loop while it runs at 1x: pause/play, the speed, a
    weight change and an obstacle added far away and removed (all answered at once, as the
    API calls them) against a step, with 3, 50 and 64 robots (the most a scenario may have); and,
    paused, how long an edit that needs a plan takes to answer and the plan to be adopted."""
    from session.loop import SimulationLoop
    from sim.scenario_file import find_scenario, load_scenario

    looks = 5 if quick else 15
    yield f"Commands while the run plays at 1x (medians and max of {looks}; the step's own time for scale)"
    for label, scenario in (
        ("3 robots (Example 1)", load_scenario(find_scenario("example1"))),
        ("50 robots (team50)", load_scenario(find_scenario("team50"))),
        (f"{MAX_ROBOTS} robots", team_scenario(MAX_ROBOTS)),
    ):
        loop = SimulationLoop(scenario, autoplay=True)
        loop.start()
        try:
            waits = _command_waits(loop, looks)
            steps = len(loop.sim.records)
            step_s = loop.log_view()[1] / max(1, steps)
        finally:
            loop.stop()
        figures = ", ".join(f"{k} {np.median(v) * 1e3:.0f} ms (max {np.max(v) * 1e3:.0f})" for k, v in waits.items())
        yield f"  {label}: {figures}; a step takes {step_s * 1e3:.0f} ms ({steps} steps)"
    loop = SimulationLoop(load_scenario(find_scenario("example1")), autoplay=False)
    loop.start()
    try:
        lead = loop.snapshot.state[0]
        box = Obstacle.from_vertices(lead[:2] + np.array([[6.0, -0.6], [7.5, -0.6], [7.5, 0.6], [6.0, 0.6]]))
        start = time.perf_counter()
        loop.session.add_obstacle(box)
        answered = time.perf_counter() - start
        while loop.snapshot.plans_made == 0 and time.perf_counter() - start < 60.0:
            time.sleep(0.002)
        adopted = time.perf_counter() - start
    finally:
        loop.stop()
    yield (
        f"  paused, an obstacle put in the way: answered in {answered * 1e3:.0f} ms, "
        f"its plan adopted after {adopted * 1e3:.0f} ms (made on the planner's thread)"
    )


def _command_waits(loop, looks: int) -> dict[str, list[float]]:
    """Wall seconds each command took to answer, at different points of a step."""
    far = Obstacle.from_vertices(np.array([[500.0, 500.0], [501.0, 500.0], [501.0, 501.0]]))

    def added_and_removed() -> None:
        oid = loop.session.add_obstacle(far)  # as the API does, from another thread
        loop.session.remove_obstacle(oid)

    commands = {
        "pause/play": lambda: (loop.set_running(False), loop.set_running(True)),
        "speed": lambda: loop.set_speed(1.0),
        "weights": lambda: loop.session.update_weights(gamma=loop.snapshot.weights.gamma),
        "an obstacle added and removed": added_and_removed,
    }
    waits: dict[str, list[float]] = {what: [] for what in commands}
    while loop.snapshot.t < 3 * loop.scenario.period:
        time.sleep(0.01)
    for n in range(looks):
        time.sleep(0.137 * (1 + n % 3))
        for what, command in commands.items():
            start = time.perf_counter()
            command()
            waits[what].append(time.perf_counter() - start)
    return waits
