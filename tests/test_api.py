"""The HTTP API with FastAPI's TestClient: every route, a table of bad input, two clients
at once, and a clean stop (ports freed, the loop ended)."""

import io
import json
import re
import socket
import threading

import numpy as np
import pytest

from server.app import create_app
from server.local import free_port
from server.settings import Settings
from tests.client import local_client


@pytest.fixture
def client():
    app = create_app(Settings(viser=False, autoplay=False, port=free_port(), viser_port=free_port()))
    with local_client(app) as c:
        yield c


def test_state_and_controls(client):
    s = client.get("/api/state").json()
    assert s["t"] == 0.0 and not s["running"] and s["n_robots"] == 3
    assert s["scenario"].startswith("Example 1")
    assert client.post("/api/step").json()["t"] == 0.5
    assert client.post("/api/step").json()["t"] == 1.0
    assert client.put("/api/speed", json={"speed": 50}).json()["speed"] == 50
    assert client.post("/api/play").json()["running"]
    assert client.post("/api/pause").json()["running"] is False
    assert client.post("/api/reset").json()["t"] == 0.0
    assert set(client.get("/api/scenarios").json()) >= {"example1", "example2"}


def test_weights(client):
    assert client.get("/api/weights").json() == {"q1": 2.0, "q2": 1.0, "q3": 1.0, "r": 1.0, "gamma": 1.2}
    w = client.put("/api/weights", json={"gamma": 2.5}).json()
    assert w["gamma"] == 2.5 and w["q1"] == 2.0
    assert client.get("/api/state").json()["weights"]["gamma"] == 2.5


def test_the_controller_is_changed_live_and_kept_by_reset(client):
    """Issue 24: PUT /api/controller swaps the law from the next step on; the log says which
    decided each step, the status names it, Reset keeps it and a load takes the scenario's."""

    assert client.get("/api/controller").json() == {"kind": "paper", "available": ["paper", "kanayama", "lqr"]}
    client.post("/api/step")
    assert client.put("/api/controller", json={"kind": "lqr"}).json()["kind"] == "lqr"
    s = client.post("/api/step").json()
    assert s["controller"] == "lqr" and s["t"] == 1.0
    log = np.load(io.BytesIO(client.get("/api/log.npz").content))
    assert list(log["controller"]) == ["paper", "lqr"]
    assert json.loads(client.get("/api/summary.json").content)["metrics"]["controller"] == "paper,lqr"
    status = client.get("/api/state").json()["status"]  # the scene panel's lines, as words
    assert "controller: lqr (a baseline)" in status and "robot 1: lqr law" in status
    client.put("/api/controller", json={"kind": "kanayama"})  # the lines still tell of the last step's law
    status = client.get("/api/state").json()["status"]
    assert "controller: kanayama (a baseline)" in status and "robot 1: lqr law" in status
    client.put("/api/controller", json={"kind": "lqr"})
    assert client.post("/api/reset").json()["controller"] == "lqr"
    client.post("/api/step")
    assert list(np.load(io.BytesIO(client.get("/api/log.npz").content))["controller"]) == ["lqr"]
    client.post("/api/scenario", json={"name": "example1"})
    assert client.get("/api/controller").json()["kind"] == "paper"


def test_infeasible_gamma_shows_the_fallback(client):
    client.post("/api/step")
    assert client.put("/api/weights", json={"gamma": 0.001}).status_code == 200
    s = client.post("/api/step").json()
    assert all(s["fallback"]) and s["error"] is None
    s = client.post("/api/step").json()  # the loop goes on
    assert s["t"] == 1.5 and all(s["fallback"])
    log = np.load(io.BytesIO(client.get("/api/log.npz").content))
    assert log["fallback"][1:].all() and np.all(np.abs(log["input"]) <= [2.0, 1.0])


