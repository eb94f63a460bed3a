"""Robustness studies: what a sweep varies, each run's scenario, and each run's outcome.

A `SweepSpec` (from a scenario's `[sweep]` table or `--vary` options) says what changes
from run to run: each robot's true parameters within the bound (uniform in the box, or at
its corners), the initial positions and headings, the obstacles' positions and speeds, and
grids of weights (every combination, the runs spread over them in turn). Run n draws its
variation from its own seed (SeedSequence(spec.seed).spawn), so a run is a pure function of
(scenario, spec, n): `run_scenario` gives the concrete scenario, which `sim.scenario_file.scenario_toml`
writes out so that `formation-sim run` replays it alone; `run_outcome` runs it.

The measured H-infinity ratio of a closed-loop run, after Theorem 1 (docs/method.md 5), is
sum_k |z(k)|^2 / (gamma^2 r sum_k |w(k)|^2 + J*(0)) with z = [Qf^1/2 e~; sqrt(q3) u~], the
true parametric disturbance w_j = dbeta_j u_j / dbeta_j,max of each robot (the 5x2 B1
reading, `error_model`) and J*(0) = sum_i (alpha1_i + alpha2_i) at k = 0. Theorem 1 bounds
it by 1 for the LPV model; here it is measured on the nonlinear robots.
"""

from __future__ import annotations

import itertools
import math
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

from sim.controllers import CONTROLLERS
from sim.formation import stack_eta_sigma
from sim.log import describe_collision, metrics
from sim.scenario import Scenario, ScenarioError
from sim.sdp import WEIGHT_RANGES
from sim.simulation import Simulation

WEIGHT_NAMES = tuple(WEIGHT_RANGES)


