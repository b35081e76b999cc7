"""Records passed between stages. Everything is in the tile frame (right-handed, z up, origin at the tile
centre: schemas/shard.schema.json `convention_frame`), float64 unless noted.

Part of the neutral core (with `pipeline.config` and `pipeline.stages`): plain dataclasses, no I/O, importing
nothing of the project but the stage table and nothing heavier than numpy, so `storage` may build on them without pulling in
the stages (tests/test_layers.py holds that). They stay at these paths rather than in a `core/` package:
every stage, the driver and the tests import them from here, and what makes them core is what they import,
which the test checks, not the folder they sit in.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class Reject:
    """A query that a stage could not serve: counted and stored, never dropped.

    `tile` is the row in /tiles; a rejected tile never gets a row, so it has tile = -1 and `query` = its
    number in its source."""

    tile: int
    query: int
    stage: str
    reason: str


@dataclass
class Tile:
    """A cropped, re-centred map: `points` (P,3) float32 in the tile frame, `origin` its centre in the map frame."""

    tile_id: str
    environment: str
    source: str
    origin: np.ndarray
    points: np.ndarray
    # The tiles stage's collision model of `points` (pipeline.collision.CollisionModel), for the later
    # stages of the same shard; never stored (None for tiles read back from a shard).
    model: Any = field(default=None, repr=False, compare=False)
    observed_fraction: float = 1.0  # fraction of the tile's collision grid a sensor observed (pipeline.observed)


@dataclass
class Query:
    """A start/goal pair; states are (3, kappa): [axis, derivative 0..kappa-1]."""

    index: int
    start: np.ndarray
    goal: np.ndarray


@dataclass
class Corridor:
    """Overlapping H-polytopes covering a path: hpolys[i] is (F_i, 4) rows [nx, ny, nz, b], n.x <= b, |n| = 1."""

    hpolys: list[np.ndarray]

    @property
    def n_segments(self) -> int:
        return len(self.hpolys)


@dataclass
class Label:
    """The reference time allocation of a corridor and the trajectory it gives."""

    ref_times: np.ndarray  # (M,) durations > 0
    coeffs: np.ndarray  # (M, 3, 2*kappa) ascending powers, t in [0, dt_i]
    total_time: float
    control_effort: float
    objective: float
    qp_feasible: bool
    qp_effort: float = float("nan")  # control effort of the fixed-time QP solution (nan when infeasible)
    iterations: int = 0


@dataclass
class Sample:
    """One finished training sample: a query with its path, corridor and label."""

    tile: int
    query: Query
    path: np.ndarray  # (K, 3)
    corridor: Corridor
    label: Label
