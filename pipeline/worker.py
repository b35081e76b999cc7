"""The shard worker: computes one shard (or relabels a stored one) on a Dask worker and writes its file.

`run_shard` returns a `ShardOutcome`; only the driver touches the manifest (`pipeline.landing`). On Dask the
driver runs `run_shard_encoded`, whose result is the outcome as JSON bytes that `outcome_from_bytes` checks:
the driver never unpickles what a cluster sends (a cluster that others can reach may send anything).
The driver imports this module too (for `run_shard_encoded`, which Dask pickles by reference, and the outcome
records), so it imports no stage module at the top: the stages (numba, scipy) load on a worker's first
shard (`pipeline.stages`), never in the driver (tests/test_cli.py checks it).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import re
import shutil
import stat
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from allocgen import __version__
from allocgen.pipeline.config import SourceConfig, Workflow
from allocgen.pipeline.planning import ShardPlan
from allocgen.pipeline.shardwork import (
    Candidate,
    ShardResult,
    Watcher,
    compute_shard,
    label_candidates,
    reject_order,
)
from allocgen.pipeline.sources import MapCloud, SourceError, load_source
from allocgen.pipeline.workflow import workflow_from_dict, workflow_to_dict
from allocgen.storage.cache import ObjectCache, local_source
from allocgen.storage.objectstore import ObjectStore, ObjectStoreError, is_url
from allocgen.storage.paths import shard_path
from allocgen.storage.shard import (
    ShardMeta,
    arrays_to_records,
    corridor_records,
    read_shard,
    reject_records,
    rewrite_shard,
    tile_records,
    write_shard,
)

log = logging.getLogger("allocgen.worker")


@dataclass
class ShardOutcome:
    """What one shard's run produced: counts for the summary, and (when written) its manifest fields."""

    shard_id: str
    source: str
    action: str = "build"  # the plan's: build | relabel | rewrite
    warnings: list[str] = field(default_factory=list)
    error: str | None = None  # the source could not be read, or (crashed) the task raised
    crashed: bool = False  # the task raised (a bug): stops the build unless --keep-going
    n_samples: int = 0
    rejects: Counter = field(default_factory=Counter)  # "stage:code" -> count
    reject_examples: dict[str, str] = field(default_factory=dict)  # "stage:code" -> one detail
    seconds: dict[str, float] = field(default_factory=dict)
    entered: dict[str, int] = field(default_factory=dict)
    environments: Counter = field(default_factory=Counter)
    # how the source's observed space was decided and its load warnings (None: not loaded, e.g. a relabel)
    source_info: dict[str, Any] | None = None
    # set when the shard was written (until == "labels")
    path: str | None = None
    sha256: str = ""
    n_rejects: int = 0
    bytes: int = 0
    keys: dict[str, str] = field(default_factory=dict)
    tiles: list[str] = field(default_factory=list)


PROGRESS_TOPIC = "allocgen-progress"  # Dask event topic of in-shard progress (worker -> driver)
PROGRESS_EVERY = 0.5  # seconds between a shard's progress events


@dataclass
class ShardProgress:
    """How far one running shard is: `queries` of its tiles x per_tile have left the pipeline (a rejected tile
    counts as all its queries; a query waiting for its label is not done yet)."""

    task: str  # the Dask key of the shard's task, unique per build: the shard's own driver knows it
    queries: int
    samples: int
    rejects: dict[str, int]  # stage -> rejects so far


def shard_progress(task: str, res: ShardResult, per_tile: int, until: str) -> ShardProgress:
    rejects = Counter(r.stage for r in res.rejects)
    before_labels = sum(rejects.values()) - rejects["tiles"] - rejects["labels"]
    # queries through the corridors stage: counted as they enter (a fresh build), or all of them at once
    # (a relabel starts from the stored rejects and candidates)
    through = max(res.entered["queries"], before_labels + len(res.candidates))
    waiting = len(res.candidates) - res.entered["labels"] if until == "labels" else 0
    return ShardProgress(task, per_tile * rejects["tiles"] + through - waiting, len(res.samples), dict(rejects))


