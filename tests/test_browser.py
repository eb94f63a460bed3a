"""The real thing in headless Debian chromium, driven by Playwright: the page loads without
console errors, the scene shows the robots, the log10 gamma slider moves the backend's weight,
and a real mouse drag of an obstacle's gizmo moves the obstacle and triggers a replan.
A screenshot is saved in test-artifacts/."""

import dataclasses
import json
import os
import re
import shutil
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import viser.transforms as tf
from PIL import Image

from server.app import create_app
from server.camera import TOP_DOWN
from server.local import CHROMIUM, CHROMIUM_FLAGS, free_port, serving
from server.settings import Settings
from server.viewer import GIZMO_SCALE
from sim.obstacles import Obstacle

pytestmark = pytest.mark.slow  # a real browser: tens of seconds

ARTIFACTS = Path(os.environ.get("ARTIFACTS", Path(__file__).resolve().parent.parent / "test-artifacts"))

if not shutil.which(CHROMIUM) and not os.environ.get("CI"):
    pytest.skip("Debian's chromium is not installed (apt-get install -y chromium)", allow_module_level=True)


def step(loop) -> None:
    """One period, as the Step button takes it: once the plan due first (made off the
    loop's thread) is in."""
    loop.call(loop.step_when_planned).result(timeout=120)


def wait_for(predicate, timeout: float, what: str):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture(scope="module")
def live():
    http_port, viser_port = free_port(), free_port()
    app = create_app(Settings(port=http_port, viser_port=viser_port, autoplay=False))
    with serving(app, http_port):
        yield app, f"http://127.0.0.1:{http_port}", f"http://127.0.0.1:{viser_port}"


@pytest.fixture
def browser():
    """A new chromium for each test: in one for the whole module, the page of the test after
    the six whole runs found no canvas on its third tab (software GL), and each test after it
    failed too, whereas each passed on its own."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_FLAGS)
        yield b
        b.close()


def camera_report(camera):
    """The page's last camera report, whole: viser replaces a client's camera state at each
    report, and its fields read one by one (wxyz, then position, then look_at) could come
    from two reports (in a CI run a followed team was put 2000 px off the canvas so)."""
    return camera._state


def aims_at_look_at(report) -> bool:
    """Whether a report's orientation points at its look_at (within 2.6 degrees)."""
    forward = tf.SO3(np.asarray(report.wxyz)).as_matrix()[:, 2]
    to = np.asarray(report.look_at) - np.asarray(report.position)
    return bool(forward @ to > 0.999 * np.linalg.norm(to))


class PageReports:
    """The camera reports a page sends, each copied as it comes in. This side's own puts
    write client.camera too, so a read of it right after one shows what was sent, not what
    the page has: a wait on it passed at once, a late report of the view before came in
    after, and that was taken for the start (a CI run: "follow changed the zoom", 22 m
    against 28.3 m, with the page in fact on 28.3 m all along)."""

    def __init__(self, client) -> None:
        self.seen: list = []

        @client.camera.on_update
        async def _(camera) -> None:  # on viser's event loop, as the report replaces the state
            s = camera._state
            self.seen.append(
                dataclasses.replace(s, position=s.position.copy(), look_at=s.look_at.copy(), wxyz=s.wxyz.copy())
            )

    def last(self):
        return self.seen[-1] if self.seen else None

    def offset(self) -> np.ndarray | None:
        """position - look_at of the last report, or None before any."""
        last = self.last()
        return None if last is None else last.position - last.look_at


def project(camera, canvas: dict, point: np.ndarray) -> tuple[float, float]:
    """Pixel of a world point: viser's camera follows OpenCV (P_world = R p_cam + t, +z ahead,
    +y down), with a vertical field of view. camera: a client's, or one report of it."""
    camera = getattr(camera, "_state", camera)  # one report: never fields of two
    r = tf.SO3(np.asarray(camera.wxyz)).as_matrix()
    pc = r.T @ (np.asarray(point, float) - camera.position)
    f = 0.5 * canvas["height"] / np.tan(camera.fov / 2)
    return canvas["x"] + canvas["width"] / 2 + f * pc[0] / pc[2], canvas["y"] + canvas["height"] / 2 + f * pc[1] / pc[2]


def drawn_radius(camera, canvas: dict, point: np.ndarray, radius: float) -> float:
    """How many pixels a disc of `radius` m at a world point spans (its radius) through the
    camera: far off along the view, a robot is a speck, on the canvas but not seen."""
    camera = getattr(camera, "_state", camera)
    r = tf.SO3(np.asarray(camera.wxyz)).as_matrix()
    depth = (r.T @ (np.asarray(point, float) - camera.position))[2]
    return 0.5 * canvas["height"] / np.tan(camera.fov / 2) * radius / depth if depth > 0 else 0.0


