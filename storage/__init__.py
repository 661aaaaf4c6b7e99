"""Storage: the recording database (SQLite on the car, PostgreSQL on the fleet side).

BlockStore is the API; schema, engine and migrations are exposed for the fleet side and tools.
"""

from gyrogate.storage.blockcodec import decode_block, encode_block
from gyrogate.storage.blockstore import BlockStore, RecordKey
from gyrogate.storage.engine import make_engine
from gyrogate.storage.errors import (
    CorruptBlockError,
    DatabaseBusyError,
    DatabaseCorruptError,
    SchemaTooNewError,
    StorageError,
    StorageFullError,
)
from gyrogate.storage.migrations import HEAD as SCHEMA_VERSION
from gyrogate.storage.migrations import migrate
from gyrogate.storage.models import Block, ImuConfig, OutboxEntry, StorageSize, StoreStats

__all__ = [
    "SCHEMA_VERSION",
    "Block",
    "BlockStore",
    "CorruptBlockError",
    "DatabaseBusyError",
    "DatabaseCorruptError",
    "ImuConfig",
    "OutboxEntry",
    "RecordKey",
    "SchemaTooNewError",
    "StorageError",
    "StorageFullError",
    "StorageSize",
    "StoreStats",
    "decode_block",
    "encode_block",
    "make_engine",
    "migrate",
]
