"""Hard to break: the cases an outside probe found, each kept as a test. The loop cannot
die or freeze, bad numbers never give a 500, the scene's GUI obeys the API's rules, and
request bodies are bounded however they arrive."""

import asyncio
import threading
import time

import numpy as np
import pytest

from server.app import create_app
from server.local import free_port
from server.settings import Settings
from sim.scenario import MAX_CORNERS
from tests.client import local_client


def make_app(**overrides):
    settings = dict(viser=False, autoplay=False, port=free_port(), viser_port=free_port())
    return create_app(Settings(**{**settings, **overrides}))


@pytest.fixture
def client():
    with local_client(make_app()) as c:
        yield c


def wait_for(predicate, seconds=5.0):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.02)
    return False


def test_a_failing_command_or_step_does_not_end_the_loop(client):
    loop = client.app.state.loop

    def boom():
        raise ZeroDivisionError("as a speed of 0 once did")

    with pytest.raises(ZeroDivisionError):
        loop.call(boom)
    original = loop._step

    def bad_step():
        loop._step = original
        raise OverflowError("as a wait of 5e11 s once did")

    loop.call(lambda: setattr(loop, "_step", bad_step))
    loop.call(lambda: loop.set_running(True))
    assert loop.alive
    t0 = client.get("/api/state").json()["t"]
    assert wait_for(lambda: client.get("/api/state").json()["t"] > t0 + 1.0)


def test_a_speed_change_applies_at_once(client):
    """speed 0.01 then 2 once left the loop waiting ~500 s for its next step."""
    assert client.put("/api/speed", json={"speed": 0.01}).status_code == 200
    client.post("/api/play")
    time.sleep(0.3)
    t0 = client.get("/api/state").json()["t"]
    assert client.put("/api/speed", json={"speed": 2}).status_code == 200
    assert wait_for(lambda: client.get("/api/state").json()["t"] >= t0 + 1.0, 3.0)


def test_a_command_the_loop_cannot_take_in_time_is_503_and_never_applied(client):
    from session.loop import LoopBusyError

    loop = client.app.state.loop
    loop.command_timeout = 0.3
    loop.submit(lambda: time.sleep(1.5))  # the loop is busy
    time.sleep(0.05)
    r = client.put("/api/formation", json={"shape": "column", "spacing": 2.0})
    assert r.status_code == 503 and "not applied" in r.json()["detail"]
    time.sleep(1.6)
    assert client.get("/api/formation").json()["shape"] == "scenario"
    with pytest.raises(LoopBusyError):
        loop.submit(lambda: time.sleep(1.0))
        loop.call(lambda: None, timeout=0.1)


def test_weights_and_obstacles_are_answered_at_once_beside_a_long_step(client):
    """A slider or PUT /api/weights once waited for the step under way (1.4-3.7 s on the
    heaviest set-up admitted), an obstacle added and removed up to 3.2 s with 64 robots:
    held here in a step until released, the edits are answered and shown, and the next
    step is taken with them."""
    loop = client.app.state.loop
    entered, release = threading.Event(), threading.Event()
    step, seen = loop.sim.step, []

    def long_step(**kwargs):
        seen.append((loop.sim.weights.gamma, len(loop.sim.obstacles)))
        entered.set()
        release.wait(60.0)
        return step(**kwargs)

    loop.command_timeout = 2.0  # the old code: a 503 once the held step outlasts it
    loop.call(lambda: setattr(loop.sim, "step", long_step))
    before = [o["id"] for o in client.get("/api/obstacles").json()]
    client.post("/api/play")
    assert entered.wait(30.0)
    try:
        r = client.put("/api/weights", json={"gamma": 3.0})
        assert r.status_code == 200 and r.json()["gamma"] == 3.0, r.text
        assert client.put("/api/weights", json={"q2": 2.5}).json() == {**r.json(), "q2": 2.5}
        box = {"vertices": [[20, 20], [21, 20], [21, 21], [20, 21]]}
        added = client.post("/api/obstacles", json=box)
        assert added.status_code == 201, added.text
        oid = added.json()["id"]
        moved = client.put(f"/api/obstacles/{oid}", json={"position": [30.5, 20.5]})
        assert moved.status_code == 200 and moved.json()["centre_now"] == [30.5, 20.5], moved.text
        assert client.delete(f"/api/obstacles/{before[0]}").status_code == 204
        assert not release.is_set() and len(seen) == 1  # the step is still held
        state = client.get("/api/state").json()
        assert state["weights"]["gamma"] == 3.0
        assert [o["id"] for o in client.get("/api/obstacles").json()] == [*before[1:], oid]
    finally:
        release.set()
    assert wait_for(lambda: len(seen) >= 2, 30.0)
    client.post("/api/pause")
    assert seen[0] == (1.2, len(before)) and seen[1] == (3.0, len(before))
    weights, centres = loop.call(
        lambda: ((loop.sim.weights.gamma, loop.sim.weights.q2), [o.centre(loop.sim.t) for o in loop.sim.obstacles])
    )
    assert weights == (3.0, 2.5)
    assert len(centres) == len(before) and np.allclose(centres[-1], [30.5, 20.5])