def progress_watcher(per_tile: int, until: str) -> Watcher:
    """Inside a Dask worker: a watcher that sends the shard's progress to the driver at most every
    PROGRESS_EVERY seconds (an event on PROGRESS_TOPIC). Elsewhere (in-process calls): None."""
    try:  # imported here: the worker module imports without Dask (in-process runs, tests)
        from distributed import get_worker

        worker = get_worker()
    except (ImportError, ValueError):
        return None
    task, last = str(worker.get_current_task()), [0.0]

    def watch(res: ShardResult) -> None:
        now = time.monotonic()
        if now - last[0] >= PROGRESS_EVERY:
            last[0] = now
            worker.log_event(PROGRESS_TOPIC, dataclasses.asdict(shard_progress(task, res, per_tile, until)))

    return watch


_CLOUDS: dict[tuple[str, str, str, Any], Any] = {}


class SourceLoadError(Exception):
    """Reading one source failed (whatever the reader raised): only that source's shards fail."""


def _cloud(source: SourceConfig, base_dir: str, content_hash: str, tile_xy: tuple[float, float] | None = None) -> MapCloud:
    """A loaded map, kept per worker process (the latest one) so a source's shards load it once; a source
    that failed to load is remembered too, so its other shards fail at once instead of re-reading it."""
    key = (source.name, content_hash, repr(sorted(source.options.items())), tile_xy)
    if key not in _CLOUDS:
        _CLOUDS.clear()  # maps can be GBs: keep one
        try:
            _CLOUDS[key] = load_source(source, base_dir, tile_xy, cached_plausibility(source, content_hash, cache_root()))
        except SourceError as exc:
            _CLOUDS[key] = SourceLoadError(str(exc))
        except Exception as exc:  # noqa: BLE001 - any reader failure (ValueError, MemoryError, ...) is this source's
            first = str(exc).splitlines()[0][:300] if str(exc) else ""
            _CLOUDS[key] = SourceLoadError(f"{source.path or source.name}: cannot read source {source.name!r}: "
                                           f"{type(exc).__name__}: {first}".rstrip(": "))
    if isinstance(_CLOUDS[key], SourceLoadError):
        raise _CLOUDS[key]
    return _CLOUDS[key]


CACHE_ENV = "ALLOCGEN_CACHE"  # the workers' cache folder; default $XDG_CACHE_HOME/allocgen or ~/.cache/allocgen
OBSERVATION_SUFFIX = ".obsgrid"


def cache_root() -> Path:
    """The worker's own cache folder (never a dataset's: a folder from someone else could carry planted entries)."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "allocgen"


def cache_folder(root: Path, kind: str) -> Path | None:
    """The folder of one kind of cache entry (made private if missing), or None when it cannot be trusted: a
    symlink, not a folder, not this user's, or writable by others. The caller then computes without caching."""
    folder = Path(root) / kind
    try:
        folder.mkdir(mode=0o700, parents=True, exist_ok=True)
        for p in (Path(root), folder):
            st = os.lstat(p)
            if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o022:
                log.warning("%s: not a private folder of this user; the %s cache is off", p, kind)
                return None
    except OSError as exc:
        log.warning("%s: cannot use the %s cache folder (%s); the cache is off", folder, kind, exc)
        return None
    return folder


def cached_arrays(root: Path, kind: str, key: str, suffix: str, dtypes: dict[str, str],
                  compute: Callable[[], dict[str, Any]], valid: Callable[[dict[str, Any]], bool] | None = None
                  ) -> dict[str, Any]:
    """The arrays of entry `key` (hex) in the worker's `kind` cache, or `compute()`'s, written atomically for the
    next process; a damaged entry, or one whose arrays `valid` refuses, is rebuilt, never trusted
    (`storage.arraycache`), and an untrusted cache folder (`cache_folder`) is not used."""
    from allocgen.storage.arraycache import CacheDamaged, entry_path, load_arrays, save_arrays

    folder = cache_folder(root, kind)
    if folder is None:
        return compute()
    path = entry_path(folder, key, suffix)
    try:
        arrays = load_arrays(path, key, dtypes)
        if arrays is not None and _holds(valid, arrays):
            return arrays
        if arrays is not None:
            log.warning("%s: not what the %s cache holds; rebuilding it", path, kind)
    except (CacheDamaged, ValueError, OSError) as exc:
        log.warning("%s; rebuilding it", exc)
    arrays = compute()
    try:
        save_arrays(path, key, arrays)
    except OSError as exc:
        log.warning("%s: cannot write the %s cache (%s)", path, kind, exc)
    return arrays


