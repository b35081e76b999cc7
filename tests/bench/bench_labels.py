"""Benchmark of the labels stage on random corridors of 3-5 pieces (run: python tests/bench/bench_labels.py [N]).

Prints per-corridor solve time (one core, after numba warm-up) for the optimizer path alone (initial
guess + L-BFGS + verification) and for the fixed-time QP, the verified fraction, the objective gap
against a tight re-solve, mean total time / control effort, and the qp_feasible fraction.
"""

from __future__ import annotations

import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import corridor_cases as cc  # noqa: E402
from pipeline import labels as L  # noqa: E402
from pipeline.config import LabelConfig  # noqa: E402
from pipeline.minco import control_energy, minco_coeffs  # noqa: E402
from pipeline.qp import fixed_time_qp  # noqa: E402
from pipeline.records import Label  # noqa: E402
from pipeline.trajopt import make_problem, optimize  # noqa: E402
from pipeline.verify import verify_trajectory  # noqa: E402


def _pct(x, ps=(50, 95)) -> str:
    x = np.asarray(x)
    return f"median {np.median(x):.3f} mean {x.mean():.3f} p95 {np.percentile(x, 95):.3f} max {x.max():.3f}"


def main(n: int = 200, order: str = "jerk", max_iterations: int | None = None, tolerance: float | None = None) -> None:
    cfg = LabelConfig(order=order)
    cfg = replace(cfg, max_iterations=max_iterations or cfg.max_iterations, tolerance=tolerance or cfg.tolerance)
    print(f"label config: {cfg}")
    kappa = cfg.kappa
    rng = np.random.default_rng(12345)
    cases = [cc.random_chain(rng, kappa=kappa, nonrest=(k % 4 == 0), extra_faces=(8 if k % 2 else 0)) for k in range(n)]
    warm = cc.l_shape(kappa)
    t0 = time.perf_counter()
    L.label_corridor(cfg, warm.hpolys, warm.start, warm.goal)
    print(f"first call (numba cache load / compile + warm-up): {time.perf_counter() - t0:.2f} s")

    # pass 1: optimizer path only (QP stubbed out) for timing
    real_qp = L.fixed_time_qp
    L.fixed_time_qp = lambda *a, **k: type("R", (), {"feasible": False, "effort": float("nan")})()
    t_opt, labels = [], []
    for c in cases:
        t0 = time.perf_counter()
        lab = L.label_corridor(cfg, c.hpolys, c.start, c.goal)
        t_opt.append(time.perf_counter() - t0)
        labels.append(lab)
    L.fixed_time_qp = real_qp

    reasons: dict[str, int] = {}
    t_qp, qp_ok, gaps, iters = [], 0, [], []
    ok = [(c, lab) for c, lab in zip(cases, labels) if isinstance(lab, Label)]
    for c, lab in zip(cases, labels):
        if isinstance(lab, str):
            reasons[lab] = reasons.get(lab, 0) + 1
    for c, lab in ok:
        iters.append(lab.iterations)
        assert verify_trajectory(c.hpolys, c.start, c.goal, lab.ref_times, lab.coeffs, kappa, cfg.v_max, cfg.a_max,
                                 cfg.j_max) is None
        t0 = time.perf_counter()
        r = fixed_time_qp(c.hpolys, c.start, c.goal, lab.ref_times, kappa, cfg.v_max, cfg.a_max, cfg.j_max,
                          cfg.n_res, warm=lab.coeffs)
        t_qp.append(time.perf_counter() - t0)
        qp_ok += r.feasible
        # tight re-solve: from the label and from two other initial allocations, 10x budget, tol 1e-12
        pb = make_problem(c.hpolys, c.start, c.goal, kappa, cfg.v_max, cfg.a_max, cfg.j_max, cfg.w_t, cfg.n_res,
                          L.MARGIN_POS, L.MARGIN_DYN, L.WEIGHTS)
        q0, T0 = L.initial_guess(cfg, c.hpolys, c.start, c.goal)
        best = lab.objective
        for qs, Ts in [_label_qT(lab), (q0, T0 * 0.6), (q0, T0 * 1.7)]:
            r1 = optimize(pb, qs, Ts, 10 * cfg.max_iterations, 1e-12)
            coef = minco_coeffs(c.start, c.goal, r1.q, r1.T, kappa)
            if verify_trajectory(c.hpolys, c.start, c.goal, r1.T, coef, kappa, cfg.v_max, cfg.a_max, cfg.j_max) is None:
                best = min(best, control_energy(coef, r1.T, kappa) + cfg.w_t * r1.T.sum())
        gaps.append((lab.objective - best) / best)
    t_opt_ms = np.array(t_opt) * 1e3
    t_ok_ms = np.array([t for t, lab in zip(t_opt, labels) if isinstance(lab, Label)]) * 1e3
    segs = np.array([len(c.hpolys) for c in cases])
    print(f"order {order}: {n} random corridors, pieces {segs.min()}-{segs.max()} (mean {segs.mean():.2f}), "
          f"faces per polytope 6 or 14")
    print(f"optimizer path (guess+L-BFGS+verify) ms, all : {_pct(t_opt_ms)}")
    print(f"optimizer path ms, labelled only             : {_pct(t_ok_ms)}")
    print(f"fixed-time QP (OSQP) ms                      : {_pct(np.array(t_qp) * 1e3)}")
    print(f"L-BFGS iterations                            : {_pct(iters)}")
    print(f"verified fraction: {len(ok) / n:.3f}   rejects: {reasons}")
    g = np.array(gaps) * 100
    print(f"objective gap vs tight re-solve [%]: {_pct(g)}   fraction < 0.5%: {(g < 0.5).mean():.3f}")
    print(f"mean total time {np.mean([lab.total_time for _, lab in ok]):.3f} s, mean control effort "
          f"{np.mean([lab.control_effort for _, lab in ok]):.3f}, mean objective {np.mean([lab.objective for _, lab in ok]):.3f}")
    print(f"qp_feasible fraction: {qp_ok / max(1, len(ok)):.3f}")


def _label_qT(lab: Label):
    """Waypoints of a label (end positions of pieces 0..M-2) and its durations."""
    P = np.polynomial.polynomial
    q = np.array([[P.polyval(T, lab.coeffs[i, a]) for a in range(3)] for i, T in enumerate(lab.ref_times[:-1])])
    return q.reshape(-1, 3), lab.ref_times.copy()


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("n", type=int, nargs="?", default=200, help="random corridors")
    ap.add_argument("order", nargs="?", default="jerk", choices=["jerk", "snap"])
    ap.add_argument("--max-iterations", type=int, default=None, help="label.max_iterations (default: the config's)")
    ap.add_argument("--tolerance", type=float, default=None, help="label.tolerance (default: the config's)")
    a = ap.parse_args()
    main(a.n, a.order, a.max_iterations, a.tolerance)
