"""Spatial-temporal trajectory optimization over a corridor (GCOPTER-style, Wang et al. 2022).

Decision variables x = [q (M-1 waypoints, flattened), tau (M)], durations T = T(tau) through GCOPTER's
smooth positive map. For each x the MINCO polynomial (pipeline.minco) is the minimum-control
trajectory; the objective is

    J(x) = integral ||sigma^(kappa)||^2 dt + w_t * sum(T) + P(x),

where P is GCOPTER's smoothed exact (L1) penalty on constraint violations (see `penalty`): corridor faces of
polytope i at the samples of piece i (waypoints are samples of both adjacent pieces, so they are kept in the
overlap) and per-axis v^2 <= v_lim^2, a^2 <= a_lim^2, j^2 <= j_lim^2. Gradients are analytic (MINCO adjoint).
L-BFGS with a weak-Wolfe line search (Lewis-Overton) is written in numba so one solve stays in compiled code;
its settings are an `LbfgsParams` record (GCOPTER's lbfgs_parameter_t), the problem a `Problem` record.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import NamedTuple

import numba as nb
import numpy as np

from allocgen.pipeline.minco import (
    NJIT_OPTIONS,
    band_lu,
    band_solve,
    build_system,
    dpow,
    energy_and_partials,
    propagate,
)


class Status(IntEnum):
    """How an L-BFGS run ended."""

    CONVERGED = 0  # gradient or relative-decrease test passed
    MAX_ITERATIONS = 1  # iteration budget spent
    LINE_SEARCH = 2  # no step decreased the objective (the last iterate is returned)
    NAN = 3  # the objective became non-finite


# the kernel's return codes (numba freezes module-level ints as constants)
_CONVERGED, _MAX_ITERATIONS, _LINE_SEARCH, _NAN = (int(s) for s in Status)


class Problem(NamedTuple):
    """A corridor problem in the arrays the kernels take (build it with `make_problem`)."""

    start: np.ndarray  # (3, kappa) boundary state at t = 0
    goal: np.ndarray  # (3, kappa) boundary state at t = sum T
    H: np.ndarray  # (sum F_i, 4) all faces [n, b] (n.x <= b), b tightened by the position margin
    hoff: np.ndarray  # (M+1,) int64 face offsets: polytope i has rows hoff[i]:hoff[i+1]
    lims: np.ndarray  # (3,) tightened [v, a, j] per-axis limits
    weights: np.ndarray  # (4,) penalty weights [pos, v, a, j]
    mu: np.ndarray  # (2,) smoothing widths of the L1 penalty [position m, relative dynamics]
    w_t: float  # weight of the total duration
    n_samples: int  # penalty samples per piece, both ends included (>= 2): a trapezoid rule of n_samples-1 intervals
    kappa: int  # order of the control (3 jerk, 4 snap); pieces have degree 2 kappa - 1

    @property
    def M(self) -> int:
        return len(self.hoff) - 1


class LbfgsParams(NamedTuple):
    """L-BFGS settings, named after GCOPTER's lbfgs_parameter_t (lbfgs.hpp) where they mean the same."""

    max_iterations: int  # iteration budget (0 in GCOPTER means none; here it is always a budget)
    g_epsilon: float  # stop when ||g||_inf <= g_epsilon * max(1, |f|)
    delta: float  # stop when f(k - past) - f(k) <= delta * max(1, |f(k)|)
    mem_size: int = 16  # correction pairs (s, y) kept
    past: int = 3  # distance in iterations of the relative-decrease test
    max_linesearch: int = 60  # trial steps per line search
    f_dec_coeff: float = 1e-4  # sufficient decrease (Armijo): f(x + a d) <= f(x) + f_dec_coeff a g.d
    s_curv_coeff: float = 0.9  # weak curvature (Wolfe): g(x + a d).d >= s_curv_coeff g.d
    machine_prec: float = 1e-16  # the line search gives up when its bracket is narrower than machine_prec * max(1, hi)
    cautious_factor: float = 1e-16  # a pair enters the memory only when s.y > cautious_factor * y.y


MIN_GRAD_NORM = 1e-12  # floor of ||g|| in the first trial step 1 / ||g|| (a zero gradient must not divide)


def lbfgs_params(max_iterations: int, tolerance: float, mem_size: int = 16) -> LbfgsParams:
    """The settings the labels stage uses: one tolerance for the gradient and the relative-decrease tests."""
    return LbfgsParams(int(max_iterations), float(tolerance), float(tolerance), int(mem_size))


@nb.njit(**NJIT_OPTIONS)
def tau_to_T(tau: float) -> float:
    """GCOPTER's smooth bijection R -> (0, inf)."""
    if tau > 0.0:
        return (0.5 * tau + 1.0) * tau + 1.0
    den = (0.5 * tau - 1.0) * tau + 1.0
    return 1.0 / den


