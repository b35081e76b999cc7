"""Bad input through the real CLI: every malformed workflow (YAML tags that construct objects, huge,
negative, NaN values, empty lists, ...) is one line naming the file, exit 2, no traceback, nothing written;
every malformed map file (PCD, PLY, XYZ, bags, meshes, paths to non-map files) is a SourceError naming the
file, and a build records it as a failed source (exit 1) while it builds the others.

The corpus is `tests/bad_inputs/make_bad_inputs.py` (generated, deterministic).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

import make_bad_inputs as bad
from allocgen.pipeline.cli import main as cli_main
from allocgen.pipeline.config import SourceConfig
from allocgen.pipeline.sources import SourceError, load_source
from allocgen.storage.manifest import Manifest
from allocgen.storage.validate import validate_dataset
from helpers import one_line_error


def _build(wf: Path, out: Path, capfd: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """`allocgen build WF --out OUT --workers 1` through the real CLI entry point, in-process (no interpreter
    start); stdout and stderr captured at the file descriptors, so the Dask workers' output is in them too."""
    capfd.readouterr()
    rc = cli_main(["build", str(wf), "--out", str(out), "--workers", "1"])
    cap = capfd.readouterr()
    return rc, cap.out, cap.err


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, str]]:
    return bad.write_bad_inputs(str(tmp_path_factory.mktemp("bad")))


def _params(names: dict, needing_fix: dict, flaky: dict | None = None) -> list:
    flaky = flaky or {}
    out = []
    for n in sorted(names):
        if n in needing_fix:
            out.append(pytest.param(n, marks=pytest.mark.xfail(strict=True, reason=f"needs fix: {needing_fix[n]}")))
        elif n in flaky:  # the bug reads uninitialised memory: it fails only sometimes, so strict is impossible
            out.append(pytest.param(n, marks=pytest.mark.xfail(strict=False, reason=f"needs fix: {flaky[n]}")))
        else:
            out.append(n)
    return out


@pytest.mark.e2e
@pytest.mark.parametrize("name", _params(bad.WORKFLOWS, bad.WORKFLOWS_NEEDING_FIX))
def test_bad_workflow_is_one_line_exit_2(corpus, tmp_path: Path, capsys, name: str) -> None:
    path = corpus["workflows"][name]
    out = tmp_path / "out"
    cwd = os.getcwd()
    os.chdir(tmp_path)  # a YAML tag that ran os.system would leave PWNED here
    try:
        # a case that loads today (xfail) must not start a whole build: `plan` reads the workflow the same way
        command = "plan" if name in bad.WORKFLOWS_NEEDING_FIX else "build"
        rc = cli_main([command, path, "--out", str(out)] + (["--workers", "1"] if command == "build" else []))
    finally:
        os.chdir(cwd)
    cap = capsys.readouterr()
    assert rc == 2, (rc, cap.err)
    one_line_error(cap.err, f"allocgen {command}: ", path)
    assert not out.exists(), "a refused workflow created the output folder"
    assert not (tmp_path / "PWNED").exists()


@pytest.mark.e2e
@pytest.mark.parametrize("name", sorted(bad.OVERRIDES))
def test_bad_override_is_one_line_exit_2(tmp_path: Path, capsys, name: str) -> None:
    wf = tmp_path / "ok.yaml"
    wf.write_text(bad.BASE)
    out = tmp_path / "out"
    rc = cli_main(["build", str(wf), "--out", str(out), "--set", bad.OVERRIDES[name]])
    cap = capsys.readouterr()
    assert rc == 2, (rc, cap.err)
    one_line_error(cap.err, "allocgen build: ")
    assert not out.exists()


@pytest.mark.e2e
def test_missing_workflow_and_out_is_a_file(tmp_path: Path, capsys) -> None:
    rc = cli_main(["build", str(tmp_path / "nope.yaml")])
    assert rc == 2
    one_line_error(capsys.readouterr().err, "nope.yaml", "no such workflow file")
    rc = cli_main(["validate", str(tmp_path / "nope")])
    assert rc == 2
    one_line_error(capsys.readouterr().err, "no such dataset folder")


