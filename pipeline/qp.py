"""The paper's fixed-time QP (Problem 2), solved with OSQP.

For given durations dt: min c^T Q(dt) c subject to the boundary states and continuity up to derivative
kappa-1 (equalities), and corridor faces plus per-axis |v|, |a|, |j| boxes at n_res samples per piece.
Coefficients are time-normalized (p_i(t) = sum_k chat_k (t/dt_i)^k) so all pieces are equally scaled;
derivative rows are multiplied by dt_i^j. Feasible means OSQP status "solved" and the unscaled solution
passing a direct check of every constraint at the samples within tolerance ("solved inaccurate" counts
when that check passes: the check, not the solver's residual, is the criterion).
"""

from __future__ import annotations

from dataclasses import dataclass
from math import factorial

import numpy as np
import osqp
import scipy.sparse as sp

CHECK_TOL = 1e-3  # absolute for positions [m], relative for limits and equalities


@dataclass
class QPResult:
    feasible: bool
    effort: float  # integral ||sigma^(kappa)||^2 of the solution (nan when not solved)
    status: str
    coeffs: np.ndarray | None  # (M, 3, 2kappa) ascending powers on t in [0, dt_i]


def _fall(k: np.ndarray, j: int) -> np.ndarray:
    """k! / (k-j)! elementwise, 0 for k < j."""
    out = np.ones_like(k, dtype=np.float64)
    for m in range(j):
        out = out * (k - m)
    return np.where(k >= j, out, 0.0)


def _basis(tau: np.ndarray, D: int, j: int) -> np.ndarray:
    """(len(tau), D): d^j/dtau^j tau^k."""
    k = np.arange(D)
    e = np.maximum(k - j, 0)
    return _fall(k, j)[None, :] * tau[:, None] ** e[None, :]