def _holds(valid: Callable[[dict[str, Any]], bool] | None, arrays: dict[str, Any]) -> bool:
    """Whether `valid` accepts an entry's arrays; any exception it raises (on crafted arrays) is a refusal."""
    try:
        return valid is None or bool(valid(arrays))
    except Exception:  # noqa: BLE001 - an entry that makes the check fail is not used
        return False


def _entry_key(*parts: Any) -> str:
    from allocgen.pipeline.keys import digest

    return hashlib.sha256(digest(list(parts)).encode()).hexdigest()


def attach_observation(cloud: MapCloud, wf: Workflow, source: SourceConfig, source_hash: str, root: Path) -> None:
    """Give a scanned map with sensor positions its observation grid (`pipeline.observed`) from the cache,
    content-addressed by everything that shapes it (the source's content hash and options, the grid resolution,
    the tiles stage's code); a missing or damaged entry is built and written atomically."""
    from allocgen.pipeline import tiles  # a stage module: loaded on the worker only (see top)
    from allocgen.pipeline.keys import code_version
    from allocgen.pipeline.observed import ObservationGrid

    res = float(wf.tile.grid_resolution)
    index = tiles.crop_index(cloud, wf.tile, source.options)
    if index.positions is None or (index.observation is not None and index.observation.resolution == res):
        return
    key = _entry_key("observation-grid", code_version("tiles"), source.kind, source_hash, source.options, res)
    loaded: list[ObservationGrid] = []  # the grid of an entry read back (its arrays checked by from_arrays)
    cached_arrays(root, "observed", key, OBSERVATION_SUFFIX, ObservationGrid.ARRAYS,
                  lambda: tiles.observation_grid(index, res).to_arrays(),
                  lambda a: loaded.append(ObservationGrid.from_arrays(a)) is None)
    if loaded:  # else built here: tiles.observation_grid attached it
        index.observation = loaded[-1]


def cached_plausibility(source: SourceConfig, source_hash: str, root: Path) -> Callable[..., list[str]]:
    """`sources.plausibility_warnings` for `load_source`, from the worker's cache: a pure function of the loaded
    map (~0.2 s of CPU for a 1 M-point map, a k-d tree and two RANSAC planes, in every worker of every build),
    content-addressed by the source's content hash and options, the text's `where`, the tile and the code."""
    from allocgen.pipeline.keys import code_version
    from allocgen.pipeline.sources import plausibility_warnings

    def warnings_of(points: Any, where: str, tile_xy: tuple[float, float]) -> list[str]:
        import numpy as np

        key = _entry_key("plausibility", code_version("tiles"), source.kind, source_hash, source.options, where,
                         list(tile_xy))
        computed: list[list[str]] = []

        def compute() -> dict[str, Any]:
            computed.append(plausibility_warnings(points, where, tile_xy))
            return {"text": np.frombuffer(json.dumps(computed[0]).encode(), np.uint8)}

        arrays = cached_arrays(root, "warnings", key, ".warnings", {"text": "|u1"}, compute,
                               lambda a: _lines(a["text"]) is not None)
        if computed:
            return computed[0]
        lines = _lines(arrays["text"]) or []
        for w in lines:  # as plausibility_warnings logs them
            log.warning("%s", w)
        return lines

    return warnings_of


def _lines(text: Any) -> list[str] | None:
    """The list of lines JSON-encoded in a uint8 array, or None if it holds anything else."""
    try:
        lines = json.loads(text.tobytes().decode())
    except (ValueError, RecursionError):  # not JSON, or nested past the parser's depth
        return None
    return lines if isinstance(lines, list) and all(isinstance(w, str) for w in lines) else None


SHAPING_SECTIONS = ("seed", "tile", "queries", "path", "corridor", "label")  # of workflow_to_dict; not `shards` (storage)


