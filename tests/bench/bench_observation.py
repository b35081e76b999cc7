"""Peak memory and CPU time of a map's observation grid (`pipeline.observed.build_observation_grid`) on a large
synthetic flight, and the per-tile slice against the per-tile ray casting it replaced.

    python tests/bench/bench_observation.py [--points 10000000] [--length 800] [--tiles 20]
    python tests/bench/bench_observation.py --points 30000000     # an M3ED-size map: ~2.4 GB peak RSS

The flight: a forest strip `--length` m long and 50 m wide (undulating ground 55 %, trunks 30 %, crowns 15 %),
flown at 2 m above the ground along a gentle S-curve, one pose per metre; points are float32 in the map frame as a
loaded map holds them. Prints the peak RSS (ru_maxrss) after making the points, after the crop index (what a build
holds anyway) and after the grid, the grid's size, its CPU time, and the median CPU time of a tile's slice vs
`observed_from_rays` (the per-tile rule) on `--tiles` tiles along the flight.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time

import numpy as np


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def flight(n_points: int, length: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(points (N,3) float32, sensor positions (T,3)) of the synthetic strip, made in chunks (bounded temporaries)."""
    rng = np.random.default_rng(seed)

    def centre_y(x: np.ndarray) -> np.ndarray:
        return 15.0 * np.sin(x / 70.0)

    def ground(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return 0.8 * np.sin(x / 23.0) + 0.5 * np.cos(y / 11.0)

    n_trunks = int(length * 50 / 30)  # one tree per 30 m^2
    tx = rng.uniform(0, length, n_trunks)
    ty = centre_y(tx) + rng.uniform(-25, 25, n_trunks)
    ty[np.abs(ty - centre_y(tx)) < 1.5] += 3.0  # keep the flight line clear
    out = np.empty((n_points, 3), np.float32)
    chunk = 2_000_000
    for s in range(0, n_points, chunk):
        m = min(chunk, n_points - s)
        kind = rng.uniform(size=m)
        x = rng.uniform(0, length, m)
        y = centre_y(x) + rng.uniform(-25, 25, m)
        z = ground(x, y)
        t = kind >= 0.55
        k = rng.integers(0, n_trunks, m)
        a = rng.uniform(0, 2 * np.pi, m)
        trunk = t & (kind < 0.85)
        crown = kind >= 0.85
        x[t] = tx[k[t]] + np.where(trunk[t], 0.2, 1.5) * np.cos(a[t])
        y[t] = ty[k[t]] + np.where(trunk[t], 0.2, 1.5) * np.sin(a[t])
        z[trunk] = ground(x[trunk], y[trunk]) + rng.uniform(0, 8, int(trunk.sum()))
        z[crown] = ground(x[crown], y[crown]) + 6.0 + rng.normal(0, 0.8, int(crown.sum()))
        out[s:s + m] = np.stack([x, y, z], axis=1) + rng.normal(0, 0.02, (m, 3))
    px = np.arange(0.0, length, 1.0)
    positions = np.stack([px, centre_y(px), ground(px, centre_y(px)) + 2.0], axis=1)
    return out, positions


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=10_000_000)
    ap.add_argument("--length", type=float, default=800.0)
    ap.add_argument("--tiles", type=int, default=20)
    args = ap.parse_args()
    from allocgen.pipeline import observed as obs
    from allocgen.pipeline.config import SourceConfig, TileConfig
    from allocgen.pipeline.tiles import CropIndex, crop, observation_grid, tile_observed

    print(f"start: peak RSS {rss_mb():.0f} MB")
    pts, positions = flight(args.points, args.length)
    print(f"{len(pts):,} points, {len(positions)} poses: peak RSS {rss_mb():.0f} MB")
    tc = TileConfig()
    index = CropIndex.build(pts, 12.5 / 4)
    del pts
    index.positions = obs.thin_positions(positions, 1.0)
    index.ray_options = obs.RayOptions(max_range=25.0)
    print(f"crop index: peak RSS {rss_mb():.0f} MB")
    t0 = time.process_time()
    grid = observation_grid(index, tc.grid_resolution)
    cpu = time.process_time() - t0
    print(f"observation grid: {cpu:.1f} CPU-s, {grid.bits.shape[0]:,} blocks, {grid.nbytes / 1e6:.1f} MB; "
          f"peak RSS {rss_mb():.0f} MB")
    size = np.asarray(tc.size)
    src = SourceConfig(kind="m3ed", name="synthetic", path="-")
    rng = np.random.default_rng(1)
    t_slice, t_rays = [], []
    for i in rng.choice(len(index.positions), args.tiles, replace=False):
        _, origin = crop(index, index.positions[i, :2], tc, {})
        t0 = time.process_time()
        tile_observed(index, origin, tc, src)
        t_slice.append(time.process_time() - t0)
        w = obs.RAY_WINDOW
        t0 = time.process_time()
        near = index.window(origin[0] - size[0] / 2 - w, origin[0] + size[0] / 2 + w,
                            origin[1] - size[1] / 2 - w, origin[1] + size[1] / 2 + w).astype(np.float64) - origin
        near = near[np.abs(near[:, 2]) <= size[2] / 2 + w]
        obs.observed_from_rays(near, index.positions - origin, size, tc.grid_resolution, index.ray_options)
        t_rays.append(time.process_time() - t0)
    print(f"per tile: slice {1e3 * statistics.median(t_slice):.1f} ms vs per-tile rays "
          f"{1e3 * statistics.median(t_rays):.1f} ms CPU (median of {args.tiles}); final peak RSS {rss_mb():.0f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
