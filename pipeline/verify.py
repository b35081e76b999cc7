"""Independent verification of a labelled trajectory (a code path separate from the optimizer).

Shares nothing with the optimizer (no MINCO system, no penalty samples). Every piece is checked against
every face of its polytope and the per-axis |v|, |a|, |j| limits over its whole interval; joints are
checked for continuity up to derivative kappa-1 and the ends against the boundary states. Returns None
when all pass, else the code of the first violation.

`verify_trajectory` is compiled (numba): each checked polynomial p on normalized time u in [0, 1] is
evaluated on a dense grid (any sample above its bound fails), and every grid interval [a, b] is then
certified by the interpolation bound  max p <= max(p(a), p(b)) + (b-a)^2/8 * max|p''|  (with max|p''|
bounded by the sum of |coefficients| of p'' on [0, 1]); an interval the bound cannot certify is bisected
(a midpoint above the bound fails) down to widths where the bound is below 1e-15 of the polynomial's
scale. So the check decides on the true maximum over the interval, as the numpy reference
`verify_trajectory_numpy` (grid plus the real roots of p' from companion matrices) does, at about 1/50
of its cost.
"""

from __future__ import annotations

import numba as nb
import numpy as np
from numpy.polynomial import polynomial as npoly

from allocgen.pipeline.minco import NJIT_OPTIONS

DERIV_CODES = {1: "verify_velocity", 2: "verify_acceleration", 3: "verify_jerk"}
# codes of the compiled kernel, by its return value
CODES = (None, "verify_boundary", "verify_continuity", "verify_corridor", "verify_velocity", "verify_acceleration",
         "verify_jerk")


def _der(c: np.ndarray, j: int) -> np.ndarray:
    """j-th derivative of ascending coefficient rows along the last axis, same length (zero padded)."""
    D = c.shape[-1]
    k = np.arange(j, D)
    f = np.ones(D - j)
    for m in range(j):
        f = f * (k - m)
    out = np.zeros_like(c)
    out[..., : D - j] = c[..., j:] * f
    return out


def _max_over_interval(C: np.ndarray, dt: float, n_dense: int) -> np.ndarray:
    """Row-wise max over [0, dt] (dt = 1 for time-normalized rows) of polynomials C (K, D) (ascending): a dense grid plus every critical point.

    Critical points are the real roots of each row's derivative, from batched companion-matrix eigenvalues,
    grouped by effective degree.
    """
    K, D = C.shape
    grid = np.linspace(0.0, dt, n_dense)
    out = (C @ npoly.polyvander(grid, D - 1).T).max(axis=1)
    dC = _der(C, 1)[:, :-1]  # (K, D-1)
    scale = np.abs(dC).max(axis=1, initial=0.0)
    nz = np.abs(dC) > 1e-12 * scale[:, None]
    deg = np.where(nz.any(axis=1), dC.shape[1] - 1 - np.argmax(nz[:, ::-1], axis=1), 0)
    for d in np.unique(deg):
        if d < 1:
            continue
        rows = np.nonzero(deg == d)[0]
        lead = dC[rows, d]
        comp = np.zeros((len(rows), d, d))
        if d > 1:
            comp[:, np.arange(1, d), np.arange(d - 1)] = 1.0
        comp[:, :, d - 1] = -dC[rows, :d] / lead[:, None]
        r = np.linalg.eigvals(comp)  # (len(rows), d)
        real = np.abs(r.imag) <= 1e-7 * np.maximum(1.0, np.abs(r.real))
        t = np.clip(r.real, 0.0, dt)
        vals = npoly.polyval(t.T, C[rows].T, tensor=False).T  # (len(rows), d)
        inside = real & (r.real >= 0.0) & (r.real <= dt)
        vals = np.where(inside, vals, -np.inf)
        out[rows] = np.maximum(out[rows], vals.max(axis=1))
    return out


def _input_code(M: int, coeffs: np.ndarray, ref_times: np.ndarray, kappa: int) -> str | None:
    """The reason code of malformed verifier input (shapes, non-finite values, durations), or None."""
    if coeffs.shape != (M, 3, 2 * kappa) or ref_times.shape != (M,):
        return "verify_shape"
    if not (np.all(np.isfinite(coeffs)) and np.all(np.isfinite(ref_times))):
        return "verify_nan"
    if np.any(ref_times <= 0.0):
        return "verify_times"
    return None