@nb.njit(**NJIT_OPTIONS)
def dT_dtau(tau: float) -> float:
    if tau > 0.0:
        return tau + 1.0
    den = (0.5 * tau - 1.0) * tau + 1.0
    return (1.0 - tau) / (den * den)


@nb.njit(**NJIT_OPTIONS)
def T_to_tau(T: float) -> float:
    if T > 1.0:
        return np.sqrt(2.0 * T - 1.0) - 1.0
    return 1.0 - np.sqrt(2.0 / T - 1.0)


@nb.njit(**NJIT_OPTIONS)
def smoothed_l1(x: float, mu: float):
    """GCOPTER's smoothed exact penalty for x > 0: cubic-quartic blend below mu, x - mu/2 above. (value, slope)."""
    if x < mu:
        xm = x / mu
        return (mu - 0.5 * x) * xm * xm * xm, xm * xm * (3.0 - 2.0 * xm)
    return x - 0.5 * mu, 1.0


@nb.njit(**NJIT_OPTIONS)
def penalty(c: np.ndarray, T: np.ndarray, pb: Problem, gc: np.ndarray, gT: np.ndarray) -> float:
    """Smoothed-L1 penalty of sampled violations; adds its partials w.r.t. c and T (explicit) into gc, gT.

    With l_mu GCOPTER's smoothed L1 (`smoothed_l1`: 0 for x <= 0, (mu - x/2) (x/mu)^3 below mu, x - mu/2 above,
    C^2), n = n_samples - 1 intervals, samples t_k = k T_i / n and trapezoid weights w_k = (1/2, 1, ..., 1, 1/2) / n:

        P = sum_i sum_k w_k [ w_pos sum_{f in polytope i} l_mu_pos(n_f . p_i(t_k) - b_f)
                              + sum_{d=1..3} w_d sum_a l_mu_dyn(p_ia^(d)(t_k)^2 / lim_d^2 - 1) ]

    (positions in metres, dynamics relative). Unlike GCOPTER the weights are not scaled by T_i / n, so a
    vanishing piece keeps its penalty.
    """
    kappa = pb.kappa
    H = pb.H
    hoff = pb.hoff
    lims = pb.lims
    weights = pb.weights
    mu = pb.mu
    n_int = pb.n_samples - 1
    D = 2 * kappa
    M = T.shape[0]
    P = 0.0
    beta = np.zeros((5, D))
    val = np.zeros((5, 3))
    grad = np.zeros((4, 3))
    for i in range(M):
        base = D * i
        Ti = T[i]
        step = Ti / n_int
        for k in range(n_int + 1):
            t = k * step
            # beta[d, p] = d^d/dt^d t^p
            for d in range(5):
                for p in range(D):
                    beta[d, p] = dpow(p, d, t)
            for d in range(5):
                for a in range(3):
                    v = 0.0
                    for p in range(d, D):
                        v += beta[d, p] * c[base + p, a]
                    val[d, a] = v
            # sample weights do not scale with T_i: a collapsing piece must not shed its penalty
            omg = 1.0 / n_int
            if k == 0 or k == n_int:
                omg = 0.5 / n_int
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
            frac = k / n_int
            for d in range(4):
                for a in range(3):
                    g = grad[d, a]
                    if g != 0.0:
                        gt += frac * g * val[d + 1, a]
                        for p in range(d, D):
                            gc[base + p, a] += g * beta[d, p]
            gT[i] += gt
    return P


@nb.njit(**NJIT_OPTIONS)
def objective(x: np.ndarray, pb: Problem, g: np.ndarray, parts: np.ndarray) -> float:
    """J(x) with its gradient written into g; parts = [energy, w_t*sum T, penalty]."""
    kappa = pb.kappa
    w_t = pb.w_t
    M = pb.hoff.shape[0] - 1
    nq = 3 * (M - 1)
    q = x[:nq].copy().reshape((M - 1, 3))
    tau = x[nq:]
    T = np.empty(M)
    for i in range(M):
        T[i] = tau_to_T(tau[i])
    A, c = build_system(pb.start, pb.goal, q, T, kappa)
    band_lu(A, 2 * kappa)
    band_solve(A, 2 * kappa, c)
    gc = np.zeros_like(c)
    gT = np.zeros(M)
    gq = np.zeros((M - 1, 3))
    E = energy_and_partials(c, T, kappa, gc, gT)
    P = penalty(c, T, pb, gc, gT)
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


