"""Procedural maps (kind `random`), generated directly at tile size from a tile's rng.

The paper trains on "randomly generated maps with Gaussian noise toward obstacles" with
"different types of obstacles and different densities". Each map draws a clutter level
c ~ U(0, 1); every obstacle count is then drawn around lo + c * (hi - lo) of its configured
range, so maps run from sparse to cluttered. Obstacle surfaces are sampled area-weighted at
`density` points/m^2 with our own sampler (deterministic from the rng) and perturbed by
isotropic Gaussian noise of std `noise_std`. Points are in the tile frame, clipped to the box.

Options (SourceConfig.options; ranges are [lo, hi] lists):
- `density` (float, default 60 points/m^2), `noise_std` (float, default 0.03 m)
- `pillars` ([lo, hi] count, default [2, 12]), `pillar_radius` (default [0.15, 0.5] m): vertical
  trunks floor to ceiling
- `boxes` (default [0, 6]), `box_size` (default [0.5, 2.5] m edge): yawed boxes on the floor or floating
- `walls` (default [0, 2]), `wall_length` (default [3.0, 8.0] m), `door_width` (default [1.2, 2.5] m):
  full-height 0.2 m thick walls with one doorway (or a full-height gap, half of the time)
- `spheres` (default [0, 6]), `sphere_radius` (default [0.3, 1.0] m): floating blobs
- `bars` (default [0, 4]), `bar_radius` (default [0.05, 0.2] m): horizontal bars across the tile
- `ground` (float probability, default 0.7), `ceiling` (float probability, default 0.2): planes at
  the tile's bottom / top face
"""

from __future__ import annotations

from typing import Any

import numpy as np

DEFAULTS: dict[str, Any] = {
    "density": 60.0,
    "noise_std": 0.03,
    "pillars": [2, 12],
    "pillar_radius": [0.15, 0.5],
    "boxes": [0, 6],
    "box_size": [0.5, 2.5],
    "walls": [0, 2],
    "wall_length": [3.0, 8.0],
    "door_width": [1.2, 2.5],
    "spheres": [0, 6],
    "sphere_radius": [0.3, 1.0],
    "bars": [0, 4],
    "bar_radius": [0.05, 0.2],
    "ground": 0.7,
    "ceiling": 0.2,
}
WALL_THICKNESS = 0.2


def _n(area: float, density: float, rng: np.random.Generator) -> int:
    return int(rng.poisson(max(area, 0.0) * density))


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def box_points(centre, extents, yaw: float, density: float, rng: np.random.Generator) -> np.ndarray:
    """Points on the 6 faces of a box rotated by yaw about z, area-weighted."""
    e = np.asarray(extents, float)
    out = []
    for axis in range(3):
        u, v = [a for a in range(3) if a != axis]
        for sign in (-0.5, 0.5):
            n = _n(e[u] * e[v], density, rng)
            p = np.empty((n, 3))
            p[:, axis] = sign * e[axis]
            p[:, u] = rng.uniform(-0.5, 0.5, n) * e[u]
            p[:, v] = rng.uniform(-0.5, 0.5, n) * e[v]
            out.append(p)
    return np.concatenate(out) @ _rot_z(yaw).T + np.asarray(centre, float)


