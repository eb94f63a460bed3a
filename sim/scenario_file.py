"""Scenario files: one TOML schema (documented in the README), parsed once into `Scenario`.

Every problem in a file raises ScenarioError with the dotted path of the field and what
is wrong with it, e.g. "robots[2].initial: expected 5 numbers, got 4". Unknown keys are
errors too, so a misspelt field is never silently ignored.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

import numpy as np

from sim.avoidance import AvoidanceSettings
from sim.controller import ControllerSettings
from sim.controllers import CONTROLLERS
from sim.error_model import CONTROLLER_MODELS
from sim.formation import SHAPES, Formation, FormationChange, FormationError, check_spacing
from sim.obstacles import Obstacle, ObstacleError
from sim.reference import Circle, Reference, StraightLine, WaypointPath
from sim.robot import PLANTS, RobotParams
from sim.scenario import (
    COORDINATE_LIMIT,
    MAX_CORNERS,
    MAX_FILE_BYTES,
    MAX_FORMATION_CHANGES,
    MAX_INITIAL_SPEED,
    MAX_KEY_DEPTH,
    MAX_OBSTACLES,
    MAX_ROBOTS,
    TIME_LIMIT,
    Scenario,
    ScenarioError,
    check_budget,
)
from sim.sdp import SOLVERS, WEIGHT_RANGES, Weights

BUNDLED_SCENARIOS = Path(__file__).resolve().parent / "scenarios"
"""The scenarios shipped with the package: the paper's examples and a few more."""


def settable(settings: type) -> set[str]:
    """A table's keys: the settings dataclass's own fields (never retyped here)."""
    return {f.name for f in fields(settings) if f.init}


def find_scenario(name: str) -> str:
    """A scenario file by path, or else by name among the bundled ones: "example1",
    "example1.toml" and "scenarios/example1.toml" all find it from any directory (a
    package installed from a wheel has no scenarios/ folder beside the user)."""
    if Path(name).exists():
        return name
    stem = Path(name).name.removesuffix(".toml")
    bundled = BUNDLED_SCENARIOS / f"{stem}.toml"
    return str(bundled) if stem and bundled.exists() else name


def load_scenario(path: str) -> Scenario:
    """Read and parse a scenario file; errors name the file."""
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_FILE_BYTES + 1)  # `run /dev/zero` once read until MemoryError
        if len(raw) > MAX_FILE_BYTES:
            raise ScenarioError(f"{path}: over {MAX_FILE_BYTES} bytes: not a scenario file")
        text = raw.decode("utf-8")
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise ScenarioError(f"{path}: not UTF-8 text") from None
    try:
        return parse_scenario(text)
    except ScenarioError as exc:
        raise ScenarioError(f"{path}: {exc}") from None


def deepest_key(text: str) -> int:
    """The most dots in a key or table header of a TOML text, read line by line (linear:
    tomllib takes quadratic time on a long dotted key, 10 s for 20 000 levels)."""
    deepest = 0
    for line in text.splitlines():
        if "=" in line:
            deepest = max(deepest, line.split("=", 1)[0].count("."))
        elif line.lstrip().startswith("["):
            deepest = max(deepest, line.count("."))
    return deepest


def parse_scenario(text: str) -> Scenario:
    if deepest_key(text) > MAX_KEY_DEPTH:
        raise ScenarioError(f"not a scenario: a key nested deeper than {MAX_KEY_DEPTH} levels")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"not valid TOML: {exc}") from None
    except RecursionError:
        raise ScenarioError("not valid TOML: nested too deeply") from None
    scenario = _Parser().scenario(data)
    check_budget(scenario)
    return scenario


