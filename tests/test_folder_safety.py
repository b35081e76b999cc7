"""Nothing outside the dataset folder is ever touched, and nothing the build did not write is deleted.

A crafted manifest (staged, listed or symlinked paths leaving DIR/shards, a symlinked shards/) is refused by
every command through the real CLI and by the reader, with one line naming the entry; decoy files around
the folder keep their bytes and times. A user's own files are never deleted: a non-empty folder that is not
a dataset is refused as --out, unlisted files in shards/ are left alone and reported by `validate`.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest

from helpers import build_dataset, random_workflow
from helpers import cli as run  # the real CLI entry point in-process: (exit code, stdout, stderr)

pytestmark = pytest.mark.e2e
WORKFLOW = random_workflow("safety", seed=3, n_tiles=2, per_tile=2)


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("safety")
    build_dataset(root, WORKFLOW)  # root/wf.yaml built into root/ds
    return root


def snapshot(root: Path, skip: Path) -> dict[str, tuple]:
    """Every path under `root` outside `skip` (the dataset folder): kind, bytes and mtime."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        if Path(dirpath) == skip or skip in Path(dirpath).parents:
            dirnames[:] = []
            continue
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            if p == skip:
                continue
            st = os.lstat(p)
            data = p.read_bytes() if p.is_file() and not p.is_symlink() else os.readlink(p) if p.is_symlink() else None
            out[str(p.relative_to(root))] = (st.st_mode, st.st_mtime_ns, data)
    return out


# Each craft edits a copy of the dataset (its folder, the parsed manifest) and returns the refused entry's text.
def _stage(rel: Callable[[Path], str]) -> Callable[[Path, dict], str]:
    def craft(ds: Path, m: dict) -> str:
        m["staging"] = [rel(ds)]
        return m["staging"][0]
    return craft


def _gone_shard(ds: Path, m: dict) -> str:
    """A listed shard the workflow no longer has (a build would remove it) whose path leaves the folder."""
    m["shards"].append(dict(m["shards"][0], id="gone-0000", path="../decoy.h5"))
    return "../decoy.h5"


def _symlinked_shard(ds: Path, m: dict) -> str:
    """A listed shard that is a symlink to a file outside the folder (regen / relabel would replace it)."""
    rel = m["shards"][1]["path"]
    shutil.copy(ds / rel, ds.parent / "decoy.h5")
    (ds / rel).unlink()
    (ds / rel).symlink_to(ds.parent / "decoy.h5")
    return rel


def _symlinked_shards_dir(ds: Path, m: dict) -> str:
    """shards/ itself a symlink to a folder holding a user's unlisted .h5 (a build deleted those)."""
    target = ds.parent / "elsewhere"
    shutil.copytree(ds / "shards", target)
    (target / "experiment1.h5").write_bytes(b"the user's own data")
    shutil.rmtree(ds / "shards")
    (ds / "shards").symlink_to(target)
    return "shards/ is a symlink"


CRAFTS = {
    "staging-dotdot": _stage(lambda ds: "../decoy.txt"),
    "staging-absolute": _stage(lambda ds: str(ds.parent / "decoy.txt")),
    "staging-dotdot-in-shards": _stage(lambda ds: "shards/../../decoy.h5"),
    "shard-path-dotdot": _gone_shard,
    "shard-symlink-out": _symlinked_shard,
    "shards-dir-symlink": _symlinked_shards_dir,
}
COMMANDS = {  # argv after the command name; {wf} {ds} {id}
    "build": ["build", "{wf}", "--out", "{ds}", "--workers", "1", "--quiet"],
    "relabel": ["build", "{wf}", "--out", "{ds}", "--workers", "1", "--quiet", "--set", "label.w_t=30"],
    "plan": ["plan", "{wf}", "--out", "{ds}"],
    "regen": ["regen", "{ds}", "--shard", "{id}", "--workers", "1", "--quiet"],
    "validate": ["validate", "{ds}"],
}


@pytest.mark.parametrize("command", sorted(COMMANDS))
@pytest.mark.parametrize("craft", sorted(CRAFTS))
def test_crafted_manifest_touches_nothing_outside(built: Path, tmp_path: Path, craft: str, command: str) -> None:
    root = tmp_path / "around"
    root.mkdir()
    ds = root / "ds"
    shutil.copytree(built / "ds", ds)
    shutil.copy(built / "wf.yaml", root / "wf.yaml")
    for name in ("decoy.txt", "decoy.h5"):
        (root / name).write_text(f"decoy {name}\n")
    m = json.loads((ds / "manifest.json").read_text())
    entry = CRAFTS[craft](ds, m)
    (ds / "manifest.json").write_text(json.dumps(m))
    before = snapshot(root, ds)
    argv = [a.format(wf=root / "wf.yaml", ds=ds, id=m["shards"][1]["id"]) for a in COMMANDS[command]]
    rc, out, err = run(*argv)
    assert snapshot(root, ds) == before, f"{command} changed files outside {ds}"
    assert rc == 1, (rc, out, err)
    if command == "validate":
        assert entry in out, out
    else:
        lines = err.strip().splitlines()
        assert len(lines) == 1 and entry in lines[0] and "Traceback" not in err, err
    if craft == "shards-dir-symlink":
        assert (root / "elsewhere" / "experiment1.h5").read_bytes() == b"the user's own data"


