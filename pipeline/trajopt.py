"""Spatial-temporal trajectory optimization over a corridor (GCOPTER-style, Wang et al. 2022).

Decision variables x = [q (M-1 waypoints, flattened), tau (M)], durations T = T(tau) through GCOPTER's
smooth positive map. For each x the MINCO polynomial (pipeline.minco) is the minimum-control
trajectory; the objective is

    J(x) = integral ||sigma^(kappa)||^2 dt + w_t * sum(T) + P(x),

where P is a smoothed exact (L1) penalty on constraint violations at n_res+1 samples per piece, averaged with
trapezoid weights (1 / n_res, not scaled by T_i so a vanishing piece keeps its penalty): corridor faces of polytope i (waypoints are samples of both
adjacent pieces, so they are kept in the overlap), and per-axis v^2 <= v_lim^2, a^2 <= a_lim^2,
j^2 <= j_lim^2 (relative violations x^2/lim^2 - 1). Gradients are analytic (MINCO adjoint). L-BFGS with a weak-Wolfe line search
(Lewis-Overton) is written in numba so one solve stays in compiled code; its budget counts
iterations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from pipeline.minco import _NJIT, band_solve, build_system, band_lu, energy_and_partials, falling, propagate

STATUS = {0: "converged", 1: "max_iterations", 2: "line_search", 3: "nan"}


@nb.njit(**_NJIT)
def tau_to_T(tau: float) -> float:
    """GCOPTER's smooth bijection R -> (0, inf)."""
    if tau > 0.0:
        return (0.5 * tau + 1.0) * tau + 1.0
    den = (0.5 * tau - 1.0) * tau + 1.0
    return 1.0 / den


@nb.njit(**_NJIT)
def dT_dtau(tau: float) -> float:
    if tau > 0.0:
        return tau + 1.0
    den = (0.5 * tau - 1.0) * tau + 1.0
    return (1.0 - tau) / (den * den)


@nb.njit(**_NJIT)
def T_to_tau(T: float) -> float:
    if T > 1.0:
        return np.sqrt(2.0 * T - 1.0) - 1.0
    return 1.0 - np.sqrt(2.0 / T - 1.0)


@nb.njit(**_NJIT)
def smoothed_l1(x: float, mu: float):
    """GCOPTER's smoothed exact penalty for x > 0: cubic-quartic blend below mu, x - mu/2 above. (value, slope)."""
    if x < mu:
        xm = x / mu
        return (mu - 0.5 * x) * xm * xm * xm, xm * xm * (3.0 - 2.0 * xm)
    return x - 0.5 * mu, 1.0


@nb.njit(**_NJIT)
def penalty(
    c: np.ndarray, T: np.ndarray, kappa: int, H: np.ndarray, hoff: np.ndarray, lims: np.ndarray,
    weights: np.ndarray, mu: np.ndarray, n_res: int, gc: np.ndarray, gT: np.ndarray,
) -> float:
    """Cubic penalty on sampled violations; adds its partials w.r.t. c and T (explicit) into gc, gT.

    H rows [n, b'] with b' already tightened; lims = [v_lim, a_lim, j_lim]; weights = [w_pos, w_v, w_a, w_j].
    """
    D = 2 * kappa
    M = T.shape[0]
    P = 0.0
    beta = np.zeros((5, D))
    val = np.zeros((5, 3))
    grad = np.zeros((4, 3))
    for i in range(M):
        base = D * i
        Ti = T[i]
        step = Ti / n_res
        for k in range(n_res + 1):
            t = k * step
            # beta[d, p] = d^d/dt^d t^p
            for d in range(5):
                for p in range(D):
                    if p >= d:
                        beta[d, p] = falling(p, d) * t ** (p - d)
                    else:
                        beta[d, p] = 0.0
            for d in range(5):
                for a in range(3):
                    v = 0.0
                    for p in range(d, D):
                        v += beta[d, p] * c[base + p, a]
                    val[d, a] = v
            # sample weights do not scale with T_i: a collapsing piece must not shed its penalty
            omg = 1.0 / n_res
            if k == 0 or k == n_res:
                omg = 0.5 / n_res
            pen = 0.0
            for d in range(4):
                for a in range(3):
                    grad[d, a] = 0.0
            # corridor faces of polytope i (violation in metres)
            for f in range(hoff[i], hoff[i + 1]):
                viol = H[f, 0] * val[0, 0] + H[f, 1] * val[0, 1] + H[f, 2] * val[0, 2] - H[f, 3]
                if viol > 0.0:
                    wv = weights[0] * omg
                    pv, dv = smoothed_l1(viol, mu[0])
                    pen += wv * pv
                    for a in range(3):
                        grad[0, a] += wv * dv * H[f, a]
            # per-axis derivative boxes (violation relative: x^2 / lim^2 - 1)
            for d in range(1, 4):
                inv2 = 1.0 / (lims[d - 1] * lims[d - 1])
                wv = weights[d] * omg
                for a in range(3):
                    viol = val[d, a] * val[d, a] * inv2 - 1.0
                    if viol > 0.0:
                        pv, dv = smoothed_l1(viol, mu[1])
                        pen += wv * pv
                        grad[d, a] += wv * dv * 2.0 * val[d, a] * inv2
            if pen == 0.0:
                continue
            P += pen
            gt = 0.0
            frac = k / n_res
            for d in range(4):
                for a in range(3):
                    g = grad[d, a]
                    if g != 0.0:
                        gt += frac * g * val[d + 1, a]
                        for p in range(d, D):
                            gc[base + p, a] += g * beta[d, p]
            gT[i] += gt
    return P