@pytest.mark.slow
def test_sustained_writes_do_not_starve_stepping(client):
    """40 clients writing once advanced the simulation 0.5 s in 60 s at speed 2. The pace
    with writers flooding the queue is compared with the pace without, on this machine now."""
    loop = client.app.state.loop
    client.put("/api/speed", json={"speed": 2})
    client.post("/api/play")
    time.sleep(0.5)

    def pace(seconds):
        t0, w0 = loop.snapshot.t, time.monotonic()
        time.sleep(seconds)
        return (loop.snapshot.t - t0) / (time.monotonic() - w0)

    quiet = pace(2.0)
    stop = threading.Event()

    def writer():
        # Each writer waits for its answer, as a request does: eight that only queued
        # commands spun on the GIL, and on a loaded machine starved the loop themselves.
        while not stop.is_set():
            loop.call(lambda: loop.session.update_weights(gamma=loop.sim.weights.gamma), timeout=30.0)

    threads = [threading.Thread(target=writer) for _ in range(8)]
    for th in threads:
        th.start()
    try:
        flooded = pace(2.0)
    finally:
        stop.set()
        for th in threads:
            th.join()
    assert quiet > 0.5 and flooded >= 0.4 * quiet, (quiet, flooded)


@pytest.mark.parametrize(
    ("url", "text"),
    [
        ("/api/weights", '{"gamma": NaN}'),
        ("/api/weights", '{"q1": Infinity}'),
        ("/api/weights", '{"r": 1e309}'),
        ("/api/speed", '{"speed": NaN}'),
        ("/api/speed", '{"speed": -Infinity}'),
        ("/api/obstacles/obstacle-1", '{"position": [NaN, 0]}'),
        ("/api/obstacles/obstacle-1", '{"delta": [1e309, 0]}'),
    ],
)
def test_non_finite_numbers_are_422_never_500(client, url, text):
    before = client.get("/api/state").json()
    r = client.put(url, content=text, headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text
    assert client.get("/api/state").json()["weights"] == before["weights"]


def test_non_finite_obstacle_velocity_is_422(client):
    body = '{"vertices": [[0, 0], [1, 0], [0, 1]], "velocity": [NaN, 0]}'
    r = client.post("/api/obstacles", content=body, headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text


def test_the_api_and_the_scenario_file_share_the_corner_limit(client):
    ring = [[float(np.cos(a)), float(np.sin(a))] for a in np.linspace(0, 2 * np.pi, MAX_CORNERS + 1)[:-1]]
    assert client.post("/api/obstacles", json={"vertices": ring}).status_code == 201
    more = [[float(np.cos(a)), float(np.sin(a))] for a in np.linspace(0, 2 * np.pi, MAX_CORNERS + 2)[:-1]]
    r = client.post("/api/obstacles", json={"vertices": more})
    assert r.status_code == 422 and str(MAX_CORNERS) in r.text, r.text


def test_a_chunked_body_is_bounded_as_it_streams(client):
    """Without Content-Length the 1 MB check once let three 300 MB bodies through."""
    sent = 0

    def chunks():
        nonlocal sent
        for _ in range(300):
            sent += 100_000
            yield b" " * 100_000

    r = client.post("/api/scenario", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413
    assert "over 1000000 bytes" in r.text


def test_the_gui_obeys_the_api_rules():
    """Values sent over the scene's websocket once bypassed validation: the scenario
    dropdown set to a path loaded any TOML on disk, r = 1e300 and speed -3 were applied.
    Each message goes in here by the path a websocket message takes."""
    from viser._messages import GuiUpdateMessage

    app = make_app(viser=True)
    with local_client(app) as c:
        scene = app.state.scene
        loop = app.state.loop
        scene.server.gui._resolve_client = lambda client_id: object()  # a client, as if connected

        def send(handle, value):
            message = GuiUpdateMessage(handle._impl.uuid, {"value": value})
            asyncio.run(scene.server.gui._handle_gui_updates("test-client", message))

        name = loop.snapshot.scenario_name
        # The scene's first frame puts the loaded scenario in the dropdown: wait for it.
        assert wait_for(lambda: scene._scenario_version == loop.snapshot.scenario_version, 15)
        send(scene.scenario, "../../../../tmp/evil")
        send(scene._load_button, None)
        refused = lambda text: next((m for m in scene.refusals if text in m), None)  # noqa: E731
        # Callbacks run on viser's pool, in any order: look for each refusal among all of them.
        assert wait_for(lambda: refused("no scenario '../../../../tmp/evil'"), 15), list(scene.refusals)
        assert loop.snapshot.scenario_name == name
        assert "/tmp" not in refused("no scenario").split("known:")[1]

        def refuses(handle, value, text):
            # One value at a time, as a person types them: a callback reads the control's
            # value when it runs, so three values sent at once were read as the last one
            # (or as the value put back meanwhile) on a loaded machine.
            before = sum(text in m for m in scene.refusals)
            send(handle, value)
            assert wait_for(lambda: sum(text in m for m in scene.refusals) > before, 15), (value, list(scene.refusals))

        refuses(scene.weight_boxes["r"], 1e300, "weight r must be")
        refuses(scene.weight_sliders["gamma"], float("nan"), "gamma: the slider's log10 value must be")
        refuses(scene.speed, 0.0, "speed must be")  # once a ZeroDivisionError that ended the loop
        refuses(scene.speed, -3.0, "speed must be")
        refuses(scene.speed, float("nan"), "speed must be")
        # A log10 slider at 1e300: once an OverflowError traceback and no message (issue 27).
        refuses(scene.weight_sliders["q1"], 1e300, "q1: the slider's log10 value must be")
        refuses(scene.speed_slider, 1e300, "speed: the slider's log10 value must be")
        time.sleep(0.3)  # anything wrongly applied would have reached the loop by now
        state = c.get("/api/state").json()
        assert state["weights"]["r"] == 1.0 and state["weights"]["q1"] == 2.0 and state["speed"] == 1.0
        assert loop.alive


def box_toml(x: float, y: float, extra: str = "") -> str:
    return f"[[obstacles]]\nvertices = [[{x}, {y}], [{x + 1}, {y}], [{x + 1}, {y + 1}], [{x}, {y + 1}]]\n{extra}"


ONE = "[[robots]]\ninitial = [0, 0, 0, 0, 0]\n"


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("a = " + "[" * 1000 + "]" * 1000 + "\n" + ONE, "nested too deeply|not valid TOML"),
        ("a" + ".a" * 20000 + " = 1\n" + ONE, "a key nested deeper than 32 levels"),  # 10 s in tomllib
        (ONE + box_toml(5, 0, "at_time = 1e300\n"), r"obstacles\[1\]\.at_time: must be >= -100000"),
        (
            ONE + box_toml(90000, 0, "velocity = [1000, 0]\n"),
            r"obstacles\[1\]: moving at 1000 m/s it leaves the 100000 m limit within the run's 60 s",
        ),
        (ONE + '[reference]\nkind = "circle"\nradius = 1e-300\n', r"reference\.radius: must be >= 0\.5"),
        ("[simulation]\nperiod = 1e-6\n" + ONE, r"simulation\.period: must be >= 0\.01"),
        (ONE + "".join(box_toml(5 + 2 * k, 0) for k in range(51)), "obstacles: at most 50"),
        (
            "[simulation]\nsubsteps = 1000\n"
            + "".join(ONE.replace("[0, 0,", f"[{-k}, 0,") for k in range(3))
            + "[formation]\nedges = [[1, 2], [1, 3]]\n"
            "offsets = [[-1, 0], [-2, 0]]\n"
            + "".join(box_toml(5 + 2 * k, 0, "velocity = [0.1, 0]\n") for k in range(20)),
            "cost: one step is 3 robots x 1000 substeps",
        ),
        (ONE + "[planner]\ntime_limit = 600\n", r"planner\.time_limit: must be > 0 and <= 60"),
        ("[weights]\ngamma = true\n" + ONE, r"weights\.gamma: expected a number"),
        ('[weights]\nq1 = "1.5"\n' + ONE, r"weights\.q1: expected a number"),
        ("[weights]\nr = 1e300\n" + ONE, r"weights\.r: must be >= 0\.001 and <= 1000"),
    ],
)
def test_scenario_files_that_once_crashed_or_froze_are_refused(text, match):
    """Each of these once gave a 500, a crash at the first step, or a server frozen for
    minutes; now a ScenarioError that names the field (422 over the API)."""
    import re

    from sim.scenario import ScenarioError
    from sim.scenario_file import parse_scenario

    with pytest.raises(ScenarioError) as err:
        parse_scenario(text)
    assert re.search(match, str(err.value)), str(err.value)


def test_a_bad_scenario_over_the_api_is_422(client):
    r = client.post("/api/scenario", json={"toml": ONE + box_toml(5, 0, "at_time = 1e300\n")})
    assert r.status_code == 422 and "at_time" in r.json()["detail"]


def test_obstacles_far_from_the_origin_are_where_they_are(client):
    """Beyond ~5 km an obstacle's centre was NaN (its corners taken for the clipping box's),
    so the scene raised every frame and "Add a box ahead" broke after t = 5050 s."""
    r = client.post("/api/obstacles", json={"vertices": [[6000, -1], [6002, -1], [6002, 1], [6000, 1]]})
    assert r.status_code == 201, r.text
    assert r.json()["centre_now"] == [6001.0, 0.0]
    oid = r.json()["id"]
    assert client.put(f"/api/obstacles/{oid}", json={"position": [90000, 5]}).json()["centre_now"] == [90000, 5]


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["run", "scenarios/example1.toml", "--out", "/proc/formation-sim-out", "--duration", "1"], "cannot write"),
        (["run", "/dev/zero", "--out", "/tmp/fs-zero", "--duration", "1"], "/dev/zero: over 4000000 bytes"),
        (["theorem", "scenarios/example1.toml", "--seed", "-1"], "--seed: expected a whole number >= 0"),
        (["serve", "--port", "99999"], "--port: expected a port from 0 to 65535"),
        (
            ["sweep", "scenarios/example1.toml", "--out", "/tmp/x", "--vary", "gamma=abc"],
            "sweep.weights.gamma: expected a number",
        ),
    ],
)
def test_the_command_line_refuses_bad_values_before_working(args, match):
    """These once gave a traceback, the first after the whole simulation (its result lost)."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    start = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "formation_sim", *args], capture_output=True, text=True, cwd=root)
    assert proc.returncode == 2, proc.stderr
    assert match in proc.stderr and "Traceback" not in proc.stderr
    assert time.monotonic() - start < 30  # refused at once, not after simulating


@pytest.mark.parametrize(
    ("headers", "code"),
    [
        ({"content-type": "text/plain"}, 415),  # a form or text post from any page once paused the run
        ({"content-type": "application/x-www-form-urlencoded"}, 415),
        ({"content-type": ""}, 415),
        ({"content-type": "application/json", "origin": "http://evil.example"}, 403),
        ({"content-type": "application/json", "host": "evil.example"}, 400),  # DNS rebinding
        ({"content-type": "application/json", "host": "evil.example:8000"}, 400),
    ],
)
def test_cross_site_control_is_refused(client, headers, code):
    r = client.post("/api/play", headers=headers)
    assert r.status_code == code, r.text
    assert client.get("/api/state").json()["running"] is False


def test_the_page_and_the_scene_origins_may_control(client):
    settings = client.app.state.settings
    for port in (settings.port, settings.viser_port):
        r = client.post("/api/pause", headers={"origin": f"http://127.0.0.1:{port}"})
        assert r.status_code == 200, r.text


def test_a_token_guards_every_request():
    app = make_app(token="s3cret")
    with local_client(app) as c:
        assert c.get("/api/state").status_code == 401
        assert c.get("/").status_code == 401
        assert c.get("/api/state", headers={"authorization": "Bearer s3cret"}).status_code == 200
        r = c.get("/?token=s3cret")  # the link `serve` prints: the page, and a cookie for what follows
        assert r.status_code == 200 and "formation_sim_token=s3cret" in r.headers["set-cookie"]
        assert c.get("/api/state").status_code == 200  # the cookie
        c.cookies.clear()
        assert c.post("/api/play", headers={"authorization": "Bearer wrong"}).status_code == 401


def test_the_scene_websocket_checks_origin_and_host():
    """The websocket accepted any Origin: any page could drive the GUI."""
    import websockets.sync.client as ws

    app = make_app(viser=True)
    with local_client(app):
        port = app.state.settings.viser_port
        url = f"ws://127.0.0.1:{port}"
        with pytest.raises(Exception, match="403"):
            ws.connect(url, origin="http://evil.example", subprotocols=["viser-v1.1.1"], open_timeout=5)
        with pytest.raises(Exception, match="403"):
            ws.connect(url, additional_headers={"Host": "evil.example"}, open_timeout=5)
        ok = ws.connect(url, origin=f"http://127.0.0.1:{port}", subprotocols=["viser-v1.1.1"], open_timeout=5)
        ok.close()
        # A message over 1 MiB closes the connection (viser took 50 MB: 45 MB GUI values were
        # stored and sent to every new tab); the scene still takes the next page.
        from websockets.exceptions import ConnectionClosed

        big = ws.connect(url, origin=f"http://127.0.0.1:{port}", subprotocols=["viser-v1.1.1"], open_timeout=5)
        with pytest.raises(ConnectionClosed) as closed:
            big.send(b"\0" * (2 << 20))
            while True:
                big.recv(timeout=10)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1009
        ws.connect(url, origin=f"http://127.0.0.1:{port}", subprotocols=["viser-v1.1.1"], open_timeout=5).close()


def test_two_tabs_pressing_play_at_once_leave_it_playing():
    """The button toggled: two tabs pressing Play at once left the run paused. One tab's
    own double press still toggles twice."""
    import types

    from viser._messages import GuiUpdateMessage

    app = make_app(viser=True)
    with local_client(app):
        scene, loop = app.state.scene, app.state.loop
        scene.server.gui._resolve_client = lambda client_id: types.SimpleNamespace(client_id=client_id)

        def press(tab: str) -> None:
            message = GuiUpdateMessage(scene.play._impl.uuid, {"value": True})
            asyncio.run(scene.server.gui._handle_gui_updates(tab, message))

        press("tab-a")
        assert wait_for(lambda: loop.snapshot.running, 10)
        press("tab-b")  # pressed on the "Play" it showed: the new label had not reached it yet
        time.sleep(0.5)  # a second toggle, if any, would have reached the loop by now
        assert loop.snapshot.running
        time.sleep(1.0)
        press("tab-a")
        assert wait_for(lambda: not loop.snapshot.running, 10)
        press("tab-a")
        assert wait_for(lambda: loop.snapshot.running, 10)


def test_a_busy_scene_port_is_reported_as_it_is():
    """viser moves to the next port when its own is taken, while /api/scene-port went on
    naming the configured one: the page could embed another server's scene."""
    import socket
    import urllib.request

    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    busy = taken.getsockname()[1]
    try:
        app = make_app(viser=True, viser_port=busy)
        with local_client(app) as c:
            port = c.get("/api/scene-port").json()["port"]
            assert port != busy
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=5) as r:
                assert r.status == 200
    finally:
        taken.close()


