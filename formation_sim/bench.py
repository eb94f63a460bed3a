"""`formation-sim bench`: speed figures measured in one run on this machine.

Reports medians and p95s (machines are noisy; no timing is asserted anywhere):
- the per-robot SDP time inside the closed loop of Example 1, the solver's own share of
  it and the overhead outside the solver relative to the solver's time (target <= 15%);
- the same SDPs solved with cvxpy's default solver for comparison;
- the closed loop's real-time factor (simulated s per wall s) for 3, 6 and 12 robots
  (targets: >= 10 for Example 1's 3 robots, >= 1 for 12), and 1 vs 2 solver threads;
- replanning (Problem 3, as the closed loop's trigger poses it): per case (Examples 1 and
  2, three obstacles, a box head-on), over 20 seeds of obstacle placements, the median and
  p95 time, how many planned, and the effort against the MILP's without blocking binaries
  (targets: median <= 0.25 s, p95 <= 0.5 s, effort within 10%); SCIP against HiGHS;
- sweeps: runs of Example 1 per minute on local worker processes against one process
  (target: close to linear in cores, at least 1.7x on 2);
- the safety property over random set-ups (`formation_sim.random_setups`, 50 seeds, 8 with
  --quick): pass rate, collisions, torques, arrivals.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import cvxpy as cp
import numpy as np
from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import CLARABEL

from sim.avoidance import Avoidance, Need, solve_need
from sim.controller import ControllerSettings
from sim.formation import Formation
from sim.obstacles import Obstacle
from sim.planner import replan
from sim.reference import StraightLine
from sim.scenario import BUNDLED_SCENARIOS, Scenario, load_scenario, request_for
from sim.sdp import RobotSdp
from sim.simulation import Simulation

SCENARIOS = BUNDLED_SCENARIOS


def team_scenario(n_robots: int, workers: int = 2, seed: int = 0) -> Scenario:
    """n robots in rows of three behind a leader on a straight line, starting off formation."""
    base = load_scenario(str(SCENARIOS / "example1.toml"))
    rng = np.random.default_rng(seed)
    places = np.array([[-2.0 * ((k + 2) // 3), ((k + 2) % 3 - 1) * 1.5] for k in range(n_robots)])
    places[0] = 0.0
    edges = tuple((0, k) if k < 3 else (k - 3, k) for k in range(1, n_robots))
    offsets = np.array([places[j] - places[i] for i, j in edges]).reshape(-1, 2)
    start = np.array([-50.0, 0.0])
    initial = np.zeros((n_robots, 5))
    initial[:, :2] = start + places + rng.uniform(-0.5, 0.5, (n_robots, 2))
    initial[:, 2] = rng.uniform(-0.1, 0.1, n_robots)
    return replace(
        base,
        name=f"{n_robots} robots",
        initial_states=initial,
        param_error=rng.uniform(-1, 1, (n_robots, 2)),
        radii=np.full(n_robots, 0.3),
        reference=StraightLine((-50.0, 0.0), 0.0, 1.0),
        formation=Formation(n_robots, edges, offsets),
        obstacles=(),
        controller=ControllerSettings(workers=workers),
    )


def _loop(scenario: Scenario, duration: float) -> tuple[float, Simulation]:
    with Simulation(scenario) as sim:
        start = time.perf_counter()
        sim.run(duration)
        return sim.t / (time.perf_counter() - start), sim


def run_bench(quick: bool = False) -> Iterator[str]:
    duration = 20.0 if quick else 40.0
    ex1 = load_scenario(str(SCENARIOS / "example1.toml"))
    ex1 = replace(ex1, obstacles=(), planner=replace(ex1.planner, enabled=False))
    yield f"Closed loop of Example 1 (3 robots, no obstacle), {duration:.0f} s simulated"
    rtf, sim = _loop(ex1, duration)
    results = [res for r in sim.records for res in r.decision.results]
    total = np.array([r.solve_time for r in results]) * 1e3
    n_vertices = sorted({d.vertices.shape[0] for r in sim.records for d in r.decision.inputs})
    yield (
        f"  per-robot SDP in the loop ({len(results)} solves, 2 threads, vertices {n_vertices}): "
        f"median {np.median(total):.1f} ms, p95 {np.percentile(total, 95):.1f} ms"
    )
    yield f"  real-time factor with 2 threads: {rtf:.1f}x (target >= 10x)"
    # The same solves again on one thread, timing the solver call itself apart from cvxpy.
    q_i = ex1.formation.q_scalar(ex1.weights.q1, ex1.weights.q2)
    sdps: dict[int, RobotSdp] = {}
    inside: list[float] = []
    original = CLARABEL.solve_via_data

    def timed(self, *args, **kwargs):
        start = time.perf_counter()
        try:
            return original(self, *args, **kwargs)
        finally:
            inside.append(time.perf_counter() - start)

    CLARABEL.solve_via_data = timed
    whole, own = [], []
    try:
        for d in [d for r in sim.records for d in r.decision.inputs]:
            sdp = sdps.setdefault(
                d.vertices.shape[0], RobotSdp(sim.controller.b1, sim.controller.b2, d.vertices.shape[0])
            )
            res = sdp.solve(d, ex1.weights, q_i)
            whole.append(res.solve_time)
            own.append(res.solver_time)
    finally:
        CLARABEL.solve_via_data = original
    whole_a, call_a, own_a = np.array(whole), np.array(inside), np.array(own)
    yield (
        f"  one thread: per solve median {np.median(whole_a) * 1e3:.1f} ms; the Clarabel call (set-up and "
        f"solve) {np.median(call_a) * 1e3:.1f} ms, of which its reported solve {np.median(own_a) * 1e3:.1f} ms"
    )
    yield (
        f"  overhead outside the solver call (cvxpy: parameters in, solution out): median "
        f"{np.median((whole_a - call_a) / call_a):.1%} of the solver's time (target <= 15%); counting "
        f"Clarabel's set-up as overhead too: {np.median((whole_a - own_a) / own_a):.1%}"
    )

    # The same SDPs with cvxpy's default solver (SCS for SDPs).
    inputs = [
        d for r in sim.records[:: max(1, len(sim.records) // (4 if quick else 10))] for d in r.decision.inputs[:1]
    ]
    sdp = RobotSdp(sim.controller.b1, sim.controller.b2, inputs[0].vertices.shape[0])
    q_i = ex1.formation.q_scalar(ex1.weights.q1, ex1.weights.q2)
    default_times, statuses, default_name = [], [], ""
    for d in inputs:
        if d.vertices.shape[0] != sdp.n_vertices:
            continue
        sdp.solve(d, ex1.weights, q_i)  # loads the parameters
        start = time.perf_counter()
        sdp.problem.solve()
        default_times.append(time.perf_counter() - start)
        statuses.append(sdp.problem.status)
        default_name = sdp.problem.solver_stats.solver_name
    clarabel_ms = np.median(whole_a) * 1e3
    default_ms = np.median(default_times) * 1e3
    yield (
        f"  same SDP with cvxpy's default solver ({default_name}): median {default_ms:.1f} ms "
        f"over {len(default_times)} solves ({default_ms / clarabel_ms:.1f}x Clarabel); "
        f"statuses {sorted(set(statuses))}"
    )

    yield "Real-time factor by team size (simulated s per wall s, 2 solver threads)"
    for n in (3, 6, 12):
        rtf, sim = _loop(team_scenario(n), duration / 2)
        per = np.median([res.solve_time for r in sim.records for res in r.decision.results]) * 1e3
        step = np.median([r.wall_time for r in sim.records]) * 1e3
        yield f"  {n:2d} robots: {rtf:5.1f}x real time, step median {step:.0f} ms, SDP median {per:.1f} ms"
    rtf1, _ = _loop(team_scenario(3, workers=1), duration / 2)
    rtf2, _ = _loop(team_scenario(3, workers=2), duration / 2)
    yield f"  3 robots, 1 thread {rtf1:.1f}x vs 2 threads {rtf2:.1f}x: speed-up {rtf2 / rtf1:.2f}"
    yield from run_replan_bench(quick)
    yield from run_sweep_bench(quick)
    yield from run_property_bench(quick)


def run_property_bench(quick: bool = False) -> Iterator[str]:
    """The closed loop's safety and liveness over random set-ups (not timed)."""
    from formation_sim.random_setups import check_setup

    seeds = range(8 if quick else 50)
    yield f"Safety property over {len(seeds)} random set-ups (3-8 robots, any heading, 1-3 obstacles)"
    outcomes = [check_setup(s) for s in seeds]
    passed = [o for o in outcomes if o.passed]
    yield (
        f"  passed {len(passed)}/{len(outcomes)}: collisions {sum(o.min_clearance <= 0 for o in outcomes)}, "
        f"beyond a torque limit {sum(o.max_input_ratio > 1 + 1e-9 for o in outcomes)}, "
        f"not at their places with room {sum(not o.arrived for o in outcomes)}; "
        f"worst clearance {min(o.min_clearance for o in outcomes):.3f} m"
    )
    yield (
        f"  fallback robot-steps {sum(o.fallbacks for o in outcomes)}, safety interventions "
        f"{sum(o.interventions for o in outcomes)}, replans {sum(o.replans for o in outcomes)}, "
        f"failed attempts {sum(o.replan_failures for o in outcomes)}"
    )
    for o in outcomes:
        if not o.passed:
            yield f"  failed: seed {o.seed}: {o}"


