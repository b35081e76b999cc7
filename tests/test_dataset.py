"""The PyTorch reader: epochs see every sample once, layouts match the stored arrays, splits, filters."""

from __future__ import annotations

import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from torch.utils.data import BatchSampler, DataLoader, RandomSampler

from allocgen.storage.atomic import sha256_file
from allocgen.storage.dataset import SampleBatch, ShardDataset, collate_batch, split_by_tile
from allocgen.storage.manifest import Manifest
from allocgen.storage.shard import STR_DTYPE, read_shard
from synthetic import make_dataset

REPO = Path(__file__).resolve().parent.parent

N_SHARDS, N_TILES, PER_TILE = 4, 3, 10  # 120 samples, 12 tiles


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("ds")
    make_dataset(folder / "none", N_SHARDS, N_TILES, PER_TILE, M_max=6, F_max=24, compression="none", seed=5)
    make_dataset(folder / "gzip", N_SHARDS, N_TILES, PER_TILE, M_max=6, F_max=24, compression="gzip", seed=5)
    return folder


def _stored(folder: Path) -> dict[str, np.ndarray]:
    """All /samples arrays concatenated over shards in manifest order, plus global tile ids/envs."""
    parts = [read_shard(folder / "shards" / f"s{k:04d}.h5") for k in range(N_SHARDS)]
    out = {k: np.concatenate([p["samples"][k] for p in parts]) for k in ("start", "goal", "hpolys", "n_faces",
           "n_segments", "ref_times", "stop_tokens", "coeffs", "total_time", "objective", "qp_feasible", "query")}
    out["tile_id"] = np.concatenate([p["tiles"]["tile_id"][p["samples"]["tile"]] for p in parts])
    out["environment"] = np.concatenate([p["tiles"]["environment"][p["samples"]["tile"]] for p in parts])
    return out


def test_native_values_match_stored(root: Path) -> None:
    ref = _stored(root / "none")
    for comp in ("none", "gzip"):
        ds = ShardDataset(root / comp)
        assert len(ds) == N_SHARDS * N_TILES * PER_TILE
        idx = np.random.default_rng(0).permutation(len(ds))[:50].tolist() + [7, 7, 0]
        b = ds.get_batch(idx)
        assert b["index"].tolist() == idx
        for k in ("start", "goal", "hpolys", "n_faces", "n_segments", "ref_times", "stop_tokens", "coeffs",
                  "total_time", "objective", "qp_feasible"):
            np.testing.assert_array_equal(b[k].numpy(), ref[k][idx], err_msg=f"{comp} {k}")
        assert b["coeffs"].dtype == torch.float64 and b["hpolys"].dtype == torch.float32
        assert [ds.tile_ids[t] for t in b["tile"].tolist()] == list(ref["tile_id"][idx])
        M = ref["n_segments"][idx]
        assert b["segment_mask"].sum(1).tolist() == M.tolist()
        assert b["face_mask"].sum((1, 2)).tolist() == ref["n_faces"][idx].sum(1).tolist()
        one = ds[idx[3]]
        assert one["hpolys"].shape == (6, 24, 4) and int(one["index"]) == idx[3]
        np.testing.assert_array_equal(one["ref_times"].numpy(), ref["ref_times"][idx[3]])


def test_allocnet_layout(root: Path) -> None:
    """The paper's tensors, stop tokens and masks included, so a trainer computes nothing from raw fields."""
    ref = _stored(root / "none")
    ds = ShardDataset(root / "gzip", layout="allocnet")
    idx = [3, 100, 42, 55]
    b = ds.get_batch(idx)
    assert set(b) == {"stacked_hpolys", "stacked_state", "traj_times", "stop_tokens", "n_segments", "segment_mask",
                      "face_mask", "tile", "index"}
    assert b["stacked_hpolys"].shape == (4, 24, 4, 6) and b["stacked_state"].shape == (4, 9, 2)
    assert all(b[k].dtype == torch.float32 for k in ("stacked_hpolys", "stacked_state", "traj_times", "stop_tokens"))
    assert b["segment_mask"].dtype == torch.bool and b["face_mask"].shape == (4, 24, 6)
    for j, n in enumerate(idx):
        for m in range(6):
            for f in (0, 5, 23):
                np.testing.assert_array_equal(b["stacked_hpolys"][j, f, :, m].numpy(), ref["hpolys"][n, m, f])
            assert b["face_mask"][j, :, m].sum() == ref["n_faces"][n, m]
            # a masked-in face row is a real face (non-zero normal), a masked-out one is padding
            rows = b["stacked_hpolys"][j, :, :3, m].norm(dim=1) > 0
            assert torch.equal(rows, b["face_mask"][j, :, m])
        for axis in range(3):
            for d in range(3):  # rows [px,vx,ax,py,vy,ay,pz,vz,az]
                assert b["stacked_state"][j, 3 * axis + d, 0] == ref["start"][n, axis, d]
                assert b["stacked_state"][j, 3 * axis + d, 1] == ref["goal"][n, axis, d]
        np.testing.assert_array_equal(b["traj_times"][j].numpy(), ref["ref_times"][n])
        M = int(ref["n_segments"][n])
        assert int(b["n_segments"][j]) == M and b["segment_mask"][j].tolist() == [i < M for i in range(6)]
        assert b["stop_tokens"][j].tolist() == [float(i >= M - 1) for i in range(6)]
        assert torch.equal(b["segment_mask"][j], b["traj_times"][j] > 0)
        assert int(b["index"][j]) == n


