"""Train/val/test splits of a ShardDataset without leakage between them.

Tiles cut from one map overlap (the tiles stage keeps centres only a quarter tile apart), so a plain
split by tile lets the same map points serve training and testing. Here tiles are first grouped:
two tiles of the same map whose boxes (`/tiles/origin` ± `tile_size`/2, in the map frame) overlap are
in one group, and so is everything connected to them through overlaps. Tiles of `random` sources are
each their own generated map (origin 0) and never group. Whole groups are then dealt to the splits,
separately for each environment (stratified), so every environment with enough groups appears in
every split. Everything is a function of the tile ids, the tiles' boxes and `seed`.

Protocols: "random" (default): every environment split by `fractions` (default 0.8/0.1/0.1 of the
samples). "paper": the AllocNet paper's evaluation — train and validate on sim + forest (`fractions`
of those, default 0.9/0.1), test on every urban and indoor tile (environments never seen in training).

An environment with fewer overlap groups than positive splits (one flight's tiles chain into one group) has
its largest group cut along the flight (`split_along_flight`): contiguous stretches along the tiles' principal
axis, the largest split in the middle, with the tiles that would share map points with another stretch left out.

A split with a positive fraction that would get no sample is refused (ValueError) unless
`allow_empty=True` (then a warning); an environment with fewer groups than splits is warned about.
"""

from __future__ import annotations

import warnings
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from allocgen.storage.manifest import Manifest
from allocgen.storage.validate import open_shard

if TYPE_CHECKING:
    import h5py

    from allocgen.storage.dataset import ShardDataset

PROTOCOLS = ("random", "paper")
PAPER_TRAIN = ("sim", "forest")
PAPER_TEST = ("urban", "indoor")
SPLIT_NAMES = ("train", "val", "test")


@dataclass(frozen=True)
class TileBoxes:
    """Where each tile (global tile number, as in ShardDataset.tile_ids) lies in its source map."""

    source: np.ndarray  # (T,) object: source name
    origin: np.ndarray  # (T, 3) float64: tile centre in the map frame [m]
    size: np.ndarray  # (T, 3) float64: tile edge lengths [m]
    own_map: np.ndarray  # (T,) bool: the tile is its own map (random sources)


