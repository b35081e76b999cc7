"""Everything that touches disk: sharded HDF5 (shard), the manifest, validation and the PyTorch reader.

`allocgen.storage.ShardDataset` and `collate_batch` (storage.dataset) are imported on first use: that module imports
torch when it is installed (about 2 s), which `allocgen validate` and the build never need. Both work without torch
(batches are then numpy arrays).
"""

from allocgen.storage.manifest import Manifest, shard_entry
from allocgen.storage.shard import (
    SCHEMA_VERSION,
    ShardInfo,
    ShardMeta,
    ShardWriteError,
    arrays_to_records,
    read_shard,
    write_shard,
    write_shard_arrays,
)
from allocgen.storage.splits import split_by_tile, tile_boxes, tile_groups
from allocgen.storage.validate import validate_dataset, validate_shard

__all__ = [
    "SCHEMA_VERSION",
    "Manifest",
    "ShardInfo",
    "ShardMeta",
    "ShardWriteError",
    "arrays_to_records",
    "read_shard",
    "shard_entry",
    "split_by_tile",
    "tile_boxes",
    "tile_groups",
    "validate_dataset",
    "validate_shard",
    "write_shard",
    "write_shard_arrays",
]


def __getattr__(name: str):
    if name in ("ShardDataset", "collate_batch"):
        from allocgen.storage import dataset  # deliberately lazy: torch (module docstring)

        return getattr(dataset, name)
    raise AttributeError(f"module 'allocgen.storage' has no attribute {name!r}")
