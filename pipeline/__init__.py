"""allocgen pipeline: the stages (tiles, queries, paths, corridors, labels) and the build driver."""

__version__ = "0.1.0"
