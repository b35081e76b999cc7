# yaml-language-server: $schema=../schemas/workflow.schema.json
# The AllocNet paper's training set with at most 10 segments per corridor (M_max 10): 2,600 tiles x 100 valid
# start/goal pairs (260,000 samples), half random
# simulated maps, half the M3ED forest flights (the paper trains on "simulation and forest data").
# Download each sequence's processed map `<seq>.pcd` and poses `<seq>_pose_gt.h5` from M3ED into
# data/m3ed/<seq>/ (README: "Paper-scale build"; a map named `<seq>_global.pcd` works too). Only space the
# LiDAR observed along the flight is flown through (tile.unknown: occupied). Every setting not named here is
# the paper's default (v_max 4, a_max 6, j_max 8, w_t 17.5, N_res 20, F_max 50).
name: paper-m10
seed: 2024
sources:
  - {kind: random, name: sim, n_tiles: 1300}
  - {kind: m3ed, name: falcon_forest_into_forest_1, path: ../data/m3ed/falcon_forest_into_forest_1, n_tiles: 260}
  - {kind: m3ed, name: falcon_forest_into_forest_2, path: ../data/m3ed/falcon_forest_into_forest_2, n_tiles: 260}
  - {kind: m3ed, name: falcon_forest_into_forest_4, path: ../data/m3ed/falcon_forest_into_forest_4, n_tiles: 260}
  - {kind: m3ed, name: falcon_forest_road_1, path: ../data/m3ed/falcon_forest_road_1, n_tiles: 260}
  - {kind: m3ed, name: falcon_forest_road_2, path: ../data/m3ed/falcon_forest_road_2, n_tiles: 260}
queries:
  per_tile: 100        # valid pairs per tile, as the paper: queries are drawn in order until 100 have a corridor
  max_per_tile: 200    # ... or 200 were tried (every tried query is a sample or a counted reject)
corridor:
  max_segments: 10
  max_faces: 50
label:
  order: jerk
shards:
  tiles_per_shard: 4
