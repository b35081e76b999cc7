"""The work of one shard without a cluster or a file: stage order, query budgets, rejects."""

from __future__ import annotations

from collections import Counter

from allocgen.pipeline.shardwork import compute_shard, plan_shards
from allocgen.pipeline.workflow import workflow_from_dict


def workflow(**queries):
    # max_segments 2 makes the corridor stage reject many queries, so a budget has something to top up
    return workflow_from_dict({"name": "w", "seed": 4, "sources": [{"kind": "random", "name": "sim", "n_tiles": 1}],
                               "queries": {"per_tile": 4, **queries}, "corridor": {"max_segments": 2}})


def outcome(res):
    return ([(s.tile, s.query.index) for s in res.samples],
            [(r.tile, r.query, r.stage, r.reason) for r in res.rejects])


def test_every_query_is_a_sample_or_a_counted_reject():
    wf = workflow()
    res = compute_shard(wf, plan_shards(wf)[0], None)
    samples, rejects = outcome(res)
    assert rejects  # max_segments 2 rejects some: the check below is not only about samples
    assert sorted([q for _, q in samples] + [q for _, q, _, _ in rejects]) == list(range(4))


def test_a_budget_tops_up_to_per_tile_corridors_and_is_a_prefix_of_a_plain_run():
    wf = workflow(max_per_tile=40)
    res = compute_shard(wf, plan_shards(wf)[0], None)
    assert len(res.candidates) == 4  # topped up: 4 corridors however many queries that took
    processed = res.entered["queries"]
    assert 4 < processed <= 40 and len(res.samples) + len(res.rejects) == processed
    assert Counter(r.stage for r in res.rejects)["corridors"] > 0
    # the same queries, drawn without a budget, give exactly the same samples and rejects
    plain = workflow(per_tile=processed)
    assert outcome(compute_shard(plain, plan_shards(plain)[0], None)) == outcome(res)
