"""Valid synthetic shards for tests and the reader benchmark.

Every sample satisfies the data contract: corridors are chains of overlapping boxes written as
H-polytopes with unit normals (6 box faces plus redundant random faces that touch nothing), start in
the first and goal in the last polytope, ref_times > 0 for i < M, finite coefficients, the path visits
the box centres. Generation is vectorised so 100,000 samples take seconds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from allocgen.pipeline.records import Corridor, Label, Query, Reject, Sample, Tile
from allocgen.storage.manifest import Manifest, shard_entry
from allocgen.storage.shard import ShardMeta, write_shard_arrays

ENVIRONMENTS = ("sim", "forest", "urban", "indoor", "other")
W_T = 17.5


def make_meta(shard_id: str = "s0000", M_max: int = 5, F_max: int = 50, kappa: int = 3) -> ShardMeta:
    return ShardMeta(shard_id=shard_id, M_max=M_max, F_max=F_max, kappa=kappa, tile_size=(12.5, 12.5, 5.0),
                     v_max=4.0, a_max=6.0, j_max=8.0, w_t=W_T, keys={"labels": "synthetic"})


def make_tile_arrays(rng: np.random.Generator, tile_ids: list[str], environments: list[str]) -> dict[str, np.ndarray]:
    """/tiles for the given ids; environment of tile i is environments[i % len]."""
    T = len(tile_ids)
    counts = rng.integers(20, 200, T)
    offsets = np.zeros(T + 1, np.int64)
    np.cumsum(counts, out=offsets[1:])
    half = np.array([6.25, 6.25, 2.5])
    return {
        "tile_id": np.array(tile_ids, dtype=object),
        "environment": np.array([environments[i % len(environments)] for i in range(T)], dtype=object),
        "source": np.array(["synthetic"] * T, dtype=object),
        "origin": rng.uniform(-100, 100, (T, 3)),
        "point_offsets": offsets,
        "points": rng.uniform(-half, half, (int(offsets[-1]), 3)).astype(np.float32),
        "observed_fraction": np.linspace(0.5, 1.0, T).astype(np.float32),  # no rng draw: later draws unchanged
    }


def make_sample_arrays(rng: np.random.Generator, n: int, n_tiles: int, M_max: int, F_max: int, kappa: int,
                       max_faces: int = 30) -> dict[str, np.ndarray]:
    """/samples for n samples spread evenly (sorted) over n_tiles tiles."""
    M = rng.integers(1, M_max + 1, n)
    used = np.arange(M_max)[None, :] < M[:, None]
    h = rng.uniform(0.5, 1.5, (n, M_max, 3))  # box half sizes
    steps = rng.uniform(-0.8, 0.8, (n, M_max, 3)) * (h + np.roll(h, 1, axis=1))
    steps[:, 0] = rng.uniform(-4, 4, (n, 3)) * np.array([1, 1, 0.4])
    c = np.cumsum(steps, axis=1)  # consecutive boxes overlap: |c_i+1 - c_i| < h_i + h_i+1 per axis
    # keep every box inside the default 12.5 x 12.5 x 5 tile; clipping per axis never separates neighbours
    c = np.clip(c, -np.array([4.75, 4.75, 1.0]), np.array([4.75, 4.75, 1.0]))
    hi_faces = max(6, min(F_max, max_faces))
    nf = np.where(used, rng.integers(6, hi_faces + 1, (n, M_max)), 0)
    H = np.zeros((n, M_max, F_max, 4))
    eye = np.eye(3)
    for k in range(6):  # box faces +-e_axis: b = +-c_axis + h_axis
        axis, sign = k // 2, 1.0 - 2.0 * (k % 2)
        H[:, :, k, :3] = sign * eye[axis]
        H[:, :, k, 3] = sign * c[..., axis] + h[..., axis]
    n_rand = rng.normal(size=(n, M_max, F_max - 6, 3))
    n_rand /= np.linalg.norm(n_rand, axis=-1, keepdims=True)
    support = np.einsum("nmfk,nmk->nmf", n_rand, c) + np.einsum("nmfk,nmk->nmf", np.abs(n_rand), h)
    H[:, :, 6:, :3] = n_rand
    H[:, :, 6:, 3] = support + rng.uniform(0.0, 0.5, support.shape)  # redundant: the box stays the polytope
    H[np.arange(F_max)[None, None, :] >= nf[..., None]] = 0.0
    rows = np.arange(n)
    start = np.zeros((n, 3, kappa))
    goal = np.zeros((n, 3, kappa))
    start[:, :, 0] = c[:, 0] + rng.uniform(-0.8, 0.8, (n, 3)) * h[:, 0]
    goal[:, :, 0] = c[rows, M - 1] + rng.uniform(-0.8, 0.8, (n, 3)) * h[rows, M - 1]
    start[:, :, 1:] = rng.normal(scale=0.5, size=(n, 3, kappa - 1))
    times = np.where(used, rng.uniform(0.2, 2.0, (n, M_max)), 0.0)
    coeffs = np.where(used[:, :, None, None], rng.normal(size=(n, M_max, 3, 2 * kappa)), 0.0)
    effort = rng.uniform(1, 100, n)
    total = times.sum(axis=1)
    # path: start, the centres of boxes 1..M-1, goal
    K = M + 1
    path_offsets = np.zeros(n + 1, np.int64)
    np.cumsum(K, out=path_offsets[1:])
    pts = np.empty((int(path_offsets[-1]), 3))
    pts[path_offsets[:-1]] = start[:, :, 0]
    pts[path_offsets[1:] - 1] = goal[:, :, 0]
    inner = np.flatnonzero(M > 1)
    for i in range(1, M_max):
        sel = inner[M[inner] > i]
        pts[path_offsets[sel] + i] = c[sel, i]
    tile = np.minimum((np.arange(n) * n_tiles) // max(n, 1), n_tiles - 1).astype(np.int32)
    return {
        "tile": tile,
        "query": (np.arange(n) - np.searchsorted(tile, tile)).astype(np.int32),
        "start": start.astype(np.float32),
        "goal": goal.astype(np.float32),
        "n_segments": M.astype(np.int16),
        "hpolys": H.astype(np.float32),
        "n_faces": nf.astype(np.int16),
        "ref_times": times.astype(np.float32),
        "stop_tokens": (np.arange(M_max)[None, :] >= M[:, None] - 1).astype(np.uint8),
        "coeffs": coeffs,
        "path_offsets": path_offsets,
        "path_points": pts.astype(np.float32),
        "total_time": total.astype(np.float32),
        "control_effort": effort.astype(np.float32),
        "objective": (effort + W_T * total).astype(np.float32),
        "qp_feasible": rng.random(n) < 0.9,
        "qp_effort": effort.astype(np.float32),
        "iterations": rng.integers(1, 500, n).astype(np.int32),
    }


def make_shard_arrays(seed: int, shard_id: str, n_tiles: int, per_tile: int, M_max: int = 5, F_max: int = 50,
                      kappa: int = 3, environments: tuple[str, ...] = ENVIRONMENTS, n_rejects: int = 3
                      ) -> tuple[ShardMeta, dict[str, dict[str, np.ndarray]]]:
    """(meta, arrays) of one valid shard: n_tiles tiles (ids "<shard_id>-t<i>") with per_tile samples each."""
    rng = np.random.default_rng(seed)
    meta = make_meta(shard_id, M_max, F_max, kappa)
    tiles = make_tile_arrays(rng, [f"{shard_id}-t{i:03d}" for i in range(n_tiles)], list(environments))
    samples = make_sample_arrays(rng, n_tiles * per_tile, n_tiles, M_max, F_max, kappa)
    rejects = {
        "tile": rng.integers(0, n_tiles, n_rejects).astype(np.int32),
        "query": rng.integers(-1, per_tile, n_rejects).astype(np.int32),
        "stage": np.array(["corridors"] * n_rejects, dtype=object),
        "reason": np.array(["too_many_segments"] * n_rejects, dtype=object),
    }
    return meta, {"tiles": tiles, "samples": samples, "rejects": rejects}


def make_records(seed: int, shard_id: str = "s0000", n_tiles: int = 3, per_tile: int = 4, M_max: int = 5,
                 F_max: int = 50, kappa: int = 3) -> tuple[ShardMeta, list[Tile], list[Sample], list[Reject]]:
    """The same data as make_shard_arrays, as records (what the build driver hands to write_shard)."""
    meta, a = make_shard_arrays(seed, shard_id, n_tiles, per_tile, M_max, F_max, kappa)
    t, s, r = a["tiles"], a["samples"], a["rejects"]
    po, off = t["point_offsets"], s["path_offsets"]
    tiles = [Tile(t["tile_id"][i], t["environment"][i], t["source"][i], t["origin"][i], t["points"][po[i]:po[i + 1]])
             for i in range(n_tiles)]
    samples = []
    for k in range(len(s["tile"])):
        M = int(s["n_segments"][k])
        corridor = Corridor([s["hpolys"][k, i, : s["n_faces"][k, i]].astype(np.float64) for i in range(M)])
        label = Label(ref_times=s["ref_times"][k, :M].astype(np.float64), coeffs=s["coeffs"][k, :M],
                      total_time=float(s["total_time"][k]), control_effort=float(s["control_effort"][k]),
                      objective=float(s["objective"][k]), qp_feasible=bool(s["qp_feasible"][k]),
                      qp_effort=float(s["qp_effort"][k]), iterations=int(s["iterations"][k]))
        query = Query(int(s["query"][k]), s["start"][k].astype(np.float64), s["goal"][k].astype(np.float64))
        samples.append(Sample(int(s["tile"][k]), query, s["path_points"][off[k]:off[k + 1]].astype(np.float64),
                              corridor, label))
    rejects = [Reject(int(r["tile"][i]), int(r["query"][i]), r["stage"][i], r["reason"][i]) for i in range(len(r["tile"]))]
    return meta, tiles, samples, rejects


def make_dataset(folder: Path, n_shards: int = 3, n_tiles: int = 2, per_tile: int = 10, M_max: int = 5,
                 F_max: int = 50, kappa: int = 3, seed: int = 0, compression: str = "none",
                 environments: tuple[str, ...] = ENVIRONMENTS) -> Manifest:
    """A valid dataset folder (manifest.json + shards/*.h5) of n_shards * n_tiles * per_tile samples."""
    folder = Path(folder)
    manifest = Manifest(name="synthetic", workflow={"name": "synthetic", "seed": seed})
    for k in range(n_shards):
        sid = f"s{k:04d}"
        # rotate environments per shard so every environment appears across shards
        envs = tuple(environments[(k + i) % len(environments)] for i in range(len(environments)))
        meta, arrays = make_shard_arrays(seed * 1000 + k, sid, n_tiles, per_tile, M_max, F_max, kappa, envs)
        info = write_shard_arrays(folder / "shards" / f"{sid}.h5", meta, arrays, compression=compression)
        manifest.upsert_shard(shard_entry(sid, info, meta.keys, sources=["synthetic"],
                                          tiles=list(arrays["tiles"]["tile_id"])))
    manifest.save(folder)
    return manifest