def shard_meta(wf: Workflow, plan: ShardPlan) -> ShardMeta:
    """The root attributes of the shard `plan` builds: its dimensions, every label setting, and its provenance
    (a one-line description, the generator and its version, the source file and checksum, every setting)."""
    from allocgen.pipeline.corridors import guaranteed_clearance  # a stage module: loaded on the worker only (see top)

    lab, src = wf.label, plan.spec.source
    # every label setting is a root attribute of its own name (ShardMeta has a field for each)
    settings = {f.name: getattr(lab, f.name) for f in dataclasses.fields(lab)}
    recorded = workflow_to_dict(wf)
    source = next(s for s in recorded["sources"] if s.get("name") == src.name)
    generated = src.kind == "random"
    return ShardMeta(shard_id=plan.shard_id, M_max=wf.corridor.max_segments, F_max=wf.corridor.max_faces,
                     kappa=lab.kappa, tile_size=tuple(wf.tile.size), keys=plan.keys, **settings,
                     min_clearance=guaranteed_clearance(wf.corridor, wf.tile.safety_radius),
                     description=f"allocgen shard {plan.shard_id}: tiles of source {src.name!r} ({src.kind}"
                                 f"{', generated maps' if generated else ''}), start/goal queries, RRT* paths, convex "
                                 "corridors and their MINCO reference time allocations (AllocNet training data)",
                     generator="allocgen", generator_version=__version__,
                     source_file="" if generated or not src.path else os.path.basename(os.path.normpath(src.path)),
                     source_checksum="" if generated else plan.source_hash,
                     settings=json.dumps({k: recorded[k] for k in SHAPING_SECTIONS}, sort_keys=True),
                     source_settings=json.dumps(source, sort_keys=True))


def fetch_listed_shard(url: str, rel: str, sha256: str, storage_options: dict[str, Any] | None = None) -> Path:
    """A listed shard of a bucket dataset in this worker's cache, its content checked against the manifest's sha256
    (a damaged object is never relabelled or rewritten into a new shard)."""
    store = ObjectStore(url, storage_options)
    cache = ObjectCache()
    obj, got = cache.fetch(store, rel)
    cache.trim(keep={obj})  # bounded: older fetched shards go first
    if got != sha256:
        raise ObjectStoreError(f"{store.where(rel)}: checksum mismatch: object sha256 {got}, manifest {sha256}")
    return obj


def stored_candidates(path: Path) -> ShardResult:
    """A stored shard's tiles, label-stage inputs (samples and /candidates) and earlier-stage rejects."""
    data = read_shard(path)
    rows = corridor_records(data["samples"]) + corridor_records(data.get("candidates", {}))
    candidates = sorted((Candidate(*row) for row in rows), key=lambda c: (c.tile, c.query.index))
    rejects = [r for r in reject_records(data) if r.stage != "labels"]
    return ShardResult(tiles=tile_records(data), candidates=candidates, rejects=rejects)


def exception_line(exc: BaseException) -> str:
    """An exception as one line: its type and the first line of its message."""
    return f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"


OUTCOME_MAX_BYTES = 16 << 20  # an encoded outcome is a few kB; anything near this is not one
TEXT_MAX = 2000  # characters of one warning, error or reject detail kept from a worker's outcome
_SHA256 = re.compile(r"[0-9a-f]{64}")


def run_shard_encoded(wf_data: dict[str, Any], plan: ShardPlan, folder: str, until: str = "labels",
                      storage_options: dict[str, Any] | None = None) -> bytes:
    """`run_shard` on a Dask worker: the outcome as JSON bytes (`outcome_from_bytes` decodes it). An exception is
    a crashed outcome with its first line, so nothing pickled (an outcome object, an exception) travels back."""
    try:
        out = run_shard(wf_data, plan, folder, until, storage_options)
        return _encode(out)
    except Exception as exc:  # noqa: BLE001 - a crashed shard is reported, as plain data
        return _encode(ShardOutcome(plan.shard_id, plan.spec.source.name if plan.spec else plan.shard_id,
                                    action=plan.action, error=exception_line(exc)[:TEXT_MAX], crashed=True))


def _encode(out: ShardOutcome) -> bytes:
    # not dataclasses.asdict: it rebuilds a Counter from (key, value) pairs, counting the pairs
    return json.dumps({f.name: getattr(out, f.name) for f in dataclasses.fields(out)}).encode()


def _check(ok: bool, what: str) -> None:
    if not ok:
        raise ValueError(what)


def _text(v: object, what: str) -> str:
    _check(isinstance(v, str), f"{what}: not a string")
    return v[:TEXT_MAX]  # type: ignore[index]


def _count(v: object, what: str) -> int:
    _check(type(v) is int and v >= 0, f"{what}: not a count")  # type: ignore[operator]
    return v  # type: ignore[return-value]


def _mapping(v: object, what: str, value) -> dict:
    _check(isinstance(v, dict) and len(v) <= 10_000, f"{what}: not a mapping")
    return {_text(k, f"{what} key"): value(x, f"{what}[{k!r}]") for k, x in v.items()}  # type: ignore[union-attr]


