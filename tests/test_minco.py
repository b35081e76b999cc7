"""MINCO core and the penalized objective: optimality of the banded solve and analytic gradients."""

from __future__ import annotations

from math import factorial

import numpy as np
import pytest

import corridor_cases as cc
from allocgen.pipeline import minco
from allocgen.pipeline.trajopt import evaluate, make_problem, pack


def _random_problem(rng: np.random.Generator, kappa: int, M: int):
    start = rng.normal(size=(3, kappa))
    goal = rng.normal(size=(3, kappa))
    q = rng.normal(size=(M - 1, 3)) * 3.0
    T = rng.uniform(0.4, 2.5, size=M)
    return start, goal, q, T


def _dense_min_energy(start, goal, q, T, kappa):
    """Reference: KKT of min sum c^T Q c s.t. boundary states, waypoint positions and continuity 0..kappa-1 only."""
    s, D, M = kappa, 2 * kappa, len(T)
    n = D * M
    Q = np.zeros((n, n))
    for i in range(M):
        for p in range(s, D):
            for r in range(s, D):
                e = p + r - 2 * s + 1
                Q[D * i + p, D * i + r] = (factorial(p) / factorial(p - s)) * (factorial(r) / factorial(r - s)) * T[i] ** e / e
    rows, rhs = [], []

    def drow(i, t, j):
        row = np.zeros(n)
        for p in range(j, D):
            row[D * i + p] = factorial(p) / factorial(p - j) * t ** (p - j)
        return row

    for j in range(s):
        rows.append(drow(0, 0.0, j))
        rhs.append(start[:, j])
        rows.append(drow(M - 1, T[-1], j))
        rhs.append(goal[:, j])
    for i in range(M - 1):
        rows.append(drow(i, T[i], 0))
        rhs.append(q[i])
        for j in range(s):
            rows.append(drow(i, T[i], j) - drow(i + 1, 0.0, j))
            rhs.append(np.zeros(3))
    A = np.array(rows)
    b = np.array(rhs)
    K = np.block([[2 * Q, A.T], [A, np.zeros((len(A), len(A)))]])
    sol = np.linalg.lstsq(K, np.concatenate([np.zeros((n, 3)), b]), rcond=None)[0]
    return sol[:n].reshape(M, D, 3).transpose(0, 2, 1)


@pytest.mark.parametrize("kappa", [3, 4])
@pytest.mark.parametrize("M", [1, 2, 5])
def test_minco_is_minimum_energy(kappa, M):
    rng = np.random.default_rng(10 * kappa + M)
    start, goal, q, T = _random_problem(rng, kappa, M)
    c = minco.minco_coeffs(start, goal, q, T, kappa)
    ref = _dense_min_energy(start, goal, q, T, kappa)
    scale = np.abs(ref).max()
    assert np.abs(c - ref).max() <= 1e-7 * scale
    # energy equals the quadratic form, and any feasible perturbation (a null-space direction) increases it
    E = minco.control_energy(c, T, kappa)
    assert E == pytest.approx(minco.energy_grad(start, goal, q, T, kappa)[0], rel=1e-10)
    assert E == pytest.approx(minco.control_energy(ref, T, kappa), rel=1e-8)


@pytest.mark.parametrize("kappa", [3, 4])
def test_system_is_stored_and_factored_as_a_band(kappa):
    """The MINCO matrix is kept as its band (N x (4 kappa + 1), O(M) memory), and the band holds all of A: expanded
    to N x N it is the dense matrix of the optimality conditions, its band LU reproduces it, and the solve matches
    a dense solve of that matrix."""
    rng = np.random.default_rng(40 + kappa)
    M = 60
    start, goal, q, T = _random_problem(rng, kappa, M)
    A, b = minco.build_system(start, goal, q, T, kappa)
    N, bw = 2 * kappa * M, 2 * kappa
    assert A.shape == (N, 2 * bw + 1)
    dense = np.zeros((N, N))
    for r in range(N):
        for off in range(2 * bw + 1):
            col = r + off - bw
            if 0 <= col < N:
                dense[r, col] = A[r, off]
            else:
                assert A[r, off] == 0.0
    LU = A.copy()
    minco.band_lu(LU, bw)
    L, U = np.eye(N), np.zeros((N, N))
    for r in range(N):
        for off in range(2 * bw + 1):
            col = r + off - bw
            if 0 <= col < N:
                (L if col < r else U)[r, col] = LU[r, off]
    assert np.allclose(L @ U, dense, rtol=0, atol=1e-9 * np.abs(dense).max())
    x = b.copy()
    minco.band_solve(LU, bw, x)
    ref = np.linalg.solve(dense, b)
    assert np.abs(x - ref).max() <= 1e-8 * np.abs(ref).max()


