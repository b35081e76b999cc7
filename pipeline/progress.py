"""What a build tells its user: the live progress line while shards finish, and the summary at the end."""

from __future__ import annotations

import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

from allocgen.pipeline.planning import ShardPlan
from allocgen.pipeline.stages import STAGES
from allocgen.pipeline.worker import ShardOutcome, ShardProgress


@dataclass
class SourceTally:
    """One source's share of a build: its samples, rejects by code, and one example detail per code."""

    samples: int = 0
    rejects: Counter = field(default_factory=Counter)
    examples: dict[str, str] = field(default_factory=dict)
    example_shard: dict[str, str] = field(default_factory=dict)  # code -> the shard its example is from (the first by id)

    def add_examples(self, shard_id: str, examples: dict[str, str]) -> None:
        """Keep, per code, the example of the first shard by id: the same whatever order shards finish in."""
        for key, detail in examples.items():
            if key not in self.examples or shard_id < self.example_shard[key]:
                self.examples[key], self.example_shard[key] = detail, shard_id


@dataclass
class BuildSummary:
    """Totals over the shards a build ran (finished and failed)."""

    samples: int = 0
    rejects: Counter = field(default_factory=Counter)  # "stage:code" -> count
    seconds: Counter = field(default_factory=Counter)  # stage -> seconds
    entered: Counter = field(default_factory=Counter)  # stage -> items that entered it
    environments: Counter = field(default_factory=Counter)  # environment -> tiles
    failed: list[ShardOutcome] = field(default_factory=list)
    warnings: dict[str, dict[str, None]] = field(default_factory=dict)  # source -> warnings, once each, in order
    by_source: dict[str, SourceTally] = field(default_factory=dict)
    examples: SourceTally = field(default_factory=SourceTally)  # one example per code over all sources

    def add(self, outcome: ShardOutcome) -> bool:
        """Count one shard's outcome; True if it is the first failure of its source with this error."""
        for w in outcome.warnings:
            self.warnings.setdefault(outcome.source, {}).setdefault(w, None)
        per = self.by_source.setdefault(outcome.source, SourceTally())
        if outcome.error is not None:
            first = not any(f.source == outcome.source and f.error == outcome.error for f in self.failed)
            self.failed.append(outcome)
            return first
        self.samples += outcome.n_samples
        self.rejects.update(outcome.rejects)
        self.seconds.update(outcome.seconds)
        self.entered.update(outcome.entered)
        self.environments.update(outcome.environments)
        per.samples += outcome.n_samples
        per.rejects.update(outcome.rejects)
        per.add_examples(outcome.shard_id, outcome.reject_examples)
        self.examples.add_examples(outcome.shard_id, outcome.reject_examples)
        return False


def _progress_of(event: object) -> ShardProgress | None:
    """The ShardProgress in a Dask event `(time, msg)`, or None for anything malformed (Dask adds its own fields,
    such as the worker's address; anyone on a shared scheduler can log to the topic): never raised."""
    msg = event[1] if isinstance(event, tuple) and len(event) == 2 else None
    if not isinstance(msg, dict):
        return None
    task, queries, samples, rejects = (msg.get(k) for k in ("task", "queries", "samples", "rejects"))
    counts = isinstance(rejects, dict) and all(isinstance(k, str) and type(v) is int for k, v in rejects.items())
    if isinstance(task, str) and type(queries) is int and type(samples) is int and counts:
        return ShardProgress(task, queries, samples, dict(rejects))
    return None