def _seconds(v: object, what: str) -> float:
    _check(type(v) in (int, float) and 0 <= v < 1e12, f"{what}: not a duration")  # type: ignore[operator]
    return float(v)  # type: ignore[arg-type]


def outcome_from_bytes(data: object, plan: ShardPlan) -> ShardOutcome:
    """The ShardOutcome a worker encoded for `plan` (`run_shard_encoded`), every field checked against its type and
    the plan (its shard id, the file it was told to write, the stage keys); ValueError naming what is wrong.
    JSON only: a cluster that is not ours can make this fail, never run code in the driver."""
    _check(isinstance(data, bytes) and len(data) <= OUTCOME_MAX_BYTES, f"not an encoded outcome ({type(data).__name__})")
    try:
        d = json.loads(data)  # type: ignore[arg-type]
    except ValueError as exc:
        raise ValueError(f"not JSON ({exc})") from None
    names = {f.name for f in dataclasses.fields(ShardOutcome)}
    _check(isinstance(d, dict) and set(d) == names, "not the fields of a shard outcome")
    _check(d["shard_id"] == plan.shard_id, f"shard_id {str(d['shard_id'])[:80]!r} is not {plan.shard_id!r}")
    _check(d["path"] is None or d["path"] == plan.dest, f"path {str(d['path'])[:80]!r} is not the planned {plan.dest!r}")
    _check(d["error"] is None or isinstance(d["error"], str), "error: not a string")
    _check(type(d["crashed"]) is bool, "crashed: not a boolean")
    _check(isinstance(d["sha256"], str) and (d["path"] is None or _SHA256.fullmatch(d["sha256"]) is not None),
           "sha256: not a SHA-256")
    _check(isinstance(d["warnings"], list) and len(d["warnings"]) <= 1000, "warnings: not a list")
    _check(isinstance(d["tiles"], list) and len(d["tiles"]) <= 100_000, "tiles: not a list")
    keys = _mapping(d["keys"], "keys", _text)
    _check(d["path"] is None or keys == plan.keys, "keys: not the planned stage keys")
    _check(d["action"] == plan.action, f"action {str(d['action'])[:80]!r} is not the planned {plan.action!r}")
    info = d["source_info"]
    _check(info is None or (isinstance(info, dict) and set(info) == {"observed_model", "warnings"}
                            and isinstance(info["warnings"], list) and len(info["warnings"]) <= 1000),
           "source_info: not a source description")
    if info is not None:
        info = {"observed_model": _text(info["observed_model"], "source_info.observed_model"),
                "warnings": [_text(w, "source_info.warnings") for w in info["warnings"]]}
    return ShardOutcome(
        shard_id=plan.shard_id, source=_text(d["source"], "source"), action=plan.action, source_info=info,
        warnings=[_text(w, "warnings") for w in d["warnings"]],
        error=None if d["error"] is None else d["error"][:TEXT_MAX], crashed=d["crashed"],
        n_samples=_count(d["n_samples"], "n_samples"),
        rejects=Counter(_mapping(d["rejects"], "rejects", _count)),
        reject_examples=_mapping(d["reject_examples"], "reject_examples", _text),
        seconds=_mapping(d["seconds"], "seconds", _seconds),
        entered=_mapping(d["entered"], "entered", _count),
        environments=Counter(_mapping(d["environments"], "environments", _count)),
        path=d["path"], sha256=d["sha256"], n_rejects=_count(d["n_rejects"], "n_rejects"),
        bytes=_count(d["bytes"], "bytes"), keys=keys, tiles=[_text(t, "tiles") for t in d["tiles"]])


