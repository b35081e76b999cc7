"""The shard worker: computes one shard (or relabels a stored one) on a Dask worker and writes its file.

`run_shard` returns a `ShardOutcome`; only the driver touches the manifest (`pipeline.landing`).
The driver imports this module too (for `run_shard`, which Dask pickles by reference, and the outcome
records), so it imports no stage module at the top: the stages (numba, scipy) load on a worker's first
shard (`pipeline.stages`), never in the driver (tests/test_cli.py checks it).
"""

from __future__ import annotations

import dataclasses
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.config import SourceConfig, Workflow
from pipeline.planning import ShardPlan
from pipeline.shardwork import (
    Candidate,
    ShardResult,
    Watcher,
    compute_shard,
    label_candidates,
    reject_order,
)
from pipeline.sources import MapCloud, SourceError, load_source
from pipeline.workflow import workflow_from_dict
from storage.paths import shard_path
from storage.shard import (
    ShardMeta,
    arrays_to_records,
    corridor_records,
    read_shard,
    reject_records,
    rewrite_shard,
    tile_records,
    write_shard,
)


@dataclass
class ShardOutcome:
    """What one shard's run produced: counts for the summary, and (when written) its manifest fields."""

    shard_id: str
    source: str
    warnings: list[str] = field(default_factory=list)
    error: str | None = None  # the source could not be read, or (crashed) the task raised
    crashed: bool = False  # the task raised (a bug): stops the build unless --keep-going
    n_samples: int = 0
    rejects: Counter = field(default_factory=Counter)  # "stage:code" -> count
    reject_examples: dict[str, str] = field(default_factory=dict)  # "stage:code" -> one detail
    seconds: dict[str, float] = field(default_factory=dict)
    entered: dict[str, int] = field(default_factory=dict)
    environments: Counter = field(default_factory=Counter)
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


_CLOUDS: dict[tuple[str, str, str], Any] = {}


class SourceLoadError(Exception):
    """Reading one source failed (whatever the reader raised): only that source's shards fail."""


def _cloud(source: SourceConfig, base_dir: str, content_hash: str) -> MapCloud:
    """A loaded map, kept per worker process (the latest one) so a source's shards load it once; a source
    that failed to load is remembered too, so its other shards fail at once instead of re-reading it."""
    key = (source.name, content_hash, repr(sorted(source.options.items())))
    if key not in _CLOUDS:
        _CLOUDS.clear()  # maps can be GBs: keep one
        try:
            _CLOUDS[key] = load_source(source, base_dir)
        except SourceError as exc:
            _CLOUDS[key] = SourceLoadError(str(exc))
        except Exception as exc:  # noqa: BLE001 - any reader failure (ValueError, MemoryError, ...) is this source's
            first = str(exc).splitlines()[0][:300] if str(exc) else ""
            _CLOUDS[key] = SourceLoadError(f"{source.path or source.name}: cannot read source {source.name!r}: "
                                           f"{type(exc).__name__}: {first}".rstrip(": "))
    if isinstance(_CLOUDS[key], SourceLoadError):
        raise _CLOUDS[key]
    return _CLOUDS[key]


def _shard_meta(wf: Workflow, shard_id: str, keys: dict[str, str]) -> ShardMeta:
    from pipeline.corridors import guaranteed_clearance  # a stage module: loaded on the worker only (see top)

    lab = wf.label
    # every label setting is a root attribute of its own name (ShardMeta has a field for each)
    settings = {f.name: getattr(lab, f.name) for f in dataclasses.fields(lab)}
    return ShardMeta(shard_id=shard_id, M_max=wf.corridor.max_segments, F_max=wf.corridor.max_faces, kappa=lab.kappa,
                     tile_size=tuple(wf.tile.size), keys=keys, **settings,
                     min_clearance=guaranteed_clearance(wf.corridor, wf.tile.safety_radius))


def stored_candidates(path: Path) -> ShardResult:
    """A stored shard's tiles, label-stage inputs (samples and /candidates) and earlier-stage rejects."""
    data = read_shard(path)
    rows = corridor_records(data["samples"]) + corridor_records(data.get("candidates", {}))
    candidates = sorted((Candidate(*row) for row in rows), key=lambda c: (c.tile, c.query.index))
    rejects = [r for r in reject_records(data) if r.stage != "labels"]
    return ShardResult(tiles=tile_records(data), candidates=candidates, rejects=rejects)


def run_shard(wf_data: dict[str, Any], plan: ShardPlan, folder: str, until: str = "labels") -> ShardOutcome:
    """Compute one shard and write it atomically to `plan.dest` (nothing written before `until` == labels)."""
    wf = workflow_from_dict(wf_data)
    spec = plan.spec
    out = ShardOutcome(plan.shard_id, spec.source.name)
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
                from pipeline.tiles import map_tile_warnings  # a stage module: loaded on the worker only (see top)

                cloud = _cloud(spec.source, wf.base_dir, plan.source_hash)  # unreadable at plan time: raises SourceError here
                out.warnings = list(cloud.warnings) + map_tile_warnings(cloud, wf.tile)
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
        info = write_shard(shard_path(Path(folder), plan.dest), _shard_meta(wf, plan.shard_id, plan.keys), res.tiles,
                           res.samples, res.rejects, compression=wf.shards.compression, candidates=unlabelled)
    out.path, out.sha256, out.n_rejects, out.bytes = plan.dest, info.sha256, info.n_rejects, info.bytes
    out.keys, out.tiles = plan.keys, [t.tile_id for t in res.tiles]
    return out
