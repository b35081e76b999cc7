"""Everything that touches disk: sharded HDF5 (shard), the manifest, validation and the PyTorch reader.

`storage.ShardDataset` (storage.dataset) and `storage.split_by_tile` (storage.splits) are imported on first use;
both work without torch (batches are then numpy arrays).
"""

from storage.manifest import Manifest, shard_entry
from storage.shard import (
    SCHEMA_VERSION,
    ShardInfo,
    ShardMeta,
    ShardWriteError,
    arrays_to_records,
    read_shard,
    write_shard,
    write_shard_arrays,
)
from storage.validate import validate_dataset, validate_shard

__all__ = [
    "SCHEMA_VERSION",
    "Manifest",
    "ShardInfo",
    "ShardMeta",
    "ShardWriteError",
    "arrays_to_records",
    "read_shard",
    "shard_entry",
    "validate_dataset",
    "validate_shard",
    "write_shard",
    "write_shard_arrays",
]


def __getattr__(name: str):
    if name in ("ShardDataset", "collate_batch"):
        from storage import dataset

        return getattr(dataset, name)
    if name in ("split_by_tile", "tile_groups", "tile_boxes"):
        from storage import splits

        return getattr(splits, name)
    raise AttributeError(f"module 'storage' has no attribute {name!r}")
