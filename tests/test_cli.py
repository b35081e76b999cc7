"""The command line: --version, `info`, `plan`'s summary, and one exit-code rule for every command
(0 ok; 1 the data has problems or the work failed; 2 usage or input errors, a folder that is not a dataset
included). Quick: a synthetic dataset and plans that compute nothing."""

from __future__ import annotations

import json
import tomllib
from collections import Counter
from pathlib import Path

import h5py
import pytest

from allocgen.pipeline.cli import EXIT_OK, EXIT_PROBLEMS, EXIT_USAGE, main
from allocgen.storage.manifest import Manifest
from synthetic import make_dataset

REPO = Path(__file__).resolve().parent.parent


def run(capsys, *argv: str) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = main(list(argv))
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("cli") / "ds"
    make_dataset(folder, n_shards=3, n_tiles=2, per_tile=4, environments=("sim", "forest"))
    m = Manifest.load(folder)
    for shard in ("urban-0000", "urban-0001"):  # one source failed for two shards: listed once, with the count
        m.add_failed("urban", "urban.pcd: no such file", shard=shard)
    m.save(folder)
    return folder


def test_version(capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    from importlib.metadata import version as installed_version

    version = installed_version("allocgen")  # pyproject's version is allocgen.__version__ (dynamic)
    assert tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["dynamic"]["version"] == {
        "attr": "allocgen.__version__"}
    assert exc.value.code == 0 and capsys.readouterr().out == f"allocgen {version} (dataset schema 1.0)\n"


NOT_A_DATASET = {  # argv of every command that takes a dataset folder; {ds} is the folder
    "validate": ["validate", "{ds}"],
    "info": ["info", "{ds}"],
    "report": ["report", "{ds}"],
    "show": ["show", "{ds}", "--sample", "s0000:0"],
    "regen": ["regen", "{ds}", "--shard", "s0000"],
}


@pytest.mark.parametrize("state", ["missing", "empty", "other-files"])
@pytest.mark.parametrize("command", sorted(NOT_A_DATASET))
def test_a_folder_that_is_not_a_dataset_is_exit_2(tmp_path, capsys, command, state) -> None:
    """`validate` gave 1 for a folder without manifest.json while report/show gave 2: now 2 everywhere."""
    ds = tmp_path / "ds"
    if state != "missing":
        ds.mkdir()
    if state == "other-files":
        (ds / "notes.txt").write_text("mine\n")
    before = sorted(tmp_path.rglob("*"))
    rc, out, err = run(capsys, *[a.format(ds=ds) for a in NOT_A_DATASET[command]])
    assert rc == EXIT_USAGE, (rc, out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"allocgen {command}: ") and str(ds) in lines[0], err
    assert "dataset" in lines[0] and "Traceback" not in err
    assert sorted(tmp_path.rglob("*")) == before  # nothing written


def test_exit_codes_on_data(dataset, tmp_path, capsys, monkeypatch) -> None:
    """0 for a valid dataset, 1 once the data has a problem (a listed shard missing, a manifest not JSON)."""
    assert run(capsys, "validate", str(dataset))[0] == EXIT_OK
    assert run(capsys, "info", str(dataset))[0] == EXIT_OK
    broken = tmp_path / "broken"
    make_dataset(broken, n_shards=2, n_tiles=1, per_tile=2, environments=("sim",))
    (broken / Manifest.load(broken).shards[1]["path"]).unlink()
    assert run(capsys, "validate", str(broken))[0] == EXIT_PROBLEMS
    rc, _, err = run(capsys, "info", str(broken))
    assert rc == EXIT_PROBLEMS and "missing" in err
    (broken / "manifest.json").write_text("{not json")
    for command in ("validate", "info", "report", "show"):  # report/show said 2 ("not a dataset")
        rc, _, err = run(capsys, command, str(broken))
        assert rc == EXIT_PROBLEMS, (command, err)
    # usage errors of the workflow commands
    monkeypatch.chdir(tmp_path)
    assert run(capsys, "build", str(tmp_path / "nope.yaml"))[0] == EXIT_USAGE
    assert run(capsys, "plan", str(tmp_path / "nope.yaml"))[0] == EXIT_USAGE
    wf = tmp_path / "wf.yaml"
    wf.write_text("name: t\nseed: 1\nsources:\n  - kind: random\n    n_tiles: 1\n")
    for command in ("build", "plan"):  # plan refuses what build refuses (it said "build: 1" for any folder)
        rc, _, err = run(capsys, command, str(wf), "--out", str(tmp_path / "broken"))  # not a dataset manifest
        assert rc == EXIT_USAGE and "not an allocgen dataset manifest" in err, err
        rc, _, err = run(capsys, command, str(wf), "--out", str(tmp_path))  # other files, no manifest
        assert rc == EXIT_USAGE and "not empty and not an allocgen dataset" in err, err
    assert run(capsys, "plan", str(wf), "--set", "label.vmax=2")[0] == EXIT_USAGE


def _tiles_by_environment(folder: Path) -> tuple[Counter, Counter]:
    """Samples and tiles per environment, read straight from the shard files (not through storage)."""
    samples, tiles = Counter(), Counter()
    for entry in json.loads((folder / "manifest.json").read_text())["shards"]:
        with h5py.File(folder / entry["path"], "r") as f:
            env = [e.decode() for e in f["tiles"]["environment"][()]]
            tiles.update(env)
            samples.update(env[t] for t in f["samples"]["tile"][()])
    return samples, tiles


def test_info_answers_at_a_glance(dataset, capsys) -> None:
    rc, out, err = run(capsys, "info", str(dataset))
    assert rc == EXIT_OK and not err, err
    lines = {line.split()[0] + (" " + line.split()[1] if line.startswith("split") else ""): line
             for line in out.splitlines() if not line.startswith(" ")}
    m = Manifest.load(dataset)
    assert f"schema {m.schema_version}" in lines["dataset"] and "name synthetic" in lines["dataset"]
    on_disk = sum((dataset / e["path"]).stat().st_size for e in m.shards) + (dataset / "manifest.json").stat().st_size
    assert lines["shards"].startswith(f"shards       3, {m.n_samples} samples") and f"{on_disk / 1e3:.1f} kB" in lines["shards"]
    samples, tiles = _tiles_by_environment(dataset)
    assert lines["environments"] == (f"environments {', '.join(f'{k} {samples[k]}' for k in sorted(samples))} (samples); "
                                     f"{', '.join(f'{k} {tiles[k]}' for k in sorted(tiles))} (tiles)")
    for protocol in ("random", "paper"):
        parts = lines[f"split {protocol}"].split(None, 2)[2].split("; ")
        assert [p.split()[0] for p in parts] == ["train", "val", "test"]
        assert sum(int(p.split()[1]) for p in parts) == (m.n_samples if protocol == "random" else
                                                         samples["sim"] + samples["forest"])
    stages = {st: len({e["keys"][st] for e in m.shards}) for st in m.shards[0]["keys"]}
    assert lines["stage"] == "stage keys   " + ", ".join(f"{st} {n} distinct" for st, n in stages.items())
    assert "failed       2 shard(s) or source(s):\n  source urban (2): urban.pcd: no such file\n" in out
    rc, out, _ = run(capsys, "info", str(dataset), "--shards")  # one line per shard: id, samples, size, keys
    rows = [line.split() for line in out.splitlines() if line.startswith("  s0")]
    assert rc == EXIT_OK and [(r[0], int(r[1])) for r in rows] == [(e["id"], e["n_samples"]) for e in m.shards]
    assert all(f"labels={e['keys']['labels'][:8]}" in r for r, e in zip(rows, m.shards))


def test_plan_summarises_unreadable_sources_once_and_check_fails(tmp_path, capsys, monkeypatch) -> None:
    """`plan workflows/paper.yaml` without the maps printed 650 lines, 325 "source unreadable", and exit 0
    even with --check. Now: long groups are one line, each unreadable source one line, --check exits 1."""
    monkeypatch.chdir(tmp_path)
    wf = tmp_path / "wf.yaml"
    wf.write_text("name: big\nseed: 1\nsources:\n  - {kind: random, name: sim, n_tiles: 40}\n"
                  "  - {kind: pcd, name: gone, path: gone.pcd, n_tiles: 30}\n  - {kind: pcd, name: lost, path: lost.pcd, n_tiles: 2}\n"
                  "shards:\n  tiles_per_shard: 1\n")
    rc, out, err = run(capsys, "plan", str(wf))
    lines = out.splitlines()
    assert rc == EXIT_OK and len(lines) <= 7, out
    assert lines[0] == f"plan against {Path('data') / 'big'} (no dataset there yet)"
    assert "40 shards (sim-0000 .. sim-0039) build       missing" in lines
    assert lines[2] == "2 source(s) cannot be read (32 shards would fail):"
    assert lines[3].startswith("  source gone (30 shards): ") and "gone.pcd" in lines[3]
    assert lines[4].startswith("  source lost (2 shards): ") and "lost.pcd" in lines[4]
    assert lines[-1] == "summary: build 72 (32 of them from unreadable sources)"
    rc, out, err = run(capsys, "plan", str(wf), "--check")
    assert rc == EXIT_PROBLEMS and err == "allocgen plan: 2 source(s) cannot be read\n"
    assert not (tmp_path / "data").exists()  # plan writes nothing