def test_scene_slider_and_drag(live, browser):
    app, http, scene_url = live
    loop, scene = app.state.loop, app.state.scene
    page = browser.new_page(viewport={"width": 1600, "height": 1000})
    problems = []
    page.on("console", lambda m: problems.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: problems.append(str(e)))

    # The page explains the tool and embeds the scene.
    page.goto(http + "/")
    assert "formation-sim" in page.title()
    page.wait_for_function("document.getElementById('status').textContent.includes('Example 1')", timeout=20000)

    page.goto(scene_url + "/")
    page.wait_for_selector("canvas", timeout=30000)
    client = wait_for(lambda: next(iter(scene.server.get_clients().values()), None), 30, "the scene's client")
    wait_for(lambda: client.camera.update_timestamp > 0, 10, "the client to report its camera")
    scene._follow_boxes[client.client_id].value = False
    put(scene, client, (-47.0, -8.0, 15.0), (-47.0, 1.0, 0.0))  # the team and, later, the box between the panels
    time.sleep(2.0)
    canvas = page.locator("canvas").first.bounding_box()

    # The robots are drawn where the camera says they are: those pixels change when the
    # robots are hidden, and come back when they are shown.
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    shot = ARTIFACTS / "browser-scene.png"

    def grab(path: Path) -> np.ndarray:
        page.screenshot(path=str(path))
        return np.asarray(Image.open(path).convert("RGB")).astype(int)

    shown = grab(shot)
    for robot in scene._robots:
        robot.visible = False
    time.sleep(1.0)
    hidden = grab(ARTIFACTS / "browser-robots-hidden.png")
    for robot in scene._robots:
        robot.visible = True
    for i in range(3):
        x, y = project(client.camera, canvas, np.r_[loop.snapshot.state[i, :2], 0.12])
        window = (slice(int(y) - 10, int(y) + 10), slice(int(x) - 10, int(x) + 10))
        changed = np.sum(np.abs(shown[window] - hidden[window]).sum(axis=-1) > 60)
        assert changed > 30, f"robot {i + 1} not drawn near ({x:.0f}, {y:.0f})"

    # A real drag of the gamma slider changes the backend's weight.
    thumb = page.locator("[role=slider][aria-valuenow='0.08']")  # log10 gamma, gamma = 1.2
    thumb.scroll_into_view_if_needed()
    track = page.locator(".mantine-Slider-root").filter(has=thumb).bounding_box()
    box = thumb.bounding_box()
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.mouse.down()
    page.mouse.move(track["x"] + 0.6 * track["width"], box["y"] + box["height"] / 2, steps=8)
    page.mouse.up()
    # 10^0.6 = 4.0 at 60% of the log10 slider from -3 to 3. Weights are taken at once, so the
    # values the drag passed through show first (2.88 was seen): wait for where it ended.
    wait_for(lambda: 3.0 < loop.snapshot.weights.gamma < 5.0, 10, "gamma to reach 4 (the drag's end)")

    # A real drag of an obstacle's gizmo: a box beside the path, pulled into it along -y.
    box = Obstacle.from_vertices(np.array([[-43.0, 4.0], [-41.5, 4.0], [-41.5, 5.5], [-43.0, 5.5]]))
    oid = loop.call(lambda: loop.session.add_obstacle(box))
    time.sleep(1.5)
    page.screenshot(path=str(ARTIFACTS / "browser-gizmo.png"))
    # The gizmo sits on the box's corner nearest the team, half a metre in, not at its centre.
    grip = np.r_[scene._obstacle_nodes[oid][0].position[:2], 0.0]
    assert np.linalg.norm(grip[:2] - np.array([-42.65, 4.35])) < 0.1, grip
    # The handles keep their size on the screen (GIZMO_SCALE px): the y arrow's shaft is
    # found along the screen direction of +y from the grip, half the handle's size out.
    at = np.array(project(client.camera, canvas, grip))
    along = np.array(project(client.camera, canvas, grip + np.array([0.0, 1.0, 0.0]))) - at
    start = at + 0.5 * GIZMO_SCALE * along / np.linalg.norm(along)
    end = start + np.array(project(client.camera, canvas, grip + np.array([0.0, -4.75, 0.0]))) - at
    page.mouse.move(*start)
    page.mouse.down()
    page.mouse.move(*end, steps=25)
    page.mouse.up()
    moved = wait_for(
        lambda: (
            abs(loop.snapshot.obstacles[oid].polygon(0.0).mean(axis=0)[1] - 4.75) > 2.0 and loop.snapshot.obstacles[oid]
        ),
        10,
        "the obstacle to move",
    )
    assert abs(moved.polygon(0.0).mean(axis=0)[1]) < 1.5  # now across the team's path
    for _ in range(3):
        step(loop)
    assert loop.snapshot.replans >= 1
    page.screenshot(path=str(ARTIFACTS / "browser-after-drag.png"))
    assert not problems, problems
    page.close()


def robots_off_view(loop, camera, canvas: dict) -> list[str]:
    """The robots that project off the canvas through `camera` (a client's, or one report)."""
    off = []
    for i, xy in enumerate(loop.snapshot.state[:, :2]):
        x, y = project(camera, canvas, np.r_[xy, 0.12])
        inside = canvas["x"] < x < canvas["x"] + canvas["width"] and canvas["y"] < y < canvas["y"] + canvas["height"]
        if not inside:
            off.append(f"robot {i + 1} is off the view at ({x:.0f}, {y:.0f})")
    return off


def wait_team_in_view(loop, client, canvas: dict, what: str, timeout: float = 30.0) -> None:
    """Wait until the page's camera (one whole report) has every robot on the canvas."""
    try:
        wait_for(lambda: not robots_off_view(loop, camera_report(client.camera), canvas), timeout, what)
    except AssertionError:
        raise AssertionError(f"{what}: {robots_off_view(loop, camera_report(client.camera), canvas)}") from None


def put(scene, client, position, look_at) -> None:
    """A pose for the page's camera, sent as the scene sends its own (it keeps what it put:
    a raw write from here let a late report of the view before it be taken for the view,
    and the follow or Reset turned the camera back to that)."""
    scene._put_camera(client, np.asarray(position, float), np.asarray(look_at, float))


def settled(client, position=None, target=None, timeout: float = 10.0) -> None:
    """Wait until the page's camera reports stop changing (and, if given, match a pose set):
    each pose sent is echoed back late, and a read in between sees a stale mixture."""
    last = None
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        now = np.r_[client.camera.position, client.camera.look_at]
        matches = position is None or np.allclose(now, np.r_[position, target], atol=0.05)
        if last is not None and np.allclose(now, last, atol=1e-3) and matches:
            return
        last = now
        time.sleep(0.5)
    raise AssertionError("the page's camera did not settle")


def newest_client(scene, known: set):
    client = wait_for(
        lambda: next((c for cid, c in scene.server.get_clients().items() if cid not in known), None),
        30,
        "the new page's scene client",
    )
    wait_for(lambda: client.camera.update_timestamp > 0, 10, "the client to report its camera")

    # The scene puts a new page's camera on the team (SceneView._open) as long as it reports
    # viser's default camera: a pose sent before the page could take it was once lost, and
    # the tab stayed at the default (or, with viser's initial camera set, was reset to it
    # later, over a pose set meanwhile: the view "turned" by 52.7 degrees).
    def offsets():  # as the opening view looks: the follow may have moved it since
        position, look_at = scene._initial_pose()
        return client.camera.position - client.camera.look_at, position - look_at

    try:
        wait_for(lambda: np.linalg.norm(np.subtract(*offsets())) < 1.0, 60, "the page's camera on the team")
    except AssertionError:
        seen, wanted = offsets()
        raise AssertionError(f"the page's camera looks along {seen}, not the opening view's {wanted}") from None
    return client


def test_follow_translates_and_a_late_page_sees_the_team(live, browser):
    """Follow keeps the view's angle (it once tilted a top-down view into a low chase view
    within 20 s), and a page opened mid-run starts on the team, not on the scenario's start."""
    app, _, scene_url = live
    loop, scene = app.state.loop, app.state.scene
    page = browser.new_page(viewport={"width": 1200, "height": 800})
    known = set(scene.server.get_clients())  # a closed page's client may linger a while
    page.goto(scene_url + "/")
    page.wait_for_selector("canvas", timeout=30000)
    client = newest_client(scene, known)
    assert scene.follows(client)  # each tab follows the team until it says otherwise
    team = loop.snapshot.state[:, :2].mean(axis=0)
    # Top-down, as the tab's button does it. Reports lag: right after it the tab still
    # reported the opening view, and the follow, translating that, turned it back (52.7°).
    reports = PageReports(client)
    scene.set_view("top", [client])

    direction = TOP_DOWN / np.linalg.norm(TOP_DOWN)
    sent = scene._sent[client.client_id].offset
    start_distance = float(np.linalg.norm(sent))
    wait_for(
        lambda: reports.offset() is not None and np.allclose(reports.offset(), sent, atol=0.05),
        30,
        "the page to report the top view",
    )
    assert -reports.offset() @ direction / start_distance > np.cos(np.radians(0.5)), "the top view looks straight down"
    loop.call(lambda: loop.set_speed(5.0))
    loop.call(lambda: loop.set_running(True))
    time.sleep(6.0)  # a run of some length, not a wait for a condition: nothing is read until it is over
    loop.call(lambda: loop.set_running(False))
    moved = loop.snapshot.state[:, :2].mean(axis=0) - team
    assert np.linalg.norm(moved) > 5.0, "the team should have driven on"
    # The page's own report once the follow has caught up with the paused team.
    centre = loop.snapshot.state[:, :2].mean(axis=0)
    wait_for(
        lambda: reports.last() is not None and np.linalg.norm(reports.last().look_at[:2] - centre) < 0.1,
        30,
        "the page to report a view on the team where it stopped",
    )
    offset = reports.offset()
    angle = np.degrees(np.arccos(np.clip(-offset @ direction / np.linalg.norm(offset), -1.0, 1.0)))
    assert angle < 2.0, f"follow turned the view by {angle:.1f} degrees"
    distance = float(np.linalg.norm(offset))
    assert abs(distance - start_distance) < 0.05 * start_distance, (
        f"follow changed the zoom: {start_distance:.2f} m to {distance:.2f} m"
    )
    canvas = page.locator("canvas").first.bounding_box()
    assert not robots_off_view(loop, reports.last(), canvas)
    page.close()

    # A page opened now starts where the team is: every robot within its canvas.
    late = browser.new_page(viewport={"width": 1200, "height": 800})
    known = set(scene.server.get_clients())
    late.goto(scene_url + "/")
    late.wait_for_selector("canvas", timeout=30000)
    late_client = newest_client(scene, known)
    wait_team_in_view(loop, late_client, late.locator("canvas").first.bounding_box(), "a page opened late on the team")
    late.screenshot(path=str(ARTIFACTS / "browser-late-open.png"))
    late.close()