class _Parser:
    """Checks each field as it reads it; `path` is the dotted location for messages."""

    def keys(self, tbl: dict[str, Any], path: str, allowed: set[str]) -> None:
        unknown = sorted(set(tbl) - allowed)
        if unknown:
            where = f" in {path}" if path else ""
            raise ScenarioError(
                f"unknown key{'s' if len(unknown) > 1 else ''} "
                f"{', '.join(repr(u) for u in unknown)}{where}; "
                f"expected some of {', '.join(sorted(allowed))}"
            )

    def table(self, data: dict[str, Any], key: str, path: str = "") -> dict[str, Any]:
        value = data.get(key, {})
        if not isinstance(value, dict):
            raise ScenarioError(f"{path}{key}: expected a table, got {type(value).__name__}")
        return value

    def number(
        self,
        tbl: dict[str, Any],
        key: str,
        path: str,
        default: float | None = None,
        lo: float = -math.inf,
        hi: float = math.inf,
        lo_open: bool = False,
    ) -> float:
        where = f"{path}.{key}" if path else key
        if key not in tbl:
            if default is None:
                raise ScenarioError(f"{where}: missing")
            return default
        value = tbl[key]
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ScenarioError(f"{where}: expected a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ScenarioError(f"{where}: must be finite, got {value}")
        if value < lo or (lo_open and value <= lo) or value > hi:
            lo_s = f"> {lo:g}" if lo_open else f">= {lo:g}"
            rng = f"{lo_s}" if hi == math.inf else f"{lo_s} and <= {hi:g}"
            raise ScenarioError(f"{where}: must be {rng}, got {value:g}")
        return value

    def integer(self, tbl: dict[str, Any], key: str, path: str, default: int, lo: int, hi: int) -> int:
        where = f"{path}.{key}" if path else key
        value = tbl.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{where}: expected a whole number, got {value!r}")
        if not lo <= value <= hi:
            raise ScenarioError(f"{where}: must be between {lo} and {hi}, got {value}")
        return value

    def vector(
        self, tbl: dict[str, Any], key: str, path: str, length: int | None, default: list[float] | None = None
    ) -> np.ndarray:
        where = f"{path}.{key}" if path else key
        if key not in tbl:
            if default is None:
                raise ScenarioError(f"{where}: missing")
            return np.asarray(default, float)
        value = tbl[key]
        if not isinstance(value, list) or not all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in value
        ):
            raise ScenarioError(f"{where}: expected a list of numbers, got {value!r}")
        if length is not None and len(value) != length:
            raise ScenarioError(f"{where}: expected {length} numbers, got {len(value)}")
        arr = np.asarray(value, float)
        if not np.all(np.isfinite(arr)):
            raise ScenarioError(f"{where}: numbers must be finite")
        return arr

    def matrix(self, tbl: dict[str, Any], key: str, path: str, cols: int) -> np.ndarray:
        where = f"{path}.{key}" if path else key
        value = tbl.get(key)
        if not isinstance(value, list) or not value:
            raise ScenarioError(f"{where}: expected a non-empty list of rows of {cols} numbers")
        for n, row in enumerate(value):
            if not (
                isinstance(row, list)
                and len(row) == cols
                and all(isinstance(v, int | float) and not isinstance(v, bool) for v in row)
            ):
                raise ScenarioError(f"{where}[{n + 1}]: expected {cols} numbers, got {row!r}")
        arr = np.asarray(value, float)
        if not np.all(np.isfinite(arr)):
            raise ScenarioError(f"{where}: numbers must be finite")
        return arr

    @staticmethod
    def within(arr: np.ndarray, where: str, unit: str) -> np.ndarray:
        """arr, unless a number is beyond COORDINATE_LIMIT: the same bound as the API's (far
        beyond it, the geometry's rounding says an obstacle is empty or not convex)."""
        if np.any(np.abs(arr) > COORDINATE_LIMIT):
            worst = float(np.max(np.abs(arr)))
            raise ScenarioError(f"{where}: numbers must be within {COORDINATE_LIMIT:g} {unit}, got {worst:g}")
        return arr

    def initial_state(self, x: np.ndarray, where: str) -> np.ndarray:
        """A robot's (x, y, theta, v, omega), bounded: a robot placed at 1e300 was taken and
        its run summed to Infinity. Its speeds stay within MAX_INITIAL_SPEED."""
        self.within(x[:3], where, "m (rad for theta)")
        if np.any(np.abs(x[3:]) > MAX_INITIAL_SPEED):
            raise ScenarioError(
                f"{where}: the speeds v, omega must be within {MAX_INITIAL_SPEED:g} m/s and rad/s, got {x[3:].tolist()}"
            )
        return x

    def boolean(self, tbl: dict[str, Any], key: str, path: str, default: bool) -> bool:
        value = tbl.get(key, default)
        if not isinstance(value, bool):
            raise ScenarioError(f"{path}.{key}: expected true or false, got {value!r}")
        return value

    def scenario(self, data: dict[str, Any]) -> Scenario:
        self.keys(
            data,
            "",
            {
                "name",
                "description",
                "simulation",
                "robot",
                "robots",
                "reference",
                "formation",
                "formation_change",
                "obstacles",
                "weights",
                "controller",
                "planner",
                "sweep",
            },
        )
        name = data.get("name", "scenario")
        description = data.get("description", "")
        if not isinstance(name, str) or not isinstance(description, str):
            raise ScenarioError("name and description must be strings")

        simt = self.table(data, "simulation")
        self.keys(simt, "[simulation]", {"period", "duration", "seed", "substeps", "plant"})
        period = self.number(simt, "period", "simulation", 0.5, lo=0.01, hi=10.0)
        duration = self.number(simt, "duration", "simulation", 60.0, lo=0.0, hi=TIME_LIMIT, lo_open=True)
        seed = self.integer(simt, "seed", "simulation", 0, 0, 2**63 - 1)
        substeps = self.integer(simt, "substeps", "simulation", 10, 1, 1000)
        plant = simt.get("plant", "continuous")
        if plant not in PLANTS:
            raise ScenarioError(f"simulation.plant: expected {' or '.join(map(repr, PLANTS))}, got {plant!r}")

        params = self.robot(self.table(data, "robot"))
        robots = data.get("robots")
        if not isinstance(robots, list) or not robots or not all(isinstance(r, dict) for r in robots):
            raise ScenarioError("robots: expected one [[robots]] table per robot, at least one")
        if len(robots) > MAX_ROBOTS:
            raise ScenarioError(f"robots: at most {MAX_ROBOTS} robots, got {len(robots)}")
        initial, errors, radii = [], [], []
        for n, rob in enumerate(robots):
            path = f"robots[{n + 1}]"
            self.keys(rob, path, {"initial", "param_error", "radius"})
            initial.append(self.initial_state(self.vector(rob, "initial", path, 5), f"{path}.initial"))
            errors.append(self.vector(rob, "param_error", path, 2) if "param_error" in rob else None)
            if errors[-1] is not None and np.any(np.abs(errors[-1]) > 1.0):
                raise ScenarioError(
                    f"{path}.param_error: each entry is dbeta_j / dbeta_j,max "
                    f"and must lie in [-1, 1], got {errors[-1].tolist()}"
                )
            radii.append(self.number(rob, "radius", path, params.radius, lo=0.0, hi=10.0, lo_open=True))
        if any(e is None for e in errors) and not all(e is None for e in errors):
            raise ScenarioError(
                "robots: give param_error for every robot or for none (none: drawn from simulation.seed)"
            )
        param_error = None if errors[0] is None else np.stack(errors)
        self.apart_at_start(np.stack(initial)[:, :2], np.asarray(radii))

        return Scenario(
            name=name,
            description=description,
            params=params,
            initial_states=np.stack(initial),
            param_error=param_error,
            radii=np.asarray(radii),
            reference=self.reference(self.table(data, "reference")),
            formation=self.formation(self.table(data, "formation"), len(robots)),
            obstacles=self.obstacles(data.get("obstacles", [])),
            formation_changes=self.formation_changes(data.get("formation_change", []), np.asarray(radii)),
            weights=self.weights(self.table(data, "weights")),
            period=period,
            duration=duration,
            seed=seed,
            substeps=substeps,
            plant=plant,
            controller=self.controller(self.table(data, "controller")),
            planner=self.planner(self.table(data, "planner")),
            sweep=self.table(data, "sweep"),
        )

    def robot(self, tbl: dict[str, Any]) -> RobotParams:
        self.keys(tbl, "[robot]", settable(RobotParams))
        d = RobotParams()
        pos = dict(lo=0.0, lo_open=True)
        u_max = self.vector(tbl, "u_max", "robot", 2, list(d.u_max))
        if np.any(u_max <= 0):
            raise ScenarioError(f"robot.u_max: torque limits must be > 0, got {u_max.tolist()}")
        frac = self.vector(tbl, "dbeta_frac", "robot", 2, list(d.dbeta_frac))
        if np.any(frac < 0) or np.any(frac >= 1):
            raise ScenarioError(f"robot.dbeta_frac: must lie in [0, 1), got {frac.tolist()}")
        return RobotParams(
            mass=self.number(tbl, "mass", "robot", d.mass, **pos),
            inertia=self.number(tbl, "inertia", "robot", d.inertia, **pos),
            wheel_radius=self.number(tbl, "wheel_radius", "robot", d.wheel_radius, **pos),
            half_axle=self.number(tbl, "half_axle", "robot", d.half_axle, **pos),
            u_max=(float(u_max[0]), float(u_max[1])),
            dbeta_frac=(float(frac[0]), float(frac[1])),
            radius=self.number(tbl, "radius", "robot", d.radius, lo=0.0, hi=10.0, lo_open=True),
        )

    def reference(self, tbl: dict[str, Any]) -> Reference:
        kind = tbl.get("kind", "line")
        if kind == "line":
            self.keys(tbl, "[reference]", {"kind"} | settable(StraightLine))
            d = StraightLine()
            start = self.within(self.vector(tbl, "start", "reference", 2, list(d.start)), "reference.start", "m")
            return StraightLine(
                start=(float(start[0]), float(start[1])),
                heading=self.number(tbl, "heading", "reference", d.heading),
                speed=self.number(tbl, "speed", "reference", d.speed, lo=0.0, hi=10.0),
            )
        if kind == "circle":
            self.keys(tbl, "[reference]", {"kind"} | settable(Circle))
            d = Circle()
            center = self.within(self.vector(tbl, "center", "reference", 2, list(d.center)), "reference.center", "m")
            return Circle(
                center=(float(center[0]), float(center[1])),
                radius=self.number(tbl, "radius", "reference", d.radius, lo=0.5, hi=1e5),
                speed=self.number(tbl, "speed", "reference", d.speed, lo=0.0, hi=10.0),
                start_angle=self.number(tbl, "start_angle", "reference", d.start_angle),
                ccw=self.boolean(tbl, "ccw", "reference", d.ccw),
            )
        if kind == "waypoints":
            self.keys(tbl, "[reference]", {"kind"} | settable(WaypointPath))
            # Bounded like every other coordinate: a waypoint at 1e300 gave a 500 and closed
            # the running simulation (issue 27).
            pts = self.within(self.matrix(tbl, "points", "reference", 2), "reference.points", "m")
            if len(pts) < 2:
                raise ScenarioError("reference.points: at least 2 waypoints")
            if np.any(np.linalg.norm(np.diff(pts, axis=0), axis=1) < 1e-6):
                raise ScenarioError("reference.points: consecutive waypoints must differ")
            return WaypointPath(
                points=tuple(map(tuple, pts.tolist())),
                speed=self.number(tbl, "speed", "reference", 1.0, lo=0.0, hi=10.0, lo_open=True),
            )
        raise ScenarioError(f"reference.kind: expected 'line', 'circle' or 'waypoints', got {kind!r}")

    def formation(self, tbl: dict[str, Any], n_robots: int) -> Formation:
        self.keys(tbl, "[formation]", {"edges", "offsets", "frame"})
        frame = tbl.get("frame", "world")
        if frame not in ("world", "reference"):
            raise ScenarioError(f"formation.frame: expected 'world' or 'reference', got {frame!r}")
        if n_robots == 1 and "edges" not in tbl:
            return Formation(1, (), np.zeros((0, 2)), frame == "reference")
        edges = self.matrix(tbl, "edges", "formation", 2)
        if np.any(edges != np.round(edges)):
            raise ScenarioError("formation.edges: robot numbers must be whole numbers")
        offsets = self.within(self.matrix(tbl, "offsets", "formation", 2), "formation.offsets", "m")
        if len(offsets) != len(edges):
            raise ScenarioError(f"formation.offsets: one d_ij per edge: {len(edges)} edges, {len(offsets)} offsets")
        try:
            return Formation(n_robots, tuple((int(i) - 1, int(j) - 1) for i, j in edges), offsets, frame == "reference")
        except FormationError as exc:
            raise ScenarioError(f"formation: {exc}") from None

    def tables(self, items: Any, key: str, limit: int) -> list[dict[str, Any]]:
        """A [[key]] array of tables, at most `limit` of them."""
        if not isinstance(items, list) or not all(isinstance(c, dict) for c in items):
            raise ScenarioError(f"{key}: expected [[{key}]] tables")
        if len(items) > limit:
            raise ScenarioError(f"{key}: at most {limit}, got {len(items)}")
        return items

    def formation_changes(self, items: Any, radii: np.ndarray) -> tuple[FormationChange, ...]:
        out = []
        for n, tbl in enumerate(self.tables(items, "formation_change", MAX_FORMATION_CHANGES)):
            path = f"formation_change[{n + 1}]"
            self.keys(tbl, path, {"t", "shape", "spacing"})
            t = self.number(tbl, "t", path, 0.0, lo=0.0, hi=TIME_LIMIT)
            shape = tbl.get("shape")
            if shape not in SHAPES:
                raise ScenarioError(f"{path}.shape: one of {', '.join(map(repr, SHAPES))}, got {shape!r}")
            spacing = self.number(tbl, "spacing", path, FormationChange.spacing, lo=0.0, hi=1e3)
            try:
                check_spacing(spacing, radii)
            except FormationError as exc:
                raise ScenarioError(f"{path}.spacing: {exc}") from None
            out.append(FormationChange(t, shape, spacing))
        return tuple(sorted(out, key=lambda c: c.t))

    def obstacles(self, items: Any) -> tuple[Obstacle, ...]:
        out = []
        for n, tbl in enumerate(self.tables(items, "obstacles", MAX_OBSTACLES)):
            path = f"obstacles[{n + 1}]"
            self.keys(tbl, path, {"normals", "offsets", "vertices", "centre", "radius", "velocity", "at_time"})
            velocity = self.within(self.vector(tbl, "velocity", path, 2, [0.0, 0.0]), f"{path}.velocity", "m/s")
            at_time = self.number(tbl, "at_time", path, 0.0, lo=-TIME_LIMIT, hi=TIME_LIMIT)
            rows = tbl.get("vertices", tbl.get("normals"))
            if isinstance(rows, list) and len(rows) > MAX_CORNERS:  # before clipping: 7000 took a minute
                raise ScenarioError(f"{path}: at most {MAX_CORNERS} corners or half-planes, got {len(rows)}")
            try:
                if "centre" in tbl or "radius" in tbl:
                    if "vertices" in tbl or "normals" in tbl or "offsets" in tbl:
                        raise ScenarioError(f"{path}: give a disc's centre and radius, or a polygon, not both")
                    centre = self.within(self.vector(tbl, "centre", path, 2), f"{path}.centre", "m")
                    radius = self.number(tbl, "radius", path, lo=1e-3, hi=1e3)
                    obs = Obstacle.described(centre=centre, radius=radius, velocity=velocity, at_time=at_time)
                elif "vertices" in tbl:
                    if "normals" in tbl or "offsets" in tbl:
                        raise ScenarioError(f"{path}: give vertices or normals and offsets, not both")
                    vertices = self.within(self.matrix(tbl, "vertices", path, 2), f"{path}.vertices", "m")
                    obs = Obstacle.described(vertices, velocity=velocity, at_time=at_time)
                else:
                    normals = self.matrix(tbl, "normals", path, 2)
                    offsets = self.within(self.vector(tbl, "offsets", path, len(normals)), f"{path}.offsets", "m")
                    obs = Obstacle.described(normals=normals, offsets=offsets, velocity=velocity, at_time=at_time)
                if len(obs.normals) > MAX_CORNERS:
                    raise ScenarioError(f"{path}: at most {MAX_CORNERS} corners or half-planes")
                out.append(obs)
            except ObstacleError as exc:
                raise ScenarioError(f"{path}: {exc}") from None
        return tuple(out)

    @staticmethod
    def apart_at_start(positions: np.ndarray, radii: np.ndarray) -> None:
        """Two robots whose discs overlap at t = 0 would be a collision from the first
        instant, which no controller can avoid: refused, naming them."""
        gap = np.linalg.norm(positions[:, None] - positions[None], axis=2) - (radii[:, None] + radii[None])
        i, j = np.triu_indices(len(positions), 1)
        touching = np.flatnonzero(gap[i, j] < 0.0)
        if len(touching):
            a, b = int(i[touching[0]]), int(j[touching[0]])
            raise ScenarioError(
                f"robots[{a + 1}] and robots[{b + 1}]: their discs overlap at the start by "
                f"{-gap[a, b]:.3g} m (radii {radii[a]:g} and {radii[b]:g} m): start them further apart"
            )

    def weights(self, tbl: dict[str, Any]) -> Weights:
        self.keys(tbl, "[weights]", set(WEIGHT_RANGES))
        d = Weights()
        vals = {k: self.number(tbl, k, "weights", getattr(d, k), lo=lo, hi=hi) for k, (lo, hi) in WEIGHT_RANGES.items()}
        return Weights(**vals)

    def controller(self, tbl: dict[str, Any]) -> ControllerSettings:
        # input_bound is the theorem check's own switch (Remark 5), not a scenario's.
        self.keys(tbl, "[controller]", settable(ControllerSettings) - {"input_bound"})
        d = ControllerSettings()
        model = tbl.get("model", d.model)
        if model not in CONTROLLER_MODELS:
            raise ScenarioError(
                f"controller.model: expected {' or '.join(map(repr, CONTROLLER_MODELS))}, got {model!r}"
            )
        kind = tbl.get("kind", d.kind)
        if kind not in CONTROLLERS:
            raise ScenarioError(f"controller.kind: expected {' or '.join(map(repr, CONTROLLERS))}, got {kind!r}")
        solver = tbl.get("solver", d.solver)
        if solver not in SOLVERS:
            raise ScenarioError(f"controller.solver: expected {' or '.join(map(repr, SOLVERS))}, got {solver!r}")
        return ControllerSettings(
            lookahead=self.integer(tbl, "lookahead", "controller", d.lookahead, 0, 200),
            e3_margin=self.number(tbl, "e3_margin", "controller", d.e3_margin, lo=0.0, hi=1.0),
            workers=self.integer(tbl, "workers", "controller", d.workers, 1, 64),
            safety_filter=self.boolean(tbl, "safety_filter", "controller", d.safety_filter),
            keep_apart=self.boolean(tbl, "keep_apart", "controller", d.keep_apart),
            cover_plant_turn=self.boolean(tbl, "cover_plant_turn", "controller", d.cover_plant_turn),
            solver=solver,
            model=model,
            kind=kind,
        )

    def planner(self, tbl: dict[str, Any]) -> AvoidanceSettings:
        self.keys(tbl, "[planner]", settable(AvoidanceSettings) - {"min_steps"})
        d = AvoidanceSettings()
        return AvoidanceSettings(
            enabled=self.boolean(tbl, "enabled", "planner", d.enabled),
            lookahead=self.number(tbl, "lookahead", "planner", d.lookahead, lo=0.0, hi=1e3, lo_open=True),
            safety_margin=self.number(tbl, "safety_margin", "planner", d.safety_margin, lo=0.0, hi=10.0),
            rejoin_time=self.number(tbl, "rejoin_time", "planner", d.rejoin_time, lo=0.0, hi=1e3),
            max_steps=self.integer(tbl, "max_steps", "planner", d.max_steps, 4, 400),
            max_nodes=self.integer(tbl, "max_nodes", "planner", d.max_nodes, 1, 10**6),
            along_reference=self.boolean(tbl, "along_reference", "planner", d.along_reference),
            routes=self.boolean(tbl, "routes", "planner", d.routes),
            lateral_limit=self.number(tbl, "lateral_limit", "planner", d.lateral_limit, lo=0.0, hi=1e3),
            time_limit=self.number(tbl, "time_limit", "planner", d.time_limit, lo=0.0, hi=60.0, lo_open=True),
            retry_period=self.number(tbl, "retry_period", "planner", d.retry_period, lo=0.0, hi=1e3),
        )