def _box(x0: float, x1: float, y0: float, y1: float, velocity: tuple[float, float] = (0.0, 0.0)) -> Obstacle:
    return Obstacle.from_vertices(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]), np.array(velocity))


def replan_cases() -> list[tuple[str, Scenario]]:
    """The issue's four: Examples 1 and 2, three obstacles, a box coming head-on."""
    ex1 = load_scenario(str(SCENARIOS / "example1.toml"))
    ex2 = load_scenario(str(SCENARIOS / "example2.toml"))
    three = replace(ex1, obstacles=(ex1.obstacles[0], _box(7.0, 9.0, -3.5, -1.2), _box(12.0, 13.5, 0.8, 3.0)))
    head_on = replace(ex1, obstacles=(_box(10.0, 11.5, -0.75, 0.75, (-0.5, 0.0)),))
    return [("Example 1", ex1), ("Example 2", ex2), ("three obstacles", three), ("moving head-on", head_on)]


def first_need(scenario: Scenario, seed: int) -> Need | None:
    """Problem 3 as the closed loop's trigger first poses it (the team on its reference),
    with every obstacle moved by up to 1.5 m in x and y (seed 0: where the scenario has it)."""
    rng = np.random.default_rng(seed)
    obstacles = [o.translated(rng.uniform(-1.5, 1.5, 2)) if seed else o for o in scenario.obstacles]
    sc = scenario
    avoidance = Avoidance(sc.planner, sc.params, sc.formation, sc.radii, sc.period, sc.reference)
    for k in range(int(sc.duration / sc.period)):
        need = avoidance.need(k * sc.period, obstacles)
        if need is not None:
            return need
    return None