def test_controls_plots_and_views_say_what_is_true(live, browser):
    """The issue's newcomer checks, on the DOM and on pixels: plots at least 480 x 240 px with
    distinct robot colours and seconds on x; the dropdown shows the loaded scenario; a refused
    weight goes back in its box with the reason; Reset and Load aim the view at the team; the
    top-down key looks straight down; the run pauses at the scenario's end and says so."""
    app, http, scene_url = live

    def api(method: str, path: str, body: dict | None = None) -> int:
        data = json.dumps(body or {}).encode()
        request = urllib.request.Request(http + path, data, {"content-type": "application/json"}, method=method)
        with urllib.request.urlopen(request, timeout=30) as response:
            return response.status

    loop, scene = app.state.loop, app.state.scene
    page = browser.new_page(viewport={"width": 1600, "height": 1000})
    known = set(scene.server.get_clients())
    page.goto(scene_url + "/")
    page.wait_for_selector("canvas", timeout=30000)
    client = newest_client(scene, known)
    for _ in range(4):
        step(loop)

    # Plots: closed to a strip at first (the scene comes first); opened, big enough, robots
    # in distinct colours that are not grey, seconds on the x axis.
    page.get_by_role("button", name="Expand column").first.click()  # the strip's +
    page.wait_for_function(
        "[...document.querySelectorAll('.uplot canvas')]"
        ".filter(c => c.getBoundingClientRect().width >= 480).length >= 4",
        timeout=30000,
    )
    for size in page.eval_on_selector_all(".uplot canvas", "cs => cs.map(c => c.getBoundingClientRect().toJSON())"):
        assert size["width"] >= 480 and size["height"] >= 240, size
    markers = page.eval_on_selector_all(
        ".uplot .u-legend .u-series .u-marker", "ms => ms.map(m => getComputedStyle(m).borderColor)"
    )
    robots = [m for m in markers if m not in ("rgb(0, 0, 0)", "rgba(0, 0, 0, 0)", "rgb(128, 0, 128)")]
    assert len(set(robots[:3])) == 3, markers
    for colour in robots[:3]:
        r, g, b = (int(v) for v in re.findall(r"\d+", colour)[:3])
        assert max(r, g, b) - min(r, g, b) > 40, f"{colour} is grey"
    plot = page.locator(".uplot .u-over").first.bounding_box()
    page.mouse.move(plot["x"] + 0.7 * plot["width"], plot["y"] + 0.5 * plot["height"])
    time.sleep(0.3)
    x_value = page.locator(".uplot .u-legend .u-series").first.locator(".u-value").inner_text()
    assert re.fullmatch(r"\d+(\.\d+)?", x_value.strip()), f"x axis value {x_value!r} is not in seconds"

    # A refused weight goes back in its box, and the status says why.
    before = loop.snapshot.weights.gamma
    shown = page.eval_on_selector_all("input", "is => is.map(i => i.value)")
    index = next(n for n, v in enumerate(shown) if re.fullmatch(r"[\d.]+", v) and float(v) == before)
    gamma = page.locator("input").nth(index)
    gamma.scroll_into_view_if_needed()
    gamma.fill("0")
    gamma.press("Enter")
    wait_for(lambda: gamma.input_value() == f"{before:g}", 10, f"gamma's box to go back to {before:g}")
    assert loop.snapshot.weights.gamma == before
    assert "gamma" in scene._notice
    page.wait_for_function("document.body.innerText.includes('Refused')", timeout=5000)

    # The top-down preset: key t in the 3D view looks straight down at the team.
    home = browser.new_page(viewport={"width": 1200, "height": 800})
    home.goto(http + "/")
    home.wait_for_function("document.getElementById('status').textContent.includes('real-time factor')")
    assert "-x" not in home.locator("#status").inner_text()  # it once read "real-time factor -x"
    home.close()

    def looks_down() -> bool:
        report = camera_report(client.camera)
        direction = report.look_at - report.position
        return direction[2] / np.linalg.norm(direction) < -0.99

    assert not looks_down()
    view = page.locator("canvas").first.bounding_box()
    page.mouse.click(view["x"] + 20, view["y"] + view["height"] - 20)  # the scene has the keys now
    page.keyboard.press("t")
    wait_for(looks_down, 10, "the key t to give a top-down view")
    put(scene, client, (-60.0, -12.0, 12.0), (-50.0, 0.0, 0.0))
    wait_for(lambda: not looks_down(), 10, "the view to turn back")
    assert api("POST", "/api/view/top") == 204  # the same through the API
    wait_for(looks_down, 30, "the API's top view")
    canvas = page.locator("canvas").first.bounding_box()
    wait_team_in_view(loop, client, canvas, "the top view on the team")

    # Far away, then Reset: the view comes back to the team.
    put(scene, client, (200.0, 200.0, 30.0), (200.0, 210.0, 0.0))
    wait_for(lambda: robots_off_view(loop, camera_report(client.camera), canvas), 30, "the view far away")
    loop.call(loop.reset)
    wait_team_in_view(loop, client, canvas, "Reset: the view back on the team")

    # Load a scenario: the dropdown shows it, the view is on its team.
    short = "example2"
    assert api("POST", "/api/scenario", {"name": short}) == 200
    page.wait_for_function(f"[...document.querySelectorAll('input')].some(i => i.value === '{short}')", timeout=10000)
    wait_for(lambda: len(scene._robots) == len(loop.snapshot.radii), 30, "the scene to draw the loaded team")
    wait_team_in_view(loop, client, canvas, "Load: the view on the new team")
    page.screenshot(path=str(ARTIFACTS / "browser-loaded.png"))

    # The run pauses at the scenario's end and the status says so.
    text = (
        "name = 'short'\n[simulation]\nperiod = 0.5\nduration = 2.0\n[[robots]]\ninitial = [0, 0, 0, 0, 0]\n"
        "[reference]\nkind = 'line'\nstart = [0.0, 0.0]\nspeed = 0.5\n"
    )
    assert api("POST", "/api/scenario", {"toml": text}) == 200
    assert api("PUT", "/api/speed", {"speed": 4.0}) == 200
    assert api("POST", "/api/play") == 200
    wait_for(lambda: loop.snapshot.finished, 20, "the run to finish")
    assert not loop.snapshot.running and loop.snapshot.t == 2.0
    page.wait_for_function("document.body.innerText.includes('scenario finished')", timeout=10000)
    page.screenshot(path=str(ARTIFACTS / "browser-finished.png"))
    page.close()


