"""`formation-sim bench`: speed figures measured in one run on this machine.

Reports medians and p95s (machines are noisy; no timing is asserted anywhere):
- the per-robot SDP (Example 1's, one at a time): median and p95 per vertex count, and
  how many certificates pass the eigenvalue check of (27a)-(27e) (targets, issue 26: <= 5 ms,
  <= 8 ms at 3 vertices);
- the closed loop for 3, 6 and 12 robots on 1 and 2 cores (workers): real-time factors, the
  speed-up (target >= 1.8x for 6+ robots) and whether the inputs are identical;
- `formation-sim run` as a new process: Example 1 (target >= 20x real time), 12 robots
  (>= 10x), the 50 robots of team50.toml (>= 3x), and the process start alone;
- 50 and 200 robots with their SDPs on a Dask LocalCluster against local threads (target:
  200 robots >= 1x);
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

from sim import structured_sdp
from sim.avoidance import Avoidance, Need, plan_request, solve_need
from sim.controller import ControllerSettings
from sim.formation import Formation
from sim.obstacles import Obstacle
from sim.planner import PlanRequest, replan
from sim.reference import StraightLine
from sim.scenario import Scenario
from sim.scenario_file import BUNDLED_SCENARIOS, load_scenario
from sim.sdp import LMI_TOLERANCE, SOLVERS, compiled_sdp, lmi_margins
from sim.simulation import Simulation

SCENARIOS = BUNDLED_SCENARIOS


def request_for(
    scenario: Scenario, t0: float, steps: int, obstacles: tuple[Obstacle, ...] | None = None
) -> PlanRequest:
    """Problem 3 for a scenario's team, from its original reference's state at t0."""
    return plan_request(
        scenario.planner,
        scenario.params,
        scenario.formation,
        scenario.radii,
        scenario.period,
        scenario.reference,
        t0,
        scenario.reference.state(np.array([t0]))[0],
        steps,
        scenario.obstacles if obstacles is None else obstacles,
    )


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
    yield from run_sdp_bench(quick)
    yield from run_team_bench(quick)
    yield from run_layer_bench(quick)
    yield from run_shell_bench(quick)
    yield from run_cluster_bench(quick)
    yield from run_replan_bench(quick)
    yield from run_sweep_bench(quick)
    yield from run_property_bench(quick)


def _percentiles(ms: np.ndarray) -> str:
    return f"median {np.median(ms):.1f} ms, p95 {np.percentile(ms, 95):.1f} ms"


def run_sdp_bench(quick: bool = False) -> Iterator[str]:
    """Example 1's SDPs (a closed loop without obstacles), solved again one at a time."""
    duration = 20.0 if quick else 40.0
    ex1 = load_scenario(str(SCENARIOS / "example1.toml"))
    ex1 = replace(ex1, obstacles=(), planner=replace(ex1.planner, enabled=False))
    _, sim = _loop(ex1, duration)
    inputs = [d for r in sim.records for d in r.decision.inputs]
    q_i = ex1.formation.q_scalar(ex1.weights.q1, ex1.weights.q2)
    b1, b2 = sim.controller.b1, sim.controller.b2
    yield (
        f"Per-robot SDP (27), Example 1's {len(inputs)} of {duration:.0f} s, one at a time "
        "(targets: median <= 5 ms, p95 <= 8 ms, every certificate valid)"
    )
    # Each instance solved by both, one after the other, so that the machine's drift moves
    # both alike: the speed-up is the median of the pairs' ratios.
    pairs = [
        tuple(compiled_sdp(b1, b2, d.vertices.shape[0]).solve(d, ex1.weights, q_i, solver) for solver in SOLVERS)
        for d in inputs
    ]
    for k, name in enumerate(SOLVERS):
        results = [pair[k] for pair in pairs]
        whole = np.array([r.solve_time for r in results]) * 1e3
        own = np.array([r.solver_time for r in results]) * 1e3
        margins = [lmi_margins(r, d, b1, b2, ex1.weights, q_i) for r, d in zip(results, inputs, strict=True) if r.ok]
        valid = sum(min(m.values()) >= -LMI_TOLERANCE and m["27c"] > 0 for m in margins)
        worst = min(min(m.values()) for m in margins)
        by = sum(r.solver == name for r in results)
        yield (
            f"  {name}: {_percentiles(whole)}; the solver's own {np.median(own):.1f} ms; answered by it "
            f"{by}/{len(results)}; certificates valid by eigenvalues of (27a)-(27e), (27d) in its 17x17 form: "
            f"{valid}/{len(results)} (least eigenvalue {worst:.1e}, tolerance {LMI_TOLERANCE:g})"
        )
        for n_vertices in sorted({d.vertices.shape[0] for d in inputs}):
            ms = np.array([w for w, d in zip(whole, inputs, strict=True) if d.vertices.shape[0] == n_vertices])
            yield f"    {n_vertices} vertices: {len(ms)} solves, {_percentiles(ms)}"
    ours, theirs = SOLVERS.index("structured"), SOLVERS.index("clarabel")
    ratio = np.median([pair[ours].solve_time / pair[theirs].solve_time for pair in pairs])
    du = max(float(np.max(np.abs(p[ours].u - p[theirs].u))) for p in pairs if p[ours].ok and p[theirs].ok)
    yield f"  structured / clarabel, median of the paired times: {ratio:.2f}; inputs differ by at most {du:.1e} N m"
    yield from _warm_sequence_figures(ex1, sim, "Example 1")
    circle = load_scenario(str(SCENARIOS / "circle.toml"))
    circle = replace(circle, obstacles=(), planner=replace(circle.planner, enabled=False))
    yield from _warm_sequence_figures(circle, _loop(circle, duration)[1], "the circle")


