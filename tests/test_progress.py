"""Progress inside shards: a running shard reports how many of its queries left the pipeline, the driver's
line adds the running shards' reports to the finished ones, and the reports travel as Dask events."""

from __future__ import annotations

import io
import time
from pathlib import Path

import pytest

from allocgen.pipeline.planning import plan_build
from allocgen.pipeline.progress import Progress
from allocgen.pipeline.shardwork import compute_shard, plan_shards
from allocgen.pipeline.worker import PROGRESS_TOPIC, ShardOutcome, shard_progress
from allocgen.pipeline.workflow import workflow_from_dict

PER_TILE = 6


def workflow(n_tiles: int = 2):
    # max_segments 2: the corridor stage rejects some queries, so rejects and samples both move
    return workflow_from_dict({"name": "w", "seed": 4, "sources": [{"kind": "random", "name": "sim", "n_tiles": n_tiles}],
                               "queries": {"per_tile": PER_TILE}, "corridor": {"max_segments": 2},
                               "shards": {"tiles_per_shard": n_tiles}})


@pytest.mark.parametrize("until", ["paths", "corridors", "labels"])
def test_a_running_shard_reports_queries_that_left_the_pipeline(until: str) -> None:
    """Reported after every query and label: never decreasing, never the whole shard before it is done, and
    the whole shard (tiles x per_tile) once it is; samples and rejects are those computed so far."""
    wf = workflow()
    seen = []
    res = compute_shard(wf, plan_shards(wf)[0], None, until=until,
                        watch=lambda r: seen.append(shard_progress("t", r, PER_TILE, until)))
    total = 2 * PER_TILE
    done = [p.queries for p in seen]
    assert len(seen) >= total - 1 and done == sorted(done) and done[-1] < total, done
    final = shard_progress("t", res, PER_TILE, until)
    assert final.queries == total and final.samples == len(res.samples)
    assert sum(final.rejects.values()) == len(res.rejects)
    if until == "labels":
        samples = [p.samples for p in seen]  # the last report comes before the last label
        assert samples == sorted(samples) and samples[-1] >= len(res.samples) - 1 and res.samples


def test_the_line_adds_running_shards_and_ignores_other_builds_events() -> None:
    wf = workflow()
    plans = plan_build(wf, Path("/nonexistent-folder"))
    out = io.StringIO()
    progress = Progress({"task-a": plans[0]}, PER_TILE, "labels", stream=out)
    progress.last = -1e9  # draw at once
    progress.on_event((time.time(), {"task": "task-a", "queries": 5, "samples": 3, "rejects": {"corridors": 2},
                                     "worker": "tls://127.0.0.1:1"}))
    assert "queries 5/12  samples 3" in out.getvalue() and "corridors=2" in out.getvalue()
    before = out.getvalue()
    progress.last = -1e9
    progress.on_event((time.time(), {"task": "another-build", "queries": 9, "samples": 9, "rejects": {}}))
    progress.on_event((time.time(), {"task": "task-a"}))  # malformed: ignored, never raised on Dask's thread
    progress.on_event("garbage")
    assert out.getvalue() == before
    progress.update(ShardOutcome("sim-0000", "sim", n_samples=7), "task-a")
    assert out.getvalue().splitlines()[-1].startswith("shards 1/1  queries 12/12  samples 7")
    progress.on_event((time.time(), {"task": "task-a", "queries": 11, "samples": 6, "rejects": {}}))  # late
    assert progress.running == {}, "a finished shard's late event counted it twice"