def verify_trajectory_numpy(
    hpolys: list[np.ndarray], start: np.ndarray, goal: np.ndarray, ref_times: np.ndarray, coeffs: np.ndarray,
    kappa: int, v_max: float, a_max: float, j_max: float, tol: float = 1e-3, n_dense: int = 200,
) -> str | None:
    """Reference implementation (numpy only) of `verify_trajectory`: same checks, same codes.

    tol: absolute for positions [m] (corridor, continuity and boundary of position), relative for the
    derivative limits; continuity/boundary of derivative j use tol * max(1, |value|).
    """
    M = len(hpolys)
    coeffs = np.asarray(coeffs, dtype=np.float64)
    ref_times = np.asarray(ref_times, dtype=np.float64)
    bad = _input_code(M, coeffs, ref_times, kappa)
    if bad is not None:
        return bad

    def state(i: int, t: float) -> np.ndarray:
        """(3, kappa) derivatives 0..kappa-1 of piece i at t."""
        out = np.empty((3, kappa))
        for j in range(kappa):
            out[:, j] = npoly.polyval(t, _der(coeffs[i], j).T)
        return out

    def close(x: np.ndarray, y: np.ndarray) -> bool:
        return bool(np.all(np.abs(x - y) <= tol * np.maximum(1.0, np.abs(y))))

    if not close(state(0, 0.0), np.asarray(start, dtype=np.float64)):
        return "verify_boundary"
    if not close(state(M - 1, float(ref_times[-1])), np.asarray(goal, dtype=np.float64)):
        return "verify_boundary"
    for i in range(M - 1):
        if not close(state(i, float(ref_times[i])), state(i + 1, 0.0)):
            return "verify_continuity"

    # all checks of all pieces as rows of polynomials in normalized time u = t / dt_i in [0, 1]
    limits = (v_max, a_max, j_max)
    D = 2 * kappa
    rows, bounds, codes = [], [], []
    for i in range(M):
        dt = float(ref_times[i])
        H = np.asarray(hpolys[i], dtype=np.float64)
        c = coeffs[i]  # (3, D)
        faces = H[:, :3] @ c
        faces[:, 0] -= H[:, 3]
        checks = [faces]
        bounds.append(np.full(len(H), tol))
        codes += ["verify_corridor"] * len(H)
        for j in (1, 2, 3):
            dj = _der(c, j)
            checks += [dj, -dj]
            bounds.append(np.full(6, limits[j - 1] * (1.0 + tol)))
            codes += [DERIV_CODES[j]] * 6
        rows.append(np.concatenate(checks) * dt ** np.arange(D)[None, :])
    bad = _max_over_interval(np.concatenate(rows), 1.0, n_dense) > np.concatenate(bounds)
    if bad.any():
        return codes[int(np.argmax(bad))]
    return None


@nb.njit(**NJIT_OPTIONS)
def _horner(p: np.ndarray, n: int, u: float) -> float:
    v = 0.0
    for k in range(n - 1, -1, -1):
        v = v * u + p[k]
    return v


@nb.njit(**NJIT_OPTIONS)
def _exceeds(p: np.ndarray, n: int, bound: float, n_dense: int) -> bool:
    """True when the polynomial p[:n] (ascending, on u in [0, 1]) exceeds `bound` somewhere in [0, 1]."""
    L2 = 0.0  # max |p''| on [0, 1] <= sum k (k-1) |p_k|
    scale = 0.0
    for k in range(n):
        L2 += k * (k - 1) * abs(p[k])
        scale += abs(p[k])
    floor = 1e-15 * max(scale, abs(bound), 1e-300)
    h = 1.0 / (n_dense - 1)
    prev = _horner(p, n, 0.0)
    if prev > bound:
        return True
    # explicit stack of intervals to bisect: (a, b, p(a), p(b))
    stack = np.empty((64, 4))
    for k in range(1, n_dense):
        b = k * h if k < n_dense - 1 else 1.0
        cur = _horner(p, n, b)
        if cur > bound:
            return True
        a = b - h if k < n_dense - 1 else (n_dense - 2) * h
        if max(prev, cur) + 0.125 * h * h * L2 > bound:
            top = 0
            stack[0, 0], stack[0, 1], stack[0, 2], stack[0, 3] = a, b, prev, cur
            top = 1
            while top > 0:
                top -= 1
                lo, hi, plo, phi = stack[top, 0], stack[top, 1], stack[top, 2], stack[top, 3]
                w = hi - lo
                slack = 0.125 * w * w * L2
                if max(plo, phi) + slack <= bound or slack <= floor or top >= 62:
                    continue
                mid = 0.5 * (lo + hi)
                pm = _horner(p, n, mid)
                if pm > bound:
                    return True
                stack[top, 0], stack[top, 1], stack[top, 2], stack[top, 3] = lo, mid, plo, pm
                stack[top + 1, 0], stack[top + 1, 1], stack[top + 1, 2], stack[top + 1, 3] = mid, hi, pm, phi
                top += 2
        prev = cur
    return False


