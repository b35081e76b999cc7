"""Helpers shared by the test modules: the CLI in-process, small random-map workflows, shard samples.

Importable as `helpers` from every test (pyproject's pytest `pythonpath` puts tests/ on sys.path, as it does
tests/fixtures and tests/bad_inputs for `make_fixtures` and `make_bad_inputs`).
"""

from __future__ import annotations

import contextlib
import io
import json
import subprocess
from pathlib import Path
from typing import Any, NamedTuple

import h5py
import numpy as np

from allocgen.pipeline.cli import main as cli_main


class CliResult(NamedTuple):
    rc: int
    out: str
    err: str


def cli(*argv: str) -> CliResult:
    """The real `allocgen` entry point in-process (no interpreter start): exit code, stdout, stderr."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli_main([str(a) for a in argv])
    return CliResult(rc, out.getvalue(), err.getvalue())


def random_workflow(name: str, seed: int, n_tiles: int, per_tile: int, tiles_per_shard: int | None = 1,
                    **sections: dict[str, Any]) -> str:
    """A workflow of one random-map source `sim` (the smallest real build), plus any extra sections."""
    text = (f"name: {name}\nseed: {seed}\nsources:\n  - kind: random\n    name: sim\n    n_tiles: {n_tiles}\n"
            f"queries:\n  per_tile: {per_tile}\n")
    if tiles_per_shard is not None:
        text += f"shards:\n  tiles_per_shard: {tiles_per_shard}\n"
    for section, values in sections.items():
        text += f"{section}:\n" + "".join(f"  {k}: {json.dumps(v)}\n" for k, v in values.items())
    return text


def build_dataset(root: Path, workflow: str, name: str = "ds", *extra: str) -> Path:
    """Write `root/wf.yaml` and build it in-process into `root/name` (one worker, quiet); its folder."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "wf.yaml").write_text(workflow)
    r = cli("build", root / "wf.yaml", "--out", root / name, "--workers", "1", "--quiet", *extra)
    assert r.rc == 0, r.err
    return root / name


def samples_by_shard(folder: Path) -> dict[str, dict[str, np.ndarray]]:
    """/samples arrays of every listed shard, keyed by shard id (file names carry a random suffix)."""
    manifest = json.loads((folder / "manifest.json").read_text())
    out = {}
    for entry in manifest["shards"]:
        with h5py.File(folder / entry["path"], "r") as f:
            out[entry["id"]] = {k: v[()] for k, v in f["samples"].items()}
    return out


def assert_same_samples(got: dict, want: dict, only: set[str] | None = None,
                        keys: tuple[str, ...] | None = None) -> None:
    """The shards `only` (default: all of `want`) hold byte-identical /samples arrays (`keys`, default all)."""
    ids = set(want) if only is None else only
    assert set(got) == ids, (sorted(got), sorted(ids))
    for sid in ids:
        names = keys or tuple(want[sid])
        if keys is None:
            assert set(got[sid]) == set(want[sid]), sid
        for name in names:
            a, b = want[sid][name], got[sid][name]
            assert a.dtype == b.dtype and a.shape == b.shape, (sid, name)
            assert a.tobytes() == b.tobytes(), f"{sid} /samples/{name} differs"


def one_line_error(err: str, *must_contain: str) -> str:
    """`err` is exactly one non-empty line, no traceback, containing every `must_contain`; that line."""
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert len(lines) == 1, lines
    assert "Traceback" not in err
    for s in must_contain:
        assert s in lines[0], (s, lines[0])
    return lines[0]


def self_signed_cert(folder: Path) -> tuple[Path, Path]:
    """(certificate, key) in `folder`: a self-signed certificate for 127.0.0.1, for a TLS Dask scheduler of a test."""
    cert, key = folder / "cert.pem", folder / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(cert),
                    "-days", "2", "-subj", "/CN=localhost", "-addext", "subjectAltName=IP:127.0.0.1,DNS:localhost"],
                   check=True, capture_output=True, timeout=60)
    return cert, key