def run_replan_bench(quick: bool = False) -> Iterator[str]:
    seeds = range(5 if quick else 20)
    yield (
        f"Replanning, Problem 3, as the trigger poses it, {len(seeds)} seeds of obstacle placements each"
        " (targets: median <= 0.25 s, p95 <= 0.5 s, effort within 10% of the unblocked MILP's)"
    )
    for name, sc in replan_cases():
        times, ok, ratios, stages = [], 0, [], []
        for seed in seeds:
            need = first_need(sc, seed)
            if need is None:
                continue
            plan = solve_need(need)
            times.append(plan.solve_time)
            ok += plan.ok
            stages.append(plan.n_binaries == 0)
            if plan.ok:
                # The reference: the MILP with a binary set per interval (no blocking), then the QPs.
                request = next(r for r in need.requests if r.steps == len(plan.inputs))
                best = replan(replace(request, max_nodes=50_000), global_stage=False, milp_block=1)
                if best.ok:
                    ratios.append(float(np.sum(plan.inputs**2) / np.sum(best.inputs**2)))
        t = np.array(times) * 1e3
        ratio = np.array(ratios)
        yield (
            f"  {name:16s} median {np.median(t):4.0f} ms, p95 {np.percentile(t, 95):4.0f} ms; "
            f"planned {ok}/{len(times)} ({sum(stages)} by the global stage alone); effort / unblocked optimum: "
            f"median {np.median(ratio):.2f}, max {ratio.max():.2f}, within 1.10 in {np.sum(ratio <= 1.1)}/{len(ratio)}"
        )
    if "SCIP" in cp.installed_solvers():
        req = request_for(load_scenario(str(SCENARIOS / "example1.toml")), 36.5, 46)
        highs = replan(req, global_stage=False)
        scip = replan(req, milp_solver=cp.SCIP, global_stage=False)
        yield (
            f"  the same MILP (Example 1): HiGHS {highs.milp_time * 1e3:.0f} ms, SCIP {scip.milp_time * 1e3:.0f} ms; "
            f"plans' effort {np.sum(highs.inputs**2):.4f} vs {np.sum(scip.inputs**2):.4f}"
        )


def run_sweep_bench(quick: bool = False) -> Iterator[str]:
    import os
    import tempfile

    from formation_sim.sweep_runner import run_sweep
    from sim.sweep import SweepSpec

    ex1 = load_scenario(str(SCENARIOS / "example1.toml"))
    runs, duration = (4, 20.0) if quick else (8, 40.0)
    cores = os.cpu_count() or 1
    yield f"Sweeps: {runs} runs of Example 1 ({duration:.0f} s each, parameter errors at the corners)"
    rates = {}
    for workers in sorted({1, cores}):
        with tempfile.TemporaryDirectory() as out:
            start = time.perf_counter()
            run_sweep(
                ex1,
                SweepSpec(runs=runs, seed=3, param_error="corners"),
                Path(out),
                workers=workers,
                duration=duration,
                progress=False,
            )
            rates[workers] = runs / (time.perf_counter() - start) * 60.0
        yield f"  {workers} worker process{'es' if workers > 1 else ''}: {rates[workers]:.1f} runs/min"
    if cores > 1:
        yield f"  speed-up on {cores} cores: {rates[cores] / rates[1]:.2f}x (target >= 1.7x on 2)"