@nb.njit(**_NJIT)
def objective(
    x: np.ndarray, start: np.ndarray, goal: np.ndarray, H: np.ndarray, hoff: np.ndarray, lims: np.ndarray,
    weights: np.ndarray, mu: np.ndarray, w_t: float, n_res: int, kappa: int, g: np.ndarray, parts: np.ndarray,
) -> float:
    """J(x) with its gradient written into g; parts = [energy, w_t*sum T, penalty]."""
    M = hoff.shape[0] - 1
    nq = 3 * (M - 1)
    q = x[:nq].copy().reshape((M - 1, 3))
    tau = x[nq:]
    T = np.empty(M)
    for i in range(M):
        T[i] = tau_to_T(tau[i])
    A, c = build_system(start, goal, q, T, kappa)
    band_lu(A, 2 * kappa)
    band_solve(A, 2 * kappa, c)
    gc = np.zeros_like(c)
    gT = np.zeros(M)
    gq = np.zeros((M - 1, 3))
    E = energy_and_partials(c, T, kappa, gc, gT)
    P = penalty(c, T, kappa, H, hoff, lims, weights, mu, n_res, gc, gT)
    Tsum = 0.0
    for i in range(M):
        Tsum += T[i]
        gT[i] += w_t
    propagate(A, c, T, kappa, gc, gq, gT)
    for i in range(M - 1):
        for a in range(3):
            g[3 * i + a] = gq[i, a]
    for i in range(M):
        g[nq + i] = gT[i] * dT_dtau(tau[i])
    parts[0] = E
    parts[1] = w_t * Tsum
    parts[2] = P
    return E + w_t * Tsum + P


@nb.njit(**_NJIT)
def lbfgs(
    x: np.ndarray, start: np.ndarray, goal: np.ndarray, H: np.ndarray, hoff: np.ndarray, lims: np.ndarray,
    weights: np.ndarray, mu: np.ndarray, w_t: float, n_res: int, kappa: int, max_iter: int, tol: float, mem: int,
):
    """Minimize `objective` from x (modified in place). Returns (f, status, iterations, evaluations).

    Stops when ||g||_inf <= tol * max(1, |f|) or the relative decrease over the last 3 iterations is
    below tol. Status: 0 converged, 1 iteration budget spent, 2 line search failed, 3 non-finite.
    """
    n = x.shape[0]
    g = np.zeros(n)
    parts = np.zeros(3)
    f = objective(x, start, goal, H, hoff, lims, weights, mu, w_t, n_res, kappa, g, parts)
    if not np.isfinite(f):
        return f, 3, 0, 1
    S = np.zeros((mem, n))
    Y = np.zeros((mem, n))
    rho = np.zeros(mem)
    alpha = np.zeros(mem)
    d = -g.copy()
    x0 = np.empty(n)
    g0 = np.empty(n)
    past = 3
    fhist = np.zeros(past)
    n_eval = 1
    k = 0
    stored = 0
    head = 0
    status = 1
    gn = np.max(np.abs(g))
    stp = 1.0 / max(np.sqrt(np.dot(g, g)), 1e-12)
    while k < max_iter:
        if gn <= tol * max(1.0, abs(f)):
            status = 0
            break
        f0 = f
        x0[:] = x
        g0[:] = g
        dg0 = np.dot(g, d)
        if dg0 >= 0.0:  # not a descent direction: restart with steepest descent
            d[:] = -g
            dg0 = np.dot(g, d)
            stored = 0
            stp = 1.0 / max(np.sqrt(np.dot(g, g)), 1e-12)
        lo = 0.0
        hi = np.inf
        ok = False
        for _ls in range(60):
            for j in range(n):
                x[j] = x0[j] + stp * d[j]
            f = objective(x, start, goal, H, hoff, lims, weights, mu, w_t, n_res, kappa, g, parts)
            n_eval += 1
            if not np.isfinite(f) or f > f0 + 1e-4 * stp * dg0:
                hi = stp
            elif np.dot(g, d) < 0.9 * dg0:
                lo = stp
            else:
                ok = True
                break
            if hi < np.inf:
                stp = 0.5 * (lo + hi)
            else:
                stp *= 2.0
            if hi - lo < 1e-16 * max(1.0, hi):
                break
        if not ok:
            if f < f0 and np.isfinite(f):
                pass  # accept a decrease even without curvature
            else:
                x[:] = x0
                g[:] = g0
                f = f0
                status = 2
                break
        k += 1
        gn = np.max(np.abs(g))
        # relative decrease test over the last `past` iterations
        if k > past:
            fp = fhist[k % past]
            if (fp - f) <= tol * max(1.0, abs(f)):
                status = 0
                fhist[k % past] = f
                break
        fhist[k % past] = f
        # L-BFGS update
        sy = 0.0
        yy = 0.0
        for j in range(n):
            S[head, j] = x[j] - x0[j]
            Y[head, j] = g[j] - g0[j]
            sy += S[head, j] * Y[head, j]
            yy += Y[head, j] * Y[head, j]
        if sy > 1e-16 * yy:
            rho[head] = 1.0 / sy
            head = (head + 1) % mem
            stored = min(stored + 1, mem)
        # two-loop recursion
        d[:] = -g
        idx = head
        for _m in range(stored):
            idx = (idx - 1) % mem
            alpha[idx] = rho[idx] * np.dot(S[idx], d)
            d -= alpha[idx] * Y[idx]
        if stored > 0:
            last = (head - 1) % mem
            d *= 1.0 / (rho[last] * np.dot(Y[last], Y[last]))
        for _m in range(stored):
            bta = rho[idx] * np.dot(Y[idx], d)
            d += (alpha[idx] - bta) * S[idx]
            idx = (idx + 1) % mem
        stp = 1.0
    if not np.isfinite(f):
        status = 3
    return f, status, k, n_eval


