"""Stage keys: a hash of a stage's canonical config, its inputs' keys, the source content and the code version.

A shard records the key of every stage that built it; a build reruns exactly the stages whose key changed.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from functools import cache
from pathlib import Path
from typing import Any

from pipeline.config import SourceConfig, Workflow
from pipeline.stages import STAGE, STAGE_TABLE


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


def source_identity(source: SourceConfig) -> dict[str, Any]:
    """What of a source entry defines its tiles (the path itself does not: its content hash does)."""
    return {"kind": source.kind, "name": source.name, "environment": source.environment, "options": source.options}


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
        # The shard layout (compression) is written by the labels step, so a change rewrites the shards.
        "labels": wf.shards.compression,
    }
    keys: dict[str, str] = {}
    upstream = None
    for stage in STAGE_TABLE:
        upstream = keys[stage.name] = digest([stage.name, code_version(stage.name), upstream, stage.settings(wf),
                                              also.get(stage.name)])
    return keys
