"""Stage keys: a change reaches exactly its stage and those downstream; every stage module is hashed."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from allocgen.pipeline.config import SourceConfig
from allocgen.pipeline.keys import LAYOUT, plan_change, shard_keys, stage_keys
from allocgen.pipeline.stages import STAGE_TABLE, STAGES
from allocgen.pipeline.workflow import workflow_from_dict

WF = workflow_from_dict({"name": "k", "seed": 1, "sources": [{"kind": "random", "name": "sim", "n_tiles": 8}]})
SRC = WF.sources[0]


def changed(a: dict, b: dict) -> list[str]:
    return [s for s in STAGES if a[s] != b[s]]


def test_a_change_invalidates_its_stage_and_everything_after():
    base = stage_keys(WF, SRC, "h", (0, 1))
    assert changed(base, stage_keys(WF, SRC, "h", (0, 1))) == []
    assert changed(base, stage_keys(replace(WF, label=replace(WF.label, w_t=5.0)), SRC, "h", (0, 1))) == ["labels"]
    # a storage setting is in no stage key (its own entry, LAYOUT: tests/test_rewrite.py)
    assert changed(base, stage_keys(replace(WF, shards=replace(WF.shards, compression="gzip")), SRC, "h", (0, 1))) == []
    assert changed(base, stage_keys(replace(WF, corridor=replace(WF.corridor, max_faces=30)), SRC, "h", (0, 1))) == ["corridors", "labels"]
    assert changed(base, stage_keys(replace(WF, path=replace(WF.path, range=1.0)), SRC, "h", (0, 1))) == ["paths", "corridors", "labels"]
    assert changed(base, stage_keys(WF, SRC, "other content", (0, 1))) == list(STAGES)
    assert changed(base, stage_keys(replace(WF, seed=2), SRC, "h", (0, 1))) == list(STAGES)
    # how many tiles a source has does not change the tiles it already has
    assert changed(base, stage_keys(WF, replace(SRC, n_tiles=20), "h", (0, 1))) == []
    other = SourceConfig(kind="random", name="sim", n_tiles=8, options={"pillars": [1, 2]})
    assert changed(base, stage_keys(WF, other, "h", (0, 1))) == list(STAGES)


def test_rest_queries_do_not_depend_on_the_labeler():
    base = stage_keys(WF, SRC, "h", (0,))
    snap = replace(WF, label=replace(WF.label, order="snap", v_max=2.0))
    assert changed(base, stage_keys(snap, SRC, "h", (0,))) == ["labels"]
    nonrest = replace(WF, queries=replace(WF.queries, boundary="nonrest"))
    assert changed(stage_keys(nonrest, SRC, "h", (0,)), stage_keys(replace(nonrest, label=snap.label), SRC, "h", (0,)))[0] == "queries"


def test_every_stage_module_is_hashed_into_a_stage_key():
    """A new stage module must be listed in a stage's `modules`, or its changes would not mark outputs stale."""
    pipeline = Path(__file__).resolve().parent.parent / "pipeline"
    listed = {name for stage in STAGE_TABLE for name in stage.modules}
    driver_side = {"__init__.py", "cli.py", "planning.py", "worker.py", "landing.py", "driver.py", "progress.py",
                   "config.py", "keys.py", "workflow.py", "records.py", "stages.py", "report.py", "figures.py", "warmup.py",
                   "evaluate.py", "remote.py"}
    modules = {p.relative_to(pipeline).as_posix() for p in pipeline.rglob("*.py")}
    assert modules - driver_side == listed


def test_a_storage_setting_alone_plans_a_rewrite():
    gz = replace(WF, shards=replace(WF.shards, compression="gzip"))
    base, other = shard_keys(WF, SRC, "h", (0,)), shard_keys(gz, SRC, "h", (0,))
    assert [k for k in base if base[k] != other[k]] == [LAYOUT]
    assert plan_change(base, base) == ("up_to_date", "")
    assert plan_change(base, other)[0] == "rewrite"
    relabel = shard_keys(replace(gz, label=replace(WF.label, w_t=5.0)), SRC, "h", (0,))
    assert plan_change(base, relabel)[0] == "relabel"  # the relabelled shard is written in the new layout anyway
    assert plan_change(base, shard_keys(replace(gz, seed=2), SRC, "h", (0,))) == ("build", "tiles stage changed")
