"""PyTorch reader over the shards of a dataset folder.

Usage (batched reads, the fast path: one read per dataset per shard for a whole batch):

    ds = ShardDataset("data/paper")                                   # every shard in manifest.json
    # a) DataLoader batching through __getitems__, batch dict passed through by collate_batch:
    dl = DataLoader(ds, batch_size=256, shuffle=True, num_workers=2, collate_fn=collate_batch)
    # b) a BatchSampler as sampler: each item is a list of indices, ds[list] returns the batch dict:
    dl = DataLoader(ds, batch_size=None, sampler=BatchSampler(RandomSampler(ds), 256, False), num_workers=2)
    # (plain DataLoader(ds) with the default collate works too, slower: per-sample dicts are re-stacked)

    train, val, test = split_by_tile(ds, (0.8, 0.1, 0.1), seed=0)   # storage.splits: no map point in two splits

File handles are opened lazily in each process on first access and reopened when os.getpid()
changes (DataLoader workers after fork); they are never pickled. Uncompressed contiguous datasets
(compression "none") are read with pread at their offsets in the file (not a memory map: a shard
truncated while mapped kills the process with SIGBUS; a short read is a ShardReadError), compressed ones
through h5py fancy indexing (sorted unique rows). At most `max_open_shards` shards are open per process
(LRU); a batch reads the open ones first, and a reopened uncompressed shard is one open.
"""

from __future__ import annotations

import contextlib
import copy
import math
import os
import resource
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

try:  # torch is optional: without it (a base install) batches are numpy arrays
    import torch
    from torch.utils.data import Dataset
    from torch.utils.data._utils.collate import default_collate
except ImportError:  # pragma: no cover - exercised by tests/test_packaging.py's base environment
    torch = None  # type: ignore[assignment]
    Dataset = object  # type: ignore[assignment,misc]
    default_collate = None  # type: ignore[assignment]

from allocgen.storage.atomic import sha256_file
from allocgen.storage.objectstore import ObjectStoreError, is_url, local_path
from allocgen.storage.paths import read_consistently, safe_shard_path, shards_dir_problem
from allocgen.storage.schema import load_schema
from allocgen.storage.validate import (
    ProblemReport,
    all_finite,
    check_layout,
    clip,
    describe_shard,
    entry_attr_problems,
    layout_signature,
    load_manifest_json,
    open_checked,
    shared_attrs,
)

# per-sample fields of at most a few hundred bytes: read once per process into RAM (about 230 bytes a
# sample, 60 MB for 260,000), so a batch gathers them in one numpy call; hpolys and coeffs (kB a
# sample) are read per batch from the shards.
SMALL_FIELDS = ("tile", "start", "goal", "n_faces", "n_segments", "ref_times", "stop_tokens", "total_time",
                "objective", "qp_feasible")
LAYOUTS = ("native", "allocnet", "allocnet-tuple")
BIG_FIELDS = {"native": ("hpolys", "coeffs"), "allocnet": ("hpolys",), "allocnet-tuple": ("hpolys",)}
INT_FIELDS = ("tile", "n_faces", "n_segments")  # returned as int64
RDCC_BYTES = 16 << 20  # HDF5 chunk cache per dataset (compressed shards)
# Open shards per process, one file descriptor each once read (its memory map or its HDF5 file; both
# while a shard is first read). "auto": half of what the process's open-file limit leaves after 128 for
# everything else (64 under `ulimit -n 256`, 448 under 1024), at least 16, at most 4096.
MAX_OPEN_SHARDS = "auto"
AUTO_OPEN = (16, 4096)
AUTO_RESERVE = 128
# Below this soft RLIMIT_NOFILE a DataLoader worker shares its batches' tensors through named shared memory
# (torch's "file_system" strategy) instead of passing a file descriptor per tensor: a batch is ~15 tensors,
# a few batches in flight per worker, and running out of descriptors (EMFILE) there crashes or hangs the
# loader (`ulimit -n 64` with 2 workers did).
FD_SHARING_MIN = 1024
VERIFY = (None, "sha256")


class ShardReadError(ValueError):
    """A shard that cannot be read or holds values no valid shard has; the message names the shard."""