@pytest.mark.e2e
def test_progress_events_reach_the_driver_from_a_dask_worker() -> None:
    """The events of a running shard arrive at the client before the shard's result, keyed by its task."""
    from allocgen.pipeline.driver import ClusterOptions, dask_client
    from allocgen.pipeline.worker import outcome_from_bytes, run_shard_encoded
    from allocgen.pipeline.workflow import workflow_to_dict

    wf = workflow(n_tiles=3)
    plan = plan_build(wf, Path("/nonexistent-folder"))[0]
    client, cluster = dask_client(ClusterOptions(workers=1))
    events = []
    try:
        client.subscribe_topic(PROGRESS_TOPIC, events.append)
        fut = client.submit(run_shard_encoded, workflow_to_dict(wf), plan, "/nonexistent-folder", "corridors",
                            key="shard-progress-test")
        outcome = outcome_from_bytes(fut.result(timeout=300), plan)
        deadline = time.monotonic() + 10
        while not events and time.monotonic() < deadline:
            time.sleep(0.1)
    finally:
        client.close(timeout=30)
        cluster.close(timeout=30)
    assert outcome.error is None
    msgs = [m for _, m in events]
    assert msgs and all(m["task"] == "shard-progress-test" for m in msgs)
    assert all(m["queries"] < 3 * PER_TILE for m in msgs)


def test_the_line_never_passes_a_shards_share_nor_takes_events_of_the_wrong_shape() -> None:
    """With a query budget a shard tries more than tiles x per_tile: the line reached the total with 'ETA 0s' and
    then went back. Events whose fields have the wrong types were stored and raised in every later redraw."""
    wf = workflow_from_dict({"name": "w", "seed": 4, "sources": [{"kind": "random", "name": "sim", "n_tiles": 2}],
                             "queries": {"per_tile": 2, "max_per_tile": 30}, "corridor": {"max_segments": 2},
                             "shards": {"tiles_per_shard": 1}})
    plans = plan_build(wf, Path("/nonexistent-folder"))
    out = io.StringIO()
    progress = Progress({"a": plans[0], "b": plans[1]}, 2, "labels", stream=out)
    for bad in ({"task": ["a"], "queries": 1, "samples": 0, "rejects": {}},
                {"task": "a", "queries": 1, "samples": 0, "rejects": None},
                {"task": "a", "queries": "1", "samples": 0, "rejects": {}},
                {"task": "a", "queries": 1, "samples": 0, "rejects": {"paths": "2"}}):
        progress.on_event((0.0, bad))
    assert progress.running == {}
    progress.last = -1e9
    progress.on_event((0.0, {"task": "a", "queries": 19, "samples": 1, "rejects": {"corridors": 18}}))
    assert "queries 2/4" in out.getvalue(), out.getvalue()
    progress.last = -1e9
    progress.update(ShardOutcome("sim-0000", "sim", n_samples=2), "a")
    assert out.getvalue().splitlines()[-1].startswith("shards 1/2  queries 2/4")


def test_the_eta_is_withheld_until_enough_work_is_done_to_estimate_it() -> None:
    """The ETA read 5066 s in a 47 s build's first seconds: elapsed time (cluster start-up included) over the
    first query. Now it is '?' until 5 % of the queries and 5 s of work are done since the first report, then
    extrapolates the rate measured since that report."""
    wf = workflow(n_tiles=2)  # a shard of 2 tiles x 6 queries, as 10 tasks: 120 queries
    plans = plan_build(wf, Path("/nonexistent-folder"))
    tasks = {f"t{i}": plans[0] for i in range(10)}
    now = [0.0]
    out = io.StringIO()
    progress = Progress(tasks, PER_TILE, "labels", stream=out, clock=lambda: now[0])

    def event(t: float, task: str, queries: int) -> str:
        now[0], progress.last = t, -1e9
        progress.on_event((t, {"task": task, "queries": queries, "samples": queries, "rejects": {}}))
        return out.getvalue().splitlines()[-1]

    assert "ETA ?" in event(6.0, "t0", 1)  # after 6 s of cluster start: elapsed/queries would say 714 s
    assert "ETA ?" in event(8.0, "t0", 3)  # 2 queries since the first: under 5 % of 120
    assert "ETA ?" in event(10.0, "t0", 8)  # 5 % done, but only 4 s since the first report
    line = event(12.0, "t0", 12)  # 11 queries in 6 s since the first report, 108 left
    assert f"ETA {6.0 / 11 * 108:.0f}s" in line, line
    now[0] = 13.0
    for i in range(10):
        progress.update(ShardOutcome("sim-0000", "sim", n_samples=12), f"t{i}")
    assert out.getvalue().splitlines()[-1].startswith("shards 10/10  queries 120/120") and "ETA 0s" in out.getvalue()
