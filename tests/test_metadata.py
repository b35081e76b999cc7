"""Dataset metadata ML tools read: a build writes croissant.json (Croissant 1.0, validated and loaded by
mlcroissant from PyPI), samples.csv (the per-sample index it loads) and a dataset card README.md, and every
command that changes the manifest (build, relabel, regen) keeps them in step; a user's own README.md is kept."""

from __future__ import annotations

import csv
import hashlib
import json
import os
import shutil
from pathlib import Path

import h5py
import pytest

from allocgen import __version__
from allocgen.pipeline.cli import main

mlc = pytest.importorskip("mlcroissant")  # the test extra pins it
pytestmark = pytest.mark.e2e

WORKFLOW = """\
name: meta
seed: 5
sources:
  - kind: random
    name: sim
    n_tiles: 2
queries:
  per_tile: 3
shards:
  tiles_per_shard: 1
"""


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    top = tmp_path_factory.mktemp("meta")
    (top / "wf.yaml").write_text(WORKFLOW)
    assert main(["build", str(top / "wf.yaml"), "--out", str(top / "data"), "--quiet", "--workers", "1"]) == 0
    return top


def _loaded(folder: Path) -> tuple[dict, dict[str, list[dict]]]:
    doc = json.loads((folder / "croissant.json").read_text())
    ds = mlc.Dataset(jsonld=folder / "croissant.json")  # validates: raises on an invalid document
    return doc, {rs: list(ds.records(record_set=rs)) for rs in ("shards", "samples")}


def _in_step(folder: Path) -> dict[str, list[dict]]:
    """croissant.json lists the manifest's shards with their sha256 (== the files'), and its record sets load."""
    manifest = json.loads((folder / "manifest.json").read_text())
    doc, records = _loaded(folder)
    files = {f["@id"]: f for f in doc["distribution"]}
    assert files["manifest.json"]["sha256"] == hashlib.sha256((folder / "manifest.json").read_bytes()).hexdigest()
    assert files["samples.csv"]["sha256"] == hashlib.sha256((folder / "samples.csv").read_bytes()).hexdigest()
    for e in manifest["shards"]:
        assert files[e["path"]]["sha256"] == e["sha256"] == hashlib.sha256((folder / e["path"]).read_bytes()).hexdigest()
        assert files[e["path"]]["encodingFormat"] == "application/x-hdf5"
    assert len(files) == len(manifest["shards"]) + 2
    assert [r["shards/id"].decode() for r in records["shards"]] == [e["id"] for e in manifest["shards"]]
    assert [r["shards/sha256"].decode() for r in records["shards"]] == [e["sha256"] for e in manifest["shards"]]
    assert len(records["samples"]) == sum(e["n_samples"] for e in manifest["shards"]) > 0
    return records


def test_a_build_writes_croissant_that_mlcroissant_validates_and_loads(built: Path) -> None:
    folder = built / "data"
    records = _in_step(folder)
    doc = json.loads((folder / "croissant.json").read_text())
    assert doc["conformsTo"] == "http://mlcommons.org/croissant/1.0" and "AllocNet" in doc["citeAs"]
    fields = {f["name"]: f for rs in doc["recordSet"] if rs["name"] == "samples" for f in rs["field"]}
    assert "units: s" in fields["total_time"]["description"] and "units: 1" in fields["n_segments"]["description"]
    # each sample record points at its row: the values are the shard's own
    manifest = json.loads((folder / "manifest.json").read_text())
    first = manifest["shards"][0]
    with h5py.File(folder / first["path"], "r") as f:
        times, tiles = f["samples/total_time"][()], f["tiles/tile_id"].asstr()[()][f["samples/tile"][()]]
        attrs = dict(f.attrs)
    rows = [r for r in records["samples"] if r["samples/shard"].decode() == first["id"]]
    assert [r["samples/total_time"] for r in rows] == pytest.approx(times.tolist(), rel=1e-6)
    assert [r["samples/tile_id"].decode() for r in rows] == list(tiles)
    assert {r["samples/split"].decode() for r in records["samples"]} <= {"train", "val", "test"}
    # the shard explains itself (description, generator and version, every setting)
    assert attrs["generator"] == "allocgen" and attrs["generator_version"] == __version__
    assert "sim" in attrs["description"] and json.loads(attrs["settings"])["queries"]["per_tile"] == 3
    card = (folder / "README.md").read_text()
    n = sum(e["n_samples"] for e in manifest["shards"])
    assert f"samples: {n} in 2 shards" in card and "Deep Learning for Optimization of Trajectories" in card
    assert "splits" in card and '"per_tile": 3' in card