@dataclass
class Problem:
    """A corridor problem in the arrays the kernels take."""

    start: np.ndarray  # (3, kappa)
    goal: np.ndarray  # (3, kappa)
    H: np.ndarray  # (sum F_i, 4) all faces, b tightened by the position margin
    hoff: np.ndarray  # (M+1,) int64 face offsets per polytope
    lims: np.ndarray  # (3,) tightened [v, a, j] limits
    weights: np.ndarray  # (4,) penalty weights [pos, v, a, j]
    mu: np.ndarray  # (2,) smoothing widths of the L1 penalty [position m, relative dynamics]
    w_t: float
    n_res: int
    kappa: int

    @property
    def M(self) -> int:
        return len(self.hoff) - 1


def make_problem(
    hpolys: list[np.ndarray], start: np.ndarray, goal: np.ndarray, kappa: int, v_max: float, a_max: float,
    j_max: float, w_t: float, n_res: int, margin_pos: float, margin_dyn: float, weights: np.ndarray,
    mu: tuple[float, float] = (0.005, 0.01),
) -> Problem:
    """Stack faces, tighten corridor by margin_pos [m] and limits by the fraction margin_dyn."""
    H = np.ascontiguousarray(np.concatenate([np.asarray(h, dtype=np.float64) for h in hpolys], axis=0))
    H[:, 3] -= margin_pos
    hoff = np.zeros(len(hpolys) + 1, dtype=np.int64)
    hoff[1:] = np.cumsum([len(h) for h in hpolys])
    lims = np.array([v_max, a_max, j_max], dtype=np.float64) * (1.0 - margin_dyn)
    return Problem(np.ascontiguousarray(start, dtype=np.float64), np.ascontiguousarray(goal, dtype=np.float64),
                   H, hoff, lims, np.ascontiguousarray(weights, dtype=np.float64),
                   np.array(mu, dtype=np.float64), float(w_t), int(n_res),
                   int(kappa))


def pack(q: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Decision vector from waypoints (M-1, 3) and durations (M,)."""
    return np.concatenate([np.asarray(q, dtype=np.float64).reshape(-1), [T_to_tau(float(t)) for t in T]])


def unpack(x: np.ndarray, M: int) -> tuple[np.ndarray, np.ndarray]:
    nq = 3 * (M - 1)
    return x[:nq].reshape(M - 1, 3).copy(), np.array([tau_to_T(float(t)) for t in x[nq:]])


def evaluate(pb: Problem, x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(J, dJ/dx, [energy, w_t*sum T, penalty]) at x."""
    g = np.zeros_like(x)
    parts = np.zeros(3)
    f = objective(np.ascontiguousarray(x, dtype=np.float64), pb.start, pb.goal, pb.H, pb.hoff, pb.lims,
                  pb.weights, pb.mu, pb.w_t, pb.n_res, pb.kappa, g, parts)
    return float(f), g, parts


@dataclass
class OptResult:
    q: np.ndarray  # (M-1, 3)
    T: np.ndarray  # (M,)
    x: np.ndarray
    f: float
    status: int
    iterations: int
    evaluations: int


def optimize(pb: Problem, q0: np.ndarray, T0: np.ndarray, max_iter: int, tol: float, mem: int = 16) -> OptResult:
    """L-BFGS from (q0, T0)."""
    x = pack(q0, T0)
    f, status, it, ne = lbfgs(x, pb.start, pb.goal, pb.H, pb.hoff, pb.lims, pb.weights, pb.mu, pb.w_t, pb.n_res,
                              pb.kappa, int(max_iter), float(tol), int(mem))
    q, T = unpack(x, pb.M)
    return OptResult(q, T, x, float(f), int(status), int(it), int(ne))
