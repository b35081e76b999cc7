# yaml-language-server: $schema=../schemas/workflow.schema.json
# The benchmark: a CPU-sized version of the paper's set and protocol (README: "Benchmark results"). Train and
# validate on simulated random maps plus the M3ED-like forest flight; test on the M3ED-like urban and indoor
# flights, environments the model never sees (split_by_tile(protocol="paper")). About 20,000 samples. The three
# sequences are written by tests/fixtures/make_fixtures.py into data/fixtures/ (as `make demo` does), in M3ED's
# published layout. The test sources come first so a build stopped early (it resumes) already holds them.
name: benchmark
seed: 2025
sources:
  - kind: m3ed
    name: urban
    path: ../data/fixtures/falcon_urban_fixture
    n_tiles: 12
    options: {max_range: 25}
  - kind: m3ed
    name: indoor
    path: ../data/fixtures/falcon_indoor_flight_fixture
    n_tiles: 14
    # behind a wall a return's nearest sensor positions are often in the next room: with the default 3 the
    # rays from them are occluded and the corridor along the flight stays unknown; 8 finds the poses that saw it
    options: {max_range: 25, rays_per_return: 8}
  - kind: m3ed
    name: forest
    path: ../data/fixtures/falcon_forest_fixture
    n_tiles: 16
    options: {max_range: 25}
  - {kind: random, name: sim, n_tiles: 170}
tile:
  min_free_fraction: 0.1
queries:
  per_tile: 100        # valid pairs per tile, as the paper
  max_per_tile: 200    # ... or 200 were tried
corridor:
  max_segments: 5
  max_faces: 50
label:
  order: jerk
shards:
  tiles_per_shard: 2