def _warm_sequence_figures(scenario: Scenario, sim: Simulation, label: str) -> Iterator[str]:
    """The structured solver as a closed loop calls it: each robot's SDPs in their order,
    each started from the robot's last iterate (cold where there is none), against cold
    starts of the same instances, interleaved; per vertex count."""
    q_i = scenario.formation.q_scalar(scenario.weights.q1, scenario.weights.q2)
    b1, b2 = sim.controller.b1, sim.controller.b2
    inputs = [(i, d) for r in sim.records for i, d in enumerate(r.decision.inputs)]
    starts: dict[int, structured_sdp.Iterate | None] = {}
    warm, cold = [], []
    for i, d in inputs:
        sdp = compiled_sdp(b1, b2, d.vertices.shape[0])
        started = sdp.solve(d, scenario.weights, q_i, "structured", starts.get(i))
        cold.append(sdp.solve(d, scenario.weights, q_i, "structured").solve_time)
        starts[i] = started.iterate
        warm.append(started)
    for n_vertices in sorted({d.vertices.shape[0] for _, d in inputs}):
        rows = [k for k, (_, d) in enumerate(inputs) if d.vertices.shape[0] == n_vertices]
        ms = np.array([warm[k].solve_time for k in rows]) * 1e3
        ratio = np.median([warm[k].solve_time / cold[k] for k in rows])
        by = sum(warm[k].solver == "structured" for k in rows)
        target = "median <= 5 ms, p95 <= 8 ms" if n_vertices <= 3 else "median <= 6 ms"
        yield (
            f"  structured, warm-started in each robot's order as a run solves them ({label}, "
            f"{n_vertices} vertices, {len(rows)} solves): {_percentiles(ms)} (target {target}); "
            f"answered by it {by}/{len(rows)}; warm / cold, median of the pairs: {ratio:.2f}"
        )


def run_team_bench(quick: bool = False) -> Iterator[str]:
    duration = 10.0 if quick else 20.0
    yield f"Closed loop by team size, {duration:.0f} s simulated (real-time factor: simulated s per wall s)"
    for n in (3, 6, 12):
        # 1 and 2 workers in turn, REPEATS times: the speed-up is the median of the pairs'
        # ratios, which a machine whose speed drifts moves far less than one pair.
        pairs = [
            (_loop(team_scenario(n, workers=1), duration), _loop(team_scenario(n, workers=2), duration))
            for _ in range(REPEATS)
        ]
        (_, serial), (_, threaded) = pairs[-1]
        same = all(np.array_equal(a.u, b.u) for a, b in zip(serial.records, threaded.records, strict=True))
        per = np.median([res.solve_time for r in threaded.records for res in r.decision.results]) * 1e3
        ones, twos = (np.median([pair[k][0] for pair in pairs]) for k in (0, 1))
        ratio = np.median([two[0] / one[0] for one, two in pairs])
        yield (
            f"  {n:2d} robots: 1 worker {ones:5.1f}x, 2 workers {twos:5.1f}x real time: speed-up {ratio:.2f} "
            f"(target >= 1.8 for 6+; median of {REPEATS} pairs), inputs identical: {same}; SDP median {per:.1f} ms"
        )


def run_layer_bench(quick: bool = False) -> Iterator[str]:
    """What the team layer (`sim.separation`) costs a step, by team size: teams that start
    off formation, in rows 1.5 m apart, and close up (their robots near each other)."""
    duration = 10.0 if quick else 20.0
    yield f"Team layer (robots kept apart) by team size, {duration:.0f} s from off formation (target: <= 10% of a step)"
    for n in (3, 12, 50):
        _, sim = _loop(team_scenario(n), duration)
        layer = np.array([r.layer_time for r in sim.records]) * 1e3
        step = np.array([r.wall_time for r in sim.records]) * 1e3
        acted = sum(int(r.apart_intervention.sum() + (r.giving_way >= 0).sum()) for r in sim.records)
        yield (
            f"  {n:2d} robots: layer median {np.median(layer):.2f} ms (p95 {np.percentile(layer, 95):.2f}) of a "
            f"{np.median(step):.0f} ms step: {np.median(layer / step):.1%}; it acted in {acted} robot-periods"
        )


