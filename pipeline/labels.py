"""The `labels` stage: reference time allocation of a corridor (the paper's "Dataset generation").

label_corridor runs the spatial-temporal optimizer (pipeline.trajopt, MINCO + L-BFGS) against a
slightly tightened corridor and limits, verifies the result independently (pipeline.verify), retries
with stiffer penalties a bounded number of times, and finally solves the paper's fixed-time QP
(Problem 2, pipeline.qp) at the found durations for the `qp_feasible` / `qp_effort` fields.
Deterministic: no rng.
"""

from __future__ import annotations

import numpy as np

from allocgen.pipeline.config import LabelConfig
from allocgen.pipeline.minco import control_energy, solve_coeffs, to_record_layout
from allocgen.pipeline.polytope import chebyshev_center, soft_center
from allocgen.pipeline.qp import QPProblem, fixed_time_qp
from allocgen.pipeline.records import Label
from allocgen.pipeline.trajopt import Problem, Status, lbfgs_params, make_problem, optimize
from allocgen.pipeline.verify import verify_trajectory

# corridor tightening while optimizing [m]: keeps the penalty samples inside, so the trajectory between them
# stays within the verification's 1 mm; faces bind in most corridors, and 1 cm cost up to 2.4 % of the objective
# (2 mm: every label of tests/bench/bench_labels.py within 0.5 % of the untightened optimum, all verified)
MARGIN_POS = 0.002
MARGIN_DYN = 0.02  # relative tightening of v, a, j limits while optimizing
WEIGHTS = np.array([1e4, 1e3, 1e3, 1e3])  # smoothed-L1 penalty weights [pos, v, a, j]
RETRY_FACTOR = 10.0  # penalty weights multiply by this on each verification retry
MAX_RETRIES = 2
INIT_SPEED = 0.5  # initial durations: segment length / (INIT_SPEED * v_max)
VERIFY_TOL = 1e-3


def penalty_samples(cfg: LabelConfig) -> int:
    """Samples per piece of the optimizer's penalty: a trapezoid rule of N_res intervals (GCOPTER's integralRes),
    so N_res + 1 points, where the fixed-time QP constrains N_res points (`n_res` is always the QP's, the paper's)."""
    return cfg.n_res + 1


def problem(cfg: LabelConfig, hpolys: list[np.ndarray], start: np.ndarray, goal: np.ndarray, weights: np.ndarray,
            margin_pos: float = MARGIN_POS, margin_dyn: float = MARGIN_DYN) -> Problem:
    """The optimizer's problem for a corridor under `cfg`, its corridor and limits tightened by the margins."""
    return make_problem(hpolys, start, goal, kappa=cfg.kappa, v_max=cfg.v_max, a_max=cfg.a_max, j_max=cfg.j_max,
                        w_t=cfg.w_t, n_samples=penalty_samples(cfg), margin_pos=margin_pos, margin_dyn=margin_dyn,
                        weights=weights)


def _check_inputs(cfg: LabelConfig, hpolys: list[np.ndarray], start: np.ndarray, goal: np.ndarray) -> str | None:
    kappa = cfg.kappa
    if len(hpolys) == 0:
        return "empty_corridor"
    if start.shape != (3, kappa) or goal.shape != (3, kappa):
        return "bad_state_shape"
    if not (np.all(np.isfinite(start)) and np.all(np.isfinite(goal))):
        return "bad_state"
    for h in hpolys:
        if h.ndim != 2 or h.shape[1] != 4 or h.shape[0] < 4 or not np.all(np.isfinite(h)):
            return "bad_polytope"
    if np.any(hpolys[0][:, :3] @ start[:, 0] - hpolys[0][:, 3] > 0.0):
        return "start_outside_corridor"
    if np.any(hpolys[-1][:, :3] @ goal[:, 0] - hpolys[-1][:, 3] > 0.0):
        return "goal_outside_corridor"
    lims = [cfg.v_max, cfg.a_max, cfg.j_max]
    for j in range(1, kappa):
        if j <= 3 and (np.any(np.abs(start[:, j]) > lims[j - 1]) or np.any(np.abs(goal[:, j]) > lims[j - 1])):
            return "boundary_exceeds_limits"
    return None


def initial_guess(cfg: LabelConfig, hpolys: list[np.ndarray], start: np.ndarray, goal: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray] | str:
    """Waypoints deep inside the overlaps (soft-min centres, the Chebyshev-centre LP when that point is shallow),
    durations from segment length / (INIT_SPEED v_max)."""
    M = len(hpolys)
    q0 = np.zeros((M - 1, 3))
    for i in range(M - 1):
        H = np.ascontiguousarray(np.concatenate([hpolys[i], hpolys[i + 1]]))
        x0 = start[:, 0] + (i + 1) / M * (goal[:, 0] - start[:, 0])
        q0[i], slack = soft_center(H, x0)
        if slack <= 2.0 * MARGIN_POS:
            centre, radius = chebyshev_center(H)  # the LP decides when the soft centre is shallow
            if not radius > MARGIN_POS:
                return "corridor_no_overlap"
            q0[i] = centre
    pts = np.concatenate([start[None, :, 0], q0, goal[None, :, 0]])
    dist = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    T0 = np.maximum(dist / (INIT_SPEED * cfg.v_max), 0.3)
    return q0, T0


def label_corridor(cfg: LabelConfig, hpolys: list[np.ndarray], start: np.ndarray, goal: np.ndarray) -> Label | str:
    """Reference time allocation of a corridor: a verified Label, or a reject reason code."""
    hpolys = [np.asarray(h, dtype=np.float64) for h in hpolys]
    start = np.asarray(start, dtype=np.float64)
    goal = np.asarray(goal, dtype=np.float64)
    bad = _check_inputs(cfg, hpolys, start, goal)
    if bad is not None:
        return bad
    kappa = cfg.kappa
    guess = initial_guess(cfg, hpolys, start, goal)
    if isinstance(guess, str):
        return guess
    q, T = guess
    weights = WEIGHTS.copy()
    iterations = 0
    reason = "optimizer_no_converge"
    for _attempt in range(MAX_RETRIES + 1):
        pb = problem(cfg, hpolys, start, goal, weights)
        res = optimize(pb, q, T, lbfgs_params(cfg.max_iterations, cfg.tolerance))
        iterations += res.iterations
        if res.status is Status.NAN or not np.all(np.isfinite(res.x)):
            return "optimizer_nan"
        if res.status is Status.MAX_ITERATIONS:
            return "optimizer_no_converge"
        q, T = res.q, res.T
        _, c = solve_coeffs(pb.start, pb.goal, np.ascontiguousarray(q), np.ascontiguousarray(T), kappa)
        coeffs = to_record_layout(c, kappa)
        reason = verify_trajectory(hpolys, start, goal, T, coeffs, kappa, cfg.v_max, cfg.a_max, cfg.j_max,
                                   tol=VERIFY_TOL)
        if reason is None:
            break
        weights = weights * RETRY_FACTOR
    if reason is not None:
        return reason
    effort = control_energy(coeffs, T, kappa)
    total = float(np.sum(T))
    qp = fixed_time_qp(QPProblem.of(hpolys, start, goal, T, kappa, cfg.v_max, cfg.a_max, cfg.j_max, cfg.n_res),
                       warm=coeffs)
    return Label(
        ref_times=T.copy(),
        coeffs=coeffs,
        total_time=total,
        control_effort=float(effort),
        objective=float(effort + cfg.w_t * total),
        qp_feasible=bool(qp.feasible),
        qp_effort=float(qp.effort) if qp.feasible else float("nan"),
        iterations=iterations,
    )
