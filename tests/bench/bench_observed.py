"""Observed space benchmark: tiling a 20M-point M3ED-like sequence (map + poses) with ray casting, against
the same map tiled without its poses (the returns' fallback rule), in the same run: seconds and peak RSS.

    python tests/bench/bench_observed.py [--points 20000000] [--tiles 8] [--poses 2000]

Each measurement runs in a fresh subprocess, so its peak RSS (ru_maxrss) is the loader's and tiler's own.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "fixtures"))
sys.path.insert(0, os.path.join(HERE, "..", ".."))

import numpy as np  # noqa: E402

import make_fixtures as fx  # noqa: E402


def write_sequence(root: str, n_points: int, n_poses: int) -> str:
    """A big M3ED-like sequence folder: the dense forest map (extent grown with the point count) as
    `<seq>.pcd` and a flight across it as `<seq>_pose_gt.h5`."""
    import h5py

    seq = "falcon_forest_bench"
    folder = os.path.join(root, seq)
    os.makedirs(folder)
    extent = 40.0 * np.sqrt(n_points / 2_000_000)
    pts = fx.forest_points(n_points, seed=1, extent=extent, n_trunks=int(60 * (extent / 40.0) ** 2))
    fx.write_pcd(os.path.join(folder, f"{seq}.pcd"), fx._m3ed_attributes(pts, np.random.default_rng(2)), "binary")
    del pts
    s = np.linspace(0, 1, n_poses)
    half = extent / 2 - 2
    x = half * np.sin(2 * np.pi * s)  # a figure of eight over the plot
    y = half * np.sin(4 * np.pi * s) / 2
    z = fx.ground_height(x, y) + 2.0
    pos = np.stack([x, y, z], axis=1) + fx.MAP_OFFSET
    mats = np.tile(np.eye(4), (n_poses, 1, 1))
    mats[:, :3, 3] = -pos  # Ln_T_L0 with identity rotations: inv(Ln_T_L0) translates by +pos
    with h5py.File(os.path.join(folder, f"{seq}_pose_gt.h5"), "w") as f:
        f["Ln_T_L0"] = mats
        f["ts"] = 0.1 * np.arange(n_poses)
    return folder


def child(folder: str, n_tiles: int, poses: bool) -> None:
    """Load + tile; print the figures (run as a subprocess)."""
    from allocgen.pipeline.config import SourceConfig, TileConfig
    from allocgen.pipeline.sources import load_source
    from allocgen.pipeline.tiles import crop, crop_index, make_tiles, primary_centres, tile_observed

    src = SourceConfig(kind="m3ed", name="big", path=folder, n_tiles=n_tiles, options={"poses": poses})
    tc = TileConfig(min_free_fraction=0.1)  # as the demo: unknown space counts as occupied
    t0 = time.perf_counter()
    cloud = load_source(src, "/")
    t1 = time.perf_counter()
    tiles, rejects = make_tiles(tc, src, cloud, 0, 0, n_tiles)
    t2 = time.perf_counter()
    # the observed grid alone, at the first-attempt centres
    index = crop_index(cloud, tc, src.options)
    centres = primary_centres(index, src, tc, 0, n_tiles)
    t3 = time.perf_counter()
    for c in centres:
        _, origin = crop(index, c, tc, src.options)
        tile_observed(index, origin, tc, src)
    t4 = time.perf_counter()
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2  # KiB -> GiB
    frac = np.mean([t.observed_fraction for t in tiles]) if tiles else float("nan")
    label = "with poses (ray casting)" if poses else "without poses (fallback)"
    print(f"  {label:26s} load {t1 - t0:6.1f} s; {len(tiles)} tiles + {len(rejects)} rejects in {t2 - t1:6.1f} s; "
          f"observed grid {1000 * (t4 - t3) / len(centres):7.1f} ms/tile; mean observed {frac:.3f}; "
          f"peak RSS {peak:.2f} GiB")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=20_000_000)
    ap.add_argument("--tiles", type=int, default=8)
    ap.add_argument("--poses", type=int, default=2000)
    ap.add_argument("--child", nargs=3, metavar=("FOLDER", "N", "POSES"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child[0], int(args.child[1]), args.child[2] == "1")
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        folder = write_sequence(tmp, args.points, args.poses)
        size = sum(os.path.getsize(os.path.join(folder, f)) for f in os.listdir(folder))
        print(f"M3ED-like sequence: {args.points} points, {args.poses} poses ({size / 1e9:.2f} GB) "
              f"written in {time.perf_counter() - t0:.1f} s; tiling {args.tiles} tiles (min_free_fraction 0.1):")
        for poses in ("0", "1"):
            subprocess.run([sys.executable, __file__, "--child", folder, str(args.tiles), poses], check=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