@nb.njit(**NJIT_OPTIONS)
def lbfgs(x: np.ndarray, pb: Problem, par: LbfgsParams):
    """Minimize `objective` from x (modified in place). Returns (f, status code of `Status`, iterations, evaluations).

    Stops when ||g||_inf <= g_epsilon * max(1, |f|) or the relative decrease over the last `past` iterations is
    below delta (see LbfgsParams).
    """
    n = x.shape[0]
    mem = par.mem_size
    past = par.past
    g = np.zeros(n)
    parts = np.zeros(3)
    f = objective(x, pb, g, parts)
    if not np.isfinite(f):
        return f, _NAN, 0, 1
    S = np.zeros((mem, n))
    Y = np.zeros((mem, n))
    rho = np.zeros(mem)
    alpha = np.zeros(mem)
    d = -g.copy()
    x0 = np.empty(n)
    g0 = np.empty(n)
    fhist = np.zeros(past)
    n_eval = 1
    k = 0
    stored = 0
    head = 0
    status = _MAX_ITERATIONS
    gn = np.max(np.abs(g))
    stp = 1.0 / max(np.sqrt(np.dot(g, g)), MIN_GRAD_NORM)
    while k < par.max_iterations:
        if gn <= par.g_epsilon * max(1.0, abs(f)):
            status = _CONVERGED
            break
        f0 = f
        x0[:] = x
        g0[:] = g
        dg0 = np.dot(g, d)
        if dg0 >= 0.0:  # not a descent direction: restart with steepest descent
            d[:] = -g
            dg0 = np.dot(g, d)
            stored = 0
            stp = 1.0 / max(np.sqrt(np.dot(g, g)), MIN_GRAD_NORM)
        # weak-Wolfe line search by bracketing (Lewis-Overton): double until the bracket closes, then bisect
        lo = 0.0
        hi = np.inf
        ok = False
        for _ls in range(par.max_linesearch):
            for j in range(n):
                x[j] = x0[j] + stp * d[j]
            f = objective(x, pb, g, parts)
            n_eval += 1
            if not np.isfinite(f) or f > f0 + par.f_dec_coeff * stp * dg0:
                hi = stp
            elif np.dot(g, d) < par.s_curv_coeff * dg0:
                lo = stp
            else:
                ok = True
                break
            if hi < np.inf:
                stp = 0.5 * (lo + hi)
            else:
                stp *= 2.0
            if hi - lo < par.machine_prec * max(1.0, hi):
                break
        if not ok:
            if f < f0 and np.isfinite(f):
                pass  # accept a decrease even without curvature
            else:
                x[:] = x0
                g[:] = g0
                f = f0
                status = _LINE_SEARCH
                break
        k += 1
        gn = np.max(np.abs(g))
        # relative decrease test over the last `past` iterations
        if k > past:
            fp = fhist[k % past]
            if (fp - f) <= par.delta * max(1.0, abs(f)):
                status = _CONVERGED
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
        if sy > par.cautious_factor * yy:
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
        status = _NAN
    return f, status, k, n_eval


def make_problem(
    hpolys: list[np.ndarray], start: np.ndarray, goal: np.ndarray, *, kappa: int, v_max: float, a_max: float,
    j_max: float, w_t: float, n_samples: int, margin_pos: float, margin_dyn: float, weights: np.ndarray,
    mu: tuple[float, float] = (0.005, 0.01),
) -> Problem:
    """Stack faces, tighten corridor by margin_pos [m] and limits by the fraction margin_dyn."""
    if n_samples < 2:
        raise ValueError(f"make_problem: n_samples must be >= 2 (both ends of a piece), got {n_samples}")
    H = np.ascontiguousarray(np.concatenate([np.asarray(h, dtype=np.float64) for h in hpolys], axis=0))
    H[:, 3] -= margin_pos
    hoff = np.zeros(len(hpolys) + 1, dtype=np.int64)
    hoff[1:] = np.cumsum([len(h) for h in hpolys])
    lims = np.array([v_max, a_max, j_max], dtype=np.float64) * (1.0 - margin_dyn)
    return Problem(np.ascontiguousarray(start, dtype=np.float64), np.ascontiguousarray(goal, dtype=np.float64),
                   H, hoff, lims, np.ascontiguousarray(weights, dtype=np.float64),
                   np.array(mu, dtype=np.float64), float(w_t), int(n_samples), int(kappa))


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
    f = objective(np.ascontiguousarray(x, dtype=np.float64), pb, g, parts)
    return float(f), g, parts


@dataclass
class OptResult:
    q: np.ndarray  # (M-1, 3)
    T: np.ndarray  # (M,)
    x: np.ndarray
    f: float
    status: Status
    iterations: int
    evaluations: int


def optimize(pb: Problem, q0: np.ndarray, T0: np.ndarray, par: LbfgsParams) -> OptResult:
    """L-BFGS from (q0, T0)."""
    x = pack(q0, T0)
    f, status, it, ne = lbfgs(x, pb, par)
    q, T = unpack(x, pb.M)
    return OptResult(q, T, x, float(f), Status(int(status)), int(it), int(ne))