def test_timeline_scrubs_the_live_run(browser):
    """Issue 14: drag the timeline back and the scene shows the run as it was (robots, plan,
    the plots' marker, the status) while the simulation goes on; a marker's event in 'Jump
    to' goes there; Live comes back to now."""
    from sim.log import log_arrays

    http_port, viser_port = free_port(), free_port()
    app = create_app(Settings(port=http_port, viser_port=viser_port, autoplay=False))
    with serving(app, http_port):
        loop, scene = app.state.loop, app.state.scene
        for _ in range(82):  # 41 s: past Example 1's replan at 36.5 s
            step(loop)
        page = browser.new_page(viewport={"width": 1600, "height": 1000})
        known = set(scene.server.get_clients())
        page.goto(f"http://127.0.0.1:{viser_port}/")
        page.wait_for_selector("canvas", timeout=90000)
        client = newest_client(scene, known)
        wait_for(
            lambda: any(o.startswith("36.5 s: replan") for o in scene.timeline.jump.options),
            20,
            "the replan among the events",
        )
        events = len(scene.timeline.jump.options) - 1  # and any other (the team layer's)
        log = log_arrays(loop.call(loop.log_view)[0])

        # The time slider (the one that ends at the run's time), dragged to its start by keys.
        sliders = page.locator("[role=slider]")
        ends = sliders.evaluate_all("ss => ss.map(s => s.getAttribute('aria-valuemax'))")
        time_slider = sliders.nth(ends.index("41"))
        # Each event is a mark on the slider, the replan's at 36.5 s of 41.
        marks_js = """() => [...[...document.querySelectorAll('[role=slider]')]
            .find(s => s.getAttribute('aria-valuemax') === '41').closest('.mantine-Slider-root')
            .querySelectorAll('.mantine-Slider-markWrapper')]"""
        page.wait_for_function(f"({marks_js})().length === {events}", timeout=10000)
        offsets = page.evaluate(f"({marks_js})().map(m => m.style.getPropertyValue('--mark-offset'))")
        assert any(float(o.rstrip("%")) == pytest.approx(100 * 36.5 / 41, abs=0.1) for o in offsets), offsets
        loop.call(lambda: loop.set_running(True))  # the run goes on meanwhile
        time_slider.focus()
        page.keyboard.press("Home")
        wait_for(lambda: scene.timeline.shown == 0.0 and scene._drawn_time == 0.0, 10, "the timeline at 0 s")
        shown = np.array([robot.position[:2] for robot in scene._robots])
        assert np.allclose(shown, log["dense_state"][0, :, :2], atol=2e-3)
        assert np.ptp(scene._plan.points[..., :2]) == 0  # no plan yet at 0 s (an empty line is one point)
        wait_for(lambda: "Showing t = 0.00 s" in scene.status.content, 5, "the status to say what is shown")
        # The plots end at the time shown (redrawn on the scene's own beat: waited for).
        wait_for(lambda: scene.plots.u1.data[0][-1] == 0.0, 10, "the plots to end at 0 s")
        # A preset aims at the team shown (it once aimed at the live team, off the screen).
        scene._follow_boxes[client.client_id].value = False
        page.get_by_role("button", name="Fit team").click()
        then = log["dense_state"][0, :, :2]
        middle = 0.5 * (then.min(axis=0) + then.max(axis=0))
        wait_for(lambda: np.linalg.norm(client.camera.look_at[:2] - middle) < 0.1, 10, "Fit team on the team at 0 s")
        wait_for(lambda: loop.snapshot.t > 42.0, 20, "the run to go on")
        assert scene.timeline.shown == 0.0

        # Jump to the replan: the plan is drawn, the obstacle as it was.
        boxes = page.locator("input:not([type=hidden])")
        boxes.nth(boxes.evaluate_all("is => is.map(i => i.value)").index("-")).click()
        page.get_by_role("option", name="36.5 s", exact=False).first.click()
        wait_for(lambda: scene._drawn_time == 36.5, 10, "the jump to the replan")
        k = int(np.searchsorted(log["dense_t"], 36.5))
        shown = np.array([robot.position[:2] for robot in scene._robots])
        assert np.allclose(shown, log["dense_state"][k, :, :2], atol=2e-3)
        assert np.ptp(scene._plan.points[..., 0]) > 10 and len(scene._recorded_obstacles) == 1
        time.sleep(1.5)  # what the page shows, once software WebGL has drawn it
        page.screenshot(path=str(ARTIFACTS / "browser-timeline.png"))

        # Live: the robots where the run is now.
        page.get_by_role("button", name="Live").click()
        wait_for(lambda: scene.timeline.shown is None and scene._drawn_time is None, 10, "Live")

        def off_now() -> float:  # the robots drawn against where the run is (it goes on)
            shown = np.array([robot.position[:2] for robot in scene._robots])
            return float(np.linalg.norm(shown - loop.snapshot.state[:, :2], axis=1).max())

        wait_for(lambda: off_now() < 1.0, 10, "the robots drawn where the run is now")
        assert scene._recorded_obstacles == []
        page.close()


def test_copy_link_and_open_it(live, browser):
    """Issue 14: "Copy link" gives this set-up's link; opening it offers the set-up and loads
    it when the person confirms (issue 27), and a tampered one says why in the page (and
    loads nothing)."""
    app, http, _ = live
    loop = app.state.loop
    loop.call(lambda: loop.session.update_weights(gamma=3.0))
    context = browser.new_context(viewport={"width": 1200, "height": 800})
    context.grant_permissions(["clipboard-read", "clipboard-write"], origin=http)
    home = context.new_page()
    home.goto(http + "/")
    home.locator("#copy-link").click()
    home.wait_for_function("document.getElementById('link').value.includes('?setup=v1.')", timeout=10000)
    link = home.locator("#link").input_value()
    assert home.evaluate("navigator.clipboard.readText()") == link
    loop.call(lambda: loop.session.update_weights(gamma=1.2))

    # Opening it only offers it (a page elsewhere can send anyone to this address: it once
    # replaced the run at once); Dismiss loads nothing, Load it loads it.
    before = loop.snapshot.scenario_version
    home.goto(link)
    offer = home.locator("#link-offer")
    offer.wait_for(state="visible", timeout=10000)
    assert "gamma 3" in offer.inner_text() and "replaces the run" in offer.inner_text()
    assert loop.snapshot.scenario_version == before and loop.snapshot.weights.gamma == 1.2
    home.get_by_role("button", name="Dismiss").click()
    home.wait_for_function("document.getElementById('link-status').textContent.includes('not loaded')")
    assert loop.snapshot.scenario_version == before and "setup=" not in home.url
    home.goto(link)
    home.get_by_role("button", name="Load it").click()
    home.wait_for_function("document.getElementById('link-status').textContent.includes('loaded the')", timeout=10000)
    assert loop.snapshot.weights.gamma == 3.0 and loop.snapshot.t == 0.0
    assert "setup=" not in home.url and offer.is_hidden()  # a reload does not offer it again

    loaded = loop.snapshot.scenario_version
    home.goto(link[:-10] + "xyz")
    home.wait_for_function("document.getElementById('link-status').textContent.includes('cannot be used')")
    assert "damaged" in home.locator("#link-status").inner_text()
    assert loop.snapshot.scenario_version == loaded
    context.close()


