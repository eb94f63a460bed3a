"""Problem 3 solved: the global stage's routes or the MILP's faces, then the QP iterations
under a trust region (sequential convex programming), and the dense check of the result."""

from __future__ import annotations

import time

import numpy as np

from sim.planner.constraints import PENALTY, Linearisation, face_slacks, merit, plan_clearance
from sim.planner.milp import MILP_BLOCK, solve_milp
from sim.planner.model import OPTIMAL, PLAN_SUBSTEPS, Plan, PlanRequest, place_torques, rollout
from sim.planner.qp import solve_qp
from sim.routes import Footprint, Route, find_routes
from sim.tracking import tracking_torques

ROUTE_TIE = 1.05
"""Route classes within this ratio of the shortest's length are all refined (length does not
tell them apart), and the plan of least effort is taken; longer ones only when the shorter
ones fail, ..."""
ROUTE_DETOUR = 1.5
"""... and never those longer than this ratio, or than this ratio times the original
reference's own path over the plan (their effort is far higher)."""
MILP_TRUST = np.array([3.0, 3.0, 0.6, 1.0, 0.6])
"""Least trust region |X - Xb| of the MILP iteration: x, y (m), phi (rad), v (m/s),
omega (rad/s). The position part grows to what the obstacles in the way need
(`milp_trust`), so no constant cuts off a detour."""
QP_TRUST = np.array([1.5, 1.5, 0.3, 0.5, 0.3])
"""Initial trust region of the QP iterations (it grows up to MILP_TRUST and shrinks)."""
CONVERGED = 5e-3
"""Stop when the rollout moves less than this (m, rad, m/s, rad/s) in an iteration ..."""
TOLERANCE = 1e-2
"""... or when its summed end miss and face violations (m, rad) fall below this."""
LATERAL_TOLERANCE = 0.05
"""m a plan's rollout may pass its lateral limit by between the samples the QPs hold it at
(the limit is hard at the samples, on the linearised model)."""


def first_guess(req: PlanRequest, route: Route | None = None) -> np.ndarray:
    """Inputs that bring the nominal model onto the original reference, obstacles ignored:
    the reference's feedforward plus the tracking law of `sim.tracking` (aimed at the next
    sample's reference), within the limits. From a start on the reference this is the reference
    itself; from rest or from the middle of a detour it gives the linearisation speed and
    heading to work with (at v = 0 the linearised model cannot move sideways).

    With a route of the global stage (`sim.routes`), the law tracks the route instead, at
    a constant speed along it, arriving on the original reference's state at t0 + M T."""
    times = req.t0 + req.period * np.arange(req.steps + 1)
    ref, rates = req.base.state(times), req.base.rates(times)
    if route is not None:
        ref, rates = route_targets(route, ref[-1], req.steps, req.period), np.zeros_like(rates)
    x = req.start.copy()
    inputs = np.zeros((req.steps, 2))
    for k in range(req.steps):
        inputs[k] = tracking_torques(x, ref[k + 1], rates[k], req.beta, req.period, req.u_max)
        if req.along_reference:  # keep the reference's own turn: the heading is held
            inputs[k, 1] = np.clip(rates[k, 1] / req.beta[1], -req.u_max[1], req.u_max[1])
        x = rollout(x, inputs[k : k + 1], req.beta, req.period)[0][-1]
    return inputs


def route_targets(route: Route, end: np.ndarray, steps: int, period: float) -> np.ndarray:
    """States (M + 1, 5) that run along a route at a constant speed: its length over M T,
    heading along each segment, and the end state itself at the last sample."""
    seg = np.diff(route.points, axis=0)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
    s = np.linspace(0.0, cum[-1], steps + 1)
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    frac = (s - cum[k]) / np.maximum(cum[k + 1] - cum[k], 1e-12)
    out = np.zeros((steps + 1, 5))
    out[:, :2] = route.points[k] + frac[:, None] * seg[k]
    out[:, 2] = np.arctan2(seg[k, 1], seg[k, 0])
    out[:, 3] = cum[-1] / (steps * period)
    out[-1] = end
    return out