@pytest.mark.parametrize(
    ("method", "url", "body", "code", "match"),
    [
        ("put", "/api/weights", {"gamma": -1}, 422, "must be a number from 0.001 to 1000"),
        ("put", "/api/weights", {"gamma": "abc"}, 422, "valid number"),
        ("put", "/api/weights", {"gamma": 1e9}, 422, "from 0.001 to 1000"),
        ("put", "/api/weights", {"gamma": True}, 422, "valid number"),
        ("put", "/api/weights", {"gamma": "1.5"}, 422, "valid number"),
        ("put", "/api/weights", {"delta": 1}, 422, "Extra inputs"),
        ("put", "/api/speed", {"speed": 0}, 422, "speed must be a number from 0.01 to 100"),
        ("put", "/api/speed", {"speed": 1e-12}, 422, "from 0.01 to 100"),
        ("put", "/api/speed", {"speed": 1000}, 422, "from 0.01 to 100"),
        ("post", "/api/obstacles", {"vertices": [[0, 0], [1, 1], [1, 0], [0, 1]]}, 422, "convex"),
        ("post", "/api/obstacles", {"vertices": [[0, 0], [1, 0]]}, 422, "at least 3"),
        (
            "post",
            "/api/obstacles",
            {"vertices": [[0, 0], [1, 0], [0, 1]], "normals": [[1, 0]], "offsets": [1]},
            422,
            "either vertices or normals",
        ),
        ("post", "/api/obstacles", {"normals": [[1, 0], [-1, 0]], "offsets": [1, -2]}, 422, "empty"),
        ("post", "/api/obstacles", {"centre": [0, 0], "radius": 0}, 422, "radius must be a finite number from 0.001"),
        ("post", "/api/obstacles", {"vertices": [[0, 0], [1, 0], [0, 1]], "radius": 1}, 422, "not both"),
        (
            "post",
            "/api/obstacles",
            {"vertices": [[0, 0], [1, 0], [0, 1]], "velocity": [1e9, 0]},
            422,
            "velocity must be finite and within 100000 m/s",
        ),
        ("post", "/api/obstacles", {"centre": [0, 0]}, 422, "centre and its radius"),
        ("post", "/api/obstacles", {"radius": 1}, 422, "a disc needs its centre and its radius"),
        (
            "post",
            "/api/obstacles",
            {"centre": [0, 0], "radius": 1, "vertices": [[0, 0], [1, 0], [0, 1]]},
            422,
            "either",
        ),
        ("post", "/api/obstacles", {"centre": [1e9, 0], "radius": 1}, 422, "within 100000 m"),
        ("post", "/api/obstacles", {"vertices": [[0, 0], [1e9, 0], [0, 1]]}, 422, "within 100000 m"),
        ("put", "/api/obstacles/nope", {"delta": [1, 0]}, 404, "no obstacle"),
        ("put", "/api/obstacles/obstacle-1", {"delta": [1, 0], "position": [0, 0]}, 422, "either position or delta"),
        ("delete", "/api/obstacles/nope", None, 404, "no obstacle"),
        ("get", "/api/obstacles/nope", None, 404, "no obstacle"),
        ("post", "/api/scenario", {"name": "nope"}, 404, "no scenario 'nope'"),
        ("post", "/api/scenario", {"name": "../etc/passwd"}, 422, "pattern"),
        ("post", "/api/scenario", {"toml": "[[robots]"}, 422, "not valid TOML"),
        ("post", "/api/scenario", {"toml": "[[robots]]\ninitial = [0, 0]\n"}, 422, r"robots\[1\]\.initial"),
        ("post", "/api/scenario", {}, 422, "either a scenario name or its TOML"),
        ("put", "/api/controller", {"kind": "pid"}, 422, "Input should be 'paper', 'kanayama' or 'lqr'"),
        ("put", "/api/controller", {"kind": ["lqr"]}, 422, "Input should be 'paper', 'kanayama' or 'lqr'"),
        ("put", "/api/controller", {}, 422, "Field required"),
    ],
)
def test_bad_input_leaves_the_simulation_untouched(client, method, url, body, code, match):
    client.post("/api/step")
    before = client.get("/api/state").json()
    r = getattr(client, method)(url, json=body) if body is not None else getattr(client, method)(url)
    assert r.status_code == code, r.text
    assert re.search(match, r.text), r.text
    after = client.get("/api/state").json()
    for key in ("t", "scenario", "weights", "controller", "obstacles", "speed", "state"):
        assert after[key] == before[key]


