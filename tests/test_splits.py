"""storage.splits: no map point in two splits, stratified by environment, empty splits refused, the
paper's protocol, deterministic from tile ids and seed (real shards written by storage.shard)."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from allocgen.storage import split_by_tile as split_from_package
from allocgen.storage.dataset import ShardDataset
from allocgen.storage.manifest import Manifest, shard_entry
from allocgen.storage.shard import write_shard_arrays
from allocgen.storage.splits import split_by_tile, tile_boxes, tile_groups
from synthetic import make_shard_arrays

SIZE = np.array([12.5, 12.5, 5.0])


def _write(folder: Path, shards: list[dict], workflow_sources: list[dict] | None = None,
           reverse: bool = False) -> Path:
    """A dataset of shards, each {"source", "environment", "origins": (T,3)}; 4 samples per tile."""
    manifest = Manifest(name="splits", workflow={"name": "splits", "seed": 0, "sources": workflow_sources or []})
    entries = []
    for k, spec in enumerate(shards):
        sid = f"{spec['source']}-{k:03d}"
        T = len(spec["origins"])
        meta, arrays = make_shard_arrays(k, sid, T, 4, M_max=3, F_max=12, environments=(spec["environment"],))
        arrays["tiles"]["origin"] = np.asarray(spec["origins"], np.float64)
        arrays["tiles"]["source"] = np.array([spec["source"]] * T, dtype=object)
        info = write_shard_arrays(folder / "shards" / f"{sid}.h5", meta, arrays)
        entries.append(shard_entry(sid, info, meta.keys, sources=[spec["source"]], tiles=list(arrays["tiles"]["tile_id"])))
    for e in reversed(entries) if reverse else entries:
        manifest.upsert_shard(e)
    manifest.save(folder)
    return folder


def _chain(n: int, step: float, x0: float = 0.0) -> np.ndarray:
    return np.array([[x0 + i * step, 0.0, 0.0] for i in range(n)])


def _split_tiles(ds: ShardDataset, parts: list[ShardDataset]) -> list[set[str]]:
    return [{ds.tile_ids[t] for t in p.sample_tiles().tolist()} for p in parts]


def _box(ds: ShardDataset) -> dict[str, tuple[str, np.ndarray]]:
    b = tile_boxes(ds)
    return {tid: (b.source[i], b.origin[i]) for i, tid in enumerate(ds.tile_ids)}


@pytest.fixture(scope="module")
def mapped(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two forest maps whose tiles overlap in chains (3 m apart: 76% overlap), plus separate tiles."""
    folder = tmp_path_factory.mktemp("mapped")
    shards = []
    for m in range(2):
        for c in range(3):  # per map, 3 chains of 4 overlapping tiles, chains 40 m apart
            shards.append({"source": f"forest{m}", "environment": "forest", "origins": _chain(4, 3.0, 40.0 * c)})
        shards.append({"source": f"forest{m}", "environment": "forest", "origins": _chain(3, 13.0, 200.0)})  # touching only
    return _write(folder, shards)


def test_no_map_point_in_two_splits(mapped: Path) -> None:
    ds = ShardDataset(mapped)
    parts = split_by_tile(ds, (0.6, 0.2, 0.2), seed=3)
    where = _box(ds)
    tiles = _split_tiles(ds, parts)
    assert all(tiles)
    for a in range(3):
        for b in range(a + 1, 3):
            for ta in tiles[a]:
                for tb in tiles[b]:
                    (sa, oa), (sb, ob) = where[ta], where[tb]
                    overlap = sa == sb and np.all(np.abs(oa - ob) < SIZE)
                    assert not overlap, f"{ta} ({parts and 'split'} {a}) overlaps {tb} (split {b})"
    # the chains are the groups: 4 overlapping tiles each; touching tiles stay apart
    groups = tile_groups(tile_boxes(ds))
    sizes = sorted(np.bincount(groups).tolist())
    assert sizes == [1] * 6 + [4] * 6


