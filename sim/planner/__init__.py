"""Trajectory regeneration by mixed-integer programming: Problem 3, docs/method.md section 3, (7)-(14).

Given the team's reference state xi_start at t0 and the original reference's state xi_end
at t0 + M T, find the leader's nominal torques u_d(0..M-1) minimising sum_k |u_d(k)|^2
subject to
- (11a) the leader's nominal model, here the exact RK4 map of (1) over one period
  (the reference must be one the nonlinear model really follows), linearised about the
  current rollout: x(k+1) = F(xb_k, ub_k) + A_k (x(k) - xb_k) + B_k (u(k) - ub_k);
- (11b), (11c) the leader's point and every robot's formation place outside every
  obstacle, each inflated by that robot's radius plus a safety margin, with big-M
  disjunctions (8)-(9): per obstacle one binary per face, sum_p pi_p <= R - 1 and
  a_p . q >= r_p(t) + rho - Mbig_p pi_p; moving obstacles through r_p(t);
- (11d) |u_jd| <= u_j,max;
- x(0) = xi_start and x(M) = xi_end: the detour rejoins the original schedule.

[reading] The paper leaves open where the cos/sin of (11a) are evaluated, and docs/method.md 3
records that a fixed heading cannot leave the line and that the plain fixed-point
iteration is ill-posed. This is sequential convex programming (the iterative MILP of the
paper's reference [15]): every iteration linearises the exact map in all states and
inputs about the rollout of the previous inputs, within a trust region, starting from a
rollout that tracks the original reference (`first_guess`). The first iteration chooses
the binaries (which face keeps each point out) as a MILP on HiGHS with the L1 effort
sum |u| (HiGHS solves MILPs, not MIQPs; SCIP's MIQP took seconds in early measurements,
and `formation-sim bench` compares the two on our MILP); later iterations keep those
faces, which makes each a convex QP with the paper's quadratic effort, solved by
Clarabel, until the rollout is feasible to TOLERANCE or stops moving. The end state and
the faces are exact penalties in the QPs, so an iteration is never infeasible just
because the trust region cannot reach yet; steps are accepted on the true merit.

[gap] A global stage comes first (`replan`, `sim.routes`): the QP iterations from rollouts
that track the shortest routes round the obstacles, each group's face chosen on the
rollout; the MILP above is the fallback when none of them plans.

[gap] No corner cutting: the same face must hold at both ends of every sampling
interval (one binary set per interval, not per sample), so the chord between samples is
outside too; the plan is then checked densely, every substep, on the rollout itself.
Binaries are only created for intervals where the trust region lets a point come near
an obstacle and only for the faces that can hold there, and MILP_BLOCK intervals share
them, which keeps their number at 40-150 and the MILP at 0.1-0.5 s.
"""

from sim.planner.constraints import face_slacks, interval_violation, plan_clearance, torque_violation
from sim.planner.model import (
    OPTIMAL,
    PLAN_SUBSTEPS,
    STOPPING,
    Plan,
    PlannedReference,
    PlanRequest,
    place_points,
    place_torques,
    rollout,
)
from sim.planner.scp import ROUTE_DETOUR, first_guess, replan, route_targets, trust_for_detour

__all__ = [
    "OPTIMAL",
    "PLAN_SUBSTEPS",
    "ROUTE_DETOUR",
    "STOPPING",
    "Plan",
    "PlanRequest",
    "PlannedReference",
    "face_slacks",
    "first_guess",
    "interval_violation",
    "place_points",
    "place_torques",
    "plan_clearance",
    "replan",
    "rollout",
    "route_targets",
    "torque_violation",
    "trust_for_detour",
]