def test_huge_request_is_refused(client):
    r = client.post("/api/scenario", content=b"x" * 2_000_000, headers={"content-type": "application/json"})
    assert r.status_code == 413


def test_obstacles_add_move_remove(client):
    assert [o["id"] for o in client.get("/api/obstacles").json()] == ["obstacle-1"]
    r = client.post("/api/obstacles", json={"vertices": [[10, -1], [12, -1], [12, 1], [10, 1]], "velocity": [0, 0.1]})
    assert r.status_code == 201
    ob = r.json()
    assert ob["id"] == "obstacle-2"
    np.testing.assert_allclose(ob["centre_now"], [11, 0])
    moved = client.put(f"/api/obstacles/{ob['id']}", json={"position": [20, 5]}).json()
    np.testing.assert_allclose(moved["centre_now"], [20, 5])
    moved = client.put(f"/api/obstacles/{ob['id']}", json={"delta": [1, -1]}).json()
    np.testing.assert_allclose(moved["centre_now"], [21, 4])
    assert client.get(f"/api/obstacles/{ob['id']}").json()["velocity"] == [0.0, 0.1]
    assert client.delete(f"/api/obstacles/{ob['id']}").status_code == 204
    assert client.delete(f"/api/obstacles/{ob['id']}").status_code == 404
    assert client.get("/api/state").json()["obstacles"] == ["obstacle-1"]


def test_moving_an_obstacle_into_the_path_triggers_a_replan(client):
    client.delete("/api/obstacles/obstacle-1")
    ob = client.post("/api/obstacles", json={"vertices": [[0, 5], [1.5, 5], [1.5, 6.5], [0, 6.5]]}).json()
    for _ in range(10):
        s = client.post("/api/step").json()
    assert s["replans"] == 0
    client.put(f"/api/obstacles/{ob['id']}", json={"position": [-36.0, 0.0]})  # 8 m ahead of the leader
    s = client.post("/api/step").json()
    assert s["replans"] == 1 and s["events"][-1]["action"] == "new plan"


def test_scenarios_load_by_name_and_text(client):
    s = client.post("/api/scenario", json={"name": "example2"}).json()
    assert s["scenario"].startswith("Example 2") and s["t"] == 0.0
    text = (
        "name = 'two'\n[[robots]]\ninitial = [0, 0, 0, 0, 0]\n[[robots]]\ninitial = [-1, 0, 0, 0, 0]\n"
        "[formation]\nedges = [[1, 2]]\noffsets = [[-1, 0]]\n"
    )
    s = client.post("/api/scenario", json={"toml": text}).json()
    assert s["scenario"] == "two" and s["n_robots"] == 2 and s["obstacles"] == []


def test_log_download(client):
    for _ in range(4):
        client.post("/api/step")
    r = client.get("/api/log.npz")
    assert r.status_code == 200
    log = np.load(io.BytesIO(r.content))
    assert log["state"].shape == (4, 3, 5) and log["dense_state"].shape == (41, 3, 5)
    info = json.loads(client.get("/api/summary.json").content)
    assert info["metrics"]["steps"] == 4 and info["u_max"] == [2.0, 1.0]
    assert len(info["obstacles"]) == 1


def test_two_clients_at_once(client):
    errors = []

    def worker(name: str, values: list[float]) -> None:
        try:
            for v in values:
                r = client.put("/api/weights", json={name: v})
                assert r.status_code == 200
                r = client.post("/api/obstacles", json={"vertices": [[50, 0], [51, 0], [51, 1]]})
                assert r.status_code == 201
        except Exception as exc:  # collected for the main thread
            errors.append(exc)

    threads = [
        threading.Thread(target=worker, args=("q1", [3.0, 4.0, 5.0])),
        threading.Thread(target=worker, args=("q2", [6.0, 7.0, 8.0])),
    ]
    stepping = threading.Thread(target=lambda: [client.post("/api/step") for _ in range(4)])
    for th in (*threads, stepping):
        th.start()
    for th in (*threads, stepping):
        th.join()
    assert not errors
    s = client.get("/api/state").json()
    assert s["weights"]["q1"] == 5.0 and s["weights"]["q2"] == 8.0  # neither client's update was lost
    assert len(s["obstacles"]) == 1 + 6 and len(set(s["obstacles"])) == 7
    assert s["t"] == 2.0


