"""The stage table is true: its functions, sections, code modules and reject codes are those of the code, and
`until` runs exactly the stages the table puts before it."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest

from allocgen.pipeline.config import Workflow
from allocgen.pipeline.shardwork import compute_shard, plan_shards
from allocgen.pipeline.stages import ERROR_PREFIX, STAGE_TABLE, STAGES, stages_through
from allocgen.pipeline.workflow import workflow_from_dict

PIPELINE = Path(__file__).resolve().parent.parent / "pipeline"
# a reason code where the stage modules write one: returned, appended to the attempt reasons, or in a
# Reject(...) / the verifier's code tables; the code is the snake_case part before ':' (every code has a '_',
# which tells it from the other strings these modules return: environment names, source kinds)
REASON = re.compile(r"""(?:return\s*\(?\s*|reasons\.append\(|reason\s*=\s*|Reject\([^)]*?,\s*)f?"([a-z]+_[a-z0-9_]*)[":]"""
                    r"""|"(verify_[a-z_]+)\"""")


def test_each_function_lives_in_one_of_its_stage_modules():
    for stage in STAGE_TABLE:
        fn = stage.load()
        assert callable(fn), stage.name
        assert Path(fn.__code__.co_filename).resolve().relative_to(PIPELINE).as_posix() in stage.modules, stage.name


def test_each_section_is_a_workflow_field_holding_a_config_record():
    fields = {f.name: f for f in dataclasses.fields(Workflow)}
    for stage in STAGE_TABLE:
        assert stage.section in fields, stage.name
        assert dataclasses.is_dataclass(fields[stage.section].default), stage.name


def test_the_reason_codes_listed_for_a_stage_are_those_its_modules_write():
    """A new reject code must be added to the table (its documentation), and a code no longer written removed."""
    for stage in STAGE_TABLE:
        found = {m.group(1) or m.group(2) for name in stage.modules
                 for m in REASON.finditer((PIPELINE / name).read_text(encoding="utf-8"))}
        assert sorted(found) == sorted(stage.rejects), stage.name


def test_reason_codes_are_snake_case_and_not_error_codes():
    for stage in STAGE_TABLE:
        assert all(re.fullmatch(r"[a-z]+_[a-z0-9_]*", code) for code in stage.rejects), stage.name
        assert not any(code.startswith(ERROR_PREFIX) for code in stage.rejects), stage.name


def test_stages_through_is_the_table_order():
    assert stages_through("labels") == STAGES
    assert stages_through("tiles") == ("tiles",)
    with pytest.raises(ValueError, match="unknown stage 'corridor'"):
        stages_through("corridor")


@pytest.mark.parametrize("until", ["tiles", "queries", "paths", "corridors"])
def test_until_runs_exactly_the_stages_up_to_it(until):
    wf = workflow_from_dict({"name": "w", "seed": 4, "sources": [{"kind": "random", "name": "sim", "n_tiles": 1}],
                             "queries": {"per_tile": 2}})
    res = compute_shard(wf, plan_shards(wf)[0], None, until=until)
    ran = [s for s in STAGES if res.entered[s]]
    assert ran == list(stages_through(until))
    assert not res.samples
