"""Workflow files: YAML checked against `schemas/workflow.schema.json`, loaded into `pipeline.config` records.

Errors are one line naming the file, the line and the dotted key, e.g.
`workflows/demo.yaml:14: label.v_max: -1 is less than or equal to the minimum of 0`; a key written by
`--set` is named by that option instead (`--set label.vmax=2: label.vmax: unknown key; did you mean
label.v_max?`).
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import glob
import math
import os
import re
import unicodedata
from functools import cache
from pathlib import Path
from typing import Any

import jsonschema

try:  # PyYAML is in the build extra: a base install reads and validates shards (workflow_from_dict) without it
    import yaml
except ImportError:  # pragma: no cover - exercised by tests/test_packaging.py's base environment
    yaml = None  # type: ignore[assignment]

from allocgen.pipeline.config import (
    CorridorConfig,
    LabelConfig,
    PathConfig,
    QueryConfig,
    ShardConfig,
    SourceConfig,
    TileConfig,
    Workflow,
)
from allocgen.storage.files import FileRefused, read_limited
from allocgen.storage.objectstore import ObjectStoreError, is_url, parse_url
from allocgen.storage.schema import load_schema

SECTIONS: dict[str, type] = {
    "tile": TileConfig,
    "queries": QueryConfig,
    "path": PathConfig,
    "corridor": CorridorConfig,
    "label": LabelConfig,
    "shards": ShardConfig,
}


class ConfigError(Exception):
    """A workflow that cannot be used; the message is one line naming the file and key."""


class UsageError(ConfigError):
    """Bad command-line arguments (a folder, a shard id, an option): exit 2 with one line, like a bad workflow."""


@cache
def workflow_schema() -> dict[str, Any]:
    return load_schema("workflow")


def _key_lines(node: yaml.Node, label: str, prefix: tuple = ()) -> dict[tuple, int]:
    """Map each key path in a composed YAML tree to its 1-based line; a repeated key is an error
    (YAML would silently keep the last one)."""
    lines: dict[tuple, int] = {prefix: node.start_mark.line + 1}
    if isinstance(node, yaml.MappingNode):
        for key_node, value_node in node.value:
            path = prefix + (key_node.value,)
            if path in lines and len(path) > len(prefix):
                raise ConfigError(f"{label}:{key_node.start_mark.line + 1}: {_dotted(path)}: duplicate key "
                                  f"(first on line {lines[path]})")
            lines.update(_key_lines(value_node, label, path))
            lines[path] = key_node.start_mark.line + 1
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            lines.update(_key_lines(item, label, prefix + (i,)))
    return lines


def _dotted(path: tuple) -> str:
    return ".".join(str(p) if str(p).isprintable() else repr(p) for p in path) or "(top level)"


MAX_YAML_DEPTH = 64  # a workflow is a few levels deep; deeper is a mistake or an attack
MAX_YAML_NODES = 100_000  # values after alias expansion: a workflow has hundreds, an alias bomb billions


def _check_node_graph(root: yaml.Node, label: str, with_line: bool = True) -> None:
    """Refuse a composed YAML tree that is recursive (an alias inside its own anchor), nested too deeply or
    that expands to too many values through aliases: everything after parsing walks the expanded tree."""
    sizes: dict[int, int] = {}  # node id -> number of values it expands to (aliases share one node)
    on_path: set[int] = set()
    stack: list[tuple[yaml.Node, int, bool]] = [(root, 1, False)]
    while stack:
        node, depth, done = stack.pop()
        key = id(node)
        children = ([n for kv in node.value for n in kv] if isinstance(node, yaml.MappingNode)
                    else list(node.value) if isinstance(node, yaml.SequenceNode) else [])
        where = f"{label}:{node.start_mark.line + 1}" if with_line else label
        if done:
            on_path.discard(key)
            sizes[key] = 1 + sum(sizes[id(c)] for c in children)
            if sizes[key] > MAX_YAML_NODES:
                raise ConfigError(f"{where}: YAML expands to more than {MAX_YAML_NODES} "
                                  f"values through aliases (an alias bomb?)")
            continue
        if key in sizes:
            continue
        if key in on_path:
            raise ConfigError(f"{where}: recursive YAML alias (an anchor used inside itself)")
        if depth > MAX_YAML_DEPTH:
            raise ConfigError(f"{where}: YAML nested deeper than {MAX_YAML_DEPTH} levels")
        on_path.add(key)
        stack.append((node, depth, True))
        stack.extend((c, depth + 1, False) for c in children)


def _safe_yaml(text: str, label: str, with_line: bool = True) -> tuple[Any, yaml.Node | None]:
    """Parse YAML text into (data, composed tree), refusing recursion, excessive depth and alias bombs
    before anything expands them; yaml errors propagate."""
    _need_yaml(label)
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
    except RecursionError:  # PyYAML's composer recurses per nesting level
        raise ConfigError(f"{label}: YAML nested too deeply to read") from None
    if node is None:
        return None, None
    _check_node_graph(node, label, with_line)
    loader = yaml.SafeLoader(text)
    try:
        return loader.construct_document(node), node
    finally:
        loader.dispose()


def _need_yaml(label: str) -> None:
    if yaml is None:
        raise ConfigError(f"{label}: reading YAML needs PyYAML: pip install 'allocgen[build]'")


def _parse_yaml(text: str, label: str) -> tuple[Any, dict[tuple, int]]:
    _need_yaml(label)
    try:
        data, node = _safe_yaml(text, label)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f"{label}:{mark.line + 1}" if mark else label
        raise ConfigError(f"{where}: invalid YAML: {exc.problem or exc.context}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{label}: invalid YAML: {str(exc).splitlines()[0]}") from None
    return data, (_key_lines(node, label) if node is not None else {})


def _secret(assignment: str) -> bool:
    """A `--set` whose value may be a secret, never echoed: under storage_options (credentials), however the key is
    misspelt, or any key naming a key, secret, token or password."""
    key = re.split(r"[=:\s]", assignment, maxsplit=1)[0].lower()
    return key.startswith("storage") or bool(re.search(r"secret|token|passw|(^|[._])key($|[._])", key))


def _origin(assignment: str) -> str:
    """How an error names a `--set`: with its value, unless that may be a secret."""
    return f"--set {re.split(r'[=:]', assignment, maxsplit=1)[0]}" if _secret(assignment) else f"--set {assignment[:120]}"


def apply_override(data: dict[str, Any], assignment: str) -> tuple:
    """Apply one `--set dotted.key=value` (value parsed as YAML) to the raw workflow dict; list items by
    index (`sources.0.n_tiles=5`). Returns the key path it replaced or created (its outermost new mapping)."""
    origin = _origin(assignment)
    _need_yaml(origin)
    key, sep, raw = assignment.partition("=")
    if not sep or not key:
        raise ConfigError(f"{origin}: expected dotted.key=value")
    shown = "(not shown: it may be a secret)" if _secret(key) else repr(raw[:80])
    try:
        value, _ = _safe_yaml(raw, f"--set {key}: value {shown}", with_line=False)
    except yaml.YAMLError:
        raise ConfigError(f"--set {key}: value {shown} is not valid YAML") from None
    parts: list[str | int] = [int(p) if p.isdigit() else p for p in key.split(".")]
    target: Any = data
    created: tuple | None = None  # the first mapping this assignment had to create
    for i, part in enumerate(parts[:-1]):
        try:
            target = target[part]
        except (KeyError, IndexError, TypeError):
            if isinstance(target, dict) and isinstance(part, str):
                created = created or tuple(parts[: i + 1])
                target = target.setdefault(part, {})
            elif isinstance(target, list):
                raise ConfigError(f"--set {key}: no item {part} in {_dotted(tuple(parts[:i]))} "
                                  f"(items 0..{len(target) - 1})") from None
            else:
                raise ConfigError(f"--set {key}: {_dotted(tuple(parts[: i + 1]))} does not exist") from None
    last = parts[-1]
    if isinstance(target, list):
        if not isinstance(last, int) or last >= len(target):
            raise ConfigError(f"--set {key}: no item {last} in {_dotted(tuple(parts[:-1]))}")
        target[last] = value
    elif isinstance(target, dict):
        target[str(last)] = value
    else:
        raise ConfigError(f"--set {key}: {_dotted(tuple(parts[:-1]))} is not a mapping")
    return created or tuple(parts[:-1]) + ((str(last),) if isinstance(target, dict) else (last,))


def _first_error(data: Any, lines: dict[tuple, int | str], label: str) -> str | None:
    validator = jsonschema.Draft202012Validator(workflow_schema())
    errors = sorted(validator.iter_errors(data), key=lambda e: (len(e.absolute_path), list(map(str, e.absolute_path))))
    if not errors:
        return None
    err = errors[0]
    # Descend into anyOf/allOf wrappers so the message names the innermost cause.
    while err.context:
        err = sorted(err.context, key=lambda e: -len(e.absolute_path))[0]
    path = tuple(err.absolute_path)
    if err.validator == "additionalProperties":
        extra = sorted(set(err.instance) - set(err.schema.get("properties", {})))
        if extra:
            known = sorted(err.schema.get("properties", {}))
            close = difflib.get_close_matches(str(extra[0]), known, n=1, cutoff=0.6)
            hint = f"; did you mean {_dotted(path + (close[0],))}?" if close else f" (known: {', '.join(known)})"
            path = path + (extra[0],)
            return f"{_where(label, lines, path)}: {_dotted(path)}: unknown key{hint}"
    if path[:1] == ("storage_options",):  # may hold a secret: say what is wrong, never the value
        return f"{_where(label, lines, path)}: {_dotted(path)}: {_without_value(err)} (the value is not shown: it may be a secret)"
    return f"{_where(label, lines, path)}: {_dotted(path)}: {err.message}"


def _without_value(err: jsonschema.ValidationError) -> str:
    """A schema error's complaint without the offending value (jsonschema's messages start with its repr)."""
    rule = err.schema.get(err.validator) if isinstance(err.schema, dict) else None
    if err.validator == "type":
        return f"must be of type {rule}"
    if err.validator == "minLength":
        return "must not be empty"
    if err.validator == "pattern":
        return f"must match {rule}"
    return f"fails the schema's {err.validator!r} rule"


def _where(label: str, lines: dict[tuple, int | str], path: tuple) -> str:
    """Where the key at `path` was written: FILE:LINE, or the `--set KEY=VALUE` that wrote it."""
    for cut in range(len(path), -1, -1):
        if path[:cut] in lines:
            where = lines[path[:cut]]
            return where if isinstance(where, str) else f"{label}:{where}"
    return label


def _finite_numbers(value: Any, path: tuple = ()) -> tuple | None:
    """The path of the first NaN/inf number in `value`, JSON Schema accepts them as numbers."""
    if isinstance(value, float) and not math.isfinite(value):
        return path
    if isinstance(value, dict):
        items = value.items()
    elif isinstance(value, list):
        items = enumerate(value)
    else:
        return None
    for k, v in items:
        bad = _finite_numbers(v, path + (k,))
        if bad is not None:
            return bad
    return None


def _check_cross_fields(sections: dict[str, Any], label: str, lines: dict[tuple, int | str]) -> None:
    """Constraints between keys that the schema cannot state; caught here so a build never starts on them."""
    size, q = sections["tile"].size, sections["queries"]
    if 2 * q.margin >= min(size):
        path = ("queries", "margin")
        raise ConfigError(f"{_where(label, lines, path)}: queries.margin: {q.margin:g} m leaves no room in a tile of size {size}")
    if q.max_per_tile is not None and q.max_per_tile < q.per_tile:
        path = ("queries", "max_per_tile")
        raise ConfigError(f"{_where(label, lines, path)}: queries.max_per_tile: {q.max_per_tile} < per_tile {q.per_tile}")
    diag = (size[0] ** 2 + size[1] ** 2 + size[2] ** 2) ** 0.5
    if q.min_distance is not None and q.min_distance >= diag - 2 * q.margin:
        path = ("queries", "min_distance")
        raise ConfigError(f"{_where(label, lines, path)}: queries.min_distance: {q.min_distance:g} m cannot fit in a tile "
                          f"of size {size} with margin {q.margin:g} m")


def _section(cls: type, values: dict[str, Any]):
    kwargs = dict(values)
    if cls is TileConfig and "size" in kwargs:
        kwargs["size"] = tuple(float(x) for x in kwargs["size"])
    # a float setting written as a whole number (`--set label.v_max=2`) is still a float: the same key,
    # the same stored attribute type as 2.0
    for f in dataclasses.fields(cls):
        if f.type in (float, "float", "float | None") and isinstance(kwargs.get(f.name), int) and not isinstance(kwargs[f.name], bool):
            kwargs[f.name] = float(kwargs[f.name])
    return cls(**kwargs)


SOURCE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")  # as `sources[].name` in the schema: it names shards and files


def _derived_name(entry: dict[str, Any], label: str, lines: dict[tuple, int | str], i: int) -> str:
    """The name of a source without `name:`: its file's stem (or its kind), folded to the characters shard ids
    allow ("wald ü (2).pcd" -> "wald_u_2"); a stem with nothing usable left is refused, naming the source."""
    first = entry.get("path")
    first = first[0] if isinstance(first, list) and first else first
    stem = Path(first).stem if first else entry["kind"]
    if first and glob.has_magic(stem):  # a glob ("survey/*.laz"): its stem without wildcards, else its folder's name
        stem = re.sub(r"[*?\[\]]", "", stem).strip("_.- ") or Path(first).parent.name or entry["kind"]
    kept = "".join(c if c.isascii() and (c.isalnum() or c in "_.-") else "" if unicodedata.combining(c) else "_"
                   for c in unicodedata.normalize("NFKD", stem))  # accents dropped, anything else an underscore
    name = re.sub(r"_+", "_", kept).strip("_.-")
    if not SOURCE_NAME.match(name):
        path = ("sources", i, "path")
        raise ConfigError(f"{_where(label, lines, path)}: sources.{i}: cannot derive a source name from {stem!r}; "
                          f"set sources.{i}.name (letters, digits, _ . -)")
    return name


def _resolved_path(path: str | list[str] | None, base_dir: str) -> str | tuple[str, ...] | None:
    """A source's path (or each of its paths) made absolute against the workflow's folder; a URL (s3://bucket/key:
    workers read it from the bucket) is kept as written."""
    if not path:
        return None
    if isinstance(path, (list, tuple)):
        return tuple(_resolved_path(p, base_dir) for p in path)  # type: ignore[misc]
    return path if is_url(path) else os.path.normpath(os.path.join(base_dir, path))


def _resolved_options(entry: dict[str, Any], base_dir: str) -> dict[str, Any]:
    """A source's options, with a pcd source's `poses` file made absolute like its path (a regen from the
    manifest resolves nothing against the workflow's folder)."""
    options = dict(entry.get("options") or {})
    if entry.get("kind") == "pcd" and isinstance(options.get("poses"), str):
        options["poses"] = os.path.normpath(os.path.join(base_dir, options["poses"]))
    return options


def _sources(raw: list[dict[str, Any]], label: str, lines: dict[tuple, int | str], base_dir: str) -> tuple[SourceConfig, ...]:
    out: list[SourceConfig] = []
    seen: set[str] = set()
    for i, entry in enumerate(raw):
        name = entry.get("name") or _derived_name(entry, label, lines, i)
        if name in seen:
            path = ("sources", i, "name")
            raise ConfigError(f"{_where(label, lines, path)}: sources.{i}.name: duplicate source name {name!r}")
        seen.add(name)
        for path in [entry["path"]] if isinstance(entry.get("path"), str) else entry.get("path") or []:
            if is_url(path):  # only s3:// is storage: another scheme is refused here, before anything is written
                try:
                    parse_url(path)
                except ObjectStoreError as exc:
                    raise ConfigError(f"{_where(label, lines, ('sources', i, 'path'))}: sources.{i}.path: {exc}") from None
        out.append(
            SourceConfig(
                kind=entry["kind"],
                name=name,
                # Relative paths are relative to the workflow file; stored resolved so workers anywhere agree.
                path=_resolved_path(entry.get("path"), base_dir),
                environment=entry.get("environment"),
                n_tiles=entry.get("n_tiles", SourceConfig.n_tiles),
                options=_resolved_options(entry, base_dir),
            )
        )
    return tuple(out)


def workflow_from_dict(data: Any, label: str = "<workflow>", lines: dict[tuple, int | str] | None = None, base_dir: str = ".") -> Workflow:
    """Validate a raw workflow mapping and build the `Workflow` record."""
    lines = lines or {}
    if not isinstance(data, dict):
        raise ConfigError(f"{label}: expected a mapping of workflow keys, got {type(data).__name__}")
    bad = _finite_numbers(data)
    if bad is not None:
        raise ConfigError(f"{_where(label, lines, bad)}: {_dotted(bad)}: NaN and infinity are not allowed")
    problem = _first_error(data, lines, label)
    if problem:
        raise ConfigError(problem)
    sections = {key: _section(cls, data.get(key) or {}) for key, cls in SECTIONS.items()}
    _check_cross_fields(sections, label, lines)
    return Workflow(name=data["name"], seed=int(data["seed"]), sources=_sources(data["sources"], label, lines, base_dir),
                    base_dir=base_dir, storage_options=copy.deepcopy(data.get("storage_options") or {}), **sections)


MAX_WORKFLOW_BYTES = 16 << 20


def load_workflow(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> Workflow:
    """Read, override (`--set`), validate and build a workflow file."""
    path = Path(path)
    label = str(path)
    try:  # a regular file of bounded size: /dev/zero or a FIFO is refused at once, never read
        text = read_limited(path, MAX_WORKFLOW_BYTES, "a workflow is a few kB of YAML").decode("utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{label}: no such workflow file") from None
    except FileRefused as exc:
        raise ConfigError(f"{label}: cannot read workflow: {exc.why}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{label}: cannot read workflow: {exc}") from None
    data, lines = _parse_yaml(text, label)
    if data is None:
        raise ConfigError(f"{label}: the workflow file is empty")
    data = copy.deepcopy(data)
    for assignment in overrides:
        if not isinstance(data, dict):
            break
        assigned = apply_override(data, assignment)
        # errors at or under the assigned key name the command line, not the file's (replaced) lines
        lines = {k: v for k, v in lines.items() if k[: len(assigned)] != assigned}
        lines[assigned] = _origin(assignment)
    return workflow_from_dict(data, label, lines, base_dir=str(path.resolve().parent))


def workflow_to_dict(wf: Workflow) -> dict[str, Any]:
    """The resolved workflow as JSON-able data (stored in the manifest, reloadable by workflow_from_dict); never
    its storage_options (they may hold a secret)."""
    out: dict[str, Any] = {"name": wf.name, "seed": wf.seed, "sources": []}
    for src in wf.sources:
        out["sources"].append({k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(src).items()
                               if v is not None})
    for key in SECTIONS:
        section = dataclasses.asdict(getattr(wf, key))
        out[key] = {k: list(v) if isinstance(v, tuple) else v for k, v in section.items()}
    return out