def scenario_toml(sc: Scenario) -> str:
    """The scenario as a file that `parse_scenario` reads back to the same scenario: the
    writer beside the reader, so the keys are kept in one module (tests/test_sweep.py
    round-trips every bundled scenario)."""
    import tomli_w

    ref = sc.reference
    if isinstance(ref, StraightLine):
        reference = {"kind": "line", "start": list(ref.start), "heading": ref.heading, "speed": ref.speed}
    elif isinstance(ref, Circle):
        reference = {
            "kind": "circle",
            "center": list(ref.center),
            "radius": ref.radius,
            "speed": ref.speed,
            "start_angle": ref.start_angle,
            "ccw": ref.ccw,
        }
    elif isinstance(ref, WaypointPath):
        reference = {"kind": "waypoints", "points": [list(p) for p in ref.points], "speed": ref.speed}
    else:
        raise ScenarioError(f"cannot write a reference of type {type(ref).__name__}")
    p, f = sc.params, sc.formation
    data: dict[str, Any] = {
        "name": sc.name,
        "description": sc.description,
        "simulation": {
            "period": sc.period,
            "duration": sc.duration,
            "seed": sc.seed,
            "substeps": sc.substeps,
            "plant": sc.plant,
        },
        "robot": {
            "mass": p.mass,
            "inertia": p.inertia,
            "wheel_radius": p.wheel_radius,
            "half_axle": p.half_axle,
            "u_max": list(p.u_max),
            "dbeta_frac": list(p.dbeta_frac),
            "radius": p.radius,
        },
        "robots": [
            {"initial": x.tolist(), "radius": float(r)}
            | ({"param_error": sc.param_error[i].tolist()} if sc.param_error is not None else {})
            for i, (x, r) in enumerate(zip(sc.initial_states, sc.radii, strict=True))
        ],
        "reference": reference,
        "obstacles": [o.as_dict() for o in sc.obstacles],
        "weights": sc.weights.as_dict(),
        "controller": {
            "lookahead": sc.controller.lookahead,
            "e3_margin": sc.controller.e3_margin,
            "workers": sc.controller.workers,
            "safety_filter": sc.controller.safety_filter,
            "keep_apart": sc.controller.keep_apart,
            "cover_plant_turn": sc.controller.cover_plant_turn,
            "solver": sc.controller.solver,
            "model": sc.controller.model,
            "kind": sc.controller.kind,
        },
        # Every planner setting a scenario file has (all but the internal min_steps).
        "planner": {f.name: getattr(sc.planner, f.name) for f in fields(sc.planner) if f.name != "min_steps"},
    }
    if sc.formation_changes:
        data["formation_change"] = [asdict(c) for c in sc.formation_changes]
    if f.edges:
        data["formation"] = {
            "edges": [[i + 1, j + 1] for i, j in f.edges],
            "offsets": f.offsets.tolist(),
            "frame": "reference" if f.rotate_with_heading else "world",
        }
    return tomli_w.dumps(data)
