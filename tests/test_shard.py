"""Shard writer/reader and manifest: round trips, padding, atomicity."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import jsonschema
import numpy as np
import pytest

from allocgen.pipeline.records import Label
from allocgen.storage.atomic import sha256_file
from allocgen.storage.manifest import Manifest, shard_entry
from allocgen.storage.schema import load_schema
from allocgen.storage.shard import (
    SCHEMA_VERSION,
    ShardWriteError,
    arrays_to_records,
    read_shard,
    write_shard,
    write_shard_arrays,
)
from allocgen.storage.validate import validate_shard
from synthetic import make_records, make_shard_arrays


@pytest.mark.parametrize("compression", ["none", "gzip", "lzf"])
def test_round_trip_records(tmp_path: Path, compression: str) -> None:
    meta, tiles, samples, rejects = make_records(7, n_tiles=3, per_tile=5, M_max=6, F_max=40, kappa=3)
    info = write_shard(tmp_path / "a.h5", meta, tiles, samples, rejects, compression=compression)
    assert (info.n_samples, info.n_rejects) == (15, len(rejects))
    assert info.sha256 == sha256_file(tmp_path / "a.h5")
    assert info.bytes == (tmp_path / "a.h5").stat().st_size
    data = read_shard(tmp_path / "a.h5")
    assert data["attrs"]["schema_version"] == SCHEMA_VERSION
    assert data["attrs"]["n_samples"] == 15
    meta2, tiles2, samples2, rejects2 = arrays_to_records(data)
    assert meta2 == meta
    assert [t.tile_id for t in tiles2] == [t.tile_id for t in tiles]
    for a, b in zip(tiles, tiles2):
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.origin, b.origin)
        assert (a.environment, a.source) == (b.environment, b.source)
    assert rejects2 == rejects
    for a, b in zip(samples, samples2):
        assert (a.tile, a.query.index) == (b.tile, b.query.index)
        np.testing.assert_allclose(a.query.start, b.query.start, rtol=1e-6)
        np.testing.assert_allclose(a.query.goal, b.query.goal, rtol=1e-6)
        np.testing.assert_allclose(a.path, b.path, rtol=1e-6)
        assert a.corridor.n_segments == b.corridor.n_segments
        for h1, h2 in zip(a.corridor.hpolys, b.corridor.hpolys):
            assert h1.shape == h2.shape
            np.testing.assert_allclose(h1, h2, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(a.label.ref_times, b.label.ref_times, rtol=1e-6)
        np.testing.assert_array_equal(a.label.coeffs, b.label.coeffs)  # float64 kept exactly
        assert a.label.qp_feasible == b.label.qp_feasible and a.label.iterations == b.label.iterations
        assert b.label.qp_effort == pytest.approx(a.label.qp_effort, rel=1e-6)


def test_padding_and_dtypes(tmp_path: Path) -> None:
    meta, tiles, samples, rejects = make_records(3, n_tiles=2, per_tile=6, M_max=5, F_max=50)
    tiles[0].tile_id = "wald-ü-01"  # non-ASCII survives as UTF-8
    write_shard(tmp_path / "a.h5", meta, tiles, samples, rejects)
    with h5py.File(tmp_path / "a.h5", "r") as f:
        info = h5py.check_string_dtype(f["tiles/tile_id"].dtype)
        assert info is not None and info.encoding == "utf-8" and info.length is None
        assert f["tiles/tile_id"].asstr()[0] == "wald-ü-01"
        s = f["samples"]
        assert s["hpolys"].shape == (12, 5, 50, 4) and s["hpolys"].dtype == np.float32
        assert s["coeffs"].dtype == np.float64 and s["stop_tokens"].dtype == np.uint8
        for n, smp in enumerate(samples):
            M = smp.corridor.n_segments
            assert s["n_segments"][n] == M
            assert list(s["stop_tokens"][n]) == [0] * (M - 1) + [1] * (5 - M + 1)
            assert np.all(s["ref_times"][n, :M] > 0) and np.all(s["ref_times"][n, M:] == 0)
            for i in range(5):
                F = smp.corridor.hpolys[i].shape[0] if i < M else 0
                assert s["n_faces"][n, i] == F
                assert np.all(s["hpolys"][n, i, F:] == 0)
        assert s["query"].dtype == np.int32 and s["qp_effort"].dtype == np.float32


def test_chunking_along_n(tmp_path: Path) -> None:
    meta, arrays = make_shard_arrays(1, "s1", n_tiles=2, per_tile=100)
    write_shard_arrays(tmp_path / "g.h5", meta, arrays, compression="gzip-4", chunk_rows=32)
    write_shard_arrays(tmp_path / "n.h5", meta, arrays, compression="none")
    with h5py.File(tmp_path / "g.h5", "r") as f:
        ds = f["samples/hpolys"]
        assert ds.chunks == (32, 5, 50, 4) and ds.compression == "gzip" and ds.compression_opts == 4
    with h5py.File(tmp_path / "n.h5", "r") as f:
        assert f["samples/hpolys"].chunks is None and f["samples/hpolys"].compression is None
    assert (tmp_path / "g.h5").stat().st_size < (tmp_path / "n.h5").stat().st_size / 2
    with pytest.raises(ValueError, match="unknown compression"):
        write_shard_arrays(tmp_path / "x.h5", meta, arrays, compression="zstd")
    assert not (tmp_path / "x.h5").exists()


def test_atomic_write_leaves_no_temp(tmp_path: Path) -> None:
    meta, tiles, samples, rejects = make_records(2)
    write_shard(tmp_path / "a.h5", meta, tiles, samples, rejects)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.h5"]


def test_failed_write_leaves_nothing(tmp_path: Path) -> None:
    meta, tiles, samples, rejects = make_records(2, n_tiles=2, per_tile=5)
    bad = samples[7]
    bad.label = Label(ref_times=bad.label.ref_times, coeffs=np.zeros((9, 3, 6)), total_time=1.0,
                      control_effort=1.0, objective=1.0, qp_feasible=True)
    with pytest.raises(ValueError, match="sample 7: coeffs shape"):
        write_shard(tmp_path / "a.h5", meta, tiles, samples, rejects)
    assert list(tmp_path.iterdir()) == []


def test_write_failing_verification_keeps_old_file(tmp_path: Path) -> None:
    """Data written completely but failing the re-open check: no rename, no temp, old file intact."""
    meta, tiles, samples, rejects = make_records(2, n_tiles=2, per_tile=5)
    good = write_shard(tmp_path / "a.h5", meta, tiles, samples, rejects)
    with pytest.raises(ShardWriteError, match="qp_effort_bad"):
        write_shard(tmp_path / "a.h5", meta, tiles, samples, rejects, extra={"qp_effort_bad": np.zeros(11)})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.h5"]
    assert sha256_file(tmp_path / "a.h5") == good.sha256
    # a sample whose corridor breaks an invariant (goal outside the last polytope) is refused too
    samples[3].query.goal[:, 0] += 100.0
    with pytest.raises(ShardWriteError, match="goal row 3: position outside the last polytope"):
        write_shard(tmp_path / "b.h5", meta, tiles, samples, rejects)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.h5"]


def test_extra_fields_stored(tmp_path: Path) -> None:
    meta, tiles, samples, rejects = make_records(4, n_tiles=1, per_tile=6)
    extra = {"qp_effort": np.arange(6, dtype=np.float32), "seed_used": np.arange(6, dtype=np.int64) * 3}
    write_shard(tmp_path / "a.h5", meta, tiles, samples, rejects, extra=extra)
    s = read_shard(tmp_path / "a.h5")["samples"]
    np.testing.assert_array_equal(s["qp_effort"], extra["qp_effort"])
    np.testing.assert_array_equal(s["seed_used"], extra["seed_used"])
    assert validate_shard(tmp_path / "a.h5") == []


def test_empty_shard(tmp_path: Path) -> None:
    """A shard whose queries were all rejected still stores its tiles and rejects."""
    meta, tiles, _, rejects = make_records(5)
    info = write_shard(tmp_path / "e.h5", meta, tiles, [], rejects, compression="gzip")
    assert info.n_samples == 0 and info.n_rejects == len(rejects)
    assert validate_shard(tmp_path / "e.h5") == []
    assert len(read_shard(tmp_path / "e.h5")["rejects"]["reason"]) == len(rejects)


def test_manifest_round_trip(tmp_path: Path) -> None:
    meta, tiles, samples, rejects = make_records(2)
    info = write_shard(tmp_path / "shards" / "s0000.h5", meta, tiles, samples, rejects)
    m = Manifest(name="t", workflow={"seed": 1, "sources": [{"kind": "random"}]})
    m.upsert_shard(shard_entry("s0000", info, {"labels": "abc"}, sources=["rand"], tiles=[t.tile_id for t in tiles]))
    m.upsert_shard(shard_entry("s0001", info, {"labels": "def"}))
    m.upsert_shard(shard_entry("s0000", info, {"labels": "xyz"}))  # replaces, keeps order
    m.add_failed("bad.pcd", "cannot read")
    m.save(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["manifest.json", "shards"]
    d = json.loads((tmp_path / "manifest.json").read_text())
    jsonschema.Draft202012Validator(load_schema("manifest")).validate(d)
    m2 = Manifest.load(tmp_path)
    assert [s["id"] for s in m2.shards] == ["s0000", "s0001"]
    assert m2.shard("s0000")["keys"] == {"labels": "xyz"}
    assert m2.failed == [{"source": "bad.pcd", "error": "cannot read"}]
    assert m2.n_samples == 2 * info.n_samples
    assert m2.remove_shard("s0001")["id"] == "s0001" and m2.remove_shard("nope") is None
    assert [s["id"] for s in m2.shards] == ["s0000"]


def test_manifest_schema_rejects_escaping_paths() -> None:
    v = jsonschema.Draft202012Validator(load_schema("manifest"))
    base = {"schema_version": "1.0", "name": "x", "created": "t", "workflow": {}, "failed": []}
    entry = {"id": "a", "n_samples": 1, "sha256": "0" * 64, "keys": {}}
    for path, ok in [("shards/a.h5", True), ("shards/sub/a.h5", True), ("/abs/a.h5", False),
                     ("shards/../a.h5", False), ("shards/x/../../a.h5", False), ("a.h5", False),
                     ("../shards/a.h5", False)]:
        doc = dict(base, shards=[dict(entry, path=path)])
        assert v.is_valid(doc) is ok, path
