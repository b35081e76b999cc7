"""Independent verification of a labelled trajectory (a code path separate from the optimizer).

Uses numpy.polynomial only. Every piece is checked against every face of its polytope and the per-axis
|v|, |a|, |j| limits, both on a dense grid and at the interior extrema of each checked polynomial (real
roots of its derivative in [0, dt]); joints are checked for continuity up to derivative kappa-1 and the
ends against the boundary states. Returns None when all pass, else the code of the first violation.
"""

from __future__ import annotations

import numpy as np
from numpy.polynomial import polynomial as npoly

DERIV_CODES = {1: "verify_velocity", 2: "verify_acceleration", 3: "verify_jerk"}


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


def verify_trajectory(
    hpolys: list[np.ndarray], start: np.ndarray, goal: np.ndarray, ref_times: np.ndarray, coeffs: np.ndarray,
    kappa: int, v_max: float, a_max: float, j_max: float, tol: float = 1e-3, n_dense: int = 200,
) -> str | None:
    """None if the trajectory (coeffs (M,3,2kappa) ascending, t in [0, dt_i]) is valid, else a reason code.

    tol: absolute for positions [m] (corridor, continuity and boundary of position), relative for the
    derivative limits; continuity/boundary of derivative j use tol * max(1, |value|).
    """
    M = len(hpolys)
    coeffs = np.asarray(coeffs, dtype=np.float64)
    ref_times = np.asarray(ref_times, dtype=np.float64)
    if coeffs.shape != (M, 3, 2 * kappa) or ref_times.shape != (M,):
        return "verify_shape"
    if not (np.all(np.isfinite(coeffs)) and np.all(np.isfinite(ref_times))):
        return "verify_nan"
    if np.any(ref_times <= 0.0):
        return "verify_times"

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
