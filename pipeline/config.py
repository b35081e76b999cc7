"""Stage configurations: one dataclass per workflow section, defaults are the paper's values.

The field names are the workflow YAML keys; `schemas/workflow.schema.json` mirrors them
and `pipeline.workflow` loads and validates the YAML into these records.

Part of the neutral core (see `pipeline.records`): frozen dataclasses only, importing nothing but the
standard library, so storage and every stage may import them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class SourceConfig:
    """One map source. `kind`: random | pcd | m3ed | rosbag | mesh. Kind-specific options live in `options`."""

    kind: str
    name: str
    # file or folder (pcd, mesh: file; rosbag: bag; m3ed: sequence folder), relative to the workflow file; a pcd source
    # may name several files (a tuple) or a glob ("survey/*.laz"), read as one map
    path: str | tuple[str, ...] | None = None
    environment: str | None = None  # sim, forest, urban, indoor, other; inferred when None
    n_tiles: int = 10  # tiles drawn from this source
    options: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class TileConfig:
    size: tuple[float, float, float] = (12.5, 12.5, 5.0)
    voxel: float = 0.1  # downsampling resolution of tile points [m]
    safety_radius: float = 0.3  # obstacle inflation for all collision queries [m]
    grid_resolution: float = 0.1  # collision grid cell [m]
    min_points: int = 500
    min_free_fraction: float = 0.2  # free volume fraction after inflation
    max_attempts: int = 20  # crop positions tried per requested tile
    unknown: str = "occupied"  # occupied | free: how scanned maps treat space no sensor observed
    min_observed: float = 0.2  # least observed fraction of a scanned tile's grid


@dataclass(frozen=True)
class QueryConfig:
    per_tile: int = 100
    # None: exactly per_tile queries, each a sample or a counted reject. A number: draw queries in order,
    # up to this many, until per_tile of them have a corridor (the paper's "100 valid pairs per map").
    max_per_tile: int | None = None
    min_distance: float | None = None  # None: half the tile's xy diagonal
    margin: float = 0.5  # distance of start/goal from the tile boundary [m]
    boundary: str = "rest"  # rest | nonrest
    max_attempts: int = 200  # draws per query before rejecting it


@dataclass(frozen=True)
class PathConfig:
    planner: str = "InformedRRTstar"
    max_iterations: int = 4000  # work budget per query (planner iterations), never wall time
    range: float = 1.5  # RRT* extension length [m]
    check_resolution: float = 0.05  # motion check step [m]
    simplify: bool = True
    refine_iterations: int = 500  # iterations after the first solution (Informed RRT* refinement), within max_iterations


@dataclass(frozen=True)
class CorridorConfig:
    max_segments: int = 5  # M_max
    max_faces: int = 50  # F_max
    step: float = 2.0  # path step between polytope seeds [m]
    local_box: float = 3.0  # half-size of the local inflation box [m]
    min_overlap: float = 0.05  # Chebyshev radius required of consecutive polytopes' intersection [m]
    iterations: int = 2  # inflation passes per polytope: 1 segment-metric pass + ellipsoid passes
    clearance_slack: float = 0.1  # how far a path's true clearance may fall below safety_radius [m]


@dataclass(frozen=True)
class LabelConfig:
    order: str = "jerk"  # jerk (kappa 3, degree 5) | snap (kappa 4, degree 7)
    v_max: float = 4.0
    a_max: float = 6.0
    j_max: float = 8.0
    w_t: float = 17.5
    n_res: int = 20
    max_iterations: int = 2000  # L-BFGS iteration budget (work, not time)
    tolerance: float = 1e-8  # relative decrease / gradient stop; 1e-6 left 3% of labels > 0.5% above the optimum

    @property
    def kappa(self) -> int:
        return {"jerk": 3, "snap": 4}[self.order]


@dataclass(frozen=True)
class ShardConfig:
    tiles_per_shard: int = 4
    compression: str = "none"  # none: fastest random reads for training; gzip: ~4x smaller, for archives


@dataclass(frozen=True)
class Workflow:
    name: str
    seed: int
    sources: tuple[SourceConfig, ...]
    tile: TileConfig = TileConfig()
    queries: QueryConfig = QueryConfig()
    path: PathConfig = PathConfig()
    corridor: CorridorConfig = CorridorConfig()
    label: LabelConfig = LabelConfig()
    shards: ShardConfig = ShardConfig()
    base_dir: str = "."  # folder of the workflow file; relative source paths resolve against it
    # how s3:// sources and outputs are reached (s3fs's keys); never recorded, printed or compared: may hold a secret
    storage_options: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)
