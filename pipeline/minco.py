"""MINCO: the minimum-control piecewise polynomial for fixed waypoints and durations (Wang et al. 2022, T-RO).

For M pieces of degree 2*kappa-1 with the boundary states fixed, waypoint positions q_i and durations
T_i given, the optimum of  integral ||sigma^(kappa)||^2 dt  is the unique solution of a square banded
linear system A(T) c = b(q): boundary rows, waypoint rows and continuity up to derivative 2*kappa-2
(the optimality conditions of the energy). The system is stored as a band (rows ordered as in GCOPTER so
both bandwidths are 2*kappa) and solved in O(M) by a banded LU without pivoting, and the energy's gradients with
respect to q and T follow from one adjoint solve A^T G = dJ/dc.

Internal layout (numba kernels): coefficients `c` are (M*2kappa, 3), row 2kappa*i + k holds the
t^k coefficient of piece i for the three axes. Public helpers convert to the record layout
(M, 3, 2kappa) ascending powers.
"""

from __future__ import annotations

import numba as nb
import numpy as np

NJIT_OPTIONS = dict(cache=True, nogil=True, fastmath=False, error_model="numpy")


@nb.njit(**NJIT_OPTIONS)
def falling(p: int, j: int) -> float:
    """p! / (p-j)! (the factor of the j-th derivative of t^p); 0 when j > p."""
    if j > p:
        return 0.0
    r = 1.0
    for m in range(p - j + 1, p + 1):
        r *= m
    return r


@nb.njit(**NJIT_OPTIONS)
def dpow(p: int, j: int, t: float) -> float:
    """d^j/dt^j t^p at t: the one derivative basis of the optimizer and the QP (0 when j > p)."""
    if p >= j:
        return falling(p, j) * t ** (p - j)
    return 0.0


@nb.njit(**NJIT_OPTIONS)
def build_system(start: np.ndarray, goal: np.ndarray, q: np.ndarray, T: np.ndarray, kappa: int):
    """Band storage of the matrix A(T) and the right side b(q) (N x 3), N = 2 kappa M.

    Lower and upper bandwidth are both bw = 2 kappa; A[r, col] is stored at AB[r, col - r + bw] of AB (N, 2 bw + 1).
    """
    s = kappa
    D = 2 * s
    M = T.shape[0]
    N = D * M
    bw = D
    A = np.zeros((N, 2 * bw + 1))
    b = np.zeros((N, 3))
    for j in range(s):
        A[j, bw] = falling(j, j)
        for a in range(3):
            b[j, a] = start[a, j]
    for i in range(M - 1):
        r0 = s + D * i
        ci = D * i
        cn = D * (i + 1)
        t = T[i]
        # higher-derivative continuity rows (derivatives s .. 2s-2) first: keeps the bandwidth 2s
        for k in range(s - 1):
            j = s + k
            r = r0 + k
            for p in range(j, D):
                A[r, ci + p - r + bw] = dpow(p, j, t)
            A[r, cn + j - r + bw] = -falling(j, j)
        r = r0 + s - 1
        for p in range(D):
            A[r, ci + p - r + bw] = t**p
        for a in range(3):
            b[r, a] = q[i, a]
        for j in range(s):
            r = r0 + s + j
            for p in range(j, D):
                A[r, ci + p - r + bw] = dpow(p, j, t)
            A[r, cn + j - r + bw] = -falling(j, j)
    ce = D * (M - 1)
    t = T[M - 1]
    for j in range(s):
        r = s + D * (M - 1) + j
        for p in range(j, D):
            A[r, ce + p - r + bw] = dpow(p, j, t)
        for a in range(3):
            b[r, a] = goal[a, j]
    return A, b


@nb.njit(**NJIT_OPTIONS)
def band_lu(A: np.ndarray, bw: int) -> None:
    """In-place LU factorization without pivoting of a band matrix (storage of `build_system`, bandwidths bw).

    Without pivoting L and U stay inside the band, so the factors overwrite it: O(N bw^2) work, O(N bw) memory.
    """
    N = A.shape[0]
    for k in range(N):
        iM = min(k + bw, N - 1)
        piv = A[k, bw]
        for i in range(k + 1, iM + 1):
            if A[i, k - i + bw] != 0.0:
                A[i, k - i + bw] /= piv
        jM = min(k + bw, N - 1)
        for j in range(k + 1, jM + 1):
            v = A[k, j - k + bw]
            if v != 0.0:
                for i in range(k + 1, iM + 1):
                    lik = A[i, k - i + bw]
                    if lik != 0.0:
                        A[i, j - i + bw] -= lik * v