@dataclass(frozen=True)
class SweepSpec:
    runs: int = 20
    seed: int = 0
    param_error: str = "uniform"
    """'uniform' in the box |dbeta_j| <= dbeta_j,max, 'corners' (each +-1 at random), or
    'fixed' (the scenario's own)."""
    initial_position: float = 0.0
    """m: each robot's initial x and y moved uniformly within +- this."""
    initial_heading: float = 0.0
    """rad: each robot's initial heading turned uniformly within +- this."""
    obstacle_position: float = 0.0
    """m: each obstacle moved uniformly within +- this in x and y."""
    obstacle_speed: float = 0.0
    """m/s: each obstacle's velocity changed uniformly within +- this per axis."""
    weights: dict[str, tuple[float, ...]] = field(default_factory=dict)
    """Grids of weights; the runs take the combinations in turn."""
    controllers: tuple[str, ...] = ()
    """`[controller] kind`s to compare (`sim.controllers`); combined with the weights' grid,
    the runs take the combinations in turn. Empty: the scenario's own."""

    def __post_init__(self) -> None:
        if not 1 <= self.runs <= 1_000_000:
            raise ScenarioError(f"sweep.runs: must be between 1 and 1000000, got {self.runs}")
        if self.param_error not in ("uniform", "corners", "fixed"):
            raise ScenarioError(
                f"sweep.param_error: expected 'uniform', 'corners' or 'fixed', got {self.param_error!r}"
            )
        for name in ("initial_position", "initial_heading", "obstacle_position", "obstacle_speed"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ScenarioError(f"sweep.{name}: must be a number >= 0, got {value!r}")
        for name, grid in self.weights.items():
            if name not in WEIGHT_NAMES:
                raise ScenarioError(
                    f"sweep.weights: unknown weight {name!r}; expected some of {', '.join(WEIGHT_NAMES)}"
                )
            lo, hi = WEIGHT_RANGES[name]  # the weights' one range rule, checked before any run starts
            if not grid or not all(isinstance(v, float) and lo <= v <= hi for v in grid):
                raise ScenarioError(
                    f"sweep.weights.{name}: expected a list of numbers from {lo:g} to {hi:g}, got {list(grid)!r}"
                )

        unknown = [k for k in self.controllers if k not in CONTROLLERS]
        if unknown or len(set(self.controllers)) < len(self.controllers):
            raise ScenarioError(
                f"sweep.controller: expected distinct names from {', '.join(CONTROLLERS)}, "
                f"got {list(self.controllers)!r}"
            )

    @property
    def grid(self) -> list[dict[str, float]]:
        names = sorted(self.weights)
        return [dict(zip(names, combo, strict=True)) for combo in itertools.product(*(self.weights[n] for n in names))]

    @property
    def combinations(self) -> list[tuple[dict[str, float], str | None]]:
        """(weights, controller kind or None: the scenario's) for the runs to take in turn."""
        return list(itertools.product(self.grid or [{}], self.controllers or [None]))

    def seeds(self) -> list[int]:
        return [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(self.seed).spawn(self.runs)]


def parse_spec(table: dict[str, Any], overrides: dict[str, Any] | None = None) -> SweepSpec:
    """A SweepSpec from a `[sweep]` table and command-line overrides (which win)."""
    data = {**table, **(overrides or {})}
    known = {
        "runs",
        "seed",
        "param_error",
        "initial_position",
        "initial_heading",
        "obstacle_position",
        "obstacle_speed",
        "weights",
        "controller",
    }
    unknown = sorted(set(data) - known - set(WEIGHT_NAMES))
    if unknown:
        raise ScenarioError(
            f"sweep: unknown key{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))}; "
            f"expected some of {', '.join(sorted(known | set(WEIGHT_NAMES)))}"
        )
    weights = dict(data.pop("weights", {}) or {})
    for name in WEIGHT_NAMES:  # `--vary gamma=0.8,1.2` sits at the top level
        if name in data:
            weights[name] = data.pop(name)

    def number(where: str, value: object, whole: bool = False) -> float:
        try:
            x = float(value)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            x = math.nan
        if isinstance(value, bool) or not math.isfinite(x) or x < 0 or (whole and x != int(x)):
            raise ScenarioError(f"sweep.{where}: expected a {'whole ' if whole else ''}number >= 0, got {value!r}")
        return x

    grids = {
        k: tuple(number(f"weights.{k}", v) for v in (g if isinstance(g, list | tuple) else [g]))
        for k, g in weights.items()
    }
    try:
        return SweepSpec(
            runs=int(number("runs", data.get("runs", 20), whole=True)),
            seed=int(number("seed", data.get("seed", 0), whole=True)),
            param_error=str(data.get("param_error", "uniform")),
            initial_position=number("initial_position", data.get("initial_position", 0.0)),
            initial_heading=number("initial_heading", data.get("initial_heading", 0.0)),
            obstacle_position=number("obstacle_position", data.get("obstacle_position", 0.0)),
            obstacle_speed=number("obstacle_speed", data.get("obstacle_speed", 0.0)),
            weights=grids,
            controllers=controller_names(data.get("controller", [])),
        )
    except ScenarioError:
        raise
    except (TypeError, ValueError) as exc:
        raise ScenarioError(f"sweep: {exc}") from None


def controller_names(value: object) -> tuple[str, ...]:
    """`controller = ["paper", "lqr"]` in [sweep], or "paper,lqr" from --vary."""
    names = value.split(",") if isinstance(value, str) else value
    if not isinstance(names, list | tuple) or not all(isinstance(n, str) for n in names):
        raise ScenarioError(f"sweep.controller: expected names from {', '.join(CONTROLLERS)}, got {value!r}")
    return tuple(n.strip() for n in names)


def run_scenario(base: Scenario, spec: SweepSpec, run: int, seed: int) -> Scenario:
    """The concrete scenario of run `run` (its own seed; SDPs on one thread, as the runs
    themselves are what is spread over the cores)."""
    rng = np.random.default_rng(seed)
    n = base.n_robots
    if spec.param_error == "uniform":
        param_error = rng.uniform(-1.0, 1.0, (n, 2))
    elif spec.param_error == "corners":
        param_error = rng.choice([-1.0, 1.0], (n, 2))
    else:
        param_error = base.param_error if base.param_error is not None else rng.uniform(-1.0, 1.0, (n, 2))
    initial = np.array(base.initial_states, float)
    initial[:, :2] += rng.uniform(-1, 1, (n, 2)) * spec.initial_position
    initial[:, 2] += rng.uniform(-1, 1, n) * spec.initial_heading
    obstacles = tuple(
        replace(
            o.translated(rng.uniform(-1, 1, 2) * spec.obstacle_position),
            velocity=o.velocity + rng.uniform(-1, 1, 2) * spec.obstacle_speed,
        )
        for o in base.obstacles
    )
    chosen, kind = spec.combinations[run % len(spec.combinations)]
    weights = replace(base.weights, **chosen)
    return replace(
        base,
        name=f"{base.name} [run {run}]",
        initial_states=initial,
        param_error=param_error,
        obstacles=obstacles,
        weights=weights,
        seed=seed,
        controller=replace(base.controller, workers=1, kind=kind or base.controller.kind),
    )


def hinf_ratio(sim: Simulation) -> float:
    """sum|z|^2 / (gamma^2 r sum|w|^2 + J*(0)) of a closed-loop run (module docstring)."""
    recs = sim.records
    if not recs:
        return float("nan")
    f = sim.scenario.formation
    w_frac = sim.team.dbeta / sim.scenario.params.dbeta_max  # dbeta_j / dbeta_j,max, (Na, 2)
    z2 = w2 = 0.0
    for r in recs:
        wt = r.weights
        e = r.state - r.place
        e[:, 2] = (e[:, 2] + np.pi) % (2 * np.pi) - np.pi
        stacked = stack_eta_sigma(e)
        z2 += float(stacked @ f.qf(wt.q1, wt.q2) @ stacked + wt.q3 * np.sum(r.decision.u_tilde**2))
        w2 += float(wt.gamma**2 * wt.r * np.sum((w_frac * r.u) ** 2))
    j0 = float(sum(res.alpha1 + res.alpha2 for res in recs[0].decision.results if res.ok))
    return z2 / (w2 + j0) if w2 + j0 > 0 else float("nan")


@dataclass
class RunRow:
    """One run of a study: what it was, what it came to, or why it failed. `as_dict` is its
    row in results.jsonl and runs.csv (the weights flattened into q1 ... gamma)."""

    run: int
    seed: int
    status: str = "ok"
    """'ok' or 'failed'."""
    controller: str = ""
    collided: bool | None = None
    collision: str = ""
    min_clearance: float | None = None
    max_input_ratio: float | None = None
    formation_error: float | None = None
    tracking_error: float | None = None
    replans: int | None = None
    replan_failures: int | None = None
    sdp_fallbacks: int | None = None
    safety_interventions: int | None = None
    hinf_ratio: float | None = None
    wall_time: float = 0.0
    weights: dict[str, float] = field(default_factory=dict)
    param_error_max: float | None = None
    scenario_file: str = ""
    error: str = ""
    traceback: str = ""

    def as_dict(self) -> dict[str, Any]:
        flat = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "weights"}
        at = list(flat).index("param_error_max")
        items = list(flat.items())
        return dict(items[:at] + [(n, self.weights.get(n)) for n in WEIGHT_NAMES] + items[at:])

    @staticmethod
    def of(row: dict[str, Any]) -> RunRow:
        """A row read back (results.jsonl)."""
        known = {f.name for f in fields(RunRow)} - {"weights"}
        weights = {n: row[n] for n in WEIGHT_NAMES if row.get(n) is not None}
        return RunRow(**{k: v for k, v in row.items() if k in known}, weights=weights)


