# yaml-language-server: $schema=../schemas/workflow.schema.json
# The demo: random Gaussian obstacle maps plus an M3ED-like forest point cloud (written by
# `make demo` with tests/fixtures/make_fixtures.py), small enough to build in about two minutes.
name: demo
seed: 7
sources:
  - kind: random
    name: sim
    n_tiles: 4
  - kind: pcd
    name: forest
    path: ../data/fixtures/falcon_forest_fixture_global.pcd
    n_tiles: 2
queries:
  per_tile: 50
corridor:
  max_segments: 5
  max_faces: 50
label:
  order: jerk
shards:
  tiles_per_shard: 2