def test_server_stops_cleanly():
    http_port, viser_port = free_port(), free_port()
    app = create_app(Settings(autoplay=True, speed=20, port=http_port, viser_port=viser_port))
    with local_client(app) as c:
        assert c.get("/api/state").status_code == 200
        loop = app.state.loop
        assert loop.alive
        with socket.create_connection(("127.0.0.1", viser_port), timeout=5):
            pass  # the scene's server listens
    assert not loop.alive
    with socket.socket() as s:  # its port is free again
        s.bind(("127.0.0.1", viser_port))
    names = [t.name for t in threading.enumerate()]
    assert "simulation-loop" not in names and "scene" not in names


def test_docs_work_offline(client):
    """/docs once loaded Swagger UI from a CDN (blank offline): its assets are served here."""
    html = client.get("/docs").text
    scripts = re.findall(r'src="([^"]+\.js)"', html) + re.findall(r'href="([^"]+\.css)"', html)
    assert scripts and all(s.startswith("/") and "//" not in s for s in scripts), scripts
    for asset in scripts:
        response = client.get(asset)
        assert response.status_code == 200 and len(response.content) > 10_000, asset


def test_view_presets_need_a_scene_and_a_known_name(client):
    assert client.post("/api/view/top").status_code == 409  # this app serves no 3D scene
    assert client.post("/api/view/sideways").status_code == 422


def test_loading_a_scenario_starts_paused_at_1x(client):
    client.put("/api/speed", json={"speed": 3.0})
    client.post("/api/play")
    s = client.post("/api/scenario", json={"name": "example2"}).json()
    assert s["scenario"].startswith("Example 2") and not s["running"] and s["speed"] == 1.0


def test_live_metrics_in_the_state(client):
    for _ in range(3):
        s = client.post("/api/step").json()
    assert len(s["min_clearance"]) == 3 and all(c > 0.5 for c in s["min_clearance"])
    assert s["achieved_speed"] is None  # paused: nothing achieved


def test_replay_download(client, tmp_path):
    assert client.get("/api/replay.html").status_code == 409  # nothing recorded yet
    for _ in range(4):
        client.post("/api/step")
    r = client.get("/api/replay.html")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert "Example 1" in r.text and "RECORDING_BASE64" not in r.text
    # The downloaded log replays too (formation-sim replay / export take a log.npz alone).
    (tmp_path / "log.npz").write_bytes(client.get("/api/log.npz").content)
    from session.replay import load_run, recording

    rec = recording(*load_run(tmp_path / "log.npz"))
    assert rec["n"] == 3 and len(rec["t"]) == 4 and rec["name"].startswith("Example 1")
    assert rec["u_max"] == [2.0, 1.0] and rec["radius"] == [0.3, 0.3, 0.3]


def _unpacked(token: str) -> dict:
    import base64
    import zlib

    body = token.removeprefix("v1.")
    return json.loads(zlib.decompress(base64.urlsafe_b64decode(body + "=" * (-len(body) % 4))))


def test_link_rebuilds_the_set_up(client):
    # Change what a link carries, take the link, load another scenario, open the link.
    assert client.put("/api/weights", json={"gamma": 2.5, "q1": 3.0}).status_code == 200
    oid = client.get("/api/obstacles").json()[0]["id"]
    moved = client.put(f"/api/obstacles/{oid}", json={"delta": [0.0, 2.0]}).json()
    client.post("/api/obstacles", json={"vertices": [[5, -1], [6, -1], [6, 1], [5, 1]], "velocity": [-0.1, 0]})
    for _ in range(3):
        client.post("/api/step")
    r = client.get("/api/link")
    assert r.status_code == 200
    token, link = r.json()["setup"], r.json()["link"]
    assert link.startswith("http://127.0.0.1") and link.endswith(f"/?setup={token}")
    assert _unpacked(token)["name"] == "example1"  # a shipped scenario goes by name
    assert client.post("/api/scenario", json={"name": "example2"}).status_code == 200
    state = client.post("/api/link", json={"setup": token}).json()
    assert state["scenario"].startswith("Example 1") and state["t"] == 0.0 and not state["running"]
    assert client.get("/api/weights").json() == {"q1": 3.0, "q2": 1.0, "q3": 1.0, "r": 1.0, "gamma": 2.5}
    obstacles = client.get("/api/obstacles").json()
    assert len(obstacles) == 2
    assert obstacles[0]["vertices_now"] == moved["vertices_now"]
    assert obstacles[1]["velocity"] == [-0.1, 0.0]