@nb.njit(**NJIT_OPTIONS)
def _state_close(coeffs: np.ndarray, i: int, t: float, kappa: int, ref: np.ndarray, tol: float) -> bool:
    """Derivatives 0..kappa-1 of piece i at time t within tol * max(1, |ref|) of ref (3, kappa)."""
    s = _piece_state(coeffs, i, t, kappa)
    for a in range(3):
        for j in range(kappa):
            if not abs(s[a, j] - ref[a, j]) <= tol * max(1.0, abs(ref[a, j])):
                return False
    return True


@nb.njit(**NJIT_OPTIONS)
def _piece_state(coeffs: np.ndarray, i: int, t: float, kappa: int) -> np.ndarray:
    D = coeffs.shape[2]
    out = np.empty((3, kappa))
    for a in range(3):
        for j in range(kappa):
            v = 0.0
            for k in range(D - 1, j - 1, -1):
                f = 1.0
                for m in range(j):
                    f *= k - m
                v = v * t + f * coeffs[i, a, k]
            out[a, j] = v
    return out


@nb.njit(**NJIT_OPTIONS)
def verify_kernel(
    H: np.ndarray, hoff: np.ndarray, T: np.ndarray, coeffs: np.ndarray, start: np.ndarray, goal: np.ndarray,
    kappa: int, lims: np.ndarray, tol: float, n_dense: int,
) -> int:
    """0 when valid, else the index of the violation in CODES (checked in the same order as the numpy reference)."""
    M = T.shape[0]
    D = coeffs.shape[2]
    if not _state_close(coeffs, 0, 0.0, kappa, start, tol):
        return 1
    if not _state_close(coeffs, M - 1, T[M - 1], kappa, goal, tol):
        return 1
    for i in range(M - 1):
        if not _state_close(coeffs, i, T[i], kappa, _piece_state(coeffs, i + 1, 0.0, kappa), tol):
            return 2
    cs = np.empty((3, D))
    p = np.empty(D)
    for i in range(M):
        dt = T[i]
        for a in range(3):
            s = 1.0
            for k in range(D):
                cs[a, k] = coeffs[i, a, k] * s
                s *= dt
        for f in range(hoff[i], hoff[i + 1]):
            for k in range(D):
                p[k] = H[f, 0] * cs[0, k] + H[f, 1] * cs[1, k] + H[f, 2] * cs[2, k]
            p[0] -= H[f, 3]
            if _exceeds(p, D, tol, n_dense):
                return 3
        for j in range(1, 4):
            inv = 1.0 / dt**j
            bound = lims[j - 1] * (1.0 + tol)
            for a in range(3):
                for sign in (1.0, -1.0):
                    for m in range(D - j):
                        f = 1.0
                        for r in range(j):
                            f *= m + j - r
                        p[m] = sign * f * cs[a, m + j] * inv
                    if D - j > 0 and _exceeds(p, D - j, bound, n_dense):
                        return 3 + j
    return 0


def verify_trajectory(
    hpolys: list[np.ndarray], start: np.ndarray, goal: np.ndarray, ref_times: np.ndarray, coeffs: np.ndarray,
    kappa: int, v_max: float, a_max: float, j_max: float, tol: float = 1e-3, n_dense: int = 32,
) -> str | None:
    """None if the trajectory (coeffs (M,3,2kappa) ascending, t in [0, dt_i]) is valid, else a reason code.

    tol: absolute for positions [m] (corridor, continuity and boundary of position), relative for the
    derivative limits; continuity/boundary of derivative j use tol * max(1, |value|). n_dense: grid
    intervals per piece the certification starts from (the result does not depend on it, only the cost).
    """
    M = len(hpolys)
    coeffs = np.asarray(coeffs, dtype=np.float64)
    ref_times = np.asarray(ref_times, dtype=np.float64)
    bad = _input_code(M, coeffs, ref_times, kappa)
    if bad is not None:
        return bad
    H = np.ascontiguousarray(np.concatenate([np.asarray(h, dtype=np.float64).reshape(-1, 4) for h in hpolys]))
    hoff = np.zeros(M + 1, dtype=np.int64)
    hoff[1:] = np.cumsum([len(h) for h in hpolys])
    code = verify_kernel(H, hoff, np.ascontiguousarray(ref_times), np.ascontiguousarray(coeffs),
                         np.ascontiguousarray(start, dtype=np.float64), np.ascontiguousarray(goal, dtype=np.float64),
                         int(kappa), np.array([v_max, a_max, j_max], dtype=np.float64), float(tol), max(int(n_dense), 2))
    return CODES[code]
