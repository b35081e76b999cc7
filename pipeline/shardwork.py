"""The work of one shard, as pure functions of (workflow, shard spec, inputs): tiles -> ... -> labels.

The stages and their functions are the rows of `pipeline.stages.STAGE_TABLE`; this module is the loop that
feeds each stage's output to the next (tiles per shard, queries per tile, the rest per query).

Every random draw comes from `pipeline.rng.stream(seed, tile id, query, stage)`, so a shard's result
does not depend on which worker computes it or on what else that worker did before.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from allocgen.pipeline.config import SourceConfig, Workflow
from allocgen.pipeline.records import Corridor, Query, Reject, Sample, Tile
from allocgen.pipeline.rng import stream
from allocgen.pipeline.stages import ERROR_PREFIX, STAGE, STAGES, stages_through

log = logging.getLogger("allocgen.shardwork")


@dataclass(frozen=True)
class ShardSpec:
    """One unit of work: consecutive tiles of one source."""

    shard_id: str
    source: SourceConfig
    tile_indices: tuple[int, ...]


@dataclass
class Candidate:
    """A query that has a path and an accepted corridor: the input of the labels stage."""

    tile: int
    query: Query
    path: np.ndarray
    corridor: Corridor


@dataclass
class ShardResult:
    """What a shard's stages produced, with the time spent and the items that entered each stage."""

    tiles: list[Tile] = field(default_factory=list)
    candidates: list[Candidate] = field(default_factory=list)
    samples: list[Sample] = field(default_factory=list)
    rejects: list[Reject] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=lambda: {s: 0.0 for s in STAGES})
    entered: Counter = field(default_factory=Counter)  # queries (tiles, for "tiles") that entered each stage


# Called after every query (and every label) with the shard's result so far: the driver's live progress.
# Observes only; what a shard computes never depends on it.
Watcher = Callable[[ShardResult], None] | None


def plan_shards(wf: Workflow) -> list[ShardSpec]:
    """Split every source's tiles into shards of `shards.tiles_per_shard`; shards never mix sources."""
    per = wf.shards.tiles_per_shard
    specs = []
    for source in wf.sources:
        for k, first in enumerate(range(0, source.n_tiles, per)):
            indices = tuple(range(first, min(first + per, source.n_tiles)))
            specs.append(ShardSpec(f"{source.name}-{k:04d}", source, indices))
    return specs


def reject_order(r: Reject) -> tuple[int, int, int]:
    """The stored order of rejects (tile row, query, stage), the same however the shard was computed."""
    return (r.tile, r.query, STAGES.index(r.stage))


def resize_state(state: np.ndarray, kappa: int) -> np.ndarray:
    """A (3, k) boundary state as (3, kappa): higher derivatives dropped or zero-filled."""
    out = np.zeros((3, kappa))
    k = min(kappa, state.shape[1])
    out[:, :k] = state[:, :k]
    return out


def guarded(stage_call, *args):
    """A per-query stage call whose unexpected exception becomes a reject reason (ERROR_PREFIX + its type), so
    one pathological query costs one counted reject, never its shard's other queries."""
    try:
        return stage_call(*args)
    except Exception as exc:  # noqa: BLE001 - recorded as a reject with the exception's type
        log.warning("%s raised %s: %s", getattr(stage_call, "__name__", "stage"), type(exc).__name__, exc)
        return f"{ERROR_PREFIX}{type(exc).__name__}"