@nb.njit(**NJIT_OPTIONS)
def band_solve(LU: np.ndarray, bw: int, b: np.ndarray) -> None:
    """Solve A x = b in place (b is N x 3) from band_lu factors."""
    N = LU.shape[0]
    for j in range(N):
        iM = min(j + bw, N - 1)
        for i in range(j + 1, iM + 1):
            l = LU[i, j - i + bw]
            if l != 0.0:
                for a in range(3):
                    b[i, a] -= l * b[j, a]
    for j in range(N - 1, -1, -1):
        d = LU[j, bw]
        for a in range(3):
            b[j, a] /= d
        iM = max(0, j - bw)
        for i in range(iM, j):
            u = LU[i, j - i + bw]
            if u != 0.0:
                for a in range(3):
                    b[i, a] -= u * b[j, a]


@nb.njit(**NJIT_OPTIONS)
def band_solve_adj(LU: np.ndarray, bw: int, b: np.ndarray) -> None:
    """Solve A^T x = b in place from band_lu factors (A^T = U^T L^T)."""
    N = LU.shape[0]
    for j in range(N):
        d = LU[j, bw]
        for a in range(3):
            b[j, a] /= d
        iM = min(j + bw, N - 1)
        for i in range(j + 1, iM + 1):
            u = LU[j, i - j + bw]
            if u != 0.0:
                for a in range(3):
                    b[i, a] -= u * b[j, a]
    for j in range(N - 1, -1, -1):
        iM = max(0, j - bw)
        for i in range(iM, j):
            l = LU[j, i - j + bw]
            if l != 0.0:
                for a in range(3):
                    b[i, a] -= l * b[j, a]


@nb.njit(**NJIT_OPTIONS)
def energy_and_partials(c: np.ndarray, T: np.ndarray, kappa: int, gc: np.ndarray, gT: np.ndarray) -> float:
    """Energy sum_i integral ||p_i^(kappa)||^2; adds dE/dc (explicit) into gc and dE/dT_i at fixed c into gT."""
    s = kappa
    D = 2 * s
    M = T.shape[0]
    E = 0.0
    for i in range(M):
        t = T[i]
        base = D * i
        for p in range(s, D):
            fp = falling(p, s)
            for r in range(s, D):
                e = p + r - 2 * s + 1
                qv = fp * falling(r, s) * t**e / e
                for a in range(3):
                    E += qv * c[base + p, a] * c[base + r, a]
                    gc[base + p, a] += 2.0 * qv * c[base + r, a]
        # dE_i/dT_i = ||p_i^(s)(T_i)||^2
        sq = 0.0
        for a in range(3):
            v = 0.0
            for p in range(s, D):
                v += dpow(p, s, t) * c[base + p, a]
            sq += v * v
        gT[i] += sq
    return E


@nb.njit(**NJIT_OPTIONS)
def deriv_at(c: np.ndarray, base: int, D: int, t: float, j: int, a: int) -> float:
    """j-th derivative at t of one axis of the piece whose coefficients start at row `base`."""
    v = 0.0
    for p in range(j, D):
        v += dpow(p, j, t) * c[base + p, a]
    return v