def test_state_answers_while_every_worker_thread_waits_on_a_busy_loop(client):
    """With 40 requests waiting on the loop, GET /api/state once waited 60 s for a thread."""
    loop = client.app.state.loop
    loop.submit(lambda: time.sleep(3.0))
    time.sleep(0.05)
    waiting = [threading.Thread(target=lambda: client.put("/api/weights", json={"q1": 2.0})) for _ in range(45)]
    for th in waiting:
        th.start()
    time.sleep(0.3)
    start = time.monotonic()
    assert client.get("/api/state").status_code == 200
    assert time.monotonic() - start < 1.5
    for th in waiting:
        th.join()


@pytest.mark.slow
def test_a_slow_plan_never_stalls_the_running_loop(monkeypatch):
    """The plan was solved on the loop's thread: the simulation and the scene stood still
    while it solved. Now, with planning made 2 s slow, the simulated time and the scene go
    on at pace meanwhile, and the plan is adopted at the sample it was posed for."""
    import session.loop as loop_module

    real = loop_module.solve_need
    solving = threading.Event()

    def slow(need):
        solving.set()
        time.sleep(2.0)
        return real(need)

    monkeypatch.setattr(loop_module, "solve_need", slow)
    app = make_app(viser=True, autoplay=True)
    with local_client(app) as c:
        loop, scene = app.state.loop, app.state.scene
        assert wait_for(lambda: loop.snapshot.t >= 2.0, 10.0)
        lead = loop.snapshot.state[0]
        box = [[lead[0] + 14, -0.6], [lead[0] + 15.5, -0.6], [lead[0] + 15.5, 0.6], [lead[0] + 14, 0.6]]
        assert c.post("/api/obstacles", json={"vertices": box}).status_code == 201
        assert solving.wait(5.0)
        t0, w0 = loop.snapshot.t, time.monotonic()
        time.sleep(1.5)  # the solve is under way
        assert loop.snapshot.replans == 0
        advanced = loop.snapshot.t - t0
        assert advanced >= 0.6 * (time.monotonic() - w0)  # the simulation keeps pace at 1x
        assert (scene.updates_per_second or 0) >= 20
        assert wait_for(lambda: loop.snapshot.replans == 1, 10.0)
        event = loop.snapshot.events[-1]
        assert event.action == "new plan"
        plan = loop.sim.avoidance.plan
        assert plan.t0 > event.t  # posed ahead, for where the team would be when adopted


