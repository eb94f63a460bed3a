"""A link that rebuilds a set-up on any formation-sim server (issue 14): the scenario (by
name when it is one the server ships, else its whole TOML), the weights, the obstacles,
the controller and the seed, as JSON, deflated, in URL-safe base64 after "v1.".

Opening `/?setup=TOKEN` shows what the set-up is and loads exactly it, from t = 0, once the
person confirms on the page: a page elsewhere can send anyone to such an address, and one
click on it once replaced the run with no question asked (issue 27). A link is input like any
other: it goes through the API's own checks (the scenario parser and its budget, the
weights' ranges, the obstacles' model and their count), and one that is damaged, too big
or refused is said so in words; it never reaches the loop half-read.
"""

from __future__ import annotations

import base64
import binascii
import json
import zlib
from dataclasses import replace
from pathlib import Path

from pydantic import ConfigDict, Field, ValidationError

from server.schemas import Number, ObstacleCreate, ScenarioLoad
from session.rules import MAX_OBSTACLES, RuleError, scenario_file, scenario_names
from sim.controllers import CONTROLLERS
from sim.obstacles import ObstacleError
from sim.scenario import Scenario, ScenarioError, check_budget
from sim.scenario_file import load_scenario, parse_scenario, scenario_toml
from sim.sdp import WEIGHT_RANGES

PREFIX = "v1."
MAX_TOKEN = 400_000
"""Characters of a link's set-up (a 50-robot scenario's TOML is about 60 000)."""
MAX_JSON = 1_000_000
"""Bytes a set-up may inflate to: a small link cannot unpack into a huge one."""


class LinkError(ValueError):
    """A link that cannot be used: the message says why."""


class SetupLink(ScenarioLoad):
    """What a link holds: the scenario (name or toml, as POST /api/scenario takes it), the
    weights, the obstacles (as POST /api/obstacles takes them, at t = 0) and the seed."""

    model_config = ConfigDict(extra="forbid")
    weights: dict[str, Number]  # as PUT /api/weights takes them: "2.5" or true once passed here
    obstacles: list[ObstacleCreate] = Field(default_factory=list, max_length=MAX_OBSTACLES)
    seed: int = Field(0, ge=0, le=2**32 - 1)
    controller: str | None = None
    """`sim.controllers.CONTROLLERS`' name; a link made before it existed has none: the
    scenario's own."""


def _pack(data: dict) -> str:
    raw = zlib.compress(json.dumps(data, separators=(",", ":")).encode(), 9)
    return PREFIX + base64.urlsafe_b64encode(raw).decode().rstrip("=")


def _unpack(token: str) -> dict:
    if len(token) > MAX_TOKEN:
        raise LinkError(f"the link's set-up is {len(token)} characters long, at most {MAX_TOKEN}")
    if not token.startswith(PREFIX):
        raise LinkError("this is not a formation-sim set-up link (it should begin with 'v1.')")
    body = token[len(PREFIX) :]
    try:
        raw = base64.urlsafe_b64decode(body + "=" * (-len(body) % 4))
        inflater = zlib.decompressobj()
        text = inflater.decompress(raw, MAX_JSON)
        if inflater.unconsumed_tail:
            raise LinkError(f"the link's set-up unpacks to more than {MAX_JSON} bytes")
        data = json.loads(text)
    except (binascii.Error, zlib.error, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise LinkError(f"the link is damaged (cut short or changed?): {exc}") from None
    except RecursionError:  # deeply nested JSON: once an uncaught error and a 500
        raise LinkError("the link's set-up is nested too deeply to be one") from None
    if not isinstance(data, dict):
        raise LinkError("the link's set-up is not a table of settings")
    return data


def make_link(scenario: Scenario, directory: Path) -> str:
    """The set-up token of a run as it stands (`SimulationLoop.scenario_now`): the scenario by
    name when a shipped file gives exactly it (weights, obstacles, controller and seed
    aside), else its TOML."""
    text = scenario_toml(scenario)
    setup: dict = {
        "weights": scenario.weights.as_dict(),
        "obstacles": [ob.as_dict() for ob in scenario.obstacles],
        "seed": int(scenario.seed),
        "controller": scenario.controller.kind,
    }
    for name in scenario_names(directory):
        try:
            shipped = load_scenario(str(scenario_file(name, directory)))
        except (RuleError, ScenarioError):
            continue
        same = replace(
            shipped,
            weights=scenario.weights,
            obstacles=scenario.obstacles,
            seed=scenario.seed,
            controller=replace(shipped.controller, kind=scenario.controller.kind),
        )
        if scenario_toml(same) == text:
            return _pack({"name": name, **setup})
    return _pack({"toml": text, **setup})


def scenario_of_link(token: str, directory: Path) -> Scenario:
    """The set-up a link describes, checked as the API checks each of its parts."""
    try:
        link = SetupLink.model_validate(_unpack(token))
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'set-up'}: {e['msg']}" for e in exc.errors())
        raise LinkError(f"the link's set-up is refused: {problems}") from None
    try:
        if link.name is not None:
            scenario = load_scenario(str(scenario_file(link.name, directory)))
        else:
            assert link.toml is not None
            scenario = parse_scenario(link.toml)
        unknown = set(link.weights) - set(WEIGHT_RANGES)
        if unknown:
            raise RuleError(f"unknown weights {sorted(unknown)}")
        try:
            weights = scenario.weights.changed(**link.weights)
        except (TypeError, ValueError) as exc:
            raise RuleError(str(exc)) from None
        obstacles = tuple(ob.to_obstacle(0.0) for ob in link.obstacles)
        controller = scenario.controller
        if link.controller is not None:
            if link.controller not in CONTROLLERS:
                raise RuleError(f"controller: expected one of {', '.join(CONTROLLERS)}, got {link.controller!r}")
            controller = replace(controller, kind=link.controller)
        scenario = replace(scenario, weights=weights, obstacles=obstacles, seed=link.seed, controller=controller)
        check_budget(scenario)
    except (RuleError, ScenarioError, ObstacleError) as exc:
        raise LinkError(f"the link's set-up is refused: {exc}") from None
    return scenario


def described(scenario: Scenario) -> dict:
    """What a link's set-up is, for the page to show before anyone loads it."""
    return {
        "scenario": scenario.name,
        "robots": scenario.n_robots,
        "obstacles": len(scenario.obstacles),
        "duration": scenario.duration,
        "weights": scenario.weights.as_dict(),
        "seed": int(scenario.seed),
        "controller": scenario.controller.kind,
    }
