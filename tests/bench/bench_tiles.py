"""Tiles benchmark: tiles/s per source kind, peak memory tiling a large M3ED-like map, reject reasons.

    python tests/bench/bench_tiles.py [--big-points 20000000] [--tiles 8] [--skip-big]

The big-map figure runs in a fresh subprocess so its peak RSS (ru_maxrss) is the loader's and
tiler's own, not this process's fixtures.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import resource
import subprocess
import sys
import tempfile
import time
from collections import Counter

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "fixtures"))
sys.path.insert(0, os.path.join(HERE, "..", ".."))

import make_fixtures as fx  # noqa: E402

from allocgen.pipeline.config import SourceConfig, TileConfig  # noqa: E402
from allocgen.pipeline.sources import load_source  # noqa: E402
from allocgen.pipeline.tiles import make_tiles  # noqa: E402


def _rate(tc: TileConfig, src: SourceConfig, cloud, n: int) -> tuple[float, list, list]:
    t0 = time.perf_counter()
    tiles, rejects = make_tiles(tc, src, cloud, 0, 0, n)
    dt = time.perf_counter() - t0
    return n / dt, tiles, rejects


def big_map_child(path: str, n_tiles: int) -> None:
    """Load + tile a big map; print seconds and peak RSS (run as a subprocess)."""
    src = SourceConfig(kind="pcd", name="big", path=path, n_tiles=n_tiles)
    t0 = time.perf_counter()
    cloud = load_source(src, "/")
    t1 = time.perf_counter()
    tiles, rejects = make_tiles(TileConfig(), src, cloud, 0, 0, n_tiles)
    t2 = time.perf_counter()
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2  # KiB -> GiB
    print(f"map points after 0.05 m voxel: {len(cloud.points)}; load {t1 - t0:.1f} s; "
          f"{len(tiles)} tiles + {len(rejects)} rejects in {t2 - t1:.1f} s; peak RSS {peak:.2f} GiB")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--big-points", type=int, default=20_000_000)
    ap.add_argument("--tiles", type=int, default=8)
    ap.add_argument("--skip-big", action="store_true")
    ap.add_argument("--child", nargs=2, metavar=("PATH", "N"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        big_map_child(args.child[0], int(args.child[1]))
        return
    tc = TileConfig()
    with tempfile.TemporaryDirectory() as tmp:
        files = fx.write_all(tmp, 2_000_000)
        sources = {
            "random": (SourceConfig(kind="random", name="rnd", n_tiles=args.tiles), None),
            "pcd (2M-point forest)": SourceConfig(kind="pcd", name="forest", path=files["dense_pcd"], n_tiles=args.tiles),
            "rosbag (mcap)": SourceConfig(kind="rosbag", name="bag", path=files["bag_mcap"], n_tiles=args.tiles,
                                          options={"pose_topic": "/odom"}),
            "mesh (obj)": SourceConfig(kind="mesh", name="mesh", path=files["mesh_obj"], n_tiles=args.tiles),
        }
        print(f"tiles/s per source kind ({args.tiles} tiles each, default TileConfig):")
        for label, entry in sources.items():
            if isinstance(entry, tuple):
                src, cloud, load_s = entry[0], None, 0.0
            else:
                src = entry
                t0 = time.perf_counter()
                cloud = load_source(src, "/")
                load_s = time.perf_counter() - t0
            rate, tiles, rejects = _rate(tc, src, cloud, args.tiles)
            print(f"  {label:24s} {rate:6.2f} tiles/s  (load {load_s:.2f} s, {len(tiles)} tiles, "
                  f"rejects {dict(Counter(r.reason.split(':')[0] for r in rejects))})")

        print("reject reasons on small sets (20 tiles each):")
        cloud = load_source(sources["pcd (2M-point forest)"], "/")
        for label, cfg in (("default", tc), ("min_free_fraction 0.9", dataclasses.replace(tc, min_free_fraction=0.9)),
                           ("min_points 40000", dataclasses.replace(tc, min_points=40000))):
            for name, src, cl in (("random", sources["random"][0], None),
                                  ("forest", dataclasses.replace(sources["pcd (2M-point forest)"], n_tiles=20), cloud)):
                tiles, rejects = make_tiles(dataclasses.replace(cfg, max_attempts=5), src, cl, 0, 0, 20)
                print(f"  {label:22s} {name:7s} tiles {len(tiles):2d}  rejects {dict(Counter(r.reason.split(':')[0] for r in rejects))}")

    if args.skip_big:
        return
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "falcon_forest_big_global.pcd")
        t0 = time.perf_counter()
        fx.write_m3ed_like_pcd(path, args.big_points, seed=1)
        print(f"big map: wrote {args.big_points} points ({os.path.getsize(path) / 1e9:.2f} GB) "
              f"in {time.perf_counter() - t0:.1f} s")
        subprocess.run([sys.executable, __file__, "--child", path, str(args.tiles)], check=True)


if __name__ == "__main__":
    main()