def test_a_drag_moves_the_obstacle_once_when_let_go():
    """Each drag update once started a full replan (a 3 s drag logged 4 plans and 11
    failed attempts) and re-created the gizmo under the cursor."""
    app = make_app(viser=True)
    with local_client(app):
        scene, loop = app.state.scene, app.state.loop
        oid = next(iter(loop.obstacles))
        before, events = loop.obstacles[oid], len(loop.snapshot.events)
        assert wait_for(lambda: oid in scene._obstacle_nodes)  # the scene has drawn it
        control = scene._obstacle_nodes[oid][0]
        start = np.asarray(control.position[:2], float)  # the gizmo, on the part nearest the team
        scene._dragged(oid, "start", start)
        for k in range(20):
            scene._dragged(oid, "update", start + np.array([0.0, -0.3 * k]))
        time.sleep(0.3)
        assert loop.obstacles[oid] is before and len(loop.snapshot.events) == events
        scene._dragged(oid, "end", start + np.array([0.0, -6.0]))
        assert wait_for(lambda: loop.obstacles[oid] is not before)
        assert loop.obstacles[oid].centre(0.0) == pytest.approx(before.centre(0.0) + np.array([0.0, -6.0]))
        assert len(loop.snapshot.events) <= events + 1  # one change, at most one attempt
        assert wait_for(lambda: scene._obstacle_nodes[oid][1] is loop.obstacles[oid])
        assert scene._obstacle_nodes[oid][0] is control  # the same gizmo, moved


