"""Everything that touches disk: sharded HDF5 (shard), the manifest, validation and the PyTorch reader.

`storage.dataset` (torch) is imported on demand: `from storage.dataset import ShardDataset`.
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
