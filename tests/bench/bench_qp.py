"""Benchmark of the fixed-time QP (Problem 2): the previous formulation vs pipeline.qp, same corridors, same run.

Run: python tests/bench/bench_qp.py [N] [orders]   (defaults: 200, "jerk,snap")

Corridors and durations are those of tests/bench/bench_labels.py: random_chain corridors of 3-5 pieces (rng
12345, non-rest boundary states every 4th, 8 extra faces every 2nd) labelled by pipeline.labels (optimizer
path; the QP inside label_corridor is skipped), then both QPs are solved at the label's durations with the
label's coefficients as warm start, interleaved case by case. Prints per order: median / mean / p95 / max
time, feasible fraction and statuses, mean and max |effort_new - effort_old| / effort_old where both are
feasible, how often effort_new <= the label's effort (+0.2 %), and the ratio of medians old / new.
`fixed_time_qp_baseline` below is a verbatim copy of pipeline.qp.fixed_time_qp before the rewrite.
"""

from __future__ import annotations

import sys
import time
from collections import Counter
from math import factorial
from pathlib import Path

import numpy as np
import osqp
import scipy.sparse as sp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import corridor_cases as cc  # noqa: E402
from allocgen.pipeline import labels as L  # noqa: E402
from allocgen.pipeline.config import LabelConfig  # noqa: E402
from allocgen.pipeline.qp import CHECK_TOL, QPProblem, QPResult, fixed_time_qp  # noqa: E402
from allocgen.pipeline.records import Label  # noqa: E402


# ---- baseline: the previous formulation (coefficients + equality rows, all sample rows, one OSQP solve) ----

def _b_fall(k: np.ndarray, j: int) -> np.ndarray:
    """k! / (k-j)! elementwise, 0 for k < j."""
    out = np.ones_like(k, dtype=np.float64)
    for m in range(j):
        out = out * (k - m)
    return np.where(k >= j, out, 0.0)


def _b_basis(tau: np.ndarray, D: int, j: int) -> np.ndarray:
    """(len(tau), D): d^j/dtau^j tau^k."""
    k = np.arange(D)
    e = np.maximum(k - j, 0)
    return _b_fall(k, j)[None, :] * tau[:, None] ** e[None, :]


