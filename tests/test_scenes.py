"""The urban and indoor test maps (tests/fixtures/make_fixtures.py): built scenes scanned by the simulated LiDAR
along a flight, written in M3ED's layout, that the pipeline reads unchanged as the paper's unseen environments.

Checks against the analytic scenes themselves (exact line of sight), not against the code that reads them:
the flight stays in free space, walls and buildings hide what is behind them, the rooms the flight never enters
are seen only through their doors, and every sample of a build flies where the sensor saw.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

import make_fixtures as fx
from allocgen.pipeline.cli import main
from allocgen.storage import ShardDataset, split_by_tile
from test_observed import _assert_observed, _sample_points


@pytest.fixture(scope="module")
def scenes() -> dict[str, fx.BlockScene]:
    return {"urban": fx.urban_scene(), "indoor": fx.indoor_scene()}


def _inside(boxes: np.ndarray, rng: np.random.Generator, n: int, shrink: float = 0.05) -> np.ndarray:
    """n points uniformly inside randomly chosen boxes (shrunk by `shrink` on every side)."""
    b = boxes[rng.integers(0, len(boxes), n)]
    return rng.uniform(b[:, :3] + shrink, b[:, 3:] - shrink)


def test_flights_stay_in_free_space_and_see_their_surroundings(scenes) -> None:
    for name, sc in scenes.items():
        assert sc.clearance(sc.positions).min() > 0.4, name
        assert len(sc.scan_poses) < len(sc.positions)  # odometry at a higher rate than the sweeps
        # just beside the flight is seen (the sensor was there); a metre up/down depends on the field of view
        off = sc.positions + np.array([0.3, 0.0, 0.0])
        assert sc.visible(off[sc.clearance(off) > 0.1]).mean() > 0.95, name


def test_urban_buildings_hide_their_interiors_and_backs(scenes) -> None:
    sc = scenes["urban"]
    rng = np.random.default_rng(0)
    tall = sc.boxes[(sc.boxes[:, 5] > 6.0) & np.all(sc.boxes[:, 3:5] - sc.boxes[:, 0:2] > 3.0, axis=1)]  # buildings
    assert len(tall) > 12
    assert not sc.visible(_inside(tall, rng, 400)).any()  # no line of sight into a building
    # the street beside the flight is seen, the pavement behind parked cars partly not (their shadows)
    cars = sc.boxes[(sc.boxes[:, 2] == 0.3) & (sc.boxes[:, 5] == 1.0)]
    assert len(cars) > 10
    under = np.column_stack([(cars[:, 0] + cars[:, 3]) / 2, (cars[:, 1] + cars[:, 4]) / 2, np.full(len(cars), 0.15)])
    assert sc.visible(under).mean() < 0.5  # under a car body
    assert sc.clearance(np.array([[0.0, -15.0, 2.0]]))[0] == pytest.approx(2.0)  # the street centre: only the ground near


def test_indoor_rooms_are_seen_through_doors_and_nothing_above_the_ceiling(scenes) -> None:
    sc = scenes["indoor"]
    rng = np.random.default_rng(1)
    above = rng.uniform([1.0, -9.0, 3.3], [43.0, 9.0, 4.5], size=(300, 3))
    assert not sc.visible(above).any()
    # returns per room: the rooms the flight enters are scanned all round, the others only through their doors
    pts = fx.lidar_sweeps(sc, 0)
    counts, visited = [], []
    def within(p: np.ndarray, room: np.ndarray) -> np.ndarray:
        return (p[:, 0] > room[0]) & (p[:, 0] < room[1]) & (p[:, 1] > room[2]) & (p[:, 1] < room[3])

    for room in sc.rooms:
        counts.append(int(within(pts, room).sum()))
        visited.append(bool(within(sc.positions, room).any()))
    counts, visited = np.array(counts), np.array(visited)
    assert 1 <= visited.sum() < len(visited)
    assert np.median(counts[~visited]) < 0.3 * np.median(counts[visited]), (counts, visited)
    assert (counts[~visited] > 0).all()  # but seen through their doors

WORKFLOW = """\
name: scenes
seed: 5
sources:
  - {{kind: m3ed, name: urban, path: {urban}, n_tiles: 1, options: {{max_range: 25}}}}
  - {{kind: m3ed, name: indoor, path: {indoor}, n_tiles: 1, options: {{max_range: 25, rays_per_return: 8}}}}
  - {{kind: random, name: sim, n_tiles: 2}}
tile: {{min_free_fraction: 0.1}}
queries: {{per_tile: 6, max_per_tile: 18}}
shards: {{tiles_per_shard: 1}}
"""


@pytest.mark.e2e
def test_build_of_urban_and_indoor_sequences_flies_in_observed_space_and_is_the_papers_test_split(
        tmp_path: Path, scenes) -> None:
    """kind m3ed reads both sequences unchanged: environments from the names, samples only where the sensor saw
    (exact line of sight of the analytic scenes), and protocol "paper" tests on them."""
    folders = {}
    for env, seq in (("urban", fx.URBAN_SEQUENCE), ("indoor", fx.INDOOR_SEQUENCE)):
        folders[env] = fx.write_m3ed_sequence(str(tmp_path), seq, scene=scenes[env])["folder"]
    (tmp_path / "wf.yaml").write_text(WORKFLOW.format(**folders))
    assert main(["build", str(tmp_path / "wf.yaml"), "--out", str(tmp_path / "ds"), "--quiet", "--workers", "1"]) == 0
    manifest = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    rng = np.random.default_rng(0)
    per_env = {"urban": 0, "indoor": 0}
    for entry in manifest["shards"]:
        with h5py.File(tmp_path / "ds" / entry["path"], "r") as f:
            envs = [e.decode() for e in f["tiles/environment"][()]]
            if envs[0] == "sim":
                continue
            frac = f["tiles/observed_fraction"][()]
            assert np.all((frac > 0.2) & (frac < 0.9)), frac  # scanned: much of each tile is unknown
            origins = f["tiles/origin"][()]
            for tile, pts in _sample_points(f, rng):
                sc = scenes[envs[tile]]
                _assert_observed(sc, fx.map_to_scene(sc, pts + origins[tile]), f"{entry['id']} tile {tile}")
                per_env[envs[tile]] += 1
    assert per_env["urban"] >= 3 and per_env["indoor"] >= 3, per_env
    ds = ShardDataset(tmp_path / "ds", layout="allocnet")
    train, val, test = split_by_tile(ds, protocol="paper", allow_empty=True)
    env = np.array(ds.tile_environments, dtype=object)
    assert len(test) == sum(per_env.values())
    assert set(env[test.sample_tiles()]) == {"urban", "indoor"}
    assert set(env[train.sample_tiles()]) == {"sim"}
