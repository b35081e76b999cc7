"""PyTorch reader over the shards of a dataset folder.

Usage (batched reads, the fast path: one read per dataset per shard for a whole batch):

    ds = ShardDataset("data/paper")                                   # every shard in manifest.json
    # a) DataLoader batching through __getitems__, batch dict passed through by collate_batch:
    dl = DataLoader(ds, batch_size=256, shuffle=True, num_workers=2, collate_fn=collate_batch)
    # b) a BatchSampler as sampler: each item is a list of indices, ds[list] returns the batch dict:
    dl = DataLoader(ds, batch_size=None, sampler=BatchSampler(RandomSampler(ds), 256, False), num_workers=2)
    # (plain DataLoader(ds) with the default collate works too, slower: per-sample dicts are re-stacked)

    train, val, test = split_by_tile(ds, (0.8, 0.1, 0.1), seed=0)   # no tile in two splits

File handles are opened lazily in each process on first access and reopened when os.getpid()
changes (DataLoader workers after fork); they are never pickled. Uncompressed contiguous datasets
(compression "none") are read through a read-only memory map of the file, compressed ones through
h5py fancy indexing (sorted unique rows).
"""

from __future__ import annotations

import contextlib
import copy
import mmap
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset
from torch.utils.data._utils.collate import default_collate

from storage.manifest import Manifest
from storage.paths import read_consistently, safe_shard_path
from storage.validate import load_schema

# per-sample fields of at most a few hundred bytes: read once per process into RAM (about 230 bytes a
# sample, 60 MB for 260,000), so a batch gathers them in one numpy call; hpolys and coeffs (kB a
# sample) are read per batch from the shards.
SMALL_FIELDS = ("tile", "start", "goal", "n_faces", "n_segments", "ref_times", "stop_tokens", "total_time",
                "objective", "qp_feasible")
BIG_FIELDS = {"native": ("hpolys", "coeffs"), "allocnet": ("hpolys",)}
INT_FIELDS = ("tile", "n_faces", "n_segments")  # returned as int64
RDCC_BYTES = 16 << 20  # HDF5 chunk cache per dataset (compressed shards)


class ShardReadError(ValueError):
    """A shard that cannot be read or holds values no valid shard has; the message names the shard."""


