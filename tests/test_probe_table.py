"""Issue 27's probe, as one table: each input, the status it must get, and the loop still
stepping the run it had (each of these once gave a 500, left the loop half-switched, or
was taken with no question). Run against the API as a local program uses it."""

import base64
import json
import math
import zlib
from pathlib import Path

import pytest

from tests.client import local_client
from tests.test_hardening import make_app

ROOT = Path(__file__).resolve().parent.parent
SLALOM = (ROOT / "sim" / "scenarios" / "slalom.toml").read_text()


def token(data: object) -> str:
    return "v1." + base64.urlsafe_b64encode(zlib.compress(json.dumps(data).encode(), 9)).decode().rstrip("=")


def deep_token(depth: int = 100_000) -> str:
    return "v1." + base64.urlsafe_b64encode(zlib.compress(("[" * depth + "]" * depth).encode(), 9)).decode()


def many_sided(n: int) -> str:
    rows = ", ".join(f"[{math.cos(2 * math.pi * k / n):.6f}, {math.sin(2 * math.pi * k / n):.6f}]" for k in range(n))
    return f"\n[[obstacles]]\nnormals = [{rows}]\noffsets = [{', '.join(['1.0'] * n)}]\n"


HEAVY = (
    "[simulation]\nperiod = 0.01\nsubsteps = 1\n[planner]\nlookahead = 8.0\n"
    + "".join(f"[[robots]]\ninitial = [{2.0 * k}, 0, 0, 0, 0]\n" for k in range(62))
    + "[formation]\nedges = ["
    + ", ".join(f"[{k}, {k + 1}]" for k in range(1, 62))
    + "]\noffsets = ["
    + ", ".join("[-2.0, 0.0]" for _ in range(61))
    + "]\n"
    + "".join(
        "[[obstacles]]\nvertices = ["
        + ", ".join(
            f"[{300 + 20 * j + 3 * math.cos(2 * math.pi * k / 64):.4f}, {300 + 3 * math.sin(2 * math.pi * k / 64):.4f}]"
            for k in range(64)
        )
        + "]\n"
        for j in range(50)
    )
)
"""62 robots, period 0.01, 50 obstacles of 64 corners: within every size limit, it once took
184 s to load, every command a 503 meanwhile."""

JSON = {"content-type": "application/json"}
CASES = [
    # (what, method, url, headers, body (json, or bytes), status, words in the answer)
    (
        "a waypoint at 1e300",
        "post",
        "/api/scenario",
        {},
        {"toml": SLALOM.replace("[15.0, 2.0]", "[1e300, 2.0]")},
        422,
        "reference.points: numbers must be within",
    ),
    (
        "a robot at 1e300",
        "post",
        "/api/scenario",
        {},
        {"toml": SLALOM.replace("initial = [-1.5, 1.0, 0.0, 0.0, 0.0]", "initial = [1e300, 1.0, 0.0, 0.0, 0.0]")},
        422,
        "robots[2].initial: numbers must be within",
    ),
    (
        "a robot at 1e6 m/s",
        "post",
        "/api/scenario",
        {},
        {"toml": SLALOM.replace("initial = [-1.5, 1.0, 0.0, 0.0, 0.0]", "initial = [-1.5, 1.0, 0.0, 1e6, 0.0]")},
        422,
        "robots[2].initial: the speeds",
    ),
    (
        "a formation offset of 1e300",
        "post",
        "/api/scenario",
        {},
        {"toml": SLALOM.replace("offsets = [[-1.5, 1.0], [-1.5, -1.0]]", "offsets = [[-1.5, 1e300], [-1.5, -1.0]]")},
        422,
        "formation.offsets: numbers must be within",
    ),
    ("a 7000-sided obstacle", "post", "/api/scenario", {}, {"toml": SLALOM + many_sided(7000)}, 422, "got 7000"),
    ("the heavy set-up", "post", "/api/scenario", {}, {"toml": HEAVY}, 422, "cost: the look-ahead checks"),
    ("a link nested deeply", "post", "/api/link", {}, {"setup": deep_token()}, 422, "nested too deeply"),
    ("its preview", "post", "/api/link/preview", {}, {"setup": deep_token()}, 422, "nested too deeply"),
    (
        "a link's weight as text",
        "post",
        "/api/link",
        {},
        {"setup": token({"name": "example1", "weights": {"gamma": "2.5"}})},
        422,
        "weights.gamma",
    ),
    ("an Origin with port abc", "post", "/api/play", {"origin": "http://127.0.0.1:abc"}, {}, 403, "may not control"),
    ("an Origin with port 99999", "post", "/api/play", {"origin": "http://127.0.0.1:99999"}, {}, 403, "may not"),
    ("a Host [::1", "post", "/api/play", {"host": "[::1"}, {}, 400, "malformed Host"),
    ("a Host with port abc", "post", "/api/play", {"host": "127.0.0.1:abc"}, {}, 400, "malformed Host"),
    ("a Host with port 99999", "post", "/api/pause", {"host": "localhost:99999"}, {}, 400, "malformed Host"),
    ("JSON that says jsonx", "post", "/api/play", {"content-type": "application/jsonx"}, b"{}", 415, "must be JSON"),
    # A lone surrogate escape: the refusal's echo of it could not be encoded, a 500 (a probe).
    ("a lone surrogate as TOML", "post", "/api/scenario", JSON, rb'{"toml": "\ud800"}', 422, "\\ud800"),
    ("a lone surrogate as a weight", "put", "/api/weights", JSON, rb'{"gamma": "\udfff"}', 422, "gamma"),
    ("a lone surrogate as a key", "put", "/api/obstacles/obstacle-1", JSON, rb'{"\ud800": 1}', 422, "\\ud800"),
    # Refused as "the half-planes leave no area" after an overflow in the clipping (a probe).
    (
        "an at_time of 1e300",
        "post",
        "/api/obstacles",
        {},
        {"vertices": [[0, 0], [1, 0], [1, 1]], "velocity": [1, 0], "at_time": 1e300},
        422,
        "less than or equal to 100000",
    ),
    # Taken, it walked to 5e5 m, and the run's own link was refused (a probe).
    (
        "a box at 1e5 m/s",
        "post",
        "/api/obstacles",
        {},
        {"vertices": [[90000, 200], [90001, 200], [90001, 201]], "velocity": [100000, 0]},
        422,
        "leaves the 100000 m limit",
    ),
    ("a lone surrogate as a link", "post", "/api/link", JSON, rb'{"setup": "\ud800"}', 422, "setup"),
]