def test_formation_changed_from_the_page_keeps_robots_apart(browser):
    """Issue 22: the Formation folder's shape and spacing, applied with the mouse and keys as
    a person would; the team reconfigures from where it is (robots crossing each other's
    paths: from Example 1's wedge to a column behind the leader, then line abreast) and the
    log the server hands out says no two discs ever touched, every robot at its place."""
    import io

    http_port, viser_port = free_port(), free_port()
    app = create_app(Settings(port=http_port, viser_port=viser_port, autoplay=False))
    with serving(app, http_port):
        loop, scene = app.state.loop, app.state.scene
        page = browser.new_page(viewport={"width": 1440, "height": 900})
        known = set(scene.server.get_clients())
        page.goto(f"http://127.0.0.1:{viser_port}/")
        page.wait_for_selector("canvas", timeout=30000)
        newest_client(scene, known)
        for _ in range(20):
            step(loop)
        for shape, spacing in (("column", "2"), ("line abreast", "1.8")):
            shape_box = page.locator("xpath=//*[normalize-space(text())='Shape']/following::input[1]")
            shape_box.scroll_into_view_if_needed()
            shape_box.click()
            page.get_by_role("option", name=shape, exact=True).click()
            spacing_box = page.locator("xpath=//*[normalize-space(text())='Spacing (m)']/following::input[1]")
            spacing_box.fill(spacing)
            spacing_box.press("Enter")
            page.get_by_role("button", name="Apply formation").click()
            wanted = (shape, float(spacing))
            wait_for(lambda w=wanted: loop.snapshot.formation == w, 20, f"the {shape} to be applied")
            page.wait_for_function(f"document.body.innerText.includes('formation: {shape}')", timeout=10000)
            for _ in range(60):  # 30 s to reconfigure
                step(loop)
        time.sleep(1.0)
        page.screenshot(path=str(ARTIFACTS / "browser-formation.png"))
        with urllib.request.urlopen(f"http://127.0.0.1:{http_port}/api/log.npz", timeout=60) as response:
            log = np.load(io.BytesIO(response.read()))
        assert list(log["formation_shape"]) == ["column", "line abreast"]
        assert np.min(log["separation"]) > 0.0, "two robots touched"
        off = np.linalg.norm(log["state"][-1, :, :2] - log["reference"][-1, :, :2], axis=1)
        assert off.max() < 0.1, off
        page.close()


def test_the_controller_is_picked_from_the_page(browser):
    """Issue 24: the Controller dropdown, as a person uses it: the law changes from the next
    step on, the status says so, and a change made elsewhere (the API's) shows in the box."""
    http_port, viser_port = free_port(), free_port()
    app = create_app(Settings(port=http_port, viser_port=viser_port, autoplay=False))
    with serving(app, http_port):
        loop, scene = app.state.loop, app.state.scene
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        known = set(scene.server.get_clients())
        page.goto(f"http://127.0.0.1:{viser_port}/")
        page.wait_for_selector("canvas", timeout=30000)
        newest_client(scene, known)
        box = page.locator("xpath=//*[normalize-space(text())='Controller']/following::input[1]")
        box.scroll_into_view_if_needed()
        box.click()
        page.get_by_role("option", name="lqr", exact=True).click()
        wait_for(lambda: loop.snapshot.controller == "lqr", 20, "the lqr controller to be taken")
        page.wait_for_function("document.body.innerText.includes('controller: lqr (a baseline)')", timeout=20000)
        step(loop)
        page.wait_for_function("document.body.innerText.includes('robot 1: lqr law')", timeout=20000)
        assert [r.controller for r in loop.sim.records] == ["lqr"]
        loop.call(lambda: loop.set_controller("kanayama"))
        wait_for(lambda: box.input_value() == "kanayama", 20, "the box to show the API's choice")
        page.close()


# -- Issue 23: the page shows the team -----------------------------------------------------
def scene_in(page, http: str):
    """The page at / and the scene's frame in it, once the scene's canvas is there."""
    page.goto(http + "/")
    page.wait_for_function("document.getElementById('scene').src.length > 0", timeout=30000)
    frame = page.frame_locator("#scene")
    frame.locator("canvas").first.wait_for(timeout=90000)  # tens of seconds on a loaded machine
    return next(f for f in page.frames if f.url.startswith(page.evaluate("document.getElementById('scene').src")))


def unseen_robots(
    frame, client, scene, offset=(0.0, 0.0), drawn: np.ndarray | None = None, least_px: float = 0.0, report=None
) -> list[str]:
    """The robots a person cannot see: each robot as drawn (x, y; by default where the scene
    has it now), projected through the camera the page reports, must land on the canvas and
    on nothing laid over it (the element at that pixel is the canvas itself), and be drawn
    at least `least_px` pixels in radius. offset: where the frame sits in the page. report:
    the camera report to look through (by default the last, taken once for all robots)."""
    canvas = frame.locator("canvas").first.bounding_box()
    report = camera_report(client.camera) if report is None else report
    drawn = np.array([robot.position[:2] for robot in list(scene._robots)]) if drawn is None else drawn
    points = [project(report, canvas, np.r_[xy, 0.12]) for xy in drawn]
    radii = scene.loop.snapshot.radii
    if len(radii) != len(drawn):  # a load under way: the scene still draws the team before it
        return [f"the scene draws {len(drawn)} robots, the run has {len(radii)}"]
    sizes = [drawn_radius(report, canvas, np.r_[xy, 0.12], r) for xy, r in zip(drawn, radii, strict=True)]
    local = [[x - offset[0], y - offset[1]] for x, y in points]
    tags = frame.evaluate(
        "(pts) => pts.map(([x, y]) => { const e = document.elementFromPoint(x, y); return e ? e.tagName : 'none'; })",
        local,
    )
    problems = []
    for i, ((x, y), tag, size) in enumerate(zip(points, tags, sizes, strict=True)):
        inside = canvas["x"] < x < canvas["x"] + canvas["width"] and canvas["y"] < y < canvas["y"] + canvas["height"]
        if not inside or tag != "CANVAS" or size < least_px:
            where = "off the canvas" if not inside else f"under {tag}" if tag != "CANVAS" else f"{size:.1f} px, a speck"
            problems.append(f"robot {i + 1} at ({x:.0f}, {y:.0f}) {where}")
    return problems


