"""Every range is defined once (issue 24): the weights' in `sim.sdp.WEIGHT_RANGES`, the
speed's in `session.rules.SPEED_RANGE`, and the HTTP API, the scenario reader, the sweep and
the GUI all take a value at the ends and refuse one just beyond, naming the field (the
sweep's copy of the weights' rule once let gamma = 5000 through to a traceback)."""

import asyncio
import math
import re

import pytest

from session.rules import SPEED_RANGE
from sim.scenario import ScenarioError
from sim.scenario_file import parse_scenario
from sim.sdp import WEIGHT_RANGES
from sim.sweep import parse_spec
from tests.client import local_client
from tests.conftest import SCENARIOS
from tests.test_hardening import make_app, wait_for

EXAMPLE1 = (SCENARIOS / "example1.toml").read_text()


def with_weight(name: str, value: float) -> str:
    head, weights = EXAMPLE1.split("[weights]")
    changed, n = re.subn(rf"^{name} = .*$", f"{name} = {value!r}", weights, count=1, flags=re.M)
    assert n == 1
    return f"{head}[weights]{changed}"


@pytest.mark.parametrize("name", list(WEIGHT_RANGES))
def test_each_weight_has_one_range_everywhere(name):
    lo, hi = WEIGHT_RANGES[name]
    ends, beyond = (lo, hi), (lo * 0.999, hi * 1.001)
    words = f"from {lo:g} to {hi:g}"
    # The scenario reader.
    for value in ends:
        assert getattr(parse_scenario(with_weight(name, value)).weights, name) == value
    for value in beyond:
        with pytest.raises(ScenarioError, match=rf"weights\.{name}"):
            parse_scenario(with_weight(name, value))
    # The sweep.
    assert parse_spec({}, {name: list(ends)}).weights[name] == ends
    for value in beyond:
        with pytest.raises(ScenarioError, match=rf"sweep\.weights\.{name}: expected a list of numbers {words}"):
            parse_spec({}, {name: [value]})
    app = make_app(viser=True)
    with local_client(app) as client:
        # The HTTP API.
        for value in ends:
            assert client.put("/api/weights", json={name: value}).json()[name] == value
        for value in beyond:
            r = client.put("/api/weights", json={name: value})
            assert r.status_code == 422 and words in r.text and name in r.text, r.text
        # The GUI: the slider spans the range, a typed value beyond is refused in words.
        scene, loop = app.state.scene, app.state.loop
        slider = scene.weight_sliders[name]
        assert (slider.min, slider.max) == (math.log10(lo), math.log10(hi))
        scene.server.gui._resolve_client = lambda client_id: object()
        from viser._messages import GuiUpdateMessage

        box = scene.weight_boxes[name]
        asyncio.run(
            scene.server.gui._handle_gui_updates("test", GuiUpdateMessage(box._impl.uuid, {"value": f"{beyond[1]!r}"}))
        )
        assert wait_for(lambda: any(words in m and name in m for m in scene.refusals), 15), list(scene.refusals)
        assert getattr(loop.snapshot.weights, name) == hi  # the last end the API set, unchanged


def test_the_speed_has_one_range_everywhere():
    lo, hi = SPEED_RANGE
    app = make_app(viser=True)
    with local_client(app) as client:
        for value in (lo, hi):
            assert client.put("/api/speed", json={"speed": value}).json()["speed"] == value
        for value in (lo * 0.999, hi * 1.001):
            r = client.put("/api/speed", json={"speed": value})
            assert r.status_code == 422 and f"from {lo:g} to {hi:g}" in r.text, r.text
        slider = app.state.scene.speed_slider
        assert (slider.min, slider.max) == (math.log10(lo), math.log10(hi))
