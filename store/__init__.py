"""Feature store of annotations: atomic Parquet shards, DuckDB reader, dataloader, memory buffer.

Public API (see the modules for details):

- :class:`StoreWriter` (``store.writer``): append rows, one atomic shard per write, manifest under a lock.
- :func:`pending` / :func:`open_store` / :class:`Store` (``store.reader``): resume and read.
- :func:`compact` (``store.compaction``): rewrite without shadowed rows, merge small shards.
- errors (``store.errors``): :class:`StoreError` and its subclasses.
"""
from store.atomic import atomic_write_bytes, atomic_write_parquet
from store.compaction import compact
from store.errors import (
    AnnotationSetError,
    BadShardError,
    MissingKeysError,
    StoreError,
    StoreMismatchError,
)
from store.reader import LOOKUP_COLUMNS, Store, open_store, pending
from store.writer import StoreWriter

__all__ = [
    "AnnotationSetError", "BadShardError", "MissingKeysError", "StoreError", "StoreMismatchError",
    "LOOKUP_COLUMNS", "Store", "StoreWriter", "atomic_write_bytes", "atomic_write_parquet", "compact",
    "open_store", "pending",
]