@pytest.mark.parametrize("craft", sorted(CRAFTS))
def test_reader_and_report_refuse_crafted_manifests(built: Path, tmp_path: Path, craft: str) -> None:
    from allocgen.storage.dataset import ShardDataset

    root = tmp_path / "around"
    root.mkdir()
    ds = root / "ds"
    shutil.copytree(built / "ds", ds)
    (root / "decoy.txt").write_text("decoy\n")
    m = json.loads((ds / "manifest.json").read_text())
    entry = CRAFTS[craft](ds, m)
    (ds / "manifest.json").write_text(json.dumps(m))
    before = snapshot(root, ds)
    with pytest.raises(ValueError) as exc:
        ShardDataset(ds)
    assert entry in str(exc.value)
    rc, out, err = run("report", str(ds), "--out", str(ds / "report"))
    assert rc == 0 and "FAILS validation" in out, (out, err)  # the report shows the problems; it reads no escaped file
    assert snapshot(root, ds) == before


def test_build_refuses_a_folder_that_is_not_a_dataset(built: Path, tmp_path: Path) -> None:
    """`mkdir -p d/shards; echo x > d/shards/experiment1.h5; allocgen build wf --out d` deleted the file."""
    d = tmp_path / "d"
    (d / "shards").mkdir(parents=True)
    (d / "shards" / "experiment1.h5").write_text("x\n")
    rc, out, err = run("build", str(built / "wf.yaml"), "--out", str(d), "--workers", "1", "--quiet")
    assert rc == 2, (out, err)
    assert len(err.strip().splitlines()) == 1 and str(d) in err and "not an allocgen dataset" in err
    assert (d / "shards" / "experiment1.h5").read_text() == "x\n"
    assert sorted(p.name for p in d.rglob("*")) == ["experiment1.h5", "shards"]
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "manifest.json").write_text('{"name": "a web app"}')
    rc, _, err = run("build", str(built / "wf.yaml"), "--out", str(tmp_path / "other"), "--quiet")
    assert rc == 2 and "not an allocgen dataset manifest" in err
    assert (tmp_path / "other" / "manifest.json").read_text() == '{"name": "a web app"}'


def test_unlisted_files_are_left_alone_and_reported(built: Path, tmp_path: Path) -> None:
    ds = tmp_path / "ds"
    shutil.copytree(built / "ds", ds)
    (ds / "shards" / "experiment1.h5").write_text("x\n")
    (ds / "shards" / "notes.txt").write_text("mine\n")
    rc, out, err = run("build", str(built / "wf.yaml"), "--out", str(ds), "--workers", "1", "--quiet",
                       "--set", "label.w_t=25")  # a relabel: every listed shard is replaced and deleted
    assert rc == 0, err
    assert (ds / "shards" / "experiment1.h5").read_text() == "x\n" and (ds / "shards" / "notes.txt").read_text() == "mine\n"
    rc, out, _ = run("validate", str(ds))
    assert rc == 1
    assert sorted(out.strip().splitlines()) == ["shards/experiment1.h5: not listed in manifest",
                                               "shards/notes.txt: not listed in manifest (not a shard file; left alone)"]
    listed = {Path(e["path"]).name for e in json.loads((ds / "manifest.json").read_text())["shards"]}
    assert {p.name for p in (ds / "shards").iterdir()} == listed | {"experiment1.h5", "notes.txt"}


def test_lock_file_is_removed_when_a_build_ends(built: Path, tmp_path: Path) -> None:
    ds = tmp_path / "ds"
    shutil.copytree(built / "ds", ds)
    assert run("build", str(built / "wf.yaml"), "--out", str(ds), "--quiet")[0] == 0  # up to date: no cluster
    assert not (ds / ".lock").exists()
    rc, _, _ = run("regen", str(ds), "--shard", "nope-0000")  # a refused regen also leaves no lock
    assert rc == 2 and not (ds / ".lock").exists()


def test_lock_file_symlink_is_not_followed(built: Path, tmp_path: Path) -> None:
    """DIR/.lock a symlink to a user's file: the build wrote its pid into (truncated) that file."""
    ds = tmp_path / "ds"
    shutil.copytree(built / "ds", ds)
    (tmp_path / "precious.txt").write_text("keep me\n")
    (ds / ".lock").symlink_to(tmp_path / "precious.txt")
    rc, _, err = run("build", str(built / "wf.yaml"), "--out", str(ds), "--quiet")
    assert rc == 2 and ".lock" in err and len(err.strip().splitlines()) == 1, err
    assert (tmp_path / "precious.txt").read_text() == "keep me\n"