def smallest_drawn(frame, client, scene) -> float:
    """The radius (pixels) of the robot drawn smallest, where the scene has them now."""
    canvas = frame.locator("canvas").first.bounding_box()
    drawn = [np.r_[robot.position[:2], 0.12] for robot in list(scene._robots)]
    return min(drawn_radius(client.camera, canvas, p, a) for p, a in zip(drawn, scene.loop.snapshot.radii, strict=True))


def team_seen(frame, client, scene, offset, what: str, timeout: float = 20.0, least_px: float = 0.0) -> None:
    last: list[str] = []

    def seen() -> bool:
        nonlocal last
        last = unseen_robots(frame, client, scene, offset, least_px=least_px)
        return not last

    try:
        wait_for(seen, timeout, what)
    except AssertionError:
        raise AssertionError(f"{what}: {last}") from None


LAG = 10.0
"""How far (s) a page's camera report may lag the scene while it plays; paused, it must
catch up (team_seen)."""


class TeamDrawn:
    """Where the scene drew the team, sampled 20 times a second. A page draws the team as
    it was when it made its camera report, and on a loaded machine that report lagged the
    scene by seconds: at 10x speed the team had moved 10-20 m on, and a look that put the
    team of now through the camera of then found it off the canvas (a CI run failed so)."""

    def __init__(self, scene) -> None:
        self.samples: list[tuple[float, np.ndarray]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, args=(scene,), daemon=True)
        self._thread.start()

    def _sample(self, scene) -> None:
        while not self._stop.wait(0.05):
            self.samples.append((time.monotonic(), np.array([r.position[:2] for r in list(scene._robots)])))

    def when_looked_at(self, look_at: np.ndarray, within: float) -> np.ndarray | None:
        """The team as drawn when its middle was at `look_at` (where a following camera
        puts it), in the last `within` s; None if it was not there (within 1 m)."""
        now = time.monotonic()
        recent = [team for at, team in self.samples if now - at <= within and len(team)]
        if not recent:
            return None
        miss = [float(np.linalg.norm(team.mean(axis=0) - np.asarray(look_at)[:2])) for team in recent]
        return recent[int(np.argmin(miss))] if min(miss) < 1.0 else None

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()


def frame_offset(page) -> tuple[float, float]:
    box = page.locator("#scene").bounding_box()
    return box["x"], box["y"]


@pytest.mark.parametrize("size", [(1280, 720), (1440, 900), (1920, 1080), (900, 800)])
def test_the_scene_is_the_main_area_and_nothing_covers_it(live, browser, size):
    """At 1440x900 the docked plots left a 546 px canvas, the control panel floated over its
    right 320 px, and the camera put the team there. Now the canvas is at least 60% of a
    desktop window (the explanation and the plots folded away), and the control panel sits
    beside it: the canvas's middle, where the camera puts the team, is the canvas."""
    _, http, _ = live
    width, height = size
    page = browser.new_page(viewport={"width": width, "height": height})
    frame = scene_in(page, http)
    canvas = frame.locator("canvas").first.bounding_box()
    share = canvas["width"] * canvas["height"] / (width * height)
    if width >= 1280:
        assert share >= 0.6, f"the scene is {share:.0%} of the window"
    x0, y0 = frame_offset(page)
    for fx, fy in ((0.5, 0.5), (0.25, 0.5), (0.75, 0.5), (0.5, 0.25), (0.5, 0.75)):
        x, y = canvas["x"] + fx * canvas["width"] - x0, canvas["y"] + fy * canvas["height"] - y0
        tag = frame.evaluate("([x, y]) => document.elementFromPoint(x, y).tagName", [x, y])
        assert tag == "CANVAS", f"{tag} covers the canvas at {fx:.0%}, {fy:.0%}"
    # The explanation is a click away, and narrows the scene rather than covering it.
    page.get_by_role("button", name="About & keys").click()
    page.wait_for_function("!document.getElementById('about').hidden")
    assert page.locator("#about").bounding_box()["x"] + page.locator("#about").bounding_box()["width"] <= (
        page.locator("#scene").bounding_box()["x"] + 1
    )
    page.screenshot(path=str(ARTIFACTS / f"browser-layout-{width}x{height}.png"))
    page.close()


SHIPPED = sorted(p.stem for p in Path(__file__).resolve().parent.parent.joinpath("sim", "scenarios").glob("*.toml"))


@pytest.mark.parametrize("name", SHIPPED)
def test_every_robot_is_seen_through_a_whole_run(browser, name):
    """Issue 23: no robot was visible at t = 5-90 s of Example 1 at 1440x900, and with the
    plots folded the follow drifted the team under the panel by t = 62 s. Here, at
    1280x720 (the smallest desktop size), each shipped scenario is run to its end at 10x
    and every robot, as drawn and projected through the page's own camera, is on the
    visible, uncovered canvas at every look (twice a second while it plays, and at 16
    pauses spread over the run)."""
    from sim.scenario_file import find_scenario, load_scenario

    scenario = load_scenario(find_scenario(name))
    http_port, viser_port = free_port(), free_port()
    app = create_app(Settings(port=http_port, viser_port=viser_port, autoplay=False), scenario=scenario)
    with serving(app, http_port):
        loop, scene = app.state.loop, app.state.scene
        page = browser.new_page(viewport={"width": 1280, "height": 720})
        known = set(scene.server.get_clients())
        frame = scene_in(page, f"http://127.0.0.1:{http_port}")
        client = newest_client(scene, known)
        offset = frame_offset(page)
        team_seen(frame, client, scene, offset, f"{name} opened")
        # The follow moves the view and keeps its zoom: a team left behind drove off towards
        # the horizon, where each robot is on the canvas but a speck (example1 without the
        # follow ended 100 m off, drawn 1.3 px where it opened at 5.8 px).
        least = 0.5 * smallest_drawn(frame, client, scene)
        loop.call(lambda: loop.set_speed(10.0))
        drawn = TeamDrawn(scene)
        # The run is looked at while it plays, and it is paused at 16 points spread over
        # it so that every part of it is looked at however slowly each look is answered
        # (on a loaded machine a look took over 3 s, so a free run of 8 s got two looks).
        end = time.monotonic() + 120.0 + 10.0 * scenario.duration  # a loaded machine runs slower
        looks = unjudged = 0
        for stop in np.linspace(0.0, scenario.duration, 17)[1:]:
            loop.call(lambda: loop.set_running(True))
            while loop.snapshot.t < stop and not loop.snapshot.finished:
                assert time.monotonic() < end, f"{name} did not finish"
                report = camera_report(client.camera)
                problems = unseen_robots(frame, client, scene, offset, least_px=least, report=report)
                looks += 1
                if problems and not aims_at_look_at(report):
                    # Reported mid-move (its aim and its look_at disagree): not what the page
                    # settles on; the next look, and the paused ones, judge the view.
                    unjudged += 1
                    time.sleep(0.5)
                    continue
                if problems:  # the page's camera report may lag: the team as it was then
                    look_at = np.asarray(report.look_at)
                    then = drawn.when_looked_at(look_at, within=LAG)
                    assert then is not None, (
                        f"{name} at t = {loop.snapshot.t:.1f} s: the camera looks at {look_at[:2].round(2)}, "
                        f"where the team was not in the last {LAG:.0f} s: {problems}"
                    )
                    problems = unseen_robots(frame, client, scene, offset, then, least, report)
                assert not problems, f"{name} at t = {loop.snapshot.t:.1f} s: {problems}"
                time.sleep(0.5)
            loop.call(lambda: loop.set_running(False))
            # Paused, the follow has nothing to chase: the team must be seen once the
            # tab's camera report catches up with what the scene last put.
            at = f"{name} paused at t = {loop.snapshot.t:.1f} s"
            team_seen(frame, client, scene, offset, at, timeout=10.0, least_px=least)
            if loop.snapshot.finished:
                break
        drawn.stop()
        assert loop.snapshot.finished, f"{name} stopped at t = {loop.snapshot.t:.1f} s"
        assert unjudged <= looks / 2, f"{name}: {unjudged} of {looks} looks were reported mid-move"
        page.screenshot(path=str(ARTIFACTS / f"browser-run-{name}.png"))
        page.close()