@pytest.mark.e2e
def test_out_is_a_file(tmp_path: Path, capsys) -> None:
    wf = tmp_path / "ok.yaml"
    wf.write_text(bad.BASE)
    (tmp_path / "file").write_text("x")
    rc = cli_main(["build", str(wf), "--out", str(tmp_path / "file")])
    assert rc == 2
    one_line_error(capsys.readouterr().err, "file")


@pytest.mark.parametrize("name", _params(bad.SOURCES, bad.SOURCES_NEEDING_FIX, bad.SOURCES_NONDETERMINISTIC))
def test_bad_map_file_is_a_source_error_naming_it(corpus, name: str) -> None:
    kind, _ = bad.SOURCES[name]
    path = corpus["sources"][name]
    with pytest.raises(SourceError) as info:
        load_source(SourceConfig(kind=kind, name="s", path=path, options=bad.SOURCE_OPTIONS.get(name, {})), "/")
    msg = str(info.value)
    assert "\n" not in msg and name in msg, msg


def _bad_sources_workflow(corpus, folder: Path) -> tuple[Path, dict[str, str]]:
    """One workflow: a good random source plus every bad file that is a SourceError today, and paths outside the
    workflow's folder (relative ../.. and absolute) to a non-map file."""
    sources = ["  - kind: random\n    name: good\n    n_tiles: 1\n"]
    expect: dict[str, str] = {}  # source name -> text the failure line must contain
    entries = [(n, bad.SOURCES[n][0], corpus["sources"][n]) for n in sorted(bad.SOURCES)
               if n not in bad.SOURCES_NEEDING_FIX and n not in bad.SOURCES_NONDETERMINISTIC]
    for i, (name, kind, path) in enumerate(entries):
        sname = f"bad{i:02d}"
        options = f"    options: {json.dumps(bad.SOURCE_OPTIONS[name])}\n" if name in bad.SOURCE_OPTIONS else ""
        sources.append(f"  - kind: {kind}\n    name: {sname}\n    n_tiles: 1\n    path: {json.dumps(path)}\n" + options)
        expect[sname] = name
    passwd = corpus["sources"]["passwd_as_map"]
    rel = os.path.relpath(passwd, folder)  # ../../.../passwd_as_map: outside the workflow's folder
    assert rel.startswith("..")
    sources.append(f"  - kind: pcd\n    name: relative_outside\n    n_tiles: 1\n    path: {json.dumps(rel)}\n")
    sources.append("  - kind: mesh\n    name: etc_passwd\n    n_tiles: 1\n    path: /etc/passwd\n")
    expect.update(relative_outside="passwd_as_map", etc_passwd="/etc/passwd")
    wf = folder / "many.yaml"
    wf.write_text("name: many\nseed: 2\nsources:\n" + "".join(sources) + "queries:\n  per_tile: 2\n")
    return wf, expect


@pytest.mark.e2e
def test_build_records_every_bad_source_and_builds_the_rest(corpus, tmp_path: Path, capfd) -> None:
    wf, expect = _bad_sources_workflow(corpus, tmp_path)
    out = tmp_path / "ds"
    rc, stdout, stderr = _build(wf, out, capfd)
    assert rc == 1, (rc, stdout[-2000:], stderr[-2000:])
    assert "Traceback" not in stdout + stderr
    failed = {line.split("FAILED shard ")[1].split(":")[0]: line for line in stdout.splitlines() if "FAILED shard" in line}
    for sname, text in expect.items():
        line = failed.get(f"{sname}-0000")
        assert line is not None, f"no FAILED line for {sname} ({text})"
        assert text in line, line
    assert len(failed) == len(expect)
    m = Manifest.load(out)
    assert [s["id"] for s in m.shards] == ["good-0000"] and m.shards[0]["n_samples"] > 0
    assert {f["source"] for f in m.failed} == set(expect)
    assert all("\n" not in f["error"] for f in m.failed)
    assert validate_dataset(out) == []
    print(f"{len(expect)} bad sources recorded as failed; good shard built")


