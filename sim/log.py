"""A run's records as arrays (log.npz, certificates.npz) and its summary (summary.json).

Pure functions of a `Simulation`'s records; the command line and the server write them.
Metrics, all over the whole run:
- min_clearance (m): least distance from any robot's disc to any obstacle, over the
  dense (substep) states; negative means a collision; null with no obstacles.
- collided, collisions: whether any disc overlapped an obstacle, and each episode
  (which robot, from when to when, how deep).
- max_input_ratio: max over robots, channels and steps of |u_j| / u_j,max (<= 1).
- u2_variation, u2_sign_flips: per robot, sum_k |u2(k+1) - u2(k)| and how often u2 changes sign.
- formation_error (m): at the end, max over edges (i, j) of
  |(p_i - p_j) - (place_i - place_j)|.
- tracking_error (m): at the end, max over robots of |p_i - place_i|.
- apart_interventions, giving_way: robot-steps where the team layer changed an input to
  keep two robots apart, and where a robot steered round another (`sim.separation`).
- controller, control_time_median_ms: which controller decided (`[controller] kind`) and
  its time for the team at one step.
- sdp_fallbacks: robot-steps that used the fallback input instead of an SDP solution;
  sdp_fallback_reasons: how many for each reason (the constraint that failed).
- replans: plans adopted; replan_failures: attempts that found none (see the events).
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from sim.avoidance import Action, ReplanEvent
from sim.planner import OPTIMAL
from sim.sdp import LMI_TOLERANCE, worst_disturbance
from sim.simulation import Simulation


def log_arrays(sim: Simulation) -> dict[str, np.ndarray]:
    """Arrays over the N steps taken so far (see the README for each field)."""
    recs = sim.records
    n_robots = sim.scenario.n_robots
    if not recs:
        empty = np.zeros((0, n_robots, 5))
        return {
            "t": np.zeros(0),
            "state": empty,
            "input": np.zeros((0, n_robots, 2)),
            "reference": empty,
            "dense_t": np.array([sim.t]),
            "dense_state": sim.state[None],
        }
    first = recs[0]
    return {
        "t": np.array([r.t for r in recs]),
        "state": np.stack([r.state for r in recs]),
        "input": np.stack([r.u for r in recs]),
        "safety_intervention": np.stack([r.safety_intervention for r in recs]),
        "apart_intervention": np.stack([r.apart_intervention for r in recs]),
        "apart_blocked_by": np.stack([r.apart_blocked_by for r in recs]),
        "giving_way": np.stack([r.giving_way for r in recs]),
        "rejoining": np.stack([r.rejoining for r in recs]),
        "reference": np.stack([r.place for r in recs]),
        "u_tilde": np.stack([r.decision.u_tilde for r in recs]),
        "dense_t": np.concatenate([[first.t], *[r.dense_t for r in recs]]),
        "dense_state": np.concatenate([first.state[None], *[r.dense_state for r in recs]]),
        "fallback": np.stack([r.decision.fallback for r in recs]),
        "sdp_status": np.array(per_solve(recs, n_robots, lambda res: res.status, ""), dtype=str),
        "sdp_reason": np.array([r.decision.reasons for r in recs], dtype=str),
        "sdp_time": np.array(per_solve(recs, n_robots, lambda res: res.solve_time, 0.0)),
        "solver_time": np.array(per_solve(recs, n_robots, lambda res: res.solver_time, 0.0)),
        "sdp_solver": np.array(per_solve(recs, n_robots, lambda res: res.solver, ""), dtype=str),
        "controller": np.array([r.controller for r in recs], dtype=str),
        "control_time": np.array([r.control_time for r in recs]),
        "certificate_margin": np.stack([r.decision.certificate_margin for r in recs]),
        "clearance": np.stack([r.clearance for r in recs]),
        "separation": np.stack([r.separation for r in recs]),
        "weights": np.array([[r.weights.q1, r.weights.q2, r.weights.q3, r.weights.r, r.weights.gamma] for r in recs]),
        "step_wall_time": np.array([r.wall_time for r in recs]),
        "original_reference": np.stack([r.original for r in recs]),
        **replan_arrays(sim),
        **obstacle_arrays(sim),
        # The formation's shape changes: when, to what, how far apart.
        "formation_t": np.array([t for t, _, _ in sim.formation_history]),
        "formation_shape": np.array([s for _, s, _ in sim.formation_history], dtype=str),
        "formation_spacing": np.array([d for _, _, d in sim.formation_history]),
        # What a replay needs beside the states, so that a log.npz stands on its own.
        "scenario_name": np.array(sim.scenario.name),
        "robot_radius": np.asarray(sim.scenario.radii, dtype=float),
        "u_max": sim.scenario.params.u_max_array,
        "formation_edges": np.array(sim.scenario.formation.edges, dtype=int).reshape(-1, 2),
    }


def replan_events(log: Mapping[str, np.ndarray]) -> list[ReplanEvent]:
    """The replanning events of a log (`replan_arrays`) back as the engine has them; an
    older log's missing columns as zeros (and its plans' clearances as NaN)."""
    times = np.asarray(log.get("replan_t", []), float)

    def column(key: str, blank: Any) -> np.ndarray:
        return np.asarray(log[key]) if key in log else np.full(len(times), blank)

    columns = (
        column("replan_reason", ""),
        column("replan_status", ""),
        column("replan_action", ""),
        column("replan_time", 0.0),
        column("replan_iterations", 0),
        column("replan_binaries", 0),
        column("replan_steps", 0),
        column("replan_clearance", np.nan),
    )
    return [
        ReplanEvent(float(t), str(r), str(s), Action(str(a)), float(dt), int(i), int(b), int(n), float(c))
        for t, r, s, a, dt, i, b, n, c in zip(times, *columns, strict=True)
    ]


def per_solve(recs: Sequence[Any], n_robots: int, field: Callable[[Any], Any], blank: Any) -> list[list[Any]]:
    """A field of every robot's SDP result at every step; `blank` for a controller that
    solves no SDP (a baseline)."""
    return [[field(res) for res in r.decision.results] if r.decision.results else [blank] * n_robots for r in recs]


def obstacle_arrays(sim: Simulation) -> dict[str, np.ndarray]:
    """The obstacles the run had, set by set (a drag, an API edit): obstacle_t (S,) when
    each set began, obstacle_sets (S,) each as JSON, a list of `Obstacle.as_dict`."""
    history = sim.obstacle_history
    return {
        "obstacle_t": np.array([t for t, _ in history]),
        "obstacle_sets": np.array([json.dumps([ob.as_dict() for ob in obs]) for _, obs in history], dtype=str),
    }


def replan_arrays(sim: Simulation) -> dict[str, np.ndarray]:
    """Replanning events (E of them) and the plans adopted (P of them, their leader paths
    at every substep concatenated, with the plan's index)."""
    ev = sim.avoidance.events
    plans = sim.avoidance.plans
    return {
        "replan_t": np.array([e.t for e in ev]),
        "replan_reason": np.array([e.reason for e in ev], dtype=str),
        "replan_status": np.array([e.status for e in ev], dtype=str),
        "replan_action": np.array([e.action for e in ev], dtype=str),
        "replan_time": np.array([e.solve_time for e in ev]),
        "replan_iterations": np.array([e.iterations for e in ev], dtype=int),
        "replan_binaries": np.array([e.n_binaries for e in ev], dtype=int),
        "replan_steps": np.array([e.steps for e in ev], dtype=int),
        "replan_clearance": np.array([e.min_clearance for e in ev]),
        "plan_t": np.concatenate([p.dense_t for p in plans]) if plans else np.zeros(0),
        "plan_state": np.concatenate([p.dense_states for p in plans]) if plans else np.zeros((0, 5)),
        "plan_index": np.concatenate([np.full(len(p.dense_t), n) for n, p in enumerate(plans)])
        if plans
        else np.zeros(0, dtype=int),
    }


def certificate_arrays(sim: Simulation) -> dict[str, np.ndarray]:
    """Everything needed to check (27a)-(27e) of every solve independently.

    Per step and robot: Z, Y, alpha1, alpha2, u (the shifted input u~ the SDP chose),
    Ae (= A(theta) e~), vertices (the A_n used, NaN-padded to the most used; n_vertices
    says how many), Hbar, status, lo and hi (the bounds on u). Per step: gamma, r, q3 and
    Q (the scalar q_i of Q_i = q_i I5). Constants: B1, B2. Also P, K and w* (29) implied.
    """
    recs = sim.records
    ctl = sim.controller
    l_max = max((d.vertices.shape[0] for r in recs for d in r.decision.inputs), default=1)

    def per(fn: Any) -> np.ndarray:
        return np.array(
            [[fn(res, data) for res, data in zip(r.decision.results, r.decision.inputs, strict=True)] for r in recs]
        )

    def padded(data: Any) -> np.ndarray:
        out = np.full((l_max, 5, 5), np.nan)
        out[: data.vertices.shape[0]] = data.vertices
        return out

    return {
        "Z": per(lambda res, d: res.z),
        "Y": per(lambda res, d: res.y),
        "alpha1": per(lambda res, d: res.alpha1),
        "alpha2": per(lambda res, d: res.alpha2),
        "u": per(lambda res, d: res.u),
        "Ae": per(lambda res, d: d.ae),
        "vertices": per(lambda res, d: padded(d)),
        "n_vertices": per(lambda res, d: d.vertices.shape[0]),
        "Hbar": per(lambda res, d: d.hbar),
        "status": per(lambda res, d: res.status),
        "lo": per(lambda res, d: d.lo),
        "hi": per(lambda res, d: d.hi),
        # What the solution implies (NaN where the solve failed): P = alpha2 Z^-1, K = Y Z^-1
        # and the worst-case disturbance w* of (29).
        "P": np.array([[res.p if res.ok else np.full((5, 5), np.nan) for res in r.decision.results] for r in recs]),
        "K": np.array([[res.k if res.ok else np.full((2, 5), np.nan) for res in r.decision.results] for r in recs]),
        "w_star": np.array(
            [
                [
                    worst_disturbance(res.p, ctl.b1, d.ae + ctl.b2 @ res.u, r.weights) if res.ok else np.full(2, np.nan)
                    for res, d in zip(r.decision.results, r.decision.inputs, strict=True)
                ]
                for r in recs
            ]
        ),
        "B1": ctl.b1,
        "B2": ctl.b2,
        "Q": np.array([sim.scenario.formation.q_scalar(r.weights.q1, r.weights.q2) for r in recs]),
        "q3": np.array([r.weights.q3 for r in recs]),
        "gamma": np.array([r.weights.gamma for r in recs]),
        "r": np.array([r.weights.r for r in recs]),
    }


def collisions(records: list) -> list[dict[str, Any]]:
    """Every time a robot's disc overlapped an obstacle or another robot's: one episode per
    robot (or pair of robots) and run of consecutive periods with a negative clearance (or
    separation), as {robot (from 1), other_robot (from 1; None for an obstacle), t_start,
    t_end (s), depth (m, the deepest overlap)}, in order of time."""
    out: list[dict[str, Any]] = []
    open_: dict[tuple[int, int], dict[str, Any]] = {}
    for rec in records:
        overlaps = {(i, -1): -float(c) for i, c in enumerate(rec.clearance) if c < 0.0}
        overlaps.update({(i, j): depth for i, j, depth in rec.robot_overlaps})
        for key, depth in overlaps.items():
            ep = open_.get(key)
            if ep is None or rec.t > ep["t_end"] + 1e-9:  # a new episode (records may have gaps)
                other = None if key[1] < 0 else key[1] + 1
                ep = open_[key] = {
                    "robot": key[0] + 1,
                    "other_robot": other,
                    "t_start": rec.t,
                    "t_end": rec.t,
                    "depth": 0.0,
                }
                out.append(ep)
            ep["t_end"] = float(rec.dense_t[-1])
            ep["depth"] = max(ep["depth"], depth)
        for key in set(open_) - set(overlaps):
            del open_[key]
    return out


def describe_collision(c: dict[str, Any]) -> str:
    """An episode of `collisions` in words: what touched what, when and how deep."""
    what = "an obstacle" if c["other_robot"] is None else f"robot {c['other_robot']}"
    when = f"from t = {c['t_start']:.2f} to {c['t_end']:.2f} s"
    return f"robot {c['robot']} overlapped {what} {when}, {c['depth']:.3f} m deep"


def formation_error(positions: np.ndarray, places: np.ndarray, edges: tuple[tuple[int, int], ...]) -> float:
    """max over edges of |(p_i - p_j) - (place_i - place_j)|; positions, places (Na, 2)."""
    err = positions - places
    return max((float(np.linalg.norm(err[i] - err[j])) for i, j in edges), default=0.0)


@dataclass(frozen=True)
class Metrics:
    """What a run came to: `summary.json`'s "metrics" (`as_dict`) and a sweep's row."""

    steps: int
    min_clearance: float | None
    """Least disc-to-obstacle distance (m); None with no obstacles."""
    min_separation: float | None
    """Least disc-to-disc distance between two robots (m); None for one robot."""
    collided: bool
    collisions: list[dict]
    """Each overlap episode: {robot, other_robot (None: an obstacle), t_start, t_end, depth}."""
    max_input_ratio: float
    u2_variation: list[float]
    """The chatter of u2 (see the README): its total variation and sign changes, per robot."""
    u2_sign_flips: list[int]
    formation_error: float
    tracking_error: float
    safety_interventions: int
    apart_interventions: int
    """Robot-periods where the team layer changed the input to keep two robots apart."""
    giving_way: int
    """Robot-periods spent steering round another robot (the right-hand rule)."""
    controller: str
    """`[controller] kind`: the paper's, or a baseline's (`sim.controllers`); those used, in
    order, comma-separated, where it was changed live."""
    control_time_median_ms: float
    """The controller's time for the whole team at one step (all its SDPs), median."""
    sdp_fallbacks: int
    sdp_fallback_reasons: dict[str, int]
    sdp_not_optimal: int
    sdp_time_median_ms: float | None
    sdp_time_p95_ms: float | None
    """Of the SDPs solved (robot-steps); None where none was (a baseline's run)."""
    solver_time_median_ms: float | None
    sdp_solvers: dict[str, int]
    """Robot-steps by the solver that produced the SDP's answer ("structured", "clarabel")."""
    certificate_worst: float | None
    """The least LMI eigenvalue or (27e) slack of any solved certificate, at unit error scale."""
    certificate_misses: int
    """Robot-steps whose certificate misses the tolerance (below -sim.sdp.LMI_TOLERANCE)."""
    wall_seconds: float
    simulated_seconds: float
    real_time_factor: float | None
    replans: int
    replan_failures: int
    replan_time_median_ms: float | None
    replan_time_p95_ms: float | None
    replan_events: list[dict]

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def metrics(sim: Simulation, wall_time: float) -> Metrics:
    """A run's metrics (at least one step)."""
    log = log_arrays(sim)
    if len(log["t"]) == 0:
        raise ValueError("no metrics before the first step")
    u_max = sim.scenario.params.u_max_array
    clear = float(np.min(log["clearance"]))
    apart = float(np.min(log["separation"]))
    last_state, last_place = sim.state, sim.places_ahead(sim.t, 0)[0][0]
    times = log["sdp_time"][log["sdp_status"] != ""] * 1e3  # a baseline's steps solve no SDP
    solver = log["solver_time"].ravel() * 1e3
    margins = log["certificate_margin"]
    return Metrics(
        steps=len(log["t"]),
        min_clearance=clear if np.isfinite(clear) else None,
        min_separation=apart if np.isfinite(apart) else None,
        collided=bool(clear < 0.0 or apart < 0.0),
        collisions=collisions(sim.records),
        max_input_ratio=float(np.max(np.abs(log["input"]) / u_max)),
        u2_variation=np.sum(np.abs(np.diff(log["input"][:, :, 1], axis=0)), axis=0).tolist(),
        u2_sign_flips=np.sum(log["input"][1:, :, 1] * log["input"][:-1, :, 1] < 0, axis=0).tolist(),
        formation_error=formation_error(last_state[:, :2], last_place[:, :2], sim.scenario.formation.edges),
        tracking_error=float(np.max(np.linalg.norm(last_state[:, :2] - last_place[:, :2], axis=1))),
        safety_interventions=int(np.sum(log["safety_intervention"])),
        apart_interventions=int(np.sum(log["apart_intervention"])),
        giving_way=int(np.sum(log["giving_way"] >= 0)),
        controller=",".join(dict.fromkeys(str(k) for k in log["controller"])),
        control_time_median_ms=float(np.median(log["control_time"]) * 1e3),
        sdp_fallbacks=int(np.sum(log["fallback"])),
        sdp_fallback_reasons=dict(Counter(str(x) for x in log["sdp_reason"].ravel() if x)),
        sdp_not_optimal=int(np.sum((log["sdp_status"] != "optimal") & (log["sdp_status"] != ""))),
        sdp_time_median_ms=float(np.median(times)) if len(times) else None,
        sdp_time_p95_ms=float(np.percentile(times, 95)) if len(times) else None,
        solver_time_median_ms=float(np.nanmedian(solver)) if np.any(np.isfinite(solver)) else None,
        sdp_solvers=dict(sorted(Counter(str(x) for x in log["sdp_solver"].ravel() if x).items())),
        certificate_worst=float(np.nanmin(margins)) if np.any(np.isfinite(margins)) else None,
        certificate_misses=int(np.sum(margins < -LMI_TOLERANCE)),
        wall_seconds=wall_time,
        simulated_seconds=sim.t,
        real_time_factor=sim.t / wall_time if wall_time > 0 else None,
        **replan_metrics(sim),
    )


def replan_counts(events: Sequence[ReplanEvent]) -> tuple[int, int]:
    """Plans adopted, and attempts that failed (the summary's and the live status's)."""
    return sum(e.action == Action.NEW_PLAN for e in events), sum(e.status != OPTIMAL for e in events)


def replan_metrics(sim: Simulation) -> dict[str, Any]:
    ev = sim.events
    times = np.array([e.solve_time for e in ev]) * 1e3
    replans, failures = replan_counts(ev)
    return {
        "replans": replans,
        "replan_failures": failures,
        "replan_time_median_ms": float(np.median(times)) if len(times) else None,
        "replan_time_p95_ms": float(np.percentile(times, 95)) if len(times) else None,
        "replan_events": [e.as_dict() for e in ev],
    }


def finite(value: Any) -> Any:
    """value with every float that is not finite as None: JSON has no Infinity or NaN (a
    summary.json holding `Infinity` is refused by strict readers, JavaScript's among them)."""
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite(v) for v in value]
    if isinstance(value, float | np.floating):
        return float(value) if np.isfinite(value) else None
    return value