def fixed_time_qp_baseline(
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
    Qhat = np.where((kk >= s) & (rr >= s), _b_fall(kk, s) * _b_fall(rr, s) / np.where(e > 0, e, 1), 0.0)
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
            bj = _b_basis(one, D, j)[0]
            add_row(col(M - 1, a) + k, bj, dt[M - 1] ** j * goal[a, j], dt[M - 1] ** j * goal[a, j])
    for i in range(M - 1):
        for a in range(3):
            for j in range(s):
                # (1/dt_i^j) d^j p_i(1) - (1/dt_{i+1}^j) j! chat_{i+1,j} = 0, scaled by dt_i^j
                bj = _b_basis(one, D, j)[0]
                ratio = (dt[i] / dt[i + 1]) ** j
                sc = 1.0
                add_row(np.concatenate([col(i, a) + k, [col(i + 1, a) + j]]),
                        np.concatenate([sc * bj, [-factorial(j) * ratio * sc]]), 0.0, 0.0)
    n_eq = r
    tau = np.linspace(0.0, 1.0, n_res)
    B = [_b_basis(tau, D, j) for j in range(4)]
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
    ok = _b_post_check(hpolys, start, goal, dt, coeffs, kappa, lims, n_res)
    return QPResult(ok, effort if ok else float("nan"), status, coeffs)


def _b_post_check(hpolys, start, goal, dt, coeffs, kappa, lims, n_res) -> bool:
    """Constraints of Problem 2 on the unscaled solution at the QP's samples."""
    s = kappa
    D = 2 * s
    M = len(hpolys)

    def derivs(i: int, t: np.ndarray, j: int) -> np.ndarray:  # (len(t), 3)
        return (_b_basis(t, D, j) @ coeffs[i].T)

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


# ---- harness ----

def _stats(ms: list[float]) -> str:
    x = np.asarray(ms)
    return f"median {np.median(x):7.2f} mean {x.mean():7.2f} p95 {np.percentile(x, 95):7.2f} max {x.max():7.2f}"


def _labelled(cfg: LabelConfig, n: int) -> list[tuple[cc.Case, Label]]:
    rng = np.random.default_rng(12345)
    kappa = cfg.kappa
    cases = [cc.random_chain(rng, kappa=kappa, nonrest=(k % 4 == 0), extra_faces=(8 if k % 2 else 0)) for k in range(n)]
    real = L.fixed_time_qp
    L.fixed_time_qp = lambda *a, **k: QPResult(False, float("nan"), "skipped", None)  # labels only, QPs below
    try:
        out = []
        for c in cases:
            lab = L.label_corridor(cfg, c.hpolys, c.start, c.goal)
            if isinstance(lab, Label):
                out.append((c, lab))
    finally:
        L.fixed_time_qp = real
    return out


def main(n: int = 200, orders: str = "jerk,snap") -> None:
    for order in orders.split(","):
        cfg = LabelConfig(order=order)
        data = _labelled(cfg, n)
        args = lambda c, lab: (c.hpolys, c.start, c.goal, lab.ref_times, cfg.kappa, cfg.v_max, cfg.a_max,  # noqa: E731
                               cfg.j_max, cfg.n_res)
        c0, l0 = data[0]
        fixed_time_qp(QPProblem.of(*args(c0, l0)), warm=l0.coeffs)  # warm-up (imports, caches)
        fixed_time_qp_baseline(*args(c0, l0), warm=l0.coeffs)
        t_old, t_new, st_old, st_new, rel, below = [], [], Counter(), Counter(), [], 0
        f_old = f_new = new_lower = closed = 0
        iters, rows = [], []
        for c, lab in data:
            t0 = time.perf_counter()
            ro = fixed_time_qp_baseline(*args(c, lab), warm=lab.coeffs)
            t1 = time.perf_counter()
            rn = fixed_time_qp(QPProblem.of(*args(c, lab)), warm=lab.coeffs)
            t2 = time.perf_counter()
            t_old.append((t1 - t0) * 1e3)
            t_new.append((t2 - t1) * 1e3)
            st_old[ro.status] += 1
            st_new[rn.status] += 1
            f_old += ro.feasible
            f_new += rn.feasible
            if ro.feasible and rn.feasible:
                rel.append(abs(rn.effort - ro.effort) / ro.effort)
                new_lower += rn.effort < ro.effort
            closed += rn.feasible and rn.rows == 0
            iters.append(rn.iterations)
            rows.append(rn.rows / max(1, rn.rows_total))
            if rn.feasible:
                below += rn.effort <= lab.control_effort * (1 + 2e-3) + 1e-6
        k = len(data)
        print(f"order {order}: {k} labelled corridors of {n}, pieces {min(len(c.hpolys) for c, _ in data)}-"
              f"{max(len(c.hpolys) for c, _ in data)}, min duration {min(lab.ref_times.min() for _, lab in data):.4f} s")
        print(f"  old QP ms: {_stats(t_old)}   feasible {f_old / k:.3f}  {dict(st_old)}")
        print(f"  new QP ms: {_stats(t_new)}   feasible {f_new / k:.3f}  {dict(st_new)}")
        r = np.asarray(rel)
        print(f"  |effort_new - effort_old| / effort_old over {len(r)} both-feasible: mean {r.mean():.2e} max {r.max():.2e}"
              f"   new lower in {new_lower}/{len(r)}   effort_new <= label effort (+0.2%): {below}/{f_new}")
        print(f"  new: OSQP iterations (all rounds) median {np.median(iters):.0f} p95 {np.percentile(iters, 95):.0f}"
              f" max {max(iters)}; rows given to OSQP {100 * np.mean(rows):.1f}% of all sample rows; "
              f"unconstrained optimum already feasible (no OSQP call) {closed}/{k}")
        print(f"  ratio of medians old/new: {np.median(t_old) / np.median(t_new):.1f}x   "
              f"ratio of means: {np.mean(t_old) / np.mean(t_new):.1f}x")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 200, sys.argv[2] if len(sys.argv) > 2 else "jerk,snap")