@pytest.mark.e2e
def test_build_records_a_missing_source_file(tmp_path: Path, capfd) -> None:
    wf = tmp_path / "missing.yaml"
    wf.write_text("name: missing\nseed: 2\nsources:\n  - kind: pcd\n    name: gone\n    path: nowhere/map.pcd\n"
                  "  - kind: random\n    name: good\n    n_tiles: 1\nqueries:\n  per_tile: 2\n")
    out = tmp_path / "ds"
    rc, stdout, stderr = _build(wf, out, capfd)
    assert rc == 1 and "Traceback" not in stderr
    assert any("FAILED shard gone-0000" in line and "nowhere/map.pcd" in line and "not found" in line
               for line in stdout.splitlines()), stdout
    m = Manifest.load(out)
    assert [s["id"] for s in m.shards] == ["good-0000"] and {f["source"] for f in m.failed} == {"gone"}  # one record per failed shard
    assert validate_dataset(out) == []


@pytest.mark.e2e
def test_build_with_no_usable_map_exits_1_and_says_why_once_per_source(tmp_path: Path, capfd) -> None:
    """Maps a user can get wrong: a room smaller than the tile, a map in millimetres, an unreadable file; two
    shards each. The build exits 1 with 0 samples, each source's reason (with the numbers) and warning once."""
    rng = np.random.default_rng(0)
    room = np.concatenate([rng.uniform([0, 0, 0], [8, 6, 0.01], (4000, 3)), rng.uniform([0, 0, 0], [0.01, 6, 3], (2000, 3))])
    np.savetxt(tmp_path / "room.xyz", room, fmt="%.4f")
    forest = np.concatenate([rng.uniform([0, 0, 0], [60, 60, 0.05], (30000, 3)), rng.uniform([0, 0, 0], [60, 60, 8], (5000, 3))])
    np.savetxt(tmp_path / "forest_mm.xyz", forest * 1000.0, fmt="%.1f")
    (tmp_path / "broken.pcd").write_bytes(b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 10\nHEIGHT 1\n"
                                          b"POINTS 10\nDATA binary\n" + bytes(12))
    wf = tmp_path / "maps.yaml"
    wf.write_text("name: maps\nseed: 1\nsources:\n"
                  "  - {kind: pcd, name: room, path: room.xyz, n_tiles: 4}\n"
                  "  - {kind: pcd, name: mm, path: forest_mm.xyz, n_tiles: 4}\n"
                  "  - {kind: pcd, name: broken, path: broken.pcd, n_tiles: 4}\n"
                  "tile:\n  max_attempts: 2\nshards:\n  tiles_per_shard: 2\nqueries:\n  per_tile: 2\n")
    rc, out, stderr = _build(wf, tmp_path / "ds", capfd)
    assert rc == 1, (rc, out, stderr)
    assert "Traceback" not in out + stderr
    assert "the dataset has 0 samples:" in out, out
    room_line = [line for line in out.splitlines() if line.startswith("  source room:")]
    assert len(room_line) == 1 and "map_smaller_than_tile" in room_line[0] and "8 x 6" in room_line[0] \
        and "12.5 x 12.5 x 5" in room_line[0], out
    mm_warn = [line for line in out.splitlines() if line.startswith("  WARNING source mm:")]
    assert len(mm_warn) == 1 and "6e+04 x 6e+04" in mm_warn[0] and "options.scale" in mm_warn[0], out
    mm_line = [line for line in out.splitlines() if line.startswith("  source mm:")]
    assert len(mm_line) == 1 and "min_points 500" in mm_line[0], out
    failed = [line for line in out.splitlines() if "FAILED shard broken" in line]
    assert len(failed) == 1 and "broken.pcd" in failed[0] and "(and 1 more shards of source broken)" in failed[0], out
    assert sum("broken.pcd" in line for line in stderr.splitlines()) <= 1, stderr  # logged once, not per shard
    assert validate_dataset(tmp_path / "ds") == []
