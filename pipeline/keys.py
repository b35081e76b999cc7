"""Stage keys: a hash of a stage's canonical config, its inputs' keys, the source content and the code version.

A shard records the key of every stage that built it; a build reruns exactly the stages whose key changed.
Storage-only settings (`shards.compression`) are in no stage key: they have their own entry, LAYOUT, beside the
stage keys, and a change of it alone rewrites the stored shards without recomputing anything (`plan_change`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from functools import cache
from pathlib import Path
from typing import Any

from allocgen.pipeline.config import SourceConfig, Workflow
from allocgen.pipeline.stages import STAGE, STAGE_TABLE, STAGES

LAYOUT = "layout"  # the shard_keys entry of the storage-only settings


@cache
def code_version(stage: str) -> str:
    """Hash of the source files of one stage (the stage table's `modules`), so any change to a stage's code marks
    its outputs (and everything downstream, through the chained keys) stale. Conservative by design: a stale
    label is worse than a recomputed one."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for name in STAGE[stage].modules:
        h.update(name.encode() + b"\0" + (root / name).read_bytes())
    return h.hexdigest()[:16]


def digest(obj: Any) -> str:
    """A short stable hash of JSON-able data."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=_jsonable)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def _jsonable(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj):
        return dataclasses.asdict(obj)
    if isinstance(obj, tuple):
        return list(obj)
    raise TypeError(f"cannot hash {type(obj).__name__}")


NOT_IN_KEYS = ("max_bytes",)  # source options that never change a tile


def source_identity(source: SourceConfig) -> dict[str, Any]:
    """What of a source entry defines its tiles (the path itself does not: its content hash does; nor does the
    read limit `max_bytes`, which changes what is refused, never what is built)."""
    options = {k: v for k, v in source.options.items() if k not in NOT_IN_KEYS}
    return {"kind": source.kind, "name": source.name, "environment": source.environment, "options": options}


def stage_keys(wf: Workflow, source: SourceConfig, source_hash: str, tile_indices: tuple[int, ...]) -> dict[str, str]:
    """The key of every stage for one shard's tiles, chained so a change propagates downstream.

    Each key hashes the stage's name, code version, the key before it, its workflow section (the stage
    table's `section`) and what else it reads, below."""
    label = wf.label
    # Rest-to-rest queries do not depend on the labeler's limits or order (the states are zeros past
    # position), so relabeling with new limits reuses them; non-rest start states are drawn within the limits.
    query_limits = (label.kappa, label.v_max, label.a_max) if wf.queries.boundary == "nonrest" else None
    also: dict[str, Any] = {
        "tiles": [wf.seed, source_identity(source), source_hash, list(tile_indices)],
        "queries": query_limits,
    }
    keys: dict[str, str] = {}
    upstream = None
    for stage in STAGE_TABLE:
        upstream = keys[stage.name] = digest([stage.name, code_version(stage.name), upstream, stage.settings(wf),
                                              also.get(stage.name)])
    return keys


def layout_key(wf: Workflow) -> str:
    """The key of the settings that change how a shard is stored but nothing it holds (compression)."""
    return digest([LAYOUT, wf.shards.compression])


def shard_keys(wf: Workflow, source: SourceConfig, source_hash: str, tile_indices: tuple[int, ...]) -> dict[str, str]:
    """What a shard records (root attribute and manifest entry `keys`): every stage key, plus LAYOUT."""
    return stage_keys(wf, source, source_hash, tile_indices) | {LAYOUT: layout_key(wf)}


def plan_change(old: dict[str, str], new: dict[str, str]) -> tuple[str, str]:
    """What a build does with a stored shard built with keys `old` when the workflow now gives `new`: (action,
    reason), action one of up_to_date | rewrite (same content, new layout) | relabel (labels only) | build."""
    changed = [s for s in STAGES if old.get(s) != new[s]]
    if changed == ["labels"]:
        return "relabel", "labels stage changed"
    if changed:
        return "build", f"{changed[0]} stage changed"
    if old.get(LAYOUT) != new[LAYOUT]:
        return "rewrite", "storage settings changed (shards.compression)"
    return "up_to_date", ""