class _ShardReader:
    """Row access to the /samples datasets of one shard, opened in the current process."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.file = h5py.File(path, "r", rdcc_nbytes=RDCC_BYTES, rdcc_nslots=10007)
        self._map: mmap.mmap | None = None
        self._arrays: dict[str, Any] = {}

    def array(self, name: str) -> Any:
        """A numpy view (memory map) for contiguous uncompressed data, else the h5py dataset."""
        a = self._arrays.get(name)
        if a is None:
            ds = self.file["samples"][name]
            offset = ds.id.get_offset() if ds.chunks is None and ds.dtype.kind in "biuf" else None
            if offset is not None and ds.size > 0:
                if self._map is None:
                    with open(self.path, "rb") as fh:
                        # MAP_POPULATE: map the whole (immutable) shard at once instead of faulting per page
                        flags = mmap.MAP_SHARED | getattr(mmap, "MAP_POPULATE", 0)
                        self._map = mmap.mmap(fh.fileno(), 0, flags=flags, prot=mmap.PROT_READ)
                a = np.frombuffer(self._map, dtype=ds.dtype, count=ds.size, offset=offset).reshape(ds.shape)
            else:
                a = ds
            self._arrays[name] = a
        return a

    def take(self, name: str, rows: np.ndarray) -> np.ndarray:
        """Rows (sorted ascending, may repeat) of a /samples dataset."""
        a = self.array(name)
        if isinstance(a, np.ndarray):
            return a[rows]
        uniq, inv = np.unique(rows, return_inverse=True)
        lo, hi = int(uniq[0]), int(uniq[-1]) + 1
        block = a[lo:hi][uniq - lo] if hi - lo <= 4 * len(uniq) else a[uniq]
        return block[inv]

    def close(self) -> None:
        self._arrays.clear()
        try:
            self.file.close()
        except Exception:  # noqa: BLE001 - closing a handle of a dead process
            pass
        if self._map is not None:
            try:
                self._map.close()
            except BufferError:  # views still alive: the map closes when they go
                pass
            self._map = None


class SampleBatch(Sequence):
    """What __getitems__ returns: a sequence of per-sample dicts (for default_collate) carrying the
    already stacked batch in `.batch` (returned as is by collate_batch)."""

    def __init__(self, batch: dict[str, torch.Tensor]) -> None:
        self.batch = batch
        self._n = len(next(iter(batch.values())))
        self._items: list[dict[str, torch.Tensor] | None] = [None] * self._n

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:  # type: ignore[override]
        item = self._items[i]
        if item is None:
            item = self._items[i] = {k: v[i] for k, v in self.batch.items()}
        return item


def collate_batch(data: Any) -> Any:
    """collate_fn for DataLoader(batch_size=B): passes the stacked batch of __getitems__ through."""
    if isinstance(data, SampleBatch):
        return data.batch
    if isinstance(data, dict):
        return data
    return default_collate(data)


class ShardDataset(Dataset):
    """Map-style dataset over the shards listed in `root`/manifest.json.

    `layout`: "native" -> dict of start, goal (3,kappa), hpolys (M_max,F_max,4), n_faces, n_segments,
    ref_times, stop_tokens, coeffs, total_time, objective, qp_feasible, tile (global tile number, see
    `tile_ids`), index (global sample number, unique), segment_mask (M_max,) and face_mask (M_max,F_max);
    "allocnet" -> the seed repo's stacked_hpolys (F_max,4,M_max), stacked_state (9,2)
    [px,vx,ax,py,vy,ay,pz,vz,az] x (start, goal) and traj_times (M_max,), float32.
    `environments`: keep only samples of tiles in these environments. `indices`: keep only these
    global sample numbers (positions in the concatenation of the manifest's shards), in this order.
    """

    def __init__(self, root: str | Path, *args: Any, **kwargs: Any) -> None:
        # One generation of the folder: a build replacing shards meanwhile makes a listed file vanish only
        # after the manifest changed, and then the manifest is read again (storage.paths.read_consistently).
        read_consistently(Path(root), lambda: self._open(root, *args, **kwargs))

    def _open(self, root: str | Path, layout: str = "native", environments: Sequence[str] | None = None,
              indices: Sequence[int] | np.ndarray | None = None) -> None:
        if layout not in ("native", "allocnet"):
            raise ValueError(f"layout {layout!r}: expected 'native' or 'allocnet'")
        self.root = Path(root)
        self.layout = layout
        self.environments = tuple(environments) if environments is not None else None
        manifest = Manifest.load(self.root)
        self.paths: list[Path] = []
        counts, tile_ids, tile_envs, sample_tiles, tile_first = [], [], [], [], []
        dims: tuple[int, int, int] | None = None
        for e in manifest.shards:
            p, why = safe_shard_path(self.root, e["path"])
            if p is None:
                raise ValueError(f"{e['path']}: {why}")
            try:
                f = h5py.File(p, "r")
            except OSError as exc:
                raise ShardReadError(f"{e['path']}: cannot read shard: {exc}") from None
            with f, _naming(e["path"]):
                d = (int(f.attrs["M_max"]), int(f.attrs["F_max"]), int(f.attrs["kappa"]))
                if dims is not None and d != dims:
                    raise ValueError(f"{e['path']}: (M_max, F_max, kappa) {d} differs from {dims} of earlier shards")
                dims = d
                tile = f["samples/tile"][()].astype(np.int64)
                tile_first.append(len(tile_ids))
                sample_tiles.append(tile + len(tile_ids))
                tile_ids += [str(x) for x in f["tiles/tile_id"].asstr()[()]]
                tile_envs += [str(x) for x in f["tiles/environment"].asstr()[()]]
                counts.append(len(tile))
            self.paths.append(p)
        self.M_max, self.F_max, self.kappa = dims if dims is not None else (0, 0, 0)
        self.tile_ids: list[str] = tile_ids
        self.tile_environments: list[str] = tile_envs
        self._tile_first = np.array(tile_first, np.int64)
        self._starts = np.zeros(len(counts) + 1, np.int64)
        np.cumsum(counts, out=self._starts[1:])
        self._sample_tile = np.concatenate(sample_tiles) if sample_tiles else np.zeros(0, np.int64)
        sel = np.arange(self._starts[-1]) if indices is None else np.asarray(indices, np.int64).reshape(-1)
        if len(sel) and (sel.min() < 0 or sel.max() >= self._starts[-1]):
            raise IndexError(f"indices out of range [0, {self._starts[-1]})")
        if self.environments is not None:
            allowed = set(load_schema("shard").get("x-environments", []))
            unknown = set(self.environments) - allowed
            if unknown:
                raise ValueError(f"unknown environments {sorted(unknown)}; expected some of {sorted(allowed)}")
            keep_tile = np.isin(np.array(tile_envs, dtype=object), list(self.environments))
            sel = sel[keep_tile[self._sample_tile[sel]]] if len(sel) else sel
        self._sel = sel
        self._pid: int | None = None
        self._readers: dict[int, _ShardReader] = {}
        self._small: dict[str, np.ndarray] | None = None

    # -- process-local handles -------------------------------------------------------------------
    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_readers"], state["_pid"], state["_small"] = {}, None, None
        return state

    def _reader(self, s: int) -> _ShardReader:
        pid = os.getpid()
        if self._pid != pid:  # new process (fork): never use the parent's handles
            self._readers, self._pid = {}, pid
        r = self._readers.get(s)
        if r is None:
            r = self._readers[s] = _ShardReader(self.paths[s])
        return r

    def close(self) -> None:
        if self._pid == os.getpid():
            for r in self._readers.values():
                r.close()
        self._readers = {}

    # -- indexing --------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._sel)

    @property
    def global_indices(self) -> np.ndarray:
        """Global sample numbers of this dataset's items, in item order."""
        return self._sel

    def sample_tiles(self) -> np.ndarray:
        """Global tile number of every item."""
        return self._sample_tile[self._sel]

    def subset(self, indices: np.ndarray) -> ShardDataset:
        """A dataset of the given global sample numbers sharing this one's metadata (no re-scan)."""
        new = copy.copy(self)
        new._sel = np.asarray(indices, np.int64)
        new._readers, new._pid = {}, None
        return new

    def _small_fields(self) -> dict[str, np.ndarray]:
        """SMALL_FIELDS of every sample, concatenated over shards (loaded on first use, kept across fork)."""
        if self._small is None:
            parts: dict[str, list[np.ndarray]] = {k: [] for k in SMALL_FIELDS}
            for s in range(len(self.paths)):
                with _naming(self.paths[s]):
                    grp = self._reader(s).file["samples"]
                    fields = {k: grp[k][()] for k in SMALL_FIELDS}
                    _check_small(fields, self.M_max, self.F_max)
                for k, v in fields.items():
                    parts[k].append(v.astype(np.int64) + self._tile_first[s] if k == "tile" else v)
            self._small = {k: np.concatenate(v) for k, v in parts.items()}
        return self._small

    def __getitem__(self, i: Any) -> dict[str, torch.Tensor]:
        if isinstance(i, (list, tuple, np.ndarray, torch.Tensor)):
            return self.get_batch(i)
        batch = self.get_batch([int(i)])
        return {k: v[0] for k, v in batch.items()}

    def __getitems__(self, indices: list[int]) -> SampleBatch:
        return SampleBatch(self.get_batch(indices))

    def get_batch(self, indices: Sequence[int] | np.ndarray | torch.Tensor) -> dict[str, torch.Tensor]:
        """Stacked tensors (B, ...) for these item indices, in their order: one read per dataset per shard."""
        idx = np.asarray(indices, np.int64).reshape(-1)
        n = len(self._sel)
        if len(idx) and (idx.min() < -n or idx.max() >= n):
            raise IndexError(f"index out of range for dataset of {n} samples")
        g = self._sel[idx]
        small = self._small_fields()
        fields = SMALL_FIELDS if self.layout == "native" else ("start", "goal", "ref_times")
        out: dict[str, np.ndarray] = {k: small[k][g] for k in fields}
        order = np.argsort(g, kind="stable")
        gs = g[order]
        shard = np.searchsorted(self._starts, gs, side="right") - 1
        cut = np.flatnonzero(np.diff(shard)) + 1
        los, his = np.r_[0, cut].tolist(), np.r_[cut, len(gs)].tolist()
        runs = [(int(shard[lo]), lo, hi, gs[lo:hi] - self._starts[shard[lo]]) for lo, hi in zip(los, his) if hi > lo]
        inverse = np.empty_like(order)
        inverse[order] = np.arange(len(order))
        transpose = self.layout == "allocnet"  # hpolys (B,M,F,4) -> (B,F,4,M)
        for name in BIG_FIELDS[self.layout]:
            shape = {"hpolys": (self.M_max, self.F_max, 4), "coeffs": (self.M_max, 3, 2 * self.kappa)}[name]
            if transpose:
                shape = (shape[1], shape[2], shape[0])
            # gathered in sorted order into contiguous slices, then one permutation to the requested order
            buf = np.empty((len(gs),) + shape, np.float32 if name == "hpolys" else np.float64)
            for s, lo, hi, rows in runs:
                with _naming(self.paths[s]):
                    vals = self._reader(s).take(name, rows)
                    if not np.isfinite(vals).all():
                        raise ShardReadError(f"non-finite values in /samples/{name}")
                buf[lo:hi] = vals.transpose(0, 2, 3, 1) if transpose else vals
            out[name] = buf[inverse]
        return self._native(out, g) if self.layout == "native" else self._allocnet(out)

    def _native(self, a: dict[str, np.ndarray], g: np.ndarray) -> dict[str, torch.Tensor]:
        a["segment_mask"] = np.arange(self.M_max)[None, :] < a["n_segments"][:, None]
        a["face_mask"] = np.arange(self.F_max)[None, None, :] < a["n_faces"][:, :, None]
        t = {k: torch.from_numpy(v.astype(np.int64) if k in INT_FIELDS else v) for k, v in a.items()}
        t["index"] = torch.from_numpy(g.copy())
        return t

    def _allocnet(self, a: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        B = len(a["start"])
        # (B,3,kappa) -> p,v,a per axis: rows axis*3 + derivative; columns start, goal
        state = np.stack([a["start"][:, :, :3], a["goal"][:, :, :3]], axis=-1).reshape(B, 9, 2)
        return {
            "stacked_hpolys": torch.from_numpy(a["hpolys"]),  # already (B, F_max, 4, M_max)
            "stacked_state": torch.from_numpy(np.ascontiguousarray(state, np.float32)),
            "traj_times": torch.from_numpy(a["ref_times"].astype(np.float32, copy=False)),
        }


@contextlib.contextmanager
def _naming(path: str | Path):
    """Turn any read failure inside into a ShardReadError naming the shard (never garbage, never a bare h5py error)."""
    try:
        yield
    except ShardReadError as exc:
        if str(path) in str(exc):
            raise
        raise ShardReadError(f"{path}: {exc}") from None
    except (OSError, KeyError, ValueError, TypeError) as exc:
        raise ShardReadError(f"{path}: cannot read shard: {type(exc).__name__}: {exc}") from None


def _check_small(fields: dict[str, np.ndarray], M_max: int, F_max: int) -> None:
    """The per-sample fields every valid shard satisfies (cheap: done once per shard per process)."""
    M = fields["n_segments"]
    if len(M) and (M.min() < 1 or M.max() > M_max):
        raise ShardReadError(f"/samples/n_segments outside 1..{M_max}")
    nf = fields["n_faces"]
    if nf.size and (nf.min() < 0 or nf.max() > F_max):
        raise ShardReadError(f"/samples/n_faces outside 0..{F_max}")
    for k, v in fields.items():
        if v.dtype.kind == "f" and not np.isfinite(v).all():
            raise ShardReadError(f"non-finite values in /samples/{k}")


def split_by_tile(dataset: ShardDataset, fractions: Sequence[float] = (0.8, 0.1, 0.1), seed: int = 0
                  ) -> list[ShardDataset]:
    """Split into len(fractions) datasets by tile: tiles (sorted by id, shuffled with `seed`) are cut by
    the fractions of the tile count, so no tile is in two splits and every sample is in one."""
    fr = np.asarray(fractions, np.float64)
    if len(fr) == 0 or np.any(fr < 0) or fr.sum() <= 0:
        raise ValueError(f"fractions {tuple(fractions)}: expected non-negative numbers with a positive sum")
    tiles = dataset.sample_tiles()
    present = np.unique(tiles)
    ids = np.array([dataset.tile_ids[t] for t in present], dtype=object)
    present = present[np.argsort(ids, kind="stable")]
    perm = present[np.random.default_rng(seed).permutation(len(present))]
    cuts = np.round(np.cumsum(fr) / fr.sum() * len(perm)).astype(int)
    split_of_tile = np.empty(len(dataset.tile_ids), np.int64)
    for k, (lo, hi) in enumerate(zip(np.r_[0, cuts[:-1]], cuts)):
        split_of_tile[perm[lo:hi]] = k
    which = split_of_tile[tiles] if len(tiles) else tiles
    g = dataset.global_indices
    return [dataset.subset(g[which == k]) for k in range(len(fr))]