class _ShardReader:
    """Row access to the /samples datasets of one shard, opened in the current process.

    Contiguous uncompressed datasets are read with pread from a plain descriptor of the file (never mapped:
    a file truncated under a map raises SIGBUS; a short read here is a ShardReadError), the rest through
    the HDF5 file; each is opened on first need, and `settle` closes the one a shard does not need, so an
    open shard holds one file descriptor. `layout` (name -> (offset, dtype, shape), or None for "use
    HDF5") outlives the reader, so reopening an uncompressed shard after eviction is one open. `stamp`
    (size, inode, mtime) is the file's at dataset open: a file replaced since is refused.
    """

    def __init__(self, path: Path, stamp: tuple[int, int, int] | None, layout: dict[str, Any],
                 populate: bool = True) -> None:
        self.path = path
        self._stamp = stamp
        self._populate = populate
        self._file: h5py.File | None = None
        self._fd: int | None = None
        self._arrays: dict[str, Any] = {}
        self._layout = layout
        self._check(os.stat(path))

    def _check(self, st: os.stat_result) -> None:
        if self._stamp is not None and (st.st_size, st.st_ino, st.st_mtime_ns) != self._stamp:
            raise ShardReadError(f"{self.path}: changed since the dataset was opened")

    @property
    def file(self) -> h5py.File:
        if self._file is None:
            self._file = h5py.File(self.path, "r", rdcc_nbytes=RDCC_BYTES, rdcc_nslots=10007)
        return self._file

    def _descriptor(self) -> int:
        if self._fd is None:
            fd = os.open(self.path, os.O_RDONLY | os.O_NONBLOCK)  # a FIFO swapped in must not block (refused below)
            try:
                self._check(os.fstat(fd))
                if self._populate:  # first open in a process: read ahead the whole (immutable) shard
                    os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_WILLNEED)
            except BaseException:
                os.close(fd)
                raise
            self._fd = fd
        return self._fd

    def _pread_into(self, out: np.ndarray, offset: int) -> None:
        """Fill `out` (C-contiguous) with the file's bytes at `offset`; a short read is a ShardReadError."""
        fd = self._fd if self._fd is not None else self._descriptor()
        done = os.preadv(fd, [out], offset)  # almost always all of it: the rest is the rare path
        if done == out.nbytes:
            return
        view = memoryview(out).cast("B")
        while done < len(view):
            n = os.preadv(fd, [view[done:]], offset + done)
            if n == 0:
                size = os.fstat(fd).st_size
                raise ShardReadError(f"{self.path}: truncated: {len(view)} bytes wanted at offset {offset}, "
                                     f"the file has {size} (changed while the dataset was open)")
            done += n

    def _pread_rows(self, lay: tuple[int, np.dtype, tuple[int, ...]], rows: np.ndarray) -> np.ndarray:
        """Rows (sorted ascending, may repeat) of a contiguous dataset: one read of their span when they are
        dense in it, else one read per run of consecutive rows (a plain loop: a batch has a few rows per shard,
        where numpy's per-call overhead would cost more than the reads)."""
        offset, dtype, shape = lay
        tail = tuple(shape[1:])
        row_bytes = dtype.itemsize * math.prod(tail)  # not np.prod: its call costs more than a read here
        rl = rows.tolist()
        n = len(rl)
        if n == 0:
            return np.empty((0,) + tail, dtype)
        if rl[0] < 0 or rl[-1] >= shape[0]:
            raise ShardReadError(f"{self.path}: row {rl[-1]} outside 0..{shape[0] - 1}")
        lo, hi = rl[0], rl[-1] + 1
        if hi - lo <= 4 * n:
            block = np.empty((hi - lo,) + tail, dtype)
            self._pread_into(block, offset + lo * row_bytes)
            return block[rows - lo]
        out = np.empty((n,) + tail, dtype)
        i = 0
        while i < n:
            j = i + 1
            while j < n and rl[j] == rl[j - 1] + 1:
                j += 1
            self._pread_into(out[i:j], offset + rl[i] * row_bytes)
            while j < n and rl[j] == rl[j - 1]:  # a repeated row
                out[j] = out[j - 1]
                j += 1
            i = j
        return out

    def settle(self, names: Sequence[str]) -> None:
        """Keep open only what reading `names` needs (the plain descriptor, the HDF5 file, or both)."""
        lays = [self._layout.get(n, "unknown") for n in names]
        for n, lay in zip(names, lays):
            if lay == "unknown":
                self.array(n)
        lays = [self._layout[n] for n in names]
        if all(lay is not None for lay in lays) and self._file is not None:
            self._arrays = {}  # only h5py datasets are kept there
            self._close_file()
        elif all(lay is None for lay in lays) and self._fd is not None:
            self._close_fd()

    def array(self, name: str) -> Any:
        """The layout (offset, dtype, shape) of a contiguous uncompressed dataset, else the h5py dataset."""
        a = self._arrays.get(name)
        if a is None:
            if name not in self._layout:
                ds = self.file["samples"][name]
                offset = ds.id.get_offset() if ds.chunks is None and ds.dtype.kind in "biuf" else None
                readable = offset is not None and ds.size > 0
                self._layout[name] = (offset, ds.dtype, ds.shape) if readable else None
            a = self._layout[name]
            if a is None:
                a = self._arrays[name] = self.file["samples"][name]
        return a

    def read(self, name: str) -> np.ndarray:
        """A whole /samples dataset, in memory."""
        a = self.array(name)
        if isinstance(a, tuple):
            out = np.empty(a[2], a[1])
            self._pread_into(out, a[0])
            return out
        return a[()]

    def take(self, name: str, rows: np.ndarray) -> np.ndarray:
        """Rows (sorted ascending, may repeat) of a /samples dataset."""
        a = self.array(name)
        if isinstance(a, tuple):
            return self._pread_rows(a, rows)
        uniq, inv = np.unique(rows, return_inverse=True)
        lo, hi = int(uniq[0]), int(uniq[-1]) + 1
        block = a[lo:hi][uniq - lo] if hi - lo <= 4 * len(uniq) else a[uniq]
        return block[inv]

    def _close_file(self) -> None:
        if self._file is not None:
            try:
                self._file.close()
            except Exception:  # noqa: BLE001 - closing a handle of a dead process
                pass
            self._file = None

    def _close_fd(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(OSError):
                os.close(self._fd)
            self._fd = None

    def close(self) -> None:
        self._arrays.clear()
        self._close_file()
        self._close_fd()


def _tensor(a: np.ndarray) -> Any:
    """A torch tensor sharing `a`'s memory, or `a` itself when torch is not installed."""
    return torch.from_numpy(a) if torch is not None else a


def _item(batch: dict[str, Any] | tuple, i: int) -> dict[str, Any] | tuple:
    """Sample i of a stacked batch (a dict, or a tuple for layout "allocnet-tuple")."""
    if isinstance(batch, tuple):
        return tuple(v[i] for v in batch)
    return {k: v[i] for k, v in batch.items()}


class SampleBatch(Sequence):
    """What __getitems__ returns: a sequence of per-sample dicts (tuples for layout "allocnet-tuple"), for
    default_collate, carrying the already stacked batch in `.batch` (returned as is by collate_batch)."""

    def __init__(self, batch: dict[str, Any] | tuple) -> None:
        self.batch = batch
        first = batch[0] if isinstance(batch, tuple) else next(iter(batch.values()))
        self._n = len(first)
        self._items: list[Any] = [None] * self._n

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i: int) -> Any:  # type: ignore[override]
        item = self._items[i]
        if item is None:
            item = self._items[i] = _item(self.batch, i)
        return item


