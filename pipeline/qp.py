"""The paper's fixed-time QP (Problem 2), solved with OSQP.

For given durations dt: min integral ||sigma^(kappa)||^2 subject to the boundary states and continuity up to
derivative kappa-1 (equalities), and corridor faces plus per-axis |v|, |a|, |j| boxes at n_res samples per piece
(tau = 0, 1/(n_res-1), ..., 1 of each piece).

Formulation (exact reformulations of the same problem, chosen for conditioning):
- Equalities eliminated: a degree-(2kappa-1) piece is fixed by its two end states up to derivative kappa-1
  (Hermite form), so the free variables are the interior joint states x (M-1 joints x 3 axes x kappa, derivative j
  scaled by its limit). Boundary and continuity equalities then hold by construction.
- Energy norm: the energy is ||G x + g0||^2 (G from a factor of the Hermite energy matrix); with G = QR and
  z = R x + Q^T g0 the objective is ||z||^2. Very short pieces (the optimizer often leaves 0.002-0.05 s pieces)
  make the energy Hessian span 1e13 and more; in z the objective is the identity and that stiffness lives in
  the (row-normalized) constraint rows, which ADMM tolerates far better.
- Constraint generation: OSQP sees only the rows near-active at the warm start (a feasible point such as the
  label), or without one the rows the unconstrained optimum violates or nearly touches; rows violated (or within
  MARGIN_ADD) by a round's solution are added and the problem re-solved (warm started, primal and dual). It
  stops when the relaxed optimum satisfies every row, so it is the optimum of the full problem. When the
  unconstrained optimum (z = 0) already satisfies every row it is the solution and OSQP is not called. The warm
  start only selects rows and starts the solver; the optimum does not depend on it.
- OSQP: P = I, rho = 1 (rows are normalized in z), polishing on; a round that hits max_iter gets one more
  budget from where it stopped.

Feasible means the solver succeeded and the solution passes a direct check of every constraint at the samples
(continuity and boundary included) on its unscaled coefficients within tolerance ("solved inaccurate" counts
when that check passes: the check, not the solver's residual, is the criterion).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import osqp
import scipy.sparse as sp

CHECK_TOL = 1e-3  # absolute for positions [m], relative for limits and equalities
MARGIN_INIT = 0.05  # rows with slack below this (m, or fraction of the limit) start in OSQP's row set
MARGIN_ADD = 1e-4  # rows outside the set with slack below this after a round join the set
MAX_ROUNDS = 10


@dataclass
class QPResult:
    feasible: bool
    effort: float  # integral ||sigma^(kappa)||^2 of the solution (nan when not solved)
    status: str
    coeffs: np.ndarray | None  # (M, 3, 2kappa) ascending powers on t in [0, dt_i]
    iterations: int = 0  # OSQP iterations over all rounds
    rows: int = 0  # rows OSQP saw in the last round (of `rows_total`)
    rows_total: int = 0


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


def _qhat(s: int) -> np.ndarray:
    """(2s, 2s) energy matrix of one piece on [0, 1] in ascending powers."""
    k = np.arange(2 * s)
    kk, rr = np.meshgrid(k, k, indexing="ij")
    e = kk + rr - 2 * s + 1
    return np.where((kk >= s) & (rr >= s), _fall(kk, s) * _fall(rr, s) / np.where(e > 0, e, 1), 0.0)


@lru_cache(maxsize=16)
def _hermite(s: int, n_res: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Constants of the Hermite form on tau in [0, 1] for kappa = s.

    Hinv (2s, 2s): ascending coefficients = Hinv @ [derivs 0..s-1 at 0, derivs 0..s-1 at 1];
    W (4, n_res, 2s): derivative d at the samples as a map of those end values (end rows exact for d < s);
    U (s, 2s): U^T U = Hinv^T Qhat Hinv (energy factor); Qhat (2s, 2s).
    """
    D = 2 * s
    E = np.array([_basis(np.zeros(1), D, j)[0] for j in range(s)] + [_basis(np.ones(1), D, j)[0] for j in range(s)])
    Hinv = np.linalg.inv(E)
    tau = np.linspace(0.0, 1.0, n_res)
    W = np.stack([_basis(tau, D, d) @ Hinv for d in range(4)])
    for d in range(s):  # the end samples of derivatives < s are the end states themselves
        W[d, 0] = np.eye(D)[d]
        W[d, -1] = np.eye(D)[s + d]
    Qhat = _qhat(s)
    U = np.linalg.cholesky(Qhat[s:, s:]).T @ Hinv[s:, :]
    for a in (Hinv, W, U, Qhat):
        a.setflags(write=False)
    return Hinv, W, U, Qhat