def test_allocnet_tuple_layout_unpacks_like_the_seed_loop(root: Path) -> None:
    ref = _stored(root / "none")
    ds = ShardDataset(root / "none", layout="allocnet-tuple")
    dicts = ShardDataset(root / "none", layout="allocnet")
    seen = 0
    for data in DataLoader(ds, batch_size=16, shuffle=False, num_workers=2, collate_fn=collate_batch):
        stacked_hpolys, stacked_state, traj_times = data
        want = dicts.get_batch(list(range(seen, seen + len(traj_times))))
        assert torch.equal(stacked_hpolys, want["stacked_hpolys"]) and torch.equal(stacked_state, want["stacked_state"])
        np.testing.assert_array_equal(traj_times.numpy(), ref["ref_times"][seen:seen + len(traj_times)])
        seen += len(traj_times)
    assert seen == len(ds)
    # per-sample form, re-stacked by the default collate (the seed repository's DataLoader call)
    stacked_hpolys, stacked_state, traj_times = next(iter(DataLoader(ds, batch_size=4)))
    assert stacked_hpolys.shape == (4, 24, 4, 6) and stacked_state.shape == (4, 9, 2) and traj_times.shape == (4, 6)
    one = ds[5]
    assert isinstance(one, tuple) and one[2].shape == (6,)


def test_dataloader_epoch_sees_every_sample_once(root: Path) -> None:
    ds = ShardDataset(root / "gzip")
    ds[0]  # handles opened in the parent must not leak into the forked workers
    seen: list[tuple[str, int]] = []
    indices: list[int] = []
    ref = _stored(root / "gzip")
    for b in DataLoader(ds, num_workers=2, shuffle=True):  # batch_size 1: __getitems__ + default_collate
        assert b["hpolys"].shape == (1, 6, 24, 4)
        i = int(b["index"][0])
        indices.append(i)
        seen.append((ds.tile_ids[int(b["tile"][0])], i))
        np.testing.assert_array_equal(b["ref_times"][0].numpy(), ref["ref_times"][i])
    assert sorted(indices) == list(range(len(ds)))
    assert indices != sorted(indices)  # shuffled
    assert len(set(seen)) == len(ds)


def test_batch_sampler_and_collate(root: Path) -> None:
    ds = ShardDataset(root / "none", layout="allocnet")
    sampler = BatchSampler(RandomSampler(ds, generator=torch.Generator().manual_seed(1)), 32, False)
    batches = list(DataLoader(ds, batch_size=None, sampler=sampler, num_workers=2))
    assert [len(b["traj_times"]) for b in batches] == [32, 32, 32, 24]
    ref = _stored(root / "none")
    times = np.concatenate([b["traj_times"].numpy() for b in batches])
    assert sorted(map(tuple, times.tolist())) == sorted(map(tuple, ref["ref_times"].tolist()))
    # batch_size=B uses __getitems__: collate_batch passes the stacked batch through
    nat = ShardDataset(root / "none")
    got = next(iter(DataLoader(nat, batch_size=16, shuffle=False, collate_fn=collate_batch)))
    assert got["index"].tolist() == list(range(16)) and got["hpolys"].shape == (16, 6, 24, 4)
    items = nat.__getitems__([5, 1])
    assert isinstance(items, SampleBatch) and len(items) == 2 and int(items[1]["index"]) == 1


@pytest.mark.filterwarnings("ignore:split_by_tile")  # 12 tiles over 5 environments: some miss a split
def test_split_by_tile(root: Path) -> None:
    """Disjoint, complete, deterministic (storage.splits has the leakage properties, tests/test_splits.py)."""
    ds = ShardDataset(root / "none")
    splits = split_by_tile(ds, (0.5, 0.25, 0.25), seed=0)
    tiles = [set(s.sample_tiles().tolist()) for s in splits]
    assert all(tiles) and sum(len(t) for t in tiles) == 12
    assert not (tiles[0] & tiles[1] or tiles[0] & tiles[2] or tiles[1] & tiles[2])
    assert sorted(np.concatenate([s.global_indices for s in splits]).tolist()) == list(range(len(ds)))
    again = split_by_tile(ShardDataset(root / "none"), (0.5, 0.25, 0.25), seed=0)
    assert [s.global_indices.tolist() for s in again] == [s.global_indices.tolist() for s in splits]
    b = splits[1].get_batch(list(range(len(splits[1]))))
    assert set(b["tile"].tolist()) == tiles[1]


