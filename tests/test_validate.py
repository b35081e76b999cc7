"""validate_dataset / validate_shard: a clean dataset passes; every injected damage is one clear line."""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import pytest

import allocgen.storage.schema as schema_mod
from allocgen.storage.atomic import sha256_file, temp_name
from allocgen.storage.manifest import Manifest
from allocgen.storage.validate import validate_dataset, validate_shard
from synthetic import make_dataset

SHARD = "shards/s0001.h5"


@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("pristine")
    make_dataset(folder, n_shards=3, n_tiles=2, per_tile=8, M_max=5, F_max=20, compression="none")
    make_dataset(folder / "gz", n_shards=2, n_tiles=2, per_tile=8, M_max=5, F_max=20, compression="gzip", seed=3)
    return folder


@pytest.fixture()
def ds(pristine: Path, tmp_path: Path) -> Path:
    folder = tmp_path / "ds"
    shutil.copytree(pristine, folder, ignore=shutil.ignore_patterns("gz"))
    return folder


@pytest.fixture()
def gz(pristine: Path, tmp_path: Path) -> Path:
    folder = tmp_path / "gz"
    shutil.copytree(pristine / "gz", folder)
    return folder


def _fix_sha(folder: Path, rel: str = SHARD) -> None:
    """Record the damaged file's checksum so the test sees the invariant line, not only a checksum line."""
    m = Manifest.load(folder)
    m.shard(Path(rel).stem)["sha256"] = sha256_file(folder / rel)
    m.save(folder)


def _edit(fn: Callable[[h5py.File], None]) -> Callable[[Path], None]:
    def apply(folder: Path) -> None:
        with h5py.File(folder / SHARD, "r+") as f:
            fn(f)
        _fix_sha(folder)
    return apply


def _set(name: str, index: tuple, value: float) -> Callable[[h5py.File], None]:
    def fn(f: h5py.File) -> None:
        a = f[name][()]
        a[index] = value
        f[name][...] = a
    return fn


def _replace(name: str, make: Callable[[np.ndarray], np.ndarray]) -> Callable[[h5py.File], None]:
    def fn(f: h5py.File) -> None:
        a = f[name][()]
        del f[name]
        f[name] = make(a)
    return fn


def _first_row_with(f: h5py.File, min_segments: int) -> int:
    return int(np.flatnonzero(f["samples/n_segments"][()] >= min_segments)[0])


def flip_bytes(folder: Path) -> None:
    p = folder / SHARD
    data = bytearray(p.read_bytes())
    with h5py.File(p, "r") as f:
        off = f["samples/coeffs"].id.get_offset()
    for k in range(8):
        data[off + 100 + k] ^= 0xFF
    p.write_bytes(bytes(data))


def truncate(folder: Path) -> None:
    p = folder / SHARD
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 3])


def non_unit_normal(f: h5py.File) -> None:
    a = f["samples/hpolys"][()]
    a[3, 0, 2, :3] *= 0.8
    f["samples/hpolys"][...] = a


def wrong_stop_token(f: h5py.File) -> None:
    r = _first_row_with(f, 3)
    _set("samples/stop_tokens", (r, 0), 1)(f)


def time_past_m(f: h5py.File) -> None:
    r = int(np.flatnonzero(f["samples/n_segments"][()] < 5)[0])
    _set("samples/ref_times", (r, 4), 0.5)(f)


def n_faces_over(f: h5py.File) -> None:
    _set("samples/n_faces", (2, 0), 21)(f)


def offsets_non_monotone(f: h5py.File) -> None:
    a = f["samples/path_offsets"][()]
    a[5], a[6] = a[6], a[5]
    f["samples/path_offsets"][...] = a


def goal_outside(f: h5py.File) -> None:
    g = f["samples/goal"][()]
    g[4, 0, 0] += 50.0
    f["samples/goal"][...] = g


def start_outside(f: h5py.File) -> None:
    g = f["samples/start"][()]
    g[6, 2, 0] -= 50.0
    f["samples/start"][...] = g


def padding_not_zero(f: h5py.File) -> None:
    nf = f["samples/n_faces"][()]
    r = int(np.flatnonzero(nf[:, 0] < 20)[0])
    _set("samples/hpolys", (r, 0, 19, 0), 1.0)(f)


def remove_shard(folder: Path) -> None:
    (folder / SHARD).unlink()


def unlisted_shard(folder: Path) -> None:
    shutil.copy(folder / SHARD, folder / "shards" / "stray.h5")


def _manifest_edit(fn: Callable[[dict], None]) -> Callable[[Path], None]:
    def apply(folder: Path) -> None:
        d = json.loads((folder / "manifest.json").read_text())
        fn(d)
        (folder / "manifest.json").write_text(json.dumps(d))
    return apply


def path_outside(d: dict) -> None:
    d["shards"][1]["path"] = "shards/../../outside/s0001.h5"


def absolute_path(d: dict) -> None:
    d["shards"][1]["path"] = "/etc/s0001.h5"


