"""allocgen pipeline: the stages (tiles, queries, paths, corridors, labels) and the build driver."""