class Progress:
    """A live line on a TTY (redrawn at most every 0.5 s), plain lines every 10 s otherwise: shards finished,
    queries through the pipeline (finished shards and the running shards' own progress events), samples,
    rate, ETA and rejects so far."""

    def __init__(self, tasks: dict[str, ShardPlan], per_tile: int, until: str, stream: TextIO | None = None,
                 quiet: bool = False, clock: Callable[[], float] = time.monotonic):
        self.stream = stream or sys.stderr  # looked up per build: a default bound at import outlives a replaced stderr
        self.quiet, self.until, self.tty = quiet, until, self.stream.isatty()
        # the Dask key of each shard's task -> the queries it will try
        self.queries_of = {key: len(p.spec.tile_indices) * per_tile if p.spec else 0 for key, p in tasks.items()}
        self.total, self.total_queries = len(tasks), sum(self.queries_of.values())
        self.done = self.samples = self.queries = 0
        self.rejects: Counter = Counter()
        self.running: dict[str, ShardProgress] = {}  # task key -> latest progress of a shard still running
        self.finished: set[str] = set()  # a shard's last event may arrive after its outcome: it is not running
        self.lock = threading.Lock()  # events arrive on the Dask client's thread, outcomes on the main thread
        self.clock = clock
        self.t0 = clock()
        self.last = 0.0
        self.first: tuple[float, int] | None = None  # (time, queries) of the first work reported: the ETA's origin

    def on_event(self, event: tuple[float, dict]) -> None:
        """A running shard's progress event (Dask `subscribe_topic` handler); other builds' shards are ignored."""
        update = _progress_of(event)
        if update is None or update.task not in self.queries_of:
            return
        # a shard with a query budget (queries.max_per_tile) tries more than its share: the line never passes it
        update.queries = min(update.queries, self.queries_of[update.task])
        with self.lock:
            if update.task not in self.finished:
                self.running[update.task] = update
                self._show(final=False)

    def update(self, outcome: ShardOutcome, task: str | None = None) -> None:
        with self.lock:
            self.running.pop(task, None)
            if task is not None:
                self.finished.add(task)
            self.done += 1
            self.samples += outcome.n_samples
            self.queries += self.queries_of.get(task, 0)
            for key, n in outcome.rejects.items():
                self.rejects[key.split(":")[0]] += n
            self._show(final=self.done == self.total)

    def _show(self, final: bool) -> None:
        now = self.clock()
        if self.quiet or not (final or now - self.last >= (0.5 if self.tty else 10.0)):
            return
        self.last = now
        queries = min(self.total_queries, self.queries + sum(p.queries for p in self.running.values()))
        samples = self.samples + sum(p.samples for p in self.running.values())
        rejects = self.rejects + Counter({s: n for p in self.running.values() for s, n in p.rejects.items()})
        elapsed = now - self.t0
        rate = (samples if self.until == "labels" else queries) / elapsed if elapsed > 0 else 0.0
        unit = "samples/s" if self.until == "labels" else "queries/s"
        if self.first is None and queries:
            self.first = (now, queries)
        eta = eta_seconds(now, queries, self.total_queries, self.first)
        rej = " ".join(f"{s}={rejects[s]}" for s in STAGES if rejects[s])
        line = (f"shards {self.done}/{self.total}  queries {queries}/{self.total_queries}  samples {samples}  "
                f"{rate:.1f} {unit}  ETA {'?' if eta is None else f'{eta:.0f}s'}  rejects: {rej or 'none'}")
        if self.tty:
            self.stream.write("\r" + line.ljust(110) + ("\n" if final else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()


ETA_MIN_FRACTION = 0.05  # of the queries done since the first report, before an ETA is shown
ETA_MIN_SECONDS = 5.0  # of work measured since the first report


def eta_seconds(now: float, queries: int, total: int, first: tuple[float, int] | None) -> float | None:
    """Seconds left at the rate measured since the first reported work (the cluster's start-up and the first
    query's compile/load are not work to extrapolate), or None until enough is done to estimate it."""
    if first is None or queries >= total:
        return 0.0 if queries >= total else None
    t1, q1 = first
    if now - t1 < ETA_MIN_SECONDS or queries - q1 < max(1, ETA_MIN_FRACTION * total):
        return None
    return (now - t1) / (queries - q1) * (total - queries)


def summary_lines(summary: BuildSummary, folder: Path, seconds: float, until: str) -> list[str]:
    """The end-of-build summary: samples, time per stage, rejects, environments, warnings, failures."""
    lines = [f"built {summary.samples} samples in {seconds:.1f}s"
             + (f" (stopped after {until}; nothing written)" if until != "labels" else f" into {folder}")]
    for stage in STAGES:
        n = summary.entered.get(stage, 0)
        if n:
            per = summary.seconds[stage] / n * 1000
            lines.append(f"  {stage:<10} {n:>7} in   {per:8.2f} ms each")
    if summary.rejects:
        lines.append("  rejects by stage and reason:")
        for key, n in sorted(summary.rejects.items()):
            example = summary.examples.examples.get(key)
            lines.append(f"    {key:<40} {n}" + (f"  (e.g. {example[:200]})" if example else ""))
    if summary.environments:
        lines.append("  tiles by environment: " + ", ".join(f"{k}={v}" for k, v in sorted(summary.environments.items())))
    for source, warnings in summary.warnings.items():
        for w in warnings:
            lines.append(f"  WARNING source {source}: {w}")
    groups: dict[tuple[str, str], list[str]] = {}
    for failure in summary.failed:  # one line per source and error, not one per shard
        groups.setdefault((failure.source, failure.error or ""), []).append(failure.shard_id)
    for (source, error), ids in groups.items():
        ids = sorted(ids)  # finish order is the scheduler's
        more = f" (and {len(ids) - 1} more shards of source {source})" if len(ids) > 1 else ""
        lines.append(f"  FAILED shard {ids[0]}: {error}{more}")
    return lines


def no_samples_lines(summary: BuildSummary) -> list[str]:
    """Why a build produced no sample, one line per source: its failure, or its rejects by code with an example."""
    lines = []
    failed = {f.source: f.error for f in summary.failed}
    for source in sorted(set(summary.by_source) | set(failed)):
        if source in failed:
            lines.append(f"  source {source}: unreadable: {failed[source]}")
            continue
        per = summary.by_source[source]
        if per.rejects:
            top = per.rejects.most_common(3)
            why = "; ".join(f"{n} x {key}" + (f" (e.g. {per.examples[key]})" if key in per.examples else "")
                            for key, n in top)
            lines.append(f"  source {source}: 0 samples: {why}")
        else:
            lines.append(f"  source {source}: 0 samples")
    return lines