def test_plot_colours_are_css():
    """Robot series were stroked with "rgb(np.int64(220), ...)": faint grey lines, blank swatches."""
    import re

    from session.drawing import css_colour

    for i in range(12):
        assert re.fullmatch(r"rgb\(\d{1,3}, \d{1,3}, \d{1,3}\)", css_colour(i)), css_colour(i)
    assert len({css_colour(i) for i in range(6)}) == 6


def test_the_run_pauses_at_the_scenarios_end_and_can_go_on(client):
    """Example 1 at 80 s once ran on to 129 s with no word."""
    text = "[simulation]\nduration = 3.0\n[[robots]]\ninitial = [0, 0, 0, 0, 0]\n"
    assert client.post("/api/scenario", json={"toml": text}).status_code == 200
    client.put("/api/speed", json={"speed": 20})
    client.post("/api/play")
    assert wait_for(lambda: client.get("/api/state").json()["finished"], 10.0)
    s = client.get("/api/state").json()
    assert s["t"] == 3.0 and not s["running"]
    client.post("/api/play")  # carries on past the end
    assert wait_for(lambda: client.get("/api/state").json()["t"] > 4.0, 10.0)
    assert client.get("/api/state").json()["running"]


def test_a_move_of_the_timeline_is_not_lost_to_the_live_follow():
    """viser sets a slider's value from the client and then calls back; the scene's frame,
    following the run, once set the value in between, and the callback read the run's time:
    a press of Home on the live timeline was lost under load (the browser test flaked)."""
    import viser
    from viser import GuiEvent

    from server.viewer import Timeline
    from session.loop import SimulationLoop
    from sim.scenario_file import find_scenario, load_scenario

    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    loop = SimulationLoop(load_scenario(find_scenario("example1")), autoplay=False)
    timeline = Timeline(server.gui, loop)
    try:
        for _ in range(4):
            loop.step_once()
        timeline.refresh(loop.snapshot)
        assert timeline.slider.value == pytest.approx(2.0)  # live: the slider follows the run
        time.sleep(0.01)
        slider = timeline.slider._impl  # what viser does with a client's move, before calling back
        slider.value, slider.update_timestamp = 0.0, time.time()
        loop.step_once()
        timeline.refresh(loop.snapshot)  # a frame in between
        for callback in slider.update_cb:
            callback(GuiEvent(client_id=1, client=object(), target=timeline.slider))
        assert timeline.shown == 0.0
        timeline.show(float("nan"))  # a websocket message: it once showed "t = nan s"
        assert timeline.shown == 0.0
        timeline.go_live()
        timeline.refresh(loop.snapshot)
        assert timeline.shown is None and timeline.slider.value == pytest.approx(2.5)
    finally:
        timeline.close()
        server.stop()


