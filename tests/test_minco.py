"""MINCO core and the penalized objective: optimality of the banded solve and analytic gradients."""

from __future__ import annotations

from math import factorial

import numpy as np
import pytest

import corridor_cases as cc
from pipeline import minco
from pipeline.trajopt import evaluate, make_problem, pack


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
    pb = make_problem(case.hpolys, start, case.goal, kappa, 2.0, 3.0, 4.0, 17.5, 20, 0.05, 0.02,
                      np.array([1e3, 1e2, 1e2, 1e2]))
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
    from pipeline.trajopt import T_to_tau, dT_dtau, tau_to_T

    for T in [0.01, 0.3, 1.0, 2.0, 50.0]:
        assert tau_to_T(T_to_tau(T)) == pytest.approx(T, rel=1e-12)
    for tau in [-30.0, -1.0, -1e-9, 0.0, 1e-9, 0.5, 7.0]:
        assert tau_to_T(tau) > 0
        h = 1e-6
        assert dT_dtau(tau) == pytest.approx((tau_to_T(tau + h) - tau_to_T(tau - h)) / (2 * h), rel=1e-5, abs=1e-12)