def _upper_inv(R: np.ndarray) -> np.ndarray:
    """Inverse of an upper-triangular matrix by back substitution (small n; avoids threaded LAPACK calls)."""
    n = R.shape[0]
    X = np.zeros((n, n))
    for k in range(n - 1, -1, -1):
        X[k, k] = 1.0 / R[k, k]
        if k + 1 < n:
            X[k, k + 1 :] = -(R[k, k + 1 :] @ X[k + 1 :, k + 1 :]) / R[k, k]
    return X


def _joint_states(coeffs: np.ndarray, dt: np.ndarray, s: int) -> np.ndarray:
    """(M-1, 3, s) derivatives 0..s-1 of a piecewise polynomial (record layout) at its interior joints."""
    D = coeffs.shape[-1]
    out = np.empty((len(dt) - 1, 3, s))
    for j in range(s):
        b = _basis(dt[:-1], D, j)  # (M-1, D) at the end of pieces 0..M-2
        out[:, :, j] = np.einsum("ik,iak->ia", b, coeffs[:-1])
    return out


def fixed_time_qp(
    hpolys: list[np.ndarray], start: np.ndarray, goal: np.ndarray, dt: np.ndarray, kappa: int, v_max: float,
    a_max: float, j_max: float, n_res: int, eps: float = 1e-5, max_iter: int = 4000,
    warm: np.ndarray | None = None, rho: float = 1.0, **settings,
) -> QPResult:
    """Solve Problem 2 at durations dt (M,); `warm` (M,3,2kappa) coefficients start the solver (e.g. the label).

    eps: OSQP's eps_abs = eps_rel; max_iter: OSQP iterations per round; `settings` go to OSQP's setup.
    A warm start of the wrong shape or with non-finite values is ignored.
    """
    s = kappa
    D = 2 * s
    M = len(hpolys)
    dt = np.asarray(dt, dtype=np.float64)
    start = np.asarray(start, dtype=np.float64)
    goal = np.asarray(goal, dtype=np.float64)
    lims = np.array([v_max, a_max, j_max], dtype=np.float64)
    if dt.shape != (M,) or not np.all(np.isfinite(dt)) or np.any(dt <= 0.0):
        return QPResult(False, float("nan"), "bad_durations", None)
    if n_res < 2:
        raise ValueError(f"fixed_time_qp: n_res must be >= 2 (samples include both ends of a piece), got {n_res}")
    Hinv, W, U, Qhat = _hermite(s, n_res)
    S = np.concatenate([[1.0], lims])[:s]  # scale of derivative j of the joint variables
    nv = 3 * s * (M - 1)
    pw = dt[:, None] ** np.arange(s)[None, :]  # (M, s): normalized end derivative = dt^j * physical
    fixed = {0: start, M: goal}

    # Every row of piece i is C (r, 3, 2s) on its normalized end states y = [pw X_i, pw X_i+1] per axis. With
    # X = S x on the interior joints (x joint-major: ((joint-1)*3 + a)*s + j) that is a dense block on the
    # contiguous columns of joints i and i+1, plus a constant from the fixed boundary states.
    def localize(i: int, C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(block (r, ncols) on x[col0[i]:...], constant (r,))."""
        r = C.shape[0]
        const = np.zeros(r)
        parts = []
        for side, joint in ((0, i), (1, i + 1)):
            Cs = C[:, :, side * s : (side + 1) * s] * pw[i]  # on physical end states
            if joint in fixed:
                const += np.einsum("raj,aj->r", Cs, fixed[joint])
            else:
                parts.append((Cs * S).reshape(r, 3 * s))
        return (np.concatenate(parts, axis=1) if parts else np.zeros((r, 0))), const

    col0 = [max(0, (i - 1) * 3 * s) for i in range(M)]
    eye3 = np.eye(3)
    G = np.zeros((3 * s * M, nv))  # energy: sum_i dt_i^(1-2s) ||U y_ia||^2 = ||G x + g0||^2
    g0 = np.zeros(3 * s * M)
    # constraints: lo <= A x + c <= hi (derivative rows divided by their limit, corridor rows in metres);
    # A is kept as per-piece dense blocks (rows of piece i start at r0[i])
    blocks, r0, lo_all, hi_all, c_all = [], [], [], [], []
    na = 0
    for i in range(M):
        Ce = np.sqrt(dt[i] ** (1 - 2 * s)) * np.einsum("ab,rk->arbk", eye3, U).reshape(3 * s, 3, D)
        Bg, cg = localize(i, Ce)
        G[3 * s * i : 3 * s * (i + 1), col0[i] : col0[i] + Bg.shape[1]] = Bg
        g0[3 * s * i : 3 * s * (i + 1)] = cg
        H = np.asarray(hpolys[i], dtype=np.float64)
        parts = []
        for d in (1, 2, 3):
            t0 = 1 if (i > 0 and d < s) else 0  # tau = 0 of a later piece repeats tau = 1 of the previous one
            Wd = W[d, t0:] * (dt[i] ** -d / lims[d - 1])
            parts.append(np.einsum("ab,tk->atbk", eye3, Wd).reshape(-1, 3, D))
            lo_all.append(np.full(parts[-1].shape[0], -1.0))
            hi_all.append(np.full(parts[-1].shape[0], 1.0))
        parts.append(np.einsum("fa,tk->tfak", H[:, :3], W[0]).reshape(-1, 3, D))
        lo_all.append(np.full(parts[-1].shape[0], -np.inf))
        hi_all.append(np.tile(H[:, 3], n_res))
        B, c = localize(i, np.concatenate(parts))
        blocks.append(B)
        c_all.append(c)
        r0.append(na)
        na += B.shape[0]
    r0.append(na)
    c_all = np.concatenate(c_all)
    lo_x = np.concatenate(lo_all) - c_all
    hi_x = np.concatenate(hi_all) - c_all
    const_rows = np.concatenate([~np.any(B != 0.0, axis=1) for B in blocks])
    if np.any(lo_x[const_rows] > 0.0) or np.any(hi_x[const_rows] < 0.0):
        # a constraint on the fixed boundary states alone is violated (e.g. the start outside polytope 0)
        return QPResult(False, float("nan"), "boundary_infeasible", None, rows_total=na)

    def slack(x: np.ndarray) -> np.ndarray:
        """Slack of every row at x (einsum: no threaded BLAS on these small products)."""
        v = np.concatenate([np.einsum("rk,k->r", B, x[c0 : c0 + B.shape[1]]) for B, c0 in zip(blocks, col0)])
        return np.minimum(v - lo_x, hi_x - v)

    def rows_times(idx: np.ndarray, T: np.ndarray) -> np.ndarray:
        """A[idx] @ T for sorted row indices idx, piece by piece."""
        out = []
        for i, (B, c0) in enumerate(zip(blocks, col0)):
            sel = idx[(idx >= r0[i]) & (idx < r0[i + 1])] - r0[i]
            if len(sel):
                out.append(B[sel] @ T[c0 : c0 + B.shape[1]])
        return np.concatenate(out)

    if nv == 0:  # one piece: fully determined by the boundary states
        x = np.zeros(0)
        status, iters, n_rows = "solved", 0, 0
    else:
        Q, R = np.linalg.qr(G)
        Rinv = _upper_inv(R)
        if not np.all(np.isfinite(Rinv)):  # energy not definite in floating point (degenerate durations)
            return QPResult(False, float("nan"), "singular_energy", None, rows_total=na)
        x0 = -Rinv @ (Q.T @ g0)  # unconstrained optimum (z = 0)
        s0 = slack(x0)
        zw = None
        if warm is not None:
            warm = np.asarray(warm, dtype=np.float64)
            if warm.shape != (M, 3, D) or not np.all(np.isfinite(warm)):
                warm = None
        if warm is not None:  # rows near-active at the warm start guess the active set
            xw = (_joint_states(warm, dt, s) / S).reshape(-1)
            zw = R @ (xw - x0)
            act = slack(xw) < MARGIN_INIT
        else:  # rows the unconstrained optimum violates or nearly touches
            act = s0 < MARGIN_INIT
        act &= ~const_rows
        if np.all(s0[~const_rows] >= -1e-9):  # the unconstrained optimum satisfies every row (to roundoff)
            act[:] = False
        # adaptive_rho_interval 0 (OSQP's default) times the setup to decide when to adapt rho, which
        # makes results depend on machine load; a fixed interval keeps labels deterministic.
        opts = dict(verbose=False, eps_abs=eps, eps_rel=eps, polishing=True, max_iter=max_iter, rho=rho,
                    adaptive_rho_interval=25)
        opts.update(settings)
        z, y, iters, n_rows = zw, None, 0, 0
        status = "solved"
        x = x0
        eye_n = sp.identity(nv, format="csc")
        for _round in range(MAX_ROUNDS):
            idx = np.nonzero(act)[0]
            if len(idx) == 0:
                break
            Az = rows_times(idx, Rinv)
            nrm = np.linalg.norm(Az, axis=1)
            off = rows_times(idx, x0[:, None])[:, 0]
            l, u = (lo_x[idx] - off) / nrm, (hi_x[idx] - off) / nrm
            solver = osqp.OSQP()
            solver.setup(eye_n, np.zeros(nv), sp.csc_matrix(Az / nrm[:, None]), l, u, **opts)
            if z is not None:
                solver.warm_start(x=z, y=None if y is None else y[idx])
            res = solver.solve(raise_error=False)
            iters += int(res.info.iter)
            if str(res.info.status) == "maximum iterations reached":  # slow tail: one more budget from here
                res = solver.solve(raise_error=False)
                iters += int(res.info.iter)
            n_rows = len(idx)
            status = str(res.info.status)
            if status not in ("solved", "solved inaccurate") or res.x is None or not np.all(np.isfinite(res.x)):
                return QPResult(False, float("nan"), status, None, iters, n_rows, na)
            z = res.x
            y = np.zeros(na)
            y[idx] = res.y
            x = Rinv @ z + x0
            new = (~act) & (slack(x) < MARGIN_ADD)
            if not new.any():
                break
            act |= new
        else:
            status = "max_rounds"

    X = np.empty((M + 1, 3, s))
    X[0], X[M] = start, goal
    X[1:M] = x.reshape(M - 1, 3, s) * S
    yl = X[:-1] * pw[:, None, :]
    yr = X[1:] * pw[:, None, :]
    chat = np.concatenate([yl, yr], axis=2) @ Hinv.T  # (M, 3, D) on tau in [0, 1]
    coeffs = chat / dt[:, None, None] ** np.arange(D)
    effort = float(np.sum(dt ** (1 - 2 * s) * np.einsum("iak,kr,iar->i", chat, Qhat, chat)))
    ok = status != "max_rounds" and _post_check(hpolys, start, goal, dt, coeffs, kappa, list(lims), n_res)
    return QPResult(ok, effort if ok else float("nan"), status, coeffs if ok else None, iters, n_rows, na)


def _post_check(hpolys, start, goal, dt, coeffs, kappa, lims, n_res) -> bool:
    """Constraints of Problem 2 on the unscaled solution (M, 3, 2kappa) at the QP's samples t in [0, dt_i].

    Independent of the Hermite form: evaluates the physical coefficients directly.
    """
    s = kappa
    D = 2 * s
    M = len(hpolys)
    k = np.arange(D)
    t = np.linspace(0.0, 1.0, n_res)[None, :] * dt[:, None]  # (M, n_res)

    def derivs(j: int, tt: np.ndarray) -> np.ndarray:
        """(M, len, 3): derivative j of every piece at times tt (M, len)."""
        B = _fall(k, j) * tt[:, :, None] ** np.maximum(k - j, 0)
        return np.einsum("itk,iak->ita", B, coeffs)

    def close(x, y) -> bool:
        return bool(np.all(np.abs(x - y) <= CHECK_TOL * np.maximum(1.0, np.abs(y))))

    ends = np.stack([np.zeros(M), dt], axis=1)  # (M, 2)
    for j in range(s):
        e = derivs(j, ends)  # (M, 2, 3)
        if not (close(e[0, 0], start[:, j]) and close(e[-1, 1], goal[:, j]) and close(e[:-1, 1], e[1:, 0])):
            return False
    pos = derivs(0, t)
    for i in range(M):
        H = np.asarray(hpolys[i], dtype=np.float64)
        if np.max(pos[i] @ H[:, :3].T - H[:, 3]) > CHECK_TOL:
            return False
    for j in (1, 2, 3):
        if np.max(np.abs(derivs(j, t))) > lims[j - 1] * (1 + CHECK_TOL):
            return False
    return True
