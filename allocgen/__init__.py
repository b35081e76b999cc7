"""allocgen: training data for learned time allocation of quadrotor trajectories (the AllocNet paper).

`allocgen.pipeline` holds the stages and the build driver, `allocgen.storage` everything that touches disk.
The reader's face is here: `from allocgen import ShardDataset, split_by_tile, collate_batch`. They are
imported on first use, so that importing any allocgen module stays cheap (the reader imports h5py, and
torch when installed).
"""

__version__ = "0.1.0"

__all__ = ["ShardDataset", "ShardReadError", "collate_batch", "split_by_tile", "__version__"]


def __getattr__(name: str):
    if name in ("ShardDataset", "ShardReadError", "collate_batch"):
        from allocgen.storage import dataset

        return getattr(dataset, name)
    if name == "split_by_tile":
        from allocgen.storage.splits import split_by_tile

        return split_by_tile
    raise AttributeError(f"module 'allocgen' has no attribute {name!r}")