def shard_tile_boxes(f: h5py.File) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(source names, (n,3) origins, (n,3) sizes) of the tiles of one open shard, from /tiles."""
    t = f["tiles"]
    n = len(t["tile_id"])
    return ([str(x) for x in t["source"].asstr()[()]], np.asarray(t["origin"][()], np.float64).reshape(n, 3),
            np.broadcast_to(np.asarray(f.attrs["tile_size"], np.float64), (n, 3)))


def boxes_of(root: Path, per_shard: list[tuple[list[str], np.ndarray, np.ndarray]]) -> TileBoxes:
    """The TileBoxes of a dataset folder from each shard's `shard_tile_boxes`, in shard order (which sources are
    random, so each tile its own map, comes from the workflow its manifest records)."""
    try:
        recorded = Manifest.load(root).workflow.get("sources", [])
    except (OSError, ValueError):
        recorded = []
    random_sources = {s.get("name") for s in recorded if isinstance(s, dict) and s.get("kind") == "random"}
    sources = [name for names, _, _ in per_shard for name in names]
    return TileBoxes(
        source=np.array(sources, dtype=object),
        origin=np.concatenate([o for _, o, _ in per_shard]) if per_shard else np.zeros((0, 3)),
        size=np.concatenate([z for _, _, z in per_shard]) if per_shard else np.zeros((0, 3)),
        own_map=np.array([s in random_sources for s in sources], bool),
    )


def tile_boxes(dataset: ShardDataset) -> TileBoxes:
    """The boxes of every tile of `dataset` (all shards, filtered tiles included), read from /tiles."""
    per_shard = []
    for p in dataset.paths:
        with open_shard(p, str(p), layout=False) as f:  # checked again: the file may have been replaced since
            per_shard.append(shard_tile_boxes(f))
    return boxes_of(dataset.root, per_shard)


def tile_groups(boxes: TileBoxes) -> np.ndarray:
    """Group label (int, per tile) such that tiles whose boxes overlap, directly or through others, share one.

    Boxes that only touch (zero-volume intersection) do not group."""
    T = len(boxes.source)
    parent = np.arange(T)

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = int(parent[i])
        return i

    shared = np.flatnonzero(~boxes.own_map)
    for name in sorted(set(boxes.source[shared].tolist())):
        rows = shared[boxes.source[shared] == name]
        o, s = boxes.origin[rows], boxes.size[rows]
        for a in range(len(rows)):  # one row of the pairwise test at a time: O(n) memory for big maps
            reach = (s[a] + s) / 2
            hit = np.flatnonzero(np.all(np.abs(o - o[a]) < reach - 1e-9, axis=1))
            ra = find(int(rows[a]))
            for b in hit:
                rb = find(int(rows[b]))
                if rb != ra:
                    parent[rb] = ra
    roots = np.array([find(i) for i in range(T)], np.int64)
    return np.unique(roots, return_inverse=True)[1].astype(np.int64) if T else roots


def _overlap(boxes: TileBoxes, a: int, rows: np.ndarray) -> np.ndarray:
    """Which of the tiles `rows` share map points with tile `a` (same source, boxes overlapping in volume)."""
    reach = (boxes.size[a] + boxes.size[rows]) / 2
    same = boxes.source[rows] == boxes.source[a]
    return same & np.all(np.abs(boxes.origin[rows] - boxes.origin[a]) < reach - 1e-9, axis=1)


def split_along_flight(boxes: TileBoxes, rows: np.ndarray, weight: np.ndarray, fr: np.ndarray) -> list[np.ndarray] | None:
    """Cut one overlap group (tiles `rows`, sample counts `weight`) into one contiguous stretch per positive
    fraction, along the flight (the tiles' origins on their principal xy axis), the largest split in the middle
    and the others towards the ends; tiles that share map points with another stretch are left out (in no
    split), dropped from the larger split's side. None when some positive split would get no tile."""
    pos = [k for k in np.argsort(-fr, kind="stable") if fr[k] > 0]
    if len(rows) < len(pos):
        return None
    order = pos[1::2][::-1] + pos[:1] + pos[2::2]  # e.g. val | train | test
    xy = boxes.origin[rows, :2] - boxes.origin[rows, :2].mean(axis=0)
    axis = np.linalg.svd(xy, full_matrices=False)[2][0] if len(rows) > 1 else np.array([1.0, 0.0])
    along = rows[np.argsort(xy @ axis, kind="stable")]
    w = weight[np.searchsorted(rows, along)] if len(rows) else weight
    cum = np.cumsum(w) / max(w.sum(), 1)
    bounds = np.cumsum(fr[order]) / fr[order].sum()
    stretch = np.zeros(len(along), np.int64)
    start = 0
    for j in range(len(order) - 1):  # stretch j ends where its share of the samples is reached, >= 1 tile each
        end = int(np.searchsorted(cum, bounds[j] - 1e-12)) + 1
        end = min(max(end, start + 1), len(along) - (len(order) - 1 - j))
        stretch[start:end] = j
        start = end
    stretch[start:] = len(order) - 1
    keep = np.ones(len(along), bool)
    share = fr[order]
    while True:  # drop, until no two stretches share a point, the larger split's tile of an overlapping pair
        clash = None
        for i in np.flatnonzero(keep):
            other = keep & (stretch != stretch[i])
            hit = np.flatnonzero(other & _overlap(boxes, int(along[i]), along))
            if len(hit):
                clash = (i, int(hit[0]))
                break
        if clash is None:
            break
        i, k = clash
        keep[i if (share[stretch[i]], stretch[i]) >= (share[stretch[k]], stretch[k]) else k] = False
    parts = [along[keep & (stretch == j)] for j in range(len(order))]
    if any(len(p) == 0 for p in parts):
        return None
    out = [np.zeros(0, np.int64) for _ in fr]
    for j, k in enumerate(order):
        out[k] = parts[j]
    return out


def _deal(groups: list[int], weight: dict[int, int], fr: np.ndarray, rng: np.random.Generator) -> list[list[int]]:
    """Deal groups (shuffled by rng) to len(fr) splits: each to the split furthest below its target share
    of the weight; while there are only as many groups left as empty positive splits, those get them."""
    order = [groups[i] for i in rng.permutation(len(groups))]
    total = sum(weight[g] for g in order)
    target = fr / fr.sum() * total
    got = np.zeros(len(fr))
    out: list[list[int]] = [[] for _ in fr]
    for n, g in enumerate(order):
        empty = [k for k in range(len(fr)) if fr[k] > 0 and not out[k]]
        if empty and len(order) - n <= len(empty):
            k = empty[0]
        else:
            k = int(np.argmax(np.where(fr > 0, target - got, -np.inf)))
        out[k].append(g)
        got[k] += weight[g]
    return out


def split_by_tile(dataset: ShardDataset, fractions: Sequence[float] | None = None, seed: int = 0,
                  protocol: str = "random", allow_empty: bool = False, boxes: TileBoxes | None = None
                  ) -> list[ShardDataset]:
    """Split `dataset` into len(fractions) datasets (protocol "paper": train, val, test) so that no map
    point is in two splits (overlapping tiles are grouped), stratified by environment, deterministic from
    the tile ids, boxes and `seed`. Fractions are shares of the samples. See the module docstring.
    `boxes`: the dataset's `tile_boxes`, when the caller has read them already."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol {protocol!r}: expected one of {', '.join(PROTOCOLS)}")
    fr_in = fractions if fractions is not None else ((0.9, 0.1) if protocol == "paper" else (0.8, 0.1, 0.1))
    fr = np.asarray(fr_in, np.float64).reshape(-1)
    if len(fr) == 0 or np.any(~np.isfinite(fr)) or np.any(fr < 0) or fr.sum() <= 0:
        raise ValueError(f"fractions {tuple(fr_in)}: expected non-negative numbers with a positive sum")
    if protocol == "paper" and len(fr) != 2:
        raise ValueError(f"protocol 'paper': fractions {tuple(fr_in)} must be two (train, val) shares of "
                         f"{'+'.join(PAPER_TRAIN)}; the test split is every {'/'.join(PAPER_TEST)} tile")
    tiles = dataset.sample_tiles()
    env = np.array(dataset.tile_environments, dtype=object)
    boxes = boxes if boxes is not None else tile_boxes(dataset)
    if len(boxes.source) != len(dataset.tile_ids):
        raise ValueError(f"boxes of {len(boxes.source)} tiles for a dataset of {len(dataset.tile_ids)}")
    group = tile_groups(boxes)
    cut_split = np.full(len(group), -2, np.int64)  # per tile: its split when its group was cut along the flight
    n_out = len(fr) + (1 if protocol == "paper" else 0)
    names = list(SPLIT_NAMES[:n_out]) if n_out <= 3 else [f"split {k}" for k in range(n_out)]
    split_of_group = np.full(int(group.max()) + 1 if len(group) else 0, -1, np.int64)
    weight_all = np.bincount(group[tiles], minlength=len(split_of_group)) if len(tiles) else np.zeros(0, np.int64)
    first_id: dict[int, str] = {}
    for t in np.argsort(np.array(dataset.tile_ids, dtype=object), kind="stable"):
        first_id.setdefault(int(group[t]), dataset.tile_ids[t])
    present_envs = sorted(set(env[np.unique(tiles)].tolist())) if len(tiles) else []
    sparse: list[str] = []
    for e in present_envs:
        gs = sorted({int(g) for g in np.unique(group[tiles][env[tiles] == e])}, key=lambda g: first_id[g])
        if protocol == "paper" and e in PAPER_TEST:
            split_of_group[gs] = len(fr)
            continue
        if protocol == "paper" and e not in PAPER_TRAIN:
            continue  # "other": in no split of the paper's protocol
        rng = np.random.default_rng([seed, zlib.crc32(e.encode())])
        stretches = None
        if len(gs) < int(np.count_nonzero(fr > 0)):
            # fewer overlap groups than splits (one flight's tiles chain into one group): the largest group is
            # cut along its flight into stretches that share no map point, one per split
            big = max(gs, key=lambda g: (int(weight_all[g]), -gs.index(g)))
            rows = np.unique(tiles[(group[tiles] == big) & (env[tiles] == e)])
            stretches = split_along_flight(boxes, rows, np.bincount(tiles, minlength=len(group))[rows], fr)
        if stretches is not None:
            gs = [g for g in gs if g != big]
            for k, part in enumerate(stretches):
                cut_split[part] = k
            split_of_group[big] = -1
        dealt = _deal(gs, {g: int(weight_all[g]) for g in gs}, fr, rng)
        for k, part in enumerate(dealt):
            split_of_group[part] = k
        if stretches is not None:
            dealt = [d + list(part) for d, part in zip(dealt, stretches)]
        missing = [names[k] for k in range(len(fr)) if fr[k] > 0 and not dealt[k]]
        if missing:
            sparse.append(f"{e} ({len(gs)} group(s); not in {', '.join(missing)})")
    if sparse:
        warnings.warn("split_by_tile: too few groups of overlapping tiles to put every environment in every split: "
                      + "; ".join(sparse), stacklevel=2)
    which = split_of_group[group[tiles]] if len(tiles) else np.zeros(0, np.int64)
    if len(tiles):  # tiles of a cut group: their stretch's split, or none (-1: between stretches)
        which = np.where(split_of_group[group[tiles]] == -1, np.maximum(cut_split[tiles], -1), which)
    g = dataset.global_indices
    out = [dataset.subset(g[which == k]) for k in range(n_out)]
    wanted = list(fr > 0) + ([True] if protocol == "paper" else [])
    empty = [names[k] for k in range(n_out) if wanted[k] and len(out[k]) == 0]
    if empty:
        n_groups = len(np.unique(group[tiles])) if len(tiles) else 0
        why = (f"{len(np.unique(tiles))} tile(s) in {n_groups} group(s) of overlapping tiles, "
               f"environments {present_envs}")
        if protocol == "paper" and names[-1] in empty:
            why += f"; the paper's test split needs {' or '.join(PAPER_TEST)} tiles"
        msg = f"split_by_tile: split(s) {', '.join(empty)} would be empty ({why})"
        if not allow_empty:
            raise ValueError(msg + "; pass allow_empty=True to accept")
        warnings.warn(msg, stacklevel=2)
    return out