@pytest.fixture(scope="module")
def client():
    with local_client(make_app()) as c:
        yield c


@pytest.mark.parametrize(
    ("what", "method", "url", "headers", "body", "code", "words"), CASES, ids=[c[0] for c in CASES]
)
def test_the_probe_table(client, what, method, url, headers, body, code, words):
    before = client.get("/api/state").json()
    send = {"content": body} if isinstance(body, bytes) else {"json": body}
    r = getattr(client, method)(url, headers=headers, **send)
    assert r.status_code == code, r.text
    assert words in r.text, r.text
    after = client.post("/api/step").json()  # the run it had, still stepping
    assert after["scenario"] == before["scenario"] and after["t"] > before["t"]


def test_json_is_json_in_any_case(client):
    r = client.post("/api/pause", headers={"content-type": "Application/JSON; charset=utf-8"}, content=b"{}")
    assert r.status_code == 200, r.text


def test_a_lone_far_half_plane_is_drawn_where_it_is(client):
    """x <= -1e5 alone: its drawn polygon was empty, its centre NaN, every view's status a
    Scene error, and a move of it a 500."""
    r = client.post("/api/obstacles", json={"normals": [[1, 0]], "offsets": [-100000]})
    assert r.status_code == 201, r.text
    body = r.json()
    assert len(body["vertices_now"]) >= 3 and all(math.isfinite(c) for c in body["centre_now"])
    assert max(x for x, _ in body["vertices_now"]) == pytest.approx(-100000.0)
    moved = client.put(f"/api/obstacles/{body['id']}", json={"delta": [10.0, 0.0]})
    assert moved.status_code == 200, moved.text
    client.delete(f"/api/obstacles/{body['id']}")


def test_moves_cannot_walk_an_obstacle_past_the_limit(client):
    """Each `delta` was checked, not where they added up to: x ~ 1e7 after 100, then 500."""
    oid = client.post("/api/obstacles", json={"vertices": [[0, 0], [1, 0], [1, 1]]}).json()["id"]
    codes = [client.put(f"/api/obstacles/{oid}", json={"delta": [30000.0, 0.0]}).status_code for _ in range(6)]
    assert codes == [200, 200, 200, 422, 422, 422]
    centre = client.get(f"/api/obstacles/{oid}").json()["centre_now"]
    assert 90000 < centre[0] < 100000
    assert client.put(f"/api/obstacles/{oid}", json={"position": [0, 0]}).status_code == 200
    client.delete(f"/api/obstacles/{oid}")


def test_a_link_is_previewed_without_loading_it(client):
    """The page shows this, and loads only when the person confirms (a page elsewhere once
    replaced the run by sending the visitor to /?setup=...)."""
    before = client.get("/api/state").json()
    link = client.get("/api/link").json()["setup"]
    r = client.post("/api/link/preview", json={"setup": link})
    assert r.status_code == 200, r.text
    assert r.json()["scenario"] == before["scenario"] and r.json()["robots"] == before["n_robots"]
    assert client.get("/api/state").json()["t"] == before["t"]  # nothing loaded


def test_no_page_elsewhere_may_frame_ours(client):
    r = client.get("/")
    assert r.headers["x-frame-options"] == "DENY" and "frame-ancestors 'none'" in r.headers["content-security-policy"]


def test_summary_json_is_strict_json(client):
    """summary.json could hold `Infinity` (a robot far enough away summed to it); a strict
    reader, JavaScript's JSON.parse among them, refuses that. A value that is not finite is
    written as null, and the download parses strictly."""
    from sim.log import summary_json

    def strict(text: str) -> object:
        return json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} in summary.json"))

    client.post("/api/step")
    info = strict(client.get("/api/summary.json").text)
    info["metrics"]["formation_error"], info["metrics"]["u2_variation"][0] = math.inf, math.nan
    again = strict(summary_json(info))
    assert again["metrics"]["formation_error"] is None and again["metrics"]["u2_variation"][0] is None
    assert again["scenario"] == info["scenario"] and again["metrics"]["steps"] == info["metrics"]["steps"]
