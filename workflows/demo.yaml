# yaml-language-server: $schema=../schemas/workflow.schema.json
# The demo: random Gaussian obstacle maps plus an M3ED-like forest sequence in M3ED's published layout
# (data/fixtures/falcon_forest_fixture/: the map scanned by a simulated LiDAR along a flight, and its
# FasterLIO-style poses; written by `make demo` with tests/fixtures/make_fixtures.py). Only space the
# sensor observed is flown through.
name: demo
seed: 7
sources:
  - kind: random
    name: sim
    n_tiles: 4
  - kind: m3ed
    name: forest
    path: ../data/fixtures/falcon_forest_fixture
    n_tiles: 2
    options:
      max_range: 25
tile:
  min_free_fraction: 0.1
queries:
  per_tile: 50
corridor:
  max_segments: 5
  max_faces: 50
label:
  order: jerk
shards:
  tiles_per_shard: 2