def cylinder_points(a, b, radius: float, density: float, rng: np.random.Generator) -> np.ndarray:
    """Points on the side of the cylinder with axis a -> b."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    axis = b - a
    length = float(np.linalg.norm(axis))
    w = axis / length
    tmp = np.array([1.0, 0, 0]) if abs(w[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(w, tmp)
    u /= np.linalg.norm(u)
    v = np.cross(w, u)
    n = _n(2 * np.pi * radius * length, density, rng)
    th = rng.uniform(0, 2 * np.pi, n)
    t = rng.uniform(0, length, n)
    return a + t[:, None] * w + radius * (np.cos(th)[:, None] * u + np.sin(th)[:, None] * v)


def sphere_points(centre, radius: float, density: float, rng: np.random.Generator) -> np.ndarray:
    n = _n(4 * np.pi * radius**2, density, rng)
    d = rng.normal(size=(n, 3))
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    return np.asarray(centre, float) + radius * d


def _count(rng: np.random.Generator, rng_lohi, clutter: float) -> int:
    lo, hi = int(rng_lohi[0]), int(rng_lohi[1])
    mean = lo + clutter * (hi - lo)
    return int(np.clip(np.round(rng.normal(mean, 0.25 * (hi - lo) + 0.5)), lo, hi))


def generate_random_map(size, rng: np.random.Generator, options: dict[str, Any] | None = None) -> np.ndarray:
    """(P,3) float64 obstacle points of one procedural map in the tile frame (box [-size/2, size/2])."""
    o = {**DEFAULTS, **(options or {})}
    sx, sy, sz = (float(s) for s in size)
    half = np.array([sx, sy, sz]) / 2
    dens = float(o["density"])
    clutter = float(rng.uniform())
    U = rng.uniform
    parts: list[np.ndarray] = [np.zeros((0, 3))]
    zlo, zhi = -half[2], half[2]

    for z, key in ((zlo, "ground"), (zhi, "ceiling")):
        if U() < float(o[key]):
            n = _n(sx * sy, dens, rng)
            parts.append(np.stack([U(-half[0], half[0], n), U(-half[1], half[1], n), np.full(n, z)], axis=1))
    for _ in range(_count(rng, o["pillars"], clutter)):
        xy = U(-half[:2], half[:2])
        parts.append(cylinder_points((*xy, zlo - 0.2), (*xy, zhi + 0.2), U(*o["pillar_radius"]), dens, rng))
    for _ in range(_count(rng, o["boxes"], clutter)):
        e = U(o["box_size"][0], o["box_size"][1], 3)
        e[2] = min(e[2], sz * 0.8)
        z = zlo + e[2] / 2 if U() < 0.6 else U(zlo + e[2] / 2, zhi - e[2] / 2)
        parts.append(box_points((*U(-half[:2], half[:2]), z), e, U(0, np.pi), dens, rng))
    for _ in range(_count(rng, o["walls"], clutter)):
        length = U(*o["wall_length"])
        door = min(U(*o["door_width"]), 0.8 * length)
        yaw = U(0, np.pi)
        c = np.append(U(-half[:2] * 0.6, half[:2] * 0.6), 0.0)
        d = _rot_z(yaw)[:, 0]
        s0 = U(-length / 2, length / 2 - door)  # doorway spans [s0, s0 + door] along the wall
        for lo, hi in ((-length / 2, s0), (s0 + door, length / 2)):
            if hi - lo > 0.05:
                parts.append(box_points(c + d * (lo + hi) / 2, (hi - lo, WALL_THICKNESS, sz + 0.4), yaw, dens, rng))
        if U() < 0.5:  # a doorway (lintel above 2.2 m) rather than a full-height gap
            top = min(zlo + 2.2, zhi - 0.3)
            parts.append(box_points(c + d * (s0 + door / 2) + [0, 0, (top + zhi + 0.2) / 2],
                                    (door, WALL_THICKNESS, zhi + 0.2 - top), yaw, dens, rng))
    for _ in range(_count(rng, o["spheres"], clutter)):
        r = U(*o["sphere_radius"])
        parts.append(sphere_points((*U(-half[:2], half[:2]), U(zlo + r, zhi - r)), r, dens, rng))
    for _ in range(_count(rng, o["bars"], clutter)):
        yaw = U(0, np.pi)
        d = _rot_z(yaw)[:, 0] * np.hypot(sx, sy) / 2
        c = np.array([*U(-half[:2] * 0.5, half[:2] * 0.5), U(zlo + 0.5, zhi - 0.3)])
        parts.append(cylinder_points(c - d, c + d, U(*o["bar_radius"]), dens, rng))

    pts = np.concatenate(parts)
    pts += rng.normal(scale=float(o["noise_std"]), size=pts.shape)
    return pts[np.all(np.abs(pts) <= half, axis=1)]