def collate_batch(data: Any) -> Any:
    """collate_fn for DataLoader(batch_size=B): passes the stacked batch of __getitems__ through."""
    if isinstance(data, SampleBatch):
        return data.batch
    if isinstance(data, (dict, tuple)):
        return data
    return default_collate(data)


class ShardDataset(Dataset):
    """Map-style dataset over the shards listed in `root`/manifest.json.

    `layout`: "native" -> dict of start, goal (3,kappa), hpolys (M_max,F_max,4), n_faces, n_segments,
    ref_times, stop_tokens, coeffs, total_time, objective, qp_feasible, tile (global tile number, see
    `tile_ids`), index (global sample number, unique), segment_mask (M_max,) and face_mask (M_max,F_max);
    "allocnet" -> what the paper's AllocNet trains on: the seed repo's stacked_hpolys (F_max,4,M_max),
    stacked_state (9,2) [px,vx,ax,py,vy,ay,pz,vz,az] x (start, goal), traj_times (M_max,) and
    stop_tokens (M_max,) (0 before the last segment, 1 from it on), all float32, plus n_segments (),
    segment_mask (M_max,) bool, face_mask (F_max,M_max) bool (the stacked_hpolys rows in use), tile and
    index; "allocnet-tuple" -> the tuple (stacked_hpolys, stacked_state, traj_times), as the seed repo's
    training loop unpacks it (`stacked_hpolys, stacked_state, traj_times = data`).
    Values are torch tensors, or numpy arrays when torch is not installed.
    `environments`: keep only samples of tiles in these environments. `indices`: keep only these
    global sample numbers (positions in the concatenation of the manifest's shards), in this order.

    Opening checks what is cheap for every shard (the manifest against its schema, path, size in bytes,
    HDF5 structure: no links leaving the file, no virtual or external data, declared sizes within the
    file; layout, and root attributes against the manifest entry and the other shards; ids and tile ids
    unique); `verify="sha256"` also reads every shard once to compare its checksum with the manifest.
    Any problem is a ShardReadError of one line naming manifest.json or the shard. At most
    `max_open_shards` shards are open per process (least recently used closed first; "auto": from the
    process's open-file limit, see MAX_OPEN_SHARDS; None: no bound), so any number of shards reads
    under an ordinary open-file limit.
    """

    def __init__(self, root: str | Path, *args: Any, storage_options: dict[str, Any] | None = None,
                 cache_dir: str | Path | None = None, cache_bytes: int | None = None, **kwargs: Any) -> None:
        # A bucket URL (s3://bucket/prefix): one manifest generation and its shards, each downloaded once into the
        # bounded content-addressed cache and checked against its sha256 (storage.cache), then read as a folder.
        self.url: str | None = None
        if is_url(root):
            from allocgen.storage.cache import ObjectCache, snapshot

            try:
                snap = snapshot(str(root), storage_options, ObjectCache(cache_dir, cache_bytes), verify=True, list_foreign=False)
            except ObjectStoreError as exc:
                raise ShardReadError(str(exc)) from None
            self.url, root = snap.url, snap.folder
        root = local_path(root)
        # One generation of the folder: a build replacing shards meanwhile makes a listed file vanish only
        # after the manifest changed, and then the manifest is read again (storage.paths.read_consistently).
        read_consistently(Path(root), lambda: self._open(root, *args, **kwargs))

    def _open(self, root: str | Path, layout: str = "native", environments: Sequence[str] | None = None,
              indices: Sequence[int] | np.ndarray | None = None, verify: str | None = None,
              max_open_shards: int | str | None = MAX_OPEN_SHARDS) -> None:
        if layout not in LAYOUTS:
            raise ValueError(f"layout {layout!r}: expected one of {', '.join(LAYOUTS)}")
        if verify not in VERIFY:
            raise ValueError(f"verify {verify!r}: expected one of {list(VERIFY)}")
        if max_open_shards != "auto" and max_open_shards is not None and (
                not isinstance(max_open_shards, int) or max_open_shards < 1):
            raise ValueError(f"max_open_shards {max_open_shards!r}: expected a positive number, 'auto' or None")
        self.root = Path(root)
        self.layout = layout
        self.environments = tuple(environments) if environments is not None else None
        self.max_open_shards = max_open_shards
        entries = _manifest_entries(self.root)
        self.paths: list[Path] = []
        self._stamps: list[tuple[int, int, int]] = []
        counts, tile_ids, tile_envs, sample_tiles, tile_first = [], [], [], [], []
        dims: tuple[int, int, int] | None = None
        seen_ids: dict[str, int] = {}
        seen_paths: dict[Path, int] = {}
        tile_owner: dict[str, str] = {}
        first: tuple[str, dict[str, Any]] | None = None
        stale = False  # an entry of an earlier build that a running or interrupted build replaces
        signatures: set[tuple] = set()  # layouts that passed the JSON Schema (shared attributes compared below)
        for k, e in enumerate(entries):
            rel = e["path"]
            if e["id"] in seen_ids:
                raise ShardReadError(f"manifest.json: shards/{k}: duplicate shard id {e['id']!r} "
                                     f"(also shards/{seen_ids[e['id']]})")
            seen_ids[e["id"]] = k
            p, why = safe_shard_path(self.root, rel)
            if p is None:
                raise ShardReadError(f"manifest.json: shards/{k}/path {clip(rel, 200)!r}: {why}")
            if p.resolve() in seen_paths:
                raise ShardReadError(f"manifest.json: shards/{k}/path {rel!r}: listed twice "
                                     f"(also shards/{seen_paths[p.resolve()]})")
            seen_paths[p.resolve()] = k
            h = _open_header(p, rel, e, verify, signatures)
            stale = stale or bool(e.get("stale"))
            if first is None:
                first = (rel, h.shared)
            elif h.shared != first[1]:
                differ = sorted(a for a in set(h.shared) | set(first[1]) if h.shared.get(a) != first[1].get(a))
                a = differ[0]
                have = f"= {h.shared[a]}" if a in h.shared else "missing"
                other = f"{first[1][a]}" if a in first[1] else "no such attribute"
                why = ("an unfinished build is replacing the shards (entries marked stale): finish `allocgen build` first"
                       if stale else "not from the same build")
                raise ShardReadError(clip(f"{rel}: attribute {a} {have}, {first[0]} has {other}: {why}"))
            for t in h.tile_ids:
                if t in tile_owner:
                    raise ShardReadError(clip(f"{rel}: tile id {t!r} also in {tile_owner[t]}"))
                tile_owner[t] = rel
            dims = h.dims
            tile_first.append(len(tile_ids))
            sample_tiles.append(h.sample_tile + len(tile_ids))
            tile_ids += h.tile_ids
            tile_envs += h.tile_envs
            counts.append(len(h.sample_tile))
            self.paths.append(p)
            self._stamps.append(h.stamp)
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
        self._readers: OrderedDict[int, _ShardReader] = OrderedDict()
        self._layouts: dict[int, dict[str, Any]] = {}  # per shard: where its datasets are (kept across reopen)
        self._max_open: int | None = None
        self._small: dict[str, np.ndarray] | None = None

    # -- process-local handles -------------------------------------------------------------------
    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_readers"], state["_pid"], state["_small"], state["_layouts"] = OrderedDict(), None, None, {}
        return state

    def _reader(self, s: int) -> _ShardReader:
        """The open reader of shard s in this process; opening one may close the least recently used."""
        pid = os.getpid()
        if self._pid != pid:  # new process (fork): never use the parent's handles
            self._readers, self._pid, self._layouts = OrderedDict(), pid, {}
            self._max_open = _resolve_max_open(self.max_open_shards)
            _share_by_name_under_low_fd_limit()
        r = self._readers.get(s)
        if r is not None:
            self._readers.move_to_end(s)
            return r
        while self._max_open is not None and len(self._readers) >= self._max_open:
            self._readers.popitem(last=False)[1].close()
        layout = self._layouts.setdefault(s, {})
        r = self._readers[s] = _ShardReader(self.paths[s], self._stamps[s], layout, populate=not layout)
        return r

    @property
    def max_open(self) -> int | None:
        """The bound on open shards in this process (max_open_shards, "auto" resolved)."""
        return _resolve_max_open(self.max_open_shards)

    @property
    def open_shards(self) -> int:
        """Shards open in this process now (at most max_open_shards)."""
        return len(self._readers) if self._pid == os.getpid() else 0

    def close(self) -> None:
        if self._pid == os.getpid():
            for r in self._readers.values():
                r.close()
        self._readers = OrderedDict()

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
        new._readers, new._pid = OrderedDict(), None
        return new

    def _small_fields(self) -> dict[str, np.ndarray]:
        """SMALL_FIELDS of every sample, concatenated over shards (loaded on first use, kept across fork)."""
        if self._small is None:
            parts: dict[str, list[np.ndarray]] = {k: [] for k in SMALL_FIELDS}
            for s in range(len(self.paths)):
                with _naming(self.paths[s]):
                    reader = self._reader(s)
                    fields = {k: reader.read(k) for k in SMALL_FIELDS}
                    _check_small(fields, self.M_max, self.F_max)
                    reader.settle(BIG_FIELDS[self.layout])
                for k, v in fields.items():
                    parts[k].append(v.astype(np.int64) + self._tile_first[s] if k == "tile" else v)
            self._small = {k: np.concatenate(v) for k, v in parts.items()}
        return self._small

    def __getitem__(self, i: Any) -> Any:
        if isinstance(i, (list, tuple, np.ndarray)) or (torch is not None and isinstance(i, torch.Tensor)):
            return self.get_batch(i)
        return _item(self.get_batch([int(i)]), 0)

    def __getitems__(self, indices: list[int]) -> SampleBatch:
        return SampleBatch(self.get_batch(indices))

    def get_batch(self, indices: Sequence[int] | np.ndarray | torch.Tensor) -> Any:
        """Stacked tensors (B, ...) for these item indices, in their order: one read per dataset per shard
        (a dict; a tuple for layout "allocnet-tuple")."""
        idx = np.asarray(indices, np.int64).reshape(-1)
        n = len(self._sel)
        if len(idx) and (idx.min() < -n or idx.max() >= n):
            raise IndexError(f"index out of range for dataset of {n} samples")
        g = self._sel[idx]
        small = self._small_fields()
        fields = {"native": SMALL_FIELDS, "allocnet": ("start", "goal", "ref_times", "stop_tokens", "n_segments", "n_faces", "tile"),
                  "allocnet-tuple": ("start", "goal", "ref_times")}[self.layout]
        out: dict[str, np.ndarray] = {k: small[k][g] for k in fields}
        order = np.argsort(g, kind="stable")
        gs = g[order]
        shard = np.searchsorted(self._starts, gs, side="right") - 1
        cut = np.flatnonzero(np.diff(shard)) + 1
        los, his = np.r_[0, cut].tolist(), np.r_[cut, len(gs)].tolist()
        runs = [(int(shard[lo]), lo, hi, gs[lo:hi] - self._starts[shard[lo]]) for lo, hi in zip(los, his) if hi > lo]
        inverse = np.empty_like(order)
        inverse[order] = np.arange(len(order))
        transpose = self.layout != "native"  # hpolys (B,M,F,4) -> (B,F,4,M)
        # gathered in sorted order into contiguous slices, then one permutation to the requested order;
        # shard by shard (all fields of a shard at once), so a bounded set of open shards is not thrashed
        bufs: dict[str, np.ndarray] = {}
        for name in BIG_FIELDS[self.layout]:
            shape = {"hpolys": (self.M_max, self.F_max, 4), "coeffs": (self.M_max, 3, 2 * self.kappa)}[name]
            if transpose:
                shape = (shape[1], shape[2], shape[0])
            bufs[name] = np.empty((len(gs),) + shape, np.float32 if name == "hpolys" else np.float64)
        # shards open in this process first: with more shards in a batch than max_open_shards, the ones
        # a miss evicts are then those already read (a scan in shard order would miss every time)
        runs.sort(key=lambda run: run[0] not in self._readers)
        for s, lo, hi, rows in runs:
            with _naming(self.paths[s]):
                reader = self._reader(s)
                for name, buf in bufs.items():
                    vals = reader.take(name, rows)
                    if not np.isfinite(vals).all():
                        raise ShardReadError(f"non-finite values in /samples/{name}")
                    buf[lo:hi] = vals.transpose(0, 2, 3, 1) if transpose else vals
        for name, buf in bufs.items():
            out[name] = buf[inverse]
        return self._native(out, g) if self.layout == "native" else self._allocnet(out, g)

    def _native(self, a: dict[str, np.ndarray], g: np.ndarray) -> dict[str, Any]:
        a["segment_mask"] = np.arange(self.M_max)[None, :] < a["n_segments"][:, None]
        a["face_mask"] = np.arange(self.F_max)[None, None, :] < a["n_faces"][:, :, None]
        t = {k: _tensor(v.astype(np.int64) if k in INT_FIELDS else v) for k, v in a.items()}
        t["index"] = _tensor(g.copy())
        return t

    def _allocnet(self, a: dict[str, np.ndarray], g: np.ndarray) -> dict[str, Any] | tuple:
        B = len(a["start"])
        # (B,3,kappa) -> p,v,a per axis: rows axis*3 + derivative; columns start, goal
        state = np.stack([a["start"][:, :, :3], a["goal"][:, :, :3]], axis=-1).reshape(B, 9, 2)
        hpolys = _tensor(a["hpolys"])  # already (B, F_max, 4, M_max)
        state_t = _tensor(np.ascontiguousarray(state, np.float32))
        times = _tensor(a["ref_times"].astype(np.float32, copy=False))
        if self.layout == "allocnet-tuple":
            return hpolys, state_t, times
        M = a["n_segments"].astype(np.int64)
        return {
            "stacked_hpolys": hpolys,
            "stacked_state": state_t,
            "traj_times": times,
            "stop_tokens": _tensor(a["stop_tokens"].astype(np.float32)),
            "n_segments": _tensor(M),
            "segment_mask": _tensor(np.arange(self.M_max)[None, :] < M[:, None]),
            "face_mask": _tensor(np.arange(self.F_max)[None, :, None] < a["n_faces"][:, None, :]),  # (B, F_max, M_max)
            "tile": _tensor(a["tile"].astype(np.int64)),
            "index": _tensor(g.copy()),
        }