def corridor_candidates(wf: Workflow, spec: ShardSpec, cloud, until: str = "corridors", watch: Watcher = None) -> ShardResult:
    """Stages tiles .. corridors (or fewer, with `until`) for one shard."""
    # the stage modules load on first use (pipeline.stages), these two with them
    from allocgen.pipeline.corridors import ObstacleSet
    from allocgen.pipeline.tiles import tile_collision_model

    make_tiles, sample_queries, plan_path, cover_path = (STAGE[s].load() for s in ("tiles", "queries", "paths", "corridors"))
    runs = stages_through(until)
    res = ShardResult()
    size = np.asarray(wf.tile.size, dtype=float)
    label = wf.label

    t0 = time.perf_counter()
    res.entered["tiles"] += len(spec.tile_indices)
    for index in spec.tile_indices:
        tiles, rejects = make_tiles(wf.tile, spec.source, cloud, wf.seed, index, 1)
        res.tiles.extend(tiles)
        res.rejects.extend(rejects)
    res.seconds["tiles"] += time.perf_counter() - t0
    if "queries" not in runs:
        return res

    for row, tile in enumerate(res.tiles):
        t0 = time.perf_counter()
        model = tile.model if tile.model is not None else tile_collision_model(tile.points, wf.tile)
        rng = stream(wf.seed, tile.tile_id, "queries")
        wanted, budget = wf.queries.per_tile, wf.queries.max_per_tile or wf.queries.per_tile
        # Draws are prefix-stable, so the first per_tile queries are the same with or without a budget.
        queries, rejects = sample_queries(replace(wf.queries, per_tile=budget), model, label.kappa, label.v_max,
                                          label.a_max, rng, row)
        res.seconds["queries"] += time.perf_counter() - t0
        # Process query indices in order; with a budget, stop once `wanted` passed the last stage run, so the
        # result never depends on anything but the workflow.
        by_index = {q.index: q for q in queries} | {r.query: r for r in rejects}
        obstacles = None
        passed = 0
        for index in range(budget):
            if passed >= wanted:
                break
            if watch is not None:
                watch(res)
            res.entered["queries"] += 1
            item = by_index[index]
            if isinstance(item, Reject):
                res.rejects.append(item)
                continue
            if "paths" not in runs:
                passed += 1
                continue
            query = item
            t0 = time.perf_counter()
            res.entered["paths"] += 1
            path = guarded(plan_path, wf.path, model, query, stream(wf.seed, tile.tile_id, query.index, "paths"))
            res.seconds["paths"] += time.perf_counter() - t0
            if isinstance(path, str):
                res.rejects.append(Reject(row, query.index, "paths", path))
                continue
            if "corridors" not in runs:
                passed += 1
                continue
            t0 = time.perf_counter()
            res.entered["corridors"] += 1
            if obstacles is None:  # once per tile, on its first path
                obstacles = ObstacleSet.of(model.obstacles)
            corridor = guarded(cover_path, wf.corridor, obstacles, size, wf.tile.safety_radius, path)
            res.seconds["corridors"] += time.perf_counter() - t0
            if isinstance(corridor, str):
                res.rejects.append(Reject(row, query.index, "corridors", corridor))
                continue
            res.candidates.append(Candidate(row, query, path, corridor))
            passed += 1
    return res


def as_stored(a: np.ndarray) -> np.ndarray:
    """The float64 value of what a shard stores (float32): labels are computed on it, so a relabel from
    stored corridors gives exactly the label of a fresh build."""
    return np.asarray(a, np.float32).astype(np.float64)


def label_candidates(wf: Workflow, res: ShardResult, watch: Watcher = None) -> ShardResult:
    """The labels stage over a shard's candidates; fills `res.samples` and label rejects in place."""
    label_corridor = STAGE["labels"].load()
    kappa = wf.label.kappa
    for cand in res.candidates:
        if watch is not None:
            watch(res)
        t0 = time.perf_counter()
        res.entered["labels"] += 1
        query = Query(cand.query.index, as_stored(resize_state(cand.query.start, kappa)), as_stored(resize_state(cand.query.goal, kappa)))
        corridor = Corridor([as_stored(h) for h in cand.corridor.hpolys])
        cand.query, cand.corridor = query, corridor  # stored as labelled (a label.order change resizes the states)
        label = guarded(label_corridor, wf.label, corridor.hpolys, query.start, query.goal)
        res.seconds["labels"] += time.perf_counter() - t0
        if isinstance(label, str):
            res.rejects.append(Reject(cand.tile, query.index, "labels", label))
            continue
        res.samples.append(Sample(cand.tile, query, cand.path, corridor, label))
    return res


def compute_shard(wf: Workflow, spec: ShardSpec, cloud, until: str = "labels", watch: Watcher = None) -> ShardResult:
    """All stages of one shard up to `until`."""
    res = corridor_candidates(wf, spec, cloud, until=min(until, "corridors", key=STAGES.index), watch=watch)
    if until == "labels":
        label_candidates(wf, res, watch=watch)
    res.rejects.sort(key=reject_order)
    return res