def wrong_checksum(d: dict) -> None:
    d["shards"][1]["sha256"] = "ab" * 32


def wrong_count(d: dict) -> None:
    d["shards"][1]["n_samples"] += 1


def not_json(folder: Path) -> None:
    (folder / "manifest.json").write_text('{"schema_version": "1.0", "shards": [')


def symlink_escape(folder: Path) -> None:
    outside = folder.parent / "elsewhere.h5"
    shutil.move(folder / SHARD, outside)
    os.symlink(outside, folder / SHARD)


def garbage_file(folder: Path) -> None:
    (folder / SHARD).write_bytes(os.urandom(5000))
    _fix_sha(folder)


def missing_attr(f: h5py.File) -> None:
    del f.attrs["kappa"]


DAMAGES: dict[str, tuple[Callable[[Path], None], str]] = {
    "flipped_bytes": (flip_bytes, "checksum mismatch"),
    "truncated": (truncate, "cannot open"),
    "missing_dataset": (_edit(lambda f: f.__delitem__("samples/ref_times")), "missing dataset /samples/ref_times"),
    "wrong_dtype": (_edit(_replace("samples/n_faces", lambda a: a.astype(np.int32))),
                    "/samples/n_faces: dtype int32, expected int16"),
    "wrong_shape": (_edit(_replace("samples/hpolys", lambda a: a[:, :, :-1])), "/samples/hpolys: shape"),
    "wrong_rank": (_edit(_replace("samples/ref_times", lambda a: a[:, :, None])), "/samples/ref_times: rank 3"),
    "wrong_rows": (_edit(_replace("samples/objective", lambda a: a[:-1])), "/samples/objective: shape (15,)"),
    "nan": (_edit(_set("samples/coeffs", (1, 0, 2, 3), np.nan)), "/samples/coeffs row 1 index (0, 2, 3): not finite"),
    "inf_points": (_edit(_set("tiles/points", (4, 1), np.inf)), "/tiles/points row 4 index (1,): not finite"),
    "non_unit_normal": (_edit(non_unit_normal), "/samples/hpolys row 3 polytope 0 face 2: normal not unit (|n|=0.8)"),
    "wrong_stop_token": (_edit(wrong_stop_token), "/samples/stop_tokens row"),
    "time_past_m": (_edit(time_past_m), "past n_segments, expected 0"),
    "time_not_positive": (_edit(_set("samples/ref_times", (0, 0), -0.1)), "/samples/ref_times row 0 segment 0: -0.1"),
    "n_faces_over_f_max": (_edit(n_faces_over), "/samples/n_faces row 2 polytope 0: 21 > F_max 20"),
    "n_segments_zero": (_edit(_set("samples/n_segments", (5,), 0)), "/samples/n_segments row 5: 0 not in [1, 5]"),
    "offsets_non_monotone": (_edit(offsets_non_monotone), "/samples/path_offsets not monotone at row"),
    "point_offsets_end": (_edit(_set("tiles/point_offsets", (-1,), 3)), "/tiles/point_offsets[-1] = 3"),
    "observed_fraction_range": (_edit(_set("tiles/observed_fraction", (1,), 1.5)), "/tiles/observed_fraction row 1: 1.5 not in [0, 1]"),
    "observed_fraction_dtype": (_edit(_replace("tiles/observed_fraction", lambda a: a.astype(np.float64))),
                                "/tiles/observed_fraction: dtype float64, expected float32"),
    "goal_outside": (_edit(goal_outside), "/samples/goal row 4: position outside the last polytope"),
    "start_outside": (_edit(start_outside), "/samples/start row 6: position outside the first polytope"),
    "padding_not_zero": (_edit(padding_not_zero), "face 19: padding row not zero"),
    "tile_out_of_range": (_edit(_set("samples/tile", (3,), 7)), "/samples/tile row 3: tile 7 out of range [0, 2)"),
    "bad_environment": (_edit(_replace("tiles/environment", lambda a: np.array(["moon", "sim"], dtype=h5py.string_dtype()))),
                        "/tiles/environment row 0: 'moon'"),
    "total_time": (_edit(_set("samples/total_time", (2,), 99.0)), "/samples/total_time row 2: 99"),
    "objective_inconsistent": (_edit(_set("samples/objective", (2,), 1e6)), "/samples/objective row 2: 1e+06"),
    "point_outside_tile": (_edit(_set("tiles/points", (4, 0), 40.0)), "/tiles/points row 4: outside the tile box"),
    "path_outside_tile": (_edit(_set("samples/path_points", (1, 2), -9.0)), "/samples/path_points row 1: outside the tile box"),
    "unknown_reject_stage": (_edit(_replace("rejects/stage", lambda a: np.array(["nowhere"] * len(a), dtype=h5py.string_dtype()))),
                             "/rejects/stage row 0: 'nowhere'"),
    "missing_attribute": (_edit(missing_attr), "missing attribute kappa"),
    "shard_missing": (remove_shard, "listed in manifest but missing"),
    "garbage_file": (garbage_file, "cannot open"),
    "symlink_escape": (symlink_escape, "path escapes the dataset folder"),
    "wrong_checksum": (_manifest_edit(wrong_checksum), "checksum mismatch"),
    "wrong_count": (_manifest_edit(wrong_count), "n_samples attribute 16 != manifest 17"),
}