def run_outcome(scenario_of: Callable[[], Scenario], run: int, seed: int, duration: float | None = None) -> RunRow:
    """Run one scenario and summarise it. `scenario_of` gives it (the sweep's workers read it
    from TOML text, `formation_sim.sweep_runner.run_job`): a scenario that cannot be had is
    a failed row like any other. Never raises: a failure is a row with its error."""
    import warnings

    warnings.filterwarnings("ignore", message="Solution may be inaccurate")
    start = time.perf_counter()
    row = RunRow(run, seed)
    try:
        scenario = scenario_of()
        row.weights, row.controller = scenario.weights.as_dict(), scenario.controller.kind
        if scenario.param_error is not None:
            row.param_error_max = float(np.max(np.abs(scenario.param_error)))
        with Simulation(scenario) as sim:
            sim.run(duration)
            m = metrics(sim, time.perf_counter() - start)
            row.collided, row.safety_interventions = m.collided, m.safety_interventions
            row.collision = "; ".join(describe_collision(c) for c in m.collisions)
            row.min_clearance, row.max_input_ratio = m.min_clearance, m.max_input_ratio
            row.formation_error, row.tracking_error = m.formation_error, m.tracking_error
            row.replans, row.replan_failures, row.sdp_fallbacks = m.replans, m.replan_failures, m.sdp_fallbacks
            row.hinf_ratio = hinf_ratio(sim)
    except Exception as exc:  # recorded, never fatal to the sweep
        row.status, row.error = "failed", f"{type(exc).__name__}: {exc}"
        row.traceback = traceback.format_exc(limit=5)
    row.wall_time = time.perf_counter() - start
    return row