def summary_json(info: dict[str, Any]) -> str:
    """summary.json's text: strict JSON, a value that is not finite written as null."""
    return json.dumps(finite(info), indent=2, allow_nan=False)


def summary(sim: Simulation, wall_time: float) -> dict[str, Any]:
    sc = sim.scenario
    return {
        "scenario": sc.name,
        "n_robots": sc.n_robots,
        "period": sc.period,
        "seed": sc.seed,
        "robot_radius": sc.radii.tolist(),
        "u_max": sc.params.u_max_array.tolist(),
        "beta_nominal": sc.params.beta_nominal.tolist(),
        "beta_true": sim.team.beta_true.tolist(),
        "formation": {
            "edges": [[i + 1, j + 1] for i, j in sc.formation.edges],
            "offsets": sc.formation.offsets.tolist(),
            "places": sc.formation.places.tolist(),
            "frame": "reference" if sc.formation.rotate_with_heading else "world",
        },
        "obstacles": [o.as_dict() for o in sim.obstacles],
        "metrics": metrics(sim, wall_time).as_dict() if sim.records else {"steps": 0},
    }


def sign_changes(u2: np.ndarray, dead_band: float = 1e-3) -> list[int]:
    """Per robot, how often u2 (K, Na) changes sign between values beyond `dead_band` N m
    (below it, past convergence, the sign is the solvers' rounding: they agree to ~1e-3)."""
    signs = np.where(np.abs(u2) > dead_band, np.sign(u2), 0.0)
    return [int(np.sum(np.diff(s[s != 0]) != 0)) for s in signs.T]