def test_link_carries_the_controller_chosen_live(client):
    """A link is the set-up as it runs now: a controller picked live (PUT /api/controller, the
    dropdown) once was lost, and the link opened on the scenario's own."""
    assert client.put("/api/controller", json={"kind": "lqr"}).status_code == 200
    token = client.get("/api/link").json()["setup"]
    assert client.post("/api/scenario", json={"name": "example2"}).status_code == 200
    assert client.get("/api/controller").json()["kind"] == "paper"  # a load takes the scenario's own
    assert client.post("/api/link/preview", json={"setup": token}).json()["controller"] == "lqr"
    assert client.post("/api/link", json={"setup": token}).status_code == 200
    assert client.get("/api/controller").json()["kind"] == "lqr"
    client.post("/api/step")
    assert client.get("/api/summary.json").json()["metrics"]["controller"] == "lqr"
    from server.links import _pack

    bad = _pack({**_unpacked(token), "controller": "nope"})
    r = client.post("/api/link", json={"setup": bad})
    assert r.status_code == 422 and "controller: expected one of paper" in r.json()["detail"]


def test_link_of_a_scenario_given_as_toml(client):
    from sim.scenario_file import BUNDLED_SCENARIOS

    text = (BUNDLED_SCENARIOS / "example1.toml").read_text().replace("duration = 80.0", "duration = 12.0")
    assert client.post("/api/scenario", json={"toml": text}).status_code == 200
    token = client.get("/api/link").json()["setup"]
    assert "toml" in _unpacked(token) and "duration = 12.0" in _unpacked(token)["toml"]
    client.post("/api/scenario", json={"name": "example2"})
    assert client.post("/api/link", json={"setup": token}).status_code == 200
    assert client.get("/api/summary.json").json()["scenario"].startswith("Example 1")


def test_bad_links_are_refused_in_words(client):
    import base64
    import zlib

    def pack(data) -> str:
        raw = zlib.compress(json.dumps(data).encode() if not isinstance(data, bytes) else data)
        return "v1." + base64.urlsafe_b64encode(raw).decode()

    good = _unpacked(client.get("/api/link").json()["setup"])
    cases = {
        "v2.abc": "not a formation-sim set-up link",
        "v1." + "A" * 50: "damaged",
        client.get("/api/link").json()["setup"][:-12]: "damaged",
        pack(b" " * 5_000_000): "more than 1000000 bytes",
        pack([1, 2]): "not a table",
        pack({**good, "weights": {**good["weights"], "gamma": 0}}): "gamma",
        pack({**good, "weights": {"speed": 3.0}}): "unknown weights",
        pack({**good, "name": "../../etc/passwd"}): "name",
        pack({**good, "name": "no-such-scenario"}): "no-such-scenario",
        pack({**good, "extra": 1}): "extra",
        pack({**good, "obstacles": [{"vertices": [[0, 0], [1, 1], [2, 2]]}]}): "refused",
        pack({**good, "obstacles": [{"vertices": [[0, 0], [1, 0], [1, 1]]}] * 65}): "65",
        pack({"toml": "[simulation]\nperiod = -1\n", "weights": {}}): "period",
    }
    for token, words in cases.items():
        r = client.post("/api/link", json={"setup": token})
        assert r.status_code == 422, token[:40]
        assert words in json.dumps(r.json()["detail"]), (words, r.json())
    assert client.post("/api/link", json={"setup": "x" * 400_001}).status_code == 422
    assert client.get("/api/state").json()["scenario"].startswith("Example 1")  # nothing was loaded
