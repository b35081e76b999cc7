"""H-polytope utilities: rows [nx, ny, nz, b] mean n.x <= b (|n| = 1 after `unit_rows`).

Two kinds of tools live here:
- exact, general ones on scipy (HiGHS LP for the Chebyshev centre, Qhull for the dual convex
  hull, half-space intersection and volume), for checks, tests and benchmarks;
- small numba kernels for the corridor hot loop, where a scipy call (about 2 ms for one
  `linprog`) would cost more than the whole polytope: a log-barrier Newton solver of the
  Chebyshev-centre LP, the analytic centre with its Dikin ellipsoid, and the removal of
  redundant faces by clipping a box face by face (`clip_prune`, about 5x faster than the dual
  hull for corridor-sized polytopes, same faces). Their answers are certificates (a feasible
  point and the slack it actually has; vertices the caller checks against every face), never estimates.
"""

from __future__ import annotations

import numba
import numpy as np


def unit_rows(h: np.ndarray) -> np.ndarray:
    """Scale each row [n, b] so that |n| = 1 (rows with n = 0 are left as they are)."""
    h = np.asarray(h, dtype=np.float64)
    norm = np.linalg.norm(h[:, :3], axis=1)
    norm[norm == 0.0] = 1.0
    return h / norm[:, None]


