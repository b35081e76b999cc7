"""Small deterministic obstacle-point generators for tests (tile frame, box centred at 0).

Every generator returns (P,3) float64 surface points at about `spacing` (0.1 m) apart, all
inside the box [-size/2, size/2], so tests can build a CollisionModel from them directly.
"""

from __future__ import annotations

import numpy as np

DEFAULT_SIZE = (12.5, 12.5, 5.0)


def _grid(lo: float, hi: float, spacing: float) -> np.ndarray:
    n = max(int(np.ceil((hi - lo) / spacing)) + 1, 2)
    return np.linspace(lo, hi, n)


def box_surface(lo, hi, spacing: float = 0.1) -> np.ndarray:
    """Points on the six faces of the axis-aligned box [lo, hi]."""
    lo = np.asarray(lo, float)
    hi = np.asarray(hi, float)
    faces = []
    for axis in range(3):
        u, v = [a for a in range(3) if a != axis]
        gu, gv = np.meshgrid(_grid(lo[u], hi[u], spacing), _grid(lo[v], hi[v], spacing), indexing="ij")
        for value in (lo[axis], hi[axis]):
            f = np.empty((gu.size, 3))
            f[:, axis] = value
            f[:, u] = gu.ravel()
            f[:, v] = gv.ravel()
            faces.append(f)
    return np.unique(np.round(np.concatenate(faces), 6), axis=0)


def cylinder_surface(center_xy, radius: float, z_lo: float, z_hi: float, spacing: float = 0.1) -> np.ndarray:
    """Points on the side of a vertical cylinder (a trunk)."""
    n_theta = max(int(np.ceil(2 * np.pi * radius / spacing)), 6)
    theta = np.linspace(0.0, 2 * np.pi, n_theta, endpoint=False)
    z = _grid(z_lo, z_hi, spacing)
    th, zz = np.meshgrid(theta, z, indexing="ij")
    return np.stack(
        [center_xy[0] + radius * np.cos(th.ravel()), center_xy[1] + radius * np.sin(th.ravel()), zz.ravel()], axis=1
    )


def _clip(points: np.ndarray, size) -> np.ndarray:
    half = np.asarray(size, float) / 2
    keep = np.all(np.abs(points) <= half + 1e-9, axis=1)
    return points[keep]


def pillars(rng: np.random.Generator, n: int, size=DEFAULT_SIZE, spacing: float = 0.1) -> np.ndarray:
    """n random obstacles: about 70 % floor-to-ceiling pillars, the rest floating boxes.

    Footprints 0.3-1.2 m; density is set by n (e.g. 5 sparse, 20 medium, 40 dense for 12.5 x 12.5 m).
    """
    half = np.asarray(size, float) / 2
    parts = [np.empty((0, 3))]
    for _ in range(n):
        c = rng.uniform(-half[:2] * 0.95, half[:2] * 0.95)
        w = rng.uniform(0.3, 1.2, size=2)
        if rng.random() < 0.7:
            lo = np.array([c[0] - w[0] / 2, c[1] - w[1] / 2, -half[2]])
            hi = np.array([c[0] + w[0] / 2, c[1] + w[1] / 2, half[2]])
        else:
            h = rng.uniform(0.4, 1.5)
            zc = rng.uniform(-half[2] + h / 2, half[2] - h / 2)
            lo = np.array([c[0] - w[0] / 2, c[1] - w[1] / 2, zc - h / 2])
            hi = np.array([c[0] + w[0] / 2, c[1] + w[1] / 2, zc + h / 2])
        parts.append(box_surface(np.maximum(lo, -half), np.minimum(hi, half), spacing))
    return _clip(np.concatenate(parts), size)


def forest(rng: np.random.Generator, density: float, size=DEFAULT_SIZE, spacing: float = 0.1) -> np.ndarray:
    """Vertical trunks (radius 0.1-0.3 m) at `density` trunks per m^2, floor to ceiling.

    Trunk centres keep 0.9 m between surfaces where possible (rejection sampling), so a
    density of ~0.15 is a dense but passable forest for a 0.3 m safety radius.
    """
    half = np.asarray(size, float) / 2
    n = int(round(density * size[0] * size[1]))
    centres: list[np.ndarray] = []
    radii: list[float] = []
    tries = 0
    while len(centres) < n and tries < 50 * max(n, 1):
        tries += 1
        c = rng.uniform(-half[:2], half[:2])
        r = float(rng.uniform(0.1, 0.3))
        if all(np.hypot(*(c - c2)) - r - r2 >= 0.9 for c2, r2 in zip(centres, radii)):
            centres.append(c)
            radii.append(r)
    parts = [np.empty((0, 3))]
    parts += [cylinder_surface(c, r, -half[2], half[2], spacing) for c, r in zip(centres, radii)]
    return _clip(np.concatenate(parts), size)


def wall_with_door(
    door_width: float = 1.2, door_height: float = 2.5, size=DEFAULT_SIZE, thickness: float = 0.2, spacing: float = 0.1
) -> np.ndarray:
    """A wall across the whole tile at x = 0 (floor to ceiling, wall to wall) with one doorway.

    The doorway is centred at y = 0, spans |y| <= door_width/2 and z from the floor to
    floor + door_height. The only way from x < 0 to x > 0 is through the door.
    """
    half = np.asarray(size, float) / 2
    t = thickness / 2
    w = door_width / 2
    z_top = -half[2] + door_height
    parts = [
        box_surface([-t, -half[1], -half[2]], [t, -w, half[2]], spacing),  # left of the door
        box_surface([-t, w, -half[2]], [t, half[1], half[2]], spacing),  # right of the door
        box_surface([-t, -w, z_top], [t, w, half[2]], spacing),  # lintel above the door
    ]
    return _clip(np.concatenate(parts), size)


def enclosure(center, half_extent: float = 0.8, size=DEFAULT_SIZE, spacing: float = 0.1) -> np.ndarray:
    """A closed hollow cube around `center`: a goal inside it cannot be reached."""
    c = np.asarray(center, float)
    return _clip(box_surface(c - half_extent, c + half_extent, spacing), size)