@nb.njit(**NJIT_OPTIONS)
def propagate(
    LU: np.ndarray, c: np.ndarray, T: np.ndarray, kappa: int, gc: np.ndarray, gq: np.ndarray, gT: np.ndarray
) -> None:
    """Turn dJ/dc (gc, destroyed) and explicit dJ/dT into total gradients w.r.t. waypoints q and T (adjoint)."""
    s = kappa
    D = 2 * s
    M = T.shape[0]
    band_solve_adj(LU, D, gc)  # gc := G with A^T G = dJ/dc
    # dJ/dT_i -= G^T (dA/dT_i) c ; rows of piece i evaluated at T_i
    for i in range(M - 1):
        r0 = s + D * i
        base = D * i
        t = T[i]
        acc = 0.0
        for k in range(s - 1):
            j = s + k
            for a in range(3):
                acc += gc[r0 + k, a] * deriv_at(c, base, D, t, j + 1, a)
        for a in range(3):
            acc += gc[r0 + s - 1, a] * deriv_at(c, base, D, t, 1, a)
        for j in range(s):
            for a in range(3):
                acc += gc[r0 + s + j, a] * deriv_at(c, base, D, t, j + 1, a)
        gT[i] -= acc
        for a in range(3):
            gq[i, a] += gc[r0 + s - 1, a]
    base = D * (M - 1)
    t = T[M - 1]
    acc = 0.0
    for j in range(s):
        for a in range(3):
            acc += gc[s + D * (M - 1) + j, a] * deriv_at(c, base, D, t, j + 1, a)
    gT[M - 1] -= acc


@nb.njit(**NJIT_OPTIONS)
def solve_coeffs(start: np.ndarray, goal: np.ndarray, q: np.ndarray, T: np.ndarray, kappa: int):
    """(LU factors, coefficients (N x 3)) of the minimum-control polynomial."""
    A, b = build_system(start, goal, q, T, kappa)
    band_lu(A, 2 * kappa)
    band_solve(A, 2 * kappa, b)
    return A, b


@nb.njit(**NJIT_OPTIONS)
def energy_grad_kernel(start: np.ndarray, goal: np.ndarray, q: np.ndarray, T: np.ndarray, kappa: int):
    """Energy of the MINCO polynomial and its total gradients w.r.t. q (M-1 x 3) and T (M,)."""
    LU, c = solve_coeffs(start, goal, q, T, kappa)
    gc = np.zeros_like(c)
    gT = np.zeros(T.shape[0])
    gq = np.zeros((T.shape[0] - 1, 3))
    E = energy_and_partials(c, T, kappa, gc, gT)
    propagate(LU, c, T, kappa, gc, gq, gT)
    return E, gq, gT


def to_record_layout(c: np.ndarray, kappa: int) -> np.ndarray:
    """(M*2kappa, 3) kernel layout -> (M, 3, 2kappa) record layout."""
    D = 2 * kappa
    return np.ascontiguousarray(c.reshape(-1, D, 3).transpose(0, 2, 1))


def minco_coeffs(start: np.ndarray, goal: np.ndarray, q: np.ndarray, T: np.ndarray, kappa: int) -> np.ndarray:
    """Coefficients (M, 3, 2kappa), ascending powers, of the minimum-control polynomial through waypoints q."""
    q = np.ascontiguousarray(np.asarray(q, dtype=np.float64).reshape(-1, 3))
    _, c = solve_coeffs(np.ascontiguousarray(start, dtype=np.float64), np.ascontiguousarray(goal, dtype=np.float64),
                        q, np.ascontiguousarray(T, dtype=np.float64), int(kappa))
    return to_record_layout(c, kappa)


def control_energy(coeffs: np.ndarray, T: np.ndarray, kappa: int) -> float:
    """integral ||sigma^(kappa)||^2 dt of a polynomial in record layout (M, 3, 2kappa)."""
    c = np.ascontiguousarray(np.asarray(coeffs, dtype=np.float64).transpose(0, 2, 1).reshape(-1, 3))
    T = np.ascontiguousarray(T, dtype=np.float64)
    return float(energy_and_partials(c, T, int(kappa), np.zeros_like(c), np.zeros(T.shape[0])))


def energy_grad(start: np.ndarray, goal: np.ndarray, q: np.ndarray, T: np.ndarray, kappa: int
                ) -> tuple[float, np.ndarray, np.ndarray]:
    """(E, dE/dq (M-1,3), dE/dT (M,)) of the MINCO polynomial, gradients by the adjoint method."""
    q = np.ascontiguousarray(np.asarray(q, dtype=np.float64).reshape(-1, 3))
    E, gq, gT = energy_grad_kernel(np.ascontiguousarray(start, dtype=np.float64),
                                   np.ascontiguousarray(goal, dtype=np.float64), q,
                                   np.ascontiguousarray(T, dtype=np.float64), int(kappa))
    return float(E), gq, gT