def _share_by_name_under_low_fd_limit() -> None:
    """In a DataLoader worker under a soft open-file limit below FD_SHARING_MIN: torch's "file_system" sharing
    strategy for what this worker sends (see FD_SHARING_MIN); the main process's strategy is left alone."""
    if torch is None or torch.utils.data.get_worker_info() is None:
        return
    soft = resource.getrlimit(resource.RLIMIT_NOFILE)[0]
    if soft != resource.RLIM_INFINITY and soft < FD_SHARING_MIN:
        torch.multiprocessing.set_sharing_strategy("file_system")


def _resolve_max_open(value: int | str | None) -> int | None:
    """max_open_shards for this process: "auto" from its open-file limit (soft RLIMIT_NOFILE)."""
    if value != "auto":
        return value  # type: ignore[return-value]
    soft = resource.getrlimit(resource.RLIMIT_NOFILE)[0]
    lo, hi = AUTO_OPEN
    return hi if soft == resource.RLIM_INFINITY else min(hi, max(lo, (soft - AUTO_RESERVE) // 2))


def _manifest_entries(root: Path) -> list[dict[str, Any]]:
    """The shard entries of root/manifest.json, checked against its schema (one line naming the key)."""
    manifest, problems = load_manifest_json(root, path_patterns=False)
    problem = shards_dir_problem(root)
    if problem is not None:
        raise ShardReadError(f"{root}: {problem}")
    if problems:
        more = f" (and {len(problems) - 1} more; see `allocgen validate {root}`)" if len(problems) > 1 else ""
        raise ShardReadError(f"{root}/{problems[0]}{more}")
    return manifest["shards"]


@dataclass
class _Header:
    """What opening checks and keeps of one shard (no per-sample data but the tile column)."""

    stamp: tuple[int, int, int]  # size, inode, mtime (ns)
    dims: tuple[int, int, int]
    shared: dict[str, Any]
    tile_ids: list[str]
    tile_envs: list[str]
    sample_tile: np.ndarray


def _open_header(p: Path, rel: str, e: dict[str, Any], verify: str | None, signatures: set[tuple]) -> _Header:
    """Open shard `rel` and run the cheap checks (ShardReadError naming it, the first problem found).

    The JSON Schema runs once per layout_signature (added to `signatures`); the caller compares every
    shard's shared attributes with the first shard's, so the values the schema checks are covered."""
    rep = ProblemReport(rel)
    datasets: dict[str, Any] = {}
    opened = open_checked(p, rep, e.get("bytes"), datasets)  # storage.validate's one checked open of a shard
    if opened is None:
        lines = rep.finish()
        more = f" (and {len(lines) - 1} more; see `allocgen validate`)" if len(lines) > 1 else ""
        raise ShardReadError(clip(lines[0]) + more)
    f, st = opened
    if verify == "sha256":
        try:
            got = sha256_file(p)
        except OSError as exc:
            f.close()
            raise ShardReadError(clip(f"{rel}: cannot read shard: {exc}")) from None
        if got != e["sha256"]:
            f.close()
            raise ShardReadError(f"{rel}: checksum mismatch: file sha256 {got}, manifest {e['sha256']}")
    with f, _naming(rel):
        if not rep.lines:
            desc = describe_shard(f, datasets)
            attrs = desc["attributes"]
            for a, v in attrs.items():
                if not all_finite(v):
                    rep.add(f"attribute {a}: {v} not finite")
            sig = layout_signature(desc)
            if check_layout(desc, rep, schema=sig not in signatures) and not rep.lines:
                signatures.add(sig)
            for line in entry_attr_problems(e, attrs):
                rep.add(line)
        if rep.lines:
            more = f" (and {len(rep.lines) - 1} more; see `allocgen validate`)" if len(rep.lines) > 1 else ""
            raise ShardReadError(clip(rep.lines[0]) + more)
        tile = f["samples/tile"][()].astype(np.int64)
        tile_ids = [str(x) for x in f["tiles/tile_id"].asstr()[()]]
        if len(tile) and (tile.min() < 0 or tile.max() >= len(tile_ids)):
            raise ShardReadError(f"/samples/tile outside 0..{len(tile_ids) - 1}")
        return _Header(stamp=(st.st_size, st.st_ino, st.st_mtime_ns), dims=(int(attrs["M_max"]), int(attrs["F_max"]), int(attrs["kappa"])),
                       shared=shared_attrs(attrs), tile_ids=tile_ids,
                       tile_envs=[str(x) for x in f["tiles/environment"].asstr()[()]], sample_tile=tile)


@contextlib.contextmanager
def _naming(path: str | Path):
    """Turn any read failure inside into a ShardReadError naming the shard (never garbage, never a bare h5py error)."""
    try:
        yield
    except ShardReadError as exc:
        if str(path) in str(exc):
            raise
        raise ShardReadError(clip(f"{path}: {exc}")) from None
    except (OSError, KeyError, ValueError, TypeError, IndexError, RuntimeError) as exc:
        raise ShardReadError(clip(f"{path}: cannot read shard: {type(exc).__name__}: {exc}")) from None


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
    # the masks and labels a training job uses, as validate checks them (vectorised over the shard)
    used = np.arange(M_max)[None, :] < M[:, None]
    checks = (("/samples/n_faces", np.where(used, nf >= 4, nf == 0), "< 4 faces in a polytope or not 0 past n_segments"),
              ("/samples/ref_times", np.where(used, fields["ref_times"] > 0, fields["ref_times"] == 0),
               "not > 0 before n_segments or not 0 past it"),
              ("/samples/stop_tokens", fields["stop_tokens"] == (np.arange(M_max)[None, :] >= M[:, None] - 1),
               "inconsistent with n_segments"))
    for name, ok, what in checks:
        bad = np.flatnonzero(~ok.all(axis=1))
        if len(bad):
            raise ShardReadError(f"{name} row {bad[0]}: {what}")
    s = np.where(used, fields["ref_times"], 0).astype(np.float64).sum(axis=1)
    bad = np.flatnonzero(np.abs(fields["total_time"] - s) > 1e-3 * np.maximum(1.0, s))
    if len(bad):
        raise ShardReadError(f"/samples/total_time row {bad[0]}: {fields['total_time'][bad[0]]}, sum of ref_times {s[bad[0]]:.6g}")


from allocgen.storage.splits import split_by_tile  # noqa: E402,F401 - kept importable from here (moved to storage.splits)