def test_relabel_and_regen_keep_the_metadata_in_step_and_a_users_readme_is_kept(built: Path, tmp_path: Path) -> None:
    shutil.copytree(built / "data", tmp_path / "data")
    folder, wf = tmp_path / "data", str(built / "wf.yaml")
    before = list(csv.DictReader((folder / "samples.csv").open()))
    assert main(["build", wf, "--out", str(folder), "--quiet", "--workers", "1", "--set", "label.w_t=30"]) == 0
    _in_step(folder)
    after = list(csv.DictReader((folder / "samples.csv").open()))
    assert [r["total_time"] for r in after] != [r["total_time"] for r in before]  # the relabelled values
    assert "w_t\": 30" in (folder / "README.md").read_text()
    (folder / "README.md").write_text("my notes\n")
    assert main(["regen", str(folder), "--shard", "sim-0001", "--quiet", "--workers", "1"]) == 0
    _in_step(folder)
    assert (folder / "README.md").read_text() == "my notes\n"
    assert not [p for p in folder.iterdir() if p.name.startswith(".") and p.name != ".lock"]


def test_the_metadata_reads_each_shard_once_through_the_checked_open(built: Path, tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """Every build rewrites samples.csv and croissant.json from all shards, so their cost grows with the dataset,
    not with what the build changed: each shard was opened three times (twice by a plain h5py.File, following
    links before the checked open refused them). Now once, by `open_shard`, and the files are the same."""
    from allocgen.storage import metadata, validate

    shutil.copytree(built / "data", tmp_path / "data")
    folder = tmp_path / "data"
    before = {n: (folder / n).read_bytes() for n in ("samples.csv", "croissant.json", "README.md")}
    opens: list[str] = []
    real_init = h5py.File.__init__

    def counting(self, name, *args, **kwargs):
        if isinstance(name, (str, Path)):  # not the wrappers h5py makes of open objects
            opens.append(Path(name).name)
        real_init(self, name, *args, **kwargs)

    checked: list[str] = []
    real_checked = validate.open_checked
    monkeypatch.setattr(h5py.File, "__init__", counting)
    monkeypatch.setattr(validate, "open_checked", lambda path, *a, **k: checked.append(path.name) or real_checked(path, *a, **k))
    metadata.write_dataset_metadata(folder)
    shards = sorted(p.name for p in (folder / "shards").glob("*.h5"))
    assert sorted(checked) == shards
    assert len(opens) == len(shards) and not [o for o in opens if o.endswith(".h5")]  # by descriptor: no path swap
    assert {n: (folder / n).read_bytes() for n in before} == before


def test_a_sample_naming_a_tile_its_shard_does_not_hold_stops_the_metadata(built: Path, tmp_path: Path) -> None:
    """samples.csv names each sample's tile from its shard's /tiles: a /samples/tile past them (a shard the
    checked open accepts) is refused naming the shard, and the files written before stay as they were, instead
    of the sample being listed under the next shard's tile and split."""
    from allocgen.storage import metadata
    from allocgen.storage.validate import ShardOpenError

    shutil.copytree(built / "data", tmp_path / "data")
    folder = tmp_path / "data"
    before = (folder / "samples.csv").read_bytes()
    first = sorted((folder / "shards").glob("*.h5"))[0]
    with h5py.File(first, "r+") as f:
        f["samples/tile"][-1] = len(f["tiles/tile_id"])
    with pytest.raises(ShardOpenError, match=f"{first.name}: /samples/tile outside the shard's 1 tiles"):
        metadata.write_dataset_metadata(folder)
    assert (folder / "samples.csv").read_bytes() == before


def test_the_metadata_reads_only_shards_it_has_no_listing_of(built: Path, tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """Each command rewrites the metadata from every shard (7.9 ms of CPU a 400-sample shard, ~5 s at the paper's
    650): with the driver's listing cache, a shard is read once per content. A cached listing is used only while
    the file has the size and mtime it landed with; a damaged entry, or a whole one that is no listing, is never
    used; the files are the same either way."""
    import numpy as np

    from allocgen.storage import metadata, validate
    from allocgen.storage.arraycache import load_arrays, save_arrays

    shutil.copytree(built / "data", tmp_path / "data")
    folder, cache = tmp_path / "data", tmp_path / "cache"
    cache.mkdir(mode=0o700)
    names = ("samples.csv", "croissant.json", "README.md")
    want = {n: (folder / n).read_bytes() for n in names}
    checked: list[str] = []
    real_checked = validate.open_checked
    monkeypatch.setattr(validate, "open_checked", lambda path, *a, **k: checked.append(path.name) or real_checked(path, *a, **k))

    def write() -> list[str]:
        checked.clear()
        metadata.write_dataset_metadata(folder, cache)
        assert {n: (folder / n).read_bytes() for n in names} == want
        return sorted(checked)

    shards = sorted(p.name for p in (folder / "shards").glob("*.h5"))
    assert write() == shards and len(list(cache.iterdir())) == len(shards)  # read, then listed
    assert write() == []  # nothing read
    first = folder / "shards" / shards[0]
    os.utime(first, ns=(first.stat().st_atime_ns, first.stat().st_mtime_ns + 1))  # touched since it landed
    assert write() == [shards[0]] and write() == [shards[0]]  # read each time, never stored for the touched file
    os.utime(first, ns=(first.stat().st_atime_ns, first.stat().st_mtime_ns - 1))
    entries = sorted(cache.iterdir())
    for entry in entries:
        data = bytearray(entry.read_bytes())
        data[-1] ^= 0xFF  # fails its checksum
        entry.write_bytes(bytes(data))
    assert write() == shards and write() == []  # rebuilt
    # whole entries under the right keys that are no listing of the shard: a tile it does not hold, text nested
    # past JSON's parser depth, a column of another rank, fewer samples than the manifest lists
    crafts = [lambda a: {**a, "tile": a["tile"] + 5},
              lambda a: {**a, "text": np.frombuffer(b"[" * 100_000 + b"]" * 100_000, np.uint8)},
              lambda a: {**a, "n_segments": np.stack([a["n_segments"]] * 2, axis=1)},
              lambda a: {k: v[:1] if k in ("tile", "n_segments", "total_time", "control_effort", "objective",
                                           "qp_feasible") else v for k, v in a.items()}]
    for craft in crafts:
        for entry in entries:
            key = entry.name.removesuffix(metadata.LISTING_SUFFIX)
            save_arrays(entry, key, craft(load_arrays(entry, key, metadata._LISTING_ARRAYS)))
        assert write() == shards and write() == []  # every shard read again, its listing stored again
    empty = tmp_path / "empty.listing"  # a shard with no sample stores zero-size arrays
    save_arrays(empty, "ab", {"origin": np.zeros((0, 3)), "tile": np.zeros(0, np.int64)})
    assert load_arrays(empty, "ab", {"origin": "<f8", "tile": "<i8"})["origin"].shape == (0, 3)


def test_a_build_keeps_a_listing_of_each_shard_it_lists(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The driver passes its cache to the metadata: after a build, every listed shard has its listing there."""
    monkeypatch.setenv("ALLOCGEN_CACHE", str(tmp_path / "cache"))
    (tmp_path / "wf.yaml").write_text(WORKFLOW)
    assert main(["build", str(tmp_path / "wf.yaml"), "--out", str(tmp_path / "data"), "--quiet", "--workers", "1"]) == 0
    n = len(json.loads((tmp_path / "data" / "manifest.json").read_text())["shards"])
    assert n == 2 and len(list((tmp_path / "cache" / "listings").glob("*.listing"))) == n