REPEATS = 3
"""Runs behind each timed figure of the closed loop and the shell (their median)."""


def _shell_run(scenario: str, duration: float | None = None) -> float:
    """Median wall seconds of `formation-sim run` as a new process, from the shell."""
    return float(np.median([_one_shell_run(scenario, duration) for _ in range(REPEATS)]))


def _one_shell_run(scenario: str, duration: float | None = None) -> float:
    import subprocess
    import sys
    import tempfile

    with tempfile.TemporaryDirectory() as out:
        cmd = [sys.executable, "-m", "formation_sim", "run", scenario, "--out", out]
        cmd += [] if duration is None else ["--duration", f"{duration:g}"]
        start = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True)
        return time.perf_counter() - start


def run_shell_bench(quick: bool = False) -> Iterator[str]:
    import subprocess
    import sys
    import tempfile

    from sim.scenario_file import scenario_toml

    yield "`formation-sim run` from the shell (process start, SDPs built, run, log written)"
    starts = []
    for _ in range(REPEATS):
        start = time.perf_counter()
        subprocess.run([sys.executable, "-c", "import formation_sim.cli, sim.simulation"], check=True)
        starts.append(time.perf_counter() - start)
    yield f"  process start and imports: {np.median(starts):.2f} s (medians of {REPEATS} runs)"
    ex1 = load_scenario(str(SCENARIOS / "example1.toml"))
    team50 = load_scenario(str(SCENARIOS / "team50.toml"))
    cases = [
        ("Example 1", ex1, ex1.duration, 20.0),
        ("12 robots", replace(team_scenario(12), name="team12"), 20.0 if quick else 40.0, 10.0),
        ("50 robots, team50", team50, 10.0 if quick else team50.duration, 3.0),
    ]
    # Each case as a scenario file per solver, run in turn: the same process start, imports
    # and log, only [controller] solver differs.
    with tempfile.TemporaryDirectory() as tmp:
        for label, scenario, sim_s, target in cases:
            figures = []
            for solver in SOLVERS:
                path = Path(tmp) / f"{scenario.name}-{solver}.toml"
                settings = replace(scenario.controller, solver=solver)
                path.write_text(scenario_toml(replace(scenario, controller=settings)))
                wall = _shell_run(str(path), sim_s)
                figures.append(f"{solver} {wall:.1f} s, {sim_s / wall:.1f}x")
            yield f"  {label} ({sim_s:.0f} s): {'; '.join(figures)} real time (target >= {target:g}x)"


def run_cluster_bench(quick: bool = False) -> Iterator[str]:
    """The robots' SDPs on a Dask LocalCluster (`run --scheduler`) against this process's threads."""
    from distributed import Client, LocalCluster

    from formation_sim.cluster import ClusterExecutor

    duration = 3.0 if quick else 10.0
    yield (
        f"Robots' SDPs on a Dask LocalCluster (2 worker processes) vs 2 local workers, {duration:.0f} s simulated "
        "(target: 200 robots >= 1x)"
    )
    with (
        LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster,
        Client(cluster) as client,
    ):
        executor = ClusterExecutor(client)  # as `run --scheduler` makes it
        for n in (50, 200):
            for solver in SOLVERS:
                scenario = team_scenario(n)
                scenario = replace(scenario, controller=replace(scenario.controller, solver=solver))
                rtf_local, local = _loop(scenario, duration)
                remote_sc = replace(scenario, controller=replace(scenario.controller, workers=2))
                with Simulation(remote_sc, executor=executor) as sim:
                    start = time.perf_counter()
                    sim.run(duration)
                    rtf_remote = sim.t / (time.perf_counter() - start)
                same = all(np.array_equal(a.u, b.u) for a, b in zip(local.records, sim.records, strict=True))
                yield (
                    f"  {n:3d} robots, {solver}: threads {rtf_local:.2f}x, cluster {rtf_remote:.2f}x real time; "
                    f"same inputs: {same}"
                )


def run_property_bench(quick: bool = False) -> Iterator[str]:
    """The closed loop's safety and liveness over random set-ups (not timed)."""
    from formation_sim.random_setups import ARRIVAL, check_setup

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
    overlapping = [o for o in outcomes if o.min_separation <= 0.0]
    with_room = [o for o in outcomes if o.room]
    yield (
        f"  robots overlapping each other: {len(overlapping)}/{len(outcomes)} set-ups (least distance between "
        f"two discs {min(o.min_separation for o in outcomes):.3f} m); robots off their places at the end "
        f"(> {ARRIVAL:g} m, with room): {sum(o.missed for o in with_room)} of {sum(o.n_robots for o in with_room)}"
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
