"""Ctrl-C (SIGINT to the build's whole process group, as a terminal sends it) stops a real build with one line,
`interrupted`, and exit 130: no worker traceback, no Dask error line (`E Couldn't gather keys ...`), whether
it comes while the cluster's worker processes start or while shards run; the folder stays valid."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from allocgen.storage.manifest import Manifest
from allocgen.storage.validate import validate_dataset

pytestmark = pytest.mark.e2e
REPO = Path(__file__).resolve().parent.parent

WORKFLOW = """\
name: ctrlc
seed: 3
sources:
  - kind: random
    name: sim
    n_tiles: 6
queries:
  per_tile: 6
shards:
  tiles_per_shard: 1
"""


def _workers_starting(pid: int) -> bool:
    try:
        return any("multiprocessing" in " ".join(c.cmdline()) for c in psutil.Process(pid).children(recursive=True))
    except psutil.Error:
        return False


def _a_shard_landed(out: Path) -> bool:
    try:
        return len(Manifest.load(out).shards) >= 1
    except (OSError, ValueError):
        return False


@pytest.mark.parametrize("moment", ["workers starting", "a shard landed"])
def test_ctrl_c_prints_interrupted_and_nothing_of_dask(tmp_path: Path, moment: str) -> None:
    (tmp_path / "wf.yaml").write_text(WORKFLOW)
    out = tmp_path / "out"
    # as a terminal's foreground job: SIGINT at its default (a test run started in the background, e.g. `make
    # test &` in a script, inherits it ignored, and Python then never raises KeyboardInterrupt)
    proc = subprocess.Popen([sys.executable, "-m", "allocgen.pipeline.cli", "build", str(tmp_path / "wf.yaml"), "--out",
                             str(out), "--workers", "2"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 180
        ready = (lambda: _workers_starting(proc.pid)) if moment == "workers starting" else (lambda: _a_shard_landed(out))
        while time.monotonic() < deadline and proc.poll() is None and not ready():
            time.sleep(0.02)
        assert proc.poll() is None, "the build ended before it could be interrupted"
        os.killpg(proc.pid, signal.SIGINT)
        _, stderr = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    lines = [ln for ln in stderr.splitlines() if ln.strip() and not ln.startswith("shards ")]
    assert proc.returncode == 130 and lines == ["allocgen build: interrupted"], (proc.returncode, stderr)
    assert validate_dataset(out) == [] and not (out / ".lock").exists()
