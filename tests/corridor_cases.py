"""Hand-made and random corridors (lists of (F,4) H-polytopes [n, b], n.x <= b, |n| = 1) with boundary states."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Case:
    name: str
    hpolys: list[np.ndarray]
    start: np.ndarray  # (3, kappa)
    goal: np.ndarray  # (3, kappa)


def box(lo, hi) -> np.ndarray:
    """Axis-aligned box as 6 halfspaces."""
    lo = np.asarray(lo, dtype=float)
    hi = np.asarray(hi, dtype=float)
    rows = []
    for a in range(3):
        n = np.zeros(3)
        n[a] = 1.0
        rows.append([*n, hi[a]])
        rows.append([*(-n), -lo[a]])
    return np.array(rows)


def slanted(center, half, n_extra: int, rng: np.random.Generator, keep: float = 0.6) -> np.ndarray:
    """A box of half-sizes `half` around center cut by n_extra random planes that keep the ball of
    radius keep*min(half) around the centre: 6 + n_extra faces, none of them redundant by construction
    only loosely (a plane may cut the box or not)."""
    center = np.asarray(center, dtype=float)
    H = [box(center - half, center + half)]
    r0 = keep * float(np.min(half))
    for _ in range(n_extra):
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        d = r0 + rng.uniform(0.0, float(np.max(half)) - r0 + 0.3)
        H.append(np.array([[*n, n @ center + d]]))
    return np.concatenate(H)


def rest_state(p, kappa: int) -> np.ndarray:
    s = np.zeros((3, kappa))
    s[:, 0] = p
    return s


def l_shape(kappa: int = 3) -> Case:
    hp = [box([-5, -1, -1], [1, 1, 1]), box([-1, -1, -1], [1, 6, 1])]
    return Case("l_shape", hp, rest_state([-4.5, 0, 0], kappa), rest_state([0, 5.5, 0], kappa))


def zigzag(kappa: int = 3, n: int = 4) -> Case:
    hp = []
    for i in range(n):
        y0 = 0.0 if i % 2 == 0 else 1.5
        hp.append(box([2.5 * i - 0.5, y0 - 1.0, -1.0], [2.5 * i + 3.0, y0 + 1.0, 1.0]))
    return Case(f"zigzag{n}", hp, rest_state([0.0, 0.0, 0.0], kappa), rest_state([2.5 * (n - 1) + 2.5, 1.5 * ((n - 1) % 2), 0.0], kappa))


def straight(kappa: int = 3, length: float = 24.0, n: int = 3) -> Case:
    """A long straight tube: the unconstrained-speed optimum would exceed v_max, so the limit binds."""
    seg = length / n
    hp = [box([i * seg - 0.6, -1, -1], [(i + 1) * seg + 0.6, 1, 1]) for i in range(n)]
    return Case(f"straight{n}", hp, rest_state([0.2, 0, 0], kappa), rest_state([length - 0.2, 0, 0], kappa))


def slanted_chain(kappa: int = 3, seed: int = 0) -> Case:
    rng = np.random.default_rng(seed)
    centers = [np.array([0.0, 0.0, 0.0]), np.array([2.2, 0.8, 0.3]), np.array([4.0, 2.5, 0.0]), np.array([5.5, 4.5, -0.3])]
    half = np.array([1.6, 1.6, 1.2])
    hp = [slanted(c, half, int(rng.integers(6, 14)), rng) for c in centers]
    return Case(f"slanted{seed}", hp, rest_state(centers[0], kappa), rest_state(centers[-1], kappa))


def random_chain(rng: np.random.Generator, kappa: int = 3, n_min: int = 3, n_max: int = 5,
                 nonrest: bool = False, extra_faces: int = 0) -> Case:
    """A random walk of overlapping boxes (optionally cut by extra random planes) with rest or non-rest states."""
    n = int(rng.integers(n_min, n_max + 1))
    centers = [np.zeros(3)]
    halves = [rng.uniform([0.6, 0.6, 0.5], [2.0, 2.0, 1.2])]
    for _ in range(n - 1):
        prev, ph = centers[-1], halves[-1]
        h = rng.uniform([0.6, 0.6, 0.5], [2.0, 2.0, 1.2])
        axis = int(rng.integers(0, 2)) if rng.uniform() < 0.85 else 2
        sign = rng.choice([-1.0, 1.0])
        c = prev.copy()
        # overlap of at least 0.3 m along the step axis, lateral offset that keeps a shared cross-section
        c[axis] += sign * (ph[axis] + h[axis] - rng.uniform(0.3, 0.8))
        for a in range(3):
            if a != axis:
                c[a] += rng.uniform(-1, 1) * 0.5 * min(ph[a], h[a])
        centers.append(c)
        halves.append(h)
    hp = []
    for c, h in zip(centers, halves):
        b = box(c - h, c + h)
        if extra_faces:
            cuts = []
            for _ in range(extra_faces):
                nrm = rng.normal(size=3)
                nrm /= np.linalg.norm(nrm)
                # cut a corner of the box: the support of the box minus a little
                d = nrm @ c + np.abs(nrm) @ h - rng.uniform(0.0, 0.25) * float(np.min(h))
                cuts.append([*nrm, d])
            b = np.concatenate([b, np.array(cuts)])
        hp.append(b)
    p0 = centers[0] + rng.uniform(-0.4, 0.4, 3) * halves[0]
    p1 = centers[-1] + rng.uniform(-0.4, 0.4, 3) * halves[-1]
    s, g = rest_state(p0, kappa), rest_state(p1, kappa)
    if nonrest:
        s[:, 1] = rng.uniform(-1.0, 1.0, 3)
        s[:, 2] = rng.uniform(-1.0, 1.0, 3)
    return Case(f"random{n}", hp, s, g)


def hand_cases(kappa: int = 3) -> list[Case]:
    return [l_shape(kappa), zigzag(kappa, 3), zigzag(kappa, 5), straight(kappa), slanted_chain(kappa, 0),
            slanted_chain(kappa, 1)]
