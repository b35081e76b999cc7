"""The stage table: every stage of a shard, in order, with what the rest of the project needs to know of it.

One row per stage: its name, the function the shard loop runs (`pipeline.shardwork`), the workflow section
holding its settings (hashed into its stage key, `pipeline.keys`), the files whose code the key hashes,
the reject reason codes it can record, and its colour in the report's figures. The order is the
pipeline's: a stage's key chains the key of the one before it, and `allocgen build --until` stops after
any of them.

Part of the neutral core (see `pipeline.records`): plain data, standard library only. Functions are named
("module:attribute") and imported on first use, so reading the table (the CLI's choices, storage's stage
names, the report's colours) never imports a stage's libraries.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

# A per-query stage call that raises is recorded as a reject with this code prefix and the exception's type
# ("error_ValueError"): one pathological query costs one counted reject, never its shard.
ERROR_PREFIX = "error_"


@dataclass(frozen=True)
class Stage:
    """One row of the stage table."""

    name: str
    function: str  # "module:attribute" of the function the shard loop calls
    section: str  # the pipeline.config.Workflow field that holds the stage's settings
    modules: tuple[str, ...]  # files under pipeline/ whose code is the stage's code version
    rejects: tuple[str, ...]  # reason codes (the part of /rejects/reason before ':') the stage can record
    color: str  # the stage's colour in the report's figures
    per_query: bool = True  # runs once per query (its exceptions become ERROR_PREFIX rejects), else per tile

    def load(self) -> Callable[..., Any]:
        """The stage function (its module is imported on the first call)."""
        module, attribute = self.function.split(":")
        return getattr(importlib.import_module(module), attribute)

    def settings(self, wf: Any) -> Any:
        """This stage's section of a workflow (a pipeline.config record)."""
        return getattr(wf, self.section)


STAGE_TABLE: tuple[Stage, ...] = (
    Stage("tiles", "allocgen.pipeline.tiles:make_tiles", "tile",
          ("tiles.py", "sources/__init__.py", "sources/random_maps.py", "sources/pointcloud.py", "sources/rosbag.py",
           "sources/mesh.py", "sources/las.py", "sources/m3ed.py", "sources/lzf.py", "sources/trajectory.py", "observed.py",
           "collision.py", "distance_field.py", "rng.py", "shardwork.py"),
          ("map_smaller_than_tile", "empty_map", "too_few_points", "too_little_free_space", "fragmented_free_space",
           "too_little_observed_space"),
          "#4c72b0", per_query=False),
    Stage("queries", "allocgen.pipeline.queries:sample_queries", "queries", ("queries.py", "collision.py", "distance_field.py"),
          ("no_free_pair",), "#dd8452", per_query=False),
    Stage("paths", "allocgen.pipeline.paths:plan_path", "path", ("paths.py",),
          ("start_in_collision", "goal_in_collision", "path_in_collision", "no_path"), "#55a868"),
    Stage("corridors", "allocgen.pipeline.corridors:cover_path", "corridor", ("corridors.py", "polytope.py"),
          ("bad_path", "path_outside_tile", "path_clearance", "seed_not_contained", "inflation_failed", "no_overlap",
           "too_many_segments", "too_many_faces", "start_not_contained", "goal_not_contained"), "#c44e52"),
    Stage("labels", "allocgen.pipeline.labels:label_corridor", "label", ("labels.py", "minco.py", "trajopt.py", "qp.py", "verify.py"),
          ("empty_corridor", "bad_state_shape", "bad_state", "bad_polytope", "start_outside_corridor",
           "goal_outside_corridor", "boundary_exceeds_limits", "corridor_no_overlap", "optimizer_nan",
           "optimizer_no_converge", "verify_shape", "verify_nan", "verify_times", "verify_boundary", "verify_continuity",
           "verify_corridor", "verify_velocity", "verify_acceleration", "verify_jerk"), "#8172b3"),
)

STAGES: tuple[str, ...] = tuple(s.name for s in STAGE_TABLE)
STAGE: dict[str, Stage] = {s.name: s for s in STAGE_TABLE}
STAGE_COLORS: dict[str, str] = {s.name: s.color for s in STAGE_TABLE}


def stages_through(until: str) -> tuple[str, ...]:
    """The stages a run stopping after `until` computes, in order (ValueError naming it if unknown)."""
    if until not in STAGE:
        raise ValueError(f"unknown stage {until!r} (one of {', '.join(STAGES)})")
    return STAGES[: STAGES.index(until) + 1]