def test_a_scenario_from_a_file_is_named_in_the_dropdown(tmp_path):
    """`serve --scenario FILE` left the dropdown on the first bundled scenario ('circle')
    while the status named the file's: a newcomer read the wrong one."""
    from viser._messages import GuiUpdateMessage

    from sim.scenario_file import BUNDLED_SCENARIOS

    path = tmp_path / "mine.toml"
    text = (BUNDLED_SCENARIOS / "example1.toml").read_text()
    path.write_text(text.replace('name = "Example 1: static obstacle"', 'name = "my own"'))
    app = make_app(viser=True, scenario=str(path))
    with local_client(app):
        scene, loop = app.state.scene, app.state.loop
        assert wait_for(lambda: scene._scenario_version == loop.snapshot.scenario_version, 15)
        assert scene.scenario.value == "file: my own" and "example1" in scene.scenario.options
        scene.server.gui._resolve_client = lambda client_id: object()  # a client, as if connected
        message = GuiUpdateMessage(scene._load_button._impl.uuid, {"value": None})
        asyncio.run(scene.server.gui._handle_gui_updates("test-client", message))
        assert wait_for(lambda: any("came from a file" in m for m in scene.refusals), 15), list(scene.refusals)
        assert loop.snapshot.scenario_name == "my own"