def run_shard(wf_data: dict[str, Any], plan: ShardPlan, folder: str, until: str = "labels",
              storage_options: dict[str, Any] | None = None) -> ShardOutcome:
    """Compute one shard and write it atomically to `plan.dest` (nothing written before `until` == labels).
    `folder` may be a bucket prefix (s3://...): the shard is written to a local temporary folder of this worker,
    uploaded to `plan.dest`, read back and checked; a stored shard it starts from is fetched and checked first."""
    if is_url(folder):
        with tempfile.TemporaryDirectory(prefix="allocgen-shard-") as tmp:
            local = Path(tmp)
            (local / "shards").mkdir()
            if plan.action in ("relabel", "rewrite") and plan.old_path:
                try:
                    fetched = fetch_listed_shard(folder, plan.old_path, plan.old_sha256, storage_options)
                except ObjectStoreError as exc:  # this shard's stored data cannot be used: it fails, the others go on
                    return ShardOutcome(plan.shard_id, plan.spec.source.name, action=plan.action, error=str(exc))
                shard_path(local, plan.old_path).parent.mkdir(parents=True, exist_ok=True)
                try:
                    os.link(fetched, shard_path(local, plan.old_path))
                except OSError:  # the cache on another file system
                    shutil.copyfile(fetched, shard_path(local, plan.old_path))
            out = run_shard(wf_data, plan, str(local), until, storage_options)
            if out.path is not None:
                ObjectStore(folder, storage_options).upload_verified(out.path, shard_path(local, out.path), out.sha256)
            return out
    wf = workflow_from_dict(wf_data)
    spec = plan.spec
    out = ShardOutcome(plan.shard_id, spec.source.name, action=plan.action)
    try:
        if plan.action == "rewrite":  # storage settings only: the stored shard in the new layout, nothing recomputed
            info, data = rewrite_shard(shard_path(Path(folder), plan.old_path), shard_path(Path(folder), plan.dest),
                                       plan.keys, compression=wf.shards.compression)
            _, tiles, samples, rejects = arrays_to_records(data)
            res = ShardResult(tiles=tiles, samples=samples, rejects=rejects)
        elif plan.action == "relabel":
            watch = progress_watcher(wf.queries.per_tile, until)
            res = label_candidates(wf, stored_candidates(shard_path(Path(folder), plan.old_path)), watch=watch)
            res.rejects.sort(key=reject_order)
        else:
            cloud = None
            if spec.source.kind != "random":
                from allocgen.pipeline.tiles import (
                    map_tile_warnings,  # a stage module: loaded on the worker only (see top)
                )

                source = spec.source
                if isinstance(source.path, str) and is_url(source.path):  # from the bucket into this worker's cache, once
                    try:
                        local_map = local_source(source.path, source.kind, expect_key=plan.source_hash,
                                                 storage_options=storage_options)
                    except (ObjectStoreError, FileNotFoundError) as exc:
                        raise SourceError(f"{source.path}: cannot read source {source.name!r}: {exc}") from None
                    source = dataclasses.replace(source, path=local_map)
                # unreadable at plan time: raises SourceError here
                cloud = _cloud(source, wf.base_dir, plan.source_hash, (wf.tile.size[0], wf.tile.size[1]))
                out.warnings = list(cloud.warnings) + map_tile_warnings(cloud, wf.tile)
                out.source_info = {"observed_model": cloud.observed_model, "warnings": out.warnings[:20]}
                if cloud.scanned and cloud.sensor_positions is not None and len(cloud.sensor_positions):
                    attach_observation(cloud, wf, spec.source, plan.source_hash, cache_root())
            res = compute_shard(wf, spec, cloud, until=until, watch=progress_watcher(wf.queries.per_tile, until))
    except (SourceError, SourceLoadError) as exc:
        out.error = str(exc)
        return out
    out.rejects = Counter(f"{r.stage}:{r.reason.split(':', 1)[0]}" for r in res.rejects)  # by code; details stay in the shard
    out.reject_examples = {f"{r.stage}:{r.reason.split(':', 1)[0]}": r.reason.split(":", 1)[1].strip()
                           for r in res.rejects if ":" in r.reason}
    out.seconds = res.seconds
    out.entered = dict(res.entered)
    out.n_samples = len(res.samples)
    out.environments = Counter(t.environment for t in res.tiles)
    if until != "labels":
        return out
    labelled = {(s.tile, s.query.index) for s in res.samples}
    unlabelled = [c for c in res.candidates if (c.tile, c.query.index) not in labelled]
    if plan.action != "rewrite":
        info = write_shard(shard_path(Path(folder), plan.dest), shard_meta(wf, plan), res.tiles,
                           res.samples, res.rejects, compression=wf.shards.compression, candidates=unlabelled)
    out.path, out.sha256, out.n_rejects, out.bytes = plan.dest, info.sha256, info.n_rejects, info.bytes
    out.keys, out.tiles = plan.keys, [t.tile_id for t in res.tiles]
    return out
