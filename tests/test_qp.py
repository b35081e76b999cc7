"""The fixed-time QP (Problem 2, pipeline.qp): feasible, optimal at the given durations, honest about infeasibility."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

import corridor_cases as cc
from allocgen.pipeline import labels as L
from allocgen.pipeline.config import LabelConfig
from allocgen.pipeline.qp import OSQPSettings, QPProblem, fixed_time_qp
from allocgen.pipeline.records import Label

P = np.polynomial.polynomial
JERK = LabelConfig()
SNAP = LabelConfig(order="snap")


def _qp(cfg: LabelConfig, case: cc.Case, dt: np.ndarray, warm=None, n_res: int | None = None, **kw):
    pb = QPProblem.of(case.hpolys, case.start, case.goal, dt, cfg.kappa, cfg.v_max, cfg.a_max, cfg.j_max,
                      n_res or cfg.n_res)
    return fixed_time_qp(pb, warm=warm, settings=OSQPSettings(**kw))


def _violations(cfg: LabelConfig, case: cc.Case, dt: np.ndarray, coeffs: np.ndarray, n_res: int) -> dict[str, float]:
    """Worst violation of each constraint family at the samples, computed with numpy.polynomial only."""
    k, M = cfg.kappa, len(case.hpolys)
    out = {"corridor": -np.inf, "v": -np.inf, "a": -np.inf, "j": -np.inf, "boundary": 0.0, "continuity": 0.0}

    def state(i: int, t: float) -> np.ndarray:
        return np.array([[P.polyval(t, P.polyder(coeffs[i, a], j)) for j in range(k)] for a in range(3)])

    out["boundary"] = max(np.abs(state(0, 0.0) - case.start).max(), np.abs(state(M - 1, dt[-1]) - case.goal).max())
    for i in range(M - 1):
        out["continuity"] = max(out["continuity"], np.abs(state(i, dt[i]) - state(i + 1, 0.0)).max())
    for i in range(M):
        t = np.linspace(0.0, dt[i], n_res)
        pos = np.array([P.polyval(t, coeffs[i, a]) for a in range(3)])  # (3, n)
        H = case.hpolys[i]
        out["corridor"] = max(out["corridor"], float((H[:, :3] @ pos - H[:, 3:4]).max()))
        for name, j, lim in (("v", 1, cfg.v_max), ("a", 2, cfg.a_max), ("j", 3, cfg.j_max)):
            d = np.array([P.polyval(t, P.polyder(coeffs[i, a], j)) for a in range(3)])
            out[name] = max(out[name], float(np.abs(d).max() / lim - 1.0))
    return out


def _effort(cfg: LabelConfig, dt: np.ndarray, coeffs: np.ndarray) -> float:
    """integral ||sigma^(kappa)||^2 by exact polynomial integration."""
    e = 0.0
    for i in range(len(dt)):
        for a in range(3):
            d = P.polyder(coeffs[i, a], cfg.kappa)
            e += P.polyval(dt[i], P.polyint(P.polymul(d, d)))
    return float(e)


def _assert_feasible_solution(cfg, case, dt, r, n_res):
    assert r.feasible, r.status
    assert r.coeffs.shape == (len(case.hpolys), 3, 2 * cfg.kappa)
    v = _violations(cfg, case, dt, r.coeffs, n_res)
    assert v["corridor"] <= 1e-3 and v["v"] <= 1e-3 and v["a"] <= 1e-3 and v["j"] <= 1e-3, v
    # equalities hold by construction of the Hermite form, far inside the check's 1e-3
    assert v["boundary"] <= 1e-7 and v["continuity"] <= 1e-6, v
    assert r.effort == pytest.approx(_effort(cfg, dt, r.coeffs), rel=1e-7, abs=1e-9)


CASES = [(JERK, cc.zigzag(3, 4)), (JERK, cc.straight(3)), (JERK, cc.slanted_chain(3, 1)), (SNAP, cc.l_shape(4)),
         (SNAP, cc.zigzag(4, 3))]


@pytest.mark.parametrize("cfg,case", CASES, ids=[f"{c.order}-{k.name}" for c, k in CASES])
def test_solution_feasible_and_no_worse_than_label(cfg, case):
    lab = L.label_corridor(cfg, case.hpolys, case.start, case.goal)
    assert isinstance(lab, Label)
    r = _qp(cfg, case, lab.ref_times, warm=lab.coeffs)
    _assert_feasible_solution(cfg, case, lab.ref_times, r, cfg.n_res)
    # the label satisfies (tightened) constraints at the same durations: the QP optimum can only be lower
    assert r.effort <= lab.control_effort * (1 + 2e-3) + 1e-6
    # the warm start only starts the solver: the optimum does not depend on it
    cold = _qp(cfg, case, lab.ref_times)
    assert cold.feasible and cold.effort == pytest.approx(r.effort, rel=1e-3)


def test_short_pieces_stay_feasible():
    """Allocations with pieces of a few ms (badly conditioned for a coefficient-space QP) are still solved."""
    rng = np.random.default_rng(12345)  # the corridors of tests/bench/bench_labels.py
    n_short = n_ok = 0
    for k in range(48):
        case = cc.random_chain(rng, nonrest=(k % 4 == 0), extra_faces=(8 if k % 2 else 0))
        lab = L.label_corridor(JERK, case.hpolys, case.start, case.goal)
        if not isinstance(lab, Label) or lab.ref_times.min() > 0.05:
            continue
        n_short += 1
        r = _qp(JERK, case, lab.ref_times, warm=lab.coeffs)
        _assert_feasible_solution(JERK, case, lab.ref_times, r, JERK.n_res)
        assert r.effort <= lab.control_effort * (1 + 2e-3) + 1e-6
        n_ok += 1
    assert n_short >= 4 and n_ok == n_short


def _slsqp_reference(cfg, case, dt, n_res):
    """The same problem in coefficient space with explicit equality constraints, solved by SLSQP (independent)."""
    s, M = cfg.kappa, len(case.hpolys)
    D = 2 * s
    k = np.arange(D)

    def deriv_row(t, j):
        f = np.array([np.prod(np.arange(p - j + 1, p + 1)) if p >= j else 0.0 for p in k])
        return f * np.where(k >= j, t ** np.maximum(k - j, 0), 0.0)

    def unpack(c):
        return c.reshape(M, 3, D)

    eq_rows, eq_rhs = [], []
    for a in range(3):
        for j in range(s):
            r0 = np.zeros((M, 3, D)); r0[0, a] = deriv_row(0.0, j)
            eq_rows.append(r0.ravel()); eq_rhs.append(case.start[a, j])
            r1 = np.zeros((M, 3, D)); r1[-1, a] = deriv_row(dt[-1], j)
            eq_rows.append(r1.ravel()); eq_rhs.append(case.goal[a, j])
            for i in range(M - 1):
                rc = np.zeros((M, 3, D)); rc[i, a] = deriv_row(dt[i], j); rc[i + 1, a] = -deriv_row(0.0, j)
                eq_rows.append(rc.ravel()); eq_rhs.append(0.0)
    in_rows, in_rhs = [], []
    for i in range(M):
        for t in np.linspace(0.0, dt[i], n_res):
            for f in case.hpolys[i]:
                r = np.zeros((M, 3, D)); r[i] = f[:3, None] * deriv_row(t, 0)[None, :]
                in_rows.append(r.ravel()); in_rhs.append(f[3])
            for j, lim in ((1, cfg.v_max), (2, cfg.a_max), (3, cfg.j_max)):
                for a in range(3):
                    for sg in (1.0, -1.0):
                        r = np.zeros((M, 3, D)); r[i, a] = sg * deriv_row(t, j) / lim
                        in_rows.append(r.ravel()); in_rhs.append(1.0)
    Aeq, beq, G, h = np.array(eq_rows), np.array(eq_rhs), np.array(in_rows), np.array(in_rhs)
    Qb = np.zeros((M * 3 * D, M * 3 * D))
    for i in range(M):
        for a in range(3):
            o = (i * 3 + a) * D
            for p in range(s, D):
                for q in range(s, D):
                    fp = np.prod(np.arange(p - s + 1, p + 1)); fq = np.prod(np.arange(q - s + 1, q + 1))
                    e = p + q - 2 * s + 1
                    Qb[o + p, o + q] = fp * fq * dt[i] ** e / e
    c0 = np.linalg.lstsq(Aeq, beq, rcond=None)[0]
    res = minimize(lambda c: c @ Qb @ c, c0, jac=lambda c: 2 * Qb @ c, method="SLSQP",
                   constraints=[{"type": "eq", "fun": lambda c: Aeq @ c - beq, "jac": lambda c: Aeq},
                                {"type": "ineq", "fun": lambda c: h - G @ c, "jac": lambda c: -G}],
                   options={"maxiter": 500, "ftol": 1e-12})
    assert res.success, res.message
    return float(res.fun), unpack(res.x)


def test_optimum_matches_independent_solver_when_limits_bind():
    """Two pieces of a straight tube flown fast enough that v/a limits bind: same optimum as SLSQP on the
    coefficient-space formulation (a different parametrization and a different solver)."""
    case = cc.straight(3, length=12.0, n=2)
    dt = np.array([2.5, 2.5])  # 2.4 s each is infeasible (both formulations agree)
    n_res = 10
    r = _qp(JERK, case, dt, n_res=n_res)
    _assert_feasible_solution(JERK, case, dt, r, n_res)
    ref, ref_coeffs = _slsqp_reference(JERK, case, dt, n_res)
    v = _violations(JERK, case, dt, ref_coeffs, n_res)
    assert max(v["v"], v["a"], v["j"]) > -1e-3  # some limit is active at the optimum: a constrained case
    assert r.effort == pytest.approx(ref, rel=2e-3)
    # the unconstrained minimum (limits lifted) is strictly lower: the constraints matter here
    free = fixed_time_qp(QPProblem.of(case.hpolys, case.start, case.goal, dt, 3, 1e3, 1e3, 1e3, n_res))
    assert free.feasible and free.effort < 0.98 * r.effort


def test_infeasible_allocation_reported():
    case = cc.l_shape(3)
    lab = L.label_corridor(JERK, case.hpolys, case.start, case.goal)
    # ~10 m in a tenth of the label's time: needs far more than v_max
    r = _qp(JERK, case, lab.ref_times * 0.1, warm=lab.coeffs)
    assert not r.feasible and r.coeffs is None and np.isnan(r.effort)
    assert r.status in {"primal infeasible", "primal infeasible inaccurate", "max_rounds"}, r.status
    # bad durations and a start outside polytope 0 are reported without a solve
    assert _qp(JERK, case, np.array([1.0, 0.0])).status == "bad_durations"
    outside = cc.Case("out", case.hpolys, cc.rest_state([9.0, 9.0, 9.0], 3), case.goal)
    assert _qp(JERK, outside, lab.ref_times).status == "boundary_infeasible"


def test_single_piece_is_the_boundary_hermite_piece():
    """M = 1 has no free variable: the piece interpolating the two boundary states, feasible iff it fits."""
    case = cc.Case("one", [cc.box([-1, -1, -1], [4, 1, 1])], cc.rest_state([0, 0, 0], 3), cc.rest_state([3, 0, 0], 3))
    r = _qp(JERK, case, np.array([3.0]))
    _assert_feasible_solution(JERK, case, np.array([3.0]), r, JERK.n_res)
    # rest-to-rest minimum jerk: x(t) = 3 (10 u^3 - 15 u^4 + 6 u^5), u = t / 3
    np.testing.assert_allclose(r.coeffs[0, 0], 3.0 * np.array([0, 0, 0, 10, -15, 6]) / 3.0 ** np.arange(6), atol=1e-9)
    assert not _qp(JERK, case, np.array([0.5])).feasible  # 3 m in 0.5 s breaks v_max = 4


def test_post_check_rejects_each_violation():
    """The acceptance check itself: a solved QP passes, and each kind of broken solution fails it."""
    from allocgen.pipeline.qp import _post_check

    case = cc.zigzag(3, 3)
    lab = L.label_corridor(JERK, case.hpolys, case.start, case.goal)
    r = _qp(JERK, case, lab.ref_times, warm=lab.coeffs)
    lims = [JERK.v_max, JERK.a_max, JERK.j_max]
    args = (case.hpolys, case.start, case.goal, lab.ref_times)
    assert _post_check(*args, r.coeffs, 3, lims, JERK.n_res)
    jump = r.coeffs.copy()
    jump[1, 0, 0] += 0.01  # position jump at the first joint
    assert not _post_check(*args, jump, 3, lims, JERK.n_res)
    assert not _post_check(*args, r.coeffs, 3, [0.5 * JERK.v_max, *lims[1:]], JERK.n_res)
    assert not _post_check(*args, r.coeffs, 3, [lims[0], lims[1], 0.3 * JERK.j_max], JERK.n_res)
    low = [h.copy() for h in case.hpolys]
    low[1][low[1][:, 2] > 0.5, 3] = -0.5  # ceiling of polytope 1 lowered from z = 1 to z = -0.5 (path at z = 0)
    assert not _post_check(low, case.start, case.goal, lab.ref_times, r.coeffs, 3, lims, JERK.n_res)


def test_osqp_driven_directly_computes_what_the_python_interface_computes():
    """qp drives OSQP's C solver without the Python interface's scipy.sparse conversions: on random problems of
    the QP's shape (P = I, dense-ish rows, infinite bounds), with and without a warm start, it returns the
    bit-identical iterate, duals and iteration count of osqp.OSQP.setup / solve, and its CSC is scipy's."""
    import osqp
    import scipy.sparse as sp

    from allocgen.pipeline.qp import OSQPSettings, _dense_to_csc, _identity_csc, _osqp_setup

    rng = np.random.default_rng(4)
    opts = OSQPSettings().options()
    for trial in range(12):
        nv, m = int(rng.integers(6, 40)), int(rng.integers(1, 30))
        A = rng.normal(size=(m, nv))
        A[rng.random(A.shape) < 0.4] = 0.0
        A[:, int(rng.integers(nv))] = 0.0  # an empty column
        center = rng.normal(size=m) * 2.0
        l, u = center - rng.uniform(0.1, 1.0, m), center + rng.uniform(0.1, 1.0, m)
        l[rng.random(m) < 0.3] = -np.inf
        csc, ref_csc = _dense_to_csc(A), sp.csc_matrix(A)
        assert np.array_equal(csc.data, ref_csc.data) and np.array_equal(csc.indices, ref_csc.indices)
        assert np.array_equal(csc.indptr, ref_csc.indptr) and csc.shape == ref_csc.shape
        ref = osqp.OSQP(algebra="builtin")
        ref.setup(sp.identity(nv, format="csc"), np.zeros(nv), ref_csc, l, u, **opts)
        ours = _osqp_setup(_identity_csc(nv), np.zeros(nv), csc, l, u, opts)
        if trial % 2:
            x0, y0 = rng.normal(size=nv), rng.normal(size=m)
            ref.warm_start(x=x0, y=y0)
            ours.warm_start(x0, y0)
        r = ref.solve(raise_error=False)
        ours.solve()
        assert str(ours.info.status) == str(r.info.status) and ours.info.iter == r.info.iter
        assert np.array_equal(ours.solution.x, r.x) and np.array_equal(ours.solution.y, r.y)
    with pytest.raises(ValueError, match="unknown OSQP settings"):
        _osqp_setup(_identity_csc(2), np.zeros(2), _dense_to_csc(np.eye(2)), -np.ones(2), np.ones(2), {"rhoo": 1.0})


def test_formulate_solve_recover():
    """The three steps of fixed_time_qp: the formulation's rows hold at the solver's joint states (to OSQP's
    tolerance), and recovering them gives the polynomial fixed_time_qp returns, which meets every sample."""
    from allocgen.pipeline.qp import OSQPSettings, QPProblem, formulate, recover, solve

    case = cc.zigzag(3, 4)
    lab = L.label_corridor(JERK, case.hpolys, case.start, case.goal)
    pb = QPProblem.of(case.hpolys, case.start, case.goal, lab.ref_times, 3, JERK.v_max, JERK.a_max, JERK.j_max,
                      JERK.n_res)
    fm = formulate(pb)
    sol = solve(fm, lab.coeffs, OSQPSettings())
    assert sol.status == "solved" and sol.x.shape == (fm.nv,)
    assert fm.slack(sol.x).min() >= -1e-4
    r = recover(fm, sol)
    full = fixed_time_qp(pb, warm=lab.coeffs)
    assert r.feasible and np.array_equal(r.coeffs, full.coeffs) and r.effort == full.effort
    _assert_feasible_solution(JERK, case, lab.ref_times, r, JERK.n_res)
