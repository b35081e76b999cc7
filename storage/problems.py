"""What the benchmark's scorer needs of a dataset: the samples of a split, grouped by shard, and per shard the
corridors, boundary states, reference labels and label settings of those rows (one read per dataset per shard).

The dataset is opened through the reader (`ShardDataset`: manifest, paths, structure, layout and attributes of
every shard checked) and split by `split_by_tile` exactly as `allocgen info` and `allocgen report` split it
(default fractions and seed); rows are read here, so the scorer (`pipeline.evaluate`) never sees a file.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from allocgen.storage.dataset import ShardDataset, ShardReadError
from allocgen.storage.manifest import Manifest
from allocgen.storage.splits import SPLIT_NAMES, split_by_tile

SPLITS = (*SPLIT_NAMES, "all")
ROW_FIELDS = ("start", "goal", "hpolys", "n_faces", "n_segments", "ref_times", "total_time", "control_effort",
              "objective", "qp_feasible")
OPTIONAL_FIELDS = ("qp_effort",)  # written by every build (an extra beyond the contract): the labeler's QP effort


@dataclass(frozen=True)
class Limits:
    """The label settings a shard records (root attributes): what the fixed-time QP and the verifier use."""

    kappa: int
    v_max: float
    a_max: float
    j_max: float
    n_res: int
    w_t: float
    M_max: int


@dataclass
class ShardRows:
    """Rows of one shard as the scorer reads them; arrays indexed like `rows`."""

    shard_id: str
    rows: np.ndarray  # (n,) int64 rows in the shard
    environment: list[str]  # environment of each row's tile
    limits: Limits
    fields: dict[str, np.ndarray]  # ROW_FIELDS (and OPTIONAL_FIELDS when stored), stored dtypes

    def corridor(self, i: int) -> list[np.ndarray]:
        """The used polytopes of row i, float64 (F_j, 4)."""
        M, nf, hp = int(self.fields["n_segments"][i]), self.fields["n_faces"][i], self.fields["hpolys"][i]
        return [hp[j, : nf[j]].astype(np.float64) for j in range(M)]


@dataclass
class SplitSamples:
    """The samples of one split: every dataset sample key `SHARD_ID:ROW` with the split's marked, shard layout."""

    folder: Path
    split: str
    protocol: str
    shard_ids: list[str]
    shard_paths: list[Path]
    shard_counts: np.ndarray  # (S,) samples per shard
    selected: dict[str, np.ndarray]  # shard id -> sorted rows of the split
    M_max: int

    @property
    def n_samples(self) -> int:
        return int(sum(len(r) for r in self.selected.values()))

    def keys(self) -> list[str]:
        """The split's sample keys, in shard (manifest) order."""
        return [f"{sid}:{r}" for sid in self.shard_ids for r in self.selected.get(sid, np.zeros(0, np.int64)).tolist()]


def split_samples(folder: Path | str, split: str = "test", protocol: str = "random") -> SplitSamples:
    """The samples of `split` ("train", "val", "test" or "all") of `protocol`, as `allocgen info` splits them.

    ShardReadError for a dataset the reader refuses; ValueError for an unknown split or protocol (and, under the
    paper's protocol, for a test split that would be empty: it needs urban or indoor tiles)."""
    folder = Path(folder)
    if split not in SPLITS:
        raise ValueError(f"split {split!r}: expected one of {', '.join(SPLITS)}")
    ds = ShardDataset(folder)
    manifest = Manifest.load(folder)
    ids = [str(e["id"]) for e in manifest.shards]
    counts = np.array([int(e.get("n_samples", 0)) for e in manifest.shards], np.int64)
    if len(ids) != len(ds.paths) or int(counts.sum()) != int(ds.global_indices.shape[0]):
        raise ShardReadError(f"{folder / 'manifest.json'}: changed while it was read; run again")
    if split == "all":
        g = ds.global_indices
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a small dataset warns of sparse environments; an empty split is said below
            parts = split_by_tile(ds, protocol=protocol, allow_empty=True)
        g = parts[SPLIT_NAMES.index(split)].global_indices
    starts = np.concatenate([[0], np.cumsum(counts)])
    shard = np.searchsorted(starts, g, side="right") - 1
    selected = {ids[s]: np.sort(g[shard == s] - starts[s]) for s in np.unique(shard).tolist()}
    return SplitSamples(folder, split, protocol, ids, list(ds.paths), counts, selected, int(ds.M_max))


