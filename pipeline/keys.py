"""Stage keys: a hash of a stage's canonical config, its inputs' keys, the source content and the code version.

A shard records the key of every stage that built it; a build reruns exactly the stages whose key changed.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import Any

from pipeline.config import SourceConfig, Workflow

# Bump a stage's version when its code changes what it outputs.
CODE_VERSIONS: dict[str, str] = {"tiles": "1", "queries": "1", "paths": "1", "corridors": "1", "labels": "1"}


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
    """The key of every stage for one shard's tiles, chained so a change propagates downstream."""
    label = wf.label
    # Rest-to-rest queries do not depend on the labeler's limits or order (the states are zeros past
    # position), so relabeling with new limits reuses them; non-rest start states are drawn within the limits.
    query_limits = (label.kappa, label.v_max, label.a_max) if wf.queries.boundary == "nonrest" else None
    keys: dict[str, str] = {}
    keys["tiles"] = digest(["tiles", CODE_VERSIONS["tiles"], wf.seed, source_identity(source), source_hash, wf.tile, list(tile_indices)])
    keys["queries"] = digest(["queries", CODE_VERSIONS["queries"], keys["tiles"], wf.queries, query_limits])
    keys["paths"] = digest(["paths", CODE_VERSIONS["paths"], keys["queries"], wf.path])
    keys["corridors"] = digest(["corridors", CODE_VERSIONS["corridors"], keys["paths"], wf.corridor])
    keys["labels"] = digest(["labels", CODE_VERSIONS["labels"], keys["corridors"], wf.label])
    return keys