def fixed_time_qp(
    hpolys: list[np.ndarray], start: np.ndarray, goal: np.ndarray, dt: np.ndarray, kappa: int, v_max: float,
    a_max: float, j_max: float, n_res: int, eps: float = 1e-5, max_iter: int = 4000,
    warm: np.ndarray | None = None, **settings,
) -> QPResult:
    """Solve Problem 2 at durations dt (M,); `warm` (M,3,2kappa) coefficients start the solver (e.g. the label)."""
    s = kappa
    D = 2 * s
    M = len(hpolys)
    dt = np.asarray(dt, dtype=np.float64)
    n = 3 * D * M

    def col(i: int, a: int) -> int:
        return (i * 3 + a) * D

    # objective: sum_i dt_i^(1-2s) chat^T Qhat chat (per axis)
    k = np.arange(D)
    kk, rr = np.meshgrid(k, k, indexing="ij")
    e = kk + rr - 2 * s + 1
    Qhat = np.where((kk >= s) & (rr >= s), _fall(kk, s) * _fall(rr, s) / np.where(e > 0, e, 1), 0.0)
    blocks = [2.0 * dt[i] ** (1 - 2 * s) * Qhat for i in range(M) for _a in range(3)]
    P = sp.triu(sp.block_diag(blocks, format="csc"), format="csc")

    rows_i, rows_j, rows_v, lo, hi = [], [], [], [], []
    r = 0

    def add_row(cols: np.ndarray, vals: np.ndarray, l: float, u: float) -> None:
        nonlocal r
        rows_i.append(np.full(len(cols), r))
        rows_j.append(cols)
        rows_v.append(vals)
        lo.append(l)
        hi.append(u)
        r += 1

    zero = np.zeros(1)
    one = np.ones(1)
    for a in range(3):
        for j in range(s):
            # j! chat_j = dt^j * start_j
            add_row(np.array([col(0, a) + j]), np.array([float(factorial(j))]),
                    dt[0] ** j * start[a, j], dt[0] ** j * start[a, j])
            bj = _basis(one, D, j)[0]
            add_row(col(M - 1, a) + k, bj, dt[M - 1] ** j * goal[a, j], dt[M - 1] ** j * goal[a, j])
    for i in range(M - 1):
        for a in range(3):
            for j in range(s):
                # (1/dt_i^j) d^j p_i(1) - (1/dt_{i+1}^j) j! chat_{i+1,j} = 0, scaled by dt_i^j
                bj = _basis(one, D, j)[0]
                ratio = (dt[i] / dt[i + 1]) ** j
                sc = 1.0
                add_row(np.concatenate([col(i, a) + k, [col(i + 1, a) + j]]),
                        np.concatenate([sc * bj, [-factorial(j) * ratio * sc]]), 0.0, 0.0)
    n_eq = r
    tau = np.linspace(0.0, 1.0, n_res)
    B = [_basis(tau, D, j) for j in range(4)]
    lims = [v_max, a_max, j_max]
    # inequalities are assembled in bulk (dense blocks per piece) for speed
    blocks_A, blocks_l, blocks_u = [], [], []
    for i in range(M):
        H = np.asarray(hpolys[i], dtype=np.float64)
        F = H.shape[0]
        # corridor: rows (sample, face), cols (axis, k)
        Ac = np.einsum("fa,tk->tfak", H[:, :3], B[0]).reshape(n_res * F, 3 * D)
        blocks_A.append((i, Ac))
        blocks_l.append(np.full(n_res * F, -np.inf))
        blocks_u.append(np.tile(H[:, 3], n_res))
        for j in (1, 2, 3):
            if j > 2 * s - 1:
                continue
            Aj = np.zeros((3 * n_res, 3 * D))
            for a in range(3):
                Aj[a * n_res : (a + 1) * n_res, a * D : (a + 1) * D] = B[j]
            lim = lims[j - 1] * dt[i] ** j
            blocks_A.append((i, Aj))
            blocks_l.append(np.full(3 * n_res, -lim))
            blocks_u.append(np.full(3 * n_res, lim))
    A_eq = sp.csc_matrix((np.concatenate(rows_v), (np.concatenate(rows_i), np.concatenate(rows_j))), shape=(n_eq, n))
    ineq = []
    for i, Ab in blocks_A:
        ineq.append(sp.hstack([sp.csc_matrix((Ab.shape[0], col(i, 0))), sp.csc_matrix(Ab),
                               sp.csc_matrix((Ab.shape[0], n - col(i, 0) - 3 * D))], format="csc"))
    A = sp.vstack([A_eq] + ineq, format="csc")
    l = np.concatenate([np.array(lo)] + blocks_l)
    u = np.concatenate([np.array(hi)] + blocks_u)

    solver = osqp.OSQP()
    solver.setup(P, np.zeros(n), A, l, u, verbose=False, eps_abs=eps, eps_rel=eps, polishing=True,
                 max_iter=max_iter, **settings)
    if warm is not None:
        xw = (np.asarray(warm, dtype=np.float64) * dt[:, None, None] ** k[None, None, :]).reshape(-1)
        solver.warm_start(x=xw)
    res = solver.solve(raise_error=False)
    status = str(res.info.status)
    if status not in ("solved", "solved inaccurate") or res.x is None or not np.all(np.isfinite(res.x)):
        return QPResult(False, float("nan"), status, None)
    chat = res.x.reshape(M, 3, D)
    coeffs = chat / dt[:, None, None] ** k[None, None, :]
    effort = float(sum(dt[i] ** (1 - 2 * s) * np.einsum("ak,kr,ar->", chat[i], Qhat, chat[i]) for i in range(M)))
    ok = _post_check(hpolys, start, goal, dt, coeffs, kappa, lims, n_res)
    return QPResult(ok, effort if ok else float("nan"), status, coeffs)


def _post_check(hpolys, start, goal, dt, coeffs, kappa, lims, n_res) -> bool:
    """Constraints of Problem 2 on the unscaled solution at the QP's samples."""
    s = kappa
    D = 2 * s
    M = len(hpolys)

    def derivs(i: int, t: np.ndarray, j: int) -> np.ndarray:  # (len(t), 3)
        return (_basis(t, D, j) @ coeffs[i].T)

    def close(x, y) -> bool:
        return bool(np.all(np.abs(x - y) <= CHECK_TOL * np.maximum(1.0, np.abs(y))))

    for j in range(s):
        if not close(derivs(0, np.zeros(1), j)[0], start[:, j]):
            return False
        if not close(derivs(M - 1, np.array([dt[-1]]), j)[0], goal[:, j]):
            return False
        for i in range(M - 1):
            if not close(derivs(i, np.array([dt[i]]), j)[0], derivs(i + 1, np.zeros(1), j)[0]):
                return False
    for i in range(M):
        t = np.linspace(0.0, dt[i], n_res)
        H = np.asarray(hpolys[i], dtype=np.float64)
        if np.max(derivs(i, t, 0) @ H[:, :3].T - H[:, 3]) > CHECK_TOL:
            return False
        for j in (1, 2, 3):
            if np.max(np.abs(derivs(i, t, j))) > lims[j - 1] * (1 + CHECK_TOL):
                return False
    return True
