"""The M_max 5 and 10 variants (workflows/paper.yaml, paper-m10.yaml): one real build per variant on a
cluttered tile. Where corridors need more than 5 polytopes, the M_max 10 build keeps them as samples and
the M_max 5 build rejects exactly those queries as too_many_segments (the paper drops them)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import h5py
import numpy as np
import pytest

from allocgen.pipeline.cli import main
from allocgen.pipeline.workflow import load_workflow
from allocgen.storage import ShardDataset

pytestmark = pytest.mark.e2e
REPO = Path(__file__).resolve().parent.parent
CLUTTERED = """
name: m{M}
seed: 5
sources:
  - kind: random
    name: sim
    n_tiles: 1
    options: {{pillars: [25, 35], walls: [2, 3], door_width: [1.2, 1.5]}}
queries:
  per_tile: 5
  min_distance: 11
corridor:
  max_segments: {M}
"""


def test_paper_workflows_differ_only_in_m_max() -> None:
    m5, m10 = load_workflow(REPO / "workflows" / "paper.yaml"), load_workflow(REPO / "workflows" / "paper-m10.yaml")
    assert (m5.corridor.max_segments, m10.corridor.max_segments) == (5, 10)
    assert dataclasses.replace(m10, name=m5.name, corridor=m5.corridor) == m5


def _build(tmp_path: Path, M: int) -> tuple[dict[int, int], dict[int, str]]:
    wf = tmp_path / f"m{M}.yaml"
    wf.write_text(CLUTTERED.format(M=M))
    out = tmp_path / f"out{M}"
    assert main(["build", str(wf), "--out", str(out), "--workers", "1", "--quiet"]) == 0
    assert main(["validate", str(out)]) == 0
    (shard,) = sorted((out / "shards").glob("*.h5"))
    with h5py.File(shard, "r") as f:
        assert int(f.attrs["M_max"]) == M and f["samples/hpolys"].shape[1] == M
        segments = dict(zip(f["samples/query"][()].tolist(), f["samples/n_segments"][()].tolist()))
        rejects = dict(zip(f["rejects/query"][()].tolist(), f["rejects/reason"].asstr()[()].tolist()))
    ds = ShardDataset(out, layout="allocnet")
    b = ds.get_batch(list(range(len(ds))))
    assert b["stacked_hpolys"].shape[-1] == M and b["n_segments"].tolist() == list(segments.values())
    return segments, rejects


def test_m_max_10_keeps_the_long_corridors_m_max_5_drops(tmp_path: Path) -> None:
    seg10, rej10 = _build(tmp_path, 10)
    seg5, rej5 = _build(tmp_path, 5)
    long = {q for q, m in seg10.items() if m > 5}
    assert long, f"no corridor of more than 5 polytopes on the cluttered tile: {seg10}"
    assert max(seg5.values()) <= 5
    assert {q for q, r in rej5.items() if r.startswith("too_many_segments")} == long
    assert not any(r.startswith("too_many_segments") for r in rej10.values())
    for q in seg5:  # the other queries are the same samples in both variants
        assert seg5[q] == seg10[q]
    assert np.all(np.array(sorted(set(seg5) | long)) == np.array(sorted(seg10)))
