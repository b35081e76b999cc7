"""A storage-only setting (shards.compression) is in no stage key: changing it rewrites the stored shards in the
new layout and recomputes nothing (it used to re-run every stage-5 L-BFGS solve)."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from allocgen.pipeline.cli import main

WORKFLOW = """\
name: rw
seed: 5
sources:
  - kind: random
    name: sim
    n_tiles: 2
queries:
  per_tile: 2
shards:
  tiles_per_shard: 1
"""


def _contents(folder: Path) -> dict[str, dict]:
    """Every dataset's values and attributes, and the root attributes, of every listed shard (by shard id)."""
    out = {}
    for entry in json.loads((folder / "manifest.json").read_text())["shards"]:
        items: dict = {}
        with h5py.File(folder / entry["path"], "r") as f:
            items["/"] = {k: np.asarray(v).tolist() for k, v in f.attrs.items() if k != "keys"}

            def visit(name, obj, items=items):
                if isinstance(obj, h5py.Dataset):
                    items[name] = (obj.dtype.str, obj.shape, obj[()].tobytes() if obj.dtype.kind != "O" else list(obj.asstr()[()]),
                                   {k: str(v) for k, v in obj.attrs.items()}, obj.compression)

            f.visititems(visit)
        out[entry["id"]] = items
    return out


def test_compression_change_rewrites_shards_without_recomputing(tmp_path, capsys):
    (tmp_path / "wf.yaml").write_text(WORKFLOW)
    data = tmp_path / "data"
    args = [str(tmp_path / "wf.yaml"), "--out", str(data)]
    assert main(["build", *args, "--quiet", "--workers", "1"]) == 0
    before_manifest = json.loads((data / "manifest.json").read_text())
    before = _contents(data)
    assert sum(e["n_samples"] for e in before_manifest["shards"]) > 0

    capsys.readouterr()
    assert main(["plan", *args, "--set", "shards.compression=gzip", "--check"]) == 1
    out = capsys.readouterr().out
    shard_lines = [line for line in out.splitlines() if line.startswith("sim-")]
    assert len(shard_lines) == 2 and all(line.split()[1] == "rewrite" for line in shard_lines), out
    assert "summary: rewrite 2" in out, out

    assert main(["build", *args, "--quiet", "--workers", "1", "--set", "shards.compression=gzip"]) == 0
    manifest = json.loads((data / "manifest.json").read_text())
    after = _contents(data)
    for old, new in zip(before_manifest["shards"], manifest["shards"]):
        assert new["path"] != old["path"] and not (data / old["path"]).exists()
        assert new["seconds"] == old["seconds"]  # no stage ran: the times of the build that ran them
        assert {k: v for k, v in new["keys"].items() if k != "layout"} == {k: v for k, v in old["keys"].items() if k != "layout"}
        assert new["keys"]["layout"] != old["keys"]["layout"]
        assert (new["n_samples"], new["n_rejects"], new["tiles"], new["rejects"]) == \
               (old["n_samples"], old["n_rejects"], old["tiles"], old["rejects"])
    for sid, items in after.items():
        assert items.keys() == before[sid].keys()
        for name, value in items.items():
            if name == "/":
                assert value == before[sid][name]
                continue
            dtype, shape, content, docs, compression = value
            assert (dtype, shape, content, docs) == before[sid][name][:4], (sid, name)
            assert before[sid][name][4] is None
            plain = dtype == "|O" or not shape or 0 in shape  # strings and empty datasets are never chunked
            assert compression == (None if plain else "gzip"), (sid, name)
    assert main(["validate", str(data)]) == 0
    capsys.readouterr()
    assert main(["plan", *args, "--set", "shards.compression=gzip", "--check"]) == 0


def test_a_damaged_stored_shard_is_rebuilt_not_rewritten_or_relabelled(tmp_path, capsys):
    """Rewrite and relabel copy the stored file's data: a value changed on disk (which no structure check sees)
    was carried into the new file and its fresh checksum listed, so `validate` passed afterwards. Now a stored
    file whose sha256 differs from the manifest's is rebuilt from its source."""
    (tmp_path / "wf.yaml").write_text(WORKFLOW)
    data = tmp_path / "data"
    args = [str(tmp_path / "wf.yaml"), "--out", str(data)]
    assert main(["build", *args, "--quiet", "--workers", "1"]) == 0
    before = _contents(data)
    damaged = json.loads((data / "manifest.json").read_text())["shards"][0]
    with h5py.File(data / damaged["path"], "r+") as f:
        f["tiles/points"][0, 0] += 0.01
    assert main(["validate", str(data)]) == 1
    for change in (["--set", "shards.compression=gzip"], ["--set", "shards.compression=gzip", "--set", "label.w_t=20"]):
        capsys.readouterr()
        assert main(["plan", *args, *change]) == 0
        lines = {line.split()[0]: line for line in capsys.readouterr().out.splitlines() if line.startswith("sim-")}
        assert "build" in lines[damaged["id"]] and "stored file damaged" in lines[damaged["id"]], lines
        assert all("build" not in line for sid, line in lines.items() if sid != damaged["id"]), lines
    assert main(["build", *args, "--quiet", "--workers", "1", "--set", "shards.compression=gzip"]) == 0
    assert main(["validate", str(data)]) == 0
    after = _contents(data)
    assert after[damaged["id"]]["tiles/points"][2] == before[damaged["id"]]["tiles/points"][2]  # rebuilt as built