def test_environment_filter(root: Path) -> None:
    ref = _stored(root / "none")
    ds = ShardDataset(root / "none", environments=["forest", "urban"])
    want = np.flatnonzero(np.isin(ref["environment"], ["forest", "urban"]))
    assert 0 < len(ds) < len(ref["environment"])
    assert ds.global_indices.tolist() == want.tolist()
    b = ds.get_batch(list(range(len(ds))))
    assert {ds.tile_environments[t] for t in b["tile"].tolist()} == {"forest", "urban"}
    with pytest.raises(ValueError, match="unknown environments"):
        ShardDataset(root / "none", environments=["moon"])
    sub = ShardDataset(root / "none", environments=["forest"], indices=want[::2])
    assert set(sub.global_indices.tolist()) <= set(want.tolist())


def test_pickle_drops_handles(root: Path) -> None:
    ds = ShardDataset(root / "none")
    before = ds.get_batch([1, 2, 3])
    clone = pickle.loads(pickle.dumps(ds))
    assert clone._readers == {}
    after = clone.get_batch([1, 2, 3])
    for k in before:
        assert torch.equal(before[k], after[k])


# ----------------------------------------------------------------------------- bounded open files

N_MANY = 300


def many_shards(folder: Path, n: int) -> None:
    """n valid 2-sample shards: one written by the writer, the rest copies given their own id and tile ids."""
    make_dataset(folder, n_shards=1, n_tiles=1, per_tile=2, M_max=3, F_max=8, seed=9)
    m = Manifest.load(folder)
    first = m.shards[0]
    for k in range(1, n):
        sid = f"s{k:04d}"
        p = folder / "shards" / f"{sid}.h5"
        shutil.copy(folder / first["path"], p)
        with h5py.File(p, "r+") as f:
            f.attrs["shard_id"] = sid
            del f["tiles/tile_id"]
            f["tiles"].create_dataset("tile_id", data=np.array([f"{sid}-t000"], dtype=object), dtype=STR_DTYPE)
        m.shards.append(dict(first, id=sid, path=f"shards/{sid}.h5", tiles=[f"{sid}-t000"], sha256=sha256_file(p),
                             bytes=p.stat().st_size))
    m.save(folder)


@pytest.fixture(scope="module")
def many(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("many") / "ds"
    many_shards(folder, N_MANY)
    return folder


def _open_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


def test_open_shards_are_bounded(many: Path) -> None:
    """Reading every shard keeps at most max_open_shards open (1 descriptor each), least recently used
    closed first, and serves the stored values (every shard holds the first one's two samples)."""
    stored = read_shard(many / "shards" / "s0000.h5")["samples"]
    base = _open_fds()
    ds = ShardDataset(many, max_open_shards=8)
    assert _open_fds() == base  # opening checks every shard and keeps none open
    order = np.random.default_rng(0).permutation(len(ds))
    for i in range(0, len(ds), 50):
        b = ds.get_batch(order[i:i + 50])
        assert ds.open_shards <= 8 and _open_fds() <= base + 8  # one descriptor per open shard
        for k in ("hpolys", "coeffs", "ref_times", "n_segments"):
            np.testing.assert_array_equal(b[k].numpy(), stored[k][order[i:i + 50] % 2], err_msg=k)
    assert ds.open_shards == 8
    ds.close()
    assert _open_fds() == base


@pytest.mark.e2e  # a DataLoader with worker processes, in a subprocess under a file limit
def test_dataloader_reads_any_number_of_shards_under_a_low_file_limit(many: Path) -> None:
    """300 shards through DataLoader(num_workers=2) with RLIMIT_NOFILE 256 (unbounded: 600 descriptors a
    worker, and the workers hang or fail): the epoch completes and sees every sample once."""
    code = f"""
import resource, sys
resource.setrlimit(resource.RLIMIT_NOFILE, (256, 256))
import numpy as np, torch
from torch.utils.data import DataLoader
from allocgen.storage.dataset import ShardDataset, collate_batch
ds = ShardDataset(sys.argv[1])
assert ds.max_open == 64, ds.max_open  # "auto" under this limit
seen = torch.cat([b["index"] for b in DataLoader(ds, batch_size=64, shuffle=True, num_workers=2,
                                                    collate_fn=collate_batch, timeout=60)])
assert sorted(seen.tolist()) == list(range(len(ds))) == list(range({2 * N_MANY})), len(seen)
print("read", len(seen))
"""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    r = subprocess.run([sys.executable, "-c", code, str(many)], capture_output=True, text=True, timeout=240, env=env)
    assert r.returncode == 0 and f"read {2 * N_MANY}" in r.stdout, r.stderr[-2000:]