def trust_for_detour(req: PlanRequest, xb: np.ndarray) -> np.ndarray:
    """The MILP's trust region: MILP_TRUST, widened to reach round every obstacle that the
    rollout's places run into.

    Pushing the places that are inside an inflated obstacle out through one of its faces
    takes a move of max (r_p(t) + rho - a_p . q) along a_p. The region holds that move for
    every face of every such obstacle (so the MILP may choose any way round, not only the
    nearest), plus a metre for the path to curve; the heading and turn-rate parts grow
    with it (a quarter of a radian per metre, at most 1.5), since a path that moves d
    sideways within a few metres must turn."""
    need = 0.0
    for slack in face_slacks(req, xb):
        inside = np.all(slack < 0.0, axis=-1)  # (M+1, Na)
        if inside.any():
            need = max(need, float(np.max(-slack[inside])))
    trust = MILP_TRUST.copy()
    trust[:2] = np.maximum(trust[:2], need + 1.0)
    trust[[2, 4]] = np.maximum(trust[[2, 4]], min(1.5, 0.25 * need))
    return trust


def _refine(
    req: PlanRequest,
    end: np.ndarray,
    ub: np.ndarray,
    faces: dict,
    cap: np.ndarray,
    deadline: float | None,
    limit: int,
    reselect: bool = False,
) -> tuple[str, np.ndarray, int]:
    """The QP iterations from inputs ub with these faces (a group missing from `faces`
    takes the face that holds best on the rollout; with `reselect`, every group does, at
    every iteration, so the rollout may slide from face to face round a corner). Each step is accepted only if the true
    merit (on the nonlinear rollout) falls by at least a tenth of what the linear model
    predicted; the trust region grows (up to `cap`) after good steps and shrinks after bad
    ones (a standard SCP safeguard). Returns the status, the inputs and the iterations."""
    m = req.steps
    xb, _ = rollout(req.start, ub, req.beta, req.period)
    trust = np.minimum(QP_TRUST, cap)
    current = merit(req, end, xb, ub)
    iterations, status = 0, OPTIMAL
    while iterations < limit:
        if deadline is not None and time.perf_counter() > deadline:
            return "time_limit", ub, iterations
        iterations += 1
        lin = Linearisation(req, end, xb, ub, trust)
        if reselect:
            faces = {}
        qp_status, z, predicted = solve_qp(lin, faces)
        if qp_status != OPTIMAL or z is None:
            return qp_status, ub, iterations
        new_u = np.clip(z[lin.nx :].reshape(m, 2), -req.u_max, req.u_max)
        new_x, _ = rollout(req.start, new_u, req.beta, req.period)
        new = merit(req, end, new_x, new_u)
        gain, actual = current - predicted, current - new
        if gain <= 1e-7 * max(1.0, current):
            break  # the linear model sees no better point: converged
        if actual >= 0.1 * gain:
            change = np.max(np.abs(new_x - xb))
            xb, ub, current = new_x, new_u, new
            if actual >= 0.7 * gain:
                trust = np.minimum(trust * 1.5, cap)
            # Done when the rollout stops moving, or when it is feasible to within
            # TOLERANCE (m, rad: far inside the margin). The effort is by then the QP's
            # optimum to within the linearisation error.
            infeasibility = (current - float(np.sum(ub**2))) / PENALTY
            if change < CONVERGED or infeasibility < TOLERANCE:
                break
        else:
            trust = trust * 0.5
            if trust[0] < 1e-3:
                break
    return status, ub, iterations


def lateral_excess(req: PlanRequest, times: np.ndarray, states: np.ndarray) -> float:
    """How far (m) a rollout strays beyond `req.lateral_limit` across the reference's
    heading at the same times (0 within it, or with no limit)."""
    if req.lateral_limit <= 0.0:
        return 0.0
    ref = req.base.state(times)
    across = -np.sin(ref[:, 2]) * (states[:, 0] - ref[:, 0]) + np.cos(ref[:, 2]) * (states[:, 1] - ref[:, 1])
    return float(max(np.max(np.abs(across)) - req.lateral_limit, 0.0))


def _checked(req: PlanRequest, end: np.ndarray, status: str, ub: np.ndarray) -> tuple[str, tuple]:
    """The rollout of ub checked densely: the final status, and the rollout's pieces."""
    states, dense = rollout(req.start, ub, req.beta, req.period)
    dense_t = req.t0 + req.period * np.arange(len(dense)) / PLAN_SUBSTEPS
    clear = plan_clearance(req, dense_t, dense)
    end_err = float(np.max(np.abs(states[-1] - end)))
    if status == OPTIMAL:
        if end_err > 0.05:
            status = "does_not_rejoin"
        elif clear < 0.5 * req.margin:
            status = "unsafe"
        elif np.max(np.abs(place_torques(req, states[:-1], ub)) / req.u_max) > 1.0 + 1e-3:
            status = "beyond_a_place_torque_limit"
        elif lateral_excess(req, dense_t, dense) > LATERAL_TOLERANCE:
            status = "beyond_the_lateral_limit"
    return status, (states, dense_t, dense, clear, end_err)