@pytest.mark.parametrize("kappa", [3, 4])
def test_minco_boundary_and_continuity(kappa):
    rng = np.random.default_rng(kappa)
    M = 4
    start, goal, q, T = _random_problem(rng, kappa, M)
    c = minco.minco_coeffs(start, goal, q, T, kappa)
    P = np.polynomial.polynomial

    def d(i, t, j):
        return np.array([P.polyval(t, P.polyder(c[i, a], j)) for a in range(3)])

    for j in range(kappa):
        assert np.allclose(d(0, 0.0, j), start[:, j], atol=1e-9)
        assert np.allclose(d(M - 1, T[-1], j), goal[:, j], atol=1e-8)
    for i in range(M - 1):
        assert np.allclose(d(i, T[i], 0), q[i], atol=1e-9)
        for j in range(2 * kappa - 1):  # optimality gives continuity up to 2 kappa - 2
            assert np.allclose(d(i, T[i], j), d(i + 1, 0.0, j), atol=1e-6 * (1 + np.abs(d(i, T[i], j)).max()))


@pytest.mark.parametrize("kappa", [3, 4])
def test_energy_gradient_finite_differences(kappa):
    rng = np.random.default_rng(100 + kappa)
    start, goal, q, T = _random_problem(rng, kappa, 4)
    E, gq, gT = minco.energy_grad(start, goal, q, T, kappa)
    h = 1e-6
    for i in range(q.shape[0]):
        for a in range(3):
            qp, qm = q.copy(), q.copy()
            qp[i, a] += h
            qm[i, a] -= h
            fd = (minco.energy_grad(start, goal, qp, T, kappa)[0] - minco.energy_grad(start, goal, qm, T, kappa)[0]) / (2 * h)
            assert gq[i, a] == pytest.approx(fd, rel=1e-5, abs=1e-6 * abs(E))
    for i in range(len(T)):
        Tp, Tm = T.copy(), T.copy()
        Tp[i] += h
        Tm[i] -= h
        fd = (minco.energy_grad(start, goal, q, Tp, kappa)[0] - minco.energy_grad(start, goal, q, Tm, kappa)[0]) / (2 * h)
        assert gT[i] == pytest.approx(fd, rel=1e-5, abs=1e-6 * abs(E))


@pytest.mark.parametrize("kappa", [3, 4])
def test_penalized_objective_gradient_finite_differences(kappa):
    """Full J (energy + time + all penalties active) against central differences at a violating point."""
    case = cc.zigzag(kappa, 4)
    start = case.start.copy()
    start[:, 1] = [3.5, 0.5, 0.0]  # fast start so velocity/acceleration penalties are active
    pb = make_problem(case.hpolys, start, case.goal, kappa=kappa, v_max=2.0, a_max=3.0, j_max=4.0, w_t=17.5,
                      n_samples=21, margin_pos=0.05, margin_dyn=0.02, weights=np.array([1e3, 1e2, 1e2, 1e2]))
    rng = np.random.default_rng(7)
    q = np.array([[2.8, 0.6, 0.3], [5.3, 1.0, -0.4], [7.8, 0.4, 0.2]]) + rng.normal(scale=0.3, size=(3, 3))
    T = np.array([0.9, 0.5, 0.7, 1.1])
    x = pack(q, T)
    f, g, parts = evaluate(pb, x)
    assert parts[2] > 1.0  # penalties really are active
    h = 1e-6
    fd = np.array([(evaluate(pb, x + h * e)[0] - evaluate(pb, x - h * e)[0]) / (2 * h) for e in np.eye(len(x))])
    assert np.allclose(g, fd, rtol=1e-4, atol=1e-6 * abs(f))


def test_tau_map_roundtrip_and_positive():
    from allocgen.pipeline.trajopt import T_to_tau, dT_dtau, tau_to_T

    for T in [0.01, 0.3, 1.0, 2.0, 50.0]:
        assert tau_to_T(T_to_tau(T)) == pytest.approx(T, rel=1e-12)
    for tau in [-30.0, -1.0, -1e-9, 0.0, 1e-9, 0.5, 7.0]:
        assert tau_to_T(tau) > 0
        h = 1e-6
        assert dT_dtau(tau) == pytest.approx((tau_to_T(tau + h) - tau_to_T(tau - h)) / (2 * h), rel=1e-5, abs=1e-12)