def box_hpoly(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The axis-aligned box [lo, hi] as 6 unit half-spaces (+x, -x, +y, -y, +z, -z)."""
    h = np.zeros((6, 4))
    for axis in range(3):
        h[2 * axis, axis] = 1.0
        h[2 * axis, 3] = hi[axis]
        h[2 * axis + 1, axis] = -1.0
        h[2 * axis + 1, 3] = -lo[axis]
    return h


def max_violation(h: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(N,) max_i (n_i.x - b_i): <= 0 inside, and for unit normals minus the distance to the nearest face."""
    x = np.atleast_2d(np.asarray(x, dtype=np.float64))
    return np.max(x @ h[:, :3].T - h[:, 3], axis=1)


def contains(h: np.ndarray, x: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """(N,) bool: x lies inside with at least `margin` to every face."""
    return max_violation(h, x) <= -margin


def chebyshev_center(h: np.ndarray) -> tuple[np.ndarray, float]:
    """Largest inscribed ball (unit normals assumed) by LP with HiGHS: (centre, radius); radius -inf if infeasible.

    The radius is negative when the polytope is empty but the LP is bounded (the "most nearly
    feasible" point); callers compare it with a required margin.
    """
    from scipy.optimize import linprog  # here, not at the top: importing scipy.optimize costs ~0.3 s of CPU per process

    h = np.asarray(h, dtype=np.float64)
    g = np.hstack([h[:, :3], np.ones((len(h), 1))])
    res = linprog(
        c=[0.0, 0.0, 0.0, -1.0], A_ub=g, b_ub=h[:, 3], bounds=[(None, None)] * 4, method="highs"
    )
    if res.status != 0:
        return np.full(3, np.nan), -np.inf
    return res.x[:3].copy(), float(res.x[3])


@numba.njit(cache=True)
def _spd_solve(m: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Solve m x = v for a small symmetric positive definite m (Cholesky, no LAPACK call overhead)."""
    n = m.shape[0]
    lo = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1):
            acc = m[i, j]
            for k in range(j):
                acc -= lo[i, k] * lo[j, k]
            if i == j:
                lo[i, i] = np.sqrt(max(acc, 1e-300))
            else:
                lo[i, j] = acc / lo[j, j]
    y = np.empty(n)
    for i in range(n):
        acc = v[i]
        for k in range(i):
            acc -= lo[i, k] * y[k]
        y[i] = acc / lo[i, i]
    x = np.empty(n)
    for i in range(n - 1, -1, -1):
        acc = y[i]
        for k in range(i + 1, n):
            acc -= lo[k, i] * x[k]
        x[i] = acc / lo[i, i]
    return x


@numba.njit(cache=True)
def _cheb_barrier(a: np.ndarray, b: np.ndarray, x0: np.ndarray, gap: float) -> tuple[np.ndarray, float]:
    """max r s.t. a x + r <= b by a log-barrier path-following Newton method from the strictly
    feasible start (x0, min(b - a x0) - 1). Returns the final point and its actual radius."""
    m = a.shape[0]
    z = np.empty(4)
    z[:3] = x0
    r0 = np.inf
    for i in range(m):
        r0 = min(r0, b[i] - (a[i, 0] * x0[0] + a[i, 1] * x0[1] + a[i, 2] * x0[2]))
    z[3] = r0 - 1.0
    s = np.empty(m)
    t = 1.0
    grad = np.empty(4)
    hess = np.empty((4, 4))
    for _outer in range(40):
        for _newton in range(60):
            grad[:] = 0.0
            grad[3] = -t
            hess[:, :] = 0.0
            for i in range(m):
                s[i] = b[i] - (a[i, 0] * z[0] + a[i, 1] * z[1] + a[i, 2] * z[2]) - z[3]
                inv = 1.0 / s[i]
                g0, g1, g2 = a[i, 0] * inv, a[i, 1] * inv, a[i, 2] * inv
                gv = (g0, g1, g2, inv)
                for p in range(4):
                    grad[p] += gv[p]
                    for q in range(4):
                        hess[p, q] += gv[p] * gv[q]
            for p in range(4):
                hess[p, p] += 1e-12
            dz = -_spd_solve(hess, grad)
            decrement = -(grad[0] * dz[0] + grad[1] * dz[1] + grad[2] * dz[2] + grad[3] * dz[3])
            if decrement < 1e-10:
                break
            # step length: stay strictly feasible, then backtrack on the barrier objective
            step = 1.0
            for i in range(m):
                ds = -(a[i, 0] * dz[0] + a[i, 1] * dz[1] + a[i, 2] * dz[2]) - dz[3]
                if ds < 0.0:
                    step = min(step, -0.99 * s[i] / ds)
            f0 = -t * z[3]
            for i in range(m):
                f0 -= np.log(s[i])
            slope = grad[0] * dz[0] + grad[1] * dz[1] + grad[2] * dz[2] + grad[3] * dz[3]
            while True:
                zn = z + step * dz
                f1 = -t * zn[3]
                ok = True
                for i in range(m):
                    si = b[i] - (a[i, 0] * zn[0] + a[i, 1] * zn[1] + a[i, 2] * zn[2]) - zn[3]
                    if si <= 0.0:
                        ok = False
                        break
                    f1 -= np.log(si)
                if ok and f1 <= f0 + 0.25 * step * slope:
                    break
                step *= 0.5
                if step < 1e-14:
                    break
            z = z + step * dz
            if decrement < 1e-8:
                break
        if m / t < gap:
            break
        t *= 20.0
    x = z[:3].copy()
    r = np.inf
    for i in range(m):
        r = min(r, b[i] - (a[i, 0] * x[0] + a[i, 1] * x[1] + a[i, 2] * x[2]))
    return x, r


def chebyshev_center_fast(h: np.ndarray, x0: np.ndarray | None = None, gap: float = 1e-4) -> tuple[np.ndarray, float]:
    """Chebyshev centre by the numba barrier solver (unit normals assumed): (point, radius it certifies).

    The radius is the true min slack of the returned point, so it is a lower bound on the optimum,
    within about `gap` of it. Use for bounded polytopes (a box among the faces).
    """
    h = np.ascontiguousarray(h, dtype=np.float64)
    if x0 is None:
        x0 = np.zeros(3)
    return _cheb_barrier(h[:, :3].copy(), h[:, 3].copy(), np.asarray(x0, dtype=np.float64), gap)


@numba.njit(cache=True)
def analytic_center_kernel(a: np.ndarray, b: np.ndarray, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
    """argmin -sum log(b - a x) by damped Newton from the strictly feasible x0; also the Hessian
    sum a a^T / s^2 there, whose ellipsoid (x-c)^T H (x-c) <= 1 (Dikin) is inscribed in the polytope."""
    m = a.shape[0]
    x = x0.copy()
    s = np.empty(m)
    hess = np.empty((3, 3))
    grad = np.empty(3)
    for i in range(m):
        if b[i] - (a[i, 0] * x[0] + a[i, 1] * x[1] + a[i, 2] * x[2]) <= 0.0:
            return x, np.eye(3), False
    for _it in range(200):
        grad[:] = 0.0
        hess[:, :] = 0.0
        for i in range(m):
            s[i] = b[i] - (a[i, 0] * x[0] + a[i, 1] * x[1] + a[i, 2] * x[2])
            inv = 1.0 / s[i]
            for p in range(3):
                grad[p] += a[i, p] * inv
                for q in range(3):
                    hess[p, q] += a[i, p] * a[i, q] * inv * inv
        dx = -_spd_solve(hess, grad)
        decrement = -(grad[0] * dx[0] + grad[1] * dx[1] + grad[2] * dx[2])
        if decrement < 1e-12:
            break
        step = 1.0 / (1.0 + np.sqrt(decrement)) if decrement > 0.25 else 1.0
        for i in range(m):
            ds = -(a[i, 0] * dx[0] + a[i, 1] * dx[1] + a[i, 2] * dx[2])
            if ds < 0.0:
                step = min(step, -0.99 * s[i] / ds)
        x = x + step * dx
    hess[:, :] = 0.0
    for i in range(m):
        s[i] = b[i] - (a[i, 0] * x[0] + a[i, 1] * x[1] + a[i, 2] * x[2])
        inv = 1.0 / s[i]
        for p in range(3):
            for q in range(3):
                hess[p, q] += a[i, p] * a[i, q] * inv * inv
    return x, hess.copy(), True


def analytic_center(h: np.ndarray, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Analytic centre c and Dikin matrix H ((x-c)^T H (x-c) <= 1 is inside the polytope); None if x0 is not strictly inside."""
    h = np.ascontiguousarray(h, dtype=np.float64)
    c, hess, ok = analytic_center_kernel(h[:, :3].copy(), h[:, 3].copy(), np.asarray(x0, dtype=np.float64))
    return (c, hess) if ok else None


def prune(h: np.ndarray, interior: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Remove redundant half-spaces by the dual convex hull around a strictly interior point.

    Face i maps to the dual point n_i / (b_i - n_i.x0); the non-redundant faces are the hull's
    vertices and the hull's facets are the polytope's vertices. Returns (faces, vertices); raises
    ValueError when the polytope is unbounded or the interior point is not interior.
    """
    h = np.asarray(h, dtype=np.float64)
    x0 = np.asarray(interior, dtype=np.float64)
    slack = h[:, 3] - h[:, :3] @ x0
    if np.any(slack <= 0.0):
        raise ValueError("interior point is not strictly inside")
    dual = h[:, :3] / slack[:, None]
    from scipy.spatial import ConvexHull, QhullError  # here, like linprog: ~0.25 s of CPU a relabel never needs

    try:
        hull = ConvexHull(dual)
    except QhullError as exc:  # flat dual set: the polytope is unbounded in some direction
        raise ValueError(f"degenerate polytope: {exc}") from exc
    offsets = hull.equations[:, 3]
    if np.any(offsets >= 0.0):  # origin not strictly inside the dual hull: unbounded primal
        raise ValueError("unbounded polytope")
    verts = x0 - hull.equations[:, :3] / offsets[:, None]
    keep = np.sort(hull.vertices)
    return h[keep].copy(), verts


def vertices(h: np.ndarray, interior: np.ndarray | None = None) -> np.ndarray:
    """Vertices of a bounded polytope (Qhull half-space intersection; interior from the LP when None)."""
    h = np.asarray(h, dtype=np.float64)
    if interior is None:
        interior, radius = chebyshev_center(h)
        if not radius > 0.0:
            return np.empty((0, 3))
    from scipy.spatial import HalfspaceIntersection

    hs = HalfspaceIntersection(np.hstack([h[:, :3], -h[:, 3:4]]), np.asarray(interior, dtype=np.float64))
    return hs.intersections.copy()


def volume(h: np.ndarray, interior: np.ndarray | None = None) -> float:
    """Volume of a bounded polytope [m^3] (0 when it has no interior)."""
    verts = vertices(h, interior)
    if len(verts) < 4:
        return 0.0
    from scipy.spatial import ConvexHull, QhullError

    try:
        return float(ConvexHull(verts).volume)
    except QhullError:
        return 0.0


def overlap_radius(h1: np.ndarray, h2: np.ndarray, x0: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Chebyshev centre and radius of the intersection of two polytopes (fast solver, certified radius)."""
    return chebyshev_center_fast(np.vstack([h1, h2]), x0)


def overlap(h1: np.ndarray, h2: np.ndarray, margin: float) -> bool:
    """The intersection contains a ball of radius `margin`."""
    return overlap_radius(h1, h2)[1] >= margin


# ---- a deep point for initial waypoints (labels stage) ----

@numba.njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def _soft_max(H: np.ndarray, x: np.ndarray, beta: float, w: np.ndarray) -> float:
    """(1/beta) log sum exp(beta (n.x - b)) over the rows of H; its softmax weights go into w."""
    F = H.shape[0]
    zmax = -np.inf
    for f in range(F):
        w[f] = beta * (H[f, 0] * x[0] + H[f, 1] * x[1] + H[f, 2] * x[2] - H[f, 3])
        zmax = max(zmax, w[f])
    tot = 0.0
    for f in range(F):
        w[f] = np.exp(w[f] - zmax)
        tot += w[f]
    for f in range(F):
        w[f] /= tot
    return (zmax + np.log(tot)) / beta


@numba.njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def soft_center(H: np.ndarray, x0: np.ndarray) -> tuple[np.ndarray, float]:
    """A deep point of {x : n.x <= b} (rows of H) and its smallest slack (negative if outside).

    Minimizes the log-sum-exp soft max of the violations n.x - b by damped Newton steps with continuation
    on the sharpness beta: a fast stand-in for the Chebyshev centre (whose LP is the fallback).
    """
    F = H.shape[0]
    x = x0.copy()
    w = np.empty(F)
    w_trial = np.empty(F)
    for beta in (2.0, 20.0, 200.0, 2000.0):
        for _it in range(40):
            # value, gradient, Hessian of g(x) = (1/beta) log sum exp(beta (n.x - b))
            val = _soft_max(H, x, beta, w)  # w: the softmax weights at x
            g = np.zeros(3)
            Hs = np.zeros((3, 3))
            for f in range(F):
                for a in range(3):
                    g[a] += w[f] * H[f, a]
                    for b in range(3):
                        Hs[a, b] += w[f] * H[f, a] * H[f, b]
            for a in range(3):
                for b in range(3):
                    Hs[a, b] = beta * (Hs[a, b] - g[a] * g[b])
                Hs[a, a] += 1e-9 + 1e-6 * beta
            step = -np.linalg.solve(Hs, g)
            dec = -np.dot(g, step)
            if dec < 1e-12:
                break
            # backtracking on g
            alpha = 1.0
            for _ls in range(30):
                xn = x + alpha * step
                if _soft_max(H, xn, beta, w_trial) <= val - 0.25 * alpha * dec:
                    break
                alpha *= 0.5
            x = xn
    slack = np.inf
    for f in range(F):
        slack = min(slack, H[f, 3] - (H[f, 0] * x[0] + H[f, 1] * x[1] + H[f, 2] * x[2]))
    return x, slack


# ---- exact pruning by clipping (corridor hot loop) ----

CLIP_TOL = 1e-10  # a vertex within this of a plane lies on it [m]


@numba.njit(cache=True, inline="always")
def _side(h: np.ndarray, k: int, poly: np.ndarray, f: int, i: int) -> float:
    """n_k.v - b_k: the signed distance of vertex i of face f's polygon to the plane of row k (unit normal)."""
    return h[k, 0] * poly[f, i, 0] + h[k, 1] * poly[f, i, 1] + h[k, 2] * poly[f, i, 2] - h[k, 3]


@numba.njit(cache=True)
def _order_polygon(pts: np.ndarray, m: int, n: np.ndarray) -> None:
    """Sort pts[:m] (the vertices of a convex polygon in the plane with normal n) by angle around their centroid."""
    c0 = c1 = c2 = 0.0
    for i in range(m):
        c0 += pts[i, 0]
        c1 += pts[i, 1]
        c2 += pts[i, 2]
    c0 /= m
    c1 /= m
    c2 /= m
    # an orthonormal basis (u, w) of the plane: u = n x e with e the axis least aligned with n
    ax = 0
    if abs(n[1]) < abs(n[ax]):
        ax = 1
    if abs(n[2]) < abs(n[ax]):
        ax = 2
    e = np.zeros(3)
    e[ax] = 1.0
    u0 = n[1] * e[2] - n[2] * e[1]
    u1 = n[2] * e[0] - n[0] * e[2]
    u2 = n[0] * e[1] - n[1] * e[0]
    un = np.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
    u0 /= un
    u1 /= un
    u2 /= un
    w0 = n[1] * u2 - n[2] * u1
    w1 = n[2] * u0 - n[0] * u2
    w2 = n[0] * u1 - n[1] * u0
    ang = np.empty(m)
    for i in range(m):
        d0, d1, d2 = pts[i, 0] - c0, pts[i, 1] - c1, pts[i, 2] - c2
        ang[i] = np.arctan2(d0 * w0 + d1 * w1 + d2 * w2, d0 * u0 + d1 * u1 + d2 * u2)
    for i in range(1, m):  # insertion sort (a few points)
        a = ang[i]
        p0, p1, p2 = pts[i, 0], pts[i, 1], pts[i, 2]
        j = i - 1
        while j >= 0 and ang[j] > a:
            ang[j + 1] = ang[j]
            pts[j + 1, 0], pts[j + 1, 1], pts[j + 1, 2] = pts[j, 0], pts[j, 1], pts[j, 2]
            j -= 1
        ang[j + 1] = a
        pts[j + 1, 0], pts[j + 1, 1], pts[j + 1, 2] = p0, p1, p2


@numba.njit(cache=True)
def _clip_box(h: np.ndarray, lo: np.ndarray, hi: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray, bool]:
    """The polytope {x : n.x <= b} (rows of h, unit normals) by clipping the box [lo, hi] by one row after another.

    The polytope is held as its faces, each a convex polygon (vertices in cyclic order). Clipping by
    row k: if no vertex has n_k.v - b_k > tol, row k is redundant for the current polytope and stays
    so (clipping only shrinks it); else every polygon is cut (Sutherland-Hodgman: vertices with
    n_k.v - b_k <= tol stay, each edge from a vertex below -tol to one above tol gets the point where
    it crosses the plane), and the crossing points with the vertices on the plane (|n_k.v - b_k| <= tol)
    form row k's own polygon. A crossing point is computed from the edge's inside end towards its
    outside end, so the two faces sharing an edge produce the same float point. A face whose polygon
    drops below three vertices is gone.

    Returns (kept: rows of h with a face left, vertices (V, 3) of the result, ok); ok is False when
    the box itself still bounds the result (h does not bound it inside [lo, hi]) or it is empty.
    """
    F = h.shape[0]
    nf = F + 6  # rows of h, then the six faces of the start box
    cap = nf + 2  # a face of a polytope with nf faces has at most nf - 1 vertices
    poly = np.empty((nf, cap, 3))
    cnt = np.zeros(nf, dtype=np.int64)
    corner = np.empty((8, 3))
    for c in range(8):
        corner[c, 0] = hi[0] if c & 1 else lo[0]
        corner[c, 1] = hi[1] if c & 2 else lo[1]
        corner[c, 2] = hi[2] if c & 4 else lo[2]
    cyc = ((0, 2, 6, 4), (1, 3, 7, 5), (0, 1, 5, 4), (2, 3, 7, 6), (0, 1, 3, 2), (4, 5, 7, 6))
    for f in range(6):
        for i in range(4):
            for x in range(3):
                poly[F + f, i, x] = corner[cyc[f][i], x]
        cnt[F + f] = 4
    tmp = np.empty((cap, 3))
    sec = np.empty((2 * nf * cap, 3))  # points of the new face (with exact duplicates)
    normal = np.empty(3)
    for k in range(F):
        cut = False
        for f in range(nf):
            for i in range(cnt[f]):
                if _side(h, k, poly, f, i) > tol:
                    cut = True
                    break
            if cut:
                break
        if not cut:
            continue
        m = 0
        for f in range(nf):
            c = cnt[f]
            if c == 0:
                continue
            t_n = 0
            for i in range(c):
                j = i + 1 if i + 1 < c else 0
                di = _side(h, k, poly, f, i)
                dj = _side(h, k, poly, f, j)
                if di <= tol:
                    for x in range(3):
                        tmp[t_n, x] = poly[f, i, x]
                    t_n += 1
                    if di >= -tol:
                        for x in range(3):
                            sec[m, x] = poly[f, i, x]
                        m += 1
                if (di < -tol and dj > tol) or (di > tol and dj < -tol):
                    p_in, d_in, p_out, d_out = (i, di, j, dj) if di < 0.0 else (j, dj, i, di)
                    t = d_in / (d_in - d_out)
                    for x in range(3):
                        tmp[t_n, x] = poly[f, p_in, x] + t * (poly[f, p_out, x] - poly[f, p_in, x])
                        sec[m, x] = tmp[t_n, x]
                    t_n += 1
                    m += 1
            if t_n < 3:
                cnt[f] = 0
            else:
                for i in range(t_n):
                    for x in range(3):
                        poly[f, i, x] = tmp[i, x]
                cnt[f] = t_n
        # row k's polygon: the distinct section points in angular order
        u = 0
        for i in range(m):
            dup = False
            for j in range(u):
                if sec[j, 0] == sec[i, 0] and sec[j, 1] == sec[i, 1] and sec[j, 2] == sec[i, 2]:
                    dup = True
                    break
            if not dup:
                for x in range(3):
                    sec[u, x] = sec[i, x]
                u += 1
        if u >= 3 and u <= cap:
            normal[:] = h[k, :3]
            _order_polygon(sec, u, normal)
            for i in range(u):
                for x in range(3):
                    poly[k, i, x] = sec[i, x]
            cnt[k] = u
    kept = np.empty(F, dtype=np.int64)
    n_kept = 0
    for k in range(F):
        if cnt[k] >= 3:
            kept[n_kept] = k
            n_kept += 1
    ok = n_kept >= 4
    for f in range(F, nf):
        if cnt[f] > 0:
            ok = False
    # the vertices: every polygon vertex once (the copies of a vertex on its faces are equal floats)
    verts = np.empty((int(cnt.sum()), 3))
    nv = 0
    for f in range(nf):
        for i in range(cnt[f]):
            dup = False
            for j in range(nv):
                if verts[j, 0] == poly[f, i, 0] and verts[j, 1] == poly[f, i, 1] and verts[j, 2] == poly[f, i, 2]:
                    dup = True
                    break
            if not dup:
                for x in range(3):
                    verts[nv, x] = poly[f, i, x]
                nv += 1
    return kept[:n_kept].copy(), verts[:nv].copy(), ok


@numba.njit(cache=True)
def clip_prune_kernel(h: np.ndarray, lo: np.ndarray, hi: np.ndarray, tol: float,
                      with_vertices: bool) -> tuple[np.ndarray, np.ndarray, bool]:
    """`clip_prune` in one compiled call: (kept row indices, vertices of the pruned polytope or (0, 3), ok)."""
    kept, _, ok = _clip_box(h, lo, hi, tol)
    if not ok or not with_vertices:
        return kept, np.empty((0, 3)), ok
    pruned = np.empty((kept.shape[0], 4))
    for i in range(kept.shape[0]):
        for x in range(4):
            pruned[i, x] = h[kept[i], x]
    _, verts, ok = _clip_box(pruned, lo, hi, tol)
    return kept, verts, ok


def clip_prune(h: np.ndarray, lo: np.ndarray, hi: np.ndarray, tol: float = CLIP_TOL) -> tuple[np.ndarray, np.ndarray]:
    """Remove redundant half-spaces of a polytope that lies strictly inside the box [lo, hi] (exact up to
    `tol`, no interior point needed; the same faces as the dual convex hull `prune`, in their order).

    Clips the box by every row in turn (`_clip_box`); the rows that keep a face are the non-redundant
    ones, in their original order. The vertices are computed again by clipping the box by the kept
    rows alone, so they are the vertices of the pruned polytope (what a check `pruned == full` needs),
    not of the full one. Returns (faces, vertices); raises ValueError when the rows do not bound a
    polytope with interior inside the box.
    """
    h = np.ascontiguousarray(h, dtype=np.float64)
    kept, verts, ok = clip_prune_kernel(h, np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64), tol, True)
    if not ok:
        raise ValueError("the rows do not bound a polytope with interior inside the box")
    return h[kept], verts