def test_random_source_tiles_are_their_own_maps(tmp_path: Path) -> None:
    """Every random tile has origin 0 in its own generated map: none groups with another."""
    shards = [{"source": "sim", "environment": "sim", "origins": np.zeros((3, 3))} for _ in range(3)]
    ds = ShardDataset(_write(tmp_path / "r", shards, workflow_sources=[{"kind": "random", "name": "sim"}]))
    assert len(set(tile_groups(tile_boxes(ds)).tolist())) == 9
    parts = split_by_tile(ds, (0.6, 0.2, 0.2))
    assert [len(p) for p in parts] == [20, 8, 8]  # 9 groups of 4 samples: 5 / 2 / 2
    # the same tiles from a map source (origin 0 everywhere) are one group: they share every point
    ds2 = ShardDataset(_write(tmp_path / "m", [dict(s, source="scan") for s in shards]))
    assert len(set(tile_groups(tile_boxes(ds2)).tolist())) == 1


def test_stratified_by_environment(tmp_path: Path) -> None:
    shards = [{"source": "sim", "environment": "sim", "origins": _chain(16, 20.0)},
              {"source": "forest", "environment": "forest", "origins": _chain(4, 20.0)}]
    ds = ShardDataset(_write(tmp_path / "s", shards, workflow_sources=[{"kind": "random", "name": "sim"}]))
    for seed in range(5):
        parts = split_by_tile(ds, (0.8, 0.1, 0.1), seed=seed)
        for p in parts:  # the old split by tile count put all 4 forest tiles in train for some seeds
            envs = {ds.tile_environments[t] for t in p.sample_tiles().tolist()}
            assert envs == {"sim", "forest"}, (seed, envs)


