"""The shard contract as data: the schema files, the docs and conventions they give, the JSON form of HDF5 values.

The ground floor of `storage`: imports nothing of the project, so both the writer (`storage.shard`) and the
validator (`storage.validate`) build on it and neither needs the other's internals (the writer imports the
validator to verify what it wrote; the validator never imports the writer).
"""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

# schemas/ of the source tree, or storage/schemas/ of an installed wheel (pyproject's package-dir)
SCHEMA_DIR = next((d for d in (Path(__file__).resolve().parent / "schemas", Path(__file__).resolve().parent.parent / "schemas")
                   if (d / "shard.schema.json").is_file()), Path(__file__).resolve().parent.parent / "schemas")


@cache
def load_schema(name: str) -> dict[str, Any]:
    """schemas/<name>.schema.json as a dict ("shard", "manifest" or "workflow")."""
    return json.loads((SCHEMA_DIR / f"{name}.schema.json").read_text())


def dataset_docs(group: str, name: str) -> tuple[str, str]:
    """(description, units) of /group/name from schemas/shard.schema.json, the one source of truth."""
    schema = load_schema("shard")
    props = schema["properties"]["datasets"]["properties"]
    extra = schema.get("x-extra-fields", {})
    path = f"/{group}/{name}"
    spec = props.get(path) or extra.get(path)
    if spec is None and group == "candidates":  # the label-stage inputs of rejected queries: /samples' fields
        base = props.get(f"/samples/{name}") or extra.get(f"/samples/{name}")
        if base is not None:
            return f"{extra['/candidates/']['description']}: {base['description']}", base["x-units"]
    if spec is None:
        return "additional field, not described in schemas/shard.schema.json", "unknown"
    return spec["description"], spec["x-units"]


def conventions() -> dict[str, str]:
    """The layout conventions written as root attributes (schemas/shard.schema.json x-conventions)."""
    return dict(load_schema("shard").get("x-conventions", {}))


def jsonable(v: Any) -> Any:
    """numpy / HDF5 values (arrays, scalars, bytes, nested lists and dicts) as plain JSON-able Python."""
    if isinstance(v, np.ndarray):
        return [jsonable(x) for x in v.tolist()]
    if isinstance(v, (np.bool_, bool)):
        return bool(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating):
        return float(v)
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    if isinstance(v, dict):
        return {str(k): jsonable(x) for k, x in v.items()}
    if v is None or isinstance(v, (int, float, str)):
        return v
    return str(v)
