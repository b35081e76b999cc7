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
  budget from where it stopped. Its C solver is set up directly from the arrays (`_osqp_setup`), with the data
  and settings osqp.OSQP.setup would pass, without that interface's scipy.sparse round trips.
- Code: `formulate` (rows and energy on the joint states), `solve` (constraint generation around OSQP),
  `recover` (physical coefficients, effort, the direct check); `fixed_time_qp` runs the three. `solve_active_set`
  finds the same optimum with DAQP's dual active-set method on every row (the benchmark's scorer: many small problems).

Feasible means the solver succeeded and the solution passes a direct check of every constraint at the samples
(continuity and boundary included) on its unscaled coefficients within tolerance ("solved inaccurate" counts
when that check passes: the check, not the solver's residual, is the criterion).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import NamedTuple

import numba as nb
import numpy as np
import osqp

from allocgen.pipeline.minco import NJIT_OPTIONS, falling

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
    """k! / (k-j)! elementwise (minco.falling), 0 for k < j."""
    return np.array([falling(int(kk), j) for kk in np.ravel(k)]).reshape(np.shape(k))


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


@nb.njit(**NJIT_OPTIONS)
def _upper_inv(R: np.ndarray) -> np.ndarray:
    """Inverse of an upper-triangular matrix by back substitution (small n; avoids threaded LAPACK calls)."""
    n = R.shape[0]
    X = np.zeros((n, n))
    for k in range(n - 1, -1, -1):
        X[k, k] = 1.0 / R[k, k]
        for c in range(k + 1, n):
            v = 0.0
            for m in range(k + 1, c + 1):
                v += R[k, m] * X[m, c]
            X[k, c] = -v / R[k, k]
    return X


def _joint_states(coeffs: np.ndarray, dt: np.ndarray, s: int) -> np.ndarray:
    """(M-1, 3, s) derivatives 0..s-1 of a piecewise polynomial (record layout) at its interior joints."""
    return _joint_states_kernel(np.ascontiguousarray(coeffs, dtype=np.float64), np.ascontiguousarray(dt), s)


@nb.njit(**NJIT_OPTIONS)
def _joint_states_kernel(coeffs: np.ndarray, dt: np.ndarray, s: int) -> np.ndarray:
    M = dt.shape[0]
    out = np.empty((M - 1, 3, s))
    for i in range(M - 1):
        for a in range(3):
            for j in range(s):
                out[i, a, j] = _deriv(coeffs, i, a, j, dt[i])
    return out


@dataclass(frozen=True)
class QPProblem:
    """Problem 2 at fixed durations: the corridor, boundary states, durations, limits and sampling."""

    hpolys: list[np.ndarray]  # M polytopes (F_i, 4) [n, b], n.x <= b
    start: np.ndarray  # (3, kappa) boundary state at t = 0
    goal: np.ndarray  # (3, kappa) boundary state at t = sum dt
    dt: np.ndarray  # (M,) piece durations
    kappa: int  # order of the control; pieces have degree 2 kappa - 1
    lims: np.ndarray  # (3,) per-axis [v, a, j] limits
    n_res: int  # samples per piece, both ends included (the paper's N_res)

    @classmethod
    def of(cls, hpolys: list[np.ndarray], start: np.ndarray, goal: np.ndarray, dt: np.ndarray, kappa: int,
           v_max: float, a_max: float, j_max: float, n_res: int) -> QPProblem:
        return cls([np.asarray(h, dtype=np.float64).reshape(-1, 4) for h in hpolys],
                   np.asarray(start, dtype=np.float64), np.asarray(goal, dtype=np.float64), np.asarray(dt, dtype=np.float64), int(kappa),
                   np.array([v_max, a_max, j_max], dtype=np.float64), int(n_res))


@dataclass(frozen=True)
class OSQPSettings:
    """How OSQP is run on each round (the optimum does not depend on these beyond its tolerance)."""

    eps: float = 1e-5  # OSQP's eps_abs = eps_rel
    max_iter: int = 4000  # OSQP iterations per round (a round that hits it gets one more budget)
    rho: float = 1.0  # rows are normalized in z, so one rho fits all
    # OSQP's default 0 times the setup to decide when to adapt rho, which makes results depend on machine load;
    # a fixed interval keeps labels deterministic
    adaptive_rho_interval: int = 25
    polishing: bool = True
    extra: dict = field(default_factory=dict)  # any other keyword of OSQP's setup

    def options(self) -> dict:
        opts = {"verbose": False, "eps_abs": self.eps, "eps_rel": self.eps, "polishing": self.polishing,
                "max_iter": self.max_iter, "rho": self.rho, "adaptive_rho_interval": self.adaptive_rho_interval}
        opts.update(self.extra)
        return opts


@dataclass
class Formulation:
    """Problem 2 on the interior joint states x (see the module docstring), ready for the solver.

    Rows: lo <= A x <= hi with A given per row as blk (6s coefficients on the columns of joints piece[r] and
    piece[r]+1); energy ||G x + g0||^2; const_rows have no free variable. With G = QR: z = R x + Q^T g0.
    """

    pb: QPProblem
    S: np.ndarray  # (s,) scale of derivative j of the joint variables
    H_all: np.ndarray  # stacked faces
    hoff: np.ndarray  # face offsets per polytope
    G: np.ndarray
    g0: np.ndarray
    blk: np.ndarray
    piece: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    const_rows: np.ndarray

    @property
    def nv(self) -> int:
        return self.G.shape[1]

    def slack(self, x: np.ndarray) -> np.ndarray:
        """Slack of every row at x."""
        return _slack(self.blk, self.piece, np.ascontiguousarray(x, dtype=np.float64), self.lo, self.hi, self.pb.kappa)


def formulate(pb: QPProblem) -> Formulation | QPResult:
    """The rows and energy of Problem 2 on the interior joint states, or the QPResult of an input it cannot take."""
    s = pb.kappa
    M = len(pb.hpolys)
    dt = pb.dt
    if dt.shape != (M,) or not np.all(np.isfinite(dt)) or np.any(dt <= 0.0):
        return QPResult(False, float("nan"), "bad_durations", None)
    if pb.n_res < 2:
        raise ValueError(f"fixed_time_qp: n_res must be >= 2 (samples include both ends of a piece), got {pb.n_res}")
    _, W, U, _ = _hermite(s, pb.n_res)
    S = np.concatenate([[1.0], pb.lims])[:s]
    H_all = np.ascontiguousarray(np.concatenate(pb.hpolys))
    hoff = np.zeros(M + 1, dtype=np.int64)
    hoff[1:] = np.cumsum([len(h) for h in pb.hpolys])
    # Every row of piece i is a dense block on the contiguous columns of joints i and i+1 (x joint-major:
    # ((joint-1)*3 + a)*s + j), plus a constant from the fixed boundary states (see _assemble).
    G, g0, blk, piece, lo, hi, const_rows = _assemble(H_all, hoff, dt, pb.start, pb.goal, s, pb.n_res, pb.lims, S, W, U)
    if np.any(lo[const_rows] > 0.0) or np.any(hi[const_rows] < 0.0):
        # a constraint on the fixed boundary states alone is violated (e.g. the start outside polytope 0)
        return QPResult(False, float("nan"), "boundary_infeasible", None, rows_total=len(lo))
    return Formulation(pb, S, H_all, hoff, G, g0, blk, piece, lo, hi, const_rows)


# OSQP's C extension, driven directly: osqp.OSQP.setup spends more time in scipy.sparse (triangle test,
# format checks, conversions) than the solver spends on these small problems. `_osqp_setup` passes it the
# same data and settings the Python interface would, so the solver computes exactly the same.
_EXT = osqp.OSQP(algebra="builtin").ext
_ITYPE = np.int64 if _EXT.OSQP_USE_LONG == 1 else np.int32
_SETTING_NAMES = frozenset(k for k in _EXT.OSQPSettings.__dict__ if not k.startswith("__"))


class _CSC(NamedTuple):
    """The fields OSQP's CSC reads (what scipy's csc_matrix has)."""

    shape: tuple[int, int]
    nnz: int
    data: np.ndarray
    indices: np.ndarray
    indptr: np.ndarray


@lru_cache(maxsize=64)
def _identity_csc(n: int) -> _CSC:
    return _CSC((n, n), n, np.ones(n), np.arange(n, dtype=_ITYPE), np.arange(n + 1, dtype=_ITYPE))


def _dense_to_csc(A: np.ndarray) -> _CSC:
    """CSC of a dense matrix without its exact zeros (rows sorted within each column), as scipy makes it."""
    data, indices, indptr = _dense_to_csc_kernel(np.ascontiguousarray(A, dtype=np.float64))
    return _CSC(A.shape, len(data), data, indices.astype(_ITYPE), indptr.astype(_ITYPE))


@nb.njit(**NJIT_OPTIONS)
def _dense_to_csc_kernel(A: np.ndarray):
    m, n = A.shape
    nnz = 0
    for r in range(m):
        for c in range(n):
            if A[r, c] != 0.0:
                nnz += 1
    data = np.empty(nnz)
    indices = np.empty(nnz, dtype=np.int64)
    indptr = np.zeros(n + 1, dtype=np.int64)
    k = 0
    for c in range(n):
        for r in range(m):
            if A[r, c] != 0.0:
                data[k] = A[r, c]
                indices[k] = r
                k += 1
        indptr[c + 1] = k
    return data, indices, indptr


def _osqp_setup(P: _CSC, q: np.ndarray, A: _CSC, l: np.ndarray, u: np.ndarray, opts: dict):
    """An OSQP solver set up as osqp.OSQP.setup(P, q, A, l, u, **opts) sets it up (P upper triangular, CSC)."""
    unknown = set(opts) - _SETTING_NAMES
    if unknown:
        raise ValueError(f"fixed_time_qp: unknown OSQP settings {sorted(unknown)}")
    st = _EXT.OSQPSettings()
    _EXT.osqp_set_default_settings(st)
    for k, v in opts.items():
        setattr(st, k, v)
    inf = _EXT.OSQP_INFTY
    m, n = A.shape
    solver = _EXT.OSQPSolver(_EXT.CSC(P), q, _EXT.CSC(A), np.maximum(l, -inf), np.minimum(u, inf), m, n, st)
    if "rho" in opts:
        solver.update_rho(opts["rho"])
    return solver


@dataclass
class Solution:
    """The solver's answer on the joint states: x, OSQP's status, iterations over all rounds, rows of the last round."""

    x: np.ndarray
    status: str
    iterations: int
    rows: int


def solve(fm: Formulation, warm: np.ndarray | None, settings: OSQPSettings) -> Solution | QPResult:
    """Constraint generation around OSQP (module docstring); a QPResult when the solver fails."""
    s = fm.pb.kappa
    M = len(fm.pb.hpolys)
    nv, na = fm.nv, len(fm.lo)
    if nv == 0:  # one piece: fully determined by the boundary states
        return Solution(np.zeros(0), "solved", 0, 0)
    Q, R = np.linalg.qr(fm.G)
    Rinv = _upper_inv(np.ascontiguousarray(R))
    if not np.all(np.isfinite(Rinv)):  # energy not definite in floating point (degenerate durations)
        return QPResult(False, float("nan"), "singular_energy", None, rows_total=na)
    x0 = -Rinv @ (Q.T @ fm.g0)  # unconstrained optimum (z = 0)
    s0 = fm.slack(x0)
    zw = None
    if warm is not None:
        warm = np.asarray(warm, dtype=np.float64)
        if warm.shape != (M, 3, 2 * s) or not np.all(np.isfinite(warm)):
            warm = None
    if warm is not None:  # rows near-active at the warm start guess the active set
        xw = (_joint_states(warm, fm.pb.dt, s) / fm.S).reshape(-1)
        zw = R @ (xw - x0)
        act = fm.slack(xw) < MARGIN_INIT
    else:  # rows the unconstrained optimum violates or nearly touches
        act = s0 < MARGIN_INIT
    act &= ~fm.const_rows
    if np.all(s0[~fm.const_rows] >= -1e-9):  # the unconstrained optimum satisfies every row (to roundoff)
        act[:] = False
    opts = settings.options()
    z, y, iters, n_rows = zw, None, 0, 0
    status = "solved"
    x = x0
    eye_n = _identity_csc(nv)
    for _round in range(MAX_ROUNDS):
        idx = np.nonzero(act)[0]
        if len(idx) == 0:
            break
        Az = _rows_times(fm.blk, fm.piece, idx, Rinv, s)
        nrm = np.linalg.norm(Az, axis=1)
        off = _rows_times(fm.blk, fm.piece, idx, np.ascontiguousarray(x0[:, None]), s)[:, 0]
        l, u = (fm.lo[idx] - off) / nrm, (fm.hi[idx] - off) / nrm
        solver = _osqp_setup(eye_n, np.zeros(nv), _dense_to_csc(Az / nrm[:, None]), l, u, opts)
        if z is not None:
            solver.warm_start(z, None if y is None else y[idx])
        solver.solve()
        iters += int(solver.info.iter)
        if str(solver.info.status) == "maximum iterations reached":  # slow tail: one more budget from here
            solver.solve()
            iters += int(solver.info.iter)
        n_rows = len(idx)
        status = str(solver.info.status)
        zx = solver.solution.x
        if status not in ("solved", "solved inaccurate") or zx is None or not np.all(np.isfinite(zx)):
            return QPResult(False, float("nan"), status, None, iters, n_rows, na)
        z = np.array(zx)
        y = np.zeros(na)
        y[idx] = solver.solution.y
        x = Rinv @ z + x0
        new = (~act) & (fm.slack(x) < MARGIN_ADD)
        if not new.any():
            break
        act |= new
    else:
        status = "max_rounds"
    return Solution(x, status, iters, n_rows)


# DAQP's exit flags (daqp.solve) as the statuses OSQP uses for the same outcome, so reasons read alike
_DAQP_STATUS = {1: "solved", 2: "solved", -1: "primal infeasible", -2: "daqp cycling", -3: "dual infeasible",
                -4: "maximum iterations reached", -5: "daqp nonconvex", -6: "daqp overdetermined initial active set"}


def solve_active_set(fm: Formulation, iter_limit: int = 10000) -> Solution | QPResult:
    """The optimum of the same problem as `solve`, by DAQP's dual active-set method (exact on its active set, no
    ADMM tail), inside the same constraint generation: the rows the unconstrained optimum violates or nearly
    touches first, then every row a round's solution violates (or comes within MARGIN_ADD of), until none does;
    an infeasible subset means an infeasible problem. A QPResult when it fails. For many small problems (the
    benchmark's scorer): the demo's corridors solve several times faster than through OSQP, with the same
    feasibility and effort to 2e-7."""
    import daqp  # here: only the scorer uses it

    s = fm.pb.kappa
    nv, na = fm.nv, len(fm.lo)
    if nv == 0:
        return Solution(np.zeros(0), "solved", 0, 0)
    Q, R = np.linalg.qr(fm.G)
    Rinv = _upper_inv(np.ascontiguousarray(R))
    if not np.all(np.isfinite(Rinv)):
        return QPResult(False, float("nan"), "singular_energy", None, rows_total=na)
    x0 = -Rinv @ (Q.T @ fm.g0)
    s0 = fm.slack(x0)
    free = ~fm.const_rows
    if np.all(s0[free] >= -1e-9):  # the unconstrained optimum satisfies every row (to roundoff)
        return Solution(x0, "solved", 0, 0)
    act = (s0 < MARGIN_INIT) & free
    big = 1e30  # DAQP's "no bound"
    x, iters, n_rows = x0, 0, 0
    sigma = 0.0
    for _round in range(MAX_ROUNDS):
        idx = np.nonzero(act)[0]
        Az = _rows_times(fm.blk, fm.piece, idx, Rinv, s)
        nrm = np.linalg.norm(Az, axis=1)
        off = _rows_times(fm.blk, fm.piece, idx, np.ascontiguousarray(x0[:, None]), s)[:, 0]
        lo = (fm.lo[idx] - off) / nrm
        hi = (fm.hi[idx] - off) / nrm
        if sigma == 0.0:
            # z = sigma w with sigma the farthest row z = 0 violates (a lower bound on |z*|), so the solution is of
            # order 1 in w and DAQP's absolute tolerances stay small against it: long durations make |z*| tiny
            dist = np.concatenate([lo[lo > 0], -hi[hi < 0]])
            sigma = float(dist.max()) if len(dist) and np.isfinite(dist.max()) and dist.max() > 0 else 1.0
        lo = np.maximum(lo / sigma, -big)
        hi = np.minimum(hi / sigma, big)
        w, _, flag, info = daqp.solve(np.eye(nv), np.zeros(nv), np.ascontiguousarray(Az / nrm[:, None]), hi, lo,
                                      iter_limit=int(iter_limit))
        z = sigma * np.asarray(w, dtype=np.float64)
        iters += int(info.get("iterations", 0)) if isinstance(info, dict) else 0
        n_rows = len(idx)
        status = _DAQP_STATUS.get(int(flag), f"daqp exit {int(flag)}")
        if status != "solved" or not np.all(np.isfinite(z)):
            return QPResult(False, float("nan"), status, None, iters, n_rows, na)
        x = Rinv @ z + x0
        new = (~act) & free & (fm.slack(x) < MARGIN_ADD)
        if not new.any():
            return Solution(x, "solved", iters, n_rows)
        act |= new
    return Solution(x, "max_rounds", iters, n_rows)


def recover(fm: Formulation, sol: Solution) -> QPResult:
    """Physical coefficients and effort of a solution on the joint states, accepted by the direct check."""
    pb = fm.pb
    s = pb.kappa
    D = 2 * s
    M = len(pb.hpolys)
    dt = pb.dt
    Hinv, _, _, Qhat = _hermite(s, pb.n_res)
    pw = dt[:, None] ** np.arange(s)[None, :]  # (M, s): normalized end derivative = dt^j * physical
    X = np.empty((M + 1, 3, s))
    X[0], X[M] = pb.start, pb.goal
    X[1:M] = sol.x.reshape(M - 1, 3, s) * fm.S
    yl = X[:-1] * pw[:, None, :]
    yr = X[1:] * pw[:, None, :]
    chat = np.concatenate([yl, yr], axis=2) @ Hinv.T  # (M, 3, D) on tau in [0, 1]
    coeffs = chat / dt[:, None, None] ** np.arange(D)
    effort = float(np.sum(dt ** (1 - 2 * s) * np.einsum("iak,kr,iar->i", chat, Qhat, chat)))
    ok = sol.status != "max_rounds" and bool(_post_check_kernel(
        fm.H_all, fm.hoff, dt, np.ascontiguousarray(coeffs), pb.start, pb.goal, s, pb.lims, int(pb.n_res), CHECK_TOL))
    return QPResult(ok, effort if ok else float("nan"), sol.status, coeffs if ok else None, sol.iterations, sol.rows,
                    len(fm.lo))


def fixed_time_qp(pb: QPProblem, warm: np.ndarray | None = None, settings: OSQPSettings = OSQPSettings(),
                  solver: str = "osqp") -> QPResult:
    """Solve Problem 2 at durations pb.dt; `warm` (M,3,2kappa) coefficients start the solver (e.g. the label).

    A warm start of the wrong shape or with non-finite values is ignored. `solver`: "osqp" (constraint generation
    around OSQP, what the labels use) or "daqp" (`solve_active_set`; `warm` unused, settings.max_iter its limit).
    """
    fm = formulate(pb)
    if isinstance(fm, QPResult):
        return fm
    if solver not in ("osqp", "daqp"):
        raise ValueError(f"fixed_time_qp: solver {solver!r}: expected osqp or daqp")
    sol = solve(fm, warm, settings) if solver == "osqp" else solve_active_set(fm, settings.max_iter)
    if isinstance(sol, QPResult):
        return sol
    return recover(fm, sol)


def _post_check(hpolys, start, goal, dt, coeffs, kappa, lims, n_res) -> bool:
    """Constraints of Problem 2 on the unscaled solution (M, 3, 2kappa) at the QP's samples t in [0, dt_i].

    Independent of the Hermite form: evaluates the physical coefficients directly.
    """
    M = len(hpolys)
    H = np.ascontiguousarray(np.concatenate([np.asarray(h, dtype=np.float64).reshape(-1, 4) for h in hpolys]))
    hoff = np.zeros(M + 1, dtype=np.int64)
    hoff[1:] = np.cumsum([len(h) for h in hpolys])
    return bool(_post_check_kernel(H, hoff, np.ascontiguousarray(dt, dtype=np.float64),
                                   np.ascontiguousarray(coeffs, dtype=np.float64),
                                   np.ascontiguousarray(start, dtype=np.float64), np.ascontiguousarray(goal, dtype=np.float64),
                                   int(kappa), np.asarray(lims, dtype=np.float64), int(n_res), CHECK_TOL))


@nb.njit(**NJIT_OPTIONS)
def _deriv(coeffs: np.ndarray, i: int, a: int, j: int, t: float) -> float:
    """Derivative j at time t of axis a of piece i (ascending physical coefficients), by Horner.

    Not minco.dpow's power sum: the warm start's joint states feed OSQP, and the other rounding moves qp_effort
    in its 7th digit (within the solver's tolerance, but labels are kept bit-identical).
    """
    D = coeffs.shape[2]
    v = 0.0
    for k in range(D - 1, j - 1, -1):
        v = v * t + falling(k, j) * coeffs[i, a, k]
    return v


@nb.njit(**NJIT_OPTIONS)
def _post_check_kernel(H, hoff, dt, coeffs, start, goal, kappa, lims, n_res, tol) -> bool:
    M = dt.shape[0]
    for a in range(3):
        for j in range(kappa):
            ref = start[a, j]
            if not abs(_deriv(coeffs, 0, a, j, 0.0) - ref) <= tol * max(1.0, abs(ref)):
                return False
            ref = goal[a, j]
            if not abs(_deriv(coeffs, M - 1, a, j, dt[M - 1]) - ref) <= tol * max(1.0, abs(ref)):
                return False
            for i in range(M - 1):
                ref = _deriv(coeffs, i + 1, a, j, 0.0)
                if not abs(_deriv(coeffs, i, a, j, dt[i]) - ref) <= tol * max(1.0, abs(ref)):
                    return False
    p = np.empty(3)
    for i in range(M):
        for k in range(n_res):
            t = (k / (n_res - 1)) * dt[i]
            for a in range(3):
                p[a] = _deriv(coeffs, i, a, 0, t)
            for f in range(hoff[i], hoff[i + 1]):
                if H[f, 0] * p[0] + H[f, 1] * p[1] + H[f, 2] * p[2] - H[f, 3] > tol:
                    return False
            for j in range(1, 4):
                for a in range(3):
                    if not abs(_deriv(coeffs, i, a, j, t)) <= lims[j - 1] * (1.0 + tol):
                        return False
    return True


@nb.njit(**NJIT_OPTIONS)
def _assemble(H, hoff, dt, start, goal, s, n_res, lims, S, W, U):
    """The rows of Problem 2 on the interior joint states x (see fixed_time_qp).

    Returns G, g0 (energy ||G x + g0||^2), blk (na, 6s): row r's coefficients on the columns of joints
    piece[r] and piece[r]+1 (zeros where a joint is a fixed boundary state), piece (na,), lo, hi (the
    boundary constants moved into the bounds) and const_rows (rows with no free variable).
    Row order per piece: v, a, j samples (axis-major), then corridor faces (sample-major).
    """
    M = dt.shape[0]
    D = 2 * s
    nv = 3 * s * (M - 1)
    na = 0
    for i in range(M):
        for d in range(1, 4):
            t0 = 1 if (i > 0 and d < s) else 0
            na += 3 * (n_res - t0)
        na += n_res * (hoff[i + 1] - hoff[i])
    blk = np.zeros((na, 6 * s))
    piece = np.empty(na, dtype=np.int64)
    lo = np.empty(na)
    hi = np.empty(na)
    const = np.zeros(na)
    G = np.zeros((3 * s * M, nv))
    g0 = np.zeros(3 * s * M)
    C = np.zeros((3, D))  # one row's coefficients on the normalized end states [left 0..s-1, right 0..s-1] per axis
    row = np.zeros(6 * s)
    r = 0

    def place(C, i, out, pwr, start, goal, s, M, S, axis):
        """Move C onto the free joints (out, 6s columns, zero on entry unless axis < 0) and return the constant of
        the fixed ones. axis >= 0: only that axis of C is non-zero (the others would add exact zeros)."""
        cst = 0.0
        for side in range(2):
            joint = i + side
            for a in range(3):
                if axis >= 0 and a != axis:
                    continue
                for j in range(s):
                    v = C[a, side * s + j] * pwr[j]
                    if joint == 0:
                        cst += v * start[a, j]
                        out[side * 3 * s + a * s + j] = 0.0
                    elif joint == M:
                        cst += v * goal[a, j]
                        out[side * 3 * s + a * s + j] = 0.0
                    else:
                        out[side * 3 * s + a * s + j] = v * S[j]
        return cst

    pwr = np.empty(s)
    for i in range(M):
        for j in range(s):
            pwr[j] = dt[i] ** j
        # energy rows: sqrt(dt^(1-2s)) U on each axis
        sc = np.sqrt(dt[i] ** (1 - 2 * s))
        for a in range(3):
            for rr in range(s):
                C[:, :] = 0.0
                for k in range(D):
                    C[a, k] = sc * U[rr, k]
                cst = place(C, i, row, pwr, start, goal, s, M, S, -1)
                g_row = 3 * s * i + a * s + rr
                g0[g_row] = cst
                for side in range(2):
                    joint = i + side
                    if 0 < joint < M:
                        c0 = (joint - 1) * 3 * s
                        for q in range(3 * s):
                            G[g_row, c0 + q] = row[side * 3 * s + q]
        # derivative rows, divided by their limit
        for d in range(1, 4):
            t0 = 1 if (i > 0 and d < s) else 0
            f = dt[i] ** (-d) / lims[d - 1]
            for a in range(3):
                for t in range(t0, n_res):
                    for k in range(D):
                        C[a, k] = W[d, t, k] * f
                    const[r] = place(C, i, blk[r], pwr, start, goal, s, M, S, a)
                    piece[r] = i
                    lo[r] = -1.0
                    hi[r] = 1.0
                    r += 1
        # corridor faces, in metres
        for t in range(n_res):
            for fc in range(hoff[i], hoff[i + 1]):
                for a in range(3):
                    for k in range(D):
                        C[a, k] = H[fc, a] * W[0, t, k]
                const[r] = place(C, i, blk[r], pwr, start, goal, s, M, S, -1)
                piece[r] = i
                lo[r] = -np.inf
                hi[r] = H[fc, 3]
                r += 1
    const_rows = np.empty(na, dtype=np.bool_)
    for q in range(na):
        lo[q] -= const[q]
        hi[q] -= const[q]
        nz = False
        for k in range(6 * s):
            if blk[q, k] != 0.0:
                nz = True
                break
        const_rows[q] = not nz
    return G, g0, blk, piece, lo, hi, const_rows


@nb.njit(**NJIT_OPTIONS)
def _row_dot(blk, piece, q, X, col, s, M):
    """Row q of A times column `col` of X (nv, ncol)."""
    i = piece[q]
    v = 0.0
    for side in range(2):
        joint = i + side
        if 0 < joint < M:
            c0 = (joint - 1) * 3 * s
            for k in range(3 * s):
                v += blk[q, side * 3 * s + k] * X[c0 + k, col]
    return v


@nb.njit(**NJIT_OPTIONS)
def _slack(blk, piece, x, lo, hi, s):
    """min(A x - lo, hi - A x) per row."""
    M = (x.shape[0] // (3 * s)) + 1
    X = x.reshape((x.shape[0], 1))
    out = np.empty(blk.shape[0])
    for q in range(blk.shape[0]):
        v = _row_dot(blk, piece, q, X, 0, s, M)
        out[q] = min(v - lo[q], hi[q] - v)
    return out


@nb.njit(**NJIT_OPTIONS)
def _rows_times(blk, piece, idx, X, s):
    """A[idx] @ X."""
    M = (X.shape[0] // (3 * s)) + 1
    out = np.empty((idx.shape[0], X.shape[1]))
    for n in range(idx.shape[0]):
        for col in range(X.shape[1]):
            out[n, col] = _row_dot(blk, piece, idx[n], X, col, s, M)
    return out