def test_empty_split_is_refused_or_warned(tmp_path: Path) -> None:
    shards = [{"source": "forest", "environment": "forest", "origins": _chain(2, 20.0)}]
    ds = ShardDataset(_write(tmp_path / "e", shards))
    with pytest.raises(ValueError, match="would be empty"):
        split_by_tile(ds, (0.8, 0.1, 0.1))
    with pytest.warns(UserWarning, match="would be empty"):
        parts = split_by_tile(ds, (0.8, 0.1, 0.1), allow_empty=True)
    assert sum(len(p) for p in parts) == len(ds) and sum(len(p) == 0 for p in parts) == 1
    # three tiles: every split gets one, even though 0.1 of 3 tiles rounds to none
    ds3 = ShardDataset(_write(tmp_path / "e3", [dict(shards[0], origins=_chain(3, 20.0))]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert [len(p) for p in split_by_tile(ds3, (0.8, 0.1, 0.1))] == [4, 4, 4]
    assert [len(p) for p in split_by_tile(ds3, (1.0, 0.0))] == [12, 0]  # a zero fraction may be empty


def test_paper_protocol(tmp_path: Path) -> None:
    shards = [{"source": "sim", "environment": "sim", "origins": np.zeros((6, 3))},
              {"source": "forest", "environment": "forest", "origins": _chain(4, 20.0)},
              {"source": "city", "environment": "urban", "origins": _chain(2, 3.0)},
              {"source": "hall", "environment": "indoor", "origins": _chain(2, 20.0)},
              {"source": "misc", "environment": "other", "origins": _chain(2, 20.0)}]
    ds = ShardDataset(_write(tmp_path / "p", shards, workflow_sources=[{"kind": "random", "name": "sim"}]))
    train, val, test = split_by_tile(ds, protocol="paper", seed=1)
    env = lambda p: {ds.tile_environments[t] for t in p.sample_tiles().tolist()}  # noqa: E731
    assert env(train) == {"sim", "forest"} and env(val) <= {"sim", "forest"} and len(val) > 0
    assert env(test) == {"urban", "indoor"} and len(test) == 16  # every urban and indoor sample
    assert len(train) + len(val) == 40  # "other" is in no split
    no_test = ShardDataset(_write(tmp_path / "q", shards[:2], workflow_sources=[{"kind": "random", "name": "sim"}]))
    with pytest.raises(ValueError, match="test.*urban or indoor"):
        split_by_tile(no_test, protocol="paper")
    with pytest.raises(ValueError, match="protocol"):
        split_by_tile(ds, protocol="leaky")


def test_deterministic_from_tile_ids_and_seed(mapped: Path, tmp_path: Path) -> None:
    ds = ShardDataset(mapped)
    one = _split_tiles(ds, split_by_tile(ds, (0.6, 0.2, 0.2), seed=7))
    again = _split_tiles(ds, split_by_tile(ShardDataset(mapped), (0.6, 0.2, 0.2), seed=7))
    assert one == again
    assert any(_split_tiles(ds, split_by_tile(ds, (0.6, 0.2, 0.2), seed=s)) != one for s in range(8))
    # the same tiles listed in another shard order (another manifest) split the same way
    shards = []
    for m in range(2):
        for c in range(3):
            shards.append({"source": f"forest{m}", "environment": "forest", "origins": _chain(4, 3.0, 40.0 * c)})
        shards.append({"source": f"forest{m}", "environment": "forest", "origins": _chain(3, 13.0, 200.0)})
    rev = ShardDataset(_write(tmp_path / "rev", shards, reverse=True))
    assert rev.tile_ids != ds.tile_ids and sorted(rev.tile_ids) == sorted(ds.tile_ids)
    assert _split_tiles(rev, split_by_tile(rev, (0.6, 0.2, 0.2), seed=7)) == one
    assert split_from_package is split_by_tile


def test_one_flight_of_the_demos_forest_is_split_along_the_flight(tmp_path: Path) -> None:
    """The demo's forest source with 10 tiles (the real tiles stage on the M3ED-like fixture): its tiles chain
    into one overlap group, so forest landed in train only and split_by_tile refused. Now the group is cut
    along the flight: train, val and test each get tiles, and no map point is in two splits."""
    import make_fixtures
    from allocgen.pipeline.sources import load_source
    from allocgen.pipeline.tiles import make_tiles
    from allocgen.pipeline.workflow import load_workflow

    seq = make_fixtures.write_m3ed_sequence(str(tmp_path / "m3ed"))["folder"]
    wf = load_workflow(str(Path(__file__).resolve().parent.parent / "workflows" / "demo.yaml"),
                       ["sources.1.n_tiles=10", f"sources.1.path={seq}"])
    source = wf.sources[1]
    tiles, rejects = make_tiles(wf.tile, source, load_source(source, wf.base_dir), wf.seed, 0, source.n_tiles)
    assert len(tiles) == 10 and not rejects
    ds = ShardDataset(_write(tmp_path / "ds", [{"source": source.name, "environment": "forest",
                                                 "origins": np.array([t.origin for t in tiles[i:i + 5]])}
                                                for i in (0, 5)]))
    assert len(set(tile_groups(tile_boxes(ds)).tolist())) == 1  # one flight, one overlap group
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parts = split_by_tile(ds)
    assert all(len(p) for p in parts), [len(p) for p in parts]
    where = _box(ds)
    tiles_of = _split_tiles(ds, parts)
    for a in range(3):
        for b in range(a + 1, 3):
            for ta in tiles_of[a]:
                for tb in tiles_of[b]:
                    (sa, oa), (sb, ob) = where[ta], where[tb]
                    assert not (sa == sb and np.all(np.abs(oa - ob) < SIZE)), (ta, a, tb, b)
    assert [p.global_indices.tolist() for p in split_by_tile(ds)] == [p.global_indices.tolist() for p in parts]
    assert all(len(p) for p in split_by_tile(ds, (0.9, 0.1)))  # two splits (the paper's train and val) too