def replan(
    req: PlanRequest,
    max_iterations: int = 15,
    milp_solver: str = "HIGHS",
    global_stage: bool = True,
    milp_block: int = MILP_BLOCK,
) -> Plan:
    """Solve Problem 3 and check the result densely.

    First the global stage (`sim.routes`, unless the plan must hold the reference's
    heading): for each route class, shortest first, the QP iterations from a rollout that
    tracks the route, its faces chosen on that rollout. When none of them plans, the
    sequential scheme of the module's docstring: the MILP picks the faces, the QPs refine.
    `global_stage=False, milp_block=1` is the MILP alone with a binary set per interval:
    the bench's reference for the plans' effort.
    """
    start_time = time.perf_counter()
    deadline = None if req.time_limit is None else start_time + req.time_limit
    m = req.steps
    end = req.base.state(np.array([req.t0 + req.period * m]))[0]
    iterations, n_binaries, milp_nodes, milp_time, found = 0, 0, 0, 0.0, None
    status, ub = "no_route", first_guess(req)
    if global_stage and req.routes and req.obstacles and not req.along_reference:
        found = find_routes(
            req.start[:2],
            end[:2],
            req.t0,
            req.t0 + req.period * m,
            req.obstacles,
            Footprint(req.places, req.radii, req.margin, req.rotate),
        )
        best = np.inf
        path = req.base.state(req.t0 + req.period * np.linspace(0.0, m, 50))[:, :2]
        travel = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))
        for route in found.routes:
            ratio = route.length / found.routes[0].length
            if ratio > ROUTE_TIE and (ratio > ROUTE_DETOUR or best < np.inf):
                continue  # clearly longer: tried only while nothing has planned, and never far longer
            if route.length > ROUTE_DETOUR * travel + 2.0:
                continue  # the team would have to run at over 1.5 times the reference's speed
            got, u, used = _refine(req, end, first_guess(req, route), {}, MILP_TRUST, deadline, max_iterations, True)
            iterations += used
            got, _ = _checked(req, end, got, u)
            if got == OPTIMAL and np.sum(u**2) < best:
                status, ub, best = got, u, float(np.sum(u**2))
    if status != OPTIMAL:
        ub = first_guess(req)
        xb, _ = rollout(req.start, ub, req.beta, req.period)
        t_milp = time.perf_counter()
        # The MILP at the usual trust region first (fewer binaries, fast); only when no way is
        # found within it, again with the region widened to reach round what is in the way.
        for milp_trust in dict.fromkeys([tuple(MILP_TRUST), tuple(trust_for_detour(req, xb))]):
            milp_trust = np.array(milp_trust)
            lin = Linearisation(req, end, xb, ub, milp_trust)
            if lin.blocked:
                status, z, faces = "blocked", None, {}
            else:
                status, z, faces = solve_milp(lin, req.max_nodes, req.time_limit, milp_solver, milp_block)
            iterations += 1
            if status == OPTIMAL:
                break
        milp_time = time.perf_counter() - t_milp
        n_binaries, milp_nodes = lin.n_binaries, lin.milp_nodes
        if status == OPTIMAL and z is not None:
            ub = np.clip(z[lin.nx :].reshape(m, 2), -req.u_max, req.u_max)
            status, ub, used = _refine(req, end, ub, faces, milp_trust, deadline, max_iterations - 1)
            iterations += used
    status, (states, dense_t, dense, clear, end_err) = _checked(req, end, status, ub)
    if status != OPTIMAL and found is not None and (found.closed_gap or not found.routes):
        status = found.reason(m, req.period)  # says why, better than the last solver's status
    return Plan(
        status=status,
        t0=req.t0,
        period=req.period,
        inputs=ub,
        states=states,
        dense_t=dense_t,
        dense_states=dense,
        min_clearance=clear,
        end_error=end_err,
        iterations=iterations,
        n_binaries=n_binaries,
        milp_nodes=milp_nodes,
        solve_time=time.perf_counter() - start_time,
        milp_time=milp_time,
        beta=req.beta,
    )
