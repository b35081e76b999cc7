"""The build driver end to end on a real LocalCluster: determinism, relabel, source changes, regen, failures."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from allocgen.pipeline.cli import main
from helpers import assert_same_samples, samples_by_shard
from make_fixtures import write_m3ed_like_pcd

pytestmark = pytest.mark.e2e

WORKFLOW = """\
name: t
seed: 11
sources:
  - kind: random
    name: sim
    n_tiles: 3
  - kind: pcd
    name: forest
    path: forest_global.pcd
    n_tiles: 1
queries:
  per_tile: 3
shards:
  tiles_per_shard: 2
"""


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> Path:
    ws = tmp_path_factory.mktemp("build")
    write_m3ed_like_pcd(str(ws / "forest_global.pcd"), 200_000, seed=1)
    (ws / "wf.yaml").write_text(WORKFLOW)
    return ws


def build(ws: Path, out: str, *extra: str) -> int:
    return main(["build", str(ws / "wf.yaml"), "--out", str(ws / out), "--quiet", *extra])


@pytest.fixture(scope="module")
def reference(workspace: Path) -> Path:
    assert build(workspace, "ref", "--workers", "2") == 0
    return workspace / "ref"


def test_build_validates_and_is_up_to_date(workspace, reference, capsys):
    assert main(["validate", str(reference)]) == 0
    manifest = json.loads((reference / "manifest.json").read_text())
    assert [s["id"] for s in manifest["shards"]] == ["sim-0000", "sim-0001", "forest-0000"]
    total = sum(s["n_samples"] for s in manifest["shards"])
    rejects = sum(s["n_rejects"] for s in manifest["shards"])
    assert total > 0 and total + rejects >= 4 * 3  # every query is a sample or a counted reject
    with h5py.File(reference / manifest["shards"][2]["path"], "r") as f:
        assert list(f["tiles"]["environment"].asstr()[()]) == ["forest"]
    capsys.readouterr()
    assert main(["plan", str(workspace / "wf.yaml"), "--out", str(reference), "--check"]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[0] == f"plan against {reference / 'manifest.json'}"
    assert out.splitlines()[-1] == f"summary: up to date 3; {reference} is up to date"
    # a second build with nothing to do says so (it said "built 0 samples in 3.3s"), and starts no cluster
    assert build(workspace, "ref") == 0
    assert capsys.readouterr().out == f"{reference}: up to date (3 shards, {total} samples)\n"


def test_same_samples_with_one_worker(workspace, reference):
    assert build(workspace, "one", "--workers", "1") == 0
    assert_same_samples(samples_by_shard(reference), samples_by_shard(workspace / "one"))


def test_label_change_relabels_without_replanning(workspace, reference, capsys):
    work = workspace / "relabel"
    shutil.copytree(reference, work)
    capsys.readouterr()
    assert main(["plan", str(workspace / "wf.yaml"), "--out", str(work), "--set", "label.w_t=5", "--check"]) == 1
    out = capsys.readouterr().out
    assert [line.split()[1] for line in out.splitlines() if line.startswith(("sim-", "forest-"))] == ["relabel"] * 3
    # names what changed since the folder was built, and the folder it compared against
    assert f"settings changed since {work} was built:\n  label.w_t: 17.5 -> 5.0\n" in out, out
    assert out.splitlines()[-1] == "summary: relabel 3"
    before = samples_by_shard(work)
    built = {e["id"]: e["seconds"] for e in json.loads((work / "manifest.json").read_text())["shards"]}
    assert build(workspace, "relabel", "--set", "label.w_t=5", "--workers", "1") == 0
    after = samples_by_shard(work)
    manifest = json.loads((work / "manifest.json").read_text())
    for entry in manifest["shards"]:  # only labels ran: the other stages keep the times of the build that ran them
        assert entry["seconds"]["paths"] == built[entry["id"]]["paths"] > 0 and entry["seconds"]["labels"] > 0
        assert entry["seconds"]["corridors"] == built[entry["id"]]["corridors"]
    for shard in before:
        # Same corridors, new labels: a smaller time weight gives longer (not shorter) trajectories.
        n = min(len(before[shard]["tile"]), len(after[shard]["tile"]))
        assert n > 0
        assert np.array_equal(before[shard]["hpolys"][:n], after[shard]["hpolys"][:n])
        assert np.all(after[shard]["total_time"][:n] >= before[shard]["total_time"][:n] - 1e-3)
        assert not np.array_equal(before[shard]["ref_times"][:n], after[shard]["ref_times"][:n])
    assert main(["validate", str(work)]) == 0
    # Relabelling stored corridors gives exactly what a full build with the new weight gives.
    assert build(workspace, "fresh-wt5", "--set", "label.w_t=5", "--workers", "1") == 0
    assert_same_samples(after, samples_by_shard(workspace / "fresh-wt5"))
    assert not [p for p in (work / "shards").iterdir() if p.name not in {Path(e["path"]).name for e in manifest["shards"]}]


def test_changed_and_removed_sources_touch_only_their_shards(workspace, reference, capsys, tmp_path):
    ws = tmp_path
    shutil.copy(workspace / "forest_global.pcd", ws / "forest_global.pcd")
    (ws / "wf.yaml").write_text(WORKFLOW)
    shutil.copytree(reference, ws / "data")
    with open(ws / "forest_global.pcd", "ab") as fh:  # new content, same points: the key must still change
        fh.write(b"\n")
    capsys.readouterr()
    main(["plan", str(ws / "wf.yaml"), "--out", str(ws / "data")])
    out = capsys.readouterr().out
    lines = dict(line.split(None, 1) for line in out.splitlines() if line.startswith(("sim-", "forest-")))
    assert list(lines) == ["forest-0000"]  # up-to-date shards are counted, not listed
    assert lines["forest-0000"].startswith("build") and "tiles stage changed" in lines["forest-0000"]
    assert out.splitlines()[-1] == "summary: up to date 2, build 1"

    (ws / "wf.yaml").write_text(WORKFLOW.split("  - kind: pcd")[0] + "queries:\n  per_tile: 3\nshards:\n  tiles_per_shard: 2\n")
    capsys.readouterr()
    main(["plan", str(ws / "wf.yaml"), "--out", str(ws / "data")])
    assert "forest-0000                  remove" in capsys.readouterr().out
    assert main(["build", str(ws / "wf.yaml"), "--out", str(ws / "data"), "--quiet", "--workers", "1"]) == 0
    manifest = json.loads((ws / "data" / "manifest.json").read_text())
    assert [s["id"] for s in manifest["shards"]] == ["sim-0000", "sim-0001"]
    assert len(list((ws / "data" / "shards").glob("*.h5"))) == 2
    assert main(["validate", str(ws / "data")]) == 0


def test_regen_rebuilds_named_shards(workspace, reference, capsys):
    work = workspace / "regen"
    shutil.copytree(reference, work)
    before = samples_by_shard(work)
    old = json.loads((work / "manifest.json").read_text())["shards"][1]["path"]
    assert main(["regen", str(work), "--shard", "sim-0001", "--workers", "1", "--quiet"]) == 0
    new = json.loads((work / "manifest.json").read_text())["shards"][1]["path"]
    assert new != old and not (work / old).exists()
    assert_same_samples(before, samples_by_shard(work))
    capsys.readouterr()
    assert main(["regen", str(work), "--shard", "nope-0000"]) == 2
    assert "unknown shard id(s): nope-0000" in capsys.readouterr().err


def test_a_bad_source_is_recorded_and_the_rest_is_built(tmp_path, capsys):
    (tmp_path / "broken_global.pcd").write_bytes(b"# .PCD v0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
                                                 b"WIDTH 10\nHEIGHT 1\nPOINTS 10\nDATA binary\n" + b"\0" * 12)
    (tmp_path / "wf.yaml").write_text(WORKFLOW.replace("forest_global.pcd", "broken_global.pcd").replace("n_tiles: 3", "n_tiles: 1"))
    capsys.readouterr()
    assert main(["build", str(tmp_path / "wf.yaml"), "--out", str(tmp_path / "d"), "--workers", "1", "--quiet"]) == 1
    out = capsys.readouterr().out
    assert "FAILED shard forest-0000" in out and "broken_global.pcd" in out
    manifest = json.loads((tmp_path / "d" / "manifest.json").read_text())
    assert [s["id"] for s in manifest["shards"]] == ["sim-0000"]
    assert manifest["failed"][0]["source"] == "forest" and "broken_global.pcd" in manifest["failed"][0]["error"]
    assert main(["validate", str(tmp_path / "d")]) == 0


def test_until_runs_stages_and_writes_nothing(workspace, capsys):
    capsys.readouterr()
    assert build(workspace, "until", "--until", "paths", "--workers", "1") == 0
    out = capsys.readouterr().out
    assert "stopped after paths; nothing written" in out and " paths " in out and " corridors " not in out
    assert not list((workspace / "until").glob("shards/*.h5"))


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_remote_scheduler_gives_the_same_samples(workspace, reference):
    """`--scheduler` on a separately started Dask scheduler and worker (loopback) builds the same data."""
    import subprocess
    import time

    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        procs.append(subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", addr, "--nthreads", "1",
                                       "--nworkers", "1", "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                      cwd=Path(__file__).resolve().parent.parent))
        from distributed import Client

        with Client(addr, timeout="30s") as client:  # wait for the worker to join
            deadline = time.monotonic() + 60
            while not client.scheduler_info()["workers"] and time.monotonic() < deadline:
                time.sleep(0.2)
        assert build(workspace, "remote", "--scheduler", addr, "--insecure") == 0
        assert_same_samples(samples_by_shard(reference), samples_by_shard(workspace / "remote"))
    finally:
        for p in reversed(procs):
            p.terminate()
            p.wait(timeout=30)


def test_any_failure_to_read_a_source_fails_only_its_shards(tmp_path, capsys):
    """A reader exception that is not a SourceError (here trimesh's IndexError on a PLY face naming vertex 99 of 3)
    stopped the whole build with 0 samples: now that source's shards are recorded as failed, naming the file,
    and the other sources are built (exit 1)."""
    (tmp_path / "bad_faces.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                                            "property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
                                            "end_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 99\n")
    (tmp_path / "wf.yaml").write_text(WORKFLOW.replace("n_tiles: 3", "n_tiles: 1").replace(
        "  - kind: pcd\n    name: forest\n    path: forest_global.pcd\n    n_tiles: 1\n",
        "  - kind: mesh\n    path: bad_faces.ply\n    environment: indoor\n    n_tiles: 2\n"
    ).replace("tiles_per_shard: 2", "tiles_per_shard: 1"))
    capsys.readouterr()
    rc = main(["build", str(tmp_path / "wf.yaml"), "--out", str(tmp_path / "d"), "--workers", "1", "--quiet"])
    out = capsys.readouterr().out
    assert rc == 1, out
    manifest = json.loads((tmp_path / "d" / "manifest.json").read_text())
    assert [s["id"] for s in manifest["shards"]] == ["sim-0000"] and manifest["shards"][0]["n_samples"] > 0
    assert sorted(f["shard"] for f in manifest["failed"]) == ["bad_faces-0000", "bad_faces-0001"]
    assert all(f["source"] == "bad_faces" and "bad_faces.ply" in f["error"] for f in manifest["failed"]), manifest["failed"]
    assert "FAILED shard bad_faces-0000" in out and "(and 1 more shards of source bad_faces)" in out
    assert main(["validate", str(tmp_path / "d")]) == 0