def _smoothed_l1_reference(x: np.ndarray, mu: float) -> np.ndarray:
    """The docstring's smoothed L1: 0 for x <= 0, (mu - x/2)(x/mu)^3 below mu, x - mu/2 above."""
    return np.where(x <= 0.0, 0.0, np.where(x < mu, (mu - 0.5 * x) * (x / mu) ** 3, x - 0.5 * mu))


@pytest.mark.parametrize("n_samples", [2, 5, 21])
def test_penalty_is_the_documented_smoothed_l1_at_n_samples_per_piece(n_samples):
    """P(x) is the sum, over n_samples points per piece (both ends included, trapezoid weights), of the smoothed
    L1 of face and per-axis limit violations, recomputed here from the record-layout polynomial with numpy."""
    kappa = 3
    case = cc.zigzag(kappa, 4)
    start = case.start.copy()
    start[:, 1] = [3.5, 0.5, 0.0]
    pb = make_problem(case.hpolys, start, case.goal, kappa=kappa, v_max=2.0, a_max=3.0, j_max=4.0, w_t=17.5,
                      n_samples=n_samples, margin_pos=0.05, margin_dyn=0.02, weights=np.array([1e3, 1e2, 2e2, 3e2]))
    q = np.array([[2.8, 0.6, 0.3], [5.3, 1.0, -0.4], [7.8, 0.4, 0.2]])
    T = np.array([0.9, 0.5, 0.7, 1.1])
    _, _, parts = evaluate(pb, pack(q, T))
    c = minco.minco_coeffs(start, case.goal, q, T, kappa)
    P_ = np.polynomial.polynomial
    n = n_samples - 1
    w = np.full(n_samples, 1.0 / n)
    w[[0, -1]] = 0.5 / n
    ref = 0.0
    for i, h in enumerate(pb.H[pb.hoff[k]:pb.hoff[k + 1]] for k in range(pb.M)):
        t = np.linspace(0.0, T[i], n_samples)
        pos = np.stack([P_.polyval(t, c[i, a]) for a in range(3)], axis=1)
        ref += pb.weights[0] * np.sum(w[:, None] * _smoothed_l1_reference(pos @ h[:, :3].T - h[:, 3], pb.mu[0]))
        for d in (1, 2, 3):
            der = np.stack([P_.polyval(t, P_.polyder(c[i, a], d)) for a in range(3)], axis=1)
            viol = der**2 / pb.lims[d - 1] ** 2 - 1.0
            ref += pb.weights[d] * np.sum(w[:, None] * _smoothed_l1_reference(viol, pb.mu[1]))
    assert ref > 1.0
    assert parts[2] == pytest.approx(ref, rel=1e-9)


def test_lbfgs_settings_are_the_record_s():
    """Every L-BFGS setting of LbfgsParams reaches the solver: changing any one changes the run."""
    from allocgen.pipeline import labels as L
    from allocgen.pipeline.config import LabelConfig
    from allocgen.pipeline.trajopt import Status, lbfgs_params, optimize

    cfg = LabelConfig()
    case = cc.random_chain(np.random.default_rng(3))
    pb = L.problem(cfg, case.hpolys, case.start, case.goal, L.WEIGHTS)
    q0, T0 = L.initial_guess(cfg, case.hpolys, case.start, case.goal)
    base_par = lbfgs_params(cfg.max_iterations, cfg.tolerance)
    base = optimize(pb, q0, T0, base_par)
    assert base.status is Status.CONVERGED
    changes = {"mem_size": 3, "past": 1, "delta": 1e-3, "g_epsilon": 1e-2, "max_linesearch": 1, "f_dec_coeff": 0.4,
               "s_curv_coeff": 0.2, "machine_prec": 1e-1, "cautious_factor": 1e3}
    for name, value in changes.items():
        r = optimize(pb, q0, T0, base_par._replace(**{name: value}))
        assert (r.f, r.iterations, r.evaluations) != (base.f, base.iterations, base.evaluations), name
    r = optimize(pb, q0, T0, base_par._replace(max_iterations=3))
    assert r.status is Status.MAX_ITERATIONS and r.iterations == 3