def test_a_scenario_that_cannot_be_built_leaves_the_run_as_it_was(monkeypatch):
    """The old simulation was closed and the new scenario taken before the new simulation
    was built: a failure there left the loop half-switched, every command a 500."""
    import session.session
    from session.loop import SimulationLoop
    from sim.scenario_file import find_scenario, load_scenario

    loop = SimulationLoop(load_scenario(find_scenario("example1")), autoplay=False)
    try:
        loop.step_once()
        before = (loop.scenario.name, loop.sim.t, loop.scenario_version)

        def broken(*args, **kwargs):
            raise RuntimeError("cannot build this one")

        monkeypatch.setattr(session.session, "Simulation", broken)
        with pytest.raises(RuntimeError, match="cannot build"):
            loop.load_scenario(load_scenario(find_scenario("circle")))
        monkeypatch.undo()
        assert (loop.scenario.name, loop.sim.t, loop.scenario_version) == before
        loop.step_once()  # the old run still steps
        assert loop.sim.t == pytest.approx(before[1] + loop.scenario.period)
    finally:
        loop.stop()


def test_a_paused_edit_or_step_never_holds_commands_while_it_plans(monkeypatch):
    """Issue 27: paused, an obstacle put in the way, or a Step, made its plan on the loop's
    thread, so every command (from every tab) waited for the solve: up to the planner's
    time limit on a heavy set-up. Here the plan is held until the test lets it go; the
    edit, a Step and the state answer meanwhile, and once let go the plan is adopted at
    the sample it was posed for and the Step is taken after it."""
    import sim.avoidance as avoidance

    real, let_go, solving = avoidance.replan, threading.Event(), threading.Event()
    held_by_the_test = []

    def held(request):
        solving.set()
        held_by_the_test.append(let_go.wait(30.0))  # old code: the loop thread itself waits here
        return real(request)

    monkeypatch.setattr(avoidance, "replan", held)
    with local_client(make_app()) as c:
        loop = c.app.state.loop
        lead = loop.snapshot.state[0]
        box = [[lead[0] + 6, -0.6], [lead[0] + 7.5, -0.6], [lead[0] + 7.5, 0.6], [lead[0] + 6, 0.6]]
        assert c.post("/api/obstacles", json={"vertices": box}).status_code == 201
        assert solving.wait(10.0)
        snap = loop.call(loop.step_once)  # the scene's Step button
        assert snap.t == 0.0 and snap.planning and snap.steps_wanted == 1
        answers = []  # the API's Step waits for its step, without holding the loop
        api_step = threading.Thread(target=lambda: answers.append(c.post("/api/step").json()))
        api_step.start()
        assert wait_for(lambda: loop.snapshot.steps_wanted == 2, 10.0)
        state = c.get("/api/state").json()
        assert state["planning"] and state["steps_wanted"] == 2 and state["t"] == 0.0
        assert c.put("/api/speed", json={"speed": 2.0}).status_code == 200
        let_go.set()
        api_step.join(30.0)
        assert held_by_the_test and all(held_by_the_test)
        period = loop.scenario.period
        assert answers and answers[0]["t"] == pytest.approx(2 * period) and answers[0]["replans"] == 1
        snap = loop.snapshot
        assert snap.events[-1].action == "new plan" and not snap.planning and snap.steps_wanted == 0
        assert loop.sim.avoidance.plan.t0 == 0.0  # posed for the paused sample itself
        assert not snap.running and snap.speed == 2.0


def test_finding_the_weight_bands_never_holds_the_loop(monkeypatch):
    """The bands (a few seconds of SDPs, more for a large team) were found on the loop's
    thread: the run and every command waited. Here one band is held until the test lets
    it go; meanwhile the loop steps and answers, and the bands found are for the state
    at the press."""
    from sim.simulation import Simulation

    real, let_go, asked = Simulation.weight_band, threading.Event(), threading.Event()

    def held(self, name):
        asked.set()
        let_go.wait(30.0)
        return real(self, name)

    monkeypatch.setattr(Simulation, "weight_band", held)
    with local_client(make_app()) as c:
        loop = c.app.state.loop
        for _ in range(4):
            c.post("/api/step")
        bands = loop.call(loop.weight_bands, timeout=5.0)
        assert asked.wait(10.0)
        assert c.post("/api/step").json()["t"] == pytest.approx(5 * loop.scenario.period)
        let_go.set()
        t, found = bands.result(timeout=60.0)
        assert t == pytest.approx(4 * loop.scenario.period) and set(found) == {"q1", "q2", "q3", "r", "gamma"}
        assert found["gamma"] is not None and found["gamma"].holds_now