@pytest.mark.parametrize("size", [(1920, 1080)])
def test_the_team_is_seen_after_reset_fit_load_a_late_page_and_the_scene_alone(browser, size):
    """After Reset, Load, Fit team, on a page opened mid-run and on /scene alone, every
    robot is on the uncovered canvas; Reset keeps the user's zoom; each tab has its own
    follow and presets (unticking it or pressing Top-down in one tab once did it in all)."""
    from sim.scenario_file import find_scenario, load_scenario

    width, height = size
    http_port, viser_port = free_port(), free_port()
    app = create_app(Settings(port=http_port, viser_port=viser_port, autoplay=False))
    http = f"http://127.0.0.1:{http_port}"
    with serving(app, http_port):
        loop, scene = app.state.loop, app.state.scene
        page = browser.new_page(viewport={"width": width, "height": height})
        known = set(scene.server.get_clients())
        frame = scene_in(page, http)
        client = newest_client(scene, known)
        offset = frame_offset(page)
        team_seen(frame, client, scene, offset, "the page opened")
        loop.call(lambda: loop.set_speed(5.0))
        loop.call(lambda: loop.set_running(True))
        wait_for(lambda: loop.snapshot.t > 20.0, 60, "the run to reach 20 s")

        # Zoom in by hand, then Reset: the team at once, at the same zoom.
        team = loop.snapshot.state[:, :2].mean(axis=0)
        loop.call(lambda: loop.set_running(False))
        put(scene, client, (team[0] - 6.0, team[1] - 5.0, 5.0), (team[0], team[1], 0.0))
        settled(client)
        distance = np.linalg.norm(client.camera.position - client.camera.look_at)
        loop.call(loop.reset)
        team_seen(frame, client, scene, offset, "after Reset")
        settled(client)
        assert abs(np.linalg.norm(client.camera.position - client.camera.look_at) - distance) < 0.1 * distance

        # Fit team from the tab's own View folder.
        scene._follow_boxes[client.client_id].value = False
        put(scene, client, (150.0, 150.0, 20.0), (150.0, 160.0, 0.0))
        settled(client)
        page.frame_locator("#scene").get_by_role("button", name="Fit team").click()
        team_seen(frame, client, scene, offset, "after Fit team")

        # Load another team: a view that follows goes to it.
        scene._follow_boxes[client.client_id].value = True
        loop.call(lambda: loop.load_scenario(load_scenario(find_scenario("circle"))))
        team_seen(frame, client, scene, offset, "after Load")
        loop.call(lambda: loop.set_running(True))
        wait_for(lambda: loop.snapshot.t > 10.0, 60, "the circle to run 10 s")

        # A page opened mid-run, and /scene alone: both on the team. The second tab's own
        # follow unticked and its Top-down pressed leave the first tab as it was.
        loop.call(lambda: loop.set_running(False))  # mid-run still; two pages in software GL are slow to open
        late = browser.new_page(viewport={"width": 1280, "height": 720})
        known = set(scene.server.get_clients())
        late_frame = scene_in(late, http)
        late_client = newest_client(scene, known)
        team_seen(late_frame, late_client, scene, frame_offset(late), "a page opened mid-run")
        alone = browser.new_page(viewport={"width": 1440, "height": 900})
        known = set(scene.server.get_clients())
        alone.goto(f"{http}/scene")  # redirected to the scene's own port
        alone.wait_for_selector("canvas", timeout=90000)
        alone_client = newest_client(scene, known)
        team_seen(alone.main_frame, alone_client, scene, (0.0, 0.0), "/scene alone at 1440x900")
        alone.screenshot(path=str(ARTIFACTS / "browser-scene-alone.png"))

        settled(client)
        before = np.r_[client.camera.position, client.camera.look_at]
        late.frame_locator("#scene").get_by_label("Camera follows the team").uncheck()
        wait_for(lambda: not scene.follows(late_client), 10, "the second tab's follow to be unticked")
        assert scene.follows(client)
        late.frame_locator("#scene").get_by_role("button", name="Top-down").click()
        wait_for(
            lambda: (d := late_client.camera.look_at - late_client.camera.position)[2] / np.linalg.norm(d) < -0.99,
            10,
            "the second tab to look down",
        )
        time.sleep(1.0)  # anything sent to the first tab would be echoed back by now
        assert np.allclose(np.r_[client.camera.position, client.camera.look_at], before, atol=1e-3)
        page.screenshot(path=str(ARTIFACTS / f"browser-views-{width}x{height}.png"))
        for p in (page, late, alone):
            p.close()


def _grab(page) -> np.ndarray:
    import io

    return np.asarray(Image.open(io.BytesIO(page.screenshot())).convert("RGB"))


