"""`plan` and `build` notice a stored shard that changed since it landed (64 bytes overwritten: same size, same
structure, NaNs in its faces) and rebuild it; a relabel keeps the stage times of the stages it did not run."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from allocgen.pipeline.cli import main

pytestmark = pytest.mark.e2e

WORKFLOW = """\
name: dmg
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


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    top = tmp_path_factory.mktemp("dmg")
    (top / "wf.yaml").write_text(WORKFLOW)
    assert main(["build", str(top / "wf.yaml"), "--out", str(top / "data"), "--quiet", "--workers", "1"]) == 0
    return top


@pytest.fixture
def copy(built: Path, tmp_path: Path) -> tuple[list[str], Path]:
    shutil.copy(built / "wf.yaml", tmp_path / "wf.yaml")
    shutil.copytree(built / "data", tmp_path / "data")  # copy2: sizes and mtimes as they landed
    return [str(tmp_path / "wf.yaml"), "--out", str(tmp_path / "data")], tmp_path / "data"


def _overwrite_hpolys(folder: Path) -> tuple[dict, int]:
    """64 bytes of the first shard's /samples/hpolys set to 0xff (NaN as float32), in place; (entry, old mtime_ns)."""
    entry = json.loads((folder / "manifest.json").read_text())["shards"][0]
    path = folder / entry["path"]
    with h5py.File(path, "r") as f:
        offset = f["samples/hpolys"].id.get_offset()  # contiguous (shards are uncompressed by default)
    assert offset is not None
    mtime = path.stat().st_mtime_ns
    with open(path, "r+b") as fh:
        fh.seek(offset + 256)
        fh.write(b"\xff" * 64)
    with h5py.File(path, "r") as f:
        assert np.isnan(f["samples/hpolys"][()]).any()
    return entry, mtime


def _plan(capsys, args: list[str], *extra: str) -> tuple[int, dict[str, str]]:
    capsys.readouterr()
    code = main(["plan", *args, "--check", *extra])
    out = capsys.readouterr().out
    return code, {line.split()[0]: line for line in out.splitlines() if line.startswith("sim-")}


def test_plan_check_names_a_damaged_shard_and_build_rebuilds_it(copy, capsys) -> None:
    args, data = copy
    assert _plan(capsys, args) == (0, {})
    entry, _ = _overwrite_hpolys(data)
    code, lines = _plan(capsys, args)
    assert code == 1 and list(lines) == [entry["id"]], lines
    assert lines[entry["id"]].split()[1] == "build" and "stored file damaged" in lines[entry["id"]], lines
    capsys.readouterr()
    assert main(["build", *args, "--quiet", "--workers", "1"]) == 0
    assert "up to date" not in capsys.readouterr().out
    after = json.loads((data / "manifest.json").read_text())["shards"][0]
    assert after["id"] == entry["id"] and after["path"] != entry["path"] and not (data / entry["path"]).exists()
    assert after["sha256"] == entry["sha256"]  # rebuilt as it was built (deterministic)
    assert main(["validate", str(data)]) == 0
    assert _plan(capsys, args) == (0, {})


def test_an_untouched_mtime_hides_damage_from_the_cheap_check_not_from_verify(copy, capsys) -> None:
    """Cheap by default (size and mtime, no shard read); `--verify` reads every checksum."""
    args, data = copy
    entry, mtime = _overwrite_hpolys(data)
    os.utime(data / entry["path"], ns=(mtime, mtime))
    assert _plan(capsys, args) == (0, {})
    code, lines = _plan(capsys, args, "--verify")
    assert code == 1 and "stored file damaged (its sha256" in lines[entry["id"]], lines


def test_a_file_of_another_size_is_damaged(copy, capsys) -> None:
    args, data = copy
    entry = json.loads((data / "manifest.json").read_text())["shards"][1]
    with open(data / entry["path"], "ab") as fh:
        fh.write(b"\0" * 10)
    code, lines = _plan(capsys, args)
    assert code == 1 and "its size differs" in lines[entry["id"]], lines


def test_relabel_and_rewrite_keep_the_times_of_the_stages_they_did_not_run(copy) -> None:
    args, data = copy
    before = {e["id"]: e["seconds"] for e in json.loads((data / "manifest.json").read_text())["shards"]}
    assert all(s["paths"] > 0 and s["labels"] > 0 for s in before.values()), before
    assert main(["build", *args, "--quiet", "--workers", "1", "--set", "label.w_t=20"]) == 0  # relabel
    relabelled = {e["id"]: e["seconds"] for e in json.loads((data / "manifest.json").read_text())["shards"]}
    for sid, secs in relabelled.items():
        assert {s: v for s, v in secs.items() if s != "labels"} == {s: v for s, v in before[sid].items() if s != "labels"}
        assert secs["labels"] > 0 and secs["labels"] != before[sid]["labels"]
    assert main(["build", *args, "--quiet", "--workers", "1", "--set", "label.w_t=20",
                 "--set", "shards.compression=gzip"]) == 0  # rewrite
    rewritten = {e["id"]: e["seconds"] for e in json.loads((data / "manifest.json").read_text())["shards"]}
    assert rewritten == relabelled