def test_pause_and_speed_answer_at_once_beside_a_long_step(monkeypatch):
    """Play, pause and the speed went through the loop's queue, behind the step under way:
    with a large team (a step of 50 robots takes over a second here) a Pause waited for
    it. Here a step is held until the test lets it go; Pause and a speed answer meanwhile,
    and the held step is the last one taken."""
    from sim.simulation import Simulation

    real, let_go, holding = Simulation.step, threading.Event(), threading.Event()
    held_by_the_test = []

    def step(self, plan=True):
        if self.t >= 1.0 and not let_go.is_set():
            holding.set()
            held_by_the_test.append(let_go.wait(30.0))  # old code: a Pause queued behind this
        return real(self, plan)

    monkeypatch.setattr(Simulation, "step", step)
    with local_client(make_app()) as c:
        loop = c.app.state.loop
        c.put("/api/speed", json={"speed": 100.0})
        c.post("/api/play")
        assert holding.wait(30.0)
        held_at = loop.snapshot.t
        paused = c.post("/api/pause").json()
        assert paused["running"] is False and paused["t"] == held_at
        assert c.put("/api/speed", json={"speed": 0.5}).json()["speed"] == 0.5
        let_go.set()
        assert wait_for(lambda: loop.snapshot.t > held_at, 30.0)
        assert held_by_the_test == [True]
        time.sleep(0.3)  # would it take another step? (it must not)
        snap = loop.snapshot
        assert snap.t == pytest.approx(held_at + loop.scenario.period) and not snap.running and snap.speed == 0.5


def test_a_value_typed_is_not_lost_to_the_controls_following_the_run(monkeypatch):
    """The controls follow every snapshot; a value sent from a browser was read from the
    control when viser's thread pool got to its callback, so a frame that had put the
    controls back in between made it silently lost (the GUI test flaked under load: no
    refusal of r = 1e300). Here viser's pool runs nothing until the frame has put the
    box back; the value sent is still the one refused."""
    from concurrent.futures import Future

    from viser._messages import GuiUpdateMessage

    from server.viewer import shown_number

    class Later:
        def __init__(self):
            self.calls = []

        def submit(self, fn, *args):
            fut = Future()
            self.calls.append((fn, args, fut))
            return fut

        def run(self):
            for fn, args, fut in self.calls:
                try:
                    fut.set_result(fn(*args))
                except Exception as exc:  # as a pool would hold it
                    fut.set_exception(exc)

    app = make_app(viser=True)
    with local_client(app):
        scene = app.state.scene
        gui = scene.server.gui
        gui._resolve_client = lambda client_id: object()
        later = Later()
        monkeypatch.setattr(gui, "_thread_executor", later)
        box = scene.weight_boxes["r"]
        asyncio.run(gui._handle_gui_updates("test-client", GuiUpdateMessage(box._impl.uuid, {"value": "1e300"})))
        box.value = shown_number(1.0)  # what a frame does: the box says what the simulation has
        later.run()
        assert wait_for(lambda: any("weight r must be" in m for m in scene.refusals), 15), list(scene.refusals)
        assert app.state.loop.snapshot.weights.r == 1.0


def test_the_controller_box_following_the_run_never_sets_the_controller():
    """An outside probe: a load right after another, or a PUT right after a load, was undone
    1.5 s later in 2 of 10 tries. The Controller box follows the snapshot by assignment,
    and its callback took that assignment for the user's choice, submitting a stale value.
    Only a value a browser sends may set it."""
    from viser._messages import GuiUpdateMessage

    app = make_app(viser=True)
    with local_client(app):
        scene, loop = app.state.scene, app.state.loop
        assert loop.snapshot.controller == "paper"
        scene.controller.value = "kanayama"  # as _sync_controls does, this side's own
        assert not wait_for(lambda: loop.snapshot.controller != "paper", 3.0), loop.snapshot.controller
        scene.server.gui._resolve_client = lambda client_id: object()  # a client, as if connected
        message = GuiUpdateMessage(scene.controller._impl.uuid, {"value": "lqr"})
        asyncio.run(scene.server.gui._handle_gui_updates("test-client", message))
        assert wait_for(lambda: loop.snapshot.controller == "lqr", 15), loop.snapshot.controller