def test_boxes_take_what_is_typed_and_obstacles_go_where_pointed(browser):
    """Issue 23: `1e3` became gamma = 13 and `2.5e1` 2.51, `1e-3` was refused as -13, `0,5`
    became 5, all silently; the speed controls stayed at 20 after the API set 50; nothing
    showed where a weight tips the SDPs; two "Add a box" stacked on one spot; no box could
    be put where one points."""
    http_port, viser_port = free_port(), free_port()
    app = create_app(Settings(port=http_port, viser_port=viser_port, autoplay=False))
    http = f"http://127.0.0.1:{http_port}"

    def api(method: str, path: str, body: dict) -> int:
        request = urllib.request.Request(
            http + path, json.dumps(body).encode(), {"content-type": "application/json"}, method=method
        )
        with urllib.request.urlopen(request, timeout=30) as response:
            return response.status

    with serving(app, http_port):
        loop, scene = app.state.loop, app.state.scene
        page = browser.new_page(viewport={"width": 1440, "height": 900})
        known = set(scene.server.get_clients())
        page.goto(f"http://127.0.0.1:{viser_port}/")
        page.wait_for_selector("canvas", timeout=90000)
        client = newest_client(scene, known)

        def box_of(label: str):
            return page.locator(f"xpath=//*[normalize-space(text())='{label}']/following::input[1]")

        gamma = box_of("gamma")
        gamma.scroll_into_view_if_needed()
        for text, value, shown in (("1e3", 1000.0, "1000"), ("2.5e1", 25.0, "25"), ("1e-3", 0.001, "0.001")):
            gamma.fill(text)
            gamma.press("Enter")
            wait_for(lambda value=value: loop.snapshot.weights.gamma == value, 20, f"{text} to set gamma")
            wait_for(lambda shown=shown: gamma.input_value() == shown, 20, f"the box to show {shown}")
        for text, words in (("0,5", "comma"), ("abc", "not a number")):
            gamma.fill(text)
            gamma.press("Enter")
            page.wait_for_function(f"document.body.innerText.includes({json.dumps(words)})", timeout=20000)
            wait_for(lambda: gamma.input_value() == "0.001", 20, "the box to show the value in force")
            assert loop.snapshot.weights.gamma == 0.001
        assert api("PUT", "/api/weights", {"gamma": 1.2}) == 200

        # The speed controls show the speed in force, whatever set it, over the API's range.
        speed = box_of("Speed (x real time)")
        for value, shown, log10 in ((50, "50", "1.7"), (0.05, "0.05", "-1.3")):
            assert api("PUT", "/api/speed", {"speed": value}) == 200
            wait_for(lambda shown=shown: speed.input_value() == shown, 20, f"the speed box to show {shown}")
            page.wait_for_selector(f"[role=slider][aria-valuenow='{log10}']", timeout=20000)

        # Where the SDPs solve, for the state now.
        page.get_by_role("button", name="Where do the SDPs solve?").click()
        page.wait_for_function('document.body.innerText.includes("every robot\'s SDP solves")', timeout=60000)
        assert re.search(r"gamma: [\d.e+-]+ to [\d.e+-]+", page.locator("body").inner_text())

        # Two adds: two boxes one after the other, each labelled with its id in the scene.
        before = set(loop.snapshot.obstacles)
        add = page.get_by_role("button", name="Add a box ahead of the team")
        add.click()
        wait_for(lambda: len(loop.snapshot.obstacles) == len(before) + 1, 20, "the first box")
        add.click()
        wait_for(lambda: len(loop.snapshot.obstacles) == len(before) + 2, 20, "the second box")
        new = [loop.snapshot.obstacles[o] for o in set(loop.snapshot.obstacles) - before]
        a, b = (ob.polygon(0.0) for ob in new)
        apart = np.any(a.min(axis=0) >= b.max(axis=0)) or np.any(b.min(axis=0) >= a.max(axis=0))
        assert apart, "two adds stacked the boxes"
        # Each is labelled with its id where it is: those pixels change when the labels go.
        page.screenshot(path=str(ARTIFACTS / "browser-labels.png"))
        time.sleep(1.0)  # software GL: what is drawn, drawn
        shown = _grab(page).astype(int)
        for oid in set(loop.snapshot.obstacles) - before:
            scene.labels[oid].visible = False
        time.sleep(1.0)
        hidden = _grab(page).astype(int)
        canvas = page.locator("canvas").first.bounding_box()
        for oid in set(loop.snapshot.obstacles) - before:
            grip = np.r_[scene._obstacle_nodes[oid][0].position[:2], 1.2]
            x, y = project(client.camera, canvas, grip)
            window = (slice(int(y) - 12, int(y) + 12), slice(int(x) - 5, int(x) + 60))
            assert np.sum(np.abs(shown[window] - hidden[window]).sum(axis=-1) > 60) > 20, f"{oid}'s label not drawn"
        for oid in set(loop.snapshot.obstacles) - before:
            scene.labels[oid].visible = True

        # Shift-click the ground: a box there, of the size asked for.
        scene._follow_boxes[client.client_id].value = False
        settled(client)
        canvas = page.locator("canvas").first.bounding_box()
        target = np.r_[loop.snapshot.state[0, :2] + np.array([4.0, -5.0]), 0.0]
        x, y = project(client.camera, canvas, target)
        assert page.evaluate("([x, y]) => document.elementFromPoint(x, y).tagName", [x, y]) == "CANVAS"
        before = set(loop.snapshot.obstacles)
        page.keyboard.down("Shift")
        page.mouse.click(x, y)
        page.keyboard.up("Shift")
        wait_for(lambda: len(loop.snapshot.obstacles) == len(before) + 1, 20, "the shift-click's box")
        (placed,) = (loop.snapshot.obstacles[o] for o in set(loop.snapshot.obstacles) - before)
        polygon = placed.polygon(loop.snapshot.t)
        assert np.linalg.norm(polygon.mean(axis=0) - target[:2]) < 0.3, polygon.mean(axis=0)
        assert np.allclose(np.ptp(polygon, axis=0), [1.5, 1.5])
        page.screenshot(path=str(ARTIFACTS / "browser-boxes.png"))
        page.close()


def test_markup_in_names_and_reasons_is_shown_as_text(browser):
    """Issue 27: viser's panels render raw HTML, and a scenario named with an iframe ran its
    script in the scene's page. A name, a refusal reason and a link's offer holding markup
    are shown as the text they are, in the scene and on the page."""
    from sim.scenario_file import parse_scenario

    name = '<img src=x onerror="window.hacked=1"><b id="bold">B</b> **md** _u_'
    toml = (Path(__file__).resolve().parent.parent / "sim" / "scenarios" / "example1.toml").read_text()
    toml = re.sub(r'^name = ".*"$', "name = " + json.dumps(name), toml, count=1, flags=re.M)
    http_port, viser_port = free_port(), free_port()
    app = create_app(Settings(port=http_port, viser_port=viser_port, autoplay=False))
    http = f"http://127.0.0.1:{http_port}"
    with serving(app, http_port):
        loop = app.state.loop
        loop.call(lambda: loop.load_scenario(parse_scenario(toml)))
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.goto(f"http://127.0.0.1:{viser_port}/")
        page.wait_for_selector("canvas", timeout=90000)
        page.wait_for_function(f"document.body.innerText.includes({json.dumps(name)})", timeout=30000)
        gamma = page.locator("xpath=//*[normalize-space(text())='gamma']/following::input[1]")
        gamma.scroll_into_view_if_needed()
        typed = '<i id="it">x</i>'
        gamma.fill(typed)
        gamma.press("Enter")
        page.wait_for_function(f"document.body.innerText.includes({json.dumps(repr(typed))})", timeout=30000)
        assert page.evaluate(
            "[!!document.getElementById('bold'), !!document.getElementById('it'), !!window.hacked]"
        ) == [
            False,
            False,
            False,
        ]

        home = browser.new_page(viewport={"width": 1280, "height": 800})
        home.goto(http + "/")
        home.wait_for_function(f"document.getElementById('status').textContent.includes({json.dumps(name)})")
        link = home.evaluate("fetch('/api/link').then(r => r.json()).then(b => b.link)")
        home.goto(link)
        home.locator("#link-offer").wait_for(state="visible", timeout=10000)
        assert name in home.locator("#link-what").inner_text()
        assert home.evaluate("[!!document.getElementById('bold'), !!window.hacked]") == [False, False]
        home.close()
        page.close()