def sample_keys(folder: Path | str) -> list[str]:
    """The key `SHARD_ID:ROW` of every sample, indexed by its global sample number (the reader's `index`: shards in
    manifest order), so a trainer names its predictions with `sample_keys(DIR)[index]`."""
    manifest = Manifest.load(Path(folder))
    return [f"{e['id']}:{r}" for e in manifest.shards for r in range(int(e.get("n_samples", 0)))]


def read_rows(samples: SplitSamples, shard_id: str, rows: np.ndarray) -> ShardRows:
    """The scoring inputs of `rows` (sorted, unique) of one shard of `samples`; ShardReadError naming the shard."""
    s = samples.shard_ids.index(shard_id)
    path = samples.shard_paths[s]
    rows = np.asarray(rows, np.int64)
    try:
        if not os.path.isfile(path):
            raise ShardReadError(f"{path}: missing")
        with h5py.File(path, "r") as f:
            a = f.attrs
            limits = Limits(kappa=int(a["kappa"]), v_max=float(a["v_max"]), a_max=float(a["a_max"]),
                            j_max=float(a["j_max"]), n_res=int(a["n_res"]), w_t=float(a["w_t"]), M_max=int(a["M_max"]))
            g = f["samples"]
            n = int(g["tile"].shape[0])
            if len(rows) and (rows[0] < 0 or rows[-1] >= n):
                raise ShardReadError(f"{path}: {n} samples, the manifest says {samples.shard_counts[s]}")
            # whole columns when most rows are wanted (one contiguous read), else the rows
            dense = len(rows) * 2 >= n

            def take(name: str) -> np.ndarray:
                return g[name][()][rows] if dense else g[name][rows]

            fields = {k: take(k) for k in ROW_FIELDS}
            for k in OPTIONAL_FIELDS:
                if k in g:
                    fields[k] = take(k)
            env = [str(x) for x in f["tiles/environment"].asstr()[()]]
            tile = take("tile").astype(np.int64)
    except ShardReadError:
        raise
    except (OSError, KeyError, ValueError, TypeError, IndexError) as e:
        raise ShardReadError(f"{path}: cannot read shard: {type(e).__name__}: {e}") from None
    if len(tile) and (tile.min() < 0 or tile.max() >= len(env)):
        raise ShardReadError(f"{path}: /samples/tile outside 0..{len(env) - 1}")
    for k, v in fields.items():
        if v.dtype.kind == "f" and k != "qp_effort" and not np.isfinite(v).all():  # qp_effort is nan where infeasible
            raise ShardReadError(f"{path}: non-finite values in /samples/{k}")
    M = fields["n_segments"]
    if len(M) and (M.min() < 1 or M.max() > limits.M_max):
        raise ShardReadError(f"{path}: /samples/n_segments outside 1..{limits.M_max}")
    nf, F_max = fields["n_faces"], fields["hpolys"].shape[2]
    used = np.arange(nf.shape[1])[None, :] < M[:, None]
    if nf.size and not np.all(np.where(used, (nf >= 4) & (nf <= F_max), True)):
        raise ShardReadError(f"{path}: /samples/n_faces outside 4..{F_max} in a used polytope")
    return ShardRows(shard_id, rows, [env[t] for t in tile.tolist()], limits, fields)


__all__ = ["Limits", "SPLITS", "ShardRows", "SplitSamples", "read_rows", "sample_keys", "split_samples"]