@pytest.mark.parametrize("kind", sorted(DAMAGES))
def test_damage_is_reported(ds: Path, kind: str) -> None:
    assert validate_dataset(ds) == []
    damage, phrase = DAMAGES[kind]
    damage(ds)
    problems = validate_dataset(ds)
    hits = [p for p in problems if p.startswith(f"{SHARD}:") and phrase in p]
    assert hits, f"{kind}: no line with {phrase!r} in {problems}"
    assert all("\n" not in p for p in problems)


def test_unlisted_shard(ds: Path) -> None:
    unlisted_shard(ds)
    assert validate_dataset(ds) == ["shards/stray.h5: not listed in manifest"]


@pytest.mark.parametrize("edit,phrase", [(path_outside, "path contains '..'"), (absolute_path, "absolute path")])
def test_manifest_path_outside(ds: Path, edit: Callable[[dict], None], phrase: str) -> None:
    _manifest_edit(edit)(ds)
    problems = validate_dataset(ds)
    assert any(p.startswith("manifest.json: shards/1/path:") for p in problems), problems
    assert any(phrase in p and "not opened" in p for p in problems), problems
    assert "shards/s0001.h5: not listed in manifest" in problems


def test_manifest_not_json(ds: Path) -> None:
    not_json(ds)
    problems = validate_dataset(ds)
    assert len(problems) == 1 and problems[0].startswith("manifest.json: not valid JSON")


def test_manifest_schema_violation(ds: Path) -> None:
    _manifest_edit(lambda d: d["shards"][0].pop("sha256"))(ds)
    assert any(p.startswith("manifest.json: shards/0:") and "'sha256' is a required property" in p
               for p in validate_dataset(ds))


def test_damaged_compressed_chunk(gz: Path) -> None:
    """Corrupt gzip chunk data (with a matching checksum): reported as unreadable, no crash."""
    p = gz / "shards" / "s0000.h5"
    with h5py.File(p, "r") as f:
        ds = f["samples/hpolys"]
        info = ds.id.get_chunk_info(0)
    data = bytearray(p.read_bytes())
    for k in range(64):
        data[info.byte_offset + 20 + k] ^= 0x5A
    p.write_bytes(bytes(data))
    _fix_sha(gz, "shards/s0000.h5")
    problems = validate_dataset(gz)
    assert any(q.startswith("shards/s0000.h5:") for q in problems), problems


def test_clean_compressed_and_temp_files_ignored(gz: Path) -> None:
    assert validate_dataset(gz) == []
    # a temporary file left by a killed writer does not make the dataset invalid
    tmp = temp_name(gz / "shards" / "s0009.h5")
    tmp.parent.mkdir()
    tmp.write_bytes(b"partial")
    assert validate_dataset(gz) == []


def test_validator_reads_the_schema_file(ds: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Changing the schema file changes what is accepted: the layout table is not duplicated in code."""
    schemas = tmp_path / "schemas"
    shutil.copytree(schema_mod.SCHEMA_DIR, schemas)
    doc = json.loads((schemas / "shard.schema.json").read_text())
    doc["properties"]["datasets"]["properties"]["/samples/n_faces"]["properties"]["dtype"]["const"] = "int64"
    (schemas / "shard.schema.json").write_text(json.dumps(doc))
    monkeypatch.setattr(schema_mod, "SCHEMA_DIR", schemas)
    schema_mod.load_schema.cache_clear()
    try:
        problems = validate_shard(ds / SHARD)
    finally:
        schema_mod.load_schema.cache_clear()
    assert any("/samples/n_faces: dtype int16, expected int64" in p for p in problems), problems


def test_many_problems_are_summarised(ds: Path) -> None:
    def scale_all(f: h5py.File) -> None:
        f["samples/hpolys"][...] = f["samples/hpolys"][()] * 2.0
    _edit(scale_all)(ds)
    problems = validate_dataset(ds)
    unit = [p for p in problems if "normal not unit" in p]
    assert 1 <= len(unit) <= 6 and any("more of: normal not unit" in p for p in unit), problems


def test_odd_manifest_values_do_not_crash(ds: Path) -> None:
    def junk(d: dict) -> None:
        d["shards"][0]["tiles"] = [1, "a", None]
        d["shards"][1]["n_samples"] = "many"
        d["shards"][2]["sha256"] = 12
        d["shards"].append(7)
        d["shards"].append({"path": "shards/s0000.h5"})
    _manifest_edit(junk)(ds)
    problems = validate_dataset(ds)
    assert any(p.startswith("manifest.json: shards/3:") for p in problems), problems
    assert any("shards/s0000.h5: listed twice" in p for p in problems), problems
    assert any(p.startswith("shards/s0000.h5: manifest tiles differ") for p in problems), problems
